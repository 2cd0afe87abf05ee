//! The scan journal: a scan is a job of kind `scan` whose plan (every tile,
//! where it goes) is written with it in one transaction, before anything
//! moves; each tile then advances one committed step at a time, so that
//! after a crash or a power cut the journal says exactly which tiles are
//! captured (never taken again) and which were under way (taken again as a
//! new attempt).
//!
//! ```text
//!  pending ─▶ moving ─▶ capturing ─▶ captured ─▶ solved
//!     ▲          │          │            │
//!     └──────────┴──────────┘            └─▶ failed
//!     (interrupted: back to pending)
//! ```
//!
//! `capturing` records the tile's capture job and counts an attempt;
//! `captured` is written only once that capture's directory is complete on
//! disk (its manifest written). Each step appends a `tile` event to the
//! scan's log `{index, state, from, capture, measured_mm, attempts}`.

use rusqlite::{OptionalExtension, params};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use super::index::{DbResult, Tx};
use super::{JobId, JobKind, JobRecord, Result, Store, StoreError, now_rfc3339};

/// Where a tile of a scan is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum TileState {
    /// Not started (or interrupted and to be taken again).
    Pending,
    /// The stage is moving to it.
    Moving,
    /// Its capture job is taking frames.
    Capturing,
    /// Its capture is complete on disk; the solve may still be running.
    Captured,
    /// Its slices are written.
    Solved,
    /// Its capture or solve failed for good.
    Failed,
}

impl TileState {
    /// Every state.
    pub const ALL: [TileState; 6] = [
        TileState::Pending,
        TileState::Moving,
        TileState::Capturing,
        TileState::Captured,
        TileState::Solved,
        TileState::Failed,
    ];

    /// Its name in the database and the API.
    pub fn as_str(self) -> &'static str {
        match self {
            TileState::Pending => "pending",
            TileState::Moving => "moving",
            TileState::Capturing => "capturing",
            TileState::Captured => "captured",
            TileState::Solved => "solved",
            TileState::Failed => "failed",
        }
    }

    /// Whether the journal allows `self → to`.
    pub fn can_become(self, to: TileState) -> bool {
        use TileState::*;
        matches!(
            (self, to),
            (Pending, Moving)
                | (Moving, Capturing | Pending)
                | (Capturing, Captured | Pending | Failed)
                | (Captured, Solved | Failed)
        )
    }

    fn parse(s: &str) -> Option<TileState> {
        Self::ALL.into_iter().find(|t| t.as_str() == s)
    }
}

impl std::fmt::Display for TileState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A tile of a new scan's plan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NewTile {
    /// Acquisition order, from 0.
    pub index: u32,
    /// `[column, row]`.
    pub grid: [u32; 2],
    /// Where the stage goes, mm.
    pub planned_mm: [f64; 2],
}

/// One row of the journal.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct TileRecord {
    /// Acquisition order, from 0.
    pub index: u32,
    /// `[column, row]` in the grid.
    pub grid: [u32; 2],
    /// Where the stage was sent, mm.
    pub planned_mm: [f64; 2],
    /// Where the stage said it was when the tile was captured, mm.
    pub measured_mm: Option<[f64; 2]>,
    /// Where it is.
    pub state: TileState,
    /// Its capture job (the latest attempt's).
    #[schema(value_type = Option<String>)]
    pub capture_id: Option<JobId>,
    /// Times its capture was started.
    pub attempts: u32,
    /// When it last changed.
    pub updated_at: String,
}

/// What a tile step records besides the state.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TileChange {
    /// The capture job of this attempt (entering `capturing`).
    pub capture_id: Option<JobId>,
    /// The stage's read-back position (entering `capturing`).
    pub measured_mm: Option<[f64; 2]>,
}

const TILE_COLUMNS: &str = "idx, col, row, planned_x, planned_y, measured_x, measured_y, state, capture, attempts, updated_at";

/// A `scan_tiles` row as SQLite returns it, before validation.
struct RawTile {
    index: u32,
    grid: [u32; 2],
    planned_mm: [f64; 2],
    measured: [Option<f64>; 2],
    state: String,
    capture: Option<String>,
    attempts: u32,
    updated_at: String,
}

impl RawTile {
    fn from_row(r: &rusqlite::Row<'_>) -> rusqlite::Result<Self> {
        Ok(Self {
            index: r.get(0)?,
            grid: [r.get(1)?, r.get(2)?],
            planned_mm: [r.get(3)?, r.get(4)?],
            measured: [r.get(5)?, r.get(6)?],
            state: r.get(7)?,
            capture: r.get(8)?,
            attempts: r.get(9)?,
            updated_at: r.get(10)?,
        })
    }

    fn decode(self, path: &std::path::Path) -> Result<TileRecord> {
        let corrupt = |reason: String| StoreError::Corrupt {
            path: path.to_path_buf(),
            reason,
        };
        let state = TileState::parse(&self.state)
            .ok_or_else(|| corrupt(format!("tile state '{}'", self.state)))?;
        let capture_id = self
            .capture
            .map(|c| {
                c.parse::<JobId>()
                    .map_err(|_| corrupt(format!("tile capture id '{c}'")))
            })
            .transpose()?;
        Ok(TileRecord {
            index: self.index,
            grid: self.grid,
            planned_mm: self.planned_mm,
            measured_mm: match self.measured {
                [Some(x), Some(y)] => Some([x, y]),
                _ => None,
            },
            state,
            capture_id,
            attempts: self.attempts,
            updated_at: self.updated_at,
        })
    }
}

fn load_tile(
    tx: &Tx<'_>,
    path: &std::path::Path,
    scan: &JobId,
    index: u32,
) -> Result<Option<TileRecord>> {
    tx.query_row(
        &format!("SELECT {TILE_COLUMNS} FROM scan_tiles WHERE scan = ?1 AND idx = ?2"),
        params![scan.as_str(), index],
        RawTile::from_row,
    )
    .optional()
    .db(path)?
    .map(|raw| raw.decode(path))
    .transpose()
}

impl Store {
    /// Creates a `queued` scan job with `request` and its whole plan
    /// (`plan`, and one `pending` journal row per tile) in one transaction:
    /// nothing of a scan exists until all of it does.
    pub fn create_scan(
        &self,
        label: Option<&str>,
        request: &Value,
        plan: &Value,
        tiles: &[NewTile],
    ) -> Result<JobRecord> {
        let path = self.db_path().to_path_buf();
        let mut stored = request.clone();
        stored["plan"] = plan.clone();
        self.write(|tx| {
            let job = self.create_job_in(tx, JobKind::Scan, label, &stored)?;
            let now = now_rfc3339();
            let mut insert = tx
                .prepare(
                    "INSERT INTO scan_tiles (scan, idx, col, row, planned_x, planned_y, state, updated_at) \
                     VALUES (?1, ?2, ?3, ?4, ?5, ?6, 'pending', ?7)",
                )
                .db(&path)?;
            for t in tiles {
                insert
                    .execute(params![
                        job.id.as_str(),
                        t.index,
                        t.grid[0],
                        t.grid[1],
                        t.planned_mm[0],
                        t.planned_mm[1],
                        now
                    ])
                    .db(&path)?;
            }
            Ok(job)
        })
    }

    /// The journal of scan `id`, in acquisition order.
    pub fn scan_tiles(&self, id: &JobId) -> Result<Vec<TileRecord>> {
        let path = self.db_path().to_path_buf();
        let conn = self.conn();
        let mut stmt = conn
            .prepare(&format!(
                "SELECT {TILE_COLUMNS} FROM scan_tiles WHERE scan = ?1 ORDER BY idx"
            ))
            .db(&path)?;
        let rows = stmt.query_map([id.as_str()], RawTile::from_row).db(&path)?;
        let mut tiles = Vec::new();
        for row in rows {
            tiles.push(row.db(&path)?.decode(&path)?);
        }
        Ok(tiles)
    }

    /// Moves tile `index` of scan `scan` from `from` to `to` (one committed
    /// transaction with its `tile` event), recording `change`. Entering
    /// `capturing` counts an attempt. Refused ([`StoreError::InvalidTileStep`])
    /// if the tile is not in `from` or the journal does not allow the step:
    /// a tile is never captured twice by mistake.
    pub fn advance_tile(
        &self,
        scan: &JobId,
        index: u32,
        from: TileState,
        to: TileState,
        change: TileChange,
    ) -> Result<TileRecord> {
        let path = self.db_path().to_path_buf();
        self.write(|tx| {
            let tile =
                load_tile(tx, &path, scan, index)?.ok_or_else(|| StoreError::TileNotFound {
                    scan: scan.clone(),
                    index,
                })?;
            if tile.state != from || !from.can_become(to) {
                return Err(StoreError::InvalidTileStep {
                    index,
                    state: tile.state,
                    to,
                });
            }
            let attempts = tile.attempts + u32::from(to == TileState::Capturing);
            let capture = change.capture_id.as_ref().or(tile.capture_id.as_ref());
            let measured = change.measured_mm.or(tile.measured_mm);
            let now = now_rfc3339();
            tx.execute(
                "UPDATE scan_tiles SET state = ?1, capture = ?2, measured_x = ?3, measured_y = ?4, \
                 attempts = ?5, updated_at = ?6 WHERE scan = ?7 AND idx = ?8",
                params![
                    to.as_str(),
                    capture.map(JobId::as_str),
                    measured.map(|m| m[0]),
                    measured.map(|m| m[1]),
                    attempts,
                    now,
                    scan.as_str(),
                    index
                ],
            )
            .db(&path)?;
            super::index::insert_event(
                tx,
                &path,
                scan,
                "tile",
                &json!({
                    "index": index,
                    "state": to,
                    "from": from,
                    "capture": capture.map(JobId::as_str),
                    "measured_mm": measured,
                    "attempts": attempts,
                }),
            )?;
            load_tile(tx, &path, scan, index)?.ok_or(StoreError::TileNotFound {
                scan: scan.clone(),
                index,
            })
        })
    }
}
