//! The alignment model, camera px → projector px: a homography (the plane
//! of the target seen through two pinhole optics) plus a smooth residual, a
//! bivariate polynomial in normalised camera coordinates that absorbs lens
//! distortion (radial `k1` is a cubic term, so the default degree 5 holds it
//! with room to spare). Fitted by normalised DLT (Hartley), then linear
//! least squares of the residual, then both again on the inliers; and its
//! inverse, projector px → camera px, by Newton's method.

use nalgebra::{DMatrix, DVector, Matrix3, SMatrix, Vector3};
use serde::{Deserialize, Serialize};

use crate::error::{CalibrationError, Result};
use crate::patterns::{Decoded, percentile};

/// How the map is fitted.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FitOptions {
    /// Total degree of the residual polynomial (0 = homography only, ≤ 7).
    pub degree: u32,
    /// At most this many decoded pixels enter the fit (an even subsample).
    pub max_points: usize,
    /// Inliers are within `max(min_outlier_px, 5 · robust σ)` of the first
    /// fit.
    pub min_outlier_px: f64,
}

impl Default for FitOptions {
    fn default() -> Self {
        Self {
            degree: 5,
            max_points: 200_000,
            min_outlier_px: 0.5,
        }
    }
}

/// Residuals of the decoded coordinates against the fitted map, projector px.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ResidualStats {
    /// Decoded pixels the fit saw.
    pub points: usize,
    /// Of which inliers.
    pub inliers: usize,
    /// RMS distance of the inliers, px.
    pub rms_px: f64,
    /// Median distance, px.
    pub median_px: f64,
    /// 95th percentile, px.
    pub p95_px: f64,
    /// Largest inlier distance, px.
    pub max_px: f64,
    /// RMS of the homography alone (before the residual field), px.
    pub homography_rms_px: f64,
}

/// The fitted camera → projector map.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AlignmentFit {
    /// Camera size, px.
    pub camera: [u32; 2],
    /// Projector size, px.
    pub projector: [u32; 2],
    /// Homography, row-major, camera px → projector px (`h[8] = 1`).
    pub homography: [f64; 9],
    /// Residual polynomial degree.
    pub degree: u32,
    /// `u = (x − cx) / s`, `v = (y − cy) / s` with `[cx, cy, s]`.
    pub normalisation: [f64; 3],
    /// Coefficients of `u^i v^j`, `i + j ≤ degree`, ordered by `j` then `i`
    /// ([`monomials`]), for the `x` residual.
    pub residual_x: Vec<f64>,
    /// … for the `y` residual.
    pub residual_y: Vec<f64>,
}

/// The exponents `(i, j)` of the residual polynomial's terms.
pub fn monomials(degree: u32) -> Vec<(u32, u32)> {
    let mut t = Vec::new();
    for j in 0..=degree {
        for i in 0..=(degree - j) {
            t.push((i, j));
        }
    }
    t
}

fn powers(x: f64, n: u32, out: &mut [f64; 8]) {
    out[0] = 1.0;
    for k in 1..=n as usize {
        out[k] = out[k - 1] * x;
    }
}

fn basis(u: f64, v: f64, terms: &[(u32, u32)], degree: u32, out: &mut Vec<f64>) {
    let (mut pu, mut pv) = ([0.0; 8], [0.0; 8]);
    powers(u, degree, &mut pu);
    powers(v, degree, &mut pv);
    out.clear();
    out.extend(terms.iter().map(|&(i, j)| pu[i as usize] * pv[j as usize]));
}

fn apply_h(h: &[f64; 9], x: f64, y: f64) -> [f64; 2] {
    let w = h[6] * x + h[7] * y + h[8];
    [
        (h[0] * x + h[1] * y + h[2]) / w,
        (h[3] * x + h[4] * y + h[5]) / w,
    ]
}

impl AlignmentFit {
    /// Projector coordinate of camera coordinate `(x, y)`.
    pub fn camera_to_projector(&self, x: f64, y: f64) -> [f64; 2] {
        let [hx, hy] = apply_h(&self.homography, x, y);
        if self.degree == 0 && self.residual_x.len() <= 1 {
            let (a, b) = (
                self.residual_x.first().copied().unwrap_or(0.0),
                self.residual_y.first().copied().unwrap_or(0.0),
            );
            return [hx + a, hy + b];
        }
        let [cx, cy, s] = self.normalisation;
        let (u, v) = ((x - cx) / s, (y - cy) / s);
        let (mut pu, mut pv) = ([0.0; 8], [0.0; 8]);
        powers(u, self.degree, &mut pu);
        powers(v, self.degree, &mut pv);
        let (mut rx, mut ry) = (0.0, 0.0);
        let mut k = 0;
        let d = self.degree as usize;
        for (j, vj) in pv.iter().enumerate().take(d + 1) {
            for ui in pu.iter().take(d - j + 1) {
                let b = ui * vj;
                rx += self.residual_x[k] * b;
                ry += self.residual_y[k] * b;
                k += 1;
            }
        }
        [hx + rx, hy + ry]
    }

    /// Camera coordinate that maps to projector coordinate `(x, y)`, by
    /// Newton's method from the homography's inverse; `None` if it does not
    /// converge (far outside the fitted area).
    pub fn projector_to_camera(&self, x: f64, y: f64) -> Option<[f64; 2]> {
        let h = Matrix3::from_row_slice(&self.homography);
        let inv = h.try_inverse()?;
        let q = inv * Vector3::new(x, y, 1.0);
        let mut c = [q[0] / q[2], q[1] / q[2]];
        let step = 0.25;
        for _ in 0..12 {
            let f = self.camera_to_projector(c[0], c[1]);
            let (ex, ey) = (f[0] - x, f[1] - y);
            if ex * ex + ey * ey < 1e-12 {
                return Some(c);
            }
            let fx = self.camera_to_projector(c[0] + step, c[1]);
            let fy = self.camera_to_projector(c[0], c[1] + step);
            let (a, b) = ((fx[0] - f[0]) / step, (fy[0] - f[0]) / step);
            let (cc, d) = ((fx[1] - f[1]) / step, (fy[1] - f[1]) / step);
            let det = a * d - b * cc;
            if !det.is_finite() || det.abs() < 1e-12 {
                return None;
            }
            c[0] -= (d * ex - b * ey) / det;
            c[1] -= (-cc * ex + a * ey) / det;
            if !(c[0].is_finite() && c[1].is_finite()) {
                return None;
            }
        }
        let f = self.camera_to_projector(c[0], c[1]);
        ((f[0] - x).hypot(f[1] - y) < 1e-3).then_some(c)
    }

    /// The map of a perfectly aligned rig of equal sizes: identity.
    pub fn identity(width: u32, height: u32) -> Self {
        Self {
            camera: [width, height],
            projector: [width, height],
            homography: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            degree: 0,
            normalisation: [0.0, 0.0, 1.0],
            residual_x: vec![0.0],
            residual_y: vec![0.0],
        }
    }

    /// The nominal map of an uncalibrated rig: the camera frame stretched
    /// over the projector grid (what resizing without a calibration does).
    pub fn nominal(camera: (u32, u32), projector: (u32, u32)) -> Self {
        let (sx, sy) = (
            f64::from(projector.0) / f64::from(camera.0),
            f64::from(projector.1) / f64::from(camera.1),
        );
        Self {
            camera: [camera.0, camera.1],
            projector: [projector.0, projector.1],
            homography: [sx, 0.0, 0.0, 0.0, sy, 0.0, 0.0, 0.0, 1.0],
            degree: 0,
            normalisation: [0.0, 0.0, 1.0],
            residual_x: vec![0.0],
            residual_y: vec![0.0],
        }
    }

    /// Checks the shape of the coefficients (after deserialising).
    pub fn validate(&self) -> Result<()> {
        let n = monomials(self.degree).len();
        if self.degree > 7 || self.residual_x.len() != n || self.residual_y.len() != n {
            return Err(CalibrationError::InvalidParameter(format!(
                "residual polynomial of degree {} needs {n} coefficients per axis, got {} and {}",
                self.degree,
                self.residual_x.len(),
                self.residual_y.len()
            )));
        }
        let finite = self
            .homography
            .iter()
            .chain(&self.residual_x)
            .chain(&self.residual_y)
            .chain(&self.normalisation)
            .all(|v| v.is_finite());
        if !finite || self.normalisation[2] <= 0.0 {
            return Err(CalibrationError::InvalidParameter(
                "non-finite coefficients".into(),
            ));
        }
        Ok(())
    }
}

/// Normalised DLT (Hartley): the homography `src → dst` minimising the
/// algebraic error, from ≥ 4 point pairs.
pub fn homography_dlt(src: &[[f64; 2]], dst: &[[f64; 2]]) -> Result<[f64; 9]> {
    if src.len() < 4 || src.len() != dst.len() {
        return Err(CalibrationError::NotEnoughData(format!(
            "{} point pairs for a homography (need 4)",
            src.len()
        )));
    }
    let tc = hartley(src);
    let tp = hartley(dst);
    let mut ata = SMatrix::<f64, 9, 9>::zeros();
    for (s, d) in src.iter().zip(dst) {
        let a = tc * Vector3::new(s[0], s[1], 1.0);
        let b = tp * Vector3::new(d[0], d[1], 1.0);
        let (x, y, u, v) = (a[0], a[1], b[0], b[1]);
        let r1 = [-x, -y, -1.0, 0.0, 0.0, 0.0, u * x, u * y, u];
        let r2 = [0.0, 0.0, 0.0, -x, -y, -1.0, v * x, v * y, v];
        for r in [r1, r2] {
            for i in 0..9 {
                for j in 0..9 {
                    ata[(i, j)] += r[i] * r[j];
                }
            }
        }
    }
    let eig = ata.symmetric_eigen();
    let k = eig
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))
        .map(|(i, _)| i)
        .expect("9 eigenvalues");
    let hv = eig.eigenvectors.column(k);
    let hn = Matrix3::new(
        hv[0], hv[1], hv[2], hv[3], hv[4], hv[5], hv[6], hv[7], hv[8],
    );
    let tp_inv = tp
        .try_inverse()
        .ok_or_else(|| CalibrationError::FitFailed("degenerate projector points".into()))?;
    let h = tp_inv * hn * tc;
    let s = h[(2, 2)];
    if !s.is_finite() || s.abs() < 1e-15 {
        return Err(CalibrationError::FitFailed(
            "the homography is degenerate (points on a line?)".into(),
        ));
    }
    let h = h / s;
    Ok([
        h[(0, 0)],
        h[(0, 1)],
        h[(0, 2)],
        h[(1, 0)],
        h[(1, 1)],
        h[(1, 2)],
        h[(2, 0)],
        h[(2, 1)],
        1.0,
    ])
}

/// The similarity that moves the centroid to 0 and the mean distance to √2.
fn hartley(p: &[[f64; 2]]) -> Matrix3<f64> {
    let n = p.len() as f64;
    let (mx, my) = p
        .iter()
        .fold((0.0, 0.0), |(a, b), q| (a + q[0] / n, b + q[1] / n));
    let d = p.iter().map(|q| (q[0] - mx).hypot(q[1] - my)).sum::<f64>() / n;
    let s = if d > 0.0 {
        std::f64::consts::SQRT_2 / d
    } else {
        1.0
    };
    Matrix3::new(s, 0.0, -s * mx, 0.0, s, -s * my, 0.0, 0.0, 1.0)
}

/// Fits the map to the decoded correspondences of a `projector`-sized
/// projector; gives the fit and the residual statistics.
pub fn fit(
    decoded: &Decoded,
    projector: (u32, u32),
    options: &FitOptions,
) -> Result<(AlignmentFit, ResidualStats)> {
    if options.degree > 7 {
        return Err(CalibrationError::InvalidParameter(format!(
            "degree {} must be at most 7",
            options.degree
        )));
    }
    let valid: Vec<usize> = (0..decoded.x.len())
        .filter(|&i| decoded.is_valid(i))
        .collect();
    let terms = monomials(options.degree);
    if valid.len() < 10 * terms.len().max(4) {
        return Err(CalibrationError::NotEnoughData(format!(
            "{} of {} camera pixels decoded; the fit needs at least {}",
            valid.len(),
            decoded.x.len(),
            10 * terms.len().max(4)
        )));
    }
    let stride = valid.len().div_ceil(options.max_points.max(100));
    let w = decoded.width;
    let mut cam = Vec::new();
    let mut proj = Vec::new();
    for &i in valid.iter().step_by(stride) {
        cam.push([(i % w) as f64 + 0.5, (i / w) as f64 + 0.5]);
        proj.push([f64::from(decoded.x[i]), f64::from(decoded.y[i])]);
    }
    let (cw, ch) = (decoded.width as f64, decoded.height as f64);
    let normalisation = [cw / 2.0, ch / 2.0, cw.max(ch) / 2.0];
    let mut inliers: Vec<bool> = vec![true; cam.len()];
    let mut result = None;
    for pass in 0..2 {
        let (src, dst): (Vec<[f64; 2]>, Vec<[f64; 2]>) = cam
            .iter()
            .zip(&proj)
            .zip(&inliers)
            .filter(|(_, k)| **k)
            .map(|((c, p), _)| (*c, *p))
            .unzip();
        let homography = homography_dlt(&src, &dst)?;
        let mut f = AlignmentFit {
            camera: [decoded.width as u32, decoded.height as u32],
            projector: [projector.0, projector.1],
            homography,
            degree: options.degree,
            normalisation,
            residual_x: vec![0.0; terms.len()],
            residual_y: vec![0.0; terms.len()],
        };
        let h_dist: Vec<f64> = src
            .iter()
            .zip(&dst)
            .map(|(c, p)| {
                let q = apply_h(&homography, c[0], c[1]);
                (q[0] - p[0]).hypot(q[1] - p[1])
            })
            .collect();
        let homography_rms_px = rms(&h_dist);
        // Least squares of the residual field on the polynomial basis.
        let m = terms.len();
        let mut ata = DMatrix::<f64>::zeros(m, m);
        let mut atx = DVector::<f64>::zeros(m);
        let mut aty = DVector::<f64>::zeros(m);
        let mut b = Vec::with_capacity(m);
        for (c, p) in src.iter().zip(&dst) {
            let q = apply_h(&homography, c[0], c[1]);
            let (rx, ry) = (p[0] - q[0], p[1] - q[1]);
            basis(
                (c[0] - normalisation[0]) / normalisation[2],
                (c[1] - normalisation[1]) / normalisation[2],
                &terms,
                options.degree,
                &mut b,
            );
            for i in 0..m {
                atx[i] += b[i] * rx;
                aty[i] += b[i] * ry;
                for j in i..m {
                    ata[(i, j)] += b[i] * b[j];
                }
            }
        }
        for i in 0..m {
            for j in 0..i {
                ata[(i, j)] = ata[(j, i)];
            }
        }
        let chol = ata.cholesky().ok_or_else(|| {
            CalibrationError::FitFailed(
                "the residual field is under-determined (decoded area too small)".into(),
            )
        })?;
        f.residual_x = chol.solve(&atx).iter().copied().collect();
        f.residual_y = chol.solve(&aty).iter().copied().collect();
        // Distances of every point (inlier or not) to the fitted map.
        let dist: Vec<f64> = cam
            .iter()
            .zip(&proj)
            .map(|(c, p)| {
                let q = f.camera_to_projector(c[0], c[1]);
                (q[0] - p[0]).hypot(q[1] - p[1])
            })
            .collect();
        if pass == 0 {
            let d32: Vec<f32> = dist.iter().map(|&d| d as f32).collect();
            let sigma = 1.4826 * f64::from(percentile(&d32, 0.5));
            let limit = options.min_outlier_px.max(5.0 * sigma);
            inliers = dist.iter().map(|&d| d <= limit).collect();
            continue;
        }
        let kept: Vec<f64> = dist
            .iter()
            .zip(&inliers)
            .filter(|(_, k)| **k)
            .map(|(d, _)| *d)
            .collect();
        let k32: Vec<f32> = kept.iter().map(|&d| d as f32).collect();
        let stats = ResidualStats {
            points: cam.len(),
            inliers: kept.len(),
            rms_px: rms(&kept),
            median_px: f64::from(percentile(&k32, 0.5)),
            p95_px: f64::from(percentile(&k32, 0.95)),
            max_px: kept.iter().copied().fold(0.0, f64::max),
            homography_rms_px,
        };
        result = Some((f, stats));
    }
    result.ok_or_else(|| CalibrationError::FitFailed("no fit".into()))
}

fn rms(v: &[f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    (v.iter().map(|d| d * d).sum::<f64>() / v.len() as f64).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dlt_recovers_a_known_homography() {
        let h = [1.1, 0.05, 3.0, -0.02, 0.95, -2.0, 1e-5, -2e-5, 1.0];
        let src: Vec<[f64; 2]> = (0..50)
            .map(|k| [f64::from(k % 7) * 30.0, f64::from(k / 7) * 25.0])
            .collect();
        let dst: Vec<[f64; 2]> = src.iter().map(|p| apply_h(&h, p[0], p[1])).collect();
        let got = homography_dlt(&src, &dst).unwrap();
        for (a, b) in got.iter().zip(&h) {
            assert!((a - b).abs() < 1e-8 * (1.0 + b.abs()), "{got:?}");
        }
    }

    #[test]
    fn inverse_inverts() {
        let mut f = AlignmentFit::identity(100, 80);
        f.degree = 3;
        f.normalisation = [50.0, 40.0, 50.0];
        f.residual_x = vec![0.0; 10];
        f.residual_y = vec![0.0; 10];
        f.residual_x[3] = 2.0; // u³
        f.residual_y[4] = -1.0; // u·v
        f.homography = [0.9, 0.01, 4.0, -0.01, 1.02, -3.0, 0.0, 0.0, 1.0];
        f.validate().unwrap();
        for (x, y) in [(10.0, 10.0), (50.0, 40.0), (90.0, 70.0)] {
            let c = f.projector_to_camera(x, y).unwrap();
            let p = f.camera_to_projector(c[0], c[1]);
            assert!((p[0] - x).abs() < 1e-6 && (p[1] - y).abs() < 1e-6);
        }
        let mut bad = f.clone();
        bad.residual_y.pop();
        assert!(bad.validate().is_err());
    }
}
