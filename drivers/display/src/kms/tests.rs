//! The `kms` logic against a scripted card: what lands in the buffers, which
//! flips are queued, how events and timeouts are handled.

use super::*;
use std::collections::{BTreeMap, VecDeque};
use std::sync::{Arc, Mutex};

const CRTC: u32 = 41;
const FRAME: Duration = Duration::from_micros(16_667);

/// What the scripted card holds and how it behaves; shared with the test.
#[derive(Debug)]
struct Script {
    driver: String,
    connectors: Vec<ConnectorInfo>,
    monotonic: bool,
    gamma: [Vec<u16>; 3],
    /// Whether `set_gamma` takes effect.
    gamma_sticks: bool,
    /// Extra bytes at the end of every buffer row (real pitches are padded).
    row_padding: usize,
    fbs: BTreeMap<u32, (Framebuffer, Vec<u8>)>,
    next_fb: u32,
    /// The framebuffer the CRTC scans out.
    scanout: Option<u32>,
    modesets: Vec<(u32, u32, u32, ModeInfo)>,
    set_crtc_error: Option<rustix::io::Errno>,
    /// A flip the kernel has queued (to this fb), not completed yet.
    queued: Option<u32>,
    flips: Vec<u32>,
    /// Whether a queued flip completes at the next wait (a vblank comes).
    vblanks: bool,
    /// Events delivered before any flip of ours completes.
    strays: VecDeque<FlipEvent>,
    sequence: u32,
    clock: Duration,
    /// Every timeout `wait_flips` was given.
    waits: Vec<Duration>,
}

impl Script {
    fn new() -> Self {
        Self {
            driver: "vkms".into(),
            connectors: vec![
                connector(33, "HDMI-A-1", false),
                connector(34, "DVI-D-1", true),
            ],
            monotonic: true,
            gamma: [Vec::new(), Vec::new(), Vec::new()],
            gamma_sticks: true,
            row_padding: 64,
            fbs: BTreeMap::new(),
            next_fb: 100,
            scanout: None,
            modesets: Vec::new(),
            set_crtc_error: None,
            queued: None,
            flips: Vec::new(),
            vblanks: true,
            strays: VecDeque::new(),
            sequence: 1000,
            clock: Duration::from_secs(12_345),
            waits: Vec::new(),
        }
    }

    /// The pixels on screen, packed (row padding dropped).
    fn screen(&self) -> (u32, u32, Vec<u8>) {
        let (fb, bytes) = &self.fbs[&self.scanout.expect("something is scanned out")];
        let mut out = Vec::new();
        for row in bytes.chunks(fb.pitch).take(fb.height as usize) {
            out.extend_from_slice(&row[..fb.width as usize * 4]);
        }
        (fb.width, fb.height, out)
    }
}

fn mode(w: u16, h: u16, hz: u32, preferred: bool, index: usize) -> ModeInfo {
    ModeInfo {
        index,
        width: w,
        height: h,
        refresh_hz: hz,
        preferred,
    }
}

/// The LightCommander's EDID modes: native 1024×768 listed after a larger one.
fn connector(id: u32, name: &str, connected: bool) -> ConnectorInfo {
    ConnectorInfo {
        id,
        name: name.into(),
        connected,
        modes: vec![
            mode(1280, 1024, 60, false, 0),
            mode(1024, 768, 60, true, 1),
            mode(800, 600, 60, false, 2),
        ],
        crtcs: vec![CRTC, 42],
    }
}

struct ScriptedCard(Arc<Mutex<Script>>);

fn err(e: rustix::io::Errno) -> io::Error {
    io::Error::from_raw_os_error(e.raw_os_error())
}

impl KmsCard for ScriptedCard {
    fn driver(&mut self) -> io::Result<String> {
        Ok(self.0.lock().unwrap().driver.clone())
    }
    fn monotonic_timestamps(&mut self) -> io::Result<bool> {
        Ok(self.0.lock().unwrap().monotonic)
    }
    fn connectors(&mut self) -> io::Result<Vec<ConnectorInfo>> {
        Ok(self.0.lock().unwrap().connectors.clone())
    }
    fn gamma(&mut self, crtc: u32) -> io::Result<[Vec<u16>; 3]> {
        assert_eq!(crtc, CRTC);
        Ok(self.0.lock().unwrap().gamma.clone())
    }
    fn set_gamma(&mut self, crtc: u32, ramp: &[Vec<u16>; 3]) -> io::Result<()> {
        assert_eq!(crtc, CRTC);
        let mut s = self.0.lock().unwrap();
        if ramp.iter().any(|r| r.len() != s.gamma[0].len()) {
            return Err(err(rustix::io::Errno::INVAL));
        }
        if s.gamma_sticks {
            s.gamma = ramp.clone();
        }
        Ok(())
    }
    fn create_framebuffer(&mut self, width: u32, height: u32) -> io::Result<Framebuffer> {
        let mut s = self.0.lock().unwrap();
        let id = s.next_fb;
        s.next_fb += 1;
        let fb = Framebuffer {
            id,
            width,
            height,
            pitch: width as usize * 4 + s.row_padding,
        };
        // Fresh dumb buffers hold whatever: make that visible.
        let bytes = vec![0x5A; fb.pitch * height as usize];
        s.fbs.insert(id, (fb.clone(), bytes));
        Ok(fb)
    }
    fn write_framebuffer(
        &mut self,
        fb: &Framebuffer,
        draw: &mut dyn FnMut(&mut [u8]),
    ) -> io::Result<()> {
        let mut s = self.0.lock().unwrap();
        assert_ne!(s.scanout, Some(fb.id), "drawing into the buffer on screen");
        assert_ne!(
            s.queued,
            Some(fb.id),
            "drawing into a buffer a flip may latch"
        );
        draw(&mut s.fbs.get_mut(&fb.id).unwrap().1);
        Ok(())
    }
    fn destroy_framebuffer(&mut self, fb: &Framebuffer) -> io::Result<()> {
        self.0.lock().unwrap().fbs.remove(&fb.id);
        Ok(())
    }
    fn set_crtc(
        &mut self,
        crtc: u32,
        fb: &Framebuffer,
        connector: u32,
        mode: &ModeInfo,
    ) -> io::Result<()> {
        let mut s = self.0.lock().unwrap();
        if let Some(e) = s.set_crtc_error {
            return Err(err(e));
        }
        s.modesets.push((crtc, fb.id, connector, mode.clone()));
        s.scanout = Some(fb.id);
        Ok(())
    }
    fn page_flip(&mut self, crtc: u32, fb: &Framebuffer) -> io::Result<()> {
        let mut s = self.0.lock().unwrap();
        assert_eq!(crtc, CRTC);
        if s.queued.is_some() {
            // What the kernel says to a second flip in flight.
            return Err(err(rustix::io::Errno::BUSY));
        }
        s.queued = Some(fb.id);
        s.flips.push(fb.id);
        Ok(())
    }
    fn wait_flips(&mut self, timeout: Duration) -> io::Result<Option<Vec<FlipEvent>>> {
        let mut s = self.0.lock().unwrap();
        s.waits.push(timeout);
        if !s.strays.is_empty() {
            return Ok(Some(s.strays.drain(..).collect()));
        }
        match s.queued {
            Some(fb) if s.vblanks => {
                s.queued = None;
                s.scanout = Some(fb);
                s.sequence += 1;
                s.clock += FRAME;
                Ok(Some(vec![FlipEvent {
                    crtc: CRTC,
                    sequence: s.sequence,
                    time: s.clock,
                }]))
            }
            // The scripted wait "took" the whole timeout.
            _ => Ok(None),
        }
    }
}

fn scripted(s: Script) -> (Box<dyn KmsCard>, Arc<Mutex<Script>>) {
    let shared = Arc::new(Mutex::new(s));
    (Box::new(ScriptedCard(shared.clone())), shared)
}

fn open(s: Script) -> (KmsProjector, Arc<Mutex<Script>>) {
    let c = s.connectors[1].clone();
    let (card, shared) = scripted(s);
    (
        KmsProjector::open(card, "/dev/dri/card0", c, None).unwrap(),
        shared,
    )
}

fn expected_screen(pattern: &Pattern, w: u32, h: u32) -> Vec<u8> {
    let mut out = Vec::new();
    for y in 0..h {
        for x in 0..w {
            let v = (pattern.level(x, y) * 255.0).round() as u8;
            out.extend_from_slice(&[v, v, v, 0]);
        }
    }
    out
}

#[test]
fn the_native_mode_wins_then_the_largest_then_the_fastest() {
    let modes = connector(1, "DVI-D-1", true).modes;
    assert_eq!(choose_mode(&modes, None, "d").unwrap().index, 1);
    let no_edid = vec![
        mode(800, 600, 75, false, 0),
        mode(1024, 768, 60, false, 1),
        mode(1024, 768, 75, false, 2),
    ];
    assert_eq!(choose_mode(&no_edid, None, "d").unwrap().index, 2);
    assert_eq!(
        choose_mode(&no_edid, Some((1024, 768, Some(60))), "d")
            .unwrap()
            .index,
        1
    );
    assert_eq!(
        choose_mode(&no_edid, Some((800, 600, None)), "d")
            .unwrap()
            .index,
        0
    );
    let e = choose_mode(&no_edid, Some((1920, 1080, None)), "d").unwrap_err();
    assert_eq!(e.code(), "device_invalid_setting");
    assert!(e.to_string().contains("1024x768@75"), "{e}");
    assert_eq!(
        choose_mode(&[], None, "d").unwrap_err().code(),
        "device_unsupported"
    );
    let s: Selector = "kms:mode=1024x768@60".parse().unwrap();
    assert_eq!(
        parse_mode(&s, "1024x768@60").unwrap(),
        (1024, 768, Some(60))
    );
    assert_eq!(parse_mode(&s, "1024x768").unwrap(), (1024, 768, None));
    for bad in ["1024", "x768", "1024x768@", "axb"] {
        assert_eq!(
            parse_mode(&s, bad).unwrap_err().code(),
            "device_bad_selector",
            "{bad}"
        );
    }
}

#[test]
fn open_modesets_the_native_mode_in_black_with_identity_gamma() {
    let mut s = Script::new();
    let curve: Vec<u16> = (0..256)
        .map(|i| ((i as f64 / 255.0).powf(2.2) * 65535.0) as u16)
        .collect();
    s.gamma = [curve.clone(), curve.clone(), curve.clone()];
    let (p, shared) = open(s);
    assert_eq!(p.resolution(), (1024, 768));
    assert_eq!(p.info().id, "/dev/dri/card0:DVI-D-1");
    assert_eq!(p.info().model.as_deref(), Some("1024x768@60"));
    {
        let s = shared.lock().unwrap();
        assert_eq!(s.modesets.len(), 1);
        let (crtc, fb, conn, m) = &s.modesets[0];
        assert_eq!((*crtc, *conn, m.index), (CRTC, 34, 1));
        assert_eq!(s.fbs[fb].0.width, 1024);
        let (w, h, screen) = s.screen();
        assert_eq!(screen, expected_screen(&Pattern::Black, w, h));
        for c in &s.gamma {
            assert_eq!(c, &gamma::identity_ramp(256));
        }
    }
    drop(p);
    let s = shared.lock().unwrap();
    assert_eq!(
        s.gamma[0], curve,
        "the operator's ramp is restored on close"
    );
    assert!(s.fbs.is_empty(), "framebuffers freed");
}

#[test]
fn a_gamma_ramp_the_driver_ignores_is_refused() {
    let mut s = Script::new();
    s.gamma = [vec![0; 256], vec![0; 256], vec![0; 256]];
    s.gamma_sticks = false;
    let c = s.connectors[1].clone();
    let (card, _) = scripted(s);
    let e = KmsProjector::open(card, "/dev/dri/card0", c, None).unwrap_err();
    assert_eq!(e.code(), "device_unsupported");
    assert!(e.to_string().contains("gamma"), "{e}");
}

#[test]
fn each_show_draws_the_back_buffer_flips_and_reports_the_latch_time() {
    let (mut p, shared) = open(Script::new());
    let mut last = 0;
    let mut fronts = Vec::new();
    for (i, pitch) in (3..=20u32).enumerate() {
        let pattern = Pattern::Checker(lamina_drivers::CheckerPattern {
            pitch_px: pitch,
            shift_px: [i64::from(pitch) / 3, i64::from(pitch) / 3],
        });
        let shown = p.show(&pattern, Duration::from_secs(1)).unwrap();
        let s = shared.lock().unwrap();
        assert_eq!(shown.index, i as u64);
        // The latch time is the flip event's vblank time, exactly.
        assert_eq!(shown.at_ns, s.clock.as_nanos() as u64);
        assert!(shown.at_ns > last);
        last = shown.at_ns;
        let (w, h, screen) = s.screen();
        assert!(
            screen == expected_screen(&pattern, w, h),
            "{}",
            pattern.describe()
        );
        fronts.push(s.scanout.unwrap());
    }
    // Double-buffered: the two buffers alternate on screen.
    assert!(fronts.windows(2).all(|f| f[0] != f[1]));
    fronts.sort();
    fronts.dedup();
    assert_eq!(fronts.len(), 2);
    p.blank().unwrap();
    let s = shared.lock().unwrap();
    let (w, h, screen) = s.screen();
    assert!(screen == expected_screen(&Pattern::Black, w, h));
    assert_eq!(s.flips.len(), 19);
}

#[test]
fn a_flip_that_does_not_complete_times_out_and_is_awaited_before_the_next() {
    let mut s = Script::new();
    s.vblanks = false;
    let (mut p, shared) = open(s);
    let timeout = Duration::from_millis(50);
    let e = p.show(&Pattern::White, timeout).unwrap_err();
    assert_eq!(e.code(), "device_timeout");
    assert!(e.is_transient());
    {
        let s = shared.lock().unwrap();
        assert!(s.waits.iter().all(|w| *w <= timeout), "{:?}", s.waits);
        assert_eq!(s.flips.len(), 1);
    }
    // Still no vblank: the next show waits for the old flip instead of
    // queuing a second one (which the kernel would refuse with EBUSY).
    let e = p.show(&Pattern::Black, timeout).unwrap_err();
    assert_eq!(e.code(), "device_timeout");
    assert!(e.to_string().contains("previous page flip"), "{e}");
    assert_eq!(shared.lock().unwrap().flips.len(), 1);
    // Vblanks resume: the late flip lands, then the new pattern.
    shared.lock().unwrap().vblanks = true;
    let pattern = Pattern::Checker(lamina_drivers::CheckerPattern {
        pitch_px: 7,
        shift_px: [2, 2],
    });
    let shown = p.show(&pattern, timeout).unwrap();
    let s = shared.lock().unwrap();
    assert_eq!(s.flips.len(), 2);
    assert_eq!(shown.index, 0, "failed shows are not counted");
    assert_eq!(shown.at_ns, s.clock.as_nanos() as u64);
    let (w, h, screen) = s.screen();
    assert!(screen == expected_screen(&pattern, w, h));
}

#[test]
fn flips_of_other_crtcs_do_not_complete_ours() {
    let (mut p, shared) = open(Script::new());
    shared.lock().unwrap().strays.push_back(FlipEvent {
        crtc: 42,
        sequence: 5,
        time: Duration::from_secs(1),
    });
    let shown = p.show(&Pattern::White, Duration::from_secs(1)).unwrap();
    let s = shared.lock().unwrap();
    assert_eq!(shown.at_ns, s.clock.as_nanos() as u64);
    assert_eq!(s.waits.len(), 2, "one wait for the stray, one for our flip");
}

#[test]
fn another_drm_master_is_a_kms_error_pointing_at_the_x11_backend() {
    let mut s = Script::new();
    s.set_crtc_error = Some(rustix::io::Errno::ACCESS);
    let c = s.connectors[1].clone();
    let (card, shared) = scripted(s);
    let e = KmsProjector::open(card, "/dev/dri/card0", c, None).unwrap_err();
    assert_eq!(e.code(), "device_backend");
    assert!(e.to_string().contains("another DRM master"), "{e}");
    assert!(e.help().contains("use the x11 backend"), "{}", e.help());
    assert!(!e.is_transient());
    let DriverError::Backend { source, .. } = &e else {
        panic!("{e:?}")
    };
    assert_eq!(
        std::error::Error::source(&**source)
            .and_then(|s| s.downcast_ref::<io::Error>())
            .and_then(io::Error::raw_os_error),
        Some(rustix::io::Errno::ACCESS.raw_os_error())
    );
    assert!(
        shared.lock().unwrap().fbs.is_empty(),
        "buffers freed on failure"
    );
}

#[test]
fn timestamps_off_the_monotonic_clock_are_refused() {
    let mut s = Script::new();
    s.monotonic = false;
    let c = s.connectors[1].clone();
    let (card, _) = scripted(s);
    let e = KmsProjector::open(card, "/dev/dri/card0", c, None).unwrap_err();
    assert_eq!(e.code(), "device_unsupported");
    assert!(e.to_string().contains("CLOCK_MONOTONIC"), "{e}");
}

/// A factory over a directory with `card0` and `card1`; `card1` has the
/// connected DVI port, and `denied` cards refuse to open.
fn factory(denied: &'static [&'static str]) -> (KmsFactory, tempfile::TempDir) {
    let dir = tempfile::tempdir().unwrap();
    for name in ["card0", "card1", "renderD128", "by-path"] {
        std::fs::write(dir.path().join(name), b"").unwrap();
    }
    let f = KmsFactory::with_opener(dir.path(), move |path| {
        let name = path.file_name().unwrap().to_str().unwrap();
        if denied.contains(&name) {
            return Err(io::ErrorKind::PermissionDenied.into());
        }
        let mut s = Script::new();
        if name == "card0" {
            s.connectors = vec![connector(31, "eDP-1", false)];
        }
        Ok(Box::new(ScriptedCard(Arc::new(Mutex::new(s)))) as Box<dyn KmsCard>)
    });
    (f, dir)
}

#[test]
fn discovery_lists_connected_connectors_with_their_modes() {
    let (f, dir) = factory(&[]);
    let listed = f.list().unwrap();
    assert_eq!(listed.len(), 1, "{listed:?}");
    let d = &listed[0];
    assert_eq!(
        d.id,
        format!("{}:DVI-D-1", dir.path().join("card1").display())
    );
    assert_eq!(d.vendor.as_deref(), Some("vkms"));
    assert_eq!(
        d.model.as_deref(),
        Some("1280x1024@60, 1024x768@60*, 800x600@60")
    );
    assert!(f.discover().unusable.is_empty());
    // The listed id opens that connector.
    let p = f
        .open(&format!("kms:id={}", d.id).parse().unwrap())
        .unwrap();
    assert_eq!(p.info().id, d.id);
}

#[test]
fn connectors_are_chosen_by_name_or_as_the_first_connected() {
    let (f, dir) = factory(&[]);
    let p = f.open(&"kms".parse().unwrap()).unwrap();
    assert!(p.info().id.ends_with("card1:DVI-D-1"), "{}", p.info().id);
    let p = f
        .open(&"kms:connector=DVI-D-1,mode=800x600".parse().unwrap())
        .unwrap();
    assert_eq!(p.resolution(), (800, 600));
    let card1 = dir.path().join("card1");
    let e = f
        .open(
            &format!("kms:card={},connector=HDMI-A-1", card1.display())
                .parse()
                .unwrap(),
        )
        .err()
        .unwrap();
    assert_eq!(e.code(), "device_disconnected", "{e}");
    let e = f
        .open(&"kms:connector=DP-9".parse().unwrap())
        .err()
        .unwrap();
    assert_eq!(e.code(), "device_not_found", "{e}");
}

#[test]
fn a_card_we_may_not_open_is_permission_denied_with_the_video_group() {
    let (f, dir) = factory(&["card1"]);
    let d = f.discover();
    assert!(d.devices.is_empty());
    assert_eq!(d.unusable.len(), 1);
    assert_eq!(
        d.unusable[0].what,
        dir.path().join("card1").display().to_string()
    );
    assert_eq!(d.unusable[0].error, "device_permission_denied");
    assert_eq!(
        d.unusable[0].message,
        format!(
            "permission denied opening {}",
            dir.path().join("card1").display()
        )
    );
    assert!(d.unusable[0].help.contains("udev rule"));
    assert!(d.unusable[0].help.contains("video"));
    // Opening says so too, rather than "not found".
    let e = f
        .open(&"kms:connector=DVI-D-1".parse().unwrap())
        .err()
        .unwrap();
    assert_eq!(e.code(), "device_permission_denied", "{e}");
}

#[test]
fn no_dri_directory_means_no_devices_and_says_so() {
    let f = KmsFactory::with_opener("/nonexistent/dri", |_| unreachable!());
    let d = f.discover();
    assert!(d.devices.is_empty());
    assert_eq!(d.unusable[0].error, "device_not_found");
    assert!(d.unusable[0].message.contains("no DRM card"));
}

#[test]
fn ioctl_and_open_errors_map_through_from_io_with_the_kms_quirks() {
    use rustix::io::Errno;
    let ioctl = |errno: Errno| ioctl_error("card0:DVI-D-1", io::Error::from(errno)).code();
    assert_eq!(ioctl(Errno::ACCESS), "device_backend");
    assert_eq!(ioctl(Errno::PERM), "device_backend");
    assert_eq!(ioctl(Errno::NODEV), "device_disconnected");
    // A flip still pending is lamina's own doing, not another process.
    assert_eq!(ioctl(Errno::BUSY), "device_io");
    assert_eq!(ioctl(Errno::INVAL), "device_io");
    let card = Path::new("/dev/dri/card7");
    let e = open_error(card, io::ErrorKind::NotFound.into());
    assert!(
        matches!(&e, DriverError::NotFound { role: "projector", selector } if selector == "kms:card=/dev/dri/card7"),
        "{e:?}"
    );
    let e = open_error(card, io::Error::from(Errno::ACCESS));
    assert!(
        matches!(&e, DriverError::PermissionDenied { device } if device == "/dev/dri/card7"),
        "{e:?}"
    );
}
