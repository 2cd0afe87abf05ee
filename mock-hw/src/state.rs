//! The state the simulated devices share: the rig clock, the pattern on
//! the mirror, the camera's exposure queue, the stage position and the
//! trigger board's count, the window of a painting the camera sees, and the
//! pattern renderer (Eq. 18–19) with its cache. Leaf of the devices: they
//! and [`MockRig`](crate::MockRig) import it, it imports none of them.
//!
//! # The render cache
//! Each pattern is rendered once per window: the cache holds the renders of
//! the current window only (a scene that is not a painting has one window,
//! so it holds every pattern shown, as many as a capture has). When the
//! window moves, the next render rebuilds the window's forward model and
//! empties the cache, so its memory stays that of one capture however many
//! positions a scan visits.

use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};

use lamina_drivers::{CameraConfig, DriverError, Pattern, Result, TriggerMode};
use lamina_solver::Plane;
use lamina_solver::forward::Layer;
use lamina_solver::pattern::CheckerPattern;

use crate::clock::RigClock;
use crate::fault::{Fault, FaultKind};
use crate::painting::{SceneRenderer, WindowKey, WindowModel, origin_now, window_key};
use crate::scene::MockScene;
use crate::window::WindowHandle;

/// Device names used in errors.
pub(crate) const CAMERA: &str = "mock camera";
pub(crate) const PROJECTOR: &str = "mock projector";
pub(crate) const STAGE: &str = "mock stage";
pub(crate) const TRIGGER: &str = "mock trigger";

#[derive(Debug)]
pub(crate) struct Shared {
    pub(crate) scene: MockScene,
    /// The same handle as `RigState::window`, reachable without the lock.
    pub(crate) window: WindowHandle,
    pub(crate) state: Mutex<RigState>,
    /// Notified whenever an exposure is queued or the camera changes state.
    pub(crate) changed: Condvar,
}

impl Shared {
    pub(crate) fn lock(&self) -> MutexGuard<'_, RigState> {
        // Every update keeps the state consistent at each step, so a panic
        // while holding the lock leaves nothing half-done: ignore poisoning.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The counts of one exposure `p` (its radiance on the projector
    /// grid): seen through the camera's alignment with the exposure's drift
    /// and knock (camera resolution), then through the sensor model.
    pub(crate) fn sensor_frame(&self, p: &Pending) -> Vec<u16> {
        let scene = &self.scene;
        let (image, drift, moved) = (&*p.image, p.drift, p.moved);
        let view;
        let seen = if scene.alignment.is_identity(scene.size())
            && drift == [0.0, 0.0]
            && moved == [0.0, 0.0]
        {
            image
        } else {
            view = scene.alignment.camera_view_moved(image, drift, moved);
            &view
        };
        scene.camera.expose(seen, p.exposure_us, p.gain, p.frame_id)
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
pub(crate) enum PatternKey {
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

/// A pattern on the mirror and its rendering at the window it was
/// rendered at.
#[derive(Clone, Debug)]
pub(crate) struct Latched {
    pub(crate) key: PatternKey,
    pub(crate) window: WindowKey,
    pub(crate) image: Arc<Plane>,
}

/// One exposure waiting in the camera's output queue.
#[derive(Clone, Debug)]
pub(crate) struct Pending {
    pub(crate) frame_id: u64,
    pub(crate) start_ns: u64,
    pub(crate) ready_ns: u64,
    pub(crate) image: Arc<Plane>,
    pub(crate) exposure_us: u32,
    pub(crate) gain: f64,
    /// Misalignment drift at the exposure's start, projector px.
    pub(crate) drift: [f64; 2],
    /// How far a `shift` fault has knocked the camera, camera px.
    pub(crate) moved: [f64; 2],
    /// Held back by a `timeout` fault until a later exposure is queued.
    pub(crate) held: bool,
}

#[derive(Debug)]
pub(crate) struct CamState {
    pub(crate) config: CameraConfig,
    pub(crate) mode: Option<TriggerMode>,
    pub(crate) queue: VecDeque<Pending>,
    pub(crate) next_frame_id: u64,
    pub(crate) sensor_free_ns: u64,
    pub(crate) disconnected: bool,
    pub(crate) slow: bool,
    /// A `shift` fault has fired: the camera is knocked by
    /// [`FaultKind::SHIFT_PX`] from then on.
    pub(crate) shifted: bool,
}

impl CamState {
    /// How far the camera is knocked now (a `shift` fault), camera px.
    pub(crate) fn moved(&self) -> [f64; 2] {
        if self.shifted {
            [FaultKind::SHIFT_PX, 0.0]
        } else {
            [0.0, 0.0]
        }
    }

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
    pub(crate) model: SceneRenderer,
    /// Renders of the window `cache_window` (see the module docs).
    pub(crate) cache: HashMap<PatternKey, Arc<Plane>>,
    pub(crate) cache_window: WindowKey,
    /// Where the camera looks on a painting.
    pub(crate) window: WindowHandle,
    /// Radiance at the camera under the pattern on the mirror now.
    pub(crate) current: Latched,
    /// … and under the one before the last `show`.
    pub(crate) previous: Latched,
    pub(crate) faults: Vec<Fault>,
    /// Exposure requests since the rig was created (what faults count).
    pub(crate) requests: u64,
    pub(crate) camera: CamState,
    pub(crate) stage: StageState,
    pub(crate) pulses: u64,
    pub(crate) pulse_delay_ns: u64,
    /// Drift injected on top of the scene's `[alignment]`, projector px.
    pub(crate) injected_drift: [f64; 2],
    pub(crate) target: MockTarget,
    /// Where the camera also writes every frame it delivers, if anywhere.
    pub(crate) tap: Option<std::path::PathBuf>,
    pub(crate) gamma: f64,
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

    /// The window the camera sees now: a painting's under the window
    /// handle, or the one window of a scene that is not a painting.
    pub(crate) fn window_now(&self, scene: &MockScene) -> WindowKey {
        self.origin_now(scene).map_or([0, 0], window_key)
    }

    /// A painting's window origin now, painting px.
    fn origin_now(&self, scene: &MockScene) -> Option<[f64; 2]> {
        scene.painting.as_ref().map(|p| origin_now(p, &self.window))
    }

    /// The ground truth of the window the camera sees now.
    pub(crate) fn truth_now(&self, scene: &MockScene) -> Vec<Layer> {
        scene.window_truth(self.window.position_mm())
    }

    /// The noiseless radiance at the camera under `pattern` at the window
    /// now (cached), and what to latch.
    pub(crate) fn render(&mut self, scene: &MockScene, pattern: &Pattern) -> Result<Latched> {
        let key = self.pattern_key(pattern)?;
        let (window, image) = self.render_key(scene, &key)?;
        Ok(Latched { key, window, image })
    }

    /// A pattern as the cache knows it, checked against the projector.
    fn pattern_key(&self, pattern: &Pattern) -> Result<PatternKey> {
        let (w, h) = self.model.size();
        Ok(match pattern {
            Pattern::Checker(CheckerPattern { pitch_px, shift_px }) => {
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
        })
    }

    /// The rendering of `key` at the window now (cached), and that window.
    fn render_key(
        &mut self,
        scene: &MockScene,
        key: &PatternKey,
    ) -> Result<(WindowKey, Arc<Plane>)> {
        let origin = self.origin_now(scene);
        let window = origin.map_or([0, 0], window_key);
        if window != self.cache_window {
            self.cache.clear();
            self.cache_window = window;
        }
        if let Some(img) = self.cache.get(key) {
            return Ok((window, Arc::clone(img)));
        }
        let img = self.render_uncached(scene, origin, key)?;
        self.cache.insert(key.clone(), Arc::clone(&img));
        Ok((window, img))
    }

    /// The rendering of `key`, at the painting's window at `origin` px.
    fn render_uncached(
        &mut self,
        scene: &MockScene,
        origin: Option<[f64; 2]>,
        key: &PatternKey,
    ) -> Result<Arc<Plane>> {
        let (w, h) = self.model.size();
        if let MockTarget::WhiteSurface { albedo } = self.target {
            let illum = |x: usize, y: usize| -> f32 {
                match key {
                    PatternKey::Checker { pitch, shift } => Pattern::Checker(CheckerPattern {
                        pitch_px: *pitch,
                        shift_px: *shift,
                    })
                    .level(x as u32, y as u32),
                    PatternKey::Black => 0.0,
                    PatternKey::White => 1.0,
                    PatternKey::Raster { pixels, .. } => {
                        (f32::from(pixels[y * w + x]) / 255.0).powf(self.gamma as f32)
                    }
                }
            };
            return Ok(Arc::new(Plane::from_fn(w, h, |x, y| albedo * illum(x, y))));
        }
        if let (Some(painting), Some(origin)) = (&scene.painting, origin)
            && *key != PatternKey::Black
            && self.model.window_key() != Some(window_key(origin))
        {
            let model =
                WindowModel::new(&scene.medium, &scene.layers, painting, origin).map_err(|e| {
                    DriverError::InvalidSetting {
                        device: PROJECTOR.into(),
                        reason: format!("rendering the painting at {origin:?} px: {e}"),
                    }
                })?;
            self.model = SceneRenderer::Window(model);
        }
        let img = match key {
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
        Ok(Arc::new(img))
    }

    /// Latches `latched` on the mirror.
    pub(crate) fn latch(&mut self, latched: Latched) {
        self.previous = std::mem::replace(&mut self.current, latched);
    }

    /// What the camera sees of the pattern on the mirror (or of the one
    /// before, for a stale frame): rendered again if the window moved since
    /// it was latched.
    fn seen(&mut self, scene: &MockScene, stale: bool) -> Result<Arc<Plane>> {
        let latched = if stale { &self.previous } else { &self.current };
        if scene.painting.is_none() || latched.window == self.window_now(scene) {
            return Ok(Arc::clone(&latched.image));
        }
        let key = latched.key.clone();
        let (window, image) = self.render_key(scene, &key)?;
        let moved = Latched {
            key,
            window,
            image: Arc::clone(&image),
        };
        if stale {
            self.previous = moved;
        } else {
            self.current = moved;
        }
        Ok(image)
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
        if fires(FaultKind::Shift) {
            self.camera.shifted = true;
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
        let image = self.seen(scene, stale)?;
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
            moved: cam.moved(),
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
