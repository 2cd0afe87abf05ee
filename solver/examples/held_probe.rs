//! Scratch (issue 22): the Eq. 19 misfit of the medium fit's shape search
//! ([`HeldDepthFit`]) for given media and depth pairs on a Monte Carlo scene.
//! `held_probe G ITER MEDIUM_JSON:T1,T2 ...`
use lamina_montecarlo::render::{LayeredScene, SceneLayer};
use lamina_montecarlo::textures::NaturalTexture;
use lamina_montecarlo::{SlabMedium, SlabRun, monte_carlo_psf};
use lamina_solver::Medium;
use lamina_solver::medium_fit::{HeldDepthFit, MediumFitOptions};
use lamina_solver::pattern::{PhaseScheme, default_pitches};
use lamina_solver::select::ModelSelection;
use lamina_solver::separate::StreamingSeparator;
use lamina_solver::simulate::{Noise, add_noise};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let g: f64 = args[0].parse().unwrap();
    let iters: usize = args[1].parse().unwrap();
    let slab = SlabMedium {
        g,
        ..SlabMedium::ISSUE_22
    };
    let kernels: Vec<_> = [5.0, 15.0]
        .iter()
        .map(|&t| monte_carlo_psf(&slab, t, 32, &SlabRun::default()).kernel)
        .collect();
    let size = 128;
    let plan = PhaseScheme::Diagonal3.plan(&default_pitches());
    let domain = size + 2 * LayeredScene::margin_for(32);
    let tex = [NaturalTexture::PiecewiseSmooth, NaturalTexture::Pink];
    let layers = kernels
        .into_iter()
        .zip(tex)
        .enumerate()
        .map(|(i, (kernel, t))| SceneLayer {
            kernel,
            radiance: t.render(domain, domain, 100 + i as u64),
        })
        .collect();
    let scene = LayeredScene::new(size, size, layers).unwrap();
    let mut rendered = scene.render_capture(&plan);
    add_noise(
        &mut rendered,
        Noise::Gaussian {
            relative_std: 0.002,
        },
        100,
    )
    .unwrap();
    let frames: Vec<_> = plan.iter().copied().zip(rendered).collect();
    let mut sep = StreamingSeparator::new();
    for (p, f) in &frames {
        sep.push(p, f).unwrap();
    }
    let direct: Vec<_> = sep
        .finish()
        .unwrap()
        .into_iter()
        .map(|s| s.direct)
        .collect();
    let crop: usize = std::env::var("CROP")
        .map(|v| v.parse().unwrap())
        .unwrap_or(64);
    let sel = ModelSelection {
        crop_px: crop,
        ..MediumFitOptions::default().selection
    };
    let fit = HeldDepthFit::new(&frames, &direct, &sel, iters);
    for a in &args[2..] {
        let (m, d) = a.rsplit_once(':').unwrap();
        let medium: Medium = serde_json::from_str(m).unwrap();
        let depths: Vec<f64> = d.split(',').map(|v| v.parse().unwrap()).collect();
        let t = std::time::Instant::now();
        let v = fit.misfit(&medium, &depths, &|| false).unwrap();
        println!(
            "{v:.4e} ({:.2} s) {depths:?} {m}",
            t.elapsed().as_secs_f64()
        );
    }
}
