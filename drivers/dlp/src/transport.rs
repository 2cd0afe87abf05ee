//! The transport seam: one 64-byte report out, one report in, each bounded
//! by a timeout. [`crate::usb::RusbTransport`] is the real one (feature
//! `usb`); [`ScriptedTransport`] replays a script in memory so the protocol
//! can be tested byte for byte without a device.

use std::collections::VecDeque;
use std::time::Duration;

use lamina_drivers::{DriverError, Result};

use crate::codec::REPORT_LEN;

/// Moves HID reports to and from one controller. Owned by one thread.
pub trait Transport: Send {
    /// A name for errors and logs (`dlpc350 001-004`).
    fn name(&self) -> &str;
    /// Sends one report, waiting at most `timeout`.
    fn write_report(&mut self, report: &[u8; REPORT_LEN], timeout: Duration) -> Result<()>;
    /// Receives one report (up to 64 bytes; fewer is a short reply the
    /// codec rejects), waiting at most `timeout`.
    fn read_report(&mut self, timeout: Duration) -> Result<Vec<u8>>;
}

impl<T: Transport + ?Sized> Transport for Box<T> {
    fn name(&self) -> &str {
        (**self).name()
    }
    fn write_report(&mut self, report: &[u8; REPORT_LEN], timeout: Duration) -> Result<()> {
        (**self).write_report(report, timeout)
    }
    fn read_report(&mut self, timeout: Duration) -> Result<Vec<u8>> {
        (**self).read_report(timeout)
    }
}

/// One step a [`ScriptedTransport`] expects or produces.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Step {
    /// The host must write exactly this report.
    Expect([u8; REPORT_LEN]),
    /// The next read returns these bytes.
    Reply(Vec<u8>),
    /// The next read times out (as a device that never answers).
    Silence,
}

/// An in-memory transport that checks every written report against a
/// script and answers reads from it. A write that differs from the script,
/// or any I/O past its end, is an error, never a hang: a timeout is
/// reported at once instead of being waited for.
#[derive(Debug)]
pub struct ScriptedTransport {
    name: String,
    steps: VecDeque<Step>,
    written: Vec<[u8; REPORT_LEN]>,
}

impl ScriptedTransport {
    /// A transport that plays `steps` in order.
    pub fn new(steps: impl IntoIterator<Item = Step>) -> Self {
        Self {
            name: "scripted".into(),
            steps: steps.into_iter().collect(),
            written: Vec::new(),
        }
    }

    /// Every report written so far.
    pub fn written(&self) -> &[[u8; REPORT_LEN]] {
        &self.written
    }

    /// Steps not yet played.
    pub fn remaining(&self) -> usize {
        self.steps.len()
    }

    fn protocol(&self, reason: String) -> DriverError {
        DriverError::Protocol {
            device: self.name.clone(),
            reason,
        }
    }
}

impl Transport for ScriptedTransport {
    fn name(&self) -> &str {
        &self.name
    }

    fn write_report(&mut self, report: &[u8; REPORT_LEN], _timeout: Duration) -> Result<()> {
        self.written.push(*report);
        match self.steps.pop_front() {
            Some(Step::Expect(want)) if want == *report => Ok(()),
            Some(Step::Expect(want)) => Err(self.protocol(format!(
                "script expected report {:02x?}, host wrote {:02x?}",
                &want[..8],
                &report[..8]
            ))),
            Some(other) => Err(self.protocol(format!(
                "script expected {other:?}, host wrote {:02x?}",
                &report[..8]
            ))),
            None => Err(self.protocol("write past the end of the script".into())),
        }
    }

    fn read_report(&mut self, timeout: Duration) -> Result<Vec<u8>> {
        match self.steps.pop_front() {
            Some(Step::Reply(bytes)) => Ok(bytes),
            Some(Step::Silence) | None => Err(DriverError::Timeout {
                device: self.name.clone(),
                operation: "read report",
                after: timeout,
            }),
            Some(Step::Expect(want)) => Err(self.protocol(format!(
                "host read while the script expected the write {:02x?}",
                &want[..8]
            ))),
        }
    }
}
