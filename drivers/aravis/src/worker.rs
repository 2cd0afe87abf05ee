//! [`AravisCamera`]: the [`Camera`] the daemon holds. It owns no Aravis
//! object itself: one worker thread per camera owns the transport (the
//! `ArvCamera`, its stream and buffer pool) and runs the commands the
//! `AravisCamera` sends it over a channel, one at a time. Every call waits
//! for the worker's answer for a bounded time ([`CALL_TIMEOUT`] beyond the
//! call's own timeout) and fails with [`DriverError::Timeout`] past it.
//!
//! Dropping the camera stops acquisition and ends the worker, waiting for it
//! at most [`CALL_TIMEOUT`].

use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender, SyncSender};
use std::time::Duration;

use lamina_drivers::{
    Camera, CameraConfig, CameraMode, DeviceInfo, DriverError, Frame, Result, TriggerMode,
};

use crate::genicam::{CameraOptions, FrameStats, GenicamCamera};
use crate::transport::Transport;

/// How long a call may take beyond its own timeout: control requests are
/// bounded by the transport (Aravis's GVCP timeout and retries), so this is
/// a backstop against a wedged library call.
pub const CALL_TIMEOUT: Duration = Duration::from_secs(5);

type Reply<T> = SyncSender<Result<T>>;

enum Command {
    Configure(CameraConfig, Reply<CameraMode>),
    Start(TriggerMode, Reply<()>),
    Trigger(Reply<()>),
    Grab(Duration, Reply<Frame>),
    Stop(Reply<()>),
    Stats(Reply<FrameStats>),
}

fn serve<T: Transport>(mut cam: GenicamCamera<T>, commands: Receiver<Command>) {
    while let Ok(cmd) = commands.recv() {
        // A reply nobody waits for any more (the caller timed out) is dropped.
        match cmd {
            Command::Configure(c, r) => drop(r.send(cam.configure(&c))),
            Command::Start(m, r) => drop(r.send(cam.start(m))),
            Command::Trigger(r) => drop(r.send(cam.trigger())),
            Command::Grab(t, r) => drop(r.send(cam.grab(t))),
            Command::Stop(r) => drop(r.send(cam.stop())),
            Command::Stats(r) => drop(r.send(Ok(cam.stats()))),
        }
    }
    // The camera handle was dropped: stop acquisition before the transport
    // (and with it the device) goes.
    let _ = cam.stop();
}

/// A GenICam camera owned by its worker thread.
pub struct AravisCamera {
    info: DeviceInfo,
    commands: Option<Sender<Command>>,
    worker: Option<std::thread::JoinHandle<()>>,
    /// Dropped after the worker ended (an in-process fake the camera talks
    /// to, the mark that this process holds the device).
    companions: Vec<Box<dyn Send>>,
}

impl std::fmt::Debug for AravisCamera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("AravisCamera")
            .field("info", &self.info)
            .finish()
    }
}

impl AravisCamera {
    /// Spawns the worker, which builds its transport with `open` (on the
    /// worker thread, so the transport need not be `Send`) and then serves
    /// commands. Waits for `open` at most `open_timeout`.
    pub fn spawn<T, F>(
        info: DeviceInfo,
        options: CameraOptions,
        open_timeout: Duration,
        open: F,
    ) -> Result<Self>
    where
        T: Transport + 'static,
        F: FnOnce() -> Result<T> + Send + 'static,
    {
        let name = info.display_name();
        let (tx, rx) = mpsc::channel();
        let (opened_tx, opened_rx) = mpsc::sync_channel(1);
        let worker_name = name.clone();
        let worker = std::thread::Builder::new()
            .name(format!("aravis {}", info.id))
            .spawn(move || match open() {
                Ok(t) => {
                    let _ = opened_tx.send(Ok(()));
                    serve(GenicamCamera::new(t, worker_name, options), rx);
                }
                Err(e) => drop(opened_tx.send(Err(e))),
            })
            .map_err(|e| DriverError::Io {
                device: name.clone(),
                source: e,
            })?;
        match opened_rx.recv_timeout(open_timeout) {
            Ok(Ok(())) => Ok(Self {
                info,
                commands: Some(tx),
                worker: Some(worker),
                companions: Vec::new(),
            }),
            Ok(Err(e)) => {
                let _ = worker.join();
                Err(e)
            }
            Err(_) => Err(DriverError::Timeout {
                device: name,
                operation: "open",
                after: open_timeout,
            }),
        }
    }

    /// Keeps `companion` alive as long as the camera, dropping it after the
    /// worker ended.
    pub fn with_companion(mut self, companion: Box<dyn Send>) -> Self {
        self.companions.push(companion);
        self
    }

    /// Replaces the identity reported by [`Camera::info`].
    pub(crate) fn with_info(mut self, info: DeviceInfo) -> Self {
        self.info = info;
        self
    }

    fn call<T>(
        &self,
        operation: &'static str,
        extra: Duration,
        make: impl FnOnce(Reply<T>) -> Command,
    ) -> Result<T> {
        let gone = || DriverError::Disconnected {
            device: self.info.display_name(),
            reason: "the camera's worker thread ended".into(),
        };
        let (tx, rx) = mpsc::sync_channel(1);
        self.commands
            .as_ref()
            .ok_or_else(gone)?
            .send(make(tx))
            .map_err(|_| gone())?;
        let after = extra + CALL_TIMEOUT;
        match rx.recv_timeout(after) {
            Ok(r) => r,
            Err(RecvTimeoutError::Timeout) => Err(DriverError::Timeout {
                device: self.info.display_name(),
                operation,
                after,
            }),
            Err(RecvTimeoutError::Disconnected) => Err(gone()),
        }
    }

    /// Frames delivered, incomplete and lost since the camera was opened.
    pub fn stats(&self) -> Result<FrameStats> {
        self.call("stats", Duration::ZERO, Command::Stats)
    }
}

impl Camera for AravisCamera {
    fn info(&self) -> DeviceInfo {
        self.info.clone()
    }

    fn configure(&mut self, config: &CameraConfig) -> Result<CameraMode> {
        self.call("configure", Duration::ZERO, |r| {
            Command::Configure(config.clone(), r)
        })
    }

    fn start(&mut self, trigger: TriggerMode) -> Result<()> {
        self.call("start", Duration::ZERO, |r| Command::Start(trigger, r))
    }

    fn trigger(&mut self) -> Result<()> {
        self.call("trigger", Duration::ZERO, Command::Trigger)
    }

    fn grab(&mut self, timeout: Duration) -> Result<Frame> {
        self.call("grab", timeout, |r| Command::Grab(timeout, r))
    }

    fn stop(&mut self) -> Result<()> {
        self.call("stop", Duration::ZERO, Command::Stop)
    }
}

impl Drop for AravisCamera {
    fn drop(&mut self) {
        // Closing the channel ends the worker's loop; it stops acquisition.
        self.commands = None;
        if let Some(worker) = self.worker.take() {
            let (done_tx, done_rx) = mpsc::sync_channel::<()>(1);
            let joiner = std::thread::spawn(move || {
                let _ = worker.join();
                let _ = done_tx.send(());
            });
            if done_rx.recv_timeout(CALL_TIMEOUT).is_ok() {
                let _ = joiner.join();
            } else {
                tracing::warn!(
                    device = %self.info.display_name(),
                    "the camera worker did not end in {CALL_TIMEOUT:?}; leaving it behind"
                );
            }
        }
        self.companions.clear();
    }
}
