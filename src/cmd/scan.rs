//! `lamina scan`: unattended scans. `plan` compiles a region into its tile
//! grid (the same plan `POST /api/v1/scans` stores before anything moves)
//! and prints it, so an operator sees how many tiles a region takes, and
//! where each goes, before leaving the rig for the night. The others are
//! the client of a running daemon, as `lamina capture` is (same `--server`,
//! and token from `--token`, `LAMINA_TOKEN` or the local daemon's token
//! file):
//!
//! - `start` posts a scan of a region and prints its id alone on stdout;
//!   with `--wait` it follows the scan's events with a bar of tiles (the
//!   daemon's ETA) to the end: exit 0 when it is done, 1 with the cause when
//!   it failed, was cancelled or interrupted, 3 when it paused.
//! - `status` prints a scan's state and its tiles (`--json`: the status as
//!   the daemon answers it).
//! - `pause`, `resume` (`--wait` as for `start`) and `cancel` ask the daemon
//!   to do so and print the scan's state.
//!
//! An error answer is one line (`the daemon answered 409 Conflict: <message>
//! (<code>)`) and exit 1; so is a daemon that is not there.

use std::io::{IsTerminal, Write};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use serde_json::Value;

use super::capture::{api_error, follow_sse, get_json, is_final, send, token_from};
use crate::config::Config;
use crate::scan::plan::{Geometry, Region, ScanRequest};
use crate::sequencer::plan::SolveRequest;
use crate::store::JobId;

/// The exit status of `start --wait` / `resume --wait` when the scan paused.
pub const EXIT_PAUSED: i32 = 3;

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
    /// Start a scan of a region on a running daemon; print its id.
    Start(StartArgs),
    /// Print a scan's state and its tiles.
    Status(StatusArgs),
    /// Pause a scan at its next tile boundary.
    Pause(IdArgs),
    /// Resume a paused or interrupted scan.
    Resume(ResumeArgs),
    /// Cancel a scan (a running one stops at its current tile).
    Cancel(IdArgs),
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

/// The daemon a client subcommand talks to.
#[derive(Debug, clap::Args)]
pub struct Server {
    /// The daemon's base URL.
    #[arg(long, default_value = "http://127.0.0.1:7878")]
    pub server: String,
    /// Bearer token (default: LAMINA_TOKEN, else the local daemon's token file).
    #[arg(long)]
    pub token: Option<String>,
}

/// `lamina scan start`.
#[derive(Debug, clap::Args)]
pub struct StartArgs {
    /// The region, mm: X0,Y0:X1,Y1 (corners in the stage's frame).
    #[arg(long, value_name = "X0,Y0:X1,Y1")]
    pub region: String,
    /// Share of a field of view neighbouring tiles overlap, in [0, 0.9]
    /// (default: the daemon's, 0.15).
    #[arg(long)]
    pub overlap: Option<f64>,
    /// Label shown in listings.
    #[arg(long)]
    pub label: Option<String>,
    /// Depths every tile is solved at, e.g. `5,15`, or `auto` (the default:
    /// selected on the first tile, then the same for every tile).
    #[arg(long)]
    pub depths: Option<String>,
    /// Also stitch the relative thickness map.
    #[arg(long)]
    pub thickness: bool,
    /// `given` (the daemon's medium) or `fit` (fitted on the first tile,
    /// minutes, and reused by every tile; default: the daemon's `[medium]
    /// fit`).
    #[arg(long, value_enum)]
    pub medium: Option<crate::sequencer::plan::MediumMode>,
    /// Tiles the depths are selected on when not given (default 1: the
    /// first), spread over the region and taken first.
    #[arg(long, value_name = "N")]
    pub select_tiles: Option<u32>,
    /// Follow the scan to its end with a bar of tiles.
    #[arg(long)]
    pub wait: bool,
    /// No progress bar.
    #[arg(long, short)]
    pub quiet: bool,
    #[command(flatten)]
    pub daemon: Server,
}

/// `lamina scan status`.
#[derive(Debug, clap::Args)]
pub struct StatusArgs {
    /// The scan's id.
    pub id: String,
    /// Print the status JSON as the daemon answers it (no tile table).
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub daemon: Server,
}

/// `lamina scan pause` and `cancel`.
#[derive(Debug, clap::Args)]
pub struct IdArgs {
    /// The scan's id.
    pub id: String,
    #[command(flatten)]
    pub daemon: Server,
}

/// `lamina scan resume`.
#[derive(Debug, clap::Args)]
pub struct ResumeArgs {
    /// The scan's id.
    pub id: String,
    /// Follow the scan to its end with a bar of tiles.
    #[arg(long)]
    pub wait: bool,
    /// No progress bar.
    #[arg(long, short)]
    pub quiet: bool,
    #[command(flatten)]
    pub daemon: Server,
}

/// Runs `lamina scan`.
pub fn run(args: Args) -> Result<()> {
    match args.action {
        Action::Plan(a) => plan(a),
        Action::Start(a) => start(a),
        Action::Status(a) => status(a),
        Action::Pause(a) => act(&a.daemon, &a.id, "pause").map(|_| ()),
        Action::Resume(a) => {
            let (daemon, id) = act(&a.daemon, &a.id, "resume")?;
            if a.wait {
                wait(&daemon, &id, a.quiet)?;
            }
            Ok(())
        }
        Action::Cancel(a) => act(&a.daemon, &a.id, "cancel").map(|_| ()),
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

/// A running daemon: where, and the token.
struct Daemon {
    client: reqwest::blocking::Client,
    base: String,
    token: Option<String>,
}

impl Daemon {
    fn new(server: &Server) -> Result<Self> {
        Ok(Self {
            client: reqwest::blocking::Client::builder()
                .connect_timeout(Duration::from_secs(5))
                .timeout(None)
                .build()?,
            base: server.server.trim_end_matches('/').to_string(),
            token: token_from(server.token.as_ref()),
        })
    }

    fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    fn get(&self, path: &str) -> Result<Value> {
        get_json(&self.client, &self.url(path), self.token.as_deref())
    }

    /// `POST path` with a JSON body; the answer's JSON.
    fn post(&self, path: &str, body: &Value) -> Result<Value> {
        let mut req = self
            .client
            .post(self.url(path))
            .timeout(Duration::from_secs(60))
            .json(body);
        if let Some(t) = &self.token {
            req = req.bearer_auth(t);
        }
        let resp = send(req)?;
        if !resp.status().is_success() {
            return Err(api_error(resp));
        }
        resp.json().context("the daemon's answer is not JSON")
    }
}

/// A scan id as the daemon takes them, checked before anything is sent.
fn scan_id(raw: &str) -> Result<String> {
    let id: JobId = raw
        .parse()
        .map_err(|e| anyhow::anyhow!("{e} (a scan id is what `lamina scan start` printed)"))?;
    Ok(id.to_string())
}

/// `--depths 5,15` (or `auto`: none given).
fn depths(text: &str) -> Result<Option<Vec<f64>>> {
    if text.trim().eq_ignore_ascii_case("auto") {
        return Ok(None);
    }
    text.split(',')
        .map(|t| {
            t.trim().parse::<f64>().with_context(|| {
                format!("--depths '{text}': '{t}' is not a number (or give `auto`)")
            })
        })
        .collect::<Result<Vec<_>>>()
        .map(Some)
}

/// The body of `POST /api/v1/scans`: built as the daemon's own request type,
/// so only fields it has are sent, and absent ones are omitted.
fn start_body(a: &StartArgs) -> Result<Value> {
    let depths = a.depths.as_deref().map(depths).transpose()?.flatten();
    let request = ScanRequest {
        region_mm: region(&a.region)?,
        overlap: a.overlap,
        label: a.label.clone(),
        capture: None,
        solve: (depths.is_some() || a.medium.is_some()).then(|| SolveRequest {
            depths,
            medium: a.medium,
            ..SolveRequest::default()
        }),
        select_tiles: a.select_tiles,
        thickness: a.thickness.then_some(true),
    };
    Ok(serde_json::to_value(&request)?)
}

fn start(a: StartArgs) -> Result<()> {
    let body = start_body(&a)?;
    let daemon = Daemon::new(&a.daemon)?;
    let created = daemon.post("/api/v1/scans", &body)?;
    let id = created["id"]
        .as_str()
        .context("the daemon's answer has no id")?
        .to_string();
    println!("{id}");
    std::io::stdout().flush()?;
    eprintln!(
        "scan {id} queued: {} tiles, grid {} x {}",
        created["tiles"], created["grid"][0], created["grid"][1]
    );
    if a.wait {
        wait(&daemon, &id, a.quiet)?;
    }
    Ok(())
}

/// Follows scan `id` to its end: Ok when it is done, the cause when it
/// failed, was cancelled or interrupted; exits with [`EXIT_PAUSED`] when it
/// paused.
fn wait(daemon: &Daemon, id: &str, quiet: bool) -> Result<()> {
    let state = follow(daemon, id, quiet)?;
    let status = daemon.get(&format!("/api/v1/scans/{id}"))?;
    match state.as_str() {
        "done" => {
            eprintln!(
                "scan {id} done: {} tiles, {} mosaics",
                status["tiles_done"],
                status["result"]["mosaics"].as_array().map_or(0, Vec::len)
            );
            Ok(())
        }
        "paused" => {
            eprintln!(
                "paused: {}; resume with `lamina scan resume {id}`",
                reason(&status["paused_reason"]).unwrap_or_else(|| "no reason given".into())
            );
            std::process::exit(EXIT_PAUSED);
        }
        _ => match reason(&status["error"]) {
            Some(cause) => bail!("scan {id} ended {state}: {cause}"),
            None => bail!("scan {id} ended {state} (the daemon gave no cause)"),
        },
    }
}

/// A state a follower of a scan stops at.
fn settled(state: &str) -> bool {
    is_final(state) || state == "paused"
}

/// Follows the scan's events with a bar of its tiles until it is final or
/// paused; returns that state.
fn follow(daemon: &Daemon, id: &str, quiet: bool) -> Result<String> {
    let path = format!("/api/v1/scans/{id}");
    let now = daemon.get(&path)?;
    // Hidden unless stderr is a terminal (as crate::progress's bars), so
    // stdout stays the id alone.
    let bar = if quiet || !std::io::stderr().is_terminal() {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new(now["tiles_total"].as_u64().unwrap_or(0))
            .with_style(
                indicatif::ProgressStyle::with_template(
                    "{msg:>20} [{wide_bar}] {pos}/{len} tiles{prefix}",
                )
                .expect("valid template")
                .progress_chars("=> "),
            )
            .with_message("scan")
    };
    bar.set_position(now["tiles_done"].as_u64().unwrap_or(0));
    // The current state, when the follower stops at it.
    let check = || -> Result<Option<String>> {
        let s = daemon.get(&path)?;
        let state = s["state"].as_str().unwrap_or("");
        Ok(settled(state).then(|| state.to_string()))
    };
    let state = follow_sse(
        &daemon.client,
        &daemon.url(&format!("{path}/events")),
        daemon.token.as_deref(),
        |event, data| {
            let Ok(v) = serde_json::from_str::<Value>(data) else {
                return Ok(None);
            };
            match event {
                "tile" => bar.set_message(format!(
                    "tile {}: {}",
                    v["index"],
                    v["state"].as_str().unwrap_or("")
                )),
                "scan_progress" => {
                    bar.set_length(v["tiles_total"].as_u64().unwrap_or(0));
                    bar.set_position(v["tiles_done"].as_u64().unwrap_or(0));
                    bar.set_prefix(
                        v["eta_s"]
                            .as_f64()
                            .map(|s| format!(", ETA {}", duration(s)))
                            .unwrap_or_default(),
                    );
                }
                "depths" => bar.println(format!(
                    "depths {} (selected on tile {})",
                    list(&v["depths"]),
                    list(&v["selected_on"])
                )),
                "stage" => bar.set_message("stage homed"),
                "state" => {
                    let s = v["state"].as_str().unwrap_or("");
                    // The stream replays the scan's history first (an
                    // `interrupted` before a resume, say): stop only at a
                    // state the scan is still in.
                    if settled(s) {
                        return check();
                    }
                    bar.set_prefix("");
                    bar.set_message(s.to_string());
                }
                _ => {}
            }
            Ok(None)
        },
        // The stream ended without a final state: stop if the scan is
        // settled, else reconnect.
        check,
    );
    bar.finish_and_clear();
    state
}

/// Why a scan is paused or failed: `message (code)` (or the daemon's text).
fn reason(v: &Value) -> Option<String> {
    match v {
        Value::String(s) => Some(s.clone()),
        Value::Object(_) => Some(format!(
            "{} ({})",
            v["message"].as_str().unwrap_or(""),
            v["error"].as_str().unwrap_or("-")
        )),
        _ => None,
    }
}

/// A JSON array's items, `a, b, c`.
fn list(v: &Value) -> String {
    match v.as_array() {
        Some(items) => items
            .iter()
            .map(Value::to_string)
            .collect::<Vec<_>>()
            .join(", "),
        None => v.to_string(),
    }
}

/// `12 s`, `3 min 20 s`, `2 h 05 min`.
fn duration(seconds: f64) -> String {
    let s = seconds.max(0.0).round() as u64;
    match s {
        0..60 => format!("{s} s"),
        60..3600 => format!("{} min {:02} s", s / 60, s % 60),
        _ => format!("{} h {:02} min", s / 3600, s % 3600 / 60),
    }
}

fn status(a: StatusArgs) -> Result<()> {
    let id = scan_id(&a.id)?;
    let daemon = Daemon::new(&a.daemon)?;
    let path = format!("/api/v1/scans/{id}");
    if a.json {
        let mut req = daemon
            .client
            .get(daemon.url(&path))
            .timeout(Duration::from_secs(30));
        if let Some(t) = &daemon.token {
            req = req.bearer_auth(t);
        }
        let resp = send(req)?;
        if !resp.status().is_success() {
            return Err(api_error(resp));
        }
        let text = resp.text()?;
        println!("{}", text.trim_end());
        return Ok(());
    }
    let s = daemon.get(&path)?;
    let tiles = daemon.get(&format!("{path}/tiles"))?;
    let text = |v: &Value| v.as_str().map(String::from);
    match text(&s["label"]) {
        Some(l) => println!("scan      {id} ({l})"),
        None => println!("scan      {id}"),
    }
    println!("state     {}", s["state"].as_str().unwrap_or("?"));
    println!(
        "tiles     {} of {} done, grid {} x {}",
        s["tiles_done"], s["tiles_total"], s["grid"][0], s["grid"][1]
    );
    if let Some(eta) = s["eta_s"].as_f64() {
        println!("eta       {}", duration(eta));
    }
    if let Some(r) = reason(&s["paused_reason"]) {
        println!("paused    {r}");
    }
    if s["error"].is_object() {
        println!(
            "error     {} ({})",
            s["error"]["message"].as_str().unwrap_or(""),
            s["error"]["error"].as_str().unwrap_or("")
        );
    }
    if let Some(m) = s["result"]["mosaics"].as_array() {
        println!("mosaics   {} ({}{path}/mosaics)", m.len(), daemon.base);
    }
    if s["result"]["depths"].is_array() {
        println!("depths    {}", list(&s["result"]["depths"]));
    }
    println!();
    println!("tile  col row  state      attempts  capture");
    for t in tiles.as_array().into_iter().flatten() {
        println!(
            "{:>4}  {:>3} {:>3}  {:<10} {:>8}  {}",
            t["index"].to_string(),
            t["grid"][0].to_string(),
            t["grid"][1].to_string(),
            t["state"].as_str().unwrap_or("?"),
            t["attempts"].to_string(),
            t["capture_id"].as_str().unwrap_or("-")
        );
    }
    Ok(())
}

/// `POST /api/v1/scans/{id}/{action}` (pause, resume, cancel); prints the
/// state the scan is in after it.
fn act(server: &Server, raw: &str, action: &str) -> Result<(Daemon, String)> {
    let id = scan_id(raw)?;
    let daemon = Daemon::new(server)?;
    let s = daemon.post(
        &format!("/api/v1/scans/{id}/{action}"),
        &serde_json::json!({}),
    )?;
    let state = s["state"].as_str().unwrap_or("?");
    let pending = match (action, state) {
        ("pause", "running" | "queued") => ": it pauses at the next tile boundary",
        ("cancel", "running" | "solving") => ": it stops at its current tile",
        _ => "",
    };
    println!("scan {id} {state}{pending}");
    Ok((daemon, id))
}
