//! `lamina bench`: speed and memory figures of the solver (not a test).
//!
//! Every case runs in a child process (`lamina bench --child JOB --size N`, a
//! hidden flag), so that each starts with cold process-wide caches (PSF kernels,
//! blurred illuminations) and its memory can be read from its own
//! `/proc/self/status`. The child prints its rows as one JSON array on stdout;
//! the parent prints them as a table (or, with `--json`, one JSON object).
//!
//! Memory figures of a solve (Linux only):
//! - `peak MB`: the child process's `VmHWM` at the end, i.e. the largest
//!   resident set of the whole child (simulation included);
//! - `+solve MB`: `VmHWM` after the solve minus `VmRSS` just before the first
//!   frame is pushed, where the high-water mark is reset (`5` written to
//!   `/proc/self/clear_refs`) right before the solve so that a larger peak of
//!   the simulation cannot mask the solve's. The simulated frames stay resident
//!   in the baseline; each is copied and the copy handed to the pipeline, as a
//!   capture streaming off a rig or a disk would (`--method hfi` drops it after
//!   separation, `--method model` keeps it). So `+solve` is what the solve adds
//!   to a process that did not hold the capture: separation accumulators, direct
//!   components, ratio matrices, lasso supports, kept frames, FFT workspaces and
//!   caches, slices.
//!
//! The solve's `seconds` is the sum of the `push` calls and `finish` (the copies
//! are not timed); all solves use `NoStore`, i.e. a cold ratio matrix.

use std::collections::BTreeMap;
use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use lamina_solver::experiments::{SimulatedCapture, simulate_textures};
use lamina_solver::forward::Layer;
use lamina_solver::lasso::{DEFAULT_RELATIVE_LAMBDA, NonNegativeLasso, solve_image};
use lamina_solver::metrics::zncc;
use lamina_solver::pattern::{PhaseScheme, default_pitches};
use lamina_solver::pipeline::{
    DepthChoice, Method, Pipeline, SelectMethod, SolveOptions, SolveOutput,
};
use lamina_solver::psf::default_candidates;
use lamina_solver::ratio::{NoStore, PitchShifts, RatioInputs, ratio_matrix};
use lamina_solver::separate::StreamingSeparator;
use lamina_solver::simulate::Noise;
use lamina_solver::{Medium, Plane};
use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::cache::DiskRatioStore;

/// The case names `--only` accepts.
const CASES: [&str; 8] = [
    "lasso",
    "solve-hfi",
    "solve-model",
    "solve-auto",
    "select-model",
    "ratio",
    "capture",
    "scan",
];

/// Arguments of `lamina bench`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Side N of the N×N captures of the large cases.
    #[arg(long, default_value_t = 1024)]
    pub size: usize,
    /// Smaller large cases (N = 256).
    #[arg(long)]
    pub quick: bool,
    /// Run one case only: lasso, solve-hfi, solve-model, solve-auto (what
    /// `lamina solve` runs by default), select-model, ratio,
    /// capture (the daemon: capture overhead on the mock rig, with and without
    /// 200 HTTP clients, and last-frame-to-slices latency), capture-followers,
    /// or scan (a 3 × 3 scan of the simulated painting: tiles per hour, the
    /// rig's idle fraction, the ETA's error).
    #[arg(long, value_name = "NAME")]
    pub only: Option<String>,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Internal: run one job in this process and print its rows as JSON.
    #[arg(long, hide = true, value_name = "JOB")]
    pub child: Option<String>,
}

/// One line of the report.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct Row {
    /// Case name (as `--only` takes it).
    case: String,
    /// What exactly was measured.
    variant: String,
    /// Side of the square capture, px (0 when it does not apply).
    size: usize,
    /// Wall time of what `variant` says, s.
    seconds: f64,
    /// `VmHWM` of the child process at the end, MB.
    peak_mb: Option<f64>,
    /// Peak RSS during the solve minus RSS before it, MB.
    solve_peak_increase_mb: Option<f64>,
    /// Short human summary (px/s, ZNCC, depths).
    extra: String,
    /// Everything else, machine-readable.
    details: serde_json::Value,
}

/// A child job: its `--child` name, the case it belongs to, and its size.
struct Job {
    name: &'static str,
    case: &'static str,
    size: usize,
}

/// Run `lamina bench`.
pub fn run(args: Args) -> Result<()> {
    let n = if args.quick { 256 } else { args.size };
    if !(64..=8192).contains(&n) {
        bail!("--size {n} is outside 64..=8192 (the model-based selection fits a 64 px crop)");
    }
    if let Some(job) = &args.child {
        let rows = run_child(job, n)?;
        println!("{}", serde_json::to_string(&rows)?);
        return Ok(());
    }
    if let Some(only) = &args.only
        && !CASES.contains(&only.as_str())
    {
        bail!("unknown case '{only}': one of {}", CASES.join(", "));
    }
    let mut jobs = vec![
        Job {
            name: "lasso",
            case: "lasso",
            size: 256,
        },
        Job {
            name: "solve-hfi-given",
            case: "solve-hfi",
            size: n,
        },
        Job {
            name: "solve-hfi-paper",
            case: "solve-hfi",
            size: n,
        },
        Job {
            name: "solve-hfi-auto",
            case: "solve-hfi",
            size: n,
        },
        Job {
            name: "solve-model",
            case: "solve-model",
            size: 256,
        },
    ];
    if n != 256 {
        jobs.push(Job {
            name: "solve-model",
            case: "solve-model",
            size: n,
        });
    }
    // What `lamina solve DIR` runs by default (issue 19's speed row).
    jobs.push(Job {
        name: "solve-auto",
        case: "solve-auto",
        size: n,
    });
    jobs.push(Job {
        name: "select-model",
        case: "select-model",
        size: 128,
    });
    jobs.push(Job {
        name: "select-model",
        case: "select-model",
        size: 256,
    });
    jobs.push(Job {
        name: "ratio",
        case: "ratio",
        size: 0,
    });
    jobs.push(Job {
        name: "capture-overhead",
        case: "capture",
        size: 96,
    });
    jobs.push(Job {
        name: "capture-latency",
        case: "capture",
        size: n,
    });
    jobs.push(Job {
        name: "capture-followers",
        case: "capture",
        size: 256,
    });
    jobs.push(Job {
        name: "scan",
        case: "scan",
        size: lamina_mock_hw::BUILTIN_SIZE as usize,
    });
    jobs.retain(|j| args.only.as_deref().is_none_or(|o| o == j.case));

    let spinner = Spinner::new();
    let started = Instant::now();
    let mut rows = Vec::new();
    let mut failures = Vec::new();
    for job in &jobs {
        spinner.set(&format!("{} {}", job.name, size_label(job.size)));
        match run_job(job) {
            Ok(r) => rows.extend(r),
            Err(e) => {
                let msg = format!("{:#}", e);
                failures.push(format!("{} {}: {msg}", job.name, size_label(job.size)));
                rows.push(Row {
                    case: job.case.into(),
                    variant: format!("{} FAILED", job.name),
                    size: job.size,
                    seconds: f64::NAN,
                    peak_mb: None,
                    solve_peak_increase_mb: None,
                    extra: msg,
                    details: serde_json::Value::Null,
                });
            }
        }
    }
    spinner.finish();
    let machine = machine_info();
    if args.json {
        let out = json!({
            "software": crate::SOFTWARE,
            "size": n,
            "machine": machine,
            "memory_note": "peak_mb: VmHWM of the case's child process; solve_peak_increase_mb: VmHWM during the solve (reset via /proc/self/clear_refs before it) minus VmRSS before the first push, frames already resident",
            "total_seconds": started.elapsed().as_secs_f64(),
            "rows": rows,
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        print_table(&rows, &machine);
    }
    if !failures.is_empty() {
        bail!("{} case(s) failed: {}", failures.len(), failures.join("; "));
    }
    Ok(())
}

fn size_label(size: usize) -> String {
    if size == 0 {
        "-".into()
    } else {
        format!("{size}²")
    }
}

/// Run one job in a fresh child process and parse its rows.
fn run_job(job: &Job) -> Result<Vec<Row>> {
    let exe = std::env::current_exe().context("locating the lamina executable")?;
    let mut cmd = Command::new(exe);
    cmd.args([
        "bench",
        "--child",
        job.name,
        "--size",
        &job.size.max(64).to_string(),
    ]);
    cmd.stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    // The ratio job times the disk cache: give it a private, empty cache directory.
    let cache_dir: Option<PathBuf> = (job.name == "ratio")
        .then(|| std::env::temp_dir().join(format!("lamina-bench-cache-{}", std::process::id())));
    if let Some(d) = &cache_dir {
        let _ = std::fs::remove_dir_all(d);
        cmd.env("LAMINA_CACHE_DIR", d);
    }
    let out = cmd.output().context("running the benchmark child process");
    if let Some(d) = &cache_dir {
        let _ = std::fs::remove_dir_all(d);
    }
    let out = out?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        let last = err
            .lines()
            .rev()
            .find(|l| !l.trim().is_empty())
            .unwrap_or("no message");
        bail!("child exited with {}: {last}", out.status);
    }
    let stdout = String::from_utf8(out.stdout).context("child output is not UTF-8")?;
    let line = stdout
        .lines()
        .rev()
        .find(|l| l.starts_with('['))
        .context("child printed no rows")?;
    serde_json::from_str(line).context("parsing the child's rows")
}

// ---------------------------------------------------------------- child side

/// The medium of every case: q = 0.9, σ = 4/px.
fn medium() -> Medium {
    Medium::new(0.9, 4.0)
}

/// The two-layer scene of `lamina demo`: builtin:2 at T = 5 and builtin:5 at T = 15,
/// diagonal3 (54 frames), gaussian noise 0.002.
fn simulate(n: usize) -> Result<SimulatedCapture> {
    Ok(simulate_textures(
        &[(2, 5.0), (5, 15.0)],
        n,
        medium(),
        PhaseScheme::Diagonal3,
        Noise::Gaussian {
            relative_std: 0.002,
        },
        1,
    )?)
}

fn run_child(job: &str, n: usize) -> Result<Vec<Row>> {
    match job {
        "lasso" => child_lasso(n),
        "solve-hfi-given" => child_solve(
            "solve-hfi",
            "depths given, --method hfi",
            n,
            SolveOptions {
                depths: DepthChoice::Given(vec![5.0, 15.0]),
                method: Method::Hfi,
                ..SolveOptions::default()
            },
        ),
        "solve-hfi-paper" => child_solve(
            "solve-hfi",
            "--select paper --method hfi",
            n,
            SolveOptions {
                depths: DepthChoice::Auto,
                select: SelectMethod::Paper,
                method: Method::Hfi,
                ..SolveOptions::default()
            },
        ),
        "solve-hfi-auto" => child_solve(
            "solve-hfi",
            "--method hfi, default (model-based) selection",
            n,
            SolveOptions {
                depths: DepthChoice::Auto,
                select: SelectMethod::Model,
                method: Method::Hfi,
                ..SolveOptions::default()
            },
        ),
        "solve-model" => child_solve(
            "solve-model",
            "depths given, --method model",
            n,
            SolveOptions {
                depths: DepthChoice::Given(vec![5.0, 15.0]),
                method: Method::Model,
                ..SolveOptions::default()
            },
        ),
        "solve-auto" => child_solve(
            "solve-auto",
            "lamina solve's defaults: --depths auto --select model --method model",
            n,
            SolveOptions::default(),
        ),
        "select-model" => child_solve(
            "select-model",
            "--select model --method hfi",
            n,
            SolveOptions {
                depths: DepthChoice::Auto,
                select: SelectMethod::Model,
                method: Method::Hfi,
                ..SolveOptions::default()
            },
        ),
        "ratio" => child_ratio(),
        "capture-overhead" => Ok(capture_rows(super::bench_capture::overhead()?)),
        "capture-latency" => Ok(capture_rows(super::bench_capture::latency(n)?)),
        "capture-followers" => Ok(capture_rows(super::bench_capture::followers(n as u32)?)),
        "scan" => Ok(capture_rows(super::bench_scan::scan()?)
            .into_iter()
            .map(|r| Row {
                case: "scan".into(),
                ..r
            })
            .collect()),
        other => bail!("unknown benchmark job '{other}'"),
    }
}

fn capture_rows(figures: Vec<super::bench_capture::Figure>) -> Vec<Row> {
    figures
        .into_iter()
        .map(|f| Row {
            case: "capture".into(),
            variant: f.variant,
            size: f.size,
            seconds: f.seconds,
            peak_mb: status_kb("VmHWM").map(mb),
            solve_peak_increase_mb: None,
            extra: f.extra,
            details: f.details,
        })
        .collect()
}

/// A field of `/proc/self/status` in kB (`VmHWM`, `VmRSS`).
fn status_kb(field: &str) -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    s.lines().find_map(|l| {
        l.strip_prefix(field)?
            .strip_prefix(':')?
            .trim()
            .strip_suffix("kB")?
            .trim()
            .parse()
            .ok()
    })
}

/// Reset `VmHWM` to the current RSS (Linux ≥ 4.0); false when not possible.
fn reset_peak() -> bool {
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

fn mb(kb: u64) -> f64 {
    kb as f64 / 1024.0
}

/// Memory of a measured section.
#[derive(Debug, Clone, Copy)]
struct Section {
    seconds: f64,
    /// Process `VmHWM` at the end, all time (MB).
    process_peak_mb: Option<f64>,
    /// Peak during the section minus RSS before it (MB).
    increase_mb: Option<f64>,
    /// RSS before the section (MB).
    rss_before_mb: Option<f64>,
    /// Whether the high-water mark could be reset before the section.
    peak_reset: bool,
}

/// Run `f`, timing it and measuring its peak resident memory.
fn measured<T>(f: impl FnOnce() -> Result<T>) -> Result<(T, Section)> {
    let hwm_before = status_kb("VmHWM");
    let peak_reset = reset_peak();
    let rss_before = status_kb("VmRSS");
    let t0 = Instant::now();
    let value = f()?;
    let seconds = t0.elapsed().as_secs_f64();
    let hwm_after = status_kb("VmHWM");
    let process_peak = match (hwm_before, hwm_after) {
        (Some(a), Some(b)) => Some(a.max(b)),
        (a, b) => a.or(b),
    };
    let increase = match (hwm_after, rss_before) {
        (Some(h), Some(r)) if peak_reset => Some(mb(h.saturating_sub(r))),
        _ => None,
    };
    Ok((
        value,
        Section {
            seconds,
            process_peak_mb: process_peak.map(mb),
            increase_mb: increase,
            rss_before_mb: rss_before.map(mb),
            peak_reset,
        },
    ))
}

/// ZNCC of each true layer against the slice nearest in depth: `(T_true, T_slice, ZNCC)`.
fn scores(layers: &[Layer], out: &SolveOutput) -> Vec<(f64, f64, f64)> {
    layers
        .iter()
        .filter_map(|l| {
            let i = (0..out.depths.len()).min_by(|&a, &b| {
                (out.depths[a] - l.depth_t)
                    .abs()
                    .total_cmp(&(out.depths[b] - l.depth_t).abs())
            })?;
            Some((l.depth_t, out.depths[i], zncc(&l.radiance, &out.slices[i])))
        })
        .collect()
}

fn depths_label(d: &[f64]) -> String {
    d.iter()
        .map(|t| format!("{t:.2}"))
        .collect::<Vec<_>>()
        .join(",")
}

/// Simulate an `n × n` capture, then solve it with `opts` (timed and measured).
fn child_solve(case: &str, variant: &str, n: usize, opts: SolveOptions) -> Result<Vec<Row>> {
    let given = matches!(opts.depths, DepthChoice::Given(_));
    let (capture, sim) = measured(|| simulate(n))?;
    let SimulatedCapture { scene, frames } = capture;
    let frame_count = frames.len();
    let mut pipeline = Pipeline::new(scene.medium, opts)?;
    let ((out, push_seconds, finish_seconds), solve) = measured(|| {
        // Frames are handed over one by one, as a capture streams in. Each is
        // copied first (untimed) so the simulated capture stays resident in the
        // baseline and the pipeline's own copies count as the solve's memory.
        let mut push_seconds = 0.0;
        for (pattern, frame) in &frames {
            let frame = frame.clone();
            let t0 = Instant::now();
            pipeline.push(*pattern, frame)?;
            push_seconds += t0.elapsed().as_secs_f64();
        }
        let t0 = Instant::now();
        let out = pipeline.finish(&NoStore, &|| false, &|_, _, _| {})?;
        Ok((out, push_seconds, t0.elapsed().as_secs_f64()))
    })?;
    drop(frames);
    let sc = scores(&scene.layers, &out);
    let diag = &out.diagnostics;
    let num = |k: &str| diag.get(k).and_then(serde_json::Value::as_f64);
    let zn = sc
        .iter()
        .map(|(_, _, z)| format!("{z:.3}"))
        .collect::<Vec<_>>()
        .join("/");
    let crosstalk = lamina_solver::experiments::layer_crosstalk(&scene.layers, &out);
    let mut extra = format!("ZNCC {zn}, crosstalk {crosstalk:.3}");
    if !given {
        extra = format!("T={}  {extra}", depths_label(&out.depths));
    }
    if let Some(it) = num("model_iterations") {
        let res = num("model_relative_residual").unwrap_or(f64::NAN);
        let warm = num("model_warm_up_iterations").unwrap_or(0.0);
        extra.push_str(&format!("  {warm}+{it} it, residual {res:.4}"));
    }
    if let Some(pps) = num("lasso_pixels_per_second") {
        extra.push_str(&format!("  lasso {:.0}k px/s", pps / 1e3));
    }
    // Where the time went: push (separation), then the stages of `finish`.
    let mut stages = vec![format!("push {push_seconds:.2}")];
    for (key, name) in [
        ("ratio_seconds", "ratio"),
        ("lasso_seconds", "lasso"),
        ("select_seconds", "select"),
        ("recover_seconds", "recover"),
        ("model_seconds", "model"),
    ] {
        if let Some(v) = num(key).filter(|&v| v >= 0.005) {
            stages.push(format!("{name} {v:.2}"));
        }
    }
    extra.push_str(&format!("  [s: {}]", stages.join(", ")));
    let frame_mb = (n * n * 4 * frame_count) as f64 / (1 << 20) as f64;
    let sim_row = Row {
        case: case.into(),
        variant: format!("simulate ({frame_count} frames)"),
        size: n,
        seconds: sim.seconds,
        peak_mb: sim.process_peak_mb,
        solve_peak_increase_mb: None,
        extra: format!("frames {frame_mb:.0} MB"),
        details: json!({
            "rss_after_mb": status_kb("VmRSS").map(mb),
            "increase_mb": sim.increase_mb,
            "frames": frame_count,
            "frames_mb": frame_mb,
        }),
    };
    let solve_row = Row {
        case: case.into(),
        variant: variant.into(),
        size: n,
        seconds: push_seconds + finish_seconds,
        peak_mb: solve.process_peak_mb,
        solve_peak_increase_mb: solve.increase_mb,
        extra,
        details: json!({
            "push_seconds": push_seconds,
            "finish_seconds": finish_seconds,
            "wall_seconds_with_frame_copies": solve.seconds,
            "rss_before_solve_mb": solve.rss_before_mb,
            "peak_reset": solve.peak_reset,
            "depths": out.depths,
            "zncc": sc.iter().map(|(t, d, z)| json!({"truth_depth": t, "slice_depth": d, "zncc": z})).collect::<Vec<_>>(),
            "crosstalk": crosstalk,
            "pipeline": out.diagnostics,
        }),
    };
    Ok(vec![sim_row, solve_row])
}

/// Each default pitch with the diagonal3 shifts, ascending (the rows of `A`).
fn diagonal3_pitches() -> Vec<PitchShifts> {
    default_pitches()
        .into_iter()
        .map(|pitch_px| PitchShifts {
            pitch_px,
            shifts: PhaseScheme::Diagonal3.shifts(pitch_px),
        })
        .collect()
}

/// `lasso::solve_image` on the direct components of a simulated capture.
fn child_lasso(n: usize) -> Result<Vec<Row>> {
    let capture = simulate(n)?;
    let mut sep = StreamingSeparator::new();
    let mut shifts: BTreeMap<u32, Vec<[i64; 2]>> = BTreeMap::new();
    for (p, f) in &capture.frames {
        sep.push(p, f)?;
        shifts.entry(p.pitch_px).or_default().push(p.shift_px);
    }
    drop(capture);
    let direct: Vec<Plane> = sep.finish()?.into_iter().map(|s| s.direct).collect();
    let pitches: Vec<PitchShifts> = shifts
        .into_iter()
        .map(|(pitch_px, shifts)| PitchShifts { pitch_px, shifts })
        .collect();
    let candidates = default_candidates();
    let a = ratio_matrix(
        &RatioInputs {
            medium: medium(),
            candidates,
            pitches,
        },
        &NoStore,
    )?;
    let problem = NonNegativeLasso::new(&a)?;
    let px = direct[0].len();
    let reps = 3;
    let mut times = Vec::new();
    let mut last = None;
    for _ in 0..reps {
        let t0 = Instant::now();
        let s = solve_image(
            &problem,
            &direct,
            DEFAULT_RELATIVE_LAMBDA,
            &|| false,
            &|_| {},
        )?;
        times.push(t0.elapsed().as_secs_f64());
        last = Some(s);
    }
    let s = last.expect("ran at least once");
    let best = times.iter().cloned().fold(f64::INFINITY, f64::min);
    let nnz = s.indices.len() as f64 / px as f64;
    Ok(vec![Row {
        case: "lasso".into(),
        variant: format!("solve_image {}x{}, best of {reps}", a.nrows(), a.ncols()),
        size: n,
        seconds: best,
        peak_mb: status_kb("VmHWM").map(mb),
        solve_peak_increase_mb: None,
        extra: format!("{:.0}k px/s  {nnz:.2} nnz/px", px as f64 / best / 1e3),
        details: json!({
            "pixels": px,
            "seconds_each": times,
            "pixels_per_second_best": px as f64 / best,
            "nonzeros_per_pixel": nnz,
            "non_converged": s.non_converged,
            "threads": rayon::current_num_threads(),
        }),
    }])
}

/// The 18×381 ratio matrix: cold (fresh process, NoStore), kernels warm, disk cache.
fn child_ratio() -> Result<Vec<Row>> {
    let inputs = RatioInputs {
        medium: medium(),
        candidates: default_candidates(),
        pitches: diagonal3_pitches(),
    };
    let shape = format!("{}x{}", inputs.pitches.len(), inputs.candidates.len());
    let t0 = Instant::now();
    let a = ratio_matrix(&inputs, &NoStore)?;
    let cold = t0.elapsed().as_secs_f64();
    let t0 = Instant::now();
    let _ = ratio_matrix(&inputs, &NoStore)?;
    let warm = t0.elapsed().as_secs_f64();
    let mut rows = vec![
        Row {
            case: "ratio".into(),
            variant: format!("A {shape} cold (NoStore, fresh process)"),
            size: 0,
            seconds: cold,
            peak_mb: status_kb("VmHWM").map(mb),
            solve_peak_increase_mb: None,
            extra: "PSF kernels sampled + torus DFTs".into(),
            details: json!({ "rows": a.nrows(), "cols": a.ncols() }),
        },
        Row {
            case: "ratio".into(),
            variant: format!("A {shape} again (kernels cached)"),
            size: 0,
            seconds: warm,
            peak_mb: None,
            solve_peak_increase_mb: None,
            extra: "torus DFTs only".into(),
            details: serde_json::Value::Null,
        },
    ];
    // The disk cache: only when the parent gave us a private directory.
    if std::env::var_os("LAMINA_CACHE_DIR").is_some() {
        let store = DiskRatioStore::new(false);
        let _ = ratio_matrix(&inputs, &store)?; // computes (kernels warm) and writes
        let t0 = Instant::now();
        let b = ratio_matrix(&inputs, &store)?;
        let hit = t0.elapsed().as_secs_f64();
        let same = a == b;
        rows.push(Row {
            case: "ratio".into(),
            variant: format!("A {shape} from the disk cache"),
            size: 0,
            seconds: hit,
            peak_mb: None,
            solve_peak_increase_mb: None,
            extra: format!(
                "{:.2} ms, {:.0}x faster than cold{}",
                hit * 1e3,
                cold / hit.max(1e-9),
                if same { "" } else { " (MISMATCH)" }
            ),
            details: json!({ "identical": same }),
        });
    }
    Ok(rows)
}

// ---------------------------------------------------------------- parent side

/// Cores and load average, for the caveat under the figures.
fn machine_info() -> serde_json::Value {
    let load = std::fs::read_to_string("/proc/loadavg")
        .ok()
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "));
    json!({
        "threads": rayon::current_num_threads(),
        "cores": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
        "loadavg": load,
    })
}

fn print_table(rows: &[Row], machine: &serde_json::Value) {
    println!(
        "{:<13} {:<40} {:>6} {:>9} {:>16}  extra",
        "case", "variant", "size", "seconds", "peak MB (+solve)"
    );
    for r in rows {
        let mem = match (r.peak_mb, r.solve_peak_increase_mb) {
            (Some(p), Some(i)) => format!("{p:.0} (+{i:.0})"),
            (Some(p), None) => format!("{p:.0}"),
            _ => "-".into(),
        };
        let size = if r.size == 0 {
            "-".to_string()
        } else {
            r.size.to_string()
        };
        println!(
            "{:<13} {:<40} {:>6} {:>9.3} {:>16}  {}",
            r.case, r.variant, size, r.seconds, mem, r.extra
        );
    }
    println!(
        "\n{} cores, load average {} (figures are wall times on a possibly shared machine).",
        machine["cores"],
        machine["loadavg"].as_str().unwrap_or("?")
    );
    println!(
        "peak MB: VmHWM of the case's child process; +solve: peak RSS during the solve minus RSS before it (capture resident, the pipeline fed copies)."
    );
}

/// A spinner on a terminal, nothing elsewhere.
#[derive(Debug)]
struct Spinner(Option<indicatif::ProgressBar>);

impl Spinner {
    fn new() -> Self {
        if !std::io::stderr().is_terminal() {
            return Self(None);
        }
        let bar = indicatif::ProgressBar::new_spinner();
        if let Ok(style) = indicatif::ProgressStyle::with_template("{spinner} {msg} ({elapsed})") {
            bar.set_style(style);
        }
        bar.enable_steady_tick(Duration::from_millis(120));
        Self(Some(bar))
    }

    fn set(&self, msg: &str) {
        if let Some(b) = &self.0 {
            b.set_message(format!("bench: {msg}"));
        }
    }

    fn finish(&self) {
        if let Some(b) = &self.0 {
            b.finish_and_clear();
        }
    }
}
