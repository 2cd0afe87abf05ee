//! Unattended scans over HTTP on the simulated painting (issue 18): bad
//! requests are refused before anything moves, a scan runs to its mosaics,
//! they download as OME-TIFF and PNG, and the stage homes on request.

use crate::common;

use common::daemon::Served;
use serde_json::Value;

#[test]
fn a_scan_over_http_is_planned_runs_and_serves_its_mosaics() {
    let tmp = tempfile::tempdir().unwrap();
    let served = Served::start(&tmp.path().join("cache"), &tmp.path().join("data"), &[]);
    let token = served.token.clone();
    // Refused with the reason, and no job is created.
    for (body, status, code) in [
        (
            r#"{"region_mm": {"x": [5, 5], "y": [2, 8]}}"#,
            422,
            "invalid_request",
        ),
        (
            r#"{"region_mm": {"x": [5], "y": [2, 8]}}"#,
            422,
            "invalid_request",
        ),
        (
            r#"{"region_mm": {"x": [2, 8], "y": [2, 8]}, "overlap": 0.95}"#,
            422,
            "invalid_request",
        ),
        (
            r#"{"region_mm": {"x": [2, 8], "y": [2, 8]}, "overlap": -0.1}"#,
            422,
            "invalid_request",
        ),
        (
            r#"{"region_mm": {"x": [2, 80], "y": [2, 8]}}"#,
            409,
            "scan_outside_travel",
        ),
        (
            r#"{"region_mm": {"x": [2, 8], "y": [2, 8]}, "speed": 3}"#,
            422,
            "invalid_request",
        ),
        (r#"[{"x": [2, 8], "y": [2, 8]}]"#, 422, "invalid_request"),
        (
            r#"{"region_mm": {"x": [2, 8], "y": [2, 8]}, "capture": {"solve": {}}}"#,
            422,
            "invalid_request",
        ),
    ] {
        let (got, v) = served.post_raw("/api/v1/scans", body, Some(&token));
        assert_eq!(
            (got, v["error"].as_str()),
            (status, Some(code)),
            "{body}: {v}"
        );
        assert!(!v["message"].as_str().unwrap().is_empty());
    }
    let (got, v) = served.post_raw(
        "/api/v1/scans",
        r#"{"region_mm": {"x": [2, 8], "y": [2, 8]}}"#,
        None,
    );
    assert_eq!(
        (got, v["error"].as_str()),
        (401, Some("missing_token")),
        "{v}"
    );
    let jobs = served.get_json("/api/v1/jobs");
    assert_eq!(jobs["total"], 0, "a refused scan created a job: {jobs}");

    // Two fields of view side by side: 96 px at 0.1 mm/px, 9.6 mm each.
    let (got, created) = served.post_raw(
        "/api/v1/scans",
        r#"{"region_mm": {"x": [2, 18], "y": [3, 12.6]}, "label": "two fields", "solve": {"depths": [5, 15]}}"#,
        Some(&token),
    );
    assert_eq!(got, 202, "{created}");
    assert_eq!(created["tiles"], 2, "{created}");
    assert_eq!(created["grid"], serde_json::json!([2, 1]));
    let id = created["id"].as_str().unwrap().to_string();
    let mut kinds = Vec::new();
    served.follow_events_of(&format!("/api/v1/scans/{id}/events"), |kind, _| {
        kinds.push(kind.to_string());
        true
    });
    let status = served.get_json(&format!("/api/v1/scans/{id}"));
    assert_eq!(status["state"], "done", "{status}");
    assert_eq!(
        (
            status["tiles_total"].as_u64(),
            status["tiles_done"].as_u64()
        ),
        (Some(2), Some(2))
    );
    assert_eq!(
        kinds.iter().filter(|k| *k == "tile").count(),
        2 * 4,
        "{kinds:?}"
    );
    let tiles = served.get_json(&format!("/api/v1/scans/{id}/tiles"));
    for t in tiles.as_array().unwrap() {
        assert_eq!(t["state"], "solved", "{t}");
        assert_eq!(t["attempts"], 1, "{t}");
        let capture = served.get_json(&format!(
            "/api/v1/captures/{}",
            t["capture_id"].as_str().unwrap()
        ));
        assert_eq!(capture["state"], "done", "{capture}");
    }
    let mosaics = served.get_json(&format!("/api/v1/scans/{id}/mosaics"));
    assert_eq!(mosaics.as_array().unwrap().len(), 2, "{mosaics}");
    let (code, tiff) = served.get(&format!("/api/v1/scans/{id}/mosaics/0.ome.tiff"));
    assert_eq!(code, 200);
    assert_eq!(&tiff[..4], &[b'I', b'I', 43, 0], "a little-endian BigTIFF");
    let ome = String::from_utf8_lossy(&tiff);
    assert!(
        ome.contains(r#"PhysicalSizeXUnit="mm""#),
        "the OME-XML gives the pixel size in mm"
    );
    let (code, png) = served.get(&format!("/api/v1/scans/{id}/mosaics/1.png"));
    assert_eq!(code, 200);
    assert_eq!(&png[1..4], b"PNG");
    for bad in ["2.png", "00.png", "0.jpg", "x.ome.tiff"] {
        let (code, body) = served.get(&format!("/api/v1/scans/{id}/mosaics/{bad}"));
        let v: Value = serde_json::from_slice(&body).unwrap();
        assert_eq!(
            (code, v["error"].as_str()),
            (404, Some("not_found")),
            "{bad}: {v}"
        );
    }
    // A capture is not a scan.
    let tile = tiles[0]["capture_id"].as_str().unwrap();
    let (code, _) = served.get(&format!("/api/v1/scans/{tile}"));
    assert_eq!(code, 404);
    let (code, homed) = served.post_raw("/api/v1/stage/home", "{}", Some(&token));
    assert_eq!(code, 200, "{homed}");
    assert_eq!(homed["homed"], true);
    assert_eq!(homed["position_mm"], serde_json::json!([0.0, 0.0]));
}

/// SIGKILL during a scan's second tile, restart, resume: every tile is
/// captured once more than it had been, never twice over: the first and
/// third tiles in one attempt, the killed one in a second (whatever its
/// first attempt wrote is in `captures/.partial/`); a tile captured but
/// still solving at the kill is solved again from its frames, not taken
/// again; the stage is homed after the restart before anything moves, and
/// the scan ends with its mosaics.
#[test]
fn a_scan_killed_mid_tile_resumes_and_takes_every_tile_once() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let data = tmp.path().join("data");
    // The built-in painting with a slow readout (54 frames take ~10 s), so
    // the kill lands among tile 1's frames however late the event that
    // triggers it is read on a loaded machine.
    let scene = tmp.path().join("painting.toml");
    std::fs::write(
        &scene,
        format!(
            "{}\n[timing]\nreadout_us = 160000\n",
            include_str!("../mock-hw/scenes/painting.toml")
        ),
    )
    .unwrap();
    let scene_arg = ["--mock-scene", scene.to_str().unwrap()];
    let mut served = Served::start(&cache, &data, &scene_arg);
    let (got, created) = served.post_raw(
        "/api/v1/scans",
        r#"{"region_mm": {"x": [2, 26], "y": [3, 12.6]}, "solve": {"depths": [5, 15]}}"#,
        Some(&served.token.clone()),
    );
    assert_eq!(got, 202, "{created}");
    assert_eq!(created["tiles"], 3, "{created}");
    let id = created["id"].as_str().unwrap().to_string();
    // Kill it the moment tile 1's capture has started.
    served.follow_events_of(&format!("/api/v1/scans/{id}/events"), |kind, v| {
        !(kind == "tile" && v["index"] == 1 && v["state"] == "capturing")
    });
    served.child.kill().unwrap();
    served.child.wait().unwrap();
    drop(served);

    let served = Served::start(&cache, &data, &scene_arg);
    let status = served.get_json(&format!("/api/v1/scans/{id}"));
    assert_eq!(status["state"], "interrupted", "{status}");
    let before: Value = served.get_json(&format!("/api/v1/scans/{id}/tiles"));
    // Tile 0 is captured; its solve may or may not have finished by the
    // kill (one cut short is solved again from its frames: `scan_grbl`
    // kills during a solve on purpose).
    assert!(
        ["captured", "solved"].contains(&before[0]["state"].as_str().unwrap_or("")),
        "{before}"
    );
    assert_eq!(before[1]["state"], "capturing", "{before}");
    assert_eq!(before[2]["state"], "pending", "{before}");
    let killed_capture = before[1]["capture_id"].as_str().unwrap().to_string();
    // Only an interrupted scan resumes.
    let token = served.token.clone();
    let (got, v) = served.post_raw(&format!("/api/v1/scans/{id}/resume"), "{}", Some(&token));
    assert_eq!(got, 202, "{v}");
    let events = served.follow_events_of(&format!("/api/v1/scans/{id}/events"), |_, _| true);
    let status = served.get_json(&format!("/api/v1/scans/{id}"));
    assert_eq!(status["state"], "done", "{status}");
    let (got, v) = served.post_raw(&format!("/api/v1/scans/{id}/resume"), "{}", Some(&token));
    assert_eq!(
        (got, v["error"].as_str()),
        (409, Some("job_invalid_transition")),
        "{v}"
    );

    // After the restart: homed, then the killed tile again, then the rest.
    // From the second run's start (the last `queued → running`).
    let second_run = events
        .iter()
        .rposition(|(_, kind, v)| {
            kind == "state" && v["state"] == "running" && v["from"] == "queued"
        })
        .expect("the resumed run started");
    let after_restart = &events[second_run..];
    let homed = after_restart
        .iter()
        .position(|(_, k, _)| k == "stage")
        .expect("homed after the restart");
    let moved = after_restart
        .iter()
        .position(|(_, k, v)| k == "tile" && v["state"] == "moving")
        .expect("a move after the restart");
    assert!(
        homed < moved,
        "homed before the first move after the restart"
    );
    let retaken: Vec<u64> = after_restart
        .iter()
        .filter(|(_, k, v)| k == "tile" && v["state"] == "capturing")
        .map(|(_, _, v)| v["index"].as_u64().unwrap())
        .collect();
    assert_eq!(
        retaken,
        [1, 2],
        "only the killed tile and the rest are taken"
    );
    let tiles = served.get_json(&format!("/api/v1/scans/{id}/tiles"));
    let attempts: Vec<u64> = tiles
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["attempts"].as_u64().unwrap())
        .collect();
    assert_eq!(attempts, [1, 2, 1], "{tiles}");
    for t in tiles.as_array().unwrap() {
        assert_eq!(t["state"], "solved", "{t}");
    }
    assert_eq!(
        tiles[0]["capture_id"], before[0]["capture_id"],
        "tile 0 was not taken again"
    );
    assert_ne!(tiles[1]["capture_id"].as_str().unwrap(), killed_capture);
    let killed = served.get_json(&format!("/api/v1/captures/{killed_capture}"));
    assert_eq!(killed["state"], "interrupted", "{killed}");
    // Whatever the killed attempt had written went to captures/.partial/
    // (nothing, if it was killed before its first stack).
    assert!(
        !data.join("captures").join(&killed_capture).exists(),
        "the killed attempt's directory is not left among the captures"
    );
    let mosaics = served.get_json(&format!("/api/v1/scans/{id}/mosaics"));
    assert_eq!(mosaics.as_array().unwrap().len(), 2, "{mosaics}");
}

/// A rig without a stage (`mock_stage = "none"`) refuses scans with
/// `409 stage_required` before anything is stored, and says so when asked
/// to home a stage it has not got.
#[test]
fn a_rig_without_a_stage_refuses_scans() {
    let tmp = tempfile::tempdir().unwrap();
    let config = tmp.path().join("lamina.toml");
    std::fs::write(&config, "[rig]\nmock = true\nmock_stage = \"none\"\n").unwrap();
    let served =
        Served::start_with_config(&tmp.path().join("cache"), &tmp.path().join("data"), &config);
    let devices = served.get_json("/api/v1/devices");
    assert!(
        devices["devices"]
            .as_array()
            .unwrap()
            .iter()
            .all(|d| d["role"] != "stage"),
        "{devices}"
    );
    let token = served.token.clone();
    let (code, v) = served.post_raw(
        "/api/v1/scans",
        r#"{"region_mm": {"x": [2, 8], "y": [2, 8]}}"#,
        Some(&token),
    );
    assert_eq!(
        (code, v["error"].as_str()),
        (409, Some("stage_required")),
        "{v}"
    );
    assert!(
        v["message"].as_str().unwrap().contains("[rig] stage"),
        "{v}"
    );
    let (code, v) = served.post_raw("/api/v1/stage/home", "{}", Some(&token));
    assert_eq!(
        (code, v["error"].as_str()),
        (409, Some("stage_required")),
        "{v}"
    );
    assert_eq!(served.get_json("/api/v1/jobs")["total"], 0);
}
