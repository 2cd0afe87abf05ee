//! The scan runner (issue 18): a scan job on the rig thread. It leases the
//! stage, homes it (before the first move of every run, so a restart never
//! trusts a position from before it), and walks the journal's tiles in
//! acquisition order: move, settle, capture (each tile a capture job of its
//! own, run like any other), and hand the solve to the solver thread, so
//! that tile k + 1 is captured while tile k is solved. Every step is one
//! committed journal transaction (`crate::store`, `scan_tiles`), so after a
//! crash the next run takes exactly the tiles that were not captured: a
//! tile left `moving` or `capturing` goes back to `pending` and is taken
//! again as a new attempt (the old one's directory is in
//! `captures/.partial/`), a `captured` one never; nor one left `capturing`
//! whose capture's frames were all on disk (the crash came between its
//! last frame and the journal's step): it is captured, and solved.
//!
//! Depths: a mosaic means slice *i* is one depth in every tile. Given
//! depths are used for every tile; otherwise the first tile is solved with
//! depth selection first, and every other tile at the depths it chose
//! (recorded as the scan's `depths` event, so a resumed scan keeps them).
//! A fitted medium (issue 22) goes the same way: fitted on the sample
//! tiles, recorded as the `medium` event, given to every other tile.
//!
//! When every tile is captured the scan is `solving`: it waits for the
//! tiles' solves, then stitches each slice into a mosaic
//! ([`crate::scan::mosaic`]) in `<data_dir>/scans/<id>/mosaics/`.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use serde_json::{Value, json};

use super::job::{Stop, capture_bytes, check_space, driver_stop, job_error, lease_timeout};
use super::plan::{CaptureRequest, MediumMode, SolveRequest};
use crate::daemon::Daemon;
use crate::scan::plan::{ScanPlan, ScanRequest};
use crate::store::JobError;
use crate::store::{JobId, JobRecord, JobState, TileChange, TileRecord, TileState};
use lamina_solver::Medium;

fn store_stop(e: crate::store::StoreError) -> Stop {
    job_error(e.code(), e.to_string())
}

/// The request and plan of a scan job.
fn parse(job: &JobRecord) -> Result<(ScanRequest, ScanPlan), Stop> {
    let mut request = job.request.clone();
    let plan = request
        .as_object_mut()
        .and_then(|o| o.remove("plan"))
        .ok_or_else(|| job_error("invalid_request", "the scan has no stored plan"))?;
    let request: ScanRequest = serde_json::from_value(request)
        .map_err(|e| job_error("invalid_request", format!("the stored scan request: {e}")))?;
    let plan: ScanPlan = serde_json::from_value(plan)
        .map_err(|e| job_error("invalid_request", format!("the stored scan plan: {e}")))?;
    Ok((request, plan))
}

/// Every event of scan `id` so far.
fn scan_events(daemon: &Daemon, id: &JobId) -> Result<Vec<crate::store::Event>, Stop> {
    daemon
        .store
        .events_after(id, 0, u64::MAX >> 1)
        .map_err(store_stop)
}

/// The depths an earlier run of this scan selected, if any.
/// The medium fitted on the scan's sample tiles (its `medium` event), so a
/// resumed scan keeps it.
fn fitted_medium(daemon: &Daemon, id: &JobId) -> Result<Option<Medium>, Stop> {
    Ok(scan_events(daemon, id)?
        .iter()
        .rev()
        .find(|e| e.kind == "medium")
        .and_then(|e| serde_json::from_value(e.data["medium"].clone()).ok()))
}

/// Whether the scan fits its medium (on its sample tiles): the request's
/// `solve.medium`, else `[medium] fit`, and only when the depths are
/// selected (a request with both is refused; given depths are optical
/// depths of the given medium).
fn fits_medium(daemon: &Daemon, request: &ScanRequest) -> bool {
    let solve = request.solve.as_ref();
    if solve.is_some_and(|s| s.depths.is_some()) {
        return false;
    }
    match solve.and_then(|s| s.medium) {
        Some(MediumMode::Fit) => true,
        Some(MediumMode::Given) => false,
        None => daemon.config.medium.fit,
    }
}

fn selected_depths(daemon: &Daemon, id: &JobId) -> Result<Option<Vec<f64>>, Stop> {
    Ok(scan_events(daemon, id)?
        .iter()
        .rev()
        .find(|e| e.kind == "depths")
        .and_then(|e| serde_json::from_value(e.data["depths"].clone()).ok()))
}

/// What selection chose on each sample tile so far (`tile_selection`
/// events), by tile index.
fn tile_selections(
    daemon: &Daemon,
    id: &JobId,
) -> Result<std::collections::BTreeMap<u32, Vec<f64>>, Stop> {
    Ok(scan_events(daemon, id)?
        .iter()
        .filter(|e| e.kind == "tile_selection")
        .filter_map(|e| {
            Some((
                u32::try_from(e.data["tile"].as_u64()?).ok()?,
                serde_json::from_value(e.data["depths"].clone()).ok()?,
            ))
        })
        .collect())
}

/// The `n` tiles (of `total`, in acquisition order) depth selection runs
/// on: spread evenly from the first to the last (one: the first).
fn sample_tiles(total: usize, n: u32) -> Vec<u32> {
    let n = (n as usize).clamp(1, total.max(1));
    if n == 1 || total < 2 {
        return vec![0];
    }
    let mut picked: Vec<u32> = (0..n)
        .map(|k| ((k * (total - 1)) as f64 / (n - 1) as f64).round() as u32)
        .collect();
    picked.dedup();
    picked
}

/// Depths within this many units of optical depth T are one layer seen
/// by several sample tiles.
const SAME_LAYER_T: f64 = 1.0;

/// The scan's depths from what selection chose on each sample tile: the
/// depths of every tile pooled and grouped where they lie within
/// [`SAME_LAYER_T`] of each other; a group found on at least half the
/// samples is a layer of the scan, at the group's median depth. When no
/// layer is common to half of them, the first sample's choice.
fn combine_selections(selections: &[Vec<f64>]) -> Vec<f64> {
    let Some(first) = selections.first() else {
        return Vec::new();
    };
    if selections.len() == 1 {
        return first.clone();
    }
    let mut pooled: Vec<(f64, usize)> = selections
        .iter()
        .enumerate()
        .flat_map(|(i, d)| d.iter().map(move |&t| (t, i)))
        .filter(|(t, _)| t.is_finite())
        .collect();
    pooled.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut groups: Vec<Vec<(f64, usize)>> = Vec::new();
    for p in pooled {
        match groups.last_mut() {
            Some(g) if p.0 - g.last().expect("a group is never empty").0 <= SAME_LAYER_T => {
                g.push(p)
            }
            _ => groups.push(vec![p]),
        }
    }
    let quorum = selections.len().div_ceil(2);
    let layers: Vec<f64> = groups
        .iter()
        .filter(|g| {
            let mut tiles: Vec<usize> = g.iter().map(|p| p.1).collect();
            tiles.dedup();
            tiles.len() >= quorum
        })
        .map(|g| {
            let mid = g.len() / 2;
            if g.len() % 2 == 1 {
                g[mid].0
            } else {
                0.5 * (g[mid - 1].0 + g[mid].0)
            }
        })
        .collect();
    if layers.is_empty() {
        first.clone()
    } else {
        layers
    }
}

/// The capture request of one tile at `depths` (`None`: selected on it);
/// `drift_check` runs the drift check before its frames (the scan's first
/// tile and every `[scan] drift_check_every` tiles); `record_selection`
/// runs the selection too, for the record (depths chosen on the samples).
pub(crate) fn tile_request(
    request: &ScanRequest,
    depths: Option<&[f64]>,
    medium: Option<&Medium>,
    drift_check: bool,
    record_selection: bool,
) -> CaptureRequest {
    let solve = request.solve.clone().unwrap_or_default();
    let capture = request.capture.clone().unwrap_or_default();
    let depths = depths.map(<[f64]>::to_vec).or(solve.depths.clone());
    // The scan's fitted medium, once it has one: given, never fitted again.
    let (medium_mode, medium_parameters) = match medium {
        Some(m) => (Some(MediumMode::Given), Some(*m)),
        None => (solve.medium, solve.medium_parameters),
    };
    CaptureRequest {
        solve: Some(SolveRequest {
            record_selection: (record_selection && depths.is_some()).then_some(true),
            depths,
            thickness: request.thickness.or(solve.thickness),
            medium: medium_mode,
            medium_parameters,
            ..solve
        }),
        drift_check: Some(drift_check || capture.drift_check.unwrap_or(false)),
        ..capture
    }
}

/// Whether a failure with `code` is one a scan waits out (paused, the tile
/// taken again on resume) rather than ends on: a disk under its floor, a
/// device unplugged or misbehaving, a stage alarm or reset, a drift over
/// the threshold. Everything else (a request the rig cannot serve, a solve
/// that fails) fails the scan.
fn suspends(code: &str) -> bool {
    code == "disk_full"
        || code == "calibration_drift"
        || code.starts_with("device_")
        || code.starts_with("stage_")
}

/// A device error during a scan: it pauses (see [`suspends`]) unless it is
/// a cancel.
fn suspend(e: lamina_drivers::DriverError, what: &str) -> Stop {
    match driver_stop(e) {
        Stop::Failed(e) if suspends(&e.code) => Stop::Paused(JobError {
            code: e.code,
            message: format!("{what}: {}", e.message),
        }),
        stop => stop,
    }
}

/// Why a scan pauses before tile `index`, if it does: the operator asked,
/// or the disk is too full for the tile's frames and results.
fn pause_before(
    daemon: &Daemon,
    id: &JobId,
    index: u32,
    request: &CaptureRequest,
) -> Option<JobError> {
    if daemon.take_pause(id) {
        return Some(JobError {
            code: "operator_pause".into(),
            message: format!("paused by the operator before tile {index}"),
        });
    }
    let needed = tile_bytes(daemon, request)?;
    match check_space(
        daemon,
        needed,
        &format!("tile {index}'s frames and results"),
    ) {
        Ok(()) => None,
        Err(Stop::Failed(e)) => Some(e),
        Err(_) => None,
    }
}

/// What one tile's capture needs on disk (`None`: its request does not
/// resolve, which its capture will report).
fn tile_bytes(daemon: &Daemon, request: &CaptureRequest) -> Option<u64> {
    let settings = request
        .resolve(&daemon.config.capture, daemon.rig.resolution)
        .ok()?;
    Some(capture_bytes(daemon, &settings))
}

/// Whether paused scan `job`'s cause has cleared, so that it may resume by
/// itself (`[scan] resume_when_clear`): only a full disk clears by itself,
/// once the next tile fits above the reserve again. A stage alarm, a
/// device or a drift waits for the operator.
pub(super) fn cause_cleared(daemon: &Daemon, job: &JobRecord) -> bool {
    if job.error.as_ref().map(|e| e.code.as_str()) != Some("disk_full") {
        return false;
    }
    let Ok((request, _)) = parse(job) else {
        return false;
    };
    let Some(needed) = tile_bytes(daemon, &tile_request(&request, None, None, false, false)) else {
        return false;
    };
    check_space(daemon, needed, "the next tile").is_ok()
}

/// Waits until every job of `ids` is final; `None` if the scan was
/// cancelled or the daemon is stopping meanwhile.
fn wait_final(
    daemon: &Daemon,
    ids: &[JobId],
    cancel: &AtomicBool,
) -> Result<Option<Vec<JobRecord>>, Stop> {
    let mut live = daemon.store.subscribe();
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_time()
        .build()
        .map_err(|e| job_error("internal_error", format!("a timer for the scan: {e}")))?;
    loop {
        let mut records = Vec::with_capacity(ids.len());
        for id in ids {
            records.push(
                daemon
                    .store
                    .get(id)
                    .map_err(store_stop)?
                    .ok_or_else(|| job_error("job_not_found", format!("tile job {id} is gone")))?,
            );
        }
        if records
            .iter()
            .all(|r| r.state.is_terminal() || r.state == JobState::Interrupted)
        {
            return Ok(Some(records));
        }
        if cancel.load(Ordering::SeqCst) || daemon.shutting_down.load(Ordering::SeqCst) {
            return Ok(None);
        }
        daemon.heartbeat.beat();
        // Until one of them changes state (the timeout bounds a lag and
        // lets the cancel flag be seen).
        runtime.block_on(async {
            let _ = tokio::time::timeout(Duration::from_secs(1), async {
                loop {
                    match live.recv().await {
                        Ok(e) if e.kind == "state" && ids.contains(&e.job) => break,
                        Ok(_) => {}
                        Err(_) => break,
                    }
                }
            })
            .await;
        });
    }
}

/// The painting under even light in the stored capture `dir`: the sum of
/// its frames of checker pitch `pitch` (its phases together light every
/// projector pixel about equally), as f64 camera pixels, with its size.
fn even_light(dir: &std::path::Path, pitch: u32) -> Result<(Vec<f64>, usize, usize), Stop> {
    let capture =
        lamina_capture::CaptureDir::open(dir).map_err(|e| job_error(e.code(), e.to_string()))?;
    let mut sum: Option<(Vec<f64>, usize, usize)> = None;
    for frame in capture.frames() {
        let (pattern, plane) = frame.map_err(|e| job_error(e.code(), e.to_string()))?;
        if pattern.pitch_px != pitch {
            continue;
        }
        let (acc, _, _) = sum.get_or_insert_with(|| {
            (
                vec![0.0; plane.width * plane.height],
                plane.width,
                plane.height,
            )
        });
        if acc.len() != plane.data.len() {
            return Err(job_error(
                "capture_wrong_size",
                format!("{}: frames of different sizes", dir.display()),
            ));
        }
        for (a, v) in acc.iter_mut().zip(&plane.data) {
            *a += f64::from(*v);
        }
    }
    sum.ok_or_else(|| {
        job_error(
            "capture_no_such_frame",
            format!("{} has no frame of pitch {pitch}", dir.display()),
        )
    })
}

/// A resumed scan's check that the rig is where it left off: the stage goes
/// back to the last captured tile, one pitch (the tile's finest) is taken
/// there again as a capture job of its own (labelled as the check, its
/// solve skipped), and the painting under even light in it is
/// phase-correlated with the same in the tile's stored frames. Back within
/// `[scan] return_tolerance_px`: the `return_check` event says by how much,
/// and the scan goes on. Otherwise it pauses (`scan_position_lost`): the
/// stage lost steps or the painting moved, and no tile is taken where it
/// would not fit the mosaic.
fn check_return(
    daemon: &Arc<Daemon>,
    id: &JobId,
    request: &ScanRequest,
    last: &TileRecord,
    stage: &mut lamina_drivers::Lease<Box<dyn lamina_drivers::Stage>>,
    cancel: &Arc<AtomicBool>,
    run_capture: &dyn Fn(JobRecord) -> Result<(), crate::store::StoreError>,
) -> Result<(), Stop> {
    let Some(stored_id) = last.capture_id.as_ref() else {
        return Ok(());
    };
    let stored_dir = daemon.store.capture_dir(stored_id);
    let manifest = lamina_capture::CaptureDir::open(&stored_dir)
        .map_err(|e| job_error(e.code(), e.to_string()))?
        .manifest;
    let patterns: Vec<_> = manifest
        .frames
        .iter()
        .filter(|f| f.kind == lamina_capture::FrameKind::Pattern)
        .map(|f| f.pattern())
        .collect();
    let Some(pitch) = patterns.iter().map(|p| p.pitch_px).min() else {
        return Ok(());
    };
    let phases = patterns.iter().filter(|p| p.pitch_px == pitch).count() as u32;
    let (reference, width, height) = even_light(&stored_dir, pitch)?;
    let at = last.measured_mm.unwrap_or(last.planned_mm);
    stage
        .move_to(at)
        .map_err(|e| suspend(e, &format!("returning to tile {}", last.index)))?;
    std::thread::sleep(Duration::from_millis(daemon.config.scan.settle_ms));
    let tile = request.capture.clone().unwrap_or_default();
    let check = CaptureRequest {
        pitches: Some(vec![pitch]),
        phases: Some(phases),
        exposure_us: tile.exposure_us,
        gain: tile.gain,
        allow_uncalibrated: tile.allow_uncalibrated,
        solve: Some(SolveRequest {
            skip: Some(true),
            ..SolveRequest::default()
        }),
        ..CaptureRequest::default()
    };
    let label = format!("scan {id}: return check at tile {}", last.index);
    let job = child_job(daemon, &label, &check, cancel)?;
    run_capture(job.clone()).map_err(store_stop)?;
    let after = reload(daemon, &job.id)?;
    match after.state {
        JobState::Solving | JobState::Done => {}
        JobState::Failed => {
            let e = after.error.unwrap_or(JobError {
                code: "scan_tile_failed".into(),
                message: "the check capture failed".into(),
            });
            return Err(Stop::Paused(JobError {
                message: format!("{label}: {}", e.message),
                ..e
            }));
        }
        _ => return Err(Stop::Cancelled),
    }
    let (now, w, h) = even_light(&daemon.store.capture_dir(&job.id), pitch)?;
    let tolerance = daemon.config.scan.return_tolerance_px;
    let reach = (tolerance * 4.0).ceil().max(4.0) as u32;
    let found = if (w, h) == (width, height) {
        crate::scan::align::align(&reference, &now, w, h, reach.min((w.min(h) / 4) as u32))
    } else {
        None
    };
    daemon.event(
        id,
        "return_check",
        json!({
            "tile": last.index,
            "capture": job.id,
            "shift_px": found.map(|f| f.shift_px),
            "zncc": found.map(|f| f.zncc),
            "tolerance_px": tolerance,
        }),
    );
    match found {
        Some(f) if f.shift_px[0].hypot(f.shift_px[1]) <= tolerance && f.zncc >= MIN_RETURN_ZNCC => {
            tracing::info!(tile = last.index, shift_px = ?f.shift_px, zncc = f.zncc, "back where the scan left off");
            Ok(())
        }
        _ => Err(Stop::Paused(JobError {
            code: "scan_position_lost".into(),
            message: match found {
                Some(f) if f.zncc >= MIN_RETURN_ZNCC => format!(
                    "back at tile {} the painting is shifted by ({:.2}, {:.2}) camera px against the tile's stored frames (ZNCC {:.2}; tolerance {tolerance} px): the stage lost steps or the painting moved. Check both, home the stage and resume (or cancel and scan the rest anew; [scan] return_check = false skips the check)",
                    last.index, f.shift_px[0], f.shift_px[1], f.zncc
                ),
                _ => format!(
                    "back at tile {} the view does not match the tile's stored frames within {reach} px (best ZNCC {}): the painting moved, or the view changed. Check it, then resume (or cancel; [scan] return_check = false skips the check)",
                    last.index,
                    found.map_or("none".to_string(), |f| format!("{:.2}", f.zncc))
                ),
            },
        })),
    }
}

/// The least ZNCC between a resumed scan's view of its last tile and the
/// stored one that counts as the same view.
const MIN_RETURN_ZNCC: f64 = 0.8;

/// Whether two depth lists are the same depths.
fn same_depths(a: &[f64], b: &[f64]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-9)
}

/// The scan's depths once every tile of `samples` is captured: waits for
/// their solves (each selected its own depths), records each choice
/// (`tile_selection`, once per tile), combines them
/// ([`combine_selections`]) and records the result (`depths`). `None`
/// while a sample is still to be taken.
fn select_on_samples(
    daemon: &Daemon,
    id: &JobId,
    samples: &[u32],
    cancel: &AtomicBool,
) -> Result<Option<Vec<f64>>, Stop> {
    let journal = daemon.store.scan_tiles(id).map_err(store_stop)?;
    let mut captures = Vec::new();
    for &index in samples {
        let Some(tile) = journal.iter().find(|t| t.index == index) else {
            continue;
        };
        match (&tile.capture_id, tile.state) {
            (Some(c), TileState::Captured | TileState::Solved) => captures.push((index, c.clone())),
            _ => return Ok(None),
        }
    }
    let ids: Vec<JobId> = captures.iter().map(|(_, c)| c.clone()).collect();
    let Some(solved) = wait_final(daemon, &ids, cancel)? else {
        return Err(Stop::Cancelled);
    };
    let recorded = tile_selections(daemon, id)?;
    let mut selections = Vec::new();
    for ((index, capture), record) in captures.iter().zip(&solved) {
        if record.state != JobState::Done {
            return Err(job_error(
                "scan_tile_failed",
                format!(
                    "sample tile {index} (capture {capture}) could not be solved, so no depths were selected"
                ),
            ));
        }
        let chosen = match recorded.get(index) {
            Some(d) => d.clone(),
            None => {
                let summary = lamina_capture::read_summary(
                    &daemon.store.capture_dir(capture).join("results"),
                )
                .map_err(|e| job_error(e.code(), e.to_string()))?;
                let selection = summary.selection.as_ref();
                daemon.event(
                    id,
                    "tile_selection",
                    json!({
                        "tile": index,
                        "capture": capture,
                        "depths": summary.depths,
                        "well_determined": selection.map(|s| s.well_determined),
                        "message": selection.and_then(|s| s.message.clone()),
                    }),
                );
                summary.depths
            }
        };
        selections.push(chosen);
    }
    let depths = combine_selections(&selections);
    daemon.event(
        id,
        "depths",
        json!({"depths": depths, "selected_on": samples, "per_tile": selections}),
    );
    Ok(Some(depths))
}

/// A capture job of the scan (a tile, or the return check) labelled
/// `label`: cancelling the scan stops it, and the other way.
fn child_job(
    daemon: &Daemon,
    label: &str,
    request: &CaptureRequest,
    cancel: &Arc<AtomicBool>,
) -> Result<JobRecord, Stop> {
    let body =
        serde_json::to_value(request).map_err(|e| job_error("internal_error", e.to_string()))?;
    let job = daemon
        .store
        .create_job(Some(label), &body)
        .map_err(store_stop)?;
    daemon.share_cancel(&job.id, cancel.clone());
    Ok(job)
}

/// Job `id` as the store has it now.
fn reload(daemon: &Daemon, id: &JobId) -> Result<JobRecord, Stop> {
    daemon
        .store
        .get(id)
        .map_err(store_stop)?
        .ok_or_else(|| job_error("job_not_found", format!("job {id} of the scan is gone")))
}

fn step(
    daemon: &Daemon,
    scan: &JobId,
    tile: &TileRecord,
    to: TileState,
    change: TileChange,
) -> Result<TileRecord, Stop> {
    daemon
        .store
        .advance_tile(scan, tile.index, tile.state, to, change)
        .map_err(store_stop)
}

/// Solves a done tile capture again from its frames at the given depths
/// with the given medium (else the one it was solved with), replacing its
/// results (the sequencer's `solve_again`).
pub(super) type SolveAgain<'a> = dyn Fn(&JobId, &[f64], Option<Medium>) -> Result<(), Stop> + 'a;

/// The medium the sample tiles fitted: the one of lowest misfit among
/// their solves' (`None` until every sample is captured). Recorded as the
/// scan's `medium` event.
fn medium_on_samples(
    daemon: &Daemon,
    id: &JobId,
    samples: &[u32],
    cancel: &AtomicBool,
) -> Result<Option<Medium>, Stop> {
    let journal = daemon.store.scan_tiles(id).map_err(store_stop)?;
    let mut captures = Vec::new();
    for &index in samples {
        match journal.iter().find(|t| t.index == index) {
            Some(TileRecord {
                capture_id: Some(c),
                state: TileState::Captured | TileState::Solved,
                ..
            }) => captures.push((index, c.clone())),
            _ => return Ok(None),
        }
    }
    let ids: Vec<JobId> = captures.iter().map(|(_, c)| c.clone()).collect();
    let Some(solved) = wait_final(daemon, &ids, cancel)? else {
        return Err(Stop::Cancelled);
    };
    let mut best: Option<(f64, u32, lamina_capture::SummaryMedium)> = None;
    for ((index, capture), record) in captures.iter().zip(&solved) {
        if record.state != JobState::Done {
            return Err(job_error(
                "scan_tile_failed",
                format!(
                    "sample tile {index} (capture {capture}) could not be solved, so no medium was fitted"
                ),
            ));
        }
        let summary =
            lamina_capture::read_summary(&daemon.store.capture_dir(capture).join("results"))
                .map_err(|e| job_error(e.code(), e.to_string()))?;
        let Some(medium) = summary.medium else {
            continue;
        };
        let misfit = medium
            .fit
            .as_ref()
            .and_then(|f| f["model_misfit"].as_f64())
            .unwrap_or(f64::INFINITY);
        if best.as_ref().is_none_or(|(m, _, _)| misfit < *m) {
            best = Some((misfit, *index, medium));
        }
    }
    let Some((misfit, tile, medium)) = best else {
        return Err(job_error(
            "scan_tile_failed",
            "the sample tiles' results record no medium, so none was fitted",
        ));
    };
    daemon.event(
        id,
        "medium",
        json!({
            "medium": medium.parameters,
            "fitted_on": tile,
            "fitted": medium.fitted,
            "model_misfit": misfit.is_finite().then_some(misfit),
            "depths_are_optical": medium.depths_are_optical,
        }),
    );
    Ok(Some(medium.parameters))
}

/// Runs scan `job` to its mosaics; the result is the scan's summary.
/// `run_capture` runs one tile's capture job as the queue runs any (its
/// capture on this thread, its solve handed to the solver).
pub(super) fn run(
    daemon: &Arc<Daemon>,
    job: &JobRecord,
    cancel: &Arc<AtomicBool>,
    run_capture: &dyn Fn(JobRecord) -> Result<(), crate::store::StoreError>,
    solve_again: &SolveAgain<'_>,
) -> Result<Value, Stop> {
    let id = &job.id;
    let (request, plan) = parse(job)?;
    let slot = daemon.rig.stage.as_ref().ok_or_else(|| {
        job_error(
            "stage_required",
            "this rig has no stage ([rig] stage): a scan needs one",
        )
    })?;
    let mut stage = slot
        .acquire(id.as_str(), lease_timeout(daemon))
        .map_err(driver_stop)?;
    let homed = stage.home().map_err(|e| suspend(e, "homing the stage"))?;
    daemon.event(
        id,
        "stage",
        json!({"homed": true, "position_mm": homed.xy_mm}),
    );
    // Tiles an earlier run left under way are taken again; a captured
    // tile whose solve was cut short is solved again from its frames.
    for mut tile in daemon.store.scan_tiles(id).map_err(store_stop)? {
        if matches!(tile.state, TileState::Moving | TileState::Capturing) {
            // A capture whose frames all reached disk before the crash
            // (it came between the capture's end and the journal's step)
            // keeps the tile captured: it is solved, never taken again.
            let capture = match tile.capture_id.as_ref() {
                Some(c) => daemon.store.get(c).map_err(store_stop)?.map(|r| {
                    let complete = daemon.store.capture_is_complete(c);
                    (r.state, complete)
                }),
                None => None,
            };
            let to = resumed_tile_state(tile.state, capture);
            tile = step(daemon, id, &tile, to, TileChange::default())?;
        }
        if tile.state != TileState::Captured {
            continue;
        }
        let Some(capture) = tile.capture_id.as_ref() else {
            continue;
        };
        let record = daemon
            .store
            .get(capture)
            .map_err(store_stop)?
            .ok_or_else(|| job_error("job_not_found", format!("tile job {capture} is gone")))?;
        if record.state == JobState::Interrupted {
            let queued = daemon
                .store
                .transition(capture, JobState::Queued, None)
                .map_err(store_stop)?;
            daemon.share_cancel(capture, cancel.clone());
            run_capture(queued).map_err(store_stop)?;
        }
    }
    // A run after an earlier one (a crash, a power cut, a pause) with
    // tiles left checks first that the rig is where that one left off.
    let journal = daemon.store.scan_tiles(id).map_err(store_stop)?;
    let last_captured = journal
        .iter()
        .filter(|t| matches!(t.state, TileState::Captured | TileState::Solved))
        .max_by_key(|t| t.index);
    if daemon.config.scan.return_check
        && job.attempts > 0
        && journal.iter().any(|t| t.state == TileState::Pending)
        && let Some(last) = last_captured
    {
        check_return(daemon, id, &request, last, &mut stage, cancel, run_capture)?;
    }
    let mut depths = match request.solve.as_ref().and_then(|s| s.depths.clone()) {
        Some(given) => Some(given),
        None => selected_depths(daemon, id)?,
    };
    // The other tiles record what selection alone would choose on them
    // when the scan's depths were selected (not given).
    let record_selection = daemon.config.scan.record_selection
        && request
            .solve
            .as_ref()
            .and_then(|s| s.depths.as_ref())
            .is_none();
    // A fitted medium is fitted on the sample tiles and reused by the rest.
    let fits = fits_medium(daemon, &request);
    let mut medium = if fits {
        fitted_medium(daemon, id)?
    } else {
        None
    };
    // Without depths, selection (and the medium's fit) runs on the sample
    // tiles, taken first.
    let samples = if depths.is_none() {
        sample_tiles(plan.tiles.len(), request.select_tiles.unwrap_or(1))
    } else {
        Vec::new()
    };
    // An earlier run may have taken every sample already.
    if fits && medium.is_none() {
        medium = medium_on_samples(daemon, id, &samples, cancel)?;
    }
    if depths.is_none() {
        depths = select_on_samples(daemon, id, &samples, cancel)?;
    }
    let settle = Duration::from_millis(daemon.config.scan.settle_ms);
    let total = plan.tiles.len();
    let started = Instant::now();
    let mut taken_now = 0usize;
    let journal = daemon.store.scan_tiles(id).map_err(store_stop)?;
    let mut done = journal
        .iter()
        .filter(|t| matches!(t.state, TileState::Captured | TileState::Solved))
        .count();
    let drift_every = daemon.config.scan.drift_check_every;
    let mut pending: Vec<TileRecord> = journal
        .into_iter()
        .filter(|t| t.state == TileState::Pending)
        .collect();
    pending.sort_by_key(|t| (!samples.contains(&t.index), t.index));
    for tile in pending {
        if cancel.load(Ordering::SeqCst) {
            return Err(Stop::Cancelled);
        }
        daemon.heartbeat.beat();
        // Before the scan's first tile, then every `drift_every` tiles.
        let drift_check =
            drift_every > 0 && (done == 0 || taken_now.is_multiple_of(drift_every as usize));
        let capture_request = tile_request(
            &request,
            depths.as_deref(),
            medium.as_ref(),
            drift_check,
            record_selection,
        );
        if let Some(why) = pause_before(daemon, id, tile.index, &capture_request) {
            return Err(Stop::Paused(why));
        }
        let tile = step(daemon, id, &tile, TileState::Moving, TileChange::default())?;
        let position = match stage.move_to(tile.planned_mm) {
            Ok(p) => p,
            Err(e) => {
                step(daemon, id, &tile, TileState::Pending, TileChange::default())?;
                return Err(suspend(e, &format!("moving to tile {}", tile.index)));
            }
        };
        // The gantry's ringing dies down (a physical wait, not a sync).
        std::thread::sleep(settle);
        let label = format!(
            "scan {id} tile {} [{}, {}]",
            tile.index, tile.grid[0], tile.grid[1]
        );
        let capture = child_job(daemon, &label, &capture_request, cancel)?;
        let tile = step(
            daemon,
            id,
            &tile,
            TileState::Capturing,
            TileChange {
                capture_id: Some(capture.id.clone()),
                measured_mm: Some(position.xy_mm),
            },
        )?;
        run_capture(capture.clone()).map_err(store_stop)?;
        let after = reload(daemon, &capture.id)?;
        match after.state {
            JobState::Solving | JobState::Done => {
                step(
                    daemon,
                    id,
                    &tile,
                    TileState::Captured,
                    TileChange::default(),
                )?;
            }
            JobState::Failed if after.error.as_ref().is_some_and(|e| suspends(&e.code)) => {
                // Waited out: the tile is taken again (a new attempt) when
                // the scan resumes.
                step(daemon, id, &tile, TileState::Pending, TileChange::default())?;
                let e = after.error.expect("checked above");
                return Err(Stop::Paused(JobError {
                    code: e.code,
                    message: format!("tile {} ({label}): {}", tile.index, e.message),
                }));
            }
            JobState::Failed => {
                step(daemon, id, &tile, TileState::Failed, TileChange::default())?;
                let why = after.error.map(|e| format!("{}: {}", e.code, e.message));
                return Err(job_error(
                    "scan_tile_failed",
                    format!(
                        "tile {} ({label}) failed: {}",
                        tile.index,
                        why.unwrap_or_default()
                    ),
                ));
            }
            _ => {
                // Cancelled or interrupted: taken again by the next run.
                step(daemon, id, &tile, TileState::Pending, TileChange::default())?;
                return Err(Stop::Cancelled);
            }
        }
        done += 1;
        taken_now += 1;
        // The last sample tile without given depths: their selections
        // choose the scan's depths.
        if samples.contains(&tile.index) {
            if fits && medium.is_none() {
                medium = medium_on_samples(daemon, id, &samples, cancel)?;
            }
            if depths.is_none() {
                depths = select_on_samples(daemon, id, &samples, cancel)?;
            }
        }
        let per_tile = started.elapsed().as_secs_f64() / taken_now as f64;
        let eta_s = per_tile * (total - done) as f64;
        let _ = daemon.store.set_progress(
            id,
            &crate::store::Progress {
                frames_done: done as u32,
                frames_total: total as u32,
                stage: Some("tiles".into()),
                stage_done: done as u64,
                stage_total: total as u64,
            },
        );
        daemon.event(
            id,
            "scan_progress",
            json!({"tiles_done": done, "tiles_total": total, "tile": tile.index, "eta_s": eta_s}),
        );
    }
    drop(stage);
    let solving = daemon.record(id, "solving", || {
        daemon.store.transition(id, JobState::Solving, None)
    });
    if solving.is_none() {
        return Err(Stop::Cancelled);
    }
    // Every tile's solve, then the mosaics.
    let journal = daemon.store.scan_tiles(id).map_err(store_stop)?;
    let captures: Vec<JobId> = journal
        .iter()
        .filter_map(|t| t.capture_id.clone())
        .collect();
    let Some(finals) = wait_final(daemon, &captures, cancel)? else {
        return Err(Stop::Cancelled);
    };
    let depths = depths.unwrap_or_default();
    // What selection chose (or would have chosen) on each tile: the
    // samples' own choices, the others' from their solves' diagnostics.
    let sample_choices = tile_selections(daemon, id)?;
    let mut selection_per_tile = Vec::new();
    for (tile, record) in journal.iter().zip(&finals) {
        if tile.state != TileState::Captured {
            continue;
        }
        let mut to = if record.state == JobState::Done {
            TileState::Solved
        } else {
            TileState::Failed
        };
        // A sample tile was solved at its own selection (and a tile a crash
        // cut short may have been too): every slice i of the mosaic is one
        // depth, so such a tile is solved again at the scan's, from its
        // frames.
        if to == TileState::Solved {
            let summary =
                lamina_capture::read_summary(&daemon.store.capture_dir(&record.id).join("results"))
                    .map_err(|e| job_error(e.code(), e.to_string()))?;
            let alone = sample_choices
                .get(&tile.index)
                .map(|d| json!(d))
                .or_else(|| summary.diagnostics.get("selection_alone").cloned());
            if let Some(alone) = alone {
                selection_per_tile.push(json!({
                    "tile": tile.index,
                    "depths": alone,
                    "sample": sample_choices.contains_key(&tile.index),
                }));
            }
            // A sample tile that fitted a medium other than the scan's
            // (one of several samples) is solved again with the scan's.
            let other_medium =
                medium.is_some() && summary.medium.as_ref().map(|m| m.parameters) != medium;
            if !same_depths(&summary.depths, &depths) || other_medium {
                tracing::info!(tile = tile.index, from = ?summary.depths, to = ?depths, other_medium, "solving the tile again at the scan's depths and medium");
                if let Err(stop) = solve_again(&record.id, &depths, medium) {
                    match stop {
                        Stop::Failed(e) => {
                            tracing::warn!(tile = tile.index, "{}: {}", e.code, e.message);
                            to = TileState::Failed;
                        }
                        other => return Err(other),
                    }
                }
            }
        }
        step(daemon, id, tile, to, TileChange::default())?;
        if to == TileState::Failed {
            return Err(job_error(
                "scan_tile_failed",
                format!(
                    "the solve of tile {} (capture {}) ended {}",
                    tile.index,
                    record.id,
                    record.state.as_str()
                ),
            ));
        }
    }
    let tiles: Vec<crate::scan::mosaic::TileResults> = journal
        .iter()
        .map(|t| crate::scan::mosaic::TileResults {
            capture_dir: daemon.store.capture_dir(
                t.capture_id
                    .as_ref()
                    .expect("a captured tile has its capture"),
            ),
            measured_mm: t.measured_mm.unwrap_or(t.planned_mm),
        })
        .collect();
    let dir = daemon
        .store
        .data_dir()
        .join(crate::scan::SCANS_DIR)
        .join(id.as_str());
    let stitched = crate::scan::mosaic::stitch(
        &tiles,
        plan.tile_px,
        plan.mm_per_px,
        &depths,
        request.thickness.unwrap_or(false),
        daemon.config.scan.mosaic_tile_px,
        &dir,
        id.as_str(),
    )
    .map_err(|e| job_error("mosaic_io", format!("{e:#}")))?;
    Ok(json!({
        "tiles": total,
        "depths": depths,
        "mosaics": stitched.mosaics,
        "report": stitched.report,
        "overlaps": {"accepted": stitched.overlaps_accepted, "found": stitched.overlaps},
        "max_residual_px": stitched.max_residual_px,
        "selection_per_tile": selection_per_tile,
        "medium": medium,
        "seconds": started.elapsed().as_secs_f64(),
    }))
}

/// Where a resumed run puts a tile an earlier run left `moving` or
/// `capturing`, given its capture's state and whether that capture's
/// frames are complete on disk (its manifest written): `captured` when the
/// frames are all there and the capture did not fail, so the tile is only
/// solved (again); `pending` (a new attempt) otherwise.
fn resumed_tile_state(tile: TileState, capture: Option<(JobState, bool)>) -> TileState {
    match (tile, capture) {
        (
            TileState::Capturing,
            Some((JobState::Solving | JobState::Done | JobState::Interrupted, true)),
        ) => TileState::Captured,
        _ => TileState::Pending,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_tile_whose_frames_are_all_on_disk_is_not_taken_again() {
        use JobState as J;
        use TileState as T;
        // Killed after its last frame: solved from disk.
        for state in [J::Done, J::Interrupted, J::Solving] {
            assert_eq!(
                resumed_tile_state(T::Capturing, Some((state, true))),
                T::Captured
            );
        }
        // Killed during its frames (no manifest), failed, cancelled, or
        // never created: a new attempt.
        for capture in [
            Some((J::Interrupted, false)),
            Some((J::Running, false)),
            Some((J::Failed, true)),
            Some((J::Cancelled, true)),
            Some((J::Queued, false)),
            None,
        ] {
            assert_eq!(resumed_tile_state(T::Capturing, capture), T::Pending);
        }
        // A tile left moving has no frames of this attempt.
        assert_eq!(
            resumed_tile_state(T::Moving, Some((J::Done, true))),
            T::Pending
        );
    }

    #[test]
    fn sample_tiles_spread_from_the_first_to_the_last() {
        assert_eq!(sample_tiles(9, 1), [0]);
        assert_eq!(sample_tiles(9, 2), [0, 8]);
        assert_eq!(sample_tiles(9, 3), [0, 4, 8]);
        assert_eq!(sample_tiles(4, 3), [0, 2, 3]);
        assert_eq!(sample_tiles(2, 5), [0, 1], "no more than there are");
        assert_eq!(sample_tiles(1, 3), [0]);
    }

    #[test]
    fn the_depths_found_on_half_the_samples_are_the_scan_s() {
        // One sample: its choice.
        assert_eq!(combine_selections(&[vec![5.0, 15.0]]), [5.0, 15.0]);
        // Three samples agree on two layers within 1 T; a third depth seen
        // on one sample only is left out; each layer at its median.
        let got = combine_selections(&[vec![5.0, 15.0], vec![5.4, 14.6, 9.0], vec![4.8, 15.2]]);
        assert_eq!(got, [5.0, 15.0]);
        // Two samples: a layer on either one is on half of them.
        assert_eq!(
            combine_selections(&[vec![5.0], vec![5.5, 12.0]]),
            [5.25, 12.0]
        );
        // Nothing common to half of three: the first sample's choice.
        assert_eq!(
            combine_selections(&[vec![3.0], vec![9.0], vec![16.0]]),
            [3.0]
        );
        assert!(combine_selections(&[]).is_empty());
    }
}
