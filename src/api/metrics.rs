//! `GET /metrics` in the Prometheus text format (prometheus-client): captures
//! by state, frames, re-takes, the show-to-grab frame latency histogram, and
//! what event streams cost: followers now and reads of stored events.

use std::sync::Arc;

use axum::http::{HeaderValue, header};
use axum::response::{IntoResponse, Response};
use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::registry::Registry;

use super::error::ApiError;
use crate::daemon::Daemon;
use crate::store::JobState;

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct StateLabel {
    state: String,
}

/// The registry, built once at start.
pub struct Exporter {
    registry: Registry,
    captures: Family<StateLabel, Gauge>,
    followers: Gauge,
    event_reads: Gauge,
}

impl std::fmt::Debug for Exporter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Exporter")
    }
}

impl Exporter {
    /// Registers the daemon's metrics.
    pub fn new(d: &Daemon) -> Self {
        let mut registry = Registry::with_prefix("lamina");
        let captures = Family::<StateLabel, Gauge>::default();
        registry.register("captures", "Captures by state", captures.clone());
        registry.register("frames", "Frames accepted", d.metrics.frames.clone());
        registry.register("retakes", "Stack re-takes", d.metrics.retakes.clone());
        registry.register(
            "frame_latency_seconds",
            "Time from show to frame grabbed",
            d.metrics.frame_latency.0.clone(),
        );
        let followers = Gauge::default();
        registry.register(
            "event_followers",
            "Live subscribers of the store's event broadcast now (event streams, calibration requests waiting for their job)",
            followers.clone(),
        );
        let event_reads = Gauge::default();
        registry.register(
            "store_event_reads",
            "Reads of stored events since start (replays and followers that fell behind; a follower that keeps up reads none)",
            event_reads.clone(),
        );
        Self {
            registry,
            captures,
            followers,
            event_reads,
        }
    }

    /// The current figures.
    pub async fn render(&self, d: Arc<Daemon>) -> Result<Response, ApiError> {
        self.followers.set(d.store.followers() as i64);
        self.event_reads.set(d.store.event_reads() as i64);
        let counts = tokio::task::spawn_blocking(move || d.store.counts_by_state())
            .await
            .map_err(|e| ApiError::internal(e.to_string()))??;
        for s in JobState::ALL {
            self.captures
                .get_or_create(&StateLabel {
                    state: s.as_str().to_string(),
                })
                .set(counts.get(&s).copied().unwrap_or(0) as i64);
        }
        let mut text = String::new();
        prometheus_client::encoding::text::encode(&mut text, &self.registry)
            .map_err(|e| ApiError::internal(e.to_string()))?;
        Ok((
            [(
                header::CONTENT_TYPE,
                HeaderValue::from_static(
                    "application/openmetrics-text; version=1.0.0; charset=utf-8",
                ),
            )],
            text,
        )
            .into_response())
    }
}
