//! [`MockRig`]: one simulated rig, the handle that builds its devices over
//! the state they share ([`crate::state`]), and the window handle and
//! ground truth of a painting scene.

use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Condvar, Mutex};

use lamina_drivers::{
    Camera, CameraConfig, KnownScene, Pattern, Projector, ReferenceTarget, Result, Stage,
    TriggerController,
};
use lamina_solver::Plane;
use lamina_solver::forward::{ForwardModel, Layer};

use crate::camera::{MockCamera, known_scene_now};
use crate::clock::RigClock;
use crate::fault::Fault;
use crate::painting::{SceneRenderer, WindowModel, window_key};
use crate::projector::MockProjector;
use crate::reference::MockReference;
use crate::scene::{BUILTIN_SIZE, MockScene, SceneError};
use crate::stage::MockStage;
use crate::state::{CamState, Latched, MockTarget, PatternKey, RigState, Shared, StageState};
use crate::trigger::MockTrigger;
use crate::window::WindowHandle;

/// A simulated rig: a scene, the faults to inject, and the shared state of
/// its devices. Cloning gives another handle on the same rig.
///
/// Every device handed out ([`projector`](Self::projector),
/// [`camera`](Self::camera), …) sees the same rig: what the projector shows
/// is what the camera exposes, and the trigger board's pulses expose a camera
/// started in [`TriggerMode::Hardware`].
///
/// On a [painting](MockScene::painting) the camera sees the window under
/// [`window`](Self::window), which the rig's stage moves (or anything else
/// that holds the handle).
///
/// [`TriggerMode::Hardware`]: lamina_drivers::TriggerMode::Hardware
#[derive(Clone, Debug)]
pub struct MockRig {
    shared: Arc<Shared>,
}

impl MockRig {
    /// A rig looking at `scene`, injecting `faults`. Fails if the scene
    /// cannot be rendered (no layers, mismatched sizes, T ≤ 1, bad medium,
    /// a bad painting scale or field).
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
        let window = WindowHandle::new(scene.stage.power_on_mm());
        let (model, first_window) = match &scene.painting {
            None => (
                SceneRenderer::Field(ForwardModel::new(&scene.solver_scene())?),
                [0, 0],
            ),
            Some(painting) => {
                if let Err((f, r)) = painting.validate() {
                    return Err(invalid(&format!("painting.{f}"), r));
                }
                // Sizes, depths and medium of the whole painting; the
                // window's model is built for the window the camera sees.
                scene.solver_scene().validate()?;
                let origin = painting.origin_px(window.position_mm());
                let model = WindowModel::new(&scene.medium, &scene.layers, painting, origin)?;
                (SceneRenderer::Window(model), window_key(origin))
            }
        };
        let (w, h) = model.size();
        let black = Latched {
            key: PatternKey::Black,
            window: first_window,
            image: Arc::new(Plane::zeros(w, h)),
        };
        let stage = StageState {
            xy_mm: scene.stage.power_on_mm(),
            homed: false,
        };
        let state = RigState {
            clock: RigClock::new(scene.timing.time_scale),
            model,
            cache: HashMap::new(),
            cache_window: first_window,
            window: window.clone(),
            current: black.clone(),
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
                shifted: false,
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
                window,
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

    /// Each layer's depth and radiance: the ground truth of a scene that
    /// is the field of view, the whole painting of a painting (see
    /// [`MockScene::truth`]).
    pub fn truth(&self) -> &[Layer] {
        self.shared.scene.truth()
    }

    /// The whole painting's layers, for a painting (to score a mosaic).
    pub fn painting_truth(&self) -> Option<&[Layer]> {
        self.shared.scene.painting_truth()
    }

    /// The ground truth of what the camera sees now: the layers of the
    /// window under [`window`](Self::window) (the whole scene if it is not
    /// a painting), whatever the target.
    pub fn window_truth(&self) -> Vec<Layer> {
        self.shared.lock().truth_now(&self.shared.scene)
    }

    /// What the camera reports it sees now ([`Camera::known_scene`]): the
    /// medium and the layers of the window (for a painting) or of the
    /// scene, or nothing while the white reference is in front of it. A
    /// camera backend that is not the mock's but renders this rig's scene
    /// reports this too.
    pub fn known_scene(&self) -> Option<KnownScene> {
        known_scene_now(&self.shared)
    }

    /// The position of the camera's field of view on a painting: set by
    /// this rig's stage, or by whoever drives the rig's motion (see
    /// [`WindowHandle`] for threads and timing).
    pub fn window(&self) -> WindowHandle {
        self.shared.window.clone()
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

    /// How many distinct patterns are cached: those rendered at the
    /// current window (a painting's cache holds one window).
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

    /// How far a [`shift`](crate::FaultKind::Shift) fault has knocked the
    /// camera so far, camera px (`[0, 0]` before it fires).
    pub fn camera_moved(&self) -> [f64; 2] {
        self.shared.lock().camera.moved()
    }

    /// The ground-truth mapping now: the projector coordinate camera
    /// coordinate `(x, y)` sees (pixel centres at `i + 0.5`), knocked
    /// camera included.
    pub fn camera_to_projector(&self, x: f64, y: f64) -> [f64; 2] {
        let drift = self.drift_now();
        let moved = self.camera_moved();
        let scene = &self.shared.scene;
        scene
            .alignment
            .camera_to_projector(scene.size(), x - moved[0], y - moved[1], drift)
    }

    /// The noiseless radiance at the camera under `pattern`, at the window
    /// now on a painting: what a frame averages to, before the sensor
    /// model (and the camera's alignment).
    pub fn render(&self, pattern: &Pattern) -> Result<Arc<Plane>> {
        Ok(self
            .shared
            .lock()
            .render(&self.shared.scene, pattern)?
            .image)
    }
}
