//! [`StoreError`]: every way the job store can fail, each with a stable
//! machine-readable [`code`](StoreError::code) and an actionable
//! [`help`](StoreError::help) text.

use std::path::PathBuf;

use super::{JobId, JobState};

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
    /// A string is not a valid job id.
    #[error("bad job id {input:?}: {reason}")]
    BadJobId {
        /// The string given (truncated to 80 characters).
        input: String,
        /// Why it is refused.
        reason: &'static str,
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
            Self::InvalidTransition { .. } => "invalid_transition",
            Self::BadJobId { .. } => "bad_job_id",
            Self::BadJobState { .. } => "bad_job_state",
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
            Self::BadJobId { .. } => {
                "A job id is 1 to 64 characters of lowercase letters, digits and '-', as \
                 returned when the job was created."
            }
            Self::BadJobState { .. } => {
                "Use one of: queued, running, solving, done, failed, cancelled, interrupted."
            }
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
        if let rusqlite::Error::SqliteFailure(e, _) = &source {
            if matches!(
                e.code,
                rusqlite::ErrorCode::DatabaseCorrupt | rusqlite::ErrorCode::NotADatabase
            ) {
                return Self::Corrupt {
                    path,
                    reason: source.to_string(),
                };
            }
        }
        Self::Db { path, source }
    }
}

/// At most 80 characters of `s`, for echoing bad input in an error.
pub(crate) fn truncated(s: &str) -> String {
    s.chars().take(80).collect()
}
