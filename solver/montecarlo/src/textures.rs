//! Natural-looking radiance slices for test scenes (issue 19: "photographs with
//! large smooth regions and strong low frequencies"), unlike the solver's
//! procedural set: 1/f ("pink") noise, piecewise-smooth images with soft
//! edges, and a large smooth disc over fine gravel. Each is deterministic in
//! its seed and mapped onto `[0.15, 1]` (as the solver's textures are).

use lamina_solver::plane::Plane;
use lamina_solver::textures::normalise;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use rustfft::num_complex::Complex64;

use crate::render::Fft2;

/// Range the slices are mapped onto.
const RANGE: (f32, f32) = (0.15, 1.0);

/// Gaussian noise with amplitude spectrum `|f|^−exponent` (exponent 1: the
/// 1/f statistics of natural images); the DC term is dropped.
pub fn pink_noise(width: usize, height: usize, exponent: f64, seed: u64) -> Plane {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let fft = Fft2::new(width, height);
    let mut spec: Vec<Complex64> = (0..width * height)
        .map(|k| {
            let (x, y) = (k % width, k / width);
            let fx = x.min(width - x) as f64 / width as f64;
            let fy = y.min(height - y) as f64 / height as f64;
            let f = (fx * fx + fy * fy).sqrt();
            let a: f64 = StandardNormal.sample(&mut rng);
            let b: f64 = StandardNormal.sample(&mut rng);
            if f == 0.0 {
                Complex64::default()
            } else {
                Complex64::new(a, b) * f.powf(-exponent)
            }
        })
        .collect();
    fft.transform(&mut spec, true);
    let raw = Plane::from_fn(width, height, |x, y| spec[y * width + x].re as f32);
    normalise(raw, RANGE.0, RANGE.1)
}

/// `0` inside, `1` outside, a smooth step of about `softness` px across the
/// boundary of signed distance `d`.
fn soft_step(d: f64, softness: f64) -> f64 {
    let t = (d / softness + 0.5).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// Soft-edged ellipses and half-planes of slowly varying tone over a smooth
/// gradient, painted in order (a cartoon of a painting's forms).
pub fn piecewise_smooth(width: usize, height: usize, seed: u64) -> Plane {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (w, h) = (width as f64, height as f64);
    let (gx, gy, g0) = (
        rng.random_range(-1.0..1.0) / w,
        rng.random_range(-1.0..1.0) / h,
        rng.random_range(0.3..0.7),
    );
    let mut img: Vec<f64> = (0..width * height)
        .map(|k| g0 + gx * (k % width) as f64 + gy * (k / width) as f64)
        .collect();
    let shapes = 14 + (width * height) / 4000;
    for s in 0..shapes {
        let (cx, cy) = (rng.random_range(0.0..w), rng.random_range(0.0..h));
        let tone = rng.random_range(0.0..1.0);
        let (tx, ty) = (
            rng.random_range(-0.5..0.5) / w,
            rng.random_range(-0.5..0.5) / h,
        );
        let softness = rng.random_range(1.0..4.0);
        if s % 5 == 4 {
            // A half-plane through (cx, cy).
            let angle: f64 = rng.random_range(0.0..std::f64::consts::TAU);
            let (nx, ny) = (angle.cos(), angle.sin());
            for (k, v) in img.iter_mut().enumerate() {
                let (x, y) = ((k % width) as f64 - cx, (k / width) as f64 - cy);
                let cover = 1.0 - soft_step(x * nx + y * ny, softness);
                let value = tone + tx * x + ty * y;
                *v = 0.6 * cover * value + (1.0 - 0.6 * cover) * *v;
            }
        } else {
            let (a, b) = (
                rng.random_range(0.05..0.3) * w,
                rng.random_range(0.05..0.3) * h,
            );
            let angle: f64 = rng.random_range(0.0..std::f64::consts::PI);
            let (c, sn) = (angle.cos(), angle.sin());
            for (k, v) in img.iter_mut().enumerate() {
                let (x, y) = ((k % width) as f64 - cx, (k / width) as f64 - cy);
                let (u, q) = ((x * c + y * sn) / a, (-x * sn + y * c) / b);
                let rho = (u * u + q * q).sqrt();
                // Approximate signed distance to the ellipse in px.
                let d = (rho - 1.0) * a.min(b);
                let cover = 1.0 - soft_step(d, softness);
                *v = cover * (tone + tx * x + ty * y) + (1.0 - cover) * *v;
            }
        }
    }
    let raw = Plane::from_vec(width, height, img.into_iter().map(|v| v as f32).collect())
        .expect("sizes match");
    normalise(raw, RANGE.0, RANGE.1)
}

/// A large, smooth, soft-edged disc (shaded by a gentle gradient) over fine
/// gravel: grains of 1–3 px with random tones.
pub fn disc_over_gravel(width: usize, height: usize, seed: u64) -> Plane {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let grains = pink_noise(width, height, 0.3, seed ^ 0x5eed);
    let (w, h) = (width as f64, height as f64);
    let (cx, cy) = (
        w * rng.random_range(0.3..0.7),
        h * rng.random_range(0.3..0.7),
    );
    let radius = 0.3 * w.min(h);
    let tone: f64 = rng.random_range(0.5..0.9);
    let raw = Plane::from_fn(width, height, |x, y| {
        let (dx, dy) = (x as f64 - cx, y as f64 - cy);
        let d = (dx * dx + dy * dy).sqrt() - radius;
        let cover = 1.0 - soft_step(d, 3.0);
        let disc = tone + 0.15 * (dx + dy) / radius;
        let gravel = 0.2 + 0.6 * grains.get(x, y) as f64;
        (cover * disc + (1.0 - cover) * gravel) as f32
    });
    normalise(raw, RANGE.0, RANGE.1)
}

/// Texture families for scene lists.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NaturalTexture {
    /// [`pink_noise`] with exponent 1.
    Pink,
    /// [`piecewise_smooth`].
    PiecewiseSmooth,
    /// [`disc_over_gravel`].
    DiscOverGravel,
}

impl NaturalTexture {
    /// The texture of this family for `seed`.
    pub fn render(self, width: usize, height: usize, seed: u64) -> Plane {
        match self {
            NaturalTexture::Pink => pink_noise(width, height, 1.0, seed),
            NaturalTexture::PiecewiseSmooth => piecewise_smooth(width, height, seed),
            NaturalTexture::DiscOverGravel => disc_over_gravel(width, height, seed),
        }
    }

    /// Short name for tables.
    pub fn name(self) -> &'static str {
        match self {
            NaturalTexture::Pink => "pink",
            NaturalTexture::PiecewiseSmooth => "piecewise",
            NaturalTexture::DiscOverGravel => "disc/gravel",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use lamina_solver::metrics::zncc;

    /// Share of the variance in spatial frequencies below `cutoff` cycles/px.
    fn low_frequency_share(p: &Plane, cutoff: f64) -> f64 {
        let fft = Fft2::new(p.width, p.height);
        let mean = p.mean();
        let mut s: Vec<Complex64> = p
            .data
            .iter()
            .map(|&v| Complex64::new(v as f64 - mean, 0.0))
            .collect();
        fft.transform(&mut s, false);
        let (mut low, mut all) = (0.0, 0.0);
        for (k, c) in s.iter().enumerate() {
            let (x, y) = (k % p.width, k / p.width);
            let fx = x.min(p.width - x) as f64 / p.width as f64;
            let fy = y.min(p.height - y) as f64 / p.height as f64;
            let e = c.norm_sqr();
            all += e;
            if (fx * fx + fy * fy).sqrt() < cutoff {
                low += e;
            }
        }
        low / all
    }

    #[test]
    fn textures_are_deterministic_in_range_and_distinct() {
        let families = [
            NaturalTexture::Pink,
            NaturalTexture::PiecewiseSmooth,
            NaturalTexture::DiscOverGravel,
        ];
        let all: Vec<Plane> = families.iter().map(|f| f.render(96, 80, 3)).collect();
        for (f, t) in families.iter().zip(&all) {
            assert_eq!(*t, f.render(96, 80, 3));
            assert!(t.min() >= 0.15 - 1e-6 && t.max() <= 1.0 + 1e-6);
            assert!(t.max() - t.min() > 0.8);
            // Another seed is another image (the disc family shares its layout).
            let other = zncc(t, &f.render(96, 80, 4)).abs();
            assert!(other < 0.8, "{}: {other}", f.name());
        }
        for i in 0..all.len() {
            for j in i + 1..all.len() {
                assert!(zncc(&all[i], &all[j]).abs() < 0.5);
            }
        }
    }

    #[test]
    fn natural_textures_carry_their_energy_at_low_frequencies() {
        // 1/f noise and smooth forms: over a third of the variance below
        // 0.05 cycles/px (1/f: ln(0.05·128)/ln(0.7·128) ≈ 0.41); white noise
        // would hold under 1% there.
        for f in [NaturalTexture::Pink, NaturalTexture::PiecewiseSmooth] {
            let share = low_frequency_share(&f.render(128, 128, 5), 0.05);
            assert!(share > 0.3, "{}: {share}", f.name());
        }
        // The gravel is fine: much of its variance is at high frequencies.
        let gravel = pink_noise(128, 128, 0.3, 9);
        assert!(low_frequency_share(&gravel, 0.05) < 0.2);
    }
}
