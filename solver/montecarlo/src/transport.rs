//! Photon transport in a homogeneous slab by Monte Carlo: the physics that the
//! solver's Eq. 4–5 (the RTE series of Narasimhan & Nayar) approximates, written
//! independently of it.
//!
//! A pencil beam enters the slab at the origin of the top surface (`z = 0`),
//! travelling straight down (`+z`). Free paths are exponential with the
//! scattering coefficient `μs`; at each scattering event the direction turns by
//! the Henyey–Greenstein phase function of anisotropy `g` (sampled by its
//! closed-form inverse CDF) about a uniform azimuth. Absorption `μa` is applied
//! continuously as the weight `exp(−μa·s)` of every path segment `s`, so the
//! absorbed energy is tallied exactly. A photon is tallied once, where it first
//! reaches the plane at depth `z = T/μs` (the layer of optical depth `T`); a
//! photon that crosses `z = 0` upwards leaves the medium (index-matched, no
//! Fresnel reflection). Lengths are in pixels, coefficients in 1/px.
//!
//! The tally is a radial histogram of the energy reaching the plane around the
//! beam axis (the azimuthal average), with the exact second moment `Σ w r²` and
//! the unscattered (ballistic) part kept apart. Photons are traced in batches
//! on rayon, each batch with its own ChaCha8 stream of the seed, and the batches
//! are summed in order: a result depends only on the seed and photon count.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

/// Photons traced per batch (one ChaCha8 stream each).
pub const PHOTONS_PER_BATCH: u64 = 8192;
/// A weight below this plays Russian roulette (survives 1 in 10, weight × 10).
const ROULETTE_WEIGHT: f64 = 1e-4;
/// Safety stop per photon; its weight is counted as `truncated`.
const MAX_SCATTERINGS: u32 = 1_000_000;

/// Scattering medium of the slab.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SlabMedium {
    /// Scattering coefficient `μs` [1/px].
    pub mu_s: f64,
    /// Absorption coefficient `μa` [1/px].
    pub mu_a: f64,
    /// Henyey–Greenstein anisotropy `g` in (−1, 1).
    pub g: f64,
}

impl SlabMedium {
    /// The medium of issue 22: `g = 0.9`, `μs = 4/px`, `μa = 0.01/px`.
    pub const ISSUE_22: SlabMedium = SlabMedium {
        mu_s: 4.0,
        mu_a: 0.01,
        g: 0.9,
    };

    /// Fails unless `μs > 0`, `μa ≥ 0` and `|g| < 1`.
    pub fn validate(&self) -> Result<(), String> {
        if !(self.mu_s > 0.0 && self.mu_s.is_finite()) {
            return Err(format!("mu_s = {} must be positive", self.mu_s));
        }
        if !(self.mu_a >= 0.0 && self.mu_a.is_finite()) {
            return Err(format!("mu_a = {} must be non-negative", self.mu_a));
        }
        if !(self.g > -1.0 && self.g < 1.0) {
            return Err(format!("g = {} must be in (-1, 1)", self.g));
        }
        Ok(())
    }

    /// Geometric thickness `z = T/μs` [px] of the layer at optical depth `T`.
    pub fn thickness_px(&self, depth_t: f64) -> f64 {
        depth_t / self.mu_s
    }
}

/// What a slab run tallied; energies in photon weights (one photon = 1).
#[derive(Clone, Debug, PartialEq)]
pub struct SlabTally {
    /// Photons launched.
    pub photons: u64,
    /// Width of the radial bins [px].
    pub bin_width_px: f64,
    /// Energy reaching the plane in `[k·w, (k+1)·w)` from the axis, scattered
    /// photons only; radii up to `bins · w`.
    pub radial: Vec<f64>,
    /// Energy reaching the plane unscattered (at `r = 0`).
    pub unscattered: f64,
    /// Energy reaching the plane beyond the last bin.
    pub beyond: f64,
    /// `Σ w r²` over all energy reaching the plane (any radius).
    pub weighted_r2: f64,
    /// Energy leaving through the top surface.
    pub reflected: f64,
    /// Energy absorbed in the slab.
    pub absorbed: f64,
    /// Net weight created by Russian roulette (zero on average).
    pub roulette_net: f64,
    /// Weight of photons stopped by the scattering cap.
    pub truncated: f64,
    /// Scattering events traced.
    pub scatterings: u64,
}

impl SlabTally {
    fn empty(bins: usize, bin_width_px: f64) -> Self {
        Self {
            photons: 0,
            bin_width_px,
            radial: vec![0.0; bins],
            unscattered: 0.0,
            beyond: 0.0,
            weighted_r2: 0.0,
            reflected: 0.0,
            absorbed: 0.0,
            roulette_net: 0.0,
            truncated: 0.0,
            scatterings: 0,
        }
    }

    fn add(&mut self, other: &SlabTally) {
        self.photons += other.photons;
        for (a, b) in self.radial.iter_mut().zip(&other.radial) {
            *a += b;
        }
        self.unscattered += other.unscattered;
        self.beyond += other.beyond;
        self.weighted_r2 += other.weighted_r2;
        self.reflected += other.reflected;
        self.absorbed += other.absorbed;
        self.roulette_net += other.roulette_net;
        self.truncated += other.truncated;
        self.scatterings += other.scatterings;
    }

    /// All energy that reached the plane (any radius, scattered or not).
    pub fn transmitted(&self) -> f64 {
        self.radial.iter().sum::<f64>() + self.unscattered + self.beyond
    }

    /// `transmitted + reflected + absorbed + truncated − roulette_net` per
    /// photon: 1 when no energy is lost or made.
    pub fn energy_balance(&self) -> f64 {
        (self.transmitted() + self.reflected + self.absorbed + self.truncated - self.roulette_net)
            / self.photons.max(1) as f64
    }

    /// Mean `r²` [px²] of the energy reaching the plane.
    pub fn mean_r2(&self) -> f64 {
        self.weighted_r2 / self.transmitted().max(1e-300)
    }
}

/// A direction of travel (unit vector).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Direction {
    /// Components `(ux, uy, uz)`.
    pub u: [f64; 3],
}

/// `cos θ` of a Henyey–Greenstein deflection, by the inverse CDF.
pub fn sample_hg_cosine(g: f64, xi: f64) -> f64 {
    if g.abs() < 1e-6 {
        return 2.0 * xi - 1.0;
    }
    let s = (1.0 - g * g) / (1.0 - g + 2.0 * g * xi);
    ((1.0 + g * g - s * s) / (2.0 * g)).clamp(-1.0, 1.0)
}

/// Turn `dir` by polar angle `acos(cos_theta)` about azimuth `phi` (the
/// standard spherical update; near-vertical directions handled apart).
pub fn deflect(dir: Direction, cos_theta: f64, phi: f64) -> Direction {
    let [ux, uy, uz] = dir.u;
    let sin_theta = (1.0 - cos_theta * cos_theta).max(0.0).sqrt();
    let (sin_phi, cos_phi) = phi.sin_cos();
    let u = if uz.abs() > 0.99999 {
        [
            sin_theta * cos_phi,
            sin_theta * sin_phi,
            cos_theta * uz.signum(),
        ]
    } else {
        let t = (1.0 - uz * uz).sqrt();
        [
            sin_theta * (ux * uz * cos_phi - uy * sin_phi) / t + ux * cos_theta,
            sin_theta * (uy * uz * cos_phi + ux * sin_phi) / t + uy * cos_theta,
            -sin_theta * cos_phi * t + uz * cos_theta,
        ]
    };
    let n = (u[0] * u[0] + u[1] * u[1] + u[2] * u[2]).sqrt();
    Direction {
        u: [u[0] / n, u[1] / n, u[2] / n],
    }
}

/// One scattering: a new direction drawn from the phase function.
fn scatter(dir: Direction, g: f64, rng: &mut ChaCha8Rng) -> Direction {
    let cos_theta = sample_hg_cosine(g, rng.random::<f64>());
    let phi = std::f64::consts::TAU * rng.random::<f64>();
    deflect(dir, cos_theta, phi)
}

/// A free path with coefficient `mu` (exponential).
fn free_path(mu: f64, rng: &mut ChaCha8Rng) -> f64 {
    // 1 − ξ is in (0, 1]: the logarithm is finite.
    -(1.0 - rng.random::<f64>()).ln() / mu
}

/// The generator of batch `batch` of a run with `seed`.
fn batch_rng(seed: u64, batch: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(batch);
    rng
}

/// Options of a slab run.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SlabRun {
    /// Photons to launch.
    pub photons: u64,
    /// Radial bin width [px].
    pub bin_width_px: f64,
    /// Radius covered by the bins [px].
    pub max_radius_px: f64,
    /// Seed of the run.
    pub seed: u64,
}

impl Default for SlabRun {
    fn default() -> Self {
        Self {
            photons: 1_000_000,
            bin_width_px: 0.02,
            max_radius_px: 32.0,
            seed: 1,
        }
    }
}

/// Trace `run.photons` photons through the slab of optical depth `depth_t`.
pub fn simulate_slab(medium: &SlabMedium, depth_t: f64, run: &SlabRun) -> SlabTally {
    assert!(medium.validate().is_ok(), "{:?}", medium.validate());
    assert!(depth_t > 0.0, "optical depth {depth_t} must be positive");
    let bins = (run.max_radius_px / run.bin_width_px).ceil() as usize;
    let batches = run.photons.div_ceil(PHOTONS_PER_BATCH);
    let tallies: Vec<SlabTally> = (0..batches)
        .into_par_iter()
        .map(|b| {
            let n = PHOTONS_PER_BATCH.min(run.photons - b * PHOTONS_PER_BATCH);
            let mut tally = SlabTally::empty(bins, run.bin_width_px);
            let mut rng = batch_rng(run.seed, b);
            for _ in 0..n {
                trace_photon(medium, medium.thickness_px(depth_t), &mut rng, &mut tally);
            }
            tally.photons = n;
            tally
        })
        .collect();
    let mut total = SlabTally::empty(bins, run.bin_width_px);
    for t in &tallies {
        total.add(t);
    }
    total
}

/// One photon from the top surface to the plane at `thickness` (or out).
fn trace_photon(medium: &SlabMedium, thickness: f64, rng: &mut ChaCha8Rng, tally: &mut SlabTally) {
    let mut pos = [0.0f64; 3];
    let mut dir = Direction { u: [0.0, 0.0, 1.0] };
    let mut weight = 1.0f64;
    let mut scattered = false;
    for _ in 0..MAX_SCATTERINGS {
        let step = free_path(medium.mu_s, rng);
        let uz = dir.u[2];
        let z_next = pos[2] + step * uz;
        if z_next >= thickness && uz > 0.0 {
            // Reaches the plane first: tally where it crosses.
            let s = (thickness - pos[2]) / uz;
            let attenuation = (-medium.mu_a * s).exp();
            tally.absorbed += weight * (1.0 - attenuation);
            let w = weight * attenuation;
            let x = pos[0] + s * dir.u[0];
            let y = pos[1] + s * dir.u[1];
            let r2 = x * x + y * y;
            tally.weighted_r2 += w * r2;
            if !scattered {
                tally.unscattered += w;
            } else {
                let bin = (r2.sqrt() / tally.bin_width_px) as usize;
                match tally.radial.get_mut(bin) {
                    Some(b) => *b += w,
                    None => tally.beyond += w,
                }
            }
            return;
        }
        if z_next <= 0.0 && uz < 0.0 {
            let s = -pos[2] / uz;
            let attenuation = (-medium.mu_a * s).exp();
            tally.absorbed += weight * (1.0 - attenuation);
            tally.reflected += weight * attenuation;
            return;
        }
        let attenuation = (-medium.mu_a * step).exp();
        tally.absorbed += weight * (1.0 - attenuation);
        weight *= attenuation;
        for (p, u) in pos.iter_mut().zip(dir.u) {
            *p += step * u;
        }
        dir = scatter(dir, medium.g, rng);
        scattered = true;
        tally.scatterings += 1;
        if weight < ROULETTE_WEIGHT {
            if rng.random::<f64>() < 0.1 {
                tally.roulette_net += 9.0 * weight;
                weight *= 10.0;
            } else {
                tally.roulette_net -= weight;
                return;
            }
        }
    }
    tally.truncated += weight;
}

/// Moments of photons after a fixed path length in an unbounded medium.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PathMoments {
    /// Photons traced.
    pub photons: u64,
    /// Mean depth `⟨z⟩` [px].
    pub mean_z: f64,
    /// Standard error of `⟨z⟩`.
    pub mean_z_stderr: f64,
    /// Mean lateral `⟨x² + y²⟩` [px²].
    pub mean_rho2: f64,
    /// Standard error of `⟨x² + y²⟩`.
    pub mean_rho2_stderr: f64,
}

/// The same free paths and deflections as [`simulate_slab`], without
/// boundaries or absorption, each photon stopped after a path length of
/// `path_px`: its moments have a closed form ([`crate::analytic`]).
pub fn trace_fixed_path(mu_s: f64, g: f64, path_px: f64, photons: u64, seed: u64) -> PathMoments {
    let batches = photons.div_ceil(PHOTONS_PER_BATCH);
    let sums: Vec<[f64; 4]> = (0..batches)
        .into_par_iter()
        .map(|b| {
            let n = PHOTONS_PER_BATCH.min(photons - b * PHOTONS_PER_BATCH);
            let mut rng = batch_rng(seed, b);
            let mut s = [0.0f64; 4];
            for _ in 0..n {
                let mut pos = [0.0f64; 3];
                let mut dir = Direction { u: [0.0, 0.0, 1.0] };
                let mut left = path_px;
                loop {
                    let step = free_path(mu_s, &mut rng).min(left);
                    for (p, u) in pos.iter_mut().zip(dir.u) {
                        *p += step * u;
                    }
                    left -= step;
                    if left <= 0.0 {
                        break;
                    }
                    dir = scatter(dir, g, &mut rng);
                }
                let rho2 = pos[0] * pos[0] + pos[1] * pos[1];
                s[0] += pos[2];
                s[1] += pos[2] * pos[2];
                s[2] += rho2;
                s[3] += rho2 * rho2;
            }
            s
        })
        .collect();
    let mut s = [0.0f64; 4];
    for b in &sums {
        for (a, v) in s.iter_mut().zip(b) {
            *a += v;
        }
    }
    let n = photons as f64;
    let stderr = |sum: f64, sum2: f64| ((sum2 / n - (sum / n).powi(2)).max(0.0) / n).sqrt();
    PathMoments {
        photons,
        mean_z: s[0] / n,
        mean_z_stderr: stderr(s[0], s[1]),
        mean_rho2: s[2] / n,
        mean_rho2_stderr: stderr(s[2], s[3]),
    }
}
