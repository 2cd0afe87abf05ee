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
//! triggers, slow readout, a camera knocked out of alignment).
//! [`MockFactory`] is the `mock` backend of all five roles (with the white
//! [`MockReference`] target); [`MockConfig`] is how a configuration asks for a rig.
//!
//! A scene is either one field of view, or a [`Painting`] larger than it:
//! then the layers are the whole painting, the camera sees the window under
//! the stage ([`WindowHandle`], from [`MockRig::window`]), reports that
//! window's layers as its ground truth, and [`MockScene::painting_truth`]
//! is the whole painting to score a mosaic against.
//! [`MockScene::builtin_painting`] is one 3.5 × 3 fields of view large, for
//! scans without files.
//!
//! ```
//! use lamina_mock_hw::{MockRig, MockScene};
//!
//! let mut scene = MockScene::builtin_painting(32, 24); // 112 × 72 px, 10 px/mm
//! scene.medium.psf_radius_px = 8;
//! let rig = MockRig::new(scene, Vec::new()).unwrap();
//! let window = rig.window(); // the rig's stage moves it too
//! window.set_position_mm([2.0, 1.5]); // the field's top-left at (20, 15) px
//! let tile = rig.known_scene().unwrap(); // what the camera reports
//! assert_eq!((tile.layers[0].width, tile.layers[0].height), (32, 24));
//! let whole = &rig.painting_truth().unwrap()[0].radiance;
//! assert_eq!(tile.layers[0].radiance, whole.crop(20, 15, 32, 24).data);
//! ```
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
//! threads; the forward model may use rayon inside a render. The
//! [`WindowHandle`] has its own small lock and may be set from any thread
//! (a real stage's driver) while the rig thread renders.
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
//! [painting]          # optional: the layers are a painting, [projector] its field of view
//! px_per_mm = 10.0    # layer-image px per mm; the rig's mm per projector px is 1/px_per_mm
//! width = 336         # painting size, px: optional with an image-file layer (its own size)
//! height = 288
//! background = 0.0    # optional: every layer's radiance beyond the painting
//! ```
//! A layer image may also be `"natural:SEED"` (any `u64`): a
//! [`natural_texture`], features at every scale, nothing periodic.
//! Unknown keys are errors everywhere; [`SceneError`] names the file and the
//! field. `mock-hw/scenes/two-layer.toml` is a commented example with every
//! key, `mock-hw/scenes/painting.toml` the built-in painting.

mod alignment;
mod camera;
mod clock;
mod config;
mod factory;
mod fault;
mod info;
mod natural;
mod painting;
mod projector;
mod reference;
mod render;
mod rig;
mod scene;
mod sensor;
mod stage;
mod state;
mod trigger;
mod window;

pub use alignment::Alignment;
pub use camera::{EXPOSURE_RANGE_US, GAIN_RANGE, MockCamera, known_scene};
pub use clock::Timing;
pub use config::MockConfig;
pub use factory::MockFactory;
pub use fault::{Fault, FaultKind, FaultParseError};
pub use info::{BACKEND, DEVICE_ID, info};
pub use natural::natural_texture;
pub use painting::{MAX_PAINTING_SIZE, Painting};
pub use projector::MockProjector;
pub use reference::{MockReference, REFERENCE_ALBEDO};
pub use rig::MockRig;
pub use scene::{
    BUILTIN_PAINTING_FIELDS, BUILTIN_PX_PER_MM, BUILTIN_SIZE, MAX_SIZE, MockScene, SceneError,
    StageModel,
};
pub use sensor::CameraModel;
pub use stage::MockStage;
pub use state::MockTarget;
pub use trigger::MockTrigger;
pub use window::WindowHandle;
