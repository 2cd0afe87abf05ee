//! [`Timing`] of the simulated devices and the rig clock every timestamp
//! comes from.
//!
//! With `time_scale > 0` the rig clock is real monotonic time since the rig
//! was created divided by `time_scale` (so a simulated 10 ms readout at
//! `time_scale = 0.1` takes 1 ms of real time and 10 ms of rig time), and
//! devices really wait (sleep or a bounded condition-variable wait) for the
//! scaled durations. With `time_scale = 0` nothing waits: the rig clock is
//! virtual and advances by the simulated durations, and timeouts are
//! measured on it too (a grab whose frame would take longer than its
//! timeout fails at once and advances the clock by the timeout).

use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

/// Device timing. Every field has a default, so `[timing]` may list any
/// subset. Exposure comes from the camera configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Timing {
    /// From `show` to the pattern being on the mirror, µs.
    pub projector_latency_us: u64,
    /// Sensor readout after the exposure, µs.
    pub readout_us: u64,
    /// 1.0 = real time, 0.1 = ten times faster, 0.0 = no waiting at all
    /// (virtual clock).
    pub time_scale: f64,
}

impl Default for Timing {
    fn default() -> Self {
        Self {
            projector_latency_us: 2_000,
            readout_us: 5_000,
            time_scale: 1.0,
        }
    }
}

impl Timing {
    /// Checks the ranges; on failure gives `(field, reason)`.
    pub fn validate(&self) -> Result<(), (&'static str, String)> {
        if !(self.time_scale.is_finite() && self.time_scale >= 0.0 && self.time_scale <= 1000.0) {
            return Err((
                "time_scale",
                format!("{} must be a number in [0, 1000]", self.time_scale),
            ));
        }
        for (field, v) in [
            ("projector_latency_us", self.projector_latency_us),
            ("readout_us", self.readout_us),
        ] {
            if v > 60_000_000 {
                return Err((field, format!("{v} µs is more than a minute")));
            }
        }
        Ok(())
    }
}

/// The rig clock (see the module doc).
#[derive(Debug)]
pub(crate) struct RigClock {
    origin: Instant,
    scale: f64,
    virtual_ns: u64,
}

impl RigClock {
    pub(crate) fn new(scale: f64) -> Self {
        Self {
            origin: Instant::now(),
            scale,
            virtual_ns: 0,
        }
    }

    /// Whether time is virtual (`time_scale = 0`).
    pub(crate) fn is_virtual(&self) -> bool {
        self.scale <= 0.0
    }

    /// Rig time now, ns.
    pub(crate) fn now_ns(&self) -> u64 {
        if self.is_virtual() {
            self.virtual_ns
        } else {
            (self.origin.elapsed().as_nanos() as f64 / self.scale) as u64
        }
    }

    /// Moves a virtual clock forward by `ns` (no-op on a real one).
    pub(crate) fn advance(&mut self, ns: u64) {
        if self.is_virtual() {
            self.virtual_ns = self.virtual_ns.saturating_add(ns);
        }
    }

    /// Moves a virtual clock forward to `ns` if it is behind.
    pub(crate) fn advance_to(&mut self, ns: u64) {
        if self.is_virtual() {
            self.virtual_ns = self.virtual_ns.max(ns);
        }
    }

    /// Real time that `ns` of rig time takes.
    pub(crate) fn real(&self, ns: u64) -> Duration {
        Duration::from_secs_f64(ns as f64 * 1e-9 * self.scale.max(0.0))
    }

    /// Rig time that the real duration `d` covers (virtual: `d` itself).
    pub(crate) fn sim_ns(&self, d: Duration) -> u64 {
        let ns = d.as_nanos().min(u128::from(u64::MAX)) as u64;
        if self.is_virtual() {
            ns
        } else {
            (ns as f64 / self.scale) as u64
        }
    }
}

/// Whether a step of `sim_ns` rig time fits in the caller's `timeout`.
pub(crate) fn fits(clock: &RigClock, sim_ns: u64, timeout: Duration) -> bool {
    if clock.is_virtual() {
        u128::from(sim_ns) <= timeout.as_nanos()
    } else {
        clock.real(sim_ns) <= timeout
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn virtual_clock_only_moves_when_told() {
        let mut c = RigClock::new(0.0);
        assert_eq!(c.now_ns(), 0);
        c.advance(5);
        c.advance_to(3);
        assert_eq!(c.now_ns(), 5);
        c.advance_to(10);
        assert_eq!(c.now_ns(), 10);
        assert_eq!(c.real(1_000_000), Duration::ZERO);
        assert!(fits(&c, 1_000, Duration::from_micros(1)));
        assert!(!fits(&c, 1_001, Duration::from_micros(1)));
    }

    #[test]
    fn scaled_clock_runs_faster() {
        let c = RigClock::new(0.5);
        assert_eq!(c.real(2_000_000_000), Duration::from_secs(1));
        assert_eq!(c.sim_ns(Duration::from_secs(1)), 2_000_000_000);
        let a = c.now_ns();
        assert!(c.now_ns() >= a);
    }

    #[test]
    fn timing_validation() {
        let bad = Timing {
            time_scale: -1.0,
            ..Timing::default()
        };
        assert_eq!(bad.validate().unwrap_err().0, "time_scale");
        assert!(Timing::default().validate().is_ok());
    }
}
