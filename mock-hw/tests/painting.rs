//! The mock painting: the camera renders the window under the stage (or
//! the window handle) through the forward model of the painting around it;
//! whole-pixel moves shift the content, half-pixel moves interpolate; the
//! ground truth is the window and the whole painting is there to score a
//! mosaic; the built-in painting has its size and registers unambiguously;
//! painting scene files load and their mistakes are named.

use std::sync::Arc;

use crate::common;

use common::*;
use lamina_drivers::Pattern;
use lamina_mock_hw::{BUILTIN_SIZE, CameraModel, MockRig, MockScene, MockTarget, SceneError};
use lamina_solver::Plane;
use lamina_solver::forward::{ForwardModel, Layer, Scene};
use lamina_solver::pattern::CheckerPattern;
use rustfft::FftPlanner;
use rustfft::num_complex::Complex;

/// The built-in paintings' scale.
const PX_PER_MM: f64 = 10.0;
/// Field of view of the small test painting, px.
const W: usize = 24;
const H: usize = 16;

/// The built-in painting for a 24 × 16 field (84 × 48 px, 8.4 × 4.8 mm),
/// PSF radius 4, never waiting, noiseless, `background` beyond its edge.
fn painting_scene(background: f32) -> MockScene {
    let mut s = MockScene::builtin_painting(W as u32, H as u32);
    s.medium.psf_radius_px = 4;
    s.timing.time_scale = 0.0;
    s.camera = CameraModel::noiseless();
    s.painting.as_mut().unwrap().background = background;
    s
}

fn painting_rig(background: f32) -> MockRig {
    MockRig::new(painting_scene(background), Vec::new()).unwrap()
}

/// Written out independently of the crate: the window of `p` whose pixel
/// `(margin, margin)` is centred on painting coordinate `origin + ½`,
/// bilinear between pixel centres, `bg` beyond the painting.
fn window(p: &Plane, origin: [f64; 2], margin: usize, w: usize, h: usize, bg: f32) -> Plane {
    let at = |x: f64, y: f64| -> f64 {
        if x >= 0.0 && y >= 0.0 && x < p.width as f64 && y < p.height as f64 {
            f64::from(p.get(x as usize, y as usize))
        } else {
            f64::from(bg)
        }
    };
    Plane::from_fn(w + 2 * margin, h + 2 * margin, |u, v| {
        let sx = origin[0] + u as f64 - margin as f64;
        let sy = origin[1] + v as f64 - margin as f64;
        let (x0, y0) = (sx.floor(), sy.floor());
        let (fx, fy) = (sx - x0, sy - y0);
        ((1.0 - fx) * (1.0 - fy) * at(x0, y0)
            + fx * (1.0 - fy) * at(x0 + 1.0, y0)
            + (1.0 - fx) * fy * at(x0, y0 + 1.0)
            + fx * fy * at(x0 + 1.0, y0 + 1.0)) as f32
    })
}

/// What the camera should see under `pattern` with the stage at `xy_mm`:
/// the forward model of the painting around the window (grown by the PSF
/// radius `r`, the pattern shifted by `r` to stay on the projector), the
/// middle kept.
fn expected(scene: &MockScene, xy_mm: [f64; 2], pattern: &Pattern) -> Plane {
    let r = scene.medium.psf_radius_px;
    let (w, h) = (scene.size().0 as usize, scene.size().1 as usize);
    let origin = [xy_mm[0] * PX_PER_MM, xy_mm[1] * PX_PER_MM];
    let bg = scene.painting.as_ref().unwrap().background;
    let grown = Scene {
        medium: scene.medium,
        layers: scene
            .layers
            .iter()
            .map(|l| Layer {
                depth_t: l.depth_t,
                radiance: window(&l.radiance, origin, r, w, h, bg),
            })
            .collect(),
    };
    let model = ForwardModel::new(&grown).unwrap();
    let ri = r as i64;
    let full = match pattern {
        Pattern::Checker(c) => model.render(&CheckerPattern {
            pitch_px: c.pitch_px,
            shift_px: [c.shift_px[0] + ri, c.shift_px[1] + ri],
        }),
        Pattern::White => model.render_uniform(1.0),
        Pattern::Raster { pixels, .. } => {
            let illumination = Plane::from_fn(w + 2 * r, h + 2 * r, |x, y| {
                let inside = (r..r + w).contains(&x) && (r..r + h).contains(&y);
                if inside {
                    f32::from(pixels[(y - r) * w + x - r]) / 255.0
                } else {
                    0.0
                }
            });
            model.render_illumination(&illumination).unwrap()
        }
        Pattern::Black => Plane::zeros(w + 2 * r, h + 2 * r),
    };
    full.crop(r, r, w, h)
}

/// `max |a − b| / max |b|`.
fn relative_error(a: &Plane, b: &Plane) -> f32 {
    assert_eq!((a.width, a.height), (b.width, b.height));
    let scale = b.data.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    a.data
        .iter()
        .zip(&b.data)
        .fold(0.0f32, |m, (x, y)| m.max((x - y).abs()))
        / scale
}

fn mm(px: [f64; 2]) -> [f64; 2] {
    [px[0] / PX_PER_MM, px[1] / PX_PER_MM]
}

#[test]
fn a_frame_at_a_stage_position_is_the_forward_model_of_the_painting_there() {
    let rig = painting_rig(0.0);
    let scene = rig.scene().clone();
    let mut stage = rig.stage();
    stage.home().unwrap();
    let at = [1.23, 0.57]; // (12.3, 5.7) px: between pixels on both axes
    stage.move_to(at).unwrap();
    assert_eq!(rig.window().position_mm(), at);
    let (mut p, mut c) = open(&rig, 4_000);
    let raster: Vec<u8> = (0..W * H).map(|i| ((i * 37) % 256) as u8).collect();
    let raster = Pattern::Raster {
        width: W as u32,
        height: H as u32,
        pixels: raster.into(),
    };
    for pattern in [checker(3, 1), checker(8, 5), Pattern::White, raster] {
        let want = expected(&scene, at, &pattern);
        let got = rig.render(&pattern).unwrap();
        assert_eq!((got.width, got.height), (W, H));
        let err = relative_error(&got, &want);
        assert!(err < 1e-5, "{pattern:?}: relative error {err}");
        let frame = shot(p.as_mut(), c.as_mut(), &pattern);
        assert_eq!((frame.width, frame.height), (W as u32, H as u32));
        assert_eq!(frame.pixels, adu(&got, 4_000, 1.0), "{pattern:?}");
    }
    // Not the window rendered as an isolated object (mirrored at its edge):
    // the same in the middle, different within the PSF radius of the edge,
    // where light from the painting around comes in.
    let isolated = ForwardModel::new(&Scene {
        medium: scene.medium,
        layers: scene.window_truth(at),
    })
    .unwrap()
    .render_uniform(1.0);
    let white = rig.render(&Pattern::White).unwrap();
    let r = scene.medium.psf_radius_px;
    let middle = |p: &Plane| p.crop(r, r, W - 2 * r, H - 2 * r);
    assert!(relative_error(&middle(&white), &middle(&isolated)) < 1e-5);
    assert!(relative_error(&white, &isolated) > 1e-3);
}

#[test]
fn whole_pixel_moves_shift_the_frame_by_whole_pixels() {
    let rig = painting_rig(0.0);
    let mut stage = rig.stage();
    stage.home().unwrap();
    let (mut p, mut c) = open(&rig, 4_000);
    let (kx, ky) = (3usize, 2usize);
    let p0 = [1.0, 0.5];
    let p1 = [p0[0] + kx as f64 / PX_PER_MM, p0[1] + ky as f64 / PX_PER_MM];
    let mut at = |xy: [f64; 2]| {
        stage.move_to(xy).unwrap();
        let frame = shot(p.as_mut(), c.as_mut(), &Pattern::White);
        (
            rig.render(&Pattern::White).unwrap(),
            frame.pixels,
            rig.known_scene().unwrap(),
        )
    };
    let (a, frame_a, truth_a) = at(p0);
    let (b, frame_b, truth_b) = at(p1);
    assert!(relative_error(&a, &b) > 0.01, "the content moved");
    let scale = a.max();
    let mut equal_counts = 0;
    for y in 0..H - ky {
        for x in 0..W - kx {
            let (va, vb) = (a.get(x + kx, y + ky), b.get(x, y));
            assert!(
                (va - vb).abs() <= 1e-5 * scale,
                "({x}, {y}): {vb} vs {va} shifted"
            );
            let (ca, cb) = (frame_a[(y + ky) * W + x + kx], frame_b[y * W + x]);
            assert!(ca.abs_diff(cb) <= 1, "counts ({x}, {y}): {cb} vs {ca}");
            equal_counts += usize::from(ca == cb);
        }
    }
    assert!(
        equal_counts * 10 >= 9 * (W - kx) * (H - ky),
        "{equal_counts}"
    );
    // The truth moves exactly.
    for (la, lb) in truth_a.layers.iter().zip(&truth_b.layers) {
        for y in 0..H - ky {
            for x in 0..W - kx {
                assert_eq!(lb.radiance[y * W + x], la.radiance[(y + ky) * W + x + kx]);
            }
        }
    }
}

#[test]
fn half_pixel_moves_give_the_bilinear_result() {
    let rig = painting_rig(0.0);
    let window = rig.window();
    let pattern = checker(5, 2);
    let at = |px: [f64; 2]| {
        window.set_position_mm(mm(px));
        (
            rig.render(&pattern).unwrap(),
            rig.known_scene().unwrap().layers,
        )
    };
    let (a, ta) = at([10.0, 5.0]);
    let (b, tb) = at([11.0, 5.0]);
    let (c, tc) = at([10.0, 6.0]);
    let (d, td) = at([11.0, 6.0]);
    let (half_x, thx) = at([10.5, 5.0]);
    let (half_xy, thxy) = at([10.5, 5.5]);
    let (quarter, tq) = at([10.25, 5.0]);
    for i in 0..2 {
        for j in 0..W * H {
            let (va, vb) = (f64::from(ta[i].radiance[j]), f64::from(tb[i].radiance[j]));
            let (vc, vd) = (f64::from(tc[i].radiance[j]), f64::from(td[i].radiance[j]));
            assert_eq!(thx[i].radiance[j], (0.5 * va + 0.5 * vb) as f32);
            assert_eq!(tq[i].radiance[j], (0.75 * va + 0.25 * vb) as f32);
            let mean4 = 0.25 * (va + vb + vc + vd);
            assert!((f64::from(thxy[i].radiance[j]) - mean4).abs() < 1e-6);
        }
    }
    // The forward model is linear in the layers, and the pattern stays on
    // the projector: the frames interpolate the same way.
    let blend = |planes: &[(&Plane, f32)]| {
        Plane::from_fn(W, H, |x, y| {
            planes.iter().map(|(p, k)| k * p.get(x, y)).sum()
        })
    };
    assert!(relative_error(&half_x, &blend(&[(&a, 0.5), (&b, 0.5)])) < 1e-5);
    assert!(relative_error(&quarter, &blend(&[(&a, 0.75), (&b, 0.25)])) < 1e-5);
    let four = blend(&[(&a, 0.25), (&b, 0.25), (&c, 0.25), (&d, 0.25)]);
    assert!(relative_error(&half_xy, &four) < 1e-5);
    assert!(relative_error(&half_x, &a) > 1e-3, "half a pixel shows");
}

#[test]
fn the_camera_reports_the_window_and_the_rig_the_whole_painting() {
    let rig = painting_rig(0.25);
    let painting = rig.painting_truth().unwrap();
    assert_eq!(painting.len(), 2);
    for l in painting {
        assert_eq!((l.radiance.width, l.radiance.height), (84, 48));
    }
    assert_eq!(rig.truth().len(), 2);
    let camera = rig.camera();
    let window = rig.window();
    window.set_position_mm([2.0, 1.0]); // (20, 10) px
    let known = rig.known_scene().unwrap();
    assert_eq!(camera.known_scene(), Some(known.clone()));
    assert_eq!(known.medium.psf_radius_px, 4);
    for (k, l) in known.layers.iter().zip(painting) {
        assert_eq!((k.width, k.height, k.depth_t), (W, H, l.depth_t));
        assert_eq!(k.radiance, l.radiance.crop(20, 10, W, H).data);
    }
    assert_eq!(
        rig.window_truth()[1].radiance.data,
        known.layers[1].radiance
    );
    // Partly beyond the painting's top-left corner: background there.
    window.set_position_mm([-0.5, -0.3]); // (-5, -3) px
    let known = camera.known_scene().unwrap();
    for (k, l) in known.layers.iter().zip(painting) {
        for y in 0..H {
            for x in 0..W {
                let want = if x < 5 || y < 3 {
                    0.25
                } else {
                    l.radiance.get(x - 5, y - 3)
                };
                assert_eq!(k.radiance[y * W + x], want, "({x}, {y})");
            }
        }
    }
    // Wholly beyond: two layers of radiance 0.25 under white light, 0.5.
    window.set_position_mm([100.0, -40.0]);
    let far = rig.render(&Pattern::White).unwrap();
    assert!(
        far.data.iter().all(|&v| (v - 0.5).abs() < 1e-4),
        "{}",
        far.min()
    );
    // Behind the white reference nothing is known.
    rig.set_target(MockTarget::WhiteSurface { albedo: 0.8 });
    assert_eq!(camera.known_scene(), None);
    assert_eq!(rig.known_scene(), None);
}

#[test]
fn the_window_handle_drives_the_camera_without_the_stage() {
    let rig = painting_rig(0.0);
    let scene = rig.scene().clone();
    let (mut p, mut c) = open(&rig, 4_000);
    let window = rig.window();
    let at = [3.05, 1.72];
    // Another thread (a real stage's driver) sets it.
    let driver = window.clone();
    std::thread::spawn(move || driver.set_position_mm(at))
        .join()
        .unwrap();
    assert_eq!(window.position_mm(), at);
    assert_eq!(rig.window().position_mm(), at, "every handle is the same");
    let frame = shot(p.as_mut(), c.as_mut(), &Pattern::White);
    let want = expected(&scene, at, &Pattern::White);
    let got = rig.render(&Pattern::White).unwrap();
    assert!(relative_error(&got, &want) < 1e-5);
    assert_eq!(frame.pixels, adu(&got, 4_000, 1.0));
    let known = c.known_scene().unwrap();
    assert_eq!(
        known.layers[0].radiance,
        scene.window_truth(at)[0].radiance.data
    );
    // The mock stage never moved ...
    let mut stage = rig.stage();
    let pos = stage.position().unwrap();
    assert_eq!((pos.xy_mm, pos.homed), (scene.stage.power_on_mm(), false));
    // ... and when it does, it takes the window along.
    stage.home().unwrap();
    assert_eq!(window.position_mm(), [0.0, 0.0]);
    stage.move_to([0.7, 0.3]).unwrap();
    assert_eq!(window.position_mm(), [0.7, 0.3]);
}

#[test]
fn a_frame_shows_the_window_where_its_exposure_was_triggered() {
    let rig = painting_rig(0.0);
    let (mut p, mut c) = open(&rig, 4_000);
    let window = rig.window();
    let pattern = checker(4, 0);
    window.set_position_mm([1.0, 1.0]);
    p.show(&pattern, T).unwrap();
    let at_show = rig.render(&pattern).unwrap();
    window.set_position_mm([2.5, 1.5]);
    c.trigger().unwrap();
    // Moving on before the grab does not change the exposed frame.
    window.set_position_mm([4.0, 2.0]);
    let frame = c.grab(T).unwrap();
    window.set_position_mm([2.5, 1.5]);
    let at_trigger = rig.render(&pattern).unwrap();
    assert_eq!(frame.pixels, adu(&at_trigger, 4_000, 1.0));
    assert_ne!(frame.pixels, adu(&at_show, 4_000, 1.0));
    // The next trigger, still at (2.5, 1.5), sees the same pattern there.
    c.trigger().unwrap();
    assert_eq!(c.grab(T).unwrap().pixels, frame.pixels);
}

#[test]
fn the_render_cache_holds_the_current_window_only() {
    let rig = painting_rig(0.0);
    let window = rig.window();
    let patterns = [checker(3, 0), checker(6, 2), Pattern::White];
    window.set_position_mm([0.0, 0.0]);
    let first = rig.render(&patterns[0]).unwrap();
    assert!(Arc::ptr_eq(&first, &rig.render(&patterns[0]).unwrap()));
    for i in 0..12 {
        window.set_position_mm([0.37 * i as f64, 0.21 * i as f64]);
        for p in &patterns {
            rig.render(p).unwrap();
        }
        assert_eq!(rig.rendered_patterns(), patterns.len(), "position {i}");
    }
    window.set_position_mm([0.0, 0.0]);
    let again = rig.render(&patterns[0]).unwrap();
    assert_eq!(rig.rendered_patterns(), 1);
    assert!(!Arc::ptr_eq(&first, &again));
    assert_eq!(*first, *again, "rendering is deterministic");
}

#[test]
fn a_scene_that_is_not_a_painting_ignores_the_window() {
    let rig = rig(false, "");
    assert!(rig.painting_truth().is_none());
    assert_eq!(rig.scene().mm_per_px(), None);
    let white = rig.render(&Pattern::White).unwrap();
    let known = rig.known_scene().unwrap();
    assert_eq!(known, lamina_mock_hw::known_scene(rig.scene()));
    rig.window().set_position_mm([5.0, 7.0]);
    assert!(Arc::ptr_eq(&white, &rig.render(&Pattern::White).unwrap()));
    assert_eq!(rig.known_scene().unwrap(), known);
    assert_eq!(known.layers[0].radiance, rig.truth()[0].radiance.data);
    assert_eq!(rig.window_truth()[0].radiance, rig.truth()[0].radiance);
}

#[test]
fn the_builtin_painting_is_three_and_a_half_fields_wide_and_three_high() {
    let s = MockScene::builtin_painting(BUILTIN_SIZE, BUILTIN_SIZE);
    assert_eq!(s.size(), (96, 96));
    assert_eq!(s.painting_size(), (336, 288));
    let p = s.painting.clone().unwrap();
    assert_eq!((p.px_per_mm, p.field_width, p.field_height), (10.0, 96, 96));
    assert_eq!(p.background, 0.0);
    assert_eq!(s.mm_per_px(), Some(0.1));
    assert_eq!(s.stage.x_range_mm, [0.0, 33.6]);
    assert_eq!(s.stage.y_range_mm, [0.0, 28.8]);
    let b = MockScene::builtin(BUILTIN_SIZE, BUILTIN_SIZE);
    assert_eq!(s.medium, b.medium);
    let depths: Vec<f64> = s.layers.iter().map(|l| l.depth_t).collect();
    assert_eq!(depths, [5.0, 15.0]);
    // No flat area anywhere: every 12 × 12 block of each layer has texture.
    for l in &s.layers {
        let p = &l.radiance;
        assert!((p.min() - 0.15).abs() < 1e-6 && (p.max() - 1.0).abs() < 1e-6);
        let mut least = f64::INFINITY;
        for by in 0..p.height / 12 {
            for bx in 0..p.width / 12 {
                let block = p.crop(bx * 12, by * 12, 12, 12);
                let mean = block.mean();
                let var = block
                    .data
                    .iter()
                    .map(|&v| (f64::from(v) - mean).powi(2))
                    .sum::<f64>()
                    / 144.0;
                least = least.min(var.sqrt());
            }
        }
        assert!(least > 0.01, "a flat 12 px block: std {least}");
    }
    let zncc = lamina_solver::metrics::zncc(&s.layers[0].radiance, &s.layers[1].radiance);
    assert!(zncc.abs() < 0.2, "the layers are unrelated: zncc {zncc}");
    // The example scene file is this painting.
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/painting.toml");
    let f = MockScene::from_toml_file(path).unwrap();
    assert_eq!(f.painting, s.painting);
    assert_eq!(
        (f.medium, &f.stage, &f.camera),
        (s.medium, &s.stage, &s.camera)
    );
    assert_eq!(f.timing, s.timing);
    for (a, b) in f.layers.iter().zip(&s.layers) {
        assert_eq!((a.depth_t, &a.radiance), (b.depth_t, &b.radiance));
    }
    // At power-on the stage is in the middle of its travel, the painting's:
    // the camera sees the middle of the painting.
    let rig = MockRig::new(s, Vec::new()).unwrap();
    assert_eq!(rig.window().position_mm(), [16.8, 14.4]);
    let known = rig.known_scene().unwrap();
    let top = &rig.painting_truth().unwrap()[0].radiance;
    assert_eq!(known.layers[0].radiance, top.crop(168, 144, 96, 96).data);
}

/// Phase correlation of two equally sized images (mean removed, Hann
/// window, zero-padded to twice the size): the shift `d` with
/// `b(u) ≈ a(u + d)`, the peak's height and the highest value more than
/// 2 px from it.
fn phase_correlate(a: &Plane, b: &Plane) -> ([i64; 2], f64, f64) {
    let (w, h) = (a.width, a.height);
    let (fw, fh) = (2 * w, 2 * h);
    let mut planner = FftPlanner::<f64>::new();
    let mut spectrum = |p: &Plane, inverse: bool, data: Option<Vec<Complex<f64>>>| {
        let mut grid = data.unwrap_or_else(|| {
            let mean = p.mean();
            let mut g = vec![Complex::new(0.0, 0.0); fw * fh];
            for y in 0..h {
                for x in 0..w {
                    let hann = |i: usize, n: usize| {
                        0.5 - 0.5 * (std::f64::consts::TAU * (i as f64 + 0.5) / n as f64).cos()
                    };
                    g[y * fw + x].re = (f64::from(p.get(x, y)) - mean) * hann(x, w) * hann(y, h);
                }
            }
            g
        });
        let (rows, cols) = if inverse {
            (planner.plan_fft_inverse(fw), planner.plan_fft_inverse(fh))
        } else {
            (planner.plan_fft_forward(fw), planner.plan_fft_forward(fh))
        };
        rows.process(&mut grid);
        let mut column = vec![Complex::new(0.0, 0.0); fh];
        for x in 0..fw {
            for y in 0..fh {
                column[y] = grid[y * fw + x];
            }
            cols.process(&mut column);
            for y in 0..fh {
                grid[y * fw + x] = column[y];
            }
        }
        grid
    };
    let fa = spectrum(a, false, None);
    let fb = spectrum(b, false, None);
    let cross: Vec<Complex<f64>> = fa
        .iter()
        .zip(&fb)
        .map(|(x, y)| {
            let c = x * y.conj();
            c / (c.norm() + 1e-12)
        })
        .collect();
    let surface = spectrum(a, true, Some(cross));
    let value = |i: usize| surface[i].re / (fw * fh) as f64;
    let best = (0..fw * fh)
        .max_by(|&i, &j| value(i).total_cmp(&value(j)))
        .unwrap();
    let signed = |v: usize, n: usize| {
        if v > n / 2 {
            v as i64 - n as i64
        } else {
            v as i64
        }
    };
    let (bx, by) = (best % fw, best / fw);
    let peak = [signed(bx, fw), signed(by, fh)];
    let second = (0..fw * fh)
        .filter(|&i| {
            let (dx, dy) = (signed(i % fw, fw) - peak[0], signed(i / fw, fh) - peak[1]);
            dx.abs() > 2 || dy.abs() > 2
        })
        .map(value)
        .fold(f64::NEG_INFINITY, f64::max);
    // b(u) = a(u + d) correlates a(u + d) with b(u): the peak is at d.
    (peak, value(best), second)
}

#[test]
fn overlapping_windows_of_the_builtin_painting_register_unambiguously() {
    let scene = MockScene::builtin_painting(BUILTIN_SIZE, BUILTIN_SIZE);
    let rig = MockRig::new(scene.clone(), Vec::new()).unwrap();
    let field = BUILTIN_SIZE as usize;
    // A 4 × 3 grid of tiles 78 px apart (an 18 px, 19 % overlap), each
    // neighbour placed with a stage error, as a lost step would leave it.
    let step = 78usize;
    let errors = [[2i64, -1], [-3, 1], [1, 3], [0, -2], [-2, -2]];
    let overlap = field - step;
    let mut worst = f64::INFINITY;
    let mut pairs = 0;
    let tile = |x: i64, y: i64| {
        let xy = mm([x as f64, y as f64]);
        rig.window().set_position_mm(xy);
        let mut planes: Vec<Plane> = scene
            .window_truth(xy)
            .into_iter()
            .map(|l| l.radiance)
            .collect();
        planes.push((*rig.render(&Pattern::White).unwrap()).clone());
        planes
    };
    for row in 0..3 {
        for col in 0..4 {
            let (x, y) = ((col * step) as i64, (row * step) as i64);
            let a = tile(x, y);
            for (dir, next) in [(0, col + 1 < 4), (1, row + 1 < 3)] {
                if !next {
                    continue;
                }
                let e = errors[pairs % errors.len()];
                pairs += 1;
                let (bx, by) = if dir == 0 {
                    (x + step as i64 + e[0], y + e[1])
                } else {
                    (x + e[0], y + step as i64 + e[1])
                };
                let b = tile(bx, by);
                for (i, (pa, pb)) in a.iter().zip(&b).enumerate() {
                    // The overlap strips where the stage says they are.
                    let (sa, sb) = if dir == 0 {
                        (
                            pa.crop(step, 0, overlap, field),
                            pb.crop(0, 0, overlap, field),
                        )
                    } else {
                        (
                            pa.crop(0, step, field, overlap),
                            pb.crop(0, 0, field, overlap),
                        )
                    };
                    let (d, peak, second) = phase_correlate(&sa, &sb);
                    assert_eq!(
                        d, e,
                        "tile ({x}, {y}) dir {dir} plane {i}: peak {peak}, second {second}"
                    );
                    worst = worst.min(peak / second.max(1e-12));
                    assert!(peak > 0.5, "peak {peak}");
                }
            }
        }
    }
    assert_eq!(pairs, 17);
    assert!(worst > 4.0, "weakest peak only {worst:.2}× the next");
    // Nothing repeats: tiles that do not overlap do not correlate (their
    // highest peak is under half the weakest true one).
    for (a, b) in [
        ((0, 0), (200, 150)),
        ((120, 0), (0, 170)),
        ((230, 40), (40, 180)),
    ] {
        let (ta, tb) = (tile(a.0, a.1), tile(b.0, b.1));
        for (pa, pb) in ta.iter().zip(&tb) {
            let (_, peak, _) = phase_correlate(&pa.crop(0, 0, 48, 48), &pb.crop(0, 0, 48, 48));
            assert!(peak < 0.25, "{a:?} and {b:?} correlate: peak {peak}");
        }
    }
}

#[test]
fn a_painting_scene_file_takes_its_size_from_its_first_image() {
    let dir = tempfile::tempdir().unwrap();
    let plane = Plane::from_fn(50, 30, |x, y| (x * 7 + y * 3) as f32 + 10.0);
    lamina_capture::write_png_u16(&dir.path().join("top.png"), &plane).unwrap();
    let text = r#"
[medium]
q = 0.8
sigma_per_px = 3.0
psf_radius_px = 4
[projector]
width = 20
height = 10
[painting]
px_per_mm = 4.0
background = 0.1
[[layer]]
image = "natural:3"
depth_t = 3.0
[[layer]]
image = "top.png"
depth_t = 6.0
[[layer]]
image = "builtin:5"
depth_t = 9.0
[timing]
time_scale = 0.0
"#;
    let s = MockScene::from_toml_str(text, dir.path()).unwrap();
    assert_eq!(s.size(), (20, 10));
    assert_eq!(s.painting_size(), (50, 30));
    assert_eq!(s.mm_per_px(), Some(0.25));
    assert_eq!(s.painting.as_ref().unwrap().background, 0.1);
    assert_eq!(
        s.layers[0].radiance,
        lamina_mock_hw::natural_texture(3, 50, 30)
    );
    assert!(
        (s.layers[1].radiance.get(49, 29) - 1.0).abs() < 1e-6,
        "scaled by the max"
    );
    assert_eq!(
        s.layers[2].radiance,
        lamina_solver::textures::texture(5, 50, 30)
    );
    let rig = MockRig::new(s, Vec::new()).unwrap();
    rig.window().set_position_mm([1.0, 0.5]); // (4, 2) px
    let known = rig.known_scene().unwrap();
    assert_eq!((known.layers[1].width, known.layers[1].height), (20, 10));
    assert_eq!(
        known.layers[1].radiance[0],
        rig.truth()[1].radiance.get(4, 2)
    );
    assert_eq!(rig.render(&Pattern::White).unwrap().width, 20);
    // With width and height given, every layer is resampled to them.
    let sized = text.replace(
        "px_per_mm = 4.0",
        "px_per_mm = 4.0\nwidth = 25\nheight = 15",
    );
    let s = MockScene::from_toml_str(&sized, dir.path()).unwrap();
    assert_eq!(s.painting_size(), (25, 15));
    assert_eq!(
        (s.layers[1].radiance.width, s.layers[1].radiance.height),
        (25, 15)
    );
}

#[test]
fn bad_painting_files_name_the_problem() {
    let base = r#"
[medium]
q = 0.8
sigma_per_px = 3.0
[painting]
px_per_mm = 10.0
width = 40
height = 30
[[layer]]
image = "natural:1"
depth_t = 4.0
"#;
    assert!(MockScene::from_toml_str(base, ".").is_ok());
    let cases: Vec<(String, &str, &[&str])> = vec![
        (
            base.replace("px_per_mm = 10.0", "px_per_mm = 0.0"),
            "scene_invalid",
            &["painting.px_per_mm", "positive"],
        ),
        (
            base.replace("px_per_mm = 10.0\n", ""),
            "scene_syntax",
            &["missing field", "px_per_mm"],
        ),
        (
            base.replace("width = 40\nheight = 30\n", ""),
            "scene_invalid",
            &["painting.width", "needs width and height"],
        ),
        (
            base.replace("height = 30\n", ""),
            "scene_invalid",
            &["painting.height", "both"],
        ),
        (
            base.replace("width = 40", "width = 0"),
            "scene_invalid",
            &["painting.width", "1..=16384"],
        ),
        (
            base.replace("height = 30", "height = 30\nbackground = -1.0"),
            "scene_invalid",
            &["painting.background"],
        ),
        (
            base.replace("height = 30", "height = 30\nmm_per_px = 0.1"),
            "scene_syntax",
            &["unknown field", "mm_per_px"],
        ),
        (
            base.replace("natural:1", "natural:one"),
            "scene_invalid",
            &["layer[0].image", "natural:SEED"],
        ),
        (
            base.replace("width = 40\nheight = 30\n", "")
                .replace("natural:1", "missing.png"),
            "scene_layer_image",
            &["layer[0].image", "missing.png"],
        ),
    ];
    for (text, code, needles) in cases {
        let e: SceneError = MockScene::from_toml_str(&text, "/nonexistent").unwrap_err();
        let msg = e.to_string();
        assert_eq!(e.code(), code, "{msg}");
        for n in needles {
            assert!(msg.contains(n), "{n:?} not in: {msg}");
        }
    }
    // A rig refuses a painting it cannot render.
    let mut s = painting_scene(0.0);
    s.painting.as_mut().unwrap().px_per_mm = f64::NAN;
    assert_eq!(MockRig::new(s, vec![]).unwrap_err().code(), "scene_invalid");
    let mut s = painting_scene(0.0);
    s.layers[1].radiance = Plane::zeros(5, 5);
    assert_eq!(MockRig::new(s, vec![]).unwrap_err().code(), "scene_model");
}
