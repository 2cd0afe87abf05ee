//! Closed-form moments that check the Monte Carlo transport independently.
//!
//! **Lewis (1950) moments.** In an unbounded medium with scattering coefficient
//! `μs` and a phase function whose Legendre moments are `g_l` (Henyey–Greenstein:
//! `g_l = g^l`), a photon that started along `+z` has after a path length `s`
//!
//! - `⟨cos θ⟩ = e^{−κ₁ s}`, `κ_l = μs (1 − g_l)`;
//! - `⟨z⟩ = (1 − e^{−κ₁ s}) / κ₁`;
//! - `⟨x² + y²⟩ = (4/3) ∫₀^s dt ∫₀^t e^{−κ₁ (t − t')} (1 − e^{−κ₂ t'}) dt'`
//!   (integrated in closed form).
//!
//! These are exact (no small-angle approximation), so they test the free-path
//! sampling, the Henyey–Greenstein sampler and the direction update of
//! [`crate::transport`] together.
//!
//! **Fermi–Eyges (small-angle) slab moment.** When the deflections are small,
//! the lateral variance of a beam at depth `z` is
//! `⟨r²⟩ = (2/3) μs (1 − g) z³` (the projected angular variance grows by
//! `μs (1 − g)` per unit length). It is an approximation for the slab tally,
//! good for thin, forward-scattering slabs only.

/// `⟨z⟩` after a path length `s` (Lewis).
pub fn lewis_mean_z(mu_s: f64, g: f64, s: f64) -> f64 {
    let k1 = mu_s * (1.0 - g);
    if k1 < 1e-12 {
        return s;
    }
    (1.0 - (-k1 * s).exp()) / k1
}

/// `⟨x² + y²⟩` after a path length `s` (Lewis), in closed form.
pub fn lewis_mean_rho2(mu_s: f64, g: f64, s: f64) -> f64 {
    let k1 = mu_s * (1.0 - g);
    let k2 = mu_s * (1.0 - g * g);
    let e1 = (-k1 * s).exp();
    // ∫₀^s dt ∫₀^t e^{−κ₁(t−t')} dt' and ∫₀^s dt ∫₀^t e^{−κ₁(t−t')} e^{−κ₂ t'} dt'.
    let straight = s / k1 - (1.0 - e1) / (k1 * k1);
    let turned = if (k1 - k2).abs() < 1e-9 * k1 {
        // κ₁ = κ₂ (g = 0): the inner integral is t e^{−κt}.
        (1.0 - e1) / (k1 * k1) - s * e1 / k1
    } else {
        ((1.0 - (-k2 * s).exp()) / k2 - (1.0 - e1) / k1) / (k1 - k2)
    };
    4.0 / 3.0 * (straight - turned)
}

/// `⟨r²⟩` at depth `z` in the small-angle (Fermi–Eyges) approximation.
pub fn fermi_eyges_mean_r2(mu_s: f64, g: f64, z: f64) -> f64 {
    2.0 / 3.0 * mu_s * (1.0 - g) * z.powi(3)
}

/// Composite Simpson's rule with 400 intervals (checks the closed form).
#[cfg(test)]
fn simpson(f: impl Fn(f64) -> f64, a: f64, b: f64) -> f64 {
    const N: usize = 400;
    if b <= a {
        return 0.0;
    }
    let h = (b - a) / N as f64;
    let mut s = f(a) + f(b);
    for i in 1..N {
        let w = if i % 2 == 1 { 4.0 } else { 2.0 };
        s += w * f(a + i as f64 * h);
    }
    s * h / 3.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn simpson_integrates_a_cubic_exactly() {
        let v = simpson(|x| x * x * x - 2.0 * x, 0.0, 3.0);
        assert!((v - (81.0 / 4.0 - 9.0)).abs() < 1e-9, "{v}");
    }

    #[test]
    fn closed_form_matches_the_double_integral() {
        for (mu_s, g, s) in [(4.0, 0.9, 2.0), (4.0, 0.0, 1.5), (2.0, 0.6, 3.0)] {
            let (k1, k2) = (mu_s * (1.0 - g), mu_s * (1.0 - g * g));
            let inner = |t: f64| {
                simpson(
                    |tp| (-k1 * (t - tp)).exp() * (1.0 - (-k2 * tp).exp()),
                    0.0,
                    t,
                )
            };
            let quadrature = 4.0 / 3.0 * simpson(inner, 0.0, s);
            let closed = lewis_mean_rho2(mu_s, g, s);
            assert!(
                (closed - quadrature).abs() < 1e-6 * closed,
                "{closed} vs {quadrature}"
            );
        }
    }

    #[test]
    fn lewis_moments_have_their_limits() {
        // Short paths are straight: ⟨z⟩ = s − κ₁s²/2 + O(s³), ⟨ρ²⟩ → 0 faster than s².
        let s = 1e-3;
        let k1 = 4.0 * (1.0 - 0.9);
        assert!((lewis_mean_z(4.0, 0.9, s) - (s - k1 * s * s / 2.0)).abs() < 1e-3 * k1 * s * s);
        assert!(lewis_mean_rho2(4.0, 0.9, s) < 1e-3 * s * s);
        // Long paths diffuse: ⟨ρ²⟩ → (2/3)·2 s/κ₁·... grows linearly in s
        // with slope 4/(3 κ₁) (each of x, y gets the diffusion 2D t, D = 1/(3κ₁)).
        let (a, b) = (
            lewis_mean_rho2(4.0, 0.0, 200.0),
            lewis_mean_rho2(4.0, 0.0, 400.0),
        );
        let slope = (b - a) / 200.0;
        assert!((slope - 4.0 / (3.0 * 4.0)).abs() < 1e-3, "{slope}");
        // Isotropic scattering, κ₁ = μs: ⟨z⟩ saturates at the mean free path.
        assert!((lewis_mean_z(4.0, 0.0, 100.0) - 0.25).abs() < 1e-12);
    }
}
