//! [`MockRig`]: one simulated rig, the handle that builds its four devices
//! over the state they share ([`crate::state`]).

use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Condvar, Mutex};

use lamina_drivers::{
    Camera, CameraConfig, Pattern, Projector, ReferenceTarget, Result, Stage, TriggerController,
};
use lamina_solver::Plane;
use lamina_solver::forward::{ForwardModel, Layer};

use crate::camera::MockCamera;
use crate::clock::RigClock;
use crate::fault::Fault;
use crate::projector::MockProjector;
use crate::reference::MockReference;
use crate::scene::{BUILTIN_SIZE, MockScene, SceneError};
use crate::stage::MockStage;
use crate::state::{CamState, MockTarget, RigState, Shared, StageState};
use crate::trigger::MockTrigger;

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
            tap: None,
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

    /// Opens the white reference target (it is where the rig's target is:
    /// the scene until it is inserted).
    pub fn reference(&self) -> Box<dyn ReferenceTarget> {
        Box::new(MockReference::new(Arc::clone(&self.shared)))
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

    /// From now on the camera also writes every frame it delivers to
    /// `dir` as `frame-<frame_id>.u16` (its samples, little-endian, row by
    /// row; the size is [`camera_size`](Self::camera_size)), so a test or an
    /// operator can check a stored capture against what the camera gave.
    pub fn set_tap(&self, dir: std::path::PathBuf) -> std::io::Result<()> {
        std::fs::create_dir_all(&dir)?;
        self.shared.lock().tap = Some(dir);
        Ok(())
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
