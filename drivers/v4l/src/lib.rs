//! lamina's `v4l` camera backend: V4L2 capture devices (UVC webcams and
//! industrial UVC cameras, sensor drivers on embedded boards) as a lamina
//! [`Camera`](lamina_drivers::Camera).
//!
//! - [`V4lFactory`] lists `/dev/video*` capture nodes and opens them
//!   (backend `v4l`, selector `v4l:/dev/video0` or `v4l:path=…,size=WxH`);
//! - [`V4lCamera`] is the camera logic: format negotiation, exposure and
//!   gain, frame checks, software-trigger emulation; it runs over the
//!   [`VideoDevice`] seam, so all of that is tested on fakes;
//! - [`V4l2Device`] implements the seam with the `v4l` crate.
//!
//! # Setup
//! Build lamina with `--features v4l` (needs `libclang-dev`: the `v4l`
//! crate generates its kernel bindings with bindgen). The service user must
//! be in group `video`; `systemd/70-lamina.rules` makes that explicit for
//! every capture node. `lamina devices` lists what is seen, including nodes
//! it may not open and why.
//!
//! # Formats
//! lamina takes grey formats only: `Y16` (16 bits), `Y12`, `Y10` (in the
//! low bits of little-endian 16-bit words), `GREY` (8 bits). For
//! `bit_depth` b it asks for the shallowest format that holds b bits (then
//! deeper, then shallower ones) among those `ENUM_FMT` lists. `S_FMT`
//! adjusts instead of failing, so lamina checks what it returned: another
//! grey format is taken and reported (`CameraMode::bit_depth`); a non-grey
//! format is `device_unsupported` naming both; a size other than the
//! selector's `size` is `device_unsupported`; a `bytesperline` shorter than
//! a row is `device_protocol`. Row padding (`bytesperline` > row) is
//! handled. Single-planar only: multi-planar devices are refused.
//!
//! # Exposure and gain
//! Exposure: `V4L2_CID_EXPOSURE_AUTO` is set to manual (cameras without it
//! are skipped), then `V4L2_CID_EXPOSURE_ABSOLUTE` in 100 µs units (rounded
//! up); the reported exposure is what the control reads back × 100 µs.
//! Gain: V4L2 gain units are driver-specific, so lamina sends
//! round(gain × `gain_unity`) (selector key, default 1) to `V4L2_CID_GAIN`,
//! else `V4L2_CID_ANALOGUE_GAIN`, and reports read-back ÷ `gain_unity`.
//!
//! # Frames
//! mmap streaming with `buffers` buffers (default 4). Each frame's
//! `bytesused` (not the buffer length) is checked against one image: short
//! frames (USB bandwidth trouble) and buffers flagged `V4L2_BUF_FLAG_ERROR`
//! are dropped; `bytesused` larger than the buffer is a protocol error. The
//! driver's 32-bit sequence numbers are unwrapped; a gap is a lost frame
//! ([`StreamStats::lost`]). Timestamps are the driver's: the exposure start
//! when the buffer says `TSTAMP_SRC_SOE` (uvcvideo does), otherwise the
//! end-of-frame timestamp minus the exposure time.
//!
//! # Trigger modes
//! - `FreeRun`: frames as they come; `frame_id` is the driver's unwrapped
//!   sequence, so a lost or dropped frame shows as a gap to lamina's verifier.
//! - `Software`: UVC cameras have no trigger. lamina keeps the camera
//!   free-running, and `trigger()` only records the time (CLOCK_MONOTONIC,
//!   plus `settle_us`); the next `grab` returns the first frame whose
//!   exposure *started* at or after that time, discarding older ones
//!   ([`StreamStats::stale`]). `frame_id` counts the triggers answered. This
//!   is frame *selection*, not triggering: the wait is up to one frame
//!   period plus the exposure, and the selection is only as good as the
//!   driver's timestamps (see Quirks). It needs monotonic timestamps.
//! - `Hardware`: `device_unsupported`. V4L2 has no standard trigger control;
//!   use a GenICam camera (aravis backend) for hardware triggering.
//!
//! # Testing
//! `tests/fake.rs` drives [`V4lCamera`] over fake [`VideoDevice`]s (format
//! substitution, padded rows, short `bytesused`, sequence gaps and wrap,
//! corrupt buffers, end-of-frame timestamps, silence). `tests/shim.rs`
//! builds `shim/fake_v4l.c` with `cc` and re-runs itself under
//! `LD_PRELOAD`, so the real [`V4l2Device`] and the unchanged `v4l` crate
//! stream from a memory-backed `/dev/video0` (no kernel module needed).
//!
//! # Threads
//! [`V4lCamera`] is `Send`, not `Sync`: one thread owns it. Every wait is a
//! `poll` with the caller's timeout; nothing blocks without a bound.
//!
//! # Quirks
//! - The `v4l` crate 0.14 panics in `query_controls` on control types it
//!   does not know (fixed upstream, unreleased): lamina never calls it, and
//!   runs the other `v4l` calls that can panic (non-UTF-8 `QUERYCAP` names,
//!   a failing `STREAMOFF` in its stream's drop) under `catch_unwind`.
//! - UVC cameras create two nodes per camera; the second is a metadata node
//!   without video capture, which `list` skips.
//! - Streaming starts at the first `grab` (the `v4l` crate queues all
//!   buffers and calls `STREAMON` in its first `next`), so the first grab
//!   also waits for the sensor to start (often 100–500 ms on UVC).
//! - uvcvideo timestamps are from the host's USB stack, corrected with the
//!   camera's clock only when the camera sends SCR data: the exposure start
//!   may be off by a few milliseconds. Add `settle_us` (e.g. the frame
//!   period) if frames that started just before the pattern change appear.
//! - Y10/Y12 are masked to their depth: some USB bridges leave junk in the
//!   unused high bits.
//! - Many UVC cameras only offer YUYV/MJPEG: they are refused with the
//!   formats they offer. Some "mono" UVC cameras offer GREY or Y16 only at
//!   some sizes: pass `size=WxH` from `v4l2-ctl --list-formats-ext`.
//! - Sensor drivers without `V4L2_CID_EXPOSURE_ABSOLUTE` (only
//!   `V4L2_CID_EXPOSURE`, in lines) are refused: their units depend on the
//!   line time.
//! - A node another program streams from answers `EBUSY`: that is
//!   `device_backend` ([`V4lError::Busy`], whose help says to find the
//!   program with `fuser -v`), not `device_busy`, which means another
//!   lamina job holds the device.

mod camera;
mod device;
mod factory;
mod real;

pub use camera::{StreamStats, V4lCamera, V4lOptions};
pub use device::{
    BUF_FLAG_ERROR, BUF_FLAG_TIMESTAMP_MASK, BUF_FLAG_TIMESTAMP_MONOTONIC,
    BUF_FLAG_TSTAMP_SRC_MASK, BUF_FLAG_TSTAMP_SRC_SOE, DeviceCaps, FourCc, PixelFormat, RawFrame,
    V4lError, VideoDevice, cid, to_driver_error,
};
pub use factory::{V4lFactory, options};
pub use real::{V4l2Device, monotonic_now_ns};
