//! Device seams of a lamina rig.
//!
//! This crate owns the traits every device backend implements — [`Projector`],
//! [`Camera`], [`Stage`], [`TriggerController`] and [`ReferenceTarget`] —
//! plus their factories,
//! [`DeviceInfo`] and [`Selector`]s, the exclusive [`Lease`] a capture holds
//! on the rig, and [`DriverError`], whose variants carry a stable code and a
//! help text an operator can act on.
//!
//! It knows no physics: a [`Pattern`] is geometry (a checker, black, white or
//! a raster), a [`Frame`] is counted 16-bit pixels. The simulated rig
//! (`lamina-mock-hw`) and the real backends implement the same traits, so the
//! daemon cannot tell them apart.
//!
//! # Threads
//! Every trait method may block, always for a bounded time: each takes a
//! timeout or documents its bound. Device objects are `Send` but not `Sync`;
//! the daemon owns each one on a single OS thread (its sequencer thread) and
//! never calls them from tokio's workers. Nothing here calls back into the
//! caller.

mod camera;
mod discovery;
mod error;
mod info;
mod known;
mod lease;
mod projector;
mod reference;
mod stage;
mod trigger;

pub use camera::{Camera, CameraConfig, CameraFactory, CameraMode, Frame, TriggerMode};
pub use discovery::{Discovery, Unusable};
pub use error::{BackendError, DriverError, Result};
pub use info::{DeviceInfo, DeviceRole, Selector};
pub use known::{KnownLayer, KnownMedium, KnownScene};
pub use lamina_pattern::CheckerPattern;
pub use lease::{Lease, Slot};
pub use projector::{Pattern, Projector, ProjectorFactory, Shown};
pub use reference::{ReferenceFactory, ReferenceTarget};
pub use stage::{Position, Stage, StageFactory, StageLimits, StageState, StageStatus};
pub use trigger::{TriggerController, TriggerFactory};
