//! The camera logic on fake V4L2 devices that behave like real drivers do
//! at their worst: substituted formats, padded rows, short bytesused,
//! sequence gaps, wrap-around, corrupt buffers, EOF timestamps, silence.

use std::collections::{BTreeMap, VecDeque};
use std::io;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use lamina_driver_v4l::{
    BUF_FLAG_ERROR, BUF_FLAG_TIMESTAMP_MONOTONIC, BUF_FLAG_TSTAMP_SRC_SOE, DeviceCaps, FourCc,
    PixelFormat, RawFrame, V4lCamera, V4lOptions, VideoDevice, cid,
};
use lamina_drivers::{Camera, CameraConfig, DeviceInfo, DeviceRole, TriggerMode};

const EINVAL: i32 = 22;
const SOE: u32 = BUF_FLAG_TIMESTAMP_MONOTONIC | BUF_FLAG_TSTAMP_SRC_SOE;

/// A V4L2 driver in a box. `set_format` answers with `substitute` when set.
#[derive(Debug, Default)]
struct Fake {
    caps: DeviceCaps,
    offered: Vec<FourCc>,
    current: Option<PixelFormat>,
    substitute: Option<PixelFormat>,
    asked: Vec<PixelFormat>,
    controls: BTreeMap<u32, i64>,
    /// Control ids that do not exist (EINVAL).
    missing: Vec<u32>,
    /// Read-back clamps: (id, max).
    clamp: Vec<(u32, i64)>,
    frames: VecDeque<RawFrame>,
    started_with: Option<u32>,
    stopped: bool,
    /// The device clock: the timestamp of the frame last dequeued, or set.
    now: Arc<Mutex<u64>>,
}

fn caps() -> DeviceCaps {
    DeviceCaps {
        driver: "fake".into(),
        card: "Fake Mono".into(),
        bus: "usb-fake".into(),
        capture: true,
        capture_mplane: false,
        streaming: true,
    }
}

fn fmt(fourcc: FourCc, w: u32, h: u32, stride: u32) -> PixelFormat {
    PixelFormat {
        fourcc,
        width: w,
        height: h,
        bytes_per_line: stride,
        size_image: stride * h,
    }
}

impl Fake {
    fn new(offered: &[FourCc]) -> Self {
        Self {
            caps: caps(),
            offered: offered.to_vec(),
            current: Some(fmt(FourCc(*b"YUYV"), 4, 2, 8)),
            ..Self::default()
        }
    }
}

fn einval() -> io::Error {
    io::Error::from_raw_os_error(EINVAL)
}

impl VideoDevice for Fake {
    fn path(&self) -> &str {
        "/dev/video-fake"
    }
    fn caps(&mut self) -> io::Result<DeviceCaps> {
        Ok(self.caps.clone())
    }
    fn formats(&mut self) -> io::Result<Vec<FourCc>> {
        Ok(self.offered.clone())
    }
    fn format(&mut self) -> io::Result<PixelFormat> {
        self.current.ok_or_else(einval)
    }
    fn set_format(&mut self, want: &PixelFormat) -> io::Result<PixelFormat> {
        self.asked.push(*want);
        let bytes = want.fourcc.grey_bytes().unwrap_or(2);
        let got = self.substitute.unwrap_or(fmt(
            want.fourcc,
            want.width,
            want.height,
            want.width * bytes,
        ));
        self.current = Some(got);
        Ok(got)
    }
    fn set_control(&mut self, id: u32, value: i64) -> io::Result<()> {
        if self.missing.contains(&id) {
            return Err(einval());
        }
        let value = self
            .clamp
            .iter()
            .find(|(c, _)| *c == id)
            .map_or(value, |(_, max)| value.min(*max));
        self.controls.insert(id, value);
        Ok(())
    }
    fn control(&mut self, id: u32) -> io::Result<i64> {
        self.controls.get(&id).copied().ok_or_else(einval)
    }
    fn start(&mut self, buffers: u32) -> io::Result<()> {
        self.started_with = Some(buffers);
        Ok(())
    }
    fn dequeue(&mut self, _timeout: Duration) -> io::Result<RawFrame> {
        let f = self
            .frames
            .pop_front()
            .ok_or_else(|| io::Error::new(io::ErrorKind::TimedOut, "no frame"))?;
        *self.now.lock().unwrap() = f.timestamp_ns;
        Ok(f)
    }
    fn stop(&mut self) -> io::Result<()> {
        self.stopped = true;
        Ok(())
    }
    fn now_ns(&self) -> u64 {
        *self.now.lock().unwrap()
    }
}

fn info() -> DeviceInfo {
    DeviceInfo {
        role: DeviceRole::Camera,
        backend: "v4l".into(),
        id: "/dev/video-fake".into(),
        vendor: None,
        model: None,
        serial: None,
    }
}

/// A 4×2 Y16 frame with pixel values base+i, rows `stride` bytes apart.
fn y16(seq: u32, ts_ms: u64, base: u16, stride: usize) -> RawFrame {
    let mut data = vec![0xEE; stride * 2];
    for (i, v) in (0..8u16).map(|i| (i, base + i)) {
        let (row, col) = (i as usize / 4, i as usize % 4);
        data[row * stride + col * 2..][..2].copy_from_slice(&v.to_le_bytes());
    }
    let used = data.len() as u32;
    RawFrame {
        data,
        bytesused: used,
        sequence: seq,
        timestamp_ns: ts_ms * 1_000_000,
        flags: SOE,
    }
}

fn config(bit_depth: u8) -> CameraConfig {
    CameraConfig {
        exposure_us: 10_000,
        gain: 2.0,
        bit_depth,
    }
}

fn camera(fake: Fake) -> V4lCamera<Fake> {
    V4lCamera::new(fake, info(), V4lOptions::default()).unwrap()
}

#[test]
fn negotiates_the_shallowest_grey_format_that_holds_the_depth() {
    let cases: [(&[FourCc], u8, FourCc); 5] = [
        (
            &[FourCc::GREY, FourCc::Y10, FourCc::Y12, FourCc::Y16],
            12,
            FourCc::Y12,
        ),
        (&[FourCc::GREY, FourCc::Y16], 12, FourCc::Y16),
        (&[FourCc::GREY, FourCc::Y10], 12, FourCc::Y10),
        (&[FourCc::GREY, FourCc::Y16], 8, FourCc::GREY),
        (&[FourCc(*b"YUYV"), FourCc::GREY], 16, FourCc::GREY),
    ];
    for (offered, depth, want) in cases {
        let mut cam = camera(Fake::new(offered));
        let mode = cam.configure(&config(depth)).unwrap();
        assert_eq!(cam.device().asked[0].fourcc, want, "{offered:?} {depth}");
        assert_eq!(mode.bit_depth, want.grey_depth().unwrap());
        // The driver's current size is kept when no size is asked for.
        assert_eq!((mode.width, mode.height), (4, 2));
    }
}

#[test]
fn a_driver_without_grey_formats_is_refused_naming_what_it_offers() {
    let mut cam = camera(Fake::new(&[FourCc(*b"YUYV"), FourCc(*b"MJPG")]));
    let e = cam.configure(&config(12)).unwrap_err();
    assert_eq!(e.code(), "device_unsupported");
    assert!(e.to_string().contains("offers YUYV, MJPG"), "{e}");
}

#[test]
fn a_substituted_format_is_adapted_to_or_refused() {
    // Asked Y16, the driver silently set Y10: adapt and report 10 bits.
    let mut fake = Fake::new(&[FourCc::Y16, FourCc::Y10]);
    fake.substitute = Some(fmt(FourCc::Y10, 4, 2, 8));
    let mut cam = camera(fake);
    let mode = cam.configure(&config(16)).unwrap();
    assert_eq!(cam.device().asked[0].fourcc, FourCc::Y16);
    assert_eq!(mode.bit_depth, 10);

    // Asked Y16, the driver set YUYV: refuse, naming both.
    let mut fake = Fake::new(&[FourCc::Y16]);
    fake.substitute = Some(fmt(FourCc(*b"YUYV"), 4, 2, 8));
    let e = camera(fake).configure(&config(16)).unwrap_err();
    assert_eq!(e.code(), "device_unsupported");
    assert!(
        e.to_string().contains("asked for Y16, the driver set YUYV"),
        "{e}"
    );

    // A size other than the one asked for is refused.
    let mut fake = Fake::new(&[FourCc::Y16]);
    fake.substitute = Some(fmt(FourCc::Y16, 640, 480, 1280));
    let mut cam = V4lCamera::new(
        fake,
        info(),
        V4lOptions {
            size: Some((1280, 1024)),
            ..V4lOptions::default()
        },
    )
    .unwrap();
    let e = cam.configure(&config(16)).unwrap_err();
    assert!(
        e.to_string()
            .contains("1280x1024 in Y16: the driver set 640x480"),
        "{e}"
    );

    // bytesperline shorter than a row is a driver bug.
    let mut fake = Fake::new(&[FourCc::Y16]);
    fake.substitute = Some(fmt(FourCc::Y16, 4, 2, 6));
    let e = camera(fake).configure(&config(16)).unwrap_err();
    assert_eq!(e.code(), "device_protocol");
}

#[test]
fn exposure_and_gain_go_through_their_controls_and_report_the_read_back() {
    let mut fake = Fake::new(&[FourCc::Y16]);
    fake.clamp = vec![(cid::EXPOSURE_ABSOLUTE, 50)];
    fake.missing = vec![cid::GAIN];
    let mut cam = V4lCamera::new(
        fake,
        info(),
        V4lOptions {
            gain_unity: 16.0,
            ..V4lOptions::default()
        },
    )
    .unwrap();
    let mode = cam
        .configure(&CameraConfig {
            exposure_us: 10_050,
            gain: 2.5,
            bit_depth: 16,
        })
        .unwrap();
    let c = &cam.device().controls;
    assert_eq!(c[&cid::EXPOSURE_AUTO], cid::EXPOSURE_MANUAL);
    // 10 050 µs is 100.5 units: rounded up to 101, the driver clamped to 50.
    assert_eq!(mode.exposure_us, 5_000);
    // No V4L2_CID_GAIN: the analogue gain got 2.5 × 16.
    assert_eq!(c[&cid::ANALOGUE_GAIN], 40);
    assert!(!c.contains_key(&cid::GAIN));
    assert_eq!(mode.gain, 2.5);

    // No exposure control at all: unsupported, naming the control.
    let mut fake = Fake::new(&[FourCc::Y16]);
    fake.missing = vec![cid::EXPOSURE_AUTO, cid::EXPOSURE_ABSOLUTE];
    let e = camera(fake).configure(&config(16)).unwrap_err();
    assert!(e.to_string().contains("V4L2_CID_EXPOSURE_ABSOLUTE"), "{e}");

    // No gain control: gain 1.0 is fine, anything else is not.
    let mut fake = Fake::new(&[FourCc::Y16]);
    fake.missing = vec![cid::GAIN, cid::ANALOGUE_GAIN];
    let mut cam = camera(fake);
    let e = cam.configure(&config(16)).unwrap_err();
    assert_eq!(e.code(), "device_unsupported");
    let mode = cam
        .configure(&CameraConfig {
            gain: 1.0,
            ..config(16)
        })
        .unwrap();
    assert_eq!(mode.gain, 1.0);
}

#[test]
fn frames_use_bytesused_and_the_stride_and_count_sequence_gaps() {
    let mut fake = Fake::new(&[FourCc::Y16]);
    fake.substitute = Some(fmt(FourCc::Y16, 4, 2, 12)); // 4 bytes of row padding
    fake.frames.extend([
        y16(7, 100, 1000, 12),
        y16(8, 133, 2000, 12),
        {
            // short: bytesused covers only the first row
            let mut f = y16(9, 166, 3000, 12);
            f.bytesused = 12;
            f
        },
        {
            let mut f = y16(10, 200, 4000, 12);
            f.flags |= BUF_FLAG_ERROR;
            f
        },
        y16(13, 300, 5000, 12), // 11 and 12 lost
    ]);
    let mut cam = camera(fake);
    cam.configure(&config(16)).unwrap();
    cam.start(TriggerMode::FreeRun).unwrap();
    assert_eq!(cam.device().started_with, Some(4));
    let a = cam.grab(Duration::from_secs(1)).unwrap();
    assert_eq!(a.pixels, (1000..1008).collect::<Vec<u16>>());
    assert_eq!((a.frame_id, a.timestamp_ns), (7, 100_000_000));
    assert_eq!(
        (a.width, a.height, a.bit_depth, a.exposure_us),
        (4, 2, 16, 10_000)
    );
    let b = cam.grab(Duration::from_secs(1)).unwrap();
    assert_eq!(b.frame_id, 8);
    let c = cam.grab(Duration::from_secs(1)).unwrap();
    // The short and the corrupt buffer were dropped: the id jumps, so the
    // sequencer's verifier sees the gap.
    assert_eq!(c.frame_id, 13);
    assert_eq!(c.pixels[0], 5000);
    let s = cam.stats();
    assert_eq!((s.short, s.corrupt, s.lost), (1, 1, 2));
    // Nothing more: a timeout, not a hang.
    let e = cam.grab(Duration::from_millis(10)).unwrap_err();
    assert_eq!(e.code(), "device_timeout");
    cam.stop().unwrap();
    assert!(cam.device().stopped);
}

#[test]
fn bytesused_beyond_the_buffer_is_a_protocol_error() {
    let mut fake = Fake::new(&[FourCc::Y16]);
    let mut f = y16(0, 1, 0, 8);
    f.bytesused = 4096;
    fake.frames.push_back(f);
    let mut cam = camera(fake);
    cam.configure(&config(16)).unwrap();
    cam.start(TriggerMode::FreeRun).unwrap();
    let e = cam.grab(Duration::from_secs(1)).unwrap_err();
    assert_eq!(e.code(), "device_protocol");
    assert!(
        e.to_string().contains("bytesused 4096 > buffer length 16"),
        "{e}"
    );
}

#[test]
fn y10_is_masked_grey_is_widened_and_sequences_unwrap() {
    let mut fake = Fake::new(&[FourCc::Y10]);
    let mut f = y16(u32::MAX, 1, 0, 8);
    // junk in the 6 unused high bits
    f.data[0..2].copy_from_slice(&0xFC05u16.to_le_bytes());
    fake.frames.push_back(f);
    fake.frames.push_back(y16(0, 2, 0, 8));
    let mut cam = camera(fake);
    cam.configure(&config(10)).unwrap();
    cam.start(TriggerMode::FreeRun).unwrap();
    let a = cam.grab(Duration::from_secs(1)).unwrap();
    assert_eq!(a.pixels[0], 0x0005);
    let b = cam.grab(Duration::from_secs(1)).unwrap();
    assert_eq!(b.frame_id, a.frame_id + 1, "the 32-bit sequence wrapped");
    assert_eq!(cam.stats().lost, 0);

    let mut fake = Fake::new(&[FourCc::GREY]);
    fake.frames.push_back(RawFrame {
        data: vec![0, 1, 2, 255, 4, 5, 6, 7],
        bytesused: 8,
        sequence: 0,
        timestamp_ns: 5,
        flags: SOE,
    });
    let mut cam = camera(fake);
    cam.configure(&config(8)).unwrap();
    cam.start(TriggerMode::FreeRun).unwrap();
    assert_eq!(
        cam.grab(Duration::from_secs(1)).unwrap().pixels,
        [0, 1, 2, 255, 4, 5, 6, 7]
    );
}

#[test]
fn software_trigger_selects_the_first_frame_exposed_after_it() {
    let mut fake = Fake::new(&[FourCc::Y16]);
    let now = Arc::clone(&fake.now);
    fake.frames.extend([
        y16(0, 100, 0, 8),
        y16(1, 133, 100, 8),
        y16(2, 166, 200, 8),
        y16(3, 200, 300, 8),
        {
            // end-of-frame timestamp at 250 ms: exposure (10 ms) started at 240
            let mut f = y16(4, 250, 400, 8);
            f.flags = BUF_FLAG_TIMESTAMP_MONOTONIC;
            f
        },
    ]);
    let mut cam = camera(fake);
    cam.configure(&config(16)).unwrap();
    cam.start(TriggerMode::Software).unwrap();
    let e = cam.grab(Duration::from_secs(1)).unwrap_err();
    assert_eq!(e.code(), "device_invalid_state", "grab without trigger");
    *now.lock().unwrap() = 150_000_000; // trigger at 150 ms
    cam.trigger().unwrap();
    let f = cam.grab(Duration::from_secs(1)).unwrap();
    assert_eq!(
        (f.frame_id, f.pixels[0], f.timestamp_ns),
        (1, 200, 166_000_000)
    );
    assert_eq!(cam.stats().stale, 2);
    *now.lock().unwrap() = 235_000_000;
    cam.trigger().unwrap();
    let f = cam.grab(Duration::from_secs(1)).unwrap();
    assert_eq!(
        (f.frame_id, f.pixels[0], f.timestamp_ns),
        (2, 400, 240_000_000)
    );
    // No frame after a trigger: bounded timeout.
    cam.trigger().unwrap();
    assert_eq!(
        cam.grab(Duration::from_millis(10)).unwrap_err().code(),
        "device_timeout"
    );
}

#[test]
fn wrong_states_and_unsupported_modes_are_reported() {
    let mut cam = camera(Fake::new(&[FourCc::Y16]));
    assert_eq!(
        cam.start(TriggerMode::FreeRun).unwrap_err().code(),
        "device_invalid_state"
    );
    cam.configure(&config(16)).unwrap();
    let e = cam.start(TriggerMode::Hardware { line: 0 }).unwrap_err();
    assert_eq!(e.code(), "device_unsupported");
    assert!(e.to_string().contains("no standard trigger control"), "{e}");
    cam.start(TriggerMode::FreeRun).unwrap();
    assert_eq!(cam.trigger().unwrap_err().code(), "device_invalid_state");
    assert_eq!(
        cam.configure(&config(16)).unwrap_err().code(),
        "device_invalid_state"
    );

    let mut fake = Fake::new(&[FourCc::Y16]);
    fake.caps.capture = false;
    fake.caps.capture_mplane = true;
    let e = V4lCamera::new(fake, info(), V4lOptions::default()).unwrap_err();
    assert!(e.to_string().contains("multi-planar"), "{e}");
}
