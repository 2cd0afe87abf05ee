//! [`FakeGigeCamera`]: Aravis's own simulated GigE Vision camera
//! (`ArvGvFakeCamera`), run in this process on 127.0.0.1, with the pixels of
//! every frame produced by a closure the caller gives. **A test and mock
//! feature**: it lets the whole GigE Vision stack (GVCP control, GVSP
//! streaming, Aravis's stream thread, this crate's driver) run against a
//! scene the caller renders, with no camera.
//!
//! # Threads and timing
//! The fake runs one thread of its own. Every `1 / trigger_hz` seconds it
//! handles the control packets that arrived, then — if acquisition is on and
//! a software trigger is pending (or it free-runs) — calls the fill closure
//! *on that thread* and sends the frame. A `TriggerSoftware` command is
//! acknowledged only after the fake latched it, and the closure runs on a
//! later tick: so whatever the caller changed before triggering (the pattern
//! a mock projector shows) is what the frame shows — no one-frame lag.
//! Triggers are a flag, not a queue: two within one tick make one frame.
//!
//! Only one fake (or other GigE Vision device) can listen on 127.0.0.1's
//! GVCP port 3956 at a time: [`FakeGigeCamera::start`] fails clearly when
//! the port is taken.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use lamina_drivers::{DriverError, Result, Selector};

use crate::{AravisCamera, AravisFactory};

pub use crate::ffi::FillRequest;
use crate::ffi::{InstalledFill, clear_fill, install_fill};

/// Registers of `ArvFakeCamera` (arvfakecamera.h).
const REG_WIDTH: u32 = 0x100;
const REG_HEIGHT: u32 = 0x104;

/// Pixel formats the fake sends.
const MONO8: u32 = 0x0108_0001;
const MONO16: u32 = 0x0110_0007;

/// How to start a fake.
#[derive(Clone, Debug, PartialEq)]
pub struct FakeOptions {
    /// Serial number (and device id), at most 15 characters.
    pub serial: String,
    /// Image width, px.
    pub width: u32,
    /// Image height, px.
    pub height: u32,
    /// How often the fake looks for a software trigger, Hz (the standalone
    /// `arv-fake-gv-camera` uses 25).
    pub trigger_hz: f64,
    /// Fraction of GVSP packets the fake drops on purpose, in `[0, 1]`.
    pub lost_packet_ratio: f64,
    /// Frames (0-based, counting every frame the fake sends) whose packets
    /// are all dropped: the frame is exposed and counted but never arrives.
    pub drop_frames: Vec<u64>,
    /// From this frame on, every packet is dropped: the camera answers
    /// control requests but its stream goes dark.
    pub dark_from: Option<u64>,
}

impl Default for FakeOptions {
    fn default() -> Self {
        Self {
            serial: "LAMINA-FAKE".into(),
            width: 96,
            height: 96,
            trigger_hz: 1000.0,
            lost_packet_ratio: 0.0,
            drop_frames: Vec::new(),
            dark_from: None,
        }
    }
}

/// A fill closure: given the frame's request, the pixel values in the
/// format's full range (`0..=255` for Mono8, `0..=65535` for Mono16),
/// row-major, `width × height` of them.
pub type FillPixels = dyn Fn(&FillRequest) -> Vec<u16> + Send + Sync;

/// An in-process fake GigE Vision camera on 127.0.0.1. Stops when dropped.
pub struct FakeGigeCamera {
    gv: aravis::GvFakeCamera,
    camera: aravis::FakeCamera,
    fill: Option<InstalledFill>,
    options: FakeOptions,
    /// The loss ratio outside dropped frames, as `f64` bits (shared with
    /// the fill closure, which switches the fake's ratio per frame).
    base_loss: Arc<AtomicU64>,
    /// Frames filled so far.
    sent: Arc<AtomicU64>,
}

impl std::fmt::Debug for FakeGigeCamera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FakeGigeCamera")
            .field("options", &self.options)
            .finish()
    }
}

fn fake_error(reason: impl Into<String>) -> DriverError {
    DriverError::Protocol {
        device: "aravis fake camera".into(),
        reason: reason.into(),
    }
}

/// Writes `pixels` into `out` in `pixel_format` (Mono8 clamps, Mono16 is
/// little-endian); other formats are left as they are.
fn write_pixels(pixel_format: u32, pixels: &[u16], out: &mut [u8]) {
    match pixel_format {
        MONO8 => {
            for (o, &p) in out.iter_mut().zip(pixels) {
                *o = p.min(255) as u8;
            }
        }
        MONO16 => {
            for (o, &p) in out.chunks_exact_mut(2).zip(pixels) {
                o.copy_from_slice(&p.to_le_bytes());
            }
        }
        _ => {}
    }
}

impl FakeGigeCamera {
    /// Starts a fake listening on 127.0.0.1 whose frames are `fill`'s pixels.
    pub fn start(
        options: FakeOptions,
        fill: impl Fn(&FillRequest) -> Vec<u16> + Send + Sync + 'static,
    ) -> Result<Self> {
        if options.serial.is_empty() || options.serial.len() > 15 {
            return Err(DriverError::InvalidSetting {
                device: "aravis fake camera".into(),
                reason: format!("serial '{}' must be 1 to 15 characters", options.serial),
            });
        }
        if !(options.trigger_hz > 0.0 && options.trigger_hz <= 100_000.0) {
            return Err(DriverError::InvalidSetting {
                device: "aravis fake camera".into(),
                reason: format!("trigger_hz {} must be in (0, 100000]", options.trigger_hz),
            });
        }
        if !(0.0..=1.0).contains(&options.lost_packet_ratio) {
            return Err(DriverError::InvalidSetting {
                device: "aravis fake camera".into(),
                reason: "lost_packet_ratio must be in [0, 1]".into(),
            });
        }
        if !(1..=2048).contains(&options.width) || !(1..=2048).contains(&options.height) {
            return Err(DriverError::InvalidSetting {
                device: "aravis fake camera".into(),
                reason: format!(
                    "size {}x{} must be within the fake's 2048x2048 sensor",
                    options.width, options.height
                ),
            });
        }
        let gv = aravis::GvFakeCamera::new_full(Some("127.0.0.1"), Some(&options.serial), None);
        if !gv.is_running() {
            return Err(fake_error(
                "could not listen on 127.0.0.1:3956 (GVCP); another fake or GigE Vision simulator holds the port",
            ));
        }
        let camera = gv
            .fake_camera()
            .ok_or_else(|| fake_error("the GigE Vision fake has no camera model"))?;
        if !camera.write_register(REG_WIDTH, options.width)
            || !camera.write_register(REG_HEIGHT, options.height)
        {
            return Err(fake_error("could not set the fake's image size"));
        }
        camera.set_trigger_frequency(options.trigger_hz);
        gv.set_gvsp_lost_ratio(options.lost_packet_ratio);
        let fill: Arc<FillPixels> = Arc::new(fill);
        let base_loss = Arc::new(AtomicU64::new(options.lost_packet_ratio.to_bits()));
        let sent = Arc::new(AtomicU64::new(0));
        // The closure holds a reference on the GObject; `shutdown` frees the
        // closure (and so the reference) before our own reference drops.
        let (gv_ref, loss, count) = (
            std::sync::Mutex::new((gv.clone(), options.lost_packet_ratio)),
            base_loss.clone(),
            sent.clone(),
        );
        let (drops, dark_from) = (options.drop_frames.clone(), options.dark_from);
        let installed = install_fill(
            &camera,
            Box::new(move |req: &FillRequest, out: &mut [u8]| {
                // The fake fills a frame, then sends its packets: the ratio
                // set here applies to this frame.
                let n = count.fetch_add(1, Ordering::SeqCst);
                let dropped = drops.contains(&n) || dark_from.is_some_and(|d| n >= d);
                let ratio = if dropped {
                    1.0
                } else {
                    f64::from_bits(loss.load(Ordering::SeqCst))
                };
                let mut gv = gv_ref.lock().unwrap_or_else(|p| p.into_inner());
                if gv.1 != ratio {
                    gv.0.set_gvsp_lost_ratio(ratio);
                    gv.1 = ratio;
                }
                drop(gv);
                let pixels = fill(req);
                write_pixels(req.pixel_format, &pixels, out);
            }),
        );
        Ok(Self {
            gv,
            camera,
            fill: Some(installed),
            options,
            base_loss,
            sent,
        })
    }

    /// The address cameras are opened by.
    pub fn address(&self) -> &'static str {
        "127.0.0.1"
    }

    /// The serial number (also the Aravis device id).
    pub fn serial(&self) -> &str {
        &self.options.serial
    }

    /// The selector that opens this fake with the aravis backend.
    pub fn selector(&self) -> String {
        format!("aravis:ip={}", self.address())
    }

    /// The options it was started with (the loss ratio as last set).
    pub fn options(&self) -> &FakeOptions {
        &self.options
    }

    /// Changes the fraction of GVSP packets dropped on purpose.
    pub fn set_lost_packet_ratio(&mut self, ratio: f64) {
        let ratio = ratio.clamp(0.0, 1.0);
        self.base_loss.store(ratio.to_bits(), Ordering::SeqCst);
        self.gv.set_gvsp_lost_ratio(ratio);
        self.options.lost_packet_ratio = ratio;
    }

    /// Frames the fake has filled (and sent, or dropped) so far.
    pub fn frames_sent(&self) -> u64 {
        self.sent.load(Ordering::SeqCst)
    }

    /// Opens this fake with the aravis backend (by address, packet socket
    /// off) and hands it to the camera, which keeps it running as long as
    /// it lives: the simulated rig's camera in one object.
    pub fn into_camera(self) -> Result<AravisCamera> {
        let selector: Selector = self.selector().parse()?;
        let camera = AravisFactory::new().open_camera(&selector)?;
        Ok(camera.with_companion(Box::new(self)))
    }

    /// Stops the fake: no fill call is running once this returns, and the
    /// GVCP port is free again.
    pub fn stop(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        if let Some(fill) = self.fill.take() {
            clear_fill(&self.camera, fill);
        }
    }
}

impl Drop for FakeGigeCamera {
    fn drop(&mut self) {
        self.shutdown();
        // `gv` drops after this: its finalizer cancels and joins the fake's
        // thread and closes the sockets.
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pixels_are_written_in_the_format_asked() {
        let mut out = [0u8; 4];
        write_pixels(MONO16, &[0x1234, 0xABCD], &mut out);
        assert_eq!(out, [0x34, 0x12, 0xCD, 0xAB]);
        let mut out = [9u8; 3];
        write_pixels(MONO8, &[7, 300], &mut out);
        assert_eq!(out, [7, 255, 9]);
    }
}
