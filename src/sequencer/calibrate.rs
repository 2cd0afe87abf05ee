//! A calibration job (`align`, `field`, `response`, `drift`) on the rig
//! thread: the job's leases, the rig's white reference target (when it
//! has one), and
//! [`RigExposures`], the [`Exposures`] the calibration procedures see,
//! implemented with the rig's one [`Lockstep`] loop. So calibration frames
//! are paced, verified (counter, timestamps, lag where the frame is on the
//! pattern's grid) and re-taken like capture frames, and a cancel or
//! SIGTERM stops the job within one grab slice.
//!
//! A re-take here repeats one pattern (with all its averaged exposures):
//! a calibration's patterns are independent, unlike a capture's stack.

use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use lamina_calibration::procedure::Exposures;
use lamina_calibration::{ArtefactKind, CalibrationError, frame_plane};
use lamina_drivers::{CameraMode, DriverError, Pattern};
use lamina_solver::Plane;

use super::job::{Leases, Stop, driver_stop, job_error, lease_timeout};
use super::lockstep::{Lockstep, Take, check_can_show, check_paced_exposure};
use super::plan::CaptureSettings;
use crate::calibration::CalibrationRequest;
use crate::daemon::Daemon;
use crate::store::{JobId, JobRecord, Progress};

/// Runs the calibration job `job`; its artefact (less the fit's
/// coefficients) is the job's result.
pub(super) fn run(
    daemon: &Arc<Daemon>,
    job: &JobRecord,
    cancel: &Arc<AtomicBool>,
) -> Result<serde_json::Value, Stop> {
    let req: CalibrationRequest = serde_json::from_value(job.request.clone())
        .map_err(|e| job_error("invalid_request", e.to_string()))?;
    let exposure_us = req.exposure_us.unwrap_or(daemon.config.capture.exposure_us);
    let gain = daemon.config.capture.gain;
    super::plan::check_exposure(exposure_us, gain)
        .map_err(|e| job_error("invalid_request", format!("{}: {}", e.field, e.message)))?;
    check_paced_exposure(daemon, exposure_us)?;
    let mut leases = Leases::acquire(daemon, job.id.as_str())?;
    let frame_timeout = std::time::Duration::from_micros(u64::from(exposure_us))
        + std::time::Duration::from_millis(daemon.config.capture.frame_timeout_ms);
    let mut lockstep = Lockstep::over(&mut leases, daemon, frame_timeout, cancel);
    let mut rig = RigExposures {
        lockstep: &mut lockstep,
        daemon,
        id: &job.id,
        max_retakes: daemon.config.capture.max_retakes,
        retakes: 0,
        camera_size: daemon.rig.camera_resolution,
        stop: None,
    };
    // A rig with a white reference target puts it in front for align,
    // field and response, as an operator would (the drift check looks at
    // whatever is there); without one, the operator has placed it.
    let mut reference = match &daemon.rig.reference {
        Some(slot) if req.kind != ArtefactKind::Drift => Some(
            slot.acquire(job.id.as_str(), lease_timeout(daemon))
                .map_err(driver_stop)?,
        ),
        _ => None,
    };
    if let Some(r) = reference.as_mut() {
        r.insert(frame_timeout).map_err(driver_stop)?;
    }
    let created = crate::store::now_rfc3339();
    // What the rig thread stopped for (cancel, SIGTERM, a device fault, too
    // many re-takes) is the job's error, not what the procedure made of it.
    let outcome = match rig.configure(exposure_us, gain) {
        Err(e) => Err(rig
            .stop
            .take()
            .unwrap_or_else(|| job_error(e.code(), format!("{e}; {}", e.help())))),
        Ok(_) => daemon
            .calibrations
            .measure(&mut rig, &req, exposure_us, gain, &created)
            .map_err(|f| {
                rig.stop
                    .take()
                    .unwrap_or_else(|| job_error(&f.code, f.message))
            }),
    };
    let retakes = rig.retakes;
    drop(lockstep);
    // Taken away whatever the outcome: the next capture sees the object.
    let retracted = match reference.as_mut() {
        Some(r) => r.retract(frame_timeout).map_err(driver_stop),
        None => Ok(()),
    };
    let artefact = outcome?;
    retracted?;
    tracing::info!(id = %artefact.id, retakes, "calibration stored");
    let mut v =
        serde_json::to_value(&artefact).map_err(|e| job_error("internal_error", e.to_string()))?;
    if let Some(al) = v.get_mut("alignment").and_then(|x| x.as_object_mut()) {
        al.remove("fit");
    }
    Ok(v)
}

/// The rig as a calibration procedure sees it: patterns exposed through
/// the job's [`Lockstep`], re-taken when a frame is rejected.
pub(super) struct RigExposures<'l, 'a> {
    pub(super) lockstep: &'l mut Lockstep<'a>,
    pub(super) daemon: &'l Daemon,
    pub(super) id: &'l JobId,
    /// Re-takes allowed over the job.
    pub(super) max_retakes: u32,
    pub(super) retakes: u32,
    /// The camera's frame size (from the last `configure`).
    pub(super) camera_size: (u32, u32),
    /// Why the rig thread stopped, when it did: the job's real outcome
    /// (the procedure only sees a stand-in error).
    pub(super) stop: Option<Stop>,
}

impl RigExposures<'_, '_> {
    /// Records `stop` and gives the procedure a stand-in error that ends it.
    fn fail(&mut self, stop: Stop) -> CalibrationError {
        self.stop = Some(stop);
        CalibrationError::Device(DriverError::Cancelled)
    }

    fn retake(&mut self, reason: String) -> Result<(), Stop> {
        // The count the job reports is the re-takes made, never one more.
        if self.retakes >= self.max_retakes {
            return Err(job_error(
                "too_many_retakes",
                format!(
                    "gave up after {} re-takes (max_retakes = {}); last reason: {reason}",
                    self.retakes, self.max_retakes
                ),
            ));
        }
        self.retakes += 1;
        self.daemon.metrics.retakes.inc();
        let _ = self.daemon.store.add_retake(self.id, &reason);
        tracing::warn!(retakes = self.retakes, "re-taking the pattern: {reason}");
        self.lockstep.restart()
    }

    fn capture_started(
        &mut self,
        patterns: &[Pattern],
        repeats: usize,
    ) -> Result<Vec<Plane>, Stop> {
        let size = self.camera_size;
        // The lag check needs the frame on the pattern's own grid.
        let lag_check = size == self.daemon.rig.resolution;
        let total = (patterns.len() * repeats) as u64;
        let mut out = Vec::with_capacity(patterns.len());
        for pattern in patterns {
            'pattern: loop {
                let mut sum: Option<Plane> = None;
                for _ in 0..repeats {
                    match self
                        .lockstep
                        .take(pattern, &|_| Ok(None), size, lag_check)?
                    {
                        Take::Accepted(shot) => {
                            let plane = frame_plane(&shot.frame);
                            match sum.as_mut() {
                                Some(s) => s.add_scaled(&plane, 1.0),
                                None => sum = Some(plane),
                            }
                        }
                        Take::Rejected(reason) => {
                            self.retake(reason)?;
                            continue 'pattern;
                        }
                    }
                }
                let mut mean = sum.expect("repeats >= 1");
                mean.scale(1.0 / repeats as f32);
                out.push(mean);
                break;
            }
            let done = (out.len() * repeats) as u64;
            self.daemon.event(
                self.id,
                "calibration_frame",
                serde_json::json!({
                    "k": out.len(),
                    "of": patterns.len(),
                    "exposures": repeats,
                    "pattern": pattern.describe(),
                }),
            );
            let _ = self.daemon.store.set_progress(
                self.id,
                &Progress {
                    frames_done: done as u32,
                    frames_total: total as u32,
                    stage: Some("calibration".into()),
                    stage_done: done,
                    stage_total: total,
                },
            );
        }
        Ok(out)
    }
}

impl Exposures for RigExposures<'_, '_> {
    fn projector_resolution(&self) -> (u32, u32) {
        self.daemon.rig.resolution
    }

    fn capture(
        &mut self,
        patterns: &[Pattern],
        repeats: usize,
    ) -> lamina_calibration::Result<Vec<Plane>> {
        if let Some(stop) = self.stop.take() {
            return Err(self.fail(stop));
        }
        let run = check_can_show(self.lockstep.projector(), patterns)
            .and_then(|()| self.lockstep.start())
            .and_then(|()| self.capture_started(patterns, repeats.max(1)))
            .and_then(|out| self.lockstep.stop().map(|()| out));
        run.map_err(|stop| {
            self.lockstep.abandon();
            self.fail(stop)
        })
    }

    fn configure(&mut self, exposure_us: u32, gain: f64) -> lamina_calibration::Result<CameraMode> {
        match self.lockstep.configure(exposure_us, gain) {
            Ok(mode) => {
                self.camera_size = (mode.width, mode.height);
                Ok(mode)
            }
            Err(stop) => Err(self.fail(stop)),
        }
    }
}

/// The drift check of a capture that asks for one (before unattended
/// scans), through the capture's own lockstep: fails the capture when the
/// rig moved over the threshold.
pub(super) fn drift_check(
    daemon: &Daemon,
    ls: &mut Lockstep<'_>,
    job: &JobRecord,
    camera_size: (u32, u32),
    settings: &CaptureSettings,
) -> Result<(), Stop> {
    let mut rig = RigExposures {
        lockstep: ls,
        daemon,
        id: &job.id,
        max_retakes: settings.max_retakes,
        retakes: 0,
        camera_size,
        stop: None,
    };
    let report = daemon.calibrations.drift(&mut rig).map_err(|f| {
        rig.stop
            .take()
            .unwrap_or_else(|| job_error(&f.code, f.message))
    })?;
    tracing::info!(drift_px = report.drift_px, "drift check");
    if report.exceeded {
        return Err(job_error(
            "calibration_drift",
            format!(
                "the rig drifted {:.2} projector px since its alignment (threshold {:.2} px): run `lamina calibrate align` again",
                report.drift_px, report.threshold_px
            ),
        ));
    }
    Ok(())
}
