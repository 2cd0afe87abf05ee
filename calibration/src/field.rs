//! [`FieldCorrection`]: dark frames (projector black) and flat frames
//! (projector white on a uniform matte target), averaged into a per-camera-
//! pixel offset and gain, applied to every camera frame before it is
//! resampled: `corrected = (raw − dark) · gain`, with `gain` scaled so its
//! mean over the usable pixels is 1 (the image keeps its brightness). It
//! removes the sensor's fixed-pattern offset (DSNU), its pixel-to-pixel
//! gain (PRNU) and the optics' vignetting, together with any non-uniformity
//! of the projector's white.

use lamina_solver::Plane;
use serde::{Deserialize, Serialize};

use crate::error::{CalibrationError, Result};
use crate::patterns::percentile;

/// Summary of a field calibration.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct FieldStats {
    /// Dark frames averaged.
    pub dark_frames: usize,
    /// Flat frames averaged.
    pub flat_frames: usize,
    /// Mean dark level, ADU.
    pub dark_mean_adu: f64,
    /// Spatial standard deviation of the dark level, ADU (fixed-pattern offset).
    pub dark_std_adu: f64,
    /// Mean flat signal above dark, ADU.
    pub flat_mean_adu: f64,
    /// Darkest flat pixel (1st percentile) relative to the mean (vignetting).
    pub flat_p01_relative: f64,
    /// Brightest flat pixel (99th percentile) relative to the mean.
    pub flat_p99_relative: f64,
    /// Pixels too dark in the flat to correct (their gain is 0).
    pub dead_pixels: usize,
}

/// Per-camera-pixel dark offset and flat gain.
#[derive(Clone, Debug, PartialEq)]
pub struct FieldCorrection {
    /// Dark level, ADU.
    pub dark: Plane,
    /// Gain (mean 1 over the usable pixels; 0 where the flat is too dark).
    pub gain: Plane,
    /// What went in.
    pub stats: FieldStats,
}

fn mean_of(frames: &[Plane], what: &str) -> Result<Plane> {
    let first = frames
        .first()
        .ok_or_else(|| CalibrationError::NotEnoughData(format!("no {what} frames")))?;
    let mut acc = Plane::zeros(first.width, first.height);
    for f in frames {
        if !f.same_size(first) {
            return Err(CalibrationError::InvalidParameter(format!(
                "{what} frames of different sizes"
            )));
        }
        acc.add_scaled(f, 1.0 / frames.len() as f32);
    }
    Ok(acc)
}

impl FieldCorrection {
    /// Averages the dark and flat frames; a pixel whose flat signal is below
    /// `min_flat_fraction` of the median is dead (gain 0).
    pub fn from_frames(darks: &[Plane], flats: &[Plane], min_flat_fraction: f64) -> Result<Self> {
        let dark = mean_of(darks, "dark")?;
        let flat = mean_of(flats, "flat")?;
        if !dark.same_size(&flat) {
            return Err(CalibrationError::InvalidParameter(
                "dark and flat frames differ in size".into(),
            ));
        }
        let signal: Vec<f32> = flat
            .data
            .iter()
            .zip(&dark.data)
            .map(|(f, d)| f - d)
            .collect();
        let median = percentile(&signal, 0.5);
        if !(median > 0.0) {
            return Err(CalibrationError::NotEnoughData(
                "the flat frames are no brighter than the dark frames: is the projector on and the target in place?".into(),
            ));
        }
        let floor = (min_flat_fraction as f32) * median;
        let usable: Vec<f32> = signal.iter().copied().filter(|&s| s >= floor).collect();
        let mean = usable.iter().map(|&v| f64::from(v)).sum::<f64>() / usable.len() as f64;
        let mut gain = Plane::zeros(dark.width, dark.height);
        for (g, &s) in gain.data.iter_mut().zip(&signal) {
            if s >= floor {
                *g = (mean / f64::from(s)) as f32;
            }
        }
        let dm = dark.mean();
        let dstd = (dark
            .data
            .iter()
            .map(|&v| (f64::from(v) - dm).powi(2))
            .sum::<f64>()
            / dark.len() as f64)
            .sqrt();
        let stats = FieldStats {
            dark_frames: darks.len(),
            flat_frames: flats.len(),
            dark_mean_adu: dm,
            dark_std_adu: dstd,
            flat_mean_adu: mean,
            flat_p01_relative: f64::from(percentile(&usable, 0.01)) / mean,
            flat_p99_relative: f64::from(percentile(&usable, 0.99)) / mean,
            dead_pixels: signal.len() - usable.len(),
        };
        Ok(Self { dark, gain, stats })
    }

    /// Corrects a camera frame in place.
    pub fn apply(&self, frame: &mut Plane) -> Result<()> {
        if !frame.same_size(&self.dark) {
            return Err(CalibrationError::InvalidParameter(format!(
                "camera frame is {}x{} but the field calibration was made at {}x{}",
                frame.width, frame.height, self.dark.width, self.dark.height
            )));
        }
        for ((v, d), g) in frame
            .data
            .iter_mut()
            .zip(&self.dark.data)
            .zip(&self.gain.data)
        {
            *v = ((*v - d) * g).max(0.0);
        }
        Ok(())
    }

    /// Dark then gain as little-endian `f32` (the artefact's `field.bin`).
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut b = Vec::with_capacity(self.dark.len() * 8);
        for p in [&self.dark, &self.gain] {
            for v in &p.data {
                b.extend_from_slice(&v.to_le_bytes());
            }
        }
        b
    }

    /// Reads [`to_bytes`](Self::to_bytes) back.
    pub fn from_bytes(
        bytes: &[u8],
        width: usize,
        height: usize,
        stats: FieldStats,
    ) -> Result<Self> {
        let n = width * height;
        if bytes.len() != n * 8 {
            return Err(CalibrationError::InvalidParameter(format!(
                "field data of {} bytes for a {width}x{height} camera (want {})",
                bytes.len(),
                n * 8
            )));
        }
        let vals: Vec<f32> = bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        let (d, g) = vals.split_at(n);
        Ok(Self {
            dark: Plane::from_vec(width, height, d.to_vec()).expect("sized"),
            gain: Plane::from_vec(width, height, g.to_vec()).expect("sized"),
            stats,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn removes_offset_gain_and_vignetting() {
        let (w, h) = (16, 12);
        let dark = Plane::from_fn(w, h, |x, y| 10.0 + ((x * 7 + y * 3) % 5) as f32);
        let gain = Plane::from_fn(w, h, |x, y| {
            let r2 = ((x as f32 - 8.0).powi(2) + (y as f32 - 6.0).powi(2)) / 100.0;
            (1.0 - 0.3 * r2) * (1.0 + 0.02 * ((x + 2 * y) % 3) as f32)
        });
        let see = |radiance: f32| {
            Plane::from_fn(w, h, |x, y| {
                dark.get(x, y) + 1000.0 * radiance * gain.get(x, y)
            })
        };
        let fc = FieldCorrection::from_frames(&[see(0.0)], &[see(1.0)], 0.1).unwrap();
        let mut img = see(0.5);
        fc.apply(&mut img).unwrap();
        let m = img.mean() as f32;
        for v in &img.data {
            assert!((v - m).abs() < 1e-2 * m, "{v} vs {m}");
        }
        assert!(fc.stats.flat_p01_relative < 0.9);
        let back = FieldCorrection::from_bytes(&fc.to_bytes(), w, h, fc.stats).unwrap();
        assert_eq!(back, fc);
        assert!(FieldCorrection::from_frames(&[see(0.0)], &[see(0.0)], 0.1).is_err());
    }
}
