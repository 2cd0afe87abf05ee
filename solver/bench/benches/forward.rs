//! Benchmarks of the image-formation model (Eq. 18/19) and the model-based
//! inversion: one frame at 256² and 1024² (radius 32, two layers), and `invert`
//! on a 256² two-layer diagonal3 capture (54 frames, σ = 4, T = 5 and 15, noise
//! 0.002 of the frame max), printing wall time and final ZNCC.

use std::hint::black_box;
use std::time::Instant;

use criterion::{Criterion, criterion_group, criterion_main};
use lamina_solver::forward::{ForwardModel, Layer, Scene};
use lamina_solver::model::{ModelOptions, invert};
use lamina_solver::pattern::{CheckerPattern, PhaseScheme, default_pitches};
use lamina_solver::{Medium, Plane};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

fn texture(w: usize, h: usize, seed: u64) -> Plane {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let s = w as f32 / 64.0;
    let blobs: Vec<(f32, f32, f32, f32)> = (0..(12.0 * s * s) as usize)
        .map(|_| {
            (
                rng.random_range(0.0..w as f32),
                rng.random_range(0.0..h as f32),
                rng.random_range(2.0..8.0f32),
                rng.random_range(-1.0..1.0f32),
            )
        })
        .collect();
    let (fx, fy, ph) = (
        rng.random_range(0.1..0.5f32),
        rng.random_range(0.1..0.5f32),
        rng.random_range(0.0..6.0f32),
    );
    Plane::from_fn(w, h, |x, y| {
        let (x, y) = (x as f32, y as f32);
        let mut v = 0.5 + 0.12 * (fx * x + fy * y + ph).sin();
        for &(cx, cy, r, a) in &blobs {
            let d2 = (x - cx).powi(2) + (y - cy).powi(2);
            if d2 < 25.0 * r * r {
                v += 0.3 * a * (-d2 / (2.0 * r * r)).exp();
            }
        }
        v.clamp(0.05, 0.95)
    })
}

fn scene(n: usize) -> Scene {
    Scene {
        medium: Medium::new(0.9, 4.0),
        layers: vec![
            Layer {
                depth_t: 5.0,
                radiance: texture(n, n, 1),
            },
            Layer {
                depth_t: 15.0,
                radiance: texture(n, n, 2),
            },
        ],
    }
}

fn zncc(a: &Plane, b: &Plane) -> f64 {
    let (ma, mb) = (a.mean(), b.mean());
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (&x, &y) in a.data.iter().zip(&b.data) {
        let (u, v) = (x as f64 - ma, y as f64 - mb);
        sab += u * v;
        saa += u * u;
        sbb += v * v;
    }
    sab / (saa * sbb).sqrt()
}

fn bench_render(c: &mut Criterion) {
    let pattern = CheckerPattern {
        pitch_px: 7,
        shift_px: [2, 2],
    };
    for n in [256usize, 1024] {
        let model = ForwardModel::new(&scene(n)).unwrap();
        c.bench_function(&format!("render {n}x{n} r32 2 layers"), |b| {
            b.iter(|| black_box(model.render(black_box(&pattern))))
        });
    }
}

fn bench_invert(c: &mut Criterion) {
    let n = 256;
    let sc = scene(n);
    let model = ForwardModel::new(&sc).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let frames: Vec<(CheckerPattern, Plane)> = PhaseScheme::Diagonal3
        .plan(&default_pitches())
        .into_iter()
        .map(|p| {
            let mut f = model.render(&p);
            let nd = Normal::new(0.0, 0.002 * f.max()).unwrap();
            f.data.iter_mut().for_each(|v| *v += nd.sample(&mut rng));
            (p, f)
        })
        .collect();
    let depths = [5.0, 15.0];
    for iterations in [20usize, 30, 60] {
        let opts = ModelOptions {
            max_iterations: iterations,
            tolerance: 0.0,
            ..ModelOptions::default()
        };
        let t = Instant::now();
        let fit = invert(
            &frames,
            &depths,
            &sc.medium,
            None,
            &opts,
            &|| false,
            &|_, _| {},
        )
        .unwrap();
        println!(
            "invert 256x256 diagonal3 (54 frames), {} iterations: {:.3} s, residual {:.3e}, ZNCC top {:.4} bottom {:.4}",
            fit.iterations,
            t.elapsed().as_secs_f64(),
            fit.relative_residual,
            zncc(&fit.slices[0], &sc.layers[0].radiance),
            zncc(&fit.slices[1], &sc.layers[1].radiance)
        );
    }
    let opts = ModelOptions {
        max_iterations: 30,
        tolerance: 0.0,
        ..ModelOptions::default()
    };
    let mut group = c.benchmark_group("invert");
    group.sample_size(10);
    group.bench_function("invert 256x256 2 layers 54 frames 30 it", |b| {
        b.iter(|| {
            black_box(
                invert(
                    &frames,
                    &depths,
                    &sc.medium,
                    None,
                    &opts,
                    &|| false,
                    &|_, _| {},
                )
                .unwrap(),
            )
        })
    });
    group.finish();
}

criterion_group!(benches, bench_render, bench_invert);
criterion_main!(benches);
