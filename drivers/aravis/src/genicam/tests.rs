//! The feature logic against a scripted transport: a map of feature values
//! with enumeration entries and bounds, a log of every write and command,
//! and a queue of buffers to deliver.

use std::collections::{BTreeMap, VecDeque};
use std::time::Duration;

use lamina_drivers::{CameraConfig, DriverError, TriggerMode};

use super::*;
use crate::transport::{BufferStatus, Delivered, Transport, TransportError, TransportResult};

#[derive(Clone, Debug)]
enum Value {
    Enum(String, Vec<String>),
    Int(i64, (i64, i64)),
    Float(f64, (f64, f64)),
    Command,
}

#[derive(Debug, Default)]
struct Scripted {
    features: BTreeMap<String, Value>,
    /// Every write, in order: `Feature=value` or `!Command`.
    log: Vec<String>,
    buffers: VecDeque<Delivered>,
    stream_open: bool,
    connected: bool,
}

impl Scripted {
    /// A camera like the Aravis fake: Mono8/Mono16, ExposureTimeAbs,
    /// GainRaw, FrameStart + AcquisitionStart triggers from Software or Line0.
    fn fake_like() -> Self {
        let mut s = Self {
            connected: true,
            ..Self::default()
        };
        let e = |v: &str, entries: &[&str]| {
            Value::Enum(v.into(), entries.iter().map(|s| s.to_string()).collect())
        };
        s.set(
            "PixelFormat",
            e("Mono8", &["Mono8", "RGB8", "Mono16", "BayerRG8"]),
        );
        s.set("Width", Value::Int(512, (1, 2048)));
        s.set("Height", Value::Int(512, (1, 2048)));
        s.set("OffsetX", Value::Int(0, (0, 2047)));
        s.set("OffsetY", Value::Int(0, (0, 2047)));
        s.set("ExposureTimeAbs", Value::Float(10_000.0, (10.0, 1e7)));
        s.set("GainRaw", Value::Int(0, (0, 10)));
        s.set(
            "AcquisitionMode",
            e("Continuous", &["Continuous", "SingleFrame"]),
        );
        s.set(
            "TriggerSelector",
            e("FrameStart", &["FrameStart", "AcquisitionStart"]),
        );
        s.set("TriggerMode", e("Off", &["Off", "On"]));
        s.set("TriggerSource", e("Software", &["Software", "Line0"]));
        s.set("TriggerActivation", e("RisingEdge", &["RisingEdge"]));
        for c in ["AcquisitionStart", "AcquisitionStop", "TriggerSoftware"] {
            s.set(c, Value::Command);
        }
        s
    }

    /// A modern SFNC camera: Mono8/Mono12/Mono16, ExposureTime, Gain in dB,
    /// auto features.
    fn sfnc() -> Self {
        let mut s = Self::fake_like();
        s.features.remove("ExposureTimeAbs");
        s.features.remove("GainRaw");
        s.set(
            "PixelFormat",
            Value::Enum(
                "Mono8".into(),
                vec!["Mono8".into(), "Mono12".into(), "Mono16".into()],
            ),
        );
        s.set("ExposureTime", Value::Float(1000.0, (20.0, 1e6)));
        s.set("Gain", Value::Float(0.0, (0.0, 24.0)));
        s.set(
            "ExposureAuto",
            Value::Enum("Continuous".into(), vec!["Off".into(), "Continuous".into()]),
        );
        s.set(
            "GainAuto",
            Value::Enum("Continuous".into(), vec!["Off".into(), "Continuous".into()]),
        );
        s
    }

    fn set(&mut self, name: &str, v: Value) {
        self.features.insert(name.to_string(), v);
    }

    fn feature(&mut self, name: &str) -> TransportResult<&mut Value> {
        self.features
            .get_mut(name)
            .ok_or_else(|| TransportError::NoFeature {
                feature: name.into(),
            })
    }

    fn frame(&mut self, raw_id: u64, status: BufferStatus, pixels: &[u16], format: MonoFormat) {
        let data = match format {
            MonoFormat::Mono8 => pixels.iter().map(|&p| p as u8).collect(),
            _ => pixels.iter().flat_map(|p| p.to_le_bytes()).collect(),
        };
        self.buffers.push_back(Delivered {
            status,
            raw_frame_id: raw_id,
            timestamp_ns: raw_id * 1000,
            width: pixels.len() as u32,
            height: 1,
            pixel_format: format.pfnc(),
            data,
        });
    }
}

impl Transport for Scripted {
    fn is_available(&mut self, feature: &str) -> bool {
        self.features.contains_key(feature)
    }
    fn enum_entries(&mut self, feature: &str) -> TransportResult<Vec<String>> {
        match self.feature(feature)? {
            Value::Enum(_, entries) => Ok(entries.clone()),
            _ => Err(TransportError::NoFeature {
                feature: feature.into(),
            }),
        }
    }
    fn get_enum(&mut self, feature: &str) -> TransportResult<String> {
        match self.feature(feature)? {
            Value::Enum(v, _) => Ok(v.clone()),
            _ => unreachable!(),
        }
    }
    fn set_enum(&mut self, feature: &str, entry: &str) -> TransportResult<()> {
        let Value::Enum(v, entries) = self.feature(feature)? else {
            unreachable!()
        };
        if !entries.iter().any(|e| e == entry) {
            return Err(TransportError::NoFeature {
                feature: format!("{feature}={entry}"),
            });
        }
        *v = entry.to_string();
        self.log.push(format!("{feature}={entry}"));
        Ok(())
    }
    fn get_integer(&mut self, feature: &str) -> TransportResult<i64> {
        match self.feature(feature)? {
            Value::Int(v, _) => Ok(*v),
            _ => unreachable!(),
        }
    }
    fn set_integer(&mut self, feature: &str, value: i64) -> TransportResult<()> {
        let Value::Int(v, (lo, hi)) = self.feature(feature)? else {
            unreachable!()
        };
        if !(*lo..=*hi).contains(&value) {
            return Err(TransportError::Rejected {
                feature: feature.into(),
                reason: "out of range".into(),
            });
        }
        *v = value;
        self.log.push(format!("{feature}={value}"));
        Ok(())
    }
    fn integer_bounds(&mut self, feature: &str) -> TransportResult<(i64, i64)> {
        match self.feature(feature)? {
            Value::Int(_, b) => Ok(*b),
            _ => unreachable!(),
        }
    }
    fn get_float(&mut self, feature: &str) -> TransportResult<f64> {
        match self.feature(feature)? {
            Value::Float(v, _) => Ok(*v),
            _ => unreachable!(),
        }
    }
    fn set_float(&mut self, feature: &str, value: f64) -> TransportResult<()> {
        let Value::Float(v, _) = self.feature(feature)? else {
            unreachable!()
        };
        *v = value;
        self.log.push(format!("{feature}={value}"));
        Ok(())
    }
    fn float_bounds(&mut self, feature: &str) -> TransportResult<(f64, f64)> {
        match self.feature(feature)? {
            Value::Float(_, b) => Ok(*b),
            _ => unreachable!(),
        }
    }
    fn execute(&mut self, feature: &str) -> TransportResult<()> {
        match self.feature(feature)? {
            Value::Command => {
                self.log.push(format!("!{feature}"));
                Ok(())
            }
            _ => unreachable!(),
        }
    }
    fn open_stream(&mut self, buffers: usize) -> TransportResult<()> {
        self.stream_open = true;
        self.log.push(format!("stream({buffers})"));
        Ok(())
    }
    fn close_stream(&mut self) {
        if self.stream_open {
            self.log.push("close".into());
        }
        self.stream_open = false;
    }
    fn next_buffer(&mut self, _timeout: Duration) -> TransportResult<Option<Delivered>> {
        assert!(self.stream_open, "grab with no stream");
        Ok(self.buffers.pop_front())
    }
    fn is_connected(&mut self) -> bool {
        self.connected
    }
}

fn camera(t: Scripted) -> GenicamCamera<Scripted> {
    GenicamCamera::new(t, "aravis:test", CameraOptions::default())
}

fn config(bit_depth: u8) -> CameraConfig {
    CameraConfig {
        exposure_us: 5_000,
        gain: 2.0,
        bit_depth,
    }
}

#[test]
fn format_negotiation_picks_the_shallowest_deep_enough_mono_format() {
    let offered = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
    let all = offered(&["Mono8", "Mono10", "Mono12", "Mono16"]);
    for (bits, want) in [
        (1, MonoFormat::Mono8),
        (8, MonoFormat::Mono8),
        (9, MonoFormat::Mono10),
        (12, MonoFormat::Mono12),
        (14, MonoFormat::Mono16),
        (16, MonoFormat::Mono16),
    ] {
        assert_eq!(negotiate_format("d", bits, &all).unwrap(), want, "{bits}");
    }
    let fake = offered(&["BayerRG8", "Mono8", "RGB8", "Mono16"]);
    assert_eq!(
        negotiate_format("d", 12, &fake).unwrap(),
        MonoFormat::Mono16
    );
    let e = negotiate_format("cam0", 12, &offered(&["Mono8", "RGB8"])).unwrap_err();
    assert!(matches!(e, DriverError::Unsupported { .. }), "{e}");
    assert!(e.to_string().contains("Mono8, RGB8"), "{e}");
}

#[test]
fn configure_sets_and_reports_what_the_camera_took() {
    let mut cam = camera(Scripted::fake_like());
    let mode = cam.configure(&config(12)).unwrap();
    assert_eq!(
        (
            mode.width,
            mode.height,
            mode.bit_depth,
            mode.exposure_us,
            mode.gain
        ),
        (512, 512, 16, 5_000, 2.0)
    );
    assert_eq!(
        cam.transport().log,
        ["PixelFormat=Mono16", "ExposureTimeAbs=5000", "GainRaw=2"]
    );

    // SFNC camera: Mono12, autos off, gain in dB, ROI offsets zeroed first.
    let mut cam = GenicamCamera::new(
        Scripted::sfnc(),
        "aravis:sfnc",
        CameraOptions {
            roi: Some((16, 8, 640, 480)),
            ..CameraOptions::default()
        },
    );
    let mode = cam.configure(&config(12)).unwrap();
    assert_eq!((mode.width, mode.height, mode.bit_depth), (640, 480, 12));
    assert!((mode.gain - 2.0).abs() < 1e-9, "{}", mode.gain);
    let log = &cam.transport().log;
    assert_eq!(
        log[..7],
        [
            "PixelFormat=Mono12",
            "OffsetX=0",
            "OffsetY=0",
            "Width=640",
            "Height=480",
            "OffsetX=16",
            "OffsetY=8"
        ]
    );
    assert!(log.contains(&"ExposureAuto=Off".to_string()));
    assert!(log.contains(&"GainAuto=Off".to_string()));
    let db: f64 = log
        .iter()
        .find_map(|l| l.strip_prefix("Gain="))
        .unwrap()
        .parse()
        .unwrap();
    assert!((db - 20.0 * 2f64.log10()).abs() < 1e-9, "{db}");

    // Out of range: a clear InvalidSetting naming the range.
    let e = cam
        .configure(&CameraConfig {
            exposure_us: 5,
            ..config(12)
        })
        .unwrap_err();
    assert!(matches!(e, DriverError::InvalidSetting { .. }), "{e}");
    assert!(e.to_string().contains("20..=1000000"), "{e}");
    let e = cam
        .configure(&CameraConfig {
            gain: 100.0,
            ..config(12)
        })
        .unwrap_err();
    assert!(e.to_string().contains("dB"), "{e}");
}

#[test]
fn trigger_modes_set_up_frame_start_and_turn_other_triggers_off() {
    let setup = |mode| {
        let mut cam = camera(Scripted::fake_like());
        cam.configure(&config(8)).unwrap();
        let before = cam.transport().log.len();
        cam.start(mode)
            .map(|()| cam.transport().log[before..].to_vec())
    };
    assert_eq!(
        setup(TriggerMode::Software).unwrap(),
        [
            "AcquisitionMode=Continuous",
            "TriggerSelector=AcquisitionStart",
            "TriggerMode=Off",
            "TriggerSelector=FrameStart",
            "TriggerSource=Software",
            "TriggerMode=On",
            "stream(8)",
            "!AcquisitionStart"
        ]
    );
    let hw = setup(TriggerMode::Hardware { line: 0 }).unwrap();
    assert_eq!(
        hw[4..7],
        [
            "TriggerSource=Line0",
            "TriggerActivation=RisingEdge",
            "TriggerMode=On"
        ]
    );
    let free = setup(TriggerMode::FreeRun).unwrap();
    assert_eq!(
        free[3..5],
        ["TriggerSelector=FrameStart", "TriggerMode=Off"]
    );
    assert!(!free.iter().any(|l| l.starts_with("TriggerSource")));
    let e = setup(TriggerMode::Hardware { line: 2 }).unwrap_err();
    assert!(matches!(e, DriverError::Unsupported { .. }), "{e}");
    assert!(e.to_string().contains("Line2"), "{e}");
    assert!(e.to_string().contains("Software, Line0"), "{e}");

    // Software triggers only in software mode; start before configure and
    // grab before start are caller bugs.
    let mut cam = camera(Scripted::fake_like());
    assert!(matches!(
        cam.start(TriggerMode::Software),
        Err(DriverError::InvalidState { .. })
    ));
    cam.configure(&config(8)).unwrap();
    assert!(matches!(
        cam.grab(Duration::ZERO),
        Err(DriverError::InvalidState { .. })
    ));
    cam.start(TriggerMode::FreeRun).unwrap();
    assert!(matches!(
        cam.trigger(),
        Err(DriverError::InvalidState { .. })
    ));
    cam.start(TriggerMode::Software).unwrap();
    cam.trigger().unwrap();
    assert_eq!(cam.transport().log.last().unwrap(), "!TriggerSoftware");
    cam.stop().unwrap();
    let log = &cam.transport().log;
    assert_eq!(log[log.len() - 2..], ["!AcquisitionStop", "close"]);
}

#[test]
fn frame_ids_unwrap_at_65535_whether_or_not_zero_is_skipped() {
    let mut u = FrameIdUnwrapper::new();
    let got: Vec<u64> = [65533, 65534, 65535, 1, 2].map(|r| u.next(r)).to_vec();
    assert_eq!(
        got,
        [65533, 65534, 65535, 65536, 65537],
        "GigE Vision skips 0"
    );
    let mut u = FrameIdUnwrapper::new();
    let got: Vec<u64> = [65534, 65535, 0, 1, 65535, 0].map(|r| u.next(r)).to_vec();
    assert_eq!(
        got,
        [65534, 65535, 65536, 65537, 131_071, 131_072],
        "counting through 0"
    );
    // A lost frame across the wrap stays a gap of one.
    let mut u = FrameIdUnwrapper::new();
    assert_eq!([65534, 1].map(|r| u.next(r)), [65534, 65536]);
    // Wide counters pass through.
    let mut u = FrameIdUnwrapper::new();
    assert_eq!(
        [1 << 20, (1 << 20) + 1].map(|r| u.next(r)),
        [1 << 20, (1 << 20) + 1]
    );
}

#[test]
fn buffers_become_frames_or_errors_and_gaps_are_counted() {
    let mut t = Scripted::fake_like();
    t.frame(
        65534,
        BufferStatus::Success,
        &[1, 2, 300],
        MonoFormat::Mono16,
    );
    t.frame(65535, BufferStatus::MissingPackets, &[], MonoFormat::Mono16);
    t.frame(2, BufferStatus::Success, &[4, 5, 6], MonoFormat::Mono16);
    t.frame(3, BufferStatus::Success, &[4, 5, 6], MonoFormat::Mono8);
    t.frame(4, BufferStatus::Success, &[4], MonoFormat::Mono16);
    t.buffers.back_mut().unwrap().width = 3;
    let mut cam = camera(t);
    cam.configure(&config(16)).unwrap();
    cam.start(TriggerMode::Software).unwrap();
    let f = cam.grab(Duration::from_millis(10)).unwrap();
    assert_eq!(
        (f.frame_id, f.pixels.clone(), f.bit_depth),
        (65534, vec![1, 2, 300], 16)
    );
    assert_eq!((f.timestamp_ns, f.exposure_us), (65_534_000, 5_000));
    let e = cam.grab(Duration::from_millis(10)).unwrap_err();
    assert!(
        matches!(e, DriverError::Protocol { .. }) && e.is_transient(),
        "{e}"
    );
    assert!(
        e.to_string()
            .contains("frame 65535 arrived incomplete (missing packets)"),
        "{e}"
    );
    // 65535 → 2 skips the frame 1: a gap of one.
    let f = cam.grab(Duration::from_millis(10)).unwrap();
    assert_eq!(f.frame_id, 65537);
    // A frame in another format than the one set is refused.
    let e = cam.grab(Duration::from_millis(10)).unwrap_err();
    assert!(e.to_string().contains("not the Mono16"), "{e}");
    // So is a short one (3 pixels wide, 1 pixel of data).
    let e = cam.grab(Duration::from_millis(10)).unwrap_err();
    assert!(e.to_string().contains("short of 3x1 Mono16"), "{e}");
    assert_eq!(
        cam.stats(),
        FrameStats {
            complete: 2,
            incomplete: 3,
            lost: 1
        }
    );
}

#[test]
fn no_buffer_is_a_timeout_and_a_silent_device_is_disconnected() {
    let mut cam = camera(Scripted::fake_like());
    cam.configure(&config(8)).unwrap();
    cam.start(TriggerMode::Software).unwrap();
    let e = cam.grab(Duration::from_millis(7)).unwrap_err();
    match &e {
        DriverError::Timeout {
            operation, after, ..
        } => assert_eq!((*operation, *after), ("grab", Duration::from_millis(7))),
        other => panic!("{other}"),
    }
    assert!(e.is_transient());
    cam.transport.connected = false;
    // The liveness check ran with the first timeout; it runs again after
    // its interval, so force it due.
    cam.last_liveness = None;
    let e = cam.grab(Duration::from_millis(7)).unwrap_err();
    assert!(matches!(e, DriverError::Disconnected { .. }), "{e}");
}

#[test]
fn transport_errors_map_to_operator_errors() {
    let cases = [
        (
            TransportError::NoFeature {
                feature: "Gamma".into(),
            },
            "device_unsupported",
        ),
        (
            TransportError::Rejected {
                feature: "Width".into(),
                reason: "out of range".into(),
            },
            "device_invalid_setting",
        ),
        (
            TransportError::Timeout {
                what: "read".into(),
            },
            "device_timeout",
        ),
        (
            TransportError::Disconnected {
                reason: "gone".into(),
            },
            "device_disconnected",
        ),
        (
            TransportError::Busy {
                reason: "controlled by 10.0.0.9".into(),
            },
            "device_busy",
        ),
        (
            TransportError::PermissionDenied {
                reason: "usb".into(),
            },
            "device_permission_denied",
        ),
        (
            TransportError::Other {
                reason: "weird".into(),
            },
            "device_protocol",
        ),
    ];
    for (e, code) in cases {
        let d = map_error("aravis:cam", e.clone());
        assert_eq!(d.code(), code, "{e}");
        assert!(d.to_string().contains("aravis:cam"), "{d}");
    }
}
