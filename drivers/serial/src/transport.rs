//! The [`Transport`] seam: one line out, one line in with a timeout. The
//! trigger driver (and, later, a serial XY stage) speaks its protocol through
//! it, so the protocol is tested byte for byte against [`ScriptedTransport`],
//! and the same code runs over a real port through [`SerialTransport`].
//!
//! Errors are `std::io::Error`s with a meaningful kind ([`TimedOut`],
//! [`BrokenPipe`]/[`UnexpectedEof`] for a closed port, [`InvalidData`] for an
//! over-long line); [`to_driver_error`] turns them into [`DriverError`]s
//! ([`DriverError::from_io`] plus serialport's errno-less EIO).
//!
//! [`TimedOut`]: io::ErrorKind::TimedOut
//! [`BrokenPipe`]: io::ErrorKind::BrokenPipe
//! [`UnexpectedEof`]: io::ErrorKind::UnexpectedEof
//! [`InvalidData`]: io::ErrorKind::InvalidData

use std::collections::VecDeque;
use std::io::{self, Read, Write};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use lamina_drivers::DriverError;

use crate::protocol::escape;

/// A line-oriented link to a device. Lines are ASCII without their `\n`.
pub trait Transport: Send {
    /// Sends `line` followed by `\n`.
    fn write_line(&mut self, line: &str) -> io::Result<()>;
    /// Receives the next line (without `\n`), waiting at most `timeout`.
    fn read_line(&mut self, timeout: Duration) -> io::Result<Vec<u8>>;
    /// Throws away whatever was received and not yet read (late replies to
    /// a command that timed out).
    fn discard_input(&mut self) -> io::Result<()>;
    /// Sends `bytes` as they are, with no line end: the single-byte
    /// real-time commands of protocols such as GRBL's (`?`, `!`, `~`,
    /// 0x85, 0x18). A transport that carries only lines keeps this default,
    /// which refuses with [`Unsupported`](io::ErrorKind::Unsupported).
    fn write_bytes(&mut self, bytes: &[u8]) -> io::Result<()> {
        let _ = bytes;
        Err(io::Error::new(
            io::ErrorKind::Unsupported,
            "this transport sends whole lines only",
        ))
    }
}

/// Longest line [`SerialTransport`] buffers before giving up on it.
pub const MAX_RECEIVED_LINE: usize = 256;

/// A [`Transport`] over a serial port (or one end of a pseudo-terminal).
pub struct SerialTransport {
    port: Box<dyn serialport::SerialPort>,
    pending: Vec<u8>,
}

impl std::fmt::Debug for SerialTransport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SerialTransport")
            .field("port", &self.port.name())
            .field("pending", &self.pending.len())
            .finish()
    }
}

/// Serial settings of the lamina-trigger board: 115200 8N1, no flow control.
pub const BAUD_RATE: u32 = 115_200;

impl SerialTransport {
    /// Opens `path` at [`BAUD_RATE`] 8N1 (exclusively: a second opener gets
    /// `device_busy`-like I/O errors, not interleaved lines).
    pub fn open(path: &str) -> Result<Self, serialport::Error> {
        let port = serialport::new(path, BAUD_RATE)
            .timeout(Duration::from_millis(100))
            .open()?;
        Ok(Self::new(port))
    }

    /// Wraps an already open port.
    pub fn new(port: Box<dyn serialport::SerialPort>) -> Self {
        Self {
            port,
            pending: Vec::new(),
        }
    }

    /// Writes `bytes` as they are (the simulator uses it to send garbage).
    pub fn write_raw(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.port.set_timeout(Duration::from_secs(1))?;
        self.port.write_all(bytes)?;
        self.port.flush()
    }

    fn take_line(&mut self) -> Option<Vec<u8>> {
        let end = self.pending.iter().position(|b| *b == b'\n')?;
        let mut line: Vec<u8> = self.pending.drain(..=end).collect();
        line.pop();
        Some(line)
    }
}

impl Transport for SerialTransport {
    fn write_line(&mut self, line: &str) -> io::Result<()> {
        let mut bytes = Vec::with_capacity(line.len() + 1);
        bytes.extend_from_slice(line.as_bytes());
        bytes.push(b'\n');
        self.write_raw(&bytes)
    }

    fn read_line(&mut self, timeout: Duration) -> io::Result<Vec<u8>> {
        let deadline = Instant::now() + timeout;
        let mut chunk = [0u8; 128];
        loop {
            if let Some(line) = self.take_line() {
                return Ok(line);
            }
            if self.pending.len() > MAX_RECEIVED_LINE {
                let garbage = std::mem::take(&mut self.pending);
                return Err(io::Error::new(
                    io::ErrorKind::InvalidData,
                    format!(
                        "no end of line after {} bytes: {}",
                        garbage.len(),
                        escape(&garbage)
                    ),
                ));
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(io::Error::new(io::ErrorKind::TimedOut, "no complete line"));
            }
            self.port.set_timeout(left)?;
            match self.port.read(&mut chunk) {
                Ok(0) => return Err(io::Error::new(io::ErrorKind::UnexpectedEof, "port closed")),
                Ok(n) => self.pending.extend_from_slice(&chunk[..n]),
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => return Err(e),
            }
        }
    }

    fn discard_input(&mut self) -> io::Result<()> {
        self.pending.clear();
        self.port.clear(serialport::ClearBuffer::Input)?;
        Ok(())
    }

    fn write_bytes(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.write_raw(bytes)
    }
}

/// What a [`ScriptedTransport`] does next.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Step {
    /// Expect the host to write exactly this line.
    Expect(String),
    /// Hand this line to the host's next read.
    Reply(Vec<u8>),
    /// Make the host's next read time out.
    Silence,
    /// Make every later call fail as a closed port.
    Close,
}

/// A [`Transport`] that plays a script and records what the host wrote,
/// for byte-exact protocol tests. A write that differs from the script, or
/// a read with nothing scripted, fails the host call with `InvalidInput`
/// (and is recorded), so a test sees it.
#[derive(Clone, Debug, Default)]
pub struct ScriptedTransport {
    script: Arc<Mutex<VecDeque<Step>>>,
    written: Arc<Mutex<Vec<String>>>,
}

impl ScriptedTransport {
    /// A transport playing `steps` in order.
    pub fn new(steps: impl IntoIterator<Item = Step>) -> Self {
        Self {
            script: Arc::new(Mutex::new(steps.into_iter().collect())),
            written: Arc::default(),
        }
    }

    /// Every line the host wrote, in order.
    pub fn written(&self) -> Vec<String> {
        self.written
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    /// Steps not yet played.
    pub fn remaining(&self) -> Vec<Step> {
        self.lock().iter().cloned().collect()
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, VecDeque<Step>> {
        self.script.lock().unwrap_or_else(|p| p.into_inner())
    }
}

fn closed() -> io::Error {
    io::Error::new(io::ErrorKind::BrokenPipe, "port closed")
}

impl Transport for ScriptedTransport {
    fn write_line(&mut self, line: &str) -> io::Result<()> {
        self.written
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .push(line.to_string());
        let mut script = self.lock();
        match script.front() {
            Some(Step::Close) => Err(closed()),
            Some(Step::Expect(want)) if want == line => {
                script.pop_front();
                Ok(())
            }
            other => Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                format!("script expected {other:?}, host wrote {line:?}"),
            )),
        }
    }

    fn read_line(&mut self, timeout: Duration) -> io::Result<Vec<u8>> {
        let mut script = self.lock();
        match script.front() {
            Some(Step::Close) => Err(closed()),
            Some(Step::Reply(_)) => match script.pop_front() {
                Some(Step::Reply(line)) => Ok(line),
                _ => unreachable!("front was a reply"),
            },
            Some(Step::Silence) => {
                script.pop_front();
                Err(io::Error::new(
                    io::ErrorKind::TimedOut,
                    format!("scripted silence ({timeout:?})"),
                ))
            }
            other => Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                format!("script expected {other:?}, host read"),
            )),
        }
    }

    fn discard_input(&mut self) -> io::Result<()> {
        Ok(())
    }
}

/// strerror(EIO), as serialport reports it without the errno.
const EIO_TEXT: &str = "I/O error";

/// Maps a transport error during `operation` (which waited up to `after`)
/// on `device` to the [`DriverError`] an operator sees:
/// [`DriverError::from_io`], plus one quirk.
pub fn to_driver_error(
    device: &str,
    operation: &'static str,
    after: Duration,
    error: io::Error,
) -> DriverError {
    // EIO is what a tty gives once a USB-serial adapter (or the pty
    // master) is gone. serialport drops the errno and keeps only its text
    // (kind `Other`), hence the comparison with EIO's message; `from_io`
    // maps a real EIO the same way.
    if error.kind() == io::ErrorKind::Other && error.to_string() == EIO_TEXT {
        return DriverError::Disconnected {
            device: device.to_string(),
            reason: error.to_string(),
        };
    }
    DriverError::from_io(device, operation, after, error)
}

/// Maps an error opening the port at `path`.
pub fn open_error(path: &str, error: serialport::Error) -> DriverError {
    use serialport::ErrorKind as K;
    match error.kind() {
        K::NoDevice => DriverError::Busy {
            device: path.to_string(),
            holder: format!("another process ({})", error.description),
            waited: Duration::ZERO,
        },
        K::Io(io::ErrorKind::NotFound) => DriverError::NotFound {
            role: "trigger",
            selector: format!("serial:path={path}"),
        },
        K::Io(kind) => to_driver_error(
            path,
            "open",
            Duration::ZERO,
            io::Error::new(kind, error.description),
        ),
        K::InvalidInput | K::Unknown => DriverError::Io {
            device: path.to_string(),
            source: io::Error::other(error),
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn io_errors_map_to_operator_errors() {
        let map = |kind, raw: Option<i32>| {
            let e = match raw {
                Some(code) => io::Error::from_raw_os_error(code),
                None => io::Error::new(kind, "x"),
            };
            to_driver_error("/dev/ttyACM0", "fire", Duration::from_millis(5), e).code()
        };
        use io::ErrorKind as K;
        assert_eq!(map(K::TimedOut, None), "device_timeout");
        assert_eq!(map(K::BrokenPipe, None), "device_disconnected");
        assert_eq!(map(K::UnexpectedEof, None), "device_disconnected");
        assert_eq!(map(K::Other, Some(5)), "device_disconnected");
        let eio = io::Error::other(EIO_TEXT);
        assert_eq!(
            to_driver_error("d", "fire", Duration::ZERO, eio).code(),
            "device_disconnected"
        );
        assert_eq!(map(K::PermissionDenied, None), "device_permission_denied");
        assert_eq!(map(K::Other, Some(13)), "device_permission_denied");
        assert_eq!(map(K::InvalidData, None), "device_protocol");
        assert_eq!(map(K::Other, None), "device_io");
    }

    #[test]
    fn open_errors_name_the_path_and_the_udev_rule() {
        let e = open_error(
            "/dev/lamina-trigger",
            serialport::Error::new(
                serialport::ErrorKind::Io(io::ErrorKind::PermissionDenied),
                "Permission denied",
            ),
        );
        assert_eq!(e.code(), "device_permission_denied");
        assert!(e.to_string().contains("/dev/lamina-trigger"));
        assert!(e.help().contains("udev rule"));
        let e = open_error(
            "/dev/ttyACM9",
            serialport::Error::new(serialport::ErrorKind::Io(io::ErrorKind::NotFound), "gone"),
        );
        assert_eq!(e.code(), "device_not_found");
        let e = open_error(
            "/dev/ttyACM0",
            serialport::Error::new(serialport::ErrorKind::NoDevice, "busy"),
        );
        assert_eq!(e.code(), "device_busy");
    }
}
