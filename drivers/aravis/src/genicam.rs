//! The GenICam feature logic of one camera, over any [`Transport`]: pixel
//! format negotiation, exposure, gain and ROI, trigger setup, the stream's
//! buffer pool, frame-id unwrapping and buffer-status accounting.
//!
//! [`GenicamCamera`] is what the worker thread ([`crate::worker`]) owns; it
//! knows SFNC feature names but nothing of Aravis, so every rule here is unit
//! tested against a scripted transport (see the tests at the bottom).

use std::time::{Duration, Instant};

use lamina_drivers::{CameraConfig, CameraMode, DriverError, Frame, Result, TriggerMode};

use crate::transport::{BufferStatus, Delivered, Transport, TransportError};

/// The monochrome pixel formats lamina reads (unpacked: one byte, or two
/// little-endian bytes, per pixel).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MonoFormat {
    /// 8 bits.
    Mono8,
    /// 10 bits in 16.
    Mono10,
    /// 12 bits in 16.
    Mono12,
    /// 16 bits.
    Mono16,
}

impl MonoFormat {
    /// Every format, shallowest first.
    pub const ALL: [MonoFormat; 4] = [Self::Mono8, Self::Mono10, Self::Mono12, Self::Mono16];

    /// The SFNC enumeration entry name.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Mono8 => "Mono8",
            Self::Mono10 => "Mono10",
            Self::Mono12 => "Mono12",
            Self::Mono16 => "Mono16",
        }
    }

    /// Significant bits per pixel.
    pub fn bits(&self) -> u8 {
        match self {
            Self::Mono8 => 8,
            Self::Mono10 => 10,
            Self::Mono12 => 12,
            Self::Mono16 => 16,
        }
    }

    /// Bytes per pixel in the buffer.
    pub fn bytes(&self) -> usize {
        if *self == Self::Mono8 { 1 } else { 2 }
    }

    /// The PFNC code buffers carry.
    pub fn pfnc(&self) -> u32 {
        match self {
            Self::Mono8 => 0x0108_0001,
            Self::Mono10 => 0x0110_0003,
            Self::Mono12 => 0x0110_0005,
            Self::Mono16 => 0x0110_0007,
        }
    }

    /// Pixels of a `width × height` image from `data`, in the low bits.
    fn decode(&self, data: &[u8], width: u32, height: u32) -> Option<Vec<u16>> {
        let n = width as usize * height as usize;
        let bytes = data.get(..n * self.bytes())?;
        Some(match self {
            Self::Mono8 => bytes.iter().map(|&b| u16::from(b)).collect(),
            _ => {
                let mask = if self.bits() == 16 {
                    u16::MAX
                } else {
                    (1u16 << self.bits()) - 1
                };
                bytes
                    .chunks_exact(2)
                    .map(|c| u16::from_le_bytes([c[0], c[1]]) & mask)
                    .collect()
            }
        })
    }
}

/// Picks the format for `bit_depth` among the `offered` `PixelFormat`
/// entries: the shallowest mono format with at least `bit_depth` bits.
/// Fails with [`DriverError::Unsupported`] when the camera has none that deep.
pub fn negotiate_format(device: &str, bit_depth: u8, offered: &[String]) -> Result<MonoFormat> {
    MonoFormat::ALL
        .into_iter()
        .find(|f| f.bits() >= bit_depth && offered.iter().any(|o| o == f.name()))
        .ok_or_else(|| DriverError::Unsupported {
            device: device.to_string(),
            what: format!(
                "a {bit_depth}-bit monochrome pixel format (it offers {}; lamina reads Mono8, Mono10, Mono12 and Mono16)",
                if offered.is_empty() {
                    "none".to_string()
                } else {
                    offered.join(", ")
                }
            ),
        })
}

/// Unwraps 16-bit GigE Vision block ids into a 64-bit counter in which
/// consecutive frames differ by one.
///
/// GigE Vision 1.x reserves block id 0, so a conforming camera counts
/// 65534, 65535, 1, 2…; others count through 0. A counter that has ever
/// shown 0 is taken to count through it; until then a wrap landing on 1 is
/// one step. (The one case this cannot tell apart — a through-zero camera
/// that loses exactly frame 0 at its first wrap — still ends in a timeout
/// or an incomplete buffer, since every frame is triggered.) Counters wider
/// than 16 bits (USB3 Vision, GigE Vision 2 extended ids) pass through.
#[derive(Clone, Debug, Default)]
pub struct FrameIdUnwrapper {
    last_raw: Option<u64>,
    unwrapped: u64,
    zero_seen: bool,
    wide: bool,
}

impl FrameIdUnwrapper {
    /// A fresh unwrapper: the first id is taken as it is.
    pub fn new() -> Self {
        Self::default()
    }

    /// The unwrapped counter of the next frame, whose raw id is `raw`.
    pub fn next(&mut self, raw: u64) -> u64 {
        if raw > 0xFFFF {
            self.wide = true;
        }
        if self.wide {
            self.last_raw = Some(raw);
            self.unwrapped = raw;
            return raw;
        }
        if raw == 0 {
            self.zero_seen = true;
        }
        match self.last_raw {
            None => self.unwrapped = raw,
            Some(last) => {
                let mut step = (raw + 0x1_0000 - last) & 0xFFFF;
                if raw < last && step > 0 && !self.zero_seen {
                    step -= 1;
                }
                self.unwrapped += step;
            }
        }
        self.last_raw = Some(raw);
        self.unwrapped
    }
}

/// What the camera delivered since it was opened.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct FrameStats {
    /// Complete frames handed out.
    pub complete: u64,
    /// Buffers that arrived incomplete or failed (reported as errors).
    pub incomplete: u64,
    /// Frames missing from the counter sequence (gaps in `frame_id`).
    pub lost: u64,
}

/// Options a selector may add to a camera.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct CameraOptions {
    /// Buffers in the stream's pool.
    pub buffers: usize,
    /// Region of interest `(x, y, width, height)`; the camera's current one if `None`.
    pub roi: Option<(i64, i64, i64, i64)>,
}

impl Default for CameraOptions {
    fn default() -> Self {
        Self {
            buffers: 8,
            roi: None,
        }
    }
}

/// How often a grab that times out checks that the device still answers.
const LIVENESS_INTERVAL: Duration = Duration::from_secs(1);

/// One camera's state, over transport `T`.
#[derive(Debug)]
pub struct GenicamCamera<T> {
    transport: T,
    device: String,
    options: CameraOptions,
    format: Option<MonoFormat>,
    mode: Option<CameraMode>,
    running: Option<TriggerMode>,
    ids: FrameIdUnwrapper,
    last_id: Option<u64>,
    stats: FrameStats,
    last_liveness: Option<Instant>,
}

impl<T: Transport> GenicamCamera<T> {
    /// Wraps `transport` of the device named `device` (used in errors).
    pub fn new(transport: T, device: impl Into<String>, options: CameraOptions) -> Self {
        Self {
            transport,
            device: device.into(),
            options,
            format: None,
            mode: None,
            running: None,
            ids: FrameIdUnwrapper::new(),
            last_id: None,
            stats: FrameStats::default(),
            last_liveness: None,
        }
    }

    /// The transport (tests inspect the scripted one).
    pub fn transport(&self) -> &T {
        &self.transport
    }

    /// Frame accounting so far.
    pub fn stats(&self) -> FrameStats {
        self.stats
    }

    fn err(&self, e: TransportError) -> DriverError {
        map_error(&self.device, e)
    }

    /// Applies `config`: pixel format, ROI, exposure, gain. Returns what the
    /// camera actually set, read back from it.
    pub fn configure(&mut self, config: &CameraConfig) -> Result<CameraMode> {
        if self.running.is_some() {
            return Err(DriverError::InvalidState {
                device: self.device.clone(),
                reason: "configure() during acquisition; stop() first".into(),
            });
        }
        let offered = self
            .transport
            .enum_entries("PixelFormat")
            .map_err(|e| self.err(e))?;
        let format = negotiate_format(&self.device, config.bit_depth, &offered)?;
        self.transport
            .set_enum("PixelFormat", format.name())
            .map_err(|e| self.err(e))?;
        if let Some((x, y, w, h)) = self.options.roi {
            // Offsets to 0 first, so any width up to the sensor's fits.
            for (feature, value) in [
                ("OffsetX", 0),
                ("OffsetY", 0),
                ("Width", w),
                ("Height", h),
                ("OffsetX", x),
                ("OffsetY", y),
            ] {
                self.set_integer_checked(feature, value)?;
            }
        }
        let exposure_us = self.set_exposure(config.exposure_us)?;
        let gain = self.set_gain(config.gain)?;
        let width = self
            .transport
            .get_integer("Width")
            .map_err(|e| self.err(e))?;
        let height = self
            .transport
            .get_integer("Height")
            .map_err(|e| self.err(e))?;
        let mode = CameraMode {
            width: u32::try_from(width).unwrap_or(0),
            height: u32::try_from(height).unwrap_or(0),
            bit_depth: format.bits(),
            exposure_us,
            gain,
        };
        self.format = Some(format);
        self.mode = Some(mode.clone());
        Ok(mode)
    }

    fn set_integer_checked(&mut self, feature: &str, value: i64) -> Result<()> {
        let (lo, hi) = self
            .transport
            .integer_bounds(feature)
            .map_err(|e| self.err(e))?;
        if !(lo..=hi).contains(&value) {
            return Err(DriverError::InvalidSetting {
                device: self.device.clone(),
                reason: format!("{feature} {value} is outside {lo}..={hi}"),
            });
        }
        self.transport
            .set_integer(feature, value)
            .map_err(|e| self.err(e))
    }

    /// Turns `feature`Auto off where the camera has it.
    fn auto_off(&mut self, feature: &str) -> Result<()> {
        if self.transport.is_available(feature) {
            self.transport
                .set_enum(feature, "Off")
                .map_err(|e| self.err(e))?;
        }
        Ok(())
    }

    fn set_exposure(&mut self, exposure_us: u32) -> Result<u32> {
        self.auto_off("ExposureAuto")?;
        let feature = ["ExposureTime", "ExposureTimeAbs"]
            .into_iter()
            .find(|f| self.transport.is_available(f))
            .ok_or_else(|| DriverError::Unsupported {
                device: self.device.clone(),
                what: "exposure control (no ExposureTime or ExposureTimeAbs feature)".into(),
            })?;
        let (lo, hi) = self
            .transport
            .float_bounds(feature)
            .map_err(|e| self.err(e))?;
        let want = f64::from(exposure_us);
        if !(lo..=hi).contains(&want) {
            return Err(DriverError::InvalidSetting {
                device: self.device.clone(),
                reason: format!("exposure {exposure_us} µs is outside {lo}..={hi} µs"),
            });
        }
        self.transport
            .set_float(feature, want)
            .map_err(|e| self.err(e))?;
        let got = self.transport.get_float(feature).map_err(|e| self.err(e))?;
        Ok(got.round().clamp(0.0, f64::from(u32::MAX)) as u32)
    }

    /// Sets linear `gain`: SFNC `Gain` is in dB; `GainRaw` (older cameras,
    /// and the Aravis fake) is taken as linear device units.
    fn set_gain(&mut self, gain: f64) -> Result<f64> {
        self.auto_off("GainAuto")?;
        if self.transport.is_available("Gain") {
            let db = 20.0 * gain.log10();
            let (lo, hi) = self
                .transport
                .float_bounds("Gain")
                .map_err(|e| self.err(e))?;
            if !(lo..=hi).contains(&db) {
                return Err(DriverError::InvalidSetting {
                    device: self.device.clone(),
                    reason: format!(
                        "gain {gain} ({db:.2} dB) is outside {lo}..={hi} dB (linear {:.3}..={:.3})",
                        10f64.powf(lo / 20.0),
                        10f64.powf(hi / 20.0)
                    ),
                });
            }
            self.transport
                .set_float("Gain", db)
                .map_err(|e| self.err(e))?;
            let got = self.transport.get_float("Gain").map_err(|e| self.err(e))?;
            return Ok(10f64.powf(got / 20.0));
        }
        if self.transport.is_available("GainRaw") {
            self.set_integer_checked("GainRaw", gain.round() as i64)?;
            let got = self
                .transport
                .get_integer("GainRaw")
                .map_err(|e| self.err(e))?;
            return Ok(got as f64);
        }
        if gain == 1.0 {
            return Ok(1.0);
        }
        Err(DriverError::Unsupported {
            device: self.device.clone(),
            what: format!("gain {gain} (no Gain or GainRaw feature)"),
        })
    }

    /// Sets up the FrameStart trigger for `mode`: every other trigger off,
    /// then `TriggerMode` Off (free run) or `TriggerSource` Software / LineN,
    /// `TriggerActivation` RisingEdge and `TriggerMode` On.
    pub fn setup_trigger(&mut self, mode: TriggerMode) -> Result<()> {
        if self.transport.is_available("AcquisitionMode") {
            self.transport
                .set_enum("AcquisitionMode", "Continuous")
                .map_err(|e| self.err(e))?;
        }
        let has_selector = self.transport.is_available("TriggerSelector");
        if has_selector {
            let selectors = self
                .transport
                .enum_entries("TriggerSelector")
                .map_err(|e| self.err(e))?;
            if !selectors.iter().any(|s| s == "FrameStart") && mode != TriggerMode::FreeRun {
                return Err(DriverError::Unsupported {
                    device: self.device.clone(),
                    what: format!(
                        "frame triggers (TriggerSelector offers {})",
                        selectors.join(", ")
                    ),
                });
            }
            for s in selectors.iter().filter(|s| *s != "FrameStart") {
                self.transport
                    .set_enum("TriggerSelector", s)
                    .map_err(|e| self.err(e))?;
                self.transport
                    .set_enum("TriggerMode", "Off")
                    .map_err(|e| self.err(e))?;
            }
            if selectors.iter().any(|s| s == "FrameStart") {
                self.transport
                    .set_enum("TriggerSelector", "FrameStart")
                    .map_err(|e| self.err(e))?;
            }
        }
        let source = match mode {
            TriggerMode::FreeRun => {
                if self.transport.is_available("TriggerMode") {
                    self.transport
                        .set_enum("TriggerMode", "Off")
                        .map_err(|e| self.err(e))?;
                }
                return Ok(());
            }
            TriggerMode::Software => "Software".to_string(),
            TriggerMode::Hardware { line } => format!("Line{line}"),
        };
        let sources = self
            .transport
            .enum_entries("TriggerSource")
            .map_err(|e| self.err(e))?;
        if !sources.contains(&source) {
            return Err(DriverError::Unsupported {
                device: self.device.clone(),
                what: format!(
                    "trigger source {source} (it offers {})",
                    if sources.is_empty() {
                        "none".into()
                    } else {
                        sources.join(", ")
                    }
                ),
            });
        }
        self.transport
            .set_enum("TriggerSource", &source)
            .map_err(|e| self.err(e))?;
        if matches!(mode, TriggerMode::Hardware { .. })
            && self.transport.is_available("TriggerActivation")
        {
            self.transport
                .set_enum("TriggerActivation", "RisingEdge")
                .map_err(|e| self.err(e))?;
        }
        self.transport
            .set_enum("TriggerMode", "On")
            .map_err(|e| self.err(e))
    }

    /// Starts acquisition in `mode`: trigger setup, a fresh buffer pool,
    /// `AcquisitionStart`.
    pub fn start(&mut self, mode: TriggerMode) -> Result<()> {
        if self.format.is_none() {
            return Err(DriverError::InvalidState {
                device: self.device.clone(),
                reason: "start() before configure()".into(),
            });
        }
        if self.running.is_some() {
            self.stop()?;
        }
        self.setup_trigger(mode)?;
        self.transport
            .open_stream(self.options.buffers)
            .map_err(|e| self.err(e))?;
        if let Err(e) = self.transport.execute("AcquisitionStart") {
            self.transport.close_stream();
            return Err(self.err(e));
        }
        self.running = Some(mode);
        Ok(())
    }

    /// Fires one software trigger.
    pub fn trigger(&mut self) -> Result<()> {
        match self.running {
            Some(TriggerMode::Software) => self
                .transport
                .execute("TriggerSoftware")
                .map_err(|e| self.err(e)),
            other => Err(DriverError::InvalidState {
                device: self.device.clone(),
                reason: format!(
                    "trigger() needs acquisition started in software mode (mode: {other:?})"
                ),
            }),
        }
    }

    /// Waits up to `timeout` for the next frame. An incomplete or failed
    /// buffer is an error (transient: the caller re-takes), never a frame;
    /// a lost buffer shows as a gap in `frame_id`.
    pub fn grab(&mut self, timeout: Duration) -> Result<Frame> {
        if self.running.is_none() {
            return Err(DriverError::InvalidState {
                device: self.device.clone(),
                reason: "grab() before start()".into(),
            });
        }
        let delivered = self
            .transport
            .next_buffer(timeout)
            .map_err(|e| self.err(e))?;
        let Some(d) = delivered else {
            self.check_liveness()?;
            return Err(DriverError::Timeout {
                device: self.device.clone(),
                operation: "grab",
                after: timeout,
            });
        };
        self.account(d)
    }

    /// On a grab timeout, at most once per [`LIVENESS_INTERVAL`], checks the
    /// device still answers, so a vanished camera is `Disconnected` rather
    /// than an endless series of timeouts.
    fn check_liveness(&mut self) -> Result<()> {
        let due = self
            .last_liveness
            .is_none_or(|t| t.elapsed() >= LIVENESS_INTERVAL);
        if !due {
            return Ok(());
        }
        self.last_liveness = Some(Instant::now());
        if self.transport.is_connected() {
            Ok(())
        } else {
            Err(DriverError::Disconnected {
                device: self.device.clone(),
                reason: "the camera stopped answering control requests".into(),
            })
        }
    }

    fn account(&mut self, d: Delivered) -> Result<Frame> {
        let frame_id = self.ids.next(d.raw_frame_id);
        if let Some(last) = self.last_id
            && frame_id > last + 1
        {
            self.stats.lost += frame_id - last - 1;
            tracing::warn!(
                device = %self.device,
                "frames {}..{} lost (counter jumped from {last} to {frame_id})",
                last + 1,
                frame_id - 1
            );
        }
        self.last_id = Some(frame_id);
        if d.status != BufferStatus::Success {
            self.stats.incomplete += 1;
            return Err(DriverError::Protocol {
                device: self.device.clone(),
                reason: format!(
                    "frame {frame_id} arrived incomplete ({}); check the link, MTU and socket buffer",
                    d.status.describe()
                ),
            });
        }
        let format = self.format.expect("started after configure");
        if d.pixel_format != format.pfnc() {
            self.stats.incomplete += 1;
            return Err(DriverError::Protocol {
                device: self.device.clone(),
                reason: format!(
                    "frame {frame_id} has pixel format 0x{:08x}, not the {} (0x{:08x}) set",
                    d.pixel_format,
                    format.name(),
                    format.pfnc()
                ),
            });
        }
        let Some(pixels) = format.decode(&d.data, d.width, d.height) else {
            self.stats.incomplete += 1;
            return Err(DriverError::Protocol {
                device: self.device.clone(),
                reason: format!(
                    "frame {frame_id} is {} bytes, short of {}x{} {}",
                    d.data.len(),
                    d.width,
                    d.height,
                    format.name()
                ),
            });
        };
        self.stats.complete += 1;
        let exposure_us = self.mode.as_ref().map_or(0, |m| m.exposure_us);
        Ok(Frame {
            pixels,
            width: d.width,
            height: d.height,
            bit_depth: format.bits(),
            frame_id,
            timestamp_ns: d.timestamp_ns,
            exposure_us,
        })
    }

    /// Stops acquisition and frees the buffer pool.
    pub fn stop(&mut self) -> Result<()> {
        if self.running.take().is_none() {
            return Ok(());
        }
        let stopped = match self.transport.execute("AcquisitionStop") {
            Ok(()) | Err(TransportError::NoFeature { .. }) => Ok(()),
            Err(e) => Err(self.err(e)),
        };
        self.transport.close_stream();
        stopped
    }
}

/// A transport error as the [`DriverError`] an operator sees.
pub fn map_error(device: &str, e: TransportError) -> DriverError {
    let device = device.to_string();
    match e {
        TransportError::NoFeature { feature } => DriverError::Unsupported {
            device,
            what: format!("the GenICam feature {feature}"),
        },
        TransportError::Rejected { feature, reason } => DriverError::InvalidSetting {
            device,
            reason: format!("{feature}: {reason}"),
        },
        TransportError::Timeout { .. } => DriverError::Timeout {
            device,
            operation: "control request",
            after: Duration::from_millis(crate::arv::CONTROL_TIMEOUT_MS),
        },
        TransportError::Disconnected { reason } => DriverError::Disconnected { device, reason },
        TransportError::Busy { reason } => DriverError::Busy {
            device,
            holder: reason,
            waited: Duration::ZERO,
        },
        TransportError::PermissionDenied { .. } => DriverError::PermissionDenied { device },
        TransportError::Other { reason } => DriverError::Protocol { device, reason },
    }
}

#[cfg(test)]
mod tests;
