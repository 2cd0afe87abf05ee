//! `GET /api/v1/captures/{id}/events` and `GET /api/v1/jobs/{id}/events`:
//! the job's events as Server-Sent Events,
//! replayable. Each event's SSE id is its store sequence number; a client
//! that reconnects with `Last-Event-ID` (or `?after=N`) gets everything after
//! it. The stream ends after the event that puts the job in a final state.
//!
//! A follower subscribes to the store's broadcast of committed events
//! ([`Store::subscribe`](crate::store::Store::subscribe)) before it reads
//! the backlog from the database, then follows the broadcast: once caught
//! up it costs the database nothing, however many followers there are. One
//! that falls behind the broadcast reads what it missed from the database.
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
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct EventsQuery {
    /// Replay events after this sequence number (like `Last-Event-ID`).
    #[param(minimum = 0, maximum = 9_223_372_036_854_775_807_u64)]
    pub after: Option<u64>,
}

/// Events read from the database per query of a replay.
const BACKLOG_PAGE: u64 = 256;

/// Where a follower is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    /// Reading stored events (a replay, or catching up after a lag).
    Backlog,
    /// Caught up: following the store's broadcast, touching no database.
    Live,
    /// The stream has ended.
    Done,
}

struct Cursor {
    daemon: Arc<Daemon>,
    id: JobId,
    after: u64,
    rx: broadcast::Receiver<Arc<Event>>,
    phase: Phase,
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
    params(("id" = String, Path, pattern = "^[a-z0-9-]{1,64}$", description = "job id"), EventsQuery, ("Last-Event-ID" = Option<u64>, Header, maximum = 9_223_372_036_854_775_807_u64, description = "resume after this event (the `id:` of the last event received)")),
    responses((status = 200, content_type = "text/event-stream", body = String), (status = 404, body = super::error::ErrorBody)))]
pub async fn stream(
    State(d): State<Arc<Daemon>>,
    Path(id): Path<String>,
    query: Result<Query<EventsQuery>, axum::extract::rejection::QueryRejection>,
    headers: HeaderMap,
) -> Result<Sse<impl Stream<Item = Result<SseEvent, Infallible>>>, ApiError> {
    let Query(query) = query?;
    resume_point(&query, &headers)?;
    // Subscribe before reading the backlog, so nothing falls in between.
    let rx = d.store.subscribe();
    let record = load(&d, &id).await?;
    Ok(stream_of(d, record, rx, query, &headers))
}

/// Stream the events of a job of any kind (a calibration's state changes,
/// `calibration_frame` and `retake` events).
#[utoipa::path(get, path = "/api/v1/jobs/{id}/events",
    params(("id" = String, Path, pattern = "^[a-z0-9-]{1,64}$", description = "job id"), EventsQuery, ("Last-Event-ID" = Option<u64>, Header, maximum = 9_223_372_036_854_775_807_u64, description = "resume after this event (the `id:` of the last event received)")),
    responses((status = 200, content_type = "text/event-stream", body = String), (status = 404, body = super::error::ErrorBody)))]
pub async fn stream_job(
    State(d): State<Arc<Daemon>>,
    Path(id): Path<String>,
    query: Result<Query<EventsQuery>, axum::extract::rejection::QueryRejection>,
    headers: HeaderMap,
) -> Result<Sse<impl Stream<Item = Result<SseEvent, Infallible>>>, ApiError> {
    let Query(query) = query?;
    resume_point(&query, &headers)?;
    let rx = d.store.subscribe();
    let record = load_job(&d, &id).await?;
    Ok(stream_of(d, record, rx, query, &headers))
}

/// Stream a scan's events: its state changes, each tile's journal step
/// (`tile`), `scan_progress` (tiles done of total, ETA) and the `depths`
/// it selected.
#[utoipa::path(get, path = "/api/v1/scans/{id}/events",
    params(("id" = String, Path, pattern = "^[a-z0-9-]{1,64}$", description = "job id"), EventsQuery, ("Last-Event-ID" = Option<u64>, Header, maximum = 9_223_372_036_854_775_807_u64, description = "resume after this event (the `id:` of the last event received)")),
    responses((status = 200, content_type = "text/event-stream", body = String), (status = 404, body = super::error::ErrorBody)))]
pub async fn stream_scan(
    state: State<Arc<Daemon>>,
    id: Path<String>,
    query: Result<Query<EventsQuery>, axum::extract::rejection::QueryRejection>,
    headers: HeaderMap,
) -> Result<Sse<impl Stream<Item = Result<SseEvent, Infallible>>>, ApiError> {
    stream_job(state, id, query, headers).await
}

/// The event sequence number to resume after: `Last-Event-ID`, else
/// `?after=`, else 0. Either must be a whole number the job index can hold
/// (0 to 2^63 − 1): anything else is `400 invalid_query`, never read as 0.
fn resume_point(query: &EventsQuery, headers: &HeaderMap) -> Result<u64, ApiError> {
    const MAX: u64 = i64::MAX as u64;
    let invalid = |what: &str, value: &str| {
        let value: String = value.chars().take(40).collect();
        ApiError::coded(
            "invalid_query",
            format!("{what} must be an event sequence number, 0 to {MAX}; got '{value}'"),
        )
    };
    if let Some(v) = headers.get("last-event-id") {
        let text = v
            .to_str()
            .map_err(|_| invalid("Last-Event-ID", "(not ASCII)"))?;
        return match text.trim().parse::<u64>() {
            Ok(n) if n <= MAX => Ok(n),
            _ => Err(invalid("Last-Event-ID", text)),
        };
    }
    match query.after {
        Some(n) if n > MAX => Err(invalid("after", &n.to_string())),
        Some(n) => Ok(n),
        None => Ok(0),
    }
}

fn stream_of(
    d: Arc<Daemon>,
    record: crate::store::JobRecord,
    rx: broadcast::Receiver<Arc<Event>>,
    query: EventsQuery,
    headers: &HeaderMap,
) -> Sse<impl Stream<Item = Result<SseEvent, Infallible>> + use<>> {
    let after = resume_point(&query, headers).unwrap_or(0);
    let cursor = Cursor {
        daemon: d,
        id: record.id,
        after,
        rx,
        phase: Phase::Backlog,
    };
    let batches = stream::unfold(cursor, |mut c| async move {
        loop {
            match c.phase {
                Phase::Done => return None,
                Phase::Backlog => match c.read_backlog().await {
                    Some(batch) => return Some((stream::iter(batch), c)),
                    None if c.phase == Phase::Done => return None,
                    None => {}
                },
                Phase::Live => {
                    // The daemon is stopping: what is already published,
                    // then say so and end, so the server's shutdown is not
                    // held up; the client resumes with `Last-Event-ID` once
                    // the daemon is back.
                    if c.daemon.shutting_down.load(Ordering::SeqCst) {
                        return Some((stream::iter(c.close_for_shutdown()), c));
                    }
                    let daemon = c.daemon.clone();
                    tokio::select! {
                        r = c.rx.recv() => match r {
                            Ok(e) if e.job == c.id && e.seq > c.after => {
                                c.after = e.seq;
                                if is_final(&e, false) {
                                    c.phase = Phase::Done;
                                }
                                return Some((stream::iter(vec![to_sse(&e)]), c));
                            }
                            Ok(_) => {}
                            // Fell behind the broadcast: the database has
                            // what was missed.
                            Err(broadcast::error::RecvError::Lagged(_)) => c.phase = Phase::Backlog,
                            Err(broadcast::error::RecvError::Closed) => return None,
                        },
                        () = daemon.stopped() => {}
                    }
                }
            }
        }
    })
    .flatten();
    Sse::new(batches).keep_alive(KeepAlive::new().interval(Duration::from_secs(15)))
}

impl Cursor {
    /// One read of the stored events after `after` (at most a page): the
    /// replay of a client that (re)connects, or what a follower that lagged
    /// behind the broadcast missed. Switches to following the broadcast once
    /// the read comes back short, and ends the stream on the job's final
    /// event (or if it is settled with nothing more to send). `None`: no
    /// events to send.
    async fn read_backlog(&mut self) -> Option<Vec<Result<SseEvent, Infallible>>> {
        // Read the state before the events: a job is final only after its
        // last event is stored (same transaction), so if it was final
        // before this read, the read saw everything.
        let (d, id, after) = (self.daemon.clone(), self.id.clone(), self.after);
        let read = blocking(move || {
            let state = d.store.get(&id)?.map(|r| r.state);
            Ok((state, d.store.events_after(&id, after, BACKLOG_PAGE)?))
        })
        .await;
        let Ok((state, events)) = read else {
            self.phase = Phase::Done;
            return None;
        };
        let complete = (events.len() as u64) < BACKLOG_PAGE;
        if complete {
            self.phase = if state.is_none_or(settled) && events.is_empty() {
                Phase::Done
            } else {
                Phase::Live
            };
        }
        if events.is_empty() {
            return None;
        }
        self.after = events.last().map_or(self.after, |e| e.seq);
        let last = events.len() - 1;
        let mut out = Vec::with_capacity(events.len());
        for (k, e) in events.iter().enumerate() {
            out.push(to_sse(e));
            let still_interrupted = state == Some(JobState::Interrupted) && complete && k == last;
            if is_final(e, still_interrupted) {
                self.phase = Phase::Done;
                break;
            }
        }
        Some(out)
    }

    /// The end of a stream the daemon's shutdown stops: this job's events
    /// already published, then the `shutdown` event.
    fn close_for_shutdown(&mut self) -> Vec<Result<SseEvent, Infallible>> {
        let mut out = Vec::new();
        while let Ok(e) = self.rx.try_recv() {
            if e.job == self.id && e.seq > self.after {
                self.after = e.seq;
                out.push(to_sse(&e));
            }
        }
        out.push(shutdown_event());
        self.phase = Phase::Done;
        out
    }
}
