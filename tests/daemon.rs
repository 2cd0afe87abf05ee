//! The daemon end to end over HTTP on loopback, on the simulated rig:
//! capture → SSE → slices with ZNCC against the scene's ground truth, crash
//! and restart, two captures at once, injected faults, bad input.

use crate::common;

use std::path::Path;

use common::daemon::Served;
use lamina_solver::metrics::zncc;
use serde_json::Value;

fn decode_tiff(bytes: &[u8]) -> lamina_solver::Plane {
    lamina_capture::decode_plane(Path::new("slice.tiff"), bytes).expect("a valid TIFF slice")
}

/// Every file under `dir` that is not a temporary file must be complete:
/// images decode, JSON parses. Returns how many were checked.
fn check_every_file(dir: &Path) -> usize {
    let mut n = 0;
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            let name = p.file_name().unwrap().to_string_lossy().into_owned();
            if p.is_dir() {
                stack.push(p);
                continue;
            }
            if name.contains(".tmp") || name.starts_with("lamina.db") || name == "lock" {
                continue;
            }
            let bytes = std::fs::read(&p).unwrap();
            match p.extension().and_then(|x| x.to_str()) {
                Some("tiff") | Some("png") => {
                    lamina_capture::decode_plane(&p, &bytes)
                        .unwrap_or_else(|e| panic!("{} is damaged: {e}", p.display()));
                }
                Some("json") => {
                    serde_json::from_slice::<Value>(&bytes)
                        .unwrap_or_else(|e| panic!("{} is damaged: {e}", p.display()));
                }
                _ => {}
            }
            n += 1;
        }
    }
    n
}

#[test]
fn capture_over_http_recovers_the_scene_like_lamina_solve() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let served = Served::start(&cache, &tmp.path().join("data"), &[]);
    let id = served.start_capture(r#"{"label": "e2e", "solve": {"depths": [5, 15]}}"#);
    let mut frames = Vec::new();
    let mut states = Vec::new();
    served.follow(&id, |kind, v| {
        match kind {
            "frame" => frames.push(v["k"].as_u64().unwrap()),
            "state" => states.push(v["state"].as_str().unwrap().to_string()),
            _ => {}
        }
        true
    });
    assert_eq!(
        frames,
        (1..=54).collect::<Vec<_>>(),
        "frame events 1..54 in order"
    );
    assert_eq!(states, ["queued", "running", "solving", "done"]);
    let status = served.get_json(&format!("/api/v1/captures/{id}"));
    assert_eq!(status["state"], "done", "{status}");
    assert_eq!(status["progress"]["frames_done"], 54);
    assert_eq!(
        status["retakes"], 0,
        "a clean rig needs no re-take: {status}"
    );

    // Slices over HTTP against the scene's ground truth.
    let truth = served.truth(&id);
    let mut scores = Vec::new();
    for (i, (t, plane)) in truth.iter().enumerate() {
        let (code, bytes) = served.get(&format!("/api/v1/captures/{id}/slices/{i}.tiff"));
        assert_eq!(code, 200);
        let slice = decode_tiff(&bytes);
        let z = zncc(plane, &slice);
        eprintln!("HTTP slice {i} (T = {t}): ZNCC {z:.4}");
        scores.push(z);
        let (code, png) = served.get(&format!("/api/v1/captures/{id}/slices/{i}.png"));
        assert_eq!(code, 200);
        assert_eq!(&png[1..4], b"PNG");
    }
    // The bounds on the simulated painting's natural texture (the solver
    // issue's 0.95 top bound was set on procedural textures; the painting's
    // window measures 0.949 / 0.826 here, which issue 19 is about).
    assert!(
        scores[0] >= common::TOP_SLICE_ZNCC && scores[1] >= common::BOTTOM_SLICE_ZNCC,
        "ZNCC {scores:?}"
    );

    // `lamina solve` on the stored capture gives the same slices.
    let dir = served.data_dir.join("captures").join(&id);
    let out = tmp.path().join("offline");
    common::run_ok(
        &cache,
        &[
            "solve",
            dir.to_str().unwrap(),
            "--depths",
            "5,15",
            "--out",
            out.to_str().unwrap(),
            "-q",
        ],
    );
    for (i, (_, plane)) in truth.iter().enumerate() {
        let offline = lamina_capture::read_plane(&out.join(format!("slice_{i}.tiff"))).unwrap();
        let z = zncc(plane, &offline);
        // The solve is deterministic: the same frames give the same slices.
        assert!(
            (z - scores[i]).abs() < 1e-9,
            "slice {i}: HTTP {} vs solve {z}",
            scores[i]
        );
    }
    // Raw frames: 16-bit TIFFs, and the manifest records the acquisition.
    let (code, bytes) = served.get(&format!("/api/v1/captures/{id}/frames/3/1"));
    assert_eq!(code, 200);
    let frame = lamina_capture::decode_plane(Path::new("f.tiff"), &bytes).unwrap();
    assert_eq!((frame.width, frame.height), (96, 96));
    assert!(
        frame.max() > 100.0 && frame.max() <= 4095.0,
        "12-bit counts"
    );
    // Files are served with ranges, conditional requests and HEAD.
    let url = format!("{}/api/v1/captures/{id}/frames/3/1", served.base);
    let part = served
        .http
        .get(&url)
        .header("Range", "bytes=0-3")
        .send()
        .unwrap();
    assert_eq!(part.status(), 206);
    assert_eq!(part.bytes().unwrap().as_ref(), &bytes[..4]);
    let head = served.http.head(&url).send().unwrap();
    assert_eq!(head.status(), 200);
    assert_eq!(
        head.headers()["content-length"],
        bytes.len().to_string().as_str()
    );
    let modified = head.headers()["last-modified"].clone();
    let unchanged = served
        .http
        .get(&url)
        .header("If-Modified-Since", modified)
        .send()
        .unwrap();
    assert_eq!(unchanged.status(), 304);
    // Entity tags: a strong ETag, If-None-Match (which overrides
    // If-Modified-Since) and If-Range with a tag.
    let etag = head.headers()["etag"].to_str().unwrap().to_string();
    assert!(etag.starts_with('"') && etag.ends_with('"'), "{etag}");
    let get_with = |pairs: &[(&str, &str)]| {
        let mut request = served.http.get(&url);
        for (name, value) in pairs {
            request = request.header(*name, *value);
        }
        request.send().unwrap()
    };
    let tagged = get_with(&[("If-None-Match", &format!("\"other\", W/{etag}"))]);
    assert_eq!(tagged.status(), 304);
    assert_eq!(tagged.headers()["etag"], etag.as_str());
    assert!(tagged.headers().contains_key("last-modified"));
    assert!(tagged.bytes().unwrap().is_empty());
    let modified = head.headers()["last-modified"].to_str().unwrap();
    let stale = get_with(&[
        ("If-None-Match", "\"other\""),
        ("If-Modified-Since", modified),
    ]);
    assert_eq!(stale.status(), 200, "If-None-Match decides");
    assert_eq!(stale.bytes().unwrap().as_ref(), &bytes[..]);
    let same = get_with(&[("Range", "bytes=0-3"), ("If-Range", &etag)]);
    assert_eq!(same.status(), 206);
    assert_eq!(same.bytes().unwrap().as_ref(), &bytes[..4]);
    let changed = get_with(&[("Range", "bytes=0-3"), ("If-Range", "\"old\"")]);
    assert_eq!(
        changed.status(),
        200,
        "a stale If-Range tag sends the whole file"
    );
    assert_eq!(changed.bytes().unwrap().as_ref(), &bytes[..]);
    let manifest: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("manifest.json")).unwrap()).unwrap();
    let ids: Vec<u64> = manifest["frames"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f["frame_id"].as_u64().unwrap())
        .collect();
    assert!(
        ids.windows(2).all(|w| w[1] == w[0] + 1),
        "consecutive counters {ids:?}"
    );
    assert_eq!(manifest["metadata"]["rig"]["kind"], "mock");
    assert!(check_every_file(&served.data_dir) > 54);
}

#[test]
fn sigkill_mid_capture_leaves_an_interrupted_job_and_intact_files() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let data = tmp.path().join("data");
    let mut served = Served::start(&cache, &data, &[]);
    let body = r#"{"solve": {"skip": true}}"#;
    let id = served.start_capture(body);
    // Kill the daemon the moment frame 20 is reported.
    served.follow(&id, |kind, v| {
        !(kind == "frame" && v["k"].as_u64() >= Some(20))
    });
    served.child.kill().unwrap();
    served.child.wait().unwrap();
    drop(served);

    let served = Served::start(&cache, &data, &[]);
    let status = served.get_json(&format!("/api/v1/captures/{id}"));
    assert_eq!(status["state"], "interrupted", "{status}");
    assert_eq!(status["error"]["error"], "interrupted");
    let checked = check_every_file(&data);
    // Frames are written stack by stack (3 at a time) once verified: at
    // frame 20, the first 18 are on disk.
    assert!(checked >= 18, "only {checked} files checked");
    // The partial attempt never looks complete.
    assert!(
        !data
            .join("captures")
            .join(&id)
            .join("manifest.json")
            .exists()
    );

    // The same capture again succeeds.
    let again = served.start_capture(body);
    let s = served.wait(&again);
    assert_eq!(s["state"], "done", "{s}");
    let dir = data.join("captures").join(&again);
    let manifest: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["frames"].as_array().unwrap().len(), 54);
    check_every_file(&data);
}

#[test]
fn two_captures_at_once_run_one_after_the_other() {
    let tmp = tempfile::tempdir().unwrap();
    let served = Served::start(&tmp.path().join("cache"), &tmp.path().join("data"), &[]);
    let body = r#"{"pitches": [3, 4, 5, 6], "solve": {"skip": true}}"#;
    let (a, b) = std::thread::scope(|s| {
        let ha = s.spawn(|| served.start_capture(body));
        let hb = s.spawn(|| served.start_capture(body));
        (ha.join().unwrap(), hb.join().unwrap())
    });
    let sa = served.wait(&a);
    let sb = served.wait(&b);
    assert_eq!(
        (sa["state"].as_str(), sb["state"].as_str()),
        (Some("done"), Some("done"))
    );
    let span = |id: &str| {
        let m: Value = serde_json::from_str(
            &std::fs::read_to_string(
                served
                    .data_dir
                    .join("captures")
                    .join(id)
                    .join("manifest.json"),
            )
            .unwrap(),
        )
        .unwrap();
        let ts: Vec<u64> = m["frames"]
            .as_array()
            .unwrap()
            .iter()
            .map(|f| f["timestamp_ns"].as_u64().unwrap())
            .collect();
        (*ts.iter().min().unwrap(), *ts.iter().max().unwrap())
    };
    let (a0, a1) = span(&a);
    let (b0, b1) = span(&b);
    assert!(
        a1 < b0 || b1 < a0,
        "interleaved: A {a0}..{a1}, B {b0}..{b1}"
    );
}

/// A frame of a uniform pattern delivered for a checker, which the lag
/// check cannot see (there is no other checker before it), is caught by its
/// brightness and re-taken: the black first frame of a capture (`stale@0`:
/// the blanked projector), and the flat delivered for the first checker
/// (`stale@1` after a flat frame). The slices are a clean capture's.
#[test]
fn a_black_first_frame_or_a_flat_for_a_checker_is_re_taken() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let slices = |served: &Served, id: &str| -> Vec<f64> {
        let truth = served.truth(id);
        (0..truth.len())
            .map(|i| {
                let (code, bytes) = served.get(&format!("/api/v1/captures/{id}/slices/{i}.tiff"));
                assert_eq!(code, 200);
                zncc(&truth[i].1, &decode_tiff(&bytes))
            })
            .collect()
    };
    let clean = Served::start(&cache, &tmp.path().join("clean"), &[]);
    let id = clean.start_capture(r#"{"flat_frame": true, "solve": {"depths": [5, 15]}}"#);
    assert_eq!(clean.wait(&id)["state"], "done");
    let clean_zncc = slices(&clean, &id);
    drop(clean);
    for (fault, body) in [
        ("stale@0", r#"{"solve": {"depths": [5, 15]}}"#),
        (
            "stale@1",
            r#"{"flat_frame": true, "solve": {"depths": [5, 15]}}"#,
        ),
    ] {
        let served = Served::start(&cache, &tmp.path().join(fault), &["--mock-fault", fault]);
        let id = served.start_capture(body);
        let s = served.wait(&id);
        assert_eq!(s["state"], "done", "{fault}: {s}");
        assert_eq!(s["retakes"], 1, "{fault}: {s}");
        let events = served.follow(&id, |_, _| true);
        let reasons: Vec<&str> = events
            .iter()
            .filter(|(_, k, _)| k == "retake")
            .map(|(_, _, v)| v["reason"].as_str().unwrap())
            .collect();
        assert!(
            reasons.len() == 1 && reasons[0].contains("brightness"),
            "{fault}: {reasons:?}"
        );
        // The stored first pattern frame shows its checker: about half
        // as bright as the flat (or, without one, not black).
        let dir = served.data_dir.join("captures").join(&id);
        let manifest = common::read_json(&dir.join("manifest.json"));
        let frames = manifest["frames"].as_array().unwrap();
        let mean = |entry: &Value| {
            let (_, _, px) = common::read_image(&dir.join(entry["file"].as_str().unwrap()));
            px.iter().map(|&v| f64::from(v)).sum::<f64>() / px.len() as f64
        };
        let first_checker = frames
            .iter()
            .find(|f| f.get("kind").is_none_or(|k| k == "pattern"))
            .unwrap();
        let flat = frames.iter().find(|f| f["kind"] == "flat");
        let m = mean(first_checker);
        match flat {
            Some(flat) => {
                let ratio = m / mean(flat);
                assert!((0.3..0.7).contains(&ratio), "{fault}: checker/flat {ratio}");
            }
            None => assert!(m > 100.0, "{fault}: first checker frame mean {m} ADU"),
        }
        let z = slices(&served, &id);
        for (k, (z, c)) in z.iter().zip(&clean_zncc).enumerate() {
            eprintln!("{fault}: slice {k} ZNCC {z:.4} (clean {c:.4})");
            assert!(
                *z >= c - 0.01,
                "{fault}: slice {k} ZNCC {z} against {c} clean"
            );
        }
    }
}

/// Cancel raced 200 times against a short capture, from before the rig
/// thread takes it to after its last frame: what the cancel answered, the
/// job's final state and the files on disk always agree (a job reported
/// `cancelled` never goes on to write its manifest).
#[test]
fn cancel_raced_against_the_capture_always_agrees_with_the_files() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let served = Served::start(&cache, &tmp.path().join("data"), &[]);
    let token = served.token.clone();
    // Three frames of 10 ms + 5 ms readout: the cancel lands before, during
    // and after them as the delay grows.
    let body = r#"{"pitches": [3], "solve": {"skip": true}}"#;
    let mut seen = std::collections::BTreeMap::new();
    for i in 0..200u64 {
        let id = served.start_capture(body);
        std::thread::sleep(std::time::Duration::from_micros((i * 397) % 90_000));
        let (answer, v) =
            served.post_raw(&format!("/api/v1/captures/{id}/cancel"), "", Some(&token));
        let s = served.wait(&id);
        let state = s["state"].as_str().unwrap().to_string();
        let manifest = served
            .data_dir
            .join("captures")
            .join(&id)
            .join("manifest.json")
            .exists();
        match (answer, state.as_str()) {
            (200, "cancelled") | (202, "cancelled") => {
                assert!(!manifest, "{id}: cancelled but its manifest was written")
            }
            (202, "done") | (409, "done") => assert!(manifest, "{id}: done without a manifest"),
            other => panic!("{id}: cancel answered {other:?}: {v} / {s}"),
        }
        *seen.entry((answer, state)).or_insert(0) += 1;
    }
    eprintln!("cancel race outcomes: {seen:?}");
    // The race was run: some cancels came first, some came too late.
    assert!(seen.keys().any(|(_, s)| s == "cancelled"), "{seen:?}");
}

/// The roles of the rig's devices in a `GET /api/v1/devices` answer.
/// Sends SIGTERM to process `pid`.
fn sigterm(pid: &str) {
    let sent = std::process::Command::new("kill")
        .args(["-TERM", pid])
        .status()
        .unwrap();
    assert!(sent.success(), "kill -TERM {pid}");
}

fn device_roles(devices: &Value) -> Vec<&str> {
    devices["devices"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| d["role"].as_str().unwrap())
        .collect()
}

#[test]
fn injected_faults_end_in_a_retake_or_a_clear_failure() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    // Recoverable faults: each costs one re-take and the slices are still right.
    let served = Served::start(
        &cache,
        &tmp.path().join("data1"),
        &[
            "--mock-fault",
            "stale@10",
            "--mock-fault",
            "drop@20",
            "--mock-fault",
            "ignore-trigger@30",
        ],
    );
    let id = served.start_capture(r#"{"solve": {"depths": [5, 15]}}"#);
    let s = served.wait(&id);
    assert_eq!(s["state"], "done", "{s}");
    let events = served.follow(&id, |_, _| true);
    let reasons: Vec<String> = events
        .iter()
        .filter(|(_, k, _)| k == "retake")
        .map(|(_, _, v)| v["reason"].as_str().unwrap().to_string())
        .collect();
    assert!(
        reasons.iter().any(|r| r.contains("one-frame lag")),
        "{reasons:?}"
    );
    assert!(
        reasons.iter().any(|r| r.contains("timed out")),
        "{reasons:?}"
    );
    let truth = served.truth(&id);
    let (_, bytes) = served.get(&format!("/api/v1/captures/{id}/slices/0.tiff"));
    let z = zncc(&truth[0].1, &decode_tiff(&bytes));
    assert!(
        z >= common::TOP_SLICE_ZNCC,
        "top slice after re-takes: ZNCC {z}"
    );
    drop(served);

    // A disconnect cannot be re-taken: the job fails with the device's code
    // and help, and the daemon keeps serving.
    let served = Served::start(
        &cache,
        &tmp.path().join("data2"),
        &["--mock-fault", "disconnect@5"],
    );
    let id = served.start_capture(r#"{"solve": {"skip": true}}"#);
    let s = served.wait(&id);
    assert_eq!(s["state"], "failed", "{s}");
    assert_eq!(s["error"]["error"], "device_disconnected", "{s}");
    assert!(
        s["error"]["message"]
            .as_str()
            .unwrap()
            .contains("reconnect"),
        "{s}"
    );
    let health = served.get_json("/api/v1/healthz");
    assert_eq!(health["status"], "ok");
}

#[test]
fn bad_input_gets_a_json_4xx_and_writes_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let served = Served::start(&tmp.path().join("cache"), &tmp.path().join("data"), &[]);
    let token = served.token.clone();
    let cases: Vec<(&str, String, Option<&str>, u16)> = vec![
        ("invalid JSON", "{".into(), Some(&token), 400),
        (
            "unknown field",
            r#"{"pitchez": [3]}"#.into(),
            Some(&token),
            422,
        ),
        ("pitch 0", r#"{"pitches": [0]}"#.into(), Some(&token), 422),
        ("pitch 1", r#"{"pitches": [1]}"#.into(), Some(&token), 422),
        (
            "pitch 100000",
            r#"{"pitches": [100000]}"#.into(),
            Some(&token),
            422,
        ),
        ("one phase", r#"{"phases": 1}"#.into(), Some(&token), 422),
        (
            "negative exposure",
            r#"{"exposure_us": -10}"#.into(),
            Some(&token),
            422,
        ),
        (
            "absurd exposure",
            r#"{"exposure_us": 4000000000}"#.into(),
            Some(&token),
            422,
        ),
        (
            "oversized body",
            format!(r#"{{"label": "{}"}}"#, "x".repeat(200_000)),
            Some(&token),
            413,
        ),
        ("missing token", "{}".into(), None, 401),
        (
            "wrong token",
            "{}".into(),
            Some("0123456789abcdef0123456789abcdef"),
            401,
        ),
    ];
    for (what, body, tok, want) in cases {
        let (status, v) = served.post_raw("/api/v1/captures", &body, tok);
        assert_eq!(status, want, "{what}: {v}");
        assert!(
            v["error"].is_string() && v["message"].is_string(),
            "{what}: {v}"
        );
    }
    for path in [
        "/api/v1/captures/..",
        "/api/v1/captures/a%2Fb",
        "/api/v1/captures/%2e%2e",
    ] {
        let (status, body) = served.get(path);
        let v: Value = serde_json::from_slice(&body).unwrap();
        assert!((400..500).contains(&status), "{path}: {status} {v}");
        assert!(v["error"].is_string(), "{path}: {v}");
    }
    let (status, v) = served.post_raw("/api/v1/captures/../cancel", "", Some(&token));
    assert!((400..500).contains(&status), "{v}");
    let list = served.get_json("/api/v1/captures");
    assert_eq!(list["total"], 0, "{list}");
    let captures = served.data_dir.join("captures");
    let written: Vec<_> = std::fs::read_dir(&captures)
        .map(|d| {
            d.filter_map(Result::ok)
                .filter(|e| e.file_name() != ".partial")
                .collect()
        })
        .unwrap_or_default();
    assert!(written.is_empty(), "{written:?}");
}

#[test]
fn openapi_metrics_devices_and_listing_answer() {
    let tmp = tempfile::tempdir().unwrap();
    let served = Served::start(&tmp.path().join("cache"), &tmp.path().join("data"), &[]);
    let api = served.get_json("/api/v1/openapi.json");
    for p in [
        "/api/v1/captures",
        "/api/v1/captures/{id}/events",
        "/api/v1/devices",
    ] {
        assert!(
            api["paths"][p].is_object(),
            "{p} missing from the OpenAPI description"
        );
    }
    let devices = served.get_json("/api/v1/devices");
    assert_eq!(devices["resolution"], serde_json::json!([96, 96]));
    // Projector, camera, and the simulated rig's stage and white
    // reference target.
    let roles = device_roles(&devices);
    assert_eq!(
        roles,
        ["projector", "camera", "stage", "reference"],
        "{devices}"
    );
    // Discovery covers every backend lamina knows, built in or not; one that
    // is not built in says which feature builds it.
    let discovered = devices["discovered"].as_array().unwrap();
    for backend in [
        "aravis", "v4l", "kms", "x11", "dlpc350", "dlpc900", "serial",
    ] {
        let d = discovered
            .iter()
            .find(|d| d["backend"] == backend)
            .unwrap_or_else(|| panic!("{backend} missing from {devices}"));
        for u in d["unusable"].as_array().unwrap() {
            assert!(!u["help"].as_str().unwrap().is_empty(), "{u}");
        }
    }
    let id = served.start_capture(r#"{"pitches": [3, 4], "solve": {"skip": true}}"#);
    served.wait(&id);
    let (code, body) = served.get("/api/v1/metrics");
    assert_eq!(code, 200);
    let text = String::from_utf8(body).unwrap();
    assert!(text.contains("lamina_captures{state=\"done\"} 1"), "{text}");
    assert!(text.contains("lamina_frames_total 6"), "{text}");
    assert!(
        text.contains("lamina_frame_latency_seconds_count 6"),
        "{text}"
    );
    let list = served.get_json("/api/v1/captures?limit=1");
    assert_eq!(list["total"], 1);
    assert_eq!(list["captures"][0]["id"], id.as_str());
    // Replay: a client that reconnects after event N gets only what followed.
    let all = served.follow(&id, |_, _| true);
    let (seq, _, _) = &all[1];
    let r = served
        .http
        .get(format!("{}/api/v1/captures/{id}/events", served.base))
        .header("Last-Event-ID", seq.to_string())
        .send()
        .unwrap();
    let text = r.text().unwrap();
    let replayed = text.lines().filter(|l| l.starts_with("id:")).count();
    assert_eq!(replayed, all.len() - 2, "{text}");
}

#[test]
fn the_capture_client_follows_and_downloads_the_results() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let served = Served::start(&cache, &tmp.path().join("data"), &[]);
    let out = tmp.path().join("results");
    let stdout = common::run_ok(
        &cache,
        &[
            "capture",
            "--server",
            &served.base,
            "--token",
            &served.token,
            "--wait",
            "--out",
            out.to_str().unwrap(),
            "--depths",
            "5,15",
            "--label",
            "client",
            "-q",
        ],
    );
    assert!(stdout.contains("ZNCC"), "{stdout}");
    let listed = served.get_json("/api/v1/captures");
    let id = listed["captures"][0]["id"].as_str().unwrap().to_string();
    let truth = served.truth(&id);
    for (i, (_, plane)) in truth.iter().enumerate() {
        let slice = lamina_capture::read_plane(&out.join(format!("slice_{i}.tiff"))).unwrap();
        let z = zncc(plane, &slice);
        assert!(
            z >= if i == 0 {
                common::TOP_SLICE_ZNCC
            } else {
                common::BOTTOM_SLICE_ZNCC
            },
            "downloaded slice {i}: ZNCC {z}"
        );
        assert!(out.join(format!("slice_{i}.png")).exists());
    }
    let status: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("capture.json")).unwrap()).unwrap();
    assert_eq!(status["label"], "client");

    // A wrong token is one clear line and a non-zero exit.
    let o = common::run(
        &cache,
        &[
            "capture",
            "--server",
            &served.base,
            "--token",
            "0123456789abcdef0123456789abcdef",
        ],
    );
    common::assert_error(&o, "wrong token", &["401", "wrong_token"]);
    // No daemon at all: says so.
    let o = common::run(
        &cache,
        &["capture", "--server", "http://127.0.0.1:9", "--token", "x"],
    );
    common::assert_error(&o, "no daemon", &["cannot reach the daemon"]);
}

#[test]
fn serve_refuses_a_busy_data_dir_and_bad_config_with_one_line() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let data = tmp.path().join("data");
    let _served = Served::start(&cache, &data, &[]);
    let o = common::run(
        &cache,
        &[
            "serve",
            "--mock",
            "--listen",
            "127.0.0.1:0",
            "--data-dir",
            data.to_str().unwrap(),
        ],
    );
    common::assert_error(&o, "second daemon", &["in use by another lamina daemon"]);
    let o = common::run(&cache, &["serve"]);
    common::assert_error(&o, "no rig", &["--mock"]);
    let o = common::run(
        &cache,
        &[
            "serve",
            "--mock",
            "--mock-fault",
            "melt@3",
            "--data-dir",
            tmp.path().join("d2").to_str().unwrap(),
        ],
    );
    common::assert_error(&o, "bad fault", &["melt"]);
    let bad = tmp.path().join("bad.toml");
    std::fs::write(&bad, "[capture]\nphases = 1\n[rig]\nmock = true\n").unwrap();
    let o = common::run(&cache, &["config", "check", bad.to_str().unwrap()]);
    common::assert_error(&o, "bad config", &["phases"]);
    let example = tmp.path().join("example.toml");
    std::fs::write(&example, common::run_ok(&cache, &["config", "example"])).unwrap();
    let ok = common::run_ok(&cache, &["config", "check", example.to_str().unwrap()]);
    assert!(ok.contains(": ok"), "{ok}");
}

#[test]
fn two_hundred_clients_polling_and_streaming_all_get_answers() {
    let tmp = tempfile::tempdir().unwrap();
    let served = Served::start(&tmp.path().join("cache"), &tmp.path().join("data"), &[]);
    let id = served.start_capture(r#"{"solve": {"skip": true}}"#);
    let (base, id2) = (served.base.clone(), id.clone());
    let results: Vec<(u64, u64)> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..200)
            .map(|c| {
                let (base, id) = (base.clone(), id2.clone());
                s.spawn(move || {
                    let http = reqwest::blocking::Client::builder()
                        .timeout(std::time::Duration::from_secs(120))
                        .build()
                        .unwrap();
                    let (mut ok, mut failed) = (0u64, 0u64);
                    if c % 2 == 0 {
                        // Poll the status until the capture is final.
                        loop {
                            match http.get(format!("{base}/api/v1/captures/{id}")).send() {
                                Ok(r) if r.status().is_success() => {
                                    ok += 1;
                                    let v: Value = r.json().unwrap();
                                    if v["state"] == "done" {
                                        break;
                                    }
                                }
                                _ => failed += 1,
                            }
                            if failed > 100 {
                                break;
                            }
                        }
                    } else {
                        match http
                            .get(format!("{base}/api/v1/captures/{id}/events"))
                            .send()
                        {
                            Ok(r) if r.status().is_success() => {
                                let text = r.text().unwrap();
                                ok = text
                                    .lines()
                                    .filter(|l| l.starts_with("event: frame"))
                                    .count() as u64;
                                assert!(
                                    text.contains("\"done\""),
                                    "stream ended early: {}",
                                    &text[text.len().saturating_sub(600)..]
                                );
                            }
                            _ => failed += 1,
                        }
                    }
                    (ok, failed)
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let s = served.get_json(&format!("/api/v1/captures/{id}"));
    assert_eq!(s["state"], "done", "{s}");
    assert_eq!(s["retakes"], 0, "the load cost a re-take: {s}");
    for (c, (ok, failed)) in results.iter().enumerate() {
        assert_eq!(*failed, 0, "client {c} got errors");
        assert!(*ok > 0, "client {c} got no answer");
        if c % 2 == 1 {
            assert_eq!(*ok, 54, "SSE client {c} saw {ok} frame events");
        }
    }
}

#[test]
fn cancel_and_sigterm_end_a_capture_as_asked() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let data = tmp.path().join("data");
    let mut served = Served::start(&cache, &data, &[]);
    let token = served.token.clone();
    // Cancel: the operator asked, so the job ends `cancelled`.
    let id = served.start_capture(r#"{"solve": {"skip": true}}"#);
    served.follow(&id, |kind, v| {
        !(kind == "frame" && v["k"].as_u64() >= Some(5))
    });
    let (status, v) = served.post_raw(&format!("/api/v1/captures/{id}/cancel"), "", Some(&token));
    assert_eq!(status, 202, "{v}");
    let s = served.wait(&id);
    assert_eq!(s["state"], "cancelled", "{s}");
    let (status, v) = served.post_raw(&format!("/api/v1/captures/{id}/cancel"), "", Some(&token));
    assert_eq!(status, 409, "{v}");
    assert_eq!(v["error"], "job_not_cancellable");

    // SIGTERM: the daemon was stopped, so the job ends `interrupted`, and the
    // daemon exits cleanly.
    let id = served.start_capture(r#"{"solve": {"skip": true}}"#);
    served.follow(&id, |kind, v| {
        !(kind == "frame" && v["k"].as_u64() >= Some(5))
    });
    let pid = served.child.id().to_string();
    sigterm(&pid);
    let exit = served.child.wait().unwrap();
    assert!(exit.success(), "daemon exited {exit}: {}", served.stderr());
    drop(served);
    let served = Served::start(&cache, &data, &[]);
    let s = served.get_json(&format!("/api/v1/captures/{id}"));
    assert_eq!(s["state"], "interrupted", "{s}");
    assert_eq!(s["error"]["error"], "interrupted");
    // Its event stream ends there: nothing changes an interrupted job while
    // this daemon runs.
    let events = served.follow(&id, |_, _| true);
    let last = events.iter().rev().find(|(_, k, _)| k == "state").unwrap();
    assert_eq!(last.2["state"], "interrupted", "{events:?}");
    // Its frames went aside as a crash's would: nothing half-written is
    // left where a finished capture lives.
    let captures = data.join("captures");
    assert!(!captures.join(&id).exists());
    let aside = captures.join(".partial").join(format!("{id}-1"));
    assert!(
        std::fs::read_dir(&aside).unwrap().count() > 0,
        "{} is empty",
        aside.display()
    );
    drop(served);

    // With `requeue_interrupted`, a capture stopped by SIGTERM goes back in
    // the queue and the next start takes it to the end.
    let config = tmp.path().join("requeue.toml");
    std::fs::write(
        &config,
        "[rig]\nmock = true\n[store]\nrequeue_interrupted = true\n",
    )
    .unwrap();
    let data = tmp.path().join("requeue");
    let mut served = Served::start_with_config(&cache, &data, &config);
    let id = served.start_capture(r#"{"solve": {"skip": true}}"#);
    served.follow(&id, |kind, v| {
        !(kind == "frame" && v["k"].as_u64() >= Some(5))
    });
    let pid = served.child.id().to_string();
    sigterm(&pid);
    assert!(served.child.wait().unwrap().success());
    drop(served);
    let served = Served::start_with_config(&cache, &data, &config);
    let s = served.wait(&id);
    assert_eq!(s["state"], "done", "{s}");
    assert_eq!(s["attempts"], 2, "{s}");
    assert!(
        data.join("captures")
            .join(&id)
            .join("manifest.json")
            .exists()
    );
    assert!(
        data.join("captures/.partial")
            .join(format!("{id}-1"))
            .exists()
    );
}

/// systemd's notify protocol, with a datagram socket standing in for systemd:
/// READY=1 once the API listens, WATCHDOG=1 pings while the sequencer lives,
/// STOPPING=1 on SIGTERM.
#[test]
fn talks_to_systemd_ready_watchdog_stopping() {
    use std::os::unix::net::UnixDatagram;
    let tmp = tempfile::tempdir().unwrap();
    let sock_path = tmp.path().join("notify.sock");
    let sock = UnixDatagram::bind(&sock_path).unwrap();
    sock.set_read_timeout(Some(std::time::Duration::from_secs(30)))
        .unwrap();
    let mut served = Served::start_with_env(
        &tmp.path().join("cache"),
        &tmp.path().join("data"),
        &[],
        &[
            ("NOTIFY_SOCKET", sock_path.to_str().unwrap()),
            ("WATCHDOG_USEC", "400000"),
            ("WATCHDOG_PID", "$$"),
        ],
    );
    let mut buf = [0u8; 1024];
    let mut recv = || {
        let n = sock.recv(&mut buf).expect("a notification within 30 s");
        String::from_utf8_lossy(&buf[..n]).into_owned()
    };
    assert!(recv().contains("READY=1"));
    let mut pings = 0;
    while pings < 3 {
        let m = recv();
        assert!(m.contains("WATCHDOG=1"), "unexpected {m:?}");
        pings += 1;
    }
    let pid = served.child.id().to_string();
    std::process::Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .unwrap();
    let mut stopping = false;
    for _ in 0..20 {
        if recv().contains("STOPPING=1") {
            stopping = true;
            break;
        }
    }
    assert!(stopping, "no STOPPING=1");
    assert!(served.child.wait().unwrap().success());
}

/// The unit file passes `systemd-analyze verify` (with ExecStart pointed at
/// the built binary) and `security` rates its exposure at most "OK".
#[test]
fn the_systemd_unit_verifies() {
    let tmp = tempfile::tempdir().unwrap();
    let unit = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/systemd/lamina.service"
    ))
    .unwrap()
    .replace("/usr/local/bin/lamina", env!("CARGO_BIN_EXE_lamina"));
    let path = tmp.path().join("lamina.service");
    std::fs::write(&path, unit).unwrap();
    let out = std::process::Command::new("systemd-analyze")
        .arg("verify")
        .arg(&path)
        .output()
        .expect("systemd-analyze (package systemd; scripts/test installs it)");
    let stderr = String::from_utf8_lossy(&out.stderr);
    // Only complaints about this sandbox's missing users/groups are tolerated.
    let problems: Vec<&str> = stderr
        .lines()
        .filter(|l| !l.trim().is_empty())
        .filter(|l| !l.contains("Failed to resolve") && !l.contains("user") && !l.contains("group"))
        .collect();
    assert!(
        out.status.success() && problems.is_empty(),
        "verify: {stderr}"
    );
    let out = std::process::Command::new("systemd-analyze")
        .args(["security", "--offline=true"])
        .arg(&path)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    let level = text
        .lines()
        .find(|l| l.contains("Overall exposure level"))
        .unwrap_or_else(|| panic!("no exposure level in {text}"));
    let score: f64 = level
        .split(':')
        .nth(1)
        .and_then(|r| r.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("cannot read {level}"));
    assert!(score <= 3.0, "exposure {score} > 3.0: {level}");
}

#[test]
fn a_trigger_controller_fires_each_exposure_of_a_hardware_triggered_camera() {
    let tmp = tempfile::tempdir().unwrap();
    let config = tmp.path().join("rig.toml");
    std::fs::write(
        &config,
        "[rig]\nmock = true\ntrigger = \"mock\"\ntrigger_line = 1\nstage = \"mock\"\n",
    )
    .unwrap();
    let served = Served::start(
        &tmp.path().join("cache"),
        &tmp.path().join("data"),
        &["--config", config.to_str().unwrap()],
    );
    let devices = served.get_json("/api/v1/devices");
    let roles = device_roles(&devices);
    assert_eq!(
        roles,
        ["projector", "camera", "trigger", "stage", "reference"],
        "{devices}"
    );
    // A camera in hardware-trigger mode exposes only on the board's pulses:
    // without them every grab would time out and the capture would fail.
    let id = served.start_capture(r#"{"pitches": [3, 7, 12], "solve": {"skip": true}}"#);
    let status = served.wait(&id);
    assert_eq!(status["state"], "done", "{status}");
    assert_eq!(status["retakes"], 0, "{status}");
    let dir = served.data_dir.join("captures").join(&id);
    let manifest: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["frames"].as_array().unwrap().len(), 9);
    let rig_devices = manifest["metadata"]["rig"]["devices"].as_array().unwrap();
    assert!(
        rig_devices.iter().any(|d| d["role"] == "trigger"),
        "{rig_devices:?}"
    );
}

/// Issue 20: a log written to a file (journald, `2>file`) is plain text:
/// no ANSI escape byte, whatever the level, and `NO_COLOR` is not needed
/// for it.
#[test]
fn logs_to_a_file_carry_no_colour_codes() {
    use std::io::BufRead;
    let tmp = tempfile::tempdir().unwrap();
    let log_path = tmp.path().join("stderr.log");
    let log = std::fs::File::create(&log_path).unwrap();
    let mut child = common::lamina(&tmp.path().join("cache"))
        .args([
            "-v",
            "serve",
            "--mock",
            "--listen",
            "127.0.0.1:0",
            "--data-dir",
        ])
        .arg(tmp.path().join("data"))
        .env_remove("NO_COLOR")
        .stdout(std::process::Stdio::piped())
        .stderr(log)
        .spawn()
        .unwrap();
    let mut stdout = std::io::BufReader::new(child.stdout.take().unwrap()).lines();
    let banner = stdout.next().expect("a banner").unwrap();
    // Keep reading stdout: a closed pipe would fail the daemon's next line.
    std::thread::spawn(move || for _ in stdout {});
    let base = banner
        .split_whitespace()
        .find(|w| w.starts_with("http://"))
        .unwrap_or_else(|| panic!("no URL in {banner}"));
    // Up and answering (its signal handlers are in place by then), and a
    // request logged.
    let health = reqwest::blocking::get(format!("{base}/api/v1/healthz")).unwrap();
    assert!(health.status().is_success());
    let pid = child.id().to_string();
    sigterm(&pid);
    assert!(child.wait().unwrap().success());
    let bytes = std::fs::read(&log_path).unwrap();
    let text = String::from_utf8_lossy(&bytes);
    assert!(
        text.lines().filter(|l| l.contains("INFO")).count() >= 2,
        "info lines were logged with -v:\n{text}"
    );
    let escapes = bytes.iter().filter(|&&b| b == 0x1b).count();
    assert_eq!(escapes, 0, "escape bytes in the log:\n{text:?}");
}
