//! The Monte Carlo depth PSFs of the issue-22 slab (g = 0.9, μs = 4/px,
//! μa = 0.01/px): per depth, the FWHM, the second moment, the transmitted and
//! unscattered energy, against the Fermi–Eyges estimate and the reference MC.
//! `cargo run --release -p lamina-montecarlo --example psf_table [-- G PHOTONS]`
use lamina_montecarlo::analytic::fermi_eyges_mean_r2;
use lamina_montecarlo::reference::reference_slab;
use lamina_montecarlo::{KernelShape, SlabMedium, SlabRun, monte_carlo_psf};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let g: f64 = args.get(1).and_then(|v| v.parse().ok()).unwrap_or(0.9);
    let photons: u64 = args
        .get(2)
        .and_then(|v| v.parse().ok())
        .unwrap_or(1_000_000);
    let medium = SlabMedium {
        g,
        ..SlabMedium::ISSUE_22
    };
    println!(
        "g = {g}, mu_s = {}/px, mu_a = {}/px, {photons} photons per depth",
        medium.mu_s, medium.mu_a
    );
    println!(
        "| T | z px | FWHM radial px | FWHM pixel kernel px | <r²> px² | kernel <r²> (r ≤ 32) | Fermi–Eyges <r²> | reference MC <r²> | transmitted | unscattered | reflected | absorbed |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|");
    for t in [2.0, 5.0, 10.0, 15.0, 20.0] {
        let started = std::time::Instant::now();
        let psf = monte_carlo_psf(
            &medium,
            t,
            32,
            &SlabRun {
                photons,
                ..SlabRun::default()
            },
        );
        let secs = started.elapsed().as_secs_f64();
        let reference = reference_slab(&medium, t, photons / 4, 99);
        let tally = &psf.tally;
        let n = tally.photons as f64;
        println!(
            "| {t} | {:.3} | {:.2} | {:.2} | {:.3} | {:.3} | {:.3} | {:.3} ± {:.3} | {:.4} | {:.4} | {:.4} | {:.4} |  ({secs:.2} s)",
            medium.thickness_px(t),
            psf.radial_fwhm_px(),
            psf.kernel.fwhm_px(),
            tally.mean_r2(),
            psf.kernel.second_moment_px2(),
            fermi_eyges_mean_r2(medium.mu_s, medium.g, medium.thickness_px(t)),
            reference.mean_r2,
            reference.mean_r2_stderr,
            tally.transmitted() / n,
            tally.unscattered / n,
            tally.reflected / n,
            tally.absorbed / n,
        );
    }
}
