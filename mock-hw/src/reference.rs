//! [`MockReference`]: the simulated white reference target. Inserting it
//! puts a matte white surface (albedo 0.8) in front of the scene, as a flip
//! mount with a white tile would; retracting it shows the scene again.

use std::sync::Arc;
use std::time::Duration;

use lamina_drivers::{DeviceInfo, DeviceRole, ReferenceTarget, Result};

use crate::info::info;
use crate::state::{MockTarget, Shared};

/// Albedo of the simulated white tile.
pub const REFERENCE_ALBEDO: f32 = 0.8;

/// The simulated reference target (from
/// [`MockRig::reference`](crate::MockRig::reference)). It moves at once:
/// the simulated flip mount has no travel time.
#[derive(Debug)]
pub struct MockReference {
    shared: Arc<Shared>,
}

impl MockReference {
    pub(crate) fn new(shared: Arc<Shared>) -> Self {
        Self { shared }
    }

    fn set(&self, target: MockTarget) {
        let mut st = self.shared.lock();
        if st.target != target {
            st.target = target;
            st.cache.clear();
        }
    }
}

impl ReferenceTarget for MockReference {
    fn info(&self) -> DeviceInfo {
        info(DeviceRole::Reference)
    }

    fn insert(&mut self, _timeout: Duration) -> Result<()> {
        self.set(MockTarget::WhiteSurface {
            albedo: REFERENCE_ALBEDO,
        });
        Ok(())
    }

    fn retract(&mut self, _timeout: Duration) -> Result<()> {
        self.set(MockTarget::Scene);
        Ok(())
    }
}
