//! The renderer against the solver's own forward model (Eq. 18–19) fed the
//! same kernel: the two implementations share only the pattern geometry, so
//! agreement pins the conventions (pattern origin and shift, blur in and out).
use lamina_montecarlo::PixelKernel;
use lamina_montecarlo::render::{LayeredScene, SceneLayer};
use lamina_solver::Medium;
use lamina_solver::forward::{ForwardModel, Layer, Scene};
use lamina_solver::pattern::CheckerPattern;
use lamina_solver::plane::Plane;
use lamina_solver::psf::depth_psf;

/// A slice that is constant near the edges (where mirror padding and the true
/// extension agree) with structure in the middle.
fn radiance(w: usize, h: usize, cx: f64, cy: f64) -> Plane {
    Plane::from_fn(w, h, |x, y| {
        let (dx, dy) = (x as f64 - cx, y as f64 - cy);
        let r2 = dx * dx + dy * dy;
        (0.5 + 0.4 * (-r2 / 30.0).exp() * (0.7 * dx).cos()) as f32
    })
}

#[test]
fn renders_what_the_solver_renders_with_its_own_kernel() {
    let (w, h, r) = (60usize, 52usize, 8usize);
    let mut medium = Medium::new(0.9, 2.0);
    medium.psf_radius_px = r;
    let depths = [2.0, 5.0];
    let m = LayeredScene::margin_for(r);
    let layers: Vec<SceneLayer> = depths
        .iter()
        .enumerate()
        .map(|(i, &t)| {
            let k = depth_psf(t, &medium).unwrap();
            SceneLayer {
                kernel: PixelKernel {
                    radius: k.radius,
                    values: k.values.clone(),
                },
                radiance: radiance(
                    w + 2 * m,
                    h + 2 * m,
                    (m + 20 + 15 * i) as f64,
                    (m + 26) as f64,
                ),
            }
        })
        .collect();
    let ours = LayeredScene::new(w, h, layers).unwrap();
    let scene = Scene {
        medium,
        layers: depths
            .iter()
            .enumerate()
            .map(|(i, &t)| Layer {
                depth_t: t,
                radiance: ours.truth(i),
            })
            .collect(),
    };
    let theirs = ForwardModel::new(&scene).unwrap();
    for pattern in [
        CheckerPattern {
            pitch_px: 3,
            shift_px: [0, 0],
        },
        CheckerPattern {
            pitch_px: 7,
            shift_px: [2, 5],
        },
        CheckerPattern {
            pitch_px: 11,
            shift_px: [7, 7],
        },
    ] {
        let a = ours.render(&pattern);
        let b = theirs.render(&pattern);
        let err = a
            .data
            .iter()
            .zip(&b.data)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        assert!(err < 1e-4 * b.max(), "{pattern:?}: max difference {err}");
        // And it is not trivially so: the frame has a pattern on it.
        assert!(a.max() - a.min() > 0.1);
    }
    assert!(LayeredScene::new(w + 1, h, vec![]).is_err());
}
