//! The whole GigE Vision stack against Aravis's fake camera on 127.0.0.1:
//! discovery, format negotiation, software triggers with the frame showing
//! what the fill closure drew at trigger time, the counter wrap, dropped
//! frames, timeouts and a vanished camera.
//!
//! The fake listens on 127.0.0.1:3956, so the tests take turns.

use std::sync::atomic::{AtomicU16, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use lamina_driver_aravis::fake::{FakeGigeCamera, FakeOptions, FillRequest};
use lamina_driver_aravis::{AravisFactory, MonoFormat};
use lamina_drivers::{Camera, CameraConfig, CameraFactory, TriggerMode};

static PORT: Mutex<()> = Mutex::new(());

fn turn() -> MutexGuard<'static, ()> {
    PORT.lock().unwrap_or_else(|p| p.into_inner())
}

/// A fake whose every pixel is the value in `level` at fill time, plus x.
fn fake(options: FakeOptions) -> (FakeGigeCamera, Arc<AtomicU16>) {
    let level = Arc::new(AtomicU16::new(100));
    let l = level.clone();
    let fake = FakeGigeCamera::start(options, move |r: &FillRequest| {
        let v = l.load(Ordering::SeqCst);
        (0..r.width * r.height)
            .map(|i| v + (i % r.width) as u16)
            .collect()
    })
    .expect("the fake starts on 127.0.0.1");
    (fake, level)
}

fn options(serial: &str) -> FakeOptions {
    FakeOptions {
        serial: serial.into(),
        width: 32,
        height: 24,
        ..FakeOptions::default()
    }
}

const GRAB: Duration = Duration::from_secs(2);

#[test]
fn software_triggers_grab_what_was_drawn_at_trigger_time_across_the_counter_wrap() {
    let _turn = turn();
    let (fake, level) = fake(options("WRAP1"));
    let mut cam = fake.into_camera().unwrap();
    let info = cam.info();
    assert_eq!(info.vendor.as_deref(), Some("Aravis"));
    assert_eq!(info.serial.as_deref(), Some("WRAP1"));
    let mode = cam
        .configure(&CameraConfig {
            exposure_us: 5_000,
            gain: 2.0,
            bit_depth: 12,
        })
        .unwrap();
    // The fake offers Mono8 and Mono16 only: 12 bits asked, 16 given.
    assert_eq!(
        (mode.width, mode.height, mode.bit_depth, mode.exposure_us),
        (32, 24, 16, 5_000)
    );
    assert_eq!(mode.gain, 2.0);
    cam.start(TriggerMode::Software).unwrap();
    // The fake's counter starts near 65535: 300 frames cross the wrap.
    let mut last: Option<u64> = None;
    for k in 0..300u16 {
        let want = 1000 + k;
        level.store(want, Ordering::SeqCst);
        cam.trigger().unwrap();
        let f = cam.grab(GRAB).unwrap();
        assert_eq!(
            f.pixels[0], want,
            "frame {k} shows the level set before its trigger"
        );
        assert_eq!(f.pixels[5], want + 5);
        assert_eq!((f.width, f.height, f.bit_depth), (32, 24, 16));
        if let Some(l) = last {
            assert_eq!(f.frame_id, l + 1, "consecutive counters at frame {k}");
        }
        last = Some(f.frame_id);
    }
    assert!(
        last.unwrap() > 65_535,
        "the counter crossed the 16-bit wrap"
    );
    let stats = cam.stats().unwrap();
    assert_eq!((stats.complete, stats.incomplete, stats.lost), (300, 0, 0));
    cam.stop().unwrap();
}

#[test]
fn a_dropped_frame_times_out_and_shows_as_a_counter_gap() {
    let _turn = turn();
    let mut o = options("DROP1");
    o.drop_frames = vec![3];
    let (fake, _) = fake(o);
    let mut cam = fake.into_camera().unwrap();
    cam.configure(&CameraConfig {
        bit_depth: 8,
        ..CameraConfig::default()
    })
    .unwrap();
    cam.start(TriggerMode::Software).unwrap();
    let mut ids = Vec::new();
    for _ in 0..3 {
        cam.trigger().unwrap();
        ids.push(cam.grab(GRAB).unwrap().frame_id);
    }
    cam.trigger().unwrap();
    let e = cam.grab(Duration::from_millis(300)).unwrap_err();
    assert_eq!(e.code(), "device_timeout", "{e}");
    assert!(e.is_transient());
    cam.trigger().unwrap();
    let f = cam.grab(GRAB).unwrap();
    assert_eq!(f.bit_depth, 8);
    assert_eq!(
        f.frame_id,
        ids[2] + 2,
        "the lost frame leaves a gap: {ids:?} then {}",
        f.frame_id
    );
    assert_eq!(cam.stats().unwrap().lost, 1);
}

#[test]
fn no_trigger_no_frame_and_a_vanished_camera_is_disconnected() {
    let _turn = turn();
    let (fake, _) = fake(options("GONE1"));
    let mut cam = AravisFactory::new()
        .open_camera(&fake.selector().parse().unwrap())
        .unwrap();
    cam.configure(&CameraConfig::default()).unwrap();
    cam.start(TriggerMode::Software).unwrap();
    let e = cam.grab(Duration::from_millis(200)).unwrap_err();
    assert_eq!(e.code(), "device_timeout", "{e}");
    // Free run delivers without triggers; trigger() is then refused.
    cam.start(TriggerMode::FreeRun).unwrap();
    assert!(cam.grab(GRAB).is_ok());
    assert_eq!(cam.trigger().unwrap_err().code(), "device_invalid_state");
    // A hardware trigger on a line the fake lacks is refused with the list.
    let e = cam.start(TriggerMode::Hardware { line: 3 }).unwrap_err();
    assert_eq!(e.code(), "device_unsupported");
    assert!(e.to_string().contains("Line0"), "{e}");
    cam.start(TriggerMode::Hardware { line: 0 }).unwrap();
    // The camera vanishes: grabs end in Disconnected, not endless timeouts.
    drop(fake);
    let mut last = None;
    for _ in 0..20 {
        match cam.grab(Duration::from_millis(100)) {
            Err(e) if e.code() == "device_timeout" => continue,
            other => {
                last = Some(other);
                break;
            }
        }
    }
    let e = last.expect("not only timeouts").unwrap_err();
    assert_eq!(e.code(), "device_disconnected", "{e}");
}

#[test]
fn discovery_lists_the_fake_and_selectors_open_it_by_serial() {
    let _turn = turn();
    let (fake, _) = fake(options("DISC1"));
    let factory = AravisFactory::new();
    let d = factory.discover();
    let found = d
        .devices
        .iter()
        .find(|i| i.serial.as_deref() == Some("DISC1"))
        .unwrap_or_else(|| panic!("fake not discovered: {d:?}"));
    assert_eq!(found.model.as_deref(), Some("Fake"));
    let mut cam = factory
        .open_camera(&"aravis:serial=DISC1".parse().unwrap())
        .unwrap();
    assert_eq!(cam.info().id, found.id);
    let e = cam
        .configure(&CameraConfig {
            exposure_us: 1,
            ..CameraConfig::default()
        })
        .unwrap_err();
    assert_eq!(e.code(), "device_invalid_setting", "{e}");
    let e = factory
        .open(&"aravis:serial=NOSUCH".parse().unwrap())
        .err()
        .unwrap();
    assert_eq!(e.code(), "device_not_found");
    assert_eq!(MonoFormat::Mono16.bits(), 16);
    drop(cam);
    drop(fake);
}
