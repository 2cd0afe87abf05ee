//! `/api/v1/camera/preview.png` and `/api/v1/projector/pattern`: the live
//! camera preview and the projector's test patterns the console shows. Both
//! are served by the rig thread between jobs
//! ([`crate::sequencer::preview`]); while a capture, calibration or scan
//! holds the rig they answer 409 `device_busy` at once.

use std::sync::Arc;
use std::time::Duration;

use axum::Json;
use axum::extract::State;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::error::{ApiError, ErrorBody};
use super::load::blocking;
use super::openapi::FileBytes;
use super::strict::ApiJson;
use crate::daemon::Daemon;
use crate::sequencer::preview::{RigAnswer, RigRequest, RigRequests, checker, preview_png};
use crate::store::JobError;

/// How long a console request waits for the rig thread.
const RIG_WAIT: Duration = Duration::from_secs(5);

fn rig_error(e: JobError) -> ApiError {
    ApiError::coded(&e.code, e.message)
}

/// One camera frame under the projector's current test pattern (white
/// until one is chosen), as an 8-bit PNG stretched between its 0.5 and 99.5
/// percentiles; the frame's counter and exposure in `X-Frame-Id` and
/// `X-Exposure-Us`. Taken with `[capture]`'s exposure and gain.
#[utoipa::path(get, path = "/api/v1/camera/preview.png", tag = "rig",
    responses((status = 200, description = "the preview frame", content_type = "image/png", body = FileBytes,
               headers(("X-Frame-Id" = u64, description = "the camera's frame counter"),
                       ("X-Exposure-Us" = u32, description = "its exposure, µs"))),
              (status = 409, description = "`device_busy`: a job holds the rig", body = ErrorBody),
              (status = 422, description = "`device_invalid_setting`: the camera refuses `[capture]`'s exposure or gain", body = ErrorBody),
              (status = 503, description = "a device error or timeout (`device_*`, `frame_rejected`), or `shutting_down`", body = ErrorBody)))]
pub async fn preview(State(d): State<Arc<Daemon>>) -> Result<Response, ApiError> {
    let frame = match RigRequests::ask(&d, RigRequest::Preview, RIG_WAIT)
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
    let png = blocking(move || preview_png(&frame).map_err(ApiError::internal)).await?;
    let mut r = ([(header::CONTENT_TYPE, "image/png")], png).into_response();
    let h = r.headers_mut();
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    h.insert("x-frame-id", HeaderValue::from(id));
    h.insert("x-exposure-us", HeaderValue::from(exposure));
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
    match RigRequests::ask(&d, RigRequest::Show(pattern), RIG_WAIT)
        .await
        .map_err(rig_error)?
    {
        RigAnswer::Shown => Ok(Json(shown)),
        RigAnswer::Frame(_) => Err(ApiError::internal(
            "the rig answered a pattern with a frame",
        )),
    }
}
