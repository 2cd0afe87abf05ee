//! The real backend — `V4lFactory`, `V4l2Device`, the unchanged `v4l`
//! crate, real ioctl/mmap/poll calls — streaming from a fake `/dev/video0`
//! that `shim/fake_v4l.c` backs with memory under `LD_PRELOAD`.
//!
//! The outer test compiles the shim with `cc` and re-runs this test binary
//! under it, running only the ignored `under_the_shim` test.

use std::path::PathBuf;
use std::process::Command;
use std::sync::OnceLock;
use std::time::Duration;

use lamina_driver_v4l::V4lFactory;
use lamina_drivers::{CameraConfig, CameraFactory, TriggerMode};

const CHILD_ENV: &str = "LAMINA_V4L_SHIM_CHILD";

/// Compiles the shim once per test process. The tests of this binary run in
/// parallel and both need it: each compiling to the same path let one preload
/// a file the other was still writing ("file too short"). The compiler writes
/// a name of this process's own, renamed into place when complete.
fn build_shim() -> PathBuf {
    static SHIM: OnceLock<PathBuf> = OnceLock::new();
    SHIM.get_or_init(|| {
        let src = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("shim/fake_v4l.c");
        let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR"));
        let out = dir.join("libfake_v4l.so");
        let partial = dir.join(format!("libfake_v4l.so.{}.partial", std::process::id()));
        let status = Command::new("cc")
            .args(["-shared", "-fPIC", "-O1", "-Wall", "-Werror", "-o"])
            .arg(&partial)
            .arg(&src)
            .arg("-ldl")
            .status()
            .expect("cc (gcc) is needed to build the V4L2 shim");
        assert!(status.success(), "building {} failed", src.display());
        std::fs::rename(&partial, &out).expect("moving the built shim into place");
        out
    })
    .clone()
}

/// `test` as libtest names it in this binary: its module path, without the
/// crate, then the function (the tests of a crate are one binary, each file a
/// module of it).
fn listed_name(test: &str) -> String {
    match module_path!().split_once("::") {
        Some((_, module)) => format!("{module}::{test}"),
        None => test.to_string(),
    }
}

fn run_child(test: &str, extra_env: &[(&str, &str)]) -> String {
    let shim = build_shim();
    let mut cmd = Command::new(std::env::current_exe().unwrap());
    let test = listed_name(test);
    cmd.args([
        "--exact",
        &test,
        "--ignored",
        "--nocapture",
        "--test-threads=1",
    ])
    .env("LD_PRELOAD", &shim)
    .env(CHILD_ENV, "1");
    for (k, v) in extra_env {
        cmd.env(k, v);
    }
    let out = cmd.output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "child failed:\n{stdout}\n{stderr}");
    assert!(
        stdout.contains("1 passed"),
        "the child test did not run:\n{stdout}"
    );
    stdout
}

#[test]
fn the_unchanged_v4l_crate_streams_from_the_shim() {
    run_child("streams_under_the_shim", &[]);
}

#[test]
fn a_skipped_sequence_number_in_the_driver_is_a_frame_id_gap() {
    run_child(
        "sequence_gap_under_the_shim",
        &[("LAMINA_FAKE_V4L_SKIP", "3")],
    );
}

fn in_child() -> bool {
    std::env::var_os(CHILD_ENV).is_some()
}

/// Pixel (x, y) of sequence s as the shim draws it in Y16.
fn expected(s: u64, x: u32, y: u32, width: u32) -> u16 {
    (s as u32 * 1000 + y * width + x) as u16
}

#[test]
#[ignore = "runs under LD_PRELOAD=libfake_v4l.so, started by the_unchanged_v4l_crate_streams_from_the_shim"]
fn streams_under_the_shim() {
    if !in_child() {
        return;
    }
    let mut cam = V4lFactory::new()
        .open(&"v4l:path=/dev/video0,size=32x16".parse().unwrap())
        .unwrap();
    assert_eq!(cam.info().model.as_deref(), Some("lamina fake mono camera"));
    let mode = cam
        .configure(&CameraConfig {
            exposure_us: 12_345,
            gain: 2.0,
            bit_depth: 12,
        })
        .unwrap();
    // The shim offers Y16 and GREY: 12 bits need Y16.
    assert_eq!((mode.width, mode.height, mode.bit_depth), (32, 16, 16));
    assert_eq!(mode.exposure_us, 12_400, "124 units of 100 µs, read back");
    assert_eq!(mode.gain, 2.0);
    cam.start(TriggerMode::FreeRun).unwrap();
    let mut last: Option<(u64, u64)> = None;
    for _ in 0..6 {
        let f = cam.grab(Duration::from_secs(2)).unwrap();
        assert_eq!(f.pixels.len(), 32 * 16);
        for (i, p) in f.pixels.iter().enumerate() {
            let (x, y) = (i as u32 % 32, i as u32 / 32);
            assert_eq!(
                *p,
                expected(f.frame_id, x, y, 32),
                "pixel {x},{y} of {}",
                f.frame_id
            );
        }
        if let Some((id, ts)) = last {
            assert_eq!(f.frame_id, id + 1);
            assert!(f.timestamp_ns > ts);
        }
        last = Some((f.frame_id, f.timestamp_ns));
    }
    cam.stop().unwrap();

    // Software trigger: the frame returned started after the trigger.
    cam.start(TriggerMode::Software).unwrap();
    let before = lamina_driver_v4l::monotonic_now_ns();
    cam.trigger().unwrap();
    let f = cam.grab(Duration::from_secs(2)).unwrap();
    assert_eq!(f.frame_id, 1);
    assert!(f.timestamp_ns >= before);
    cam.stop().unwrap();

    // Hardware trigger is refused, not faked.
    let e = cam.start(TriggerMode::Hardware { line: 1 }).unwrap_err();
    assert_eq!(e.code(), "device_unsupported");

    // GREY for 8 bits.
    let mode = cam
        .configure(&CameraConfig {
            bit_depth: 8,
            ..CameraConfig::default()
        })
        .unwrap();
    assert_eq!(mode.bit_depth, 8);
    cam.start(TriggerMode::FreeRun).unwrap();
    let f = cam.grab(Duration::from_secs(2)).unwrap();
    let s = f.frame_id as u32;
    assert_eq!(f.pixels[1], ((s + 1) & 0xff) as u16);
    assert_eq!(f.pixels[32], ((s + 1) & 0xff) as u16);
    cam.stop().unwrap();
}

#[test]
#[ignore = "runs under LD_PRELOAD=libfake_v4l.so, started by a_skipped_sequence_number_in_the_driver_is_a_frame_id_gap"]
fn sequence_gap_under_the_shim() {
    if !in_child() {
        return;
    }
    let mut cam = V4lFactory::new()
        .open(&"v4l:/dev/video0".parse().unwrap())
        .unwrap();
    cam.configure(&CameraConfig::default()).unwrap();
    cam.start(TriggerMode::FreeRun).unwrap();
    let ids: Vec<u64> = (0..7)
        .map(|_| cam.grab(Duration::from_secs(2)).unwrap().frame_id)
        .collect();
    // One sequence number skipped after every 3 frames.
    assert_eq!(ids, [0, 1, 2, 4, 5, 6, 8]);
}
