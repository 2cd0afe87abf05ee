//! The daemon's figures for `lamina bench --only scan` (not a test): one
//! 3 × 3 tile scan of the simulated painting (96 px fields at 10 px/mm,
//! real-time camera and projector latencies), depths given (5, 15), run by
//! an in-process daemon as `POST /api/v1/scans` would queue it, and timed
//! from the scan's event log (each event's `at`, milliseconds):
//!
//! - **tiles per hour**: tiles / (scan `running` → `done`) × 3600;
//! - **rig idle fraction**: the share of that wall time in which the rig
//!   thread was neither moving the stage nor capturing a tile (busy: each
//!   tile's `moving` → `captured` in the journal), split into homing
//!   (before the first move), gaps between tiles, and the **solve tail**
//!   (last tile captured → `done`: waiting for the last tiles' solves, then
//!   stitching the mosaics);
//! - **ETA error**: each `scan_progress` event's `eta_s` ("seconds to the
//!   last tile at the pace so far") against the time from that event to
//!   the last tile's `captured`, as a mean absolute error in seconds and in
//!   % of the actual remaining time (the last event, with nothing left, is
//!   skipped).

use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use serde_json::{Value, json};

use super::bench_capture::Figure;
use crate::config::Config;
use crate::daemon::{Daemon, Wake};
use crate::store::{Event, JobId, JobRecord, JobState, OpenOptions, Store};

/// The region scanned, mm: 3 × 3 tiles of 9.6 mm at overlap 0.15 inside
/// the 33.6 × 28.8 mm painting.
const REGION_MM: ([f64; 2], [f64; 2]) = ([2.0, 27.9], [1.0, 26.9]);
/// Overlap asked for.
const OVERLAP: f64 = 0.15;
/// Depths given to every tile.
const DEPTHS: [f64; 2] = [5.0, 15.0];
/// How long the scan may take before the bench gives up.
const LIMIT: Duration = Duration::from_secs(30 * 60);

/// What happened, as far as the figures go.
#[derive(Debug, Clone, PartialEq)]
enum Mark {
    /// The scan's state changed (`running`, `solving`, `done`, …).
    State(String),
    /// A tile's journal step (`moving`, `capturing`, `captured`, `solved`, …).
    Tile { index: u64, state: String },
    /// A `scan_progress` event.
    Progress {
        tiles_done: u64,
        tiles_total: u64,
        eta_s: f64,
    },
}

/// A mark and when it happened (since any fixed origin).
#[derive(Debug, Clone, PartialEq)]
struct Stamped {
    at: Duration,
    mark: Mark,
}

/// Where the scan's wall time went, s.
#[derive(Debug, Clone, PartialEq)]
struct RigTime {
    /// Scan `running` → `done`.
    wall_s: f64,
    /// Tiles captured.
    tiles: usize,
    /// Σ over tiles of `moving` → `captured` (or → back to `pending` /
    /// `failed`, for an attempt that did not make it).
    busy_s: f64,
    /// `running` → the first `moving` (homing the stage).
    before_first_s: f64,
    /// The last `captured` → `done`.
    solve_tail_s: f64,
    /// The last tile `solved` → `done`: the mosaics (all solves are
    /// awaited before any tile is marked solved).
    stitch_s: f64,
}

impl RigTime {
    fn idle_s(&self) -> f64 {
        self.wall_s - self.busy_s
    }

    fn idle_fraction(&self) -> f64 {
        self.idle_s() / self.wall_s
    }

    /// Idle between tiles: the idle time that is neither homing nor the tail.
    fn gaps_s(&self) -> f64 {
        self.idle_s() - self.before_first_s - self.solve_tail_s
    }

    fn tiles_per_hour(&self) -> f64 {
        self.tiles as f64 / self.wall_s * 3600.0
    }
}

fn secs(d: Duration) -> f64 {
    d.as_secs_f64()
}

/// When the scan entered state `name`, in log order.
fn state_times(marks: &[Stamped], name: &str) -> Vec<Duration> {
    marks
        .iter()
        .filter(|m| matches!(&m.mark, Mark::State(s) if s == name))
        .map(|m| m.at)
        .collect()
}

/// When a tile took journal step `name`, in log order.
fn tile_times(marks: &[Stamped], name: &str) -> Vec<Duration> {
    marks
        .iter()
        .filter(|m| matches!(&m.mark, Mark::Tile { state, .. } if state == name))
        .map(|m| m.at)
        .collect()
}

/// Where the wall time of a scan went, from its marks in log order.
fn rig_time(marks: &[Stamped]) -> Result<RigTime> {
    let running = *state_times(marks, "running")
        .first()
        .context("the scan never ran")?;
    let done = *state_times(marks, "done")
        .last()
        .context("the scan is not done")?;
    let first_move = *tile_times(marks, "moving")
        .first()
        .context("no tile moved")?;
    let last_captured = *tile_times(marks, "captured")
        .last()
        .context("no tile captured")?;
    let last_solved = tile_times(marks, "solved")
        .last()
        .copied()
        .unwrap_or(last_captured);
    let mut open: std::collections::BTreeMap<u64, Duration> = Default::default();
    let (mut busy, mut tiles) = (Duration::ZERO, 0);
    for m in marks {
        let Mark::Tile { index, state } = &m.mark else {
            continue;
        };
        match state.as_str() {
            "moving" => {
                open.insert(*index, m.at);
            }
            "captured" | "pending" | "failed" => {
                if let Some(from) = open.remove(index) {
                    busy += m.at.saturating_sub(from);
                    tiles += usize::from(state == "captured");
                }
            }
            _ => {}
        }
    }
    Ok(RigTime {
        wall_s: secs(done.saturating_sub(running)),
        tiles,
        busy_s: secs(busy),
        before_first_s: secs(first_move.saturating_sub(running)),
        solve_tail_s: secs(done.saturating_sub(last_captured)),
        stitch_s: secs(done.saturating_sub(last_solved)),
    })
}

/// How far the progress events' ETAs were from the truth.
#[derive(Debug, Clone, PartialEq)]
struct EtaError {
    /// Progress events compared (all but those with nothing left).
    count: usize,
    /// Mean |eta − actual|, s.
    mean_abs_s: f64,
    /// Mean |eta − actual| / actual, %.
    mean_abs_pct: f64,
    /// Each compared event: (tiles done, eta, actual remaining), s.
    each: Vec<(u64, f64, f64)>,
}

/// Each `scan_progress` ETA against the time from its event to the last
/// tile's `captured`.
fn eta_error(marks: &[Stamped]) -> Result<EtaError> {
    let last_captured = *tile_times(marks, "captured")
        .last()
        .context("no tile captured")?;
    let each: Vec<(u64, f64, f64)> = marks
        .iter()
        .filter_map(|m| match m.mark {
            Mark::Progress {
                tiles_done,
                tiles_total,
                eta_s,
            } if tiles_done < tiles_total => {
                Some((tiles_done, eta_s, secs(last_captured.saturating_sub(m.at))))
            }
            _ => None,
        })
        .collect();
    if each.is_empty() {
        bail!("no progress event before the last tile");
    }
    let n = each.len() as f64;
    let mean_abs_s = each.iter().map(|(_, e, a)| (e - a).abs()).sum::<f64>() / n;
    let mean_abs_pct = each
        .iter()
        .map(|(_, e, a)| 100.0 * (e - a).abs() / a)
        .sum::<f64>()
        / n;
    Ok(EtaError {
        count: each.len(),
        mean_abs_s,
        mean_abs_pct,
        each,
    })
}

/// Milliseconds since 1970 of the store's `at` (`2026-03-01T14:05:09.042Z`).
fn unix_ms(at: &str) -> Option<i64> {
    let (date, time) = at.strip_suffix('Z')?.split_once('T')?;
    let mut d = date.splitn(3, '-').map(str::parse::<i64>);
    let (y, m, day) = (d.next()?.ok()?, d.next()?.ok()?, d.next()?.ok()?);
    let mut t = time.splitn(3, ':');
    let (h, min) = (
        t.next()?.parse::<i64>().ok()?,
        t.next()?.parse::<i64>().ok()?,
    );
    let s: f64 = t.next()?.parse().ok()?;
    // Howard Hinnant's days_from_civil.
    let y = if m <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let mp = (m + 9) % 12;
    let doy = (153 * mp + 2) / 5 + day - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    let days = era * 146_097 + doe - 719_468;
    Some((days * 86_400 + h * 3600 + min * 60) * 1000 + (s * 1000.0).round() as i64)
}

/// The marks of a job's events, stamped from the first event's time.
fn marks_of(events: &[Event]) -> Result<Vec<Stamped>> {
    let origin = events
        .first()
        .and_then(|e| unix_ms(&e.at))
        .context("no events")?;
    let mut out = Vec::new();
    for e in events {
        let ms = unix_ms(&e.at).with_context(|| format!("event time '{}'", e.at))?;
        let at = Duration::from_millis(ms.saturating_sub(origin).max(0) as u64);
        let text = |k: &str| e.data[k].as_str().unwrap_or_default().to_string();
        let mark = match e.kind.as_str() {
            "state" => Mark::State(text("state")),
            "tile" => Mark::Tile {
                index: e.data["index"].as_u64().unwrap_or(u64::MAX),
                state: text("state"),
            },
            "scan_progress" => Mark::Progress {
                tiles_done: e.data["tiles_done"].as_u64().unwrap_or(0),
                tiles_total: e.data["tiles_total"].as_u64().unwrap_or(0),
                eta_s: e.data["eta_s"].as_f64().unwrap_or(f64::NAN),
            },
            _ => continue,
        };
        out.push(Stamped { at, mark });
    }
    Ok(out)
}

/// A daemon on the real-time simulated painting, its rig and solver threads
/// running.
fn start(dir: &std::path::Path) -> Result<Arc<Daemon>> {
    let size = lamina_mock_hw::BUILTIN_SIZE;
    let mut scene = lamina_mock_hw::MockScene::builtin_painting(size, size);
    scene.timing.time_scale = 1.0;
    let mut config = Config::default();
    config.rig.mock = true;
    let (store, _) =
        Store::open(dir, OpenOptions::default()).map_err(|e| anyhow::anyhow!("{e}"))?;
    let sim = lamina_mock_hw::MockRig::new(scene, Vec::new())?;
    let rig = crate::rig::open_with(&config, &crate::simulated::over(sim, &config, &[])?)?;
    let (daemon, wake) = Daemon::new(config, Arc::new(store), rig, None);
    let (solver, _) = crate::sequencer::solve::spawn(daemon.clone())?;
    crate::sequencer::spawn(daemon.clone(), wake, solver)?;
    Ok(daemon)
}

/// Plans the scan `body` as `POST /api/v1/scans` does, stores it and
/// queues it; returns its id and grid.
fn queue_scan(d: &Daemon, body: &Value) -> Result<(JobId, [u32; 2])> {
    let request: crate::scan::plan::ScanRequest = serde_json::from_value(body.clone())?;
    let plan = request
        .plan(&crate::scan::plan::Geometry {
            grid_px: d.rig.resolution,
            mm_per_px: d.rig.mm_per_px.context("the simulated painting's scale")?,
            travel_mm: d.rig.stage_limits.map(|l| l.range_mm),
            max_tiles: d.config.scan.max_tiles,
        })
        .map_err(|e| anyhow::anyhow!("{}: {}", e.code, e.message))?;
    let tiles = plan.journal();
    let job = d
        .store
        .create_scan(None, body, &serde_json::to_value(&plan)?, &tiles)?;
    d.wake(Wake::Job);
    Ok((job.id, plan.grid))
}

/// Waits on the store's live events until scan `id` has ended.
fn wait_scan(d: &Daemon, id: &JobId) -> Result<JobRecord> {
    let mut live = d.store.subscribe();
    let deadline = Instant::now() + LIMIT;
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_time()
        .build()?;
    loop {
        let r = d.store.get(id)?.context("the scan vanished")?;
        if r.state.is_terminal() {
            return Ok(r);
        }
        if Instant::now() > deadline {
            bail!("the scan is still {} after {LIMIT:?}", r.state.as_str());
        }
        // Until its next state change (the timeout bounds a lagged receiver).
        runtime.block_on(async {
            let _ = tokio::time::timeout(Duration::from_secs(1), async {
                loop {
                    match live.recv().await {
                        Ok(e) if e.kind == "state" && &e.job == id => break,
                        Ok(_) => {}
                        Err(_) => break,
                    }
                }
            })
            .await;
        });
    }
}

/// Mean `solving` → `done` of the tiles' capture jobs, s.
fn mean_tile_solve(d: &Daemon, id: &JobId) -> Result<f64> {
    let mut all = Vec::new();
    for t in d.store.scan_tiles(id)? {
        let Some(capture) = &t.capture_id else {
            continue;
        };
        let marks = marks_of(&d.store.events_after(capture, 0, u64::MAX >> 1)?)?;
        let solving = state_times(&marks, "solving");
        let done = state_times(&marks, "done");
        if let (Some(solving), Some(done)) = (solving.first(), done.last()) {
            all.push(secs(done.saturating_sub(*solving)));
        }
    }
    Ok(all.iter().sum::<f64>() / all.len().max(1) as f64)
}

/// Each slice mosaic of the done scan in `scan_dir` (its `result`)
/// against the built-in painting's layer at the same depth, over the
/// scanned area inside a 2-px margin: `(name, depth, ZNCC)`.
fn mosaic_scores(scan_dir: &std::path::Path, result: &Value) -> Result<Vec<(String, f64, f64)>> {
    let size = lamina_mock_hw::BUILTIN_SIZE;
    let painting = lamina_mock_hw::MockScene::builtin_painting(size, size);
    let layers = painting
        .painting_truth()
        .context("the built-in painting's layers")?;
    let mut out = Vec::new();
    for m in result["mosaics"].as_array().into_iter().flatten() {
        let Some(depth) = m["depth_t"].as_f64() else {
            continue; // the thickness map
        };
        let Some(layer) = layers.iter().find(|l| (l.depth_t - depth).abs() < 1e-9) else {
            continue;
        };
        let file = m["ome_tiff"].as_str().context("a mosaic's file")?;
        let mosaic = lamina_capture::read_plane(&scan_dir.join(file))?;
        let origin: [f64; 2] = serde_json::from_value(m["origin_mm"].clone())?;
        let at = origin.map(|v| (v * lamina_mock_hw::BUILTIN_PX_PER_MM).round() as usize);
        let truth = &layer.radiance;
        let (mut got, mut want) = (Vec::new(), Vec::new());
        for y in 2..mosaic.height.saturating_sub(2) {
            for x in 2..mosaic.width.saturating_sub(2) {
                let (tx, ty) = (at[0] + x, at[1] + y);
                if tx < truth.width && ty < truth.height {
                    got.push(mosaic.data[y * mosaic.width + x]);
                    want.push(truth.data[ty * truth.width + tx]);
                }
            }
        }
        let name = m["name"].as_str().unwrap_or("slice").to_string();
        out.push((
            name,
            depth,
            lamina_solver::metrics::zncc_slices(&got, &want),
        ));
    }
    Ok(out)
}

/// The scan's figures.
pub fn scan() -> Result<Vec<Figure>> {
    let dir = tempfile::tempdir()?;
    let d = start(dir.path())?;
    let body = json!({
        "region_mm": {"x": REGION_MM.0, "y": REGION_MM.1},
        "overlap": OVERLAP,
        "solve": {"depths": DEPTHS},
    });
    let (id, grid) = queue_scan(&d, &body)?;
    let label = format!("{} × {} scan", grid[0], grid[1]);
    let r = wait_scan(&d, &id)?;
    d.shutting_down
        .store(true, std::sync::atomic::Ordering::SeqCst);
    d.wake(Wake::Shutdown);
    if r.state != JobState::Done {
        bail!("the scan ended {}: {:?}", r.state.as_str(), r.error);
    }
    let marks = marks_of(&d.store.events_after(&id, 0, u64::MAX >> 1)?)?;
    let rig = rig_time(&marks)?;
    let eta = eta_error(&marks)?;
    let tile_solve = mean_tile_solve(&d, &id)?;
    let result = r.result.unwrap_or(Value::Null);
    let result_s = result["seconds"].as_f64().unwrap_or(f64::NAN);
    let size = lamina_mock_hw::BUILTIN_SIZE as usize;
    let per_tile = rig.busy_s / rig.tiles.max(1) as f64;
    let scores = mosaic_scores(
        &dir.path().join(crate::scan::SCANS_DIR).join(id.as_str()),
        &result,
    )?;
    Ok(vec![
        Figure {
            variant: format!("{label}: mosaic ZNCC against the painting"),
            size,
            seconds: result_s,
            extra: scores
                .iter()
                .map(|(name, depth, z)| format!("{name} (T = {depth}) {z:.3}"))
                .collect::<Vec<_>>()
                .join(", "),
            details: json!(
                scores
                    .iter()
                    .map(|(name, depth, z)| json!({"mosaic": name, "depth_t": depth, "zncc": z}))
                    .collect::<Vec<_>>()
            ),
        },
        Figure {
            variant: format!("{label}, depths given: running → done"),
            size,
            seconds: rig.wall_s,
            extra: format!(
                "{:.0} tiles/h ({} tiles, real-time mock rig); result seconds {result_s:.2} (homed → stitched)",
                rig.tiles_per_hour(),
                rig.tiles
            ),
            details: json!({"tiles": rig.tiles, "grid": grid, "tiles_per_hour": rig.tiles_per_hour(),
                            "result_seconds": result_s, "region_mm": body["region_mm"],
                            "overlap": OVERLAP, "depths": DEPTHS}),
        },
        Figure {
            variant: format!("{label}: rig idle (no move/capture)"),
            size,
            seconds: rig.idle_s(),
            extra: format!(
                "idle fraction {:.3} of running → done (neither moving the stage nor capturing): homing {:.2} s, between tiles {:.2} s, solve tail {:.2} s; busy {:.2} s/tile (move + settle + capture), tile solve {tile_solve:.2} s",
                rig.idle_fraction(),
                rig.before_first_s,
                rig.gaps_s(),
                rig.solve_tail_s,
                per_tile
            ),
            details: json!({"idle_fraction": rig.idle_fraction(), "busy_s": rig.busy_s,
                            "homing_s": rig.before_first_s, "between_tiles_s": rig.gaps_s(),
                            "solve_tail_s": rig.solve_tail_s, "busy_per_tile_s": per_tile,
                            "tile_solve_mean_s": tile_solve}),
        },
        Figure {
            variant: format!("{label}: solve tail (captured → done)"),
            size,
            seconds: rig.solve_tail_s,
            extra: format!(
                "last tile captured → done: last solves {:.2} s, mosaic stitching {:.2} s (last tile solved → done)",
                rig.solve_tail_s - rig.stitch_s,
                rig.stitch_s
            ),
            details: json!({"solve_tail_s": rig.solve_tail_s, "stitch_s": rig.stitch_s}),
        },
        Figure {
            variant: format!("{label}: ETA error, mean |eta−actual|"),
            size,
            seconds: eta.mean_abs_s,
            extra: format!(
                "{:.2} s = {:.1} % of the actual remaining time, over {} progress events",
                eta.mean_abs_s, eta.mean_abs_pct, eta.count
            ),
            details: json!({"mean_abs_s": eta.mean_abs_s, "mean_abs_pct": eta.mean_abs_pct,
                            "each": eta.each.iter().map(|(done, e, a)| json!({"tiles_done": done, "eta_s": e, "actual_s": a})).collect::<Vec<_>>()}),
        },
    ])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(ms: u64, mark: Mark) -> Stamped {
        Stamped {
            at: Duration::from_millis(ms),
            mark,
        }
    }

    fn state(s: &str) -> Mark {
        Mark::State(s.into())
    }

    fn tile(index: u64, s: &str) -> Mark {
        Mark::Tile {
            index,
            state: s.into(),
        }
    }

    fn progress(tiles_done: u64, eta_s: f64) -> Mark {
        Mark::Progress {
            tiles_done,
            tiles_total: 3,
            eta_s,
        }
    }

    /// Three tiles; tile 1's first attempt goes back to pending after 1 s
    /// of moving. Running at 0, homed until 1 s.
    fn log() -> Vec<Stamped> {
        vec![
            at(0, state("running")),
            at(1_000, tile(0, "moving")),
            at(1_500, tile(0, "capturing")),
            at(4_000, tile(0, "captured")),
            at(4_000, progress(1, 6.0)),
            at(4_500, tile(1, "moving")),
            at(5_500, tile(1, "pending")),
            at(6_000, tile(1, "moving")),
            at(9_000, tile(1, "captured")),
            at(9_000, progress(2, 4.0)),
            at(9_500, tile(2, "moving")),
            at(12_000, tile(2, "captured")),
            at(12_000, progress(3, 0.0)),
            at(12_000, state("solving")),
            at(15_000, tile(0, "solved")),
            at(15_000, tile(1, "solved")),
            at(15_000, tile(2, "solved")),
            at(16_000, state("done")),
        ]
    }

    #[test]
    fn rig_time_adds_up_each_tiles_move_to_captured() {
        let r = rig_time(&log()).unwrap();
        // Busy: 3 + 1 + 3 + 2.5 = 9.5 s of 16.
        assert_eq!(r.tiles, 3);
        assert!((r.wall_s - 16.0).abs() < 1e-9, "{r:?}");
        assert!((r.busy_s - 9.5).abs() < 1e-9, "{r:?}");
        assert!((r.idle_fraction() - 6.5 / 16.0).abs() < 1e-9);
        assert!((r.before_first_s - 1.0).abs() < 1e-9);
        assert!((r.solve_tail_s - 4.0).abs() < 1e-9);
        assert!((r.stitch_s - 1.0).abs() < 1e-9);
        // Gaps: 4.0 → 4.5, 5.5 → 6.0, 9.0 → 9.5.
        assert!((r.gaps_s() - 1.5).abs() < 1e-9);
        assert!((r.tiles_per_hour() - 675.0).abs() < 1e-9);
    }

    #[test]
    fn eta_error_compares_with_the_time_to_the_last_capture() {
        let e = eta_error(&log()).unwrap();
        // At 4 s: 8 s left, said 6 (2 s, 25 %); at 9 s: 3 s left, said 4
        // (1 s, 33.3 %); the last (3 of 3) is skipped.
        assert_eq!(e.count, 2);
        assert!((e.mean_abs_s - 1.5).abs() < 1e-9, "{e:?}");
        assert!((e.mean_abs_pct - (25.0 + 100.0 / 3.0) / 2.0).abs() < 1e-9);
        assert_eq!(e.each, vec![(1, 6.0, 8.0), (2, 4.0, 3.0)]);
    }

    #[test]
    fn a_log_without_the_scan_done_or_progress_is_refused() {
        let mut l = log();
        l.pop();
        assert!(rig_time(&l).is_err());
        l.retain(|m| !matches!(m.mark, Mark::Progress { .. }));
        assert!(eta_error(&l).is_err());
    }

    #[test]
    fn store_times_parse_to_unix_milliseconds() {
        assert_eq!(unix_ms("1970-01-01T00:00:00.000Z"), Some(0));
        assert_eq!(unix_ms("1970-01-02T00:00:01.250Z"), Some(86_401_250));
        // 2000-03-01 is day 11017; across a leap day and midnight.
        assert_eq!(
            unix_ms("2000-03-01T00:00:00.001Z"),
            Some(11_017 * 86_400_000 + 1)
        );
        assert_eq!(
            unix_ms("2000-03-01T00:00:00.000Z").unwrap()
                - unix_ms("2000-02-29T23:59:59.900Z").unwrap(),
            100
        );
        assert_eq!(unix_ms("not a time"), None);
    }
}
