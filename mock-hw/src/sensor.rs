//! [`CameraModel`]: the simulated sensor, from radiance to 12-bit counts with
//! shot and read noise, reproducible from a seed and the frame counter.

use lamina_solver::Plane;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal, Poisson};
use serde::{Deserialize, Serialize};

/// The camera sensor. Every field has a default, so `[camera]` may list any
/// subset.
///
/// A pixel seeing radiance `L` (the forward model's value, 1.0 = a unit
/// layer under full white) for `exposure_us` at `gain` collects
/// `e = L · full_well_e · exposure_us / reference_exposure_us` electrons on
/// average; with shot noise on, the count is Poisson with that mean; read
/// noise adds a Gaussian of `read_noise_e` electrons. The ADC gives
/// `round(e · gain · (2^adc_bits − 1) / full_well_e)`, clamped to
/// `[0, 2^adc_bits − 1]`.
///
/// Fixed-pattern noise and vignetting (all off by default): the pixel at
/// `(x, y)` of a `W × H` frame collects
/// `e · v(x, y) · (1 + prnu · g(x, y)) + dark_e + dsnu_e · o(x, y)` (clamped
/// at 0) before shot and read noise, with `v = 1 − vignetting · ρ²`, `ρ` the
/// distance from the frame centre over the half-diagonal, and `g`, `o`
/// fixed standard-normal values per pixel drawn from `seed` (the same in
/// every frame: that is what makes them fixed-pattern, and what dark and
/// flat fields remove).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraModel {
    /// Full-well capacity in electrons (the ADC's full scale at gain 1).
    pub full_well_e: f64,
    /// Read noise, electrons RMS.
    pub read_noise_e: f64,
    /// ADC resolution in bits (1..=16).
    pub adc_bits: u8,
    /// Exposure in µs at which radiance 1.0 fills the full well at gain 1.
    pub reference_exposure_us: f64,
    /// Seed of the noise; frame `n` uses a generator seeded from `seed` and `n`.
    pub seed: u64,
    /// Whether photon shot noise is simulated.
    pub shot_noise: bool,
    /// Pixel-to-pixel gain non-uniformity (PRNU), relative standard deviation.
    pub prnu: f64,
    /// Mean dark offset, electrons.
    pub dark_e: f64,
    /// Pixel-to-pixel dark offset non-uniformity (DSNU), electrons RMS.
    pub dsnu_e: f64,
    /// Relative fall-off of the light at the frame's corners (0 = none).
    pub vignetting: f64,
}

impl Default for CameraModel {
    fn default() -> Self {
        Self {
            full_well_e: 10_000.0,
            read_noise_e: 2.0,
            adc_bits: 12,
            reference_exposure_us: 10_000.0,
            seed: 1,
            shot_noise: true,
            prnu: 0.0,
            dark_e: 0.0,
            dsnu_e: 0.0,
            vignetting: 0.0,
        }
    }
}

impl CameraModel {
    /// A noiseless sensor (no shot noise, no read noise), otherwise default.
    pub fn noiseless() -> Self {
        Self {
            read_noise_e: 0.0,
            shot_noise: false,
            ..Self::default()
        }
    }

    /// Checks the ranges; on failure gives `(field, reason)`.
    pub fn validate(&self) -> Result<(), (&'static str, String)> {
        if !(self.full_well_e.is_finite() && self.full_well_e > 0.0) {
            return Err((
                "full_well_e",
                format!("{} must be a positive number", self.full_well_e),
            ));
        }
        if !(self.read_noise_e.is_finite() && self.read_noise_e >= 0.0) {
            return Err((
                "read_noise_e",
                format!("{} must be a number >= 0", self.read_noise_e),
            ));
        }
        if !(1..=16).contains(&self.adc_bits) {
            return Err(("adc_bits", format!("{} must be in 1..=16", self.adc_bits)));
        }
        if !(self.reference_exposure_us.is_finite() && self.reference_exposure_us > 0.0) {
            return Err((
                "reference_exposure_us",
                format!("{} must be a positive number", self.reference_exposure_us),
            ));
        }
        for (name, v, max) in [
            ("prnu", self.prnu, 0.5),
            ("dark_e", self.dark_e, self.full_well_e),
            ("dsnu_e", self.dsnu_e, self.full_well_e),
            ("vignetting", self.vignetting, 0.95),
        ] {
            if !(v.is_finite() && v >= 0.0 && v <= max) {
                return Err((name, format!("{v} must be in 0..={max}")));
            }
        }
        Ok(())
    }

    /// Whether fixed-pattern noise or vignetting is simulated.
    pub fn has_fixed_pattern(&self) -> bool {
        self.prnu > 0.0 || self.dark_e > 0.0 || self.dsnu_e > 0.0 || self.vignetting > 0.0
    }

    /// The fixed per-pixel `(gain, offset electrons)` of pixel `(x, y)` in a
    /// `width × height` frame (see the type's docs).
    pub fn fixed_pattern(&self, x: usize, y: usize, width: usize, height: usize) -> (f64, f64) {
        let (cx, cy) = (width as f64 / 2.0, height as f64 / 2.0);
        let r2 = ((x as f64 + 0.5 - cx).powi(2) + (y as f64 + 0.5 - cy).powi(2))
            / (cx * cx + cy * cy).max(1e-9);
        let v = 1.0 - self.vignetting * r2;
        let (g, o) = normal_pair(self.seed, (y * width + x) as u64);
        (
            v * (1.0 + self.prnu * g).max(0.0),
            (self.dark_e + self.dsnu_e * o).max(0.0),
        )
    }

    /// The largest count, `2^adc_bits − 1`.
    pub fn max_adu(&self) -> u16 {
        ((1u32 << self.adc_bits) - 1) as u16
    }

    /// Mean electrons collected from radiance `radiance` in `exposure_us`.
    pub fn mean_electrons(&self, radiance: f32, exposure_us: u32) -> f64 {
        f64::from(radiance).max(0.0) * self.full_well_e * f64::from(exposure_us)
            / self.reference_exposure_us
    }

    /// Counts per electron at `gain`.
    pub fn adu_per_electron(&self, gain: f64) -> f64 {
        gain * f64::from(self.max_adu()) / self.full_well_e
    }

    /// The expected count before rounding, noise off: what a pixel of
    /// `radiance` averages to (below saturation).
    pub fn mean_adu(&self, radiance: f32, exposure_us: u32, gain: f64) -> f64 {
        self.mean_electrons(radiance, exposure_us) * self.adu_per_electron(gain)
    }

    /// One frame of `image` (radiance at the camera), frame counter
    /// `frame_id`: counts in the low `adc_bits` bits of `u16`.
    pub fn expose(&self, image: &Plane, exposure_us: u32, gain: f64, frame_id: u64) -> Vec<u16> {
        let mut rng =
            ChaCha8Rng::seed_from_u64(self.seed ^ frame_id.wrapping_mul(0x9E37_79B9_7F4A_7C15));
        let read = (self.read_noise_e > 0.0)
            .then(|| Normal::new(0.0, self.read_noise_e).expect("validated read noise"));
        let k = self.adu_per_electron(gain);
        let max = f64::from(self.max_adu());
        let fixed = self.has_fixed_pattern();
        let (w, h) = (image.width, image.height);
        image
            .data
            .iter()
            .enumerate()
            .map(|(i, &radiance)| {
                let mut mean = self.mean_electrons(radiance, exposure_us);
                if fixed {
                    let (g, o) = self.fixed_pattern(i % w.max(1), i / w.max(1), w, h);
                    mean = mean * g + o;
                }
                let mut e = if self.shot_noise && mean > 0.0 {
                    // Poisson handles every finite mean; for huge ones the
                    // Gaussian limit is exact enough and cheaper.
                    if mean < 1e7 {
                        Poisson::new(mean).map_or(mean, |p| p.sample(&mut rng))
                    } else {
                        mean + mean.sqrt() * Normal::new(0.0, 1.0).unwrap().sample(&mut rng)
                    }
                } else {
                    mean
                };
                if let Some(read) = &read {
                    e += read.sample(&mut rng);
                }
                (e * k).round().clamp(0.0, max) as u16
            })
            .collect()
    }
}

/// Two standard-normal values fixed by `(seed, index)` (SplitMix64 then
/// Box–Muller): cheap, stateless and the same on every call.
fn normal_pair(seed: u64, index: u64) -> (f64, f64) {
    let mix = |mut z: u64| {
        z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    };
    let a = mix(seed ^ mix(index.wrapping_mul(2)));
    let b = mix(seed ^ mix(index.wrapping_mul(2) + 1));
    let u1 = ((a >> 11) as f64 + 0.5) / (1u64 << 53) as f64;
    let u2 = (b >> 11) as f64 / (1u64 << 53) as f64;
    let r = (-2.0 * u1.ln()).sqrt();
    let t = std::f64::consts::TAU * u2;
    (r * t.cos(), r * t.sin())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noiseless_is_the_formula_and_clamps() {
        let m = CameraModel::noiseless();
        let img = Plane::from_vec(4, 1, vec![0.0, 0.25, 1.0, 3.0]).unwrap();
        let px = m.expose(&img, 10_000, 1.0, 0);
        assert_eq!(px, vec![0, 1024, 4095, 4095]);
        // Half the exposure, double the gain: the same counts.
        assert_eq!(m.expose(&img, 5_000, 2.0, 9), px);
    }

    #[test]
    fn noise_is_reproducible_per_frame() {
        let m = CameraModel::default();
        let img = Plane::filled(16, 16, 0.4);
        assert_eq!(
            m.expose(&img, 10_000, 1.0, 3),
            m.expose(&img, 10_000, 1.0, 3)
        );
        assert_ne!(
            m.expose(&img, 10_000, 1.0, 3),
            m.expose(&img, 10_000, 1.0, 4)
        );
        let other = CameraModel {
            seed: 2,
            ..CameraModel::default()
        };
        assert_ne!(
            m.expose(&img, 10_000, 1.0, 3),
            other.expose(&img, 10_000, 1.0, 3)
        );
    }

    #[test]
    fn fixed_pattern_is_fixed_and_vignetting_darkens_corners() {
        let m = CameraModel {
            prnu: 0.02,
            dsnu_e: 20.0,
            dark_e: 50.0,
            vignetting: 0.3,
            ..CameraModel::noiseless()
        };
        let img = Plane::filled(32, 24, 0.5);
        let a = m.expose(&img, 10_000, 1.0, 0);
        assert_eq!(a, m.expose(&img, 10_000, 1.0, 7));
        let (centre, corner) = (a[12 * 32 + 16], a[0]);
        assert!(
            f64::from(corner) < 0.8 * f64::from(centre),
            "{corner} vs {centre}"
        );
        let dark = m.expose(&Plane::zeros(32, 24), 10_000, 1.0, 0);
        assert!(dark.iter().any(|&v| v != dark[0]), "DSNU varies");
        assert!(
            CameraModel {
                vignetting: 1.5,
                ..m
            }
            .validate()
            .is_err()
        );
    }

    #[test]
    fn validation_names_the_field() {
        let bad = CameraModel {
            adc_bits: 17,
            ..CameraModel::default()
        };
        assert_eq!(bad.validate().unwrap_err().0, "adc_bits");
        let bad = CameraModel {
            full_well_e: 0.0,
            ..CameraModel::default()
        };
        assert_eq!(bad.validate().unwrap_err().0, "full_well_e");
        assert!(CameraModel::default().validate().is_ok());
    }
}
