//! The rig thread in process, on a simulated rig that never waits: the
//! disk-space guard before and during a capture.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

use serde_json::json;

use crate::config::Config;
use crate::daemon::{Daemon, Wake};
use crate::store::{JobId, JobState, OpenOptions, Store};

/// A daemon on a 48×48 simulated rig at virtual time, its rig and solver
/// threads running.
fn daemon(dir: &std::path::Path) -> Arc<Daemon> {
    running(idle_daemon(dir))
}

/// The same daemon looking at the built-in painting (3.5 × 3 fields of
/// view of 48 px at 10 px/mm) through its stage.
fn painting_daemon(dir: &std::path::Path) -> Arc<Daemon> {
    running(daemon_on(
        dir,
        lamina_mock_hw::MockScene::builtin_painting(48, 48),
    ))
}

fn running((daemon, wake): (Arc<Daemon>, std::sync::mpsc::Receiver<Wake>)) -> Arc<Daemon> {
    let (solver, _) = super::solve::spawn(daemon.clone()).unwrap();
    super::spawn(daemon.clone(), wake, solver).unwrap();
    daemon
}

/// The same daemon with no thread taking its jobs.
fn idle_daemon(dir: &std::path::Path) -> (Arc<Daemon>, std::sync::mpsc::Receiver<Wake>) {
    daemon_on(dir, lamina_mock_hw::MockScene::builtin(48, 48))
}

fn daemon_on(
    dir: &std::path::Path,
    mut scene: lamina_mock_hw::MockScene,
) -> (Arc<Daemon>, std::sync::mpsc::Receiver<Wake>) {
    scene.medium.psf_radius_px = 8;
    scene.timing.time_scale = 0.0;
    let mut config = Config::default();
    config.rig.mock = true;
    let (store, _) = Store::open(dir, OpenOptions::default()).unwrap();
    let sim = lamina_mock_hw::MockRig::new(scene, Vec::new()).unwrap();
    let rig = crate::rig::open_with(&config, &crate::simulated::over(sim, &config, &[]).unwrap())
        .unwrap();
    Daemon::new(config, Arc::new(store), rig, None)
}

/// Queues a capture and waits until it has ended.
fn capture(d: &Daemon, request: serde_json::Value) -> crate::store::JobRecord {
    let job = d.store.create_job(None, &request).unwrap();
    d.wake(Wake::Job);
    wait_job(d, &job.id, JobState::is_terminal)
}

/// `GET /api/v1/healthz` through the router.
fn healthz(d: &Arc<Daemon>) -> serde_json::Value {
    use tower::ServiceExt;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let request = axum::http::Request::get("/api/v1/healthz")
            .header("host", "localhost")
            .body(axum::body::Body::empty())
            .unwrap();
        let answer = crate::api::router(d.clone())
            .oneshot(request)
            .await
            .unwrap();
        let body = axum::body::to_bytes(answer.into_body(), 1 << 20)
            .await
            .unwrap();
        serde_json::from_slice(&body).unwrap()
    })
}

/// The job index cannot be written (a full disk under the database): the
/// queue neither drops the job nor spins. It waits, backing off (at most a
/// few tries in seconds, where a tight loop made thousands), `/healthz` says
/// why, and once the index can be written again the job runs.
#[test]
fn an_index_that_cannot_be_written_makes_the_queue_back_off_and_say_why() {
    let dir = tempfile::tempdir().unwrap();
    let d = daemon(dir.path());
    let (allowed, tries) = &d.store.failing_writes;
    // The job's creation is the last write that succeeds.
    allowed.store(1, Ordering::SeqCst);
    let job = d
        .store
        .create_job(None, &json!({"solve": {"skip": true}}))
        .unwrap();
    d.wake(Wake::Job);
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    while d.problem.lock().unwrap().is_none() {
        assert!(std::time::Instant::now() < deadline, "no problem reported");
        std::thread::sleep(Duration::from_millis(10));
    }
    let first = tries.load(Ordering::SeqCst);
    let health = healthz(&d);
    assert_eq!(health["status"], "degraded", "{health}");
    let problem = health["problem"].as_str().unwrap();
    assert!(
        problem.contains("job index cannot be used") && problem.contains("store_db"),
        "{problem}"
    );
    // Measuring what happens in 2.5 s: with 1 s, 2 s, … between tries the
    // queue tries at most three more times.
    std::thread::sleep(Duration::from_millis(2500));
    let more = tries.load(Ordering::SeqCst) - first;
    assert!(more <= 3, "{more} writes tried in 2.5 s: the queue spins");
    assert_eq!(
        d.store.get(&job.id).unwrap().unwrap().state,
        JobState::Queued
    );
    allowed.store(u64::MAX, Ordering::SeqCst);
    let r = capture(&d, json!({"solve": {"skip": true}}));
    assert_eq!(r.state, JobState::Done);
    assert_eq!(
        d.store.get(&job.id).unwrap().unwrap().state,
        JobState::Done,
        "the first job ran too"
    );
    assert_eq!(healthz(&d)["status"], "ok");
    d.shutting_down.store(true, Ordering::SeqCst);
    d.wake(Wake::Shutdown);
}

/// A state change that must not be lost ([`Daemon::record`]) is tried again
/// after a pause while the index refuses it, `/healthz` saying why
/// meanwhile, and the problem clears once it is written; a change that no
/// longer applies (the job moved on) is not retried.
#[test]
fn a_final_state_the_index_refuses_is_retried_after_a_pause_not_dropped() {
    let dir = tempfile::tempdir().unwrap();
    let (d, _wake) = idle_daemon(dir.path());
    let job = d.store.create_job(None, &json!({})).unwrap();
    let mut calls = 0;
    let started = std::time::Instant::now();
    let mut seen_problem = None;
    let recorded = d.record(&job.id, "cancelled", || {
        calls += 1;
        if calls == 1 {
            let full = rusqlite::ffi::Error::new(rusqlite::ffi::SQLITE_FULL);
            return Err(crate::store::StoreError::db(
                "lamina.db",
                rusqlite::Error::SqliteFailure(full, None),
            ));
        }
        seen_problem = d.problem.lock().unwrap().clone();
        d.store.transition(&job.id, JobState::Cancelled, None)
    });
    assert_eq!(recorded.map(|j| j.state), Some(JobState::Cancelled));
    assert_eq!(calls, 2);
    assert!(started.elapsed() >= Duration::from_secs(1), "no pause");
    let problem = seen_problem.expect("the refusal was reported while it lasted");
    assert!(
        problem.contains("cannot record that job") && problem.contains("cancelled"),
        "{problem}"
    );
    assert_eq!(*d.problem.lock().unwrap(), None, "cleared once written");
    // Cancelled is final: making it failed no longer applies.
    let mut tries = 0;
    let again = d.record(&job.id, "failed", || {
        tries += 1;
        d.store.transition(&job.id, JobState::Failed, None)
    });
    assert!(again.is_none());
    assert_eq!(tries, 1);
}

#[test]
fn a_capture_without_room_is_refused_up_front_and_one_that_fills_the_disk_stops_before_the_reserve()
{
    let dir = tempfile::tempdir().unwrap();
    let d = daemon(dir.path());
    let reserve = d.config.store.reserve_mb << 20;
    // 100 KiB above the reserve: less than 54 frames of 48×48 take.
    d.space.replace(move || reserve + (100 << 10));
    let r = capture(&d, json!({"solve": {"skip": true}}));
    assert_eq!(r.state, JobState::Failed);
    let e = r.error.unwrap();
    assert_eq!(e.code, "disk_full", "{}", e.message);
    assert!(
        e.message.contains("its frames and results need"),
        "{}",
        e.message
    );
    assert!(!d.store.capture_dir(&r.id).exists(), "nothing was written");

    // Room at the start, then the disk fills: after the up-front check and
    // three stacks, the free space drops under the reserve.
    let calls = Arc::new(AtomicU64::new(0));
    let seen = calls.clone();
    d.space.replace(move || {
        if seen.fetch_add(1, Ordering::SeqCst) < 4 {
            10 << 30
        } else {
            reserve / 2
        }
    });
    let r = capture(&d, json!({"solve": {"skip": true}}));
    assert_eq!(r.state, JobState::Failed);
    let e = r.error.unwrap();
    assert_eq!(e.code, "disk_full", "{}", e.message);
    assert!(e.message.contains("the next stack need"), "{}", e.message);
    // What was written is the three whole stacks (and the ground truth),
    // all of it before the job was marked failed, and no manifest.
    let dir = d.store.capture_dir(&r.id);
    assert!(!dir.join("manifest.json").exists());
    fn tiffs(dir: &std::path::Path) -> usize {
        std::fs::read_dir(dir)
            .map(|d| {
                d.flatten()
                    .map(|e| {
                        let p = e.path();
                        if p.is_dir() && e.file_name() != "truth" {
                            tiffs(&p)
                        } else {
                            usize::from(p.extension().is_some_and(|x| x == "tiff"))
                        }
                    })
                    .sum()
            })
            .unwrap_or(0)
    }
    assert_eq!(tiffs(&dir), 9, "three stacks of three phases");
    // The index took the failure; what keeps the daemon from capturing is
    // the disk, and /healthz says so until space is freed.
    assert_eq!(*d.problem.lock().unwrap(), None);
    let health = healthz(&d);
    assert_eq!(health["status"], "degraded", "{health}");
    let problem = health["problem"].as_str().unwrap();
    assert!(
        problem.starts_with("disk_full") && problem.contains("reserve_mb"),
        "{problem}"
    );
    // The next job is refused up front, naming the space it needs, and
    // the queue then waits: nothing is retried (the sequencer sleeps).
    let r = capture(&d, json!({"solve": {"skip": true}}));
    assert_eq!(r.error.as_ref().unwrap().code, "disk_full");
    assert_eq!(r.attempts, 1, "{r:?}");
    assert!(
        r.error
            .unwrap()
            .message
            .contains("its frames and results need"),
    );
    d.space.replace(move || 10 << 30);
    assert_eq!(healthz(&d)["status"], "ok");
    d.shutting_down.store(true, Ordering::SeqCst);
    d.wake(Wake::Shutdown);
}

/// Queues the scan `body` (planned as `POST /api/v1/scans` plans it) and
/// waits until it has ended.
fn scan(d: &Arc<Daemon>, body: serde_json::Value) -> crate::store::JobRecord {
    let id = queue_scan(d, body);
    wait_job(d, &id, JobState::is_terminal)
}

/// Queues the scan `body`, planned as `POST /api/v1/scans` plans it.
fn queue_scan(d: &Arc<Daemon>, body: serde_json::Value) -> JobId {
    let request: crate::scan::plan::ScanRequest = serde_json::from_value(body.clone()).unwrap();
    let plan = request
        .plan(&crate::scan::plan::Geometry {
            grid_px: d.rig.resolution,
            mm_per_px: d.rig.mm_per_px.expect("the simulated painting's scale"),
            travel_mm: d.rig.stage_limits.map(|l| l.range_mm),
            max_tiles: 400,
        })
        .unwrap();
    let tiles = plan.journal();
    let job = d
        .store
        .create_scan(None, &body, &serde_json::to_value(&plan).unwrap(), &tiles)
        .unwrap();
    d.wake(Wake::Job);
    job.id
}

/// Waits (on the store's live events, at most five minutes) until job
/// `id` is in a state `until` accepts.
fn wait_job(d: &Daemon, id: &JobId, until: impl Fn(JobState) -> bool) -> crate::store::JobRecord {
    let mut rx = d.store.subscribe();
    let deadline = std::time::Instant::now() + Duration::from_secs(300);
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_time()
        .build()
        .unwrap();
    loop {
        let r = d.store.get(id).unwrap().unwrap();
        if until(r.state) {
            return r;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "job still {}",
            r.state
        );
        rt.block_on(async {
            let _ = tokio::time::timeout(Duration::from_millis(500), rx.recv()).await;
        });
    }
}

/// A 2 × 2 scan on the simulated rig runs to its mosaics: the stage is
/// homed, every tile is captured once (one capture job each, at the
/// position the stage reported) and solved at the scan's depths, and each
/// slice's mosaic is a pyramidal OME-TIFF of the stitched
/// size on disk.
#[test]
fn a_scan_captures_every_tile_once_and_stitches_its_slices() {
    let dir = tempfile::tempdir().unwrap();
    let d = painting_daemon(dir.path());
    let r = scan(
        &d,
        json!({"region_mm": {"x": [1.0, 9.0], "y": [2.0, 10.0]}, "overlap": 0.2,
               "solve": {"depths": [5.0, 15.0]}}),
    );
    assert_eq!(r.state, JobState::Done, "{:?}", r.error);
    let tiles = d.store.scan_tiles(&r.id).unwrap();
    assert_eq!(tiles.len(), 4);
    let mut captures = std::collections::BTreeSet::new();
    for t in &tiles {
        assert_eq!(t.state, crate::store::TileState::Solved, "{t:?}");
        assert_eq!(t.attempts, 1, "{t:?}");
        let measured = t.measured_mm.unwrap();
        assert!(
            (measured[0] - t.planned_mm[0]).abs() < 1e-9
                && (measured[1] - t.planned_mm[1]).abs() < 1e-9
        );
        let capture = d
            .store
            .get(t.capture_id.as_ref().unwrap())
            .unwrap()
            .unwrap();
        assert_eq!(capture.state, JobState::Done);
        captures.insert(capture.id);
    }
    assert_eq!(captures.len(), 4, "one capture job per tile");
    let events = d.store.events_after(&r.id, 0, 1 << 40).unwrap();
    let homed = events
        .iter()
        .position(|e| e.kind == "stage")
        .expect("homed");
    let first_move = events.iter().position(|e| e.kind == "tile").unwrap();
    assert!(
        homed < first_move,
        "the stage is homed before the first move"
    );
    let result = r.result.unwrap();
    let depths: Vec<f64> = serde_json::from_value(result["depths"].clone()).unwrap();
    assert!(!depths.is_empty());
    // Every tile was solved at those depths.
    for t in &tiles {
        let summary = lamina_capture::read_summary(
            &d.store
                .capture_dir(t.capture_id.as_ref().unwrap())
                .join("results"),
        )
        .unwrap();
        assert_eq!(summary.depths, depths, "tile {}", t.index);
    }
    let mosaics = result["mosaics"].as_array().unwrap();
    assert_eq!(mosaics.len(), depths.len());
    // 8 mm of region at 0.1 mm/px: 80 px (the tiles end at its far edge),
    // give or take the registration's fraction of a pixel.
    let scan_dir = dir.path().join("scans").join(r.id.as_str());
    for m in mosaics {
        let size: [u32; 2] = serde_json::from_value(m["size_px"].clone()).unwrap();
        assert!(size.iter().all(|s| (79..=82).contains(s)), "{m}");
        let bytes = std::fs::read(scan_dir.join(m["ome_tiff"].as_str().unwrap())).unwrap();
        // BigTIFF, little-endian: II, 43.
        assert_eq!(&bytes[..4], &[b'I', b'I', 43, 0]);
        assert!(scan_dir.join(m["png"].as_str().unwrap()).exists());
    }
    assert!(scan_dir.join("mosaics/registration.json").exists());
    // The top slice's mosaic against the painting's top layer over the
    // scanned area (from about 1, 2 mm: painting px 10, 20), inside a
    // 2-px margin.
    let painting = lamina_mock_hw::MockScene::builtin_painting(48, 48);
    let top = &painting.painting_truth().unwrap()[0].radiance;
    let mosaic =
        lamina_capture::read_plane(&scan_dir.join(mosaics[0]["ome_tiff"].as_str().unwrap()))
            .unwrap();
    let origin: [f64; 2] = serde_json::from_value(mosaics[0]["origin_mm"].clone()).unwrap();
    let at = [
        (origin[0] * 10.0).round() as usize,
        (origin[1] * 10.0).round() as usize,
    ];
    let (mut got, mut truth) = (Vec::new(), Vec::new());
    for y in 2..mosaic.height - 2 {
        for x in 2..mosaic.width - 2 {
            got.push(mosaic.data[y * mosaic.width + x]);
            truth.push(top.data[(at[1] + y) * top.width + at[0] + x]);
        }
    }
    let z = zncc(&got, &truth);
    eprintln!(
        "2 × 2 scan of the built-in painting: top-slice mosaic ZNCC {z:.3} against the painting"
    );
    assert!(z > 0.93, "top-slice mosaic ZNCC {z}");
    d.shutting_down.store(true, Ordering::SeqCst);
    d.wake(Wake::Shutdown);
}

/// The disk under scan `id` is full (under `[store] reserve_mb`) once two
/// of its tiles are captured, until the flag returned is set: the rig
/// thread asks for the free space before each tile, and the stand-in
/// reads the journal.
fn fill_disk_after_two_tiles(d: &Arc<Daemon>, id: &JobId) -> Arc<AtomicBool> {
    use crate::store::TileState::{Captured, Solved};
    let reserve = d.config.store.reserve_mb << 20;
    let freed = Arc::new(AtomicBool::new(false));
    let (store, id, flag) = (d.store.clone(), id.clone(), freed.clone());
    d.space.replace(move || {
        let captured = store
            .scan_tiles(&id)
            .map(|t| {
                t.iter()
                    .filter(|t| matches!(t.state, Captured | Solved))
                    .count()
            })
            .unwrap_or(0);
        if captured >= 2 && !flag.load(Ordering::SeqCst) {
            reserve / 2
        } else {
            10 << 30
        }
    });
    freed
}

/// The suspenders and the operator's pause: a scan asked to pause stops
/// at its next tile boundary, off the rig (`paused`, `operator_pause`),
/// and a resume queues it again; a disk that fills under the next tile's
/// needs pauses it (`disk_full`) before anything moves, and once space is
/// freed it resumes by itself (`[scan] resume_when_clear`) and completes,
/// every tile captured in one attempt.
#[test]
fn a_scan_pauses_when_asked_or_when_the_disk_fills_and_goes_on_after() {
    let dir = tempfile::tempdir().unwrap();
    let d = painting_daemon(dir.path());
    let body = json!({"region_mm": {"x": [1.0, 9.0], "y": [2.0, 10.0]}, "overlap": 0.2,
                      "solve": {"depths": [5.0, 15.0]}});
    // Asked before its first tile: paused there, nothing moved.
    let id = queue_scan(&d, body.clone());
    d.request_pause(&id);
    let r = wait_job(&d, &id, |s| s == JobState::Paused || s.is_terminal());
    assert_eq!(r.state, JobState::Paused, "{:?}", r.error);
    assert_eq!(r.error.as_ref().unwrap().code, "operator_pause");
    let tiles = d.store.scan_tiles(&id).unwrap();
    assert!(
        tiles
            .iter()
            .all(|t| t.state == crate::store::TileState::Pending && t.attempts == 0)
    );
    // Other jobs run while it waits: the rig is free.
    let other = capture(&d, json!({"pitches": [4], "solve": {"skip": true}}));
    assert_eq!(other.state, JobState::Done, "{:?}", other.error);

    // The disk fills once two tiles are captured.
    let freed = fill_disk_after_two_tiles(&d, &id);
    d.transition_from(&id, JobState::Paused, JobState::Queued)
        .unwrap();
    d.wake(Wake::Job);
    let r = wait_job(&d, &id, |s| s == JobState::Paused || s.is_terminal());
    assert_eq!(r.state, JobState::Paused, "{:?}", r.error);
    let why = r.error.clone().unwrap();
    assert_eq!(why.code, "disk_full", "{}", why.message);
    assert!(why.message.contains("tile 2"), "{}", why.message);
    let states = tile_states(&d, &id);
    use crate::store::TileState::{Captured, Pending, Solved};
    assert!(
        states[..2].iter().all(|s| matches!(s, Captured | Solved))
            && states[2..] == [Pending, Pending],
        "{states:?}"
    );
    // Freed: it goes on by itself and ends with its mosaics.
    freed.store(true, Ordering::SeqCst);
    let r = wait_job(&d, &id, JobState::is_terminal);
    assert_eq!(r.state, JobState::Done, "{:?}", r.error);
    let tiles = d.store.scan_tiles(&id).unwrap();
    for t in &tiles {
        assert_eq!((t.state, t.attempts), (Solved, 1), "{t:?}");
    }
    // Three runs (paused, paused, done), each homed before its first move.
    let events = d.store.events_after(&id, 0, 1 << 40).unwrap();
    let runs: Vec<usize> = events
        .iter()
        .enumerate()
        .filter(|(_, e)| e.kind == "state" && e.data["state"] == "running")
        .map(|(i, _)| i)
        .collect();
    assert_eq!(runs.len(), 3, "{runs:?}");
    let from: Vec<&str> = events
        .iter()
        .filter(|e| e.kind == "state" && e.data["state"] == "queued")
        .filter_map(|e| e.data["from"].as_str())
        .collect();
    assert_eq!(from, ["paused", "paused"], "how it was queued again");
    for &run in &runs {
        let next_stage = events[run..].iter().position(|e| e.kind == "stage");
        let next_move = events[run..]
            .iter()
            .position(|e| e.kind == "tile" && e.data["state"] == "moving");
        if let Some(m) = next_move {
            assert!(next_stage.unwrap() < m, "homed before moving");
        }
    }
    d.shutting_down.store(true, Ordering::SeqCst);
    d.wake(Wake::Shutdown);
}

/// The journal's tile states of scan `id`, in tile order.
fn tile_states(d: &Daemon, id: &JobId) -> Vec<crate::store::TileState> {
    d.store
        .scan_tiles(id)
        .unwrap()
        .iter()
        .map(|t| t.state)
        .collect()
}

fn depth_list(v: &serde_json::Value) -> Vec<f64> {
    serde_json::from_value(v.clone()).unwrap_or_default()
}

fn zncc(a: &[f32], b: &[f32]) -> f64 {
    let n = a.len() as f64;
    let mean = |v: &[f32]| v.iter().map(|&x| f64::from(x)).sum::<f64>() / n;
    let (ma, mb) = (mean(a), mean(b));
    let (mut ab, mut aa, mut bb) = (0.0, 0.0, 0.0);
    for (&x, &y) in a.iter().zip(b) {
        let (x, y) = (f64::from(x) - ma, f64::from(y) - mb);
        ab += x * y;
        aa += x * x;
        bb += y * y;
    }
    ab / (aa * bb).sqrt()
}

/// [`daemon_on`] with `faults` injected into the simulated rig and the
/// config `tweak`ed, with its rig threads running; also gives a handle on
/// the simulated rig (to read its exposure counter).
fn faulty_daemon_on(
    dir: &std::path::Path,
    mut scene: lamina_mock_hw::MockScene,
    faults: Vec<lamina_mock_hw::Fault>,
    tweak: impl FnOnce(&mut Config),
) -> (Arc<Daemon>, lamina_mock_hw::MockRig) {
    scene.medium.psf_radius_px = 8;
    scene.timing.time_scale = 0.0;
    let mut config = Config::default();
    config.rig.mock = true;
    tweak(&mut config);
    let (store, _) = Store::open(dir, OpenOptions::default()).unwrap();
    let sim = lamina_mock_hw::MockRig::new(scene, faults).unwrap();
    let rig = crate::rig::open_with(
        &config,
        &crate::simulated::over(sim.clone(), &config, &[]).unwrap(),
    )
    .unwrap();
    (
        running(Daemon::new(config, Arc::new(store), rig, None)),
        sim,
    )
}

/// The drift check of a scan (`[scan] drift_check_every`): the rig is
/// aligned, the scan's first tile passes its check and is captured, then
/// the camera is knocked (the simulated rig's `shift` fault, at the first
/// exposure of the next tile's drift check): that check fails, and the scan
/// pauses (`calibration_drift`, naming the drift) with the tile back to
/// `pending`, nothing failed.
#[test]
fn a_scan_pauses_when_the_rig_drifts() {
    use crate::store::TileState::{Captured, Pending, Solved};
    use lamina_calibration::{CodeOptions, CodeSet, DriftCheck};
    use lamina_mock_hw::{Fault, FaultKind};

    // Exposures, rig-wide: the alignment's patterns (one frame each),
    // then per tile its drift check and its capture's frames.
    let (w, h) = (48, 48);
    let align = CodeSet::new(w, h, CodeOptions::default()).unwrap().len() as u64;
    let check = DriftCheck::new(w, h, CodeOptions::default())
        .unwrap()
        .patterns()
        .len() as u64;
    let frames = super::plan::CaptureRequest::default()
        .resolve(&Config::default().capture, (w, h))
        .unwrap()
        .frame_count() as u64;
    // Knocked right after tile 0: at the first frame of tile 1's check.
    let knock = align + check + frames;
    let dir = tempfile::tempdir().unwrap();
    let (d, sim) = faulty_daemon_on(
        dir.path(),
        lamina_mock_hw::MockScene::builtin_painting(w, h),
        vec![Fault::new(FaultKind::Shift, knock)],
        |c| c.scan.drift_check_every = 1,
    );

    // Aligned first: the drift check compares with the alignment.
    let cal = d
        .store
        .create_job_of(
            crate::store::JobKind::Calibration,
            Some("calibrate align"),
            &json!({"kind": "align"}),
        )
        .unwrap();
    d.wake(Wake::Job);
    let cal = wait_job(&d, &cal.id, JobState::is_terminal);
    assert_eq!(cal.state, JobState::Done, "{:?}", cal.error);
    assert_eq!(sim.exposure_requests(), align, "one exposure per pattern");

    let id = queue_scan(
        &d,
        json!({"region_mm": {"x": [1.0, 9.0], "y": [2.0, 10.0]}, "overlap": 0.2,
               "solve": {"depths": [5.0, 15.0]}}),
    );
    let r = wait_job(&d, &id, |s| s == JobState::Paused || s.is_terminal());
    assert_eq!(r.state, JobState::Paused, "{:?}", r.error);
    let why = r.error.unwrap();
    assert_eq!(why.code, "calibration_drift", "{}", why.message);
    // "tile 1 (…): the rig drifted 3.00 projector px since its alignment
    // (threshold 0.30 px): …"
    let drift: f64 = why
        .message
        .split("the rig drifted ")
        .nth(1)
        .and_then(|m| m.split(" projector px").next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no drift in {}", why.message));
    eprintln!(
        "knocked at exposure {knock} ({align} alignment + {check} check + {frames} frames); {}",
        why.message
    );
    assert!(why.message.starts_with("tile 1 "), "{}", why.message);
    assert!(
        (drift - FaultKind::SHIFT_PX).abs() < 0.5,
        "measured {drift} px for a {} px knock",
        FaultKind::SHIFT_PX
    );
    // Tile 0's check and capture, then all of tile 1's check: the knock
    // fell where it was meant to.
    assert_eq!(sim.exposure_requests(), align + 2 * check + frames);
    assert_eq!(sim.camera_moved(), [FaultKind::SHIFT_PX, 0.0]);

    let tiles = d.store.scan_tiles(&id).unwrap();
    let states: Vec<_> = tiles.iter().map(|t| t.state).collect();
    assert!(
        matches!(states[0], Captured | Solved) && states[1..] == [Pending, Pending, Pending],
        "{states:?}"
    );
    // Tile 0 asked for the check, passed it and was captured and solved.
    let first = tiles[0].capture_id.clone().unwrap();
    let first = wait_job(&d, &first, JobState::is_terminal);
    assert_eq!(first.state, JobState::Done, "{:?}", first.error);
    assert_eq!(first.request["drift_check"], true);
    // Tile 1's capture failed on its check, before any frame was stored.
    let second = tiles[1].capture_id.clone().expect("tile 1 was attempted");
    let second = d.store.get(&second).unwrap().unwrap();
    assert_eq!(second.state, JobState::Failed);
    assert_eq!(second.error.unwrap().code, "calibration_drift");
    assert_eq!(tiles[1].attempts, 1, "{:?}", tiles[1]);
    d.shutting_down.store(true, Ordering::SeqCst);
    d.wake(Wake::Shutdown);
}

/// A resumed scan first returns to its last captured tile and checks the
/// view there against the tile's stored frames (`[scan] return_check`): a
/// painting moved on its easel while the scan waited (0.4 mm, 4 px) is
/// found and pauses the scan (`scan_position_lost`) before any tile is
/// taken; put back, the next resume's check finds it in place and the scan
/// completes, every tile captured once.
#[test]
fn a_resumed_scan_checks_it_is_back_where_it_left_off() {
    use crate::store::TileState::{Captured, Pending, Solved};
    let dir = tempfile::tempdir().unwrap();
    let (d, sim) = faulty_daemon_on(
        dir.path(),
        lamina_mock_hw::MockScene::builtin_painting(48, 48),
        Vec::new(),
        |c| c.scan.resume_when_clear = false,
    );
    let body = json!({"region_mm": {"x": [1.0, 9.0], "y": [2.0, 10.0]}, "overlap": 0.2,
                      "solve": {"depths": [5.0, 15.0]}});
    let id = queue_scan(&d, body);
    // Paused by a full disk once two tiles are captured, so that it runs
    // again with tiles left.
    let freed = fill_disk_after_two_tiles(&d, &id);
    let r = wait_job(&d, &id, |s| s == JobState::Paused || s.is_terminal());
    assert_eq!(r.error.as_ref().map(|e| e.code.as_str()), Some("disk_full"));
    freed.store(true, Ordering::SeqCst);
    let checks = |d: &Daemon| -> Vec<serde_json::Value> {
        d.store
            .events_after(&id, 0, 1 << 40)
            .unwrap()
            .into_iter()
            .filter(|e| e.kind == "return_check")
            .map(|e| e.data)
            .collect()
    };
    assert!(checks(&d).is_empty(), "no check on the first run");

    // Someone moves the painting 0.4 mm to the right while it waits.
    sim.window().move_painting_mm([0.4, 0.0]);
    d.transition_from(&id, JobState::Paused, JobState::Queued)
        .unwrap();
    d.wake(Wake::Job);
    let r = wait_job(&d, &id, |s| s == JobState::Paused || s.is_terminal());
    let why = r.error.clone().unwrap();
    assert_eq!(why.code, "scan_position_lost", "{}", why.message);
    assert!(why.message.contains("tile 1"), "{}", why.message);
    let found = checks(&d);
    assert_eq!(found.len(), 1, "{found:?}");
    assert_eq!(found[0]["tile"], 1);
    let shift: Vec<f64> = serde_json::from_value(found[0]["shift_px"].clone()).unwrap();
    eprintln!("painting moved 4 px: the return check found a shift of {shift:?} px");
    assert!(
        (3.7..4.3).contains(&shift[0].abs()) && shift[1].abs() < 0.3,
        "{shift:?}"
    );
    let states = tile_states(&d, &id);
    assert!(
        states[2..] == [Pending, Pending]
            && states[..2].iter().all(|s| matches!(s, Captured | Solved)),
        "nothing was taken after the failed check: {states:?}"
    );

    // Put back: the check passes and the scan completes.
    sim.window().move_painting_mm([0.0, 0.0]);
    d.transition_from(&id, JobState::Paused, JobState::Queued)
        .unwrap();
    d.wake(Wake::Job);
    let r = wait_job(&d, &id, |s| s == JobState::Paused || s.is_terminal());
    assert_eq!(r.state, JobState::Done, "{:?} {:?}", r.error, checks(&d));
    let found = checks(&d);
    assert_eq!(found.len(), 2, "{found:?}");
    let shift: Vec<f64> = serde_json::from_value(found[1]["shift_px"].clone()).unwrap();
    eprintln!("painting back in place: the return check found a shift of {shift:?} px");
    assert!(shift[0].hypot(shift[1]) < 0.3, "{shift:?}");
    assert!(found[1]["zncc"].as_f64().unwrap() > 0.9, "{found:?}");
    for t in d.store.scan_tiles(&id).unwrap() {
        assert_eq!((t.state, t.attempts), (Solved, 1), "{t:?}");
    }
    d.shutting_down.store(true, Ordering::SeqCst);
    d.wake(Wake::Shutdown);
}

/// Depths selected on two sample tiles (`select_tiles`), taken first: the
/// first and the last of the plan are captured before the others, each
/// records what selection chose on it, the scan's depths are those found
/// on half of them, and every tile ends solved at the scan's depths (a
/// sample whose own choice differed is solved again from its frames).
#[test]
fn a_scan_selects_its_depths_on_sample_tiles_taken_first() {
    let dir = tempfile::tempdir().unwrap();
    let d = painting_daemon(dir.path());
    let r = scan(
        &d,
        json!({"region_mm": {"x": [1.0, 9.0], "y": [2.0, 10.0]}, "overlap": 0.2,
               "select_tiles": 2}),
    );
    assert_eq!(r.state, JobState::Done, "{:?}", r.error);
    let events = d.store.events_after(&r.id, 0, 1 << 40).unwrap();
    let order: Vec<u64> = events
        .iter()
        .filter(|e| e.kind == "tile" && e.data["state"] == "capturing")
        .map(|e| e.data["index"].as_u64().unwrap())
        .collect();
    assert_eq!(order, [0, 3, 1, 2], "the samples first");
    let selections: Vec<&serde_json::Value> = events
        .iter()
        .filter(|e| e.kind == "tile_selection")
        .map(|e| &e.data)
        .collect();
    assert_eq!(selections.len(), 2, "{selections:?}");
    // Each sample tile's verdict on the depths selected on it (its summary
    // then is the re-solve's at the scan's depths, which records none): a
    // message exactly when they are not well determined.
    for sel in &selections {
        let well = sel["well_determined"].as_bool();
        assert!(well.is_some(), "{sel}");
        assert_eq!(sel["message"].is_string(), well == Some(false), "{sel}");
    }
    let chosen = events
        .iter()
        .find(|e| e.kind == "depths")
        .expect("the scan's depths");
    assert_eq!(chosen.data["selected_on"], json!([0, 3]));
    let depths: Vec<f64> = serde_json::from_value(chosen.data["depths"].clone()).unwrap();
    let result = r.result.unwrap();
    let scan_depths: Vec<f64> = serde_json::from_value(result["depths"].clone()).unwrap();
    assert_eq!(depths, scan_depths);
    // Every tile's own choice is on record: the samples' from their
    // selections, the others' from a selection run beside their solve.
    let per_tile = result["selection_per_tile"].as_array().unwrap();
    eprintln!("selection per tile: {per_tile:?}");
    let tiles: Vec<(u64, bool)> = per_tile
        .iter()
        .map(|t| (t["tile"].as_u64().unwrap(), t["sample"].as_bool().unwrap()))
        .collect();
    assert_eq!(tiles, [(0, true), (1, false), (2, false), (3, true)]);
    assert!(
        per_tile
            .iter()
            .all(|t| !depth_list(&t["depths"]).is_empty()),
        "{per_tile:?}"
    );
    eprintln!(
        "selected on tiles 0 and 3: {} and {}; the scan's depths {depths:?}",
        selections[0]["depths"], selections[1]["depths"]
    );
    for t in d.store.scan_tiles(&r.id).unwrap() {
        let capture = t.capture_id.as_ref().unwrap();
        let summary =
            lamina_capture::read_summary(&d.store.capture_dir(capture).join("results")).unwrap();
        assert_eq!(summary.depths, depths, "tile {}", t.index);
        let own: Option<Vec<f64>> = selections
            .iter()
            .find(|s| s["tile"] == t.index)
            .map(|s| serde_json::from_value(s["depths"].clone()).unwrap());
        let again = d
            .store
            .events_after(capture, 0, 1 << 40)
            .unwrap()
            .iter()
            .filter(|e| e.kind == "solved_again")
            .count();
        let differed = own.is_some_and(|o| o != depths);
        assert_eq!(again, usize::from(differed), "tile {}", t.index);
    }
    d.shutting_down.store(true, Ordering::SeqCst);
    d.wake(Wake::Shutdown);
}
