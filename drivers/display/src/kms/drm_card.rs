//! [`DrmCard`]: the [`KmsCard`] seam on a real `/dev/dri/card*`, through
//! the `drm` crate (legacy KMS: `SETCRTC`, `PAGE_FLIP` with an event, dumb
//! buffers).
//!
//! Thin on purpose: every decision is in [`super`] and tested there against
//! a scripted card; this file only translates calls. It is not exercised by
//! the test suite (there is no DRM device on CI machines).

use std::collections::HashMap;
use std::fs::{File, OpenOptions};
use std::io;
use std::os::fd::{AsFd, BorrowedFd};
use std::path::Path;
use std::time::{Duration, Instant};

use drm::buffer::DrmFourcc;
use drm::control::{
    self, Device as ControlDevice, Event, Mode, ModeTypeFlags, PageFlipFlags, connector, crtc,
    dumbbuffer::DumbBuffer, framebuffer,
};
use drm::{Device, DriverCapability};
use rustix::event::PollFlags;

use super::card::{ConnectorInfo, FlipEvent, Framebuffer, KmsCard, ModeInfo};

/// An open DRM card.
#[derive(Debug)]
struct Card(File);

impl AsFd for Card {
    fn as_fd(&self) -> BorrowedFd<'_> {
        self.0.as_fd()
    }
}

impl Device for Card {}
impl ControlDevice for Card {}

/// A real DRM card (see the [module docs](self)).
#[derive(Debug)]
pub struct DrmCard {
    card: Card,
    /// The kernel's modes per connector, from the last `connectors()`.
    modes: HashMap<u32, Vec<Mode>>,
    /// Dumb buffers by framebuffer id.
    buffers: HashMap<u32, (framebuffer::Handle, DumbBuffer)>,
}

fn handle<H: From<control::RawResourceHandle>>(raw: u32) -> io::Result<H> {
    control::from_u32(raw).ok_or_else(|| io::Error::new(io::ErrorKind::InvalidInput, "DRM id 0"))
}

impl DrmCard {
    /// Opens `path` read-write (needs group `video`, see
    /// `systemd/70-lamina.rules`).
    pub fn open(path: &Path) -> io::Result<Self> {
        let file = OpenOptions::new().read(true).write(true).open(path)?;
        Ok(Self {
            card: Card(file),
            modes: HashMap::new(),
            buffers: HashMap::new(),
        })
    }

    fn buffer(&self, fb: &Framebuffer) -> io::Result<framebuffer::Handle> {
        self.buffers
            .get(&fb.id)
            .map(|(h, _)| *h)
            .ok_or_else(|| io::Error::new(io::ErrorKind::NotFound, "unknown framebuffer"))
    }
}

impl KmsCard for DrmCard {
    fn driver(&mut self) -> io::Result<String> {
        Ok(self
            .card
            .get_driver()?
            .name()
            .to_string_lossy()
            .into_owned())
    }

    fn monotonic_timestamps(&mut self) -> io::Result<bool> {
        Ok(self
            .card
            .get_driver_capability(DriverCapability::MonotonicTimestamp)?
            != 0)
    }

    fn connectors(&mut self) -> io::Result<Vec<ConnectorInfo>> {
        let res = self.card.resource_handles()?;
        let mut out = Vec::new();
        self.modes.clear();
        for &h in res.connectors() {
            let info = self.card.get_connector(h, false)?;
            let mut crtcs = Vec::new();
            if let Some(enc) = info.current_encoder()
                && let Some(c) = self.card.get_encoder(enc)?.crtc()
            {
                crtcs.push(u32::from(c));
            }
            for &enc in info.encoders() {
                let e = self.card.get_encoder(enc)?;
                for c in res.filter_crtcs(e.possible_crtcs()) {
                    if !crtcs.contains(&u32::from(c)) {
                        crtcs.push(u32::from(c));
                    }
                }
            }
            let modes = info
                .modes()
                .iter()
                .enumerate()
                .map(|(index, m)| ModeInfo {
                    index,
                    width: m.size().0,
                    height: m.size().1,
                    refresh_hz: m.vrefresh(),
                    preferred: m.mode_type().contains(ModeTypeFlags::PREFERRED),
                })
                .collect();
            self.modes.insert(u32::from(h), info.modes().to_vec());
            out.push(ConnectorInfo {
                id: u32::from(h),
                name: info.to_string(),
                connected: info.state() == connector::State::Connected,
                modes,
                crtcs,
            });
        }
        Ok(out)
    }

    fn gamma(&mut self, crtc: u32) -> io::Result<[Vec<u16>; 3]> {
        let h: crtc::Handle = handle(crtc)?;
        let n = self.card.get_crtc(h)?.gamma_length() as usize;
        let (mut r, mut g, mut b) = (vec![0; n], vec![0; n], vec![0; n]);
        if n > 0 {
            self.card.get_gamma(h, &mut r, &mut g, &mut b)?;
        }
        Ok([r, g, b])
    }

    fn set_gamma(&mut self, crtc: u32, ramp: &[Vec<u16>; 3]) -> io::Result<()> {
        self.card
            .set_gamma(handle(crtc)?, &ramp[0], &ramp[1], &ramp[2])
    }

    fn create_framebuffer(&mut self, width: u32, height: u32) -> io::Result<Framebuffer> {
        let db = self
            .card
            .create_dumb_buffer((width, height), DrmFourcc::Xrgb8888, 32)?;
        let fb = match self.card.add_framebuffer(&db, 24, 32) {
            Ok(fb) => fb,
            Err(e) => {
                let _ = self.card.destroy_dumb_buffer(db);
                return Err(e);
            }
        };
        let pitch = drm::buffer::Buffer::pitch(&db) as usize;
        let id = u32::from(fb);
        self.buffers.insert(id, (fb, db));
        Ok(Framebuffer {
            id,
            width,
            height,
            pitch,
        })
    }

    fn write_framebuffer(
        &mut self,
        fb: &Framebuffer,
        draw: &mut dyn FnMut(&mut [u8]),
    ) -> io::Result<()> {
        let (_, db) = self
            .buffers
            .get_mut(&fb.id)
            .ok_or_else(|| io::Error::new(io::ErrorKind::NotFound, "unknown framebuffer"))?;
        let mut map = self.card.map_dumb_buffer(db)?;
        draw(map.as_mut());
        Ok(())
    }

    fn destroy_framebuffer(&mut self, fb: &Framebuffer) -> io::Result<()> {
        if let Some((h, db)) = self.buffers.remove(&fb.id) {
            self.card.destroy_framebuffer(h)?;
            self.card.destroy_dumb_buffer(db)?;
        }
        Ok(())
    }

    fn set_crtc(
        &mut self,
        crtc: u32,
        fb: &Framebuffer,
        connector: u32,
        mode: &ModeInfo,
    ) -> io::Result<()> {
        let m = self
            .modes
            .get(&connector)
            .and_then(|modes| modes.get(mode.index))
            .copied()
            .ok_or_else(|| io::Error::new(io::ErrorKind::NotFound, "unknown mode"))?;
        let fbh = self.buffer(fb)?;
        self.card.set_crtc(
            handle(crtc)?,
            Some(fbh),
            (0, 0),
            &[handle(connector)?],
            Some(m),
        )
    }

    fn page_flip(&mut self, crtc: u32, fb: &Framebuffer) -> io::Result<()> {
        let fbh = self.buffer(fb)?;
        self.card
            .page_flip(handle(crtc)?, fbh, PageFlipFlags::EVENT, None)
    }

    fn wait_flips(&mut self, timeout: Duration) -> io::Result<Option<Vec<FlipEvent>>> {
        let deadline = Instant::now() + timeout;
        if !crate::poll::wait_ready(self.card.as_fd(), PollFlags::IN, deadline)? {
            return Ok(None);
        }
        // Readable: this read returns at once.
        let events = self.card.receive_events()?;
        Ok(Some(
            events
                .filter_map(|e| match e {
                    Event::PageFlip(f) => Some(FlipEvent {
                        crtc: u32::from(f.crtc),
                        sequence: f.frame,
                        time: f.duration,
                    }),
                    _ => None,
                })
                .collect(),
        ))
    }
}
