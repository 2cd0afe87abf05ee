//! `lamina scan start|status|pause|resume|cancel`, the command-line client
//! of a daemon's scans, against `lamina serve --mock`: a 2-tile scan is
//! started and followed to its end, its status and tiles print, and every
//! refusal (the daemon's, or the client's own before anything is sent) is
//! one line and a non-zero exit.

use std::net::TcpListener;

use crate::common;

use common::daemon::Served;
use serde_json::Value;

/// `lamina scan ARGS… --server URL --token T`.
fn scan(cache: &std::path::Path, served: &Served, args: &[&str]) -> std::process::Output {
    let mut all = vec!["scan"];
    all.extend_from_slice(args);
    all.extend_from_slice(&["--server", &served.base, "--token", &served.token]);
    common::run(cache, &all)
}

fn stdout(out: &std::process::Output, what: &str) -> String {
    assert!(
        out.status.success(),
        "{what} failed with {}\nstdout:\n{}\nstderr:\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout.clone()).expect("UTF-8 stdout")
}

#[test]
fn scan_start_waits_for_the_scan_and_status_cancel_pause_report_it() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let served = Served::start(&cache, &tmp.path().join("data"), &[]);

    // Two fields of view side by side (9.6 mm each on the mock).
    let out = scan(
        &cache,
        &served,
        &[
            "start",
            "--region",
            "2,3:18,12.6",
            "--depths",
            "5,15",
            "--label",
            "cli",
            "--wait",
            "--quiet",
        ],
    );
    let printed = stdout(&out, "scan start --wait");
    let lines: Vec<&str> = printed.lines().collect();
    assert_eq!(lines.len(), 1, "stdout is the id alone: {printed:?}");
    let id = lines[0].trim().to_string();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("2 tiles") && stderr.contains("grid 2 x 1"),
        "{stderr}"
    );
    let status = served.get_json(&format!("/api/v1/scans/{id}"));
    assert_eq!(status["state"], "done", "{status}");
    assert_eq!(status["label"], "cli", "{status}");
    assert_eq!(
        (
            status["tiles_total"].as_u64(),
            status["tiles_done"].as_u64()
        ),
        (Some(2), Some(2)),
        "{status}"
    );
    // The body named the depths: every tile was solved at them.
    assert_eq!(status["result"]["depths"], serde_json::json!([5.0, 15.0]));

    // The human status: the state, the count, and one row per tile.
    let text = stdout(&scan(&cache, &served, &["status", &id]), "scan status");
    assert!(text.contains(&id), "{text}");
    let state_line = text
        .lines()
        .find(|l| l.starts_with("state"))
        .unwrap_or_else(|| panic!("no state line:\n{text}"));
    assert!(state_line.ends_with("done"), "{text}");
    assert!(text.contains("2 of 2 done, grid 2 x 1"), "{text}");
    assert!(text.contains("mosaics   2"), "{text}");
    let tiles = served.get_json(&format!("/api/v1/scans/{id}/tiles"));
    for t in tiles.as_array().unwrap() {
        let capture = t["capture_id"].as_str().unwrap();
        let row = text
            .lines()
            .find(|l| l.contains(capture))
            .unwrap_or_else(|| panic!("tile {} ({capture}) is not listed:\n{text}", t["index"]));
        let cells: Vec<&str> = row.split_whitespace().collect();
        assert_eq!(
            cells,
            [
                t["index"].to_string().as_str(),
                &t["grid"][0].to_string(),
                &t["grid"][1].to_string(),
                "solved",
                "1",
                capture
            ],
            "{row}"
        );
    }
    // --json: the daemon's status, which parses.
    let json = stdout(
        &scan(&cache, &served, &["status", &id, "--json"]),
        "scan status --json",
    );
    let v: Value = serde_json::from_str(&json).expect("--json prints JSON");
    assert_eq!(v["tiles_total"], 2, "{v}");
    assert_eq!(v["id"], id.as_str(), "{v}");

    // A done scan is not cancelled: the daemon's 409, in one line.
    let o = scan(&cache, &served, &["cancel", &id]);
    common::assert_error(&o, "cancel a done scan", &["409", "job_not_cancellable"]);
    // Nor resumed.
    let o = scan(&cache, &served, &["resume", &id]);
    common::assert_error(&o, "resume a done scan", &["409", "job_invalid_transition"]);

    // A region of zero width, and an overlap the plan cannot use: the
    // daemon refuses both, nothing is queued.
    let o = scan(&cache, &served, &["start", "--region", "5,2:5,8"]);
    common::assert_error(&o, "zero width", &["422", "invalid_request"]);
    assert!(o.stdout.is_empty(), "no id printed for a refused scan");
    let o = scan(
        &cache,
        &served,
        &["start", "--region", "2,2:8,8", "--overlap", "0.95"],
    );
    common::assert_error(&o, "overlap 0.95", &["422", "invalid_request"]);
    assert!(o.stdout.is_empty(), "no id printed for a refused scan");
    let scans = served.get_json("/api/v1/scans");
    assert_eq!(scans.as_array().unwrap().len(), 1, "{scans}");

    // An id the daemon has no scan of.
    let unknown = "c20000101-000000-000000";
    let o = scan(&cache, &served, &["status", unknown]);
    common::assert_error(&o, "unknown scan", &["404", "not_found", unknown]);
    let o = scan(&cache, &served, &["pause", unknown]);
    common::assert_error(&o, "pause an unknown scan", &["404", "not_found"]);
    // A capture is not a scan.
    let capture = tiles[0]["capture_id"].as_str().unwrap();
    let o = scan(&cache, &served, &["status", capture, "--json"]);
    common::assert_error(&o, "a capture's id", &["404", "not_found"]);
}

#[test]
fn scan_client_refuses_bad_input_before_sending_and_names_an_absent_daemon() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    // Something listening that never answers: a request would sit in its
    // backlog, where a non-blocking accept finds it.
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    listener.set_nonblocking(true).unwrap();
    let url = format!("http://{}", listener.local_addr().unwrap());
    for (args, needles) in [
        (
            &["start", "--region", "2,3:18"][..],
            &["--region", "expected two numbers"][..],
        ),
        (
            &["start", "--region", "2,3;18,12"],
            &["--region", "X0,Y0:X1,Y1"],
        ),
        (
            &["start", "--region", "2,x:18,12"],
            &["'x' is not a number"],
        ),
        (
            &["start", "--region", "2,3:18,12", "--depths", "5,deep"],
            &["--depths", "'deep' is not a number"],
        ),
        (&["status", "../etc"], &["bad job id", "../etc"]),
        (&["cancel", "Scan-1"], &["bad job id"]),
    ] {
        let mut all = vec!["scan"];
        all.extend_from_slice(args);
        all.extend_from_slice(&["--server", &url, "--token", "x"]);
        let o = common::run(&cache, &all);
        common::assert_error(&o, &args.join(" "), needles);
    }
    match listener.accept() {
        Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {}
        Ok((_, peer)) => panic!("a refused command connected to the daemon (from {peer})"),
        Err(e) => panic!("accept: {e}"),
    }
    drop(listener);

    // A port nothing listens on.
    let port = TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let url = format!("http://127.0.0.1:{port}");
    for args in [
        &["start", "--region", "2,3:18,12.6", "--wait"][..],
        &["status", "c20000101-000000-000000"],
        &["pause", "c20000101-000000-000000"],
    ] {
        let mut all = vec!["scan"];
        all.extend_from_slice(args);
        all.extend_from_slice(&["--server", &url, "--token", "x"]);
        let o = common::run(&cache, &all);
        common::assert_error(
            &o,
            &format!("{} with no daemon", args[0]),
            &["cannot reach the daemon", &url, "lamina serve --mock"],
        );
    }
}
