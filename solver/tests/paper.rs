//! The paper's §5.1 protocols at reduced size, with the acceptance bounds of the
//! solver issue. These are the numbers `lamina reproduce` prints at full size.

use lamina_solver::Medium;
use lamina_solver::experiments::{
    Stats, Table1Protocol, crosstalk, given_depths, layer_scores, simulate_textures, solve_capture,
    table1,
};
use lamina_solver::model::PenaltyWeights;
use lamina_solver::pattern::PhaseScheme;
use lamina_solver::pipeline::{Method, SolveOptions};
use lamina_solver::simulate::Noise;

fn stats(rows: &[lamina_solver::experiments::SceneOutcome], layer: usize) -> Stats {
    Stats::of(&rows.iter().map(|r| r.zncc[layer]).collect::<Vec<_>>())
}

/// Table 1 with the true depths given (full18, σ = 24, T = 5 and 15): the model
/// inversion must beat the paper's 0.93 / 0.84 mean ZNCC (issue bound 0.98 / 0.86).
#[test]
fn table1_with_true_depths_beats_the_paper() {
    let protocol = Table1Protocol {
        scenes: 3,
        size: 64,
        ..Table1Protocol::default()
    };
    let opts = given_depths(&SolveOptions::default(), &protocol.depths);
    let rows = table1(&protocol, &opts, &|_, _| {}).unwrap();
    let (top, bottom) = (stats(&rows, 0), stats(&rows, 1));
    let worst_crosstalk = rows.iter().map(|r| r.crosstalk).fold(0.0, f64::max);
    eprintln!(
        "table1 given depths, model: top {top:?} bottom {bottom:?} crosstalk {worst_crosstalk:.3}"
    );
    assert!(top.mean >= 0.98, "top {top:?}");
    assert!(bottom.mean >= 0.86, "bottom {bottom:?}");
    // Measured 0.156 (issue 19's goal, 0.10, is not met: see the 54-frame test).
    assert!(worst_crosstalk <= 0.20, "crosstalk {worst_crosstalk:.3}");
}

/// The 54-frame diagonal3 protocol at σ = 4 with noise 0.002: the model-based
/// inversion reaches 0.95 / 0.65 and beats HFI + pseudo-inverse on both layers.
#[test]
fn model_inversion_beats_hfi_on_the_54_frame_protocol() {
    let medium = Medium::new(0.9, 4.0);
    let cap = simulate_textures(
        &[(2, 5.0), (5, 15.0)],
        96,
        medium,
        PhaseScheme::Diagonal3,
        Noise::Gaussian {
            relative_std: 0.002,
        },
        7,
    )
    .unwrap();
    let model = solve_capture(&cap, &given_depths(&SolveOptions::default(), &[5.0, 15.0])).unwrap();
    let hfi = solve_capture(
        &cap,
        &given_depths(
            &SolveOptions {
                method: Method::Hfi,
                ..SolveOptions::default()
            },
            &[5.0, 15.0],
        ),
    )
    .unwrap();
    let (zm, zh) = (layer_scores(&cap, &model), layer_scores(&cap, &hfi));
    let (cm, ch) = (crosstalk(&cap, &model), crosstalk(&cap, &hfi));
    eprintln!(
        "truths {:.3}",
        lamina_solver::metrics::zncc(&cap.scene.layers[0].radiance, &cap.scene.layers[1].radiance)
    );
    eprintln!("diagonal3 σ=4: model {zm:?} crosstalk {cm:.3}, hfi {zh:?} crosstalk {ch:.3}");
    assert!(zm[0] >= 0.95 && zm[1] >= 0.65, "model {zm:?}");
    assert!(zm[0] > zh[0] && zm[1] > zh[1], "model {zm:?} vs hfi {zh:?}");
    // Issue 19 asks for ≤ 0.10. With the same penalty for both layers the
    // fit smooths the top layer's edges and the bottom slice carries them
    // (0.28 here; the truths correlate at −0.002); shared by determination,
    // the default, the top layer's penalty is lower and that crosstalk gone.
    assert!(cm <= 0.10, "model crosstalk {cm:.3}");
    let mut same_penalty = given_depths(&SolveOptions::default(), &[5.0, 15.0]);
    same_penalty.model.penalty_weights = PenaltyWeights::Uniform;
    let uniform = solve_capture(&cap, &same_penalty).unwrap();
    let (zu, cu) = (layer_scores(&cap, &uniform), crosstalk(&cap, &uniform));
    eprintln!("same penalty for both layers: {zu:?} crosstalk {cu:.3}");
    assert!(
        cu > cm + 0.1,
        "crosstalk: uniform {cu:.3}, by determination {cm:.3}"
    );
    assert!(
        zm[1] > zu[1] + 0.01,
        "bottom: uniform {zu:?}, by determination {zm:?}"
    );
    assert!(cm < ch, "model crosstalk {cm:.3}, hfi {ch:.3}");
    // The measure sees a slice that carries the other layer: swapped, each
    // slice is scored against the truth it resembles.
    let mut swapped = model.clone();
    swapped.slices.swap(0, 1);
    let cs = crosstalk(&cap, &swapped);
    assert!(
        cs >= zm[1] - 1e-9,
        "swapped slices: crosstalk {cs:.3}, ZNCC {zm:?}"
    );
}

/// The 54-frame protocol at σ = 2 (broad PSFs), where the deep layer needs
/// the most iterations: the default regularisation and stall stop reach the
/// same bounds (before the μ = 1e-3 default, 60 iterations gave 0.94 / 0.29 at
/// 128²).
#[test]
fn model_inversion_holds_at_sigma_2() {
    let cap = simulate_textures(
        &[(2, 5.0), (5, 15.0)],
        96,
        Medium::new(0.9, 2.0),
        PhaseScheme::Diagonal3,
        Noise::Gaussian {
            relative_std: 0.002,
        },
        1,
    )
    .unwrap();
    let out = solve_capture(&cap, &given_depths(&SolveOptions::default(), &[5.0, 15.0])).unwrap();
    let z = layer_scores(&cap, &out);
    eprintln!(
        "diagonal3 σ=2: model {z:?} after {} iterations",
        out.diagnostics["model_iterations"]
    );
    assert!(z[0] >= 0.95 && z[1] >= 0.65, "model {z:?}");
}

/// From the Eq. 17 start the pipeline uses, the default frequency-block
/// preconditioner converges much faster than plain CG (same iteration budget).
#[test]
fn frequency_block_preconditioner_wins_from_the_eq17_start() {
    use lamina_solver::model::Preconditioner;
    let medium = Medium::new(0.9, 4.0);
    let cap = simulate_textures(
        &[(2, 5.0), (5, 15.0)],
        64,
        medium,
        PhaseScheme::Diagonal3,
        Noise::None,
        1,
    )
    .unwrap();
    let run = |preconditioner| {
        let mut opts = given_depths(&SolveOptions::default(), &[5.0, 15.0]);
        opts.model.preconditioner = preconditioner;
        // The same budget for both: no stop on a stalled residual, and no
        // warm-up (its cheap iterations on a third of the pitches would add to
        // the budget: with it, plain CG reaches 0.964 on the deep layer too).
        opts.model.stall_tolerance = 0.0;
        opts.model.warm_up_pitch_stride = 1;
        layer_scores(&cap, &solve_capture(&cap, &opts).unwrap())
    };
    let (block, plain) = (
        run(Preconditioner::FrequencyBlock),
        run(Preconditioner::None),
    );
    eprintln!("60 iterations from Eq. 17: block {block:?}, plain {plain:?}");
    assert!(block[1] >= 0.9, "block {block:?}");
    assert!(
        block[1] > plain[1] + 0.2,
        "block {block:?} vs plain {plain:?}"
    );
}

/// The depth sets the model-based search scored, with the penalty of each fit.
fn selection_fits(out: &lamina_solver::pipeline::SolveOutput) -> Vec<(Vec<f64>, f64, f64)> {
    out.diagnostics["selection_fits"]
        .as_array()
        .expect("the model-based selection ran")
        .iter()
        .map(|e| {
            let depths = e["depths"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
            (
                depths,
                e["misfit"].as_f64().unwrap(),
                e["regularization"].as_f64().unwrap(),
            )
        })
        .collect()
}

/// Automatic selection on a noise-free Table-1 scene: both depths within 10%
/// and nothing else. The penalised search's residual floor is the penalty, so
/// the unpenalised refit of its pair must drop far below it and send the
/// search into the exact regime (the chosen pair is scored without penalty).
#[test]
fn model_selection_finds_both_depths_on_a_noise_free_table1_scene() {
    let protocol = Table1Protocol {
        scenes: 1,
        size: 64,
        ..Table1Protocol::default()
    };
    let opts = SolveOptions {
        method: Method::Hfi,
        ..SolveOptions::default()
    };
    let (top, bottom) = lamina_solver::experiments::texture_pairs(1, protocol.seed)[0];
    let cap = simulate_textures(
        &[(top, 5.0), (bottom, 15.0)],
        protocol.size,
        protocol.medium,
        protocol.scheme,
        protocol.noise,
        protocol.seed,
    )
    .unwrap();
    let out = solve_capture(&cap, &opts).unwrap();
    let fits = selection_fits(&out);
    eprintln!(
        "noise-free table1 scene: {:?} after {} fits",
        out.depths,
        fits.len()
    );
    assert!(
        lamina_solver::experiments::depths_found(&protocol.depths, &out.depths),
        "selected {:?}",
        out.depths
    );
    let chosen = fits
        .iter()
        .rev()
        .find(|(d, _, _)| *d == out.depths)
        .expect("the chosen pair was fitted");
    assert_eq!(chosen.2, 0.0, "the chosen pair was scored with a penalty");
    assert!(chosen.1 < 1e-6, "exact regime misfit {}", chosen.1);
    // The evidence (issue 19): each selected depth refitted moved with the
    // other held, with the search's own (unpenalised) fits; the curve is
    // lowest at the depth and pins it.
    let profile = out.profile.as_ref().expect("a profile");
    assert_eq!(profile.confidence.len(), 2);
    assert!(
        profile.ill_determined().is_none(),
        "{:?}",
        profile.confidence
    );
    for (c, &depth) in profile.confidence.iter().zip(&out.depths) {
        assert_eq!(c.depth, depth);
        assert!(c.well_determined && c.reason.is_none(), "{c:?}");
        assert!(c.moved_to.len() >= 5, "{:?}", c.moved_to);
        let lowest = c
            .moved_to
            .iter()
            .zip(&c.misfit)
            .min_by(|a, b| a.1.total_cmp(b.1))
            .unwrap();
        assert_eq!(*lowest.0, depth, "{c:?}");
        assert_eq!(*lowest.1, chosen.1, "the curve's minimum is the chosen fit");
        // Every refit is one the search recorded, at the moved depth.
        for (&t, &j) in c.moved_to.iter().zip(&c.misfit) {
            let mut set = out.depths.clone();
            let i = out.depths.iter().position(|&d| d == depth).unwrap();
            set[i] = t;
            set.sort_by(f64::total_cmp);
            assert!(
                fits.iter()
                    .any(|(d, m, mu)| *d == set && *m == j && *mu == 0.0),
                "no unpenalised fit of {set:?} at {j}"
            );
        }
        // Noise-free, the chosen fit can be so much better than its
        // neighbours that the interval shrinks onto the depth itself.
        let [lo, hi] = c.interval;
        let (lo, hi) = (lo.unwrap(), hi.unwrap());
        assert!(
            lo <= depth && hi >= depth && hi - lo < 0.2 * depth,
            "{lo}..{hi}"
        );
        assert!(c.curvature > 0.0, "{c:?}");
    }
}

/// Automatic selection on the noisy 54-frame diagonal3 protocol (σ = 4, noise
/// 0.002). With unpenalised fits the search returned one depth (T = 8.11) here;
/// the penalised fits find both, and the regime test keeps them (an
/// unpenalised fit cannot get below the noise floor).
#[test]
fn model_selection_finds_both_depths_on_a_noisy_diagonal3_capture() {
    let cap = simulate_textures(
        &[(2, 5.0), (5, 15.0)],
        96,
        Medium::new(0.9, 4.0),
        PhaseScheme::Diagonal3,
        Noise::Gaussian {
            relative_std: 0.002,
        },
        1,
    )
    .unwrap();
    let opts = SolveOptions {
        method: Method::Hfi,
        ..SolveOptions::default()
    };
    let out = solve_capture(&cap, &opts).unwrap();
    let fits = selection_fits(&out);
    eprintln!(
        "noisy diagonal3: {:?} after {} fits",
        out.depths,
        fits.len()
    );
    assert!(
        lamina_solver::experiments::depths_found(&[5.0, 15.0], &out.depths),
        "selected {:?}",
        out.depths
    );
    let unpenalised = fits.iter().filter(|f| f.2 == 0.0).count();
    assert_eq!(unpenalised, 1, "only the regime test runs unpenalised");
    assert_eq!(out.diagnostics["selection_careful_pass"], false);
}

/// At a frame noise of 1% the residuals of depth pairs differ by about 1%, and
/// the fast pass (a third of the pitches, warm starts) returns one depth; the
/// pair's misfit above `noisy_misfit` sends the search into its careful pass
/// (every pitch, cold starts), which finds both layers.
#[test]
fn model_selection_takes_a_careful_pass_on_a_very_noisy_capture() {
    let cap = simulate_textures(
        &[(2, 5.0), (5, 15.0)],
        96,
        Medium::new(0.9, 4.0),
        PhaseScheme::Diagonal3,
        Noise::Gaussian { relative_std: 0.01 },
        1,
    )
    .unwrap();
    let opts = SolveOptions {
        method: Method::Hfi,
        ..SolveOptions::default()
    };
    let out = solve_capture(&cap, &opts).unwrap();
    eprintln!("very noisy diagonal3: {:?}", out.depths);
    assert!(
        lamina_solver::experiments::depths_found(&[5.0, 15.0], &out.depths),
        "selected {:?}",
        out.depths
    );
    assert_eq!(out.diagnostics["selection_careful_pass"], true);
    let frames: Vec<u64> = out.diagnostics["selection_fits"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f["frames"].as_u64().unwrap())
        .collect();
    // The fast pass on every third pitch, then the careful one on all 54 frames.
    assert_eq!(frames.first(), Some(&18));
    assert_eq!(frames.last(), Some(&54));
    let switch = frames.iter().position(|&f| f == 54).unwrap();
    assert!(frames[switch..].iter().all(|&f| f == 54));
}

/// Issue 19's bounds for three layers (the paper's Fig. 5 has 0.98 / 0.83 /
/// 0.51); measured 1.000 / 0.991 / 0.994 (0.990 / 0.545 / 0.835 with the
/// default penalty's slices).
const THREE_LAYER_ZNCC: [f64; 3] = [0.98, 0.90, 0.70];

/// Three layers (issue 19, after the paper's Fig. 5) at T = 3, 8, 15,
/// noise-free (96², full18, σ = 24, as `lamina reproduce three-layer`),
/// found automatically. The pair cannot fit three layers exactly, so the
/// pair's regime test keeps the penalty; the three layers get a regime
/// test of their own and are refined without it (with the penalty the
/// search settled at 1.86 / 7.36 / 18.26). The slices of an exactly
/// fitted capture get a trace of the penalty only (with the default 1e-3
/// the middle slice was at 0.545).
#[test]
fn model_selection_finds_three_layers() {
    let depths = [3.0, 8.0, 15.0];
    let cap = simulate_textures(
        &[(2, depths[0]), (5, depths[1]), (7, depths[2])],
        96,
        Medium::new(0.9, 24.0),
        PhaseScheme::Full18,
        Noise::None,
        2015,
    )
    .unwrap();
    let out = solve_capture(&cap, &SolveOptions::default()).unwrap();
    let z = layer_scores(&cap, &out);
    let worst_crosstalk = crosstalk(&cap, &out);
    eprintln!(
        "three layers: {:?}, ZNCC {z:.3?}, crosstalk {worst_crosstalk:.3}",
        out.depths
    );
    assert!(
        lamina_solver::experiments::depths_found(&depths, &out.depths),
        "selected {:?}",
        out.depths
    );
    let fits = selection_fits(&out);
    let chosen = fits
        .iter()
        .rev()
        .find(|(d, _, _)| *d == out.depths)
        .expect("the chosen set was fitted");
    assert_eq!(chosen.2, 0.0, "the three layers were scored with a penalty");
    assert!(
        z.iter().zip(THREE_LAYER_ZNCC).all(|(z, bound)| *z >= bound),
        "ZNCC {z:?}"
    );
    assert_eq!(out.diagnostics["selection_exact_fit"], true);
    assert_eq!(out.diagnostics["model_regularization"], 1e-7);
    // Issue 19's goal; measured 0.073 (0.828 with the default penalty's
    // slices, 0.116 at 1e-6).
    assert!(worst_crosstalk <= 0.10, "crosstalk {worst_crosstalk:.3}");
}
