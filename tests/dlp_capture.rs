//! A daemon capture through a DLPC350 projector over the real libusb path,
//! the controller simulated by umockdev, the frames by the mock rig
//! (`[rig] mock_projector = "dlpc350"`):
//! - `lamina dlp patterns` writes the flash images and the map;
//! - a capture whose plan needs a pattern not in the map is refused before
//!   the first frame (`pattern_not_stored`), with no USB traffic;
//! - a capture of stored patterns sends exactly the USB reports of one
//!   stored-pattern sequence per frame — umockdev fails any write that
//!   differs from its script, which this test derives from TI's framing
//!   with the driver's codec — and every frame shows its own pattern.
//!
//! Without `umockdev-run` the test prints a loud SKIPPED line and passes,
//! unless `LAMINA_REQUIRE_TEST_TOOLS` is set (`scripts/test` sets it, and
//! installs umockdev): then it fails.
#![cfg(feature = "dlp-usb")]

use crate::common;

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Duration;

use common::daemon::Served;
use lamina_driver_dlp::codec::REPORT_LEN;
use lamina_driver_dlp::projector::device_info;
use lamina_driver_dlp::{Controller, DlpProjector, Dlpc, PatternMap, ShowTiming, Transport};
use lamina_drivers::{Pattern, Projector};

fn find_in_path(program: &str) -> Option<PathBuf> {
    std::env::var_os("PATH").and_then(|paths| {
        std::env::split_paths(&paths)
            .map(|p| p.join(program))
            .find(|p| p.is_file())
    })
}

/// Records every report the driver writes and answers like a healthy
/// DLPC350: writes acknowledged, validation done without errors, the
/// hardware initialised and the sequencer running.
#[derive(Debug, Default)]
struct Transcript {
    urbs: Vec<(bool, Vec<u8>)>,
}

impl Transport for Transcript {
    fn name(&self) -> &str {
        "transcript"
    }
    fn write_report(
        &mut self,
        report: &[u8; REPORT_LEN],
        _: Duration,
    ) -> lamina_drivers::Result<()> {
        self.urbs.push((true, report.to_vec()));
        Ok(())
    }
    fn read_report(&mut self, _: Duration) -> lamina_drivers::Result<Vec<u8>> {
        let last = &self.urbs.iter().rev().find(|(out, _)| *out).unwrap().1;
        let mut r = vec![last[0], last[1], 0, 0];
        if last[0] & 0x80 != 0 {
            r[2] = 1;
            r.push(match [last[5], last[4]] {
                [0x1A, 0x0A] => 0x01,
                [0x1A, 0x0C] => 0x02,
                _ => 0x00,
            });
        }
        r.resize(REPORT_LEN, 0);
        self.urbs.push((false, r.clone()));
        Ok(r)
    }
}

/// The umockdev script of `urbs` on `/dev/bus/usb/001/002`.
fn ioctl_script(urbs: &[(bool, Vec<u8>)]) -> String {
    let mut s = String::from("@DEV /dev/bus/usb/001/002 (usbdevfs)\n");
    for (out, bytes) in urbs {
        let hex: String = bytes.iter().map(|b| format!("{b:02X}")).collect();
        let endpoint = if *out { 1 } else { 129 };
        writeln!(s, "USBDEVFS_REAPURBNDELAY 0 1 {endpoint} 0 0 64 64 0 {hex}").unwrap();
    }
    s
}

/// Width, height, pixels.
type Image = (usize, usize, Vec<f32>);

fn checker(p: u32, s: i64) -> Pattern {
    Pattern::Checker(lamina_drivers::CheckerPattern {
        pitch_px: p,
        shift_px: [s, s],
    })
}

fn write_config(dir: &Path, map: &Path, paced: bool) -> PathBuf {
    let config = dir.join("lamina.toml");
    std::fs::write(
        &config,
        format!(
            "[rig]\nmock = true\nmock_projector = \"dlpc350:timeout_ms=2000\"\n{}[rig.dlp]\npatterns = \"{}\"\n",
            if paced { "trigger = \"projector\"\n" } else { "" },
            map.display()
        ),
    )
    .unwrap();
    config
}

#[test]
fn a_capture_through_a_dlpc350_over_libusb_sends_the_stored_sequences() {
    capture_through_dlpc350(false);
}

/// `trigger = "projector"`: each pattern runs once and its TRIG_OUT_1 pulse
/// (simulated as a wire to the simulated camera) triggers the exposure.
#[test]
fn a_capture_paced_by_the_dlpc350_runs_each_pattern_once() {
    capture_through_dlpc350(true);
}

fn capture_through_dlpc350(paced: bool) {
    let Some(umockdev_run) = find_in_path("umockdev-run") else {
        assert!(
            std::env::var_os("LAMINA_REQUIRE_TEST_TOOLS").is_none(),
            "umockdev-run is not installed, and LAMINA_REQUIRE_TEST_TOOLS (set by scripts/test) says the tests need it"
        );
        eprintln!(
            "\n*** SKIPPED: umockdev-run is not installed (apt-get install umockdev; scripts/test installs it) ***\n"
        );
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let cache = dir.path().join("cache");

    // The flash images and the map, as an operator writes them.
    let out = dir.path().join("dlp");
    let printed = common::run_ok(
        &cache,
        &[
            "dlp",
            "patterns",
            "--controller",
            "dlpc350",
            "--pitches",
            "4,8",
            "--phases",
            "3",
            "--out",
            out.to_str().unwrap(),
        ],
    );
    assert!(printed.contains("7 patterns"), "{printed}");
    assert_eq!(
        common::names(&out),
        ["dlp-patterns.toml", "image-00.bmp"],
        "{printed}"
    );
    // A 24-bit BMP of the DMD's size (the pixels are checked plane by plane
    // in the driver's tests).
    let bmp = std::fs::read(out.join("image-00.bmp")).unwrap();
    let le32 = |at: usize| i32::from_le_bytes(bmp[at..at + 4].try_into().unwrap());
    assert_eq!(&bmp[..2], b"BM");
    assert_eq!((le32(18), le32(22).abs()), (912, 1140));
    assert_eq!(u16::from_le_bytes([bmp[28], bmp[29]]), 24);
    let map = PatternMap::load(&out.join("dlp-patterns.toml")).unwrap();
    assert_eq!(map.entries.len(), 7);

    // What the daemon must send: black, white (the flat frame), the six
    // checkers of pitches 4 and 8 in plan order, black.
    let shows = [
        Pattern::White,
        checker(4, 0),
        checker(4, 1),
        checker(4, 3),
        checker(8, 0),
        checker(8, 3),
        checker(8, 5),
    ];
    let mut expected = DlpProjector::from_map(
        Dlpc::new(
            Transcript::default(),
            Controller::Dlpc350,
            Duration::from_millis(100),
        ),
        device_info(Controller::Dlpc350, "001-002".into()),
        &map,
        ShowTiming {
            paces_camera: paced,
            ..ShowTiming::default()
        },
    )
    .unwrap();
    expected.blank().unwrap();
    for p in &shows {
        expected.show(p, Duration::from_secs(5)).unwrap();
    }
    expected.blank().unwrap();
    let urbs = &expected.controller().transport().urbs;
    // PAT_CONFIG (0x1A31): repeat until the next pattern, or run once.
    let repeats: Vec<u8> = urbs
        .iter()
        .filter(|(out, r)| *out && r[4..6] == [0x31, 0x1A])
        .map(|(_, r)| r[7])
        .collect();
    assert_eq!(repeats, vec![u8::from(!paced); shows.len() + 2]);
    let script = dir.path().join("capture.ioctl");
    std::fs::write(&script, ioctl_script(urbs)).unwrap();

    let config = write_config(dir.path(), &out.join("dlp-patterns.toml"), paced);
    let device = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/drivers/dlp/tests/data/dlpc350.umockdev"
    );
    let wrapper = vec![
        umockdev_run.to_string_lossy().into_owned(),
        "--device".into(),
        device.into(),
        "--ioctl".into(),
        format!("/dev/bus/usb/001/002={}", script.display()),
        "--".into(),
    ];
    let data = dir.path().join("data");
    let served = Served::start_wrapped(&cache, &data, &config, &wrapper);
    let devices = served.get_json("/api/v1/devices");
    let projector = &devices["devices"][0];
    assert_eq!(
        (&projector["backend"], &projector["id"]),
        (&"dlpc350".into(), &"001-002".into()),
        "{devices}"
    );

    // Paced by the projector, the camera exposure must fit in the pattern's
    // (16 667 µs by default): refused before any USB transfer.
    if paced {
        let long = served.start_capture(
            r#"{"pitches":[4,8],"phases":3,"exposure_us":20000,"solve":{"skip":true}}"#,
        );
        let state = served.wait(&long);
        assert_eq!(state["error"]["error"], "exposure_too_long", "{state}");
    }
    // Pitch 12 is not stored: refused before any frame or USB transfer (the
    // script has none for it, and the next capture's would then be off).
    let refused = served.start_capture(r#"{"pitches":[4,12],"phases":3,"solve":{"skip":true}}"#);
    let state = served.wait(&refused);
    assert_eq!(state["state"], "failed", "{state}");
    assert_eq!(state["error"]["error"], "pattern_not_stored", "{state}");
    let message = state["error"]["message"].as_str().unwrap();
    assert!(
        message.contains("3 of this job's patterns") && message.contains("checker p=12 s=(0,0)"),
        "{message}"
    );

    let id = served
        .start_capture(r#"{"pitches":[4,8],"phases":3,"flat_frame":true,"solve":{"skip":true}}"#);
    let state = served.wait(&id);
    assert_eq!(
        state["state"],
        "done",
        "{state}\nstderr:\n{}",
        served.stderr()
    );
    let capture = data.join("captures").join(&id);
    let manifest = common::read_json(&capture.join("manifest.json"));
    // Every frame was shown by the DLP controller, in order: its own count
    // of shown patterns (black is not one; blanking is not a show).
    let shown: Vec<u64> = manifest["metadata"]["acquisition"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a["shown_index"].as_u64().unwrap())
        .collect();
    assert_eq!(shown, (1..=7).collect::<Vec<u64>>(), "{manifest}");
    // And the simulation saw the same patterns: between two phases of a
    // pitch, the difference of the frames follows the difference of their
    // patterns (the texture and the blur only scale it).
    let frames = manifest["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 7);
    let checkers: Vec<(Pattern, Image)> = frames
        .iter()
        .filter(|f| f["pitch_px"].as_u64().unwrap_or(0) > 0)
        .map(|f| {
            let p = f["pitch_px"].as_u64().unwrap() as u32;
            let s = f["shift_px"][0].as_i64().unwrap();
            (
                checker(p, s),
                common::read_image(&capture.join(f["file"].as_str().unwrap())),
            )
        })
        .collect();
    assert_eq!(checkers.len(), 6);
    for stack in checkers.chunks(3) {
        for (a, (w, _, fa)) in stack {
            for (b, (_, _, fb)) in stack {
                if a == b {
                    continue;
                }
                let frame: Vec<f32> = fa.iter().zip(fb).map(|(x, y)| x - y).collect();
                let levels: Vec<f32> = (0..frame.len())
                    .map(|i| {
                        let (x, y) = ((i % w) as u32, (i / w) as u32);
                        a.level(x, y) - b.level(x, y)
                    })
                    .collect();
                let zncc = common::zncc(&frame, &levels);
                assert!(
                    zncc > 0.15,
                    "{} − {}: ZNCC {zncc:.3} with the pattern difference",
                    a.describe(),
                    b.describe()
                );
            }
        }
    }
}
