//! The solver thread: takes finished captures (their pipelines already hold
//! the per-pitch separations, Eq. 6), runs depth selection and slice recovery
//! (Eq. 14–17, 19) on rayon, writes `results/` and moves the job to `done`.
//! One solve at a time, in arrival order, so a solve never competes with
//! another for the cores; captures go on meanwhile on the sequencer thread.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use lamina_capture::CaptureDir;
use lamina_solver::pipeline::{Pipeline, SolveOptions, Stage};
use serde_json::json;

use crate::daemon::Daemon;
use crate::store::{JobError, JobId, JobState, Progress};

/// A capture to solve.
pub struct SolveTask {
    /// The job.
    pub id: JobId,
    /// Its capture directory.
    pub dir: PathBuf,
    /// The pipeline with every frame pushed (`None`: skip the solve).
    pub pipeline: Option<Pipeline>,
    /// The options the pipeline was built with.
    pub options: Option<SolveOptions>,
    /// The job's cancellation flag.
    pub cancel: Arc<AtomicBool>,
}

/// Sends tasks to the solver thread.
#[derive(Clone, Debug)]
pub struct SolverHandle {
    tx: mpsc::Sender<SolveTask>,
}

impl SolverHandle {
    /// Queues a task.
    pub fn submit(&self, task: SolveTask) {
        if let Err(mpsc::SendError(task)) = self.tx.send(task) {
            tracing::error!(job = %task.id, "the solver thread is gone");
        }
    }
}

/// Starts the solver thread.
pub fn spawn(daemon: Arc<Daemon>) -> std::io::Result<(SolverHandle, std::thread::JoinHandle<()>)> {
    let (tx, rx) = mpsc::channel::<SolveTask>();
    let handle = std::thread::Builder::new()
        .name("lamina-solver".into())
        .spawn(move || {
            for task in rx {
                run(&daemon, task);
            }
        })?;
    Ok((SolverHandle { tx }, handle))
}

fn run(daemon: &Arc<Daemon>, task: SolveTask) {
    let span = tracing::info_span!("solve", job = %task.id);
    let _enter = span.enter();
    let id = task.id.clone();
    let result = solve(daemon, task);
    daemon.forget_cancel(&id);
    match result {
        Ok(summary) => {
            daemon.event(&id, "result", summary);
            if daemon
                .record(&id, "done", || {
                    daemon.store.transition(&id, JobState::Done, None)
                })
                .is_some()
            {
                tracing::info!("done");
            }
        }
        Err(e) if e.code == "cancelled" => daemon.end_stopped(&id),
        Err(e) => {
            tracing::warn!(code = %e.code, "solve failed: {}", e.message);
            daemon.record(&id, "failed", || {
                daemon
                    .store
                    .transition(&id, JobState::Failed, Some(e.clone()))
            });
        }
    }
}

fn stage_name(s: Stage) -> &'static str {
    match s {
        Stage::MediumFit => "medium_fit",
        Stage::Ratio => "ratio",
        Stage::Lasso => "lasso",
        Stage::Select => "select",
        Stage::Recover => "recover",
        Stage::Model => "model",
        Stage::Thickness => "thickness",
    }
}

fn solve(daemon: &Arc<Daemon>, task: SolveTask) -> Result<serde_json::Value, JobError> {
    let (Some(pipeline), Some(options)) = (task.pipeline, task.options) else {
        return Ok(json!({ "solved": false }));
    };
    let err = |code: &str, message: String| JobError {
        code: code.to_string(),
        message,
    };
    let started = Instant::now();
    let store = crate::cache::DiskRatioStore::new(false);
    let cancel = task.cancel.clone();
    let last = std::sync::Mutex::new((Instant::now() - Duration::from_secs(1), None::<Stage>));
    let frames_total = pipeline.frames_received() as u32;
    let progress = |stage: Stage, done: u64, total: u64| {
        // At most ten events a second, plus every stage change and end.
        let mut last = last.lock().expect("progress lock");
        let now = Instant::now();
        if last.1 == Some(stage) && done < total && now - last.0 < Duration::from_millis(100) {
            return;
        }
        *last = (now, Some(stage));
        drop(last);
        let _ = daemon.store.set_progress(
            &task.id,
            &Progress {
                frames_done: frames_total,
                frames_total,
                stage: Some(stage_name(stage).into()),
                stage_done: done,
                stage_total: total,
            },
        );
        daemon.event(
            &task.id,
            "solve",
            json!({ "stage": stage_name(stage), "done": done, "total": total }),
        );
    };
    let output = pipeline
        .finish(&store, &|| cancel.load(Ordering::SeqCst), &progress)
        .map_err(|e| err(e.code(), format!("{e}; {}", e.help())))?;
    let (truth, provenance) = CaptureDir::open(&task.dir)
        .and_then(|c| Ok((c.read_truth()?, c.provenance(crate::SOFTWARE))))
        .map_err(|e| err(e.code(), e.to_string()))?;
    let elapsed = started.elapsed().as_secs_f64();
    let summary = lamina_capture::write_results(
        &task.dir.join("results"),
        &output,
        &truth,
        &options,
        elapsed,
        &provenance,
    )
    .map_err(|e| err("results_write_failed", e.to_string()))?;
    Ok(json!({
        "solved": true,
        "depths": summary.depths,
        "slices": summary.slices.len(),
        "seconds": summary.seconds,
        "truth_zncc": summary.truth_zncc,
    }))
}
