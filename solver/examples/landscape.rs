//! Developer tool: the model-fit residual over a grid of depth pairs.
//! `cargo run --release -p lamina-solver --example landscape -- SIZE SIGMA SCHEME ITER CROP`
use lamina_solver::experiments::simulate_textures;
use lamina_solver::model::{ModelOptions, invert};
use lamina_solver::pattern::PhaseScheme;
use lamina_solver::simulate::Noise;
use lamina_solver::{Medium, metrics::zncc};

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let size: usize = a.get(1).map(|s| s.parse().unwrap()).unwrap_or(128);
    let sigma: f64 = a.get(2).map(|s| s.parse().unwrap()).unwrap_or(4.0);
    let scheme: PhaseScheme = a
        .get(3)
        .map(|s| s.parse().unwrap())
        .unwrap_or(PhaseScheme::Diagonal3);
    let iters: usize = a.get(4).map(|s| s.parse().unwrap()).unwrap_or(40);
    let medium = Medium::new(0.9, sigma);
    // LAMINA_TEXTURES=TOP,BOTTOM (default 2,5); LAMINA_PHASES=N keeps the
    // first N frames of each pitch (as the model selection does).
    let (top, bottom) = std::env::var("LAMINA_TEXTURES")
        .ok()
        .and_then(|v| {
            let (a, b) = v.split_once(',')?;
            Some((a.parse().ok()?, b.parse().ok()?))
        })
        .unwrap_or((2, 5));
    let mut cap = simulate_textures(
        &[(top, 5.0), (bottom, 15.0)],
        size,
        medium,
        scheme,
        Noise::None,
        1,
    )
    .unwrap();
    if let Some(n) = std::env::var("LAMINA_PHASES")
        .ok()
        .and_then(|v| v.parse::<usize>().ok())
    {
        let mut seen: std::collections::BTreeMap<u32, usize> = Default::default();
        cap.frames.retain(|(p, _)| {
            let k = seen.entry(p.pitch_px).or_default();
            *k += 1;
            *k <= n
        });
    }
    let opts = ModelOptions {
        max_iterations: iters,
        regularization: std::env::var("LAMINA_REG")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(ModelOptions::default().regularization),
        tolerance: std::env::var("LAMINA_TOL")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(ModelOptions::default().tolerance),
        ..ModelOptions::default()
    };
    let pairs: Vec<(f64, f64)> = match a.get(5) {
        Some(list) => list
            .split(';')
            .map(|p| {
                let (x, y) = p.split_once(',').unwrap();
                (x.parse().unwrap(), y.parse().unwrap())
            })
            .collect(),
        None => [3.0, 4.0, 4.5, 5.0, 5.5, 6.0, 7.0]
            .iter()
            .flat_map(|&x| [11.0, 13.0, 14.0, 15.0, 16.0, 17.0, 19.0].map(move |y| (x, y)))
            .collect(),
    };
    {
        for (t1, t2) in pairs {
            let t = std::time::Instant::now();
            let mut sep = lamina_solver::separate::StreamingSeparator::new();
            let mut shifts: std::collections::BTreeMap<u32, Vec<[i64; 2]>> = Default::default();
            for (p, f) in &cap.frames {
                sep.push(p, f).unwrap();
                shifts.entry(p.pitch_px).or_default().push(p.shift_px);
            }
            let direct: Vec<_> = sep
                .finish()
                .unwrap()
                .into_iter()
                .map(|s| s.direct)
                .collect();
            let pitches = shifts
                .into_iter()
                .map(|(pitch_px, shifts)| lamina_solver::ratio::PitchShifts { pitch_px, shifts })
                .collect();
            let am = lamina_solver::ratio::ratio_matrix(
                &lamina_solver::ratio::RatioInputs {
                    medium,
                    candidates: vec![t1, t2],
                    pitches,
                },
                &lamina_solver::ratio::NoStore,
            )
            .unwrap();
            let init = lamina_solver::recover::recover_slices(
                &am,
                &direct,
                lamina_solver::recover::Recovery::LeastSquares,
            )
            .unwrap();
            let fit = invert(
                &cap.frames,
                &[t1, t2],
                &medium,
                Some(&init),
                &opts,
                &|| false,
                &|_, _| {},
            )
            .unwrap();
            let z0 = zncc(&fit.slices[0], &cap.scene.layers[0].radiance);
            let z1 = zncc(&fit.slices[1], &cap.scene.layers[1].radiance);
            println!(
                "{t1:5.1} {t2:5.1}  misfit {:.3e}  it {} zncc {z0:.3} {z1:.3}  {:.2}s",
                fit.relative_residual.powi(2),
                fit.iterations,
                t.elapsed().as_secs_f64()
            );
        }
    }
}
