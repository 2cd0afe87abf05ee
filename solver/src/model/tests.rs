//! Tests of the model-based inversion and of its operator.

use std::sync::Mutex;

use super::tests_support::*;
use super::*;
use crate::pattern::PhaseScheme;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[test]
fn adjoint_is_the_adjoint() {
    let (w, h) = (37, 29);
    let mut m = medium();
    m.psf_radius_px = 9;
    let patterns = PhaseScheme::Diagonal3.plan(&[3, 5, 8]);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    // With and without a masked border band (the operator is then M F).
    for border in [4usize, 0] {
        let op = Operator::new(&patterns, &[3.0, 9.0], &m, w, h, border).unwrap();
        let x: Vec<Vec<f32>> = (0..2)
            .map(|_| (0..w * h).map(|_| rng.random_range(-1.0..1.0)).collect())
            .collect();
        let y: Vec<Vec<f32>> = (0..patterns.len())
            .map(|_| (0..w * h).map(|_| rng.random_range(-1.0..1.0)).collect())
            .collect();
        let fx = op.forward(&x);
        let fty = op.adjoint(&y);
        let lhs: f64 = fx.iter().zip(&y).map(|(a, b)| dot(a, b)).sum();
        let rhs: f64 = x.iter().zip(&fty).map(|(a, b)| dot(a, b)).sum();
        assert!(
            (lhs - rhs).abs() <= 1e-4 * lhs.abs().max(rhs.abs()),
            "{lhs} vs {rhs}"
        );
        // The fused normal operator agrees with forward + adjoint.
        let (n, energy) = op.normal(&x);
        let n2 = op.adjoint(&fx);
        for (a, b) in n.iter().flatten().zip(n2.iter().flatten()) {
            assert!((a - b).abs() < 1e-4 * (1.0 + b.abs()));
        }
        let fx_energy: f64 = fx.iter().map(|f| dot(f, f)).sum();
        assert!((energy - fx_energy).abs() <= 1e-6 * fx_energy);
        // The streamed residual agrees with forward, subtraction and adjoint.
        let (g, r2) = op.residual(Some(&x), &|f| &y[f][..], true);
        let res: Vec<Vec<f32>> = y
            .iter()
            .zip(&fx)
            .map(|(b, m)| {
                let mut r: Vec<f32> = b.iter().zip(m).map(|(&u, &v)| u - v).collect();
                op.mask_border(&mut r);
                r
            })
            .collect();
        let g2 = op.adjoint(&res);
        for (a, b) in g.expect("asked").iter().flatten().zip(g2.iter().flatten()) {
            assert!((a - b).abs() < 1e-4 * (1.0 + b.abs()));
        }
        let res_energy: f64 = res.iter().map(|f| dot(f, f)).sum();
        assert!((r2 - res_energy).abs() <= 1e-6 * res_energy);
        if border > 0 {
            assert!(
                fx[0][0] == 0.0 && fx[0][w * h - 1] == 0.0,
                "border is masked"
            );
            continue;
        }
        // Pad and fold are adjoint.
        let xp = op.pad(&x[0]);
        let g: Vec<f32> = (0..xp.len()).map(|_| rng.random_range(-1.0..1.0)).collect();
        let (a, b) = (dot(&xp, &g), dot(&x[0], &op.fold(&g)));
        assert!((a - b).abs() < 1e-6 * a.abs().max(1.0));
    }
}

#[test]
fn forward_operator_matches_forward_model() {
    let (truth, frames) = capture(40, 36, &[5.0, 15.0]);
    let misfit = relative_misfit(&frames, &[5.0, 15.0], &medium(), &truth).unwrap();
    assert!(misfit < 1e-9, "misfit {misfit}");
    let zeros = vec![Plane::zeros(40, 36); 2];
    let m0 = relative_misfit(&frames, &[5.0, 15.0], &medium(), &zeros).unwrap();
    assert!((m0 - 1.0).abs() < 1e-12);
}

#[test]
fn recovers_two_layers_with_true_depths() {
    let depths = [5.0, 15.0];
    let (truth, frames) = capture(64, 64, &depths);
    // From a zero start plain CG is the faster choice (module docs); the
    // default preconditioner is tested from the Eq. 17 start the pipeline uses.
    let opts = ModelOptions {
        preconditioner: Preconditioner::None,
        ..ModelOptions::default()
    };
    let fit = invert(
        &frames,
        &depths,
        &medium(),
        None,
        &opts,
        &|| false,
        &|_, _| {},
    )
    .unwrap();
    let (z0, z1) = (
        zncc(&fit.slices[0], &truth[0]),
        zncc(&fit.slices[1], &truth[1]),
    );
    eprintln!(
        "iterations {} residual {:.2e} zncc {z0:.4} {z1:.4}",
        fit.iterations, fit.relative_residual
    );
    assert!(z0 >= 0.95, "top zncc {z0}");
    assert!(z1 >= 0.8, "bottom zncc {z1}");
    // From the zero start the relative residual starts at 1.
    assert!(fit.relative_residual < 0.01, "{}", fit.relative_residual);
    // Starting from the (perturbed) truth converges at least as well.
    let init: Vec<Plane> = truth
        .iter()
        .map(|t| {
            let mut p = t.clone();
            p.scale(0.8);
            p
        })
        .collect();
    let fit2 = invert(
        &frames,
        &depths,
        &medium(),
        Some(&init),
        &opts,
        &|| false,
        &|_, _| {},
    )
    .unwrap();
    assert!(zncc(&fit2.slices[0], &truth[0]) >= z0 - 0.01);
    // Non-negative variant.
    let nn = ModelOptions {
        non_negative: true,
        ..opts
    };
    let fit3 = invert(
        &frames,
        &depths,
        &medium(),
        None,
        &nn,
        &|| false,
        &|_, _| {},
    )
    .unwrap();
    assert!(fit3.slices.iter().all(|s| s.min() >= 0.0));
    assert!(zncc(&fit3.slices[0], &truth[0]) >= 0.95);
}

#[test]
fn stall_rule_compares_the_last_three_iterations() {
    // 1% per iteration over the last three: not stalled at 2e-3.
    let falling = [1.0, 0.5, 1.03 * 1.03 * 1.03, 1.03 * 1.03, 1.03, 1.0];
    assert!(!stalled(&falling, 2e-3));
    // 0.1% per iteration: stalled.
    let flat = [1.0, 1.003, 1.002, 1.001, 1.0];
    assert!(stalled(&flat, 2e-3));
    assert!(!stalled(&flat, 0.0), "0 disables the rule");
    assert!(!stalled(&flat[..3], 2e-3), "too short a history");
    // A residual that rises (numerical noise at the floor) is stalled.
    assert!(stalled(&[1.0, 0.99, 0.99, 0.99, 0.995], 2e-3));
}

/// The stall stop ends the fit at the noise floor: well before the cap,
/// with the residual a long run reaches.
#[test]
fn inversion_stops_when_the_residual_stalls() {
    let depths = [5.0, 15.0];
    let (_, frames) = capture_noisy(48, 48, &depths, 0.002);
    let run = |opts: &ModelOptions| {
        invert(
            &frames,
            &depths,
            &medium(),
            None,
            opts,
            &|| false,
            &|_, _| {},
        )
        .unwrap()
    };
    let long = ModelOptions {
        max_iterations: 150,
        preconditioner: Preconditioner::None,
        stall_tolerance: 0.0,
        ..ModelOptions::default()
    };
    let full = run(&long);
    let stopped = run(&ModelOptions {
        stall_tolerance: 2e-3,
        ..long
    });
    eprintln!(
        "stall stop after {} iterations, residual {:.4e} vs {:.4e} after {}",
        stopped.iterations, stopped.relative_residual, full.relative_residual, full.iterations
    );
    assert!(stopped.iterations + 20 < full.iterations, "never stalled");
    assert!(
        stopped.relative_residual <= 1.05 * full.relative_residual,
        "stopped early: {} vs {}",
        stopped.relative_residual,
        full.relative_residual
    );
    assert!(stalled(&stopped.residual_history, 2e-3));
}

#[test]
fn warm_up_fits_every_third_pitch_of_a_full_capture_only() {
    let plan = |pitches: &[u32]| -> Vec<(CheckerPattern, Plane)> {
        PhaseScheme::Diagonal3
            .plan(pitches)
            .into_iter()
            .map(|p| (p, Plane::zeros(4, 4)))
            .collect()
    };
    let pitches_of = |f: &[(CheckerPattern, Plane)]| -> Vec<u32> {
        let mut p: Vec<u32> = f.iter().map(|(p, _)| p.pitch_px).collect();
        p.dedup();
        p
    };
    let all: Vec<u32> = (3..=20).collect();
    let opts = ModelOptions::default();
    let sub = warm_up_frames(&plan(&all), &opts).expect("a warm-up on 18 pitches");
    assert_eq!(pitches_of(&sub), vec![3, 6, 9, 12, 15, 18]);
    assert_eq!(sub.len(), 18, "all three phases of each kept pitch");
    let every_other = ModelOptions {
        warm_up_pitch_stride: 2,
        ..opts
    };
    let sub = warm_up_frames(&plan(&all), &every_other).unwrap();
    assert_eq!(pitches_of(&sub), (3..=20).step_by(2).collect::<Vec<_>>());
    // Never fewer than six pitches: 17 allow a stride of 2 only, 11 none.
    let sub = warm_up_frames(&plan(&all[..17]), &opts).unwrap();
    assert_eq!(pitches_of(&sub).len(), 9);
    assert!(warm_up_frames(&plan(&all[..11]), &opts).is_none());
    // Off, or nothing to iterate.
    let off = ModelOptions {
        warm_up_pitch_stride: 1,
        ..opts
    };
    assert!(warm_up_frames(&plan(&all), &off).is_none());
    let none = ModelOptions {
        max_iterations: 0,
        ..opts
    };
    assert!(warm_up_frames(&plan(&all), &none).is_none());
    // 0 is refused.
    let (_, frames) = capture(24, 24, &[5.0]);
    let zero = ModelOptions {
        warm_up_pitch_stride: 0,
        ..opts
    };
    let err = invert(
        &frames,
        &[5.0],
        &medium(),
        None,
        &zero,
        &|| false,
        &|_, _| {},
    )
    .unwrap_err();
    assert!(err.to_string().contains("warm_up_pitch_stride"), "{err}");
}

/// The warm-up on a third of the pitches leaves the full fit a few
/// iterations to the same residual, and the progress counts on across both.
#[test]
fn warm_up_reaches_the_residual_of_the_full_fit_in_fewer_full_iterations() {
    let depths = [5.0, 15.0];
    let (truth, frames) = capture_noisy(48, 48, &depths, 0.002);
    let run = |stride: usize| {
        let seen = Mutex::new(Vec::new());
        let fit = invert(
            &frames,
            &depths,
            &medium(),
            None,
            &ModelOptions {
                max_iterations: 200,
                preconditioner: Preconditioner::None,
                warm_up_pitch_stride: stride,
                ..ModelOptions::default()
            },
            &|| false,
            &|it, _| seen.lock().unwrap().push(it),
        )
        .unwrap();
        (fit, seen.into_inner().unwrap())
    };
    let (cold, _) = run(1);
    let (warm, seen) = run(3);
    eprintln!(
        "without warm-up {} iterations, residual {:.5e}; with {}+{}, {:.5e}",
        cold.iterations,
        cold.relative_residual,
        warm.warm_up_iterations,
        warm.iterations,
        warm.relative_residual
    );
    assert_eq!(cold.warm_up_iterations, 0);
    assert!(warm.warm_up_iterations > 0);
    assert!(
        2 * warm.iterations < cold.iterations,
        "{} full iterations after the warm-up, {} without",
        warm.iterations,
        cold.iterations
    );
    assert!(
        (warm.relative_residual / cold.relative_residual - 1.0).abs() < 0.01,
        "{} vs {}",
        warm.relative_residual,
        cold.relative_residual
    );
    for (a, b) in warm.slices.iter().zip(&truth) {
        assert!(zncc(a, b) > 0.9, "zncc {}", zncc(a, b));
    }
    // The history is the full fit's; progress runs 1, 2, … over both.
    assert_eq!(warm.residual_history.len(), warm.iterations + 1);
    let total = warm.warm_up_iterations + warm.iterations;
    assert_eq!(seen, (1..=total).collect::<Vec<_>>());
}

/// The reported residual agrees with an independent evaluation of the
/// forward model at the fitted slices (with and without a border band), and
/// the objective adds the gradient penalty to it.
#[test]
fn reported_residual_and_objective_match_an_independent_evaluation() {
    let depths = [5.0, 15.0];
    let (_, frames) = capture_noisy(48, 48, &depths, 0.002);
    let fit_with = |mu: f64, border: usize| {
        invert(
            &frames,
            &depths,
            &medium(),
            None,
            &ModelOptions {
                max_iterations: 8,
                regularization: mu,
                ignore_border_px: border,
                ..ModelOptions::default()
            },
            &|| false,
            &|_, _| {},
        )
        .unwrap()
    };
    for (mu, border) in [(0.0, 0), (1e-3, 0), (1e-3, 6)] {
        let fit = fit_with(mu, border);
        let misfit =
            relative_misfit_inside(&frames, &depths, &medium(), &fit.slices, border).unwrap();
        let reported = fit.relative_residual.powi(2);
        assert!(
            (misfit - reported).abs() <= 1e-3 * reported,
            "μ {mu}, border {border}: reported {reported:.6e}, evaluated {misfit:.6e}"
        );
        if mu == 0.0 {
            assert_eq!(fit.relative_objective, reported);
        } else {
            assert!(
                fit.relative_objective > 1.01 * reported,
                "penalty missing: {} vs {reported}",
                fit.relative_objective
            );
        }
    }
    // The border band is left out: the inside misfit differs from the whole one.
    let fit = fit_with(1e-3, 0);
    let whole = relative_misfit(&frames, &depths, &medium(), &fit.slices).unwrap();
    let inside = relative_misfit_inside(&frames, &depths, &medium(), &fit.slices, 6).unwrap();
    assert!((whole - inside).abs() > 1e-3 * whole, "{whole} vs {inside}");
}

/// The same frames give the same slices bit for bit, whatever the number
/// of threads: sums are taken in a fixed order (a conservator re-solving
/// a capture must get the same picture).
#[test]
fn inversion_is_deterministic_across_thread_counts() {
    let depths = [5.0, 15.0];
    let (_, frames) = capture(40, 36, &depths);
    let opts = ModelOptions {
        max_iterations: 15,
        ..ModelOptions::default()
    };
    let solve = |threads: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| {
                invert(
                    &frames,
                    &depths,
                    &medium(),
                    None,
                    &opts,
                    &|| false,
                    &|_, _| {},
                )
                .unwrap()
            })
    };
    let one = solve(1);
    for threads in [3, 5] {
        let other = solve(threads);
        assert_eq!(one.iterations, other.iterations);
        for (a, b) in one.slices.iter().zip(&other.slices) {
            assert!(
                a.data
                    .iter()
                    .zip(&b.data)
                    .all(|(x, y)| x.to_bits() == y.to_bits()),
                "slices differ between 1 and {threads} threads"
            );
        }
    }
}

#[test]
fn cancel_and_bad_input() {
    let (_, frames) = capture(24, 20, &[5.0]);
    let r = invert(
        &frames,
        &[5.0],
        &medium(),
        None,
        &ModelOptions::default(),
        &|| true,
        &|_, _| {},
    );
    assert!(matches!(r, Err(SolverError::Cancelled)));
    let bad = vec![Plane::zeros(23, 20)];
    assert!(
        invert(
            &frames,
            &[5.0],
            &medium(),
            Some(&bad),
            &ModelOptions::default(),
            &|| false,
            &|_, _| {}
        )
        .is_err()
    );
    assert!(
        invert(
            &[],
            &[5.0],
            &medium(),
            None,
            &ModelOptions::default(),
            &|| false,
            &|_, _| {}
        )
        .is_err()
    );
}

/// Each layer's share of the penalty: the least determined layer keeps `λ`,
/// a better determined one gets the inverse ratio of the curvatures, raised
/// toward `λ` as the warm-up's residual approaches the noisy level.
#[test]
fn penalty_shares_follow_the_layers_determination_and_the_noise() {
    let curvature = vec![vec![4.0f32; 10], vec![1.0; 10]];
    let by = PenaltyWeights::default();
    assert_eq!(penalty_weights(&curvature, by, None), vec![0.25, 1.0]);
    // (0.003 / 0.012)² = 0.0625 stays below the share.
    assert_eq!(
        penalty_weights(&curvature, by, Some(0.003)),
        vec![0.25, 1.0]
    );
    // (0.009 / 0.012)² = 0.5625 is the floor.
    let noisy = penalty_weights(&curvature, by, Some(0.009));
    assert!(
        (noisy[0] - 0.5625).abs() < 1e-12 && noisy[1] == 1.0,
        "{noisy:?}"
    );
    assert_eq!(penalty_weights(&curvature, by, Some(0.05)), vec![1.0, 1.0]);
    assert_eq!(
        penalty_weights(&curvature, PenaltyWeights::Uniform, None),
        vec![1.0, 1.0]
    );
    // One layer, or a layer the frames do not see, keeps the full penalty.
    assert_eq!(penalty_weights(&curvature[..1], by, None), vec![1.0]);
    let blind = vec![vec![4.0f32; 10], vec![0.0; 10]];
    assert_eq!(penalty_weights(&blind, by, None), vec![1.0, 1.0]);
}

/// The fit reports the shares it used, and a uniform fit's are all 1.
#[test]
fn a_two_layer_fit_reports_a_smaller_share_for_the_shallow_layer() {
    let depths = [5.0, 15.0];
    let (_, frames) = capture_noisy(48, 48, &depths, 0.002);
    let fit_frames = |frames: &[(CheckerPattern, Plane)], weights| {
        let opts = ModelOptions {
            penalty_weights: weights,
            ..ModelOptions::default()
        };
        invert(
            frames,
            &depths,
            &medium(),
            None,
            &opts,
            &|| false,
            &|_, _| {},
        )
        .unwrap()
    };
    let fit = |weights| fit_frames(&frames, weights);
    let by = fit(PenaltyWeights::default());
    let shares = by.penalty_shares;
    assert_eq!(shares.len(), 2);
    assert!(
        shares[0] < 0.5 && shares[1] == 1.0,
        "{shares:?} after {}+{} iterations, residual {:.2e}",
        by.warm_up_iterations,
        by.iterations,
        by.relative_residual
    );
    assert_eq!(fit(PenaltyWeights::Uniform).penalty_shares, vec![1.0, 1.0]);
    // Noisy frames (the warm-up's residual above 0.012) get the full
    // penalty on every layer again.
    let (_, noisy) = capture_noisy(48, 48, &depths, 0.03);
    let fit = fit_frames(&noisy, PenaltyWeights::default());
    assert!(fit.relative_residual > 0.012, "{}", fit.relative_residual);
    assert_eq!(fit.penalty_shares, vec![1.0, 1.0]);
}
