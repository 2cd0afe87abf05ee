//! `lamina scan`: unattended scans. `plan` compiles a region into its tile
//! grid (the same plan `POST /api/v1/scans` stores before anything moves)
//! and prints it, so an operator sees how many tiles a region takes, and
//! where each goes, before leaving the rig for the night.

use anyhow::{Context, Result, bail};

use crate::config::Config;
use crate::scan::plan::{Geometry, Region, ScanRequest};

/// `lamina scan`.
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    pub action: Action,
}

/// What to do.
#[derive(Debug, clap::Subcommand)]
pub enum Action {
    /// Print the tile plan of a region (nothing moves).
    Plan(PlanArgs),
}

/// `lamina scan plan`.
#[derive(Debug, clap::Args)]
pub struct PlanArgs {
    /// The region, mm: X0,Y0:X1,Y1 (corners in the stage's frame).
    #[arg(long, value_name = "X0,Y0:X1,Y1")]
    pub region: String,
    /// Share of a field of view neighbouring tiles overlap, in [0, 0.9].
    #[arg(long)]
    pub overlap: Option<f64>,
    /// The projector grid a tile is solved on, WIDTHxHEIGHT px.
    #[arg(long, value_name = "WxH", default_value = "1024x768")]
    pub grid: String,
    /// mm of painting per projector pixel (default: the config's [scan]
    /// mm_per_px).
    #[arg(long)]
    pub mm_per_px: Option<f64>,
    /// The stage's travel, XxY mm from 0 (no check without it).
    #[arg(long, value_name = "XxY")]
    pub travel: Option<String>,
    /// Configuration file ([scan] settings).
    #[arg(long)]
    pub config: Option<std::path::PathBuf>,
    /// Print the plan as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Runs `lamina scan`.
pub fn run(args: Args) -> Result<()> {
    match args.action {
        Action::Plan(a) => plan(a),
    }
}

fn pair(text: &str, sep: char, what: &str) -> Result<[f64; 2]> {
    let (a, b) = text
        .split_once(sep)
        .with_context(|| format!("{what} '{text}': expected two numbers separated by '{sep}'"))?;
    let parse = |v: &str| {
        v.trim()
            .parse::<f64>()
            .with_context(|| format!("{what} '{text}': '{v}' is not a number"))
    };
    Ok([parse(a)?, parse(b)?])
}

/// `X0,Y0:X1,Y1` → the region.
fn region(text: &str) -> Result<Region> {
    let (a, b) = text
        .split_once(':')
        .with_context(|| format!("--region '{text}': expected X0,Y0:X1,Y1 in mm"))?;
    let [x0, y0] = pair(a, ',', "--region")?;
    let [x1, y1] = pair(b, ',', "--region")?;
    Ok(Region {
        x: [x0, x1],
        y: [y0, y1],
    })
}

fn plan(a: PlanArgs) -> Result<()> {
    let config = match &a.config {
        Some(p) => Config::load(p)?,
        None => Config::default(),
    };
    let [w, h] = pair(&a.grid, 'x', "--grid")?;
    if w < 1.0 || h < 1.0 || w.fract() != 0.0 || h.fract() != 0.0 {
        bail!("--grid '{}': width and height are whole pixels", a.grid);
    }
    let Some(mm_per_px) = a.mm_per_px.or(config.scan.mm_per_px) else {
        bail!("no scale: give --mm-per-px, or [scan] mm_per_px in --config");
    };
    let geometry = Geometry {
        grid_px: (w as u32, h as u32),
        mm_per_px,
        travel_mm: a
            .travel
            .as_deref()
            .map(|t| pair(t, 'x', "--travel").map(|[x, y]| [[0.0, x], [0.0, y]]))
            .transpose()?,
        max_tiles: config.scan.max_tiles,
    };
    let request = ScanRequest {
        region_mm: region(&a.region)?,
        overlap: a.overlap,
        label: None,
        capture: None,
        solve: None,
        select_tiles: None,
        thickness: None,
    };
    let plan = request
        .plan(&geometry)
        .map_err(|e| anyhow::anyhow!("{} ({})", e.message, e.code))?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&plan)?);
        return Ok(());
    }
    println!(
        "{} x {} = {} tiles of {:.2} x {:.2} mm, steps {:.2} x {:.2} mm (overlap {:.0} % x {:.0} %)",
        plan.grid[0],
        plan.grid[1],
        plan.tiles.len(),
        plan.tile_mm[0],
        plan.tile_mm[1],
        plan.step_mm[0],
        plan.step_mm[1],
        overlap_pct(plan.step_mm[0], plan.tile_mm[0], plan.grid[0]),
        overlap_pct(plan.step_mm[1], plan.tile_mm[1], plan.grid[1]),
    );
    println!("tile  col row    x mm      y mm");
    for t in &plan.tiles {
        println!(
            "{:>4}  {:>3} {:>3} {:>8.3}  {:>8.3}",
            t.index, t.grid[0], t.grid[1], t.planned_mm[0], t.planned_mm[1]
        );
    }
    Ok(())
}

/// The overlap a step gives, % (none along an axis of one tile).
fn overlap_pct(step: f64, field: f64, tiles: u32) -> f64 {
    if tiles < 2 {
        0.0
    } else {
        100.0 * (1.0 - step / field)
    }
}
