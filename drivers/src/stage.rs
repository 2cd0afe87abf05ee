//! The [`Stage`] role: an XY stage that moves the object under the rig.

use serde::{Deserialize, Serialize};

use crate::error::Result;
use crate::info::{DeviceInfo, Selector};

/// Lists and opens stages of one backend.
pub trait StageFactory: Send + Sync {
    /// Backend name, as used in selectors.
    fn backend(&self) -> &'static str;
    /// The stages this backend can see now.
    fn list(&self) -> Result<Vec<DeviceInfo>>;
    /// What this backend sees, including devices it cannot open and why.
    /// The default wraps [`list`](Self::list); backends that can tell a
    /// device they may not open (permission, busy) override it.
    fn discover(&self) -> crate::Discovery {
        crate::Discovery::from_list(crate::DeviceRole::Stage, self.backend(), self.list())
    }
    /// Opens the stage `selector` names.
    fn open(&self, selector: &Selector) -> Result<Box<dyn Stage>>;
}

/// Where the stage is.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Position {
    /// `[x, y]` in millimetres from home.
    pub xy_mm: [f64; 2],
    /// Whether the stage has been homed since power-on (positions are only
    /// meaningful if so).
    pub homed: bool,
}

/// What a stage is doing, as [`Stage::status`] reports it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StageState {
    /// At rest, ready for a move.
    Idle,
    /// Moving (a move that outlived its call, e.g. after a timeout).
    Moving,
    /// Running its homing cycle.
    Homing,
    /// Motion paused (feed hold, safety door), not at its target.
    Held,
    /// Stopped by an alarm: it refuses motion until reset and homed.
    Alarm,
}

/// A stage's state, position and alarm ([`Stage::status`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StageStatus {
    /// What it is doing.
    pub state: StageState,
    /// Where it is, as [`Stage::position`] reports it.
    pub position: Position,
    /// The alarm it is in (number and meaning), if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub alarm: Option<String>,
    /// Limit or home switches engaged now (`X`, `Y`, …).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub switches: Vec<String>,
}

/// Where a stage can go and how fast ([`Stage::limits`]), for checking a
/// scan plan and estimating its duration.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct StageLimits {
    /// Reachable `[min, max]` of x and y, mm, in the frame of [`Position`].
    pub range_mm: [[f64; 2]; 2],
    /// Top speed of x and y, mm/s.
    pub max_speed_mm_s: [f64; 2],
    /// Acceleration of x and y, mm/s².
    pub acceleration_mm_s2: [f64; 2],
}

impl StageLimits {
    /// Whether `xy_mm` is within [`range_mm`](Self::range_mm).
    pub fn contains(&self, xy_mm: [f64; 2]) -> bool {
        (0..2).all(|i| xy_mm[i] >= self.range_mm[i][0] && xy_mm[i] <= self.range_mm[i][1])
    }

    /// How long a straight move from `from` to `to` takes from rest to
    /// rest, in seconds: a trapezoidal speed profile along the line whose
    /// top speed and acceleration are limited so that no axis exceeds its
    /// own (as GRBL's planner does). Settling and status polling come on
    /// top.
    pub fn move_seconds(&self, from: [f64; 2], to: [f64; 2]) -> f64 {
        let delta = [to[0] - from[0], to[1] - from[1]];
        let length = delta[0].hypot(delta[1]);
        if !(length > 0.0) {
            return 0.0;
        }
        let (mut speed, mut accel) = (f64::INFINITY, f64::INFINITY);
        for (i, d) in delta.iter().enumerate() {
            let share = d.abs() / length;
            if share > 0.0 {
                speed = speed.min(self.max_speed_mm_s[i] / share);
                accel = accel.min(self.acceleration_mm_s2[i] / share);
            }
        }
        if length >= speed * speed / accel {
            length / speed + speed / accel
        } else {
            2.0 * (length / accel).sqrt()
        }
    }
}

/// An XY stage, owned by one thread. Every call returns once the motion is
/// complete or its internal timeout (set at open) expired.
///
/// The methods after [`position`](Self::position) have defaults for stages
/// that have nothing more to say (the mock stage): a stage whose calls
/// always finish their motion is idle between them, has nothing to stop or
/// unlock, and need not report limits.
pub trait Stage: Send {
    /// What this stage is.
    fn info(&self) -> DeviceInfo;
    /// Drives to the home switches and zeroes the position.
    fn home(&mut self) -> Result<Position>;
    /// Moves to `xy_mm` and waits until settled.
    fn move_to(&mut self, xy_mm: [f64; 2]) -> Result<Position>;
    /// Reads the current position.
    fn position(&mut self) -> Result<Position>;
    /// Reads what the stage is doing, where it is, and its alarm if any.
    /// The default: idle at [`position`](Self::position).
    fn status(&mut self) -> Result<StageStatus> {
        Ok(StageStatus {
            state: StageState::Idle,
            position: self.position()?,
            alarm: None,
            switches: Vec::new(),
        })
    }
    /// Stops any motion (decelerating, so the position stays known) and
    /// returns once the stage is at rest. The default does nothing.
    fn stop(&mut self) -> Result<()> {
        Ok(())
    }
    /// Clears an alarm lock so the controller accepts commands again,
    /// without homing: the position stays untrusted until
    /// [`home`](Self::home). The default does nothing.
    fn unlock(&mut self) -> Result<()> {
        Ok(())
    }
    /// Where the stage can go and how fast, when it knows. The default:
    /// unknown.
    fn limits(&self) -> Option<StageLimits> {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn move_time_follows_the_trapezoid_of_the_limiting_axis() {
        let limits = StageLimits {
            range_mm: [[0.0, 300.0], [0.0, 200.0]],
            max_speed_mm_s: [10.0, 5.0],
            acceleration_mm_s2: [100.0, 50.0],
        };
        // Along x: reaches 10 mm/s after 0.1 s; 100 mm take 10 s + 0.1 s.
        assert!((limits.move_seconds([0.0, 0.0], [100.0, 0.0]) - 10.1).abs() < 1e-9);
        // Along y the slower axis limits: 5 mm/s, 50 mm/s².
        assert!((limits.move_seconds([0.0, 0.0], [0.0, 100.0]) - 20.1).abs() < 1e-9);
        // Too short to reach top speed: 2 √(d / a).
        assert!((limits.move_seconds([0.0, 0.0], [0.25, 0.0]) - 0.1).abs() < 1e-9);
        assert_eq!(limits.move_seconds([1.0, 1.0], [1.0, 1.0]), 0.0);
        assert!(limits.contains([300.0, 0.0]));
        assert!(!limits.contains([300.1, 0.0]));
        assert!(!limits.contains([f64::NAN, 0.0]));
    }
}
