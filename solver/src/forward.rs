//! The image-formation model of the paper, Eq. 18 and Eq. 19.
//!
//! A layer at optical depth `T` with radiance slice `R_T` seen under the checker
//! pattern `l_p^φ` appears as (Eq. 18)
//!
//! `S_{T,p}^φ = ((l_p^φ * h_T) ∘ R_T) * h_T`:
//!
//! the pattern is blurred on its way in, modulates the slice, and the product is
//! blurred on its way out. The frame is the sum over layers (Eq. 19),
//! `L_p^φ = Σ_T S_{T,p}^φ`.
//!
//! Conventions: the domain is the projector grid `W × H`. With kernel radius `r`,
//! the pattern is generated analytically (not mirrored) over the domain padded by
//! `2r`, so `l * h` is exact on the domain padded by `r`; there it multiplies the
//! slice mirror-padded by `r` ([`Plane::mirror_pad`]), and the second convolution
//! is exact on the domain, which is what is kept. The FFT grid is
//! `fast_len(W + 4r) × fast_len(H + 4r)`, large enough that circular wrap-around
//! never reaches a kept sample.

use std::sync::Arc;

use rayon::prelude::*;

use crate::error::{Result, SolverError};
use crate::fft::{Fft2d, Spectrum, fast_len};
use crate::pattern::CheckerPattern;
use crate::plane::Plane;
use crate::psf::{Kernel, Medium, depth_psf};

/// One layer of a scene: its optical depth and its radiance slice `R_T`.
#[derive(Clone, Debug)]
pub struct Layer {
    /// Optical depth `T` (> 1).
    pub depth_t: f64,
    /// Radiance slice on the projector grid.
    pub radiance: Plane,
}

/// A layered translucent scene.
#[derive(Clone, Debug)]
pub struct Scene {
    /// The scattering medium (sets the PSFs).
    pub medium: Medium,
    /// The layers, top first by convention (any order works).
    pub layers: Vec<Layer>,
}

impl Scene {
    /// Fails unless there is at least one layer, all slices have the same
    /// non-empty size and the medium is valid.
    pub fn validate(&self) -> Result<(usize, usize)> {
        self.medium.validate()?;
        let first = self
            .layers
            .first()
            .ok_or_else(|| SolverError::NotEnoughData("a scene needs at least one layer".into()))?;
        let (w, h) = (first.radiance.width, first.radiance.height);
        if w == 0 || h == 0 {
            return Err(SolverError::InvalidParameter(format!(
                "empty radiance slice {w}x{h}"
            )));
        }
        for (i, l) in self.layers.iter().enumerate() {
            first
                .radiance
                .check_same_size(&l.radiance, &format!("radiance of layer {i}"))?;
            if l.radiance.data.len() != w * h {
                return Err(SolverError::SizeMismatch(format!(
                    "layer {i}: {} samples for {w}x{h}",
                    l.radiance.data.len()
                )));
            }
            if l.depth_t.is_nan() || l.depth_t <= 1.0 {
                return Err(SolverError::DepthTooShallow(l.depth_t));
            }
        }
        Ok((w, h))
    }
}

/// Eq. 18/19 by FFT, with the kernel spectra and padded slices precomputed.
#[derive(Clone, Debug)]
pub struct ForwardModel {
    width: usize,
    height: usize,
    radius: usize,
    fft: Fft2d,
    kernels: Vec<Arc<Kernel>>,
    kernel_spectra: Vec<Spectrum>,
    /// Slices mirror-padded by `r`: `(W + 2r) × (H + 2r)`.
    padded: Vec<Plane>,
}

impl ForwardModel {
    /// Plan the FFTs and precompute kernel spectra and padded slices.
    pub fn new(scene: &Scene) -> Result<Self> {
        let (width, height) = scene.validate()?;
        let radius = scene.medium.psf_radius_px;
        let fft = Fft2d::new(fast_len(width + 4 * radius), fast_len(height + 4 * radius));
        let kernels = scene
            .layers
            .iter()
            .map(|l| depth_psf(l.depth_t, &scene.medium))
            .collect::<Result<Vec<_>>>()?;
        let kernel_spectra = kernels.iter().map(|k| fft.kernel_spectrum(k)).collect();
        let padded = scene
            .layers
            .iter()
            .map(|l| l.radiance.mirror_pad(radius))
            .collect();
        Ok(Self {
            width,
            height,
            radius,
            fft,
            kernels,
            kernel_spectra,
            padded,
        })
    }

    /// Domain width.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Domain height.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Kernel radius `r` (the medium's `psf_radius_px`).
    pub fn radius(&self) -> usize {
        self.radius
    }

    /// Number of layers.
    pub fn layer_count(&self) -> usize {
        self.padded.len()
    }

    /// The sampled PSF of each layer.
    pub fn kernels(&self) -> &[Arc<Kernel>] {
        &self.kernels
    }

    /// Eq. 19: the frame seen under `pattern`.
    pub fn render(&self, pattern: &CheckerPattern) -> Plane {
        let layers: Vec<usize> = (0..self.layer_count()).collect();
        self.render_layers(&self.pattern_grid(pattern), &layers)
    }

    /// Eq. 18: the appearance of one layer under `pattern` (panics on a bad index).
    pub fn render_layer(&self, layer: usize, pattern: &CheckerPattern) -> Plane {
        assert!(layer < self.layer_count(), "layer {layer} out of range");
        self.render_layers(&self.pattern_grid(pattern), &[layer])
    }

    /// Eq. 19 under uniform illumination `l ≡ level` (a normal photograph, or the
    /// flat field with `level = 1`).
    pub fn render_uniform(&self, level: f32) -> Plane {
        let layers: Vec<usize> = (0..self.layer_count()).collect();
        let (p4w, p4h) = self.pad4();
        let mut grid = self.fft.grid_zeros();
        for row in grid.chunks_exact_mut(self.fft.width()).take(p4h) {
            row[..p4w].fill(level);
        }
        self.render_layers(&grid, &layers)
    }

    /// Eq. 19 under an arbitrary illumination image on the projector grid
    /// (`W × H`, values usually in `[0, 1]`): a raster pattern. Outside the
    /// grid the illumination is dark (a projector lights nothing beyond its
    /// pixels), so within `2r` of the border this differs from [`render`]
    /// of the same checker, whose pattern continues analytically.
    ///
    /// [`render`]: Self::render
    pub fn render_illumination(&self, illumination: &Plane) -> Result<Plane> {
        if illumination.width != self.width
            || illumination.height != self.height
            || illumination.data.len() != self.width * self.height
        {
            return Err(SolverError::SizeMismatch(format!(
                "illumination {}x{} for a {}x{} projector grid",
                illumination.width, illumination.height, self.width, self.height
            )));
        }
        let layers: Vec<usize> = (0..self.layer_count()).collect();
        let gw = self.fft.width();
        let off = 2 * self.radius;
        let mut grid = self.fft.grid_zeros();
        for y in 0..self.height {
            let src = &illumination.data[y * self.width..(y + 1) * self.width];
            grid[(y + off) * gw + off..(y + off) * gw + off + self.width].copy_from_slice(src);
        }
        Ok(self.render_layers(&grid, &layers))
    }

    /// Size of the domain padded by `2r`.
    fn pad4(&self) -> (usize, usize) {
        (self.width + 4 * self.radius, self.height + 4 * self.radius)
    }

    /// The pattern over the domain padded by `2r`, at the top-left of the FFT grid.
    fn pattern_grid(&self, pattern: &CheckerPattern) -> Vec<f32> {
        let (p4w, p4h) = self.pad4();
        let off = -2 * self.radius as i64;
        let gw = self.fft.width();
        let mut grid = self.fft.grid_zeros();
        for (y, row) in grid.chunks_exact_mut(gw).take(p4h).enumerate() {
            for (x, v) in row[..p4w].iter_mut().enumerate() {
                *v = pattern.value(off + x as i64, off + y as i64);
            }
        }
        grid
    }

    /// Σ over `layers` of Eq. 18 for an illumination grid (domain padded by `2r`
    /// at the grid's top-left).
    fn render_layers(&self, illumination: &[f32], layers: &[usize]) -> Plane {
        let fft = &self.fft;
        let gw = fft.width();
        let r = self.radius;
        let (pw, ph) = (self.width + 2 * r, self.height + 2 * r);
        let mut illum_spec = fft.spectrum_zeros();
        fft.forward(illumination, &mut illum_spec);
        // Per layer: (l * h) on the padded-by-r domain, times the padded slice, and
        // its spectrum times the kernel spectrum (summed over layers).
        let per_layer: Vec<Spectrum> = layers
            .par_iter()
            .map(|&i| {
                let mut s = illum_spec.clone();
                s.mul_assign(&self.kernel_spectra[i]);
                let mut lh = fft.grid_zeros();
                fft.inverse(&mut s, &mut lh);
                let mut q = fft.grid_zeros();
                let rp = &self.padded[i];
                for y in 0..ph {
                    let src = &lh[(y + r) * gw + r..(y + r) * gw + r + pw];
                    let rad = &rp.data[y * pw..(y + 1) * pw];
                    let dst = &mut q[(y + r) * gw + r..(y + r) * gw + r + pw];
                    for ((d, &a), &b) in dst.iter_mut().zip(src).zip(rad) {
                        *d = a * b;
                    }
                }
                let mut qs = fft.spectrum_zeros();
                fft.forward(&q, &mut qs);
                qs.mul_assign(&self.kernel_spectra[i]);
                qs
            })
            .collect();
        let mut acc = fft.spectrum_zeros();
        for s in &per_layer {
            acc.data.iter_mut().zip(&s.data).for_each(|(a, &b)| *a += b);
        }
        let mut out = fft.grid_zeros();
        fft.inverse(&mut acc, &mut out);
        let off = 2 * r;
        Plane::from_fn(self.width, self.height, |x, y| {
            out[(y + off) * gw + x + off]
        })
    }
}

/// Reference: the same Eq. 18/19 by direct spatial convolution (slow, for tests
/// and small cases).
pub fn render_direct(scene: &Scene, pattern: &CheckerPattern) -> Result<Plane> {
    let (w, h) = scene.validate()?;
    let r = scene.medium.psf_radius_px;
    let ri = r as i64;
    let (pw, ph) = (w + 2 * r, h + 2 * r);
    let mut out = vec![0.0f64; w * h];
    for layer in &scene.layers {
        let k = depth_psf(layer.depth_t, &scene.medium)?;
        let rp = layer.radiance.mirror_pad(r);
        // q(x, y) on the padded-by-r domain, coordinates x - r.
        let mut q = vec![0.0f64; pw * ph];
        for y in 0..ph {
            for x in 0..pw {
                let (cx, cy) = (x as i64 - ri, y as i64 - ri);
                let mut lh = 0.0;
                for dy in -ri..=ri {
                    for dx in -ri..=ri {
                        lh += k.at(dx, dy) * pattern.value(cx - dx, cy - dy) as f64;
                    }
                }
                q[y * pw + x] = lh * rp.get(x, y) as f64;
            }
        }
        for y in 0..h {
            for x in 0..w {
                let mut s = 0.0;
                for dy in -ri..=ri {
                    for dx in -ri..=ri {
                        let qx = (x as i64 + ri - dx) as usize;
                        let qy = (y as i64 + ri - dy) as usize;
                        s += k.at(dx, dy) * q[qy * pw + qx];
                    }
                }
                out[y * w + x] += s;
            }
        }
    }
    Plane::from_vec(w, h, out.into_iter().map(|v| v as f32).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn texture(w: usize, h: usize, seed: u32) -> Plane {
        let s = seed as f32;
        Plane::from_fn(w, h, |x, y| {
            let (x, y) = (x as f32, y as f32);
            0.5 + 0.3 * (0.31 * x + 0.17 * y + s).sin() * (0.23 * y - 0.11 * x + 2.0 * s).cos()
                + 0.1 * ((x * 1.7 + y * 0.3 + s * 5.0).sin())
        })
    }

    fn scene(w: usize, h: usize, radius: usize) -> Scene {
        let mut medium = Medium::new(0.9, 2.0);
        medium.psf_radius_px = radius;
        Scene {
            medium,
            layers: vec![
                Layer {
                    depth_t: 2.0,
                    radiance: texture(w, h, 1),
                },
                Layer {
                    depth_t: 6.0,
                    radiance: texture(w, h, 2),
                },
            ],
        }
    }

    fn max_abs_diff(a: &Plane, b: &Plane) -> f32 {
        a.data
            .iter()
            .zip(&b.data)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max)
    }

    #[test]
    fn fft_model_equals_direct_convolution() {
        let sc = scene(40, 30, 6);
        let model = ForwardModel::new(&sc).unwrap();
        for pattern in [
            CheckerPattern {
                pitch_px: 3,
                shift_px: [0, 0],
            },
            CheckerPattern {
                pitch_px: 7,
                shift_px: [2, 5],
            },
        ] {
            let fast = model.render(&pattern);
            let slow = render_direct(&sc, &pattern).unwrap();
            let err = max_abs_diff(&fast, &slow) / slow.max();
            assert!(err < 1e-4, "relative max error {err}");
            // The layers sum to the frame.
            let mut sum = model.render_layer(0, &pattern);
            sum.add_scaled(&model.render_layer(1, &pattern), 1.0);
            assert!(max_abs_diff(&sum, &fast) / slow.max() < 1e-5);
        }
    }

    #[test]
    fn linear_in_the_radiance() {
        let sc = scene(32, 24, 5);
        let pattern = CheckerPattern {
            pitch_px: 4,
            shift_px: [1, 1],
        };
        let mut sc2 = sc.clone();
        for l in &mut sc2.layers {
            l.radiance.scale(2.5);
        }
        let mut sc3 = sc.clone();
        for (l, l2) in sc3.layers.iter_mut().zip(&sc2.layers) {
            l.radiance.add_scaled(&l2.radiance, 1.0);
        }
        let a = ForwardModel::new(&sc).unwrap().render(&pattern);
        let b = ForwardModel::new(&sc2).unwrap().render(&pattern);
        let c = ForwardModel::new(&sc3).unwrap().render(&pattern);
        let mut ab = a.clone();
        ab.add_scaled(&b, 1.0);
        assert!(max_abs_diff(&ab, &c) / c.max() < 1e-5);
        let mut a25 = a.clone();
        a25.scale(2.5);
        assert!(max_abs_diff(&a25, &b) / b.max() < 1e-5);
    }

    #[test]
    fn white_light_on_a_unit_layer_is_one() {
        let mut medium = Medium::new(0.9, 4.0);
        medium.psf_radius_px = 8;
        let sc = Scene {
            medium,
            layers: vec![Layer {
                depth_t: 5.0,
                radiance: Plane::filled(30, 20, 1.0),
            }],
        };
        let model = ForwardModel::new(&sc).unwrap();
        let white = model.render_uniform(1.0);
        assert!(
            white.data.iter().all(|&v| (v - 1.0).abs() < 1e-5),
            "{}",
            white.min()
        );
        let half = model.render_uniform(0.5);
        assert!(half.data.iter().all(|&v| (v - 0.5).abs() < 1e-5));
        // A huge-pitch pattern that is white over the whole padded domain.
        let p = CheckerPattern {
            pitch_px: 1000,
            shift_px: [-100, -100],
        };
        let w2 = model.render(&p);
        assert!(max_abs_diff(&w2, &white) < 1e-5);
    }

    #[test]
    fn shifted_pattern_shifts_the_output_on_a_uniform_layer() {
        let mut medium = Medium::new(0.9, 2.0);
        medium.psf_radius_px = 6;
        let sc = Scene {
            medium,
            layers: vec![Layer {
                depth_t: 3.0,
                radiance: Plane::filled(36, 28, 0.7),
            }],
        };
        let model = ForwardModel::new(&sc).unwrap();
        let a = model.render(&CheckerPattern {
            pitch_px: 5,
            shift_px: [0, 0],
        });
        let b = model.render(&CheckerPattern {
            pitch_px: 5,
            shift_px: [3, 2],
        });
        for y in 0..26 {
            for x in 0..33 {
                assert!(
                    (b.get(x + 3, y + 2) - a.get(x, y)).abs() < 1e-5,
                    "at {x},{y}"
                );
            }
        }
    }

    #[test]
    fn illumination_raster_matches_the_checker_away_from_the_border() {
        let sc = scene(40, 30, 3);
        let model = ForwardModel::new(&sc).unwrap();
        let pattern = CheckerPattern {
            pitch_px: 4,
            shift_px: [1, 2],
        };
        let raster = crate::pattern::render(&pattern, 0, 0, 40, 30);
        let a = model.render(&pattern);
        let b = model.render_illumination(&raster).unwrap();
        // Exact where the pattern within 2r is the same (the interior).
        for y in 6..24 {
            for x in 6..34 {
                assert!(
                    (a.get(x, y) - b.get(x, y)).abs() < 1e-5 * a.max(),
                    "at {x},{y}"
                );
            }
        }
        // Darker at the border: no light from beyond the projector.
        assert!(b.get(0, 0) < a.get(0, 0));
        assert!(model.render_illumination(&Plane::zeros(39, 30)).is_err());
    }

    #[test]
    fn scene_validation() {
        let mut sc = scene(10, 8, 3);
        sc.layers[1].radiance = Plane::zeros(9, 8);
        assert!(ForwardModel::new(&sc).is_err());
        let mut sc = scene(10, 8, 3);
        sc.layers.clear();
        assert!(ForwardModel::new(&sc).is_err());
        let mut sc = scene(10, 8, 3);
        sc.layers[0].depth_t = 1.0;
        assert!(ForwardModel::new(&sc).is_err());
    }
}
