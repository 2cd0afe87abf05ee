//! Issue 22, "No depth at the edge": a depth on the first or last candidate of
//! the search is never returned as a layer. The scene's only layer lies beyond
//! the end of the candidate range, so the best fit pushes its depth onto the
//! last candidate.
use lamina_solver::Medium;
use lamina_solver::experiments::{simulate_textures, solve_capture};
use lamina_solver::pattern::PhaseScheme;
use lamina_solver::pipeline::SolveOptions;
use lamina_solver::psf::depth_grid;
use lamina_solver::simulate::Noise;

fn capture() -> lamina_solver::experiments::SimulatedCapture {
    simulate_textures(
        &[(2, 12.0)],
        48,
        Medium::new(0.9, 4.0),
        PhaseScheme::Diagonal3,
        Noise::None,
        1,
    )
    .unwrap()
}

fn options(max_candidate_t: f64, max_layers: usize) -> SolveOptions {
    let mut opts = SolveOptions {
        candidates: depth_grid(1.01, 8.01, 0.05).unwrap(),
        max_candidate_t,
        ..SolveOptions::default()
    };
    opts.model_selection.max_layers = max_layers;
    opts
}

#[test]
fn a_depth_pushed_onto_the_last_candidate_is_not_returned() {
    // The range cannot grow: the capture is reported as ill-fitted, and the
    // edge depth is not a layer.
    match solve_capture(&capture(), &options(8.01, 2)) {
        Ok(out) => {
            assert!(
                out.depths.iter().all(|&t| (t - 8.01).abs() > 0.025),
                "returned {:?}",
                out.depths
            );
            let ill = &out.diagnostics["selection_ill_fitted"];
            assert!(ill["edge_depths"][0].as_f64().unwrap() > 7.98, "{ill}");
            assert!(ill["message"].as_str().unwrap().contains("edge"));
        }
        Err(e) => {
            let msg = e.to_string();
            assert!(msg.contains("ill-fitted") && msg.contains("8.01"), "{msg}");
        }
    }
}

#[test]
fn the_range_is_widened_and_the_layer_found() {
    let out = solve_capture(&capture(), &options(16.01, 1)).unwrap();
    let widened = &out.diagnostics["selection_widened"];
    assert_eq!(widened["to"][1].as_f64().unwrap(), 15.01, "{widened}");
    assert!(widened["edge_depths"][0].as_f64().unwrap() > 7.98);
    assert!(out.diagnostics.get("selection_ill_fitted").is_none());
    assert_eq!(out.depths.len(), 1, "{:?}", out.depths);
    assert!((out.depths[0] - 12.0).abs() < 1.2, "{:?}", out.depths);
}

/// `DepthChoice::GivenRecordingSelection`: the slices are those of the
/// given depths, exactly as with `Given`, and what selection alone would
/// have chosen is on record in the diagnostics (a scan's tiles at the
/// depths chosen on its sample tiles).
#[test]
fn given_depths_recording_the_selection_recover_the_same_slices() {
    use lamina_solver::pipeline::DepthChoice;
    let capture = capture();
    let mut given = options(16.01, 1);
    given.depths = DepthChoice::Given(vec![10.0]);
    let mut recording = given.clone();
    recording.depths = DepthChoice::GivenRecordingSelection(vec![10.0]);
    let plain = solve_capture(&capture, &given).unwrap();
    let recorded = solve_capture(&capture, &recording).unwrap();
    assert_eq!(recorded.depths, [10.0]);
    assert_eq!(recorded.slices[0].data, plain.slices[0].data);
    assert!(plain.diagnostics.get("selection_alone").is_none());
    let alone: Vec<f64> =
        serde_json::from_value(recorded.diagnostics["selection_alone"].clone()).unwrap();
    // The scene's one layer is at T = 12.
    assert_eq!(alone.len(), 1, "{alone:?}");
    assert!((alone[0] - 12.0).abs() < 1.0, "{alone:?}");
}
