//! `lamina demo`: simulate the built-in two-layer scene (T = 5 and 15, σ = 4/px,
//! 54-frame diagonal3 protocol, noise 0.002, 96 × 96 px so that the automatic
//! depth search fits the whole image, uncropped) and solve it with the defaults.

use std::path::PathBuf;

use anyhow::{Result, bail};

/// Arguments of `lamina demo`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Where the capture (and its results/) go; replaced if it is an earlier demo.
    #[arg(long, default_value = "lamina-demo")]
    pub out: PathBuf,
    /// Projector grid WxH.
    #[arg(long, default_value = "96x96")]
    pub size: String,
    /// Crop of the model-based depth search, px.
    #[arg(long, default_value_t = lamina_solver::select::ModelSelection::default().crop_px)]
    pub select_crop: usize,
    /// No progress bars.
    #[arg(long, short)]
    pub quiet: bool,
}

/// Run `lamina demo`.
pub fn run(args: Args) -> Result<()> {
    // Validate everything before an earlier demo is removed.
    super::parse_size(&args.size)?;
    if args.select_crop < 32 {
        bail!(
            "--select-crop {} is too small (at least 32 px)",
            args.select_crop
        );
    }
    if args.out.exists() {
        let manifest = args.out.join(lamina_capture::MANIFEST_FILE);
        let is_demo = std::fs::read_to_string(&manifest)
            .map(|m| m.contains("lamina demo"))
            .unwrap_or(false);
        if !is_demo {
            bail!(
                "{} exists and is not an earlier demo; choose another --out",
                args.out.display()
            );
        }
        std::fs::remove_dir_all(&args.out)?;
    }
    super::simulate::run(super::simulate::Args {
        out: args.out.clone(),
        layers: Vec::new(),
        size: args.size.clone(),
        phases: "diagonal3".into(),
        pitches: "3-20".into(),
        q: 0.9,
        sigma: 4.0,
        psf_radius: 32,
        noise: "gaussian:0.002".into(),
        seed: 1,
        format: "tiff32".into(),
        quiet: args.quiet,
        generator_note: Some("lamina demo".into()),
    })?;
    super::solve::run(super::solve::Args {
        dir: args.out.clone(),
        out: None,
        calibrations: None,
        depths: "auto".into(),
        select: "model".into(),
        method: "model".into(),
        lambda: lamina_solver::lasso::DEFAULT_RELATIVE_LAMBDA,
        candidates: "default".into(),
        thickness: true,
        patch: lamina_solver::thickness::DEFAULT_PATCH,
        non_negative: false,
        iterations: None,
        thorough: false,
        preconditioner: None,
        warm_up_pitch_stride: lamina_solver::model::ModelOptions::default().warm_up_pitch_stride,
        medium: crate::sequencer::plan::MediumMode::Given,
        fit_crop: lamina_solver::medium_fit::MediumFitOptions::default().confirm_crop_px,
        fit_evaluations: lamina_solver::medium_fit::MediumFitOptions::default()
            .evaluations_per_start,
        sigma: None,
        q: None,
        select_crop: args.select_crop,
        select_iterations: lamina_solver::select::ModelSelection::default().fit_iterations,
        select_pitch_stride: lamina_solver::select::ModelSelection::default().pitch_stride,
        no_cache: false,
        quiet: args.quiet,
    })
}
