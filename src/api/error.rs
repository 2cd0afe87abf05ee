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
        // A route without the parameters its handler wants is a bug of
        // ours (500); anything else is the client's path (not UTF-8 once
        // percent-decoded, not a number where one is expected).
        if r.status().is_server_error() {
            return Self::internal(r.body_text());
        }
        Self::new(StatusCode::BAD_REQUEST, "invalid_path", r.body_text())
    }
}

impl From<QueryRejection> for ApiError {
    fn from(r: QueryRejection) -> Self {
        Self::new(StatusCode::BAD_REQUEST, "invalid_query", r.body_text())
    }
}

/// One error code: its HTTP status and what it means.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ErrorCode {
    /// The code (`ErrorBody.error`, a job's `error.code`, the CLI's cause).
    pub code: &'static str,
    /// The HTTP status an answer with this code has.
    pub status: u16,
    /// What it means, in a few words (the README's table).
    pub meaning: &'static str,
}

const fn code(code: &'static str, status: u16, meaning: &'static str) -> ErrorCode {
    ErrorCode {
        code,
        status,
        meaning,
    }
}

/// Every error code lamina answers, ends a job with or prints, and its
/// HTTP status: the one table. [`status_for_code`] reads it, the OpenAPI
/// document lists it as the values of `ErrorBody.error`, and a test keeps
/// the README's table and every crate's `code()` in step with it.
///
/// The naming scheme: `snake_case`; a code raised by one of the library
/// crates starts with its domain (`device_` drivers, `capture_` the capture
/// format, `calibration_`, `solver_`, `store_` the job index, `job_` a
/// job's life, `scene_` the simulated rig's scene files); the daemon's own
/// codes (the rig thread's and the HTTP layer's) have none. A job that ends
/// `cancelled` or `interrupted` has that state as its code.
pub const ERROR_CODES: &[ErrorCode] = &[
    // The HTTP layer: the request itself.
    code(
        "invalid_request",
        422,
        "the request body or a field of it is not valid",
    ),
    code("invalid_json", 400, "the request body is not JSON"),
    code("invalid_body", 400, "the request body cannot be read"),
    code(
        "unsupported_media_type",
        415,
        "the request body is not `application/json`",
    ),
    code(
        "body_too_large",
        413,
        "the request body is over `[server] max_body_bytes`",
    ),
    code("invalid_path", 400, "a path parameter does not parse"),
    code("invalid_query", 400, "a query parameter does not parse"),
    code("not_found", 404, "no such route, job or file"),
    code(
        "method_not_allowed",
        405,
        "the route does not take this method",
    ),
    code(
        "missing_token",
        401,
        "the route needs `Authorization: Bearer <token>`",
    ),
    code("wrong_token", 401, "the bearer token is not the daemon's"),
    code(
        "cross_origin",
        403,
        "a write on the console's session cookie came from another page's `Origin`",
    ),
    code(
        "host_not_allowed",
        421,
        "the `Host` header names another machine (on a loopback listener)",
    ),
    code(
        "too_many_connections",
        503,
        "`[server] max_connections` are all busy with requests",
    ),
    code(
        "shutting_down",
        503,
        "the daemon is stopping; retry once it is back",
    ),
    code("discovery_timeout", 504, "device discovery took too long"),
    code(
        "internal_error",
        500,
        "a fault of lamina itself (report it with the log)",
    ),
    // A job's life (the job index).
    code("job_bad_id", 400, "not a job id"),
    code("job_bad_state", 400, "not a job state"),
    code("job_bad_kind", 400, "not a job kind"),
    code("job_not_found", 404, "no such job"),
    code(
        "job_invalid_transition",
        409,
        "the job cannot go to that state from its own",
    ),
    code(
        "job_no_such_tile",
        404,
        "the scan has no tile of this index",
    ),
    code(
        "job_invalid_tile_step",
        409,
        "the scan journal does not allow this step of a tile (it moved on)",
    ),
    code("job_not_cancellable", 409, "the job has ended"),
    code("job_not_done", 409, "the job has no results (yet)"),
    code(
        "job_cancelled",
        409,
        "the job was cancelled or interrupted before it ended",
    ),
    code("cancelled", 409, "the job was cancelled on request"),
    code("interrupted", 503, "the daemon stopped during the job"),
    // The job index itself.
    code(
        "store_locked",
        500,
        "another lamina holds the data directory",
    ),
    code("store_io", 500, "the job index cannot be read or written"),
    code("store_db", 500, "the job index database failed"),
    code("store_corrupt", 500, "the job index is damaged"),
    code(
        "store_too_new",
        500,
        "the job index was written by a newer lamina",
    ),
    // The rig thread.
    code(
        "frame_rejected",
        503,
        "a frame failed verification (counter, timestamp, lag)",
    ),
    code("too_many_retakes", 503, "frames kept failing verification"),
    code(
        "exposure_too_long",
        422,
        "the exposure does not fit the projector's pattern time",
    ),
    code(
        "pattern_not_stored",
        422,
        "the projector cannot show a pattern of the capture",
    ),
    code(
        "camera_size_mismatch",
        422,
        "the camera's frames are not the projector's size and no alignment applies",
    ),
    code(
        "results_write_failed",
        500,
        "the solver's results could not be written",
    ),
    code(
        "disk_full",
        507,
        "no room for the capture above `[store] reserve_mb`",
    ),
    // Devices (lamina-drivers).
    code("device_not_found", 503, "no device matches the selector"),
    code(
        "device_bad_selector",
        422,
        "the selector does not parse or names no built-in backend",
    ),
    code(
        "device_permission_denied",
        503,
        "the device exists but lamina may not open it",
    ),
    code("device_busy", 409, "another job holds the device"),
    code(
        "device_timeout",
        503,
        "a device call did not complete in time",
    ),
    code("device_disconnected", 503, "the device went away"),
    code(
        "device_unsupported",
        503,
        "the device does not support a setting",
    ),
    code(
        "device_invalid_setting",
        422,
        "a setting out of the device's range",
    ),
    code(
        "device_invalid_state",
        503,
        "a device call in the wrong state (a lamina bug)",
    ),
    code(
        "device_protocol",
        503,
        "the device answered, but not as its protocol says",
    ),
    code(
        "device_io",
        503,
        "an operating-system error talking to the device",
    ),
    code(
        "device_backend",
        503,
        "a fault specific to one backend; its help says what to do",
    ),
    code(
        "stage_alarm",
        503,
        "the stage controller raised an alarm (hard or soft limit, homing failure, abort during motion); the message gives the firmware's meaning, and the stage must be homed again",
    ),
    code(
        "stage_soft_limit",
        422,
        "the target is outside the stage's travel",
    ),
    code(
        "stage_not_homed",
        409,
        "the stage's position is not trusted (not homed since it was opened, reset or alarmed): home it first",
    ),
    code(
        "stage_reset",
        503,
        "the stage controller reset itself during an operation (power, cable); home it and resume",
    ),
    code(
        "stage_position_mismatch",
        503,
        "the stage stopped more than one step from its target (a feed hold, lost steps)",
    ),
    code(
        "stage_homing_disabled",
        409,
        "the controller has homing disabled ($22=0); lamina needs homing to trust a position",
    ),
    code(
        "stage_locked",
        409,
        "the controller is locked in its alarm state; home it (or unlock) first",
    ),
    code(
        "stage_command_rejected",
        502,
        "the stage controller refused a command (error:N, the firmware's meaning in the message)",
    ),
    code(
        "stage_settings",
        503,
        "the stage controller's settings ($$) lack what lamina needs or use inches",
    ),
    code(
        "stage_required",
        409,
        "the rig has no stage ([rig] stage): scans need one",
    ),
    code(
        "scan_tile_failed",
        500,
        "a tile of the scan could not be captured or solved; the scan stops there (its captured tiles are kept)",
    ),
    code(
        "operator_pause",
        409,
        "the scan was paused by the operator (POST …/pause); POST …/resume goes on",
    ),
    code(
        "scan_position_lost",
        409,
        "a resumed scan is not back where it left off (the stage lost steps or the painting moved); check both, home the stage, resume",
    ),
    code(
        "scan_outside_travel",
        409,
        "the scan's tiles would go outside this stage's travel",
    ),
    code(
        "scan_too_many_tiles",
        409,
        "the region needs more tiles than this daemon's [scan] max_tiles",
    ),
    code(
        "scan_not_calibrated",
        409,
        "the rig has no scale for scans: set [scan] mm_per_px",
    ),
    code(
        "backend_not_built",
        422,
        "the backend is not built into this lamina",
    ),
    // Mosaics of scans (lamina-mosaic).
    code(
        "mosaic_invalid_layout",
        500,
        "a scan's tile layout cannot be stitched (no tiles, an empty tile, a position that is not a number)",
    ),
    code(
        "mosaic_invalid_parameter",
        500,
        "a stitching parameter is out of range",
    ),
    code(
        "mosaic_invalid_image",
        500,
        "a tile image is empty or not the size it says",
    ),
    code(
        "mosaic_tile_source",
        500,
        "a tile's slice could not be read while stitching",
    ),
    code(
        "mosaic_tile_size_mismatch",
        500,
        "a tile is not the size the layout says",
    ),
    code(
        "mosaic_too_large",
        422,
        "the mosaic would be larger than a TIFF can hold",
    ),
    code("mosaic_io", 500, "a mosaic file cannot be written"),
    code("mosaic_tiff", 500, "encoding the OME-TIFF failed"),
    code("mosaic_png", 500, "encoding the PNG preview failed"),
    code(
        "mosaic_report",
        500,
        "the registration report cannot be written",
    ),
    code(
        "mosaic_unreadable",
        500,
        "a stored mosaic cannot be read back (damaged, or not lamina's)",
    ),
    code(
        "mosaic_out_of_range",
        404,
        "no such level or tile in the mosaic's pyramid",
    ),
    code(
        "mosaic_internal",
        500,
        "a bug in the stitching; please report it",
    ),
    // The capture format (lamina-capture).
    code(
        "capture_io",
        500,
        "a capture file cannot be read or written",
    ),
    code(
        "capture_bad_manifest",
        500,
        "a capture's manifest is not valid",
    ),
    code(
        "capture_missing_file",
        500,
        "a file the manifest names is missing",
    ),
    code(
        "capture_deleted",
        410,
        "the capture's directory is gone from the data directory (deleted or moved outside lamina); its record is kept",
    ),
    code(
        "capture_unreadable_frame",
        500,
        "a frame file cannot be decoded",
    ),
    code(
        "capture_wrong_size",
        500,
        "an image is not the size the manifest says",
    ),
    code(
        "capture_unsupported_format",
        500,
        "a capture of a format this lamina does not read",
    ),
    code(
        "capture_no_such_frame",
        404,
        "the capture has no such frame",
    ),
    code(
        "capture_already_exists",
        500,
        "a capture directory is already there",
    ),
    code(
        "capture_invalid_input",
        500,
        "data that cannot be stored as given",
    ),
    // Calibration (lamina-calibration).
    code(
        "calibration_invalid_parameter",
        422,
        "a calibration parameter is out of range",
    ),
    code(
        "calibration_not_enough_data",
        409,
        "too few usable points or frames for the fit (what the rig showed: is the target in place and lit?)",
    ),
    code(
        "calibration_fit_failed",
        409,
        "the fit did not converge or is implausible (what the rig showed: is the target in place and lit?)",
    ),
    code(
        "calibration_io",
        500,
        "a calibration artefact cannot be read or written",
    ),
    code(
        "calibration_corrupt",
        500,
        "a calibration artefact is damaged",
    ),
    code(
        "calibration_mismatch",
        409,
        "the artefact was made on another rig",
    ),
    code(
        "calibration_missing",
        409,
        "an artefact the capture names is not in the calibrations directory",
    ),
    code(
        "calibration_required",
        409,
        "the capture needs a current alignment (`lamina calibrate align`)",
    ),
    code(
        "calibration_drift",
        409,
        "the rig has moved since its alignment",
    ),
    // The solver (lamina-solver).
    code(
        "solver_depth_too_shallow",
        422,
        "a depth T at or below 1 (Eq. 4 needs T > 1)",
    ),
    code(
        "solver_invalid_parameter",
        422,
        "a solver parameter is out of range",
    ),
    code("solver_size_mismatch", 500, "planes of different sizes"),
    code(
        "solver_not_enough_data",
        422,
        "too few frames or pitches for the method",
    ),
    // The simulated rig's scene files (lamina-mock-hw), at start.
    code("scene_unreadable", 500, "the scene file cannot be read"),
    code("scene_syntax", 500, "the scene file is not valid TOML"),
    code("scene_invalid", 500, "a scene value is out of range"),
    code("scene_layer_image", 500, "a layer image cannot be read"),
    code("scene_model", 500, "the scene cannot be rendered"),
];

/// The HTTP status of an error code, from [`ERROR_CODES`]; a code not in
/// it (a bug a test catches) is a 500.
pub fn status_for_code(code: &str) -> StatusCode {
    ERROR_CODES
        .iter()
        .find(|c| c.code == code)
        .and_then(|c| StatusCode::from_u16(c.status).ok())
        .unwrap_or(StatusCode::INTERNAL_SERVER_ERROR)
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

#[cfg(test)]
mod tests {
    use std::collections::BTreeSet;
    use std::path::Path;

    use super::*;

    /// The `.rs` files of the workspace (not `target/`).
    fn sources(dir: &Path, out: &mut Vec<std::path::PathBuf>) {
        for e in std::fs::read_dir(dir).unwrap().flatten() {
            let p = e.path();
            let name = e.file_name();
            if p.is_dir() {
                if name != "target" && !name.to_string_lossy().starts_with('.') {
                    sources(&p, out);
                }
            } else if p.extension().is_some_and(|x| x == "rs") {
                out.push(p);
            }
        }
    }

    /// The `snake_case` word in quotes that `text` starts with (after
    /// white space), if it does.
    fn first_quoted(text: &str) -> Option<&str> {
        let r = text.trim_start().strip_prefix('"')?;
        let word = &r[..r.find('"')?];
        (!word.is_empty() && word.bytes().all(|b| b.is_ascii_lowercase() || b == b'_'))
            .then_some(word)
    }

    /// The quoted `snake_case` words of `text` right after each of `markers`.
    fn quoted_after(text: &str, markers: &[&str], out: &mut BTreeSet<String>) {
        for m in markers {
            for (i, _) in text.match_indices(m) {
                out.extend(first_quoted(&text[i + m.len()..]).map(str::to_string));
            }
        }
    }

    /// Every code the workspace raises: the arms of each `fn code(&self)`
    /// and the codes the daemon writes inline.
    fn raised() -> BTreeSet<String> {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let mut files = Vec::new();
        sources(root, &mut files);
        let mut codes = BTreeSet::new();
        for f in files {
            let text = std::fs::read_to_string(&f).unwrap();
            // The body of every `fn code(&self)`: its `=> "…"` arms.
            for (i, _) in text.match_indices("fn code(&self)") {
                let body = &text[i..];
                let end = body.find("\n    }\n").unwrap_or(body.len());
                quoted_after(&body[..end], &["=>"], &mut codes);
            }
            if f.starts_with(root.join("src")) && !f.ends_with("api/error.rs") {
                quoted_after(
                    &text,
                    &["job_error(", "coded(", "err(", "code: ", "error: "],
                    &mut codes,
                );
                // `ApiError::new(status, "code", …)`: the second argument.
                for (i, _) in text.match_indices("ApiError::new(") {
                    let rest = &text[i..];
                    if let Some(comma) = rest.find(',') {
                        codes.extend(first_quoted(&rest[comma + 1..]).map(str::to_string));
                    }
                }
            }
        }
        codes
    }

    #[test]
    fn every_code_raised_is_in_the_table_once_and_every_entry_is_raised() {
        let table: Vec<&str> = ERROR_CODES.iter().map(|c| c.code).collect();
        let unique: BTreeSet<&str> = table.iter().copied().collect();
        assert_eq!(unique.len(), table.len(), "a code is listed twice");
        let raised = raised();
        assert!(raised.len() > 50, "the scan found only {raised:?}");
        let missing: Vec<&String> = raised
            .iter()
            .filter(|c| !unique.contains(c.as_str()))
            .collect();
        assert!(
            missing.is_empty(),
            "codes raised but not in ERROR_CODES: {missing:?}"
        );
        // The table names nothing stale: each code is raised somewhere
        // (the JSON rejections' codes are written in this file, the token
        // check's in api/mod.rs as a pair; `device_backend` is the default of
        // `BackendError::code`, not a match arm).
        let here = [
            "device_backend",
            "missing_token",
            "wrong_token",
            "invalid_request",
            "invalid_json",
            "invalid_body",
            "unsupported_media_type",
            "body_too_large",
            "invalid_path",
            "invalid_query",
            "not_found",
            "internal_error",
            "cancelled",
        ];
        let stale: Vec<&str> = table
            .iter()
            .copied()
            .filter(|c| !raised.contains(*c) && !here.contains(c))
            .collect();
        assert!(
            stale.is_empty(),
            "ERROR_CODES entries nothing raises: {stale:?}"
        );
    }

    #[test]
    fn codes_follow_the_naming_scheme_and_have_a_valid_status() {
        for c in ERROR_CODES {
            assert!(
                c.code.bytes().all(|b| b.is_ascii_lowercase() || b == b'_')
                    && !c.code.starts_with('_')
                    && !c.code.ends_with('_'),
                "{} is not snake_case",
                c.code
            );
            let status = StatusCode::from_u16(c.status).unwrap();
            assert!(
                status.is_client_error() || status.is_server_error(),
                "{}: {status}",
                c.code
            );
            assert_eq!(status_for_code(c.code), status);
            assert!(!c.meaning.is_empty());
        }
        assert_eq!(
            status_for_code("no_such_code"),
            StatusCode::INTERNAL_SERVER_ERROR
        );
    }

    #[test]
    fn each_library_crate_prefixes_its_codes_with_its_domain() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let domains = [
            // A stage backend's errors are the scan's vocabulary.
            ("drivers/grbl", &["stage_", "device_"][..]),
            ("drivers", &["device_"]),
            ("capture", &["capture_"]),
            ("calibration", &["calibration_"]),
            ("solver", &["solver_"]),
            ("mosaic", &["mosaic_"]),
            ("mock-hw", &["scene_"]),
            ("src/store", &["store_", "job_"]),
        ];
        let mut checked = 0;
        for (dir, prefixes) in domains {
            let mut files = Vec::new();
            sources(&root.join(dir), &mut files);
            for f in files {
                if dir == "drivers" && f.starts_with(root.join("drivers/grbl")) {
                    continue;
                }
                let text = std::fs::read_to_string(&f).unwrap();
                for (i, _) in text.match_indices("fn code(&self)") {
                    let body = &text[i..];
                    let end = body.find("\n    }\n").unwrap_or(body.len());
                    let mut codes = BTreeSet::new();
                    quoted_after(&body[..end], &["=>"], &mut codes);
                    for code in codes {
                        // A cancel is the job's state, whoever saw it; a
                        // full disk is the disk's, whoever wrote to it.
                        assert!(
                            code == "cancelled"
                                || code == "disk_full"
                                || prefixes.iter().any(|p| code.starts_with(p)),
                            "{}: {code} does not start with {prefixes:?}",
                            f.display()
                        );
                        checked += 1;
                    }
                }
            }
        }
        assert!(checked > 40, "only {checked} codes found");
    }

    #[test]
    fn the_readme_lists_every_code_with_its_status() {
        let readme =
            std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("README.md"))
                .unwrap();
        let rows: Vec<(String, u16)> = readme
            .lines()
            .filter_map(|l| {
                let cells: Vec<&str> = l.split('|').map(str::trim).collect();
                let code = cells.get(1)?.strip_prefix('`')?.strip_suffix('`')?;
                let status = cells.get(2)?.parse().ok()?;
                Some((code.to_string(), status))
            })
            .collect();
        let table: Vec<(String, u16)> = ERROR_CODES
            .iter()
            .map(|c| (c.code.to_string(), c.status))
            .collect();
        assert_eq!(
            rows, table,
            "README's error-code table differs from ERROR_CODES"
        );
    }

    #[test]
    fn the_openapi_document_lists_every_code() {
        let doc = serde_json::to_value(crate::api::openapi_doc(false)).unwrap();
        let error = &doc["components"]["schemas"]["ErrorBody"]["properties"]["error"];
        let listed: Vec<&str> = error["enum"]
            .as_array()
            .expect("ErrorBody.error has an enum")
            .iter()
            .map(|v| v.as_str().unwrap())
            .collect();
        let table: Vec<&str> = ERROR_CODES.iter().map(|c| c.code).collect();
        assert_eq!(listed, table);
        let description = error["description"].as_str().unwrap();
        assert!(
            description.contains("`device_timeout` (503)"),
            "{description}"
        );
    }
}
