//! A second, deliberately different Monte Carlo of the same slab, to
//! cross-check [`crate::transport`] (issue 22 asks for two implementations).
//!
//! What differs from the main code, so that a mistake in one is unlikely to be
//! repeated in the other:
//! - the Henyey–Greenstein deflection is drawn from a table of its CDF built by
//!   numerical quadrature of the phase function `p(μ) = ½(1 − g²)(1 + g² − 2gμ)^{−3/2}`
//!   (not from the closed-form inverse);
//! - the new direction is built in an explicit orthonormal frame around the old
//!   one (not the spherical-angle update);
//! - absorption is analog: free paths use the extinction `μs + μa` and a photon
//!   ends at a collision with probability `μa/(μs + μa)` (no weights).
//!
//! It is slower and only tallies totals and the second moment.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::transport::SlabMedium;

/// Totals of a reference run, per launched photon.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ReferenceTally {
    /// Photons launched.
    pub photons: u64,
    /// Fraction reaching the plane.
    pub transmitted: f64,
    /// Fraction leaving through the top.
    pub reflected: f64,
    /// Mean `r²` [px²] of the photons reaching the plane.
    pub mean_r2: f64,
    /// Standard error of `mean_r2`.
    pub mean_r2_stderr: f64,
}

/// Inverse CDF of `μ = cos θ` tabulated on a uniform grid of probabilities.
struct TabulatedPhase {
    /// `μ` at probabilities `k / (len − 1)`.
    mu_at: Vec<f64>,
}

impl TabulatedPhase {
    fn new(g: f64) -> Self {
        // CDF on a fine μ grid (trapezoid rule), denser where the peak is.
        const CELLS: usize = 200_000;
        let pdf = |mu: f64| 0.5 * (1.0 - g * g) / (1.0 + g * g - 2.0 * g * mu).powf(1.5);
        // Map u ∈ [0, 1] to μ with a grid that crowds towards the forward peak.
        let mu_of = |u: f64| {
            if g >= 0.0 {
                1.0 - 2.0 * (1.0 - u).powi(3)
            } else {
                -1.0 + 2.0 * u.powi(3)
            }
        };
        let mut mus = Vec::with_capacity(CELLS + 1);
        let mut cdf = Vec::with_capacity(CELLS + 1);
        let mut acc = 0.0;
        let mut prev = (mu_of(0.0), pdf(mu_of(0.0)));
        mus.push(prev.0);
        cdf.push(0.0);
        for k in 1..=CELLS {
            let mu = mu_of(k as f64 / CELLS as f64);
            let p = pdf(mu);
            acc += 0.5 * (p + prev.1) * (mu - prev.0);
            mus.push(mu);
            cdf.push(acc);
            prev = (mu, p);
        }
        // Invert on a uniform probability grid.
        const LEVELS: usize = 65_536;
        let mut mu_at = Vec::with_capacity(LEVELS + 1);
        let mut j = 0;
        for k in 0..=LEVELS {
            let target = acc * k as f64 / LEVELS as f64;
            while j + 1 < cdf.len() - 1 && cdf[j + 1] < target {
                j += 1;
            }
            let (c0, c1) = (cdf[j], cdf[j + 1]);
            let f = if c1 > c0 {
                (target - c0) / (c1 - c0)
            } else {
                0.0
            };
            mu_at.push((mus[j] + f * (mus[j + 1] - mus[j])).clamp(-1.0, 1.0));
        }
        Self { mu_at }
    }

    fn sample(&self, xi: f64) -> f64 {
        let x = xi * (self.mu_at.len() - 1) as f64;
        let k = (x as usize).min(self.mu_at.len() - 2);
        let f = x - k as f64;
        self.mu_at[k] + f * (self.mu_at[k + 1] - self.mu_at[k])
    }
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn normalised(a: [f64; 3]) -> [f64; 3] {
    let n = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
    [a[0] / n, a[1] / n, a[2] / n]
}

/// Trace `photons` photons through the slab of optical depth `depth_t`.
pub fn reference_slab(
    medium: &SlabMedium,
    depth_t: f64,
    photons: u64,
    seed: u64,
) -> ReferenceTally {
    let phase = TabulatedPhase::new(medium.g);
    let thickness = medium.thickness_px(depth_t);
    let mu_t = medium.mu_s + medium.mu_a;
    let albedo = medium.mu_s / mu_t;
    const BATCH: u64 = 4096;
    let batches = photons.div_ceil(BATCH);
    // Per batch: transmitted, reflected, Σ r², Σ r⁴.
    let sums: Vec<[f64; 4]> = (0..batches)
        .into_par_iter()
        .map(|b| {
            let n = BATCH.min(photons - b * BATCH);
            // A different seeding from the main code: one generator per batch
            // from a mixed seed.
            let mut rng =
                ChaCha8Rng::seed_from_u64(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (b + 1));
            let mut s = [0.0f64; 4];
            for _ in 0..n {
                let mut pos = [0.0f64; 3];
                let mut d = [0.0f64, 0.0, 1.0];
                loop {
                    let step = -(1.0 - rng.random::<f64>()).ln() / mu_t;
                    let z_next = pos[2] + step * d[2];
                    if z_next >= thickness {
                        let t = (thickness - pos[2]) / d[2];
                        let (x, y) = (pos[0] + t * d[0], pos[1] + t * d[1]);
                        let r2 = x * x + y * y;
                        s[0] += 1.0;
                        s[2] += r2;
                        s[3] += r2 * r2;
                        break;
                    }
                    if z_next <= 0.0 {
                        s[1] += 1.0;
                        break;
                    }
                    for k in 0..3 {
                        pos[k] += step * d[k];
                    }
                    if rng.random::<f64>() >= albedo {
                        break; // absorbed
                    }
                    let mu = phase.sample(rng.random::<f64>());
                    let phi = std::f64::consts::TAU * rng.random::<f64>();
                    // An orthonormal frame (e1, e2, d).
                    let helper = if d[0].abs() < 0.6 {
                        [1.0, 0.0, 0.0]
                    } else {
                        [0.0, 1.0, 0.0]
                    };
                    let e1 = normalised(cross(d, helper));
                    let e2 = cross(d, e1);
                    let sin = (1.0 - mu * mu).max(0.0).sqrt();
                    let (c, sn) = (phi.cos(), phi.sin());
                    d = normalised([
                        mu * d[0] + sin * (c * e1[0] + sn * e2[0]),
                        mu * d[1] + sin * (c * e1[1] + sn * e2[1]),
                        mu * d[2] + sin * (c * e1[2] + sn * e2[2]),
                    ]);
                }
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
    let hits = s[0].max(1.0);
    let mean_r2 = s[2] / hits;
    let var = (s[3] / hits - mean_r2 * mean_r2).max(0.0);
    ReferenceTally {
        photons,
        transmitted: s[0] / n,
        reflected: s[1] / n,
        mean_r2,
        mean_r2_stderr: (var / hits).sqrt(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tabulated_phase_has_the_hg_moments() {
        // ⟨μ⟩ = g and ⟨P₂(μ)⟩ = g² for Henyey–Greenstein.
        for g in [0.0, 0.5, 0.9] {
            let table = TabulatedPhase::new(g);
            let n = 200_000;
            let (mut m1, mut m2) = (0.0, 0.0);
            for k in 0..n {
                let mu = table.sample((k as f64 + 0.5) / n as f64);
                m1 += mu;
                m2 += 0.5 * (3.0 * mu * mu - 1.0);
            }
            let (m1, m2) = (m1 / n as f64, m2 / n as f64);
            assert!((m1 - g).abs() < 2e-3, "g {g}: <mu> {m1}");
            assert!((m2 - g * g).abs() < 3e-3, "g {g}: <P2> {m2}");
        }
    }
}
