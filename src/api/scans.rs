//! `/api/v1/scans`: unattended scans of a region on the XY stage (issue 18).
//! A scan is planned when it is posted (its tiles, where each goes) and the
//! plan is stored with it before anything moves; the rig thread runs it
//! (`crate::sequencer::scan`); its tiles are listed from the journal, and
//! its mosaics are served once it is done.

use std::sync::Arc;

use axum::Json;
use axum::extract::{Path, State};
use axum::http::StatusCode;
use axum::response::Response;
use serde::Serialize;
use utoipa::ToSchema;

use super::error::ApiError;
use super::load::{blocking, indexed_file, load_job, send_file};
use super::strict::ApiJson;
use crate::daemon::{Daemon, Wake};
use crate::scan::SCANS_DIR;
use crate::scan::plan::{Geometry, ScanRequest};
use crate::store::{JobKind, JobRecord, JobState, TileRecord, TileState};

/// A scan as `GET /api/v1/scans/{id}` shows it.
#[derive(Debug, Serialize, ToSchema)]
pub struct ScanStatus {
    /// Its id.
    pub id: String,
    /// `queued`, `running`, `paused`, `solving`, `done`, `failed`,
    /// `cancelled` or `interrupted`.
    pub state: String,
    /// Operator's label.
    pub label: Option<String>,
    /// When it was posted, started and ended (RFC 3339).
    pub created_at: String,
    /// When its current run started.
    pub started_at: Option<String>,
    /// When it ended.
    pub finished_at: Option<String>,
    /// Tiles in the plan.
    pub tiles_total: usize,
    /// Tiles captured (or solved).
    pub tiles_done: usize,
    /// Seconds to the last tile at the pace so far, while running.
    pub eta_s: Option<f64>,
    /// Why it waits, when it is paused: `operator_pause`, or the
    /// suspender that tripped (`disk_full`, `stage_alarm` with the
    /// firmware's meaning, `device_disconnected`, `calibration_drift`, …)
    /// and what to do about it.
    pub paused_reason: Option<super::error::ErrorBody>,
    /// Why it failed.
    pub error: Option<super::error::ErrorBody>,
    /// The plan's grid `[columns, rows]`.
    pub grid: [u32; 2],
    /// What it produced once done: depths, mosaics, the registration.
    #[schema(value_type = Option<Object>)]
    pub result: Option<serde_json::Value>,
    /// Links.
    #[schema(value_type = Object)]
    pub links: serde_json::Value,
}

fn status_of(r: &JobRecord, tiles: &[TileRecord], eta_s: Option<f64>) -> ScanStatus {
    let id = r.id.to_string();
    let base = format!("/api/v1/scans/{id}");
    let grid = r.request["plan"]["grid"]
        .as_array()
        .map(|g| {
            [
                g.first().and_then(|v| v.as_u64()).unwrap_or(0) as u32,
                g.get(1).and_then(|v| v.as_u64()).unwrap_or(0) as u32,
            ]
        })
        .unwrap_or([0, 0]);
    ScanStatus {
        id: id.clone(),
        state: r.state.as_str().into(),
        label: r.label.clone(),
        created_at: r.created_at.clone(),
        started_at: r.started_at.clone(),
        finished_at: r.finished_at.clone(),
        tiles_total: tiles.len(),
        tiles_done: tiles
            .iter()
            .filter(|t| matches!(t.state, TileState::Captured | TileState::Solved))
            .count(),
        eta_s: if r.state == JobState::Running {
            eta_s
        } else {
            None
        },
        paused_reason: r
            .error
            .as_ref()
            .filter(|_| r.state == JobState::Paused)
            .map(|e| super::error::ErrorBody {
                error: e.code.clone(),
                message: e.message.clone(),
            }),
        error: r
            .error
            .as_ref()
            .filter(|_| r.state != JobState::Paused)
            .map(|e| super::error::ErrorBody {
                error: e.code.clone(),
                message: e.message.clone(),
            }),
        grid,
        result: r.result.clone(),
        links: serde_json::json!({
            "status": base,
            "tiles": format!("{base}/tiles"),
            "events": format!("{base}/events"),
            "mosaics": format!("{base}/mosaics"),
            "pause": format!("{base}/pause"),
            "resume": format!("{base}/resume"),
            "cancel": format!("{base}/cancel"),
        }),
    }
}

/// The scan `raw` names: 400 (not an id) / 404 (none, or another kind).
async fn load_scan(d: &Arc<Daemon>, raw: &str) -> Result<JobRecord, ApiError> {
    let r = load_job(d, raw).await?;
    if r.kind != JobKind::Scan {
        return Err(ApiError::not_found(format!(
            "no scan '{}' (it is a {} job: /api/v1/jobs/{})",
            r.id,
            r.kind.as_str(),
            r.id
        )));
    }
    Ok(r)
}

/// The scan's tiles and the ETA of its last progress event.
async fn journal(
    d: &Arc<Daemon>,
    r: &JobRecord,
) -> Result<(Vec<TileRecord>, Option<f64>), ApiError> {
    let (d2, id) = (d.clone(), r.id.clone());
    blocking(move || {
        let tiles = d2.store.scan_tiles(&id)?;
        let eta = d2
            .store
            .events_after(&id, 0, u64::MAX >> 1)?
            .iter()
            .rev()
            .find(|e| e.kind == "scan_progress")
            .and_then(|e| e.data["eta_s"].as_f64());
        Ok((tiles, eta))
    })
    .await
}

/// The answer to a posted scan.
#[derive(Debug, Serialize, ToSchema)]
pub struct ScanCreated {
    /// The scan's id.
    pub id: String,
    /// Tiles planned.
    pub tiles: usize,
    /// The plan's grid `[columns, rows]`.
    pub grid: [u32; 2],
    /// A tile's field of view, mm.
    pub tile_mm: [f64; 2],
    /// Links.
    #[schema(value_type = Object)]
    pub links: serde_json::Value,
}

/// Plans a scan of a region and queues it. Nothing moves before the whole
/// plan is stored.
#[utoipa::path(post, path = "/api/v1/scans", request_body = ScanRequest,
    responses((status = 202, description = "queued", body = ScanCreated,
               headers(("Location" = String, description = "the scan's status, `/api/v1/scans/{id}`"))), (status = 409, body = super::error::ErrorBody), (status = 422, body = super::error::ErrorBody)),
    security(("bearer" = [])))]
pub async fn create(
    State(d): State<Arc<Daemon>>,
    ApiJson(req): ApiJson<ScanRequest>,
) -> Result<
    (
        StatusCode,
        [(axum::http::header::HeaderName, axum::http::HeaderValue); 1],
        Json<ScanCreated>,
    ),
    ApiError,
> {
    if d.shutting_down.load(std::sync::atomic::Ordering::SeqCst) {
        return Err(ApiError::coded(
            "shutting_down",
            "the daemon is stopping; post the scan again once it is back",
        ));
    }
    if d.rig.stage.is_none() {
        return Err(ApiError::coded(
            "stage_required",
            "this rig has no stage: set [rig] stage (e.g. \"grbl:path=/dev/ttyUSB0\") to scan",
        ));
    }
    let geometry = Geometry {
        grid_px: d.rig.resolution,
        mm_per_px: d.rig.mm_per_px.unwrap_or(0.0),
        travel_mm: d.rig.stage_limits.map(|l| l.range_mm),
        max_tiles: d.config.scan.max_tiles,
    };
    let plan = req
        .plan(&geometry)
        .map_err(|e| ApiError::coded(e.code, e.message))?;
    // Every tile's capture and solve, checked now as a capture request is:
    // a bad field must be refused before anything moves, not fail each
    // tile overnight.
    crate::sequencer::scan::tile_request(&req, None, None, false, false)
        .resolve(&d.config.capture, d.rig.resolution)
        .map_err(|e| {
            ApiError::coded(
                "invalid_request",
                format!("{}: {}", scan_field(e.field), e.message),
            )
        })?;
    let allow = req
        .capture
        .as_ref()
        .and_then(|c| c.allow_uncalibrated)
        .unwrap_or(false);
    if let Err(f) = d.calibrations.for_capture(allow) {
        return Err(ApiError::coded(&f.code, f.message));
    }
    let tiles = plan.journal();
    let request = serde_json::to_value(&req).map_err(|e| ApiError::internal(e.to_string()))?;
    let plan_json = serde_json::to_value(&plan).map_err(|e| ApiError::internal(e.to_string()))?;
    let (d2, label) = (d.clone(), req.label.clone());
    let rec = blocking(move || {
        Ok(d2
            .store
            .create_scan(label.as_deref(), &request, &plan_json, &tiles)?)
    })
    .await?;
    d.wake(Wake::Job);
    tracing::info!(scan = %rec.id, tiles = plan.tiles.len(), "scan queued");
    let id = rec.id.to_string();
    Ok((
        StatusCode::ACCEPTED,
        super::load::location(&format!("/api/v1/scans/{id}")),
        Json(ScanCreated {
            tiles: plan.tiles.len(),
            grid: plan.grid,
            tile_mm: plan.tile_mm,
            links: serde_json::json!({
                "status": format!("/api/v1/scans/{id}"),
                "tiles": format!("/api/v1/scans/{id}/tiles"),
                "events": format!("/api/v1/scans/{id}/events"),
            }),
            id,
        }),
    ))
}

/// Where a tile capture's field is in the scan request: `solve.*` is the
/// scan's own, everything else is under `capture`.
fn scan_field(field: &str) -> String {
    if field.starts_with("solve") {
        field.to_string()
    } else {
        format!("capture.{field}")
    }
}

/// The scans, newest first.
#[utoipa::path(get, path = "/api/v1/scans", responses((status = 200, body = [ScanStatus])))]
pub async fn list(State(d): State<Arc<Daemon>>) -> Result<Json<Vec<ScanStatus>>, ApiError> {
    let d2 = d.clone();
    let scans = blocking(move || {
        let (scans, _) = d2.store.list_of(0, 500, None, Some(JobKind::Scan))?;
        let mut out = Vec::with_capacity(scans.len());
        for s in scans {
            let tiles = d2.store.scan_tiles(&s.id)?;
            out.push(status_of(&s, &tiles, None));
        }
        Ok(out)
    })
    .await?;
    Ok(Json(scans))
}

/// One scan.
#[utoipa::path(get, path = "/api/v1/scans/{id}", params(("id" = String, Path, pattern = "^[a-z0-9-]{1,64}$", description = "job id")),
    responses((status = 200, body = ScanStatus), (status = 404, body = super::error::ErrorBody)))]
pub async fn get(
    State(d): State<Arc<Daemon>>,
    Path(id): Path<String>,
) -> Result<Json<ScanStatus>, ApiError> {
    let r = load_scan(&d, &id).await?;
    let (tiles, eta) = journal(&d, &r).await?;
    Ok(Json(status_of(&r, &tiles, eta)))
}

/// The scan's tiles, from its journal, in acquisition order.
#[utoipa::path(get, path = "/api/v1/scans/{id}/tiles", params(("id" = String, Path, pattern = "^[a-z0-9-]{1,64}$", description = "job id")),
    responses((status = 200, body = [TileRecord]), (status = 404, body = super::error::ErrorBody)))]
pub async fn tiles(
    State(d): State<Arc<Daemon>>,
    Path(id): Path<String>,
) -> Result<Json<Vec<TileRecord>>, ApiError> {
    let r = load_scan(&d, &id).await?;
    Ok(Json(journal(&d, &r).await?.0))
}

/// Cancels a scan: a queued or paused one at once, a running one at its
/// current tile (the tile's capture stops with it; captured tiles and their
/// slices are kept).
#[utoipa::path(post, path = "/api/v1/scans/{id}/cancel", params(("id" = String, Path, pattern = "^[a-z0-9-]{1,64}$", description = "job id")),
    responses((status = 200, body = ScanStatus), (status = 202, body = ScanStatus), (status = 409, body = super::error::ErrorBody)),
    security(("bearer" = [])))]
pub async fn cancel(
    State(d): State<Arc<Daemon>>,
    Path(id): Path<String>,
) -> Result<(StatusCode, Json<ScanStatus>), ApiError> {
    let r = load_scan(&d, &id).await?;
    let status = match r.state {
        JobState::Queued | JobState::Paused => {
            let (d2, id, from) = (d.clone(), r.id.clone(), r.state);
            let taken =
                blocking(move || Ok(d2.transition_from(&id, from, JobState::Cancelled))).await?;
            match taken {
                Ok(_) => StatusCode::OK,
                Err(crate::store::StoreError::InvalidTransition {
                    from: JobState::Running | JobState::Solving,
                    ..
                }) => {
                    d.request_cancel(&r.id);
                    StatusCode::ACCEPTED
                }
                Err(e) => return Err(e.into()),
            }
        }
        JobState::Running | JobState::Solving => {
            d.request_cancel(&r.id);
            StatusCode::ACCEPTED
        }
        s => {
            return Err(ApiError::coded(
                "job_not_cancellable",
                format!("scan {} is {} already", r.id, s.as_str()),
            ));
        }
    };
    let r = load_scan(&d, r.id.as_str()).await?;
    let (tiles, eta) = journal(&d, &r).await?;
    Ok((status, Json(status_of(&r, &tiles, eta))))
}

/// Pauses a scan at its next tile boundary: a running one finishes the
/// tile under way (202; its state turns `paused` when the tile is
/// captured), a queued one is paused at once (200). A paused scan frees the
/// rig: other jobs run, and the operator may home the stage.
#[utoipa::path(post, path = "/api/v1/scans/{id}/pause", params(("id" = String, Path, pattern = "^[a-z0-9-]{1,64}$", description = "job id")),
    responses((status = 200, body = ScanStatus), (status = 202, body = ScanStatus), (status = 409, body = super::error::ErrorBody)),
    security(("bearer" = [])))]
pub async fn pause(
    State(d): State<Arc<Daemon>>,
    Path(id): Path<String>,
) -> Result<(StatusCode, Json<ScanStatus>), ApiError> {
    let r = load_scan(&d, &id).await?;
    let status = match r.state {
        JobState::Queued => {
            let (d2, id) = (d.clone(), r.id.clone());
            let taken = blocking(move || {
                Ok(d2.store.transition_from(
                    &id,
                    JobState::Queued,
                    JobState::Paused,
                    Some(crate::store::JobError::new(
                        "operator_pause",
                        "paused by the operator before it started",
                    )),
                ))
            })
            .await?;
            match taken {
                Ok(_) => StatusCode::OK,
                // The rig took it meanwhile: pause it at its first tile.
                Err(crate::store::StoreError::InvalidTransition {
                    from: JobState::Running,
                    ..
                }) => {
                    d.request_pause(&r.id);
                    StatusCode::ACCEPTED
                }
                Err(e) => return Err(e.into()),
            }
        }
        JobState::Running => {
            d.request_pause(&r.id);
            StatusCode::ACCEPTED
        }
        s => {
            return Err(ApiError::coded(
                "job_invalid_transition",
                format!(
                    "scan {} is {}; only a queued or running scan pauses",
                    r.id,
                    s.as_str()
                ),
            ));
        }
    };
    tracing::info!(scan = %r.id, "pause requested");
    let r = load_scan(&d, r.id.as_str()).await?;
    let (tiles, eta) = journal(&d, &r).await?;
    Ok((status, Json(status_of(&r, &tiles, eta))))
}

/// Resumes a scan that is `paused` (by the operator or a suspender), or
/// that a crash, a power cut or a stop left `interrupted`: it is queued
/// again, and its next run homes the stage, takes again the tile that was
/// under way (as a new attempt) and goes on from there; captured tiles are
/// never taken again.
#[utoipa::path(post, path = "/api/v1/scans/{id}/resume", params(("id" = String, Path, pattern = "^[a-z0-9-]{1,64}$", description = "job id")),
    responses((status = 202, body = ScanStatus), (status = 409, body = super::error::ErrorBody)),
    security(("bearer" = [])))]
pub async fn resume(
    State(d): State<Arc<Daemon>>,
    Path(id): Path<String>,
) -> Result<(StatusCode, Json<ScanStatus>), ApiError> {
    let r = load_scan(&d, &id).await?;
    if !matches!(r.state, JobState::Interrupted | JobState::Paused) {
        return Err(ApiError::coded(
            "job_invalid_transition",
            format!(
                "scan {} is {}; only a paused or interrupted scan is resumed",
                r.id,
                r.state.as_str()
            ),
        ));
    }
    let (d2, id, from) = (d.clone(), r.id.clone(), r.state);
    blocking(move || {
        // A pause asked for meanwhile is not carried into the new run.
        d2.take_pause(&id);
        Ok(d2
            .store
            .transition_from(&id, from, JobState::Queued, None)?)
    })
    .await?;
    d.wake(Wake::Job);
    tracing::info!(scan = %r.id, from = r.state.as_str(), "scan resumed");
    let r = load_scan(&d, r.id.as_str()).await?;
    let (tiles, eta) = journal(&d, &r).await?;
    Ok((StatusCode::ACCEPTED, Json(status_of(&r, &tiles, eta))))
}

/// The mosaics of a done scan.
#[utoipa::path(get, path = "/api/v1/scans/{id}/mosaics", params(("id" = String, Path, pattern = "^[a-z0-9-]{1,64}$", description = "job id")),
    responses((status = 200, body = [crate::scan::mosaic::MosaicFile]), (status = 409, body = super::error::ErrorBody)))]
pub async fn mosaics(
    State(d): State<Arc<Daemon>>,
    Path(id): Path<String>,
) -> Result<Json<serde_json::Value>, ApiError> {
    let r = load_scan(&d, &id).await?;
    let result = done(&r)?;
    Ok(Json(result["mosaics"].clone()))
}

fn done(r: &JobRecord) -> Result<&serde_json::Value, ApiError> {
    match (&r.result, r.state) {
        (Some(result), JobState::Done) => Ok(result),
        _ => Err(ApiError::coded(
            "job_not_done",
            format!(
                "scan {} is {}; its mosaics exist once it is done",
                r.id,
                r.state.as_str()
            ),
        )),
    }
}

/// One mosaic: `{index}.ome.tiff` (the pyramidal OME-TIFF) or
/// `{index}.png` (its preview).
#[utoipa::path(get, path = "/api/v1/scans/{id}/mosaics/{file}", params(("id" = String, Path, pattern = "^[a-z0-9-]{1,64}$", description = "scan id"), ("file" = String, Path, pattern = "^(0|[1-9][0-9]{0,8})\\.(ome\\.tiff?|png)$", description = "`0.ome.tiff`, `0.png`, …: the mosaic's index in `GET /scans/{id}/mosaics`, then its format")),
    responses((status = 200, description = "the mosaic: pyramidal OME-TIFF, or a PNG preview",
               content((super::openapi::FileBytes = "image/tiff"), (super::openapi::FileBytes = "image/png"))),
              (status = 404, description = "no such scan or mosaic", body = super::error::ErrorBody),
              (status = 409, description = "`job_not_done`: the scan has not stitched its mosaics yet", body = super::error::ErrorBody)))]
pub async fn mosaic_file(
    State(d): State<Arc<Daemon>>,
    Path((id, file)): Path<(String, String)>,
    headers: axum::http::HeaderMap,
) -> Result<Response, ApiError> {
    let r = load_scan(&d, &id).await?;
    let result = done(&r)?;
    let (index, kind) = indexed_file(&file).ok_or_else(|| {
        ApiError::not_found(format!("'{file}' is not <index>.ome.tiff or <index>.png"))
    })?;
    let entry = result["mosaics"]
        .as_array()
        .and_then(|m| m.get(index))
        .ok_or_else(|| ApiError::not_found(format!("scan {} has no mosaic {index}", r.id)))?;
    let (key, content_type) = match kind {
        "ome.tiff" | "ome.tif" => ("ome_tiff", "image/tiff"),
        "png" => ("png", "image/png"),
        _ => {
            return Err(ApiError::not_found(format!(
                "'{file}' is not <index>.ome.tiff or <index>.png"
            )));
        }
    };
    let relative = entry[key].as_str().unwrap_or_default();
    let path = d
        .store
        .data_dir()
        .join(SCANS_DIR)
        .join(r.id.as_str())
        .join(relative);
    send_file(path, content_type, &headers).await
}

/// Where the stage is after homing.
#[derive(Debug, Serialize, ToSchema)]
pub struct StageHomed {
    /// The stage's position after homing, mm.
    pub position_mm: [f64; 2],
    /// Whether the stage trusts its position now.
    pub homed: bool,
}

/// Homes the stage (after a stage alarm, or before a first scan). Refused
/// with `409 device_busy` while a scan holds the stage; the stage's own
/// timeout bounds the call.
#[utoipa::path(post, path = "/api/v1/stage/home",
    responses((status = 200, body = StageHomed), (status = 409, body = super::error::ErrorBody), (status = 503, body = super::error::ErrorBody)),
    security(("bearer" = [])))]
pub async fn home_stage(State(d): State<Arc<Daemon>>) -> Result<Json<StageHomed>, ApiError> {
    if d.rig.stage.is_none() {
        return Err(ApiError::coded(
            "stage_required",
            "this rig has no stage ([rig] stage)",
        ));
    }
    let d2 = d.clone();
    let homed = blocking(move || {
        let slot = d2.rig.stage.as_ref().expect("checked above");
        let driver = |e: lamina_drivers::DriverError| {
            ApiError::coded(e.code(), format!("{e}; {}", e.help()))
        };
        let mut stage = slot
            .try_acquire("POST /api/v1/stage/home")
            .map_err(driver)?;
        stage.home().map_err(driver)
    })
    .await?;
    tracing::info!(position = ?homed.xy_mm, "stage homed on request");
    Ok(Json(StageHomed {
        position_mm: homed.xy_mm,
        homed: homed.homed,
    }))
}

/// The OME-TIFF of mosaic `index` of a done scan.
fn mosaic_path(d: &Daemon, r: &JobRecord, index: usize) -> Result<std::path::PathBuf, ApiError> {
    let result = done(r)?;
    let entry = result["mosaics"]
        .as_array()
        .and_then(|m| m.get(index))
        .ok_or_else(|| ApiError::not_found(format!("scan {} has no mosaic {index}", r.id)))?;
    let relative = entry["ome_tiff"].as_str().unwrap_or_default();
    Ok(d.store
        .data_dir()
        .join(SCANS_DIR)
        .join(r.id.as_str())
        .join(relative))
}

fn mosaic_error(e: lamina_mosaic::MosaicError) -> ApiError {
    let status = if matches!(e, lamina_mosaic::MosaicError::OutOfRange { .. }) {
        StatusCode::NOT_FOUND
    } else {
        StatusCode::INTERNAL_SERVER_ERROR
    };
    ApiError::new(status, e.code(), format!("{e}; {}", e.help()))
}

/// One level of a mosaic's pyramid.
#[derive(Debug, Serialize, ToSchema)]
pub struct PyramidLevelView {
    /// Width, px.
    pub width: u32,
    /// Height, px.
    pub height: u32,
    /// Tiles across.
    pub columns: u32,
    /// Tiles down.
    pub rows: u32,
}

/// A mosaic's pyramid, for a deep-zoom viewer.
#[derive(Debug, Serialize, ToSchema)]
pub struct PyramidView {
    /// The tile edge, px (tiles at the right and bottom edges are smaller).
    pub tile_px: u32,
    /// The levels, full resolution first, each half the one before.
    pub levels: Vec<PyramidLevelView>,
    /// mm of painting per full-resolution pixel, when the rig's scale is known.
    pub pixel_size_mm: Option<f64>,
    /// The sample values the PNG tiles map to black and white (the 0.5 and
    /// 99.5 percentiles of the smallest level).
    pub range: Option<[f32; 2]>,
}

/// The pyramid of mosaic `index`: its levels and tile size, to draw it
/// from `…/tiles/{level}/{col}/{row}.png`.
#[utoipa::path(get, path = "/api/v1/scans/{id}/mosaics/{index}/pyramid", tag = "scans",
    params(("id" = String, Path, pattern = "^[a-z0-9-]{1,64}$", description = "scan id"),
           ("index" = u32, Path, description = "the mosaic's index in `GET /scans/{id}/mosaics`")),
    responses((status = 200, body = PyramidView),
              (status = 404, description = "no such scan or mosaic", body = super::error::ErrorBody),
              (status = 409, description = "`job_not_done`", body = super::error::ErrorBody),
              (status = 500, description = "`mosaic_unreadable`", body = super::error::ErrorBody)))]
pub async fn pyramid(
    State(d): State<Arc<Daemon>>,
    Path((id, index)): Path<(String, String)>,
) -> Result<Json<PyramidView>, ApiError> {
    let index = plain_index(&index)?;
    let r = load_scan(&d, &id).await?;
    let path = mosaic_path(&d, &r, index)?;
    let pixel_size_mm = d.rig.mm_per_px;
    blocking(move || {
        let reader = lamina_mosaic::PyramidReader::open(&path).map_err(mosaic_error)?;
        Ok(Json(PyramidView {
            tile_px: reader.tile_px(),
            levels: reader
                .levels()
                .iter()
                .map(|l| PyramidLevelView {
                    width: l.width,
                    height: l.height,
                    columns: l.columns,
                    rows: l.rows,
                })
                .collect(),
            pixel_size_mm,
            range: reader.range(),
        }))
    })
    .await
}

fn plain_index(raw: &str) -> Result<usize, ApiError> {
    indexed_file(&format!("{raw}.x"))
        .map(|(i, _)| i)
        .ok_or_else(|| ApiError::not_found(format!("'{raw}' is not an index (0, 1, …)")))
}

/// One deep-zoom tile of mosaic `index`: 8-bit grayscale PNG over the
/// pyramid's `range`, read from the pyramidal OME-TIFF's level `level`.
#[utoipa::path(get, path = "/api/v1/scans/{id}/mosaics/{index}/tiles/{level}/{col}/{file}", tag = "scans",
    params(("id" = String, Path, pattern = "^[a-z0-9-]{1,64}$", description = "scan id"),
           ("index" = u32, Path, description = "the mosaic's index"),
           ("level" = u32, Path, description = "pyramid level, 0 = full resolution"),
           ("col" = u32, Path, description = "tile column"),
           ("file" = String, Path, pattern = "^(0|[1-9][0-9]{0,8})\\.png$", description = "`{row}.png`")),
    responses((status = 200, description = "the tile", content((super::openapi::FileBytes = "image/png"))),
              (status = 404, description = "no such scan, mosaic, level or tile", body = super::error::ErrorBody),
              (status = 409, description = "`job_not_done`", body = super::error::ErrorBody),
              (status = 500, description = "`mosaic_unreadable`", body = super::error::ErrorBody)))]
pub async fn pyramid_tile(
    State(d): State<Arc<Daemon>>,
    Path((id, index, level, col, file)): Path<(String, String, String, String, String)>,
) -> Result<Response, ApiError> {
    use axum::response::IntoResponse;
    let index = plain_index(&index)?;
    let level = plain_index(&level)?;
    let col = plain_index(&col)?;
    let row = match indexed_file(&file) {
        Some((row, "png")) => row,
        _ => {
            return Err(ApiError::not_found(format!("'{file}' is not <row>.png")));
        }
    };
    let (Ok(col), Ok(row)) = (u32::try_from(col), u32::try_from(row)) else {
        return Err(ApiError::not_found("no such tile"));
    };
    let r = load_scan(&d, &id).await?;
    let path = mosaic_path(&d, &r, index)?;
    let png = blocking(move || {
        lamina_mosaic::PyramidReader::open(&path)
            .and_then(|reader| reader.tile_png(level, col, row))
            .map_err(mosaic_error)
    })
    .await?;
    Ok((
        [
            (axum::http::header::CONTENT_TYPE, "image/png"),
            // A done scan's mosaic changes only if it is stitched again.
            (axum::http::header::CACHE_CONTROL, "private, max-age=300"),
        ],
        png,
    )
        .into_response())
}
