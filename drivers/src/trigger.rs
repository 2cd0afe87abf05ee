//! The [`TriggerController`] role: a small board that fires the camera's
//! trigger line when the projector's pattern is latched, and counts pulses.

use std::time::Duration;

use crate::error::Result;
use crate::info::{DeviceInfo, Selector};

/// Lists and opens trigger controllers of one backend.
pub trait TriggerFactory: Send + Sync {
    /// Backend name, as used in selectors.
    fn backend(&self) -> &'static str;
    /// The controllers this backend can see now.
    fn list(&self) -> Result<Vec<DeviceInfo>>;
    /// What this backend sees, including devices it cannot open and why.
    /// The default wraps [`list`](Self::list); backends that can tell a
    /// device they may not open (permission, busy) override it.
    fn discover(&self) -> crate::Discovery {
        crate::Discovery::from_list(crate::DeviceRole::Trigger, self.backend(), self.list())
    }
    /// Opens the controller `selector` names.
    fn open(&self, selector: &Selector) -> Result<Box<dyn TriggerController>>;
}

/// A trigger controller, owned by one thread.
pub trait TriggerController: Send {
    /// What this controller is.
    fn info(&self) -> DeviceInfo;
    /// Sets the pulse delay after the projector's latch and the pulse width.
    fn configure(&mut self, delay: Duration, width: Duration) -> Result<()>;
    /// Fires one pulse now and waits up to `timeout` for the board to
    /// acknowledge it; returns the board's pulse count.
    fn fire(&mut self, timeout: Duration) -> Result<u64>;
    /// The board's pulse count.
    fn count(&mut self) -> Result<u64>;
}
