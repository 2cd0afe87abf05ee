//! [`Alignment`]: how the simulated camera sits behind the beam splitter —
//! its own resolution, and the rotation, scale, shift and radial lens
//! distortion (`k1`) between its pixels and the projector's, plus a slow
//! drift of the shift over time. This is the ground truth that
//! `lamina calibrate align` must recover; [`Alignment::camera_to_projector`]
//! exposes it to tests.
//!
//! # The mapping, camera px → projector px
//! With camera size `Wc × Hc`, projector size `Wp × Hp`, camera centre
//! `c0 = (Wc/2, Hc/2)` and `r = ½·√(Wc² + Hc²)` (the half-diagonal):
//!
//! ```text
//! d = (c − c0) / r                        normalised camera coordinate
//! u = d · (1 + k1·|d|²)                   radial distortion (k1 < 0: barrel)
//! q = u · r · b,  b = max(Wp/Wc, Hp/Hc) · (1 + fov_margin)
//! p = (Wp/2, Hp/2) + scale · R(rotation) · q + shift + drift(t)
//! ```
//!
//! `b` makes the camera's field just cover the projector (more with a
//! margin). The defaults (camera = projector size, no misalignment) give
//! exactly `p = c`, today's perfectly aligned rig. All coordinates are
//! continuous pixel coordinates: pixel `i` covers `[i, i + 1)`.
//!
//! # How a camera pixel sees the projector
//! Each camera pixel reads the radiance on the projector grid at its mapped
//! centre by bilinear interpolation between projector pixel centres (a
//! triangle reconstruction filter: the projector lens is modelled as
//! blurring its pixels by about one pixel), with zero radiance beyond the
//! projector's edge. Point sampling keeps the ground truth exact (a camera
//! pixel's coordinate is that of its centre); area integration over the
//! camera pixel's footprint (about 0.8 projector px here) is not modelled.

use lamina_solver::Plane;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Camera resolution and misalignment. Every field has a default, so
/// `[alignment]` may list any subset.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Alignment {
    /// Camera width, px (default: the projector's).
    pub camera_width: Option<u32>,
    /// Camera height, px (default: the projector's).
    pub camera_height: Option<u32>,
    /// Rotation of the camera image on the projector grid, degrees.
    pub rotation_deg: f64,
    /// Scale on top of the nominal camera → projector scale.
    pub scale: f64,
    /// Shift, projector px `[x, y]`.
    pub shift_px: [f64; 2],
    /// Radial distortion of the camera lens (normalised to the half-diagonal).
    pub k1: f64,
    /// Extra field of view: the camera sees this fraction beyond the projector.
    pub fov_margin: f64,
    /// Slow drift of the shift, projector px per hour of rig clock `[x, y]`.
    pub drift_px_per_hour: [f64; 2],
}

impl Default for Alignment {
    fn default() -> Self {
        Self {
            camera_width: None,
            camera_height: None,
            rotation_deg: 0.0,
            scale: 1.0,
            shift_px: [0.0, 0.0],
            k1: 0.0,
            fov_margin: 0.0,
            drift_px_per_hour: [0.0, 0.0],
        }
    }
}

impl Alignment {
    /// Checks the ranges; on failure gives `(field, reason)`.
    pub fn validate(&self) -> Result<(), (&'static str, String)> {
        for (f, v) in [
            ("camera_width", self.camera_width),
            ("camera_height", self.camera_height),
        ] {
            if let Some(v) = v
                && !(1..=crate::MAX_SIZE).contains(&v)
            {
                return Err((f, format!("{v} must be in 1..={}", crate::MAX_SIZE)));
            }
        }
        if !(self.rotation_deg.is_finite() && self.rotation_deg.abs() <= 45.0) {
            return Err((
                "rotation_deg",
                format!("{} must be in -45..=45", self.rotation_deg),
            ));
        }
        if !(self.scale.is_finite() && (0.5..=2.0).contains(&self.scale)) {
            return Err(("scale", format!("{} must be in 0.5..=2", self.scale)));
        }
        if !self
            .shift_px
            .iter()
            .all(|v| v.is_finite() && v.abs() <= 1000.0)
        {
            return Err(("shift_px", "each must be a number in -1000..=1000".into()));
        }
        if !(self.k1.is_finite() && self.k1.abs() <= 0.3) {
            return Err(("k1", format!("{} must be in -0.3..=0.3", self.k1)));
        }
        if !(self.fov_margin.is_finite() && (0.0..=1.0).contains(&self.fov_margin)) {
            return Err((
                "fov_margin",
                format!("{} must be in 0..=1", self.fov_margin),
            ));
        }
        if !self
            .drift_px_per_hour
            .iter()
            .all(|v| v.is_finite() && v.abs() <= 1000.0)
        {
            return Err((
                "drift_px_per_hour",
                "each must be a number in -1000..=1000".into(),
            ));
        }
        Ok(())
    }

    /// Camera size for a `projector`-sized projector.
    pub fn camera_size(&self, projector: (u32, u32)) -> (u32, u32) {
        (
            self.camera_width.unwrap_or(projector.0),
            self.camera_height.unwrap_or(projector.1),
        )
    }

    /// Whether the camera is the projector grid (no resampling at all, even
    /// with `extra_shift` = 0 and no drift).
    pub fn is_identity(&self, projector: (u32, u32)) -> bool {
        self.camera_size(projector) == projector
            && self.rotation_deg == 0.0
            && self.scale == 1.0
            && self.shift_px == [0.0, 0.0]
            && self.k1 == 0.0
            && self.fov_margin == 0.0
            && self.drift_px_per_hour == [0.0, 0.0]
    }

    /// Drift (time-based plus `injected`) at rig time `t_ns`, projector px.
    pub fn drift_at(&self, t_ns: u64, injected: [f64; 2]) -> [f64; 2] {
        let h = t_ns as f64 / 3.6e12;
        [
            injected[0] + self.drift_px_per_hour[0] * h,
            injected[1] + self.drift_px_per_hour[1] * h,
        ]
    }

    /// The ground truth: projector coordinate seen at camera coordinate
    /// `(x, y)` with `drift` added to the shift (see the module docs).
    pub fn camera_to_projector(
        &self,
        projector: (u32, u32),
        x: f64,
        y: f64,
        drift: [f64; 2],
    ) -> [f64; 2] {
        let (cw, ch) = self.camera_size(projector);
        let (cw, ch) = (f64::from(cw), f64::from(ch));
        let (pw, ph) = (f64::from(projector.0), f64::from(projector.1));
        let r = 0.5 * cw.hypot(ch);
        let (dx, dy) = ((x - cw / 2.0) / r, (y - ch / 2.0) / r);
        let k = 1.0 + self.k1 * (dx * dx + dy * dy);
        let b = (pw / cw).max(ph / ch) * (1.0 + self.fov_margin);
        let (qx, qy) = (dx * k * r * b, dy * k * r * b);
        let (s, c) = self.rotation_deg.to_radians().sin_cos();
        [
            pw / 2.0 + self.scale * (c * qx - s * qy) + self.shift_px[0] + drift[0],
            ph / 2.0 + self.scale * (s * qx + c * qy) + self.shift_px[1] + drift[1],
        ]
    }

    /// What the camera sees of `radiance` (on the projector grid) with
    /// `drift`: a plane at the camera's size (see the module docs).
    pub fn camera_view(&self, radiance: &Plane, drift: [f64; 2]) -> Plane {
        self.camera_view_moved(radiance, drift, [0.0, 0.0])
    }

    /// [`camera_view`](Self::camera_view) of a camera knocked by `moved`
    /// camera px (the `shift` fault): camera pixel `c` sees what pixel
    /// `c − moved` sees in place, so the image content moves by `moved`.
    pub fn camera_view_moved(&self, radiance: &Plane, drift: [f64; 2], moved: [f64; 2]) -> Plane {
        let projector = (radiance.width as u32, radiance.height as u32);
        let (cw, ch) = self.camera_size(projector);
        let (cw, ch) = (cw as usize, ch as usize);
        let mut out = Plane::zeros(cw, ch);
        out.data
            .par_chunks_mut(cw)
            .enumerate()
            .for_each(|(y, row)| {
                for (x, v) in row.iter_mut().enumerate() {
                    let (cx, cy) = (x as f64 + 0.5 - moved[0], y as f64 + 0.5 - moved[1]);
                    let p = self.camera_to_projector(projector, cx, cy, drift);
                    *v = sample_zero_outside(radiance, p[0] - 0.5, p[1] - 0.5);
                }
            });
        out
    }
}

/// Bilinear read at sample coordinate `(x, y)`, zero beyond the edge samples.
fn sample_zero_outside(p: &Plane, x: f64, y: f64) -> f32 {
    let (w, h) = (p.width as isize, p.height as isize);
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = ((x - x0) as f32, (y - y0) as f32);
    let (i, j) = (x0 as isize, y0 as isize);
    if i < -1 || j < -1 || i >= w || j >= h {
        return 0.0;
    }
    let at = |i: isize, j: isize| {
        if i < 0 || j < 0 || i >= w || j >= h {
            0.0
        } else {
            p.data[(j * w + i) as usize]
        }
    };
    let top = at(i, j) * (1.0 - fx) + at(i + 1, j) * fx;
    let bottom = at(i, j + 1) * (1.0 - fx) + at(i + 1, j + 1) * fx;
    top * (1.0 - fy) + bottom * fy
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_identity() {
        let a = Alignment::default();
        assert!(a.is_identity((96, 64)));
        let p = a.camera_to_projector((96, 64), 10.5, 20.5, [0.0, 0.0]);
        assert!((p[0] - 10.5).abs() < 1e-9 && (p[1] - 20.5).abs() < 1e-9);
        let img = Plane::from_fn(96, 64, |x, y| (x + 100 * y) as f32);
        assert_eq!(a.camera_view(&img, [0.0, 0.0]), img);
    }

    #[test]
    fn shift_rotation_and_distortion_move_points_as_documented() {
        let a = Alignment {
            camera_width: Some(200),
            camera_height: Some(100),
            shift_px: [3.0, -2.0],
            ..Alignment::default()
        };
        // Camera centre → projector centre + shift; nominal scale 0.5.
        let p = a.camera_to_projector((100, 50), 100.0, 50.0, [0.0, 0.0]);
        assert_eq!(p, [53.0, 23.0]);
        let p = a.camera_to_projector((100, 50), 110.0, 50.0, [0.25, 0.0]);
        assert!((p[0] - 58.25).abs() < 1e-9);
        let rot = Alignment {
            rotation_deg: 90.0,
            ..a.clone()
        };
        let p = rot.camera_to_projector((100, 50), 110.0, 50.0, [0.0, 0.0]);
        assert!(
            (p[0] - 53.0).abs() < 1e-9 && (p[1] - 28.0).abs() < 1e-9,
            "{p:?}"
        );
        let barrel = Alignment {
            k1: -0.1,
            ..a.clone()
        };
        let corner = barrel.camera_to_projector((100, 50), 200.0, 100.0, [0.0, 0.0]);
        // At the corner |d| = 1: the offset from the centre shrinks by 10 %.
        assert!((corner[0] - (53.0 + 50.0 * 0.9)).abs() < 1e-9, "{corner:?}");
        assert!(Alignment { k1: 1.0, ..a }.validate().is_err());
    }

    #[test]
    fn a_moved_camera_sees_the_content_moved_by_whole_pixels() {
        let img = Plane::from_fn(16, 8, |x, y| (1 + x + 100 * y) as f32);
        for (a, aligned) in [
            (Alignment::default(), true),
            (
                Alignment {
                    shift_px: [1.0, -2.0],
                    ..Alignment::default()
                },
                false,
            ),
        ] {
            let base = a.camera_view(&img, [0.0, 0.0]);
            let moved = a.camera_view_moved(&img, [0.0, 0.0], [3.0, 0.0]);
            for y in 0..8 {
                for x in 3..16 {
                    assert_eq!(moved.get(x, y), base.get(x - 3, y), "({x}, {y})");
                }
                // Uncovered: beyond the projector's edge.
                if aligned {
                    assert!((0..3).all(|x| moved.get(x, y) == 0.0), "row {y}");
                }
            }
        }
    }
}
