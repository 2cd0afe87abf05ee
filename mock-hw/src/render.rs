//! [`MockRig::expose`]: one sensor frame of the scene under a pattern,
//! through the same forward model (cached renderings) and sensor model
//! ([`CameraModel`](crate::CameraModel)) as [`MockCamera`](crate::MockCamera),
//! for cameras that are not the mock one — e.g. the aravis backend's
//! in-process fake GigE camera, whose frames the daemon renders from the
//! simulated scene.

use lamina_drivers::{Pattern, Result};

use crate::rig::MockRig;

impl MockRig {
    /// The counts (in the low `adc_bits` bits) a frame numbered `frame_id`
    /// of `exposure_us` at `gain` shows under `pattern`: noise is seeded from
    /// the scene's seed and `frame_id`, like the mock camera's.
    pub fn expose(
        &self,
        pattern: &Pattern,
        exposure_us: u32,
        gain: f64,
        frame_id: u64,
    ) -> Result<Vec<u16>> {
        let radiance = self.render(pattern)?;
        Ok(self
            .scene()
            .camera
            .expose(&radiance, exposure_us, gain, frame_id))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{CameraModel, MockScene};

    #[test]
    fn exposing_matches_the_sensor_model_on_the_rendering() {
        let mut scene = MockScene::builtin(16, 16);
        scene.medium.psf_radius_px = 4;
        scene.camera = CameraModel::noiseless();
        let rig = MockRig::new(scene, Vec::new()).unwrap();
        let checker = Pattern::Checker(lamina_drivers::CheckerPattern {
            pitch_px: 4,
            shift_px: [0, 0],
        });
        let px = rig.expose(&checker, 10_000, 1.0, 7).unwrap();
        let want = rig
            .scene()
            .camera
            .expose(&rig.render(&checker).unwrap(), 10_000, 1.0, 7);
        assert_eq!(px, want);
        assert_ne!(px, rig.expose(&Pattern::White, 10_000, 1.0, 7).unwrap());
        assert!(
            rig.expose(&Pattern::Black, 10_000, 1.0, 7)
                .unwrap()
                .iter()
                .all(|&v| v == 0)
        );
    }
}
