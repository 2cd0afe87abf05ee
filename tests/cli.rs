//! End-to-end tests of the `lamina` command line: `simulate` a small two-layer
//! scene (64x64, σ = 4/px, diagonal3, layers at T = 5 and 15), `solve` it, and
//! check what lands on disk — slices against the ground truth, the depth
//! profile, the thickness map, summary.json — and how bad input is refused.

use crate::common;

use std::path::Path;

use common::*;

/// Simulate the default scene into `root/cap` and return that path.
fn capture(root: &Path, extra: &[&str]) -> std::path::PathBuf {
    let cap = root.join("cap");
    simulate(&root.join("cache"), &cap, extra);
    cap
}

// ---------------------------------------------------------------------------
// 1–3: solving a simulated capture
// ---------------------------------------------------------------------------

#[test]
fn hfi_at_given_depths_writes_complete_results_and_recovers_the_top_layer() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let cap = capture(tmp.path(), &[]);

    // The capture itself: 18 pitches x 3 diagonal phases, truth for both layers.
    let manifest = read_json(&cap.join("manifest.json"));
    assert_eq!(manifest["format"], "lamina.capture/1");
    assert_eq!(
        (manifest["width"].as_u64(), manifest["height"].as_u64()),
        (Some(64), Some(64))
    );
    assert_eq!(manifest["frames"].as_array().unwrap().len(), 54);
    assert_eq!(
        f64s(
            &manifest["truth"]
                .as_array()
                .unwrap()
                .iter()
                .map(|t| t["depth_t"].clone())
                .collect()
        ),
        [5.0, 15.0]
    );
    assert_eq!(manifest["medium"]["sigma_per_px"].as_f64(), Some(4.0));

    let stdout = solve(&cache, &cap, &["--depths", "5,15", "--method", "hfi"]);
    let results = cap.join("results");
    assert_eq!(
        names(&results),
        [
            "slice_0.png",
            "slice_0.tiff",
            "slice_1.png",
            "slice_1.tiff",
            "slices.ome.tiff",
            "summary.json"
        ],
        "results/ holds exactly the slices and the summary (no temp files, no profile)"
    );
    for i in 0..2 {
        let (w, h, _) = read_image(&results.join(format!("slice_{i}.tiff")));
        assert_eq!((w, h), (64, 64));
        let png = std::fs::read(results.join(format!("slice_{i}.png"))).unwrap();
        assert!(
            png.starts_with(b"\x89PNG\r\n\x1a\n"),
            "slice_{i}.png is not a PNG"
        );
    }

    let summary = read_json(&results.join("summary.json"));
    assert_eq!(f64s(&summary["depths"]), [5.0, 15.0]);
    assert_eq!(summary["method"], "hfi");
    assert_eq!(summary["select"], "given");
    assert_eq!(
        summary["slices"],
        serde_json::json!(["slice_0.tiff", "slice_1.tiff"])
    );
    assert!(summary["seconds"].as_f64().unwrap() >= 0.0);
    // The medium the slices were solved with: the manifest's, Eq. 4, given.
    let medium = &summary["medium"];
    assert_eq!(medium["fitted"], false, "{medium}");
    assert_eq!(medium["depths_are_optical"], true, "{medium}");
    assert_eq!(medium["parameters"]["sigma_per_px"], 4.0, "{medium}");
    assert!(medium["parameters"].get("psf_family").is_none(), "{medium}");

    // Our own ZNCC of the written slices against the truth files agrees with the
    // summary's, and the top layer is recovered well.
    let top = slice_vs_truth(&cap, &results, 0, 0);
    let bottom = slice_vs_truth(&cap, &results, 1, 1);
    eprintln!("hfi: ZNCC top {top:.4}, bottom {bottom:.4}");
    assert!(
        (top - summary_zncc(&summary, 5.0)).abs() < 1e-3,
        "top {top} vs summary {summary}"
    );
    assert!(
        (bottom - summary_zncc(&summary, 15.0)).abs() < 1e-3,
        "bottom {bottom} vs summary {summary}"
    );
    // Measured 0.737 at 64x64 (the 32 px PSF disc spans half the grid); 0.908
    // at 128x128, see below. A zero slice scores 0, a swapped one far less.
    assert!(top >= 0.65, "hfi top-layer ZNCC {top} < 0.65");
    // The slices are not swapped: each matches its own layer better than the other.
    let top_vs_bottom_truth = slice_vs_truth(&cap, &results, 0, 1);
    eprintln!("hfi: slice 0 vs the T=15 truth {top_vs_bottom_truth:.4}");
    assert!(
        top > top_vs_bottom_truth + 0.3,
        "slice 0 matches layer 1 ({top_vs_bottom_truth}) about as well as layer 0 ({top})"
    );
    assert!(
        stdout.contains("ZNCC"),
        "solve prints the truth scores:\n{stdout}"
    );
}

#[test]
fn hfi_top_layer_zncc_reaches_0_85_at_128x128() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let cap = capture(tmp.path(), &["--size", "128x128"]);
    solve(&cache, &cap, &["--depths", "5,15", "--method", "hfi"]);
    let results = cap.join("results");
    let (w, h, _) = read_image(&results.join("slice_0.tiff"));
    assert_eq!((w, h), (128, 128));
    let top = slice_vs_truth(&cap, &results, 0, 0);
    eprintln!("hfi at 128x128: ZNCC top {top:.4}");
    // Measured 0.908.
    assert!(top >= 0.85, "hfi top-layer ZNCC {top} < 0.85 at 128x128");
    assert!((top - summary_zncc(&read_json(&results.join("summary.json")), 5.0)).abs() < 1e-3);
}

#[test]
fn model_method_recovers_the_bottom_layer_better_than_hfi() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let cap = capture(tmp.path(), &[]);
    let (hfi_dir, model_dir) = (tmp.path().join("hfi"), tmp.path().join("model"));
    let depths = ["--depths", "5,15"];
    solve(
        &cache,
        &cap,
        &[
            &depths[..],
            &["--method", "hfi", "--out", hfi_dir.to_str().unwrap()],
        ]
        .concat(),
    );
    solve(
        &cache,
        &cap,
        &[
            &depths[..],
            &["--method", "model", "--out", model_dir.to_str().unwrap()],
        ]
        .concat(),
    );
    assert!(!cap.join("results").exists(), "--out was ignored");

    let hfi = (
        slice_vs_truth(&cap, &hfi_dir, 0, 0),
        slice_vs_truth(&cap, &hfi_dir, 1, 1),
    );
    let model = (
        slice_vs_truth(&cap, &model_dir, 0, 0),
        slice_vs_truth(&cap, &model_dir, 1, 1),
    );
    eprintln!("hfi: {hfi:.4?}, model: {model:.4?}");
    let summary = read_json(&model_dir.join("summary.json"));
    assert_eq!(summary["method"], "model");
    assert!((model.1 - summary_zncc(&summary, 15.0)).abs() < 1e-3);
    assert!(
        model.1 > hfi.1 + 0.05,
        "model bottom ZNCC {} is not clearly above hfi's {}",
        model.1,
        hfi.1
    );
    // Measured 0.954–0.959 (the model inversion is not bit-reproducible) against hfi's 0.219.
    assert!(
        model.1 >= 0.93,
        "model bottom-layer ZNCC {} < 0.93",
        model.1
    );
    assert!(model.0 >= 0.99, "model top-layer ZNCC {} < 0.99", model.0);
}

/// `--thorough` (issue 19): the weaker penalty run to convergence reaches the
/// pipeline (summary.json's diagnostics say so) and sharpens the deep layer
/// without letting more of the top layer into it.
#[test]
fn thorough_model_inversion_sharpens_the_deep_layer() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let cap = capture(tmp.path(), &[]);
    let mut runs = Vec::new();
    for (name, extra) in [("default", &[][..]), ("thorough", &["--thorough"][..])] {
        let out = tmp.path().join(name);
        let mut args = vec!["--depths", "5,15", "--out", out.to_str().unwrap()];
        args.extend_from_slice(extra);
        solve(&cache, &cap, &args);
        let summary = read_json(&out.join("summary.json"));
        let diag = &summary["diagnostics"];
        let bottom = slice_vs_truth(&cap, &out, 1, 1);
        let crosstalk = summary["truth_zncc"][0]["crosstalk"].as_f64().unwrap();
        eprintln!(
            "{name}: bottom {bottom:.4}, crosstalk {crosstalk:.3}, μ {}, {} + {} iterations",
            diag["model_regularization"],
            diag["model_warm_up_iterations"],
            diag["model_iterations"]
        );
        runs.push((diag["model_regularization"].as_f64(), bottom, crosstalk));
    }
    let ((mu_default, bottom_default, xt_default), (mu_thorough, bottom_thorough, xt_thorough)) =
        (runs[0], runs[1]);
    assert_eq!((mu_default, mu_thorough), (Some(1e-3), Some(1e-5)));
    // Measured at 64²: 0.955 → 0.990, crosstalk 0.122 → 0.110.
    assert!(
        bottom_thorough >= bottom_default + 0.02,
        "bottom {bottom_default:.4} → {bottom_thorough:.4}"
    );
    assert!(
        xt_thorough <= xt_default + 0.005,
        "crosstalk {xt_default:.3} → {xt_thorough:.3}"
    );
    // It refines the model inversion only.
    let out = run(
        &cache,
        &[
            "solve",
            cap.to_str().unwrap(),
            "--method",
            "hfi",
            "--thorough",
            "-q",
        ],
    );
    assert_error(
        &out,
        "--thorough with hfi",
        &["--thorough", "--method model"],
    );
}

#[test]
fn paper_selection_writes_depth_profile_and_thickness() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let cap = capture(tmp.path(), &[]);
    solve(
        &cache,
        &cap,
        &["--select", "paper", "--method", "hfi", "--thickness"],
    );
    let results = cap.join("results");
    let files = names(&results);
    for f in [
        "depth_profile.json",
        "depth_profile.svg",
        "thickness.tiff",
        "thickness.png",
        "summary.json",
    ] {
        assert!(
            files.iter().any(|n| n == f),
            "{f} missing from results/: {files:?}"
        );
    }

    let profile = read_json(&results.join("depth_profile.json"));
    let candidates = f64s(&profile["candidates"]);
    assert_eq!(
        candidates.len(),
        381,
        "default candidates are 1.01:20.01:0.05"
    );
    assert!((candidates[0] - 1.01).abs() < 1e-9 && (candidates[380] - 20.01).abs() < 1e-9);
    assert_eq!(profile["score"].as_array().unwrap().len(), 381);
    assert_eq!(profile["method"], "paper");
    let selected = f64s(&profile["selected"]);
    assert!(!selected.is_empty(), "no depth selected");
    assert!(
        selected
            .iter()
            .all(|t| candidates.iter().any(|c| (c - t).abs() < 1e-9)),
        "selected {selected:?} off the grid"
    );

    let summary = read_json(&results.join("summary.json"));
    let depths = f64s(&summary["depths"]);
    assert_eq!(
        depths, selected,
        "the summary's depths are the selected ones"
    );
    assert_eq!(summary["select"], "paper");
    assert_eq!(summary["slices"].as_array().unwrap().len(), depths.len());
    for i in 0..depths.len() {
        assert!(
            files.contains(&format!("slice_{i}.tiff")) && files.contains(&format!("slice_{i}.png"))
        );
    }
    eprintln!(
        "paper selection: {selected:?}; truth_zncc {}",
        summary["truth_zncc"]
    );

    let svg = std::fs::read_to_string(results.join("depth_profile.svg")).unwrap();
    assert!(
        svg.starts_with("<svg") || svg.starts_with("<?xml"),
        "not an SVG: {}",
        &svg[..svg.len().min(80)]
    );
    assert!(svg.trim_end().ends_with("</svg>"));
    assert_eq!(
        svg.matches(r#"class="selected-depth""#).count(),
        selected.len()
    );

    let (w, h, t) = read_image(&results.join("thickness.tiff"));
    assert_eq!((w, h), (64, 64));
    assert!(t.iter().any(|v| v.is_finite()), "thickness map is all NaN");
    let png = std::fs::read(results.join("thickness.png")).unwrap();
    assert!(png.starts_with(b"\x89PNG\r\n\x1a\n"));
}

// ---------------------------------------------------------------------------
// 4: bad input
// ---------------------------------------------------------------------------

/// Run `solve` on `cap` and check it fails cleanly, mentioning `needles`, and
/// writes no results.
fn solve_fails(cache: &Path, cap: &Path, extra: &[&str], needles: &[&str]) -> String {
    let mut args = vec!["solve", cap.to_str().unwrap(), "-q"];
    args.extend_from_slice(extra);
    let out = run(cache, &args);
    let line = assert_error(&out, &args.join(" "), needles);
    assert!(
        !cap.join("results").exists(),
        "{}: a failed solve created results/",
        args.join(" ")
    );
    line
}

#[test]
fn unsupported_capture_format_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let cap = capture(tmp.path(), &[]);
    edit_manifest(&cap, |m| m["format"] = "lamina.capture/9".into());
    solve_fails(
        &cache,
        &cap,
        &["--depths", "5,15", "--method", "hfi"],
        &["unsupported capture format", "lamina.capture/9"],
    );
}

#[test]
fn missing_frame_file_is_named() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let cap = capture(tmp.path(), &[]);
    let manifest = read_json(&cap.join("manifest.json"));
    let file = manifest["frames"][20]["file"].as_str().unwrap().to_string();
    std::fs::remove_file(cap.join(&file)).unwrap();
    solve_fails(
        &cache,
        &cap,
        &["--depths", "5,15", "--method", "hfi"],
        &["missing", &file],
    );
}

#[test]
fn unknown_manifest_fields_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let pristine = capture(tmp.path(), &[]);

    let top = tmp.path().join("top");
    copy_dir(&pristine, &top);
    edit_manifest(&top, |m| m["widht"] = 64.into());
    solve_fails(
        &cache,
        &top,
        &["--depths", "5,15", "--method", "hfi"],
        &["manifest", "unknown field", "widht"],
    );

    let frame = tmp.path().join("frame");
    copy_dir(&pristine, &frame);
    edit_manifest(&frame, |m| m["frames"][3]["pitch"] = 4.into());
    solve_fails(
        &cache,
        &frame,
        &["--depths", "5,15", "--method", "hfi"],
        &["manifest", "unknown field", "pitch"],
    );

    // Free-form metadata is the one place anything goes.
    let meta = tmp.path().join("meta");
    copy_dir(&pristine, &meta);
    edit_manifest(&meta, |m| m["metadata"]["widht"] = 64.into());
    solve(&cache, &meta, &["--depths", "5,15", "--method", "hfi"]);
    assert!(meta.join("results/summary.json").exists());
}

#[test]
fn bad_solve_options_are_refused_before_anything_is_written() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let cap = capture(tmp.path(), &[]);
    let line = solve_fails(&cache, &cap, &["--depths", "0.5"], &["T = 0.5", "> 1"]);
    assert!(line.contains("T"), "{line}");
    solve_fails(&cache, &cap, &["--depths", "5,1"], &["T = 1", "> 1"]);
    solve_fails(
        &cache,
        &cap,
        &["--depths", "5,abc"],
        &["depth 'abc' is not a number"],
    );
    solve_fails(
        &cache,
        &cap,
        &["--method", "foo"],
        &["method 'foo'", "model", "hfi"],
    );
    solve_fails(
        &cache,
        &cap,
        &["--select", "foo"],
        &["selection 'foo'", "model", "paper"],
    );
    solve_fails(&cache, &cap, &["--lambda", "2"], &["lambda 2", "(0, 1)"]);
    solve_fails(&cache, &cap, &["--lambda", "0"], &["lambda 0", "(0, 1)"]);
    solve_fails(
        &cache,
        &cap,
        &["--candidates", "1:2"],
        &["candidates '1:2'"],
    );
    solve_fails(
        &cache,
        &cap,
        &["--select-pitch-stride", "0"],
        &["--select-pitch-stride", "at least 1"],
    );
    solve_fails(
        &cache,
        &cap,
        &["--warm-up-pitch-stride", "0"],
        &["--warm-up-pitch-stride", "at least 1"],
    );
    solve_fails(
        &cache,
        &cap,
        &["--medium", "fit", "--depths", "5,15"],
        &["--medium fit selects the depths itself", "--medium given"],
    );
    // Nothing at all was added to the capture.
    assert_eq!(names(&cap), ["frames", "manifest.json", "truth"]);
}

#[test]
fn solve_of_a_missing_directory_fails_and_creates_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let missing = tmp.path().join("no-such-capture");
    let out = run(
        &cache,
        &["solve", missing.to_str().unwrap(), "-q", "--depths", "5,15"],
    );
    assert_error(
        &out,
        "solve of a missing directory",
        &["missing", "no-such-capture", "manifest.json"],
    );
    assert!(
        !missing.exists(),
        "solve created the missing capture directory"
    );
}

#[test]
fn bad_simulate_arguments_are_refused_before_anything_is_written() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let out_dir = tmp.path().join("cap");
    let out = out_dir.to_str().unwrap();
    let cases: &[(&[&str], &[&str])] = &[
        (
            &["--layer", "builtin:3:notanumber"],
            &["depth 'notanumber'", "builtin:3:notanumber", "not a number"],
        ),
        (
            &["--layer", "builtin:notanid:5"],
            &["builtin texture 'notanid'"],
        ),
        (&["--layer", "builtin:3:0.5"], &["T = 0.5", "> 1"]),
        // No T: "builtin" is taken as the file name and 3 as the depth.
        (&["--layer", "builtin:3"], &["missing file", "builtin"]),
        (&["--size", "3x3"], &["size 3x3", "8x8"]),
        (&["--size", "64"], &["size '64' is not WxH"]),
        (&["--noise", "laplace:1"], &["noise 'laplace:1'"]),
        (&["--noise", "gaussian:-1"], &["noise 'gaussian:-1'"]),
        (&["--format", "jpeg"], &["frame format 'jpeg'"]),
        (&["--pitches", "1-5"], &["pitch 1 px"]),
    ];
    for (extra, needles) in cases {
        let mut args = vec!["simulate", "--out", out, "-q"];
        if !extra.contains(&"--size") {
            args.extend_from_slice(&["--size", SIZE]);
        }
        args.extend_from_slice(extra);
        let o = run(&cache, &args);
        assert_error(&o, &args.join(" "), needles);
        assert!(
            !out_dir.exists(),
            "{}: a failed simulate created its output directory",
            args.join(" ")
        );
    }
    // simulate refuses to overwrite an existing capture.
    simulate(&cache, &out_dir, &[]);
    let before = std::fs::read(out_dir.join("manifest.json")).unwrap();
    let o = run(
        &cache,
        &[
            "simulate", "--out", out, "-q", "--size", SIZE, "--sigma", "3",
        ],
    );
    assert_error(&o, "simulate over a capture", &["already holds a capture"]);
    assert_eq!(
        std::fs::read(out_dir.join("manifest.json")).unwrap(),
        before
    );
}

// ---------------------------------------------------------------------------
// 5: re-running and failing over earlier results
// ---------------------------------------------------------------------------

#[test]
fn rerunning_solve_replaces_the_results() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let cap = capture(tmp.path(), &[]);
    let results = cap.join("results");

    solve(&cache, &cap, &["--depths", "5,15", "--method", "hfi"]);
    let first_summary = read_json(&results.join("summary.json"));
    let first_slice = std::fs::read(results.join("slice_1.tiff")).unwrap();

    solve(&cache, &cap, &["--depths", "5,15", "--method", "model"]);
    let second = read_json(&results.join("summary.json"));
    assert_eq!(second["method"], "model");
    assert_eq!(f64s(&second["depths"]), [5.0, 15.0]);
    assert_ne!(
        std::fs::read(results.join("slice_1.tiff")).unwrap(),
        first_slice,
        "slice_1.tiff was not rewritten"
    );
    // The files on disk are the second run's, as the summary says.
    let bottom = slice_vs_truth(&cap, &results, 1, 1);
    assert!((bottom - summary_zncc(&second, 15.0)).abs() < 1e-3);
    assert!(
        (bottom - summary_zncc(&first_summary, 15.0)).abs() > 1e-3,
        "slice_1 still scores like the hfi run"
    );
    assert_eq!(
        names(&results),
        [
            "slice_0.png",
            "slice_0.tiff",
            "slice_1.png",
            "slice_1.tiff",
            "slices.ome.tiff",
            "summary.json"
        ],
        "no temp files are left behind"
    );
}

#[test]
fn rerunning_solve_with_fewer_depths_leaves_no_stale_files() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let cap = capture(tmp.path(), &[]);
    let results = cap.join("results");
    solve(
        &cache,
        &cap,
        &["--select", "paper", "--method", "hfi", "--thickness"],
    );
    solve(&cache, &cap, &["--depths", "4,6,15", "--method", "hfi"]);
    assert!(results.join("slice_2.tiff").exists());
    solve(&cache, &cap, &["--depths", "5,15", "--method", "hfi"]);
    assert_eq!(
        f64s(&read_json(&results.join("summary.json"))["depths"]),
        [5.0, 15.0]
    );
    assert_eq!(
        names(&results),
        [
            "slice_0.png",
            "slice_0.tiff",
            "slice_1.png",
            "slice_1.tiff",
            "slices.ome.tiff",
            "summary.json"
        ],
        "results/ should hold only what the last run wrote"
    );
}

#[test]
fn a_failed_solve_leaves_earlier_results_untouched() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let cap = capture(tmp.path(), &[]);
    let results = cap.join("results");
    solve(&cache, &cap, &["--depths", "5,15", "--method", "hfi"]);
    let snapshot = |dir: &Path| -> Vec<(String, Vec<u8>)> {
        names(dir)
            .into_iter()
            .map(|n| (n.clone(), std::fs::read(dir.join(&n)).unwrap()))
            .collect()
    };
    let before = snapshot(&results);
    assert!(before.iter().any(|(n, _)| n == "summary.json"));

    let cap_s = cap.to_str().unwrap();
    // Refused at the options, at the solver's parameter check, and while reading frames.
    for (args, needles) in [
        (vec!["solve", cap_s, "-q", "--depths", "0.5"], vec!["> 1"]),
        (
            vec!["solve", cap_s, "-q", "--method", "foo"],
            vec!["method 'foo'"],
        ),
        (
            vec!["solve", cap_s, "-q", "--depths", "5,15", "--sigma=-1"],
            vec!["sigma"],
        ),
    ] {
        let out = run(&cache, &args);
        assert_error(&out, &args.join(" "), &needles);
        assert!(
            snapshot(&results) == before,
            "{}: the earlier results changed",
            args.join(" ")
        );
    }
    let manifest = read_json(&cap.join("manifest.json"));
    let last = manifest["frames"].as_array().unwrap().last().unwrap()["file"]
        .as_str()
        .unwrap()
        .to_string();
    std::fs::remove_file(cap.join(&last)).unwrap();
    let out = run(
        &cache,
        &["solve", cap_s, "-q", "--depths", "5,15", "--method", "hfi"],
    );
    assert_error(&out, "solve with a missing frame", &[&last]);
    assert!(
        snapshot(&results) == before,
        "a solve failing on a missing frame changed the earlier results"
    );
}

// ---------------------------------------------------------------------------
// 6: demo
// ---------------------------------------------------------------------------

/// Make `dir` look like an earlier demo: a simulated capture whose manifest
/// carries the demo's note, with a marker file in its results/.
fn fake_earlier_demo(cache: &Path, dir: &Path) {
    simulate(cache, dir, &[]);
    edit_manifest(dir, |m| m["metadata"]["note"] = "lamina demo".into());
    std::fs::create_dir(dir.join("results")).unwrap();
    std::fs::write(dir.join("results/marker"), b"from the earlier demo").unwrap();
}

/// The demo at its default size (96 × 96), as a new user runs it (about 11 s
/// of release time on 2 cores). At 64 × 64 the automatic selection misses the
/// deep layer (T = 4.01 / 12.36), see the README's known failures.
#[test]
fn demo_runs_end_to_end_and_replaces_an_earlier_demo() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let dir = tmp.path().join("demo");
    fake_earlier_demo(&cache, &dir);
    let started = std::time::Instant::now();
    let stdout = run_ok(&cache, &["demo", "--out", dir.to_str().unwrap(), "-q"]);
    eprintln!("demo: {:.1} s", started.elapsed().as_secs_f64());
    assert!(stdout.contains("ZNCC"), "{stdout}");
    let results = dir.join("results");
    assert!(
        !results.join("marker").exists(),
        "the earlier demo was not replaced"
    );

    let manifest = read_json(&dir.join("manifest.json"));
    assert_eq!(manifest["metadata"]["note"], "lamina demo");
    assert_eq!(
        (
            manifest["metadata"]["noise"]["kind"].as_str(),
            manifest["metadata"]["noise"]["relative_std"].as_f64()
        ),
        (Some("gaussian"), Some(0.002)),
        "{manifest}"
    );
    let files = names(&results);
    for f in [
        "summary.json",
        "depth_profile.json",
        "depth_profile.svg",
        "thickness.tiff",
        "thickness.png",
    ] {
        assert!(
            files.iter().any(|n| n == f),
            "{f} missing from the demo's results/: {files:?}"
        );
    }
    let summary = read_json(&results.join("summary.json"));
    assert_eq!(summary["method"], "model");
    assert_eq!(summary["select"], "model");
    // Measured: T = 4.91 and 15.01, ZNCC 0.9995 and 0.948.
    let depths = f64s(&summary["depths"]);
    eprintln!(
        "demo depths {depths:?}; truth_zncc {}",
        summary["truth_zncc"]
    );
    assert_eq!(depths.len(), 2, "{depths:?}");
    assert!(
        (depths[0] - 5.0).abs() < 0.5 && (depths[1] - 15.0).abs() < 2.0,
        "{depths:?}"
    );
    assert!(
        summary_zncc(&summary, 5.0) > 0.95 && summary_zncc(&summary, 15.0) > 0.9,
        "{}",
        summary["truth_zncc"]
    );
    assert!((slice_vs_truth(&dir, &results, 0, 0) - summary_zncc(&summary, 5.0)).abs() < 1e-3);
    // Crosstalk (issue 19): each layer against the *other* slice, beyond what
    // the two truth layers share, from the files written.
    let truth_image = |k: usize| read_image(&dir.join(format!("truth/layer_{k}.tiff"))).2;
    let truths_shared = zncc(&truth_image(0), &truth_image(1));
    for (truth, other_slice) in [(0, 1), (1, 0)] {
        let reported = summary["truth_zncc"][truth]["crosstalk"]
            .as_f64()
            .expect("truth_zncc[].crosstalk");
        let ours = (slice_vs_truth(&dir, &results, other_slice, truth) - truths_shared).abs();
        assert!(
            (reported - ours).abs() < 1e-3,
            "crosstalk {reported} against {ours}"
        );
    }
    // The selection's evidence (issue 19): a misfit curve per selected depth,
    // the same in summary.json and the plot, and a warning on stdout exactly
    // when a depth is not pinned.
    let selection = &summary["selection"];
    let curves = selection["depths"].as_array().expect("summary.selection");
    assert_eq!(curves.len(), depths.len(), "{selection}");
    for (c, &d) in curves.iter().zip(&depths) {
        assert_eq!(c["depth"].as_f64(), Some(d), "{c}");
        let moved = f64s(&c["moved_to"]);
        assert!(moved.len() >= 5 && moved.contains(&d), "{c}");
        assert_eq!(f64s(&c["misfit"]).len(), moved.len(), "{c}");
    }
    let well = selection["well_determined"].as_bool().expect("a verdict");
    assert_eq!(
        well,
        curves.iter().all(|c| c["well_determined"] == true),
        "{selection}"
    );
    assert_eq!(stdout.contains("ill-determined"), !well, "{stdout}");
    let profile = read_json(&results.join("depth_profile.json"));
    assert_eq!(&profile["confidence"], &selection["depths"]);
    let svg = std::fs::read_to_string(results.join("depth_profile.svg")).unwrap();
    assert_eq!(svg.matches(r#"class="misfit-curve""#).count(), depths.len());
    assert!(svg.contains("How firmly the frames fix each selected depth"));
}

/// The confidence moves (issue 19): at 64² the search stopped at T = 4.21 /
/// 12.36 while its own scan fitted 12.86 better; now it moves on until every
/// depth's misfit curve is lowest at the selected depth. And the depths are
/// the truth's, T = 5 and 15 within 10 %: with the same penalty for both
/// layers the search's fits favoured the shallower pair 4.21 / 12.51.
#[test]
fn a_small_demo_finds_both_depths_where_its_own_refits_are_lowest() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let dir = tmp.path().join("demo64");
    run_ok(
        &cache,
        &[
            "demo",
            "--out",
            dir.to_str().unwrap(),
            "--size",
            "64x64",
            "-q",
        ],
    );
    let summary = read_json(&dir.join("results/summary.json"));
    let depths = f64s(&summary["depths"]);
    assert_eq!(depths.len(), 2, "{depths:?}");
    for (found, truth) in depths.iter().zip([5.0, 15.0]) {
        assert!(
            (found - truth).abs() <= 0.1 * truth,
            "T = {found} for the truth {truth} ({depths:?})"
        );
    }
    let curves = summary["selection"]["depths"]
        .as_array()
        .expect("summary.selection.depths");
    assert_eq!(curves.len(), 2, "{}", summary["selection"]);
    for c in curves {
        let depth = c["depth"].as_f64().unwrap();
        let (moved, misfit) = (f64s(&c["moved_to"]), f64s(&c["misfit"]));
        let at = moved
            .iter()
            .position(|&t| (t - depth).abs() < 1e-9)
            .expect("the selected depth is among the refits");
        assert!(
            misfit.iter().all(|&j| j >= misfit[at] * (1.0 - 1e-9)),
            "T = {depth}: a refit fits better ({moved:?}: {misfit:?})"
        );
    }
}

#[test]
fn demo_with_a_bad_size_keeps_an_earlier_demo() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let dir = tmp.path().join("demo");
    fake_earlier_demo(&cache, &dir);
    let before = names(&dir);
    let out = run(
        &cache,
        &[
            "demo",
            "--out",
            dir.to_str().unwrap(),
            "--size",
            "3x3",
            "-q",
        ],
    );
    assert_error(&out, "demo --size 3x3", &["size 3x3"]);
    assert!(
        dir.join("results/marker").exists(),
        "a demo refused for its arguments deleted the earlier demo"
    );
    assert_eq!(names(&dir), before);
}

#[test]
fn demo_refuses_an_existing_directory_that_is_not_a_demo() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");

    // A plain directory with someone's files.
    let plain = tmp.path().join("plain");
    std::fs::create_dir(&plain).unwrap();
    std::fs::write(plain.join("thesis.txt"), b"do not delete").unwrap();
    let out = run(
        &cache,
        &[
            "demo",
            "--out",
            plain.to_str().unwrap(),
            "--size",
            SIZE,
            "-q",
        ],
    );
    assert_error(
        &out,
        "demo over a plain directory",
        &["plain", "not an earlier demo"],
    );
    assert_eq!(names(&plain), ["thesis.txt"]);
    assert_eq!(
        std::fs::read(plain.join("thesis.txt")).unwrap(),
        b"do not delete"
    );

    // A capture made by `simulate` is not a demo either.
    let cap = capture(tmp.path(), &[]);
    let before = names(&cap);
    let out = run(
        &cache,
        &["demo", "--out", cap.to_str().unwrap(), "--size", SIZE, "-q"],
    );
    assert_error(
        &out,
        "demo over a simulated capture",
        &["not an earlier demo"],
    );
    assert_eq!(names(&cap), before);
}

// ---------------------------------------------------------------------------
// `lamina reproduce noise`: the noise table of issue 19
// ---------------------------------------------------------------------------

/// The noise table's given-depth columns (the automatic run is the Table-1
/// code `lamina reproduce table1` runs): one row per level, the scores the
/// solver's, so the top slice of a 1% capture is recognisable and a 20%
/// capture scores worse; the automatic columns say they were not run.
#[test]
fn reproduce_noise_prints_one_row_per_level_with_real_scores() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let out = run_ok(
        &cache,
        &[
            "reproduce",
            "noise",
            "--scenes",
            "2",
            "--size",
            "32",
            "--levels",
            "0.01,0.2",
            "--runs",
            "given",
            "-q",
        ],
    );
    let rows: Vec<Vec<&str>> = out
        .lines()
        .filter(|l| l.trim_start().starts_with(|c: char| c.is_ascii_digit()))
        .map(|l| l.split_whitespace().collect())
        .collect();
    assert_eq!(rows.len(), 2, "one row per level:\n{out}");
    assert_eq!((rows[0][0], rows[1][0]), ("1.0%", "20.0%"), "{out}");
    // Columns: noise, given top, given bottom, given crosstalk, found, auto
    // T1, auto T2, auto top, auto bottom, auto crosstalk, s/scene.
    let number = |row: &[&str], i: usize| -> f64 {
        row[i]
            .parse()
            .unwrap_or_else(|_| panic!("column {i} of {row:?} is not a number"))
    };
    for row in &rows {
        assert_eq!(row.len(), 11, "{row:?}");
        assert!((0.0..=1.0).contains(&number(row, 3)), "{row:?}");
        assert!(
            row[4..].iter().all(|c| *c == "-"),
            "auto was not run: {row:?}"
        );
    }
    let (clean_top, noisy_top) = (number(&rows[0], 1), number(&rows[1], 1));
    assert!(
        clean_top >= 0.9,
        "1% noise, depths given: top {clean_top}\n{out}"
    );
    assert!(
        noisy_top < clean_top,
        "20% noise scored the top layer {noisy_top}, 1% {clean_top}\n{out}"
    );
}

#[test]
fn reproduce_noise_refuses_levels_outside_0_to_1() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    for levels in ["0", "0.01,1.5", "-0.1"] {
        let out = run(
            &cache,
            &["reproduce", "noise", &format!("--levels={levels}"), "-q"],
        );
        assert_error(
            &out,
            &format!("--levels {levels}"),
            &["--levels", "between 0 and 1"],
        );
    }
}
