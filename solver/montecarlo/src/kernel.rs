//! Depth PSFs from the Monte Carlo slab: the role of the paper's Eq. 5 (`h_d`,
//! the spread of light between the surface and a layer at depth `d`), filled
//! by the transport of [`crate::transport`] instead of the RTE series of Eq. 4.
//!
//! The kernel of the layer at optical depth `T` is the energy that first
//! reaches the plane `z = T/μs`, averaged around the beam axis (the radial
//! histogram), integrated over pixels of 1 px centred on integer offsets, on
//! the disc of radius `radius_px`, and normalised to unit sum. The pixel
//! integration spreads each radial bin's energy evenly over points of its ring
//! (at most 0.05 px apart); the unscattered energy goes to the centre pixel.

use crate::transport::{SlabMedium, SlabRun, SlabTally, simulate_slab};

/// A sampled, centred, square PSF of side `2·radius + 1`, row-major, unit
/// sum: the solver's container for a sampled PSF. Only the container is
/// shared; the values come from the transport here, never from `psf.rs`.
pub use lamina_solver::psf::Kernel as PixelKernel;

/// Shape measures of a pixel kernel, to compare PSFs.
pub trait KernelShape {
    /// `Σ (dx² + dy²) h / Σ h` [px²].
    fn second_moment_px2(&self) -> f64;
    /// Full width at half maximum [px] of the profile along the x axis
    /// through the centre (linear interpolation between samples).
    fn fwhm_px(&self) -> f64;
}

impl KernelShape for PixelKernel {
    fn second_moment_px2(&self) -> f64 {
        let r = self.radius as i64;
        let mut m = 0.0;
        for dy in -r..=r {
            for dx in -r..=r {
                m += (dx * dx + dy * dy) as f64 * self.at(dx, dy);
            }
        }
        m / self.sum()
    }

    fn fwhm_px(&self) -> f64 {
        let peak = self.at(0, 0);
        let half = 0.5 * peak;
        let r = self.radius as i64;
        for dx in 1..=r {
            let (a, b) = (self.at(dx - 1, 0), self.at(dx, 0));
            if b <= half {
                let x = (dx - 1) as f64 + (a - half) / (a - b);
                return 2.0 * x;
            }
        }
        2.0 * r as f64
    }
}

/// A depth PSF with the tally it came from.
#[derive(Clone, Debug)]
pub struct MonteCarloPsf {
    /// Optical depth `T` of the layer.
    pub depth_t: f64,
    /// The pixel kernel.
    pub kernel: PixelKernel,
    /// The tally.
    pub tally: SlabTally,
}

impl MonteCarloPsf {
    /// Full width at half maximum [px] of the continuous radial density
    /// (energy per unit area of the scattered light, the unscattered part left
    /// out), from the radial histogram smoothed over 5 bins.
    pub fn radial_fwhm_px(&self) -> f64 {
        let t = &self.tally;
        let w = t.bin_width_px;
        let density: Vec<f64> = t
            .radial
            .iter()
            .enumerate()
            .map(|(k, &e)| {
                let (r0, r1) = (k as f64 * w, (k + 1) as f64 * w);
                e / (std::f64::consts::PI * (r1 * r1 - r0 * r0))
            })
            .collect();
        let smoothed: Vec<f64> = (0..density.len())
            .map(|k| {
                let lo = k.saturating_sub(2);
                let hi = (k + 3).min(density.len());
                density[lo..hi].iter().sum::<f64>() / (hi - lo) as f64
            })
            .collect();
        let peak = smoothed.iter().take(10).cloned().fold(0.0, f64::max);
        let half = 0.5 * peak;
        for k in 1..smoothed.len() {
            if smoothed[k] <= half && smoothed[k - 1] > half {
                let (a, b) = (smoothed[k - 1], smoothed[k]);
                let r = (k as f64 - 0.5) * w + w * (a - half) / (a - b);
                return 2.0 * r;
            }
        }
        2.0 * smoothed.len() as f64 * w
    }
}

/// The pixel kernel of a tally on the disc of `radius_px`, unit sum.
pub fn kernel_from_tally(tally: &SlabTally, radius_px: usize) -> PixelKernel {
    let r = radius_px as i64;
    let side = (2 * r + 1) as usize;
    let mut values = vec![0.0f64; side * side];
    let mut deposit = |x: f64, y: f64, e: f64| {
        let (ix, iy) = (x.round() as i64, y.round() as i64);
        if ix.abs() <= r && iy.abs() <= r && ((ix * ix + iy * iy) as f64) <= (r * r) as f64 {
            values[((iy + r) as usize) * side + (ix + r) as usize] += e;
        }
    };
    deposit(0.0, 0.0, tally.unscattered);
    let w = tally.bin_width_px;
    for (k, &e) in tally.radial.iter().enumerate() {
        if e == 0.0 {
            continue;
        }
        let radius = (k as f64 + 0.5) * w;
        let points = ((std::f64::consts::TAU * radius / 0.05).ceil() as usize).max(16);
        let share = e / points as f64;
        // A per-bin offset of the first point avoids aligning every ring with
        // the pixel grid's axes.
        let offset = 0.5 + 0.37 * k as f64;
        for j in 0..points {
            let phi = std::f64::consts::TAU * (j as f64 + offset) / points as f64;
            deposit(radius * phi.cos(), radius * phi.sin(), share);
        }
    }
    let s: f64 = values.iter().sum();
    if s > 0.0 {
        values.iter_mut().for_each(|v| *v /= s);
    }
    PixelKernel {
        radius: radius_px,
        values,
    }
}

/// Simulate the slab of depth `depth_t` and build its pixel kernel.
pub fn monte_carlo_psf(
    medium: &SlabMedium,
    depth_t: f64,
    radius_px: usize,
    run: &SlabRun,
) -> MonteCarloPsf {
    let run = SlabRun {
        max_radius_px: run.max_radius_px.max(radius_px as f64 + 1.0),
        ..*run
    };
    let tally = simulate_slab(medium, depth_t, &run);
    MonteCarloPsf {
        depth_t,
        kernel: kernel_from_tally(&tally, radius_px),
        tally,
    }
}
