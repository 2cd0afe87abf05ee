//! Scene files: the example parses, a good file with a PNG and a builtin
//! layer loads, and each bad case names its file and problem.

use std::path::Path;

use lamina_mock_hw::{BUILTIN_SIZE, MockRig, MockScene, SceneError};
use lamina_solver::Plane;

const GOOD: &str = r#"
[medium]
q = 0.8
sigma_per_px = 3.0
psf_radius_px = 8
[projector]
width = 40
height = 30
[[layer]]
image = "top.png"
depth_t = 4.0
[[layer]]
image = "builtin:5"
depth_t = 12.0
[camera]
read_noise_e = 3.5
[timing]
time_scale = 0.0
"#;

fn write_png(dir: &Path, name: &str) {
    // 20×15 ramp, maximum 3000 counts: scaled to [0, 1] and resampled.
    let plane = Plane::from_fn(20, 15, |x, y| 100.0 * (x + y) as f32 + 200.0);
    lamina_capture::write_png_u16(&dir.join(name), &plane).unwrap();
}

#[test]
fn a_good_file_loads_png_and_builtin_layers() {
    let dir = tempfile::tempdir().unwrap();
    write_png(dir.path(), "top.png");
    let path = dir.path().join("scene.toml");
    std::fs::write(&path, GOOD).unwrap();
    let s = MockScene::from_toml_file(&path).unwrap();
    assert_eq!(s.size(), (40, 30));
    assert_eq!(
        (s.medium.q, s.medium.sigma_per_px, s.medium.psf_radius_px),
        (0.8, 3.0, 8)
    );
    let truth = s.truth();
    assert_eq!(truth.len(), 2);
    assert_eq!((truth[0].depth_t, truth[1].depth_t), (4.0, 12.0));
    let top = &truth[0].radiance;
    assert_eq!((top.width, top.height), (40, 30));
    assert!((top.max() - 1.0).abs() < 1e-6, "scaled by the file's max");
    assert!(top.get(0, 0) < top.get(39, 29));
    assert_eq!(
        truth[1].radiance.data,
        lamina_solver::textures::texture(5, 40, 30).data
    );
    assert_eq!(s.camera.read_noise_e, 3.5);
    assert_eq!(s.camera.adc_bits, 12, "defaults fill the rest");
    assert_eq!(s.timing.time_scale, 0.0);
    assert_eq!(s.timing.readout_us, 5_000);
    let rig = MockRig::new(s, vec![]).unwrap();
    assert_eq!(rig.truth().len(), 2);
}

#[test]
fn the_example_scene_is_the_builtin_scene() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/two-layer.toml");
    let s = MockScene::from_toml_file(path).unwrap();
    let b = MockScene::builtin(BUILTIN_SIZE, BUILTIN_SIZE);
    assert_eq!(s.size(), (96, 96));
    assert_eq!(s.medium, b.medium);
    assert_eq!(s.camera, b.camera);
    assert_eq!(s.timing, b.timing);
    assert_eq!(s.stage, b.stage);
    assert_eq!(s.alignment, b.alignment);
    assert_eq!(s.projector_gamma, b.projector_gamma);
    for (a, b) in s.layers.iter().zip(&b.layers) {
        assert_eq!(a.depth_t, b.depth_t);
        assert_eq!(a.radiance, b.radiance);
    }
}

fn err(text: &str) -> SceneError {
    let dir = tempfile::tempdir().unwrap();
    write_png(dir.path(), "top.png");
    std::fs::write(dir.path().join("junk.png"), "not a png").unwrap();
    let path = dir.path().join("bad-scene.toml");
    std::fs::write(&path, text).unwrap();
    MockScene::from_toml_file(&path).unwrap_err()
}

#[test]
fn bad_files_name_the_problem() {
    let cases: Vec<(String, &str, &[&str])> = vec![
        (
            GOOD.replace("depth_t = 12.0", "depth_t = 1.0"),
            "scene_invalid",
            &["layer[1].depth_t", "must be > 1"],
        ),
        (
            GOOD.replace("top.png", "missing.png"),
            "scene_layer_image",
            &["layer[0].image", "missing.png", "no such file"],
        ),
        (
            GOOD.replace("top.png", "junk.png"),
            "scene_layer_image",
            &["layer[0].image", "junk.png"],
        ),
        (
            GOOD.replace("builtin:5", "builtin:15"),
            "scene_invalid",
            &["layer[1].image", "builtin:0 to builtin:14"],
        ),
        (
            GOOD.replace("psf_radius_px = 8", "psf_radius_px = 8\nspeed = 3"),
            "scene_syntax",
            &["unknown field", "speed"],
        ),
        (
            GOOD.replace("read_noise_e = 3.5", "read_nois_e = 3.5"),
            "scene_syntax",
            &["unknown field", "read_nois_e"],
        ),
        (
            format!("{GOOD}\n[lens]\nf = 3\n"),
            "scene_syntax",
            &["unknown field", "lens"],
        ),
        (
            GOOD.replace(
                "[medium]\nq = 0.8\nsigma_per_px = 3.0\npsf_radius_px = 8\n",
                "",
            ),
            "scene_syntax",
            &["missing field", "medium"],
        ),
        (
            GOOD.replace("sigma_per_px = 3.0\n", ""),
            "scene_syntax",
            &["missing field", "sigma_per_px"],
        ),
        (
            GOOD.replace("image = \"top.png\"\n", ""),
            "scene_syntax",
            &["missing field", "image"],
        ),
        (
            GOOD.replace("q = 0.8", "q = 1.5"),
            "scene_invalid",
            &["medium.q"],
        ),
        (
            GOOD.replace("width = 40", "width = 0"),
            "scene_invalid",
            &["projector.width"],
        ),
        (
            GOOD.replace("time_scale = 0.0", "time_scale = -2.0"),
            "scene_invalid",
            &["timing.time_scale"],
        ),
        (
            GOOD.replace("read_noise_e = 3.5", "adc_bits = 20"),
            "scene_invalid",
            &["camera.adc_bits"],
        ),
        (
            "[medium]\nq = 0.9\nsigma_per_px = 4.0\n".to_string(),
            "scene_invalid",
            &["layer", "at least one"],
        ),
        (
            GOOD.replace("depth_t = 4.0", "depth_t = \"deep\""),
            "scene_syntax",
            &["depth_t"],
        ),
    ];
    for (text, code, needles) in cases {
        let e = err(&text);
        let msg = e.to_string();
        assert_eq!(e.code(), code, "{msg}");
        assert!(!e.help().is_empty());
        if code != "scene_model" {
            assert!(msg.contains("bad-scene.toml"), "names the file: {msg}");
        }
        for n in needles {
            assert!(msg.contains(n), "{n:?} not in: {msg}");
        }
    }
    let e = MockScene::from_toml_file("/nonexistent/dir/scene.toml").unwrap_err();
    assert_eq!(e.code(), "scene_unreadable");
    assert!(e.to_string().contains("/nonexistent/dir/scene.toml"));
}

#[test]
fn inline_scenes_resolve_images_against_base_dir() {
    let dir = tempfile::tempdir().unwrap();
    write_png(dir.path(), "top.png");
    let s = MockScene::from_toml_str(GOOD, dir.path()).unwrap();
    assert_eq!(s.layers.len(), 2);
    let e = MockScene::from_toml_str(GOOD, "/nonexistent").unwrap_err();
    assert_eq!(e.code(), "scene_layer_image");
}

#[test]
fn a_rig_refuses_an_unrenderable_scene() {
    let mut s = MockScene::builtin(16, 16);
    s.layers.clear();
    assert_eq!(MockRig::new(s, vec![]).unwrap_err().code(), "scene_model");
    let mut s = MockScene::builtin(16, 16);
    s.layers[0].depth_t = 0.5;
    assert_eq!(MockRig::new(s, vec![]).unwrap_err().code(), "scene_model");
}
