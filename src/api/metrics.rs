//! `GET /metrics` (prometheus-client): captures by state, frames, re-takes,
//! the show-to-grab frame latency histogram, and what event streams cost:
//! followers now and reads of stored events.
//!
//! The format follows `Accept`: OpenMetrics 1.0.0 when the scraper asks for
//! it (Prometheus does, by preference), otherwise the classic Prometheus
//! text format 0.0.4 (curl, older scrapers and parsers that read a counter
//! under the name its `# TYPE` line gives).

use std::sync::Arc;

use axum::http::{HeaderMap, HeaderValue, header};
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

    /// The current figures, in the format `accept` prefers.
    pub async fn render(&self, d: Arc<Daemon>, accept: &HeaderMap) -> Result<Response, ApiError> {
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
        let accept = accept
            .get_all(header::ACCEPT)
            .iter()
            .filter_map(|v| v.to_str().ok())
            .collect::<Vec<_>>()
            .join(",");
        let (content_type, body) = if prefers_openmetrics(&accept) {
            (OPENMETRICS, text)
        } else {
            (CLASSIC_TEXT, classic_text(&text))
        };
        Ok((
            [(header::CONTENT_TYPE, HeaderValue::from_static(content_type))],
            body,
        )
            .into_response())
    }
}

const OPENMETRICS: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";
const CLASSIC_TEXT: &str = "text/plain; version=0.0.4; charset=utf-8";

/// Whether an `Accept` value ranks OpenMetrics above the classic text
/// format (RFC 9110 §12.5.1 q-values; a missing or empty header, `*/*` and
/// `text/plain` get the classic format). Hand-written: the two media types
/// are all this route offers, and no well-kept crate negotiates `Accept`
/// without a web framework of its own.
fn prefers_openmetrics(accept: &str) -> bool {
    let mut openmetrics = 0.0f64;
    let mut classic = 0.0f64;
    for range in accept.split(',') {
        let mut parts = range.split(';').map(str::trim);
        let media = parts.next().unwrap_or("").to_ascii_lowercase();
        let q = parts
            .filter_map(|p| p.split_once('='))
            .find(|(k, _)| k.trim().eq_ignore_ascii_case("q"))
            .and_then(|(_, v)| v.trim().parse::<f64>().ok())
            .unwrap_or(1.0)
            .clamp(0.0, 1.0);
        match media.as_str() {
            "application/openmetrics-text" => openmetrics = openmetrics.max(q),
            "text/plain" | "text/*" | "*/*" => classic = classic.max(q),
            _ => {}
        }
    }
    openmetrics > 0.0 && openmetrics > classic
}

/// The classic Prometheus text format 0.0.4 of an OpenMetrics exposition:
/// a counter family is named with its `_total` suffix in `# HELP` and
/// `# TYPE` (OpenMetrics names the family without it), `unknown` is
/// `untyped`, and there is no `# UNIT` or `# EOF`. Samples are unchanged:
/// lamina's metrics carry no timestamps, exemplars or `_created` series.
fn classic_text(openmetrics: &str) -> String {
    let counters: std::collections::HashSet<&str> = openmetrics
        .lines()
        .filter_map(|l| l.strip_prefix("# TYPE "))
        .filter_map(|rest| rest.split_once(' '))
        .filter(|(_, kind)| kind.trim() == "counter")
        .map(|(name, _)| name)
        .collect();
    let mut out = String::with_capacity(openmetrics.len());
    for line in openmetrics.lines() {
        if line == "# EOF" || line.starts_with("# UNIT ") {
            continue;
        }
        let rewritten = ["# HELP ", "# TYPE "].iter().find_map(|prefix| {
            let rest = line.strip_prefix(prefix)?;
            let (name, tail) = rest.split_once(' ').unwrap_or((rest, ""));
            let tail = if *prefix == "# TYPE " && tail.trim() == "unknown" {
                "untyped"
            } else {
                tail
            };
            let name = if counters.contains(name) {
                format!("{name}_total")
            } else {
                name.to_string()
            };
            Some(format!("{prefix}{name} {tail}"))
        });
        out.push_str(rewritten.as_deref().unwrap_or(line));
        out.push('\n');
    }
    out
}

#[cfg(test)]
mod tests {
    use super::{classic_text, prefers_openmetrics};

    #[test]
    fn accept_picks_the_format() {
        // What Prometheus 2.x/3.x sends.
        assert!(prefers_openmetrics(
            "application/openmetrics-text;version=1.0.0;q=0.5,application/openmetrics-text;version=0.0.1;q=0.4,text/plain;version=0.0.4;q=0.3,*/*;q=0.2"
        ));
        assert!(prefers_openmetrics("application/openmetrics-text"));
        assert!(!prefers_openmetrics(""));
        assert!(!prefers_openmetrics("*/*"));
        assert!(!prefers_openmetrics("text/plain;version=0.0.4"));
        assert!(!prefers_openmetrics(
            "text/plain;q=0.9, application/openmetrics-text;q=0.5"
        ));
        assert!(!prefers_openmetrics("application/openmetrics-text;q=0"));
    }

    #[test]
    fn classic_text_names_counters_with_their_suffix() {
        let om = "# HELP lamina_frames Frames accepted.\n# TYPE lamina_frames counter\nlamina_frames_total 6\n# HELP lamina_seconds Age.\n# TYPE lamina_seconds gauge\n# UNIT lamina_seconds seconds\nlamina_seconds 2\n# TYPE lamina_odd unknown\nlamina_odd 1\n# EOF\n";
        assert_eq!(
            classic_text(om),
            "# HELP lamina_frames_total Frames accepted.\n# TYPE lamina_frames_total counter\nlamina_frames_total 6\n# HELP lamina_seconds Age.\n# TYPE lamina_seconds gauge\nlamina_seconds 2\n# TYPE lamina_odd untyped\nlamina_odd 1\n"
        );
    }
}
