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
            r#"{"region_mm": {"x": [5, 1], "y": [2, 8]}}"#,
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
            422,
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
