//! [`ScriptedPort`]: a [`Transport`] that plays a GRBL conversation, for
//! byte-exact tests of [`GrblStage`](crate::GrblStage) without a port.
//!
//! The script alternates what the host must send ([`Wire::Sent`]: a line
//! with its `\n`, or one real-time byte) and what the controller answers
//! ([`Wire::Recv`]: one line). A read while the script waits for the host
//! to send times out at once: to the driver, whose every wait ends on its
//! first timed-out read, the time it waited has passed. So a script
//! needs no clock: `?` polled every 200 ms is simply `?` after `?`. A
//! read after the end of the script times out too; a write there fails.

use std::collections::VecDeque;
use std::io;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use lamina_driver_serial::Transport;

use crate::protocol::escape;

/// One step of a [`ScriptedPort`]'s script.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Wire {
    /// The host must write exactly these bytes next.
    Sent(Vec<u8>),
    /// The controller sends this line (without `\r\n`).
    Recv(String),
    /// From here on every call fails as a closed port (unplugged).
    HangUp,
}

impl Wire {
    /// The host sends `line` and its `\n`.
    pub fn line(line: &str) -> Self {
        Self::Sent(format!("{line}\n").into_bytes())
    }

    /// The host sends one real-time byte.
    pub fn byte(byte: u8) -> Self {
        Self::Sent(vec![byte])
    }

    /// The controller sends `line`.
    pub fn recv(line: &str) -> Self {
        Self::Recv(line.to_string())
    }
}

#[derive(Debug, Default)]
struct Played {
    script: VecDeque<Wire>,
    wire: Vec<u8>,
    mismatch: Option<String>,
}

/// A scripted GRBL (clones share the script, so a test keeps one to look
/// at what was sent).
#[derive(Clone, Debug, Default)]
pub struct ScriptedPort {
    played: Arc<Mutex<Played>>,
}

impl ScriptedPort {
    /// A port playing `steps` in order.
    pub fn new(steps: impl IntoIterator<Item = Wire>) -> Self {
        Self {
            played: Arc::new(Mutex::new(Played {
                script: steps.into_iter().collect(),
                ..Played::default()
            })),
        }
    }

    /// Every byte the host wrote, in order: lines with their `\n`,
    /// real-time bytes as they are.
    pub fn wire(&self) -> Vec<u8> {
        self.lock().wire.clone()
    }

    /// [`wire`](Self::wire) as text, non-printing bytes escaped (`\x85`).
    pub fn wire_text(&self) -> String {
        escape(&self.wire()).replace("\\x0a", "\n")
    }

    /// Steps not played yet.
    pub fn remaining(&self) -> Vec<Wire> {
        self.lock().script.iter().cloned().collect()
    }

    /// The first write that differed from the script, if any.
    pub fn mismatch(&self) -> Option<String> {
        self.lock().mismatch.clone()
    }

    fn lock(&self) -> MutexGuard<'_, Played> {
        self.played.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn write(&mut self, bytes: &[u8]) -> io::Result<()> {
        let mut p = self.lock();
        if matches!(p.script.front(), Some(Wire::HangUp)) {
            return Err(closed());
        }
        p.wire.extend_from_slice(bytes);
        match p.script.front() {
            Some(Wire::Sent(want)) if want == bytes => {
                p.script.pop_front();
                Ok(())
            }
            other => {
                let message = format!("script expected {other:?}, host wrote `{}`", escape(bytes));
                p.mismatch.get_or_insert(message.clone());
                Err(io::Error::new(io::ErrorKind::InvalidInput, message))
            }
        }
    }
}

fn closed() -> io::Error {
    io::Error::new(io::ErrorKind::BrokenPipe, "port closed")
}

impl Transport for ScriptedPort {
    fn write_line(&mut self, line: &str) -> io::Result<()> {
        self.write(format!("{line}\n").as_bytes())
    }

    fn write_bytes(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.write(bytes)
    }

    fn read_line(&mut self, timeout: Duration) -> io::Result<Vec<u8>> {
        let mut p = self.lock();
        match p.script.front() {
            Some(Wire::HangUp) => Err(closed()),
            Some(Wire::Recv(_)) => match p.script.pop_front() {
                Some(Wire::Recv(line)) => Ok(format!("{line}\r").into_bytes()),
                _ => unreachable!("the front was a line to receive"),
            },
            Some(Wire::Sent(_)) => Err(io::Error::new(
                io::ErrorKind::TimedOut,
                format!("nothing to receive ({timeout:?})"),
            )),
            None => Err(io::Error::new(
                io::ErrorKind::TimedOut,
                format!("the script is over ({timeout:?})"),
            )),
        }
    }

    fn discard_input(&mut self) -> io::Result<()> {
        Ok(())
    }
}
