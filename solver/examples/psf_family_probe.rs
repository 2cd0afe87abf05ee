//! Scratch: how well the core-tail family fits Monte Carlo slab kernels.
use lamina_montecarlo::{KernelShape, SlabMedium, SlabRun, monte_carlo_psf};
use lamina_solver::Medium;
use lamina_solver::psf::{CoreTailPsf, PsfFamily, sample_psf};

fn main() {
    let args: Vec<f64> = std::env::args()
        .skip(1)
        .filter_map(|a| a.parse().ok())
        .collect();
    let g = args.first().copied().unwrap_or(0.9);
    let slab = SlabMedium {
        g,
        ..SlabMedium::ISSUE_22
    };
    let depths = [5.0, 15.0];
    let mc: Vec<_> = depths
        .iter()
        .map(|&t| {
            monte_carlo_psf(
                &slab,
                t,
                32,
                &SlabRun {
                    photons: 300_000,
                    ..SlabRun::default()
                },
            )
            .kernel
        })
        .collect();
    for (t, k) in depths.iter().zip(&mc) {
        let row: Vec<String> = (0..12).map(|dx| format!("{:.4}", k.at(dx, 0))).collect();
        println!(
            "MC T={t} fwhm {:.2} m2 {:.2}: {}",
            k.fwhm_px(),
            k.second_moment_px2(),
            row.join(" ")
        );
    }
    let mut best = (f64::INFINITY, None);
    for ci in 0..10 {
        let core_px = 0.2 + 0.1 * ci as f64;
        for gi in 0..8 {
            let growth = 0.5 + 0.2 * gi as f64;
            for wi in 0..6 {
                let tail_weight = 0.15 * wi as f64;
                for &tail_ratio in &[2.0, 3.0, 4.0, 6.0, 10.0] {
                    let c = CoreTailPsf {
                        core_px,
                        core_growth: growth,
                        tail_px: core_px * tail_ratio,
                        tail_growth: growth,
                        tail_weight,
                        weight_growth: 0.0,
                    };
                    let m = Medium {
                        psf_radius_px: 32,
                        ..Medium::new(0.9, 4.0)
                    }
                    .with_family(PsfFamily::CoreTail(c));
                    let mut err = 0.0;
                    for (t, k) in depths.iter().zip(&mc) {
                        let f = sample_psf(*t, &m).unwrap();
                        let (mut e, mut n) = (0.0, 0.0);
                        for (a, b) in f.values.iter().zip(&k.values) {
                            e += (a - b) * (a - b);
                            n += b * b;
                        }
                        err += e / n;
                    }
                    if err < best.0 {
                        best = (err, Some(c));
                    }
                }
            }
        }
    }
    // Then all six parameters by Nelder–Mead on the same error.
    let err_of = |c: CoreTailPsf| -> f64 {
        let m = Medium::new(0.9, 4.0).with_family(PsfFamily::CoreTail(c));
        depths
            .iter()
            .zip(&mc)
            .map(|(t, k)| {
                let f = sample_psf(*t, &m).unwrap();
                let (mut e, mut n) = (0.0, 0.0);
                for (a, b) in f.values.iter().zip(&k.values) {
                    e += (a - b) * (a - b);
                    n += b * b;
                }
                e / n
            })
            .sum()
    };
    let (x, v) = lamina_solver::medium_fit::nelder_mead(
        lamina_solver::medium_fit::encode(&best.1.unwrap()),
        [0.3, 0.3, 0.3, 0.3, 0.8, 0.4],
        1500,
        &mut |x| Ok(err_of(lamina_solver::medium_fit::decode(x))),
    )
    .unwrap();
    let best = (v, Some(lamina_solver::medium_fit::decode(&x)));
    println!(
        "medium {}",
        serde_json::to_string(
            &Medium::new(0.9, 4.0).with_family(PsfFamily::CoreTail(best.1.unwrap()))
        )
        .unwrap()
    );
    println!("best {:?}", best);
    let m = Medium::new(0.9, 4.0).with_family(PsfFamily::CoreTail(best.1.unwrap()));
    for t in depths {
        let k = sample_psf(t, &m).unwrap();
        let row: Vec<String> = (0..12).map(|dx| format!("{:.4}", k.at(dx, 0))).collect();
        println!(
            "fit T={t} fwhm {:.2} m2 {:.2}: {}",
            k.fwhm_px(),
            k.second_moment_px2(),
            row.join(" ")
        );
    }
}
