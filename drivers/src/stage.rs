//! The [`Stage`] role: an XY stage that moves the object under the rig.

use serde::{Deserialize, Serialize};

use crate::error::Result;
use crate::info::{DeviceInfo, Selector};

/// Lists and opens stages of one backend.
pub trait StageFactory: Send + Sync {
    /// Backend name, as used in selectors.
    fn backend(&self) -> &'static str;
    /// The stages this backend can see now.
    fn list(&self) -> Result<Vec<DeviceInfo>>;
    /// What this backend sees, including devices it cannot open and why.
    /// The default wraps [`list`](Self::list); backends that can tell a
    /// device they may not open (permission, busy) override it.
    fn discover(&self) -> crate::Discovery {
        crate::Discovery::from_list(crate::DeviceRole::Stage, self.backend(), self.list())
    }
    /// Opens the stage `selector` names.
    fn open(&self, selector: &Selector) -> Result<Box<dyn Stage>>;
}

/// Where the stage is.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Position {
    /// `[x, y]` in millimetres from home.
    pub xy_mm: [f64; 2],
    /// Whether the stage has been homed since power-on (positions are only
    /// meaningful if so).
    pub homed: bool,
}

/// An XY stage, owned by one thread. Every call returns once the motion is
/// complete or its internal timeout (set at open) expired.
pub trait Stage: Send {
    /// What this stage is.
    fn info(&self) -> DeviceInfo;
    /// Drives to the home switches and zeroes the position.
    fn home(&mut self) -> Result<Position>;
    /// Moves to `xy_mm` and waits until settled.
    fn move_to(&mut self, xy_mm: [f64; 2]) -> Result<Position>;
    /// Reads the current position.
    fn position(&mut self) -> Result<Position>;
}
