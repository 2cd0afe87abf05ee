//! The rig thread in process, on a simulated rig that never waits: the
//! disk-space guard before and during a capture.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use serde_json::json;

use crate::config::Config;
use crate::daemon::{Daemon, Wake};
use crate::store::{JobId, JobState, OpenOptions, Store};

/// A daemon on a 48×48 simulated rig at virtual time, its rig and solver
/// threads running.
fn daemon(dir: &std::path::Path) -> Arc<Daemon> {
    let mut scene = lamina_mock_hw::MockScene::builtin(48, 48);
    scene.medium.psf_radius_px = 8;
    scene.timing.time_scale = 0.0;
    let mut config = Config::default();
    config.rig.mock = true;
    let (store, _) = Store::open(
        dir,
        OpenOptions {
            requeue_interrupted: false,
        },
    )
    .unwrap();
    let sim = lamina_mock_hw::MockRig::new(scene, Vec::new()).unwrap();
    let rig = crate::rig::open_with(&config, &crate::simulated::over(sim, &config, &[]).unwrap())
        .unwrap();
    let (daemon, wake) = Daemon::new(config, Arc::new(store), rig, None);
    let (solver, _) = super::solve::spawn(daemon.clone()).unwrap();
    super::spawn(daemon.clone(), wake, solver).unwrap();
    daemon
}

/// Queues a capture and waits (on the store's live events, at most a
/// minute) until it has ended.
fn capture(d: &Daemon, request: serde_json::Value) -> crate::store::JobRecord {
    let mut rx = d.store.subscribe();
    let job = d.store.create_job(None, &request).unwrap();
    d.wake(Wake::Job);
    let id: JobId = job.id;
    let deadline = std::time::Instant::now() + Duration::from_secs(60);
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_time()
        .build()
        .unwrap();
    loop {
        let r = d.store.get(&id).unwrap().unwrap();
        if r.state.is_terminal() {
            return r;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "job still {}",
            r.state
        );
        // Woken by the job's next event (or, at worst, polled each 200 ms).
        rt.block_on(async {
            let _ = tokio::time::timeout(Duration::from_millis(200), rx.recv()).await;
        });
    }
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
