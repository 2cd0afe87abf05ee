//! The hardware tier: tests against the real devices of a lab's rig, ignored
//! by default and enabled by a device TOML (`tests/hardware.example.toml`):
//!
//! ```text
//! LAMINA_HW_TOML=rig-test.toml cargo test --release --all-features \
//!     --test integration -- --ignored --nocapture hardware::
//! ```
//!
//! Each check runs the real `lamina` binary (`lamina devices`, `lamina serve
//! --config …`) on the rig the device TOML's `config` names. The same checks
//! run on the simulated rig in every CI run
//! (`the_tier_passes_on_the_simulated_rig`), so the tier itself is tested.

use crate::common;

use std::path::{Path, PathBuf};

use common::daemon::Served;
use serde::Deserialize;
use serde_json::Value;

/// The device TOML.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct DeviceToml {
    config: PathBuf,
    #[serde(default = "default_pitches")]
    pitches: Vec<u32>,
    #[serde(default)]
    full: bool,
    #[serde(default = "default_exposure")]
    exposure_us: u32,
    #[serde(default = "default_contrast")]
    min_contrast: f64,
    #[serde(default = "default_saturated")]
    max_saturated_fraction: f64,
}

fn default_pitches() -> Vec<u32> {
    vec![3, 8, 20]
}
fn default_exposure() -> u32 {
    10_000
}
fn default_contrast() -> f64 {
    50.0
}
fn default_saturated() -> f64 {
    0.01
}

impl DeviceToml {
    fn load(path: &Path) -> Self {
        let text = std::fs::read_to_string(path)
            .unwrap_or_else(|e| panic!("reading the device TOML {}: {e}", path.display()));
        let mut t: DeviceToml =
            toml::from_str(&text).unwrap_or_else(|e| panic!("device TOML {}: {e}", path.display()));
        if t.config.is_relative() {
            t.config = path.parent().unwrap_or(Path::new(".")).join(&t.config);
        }
        t
    }

    /// From `LAMINA_HW_TOML`; a clear failure when it is missing, since the
    /// tests only run when asked for with `--ignored`.
    fn from_env() -> Self {
        let path = std::env::var_os("LAMINA_HW_TOML").unwrap_or_else(|| {
            panic!(
                "the hardware tier needs LAMINA_HW_TOML=<device TOML> (see tests/hardware.example.toml)"
            )
        });
        Self::load(Path::new(&path))
    }

    /// The `[rig]` selectors of the lamina config, as `(role, selector)`.
    fn selectors(&self) -> Vec<(String, String)> {
        let text = std::fs::read_to_string(&self.config)
            .unwrap_or_else(|e| panic!("reading {}: {e}", self.config.display()));
        let v: toml::Value = toml::from_str(&text).expect("the lamina config is TOML");
        let rig = v
            .get("rig")
            .cloned()
            .unwrap_or(toml::Value::Table(Default::default()));
        ["projector", "camera", "trigger", "stage"]
            .iter()
            .filter_map(|role| {
                rig.get(role)
                    .and_then(|s| s.as_str())
                    .map(|s| (role.to_string(), s.to_string()))
            })
            .collect()
    }
}

/// Every device the config names is seen by `lamina devices`.
fn check_devices_are_discovered(t: &DeviceToml, cache: &Path) {
    let out = common::run_ok(cache, &["devices", "--json"]);
    let found: Value = serde_json::from_str(&out).expect("lamina devices --json prints JSON");
    for (role, selector) in t.selectors() {
        let backend = selector.split(':').next().unwrap();
        if backend == "mock" {
            continue;
        }
        let d = found
            .as_array()
            .unwrap()
            .iter()
            .find(|d| d["role"] == role.as_str() && d["backend"] == backend)
            .unwrap_or_else(|| panic!("no {role} backend '{backend}' in {found:#}"));
        assert!(
            !d["devices"].as_array().unwrap().is_empty(),
            "{role} '{selector}': the {backend} backend sees no device: {d:#}"
        );
        eprintln!("{role}: {}", d["devices"]);
    }
}

/// A short capture through `lamina serve --config`: complete, consecutive,
/// bright enough, not saturated, and the checker visible in the frames.
fn check_short_capture(t: &DeviceToml, cache: &Path, data: &Path) {
    let served = Served::start_with_config(cache, data, &t.config);
    let pitches = if t.full {
        (3..=20).collect::<Vec<u32>>()
    } else {
        t.pitches.clone()
    };
    let body = serde_json::json!({
        "label": "hardware tier",
        "pitches": pitches,
        "exposure_us": t.exposure_us,
        "dark_frame": true,
        "flat_frame": true,
        "solve": {"skip": true},
    });
    let id = served.start_capture(&body.to_string());
    let status = served.wait(&id);
    assert_eq!(status["state"], "done", "{status:#}\n{}", served.stderr());
    eprintln!("re-takes: {}", status["retakes"]);
    let dir = served.data_dir.join("captures").join(&id);
    let cap = lamina_capture::CaptureDir::open(&dir).expect("the capture's manifest is valid");
    let frames = &cap.manifest.frames;
    assert_eq!(
        frames.len(),
        pitches.len() * 3 + 2,
        "every frame was stored"
    );
    let ids: Vec<u64> = frames
        .iter()
        .map(|f| f.frame_id.expect("frame id"))
        .collect();
    let times: Vec<u64> = frames
        .iter()
        .map(|f| f.timestamp_ns.expect("timestamp"))
        .collect();
    assert!(
        times.windows(2).all(|w| w[1] > w[0]),
        "timestamps {times:?}"
    );
    eprintln!("frame ids {}..{}", ids[0], ids[ids.len() - 1]);
    let read = |kind: lamina_capture::FrameKind| {
        let i = frames
            .iter()
            .position(|f| f.kind == kind)
            .expect("frame present");
        lamina_capture::read_plane(&cap.path_of(&frames[i].file)).unwrap()
    };
    let dark = read(lamina_capture::FrameKind::Dark);
    let flat = read(lamina_capture::FrameKind::Flat);
    let contrast = flat.mean() - dark.mean();
    eprintln!(
        "dark mean {:.1}, flat mean {:.1}, contrast {contrast:.1} counts",
        dark.mean(),
        flat.mean()
    );
    assert!(
        contrast >= t.min_contrast,
        "the flat frame is only {contrast:.1} counts above the dark one (want ≥ {}): does the projector reach the camera?",
        t.min_contrast
    );
    let bits = cap.manifest.metadata["camera_mode"]["bit_depth"]
        .as_u64()
        .expect("the manifest records the camera mode")
        .min(16);
    let full_scale = ((1u64 << bits) - 1) as f32;
    let saturated =
        flat.data.iter().filter(|&&v| v >= full_scale).count() as f64 / flat.data.len() as f64;
    eprintln!("saturated in the flat frame: {:.3}%", 100.0 * saturated);
    assert!(
        saturated <= t.max_saturated_fraction,
        "{:.2}% of the flat frame is saturated: lower the exposure",
        100.0 * saturated
    );
    // The largest pitch's first phase against its own checker: the camera
    // sees the pattern the projector shows, not the one before.
    let p = *pitches.iter().max().unwrap();
    let i = frames
        .iter()
        .position(|f| f.pitch_px == p && f.kind == lamina_capture::FrameKind::Pattern)
        .unwrap();
    let plane = lamina_capture::read_plane(&cap.path_of(&frames[i].file)).unwrap();
    let pattern = lamina_solver::pattern::CheckerPattern {
        pitch_px: p,
        shift_px: frames[i].shift_px,
    };
    let mask = lamina_solver::Plane::from_fn(plane.width, plane.height, |x, y| {
        pattern.value(x as i64, y as i64)
    });
    let z = common::zncc(&mask.data, &plane.data);
    eprintln!("pitch {p} frame vs its checker: ZNCC {z:.3}");
    assert!(
        z > 0.3,
        "the pitch-{p} frame does not show its checker (ZNCC {z:.3})"
    );
}

#[test]
#[ignore = "needs a rig: LAMINA_HW_TOML=<device TOML> (see tests/hardware.example.toml)"]
fn hardware_devices_are_discovered() {
    let t = DeviceToml::from_env();
    let tmp = tempfile::tempdir().unwrap();
    check_devices_are_discovered(&t, &tmp.path().join("cache"));
}

#[test]
#[ignore = "needs a rig: LAMINA_HW_TOML=<device TOML> (see tests/hardware.example.toml)"]
fn hardware_short_capture_is_complete_and_sees_the_patterns() {
    let t = DeviceToml::from_env();
    let tmp = tempfile::tempdir().unwrap();
    check_short_capture(&t, &tmp.path().join("cache"), &tmp.path().join("data"));
}

#[test]
fn the_tier_passes_on_the_simulated_rig() {
    let tmp = tempfile::tempdir().unwrap();
    let config = tmp.path().join("lamina.toml");
    std::fs::write(&config, "[rig]\nmock = true\n").unwrap();
    let device = tmp.path().join("device.toml");
    std::fs::write(
        &device,
        "config = \"lamina.toml\"\npitches = [3, 20]\nexposure_us = 4000\n",
    )
    .unwrap();
    let t = DeviceToml::load(&device);
    assert_eq!(t.config, config);
    check_devices_are_discovered(&t, &tmp.path().join("cache"));
    check_short_capture(&t, &tmp.path().join("cache"), &tmp.path().join("data"));
}

#[test]
fn the_example_device_toml_parses() {
    let t = DeviceToml::load(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/hardware.example.toml"),
    );
    assert_eq!(t.pitches, [3, 8, 20]);
    assert!(!t.full);
}
