//! The [`ReferenceTarget`] role: a white reference the rig can put in front
//! of the object and take away again (a motorised flip mount or target
//! wheel holding a diffuse white tile), so that the calibrations that need a
//! white surface (`align`, `field`, `response`) can run without an operator.
//!
//! A rig without one is calibrated the way it always was: the operator
//! places the white target before asking for the calibration.

use std::time::Duration;

use crate::error::Result;
use crate::info::{DeviceInfo, Selector};

/// Lists and opens reference targets of one backend.
pub trait ReferenceFactory: Send + Sync {
    /// Backend name, as used in selectors.
    fn backend(&self) -> &'static str;
    /// The reference targets this backend can see now.
    fn list(&self) -> Result<Vec<DeviceInfo>>;
    /// What this backend sees, including devices it cannot open and why.
    fn discover(&self) -> crate::Discovery {
        crate::Discovery::from_list(crate::DeviceRole::Reference, self.backend(), self.list())
    }
    /// Opens the reference target `selector` names.
    fn open(&self, selector: &Selector) -> Result<Box<dyn ReferenceTarget>>;
}

/// A white reference target, owned by one thread. Both calls return once
/// the target has settled, or fail with [`crate::DriverError::Timeout`]
/// after `timeout`.
pub trait ReferenceTarget: Send {
    /// What this target is.
    fn info(&self) -> DeviceInfo;
    /// Puts the white reference in front of the object.
    fn insert(&mut self, timeout: Duration) -> Result<()>;
    /// Takes it away again: the camera sees the object.
    fn retract(&mut self, timeout: Duration) -> Result<()>;
}
