//! [`DriverError`]: every way a device can fail, each with a stable
//! [`code`](DriverError::code) and an operator-facing [`help`](DriverError::help).
//!
//! Backends turn operating-system errors into it with
//! [`DriverError::from_io`] and add only their quirks; a fault only one
//! backend knows (with advice only it can give) is a typed
//! [`BackendError`] in [`DriverError::Backend`].

use std::io;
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
    /// A fault specific to one backend, typed by that backend; its
    /// [`help`](BackendError::help) says what to do.
    #[error("{device}: {source}")]
    Backend {
        /// The device.
        device: String,
        /// The backend's error (downcast it to the backend's type for
        /// details).
        #[source]
        source: Box<dyn BackendError>,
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
            Self::BadSelector { .. } => "device_bad_selector",
            Self::PermissionDenied { .. } => "device_permission_denied",
            Self::Busy { .. } => "device_busy",
            Self::Timeout { .. } => "device_timeout",
            Self::Disconnected { .. } => "device_disconnected",
            Self::Unsupported { .. } => "device_unsupported",
            Self::InvalidSetting { .. } => "device_invalid_setting",
            Self::InvalidState { .. } => "device_invalid_state",
            Self::Protocol { .. } => "device_protocol",
            Self::Io { .. } => "device_io",
            // The backend's own code when it has one (`stage_alarm`), else
            // `device_backend`.
            Self::Backend { source, .. } => source.code(),
            Self::Cancelled => "cancelled",
        }
    }

    /// What the operator can do about it. Fixed per variant, except
    /// [`Backend`](Self::Backend), whose source says.
    pub fn help(&self) -> &str {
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
            Self::Backend { source, .. } => source.help(),
            Self::Cancelled => "nothing to do: the operation was cancelled on request",
        }
    }

    /// Whether retrying the same operation may succeed (timeouts, protocol
    /// glitches, backend faults that say so) as opposed to faults that need
    /// an operator.
    pub fn is_transient(&self) -> bool {
        match self {
            Self::Timeout { .. } | Self::Protocol { .. } => true,
            Self::Backend { source, .. } => source.is_transient(),
            _ => false,
        }
    }

    /// A [`Backend`](Self::Backend) error of `device`.
    pub fn backend(device: impl Into<String>, error: impl BackendError) -> Self {
        Self::Backend {
            device: device.into(),
            source: Box::new(error),
        }
    }

    /// The error an operator sees for an operating-system `error` from
    /// `operation` on `device`, which waited up to `after`.
    ///
    /// | `error` | becomes |
    /// |---|---|
    /// | kind `TimedOut`, `WouldBlock` | [`Timeout`](Self::Timeout) (`operation`, `after`) |
    /// | kind `PermissionDenied`; `EACCES`, `EPERM` | [`PermissionDenied`](Self::PermissionDenied) |
    /// | kind `BrokenPipe`, `UnexpectedEof`, `ConnectionReset`, `ConnectionAborted`, `NotConnected`; `ENODEV`, `ENXIO`, `EIO` | [`Disconnected`](Self::Disconnected), the reason being `error`'s text |
    /// | kind `ResourceBusy`; `EBUSY` | [`Busy`](Self::Busy), held by "another process", not waited for |
    /// | kind `InvalidData` | [`Protocol`](Self::Protocol), the reason being `error`'s text |
    /// | anything else (`NotFound` included: only the backend knows the role and selector) | [`Io`](Self::Io), `error` kept as the source |
    ///
    /// A row matches the error's kind or, on Unix, its raw `errno` (which
    /// the standard library leaves uncategorised for `ENODEV`, `ENXIO` and
    /// `EIO`), so an error built from a kind and a message maps like the
    /// errno it stands for. Backends map what is special to them (a role
    /// for `NotFound`, an errno with a backend-specific meaning) first and
    /// hand the rest to this.
    pub fn from_io(
        device: impl Into<String>,
        operation: &'static str,
        after: Duration,
        error: io::Error,
    ) -> Self {
        use io::ErrorKind as K;
        let device = device.into();
        let raw = errno(&error);
        match error.kind() {
            K::TimedOut | K::WouldBlock => Self::Timeout {
                device,
                operation,
                after,
            },
            K::PermissionDenied => Self::PermissionDenied { device },
            _ if matches!(raw, Some(EACCES | EPERM)) => Self::PermissionDenied { device },
            K::BrokenPipe
            | K::UnexpectedEof
            | K::ConnectionReset
            | K::ConnectionAborted
            | K::NotConnected => Self::Disconnected {
                device,
                reason: error.to_string(),
            },
            _ if matches!(raw, Some(ENODEV | ENXIO | EIO)) => Self::Disconnected {
                device,
                reason: error.to_string(),
            },
            K::ResourceBusy => busy(device),
            _ if raw == Some(EBUSY) => busy(device),
            K::InvalidData => Self::Protocol {
                device,
                reason: error.to_string(),
            },
            _ => Self::Io {
                device,
                source: error,
            },
        }
    }
}

fn busy(device: String) -> DriverError {
    DriverError::Busy {
        device,
        holder: "another process".into(),
        waited: Duration::ZERO,
    }
}

/// The `errno` of an OS error; none off Unix, where raw codes mean other things.
fn errno(error: &io::Error) -> Option<i32> {
    if cfg!(unix) {
        error.raw_os_error()
    } else {
        None
    }
}

// The `errno` values `from_io` looks at (the same on Linux and the BSDs).
const EPERM: i32 = 1;
const EIO: i32 = 5;
const ENXIO: i32 = 6;
const EACCES: i32 = 13;
const EBUSY: i32 = 16;
const ENODEV: i32 = 19;

/// A fault only one backend knows, carried by [`DriverError::Backend`]: the
/// backend's own error type (an enum of its quirks, keeping the OS or library
/// error as its source) with advice only that backend can give.
///
/// probe-rs's `ProbeError` is the model: the cause stays typed instead of
/// being flattened into a `String`.
pub trait BackendError: std::error::Error + Send + Sync + 'static {
    /// What the operator can do about it ([`DriverError::help`]).
    fn help(&self) -> &str;
    /// Its stable code ([`DriverError::code`]): `device_backend` unless the
    /// backend's errors are a vocabulary of their own that scripts and the
    /// HTTP API act on (a stage's `stage_alarm`, `stage_soft_limit`).
    fn code(&self) -> &'static str {
        "device_backend"
    }
    /// Whether retrying may succeed ([`DriverError::is_transient`]).
    fn is_transient(&self) -> bool {
        false
    }
}

/// So a boxed backend error can be [`DriverError::Backend`]'s `#[source]`.
impl std::error::Error for Box<dyn BackendError> {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        (**self).source()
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
            DriverError::backend("d", Quirk { transient: false }),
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

    /// A backend's typed error, as a backend would write one.
    #[derive(Debug, thiserror::Error)]
    #[error("the widget jammed")]
    struct Quirk {
        transient: bool,
    }

    impl BackendError for Quirk {
        fn help(&self) -> &str {
            "unjam the widget"
        }
        fn is_transient(&self) -> bool {
            self.transient
        }
    }

    #[test]
    fn a_backend_error_brings_its_own_help_and_keeps_its_type() {
        let e = DriverError::backend("/dev/widget0", Quirk { transient: false });
        assert_eq!(e.code(), "device_backend");
        assert_eq!(e.help(), "unjam the widget");
        assert_eq!(e.to_string(), "/dev/widget0: the widget jammed");
        assert!(!e.is_transient());
        assert!(DriverError::backend("d", Quirk { transient: true }).is_transient());
        // The cause is the backend's value, not a string.
        let DriverError::Backend { source, .. } = &e else {
            panic!("{e:?}")
        };
        assert_eq!(source.to_string(), "the widget jammed");
        let source = std::error::Error::source(&e).expect("a source");
        assert_eq!(source.to_string(), "the widget jammed");
    }

    fn from_io(error: io::Error) -> DriverError {
        DriverError::from_io("/dev/x0", "grab", Duration::from_millis(7), error)
    }

    #[test]
    fn from_io_maps_timeouts() {
        for kind in [io::ErrorKind::TimedOut, io::ErrorKind::WouldBlock] {
            let e = from_io(io::Error::new(kind, "late"));
            assert!(
                matches!(
                    &e,
                    DriverError::Timeout { device, operation: "grab", after }
                        if device == "/dev/x0" && *after == Duration::from_millis(7)
                ),
                "{kind:?}: {e:?}"
            );
        }
        // ETIMEDOUT and EAGAIN carry those kinds.
        assert_eq!(
            from_io(io::Error::from_raw_os_error(110)).code(),
            "device_timeout"
        );
        assert_eq!(
            from_io(io::Error::from_raw_os_error(11)).code(),
            "device_timeout"
        );
    }

    #[test]
    fn from_io_maps_permission_denied() {
        for e in [
            io::Error::from(io::ErrorKind::PermissionDenied),
            io::Error::from_raw_os_error(EACCES),
            io::Error::from_raw_os_error(EPERM),
        ] {
            let e = from_io(e);
            assert!(
                matches!(&e, DriverError::PermissionDenied { device } if device == "/dev/x0"),
                "{e:?}"
            );
        }
    }

    #[test]
    fn from_io_maps_a_device_gone_to_disconnected_with_the_os_text() {
        for kind in [
            io::ErrorKind::BrokenPipe,
            io::ErrorKind::UnexpectedEof,
            io::ErrorKind::ConnectionReset,
            io::ErrorKind::ConnectionAborted,
            io::ErrorKind::NotConnected,
        ] {
            let e = from_io(io::Error::new(kind, "port closed"));
            assert!(
                matches!(&e, DriverError::Disconnected { device, reason }
                    if device == "/dev/x0" && reason == "port closed"),
                "{kind:?}: {e:?}"
            );
        }
        for errno in [ENODEV, ENXIO, EIO] {
            let os = io::Error::from_raw_os_error(errno);
            let text = os.to_string();
            let e = from_io(os);
            assert!(
                matches!(&e, DriverError::Disconnected { reason, .. } if *reason == text),
                "errno {errno}: {e:?}"
            );
        }
    }

    #[test]
    fn from_io_maps_ebusy_to_busy_with_another_process() {
        for e in [
            io::Error::from_raw_os_error(EBUSY),
            io::Error::from(io::ErrorKind::ResourceBusy),
        ] {
            let e = from_io(e);
            assert!(
                matches!(&e, DriverError::Busy { device, holder, waited }
                    if device == "/dev/x0" && holder == "another process" && waited.is_zero()),
                "{e:?}"
            );
        }
    }

    #[test]
    fn from_io_maps_invalid_data_to_protocol() {
        let e = from_io(io::Error::new(io::ErrorKind::InvalidData, "no end of line"));
        assert!(
            matches!(&e, DriverError::Protocol { device, reason }
                if device == "/dev/x0" && reason == "no end of line"),
            "{e:?}"
        );
        assert!(e.is_transient());
    }

    #[test]
    fn from_io_keeps_anything_else_as_the_io_source() {
        for (error, kind) in [
            (io::Error::other("odd"), io::ErrorKind::Other),
            // Only the backend knows which role and selector were not found.
            (io::Error::from_raw_os_error(2), io::ErrorKind::NotFound),
            (
                io::Error::from_raw_os_error(22),
                io::ErrorKind::InvalidInput,
            ),
            (
                io::Error::from(io::ErrorKind::Interrupted),
                io::ErrorKind::Interrupted,
            ),
        ] {
            let e = from_io(error);
            assert_eq!(e.code(), "device_io");
            match &e {
                DriverError::Io { device, source } => {
                    assert_eq!(device, "/dev/x0");
                    assert_eq!(source.kind(), kind);
                }
                other => panic!("{other:?}"),
            }
        }
    }
}
