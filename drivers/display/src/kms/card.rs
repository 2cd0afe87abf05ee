//! The KMS transport seam: [`KmsCard`], every DRM call the `kms` backend
//! makes, in plain types. [`super::drm_card::DrmCard`] implements it on a
//! real `/dev/dri/card*`; the unit tests implement it with a scripted card,
//! so mode choice, buffer contents, flip events and timeouts are tested
//! without a GPU.

use std::io;
use std::time::Duration;

/// One display mode of a connector.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ModeInfo {
    /// Position in the connector's mode list (how the card finds it again).
    pub index: usize,
    /// Active width in pixels.
    pub width: u16,
    /// Active height in pixels.
    pub height: u16,
    /// Vertical refresh in Hz.
    pub refresh_hz: u32,
    /// Marked preferred by the display's EDID: its native mode.
    pub preferred: bool,
}

impl std::fmt::Display for ModeInfo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}x{}@{}", self.width, self.height, self.refresh_hz)
    }
}

/// One connector (a DVI, HDMI, DP… port) of a card.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ConnectorInfo {
    /// DRM object id.
    pub id: u32,
    /// Kernel name: interface and number, `HDMI-A-1`, `DVI-D-1`.
    pub name: String,
    /// Whether a display is attached.
    pub connected: bool,
    /// Its modes, as the kernel lists them (from the EDID).
    pub modes: Vec<ModeInfo>,
    /// CRTCs that can drive it, the one driving it now first.
    pub crtcs: Vec<u32>,
}

/// A framebuffer backed by a dumb buffer, XRGB8888.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Framebuffer {
    /// DRM framebuffer id.
    pub id: u32,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Bytes from one row to the next (≥ `width * 4`).
    pub pitch: usize,
}

/// A completed page flip.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FlipEvent {
    /// The CRTC that flipped.
    pub crtc: u32,
    /// Its vblank counter at the flip.
    pub sequence: u32,
    /// The vblank at which the new buffer was latched, on `CLOCK_MONOTONIC`.
    pub time: Duration,
}

/// Every DRM operation the `kms` backend needs. One thread owns a card;
/// no method blocks longer than its `timeout` (modesets take as long as
/// the kernel's modeset, a bounded ioctl).
pub trait KmsCard: Send {
    /// The kernel driver's name (`i915`, `amdgpu`), for listings.
    fn driver(&mut self) -> io::Result<String>;
    /// Whether event timestamps are on `CLOCK_MONOTONIC`
    /// (`DRM_CAP_TIMESTAMP_MONOTONIC`).
    fn monotonic_timestamps(&mut self) -> io::Result<bool>;
    /// The card's connectors, without forcing a probe.
    fn connectors(&mut self) -> io::Result<Vec<ConnectorInfo>>;
    /// The CRTC's gamma ramp (red, green, blue); empty without gamma hardware.
    fn gamma(&mut self, crtc: u32) -> io::Result<[Vec<u16>; 3]>;
    /// Sets the CRTC's gamma ramp.
    fn set_gamma(&mut self, crtc: u32, ramp: &[Vec<u16>; 3]) -> io::Result<()>;
    /// A new XRGB8888 framebuffer of `width`×`height` (a dumb buffer).
    fn create_framebuffer(&mut self, width: u32, height: u32) -> io::Result<Framebuffer>;
    /// Maps `fb` and lets `draw` write its pixels (`pitch`-strided rows).
    fn write_framebuffer(
        &mut self,
        fb: &Framebuffer,
        draw: &mut dyn FnMut(&mut [u8]),
    ) -> io::Result<()>;
    /// Frees `fb` and its dumb buffer.
    fn destroy_framebuffer(&mut self, fb: &Framebuffer) -> io::Result<()>;
    /// Modesets: `crtc` scans out `fb` to `connector` in `mode` (the
    /// connector's mode at `mode.index`).
    fn set_crtc(
        &mut self,
        crtc: u32,
        fb: &Framebuffer,
        connector: u32,
        mode: &ModeInfo,
    ) -> io::Result<()>;
    /// Queues a flip of `crtc` to `fb` at the next vblank, with an event.
    fn page_flip(&mut self, crtc: u32, fb: &Framebuffer) -> io::Result<()>;
    /// Waits up to `timeout` for events: `None` if none came in that time,
    /// else the page flips among the events read (maybe none).
    fn wait_flips(&mut self, timeout: Duration) -> io::Result<Option<Vec<FlipEvent>>>;
}
