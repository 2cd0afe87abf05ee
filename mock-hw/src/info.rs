//! What each simulated device is ([`DeviceInfo`]): backend `mock`, one
//! device per role.

use lamina_drivers::{DeviceInfo, DeviceRole};

/// Backend name of the simulated devices.
pub const BACKEND: &str = "mock";

/// Id of every mock device (there is one per role).
pub const DEVICE_ID: &str = "0";

/// What the mock device of `role` is: backend `mock`, id `0`, vendor
/// `lamina`, model `mock <role>`.
pub fn info(role: DeviceRole) -> DeviceInfo {
    DeviceInfo {
        role,
        backend: BACKEND.into(),
        id: DEVICE_ID.into(),
        vendor: Some("lamina".into()),
        model: Some(format!("mock {}", role.as_str())),
        serial: None,
    }
}
