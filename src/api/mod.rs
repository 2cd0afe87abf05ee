//! The HTTP API under `/api/v1` (axum): captures (create, list, status,
//! cancel, events as SSE, raw frames, slices, depth profile), calibrations
//! (run, list), jobs of every kind (list, status, cancel, events), devices,
//! health, Prometheus metrics and the OpenAPI description.
//!
//! Handlers never touch devices and never block a tokio worker: store calls
//! run in `spawn_blocking`; captures and calibrations are jobs the rig
//! thread runs. Every error is JSON `{"error": code, "message": …}`
//! ([`error::ApiError`]), its status from [`error::status_for_code`].
//!
//! Auth: a bearer token is required on every mutating route, and on reads
//! when `auth_reads` is set.

mod console;
pub mod error;
mod event_schemas;
mod events;
mod load;
mod metrics;
mod openapi;
mod rig;
mod scans;
mod strict;

use std::str::FromStr;
use std::sync::Arc;

use axum::extract::{DefaultBodyLimit, Path, Query, Request, State};
use axum::http::{HeaderValue, StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, OpenApi, ToSchema};

use crate::daemon::{Daemon, Wake};
use crate::sequencer::plan::{CaptureRequest, SolveRequest};
use crate::store::{JobId, JobKind, JobRecord, JobState};
use error::{ApiError, ErrorBody};
use load::{blocking, indexed_file, load, load_job, location, send_file};
use openapi::{BearerAuth, ErrorCodes, FileBytes};
use strict::ApiJson;

/// The router.
pub fn router(daemon: Arc<Daemon>) -> Router {
    let metrics = Arc::new(metrics::Exporter::new(&daemon));
    let mutating = Router::new()
        .route("/api/v1/captures", post(create_capture))
        .route("/api/v1/captures/{id}/cancel", post(cancel_capture))
        .route("/api/v1/calibrations", post(run_calibration))
        .route("/api/v1/jobs/{id}/cancel", post(cancel_job))
        .route("/api/v1/scans", post(scans::create))
        .route("/api/v1/scans/{id}/cancel", post(scans::cancel))
        .route("/api/v1/scans/{id}/pause", post(scans::pause))
        .route("/api/v1/scans/{id}/resume", post(scans::resume))
        .route("/api/v1/stage/home", post(scans::home_stage))
        .route("/api/v1/projector/pattern", post(rig::show_pattern))
        .route_layer(middleware::from_fn_with_state(
            daemon.clone(),
            require_token,
        ));
    let mut reads = Router::new()
        .route("/api/v1/captures", get(list_captures))
        .route("/api/v1/captures/{id}", get(get_capture))
        .route("/api/v1/captures/{id}/events", get(events::stream))
        .route(
            "/api/v1/captures/{id}/frames/{pitch}/{phase}",
            get(get_frame),
        )
        .route("/api/v1/captures/{id}/slices/{file}", get(get_slice))
        .route(
            "/api/v1/captures/{id}/slices.ome.tiff",
            get(get_slice_stack),
        )
        .route("/api/v1/captures/{id}/manifest", get(get_manifest))
        .route(
            "/api/v1/captures/{id}/thickness.png",
            get(get_thickness_png),
        )
        .route(
            "/api/v1/captures/{id}/thickness.tiff",
            get(get_thickness_tiff),
        )
        .route(
            "/api/v1/captures/{id}/depth-profile",
            get(get_depth_profile),
        )
        .route("/api/v1/devices", get(devices))
        .route("/api/v1/camera/preview.png", get(rig::preview))
        .route("/api/v1/calibrations", get(list_calibrations))
        .route("/api/v1/jobs", get(list_jobs))
        .route("/api/v1/jobs/{id}", get(get_job))
        .route("/api/v1/jobs/{id}/events", get(events::stream_job))
        .route("/api/v1/scans", get(scans::list))
        .route("/api/v1/scans/{id}", get(scans::get))
        .route("/api/v1/scans/{id}/tiles", get(scans::tiles))
        .route("/api/v1/scans/{id}/events", get(events::stream_scan))
        .route("/api/v1/scans/{id}/mosaics", get(scans::mosaics))
        .route("/api/v1/scans/{id}/mosaics/{file}", get(scans::mosaic_file))
        .route(
            "/api/v1/scans/{id}/mosaics/{index}/pyramid",
            get(scans::pyramid),
        )
        .route(
            "/api/v1/scans/{id}/mosaics/{index}/tiles/{level}/{col}/{file}",
            get(scans::pyramid_tile),
        );
    if daemon.config.server.auth_reads {
        reads = reads.route_layer(middleware::from_fn_with_state(
            daemon.clone(),
            require_token,
        ));
    }
    let open = Router::new()
        .route("/api/v1/healthz", get(healthz))
        .route("/healthz", get(healthz))
        .route("/api/v1/openapi.json", get(openapi))
        .route(
            "/api/v1/session",
            get(console::state)
                .post(console::sign_in)
                .delete(console::sign_out),
        )
        .route("/", get(console::index))
        .route("/console/{file}", get(console::asset))
        .route("/api/v1/schemas/{name}", get(json_schema))
        .route(
            "/api/v1/metrics",
            get(
                move |State(d): State<Arc<Daemon>>, headers: axum::http::HeaderMap| {
                    let m = metrics.clone();
                    async move { m.render(d, &headers).await }
                },
            ),
        )
        .route(
            "/metrics",
            get(|| async { axum::response::Redirect::permanent("/api/v1/metrics") }),
        );
    let mut app = Router::new()
        .merge(mutating)
        .merge(reads)
        .merge(open)
        // Every route's path parameters are checked (valid UTF-8 once
        // percent-decoded) before its handler, so a bad one is a JSON 400
        // whatever extractor the handler uses.
        .route_layer(middleware::from_fn(check_path_params))
        .fallback(|| async { ApiError::not_found("no such route") })
        .method_not_allowed_fallback(|| async {
            ApiError::new(
                StatusCode::METHOD_NOT_ALLOWED,
                "method_not_allowed",
                "method not allowed on this route",
            )
        })
        .layer(DefaultBodyLimit::max(daemon.config.server.max_body_bytes))
        // Before any route reads a byte of the body.
        .layer(middleware::from_fn_with_state(
            daemon.clone(),
            refuse_oversized_body,
        ));
    if daemon.config.server.listen.ip().is_loopback() {
        // Outermost: a page a browser loaded from another name (DNS
        // rebinding) never reaches a route.
        app = app.layer(middleware::from_fn_with_state(
            daemon.clone(),
            require_local_host,
        ));
    }
    app.layer(tower_http::trace::TraceLayer::new_for_http())
        .with_state(daemon)
}

/// 400 `invalid_path` (JSON) for a path parameter that is not UTF-8 once
/// percent-decoded (`/captures/%FF`), before any handler's own extractor
/// could answer in plain text.
async fn check_path_params(
    params: Result<Path<Vec<(String, String)>>, axum::extract::rejection::PathRejection>,
    req: Request,
    next: Next,
) -> Response {
    use axum::extract::rejection::PathRejection;
    match params {
        Ok(_) | Err(PathRejection::MissingPathParams(_)) => next.run(req).await,
        Err(e) => ApiError::from(e).into_response(),
    }
}

/// 413 `body_too_large` for a request whose `Content-Length` is over
/// `[server] max_body_bytes`, at once: the body is never waited for (a
/// client that declares 10 MB and sends nothing is answered, not kept).
async fn refuse_oversized_body(State(d): State<Arc<Daemon>>, req: Request, next: Next) -> Response {
    let limit = d.config.server.max_body_bytes;
    let declared = req
        .headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.trim().parse::<u64>().ok());
    match declared {
        Some(n) if n > limit as u64 => {
            let mut r = ApiError::coded(
                "body_too_large",
                format!(
                    "the request body is declared as {n} bytes; [server] max_body_bytes is {limit}"
                ),
            )
            .into_response();
            // The body is left unread: the connection cannot carry another request.
            r.headers_mut()
                .insert(header::CONNECTION, HeaderValue::from_static("close"));
            r
        }
        _ => next.run(req).await,
    }
}

/// On a loopback listener, 421 `host_not_allowed` unless the request names
/// this machine: `localhost` (or a `*.localhost` name), a loopback address,
/// or one of `[server] allowed_hosts`. A browser page served from a name
/// that was re-pointed at 127.0.0.1 (DNS rebinding) sends its own name as
/// `Host`, so it cannot read the API. A request without `Host` (HTTP/1.0
/// tools; no browser) is let through.
async fn require_local_host(State(d): State<Arc<Daemon>>, req: Request, next: Next) -> Response {
    let allowed = &d.config.server.allowed_hosts;
    let header = req.headers().get(header::HOST).map(|v| v.to_str().ok());
    let authority = req.uri().authority().map(|a| a.as_str());
    let refused = match (header, authority) {
        (Some(None), _) => Some("(not ASCII)".to_string()),
        (Some(Some(h)), _) if !is_local_host(h, allowed) => Some(h.to_string()),
        (_, Some(a)) if !is_local_host(a, allowed) => Some(a.to_string()),
        _ => None,
    };
    let Some(host) = refused else {
        return next.run(req).await;
    };
    let host: String = host.chars().take(100).collect();
    ApiError::new(
        StatusCode::MISDIRECTED_REQUEST,
        "host_not_allowed",
        format!(
            "Host '{host}' is not this daemon's: on a loopback address it answers for localhost, 127.0.0.1 and [::1] only (add a reverse proxy's name to [server] allowed_hosts)"
        ),
    )
    .into_response()
}

/// Whether `authority` (`name[:port]`, `[v6]:port`) names the loopback
/// interface or one of `allowed` (case-insensitive).
fn is_local_host(authority: &str, allowed: &[String]) -> bool {
    let authority = authority.trim();
    let name = if let Some(rest) = authority.strip_prefix('[') {
        match rest.split_once(']') {
            Some((v6, port)) if port.is_empty() || port.strip_prefix(':').is_some() => v6,
            _ => return false,
        }
    } else {
        match authority.rsplit_once(':') {
            Some((name, port)) if port.bytes().all(|b| b.is_ascii_digit()) => name,
            Some(_) => return false,
            None => authority,
        }
    };
    let name = name.strip_suffix('.').unwrap_or(name);
    if name.is_empty() {
        return false;
    }
    if let Ok(ip) = name.parse::<std::net::IpAddr>() {
        return match ip {
            std::net::IpAddr::V6(v6) => {
                v6.is_loopback() || v6.to_ipv4_mapped().is_some_and(|v4| v4.is_loopback())
            }
            v4 => v4.is_loopback(),
        };
    }
    let lower = name.to_ascii_lowercase();
    lower == "localhost"
        || lower.ends_with(".localhost")
        || allowed.iter().any(|a| a.eq_ignore_ascii_case(&lower))
}

/// Who a request is, as [`require_token`] sees it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Credential {
    /// A bearer token equal to the daemon's.
    Bearer,
    /// A live console session cookie.
    Session,
    /// A bearer token that is not the daemon's.
    WrongToken,
    /// Neither.
    Missing,
}

/// The request's credential against the daemon's token and sessions.
fn credential(d: &Daemon, headers: &axum::http::HeaderMap, want: &str) -> Credential {
    use crate::session::constant_time_eq;
    // RFC 9110 §11.1: the scheme is case-insensitive (`bearer`, `BEARER`),
    // one or more spaces before the credentials.
    let bearer = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.trim_start().split_once(' '))
        .filter(|(scheme, _)| scheme.eq_ignore_ascii_case("bearer"))
        .map(|(_, token)| token);
    if let Some(t) = bearer {
        return if constant_time_eq(t.trim().as_bytes(), want.as_bytes()) {
            Credential::Bearer
        } else {
            Credential::WrongToken
        };
    }
    match console::session_of(headers) {
        Some(id) if d.sessions.is_live(id) => Credential::Session,
        _ => Credential::Missing,
    }
}

async fn require_token(State(d): State<Arc<Daemon>>, req: Request, next: Next) -> Response {
    let Some(want) = d.token.as_deref() else {
        return next.run(req).await;
    };
    let (code, message) = match credential(&d, req.headers(), want) {
        Credential::Bearer => return next.run(req).await,
        Credential::Session
            if req.method().is_safe() || crate::session::same_origin(req.headers()) =>
        {
            return next.run(req).await;
        }
        Credential::Session => {
            return ApiError::new(
                StatusCode::FORBIDDEN,
                "cross_origin",
                "a write with the console's session cookie must come from the console's own page (its Origin header must be this daemon's address)",
            )
            .into_response();
        }
        Credential::Missing => (
            "missing_token",
            "this route needs `Authorization: Bearer <token>` (the token is in the config, LAMINA_TOKEN, or <data_dir>/token), or the console's session cookie",
        ),
        Credential::WrongToken => ("wrong_token", "the bearer token is not the daemon's"),
    };
    let mut r = ApiError::new(StatusCode::UNAUTHORIZED, code, message).into_response();
    r.headers_mut()
        .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
    r
}

/// Progress of a capture.
#[derive(Debug, Serialize, ToSchema)]
pub struct ProgressView {
    /// Frames accepted so far.
    pub frames_done: u32,
    /// Frames in the plan.
    pub frames_total: u32,
    /// Current stage (`capture`, `ratio`, `select`, `model`…).
    pub stage: Option<String>,
    /// Work done in the stage.
    pub stage_done: u64,
    /// Work in the stage.
    pub stage_total: u64,
}

/// Where a capture's data can be fetched.
#[derive(Debug, Serialize, ToSchema)]
pub struct Links {
    /// This status.
    pub status: String,
    /// The SSE stream.
    pub events: String,
    /// Slices, once done (`.tiff` and `.png`).
    pub slices: Vec<String>,
    /// Every slice in one OME-TIFF stack, once done.
    pub stack: Option<String>,
    /// The depth profile, once done (when depths were selected).
    pub depth_profile: Option<String>,
    /// The thickness map (`.png` colour-mapped, `.tiff` exact), once done,
    /// when the solve computed it.
    pub thickness: Vec<String>,
    /// `manifest.json`, once the last frame is in.
    pub manifest: Option<String>,
}

/// A capture's status.
#[derive(Debug, Serialize, ToSchema)]
pub struct CaptureStatus {
    /// Capture id.
    pub id: String,
    /// `queued`, `running`, `solving`, `done`, `failed`, `cancelled` or `interrupted`.
    pub state: String,
    /// Operator's label.
    pub label: Option<String>,
    /// When it was requested (RFC 3339).
    pub created_at: String,
    /// When it started.
    pub started_at: Option<String>,
    /// When it ended.
    pub finished_at: Option<String>,
    /// Progress.
    pub progress: ProgressView,
    /// Why it failed; for a `done` capture whose directory was deleted
    /// outside lamina, `capture_deleted`.
    pub error: Option<ErrorBody>,
    /// Stack re-takes so far.
    pub retakes: u32,
    /// Attempts (runs) so far.
    pub attempts: u32,
    /// The request as accepted.
    #[schema(value_type = Object)]
    pub request: serde_json::Value,
    /// Result summary (depths, slice count, ZNCC against truth on the mock
    /// rig, and `selection`: whether the frames pin automatically selected
    /// depths, `{"well_determined": bool, "message": string|null}`).
    #[schema(value_type = Option<Object>)]
    pub result: Option<serde_json::Value>,
    /// Links.
    pub links: Links,
}

fn status_of(d: &Daemon, r: JobRecord) -> CaptureStatus {
    let id = r.id.to_string();
    let base = format!("/api/v1/captures/{id}");
    let mut result = None;
    let mut slices = Vec::new();
    let mut depth_profile = None;
    let mut thickness = Vec::new();
    let mut stack = None;
    let manifest = d
        .store
        .capture_dir(&r.id)
        .join(lamina_capture::MANIFEST_FILE)
        .exists()
        .then(|| format!("{base}/manifest"));
    let gone = deleted(d, &r);
    if r.state == JobState::Done && gone.is_none() {
        let results = d.store.capture_dir(&r.id).join("results");
        if let Ok(summary) = lamina_capture::read_summary(&results) {
            for i in 0..summary.slices.len() {
                slices.push(format!("{base}/slices/{i}.tiff"));
                slices.push(format!("{base}/slices/{i}.png"));
            }
            if summary.stack.is_some() {
                stack = Some(format!("{base}/slices.ome.tiff"));
            }
            result = Some(serde_json::json!({
                "depths": summary.depths,
                "truth_zncc": summary.truth_zncc,
                "seconds": summary.seconds,
                "values": summary.values,
                "mm_per_px": summary.mm_per_px,
                // Whether the frames pin the selected depths (issue 19); the
                // curves are in summary.json and depth_profile.svg.
                "selection": summary.selection.as_ref().map(|s| serde_json::json!({
                    "well_determined": s.well_determined,
                    "message": s.message,
                })),
            }));
        }
        if results.join("depth_profile.json").exists() {
            depth_profile = Some(format!("{base}/depth-profile"));
        }
        if results.join("thickness.tiff").exists() {
            thickness = vec![
                format!("{base}/thickness.png"),
                format!("{base}/thickness.tiff"),
            ];
        }
    }
    CaptureStatus {
        id,
        state: r.state.as_str().to_string(),
        label: r.label,
        created_at: r.created_at,
        started_at: r.started_at,
        finished_at: r.finished_at,
        progress: ProgressView {
            frames_done: r.progress.frames_done,
            frames_total: r.progress.frames_total,
            stage: r.progress.stage,
            stage_done: r.progress.stage_done,
            stage_total: r.progress.stage_total,
        },
        // A capture deleted behind the daemon's back says so (its state
        // stays what it ended in).
        error: gone
            .map(|e| ErrorBody {
                error: e.code,
                message: e.message,
            })
            .or(r.error.map(|e| ErrorBody {
                error: e.code,
                message: e.message,
            })),
        retakes: r.retakes,
        attempts: r.attempts,
        request: r.request,
        result,
        links: Links {
            status: base.clone(),
            events: format!("{base}/events"),
            slices,
            stack,
            depth_profile,
            thickness,
            manifest,
        },
    }
}

/// Answer of `POST /captures`.
#[derive(Debug, Serialize, ToSchema)]
pub struct Created {
    /// The new capture's id.
    pub id: String,
    /// `queued`.
    pub state: String,
    /// Status URL.
    pub status: String,
    /// Event stream URL.
    pub events: String,
}

/// Start a capture.
#[utoipa::path(post, path = "/api/v1/captures", request_body = CaptureRequest,
    responses((status = 202, description = "queued", body = Created,
               headers(("Location" = String, description = "the capture's status, `/api/v1/captures/{id}`"))),
              (status = 400, body = ErrorBody), (status = 401, body = ErrorBody),
              (status = 413, body = ErrorBody), (status = 415, body = ErrorBody), (status = 422, body = ErrorBody)),
    security(("bearer" = [])))]
async fn create_capture(
    State(d): State<Arc<Daemon>>,
    ApiJson(req): ApiJson<CaptureRequest>,
) -> Result<
    (
        StatusCode,
        [(header::HeaderName, HeaderValue); 1],
        Json<Created>,
    ),
    ApiError,
> {
    if d.shutting_down.load(std::sync::atomic::Ordering::SeqCst) {
        return Err(ApiError::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "shutting_down",
            "the daemon is shutting down; retry once it is back",
        ));
    }
    let settings = req
        .resolve(&d.config.capture, d.rig.resolution)
        .map_err(|e| {
            ApiError::new(
                StatusCode::UNPROCESSABLE_ENTITY,
                "invalid_request",
                format!("{}: {}", e.field, e.message),
            )
        })?;
    if let Err(f) = d.calibrations.for_capture(settings.allow_uncalibrated) {
        return Err(ApiError::coded(&f.code, f.message));
    }
    let request = serde_json::to_value(&req).map_err(|e| ApiError::internal(e.to_string()))?;
    let d2 = d.clone();
    let label = settings.label.clone();
    let rec = blocking(move || Ok(d2.store.create_job(label.as_deref(), &request)?)).await?;
    d.wake(Wake::Job);
    tracing::info!(job = %rec.id, frames = settings.frame_count(), "capture queued");
    let id = rec.id.to_string();
    Ok((
        StatusCode::ACCEPTED,
        location(&format!("/api/v1/captures/{id}")),
        Json(Created {
            status: format!("/api/v1/captures/{id}"),
            events: format!("/api/v1/captures/{id}/events"),
            id,
            state: rec.state.as_str().to_string(),
        }),
    ))
}

/// The calibration artefacts under the data directory, newest first.
#[derive(Debug, Serialize, ToSchema)]
pub struct CalibrationList {
    /// Whether captures on this rig need an alignment.
    pub alignment_required: bool,
    /// Whether one is current.
    pub alignment_current: bool,
    /// Each artefact (`calibration.json` less the fit's coefficients, plus
    /// `current`), or `{dir, usable: false, error}` for one that is corrupt
    /// or belongs to another rig.
    #[schema(value_type = Vec<Object>)]
    pub calibrations: Vec<serde_json::Value>,
}

/// List calibration artefacts.
#[utoipa::path(get, path = "/api/v1/calibrations", responses((status = 200, body = CalibrationList)))]
async fn list_calibrations(
    State(d): State<Arc<Daemon>>,
) -> Result<Json<CalibrationList>, ApiError> {
    let d2 = d.clone();
    let calibrations = blocking(move || Ok(d2.calibrations.list())).await?;
    Ok(Json(CalibrationList {
        alignment_required: d.calibrations.needs_alignment(),
        alignment_current: d.calibrations.has_alignment(),
        calibrations,
    }))
}

/// `?wait=` of `POST /calibrations`.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct CalibrationQuery {
    /// Wait for the calibration to end and answer with its artefact
    /// (default `true`); `false` answers 202 with the queued job at once.
    pub wait: Option<bool>,
}

/// Run a calibration on the rig: a job on the rig thread, queued behind
/// any capture. Waits for it and answers with the artefact (201), or with
/// `?wait=false` answers 202 with the job (cancel it with `POST
/// /api/v1/jobs/{id}/cancel`).
#[utoipa::path(post, path = "/api/v1/calibrations", request_body = crate::calibration::CalibrationRequest,
    params(CalibrationQuery),
    responses((status = 201, description = "the calibration's artefact, plus `job`", body = Object),
        (status = 202, description = "queued (`?wait=false`), or not done within `[server] calibration_wait_ms`: the job", body = Object,
         headers(("Location" = String, description = "the job's status, `/api/v1/jobs/{id}`"))),
        (status = 409, body = ErrorBody),
        (status = 422, body = ErrorBody), (status = 503, body = ErrorBody)),
    security(("bearer" = [])))]
async fn run_calibration(
    State(d): State<Arc<Daemon>>,
    q: Result<Query<CalibrationQuery>, axum::extract::rejection::QueryRejection>,
    ApiJson(req): ApiJson<crate::calibration::CalibrationRequest>,
) -> Result<Response, ApiError> {
    let Query(q) = q?;
    if d.shutting_down.load(std::sync::atomic::Ordering::SeqCst) {
        return Err(ApiError::coded(
            "shutting_down",
            "the daemon is shutting down; retry once it is back",
        ));
    }
    if let Some(n) = req.frames
        && !(1..=crate::calibration::MAX_FIELD_FRAMES).contains(&n)
    {
        return Err(ApiError::coded(
            "invalid_request",
            format!(
                "frames: {n} is out of range: a field calibration averages 1 to {} frames",
                crate::calibration::MAX_FIELD_FRAMES
            ),
        ));
    }
    let exposure = req.exposure_us.unwrap_or(d.config.capture.exposure_us);
    crate::sequencer::plan::check_exposure(exposure, d.config.capture.gain)
        .map_err(|e| ApiError::coded("invalid_request", format!("{}: {}", e.field, e.message)))?;
    let request = serde_json::to_value(&req).map_err(|e| ApiError::internal(e.to_string()))?;
    let d2 = d.clone();
    let label = format!("calibrate {}", req.kind.as_str());
    let rec = blocking(move || {
        Ok(d2
            .store
            .create_job_of(JobKind::Calibration, Some(&label), &request)?)
    })
    .await?;
    d.wake(Wake::Job);
    tracing::info!(job = %rec.id, kind = req.kind.as_str(), "calibration queued");
    if q.wait == Some(false) {
        let location = location(&format!("/api/v1/jobs/{}", rec.id));
        return Ok((StatusCode::ACCEPTED, location, Json(job_json(&rec))).into_response());
    }
    let limit = std::time::Duration::from_millis(d.config.server.calibration_wait_ms);
    let rec = match tokio::time::timeout(limit, wait_until_final(&d, &rec.id)).await {
        Ok(rec) => rec?,
        Err(_) => {
            // Still queued or running: the job to follow, as `?wait=false`.
            let d2 = d.clone();
            let id = rec.id.clone();
            let now = blocking(move || Ok(d2.store.get(&id)?.unwrap_or(rec))).await?;
            let location = location(&format!("/api/v1/jobs/{}", now.id));
            return Ok((StatusCode::ACCEPTED, location, Json(job_json(&now))).into_response());
        }
    };
    match (rec.state, &rec.result, &rec.error) {
        (JobState::Done, Some(result), _) => {
            let mut v = result.clone();
            v["job"] = rec.id.to_string().into();
            Ok((StatusCode::CREATED, Json(v)).into_response())
        }
        (_, _, Some(e)) => Err(ApiError::from(e)),
        (state, _, None) => Err(ApiError::coded(
            "job_cancelled",
            format!("calibration job {} is {}", rec.id, state.as_str()),
        )),
    }
}

/// Waits until job `id` is final (done, failed, cancelled, interrupted).
async fn wait_until_final(d: &Arc<Daemon>, id: &JobId) -> Result<JobRecord, ApiError> {
    let mut changes = d.store.subscribe();
    loop {
        let d2 = d.clone();
        let id2 = id.clone();
        let rec = blocking(move || {
            d2.store
                .get(&id2)?
                .ok_or_else(|| ApiError::not_found(format!("no job '{id2}'")))
        })
        .await?;
        if rec.state.is_terminal() || rec.state == JobState::Interrupted {
            return Ok(rec);
        }
        // Until this job's next state change (a lagged receiver re-reads;
        // the timeout only bounds what a lag could hide).
        let wait = async {
            loop {
                match changes.recv().await {
                    Ok(e) if e.job == *id && e.kind == "state" => break,
                    Ok(_) => {}
                    Err(_) => break,
                }
            }
        };
        let _ = tokio::time::timeout(std::time::Duration::from_secs(5), wait).await;
    }
}

/// A job as the `/jobs` routes show it.
fn job_json(r: &JobRecord) -> serde_json::Value {
    let mut v = serde_json::to_value(r).unwrap_or_default();
    let id = r.id.to_string();
    v["links"] = match r.kind {
        JobKind::Capture => serde_json::json!({
            "status": format!("/api/v1/captures/{id}"),
            "events": format!("/api/v1/captures/{id}/events"),
            "cancel": format!("/api/v1/jobs/{id}/cancel"),
        }),
        JobKind::Calibration | JobKind::Scan => serde_json::json!({
            "status": format!("/api/v1/jobs/{id}"),
            "events": format!("/api/v1/jobs/{id}/events"),
            "cancel": format!("/api/v1/jobs/{id}/cancel"),
        }),
    };
    v
}

/// `GET /jobs`: the query of `GET /captures` plus `kind`.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct JobListQuery {
    /// Skip this many (newest first). Default 0.
    #[serde(default)]
    #[param(minimum = 0, maximum = 9_223_372_036_854_775_807_u64)]
    pub offset: u64,
    /// At most this many, 1 to 500. Default 50.
    #[param(minimum = 1, maximum = 500)]
    pub limit: Option<u64>,
    /// Only this state.
    #[param(value_type = Option<JobState>)]
    pub state: Option<String>,
    /// Only this kind.
    #[param(value_type = Option<JobKind>)]
    pub kind: Option<String>,
}

/// List the rig's jobs of every kind (captures, calibrations), newest first.
#[utoipa::path(get, path = "/api/v1/jobs", params(JobListQuery),
    responses((status = 200, body = Object), (status = 400, body = ErrorBody)))]
async fn list_jobs(
    State(d): State<Arc<Daemon>>,
    q: Result<Query<JobListQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Json<serde_json::Value>, ApiError> {
    let Query(q) = q?;
    let limit = q.limit.unwrap_or(50);
    if !(1..=500).contains(&limit) {
        return Err(ApiError::coded("invalid_query", "limit must be 1 to 500"));
    }
    check_offset(q.offset)?;
    let state = match &q.state {
        Some(s) => Some(
            JobState::from_str(s)
                .map_err(|_| ApiError::coded("invalid_query", format!("unknown state '{s}'")))?,
        ),
        None => None,
    };
    let kind = match &q.kind {
        Some(k) => Some(
            JobKind::from_str(k).map_err(|e| ApiError::coded("invalid_query", e.to_string()))?,
        ),
        None => None,
    };
    let offset = q.offset;
    let d2 = d.clone();
    let (jobs, total) = blocking(move || Ok(d2.store.list_of(offset, limit, state, kind)?)).await?;
    Ok(Json(serde_json::json!({
        "jobs": jobs.iter().map(job_json).collect::<Vec<_>>(),
        "total": total,
        "offset": offset,
        "limit": limit,
    })))
}

/// One job of any kind: state, progress, error, result.
#[utoipa::path(get, path = "/api/v1/jobs/{id}", params(("id" = String, Path, pattern = "^[a-z0-9-]{1,64}$", description = "job id")),
    responses((status = 200, body = Object), (status = 400, body = ErrorBody), (status = 404, body = ErrorBody)))]
async fn get_job(
    State(d): State<Arc<Daemon>>,
    Path(id): Path<String>,
) -> Result<Json<serde_json::Value>, ApiError> {
    let r = load_job(&d, &id).await?;
    Ok(Json(job_json(&r)))
}

/// Cancel a queued or running job of any kind. A running job stops within
/// a frame; it ends `cancelled`.
#[utoipa::path(post, path = "/api/v1/jobs/{id}/cancel", params(("id" = String, Path, pattern = "^[a-z0-9-]{1,64}$", description = "job id")),
    responses((status = 200, body = Object), (status = 202, body = Object), (status = 404, body = ErrorBody), (status = 409, body = ErrorBody)),
    security(("bearer" = [])))]
async fn cancel_job(
    State(d): State<Arc<Daemon>>,
    Path(id): Path<String>,
) -> Result<(StatusCode, Json<serde_json::Value>), ApiError> {
    let r = load_job(&d, &id).await?;
    let (code, r) = cancel(&d, r).await?;
    Ok((code, Json(job_json(&r))))
}

/// Cancels job `r`: a queued one at once (200), a running one by its flag
/// (202; it stops within a frame).
async fn cancel(d: &Arc<Daemon>, r: JobRecord) -> Result<(StatusCode, JobRecord), ApiError> {
    match r.state {
        JobState::Queued => {
            // Only from `queued`, in one transaction: if the rig thread took
            // the job meanwhile it is cancelled by its flag like a running
            // one (never marked `cancelled` while it goes on).
            let d2 = d.clone();
            let id = r.id.clone();
            let taken = blocking(move || {
                Ok(d2.transition_from(&id, JobState::Queued, JobState::Cancelled))
            })
            .await?;
            match taken {
                Ok(r) => Ok((StatusCode::OK, r)),
                Err(crate::store::StoreError::InvalidTransition {
                    from: JobState::Running | JobState::Solving,
                    ..
                }) => {
                    d.request_cancel(&r.id);
                    let r = load_job(d, r.id.as_str()).await?;
                    Ok((StatusCode::ACCEPTED, r))
                }
                Err(e) => Err(e.into()),
            }
        }
        JobState::Running | JobState::Solving => {
            d.request_cancel(&r.id);
            Ok((StatusCode::ACCEPTED, r))
        }
        s => Err(ApiError::coded(
            "job_not_cancellable",
            format!("job {} is {} already", r.id, s.as_str()),
        )),
    }
}

/// `offset` as the job index counts: 0 to 2^63 − 1.
fn check_offset(offset: u64) -> Result<(), ApiError> {
    if offset > i64::MAX as u64 {
        return Err(ApiError::coded(
            "invalid_query",
            format!("offset must be 0 to {}", i64::MAX),
        ));
    }
    Ok(())
}

/// Paging of `GET /captures`.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct ListQuery {
    /// Skip this many (newest first). Default 0.
    #[serde(default)]
    #[param(minimum = 0, maximum = 9_223_372_036_854_775_807_u64)]
    pub offset: u64,
    /// At most this many, 1 to 500. Default 50.
    #[param(minimum = 1, maximum = 500)]
    pub limit: Option<u64>,
    /// Only this state.
    #[param(value_type = Option<JobState>)]
    pub state: Option<String>,
}

/// A page of captures.
#[derive(Debug, Serialize, ToSchema)]
pub struct CaptureList {
    /// Captures on this page, newest first.
    pub captures: Vec<CaptureStatus>,
    /// Captures in all (matching the filter).
    pub total: u64,
    /// The offset of this page.
    pub offset: u64,
    /// The page size.
    pub limit: u64,
}

/// List captures, newest first.
#[utoipa::path(get, path = "/api/v1/captures", params(ListQuery),
    responses((status = 200, body = CaptureList), (status = 400, body = ErrorBody)))]
async fn list_captures(
    State(d): State<Arc<Daemon>>,
    q: Result<Query<ListQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Json<CaptureList>, ApiError> {
    let Query(q) = q?;
    let limit = q.limit.unwrap_or(50);
    if !(1..=500).contains(&limit) {
        return Err(ApiError::new(
            StatusCode::BAD_REQUEST,
            "invalid_query",
            "limit must be 1 to 500",
        ));
    }
    check_offset(q.offset)?;
    let state = match &q.state {
        Some(s) => Some(JobState::from_str(s).map_err(|_| {
            ApiError::new(
                StatusCode::BAD_REQUEST,
                "invalid_query",
                format!("unknown state '{s}'"),
            )
        })?),
        None => None,
    };
    let offset = q.offset;
    let d2 = d.clone();
    // Statuses read each done capture's summary.json: off the async workers.
    let (captures, total) = blocking(move || {
        let (records, total) = d2
            .store
            .list_of(offset, limit, state, Some(JobKind::Capture))?;
        Ok((
            records.into_iter().map(|r| status_of(&d2, r)).collect(),
            total,
        ))
    })
    .await?;
    Ok(Json(CaptureList {
        captures,
        total,
        offset,
        limit,
    }))
}

/// A capture's state, progress, error and result links.
#[utoipa::path(get, path = "/api/v1/captures/{id}", params(("id" = String, Path, pattern = "^[a-z0-9-]{1,64}$", description = "capture id")),
    responses((status = 200, body = CaptureStatus), (status = 400, body = ErrorBody), (status = 404, body = ErrorBody)))]
async fn get_capture(
    State(d): State<Arc<Daemon>>,
    Path(id): Path<String>,
) -> Result<Json<CaptureStatus>, ApiError> {
    let r = load(&d, &id).await?;
    Ok(Json(status(&d, r).await?))
}

/// [`status_of`] on a blocking thread (it reads the result summary).
async fn status(d: &Arc<Daemon>, r: JobRecord) -> Result<CaptureStatus, ApiError> {
    let d = d.clone();
    blocking(move || Ok(status_of(&d, r))).await
}

/// Cancel a queued or running capture.
#[utoipa::path(post, path = "/api/v1/captures/{id}/cancel", params(("id" = String, Path, pattern = "^[a-z0-9-]{1,64}$", description = "capture id")),
    responses((status = 200, description = "cancelled at once (it was queued)", body = CaptureStatus),
              (status = 202, description = "the rig thread stops it at the next frame", body = CaptureStatus),
              (status = 404, body = ErrorBody), (status = 409, body = ErrorBody)),
    security(("bearer" = [])))]
async fn cancel_capture(
    State(d): State<Arc<Daemon>>,
    Path(id): Path<String>,
) -> Result<(StatusCode, Json<CaptureStatus>), ApiError> {
    let r = load(&d, &id).await?;
    let (code, r) = cancel(&d, r).await?;
    Ok((code, Json(status(&d, r).await?)))
}

/// 409 unless the capture is done (its results exist only then).
/// 410 `capture_deleted` for a finished capture whose directory is gone
/// (removed or moved behind the daemon's back): its record says `done`,
/// but nothing of it can be served.
fn deleted(d: &Daemon, r: &JobRecord) -> Option<ApiError> {
    let dir = d.store.capture_dir(&r.id);
    (r.state == JobState::Done && !dir.join(lamina_capture::MANIFEST_FILE).exists()).then(|| {
        ApiError::coded(
            "capture_deleted",
            format!(
                "capture {} is done but {} is gone (deleted or moved outside lamina); its record is kept, its frames and slices are not",
                r.id,
                dir.display()
            ),
        )
    })
}

fn require_done(d: &Daemon, r: &JobRecord, what: &str) -> Result<(), ApiError> {
    if let Some(e) = deleted(d, r) {
        return Err(e);
    }
    if r.state == JobState::Done {
        return Ok(());
    }
    Err(ApiError::new(
        StatusCode::CONFLICT,
        "job_not_done",
        format!(
            "capture {} is {}; {what} once it is done",
            r.id,
            r.state.as_str()
        ),
    ))
}

/// One raw frame (16-bit TIFF, exactly as the camera gave it) by pitch and
/// phase number (0-based, in acquisition order), looked up in the manifest.
#[utoipa::path(get, path = "/api/v1/captures/{id}/frames/{pitch}/{phase}",
    params(("id" = String, Path, pattern = "^[a-z0-9-]{1,64}$", description = "capture id"), ("pitch" = u32, Path, description = "pitch, px"), ("phase" = u32, Path, description = "phase, 0-based")),
    responses((status = 200, description = "the raw frame, 16-bit TIFF", content_type = "image/tiff", body = FileBytes),
              (status = 404, description = "no such capture, or no frame at that pitch and phase", body = ErrorBody),
              (status = 409, description = "`job_not_done`: the manifest is not written yet", body = ErrorBody),
              (status = 410, description = "`capture_deleted`", body = ErrorBody)))]
async fn get_frame(
    State(d): State<Arc<Daemon>>,
    p: Result<Path<(String, u32, u32)>, axum::extract::rejection::PathRejection>,
    headers: axum::http::HeaderMap,
) -> Result<Response, ApiError> {
    let Path((id, pitch, phase)) = p?;
    let r = load(&d, &id).await?;
    if let Some(e) = deleted(&d, &r) {
        return Err(e);
    }
    let dir = d.store.capture_dir(&r.id);
    // The manifest is the record of what was taken: the frame is its
    // `phase`-th pattern frame of `pitch`, in acquisition order.
    let path = blocking(move || {
        let capture = lamina_capture::CaptureDir::open(&dir).map_err(|e| {
            if r.state.is_terminal() {
                ApiError::not_found(format!("capture {} has no frames: {e}", r.id))
            } else {
                ApiError::coded(
                    "job_not_done",
                    format!(
                        "capture {} is {}; its frames are listed once its manifest is written",
                        r.id,
                        r.state.as_str()
                    ),
                )
            }
        })?;
        let of_pitch: Vec<&lamina_capture::FrameEntry> = capture
            .manifest
            .frames
            .iter()
            .filter(|f| f.kind == lamina_capture::FrameKind::Pattern && f.pitch_px == pitch)
            .collect();
        match of_pitch.get(phase as usize) {
            Some(f) => Ok(capture.path_of(&f.file)),
            None => Err(ApiError::not_found(format!(
                "capture {} has no frame at pitch {pitch}, phase {phase} ({} phases at that pitch)",
                r.id,
                of_pitch.len()
            ))),
        }
    })
    .await?;
    send_file(path, "image/tiff", &headers).await
}

/// One recovered slice, `{i}.tiff` (32-bit float) or `{i}.png` (8-bit preview).
#[utoipa::path(get, path = "/api/v1/captures/{id}/slices/{file}",
    params(("id" = String, Path, pattern = "^[a-z0-9-]{1,64}$", description = "capture id"), ("file" = String, Path, pattern = "^(0|[1-9][0-9]{0,8})\\.(tiff|png)$", description = "`0.tiff`, `0.png`, …: the slice's index in depth order, then its format")),
    responses((status = 200, description = "the slice: 32-bit float TIFF, or an 8-bit PNG preview",
               content((FileBytes = "image/tiff"), (FileBytes = "image/png"))),
              (status = 404, description = "no such capture or slice", body = ErrorBody),
              (status = 409, description = "`job_not_done`", body = ErrorBody),
              (status = 410, description = "`capture_deleted`", body = ErrorBody)))]
async fn get_slice(
    State(d): State<Arc<Daemon>>,
    Path((id, file)): Path<(String, String)>,
    headers: axum::http::HeaderMap,
) -> Result<Response, ApiError> {
    let r = load(&d, &id).await?;
    let (index, ext) = indexed_file(&file).ok_or_else(|| {
        ApiError::not_found(format!("'{file}' is not <index>.tiff or <index>.png"))
    })?;
    let ct = match ext {
        "tiff" => "image/tiff",
        "png" => "image/png",
        _ => {
            return Err(ApiError::not_found(format!(
                "'{file}' is not <index>.tiff or <index>.png"
            )));
        }
    };
    send_result(&d, &r, &format!("slice_{index}.{ext}"), ct, &headers).await
}

/// The capture's `manifest.json` (format `lamina.capture/2`, its JSON
/// Schema at `/api/v1/schemas/manifest.schema.json`): every resolved
/// setting, the devices, the calibration artefacts, each frame's counter
/// and timestamps, the software. Written last, once the last frame is in.
#[utoipa::path(get, path = "/api/v1/captures/{id}/manifest",
    params(("id" = String, Path, pattern = "^[a-z0-9-]{1,64}$", description = "capture id")),
    responses((status = 200, description = "the manifest", content_type = "application/json", body = Object),
              (status = 404, description = "no such capture", body = ErrorBody),
              (status = 409, description = "`job_not_done`: the capture is queued or taking its frames, or ended before its last frame", body = ErrorBody),
              (status = 410, description = "`capture_deleted`", body = ErrorBody)))]
async fn get_manifest(
    State(d): State<Arc<Daemon>>,
    Path(id): Path<String>,
    headers: axum::http::HeaderMap,
) -> Result<Response, ApiError> {
    let r = load(&d, &id).await?;
    if let Some(e) = deleted(&d, &r) {
        return Err(e);
    }
    let path = d
        .store
        .capture_dir(&r.id)
        .join(lamina_capture::MANIFEST_FILE);
    if !tokio::fs::try_exists(&path).await.unwrap_or(false) {
        let message = format!(
            "capture {} has no manifest: it is written once the last frame is in (the capture is {})",
            r.id,
            r.state.as_str()
        );
        // Not yet, or never (a capture cancelled or failed before its last
        // frame): the capture exists, its manifest does not.
        return Err(ApiError::coded("job_not_done", message));
    }
    send_file(path, "application/json", &headers).await
}

/// The relative thickness map as a colour-mapped PNG (viridis, with a
/// colour bar), when the capture's solve asked for it (`"thickness": true`).
#[utoipa::path(get, path = "/api/v1/captures/{id}/thickness.png",
    params(("id" = String, Path, pattern = "^[a-z0-9-]{1,64}$", description = "capture id")),
    responses((status = 200, description = "the thickness map", content_type = "image/png", body = FileBytes),
              (status = 404, description = "no such capture, or its solve did not compute the thickness map", body = ErrorBody),
              (status = 409, description = "`job_not_done`", body = ErrorBody),
              (status = 410, description = "`capture_deleted`", body = ErrorBody)))]
async fn get_thickness_png(
    State(d): State<Arc<Daemon>>,
    Path(id): Path<String>,
    headers: axum::http::HeaderMap,
) -> Result<Response, ApiError> {
    let r = load(&d, &id).await?;
    send_thickness(&d, &r, "thickness.png", "image/png", &headers).await
}

/// A thickness file of a done capture, or 404 saying how to get one.
async fn send_thickness(
    d: &Daemon,
    r: &JobRecord,
    file: &str,
    content_type: &'static str,
    headers: &axum::http::HeaderMap,
) -> Result<Response, ApiError> {
    let path = d.store.capture_dir(&r.id).join("results").join(file);
    if r.state == JobState::Done
        && deleted(d, r).is_none()
        && !tokio::fs::try_exists(&path).await.unwrap_or(false)
    {
        return Err(ApiError::not_found(format!(
            "capture {} has no thickness map: its solve did not ask for one (\"solve\": {{\"thickness\": true}})",
            r.id
        )));
    }
    send_result(d, r, file, content_type, headers).await
}

/// The relative thickness map as a 32-bit float TIFF (exact values), when
/// the capture's solve asked for it.
#[utoipa::path(get, path = "/api/v1/captures/{id}/thickness.tiff",
    params(("id" = String, Path, pattern = "^[a-z0-9-]{1,64}$", description = "capture id")),
    responses((status = 200, description = "the thickness map", content_type = "image/tiff", body = FileBytes),
              (status = 404, description = "no such capture, or its solve did not compute the thickness map", body = ErrorBody),
              (status = 409, description = "`job_not_done`", body = ErrorBody),
              (status = 410, description = "`capture_deleted`", body = ErrorBody)))]
async fn get_thickness_tiff(
    State(d): State<Arc<Daemon>>,
    Path(id): Path<String>,
    headers: axum::http::HeaderMap,
) -> Result<Response, ApiError> {
    let r = load(&d, &id).await?;
    send_thickness(&d, &r, "thickness.tiff", "image/tiff", &headers).await
}

/// Every slice of a capture in one OME-TIFF stack (`slices.ome.tiff`):
/// float32 planes in depth order with each plane's optical depth, the
/// capture id, the software and the physical pixel size when known, and
/// ImageJ's description of the z-stack.
#[utoipa::path(get, path = "/api/v1/captures/{id}/slices.ome.tiff",
    params(("id" = String, Path, pattern = "^[a-z0-9-]{1,64}$", description = "capture id")),
    responses((status = 200, description = "the OME-TIFF stack", content_type = "image/tiff", body = FileBytes),
              (status = 404, description = "no such capture, or results written before stacks existed", body = ErrorBody),
              (status = 409, description = "`job_not_done`", body = ErrorBody),
              (status = 410, description = "`capture_deleted`", body = ErrorBody)))]
async fn get_slice_stack(
    State(d): State<Arc<Daemon>>,
    Path(id): Path<String>,
    headers: axum::http::HeaderMap,
) -> Result<Response, ApiError> {
    let r = load(&d, &id).await?;
    send_result(
        &d,
        &r,
        lamina_capture::SLICE_STACK_FILE,
        "image/tiff",
        &headers,
    )
    .await
}

/// The depth profile (`depth_profile.json`: candidates, score, selected depths).
#[utoipa::path(get, path = "/api/v1/captures/{id}/depth-profile", params(("id" = String, Path, pattern = "^[a-z0-9-]{1,64}$", description = "capture id")),
    responses((status = 200, content_type = "application/json", body = Object), (status = 404, body = ErrorBody), (status = 409, body = ErrorBody),
              (status = 410, description = "`capture_deleted`", body = ErrorBody)))]
async fn get_depth_profile(
    State(d): State<Arc<Daemon>>,
    Path(id): Path<String>,
    headers: axum::http::HeaderMap,
) -> Result<Response, ApiError> {
    let r = load(&d, &id).await?;
    send_result(&d, &r, "depth_profile.json", "application/json", &headers).await
}

/// Sends `results/<file>` of capture `r` once it is done (`job_not_done`
/// before; `capture_deleted` when its directory is gone).
async fn send_result(
    d: &Daemon,
    r: &JobRecord,
    file: &str,
    content_type: &'static str,
    headers: &axum::http::HeaderMap,
) -> Result<Response, ApiError> {
    require_done(d, r, &format!("its {file} exists"))?;
    let path = d.store.capture_dir(&r.id).join("results").join(file);
    send_file(path, content_type, headers).await
}

/// One device of the rig.
#[derive(Debug, Serialize, ToSchema)]
pub struct DeviceView {
    /// `projector`, `camera`, …
    pub role: String,
    /// Backend.
    pub backend: String,
    /// Id.
    pub id: String,
    /// Vendor.
    pub vendor: Option<String>,
    /// Model.
    pub model: Option<String>,
    /// Serial number.
    pub serial: Option<String>,
    /// The capture holding it, if any.
    pub leased_by: Option<String>,
}

/// The rig's devices.
#[derive(Debug, Serialize, ToSchema)]
pub struct DeviceList {
    /// `mock` or `real`.
    pub rig: String,
    /// Projector grid, px.
    pub resolution: [u32; 2],
    /// Devices.
    pub devices: Vec<DeviceView>,
    /// What every compiled-in backend sees now, and what it cannot open and
    /// why (one entry per role and backend, as `lamina devices` prints).
    #[schema(value_type = Vec<Object>)]
    pub discovered: Vec<lamina_drivers::Discovery>,
}

/// The rig's devices and who holds them.
#[utoipa::path(get, path = "/api/v1/devices", responses((status = 200, body = DeviceList)))]
async fn devices(State(d): State<Arc<Daemon>>) -> Result<Json<DeviceList>, ApiError> {
    use lamina_drivers::DeviceRole;
    let holder = |role: DeviceRole| match role {
        DeviceRole::Projector => d.rig.projector.holder(),
        DeviceRole::Camera => d.rig.camera.holder(),
        DeviceRole::Trigger => d.rig.trigger.as_ref().and_then(|s| s.holder()),
        DeviceRole::Stage => d.rig.stage.as_ref().and_then(|s| s.holder()),
        DeviceRole::Reference => d.rig.reference.as_ref().and_then(|s| s.holder()),
    };
    // Discovery may scan a network or a bus: off the async workers, bounded.
    let discovered = tokio::time::timeout(
        DISCOVERY_TIMEOUT,
        tokio::task::spawn_blocking(|| crate::devices::Backends::built_in().discover()),
    )
    .await
    .map_err(|_| {
        ApiError::new(
            StatusCode::GATEWAY_TIMEOUT,
            "discovery_timeout",
            format!("device discovery took longer than {DISCOVERY_TIMEOUT:?}"),
        )
    })?
    .map_err(|e| ApiError::internal(format!("device discovery panicked: {e}")))?;
    Ok(Json(DeviceList {
        rig: d.rig.kind.to_string(),
        resolution: [d.rig.resolution.0, d.rig.resolution.1],
        devices: d
            .rig
            .devices
            .iter()
            .map(|i| DeviceView {
                role: i.role.as_str().to_string(),
                backend: i.backend.clone(),
                id: i.id.clone(),
                vendor: i.vendor.clone(),
                model: i.model.clone(),
                serial: i.serial.clone(),
                leased_by: holder(i.role),
            })
            .collect(),
        discovered,
    }))
}

/// How long `GET /api/v1/devices` waits for the backends' discovery.
const DISCOVERY_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(15);

/// Health.
#[derive(Debug, Serialize, ToSchema)]
pub struct Health {
    /// `ok` or `degraded`.
    pub status: String,
    /// Whether the sequencer thread showed life in the last 30 s.
    pub sequencer_alive: bool,
    /// What keeps the daemon from working, when something does (the job
    /// index cannot be written, the data directory's free space is under
    /// `[store] reserve_mb`, …): the status is then `degraded`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub problem: Option<String>,
    /// Software version.
    pub version: String,
}

/// Liveness of the daemon and its sequencer.
#[utoipa::path(get, path = "/api/v1/healthz", responses((status = 200, body = Health), (status = 503, body = Health)))]
async fn healthz(State(d): State<Arc<Daemon>>) -> (StatusCode, Json<Health>) {
    let alive = d.heartbeat.age() < std::time::Duration::from_secs(30);
    let d2 = d.clone();
    let problem = blocking(move || Ok(d2.current_problem()))
        .await
        .unwrap_or_else(|e| Some(e.message));
    let ok = alive && problem.is_none();
    (
        if ok {
            StatusCode::OK
        } else {
            StatusCode::SERVICE_UNAVAILABLE
        },
        Json(Health {
            status: if ok { "ok" } else { "degraded" }.into(),
            sequencer_alive: alive,
            problem,
            version: env!("CARGO_PKG_VERSION").into(),
        }),
    )
}

#[derive(OpenApi)]
#[openapi(
    info(title = "lamina", description = "Multi-frequency illumination capture daemon: captures, calibrations, scans and their results. Every error is JSON `{\"error\": code, \"message\": …}`; the codes are listed under `ErrorBody`."),
    paths(create_capture, list_captures, get_capture, cancel_capture,
          events::stream, get_frame, get_slice, get_slice_stack, get_thickness_png, get_thickness_tiff, get_manifest, get_depth_profile,
          devices, healthz, json_schema, list_calibrations, run_calibration,
          list_jobs, get_job, cancel_job, events::stream_job,
          scans::create, scans::list, scans::get, scans::tiles, scans::cancel, scans::mosaics,
          scans::mosaic_file, scans::home_stage, scans::pause, scans::resume, events::stream_scan,
          console::state, console::sign_in, console::sign_out, scans::pyramid, scans::pyramid_tile, rig::preview, rig::show_pattern),
    components(schemas(rig::TestPattern, scans::PyramidView, scans::PyramidLevelView, console::SessionState, console::SignIn, CaptureRequest, SolveRequest, Created, CaptureStatus,
                       CaptureList, ProgressView, Links, ErrorBody,
                       DeviceList, DeviceView, Health, CalibrationList,
                       crate::calibration::CalibrationRequest, crate::scan::plan::ScanRequest, crate::scan::plan::Region, scans::ScanStatus, scans::ScanCreated,
                       crate::store::TileRecord, crate::store::TileState, crate::scan::mosaic::MosaicFile, scans::StageHomed, JobState, JobKind,
                       FileBytes, event_schemas::JobErrorData, event_schemas::StateEventData,
                       event_schemas::FrameEventData, event_schemas::RetakeEventData,
                       event_schemas::SolveEventData, event_schemas::ResultEventData,
                       event_schemas::CalibrationFrameEventData, event_schemas::TileEventData,
                       event_schemas::ScanProgressEventData, event_schemas::TileSelectionEventData,
                       event_schemas::DepthsEventData, event_schemas::MediumEventData, event_schemas::SolvedAgainEventData,
                       event_schemas::ReturnCheckEventData, event_schemas::StageEventData,
                       event_schemas::ShutdownEventData)),
    modifiers(&BearerAuth, &ErrorCodes)
)]
struct ApiDoc;

/// The OpenAPI description (reads marked as needing the token when
/// `auth_reads` is set).
pub fn openapi_doc(auth_reads: bool) -> utoipa::openapi::OpenApi {
    let mut doc = ApiDoc::openapi();
    openapi::CommonResponses { auth_reads }.apply(&mut doc);
    doc
}

/// The JSON Schema (draft 2020-12) of a file of the capture directory:
/// `manifest.schema.json` (`manifest.json`) or `summary.schema.json`
/// (`results/summary.json`), generated from the types lamina writes them
/// with; the same files are in the repository under `capture/schemas/`.
#[utoipa::path(get, path = "/api/v1/schemas/{name}",
    params(("name" = String, Path, pattern = "^(manifest|summary)\\.schema\\.json$", description = "`manifest.schema.json` or `summary.schema.json`")),
    responses((status = 200, description = "the JSON Schema", content_type = "application/schema+json", body = Object),
              (status = 404, description = "no such schema", body = ErrorBody)))]
async fn json_schema(Path(name): Path<String>) -> Result<Response, ApiError> {
    let schema = lamina_capture::published_schemas()
        .into_iter()
        .find(|(n, _)| *n == name)
        .map(|(_, s)| s)
        .ok_or_else(|| {
            ApiError::not_found(format!(
                "no schema '{name}': manifest.schema.json or summary.schema.json"
            ))
        })?;
    Ok((
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/schema+json"),
        )],
        schema.to_string(),
    )
        .into_response())
}

/// The document this daemon serves: [`openapi_doc`] with its request
/// limits ([`openapi::constrain_requests`]) for this rig and config.
pub fn served_openapi(d: &Daemon) -> serde_json::Value {
    let mut doc = serde_json::to_value(openapi_doc(d.config.server.auth_reads))
        .unwrap_or_else(|e| serde_json::json!({"error": e.to_string()}));
    let (w, h) = d.rig.resolution;
    openapi::constrain_requests(
        &mut doc,
        openapi::RequestLimits {
            max_pitch_px: crate::sequencer::plan::MAX_PITCH_PX.min(w.min(h) / 2),
            default_phases: d.config.capture.phases,
            max_tiles: d.config.scan.max_tiles,
        },
    );
    event_schemas::describe_event_streams(&mut doc);
    doc
}

async fn openapi(State(d): State<Arc<Daemon>>) -> Json<serde_json::Value> {
    Json(served_openapi(&d))
}
