//! The simulated GRBL controller: [`SimulatedGrbl`] is Grbl 1.1's
//! behaviour over simulated time, and [`GrblSimulator`] serves it on one
//! end of a pseudo-terminal pair, so the real driver, opened by path,
//! cannot tell it from a USB-serial board.
//!
//! The simulator keeps no end of the slave side open, and watches the
//! slave's device node with inotify: when a program opens the port while
//! nobody had it open, the controller resets, as an Arduino does when DTR
//! rises (boot delay, then the welcome line). Closing and reopening resets
//! it again, however quickly it happens; a second opener (refused by the
//! port's lock) does not.
//!
//! One thread owns the pty master. It waits at most 10 ms at a time, so
//! calls on [`GrblSimulator`] take effect within that bound, and those that
//! make the controller speak ([`silent_reset`](GrblSimulator::silent_reset),
//! [`trip_hard_limit`](GrblSimulator::trip_hard_limit)) return once what it
//! said is written to the pty. The kernel hands it to the reader a moment
//! later: a driver call right after may see it, or see it while it waits
//! for its own answer (both are tested as such).

mod machine;

use std::io::{self, Read, Write};
use std::os::fd::AsRawFd;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use std::mem::MaybeUninit;
use std::os::fd::OwnedFd;

use rustix::fs::inotify;
use serialport::{SerialPort, TTYPort};

pub use machine::{
    Fault, GRBL_WELCOME, PLANNER_BLOCKS, Received, SimConfig, SimSnapshot, SimState, SimulatedGrbl,
};

/// The longest the server thread waits before looking at its state again.
const TICK: Duration = Duration::from_millis(10);
/// How long a call waits for the server thread to act on it.
const CALL_TIMEOUT: Duration = Duration::from_secs(5);

#[derive(Debug)]
struct Shared {
    machine: SimulatedGrbl,
    start: Instant,
    scale: f64,
    /// Whether a program has the port open.
    connected: bool,
    /// How often the port was opened.
    opens: u32,
    /// Bumped each time the server thread has written the output.
    flushed: u64,
    finished: bool,
}

impl Shared {
    /// Simulated seconds now.
    fn now(&self) -> f64 {
        self.start.elapsed().as_secs_f64() / self.scale
    }
}

/// A simulated GRBL controller on a pseudo-terminal; open
/// [`path`](Self::path) (selector [`selector`](Self::selector)) to talk
/// to it. Dropping it unplugs it.
#[derive(Debug)]
pub struct GrblSimulator {
    path: PathBuf,
    shared: Arc<(Mutex<Shared>, Condvar)>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl GrblSimulator {
    /// Serves a controller set up as `config`.
    pub fn spawn(config: SimConfig) -> io::Result<Self> {
        let (master, slave) = TTYPort::pair().map_err(io::Error::from)?;
        let path = std::fs::read_link(format!("/proc/self/fd/{}", slave.as_raw_fd()))?;
        // No slave end stays open here: a driver's opening is the reset,
        // seen through inotify (watched before this returns, so no opening
        // is missed).
        drop(slave);
        let openings =
            inotify::init(inotify::CreateFlags::NONBLOCK | inotify::CreateFlags::CLOEXEC)?;
        inotify::add_watch(
            &openings,
            &path,
            inotify::WatchFlags::OPEN | inotify::WatchFlags::CLOSE,
        )?;
        let scale = if config.time_scale > 0.0 {
            config.time_scale
        } else {
            1e-9
        };
        let shared = Arc::new((
            Mutex::new(Shared {
                machine: SimulatedGrbl::new(&config),
                start: Instant::now(),
                scale,
                connected: false,
                opens: 0,
                flushed: 0,
                finished: false,
            }),
            Condvar::new(),
        ));
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let (shared, stop) = (Arc::clone(&shared), Arc::clone(&stop));
            std::thread::Builder::new()
                .name("grbl-sim".into())
                .spawn(move || serve(master, &openings, &shared, &stop))?
        };
        Ok(Self {
            path,
            shared,
            stop,
            thread: Some(thread),
        })
    }

    /// The pty path a driver opens (`/dev/pts/N`).
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The selector that opens it (`grbl:path=/dev/pts/N`).
    pub fn selector(&self) -> String {
        format!("grbl:path={}", self.path.display())
    }

    fn lock(&self) -> MutexGuard<'_, Shared> {
        self.shared.0.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Runs `change` on the controller now, then waits until the server
    /// thread has written what it said and `done` holds.
    fn act(
        &self,
        change: impl FnOnce(&mut SimulatedGrbl, f64),
        done: impl Fn(&SimulatedGrbl) -> bool,
    ) -> io::Result<()> {
        let (_, cond) = &*self.shared;
        let mut st = self.lock();
        let now = st.now();
        change(&mut st.machine, now);
        let generation = st.flushed;
        let deadline = Instant::now() + CALL_TIMEOUT;
        while !(st.flushed > generation && done(&st.machine)) {
            if st.finished {
                return Err(io::Error::new(
                    io::ErrorKind::BrokenPipe,
                    "simulator stopped",
                ));
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(io::Error::new(
                    io::ErrorKind::TimedOut,
                    "simulator did not act",
                ));
            }
            st = cond
                .wait_timeout(st, left)
                .unwrap_or_else(|p| p.into_inner())
                .0;
        }
        Ok(())
    }

    /// Adds a fault from now on.
    pub fn inject(&self, fault: Fault) {
        self.lock().machine.inject(fault);
    }

    /// The controller resets by itself now (a brown-out); returns once its
    /// welcome line is in the pty (after the boot delay).
    pub fn silent_reset(&self) -> io::Result<()> {
        self.act(|m, now| m.power_up(now), |m| !m.booting())
    }

    /// A limit switch trips now; returns once `ALARM:1` is in the pty.
    pub fn trip_hard_limit(&self) -> io::Result<()> {
        self.act(
            |m, now| {
                m.advance(now);
                m.hard_limit();
            },
            |_| true,
        )
    }

    /// The controller's state now.
    pub fn snapshot(&self) -> SimSnapshot {
        let mut st = self.lock();
        let now = st.now();
        st.machine.advance(now);
        st.machine.snapshot()
    }

    /// Waits until the controller's state satisfies `done` (checked as
    /// simulated time passes, at least every 5 ms), at most `timeout`;
    /// whether it did. For a test that must act while the controller is
    /// in some state (e.g. hung mid-move, to kill its daemon then).
    pub fn wait_until(&self, timeout: Duration, done: impl Fn(&SimSnapshot) -> bool) -> bool {
        let (_, cond) = &*self.shared;
        let deadline = Instant::now() + timeout;
        let mut st = self.lock();
        loop {
            let now = st.now();
            st.machine.advance(now);
            if done(&st.machine.snapshot()) {
                return true;
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return false;
            }
            st = cond
                .wait_timeout(st, left.min(Duration::from_millis(5)))
                .unwrap_or_else(|p| p.into_inner())
                .0;
        }
    }

    /// Everything the controller received, in order.
    pub fn received(&self) -> Vec<Received> {
        self.lock().machine.received().to_vec()
    }

    /// The lines it received (no real-time bytes).
    pub fn received_lines(&self) -> Vec<String> {
        self.received()
            .into_iter()
            .filter_map(|r| match r {
                Received::Line(l) => Some(l),
                Received::Realtime(_) => None,
            })
            .collect()
    }

    /// How many times it received the real-time byte `byte`.
    pub fn realtime_count(&self, byte: u8) -> usize {
        self.received()
            .iter()
            .filter(|r| **r == Received::Realtime(byte))
            .count()
    }

    /// How often a program has opened the port (each opening reset it).
    pub fn opens(&self) -> u32 {
        self.lock().opens
    }

    /// Whether the simulator has stopped (unplugged by a fault or
    /// [`hang_up`](Self::hang_up)).
    pub fn finished(&self) -> bool {
        self.lock().finished
    }

    /// Unplugs it: stops the thread and closes the pty; the driver's next
    /// call sees a closed port. Returns once it is closed.
    pub fn hang_up(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for GrblSimulator {
    fn drop(&mut self) {
        self.hang_up();
    }
}

/// Opening and closing events of the port since the last call: whether
/// it went from closed to open (a reset), and how many have it open now.
fn openings(fd: &OwnedFd, openers: &mut u32) -> bool {
    let mut buf = [MaybeUninit::<u8>::uninit(); 1024];
    let mut reader = inotify::Reader::new(fd, &mut buf);
    let mut reset = false;
    while let Ok(event) = reader.next() {
        let flags = event.events();
        if flags.contains(inotify::ReadFlags::OPEN) {
            *openers += 1;
            reset |= *openers == 1;
        }
        if flags.intersects(inotify::ReadFlags::CLOSE_WRITE | inotify::ReadFlags::CLOSE_NOWRITE) {
            *openers = openers.saturating_sub(1);
        }
    }
    reset
}

fn serve(
    mut master: TTYPort,
    watch: &OwnedFd,
    shared: &(Mutex<Shared>, Condvar),
    stop: &AtomicBool,
) {
    let (lock, cond) = shared;
    let state = || lock.lock().unwrap_or_else(|p| p.into_inner());
    let mut buf = [0u8; 256];
    let mut openers = 0;
    while !stop.load(Ordering::SeqCst) {
        let reset = openings(watch, &mut openers);
        let wait = {
            let mut st = state();
            st.connected = openers > 0;
            if reset {
                // DTR rises: the board resets.
                st.opens += 1;
                let now = st.now();
                st.machine.power_up(now);
            }
            st.machine.next_event().map_or(TICK, |t| {
                Duration::from_secs_f64(((t - st.now()) * st.scale).max(0.0)).min(TICK)
            })
        };
        let read = if openers > 0 {
            let _ = master.set_timeout(wait);
            master.read(&mut buf)
        } else {
            std::thread::sleep(wait.min(Duration::from_millis(2)));
            Err(io::ErrorKind::TimedOut.into())
        };
        let output = {
            let mut st = state();
            let now = st.now();
            if let Ok(n) = read {
                st.machine.receive(&buf[..n], now);
            }
            st.machine.advance(now);
            if st.machine.unplugged() {
                break;
            }
            let out = st.machine.take_output();
            if st.connected { out } else { Vec::new() }
        };
        if !output.is_empty() {
            let _ = master.set_timeout(Duration::from_secs(1));
            let _ = master.write_all(&output).and_then(|()| master.flush());
        }
        let mut st = state();
        st.flushed += 1;
        cond.notify_all();
    }
    // Finished before the pty closes: whoever sees the hang-up sees this.
    let mut st = state();
    st.finished = true;
    cond.notify_all();
    drop(st);
    drop(master);
}
