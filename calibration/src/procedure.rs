//! Running a calibration on a rig: show each pattern, expose, grab, in
//! lockstep, through the `lamina-drivers` traits only (so the daemon's real
//! devices and the mock rig run the same code). Everything runs on the
//! calling thread — the daemon calls it from the thread that holds the
//! rig's leases; every device call has a timeout and `cancel` is checked
//! between frames. Frames are checked for counter gaps (a lost frame would
//! shift every later code by one) and the sequence fails rather than decode
//! misattributed frames.

use std::time::Duration;

use lamina_drivers::{Camera, DriverError, Pattern, Projector, TriggerController, TriggerMode};
use lamina_solver::Plane;

use crate::drift::{DriftCheck, DriftReport};
use crate::error::{CalibrationError, Result};
use crate::field::FieldCorrection;
use crate::fit::{AlignmentFit, FitOptions};
use crate::patterns::{CodeOptions, CodeSet};
use crate::response::{self, CameraPoint, ProjectorPoint, ResponseLimits, ResponseReport};
use crate::{Alignment, frame_plane, raster};

/// The devices of a rig, borrowed for one calibration. The camera must be
/// configured (exposure, gain) by the caller.
pub struct Rig<'a> {
    /// The projector.
    pub projector: &'a mut dyn Projector,
    /// The camera.
    pub camera: &'a mut dyn Camera,
    /// The trigger controller, if the camera is wired to one (hardware
    /// trigger on `trigger_line`); else software triggers.
    pub trigger: Option<&'a mut dyn TriggerController>,
    /// The camera input the trigger controller drives.
    pub trigger_line: u8,
    /// Timeout of each `show`, `fire` and `grab`.
    pub timeout: Duration,
    /// Polled between frames; `true` stops with `DriverError::Cancelled`.
    pub cancel: &'a (dyn Fn() -> bool + Sync),
}

impl std::fmt::Debug for Rig<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Rig")
            .field("projector", &self.projector.info())
            .field("camera", &self.camera.info())
            .finish()
    }
}

impl Rig<'_> {
    /// One frame per pattern, averaged over `repeats` exposures each.
    pub fn capture(&mut self, patterns: &[Pattern], repeats: usize) -> Result<Vec<Plane>> {
        let mode = match self.trigger {
            Some(_) => TriggerMode::Hardware {
                line: self.trigger_line,
            },
            None => TriggerMode::Software,
        };
        self.camera.start(mode)?;
        let out = self.capture_started(patterns, repeats.max(1));
        let stopped = self.camera.stop();
        let _ = self.projector.blank();
        let out = out?;
        stopped?;
        Ok(out)
    }

    fn capture_started(&mut self, patterns: &[Pattern], repeats: usize) -> Result<Vec<Plane>> {
        let mut out = Vec::with_capacity(patterns.len());
        let mut last_id: Option<u64> = None;
        for pattern in patterns {
            self.projector.show(pattern, self.timeout)?;
            let mut acc: Option<Plane> = None;
            for _ in 0..repeats {
                if (self.cancel)() {
                    return Err(DriverError::Cancelled.into());
                }
                match self.trigger.as_mut() {
                    Some(t) => {
                        t.fire(self.timeout)?;
                    }
                    None => self.camera.trigger()?,
                }
                let frame = self.camera.grab(self.timeout)?;
                if let Some(l) = last_id
                    && frame.frame_id != l + 1
                {
                    return Err(CalibrationError::Device(DriverError::Protocol {
                        device: self.camera.info().display_name(),
                        reason: format!(
                            "frame counter jumped from {l} to {} during calibration: a frame was lost",
                            frame.frame_id
                        ),
                    }));
                }
                last_id = Some(frame.frame_id);
                let plane = frame_plane(&frame);
                match acc.as_mut() {
                    Some(a) => a.add_scaled(&plane, 1.0),
                    None => acc = Some(plane),
                }
            }
            let mut a = acc.expect("repeats >= 1");
            a.scale(1.0 / repeats as f32);
            out.push(a);
        }
        Ok(out)
    }
}

/// Projects the alignment sequence and fits the map.
pub fn run_align(
    rig: &mut Rig<'_>,
    code: CodeOptions,
    fit: &FitOptions,
) -> Result<(CodeSet, Alignment)> {
    let (w, h) = rig.projector.resolution();
    let set = CodeSet::new(w, h, code)?;
    let patterns: Vec<Pattern> = set.patterns().map(|p| raster(&p, w, h)).collect();
    let frames = rig.capture(&patterns, 1)?;
    let a = crate::align(&set, &frames, fit)?;
    Ok((set, a))
}

/// Averages `frames` dark (black) and flat (white) frames.
pub fn run_field(rig: &mut Rig<'_>, frames: usize) -> Result<FieldCorrection> {
    let frames = frames.max(1);
    let planes = rig.capture(&[Pattern::Black, Pattern::White], frames)?;
    let mut f = FieldCorrection::from_frames(&planes[..1], &planes[1..], 0.1)?;
    f.stats.dark_frames = frames;
    f.stats.flat_frames = frames;
    Ok(f)
}

/// The projector ramp (`levels` uniform levels at the configured
/// exposure) and the camera ramp (white at `exposures`, then back at
/// `capture_exposure_us`). Changes the camera's exposure and restores it.
pub fn run_response(
    rig: &mut Rig<'_>,
    levels: usize,
    exposures: &[u32],
    capture_exposure_us: u32,
    gain: f64,
    limits: &ResponseLimits,
) -> Result<ResponseReport> {
    let (w, h) = rig.projector.resolution();
    let levels = levels.clamp(3, 256);
    let ramp: Vec<f64> = (0..levels)
        .map(|k| k as f64 / (levels - 1) as f64)
        .collect();
    let uniform = |v: f64| Pattern::Raster {
        width: w,
        height: h,
        pixels: std::sync::Arc::from(vec![(v * 255.0).round() as u8; (w * h) as usize]),
    };
    let configure = |cam: &mut dyn Camera, e: u32| {
        cam.configure(&lamina_drivers::CameraConfig {
            exposure_us: e,
            gain,
            bit_depth: 12,
        })
    };
    let mode = configure(rig.camera, capture_exposure_us)?;
    let full = f64::from((1u32 << mode.bit_depth.min(16)) - 1);
    let patterns: Vec<Pattern> = ramp.iter().map(|&v| uniform(v)).collect();
    let frames = rig.capture(&patterns, 1)?;
    // The central half of the frame: the target, away from vignetting.
    let centre = |p: &Plane| {
        let (x0, y0) = (p.width / 4, p.height / 4);
        p.crop(x0, y0, p.width / 2, p.height / 2).mean()
    };
    let black = centre(&frames[0]);
    let projector: Vec<ProjectorPoint> = ramp
        .iter()
        .zip(&frames)
        .map(|(&level, f)| ProjectorPoint {
            level,
            signal_adu: centre(f) - black,
        })
        .collect();
    let saturated = |p: &Plane| {
        p.data.iter().filter(|&&v| f64::from(v) >= full).count() as f64 / p.len() as f64
    };
    let at_capture = saturated(frames.last().expect("levels >= 3"));
    let mut camera = Vec::new();
    for &e in exposures {
        configure(rig.camera, e)?;
        let f = rig.capture(&[Pattern::Black, Pattern::White], 1)?;
        camera.push(CameraPoint {
            exposure_us: e,
            signal_adu: centre(&f[1]) - centre(&f[0]),
            saturated_fraction: saturated(&f[1]),
        });
    }
    configure(rig.camera, capture_exposure_us)?;
    Ok(response::analyse(
        projector,
        camera,
        capture_exposure_us,
        at_capture,
        limits,
    ))
}

/// The drift check against `fit` (made with `code`).
pub fn run_drift(
    rig: &mut Rig<'_>,
    fit: &AlignmentFit,
    code: CodeOptions,
    threshold_px: f64,
) -> Result<DriftReport> {
    let (w, h) = rig.projector.resolution();
    let check = DriftCheck::new(w, h, code)?;
    let patterns: Vec<Pattern> = check.patterns().iter().map(|p| raster(p, w, h)).collect();
    let frames = rig.capture(&patterns, 1)?;
    check.measure(fit, &frames, threshold_px)
}
