//! The simulated lamina-trigger board: [`Board`] is the firmware's logic in
//! Rust (the same replies, byte for byte), and [`SimulatedController`] runs
//! it on one end of a pseudo-terminal pair, so the real driver, opened by
//! path, cannot tell it from a USB-serial board.
//!
//! The simulator thread owns the pty master; it reads with a short timeout
//! so that [`SimulatedController`]'s drop (or [`hang_up`]) stops it within
//! that bound.
//!
//! [`hang_up`]: SimulatedController::hang_up

use std::io;
use std::os::fd::AsRawFd;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::Duration;

use crate::protocol::{BoardError, Command, MAX_LINE, PROTOCOL_VERSION, Reply, Status};
use crate::transport::{SerialTransport, Transport};

/// The firmware version the simulated board reports.
pub const SIM_FIRMWARE: &str = "sim-1.0.0";

/// The board's logic: one command line in, one reply line out.
#[derive(Clone, Debug)]
pub struct Board {
    /// Counters and settings, as `STATUS` reports them.
    pub status: Status,
    /// The protocol version the board speaks.
    pub protocol: u32,
    /// The firmware version it reports.
    pub firmware: String,
}

impl Default for Board {
    fn default() -> Self {
        Self {
            status: Status {
                width_us: 100,
                ..Status::default()
            },
            protocol: PROTOCOL_VERSION,
            firmware: SIM_FIRMWARE.to_string(),
        }
    }
}

impl Board {
    /// The reply to one received line (without its `\n`).
    pub fn handle(&mut self, line: &[u8]) -> Reply {
        let reply = self.answer(line);
        if matches!(reply, Reply::Error { .. }) {
            self.status.errors += 1;
        }
        reply
    }

    fn answer(&mut self, line: &[u8]) -> Reply {
        let err = |e: BoardError, text: String| Reply::Error {
            code: e.code(),
            text,
        };
        if line.len() > MAX_LINE {
            return err(
                BoardError::LineTooLong,
                format!("line longer than {MAX_LINE} bytes"),
            );
        }
        let Ok(text) = std::str::from_utf8(line) else {
            return err(BoardError::UnknownCommand, "not ASCII".into());
        };
        match Command::parse(text) {
            Err((e, text)) => err(e, text),
            Ok(Command::Hello(v)) if v != self.protocol => err(
                BoardError::UnsupportedVersion,
                format!("protocol {v} not supported (have {})", self.protocol),
            ),
            Ok(Command::Hello(_)) => Reply::Hello {
                protocol: self.protocol,
                firmware: self.firmware.clone(),
            },
            Ok(Command::Delay(us)) => {
                self.status.delay_us = us;
                Reply::Delay(us)
            }
            Ok(Command::Width(us)) => {
                self.status.width_us = us;
                Reply::Width(us)
            }
            Ok(Command::Arm(n)) => {
                self.status.armed = n;
                Reply::Arm(n)
            }
            Ok(Command::Fire) => {
                self.status.count += 1;
                Reply::Fired(self.status.count)
            }
            Ok(Command::Status) => Reply::Status(self.status),
        }
    }

    /// A latch edge from the projector: fires one armed pulse, if any.
    pub fn latch(&mut self) {
        if self.status.armed > 0 {
            self.status.armed -= 1;
            self.status.count += 1;
        }
    }
}

/// A misbehaviour the simulated board shows from now on.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Fault {
    /// Read commands but never answer.
    Silent,
    /// Answer every command with these raw bytes instead of its reply.
    Garbage(Vec<u8>),
}

#[derive(Debug, Default)]
struct SimState {
    board: Board,
    fault: Option<Fault>,
    received: Vec<Vec<u8>>,
}

/// A simulated board serving on a pseudo-terminal; open [`path`](Self::path)
/// (`serial:path=…`) to talk to it. Dropping it closes the pty.
#[derive(Debug)]
pub struct SimulatedController {
    path: PathBuf,
    state: Arc<Mutex<SimState>>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

/// How often the simulator thread checks whether it should stop.
const POLL: Duration = Duration::from_millis(20);

impl SimulatedController {
    /// Creates a pty pair and serves a fresh [`Board`] on its master side.
    pub fn spawn() -> io::Result<Self> {
        Self::spawn_board(Board::default())
    }

    /// Like [`spawn`](Self::spawn), with the given board (e.g. another
    /// protocol version).
    pub fn spawn_board(board: Board) -> io::Result<Self> {
        let (master, slave) = serialport::TTYPort::pair().map_err(io::Error::from)?;
        let path = std::fs::read_link(format!("/proc/self/fd/{}", slave.as_raw_fd()))?;
        let state = Arc::new(Mutex::new(SimState {
            board,
            ..SimState::default()
        }));
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let (state, stop) = (Arc::clone(&state), Arc::clone(&stop));
            std::thread::Builder::new()
                .name("trigger-sim".into())
                .spawn(move || {
                    // The slave stays open here so the master does not see a
                    // hang-up while no driver has the port open.
                    let _slave = slave;
                    serve(SerialTransport::new(Box::new(master)), &state, &stop);
                })?
        };
        Ok(Self {
            path,
            state,
            stop,
            thread: Some(thread),
        })
    }

    /// The pty path a driver opens (`/dev/pts/N`).
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The selector that opens this board (`serial:path=/dev/pts/N`).
    pub fn selector(&self) -> String {
        format!("serial:path={}", self.path.display())
    }

    /// Makes the board misbehave from now on (`None` heals it).
    pub fn set_fault(&self, fault: Option<Fault>) {
        self.lock().fault = fault;
    }

    /// A latch edge on the board's projector input.
    pub fn latch(&self) {
        self.lock().board.latch();
    }

    /// The board's state now.
    pub fn status(&self) -> Status {
        self.lock().board.status
    }

    /// Every line the board received, in order (without `\n`).
    pub fn received(&self) -> Vec<Vec<u8>> {
        self.lock().received.clone()
    }

    /// Unplugs the board: stops the thread and closes both pty ends; the
    /// driver's next call sees a closed port. Returns once it is closed.
    pub fn hang_up(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }

    fn lock(&self) -> MutexGuard<'_, SimState> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }
}

impl Drop for SimulatedController {
    fn drop(&mut self) {
        self.hang_up();
    }
}

fn serve(mut port: SerialTransport, state: &Mutex<SimState>, stop: &AtomicBool) {
    while !stop.load(Ordering::SeqCst) {
        let line = match port.read_line(POLL) {
            Ok(line) => line,
            Err(e) if e.kind() == io::ErrorKind::TimedOut => continue,
            // An over-long line: the board answers it like the firmware.
            Err(e) if e.kind() == io::ErrorKind::InvalidData => vec![b'x'; MAX_LINE + 1],
            Err(_) => return,
        };
        let line = line.strip_suffix(b"\r").unwrap_or(&line).to_vec();
        let out = {
            let mut st = state.lock().unwrap_or_else(|p| p.into_inner());
            st.received.push(line.clone());
            match st.fault.clone() {
                Some(Fault::Silent) => None,
                Some(Fault::Garbage(bytes)) => Some(bytes),
                None => Some(format!("{}\n", st.board.handle(&line)).into_bytes()),
            }
        };
        if let Some(bytes) = out
            && port.write_raw(&bytes).is_err()
        {
            return;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_board_counts_fires_and_armed_latches_and_errors() {
        let mut b = Board::default();
        assert_eq!(
            b.handle(b"HELLO 1").to_string(),
            "HELLO lamina-trigger 1 sim-1.0.0"
        );
        assert_eq!(b.handle(b"FIRE").to_string(), "OK FIRE 1");
        assert_eq!(b.handle(b"ARM 2").to_string(), "OK ARM 2");
        b.latch();
        b.latch();
        b.latch(); // not armed any more: no pulse
        assert_eq!(b.handle(b"FIRE").to_string(), "OK FIRE 4");
        assert_eq!(
            b.handle(b"HELLO 2").to_string(),
            "ERR 4 protocol 2 not supported (have 1)"
        );
        assert_eq!(
            b.handle(&[b'A'; 64]).to_string(),
            "ERR 5 line longer than 63 bytes"
        );
        assert_eq!(
            b.handle(b"STATUS").to_string(),
            "OK STATUS armed=0 count=4 errors=2 delay=0 width=100"
        );
    }
}
