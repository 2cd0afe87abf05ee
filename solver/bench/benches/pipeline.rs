//! The stages of a solve, on the two-layer scene of `lamina demo` (T = 5 and 15,
//! σ = 4/px, q = 0.9, diagonal3: 54 frames, gaussian noise 0.002) at 512²:
//!
//! - `ratio`: the 18×381 ratio matrix of Eq. 14, with cold PSF kernels (the medium's
//!   σ is nudged by 1e-12 per iteration so the process-wide kernel cache misses) and
//!   with the kernels cached;
//! - `separate`: Eq. 6 over the 54 frames;
//! - `recover`: Eq. 17 at the two true depths;
//! - `solve`: the whole pipeline with depths given and `--method hfi` (frames
//!   pushed one by one, then `finish`).
//!
//! Small sample sizes keep `cargo bench -p lamina-solver-bench --bench pipeline` to a
//! few minutes.

use std::cell::Cell;
use std::hint::black_box;
use std::time::Duration;

use criterion::{BatchSize, Criterion, Throughput, criterion_group, criterion_main};
use lamina_solver::experiments::{SimulatedCapture, simulate_textures};
use lamina_solver::pattern::{PhaseScheme, default_pitches};
use lamina_solver::pipeline::{DepthChoice, Method, Pipeline, SolveOptions};
use lamina_solver::psf::default_candidates;
use lamina_solver::ratio::{NoStore, PitchShifts, RatioInputs, ratio_matrix};
use lamina_solver::recover::{Recovery, recover_slices};
use lamina_solver::separate::StreamingSeparator;
use lamina_solver::simulate::Noise;
use lamina_solver::{Medium, Plane};

const SIDE: usize = 512;
const DEPTHS: [f64; 2] = [5.0, 15.0];

fn medium() -> Medium {
    Medium::new(0.9, 4.0)
}

fn pitches() -> Vec<PitchShifts> {
    default_pitches()
        .into_iter()
        .map(|pitch_px| PitchShifts {
            pitch_px,
            shifts: PhaseScheme::Diagonal3.shifts(pitch_px),
        })
        .collect()
}

fn capture() -> SimulatedCapture {
    simulate_textures(
        &[(2, DEPTHS[0]), (5, DEPTHS[1])],
        SIDE,
        medium(),
        PhaseScheme::Diagonal3,
        Noise::Gaussian {
            relative_std: 0.002,
        },
        1,
    )
    .expect("simulated capture")
}

fn separate(cap: &SimulatedCapture) -> Vec<Plane> {
    let mut sep = StreamingSeparator::new();
    for (p, f) in &cap.frames {
        sep.push(p, f).expect("push");
    }
    sep.finish()
        .expect("separation")
        .into_iter()
        .map(|s| s.direct)
        .collect()
}

fn bench_ratio(c: &mut Criterion) {
    let mut g = c.benchmark_group("ratio");
    g.sample_size(10)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(16));
    let inputs = RatioInputs {
        medium: medium(),
        candidates: default_candidates(),
        pitches: pitches(),
    };
    g.throughput(Throughput::Elements(
        (inputs.candidates.len() * inputs.pitches.len()) as u64,
    ));
    let nudge = Cell::new(0u32);
    g.bench_function("18x381 cold kernels", |b| {
        b.iter(|| {
            nudge.set(nudge.get() + 1);
            let mut inp = inputs.clone();
            inp.medium.sigma_per_px += 1e-12 * f64::from(nudge.get());
            black_box(ratio_matrix(&inp, &NoStore).expect("ratio matrix"))
        })
    });
    ratio_matrix(&inputs, &NoStore).expect("ratio matrix");
    g.bench_function("18x381 kernels cached", |b| {
        b.iter(|| black_box(ratio_matrix(&inputs, &NoStore).expect("ratio matrix")))
    });
    g.finish();
}

fn bench_stages(c: &mut Criterion) {
    let cap = capture();
    let direct = separate(&cap);
    let a_sel = ratio_matrix(
        &RatioInputs {
            medium: medium(),
            candidates: DEPTHS.to_vec(),
            pitches: pitches(),
        },
        &NoStore,
    )
    .expect("ratio matrix");

    let mut g = c.benchmark_group("separate");
    g.sample_size(10);
    g.throughput(Throughput::Elements(
        (SIDE * SIDE * cap.frames.len()) as u64,
    ));
    g.bench_function("54 frames 512x512", |b| {
        b.iter(|| black_box(separate(&cap)))
    });
    g.finish();

    let mut g = c.benchmark_group("recover");
    g.sample_size(10);
    g.throughput(Throughput::Elements((SIDE * SIDE) as u64));
    g.bench_function("eq17 2 depths 512x512", |b| {
        b.iter(|| {
            black_box(recover_slices(&a_sel, &direct, Recovery::LeastSquares).expect("recovery"))
        })
    });
    g.finish();

    let opts = SolveOptions {
        depths: DepthChoice::Given(DEPTHS.to_vec()),
        method: Method::Hfi,
        ..SolveOptions::default()
    };
    let mut g = c.benchmark_group("solve");
    g.sample_size(10).measurement_time(Duration::from_secs(8));
    g.throughput(Throughput::Elements((SIDE * SIDE) as u64));
    g.bench_function("hfi depths given 512x512", |b| {
        b.iter_batched(
            || cap.frames.clone(),
            |frames| {
                let mut p = Pipeline::new(cap.scene.medium, opts.clone()).expect("pipeline");
                for (pattern, frame) in frames {
                    p.push(pattern, frame).expect("push");
                }
                black_box(p.finish(&NoStore, &|| false, &|_, _, _| {}).expect("solve"))
            },
            BatchSize::PerIteration,
        )
    });
    g.finish();
}

criterion_group!(benches, bench_ratio, bench_stages);
criterion_main!(benches);
