//! The sequencer: the one rig thread. It runs every job that touches the
//! devices (captures, calibrations, the drift check), one at a time in
//! queue order, through one lockstep loop ([`lockstep`]): show a pattern,
//! wait until it is on the mirror, trigger the exposure, grab the frame,
//! verify it.
//!
//! A capture goes stack by stack (one stack per pitch, the phases Eq. 6
//! separates together). A stack whose frame is lost, late or lagging is
//! re-taken as a whole (bounded by `max_retakes` per capture), never stored
//! with a gap. Verified frames are written at once (each atomically) and
//! streamed into the solver's per-pitch separation, so the solve starts the
//! moment the last frame lands. The manifest is written last: a capture
//! directory without one is never complete. The solve itself runs on the
//! solver thread ([`solve`]), so the rig is free for the next job meanwhile.
//! A calibration ([`calibrate`]) re-takes one pattern at a time.
//!
//! Every blocking device call has a timeout; grabs wait in short slices and
//! check the job's cancellation flag in between.

pub mod calibrate;
mod job;
pub mod lockstep;
pub mod plan;
pub mod preview;
pub(crate) mod scan;
pub mod solve;
#[cfg(test)]
mod tests;
pub mod verify;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use lamina_calibration::FramePrep;
use lamina_capture::{CameraFrames, CaptureWriter, FrameEntry, FrameFormat, FrameKind};
use lamina_drivers::{DriverError, Frame, Pattern};
use lamina_solver::Plane;
use lamina_solver::pipeline::Pipeline;
use serde_json::json;

use crate::daemon::{Daemon, Wake};
use crate::store::{JobKind, JobRecord, JobState};
use job::{Leases, Stop, check_space, frame_bytes, job_error};
use lockstep::{Lockstep, Take};
use plan::{CaptureRequest, CaptureSettings, PlannedKind};
use verify::Rejection;

/// Starts the sequencer thread.
pub fn spawn(
    daemon: Arc<Daemon>,
    wake: std::sync::mpsc::Receiver<Wake>,
    solver: solve::SolverHandle,
) -> std::io::Result<std::thread::JoinHandle<()>> {
    std::thread::Builder::new()
        .name("lamina-sequencer".into())
        .spawn(move || {
            raise_priority();
            run_loop(&daemon, &wake, &solver)
        })
}

/// Puts the calling (sequencer) thread in the lowest real-time priority,
/// SCHED_FIFO 1, when the process may (root, or CAP_SYS_NICE as the unit in
/// systemd/ grants): it then always runs before HTTP workers, the solver and
/// other processes, so frame timing does not depend on load. The thread only
/// ever blocks on devices and channels, so it cannot starve the machine.
fn raise_priority() {
    use thread_priority::{
        RealtimeThreadSchedulePolicy, ThreadPriority, ThreadSchedulePolicy,
        set_thread_priority_and_policy, thread_native_id,
    };
    match set_thread_priority_and_policy(
        thread_native_id(),
        ThreadPriority::Min,
        ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo),
    ) {
        Ok(()) => tracing::info!("sequencer thread runs at real-time priority (SCHED_FIFO)"),
        Err(e) => tracing::info!(
            "sequencer thread runs at normal priority ({e:?}); grant CAP_SYS_NICE for steadier frame timing under load"
        ),
    }
}

fn run_loop(
    daemon: &Arc<Daemon>,
    wake: &std::sync::mpsc::Receiver<Wake>,
    solver: &solve::SolverHandle,
) {
    let mut backoff: Option<Duration> = None;
    loop {
        daemon.heartbeat.beat();
        loop {
            if daemon.shutting_down.load(Ordering::SeqCst) {
                return;
            }
            // Between jobs: the console's preview and test patterns.
            preview::serve_pending(daemon);
            let outcome = daemon.store.next_queued().and_then(|job| {
                job.map(|job| {
                    let _running = crate::rig_requests::RigBusy::mark(&daemon.rig_requests);
                    run_job(daemon, job, solver)
                })
                .transpose()
            });
            match outcome {
                Ok(Some(())) => {
                    backoff = None;
                    daemon.set_problem(None);
                }
                Ok(None) => {
                    daemon.set_problem(None);
                    // Idle: a scan a full disk paused goes on once the
                    // space is back.
                    if resume_cleared_scans(daemon) {
                        continue;
                    }
                    break;
                }
                // The index cannot be read or written (a full disk, a
                // damaged file): never retry in a tight loop. Wait, longer
                // each time up to a minute, and say why meanwhile.
                Err(e) => {
                    let wait = backoff.map_or(Duration::from_secs(1), |b: Duration| {
                        (b * 2).min(Duration::from_secs(60))
                    });
                    backoff = Some(wait);
                    daemon.set_problem(Some(format!(
                        "the job index cannot be used ({}: {e}); the queue waits, next try in {wait:?}",
                        e.code()
                    )));
                    break;
                }
            }
            daemon.heartbeat.beat();
        }
        preview::serve_pending(daemon);
        match wake.recv_timeout(backoff.unwrap_or(Duration::from_secs(1))) {
            Ok(Wake::Job | Wake::Rig) | Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
            Ok(Wake::Shutdown) | Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => return,
        }
    }
}

/// Queues again every scan paused by a cause that has cleared by itself
/// (`[scan] resume_when_clear`; see [`scan::cause_cleared`]); whether any
/// was.
fn resume_cleared_scans(daemon: &Daemon) -> bool {
    if !daemon.config.scan.resume_when_clear {
        return false;
    }
    let Ok((paused, _)) =
        daemon
            .store
            .list_of(0, 1000, Some(JobState::Paused), Some(JobKind::Scan))
    else {
        return false;
    };
    let mut resumed = false;
    for job in paused {
        if scan::cause_cleared(daemon, &job)
            && daemon
                .transition_from(&job.id, JobState::Paused, JobState::Queued)
                .is_ok()
        {
            tracing::info!(scan = %job.id, "the disk has room again: the scan resumes");
            resumed = true;
        }
    }
    resumed
}

/// Runs `job`; an error is the job index failing to record its start
/// (the job stays queued and the loop backs off).
fn run_job(
    daemon: &Arc<Daemon>,
    job: JobRecord,
    solver: &solve::SolverHandle,
) -> Result<(), crate::store::StoreError> {
    let id = job.id.clone();
    let span = tracing::info_span!("job", job = %id, kind = job.kind.as_str());
    let _enter = span.enter();
    let cancel = daemon.cancel_flag(&id);
    // Only from `queued`: a cancel that got there first wins.
    match daemon.transition_from(&id, JobState::Queued, JobState::Running) {
        Ok(_) => {}
        Err(e @ crate::store::StoreError::InvalidTransition { .. }) => {
            tracing::info!("not started: {e}");
            return Ok(());
        }
        Err(e) => return Err(e),
    }
    tracing::info!("{} started", job.kind.as_str());
    if job.kind == JobKind::Scan {
        let run_capture = |tile: JobRecord| run_job(daemon, tile, solver);
        let solve_again = |capture: &crate::store::JobId,
                           depths: &[f64],
                           medium: Option<lamina_solver::Medium>| {
            solve_again(daemon, capture, depths, medium, &cancel)
        };
        match scan::run(daemon, &job, &cancel, &run_capture, &solve_again) {
            Ok(result) => {
                daemon.record(&id, "done", || daemon.store.complete(&id, &result));
            }
            Err(stop) => stopped(daemon, &id, stop),
        }
        daemon.forget_cancel(&id);
        return Ok(());
    }
    if job.kind == JobKind::Calibration {
        let outcome = calibrate::run(daemon, &job, &cancel);
        match outcome {
            Ok(result) => {
                daemon.record(&id, "done", || daemon.store.complete(&id, &result));
            }
            Err(stop) => stopped(daemon, &id, stop),
        }
        daemon.forget_cancel(&id);
        return Ok(());
    }
    let outcome = serde_json::from_value::<CaptureRequest>(job.request.clone())
        .map_err(|e| job_error("invalid_request", e.to_string()))
        .and_then(|req| {
            req.resolve(&daemon.config.capture, daemon.rig.resolution)
                .map_err(|e| job_error("invalid_request", e.message))
        })
        .and_then(|settings| {
            if daemon.store.capture_is_complete(&id) {
                // An earlier attempt took every frame and only its solve was
                // cut short (a crash, a stop): solve them again from disk.
                tracing::info!("the frames of an earlier attempt are complete: solving them again");
                let dir = daemon.store.capture_dir(&id);
                let pipeline = stored_pipeline(daemon, &dir, &settings)?;
                return Ok((settings, pipeline));
            }
            capture(daemon, &job, &settings, &cancel).map(|p| (settings, p))
        });
    match outcome {
        Ok((settings, pipeline)) => {
            let solving = daemon.record(&id, "solving", || {
                daemon.store.transition(&id, JobState::Solving, None)
            });
            if solving.is_none() {
                daemon.forget_cancel(&id);
                return Ok(());
            }
            solver.submit(solve::SolveTask {
                id: id.clone(),
                dir: daemon.store.capture_dir(&id),
                pipeline,
                options: settings.solve,
                cancel,
            });
        }
        Err(stop) => {
            stopped(daemon, &id, stop);
            daemon.forget_cancel(&id);
        }
    }
    Ok(())
}

/// Solves done capture `id` again from its stored frames at `depths`, on
/// this thread, replacing its results (atomically: `write_results` swaps
/// the directory): a scan's sample tile, solved at its own selection, at
/// the scan's depths. The job stays `done`; a `solved_again` event says so.
/// The medium is `medium` (the scan's fitted one), else the one its results
/// were solved with: never fitted again.
fn solve_again(
    daemon: &Daemon,
    id: &crate::store::JobId,
    depths: &[f64],
    medium: Option<lamina_solver::Medium>,
    cancel: &AtomicBool,
) -> Result<(), Stop> {
    let job = daemon
        .store
        .get(id)
        .map_err(|e| job_error(e.code(), e.to_string()))?
        .ok_or_else(|| job_error("job_not_found", format!("capture {id} is gone")))?;
    let mut settings = serde_json::from_value::<CaptureRequest>(job.request.clone())
        .map_err(|e| job_error("invalid_request", e.to_string()))?
        .resolve(&daemon.config.capture, daemon.rig.resolution)
        .map_err(|e| job_error("invalid_request", e.message))?;
    let Some(options) = settings.solve.as_mut() else {
        return Err(job_error(
            "invalid_request",
            format!("capture {id} is not solved"),
        ));
    };
    options.depths = lamina_solver::pipeline::DepthChoice::Given(depths.to_vec());
    let options = options.clone();
    let dir = daemon.store.capture_dir(id);
    let solved_with = lamina_capture::read_summary(&dir.join("results"))
        .ok()
        .and_then(|s| s.medium)
        .map(|m| m.parameters);
    settings.medium = Some(plan::MediumMode::Given);
    settings.medium_parameters = medium.or(solved_with).or(settings.medium_parameters);
    let started = std::time::Instant::now();
    let pipeline = stored_pipeline(daemon, &dir, &settings)?
        .ok_or_else(|| job_error("invalid_request", format!("capture {id} is not solved")))?;
    let output = pipeline
        .finish(
            &crate::cache::DiskRatioStore::new(false),
            &|| cancel.load(Ordering::SeqCst),
            &|_, _, _| {},
        )
        .map_err(|e| {
            if e.code() == "cancelled" {
                Stop::Cancelled
            } else {
                job_error(e.code(), format!("{e}; {}", e.help()))
            }
        })?;
    let (truth, provenance) = lamina_capture::CaptureDir::open(&dir)
        .and_then(|c| Ok((c.read_truth()?, c.provenance(crate::SOFTWARE))))
        .map_err(|e| job_error(e.code(), e.to_string()))?;
    let summary = lamina_capture::write_results(
        &dir.join("results"),
        &output,
        &truth,
        &options,
        started.elapsed().as_secs_f64(),
        &provenance,
    )
    .map_err(|e| job_error("results_write_failed", e.to_string()))?;
    daemon.event(
        id,
        "solved_again",
        json!({"depths": summary.depths, "seconds": summary.seconds}),
    );
    Ok(())
}

/// A pipeline fed the stored frames of the complete capture in `dir`, put
/// on the grid with the calibration its manifest names, as `lamina solve`
/// feeds it (and as the rig thread fed it while the frames came in).
/// `None` when `settings` do not solve.
fn stored_pipeline(
    daemon: &Daemon,
    dir: &std::path::Path,
    settings: &plan::CaptureSettings,
) -> Result<Option<Pipeline>, Stop> {
    let capture =
        lamina_capture::CaptureDir::open(dir).map_err(|e| job_error(e.code(), e.to_string()))?;
    let recorded = capture.manifest.medium.unwrap_or(daemon.rig.medium);
    let Some((medium, opts)) = settings.solve_with(
        recorded,
        daemon.config.medium.fit,
        &daemon.config.medium.fit_options(),
    ) else {
        return Ok(None);
    };
    let mut pipeline =
        Pipeline::new(medium, opts).map_err(|e| job_error(e.code(), e.to_string()))?;
    let calibrations = daemon.store.data_dir().join(crate::calibration::DIR);
    let correction = lamina_calibration::correction_for(&capture.manifest, &calibrations)
        .map_err(|e| job_error(e.code(), e.to_string()))?;
    for item in lamina_calibration::solver_frames(&capture, FramePrep::new(correction)) {
        let (pattern, frame) = item.map_err(|e| job_error(e.code(), e.to_string()))?;
        pipeline
            .push(pattern, frame)
            .map_err(|e| job_error(e.code(), e.to_string()))?;
    }
    Ok(Some(pipeline))
}

/// Records why job `id` stopped early.
fn stopped(daemon: &Daemon, id: &crate::store::JobId, stop: Stop) {
    match stop {
        Stop::Cancelled => daemon.end_stopped(id),
        Stop::Paused(e) => {
            tracing::warn!(code = %e.code, "scan paused: {}", e.message);
            daemon.record(id, "paused", || {
                daemon
                    .store
                    .transition(id, JobState::Paused, Some(e.clone()))
            });
        }
        Stop::Failed(e) => {
            tracing::warn!(code = %e.code, "job failed: {}", e.message);
            // A final state must not be lost: until the index takes it,
            // the queue waits (backing off) and /healthz says why.
            daemon.record(id, "failed", || {
                daemon
                    .store
                    .transition(id, JobState::Failed, Some(e.clone()))
            });
        }
    }
}

/// One accepted frame, waiting for its stack to complete.
struct Taken {
    planned: plan::PlannedFrame,
    shot: lockstep::Shot,
}

/// Runs the plan: prepares the job (leases, checks, calibration, the
/// capture directory and the recorder), takes the stacks ([`take_stacks`]),
/// and finishes ([`finish`]); returns the pipeline with every pattern frame
/// pushed.
fn capture(
    daemon: &Arc<Daemon>,
    job: &JobRecord,
    settings: &CaptureSettings,
    cancel: &Arc<AtomicBool>,
) -> Result<Option<Pipeline>, Stop> {
    let id = &job.id;
    let rig = &daemon.rig;
    // Room for the whole capture, before the rig is touched.
    check_space(
        daemon,
        job::capture_bytes(daemon, settings),
        "its frames and results",
    )?;
    let mut leases = Leases::acquire(daemon, id.as_str())?;
    lockstep::check_paced_exposure(daemon, settings.exposure_us)?;
    let frame_timeout = Duration::from_micros(u64::from(settings.exposure_us))
        + Duration::from_millis(settings.frame_timeout_ms);
    let mut ls = lockstep::Lockstep::over(&mut leases, daemon, frame_timeout, cancel);
    // A projector that shows only a stored set must hold every pattern of
    // the plan: refuse now, before the first frame.
    let stacks = settings.stacks();
    let patterns: Vec<_> = stacks.iter().flatten().map(|p| p.pattern()).collect();
    lockstep::check_can_show(ls.projector(), &patterns)?;
    let mode = ls.configure(settings.exposure_us, settings.gain)?;
    // Camera frames go onto the projector grid (field-corrected and
    // resampled with the current calibration) before verification.
    let grid = daemon
        .calibrations
        .for_capture(settings.allow_uncalibrated)
        .map_err(|f| job_error(&f.code, f.message))?;
    if !grid.prep.is_active() && (mode.width, mode.height) != rig.resolution {
        return Err(job_error(
            "camera_size_mismatch",
            Rejection::WrongSize {
                got: (mode.width, mode.height),
                want: rig.resolution,
            }
            .describe(),
        ));
    }
    if settings.drift_check {
        calibrate::drift_check(daemon, &mut ls, job, (mode.width, mode.height), settings)?;
    }
    let dir = daemon
        .store
        .prepare_capture_dir(id)
        .map_err(|e| job_error(e.code(), e.to_string()))?;
    let mut writer = CaptureWriter::create(
        &dir,
        rig.resolution.0,
        rig.resolution.1,
        FrameFormat::Tiff16,
    )
    .map_err(|e| job_error(e.code(), e.to_string()))?;
    // The record is the camera's frames as read out; the calibration that
    // puts them on the grid is named, and applied by whoever solves.
    writer.set_camera(CameraFrames {
        width: mode.width,
        height: mode.height,
        bit_depth: mode.bit_depth,
    });
    writer.set_calibration(grid.record.clone());
    // The ground truth, when the camera knows its scene.
    if let Some(known) = ls.known_scene() {
        for (t, plane) in crate::rig::truth_of(&known) {
            writer
                .add_truth(t, &plane)
                .map_err(|e| job_error(e.code(), e.to_string()))?;
        }
    }
    let pipeline = match settings.solve_with(
        rig.medium,
        daemon.config.medium.fit,
        &daemon.config.medium.fit_options(),
    ) {
        Some((medium, opts)) => {
            Some(Pipeline::new(medium, opts).map_err(|e| job_error(e.code(), e.to_string()))?)
        }
        None => None,
    };
    ls.start()?;
    let total = settings.frame_count() as u32;
    let recorder = Recorder::spawn(
        daemon.clone(),
        id.clone(),
        writer,
        pipeline,
        grid.prep.clone(),
        total,
    )
    .map_err(|e| {
        job_error(
            "internal_error",
            format!("starting the recorder thread: {e}"),
        )
    })?;
    // Onto the projector grid for verification; the same plane goes to the
    // solver.
    let to_grid = |f: &Frame| -> Result<Option<Plane>, DriverError> {
        if !grid.prep.is_active() {
            return Ok(None);
        }
        grid.prep
            .to_grid(lamina_calibration::frame_plane(f))
            .map(Some)
            .map_err(|e| DriverError::InvalidSetting {
                device: "calibration".into(),
                reason: e.to_string(),
            })
    };
    let (accepted, retakes) =
        match take_stacks(daemon, &mut ls, &recorder, &stacks, &to_grid, settings) {
            Ok(taken) => taken,
            Err(stop) => {
                // The frames already handed over are written before the job's
                // end is recorded (and before a stop moves its directory
                // aside): the files never change after the state says the job
                // ended.
                drop(ls);
                drop(leases);
                let _ = recorder.finish();
                return Err(stop);
            }
        };
    ls.stop()?;
    drop(ls);
    drop(leases);
    finish(daemon, job, settings, &mode, recorder, accepted, retakes)
}

/// Takes every stack of the plan through the lockstep loop, re-taking a
/// stack whole when one of its frames is rejected; each verified stack goes
/// to the recorder. Returns the frames accepted and the re-takes.
fn take_stacks(
    daemon: &Daemon,
    ls: &mut Lockstep<'_>,
    recorder: &Recorder,
    stacks: &[Vec<plan::PlannedFrame>],
    to_grid: &dyn Fn(&Frame) -> Result<Option<Plane>, DriverError>,
    settings: &CaptureSettings,
) -> Result<(u32, u32), Stop> {
    let rig = &daemon.rig;
    let total = settings.frame_count() as u32;
    let mut retakes = 0u32;
    let mut accepted = 0u32;
    let mut levels = verify::Levels::default();
    let frame_bytes = frame_bytes(rig.camera_resolution);
    for stack in stacks {
        // Never into the reserve: the index must be able to say how the
        // job ended.
        check_space(daemon, stack.len() as u64 * frame_bytes, "the next stack")?;
        'attempt: loop {
            let mut taken: Vec<Taken> = Vec::with_capacity(stack.len());
            let mut rejection: Option<String> = None;
            for planned in stack {
                if recorder.failed() {
                    break;
                }
                let pattern = planned.pattern();
                let span = tracing::debug_span!("frame", index = planned.index, pattern = %pattern.describe());
                let _e = span.enter();
                let shot = match ls.take(&pattern, to_grid, rig.resolution, true)? {
                    Take::Accepted(shot) => shot,
                    Take::Rejected(reason) => {
                        rejection = Some(reason);
                        break;
                    }
                };
                recorder.send(Record::Event(
                    "frame",
                    json!({
                        "k": accepted + taken.len() as u32 + 1,
                        "of": total,
                        "index": planned.index,
                        "kind": planned.kind,
                        "pitch_px": planned.checker.map(|c| c.pitch_px),
                        "phase": planned.phase,
                        "frame_id": shot.frame.frame_id,
                    }),
                ));
                taken.push(Taken {
                    planned: planned.clone(),
                    shot,
                });
            }
            // Every frame passed on its own: does each one's brightness
            // belong to its pattern (a black, white or stale frame for a
            // checker, a flat that shows black)?
            if rejection.is_none() && !recorder.failed() {
                let patterns: Vec<Pattern> = taken.iter().map(|t| t.planned.pattern()).collect();
                let stack: Vec<_> = taken
                    .iter()
                    .zip(&patterns)
                    .map(|(t, p)| {
                        let (b, size) = brightness(&t.shot);
                        (p, b, size)
                    })
                    .collect();
                if let Err(r) = levels.check_stack(&stack) {
                    rejection = Some(r.describe());
                }
            }
            if let Some(reason) = rejection {
                if retakes >= settings.max_retakes {
                    return Err(job_error(
                        "too_many_retakes",
                        format!(
                            "gave up after {retakes} re-takes (max_retakes = {}); last reason: {reason}",
                            settings.max_retakes
                        ),
                    ));
                }
                retakes += 1;
                daemon.metrics.retakes.inc();
                recorder.send(Record::Retake(reason.clone()));
                tracing::warn!(retakes, "re-taking the stack: {reason}");
                ls.restart()?;
                continue 'attempt;
            }
            accepted += taken.len() as u32;
            recorder.send(Record::Stack(taken));
            break;
        }
    }
    Ok((accepted, retakes))
}

/// Waits until the recorder has written every frame, then writes the
/// manifest (medium, settings, per-frame acquisition data) last.
fn finish(
    daemon: &Daemon,
    job: &JobRecord,
    settings: &CaptureSettings,
    mode: &lamina_drivers::CameraMode,
    recorder: Recorder,
    accepted: u32,
    retakes: u32,
) -> Result<Option<Pipeline>, Stop> {
    let rig = &daemon.rig;
    let id = &job.id;
    // Every frame is on disk once the recorder has drained.
    let Recorded {
        mut writer,
        pipeline,
        acquisition,
        accepted: written,
        ..
    } = recorder.finish()?;
    if written != accepted {
        return Err(job_error(
            "internal_error",
            format!("{written} frames written of {accepted} accepted"),
        ));
    }
    writer.set_medium(rig.medium);
    writer.set_metadata(json!({
        "software": crate::SOFTWARE,
        "job": id.as_str(),
        "label": settings.label,
        "mm_per_px": rig.mm_per_px,
        "rig": { "kind": rig.kind, "devices": rig.devices },
        "camera_mode": mode,
        "settings": {
            "pitches": settings.pitches,
            "phases": settings.phases,
            "exposure_us": settings.exposure_us,
            "gain": settings.gain,
            "dark_frame": settings.dark_frame,
            "flat_frame": settings.flat_frame,
            "request": job.request,
        },
        "retakes": retakes,
        "acquisition": acquisition,
    }));
    writer
        .finish()
        .map_err(|e| job_error(e.code(), e.to_string()))?;
    tracing::info!(frames = accepted, retakes, "capture complete");
    Ok(pipeline)
}

/// The brightness of a shot as verified (on the projector grid when it was
/// put there), and the size it has.
fn brightness(shot: &lockstep::Shot) -> (verify::Brightness, (u32, u32)) {
    match &shot.grid {
        Some(g) => (
            verify::Brightness::of(g.data.iter().map(|&v| f64::from(v))),
            (g.width as u32, g.height as u32),
        ),
        None => (
            verify::Brightness::of(shot.frame.pixels.iter().map(|&v| f64::from(v))),
            (shot.frame.width, shot.frame.height),
        ),
    }
}

/// What the sequencer hands to the recorder thread.
enum Record {
    /// An event to store and announce.
    Event(&'static str, serde_json::Value),
    /// A stack was re-taken for this reason.
    Retake(String),
    /// A verified stack: write its frames and stream them into the pipeline.
    Stack(Vec<Taken>),
}

/// What the recorder owned, handed back when it has drained.
struct Recorded {
    writer: CaptureWriter,
    pipeline: Option<Pipeline>,
    /// The frames' way to the solver (it remembers the dark frame).
    prep: FramePrep,
    acquisition: Vec<serde_json::Value>,
    accepted: u32,
}

/// The recorder thread of one capture: it writes verified frames (each file
/// atomically), streams them into the per-pitch separation (Eq. 6), and
/// records events and progress in the store — everything that touches the
/// disk or the store, so the sequencer thread only drives the devices and
/// the frame rate does not depend on fsync latency or on how many HTTP
/// clients are reading the store.
struct Recorder {
    tx: std::sync::mpsc::Sender<Record>,
    handle: std::thread::JoinHandle<Result<Recorded, Stop>>,
    failed: Arc<AtomicBool>,
}

impl Recorder {
    fn spawn(
        daemon: Arc<Daemon>,
        id: crate::store::JobId,
        writer: CaptureWriter,
        pipeline: Option<Pipeline>,
        prep: FramePrep,
        total: u32,
    ) -> std::io::Result<Self> {
        let (tx, rx) = std::sync::mpsc::channel::<Record>();
        let failed = Arc::new(AtomicBool::new(false));
        let flag = failed.clone();
        let handle = std::thread::Builder::new()
            .name("lamina-recorder".into())
            .spawn(move || {
                let mut rec = Recorded {
                    writer,
                    pipeline,
                    prep,
                    acquisition: Vec::new(),
                    accepted: 0,
                };
                let mut error: Option<Stop> = None;
                for msg in rx {
                    match msg {
                        Record::Event(kind, data) => daemon.event(&id, kind, data),
                        Record::Retake(reason) => {
                            let _ = daemon.store.add_retake(&id, &reason);
                        }
                        Record::Stack(taken) if error.is_none() => {
                            if let Err(e) = record_stack(&daemon, &mut rec, taken) {
                                flag.store(true, Ordering::SeqCst);
                                error = Some(e);
                                continue;
                            }
                            let _ = daemon.store.set_progress(
                                &id,
                                &crate::store::Progress {
                                    frames_done: rec.accepted,
                                    frames_total: total,
                                    stage: Some("capture".into()),
                                    stage_done: u64::from(rec.accepted),
                                    stage_total: u64::from(total),
                                },
                            );
                        }
                        Record::Stack(_) => {}
                    }
                }
                match error {
                    Some(e) => Err(e),
                    None => Ok(rec),
                }
            })?;
        Ok(Self { tx, handle, failed })
    }

    fn send(&self, r: Record) {
        // The thread only ends when this sender is dropped.
        let _ = self.tx.send(r);
    }

    /// Whether writing failed (the capture must stop).
    fn failed(&self) -> bool {
        self.failed.load(Ordering::SeqCst)
    }

    /// Waits until everything sent is on disk.
    fn finish(self) -> Result<Recorded, Stop> {
        drop(self.tx);
        self.handle
            .join()
            .map_err(|_| job_error("internal_error", "the recorder thread panicked"))?
    }
}

/// Writes each frame of a verified stack as the camera gave it, and
/// streams it, on the grid and dark-corrected ([`FramePrep`]), into the
/// separation.
fn record_stack(daemon: &Daemon, rec: &mut Recorded, taken: Vec<Taken>) -> Result<(), Stop> {
    for t in taken {
        let frame = &t.shot.frame;
        let plane = lamina_calibration::frame_plane(frame);
        let (kind, pitch_px, shift_px) = match t.planned.kind {
            PlannedKind::Dark => (FrameKind::Dark, 0, [0, 0]),
            PlannedKind::Flat => (FrameKind::Flat, 0, [0, 0]),
            PlannedKind::Pattern => {
                let c = t.planned.checker.expect("pattern frames carry a checker");
                (FrameKind::Pattern, c.pitch_px, c.shift_px)
            }
        };
        let mut entry = FrameEntry::new(
            lamina_solver::pattern::CheckerPattern { pitch_px, shift_px },
            "",
        );
        entry.kind = kind;
        entry.frame_id = Some(frame.frame_id);
        entry.timestamp_ns = Some(t.shot.wall_ns);
        entry.exposure_us = Some(f64::from(frame.exposure_us));
        rec.writer
            .add_frame_entry(entry, &plane)
            .map_err(|e| job_error(e.code(), e.to_string()))?;
        rec.acquisition.push(json!({
            "index": t.planned.index,
            "frame_id": frame.frame_id,
            "camera_timestamp_ns": frame.timestamp_ns,
            "shown_index": t.shot.shown.index,
            "shown_at_ns": t.shot.shown.at_ns,
        }));
        rec.accepted += 1;
        daemon.metrics.frames.inc();
        let grid = match t.shot.grid {
            Some(grid) => grid,
            None => plane,
        };
        if let Some(prepared) = rec.prep.accept(kind, grid)
            && let Some(p) = rec.pipeline.as_mut()
        {
            p.push(
                t.planned.checker.expect("pattern frames carry a checker"),
                prepared,
            )
            .map_err(|e| job_error(e.code(), e.to_string()))?;
        }
    }
    Ok(())
}
