//! Developer tool: the model-fit misfit and objective of depth pairs, as the
//! model-based depth search sees them.
//! `cargo run --release -p lamina-solver --example select_landscape -- d3|t1:K MU T1S T2S [CAP] [STALL]`
//! (`T1S`, `T2S`: comma lists; `d3`: 128² diagonal3 σ = 4 noise 0.002, `d3n:NOISE` other noise;
//! `t1:K`: Table-1 scene K).
use std::collections::BTreeMap;

use lamina_solver::Medium;
use lamina_solver::experiments::{simulate_textures, texture_pairs};
use lamina_solver::model::{ModelOptions, invert};
use lamina_solver::pattern::PhaseScheme;
use lamina_solver::ratio::{NoStore, PitchShifts, RatioInputs, ratio_matrix};
use lamina_solver::recover::{Recovery, recover_slices};
use lamina_solver::separate::StreamingSeparator;
use lamina_solver::simulate::Noise;

fn list(s: &str) -> Vec<f64> {
    s.split(',').map(|v| v.parse().unwrap()).collect()
}

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let kind = a[1].clone();
    let mu: f64 = a[2].parse().unwrap();
    let t1s = list(&a[3]);
    let t2s = list(&a[4]);
    let cap_it: usize = a.get(5).map(|v| v.parse().unwrap()).unwrap_or(100);
    let stall: f64 = a.get(6).map(|v| v.parse().unwrap()).unwrap_or(0.0);
    let (cap, medium) = if kind == "d3" || kind.starts_with("d3n:") {
        let m = Medium::new(0.9, 4.0);
        let relative_std = kind
            .strip_prefix("d3n:")
            .map(|v| v.parse().unwrap())
            .unwrap_or(0.002);
        let c = simulate_textures(
            &[(2, 5.0), (5, 15.0)],
            128,
            m,
            PhaseScheme::Diagonal3,
            Noise::Gaussian { relative_std },
            1,
        )
        .unwrap();
        (c, m)
    } else {
        let k: usize = kind.trim_start_matches("t1:").parse().unwrap();
        let (top, bottom) = texture_pairs(20, 2015)[k];
        let m = Medium::new(0.9, 24.0);
        let c = simulate_textures(
            &[(top, 5.0), (bottom, 15.0)],
            96,
            m,
            PhaseScheme::Full18,
            Noise::None,
            2015 + k as u64,
        )
        .unwrap();
        (c, m)
    };
    let mut sep = StreamingSeparator::new();
    for (p, f) in &cap.frames {
        sep.push(p, f).unwrap();
    }
    let direct: Vec<_> = sep
        .finish()
        .unwrap()
        .into_iter()
        .map(|s| s.direct)
        .collect();
    let mut per: BTreeMap<u32, Vec<[i64; 2]>> = BTreeMap::new();
    let mut sub = Vec::new();
    for (p, f) in &cap.frames {
        let e = per.entry(p.pitch_px).or_default();
        if e.len() < 3 {
            e.push(p.shift_px);
            sub.push((*p, f.clone()));
        }
    }
    let pitches: Vec<PitchShifts> = per
        .into_iter()
        .map(|(pitch_px, shifts)| PitchShifts { pitch_px, shifts })
        .collect();
    let opts = ModelOptions {
        max_iterations: cap_it,
        regularization: mu,
        stall_tolerance: stall,
        ..ModelOptions::default()
    };
    // LAMINA_WARM=T1,T2: start every fit from the converged fit there.
    let warm = std::env::var("LAMINA_WARM").ok().map(|v| {
        let d = list(&v);
        let am = ratio_matrix(
            &RatioInputs {
                medium,
                candidates: d.clone(),
                pitches: pitches.clone(),
            },
            &NoStore,
        )
        .unwrap();
        let init = recover_slices(&am, &direct, Recovery::LeastSquares).unwrap();
        let fit = invert(&sub, &d, &medium, Some(&init), &opts, &|| false, &|_, _| {}).unwrap();
        println!(
            "warm start at {d:?}: misfit {:.4e}, {} it",
            fit.relative_residual.powi(2),
            fit.iterations
        );
        fit.slices
    });
    for &t1 in &t1s {
        for &t2 in &t2s {
            let depths = [t1, t2];
            let started = std::time::Instant::now();
            let am = ratio_matrix(
                &RatioInputs {
                    medium,
                    candidates: depths.to_vec(),
                    pitches: pitches.clone(),
                },
                &NoStore,
            )
            .unwrap();
            let init = match &warm {
                Some(w) => w.clone(),
                None => recover_slices(&am, &direct, Recovery::LeastSquares).unwrap(),
            };
            let fit = invert(
                &sub,
                &depths,
                &medium,
                Some(&init),
                &opts,
                &|| false,
                &|_, _| {},
            )
            .unwrap();
            println!(
                "T {t1:6.2} {t2:6.2}  misfit {:.4e}  objective {:.4e}  it {:3}  {:.2} s",
                fit.relative_residual.powi(2),
                fit.relative_objective,
                fit.iterations,
                started.elapsed().as_secs_f64()
            );
        }
    }
}
