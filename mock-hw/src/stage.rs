//! [`MockStage`] and its [`StageModel`]: an XY stage with travel limits, a
//! speed, and homing before moves.

use std::sync::Arc;

use lamina_drivers::{DeviceInfo, DeviceRole, DriverError, Position, Result, Stage};
use serde::{Deserialize, Serialize};

use crate::factory::info;
use crate::rig::{STAGE, Shared};

/// The simulated stage's mechanics. Every field has a default, so `[stage]`
/// may list any subset. Positions are millimetres from home, which is
/// `(0, 0)` and must lie within the travel.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StageModel {
    /// `[min, max]` travel of x, mm. Default `[0, 300]`.
    pub x_range_mm: [f64; 2],
    /// `[min, max]` travel of y, mm. Default `[0, 300]`.
    pub y_range_mm: [f64; 2],
    /// Speed of each axis (they move together), mm/s. Default 50.
    pub speed_mm_s: f64,
}

impl Default for StageModel {
    fn default() -> Self {
        Self {
            x_range_mm: [0.0, 300.0],
            y_range_mm: [0.0, 300.0],
            speed_mm_s: 50.0,
        }
    }
}

impl StageModel {
    /// Checks the ranges; on failure gives `(field, reason)`.
    pub fn validate(&self) -> Result<(), (&'static str, String)> {
        for (field, [lo, hi]) in [
            ("x_range_mm", self.x_range_mm),
            ("y_range_mm", self.y_range_mm),
        ] {
            if !(lo.is_finite() && hi.is_finite() && lo <= 0.0 && 0.0 <= hi && lo < hi) {
                return Err((
                    field,
                    format!("[{lo}, {hi}] must be finite, increasing and contain home (0)"),
                ));
            }
        }
        if !(self.speed_mm_s.is_finite() && self.speed_mm_s > 0.0) {
            return Err((
                "speed_mm_s",
                format!("{} must be a positive number", self.speed_mm_s),
            ));
        }
        Ok(())
    }

    /// Where the stage is at power-on (unhomed): the middle of the travel.
    pub fn power_on_mm(&self) -> [f64; 2] {
        [
            0.5 * (self.x_range_mm[0] + self.x_range_mm[1]),
            0.5 * (self.y_range_mm[0] + self.y_range_mm[1]),
        ]
    }

    /// Whether `xy_mm` is within the travel.
    pub fn contains(&self, xy_mm: [f64; 2]) -> bool {
        let inside = |v: f64, [lo, hi]: [f64; 2]| v.is_finite() && v >= lo && v <= hi;
        inside(xy_mm[0], self.x_range_mm) && inside(xy_mm[1], self.y_range_mm)
    }
}

/// The simulated stage (from [`MockRig::stage`](crate::MockRig::stage)).
///
/// `home` drives to `(0, 0)`; `move_to` needs a homed stage
/// (`InvalidState`) and a target within the travel (`InvalidSetting`). Both
/// take `max(|Δx|, |Δy|) / speed` of rig time (scaled real waiting, or none
/// with `time_scale = 0`), at most the travel over the speed: that is their
/// bound.
#[derive(Debug)]
pub struct MockStage {
    shared: Arc<Shared>,
}

impl MockStage {
    pub(crate) fn new(shared: Arc<Shared>) -> Self {
        Self { shared }
    }

    fn travel(&mut self, to: [f64; 2], homed: bool) -> Position {
        let speed = self.shared.scene.stage.speed_mm_s;
        let (ns, real) = {
            let st = self.shared.lock();
            let from = st.stage.xy_mm;
            let dist = (to[0] - from[0]).abs().max((to[1] - from[1]).abs());
            let ns = (dist / speed * 1e9) as u64;
            (ns, st.clock.real(ns))
        };
        if !real.is_zero() {
            std::thread::sleep(real);
        }
        let mut st = self.shared.lock();
        st.clock.advance(ns);
        st.stage.xy_mm = to;
        st.stage.homed = homed;
        Position { xy_mm: to, homed }
    }
}

impl Stage for MockStage {
    fn info(&self) -> DeviceInfo {
        info(DeviceRole::Stage)
    }

    fn home(&mut self) -> Result<Position> {
        Ok(self.travel([0.0, 0.0], true))
    }

    fn move_to(&mut self, xy_mm: [f64; 2]) -> Result<Position> {
        let model = &self.shared.scene.stage;
        if !self.shared.lock().stage.homed {
            return Err(DriverError::InvalidState {
                device: STAGE.into(),
                reason: "move before home(): positions are meaningless until homed".into(),
            });
        }
        if !model.contains(xy_mm) {
            return Err(DriverError::InvalidSetting {
                device: STAGE.into(),
                reason: format!(
                    "target ({}, {}) mm is outside the travel x {:?}, y {:?} mm",
                    xy_mm[0], xy_mm[1], model.x_range_mm, model.y_range_mm
                ),
            });
        }
        Ok(self.travel(xy_mm, true))
    }

    fn position(&mut self) -> Result<Position> {
        let st = self.shared.lock();
        Ok(Position {
            xy_mm: st.stage.xy_mm,
            homed: st.stage.homed,
        })
    }
}
