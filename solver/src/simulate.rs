//! Simulated captures: a layered scene rendered through Eq. 19 for every pattern
//! of a plan, with optional camera noise. The mock rig and `lamina simulate` both
//! use this, so a simulated capture is exactly the paper's forward model.
//!
//! Noise models:
//! - `gaussian:STD`: additive white noise with standard deviation `STD` times the
//!   largest noiseless sample of the whole capture (0.002 ≈ a good 12-bit camera);
//! - `poisson:PEAK`: shot noise, the largest noiseless sample being `PEAK`
//!   photo-electrons; frames are returned in the original units.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal, Poisson};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Result, SolverError};
use crate::forward::{ForwardModel, Scene};
use crate::pattern::CheckerPattern;
use crate::plane::Plane;

/// Camera noise of a simulation.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase", tag = "kind")]
pub enum Noise {
    /// Noiseless.
    #[default]
    None,
    /// Additive Gaussian, std relative to the capture's largest sample.
    Gaussian {
        /// Standard deviation relative to the maximum.
        relative_std: f64,
    },
    /// Shot noise with the brightest sample at `peak` photo-electrons.
    Poisson {
        /// Photo-electrons at the brightest sample.
        peak: f64,
    },
}

impl std::str::FromStr for Noise {
    type Err = SolverError;
    fn from_str(s: &str) -> Result<Self> {
        let bad = || {
            SolverError::InvalidParameter(format!(
                "noise '{s}' is not none, gaussian:STD (relative to the frame maximum) or poisson:PEAK"
            ))
        };
        if s == "none" {
            return Ok(Noise::None);
        }
        let (kind, value) = s.split_once(':').ok_or_else(bad)?;
        let v: f64 = value.parse().map_err(|_| bad())?;
        match kind {
            "gaussian" if v >= 0.0 && v.is_finite() => Ok(Noise::Gaussian { relative_std: v }),
            "poisson" if v > 0.0 && v.is_finite() => Ok(Noise::Poisson { peak: v }),
            _ => Err(bad()),
        }
    }
}

/// Render every pattern of `plan` through the scene (Eq. 19), in plan order.
pub fn render_capture(scene: &Scene, plan: &[CheckerPattern]) -> Result<Vec<Plane>> {
    let model = ForwardModel::new(scene)?;
    Ok(plan.par_iter().map(|p| model.render(p)).collect())
}

/// Add noise to rendered frames, deterministically for a seed.
pub fn add_noise(frames: &mut [Plane], noise: Noise, seed: u64) -> Result<()> {
    let peak = frames.iter().map(|f| f.max()).fold(0.0f32, f32::max) as f64;
    if !(peak > 0.0) {
        return Ok(());
    }
    frames
        .par_iter_mut()
        .enumerate()
        .try_for_each(|(i, frame)| -> Result<()> {
            let mut rng =
                ChaCha8Rng::seed_from_u64(seed ^ (i as u64).wrapping_mul(0xA076_1D64_78BD_642F));
            match noise {
                Noise::None => {}
                Noise::Gaussian { relative_std } => {
                    if relative_std > 0.0 {
                        let n = Normal::new(0.0, relative_std * peak)
                            .map_err(|e| SolverError::InvalidParameter(e.to_string()))?;
                        frame
                            .data
                            .iter_mut()
                            .for_each(|v| *v += n.sample(&mut rng) as f32);
                    }
                }
                Noise::Poisson { peak: electrons } => {
                    let gain = electrons / peak;
                    for v in frame.data.iter_mut() {
                        let lambda = (*v as f64 * gain).max(0.0);
                        let k = if lambda > 0.0 {
                            Poisson::new(lambda)
                                .map_err(|e| SolverError::InvalidParameter(e.to_string()))?
                                .sample(&mut rng)
                        } else {
                            0.0
                        };
                        *v = (k / gain) as f32;
                    }
                }
            }
            Ok(())
        })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::zncc;

    #[test]
    fn noise_parses_and_rejects_garbage() {
        assert_eq!(
            "gaussian:0.002".parse::<Noise>().unwrap(),
            Noise::Gaussian {
                relative_std: 0.002
            }
        );
        assert_eq!(
            "poisson:1000".parse::<Noise>().unwrap(),
            Noise::Poisson { peak: 1000.0 }
        );
        assert!("gaussian:-1".parse::<Noise>().is_err());
        assert!("laplace:1".parse::<Noise>().is_err());
    }

    #[test]
    fn gaussian_noise_has_the_requested_level_and_is_seeded() {
        let clean = vec![Plane::from_fn(200, 200, |x, _| 0.5 + 0.5 * (x % 2) as f32)];
        let mut a = clean.clone();
        add_noise(&mut a, Noise::Gaussian { relative_std: 0.01 }, 7).unwrap();
        let mut b = clean.clone();
        add_noise(&mut b, Noise::Gaussian { relative_std: 0.01 }, 7).unwrap();
        assert_eq!(a, b);
        let var: f64 = a[0]
            .data
            .iter()
            .zip(&clean[0].data)
            .map(|(x, y)| ((x - y) as f64).powi(2))
            .sum::<f64>()
            / 40000.0;
        assert!((var.sqrt() - 0.01).abs() < 0.0005, "std {}", var.sqrt());
        assert!(zncc(&a[0], &clean[0]) > 0.99);
    }

    #[test]
    fn poisson_noise_variance_follows_the_mean() {
        let clean = vec![Plane::filled(300, 300, 2.0)];
        let mut a = clean.clone();
        add_noise(&mut a, Noise::Poisson { peak: 100.0 }, 1).unwrap();
        // 100 electrons at 2.0: std = 2.0 / sqrt(100) = 0.2.
        let mean = a[0].mean();
        let var = a[0]
            .data
            .iter()
            .map(|&v| (v as f64 - mean).powi(2))
            .sum::<f64>()
            / 90000.0;
        assert!(
            (mean - 2.0).abs() < 0.01 && (var.sqrt() - 0.2).abs() < 0.01,
            "{mean} {}",
            var.sqrt()
        );
    }
}
