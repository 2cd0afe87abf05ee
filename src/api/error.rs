//! [`ApiError`]: every error the HTTP API answers, as JSON
//! `{"error": code, "message": …}` with the matching 4xx/5xx status.

use axum::Json;
use axum::extract::rejection::{JsonRejection, PathRejection, QueryRejection};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use utoipa::ToSchema;

/// The JSON body of every error answer.
#[derive(Debug, Serialize, ToSchema)]
pub struct ErrorBody {
    /// Stable machine-readable code (`invalid_request`, `not_found`…).
    pub error: String,
    /// What went wrong, for people.
    pub message: String,
}

/// An error answer.
#[derive(Debug)]
pub struct ApiError {
    /// HTTP status.
    pub status: StatusCode,
    /// Stable code.
    pub code: String,
    /// Human message.
    pub message: String,
}

impl ApiError {
    /// An error with this status, code and message.
    pub fn new(status: StatusCode, code: &str, message: impl Into<String>) -> Self {
        Self {
            status,
            code: code.to_string(),
            message: message.into(),
        }
    }

    /// 404 for a missing job or file.
    pub fn not_found(message: impl Into<String>) -> Self {
        Self::new(StatusCode::NOT_FOUND, "not_found", message)
    }

    /// 500 for a fault of the daemon itself.
    pub fn internal(message: impl Into<String>) -> Self {
        Self::new(StatusCode::INTERNAL_SERVER_ERROR, "internal_error", message)
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        if self.status.is_server_error() {
            tracing::error!(code = %self.code, "{}", self.message);
        }
        (
            self.status,
            Json(ErrorBody {
                error: self.code,
                message: self.message,
            }),
        )
            .into_response()
    }
}

impl From<JsonRejection> for ApiError {
    fn from(r: JsonRejection) -> Self {
        let status = r.status();
        let code = match &r {
            JsonRejection::JsonDataError(_) => "invalid_request",
            JsonRejection::JsonSyntaxError(_) => "invalid_json",
            JsonRejection::MissingJsonContentType(_) => "unsupported_media_type",
            _ if status == StatusCode::PAYLOAD_TOO_LARGE => "body_too_large",
            _ => "invalid_body",
        };
        // serde's message names the field and the position; keep it.
        let message = match &r {
            JsonRejection::JsonDataError(e) => std::error::Error::source(e)
                .map(|s| s.to_string())
                .unwrap_or_else(|| e.body_text()),
            _ => r.body_text(),
        };
        Self::new(status, code, message)
    }
}

impl From<PathRejection> for ApiError {
    fn from(r: PathRejection) -> Self {
        Self::new(StatusCode::BAD_REQUEST, "invalid_path", r.body_text())
    }
}

impl From<QueryRejection> for ApiError {
    fn from(r: QueryRejection) -> Self {
        Self::new(StatusCode::BAD_REQUEST, "invalid_query", r.body_text())
    }
}

/// The HTTP status of an error code, for every code a job or a handler
/// can end with (the daemon's store, calibration, devices, captures and
/// the solver): the one place that decides it.
pub fn status_for_code(code: &str) -> StatusCode {
    match code {
        // The request itself is wrong.
        "bad_job_id" | "bad_job_state" | "bad_job_kind" | "invalid_query" | "invalid_path" => {
            StatusCode::BAD_REQUEST
        }
        "job_not_found" | "not_found" | "no_such_frame" => StatusCode::NOT_FOUND,
        "invalid_request"
        | "invalid_parameter"
        | "calibration_invalid_parameter"
        | "calibration_not_enough_data"
        | "calibration_fit_failed"
        | "exposure_too_long"
        | "pattern_not_stored"
        | "camera_size_mismatch"
        | "invalid_device_setting"
        | "depth_too_shallow"
        | "not_enough_data" => StatusCode::UNPROCESSABLE_ENTITY,
        // The rig or the job is not in a state that allows it.
        "invalid_transition"
        | "not_cancellable"
        | "not_done"
        | "calibration_required"
        | "calibration_mismatch"
        | "calibration_drift"
        | "device_busy"
        | "cancelled"
        | "job_cancelled" => StatusCode::CONFLICT,
        // The devices failed or the daemon is going away: retry later.
        "device_not_found"
        | "device_permission_denied"
        | "device_timeout"
        | "device_disconnected"
        | "device_unsupported"
        | "device_protocol_error"
        | "device_io_error"
        | "device_invalid_state"
        | "frame_rejected"
        | "too_many_retakes"
        | "interrupted"
        | "shutting_down" => StatusCode::SERVICE_UNAVAILABLE,
        _ => StatusCode::INTERNAL_SERVER_ERROR,
    }
}

impl ApiError {
    /// An error whose status is [`status_for_code`]'s.
    pub fn coded(code: &str, message: impl Into<String>) -> Self {
        Self::new(status_for_code(code), code, message)
    }
}

impl From<crate::store::StoreError> for ApiError {
    fn from(e: crate::store::StoreError) -> Self {
        Self::coded(e.code(), e.to_string())
    }
}

impl From<&crate::store::JobError> for ApiError {
    fn from(e: &crate::store::JobError) -> Self {
        Self::coded(&e.code, e.message.clone())
    }
}
