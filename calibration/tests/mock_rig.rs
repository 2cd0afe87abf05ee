//! Calibration against the simulated rig, driven through the drivers
//! traits (no daemon): the acceptance figures of the calibration issue,
//! each printed.

use std::time::Duration;

use crate::direct_rig::DirectRig as Rig;
use lamina_calibration::procedure;
use lamina_calibration::{
    AlignmentFit, CaptureCorrection, CodeOptions, FieldCorrection, FitOptions, Interpolation,
    ProjectorMap, ResponseLimits, frame_plane,
};
use lamina_drivers::{CameraConfig, Pattern, TriggerMode};
use lamina_mock_hw::{Alignment, CameraModel, MockRig, MockScene, MockTarget};
use lamina_solver::Plane;
use lamina_solver::forward::Layer;
use lamina_solver::metrics::zncc_interior;
use lamina_solver::pattern::{CheckerPattern, PhaseScheme, default_pitches};
use lamina_solver::pipeline::{DepthChoice, Pipeline, SolveOptions};

const TIMEOUT: Duration = Duration::from_secs(5);

/// The misalignment (camera size separately).
fn misaligned(camera: (u32, u32)) -> Alignment {
    Alignment {
        camera_width: Some(camera.0),
        camera_height: Some(camera.1),
        rotation_deg: 0.7,
        scale: 1.03,
        shift_px: [3.4, -2.1],
        k1: -0.05,
        fov_margin: 0.05,
        ..Alignment::default()
    }
}

fn rig_of(mut scene: MockScene) -> MockRig {
    scene.timing.time_scale = 0.0;
    MockRig::new(scene, Vec::new()).unwrap()
}

/// Runs `f` with the rig's projector and (configured) camera.
fn with_rig<T>(rig: &MockRig, exposure_us: u32, f: impl FnOnce(&mut Rig<'_>) -> T) -> T {
    let (mut projector, mut camera) = (rig.projector(), rig.camera());
    camera
        .configure(&CameraConfig {
            exposure_us,
            ..CameraConfig::default()
        })
        .unwrap();
    let mut r = Rig {
        projector: &mut *projector,
        camera: &mut *camera,
        timeout: TIMEOUT,
    };
    f(&mut r)
}

/// Acceptance 1: a 1280×1024 camera against a 1024×768 projector, rotated
/// 0.7°, scaled 1.03, shifted (3.4, −2.1) px, k1 = −0.05: the recovered map
/// is within 0.1 projector px RMS of the mock's ground truth over the
/// valid area (both directions: the fitted camera → projector map at every
/// decoded camera pixel, and the projector map used for resampling at every
/// projector pixel).
#[test]
fn recovered_map_matches_the_ground_truth_at_full_size() {
    let (pw, ph) = (1024u32, 768u32);
    let mut scene = MockScene::builtin(pw, ph);
    scene.medium.psf_radius_px = 4;
    scene.layers.truncate(1);
    scene.alignment = misaligned((1280, 1024));
    let rig = rig_of(scene);
    rig.set_target(MockTarget::WhiteSurface { albedo: 0.8 });
    assert_eq!(rig.camera_size(), (1280, 1024));
    let (set, a) = with_rig(&rig, 10_000, |r| {
        procedure::run_align(r, CodeOptions::default(), &FitOptions::default()).unwrap()
    });
    eprintln!(
        "{} patterns; decoded {} of {} camera px (shadow {}, low contrast {}, inconsistent {})",
        set.len(),
        a.decoded.stats.valid,
        a.decoded.stats.camera_pixels,
        a.decoded.stats.shadow,
        a.decoded.stats.low_contrast,
        a.decoded.stats.inconsistent
    );
    eprintln!("residuals: {:?}", a.residuals);
    let (cw, _) = (a.decoded.width, a.decoded.height);
    let (mut se, mut n, mut worst) = (0.0f64, 0usize, 0.0f64);
    for i in (0..a.decoded.x.len()).filter(|&i| a.decoded.is_valid(i)) {
        let (x, y) = ((i % cw) as f64 + 0.5, (i / cw) as f64 + 0.5);
        let got = a.fit.camera_to_projector(x, y);
        let want = rig.camera_to_projector(x, y);
        let e = (got[0] - want[0]).hypot(got[1] - want[1]);
        se += e * e;
        n += 1;
        worst = worst.max(e);
    }
    let rms = (se / n as f64).sqrt();
    eprintln!(
        "camera → projector map vs ground truth: RMS {rms:.4} px, max {worst:.4} px over {n} camera px"
    );
    // The projector map: the camera coordinate of each projector pixel,
    // pushed through the ground truth, lands on that pixel's centre.
    let (mut se2, mut n2, mut worst2) = (0.0f64, 0usize, 0.0f64);
    for (k, c) in a.map.coords.iter().enumerate() {
        if !c[0].is_finite() {
            continue;
        }
        let p = rig.camera_to_projector(f64::from(c[0]), f64::from(c[1]));
        let want = [
            (k % pw as usize) as f64 + 0.5,
            (k / pw as usize) as f64 + 0.5,
        ];
        let e = (p[0] - want[0]).hypot(p[1] - want[1]);
        se2 += e * e;
        n2 += 1;
        worst2 = worst2.max(e);
    }
    let rms2 = (se2 / n2 as f64).sqrt();
    eprintln!(
        "projector map vs ground truth: RMS {rms2:.4} px, max {worst2:.4} px over {n2} of {} projector px",
        pw * ph
    );
    assert!(a.decoded.stats.valid > 800_000, "{:?}", a.decoded.stats);
    assert!(rms < 0.1, "map RMS error {rms} px");
    assert!(rms2 < 0.1, "projector map RMS error {rms2} px");
    assert!(
        n2 as f64 > 0.99 * f64::from(pw * ph),
        "projector covered: {n2}"
    );
    // Without the residual field the homography alone cannot absorb k1.
    assert!(a.residuals.homography_rms_px > 3.0 * a.residuals.rms_px);
}

/// Frames of the paper's 54-pattern plan under the scene.
fn capture(rig: &MockRig, plan: &[CheckerPattern]) -> Vec<Plane> {
    let (mut projector, mut camera) = (rig.projector(), rig.camera());
    camera.configure(&CameraConfig::default()).unwrap();
    camera.start(TriggerMode::Software).unwrap();
    plan.iter()
        .map(|c| {
            projector.show(&Pattern::Checker(*c), TIMEOUT).unwrap();
            camera.trigger().unwrap();
            frame_plane(&camera.grab(TIMEOUT).unwrap())
        })
        .collect()
}

/// Solves frames already on the projector grid at the scene's true depths;
/// gives the ZNCC of each slice with the truth (5 px margin).
fn solve(frames: Vec<Plane>, plan: &[CheckerPattern], truth: &[Layer]) -> Vec<f64> {
    let opts = SolveOptions {
        depths: DepthChoice::Given(truth.iter().map(|l| l.depth_t).collect()),
        ..SolveOptions::default()
    };
    let medium = lamina_solver::Medium {
        psf_radius_px: 32,
        ..lamina_solver::Medium::new(0.9, 4.0)
    };
    let mut p = Pipeline::new(medium, opts).unwrap();
    for (c, f) in plan.iter().zip(frames) {
        p.push(*c, f).unwrap();
    }
    let out = p
        .finish(&lamina_solver::ratio::NoStore, &|| false, &|_, _, _| {})
        .unwrap();
    out.slices
        .iter()
        .zip(truth)
        .map(|(s, l)| zncc_interior(s, &l.radiance, 5))
        .collect()
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

/// Acceptance 2: with the same misalignment (128×96 projector, camera
/// 1.25× larger), a capture solved with calibration has slice ZNCC within
/// 0.01 of a perfectly aligned rig, and the same capture without
/// calibration (the camera frame stretched onto the grid) is clearly worse.
#[test]
fn calibrated_capture_solves_like_a_perfect_rig() {
    let (pw, ph) = (128u32, 96u32);
    let plan = PhaseScheme::Diagonal3.plan(&default_pitches());
    let perfect = rig_of(MockScene::builtin(pw, ph));
    let truth = perfect.truth().to_vec();
    let z_perfect = solve(capture(&perfect, &plan), &plan, &truth);

    let mut scene = MockScene::builtin(pw, ph);
    // At this small size the 3.4 px shift is large: widen the camera's
    // field so it still sees every projector pixel, as an operator would.
    scene.alignment = Alignment {
        fov_margin: 0.1,
        ..misaligned((160, 120))
    };
    let rig = rig_of(scene);
    rig.set_target(MockTarget::WhiteSurface { albedo: 0.8 });
    let (_, a) = with_rig(&rig, 10_000, |r| {
        procedure::run_align(r, CodeOptions::default(), &FitOptions::default()).unwrap()
    });
    eprintln!("128x96 alignment residuals: {:?}", a.residuals);
    assert_eq!(
        a.map.valid_count(),
        (pw * ph) as usize,
        "the camera sees every projector pixel"
    );
    rig.set_target(MockTarget::Scene);
    let raw = capture(&rig, &plan);
    assert_eq!((raw[0].width, raw[0].height), (160, 120));
    let on_grid = |map: ProjectorMap, interpolation| {
        let c = CaptureCorrection {
            field: None,
            map: Some(map),
            interpolation,
        };
        raw.iter()
            .map(|f| c.to_projector_grid(f.clone()).unwrap())
            .collect::<Vec<_>>()
    };
    let z_cal = solve(
        on_grid(a.map.clone(), Interpolation::Inverse),
        &plan,
        &truth,
    );
    let z_bicubic = solve(
        on_grid(a.map.clone(), Interpolation::Bicubic),
        &plan,
        &truth,
    );
    let z_bilinear = solve(
        on_grid(a.map.clone(), Interpolation::Bilinear),
        &plan,
        &truth,
    );
    let nominal = ProjectorMap::from_fit(&AlignmentFit::nominal((160, 120), (pw, ph)), None);
    let z_uncal = solve(on_grid(nominal, Interpolation::Bicubic), &plan, &truth);
    eprintln!(
        "calibrated with a direct read instead of the inverse: bicubic {z_bicubic:.4?}, bilinear {z_bilinear:.4?}"
    );
    eprintln!(
        "slice ZNCC (T=5, T=15): perfect {z_perfect:.4?}, calibrated {z_cal:.4?}, uncalibrated {z_uncal:.4?}"
    );
    eprintln!(
        "mean ZNCC: perfect {:.4}, calibrated {:.4}, uncalibrated {:.4}",
        mean(&z_perfect),
        mean(&z_cal),
        mean(&z_uncal)
    );
    for (c, p) in z_cal.iter().zip(&z_perfect) {
        assert!((c - p).abs() < 0.01, "calibrated {c} vs perfect {p}");
    }
    assert!(
        mean(&z_uncal) < mean(&z_cal) - 0.05,
        "uncalibrated {z_uncal:?} should be clearly worse than {z_cal:?}"
    );
}

/// Acceptance 3: a drift of 0.5 px trips the check (threshold 0.3), 0.1 px
/// does not; the slow time drift of `[alignment]` is seen too.
#[test]
fn drift_check_trips_at_half_a_pixel_not_at_a_tenth() {
    let (pw, ph) = (256u32, 192u32);
    let mut scene = MockScene::builtin(pw, ph);
    scene.medium.psf_radius_px = 4;
    scene.layers.truncate(1);
    scene.alignment = misaligned((320, 240));
    let rig = rig_of(scene);
    rig.set_target(MockTarget::WhiteSurface { albedo: 0.8 });
    let code = CodeOptions::default();
    let (_, a) = with_rig(&rig, 10_000, |r| {
        procedure::run_align(r, code, &FitOptions::default()).unwrap()
    });
    let check = |rig: &MockRig| {
        with_rig(rig, 10_000, |r| {
            procedure::run_drift(r, &a.fit, code, lamina_calibration::DEFAULT_THRESHOLD_PX).unwrap()
        })
    };
    let none = check(&rig);
    rig.inject_drift([0.1, 0.0]);
    let small = check(&rig);
    rig.inject_drift([0.3, 0.3]); // now (0.4, 0.3): 0.5 px
    let large = check(&rig);
    eprintln!("drift check, no drift: {none:?}");
    eprintln!("drift check, 0.1 px: {small:?}");
    eprintln!("drift check, 0.5 px: {large:?}");
    assert!(!none.exceeded && none.drift_px < 0.05, "{none:?}");
    assert!(!small.exceeded, "{small:?}");
    assert!((small.drift_px - 0.1).abs() < 0.05, "{small:?}");
    assert!(large.exceeded, "{large:?}");
    assert!((large.drift_px - 0.5).abs() < 0.05, "{large:?}");
    assert!((large.mean_shift_px[0] - 0.4).abs() < 0.05);
    assert!((large.mean_shift_px[1] - 0.3).abs() < 0.05);

    // Slow drift: 0.6 px/h in x over an hour of (virtual) rig clock.
    let mut scene = MockScene::builtin(pw, ph);
    scene.medium.psf_radius_px = 4;
    scene.layers.truncate(1);
    scene.alignment = Alignment {
        drift_px_per_hour: [0.6, 0.0],
        ..misaligned((320, 240))
    };
    let slow = rig_of(scene);
    slow.set_target(MockTarget::WhiteSurface { albedo: 0.8 });
    let (_, a2) = with_rig(&slow, 10_000, |r| {
        procedure::run_align(r, code, &FitOptions::default()).unwrap()
    });
    let before = with_rig(&slow, 10_000, |r| {
        procedure::run_drift(r, &a2.fit, code, 0.3).unwrap()
    });
    // An hour of (virtual) rig clock passes.
    {
        let mut c = slow.camera();
        c.start(TriggerMode::Software).unwrap();
        let _ = c.grab(Duration::from_secs(3600));
    }
    let after = with_rig(&slow, 10_000, |r| {
        procedure::run_drift(r, &a2.fit, code, 0.3).unwrap()
    });
    eprintln!(
        "slow drift 0.6 px/h: {:.3} px right after calibrating, {:.3} px an hour later (truth {:.3} px)",
        before.drift_px,
        after.drift_px,
        slow.drift_now()[0]
    );
    assert!(!before.exceeded && after.exceeded, "{before:?} {after:?}");
}

/// Acceptance 4: on a camera with fixed-pattern noise and vignetting, dark
/// and flat fields make the recovered slices measurably closer to the truth.
#[test]
fn dark_and_flat_fields_reduce_the_slice_error() {
    let (pw, ph) = (96u32, 96u32);
    let plan = PhaseScheme::Diagonal3.plan(&default_pitches());
    let mut scene = MockScene::builtin(pw, ph);
    scene.camera = CameraModel {
        prnu: 0.04,
        dark_e: 300.0,
        dsnu_e: 80.0,
        vignetting: 0.4,
        ..CameraModel::default()
    };
    let rig = rig_of(scene);
    let truth = rig.truth().to_vec();
    rig.set_target(MockTarget::WhiteSurface { albedo: 0.8 });
    let field: FieldCorrection = with_rig(&rig, 10_000, |r| procedure::run_field(r, 16).unwrap());
    eprintln!("field: {:?}", field.stats);
    rig.set_target(MockTarget::Scene);
    let raw = capture(&rig, &plan);
    let corrected: Vec<Plane> = raw
        .iter()
        .map(|f| {
            let mut f = f.clone();
            field.apply(&mut f).unwrap();
            f
        })
        .collect();
    let before = solve(raw, &plan, &truth);
    let after = solve(corrected, &plan, &truth);
    let err = |z: &[f64]| z.iter().map(|v| 1.0 - v).sum::<f64>() / z.len() as f64;
    eprintln!(
        "slice ZNCC without fields {before:.4?} (mean error 1−ZNCC {:.4}), with dark+flat {after:.4?} ({:.4})",
        err(&before),
        err(&after)
    );
    assert!(
        err(&after) < 0.8 * err(&before),
        "fields should reduce the error: {before:?} → {after:?}"
    );
}

/// `lamina calibrate response` on the mock: a linear projector passes, a
/// gamma-2.2 projector and a saturating exposure are warned about.
#[test]
fn response_warns_about_gamma_and_saturation() {
    let run = |gamma: f64, exposure: u32| {
        let mut scene = MockScene::builtin(48, 32);
        scene.medium.psf_radius_px = 4;
        scene.projector_gamma = gamma;
        scene.camera = CameraModel::noiseless();
        let rig = rig_of(scene);
        rig.set_target(MockTarget::WhiteSurface { albedo: 0.8 });
        with_rig(&rig, exposure, |r| {
            procedure::run_response(
                r,
                11,
                &[2_000, 4_000, 8_000],
                exposure,
                1.0,
                &ResponseLimits::default(),
            )
            .unwrap()
        })
    };
    let linear = run(1.0, 10_000);
    let gamma = run(2.2, 10_000);
    let saturating = run(1.0, 20_000);
    eprintln!(
        "gamma measured: linear {:.3}, gamma-2.2 projector {:.3}; saturated fraction at 20 ms {:.3}",
        linear.projector_gamma, gamma.projector_gamma, saturating.saturated_fraction
    );
    assert!(linear.warnings.is_empty(), "{:?}", linear.warnings);
    assert!((gamma.projector_gamma - 2.2).abs() < 0.1);
    assert!(gamma.warnings.iter().any(|w| w.contains("gamma")));
    assert!(saturating.warnings.iter().any(|w| w.contains("saturate")));
}
