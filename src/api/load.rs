//! How handlers reach the store: the hop to a blocking thread (SQLite and
//! files never run on the async runtime), the job-id check and loading a job.
//! A leaf of the API's modules: the router and the event stream use it.

use std::str::FromStr;
use std::sync::Arc;

use axum::http::{HeaderValue, StatusCode, header};
use axum::response::Response;

use super::error::ApiError;
use crate::daemon::Daemon;
use crate::store::{JobId, JobKind, JobRecord};

/// `<index>.<extension>` with the index in plain decimal, as the links
/// spell it (`0`, `12`; never `+0`, `00` or ` 1`, so each file has one
/// name): the index and the extension.
pub(super) fn indexed_file(file: &str) -> Option<(usize, &str)> {
    file.split_once('.')
        .filter(|(i, _)| {
            !i.is_empty()
                && i.bytes().all(|b| b.is_ascii_digit())
                && (i.len() == 1 || !i.starts_with('0'))
        })
        .and_then(|(i, e)| i.parse::<usize>().ok().map(|i| (i, e)))
}

/// Runs `f` on a blocking thread.
pub(super) async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> Result<T, ApiError> + Send + 'static,
) -> Result<T, ApiError> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| ApiError::internal(format!("worker failed: {e}")))?
}

/// `raw` as a job id, or 400 `job_bad_id`.
pub(super) fn parse_id(raw: &str) -> Result<JobId, ApiError> {
    JobId::from_str(raw).map_err(|_| {
        ApiError::new(
            StatusCode::BAD_REQUEST,
            "job_bad_id",
            "a capture id is 1 to 64 characters of a-z, 0-9 and '-'",
        )
    })
}

/// The capture `raw` names, or 400 (not an id) / 404 (no such job, or a
/// job of another kind).
pub(super) async fn load(d: &Arc<Daemon>, raw: &str) -> Result<JobRecord, ApiError> {
    match load_job(d, raw).await {
        Ok(r) if r.kind == JobKind::Capture => Ok(r),
        Ok(r) => Err(ApiError::not_found(format!(
            "no capture '{}' (it is a {} job: /api/v1/jobs/{})",
            r.id,
            r.kind.as_str(),
            r.id
        ))),
        Err(e) if e.status == StatusCode::NOT_FOUND => {
            Err(ApiError::not_found(format!("no capture '{raw}'")))
        }
        Err(e) => Err(e),
    }
}

/// The job of any kind `raw` names, or 400 (not an id) / 404 (no such job).
pub(super) async fn load_job(d: &Arc<Daemon>, raw: &str) -> Result<JobRecord, ApiError> {
    let id = parse_id(raw)?;
    let d2 = d.clone();
    let shown = id.clone();
    blocking(move || d2.store.get(&id).map_err(ApiError::from))
        .await?
        .ok_or_else(|| ApiError::not_found(format!("no job '{shown}'")))
}

/// Sends the file at `path` through `tower_http::services::ServeFile`:
/// streamed in chunks (a mosaic of a large scan may be gigabytes; it is
/// never read into memory whole), with `Content-Length`, `Last-Modified`,
/// `If-Modified-Since` (304), `Range` (206, 416) and `HEAD`, as `headers`
/// (the request's) ask. Every file served is written atomically (renamed
/// into place), so the open handle reads one version to its end.
///
/// ServeFile has no entity tags, so this adds them: a strong `ETag` from the
/// file's length, modification time and inode (a file renamed into place is
/// a new inode), `If-None-Match` (304, and it overrides
/// `If-Modified-Since`, RFC 9110 §13.1.3) and `If-Range` with a tag (a
/// stale tag sends the whole file instead of the range).
pub(super) async fn send_file(
    path: std::path::PathBuf,
    content_type: &'static str,
    headers: &axum::http::HeaderMap,
) -> Result<Response, ApiError> {
    use tower::ServiceExt;
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    // ServeFile answers a missing file with an empty 404: ours is JSON.
    let metadata = match tokio::fs::metadata(&path).await {
        Ok(m) if m.is_file() => m,
        Ok(_) => return Err(ApiError::not_found(format!("{name} is not a file"))),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(ApiError::not_found(format!("{name} does not exist (yet)")));
        }
        Err(e) => return Err(ApiError::internal(format!("reading {name}: {e}"))),
    };
    let etag = entity_tag(&metadata);
    let mut headers = headers.clone();
    if let Some(wanted) = headers.get(header::IF_NONE_MATCH) {
        if tag_listed(wanted, &etag) {
            return Ok(not_modified(&etag, &metadata));
        }
        headers.remove(header::IF_MODIFIED_SINCE);
    }
    if let Some(range_tag) = headers.get(header::IF_RANGE)
        && range_tag.as_bytes().starts_with(b"\"")
        && range_tag.as_bytes() != etag.as_bytes()
    {
        headers.remove(header::RANGE);
        headers.remove(header::IF_RANGE);
    }
    let mime: mime::Mime = content_type
        .parse()
        .map_err(|e| ApiError::internal(format!("content type {content_type}: {e}")))?;
    let mut request = axum::http::Request::new(axum::body::Body::empty());
    *request.headers_mut() = headers;
    let Ok(answer) = tower_http::services::ServeFile::new_with_mime(&path, &mime)
        .oneshot(request)
        .await;
    if answer.status().is_server_error() {
        return Err(ApiError::internal(format!("reading {name} failed")));
    }
    let mut answer = answer.map(axum::body::Body::new);
    if let Ok(value) = HeaderValue::from_str(&etag) {
        answer.headers_mut().insert(header::ETAG, value);
    }
    answer.headers_mut().insert(
        header::CONTENT_DISPOSITION,
        HeaderValue::from_str(&format!("inline; filename=\"{name}\""))
            .unwrap_or(HeaderValue::from_static("inline")),
    );
    Ok(answer)
}

/// The strong entity tag of a file as it is now: `"<length>-<mtime ns>-<inode>"`
/// in hex. Files are replaced by renaming a new one into place, which
/// changes the inode even when length and time match.
fn entity_tag(metadata: &std::fs::Metadata) -> String {
    use std::os::unix::fs::MetadataExt;
    let nanos = metadata
        .modified()
        .ok()
        .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
        .map_or(0, |d| d.as_nanos());
    format!("\"{:x}-{nanos:x}-{:x}\"", metadata.len(), metadata.ino())
}

/// Whether an `If-None-Match` value lists `etag` (or is `*`). Comparison is
/// weak, as RFC 9110 §13.1.2 asks: a `W/` prefix is ignored.
fn tag_listed(wanted: &HeaderValue, etag: &str) -> bool {
    let Ok(wanted) = wanted.to_str() else {
        return false;
    };
    wanted.trim() == "*"
        || wanted
            .split(',')
            .map(|t| t.trim().trim_start_matches("W/"))
            .any(|t| t == etag)
}

/// The 304 of a matched `If-None-Match`: the tag and the file's
/// `Last-Modified` (in ServeFile's format, the HTTP date), no body.
fn not_modified(etag: &str, metadata: &std::fs::Metadata) -> Response {
    let mut answer = Response::new(axum::body::Body::empty());
    *answer.status_mut() = axum::http::StatusCode::NOT_MODIFIED;
    if let Ok(modified) = metadata.modified()
        && let Ok(value) = HeaderValue::from_str(&httpdate::fmt_http_date(modified))
    {
        answer.headers_mut().insert(header::LAST_MODIFIED, value);
    }
    if let Ok(value) = HeaderValue::from_str(etag) {
        answer.headers_mut().insert(header::ETAG, value);
    }
    answer
}

/// The `Location` header of a 202: where the new job's status is.
pub(super) fn location(path: &str) -> [(header::HeaderName, HeaderValue); 1] {
    // Job ids are a-z, 0-9 and '-': always a valid header value.
    [(
        header::LOCATION,
        HeaderValue::from_str(path).unwrap_or(HeaderValue::from_static("/api/v1/jobs")),
    )]
}
