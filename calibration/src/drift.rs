//! The drift check: a few phase-shift patterns (white, black and `steps`
//! sinusoids per axis — 8 frames by default), decoded on the camera and
//! compared with what the stored map predicts. The phase alone is ambiguous
//! by one period, but the stored map says where each pixel looked, so the
//! displacement is the phase difference wrapped to ±P/2 (drifts up to a
//! quarter period, 4 px at the default period, are measured exactly). An
//! affine field fitted to the displacements (shift, rotation, scale,
//! shear) averages out the noise; the drift is its largest magnitude over
//! the decoded area.

use lamina_solver::Plane;
use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use crate::error::{CalibrationError, Result};
use crate::fit::AlignmentFit;
use crate::patterns::{Axis, CodeKind, CodeOptions, CodePattern, CodeSet, percentile};

/// Default drift threshold, projector px.
pub const DEFAULT_THRESHOLD_PX: f64 = 0.3;

/// What the drift check found.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct DriftReport {
    /// Largest displacement of the fitted affine field over the decoded
    /// area, projector px.
    pub drift_px: f64,
    /// Mean displacement `(x, y)`, projector px.
    pub mean_shift_px: [f64; 2],
    /// Median per-pixel displacement magnitude (noise included), px.
    pub median_px: f64,
    /// Camera pixels compared.
    pub pixels: usize,
    /// The threshold it was judged against, px.
    pub threshold_px: f64,
    /// `drift_px > threshold_px`.
    pub exceeded: bool,
}

/// The drift-check patterns of a projector.
#[derive(Clone, Debug)]
pub struct DriftCheck {
    set: CodeSet,
    kinds: Vec<CodeKind>,
}

impl DriftCheck {
    /// The check for a `width × height` projector with the phase settings of
    /// `options` (use the alignment's).
    pub fn new(width: u32, height: u32, options: CodeOptions) -> Result<Self> {
        let set = CodeSet::new(width, height, options)?;
        let mut kinds = vec![CodeKind::White, CodeKind::Black];
        for axis in [Axis::X, Axis::Y] {
            kinds.extend((0..options.steps).map(|step| CodeKind::Phase { axis, step }));
        }
        Ok(Self { set, kinds })
    }

    /// The patterns, in projection order.
    pub fn patterns(&self) -> Vec<CodePattern> {
        self.kinds.iter().map(|&k| self.set.render(k)).collect()
    }

    /// Compares the frames (in [`patterns`](Self::patterns) order) with `fit`.
    pub fn measure(
        &self,
        fit: &AlignmentFit,
        frames: &[Plane],
        threshold_px: f64,
    ) -> Result<DriftReport> {
        if frames.len() != self.kinds.len() {
            return Err(CalibrationError::InvalidParameter(format!(
                "{} frames for a drift check of {} patterns",
                frames.len(),
                self.kinds.len()
            )));
        }
        let (cw, ch) = (frames[0].width, frames[0].height);
        if [cw as u32, ch as u32] != fit.camera {
            return Err(CalibrationError::InvalidParameter(format!(
                "camera frames are {cw}x{ch} but the calibration was made at {}x{}",
                fit.camera[0], fit.camera[1]
            )));
        }
        let o = self.set.options;
        let (white, black) = (&frames[0], &frames[1]);
        let contrast: Vec<f32> = white
            .data
            .iter()
            .zip(&black.data)
            .map(|(w, b)| w - b)
            .collect();
        let bright = percentile(&contrast, 0.99).max(f32::MIN_POSITIVE);
        let period = f64::from(o.period_px);
        let margin = period / 4.0;
        let trig: Vec<(f64, f64)> = (0..o.steps)
            .map(|k| {
                let a = std::f64::consts::TAU * f64::from(k) / f64::from(o.steps);
                (a.cos(), a.sin())
            })
            .collect();
        let steps = o.steps as usize;
        let mut samples: Vec<([f64; 2], [f64; 2])> = Vec::new();
        // Every second pixel on each axis is plenty.
        for y in (0..ch).step_by(2) {
            for x in (0..cw).step_by(2) {
                let i = y * cw + x;
                if !(contrast[i] >= o.shadow_fraction as f32 * bright) {
                    continue;
                }
                let c = [x as f64 + 0.5, y as f64 + 0.5];
                let p = fit.camera_to_projector(c[0], c[1]);
                if p[0] < margin
                    || p[1] < margin
                    || p[0] > f64::from(fit.projector[0]) - margin
                    || p[1] > f64::from(fit.projector[1]) - margin
                {
                    continue;
                }
                let mut d = [0.0; 2];
                let mut ok = true;
                for a in 0..2 {
                    let (mut re, mut im) = (0.0, 0.0);
                    for (k, (cs, sn)) in trig.iter().enumerate() {
                        let v = f64::from(frames[2 + a * steps + k].data[i]);
                        re += v * cs;
                        im += v * sn;
                    }
                    let amp = 2.0 * re.hypot(im) / f64::from(o.steps);
                    if amp < o.min_modulation * 0.5 * f64::from(contrast[i]) {
                        ok = false;
                        break;
                    }
                    let measured = im.atan2(re).rem_euclid(std::f64::consts::TAU)
                        / std::f64::consts::TAU
                        * period;
                    let diff = measured - p[a];
                    d[a] = diff - period * (diff / period).round();
                }
                if ok {
                    samples.push((c, d));
                }
            }
        }
        if samples.len() < 100 {
            return Err(CalibrationError::NotEnoughData(format!(
                "only {} camera pixels decoded in the drift check: is the target in place and lit?",
                samples.len()
            )));
        }
        let norm = [cw as f64 / 2.0, ch as f64 / 2.0, (cw.max(ch)) as f64 / 2.0];
        let uv = |c: [f64; 2]| [(c[0] - norm[0]) / norm[2], (c[1] - norm[1]) / norm[2]];
        let mut keep = vec![true; samples.len()];
        let mut coef = [[0.0; 3]; 2];
        for pass in 0..2 {
            let mut ata = Matrix3::<f64>::zeros();
            let mut atb = [Vector3::<f64>::zeros(); 2];
            for ((c, d), k) in samples.iter().zip(&keep) {
                if !*k {
                    continue;
                }
                let [u, v] = uv(*c);
                let b = Vector3::new(1.0, u, v);
                ata += b * b.transpose();
                atb[0] += b * d[0];
                atb[1] += b * d[1];
            }
            let inv = ata.try_inverse().ok_or_else(|| {
                CalibrationError::NotEnoughData(
                    "the drift check's decoded area is degenerate".into(),
                )
            })?;
            for a in 0..2 {
                let s = inv * atb[a];
                coef[a] = [s[0], s[1], s[2]];
            }
            if pass == 0 {
                let res: Vec<f32> = samples
                    .iter()
                    .map(|(c, d)| {
                        let [u, v] = uv(*c);
                        let fx = coef[0][0] + coef[0][1] * u + coef[0][2] * v;
                        let fy = coef[1][0] + coef[1][1] * u + coef[1][2] * v;
                        (d[0] - fx).hypot(d[1] - fy) as f32
                    })
                    .collect();
                let limit = (5.0 * 1.4826 * percentile(&res, 0.5)).max(0.05);
                keep = res.iter().map(|&r| r <= limit).collect();
            }
        }
        let (mut umin, mut umax, mut vmin, mut vmax) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for (c, _) in &samples {
            let [u, v] = uv(*c);
            umin = umin.min(u);
            umax = umax.max(u);
            vmin = vmin.min(v);
            vmax = vmax.max(v);
        }
        let mut drift: f64 = 0.0;
        for (u, v) in [(umin, vmin), (umin, vmax), (umax, vmin), (umax, vmax)] {
            let fx = coef[0][0] + coef[0][1] * u + coef[0][2] * v;
            let fy = coef[1][0] + coef[1][1] * u + coef[1][2] * v;
            drift = drift.max(fx.hypot(fy));
        }
        let mags: Vec<f32> = samples
            .iter()
            .map(|(_, d)| d[0].hypot(d[1]) as f32)
            .collect();
        let n = samples.len() as f64;
        let mean = samples
            .iter()
            .fold([0.0, 0.0], |m, (_, d)| [m[0] + d[0] / n, m[1] + d[1] / n]);
        Ok(DriftReport {
            drift_px: drift,
            mean_shift_px: mean,
            median_px: f64::from(percentile(&mags, 0.5)),
            pixels: samples.len(),
            threshold_px,
            exceeded: drift > threshold_px,
        })
    }
}
