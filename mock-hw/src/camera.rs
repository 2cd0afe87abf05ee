//! [`MockCamera`]: exposes whatever the projector shows (on a painting: on
//! the window under the stage when the exposure is requested), through the
//! sensor model, with the rig's timing and injected faults; and the ground
//! truth it reports ([`known_scene`]).

use std::sync::Arc;
use std::time::{Duration, Instant};

use lamina_drivers::{
    Camera, CameraConfig, CameraMode, DeviceInfo, DeviceRole, DriverError, Frame, KnownLayer,
    KnownMedium, KnownScene, Result, TriggerMode,
};
use lamina_solver::forward::Layer;

use crate::info::info;
use crate::scene::MockScene;
use crate::state::{CAMERA, MockTarget, Pending, Shared};

/// Exposure range accepted by [`Camera::configure`], µs.
pub const EXPOSURE_RANGE_US: std::ops::RangeInclusive<u32> = 1..=10_000_000;
/// Gain range accepted by [`Camera::configure`].
pub const GAIN_RANGE: std::ops::RangeInclusive<f64> = 0.1..=64.0;

/// The simulated camera (from [`MockRig::camera`](crate::MockRig::camera)).
///
/// * [`TriggerMode::Software`]: each `trigger()` starts one exposure of the
///   pattern on the mirror at that moment (or as soon as the sensor has read
///   out the previous one); `grab` returns it once exposure + readout have
///   elapsed.
/// * [`TriggerMode::Hardware`]: exposures are started by the mock trigger
///   controller's pulses (`fire`), after its configured delay; the line
///   number is ignored. `trigger()` is then an `InvalidState`.
/// * [`TriggerMode::FreeRun`]: modelled as one exposure started by each
///   `grab` (frames nobody grabs are not counted).
///
/// Frames carry `frame_id` (per exposure, 0 for the first after open) and
/// `timestamp_ns` = exposure start on the rig clock. Frames come out at the
/// sensor's `adc_bits` (12 by default) whatever bit depth was asked for.
///
/// On a [painting](crate::MockScene::painting), an exposure sees the window
/// under the [`WindowHandle`](crate::WindowHandle) at the moment it is
/// requested (`trigger`, the board's pulse, or a free-run `grab`), and
/// [`known_scene`](Camera::known_scene) reports that window's layers.
#[derive(Debug)]
pub struct MockCamera {
    shared: Arc<Shared>,
}

impl MockCamera {
    pub(crate) fn new(shared: Arc<Shared>) -> Self {
        {
            let mut st = shared.lock();
            let cam = &mut st.camera;
            cam.next_frame_id = 0;
            cam.mode = None;
            cam.queue.clear();
            cam.config = CameraConfig::default();
        }
        Self { shared }
    }

    fn frame(&self, p: Pending, prepared: Option<(u64, Vec<u16>)>) -> Frame {
        let (w, h) = self.shared.scene.camera_size();
        let model = &self.shared.scene.camera;
        let pixels = match prepared {
            Some((id, px)) if id == p.frame_id => px,
            _ => self.shared.sensor_frame(&p),
        };
        let frame = Frame {
            pixels,
            width: w,
            height: h,
            bit_depth: model.adc_bits,
            frame_id: p.frame_id,
            timestamp_ns: p.start_ns,
            exposure_us: p.exposure_us,
        };
        let tap = self.shared.lock().tap.clone();
        if let Some(dir) = tap {
            let bytes: Vec<u8> = frame.pixels.iter().flat_map(|v| v.to_le_bytes()).collect();
            let path = dir.join(format!("frame-{}.u16", frame.frame_id));
            if let Err(e) = std::fs::write(&path, bytes) {
                tracing::warn!(path = %path.display(), "mock camera tap: {e}");
            }
        }
        frame
    }

    fn mode(&self) -> CameraMode {
        let (width, height) = self.shared.scene.camera_size();
        let config = &self.shared.lock().camera.config;
        CameraMode {
            width,
            height,
            bit_depth: self.shared.scene.camera.adc_bits,
            exposure_us: config.exposure_us,
            gain: config.gain,
        }
    }
}

fn invalid(reason: String) -> DriverError {
    DriverError::InvalidSetting {
        device: CAMERA.into(),
        reason,
    }
}

fn timeout(after: Duration) -> DriverError {
    DriverError::Timeout {
        device: CAMERA.into(),
        operation: "grab",
        after,
    }
}

impl Camera for MockCamera {
    fn info(&self) -> DeviceInfo {
        info(DeviceRole::Camera)
    }

    /// Validates (exposure 1..=10 000 000 µs, gain 0.1..=64, bit depth
    /// 1..=16) and applies `config` to the next exposures.
    fn configure(&mut self, config: &CameraConfig) -> Result<CameraMode> {
        self.shared.lock().check_connected()?;
        if !EXPOSURE_RANGE_US.contains(&config.exposure_us) {
            return Err(invalid(format!(
                "exposure {} µs is outside 1..=10000000 µs",
                config.exposure_us
            )));
        }
        if !GAIN_RANGE.contains(&config.gain) {
            return Err(invalid(format!("gain {} is outside 0.1..=64", config.gain)));
        }
        if !(1..=16).contains(&config.bit_depth) {
            return Err(invalid(format!(
                "bit depth {} is outside 1..=16",
                config.bit_depth
            )));
        }
        self.shared.lock().camera.config = config.clone();
        Ok(self.mode())
    }

    fn start(&mut self, trigger: TriggerMode) -> Result<()> {
        let mut st = self.shared.lock();
        st.check_connected()?;
        st.camera.mode = Some(trigger);
        st.camera.queue.clear();
        drop(st);
        self.shared.changed.notify_all();
        Ok(())
    }

    fn trigger(&mut self) -> Result<()> {
        let mut st = self.shared.lock();
        st.check_connected()?;
        match st.camera.mode {
            Some(TriggerMode::Software) => {}
            other => {
                return Err(DriverError::InvalidState {
                    device: CAMERA.into(),
                    reason: format!(
                        "trigger() needs acquisition started in software mode (mode: {other:?})"
                    ),
                });
            }
        }
        let now = st.clock.now_ns();
        st.request_exposure(&self.shared.scene, now)?;
        drop(st);
        self.shared.changed.notify_all();
        Ok(())
    }

    /// Waits for the next frame. With `time_scale = 0` the timeout is
    /// measured on the (virtual) rig clock: a frame that would be ready later
    /// than `timeout` from now, or none at all, fails at once with
    /// `Timeout` and the clock advances by `timeout`.
    fn grab(&mut self, timeout: Duration) -> Result<Frame> {
        let deadline = Instant::now().checked_add(timeout);
        let mut st = self.shared.lock();
        st.check_connected()?;
        match st.camera.mode {
            None => {
                return Err(DriverError::InvalidState {
                    device: CAMERA.into(),
                    reason: "grab() before start()".into(),
                });
            }
            Some(TriggerMode::FreeRun) => {
                let now = st.clock.now_ns();
                st.request_exposure(&self.shared.scene, now)?;
            }
            Some(_) => {}
        }
        // Pixels of the next frame, synthesised while its exposure runs (as
        // a sensor would have them at readout), not after it.
        let mut prepared: Option<(u64, Vec<u16>)> = None;
        loop {
            st.check_connected()?;
            if st.camera.mode.is_none() {
                return Err(DriverError::InvalidState {
                    device: CAMERA.into(),
                    reason: "acquisition stopped during grab()".into(),
                });
            }
            let next = st.camera.deliverable();
            let now = st.clock.now_ns();
            if st.clock.is_virtual() {
                return match next {
                    Some((i, ready))
                        if u128::from(ready.saturating_sub(now)) <= timeout.as_nanos() =>
                    {
                        st.clock.advance_to(ready);
                        let p = st.camera.queue.remove(i).expect("deliverable index");
                        drop(st);
                        Ok(self.frame(p, None))
                    }
                    _ => {
                        let ns = timeout.as_nanos().min(u128::from(u64::MAX)) as u64;
                        st.clock.advance(ns);
                        Err(self::timeout(timeout))
                    }
                };
            }
            if let Some((i, ready)) = next {
                if ready <= now {
                    let p = st.camera.queue.remove(i).expect("deliverable index");
                    drop(st);
                    return Ok(self.frame(p, prepared));
                }
                let id = st.camera.queue[i].frame_id;
                if prepared
                    .as_ref()
                    .is_none_or(|(prepared, _)| *prepared != id)
                {
                    // A copy (the image is shared), rendered off the lock.
                    let p = st.camera.queue[i].clone();
                    drop(st);
                    prepared = Some((id, self.shared.sensor_frame(&p)));
                    st = self.shared.lock();
                    continue;
                }
            }
            let left = match deadline {
                Some(d) => d.saturating_duration_since(Instant::now()),
                None => Duration::MAX,
            };
            if left.is_zero() {
                return Err(self::timeout(timeout));
            }
            let wait = match next {
                // +1 µs so rounding never spins.
                Some((_, ready)) => st.clock.real(ready - now) + Duration::from_micros(1),
                None => left,
            };
            st = self
                .shared
                .changed
                .wait_timeout(st, wait.min(left))
                .unwrap_or_else(|p| p.into_inner())
                .0;
        }
    }

    fn stop(&mut self) -> Result<()> {
        let mut st = self.shared.lock();
        st.check_connected()?;
        st.camera.mode = None;
        st.camera.queue.clear();
        drop(st);
        self.shared.changed.notify_all();
        Ok(())
    }

    /// The scene's medium and layers while the camera looks at the scene
    /// (on a painting: the layers of the window it sees now, the truth of
    /// this tile); nothing while the white reference is in front of it.
    fn known_scene(&self) -> Option<KnownScene> {
        known_scene_now(&self.shared)
    }
}

/// What the rig's camera sees now: the medium and the layers of the window
/// (for a painting) or of the scene, or nothing while the white reference
/// is in front of it.
pub(crate) fn known_scene_now(shared: &Shared) -> Option<KnownScene> {
    let st = shared.lock();
    if st.target != MockTarget::Scene {
        return None;
    }
    let layers = st.truth_now(&shared.scene);
    drop(st);
    Some(known_scene_of(&shared.scene, &layers))
}

/// The ground truth of `scene` as a camera reports it: its medium and its
/// layers as they are. For a painting that is the whole painting; what a
/// camera on it reports is the window under the stage,
/// [`MockRig::known_scene`](crate::MockRig::known_scene).
pub fn known_scene(scene: &MockScene) -> KnownScene {
    known_scene_of(scene, scene.truth())
}

/// `layers` in the medium of `scene`, as a camera reports them.
pub(crate) fn known_scene_of(scene: &MockScene, layers: &[Layer]) -> KnownScene {
    let m = scene.medium;
    KnownScene {
        medium: KnownMedium {
            q: m.q,
            sigma_per_px: m.sigma_per_px,
            psf_radius_px: m.psf_radius_px,
            unit_sum: m.psf_normalization == lamina_solver::PsfNormalization::UnitSum,
        },
        layers: layers
            .iter()
            .map(|l| KnownLayer {
                depth_t: l.depth_t,
                width: l.radiance.width,
                height: l.radiance.height,
                radiance: l.radiance.data.clone(),
            })
            .collect(),
    }
}
