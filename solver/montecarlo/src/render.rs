//! Captures of layered scenes rendered with arbitrary depth PSFs: the paper's
//! image formation, Eq. 18 (`S = ((l * h) ∘ R) * h`: the pattern blurred on its
//! way to the layer, modulating its radiance, blurred on its way back) summed
//! over layers (Eq. 19), written apart from the solver's forward model.
//!
//! The scene is larger than the field of view: the radiance slices cover the
//! camera's `W × H` pixels plus a margin of `2r` on every side (`r` the largest
//! kernel radius), and the checker pattern continues analytically over the
//! margin. Both convolutions are circular on that padded domain; wrap-around
//! reaches at most `2r` into it, so the `W × H` centre that is returned is the
//! exact linear convolution of the extended scene: what a camera sees of a
//! painting that goes on beyond its frame (the solver must model the border,
//! it is not handed the margin). Pattern coordinates are the solver's: pixel
//! `(x, y)` of the returned frame is projector pixel `(x, y)`.

use std::sync::Arc;

use lamina_solver::pattern::CheckerPattern;
use lamina_solver::plane::Plane;
use rayon::prelude::*;
use rustfft::num_complex::Complex64;
use rustfft::{Fft, FftPlanner};

use crate::kernel::PixelKernel;

/// A 2-D complex FFT of a fixed `width × height` grid (row-major).
#[derive(Clone)]
pub struct Fft2 {
    width: usize,
    height: usize,
    rows: [Arc<dyn Fft<f64>>; 2],
    columns: [Arc<dyn Fft<f64>>; 2],
}

impl std::fmt::Debug for Fft2 {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Fft2({}x{})", self.width, self.height)
    }
}

impl Fft2 {
    /// Plans for a `width × height` grid.
    pub fn new(width: usize, height: usize) -> Self {
        let mut planner = FftPlanner::new();
        Self {
            width,
            height,
            rows: [
                planner.plan_fft_forward(width),
                planner.plan_fft_inverse(width),
            ],
            columns: [
                planner.plan_fft_forward(height),
                planner.plan_fft_inverse(height),
            ],
        }
    }

    /// In-place transform; the inverse is scaled by `1/(W·H)`.
    pub fn transform(&self, data: &mut [Complex64], inverse: bool) {
        let k = inverse as usize;
        assert_eq!(data.len(), self.width * self.height);
        self.rows[k].process(data);
        let mut t = vec![Complex64::default(); data.len()];
        for y in 0..self.height {
            for x in 0..self.width {
                t[x * self.height + y] = data[y * self.width + x];
            }
        }
        self.columns[k].process(&mut t);
        let scale = if inverse {
            1.0 / (self.width * self.height) as f64
        } else {
            1.0
        };
        for y in 0..self.height {
            for x in 0..self.width {
                data[y * self.width + x] = t[x * self.height + y] * scale;
            }
        }
    }
}

/// One layer: its PSF and its radiance on the padded domain.
#[derive(Clone, Debug)]
pub struct SceneLayer {
    /// The layer's depth PSF.
    pub kernel: PixelKernel,
    /// Radiance on the padded domain `(W + 2m) × (H + 2m)`, `m` = [`LayeredScene::margin`].
    pub radiance: Plane,
}

/// A layered scene with its FFT plan and kernel spectra.
#[derive(Clone, Debug)]
pub struct LayeredScene {
    width: usize,
    height: usize,
    margin: usize,
    fft: Fft2,
    layers: Vec<SceneLayer>,
    spectra: Vec<Vec<Complex64>>,
}

impl LayeredScene {
    /// The margin a scene with kernels of radius up to `radius` needs: `2r`.
    pub fn margin_for(radius: usize) -> usize {
        2 * radius
    }

    /// A `width × height` view of `layers`, whose radiance planes must cover
    /// the padded domain (`width + 2m` by `height + 2m`, `m` =
    /// [`Self::margin_for`] the largest kernel radius).
    pub fn new(width: usize, height: usize, layers: Vec<SceneLayer>) -> Result<Self, String> {
        let radius = layers
            .iter()
            .map(|l| l.kernel.radius)
            .max()
            .ok_or("a scene needs a layer")?;
        let margin = Self::margin_for(radius);
        let (gw, gh) = (width + 2 * margin, height + 2 * margin);
        for (i, l) in layers.iter().enumerate() {
            if l.radiance.width != gw || l.radiance.height != gh {
                return Err(format!(
                    "layer {i}: radiance {}x{} for a padded domain {gw}x{gh}",
                    l.radiance.width, l.radiance.height
                ));
            }
        }
        let fft = Fft2::new(gw, gh);
        let spectra = layers
            .iter()
            .map(|l| {
                let mut grid = vec![Complex64::default(); gw * gh];
                let r = l.kernel.radius as i64;
                for dy in -r..=r {
                    for dx in -r..=r {
                        let gx = dx.rem_euclid(gw as i64) as usize;
                        let gy = dy.rem_euclid(gh as i64) as usize;
                        grid[gy * gw + gx].re += l.kernel.at(dx, dy);
                    }
                }
                fft.transform(&mut grid, false);
                grid
            })
            .collect();
        Ok(Self {
            width,
            height,
            margin,
            fft,
            layers,
            spectra,
        })
    }

    /// The margin `m` of the padded domain.
    pub fn margin(&self) -> usize {
        self.margin
    }

    /// The true radiance of layer `i` in the field of view (`W × H`).
    pub fn truth(&self, i: usize) -> Plane {
        self.layers[i]
            .radiance
            .crop(self.margin, self.margin, self.width, self.height)
    }

    /// Eq. 19 under `pattern`: the `W × H` frame.
    pub fn render(&self, pattern: &CheckerPattern) -> Plane {
        let (gw, gh) = (self.width + 2 * self.margin, self.height + 2 * self.margin);
        let m = self.margin as i64;
        let mut light: Vec<Complex64> = (0..gw * gh)
            .map(|k| {
                let (x, y) = ((k % gw) as i64 - m, (k / gw) as i64 - m);
                Complex64::new(pattern.value(x, y) as f64, 0.0)
            })
            .collect();
        self.fft.transform(&mut light, false);
        let mut total = vec![Complex64::default(); gw * gh];
        for (layer, spectrum) in self.layers.iter().zip(&self.spectra) {
            // (l * h) ∘ R, then * h.
            let mut lit: Vec<Complex64> = light.iter().zip(spectrum).map(|(a, b)| a * b).collect();
            self.fft.transform(&mut lit, true);
            for (v, &r) in lit.iter_mut().zip(&layer.radiance.data) {
                *v = Complex64::new(v.re * r as f64, 0.0);
            }
            self.fft.transform(&mut lit, false);
            for ((t, v), h) in total.iter_mut().zip(&lit).zip(spectrum) {
                *t += v * h;
            }
        }
        self.fft.transform(&mut total, true);
        let m = self.margin;
        Plane::from_fn(self.width, self.height, |x, y| {
            total[(y + m) * gw + x + m].re as f32
        })
    }

    /// Every pattern of `plan`, in order.
    pub fn render_capture(&self, plan: &[CheckerPattern]) -> Vec<Plane> {
        plan.par_iter().map(|p| self.render(p)).collect()
    }
}
