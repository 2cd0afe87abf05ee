//! Issue 20's measurement: does a non-negative model fit (`ModelOptions::
//! non_negative`, `lamina solve --non-negative`) cost accuracy? Two-layer
//! scenes at T = 5 and 15, the design's 54-frame protocol (pitches 3–20 ×
//! diagonal3), Gaussian noise 0.002, solved with σ = 4, q = 0.9 at the given
//! depths and automatically, once unconstrained and once non-negative. Scenes:
//! the natural textures of `lamina-montecarlo` (1/f noise, piecewise-smooth,
//! disc over gravel) rendered with the solver's own PSF and with Monte Carlo
//! slab PSFs (g = 0.9), and two built-in procedural pairs. Prints per scene
//! and setting the ZNCC of the top and bottom slices with their truths, the
//! crosstalk, and the most negative value of any slice relative to its mean.
//!
//! `cargo run --release -p lamina-solver --example non_negative -- [SIZE]`
use lamina_montecarlo::render::{LayeredScene, SceneLayer};
use lamina_montecarlo::textures::NaturalTexture;
use lamina_montecarlo::{PixelKernel, SlabMedium, SlabRun, monte_carlo_psf};
use lamina_solver::Medium;
use lamina_solver::experiments::{SimulatedCapture, simulate_textures};
use lamina_solver::metrics::zncc;
use lamina_solver::pattern::{CheckerPattern, PhaseScheme, default_pitches};
use lamina_solver::pipeline::{DepthChoice, Pipeline, SolveOptions, SolveOutput};
use lamina_solver::plane::Plane;
use lamina_solver::psf::depth_psf;
use lamina_solver::ratio::NoStore;
use lamina_solver::simulate::{Noise, add_noise};

/// A named scene: its frames and its two true layers.
type Scene = (String, Vec<(CheckerPattern, Plane)>, [Plane; 2]);

const DEPTHS: [f64; 2] = [5.0, 15.0];
const NOISE: Noise = Noise::Gaussian {
    relative_std: 0.002,
};

fn solve(
    frames: &[(CheckerPattern, Plane)],
    depths: DepthChoice,
    non_negative: bool,
) -> SolveOutput {
    let mut opts = SolveOptions {
        depths,
        ..SolveOptions::default()
    };
    opts.model.non_negative = non_negative;
    let mut p = Pipeline::new(Medium::new(0.9, 4.0), opts).expect("pipeline");
    for (pat, f) in frames {
        p.push(*pat, f.clone()).expect("frame");
    }
    p.finish(&NoStore, &|| false, &|_, _, _| {}).expect("solve")
}

/// `[top, bottom, crosstalk top→bottom truth, bottom→top truth]` of the
/// slices nearest to T = 5 and 15.
fn scores(out: &SolveOutput, truths: &[Plane; 2]) -> [f64; 4] {
    let nearest = |t: f64| {
        (0..out.depths.len())
            .min_by(|&a, &b| {
                (out.depths[a] - t)
                    .abs()
                    .total_cmp(&(out.depths[b] - t).abs())
            })
            .expect("a slice")
    };
    let (top, bottom) = (
        &out.slices[nearest(DEPTHS[0])],
        &out.slices[nearest(DEPTHS[1])],
    );
    [
        zncc(top, &truths[0]),
        zncc(bottom, &truths[1]),
        zncc(top, &truths[1]),
        zncc(bottom, &truths[0]),
    ]
}

/// The most negative value of any slice, relative to that slice's mean.
fn most_negative(out: &SolveOutput) -> f64 {
    out.slices
        .iter()
        .map(|s| {
            let mean = s.data.iter().map(|&v| v as f64).sum::<f64>() / s.data.len() as f64;
            let min = s.data.iter().copied().fold(f32::INFINITY, f32::min) as f64;
            min / mean.abs().max(1e-12)
        })
        .fold(f64::INFINITY, f64::min)
}

fn natural_scene(
    kernels: &[PixelKernel],
    top: NaturalTexture,
    bottom: NaturalTexture,
    size: usize,
    seed: u64,
) -> (Vec<(CheckerPattern, Plane)>, [Plane; 2]) {
    let plan = PhaseScheme::Diagonal3.plan(&default_pitches());
    let domain = size + 2 * LayeredScene::margin_for(32);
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
    add_noise(&mut rendered, NOISE, seed).expect("noise");
    (plan.iter().copied().zip(rendered).collect(), truths)
}

fn main() {
    let size: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(128);
    let analytic: Vec<PixelKernel> = DEPTHS
        .iter()
        .map(|&t| {
            let k = depth_psf(t, &Medium::new(0.9, 4.0)).expect("psf");
            PixelKernel {
                radius: k.radius,
                values: k.values.clone(),
            }
        })
        .collect();
    let slab = SlabMedium {
        g: 0.9,
        ..SlabMedium::ISSUE_22
    };
    let monte_carlo: Vec<PixelKernel> = DEPTHS
        .iter()
        .map(|&t| monte_carlo_psf(&slab, t, 32, &SlabRun::default()).kernel)
        .collect();
    let pairs = [
        (NaturalTexture::PiecewiseSmooth, NaturalTexture::Pink),
        (NaturalTexture::Pink, NaturalTexture::PiecewiseSmooth),
        (NaturalTexture::Pink, NaturalTexture::DiscOverGravel),
        (NaturalTexture::DiscOverGravel, NaturalTexture::Pink),
    ];
    let mut scenes: Vec<Scene> = Vec::new();
    for (physics, kernels) in [("analytic", &analytic), ("Monte Carlo", &monte_carlo)] {
        for (n, (top, bottom)) in pairs.iter().enumerate() {
            let (frames, truths) = natural_scene(kernels, *top, *bottom, size, 100 + 2 * n as u64);
            scenes.push((
                format!("{physics}: {} / {}", top.name(), bottom.name()),
                frames,
                truths,
            ));
        }
    }
    for (top, bottom) in [(2, 5), (1, 3)] {
        let SimulatedCapture { scene, frames } = simulate_textures(
            &[(top, DEPTHS[0]), (bottom, DEPTHS[1])],
            size,
            Medium::new(0.9, 4.0),
            PhaseScheme::Diagonal3,
            NOISE,
            1,
        )
        .expect("simulation");
        let truths = [
            scene.layers[0].radiance.clone(),
            scene.layers[1].radiance.clone(),
        ];
        scenes.push((format!("procedural {top} / {bottom}"), frames, truths));
    }
    println!(
        "{size}², 54 frames, noise 0.002, σ = 4, q = 0.9; ZNCC top / bottom (crosstalk t→b, b→t), min = most negative slice value / slice mean"
    );
    println!(
        "| scene | depths | unconstrained | min | non-negative | min | auto unconstrained (depths) | auto non-negative (depths) |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    let mut sums = [[0.0f64; 2]; 4];
    for (name, frames, truths) in &scenes {
        let given_free = solve(frames, DepthChoice::Given(DEPTHS.to_vec()), false);
        let given_nn = solve(frames, DepthChoice::Given(DEPTHS.to_vec()), true);
        let auto_free = solve(frames, DepthChoice::Auto, false);
        let auto_nn = solve(frames, DepthChoice::Auto, true);
        let cell = |out: &SolveOutput| {
            let s = scores(out, truths);
            format!("{:.3} / {:.3} ({:.2}, {:.2})", s[0], s[1], s[2], s[3])
        };
        let depths = |out: &SolveOutput| {
            out.depths
                .iter()
                .map(|t| format!("{t:.1}"))
                .collect::<Vec<_>>()
                .join(", ")
        };
        for (k, out) in [&given_free, &given_nn, &auto_free, &auto_nn]
            .iter()
            .enumerate()
        {
            let s = scores(out, truths);
            sums[k][0] += s[0];
            sums[k][1] += s[1];
        }
        println!(
            "| {name} | 5, 15 | {} | {:.2} | {} | {:.2} | {} ({}) | {} ({}) |",
            cell(&given_free),
            most_negative(&given_free),
            cell(&given_nn),
            most_negative(&given_nn),
            cell(&auto_free),
            depths(&auto_free),
            cell(&auto_nn),
            depths(&auto_nn),
        );
    }
    let n = scenes.len() as f64;
    println!(
        "| mean of {} scenes | | {:.3} / {:.3} | | {:.3} / {:.3} | | {:.3} / {:.3} | {:.3} / {:.3} |",
        scenes.len(),
        sums[0][0] / n,
        sums[0][1] / n,
        sums[1][0] / n,
        sums[1][1] / n,
        sums[2][0] / n,
        sums[2][1] / n,
        sums[3][0] / n,
        sums[3][1] / n,
    );
}
