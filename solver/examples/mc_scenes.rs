//! The solver on a physics it did not write (issues 19 and 22): two-layer
//! scenes whose frames are rendered with Monte Carlo slab PSFs
//! (`lamina-montecarlo`: Henyey–Greenstein `g`, `μs = 4/px`, `μa = 0.01/px`,
//! layers at `z = T/μs`, T = 5 and 15), natural textures (1/f noise,
//! piecewise-smooth, disc over gravel), the design's 54-frame protocol
//! (pitches 3–20 × diagonal3), Gaussian noise 0.002, solved with the medium an
//! operator would enter (σ = 4, q = 0.9): the depths given, and automatic.
//! Prints per scene the depths found, ZNCC of the slices nearest to T = 5 and
//! 15 with their truths, and the crosstalk (ZNCC of a slice with the *other*
//! layer's truth). `--analytic` renders the same scenes with the solver's own
//! PSF instead, as the baseline. `--fit` fits the medium to each capture
//! (`MediumChoice::Fit`, issue 22) before the automatic selection, and solves
//! the given depths with the fitted medium (as a scan reuses it); the fitted
//! depths are in the family's own units, so the slices are then matched to
//! the layers by order (shallowest = top, deepest = bottom) rather than by
//! their nearness to T = 5 and 15.
//!
//! `cargo run --release -p lamina-solver --example mc_scenes -- [SIZE] [G] [--analytic] [--fit]`
use lamina_montecarlo::render::{LayeredScene, SceneLayer};
use lamina_montecarlo::textures::NaturalTexture;
use lamina_montecarlo::{KernelShape, PixelKernel, SlabMedium, SlabRun, monte_carlo_psf};
use lamina_solver::Medium;
use lamina_solver::metrics::zncc;
use lamina_solver::pattern::{PhaseScheme, default_pitches};
use lamina_solver::pipeline::{
    DepthChoice, MediumChoice, Pipeline, SolveOptions, SolveOutput, Stage,
};
use lamina_solver::plane::Plane;
use lamina_solver::psf::depth_psf;
use lamina_solver::ratio::NoStore;
use lamina_solver::simulate::{Noise, add_noise};

const DEPTHS: [f64; 2] = [5.0, 15.0];
const SCENES: [(NaturalTexture, NaturalTexture); 4] = [
    (NaturalTexture::PiecewiseSmooth, NaturalTexture::Pink),
    (NaturalTexture::Pink, NaturalTexture::PiecewiseSmooth),
    (NaturalTexture::Pink, NaturalTexture::DiscOverGravel),
    (NaturalTexture::DiscOverGravel, NaturalTexture::Pink),
];

fn solve(
    frames: &[(lamina_solver::pattern::CheckerPattern, Plane)],
    depths: DepthChoice,
    medium: Medium,
    medium_choice: MediumChoice,
) -> SolveOutput {
    let opts = SolveOptions {
        depths,
        medium: medium_choice,
        ..SolveOptions::default()
    };
    let mut p = Pipeline::new(medium, opts).expect("pipeline");
    for (pat, f) in frames {
        p.push(*pat, f.clone()).expect("frame");
    }
    // Progress of the medium fit and the stages on stderr, with the time.
    let started = std::time::Instant::now();
    let last = std::sync::Mutex::new(None);
    p.finish(&NoStore, &|| false, &|stage, done, total| {
        let mut last = last.lock().expect("progress");
        if stage != Stage::Model && *last != Some((stage, done)) {
            *last = Some((stage, done));
            eprintln!(
                "  {:7.1} s {stage:?} {done}/{total}",
                started.elapsed().as_secs_f64()
            );
        }
    })
    .expect("solve")
}

/// ZNCC of the slice nearest to each true depth with each truth: `[i][j]` =
/// slice nearest to layer i against truth j; `by_order`: the shallowest and
/// the deepest slice instead.
fn scores(out: &SolveOutput, truths: &[Plane], by_order: bool) -> [[f64; 2]; 2] {
    let mut s = [[0.0; 2]; 2];
    for (i, &t) in DEPTHS.iter().enumerate() {
        let by_nearness = (0..out.depths.len())
            .min_by(|&a, &b| {
                (out.depths[a] - t)
                    .abs()
                    .total_cmp(&(out.depths[b] - t).abs())
            })
            .expect("a slice");
        let k = match (by_order, i) {
            (true, 0) => 0,
            (true, _) => out.depths.len() - 1,
            (false, _) => by_nearness,
        };
        for (j, truth) in truths.iter().enumerate() {
            s[i][j] = zncc(&out.slices[k], truth);
        }
    }
    s
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let analytic = args.iter().any(|a| a == "--analytic");
    let fit = args.iter().any(|a| a == "--fit");
    let nums: Vec<f64> = args.iter().filter_map(|a| a.parse().ok()).collect();
    // `--medium=<JSON>`: the operator's medium (default σ = 4, q = 0.9).
    let operator_medium: Medium = args
        .iter()
        .find_map(|a| a.strip_prefix("--medium="))
        .map(|j| serde_json::from_str(j).expect("--medium=<Medium JSON>"))
        .unwrap_or_else(|| Medium::new(0.9, 4.0));
    // `--scenes=N`: only the first N scenes.
    let n_scenes: usize = args
        .iter()
        .find_map(|a| a.strip_prefix("--scenes="))
        .map(|n| n.parse().expect("--scenes=N"))
        .unwrap_or(SCENES.len());
    let size = nums.first().copied().unwrap_or(128.0) as usize;
    let g = nums.get(1).copied().unwrap_or(0.9);
    let slab = SlabMedium {
        g,
        ..SlabMedium::ISSUE_22
    };
    let started = std::time::Instant::now();
    let kernels: Vec<PixelKernel> = DEPTHS
        .iter()
        .map(|&t| {
            if analytic {
                let k = depth_psf(t, &Medium::new(0.9, 4.0)).expect("psf");
                PixelKernel {
                    radius: k.radius,
                    values: k.values.clone(),
                }
            } else {
                monte_carlo_psf(&slab, t, 32, &SlabRun::default()).kernel
            }
        })
        .collect();
    println!(
        "{} PSFs{} (FWHM {:.2} / {:.2} px at T = 5 / 15, {:.1} s), {size}², 54 frames, noise 0.002, solved with {}",
        if analytic {
            "analytic (Eq. 4-5, σ = 4, q = 0.9)"
        } else {
            "Monte Carlo"
        },
        if analytic {
            String::new()
        } else {
            format!(" g = {g}, μs = 4/px, μa = 0.01/px")
        },
        kernels[0].fwhm_px(),
        kernels[1].fwhm_px(),
        started.elapsed().as_secs_f64(),
        if fit {
            "the medium fitted to each capture (given: σ = 4, q = 0.9); given depths solved with the fitted medium"
        } else {
            "σ = 4, q = 0.9"
        }
    );
    println!(
        "| scene (top / bottom) | given: top | given: bottom | given: crosstalk t→b / b→t | auto depths | auto: top | auto: bottom | auto: crosstalk t→b / b→t | ill-fitted | s |{}",
        if fit { " fitted medium | fit s |" } else { "" }
    );
    println!(
        "|---|---|---|---|---|---|---|---|---|---|{}",
        if fit { "---|---|" } else { "" }
    );
    let plan = PhaseScheme::Diagonal3.plan(&default_pitches());
    let margin = LayeredScene::margin_for(32);
    let domain = size + 2 * margin;
    // `--from=K`: start at scene K (0-based).
    let from: usize = args
        .iter()
        .find_map(|a| a.strip_prefix("--from="))
        .map(|n| n.parse().expect("--from=K"))
        .unwrap_or(0);
    for (n, (top, bottom)) in SCENES.iter().enumerate().take(n_scenes).skip(from) {
        let t0 = std::time::Instant::now();
        let seed = 100 + 2 * n as u64;
        let layers = vec![
            SceneLayer {
                kernel: kernels[0].clone(),
                radiance: top.render(domain, domain, seed),
            },
            SceneLayer {
                kernel: kernels[1].clone(),
                radiance: bottom.render(domain, domain, seed + 1),
            },
        ];
        let scene = LayeredScene::new(size, size, layers).expect("scene");
        let truths = [scene.truth(0), scene.truth(1)];
        let mut rendered = scene.render_capture(&plan);
        add_noise(
            &mut rendered,
            Noise::Gaussian {
                relative_std: 0.002,
            },
            seed,
        )
        .expect("noise");
        let frames: Vec<_> = plan.iter().copied().zip(rendered).collect();
        let (given, auto) = if fit {
            let auto = solve(
                &frames,
                DepthChoice::Auto,
                operator_medium,
                MediumChoice::Fit(Default::default()),
            );
            // The fitted medium reused, as a scan does.
            let given = solve(
                &frames,
                DepthChoice::Given(DEPTHS.to_vec()),
                auto.medium,
                MediumChoice::Given,
            );
            (given, auto)
        } else {
            (
                solve(
                    &frames,
                    DepthChoice::Given(DEPTHS.to_vec()),
                    operator_medium,
                    MediumChoice::Given,
                ),
                solve(
                    &frames,
                    DepthChoice::Auto,
                    operator_medium,
                    MediumChoice::Given,
                ),
            )
        };
        let (sg, sa) = (
            scores(&given, &truths, false),
            scores(&auto, &truths, fit && auto.depths.len() >= 2),
        );
        if let Some(f) = &auto.medium_fit {
            for t in &f.trials {
                if t.stage != "search" {
                    eprintln!(
                        "  trial {:7} misfit {:.4e} at {:?}: {}",
                        t.stage,
                        t.misfit,
                        t.depths,
                        serde_json::to_string(&t.medium.psf_family).unwrap_or_default()
                    );
                }
            }
        }
        let fitted = auto
            .medium_fit
            .as_ref()
            .map(|f| {
                format!(
                    " {} | {:.1} |",
                    serde_json::to_string(&f.medium.psf_family).unwrap_or_default(),
                    f.seconds
                )
            })
            .unwrap_or_default();
        let depths: Vec<String> = auto.depths.iter().map(|t| format!("{t:.2}")).collect();
        let ill = auto
            .diagnostics
            .get("selection_ill_fitted")
            .map(|v| v.to_string())
            .unwrap_or_else(|| "-".into());
        println!(
            "| {} / {} | {:.3} | {:.3} | {:.3} / {:.3} | {} | {:.3} | {:.3} | {:.3} / {:.3} | {ill} | {:.0} |{fitted}",
            top.name(),
            bottom.name(),
            sg[0][0],
            sg[1][1],
            sg[0][1],
            sg[1][0],
            depths.join(", "),
            sa[0][0],
            sa[1][1],
            sa[0][1],
            sa[1][0],
            t0.elapsed().as_secs_f64()
        );
    }
}
