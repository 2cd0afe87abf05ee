//! `lamina calibrate`: asks a running daemon to calibrate its rig
//! (`POST /api/v1/calibrations`) and prints the result, or lists the stored
//! artefacts (`GET /api/v1/calibrations`). It talks to the daemon rather than
//! opening the devices itself because the daemon owns them exclusively while
//! it runs (lease slots), stores the artefacts in its data directory and
//! applies the current one to every capture; a second process opening the
//! camera would fail or fight it.

use std::time::Duration;

use anyhow::{Context, Result};
use clap::{Args as ClapArgs, ValueEnum};
use serde_json::{Value, json};

/// What to calibrate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Kind {
    /// Camera → projector map (Gray code + phase shift; put a matte white target in front).
    Align,
    /// Dark and flat fields (projector black and white on a uniform target).
    Field,
    /// Projector and camera ramps: gamma and saturation.
    Response,
    /// Compare a few patterns with the current alignment.
    Drift,
    /// List the stored calibrations.
    List,
}

/// Arguments of `lamina calibrate`.
#[derive(Debug, ClapArgs)]
pub struct Args {
    /// What to do.
    #[arg(value_enum)]
    pub kind: Kind,
    /// The daemon's base URL.
    #[arg(long, default_value = "http://127.0.0.1:7878")]
    pub server: String,
    /// Bearer token (default: LAMINA_TOKEN, else the local daemon's token file).
    #[arg(long)]
    pub token: Option<String>,
    /// Camera exposure, µs (default: the daemon's capture default).
    #[arg(long)]
    pub exposure_us: Option<u32>,
    /// Frames averaged per dark and flat (field).
    #[arg(long)]
    pub frames: Option<usize>,
}

/// Run `lamina calibrate`.
pub fn run(args: Args) -> Result<()> {
    let base = args.server.trim_end_matches('/').to_string();
    let client = reqwest::blocking::Client::builder()
        .connect_timeout(Duration::from_secs(5))
        .timeout(Duration::from_secs(3600))
        .build()?;
    let token = super::capture::token_from(args.token.as_ref());
    let url = format!("{base}/api/v1/calibrations");
    let mut req = if args.kind == Kind::List {
        client.get(&url)
    } else {
        let kind = args
            .kind
            .to_possible_value()
            .map(|v| v.get_name().to_string())
            .unwrap_or_default();
        let mut body = json!({ "kind": kind });
        if let Some(e) = args.exposure_us {
            body["exposure_us"] = json!(e);
        }
        if let Some(n) = args.frames {
            body["frames"] = json!(n);
        }
        client.post(&url).json(&body)
    };
    if let Some(t) = &token {
        req = req.bearer_auth(t);
    }
    let resp = req.send().with_context(|| {
        format!("cannot reach the daemon at {base} (is `lamina serve` running?)")
    })?;
    if !resp.status().is_success() {
        return Err(super::capture::api_error(resp));
    }
    let v: Value = resp.json()?;
    if args.kind == Kind::List {
        println!(
            "alignment required: {}, current: {}",
            v["alignment_required"], v["alignment_current"]
        );
        for c in v["calibrations"].as_array().into_iter().flatten() {
            match c["id"].as_str() {
                Some(id) => println!(
                    "{id}  {}  {}{}",
                    c["created"].as_str().unwrap_or(""),
                    c["kind"].as_str().unwrap_or(""),
                    if c["current"] == true {
                        "  (current)"
                    } else {
                        ""
                    }
                ),
                None => println!(
                    "{}  unusable: {}",
                    c["dir"].as_str().unwrap_or("?"),
                    c["error"]["message"].as_str().unwrap_or("")
                ),
            }
        }
        return Ok(());
    }
    println!("calibration {}", v["id"].as_str().unwrap_or("?"));
    if let Some(r) = v["alignment"]["residuals"].as_object() {
        println!(
            "residuals  RMS {:.3} px, median {:.3} px, p95 {:.3} px, max {:.3} px ({} of {} points); homography alone {:.3} px RMS",
            r["rms_px"].as_f64().unwrap_or(f64::NAN),
            r["median_px"].as_f64().unwrap_or(f64::NAN),
            r["p95_px"].as_f64().unwrap_or(f64::NAN),
            r["max_px"].as_f64().unwrap_or(f64::NAN),
            r["inliers"],
            r["points"],
            r["homography_rms_px"].as_f64().unwrap_or(f64::NAN)
        );
        println!(
            "projector  {} px seen by the camera",
            v["alignment"]["projector_pixels_valid"]
        );
    }
    if let Some(f) = v["field"].as_object() {
        println!(
            "field      dark {:.1} ± {:.1} ADU, flat 1st–99th percentile {:.3}–{:.3} of its mean",
            f["dark_mean_adu"].as_f64().unwrap_or(f64::NAN),
            f["dark_std_adu"].as_f64().unwrap_or(f64::NAN),
            f["flat_p01_relative"].as_f64().unwrap_or(f64::NAN),
            f["flat_p99_relative"].as_f64().unwrap_or(f64::NAN)
        );
    }
    if let Some(r) = v["response"].as_object() {
        println!(
            "response   projector gamma {:.3}, saturated {:.3}% at the capture exposure",
            r["projector_gamma"].as_f64().unwrap_or(f64::NAN),
            100.0 * r["saturated_fraction"].as_f64().unwrap_or(f64::NAN)
        );
        for w in r["warnings"].as_array().into_iter().flatten() {
            eprintln!("warning: {}", w.as_str().unwrap_or(""));
        }
    }
    if let Some(d) = v["drift"].as_object() {
        println!(
            "drift      {:.3} px (threshold {:.3} px) against {}",
            d["drift_px"].as_f64().unwrap_or(f64::NAN),
            d["threshold_px"].as_f64().unwrap_or(f64::NAN),
            v["against"].as_str().unwrap_or("-")
        );
        if d["exceeded"] == true {
            anyhow::bail!("the rig drifted over the threshold: run `lamina calibrate align` again");
        }
    }
    Ok(())
}
