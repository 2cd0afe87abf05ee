//! # lamina-mock-hw
//!
//! A simulated lamina rig. [`MockRig`] looks at a layered translucent
//! [`MockScene`] and hands out a projector, a camera, an XY stage and a
//! trigger controller that implement the `lamina-drivers` traits, so the
//! daemon cannot tell it from hardware. What the camera sees under a
//! pattern is the paper's forward model (Eq. 18–19, the solver's
//! `ForwardModel`), through a sensor model ([`CameraModel`]: full well, shot
//! and read noise, 12-bit ADC), with device timing ([`Timing`]) and injected
//! faults ([`Fault`]: dropped, stale, late frames, disconnects, ignored
//! triggers, slow readout). [`MockFactory`] is the `mock` backend of all five
//! roles (with the white [`MockReference`] target); [`MockConfig`] is how a configuration asks for a rig.
//!
//! ```
//! use std::time::Duration;
//! use lamina_drivers::{CameraConfig, CheckerPattern, Pattern, TriggerMode};
//! use lamina_mock_hw::{MockRig, MockScene};
//!
//! let mut scene = MockScene::builtin(32, 32);
//! scene.medium.psf_radius_px = 8;
//! scene.timing.time_scale = 0.0; // never wait
//! let rig = MockRig::new(scene, vec!["drop@1".parse().unwrap()]).unwrap();
//! let (mut projector, mut camera) = (rig.projector(), rig.camera());
//! camera.configure(&CameraConfig::default()).unwrap();
//! camera.start(TriggerMode::Software).unwrap();
//! let checker = Pattern::Checker(CheckerPattern { pitch_px: 4, shift_px: [0, 0] });
//! projector.show(&checker, Duration::from_secs(1)).unwrap();
//! camera.trigger().unwrap();
//! let frame = camera.grab(Duration::from_secs(1)).unwrap();
//! assert_eq!((frame.frame_id, frame.bit_depth), (0, 12));
//! camera.trigger().unwrap(); // frame 1 is dropped
//! assert!(camera.grab(Duration::from_secs(1)).is_err());
//! ```
//!
//! # Threads
//! There are no threads and no callbacks here. Devices are `Send`, owned by
//! the caller's thread (the daemon's sequencer), and every call does its
//! work on that thread: rendering a pattern (cached, so each of a capture's
//! patterns is rendered once), the sensor model, and the waiting that
//! simulates device physics (projector latency, exposure + readout, stage
//! travel), which is real, scaled by [`Timing::time_scale`], and bounded by
//! the call's timeout or the stage's travel. With `time_scale = 0` nothing
//! waits and the rig clock is virtual (see [`Timing`]). The devices of one
//! rig share its state behind a mutex, so they may also live on different
//! threads; the forward model may use rayon inside a render.
//!
//! # Scene files
//! ```toml
//! [medium]            # required
//! q = 0.9
//! sigma_per_px = 4.0
//! psf_radius_px = 32  # optional
//! [projector]         # optional, default 96 x 96
//! width = 96
//! height = 96
//! [[layer]]           # one or more, top first
//! image = "top.png"   # relative to the scene file, or "builtin:N" (N = 0-14)
//! depth_t = 5.0
//! [[layer]]
//! image = "builtin:5"
//! depth_t = 15.0
//! [camera]            # optional, see CameraModel
//! read_noise_e = 2.0
//! [timing]            # optional, see Timing
//! time_scale = 0.1
//! [stage]             # optional, see StageModel
//! speed_mm_s = 50.0
//! [alignment]         # optional, see Alignment: camera size and misalignment
//! camera_width = 120
//! camera_height = 120
//! rotation_deg = 0.7
//! ```
//! Unknown keys are errors everywhere; [`SceneError`] names the file and the
//! field. `mock-hw/scenes/two-layer.toml` is a commented example with every
//! key.

mod alignment;
mod camera;
mod clock;
mod config;
mod factory;
mod fault;
mod info;
mod projector;
mod reference;
mod render;
mod rig;
mod scene;
mod sensor;
mod stage;
mod state;
mod trigger;

pub use alignment::Alignment;
pub use camera::{EXPOSURE_RANGE_US, GAIN_RANGE, MockCamera, known_scene};
pub use clock::Timing;
pub use config::MockConfig;
pub use factory::MockFactory;
pub use fault::{Fault, FaultKind, FaultParseError};
pub use info::{BACKEND, DEVICE_ID, info};
pub use projector::MockProjector;
pub use reference::{MockReference, REFERENCE_ALBEDO};
pub use rig::MockRig;
pub use scene::{BUILTIN_SIZE, MAX_SIZE, MockScene, SceneError, StageModel};
pub use sensor::CameraModel;
pub use stage::MockStage;
pub use state::MockTarget;
pub use trigger::MockTrigger;
