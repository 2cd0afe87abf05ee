//! The `kms` backend: a projector on a DRM connector, driven directly with
//! kernel mode setting — no X server, right for a headless daemon.
//!
//! [`KmsFactory`] finds the cards in `/dev/dri` and their connectors;
//! [`KmsProjector`] modesets the connector's native (EDID-preferred) mode
//! with two XRGB8888 dumb buffers, draws each pattern into the buffer not
//! on screen, page-flips to it and waits for the flip event. The event's
//! timestamp is the vblank at which the kernel latched the new buffer (on
//! `CLOCK_MONOTONIC`): from then on the whole frame scans out as the
//! pattern, so that is [`Shown::at_ns`].
//!
//! All DRM calls go through the [`KmsCard`] seam; [`DrmCard`] is the real
//! one, and the tests script a card to check mode choice, buffer contents,
//! event handling and timeouts.
//!
//! # Threads
//! A [`KmsProjector`] is used by the thread that owns it (`Send`, not
//! `Sync`). The only waits are for flip events, each bounded by the
//! caller's timeout; ioctls return at once except the modeset in `open`.
//! A flip still pending when `show` times out is awaited (within the next
//! call's timeout) before the next flip is queued, so the kernel never
//! sees two flips in flight and no buffer is drawn while it may be
//! latched.

mod card;
mod drm_card;
#[cfg(test)]
mod tests;

use std::io;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use lamina_drivers::{
    DeviceInfo, DeviceRole, Discovery, DriverError, Pattern, Projector, ProjectorFactory, Result,
    Selector, Shown, Unusable,
};

pub use card::{ConnectorInfo, FlipEvent, Framebuffer, KmsCard, ModeInfo};
pub use drm_card::DrmCard;

use crate::{gamma, render};

/// Backend name, as in selectors (`kms:connector=DVI-D-1`).
pub const BACKEND: &str = "kms";
/// Where the DRM cards are.
pub const DRI_DIR: &str = "/dev/dri";
/// The bound of [`Projector::blank`].
const BLANK_TIMEOUT: Duration = Duration::from_secs(2);
/// How long closing waits for a flip still in flight.
const CLOSE_TIMEOUT: Duration = Duration::from_millis(200);

/// Opens a card by path (the real one opens a [`DrmCard`]).
pub type CardOpener = dyn Fn(&Path) -> io::Result<Box<dyn KmsCard>> + Send + Sync;

/// Lists and opens DRM connectors as projectors.
///
/// Selector keys: `card` (`/dev/dri/card0`; default: every card, in order),
/// `connector` (`HDMI-A-1`, `DVI-D-1`; default: the first connected one),
/// `mode` (`1024x768` or `1024x768@60`; default: the native mode), or `id`
/// = `card:connector` as listed.
pub struct KmsFactory {
    dri_dir: PathBuf,
    opener: Box<CardOpener>,
}

impl std::fmt::Debug for KmsFactory {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("KmsFactory")
            .field("dri_dir", &self.dri_dir)
            .finish_non_exhaustive()
    }
}

impl Default for KmsFactory {
    fn default() -> Self {
        Self::new()
    }
}

impl KmsFactory {
    /// The cards in [`DRI_DIR`], opened as [`DrmCard`]s.
    pub fn new() -> Self {
        Self::with_opener(DRI_DIR, |path| {
            DrmCard::open(path).map(|c| Box::new(c) as Box<dyn KmsCard>)
        })
    }

    /// The `card*` entries of `dri_dir`, opened with `opener` (tests pass a
    /// scripted card).
    pub fn with_opener(
        dri_dir: impl Into<PathBuf>,
        opener: impl Fn(&Path) -> io::Result<Box<dyn KmsCard>> + Send + Sync + 'static,
    ) -> Self {
        Self {
            dri_dir: dri_dir.into(),
            opener: Box::new(opener),
        }
    }

    /// `card0`, `card1`, … in `dri_dir`, by number. None if it is missing.
    fn cards(&self) -> Result<Vec<PathBuf>> {
        let entries = match std::fs::read_dir(&self.dri_dir) {
            Ok(e) => e,
            Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(Vec::new()),
            Err(e) => {
                return Err(DriverError::Io {
                    device: self.dri_dir.display().to_string(),
                    source: e,
                });
            }
        };
        let mut cards: Vec<(u32, PathBuf)> = entries
            .filter_map(|e| e.ok())
            .filter_map(|e| {
                let name = e.file_name().into_string().ok()?;
                let n = name.strip_prefix("card")?.parse().ok()?;
                Some((n, e.path()))
            })
            .collect();
        cards.sort();
        Ok(cards.into_iter().map(|(_, p)| p).collect())
    }

    fn open_card(&self, path: &Path) -> Result<Box<dyn KmsCard>> {
        (self.opener)(path).map_err(|e| open_error(path, e))
    }

    /// What every card shows: connected connectors, and cards that cannot
    /// be opened.
    fn survey(&self) -> Result<(Vec<DeviceInfo>, Vec<Unusable>)> {
        let mut devices = Vec::new();
        let mut unusable = Vec::new();
        let cards = self.cards()?;
        if cards.is_empty() {
            let e = DriverError::NotFound {
                role: "projector",
                selector: format!("kms (no DRM card in {})", self.dri_dir.display()),
            };
            unusable.push(Unusable::new(self.dri_dir.display().to_string(), &e));
        }
        for path in cards {
            let listed = self
                .open_card(&path)
                .and_then(|mut card| describe_card(&path, card.as_mut()));
            match listed {
                Ok(d) => devices.extend(d),
                Err(e) => unusable.push(Unusable::new(path.display().to_string(), &e)),
            }
        }
        Ok((devices, unusable))
    }
}

/// The error for a card that does not open: [`DriverError::from_io`], a
/// missing card being a projector not found. (Permission denied keeps the
/// generic help, which names the video group and the udev rule.)
pub(crate) fn open_error(path: &Path, e: io::Error) -> DriverError {
    if e.kind() == io::ErrorKind::NotFound {
        return DriverError::NotFound {
            role: "projector",
            selector: format!("{BACKEND}:card={}", path.display()),
        };
    }
    DriverError::from_io(path.display().to_string(), "open", Duration::ZERO, e)
}

/// `1024x768@60*, 800x600@60, …`: the distinct modes, native starred.
pub(crate) fn modes_summary(modes: &[ModeInfo]) -> String {
    let mut seen: Vec<String> = Vec::new();
    for m in modes {
        let s = format!("{m}{}", if m.preferred { "*" } else { "" });
        if !seen.contains(&s) {
            seen.push(s);
        }
    }
    seen.join(", ")
}

/// The connected connectors of one card, as devices.
fn describe_card(path: &Path, card: &mut dyn KmsCard) -> Result<Vec<DeviceInfo>> {
    let device = path.display().to_string();
    let io_err = |e| ioctl_error(&device, e);
    let driver = card.driver().map_err(io_err)?;
    let connectors = card.connectors().map_err(io_err)?;
    Ok(connectors
        .iter()
        .filter(|c| c.connected)
        .map(|c| DeviceInfo {
            role: DeviceRole::Projector,
            backend: BACKEND.into(),
            id: format!("{device}:{}", c.name),
            vendor: Some(driver.clone()),
            model: Some(modes_summary(&c.modes)),
            serial: None,
        })
        .collect())
}

/// A `mode=` value: `WxH` or `WxH@Hz`.
fn parse_mode(selector: &Selector, s: &str) -> Result<(u16, u16, Option<u32>)> {
    let bad = || DriverError::BadSelector {
        selector: selector.to_string(),
        reason: format!("mode '{s}' is not WIDTHxHEIGHT or WIDTHxHEIGHT@HZ"),
    };
    let (size, hz) = match s.split_once('@') {
        Some((size, hz)) => (size, Some(hz.parse().map_err(|_| bad())?)),
        None => (s, None),
    };
    let (w, h) = size.split_once('x').ok_or_else(bad)?;
    Ok((
        w.parse().map_err(|_| bad())?,
        h.parse().map_err(|_| bad())?,
        hz,
    ))
}

/// The mode to drive: the one `want` names, else the native (preferred)
/// mode, else — without EDID — the largest, at its highest refresh.
pub(crate) fn choose_mode(
    modes: &[ModeInfo],
    want: Option<(u16, u16, Option<u32>)>,
    device: &str,
) -> Result<ModeInfo> {
    let best = |ms: Vec<&ModeInfo>| {
        ms.into_iter()
            .max_by_key(|m| {
                (
                    m.preferred,
                    u32::from(m.width) * u32::from(m.height),
                    m.refresh_hz,
                )
            })
            .cloned()
    };
    let chosen = match want {
        Some((w, h, hz)) => best(
            modes
                .iter()
                .filter(|m| m.width == w && m.height == h && hz.is_none_or(|hz| m.refresh_hz == hz))
                .collect(),
        )
        .ok_or_else(|| DriverError::InvalidSetting {
            device: device.to_string(),
            reason: format!(
                "no mode {w}x{h}{} (it offers {})",
                hz.map(|hz| format!("@{hz}")).unwrap_or_default(),
                modes_summary(modes)
            ),
        })?,
        None => best(modes.iter().collect()).ok_or_else(|| DriverError::Unsupported {
            device: device.to_string(),
            what: "a connector without modes (no EDID read: check the cable, or give mode=)".into(),
        })?,
    };
    Ok(chosen)
}

impl ProjectorFactory for KmsFactory {
    fn backend(&self) -> &'static str {
        BACKEND
    }

    fn list(&self) -> Result<Vec<DeviceInfo>> {
        Ok(self.survey()?.0)
    }

    fn discover(&self) -> Discovery {
        match self.survey() {
            Ok((devices, unusable)) => Discovery {
                role: DeviceRole::Projector,
                backend: BACKEND.into(),
                devices,
                unusable,
            },
            Err(e) => Discovery::from_list(DeviceRole::Projector, BACKEND, Err(e)),
        }
    }

    fn open(&self, selector: &Selector) -> Result<Box<dyn Projector>> {
        let (mut card, mut connector) = (
            selector.get("card").map(PathBuf::from),
            selector.get("connector").map(str::to_string),
        );
        if let Some(id) = selector.get("id") {
            let (c, n) = id
                .rsplit_once(':')
                .ok_or_else(|| DriverError::BadSelector {
                    selector: selector.to_string(),
                    reason: "a kms id is `card:connector`, e.g. `/dev/dri/card0:HDMI-A-1`".into(),
                })?;
            card.get_or_insert_with(|| c.into());
            connector.get_or_insert_with(|| n.to_string());
        }
        let mode = selector
            .get("mode")
            .map(|m| parse_mode(selector, m))
            .transpose()?;
        let candidates = match card {
            Some(c) => vec![c],
            None => self.cards()?,
        };
        // A card we could not open explains a miss better than "not found".
        let mut failure: Option<DriverError> = None;
        for path in &candidates {
            let mut card = match self.open_card(path) {
                Ok(c) => c,
                Err(e) => {
                    failure.get_or_insert(e);
                    continue;
                }
            };
            let connectors = card
                .connectors()
                .map_err(|e| ioctl_error(&path.display().to_string(), e))?;
            let found = match &connector {
                Some(name) => connectors.into_iter().find(|c| &c.name == name),
                None => connectors.into_iter().find(|c| c.connected),
            };
            if let Some(c) = found {
                let p = KmsProjector::open(card, &path.display().to_string(), c, mode)?;
                return Ok(Box::new(p));
            }
        }
        Err(failure.unwrap_or_else(|| DriverError::NotFound {
            role: "projector",
            selector: selector.to_string(),
        }))
    }
}

/// A projector on one DRM connector; see the [module docs](self).
pub struct KmsProjector {
    card: Box<dyn KmsCard>,
    info: DeviceInfo,
    device: String,
    crtc: u32,
    mode: ModeInfo,
    /// The two buffers; `front` is on screen.
    buffers: [Framebuffer; 2],
    front: usize,
    /// The buffer a queued flip will put on screen.
    pending: Option<usize>,
    shows: u64,
    /// The CRTC's ramp before we set identity, restored on drop.
    saved_gamma: Option<[Vec<u16>; 3]>,
    /// The timeout of the operation under way (for errors).
    timeout: Duration,
}

impl std::fmt::Debug for KmsProjector {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("KmsProjector")
            .field("device", &self.device)
            .field("crtc", &self.crtc)
            .field("mode", &self.mode)
            .field("shows", &self.shows)
            .finish_non_exhaustive()
    }
}

impl KmsProjector {
    /// Takes over `connector` of `card` (at `card_path`): native mode (or
    /// `mode`), identity gamma, two black buffers, modeset.
    pub fn open(
        mut card: Box<dyn KmsCard>,
        card_path: &str,
        connector: ConnectorInfo,
        mode: Option<(u16, u16, Option<u32>)>,
    ) -> Result<Self> {
        let device = format!("{card_path}:{}", connector.name);
        let io_err = |e: io::Error| ioctl_error(&device, e);
        if !connector.connected {
            return Err(DriverError::Disconnected {
                device,
                reason: "nothing is connected to it (check the DVI/HDMI cable and that the \
                         projector is on)"
                    .into(),
            });
        }
        if !card.monotonic_timestamps().map_err(io_err)? {
            return Err(DriverError::Unsupported {
                device,
                what: "page-flip timestamps off CLOCK_MONOTONIC".into(),
            });
        }
        let mode = choose_mode(&connector.modes, mode, &device)?;
        let &crtc = connector
            .crtcs
            .first()
            .ok_or_else(|| DriverError::Unsupported {
                device: device.clone(),
                what: "a connector no CRTC can drive (all in use?)".into(),
            })?;
        let driver = card.driver().map_err(io_err)?;
        let saved_gamma = set_identity_gamma(card.as_mut(), crtc, &device)?;
        let (w, h) = (u32::from(mode.width), u32::from(mode.height));
        let first = card.create_framebuffer(w, h).map_err(io_err)?;
        let second = match card.create_framebuffer(w, h) {
            Ok(fb) => fb,
            Err(e) => {
                let _ = card.destroy_framebuffer(&first);
                return Err(io_err(e));
            }
        };
        let info = DeviceInfo {
            role: DeviceRole::Projector,
            backend: BACKEND.into(),
            id: device.clone(),
            vendor: Some(driver),
            model: Some(mode.to_string()),
            serial: None,
        };
        // From here on, Drop undoes what open did.
        let mut p = Self {
            card,
            info,
            device,
            crtc,
            mode,
            buffers: [first, second],
            front: 0,
            pending: None,
            shows: 0,
            saved_gamma,
            timeout: BLANK_TIMEOUT,
        };
        for fb in p.buffers.clone() {
            p.draw(&fb, &Pattern::Black)?;
        }
        let front = p.buffers[0].clone();
        p.card
            .set_crtc(p.crtc, &front, connector.id, &p.mode)
            .map_err(|e| ioctl_error(&p.device, e))?;
        tracing::info!(device = %p.device, mode = %p.mode, crtc, "kms projector open");
        Ok(p)
    }

    fn draw(&mut self, fb: &Framebuffer, pattern: &Pattern) -> Result<()> {
        let (w, h, pitch) = (fb.width, fb.height, fb.pitch);
        self.card
            .write_framebuffer(fb, &mut |buf| {
                render::render_xrgb8888(pattern, w, h, pitch, buf)
            })
            .map_err(|e| ioctl_error(&self.device, e))
    }

    fn timeout_error(&self, operation: &'static str) -> DriverError {
        DriverError::Timeout {
            device: self.device.clone(),
            operation,
            after: self.timeout,
        }
    }

    /// Waits until the queued flip completes or `deadline` passes; the
    /// flipped-to buffer becomes the front one.
    fn await_flip(&mut self, deadline: Instant) -> Result<Option<FlipEvent>> {
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Ok(None);
            }
            let Some(events) = self
                .card
                .wait_flips(left)
                .map_err(|e| ioctl_error(&self.device, e))?
            else {
                return Ok(None);
            };
            if let Some(ev) = events.into_iter().find(|e| e.crtc == self.crtc) {
                if let Some(b) = self.pending.take() {
                    self.front = b;
                }
                return Ok(Some(ev));
            }
        }
    }

    /// Draws `pattern` into the back buffer, flips to it and returns the
    /// latch time in ns.
    fn flip_to(&mut self, pattern: &Pattern, deadline: Instant) -> Result<u64> {
        if self.pending.is_some() && self.await_flip(deadline)?.is_none() {
            return Err(self.timeout_error("show (the previous page flip has not completed)"));
        }
        let back = 1 - self.front;
        let fb = self.buffers[back].clone();
        self.draw(&fb, pattern)?;
        self.card
            .page_flip(self.crtc, &fb)
            .map_err(|e| ioctl_error(&self.device, e))?;
        self.pending = Some(back);
        match self.await_flip(deadline)? {
            Some(ev) => Ok(ev.time.as_nanos() as u64),
            None => Err(self.timeout_error("show (waiting for the page-flip event)")),
        }
    }
}

/// Puts the CRTC's gamma ramp to identity if it is not, and checks it took.
/// Returns the ramp it replaced.
fn set_identity_gamma(
    card: &mut dyn KmsCard,
    crtc: u32,
    device: &str,
) -> Result<Option<[Vec<u16>; 3]>> {
    let io_err = |e: io::Error| ioctl_error(device, e);
    let is_identity = |r: &[Vec<u16>; 3]| r.iter().all(|c| gamma::passes_8bit_levels(c));
    let before = card.gamma(crtc).map_err(io_err)?;
    if is_identity(&before) {
        return Ok(None);
    }
    let ramp = gamma::identity_ramp(before[0].len());
    card.set_gamma(crtc, &[ramp.clone(), ramp.clone(), ramp])
        .map_err(io_err)?;
    if !is_identity(&card.gamma(crtc).map_err(io_err)?) {
        return Err(DriverError::Unsupported {
            device: device.to_string(),
            what: "an identity gamma ramp (the driver did not keep it)".into(),
        });
    }
    tracing::info!(device, crtc, "set the CRTC gamma ramp to identity");
    Ok(Some(before))
}

/// Maps a failed DRM ioctl to what the operator can do about it:
/// [`DriverError::from_io`], except that `EACCES`/`EPERM` from a modeset or
/// flip means another DRM master ([`KmsError::NotMaster`]) and `EBUSY`
/// means a flip still pending on the CRTC (a lamina bug, not another
/// process: kept `device_io`).
fn ioctl_error(device: &str, e: io::Error) -> DriverError {
    use rustix::io::Errno;
    match e.raw_os_error().map(Errno::from_raw_os_error) {
        Some(Errno::ACCESS | Errno::PERM) => {
            DriverError::backend(device, KmsError::NotMaster { source: e })
        }
        Some(Errno::BUSY) => DriverError::Io {
            device: device.to_string(),
            source: e,
        },
        _ => DriverError::from_io(device, "DRM ioctl", Duration::ZERO, e),
    }
}

/// A fault only KMS gives, carried by [`DriverError::Backend`].
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum KmsError {
    /// The kernel refused a master-only ioctl: another process (an X or
    /// Wayland session) is the card's DRM master.
    #[error("another DRM master drives this card ({source})")]
    NotMaster {
        /// The kernel's error (`EACCES` or `EPERM`).
        #[source]
        source: io::Error,
    },
}

impl lamina_drivers::BackendError for KmsError {
    fn help(&self) -> &str {
        match self {
            Self::NotMaster { .. } => {
                "an X or Wayland session holds this card: stop it (or switch to a text \
                 console), or use the x11 backend instead of kms"
            }
        }
    }
}

impl Projector for KmsProjector {
    fn info(&self) -> DeviceInfo {
        self.info.clone()
    }

    fn resolution(&self) -> (u32, u32) {
        (u32::from(self.mode.width), u32::from(self.mode.height))
    }

    /// Flips to `pattern` and returns once the kernel reports the flip;
    /// `index` counts the patterns shown since open (from 0).
    fn show(&mut self, pattern: &Pattern, timeout: Duration) -> Result<Shown> {
        self.timeout = timeout;
        let at_ns = self.flip_to(pattern, Instant::now() + timeout)?;
        let index = self.shows;
        self.shows += 1;
        Ok(Shown { index, at_ns })
    }

    /// Flips to black (not counted in `Shown::index`).
    fn blank(&mut self) -> Result<()> {
        self.timeout = BLANK_TIMEOUT;
        self.flip_to(&Pattern::Black, Instant::now() + BLANK_TIMEOUT)
            .map(|_| ())
    }
}

impl Drop for KmsProjector {
    /// Lets a flip in flight land, restores the gamma ramp and frees the
    /// buffers (closing the card then hands the display back to the
    /// console). Failures are only logged.
    fn drop(&mut self) {
        if self.pending.is_some() {
            let _ = self.await_flip(Instant::now() + CLOSE_TIMEOUT);
        }
        if let Some(ramp) = self.saved_gamma.take()
            && let Err(e) = self.card.set_gamma(self.crtc, &ramp)
        {
            tracing::warn!(device = %self.device, "restoring the gamma ramp: {e}");
        }
        for fb in &self.buffers {
            if let Err(e) = self.card.destroy_framebuffer(fb) {
                tracing::warn!(device = %self.device, "freeing a framebuffer: {e}");
            }
        }
    }
}
