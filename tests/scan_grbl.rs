//! The acceptance of unattended scanning (issue 18) on the GRBL backend:
//! `lamina serve` drives the real GRBL driver over a real pseudo-terminal
//! to the GRBL simulator (`lamina_driver_grbl::GrblSimulator`, in this test
//! process), and the simulated camera looks at the window of the painting
//! under the position the controller reports (`[rig] mock_stage`).
//!
//! - A 3 × 3 scan survives a SIGKILL during a move, one during a tile's
//!   capture, and a power cut (the daemon and the controller together)
//!   while the last tiles are solved: every tile is captured exactly once
//!   (the interrupted attempts are kept aside, never counted), the stage is
//!   homed before the first move of every run, and the mosaics match the
//!   painting.
//! - A hard limit tripped mid-scan pauses it with `stage_alarm` and the
//!   firmware's meaning; after `POST /api/v1/stage/home` and a resume the
//!   scan completes.
//!
//! The painting is small (48-px fields, 4.8 mm at 10 px/mm) and the rig
//! runs at a twentieth of real time, so that each restart costs seconds.

use std::path::{Path, PathBuf};
use std::time::Duration;

use lamina_driver_grbl::{Fault, GrblSimulator, SimConfig};
use serde_json::Value;

use crate::common;
use common::daemon::Served;

/// The simulated painting: 3.5 × 3 fields of 48 px, natural textures at
/// depths 5 and 15 under a medium of σ = 4 per px.
const SCENE: &str = r#"
[medium]
q = 0.9
sigma_per_px = 4.0
psf_radius_px = 8

[projector]
width = 48
height = 48

[painting]
px_per_mm = 10.0
width = 168
height = 144

[[layer]]
image = "natural:1"
depth_t = 5.0

[[layer]]
image = "natural:2"
depth_t = 15.0

[timing]
time_scale = 0.05
"#;

/// 3 × 3 tiles of 4.8 mm at the default 15 % overlap.
const SCAN: &str =
    r#"{"region_mm": {"x": [1.0, 13.96], "y": [0.5, 13.46]}, "solve": {"depths": [5, 15]}}"#;

/// A controller whose motion runs ten times faster than real (homing from
/// power-on takes about a second), with `faults`.
fn controller(faults: Vec<Fault>) -> GrblSimulator {
    GrblSimulator::spawn(SimConfig {
        boot_delay: Duration::from_millis(100),
        time_scale: 0.1,
        faults,
        ..SimConfig::default()
    })
    .expect("a pseudo-terminal for the simulated controller")
}

/// The daemon's configuration: the simulated rig, its stage the GRBL
/// backend on `sim`'s pty.
fn config(dir: &Path, sim: &GrblSimulator) -> PathBuf {
    config_with(dir, sim, "")
}

/// [`config`] with `scan` added to its `[scan]` table.
fn config_with(dir: &Path, sim: &GrblSimulator, scan: &str) -> PathBuf {
    let scene = dir.join("painting.toml");
    std::fs::write(&scene, SCENE).unwrap();
    let path = dir.join("lamina.toml");
    std::fs::write(
        &path,
        format!(
            "[rig]\nmock = true\nmock_scene = \"{}\"\nmock_stage = \"{}\"\n\n[scan]\nsettle_ms = 0\n{scan}",
            scene.display(),
            sim.selector()
        ),
    )
    .unwrap();
    path
}

struct Run {
    served: Served,
    scan: String,
}

impl Run {
    fn token(&self) -> String {
        self.served.token.clone()
    }

    /// Follows the scan's events until `stop(kind, data)` says so, counting
    /// only events of its `run`-th run (1-based: the replayed history of
    /// earlier runs is skipped). Returns whether `stop` stopped it.
    fn follow_run(&self, run: usize, mut stop: impl FnMut(&str, &Value) -> bool) -> bool {
        let mut runs = 0;
        let mut stopped = false;
        self.served
            .follow_events_of(&format!("/api/v1/scans/{}/events", self.scan), |k, v| {
                if k == "state" && v["state"] == "running" && v["from"] == "queued" {
                    runs += 1;
                }
                if runs == run && stop(k, v) {
                    stopped = true;
                    return false;
                }
                true
            });
        stopped
    }

    /// Follows the scan's events to its end; it must end `done`. Returns
    /// every event of every run.
    fn follow_to_done(&self) -> Vec<(u64, String, Value)> {
        let events = self
            .served
            .follow_events_of(&format!("/api/v1/scans/{}/events", self.scan), |_, _| true);
        let status = self.status();
        assert_eq!(status["state"], "done", "{status}");
        events
    }

    fn kill(mut self) {
        self.served.child.kill().unwrap();
        self.served.child.wait().unwrap();
    }

    fn resume(&self) {
        let (code, v) = self.served.post_raw(
            &format!("/api/v1/scans/{}/resume", self.scan),
            "{}",
            Some(&self.token()),
        );
        assert_eq!(code, 202, "{v}");
    }

    fn status(&self) -> Value {
        self.served
            .get_json(&format!("/api/v1/scans/{}", self.scan))
    }

    fn tiles(&self) -> Vec<Value> {
        self.served
            .get_json(&format!("/api/v1/scans/{}/tiles", self.scan))
            .as_array()
            .unwrap()
            .clone()
    }
}

fn tile_event(k: &str, v: &Value, index: u64, state: &str) -> bool {
    k == "tile" && v["index"] == index && v["state"] == state
}

/// Every run of the scan homed the stage before its first move.
fn homed_before_every_first_move(events: &[(u64, String, Value)]) -> usize {
    let starts: Vec<usize> = events
        .iter()
        .enumerate()
        .filter(|(_, (_, k, v))| k == "state" && v["state"] == "running" && v["from"] == "queued")
        .map(|(i, _)| i)
        .collect();
    for (n, &start) in starts.iter().enumerate() {
        let end = starts.get(n + 1).copied().unwrap_or(events.len());
        let run = &events[start..end];
        let homed = run.iter().position(|(_, k, _)| k == "stage");
        let moved = run
            .iter()
            .position(|(_, k, v)| k == "tile" && v["state"] == "moving");
        if let Some(m) = moved {
            assert!(
                homed.is_some_and(|h| h < m),
                "run {} moved before homing: {run:?}",
                n + 1
            );
        }
    }
    starts.len()
}

/// ZNCC of mosaic `index` against the painting's layer of the same depth
/// over the scanned area, each mosaic pixel compared with what the tile
/// captures recorded as the truth under them (inside a 2-px margin).
fn mosaic_zncc(served: &Served, data: &Path, scan: &str, index: usize) -> f64 {
    let status = served.get_json(&format!("/api/v1/scans/{scan}"));
    let m = &status["result"]["mosaics"][index];
    let mosaic = lamina_capture::read_plane(
        &data
            .join("scans")
            .join(scan)
            .join(m["ome_tiff"].as_str().unwrap()),
    )
    .unwrap();
    let origin = common::f64s(&m["origin_mm"]);
    let px_per_mm = 10.0;
    let mut truth = vec![f32::NAN; mosaic.width * mosaic.height];
    for t in served
        .get_json(&format!("/api/v1/scans/{scan}/tiles"))
        .as_array()
        .unwrap()
    {
        let capture = data
            .join("captures")
            .join(t["capture_id"].as_str().unwrap());
        let layer =
            lamina_capture::read_plane(&capture.join(format!("truth/layer_{index}.tiff"))).unwrap();
        let at = common::f64s(&t["measured_mm"]);
        let x0 = ((at[0] - origin[0]) * px_per_mm).round() as isize;
        let y0 = ((at[1] - origin[1]) * px_per_mm).round() as isize;
        for y in 0..layer.height as isize {
            for x in 0..layer.width as isize {
                let (mx, my) = (x0 + x, y0 + y);
                if mx < 0 || my < 0 || mx >= mosaic.width as isize || my >= mosaic.height as isize {
                    continue;
                }
                let cell = &mut truth[my as usize * mosaic.width + mx as usize];
                if cell.is_nan() {
                    *cell = layer.data[y as usize * layer.width + x as usize];
                }
            }
        }
    }
    let (mut got, mut want) = (Vec::new(), Vec::new());
    for y in 2..mosaic.height - 2 {
        for x in 2..mosaic.width - 2 {
            let t = truth[y * mosaic.width + x];
            if !t.is_nan() {
                got.push(mosaic.data[y * mosaic.width + x]);
                want.push(t);
            }
        }
    }
    assert!(got.len() > mosaic.width * mosaic.height / 2);
    common::zncc(&got, &want)
}

/// SIGKILL during a move, SIGKILL during a tile's capture, and a power cut
/// (the daemon and the controller at once) while the last tiles are
/// solved; after each, a restart and a resume. Every tile ends captured
/// once and solved; every run homed before it moved.
#[test]
fn a_grbl_scan_survives_kills_during_a_move_a_capture_and_a_solve_and_a_power_cut() {
    let tmp = tempfile::tempdir().unwrap();
    let (cache, data) = (tmp.path().join("cache"), tmp.path().join("data"));
    // The controller hangs halfway through its third move (the scan's
    // third tile): the daemon waits for it to arrive, and is killed then.
    let sim = controller(vec![Fault::MuteAtMove(3)]);
    let served = Served::start_with_config(&cache, &data, &config(tmp.path(), &sim));
    let devices = served.get_json("/api/v1/devices");
    let stage = devices["devices"]
        .as_array()
        .unwrap()
        .iter()
        .find(|d| d["role"] == "stage")
        .unwrap();
    assert_eq!(stage["backend"], "grbl", "{stage}");
    let (code, created) = served.post_raw("/api/v1/scans", SCAN, Some(&served.token.clone()));
    assert_eq!(code, 202, "{created}");
    assert_eq!(created["grid"], serde_json::json!([3, 3]));
    let run = Run {
        scan: created["id"].as_str().unwrap().to_string(),
        served,
    };

    // 1. Killed while the stage is on its way to tile 2 (it never
    //    arrives: the controller went mute).
    assert!(run.follow_run(1, |k, v| tile_event(k, v, 2, "moving")));
    assert!(
        sim.wait_until(Duration::from_secs(60), |s| s.muted),
        "the controller hangs mid-move"
    );
    let scan = run.scan.clone();
    run.kill();
    let served = Served::start_with_config(&cache, &data, &config(tmp.path(), &sim));
    let run = Run { served, scan };
    assert_eq!(run.status()["state"], "interrupted");
    let tiles = run.tiles();
    assert_eq!(tiles[2]["state"], "moving", "{tiles:?}");
    run.resume();

    // 2. Killed during tile 5's capture.
    assert!(run.follow_run(2, |k, v| tile_event(k, v, 5, "capturing")));
    let scan = run.scan.clone();
    run.kill();
    let served = Served::start_with_config(&cache, &data, &config(tmp.path(), &sim));
    let run = Run { served, scan };
    let tiles = run.tiles();
    assert_eq!(tiles[5]["state"], "capturing", "{tiles:?}");
    let killed_capture = tiles[5]["capture_id"].as_str().unwrap().to_string();
    run.resume();

    // 3. The power goes while the scan waits for its last solves: the
    //    daemon and the controller die together. The new controller is
    //    unhomed, somewhere on its travel, on a new pty.
    assert!(run.follow_run(3, |k, v| k == "state" && v["state"] == "solving"));
    let scan = run.scan.clone();
    run.kill();
    let homing_before_cut = sim.snapshot().homed;
    drop(sim);
    let sim = controller(Vec::new());
    let served = Served::start_with_config(&cache, &data, &config(tmp.path(), &sim));
    let run = Run { served, scan };
    assert_eq!(run.status()["state"], "interrupted");
    run.resume();
    let events = run.follow_to_done();

    // Four runs, each homed before it moved; the first controller homed
    // once per run it served (three), the new one once.
    assert_eq!(homed_before_every_first_move(&events), 4);
    assert_eq!(homing_before_cut, 3);
    assert_eq!(sim.snapshot().homed, 1);
    // Every tile captured once: one `capturing` per attempt, and only the
    // two killed tiles needed a second attempt; each has one capture.
    let tiles = run.tiles();
    let attempts: Vec<u64> = tiles
        .iter()
        .map(|t| t["attempts"].as_u64().unwrap())
        .collect();
    assert_eq!(attempts, [1, 1, 1, 1, 1, 2, 1, 1, 1], "{tiles:?}");
    for (i, t) in tiles.iter().enumerate() {
        assert_eq!(t["state"], "solved", "{t}");
        let capturing = events
            .iter()
            .filter(|(_, k, v)| tile_event(k, v, i as u64, "capturing"))
            .count() as u64;
        assert_eq!(capturing, attempts[i], "tile {i}");
        let c = run.served.get_json(&format!(
            "/api/v1/captures/{}",
            t["capture_id"].as_str().unwrap()
        ));
        assert_eq!(c["state"], "done", "{c}");
        // Where the controller said it arrived, within a step.
        let (planned, measured) = (
            common::f64s(&t["planned_mm"]),
            common::f64s(&t["measured_mm"]),
        );
        assert!(
            (planned[0] - measured[0]).abs() < 0.01 && (planned[1] - measured[1]).abs() < 0.01,
            "{t}"
        );
    }
    // The killed capture is interrupted, its directory aside, not reused.
    assert_ne!(tiles[5]["capture_id"], killed_capture.as_str());
    let killed = run
        .served
        .get_json(&format!("/api/v1/captures/{killed_capture}"));
    assert_eq!(killed["state"], "interrupted", "{killed}");
    assert!(!data.join("captures").join(&killed_capture).exists());

    let top = mosaic_zncc(&run.served, &data, &run.scan, 0);
    let bottom = mosaic_zncc(&run.served, &data, &run.scan, 1);
    eprintln!("3 × 3 GRBL scan after three kills: mosaic ZNCC top {top:.3}, bottom {bottom:.3}");
    // This small scene (48-px fields, a PSF of radius 8) gave top 0.895,
    // bottom 0.864; the built-in painting (`lamina serve --mock`: 96-px
    // fields, radius 32) scanned the same way gives about 0.98 and 0.91,
    // too slow a solve for the suite in a debug build.
    assert!(top >= 0.85, "top-slice mosaic ZNCC {top}");
    assert!(bottom >= 0.6, "bottom-slice mosaic ZNCC {bottom}");
}

/// A hard limit trips during the scan's fourth move: the scan pauses with
/// `stage_alarm` and the firmware's meaning, nothing else moves; the
/// operator homes the stage and resumes, and the scan completes with every
/// tile captured once.
#[test]
fn a_hard_limit_pauses_a_grbl_scan_until_the_operator_homes_and_resumes() {
    let tmp = tempfile::tempdir().unwrap();
    let (cache, data) = (tmp.path().join("cache"), tmp.path().join("data"));
    let sim = controller(vec![Fault::HardLimitAtMove(4)]);
    let served = Served::start_with_config(&cache, &data, &config(tmp.path(), &sim));
    let token = served.token.clone();
    let (code, created) = served.post_raw("/api/v1/scans", SCAN, Some(&token));
    assert_eq!(code, 202, "{created}");
    let run = Run {
        scan: created["id"].as_str().unwrap().to_string(),
        served,
    };
    assert!(run.follow_run(1, |k, v| k == "state" && v["state"] == "paused"));
    let status = run.status();
    assert_eq!(status["state"], "paused", "{status}");
    let why = &status["paused_reason"];
    assert_eq!(why["error"], "stage_alarm", "{status}");
    let message = why["message"].as_str().unwrap();
    assert!(
        message.contains("ALARM:1") && message.to_lowercase().contains("hard limit"),
        "the firmware's alarm and its meaning: {message}"
    );
    assert!(status["error"].is_null(), "{status}");
    let tiles = run.tiles();
    let states: Vec<&str> = tiles.iter().map(|t| t["state"].as_str().unwrap()).collect();
    assert_eq!(
        &states[3..],
        ["pending"; 6],
        "the tile under way went back to pending: {states:?}"
    );
    // Resuming without homing would work too (the run homes first); the
    // operator homes first, as the README says, and the daemon allows it
    // while the scan waits.
    let (code, homed) = run
        .served
        .post_raw("/api/v1/stage/home", "{}", Some(&token));
    assert_eq!(code, 200, "{homed}");
    assert_eq!(homed["homed"], true);
    run.resume();
    let events = run.follow_to_done();
    assert_eq!(homed_before_every_first_move(&events), 2);
    let tiles = run.tiles();
    for t in &tiles {
        assert_eq!(
            (t["state"].as_str(), t["attempts"].as_u64()),
            (Some("solved"), Some(1)),
            "{t}"
        );
    }
    let mosaics = run
        .served
        .get_json(&format!("/api/v1/scans/{}/mosaics", run.scan));
    assert_eq!(mosaics.as_array().unwrap().len(), 2, "{mosaics}");
    assert_eq!(
        sim.snapshot().homed,
        3,
        "the scan's two runs and the operator"
    );
}

/// `[scan] resume_scans = true`: after a SIGKILL mid-capture the restarted
/// daemon (as systemd restarts it) queues the scan again by itself, and it
/// completes with nobody there; asked for the thickness map too, the scan
/// stitches it beside the slices.
#[test]
fn an_unattended_restart_resumes_the_scan_by_itself() {
    let tmp = tempfile::tempdir().unwrap();
    let (cache, data) = (tmp.path().join("cache"), tmp.path().join("data"));
    let sim = controller(Vec::new());
    let config = config_with(tmp.path(), &sim, "resume_scans = true\n");
    let served = Served::start_with_config(&cache, &data, &config);
    let mut body: Value = serde_json::from_str(SCAN).unwrap();
    body["thickness"] = Value::Bool(true);
    let (code, created) = served.post_raw(
        "/api/v1/scans",
        &body.to_string(),
        Some(&served.token.clone()),
    );
    assert_eq!(code, 202, "{created}");
    let run = Run {
        scan: created["id"].as_str().unwrap().to_string(),
        served,
    };
    assert!(run.follow_run(1, |k, v| tile_event(k, v, 4, "capturing")));
    let scan = run.scan.clone();
    run.kill();

    // Restarted; nobody resumes it.
    let served = Served::start_with_config(&cache, &data, &config);
    let run = Run { served, scan };
    let events = run.follow_to_done();
    assert!(
        events
            .iter()
            .any(|(_, k, v)| k == "state" && v["state"] == "queued" && v["from"] == "interrupted"),
        "queued again at the restart"
    );
    assert_eq!(homed_before_every_first_move(&events), 2);
    let attempts: Vec<u64> = run
        .tiles()
        .iter()
        .map(|t| t["attempts"].as_u64().unwrap())
        .collect();
    assert_eq!(attempts, [1, 1, 1, 1, 2, 1, 1, 1, 1]);
    // The restart checked it was back at tile 3 before going on.
    let check = events
        .iter()
        .find(|(_, k, _)| k == "return_check")
        .expect("a return check");
    assert_eq!(check.2["tile"], 3, "{check:?}");
    let shift = common::f64s(&check.2["shift_px"]);
    assert!(shift[0].hypot(shift[1]) < 0.5, "{check:?}");
    let mosaics = run
        .served
        .get_json(&format!("/api/v1/scans/{}/mosaics", run.scan));
    let names: Vec<&str> = mosaics
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["slice_0", "slice_1", "thickness"], "{mosaics}");
    let (code, tiff) = run
        .served
        .get(&format!("/api/v1/scans/{}/mosaics/2.ome.tiff", run.scan));
    assert_eq!(code, 200);
    let thickness = lamina_capture::decode_plane(Path::new("thickness.ome.tiff"), &tiff).unwrap();
    assert!(thickness.data.iter().filter(|v| v.is_finite()).count() > thickness.data.len() / 2);
}
