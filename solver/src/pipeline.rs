//! The whole solve of one capture, frame by frame: separation (Eq. 6) streams as
//! frames arrive; `finish` builds the ratio matrix (Eq. 14), selects the
//! informative depths (Eq. 15–16, or the model-based search), recovers the slices
//! (Eq. 17, optionally refined by the model-based inversion of Eq. 19) and the
//! relative thickness map. Asked to ([`MediumChoice::Fit`]), it first fits the
//! medium's PSF family to the capture ([`crate::medium_fit`]) and solves with
//! the fitted medium.
//!
//! The daemon and `lamina solve` both drive this type, so a capture solves the
//! same way whether it streams off a rig or is read from disk.

use std::collections::BTreeMap;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::error::{Result, SolverError};
use crate::lasso::{DEFAULT_RELATIVE_LAMBDA, NonNegativeLasso, PixelSupports, solve_image};
use crate::medium_fit::{FitInput, MediumFit, MediumFitOptions, fit_medium};
use crate::model::{ModelOptions, invert};
use crate::pattern::CheckerPattern;
use crate::plane::Plane;
use crate::psf::{Medium, default_candidates};
use crate::ratio::{PitchShifts, RatioInputs, RatioStore, ratio_matrix};
use crate::recover::{Recovery, recover_slices};
use crate::select::{DepthProfile, ModelSelection, PaperSelection, select_model, select_paper};
use crate::separate::{Separation, StreamingSeparator};
use crate::thickness::thickness_map;

/// Which depths to recover.
#[derive(Clone, Debug, PartialEq, Default)]
pub enum DepthChoice {
    /// Select them from the data.
    #[default]
    Auto,
    /// These optical depths, as given.
    Given(Vec<f64>),
    /// These optical depths, as given, and the selection run as well for
    /// the record: what it would have chosen alone goes into the
    /// diagnostics (`selection_alone`, or `selection_alone_error` when it
    /// finds nothing), and does not change the slices. A scan solves its
    /// tiles so at the depths chosen on its sample tiles.
    GivenRecordingSelection(Vec<f64>),
}

impl DepthChoice {
    /// The depths given, if any.
    pub fn given(&self) -> Option<&[f64]> {
        match self {
            Self::Auto => None,
            Self::Given(d) | Self::GivenRecordingSelection(d) => Some(d),
        }
    }

    /// Whether the selection runs.
    pub fn selects(&self) -> bool {
        !matches!(self, Self::Given(_))
    }
}

/// How depths are selected when [`DepthChoice::Auto`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SelectMethod {
    /// The paper's per-pixel lasso and peak counting (Eq. 15–16).
    Paper,
    /// Model-based search over depth sets on the residual of Eq. 19 (default).
    #[default]
    Model,
}

/// How slices are recovered once depths are known.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// HFI direct components and the pseudo-inverse of Eq. 17 (the paper).
    Hfi,
    /// Eq. 17 refined by fitting Eq. 19 to all frames at once (default).
    #[default]
    Model,
}

/// Which medium a solve uses.
// The fit's options are large, but a solve holds one choice: no box.
#[allow(clippy::large_enum_variant)]
#[derive(Clone, Debug, PartialEq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MediumChoice {
    /// The medium the pipeline was made with (default). A scan reuses a
    /// fitted medium so: the [`SolveOutput::medium`] of a fit, given.
    #[default]
    Given,
    /// Fitted from the capture before the depths are selected (see
    /// [`crate::medium_fit`]); the given medium supplies `σ` and the kernel
    /// sampling, and is one of the trials.
    Fit(MediumFitOptions),
}

/// What a solve does.
#[derive(Clone, Debug)]
pub struct SolveOptions {
    /// The medium: as given, or fitted from the capture.
    pub medium: MediumChoice,
    /// Candidate depths for selection (default `T = 1.01 … 20.01` step 0.05).
    pub candidates: Vec<f64>,
    /// Depths: automatic or given.
    pub depths: DepthChoice,
    /// Selection method when automatic.
    pub select: SelectMethod,
    /// Recovery method.
    pub method: Method,
    /// Relative `λ` of Eq. 15 (`λ = lam · λ_max(D(c))`).
    pub lambda_rel: f64,
    /// Peak picking of the paper's selection.
    pub paper: PaperSelection,
    /// Options of the model-based selection.
    pub model_selection: ModelSelection,
    /// Eq. 17 least squares or non-negative.
    pub recovery: Recovery,
    /// Thickness map with this patch size, when `Some`.
    pub thickness_patch: Option<usize>,
    /// Options of the model-based inversion.
    pub model: ModelOptions,
    /// When the model-based selection puts a depth on the last candidate, the
    /// grid is extended (same step, by its own span) up to this depth and the
    /// search run again (default 40.01; on the first candidate it is extended
    /// down to at most 1.01, where Eq. 4 ends). A depth still on an edge is
    /// never returned as a layer (see [`crate::select::IllFitted`]).
    pub max_candidate_t: f64,
}

/// Depths the candidate grid is never extended beyond: Eq. 4 needs `T > 1`.
const MIN_CANDIDATE_T: f64 = 1.01;

/// The candidate grid extended beyond the edges that `edge_depths` touch (by
/// the grid's span, same step, within `MIN_CANDIDATE_T..=max_t`), or `None`
/// when it cannot grow there.
fn widened_candidates(candidates: &[f64], edge_depths: &[f64], max_t: f64) -> Option<Vec<f64>> {
    let n = candidates.len();
    if n < 2 {
        return None;
    }
    let (lo, hi) = (candidates[0], candidates[n - 1]);
    let step = (hi - lo) / (n - 1) as f64;
    let half = 0.5 * step;
    let span = hi - lo;
    let at_lo = edge_depths.iter().any(|t| (t - lo).abs() <= half);
    let at_hi = edge_depths.iter().any(|t| (t - hi).abs() <= half);
    // Whole steps, so that the old candidates stay on the grid.
    let below = if at_lo {
        ((lo - MIN_CANDIDATE_T.max(lo - span)) / step + 1e-9).floor() as usize
    } else {
        0
    };
    let above = if at_hi {
        ((max_t.min(hi + span) - hi) / step + 1e-9).floor() as usize
    } else {
        0
    };
    if below == 0 && above == 0 {
        return None;
    }
    let round = |t: f64| (t * 1e9).round() / 1e9;
    let mut grid: Vec<f64> = (1..=below)
        .rev()
        .map(|k| round(lo - k as f64 * step))
        .collect();
    grid.extend_from_slice(candidates);
    grid.extend((1..=above).map(|k| round(hi + k as f64 * step)));
    Some(grid)
}

impl Default for SolveOptions {
    fn default() -> Self {
        Self {
            medium: MediumChoice::Given,
            candidates: default_candidates(),
            depths: DepthChoice::Auto,
            select: SelectMethod::default(),
            method: Method::default(),
            lambda_rel: DEFAULT_RELATIVE_LAMBDA,
            paper: PaperSelection::default(),
            model_selection: ModelSelection::default(),
            recovery: Recovery::LeastSquares,
            thickness_patch: None,
            model: ModelOptions::default(),
            max_candidate_t: 40.01,
        }
    }
}

/// The stages a solve reports progress in.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    /// Fitting the medium ([`MediumChoice::Fit`]).
    MediumFit,
    /// Building the ratio matrix `A` (Eq. 14).
    Ratio,
    /// Per-pixel lasso (Eq. 15).
    Lasso,
    /// Choosing depths (Eq. 16 or the model-based search).
    Select,
    /// Eq. 17.
    Recover,
    /// Model-based inversion (Eq. 19).
    Model,
    /// Patch-based thickness.
    Thickness,
}

/// Progress callback: `(stage, done, total)`; called from worker threads.
pub type ProgressFn<'a> = &'a (dyn Fn(Stage, u64, u64) + Sync);
/// Cancellation check, polled between and inside stages.
pub type CancelFn<'a> = &'a (dyn Fn() -> bool + Sync);

/// Everything a solve produced.
#[derive(Clone, Debug)]
pub struct SolveOutput {
    /// The recovered optical depths, shallow to deep.
    pub depths: Vec<f64>,
    /// One slice per depth.
    pub slices: Vec<Plane>,
    /// The depth profile the selection looked at (absent when depths were given).
    pub profile: Option<DepthProfile>,
    /// Name of the profile's score (for plots).
    pub profile_score: String,
    /// Relative thickness map, when asked for.
    pub thickness: Option<Plane>,
    /// Direct/global components per pitch, ascending pitch.
    pub separations: Vec<Separation>,
    /// Diagnostics (timings, residuals, counts) as JSON.
    pub diagnostics: serde_json::Value,
    /// The medium the slices were solved with: the given one, or the fitted.
    pub medium: Medium,
    /// The medium fit with its trials, when [`MediumChoice::Fit`].
    pub medium_fit: Option<MediumFit>,
}

/// One capture's solve, fed frame by frame.
#[derive(Debug)]
pub struct Pipeline {
    medium: Medium,
    opts: SolveOptions,
    separator: StreamingSeparator,
    shifts: BTreeMap<u32, Vec<[i64; 2]>>,
    frames: Vec<(CheckerPattern, Plane)>,
    keep_frames: bool,
}

impl Pipeline {
    /// A pipeline for frames of `medium` solved with `opts`.
    pub fn new(medium: Medium, opts: SolveOptions) -> Result<Self> {
        medium.validate()?;
        if let Some(d) = opts.depths.given() {
            if d.is_empty() {
                return Err(SolverError::InvalidParameter("no depths given".into()));
            }
            if let Some(&t) = d.iter().find(|&&t| !(t > 1.0)) {
                return Err(SolverError::DepthTooShallow(t));
            }
        }
        if opts.candidates.is_empty() {
            return Err(SolverError::InvalidParameter("empty candidate grid".into()));
        }
        let keep_frames = opts.method == Method::Model
            || (opts.depths.selects() && opts.select == SelectMethod::Model)
            || matches!(opts.medium, MediumChoice::Fit(_));
        Ok(Self {
            medium,
            opts,
            separator: StreamingSeparator::new(),
            shifts: BTreeMap::new(),
            frames: Vec::new(),
            keep_frames,
        })
    }

    /// Fold in one frame.
    pub fn push(&mut self, pattern: CheckerPattern, frame: Plane) -> Result<()> {
        self.separator.push(&pattern, &frame)?;
        self.shifts
            .entry(pattern.pitch_px)
            .or_default()
            .push(pattern.shift_px);
        if self.keep_frames {
            self.frames.push((pattern, frame));
        }
        Ok(())
    }

    /// Frames pushed so far.
    pub fn frames_received(&self) -> usize {
        self.shifts.values().map(Vec::len).sum()
    }

    /// Run everything after the last frame.
    pub fn finish(
        self,
        store: &dyn RatioStore,
        cancel: CancelFn<'_>,
        progress: ProgressFn<'_>,
    ) -> Result<SolveOutput> {
        let Pipeline {
            medium,
            opts,
            separator,
            shifts,
            frames,
            ..
        } = self;
        let mut diag = serde_json::Map::new();
        let separations = separator.finish()?;
        let pitches: Vec<PitchShifts> = shifts
            .into_iter()
            .map(|(pitch_px, shifts)| PitchShifts { pitch_px, shifts })
            .collect();
        let direct: Vec<Plane> = separations.iter().map(|s| s.direct.clone()).collect();
        let (w, h) = (direct[0].width, direct[0].height);
        let check = || {
            if cancel() {
                Err(SolverError::Cancelled)
            } else {
                Ok(())
            }
        };

        // The medium: as given, or fitted to this capture.
        let mut medium_fit = None;
        let medium = match &opts.medium {
            MediumChoice::Given => medium,
            MediumChoice::Fit(fit_opts) => {
                let started = Instant::now();
                let fit = fit_medium(
                    FitInput {
                        frames: &frames,
                        direct: &direct,
                        pitches: &pitches,
                    },
                    &medium,
                    fit_opts,
                    cancel,
                    &|done, total| progress(Stage::MediumFit, done, total),
                )?;
                diag.insert(
                    "medium_fit_seconds".into(),
                    started.elapsed().as_secs_f64().into(),
                );
                diag.insert(
                    "medium_fit_model_misfit".into(),
                    serde_json::to_value(fit.model_misfit).unwrap_or_default(),
                );
                let fitted = fit.medium;
                medium_fit = Some(fit);
                fitted
            }
        };
        check()?;

        // Which candidate grid the ratio matrix needs.
        let needs_lasso = opts.thickness_patch.is_some()
            || (opts.depths.selects() && opts.select == SelectMethod::Paper);
        let started = Instant::now();
        progress(Stage::Ratio, 0, 1);
        let a_full = if needs_lasso || opts.depths.selects() {
            Some(ratio_matrix(
                &RatioInputs {
                    medium,
                    candidates: opts.candidates.clone(),
                    pitches: pitches.clone(),
                },
                store,
            )?)
        } else {
            None
        };
        progress(Stage::Ratio, 1, 1);
        diag.insert(
            "ratio_seconds".into(),
            started.elapsed().as_secs_f64().into(),
        );
        check()?;

        let mut supports: Option<PixelSupports> = None;
        if needs_lasso {
            let a = a_full.as_ref().expect("built above");
            let started = Instant::now();
            let problem = NonNegativeLasso::new(a)?;
            let total = (w * h) as u64;
            let s = solve_image(&problem, &direct, opts.lambda_rel, cancel, &|done| {
                progress(Stage::Lasso, done as u64, total)
            })?;
            let secs = started.elapsed().as_secs_f64();
            diag.insert("lasso_seconds".into(), secs.into());
            diag.insert(
                "lasso_pixels_per_second".into(),
                ((w * h) as f64 / secs.max(1e-9)).into(),
            );
            diag.insert("lasso_non_converged".into(), s.non_converged.into());
            supports = Some(s);
        }
        check()?;

        let started = Instant::now();
        let sorted = |d: &[f64]| {
            let mut d = d.to_vec();
            d.sort_by(f64::total_cmp);
            d
        };
        let mut select = || -> Result<(Vec<f64>, Option<DepthProfile>, String)> {
            Ok(match opts.select {
                SelectMethod::Paper => {
                    progress(Stage::Select, 0, 1);
                    let counts = supports.as_ref().expect("lasso ran").counts_per_candidate();
                    let p = select_paper(&opts.candidates, &counts, &opts.paper)?;
                    progress(Stage::Select, 1, 1);
                    if let Some(ill) = &p.ill_fitted {
                        diag.insert(
                            "selection_ill_fitted".into(),
                            serde_json::to_value(ill).unwrap_or_default(),
                        );
                    }
                    (
                        p.selected_depths(),
                        Some(p),
                        "f(T): pixels with a non-zero lasso coefficient (Eq. 16)".to_string(),
                    )
                }
                SelectMethod::Model => {
                    let a = a_full.as_ref().expect("built above");
                    let run = |a: &nalgebra::DMatrix<f64>, candidates: &[f64]| {
                        select_model(
                            &frames,
                            &direct,
                            a,
                            candidates,
                            &medium,
                            &opts.model_selection,
                            cancel,
                            &|done, total| progress(Stage::Select, done, total),
                        )
                    };
                    let mut sel = run(a, &opts.candidates)?;
                    // A depth on an edge: search again on a wider grid when it can grow.
                    let wider = sel.profile.ill_fitted.as_ref().and_then(|ill| {
                        widened_candidates(&opts.candidates, &ill.edge_depths, opts.max_candidate_t)
                    });
                    if let Some(wider) = wider {
                        let first = sel.profile.ill_fitted.clone().expect("ill-fitted");
                        let a_wide = ratio_matrix(
                            &RatioInputs {
                                medium,
                                candidates: wider.clone(),
                                pitches: pitches.clone(),
                            },
                            store,
                        )?;
                        let mut again = run(&a_wide, &wider)?;
                        let from = [
                            opts.candidates[0],
                            opts.candidates[opts.candidates.len() - 1],
                        ];
                        diag.insert(
                            "selection_widened".into(),
                            serde_json::json!({
                                "from": from,
                                "to": [wider[0], wider[wider.len() - 1]],
                                "edge_depths": first.edge_depths,
                                "first_depths": sel.profile.selected_depths(),
                            }),
                        );
                        if let Some(ill) = again.profile.ill_fitted.as_mut() {
                            ill.widened_from = Some(from);
                        }
                        again.trace.splice(0..0, sel.trace);
                        sel = again;
                    }
                    if let Some(ill) = &sel.profile.ill_fitted {
                        diag.insert(
                            "selection_ill_fitted".into(),
                            serde_json::to_value(ill).unwrap_or_default(),
                        );
                    }
                    diag.insert(
                        "selection_fits".into(),
                        serde_json::to_value(&sel.trace).unwrap_or_default(),
                    );
                    diag.insert(
                        "selection_by_layer_count".into(),
                        serde_json::to_value(&sel.by_layer_count).unwrap_or_default(),
                    );
                    diag.insert("selection_careful_pass".into(), sel.careful_pass.into());
                    diag.insert("selection_exact_fit".into(), sel.exact_fit.into());
                    diag.insert(
                        "selection_confidence".into(),
                        serde_json::to_value(&sel.profile.confidence).unwrap_or_default(),
                    );
                    if let Some(other) = &sel.other_basin {
                        diag.insert(
                            "selection_other_basin".into(),
                            serde_json::to_value(other).unwrap_or_default(),
                        );
                    }
                    if let Some(why) = sel.profile.ill_determined() {
                        diag.insert("selection_ill_determined".into(), why.into());
                    }
                    let score = sel.score_name.clone();
                    (sel.profile.selected_depths(), Some(sel.profile), score)
                }
            })
        };
        let selected = match &opts.depths {
            DepthChoice::Given(d) => Ok((sorted(d), None, String::new())),
            DepthChoice::Auto => select(),
            DepthChoice::GivenRecordingSelection(d) => {
                let alone = select();
                let given = sorted(d);
                match alone {
                    Ok((chosen, profile, score)) => {
                        diag.insert("selection_alone".into(), serde_json::json!(chosen));
                        Ok((given, profile, score))
                    }
                    Err(SolverError::Cancelled) => Err(SolverError::Cancelled),
                    Err(e) => {
                        diag.insert("selection_alone_error".into(), e.to_string().into());
                        Ok((given, None, String::new()))
                    }
                }
            }
        };
        let (depths, profile, profile_score) = selected?;
        diag.insert(
            "select_seconds".into(),
            started.elapsed().as_secs_f64().into(),
        );
        if depths.is_empty() {
            let why = diag
                .get("selection_ill_fitted")
                .and_then(|v| v.get("message"))
                .and_then(|m| m.as_str())
                .map(|m| format!(" (ill-fitted: {m})"))
                .unwrap_or_default();
            return Err(SolverError::NotEnoughData(format!(
                "no informative depth was found{why}"
            )));
        }
        check()?;

        // Eq. 17 at the chosen depths.
        let started = Instant::now();
        progress(Stage::Recover, 0, 1);
        let a_sel = ratio_matrix(
            &RatioInputs {
                medium,
                candidates: depths.clone(),
                pitches,
            },
            store,
        )?;
        let mut slices = recover_slices(&a_sel, &direct, opts.recovery)?;
        progress(Stage::Recover, 1, 1);
        diag.insert(
            "recover_seconds".into(),
            started.elapsed().as_secs_f64().into(),
        );
        check()?;

        if opts.method == Method::Model {
            let started = Instant::now();
            // Depths the search fitted exactly: the frames are noise-free, and
            // the final fit needs only a trace of the penalty.
            let exactly_fitted = matches!(opts.depths, DepthChoice::Auto)
                && diag.get("selection_exact_fit") == Some(&serde_json::Value::Bool(true));
            let model_opts = if exactly_fitted {
                ModelOptions {
                    regularization: opts
                        .model
                        .regularization
                        .min(opts.model_selection.exact_slice_regularization),
                    max_iterations: opts
                        .model
                        .max_iterations
                        .max(opts.model_selection.exact_slice_iterations),
                    ..opts.model
                }
            } else {
                opts.model
            };
            // The cap holds for the warm-up and the full fit each.
            let passes = if model_opts.warm_up_pitch_stride > 1 {
                2
            } else {
                1
            };
            let total = (passes * model_opts.max_iterations) as u64;
            let fit = invert(
                &frames,
                &depths,
                &medium,
                Some(&slices),
                &model_opts,
                cancel,
                &|it, _res| progress(Stage::Model, it as u64, total),
            )?;
            diag.insert(
                "model_seconds".into(),
                started.elapsed().as_secs_f64().into(),
            );
            diag.insert("model_iterations".into(), fit.iterations.into());
            // The fit's settings, so a summary says how its slices were made.
            diag.insert(
                "model_regularization".into(),
                model_opts.regularization.into(),
            );
            // Each layer's share of the penalty (`PenaltyWeights`).
            diag.insert(
                "model_penalty_shares".into(),
                fit.penalty_shares.clone().into(),
            );
            diag.insert(
                "model_stall_tolerance".into(),
                model_opts.stall_tolerance.into(),
            );
            diag.insert(
                "model_warm_up_iterations".into(),
                fit.warm_up_iterations.into(),
            );
            diag.insert(
                "model_relative_residual".into(),
                fit.relative_residual.into(),
            );
            slices = fit.slices;
        }
        check()?;

        let thickness = match (opts.thickness_patch, &supports) {
            (Some(patch), Some(s)) => {
                progress(Stage::Thickness, 0, 1);
                let t = thickness_map(w, h, &opts.candidates, |k| s.pixel(k).0, patch)?;
                progress(Stage::Thickness, 1, 1);
                Some(t)
            }
            _ => None,
        };
        Ok(SolveOutput {
            depths,
            slices,
            profile,
            profile_score,
            thickness,
            separations,
            diagnostics: serde_json::Value::Object(diag),
            medium,
            medium_fit,
        })
    }
}
