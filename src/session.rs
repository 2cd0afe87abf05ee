//! Browser sessions of the console: the operator signs in once with the API
//! token (`POST /api/v1/session`) and gets a random session id in an
//! `HttpOnly`, `SameSite=Strict` cookie, which the API then accepts in place
//! of `Authorization: Bearer` (an `EventSource` cannot send headers). The
//! ids live in memory only: a restart signs every browser out.

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// The cookie's name.
pub const COOKIE: &str = "lamina_session";
/// How long a session lasts after sign-in.
pub const LIFETIME: Duration = Duration::from_secs(12 * 3600);
/// Most sessions kept at once; signing in beyond it ends the oldest.
const MOST: usize = 64;

/// The signed-in sessions, by id.
#[derive(Debug, Default)]
pub struct Sessions {
    started: Mutex<HashMap<String, Instant>>,
}

impl Sessions {
    /// A new session's id: 32 bytes of the operating system's randomness
    /// through `rand`'s thread generator (a CSPRNG), in hex.
    pub fn open(&self) -> String {
        use rand::RngCore;
        let mut bytes = [0u8; 32];
        rand::rng().fill_bytes(&mut bytes);
        let id: String = bytes.iter().map(|b| format!("{b:02x}")).collect();
        let mut started = self.started.lock().expect("sessions lock");
        started.retain(|_, at| at.elapsed() < LIFETIME);
        if started.len() >= MOST
            && let Some(oldest) = started
                .iter()
                .min_by_key(|(_, at)| **at)
                .map(|(id, _)| id.clone())
        {
            started.remove(&oldest);
        }
        started.insert(id.clone(), Instant::now());
        id
    }

    /// Whether `id` is a live session (compared in constant time).
    pub fn is_live(&self, id: &str) -> bool {
        let started = self.started.lock().expect("sessions lock");
        started.iter().fold(false, |found, (known, at)| {
            found | (constant_time_eq(known.as_bytes(), id.as_bytes()) && at.elapsed() < LIFETIME)
        })
    }

    /// Ends session `id` (signing out).
    pub fn close(&self, id: &str) {
        self.started.lock().expect("sessions lock").remove(id);
    }
}

/// The session id in a `Cookie` header value, if it carries ours.
pub fn from_cookie_header(value: &str) -> Option<&str> {
    value
        .split(';')
        .filter_map(|pair| pair.trim().split_once('='))
        .find(|(name, _)| *name == COOKIE)
        .map(|(_, v)| v.trim().trim_matches('"'))
        .filter(|v| !v.is_empty())
}

/// Whether the request's `Origin` is the daemon's own (same scheme, host
/// and port as the `Host` it was sent to): what a write on a session
/// cookie must show, so that no other page can post with the cookie.
pub fn same_origin(headers: &axum::http::HeaderMap) -> bool {
    let origin = headers
        .get(axum::http::header::ORIGIN)
        .and_then(|v| v.to_str().ok());
    let host = headers
        .get(axum::http::header::HOST)
        .and_then(|v| v.to_str().ok());
    match (origin, host) {
        (Some(origin), Some(host)) => origin
            .strip_prefix("http://")
            .or_else(|| origin.strip_prefix("https://"))
            .is_some_and(|authority| authority.eq_ignore_ascii_case(host.trim())),
        _ => false,
    }
}

/// Compares in time independent of where the strings differ.
pub fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_opened_session_is_live_until_closed() {
        let s = Sessions::default();
        let id = s.open();
        assert_eq!(id.len(), 64);
        assert!(s.is_live(&id));
        assert!(!s.is_live(&id[..63]));
        assert!(!s.is_live(""));
        assert_ne!(s.open(), id, "ids are random");
        s.close(&id);
        assert!(!s.is_live(&id));
    }

    #[test]
    fn sessions_beyond_the_most_end_the_oldest() {
        let s = Sessions::default();
        let first = s.open();
        for _ in 0..MOST {
            s.open();
        }
        assert!(!s.is_live(&first));
        assert_eq!(s.started.lock().unwrap().len(), MOST);
    }

    #[test]
    fn the_cookie_is_found_among_others() {
        assert_eq!(
            from_cookie_header("a=1; lamina_session=abc; b=2"),
            Some("abc")
        );
        assert_eq!(from_cookie_header("lamina_session_x=abc"), None);
        assert_eq!(from_cookie_header("lamina_session="), None);
    }
}
