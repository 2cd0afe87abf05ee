//! [`ProjectorMap`]: for every projector pixel, the camera coordinate that
//! sees its centre (the fitted map inverted once, at calibration time), and
//! [`ProjectorMap::resample`], which turns a camera frame into a frame on
//! the projector grid — what the separation and the solver work on.
//!
//! Resampling reads the camera frame at each projector pixel centre with a
//! Catmull-Rom bicubic (default; it keeps the checker edges sharp, where a
//! bilinear read blurs the finest pitches) or bilinear interpolation.
//! Camera pixel `i` is the sample at coordinate `i + 0.5`. Projector pixels
//! the camera does not see (outside its frame, or where nothing decoded)
//! are invalid and read 0.

use lamina_solver::Plane;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{CalibrationError, Result};
use crate::fit::AlignmentFit;
use crate::patterns::Decoded;

/// Interpolation of the camera frame.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Interpolation {
    /// Bilinear.
    Bilinear,
    /// Catmull-Rom bicubic (a = −0.5), clamped to the 2×2 neighbours' range
    /// so it never rings below 0.
    Bicubic,
    /// Inverse imaging: the projector-grid frame whose view through the
    /// fitted map (each camera pixel reading the projector pixels around
    /// its coordinate bilinearly) best matches the camera frame, by
    /// regularised least squares (conjugate gradients from the bicubic
    /// read). Direct interpolation smooths a checker twice — once in the
    /// optics, once in the read — and that lost contrast at the finest
    /// pitches looks like depth to the solver; undoing the first smoothing
    /// keeps the separation of a misaligned rig within 0.01 ZNCC of a
    /// perfect one (see the mock-rig tests). Needs the fit.
    #[default]
    Inverse,
}

/// One camera pixel's row of the view operator.
type ViewRow = (u32, [u32; 4], [f32; 4]);

/// For each camera pixel that sees the projector: the first of its 2×2
/// projector pixels and their bilinear weights (the imaging operator that
/// [`Interpolation::Inverse`] inverts).
#[derive(Clone, Debug, PartialEq, Default)]
pub struct ViewWeights {
    /// `(camera pixel, [projector pixel index or u32::MAX; 4], weights)`.
    rows: Vec<ViewRow>,
}

impl ViewWeights {
    /// The operator of `fit`: camera pixel centres mapped to projector
    /// coordinates, read bilinearly between projector pixel centres, zero
    /// beyond the projector's edge.
    pub fn from_fit(fit: &AlignmentFit) -> Self {
        let (cw, ch) = (fit.camera[0] as usize, fit.camera[1] as usize);
        let (pw, ph) = (fit.projector[0] as i64, fit.projector[1] as i64);
        let rows: Vec<Vec<ViewRow>> = (0..ch)
            .into_par_iter()
            .map(|y| {
                let mut out = Vec::new();
                for x in 0..cw {
                    let p = fit.camera_to_projector(x as f64 + 0.5, y as f64 + 0.5);
                    let (sx, sy) = (p[0] - 0.5, p[1] - 0.5);
                    let (x0, y0) = (sx.floor(), sy.floor());
                    let (i, j) = (x0 as i64, y0 as i64);
                    if !(sx.is_finite() && sy.is_finite()) || i < -1 || j < -1 || i >= pw || j >= ph
                    {
                        continue;
                    }
                    let (fx, fy) = ((sx - x0) as f32, (sy - y0) as f32);
                    let mut idx = [u32::MAX; 4];
                    let mut w = [0f32; 4];
                    for (k, (di, dj, wk)) in [
                        (0, 0, (1.0 - fx) * (1.0 - fy)),
                        (1, 0, fx * (1.0 - fy)),
                        (0, 1, (1.0 - fx) * fy),
                        (1, 1, fx * fy),
                    ]
                    .into_iter()
                    .enumerate()
                    {
                        let (ii, jj) = (i + di, j + dj);
                        if ii >= 0 && jj >= 0 && ii < pw && jj < ph {
                            idx[k] = (jj * pw + ii) as u32;
                            w[k] = wk;
                        }
                    }
                    out.push(((y * cw + x) as u32, idx, w));
                }
                out
            })
            .collect();
        Self {
            rows: rows.concat(),
        }
    }
}

/// Camera coordinate of each projector pixel centre (NaN where invalid).
#[derive(Clone, Debug, PartialEq)]
pub struct ProjectorMap {
    /// Projector width, px.
    pub width: usize,
    /// Projector height, px.
    pub height: usize,
    /// Camera size the coordinates refer to, px.
    pub camera: (usize, usize),
    /// Interleaved `(x, y)` camera coordinates, row-major.
    pub coords: Vec<[f32; 2]>,
    /// The imaging operator, for [`Interpolation::Inverse`] (absent: that
    /// falls back to bicubic).
    pub view: Option<ViewWeights>,
}

impl ProjectorMap {
    /// Inverts `fit` at every projector pixel centre. With `decoded`, a
    /// projector pixel is only valid where some decoded camera pixel lies
    /// within 2 px of its camera coordinate (the fit is not trusted where it
    /// extrapolates).
    pub fn from_fit(fit: &AlignmentFit, decoded: Option<&Decoded>) -> Self {
        let (pw, ph) = (fit.projector[0] as usize, fit.projector[1] as usize);
        let (cw, ch) = (fit.camera[0] as usize, fit.camera[1] as usize);
        let support = decoded.map(|d| dilate(d, 2));
        let mut coords = vec![[f32::NAN; 2]; pw * ph];
        coords.par_chunks_mut(pw).enumerate().for_each(|(y, row)| {
            for (x, out) in row.iter_mut().enumerate() {
                let Some(c) = fit.projector_to_camera(x as f64 + 0.5, y as f64 + 0.5) else {
                    continue;
                };
                let inside = c[0] >= 0.5
                    && c[1] >= 0.5
                    && c[0] <= cw as f64 - 0.5
                    && c[1] <= ch as f64 - 0.5;
                if !inside {
                    continue;
                }
                if let Some(s) = &support {
                    let (i, j) = (c[0] as usize, c[1] as usize);
                    if !s[j.min(ch - 1) * cw + i.min(cw - 1)] {
                        continue;
                    }
                }
                *out = [c[0] as f32, c[1] as f32];
            }
        });
        Self {
            width: pw,
            height: ph,
            camera: (cw, ch),
            coords,
            view: Some(ViewWeights::from_fit(fit)),
        }
    }

    /// Adds the imaging operator of `fit` (after [`from_bytes`](Self::from_bytes)).
    pub fn with_view(mut self, fit: &AlignmentFit) -> Self {
        self.view = Some(ViewWeights::from_fit(fit));
        self
    }

    /// Projector pixels with a camera coordinate.
    pub fn valid_count(&self) -> usize {
        self.coords.iter().filter(|c| c[0].is_finite()).count()
    }

    /// Resamples a camera frame onto the projector grid.
    pub fn resample(&self, camera: &Plane, interpolation: Interpolation) -> Result<Plane> {
        if (camera.width, camera.height) != self.camera {
            return Err(CalibrationError::InvalidParameter(format!(
                "camera frame is {}x{} but the calibration was made at {}x{}",
                camera.width, camera.height, self.camera.0, self.camera.1
            )));
        }
        let direct = match interpolation {
            Interpolation::Inverse => Interpolation::Bicubic,
            other => other,
        };
        let mut out = Plane::zeros(self.width, self.height);
        out.data
            .par_chunks_mut(self.width)
            .zip(self.coords.par_chunks(self.width))
            .for_each(|(row, cs)| {
                for (o, c) in row.iter_mut().zip(cs) {
                    if c[0].is_finite() {
                        let (x, y) = (f64::from(c[0]) - 0.5, f64::from(c[1]) - 0.5);
                        *o = match direct {
                            Interpolation::Bilinear => bilinear(camera, x, y),
                            _ => bicubic(camera, x, y),
                        };
                    }
                }
            });
        match (&self.view, interpolation) {
            (Some(view), Interpolation::Inverse) => Ok(self.invert(view, camera, out)),
            _ => Ok(out),
        }
    }

    /// Minimises `‖A·P − C‖² + λ‖P − P₀‖²` over the projector frame `P`
    /// (`A` the view operator, `C` the camera frame, `P₀` the direct read,
    /// `λ` see below) by conjugate
    /// gradients; a fixed iteration budget bounds the time.
    fn invert(&self, view: &ViewWeights, camera: &Plane, start: Plane) -> Plane {
        // λ is relative to the operator's diagonal (≈ 0.5): 0.4 blends in
        // the bicubic read enough to keep the inverse from amplifying
        // camera noise at the projector's Nyquist frequency. Chosen on the
        // mock rig's ZNCC test (λ = 0.001 / 0.1 / 0.4 / 1: deep-slice ZNCC
        // 0.79 / 0.88 / 0.908 / 0.903 against 0.918 for a perfect rig).
        const LAMBDA: f64 = 0.4;
        const ITERATIONS: usize = 40;
        let n = self.width * self.height;
        let apply = |x: &[f64], out: &mut [f64]| {
            out.fill(0.0);
            for (_, idx, w) in &view.rows {
                let mut v = 0.0;
                for k in 0..4 {
                    if idx[k] != u32::MAX {
                        v += f64::from(w[k]) * x[idx[k] as usize];
                    }
                }
                for k in 0..4 {
                    if idx[k] != u32::MAX {
                        out[idx[k] as usize] += f64::from(w[k]) * v;
                    }
                }
            }
            for (o, xi) in out.iter_mut().zip(x) {
                *o += LAMBDA * xi;
            }
        };
        let x0: Vec<f64> = start.data.iter().map(|&v| f64::from(v)).collect();
        let mut b = vec![0.0; n];
        for (c, idx, w) in &view.rows {
            let v = f64::from(camera.data[*c as usize]);
            for k in 0..4 {
                if idx[k] != u32::MAX {
                    b[idx[k] as usize] += f64::from(w[k]) * v;
                }
            }
        }
        for (bi, xi) in b.iter_mut().zip(&x0) {
            *bi += LAMBDA * xi;
        }
        let mut x = x0;
        let mut ax = vec![0.0; n];
        apply(&x, &mut ax);
        let mut r: Vec<f64> = b.iter().zip(&ax).map(|(b, a)| b - a).collect();
        let mut p = r.clone();
        let mut rr: f64 = r.iter().map(|v| v * v).sum();
        let stop = 1e-12 * b.iter().map(|v| v * v).sum::<f64>();
        let mut ap = vec![0.0; n];
        for _ in 0..ITERATIONS {
            if rr <= stop {
                break;
            }
            apply(&p, &mut ap);
            let pap: f64 = p.iter().zip(&ap).map(|(a, b)| a * b).sum();
            if !(pap > 0.0) {
                break;
            }
            let alpha = rr / pap;
            for i in 0..n {
                x[i] += alpha * p[i];
                r[i] -= alpha * ap[i];
            }
            let rr_new: f64 = r.iter().map(|v| v * v).sum();
            let beta = rr_new / rr;
            for i in 0..n {
                p[i] = r[i] + beta * p[i];
            }
            rr = rr_new;
        }
        let valid = |i: usize| self.coords[i][0].is_finite();
        Plane {
            width: self.width,
            height: self.height,
            data: x
                .iter()
                .enumerate()
                .map(|(i, &v)| if valid(i) { v.max(0.0) as f32 } else { 0.0 })
                .collect(),
        }
    }

    /// Little-endian `f32` pairs, row-major (the artefact's `map.bin`).
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut b = Vec::with_capacity(self.coords.len() * 8);
        for c in &self.coords {
            b.extend_from_slice(&c[0].to_le_bytes());
            b.extend_from_slice(&c[1].to_le_bytes());
        }
        b
    }

    /// Reads [`to_bytes`](Self::to_bytes) back.
    pub fn from_bytes(
        bytes: &[u8],
        width: usize,
        height: usize,
        camera: (usize, usize),
    ) -> Result<Self> {
        if bytes.len() != width * height * 8 {
            return Err(CalibrationError::InvalidParameter(format!(
                "map of {} bytes for a {width}x{height} projector (want {})",
                bytes.len(),
                width * height * 8
            )));
        }
        let f = |b: &[u8]| f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
        let coords = bytes
            .chunks_exact(8)
            .map(|c| [f(&c[..4]), f(&c[4..])])
            .collect();
        Ok(Self {
            width,
            height,
            camera,
            coords,
            view: None,
        })
    }
}

/// The decoded mask grown by `r` pixels (a separable box).
fn dilate(d: &Decoded, r: usize) -> Vec<bool> {
    let (w, h) = (d.width, d.height);
    let mut row = vec![false; w * h];
    for y in 0..h {
        let mut last: Option<usize> = None;
        let mut next = vec![usize::MAX; w];
        let mut n = usize::MAX;
        for x in (0..w).rev() {
            if d.is_valid(y * w + x) {
                n = x;
            }
            next[x] = n;
        }
        for x in 0..w {
            if d.is_valid(y * w + x) {
                last = Some(x);
            }
            let near_left = last.is_some_and(|l| x - l <= r);
            let near_right = next[x] != usize::MAX && next[x] - x <= r;
            row[y * w + x] = near_left || near_right;
        }
    }
    let mut out = vec![false; w * h];
    for x in 0..w {
        for y in 0..h {
            let (a, b) = (y.saturating_sub(r), (y + r).min(h - 1));
            out[y * w + x] = (a..=b).any(|k| row[k * w + x]);
        }
    }
    out
}

/// Bilinear read at sample coordinate `(x, y)` (sample `i` at `i`), clamped
/// to the edge.
pub fn bilinear(p: &Plane, x: f64, y: f64) -> f32 {
    let (w, h) = (p.width as isize, p.height as isize);
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = ((x - x0) as f32, (y - y0) as f32);
    let at = |i: isize, j: isize| p.data[(j.clamp(0, h - 1) * w + i.clamp(0, w - 1)) as usize];
    let (i, j) = (x0 as isize, y0 as isize);
    let top = at(i, j) * (1.0 - fx) + at(i + 1, j) * fx;
    let bottom = at(i, j + 1) * (1.0 - fx) + at(i + 1, j + 1) * fx;
    top * (1.0 - fy) + bottom * fy
}

fn catmull_rom(t: f32) -> [f32; 4] {
    let (t2, t3) = (t * t, t * t * t);
    [
        -0.5 * t3 + t2 - 0.5 * t,
        1.5 * t3 - 2.5 * t2 + 1.0,
        -1.5 * t3 + 2.0 * t2 + 0.5 * t,
        0.5 * t3 - 0.5 * t2,
    ]
}

/// Catmull-Rom read at sample coordinate `(x, y)`, clamped to the edge and
/// to the range of the four nearest samples.
pub fn bicubic(p: &Plane, x: f64, y: f64) -> f32 {
    let (w, h) = (p.width as isize, p.height as isize);
    let (x0, y0) = (x.floor(), y.floor());
    let (wx, wy) = (catmull_rom((x - x0) as f32), catmull_rom((y - y0) as f32));
    let (i, j) = (x0 as isize, y0 as isize);
    let at = |i: isize, j: isize| p.data[(j.clamp(0, h - 1) * w + i.clamp(0, w - 1)) as usize];
    let mut v = 0.0f32;
    for (dj, wyj) in wy.iter().enumerate() {
        let jj = j - 1 + dj as isize;
        let mut r = 0.0f32;
        for (di, wxi) in wx.iter().enumerate() {
            r += wxi * at(i - 1 + di as isize, jj);
        }
        v += wyj * r;
    }
    let near = [at(i, j), at(i + 1, j), at(i, j + 1), at(i + 1, j + 1)];
    let lo = near.iter().copied().fold(f32::INFINITY, f32::min);
    let hi = near.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    v.clamp(lo, hi)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity_map_resamples_to_the_same_frame() {
        let fit = AlignmentFit::identity(20, 10);
        let map = ProjectorMap::from_fit(&fit, None);
        assert_eq!(map.valid_count(), 200);
        let cam = Plane::from_fn(20, 10, |x, y| (x * 3 + y * 7) as f32);
        for interp in [
            Interpolation::Bilinear,
            Interpolation::Bicubic,
            Interpolation::Inverse,
        ] {
            let out = map.resample(&cam, interp).unwrap();
            for (a, b) in out.data.iter().zip(&cam.data) {
                assert!((a - b).abs() < 1e-3, "{interp:?}: {a} vs {b}");
            }
        }
        let bytes = map.to_bytes();
        assert_eq!(
            ProjectorMap::from_bytes(&bytes, 20, 10, (20, 10))
                .unwrap()
                .with_view(&fit),
            map
        );
        assert!(ProjectorMap::from_bytes(&bytes[1..], 20, 10, (20, 10)).is_err());
        assert!(
            map.resample(&Plane::zeros(21, 10), Interpolation::Bicubic)
                .is_err()
        );
    }

    #[test]
    fn a_half_pixel_shift_reads_between_samples() {
        let mut fit = AlignmentFit::identity(8, 8);
        fit.homography[2] = -0.5; // projector x = camera x − 0.5
        let map = ProjectorMap::from_fit(&fit, None);
        let cam = Plane::from_fn(8, 8, |x, _| x as f32);
        let out = map.resample(&cam, Interpolation::Bilinear).unwrap();
        assert!((out.get(3, 3) - 3.5).abs() < 1e-4, "{}", out.get(3, 3));
    }
}
