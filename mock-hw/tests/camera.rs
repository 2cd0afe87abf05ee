//! The camera against the solver's forward model: exact without noise,
//! right mean and variance with it, 12-bit clamp, counters and timestamps,
//! configuration and modes.

use crate::common;

use common::*;
use lamina_drivers::{CameraConfig, Pattern, TriggerMode};
use lamina_mock_hw::CameraModel;
use lamina_solver::forward::ForwardModel;
use lamina_solver::pattern::CheckerPattern;

#[test]
fn noiseless_frame_is_the_forward_model_in_adu() {
    let rig = rig(false, "");
    let model = ForwardModel::new(&rig.scene().solver_scene()).unwrap();
    let (mut p, mut c) = open(&rig, 4_000);
    for (pitch, s) in [(3, 0), (5, 2), (11, 7)] {
        let f = shot(p.as_mut(), c.as_mut(), &checker(pitch, s));
        let want = model.render(&CheckerPattern {
            pitch_px: pitch,
            shift_px: [s, s],
        });
        assert_eq!((f.width, f.height, f.bit_depth), (32, 24, 12));
        assert_eq!(f.pixels, adu(&want, 4_000, 1.0), "pitch {pitch}");
        assert_eq!(f.exposure_us, 4_000);
    }
    let white = shot(p.as_mut(), c.as_mut(), &Pattern::White);
    assert_eq!(white.pixels, adu(&model.render_uniform(1.0), 4_000, 1.0));
    let black = shot(p.as_mut(), c.as_mut(), &Pattern::Black);
    assert!(black.pixels.iter().all(|&v| v == 0));
    // A raster renders through the same pipeline, dark beyond the
    // projector's pixels (so it matches render_illumination, not render).
    let cp = CheckerPattern {
        pitch_px: 4,
        shift_px: [1, 1],
    };
    let raster: Vec<u8> = lamina_solver::pattern::render(&cp, 0, 0, 32, 24)
        .data
        .iter()
        .map(|&v| (v * 255.0) as u8)
        .collect();
    let rp = Pattern::Raster {
        width: 32,
        height: 24,
        pixels: raster.into(),
    };
    let f = shot(p.as_mut(), c.as_mut(), &rp);
    let want = model
        .render_illumination(&lamina_solver::pattern::render(&cp, 0, 0, 32, 24))
        .unwrap();
    assert_eq!(f.pixels, adu(&want, 4_000, 1.0));
    // A raster of the wrong size is refused.
    let bad = Pattern::Raster {
        width: 4,
        height: 4,
        pixels: vec![0u8; 16].into(),
    };
    assert_eq!(
        p.show(&bad, T).unwrap_err().code(),
        "device_invalid_setting"
    );
    assert_eq!(
        p.show(&checker(0, 0), T).unwrap_err().code(),
        "device_invalid_setting"
    );
}

/// Mean and variance over `n` frames of `pattern`, pixel by pixel, against
/// the model: mean `k·μ_e`, variance `k²(μ_e [shot] + read²) + 1/12`.
fn check_statistics(camera: CameraModel, exposure: u32, gain: f64, n: usize) {
    let mut s = scene(true);
    s.camera = camera.clone();
    let rig = lamina_mock_hw::MockRig::new(s, vec![]).unwrap();
    let model = ForwardModel::new(&rig.scene().solver_scene()).unwrap();
    let (mut p, mut c) = open(&rig, exposure);
    c.configure(&CameraConfig {
        exposure_us: exposure,
        gain,
        bit_depth: 12,
    })
    .unwrap();
    p.show(&checker(4, 1), T).unwrap();
    let px = 32 * 24;
    let (mut sum, mut sum2) = (vec![0f64; px], vec![0f64; px]);
    for _ in 0..n {
        c.trigger().unwrap();
        let f = c.grab(T).unwrap();
        for (i, &v) in f.pixels.iter().enumerate() {
            sum[i] += f64::from(v);
            sum2[i] += f64::from(v) * f64::from(v);
        }
    }
    let radiance = model.render(&CheckerPattern {
        pitch_px: 4,
        shift_px: [1, 1],
    });
    let k = gain * 4095.0 / camera.full_well_e;
    let read2 = camera.read_noise_e.powi(2);
    let (mut ratio_sum, mut used) = (0.0, 0);
    for i in 0..px {
        let mu_e = f64::from(radiance.data[i]) * camera.full_well_e * f64::from(exposure)
            / camera.reference_exposure_us;
        let shot = if camera.shot_noise { mu_e } else { 0.0 };
        let (mu, var) = (k * mu_e, k * k * (shot + read2) + 1.0 / 12.0);
        // Only pixels well inside [0, 4095], where clamping cannot bias.
        if mu < 6.0 * var.sqrt() || mu + 6.0 * var.sqrt() > 4095.0 {
            continue;
        }
        used += 1;
        let mean = sum[i] / n as f64;
        let sample_var = (sum2[i] - n as f64 * mean * mean) / (n as f64 - 1.0);
        let z = (mean - mu) / (var / n as f64).sqrt();
        assert!(z.abs() < 5.5, "pixel {i}: mean {mean} vs {mu} (z = {z})");
        ratio_sum += sample_var / var;
    }
    assert!(used > px / 4, "only {used} usable pixels");
    let ratio = ratio_sum / used as f64;
    assert!((ratio - 1.0).abs() < 0.03, "variance ratio {ratio}");
}

#[test]
fn noisy_frames_have_the_model_mean_and_shot_plus_read_variance() {
    check_statistics(CameraModel::default(), 2_000, 1.0, 400);
}

#[test]
fn read_noise_alone_has_its_variance() {
    // Gain 16: 6.6 counts per electron, so 2 e⁻ of read noise is 13 counts RMS.
    let camera = CameraModel {
        shot_noise: false,
        ..CameraModel::default()
    };
    check_statistics(camera, 300, 16.0, 400);
}

#[test]
fn shot_noise_alone_has_its_variance() {
    let camera = CameraModel {
        read_noise_e: 0.0,
        ..CameraModel::default()
    };
    check_statistics(camera, 500, 4.0, 400);
}

#[test]
fn bright_scenes_saturate_at_4095_never_above() {
    let rig = rig(true, "");
    let (mut p, mut c) = open(&rig, 10_000);
    c.configure(&CameraConfig {
        exposure_us: 10_000,
        gain: 8.0,
        bit_depth: 12,
    })
    .unwrap();
    let f = shot(p.as_mut(), c.as_mut(), &Pattern::White);
    assert_eq!(f.pixels.iter().max(), Some(&4095));
    assert!(f.pixels.iter().filter(|&&v| v == 4095).count() > f.pixels.len() / 2);
    c.configure(&CameraConfig {
        exposure_us: 10_000_000,
        gain: 64.0,
        bit_depth: 16,
    })
    .unwrap();
    p.show(&checker(3, 0), T).unwrap();
    c.trigger().unwrap();
    // A 10 s exposure does not fit a 1 s timeout; it fits 11 s.
    assert_eq!(c.grab(T).unwrap_err().code(), "device_timeout");
    let f = c.grab(std::time::Duration::from_secs(11)).unwrap();
    assert!(f.pixels.iter().all(|&v| v <= 4095));
    assert_eq!(f.bit_depth, 12);
}

#[test]
fn counters_and_timestamps_are_monotone_one_per_exposure() {
    let rig = rig(false, "");
    let (mut p, mut c) = open(&rig, 1_000);
    let mut last: Option<(u64, u64, u64)> = None;
    for i in 0..12 {
        let shown = p.show(&checker(3 + i as u32, i), T).unwrap();
        assert_eq!(shown.index, i as u64);
        c.trigger().unwrap();
        let f = c.grab(T).unwrap();
        assert_eq!(f.frame_id, i as u64);
        if let Some((id, ts, at)) = last {
            assert_eq!(f.frame_id, id + 1);
            // Exposure 1 ms + readout 5 ms + projector latency 2 ms apart.
            assert_eq!(f.timestamp_ns - ts, 8_000_000);
            assert!(shown.at_ns > at);
        }
        assert!(f.timestamp_ns >= shown.at_ns);
        last = Some((f.frame_id, f.timestamp_ns, shown.at_ns));
    }
    // Two triggers back to back: the second waits for the sensor.
    c.trigger().unwrap();
    c.trigger().unwrap();
    let (a, b) = (c.grab(T).unwrap(), c.grab(T).unwrap());
    assert_eq!(b.frame_id, a.frame_id + 1);
    assert_eq!(b.timestamp_ns - a.timestamp_ns, 6_000_000);
    assert!(rig.clock_ns() >= b.timestamp_ns + 6_000_000);
    // Re-opening restarts the camera's counter.
    let mut c2 = rig.camera();
    c2.start(TriggerMode::Software).unwrap();
    c2.trigger().unwrap();
    assert_eq!(c2.grab(T).unwrap().frame_id, 0);
    assert_eq!(rig.exposure_requests(), 15);
}

#[test]
fn configuration_is_validated() {
    let rig = rig(false, "");
    let mut c = rig.camera();
    for (exposure_us, gain, bit_depth) in [
        (0, 1.0, 12),
        (10_000_001, 1.0, 12),
        (1000, 0.05, 12),
        (1000, 64.5, 12),
        (1000, f64::NAN, 12),
        (1000, 1.0, 0),
        (1000, 1.0, 17),
    ] {
        let err = c
            .configure(&CameraConfig {
                exposure_us,
                gain,
                bit_depth,
            })
            .unwrap_err();
        assert_eq!(err.code(), "device_invalid_setting", "{err}");
    }
    let mode = c
        .configure(&CameraConfig {
            exposure_us: 1,
            gain: 64.0,
            bit_depth: 8,
        })
        .unwrap();
    assert_eq!(
        (mode.width, mode.height, mode.bit_depth, mode.exposure_us),
        (32, 24, 12, 1)
    );
    assert_eq!(mode.gain, 64.0);
    assert_eq!(c.grab(T).unwrap_err().code(), "device_invalid_state");
    assert_eq!(c.trigger().unwrap_err().code(), "device_invalid_state");
    c.start(TriggerMode::Hardware { line: 1 }).unwrap();
    assert_eq!(c.trigger().unwrap_err().code(), "device_invalid_state");
    c.stop().unwrap();
    assert_eq!(c.grab(T).unwrap_err().code(), "device_invalid_state");
}

#[test]
fn hardware_mode_exposes_on_trigger_pulses() {
    let rig = rig(false, "");
    let mut p = rig.projector();
    let mut c = rig.camera();
    let mut board = rig.trigger();
    board
        .configure(
            std::time::Duration::from_micros(500),
            std::time::Duration::from_micros(10),
        )
        .unwrap();
    // Not in hardware mode: counted, but nothing exposes.
    c.start(TriggerMode::Software).unwrap();
    assert_eq!(board.fire(T).unwrap(), 1);
    assert_eq!(c.grab(T).unwrap_err().code(), "device_timeout");
    c.start(TriggerMode::Hardware { line: 0 }).unwrap();
    let shown = p.show(&Pattern::White, T).unwrap();
    assert_eq!(board.fire(T).unwrap(), 2);
    let f = c.grab(T).unwrap();
    assert_eq!(f.frame_id, 0);
    assert_eq!(f.timestamp_ns, shown.at_ns + 500_000);
    assert!(f.pixels.iter().any(|&v| v > 0));
    assert_eq!(board.count().unwrap(), 2);
}

#[test]
fn free_run_exposes_per_grab() {
    let rig = rig(false, "");
    let mut c = rig.camera();
    c.start(TriggerMode::FreeRun).unwrap();
    let a = c.grab(T).unwrap();
    let b = c.grab(T).unwrap();
    assert_eq!((a.frame_id, b.frame_id), (0, 1));
    assert!(b.timestamp_ns > a.timestamp_ns);
}

#[test]
fn scaled_real_time_delivers_and_times_out() {
    let mut scene = scene(false);
    scene.timing.time_scale = 0.01;
    let rig = lamina_mock_hw::MockRig::new(scene, vec![]).unwrap();
    let (mut p, mut c) = open(&rig, 10_000);
    let started = std::time::Instant::now();
    let f = shot(p.as_mut(), c.as_mut(), &Pattern::White);
    assert_eq!(f.frame_id, 0);
    // 17 ms of rig time at 1/100: well under a second of real time.
    assert!(started.elapsed() < std::time::Duration::from_secs(1));
    assert!(rig.clock_ns() >= f.timestamp_ns + 15_000_000);
    // Nothing triggered: the grab waits its (real) timeout and fails.
    let t0 = std::time::Instant::now();
    let err = c.grab(std::time::Duration::from_millis(20)).unwrap_err();
    assert_eq!(err.code(), "device_timeout");
    assert!(t0.elapsed() >= std::time::Duration::from_millis(20));
}

#[test]
fn a_capture_renders_each_pattern_once() {
    let rig = rig(false, "");
    let (mut p, mut c) = open(&rig, 1_000);
    let plan = lamina_solver::pattern::PhaseScheme::Diagonal3
        .plan(&lamina_solver::pattern::default_pitches());
    assert_eq!(plan.len(), 54);
    let mut first = Vec::new();
    for round in 0..2 {
        for (i, cp) in plan.iter().enumerate() {
            let pattern = Pattern::Checker(*cp);
            let f = shot(p.as_mut(), c.as_mut(), &pattern);
            if round == 0 {
                first.push(f.pixels);
            } else {
                assert_eq!(f.pixels, first[i], "the same pattern, the same frame");
            }
        }
    }
    assert_eq!(rig.rendered_patterns(), 54);
    // A shift by a whole period is the same pattern.
    p.show(&checker(3, 6), T).unwrap();
    p.show(&checker(3, 0), T).unwrap();
    assert!(rig.rendered_patterns() <= 56);
}

#[test]
fn the_builtin_rig_in_real_time_through_the_factory() {
    use lamina_drivers::{CameraFactory, ProjectorFactory, Selector};
    let rig = lamina_mock_hw::MockRig::builtin().unwrap();
    assert_eq!(rig.scene().timing.time_scale, 1.0);
    let f = lamina_mock_hw::MockFactory::new(rig.clone());
    let sel: Selector = "mock".parse().unwrap();
    let mut p = ProjectorFactory::open(&f, &sel).unwrap();
    let mut c = CameraFactory::open(&f, &sel).unwrap();
    assert_eq!(p.resolution(), (96, 96));
    let mode = c.configure(&CameraConfig::default()).unwrap();
    assert_eq!((mode.width, mode.height, mode.bit_depth), (96, 96, 12));
    c.start(TriggerMode::Software).unwrap();
    let pattern = checker(8, 0);
    let shown = p.show(&pattern, T).unwrap();
    c.trigger().unwrap();
    let frame = c.grab(T).unwrap();
    // Latency 2 ms, then exposure 10 ms + readout 5 ms, really waited.
    assert!(shown.at_ns >= 2_000_000);
    assert!(rig.clock_ns() >= frame.timestamp_ns + 15_000_000);
    let want = adu(&rig.render(&pattern).unwrap(), 10_000, 1.0);
    let mean = |v: &[u16]| v.iter().map(|&x| f64::from(x)).sum::<f64>() / v.len() as f64;
    let (got, exp) = (mean(&frame.pixels), mean(&want));
    assert!((got - exp).abs() < 0.01 * exp, "{got} vs {exp}");
    assert_ne!(frame.pixels, want, "noise is on by default");
}

#[test]
fn a_camera_on_another_thread_is_woken_by_a_hardware_pulse() {
    let mut s = scene(false);
    s.timing.time_scale = 0.001;
    let rig = lamina_mock_hw::MockRig::new(s, vec![]).unwrap();
    let mut c = rig.camera();
    c.start(TriggerMode::Hardware { line: 0 }).unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    let grabber = std::thread::spawn(move || {
        tx.send(()).unwrap();
        c.grab(std::time::Duration::from_secs(30))
    });
    rx.recv().unwrap();
    let mut board = rig.trigger();
    assert_eq!(board.fire(T).unwrap(), 1);
    let frame = grabber.join().unwrap().unwrap();
    assert_eq!(frame.frame_id, 0);
}
