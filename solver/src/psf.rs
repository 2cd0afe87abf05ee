//! Depth-dependent point spread functions from the radiative transfer equation
//! (paper Eq. 4 and Eq. 5).
//!
//! Eq. 4 (Narasimhan & Nayar's series) gives the intensity of scattered light at
//! optical thickness `T` and direction cosine `μ`:
//!
//! `I(T, μ) = Σ_{k≥0} (g_k(T) + g_{k+1}(T)) L_k(μ)`, `g_0 = 0`,
//! `g_k(T) = exp(−β_k T − (k+1) ln T)`, `β_k = (2k+1)/k · (1 − q^{k−1})`.
//!
//! Eq. 5 turns it into a PSF on the object surface: for a layer at optical depth
//! `T` and a lateral scale `σ` [1/px], `d = T/σ` px and
//! `h_T(r) = I(σ·√(r²+d²), d/√(r²+d²))`.
//!
//! The series converges like `T^−k`, painfully slowly near `T = 1` (2750 terms
//! for 1e-12 at `T = 1.01`), so it is summed with a rigorous tail bound rather
//! than a fixed number of terms: for `k ≥ K`, `β_k ≥ 2(1 − |q|^{K−1})` and
//! `|L_k| ≤ 1`, hence the tail is at most
//! `2 e^{−2(1−|q|^{K−1})T} T^{−(K+1)} / (1 − 1/T)`.
//! Terms are computed relative to the largest one, `g_1 = T^{−2}` (log space),
//! so nothing underflows at large `T`.
//!
//! Kernels are point-sampled at pixel centres on a disc of radius
//! `psf_radius_px` and normalised to unit sum (or not), and cached process-wide.
//!
//! **Beyond Eq. 4 (issue 22).** Real media are not the analytic model: a Monte
//! Carlo slab of Henyey–Greenstein scatterers gives PSFs much sharper than
//! Eq. 5 with no `1/r²` tail. [`Medium::psf_family`] selects the radial profile:
//! [`PsfFamily::Rte`] (Eq. 4–5, the default) or [`PsfFamily::CoreTail`], a
//! few-parameter profile of forward scattering (see [`CoreTailPsf`]) whose
//! parameters are fitted from the capture by [`crate::medium_fit`]. Every
//! consumer samples kernels through [`depth_psf`], so the forward model, the
//! ratio matrix, the selection and the inversion all follow the family.

use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock};

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Result, SolverError};

/// Relative accuracy the series is summed to.
pub const SERIES_RELATIVE_TOLERANCE: f64 = 1e-13;
/// The series gives up (with an error) after this many terms (`T ≈ 1.00001`).
pub const SERIES_MAX_TERMS: usize = 20_000_000;

/// How a sampled kernel is scaled.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[cfg_attr(feature = "schemars", derive(schemars::JsonSchema))]
#[serde(rename_all = "snake_case")]
pub enum PsfNormalization {
    /// Scaled so that its samples sum to 1 (default): a layer's brightness is its radiance.
    #[default]
    UnitSum,
    /// Raw `I` values of Eq. 4 with `I_0 = 1`.
    None,
}

/// The scattering medium: forward-scattering `q`, lateral scale `σ` and the
/// kernel sampling.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "schemars", derive(schemars::JsonSchema))]
#[serde(deny_unknown_fields)]
pub struct Medium {
    /// Forward-scattering parameter `q` of Eq. 4, in (−1, 1). Default 0.9.
    #[serde(default = "default_q")]
    pub q: f64,
    /// Extinction per projector pixel, `σ` [1/px]: depth `d = T/σ` px. Default 4.
    #[serde(default = "default_sigma")]
    pub sigma_per_px: f64,
    /// Radius of the sampled kernel disc in px. Default 32.
    #[serde(default = "default_radius")]
    pub psf_radius_px: usize,
    /// Kernel scaling. Default unit sum.
    #[serde(default)]
    pub psf_normalization: PsfNormalization,
    /// The radial profile of the depth PSFs. Default (and left out of the JSON
    /// when it is the default) Eq. 4–5, so manifests and cache keys written
    /// before it existed read and hash the same.
    #[serde(default, skip_serializing_if = "PsfFamily::is_rte")]
    pub psf_family: PsfFamily,
}

/// The radial profile a [`Medium`]'s depth PSFs follow. Read strictly (by
/// hand: serde's internally tagged enums take a variant's index for its
/// tag, `"kind": 0`, and ignore fields beside a unit variant's tag): `kind`
/// is `"rte"` (nothing else) or `"core_tail"` (exactly its six parameters).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Default)]
#[cfg_attr(feature = "schemars", derive(schemars::JsonSchema))]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum PsfFamily {
    /// Eq. 4–5 with the medium's `q` and `σ` (the paper's model).
    #[default]
    Rte,
    /// A Gaussian core with an exponential tail whose width grows with depth as
    /// a power law (see [`CoreTailPsf`]); `q` is not used.
    CoreTail(CoreTailPsf),
}

impl<'de> Deserialize<'de> for PsfFamily {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        use serde::de::Error;
        let mut fields = serde_json::Map::<String, serde_json::Value>::deserialize(d)?;
        let kind = fields.remove("kind");
        match kind.as_ref().and_then(serde_json::Value::as_str) {
            Some("rte") => match fields.keys().next() {
                None => Ok(Self::Rte),
                Some(k) => Err(D::Error::custom(format!(
                    "psf_family of kind \"rte\" has no field `{k}`"
                ))),
            },
            Some("core_tail") => CoreTailPsf::deserialize(serde_json::Value::Object(fields))
                .map(Self::CoreTail)
                .map_err(D::Error::custom),
            _ => Err(D::Error::custom(format!(
                "psf_family.kind must be \"rte\" or \"core_tail\", not {}",
                kind.map_or("absent".to_string(), |k| k.to_string())
            ))),
        }
    }
}

impl PsfFamily {
    /// Whether this is the default Eq. 4–5 family.
    pub fn is_rte(&self) -> bool {
        matches!(self, Self::Rte)
    }

    /// Bits that identify the family's parameters, for kernel caches.
    pub fn cache_bits(&self) -> [u64; 7] {
        match self {
            Self::Rte => [0; 7],
            Self::CoreTail(c) => [
                1,
                c.core_px.to_bits(),
                c.core_growth.to_bits(),
                c.tail_px.to_bits(),
                c.tail_growth.to_bits(),
                c.tail_weight.to_bits(),
                c.weight_growth.to_bits(),
            ],
        }
    }
}

/// A radial PSF of forward scattering with few parameters, for media that do
/// not follow Eq. 4 (issue 22: Monte Carlo slabs of Henyey–Greenstein
/// scatterers). A layer at optical depth `T` lies `d = T/σ` px deep; of the
/// light reaching it the share `e^{−T}` is unscattered (a delta at the centre)
/// and the rest spreads with the radial density
///
/// `p(r) = (1 − w) · exp(−r²/2s²) / (2π s²) + w · exp(−r/ℓ) / (2π ℓ²)`:
///
/// a Gaussian core of the light deflected by small angles, `s = core_px ·
/// d^core_growth`, and an exponential tail of the light scattered more often
/// or by large angles, `ℓ = tail_px · d^tail_growth`, whose share grows with
/// depth, `w = 1 − (1 − tail_weight)^(d^weight_growth)` (`tail_weight` at
/// `d = 1` px, towards 1 deep down). Both are integrated over each pixel (the
/// Gaussian exactly, the tail on a 5 × 5 sub-grid). Unlike Eq. 5, whose shape
/// is fixed by `q` and whose tail falls like `1/r²`, the shape changes with
/// depth and the tail is exponential.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "schemars", derive(schemars::JsonSchema))]
#[serde(deny_unknown_fields)]
pub struct CoreTailPsf {
    /// Standard deviation `s` [px] of the Gaussian core at `d = 1` px.
    pub core_px: f64,
    /// Exponent of the core's growth with depth, `s ∝ d^core_growth`.
    pub core_growth: f64,
    /// Decay length `ℓ` [px] of the exponential tail at `d = 1` px.
    pub tail_px: f64,
    /// Exponent of the tail's growth with depth, `ℓ ∝ d^tail_growth`.
    pub tail_growth: f64,
    /// Share `w` of the scattered light in the tail at `d = 1` px, in `[0, 1)`.
    pub tail_weight: f64,
    /// How fast the tail's share grows with depth (0: constant).
    pub weight_growth: f64,
}

impl CoreTailPsf {
    /// Smallest core and tail width [px]: narrower ones are all in the centre pixel.
    pub const MIN_WIDTH_PX: f64 = 0.05;
    /// Largest share of the tail.
    pub const MAX_TAIL_WEIGHT: f64 = 0.999;

    /// The core's standard deviation `s` [px], the tail's length `ℓ` [px] and
    /// the tail's share `w` at `d` px deep.
    pub fn shape_at(&self, depth_px: f64) -> (f64, f64, f64) {
        let d = depth_px.max(1e-6);
        let s = (self.core_px * d.powf(self.core_growth)).max(Self::MIN_WIDTH_PX);
        let l = (self.tail_px * d.powf(self.tail_growth)).max(Self::MIN_WIDTH_PX);
        let w = 1.0 - (1.0 - self.tail_weight).powf(d.powf(self.weight_growth));
        (s, l, w.clamp(0.0, Self::MAX_TAIL_WEIGHT))
    }

    /// Fails with a clear message when a parameter is out of its domain.
    pub fn validate(&self) -> Result<()> {
        let bad = |what: &str, v: f64, domain: &str| {
            Err(SolverError::InvalidParameter(format!(
                "psf_family.{what} = {v} must be {domain}"
            )))
        };
        for (what, v) in [("core_px", self.core_px), ("tail_px", self.tail_px)] {
            if !(v.is_finite() && v > 0.0 && v <= 1e3) {
                return bad(what, v, "in (0, 1000] px");
            }
        }
        for (what, v) in [
            ("core_growth", self.core_growth),
            ("tail_growth", self.tail_growth),
            ("weight_growth", self.weight_growth),
        ] {
            if !(v.is_finite() && (0.0..=4.0).contains(&v)) {
                return bad(what, v, "in [0, 4]");
            }
        }
        if !(self.tail_weight >= 0.0 && self.tail_weight < 1.0) {
            return bad("tail_weight", self.tail_weight, "in [0, 1)");
        }
        Ok(())
    }

    /// The scattered light's radial density `p(r)` [1/px²] at `d` px deep.
    pub fn scattered_density(&self, depth_px: f64, r_px: f64) -> f64 {
        let (s, l, w) = self.shape_at(depth_px);
        let tau = std::f64::consts::TAU;
        (1.0 - w) * (-(r_px * r_px) / (2.0 * s * s)).exp() / (tau * s * s)
            + w * (-r_px / l).exp() / (tau * l * l)
    }

    /// Light of a layer at optical depth `depth_t` in the pixel `(dx, dy)`.
    fn pixel_value(&self, depth_t: f64, sigma_per_px: f64, dx: i64, dy: i64) -> f64 {
        let (s, l, w) = self.shape_at(depth_t / sigma_per_px);
        let unscattered = (-depth_t).exp();
        // The Gaussian's mass over the pixel is separable.
        let gauss_1d = |c: i64| {
            let k = 1.0 / (s * std::f64::consts::SQRT_2);
            0.5 * (erf((c as f64 + 0.5) * k) - erf((c as f64 - 0.5) * k))
        };
        let core = gauss_1d(dx) * gauss_1d(dy);
        const SUB: usize = 5;
        let mut tail = 0.0;
        for i in 0..SUB {
            for j in 0..SUB {
                let x = dx as f64 - 0.5 + (i as f64 + 0.5) / SUB as f64;
                let y = dy as f64 - 0.5 + (j as f64 + 0.5) / SUB as f64;
                tail += (-(x * x + y * y).sqrt() / l).exp();
            }
        }
        tail /= (SUB * SUB) as f64 * std::f64::consts::TAU * l * l;
        let centre = if dx == 0 && dy == 0 { unscattered } else { 0.0 };
        centre + (1.0 - unscattered) * ((1.0 - w) * core + w * tail)
    }
}

/// The error function (Abramowitz & Stegun 7.1.26, |error| < 1.5e-7).
fn erf(x: f64) -> f64 {
    let t = 1.0 / (1.0 + 0.327_591_1 * x.abs());
    let poly = t
        * (0.254_829_592
            + t * (-0.284_496_736
                + t * (1.421_413_741 + t * (-1.453_152_027 + t * 1.061_405_429))));
    let y = 1.0 - poly * (-x * x).exp();
    if x >= 0.0 { y } else { -y }
}

fn default_q() -> f64 {
    0.9
}
fn default_sigma() -> f64 {
    4.0
}
fn default_radius() -> usize {
    32
}

impl Default for Medium {
    fn default() -> Self {
        Self {
            q: default_q(),
            sigma_per_px: default_sigma(),
            psf_radius_px: default_radius(),
            psf_normalization: PsfNormalization::UnitSum,
            psf_family: PsfFamily::Rte,
        }
    }
}

impl Medium {
    /// Default medium with the given `q` and `σ`.
    pub fn new(q: f64, sigma_per_px: f64) -> Self {
        Self {
            q,
            sigma_per_px,
            ..Self::default()
        }
    }

    /// Fails with a clear message when a parameter is out of its domain.
    pub fn validate(&self) -> Result<()> {
        if !(self.q > -1.0 && self.q < 1.0) {
            return Err(SolverError::InvalidParameter(format!(
                "q = {} must be in (-1, 1)",
                self.q
            )));
        }
        // Bounded: at 1e-3 /px a layer at T = 2 is 2000 px deep, at 1e3 it
        // is in the surface pixel; beyond, kernels under- or overflow.
        if !(self.sigma_per_px.is_finite() && (1e-3..=1e3).contains(&self.sigma_per_px)) {
            return Err(SolverError::InvalidParameter(format!(
                "sigma_per_px = {} must be in [0.001, 1000] per px",
                self.sigma_per_px
            )));
        }
        if self.psf_radius_px == 0 || self.psf_radius_px > 256 {
            return Err(SolverError::InvalidParameter(format!(
                "psf_radius_px = {} must be in 1..=256",
                self.psf_radius_px
            )));
        }
        if let PsfFamily::CoreTail(c) = &self.psf_family {
            c.validate()?;
        }
        Ok(())
    }

    /// This medium with its PSFs of `family`.
    pub fn with_family(self, family: PsfFamily) -> Self {
        Self {
            psf_family: family,
            ..self
        }
    }

    /// Optical depths below which this medium's PSF is undefined: Eq. 4 needs
    /// `T > 1`; the core-tail profile any `T > 0`.
    pub fn min_depth_t(&self) -> f64 {
        match self.psf_family {
            PsfFamily::Rte => 1.0,
            PsfFamily::CoreTail(_) => 0.0,
        }
    }
}

/// One evaluation of the series with its accounting.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SeriesValue {
    /// `I(T, μ)` with `I_0 = 1`.
    pub value: f64,
    /// Number of terms summed.
    pub terms: usize,
    /// Rigorous bound on the absolute value of the neglected tail.
    pub tail_bound: f64,
}

/// Upper bound of `Σ_{k≥K} |(g_k + g_{k+1}) L_k(μ)|` relative to `g_1 = T^{−2}`.
fn relative_tail_bound(t: f64, q_abs: f64, first_neglected: usize) -> f64 {
    let k = first_neglected.max(1) as f64;
    let beta_min = 2.0 * (1.0 - q_abs.powf(k - 1.0));
    // 2 e^{-β T} T^{-(K+1)} / (1 - 1/T), divided by g_1 = T^{-2}.
    2.0 * (-beta_min * t - (k - 1.0) * t.ln()).exp() / (1.0 - 1.0 / t)
}

/// Eq. 4: `I(T, μ)` with `I_0 = 1`, summed until the rigorous tail bound is below
/// [`SERIES_RELATIVE_TOLERANCE`] of the value.
pub fn rte_series(t: f64, mu: f64, q: f64) -> Result<SeriesValue> {
    if !(t > 1.0) || !t.is_finite() {
        return Err(SolverError::DepthTooShallow(t));
    }
    if !(q > -1.0 && q < 1.0) {
        return Err(SolverError::InvalidParameter(format!(
            "q = {q} must be in (-1, 1)"
        )));
    }
    let ln_t = t.ln();
    let q_abs = q.abs();
    // log g_k − log g_1, with log g_1 = −2 ln T (β_1 = 0).
    let rel_g = |k: usize| -> f64 {
        if k == 0 {
            return 0.0;
        }
        let kf = k as f64;
        let beta = (2.0 * kf + 1.0) / kf * (1.0 - q.powi(k as i32 - 1));
        (-beta * t - (kf - 1.0) * ln_t).exp()
    };
    let mut sum = 0.0_f64;
    let (mut l_prev, mut l_cur) = (1.0_f64, mu); // L_0, L_1
    let mut g_k = rel_g(0);
    let mut k = 0usize;
    loop {
        let g_next = rel_g(k + 1);
        let legendre = match k {
            0 => 1.0,
            1 => mu,
            _ => {
                let kf = k as f64;
                let l_next = ((2.0 * kf - 1.0) * mu * l_cur - (kf - 1.0) * l_prev) / kf;
                l_prev = l_cur;
                l_cur = l_next;
                l_next
            }
        };
        sum += (g_k + g_next) * legendre;
        g_k = g_next;
        k += 1;
        // Check the bound every few terms; it is cheap but not free.
        if k >= 2 && (k < 64 || k.is_multiple_of(16)) {
            let tail = relative_tail_bound(t, q_abs, k);
            if tail <= SERIES_RELATIVE_TOLERANCE * sum.abs().max(f64::MIN_POSITIVE) {
                let g1 = 1.0 / (t * t);
                return Ok(SeriesValue {
                    value: sum * g1,
                    terms: k,
                    tail_bound: tail * g1,
                });
            }
        }
        if k >= SERIES_MAX_TERMS {
            return Err(SolverError::InvalidParameter(format!(
                "the RTE series at T = {t} did not converge in {SERIES_MAX_TERMS} terms; use T >= 1.0001"
            )));
        }
    }
}

/// Eq. 4 value only.
pub fn rte_intensity(t: f64, mu: f64, q: f64) -> Result<f64> {
    rte_series(t, mu, q).map(|s| s.value)
}

/// Eq. 5, unsampled: `h_T(r)` at lateral distance `r` px (no normalisation).
/// For the core-tail family, the scattered light's density `p(r)`.
pub fn psf_value(depth_t: f64, r_px: f64, medium: &Medium) -> Result<f64> {
    if let PsfFamily::CoreTail(c) = &medium.psf_family {
        if !(depth_t > 0.0) {
            return Err(SolverError::DepthTooShallow(depth_t));
        }
        return Ok(c.scattered_density(depth_t / medium.sigma_per_px, r_px));
    }
    let sigma = medium.sigma_per_px;
    let d = depth_t / sigma;
    let dist = (r_px * r_px + d * d).sqrt();
    rte_intensity(sigma * dist, d / dist, medium.q)
}

/// A sampled, square PSF of side `2·radius + 1`, centred, row-major.
#[derive(Clone, PartialEq)]
pub struct Kernel {
    /// Radius in px (the disc the PSF was sampled on).
    pub radius: usize,
    /// `(2r+1)²` samples, row `dy = −r..=r`, column `dx = −r..=r`.
    pub values: Vec<f64>,
}

impl std::fmt::Debug for Kernel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Kernel(radius {}, sum {:.6})", self.radius, self.sum())
    }
}

impl Kernel {
    /// Side length `2r + 1`.
    pub fn side(&self) -> usize {
        2 * self.radius + 1
    }

    /// Sample at offset `(dx, dy)` from the centre (0 outside the square).
    pub fn at(&self, dx: i64, dy: i64) -> f64 {
        let r = self.radius as i64;
        if dx.abs() > r || dy.abs() > r {
            return 0.0;
        }
        self.values[((dy + r) as usize) * self.side() + (dx + r) as usize]
    }

    /// Sum of all samples.
    pub fn sum(&self) -> f64 {
        self.values.iter().sum()
    }

    /// Share of the kernel's mass in its central sample (1 for a delta).
    pub fn central_fraction(&self) -> f64 {
        self.at(0, 0) / self.sum()
    }

    /// Second moment `Σ r² h / Σ h` in px²: the spread of the PSF.
    pub fn spread_px2(&self) -> f64 {
        let r = self.radius as i64;
        let mut m = 0.0;
        for dy in -r..=r {
            for dx in -r..=r {
                m += ((dx * dx + dy * dy) as f64) * self.at(dx, dy);
            }
        }
        m / self.sum()
    }
}

/// Sample the PSF of a layer at optical depth `depth_t` (uncached): Eq. 5
/// point-sampled, or the core-tail profile integrated over pixels.
pub fn sample_psf(depth_t: f64, medium: &Medium) -> Result<Kernel> {
    medium.validate()?;
    if !(depth_t > medium.min_depth_t()) || !depth_t.is_finite() {
        return Err(SolverError::DepthTooShallow(depth_t));
    }
    let r = medium.psf_radius_px as i64;
    let side = (2 * r + 1) as usize;
    let r2 = (r * r) as f64;
    let rows: Vec<Vec<f64>> = (-r..=r)
        .into_par_iter()
        .map(|dy| {
            (-r..=r)
                .map(|dx| {
                    let rr = (dx * dx + dy * dy) as f64;
                    if rr > r2 {
                        Ok(0.0)
                    } else if let PsfFamily::CoreTail(c) = &medium.psf_family {
                        Ok(c.pixel_value(depth_t, medium.sigma_per_px, dx, dy))
                    } else {
                        psf_value(depth_t, rr.sqrt(), medium)
                    }
                })
                .collect::<Result<Vec<f64>>>()
        })
        .collect::<Result<Vec<_>>>()?;
    let mut values: Vec<f64> = rows.into_iter().flatten().collect();
    debug_assert_eq!(values.len(), side * side);
    if medium.psf_normalization == PsfNormalization::UnitSum {
        let s: f64 = values.iter().sum();
        values.iter_mut().for_each(|v| *v /= s);
    }
    Ok(Kernel {
        radius: r as usize,
        values,
    })
}

#[derive(Clone, Copy, PartialEq, Eq, Hash)]
struct KernelKey {
    depth_bits: u64,
    q_bits: u64,
    sigma_bits: u64,
    radius: usize,
    normalization: PsfNormalization,
    family: [u64; 7],
}

fn cache() -> &'static Mutex<HashMap<KernelKey, Arc<Kernel>>> {
    static CACHE: OnceLock<Mutex<HashMap<KernelKey, Arc<Kernel>>>> = OnceLock::new();
    CACHE.get_or_init(|| Mutex::new(HashMap::new()))
}

/// The medium's PSF sampled ([`sample_psf`]), from the process-wide kernel
/// cache (keyed by every parameter of the medium, its family's included).
pub fn depth_psf(depth_t: f64, medium: &Medium) -> Result<Arc<Kernel>> {
    let key = KernelKey {
        depth_bits: depth_t.to_bits(),
        q_bits: medium.q.to_bits(),
        sigma_bits: medium.sigma_per_px.to_bits(),
        radius: medium.psf_radius_px,
        normalization: medium.psf_normalization,
        family: medium.psf_family.cache_bits(),
    };
    if let Some(k) = cache().lock().expect("kernel cache poisoned").get(&key) {
        return Ok(k.clone());
    }
    let kernel = Arc::new(sample_psf(depth_t, medium)?);
    cache()
        .lock()
        .expect("kernel cache poisoned")
        .insert(key, kernel.clone());
    Ok(kernel)
}

/// The candidate depth grid `start, start+step, …, ≤ end` (rounded to 1e-9).
pub fn depth_grid(start: f64, end: f64, step: f64) -> Result<Vec<f64>> {
    if !(step > 0.0) || !(end >= start) {
        return Err(SolverError::InvalidParameter(format!(
            "depth grid {start}..{end} step {step} is empty"
        )));
    }
    if !(start > 1.0) {
        return Err(SolverError::DepthTooShallow(start));
    }
    let n = ((end - start) / step + 1e-9).floor() as usize + 1;
    Ok((0..n)
        .map(|i| ((start + i as f64 * step) * 1e9).round() / 1e9)
        .collect())
}

/// The default candidate grid: `T = 1.01 … 20.01` step 0.05 (381 depths). The
/// paper's `1.01 … 10.01` cannot represent the `T = 15` layer of its own Table 1.
pub fn default_candidates() -> Vec<f64> {
    depth_grid(1.01, 20.01, 0.05).expect("valid default grid")
}

/// The paper's candidate grid `T = 1.01 … 10.01` step 0.05 (181 depths).
pub fn paper_candidates() -> Vec<f64> {
    depth_grid(1.01, 10.01, 0.05).expect("valid paper grid")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_psf_family_is_read_strictly() {
        let read = |json: &str| serde_json::from_str::<PsfFamily>(json);
        assert_eq!(read(r#"{"kind": "rte"}"#).unwrap(), PsfFamily::Rte);
        // Eq. 4 has no parameters of its own; a tag is a name, not an index.
        assert!(read(r#"{"kind": "rte", "core_px": 1}"#).is_err());
        assert!(read(r#"{"kind": 0}"#).is_err());
        assert!(read(r#"{"kind": "fancy"}"#).is_err());
        assert!(read(r#"{}"#).is_err());
        let core_tail = r#"{"kind": "core_tail", "core_px": 0.2, "core_growth": 1.2,
            "tail_px": 0.5, "tail_growth": 0.9, "tail_weight": 0.3, "weight_growth": 1.0"#;
        assert!(matches!(
            read(&format!("{core_tail}}}")).unwrap(),
            PsfFamily::CoreTail(_)
        ));
        let err = read(&format!(r#"{core_tail}, "colour": 1}}"#)).unwrap_err();
        assert!(err.to_string().contains("colour"), "{err}");
    }

    #[test]
    fn series_matches_reference_value_near_divergence() {
        let s = rte_series(1.01, 1.0, 0.9).unwrap();
        assert!((s.value - 34.8030351796).abs() < 1e-9, "{s:?}");
        assert!(s.terms > 2000 && s.terms < 4000, "{} terms", s.terms);
    }

    #[test]
    fn fixed_100_terms_is_far_off_near_divergence() {
        // The issue's warning: 100 terms is ~28% wrong at T = 1.01.
        let t: f64 = 1.01;
        let q: f64 = 0.9;
        let g = |k: usize| -> f64 {
            if k == 0 {
                return 0.0;
            }
            let kf = k as f64;
            (-(2.0 * kf + 1.0) / kf * (1.0 - q.powi(k as i32 - 1)) * t - (kf + 1.0) * t.ln()).exp()
        };
        let partial: f64 = (0..100).map(|k| g(k) + g(k + 1)).sum();
        let exact = rte_intensity(t, 1.0, q).unwrap();
        let err = (exact - partial) / exact;
        assert!(err > 0.2 && err < 0.35, "relative error {err}");
    }

    #[test]
    fn tail_bound_really_bounds_the_tail() {
        // Sum far beyond the stopping point by brute force and compare.
        for &(t, mu) in &[(1.01, 1.0), (1.3, 0.5), (2.0, -0.3), (5.0, 0.9)] {
            let s = rte_series(t, mu, 0.9).unwrap();
            let brute = brute_force(t, mu, 0.9, 200_000);
            assert!(
                (brute - s.value).abs() <= s.tail_bound * 1.0001 + 1e-15,
                "T={t} mu={mu}: {s:?} brute {brute}"
            );
        }
    }

    fn brute_force(t: f64, mu: f64, q: f64, n: usize) -> f64 {
        let g = |k: usize| -> f64 {
            if k == 0 {
                return 0.0;
            }
            let kf = k as f64;
            (-(2.0 * kf + 1.0) / kf * (1.0 - q.powi(k as i32 - 1)) * t - (kf + 1.0) * t.ln()).exp()
        };
        let (mut a, mut b) = (1.0, mu);
        let mut s = g(1);
        for k in 1..n {
            let l = if k == 1 {
                mu
            } else {
                let kf = k as f64;
                let l = ((2.0 * kf - 1.0) * mu * b - (kf - 1.0) * a) / kf;
                a = b;
                b = l;
                l
            };
            s += (g(k) + g(k + 1)) * l;
        }
        s
    }

    #[test]
    fn psf_reference_value_off_axis() {
        let m = Medium {
            q: 0.9,
            sigma_per_px: 1.0,
            psf_radius_px: 32,
            psf_normalization: PsfNormalization::None,
            psf_family: PsfFamily::Rte,
        };
        let v = psf_value(1.01, 1.0, &m).unwrap();
        assert!((v - 1.0144).abs() < 5e-5, "{v}");
    }

    #[test]
    fn shallow_depth_is_an_error() {
        assert!(matches!(
            rte_series(1.0, 1.0, 0.9),
            Err(SolverError::DepthTooShallow(_))
        ));
        assert!(sample_psf(0.5, &Medium::default()).is_err());
    }

    #[test]
    fn psf_spread_grows_with_depth() {
        let m = Medium::new(0.9, 4.0);
        let mut last_spread = 0.0;
        let mut last_centre = f64::INFINITY;
        for t in [1.5, 3.0, 5.0, 10.0, 15.0, 20.0] {
            let k = sample_psf(t, &m).unwrap();
            assert!((k.sum() - 1.0).abs() < 1e-12);
            assert!(k.spread_px2() > last_spread, "T={t}");
            assert!(k.central_fraction() < last_centre, "T={t}");
            last_spread = k.spread_px2();
            last_centre = k.central_fraction();
        }
    }

    #[test]
    fn kernel_is_radially_symmetric_and_cached() {
        let m = Medium::new(0.9, 2.0);
        let k = depth_psf(3.0, &m).unwrap();
        assert_eq!(k.at(3, 4), k.at(-4, 3));
        assert_eq!(k.at(0, 5), k.at(5, 0));
        assert_eq!(k.at(33, 0), 0.0);
        assert!(Arc::ptr_eq(&k, &depth_psf(3.0, &m).unwrap()));
    }

    #[test]
    fn default_grid_has_381_depths() {
        let g = default_candidates();
        assert_eq!(g.len(), 381);
        assert_eq!(g[0], 1.01);
        assert_eq!(*g.last().unwrap(), 20.01);
        assert_eq!(paper_candidates().len(), 181);
    }
}
