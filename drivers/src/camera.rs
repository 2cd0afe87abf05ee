//! The [`Camera`] role: configure, start in a [`TriggerMode`], grab counted
//! [`Frame`]s with a timeout, stop.

use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::error::Result;
use crate::info::{DeviceInfo, Selector};
use crate::known::KnownScene;

/// Lists and opens cameras of one backend.
pub trait CameraFactory: Send + Sync {
    /// Backend name, as used in selectors.
    fn backend(&self) -> &'static str;
    /// The cameras this backend can see now.
    fn list(&self) -> Result<Vec<DeviceInfo>>;
    /// What this backend sees, including devices it cannot open and why.
    /// The default wraps [`list`](Self::list); backends that can tell a
    /// device they may not open (permission, busy) override it.
    fn discover(&self) -> crate::Discovery {
        crate::Discovery::from_list(crate::DeviceRole::Camera, self.backend(), self.list())
    }
    /// Opens the camera `selector` names.
    fn open(&self, selector: &Selector) -> Result<Box<dyn Camera>>;
}

/// What the capture asks of the camera.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraConfig {
    /// Exposure time in microseconds.
    pub exposure_us: u32,
    /// Analogue gain, linear (1.0 = unity).
    pub gain: f64,
    /// Bits per pixel wanted (8, 10, 12 or 16); the camera may give more.
    pub bit_depth: u8,
}

impl Default for CameraConfig {
    fn default() -> Self {
        Self {
            exposure_us: 10_000,
            gain: 1.0,
            bit_depth: 12,
        }
    }
}

/// What the camera actually gave after [`Camera::configure`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraMode {
    /// Frame width in pixels.
    pub width: u32,
    /// Frame height in pixels.
    pub height: u32,
    /// Significant bits per pixel (frames are left in the low bits of u16).
    pub bit_depth: u8,
    /// Exposure actually set, in microseconds.
    pub exposure_us: u32,
    /// Gain actually set.
    pub gain: f64,
}

/// How exposures are started.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TriggerMode {
    /// The camera exposes continuously; frames are not tied to patterns.
    FreeRun,
    /// Each [`Camera::trigger`] call starts one exposure.
    Software,
    /// An electrical trigger on the given input line starts each exposure.
    Hardware {
        /// Input line number.
        line: u8,
    },
}

/// One camera frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    /// Row-major pixels, `width × height`, in the low `bit_depth` bits.
    pub pixels: Vec<u16>,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Significant bits per pixel.
    pub bit_depth: u8,
    /// The camera's frame counter (consecutive frames differ by one; a gap
    /// means a frame was lost). Backends with narrower counters unwrap them.
    pub frame_id: u64,
    /// The camera's timestamp of the exposure start, nanoseconds on the
    /// device clock (monotone, arbitrary origin).
    pub timestamp_ns: u64,
    /// Exposure of this frame, microseconds.
    pub exposure_us: u32,
}

/// A camera, owned by one thread.
pub trait Camera: Send {
    /// What this camera is.
    fn info(&self) -> DeviceInfo;
    /// Applies `config`; returns what the camera actually set.
    fn configure(&mut self, config: &CameraConfig) -> Result<CameraMode>;
    /// Starts acquisition in `trigger` mode.
    fn start(&mut self, trigger: TriggerMode) -> Result<()>;
    /// Fires one exposure in [`TriggerMode::Software`].
    fn trigger(&mut self) -> Result<()>;
    /// Waits up to `timeout` for the next frame.
    fn grab(&mut self, timeout: Duration) -> Result<Frame>;
    /// Stops acquisition; frames not yet grabbed are discarded.
    fn stop(&mut self) -> Result<()>;
    /// What the camera knows of the scene in front of it (see
    /// [`KnownScene`]): `None`, the default, for every camera in front of
    /// an unknown object.
    fn known_scene(&self) -> Option<KnownScene> {
        None
    }
}
