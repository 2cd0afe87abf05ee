//! [`V4lCamera`]: the [`Camera`] logic over any [`VideoDevice`] — format
//! negotiation, exposure and gain, frame checks (bytesused, error flag,
//! sequence gaps), and the software-trigger emulation by timestamp. All of
//! it is tested on fake devices (`tests/fake.rs`).

use std::collections::VecDeque;
use std::io;
use std::time::{Duration, Instant};

use lamina_drivers::{
    Camera, CameraConfig, CameraMode, DeviceInfo, DriverError, Frame, Result, TriggerMode,
};

use crate::device::{
    BUF_FLAG_ERROR, BUF_FLAG_TIMESTAMP_MASK, BUF_FLAG_TIMESTAMP_MONOTONIC,
    BUF_FLAG_TSTAMP_SRC_MASK, BUF_FLAG_TSTAMP_SRC_SOE, EINVAL, FourCc, PixelFormat, RawFrame,
    VideoDevice, cid, to_driver_error,
};

/// Options from the selector (`v4l:path=…,size=WxH,gain_unity=N,…`).
#[derive(Clone, Debug, PartialEq)]
pub struct V4lOptions {
    /// Frame size to ask for; `None` keeps the driver's current size.
    pub size: Option<(u32, u32)>,
    /// Raw gain-control value meaning a linear gain of 1.0 (V4L2 gain units
    /// are driver-specific). Default 1.
    pub gain_unity: f64,
    /// Added to the trigger time when selecting the frame for a software
    /// trigger (µs): margin for readout and pattern settling. Default 0.
    pub settle_us: u64,
    /// mmap buffers to stream with. Default 4.
    pub buffers: u32,
}

impl Default for V4lOptions {
    fn default() -> Self {
        Self {
            size: None,
            gain_unity: 1.0,
            settle_us: 0,
            buffers: 4,
        }
    }
}

/// Counters of what the camera dropped, for logs and tests.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct StreamStats {
    /// Frames the driver's sequence numbers say were lost (gaps).
    pub lost: u64,
    /// Buffers dropped because `bytesused` was short of one image.
    pub short: u64,
    /// Buffers dropped because the driver flagged them as corrupt.
    pub corrupt: u64,
    /// Frames skipped in software-trigger mode because they started
    /// before the trigger.
    pub stale: u64,
}

/// A V4L2 camera. See the crate docs for the trigger semantics.
#[derive(Debug)]
pub struct V4lCamera<D: VideoDevice> {
    device: D,
    info: DeviceInfo,
    options: V4lOptions,
    format: Option<PixelFormat>,
    mode: Option<CameraMode>,
    trigger: Option<TriggerMode>,
    /// Software-trigger times (device clock, ns) not yet answered by a grab.
    pending_triggers: VecDeque<u64>,
    /// Software-trigger frames delivered (their frame ids).
    triggered_frames: u64,
    last_sequence: Option<u64>,
    stats: StreamStats,
}

impl<D: VideoDevice> V4lCamera<D> {
    /// Wraps an open device after checking it can capture single-planar
    /// frames by mmap streaming.
    pub fn new(mut device: D, info: DeviceInfo, options: V4lOptions) -> Result<Self> {
        let path = device.path().to_string();
        let caps = device
            .caps()
            .map_err(|e| to_driver_error(&path, "query capabilities", Duration::ZERO, e))?;
        if !caps.capture {
            let what = if caps.capture_mplane {
                "only multi-planar capture (lamina takes single-planar V4L2 cameras)"
            } else {
                "video capture (this node is not a capture device: metadata or output node?)"
            };
            return Err(DriverError::Unsupported {
                device: path,
                what: what.into(),
            });
        }
        if !caps.streaming {
            return Err(DriverError::Unsupported {
                device: path,
                what: "streaming (mmap) I/O".into(),
            });
        }
        Ok(Self {
            device,
            info,
            options,
            format: None,
            mode: None,
            trigger: None,
            pending_triggers: VecDeque::new(),
            triggered_frames: 0,
            last_sequence: None,
            stats: StreamStats::default(),
        })
    }

    /// What was dropped since `start`.
    pub fn stats(&self) -> StreamStats {
        self.stats
    }

    /// The negotiated format (after `configure`).
    pub fn pixel_format(&self) -> Option<PixelFormat> {
        self.format
    }

    /// The device (tests inspect their fakes).
    pub fn device(&self) -> &D {
        &self.device
    }

    fn path(&self) -> String {
        self.device.path().to_string()
    }

    fn io(&self, operation: &'static str, after: Duration) -> impl Fn(io::Error) -> DriverError {
        let path = self.path();
        move |e| to_driver_error(&path, operation, after, e)
    }

    /// Grey formats in the order to try for `bit_depth`: the shallowest
    /// that holds `bit_depth` bits first, then the deeper ones, then the
    /// shallower ones, deepest first.
    fn preference(bit_depth: u8) -> Vec<FourCc> {
        let mut deep: Vec<FourCc> = FourCc::GREY_FORMATS
            .into_iter()
            .filter(|f| f.grey_depth().unwrap_or(0) >= bit_depth)
            .collect();
        deep.reverse();
        let shallow = FourCc::GREY_FORMATS
            .into_iter()
            .filter(|f| f.grey_depth().unwrap_or(0) < bit_depth);
        deep.into_iter().chain(shallow).collect()
    }

    fn negotiate(&mut self, bit_depth: u8) -> Result<PixelFormat> {
        let path = self.path();
        let offered = self
            .device
            .formats()
            .map_err(self.io("enumerate formats", Duration::ZERO))?;
        let Some(fourcc) = Self::preference(bit_depth)
            .into_iter()
            .find(|f| offered.contains(f))
        else {
            return Err(DriverError::Unsupported {
                device: path,
                what: format!(
                    "a grey format (offers {}; lamina takes Y16, Y12, Y10 or GREY)",
                    offered
                        .iter()
                        .map(|f| f.to_string())
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            });
        };
        let current = self
            .device
            .format()
            .map_err(self.io("get format", Duration::ZERO))?;
        let (width, height) = self.options.size.unwrap_or((current.width, current.height));
        let want = PixelFormat {
            fourcc,
            width,
            height,
            bytes_per_line: 0,
            size_image: 0,
        };
        let got = self
            .device
            .set_format(&want)
            .map_err(self.io("set format", Duration::ZERO))?;
        // S_FMT adjusts instead of failing: check every field we rely on.
        let Some(bytes) = got.fourcc.grey_bytes() else {
            return Err(DriverError::Unsupported {
                device: path,
                what: format!(
                    "{fourcc} as it claimed: asked for {fourcc}, the driver set {}",
                    got.fourcc
                ),
            });
        };
        if self.options.size.is_some() && (got.width, got.height) != (width, height) {
            return Err(DriverError::Unsupported {
                device: path,
                what: format!(
                    "{width}x{height} in {fourcc}: the driver set {}x{} (choose a listed size)",
                    got.width, got.height
                ),
            });
        }
        if got.width == 0 || got.height == 0 {
            return Err(DriverError::Protocol {
                device: path,
                reason: format!("S_FMT returned an empty {}x{} image", got.width, got.height),
            });
        }
        let row = got.width * bytes;
        // Some drivers leave bytesperline 0 (meaning packed rows).
        let bytes_per_line = if got.bytes_per_line == 0 {
            row
        } else {
            got.bytes_per_line
        };
        if bytes_per_line < row {
            return Err(DriverError::Protocol {
                device: path,
                reason: format!(
                    "S_FMT returned bytesperline {} < {} for {}x{} {}",
                    got.bytes_per_line, row, got.width, got.height, got.fourcc
                ),
            });
        }
        Ok(PixelFormat {
            bytes_per_line,
            ..got
        })
    }

    fn set_exposure(&mut self, exposure_us: u32) -> Result<u32> {
        let path = self.path();
        // Manual exposure first; a camera without the auto control has
        // manual exposure only.
        match self
            .device
            .set_control(cid::EXPOSURE_AUTO, cid::EXPOSURE_MANUAL)
        {
            Err(e) if e.raw_os_error() != Some(EINVAL) => {
                return Err(self.io("set exposure_auto", Duration::ZERO)(e));
            }
            _ => {}
        }
        let units = i64::from(exposure_us.div_ceil(100).max(1));
        self.device
            .set_control(cid::EXPOSURE_ABSOLUTE, units)
            .map_err(|e| match e.raw_os_error() {
                Some(EINVAL) => DriverError::Unsupported {
                    device: path.clone(),
                    what: "V4L2_CID_EXPOSURE_ABSOLUTE (exposure in 100 µs units)".into(),
                },
                _ => to_driver_error(&path, "set exposure", Duration::ZERO, e),
            })?;
        let set = self
            .device
            .control(cid::EXPOSURE_ABSOLUTE)
            .map_err(self.io("get exposure", Duration::ZERO))?;
        u32::try_from(set.saturating_mul(100)).map_err(|_| DriverError::Protocol {
            device: path,
            reason: format!("exposure_absolute reads back {set}"),
        })
    }

    fn set_gain(&mut self, gain: f64) -> Result<f64> {
        let path = self.path();
        let unity = self.options.gain_unity;
        let raw = (gain * unity).round() as i64;
        for id in [cid::GAIN, cid::ANALOGUE_GAIN] {
            match self.device.set_control(id, raw) {
                Ok(()) => {
                    let set = self
                        .device
                        .control(id)
                        .map_err(self.io("get gain", Duration::ZERO))?;
                    return Ok(set as f64 / unity);
                }
                Err(e) if e.raw_os_error() == Some(EINVAL) => continue,
                Err(e) => return Err(to_driver_error(&path, "set gain", Duration::ZERO, e)),
            }
        }
        if (gain - 1.0).abs() < 1e-9 {
            return Ok(1.0); // no gain control: the sensor's fixed gain
        }
        Err(DriverError::Unsupported {
            device: path,
            what: format!("gain {gain} (no V4L2_CID_GAIN or V4L2_CID_ANALOGUE_GAIN)"),
        })
    }

    /// Unwraps the 32-bit sequence and counts gaps.
    fn track_sequence(&mut self, sequence: u32) -> u64 {
        let unwrapped = match self.last_sequence {
            None => u64::from(sequence),
            Some(last) => {
                let mut s = (last & !0xffff_ffff) | u64::from(sequence);
                if s <= last {
                    s += 1 << 32;
                }
                s
            }
        };
        if let Some(last) = self.last_sequence {
            self.stats.lost += unwrapped - last - 1;
        }
        self.last_sequence = Some(unwrapped);
        unwrapped
    }

    /// The exposure start of `raw` on the device clock, estimated from its
    /// timestamp source.
    fn exposure_start_ns(&self, raw: &RawFrame) -> u64 {
        if raw.flags & BUF_FLAG_TSTAMP_SRC_MASK == BUF_FLAG_TSTAMP_SRC_SOE {
            raw.timestamp_ns
        } else {
            let exposure_ns = u64::from(self.mode.as_ref().map_or(0, |m| m.exposure_us)) * 1000;
            raw.timestamp_ns.saturating_sub(exposure_ns)
        }
    }

    /// Turns a buffer into pixels, or `None` if it must be dropped.
    fn pixels(&mut self, raw: &RawFrame) -> Result<Option<Vec<u16>>> {
        let path = self.path();
        let format = self.format.ok_or_else(|| DriverError::InvalidState {
            device: path.clone(),
            reason: "grab before configure".into(),
        })?;
        if raw.flags & BUF_FLAG_ERROR != 0 {
            self.stats.corrupt += 1;
            return Ok(None);
        }
        let used = raw.bytesused as usize;
        if used > raw.data.len() {
            return Err(DriverError::Protocol {
                device: path,
                reason: format!(
                    "bytesused {} > buffer length {} (sequence {})",
                    raw.bytesused,
                    raw.data.len(),
                    raw.sequence
                ),
            });
        }
        let bytes = format.fourcc.grey_bytes().unwrap_or(1) as usize;
        let (w, h, stride) = (
            format.width as usize,
            format.height as usize,
            format.bytes_per_line as usize,
        );
        let needed = stride * (h - 1) + w * bytes;
        if used < needed {
            self.stats.short += 1;
            return Ok(None);
        }
        let depth = format.fourcc.grey_depth().unwrap_or(8);
        let mask: u16 = if depth >= 16 {
            u16::MAX
        } else {
            (1u16 << depth) - 1
        };
        let mut out = Vec::with_capacity(w * h);
        for row in raw.data[..used].chunks(stride).take(h) {
            let row = &row[..w * bytes];
            if bytes == 1 {
                out.extend(row.iter().map(|b| u16::from(*b)));
            } else {
                // Y10/Y12 put junk in the unused high bits on some
                // bridges: mask to the format's depth.
                out.extend(
                    row.chunks_exact(2)
                        .map(|p| u16::from_le_bytes([p[0], p[1]]) & mask),
                );
            }
        }
        Ok(Some(out))
    }
}

impl<D: VideoDevice> Camera for V4lCamera<D> {
    fn info(&self) -> DeviceInfo {
        self.info.clone()
    }

    /// Negotiates a grey format for `bit_depth` (adapting to what `S_FMT`
    /// gave, refusing non-grey substitutions), sets manual exposure (100 µs
    /// steps, rounded up) and gain, and reports what the device read back.
    fn configure(&mut self, config: &CameraConfig) -> Result<CameraMode> {
        if self.trigger.is_some() {
            return Err(DriverError::InvalidState {
                device: self.path(),
                reason: "configure while streaming; stop first".into(),
            });
        }
        let format = self.negotiate(config.bit_depth)?;
        let exposure_us = self.set_exposure(config.exposure_us)?;
        let gain = self.set_gain(config.gain)?;
        let mode = CameraMode {
            width: format.width,
            height: format.height,
            bit_depth: format.fourcc.grey_depth().unwrap_or(8),
            exposure_us,
            gain,
        };
        self.format = Some(format);
        self.mode = Some(mode.clone());
        Ok(mode)
    }

    /// `FreeRun` and `Software` stream continuously (see the crate docs);
    /// `Hardware` is unsupported: V4L2 has no standard trigger control.
    fn start(&mut self, trigger: TriggerMode) -> Result<()> {
        let path = self.path();
        if self.format.is_none() {
            return Err(DriverError::InvalidState {
                device: path,
                reason: "start before configure".into(),
            });
        }
        if self.trigger.is_some() {
            return Err(DriverError::InvalidState {
                device: path,
                reason: "start while already started".into(),
            });
        }
        if let TriggerMode::Hardware { line } = trigger {
            return Err(DriverError::Unsupported {
                device: path,
                what: format!(
                    "hardware trigger on line {line}: V4L2 has no standard trigger control; use a GenICam camera (aravis) or software trigger"
                ),
            });
        }
        self.device
            .start(self.options.buffers)
            .map_err(self.io("start streaming", Duration::ZERO))?;
        self.trigger = Some(trigger);
        self.pending_triggers.clear();
        self.triggered_frames = 0;
        self.last_sequence = None;
        self.stats = StreamStats::default();
        Ok(())
    }

    /// Records the trigger time on the buffer clock; the next `grab`
    /// returns the first frame that started exposing after it.
    fn trigger(&mut self) -> Result<()> {
        if self.trigger != Some(TriggerMode::Software) {
            return Err(DriverError::InvalidState {
                device: self.path(),
                reason: format!("trigger in mode {:?}; start in Software mode", self.trigger),
            });
        }
        let at = self.device.now_ns() + self.options.settle_us * 1000;
        self.pending_triggers.push_back(at);
        Ok(())
    }

    fn grab(&mut self, timeout: Duration) -> Result<Frame> {
        let path = self.path();
        let Some(trigger) = self.trigger else {
            return Err(DriverError::InvalidState {
                device: path,
                reason: "grab before start".into(),
            });
        };
        let wanted_after =
            match trigger {
                TriggerMode::Software => Some(*self.pending_triggers.front().ok_or_else(|| {
                    DriverError::InvalidState {
                        device: path.clone(),
                        reason: "grab in Software mode without a trigger".into(),
                    }
                })?),
                _ => None,
            };
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(DriverError::Timeout {
                    device: path,
                    operation: "grab",
                    after: timeout,
                });
            }
            let raw = self
                .device
                .dequeue(left)
                .map_err(|e| to_driver_error(&path, "grab", timeout, e))?;
            let sequence = self.track_sequence(raw.sequence);
            let start_ns = self.exposure_start_ns(&raw);
            if let Some(after) = wanted_after {
                if raw.flags & BUF_FLAG_TIMESTAMP_MASK != BUF_FLAG_TIMESTAMP_MONOTONIC {
                    return Err(DriverError::Unsupported {
                        device: path,
                        what: "software trigger: the driver's buffer timestamps are not on CLOCK_MONOTONIC".into(),
                    });
                }
                if start_ns < after {
                    self.stats.stale += 1;
                    continue;
                }
            }
            let Some(pixels) = self.pixels(&raw)? else {
                continue;
            };
            let mode = self
                .mode
                .clone()
                .unwrap_or_else(|| unreachable!("configured"));
            let frame_id = match trigger {
                TriggerMode::Software => {
                    self.pending_triggers.pop_front();
                    self.triggered_frames += 1;
                    self.triggered_frames
                }
                _ => sequence,
            };
            return Ok(Frame {
                pixels,
                width: mode.width,
                height: mode.height,
                bit_depth: mode.bit_depth,
                frame_id,
                timestamp_ns: start_ns,
                exposure_us: mode.exposure_us,
            });
        }
    }

    fn stop(&mut self) -> Result<()> {
        if self.trigger.take().is_none() {
            return Ok(());
        }
        self.pending_triggers.clear();
        self.device
            .stop()
            .map_err(self.io("stop streaming", Duration::ZERO))
    }
}

impl<D: VideoDevice> Drop for V4lCamera<D> {
    fn drop(&mut self) {
        let _ = self.stop();
    }
}
