//! `lamina reproduce`: the paper's §5.1 simulations, our numbers beside the paper's.

use anyhow::{Result, bail};
use lamina_solver::Medium;
use lamina_solver::experiments::{
    SceneOutcome, Stats, Table1Protocol, approximation, crosstalk, depths_found, given_depths,
    layer_scores, simulate_textures, solve_capture, table1,
};
use lamina_solver::pattern::PhaseScheme;
use lamina_solver::pipeline::{Method, SelectMethod, SolveOptions};
use lamina_solver::simulate::Noise;

use crate::progress::StageBars;

/// Which experiment.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum Experiment {
    /// Fig. 4: ZNCC between direct components and the slice, one-layer scenes.
    Approximation,
    /// Table 1: 20 two-layer scenes at T = 5 and 15.
    Table1,
    /// Fig. 5: three layers (given depths), and three layers at T = 3, 8, 15
    /// with automatic selection.
    ThreeLayer,
    /// Table 1's automatic run at camera noise levels `--levels` (Gaussian,
    /// relative to the brightest sample of the capture): depths found, ZNCC and crosstalk per level.
    Noise,
}

/// Arguments of `lamina reproduce`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The experiment to run.
    #[arg(value_enum)]
    pub experiment: Experiment,
    /// Number of scenes (Table 1) or textures (approximation).
    #[arg(long)]
    pub scenes: Option<usize>,
    /// Side of the square scenes, px.
    #[arg(long, default_value_t = 96)]
    pub size: usize,
    /// σ [1/px] of the medium.
    #[arg(long, default_value_t = 24.0)]
    pub sigma: f64,
    /// Phase scheme.
    #[arg(long, default_value = "full18")]
    pub phases: String,
    /// Camera noise (none, gaussian:STD, poisson:PEAK).
    #[arg(long, default_value = "none")]
    pub noise: String,
    /// Depth selection for the automatic run: model or paper.
    #[arg(long, default_value = "model")]
    pub select: String,
    /// Seed of texture pairing and noise.
    #[arg(long, default_value_t = 2015)]
    pub seed: u64,
    /// Which Table-1 runs: `given` (true depths), `auto` (automatic selection) or `all`.
    #[arg(long, default_value = "all")]
    pub runs: String,
    /// Noise levels of `noise`: relative standard deviations, comma-separated.
    #[arg(long, default_value = "0.01,0.02,0.03,0.05", value_delimiter = ',')]
    pub levels: Vec<f64>,
    /// Print per-scene rows.
    #[arg(long)]
    pub verbose_rows: bool,
    /// No progress bars.
    #[arg(long, short)]
    pub quiet: bool,
}

fn print_stats(label: &str, ours: Stats, paper: Option<(f64, f64, f64)>) {
    let paper = paper
        .map(|(a, b, c)| format!("   paper {a:.2} / {b:.2} / {c:.2}"))
        .unwrap_or_default();
    println!(
        "  {label:<14} max {:.3}  mean {:.3}  min {:.3}{paper}",
        ours.max, ours.mean, ours.min
    );
}

fn summarise(title: &str, rows: &[SceneOutcome], paper: bool, verbose: bool, automatic: bool) {
    println!("{title}");
    if verbose {
        for (i, r) in rows.iter().enumerate() {
            println!(
                "  scene {i:>2} textures {:>2}/{:<2} depths {:<24} ZNCC {}  crosstalk {:.3}  {}  {:.1}s",
                r.textures.0,
                r.textures.1,
                r.depths
                    .iter()
                    .map(|d| format!("{d:.2}"))
                    .collect::<Vec<_>>()
                    .join(","),
                r.zncc
                    .iter()
                    .map(|z| format!("{z:.3}"))
                    .collect::<Vec<_>>()
                    .join(" "),
                r.crosstalk,
                if r.found { "found" } else { "MISSED" },
                r.seconds
            );
        }
    }
    let top: Vec<f64> = rows.iter().map(|r| r.zncc[0]).collect();
    let bottom: Vec<f64> = rows.iter().map(|r| r.zncc[1]).collect();
    print_stats(
        "top layer",
        Stats::of(&top),
        paper.then_some((0.99, 0.93, 0.89)),
    );
    print_stats(
        "bottom layer",
        Stats::of(&bottom),
        paper.then_some((0.92, 0.84, 0.67)),
    );
    let crosstalk: Vec<f64> = rows.iter().map(|r| r.crosstalk).collect();
    print_stats("crosstalk", Stats::of(&crosstalk), None);
    if automatic {
        let found = rows.iter().filter(|r| r.found).count();
        println!(
            "  depths found   {found}/{} (both within 10%, nothing else selected)",
            rows.len()
        );
    }
    println!(
        "  time per scene {:.2} s",
        rows.iter().map(|r| r.seconds).sum::<f64>() / rows.len().max(1) as f64
    );
}

/// Run `lamina reproduce`.
pub fn run(args: Args) -> Result<()> {
    let scheme: PhaseScheme = args.phases.parse()?;
    let noise: Noise = args.noise.parse()?;
    let medium = Medium::new(0.9, args.sigma);
    medium.validate()?;
    if args.size < 16 {
        bail!("--size {} is too small (at least 16 px)", args.size);
    }
    let bars = StageBars::new(args.quiet);
    match args.experiment {
        Experiment::Approximation => {
            let textures = args.scenes.unwrap_or(15).min(15);
            let depths: Vec<f64> = (4..=18).step_by(2).map(f64::from).collect();
            let bar = bars.counter((depths.len() * textures) as u64, "one-layer scenes");
            let cells = approximation(&depths, textures, args.size, medium, scheme, &|d, _| {
                bar.set_position(d as u64)
            })?;
            bar.finish_and_clear();
            println!(
                "Approximation of Eq. 10 (Fig. 4): ZNCC(D_T(p), R_T), {textures} textures, {}x{} px, σ = {}/px, {scheme}",
                args.size, args.size, args.sigma
            );
            print!("  T \\ p ");
            for p in 3..=20 {
                print!("{p:>6}");
            }
            println!();
            for chunk in cells.chunks(18) {
                print!("  {:>5.1}", chunk[0].depth_t);
                for c in chunk {
                    print!("{:>6.3}", c.mean_zncc);
                }
                println!();
            }
            let all: Vec<f64> = cells.iter().map(|c| c.mean_zncc).collect();
            let s = Stats::of(&all);
            println!(
                "  ours: min {:.3}, mean {:.3}    paper: min 0.982, mean 0.992",
                s.min, s.mean
            );
        }
        Experiment::Table1 => {
            let protocol = Table1Protocol {
                scenes: args.scenes.unwrap_or(20),
                size: args.size,
                medium,
                scheme,
                noise,
                seed: args.seed,
                ..Table1Protocol::default()
            };
            println!(
                "Table 1: {} two-layer scenes, T = 5 and 15, {}x{} px, σ = {}/px, {scheme}, noise {}",
                protocol.scenes, args.size, args.size, args.sigma, args.noise
            );
            let base = SolveOptions::default();
            let runs: [(&str, SolveOptions, bool); 3] = [
                (
                    "depths given, --method hfi (the paper's Eq. 17)",
                    given_depths(
                        &SolveOptions {
                            method: Method::Hfi,
                            ..base.clone()
                        },
                        &protocol.depths,
                    ),
                    true,
                ),
                (
                    "depths given, --method model",
                    given_depths(&base, &protocol.depths),
                    true,
                ),
                (
                    "automatic selection, --method model",
                    SolveOptions {
                        select: if args.select == "paper" {
                            SelectMethod::Paper
                        } else {
                            SelectMethod::Model
                        },
                        ..base.clone()
                    },
                    true,
                ),
            ];
            if !["all", "given", "auto"].contains(&args.runs.as_str()) {
                bail!("--runs '{}' is not all, given or auto", args.runs);
            }
            for (i, (title, opts, paper)) in runs.into_iter().enumerate() {
                let automatic = i == 2;
                if (args.runs == "given" && automatic) || (args.runs == "auto" && !automatic) {
                    continue;
                }
                let bar = bars.counter(protocol.scenes as u64, "scenes");
                let rows = table1(&protocol, &opts, &|d, _| bar.set_position(d as u64))?;
                bar.finish_and_clear();
                let title = if automatic {
                    format!("{title} (--select {})", args.select)
                } else {
                    title.to_string()
                };
                summarise(&title, &rows, paper, args.verbose_rows, automatic);
            }
        }
        Experiment::ThreeLayer => {
            let render = |layers: &[(usize, f64)]| {
                simulate_textures(layers, args.size, medium, scheme, noise, args.seed)
            };
            let depths = [1.01, 5.0, 15.0];
            let cap = render(&[(6, depths[0]), (3, depths[1]), (4, depths[2])])?;
            println!(
                "Three layers (Fig. 5): T = 1.01, 5, 15 (the paper's d = 1 is T ≤ 1, where Eq. 4 diverges)"
            );
            for (label, opts) in [
                (
                    "--method hfi",
                    given_depths(
                        &SolveOptions {
                            method: Method::Hfi,
                            ..SolveOptions::default()
                        },
                        &depths,
                    ),
                ),
                (
                    "--method model",
                    given_depths(&SolveOptions::default(), &depths),
                ),
            ] {
                let out = solve_capture(&cap, &opts)?;
                let z = layer_scores(&cap, &out);
                println!(
                    "  {label:<16} ZNCC {:.3} / {:.3} / {:.3}  crosstalk {:.3}    paper 0.98 / 0.83 / 0.51",
                    z[0],
                    z[1],
                    z[2],
                    crosstalk(&cap, &out)
                );
            }
            // Issue 19's three layers, selected automatically.
            let depths = [3.0, 8.0, 15.0];
            let cap = render(&[(2, depths[0]), (5, depths[1]), (7, depths[2])])?;
            println!("Three layers at T = 3, 8, 15, automatic selection (--method model):");
            let started = std::time::Instant::now();
            let out = solve_capture(&cap, &SolveOptions::default())?;
            let z = layer_scores(&cap, &out);
            println!(
                "  depths {}  {}  ZNCC {}  crosstalk {:.3}  {:.1} s",
                out.depths
                    .iter()
                    .map(|d| format!("{d:.2}"))
                    .collect::<Vec<_>>()
                    .join(" / "),
                if depths_found(&depths, &out.depths) {
                    "found"
                } else {
                    "MISSED"
                },
                z.iter()
                    .map(|v| format!("{v:.3}"))
                    .collect::<Vec<_>>()
                    .join(" / "),
                crosstalk(&cap, &out),
                started.elapsed().as_secs_f64()
            );
            if let Some(message) = out.profile.as_ref().and_then(|p| p.ill_determined()) {
                println!("  warning: {message}");
            }
        }
        Experiment::Noise => {
            if args.levels.is_empty() || args.levels.iter().any(|l| !(*l > 0.0 && *l < 1.0)) {
                let shown: Vec<String> = args.levels.iter().map(|l| l.to_string()).collect();
                bail!(
                    "--levels {}: give relative noise levels between 0 and 1, e.g. 0.01,0.02",
                    shown.join(",")
                );
            }
            if !["all", "given", "auto"].contains(&args.runs.as_str()) {
                bail!("--runs '{}' is not all, given or auto", args.runs);
            }
            let (run_given, run_auto) = (args.runs != "auto", args.runs != "given");
            let scenes = args.scenes.unwrap_or(5);
            println!(
                "Noise: {scenes} two-layer scenes per level, T = 5 and 15, {}x{} px, σ = {}/px, {scheme}, Gaussian camera noise (relative to the brightest sample of the capture); ZNCC means, crosstalk the worst scene's",
                args.size, args.size, args.sigma
            );
            println!(
                "  {:>6}  {:>10} {:>13} {:>9}  {:>5}  {:>8} {:>8} {:>9} {:>12} {:>10}  {:>7}",
                "noise",
                "given: top",
                "given: bottom",
                "crosstalk",
                "found",
                "auto: T1",
                "auto: T2",
                "auto: top",
                "auto: bottom",
                "crosstalk",
                "s/scene"
            );
            for &level in &args.levels {
                let protocol = Table1Protocol {
                    scenes,
                    size: args.size,
                    medium,
                    scheme,
                    noise: Noise::Gaussian {
                        relative_std: level,
                    },
                    seed: args.seed,
                    ..Table1Protocol::default()
                };
                let runs = (run_given as usize + run_auto as usize) * scenes;
                let bar = bars.counter(runs as u64, &format!("noise {level}"));
                let given = if run_given {
                    table1(
                        &protocol,
                        &given_depths(&SolveOptions::default(), &protocol.depths),
                        &|d, _| bar.set_position(d as u64),
                    )?
                } else {
                    Vec::new()
                };
                let done = given.len();
                let auto = if run_auto {
                    table1(&protocol, &SolveOptions::default(), &|d, _| {
                        bar.set_position((done + d) as u64)
                    })?
                } else {
                    Vec::new()
                };
                bar.finish_and_clear();
                // A column's mean, or "-" for a run that was not made.
                let mean = |rows: &[SceneOutcome], f: &dyn Fn(&SceneOutcome) -> f64, digits| {
                    if rows.is_empty() {
                        "-".to_string()
                    } else {
                        format!(
                            "{:.digits$}",
                            rows.iter().map(f).sum::<f64>() / rows.len() as f64
                        )
                    }
                };
                let worst = |rows: &[SceneOutcome]| {
                    if rows.is_empty() {
                        "-".to_string()
                    } else {
                        format!(
                            "{:.3}",
                            rows.iter().map(|r| r.crosstalk).fold(0.0, f64::max)
                        )
                    }
                };
                let found = if auto.is_empty() {
                    "-".to_string()
                } else {
                    format!("{}/{}", auto.iter().filter(|r| r.found).count(), auto.len())
                };
                let depth =
                    |k: usize| move |r: &SceneOutcome| r.depths.get(k).copied().unwrap_or(f64::NAN);
                println!(
                    "  {:>5.1}%  {:>10} {:>13} {:>9}  {:>5}  {:>8} {:>8} {:>9} {:>12} {:>10}  {:>7}",
                    level * 100.0,
                    mean(&given, &|r| r.zncc[0], 3),
                    mean(&given, &|r| r.zncc[1], 3),
                    worst(&given),
                    found,
                    mean(&auto, &depth(0), 2),
                    mean(&auto, &depth(1), 2),
                    mean(&auto, &|r| r.zncc[0], 3),
                    mean(&auto, &|r| r.zncc[1], 3),
                    worst(&auto),
                    mean(&auto, &|r| r.seconds, 1),
                );
                if args.verbose_rows {
                    for r in &auto {
                        println!(
                            "          textures {}/{} depths {:.2?} ZNCC {:.3?} crosstalk {:.3} {}",
                            r.textures.0,
                            r.textures.1,
                            r.depths,
                            r.zncc,
                            r.crosstalk,
                            if r.found { "found" } else { "MISSED" }
                        );
                    }
                }
            }
        }
    }
    Ok(())
}
