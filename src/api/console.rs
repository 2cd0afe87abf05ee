//! The operator's console: the static page at `/` and its assets under
//! `/console/`, embedded in the binary from the repository's `console/`
//! directory (plain HTML, CSS and JavaScript: nothing is built or fetched
//! at run time), and its sign-in, `/api/v1/session`: the API token once,
//! exchanged for an `HttpOnly`, `SameSite=Strict` session cookie
//! ([`crate::session`]) that the API then takes in place of the bearer
//! token, event streams included.

use std::sync::Arc;

use axum::Json;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::error::{ApiError, ErrorBody};
use super::strict::ApiJson;
use crate::daemon::Daemon;
use crate::session::{COOKIE, LIFETIME, constant_time_eq, from_cookie_header};

/// The console's files, compiled into the binary (`rust-embed`, with
/// `debug-embed`: debug builds too, so the tests serve what ships).
#[derive(rust_embed::Embed)]
#[folder = "console/"]
struct Assets;

/// What every console file is answered with: no framing by other pages,
/// no script or style from anywhere but the daemon, no referrer.
fn asset_response(name: &str, headers: &HeaderMap) -> Response {
    let Some(file) = Assets::get(name) else {
        return ApiError::not_found(format!("the console has no file '{name}'")).into_response();
    };
    let etag = format!(
        "\"{}\"",
        file.metadata
            .sha256_hash()
            .iter()
            .take(16)
            .map(|b| format!("{b:02x}"))
            .collect::<String>()
    );
    let fresh = headers
        .get(header::IF_NONE_MATCH)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.split(',').any(|t| t.trim() == etag || t.trim() == "*"));
    let mut r = if fresh {
        StatusCode::NOT_MODIFIED.into_response()
    } else {
        (
            [(header::CONTENT_TYPE, file.metadata.mimetype().to_string())],
            file.data.into_owned(),
        )
            .into_response()
    };
    let h = r.headers_mut();
    if let Ok(v) = HeaderValue::from_str(&etag) {
        h.insert(header::ETAG, v);
    }
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    h.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(
            "default-src 'self'; img-src 'self' blob: data:; connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'self'",
        ),
    );
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    h.insert(
        header::REFERRER_POLICY,
        HeaderValue::from_static("no-referrer"),
    );
    r
}

/// `GET /`: the console's page.
pub async fn index(headers: HeaderMap) -> Response {
    asset_response("index.html", &headers)
}

/// `GET /console/{file}`: one of the console's assets (a flat directory).
pub async fn asset(Path(file): Path<String>, headers: HeaderMap) -> Response {
    if file.is_empty()
        || !file
            .bytes()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b"._-".contains(&b))
        || file.starts_with('.')
    {
        return ApiError::not_found(format!("the console has no file '{file}'")).into_response();
    }
    asset_response(&file, &headers)
}

/// Whether the daemon wants a token, and whether this request has a
/// session.
#[derive(Debug, Serialize, ToSchema)]
pub struct SessionState {
    /// The daemon has an API token: writes need it or a session.
    pub token_required: bool,
    /// The request carries a live session cookie (or the bearer token).
    pub signed_in: bool,
}

/// The sign-in.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SignIn {
    /// The daemon's API token (`<data_dir>/token`, `LAMINA_TOKEN`, or the
    /// config's).
    #[schema(min_length = 1, max_length = 4096)]
    pub token: String,
}

/// The session id in the request's cookies, if any.
pub(super) fn session_of(headers: &HeaderMap) -> Option<&str> {
    headers
        .get_all(header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .find_map(from_cookie_header)
}

/// Whether the request is signed in.
#[utoipa::path(get, path = "/api/v1/session", tag = "console",
    responses((status = 200, body = SessionState)))]
pub async fn state(State(d): State<Arc<Daemon>>, headers: HeaderMap) -> Json<SessionState> {
    let signed_in = match d.token.as_deref() {
        None => true,
        Some(want) => {
            session_of(&headers).is_some_and(|id| d.sessions.is_live(id))
                || headers
                    .get(header::AUTHORIZATION)
                    .and_then(|v| v.to_str().ok())
                    .and_then(|v| v.trim_start().split_once(' '))
                    .is_some_and(|(scheme, t)| {
                        scheme.eq_ignore_ascii_case("bearer")
                            && constant_time_eq(t.trim().as_bytes(), want.as_bytes())
                    })
        }
    };
    Json(SessionState {
        token_required: d.token.is_some(),
        signed_in,
    })
}

/// Signs in: the API token for a session cookie (`lamina_session`,
/// `HttpOnly`, `SameSite=Strict`, 12 hours), which every route then takes
/// in place of `Authorization: Bearer`. A write on the cookie must come
/// with this daemon's `Origin`.
#[utoipa::path(post, path = "/api/v1/session", tag = "console", request_body = SignIn,
    responses((status = 204, description = "signed in; the cookie is in `Set-Cookie`",
               headers(("Set-Cookie" = String, description = "`lamina_session=…; HttpOnly; SameSite=Strict; Path=/; Max-Age=43200`"))),
              (status = 400, description = "`invalid_json`", body = ErrorBody),
              (status = 401, description = "`wrong_token`", body = ErrorBody),
              (status = 403, description = "`cross_origin`: the `Origin` is another page's", body = ErrorBody),
              (status = 413, description = "`body_too_large`", body = ErrorBody),
              (status = 415, description = "`unsupported_media_type`", body = ErrorBody),
              (status = 422, description = "`invalid_request`", body = ErrorBody)))]
pub async fn sign_in(
    State(d): State<Arc<Daemon>>,
    headers: HeaderMap,
    ApiJson(body): ApiJson<SignIn>,
) -> Result<Response, ApiError> {
    // A sign-in from another page would plant its session in this browser.
    if headers.contains_key(header::ORIGIN) && !crate::session::same_origin(&headers) {
        return Err(ApiError::coded(
            "cross_origin",
            "sign in from the console's own page (the request's Origin is another site's)",
        ));
    }
    let Some(want) = d.token.as_deref() else {
        // No token: nothing to sign in to; every route is open.
        return Ok(StatusCode::NO_CONTENT.into_response());
    };
    if !constant_time_eq(body.token.trim().as_bytes(), want.as_bytes()) {
        tracing::warn!("console sign-in with a wrong token");
        return Err(ApiError::coded(
            "wrong_token",
            "that is not the daemon's API token (it is in <data_dir>/token, LAMINA_TOKEN, or the config's [server] token)",
        ));
    }
    let id = d.sessions.open();
    let cookie = format!(
        "{COOKIE}={id}; HttpOnly; SameSite=Strict; Path=/; Max-Age={}",
        LIFETIME.as_secs()
    );
    let mut r = StatusCode::NO_CONTENT.into_response();
    r.headers_mut().insert(
        header::SET_COOKIE,
        HeaderValue::from_str(&cookie).map_err(|e| ApiError::internal(e.to_string()))?,
    );
    r.headers_mut()
        .insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    Ok(r)
}

/// Signs out: ends the session and clears its cookie.
#[utoipa::path(delete, path = "/api/v1/session", tag = "console",
    responses((status = 204, description = "signed out (also when there was no session)",
               headers(("Set-Cookie" = String, description = "the cleared cookie"))),
              (status = 403, description = "`cross_origin`", body = ErrorBody)))]
pub async fn sign_out(
    State(d): State<Arc<Daemon>>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    if headers.contains_key(header::ORIGIN) && !crate::session::same_origin(&headers) {
        return Err(ApiError::coded(
            "cross_origin",
            "sign out from the console's own page",
        ));
    }
    if let Some(id) = session_of(&headers) {
        d.sessions.close(id);
    }
    let mut r = StatusCode::NO_CONTENT.into_response();
    r.headers_mut().insert(
        header::SET_COOKIE,
        HeaderValue::from_str(&format!(
            "{COOKIE}=; HttpOnly; SameSite=Strict; Path=/; Max-Age=0"
        ))
        .map_err(|e| ApiError::internal(e.to_string()))?,
    );
    Ok(r)
}
