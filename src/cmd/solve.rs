//! `lamina solve`: recover the inner slices of a capture directory
//! (`lamina.capture/1`, or `/2` with raw camera frames and the calibration
//! they need) and
//! write `results/` (slices, depth profile, thickness, summary).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use lamina_capture::CaptureDir;
use lamina_solver::Medium;
use lamina_solver::pipeline::{
    DepthChoice, Method, Pipeline, SelectMethod, SolveOptions, SolveOutput,
};
use lamina_solver::psf::{default_candidates, depth_grid, paper_candidates};
use lamina_solver::recover::Recovery;

use crate::cache::DiskRatioStore;
use crate::progress::StageBars;

/// `--thorough`'s gradient penalty μ (README, "What the penalty costs").
const THOROUGH_REGULARIZATION: f64 = 1e-5;
/// `--thorough`'s iteration cap of the warm-up and of the full fit each.
const THOROUGH_ITERATIONS: usize = 300;

/// Arguments of `lamina solve`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The capture directory (with manifest.json).
    pub dir: PathBuf,
    /// Where results go (default DIR/results).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// The calibration artefacts a capture of raw camera frames names
    /// (default: the data directory's, DIR/../../calibrations, as the
    /// daemon lays captures out).
    #[arg(long, value_name = "DIR")]
    pub calibrations: Option<PathBuf>,
    /// `auto`, or the optical depths to recover, e.g. `5,15`.
    #[arg(long, default_value = "auto")]
    pub depths: String,
    /// Depth selection: `model` (model-based search, default) or `paper` (Eq. 15–16 counting).
    #[arg(long, default_value = "model")]
    pub select: String,
    /// Slice recovery: `model` (fit Eq. 19 to all frames, default) or `hfi` (Eq. 17 pseudo-inverse).
    #[arg(long, default_value = "model")]
    pub method: String,
    /// Relative λ of Eq. 15 (λ = lam · λ_max(D(c))).
    #[arg(long, default_value_t = lamina_solver::lasso::DEFAULT_RELATIVE_LAMBDA)]
    pub lambda: f64,
    /// Candidate depths `START:END:STEP`, `default` (1.01:20.01:0.05) or `paper` (1.01:10.01:0.05).
    #[arg(long, default_value = "default")]
    pub candidates: String,
    /// Also write a relative thickness map (patch-based Eq. 16).
    #[arg(long)]
    pub thickness: bool,
    /// Patch side of the thickness map (odd).
    #[arg(long, default_value_t = lamina_solver::thickness::DEFAULT_PATCH)]
    pub patch: usize,
    /// Non-negative Eq. 17 (and model inversion).
    #[arg(long)]
    pub non_negative: bool,
    /// Cap on the model-inversion iterations, of its warm-up and of its fit to
    /// all frames each (default 60; each stops earlier once its residual has
    /// stalled at the noise floor).
    #[arg(long)]
    pub iterations: Option<usize>,
    /// A thorough model inversion: a 100× weaker gradient penalty (μ = 1e-5)
    /// run to convergence (up to 300 iterations each, no stall stop). Less of
    /// one layer's structure shows in another slice and the deep layer is
    /// sharper (eight photograph pairs at σ = 4, depths given: crosstalk at
    /// most 0.081 against 0.270, bottom ZNCC mean 0.744 against 0.619), at
    /// 10–40× the inversion's time. The depth search is unchanged;
    /// `--iterations` still caps the fit.
    #[arg(long)]
    pub thorough: bool,
    /// Preconditioner of the model inversion: block (per-frequency blocks), jacobi or none.
    #[arg(long)]
    pub preconditioner: Option<String>,
    /// The model inversion first fits every N-th pitch and starts the fit to
    /// all frames from that (1: all frames from the start, slower; never fewer
    /// than six pitches).
    #[arg(long, default_value_t = lamina_solver::model::ModelOptions::default().warm_up_pitch_stride)]
    pub warm_up_pitch_stride: usize,
    /// `given` (the manifest's medium, with --sigma/--q) or `fit`: fit the
    /// medium's PSF to the frames first (a six-parameter core-tail family,
    /// chosen by the misfit of the model to the frames; minutes), for media
    /// Eq. 4 does not describe. The fitted medium is in summary.json.
    #[arg(long, value_enum, default_value = "given")]
    pub medium: crate::sequencer::plan::MediumMode,
    /// Side of the central crop the medium fit works on, px (at least 32).
    #[arg(long, default_value_t = lamina_solver::medium_fit::MediumFitOptions::default().confirm_crop_px)]
    pub fit_crop: usize,
    /// Evaluations of each of the medium fit's shape searches (fewer is faster and coarser).
    #[arg(long, default_value_t = lamina_solver::medium_fit::MediumFitOptions::default().evaluations_per_start)]
    pub fit_evaluations: usize,
    /// Override the medium's σ [1/px] (else the manifest's, else 4).
    #[arg(long)]
    pub sigma: Option<f64>,
    /// Override the medium's q (else the manifest's, else 0.9).
    #[arg(long)]
    pub q: Option<f64>,
    /// Side of the central crop the model-based depth search fits, px (smaller is faster).
    #[arg(long, default_value_t = lamina_solver::select::ModelSelection::default().crop_px)]
    pub select_crop: usize,
    /// Iteration cap of each model fit in the depth search.
    #[arg(long, default_value_t = lamina_solver::select::ModelSelection::default().fit_iterations)]
    pub select_iterations: usize,
    /// The model-based depth search fits every N-th pitch (1: all, slower; never
    /// fewer than six pitches).
    #[arg(long, default_value_t = lamina_solver::select::ModelSelection::default().pitch_stride)]
    pub select_pitch_stride: usize,
    /// Do not read or write the ratio-matrix cache.
    #[arg(long)]
    pub no_cache: bool,
    /// No progress bars.
    #[arg(long, short)]
    pub quiet: bool,
}

fn parse_candidates(s: &str) -> Result<Vec<f64>> {
    Ok(match s {
        "default" => default_candidates(),
        "paper" => paper_candidates(),
        _ => {
            let parts: Vec<&str> = s.split(':').collect();
            if parts.len() != 3 {
                bail!("candidates '{s}' is not START:END:STEP, default or paper");
            }
            let v: Vec<f64> = parts
                .iter()
                .map(|p| {
                    p.parse::<f64>()
                        .with_context(|| format!("'{p}' in candidates is not a number"))
                })
                .collect::<Result<_>>()?;
            let grid = depth_grid(v[0], v[1], v[2])?;
            if grid.len() > u16::MAX as usize {
                bail!("{} candidates is too many (at most 65535)", grid.len());
            }
            grid
        }
    })
}

/// Build solver options from the command line.
pub fn options(args: &Args) -> Result<SolveOptions> {
    let mut opts = SolveOptions {
        candidates: parse_candidates(&args.candidates)?,
        ..SolveOptions::default()
    };
    opts.depths = if args.depths == "auto" {
        DepthChoice::Auto
    } else {
        let d: Vec<f64> = args
            .depths
            .split(',')
            .map(|t| {
                t.trim()
                    .parse::<f64>()
                    .with_context(|| format!("depth '{t}' is not a number"))
            })
            .collect::<Result<_>>()?;
        DepthChoice::Given(d)
    };
    opts.select = match args.select.as_str() {
        "model" => SelectMethod::Model,
        "paper" => SelectMethod::Paper,
        other => bail!("selection '{other}' is not model or paper"),
    };
    opts.method = match args.method.as_str() {
        "model" => Method::Model,
        "hfi" => Method::Hfi,
        other => bail!("method '{other}' is not model or hfi"),
    };
    if !(args.lambda > 0.0 && args.lambda < 1.0) {
        bail!(
            "lambda {} must be in (0, 1): it is relative to λ_max of each pixel",
            args.lambda
        );
    }
    opts.lambda_rel = args.lambda;
    opts.thickness_patch = args.thickness.then_some(args.patch);
    if args.non_negative {
        opts.recovery = Recovery::NonNegative;
        opts.model.non_negative = true;
    }
    if args.select_crop < 32 {
        bail!(
            "--select-crop {} is too small (at least 32 px)",
            args.select_crop
        );
    }
    opts.model_selection.crop_px = args.select_crop;
    opts.model_selection.fit_iterations = args.select_iterations.max(1);
    if args.select_pitch_stride == 0 {
        bail!("--select-pitch-stride must be at least 1");
    }
    opts.model_selection.pitch_stride = args.select_pitch_stride;
    if args.warm_up_pitch_stride == 0 {
        bail!("--warm-up-pitch-stride must be at least 1 (1 turns the warm-up off)");
    }
    opts.model.warm_up_pitch_stride = args.warm_up_pitch_stride;
    if let Some(p) = &args.preconditioner {
        opts.model.preconditioner = match p.as_str() {
            "block" => lamina_solver::model::Preconditioner::FrequencyBlock,
            "jacobi" => lamina_solver::model::Preconditioner::Jacobi,
            "none" => lamina_solver::model::Preconditioner::None,
            other => bail!("preconditioner '{other}' is not block, jacobi or none"),
        };
    }
    if args.thorough {
        if opts.method != Method::Model {
            bail!("--thorough refines the model inversion: use it with --method model");
        }
        opts.model.regularization = THOROUGH_REGULARIZATION;
        opts.model.stall_tolerance = 0.0;
        opts.model.max_iterations = THOROUGH_ITERATIONS;
    }
    if let Some(it) = args.iterations {
        opts.model.max_iterations = it;
    }
    if args.medium == crate::sequencer::plan::MediumMode::Fit {
        if !opts.depths.selects() {
            bail!(
                "--medium fit selects the depths itself (a fitted medium's depths are not the optical depths of Eq. 4): leave out --depths, or use --medium given"
            );
        }
        if args.fit_crop < 32 {
            bail!("--fit-crop {} is too small (at least 32 px)", args.fit_crop);
        }
        if args.fit_evaluations == 0 {
            bail!("--fit-evaluations must be at least 1");
        }
        opts.medium = lamina_solver::pipeline::MediumChoice::Fit(
            lamina_solver::medium_fit::MediumFitOptions {
                confirm_crop_px: args.fit_crop,
                evaluations_per_start: args.fit_evaluations,
                ..Default::default()
            },
        );
    }
    Ok(opts)
}

/// Run `lamina solve`.
pub fn run(args: Args) -> Result<()> {
    let opts = options(&args)?;
    let capture = CaptureDir::open(&args.dir)?;
    let mut medium = capture.manifest.medium.unwrap_or_else(|| {
        tracing::warn!("the manifest has no medium; using q = 0.9, sigma = 4/px unless --q/--sigma say otherwise");
        Medium::default()
    });
    if let Some(s) = args.sigma {
        medium.sigma_per_px = s;
    }
    if let Some(q) = args.q {
        medium.q = q;
    }
    medium.validate()?;
    let out_dir = args.out.clone().unwrap_or_else(|| args.dir.join("results"));
    let bars = StageBars::new(args.quiet);
    let started = Instant::now();
    let mut pipeline = Pipeline::new(medium, opts.clone())?;
    // Raw frames onto the grid with the calibration the manifest names,
    // then dark-corrected: exactly what the daemon streamed into its
    // pipeline while it took the capture.
    let calibrations = args
        .calibrations
        .clone()
        .unwrap_or_else(|| default_calibrations(&args.dir));
    let correction = lamina_calibration::correction_for(&capture.manifest, &calibrations)
        .map_err(|e| anyhow::anyhow!("{e}; {}", e.help()))?;
    let read_bar = bars.counter(capture.frame_count() as u64, "reading frames");
    let frames =
        lamina_calibration::solver_frames(&capture, lamina_calibration::FramePrep::new(correction));
    for item in frames {
        let (pattern, frame) = item?;
        pipeline.push(pattern, frame)?;
        read_bar.inc(1);
    }
    read_bar.finish_and_clear();
    let store = DiskRatioStore::new(args.no_cache);
    let output = pipeline.finish(&store, &|| false, &|s, d, t| bars.update(s, d, t))?;
    bars.finish();
    let elapsed = started.elapsed().as_secs_f64();
    let truth = capture.read_truth()?;
    let summary = lamina_capture::write_results(
        &out_dir,
        &output,
        &truth,
        &opts,
        elapsed,
        &capture.provenance(crate::SOFTWARE),
    )?;
    print_summary(
        &args.dir,
        &out_dir,
        &output,
        &truth,
        &summary.truth_zncc,
        elapsed,
        summary
            .selection
            .as_ref()
            .and_then(|s| s.message.as_deref()),
    );
    Ok(())
}

/// `<data dir>/calibrations` for a capture at `<data dir>/captures/<id>`.
fn default_calibrations(dir: &Path) -> PathBuf {
    let dir = dir.canonicalize().unwrap_or_else(|_| dir.to_path_buf());
    dir.parent()
        .and_then(Path::parent)
        .map(|data| data.join(crate::calibration::DIR))
        .unwrap_or_else(|| PathBuf::from(crate::calibration::DIR))
}

fn print_summary(
    dir: &Path,
    out: &Path,
    output: &SolveOutput,
    truth: &[(f64, lamina_solver::Plane)],
    scores: &[lamina_capture::TruthScore],
    elapsed: f64,
    warning: Option<&str>,
) {
    println!("capture   {}", dir.display());
    println!(
        "depths    {}",
        output
            .depths
            .iter()
            .map(|t| format!("T={t:.2}"))
            .collect::<Vec<_>>()
            .join("  ")
    );
    for (i, (t, s)) in output.depths.iter().zip(&output.slices).enumerate() {
        println!(
            "slice {i}   T={t:<6.2} mean {:>9.4}  range [{:.4}, {:.4}]",
            s.mean(),
            s.min(),
            s.max()
        );
    }
    if !truth.is_empty() {
        for score in scores {
            let (t, d, z) = (score.truth_depth, score.slice_depth, score.zncc);
            let c = score.crosstalk;
            println!("truth     T={t:<6.2} vs slice T={d:<6.2} ZNCC {z:.4}  crosstalk {c:.3}");
        }
    }
    if let Some(fit) = &output.medium_fit {
        let m = &fit.medium;
        let what = match &m.psf_family {
            lamina_solver::PsfFamily::Rte => format!(
                "Eq. 4 kept (q = {}, sigma = {}/px): no fitted shape explained the frames better",
                m.q, m.sigma_per_px
            ),
            lamina_solver::PsfFamily::CoreTail(c) => format!(
                "core-tail PSF (core {:.2} px ^{:.2}, tail {:.2} px ^{:.2}, tail share {:.2} ^{:.2}); \
                 its depths order the layers but are not optical depths",
                c.core_px, c.core_growth, c.tail_px, c.tail_growth, c.tail_weight, c.weight_growth
            ),
        };
        println!(
            "medium    fitted in {:.0} s, misfit {:.3e}: {what}",
            fit.seconds, fit.model_misfit
        );
    }
    if let Some(why) = warning {
        println!("warning   {why}");
    }
    println!("results   {}", out.display());
    println!("time      {elapsed:.2} s");
}
