//! [`Store`]: the SQLite job index and the data directory it lives in.

use std::cell::RefCell;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{Read, Seek, Write};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, MutexGuard};

use rusqlite::{Connection, OptionalExtension, Transaction, TransactionBehavior, params};
use serde_json::{Value, json};
use tokio::sync::broadcast;

use super::clock::now_rfc3339;
use super::{
    Event, JobError, JobId, JobKind, JobRecord, JobState, OpenOptions, Progress, Recovery, Result,
    StoreError,
};

/// The database file inside the data directory.
pub const DB_FILE: &str = "lamina.db";
/// The lock file inside the data directory.
pub const LOCK_FILE: &str = "lock";
/// The directory of capture directories inside the data directory.
pub const CAPTURES_DIR: &str = "captures";
/// The directory of moved-aside attempts inside [`CAPTURES_DIR`].
pub const PARTIAL_DIR: &str = ".partial";

/// Schema version this build writes (`PRAGMA user_version`).
pub const SCHEMA_VERSION: i64 = 3;
/// `PRAGMA application_id` of a lamina job database ("LMNA").
const APPLICATION_ID: i64 = 0x4c4d_4e41;

pub(super) const SCHEMA_V1: &str = "
CREATE TABLE jobs (
    n           INTEGER PRIMARY KEY AUTOINCREMENT,
    id          TEXT NOT NULL UNIQUE,
    state       TEXT NOT NULL CHECK (state IN
                  ('queued','running','solving','done','failed','cancelled','interrupted')),
    label       TEXT,
    request     TEXT NOT NULL,
    created_at  TEXT NOT NULL,
    started_at  TEXT,
    finished_at TEXT,
    progress    TEXT NOT NULL,
    error       TEXT,
    retakes     INTEGER NOT NULL DEFAULT 0,
    attempts    INTEGER NOT NULL DEFAULT 0
);
CREATE INDEX jobs_by_state ON jobs (state, n);
CREATE TABLE events (
    seq  INTEGER PRIMARY KEY AUTOINCREMENT,
    job  TEXT NOT NULL REFERENCES jobs (id),
    kind TEXT NOT NULL,
    data TEXT NOT NULL,
    at   TEXT NOT NULL
);
CREATE INDEX events_by_job ON events (job, seq);
";

/// Version 3: scans. A scan is a job of kind `scan` (which may also be
/// `paused`); its tiles are the `scan_tiles` journal, one row each, written
/// with the scan before anything moves, and each tile's capture is a job of
/// its own. SQLite cannot change a CHECK constraint in place, so `jobs` is
/// rebuilt (rows, `n` and the AUTOINCREMENT counter kept) with the new
/// kind and state; `events` refers to it by id, which does not change.
pub(super) const SCHEMA_V3: &str = "
CREATE TABLE jobs_v3 (
    n           INTEGER PRIMARY KEY AUTOINCREMENT,
    id          TEXT NOT NULL UNIQUE,
    state       TEXT NOT NULL CHECK (state IN
                  ('queued','running','solving','done','failed','cancelled','interrupted','paused')),
    label       TEXT,
    request     TEXT NOT NULL,
    created_at  TEXT NOT NULL,
    started_at  TEXT,
    finished_at TEXT,
    progress    TEXT NOT NULL,
    error       TEXT,
    retakes     INTEGER NOT NULL DEFAULT 0,
    attempts    INTEGER NOT NULL DEFAULT 0,
    kind        TEXT NOT NULL DEFAULT 'capture'
                  CHECK (kind IN ('capture','calibration','scan')),
    result      TEXT
);
INSERT INTO jobs_v3 (n, id, state, label, request, created_at, started_at, finished_at,
                     progress, error, retakes, attempts, kind, result)
    SELECT n, id, state, label, request, created_at, started_at, finished_at,
           progress, error, retakes, attempts, kind, result FROM jobs;
DROP TABLE jobs;
ALTER TABLE jobs_v3 RENAME TO jobs;
CREATE INDEX jobs_by_state ON jobs (state, n);
CREATE INDEX jobs_by_kind ON jobs (kind, n);
CREATE TABLE scan_tiles (
    scan        TEXT NOT NULL REFERENCES jobs (id),
    idx         INTEGER NOT NULL CHECK (idx >= 0),
    col         INTEGER NOT NULL,
    row         INTEGER NOT NULL,
    planned_x   REAL NOT NULL,
    planned_y   REAL NOT NULL,
    measured_x  REAL,
    measured_y  REAL,
    state       TEXT NOT NULL CHECK (state IN
                  ('pending','moving','capturing','captured','solved','failed')),
    capture     TEXT REFERENCES jobs (id),
    attempts    INTEGER NOT NULL DEFAULT 0,
    updated_at  TEXT NOT NULL,
    PRIMARY KEY (scan, idx)
);
";

/// Version 2: jobs of every kind the rig runs (captures and calibrations)
/// share the queue; `result` holds what a job produced that is not a
/// capture directory (a calibration's artefact).
pub(super) const SCHEMA_V2: &str = "
ALTER TABLE jobs ADD COLUMN kind TEXT NOT NULL DEFAULT 'capture'
    CHECK (kind IN ('capture','calibration'));
ALTER TABLE jobs ADD COLUMN result TEXT;
CREATE INDEX jobs_by_kind ON jobs (kind, n);
";

const JOB_COLUMNS: &str = "id, state, label, request, created_at, started_at, finished_at, \
                           progress, error, retakes, attempts, kind, result";

/// The job index of one data directory. See the [module documentation](super).
///
/// Safe to share between threads (`Arc<Store>`): every call takes the
/// connection's mutex for the duration of one short transaction. Calls block,
/// so from async code use `tokio::task::spawn_blocking`.
#[derive(Debug)]
pub struct Store {
    // Declared before `_lock` so the connection is closed before the lock is released.
    conn: Mutex<Connection>,
    /// Serialises moves into `captures/.partial/` (choosing a free name, then renaming).
    fs: Mutex<()>,
    data_dir: PathBuf,
    db_path: PathBuf,
    /// Every event, once its transaction has committed, in `seq` order
    /// (see [`subscribe`](Store::subscribe)).
    live: broadcast::Sender<Arc<Event>>,
    /// Reads of a job's stored events ([`events_after`](Store::events_after)).
    event_reads: std::sync::atomic::AtomicU64,
    /// Tests: how many more writes succeed (`u64::MAX`: all) before each
    /// fails as on a full disk, and how many failed.
    #[cfg(test)]
    pub(crate) failing_writes: (std::sync::atomic::AtomicU64, std::sync::atomic::AtomicU64),
    /// The open lock file; closing it (dropping the store) releases the lock.
    _lock: File,
}

/// Events a live follower may fall behind by before it is told it lagged
/// (and reads the rest from the database).
const LIVE_EVENTS: usize = 4096;

/// A write transaction and the events it appended: [`Store::write`]
/// publishes them once it has committed, so a live follower never sees an
/// event the database could still roll back.
pub(super) struct Tx<'c> {
    tx: Transaction<'c>,
    appended: RefCell<Vec<Event>>,
}

impl<'c> std::ops::Deref for Tx<'c> {
    type Target = Transaction<'c>;
    fn deref(&self) -> &Transaction<'c> {
        &self.tx
    }
}

/// `rusqlite::Result` → [`StoreError`] naming the database.
pub(super) trait DbResult<T> {
    fn db(self, path: &Path) -> Result<T>;
}

impl<T> DbResult<T> for rusqlite::Result<T> {
    fn db(self, path: &Path) -> Result<T> {
        self.map_err(|e| StoreError::db(path, e))
    }
}

impl Store {
    /// Open (creating if needed) the data directory `data_dir`.
    ///
    /// Creates the directories, takes the exclusive lock (a second daemon on the
    /// same directory gets [`StoreError::Locked`]), creates or migrates the
    /// schema (a database from a newer lamina is refused with
    /// [`StoreError::NewerSchema`] and left untouched), then recovers from a
    /// previous daemon that stopped: every job left `running` or `solving`
    /// becomes `interrupted`, its capture directory is moved aside into
    /// `captures/.partial/<id>-<attempt>`, and with
    /// [`requeue_interrupted`](OpenOptions::requeue_interrupted) it is put back
    /// to `queued`. Each change appends a `state` event.
    pub fn open(data_dir: &Path, opts: OpenOptions) -> Result<(Store, Recovery)> {
        let data_dir = data_dir.to_path_buf();
        std::fs::create_dir_all(&data_dir).map_err(|e| StoreError::io(&data_dir, e))?;
        let lock = take_lock(&data_dir)?;
        for dir in [
            data_dir.join(CAPTURES_DIR),
            data_dir.join(CAPTURES_DIR).join(PARTIAL_DIR),
        ] {
            std::fs::create_dir_all(&dir).map_err(|e| StoreError::io(&dir, e))?;
        }
        let db_path = data_dir.join(DB_FILE);
        refuse_emptied_index(&db_path, &data_dir.join(CAPTURES_DIR))?;
        let conn = open_db(&db_path)?;
        let store = Store {
            conn: Mutex::new(conn),
            fs: Mutex::new(()),
            data_dir,
            db_path,
            live: broadcast::channel(LIVE_EVENTS).0,
            event_reads: std::sync::atomic::AtomicU64::new(0),
            #[cfg(test)]
            failing_writes: (
                std::sync::atomic::AtomicU64::new(u64::MAX),
                std::sync::atomic::AtomicU64::new(0),
            ),
            _lock: lock,
        };
        let recovery = store.recover(opts)?;
        Ok((store, recovery))
    }

    /// The data directory.
    pub fn data_dir(&self) -> &Path {
        &self.data_dir
    }

    /// The job index's file.
    pub(super) fn db_path(&self) -> &Path {
        &self.db_path
    }

    /// Create a `queued` capture job with a fresh id; appends a `state` event.
    pub fn create_job(&self, label: Option<&str>, request: &Value) -> Result<JobRecord> {
        self.create_job_of(JobKind::Capture, label, request)
    }

    /// Create a `queued` job of `kind` with a fresh id; appends a `state`
    /// event. Jobs of every kind share one queue, run in creation order.
    pub fn create_job_of(
        &self,
        kind: JobKind,
        label: Option<&str>,
        request: &Value,
    ) -> Result<JobRecord> {
        self.write(|tx| self.create_job_in(tx, kind, label, request))
    }

    /// [`create_job_of`](Self::create_job_of) inside transaction `tx`.
    pub(super) fn create_job_in(
        &self,
        tx: &Tx<'_>,
        kind: JobKind,
        label: Option<&str>,
        request: &Value,
    ) -> Result<JobRecord> {
        let path = &self.db_path;
        let now = now_rfc3339();
        let progress = Progress::default();
        // A clash of generated ids needs two jobs in one second with the same
        // 24 random bits; retry rather than fail.
        let mut id = JobId::generate();
        while exists(tx, path, &id)? {
            id = JobId::generate();
        }
        tx.execute(
            "INSERT INTO jobs (id, state, label, request, created_at, progress, kind) \
             VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7)",
            params![
                id.as_str(),
                JobState::Queued.as_str(),
                label,
                request.to_string(),
                now,
                to_json(&progress),
                kind.as_str(),
            ],
        )
        .db(path)?;
        insert_event(
            tx,
            path,
            &id,
            "state",
            &json!({ "state": JobState::Queued, "from": null, "error": null }),
        )?;
        Ok(JobRecord {
            id,
            kind,
            result: None,
            state: JobState::Queued,
            label: label.map(str::to_owned),
            request: request.clone(),
            created_at: now,
            started_at: None,
            finished_at: None,
            progress,
            error: None,
            retakes: 0,
            attempts: 0,
        })
    }

    /// The job `id`, or `None` if there is none.
    pub fn get(&self, id: &JobId) -> Result<Option<JobRecord>> {
        let conn = self.conn();
        load(&conn, &self.db_path, id)
    }

    /// Up to `limit` jobs, newest first, skipping the `offset` newest, optionally
    /// only those in `state` and of `kind`; and the total number of jobs
    /// matching the filter.
    pub fn list_of(
        &self,
        offset: u64,
        limit: u64,
        state: Option<JobState>,
        kind: Option<JobKind>,
    ) -> Result<(Vec<JobRecord>, u64)> {
        let path = &self.db_path;
        let conn = self.conn();
        let filter = state.map(JobState::as_str);
        let kind = kind.map(JobKind::as_str);
        let cond = "WHERE (?1 IS NULL OR state = ?1) AND (?2 IS NULL OR kind = ?2)";
        let total: i64 = conn
            .query_row(
                &format!("SELECT COUNT(*) FROM jobs {cond}"),
                params![filter, kind],
                |r| r.get(0),
            )
            .db(path)?;
        let mut stmt = conn
            .prepare(&format!(
                "SELECT {JOB_COLUMNS} FROM jobs {cond} ORDER BY n DESC LIMIT ?3 OFFSET ?4"
            ))
            .db(path)?;
        let rows = stmt
            .query_map(
                params![filter, kind, to_i64(limit), to_i64(offset)],
                RawJob::from_row,
            )
            .db(path)?;
        let mut jobs = Vec::new();
        for raw in rows {
            jobs.push(raw.db(path)?.decode(path)?);
        }
        Ok((jobs, total as u64))
    }

    /// The oldest `queued` job, if any: the one to run next.
    pub fn next_queued(&self) -> Result<Option<JobRecord>> {
        let path = &self.db_path;
        let conn = self.conn();
        conn.query_row(
            &format!("SELECT {JOB_COLUMNS} FROM jobs WHERE state = ?1 ORDER BY n LIMIT 1"),
            [JobState::Queued.as_str()],
            RawJob::from_row,
        )
        .optional()
        .db(path)?
        .map(|raw| raw.decode(path))
        .transpose()
    }

    /// Move job `id` to state `to`, recording `error` (replacing any earlier one;
    /// `None` clears it), and append a `state` event `{state, from, error}`.
    ///
    /// Allowed: `queued → running | cancelled | paused`; `running → solving
    /// | done | failed | cancelled | interrupted | paused`; `paused → queued
    /// | failed | cancelled | interrupted` (a paused scan resumes through the
    /// queue); `solving → done | failed | cancelled | interrupted`;
    /// `interrupted → queued`. Anything else is
    /// [`StoreError::InvalidTransition`] and changes nothing. Entering
    /// `running` sets `started_at`, adds one to `attempts` and resets the
    /// progress; entering `done`, `failed` or `cancelled` sets `finished_at`.
    pub fn transition(
        &self,
        id: &JobId,
        to: JobState,
        error: Option<JobError>,
    ) -> Result<JobRecord> {
        let path = &self.db_path;
        self.write(|tx| transition_in(tx, path, id, to, error, None))
    }

    /// Like [`transition`](Self::transition), but only from `from`: if the
    /// job has moved on meanwhile (the sequencer took a queued job while a
    /// cancel was on its way), nothing changes and the answer is
    /// [`StoreError::InvalidTransition`] from the state it is in. The check
    /// and the change are one transaction.
    pub fn transition_from(
        &self,
        id: &JobId,
        from: JobState,
        to: JobState,
        error: Option<JobError>,
    ) -> Result<JobRecord> {
        let path = &self.db_path;
        self.write(|tx| {
            let job =
                load(tx, path, id)?.ok_or_else(|| StoreError::JobNotFound { id: id.clone() })?;
            if job.state != from {
                return Err(StoreError::InvalidTransition {
                    from: job.state,
                    to,
                });
            }
            transition_in(tx, path, id, to, error, None)
        })
    }

    /// Finish job `id` (`running` or `solving`) as `done` with `result`
    /// (what a job produces besides a capture directory, e.g. a
    /// calibration's artefact), in one transaction with its `state` event.
    pub fn complete(&self, id: &JobId, result: &Value) -> Result<JobRecord> {
        let path = &self.db_path;
        self.write(|tx| {
            tx.execute(
                "UPDATE jobs SET result = ?1 WHERE id = ?2",
                params![result.to_string(), id.as_str()],
            )
            .db(path)?;
            let mut job = transition_in(tx, path, id, JobState::Done, None, None)?;
            job.result = Some(result.clone());
            Ok(job)
        })
    }

    /// Record the progress of job `id`. Appends no event: the daemon sends
    /// (rate-limited) progress events itself with [`append_event`](Self::append_event).
    pub fn set_progress(&self, id: &JobId, p: &Progress) -> Result<()> {
        let path = &self.db_path;
        let conn = self.conn();
        let n = conn
            .execute(
                "UPDATE jobs SET progress = ?1 WHERE id = ?2",
                params![to_json(p), id.as_str()],
            )
            .db(path)?;
        if n == 0 {
            return Err(StoreError::JobNotFound { id: id.clone() });
        }
        Ok(())
    }

    /// Count one retaken frame of job `id`; returns the new count and appends a
    /// `retake` event `{reason, retakes}`.
    pub fn add_retake(&self, id: &JobId, reason: &str) -> Result<u32> {
        let path = &self.db_path;
        self.write(|tx| {
            let retakes: Option<u32> = tx
                .query_row(
                    "UPDATE jobs SET retakes = retakes + 1 WHERE id = ?1 RETURNING retakes",
                    [id.as_str()],
                    |r| r.get(0),
                )
                .optional()
                .db(path)?;
            let retakes = retakes.ok_or_else(|| StoreError::JobNotFound { id: id.clone() })?;
            insert_event(
                tx,
                path,
                id,
                "retake",
                &json!({ "reason": reason, "retakes": retakes }),
            )?;
            Ok(retakes)
        })
    }

    /// Append an event of `kind` with `data` to job `id`'s log.
    ///
    /// Its `seq` is global over all jobs and strictly increasing (never reused,
    /// even after deletions), so it can serve as the SSE event id.
    pub fn append_event(&self, id: &JobId, kind: &str, data: &Value) -> Result<Event> {
        let path = &self.db_path;
        self.write(|tx| {
            if !exists(tx, path, id)? {
                return Err(StoreError::JobNotFound { id: id.clone() });
            }
            insert_event(tx, path, id, kind, data)
        })
    }

    /// Whether job `id`'s capture directory holds a complete capture (its
    /// manifest is written last, so then every frame is on disk).
    pub fn capture_is_complete(&self, id: &JobId) -> bool {
        self.capture_dir(id).join("manifest.json").exists()
    }

    /// Up to `limit` events of job `id` with `seq > after_seq`, oldest first.
    pub fn events_after(&self, id: &JobId, after_seq: u64, limit: u64) -> Result<Vec<Event>> {
        self.event_reads
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let path = &self.db_path;
        let conn = self.conn();
        if !exists(&conn, path, id)? {
            return Err(StoreError::JobNotFound { id: id.clone() });
        }
        let mut stmt = conn
            .prepare(
                "SELECT seq, kind, data, at FROM events \
                 WHERE job = ?1 AND seq > ?2 ORDER BY seq LIMIT ?3",
            )
            .db(path)?;
        let rows = stmt
            .query_map(
                params![id.as_str(), to_i64(after_seq), to_i64(limit)],
                |r| {
                    Ok((
                        r.get::<_, i64>(0)?,
                        r.get::<_, String>(1)?,
                        r.get::<_, String>(2)?,
                        r.get::<_, String>(3)?,
                    ))
                },
            )
            .db(path)?;
        let mut events = Vec::new();
        for row in rows {
            let (seq, kind, data, at) = row.db(path)?;
            events.push(Event {
                seq: seq as u64,
                job: id.clone(),
                kind,
                data: from_json(path, &data, "event data")?,
                at,
            });
        }
        Ok(events)
    }

    /// The number of jobs in each state; every state is present (zero if none).
    pub fn counts_by_state(&self) -> Result<BTreeMap<JobState, u64>> {
        let path = &self.db_path;
        let conn = self.conn();
        let mut counts: BTreeMap<JobState, u64> = JobState::ALL.iter().map(|s| (*s, 0)).collect();
        let mut stmt = conn
            .prepare("SELECT state, COUNT(*) FROM jobs GROUP BY state")
            .db(path)?;
        let rows = stmt
            .query_map([], |r| Ok((r.get::<_, String>(0)?, r.get::<_, i64>(1)?)))
            .db(path)?;
        for row in rows {
            let (state, n) = row.db(path)?;
            counts.insert(parse_state(path, &state)?, n as u64);
        }
        Ok(counts)
    }

    /// `<data_dir>/captures/<id>`: where job `id`'s capture is (or will be).
    pub fn capture_dir(&self, id: &JobId) -> PathBuf {
        self.captures_root().join(id.as_str())
    }

    /// Make [`capture_dir`](Self::capture_dir) free for a new attempt of job
    /// `id` and return it (it does not exist; `CaptureWriter::create` makes it).
    ///
    /// An existing directory is an earlier attempt's: it is moved to
    /// `captures/.partial/<id>-<n>`, where `n` is that attempt's number (a
    /// `-2`, `-3`… suffix is added if the name is taken). Call it either just
    /// before or just after the `running` transition.
    pub fn prepare_capture_dir(&self, id: &JobId) -> Result<PathBuf> {
        let job = self
            .get(id)?
            .ok_or_else(|| StoreError::JobNotFound { id: id.clone() })?;
        let dir = self.capture_dir(id);
        let root = self.captures_root();
        std::fs::create_dir_all(&root).map_err(|e| StoreError::io(&root, e))?;
        // When running, `attempts` already counts the new attempt.
        let earlier = if job.state == JobState::Running {
            job.attempts.saturating_sub(1)
        } else {
            job.attempts
        };
        if let Some(moved) = self.move_aside(id, earlier)? {
            tracing::info!(job = %id, to = %moved.display(), "moved an earlier attempt's capture aside");
        }
        Ok(dir)
    }

    /// The moved-aside attempts in `captures/.partial/`, sorted by name.
    pub fn partial_dirs(&self) -> Result<Vec<PathBuf>> {
        let root = self.partial_root();
        let entries = match std::fs::read_dir(&root) {
            Ok(e) => e,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
            Err(e) => return Err(StoreError::io(&root, e)),
        };
        let mut dirs = Vec::new();
        for entry in entries {
            let entry = entry.map_err(|e| StoreError::io(&root, e))?;
            dirs.push(entry.path());
        }
        dirs.sort();
        Ok(dirs)
    }

    fn captures_root(&self) -> PathBuf {
        self.data_dir.join(CAPTURES_DIR)
    }

    fn partial_root(&self) -> PathBuf {
        self.captures_root().join(PARTIAL_DIR)
    }

    pub(super) fn conn(&self) -> MutexGuard<'_, Connection> {
        // A panic while holding the lock rolled back its transaction (dropping a
        // `Transaction` rolls back), so the connection is still consistent.
        self.conn.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Run `f` in one immediate transaction; commit if it returns `Ok`, then
    /// publish the events it appended to the live followers. (Still under
    /// the connection's lock, so they go out in `seq` order.)
    pub(super) fn write<T>(&self, f: impl FnOnce(&Tx<'_>) -> Result<T>) -> Result<T> {
        #[cfg(test)]
        if self
            .failing_writes
            .0
            .fetch_update(
                std::sync::atomic::Ordering::SeqCst,
                std::sync::atomic::Ordering::SeqCst,
                |left| match left {
                    u64::MAX => Some(u64::MAX),
                    0 => None,
                    n => Some(n - 1),
                },
            )
            .is_err()
        {
            self.failing_writes
                .1
                .fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            let full = rusqlite::ffi::Error::new(rusqlite::ffi::SQLITE_FULL);
            return Err(StoreError::db(
                &self.db_path,
                rusqlite::Error::SqliteFailure(full, Some("database or disk is full".into())),
            ));
        }
        let mut conn = self.conn();
        let tx = Tx {
            tx: conn
                .transaction_with_behavior(TransactionBehavior::Immediate)
                .db(&self.db_path)?,
            appended: RefCell::new(Vec::new()),
        };
        let out = f(&tx)?;
        let Tx { tx, appended } = tx;
        tx.commit().db(&self.db_path)?;
        for event in appended.into_inner() {
            // No follower listening is not an error.
            let _ = self.live.send(Arc::new(event));
        }
        Ok(out)
    }

    /// Every event appended from now on, as soon as it is committed, in
    /// `seq` order: what the event streams follow, so that a follower costs
    /// the database nothing once it has caught up. A receiver that falls
    /// more than 4096 events behind gets `Lagged` and reads what it missed
    /// with [`events_after`](Self::events_after).
    pub fn subscribe(&self) -> broadcast::Receiver<Arc<Event>> {
        self.live.subscribe()
    }

    /// How many times stored events were read ([`events_after`](Self::events_after))
    /// since the store was opened: a replay or a lagged follower each read
    /// once per page; a follower that keeps up reads nothing.
    pub fn event_reads(&self) -> u64 {
        self.event_reads.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Live followers subscribed now.
    pub fn followers(&self) -> usize {
        self.live.receiver_count()
    }

    /// Move `captures/<id>` (if it exists) to `captures/.partial/<id>-<attempt>`
    /// (or the first free `<id>-<attempt>-<k>`, k ≥ 2) and fsync both parents.
    /// Returns the new path.
    fn move_aside(&self, id: &JobId, attempt: u32) -> Result<Option<PathBuf>> {
        let _guard = self.fs.lock().unwrap_or_else(|e| e.into_inner());
        let from = self.capture_dir(id);
        match std::fs::symlink_metadata(&from) {
            Ok(_) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(StoreError::io(&from, e)),
        }
        let partial = self.partial_root();
        std::fs::create_dir_all(&partial).map_err(|e| StoreError::io(&partial, e))?;
        let base = format!("{id}-{}", attempt.max(1));
        let mut to = partial.join(&base);
        let mut k = 2u32;
        loop {
            match std::fs::symlink_metadata(&to) {
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => break,
                Err(e) => return Err(StoreError::io(&to, e)),
                Ok(_) => {
                    to = partial.join(format!("{base}-{k}"));
                    k += 1;
                }
            }
        }
        std::fs::rename(&from, &to).map_err(|e| StoreError::io(&from, e))?;
        sync_dir(&self.captures_root())?;
        sync_dir(&partial)?;
        Ok(Some(to))
    }

    /// Job `id` (`running` or `solving`) was stopped by the daemon going
    /// down (SIGTERM): as a crash's recovery would at the next start, its
    /// unfinished capture directory goes to `captures/.partial/`, it
    /// becomes `interrupted` with `error`, and with `requeue` it goes back
    /// to `queued` at once, so the next start runs it again.
    pub fn interrupt(&self, id: &JobId, error: JobError, requeue: bool) -> Result<JobRecord> {
        let attempts = self
            .get(id)?
            .ok_or_else(|| StoreError::JobNotFound { id: id.clone() })?
            .attempts;
        let to = if self.capture_is_complete(id) {
            None
        } else {
            self.move_aside(id, attempts)?
        };
        if let Some(to) = &to {
            tracing::warn!(job = %id, to = %to.display(), "moved the interrupted capture aside");
        }
        let partial = to.as_ref().map(|p| {
            p.strip_prefix(&self.data_dir)
                .unwrap_or(p)
                .to_string_lossy()
                .into_owned()
        });
        let path = &self.db_path;
        self.write(|tx| {
            let job = transition_in(
                tx,
                path,
                id,
                JobState::Interrupted,
                Some(error),
                Some(("partial_dir", json!(partial))),
            )?;
            // A tile capture is taken again by its scan, never on its own.
            if requeue && !is_tile_capture(tx, path, id)? {
                transition_in(tx, path, id, JobState::Queued, None, None)
            } else {
                Ok(job)
            }
        })
    }

    /// Mark jobs a stopped daemon left `running`/`solving` as `interrupted`,
    /// move their capture directories aside, and requeue them if asked.
    /// (A graceful stop does the same itself: [`interrupt`](Self::interrupt).)
    fn recover(&self, opts: OpenOptions) -> Result<Recovery> {
        let path = &self.db_path;
        let stale: Vec<JobRecord> = {
            let conn = self.conn();
            let mut stmt = conn
                .prepare(&format!(
                    "SELECT {JOB_COLUMNS} FROM jobs WHERE state IN (?1, ?2) ORDER BY n"
                ))
                .db(path)?;
            let rows = stmt
                .query_map(
                    [JobState::Running.as_str(), JobState::Solving.as_str()],
                    RawJob::from_row,
                )
                .db(path)?;
            let mut jobs = Vec::new();
            for raw in rows {
                jobs.push(raw.db(path)?.decode(path)?);
            }
            jobs
        };
        let mut recovery = Recovery::default();
        if stale.is_empty() {
            return Ok(recovery);
        }
        // Move the directories first: if that fails, the database is unchanged
        // and the next start tries again. A crash after a move but before the
        // commit just finds no directory to move the next time.
        let mut moved = Vec::with_capacity(stale.len());
        for job in &stale {
            // A capture whose frames are complete (its manifest written)
            // and only its solve was cut short stays where it is: it is
            // solved again from disk, never taken again.
            if self.capture_is_complete(&job.id) {
                moved.push(None);
                continue;
            }
            let to = self.move_aside(&job.id, job.attempts)?;
            if let Some(to) = &to {
                tracing::warn!(job = %job.id, to = %to.display(), "moved an interrupted capture aside");
            }
            moved.push(to);
        }
        let data_dir = &self.data_dir;
        self.write(|tx| {
            for (job, to) in stale.iter().zip(&moved) {
                let during = if job.state == JobState::Solving {
                    "while solving the capture"
                } else {
                    "during the capture"
                };
                let error = JobError::new(
                    "interrupted",
                    format!("the daemon stopped {during} (the job was {})", job.state),
                );
                let partial = to.as_ref().map(|p| {
                    p.strip_prefix(data_dir)
                        .unwrap_or(p)
                        .to_string_lossy()
                        .into_owned()
                });
                transition_in(
                    tx,
                    path,
                    &job.id,
                    JobState::Interrupted,
                    Some(error),
                    Some(("partial_dir", json!(partial))),
                )?;
                recovery.interrupted.push(job.id.clone());
                let requeue = if job.kind == JobKind::Scan {
                    opts.resume_scans
                } else {
                    opts.requeue_interrupted && !is_tile_capture(tx, path, &job.id)?
                };
                if requeue {
                    transition_in(tx, path, &job.id, JobState::Queued, None, None)?;
                    recovery.requeued.push(job.id.clone());
                }
            }
            Ok(recovery)
        })
    }
}

/// Open `<dir>/lock` and take an exclusive lock on it without waiting.
fn take_lock(dir: &Path) -> Result<File> {
    let path = dir.join(LOCK_FILE);
    let mut file = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .map_err(|e| StoreError::io(&path, e))?;
    // Fully qualified: on Rust ≥ 1.89 the inherent `File::try_lock` would win,
    // and our MSRV is 1.88. Both are `flock`/`LockFileEx` underneath.
    match fs4::FileExt::try_lock(&file) {
        Ok(()) => {}
        Err(fs4::TryLockError::WouldBlock) => {
            let mut text = String::new();
            let holder = file
                .read_to_string(&mut text)
                .ok()
                .map(|_| text.trim().to_owned())
                .filter(|t| !t.is_empty() && t.len() < 200);
            return Err(StoreError::Locked {
                dir: dir.to_path_buf(),
                holder,
            });
        }
        Err(fs4::TryLockError::Error(e)) => return Err(StoreError::io(&path, e)),
    }
    // Record who holds it, for the other daemon's error message.
    let stamp = format!("pid {} since {}\n", std::process::id(), now_rfc3339());
    (|| {
        file.set_len(0)?;
        file.rewind()?;
        file.write_all(stamp.as_bytes())
    })()
    .map_err(|e| StoreError::io(&path, e))?;
    Ok(file)
}

/// A job index of 0 bytes next to capture directories was emptied, not
/// created (SQLite would take it for a new database and the captures would
/// be orphaned): refuse it, naming what to do. A 0-byte file with no
/// capture (a crash while the index was first created) is initialised.
fn refuse_emptied_index(db_path: &Path, captures: &Path) -> Result<()> {
    let Ok(meta) = std::fs::metadata(db_path) else {
        return Ok(());
    };
    if meta.len() != 0 {
        return Ok(());
    }
    let orphans = std::fs::read_dir(captures)
        .map(|d| {
            d.flatten()
                .filter(|e| e.file_name() != PARTIAL_DIR && e.path().is_dir())
                .count()
        })
        .unwrap_or(0);
    if orphans == 0 {
        tracing::warn!(path = %db_path.display(), "the job index is an empty file and there are no captures: starting a new index");
        return Ok(());
    }
    Err(StoreError::Corrupt {
        path: db_path.to_path_buf(),
        reason: format!(
            "the job index is empty (0 bytes) while {orphans} capture director{} exist{}: it was truncated, not created. \
             Restore it from a backup, or move it aside to start a new index (the captures stay on disk)",
            if orphans == 1 { "y" } else { "ies" },
            if orphans == 1 { "s" } else { "" },
        ),
    })
}

/// Open the database, refuse a foreign or newer one, set WAL and
/// `synchronous=FULL`, create or migrate the schema, and check integrity.
fn open_db(path: &Path) -> Result<Connection> {
    let mut conn = Connection::open(path).db(path)?;
    conn.busy_timeout(std::time::Duration::from_secs(5))
        .db(path)?;
    // Read the header before writing anything, so a database we refuse is left
    // exactly as it was.
    let version: i64 = conn
        .pragma_query_value(None, "user_version", |r| r.get(0))
        .db(path)?;
    let app_id: i64 = conn
        .pragma_query_value(None, "application_id", |r| r.get(0))
        .db(path)?;
    if app_id != 0 && app_id != APPLICATION_ID {
        return Err(StoreError::Corrupt {
            path: path.to_path_buf(),
            reason: format!("not a lamina job database (application_id {app_id:#x})"),
        });
    }
    if version > SCHEMA_VERSION {
        return Err(StoreError::NewerSchema {
            path: path.to_path_buf(),
            found: version,
            supported: SCHEMA_VERSION,
        });
    }
    let mode: String = conn
        .pragma_update_and_check(None, "journal_mode", "WAL", |r| r.get(0))
        .db(path)?;
    if !mode.eq_ignore_ascii_case("wal") {
        return Err(StoreError::Corrupt {
            path: path.to_path_buf(),
            reason: format!("cannot switch to WAL journaling (journal_mode stays {mode})"),
        });
    }
    conn.pragma_update(None, "synchronous", "FULL").db(path)?;
    conn.pragma_update(None, "foreign_keys", true).db(path)?;

    if version == 0 {
        let tables: i64 = conn
            .query_row("SELECT COUNT(*) FROM sqlite_master", [], |r| r.get(0))
            .db(path)?;
        if tables != 0 {
            return Err(StoreError::Corrupt {
                path: path.to_path_buf(),
                reason: "not a lamina job database (it has tables but no schema version)".into(),
            });
        }
    }
    migrate(&mut conn, path, version)?;

    let check: String = conn
        .query_row("PRAGMA quick_check", [], |r| r.get(0))
        .db(path)?;
    if check != "ok" {
        return Err(StoreError::Corrupt {
            path: path.to_path_buf(),
            reason: format!("integrity check failed: {check}"),
        });
    }
    Ok(conn)
}

/// Bring the schema from `from` to [`SCHEMA_VERSION`], one transaction per step.
fn migrate(conn: &mut Connection, path: &Path, from: i64) -> Result<()> {
    if from < 1 {
        let tx = conn
            .transaction_with_behavior(TransactionBehavior::Exclusive)
            .db(path)?;
        tx.execute_batch(SCHEMA_V1).db(path)?;
        tx.pragma_update(None, "application_id", APPLICATION_ID)
            .db(path)?;
        tx.pragma_update(None, "user_version", 1).db(path)?;
        tx.commit().db(path)?;
    }
    if from < 2 {
        let tx = conn
            .transaction_with_behavior(TransactionBehavior::Exclusive)
            .db(path)?;
        tx.execute_batch(SCHEMA_V2).db(path)?;
        tx.pragma_update(None, "user_version", 2).db(path)?;
        tx.commit().db(path)?;
    }
    if from < 3 {
        // Rebuilding `jobs` drops the table `events` and `scan_tiles` refer
        // to: foreign keys are off for the step (they cannot be switched
        // inside a transaction) and checked before it commits.
        conn.pragma_update(None, "foreign_keys", false).db(path)?;
        let tx = conn
            .transaction_with_behavior(TransactionBehavior::Exclusive)
            .db(path)?;
        tx.execute_batch(SCHEMA_V3).db(path)?;
        let dangling: i64 = tx
            .query_row("SELECT COUNT(*) FROM pragma_foreign_key_check", [], |r| {
                r.get(0)
            })
            .db(path)?;
        if dangling != 0 {
            return Err(StoreError::Corrupt {
                path: path.to_path_buf(),
                reason: format!("{dangling} events refer to no job; the database was not migrated"),
            });
        }
        tx.pragma_update(None, "user_version", 3).db(path)?;
        tx.commit().db(path)?;
        conn.pragma_update(None, "foreign_keys", true).db(path)?;
    }
    // Future steps: `if from < 4 { ... user_version = 4 }`.
    Ok(())
}

/// The job `id` as stored.
fn load(conn: &Connection, path: &Path, id: &JobId) -> Result<Option<JobRecord>> {
    conn.query_row(
        &format!("SELECT {JOB_COLUMNS} FROM jobs WHERE id = ?1"),
        [id.as_str()],
        RawJob::from_row,
    )
    .optional()
    .db(path)?
    .map(|raw| raw.decode(path))
    .transpose()
}

fn exists(conn: &Connection, path: &Path, id: &JobId) -> Result<bool> {
    conn.query_row(
        "SELECT 1 FROM jobs WHERE id = ?1",
        [id.as_str()],
        |_| Ok(()),
    )
    .optional()
    .db(path)
    .map(|r| r.is_some())
}

/// The state change of [`Store::transition`] inside transaction `tx`; `extra`
/// is one more field of the event's data.
/// Whether job `id` is a tile of a scan (its journal names it).
fn is_tile_capture(tx: &Tx<'_>, path: &Path, id: &JobId) -> Result<bool> {
    tx.query_row(
        "SELECT EXISTS (SELECT 1 FROM scan_tiles WHERE capture = ?1)",
        [id.as_str()],
        |r| r.get(0),
    )
    .db(path)
}

fn transition_in(
    tx: &Tx<'_>,
    path: &Path,
    id: &JobId,
    to: JobState,
    error: Option<JobError>,
    extra: Option<(&str, Value)>,
) -> Result<JobRecord> {
    let mut job = load(tx, path, id)?.ok_or_else(|| StoreError::JobNotFound { id: id.clone() })?;
    let from = job.state;
    if !from.can_become(to) {
        return Err(StoreError::InvalidTransition { from, to });
    }
    let now = now_rfc3339();
    job.state = to;
    job.error = error;
    if to == JobState::Running {
        job.started_at = Some(now.clone());
        job.attempts += 1;
        job.progress = Progress::default();
    }
    if to.is_terminal() {
        job.finished_at = Some(now);
    }
    tx.execute(
        "UPDATE jobs SET state = ?1, error = ?2, started_at = ?3, finished_at = ?4, \
         attempts = ?5, progress = ?6 WHERE id = ?7",
        params![
            to.as_str(),
            job.error.as_ref().map(to_json),
            job.started_at,
            job.finished_at,
            job.attempts,
            to_json(&job.progress),
            id.as_str(),
        ],
    )
    .db(path)?;
    let mut data = json!({ "state": to, "from": from, "error": job.error });
    if let Some((key, value)) = extra {
        data[key] = value;
    }
    insert_event(tx, path, id, "state", &data)?;
    Ok(job)
}

pub(super) fn insert_event(
    tx: &Tx<'_>,
    path: &Path,
    id: &JobId,
    kind: &str,
    data: &Value,
) -> Result<Event> {
    let at = now_rfc3339();
    let seq: i64 = tx
        .query_row(
            "INSERT INTO events (job, kind, data, at) VALUES (?1, ?2, ?3, ?4) RETURNING seq",
            params![id.as_str(), kind, data.to_string(), at],
            |r| r.get(0),
        )
        .db(path)?;
    let event = Event {
        seq: seq as u64,
        job: id.clone(),
        kind: kind.to_owned(),
        data: data.clone(),
        at,
    };
    tx.appended.borrow_mut().push(event.clone());
    Ok(event)
}

/// A `jobs` row as SQLite returns it, before validation.
struct RawJob {
    id: String,
    state: String,
    label: Option<String>,
    request: String,
    created_at: String,
    started_at: Option<String>,
    finished_at: Option<String>,
    progress: String,
    error: Option<String>,
    retakes: u32,
    attempts: u32,
    kind: String,
    result: Option<String>,
}

impl RawJob {
    /// From a row selected with [`JOB_COLUMNS`].
    fn from_row(r: &rusqlite::Row<'_>) -> rusqlite::Result<Self> {
        Ok(Self {
            id: r.get(0)?,
            state: r.get(1)?,
            label: r.get(2)?,
            request: r.get(3)?,
            created_at: r.get(4)?,
            started_at: r.get(5)?,
            finished_at: r.get(6)?,
            progress: r.get(7)?,
            error: r.get(8)?,
            retakes: r.get(9)?,
            attempts: r.get(10)?,
            kind: r.get(11)?,
            result: r.get(12)?,
        })
    }

    fn decode(self, path: &Path) -> Result<JobRecord> {
        let id: JobId = self.id.parse().map_err(|_| StoreError::Corrupt {
            path: path.to_path_buf(),
            reason: format!("invalid job id {:?} in the jobs table", self.id),
        })?;
        Ok(JobRecord {
            state: parse_state(path, &self.state)?,
            label: self.label,
            request: from_json(path, &self.request, "job request")?,
            created_at: self.created_at,
            started_at: self.started_at,
            finished_at: self.finished_at,
            progress: from_json(path, &self.progress, "job progress")?,
            error: self
                .error
                .map(|e| from_json(path, &e, "job error"))
                .transpose()?,
            retakes: self.retakes,
            attempts: self.attempts,
            kind: self.kind.parse().map_err(|_| StoreError::Corrupt {
                path: path.to_path_buf(),
                reason: format!("unknown job kind {:?}", self.kind),
            })?,
            result: self
                .result
                .map(|r| from_json(path, &r, "job result"))
                .transpose()?,
            id,
        })
    }
}

fn parse_state(path: &Path, s: &str) -> Result<JobState> {
    s.parse().map_err(|_| StoreError::Corrupt {
        path: path.to_path_buf(),
        reason: format!("unknown job state {s:?}"),
    })
}

fn from_json<T: serde::de::DeserializeOwned>(path: &Path, text: &str, what: &str) -> Result<T> {
    serde_json::from_str(text).map_err(|e| StoreError::Corrupt {
        path: path.to_path_buf(),
        reason: format!("unreadable {what}: {e}"),
    })
}

fn to_json<T: serde::Serialize>(v: &T) -> String {
    // Our types (plain structs of strings and numbers) always serialise.
    serde_json::to_string(v).expect("serialising a store value")
}

/// SQLite integers are signed; clamp larger counts (an "unlimited" limit).
fn to_i64(x: u64) -> i64 {
    i64::try_from(x).unwrap_or(i64::MAX)
}

/// fsync a directory so a rename inside it is durable (no-op off Unix).
fn sync_dir(dir: &Path) -> Result<()> {
    #[cfg(unix)]
    {
        File::open(dir)
            .and_then(|f| f.sync_all())
            .map_err(|e| StoreError::io(dir, e))
    }
    #[cfg(not(unix))]
    {
        let _ = dir;
        Ok(())
    }
}
