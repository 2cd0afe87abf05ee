//! The daemon's crash-safe job store: the job index in SQLite and the layout of
//! the data directory. This module holds the store's vocabulary (job states,
//! ids, records, events, and [`StoreError`], every way the store can fail,
//! with a stable code and help text); `index` implements the store on it.
//!
//! [`Store`] owns the data directory of one running daemon. It records every
//! job (its request, state, progress, error, retakes and attempts) and an
//! append-only event log per job, and it hands out the directory each capture
//! is written into. It does not write captures itself: the daemon writes each
//! with `lamina_capture::CaptureWriter` into [`Store::prepare_capture_dir`],
//! frames one by one and `manifest.json` last, so a capture directory without
//! a manifest is never a complete capture.
//!
//! # Data directory layout
//!
//! ```text
//! <data_dir>/lamina.db            job index (SQLite, WAL, synchronous=FULL)
//! <data_dir>/lamina.db-wal, -shm  SQLite's write-ahead log (part of the database)
//! <data_dir>/lock                 held with an exclusive file lock while a daemon runs;
//!                                 holds the holder's pid for the error message
//! <data_dir>/captures/<id>/       one lamina.capture/1 directory per job
//!                                 (raw frames, manifest.json, results/)
//! <data_dir>/captures/.partial/   unfinished attempts, moved aside as <id>-<attempt>
//!                                 when interrupted or retried; never deleted
//!                                 silently, kept for forensics
//! ```
//!
//! # Job states
//!
//! ```text
//!  create ─▶ queued ─────▶ running ─────▶ solving ─────▶ done
//!              ▲ │           │ │ │          │ │ │
//!              │ │           │ │ └─▶ failed ◀─┘ │ │
//!              │ └───────────│─┴──▶ cancelled ◀─┘ │
//!              │             ▼                    │
//!              └──────── interrupted ◀────────────┘
//!
//!  scans also:  running ◀──▶ paused ──▶ failed | cancelled | interrupted
//! ```
//!
//! Allowed: `queued → running | cancelled`; `running → solving | failed |
//! cancelled | interrupted | paused`; `solving → done | failed | cancelled |
//! interrupted`; `paused → running | failed | cancelled | interrupted`
//! (only scans pause, at a tile boundary); `interrupted → queued`. `done`, `failed` and `cancelled` are
//! terminal. Entering `running` starts an attempt (`attempts += 1`,
//! `started_at`); entering a terminal state sets `finished_at`.
//!
//! # Crash safety
//!
//! Every change to the database is one SQLite transaction, and with WAL and
//! `synchronous=FULL` a committed transaction survives a power cut. Directory
//! moves are `rename`s followed by an fsync of both parent directories. When
//! [`Store::open`] finds jobs left `running` or `solving` by a daemon that
//! stopped, it marks them `interrupted` (error code `interrupted`), moves their
//! unfinished capture directories aside into `captures/.partial/`, and, if
//! asked, puts them back in the queue; each change is recorded as a `state`
//! event.
//!
//! All timestamps are RFC 3339 UTC with milliseconds
//! (`2026-03-01T14:05:09.042Z`).

mod clock;
mod index;
mod scans;
#[cfg(test)]
mod tests;

use std::fmt;
use std::path::PathBuf;
use std::str::FromStr;

use serde::{Deserialize, Deserializer, Serialize, Serializer};

pub(crate) use clock::now_rfc3339;
pub use index::Store;
pub use scans::{NewTile, TileChange, TileRecord, TileState};

/// The state of a job. See the [module documentation](self) for the diagram.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    PartialOrd,
    Ord,
    Hash,
    Serialize,
    Deserialize,
    utoipa::ToSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum JobState {
    /// Waiting for the rig.
    Queued,
    /// Capturing frames.
    Running,
    /// The capture is complete; the solver is running.
    Solving,
    /// Solved; results are in the capture directory's `results/`.
    Done,
    /// Stopped by an error (see the job's `error`).
    Failed,
    /// Stopped on request.
    Cancelled,
    /// The daemon stopped while the job was running or solving; it can be
    /// requeued.
    Interrupted,
    /// A scan waiting at a tile boundary, off the rig thread (its devices
    /// free for other jobs and the operator): asked to, or stopped by a
    /// suspender (a full disk, a stage alarm) until its cause clears. The
    /// job's `error` says why. Resuming queues it again.
    Paused,
}

impl JobState {
    /// Every state, in declaration order.
    pub const ALL: [JobState; 8] = [
        JobState::Queued,
        JobState::Running,
        JobState::Solving,
        JobState::Done,
        JobState::Failed,
        JobState::Cancelled,
        JobState::Interrupted,
        JobState::Paused,
    ];

    /// The names of [`ALL`](Self::ALL), as [`as_str`](Self::as_str) spells them.
    pub const NAMES: [&'static str; 8] = [
        "queued",
        "running",
        "solving",
        "done",
        "failed",
        "cancelled",
        "interrupted",
        "paused",
    ];

    /// The snake_case name (as in JSON and in the database).
    pub fn as_str(self) -> &'static str {
        Self::NAMES[self as usize]
    }

    /// `done`, `failed` or `cancelled`: the job will not change again.
    pub fn is_terminal(self) -> bool {
        matches!(self, Self::Done | Self::Failed | Self::Cancelled)
    }

    /// Whether the state machine allows `self → to`.
    pub fn can_become(self, to: JobState) -> bool {
        use JobState::*;
        matches!(
            (self, to),
            (Queued, Running | Cancelled | Paused)
                | (
                    Running,
                    Solving | Done | Failed | Cancelled | Interrupted | Paused
                )
                | (Paused, Queued | Failed | Cancelled | Interrupted)
                | (Solving, Done | Failed | Cancelled | Interrupted)
                | (Interrupted, Queued)
        )
    }
}

impl fmt::Display for JobState {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for JobState {
    type Err = StoreError;

    fn from_str(s: &str) -> Result<Self> {
        Self::NAMES
            .iter()
            .position(|n| *n == s)
            .map(|i| Self::ALL[i])
            .ok_or_else(|| StoreError::BadJobState {
                input: truncated(s),
            })
    }
}

/// A job id: 1 to 64 characters of `[a-z0-9-]`, so it is always a safe single
/// path component and URL segment (`..`, `/`, `%2F` cannot occur).
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct JobId(String);

impl JobId {
    /// Longest accepted id.
    pub const MAX_LEN: usize = 64;

    /// A new id: `c` + UTC `yyyymmdd-hhmmss` + `-` + 6 random hex digits,
    /// e.g. `c20260301-140509-3fa9c2`.
    pub fn generate() -> JobId {
        let r: u32 = rand::random();
        JobId(format!("c{}-{:06x}", clock::now_compact(), r & 0xff_ffff))
    }

    /// The id as a string.
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl fmt::Display for JobId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl FromStr for JobId {
    type Err = StoreError;

    fn from_str(s: &str) -> Result<Self> {
        let bad = |reason| StoreError::BadJobId {
            input: truncated(s),
            reason,
        };
        if s.is_empty() {
            return Err(bad("it is empty"));
        }
        if s.len() > Self::MAX_LEN {
            return Err(bad("it is longer than 64 characters"));
        }
        if !s
            .bytes()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-')
        {
            return Err(bad(
                "only lowercase letters a-z, digits 0-9 and '-' are allowed",
            ));
        }
        Ok(JobId(s.to_owned()))
    }
}

impl Serialize for JobId {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.serialize_str(&self.0)
    }
}

impl<'de> Deserialize<'de> for JobId {
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

/// Why a job failed or was interrupted.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct JobError {
    /// Stable snake_case code (e.g. `interrupted`, or a capture/driver error code).
    pub code: String,
    /// Human-readable message.
    pub message: String,
}

impl JobError {
    /// A `JobError` from a code and a message.
    pub fn new(code: impl Into<String>, message: impl Into<String>) -> Self {
        Self {
            code: code.into(),
            message: message.into(),
        }
    }
}

/// How far a job has got.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct Progress {
    /// Frames captured so far in this attempt.
    pub frames_done: u32,
    /// Frames the capture will have (54 for the standard pattern set).
    pub frames_total: u32,
    /// The current stage of the solve (free-form, e.g. `"slices"`), if any.
    pub stage: Option<String>,
    /// Units done in the current stage.
    pub stage_done: u64,
    /// Units in the current stage.
    pub stage_total: u64,
}

/// A job as stored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JobRecord {
    /// Its id.
    pub id: JobId,
    /// What it does on the rig.
    pub kind: JobKind,
    /// Its current state.
    pub state: JobState,
    /// A free-form label given at creation.
    pub label: Option<String>,
    /// The request it was created with, as given.
    pub request: serde_json::Value,
    /// When it was created.
    pub created_at: String,
    /// When its latest attempt entered `running`.
    pub started_at: Option<String>,
    /// When it entered a terminal state.
    pub finished_at: Option<String>,
    /// Progress of the latest attempt.
    pub progress: Progress,
    /// Why it failed or was interrupted (set by the latest transition).
    pub error: Option<JobError>,
    /// Frames retaken (over all attempts).
    pub retakes: u32,
    /// Times it entered `running`.
    pub attempts: u32,
    /// What it produced besides a capture directory (a calibration: its
    /// artefact), set when it is `done`.
    pub result: Option<serde_json::Value>,
}

/// What a job does on the rig. Every kind runs on the one rig thread, in
/// queue order, with the same states and events.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum JobKind {
    /// A multi-frequency capture (and its solve).
    Capture,
    /// A calibration (`align`, `field`, `response`, `drift`); its result
    /// is the artefact.
    Calibration,
    /// An unattended scan of a region: its tiles are capture jobs, its
    /// plan and their progress the `scan_tiles` journal.
    Scan,
}

impl JobKind {
    /// Every kind.
    pub const ALL: [JobKind; 3] = [JobKind::Capture, JobKind::Calibration, JobKind::Scan];

    /// Its name in the database and the API.
    pub fn as_str(self) -> &'static str {
        match self {
            JobKind::Capture => "capture",
            JobKind::Calibration => "calibration",
            JobKind::Scan => "scan",
        }
    }
}

impl FromStr for JobKind {
    type Err = StoreError;

    fn from_str(s: &str) -> Result<Self> {
        Self::ALL
            .into_iter()
            .find(|k| k.as_str() == s)
            .ok_or_else(|| StoreError::BadJobKind {
                input: s.chars().take(80).collect(),
            })
    }
}

/// One entry of a job's event log.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Event {
    /// Global, strictly increasing sequence number (never reused; usable as
    /// the SSE event id).
    pub seq: u64,
    /// The job it is about.
    pub job: JobId,
    /// What happened: `state`, `retake`, or a kind chosen by the daemon
    /// (e.g. `progress`).
    pub kind: String,
    /// Details; for `state`: `{state, from, error}`.
    pub data: serde_json::Value,
    /// When it was appended.
    pub at: String,
}

/// Options of [`Store::open`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct OpenOptions {
    /// Put captures and calibrations that the previous daemon left running
    /// back in the queue (otherwise they stay `interrupted` until
    /// requeued). A scan's tile capture never is on its own: its scan
    /// takes the tile again when it resumes.
    pub requeue_interrupted: bool,
    /// Put scans that the previous daemon left running back in the queue.
    pub resume_scans: bool,
}

/// What [`Store::open`] did about jobs a previous daemon left unfinished.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Recovery {
    /// Jobs found `running` or `solving` and marked `interrupted`.
    pub interrupted: Vec<JobId>,
    /// Of those, the ones put back to `queued` (with
    /// [`OpenOptions::requeue_interrupted`]).
    pub requeued: Vec<JobId>,
}

// ---- Errors: every way the job store can fail, each with a stable
// machine-readable `code` and an actionable `help` text.

/// `Result` with [`StoreError`] as the default error.
pub type Result<T, E = StoreError> = std::result::Result<T, E>;

/// An error of the job store.
///
/// [`code`](Self::code) is stable (snake_case, never renamed) for the HTTP API,
/// scripts and logs; [`help`](Self::help) says what to do about it.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum StoreError {
    /// Another process (another `lamina serve`) holds the data directory's lock.
    #[error(
        "data directory {} is in use by another lamina daemon{}",
        dir.display(),
        holder.as_deref().map(|h| format!(" ({h})")).unwrap_or_default()
    )]
    Locked {
        /// The data directory.
        dir: PathBuf,
        /// What the lock file says about its holder (e.g. `pid 1234`), if readable.
        holder: Option<String>,
    },
    /// An operating-system error on a file or directory of the data directory.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// An SQLite error that is not corruption (disk full, I/O error, a bug).
    #[error("job database {}: {source}", path.display())]
    Db {
        /// The database file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: rusqlite::Error,
    },
    /// The database file is not a lamina job database, is damaged, or holds a
    /// row this lamina cannot read.
    #[error("job database {} is corrupt: {reason}", path.display())]
    Corrupt {
        /// The database file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// The database was written by a newer lamina (a higher schema version).
    #[error(
        "job database {} has schema version {found}, but this lamina supports up to {supported}",
        path.display()
    )]
    NewerSchema {
        /// The database file.
        path: PathBuf,
        /// `PRAGMA user_version` of the file.
        found: i64,
        /// The newest schema version this build knows.
        supported: i64,
    },
    /// No job has this id.
    #[error("no job {id}")]
    JobNotFound {
        /// The id asked for.
        id: JobId,
    },
    /// The job's state machine does not allow this change.
    #[error("a {from} job cannot become {to}")]
    InvalidTransition {
        /// The job's current state.
        from: JobState,
        /// The state asked for.
        to: JobState,
    },
    /// A scan has no tile of this index.
    #[error("scan {scan} has no tile {index}")]
    TileNotFound {
        /// The scan.
        scan: JobId,
        /// The index asked for.
        index: u32,
    },
    /// The scan journal does not allow this step of a tile (or the tile has
    /// moved on).
    #[error("tile {index} is {state}; it cannot become {to}")]
    InvalidTileStep {
        /// The tile.
        index: u32,
        /// Where it is.
        state: TileState,
        /// The step asked for.
        to: TileState,
    },
    /// A string is not a valid job id.
    #[error("bad job id {input:?}: {reason}")]
    BadJobId {
        /// The string given (truncated to 80 characters).
        input: String,
        /// Why it is refused.
        reason: &'static str,
    },
    /// A string is not a job kind name.
    #[error("unknown job kind {input:?}: expected capture or calibration")]
    BadJobKind {
        /// The string given (truncated to 80 characters).
        input: String,
    },
    /// A string is not a job state name.
    #[error("unknown job state {input:?}: expected one of {}", JobState::NAMES.join(", "))]
    BadJobState {
        /// The string given (truncated to 80 characters).
        input: String,
    },
}

impl StoreError {
    /// Stable snake_case identifier of the error kind.
    pub fn code(&self) -> &'static str {
        match self {
            Self::Locked { .. } => "store_locked",
            Self::Io { .. } => "store_io",
            Self::Db { .. } => "store_db",
            Self::Corrupt { .. } => "store_corrupt",
            Self::NewerSchema { .. } => "store_too_new",
            Self::JobNotFound { .. } => "job_not_found",
            Self::InvalidTransition { .. } => "job_invalid_transition",
            Self::TileNotFound { .. } => "job_no_such_tile",
            Self::InvalidTileStep { .. } => "job_invalid_tile_step",
            Self::BadJobId { .. } => "job_bad_id",
            Self::BadJobState { .. } => "job_bad_state",
            Self::BadJobKind { .. } => "job_bad_kind",
        }
    }

    /// What to do about it, in one or two sentences.
    pub fn help(&self) -> &'static str {
        match self {
            Self::Locked { .. } => {
                "Only one daemon can use a data directory at a time. Stop the other `lamina \
                 serve`, or give this one a different data directory."
            }
            Self::Io { .. } => {
                "Check that the data directory exists and is writable by this user, and that \
                 the disk is not full."
            }
            Self::Db { .. } => {
                "Check that the disk is not full and the data directory is writable. If it \
                 persists, report it with the log output."
            }
            Self::Corrupt { .. } => {
                "Stop the daemon and move lamina.db aside (keep it for inspection); a new, empty \
                 job index is created on the next start. Capture directories are not affected."
            }
            Self::NewerSchema { .. } => {
                "This data directory was used by a newer lamina. Run that version, or start this \
                 one with a different data directory; the database is left untouched."
            }
            Self::JobNotFound { .. } => "Check the job id; list the jobs to see which exist.",
            Self::InvalidTransition { .. } => {
                "Re-read the job: its state changed. Only queued jobs can start; only queued, \
                 running or solving jobs can be cancelled; only interrupted jobs can be requeued."
            }
            Self::TileNotFound { .. } => {
                "List the scan's tiles (GET /api/v1/scans/{id}/tiles) to see which exist."
            }
            Self::InvalidTileStep { .. } => {
                "Re-read the scan's tiles: this one moved on. A captured tile is never taken \
                 again; an interrupted one goes back to pending first."
            }
            Self::BadJobId { .. } => {
                "A job id is 1 to 64 characters of lowercase letters, digits and '-', as \
                 returned when the job was created."
            }
            Self::BadJobState { .. } => {
                "Use one of: queued, running, solving, done, failed, cancelled, interrupted, paused."
            }
            Self::BadJobKind { .. } => "Use one of: capture, calibration, scan.",
        }
    }

    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            source,
        }
    }

    /// An SQLite error on the database at `path`; corruption and "not a
    /// database" become [`Corrupt`](Self::Corrupt).
    pub(crate) fn db(path: impl Into<PathBuf>, source: rusqlite::Error) -> Self {
        let path = path.into();
        if let rusqlite::Error::SqliteFailure(e, _) = &source
            && matches!(
                e.code,
                rusqlite::ErrorCode::DatabaseCorrupt | rusqlite::ErrorCode::NotADatabase
            )
        {
            return Self::Corrupt {
                path,
                reason: source.to_string(),
            };
        }
        Self::Db { path, source }
    }
}

/// At most 80 characters of `s`, for echoing bad input in an error.
pub(crate) fn truncated(s: &str) -> String {
    s.chars().take(80).collect()
}
