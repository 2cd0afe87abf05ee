//! The `data` of each server-sent event kind, as schemas of the OpenAPI
//! document. OpenAPI 3.1 cannot type the events of a `text/event-stream`,
//! so each event stream's 200 answer names its kinds in its description and
//! in `x-events` (kind → schema); the schemas are these types.
//!
//! These types are descriptions only: the sequencer and the store build
//! the payloads as JSON where they happen. A test
//! (`tests/clients.rs`) validates every event of a capture, a calibration
//! and a scan against the schema its kind names here, so the two cannot
//! drift apart unnoticed. Every payload also carries `at` (RFC 3339, when
//! it was committed), and may carry keys added later (additional
//! properties are allowed).

#![allow(dead_code)] // Fields are read by the schema derive only.

use serde_json::{Value, json};
use utoipa::ToSchema;

use crate::store::{JobState, TileState};

/// A job's error in an event: the stable code and the message.
#[derive(ToSchema)]
pub struct JobErrorData {
    /// Stable code (`disk_full`, `interrupted`, …).
    code: String,
    /// What happened, and what to do.
    message: String,
}

/// `state`: the job entered `state` (from `from`; `null` when queued).
#[derive(ToSchema)]
pub struct StateEventData {
    /// The new state.
    state: JobState,
    /// The state it left.
    from: Option<JobState>,
    /// Why it failed, was interrupted or is paused.
    error: Option<JobErrorData>,
    /// When, RFC 3339.
    at: String,
}

/// `frame`: frame `k` of `of` was accepted.
#[derive(ToSchema)]
pub struct FrameEventData {
    /// Frames accepted so far, this one included.
    k: u32,
    /// Frames in the plan.
    of: u32,
    /// Its place in the plan.
    index: u32,
    /// `dark`, `flat` or `pattern`.
    kind: String,
    /// The checker pitch, px (`null` for dark and flat frames).
    pitch_px: Option<u32>,
    /// Its phase at that pitch, from 0.
    phase: u32,
    /// The camera's frame counter.
    frame_id: u64,
    /// When, RFC 3339.
    at: String,
}

/// `retake`: a stack is taken again.
#[derive(ToSchema)]
pub struct RetakeEventData {
    /// Why (a lagging, dropped, stale or wrong frame).
    reason: String,
    /// Re-takes of the job so far.
    retakes: u32,
    /// When, RFC 3339.
    at: String,
}

/// `solve`: the solver's progress.
#[derive(ToSchema)]
pub struct SolveEventData {
    /// The stage (`medium_fit`, `ratio`, `lasso`, `select`, `recover`, `model`, `thickness`).
    stage: String,
    /// Work done in it.
    done: u64,
    /// Work in it.
    total: u64,
    /// When, RFC 3339.
    at: String,
}

/// `result`: the solve's outcome (the capture goes `done` next).
#[derive(ToSchema)]
pub struct ResultEventData {
    /// Whether slices were recovered (`false` for `solve.skip`).
    solved: bool,
    /// The slices' optical depths.
    depths: Option<Vec<f64>>,
    /// How many slices.
    slices: Option<u32>,
    /// Wall time of the solve, s.
    seconds: Option<f64>,
    /// When, RFC 3339.
    at: String,
}

/// `calibration_frame`: pattern `k` of `of` of a calibration was taken.
#[derive(ToSchema)]
pub struct CalibrationFrameEventData {
    /// Patterns taken so far.
    k: u32,
    /// Patterns in the calibration.
    of: u32,
    /// Exposures averaged per pattern.
    exposures: u32,
    /// The pattern, in words.
    pattern: String,
    /// When, RFC 3339.
    at: String,
}

/// `tile`: a tile of a scan took one journal step.
#[derive(ToSchema)]
pub struct TileEventData {
    /// The tile, in acquisition order.
    index: u32,
    /// Its new state.
    state: TileState,
    /// The state it left.
    from: Option<TileState>,
    /// Its capture job, once it has one.
    capture: Option<String>,
    /// Where the stage read back it was, mm.
    measured_mm: Option<Vec<f64>>,
    /// Attempts at the tile so far.
    attempts: u32,
    /// When, RFC 3339.
    at: String,
}

/// `scan_progress`: a tile is solved.
#[derive(ToSchema)]
pub struct ScanProgressEventData {
    /// Tiles done.
    tiles_done: u32,
    /// Tiles in the plan.
    tiles_total: u32,
    /// The tile just done.
    tile: u32,
    /// Estimated seconds to the end of the scan.
    eta_s: Option<f64>,
    /// When, RFC 3339.
    at: String,
}

/// `tile_selection`: what depth selection chose on one sample tile.
#[derive(ToSchema)]
pub struct TileSelectionEventData {
    /// The sample tile.
    tile: u32,
    /// Its capture job.
    capture: String,
    /// The depths selected on it.
    depths: Vec<f64>,
    /// Whether the frames pin them (`summary.json`'s
    /// `selection.well_determined`; null when the tile's results have no
    /// selection record).
    well_determined: Option<bool>,
    /// Why not, in one sentence (null when well determined).
    message: Option<String>,
    /// When, RFC 3339.
    at: String,
}

/// `depths`: the depths every tile of the scan is solved at.
#[derive(ToSchema)]
pub struct DepthsEventData {
    /// The scan's depths.
    depths: Vec<f64>,
    /// The sample tiles they were selected on.
    selected_on: Vec<u32>,
    /// What each sample tile chose.
    per_tile: Vec<Vec<f64>>,
    /// When, RFC 3339.
    at: String,
}

/// `medium`: the medium every tile of the scan is solved with, fitted on
/// its sample tiles (`"solve": {"medium": "fit"}` or `[medium] fit`).
#[derive(ToSchema)]
pub struct MediumEventData {
    /// The medium (`q`, `sigma_per_px`, `psf_radius_px`, `psf_normalization`,
    /// and `psf_family` when it is not Eq. 4–5), as `summary.json`'s
    /// `medium.parameters`.
    #[schema(value_type = Object)]
    medium: Value,
    /// The sample tile whose fit it is.
    fitted_on: u32,
    /// Whether that tile's solve fitted it.
    fitted: bool,
    /// Its misfit (the Eq. 19 relative residual of the fit's selection).
    model_misfit: Option<f64>,
    /// False for a fitted core-tail family: the depths then only order the
    /// layers.
    depths_are_optical: bool,
    /// When, RFC 3339.
    at: String,
}

/// `solved_again`: a tile was solved again from its frames at the scan's
/// depths.
#[derive(ToSchema)]
pub struct SolvedAgainEventData {
    /// The depths.
    depths: Vec<f64>,
    /// Wall time, s.
    seconds: f64,
    /// When, RFC 3339.
    at: String,
}

/// `return_check`: a resumed scan compared the last captured tile with its
/// stored frames.
#[derive(ToSchema)]
pub struct ReturnCheckEventData {
    /// The tile.
    tile: u32,
    /// The check's capture job.
    capture: String,
    /// The shift found, px.
    shift_px: Option<Vec<f64>>,
    /// The correlation at that shift.
    zncc: Option<f64>,
    /// The largest shift accepted, px.
    tolerance_px: f64,
    /// When, RFC 3339.
    at: String,
}

/// `stage`: the scan homed the stage (before its first move, and again
/// after every restart).
#[derive(ToSchema)]
pub struct StageEventData {
    /// Whether the stage trusts its position now.
    homed: bool,
    /// Where it is, mm.
    position_mm: Vec<f64>,
    /// When, RFC 3339.
    at: String,
}

/// `shutdown`: the daemon is stopping; the stream ends (reconnect with
/// `Last-Event-ID` once it is back). It has no `at` and no id.
#[derive(ToSchema)]
pub struct ShutdownEventData {
    /// What to do.
    message: String,
}

/// Each event kind, the schema of its data, and the streams it occurs on
/// (`c` captures, `j` jobs of any kind, `s` scans).
pub const EVENT_KINDS: [(&str, &str, &str); 15] = [
    ("state", "StateEventData", "cjs"),
    ("frame", "FrameEventData", "cj"),
    ("retake", "RetakeEventData", "cj"),
    ("solve", "SolveEventData", "cj"),
    ("result", "ResultEventData", "cj"),
    ("calibration_frame", "CalibrationFrameEventData", "j"),
    ("tile", "TileEventData", "js"),
    ("scan_progress", "ScanProgressEventData", "js"),
    ("tile_selection", "TileSelectionEventData", "js"),
    ("depths", "DepthsEventData", "js"),
    ("medium", "MediumEventData", "js"),
    ("solved_again", "SolvedAgainEventData", "cj"),
    ("return_check", "ReturnCheckEventData", "js"),
    ("stage", "StageEventData", "js"),
    ("shutdown", "ShutdownEventData", "cjs"),
];

/// Names each event stream's kinds in its 200 answer: the description and
/// `x-events` (kind → `$ref`) of its `text/event-stream` content.
pub fn describe_event_streams(doc: &mut Value) {
    for (path, stream) in [
        ("/api/v1/captures/{id}/events", 'c'),
        ("/api/v1/jobs/{id}/events", 'j'),
        ("/api/v1/scans/{id}/events", 's'),
    ] {
        let pointer = format!(
            "/paths/{}/get/responses/200",
            path.replace('~', "~0").replace('/', "~1")
        );
        let Some(answer) = doc.pointer_mut(&pointer) else {
            continue;
        };
        let kinds: Vec<_> = EVENT_KINDS
            .iter()
            .filter(|(_, _, on)| on.contains(stream))
            .collect();
        let listing: Vec<String> = kinds
            .iter()
            .map(|(kind, schema, _)| format!("`{kind}` (`{schema}`)"))
            .collect();
        answer["description"] = format!(
            "Server-sent events, each `id:` (the sequence number), `event:` (the kind) and `data:` (JSON). Kinds, with the schema of their data: {}.",
            listing.join(", ")
        )
        .into();
        let events: serde_json::Map<String, Value> = kinds
            .iter()
            .map(|(kind, schema, _)| {
                (
                    kind.to_string(),
                    json!({"$ref": format!("#/components/schemas/{schema}")}),
                )
            })
            .collect();
        if let Some(content) = answer.pointer_mut("/content/text~1event-stream") {
            content["x-events"] = Value::Object(events);
        }
    }
}
