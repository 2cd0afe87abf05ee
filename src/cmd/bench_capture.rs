//! The daemon's figures for `lamina bench --only capture` (not a test):
//!
//! - **capture overhead**: wall time of a 54-frame capture on the simulated
//!   rig with 10 ms exposure and 5 ms readout (projector latency 0), divided
//!   by 54 × 15 ms — unloaded, and with 200 HTTP clients (100 polling the
//!   status every 100 ms, 100 following the event stream) during the capture;
//! - **latency** from the last frame grabbed to the slices written, for a
//!   1024 × 1024 projector grid (depths given), with `--method hfi` and
//!   `--method model`;
//! - **followers**: the frame loop and the solve of a capture with 500
//!   clients following its event stream, against none (the goal: within 2 %
//!   and 10 %).
//!
//! Everything runs in this process: a store in a temporary directory, the
//! sequencer and solver threads, and (loaded cases) the HTTP API on
//! loopback, served by the daemon's own server ([`crate::server`]).

use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use serde_json::{Value, json};

use crate::config::Config;
use crate::daemon::{Daemon, Wake};
use crate::store::{JobState, OpenOptions, Store};

/// One figure.
#[derive(Debug)]
pub struct Figure {
    /// What was measured.
    pub variant: String,
    /// Grid side, px.
    pub size: usize,
    /// Seconds.
    pub seconds: f64,
    /// Human summary.
    pub extra: String,
    /// Machine-readable details.
    pub details: Value,
}

struct Running {
    daemon: Arc<Daemon>,
    _dir: tempfile::TempDir,
}

fn start(size: u32) -> Result<Running> {
    let dir = tempfile::tempdir()?;
    let mut scene = lamina_mock_hw::MockScene::builtin(size, size);
    scene.timing.projector_latency_us = 0;
    scene.timing.readout_us = 5_000;
    scene.timing.time_scale = 1.0;
    let mut config = Config::default();
    config.rig.mock = true;
    config.capture.exposure_us = 10_000;
    let (store, _) =
        Store::open(dir.path(), OpenOptions::default()).map_err(|e| anyhow::anyhow!("{e}"))?;
    let sim = lamina_mock_hw::MockRig::new(scene, Vec::new())?;
    let rig = crate::rig::open_with(&config, &crate::simulated::over(sim, &config, &[])?)?;
    let (daemon, wake) = Daemon::new(
        config,
        Arc::new(store),
        rig,
        Some("bench-token-0123456789".into()),
    );
    let (solver, _) = crate::sequencer::solve::spawn(daemon.clone())?;
    crate::sequencer::spawn(daemon.clone(), wake, solver)?;
    Ok(Running { daemon, _dir: dir })
}

fn wait_final(d: &Daemon, id: &crate::store::JobId, limit: Duration) -> Result<()> {
    let t = Instant::now();
    loop {
        let r = d.store.get(id)?.context("job vanished")?;
        if r.state.is_terminal() {
            if r.state != JobState::Done {
                bail!("capture ended {}: {:?}", r.state.as_str(), r.error);
            }
            return Ok(());
        }
        if t.elapsed() > limit {
            bail!("capture did not finish in {limit:?}");
        }
        // A benchmark poll, not synchronisation under test.
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Seconds since midnight of an RFC 3339 UTC time (the events' `at`).
fn day_seconds(at: &str) -> f64 {
    let t = at
        .split('T')
        .nth(1)
        .unwrap_or("0:0:0Z")
        .trim_end_matches('Z');
    let mut parts = t.split(':').map(|p| p.parse::<f64>().unwrap_or(0.0));
    let (h, m, s) = (
        parts.next().unwrap_or(0.0),
        parts.next().unwrap_or(0.0),
        parts.next().unwrap_or(0.0),
    );
    h * 3600.0 + m * 60.0 + s
}

/// A job's state changes with their times (seconds of the day).
type States = Vec<(String, f64)>;

/// Times of a job's events: the state changes, the last frame event, and the
/// number of re-takes.
fn timeline(d: &Daemon, id: &crate::store::JobId) -> Result<(States, f64, u64)> {
    let events = d.store.events_after(id, 0, 100_000)?;
    let mut states = Vec::new();
    let mut last_frame = f64::NAN;
    let mut retakes = 0;
    for e in &events {
        match e.kind.as_str() {
            "state" => states.push((
                e.data["state"].as_str().unwrap_or("").to_string(),
                day_seconds(&e.at),
            )),
            "frame" => last_frame = day_seconds(&e.at),
            "retake" => retakes += 1,
            _ => {}
        }
    }
    Ok((states, last_frame, retakes))
}

fn state_at(states: &[(String, f64)], name: &str) -> f64 {
    states
        .iter()
        .find(|(s, _)| s == name)
        .map_or(f64::NAN, |(_, t)| *t)
}

/// Frame timestamps (wall, ns) from the manifest: first and last.
fn frame_span(d: &Daemon, id: &crate::store::JobId) -> Result<(u64, u64, usize)> {
    let m = lamina_capture::CaptureDir::open(&d.store.capture_dir(id))?.manifest;
    let ts: Vec<u64> = m.frames.iter().filter_map(|f| f.timestamp_ns).collect();
    Ok((
        *ts.iter().min().context("no frames")?,
        *ts.iter().max().context("no frames")?,
        ts.len(),
    ))
}

fn one_capture(r: &Running, request: Value) -> Result<(crate::store::JobId, f64, f64, u64)> {
    let d = &r.daemon;
    let job = d.store.create_job(None, &request)?;
    d.wake(Wake::Job);
    wait_final(d, &job.id, Duration::from_secs(3600))?;
    let (states, _, retakes) = timeline(d, &job.id)?;
    let wall = state_at(&states, "solving") - state_at(&states, "running");
    let (first, last, n) = frame_span(d, &job.id)?;
    // First to last frame spans n − 1 frame periods.
    let loop_wall = (last - first) as f64 * 1e-9 * n as f64 / (n - 1) as f64;
    Ok((job.id, wall, loop_wall, retakes))
}

/// Capture overhead, unloaded and with 200 clients.
pub fn overhead() -> Result<Vec<Figure>> {
    let ideal = 54.0 * 0.015;
    let r = start(96)?;
    let skip = json!({"solve": {"skip": true}});
    // Warm the mock's render cache (the first capture renders each pattern).
    one_capture(&r, skip.clone())?;
    let mut out = Vec::new();
    let mut unloaded = Vec::new();
    for _ in 0..3 {
        unloaded.push(one_capture(&r, skip.clone())?);
    }
    let best = unloaded.iter().map(|u| u.1).fold(f64::INFINITY, f64::min);
    let best_loop = unloaded.iter().map(|u| u.2).fold(f64::INFINITY, f64::min);
    out.push(Figure {
        variant: "54-frame capture, 10 ms exposure + 5 ms readout, unloaded".into(),
        size: 96,
        seconds: best,
        extra: format!(
            "overhead {:.3} (running→stored), {:.3} (first→last frame); ideal {ideal:.2} s",
            best / ideal,
            best_loop / ideal
        ),
        details: json!({"ratio": best / ideal, "frame_loop_ratio": best_loop / ideal,
                        "runs": unloaded.iter().map(|u| u.1).collect::<Vec<_>>()}),
    });

    // The simulated devices alone, driven in the same lockstep without the
    // sequencer: what the mock itself costs per frame (it synthesises each
    // frame's noise when the frame is read out).
    let alone = mock_alone()?;
    out.push(Figure {
        variant: "the mock rig alone: show + trigger + grab, 54 frames".into(),
        size: 96,
        seconds: alone,
        extra: format!(
            "{:.3} of ideal; the sequencer adds {:+.1}%",
            alone / ideal,
            100.0 * (best_loop / alone - 1.0)
        ),
        details: json!({"ratio": alone / ideal, "sequencer_vs_mock": best_loop / alone}),
    });

    // The same with 200 HTTP clients during the capture.
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let base = serve_api(&runtime, &r.daemon, 256)?;
    let job = r.daemon.store.create_job(None, &skip)?;
    let id = job.id.to_string();
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let answers = Arc::new(std::sync::Mutex::new(Vec::<(u64, u64)>::new()));
    let ready = Arc::new(std::sync::Barrier::new(201));
    let mut clients = Vec::new();
    for c in 0..200 {
        let (base, id, stop, answers, ready) = (
            base.clone(),
            id.clone(),
            stop.clone(),
            answers.clone(),
            ready.clone(),
        );
        clients.push(std::thread::spawn(move || {
            let http = reqwest::blocking::Client::new();
            let (mut ok, mut failed) = (0u64, 0u64);
            ready.wait();
            if c % 2 == 0 {
                while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                    match http.get(format!("{base}/api/v1/captures/{id}")).send() {
                        Ok(r) if r.status().is_success() => ok += 1,
                        _ => failed += 1,
                    }
                    std::thread::sleep(Duration::from_millis(100));
                }
            } else {
                match http
                    .get(format!("{base}/api/v1/captures/{id}/events"))
                    .send()
                {
                    Ok(r) if r.status().is_success() => {
                        let text = r.text().unwrap_or_default();
                        ok += text.lines().filter(|l| l.starts_with("id:")).count() as u64;
                    }
                    _ => failed += 1,
                }
            }
            answers.lock().expect("answers").push((ok, failed));
        }));
    }
    ready.wait();
    std::thread::sleep(Duration::from_millis(300));
    r.daemon.wake(Wake::Job);
    wait_final(&r.daemon, &job.id, Duration::from_secs(600))?;
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    for c in clients {
        let _ = c.join();
    }
    let (states, _, retakes) = timeline(&r.daemon, &job.id)?;
    let wall = state_at(&states, "solving") - state_at(&states, "running");
    let (first, last, n) = frame_span(&r.daemon, &job.id)?;
    let loop_wall = (last - first) as f64 * 1e-9 * n as f64 / (n - 1) as f64;
    let answers = answers.lock().expect("answers").clone();
    let served = answers.iter().filter(|(ok, _)| *ok > 0).count();
    let total_ok: u64 = answers.iter().map(|a| a.0).sum();
    let total_failed: u64 = answers.iter().map(|a| a.1).sum();
    out.push(Figure {
        variant: "the same with 200 clients (100 polling status every 100 ms, 100 on SSE)".into(),
        size: 96,
        seconds: wall,
        extra: format!(
            "{:+.1}% vs unloaded (frame loop {:+.1}%); {served}/200 clients answered, {total_ok} answers, {total_failed} errors, {retakes} re-takes",
            100.0 * (wall / best - 1.0),
            100.0 * (loop_wall / best_loop - 1.0)
        ),
        details: json!({"ratio_to_unloaded": wall / best, "frame_loop_ratio_to_unloaded": loop_wall / best_loop,
                        "clients_answered": served, "answers": total_ok, "errors": total_failed, "retakes": retakes}),
    });
    Ok(out)
}

/// Serves the daemon's API on a free loopback port through the daemon's own
/// server, allowing `max_connections`; returns its base URL.
fn serve_api(
    runtime: &tokio::runtime::Runtime,
    daemon: &Arc<Daemon>,
    max_connections: usize,
) -> Result<String> {
    raise_open_file_limit();
    let mut server = daemon.config.server.clone();
    server.max_connections = max_connections;
    let limits = crate::server::Limits::new(&server)?;
    let loopback = std::net::SocketAddr::from(([127, 0, 0, 1], 0));
    let listener = runtime.block_on(async { crate::server::bind(loopback) })?;
    let addr = listener.local_addr()?;
    let app = crate::api::router(daemon.clone());
    runtime.spawn(crate::server::serve_http(
        listener,
        app,
        limits,
        std::future::pending(),
    ));
    Ok(format!("http://{addr}"))
}

/// Raises this process's soft open-file limit to its hard limit (the loaded
/// cases open hundreds of sockets at both ends).
fn raise_open_file_limit() {
    use rustix::process::{Resource, Rlimit, getrlimit, setrlimit};
    let lim = getrlimit(Resource::Nofile);
    let _ = setrlimit(
        Resource::Nofile,
        Rlimit {
            current: lim.maximum,
            maximum: lim.maximum,
        },
    );
}

/// Solve time of job `id`: from `solving` to `done`.
fn solve_seconds(d: &Daemon, id: &crate::store::JobId) -> Result<f64> {
    let (states, _, _) = timeline(d, id)?;
    Ok(state_at(&states, "done") - state_at(&states, "solving"))
}

/// One capture (solved with `--method model` at two given depths) with
/// `followers` clients on its event stream from before its first frame to
/// its end: (frame loop seconds, solve seconds, events the job has, how
/// many followers got every one of them).
fn followed_capture(r: &Running, base: &str, followers: usize) -> Result<(f64, f64, usize, usize)> {
    let d = &r.daemon;
    let job = d.store.create_job(
        None,
        &json!({"solve": {"depths": [5.0, 15.0], "method": "model"}}),
    )?;
    let id = job.id.to_string();
    let ready = Arc::new(std::sync::Barrier::new(followers + 1));
    let mut clients = Vec::new();
    for _ in 0..followers {
        let (base, id, ready) = (base.to_string(), id.clone(), ready.clone());
        clients.push(std::thread::spawn(move || -> usize {
            let http = reqwest::blocking::Client::builder()
                .timeout(Duration::from_secs(600))
                .build()
                .expect("HTTP client");
            let response = http
                .get(format!("{base}/api/v1/captures/{id}/events"))
                .send();
            ready.wait();
            match response {
                Ok(r) if r.status().is_success() => r
                    .text()
                    .unwrap_or_default()
                    .lines()
                    .filter(|l| l.starts_with("id:"))
                    .count(),
                _ => 0,
            }
        }));
    }
    // Every follower has its answer's head: all are attached.
    ready.wait();
    d.wake(Wake::Job);
    wait_final(d, &job.id, Duration::from_secs(3600))?;
    let got: Vec<usize> = clients.into_iter().map(|c| c.join().unwrap_or(0)).collect();
    let (first, last, n) = frame_span(d, &job.id)?;
    let loop_wall = (last - first) as f64 * 1e-9 * n as f64 / (n - 1) as f64;
    let solve = solve_seconds(d, &job.id)?;
    let events = d.store.events_after(&job.id, 0, u64::MAX >> 1)?.len();
    let complete = got.iter().filter(|&&n| n == events).count();
    Ok((loop_wall, solve, events, complete))
}

/// Frame loop and solve with 500 event followers, against none: the best
/// of three captures each, alternated so that drift hits both alike.
pub fn followers(size: u32) -> Result<Vec<Figure>> {
    const FOLLOWERS: usize = 500;
    let r = start(size)?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let base = serve_api(&runtime, &r.daemon, 1024)?;
    // Warm the mock's render cache and the solver's plans.
    followed_capture(&r, &base, 0)?;
    let (mut alone, mut loaded) = (Vec::new(), Vec::new());
    for _ in 0..3 {
        alone.push(followed_capture(&r, &base, 0)?);
        loaded.push(followed_capture(&r, &base, FOLLOWERS)?);
    }
    let best = |runs: &[(f64, f64, usize, usize)], pick: fn(&(f64, f64, usize, usize)) -> f64| {
        runs.iter().map(pick).fold(f64::INFINITY, f64::min)
    };
    let (loop_alone, solve_alone) = (best(&alone, |r| r.0), best(&alone, |r| r.1));
    let (loop_loaded, solve_loaded) = (best(&loaded, |r| r.0), best(&loaded, |r| r.1));
    let events: Vec<usize> = loaded.iter().map(|r| r.2).collect();
    let complete: Vec<usize> = loaded.iter().map(|r| r.3).collect();
    let loop_change = 100.0 * (loop_loaded / loop_alone - 1.0);
    let solve_change = 100.0 * (solve_loaded / solve_alone - 1.0);
    Ok(vec![Figure {
        variant: format!("{FOLLOWERS} event followers during a capture and its solve"),
        size: size as usize,
        seconds: solve_loaded,
        extra: format!(
            "frame loop {loop_change:+.1}% (goal within 2 %), solve {solve_change:+.1}% (goal within 10 %): {solve_alone:.2} s alone, {solve_loaded:.2} s followed; followers that got every event: {complete:?} of {FOLLOWERS} (events {events:?})"
        ),
        details: json!({"followers": FOLLOWERS, "frame_loop_s": {"alone": loop_alone, "followed": loop_loaded},
                        "solve_s": {"alone": solve_alone, "followed": solve_loaded},
                        "frame_loop_change_pct": loop_change, "solve_change_pct": solve_change,
                        "events": events, "followers_complete": complete}),
    }])
}

fn mock_alone() -> Result<f64> {
    use lamina_drivers::{CameraConfig, Pattern, TriggerMode};
    let mut scene = lamina_mock_hw::MockScene::builtin(96, 96);
    scene.timing.projector_latency_us = 0;
    scene.timing.readout_us = 5_000;
    scene.timing.time_scale = 1.0;
    let rig = lamina_mock_hw::MockRig::new(scene, Vec::new())?;
    let (mut projector, mut camera) = (rig.projector(), rig.camera());
    camera.configure(&CameraConfig {
        exposure_us: 10_000,
        gain: 1.0,
        bit_depth: 12,
    })?;
    camera.start(TriggerMode::Software)?;
    let plan = lamina_solver::pattern::PhaseScheme::Diagonal3
        .plan(&lamina_solver::pattern::default_pitches());
    let mut best = f64::INFINITY;
    for _ in 0..3 {
        let t = Instant::now();
        for p in &plan {
            let pattern = Pattern::Checker(*p);
            projector.show(&pattern, Duration::from_secs(5))?;
            camera.trigger()?;
            camera.grab(Duration::from_secs(5))?;
        }
        best = best.min(t.elapsed().as_secs_f64());
    }
    Ok(best)
}

/// Last frame → slices written at `n × n`.
pub fn latency(n: usize) -> Result<Vec<Figure>> {
    let r = start(n as u32)?;
    let mut out = Vec::new();
    for method in ["hfi", "model"] {
        let request = json!({"solve": {"depths": [5.0, 15.0], "method": method}});
        let (id, _, _, _) = one_capture(&r, request)?;
        let (states, last_frame, _) = timeline(&r.daemon, &id)?;
        let latency = state_at(&states, "done") - last_frame;
        let summary: Value = serde_json::from_str(&std::fs::read_to_string(
            r.daemon.store.capture_dir(&id).join("results/summary.json"),
        )?)?;
        let zncc: Vec<f64> = summary["truth_zncc"]
            .as_array()
            .map(|a| a.iter().filter_map(|z| z["zncc"].as_f64()).collect())
            .unwrap_or_default();
        out.push(Figure {
            variant: format!("last frame → slices written, depths given, --method {method}"),
            size: n,
            seconds: latency,
            extra: format!(
                "ZNCC {}",
                zncc.iter()
                    .map(|z| format!("{z:.3}"))
                    .collect::<Vec<_>>()
                    .join("/")
            ),
            details: json!({"zncc": zncc}),
        });
    }
    Ok(out)
}
