//! The daemon end to end with the aravis camera backend: `lamina serve` on
//! the simulated rig with `mock_camera = "aravis-fake"`, so every frame
//! travels the whole GigE Vision stack (GVCP triggers, GVSP packets,
//! Aravis's stream thread, the aravis driver's worker) from Aravis's fake
//! camera on 127.0.0.1, rendered from the mock scene under the pattern the
//! mock projector shows. Captures, slices with the same ZNCC bounds as the
//! mock-camera e2e test, and frames the fake drops.
//!
//! The fake listens on 127.0.0.1:3956, so the daemons here take turns.
#![cfg(feature = "aravis")]

use crate::common;

use std::collections::BTreeSet;
use std::path::Path;
use std::sync::{Mutex, MutexGuard};
use std::time::Instant;

use common::daemon::Served;
use lamina_solver::metrics::zncc;
use serde_json::Value;

static PORT: Mutex<()> = Mutex::new(());

fn turn() -> MutexGuard<'static, ()> {
    PORT.lock().unwrap_or_else(|p| p.into_inner())
}

/// `lamina serve` on the simulated rig with the aravis fake camera.
fn serve(tmp: &Path, name: &str, faults: &[&str]) -> Served {
    let config = tmp.join(format!("{name}.toml"));
    let faults: Vec<String> = faults.iter().map(|f| format!("\"{f}\"")).collect();
    std::fs::write(
        &config,
        format!(
            "[rig]\nmock = true\nmock_camera = \"aravis-fake\"\nmock_faults = [{}]\n",
            faults.join(", ")
        ),
    )
    .unwrap();
    Served::start(
        &tmp.join("cache"),
        &tmp.join(name),
        &["--config", config.to_str().unwrap()],
    )
}

fn manifest(dir: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("manifest.json")).unwrap()).unwrap()
}

/// The frame files under `dir/frames`, each decoded (so complete).
fn frame_files(dir: &Path) -> Vec<String> {
    let mut names = Vec::new();
    let Ok(entries) = std::fs::read_dir(dir.join("frames")) else {
        return names;
    };
    for e in entries {
        let p = e.unwrap().path();
        let name = p.file_name().unwrap().to_string_lossy().into_owned();
        if name.contains(".tmp") {
            continue;
        }
        let bytes = std::fs::read(&p).unwrap();
        lamina_capture::decode_plane(&p, &bytes)
            .unwrap_or_else(|e| panic!("{} is damaged: {e}", p.display()));
        names.push(name);
    }
    names.sort();
    names
}

/// Checks the manifest's 54 pattern frames: every (pitch, phase) once, each
/// file on disk, counters rising and consecutive within each pitch's stack.
/// Returns the counters.
fn check_frames(dir: &Path) -> Vec<u64> {
    let m = manifest(dir);
    let frames = m["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 54);
    let mut seen = BTreeSet::new();
    let files: BTreeSet<String> = frame_files(dir).into_iter().collect();
    for f in frames {
        let key = (f["pitch_px"].as_u64().unwrap(), f["shift_px"].to_string());
        assert!(seen.insert(key.clone()), "{key:?} twice");
        let file = f["file"].as_str().unwrap();
        let name = file.strip_prefix("frames/").unwrap();
        assert!(files.contains(name), "{file} missing on disk");
    }
    let ids: Vec<u64> = frames
        .iter()
        .map(|f| f["frame_id"].as_u64().unwrap())
        .collect();
    assert!(
        ids.windows(2).all(|w| w[1] > w[0]),
        "rising counters {ids:?}"
    );
    for stack in ids.chunks(3) {
        assert!(
            stack.windows(2).all(|w| w[1] == w[0] + 1),
            "a stack with a gap: {stack:?} in {ids:?}"
        );
    }
    ids
}

#[test]
fn a_full_capture_through_the_fake_gige_camera_recovers_the_scene() {
    let _turn = turn();
    let tmp = tempfile::tempdir().unwrap();
    let served = serve(tmp.path(), "data", &[]);
    // The rig's camera is the aravis one, and aravis discovery sees the
    // fake (held by this daemon, so listed, not probed).
    let devices = served.get_json("/api/v1/devices");
    let camera = devices["devices"]
        .as_array()
        .unwrap()
        .iter()
        .find(|d| d["role"] == "camera")
        .unwrap();
    assert_eq!(camera["backend"], "aravis", "{devices}");
    assert_eq!(camera["serial"], "LAMINA-SIM", "{devices}");
    let aravis = devices["discovered"]
        .as_array()
        .unwrap()
        .iter()
        .find(|d| d["backend"] == "aravis")
        .unwrap();
    assert!(
        aravis["devices"]
            .as_array()
            .unwrap()
            .iter()
            .any(|d| d["serial"] == "LAMINA-SIM"),
        "{aravis}"
    );
    let started = Instant::now();
    let id = served.start_capture(r#"{"label": "gige", "solve": {"depths": [5, 15]}}"#);
    let mut frames = Vec::new();
    let mut captured_after = None;
    served.follow(&id, |kind, v| {
        match kind {
            "frame" => frames.push(v["k"].as_u64().unwrap()),
            "state" if v["state"] == "solving" => captured_after = Some(started.elapsed()),
            _ => {}
        }
        true
    });
    eprintln!(
        "aravis-fake: 54 frames captured in {:?}, done in {:?}",
        captured_after.unwrap(),
        started.elapsed()
    );
    assert_eq!(frames, (1..=54).collect::<Vec<_>>());
    let status = served.get_json(&format!("/api/v1/captures/{id}"));
    assert_eq!(status["state"], "done", "{status}");
    assert_eq!(
        status["retakes"], 0,
        "a clean link needs no re-take: {status}"
    );

    // The same bounds as the mock-camera e2e test (tests/daemon.rs),
    // against the truth the capture recorded.
    let truth = served.truth(&id);
    let mut scores = Vec::new();
    for (i, (_, plane)) in truth.iter().enumerate() {
        let (code, bytes) = served.get(&format!("/api/v1/captures/{id}/slices/{i}.tiff"));
        assert_eq!(code, 200);
        let slice = lamina_capture::decode_plane(Path::new("s.tiff"), &bytes).unwrap();
        scores.push(zncc(plane, &slice));
    }
    eprintln!("aravis-fake: slice ZNCC {scores:?}");
    assert!(
        scores[0] >= common::TOP_SLICE_ZNCC && scores[1] >= common::BOTTOM_SLICE_ZNCC,
        "ZNCC {scores:?}"
    );

    // The frames came through GigE Vision as Mono16 (the mock camera's are
    // 12-bit), from the fake's counter.
    let dir = served.data_dir.join("captures").join(&id);
    let ids = check_frames(&dir);
    assert!(
        ids.windows(2).all(|w| w[1] == w[0] + 1),
        "consecutive counters {ids:?}"
    );
    let (_, bytes) = served.get(&format!("/api/v1/captures/{id}/frames/3/1"));
    let frame = lamina_capture::decode_plane(Path::new("f.tiff"), &bytes).unwrap();
    assert_eq!((frame.width, frame.height), (96, 96));
    assert!(frame.max() > 4095.0, "16-bit counts, max {}", frame.max());
    let m = manifest(&dir);
    assert!(
        m.to_string().contains("aravis"),
        "the manifest names the aravis camera"
    );
}

#[test]
fn a_frame_the_fake_drops_is_retaken_and_never_leaves_a_gap() {
    let _turn = turn();
    let tmp = tempfile::tempdir().unwrap();
    let served = serve(tmp.path(), "data", &["drop@20"]);
    let id = served.start_capture(r#"{"solve": {"skip": true}}"#);
    let s = served.wait(&id);
    assert_eq!(s["state"], "done", "{s}");
    assert_eq!(s["retakes"], 1, "{s}");
    let events = served.follow(&id, |_, _| true);
    let reasons: Vec<String> = events
        .iter()
        .filter(|(_, k, _)| k == "retake")
        .map(|(_, _, v)| v["reason"].as_str().unwrap().to_string())
        .collect();
    eprintln!("drop@20 re-take reasons: {reasons:?}");
    assert!(
        reasons.iter().any(|r| r.contains("timed out")),
        "{reasons:?}"
    );
    let dir = served.data_dir.join("captures").join(&id);
    let ids = check_frames(&dir);
    // Fake frame 20 (counting from the first one sent) never arrived, and no
    // saved frame claims its counter.
    let lost = ids[0] + 20;
    assert!(!ids.contains(&lost), "{lost} in {ids:?}");
    assert_eq!(frame_files(&dir).len(), 54);
}

#[test]
fn a_camera_that_keeps_dropping_fails_the_job_with_the_reason_and_no_manifest() {
    let _turn = turn();
    let tmp = tempfile::tempdir().unwrap();
    let served = serve(
        tmp.path(),
        "data",
        &["drop@5", "drop@6", "drop@7", "drop@8", "drop@9"],
    );
    let id = served.start_capture(r#"{"solve": {"skip": true}}"#);
    let s = served.wait(&id);
    assert_eq!(s["state"], "failed", "{s}");
    assert_eq!(s["error"]["error"], "too_many_retakes", "{s}");
    let message = s["error"]["message"].as_str().unwrap();
    assert!(message.contains("timed out"), "{message}");
    // The count reported is the re-takes made: as many as the error says.
    assert_eq!(s["retakes"], 3, "{s}");
    assert!(message.contains("gave up after 3 re-takes"), "{message}");
    eprintln!("five drops: {message}");
    let dir = served.data_dir.join("captures").join(&id);
    assert!(
        !dir.join("manifest.json").exists(),
        "a failed capture has no manifest"
    );
    // Whatever frames were written are whole stacks of complete files.
    let partial = served.data_dir.join("captures");
    let mut files = frame_files(&dir);
    if let Ok(entries) = std::fs::read_dir(partial.join(".partial")) {
        for e in entries {
            files.extend(frame_files(&e.unwrap().path()));
        }
    }
    assert_eq!(files.len() % 3, 0, "{files:?}");
    let health = served.get_json("/api/v1/healthz");
    assert_eq!(health["status"], "ok");
}
