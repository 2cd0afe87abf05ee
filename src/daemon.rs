//! The daemon's shared state: the store, the rig, the wake-up channel of the
//! sequencer thread, the shutdown signal, cancellation flags, metrics and
//! the sequencer's heartbeat (which gates the systemd watchdog).
//!
//! The store is the single source of truth: every state change and event is
//! written there first, and the store itself then publishes it to live
//! followers ([`Store::subscribe`]). An event stream replays the backlog
//! from the database once and then follows that in-memory broadcast, so a
//! follower never holds the database while the rig and the solver write to
//! it.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::histogram::Histogram;
use tokio::sync::watch;

use crate::config::Config;
use crate::rig::Rig;
use crate::store::{JobError, JobId, JobRecord, JobState, Store};

/// Messages to the sequencer thread.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wake {
    /// A job was queued.
    Job,
    /// The console asked the idle rig for a preview or a test pattern.
    Rig,
    /// Stop after the current step.
    Shutdown,
}

/// Prometheus counters the sequencer updates.
#[derive(Debug, Default)]
pub struct Metrics {
    /// Frames accepted.
    pub frames: Counter,
    /// Stack re-takes.
    pub retakes: Counter,
    /// Seconds from `show` to the frame grabbed.
    pub frame_latency: FrameLatency,
}

/// Wrapper so `Metrics` can derive `Default`.
#[derive(Debug)]
pub struct FrameLatency(pub Histogram);

impl Default for FrameLatency {
    fn default() -> Self {
        Self(Histogram::new([
            0.001, 0.005, 0.01, 0.015, 0.02, 0.03, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5,
        ]))
    }
}

/// When the sequencer loop last proved it was alive.
#[derive(Debug)]
pub struct Heartbeat {
    origin: Instant,
    last_ms: AtomicU64,
}

impl Heartbeat {
    fn new() -> Self {
        Self {
            origin: Instant::now(),
            last_ms: AtomicU64::new(0),
        }
    }

    /// Records a sign of life.
    pub fn beat(&self) {
        self.last_ms
            .store(self.origin.elapsed().as_millis() as u64, Ordering::Relaxed);
    }

    /// Time since the last sign of life.
    pub fn age(&self) -> std::time::Duration {
        let now = self.origin.elapsed().as_millis() as u64;
        std::time::Duration::from_millis(now.saturating_sub(self.last_ms.load(Ordering::Relaxed)))
    }
}

/// Everything the API, the sequencer and the solver share.
pub struct Daemon {
    /// The validated configuration.
    pub config: Config,
    /// The job index.
    pub store: Arc<Store>,
    /// The rig.
    pub rig: Rig,
    /// Its calibrations.
    pub calibrations: crate::calibration::Calibrations,
    /// The API token, if any.
    pub token: Option<String>,
    /// The console's signed-in browser sessions.
    pub sessions: crate::session::Sessions,
    /// The console's requests to the idle rig (preview, test patterns).
    pub rig_requests: crate::rig_requests::RigRequests,
    /// Wakes the sequencer.
    wake: Mutex<std::sync::mpsc::Sender<Wake>>,
    /// `true` once the daemon is stopping: what async waiters (event
    /// streams, a calibration request waiting for its job) watch.
    stopping: watch::Sender<bool>,
    cancels: Mutex<HashMap<String, Arc<AtomicBool>>>,
    /// Scans asked to pause at their next tile boundary.
    pauses: Mutex<std::collections::HashSet<String>>,
    /// Counters.
    pub metrics: Metrics,
    /// The sequencer's heartbeat.
    pub heartbeat: Heartbeat,
    /// Set once SIGTERM arrived.
    pub shutting_down: AtomicBool,
    /// Free space where the captures go.
    pub space: SpaceProbe,
    /// What keeps the daemon from working now (the job index cannot be
    /// written, …), for `/healthz` and the log; `None` when all is well.
    pub problem: Mutex<Option<String>>,
}

/// The free space of the data directory's filesystem, as an unprivileged
/// writer sees it (`statvfs`'s available blocks).
pub struct SpaceProbe {
    path: std::path::PathBuf,
    /// A stand-in for `statvfs`, so that a test can fill a disk it does not
    /// have (set with [`SpaceProbe::replace`]).
    stand_in: Mutex<Option<Box<dyn FnMut() -> u64 + Send>>>,
}

impl SpaceProbe {
    /// The probe of `path`'s filesystem.
    pub fn of(path: &std::path::Path) -> Self {
        Self {
            path: path.to_path_buf(),
            stand_in: Mutex::new(None),
        }
    }

    /// Bytes available now.
    pub fn available(&self) -> std::io::Result<u64> {
        if let Some(f) = self.stand_in.lock().expect("space lock").as_mut() {
            return Ok(f());
        }
        fs4::available_space(&self.path)
    }

    /// Answers `f()` instead of asking the filesystem from now on (tests).
    #[cfg(test)]
    pub fn replace(&self, f: impl FnMut() -> u64 + Send + 'static) {
        *self.stand_in.lock().expect("space lock") = Some(Box::new(f));
    }
}

impl std::fmt::Debug for SpaceProbe {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SpaceProbe")
            .field("path", &self.path)
            .finish()
    }
}

impl std::fmt::Debug for Daemon {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Daemon").field("rig", &self.rig).finish()
    }
}

impl Daemon {
    /// Shared state, plus the receiving end of the sequencer's wake channel.
    pub fn new(
        config: Config,
        store: Arc<Store>,
        rig: Rig,
        token: Option<String>,
    ) -> (Arc<Self>, std::sync::mpsc::Receiver<Wake>) {
        let (tx, rx) = std::sync::mpsc::channel();
        let calibrations = crate::calibration::Calibrations::open(
            store.data_dir(),
            &rig,
            config.calibration.clone(),
        );
        let space = SpaceProbe::of(store.data_dir());
        let d = Arc::new(Self {
            config,
            store,
            rig,
            calibrations,
            token,
            sessions: crate::session::Sessions::default(),
            rig_requests: Default::default(),
            wake: Mutex::new(tx),
            stopping: watch::channel(false).0,
            cancels: Mutex::new(HashMap::new()),
            pauses: Mutex::new(std::collections::HashSet::new()),
            metrics: Metrics::default(),
            heartbeat: Heartbeat::new(),
            shutting_down: AtomicBool::new(false),
            space,
            problem: Mutex::new(None),
        });
        d.heartbeat.beat();
        (d, rx)
    }

    /// Wakes the sequencer.
    pub fn wake(&self, w: Wake) {
        let _ = self.wake.lock().expect("wake lock").send(w);
    }

    /// Writes an event and announces it.
    pub fn event(&self, id: &JobId, kind: &str, data: serde_json::Value) {
        match self.store.append_event(id, kind, &data) {
            Ok(_) => {}
            Err(e) => tracing::error!(job = %id, "could not record event {kind}: {e}"),
        }
    }

    /// Changes a job's state from `from` only (see
    /// [`Store::transition_from`](crate::store::Store::transition_from))
    /// and announces it.
    pub fn transition_from(
        &self,
        id: &JobId,
        from: JobState,
        to: JobState,
    ) -> crate::store::Result<JobRecord> {
        self.store.transition_from(id, from, to, None)
    }

    /// Writes a state change of job `id` (`what`: `failed`, `done`, …) that
    /// must not be lost, and does not give up: while the job index refuses
    /// it (a full disk, a damaged file), the calling thread (the queue or
    /// the solver) waits, backing off from 1 s to 60 s, and `/healthz` and
    /// the log say why. Returns the job once written; `None` if the change
    /// no longer applies (the job moved on: a cancel got there first) or
    /// the daemon is stopping (the next start's recovery marks a job left
    /// `running` `interrupted`).
    pub fn record(
        &self,
        id: &JobId,
        what: &str,
        mut write: impl FnMut() -> crate::store::Result<JobRecord>,
    ) -> Option<JobRecord> {
        let mut wait = std::time::Duration::from_secs(1);
        loop {
            match write() {
                Ok(job) => {
                    self.set_problem(None);
                    return Some(job);
                }
                Err(crate::store::StoreError::InvalidTransition { from, to }) => {
                    tracing::warn!(job = %id, "the job is {from} already; not made {to}");
                    return None;
                }
                Err(e) => {
                    self.set_problem(Some(format!(
                        "cannot record that job {id} is {what} ({}: {e}); the queue waits, next try in {wait:?}",
                        e.code()
                    )));
                    // Backing off in slices, so SIGTERM is not held up.
                    let until = std::time::Instant::now() + wait;
                    while std::time::Instant::now() < until {
                        if self.shutting_down.load(Ordering::SeqCst) {
                            return None;
                        }
                        std::thread::sleep(std::time::Duration::from_millis(100));
                        self.heartbeat.beat();
                    }
                    wait = (wait * 2).min(std::time::Duration::from_secs(60));
                }
            }
        }
    }

    /// The cancellation flag of a job (created on first use).
    pub fn cancel_flag(&self, id: &JobId) -> Arc<AtomicBool> {
        self.cancels
            .lock()
            .expect("cancel lock")
            .entry(id.to_string())
            .or_default()
            .clone()
    }

    /// Job `child` (a scan's tile capture) stops when `flag` (its scan's)
    /// is set, and sets it when it is cancelled itself.
    pub fn share_cancel(&self, child: &JobId, flag: Arc<AtomicBool>) {
        self.cancels
            .lock()
            .expect("cancel lock")
            .insert(child.to_string(), flag);
    }

    /// Asks a running job to stop.
    pub fn request_cancel(&self, id: &JobId) {
        self.cancel_flag(id).store(true, Ordering::SeqCst);
    }

    /// Asks running scan `id` to pause at its next tile boundary.
    pub fn request_pause(&self, id: &JobId) {
        self.pauses
            .lock()
            .expect("pause lock")
            .insert(id.to_string());
    }

    /// Whether scan `id` was asked to pause; the request is taken (a
    /// resumed scan runs on until it is asked again).
    pub fn take_pause(&self, id: &JobId) -> bool {
        self.pauses.lock().expect("pause lock").remove(id.as_str())
    }

    /// The daemon is stopping: no new captures, every running job is
    /// interrupted, the sequencer is woken to stop, and every async waiter
    /// (event streams) sees it.
    pub fn begin_shutdown(&self) {
        self.shutting_down.store(true, Ordering::SeqCst);
        self.interrupt_all();
        self.wake(Wake::Shutdown);
        self.stopping.send_replace(true);
    }

    /// Resolves once [`begin_shutdown`](Self::begin_shutdown) was called.
    pub async fn stopped(&self) {
        let mut rx = self.stopping.subscribe();
        let _ = rx.wait_for(|stopping| *stopping).await;
    }

    /// Sets every running job's cancellation flag (shutdown); the jobs end
    /// `interrupted`, not `cancelled`, because `shutting_down` is set.
    pub fn interrupt_all(&self) {
        for flag in self.cancels.lock().expect("cancel lock").values() {
            flag.store(true, Ordering::SeqCst);
        }
    }

    /// The state a job stopped by its flag ends in: `interrupted` during
    /// shutdown (it may be re-queued), else `cancelled`.
    pub fn stopped_state(&self) -> (JobState, Option<JobError>) {
        if self.shutting_down.load(Ordering::SeqCst) {
            (
                JobState::Interrupted,
                Some(JobError {
                    code: "interrupted".into(),
                    message: "the daemon was stopped during this capture; run it again".into(),
                }),
            )
        } else {
            (JobState::Cancelled, None)
        }
    }

    /// Ends job `id` that stopped on its cancel flag: `cancelled` when an
    /// operator asked, or, when the daemon is going down, `interrupted` as a
    /// crash's recovery would make it (its unfinished directory moved to
    /// `captures/.partial/`, and back to `queued` with `[store]
    /// requeue_interrupted`).
    pub fn end_stopped(&self, id: &JobId) {
        let stopped = self.record(id, "stopped", || match self.stopped_state() {
            (JobState::Interrupted, Some(error)) => {
                let scan = matches!(self.store.get(id), Ok(Some(j)) if j.kind == crate::store::JobKind::Scan);
                let requeue = if scan {
                    self.config.scan.resume_scans
                } else {
                    self.config.store.requeue_interrupted
                };
                self.store.interrupt(id, error, requeue)
            }
            (state, error) => self.store.transition(id, state, error),
        });
        if let Some(job) = stopped {
            tracing::info!(job = %id, "job stopped: {}", job.state.as_str());
        }
    }

    /// Records what keeps the daemon from working (`None`: all is well
    /// again), logging each change once.
    pub fn set_problem(&self, problem: Option<String>) {
        let mut p = self.problem.lock().expect("problem lock");
        if *p != problem {
            match &problem {
                Some(what) => tracing::error!("{what}"),
                None => tracing::info!("recovered: {}", p.as_deref().unwrap_or_default()),
            }
            *p = problem;
        }
    }

    /// What keeps the daemon from working now: the recorded problem (the
    /// job index cannot be written, …), else a data directory with less
    /// free space than `[store] reserve_mb` (every capture would be refused
    /// with `disk_full`), asked of the filesystem now, so it clears as soon
    /// as space is freed. Blocks (`statvfs`).
    pub fn current_problem(&self) -> Option<String> {
        if let Some(p) = self
            .problem
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
        {
            return Some(p);
        }
        let reserve = self.config.store.reserve_mb;
        match self.space.available() {
            Ok(free) if free < reserve << 20 => Some(format!(
                "disk_full: {:.1} MiB free on the data directory's filesystem ({}), under [store] reserve_mb = {reserve}: captures are refused until space is freed",
                free as f64 / f64::from(1u32 << 20),
                self.store.data_dir().display()
            )),
            Ok(_) => None,
            Err(e) => Some(format!(
                "cannot tell the free space of {}: {e}",
                self.store.data_dir().display()
            )),
        }
    }

    /// Forgets a finished job's flag.
    pub fn forget_cancel(&self, id: &JobId) {
        self.cancels
            .lock()
            .expect("cancel lock")
            .remove(id.as_str());
    }
}
