//! [`V4l2Device`]: the [`VideoDevice`] seam over a real `/dev/video*` node,
//! through the `v4l` crate (mmap streaming, single-planar).
//!
//! The `v4l` crate panics in a few places instead of returning errors
//! (`query_controls` on unknown control types, `QUERYCAP` strings that are
//! not UTF-8, a failing `STREAMOFF` in the stream's drop, control
//! descriptions of unknown types): this module never calls
//! `query_controls`, and runs the other calls under `catch_unwind`, turning
//! a panic into an `io::Error`.

use std::io;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::time::Duration;

use v4l::buffer::Type;
use v4l::control::{Control, Value};
use v4l::io::mmap::Stream;
use v4l::io::traits::{CaptureStream, Stream as _};
use v4l::video::Capture;
use v4l::{Device, Format, FourCC};

use crate::device::{DeviceCaps, FourCc, PixelFormat, RawFrame, VideoDevice};

/// Runs `f`, turning a panic inside the `v4l` crate into an error.
fn guarded<T>(what: &str, f: impl FnOnce() -> io::Result<T>) -> io::Result<T> {
    catch_unwind(AssertUnwindSafe(f)).unwrap_or_else(|_| {
        Err(io::Error::other(format!(
            "the v4l crate panicked in {what}"
        )))
    })
}

/// An open V4L2 capture node.
pub struct V4l2Device {
    path: String,
    device: Device,
    stream: Option<Stream<'static>>,
}

impl std::fmt::Debug for V4l2Device {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("V4l2Device")
            .field("path", &self.path)
            .field("streaming", &self.stream.is_some())
            .finish()
    }
}

impl V4l2Device {
    /// Opens `path` (read-write, non-blocking: waits are `poll`s with
    /// timeouts).
    pub fn open(path: &str) -> io::Result<Self> {
        Ok(Self {
            path: path.to_string(),
            device: Device::with_path(path)?,
            stream: None,
        })
    }
}

/// `CLOCK_MONOTONIC` in nanoseconds: the clock of V4L2 buffer timestamps.
pub fn monotonic_now_ns() -> u64 {
    let t = rustix::time::clock_gettime(rustix::time::ClockId::Monotonic);
    t.tv_sec as u64 * 1_000_000_000 + t.tv_nsec as u64
}

impl VideoDevice for V4l2Device {
    fn path(&self) -> &str {
        &self.path
    }

    fn caps(&mut self) -> io::Result<DeviceCaps> {
        use v4l::capability::Flags;
        let caps = guarded("QUERYCAP", || self.device.query_caps())?;
        Ok(DeviceCaps {
            driver: caps.driver,
            card: caps.card,
            bus: caps.bus,
            capture: caps.capabilities.contains(Flags::VIDEO_CAPTURE),
            capture_mplane: caps.capabilities.contains(Flags::VIDEO_CAPTURE_MPLANE),
            streaming: caps.capabilities.contains(Flags::STREAMING),
        })
    }

    fn formats(&mut self) -> io::Result<Vec<FourCc>> {
        let list = guarded("ENUM_FMT", || self.device.enum_formats())?;
        Ok(list.into_iter().map(|d| FourCc(d.fourcc.repr)).collect())
    }

    fn format(&mut self) -> io::Result<PixelFormat> {
        let f = guarded("G_FMT", || self.device.format())?;
        Ok(PixelFormat {
            fourcc: FourCc(f.fourcc.repr),
            width: f.width,
            height: f.height,
            bytes_per_line: f.stride,
            size_image: f.size,
        })
    }

    fn set_format(&mut self, want: &PixelFormat) -> io::Result<PixelFormat> {
        let asked = Format::new(want.width, want.height, FourCC::new(&want.fourcc.0));
        let f = guarded("S_FMT", || self.device.set_format(&asked))?;
        Ok(PixelFormat {
            fourcc: FourCc(f.fourcc.repr),
            width: f.width,
            height: f.height,
            bytes_per_line: f.stride,
            size_image: f.size,
        })
    }

    fn set_control(&mut self, id: u32, value: i64) -> io::Result<()> {
        guarded("S_EXT_CTRLS", || {
            self.device.set_control(Control {
                id,
                value: Value::Integer(value),
            })
        })
    }

    fn control(&mut self, id: u32) -> io::Result<i64> {
        let c = guarded("G_EXT_CTRLS", || self.device.control(id))?;
        match c.value {
            Value::Integer(v) => Ok(v),
            Value::Boolean(b) => Ok(i64::from(b)),
            other => Err(io::Error::other(format!(
                "control {id:#x} is not an integer: {other:?}"
            ))),
        }
    }

    fn start(&mut self, buffers: u32) -> io::Result<()> {
        self.stop()?;
        let stream = guarded("REQBUFS", || {
            Stream::with_buffers(&self.device, Type::VideoCapture, buffers)
        })?;
        self.stream = Some(stream);
        Ok(())
    }

    /// The first call queues every buffer and starts streaming (the `v4l`
    /// crate's `next` does both).
    fn dequeue(&mut self, timeout: Duration) -> io::Result<RawFrame> {
        let stream = self
            .stream
            .as_mut()
            .ok_or_else(|| io::Error::other("dequeue before start"))?;
        // poll() takes whole milliseconds; 0 would not wait at all.
        stream.set_timeout(timeout.max(Duration::from_millis(1)));
        let (data, meta) = guarded("DQBUF", || stream.next().map(|(d, m)| (d.to_vec(), *m)))?;
        let ts = meta.timestamp;
        Ok(RawFrame {
            data,
            bytesused: meta.bytesused,
            sequence: meta.sequence,
            timestamp_ns: (ts.sec as u64) * 1_000_000_000 + (ts.usec as u64) * 1000,
            flags: meta.flags.into(),
        })
    }

    fn stop(&mut self) -> io::Result<()> {
        let Some(mut stream) = self.stream.take() else {
            return Ok(());
        };
        let stopped = guarded("STREAMOFF", || stream.stop());
        // The stream's drop stops again and panics on failure.
        let _ = catch_unwind(AssertUnwindSafe(move || drop(stream)));
        stopped
    }

    fn now_ns(&self) -> u64 {
        monotonic_now_ns()
    }
}
