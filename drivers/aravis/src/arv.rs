//! [`ArvTransport`]: the [`Transport`] seam over Aravis (`ArvCamera`,
//! `ArvStream`), plus device discovery and opening.
//!
//! Aravis keeps one process-wide device list that is not thread-safe, so
//! listing and opening go through [`ARAVIS_LOCK`]. A camera object is then
//! used only by its worker thread.

use std::sync::Mutex;
use std::time::Duration;

use aravis::glib::prelude::Cast;
use aravis::prelude::*;
use aravis::{Camera, GvStream, GvStreamOption, GvStreamSocketBuffer, Stream};

use crate::ffi::ListedDevice;
use crate::transport::{BufferStatus, Delivered, Transport, TransportError, TransportResult};

/// Serialises Aravis's global device list (update, read, open).
pub(crate) static ARAVIS_LOCK: Mutex<()> = Mutex::new(());

/// Aravis's own GVCP/UVCP acknowledge timeout (with its retries), ms: the
/// bound of every control call.
pub(crate) const CONTROL_TIMEOUT_MS: u64 = 500;

/// How long the GigE Vision stream waits for a frame's missing packets, µs
/// (Aravis's default is 100 ms, which a loaded host overruns).
const FRAME_RETENTION_US: u32 = 500_000;

/// The smallest stream socket buffer, bytes.
const MIN_SOCKET_BUFFER: usize = 1 << 20;

/// Updates and reads Aravis's device list.
pub(crate) fn list_devices() -> Vec<ListedDevice> {
    let _guard = ARAVIS_LOCK.lock().unwrap_or_else(|p| p.into_inner());
    crate::ffi::device_list()
}

/// A glib error from Aravis as a transport error.
pub(crate) fn map_glib(what: &str, e: &aravis::glib::Error) -> TransportError {
    use aravis::{DeviceError, GcError};
    let message = e.message().to_string();
    if let Some(k) = e.kind::<DeviceError>() {
        return match k {
            DeviceError::Timeout => TransportError::Timeout { what: what.into() },
            DeviceError::NotConnected | DeviceError::TransferError => {
                TransportError::Disconnected { reason: message }
            }
            DeviceError::NotController | DeviceError::ProtocolErrorBusy => {
                TransportError::Busy { reason: message }
            }
            DeviceError::ProtocolErrorAccessDenied => {
                TransportError::PermissionDenied { reason: message }
            }
            DeviceError::FeatureNotFound | DeviceError::WrongFeature => TransportError::NoFeature {
                feature: what.into(),
            },
            DeviceError::InvalidParameter | DeviceError::ProtocolErrorInvalidParameter => {
                TransportError::Rejected {
                    feature: what.into(),
                    reason: message,
                }
            }
            _ => TransportError::Other {
                reason: format!("{what}: {message}"),
            },
        };
    }
    if let Some(k) = e.kind::<GcError>() {
        return match k {
            GcError::NodeNotFound | GcError::EnumEntryNotFound | GcError::PropertyNotDefined => {
                TransportError::NoFeature {
                    feature: what.into(),
                }
            }
            GcError::OutOfRange | GcError::ReadOnly | GcError::InvalidLength => {
                TransportError::Rejected {
                    feature: what.into(),
                    reason: message,
                }
            }
            _ => TransportError::Other {
                reason: format!("{what}: {message}"),
            },
        };
    }
    let lower = message.to_lowercase();
    if lower.contains("permission") || lower.contains("access denied") {
        TransportError::PermissionDenied { reason: message }
    } else if lower.contains("not found") {
        TransportError::Disconnected { reason: message }
    } else {
        TransportError::Other {
            reason: format!("{what}: {message}"),
        }
    }
}

/// An open Aravis camera and its stream.
#[derive(Debug)]
pub struct ArvTransport {
    camera: Camera,
    stream: Option<Stream>,
    packet_socket: bool,
}

impl ArvTransport {
    /// Opens the device Aravis knows as `id` (an id, a physical id or an
    /// address). `packet_socket` = false disables the GigE Vision stream's
    /// packet socket (needed on loopback, where it loses frames).
    pub fn open(id: &str, packet_socket: bool) -> TransportResult<Self> {
        let _guard = ARAVIS_LOCK.lock().unwrap_or_else(|p| p.into_inner());
        let camera = Camera::new(Some(id)).map_err(|e| map_glib("open", &e))?;
        Ok(Self {
            camera,
            stream: None,
            packet_socket,
        })
    }

    /// Vendor, model, serial and device id as the camera reports them.
    pub fn identity(&self) -> (String, String, String, String) {
        let s = |r: Result<aravis::glib::GString, aravis::glib::Error>| {
            r.map(|g| g.to_string()).unwrap_or_default()
        };
        (
            s(self.camera.vendor_name()),
            s(self.camera.model_name()),
            s(self.camera.device_serial_number()),
            s(self.camera.device_id()),
        )
    }
}

fn status(s: aravis::BufferStatus) -> BufferStatus {
    use aravis::BufferStatus as A;
    match s {
        A::Success => BufferStatus::Success,
        A::MissingPackets => BufferStatus::MissingPackets,
        A::WrongPacketId => BufferStatus::WrongPacketId,
        A::SizeMismatch => BufferStatus::SizeMismatch,
        A::Timeout => BufferStatus::Timeout,
        A::Aborted => BufferStatus::Aborted,
        _ => BufferStatus::Other,
    }
}

impl Transport for ArvTransport {
    fn is_available(&mut self, feature: &str) -> bool {
        self.camera.is_feature_available(feature).unwrap_or(false)
    }

    fn enum_entries(&mut self, feature: &str) -> TransportResult<Vec<String>> {
        self.camera
            .dup_available_enumerations_as_strings(feature)
            .map(|v| v.into_iter().map(|s| s.to_string()).collect())
            .map_err(|e| map_glib(feature, &e))
    }

    fn get_enum(&mut self, feature: &str) -> TransportResult<String> {
        self.camera
            .string(feature)
            .map(|s| s.to_string())
            .map_err(|e| map_glib(feature, &e))
    }

    fn set_enum(&mut self, feature: &str, entry: &str) -> TransportResult<()> {
        self.camera
            .set_string(feature, entry)
            .map_err(|e| map_glib(&format!("{feature}={entry}"), &e))
    }

    fn get_integer(&mut self, feature: &str) -> TransportResult<i64> {
        self.camera
            .integer(feature)
            .map_err(|e| map_glib(feature, &e))
    }

    fn set_integer(&mut self, feature: &str, value: i64) -> TransportResult<()> {
        self.camera
            .set_integer(feature, value)
            .map_err(|e| map_glib(feature, &e))
    }

    fn integer_bounds(&mut self, feature: &str) -> TransportResult<(i64, i64)> {
        self.camera
            .integer_bounds(feature)
            .map_err(|e| map_glib(feature, &e))
    }

    fn get_float(&mut self, feature: &str) -> TransportResult<f64> {
        self.camera
            .float(feature)
            .map_err(|e| map_glib(feature, &e))
    }

    fn set_float(&mut self, feature: &str, value: f64) -> TransportResult<()> {
        self.camera
            .set_float(feature, value)
            .map_err(|e| map_glib(feature, &e))
    }

    fn float_bounds(&mut self, feature: &str) -> TransportResult<(f64, f64)> {
        self.camera
            .float_bounds(feature)
            .map_err(|e| map_glib(feature, &e))
    }

    fn execute(&mut self, feature: &str) -> TransportResult<()> {
        self.camera
            .execute_command(feature)
            .map_err(|e| map_glib(feature, &e))
    }

    fn open_stream(&mut self, buffers: usize) -> TransportResult<()> {
        self.close_stream();
        if self.camera.is_gv_device() {
            self.camera.gv_set_stream_options(if self.packet_socket {
                GvStreamOption::NONE
            } else {
                GvStreamOption::PACKET_SOCKET_DISABLED
            });
        }
        let stream = self
            .camera
            .create_stream()
            .map_err(|e| map_glib("creating the stream", &e))?;
        let payload = self
            .camera
            .payload()
            .map_err(|e| map_glib("PayloadSize", &e))? as usize;
        if let Some(gv) = stream.downcast_ref::<GvStream>() {
            // `Auto` sizes the socket buffer to one payload, which for small
            // frames holds fewer packets (with the kernel's per-packet
            // overhead) than one frame has: the trailer is lost. A fixed
            // size of several frames, at least MIN_SOCKET_BUFFER, holds a
            // whole burst; the kernel caps it at net.core.rmem_max.
            gv.set_socket_buffer(GvStreamSocketBuffer::Fixed);
            gv.set_socket_buffer_size(
                i32::try_from((4 * payload).max(MIN_SOCKET_BUFFER)).unwrap_or(i32::MAX),
            );
            // Keep an unfinished frame (waiting for resent packets) up to
            // FRAME_RETENTION_US before giving it up as incomplete.
            gv.set_frame_retention(FRAME_RETENTION_US);
        }
        for _ in 0..buffers.max(1) {
            stream.push_buffer(aravis::Buffer::new_allocate(payload));
        }
        self.stream = Some(stream);
        Ok(())
    }

    fn close_stream(&mut self) {
        // Dropping the last reference stops the stream thread and frees
        // its buffers.
        self.stream = None;
    }

    fn next_buffer(&mut self, timeout: Duration) -> TransportResult<Option<Delivered>> {
        let Some(stream) = &self.stream else {
            return Err(TransportError::Other {
                reason: "no stream open".into(),
            });
        };
        let us = u64::try_from(timeout.as_micros()).unwrap_or(u64::MAX);
        let Some(buffer) = stream.timeout_pop_buffer(us) else {
            return Ok(None);
        };
        let st = status(buffer.status());
        let delivered = Delivered {
            status: st,
            raw_frame_id: buffer.frame_id(),
            timestamp_ns: buffer.timestamp(),
            width: u32::try_from(buffer.image_width()).unwrap_or(0),
            height: u32::try_from(buffer.image_height()).unwrap_or(0),
            pixel_format: buffer.image_pixel_format().raw(),
            data: if st == BufferStatus::Success {
                buffer.image_data()
            } else {
                Vec::new()
            },
        };
        stream.push_buffer(buffer);
        Ok(Some(delivered))
    }

    fn is_connected(&mut self) -> bool {
        self.camera.integer("Width").is_ok()
    }
}
