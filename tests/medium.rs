//! The medium fit through the daemon (issue 22): a capture request may ask
//! for it, never together with given depths; a scan fits on its first tile
//! and solves every other tile with that medium; `summary.json` records the
//! medium each slice was solved with.

use crate::common;

use common::daemon::Served;
use serde_json::Value;

/// `results/summary.json` of capture `id`.
fn summary(data: &std::path::Path, id: &str) -> Value {
    let path = data.join("captures").join(id).join("results/summary.json");
    serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap()
}

#[test]
fn a_fit_with_given_depths_is_refused_before_anything_moves() {
    let tmp = tempfile::tempdir().unwrap();
    let served = Served::start(&tmp.path().join("cache"), &tmp.path().join("data"), &[]);
    let token = served.token.clone();
    for route in ["/api/v1/captures", "/api/v1/scans"] {
        let region = if route.ends_with("scans") {
            r#""region_mm": {"x": [2, 18], "y": [3, 12.6]}, "#
        } else {
            ""
        };
        let body = format!(r#"{{{region}"solve": {{"medium": "fit", "depths": [5, 15]}}}}"#);
        let (got, v) = served.post_raw(route, &body, Some(&token));
        assert_eq!(got, 422, "{route}: {v}");
        assert_eq!(v["error"], "invalid_request", "{v}");
        let message = v["message"].as_str().unwrap();
        assert!(message.contains("solve.medium"), "{message}");
        assert!(message.contains("leave out solve.depths"), "{message}");
        // A medium out of range names its field.
        let body = format!(r#"{{{region}"solve": {{"medium_parameters": {{"q": 1.5}}}}}}"#);
        let (got, v) = served.post_raw(route, &body, Some(&token));
        assert_eq!(got, 422, "{route}: {v}");
        assert!(
            v["message"]
                .as_str()
                .unwrap()
                .contains("solve.medium_parameters"),
            "{v}"
        );
    }
    let jobs = served.get_json("/api/v1/jobs");
    assert_eq!(jobs["total"], 0, "a refused request created a job: {jobs}");
}

/// A two-tile scan on a daemon whose config says `[medium] fit = true`
/// (a small, quick fit: what is checked is where the medium goes): tile 0
/// is fitted (its summary lists the trials), the scan records that medium
/// as its `medium` event, and tile 1 is solved with exactly it, not fitted
/// again.
#[test]
fn a_scan_fits_its_medium_on_the_first_tile_and_reuses_it() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let config = tmp.path().join("lamina.toml");
    std::fs::write(
        &config,
        "[rig]\nmock = true\n[medium]\nfit = true\nfit_crop_px = 32\nfit_evaluations = 4\n",
    )
    .unwrap();
    let served = Served::start_with_config(&tmp.path().join("cache"), &data, &config);
    let token = served.token.clone();
    let (got, created) = served.post_raw(
        "/api/v1/scans",
        r#"{"region_mm": {"x": [2, 18], "y": [3, 12.6]}}"#,
        Some(&token),
    );
    assert_eq!(got, 202, "{created}");
    assert_eq!(created["tiles"], 2, "{created}");
    let id = created["id"].as_str().unwrap().to_string();
    let events = served.follow_events_of(&format!("/api/v1/scans/{id}/events"), |_, _| true);
    let status = served.get_json(&format!("/api/v1/scans/{id}"));
    assert_eq!(status["state"], "done", "{status}");
    let medium_events: Vec<&Value> = events
        .iter()
        .filter(|(_, k, _)| k == "medium")
        .map(|(_, _, v)| v)
        .collect();
    assert_eq!(medium_events.len(), 1, "one fit: {events:?}");
    let event = medium_events[0];
    assert_eq!(event["fitted_on"], 0, "{event}");
    assert_eq!(event["fitted"], true, "{event}");
    let scan_medium = &event["medium"];
    assert_eq!(&status["result"]["medium"], scan_medium, "{status}");

    let tiles = served.get_json(&format!("/api/v1/scans/{id}/tiles"));
    let captures: Vec<String> = tiles
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["capture_id"].as_str().unwrap().to_string())
        .collect();
    // Tile 0: fitted, every trial scored, the chosen one the scan's.
    let first = summary(&data, &captures[0]);
    assert_eq!(first["medium"]["fitted"], true, "{first}");
    assert_eq!(&first["medium"]["parameters"], scan_medium);
    let trials = first["medium"]["fit"]["trials"].as_array().unwrap();
    assert!(trials.len() >= 3, "{trials:?}");
    assert!(
        trials.iter().any(|t| t["stage"] == "given"),
        "the entered medium is one of the trials: {trials:?}"
    );
    assert!(first["diagnostics"]["medium_fit_seconds"].as_f64().unwrap() > 0.0);
    // Tile 1: asked for that medium, given, and solved with it.
    let second = served.get_json(&format!("/api/v1/captures/{}", captures[1]));
    assert_eq!(second["request"]["solve"]["medium"], "given", "{second}");
    assert_eq!(
        &second["request"]["solve"]["medium_parameters"],
        scan_medium
    );
    let second = summary(&data, &captures[1]);
    assert_eq!(second["medium"]["fitted"], false, "{second}");
    assert!(second["medium"].get("fit").is_none(), "{second}");
    assert_eq!(&second["medium"]["parameters"], scan_medium);
    assert_eq!(
        second["depths"], first["depths"],
        "one depth per mosaic slice"
    );
    // Eq. 4 media report optical depths; a fitted core-tail one does not.
    let is_rte = scan_medium.get("psf_family").is_none();
    assert_eq!(second["medium"]["depths_are_optical"], is_rte);
}
