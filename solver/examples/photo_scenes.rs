//! Developer tool: the solver on two-layer scenes of photographs (scikit-image's
//! sample data, see `tests/photos/mod.rs`), with the issue-19 protocols.
//! `cargo run --release -p lamina-solver --example photo_scenes -- PROTOCOL [given] [PAIR…]`
//! PROTOCOL: `t1` (Table 1: 96², σ = 24, full18, noise-free) or `s4` (54
//! frames: 128², σ = 4, diagonal3, noise 0.002); `given` gives the true depths
//! T = 5, 15. PAIR: indices into `PHOTO_PAIRS` (default all).
//! Prints per scene the depths, ZNCC per layer, the crosstalk (largest |ZNCC|
//! of a slice with another layer's truth) and the selection's confidence.
//! Env: LAMINA_PHOTO_SIZE; the search's fits LAMINA_SEL_MU, LAMINA_SEL_CAP,
//! LAMINA_SEL_SEED=T1,T2; the final fit's LAMINA_MODEL_MU, LAMINA_MODEL_CAP,
//! LAMINA_MODEL_STALL; LAMINA_UNIFORM=1: the same penalty for every layer
//! (search and final fit); LAMINA_SEL_UNIFORM=1: only the search's fits.
#[path = "../tests/photos/mod.rs"]
mod photos;

use lamina_solver::Medium;
use lamina_solver::experiments::{
    crosstalk, depths_found, given_depths, layer_scores, simulate_planes, solve_capture,
};
use lamina_solver::pattern::PhaseScheme;
use lamina_solver::pipeline::SolveOptions;
use lamina_solver::simulate::Noise;

/// A setting from the environment, when set and parseable.
fn env<T: std::str::FromStr>(key: &str) -> Option<T> {
    std::env::var(key).ok().and_then(|v| v.parse().ok())
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let protocol = args.first().map(String::as_str).unwrap_or("t1");
    let given = args.iter().any(|a| a == "given");
    let picked: Vec<usize> = args.iter().filter_map(|a| a.parse().ok()).collect();
    let (size, medium, scheme, noise) = match protocol {
        "t1" => (96, Medium::new(0.9, 24.0), PhaseScheme::Full18, Noise::None),
        "s4" => (
            128,
            Medium::new(0.9, 4.0),
            PhaseScheme::Diagonal3,
            Noise::Gaussian {
                relative_std: 0.002,
            },
        ),
        other => panic!("unknown protocol {other} (t1 or s4)"),
    };
    let size = env("LAMINA_PHOTO_SIZE").unwrap_or(size);
    let truth = [5.0, 15.0];
    let mut opts = SolveOptions::default();
    if let Some(mu) = env("LAMINA_SEL_MU") {
        opts.model_selection.fit_regularization = mu;
    }
    if std::env::var("LAMINA_UNIFORM").is_ok() {
        opts.model.penalty_weights = lamina_solver::model::PenaltyWeights::Uniform;
        opts.model_selection.fit_penalty_weights = lamina_solver::model::PenaltyWeights::Uniform;
    }
    if std::env::var("LAMINA_SEL_UNIFORM").is_ok() {
        opts.model_selection.fit_penalty_weights = lamina_solver::model::PenaltyWeights::Uniform;
    }
    if let Some(cap) = env("LAMINA_SEL_CAP") {
        opts.model_selection.fit_iterations = cap;
    }
    if let Some(mu) = env("LAMINA_MODEL_MU") {
        opts.model.regularization = mu;
    }
    if let Some(cap) = env("LAMINA_MODEL_CAP") {
        opts.model.max_iterations = cap;
    }
    if let Some(stall) = env("LAMINA_MODEL_STALL") {
        opts.model.stall_tolerance = stall;
    }
    if let Ok(v) = std::env::var("LAMINA_SEL_SEED") {
        let t: Vec<f64> = v.split(',').map(|x| x.parse().unwrap()).collect();
        opts.model_selection.seed_pairs = vec![[t[0], t[1]]];
    }
    if given {
        opts = given_depths(&opts, &truth);
    }
    let (mut found, mut bottoms) = (0, Vec::new());
    let pairs: Vec<usize> = if picked.is_empty() {
        (0..photos::PHOTO_PAIRS.len()).collect()
    } else {
        picked
    };
    for &k in &pairs {
        let (top, bottom) = photos::PHOTO_PAIRS[k];
        let layers = [
            (photos::photo(top, size), truth[0]),
            (photos::photo(bottom, size), truth[1]),
        ];
        let cap = simulate_planes(&layers, medium, scheme, noise, 2015 + k as u64).unwrap();
        let started = std::time::Instant::now();
        let out = solve_capture(&cap, &opts).unwrap();
        let secs = started.elapsed().as_secs_f64();
        let z = layer_scores(&cap, &out);
        let crosstalk = crosstalk(&cap, &out);
        let ok = depths_found(&truth, &out.depths);
        found += ok as usize;
        bottoms.push(*z.last().unwrap());
        let confidence = out
            .diagnostics
            .get("selection_confidence")
            .and_then(|c| c.as_array())
            .map(|c| {
                c.iter()
                    .map(|d| {
                        format!(
                            "[T {:.2} {} curv {:.3e} int {}..{}]",
                            d["depth"].as_f64().unwrap_or(f64::NAN),
                            if d["well_determined"] == true {
                                "ok"
                            } else {
                                "ILL"
                            },
                            d["curvature"].as_f64().unwrap_or(f64::NAN),
                            d["interval"][0],
                            d["interval"][1]
                        )
                    })
                    .collect::<Vec<_>>()
                    .join(" ")
            })
            .unwrap_or_default();
        if std::env::var("LAMINA_PHOTO_TRACE").is_ok() {
            for e in out.diagnostics["selection_fits"].as_array().unwrap() {
                println!(
                    "  {} {:.4e} mu {}",
                    e["depths"],
                    e["misfit"].as_f64().unwrap(),
                    e["regularization"]
                );
            }
        }
        if std::env::var("LAMINA_PHOTO_CURVES").is_ok() {
            println!("{:#}", out.diagnostics["selection_confidence"]);
            println!("{}", out.diagnostics["selection_by_layer_count"]);
        }
        println!(
            "{k} {top:>14} / {bottom:<11} {} T {:5.2?}  zncc {:.3?}  crosstalk {crosstalk:.3}  {secs:5.1} s {confidence}",
            if ok { "ok  " } else { "MISS" },
            out.depths,
            z
        );
    }
    let mean = bottoms.iter().sum::<f64>() / bottoms.len() as f64;
    let worst = bottoms.iter().copied().fold(f64::INFINITY, f64::min);
    println!(
        "found {found}/{}; bottom ZNCC mean {mean:.3}, worst {worst:.3}",
        pairs.len()
    );
}
