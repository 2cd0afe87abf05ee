//! [`MockTrigger`]: the trigger board, counting pulses and exposing a camera
//! started in hardware-trigger mode.

use std::sync::Arc;
use std::time::Duration;

use lamina_drivers::{DeviceInfo, DeviceRole, DriverError, Result, TriggerController, TriggerMode};

use crate::info::info;
use crate::state::{Shared, TRIGGER};

/// The simulated trigger controller (from
/// [`MockRig::trigger`](crate::MockRig::trigger)).
///
/// `fire` counts a pulse (the count is the board's, since the rig was
/// created) and, if the camera was started in [`TriggerMode::Hardware`],
/// starts an exposure after the configured delay. A camera that the pulse
/// cannot reach (disconnected) does not make `fire` fail: the board itself
/// is fine, the camera's `grab` reports the loss.
#[derive(Debug)]
pub struct MockTrigger {
    shared: Arc<Shared>,
}

impl MockTrigger {
    pub(crate) fn new(shared: Arc<Shared>) -> Self {
        Self { shared }
    }
}

impl TriggerController for MockTrigger {
    fn info(&self) -> DeviceInfo {
        info(DeviceRole::Trigger)
    }

    /// Sets the delay from the pulse to the exposure start (at most 10 s);
    /// `width` must be non-zero and is otherwise not simulated.
    fn configure(&mut self, delay: Duration, width: Duration) -> Result<()> {
        if delay > Duration::from_secs(10) || width.is_zero() {
            return Err(DriverError::InvalidSetting {
                device: TRIGGER.into(),
                reason: format!("delay {delay:?} must be <= 10 s and width {width:?} > 0"),
            });
        }
        self.shared.lock().pulse_delay_ns = delay.as_nanos() as u64;
        Ok(())
    }

    fn fire(&mut self, _timeout: Duration) -> Result<u64> {
        let mut st = self.shared.lock();
        st.pulses += 1;
        let count = st.pulses;
        if matches!(st.camera.mode, Some(TriggerMode::Hardware { .. })) && !st.camera.disconnected {
            let at = st.clock.now_ns() + st.pulse_delay_ns;
            // A disconnect fault firing here is seen by the camera's grab.
            let _ = st.request_exposure(&self.shared.scene, at);
            drop(st);
            self.shared.changed.notify_all();
        }
        Ok(count)
    }

    fn count(&mut self) -> Result<u64> {
        Ok(self.shared.lock().pulses)
    }
}
