//! Throughput of the per-pixel non-negative lasso (Eq. 15): `m = 18` pitches,
//! `n = 381` candidate depths, 64×64 pixels of sparse non-negative truths plus noise.

use std::hint::black_box;
use std::time::Instant;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use lamina_solver::Plane;
use lamina_solver::lasso::{DEFAULT_RELATIVE_LAMBDA, NonNegativeLasso, solve_image};
use nalgebra::DMatrix;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const SIDE: usize = 64;

fn problem_and_planes() -> (NonNegativeLasso, Vec<Plane>) {
    let pitches: Vec<f64> = (3..=20).map(f64::from).collect();
    let depths: Vec<f64> = (0..381).map(|j| 1.01 + 0.05 * j as f64).collect();
    let a = DMatrix::from_fn(pitches.len(), depths.len(), |i, j| {
        1.0 - (-pitches[i] / depths[j]).exp()
    });
    let (m, n) = a.shape();
    let mut rng = ChaCha8Rng::seed_from_u64(2015);
    let mut planes: Vec<Plane> = (0..m).map(|_| Plane::zeros(SIDE, SIDE)).collect();
    for k in 0..SIDE * SIDE {
        let mut x = vec![0.0; n];
        for _ in 0..rng.random_range(1..=3) {
            x[rng.random_range(0..n)] += rng.random_range(0.2..2.0);
        }
        for (i, plane) in planes.iter_mut().enumerate() {
            let clean: f64 = (0..n).map(|j| a[(i, j)] * x[j]).sum();
            plane.data[k] = (clean * (1.0 + 0.01 * rng.random_range(-1.0..1.0))) as f32;
        }
    }
    (NonNegativeLasso::new(&a).expect("valid A"), planes)
}

fn bench_lasso(c: &mut Criterion) {
    let (problem, planes) = problem_and_planes();
    let px = SIDE * SIDE;
    let run = || {
        solve_image(
            &problem,
            &planes,
            DEFAULT_RELATIVE_LAMBDA,
            &|| false,
            &|_| {},
        )
        .expect("solve")
    };

    // A plain wall-clock figure for the log.
    let warm = run();
    let reps = 20;
    let t0 = Instant::now();
    for _ in 0..reps {
        black_box(run());
    }
    let secs = t0.elapsed().as_secs_f64();
    let nnz = warm.indices.len() as f64 / px as f64;
    println!(
        "lasso: {:.0} px/s (m=18, n=381, lam={DEFAULT_RELATIVE_LAMBDA}, {} threads, {nnz:.2} nonzeros/px, {} non-converged)",
        (reps * px) as f64 / secs,
        rayon::current_num_threads(),
        warm.non_converged
    );

    let mut group = c.benchmark_group("lasso");
    group.throughput(Throughput::Elements(px as u64));
    group.bench_function("solve_image_64x64_m18_n381", |b| {
        b.iter(|| black_box(run()))
    });
    group.finish();
}

criterion_group!(benches, bench_lasso);
criterion_main!(benches);
