//! [`DriverError`]: every way a device can fail, each with a stable
//! [`code`](DriverError::code) and an operator-facing [`help`](DriverError::help).

use std::time::Duration;

/// `Result` with [`DriverError`] as the default error.
pub type Result<T, E = DriverError> = std::result::Result<T, E>;

/// A device error.
///
/// [`code`](Self::code) is stable (snake_case, never renamed) for scripts,
/// logs and the HTTP API; [`help`](Self::help) says what to do about it.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DriverError {
    /// No device matches the selector.
    #[error("no {role} matches '{selector}'")]
    NotFound {
        /// `camera`, `projector`, …
        role: &'static str,
        /// The selector as given.
        selector: String,
    },
    /// A selector string does not parse.
    #[error("bad device selector '{selector}': {reason}")]
    BadSelector {
        /// The selector as given.
        selector: String,
        /// What is wrong with it.
        reason: String,
    },
    /// The device exists but this process may not open it.
    #[error("permission denied opening {device}")]
    PermissionDenied {
        /// The device.
        device: String,
    },
    /// Another holder has the device leased and did not release it in time.
    #[error("{device} is busy (leased by {holder}) after waiting {waited:?}")]
    Busy {
        /// The device.
        device: String,
        /// Who holds it.
        holder: String,
        /// How long we waited.
        waited: Duration,
    },
    /// A blocking call did not complete in time.
    #[error("{device}: {operation} timed out after {after:?}")]
    Timeout {
        /// The device.
        device: String,
        /// What was being waited for (`grab`, `show`, `move`…).
        operation: &'static str,
        /// The timeout that expired.
        after: Duration,
    },
    /// The device went away (unplugged, powered off, link down).
    #[error("{device} disconnected: {reason}")]
    Disconnected {
        /// The device.
        device: String,
        /// What was observed.
        reason: String,
    },
    /// A setting the device does not support (format, exposure, ROI…).
    #[error("{device} does not support {what}")]
    Unsupported {
        /// The device.
        device: String,
        /// The setting asked for.
        what: String,
    },
    /// A setting out of the device's range.
    #[error("{device}: invalid setting: {reason}")]
    InvalidSetting {
        /// The device.
        device: String,
        /// What was wrong.
        reason: String,
    },
    /// A call made in the wrong state (grab before start, …): a caller bug.
    #[error("{device}: {reason}")]
    InvalidState {
        /// The device.
        device: String,
        /// What was wrong.
        reason: String,
    },
    /// The device answered, but not as its protocol says.
    #[error("{device}: protocol error: {reason}")]
    Protocol {
        /// The device.
        device: String,
        /// What was received or expected.
        reason: String,
    },
    /// An operating-system I/O error.
    #[error("{device}: {source}")]
    Io {
        /// The device.
        device: String,
        /// The error.
        #[source]
        source: std::io::Error,
    },
    /// The operation was cancelled by the caller.
    #[error("cancelled")]
    Cancelled,
}

impl DriverError {
    /// Stable machine-readable code.
    pub fn code(&self) -> &'static str {
        match self {
            Self::NotFound { .. } => "device_not_found",
            Self::BadSelector { .. } => "bad_selector",
            Self::PermissionDenied { .. } => "device_permission_denied",
            Self::Busy { .. } => "device_busy",
            Self::Timeout { .. } => "device_timeout",
            Self::Disconnected { .. } => "device_disconnected",
            Self::Unsupported { .. } => "device_unsupported",
            Self::InvalidSetting { .. } => "invalid_device_setting",
            Self::InvalidState { .. } => "device_invalid_state",
            Self::Protocol { .. } => "device_protocol_error",
            Self::Io { .. } => "device_io_error",
            Self::Cancelled => "cancelled",
        }
    }

    /// What the operator can do about it.
    pub fn help(&self) -> &'static str {
        match self {
            Self::NotFound { .. } => {
                "check that the device is plugged in and powered, and list what is seen with `lamina devices`"
            }
            Self::BadSelector { .. } => {
                "a selector is `backend` or `backend:key=value,…` (e.g. `mock`, `aravis:serial=1234`, `v4l:path=/dev/video0`)"
            }
            Self::PermissionDenied { .. } => {
                "add the udev rule in systemd/ and put the service user in the video, dialout and plugdev groups"
            }
            Self::Busy { .. } => {
                "another capture holds the rig; wait for it to finish or cancel it"
            }
            Self::Timeout { .. } => {
                "check the cabling and trigger wiring; if the device is just slow, raise the timeout in the config"
            }
            Self::Disconnected { .. } => "reconnect the device and retry the capture",
            Self::Unsupported { .. } | Self::InvalidSetting { .. } => {
                "choose a setting the device supports (see its DeviceInfo and the example config)"
            }
            Self::InvalidState { .. } => "this is a bug in lamina; please report it with the log",
            Self::Protocol { .. } => {
                "power-cycle the device; if it persists, report the firmware version with the log"
            }
            Self::Io { .. } => "check the device node and the system log (dmesg)",
            Self::Cancelled => "nothing to do: the operation was cancelled on request",
        }
    }

    /// Whether retrying the same operation may succeed (timeouts, protocol
    /// glitches) as opposed to faults that need an operator.
    pub fn is_transient(&self) -> bool {
        matches!(self, Self::Timeout { .. } | Self::Protocol { .. })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_are_distinct_and_help_is_present() {
        let errors = [
            DriverError::NotFound {
                role: "camera",
                selector: "x".into(),
            },
            DriverError::BadSelector {
                selector: "x".into(),
                reason: "r".into(),
            },
            DriverError::PermissionDenied { device: "d".into() },
            DriverError::Busy {
                device: "d".into(),
                holder: "h".into(),
                waited: Duration::from_secs(1),
            },
            DriverError::Timeout {
                device: "d".into(),
                operation: "grab",
                after: Duration::from_millis(5),
            },
            DriverError::Disconnected {
                device: "d".into(),
                reason: "r".into(),
            },
            DriverError::Unsupported {
                device: "d".into(),
                what: "w".into(),
            },
            DriverError::InvalidSetting {
                device: "d".into(),
                reason: "r".into(),
            },
            DriverError::InvalidState {
                device: "d".into(),
                reason: "r".into(),
            },
            DriverError::Protocol {
                device: "d".into(),
                reason: "r".into(),
            },
            DriverError::Io {
                device: "d".into(),
                source: std::io::Error::other("x"),
            },
            DriverError::Cancelled,
        ];
        let mut codes: Vec<_> = errors.iter().map(DriverError::code).collect();
        codes.sort();
        codes.dedup();
        assert_eq!(codes.len(), errors.len());
        for e in &errors {
            assert!(!e.help().is_empty());
            assert!(!e.to_string().is_empty());
        }
        assert!(
            DriverError::PermissionDenied { device: "d".into() }
                .help()
                .contains("udev rule in systemd/")
        );
    }
}
