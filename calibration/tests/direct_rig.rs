//! The simplest [`Exposures`]: the devices borrowed directly, show →
//! trigger → grab in lockstep on the calling thread, with a frame-counter
//! check. The calibration tests' bench (no daemon); the daemon's rig
//! thread is the product's implementation.

use std::time::Duration;

use lamina_calibration::procedure::Exposures;
use lamina_calibration::{CalibrationError, frame_plane};
use lamina_drivers::{
    Camera, CameraConfig, CameraMode, DriverError, Pattern, Projector, TriggerMode,
};
use lamina_solver::Plane;

/// The devices of a rig, borrowed for one calibration (software trigger).
pub struct DirectRig<'a> {
    /// The projector.
    pub projector: &'a mut dyn Projector,
    /// The camera, configured by the caller.
    pub camera: &'a mut dyn Camera,
    /// Timeout of each `show` and `grab`.
    pub timeout: Duration,
}

impl DirectRig<'_> {
    fn capture_started(
        &mut self,
        patterns: &[Pattern],
        repeats: usize,
    ) -> lamina_calibration::Result<Vec<Plane>> {
        let mut out = Vec::with_capacity(patterns.len());
        let mut last_id: Option<u64> = None;
        for pattern in patterns {
            self.projector.show(pattern, self.timeout)?;
            let mut acc: Option<Plane> = None;
            for _ in 0..repeats {
                self.camera.trigger()?;
                let frame = self.camera.grab(self.timeout)?;
                if let Some(l) = last_id
                    && frame.frame_id != l + 1
                {
                    return Err(CalibrationError::Device(DriverError::Protocol {
                        device: self.camera.info().display_name(),
                        reason: format!("frame counter jumped from {l} to {}", frame.frame_id),
                    }));
                }
                last_id = Some(frame.frame_id);
                let plane = frame_plane(&frame);
                match acc.as_mut() {
                    Some(a) => a.add_scaled(&plane, 1.0),
                    None => acc = Some(plane),
                }
            }
            let mut a = acc.expect("repeats >= 1");
            a.scale(1.0 / repeats as f32);
            out.push(a);
        }
        Ok(out)
    }
}

impl Exposures for DirectRig<'_> {
    fn projector_resolution(&self) -> (u32, u32) {
        self.projector.resolution()
    }

    fn capture(
        &mut self,
        patterns: &[Pattern],
        repeats: usize,
    ) -> lamina_calibration::Result<Vec<Plane>> {
        self.camera.start(TriggerMode::Software)?;
        let out = self.capture_started(patterns, repeats.max(1));
        let stopped = self.camera.stop();
        let _ = self.projector.blank();
        let out = out?;
        stopped?;
        Ok(out)
    }

    fn configure(&mut self, exposure_us: u32, gain: f64) -> lamina_calibration::Result<CameraMode> {
        Ok(self.camera.configure(&CameraConfig {
            exposure_us,
            gain,
            bit_depth: 12,
        })?)
    }
}
