//! Depth selection on scenes of photographs (issue 19): layers unlike the
//! built-in procedural textures, from images this project did not make
//! (scikit-image's sample data, see `photos`). A smooth top layer (the moon's
//! disc) over a fine texture pulled the search into a shallow basin: the
//! gradient penalty of its fits favours smoother, shallower slices.

use lamina_solver::experiments::{depths_found, simulate_planes, solve_capture};
use lamina_solver::pipeline::{Method, SolveOptions};
use lamina_solver::{Medium, pattern::PhaseScheme, simulate::Noise};

use crate::photos::photo;

/// Moon over brick, 64², the Table-1 protocol (σ = 24, full18, noise-free),
/// automatic depths. Before the search looked in other basins and re-searched
/// the valley without the penalty it returned T = 5.26 / 17.06 here (and
/// 1.56 / 9.56 at 96²), each depth sharp in its own curve.
#[test]
fn selection_finds_both_layers_of_the_moon_over_brick() {
    let size = 64;
    let cap = simulate_planes(
        &[
            (photo("moon.png", size), 5.0),
            (photo("brick.png", size), 15.0),
        ],
        Medium::new(0.9, 24.0),
        PhaseScheme::Full18,
        Noise::None,
        2016,
    )
    .unwrap();
    let opts = SolveOptions {
        method: Method::Hfi,
        ..SolveOptions::default()
    };
    let out = solve_capture(&cap, &opts).unwrap();
    eprintln!(
        "moon over brick: {:?}, other basin {}",
        out.depths, out.diagnostics["selection_other_basin"]
    );
    assert!(depths_found(&[5.0, 15.0], &out.depths), "{:?}", out.depths);
    let profile = out.profile.as_ref().unwrap();
    assert!(
        profile.ill_determined().is_none(),
        "{:?}",
        profile.ill_determined()
    );
    // The pair of the other basin fits worse than the one returned.
    let other = &out.diagnostics["selection_other_basin"];
    let chosen = out.diagnostics["selection_by_layer_count"][1]["misfit"]
        .as_f64()
        .unwrap();
    if let Some(m) = other["misfit"].as_f64() {
        assert!(m > chosen, "{other} against {chosen}");
    }
}

/// The photographs are what the tests say: the moon holds large smooth
/// regions (its disc), brick is finely textured. Measured as the share of
/// the variance a 9-px box blur keeps (96²): 0.45 for the moon, 0.03 for
/// brick.
#[test]
fn the_test_photographs_are_smooth_and_fine_as_described() {
    let low_share = |p: &lamina_solver::Plane| {
        let (w, h) = (p.width, p.height);
        let blurred = lamina_solver::Plane::from_fn(w, h, |x, y| {
            let mut s = 0.0;
            let mut n = 0.0;
            for yy in y.saturating_sub(4)..(y + 5).min(h) {
                for xx in x.saturating_sub(4)..(x + 5).min(w) {
                    s += p.get(xx, yy);
                    n += 1.0;
                }
            }
            s / n
        });
        let var = |v: &[f32]| {
            let m = v.iter().sum::<f32>() / v.len() as f32;
            v.iter().map(|x| (x - m) * (x - m)).sum::<f32>() / v.len() as f32
        };
        var(&blurred.data) / var(&p.data)
    };
    let moon = low_share(&photo("moon.png", 96));
    let brick = low_share(&photo("brick.png", 96));
    assert!(
        moon > 0.35 && brick < 0.1,
        "moon {moon:.2}, brick {brick:.2}"
    );
}
