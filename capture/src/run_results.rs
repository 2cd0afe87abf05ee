//! A solve's `results/` directory as a whole: the typed [`Summary`]
//! (`summary.json`), [`write_results`], which writes a solve's slices, depth
//! profile, thickness map and summary and swaps them in atomically, and
//! [`read_summary`]. The daemon's solver thread and `lamina solve` write
//! through [`write_results`]; the HTTP API reads through [`read_summary`], so
//! the format is defined once, here.
//!
//! ```text
//! results/summary.json        Summary
//! results/slices.ome.tiff     every slice, shallow to deep: one OME-TIFF
//!                             stack (float32, optical depths, scale)
//! results/slice_<i>.tiff      slice i alone (one-plane OME-TIFF, float32)
//! results/slice_<i>.png       its 8-bit preview
//! results/depth_profile.json  (+ .svg) what the depth selection scored
//! results/thickness.tiff      (+ .png) the relative thickness map, if asked
//! ```

use std::path::{Path, PathBuf};

use lamina_solver::Plane;
use lamina_solver::metrics::zncc;
use lamina_solver::pipeline::{DepthChoice, SolveOptions, SolveOutput};
use serde::{Deserialize, Serialize};

use crate::atomic::{sync_dir, write_atomic};
use crate::error::{CaptureError, Result};
use crate::ome_stack::{Provenance, VALUE_MEANING, write_ome_stack};
use crate::results::{DepthProfile, write_depth_profile, write_slice, write_thickness};

/// The summary file's name in a results directory.
pub const SUMMARY_FILE: &str = "summary.json";

/// The OME-TIFF stack of every slice in a results directory.
pub const SLICE_STACK_FILE: &str = "slices.ome.tiff";

/// `results/summary.json`: what a solve found and how.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq, schemars::JsonSchema)]
pub struct Summary {
    /// The depths of the slices, optical depth `T`, shallow to deep.
    pub depths: Vec<f64>,
    /// The slice files, in the order of `depths`.
    pub slices: Vec<String>,
    /// Every slice in one OME-TIFF stack, in the order of `depths`
    /// (absent in results written before it existed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stack: Option<String>,
    /// What the slices' values are.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub values: Option<String>,
    /// Millimetres per pixel on the painting, when the rig's scale was known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mm_per_px: Option<f64>,
    /// How the slices were recovered (`model`, `hfi`).
    pub method: String,
    /// How the depths were chosen (`model`, `paper`, or `given`).
    pub select: String,
    /// Wall time of the solve, s.
    pub seconds: f64,
    /// ZNCC of each ground-truth layer against the slice at the nearest
    /// depth (simulated captures only).
    pub truth_zncc: Vec<TruthScore>,
    /// The solver's diagnostics (free JSON).
    #[serde(default)]
    pub diagnostics: serde_json::Value,
    /// The medium the slices were solved with, and whether it was fitted to
    /// this capture (absent in results written before it existed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub medium: Option<SummaryMedium>,
    /// How firmly the frames fix the automatically selected depths (absent
    /// when the depths were given, for `--select paper`, and in results
    /// written before it existed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub selection: Option<SummarySelection>,
    /// `lamina <version>`.
    pub software: String,
}

/// `summary.json`'s `selection`: the confidence of the model-based depth
/// selection (`depth_profile.svg` plots the same curves).
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq, schemars::JsonSchema)]
pub struct SummarySelection {
    /// Every selected depth is pinned by the frames; when false, do not
    /// trust the depths (or the slices' assignment to them) without checking.
    pub well_determined: bool,
    /// Why not, in one sentence for the operator (absent when well determined).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub message: Option<String>,
    /// Per selected depth: the misfit curve, its curvature and interval.
    pub depths: Vec<lamina_solver::select::DepthConfidence>,
}

impl SummarySelection {
    /// The record of `output`'s selection, when it has confidence curves or
    /// was ill-fitted (a depth on the edge of the range: then no curves, and
    /// never well determined).
    pub fn of(output: &SolveOutput) -> Option<Self> {
        let profile = output.profile.as_ref()?;
        let edge = profile.ill_fitted.as_ref().map(|ill| ill.message.clone());
        if profile.confidence.is_empty() && edge.is_none() {
            return None;
        }
        let reasons: Vec<String> = edge.into_iter().chain(profile.ill_determined()).collect();
        Some(Self {
            well_determined: reasons.is_empty(),
            message: (!reasons.is_empty()).then(|| reasons.join("; ")),
            depths: profile.confidence.clone(),
        })
    }
}

/// `summary.json`'s `medium`: the PSF model behind the slices.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq, schemars::JsonSchema)]
pub struct SummaryMedium {
    /// The medium (`q`, `σ`, the kernel sampling and its PSF family: Eq. 4–5
    /// unless `psf_family` says `core_tail`).
    pub parameters: lamina_solver::Medium,
    /// Fitted to this capture's frames (`lamina solve --medium fit`, a
    /// request's `"medium": "fit"` or `[medium] fit = true`); false when it
    /// was given (the manifest's or the config's, or a medium a scan fitted
    /// on an earlier tile).
    pub fitted: bool,
    /// Whether the depths are optical depths `T = σ·d` of the medium (true
    /// for Eq. 4–5). False for a fitted core-tail family: its depths are
    /// only an ordering (any pair of them fits as well with a rescaled
    /// shape), so compare slices and layer counts, never their `T`.
    pub depths_are_optical: bool,
    /// What the fit tried and scored (every trial medium with its misfit),
    /// when it was fitted.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fit: Option<serde_json::Value>,
}

impl SummaryMedium {
    /// The record of `output`'s medium.
    pub fn of(output: &SolveOutput) -> Self {
        Self {
            parameters: output.medium,
            fitted: output.medium_fit.is_some(),
            depths_are_optical: output.medium.psf_family.is_rte(),
            fit: output
                .medium_fit
                .as_ref()
                .and_then(|f| serde_json::to_value(f).ok()),
        }
    }
}

/// One ground-truth layer against the slice nearest its depth.
#[derive(Serialize, Deserialize, Debug, Clone, Copy, PartialEq, schemars::JsonSchema)]
pub struct TruthScore {
    /// The layer's depth.
    pub truth_depth: f64,
    /// The depth of the slice it is scored against.
    pub slice_depth: f64,
    /// Their zero-normalised cross-correlation.
    pub zncc: f64,
    /// Crosstalk: the largest departure of this layer's ZNCC with any *other*
    /// slice from its ZNCC with that slice's own truth layer,
    /// `|ZNCC(layer, slice) − ZNCC(layer, slice's layer)|` (0 when there is no
    /// other slice). A slice that carries this layer's structure although it
    /// recovers another depth scores high; what the layers share does not.
    #[serde(default)]
    pub crosstalk: f64,
}

/// ZNCC of each truth layer against the slice at the nearest recovered depth,
/// and its crosstalk into the other slices.
pub fn truth_scores(output: &SolveOutput, truth: &[(f64, Plane)]) -> Vec<TruthScore> {
    truth
        .iter()
        .filter_map(|(t, plane)| {
            let (i, _) = output
                .depths
                .iter()
                .enumerate()
                .min_by(|a, b| (a.1 - t).abs().total_cmp(&(b.1 - t).abs()))?;
            // The truth each other slice recovers: the one nearest its depth.
            let own_truth = |depth: f64| {
                truth
                    .iter()
                    .min_by(|a, b| (a.0 - depth).abs().total_cmp(&(b.0 - depth).abs()))
                    .map(|(_, p)| p)
            };
            let crosstalk = output
                .slices
                .iter()
                .zip(&output.depths)
                .enumerate()
                .filter(|&(j, (s, _))| j != i && plane.same_size(s))
                .filter_map(|(_, (s, &d))| {
                    // A second slice of this same layer is not crosstalk.
                    let own =
                        own_truth(d).filter(|o| o.same_size(s) && !std::ptr::eq(*o, plane))?;
                    Some(lamina_solver::metrics::crosstalk(s, own, plane))
                })
                .fold(0.0, f64::max);
            plane.same_size(&output.slices[i]).then(|| TruthScore {
                truth_depth: *t,
                slice_depth: output.depths[i],
                zncc: zncc(plane, &output.slices[i]),
                crosstalk,
            })
        })
        .collect()
}

/// Writes a solve's results into `out` (normally `<capture>/results`).
///
/// Everything is written into a staging directory beside `out`, which then
/// replaces `out` in two renames: a failed write leaves earlier results as
/// they were, and no stale file of an earlier run (more slices, a thickness
/// map) survives next to the new summary. `provenance` names the writer
/// (`lamina 0.1.0`), the capture and its scale, for the slices' metadata.
/// Returns the summary written.
pub fn write_results(
    out: &Path,
    output: &SolveOutput,
    truth: &[(f64, Plane)],
    options: &SolveOptions,
    seconds: f64,
    provenance: &Provenance,
) -> Result<Summary> {
    let staging = sibling(out, "partial");
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |e| CaptureError::io(&path, e)
    };
    if staging.exists() {
        std::fs::remove_dir_all(&staging).map_err(io(&staging))?;
    }
    std::fs::create_dir_all(&staging).map_err(io(&staging))?;
    let written = write_into(&staging, output, truth, options, seconds, provenance);
    if written.is_err() {
        let _ = std::fs::remove_dir_all(&staging);
        return written;
    }
    let old = sibling(out, "old");
    if old.exists() {
        std::fs::remove_dir_all(&old).map_err(io(&old))?;
    }
    if out.exists() {
        std::fs::rename(out, &old).map_err(io(out))?;
    }
    std::fs::rename(&staging, out).map_err(io(out))?;
    if let Some(parent) = out.parent() {
        let parent = if parent.as_os_str().is_empty() {
            Path::new(".")
        } else {
            parent
        };
        sync_dir(parent).map_err(io(parent))?;
    }
    if old.exists() {
        std::fs::remove_dir_all(&old).map_err(io(&old))?;
    }
    written
}

/// Reads `results/summary.json`.
pub fn read_summary(results: &Path) -> Result<Summary> {
    let path = results.join(SUMMARY_FILE);
    let text = std::fs::read_to_string(&path).map_err(|e| CaptureError::io(&path, e))?;
    serde_json::from_str(&text).map_err(|e| CaptureError::BadManifest {
        path,
        reason: e.to_string(),
    })
}

/// `DIR/results` → `DIR/.results.<tag>`.
fn sibling(out: &Path, tag: &str) -> PathBuf {
    let name = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "results".into());
    out.with_file_name(format!(".{name}.{tag}"))
}

fn write_into(
    out: &Path,
    output: &SolveOutput,
    truth: &[(f64, Plane)],
    options: &SolveOptions,
    seconds: f64,
    provenance: &Provenance,
) -> Result<Summary> {
    for (i, s) in output.slices.iter().enumerate() {
        let depth = output.depths.get(i).copied().unwrap_or(f64::NAN);
        write_slice(out, i, s, depth, provenance)?;
    }
    let stack = if output.slices.is_empty() {
        None
    } else {
        let planes: Vec<&Plane> = output.slices.iter().collect();
        write_ome_stack(
            &out.join(SLICE_STACK_FILE),
            &planes,
            &output.depths,
            provenance,
        )?;
        Some(SLICE_STACK_FILE.to_string())
    };
    if let Some(p) = &output.profile {
        let profile = DepthProfile {
            candidates: p.candidates.clone(),
            score: p.score.clone(),
            score_name: output.profile_score.clone(),
            selected: p.selected_depths(),
            method: format!("{:?}", options.select).to_lowercase(),
            extra: serde_json::json!({ "smoothed": p.smoothed }),
            confidence: p.confidence.clone(),
        };
        write_depth_profile(out, &profile)?;
    }
    if let Some(t) = &output.thickness {
        write_thickness(out, t)?;
    }
    let summary = Summary {
        depths: output.depths.clone(),
        slices: (0..output.slices.len())
            .map(|i| format!("slice_{i}.tiff"))
            .collect(),
        stack,
        values: Some(VALUE_MEANING.to_string()),
        mm_per_px: provenance.mm_per_px,
        method: format!("{:?}", options.method).to_lowercase(),
        select: match options.depths {
            DepthChoice::Auto => format!("{:?}", options.select).to_lowercase(),
            _ => "given".into(),
        },
        seconds,
        truth_zncc: truth_scores(output, truth),
        diagnostics: output.diagnostics.clone(),
        medium: Some(SummaryMedium::of(output)),
        selection: match options.depths {
            DepthChoice::Auto => SummarySelection::of(output),
            _ => None,
        },
        software: provenance.software.clone(),
    };
    let path = out.join(SUMMARY_FILE);
    let text = serde_json::to_string_pretty(&summary).map_err(|e| CaptureError::InvalidInput {
        path: path.clone(),
        reason: e.to_string(),
    })?;
    write_atomic(&path, text.as_bytes()).map_err(|e| CaptureError::io(&path, e))?;
    Ok(summary)
}
