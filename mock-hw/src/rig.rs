//! [`MockRig`]: one simulated rig, the state its four devices share (rig
//! clock, the pattern on the mirror, the camera's exposure queue, the stage
//! position, the trigger board's count) and the pattern renderer with its
//! cache.

use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};

use lamina_drivers::{
    Camera, CameraConfig, DriverError, Pattern, Projector, Result, Stage, TriggerController,
    TriggerMode,
};
use lamina_solver::Plane;
use lamina_solver::forward::{ForwardModel, Layer};
use lamina_solver::pattern::CheckerPattern;

use crate::camera::MockCamera;
use crate::clock::RigClock;
use crate::fault::{Fault, FaultKind};
use crate::projector::MockProjector;
use crate::scene::{BUILTIN_SIZE, MockScene, SceneError};
use crate::stage::MockStage;
use crate::trigger::MockTrigger;

/// Device names used in errors.
pub(crate) const CAMERA: &str = "mock camera";
pub(crate) const PROJECTOR: &str = "mock projector";
pub(crate) const STAGE: &str = "mock stage";
pub(crate) const TRIGGER: &str = "mock trigger";

/// A simulated rig: a scene, the faults to inject, and the shared state of
/// its devices. Cloning gives another handle on the same rig.
///
/// Every device handed out ([`projector`](Self::projector),
/// [`camera`](Self::camera), …) sees the same rig: what the projector shows
/// is what the camera exposes, and the trigger board's pulses expose a camera
/// started in [`TriggerMode::Hardware`].
#[derive(Clone, Debug)]
pub struct MockRig {
    shared: Arc<Shared>,
}

#[derive(Debug)]
pub(crate) struct Shared {
    pub(crate) scene: MockScene,
    state: Mutex<RigState>,
    /// Notified whenever an exposure is queued or the camera changes state.
    pub(crate) changed: Condvar,
}

impl Shared {
    pub(crate) fn lock(&self) -> MutexGuard<'_, RigState> {
        // Every update keeps the state consistent at each step, so a panic
        // while holding the lock leaves nothing half-done: ignore poisoning.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The counts of one exposure of `image` (radiance on the projector
    /// grid): seen through the camera's alignment with `drift` (camera
    /// resolution), then through the sensor model.
    pub(crate) fn sensor_frame(
        &self,
        image: &Plane,
        drift: [f64; 2],
        exposure_us: u32,
        gain: f64,
        frame_id: u64,
    ) -> Vec<u16> {
        let scene = &self.scene;
        if scene.alignment.is_identity(scene.size()) && drift == [0.0, 0.0] {
            return scene.camera.expose(image, exposure_us, gain, frame_id);
        }
        let view = scene.alignment.camera_view(image, drift);
        scene.camera.expose(&view, exposure_us, gain, frame_id)
    }
}

/// What the mock camera looks at.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub enum MockTarget {
    /// The scene's layered object (through the forward model).
    #[default]
    Scene,
    /// A flat matte white target of this albedo (0..=1), as for
    /// calibration: the radiance is the projector's illumination times the
    /// albedo, with no subsurface scattering.
    WhiteSurface {
        /// Reflectance, 0..=1.
        albedo: f32,
    },
}

#[derive(Clone, Debug, PartialEq, Eq, Hash)]
enum PatternKey {
    Checker {
        pitch: u32,
        shift: [i64; 2],
    },
    Black,
    White,
    Raster {
        width: u32,
        height: u32,
        pixels: Arc<[u8]>,
    },
}

/// One exposure waiting in the camera's output queue.
#[derive(Debug)]
pub(crate) struct Pending {
    pub(crate) frame_id: u64,
    pub(crate) start_ns: u64,
    pub(crate) ready_ns: u64,
    pub(crate) image: Arc<Plane>,
    pub(crate) exposure_us: u32,
    pub(crate) gain: f64,
    /// Misalignment drift at the exposure's start, projector px.
    pub(crate) drift: [f64; 2],
    /// Held back by a `timeout` fault until a later exposure is queued.
    held: bool,
}

#[derive(Debug)]
pub(crate) struct CamState {
    pub(crate) config: CameraConfig,
    pub(crate) mode: Option<TriggerMode>,
    pub(crate) queue: VecDeque<Pending>,
    pub(crate) next_frame_id: u64,
    sensor_free_ns: u64,
    pub(crate) disconnected: bool,
    slow: bool,
}

impl CamState {
    /// Position and ready time of the next frame `grab` may return.
    pub(crate) fn deliverable(&self) -> Option<(usize, u64)> {
        let head = self.queue.front()?;
        if head.held && self.queue.len() == 1 {
            return None;
        }
        Some((0, head.ready_ns))
    }
}

#[derive(Debug)]
pub(crate) struct StageState {
    pub(crate) xy_mm: [f64; 2],
    pub(crate) homed: bool,
}

#[derive(Debug)]
pub(crate) struct RigState {
    pub(crate) clock: RigClock,
    model: ForwardModel,
    cache: HashMap<PatternKey, Arc<Plane>>,
    /// Radiance at the camera under the pattern on the mirror now.
    current: Arc<Plane>,
    /// … and under the one before the last `show`.
    previous: Arc<Plane>,
    faults: Vec<Fault>,
    /// Exposure requests since the rig was created (what faults count).
    requests: u64,
    pub(crate) camera: CamState,
    pub(crate) stage: StageState,
    pub(crate) pulses: u64,
    pub(crate) pulse_delay_ns: u64,
    /// Drift injected on top of the scene's `[alignment]`, projector px.
    injected_drift: [f64; 2],
    target: MockTarget,
    gamma: f64,
}

impl RigState {
    /// Fails once the camera is disconnected.
    pub(crate) fn check_connected(&self) -> Result<()> {
        if self.camera.disconnected {
            Err(disconnected())
        } else {
            Ok(())
        }
    }

    /// The noiseless radiance at the camera under `pattern` (cached).
    pub(crate) fn render(&mut self, pattern: &Pattern) -> Result<Arc<Plane>> {
        let (w, h) = (self.model.width(), self.model.height());
        let key = match pattern {
            Pattern::Checker { pitch_px, shift_px } => {
                if *pitch_px == 0 {
                    return Err(DriverError::InvalidSetting {
                        device: PROJECTOR.into(),
                        reason: "checker pitch 0 (must be >= 1)".into(),
                    });
                }
                let reduced = CheckerPattern {
                    pitch_px: *pitch_px,
                    shift_px: *shift_px,
                }
                .reduced_shift();
                PatternKey::Checker {
                    pitch: *pitch_px,
                    shift: reduced,
                }
            }
            Pattern::Black => PatternKey::Black,
            Pattern::White => PatternKey::White,
            Pattern::Raster {
                width,
                height,
                pixels,
            } => {
                if (*width as usize, *height as usize) != (w, h) || pixels.len() != w * h {
                    return Err(DriverError::InvalidSetting {
                        device: PROJECTOR.into(),
                        reason: format!(
                            "raster {width}x{height} with {} pixels for a {w}x{h} projector",
                            pixels.len()
                        ),
                    });
                }
                PatternKey::Raster {
                    width: *width,
                    height: *height,
                    pixels: Arc::clone(pixels),
                }
            }
        };
        if let Some(img) = self.cache.get(&key) {
            return Ok(Arc::clone(img));
        }
        if let MockTarget::WhiteSurface { albedo } = self.target {
            let illum = |x: usize, y: usize| -> f32 {
                match &key {
                    PatternKey::Checker { pitch, shift } => Pattern::Checker {
                        pitch_px: *pitch,
                        shift_px: *shift,
                    }
                    .level(x as u32, y as u32),
                    PatternKey::Black => 0.0,
                    PatternKey::White => 1.0,
                    PatternKey::Raster { pixels, .. } => {
                        (f32::from(pixels[y * w + x]) / 255.0).powf(self.gamma as f32)
                    }
                }
            };
            let img = Arc::new(Plane::from_fn(w, h, |x, y| albedo * illum(x, y)));
            self.cache.insert(key, Arc::clone(&img));
            return Ok(img);
        }
        let img = match &key {
            PatternKey::Checker { pitch, shift } => self.model.render(&CheckerPattern {
                pitch_px: *pitch,
                shift_px: *shift,
            }),
            PatternKey::Black => Plane::zeros(w, h),
            PatternKey::White => self.model.render_uniform(1.0),
            PatternKey::Raster { pixels, .. } => {
                let g = self.gamma as f32;
                let illum = Plane::from_vec(
                    w,
                    h,
                    pixels
                        .iter()
                        .map(|&v| (f32::from(v) / 255.0).powf(g))
                        .collect(),
                )
                .expect("size checked");
                self.model
                    .render_illumination(&illum)
                    .map_err(|e| DriverError::InvalidSetting {
                        device: PROJECTOR.into(),
                        reason: e.to_string(),
                    })?
            }
        };
        let img = Arc::new(img);
        self.cache.insert(key, Arc::clone(&img));
        Ok(img)
    }

    /// Latches `image` on the mirror.
    pub(crate) fn latch(&mut self, image: Arc<Plane>) {
        self.previous = std::mem::replace(&mut self.current, image);
    }

    /// One exposure request (software trigger, hardware pulse or free-run
    /// grab) with the exposure starting at `start_ns` or when the sensor is
    /// free, applying the faults.
    pub(crate) fn request_exposure(&mut self, scene: &MockScene, start_ns: u64) -> Result<()> {
        self.check_connected()?;
        let index = self.requests;
        self.requests += 1;
        let fires = |kind: FaultKind| {
            self.faults
                .iter()
                .any(|f| f.kind == kind && f.applies_at(index))
        };
        if fires(FaultKind::Disconnect) {
            self.camera.disconnected = true;
            self.camera.queue.clear();
            return Err(disconnected());
        }
        if fires(FaultKind::Slow) {
            self.camera.slow = true;
        }
        if fires(FaultKind::IgnoreTrigger) {
            return Ok(());
        }
        let (drop, stale, held) = (
            fires(FaultKind::Drop),
            fires(FaultKind::Stale),
            fires(FaultKind::Timeout),
        );
        let cam = &mut self.camera;
        let frame_id = cam.next_frame_id;
        cam.next_frame_id += 1;
        let start = start_ns.max(cam.sensor_free_ns);
        let mut readout_ns = scene.timing.readout_us * 1_000;
        if cam.slow {
            readout_ns *= FaultKind::SLOW_FACTOR;
        }
        let exposure_us = cam.config.exposure_us;
        let ready = start + u64::from(exposure_us) * 1_000 + readout_ns;
        cam.sensor_free_ns = ready;
        if drop {
            return Ok(());
        }
        let image = if stale {
            Arc::clone(&self.previous)
        } else {
            Arc::clone(&self.current)
        };
        let drift = scene.alignment.drift_at(start, self.injected_drift);
        let cam = &mut self.camera;
        cam.queue.push_back(Pending {
            frame_id,
            start_ns: start,
            ready_ns: ready,
            image,
            exposure_us,
            gain: cam.config.gain,
            drift,
            held,
        });
        Ok(())
    }
}

pub(crate) fn disconnected() -> DriverError {
    DriverError::Disconnected {
        device: CAMERA.into(),
        reason: "injected fault: the camera link is down".into(),
    }
}

impl MockRig {
    /// A rig looking at `scene`, injecting `faults`. Fails if the scene
    /// cannot be rendered (no layers, mismatched sizes, T ≤ 1, bad medium).
    pub fn new(scene: MockScene, faults: Vec<Fault>) -> Result<Self, SceneError> {
        let invalid = |field: &str, reason: String| SceneError::Invalid {
            file: "<scene>".into(),
            field: field.into(),
            reason,
        };
        if let Err((f, r)) = scene.camera.validate() {
            return Err(invalid(&format!("camera.{f}"), r));
        }
        if let Err((f, r)) = scene.timing.validate() {
            return Err(invalid(&format!("timing.{f}"), r));
        }
        if let Err((f, r)) = scene.stage.validate() {
            return Err(invalid(&format!("stage.{f}"), r));
        }
        if let Err((f, r)) = scene.alignment.validate() {
            return Err(invalid(&format!("alignment.{f}"), r));
        }
        let model = ForwardModel::new(&scene.solver_scene())?;
        let (w, h) = (model.width(), model.height());
        let black = Arc::new(Plane::zeros(w, h));
        let stage = StageState {
            xy_mm: scene.stage.power_on_mm(),
            homed: false,
        };
        let state = RigState {
            clock: RigClock::new(scene.timing.time_scale),
            model,
            cache: HashMap::new(),
            current: Arc::clone(&black),
            previous: black,
            faults,
            requests: 0,
            camera: CamState {
                config: CameraConfig::default(),
                mode: None,
                queue: VecDeque::new(),
                next_frame_id: 0,
                sensor_free_ns: 0,
                disconnected: false,
                slow: false,
            },
            stage,
            pulses: 0,
            pulse_delay_ns: 0,
            injected_drift: [0.0, 0.0],
            target: MockTarget::Scene,
            gamma: scene.projector_gamma,
        };
        Ok(Self {
            shared: Arc::new(Shared {
                scene,
                state: Mutex::new(state),
                changed: Condvar::new(),
            }),
        })
    }

    /// The built-in scene at [`BUILTIN_SIZE`], real time, no faults.
    pub fn builtin() -> Result<Self, SceneError> {
        Self::new(MockScene::builtin(BUILTIN_SIZE, BUILTIN_SIZE), Vec::new())
    }

    /// The scene this rig looks at.
    pub fn scene(&self) -> &MockScene {
        &self.shared.scene
    }

    /// The ground truth: each layer's depth and radiance.
    pub fn truth(&self) -> &[Layer] {
        self.shared.scene.truth()
    }

    /// The faults this rig injects.
    pub fn faults(&self) -> Vec<Fault> {
        self.shared.lock().faults.clone()
    }

    /// Opens the projector.
    pub fn projector(&self) -> Box<dyn Projector> {
        Box::new(MockProjector::new(Arc::clone(&self.shared)))
    }

    /// Opens the camera (its frame counter restarts at 0, its configuration
    /// is the default, acquisition is stopped).
    pub fn camera(&self) -> Box<dyn Camera> {
        Box::new(MockCamera::new(Arc::clone(&self.shared)))
    }

    /// Opens the stage (its position survives re-opening, like a real one's).
    pub fn stage(&self) -> Box<dyn Stage> {
        Box::new(MockStage::new(Arc::clone(&self.shared)))
    }

    /// Opens the trigger controller (its pulse count is the board's, since
    /// the rig was created).
    pub fn trigger(&self) -> Box<dyn TriggerController> {
        Box::new(MockTrigger::new(Arc::clone(&self.shared)))
    }

    /// The rig clock now, ns (the clock of every timestamp).
    pub fn clock_ns(&self) -> u64 {
        self.shared.lock().clock.now_ns()
    }

    /// Exposure requests since the rig was created (what [`Fault::at_frame`]
    /// counts).
    pub fn exposure_requests(&self) -> u64 {
        self.shared.lock().requests
    }

    /// How many distinct patterns have been rendered (and are cached).
    pub fn rendered_patterns(&self) -> usize {
        self.shared.lock().cache.len()
    }

    /// Camera size, px (see [`crate::Alignment`]).
    pub fn camera_size(&self) -> (u32, u32) {
        self.shared.scene.camera_size()
    }

    /// Puts `target` in front of the rig (as an operator swaps the painting
    /// for a white calibration target); later exposures see it.
    pub fn set_target(&self, target: MockTarget) {
        let mut st = self.shared.lock();
        if st.target != target {
            st.target = target;
            st.cache.clear();
        }
    }

    /// What the camera looks at now.
    pub fn target(&self) -> MockTarget {
        self.shared.lock().target
    }

    /// Moves the camera by `shift` projector px on top of the scene's
    /// alignment and any earlier injection (a knock on the rig); later
    /// exposures see it.
    pub fn inject_drift(&self, shift: [f64; 2]) {
        let mut st = self.shared.lock();
        st.injected_drift[0] += shift[0];
        st.injected_drift[1] += shift[1];
    }

    /// The drift now (time-based plus injected), projector px.
    pub fn drift_now(&self) -> [f64; 2] {
        let st = self.shared.lock();
        self.shared
            .scene
            .alignment
            .drift_at(st.clock.now_ns(), st.injected_drift)
    }

    /// The ground-truth mapping now: the projector coordinate camera
    /// coordinate `(x, y)` sees (pixel centres at `i + 0.5`).
    pub fn camera_to_projector(&self, x: f64, y: f64) -> [f64; 2] {
        let drift = self.drift_now();
        let scene = &self.shared.scene;
        scene
            .alignment
            .camera_to_projector(scene.size(), x, y, drift)
    }

    /// The noiseless radiance at the camera under `pattern`: what a frame
    /// averages to, before the sensor model.
    pub fn render(&self, pattern: &Pattern) -> Result<Arc<Plane>> {
        self.shared.lock().render(pattern)
    }
}
