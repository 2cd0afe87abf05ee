//! The transport seam: what the GenICam feature logic ([`crate::genicam`])
//! needs from a camera — named features (enumerations, integers, floats,
//! commands) and a stream of delivered buffers — as the [`Transport`] trait.
//!
//! [`crate::arv`] implements it over Aravis; the unit tests implement it with
//! a scripted register map, so format negotiation, trigger setup, frame-id
//! unwrapping and buffer-status accounting are tested without a camera.
//! A transport is owned by the camera's worker thread and never shared.

use std::fmt;
use std::time::Duration;

/// Why a transport call failed, before it is mapped to a
/// [`DriverError`](lamina_drivers::DriverError) naming the device.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum TransportError {
    /// The camera has no such feature, or no such enumeration entry.
    NoFeature {
        /// Feature (or `Feature=Entry`) asked for.
        feature: String,
    },
    /// A value out of the feature's range, or a read-only feature.
    Rejected {
        /// The feature.
        feature: String,
        /// What the device or the GenICam model said.
        reason: String,
    },
    /// The device did not answer in time.
    Timeout {
        /// What was being done.
        what: String,
    },
    /// The device went away (link down, unplugged, powered off).
    Disconnected {
        /// What was observed.
        reason: String,
    },
    /// Another controller holds the device (GigE Vision control privilege).
    Busy {
        /// What was observed.
        reason: String,
    },
    /// The process may not open the device (USB permissions).
    PermissionDenied {
        /// What was observed.
        reason: String,
    },
    /// Anything else the device or library reported.
    Other {
        /// What was observed.
        reason: String,
    },
}

impl fmt::Display for TransportError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::NoFeature { feature } => write!(f, "no feature {feature}"),
            Self::Rejected { feature, reason } => write!(f, "{feature}: {reason}"),
            Self::Timeout { what } => write!(f, "{what} timed out"),
            Self::Disconnected { reason }
            | Self::Busy { reason }
            | Self::PermissionDenied { reason }
            | Self::Other { reason } => f.write_str(reason),
        }
    }
}

/// `Result` of a transport call.
pub type TransportResult<T> = Result<T, TransportError>;

/// The status the stream gave a buffer (GenTL / Aravis buffer status).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BufferStatus {
    /// Complete and valid.
    Success,
    /// Packets were lost and not resent in time.
    MissingPackets,
    /// Packets out of order or from another block.
    WrongPacketId,
    /// The payload did not fit the buffer.
    SizeMismatch,
    /// The frame did not complete within the stream's frame timeout.
    Timeout,
    /// Acquisition stopped while the buffer was filling.
    Aborted,
    /// Any other status (cleared, still filling, unsupported payload, unknown).
    Other,
}

impl BufferStatus {
    /// Lower-case description for messages.
    pub fn describe(&self) -> &'static str {
        match self {
            Self::Success => "complete",
            Self::MissingPackets => "missing packets",
            Self::WrongPacketId => "wrong packet id",
            Self::SizeMismatch => "size mismatch",
            Self::Timeout => "frame timeout",
            Self::Aborted => "aborted",
            Self::Other => "unusable",
        }
    }
}

/// One buffer as the stream delivered it (its bytes copied out, the buffer
/// itself already back in the pool).
#[derive(Clone, Debug, PartialEq)]
pub struct Delivered {
    /// Stream status.
    pub status: BufferStatus,
    /// The device's frame counter as sent (16 bits on GigE Vision 1.x).
    pub raw_frame_id: u64,
    /// Device timestamp, ns.
    pub timestamp_ns: u64,
    /// Image width, px.
    pub width: u32,
    /// Image height, px.
    pub height: u32,
    /// PFNC pixel format code of the image.
    pub pixel_format: u32,
    /// Image bytes (row-major, no padding).
    pub data: Vec<u8>,
}

/// What the feature logic needs from a GenICam camera.
///
/// Feature names are SFNC names (`PixelFormat`, `TriggerMode`, …). All calls
/// block for at most the transport's own timeouts (GVCP/UVCP ack timeouts,
/// or the `timeout` argument).
pub trait Transport {
    /// Whether `feature` exists and is available now.
    fn is_available(&mut self, feature: &str) -> bool;
    /// The entries of enumeration `feature` that are available now.
    fn enum_entries(&mut self, feature: &str) -> TransportResult<Vec<String>>;
    /// The current entry of enumeration `feature`.
    fn get_enum(&mut self, feature: &str) -> TransportResult<String>;
    /// Sets enumeration `feature` to `entry`.
    fn set_enum(&mut self, feature: &str, entry: &str) -> TransportResult<()>;
    /// Integer feature value.
    fn get_integer(&mut self, feature: &str) -> TransportResult<i64>;
    /// Sets an integer feature.
    fn set_integer(&mut self, feature: &str, value: i64) -> TransportResult<()>;
    /// Integer feature bounds (inclusive).
    fn integer_bounds(&mut self, feature: &str) -> TransportResult<(i64, i64)>;
    /// Float feature value.
    fn get_float(&mut self, feature: &str) -> TransportResult<f64>;
    /// Sets a float feature.
    fn set_float(&mut self, feature: &str, value: f64) -> TransportResult<()>;
    /// Float feature bounds (inclusive).
    fn float_bounds(&mut self, feature: &str) -> TransportResult<(f64, f64)>;
    /// Executes command `feature`.
    fn execute(&mut self, feature: &str) -> TransportResult<()>;
    /// Opens the stream with a pool of `buffers` buffers of the current
    /// payload size. Closes any stream already open first.
    fn open_stream(&mut self, buffers: usize) -> TransportResult<()>;
    /// Closes the stream and frees its buffers (no-op when none is open).
    fn close_stream(&mut self);
    /// Waits up to `timeout` for the next delivered buffer; `Ok(None)` when
    /// none came. The buffer goes straight back to the pool.
    fn next_buffer(&mut self, timeout: Duration) -> TransportResult<Option<Delivered>>;
    /// Whether the device still answers (a cheap register read).
    fn is_connected(&mut self) -> bool;
}
