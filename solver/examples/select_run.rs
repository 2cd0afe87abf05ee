//! Developer tool: the model-based depth search on simulated captures, with its
//! knobs from the environment.
//! `cargo run --release -p lamina-solver --example select_run -- SCENE…`
//! SCENE: `d3:SEED` (128² diagonal3, σ = 4, noise 0.002, T = 5, 15, textures 2/5,
//! as `lamina simulate --seed SEED`), `d3s:SIGMA:SEED`, `d3z:SIZE:SEED` (σ = 4), `d3n:NOISE:SEED`, `d3g:SIZE:NOISE:SEED`, `t1:K` (Table-1 scene K), `t1s:SIZE:K`, `t3:SEED[:SIZE]` (three layers at T = 3, 8, 15, 96²), or one layer at T:
//! `s1:T` (noise-free, as Table 1) or `n1:T` (as `d3`).
//! Env (the [`ModelSelection`] fields): LAMINA_SEL_MU, LAMINA_SEL_STALL, LAMINA_SEL_CAP,
//! LAMINA_SEL_CROP, LAMINA_SEL_PHASES, LAMINA_SEL_PITCH_STRIDE, LAMINA_SEL_RATIO, LAMINA_SEL_GAIN, LAMINA_SEL_STEPS=1,0.35,
//! LAMINA_SEL_EXACT_STEPS, LAMINA_SEL_EXACT_WARM, LAMINA_SEL_COLD (no warm starts),
//! LAMINA_SEL_NOISY (careful-pass threshold), LAMINA_SEL_NO_TRIPLE_EXACT, LAMINA_SEL_UNIFORM=1 (the search's fits
//! share the penalty uniformly), LAMINA_SEL_SHARED=R (shared, noisy residual R);
//! LAMINA_SEL_TRACE=1 prints every fit; LAMINA_GIVEN, LAMINA_MODEL (below).
//!
//! [`ModelSelection`]: lamina_solver::select::ModelSelection
use lamina_solver::Medium;
use lamina_solver::experiments::{
    SimulatedCapture, crosstalk, depths_found, layer_scores, simulate_textures, solve_capture,
    texture_pairs,
};
use lamina_solver::pattern::PhaseScheme;
use lamina_solver::pipeline::{DepthChoice, Method, SolveOptions};
use lamina_solver::simulate::Noise;

fn env<T: std::str::FromStr>(k: &str) -> Option<T> {
    std::env::var(k).ok().and_then(|v| v.parse().ok())
}

fn scene(spec: &str) -> SimulatedCapture {
    let parts: Vec<&str> = spec.split(':').collect();
    match parts[0] {
        "d3" | "d3s" | "d3z" | "d3n" | "d3g" => {
            let (sigma, size, seed) = match parts[0] {
                "d3" => (4.0, 128, parts[1].parse().unwrap()),
                "d3s" => (parts[1].parse().unwrap(), 128, parts[2].parse().unwrap()),
                "d3n" => (4.0, 128, parts[2].parse().unwrap()),
                "d3g" => (4.0, parts[1].parse().unwrap(), parts[3].parse().unwrap()),
                _ => (4.0, parts[1].parse().unwrap(), parts[2].parse().unwrap()),
            };
            let relative_std = match parts[0] {
                "d3n" => parts[1].parse().unwrap(),
                "d3g" => parts[2].parse().unwrap(),
                _ => 0.002,
            };
            simulate_textures(
                &[(2, 5.0), (5, 15.0)],
                size,
                Medium::new(0.9, sigma),
                PhaseScheme::Diagonal3,
                Noise::Gaussian { relative_std },
                seed,
            )
            .unwrap()
        }
        // Three layers at T = 3, 8, 15 (`lamina reproduce three-layer`).
        "t3" => simulate_textures(
            &[(2, 3.0), (5, 8.0), (7, 15.0)],
            parts.get(2).map_or(96, |v| v.parse().unwrap()),
            Medium::new(0.9, 24.0),
            PhaseScheme::Full18,
            Noise::None,
            parts[1].parse().unwrap(),
        )
        .unwrap(),
        // One layer: noise-free Table-1 style, or a noisy diagonal3 capture.
        "s1" | "n1" => {
            let t: f64 = parts[1].parse().unwrap();
            let noisy = parts[0] == "n1";
            simulate_textures(
                &[(2, t)],
                if noisy { 128 } else { 96 },
                Medium::new(0.9, if noisy { 4.0 } else { 24.0 }),
                if noisy {
                    PhaseScheme::Diagonal3
                } else {
                    PhaseScheme::Full18
                },
                if noisy {
                    Noise::Gaussian {
                        relative_std: 0.002,
                    }
                } else {
                    Noise::None
                },
                7,
            )
            .unwrap()
        }
        _ => {
            let (size, k): (usize, usize) = if parts[0] == "t1s" {
                (parts[1].parse().unwrap(), parts[2].parse().unwrap())
            } else {
                (96, parts[1].parse().unwrap())
            };
            let (top, bottom) = texture_pairs(20, 2015)[k];
            simulate_textures(
                &[(top, 5.0), (bottom, 15.0)],
                size,
                Medium::new(0.9, 24.0),
                PhaseScheme::Full18,
                Noise::None,
                2015 + k as u64,
            )
            .unwrap()
        }
    }
}

fn main() {
    let mut opts = SolveOptions {
        depths: DepthChoice::Auto,
        method: Method::Hfi,
        ..SolveOptions::default()
    };
    let ms = &mut opts.model_selection;
    if let Some(v) = env("LAMINA_SEL_MU") {
        ms.fit_regularization = v;
    }
    if let Some(v) = env("LAMINA_SEL_STALL") {
        ms.fit_stall_tolerance = v;
    }
    if let Some(v) = env("LAMINA_SEL_CAP") {
        ms.fit_iterations = v;
    }
    if let Some(v) = env("LAMINA_SEL_CROP") {
        ms.crop_px = v;
    }
    if let Some(v) = env("LAMINA_SEL_PHASES") {
        ms.phases_per_pitch = v;
    }
    if let Some(v) = env("LAMINA_SEL_PITCH_STRIDE") {
        ms.pitch_stride = v;
    }
    if let Some(v) = env("LAMINA_SEL_NOISY") {
        ms.noisy_misfit = v;
    }
    if let Some(v) = env("LAMINA_SEL_RATIO") {
        ms.exact_regime_ratio = v;
    }
    if let Ok(v) = std::env::var("LAMINA_SEL_EXACT_STEPS") {
        ms.exact_pattern_steps = v.split(',').map(|x| x.parse().unwrap()).collect();
    }
    ms.exact_warm_start = std::env::var("LAMINA_SEL_EXACT_WARM").is_ok();
    ms.warm_start = std::env::var("LAMINA_SEL_COLD").is_err();
    if let Some(noisy_residual) = env("LAMINA_SEL_SHARED") {
        ms.fit_penalty_weights =
            lamina_solver::model::PenaltyWeights::ByDetermination { noisy_residual };
    }
    if std::env::var("LAMINA_SEL_UNIFORM").is_ok() {
        ms.fit_penalty_weights = lamina_solver::model::PenaltyWeights::Uniform;
    }
    ms.triple_exact_regime = std::env::var("LAMINA_SEL_NO_TRIPLE_EXACT").is_err();
    if let Some(v) = env("LAMINA_SEL_GAIN") {
        ms.third_layer_gain = v;
    }
    if let Ok(v) = std::env::var("LAMINA_SEL_STEPS") {
        ms.pattern_steps = v.split(',').map(|x| x.parse().unwrap()).collect();
    }
    // LAMINA_GIVEN=T1,T2,…: the depths given (no search); LAMINA_MODEL=1:
    // the slices by the model inversion (LAMINA_MODEL_MU, LAMINA_MODEL_CAP).
    if let Ok(v) = std::env::var("LAMINA_GIVEN") {
        opts.depths = DepthChoice::Given(v.split(',').map(|x| x.parse().unwrap()).collect());
    }
    if std::env::var("LAMINA_MODEL").is_ok() {
        opts.method = Method::Model;
    }
    if let Some(v) = env("LAMINA_MODEL_MU") {
        opts.model.regularization = v;
    }
    if let Some(v) = env("LAMINA_MODEL_CAP") {
        opts.model.max_iterations = v;
    }
    let (mut found, mut total, mut secs) = (0, 0, 0.0);
    for spec in std::env::args().skip(1) {
        let cap = scene(&spec);
        let started = std::time::Instant::now();
        let out = solve_capture(&cap, &opts).unwrap();
        let s = started.elapsed().as_secs_f64();
        let fits = out
            .diagnostics
            .get("selection_fits")
            .and_then(|v| v.as_array())
            .map(|a| a.len())
            .unwrap_or(0);
        let truth: Vec<f64> = cap.scene.layers.iter().map(|l| l.depth_t).collect();
        let ok = depths_found(&truth, &out.depths);
        let careful = out.diagnostics["selection_careful_pass"] == true;
        let z = layer_scores(&cap, &out);
        println!(
            "{spec:8} {} depths {:?}  fits {fits:3}{}  {s:6.1} s  zncc {z:.3?}  crosstalk {:.3}",
            if ok { "ok  " } else { "MISS" },
            out.depths,
            if careful { " (careful)" } else { "" },
            crosstalk(&cap, &out)
        );
        if std::env::var("LAMINA_SEL_TRACE").is_ok() {
            for (i, e) in out.diagnostics["selection_fits"]
                .as_array()
                .unwrap()
                .iter()
                .enumerate()
            {
                println!(
                    "  {i:3} {} {:.5e}",
                    e["depths"],
                    e["misfit"].as_f64().unwrap()
                );
            }
            println!(
                "  by layer count {}",
                out.diagnostics["selection_by_layer_count"]
            );
        }
        found += ok as usize;
        total += 1;
        secs += s;
    }
    println!("found {found}/{total}, {secs:.0} s");
}
