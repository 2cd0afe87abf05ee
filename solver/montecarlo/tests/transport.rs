//! The Monte Carlo slab against exact results, limits and a second
//! implementation (issue 22: "cross-check it against a second implementation").
use lamina_montecarlo::analytic::{lewis_mean_rho2, lewis_mean_z};
use lamina_montecarlo::reference::reference_slab;
use lamina_montecarlo::transport::{sample_hg_cosine, trace_fixed_path};
use lamina_montecarlo::{KernelShape, SlabMedium, SlabRun, monte_carlo_psf, simulate_slab};

fn run(photons: u64, seed: u64) -> SlabRun {
    SlabRun {
        photons,
        seed,
        ..SlabRun::default()
    }
}

#[test]
fn energy_is_conserved() {
    // No absorption: every photon reaches the plane or leaves at the top.
    let clear = SlabMedium {
        mu_a: 0.0,
        ..SlabMedium::ISSUE_22
    };
    let t = simulate_slab(&clear, 15.0, &run(50_000, 3));
    assert_eq!(t.absorbed, 0.0);
    let out = t.transmitted() + t.reflected;
    assert!(
        (out - 50_000.0).abs() < 1e-6,
        "{out} of 50000 photons accounted for"
    );
    assert!(t.reflected > 1000.0 && t.transmitted() > 1000.0);
    // Absorbing medium: transmitted + reflected + absorbed is the launched energy.
    let murky = SlabMedium {
        mu_a: 0.2,
        ..SlabMedium::ISSUE_22
    };
    let t = simulate_slab(&murky, 10.0, &run(50_000, 4));
    assert!(t.absorbed > 0.02 * 50_000.0, "absorbed {}", t.absorbed);
    assert!(
        (t.energy_balance() - 1.0).abs() < 1e-9,
        "balance {}",
        t.energy_balance()
    );
}

#[test]
fn unscattered_light_follows_beer_lambert() {
    let m = SlabMedium::ISSUE_22;
    for depth in [1.0, 3.0] {
        let n = 100_000;
        let t = simulate_slab(&m, depth, &run(n, 5));
        let expected = (-depth).exp() * (-m.mu_a * m.thickness_px(depth)).exp();
        let got = t.unscattered / n as f64;
        let se = (expected * (1.0 - expected) / n as f64).sqrt();
        assert!(
            (got - expected).abs() < 4.0 * se,
            "T {depth}: {got} against {expected} ± {se}"
        );
    }
}

#[test]
fn runs_are_deterministic_for_a_seed() {
    let m = SlabMedium::ISSUE_22;
    let a = simulate_slab(&m, 5.0, &run(20_000, 11));
    let b = simulate_slab(&m, 5.0, &run(20_000, 11));
    let c = simulate_slab(&m, 5.0, &run(20_000, 12));
    assert_eq!(a, b);
    assert_ne!(a.radial, c.radial);
}

#[test]
fn henyey_greenstein_sampler_has_its_moments() {
    // Stratified ξ: ⟨μ⟩ = g, ⟨P₂(μ)⟩ = g²; g = 0 is uniform on [−1, 1].
    for g in [0.0, 0.5, 0.9, -0.3] {
        let n = 100_000;
        let (mut m1, mut m2) = (0.0, 0.0);
        for k in 0..n {
            let mu = sample_hg_cosine(g, (k as f64 + 0.5) / n as f64);
            m1 += mu;
            m2 += 0.5 * (3.0 * mu * mu - 1.0);
        }
        let (m1, m2) = (m1 / n as f64, m2 / n as f64);
        assert!((m1 - g).abs() < 1e-3, "g {g}: <mu> {m1}");
        assert!((m2 - g * g).abs() < 2e-3, "g {g}: <P2> {m2}");
    }
    // g = 0: the CDF is linear.
    assert!((sample_hg_cosine(0.0, 0.25) + 0.5).abs() < 1e-12);
}

#[test]
fn free_flight_matches_the_lewis_moments() {
    for (mu_s, g, path) in [
        (4.0, 0.9, 2.0),
        (4.0, 0.9, 6.0),
        (4.0, 0.0, 1.0),
        (2.0, 0.6, 3.0),
    ] {
        let m = trace_fixed_path(mu_s, g, path, 100_000, 21);
        let (z, rho2) = (lewis_mean_z(mu_s, g, path), lewis_mean_rho2(mu_s, g, path));
        assert!(
            (m.mean_z - z).abs() < 4.0 * m.mean_z_stderr,
            "g {g}, s {path}: <z> {} against {z} ± {}",
            m.mean_z,
            m.mean_z_stderr
        );
        assert!(
            (m.mean_rho2 - rho2).abs() < 4.0 * m.mean_rho2_stderr,
            "g {g}, s {path}: <rho²> {} against {rho2} ± {}",
            m.mean_rho2,
            m.mean_rho2_stderr
        );
    }
}

#[test]
fn isotropic_slab_scatters_more_light_back_and_wider() {
    let forward = simulate_slab(&SlabMedium::ISSUE_22, 5.0, &run(50_000, 6));
    let iso = simulate_slab(
        &SlabMedium {
            g: 0.0,
            ..SlabMedium::ISSUE_22
        },
        5.0,
        &run(50_000, 6),
    );
    assert!(iso.reflected > 2.0 * forward.reflected);
    // Wider, though only a little: the light that gets through a thin
    // isotropic slab is what went nearly straight (1.34 against 1.19 px²).
    assert!(
        iso.mean_r2() > 1.05 * forward.mean_r2(),
        "<r²> {} vs {}",
        iso.mean_r2(),
        forward.mean_r2()
    );
    assert!(iso.transmitted() < 0.7 * forward.transmitted());
    // Isotropic scattering forgets the direction at every event: half of the
    // once-scattered light heads back up, so at T = 5 well over a third leaves
    // at the top (the diffusion estimate for a slab of 5 mean free paths: ~0.7).
    let r = iso.reflected / 50_000.0;
    assert!(r > 0.4 && r < 0.9, "isotropic reflectance {r}");
}

#[test]
fn psf_widens_with_depth_and_has_the_reported_widths() {
    let m = SlabMedium::ISSUE_22;
    let psfs: Vec<_> = [2.0, 5.0, 10.0, 15.0, 20.0]
        .iter()
        .map(|&t| monte_carlo_psf(&m, t, 32, &run(100_000, 7)))
        .collect();
    for pair in psfs.windows(2) {
        let (a, b) = (&pair[0], &pair[1]);
        assert!(
            b.kernel.second_moment_px2() > 1.5 * a.kernel.second_moment_px2(),
            "T {} -> {}: <r²> {} -> {}",
            a.depth_t,
            b.depth_t,
            a.kernel.second_moment_px2(),
            b.kernel.second_moment_px2()
        );
        assert!(b.kernel.fwhm_px() > a.kernel.fwhm_px());
        assert!(b.kernel.at(0, 0) < a.kernel.at(0, 0));
    }
    for p in &psfs {
        assert!((p.kernel.sum() - 1.0).abs() < 1e-9);
        // Azimuthal average: the kernel has the square's symmetries.
        for (dx, dy) in [(1, 0), (2, 1), (3, 2)] {
            let v = p.kernel.at(dx, dy);
            for w in [
                p.kernel.at(-dx, dy),
                p.kernel.at(dy, dx),
                p.kernel.at(-dy, -dx),
            ] {
                assert!(
                    (v - w).abs() <= 0.02 * v + 1e-6,
                    "T {}: {v} vs {w}",
                    p.depth_t
                );
            }
        }
    }
    // Issue 22 measured FWHM ≈ 1.1 px at T = 5 and ≈ 2.8 px at T = 15 with a
    // third-party code (we get 1.08 and 2.84 with 1e6 photons).
    let (w5, w15) = (psfs[1].kernel.fwhm_px(), psfs[3].kernel.fwhm_px());
    assert!((0.95..1.25).contains(&w5), "FWHM at T = 5: {w5}");
    assert!((2.5..3.2).contains(&w15), "FWHM at T = 15: {w15}");
}

#[test]
fn second_implementation_agrees() {
    for (g, depth) in [(0.9, 5.0), (0.9, 15.0), (0.0, 5.0)] {
        let m = SlabMedium {
            g,
            ..SlabMedium::ISSUE_22
        };
        let n = 100_000u64;
        let main = simulate_slab(&m, depth, &run(n, 8));
        let other = reference_slab(&m, depth, n, 9);
        let nf = n as f64;
        for (what, a, b) in [
            ("transmitted", main.transmitted() / nf, other.transmitted),
            ("reflected", main.reflected / nf, other.reflected),
        ] {
            // Binomial errors of both runs.
            let se = (2.0 * b * (1.0 - b) / nf).sqrt();
            assert!(
                (a - b).abs() < 4.0 * se + 1e-4,
                "g {g}, T {depth}: {what} {a} against {b} ± {se}"
            );
        }
        let se = other.mean_r2_stderr * 2f64.sqrt();
        assert!(
            (main.mean_r2() - other.mean_r2).abs() < 4.0 * se,
            "g {g}, T {depth}: <r²> {} against {} ± {se}",
            main.mean_r2(),
            other.mean_r2
        );
    }
}
