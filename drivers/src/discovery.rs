//! [`Discovery`]: what one backend sees when asked to list its devices —
//! the devices it can open, and the ones it saw but cannot open, each with
//! the [`DriverError`] that says why (permission denied names the udev rule).
//!
//! `lamina devices` and `GET /api/v1/devices` print one `Discovery` per
//! compiled-in backend.

use serde::Serialize;

use crate::error::DriverError;
use crate::info::{DeviceInfo, DeviceRole};

/// A device (or a whole backend) that was seen but cannot be used.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct Unusable {
    /// What was seen: a device node, an address, or the backend itself.
    pub what: String,
    /// [`DriverError::code`].
    pub error: String,
    /// The error's message.
    pub message: String,
    /// [`DriverError::help`].
    pub help: String,
}

impl Unusable {
    /// `what` cannot be used because of `error`.
    pub fn new(what: impl Into<String>, error: &DriverError) -> Self {
        Self {
            what: what.into(),
            error: error.code().to_string(),
            message: error.to_string(),
            help: error.help().to_string(),
        }
    }
}

/// What one backend of one role found.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct Discovery {
    /// The role the backend serves.
    pub role: DeviceRole,
    /// Backend name (`aravis`, `v4l`, `x11`, …).
    pub backend: String,
    /// Devices it can open.
    pub devices: Vec<DeviceInfo>,
    /// Devices (or the backend as a whole) it cannot use, and why.
    pub unusable: Vec<Unusable>,
}

impl Discovery {
    /// A discovery made from a factory's `list()` result: the devices, or
    /// the backend as a whole unusable because of the error.
    pub fn from_list(
        role: DeviceRole,
        backend: &str,
        listed: Result<Vec<DeviceInfo>, DriverError>,
    ) -> Self {
        let (devices, unusable) = match listed {
            Ok(devices) => (devices, Vec::new()),
            Err(e) => (Vec::new(), vec![Unusable::new(backend, &e)]),
        };
        Self {
            role,
            backend: backend.to_string(),
            devices,
            unusable,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_failed_list_marks_the_backend_unusable_with_help() {
        let d = Discovery::from_list(
            DeviceRole::Camera,
            "v4l",
            Err(DriverError::PermissionDenied {
                device: "/dev/video0".into(),
            }),
        );
        assert!(d.devices.is_empty());
        assert_eq!(d.unusable.len(), 1);
        assert_eq!(d.unusable[0].error, "device_permission_denied");
        assert!(d.unusable[0].help.contains("udev rule"));
        let json = serde_json::to_value(&d).unwrap();
        assert_eq!(json["role"], "camera");
        assert_eq!(json["unusable"][0]["what"], "v4l");
    }
}
