//! Shared helpers of the integration tests: a small, fast, never-waiting rig.

#![allow(dead_code)]

use std::time::Duration;

use lamina_drivers::{Camera, CameraConfig, Frame, Pattern, Projector, TriggerMode};
use lamina_mock_hw::{CameraModel, Fault, MockRig, MockScene};
use lamina_solver::Plane;

/// A generous timeout (the virtual clock never waits anyway).
pub const T: Duration = Duration::from_secs(1);

/// 32×24, PSF radius 8, virtual time, noiseless unless `noise`.
pub fn scene(noise: bool) -> MockScene {
    let mut s = MockScene::builtin(32, 24);
    s.medium.psf_radius_px = 8;
    s.timing.time_scale = 0.0;
    if !noise {
        s.camera = CameraModel::noiseless();
    }
    s
}

/// A rig on [`scene`] with `faults` (`"drop@2,slow@3"`).
pub fn rig(noise: bool, faults: &str) -> MockRig {
    MockRig::new(scene(noise), Fault::parse_list(faults).unwrap()).unwrap()
}

/// Checker `p`, shift `(s, s)`.
pub fn checker(p: u32, s: i64) -> Pattern {
    Pattern::Checker(lamina_drivers::CheckerPattern {
        pitch_px: p,
        shift_px: [s, s],
    })
}

/// Projector and a camera started in software mode with `exposure_us`.
pub fn open(rig: &MockRig, exposure_us: u32) -> (Box<dyn Projector>, Box<dyn Camera>) {
    let p = rig.projector();
    let mut c = rig.camera();
    c.configure(&CameraConfig {
        exposure_us,
        gain: 1.0,
        bit_depth: 12,
    })
    .unwrap();
    c.start(TriggerMode::Software).unwrap();
    (p, c)
}

/// Show, trigger, grab.
pub fn shot(p: &mut dyn Projector, c: &mut dyn Camera, pattern: &Pattern) -> Frame {
    p.show(pattern, T).unwrap();
    c.trigger().unwrap();
    c.grab(T).unwrap()
}

/// The noiseless counts of `radiance` (written out independently of the crate).
pub fn adu(radiance: &Plane, exposure_us: u32, gain: f64) -> Vec<u16> {
    radiance
        .data
        .iter()
        .map(|&v| {
            let e = f64::from(v) * 10_000.0 * f64::from(exposure_us) / 10_000.0;
            (e * gain * 4095.0 / 10_000.0).round().clamp(0.0, 4095.0) as u16
        })
        .collect()
}
