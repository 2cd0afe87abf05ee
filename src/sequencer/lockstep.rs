//! The one lockstep loop every rig job runs (captures, calibrations, the
//! drift check): show a pattern → wait until it is on the mirror → trigger
//! the exposure → grab the frame → verify it. It runs on the rig thread
//! only, with the job's device leases, and is the only code in the daemon
//! that exposes frames.
//!
//! [`Lockstep::take`] answers each pattern with an accepted frame or a
//! retryable rejection (lost, late or lagging frame, a transient device
//! error); the caller decides what to re-take (a capture: the whole stack;
//! a calibration: the pattern) and calls [`Lockstep::restart`] first.
//! Grabs wait in slices of [`GRAB_SLICE`] and check the job's cancel flag
//! between them, so cancel and SIGTERM stop any job within one slice of the
//! current frame.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant, SystemTime};

use lamina_drivers::{
    Camera, CameraConfig, CameraMode, DriverError, Frame, Pattern, Projector, Shown,
    TriggerController, TriggerMode,
};

use lamina_solver::Plane;

use super::job::{Leases, Stop, driver_stop, job_error};
use super::verify::Verifier;
use crate::daemon::Daemon;
use crate::rig::Rig;

/// How long `show` may take to put a pattern on the mirror.
pub const SHOW_TIMEOUT: Duration = Duration::from_secs(5);
/// Grabs wait in slices of this length, checking cancellation in between.
pub const GRAB_SLICE: Duration = Duration::from_millis(100);

/// One accepted frame.
#[derive(Debug)]
pub struct Shot {
    /// The frame exactly as the camera gave it: the record.
    pub frame: Frame,
    /// The frame on the projector grid, when the caller's conversion put
    /// it there (what was verified, and what the solver takes).
    pub grid: Option<Plane>,
    /// What the projector reported when the pattern was on the mirror.
    pub shown: Shown,
    /// Wall clock when it was accepted, ns since the Unix epoch.
    pub wall_ns: u64,
}

/// What one [`Lockstep::take`] gave.
#[derive(Debug)]
pub enum Take {
    /// The frame passed every check.
    Accepted(Shot),
    /// A retryable rejection: why, for the re-take's event and log.
    Rejected(String),
}

/// The trigger mode of `rig`'s camera: hardware on the wired line with a
/// trigger controller, or when the projector's trigger output paces it;
/// software otherwise.
pub fn trigger_mode(rig: &Rig) -> TriggerMode {
    if rig.trigger.is_some() || rig.projector_paces_camera {
        TriggerMode::Hardware {
            line: rig.trigger_line,
        }
    } else {
        TriggerMode::Software
    }
}

/// Refuses an exposure longer than the projector's pattern exposure on a
/// rig the projector paces (it would integrate whatever follows).
pub fn check_paced_exposure(daemon: &Daemon, exposure_us: u32) -> Result<(), Stop> {
    let pattern_exposure_us = daemon.config.rig.dlp.exposure_us;
    if daemon.rig.projector_paces_camera && exposure_us > pattern_exposure_us {
        return Err(job_error(
            "exposure_too_long",
            format!(
                "the camera exposure ({exposure_us} µs) is longer than the projector's pattern exposure ([rig.dlp] exposure_us = {pattern_exposure_us} µs) that triggers it; shorten exposure_us or lengthen the pattern's"
            ),
        ));
    }
    Ok(())
}

/// Refuses a set of patterns the projector cannot show (a DLP controller
/// shows only its stored set): before the first frame, not half-way.
pub fn check_can_show<'p>(
    projector: &dyn Projector,
    patterns: impl IntoIterator<Item = &'p Pattern>,
) -> Result<(), Stop> {
    let missing: Vec<String> = patterns
        .into_iter()
        .filter(|p| !projector.can_show(p))
        .map(|p| p.describe())
        .collect();
    if missing.is_empty() {
        return Ok(());
    }
    Err(job_error(
        "pattern_not_stored",
        format!(
            "the projector cannot show {} of this job's patterns ({}{}); store them (for a DLP controller: `lamina dlp patterns`, upload the images, set [rig.dlp] patterns) or capture fewer pitches",
            missing.len(),
            missing
                .iter()
                .take(4)
                .cloned()
                .collect::<Vec<_>>()
                .join(", "),
            if missing.len() > 4 { ", …" } else { "" }
        ),
    ))
}

fn wall_ns() -> u64 {
    SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

/// The grid plane as the verifier sees a frame: the raw frame's counter
/// and timestamps, the plane's pixels rounded to camera counts.
fn grid_view(raw: &Frame, grid: &Plane) -> Frame {
    let max = ((1u32 << raw.bit_depth.clamp(1, 16)) - 1) as f32;
    Frame {
        pixels: grid
            .data
            .iter()
            .map(|v| v.round().clamp(0.0, max) as u16)
            .collect(),
        width: grid.width as u32,
        height: grid.height as u32,
        bit_depth: raw.bit_depth,
        frame_id: raw.frame_id,
        timestamp_ns: raw.timestamp_ns,
        exposure_us: raw.exposure_us,
    }
}

/// The leased devices of one job, driven in lockstep.
pub struct Lockstep<'a> {
    daemon: &'a Daemon,
    projector: &'a mut dyn Projector,
    camera: &'a mut dyn Camera,
    trigger: Option<&'a mut dyn TriggerController>,
    mode: TriggerMode,
    /// Each grab's deadline: the exposure plus the configured slack.
    pub frame_timeout: Duration,
    cancel: &'a AtomicBool,
    verifier: Verifier,
    previous: Option<Pattern>,
    started: bool,
}

impl<'a> Lockstep<'a> {
    /// The lockstep of `daemon`'s rig over the job's leased devices.
    pub fn new(
        daemon: &'a Daemon,
        projector: &'a mut dyn Projector,
        camera: &'a mut dyn Camera,
        trigger: Option<&'a mut dyn TriggerController>,
        frame_timeout: Duration,
        cancel: &'a AtomicBool,
    ) -> Self {
        Self {
            mode: trigger_mode(&daemon.rig),
            daemon,
            projector,
            camera,
            trigger,
            frame_timeout,
            cancel,
            verifier: Verifier::new(),
            previous: Some(Pattern::Black),
            started: false,
        }
    }

    /// The lockstep loop over a job's `leases`.
    pub fn over(
        leases: &'a mut Leases,
        daemon: &'a Daemon,
        frame_timeout: Duration,
        cancel: &'a AtomicBool,
    ) -> Self {
        Self::new(
            daemon,
            &mut **leases.projector,
            &mut **leases.camera,
            leases
                .trigger
                .as_mut()
                .map(|t| &mut ***t as &mut dyn TriggerController),
            frame_timeout,
            cancel,
        )
    }

    /// The projector (for checks before the first frame).
    pub fn projector(&self) -> &dyn Projector {
        &*self.projector
    }

    /// What the camera knows of the scene in front of it (the ground truth
    /// a capture records), if anything.
    pub fn known_scene(&self) -> Option<lamina_drivers::KnownScene> {
        self.camera.known_scene()
    }

    /// Whether the job was asked to stop.
    pub fn cancelled(&self) -> bool {
        self.cancel.load(Ordering::SeqCst)
    }

    /// Configures the camera (between runs only: stops it first).
    pub fn configure(&mut self, exposure_us: u32, gain: f64) -> Result<CameraMode, Stop> {
        if self.started {
            self.stop()?;
        }
        self.camera
            .configure(&CameraConfig {
                exposure_us,
                gain,
                bit_depth: 12,
            })
            .map_err(driver_stop)
    }

    /// Blanks the projector and starts acquisition.
    pub fn start(&mut self) -> Result<(), Stop> {
        self.projector.blank().map_err(driver_stop)?;
        self.camera.start(self.mode).map_err(driver_stop)?;
        self.started = true;
        self.previous = Some(Pattern::Black);
        self.verifier = Verifier::new();
        Ok(())
    }

    /// Restarts acquisition before a re-take: frames still in flight
    /// belong to what was discarded, and the counter starts afresh.
    pub fn restart(&mut self) -> Result<(), Stop> {
        self.camera.stop().map_err(driver_stop)?;
        self.camera.start(self.mode).map_err(driver_stop)?;
        self.verifier.resync();
        Ok(())
    }

    /// Stops acquisition and blanks the projector.
    pub fn stop(&mut self) -> Result<(), Stop> {
        if !std::mem::take(&mut self.started) {
            return Ok(());
        }
        let stopped = self.camera.stop().map_err(driver_stop);
        self.projector.blank().map_err(driver_stop)?;
        stopped
    }

    /// Stops after a failure: best effort, the first error stands.
    pub fn abandon(&mut self) {
        if std::mem::take(&mut self.started) {
            let _ = self.camera.stop();
            let _ = self.projector.blank();
        }
    }

    /// Shows `pattern`, exposes and grabs one frame, puts it through
    /// `convert` (onto the projector grid, or `None`: verify the raw frame),
    /// and verifies it: its size is `size`, its counter follows the last
    /// one, its timestamp moves forward and, when `lag_check` (the frame is
    /// on the pattern's grid), it shows `pattern` rather than the one
    /// before.
    pub fn take(
        &mut self,
        pattern: &Pattern,
        convert: &dyn Fn(&Frame) -> Result<Option<Plane>, DriverError>,
        size: (u32, u32),
        lag_check: bool,
    ) -> Result<Take, Stop> {
        if self.cancelled() {
            self.abandon();
            return Err(Stop::Cancelled);
        }
        self.daemon.heartbeat.beat();
        let started = Instant::now();
        let shown = self
            .projector
            .show(pattern, SHOW_TIMEOUT)
            .map_err(driver_stop)?;
        let fired = match self.trigger.as_mut() {
            Some(board) => board.fire(SHOW_TIMEOUT).map(|_| ()),
            // `show` ran the pattern once: its TRIG_OUT_1 pulse was the
            // trigger.
            None if self.daemon.rig.projector_paces_camera => Ok(()),
            None => self.camera.trigger(),
        };
        let result = fired
            .and_then(|()| self.grab())
            .and_then(|f| convert(&f).map(|grid| (f, grid)));
        let (frame, grid) = match result {
            Ok(f) => f,
            Err(DriverError::Cancelled) => {
                self.abandon();
                return Err(Stop::Cancelled);
            }
            Err(e) if e.is_transient() => {
                self.previous = Some(pattern.clone());
                return Ok(Take::Rejected(e.to_string()));
            }
            Err(e) => {
                self.abandon();
                return Err(driver_stop(e));
            }
        };
        self.daemon
            .metrics
            .frame_latency
            .0
            .observe(started.elapsed().as_secs_f64());
        let previous = if lag_check {
            self.previous.as_ref()
        } else {
            None
        };
        let check = match &grid {
            Some(plane) => self
                .verifier
                .check(&grid_view(&frame, plane), size, pattern, previous),
            None => self.verifier.check(&frame, size, pattern, previous),
        };
        self.previous = Some(pattern.clone());
        match check {
            Ok(()) => Ok(Take::Accepted(Shot {
                frame,
                grid,
                shown,
                wall_ns: wall_ns(),
            })),
            Err(r) if r.is_retryable() => Ok(Take::Rejected(r.describe())),
            Err(r) => {
                self.abandon();
                Err(job_error("frame_rejected", r.describe()))
            }
        }
    }

    /// Grabs one frame within the frame timeout, in slices, checking the
    /// cancel flag in between.
    fn grab(&mut self) -> Result<Frame, DriverError> {
        let timeout = self.frame_timeout;
        let deadline = Instant::now() + timeout;
        loop {
            if self.cancelled() {
                return Err(DriverError::Cancelled);
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(DriverError::Timeout {
                    device: self.camera.info().display_name(),
                    operation: "grab",
                    after: timeout,
                });
            }
            match self.camera.grab(left.min(GRAB_SLICE)) {
                Err(DriverError::Timeout { .. }) => continue,
                other => return other,
            }
        }
    }
}

impl Drop for Lockstep<'_> {
    fn drop(&mut self) {
        self.abandon();
    }
}
