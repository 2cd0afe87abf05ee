//! The [`VideoDevice`] seam: the handful of V4L2 operations the camera logic
//! needs (capabilities, formats, controls, mmap streaming, the buffer clock).
//! [`V4l2Device`](crate::V4l2Device) implements it with the `v4l` crate;
//! tests implement it with fakes that misbehave like real drivers do.
//!
//! Errors are `std::io::Error`s as the kernel gives them (`raw_os_error`
//! set); the camera maps them with [`to_driver_error`], V4L2's own faults
//! being [`V4lError`]s.

use std::fmt;
use std::io;
use std::time::Duration;

use lamina_drivers::{BackendError, DriverError};

/// A V4L2 four-character code (`*b"Y16 "`).
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct FourCc(pub [u8; 4]);

impl FourCc {
    /// `Y16 `: 16-bit little-endian grey.
    pub const Y16: Self = Self(*b"Y16 ");
    /// `Y12 `: 12-bit grey in the low bits of 16-bit little-endian words.
    pub const Y12: Self = Self(*b"Y12 ");
    /// `Y10 `: 10-bit grey in the low bits of 16-bit little-endian words.
    pub const Y10: Self = Self(*b"Y10 ");
    /// `GREY`: 8-bit grey.
    pub const GREY: Self = Self(*b"GREY");
    /// Every format lamina can take, deepest first.
    pub const GREY_FORMATS: [Self; 4] = [Self::Y16, Self::Y12, Self::Y10, Self::GREY];

    /// Significant bits per pixel of a grey format lamina takes.
    pub fn grey_depth(self) -> Option<u8> {
        Some(match self {
            Self::Y16 => 16,
            Self::Y12 => 12,
            Self::Y10 => 10,
            Self::GREY => 8,
            _ => return None,
        })
    }

    /// Bytes per pixel of a grey format.
    pub fn grey_bytes(self) -> Option<u32> {
        self.grey_depth().map(|d| if d > 8 { 2 } else { 1 })
    }
}

impl fmt::Display for FourCc {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let s: String = self
            .0
            .iter()
            .map(|b| {
                if b.is_ascii_graphic() || *b == b' ' {
                    *b as char
                } else {
                    '?'
                }
            })
            .collect();
        f.write_str(s.trim_end())
    }
}

impl fmt::Debug for FourCc {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "FourCc({self})")
    }
}

/// A single-planar capture format (what `G_FMT`/`S_FMT` carry).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PixelFormat {
    /// Pixel format.
    pub fourcc: FourCc,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Bytes from one row to the next (≥ width × bytes per pixel).
    pub bytes_per_line: u32,
    /// Bytes of one whole image.
    pub size_image: u32,
}

/// What `QUERYCAP` says.
#[derive(Clone, Debug, PartialEq, Eq, Default)]
pub struct DeviceCaps {
    /// Kernel driver (`uvcvideo`, …).
    pub driver: String,
    /// Card name (the camera's name).
    pub card: String,
    /// Bus (`usb-0000:00:14.0-1`).
    pub bus: String,
    /// Single-planar video capture.
    pub capture: bool,
    /// Multi-planar video capture (not supported by lamina).
    pub capture_mplane: bool,
    /// Streaming I/O (mmap).
    pub streaming: bool,
}

/// Buffer flag: the data may be corrupt (`V4L2_BUF_FLAG_ERROR`).
pub const BUF_FLAG_ERROR: u32 = 0x0040;
/// Buffer timestamp clock mask (`V4L2_BUF_FLAG_TIMESTAMP_MASK`).
pub const BUF_FLAG_TIMESTAMP_MASK: u32 = 0xe000;
/// Timestamps from `CLOCK_MONOTONIC` (`V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC`).
pub const BUF_FLAG_TIMESTAMP_MONOTONIC: u32 = 0x2000;
/// Timestamp source mask (`V4L2_BUF_FLAG_TSTAMP_SRC_MASK`).
pub const BUF_FLAG_TSTAMP_SRC_MASK: u32 = 0x70000;
/// Timestamp taken at the start of exposure (`V4L2_BUF_FLAG_TSTAMP_SRC_SOE`);
/// otherwise (`_EOF`, value 0) at the end of the frame.
pub const BUF_FLAG_TSTAMP_SRC_SOE: u32 = 0x10000;

/// One dequeued buffer.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RawFrame {
    /// The buffer's bytes (the whole mapped buffer; only `bytesused` count).
    pub data: Vec<u8>,
    /// `bytesused` as the driver set it.
    pub bytesused: u32,
    /// The driver's frame sequence number (32 bits, wraps).
    pub sequence: u32,
    /// The driver's timestamp, nanoseconds (on `CLOCK_MONOTONIC` when
    /// `flags` has [`BUF_FLAG_TIMESTAMP_MONOTONIC`]).
    pub timestamp_ns: u64,
    /// `v4l2_buffer.flags`.
    pub flags: u32,
}

/// V4L2 control ids lamina uses.
pub mod cid {
    /// `V4L2_CID_EXPOSURE_AUTO` (menu; 1 = manual).
    pub const EXPOSURE_AUTO: u32 = 0x009a_0901;
    /// `V4L2_EXPOSURE_MANUAL`.
    pub const EXPOSURE_MANUAL: i64 = 1;
    /// `V4L2_CID_EXPOSURE_ABSOLUTE`, in 100 µs units.
    pub const EXPOSURE_ABSOLUTE: u32 = 0x009a_0902;
    /// `V4L2_CID_GAIN` (driver-specific units).
    pub const GAIN: u32 = 0x0098_0913;
    /// `V4L2_CID_ANALOGUE_GAIN` (sensor drivers, driver-specific units).
    pub const ANALOGUE_GAIN: u32 = 0x009e_0903;
}

/// The V4L2 operations the camera logic uses. One thread owns it.
pub trait VideoDevice: Send {
    /// The device node (for errors).
    fn path(&self) -> &str;
    /// `VIDIOC_QUERYCAP`.
    fn caps(&mut self) -> io::Result<DeviceCaps>;
    /// `VIDIOC_ENUM_FMT` for single-planar capture.
    fn formats(&mut self) -> io::Result<Vec<FourCc>>;
    /// `VIDIOC_G_FMT`.
    fn format(&mut self) -> io::Result<PixelFormat>;
    /// `VIDIOC_S_FMT`: returns what the driver actually set, which may
    /// differ from `want` in any field.
    fn set_format(&mut self, want: &PixelFormat) -> io::Result<PixelFormat>;
    /// Sets an integer/menu/boolean control.
    fn set_control(&mut self, id: u32, value: i64) -> io::Result<()>;
    /// Reads an integer/menu/boolean control.
    fn control(&mut self, id: u32) -> io::Result<i64>;
    /// Allocates and maps `buffers` buffers and queues them; streaming may
    /// start here or at the first [`dequeue`](Self::dequeue).
    fn start(&mut self, buffers: u32) -> io::Result<()>;
    /// Waits up to `timeout` for the next filled buffer (the previous one
    /// goes back to the driver). `TimedOut` when none came.
    fn dequeue(&mut self, timeout: Duration) -> io::Result<RawFrame>;
    /// `VIDIOC_STREAMOFF` and frees the buffers.
    fn stop(&mut self) -> io::Result<()>;
    /// Now on the clock of monotonic buffer timestamps, nanoseconds.
    fn now_ns(&self) -> u64;
}

/// `EINVAL`: the driver rejects the request (no such control, format…).
pub(crate) const EINVAL: i32 = 22;
/// `EBUSY`: another process streams from the device.
const EBUSY: i32 = 16;

/// A fault only V4L2 gives, carried by [`DriverError::Backend`].
#[derive(Debug)]
#[non_exhaustive]
pub enum V4lError {
    /// `EBUSY`: another process has the node streaming (or has its buffers
    /// allocated), so it cannot be configured or streamed from.
    Busy {
        /// What lamina was doing.
        operation: &'static str,
        /// The kernel's error.
        source: io::Error,
    },
}

impl fmt::Display for V4lError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Busy { operation, source } => {
                write!(
                    f,
                    "{operation}: the node is in use by another process ({source})"
                )
            }
        }
    }
}

impl std::error::Error for V4lError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Self::Busy { source, .. } => Some(source),
        }
    }
}

impl BackendError for V4lError {
    fn help(&self) -> &str {
        match self {
            Self::Busy { .. } => {
                "another program is streaming from this camera: find it with `fuser -v` on the \
                 device node, stop it, and retry"
            }
        }
    }
}

/// Maps an error from `operation` on `device` (which waited up to `after`):
/// [`DriverError::from_io`], except that a missing node is a camera not
/// found and `EBUSY` is [`V4lError::Busy`].
pub fn to_driver_error(
    device: &str,
    operation: &'static str,
    after: Duration,
    error: io::Error,
) -> DriverError {
    if error.kind() == io::ErrorKind::NotFound {
        return DriverError::NotFound {
            role: "camera",
            selector: format!("v4l:path={device}"),
        };
    }
    if error.raw_os_error() == Some(EBUSY) {
        return DriverError::backend(
            device,
            V4lError::Busy {
                operation,
                source: error,
            },
        );
    }
    DriverError::from_io(device, operation, after, error)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn map(error: io::Error) -> DriverError {
        to_driver_error("/dev/video0", "start", Duration::from_millis(3), error)
    }

    #[test]
    fn ebusy_is_a_v4l_error_whose_help_names_fuser() {
        let e = map(io::Error::from_raw_os_error(EBUSY));
        assert_eq!(e.code(), "device_backend");
        assert!(e.help().contains("`fuser -v`"), "{}", e.help());
        assert!(!e.is_transient());
        let text = e.to_string();
        assert!(
            text.starts_with("/dev/video0: start: the node is in use by another process"),
            "{text}"
        );
        let DriverError::Backend { source, .. } = &e else {
            panic!("{e:?}")
        };
        // The kernel's error is kept, typed, under the V4L2 one.
        let os = std::error::Error::source(&**source)
            .and_then(|s| s.downcast_ref::<io::Error>())
            .expect("the io::Error");
        assert_eq!(os.raw_os_error(), Some(EBUSY));
    }

    #[test]
    fn a_missing_node_is_a_camera_not_found() {
        let e = map(io::Error::from_raw_os_error(2));
        assert!(
            matches!(&e, DriverError::NotFound { role: "camera", selector } if selector == "v4l:path=/dev/video0"),
            "{e:?}"
        );
    }

    #[test]
    fn the_rest_maps_as_any_io_error() {
        let code = |errno| map(io::Error::from_raw_os_error(errno)).code();
        assert_eq!(code(19), "device_disconnected"); // ENODEV: unplugged
        assert_eq!(code(13), "device_permission_denied");
        assert_eq!(code(EINVAL), "device_io");
        assert_eq!(
            map(io::Error::new(io::ErrorKind::TimedOut, "no frame")).code(),
            "device_timeout"
        );
    }
}
