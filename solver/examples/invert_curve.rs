//! Developer tool: ZNCC and time of the model inversion against its iteration cap.
//! `cargo run --release -p lamina-solver --example invert_curve -- SIZE SIGMA IT1,IT2,...`
//! LAMINA_REG=μ, LAMINA_STALL=tolerance, LAMINA_PRECOND=none|jacobi|block, LAMINA_WARM_STRIDE=N, LAMINA_ONE=1 (one layer),
//! LAMINA_UNIFORM=1 (the same penalty for every layer).
use lamina_solver::Medium;
use lamina_solver::experiments::{layer_scores, simulate_textures, solve_capture};
use lamina_solver::model::Preconditioner;
use lamina_solver::pattern::PhaseScheme;
use lamina_solver::pipeline::{DepthChoice, Method, SolveOptions};
use lamina_solver::simulate::Noise;

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let size: usize = a.get(1).map(|s| s.parse().unwrap()).unwrap_or(256);
    let sigma: f64 = a.get(2).map(|s| s.parse().unwrap()).unwrap_or(4.0);
    let its: Vec<usize> = a
        .get(3)
        .map(|s| s.split(',').map(|v| v.parse().unwrap()).collect())
        .unwrap_or(vec![0, 15, 30, 60]);
    let one = std::env::var("LAMINA_ONE").is_ok();
    let cap = simulate_textures(
        if one {
            &[(5, 15.0)][..]
        } else {
            &[(2, 5.0), (5, 15.0)][..]
        },
        size,
        Medium::new(0.9, sigma),
        std::env::var("LAMINA_SCHEME")
            .ok()
            .map(|v| v.parse().unwrap())
            .unwrap_or(PhaseScheme::Diagonal3),
        Noise::Gaussian {
            relative_std: std::env::var("LAMINA_NOISE")
                .ok()
                .and_then(|v| v.parse().ok())
                .unwrap_or(0.002),
        },
        1,
    )
    .unwrap();
    for it in its {
        let mut opts = SolveOptions {
            depths: DepthChoice::Given(if one { vec![15.0] } else { vec![5.0, 15.0] }),
            method: Method::Model,
            ..SolveOptions::default()
        };
        opts.model.max_iterations = it;
        if let Some(v) = std::env::var("LAMINA_REG")
            .ok()
            .and_then(|v| v.parse().ok())
        {
            opts.model.regularization = v;
        }
        if let Some(v) = std::env::var("LAMINA_WARM_STRIDE")
            .ok()
            .and_then(|v| v.parse().ok())
        {
            opts.model.warm_up_pitch_stride = v;
        }
        if let Some(v) = std::env::var("LAMINA_STALL")
            .ok()
            .and_then(|v| v.parse().ok())
        {
            opts.model.stall_tolerance = v;
        }
        if std::env::var("LAMINA_UNIFORM").is_ok() {
            opts.model.penalty_weights = lamina_solver::model::PenaltyWeights::Uniform;
        }
        if let Ok(p) = std::env::var("LAMINA_PRECOND") {
            opts.model.preconditioner = match p.as_str() {
                "none" => Preconditioner::None,
                "jacobi" => Preconditioner::Jacobi,
                _ => Preconditioner::FrequencyBlock,
            };
        }
        let t = std::time::Instant::now();
        let out = solve_capture(&cap, &opts).unwrap();
        let s = layer_scores(&cap, &out);
        let b = size / 4;
        let inner: Vec<f64> = cap
            .scene
            .layers
            .iter()
            .zip(&out.slices)
            .map(|(l, sl)| {
                lamina_solver::metrics::zncc(
                    &l.radiance.crop(b, b, size - 2 * b, size - 2 * b),
                    &sl.crop(b, b, size - 2 * b, size - 2 * b),
                )
            })
            .collect();
        println!(
            "   penalty shares {}",
            out.diagnostics["model_penalty_shares"]
        );
        println!(
            "   centre half: {:.4} / {:.4}",
            inner[0],
            inner.get(1).copied().unwrap_or(0.0)
        );
        println!(
            "it {it:4} ran {}+{}  {:.2} s  model {:.2} s  zncc {:.4} / {:.4}  crosstalk {:.3}  residual {:.3e}",
            out.diagnostics["model_warm_up_iterations"],
            out.diagnostics["model_iterations"],
            t.elapsed().as_secs_f64(),
            out.diagnostics["model_seconds"].as_f64().unwrap_or(0.0),
            s[0],
            s.get(1).copied().unwrap_or(0.0),
            lamina_solver::experiments::crosstalk(&cap, &out),
            out.diagnostics["model_relative_residual"]
                .as_f64()
                .unwrap_or(0.0),
        );
    }
}
