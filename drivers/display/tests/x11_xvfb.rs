//! The `x11` backend against a real X server: Xvfb (`apt-get install xvfb`).
//!
//! Each test starts its own Xvfb, which picks a free display number and
//! reports it on stdout once it accepts connections (`-displayfd`), so no
//! test sleeps or guesses. Screenshots are taken with `GetImage` on the
//! root window over a second connection: what the server would scan out.
#![cfg(feature = "x11")]

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::Duration;

use lamina_driver_display::clock::monotonic_ns;
use lamina_driver_display::x11::X11Factory;
use lamina_drivers::{Pattern, Projector, ProjectorFactory, Selector};
use x11rb::connection::Connection;
use x11rb::protocol::xproto::{ConnectionExt as _, ImageFormat};
use x11rb::rust_connection::RustConnection;

/// An Xvfb server for one test; killed on drop.
struct Xvfb {
    child: Child,
    display: String,
}

impl Xvfb {
    fn start(width: u32, height: u32) -> Self {
        let mut child = Command::new("Xvfb")
            .args([
                "-displayfd",
                "1",
                "-nolisten",
                "tcp",
                "-noreset",
                "-screen",
                "0",
            ])
            .arg(format!("{width}x{height}x24"))
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .expect("Xvfb runs (apt-get install xvfb)");
        let stdout = child.stdout.take().unwrap();
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            let mut line = String::new();
            let _ = BufReader::new(stdout).read_line(&mut line);
            let _ = tx.send(line);
        });
        // Xvfb writes the display number once it accepts connections.
        let line = rx
            .recv_timeout(Duration::from_secs(30))
            .expect("Xvfb reports its display within 30 s");
        let n: u32 = line.trim().parse().unwrap_or_else(|_| {
            let _ = child.kill();
            panic!("Xvfb did not start (it said {line:?})")
        });
        Self {
            child,
            display: format!(":{n}"),
        }
    }

    fn selector(&self, extra: &str) -> Selector {
        format!("x11:display={}{extra}", self.display)
            .parse()
            .unwrap()
    }

    fn open(&self) -> Box<dyn Projector> {
        X11Factory::with_default_display(None)
            .open(&self.selector(""))
            .expect("the x11 projector opens on Xvfb")
    }

    /// Another client of the same server (screenshots, grabs).
    fn client(&self) -> RustConnection {
        RustConnection::connect(Some(&self.display)).unwrap().0
    }
}

impl Drop for Xvfb {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The screen's `(R, G, B)` per pixel in the `w`×`h` area at the origin.
fn screenshot(conn: &RustConnection, w: u16, h: u16) -> Vec<[u8; 3]> {
    let root = conn.setup().roots[0].root;
    let img = conn
        .get_image(ImageFormat::Z_PIXMAP, root, 0, 0, w, h, !0)
        .unwrap()
        .reply()
        .unwrap();
    assert_eq!(img.depth, 24);
    assert_eq!(img.data.len(), usize::from(w) * usize::from(h) * 4);
    // 32-bit pixels 0x00RRGGBB in the server's (little-endian) order.
    img.data
        .chunks_exact(4)
        .map(|p| [p[2], p[1], p[0]])
        .collect()
}

/// How many pixels differ from the pattern, and the first that does.
fn mismatches(shot: &[[u8; 3]], pattern: &Pattern, w: u32) -> (usize, Option<String>) {
    let mut count = 0;
    let mut first = None;
    for (i, px) in shot.iter().enumerate() {
        let (x, y) = (i as u32 % w, i as u32 / w);
        let v = (pattern.level(x, y) * 255.0).round() as u8;
        if *px != [v, v, v] {
            count += 1;
            first.get_or_insert_with(|| format!("({x},{y}) is {px:?}, want {v}"));
        }
    }
    (count, first)
}

/// The 54 patterns of a capture: pitches 3..=20, shift round(k·p/3), k = 0, 1, 2.
fn capture_patterns() -> Vec<Pattern> {
    (3..=20u32)
        .flat_map(|p| {
            (0..3i64).map(move |k| {
                let s = (2 * k * i64::from(p) + 3) / 6;
                Pattern::Checker(lamina_drivers::CheckerPattern {
                    pitch_px: p,
                    shift_px: [s, s],
                })
            })
        })
        .collect()
}

#[test]
fn every_capture_pattern_is_on_screen_exactly_before_the_trigger() {
    let (w, h) = (320u32, 240u32);
    let x = Xvfb::start(w, h);
    let mut projector = x.open();
    assert_eq!(projector.resolution(), (w, h));
    let shooter = x.client();
    let patterns = capture_patterns();
    assert_eq!(patterns.len(), 54);
    let mut times = Vec::new();
    for (i, pattern) in patterns.iter().enumerate() {
        let shown = projector.show(pattern, Duration::from_secs(5)).unwrap();
        // The sequencer triggers the camera right after `show` returns.
        let trigger_ns = monotonic_ns();
        assert_eq!(shown.index, i as u64);
        assert!(
            shown.at_ns <= trigger_ns,
            "{}: shown at {} after the trigger at {trigger_ns}",
            pattern.describe(),
            shown.at_ns
        );
        if let Some(&prev) = times.last() {
            assert!(
                shown.at_ns > prev,
                "{}: time went from {prev} to {}",
                pattern.describe(),
                shown.at_ns
            );
        }
        times.push(shown.at_ns);
        let shot = screenshot(&shooter, w as u16, h as u16);
        let (bad, first) = mismatches(&shot, pattern, w);
        assert_eq!(
            bad,
            0,
            "{}: {bad} pixels differ, first {first:?}",
            pattern.describe()
        );
    }
    let gaps: Vec<u64> = times.windows(2).map(|t| (t[1] - t[0]) / 1000).collect();
    eprintln!(
        "54 patterns checked pixel for pixel; Present gaps (µs) min {} max {} total {} ms",
        gaps.iter().min().unwrap(),
        gaps.iter().max().unwrap(),
        (times[53] - times[0]) / 1_000_000
    );
}

#[test]
fn black_white_and_raster_levels_reach_the_screen_unchanged() {
    let (w, h) = (64u32, 48u32);
    let x = Xvfb::start(w, h);
    let mut projector = x.open();
    let shooter = x.client();
    // Every 8-bit level, so a gamma ramp or dithering would show.
    let levels: Vec<u8> = (0..w * h).map(|i| (i * 7 % 256) as u8).collect();
    let raster = Pattern::Raster {
        width: w,
        height: h,
        pixels: levels.into(),
    };
    for pattern in [Pattern::White, raster, Pattern::Black] {
        projector.show(&pattern, Duration::from_secs(5)).unwrap();
        let shot = screenshot(&shooter, w as u16, h as u16);
        let (bad, first) = mismatches(&shot, &pattern, w);
        assert_eq!(
            bad,
            0,
            "{}: {bad} pixels differ, first {first:?}",
            pattern.describe()
        );
    }
    projector
        .show(&Pattern::White, Duration::from_secs(5))
        .unwrap();
    projector.blank().unwrap();
    let shot = screenshot(&shooter, w as u16, h as u16);
    assert_eq!(
        mismatches(&shot, &Pattern::Black, w).0,
        0,
        "blank leaves white on screen"
    );
}

#[test]
fn a_show_the_server_does_not_complete_times_out_and_the_next_one_works() {
    let (w, h) = (64u32, 48u32);
    let x = Xvfb::start(w, h);
    let mut projector = x.open();
    let other = x.client();
    let first = Pattern::Checker(lamina_drivers::CheckerPattern {
        pitch_px: 4,
        shift_px: [0, 0],
    });
    let before = projector.show(&first, Duration::from_secs(5)).unwrap();
    // Another client grabs the server: it stops serving us, so our present
    // (small enough to sit in the socket buffer) never completes.
    other.grab_server().unwrap();
    other.get_input_focus().unwrap().reply().unwrap();
    let e = projector
        .show(&Pattern::White, Duration::from_millis(300))
        .unwrap_err();
    assert_eq!(e.code(), "device_timeout", "{e}");
    assert!(e.is_transient());
    other.ungrab_server().unwrap();
    other.flush().unwrap();
    // The projector recovers: the late completion is skipped, the next
    // pattern is shown and timed after the first.
    let second = Pattern::Checker(lamina_drivers::CheckerPattern {
        pitch_px: 5,
        shift_px: [2, 2],
    });
    let after = projector.show(&second, Duration::from_secs(5)).unwrap();
    assert!(after.at_ns > before.at_ns);
    let shot = screenshot(&other, w as u16, h as u16);
    let (bad, first_bad) = mismatches(&shot, &second, w);
    assert_eq!(
        bad, 0,
        "{bad} pixels differ after recovery, first {first_bad:?}"
    );
}

#[test]
fn a_server_that_stops_reading_cannot_hang_show() {
    // A 640×480 frame (1.2 MB) does not fit in the socket buffer, so with
    // the server grabbed by another client the upload itself stalls.
    let x = Xvfb::start(640, 480);
    let mut projector = x.open();
    let other = x.client();
    other.grab_server().unwrap();
    other.get_input_focus().unwrap().reply().unwrap();
    let e = projector
        .show(&Pattern::White, Duration::from_millis(300))
        .unwrap_err();
    assert_eq!(e.code(), "device_timeout", "{e}");
    other.ungrab_server().unwrap();
    other.flush().unwrap();
    // A half-written request leaves the connection unusable: said so.
    let e = projector
        .show(&Pattern::Black, Duration::from_secs(1))
        .unwrap_err();
    assert_eq!(e.code(), "device_disconnected", "{e}");
    assert!(e.to_string().contains("reopen"), "{e}");
}

#[test]
fn a_display_without_a_server_is_a_clear_error() {
    // Find a display number nobody serves.
    let n = (4000..5000)
        .find(|n| !std::path::Path::new(&format!("/tmp/.X11-unix/X{n}")).exists())
        .unwrap();
    let f = X11Factory::with_default_display(None);
    let e = f
        .open(&format!("x11:display=:{n}").parse().unwrap())
        .err()
        .unwrap();
    assert_eq!(e.code(), "device_disconnected", "{e}");
    let msg = e.to_string();
    assert!(
        msg.contains(&format!(":{n}")) && msg.contains("no X server"),
        "{msg}"
    );
    // No display at all: the error says where to set one.
    let e = f.open(&"x11".parse().unwrap()).err().unwrap();
    assert_eq!(e.code(), "device_bad_selector");
    assert!(e.to_string().contains("DISPLAY"), "{e}");
    // Discovery reports the backend unusable with the same reason.
    let d = f.discover();
    assert!(d.devices.is_empty());
    assert_eq!(d.unusable[0].error, "device_bad_selector");
}

#[test]
fn outputs_are_listed_and_found_by_name() {
    let x = Xvfb::start(320, 240);
    let f = X11Factory::with_default_display(Some(x.display.clone()));
    let listed = f.list().unwrap();
    assert_eq!(listed.len(), 1, "{listed:?}");
    let d = &listed[0];
    assert_eq!(d.backend, "x11");
    assert_eq!(d.id, format!("{}/screen", x.display));
    assert_eq!(d.model.as_deref(), Some("320x240+0+0"));
    // The listed id opens the same output.
    let p = f
        .open(&format!("x11:id={}", d.id).parse().unwrap())
        .unwrap();
    assert_eq!(p.info().id, d.id);
    assert_eq!(p.resolution(), (320, 240));
    drop(p);
    let e = f.open(&x.selector(",output=HDMI-9")).err().unwrap();
    assert_eq!(e.code(), "device_not_found", "{e}");
    assert!(e.to_string().contains("HDMI-9"));
}
