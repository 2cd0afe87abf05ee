//! [`MockStage`] (mechanics: [`StageModel`](crate::StageModel)): an XY stage with travel limits, a
//! speed, and homing before moves; on a painting it carries the camera's
//! window ([`WindowHandle`](crate::WindowHandle)).

use std::sync::Arc;

use lamina_drivers::{DeviceInfo, DeviceRole, DriverError, Position, Result, Stage, StageLimits};

use crate::info::info;
use crate::state::{STAGE, Shared};

/// The simulated stage (from [`MockRig::stage`](crate::MockRig::stage)).
///
/// `home` drives to `(0, 0)`; `move_to` needs a homed stage
/// (`InvalidState`) and a target within the travel (`InvalidSetting`). Both
/// take `max(|Δx|, |Δy|) / speed` of rig time (scaled real waiting, or none
/// with `time_scale = 0`), at most the travel over the speed: that is their
/// bound. When the travel is over, the rig's
/// [`window`](crate::MockRig::window) is set to the arrival (the stage
/// position is where the field of view's top-left corner is on a painting).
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
        st.window.set_position_mm(to);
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

    /// The model's travel and speed; it reaches full speed at once (an
    /// acceleration no move notices).
    fn limits(&self) -> Option<StageLimits> {
        let model = &self.shared.scene.stage;
        Some(StageLimits {
            range_mm: [model.x_range_mm, model.y_range_mm],
            max_speed_mm_s: [model.speed_mm_s; 2],
            acceleration_mm_s2: [1e9; 2],
        })
    }
}
