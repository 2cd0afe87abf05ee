//! Developer tool: the automatic solve `lamina solve --depths auto` runs (model
//! selection, model inversion), on the simulated two-layer capture of `lamina
//! bench` (builtin textures 2 and 5 at T = 5 and 15, σ = 4, diagonal3, 54 frames,
//! noise 0.002), printing the stage times, the depths, the ZNCC per layer and the
//! peak resident memory of the solve.
//!
//! `cargo run --release -p lamina-solver --example solve_1024 -- [SIZE] [given]`
//! (SIZE default 1024; `given` solves at the true depths instead of selecting).
use std::time::Instant;

use lamina_solver::Medium;
use lamina_solver::experiments::{SimulatedCapture, simulate_textures};
use lamina_solver::metrics::zncc;
use lamina_solver::pattern::PhaseScheme;
use lamina_solver::pipeline::{DepthChoice, Pipeline, SolveOptions};
use lamina_solver::ratio::NoStore;
use lamina_solver::simulate::Noise;

/// A field of `/proc/self/status` in MB (`VmHWM`, `VmRSS`), Linux only.
fn status_mb(field: &str) -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    s.lines().find_map(|l| {
        let kb: f64 = l
            .strip_prefix(field)?
            .strip_prefix(':')?
            .trim()
            .strip_suffix("kB")?
            .trim()
            .parse()
            .ok()?;
        Some(kb / 1024.0)
    })
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let size: usize = args.first().and_then(|s| s.parse().ok()).unwrap_or(1024);
    let given = args.iter().any(|a| a == "given");
    let t0 = Instant::now();
    let SimulatedCapture { scene, frames } = simulate_textures(
        &[(2, 5.0), (5, 15.0)],
        size,
        Medium::new(0.9, 4.0),
        PhaseScheme::Diagonal3,
        Noise::Gaussian {
            relative_std: 0.002,
        },
        1,
    )
    .expect("simulation");
    println!(
        "simulated {size}² ({} frames) in {:.2} s, RSS {:.0} MB",
        frames.len(),
        t0.elapsed().as_secs_f64(),
        status_mb("VmRSS").unwrap_or(f64::NAN)
    );
    // Reset the high-water mark so the solve's own peak is measured.
    let reset = std::fs::write("/proc/self/clear_refs", "5").is_ok();
    let rss_before = status_mb("VmRSS").unwrap_or(f64::NAN);
    let opts = SolveOptions {
        depths: if given {
            DepthChoice::Given(vec![5.0, 15.0])
        } else {
            DepthChoice::Auto
        },
        ..SolveOptions::default()
    };
    let started = Instant::now();
    let mut pipeline = Pipeline::new(scene.medium, opts).expect("pipeline");
    // Hand the frames over one by one, as a capture streams in (the simulated
    // capture is given up as it goes, so its memory is the pipeline's).
    for (pattern, frame) in frames {
        pipeline.push(pattern, frame).expect("push");
    }
    let push = started.elapsed().as_secs_f64();
    let out = pipeline
        .finish(&NoStore, &|| false, &|_, _, _| {})
        .expect("solve");
    let total = started.elapsed().as_secs_f64();
    let d = &out.diagnostics;
    let num = |k: &str| d.get(k).and_then(serde_json::Value::as_f64).unwrap_or(0.0);
    println!(
        "solve {total:.2} s: push {push:.2}, ratio {:.2}, select {:.2}, recover {:.2}, model {:.2} ({}+{} it, residual {:.5})",
        num("ratio_seconds"),
        num("select_seconds"),
        num("recover_seconds"),
        num("model_seconds"),
        num("model_warm_up_iterations"),
        num("model_iterations"),
        num("model_relative_residual"),
    );
    let scores: Vec<String> = scene
        .layers
        .iter()
        .map(|l| {
            let i = (0..out.depths.len())
                .min_by(|&a, &b| {
                    (out.depths[a] - l.depth_t)
                        .abs()
                        .total_cmp(&(out.depths[b] - l.depth_t).abs())
                })
                .expect("a slice");
            format!(
                "T {} -> {:.2}: ZNCC {:.4}",
                l.depth_t,
                out.depths[i],
                zncc(&l.radiance, &out.slices[i])
            )
        })
        .collect();
    println!("depths {:?}; {}", out.depths, scores.join(", "));
    println!(
        "peak RSS {:.0} MB (solve adds {:.0} MB over {rss_before:.0} MB{})",
        status_mb("VmHWM").unwrap_or(f64::NAN),
        status_mb("VmHWM").unwrap_or(f64::NAN) - rss_before,
        if reset { "" } else { "; peak not reset" }
    );
}
