//! Fitting the scattering medium from the capture itself (issue 22, beyond the
//! paper): real media are not Eq. 4. The PSF family of the medium
//! ([`crate::psf::PsfFamily`]; the paper's Eq. 4–5 or the core-tail profile of
//! forward scattering) and its parameters are chosen by the misfit the
//! model-based depth search minimises: for each trial medium the depths are
//! selected on a central crop ([`crate::select::select_model`], Eq. 19 fitted
//! to the raw frames), and the medium whose selected depth set explains the
//! frames best is kept. A coarse grid is tried first, then the best one is
//! refined parameter by parameter.
//!
//! **What the data can tell.** Two layers of unknown depths can be matched by
//! any monotone growth of PSF width with depth: only the *shape* of the
//! profile (core against tail, their change with depth) is identified by the
//! misfit, not the absolute scale of the width-depth law. The depths of a
//! fitted core-tail medium are therefore in its own units: they order the
//! layers and are consistent within a capture (and across the tiles of a scan
//! that reuses the fitted medium), but are not physical optical depths.

use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::error::{Result, SolverError};
use crate::pattern::CheckerPattern;
use crate::plane::Plane;
use crate::psf::{CoreTailPsf, Medium, PsfFamily, depth_grid};
use crate::ratio::{NoStore, PitchShifts, RatioInputs, ratio_matrix};
use crate::select::{ModelSelection, select_model};

/// What [`fit_medium`] tries.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct MediumFitOptions {
    /// Side of the central crop the trial selections fit the model on, px
    /// (default 64).
    pub crop_px: usize,
    /// Candidate depths of the trial selections (default `T = 1.01 … 40.01`
    /// step 0.1: the core-tail depths are in the family's own units and may lie
    /// beyond the default grid of the solve).
    pub candidates: Vec<f64>,
    /// Also try the given medium unchanged (default true).
    pub try_given: bool,
    /// Core widths `s` at `d = 1` px of the coarse grid.
    pub core_px: Vec<f64>,
    /// Growth exponents of the coarse grid.
    pub growths: Vec<f64>,
    /// Tail weights of the coarse grid.
    pub tail_weights: Vec<f64>,
    /// Tail-to-core length ratios of the coarse grid.
    pub tail_ratios: Vec<f64>,
    /// Rounds of the refinement around the best trial: each round tries every
    /// parameter one step up and down, and halves the steps (default 1).
    pub refine_rounds: usize,
    /// Options of the trial selections (the crop is [`Self::crop_px`]; no
    /// careful pass and no exact regime, so that every trial's misfit comes
    /// from fits with the same settings).
    pub selection: ModelSelection,
}

impl Default for MediumFitOptions {
    fn default() -> Self {
        Self {
            crop_px: 64,
            candidates: depth_grid(1.01, 40.01, 0.1).expect("valid grid"),
            try_given: true,
            core_px: vec![0.25],
            growths: vec![1.0, 1.5],
            tail_weights: vec![0.0, 0.3, 0.6],
            tail_ratios: vec![3.0, 6.0],
            refine_rounds: 1,
            selection: ModelSelection {
                max_layers: 3,
                ..ModelSelection::default()
            },
        }
    }
}

/// One medium tried by the fit.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MediumTrial {
    /// The medium.
    pub medium: Medium,
    /// The depths its selection chose on the crop (empty: none off the edges).
    pub depths: Vec<f64>,
    /// Relative residual of Eq. 19 at those depths on the crop (infinite when
    /// no depth was chosen): the fit's score, lower is better.
    pub misfit: f64,
    /// Which stage tried it: `given`, `grid` or `refine`.
    pub stage: String,
}

/// What [`fit_medium`] found.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MediumFit {
    /// The medium of the lowest misfit.
    pub medium: Medium,
    /// Its misfit.
    pub misfit: f64,
    /// The depths its selection chose on the crop.
    pub depths: Vec<f64>,
    /// Every medium tried, in order.
    pub trials: Vec<MediumTrial>,
    /// Wall time of the fit [s].
    pub seconds: f64,
}

/// Everything [`fit_medium`] reads of a capture.
#[derive(Clone, Copy, Debug)]
pub struct FitInput<'a> {
    /// The raw frames with their patterns.
    pub frames: &'a [(CheckerPattern, Plane)],
    /// The direct components per pitch, ascending pitch (Eq. 6).
    pub direct: &'a [Plane],
    /// The pitches and their shifts, ascending pitch (as `direct`).
    pub pitches: &'a [PitchShifts],
}

/// Misfit of the trial selection with `medium` (see the module doc).
fn score(
    input: FitInput<'_>,
    medium: &Medium,
    opts: &MediumFitOptions,
    selection: &ModelSelection,
    cancel: &(dyn Fn() -> bool + Sync),
) -> Result<(Vec<f64>, f64)> {
    let a = ratio_matrix(
        &RatioInputs {
            medium: *medium,
            candidates: opts.candidates.clone(),
            pitches: input.pitches.to_vec(),
        },
        &NoStore,
    )?;
    let sel = select_model(
        input.frames,
        input.direct,
        &a,
        &opts.candidates,
        medium,
        selection,
        cancel,
        &|_, _| {},
    )?;
    let depths = sel.profile.selected_depths();
    let misfit = sel
        .by_layer_count
        .iter()
        .find(|fit| {
            fit.depths.len() == depths.len()
                && fit
                    .depths
                    .iter()
                    .zip(&depths)
                    .all(|(a, b)| (a - b).abs() < 1e-6)
        })
        .map(|fit| fit.misfit)
        .unwrap_or(f64::INFINITY);
    Ok((depths, misfit))
}

/// The core-tail medium with `c` on the given medium's scale and sampling.
fn core_tail(given: &Medium, c: CoreTailPsf) -> Medium {
    given.with_family(PsfFamily::CoreTail(c))
}

/// Fit the medium's PSF family and parameters to a capture (see the module
/// doc). `given` supplies `σ` (the depth scale `d = T/σ`), the kernel radius
/// and normalisation, and is itself tried when [`MediumFitOptions::try_given`].
pub fn fit_medium(
    input: FitInput<'_>,
    given: &Medium,
    opts: &MediumFitOptions,
    cancel: &(dyn Fn() -> bool + Sync),
    progress: &(dyn Fn(u64, u64) + Sync),
) -> Result<MediumFit> {
    given.validate()?;
    if input.frames.is_empty() || input.direct.is_empty() {
        return Err(SolverError::NotEnoughData(
            "fitting the medium needs the raw frames and their direct components".into(),
        ));
    }
    if input.direct.len() != input.pitches.len() {
        return Err(SolverError::SizeMismatch(
            "one direct component per pitch is needed".into(),
        ));
    }
    if opts.candidates.len() < 3 {
        return Err(SolverError::InvalidParameter(
            "the medium fit needs at least three candidate depths".into(),
        ));
    }
    let started = Instant::now();
    let selection = ModelSelection {
        crop_px: opts.crop_px,
        noisy_misfit: f64::INFINITY,
        exact_regime_ratio: 0.0,
        ..opts.selection.clone()
    };
    let grid: Vec<CoreTailPsf> = {
        let mut g = Vec::new();
        for &core_px in &opts.core_px {
            for &growth in &opts.growths {
                for &tail_weight in &opts.tail_weights {
                    // Without a tail its length does not matter: one ratio.
                    let ratios = if tail_weight == 0.0 {
                        &opts.tail_ratios[..opts.tail_ratios.len().min(1)]
                    } else {
                        &opts.tail_ratios[..]
                    };
                    for &tail_ratio in ratios {
                        g.push(CoreTailPsf {
                            core_px,
                            growth,
                            tail_weight,
                            tail_ratio,
                        });
                    }
                }
            }
        }
        g
    };
    let total = (grid.len() + usize::from(opts.try_given) + 8 * opts.refine_rounds) as u64;
    let mut trials: Vec<MediumTrial> = Vec::new();
    let run = |medium: Medium, stage: &str, trials: &mut Vec<MediumTrial>| -> Result<f64> {
        if cancel() {
            return Err(SolverError::Cancelled);
        }
        if let Some(done) = trials.iter().find(|t| t.medium == medium) {
            return Ok(done.misfit);
        }
        let (depths, misfit) = match medium.validate() {
            Ok(()) => score(input, &medium, opts, &selection, cancel)?,
            Err(_) => (Vec::new(), f64::INFINITY),
        };
        trials.push(MediumTrial {
            medium,
            depths,
            misfit,
            stage: stage.to_string(),
        });
        progress(trials.len() as u64, total.max(trials.len() as u64));
        Ok(misfit)
    };
    if opts.try_given {
        run(*given, "given", &mut trials)?;
    }
    for &c in &grid {
        run(core_tail(given, c), "grid", &mut trials)?;
    }
    // Refinement: coordinate steps around the best core-tail trial.
    let best_core_tail = |trials: &[MediumTrial]| {
        trials
            .iter()
            .filter_map(|t| match t.medium.psf_family {
                PsfFamily::CoreTail(c) => Some((c, t.misfit)),
                PsfFamily::Rte => None,
            })
            .min_by(|a, b| a.1.total_cmp(&b.1))
    };
    let mut steps = [1.4_f64, 0.2, 0.15, 1.4]; // × core, + growth, + weight, × ratio
    for _ in 0..opts.refine_rounds {
        let Some((centre, _)) = best_core_tail(&trials) else {
            break;
        };
        for param in 0..4 {
            for up in [false, true] {
                let mut c = centre;
                match (param, up) {
                    (0, true) => c.core_px *= steps[0],
                    (0, false) => c.core_px /= steps[0],
                    (1, true) => c.growth += steps[1],
                    (1, false) => c.growth -= steps[1],
                    (2, true) => c.tail_weight += steps[2],
                    (2, false) => c.tail_weight = (c.tail_weight - steps[2]).max(0.0),
                    (3, true) => c.tail_ratio *= steps[3],
                    _ => c.tail_ratio = (c.tail_ratio / steps[3]).max(1.0),
                }
                if param == 3 && centre.tail_weight == 0.0 {
                    continue;
                }
                run(core_tail(given, c), "refine", &mut trials)?;
            }
        }
        steps = [
            steps[0].sqrt(),
            steps[1] / 2.0,
            steps[2] / 2.0,
            steps[3].sqrt(),
        ];
    }
    let best = trials
        .iter()
        .min_by(|a, b| a.misfit.total_cmp(&b.misfit))
        .cloned()
        .ok_or_else(|| SolverError::NotEnoughData("no medium was tried".into()))?;
    if !best.misfit.is_finite() {
        return Err(SolverError::NotEnoughData(
            "no trial medium gave a depth off the candidate grid's edges".into(),
        ));
    }
    Ok(MediumFit {
        medium: best.medium,
        misfit: best.misfit,
        depths: best.depths,
        trials,
        seconds: started.elapsed().as_secs_f64(),
    })
}
