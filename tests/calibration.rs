//! Calibration through the daemon over HTTP, on a misaligned mock rig whose
//! camera has another resolution than its projector: a capture is refused
//! until the rig is aligned (or the request overrides), `POST
//! /api/v1/calibrations` aligns it, captures record the calibration, the
//! artefact survives a restart, and a corrupt or mismatched one is rejected
//! with a clear error.

use crate::common;

use common::daemon::Served;
use serde_json::Value;

const SCENE: &str = r#"
[medium]
q = 0.9
sigma_per_px = 4.0
psf_radius_px = 8
[projector]
width = 96
height = 72
[[layer]]
image = "builtin:2"
depth_t = 5.0
[timing]
time_scale = 0.0
[alignment]
camera_width = 120
camera_height = 90
rotation_deg = 0.7
scale = 1.03
shift_px = [3.4, -2.1]
k1 = -0.05
fov_margin = 0.15
"#;

fn post(served: &Served, path: &str, body: &str) -> (u16, Value) {
    served.post_raw(path, body, Some(&served.token))
}

#[test]
fn align_capture_restart_and_reject_bad_artefacts() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let data = tmp.path().join("data");
    let scene = tmp.path().join("scene.toml");
    std::fs::write(&scene, SCENE).unwrap();
    let scene_arg = scene.to_str().unwrap();
    let capture = r#"{"pitches": [4, 8], "solve": {"skip": true}}"#;
    let served = Served::start(&cache, &data, &["--mock-scene", scene_arg]);

    // No alignment yet: refused with a clear JSON error.
    let list = served.get_json("/api/v1/calibrations");
    assert_eq!(list["alignment_required"], true, "{list}");
    assert_eq!(list["alignment_current"], false);
    let (code, err) = post(&served, "/api/v1/captures", capture);
    eprintln!("uncalibrated capture: {code} {err}");
    assert_eq!(code, 409);
    assert_eq!(err["error"], "calibration_required");
    assert!(
        err["message"]
            .as_str()
            .unwrap()
            .contains("lamina calibrate align")
    );
    // … unless the request overrides it explicitly.
    let (code, v) = post(
        &served,
        "/api/v1/captures",
        r#"{"pitches": [4, 8], "solve": {"skip": true}, "allow_uncalibrated": true}"#,
    );
    assert_eq!(code, 202, "{v}");
    let done = served.wait(v["id"].as_str().unwrap());
    assert_eq!(done["state"], "done", "{done}");

    // Align, then field.
    let (code, al) = post(&served, "/api/v1/calibrations", r#"{"kind": "align"}"#);
    assert_eq!(code, 201, "{al}");
    let align_id = al["id"].as_str().unwrap().to_string();
    let res = &al["alignment"]["residuals"];
    eprintln!("alignment {align_id}: residuals {res}");
    assert!(res["rms_px"].as_f64().unwrap() < 0.1, "{res}");
    assert_eq!(al["rig"]["camera"], serde_json::json!([120, 90]));
    assert_eq!(al["rig"]["projector"], serde_json::json!([96, 72]));
    assert_eq!(al["format"], "lamina.calibration/1");
    assert!(al["software"].as_str().unwrap().starts_with("lamina "));
    let (code, fl) = post(
        &served,
        "/api/v1/calibrations",
        r#"{"kind": "field", "frames": 4}"#,
    );
    assert_eq!(code, 201, "{fl}");
    let (code, dr) = post(&served, "/api/v1/calibrations", r#"{"kind": "drift"}"#);
    assert_eq!(code, 201, "{dr}");
    eprintln!("drift right after aligning: {}", dr["drift"]);
    assert_eq!(dr["drift"]["exceeded"], false);
    assert_eq!(dr["against"], align_id.as_str());

    // A capture now runs, on the projector grid, and records both.
    let (code, v) = post(&served, "/api/v1/captures", capture);
    assert_eq!(code, 202, "{v}");
    let id = v["id"].as_str().unwrap().to_string();
    let done = served.wait(&id);
    assert_eq!(done["state"], "done", "{done}");
    let manifest: Value = serde_json::from_slice(
        &std::fs::read(data.join("captures").join(&id).join("manifest.json")).unwrap(),
    )
    .unwrap();
    let text = manifest.to_string();
    assert!(text.contains(&align_id), "manifest names the alignment");
    assert!(
        text.contains(fl["id"].as_str().unwrap()),
        "manifest names the field"
    );
    assert!(text.contains("rms_px"), "manifest records the residuals");
    // The record is the camera's raw frames; the manifest names the
    // artefacts (by id and checksum) that put them on the grid.
    assert_eq!(manifest["format"], "lamina.capture/2");
    assert_eq!(
        manifest["camera"],
        serde_json::json!({"width": 120, "height": 90, "bit_depth": 12})
    );
    assert_eq!(manifest["calibration"]["align"]["id"], align_id.as_str());
    assert_eq!(
        manifest["calibration"]["align"]["files"][0]["sha256"],
        al["files"][0]["sha256"]
    );
    assert_eq!(manifest["calibration"]["field"]["id"], fl["id"]);
    let (code, frame) = served.get(&format!("/api/v1/captures/{id}/frames/4/0"));
    assert_eq!(code, 200);
    let img = lamina_capture::decode_plane(std::path::Path::new("frame.tiff"), &frame)
        .expect("a TIFF frame");
    assert_eq!(
        (img.width, img.height),
        (120, 90),
        "frames are stored as the camera gave them"
    );
    drop(served);

    // Restart: the artefacts are still there and current.
    let served = Served::start(&cache, &data, &["--mock-scene", scene_arg]);
    let list = served.get_json("/api/v1/calibrations");
    assert_eq!(list["alignment_current"], true, "{list}");
    let current: Vec<&str> = list["calibrations"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|c| c["current"] == true)
        .map(|c| c["id"].as_str().unwrap())
        .collect();
    assert!(current.contains(&align_id.as_str()), "{list}");
    let (code, v) = post(&served, "/api/v1/captures", capture);
    assert_eq!(code, 202, "{v}");
    drop(served);

    // Corrupt the map, and make the field claim another camera.
    let root = data.join("calibrations");
    let map = root.join(&align_id).join("map.bin");
    let mut bytes = std::fs::read(&map).unwrap();
    bytes[100] ^= 0xff;
    std::fs::write(&map, bytes).unwrap();
    let field_json = root
        .join(fl["id"].as_str().unwrap())
        .join("calibration.json");
    let mut f: Value = serde_json::from_slice(&std::fs::read(&field_json).unwrap()).unwrap();
    f["rig"]["camera"] = serde_json::json!([1280, 1024]);
    std::fs::write(&field_json, serde_json::to_vec(&f).unwrap()).unwrap();
    let served = Served::start(&cache, &data, &["--mock-scene", scene_arg]);
    let list = served.get_json("/api/v1/calibrations");
    eprintln!("after damage: {list}");
    assert_eq!(list["alignment_current"], false, "{list}");
    let errors: Vec<&Value> = list["calibrations"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|c| c["usable"] == false)
        .collect();
    let codes: Vec<&str> = errors
        .iter()
        .map(|c| c["error"]["error"].as_str().unwrap())
        .collect();
    assert!(codes.contains(&"calibration_corrupt"), "{codes:?}");
    assert!(codes.contains(&"calibration_mismatch"), "{codes:?}");
    assert!(
        errors.iter().any(|c| c["error"]["message"]
            .as_str()
            .unwrap()
            .contains("1280x1024")),
        "the mismatch says what differs"
    );
    let (code, err) = post(&served, "/api/v1/captures", capture);
    assert_eq!(
        (code, err["error"].as_str()),
        (409, Some("calibration_required"))
    );
}

/// The misaligned rig of [`SCENE`] with a second layer and a camera with a
/// dark offset and its non-uniformity.
fn two_layer_scene_with_dark_offset() -> String {
    format!(
        "{SCENE}[[layer]]\nimage = \"builtin:5\"\ndepth_t = 15.0\n\
         [camera]\ndark_e = 400.0\ndsnu_e = 40.0\nprnu = 0.01\n"
    )
}

/// One solve path: a capture the daemon took on a misaligned rig (alignment
/// and field applied, a dark frame taken) and solved, then `lamina solve` on
/// a copy of its directory: bit-identical slices and the same depths as the
/// daemon's `results/`, for `--method model` and `--method hfi`. Without the
/// dark frame applied offline as the daemon applies it, the slices differ.
#[test]
fn lamina_solve_of_a_stored_capture_gives_the_daemons_slices_bit_for_bit() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let data = tmp.path().join("data");
    let scene = tmp.path().join("scene.toml");
    std::fs::write(&scene, two_layer_scene_with_dark_offset()).unwrap();
    let served = Served::start(&cache, &data, &["--mock-scene", scene.to_str().unwrap()]);
    let (code, al) = post(&served, "/api/v1/calibrations", r#"{"kind": "align"}"#);
    assert_eq!(code, 201, "{al}");
    let (code, fl) = post(
        &served,
        "/api/v1/calibrations",
        r#"{"kind": "field", "frames": 4}"#,
    );
    assert_eq!(code, 201, "{fl}");

    for method in ["model", "hfi"] {
        let body = format!(
            r#"{{"dark_frame": true, "solve": {{"depths": [5, 15], "method": "{method}"}}}}"#
        );
        let (code, v) = post(&served, "/api/v1/captures", &body);
        assert_eq!(code, 202, "{v}");
        let id = v["id"].as_str().unwrap().to_string();
        let done = served.wait(&id);
        assert_eq!(done["state"], "done", "{done}");
        let daemon_dir = data.join("captures").join(&id);
        let manifest = common::read_json(&daemon_dir.join("manifest.json"));
        let kinds: Vec<&str> = manifest["frames"]
            .as_array()
            .unwrap()
            .iter()
            .map(|f| f["kind"].as_str().unwrap_or("pattern"))
            .collect();
        assert_eq!(
            kinds.iter().filter(|k| **k == "dark").count(),
            1,
            "{kinds:?}"
        );
        let dark = common::read_image(
            &daemon_dir.join(
                manifest["frames"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .find(|f| f["kind"] == "dark")
                    .unwrap()["file"]
                    .as_str()
                    .unwrap(),
            ),
        );
        let mean_dark = dark.2.iter().map(|&v| f64::from(v)).sum::<f64>() / dark.2.len() as f64;
        // The field calibration removes most of the camera's offset; what is
        // left (and the scene's ambient) is in the dark frame, and a solve
        // that did not subtract it would see other frames.
        assert!(
            mean_dark > 1.0,
            "the dark frame holds a residual offset: {mean_dark}"
        );

        let copy = tmp.path().join(format!("copy-{method}"));
        common::copy_dir(&daemon_dir, &copy);
        std::fs::remove_dir_all(copy.join("results")).unwrap();
        // A copy away from the data directory finds no calibrations by
        // itself: refused, naming the artefact it needs.
        let out = common::run(
            &cache,
            &["solve", copy.to_str().unwrap(), "--depths", "5,15"],
        );
        common::assert_error(
            &out,
            "solve without its calibrations",
            &[
                "which is not in",
                manifest["calibration"]["align"]["id"].as_str().unwrap(),
                "--calibrations",
            ],
        );
        let calibrations = data.join("calibrations");
        common::solve(
            &cache,
            &copy,
            &[
                "--depths",
                "5,15",
                "--method",
                method,
                "--calibrations",
                calibrations.to_str().unwrap(),
            ],
        );
        let daemon_summary = common::read_json(&daemon_dir.join("results/summary.json"));
        let offline_summary = common::read_json(&copy.join("results/summary.json"));
        assert_eq!(
            daemon_summary["depths"], offline_summary["depths"],
            "{method}: depths"
        );
        for i in 0..2 {
            let name = format!("results/slice_{i}.tiff");
            let daemon_bytes = std::fs::read(daemon_dir.join(&name)).unwrap();
            let offline_bytes = std::fs::read(copy.join(&name)).unwrap();
            assert!(
                daemon_bytes == offline_bytes,
                "{method}: {name} differs between the daemon and lamina solve"
            );
        }
        eprintln!(
            "{method}: lamina solve reproduced the daemon's slices bit for bit (depths {})",
            offline_summary["depths"]
        );
    }
}

/// Raw frames are the record: every frame a capture stores (pattern and
/// dark frames, on a misaligned rig with alignment and field current) holds
/// exactly the samples the simulated camera delivered for that frame id.
#[test]
fn stored_frames_are_what_the_camera_emitted_sample_for_sample() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let data = tmp.path().join("data");
    let tap = tmp.path().join("tap");
    let scene = tmp.path().join("scene.toml");
    std::fs::write(&scene, two_layer_scene_with_dark_offset()).unwrap();
    let served = Served::start(
        &cache,
        &data,
        &[
            "--mock-scene",
            scene.to_str().unwrap(),
            "--mock-tap",
            tap.to_str().unwrap(),
        ],
    );
    let (code, al) = post(&served, "/api/v1/calibrations", r#"{"kind": "align"}"#);
    assert_eq!(code, 201, "{al}");
    let (code, fl) = post(
        &served,
        "/api/v1/calibrations",
        r#"{"kind": "field", "frames": 2}"#,
    );
    assert_eq!(code, 201, "{fl}");
    let (code, v) = post(
        &served,
        "/api/v1/captures",
        r#"{"pitches": [4, 8, 12], "dark_frame": true, "solve": {"skip": true}}"#,
    );
    assert_eq!(code, 202, "{v}");
    let id = v["id"].as_str().unwrap().to_string();
    let done = served.wait(&id);
    assert_eq!(done["state"], "done", "{done}");
    let dir = data.join("captures").join(&id);
    let manifest = common::read_json(&dir.join("manifest.json"));
    let frames = manifest["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 3 * 3 + 1, "{manifest}");
    for f in frames {
        let frame_id = f["frame_id"].as_u64().unwrap();
        let emitted = std::fs::read(tap.join(format!("frame-{frame_id}.u16")))
            .unwrap_or_else(|e| panic!("the camera never emitted frame {frame_id}: {e}"));
        let emitted: Vec<u16> = emitted
            .chunks_exact(2)
            .map(|b| u16::from_le_bytes([b[0], b[1]]))
            .collect();
        let (w, h, stored) = common::read_image(&dir.join(f["file"].as_str().unwrap()));
        assert_eq!((w, h), (120, 90), "{f}");
        assert_eq!(stored.len(), emitted.len());
        let differing = stored
            .iter()
            .zip(&emitted)
            .filter(|(s, e)| **s != f32::from(**e))
            .count();
        assert_eq!(
            differing, 0,
            "{}: {differing} samples differ from the camera's",
            f["file"]
        );
    }
    eprintln!(
        "{} stored frames equal the camera's, sample for sample",
        frames.len()
    );
}

/// [`SCENE`] in real time: each frame takes its exposure and readout.
fn real_time_scene() -> String {
    SCENE.replace("time_scale = 0.0", "time_scale = 1.0")
}

/// One rig thread: a calibration is a job on it like a capture. It is
/// listed by `GET /jobs` (not by `GET /captures`), streams its frames as
/// events, and a cancel ends it `cancelled` within a second of the current
/// frame, with the rig free for the next job.
#[test]
fn a_calibration_is_a_job_of_the_rig_thread_and_cancels_within_a_second() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let data = tmp.path().join("data");
    let scene = tmp.path().join("scene.toml");
    std::fs::write(&scene, real_time_scene()).unwrap();
    let served = Served::start(&cache, &data, &["--mock-scene", scene.to_str().unwrap()]);
    let (code, job) = post(
        &served,
        "/api/v1/calibrations?wait=false",
        r#"{"kind": "align"}"#,
    );
    assert_eq!(code, 202, "{job}");
    assert_eq!(job["kind"], "calibration", "{job}");
    let id = job["id"].as_str().unwrap().to_string();
    let mut frames = 0;
    served.follow_job(&id, |kind, v| {
        if kind == "calibration_frame" {
            frames += 1;
            assert!(v["pattern"].is_string(), "{v}");
        }
        frames < 3
    });
    let jobs = served.get_json("/api/v1/jobs?kind=calibration");
    assert_eq!(jobs["total"], 1, "{jobs}");
    assert_eq!(jobs["jobs"][0]["id"], id.as_str());
    assert_eq!(jobs["jobs"][0]["state"], "running");
    let captures = served.get_json("/api/v1/captures");
    assert_eq!(
        captures["total"], 0,
        "a calibration is not a capture: {captures}"
    );
    let (code, _) = served.get(&format!("/api/v1/captures/{id}"));
    assert_eq!(code, 404);

    let asked = std::time::Instant::now();
    let (code, v) = post(&served, &format!("/api/v1/jobs/{id}/cancel"), "");
    assert_eq!(code, 202, "{v}");
    served.follow_job(&id, |_, _| true);
    let took = asked.elapsed();
    let job = served.get_json(&format!("/api/v1/jobs/{id}"));
    eprintln!(
        "cancel during align: {took:?} after {} of the patterns",
        job["progress"]["frames_done"]
    );
    assert_eq!(job["state"], "cancelled", "{job}");
    assert!(
        took < std::time::Duration::from_secs(1),
        "cancel took {took:?}"
    );
    // Nothing was stored and the rig is free: the next job runs.
    assert!(
        !data.join("calibrations").exists()
            || std::fs::read_dir(data.join("calibrations"))
                .unwrap()
                .count()
                == 0,
        "a cancelled calibration leaves no artefact"
    );
    let (code, fl) = post(
        &served,
        "/api/v1/calibrations",
        r#"{"kind": "field", "frames": 2}"#,
    );
    assert_eq!(code, 201, "{fl}");
    assert!(fl["job"].is_string(), "{fl}");
    let job = served.get_json(&format!("/api/v1/jobs/{}", fl["job"].as_str().unwrap()));
    assert_eq!(job["state"], "done");
    assert_eq!(job["result"]["id"], fl["id"], "{job}");
}

/// SIGTERM during a calibration: the daemon exits within 2 s, and the job
/// is `interrupted` after the restart.
#[test]
fn sigterm_during_a_calibration_exits_within_two_seconds() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let data = tmp.path().join("data");
    let scene = tmp.path().join("scene.toml");
    std::fs::write(&scene, real_time_scene()).unwrap();
    let args = ["--mock-scene", scene.to_str().unwrap()];
    let mut served = Served::start(&cache, &data, &args);
    let (code, job) = post(
        &served,
        "/api/v1/calibrations?wait=false",
        r#"{"kind": "align"}"#,
    );
    assert_eq!(code, 202, "{job}");
    let id = job["id"].as_str().unwrap().to_string();
    served.follow_job(&id, |kind, v| {
        !(kind == "calibration_frame" && v["k"].as_u64() >= Some(2))
    });
    let asked = std::time::Instant::now();
    let killed = std::process::Command::new("kill")
        .args(["-TERM", &served.child.id().to_string()])
        .status()
        .unwrap();
    assert!(killed.success());
    let exit = served.child.wait().unwrap();
    let took = asked.elapsed();
    eprintln!("SIGTERM during align: exited {exit} after {took:?}");
    assert!(exit.success(), "daemon exited {exit}: {}", served.stderr());
    assert!(
        took < std::time::Duration::from_secs(2),
        "exit took {took:?}"
    );
    drop(served);
    let served = Served::start(&cache, &data, &args);
    let job = served.get_json(&format!("/api/v1/jobs/{id}"));
    assert_eq!(job["state"], "interrupted", "{job}");
}

/// Calibration frames are verified like capture frames: a frame the camera
/// drops during `align` is re-taken (one re-take on the job, a `retake`
/// event naming the lost frame), never decoded, and the alignment is as
/// good as on a clean run.
#[test]
fn a_frame_dropped_during_align_is_retaken_not_decoded() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let data = tmp.path().join("data");
    let scene = tmp.path().join("scene.toml");
    std::fs::write(&scene, SCENE).unwrap();
    let served = Served::start(
        &cache,
        &data,
        &[
            "--mock-scene",
            scene.to_str().unwrap(),
            "--mock-fault",
            "drop@7",
        ],
    );
    let (code, al) = post(&served, "/api/v1/calibrations", r#"{"kind": "align"}"#);
    assert_eq!(code, 201, "{al}");
    let id = al["job"].as_str().unwrap().to_string();
    let job = served.get_json(&format!("/api/v1/jobs/{id}"));
    eprintln!("align with a dropped frame: {job}");
    assert_eq!(job["retakes"], 1, "{job}");
    let events = served.follow_job(&id, |_, _| true);
    let retakes: Vec<&Value> = events
        .iter()
        .filter(|(_, k, _)| k == "retake")
        .map(|(_, _, v)| v)
        .collect();
    assert_eq!(retakes.len(), 1, "{events:?}");
    let rms = al["alignment"]["residuals"]["rms_px"].as_f64().unwrap();
    eprintln!("residual RMS after the re-take: {rms} px");
    assert!(rms < 0.1, "{al}");
}
