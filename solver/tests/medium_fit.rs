//! Issue 22, "Real media are not the analytic model": the medium's PSF family
//! fitted from the capture. A Monte Carlo slab (Henyey–Greenstein g = 0.9,
//! `lamina-montecarlo`) is solved far better with the fitted medium than with
//! the analytic σ = 4; an analytic capture is fitted with a PSF close to its
//! own; `Medium` reads manifests written before the family existed.
use lamina_montecarlo::render::{LayeredScene, SceneLayer};
use lamina_montecarlo::textures::NaturalTexture;
use lamina_montecarlo::{PixelKernel, SlabMedium, SlabRun, monte_carlo_psf};
use lamina_solver::Medium;
use lamina_solver::medium_fit::MediumFitOptions;
use lamina_solver::metrics::zncc;
use lamina_solver::pattern::{CheckerPattern, PhaseScheme, default_pitches};
use lamina_solver::pipeline::{DepthChoice, MediumChoice, Pipeline, SolveOptions, SolveOutput};
use lamina_solver::plane::Plane;
use lamina_solver::psf::{CoreTailPsf, PsfFamily, depth_psf};
use lamina_solver::ratio::NoStore;
use lamina_solver::select::depths_at_edge;
use lamina_solver::simulate::{Noise, add_noise};

const SIZE: usize = 64;
const DEPTHS: [f64; 2] = [5.0, 15.0];

/// A two-layer capture (piecewise-smooth over 1/f noise) rendered with
/// `kernels`, the design's 54 frames, noise 0.002, and its two truths.
fn capture(kernels: [PixelKernel; 2]) -> (Vec<(CheckerPattern, Plane)>, [Plane; 2]) {
    capture_of(
        SIZE,
        [NaturalTexture::PiecewiseSmooth, NaturalTexture::Pink],
        [100, 101, 7],
        kernels,
    )
}

/// A `size`² two-layer capture of `textures` (top, bottom) rendered with
/// `kernels`, the design's 54 frames, noise 0.002; `seeds`: the textures' and
/// the noise's.
fn capture_of(
    size: usize,
    textures: [NaturalTexture; 2],
    seeds: [u64; 3],
    kernels: [PixelKernel; 2],
) -> (Vec<(CheckerPattern, Plane)>, [Plane; 2]) {
    let plan = PhaseScheme::Diagonal3.plan(&default_pitches());
    let domain = size + 2 * LayeredScene::margin_for(32);
    let layers = kernels
        .into_iter()
        .zip(textures)
        .enumerate()
        .map(|(i, (kernel, texture))| SceneLayer {
            kernel,
            radiance: texture.render(domain, domain, seeds[i]),
        })
        .collect();
    let scene = LayeredScene::new(size, size, layers).unwrap();
    let mut frames = scene.render_capture(&plan);
    add_noise(
        &mut frames,
        Noise::Gaussian {
            relative_std: 0.002,
        },
        seeds[2],
    )
    .unwrap();
    (
        plan.into_iter().zip(frames).collect(),
        [scene.truth(0), scene.truth(1)],
    )
}

fn solve(
    frames: &[(CheckerPattern, Plane)],
    medium: Medium,
    choice: MediumChoice,
    depths: DepthChoice,
) -> SolveOutput {
    let opts = SolveOptions {
        medium: choice,
        depths,
        ..SolveOptions::default()
    };
    let mut p = Pipeline::new(medium, opts).unwrap();
    for (pat, f) in frames {
        p.push(*pat, f.clone()).unwrap();
    }
    p.finish(&NoStore, &|| false, &|_, _, _| {}).unwrap()
}

/// ZNCC of the deepest slice with the bottom truth.
fn bottom_zncc(out: &SolveOutput, truths: &[Plane; 2]) -> f64 {
    zncc(out.slices.last().unwrap(), &truths[1])
}

/// The fit with a third of its default shape-search evaluations (20 per
/// start): the suite's time, not the measured results (`examples/mc_scenes`
/// runs the defaults).
fn quick_fit() -> MediumFitOptions {
    MediumFitOptions {
        evaluations_per_start: 20,
        ..MediumFitOptions::default()
    }
}

fn operator_medium() -> Medium {
    Medium::new(0.9, 4.0)
}

#[test]
fn the_fitted_medium_recovers_the_bottom_layer_of_a_monte_carlo_slab() {
    let slab = SlabMedium {
        g: 0.9,
        ..SlabMedium::ISSUE_22
    };
    let run = SlabRun {
        photons: 100_000,
        ..SlabRun::default()
    };
    let kernels = DEPTHS.map(|t| monte_carlo_psf(&slab, t, 32, &run).kernel);
    let (frames, truths) = capture(kernels);
    let analytic = solve(
        &frames,
        operator_medium(),
        MediumChoice::Given,
        DepthChoice::Given(DEPTHS.to_vec()),
    );
    let fitted = solve(
        &frames,
        operator_medium(),
        MediumChoice::Fit(quick_fit()),
        DepthChoice::Auto,
    );
    let fit = fitted.medium_fit.as_ref().expect("a fit");
    assert_eq!(fitted.medium, fit.medium);
    assert!(fit.trials.len() > 3, "{} media tried", fit.trials.len());
    assert_eq!(fitted.depths.len(), 2, "depths {:?}", fitted.depths);
    assert!(
        depths_at_edge(&SolveOptions::default().candidates, &fitted.depths).is_empty(),
        "{:?}",
        fitted.depths
    );
    let (before, after) = (
        bottom_zncc(&analytic, &truths),
        bottom_zncc(&fitted, &truths),
    );
    let top = zncc(&fitted.slices[0], &truths[0]);
    // The issue's acceptance: top >= 0.90, bottom >= 0.60.
    assert!(
        top >= 0.90 && after >= 0.60,
        "top {top:.3}, bottom {after:.3} fitted ({:?}); bottom {before:.3} with σ = 4",
        fit.medium.psf_family
    );
    assert!(
        after > before + 0.3,
        "bottom {before:.3} with σ = 4, {after:.3} fitted"
    );
    // A scan reuses the fitted medium as given: the same depths solve the same.
    let reused = solve(
        &frames,
        fitted.medium,
        MediumChoice::Given,
        DepthChoice::Given(fitted.depths.clone()),
    );
    assert!(reused.medium_fit.is_none());
    assert!((bottom_zncc(&reused, &truths) - after).abs() < 1e-6);
}

/// g = 0.95, the second scene of `examples/mc_scenes.rs` (128², 1/f noise
/// over piecewise-smooth): the core-tail shapes fitted at the held pairs
/// explain the crop far better than Eq. 4 (misfit 2.4e-5 against 1.7e-4), but
/// the confirming selections searched from the Eq. 12 valley ended at (2.41)
/// alone and (4.81, 39.61), 1e-3 and worse; Eq. 4 was kept and the pipeline
/// returned three depths with a bottom ZNCC of −0.960. Seeded with the held
/// pair, the confirmation keeps a fitted shape.
#[test]
fn a_fitted_shape_is_confirmed_at_the_pair_it_was_fitted_for() {
    let slab = SlabMedium {
        g: 0.95,
        ..SlabMedium::ISSUE_22
    };
    let kernels = DEPTHS.map(|t| monte_carlo_psf(&slab, t, 32, &SlabRun::default()).kernel);
    let (frames, truths) = capture_of(
        128,
        [NaturalTexture::Pink, NaturalTexture::PiecewiseSmooth],
        [102, 103, 102],
        kernels,
    );
    let out = solve(
        &frames,
        operator_medium(),
        MediumChoice::Fit(quick_fit()),
        DepthChoice::Auto,
    );
    let fit = out.medium_fit.as_ref().expect("a fit");
    assert!(
        matches!(fit.medium.psf_family, PsfFamily::CoreTail(_)),
        "the given medium was kept: {:?}",
        fit.trials
            .iter()
            .filter(|t| t.stage != "search")
            .map(|t| (t.stage.as_str(), t.misfit, t.depths.clone()))
            .collect::<Vec<_>>()
    );
    // Not scored worse than at the pair it was fitted at (the two fits'
    // settings differ a little: the shape search's run a fixed count).
    let held_best = fit
        .trials
        .iter()
        .filter(|t| t.stage == "best" && t.medium == fit.medium)
        .map(|t| t.misfit)
        .fold(f64::INFINITY, f64::min);
    assert!(
        fit.model_misfit <= 2.0 * held_best,
        "confirmed at {:.3e} ({:?}), {held_best:.3e} at the held pair",
        fit.model_misfit,
        fit.depths
    );
    assert_eq!(out.depths.len(), 2, "depths {:?}", out.depths);
    assert!(
        depths_at_edge(&SolveOptions::default().candidates, &out.depths).is_empty(),
        "{:?}",
        out.depths
    );
    let (top, bottom) = (zncc(&out.slices[0], &truths[0]), bottom_zncc(&out, &truths));
    assert!(
        top >= 0.90 && bottom >= 0.60,
        "top {top:.3}, bottom {bottom:.3} at {:?} ({:?})",
        out.depths,
        fit.medium.psf_family
    );
}

/// Relative L2 distance of two kernels.
fn kernel_distance(a: &[f64], b: &[f64]) -> f64 {
    let num: f64 = a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum();
    let den: f64 = b.iter().map(|y| y * y).sum();
    (num / den).sqrt()
}

/// Needs the fit's full shape search (with a third of it, it failed: this
/// asks for the shape itself, not only the slices): two minutes, so not in
/// the suite's run; `cargo test --release -p lamina-solver --test
/// integration -- --ignored medium_fit`.
#[test]
#[ignore = "two minutes: the full shape search (run with --ignored)"]
fn an_analytic_capture_is_fitted_with_a_psf_close_to_its_own() {
    // Rendered with a core-tail PSF the coarse grid does not hold: the fit
    // must find the shape from the data.
    let truth = operator_medium().with_family(PsfFamily::CoreTail(CoreTailPsf {
        core_px: 0.25,
        core_growth: 1.3,
        tail_px: 1.0,
        tail_growth: 1.3,
        tail_weight: 0.45,
        weight_growth: 0.0,
    }));
    let kernels = DEPTHS.map(|t| {
        let k = depth_psf(t, &truth).unwrap();
        PixelKernel {
            radius: k.radius,
            values: k.values.clone(),
        }
    });
    let true_kernels = kernels.clone();
    let (frames, truths) = capture(kernels);
    let out = solve(
        &frames,
        operator_medium(),
        MediumChoice::Fit(MediumFitOptions::default()),
        DepthChoice::Auto,
    );
    assert_eq!(out.depths.len(), 2, "depths {:?}", out.depths);
    for (i, &t) in out.depths.iter().enumerate() {
        let fitted = depth_psf(t, &out.medium).unwrap();
        let d = kernel_distance(&fitted.values, &true_kernels[i].values);
        assert!(
            d < 0.25,
            "layer {i}: the fitted PSF at T = {t} is {d:.3} from the truth ({:?})",
            out.medium.psf_family
        );
    }
    assert!(bottom_zncc(&out, &truths) > 0.6);
}

/// Frames rendered with the solver's own Eq. 4–5 PSF (σ = 4, q = 0.9): the
/// fitted medium (core-tail or Eq. 4 itself, whichever the selection's misfit
/// prefers) recovers the layers as well as the true medium does.
#[test]
fn fitting_the_medium_does_not_regress_on_an_analytic_capture() {
    let kernels = DEPTHS.map(|t| {
        let k = depth_psf(t, &operator_medium()).unwrap();
        PixelKernel {
            radius: k.radius,
            values: k.values.clone(),
        }
    });
    let (frames, truths) = capture(kernels);
    let given = solve(
        &frames,
        operator_medium(),
        MediumChoice::Given,
        DepthChoice::Auto,
    );
    let fitted = solve(
        &frames,
        operator_medium(),
        MediumChoice::Fit(quick_fit()),
        DepthChoice::Auto,
    );
    assert_eq!(fitted.depths.len(), 2, "depths {:?}", fitted.depths);
    let z = |out: &SolveOutput| {
        (
            zncc(&out.slices[0], &truths[0]),
            zncc(out.slices.last().unwrap(), &truths[1]),
        )
    };
    let ((gt, gb), (ft, fb)) = (z(&given), z(&fitted));
    assert!(
        ft >= gt - 0.02 && fb >= gb - 0.05,
        "given medium {gt:.3} / {gb:.3}, fitted {ft:.3} / {fb:.3} ({:?})",
        fitted.medium.psf_family
    );
}

#[test]
fn media_written_before_the_psf_family_read_as_eq_4() {
    let old =
        r#"{"q": 0.9, "sigma_per_px": 4.0, "psf_radius_px": 32, "psf_normalization": "unit_sum"}"#;
    let m: Medium = serde_json::from_str(old).unwrap();
    assert_eq!(m, Medium::new(0.9, 4.0));
    assert_eq!(m.psf_family, PsfFamily::Rte);
    // The default family is left out, so old cache keys and manifests stay.
    let json = serde_json::to_value(m).unwrap();
    assert!(json.get("psf_family").is_none(), "{json}");
    let fitted = m.with_family(PsfFamily::CoreTail(CoreTailPsf {
        core_px: 0.25,
        core_growth: 1.5,
        tail_px: 0.75,
        tail_growth: 1.5,
        tail_weight: 0.3,
        weight_growth: 0.0,
    }));
    let json = serde_json::to_string(&fitted).unwrap();
    assert!(json.contains(r#""kind":"core_tail""#), "{json}");
    assert_eq!(serde_json::from_str::<Medium>(&json).unwrap(), fitted);
    let bad = json.replace(r#""tail_weight":0.3"#, r#""tail_weight":1.5"#);
    let bad: Medium = serde_json::from_str(&bad).unwrap();
    assert!(bad.validate().is_err());
}

#[test]
fn the_kernel_cache_tells_families_apart() {
    let rte = operator_medium();
    let core = rte.with_family(PsfFamily::CoreTail(CoreTailPsf {
        core_px: 0.25,
        core_growth: 1.5,
        tail_px: 0.75,
        tail_growth: 1.5,
        tail_weight: 0.3,
        weight_growth: 0.0,
    }));
    let (a, b) = (
        depth_psf(5.0, &rte).unwrap(),
        depth_psf(5.0, &core).unwrap(),
    );
    assert!(kernel_distance(&a.values, &b.values) > 0.1);
    assert!((b.sum() - 1.0).abs() < 1e-12);
    // Wider with depth.
    let deep = depth_psf(15.0, &core).unwrap();
    assert!(deep.spread_px2() > b.spread_px2());
}
