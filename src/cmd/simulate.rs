//! `lamina simulate`: render a `lamina.capture/1` directory of a layered scene
//! through the paper's forward model (Eq. 18–19), with the ground truth.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use lamina_capture::{CaptureWriter, FrameFormat};
use lamina_solver::forward::{Layer, Scene};
use lamina_solver::pattern::{PhaseScheme, default_pitches};
use lamina_solver::simulate::{Noise, add_noise, render_capture};
use lamina_solver::textures::texture;
use lamina_solver::{Medium, Plane};

use crate::progress::StageBars;

/// Arguments of `lamina simulate`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Output capture directory (must not exist, or be empty).
    #[arg(long)]
    pub out: PathBuf,
    /// A layer as SOURCE:T: SOURCE is a grayscale PNG/TIFF file or `builtin:ID`
    /// (procedural texture 0–14); T is its optical depth (> 1). Repeat for more
    /// layers. Default: builtin:2 at T=5 and builtin:5 at T=15.
    #[arg(long = "layer", value_name = "SOURCE:T")]
    pub layers: Vec<String>,
    /// Projector grid WxH (images are resampled to it).
    #[arg(long, default_value = "256x256")]
    pub size: String,
    /// Phase scheme: diagonal3, x3, grid9 or full18.
    #[arg(long, default_value = "diagonal3")]
    pub phases: String,
    /// Pitches in px, e.g. `3-20` or `3,5,8`.
    #[arg(long, default_value = "3-20")]
    pub pitches: String,
    /// Forward-scattering parameter q of Eq. 4.
    #[arg(long, default_value_t = 0.9)]
    pub q: f64,
    /// Extinction σ per projector pixel (depth d = T/σ px).
    #[arg(long, default_value_t = 4.0)]
    pub sigma: f64,
    /// PSF disc radius in px.
    #[arg(long, default_value_t = 32)]
    pub psf_radius: usize,
    /// Camera noise: none, gaussian:STD (relative to the frame maximum) or poisson:PEAK.
    #[arg(long, default_value = "none")]
    pub noise: String,
    /// Seed of the noise.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Frame file format: tiff32 (lossless float), tiff16 or png16 (scaled to 16-bit counts).
    #[arg(long, default_value = "tiff32")]
    pub format: String,
    /// No progress bar.
    #[arg(long, short)]
    pub quiet: bool,
    /// Recorded in the manifest's metadata as `note` (used by `lamina demo`).
    #[arg(skip)]
    pub generator_note: Option<String>,
}

/// Parse `SOURCE:T` into a layer resampled to `w x h`.
fn load_layer(spec: &str, w: usize, h: usize) -> Result<(String, Layer)> {
    let (source, t) = spec
        .rsplit_once(':')
        .with_context(|| format!("layer '{spec}' is not SOURCE:T"))?;
    let depth_t: f64 = t
        .parse()
        .with_context(|| format!("depth '{t}' of layer '{spec}' is not a number"))?;
    if !(depth_t > 1.0) {
        bail!(
            "layer '{spec}': optical depth T = {depth_t} must be > 1 (the RTE series diverges at T <= 1)"
        );
    }
    let radiance = if let Some(id) = source.strip_prefix("builtin:") {
        let id: usize = id
            .parse()
            .with_context(|| format!("builtin texture '{id}' is not a number 0-14"))?;
        texture(id, w, h)
    } else {
        lamina_capture::read_radiance(std::path::Path::new(source), w, h)
            .with_context(|| format!("reading layer image {source}"))?
    };
    Ok((source.to_string(), Layer { depth_t, radiance }))
}

/// Run `lamina simulate`.
pub fn run(args: Args) -> Result<()> {
    let (w, h) = super::parse_size(&args.size)?;
    let scheme: PhaseScheme = args.phases.parse()?;
    let pitches = if args.pitches == "3-20" {
        default_pitches()
    } else {
        super::parse_pitches(&args.pitches)?
    };
    let noise: Noise = args.noise.parse()?;
    let format = match args.format.as_str() {
        "tiff32" => FrameFormat::Tiff32Float,
        "tiff16" => FrameFormat::Tiff16,
        "png16" => FrameFormat::Png16,
        other => bail!("frame format '{other}' is not tiff32, tiff16 or png16"),
    };
    let medium = Medium {
        psf_radius_px: args.psf_radius,
        ..Medium::new(args.q, args.sigma)
    };
    medium.validate()?;
    let specs = if args.layers.is_empty() {
        vec!["builtin:2:5".to_string(), "builtin:5:15".to_string()]
    } else {
        args.layers.clone()
    };
    let mut sources = Vec::new();
    let mut layers = Vec::new();
    for s in &specs {
        let (src, layer) = load_layer(s, w, h)?;
        sources.push(serde_json::json!({"source": src, "depth_t": layer.depth_t}));
        layers.push(layer);
    }
    let scene = Scene { medium, layers };
    let plan = scheme.plan(&pitches);
    let bars = StageBars::new(args.quiet);
    let bar = bars.counter(plan.len() as u64, "rendering frames");
    let mut frames = render_capture(&scene, &plan)?;
    add_noise(&mut frames, noise, args.seed)?;
    if matches!(format, FrameFormat::Tiff16 | FrameFormat::Png16) {
        // Scale to 16-bit counts: the brightest noiseless-or-not sample maps to 60000.
        let peak = frames
            .iter()
            .map(Plane::max)
            .fold(0.0f32, f32::max)
            .max(1e-12);
        frames.iter_mut().for_each(|f| f.scale(60000.0 / peak));
    }
    let mut writer = CaptureWriter::create(&args.out, w as u32, h as u32, format)
        .with_context(|| format!("creating capture directory {}", args.out.display()))?;
    for (pattern, frame) in plan.iter().zip(&frames) {
        writer.add_frame(*pattern, frame)?;
        bar.inc(1);
    }
    for layer in &scene.layers {
        writer.add_truth(layer.depth_t, &layer.radiance)?;
    }
    writer.set_medium(medium);
    writer.set_metadata(serde_json::json!({
        "generator": format!("lamina simulate {}", env!("CARGO_PKG_VERSION")),
        "phase_scheme": scheme.to_string(),
        "layers": sources,
        "noise": noise,
        "seed": args.seed,
        "note": args.generator_note,
    }));
    writer.finish()?;
    bar.finish_and_clear();
    println!(
        "wrote {} ({} frames, {}x{}, {} layer(s) at T = {}, σ = {}/px, noise {})",
        args.out.display(),
        plan.len(),
        w,
        h,
        scene.layers.len(),
        scene
            .layers
            .iter()
            .map(|l| format!("{}", l.depth_t))
            .collect::<Vec<_>>()
            .join(", "),
        args.sigma,
        args.noise
    );
    Ok(())
}
