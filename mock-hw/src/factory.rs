//! [`MockFactory`]: the `mock` backend of every device role, so a
//! [`Selector`] `mock` opens the devices of one [`MockRig`].

use lamina_drivers::{
    Camera, CameraFactory, DeviceInfo, DeviceRole, DriverError, Projector, ProjectorFactory,
    ReferenceFactory, ReferenceTarget, Result, Selector, Stage, StageFactory, TriggerController,
    TriggerFactory,
};

use crate::info::{BACKEND, info};
use crate::rig::MockRig;

/// Lists and opens the devices of one [`MockRig`] for all five roles.
///
/// A selector opens the mock device if its backend is `mock` and its keys
/// (only `id`, `vendor`, `model` and `serial` are known) match the device's
/// [`DeviceInfo`]; otherwise `NotFound` (or `BadSelector` for other keys).
#[derive(Clone, Debug)]
pub struct MockFactory {
    rig: MockRig,
}

impl MockFactory {
    /// A factory opening the devices of `rig`.
    pub fn new(rig: MockRig) -> Self {
        Self { rig }
    }

    /// The rig behind the devices.
    pub fn rig(&self) -> &MockRig {
        &self.rig
    }

    fn check(&self, role: DeviceRole, selector: &Selector) -> Result<()> {
        if let Some(key) = selector
            .keys
            .keys()
            .find(|k| !matches!(k.as_str(), "id" | "vendor" | "model" | "serial"))
        {
            return Err(DriverError::BadSelector {
                selector: selector.to_string(),
                reason: format!(
                    "the mock backend knows the keys id, vendor, model and serial, not '{key}'"
                ),
            });
        }
        if selector.matches(&info(role)) {
            Ok(())
        } else {
            Err(DriverError::NotFound {
                role: role.as_str(),
                selector: selector.to_string(),
            })
        }
    }
}

impl ProjectorFactory for MockFactory {
    fn backend(&self) -> &'static str {
        BACKEND
    }
    fn list(&self) -> Result<Vec<DeviceInfo>> {
        Ok(vec![info(DeviceRole::Projector)])
    }
    fn open(&self, selector: &Selector) -> Result<Box<dyn Projector>> {
        self.check(DeviceRole::Projector, selector)?;
        Ok(self.rig.projector())
    }
}

impl CameraFactory for MockFactory {
    fn backend(&self) -> &'static str {
        BACKEND
    }
    fn list(&self) -> Result<Vec<DeviceInfo>> {
        Ok(vec![info(DeviceRole::Camera)])
    }
    fn open(&self, selector: &Selector) -> Result<Box<dyn Camera>> {
        self.check(DeviceRole::Camera, selector)?;
        Ok(self.rig.camera())
    }
}

impl StageFactory for MockFactory {
    fn backend(&self) -> &'static str {
        BACKEND
    }
    fn list(&self) -> Result<Vec<DeviceInfo>> {
        Ok(vec![info(DeviceRole::Stage)])
    }
    fn open(&self, selector: &Selector) -> Result<Box<dyn Stage>> {
        self.check(DeviceRole::Stage, selector)?;
        Ok(self.rig.stage())
    }
}

impl TriggerFactory for MockFactory {
    fn backend(&self) -> &'static str {
        BACKEND
    }
    fn list(&self) -> Result<Vec<DeviceInfo>> {
        Ok(vec![info(DeviceRole::Trigger)])
    }
    fn open(&self, selector: &Selector) -> Result<Box<dyn TriggerController>> {
        self.check(DeviceRole::Trigger, selector)?;
        Ok(self.rig.trigger())
    }
}

impl ReferenceFactory for MockFactory {
    fn backend(&self) -> &'static str {
        BACKEND
    }
    fn list(&self) -> Result<Vec<DeviceInfo>> {
        Ok(vec![info(DeviceRole::Reference)])
    }
    fn open(&self, selector: &Selector) -> Result<Box<dyn ReferenceTarget>> {
        self.check(DeviceRole::Reference, selector)?;
        Ok(self.rig.reference())
    }
}
