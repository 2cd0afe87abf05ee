//! `/api/v1/camera/preview.png` and `/api/v1/projector/pattern`: the live
//! camera preview and the projector's test patterns the console shows. Both
//! are served by the rig thread between jobs
//! ([`crate::sequencer::preview`]); while a capture, calibration or scan
//! holds the rig they answer 409 `device_busy` at once.

use std::sync::Arc;
use std::time::Duration;

use axum::Json;
use axum::extract::{Query, State};
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

use super::error::{ApiError, ErrorBody};
use super::load::blocking;
use super::openapi::FileBytes;
use super::strict::ApiJson;
use crate::daemon::Daemon;
use crate::rig_requests::{RigAnswer, RigRequest};
use crate::sequencer::preview::{ask, checker, preview_png, saturated_fraction};
use crate::store::JobError;

/// How long a console request waits for the rig thread.
const RIG_WAIT: Duration = Duration::from_secs(5);

fn rig_error(e: JobError) -> ApiError {
    ApiError::coded(&e.code, e.message)
}

/// The preview's exposure and gain.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct PreviewQuery {
    /// Exposure, µs, 1 to 1 000 000 (default `[capture] exposure_us`).
    #[param(minimum = 1, maximum = 1_000_000)]
    pub exposure_us: Option<u32>,
    /// Camera gain, 0.1 to 64 (default `[capture] gain`).
    #[param(minimum = 0.1, maximum = 64.0)]
    pub gain: Option<f64>,
}

/// The longest preview exposure: one frame must fit the request's wait.
const MAX_PREVIEW_EXPOSURE_US: u32 = 1_000_000;

/// One camera frame under the projector's current test pattern (white
/// until one is chosen), as an 8-bit PNG stretched between its 0.5 and 99.5
/// percentiles; the frame's counter, exposure and the share of clipped
/// pixels in `X-Frame-Id`, `X-Exposure-Us` and `X-Saturated-Fraction`.
#[utoipa::path(get, path = "/api/v1/camera/preview.png", tag = "rig", params(PreviewQuery),
    responses((status = 200, description = "the preview frame", content_type = "image/png", body = FileBytes,
               headers(("X-Frame-Id" = u64, description = "the camera's frame counter"),
                       ("X-Exposure-Us" = u32, description = "its exposure, µs"),
                       ("X-Saturated-Fraction" = f64, description = "the share of pixels at the camera's largest code (clipped): shorten the exposure when it is not 0"))),
              (status = 409, description = "`device_busy`: a job holds the rig", body = ErrorBody),
              (status = 422, description = "`device_invalid_setting`: the camera refuses `[capture]`'s exposure or gain", body = ErrorBody),
              (status = 503, description = "a device error or timeout (`device_*`, `frame_rejected`), or `shutting_down`", body = ErrorBody)))]
pub async fn preview(
    State(d): State<Arc<Daemon>>,
    q: Result<Query<PreviewQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Response, ApiError> {
    let Query(q) = q?;
    let exposure_us = q.exposure_us.unwrap_or(d.config.capture.exposure_us);
    let gain = q.gain.unwrap_or(d.config.capture.gain);
    let invalid = |m: String| ApiError::new(StatusCode::BAD_REQUEST, "invalid_query", m);
    if !(1..=MAX_PREVIEW_EXPOSURE_US).contains(&exposure_us) {
        return Err(invalid(format!(
            "exposure_us: {exposure_us} µs is out of range for a preview (1 to {MAX_PREVIEW_EXPOSURE_US})"
        )));
    }
    let (low, high) = crate::sequencer::plan::GAIN_RANGE;
    if !(gain >= low && gain <= high) {
        return Err(invalid(format!(
            "gain: {gain} is out of range ({low} to {high})"
        )));
    }
    let frame = match ask(&d, RigRequest::Preview { exposure_us, gain }, RIG_WAIT)
        .await
        .map_err(rig_error)?
    {
        RigAnswer::Frame(f) => f,
        RigAnswer::Shown => {
            return Err(ApiError::internal(
                "the rig answered a preview with no frame",
            ));
        }
    };
    let (id, exposure) = (frame.frame_id, frame.exposure_us);
    let saturated = saturated_fraction(&frame);
    let png = blocking(move || preview_png(&frame).map_err(ApiError::internal)).await?;
    let mut r = ([(header::CONTENT_TYPE, "image/png")], png).into_response();
    let h = r.headers_mut();
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    h.insert("x-frame-id", HeaderValue::from(id));
    h.insert("x-exposure-us", HeaderValue::from(exposure));
    if let Ok(v) = HeaderValue::from_str(&format!("{saturated:.4}")) {
        h.insert("x-saturated-fraction", v);
    }
    Ok(r)
}

/// A test pattern to leave on the projector: `{"kind": "white"}`,
/// `{"kind": "black"}` or `{"kind": "checker", "pitch": 8}`.
///
/// Read through [`TestPatternBody`]: serde's tagged enums take a variant's
/// index (`{"kind": 0}`) for its name, which the document does not allow.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(tag = "kind", rename_all = "snake_case", try_from = "TestPatternBody")]
pub enum TestPattern {
    /// Every pixel on.
    White {},
    /// Every pixel off.
    Black {},
    /// A checker of `pitch` px squares (default 8).
    Checker {
        /// The square's side, px.
        #[schema(minimum = 1, maximum = 512)]
        pitch: Option<u32>,
    },
}

/// A test pattern's kind.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
enum TestPatternKind {
    White,
    Black,
    Checker,
}

/// What a [`TestPattern`] is read from: a kind by name, and a pitch for a
/// checker only.
#[derive(Debug, Deserialize)]
#[serde(rename = "TestPattern", deny_unknown_fields)]
struct TestPatternBody {
    kind: TestPatternKind,
    pitch: Option<u32>,
}

impl TryFrom<TestPatternBody> for TestPattern {
    type Error = &'static str;

    fn try_from(body: TestPatternBody) -> Result<Self, Self::Error> {
        match (body.kind, body.pitch) {
            (TestPatternKind::White, None) => Ok(Self::White {}),
            (TestPatternKind::Black, None) => Ok(Self::Black {}),
            (TestPatternKind::Checker, pitch) => Ok(Self::Checker { pitch }),
            (_, Some(_)) => Err("pitch: only a checker has a pitch"),
        }
    }
}

/// Shows a test pattern (white, black, or a checker of a pitch) and leaves
/// it on; the camera preview is then taken under it.
#[utoipa::path(post, path = "/api/v1/projector/pattern", tag = "rig", request_body = TestPattern,
    security(("bearer" = [])),
    responses((status = 200, description = "the pattern is on the projector", body = TestPattern),
              (status = 409, description = "`device_busy`: a job holds the rig", body = ErrorBody),
              (status = 422, description = "`invalid_request`, or `pattern_not_stored` (a DLP controller shows its stored patterns only)", body = ErrorBody),
              (status = 503, description = "a device error or timeout (`device_*`), or `shutting_down`", body = ErrorBody)))]
pub async fn show_pattern(
    State(d): State<Arc<Daemon>>,
    ApiJson(body): ApiJson<TestPattern>,
) -> Result<Json<TestPattern>, ApiError> {
    let (pattern, shown) = match body {
        TestPattern::White {} => (lamina_drivers::Pattern::White, body),
        TestPattern::Black {} => (lamina_drivers::Pattern::Black, body),
        TestPattern::Checker { pitch } => {
            let pitch = pitch.unwrap_or(8);
            if !(1..=512).contains(&pitch) {
                return Err(ApiError::new(
                    StatusCode::UNPROCESSABLE_ENTITY,
                    "invalid_request",
                    format!("pitch: {pitch} px is out of range (1 to 512)"),
                ));
            }
            (checker(pitch), TestPattern::Checker { pitch: Some(pitch) })
        }
    };
    match ask(&d, RigRequest::Show(pattern), RIG_WAIT)
        .await
        .map_err(rig_error)?
    {
        RigAnswer::Shown => Ok(Json(shown)),
        RigAnswer::Frame(_) => Err(ApiError::internal(
            "the rig answered a pattern with a frame",
        )),
    }
}
