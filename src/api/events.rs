//! `GET /api/v1/captures/{id}/events` and `GET /api/v1/jobs/{id}/events`:
//! the job's events as Server-Sent Events,
//! replayable. Each event's SSE id is its store sequence number; a client
//! that reconnects with `Last-Event-ID` (or `?after=N`) gets everything after
//! it. The stream ends after the event that puts the job in a final state.
//!
//! Live delivery and replay are one loop: read what is new from the store,
//! send it, then wait for the daemon's notification that this job has more.
//! On shutdown the stream ends with a `shutdown` event.

use std::convert::Infallible;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use axum::extract::{Path, Query, State};
use axum::http::HeaderMap;
use axum::response::sse::{Event as SseEvent, KeepAlive, Sse};
use futures_util::stream::{self, Stream, StreamExt};
use serde::Deserialize;
use tokio::sync::broadcast;

use super::error::ApiError;
use super::load::{blocking, load, load_job};
use crate::daemon::Daemon;
use crate::store::{Event, JobId, JobState};

/// Query of the events route.
#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[serde(deny_unknown_fields)]
pub struct EventsQuery {
    /// Replay events after this sequence number (like `Last-Event-ID`).
    pub after: Option<u64>,
}

struct Cursor {
    daemon: Arc<Daemon>,
    id: JobId,
    after: u64,
    rx: broadcast::Receiver<String>,
    finished: bool,
}

/// Whether a follower's stream ends with `e`: a terminal state, or the
/// `interrupted` the job is still in (nothing changes it while this daemon
/// runs; an earlier `interrupted` of a job that was requeued is not the
/// end). `still_interrupted`: the job is `interrupted` now and `e` is its
/// last event.
fn is_final(e: &Event, still_interrupted: bool) -> bool {
    e.kind == "state"
        && e.data["state"]
            .as_str()
            .and_then(|s| s.parse::<JobState>().ok())
            .is_some_and(|s| s.is_terminal() || (s == JobState::Interrupted && still_interrupted))
}

/// A job state a follower waits no longer in.
fn settled(state: JobState) -> bool {
    state.is_terminal() || state == JobState::Interrupted
}

fn to_sse(e: &Event) -> Result<SseEvent, Infallible> {
    let mut data = e.data.clone();
    if let Some(obj) = data.as_object_mut() {
        obj.insert("at".into(), e.at.clone().into());
    }
    Ok(SseEvent::default()
        .id(e.seq.to_string())
        .event(e.kind.clone())
        .data(data.to_string()))
}

/// The last event of a stream the daemon's shutdown ends: no id (a client
/// resuming after it gets everything after the last stored event).
fn shutdown_event() -> Result<SseEvent, Infallible> {
    Ok(SseEvent::default().event("shutdown").data(
        serde_json::json!({
            "message": "the daemon is shutting down; reconnect with Last-Event-ID once it is back"
        })
        .to_string(),
    ))
}

/// Stream a capture's events.
#[utoipa::path(get, path = "/api/v1/captures/{id}/events",
    params(("id" = String, Path), EventsQuery, ("Last-Event-ID" = Option<u64>, Header, description = "resume after this event")),
    responses((status = 200, content_type = "text/event-stream", body = String), (status = 404, body = super::error::ErrorBody)))]
pub async fn stream(
    State(d): State<Arc<Daemon>>,
    Path(id): Path<String>,
    query: Result<Query<EventsQuery>, axum::extract::rejection::QueryRejection>,
    headers: HeaderMap,
) -> Result<Sse<impl Stream<Item = Result<SseEvent, Infallible>>>, ApiError> {
    let Query(query) = query?;
    // Subscribe before reading the backlog, so nothing falls in between.
    let rx = d.notify.subscribe();
    let record = load(&d, &id).await?;
    Ok(stream_of(d, record, rx, query, &headers))
}

/// Stream the events of a job of any kind (a calibration's state changes,
/// `calibration_frame` and `retake` events).
#[utoipa::path(get, path = "/api/v1/jobs/{id}/events",
    params(("id" = String, Path), EventsQuery, ("Last-Event-ID" = Option<u64>, Header, description = "resume after this event")),
    responses((status = 200, content_type = "text/event-stream", body = String), (status = 404, body = super::error::ErrorBody)))]
pub async fn stream_job(
    State(d): State<Arc<Daemon>>,
    Path(id): Path<String>,
    query: Result<Query<EventsQuery>, axum::extract::rejection::QueryRejection>,
    headers: HeaderMap,
) -> Result<Sse<impl Stream<Item = Result<SseEvent, Infallible>>>, ApiError> {
    let Query(query) = query?;
    let rx = d.notify.subscribe();
    let record = load_job(&d, &id).await?;
    Ok(stream_of(d, record, rx, query, &headers))
}

fn stream_of(
    d: Arc<Daemon>,
    record: crate::store::JobRecord,
    rx: broadcast::Receiver<String>,
    query: EventsQuery,
    headers: &HeaderMap,
) -> Sse<impl Stream<Item = Result<SseEvent, Infallible>> + use<>> {
    let after = headers
        .get("last-event-id")
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.trim().parse::<u64>().ok())
        .or(query.after)
        .unwrap_or(0);
    let cursor = Cursor {
        daemon: d,
        id: record.id,
        after,
        rx,
        finished: false,
    };
    let batches = stream::unfold(cursor, |mut c| async move {
        loop {
            if c.finished {
                return None;
            }
            // Read the state before the events: a job is final only after
            // its last event is stored (same transaction), so if it was
            // final before this read, the read saw everything.
            let (d, id, after) = (c.daemon.clone(), c.id.clone(), c.after);
            let read = blocking(move || {
                let state = d.store.get(&id)?.map(|r| r.state);
                Ok((state, d.store.events_after(&id, after, 256)?))
            })
            .await;
            let Ok((state, events)) = read else {
                return None;
            };
            let final_before = state.is_none_or(settled);
            if !events.is_empty() {
                c.after = events.last().map_or(c.after, |e| e.seq);
                let complete = events.len() < 256;
                let last = events.len() - 1;
                let mut out = Vec::with_capacity(events.len());
                for (k, e) in events.iter().enumerate() {
                    out.push(to_sse(e));
                    let still_interrupted =
                        state == Some(JobState::Interrupted) && complete && k == last;
                    if is_final(e, still_interrupted) {
                        c.finished = true;
                        break;
                    }
                }
                return Some((stream::iter(out), c));
            }
            if final_before {
                return None;
            }
            // The daemon is stopping (`lamina serve` announces it on the
            // notify channel once the flag is set): after what is stored,
            // say so and end, so the server's shutdown is not held up; the
            // client resumes with `Last-Event-ID` once the daemon is back.
            if c.daemon.shutting_down.load(Ordering::SeqCst) {
                c.finished = true;
                return Some((stream::iter(vec![shutdown_event()]), c));
            }
            loop {
                match tokio::time::timeout(Duration::from_secs(5), c.rx.recv()).await {
                    Ok(Ok(job)) if job == c.id.as_str() => break,
                    Ok(Ok(_)) if c.daemon.shutting_down.load(Ordering::SeqCst) => break,
                    Ok(Ok(_)) => continue,
                    // Lagged: we may have missed our job's news; re-read.
                    Ok(Err(broadcast::error::RecvError::Lagged(_))) => break,
                    Ok(Err(broadcast::error::RecvError::Closed)) => return None,
                    // Re-check now and then, whatever the notifications say.
                    Err(_) => break,
                }
            }
        }
    })
    .flatten();
    Sse::new(batches).keep_alive(KeepAlive::new().interval(Duration::from_secs(15)))
}
