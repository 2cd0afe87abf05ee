//! The calibration procedures: which patterns each calibration shows, how
//! many frames it averages, and what it computes from them. They see the
//! rig only through [`Exposures`], "show these patterns and give me one
//! frame of each", so the devices stay with whoever owns them: in the
//! daemon, the one rig thread, whose lockstep loop paces and verifies
//! calibration frames exactly like capture frames (counter gaps,
//! timestamps, re-takes) and stops within a frame when the job is
//! cancelled. Calibration itself stays pure.

use lamina_drivers::{CameraMode, Pattern};
use lamina_solver::Plane;

use crate::drift::{DriftCheck, DriftReport};
use crate::error::Result;
use crate::field::FieldCorrection;
use crate::fit::{AlignmentFit, FitOptions};
use crate::patterns::{CodeOptions, CodeSet};
use crate::response::{self, CameraPoint, ProjectorPoint, ResponseLimits, ResponseReport};
use crate::{Alignment, raster};

/// What a calibration needs of the rig: patterns shown and exposed in
/// lockstep, frames returned on the camera grid. The implementation owns
/// the devices, their timeouts, frame verification and cancellation (a
/// cancelled job returns `CalibrationError::Device(DriverError::Cancelled)`).
pub trait Exposures {
    /// The projector's resolution (the patterns' size).
    fn projector_resolution(&self) -> (u32, u32);
    /// One frame per pattern, in order, each the mean of `repeats`
    /// exposures (`repeats` ≥ 1), as `f32` camera counts.
    fn capture(&mut self, patterns: &[Pattern], repeats: usize) -> Result<Vec<Plane>>;
    /// Sets the camera's exposure and gain (12-bit readout) for the frames
    /// that follow; returns the mode it runs in.
    fn configure(&mut self, exposure_us: u32, gain: f64) -> Result<CameraMode>;
}

/// Projects the alignment sequence and fits the map.
pub fn run_align(
    rig: &mut dyn Exposures,
    code: CodeOptions,
    fit: &FitOptions,
) -> Result<(CodeSet, Alignment)> {
    let (w, h) = rig.projector_resolution();
    let set = CodeSet::new(w, h, code)?;
    let patterns: Vec<Pattern> = set.patterns().map(|p| raster(&p, w, h)).collect();
    let frames = rig.capture(&patterns, 1)?;
    let a = crate::align(&set, &frames, fit)?;
    Ok((set, a))
}

/// Averages `frames` dark (black) and flat (white) frames.
pub fn run_field(rig: &mut dyn Exposures, frames: usize) -> Result<FieldCorrection> {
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
    rig: &mut dyn Exposures,
    levels: usize,
    exposures: &[u32],
    capture_exposure_us: u32,
    gain: f64,
    limits: &ResponseLimits,
) -> Result<ResponseReport> {
    let (w, h) = rig.projector_resolution();
    let levels = levels.clamp(3, 256);
    let ramp: Vec<f64> = (0..levels)
        .map(|k| k as f64 / (levels - 1) as f64)
        .collect();
    let uniform = |v: f64| Pattern::Raster {
        width: w,
        height: h,
        pixels: std::sync::Arc::from(vec![(v * 255.0).round() as u8; (w * h) as usize]),
    };
    let mode = rig.configure(capture_exposure_us, gain)?;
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
        rig.configure(e, gain)?;
        let f = rig.capture(&[Pattern::Black, Pattern::White], 1)?;
        camera.push(CameraPoint {
            exposure_us: e,
            signal_adu: centre(&f[1]) - centre(&f[0]),
            saturated_fraction: saturated(&f[1]),
        });
    }
    rig.configure(capture_exposure_us, gain)?;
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
    rig: &mut dyn Exposures,
    fit: &AlignmentFit,
    code: CodeOptions,
    threshold_px: f64,
) -> Result<DriftReport> {
    let (w, h) = rig.projector_resolution();
    let check = DriftCheck::new(w, h, code)?;
    let patterns: Vec<Pattern> = check.patterns().iter().map(|p| raster(p, w, h)).collect();
    let frames = rig.capture(&patterns, 1)?;
    check.measure(fit, &frames, threshold_px)
}
