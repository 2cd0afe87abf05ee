//! Fitting the scattering medium from the capture itself (issue 22, beyond the
//! paper): real media are not Eq. 4. The PSF family of the medium
//! ([`crate::psf::PsfFamily`]: the paper's Eq. 4–5, or the core-tail profile of
//! forward scattering, [`CoreTailPsf`]) and its parameters are chosen by the
//! misfit the model-based depth search minimises ([`crate::select::model`]:
//! the raw frames of a central crop fitted with Eq. 19):
//!
//! 1. **The given medium.** The model-based selection (at most two layers) is
//!    run on the crop with the medium as given; its depth pair and misfit are
//!    recorded. (Without the confirmation, the best pair of the Eq. 12
//!    screening stands in for the pair.)
//! 2. **The shape at held depths.** The core-tail parameters are fitted by
//!    Nelder–Mead searches (from a few starting shapes) on the Eq. 19 misfit
//!    of the crop with the layers held at a pair (fits of a fixed number of
//!    iterations from the Eq. 17 start, so that every shape is scored alike):
//!    the given medium's pair, and a nominal one
//!    ([`MediumFitOptions::nominal_pair`]).
//! 3. **Confirmation.** The model-based selection is run again with the best
//!    core-tail medium of each pair, its pair search also started from that
//!    held pair ([`MediumFitOptions::seed_held_pair`]), and the medium with
//!    the lowest selection misfit (the given one included) is kept. The seed
//!    makes the confirmation score a shape no worse than at the pair it was
//!    fitted for: searched from the Eq. 12 valley alone, the selection can
//!    miss that pair's basin (one g = 0.95 capture: held misfits 2.4e-5, the
//!    selections ended at 3.0e-3 and 1.0e-3, and Eq. 4 at 1.7e-4 was kept).
//!
//! **What the data can tell.** Two layers of unknown depths can be matched by
//! any monotone growth of PSF width with depth: the misfits identify the
//! *shape* of the profile (core against tail, their change with depth), not
//! the absolute scale of the width-depth law. That is why the depths are held
//! (step 2 fixes the gauge at the given medium's pair). The depths of a fitted
//! core-tail medium are in its own units: they order the layers and are
//! consistent within a capture (and across the tiles of a scan that reuses the
//! fitted medium), but need not be physical optical depths.
//!
//! Measured on 128² Monte Carlo slabs (`examples/mc_scenes.rs --fit`: T = 5
//! / 15, 54 frames, noise 0.002, σ = 4 given): the Eq. 12 residual of the
//! best pair was 0.113–0.116 for every medium tried, Eq. 4 included, too flat
//! to choose a shape by; the Eq. 19 misfit separates them. The pipeline's
//! automatic selection with the fitted medium (top / bottom ZNCC of the
//! shallowest / deepest slice; fit seconds with two captures sharing the
//! machine's two cores):
//!
//! | frames | scene (top / bottom) | medium kept | depths | top | bottom | fit s |
//! |---|---|---|---|---|---|---|
//! | g = 0.9 | piecewise / pink | core-tail | 3.86, 12.01 | 1.000 | 0.900 | 209 |
//! | g = 0.9 | pink / piecewise | core-tail | 3.91, 11.66 | 1.000 | 0.993 | 318 |
//! | g = 0.9 | pink / disc-gravel | core-tail | 2.01, 9.01 | 0.998 | 0.983 | 199 |
//! | g = 0.9 | disc-gravel / pink | core-tail | 3.91, 11.76 | 1.000 | 0.894 | 149 |
//! | g = 0.8 | piecewise / pink | core-tail | 4.36, 12.26 | 1.000 | 0.888 | 230 |
//! | g = 0.8 | pink / piecewise | core-tail | 3.96, 12.01 | 0.996 | 0.992 | 187 |
//! | g = 0.8 | pink / disc-gravel | core-tail | 2.56, 12.01 | 0.999 | 0.984 | 157 |
//! | g = 0.8 | disc-gravel / pink | core-tail | 4.11, 12.36 | 1.000 | 0.874 | 218 |
//! | g = 0.95 | piecewise / pink | core-tail | 3.06, 11.36 | 1.000 | 0.936 | 212 |
//! | g = 0.95 | pink / piecewise | core-tail | 3.96, 12.01 | 0.998 | 0.997 | 113 |
//! | g = 0.95 | pink / disc-gravel | core-tail | 3.96, 11.66 | 0.994 | 0.988 | 198 |
//! | g = 0.95 | disc-gravel / pink | core-tail | 3.86, 11.71 | 1.000 | 0.935 | 109 |
//! | Eq. 4 | piecewise / pink | Eq. 4 | 4.96, 15.01 | 0.998 | 0.750 | 122 |
//! | Eq. 4 | pink / piecewise | Eq. 4 | 4.76, 14.01 | 0.925 | 0.947 | 58 |
//! | Eq. 4 | pink / disc-gravel | Eq. 4 | 4.66, 14.01 | 0.936 | 0.952 | 123 |
//! | Eq. 4 | disc-gravel / pink | Eq. 4 | 4.76, 14.01 | 0.980 | 0.754 | 156 |
//!
//! Every Monte Carlo scene gave two depths off the candidate range's edges
//! (near the nominal pair: the depths are in the family's gauge). The
//! operator's Eq. 4 medium alone gave three depths and a bottom of 0.212 on
//! the first g = 0.9 scene. The core-tail confirmations' misfits were
//! 0.07–0.34 of the given medium's on the slabs; on the frames rendered with
//! Eq. 4 itself they were 0.86–1.05 of it (the searches land on different
//! pairs), hence [`MediumFitOptions::given_margin`], and there the fit keeps
//! Eq. 4 and solves exactly as the given medium does (same depths and
//! ZNCCs). Before the confirmation was seeded with the held pair, the g =
//! 0.95 pink / piecewise scene was lost: the selections with the fitted
//! shapes (held misfits 2.4e-5) ended at (2.41) alone and (4.81, 39.61),
//! Eq. 4 (1.7e-4) was kept, and the pipeline returned 1.56, 6.66, 18.01 with
//! a bottom of −0.960. The given medium's pair alone was not enough either:
//! in one scene the core-tail medium fitted at it (misfit 3.0e-5) led the
//! selection to (3.01, 32.61), hence the nominal pair.

use std::time::Instant;

use nalgebra::DMatrix;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Result, SolverError};
use crate::model::{ModelOptions, invert};
use crate::pattern::CheckerPattern;
use crate::plane::Plane;
use crate::psf::{CoreTailPsf, Medium, PsfFamily, depth_grid, sample_psf};
use crate::ratio::{NoStore, PitchShifts, RatioInputs, direct_component_ratio, ratio_matrix};
use crate::recover::{Recovery, recover_slices};
use crate::select::model::selection_data;
use crate::select::{ModelSelection, best_subspace_fit, select_model};

/// What [`fit_medium`] tries.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct MediumFitOptions {
    /// Depth grid of the Eq. 12 screening of the given medium (default `T =
    /// 1.01 … 40.01` step 0.5; its first and last depths are never part of a
    /// scored pair).
    pub screen_candidates: Vec<f64>,
    /// Depths of a scored pair are at least this far apart (default 1).
    pub min_separation: f64,
    /// Starting shapes of the Nelder–Mead searches (default: a sharp core
    /// whose tail takes over with depth, and a broad, slowly growing one).
    pub starts: Vec<CoreTailPsf>,
    /// Evaluations of each Nelder–Mead search (default 60).
    pub evaluations_per_start: usize,
    /// A second depth pair the shape search holds besides the given medium's
    /// (default `T = 4, 12`: the gauge is free, see the module doc, but the
    /// given medium's pair can crowd the shallow end of the grid).
    pub nominal_pair: Vec<f64>,
    /// Iterations of each fit of the shape search (default 30).
    pub shape_fit_iterations: usize,
    /// Keep the given medium when its selection misfit is the lower one
    /// (default true; else the core-tail medium is always returned).
    pub try_given: bool,
    /// Run the model-based selection with the given medium for the depth pair
    /// of the shape search and with the best core-tail medium to choose
    /// between them (default true; else the Eq. 12 pair of the given medium
    /// is held and the core-tail medium returned).
    pub confirm: bool,
    /// Side of the central crop of the shape search and the confirmation, px
    /// (default 64).
    pub confirm_crop_px: usize,
    /// Candidate depths of the confirmation's selections (default `T = 1.01 …
    /// 40.01` step 0.2).
    pub confirm_candidates: Vec<f64>,
    /// Options of the confirmation's selections (default: at most two layers,
    /// 60 iterations per fit; no careful pass and no exact regime, so that both
    /// misfits come from fits with the same settings).
    pub selection: ModelSelection,
    /// The confirmation's selection with a core-tail medium also searches from
    /// the pair its shape was fitted at ([`ModelSelection::seed_pairs`];
    /// default true). Without it, a search from the Eq. 12 valley can miss
    /// that pair's basin, and a shape that explains the data far better than
    /// the given medium is rejected (see the module doc).
    pub seed_held_pair: bool,
    /// A core-tail medium replaces the given one only when its confirmation's
    /// misfit is below this fraction of the given medium's (default 0.75).
    /// The selections' misfits are those of stall-stopped fits at the pairs
    /// each search landed on: on captures rendered with Eq. 4 itself, core-tail
    /// shapes came out up to 14% lower than the true medium (see the module
    /// doc), on the Monte Carlo slabs they were 3–15 times lower.
    #[serde(default = "default_given_margin")]
    pub given_margin: f64,
}

fn default_given_margin() -> f64 {
    0.75
}

/// The default starting shapes of the core-tail search: the shapes of
/// Henyey–Greenstein slabs (`μs = 4/px`, `μa = 0.01/px`; g = 0.8, 0.9, 0.95)
/// fitted to their Monte Carlo kernels (`lamina-montecarlo`, the energy
/// first reaching the plane) at `T = 5` and 15 with `σ = 4` (relative L2
/// error 5e-4, 2e-4, 1.2e-3; `examples/psf_family_probe.rs`), and a broad,
/// slowly growing one.
pub fn default_starts() -> Vec<CoreTailPsf> {
    vec![
        CoreTailPsf {
            core_px: 0.211,
            core_growth: 1.174,
            tail_px: 0.521,
            tail_growth: 0.865,
            tail_weight: 0.259,
            weight_growth: 1.329,
        },
        CoreTailPsf {
            core_px: 0.220,
            core_growth: 1.569,
            tail_px: 0.509,
            tail_growth: 0.956,
            tail_weight: 0.528,
            weight_growth: 0.356,
        },
        CoreTailPsf {
            core_px: 0.194,
            core_growth: 0.902,
            tail_px: 0.534,
            tail_growth: 0.661,
            tail_weight: 0.123,
            weight_growth: 1.754,
        },
        CoreTailPsf {
            core_px: 0.6,
            core_growth: 0.8,
            tail_px: 2.0,
            tail_growth: 0.8,
            tail_weight: 0.3,
            weight_growth: 0.5,
        },
    ]
}

impl Default for MediumFitOptions {
    fn default() -> Self {
        Self {
            screen_candidates: depth_grid(1.01, 40.01, 0.5).expect("valid grid"),
            min_separation: 1.0,
            starts: default_starts(),
            evaluations_per_start: 60,
            nominal_pair: vec![4.0, 12.0],
            shape_fit_iterations: 30,
            try_given: true,
            confirm: true,
            confirm_crop_px: 64,
            confirm_candidates: depth_grid(1.01, 40.01, 0.2).expect("valid grid"),
            selection: ModelSelection {
                max_layers: 2,
                fit_iterations: 60,
                ..ModelSelection::default()
            },
            seed_held_pair: true,
            given_margin: default_given_margin(),
        }
    }
}

/// One medium scored by the fit.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MediumTrial {
    /// The medium.
    pub medium: Medium,
    /// Which step scored it: `screen` (Eq. 12, the given medium), `given`
    /// and `confirm` (the model-based selection), `start`, `search` and
    /// `best` (the shape search at the held depths).
    pub stage: String,
    /// The depths: the best pair (`screen`), those chosen (`given`,
    /// `confirm`; none when every set had a depth on the grid's edges), the
    /// held pair (`start`, `search`).
    pub depths: Vec<f64>,
    /// Its score: the Eq. 12 residual (fraction of `Σ ||D||²` unexplained,
    /// `screen`), else the relative residual of Eq. 19 on the crop (infinite
    /// when the selection chose no depth off the grid's edges).
    pub misfit: f64,
}

/// What [`fit_medium`] found.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MediumFit {
    /// The medium chosen.
    pub medium: Medium,
    /// Its Eq. 19 misfit in the confirmation (else in the shape search).
    pub model_misfit: f64,
    /// The depths its confirmation chose (else the held pair).
    pub depths: Vec<f64>,
    /// The depth pair the shape search held.
    pub held_depths: Vec<f64>,
    /// Every medium scored, in order.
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

/// The ratio matrix of `medium` on `candidates`, from uncached kernels (the
/// search samples many media once each).
fn screening_matrix(
    medium: &Medium,
    candidates: &[f64],
    pitches: &[PitchShifts],
) -> Result<DMatrix<f64>> {
    let columns: Vec<Vec<f64>> = candidates
        .par_iter()
        .map(|&t| {
            let kernel = sample_psf(t, medium)?;
            pitches
                .iter()
                .map(|p| direct_component_ratio(&kernel, p))
                .collect::<Result<Vec<f64>>>()
        })
        .collect::<Result<_>>()?;
    Ok(DMatrix::from_fn(pitches.len(), candidates.len(), |i, j| {
        columns[j][i]
    }))
}

/// Eq. 19 fits of a central crop with the layers held at given depths (the
/// shape search of [`fit_medium`]): fits of a fixed number of iterations from
/// the Eq. 17 start, so that every medium is scored alike.
#[derive(Debug)]
pub struct HeldDepthFit {
    frames: Vec<(CheckerPattern, Plane)>,
    direct: Vec<Plane>,
    pitches: Vec<PitchShifts>,
    opts: ModelOptions,
}

impl HeldDepthFit {
    /// The crop and frames of `selection` (its crop, pitch stride, phases and
    /// penalty), fits of `iterations` iterations.
    pub fn new(
        frames: &[(CheckerPattern, Plane)],
        direct: &[Plane],
        selection: &ModelSelection,
        iterations: usize,
    ) -> Self {
        let (crop_frames, crop_direct) = selection_data(frames, direct, selection);
        let mut shifts: std::collections::BTreeMap<u32, Vec<[i64; 2]>> = Default::default();
        for (p, _) in &crop_frames {
            shifts.entry(p.pitch_px).or_default().push(p.shift_px);
        }
        let pitches = shifts
            .into_iter()
            .map(|(pitch_px, shifts)| PitchShifts { pitch_px, shifts })
            .collect();
        let cropped =
            crop_direct[0].width < direct[0].width || crop_direct[0].height < direct[0].height;
        let opts = ModelOptions {
            max_iterations: iterations.max(1),
            stall_tolerance: 0.0,
            regularization: selection.fit_regularization,
            penalty_weights: selection.fit_penalty_weights,
            warm_up_pitch_stride: 1,
            ignore_border_px: if cropped {
                selection
                    .crop_border_px
                    .min(crop_direct[0].width.min(crop_direct[0].height) / 4)
            } else {
                0
            },
            ..ModelOptions::default()
        };
        Self {
            frames: crop_frames,
            direct: crop_direct,
            pitches,
            opts,
        }
    }

    /// Relative residual `||model − frames||² / ||frames||²` of the fit with
    /// `medium` and the layers at `depths`.
    pub fn misfit(
        &self,
        medium: &Medium,
        depths: &[f64],
        cancel: &(dyn Fn() -> bool + Sync),
    ) -> Result<f64> {
        let a = screening_matrix(medium, depths, &self.pitches)?;
        let init = recover_slices(&a, &self.direct, Recovery::LeastSquares)?;
        let fit = invert(
            &self.frames,
            depths,
            medium,
            Some(&init),
            &self.opts,
            cancel,
            &|_, _| {},
        )?;
        Ok(fit.relative_residual * fit.relative_residual)
    }
}

/// The core-tail shape of search coordinates `x` (log widths, logit weight).
pub fn decode(x: &[f64; 6]) -> CoreTailPsf {
    let logistic = |v: f64| 1.0 / (1.0 + (-v).exp());
    CoreTailPsf {
        core_px: x[0].clamp(-4.0, 2.5).exp(),
        core_growth: x[1].clamp(0.0, 4.0),
        tail_px: x[2].clamp(-4.0, 2.5).exp(),
        tail_growth: x[3].clamp(0.0, 4.0),
        tail_weight: logistic(x[4]).clamp(1e-4, 0.99),
        weight_growth: x[5].clamp(0.0, 4.0),
    }
}

/// Search coordinates of a core-tail shape (inverse of [`decode`]).
pub fn encode(c: &CoreTailPsf) -> [f64; 6] {
    let w = c.tail_weight.clamp(1e-4, 0.99);
    [
        c.core_px.ln(),
        c.core_growth,
        c.tail_px.ln(),
        c.tail_growth,
        (w / (1.0 - w)).ln(),
        c.weight_growth,
    ]
}

/// Nelder–Mead minimisation of `f` from `x0` with initial steps `step`, at most
/// `evaluations` calls; returns the best point and value.
pub fn nelder_mead(
    x0: [f64; 6],
    step: [f64; 6],
    evaluations: usize,
    f: &mut dyn FnMut(&[f64; 6]) -> Result<f64>,
) -> Result<([f64; 6], f64)> {
    const N: usize = 6;
    let mut simplex: Vec<([f64; N], f64)> = Vec::with_capacity(N + 1);
    simplex.push((x0, f(&x0)?));
    for i in 0..N {
        let mut x = x0;
        x[i] += step[i];
        simplex.push((x, f(&x)?));
    }
    let mut used = N + 1;
    let towards = |a: &[f64; N], b: &[f64; N], t: f64| {
        let mut x = [0.0; N];
        for i in 0..N {
            x[i] = a[i] + t * (b[i] - a[i]);
        }
        x
    };
    while used < evaluations {
        simplex.sort_by(|a, b| a.1.total_cmp(&b.1));
        let mut centroid = [0.0; N];
        for (x, _) in &simplex[..N] {
            for i in 0..N {
                centroid[i] += x[i] / N as f64;
            }
        }
        let (worst, worst_value) = simplex[N];
        let reflected = towards(&centroid, &worst, -1.0);
        let fr = f(&reflected)?;
        used += 1;
        if fr < simplex[0].1 {
            let expanded = towards(&centroid, &worst, -2.0);
            let fe = f(&expanded)?;
            used += 1;
            simplex[N] = if fe < fr {
                (expanded, fe)
            } else {
                (reflected, fr)
            };
        } else if fr < simplex[N - 1].1 {
            simplex[N] = (reflected, fr);
        } else {
            let contracted = if fr < worst_value {
                towards(&centroid, &reflected, 0.5)
            } else {
                towards(&centroid, &worst, 0.5)
            };
            let fc = f(&contracted)?;
            used += 1;
            if fc < worst_value.min(fr) {
                simplex[N] = (contracted, fc);
            } else {
                // Shrink towards the best point.
                let best = simplex[0].0;
                for vertex in simplex.iter_mut().skip(1) {
                    let x = towards(&best, &vertex.0, 0.5);
                    *vertex = (x, f(&x)?);
                    used += 1;
                }
            }
        }
    }
    simplex.sort_by(|a, b| a.1.total_cmp(&b.1));
    Ok(simplex[0])
}

/// Fit the medium's PSF family and parameters to a capture (see the module
/// doc). `given` supplies `σ` (the depth scale `d = T/σ`), the kernel radius
/// and normalisation, and is itself a candidate when
/// [`MediumFitOptions::try_given`].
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
    if opts.screen_candidates.len() < 4 || opts.starts.is_empty() {
        return Err(SolverError::InvalidParameter(
            "the medium fit needs at least four screening depths and one start".into(),
        ));
    }
    let started = Instant::now();
    let total = (1
        + 2 * (opts.starts.len() * opts.evaluations_per_start + 1)
        + 3 * usize::from(opts.confirm)) as u64;
    let mut trials: Vec<MediumTrial> = Vec::new();
    let record = |trials: &mut Vec<MediumTrial>, medium: Medium, stage: &str, depths, misfit| {
        trials.push(MediumTrial {
            medium,
            stage: stage.to_string(),
            depths,
            misfit,
        });
        progress(trials.len() as u64, total.max(trials.len() as u64));
    };
    let check = || {
        if cancel() {
            Err(SolverError::Cancelled)
        } else {
            Ok(())
        }
    };

    // The Eq. 12 screening of the given medium (pairs touching the grid's
    // first or last depth are not scored).
    let interior = &opts.screen_candidates[1..opts.screen_candidates.len() - 1];
    let a = screening_matrix(given, interior, input.pitches)?;
    let (screen_pair, screen_residual) =
        best_subspace_fit(&a, input.direct, interior, 2, opts.min_separation)?;
    record(
        &mut trials,
        *given,
        "screen",
        screen_pair.clone(),
        screen_residual,
    );

    // The model-based selection's misfit of a medium on the crop.
    let selection = ModelSelection {
        crop_px: opts.confirm_crop_px,
        noisy_misfit: f64::INFINITY,
        exact_regime_ratio: 0.0,
        ..opts.selection.clone()
    };
    // `seed`: a pair the selection's pair search also starts from.
    let confirm = |medium: &Medium, seed: Option<&[f64]>| -> Result<(Vec<f64>, f64)> {
        check()?;
        let selection = ModelSelection {
            seed_pairs: seed
                .filter(|pair| pair.len() == 2)
                .map(|pair| vec![[pair[0], pair[1]]])
                .unwrap_or_default(),
            ..selection.clone()
        };
        let a = ratio_matrix(
            &RatioInputs {
                medium: *medium,
                candidates: opts.confirm_candidates.clone(),
                pitches: input.pitches.to_vec(),
            },
            &NoStore,
        )?;
        let sel = select_model(
            input.frames,
            input.direct,
            &a,
            &opts.confirm_candidates,
            medium,
            &selection,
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
    };
    // The held pairs: the given medium's, and the nominal one.
    let mut given_result = None;
    let given_pair = if opts.confirm {
        let (depths, misfit) = confirm(given, None)?;
        record(&mut trials, *given, "given", depths.clone(), misfit);
        given_result = Some((misfit, depths.clone()));
        if depths.len() == 2 {
            depths
        } else {
            screen_pair.clone()
        }
    } else {
        screen_pair.clone()
    };
    let mut held_pairs = vec![given_pair];
    if opts.nominal_pair.len() == 2
        && held_pairs[0]
            .iter()
            .zip(&opts.nominal_pair)
            .any(|(a, b)| (a - b).abs() > 0.5)
    {
        held_pairs.push(opts.nominal_pair.clone());
    }

    // The shape search at each held pair, on the crop's frames.
    let crop = HeldDepthFit::new(
        input.frames,
        input.direct,
        &selection,
        opts.shape_fit_iterations,
    );
    // (medium, misfit, depths, held pair) of each finalist.
    let mut finalists: Vec<(Medium, f64, Vec<f64>, Vec<f64>)> = Vec::new();
    if let Some((misfit, depths)) = &given_result
        && opts.try_given
    {
        finalists.push((*given, *misfit, depths.clone(), held_pairs[0].clone()));
    }
    for held in &held_pairs {
        let mut best_core: Option<(CoreTailPsf, f64)> = None;
        for start in &opts.starts {
            start.validate()?;
            let mut first = true;
            let (x, value) = nelder_mead(
                encode(start),
                [0.4, 0.3, 0.4, 0.3, 1.0, 0.5],
                opts.evaluations_per_start,
                &mut |x| {
                    check()?;
                    let stage = if first { "start" } else { "search" };
                    first = false;
                    let medium = given.with_family(PsfFamily::CoreTail(decode(x)));
                    let misfit = crop.misfit(&medium, held, cancel)?;
                    record(&mut trials, medium, stage, held.clone(), misfit);
                    Ok(misfit)
                },
            )?;
            if best_core.is_none_or(|(_, v)| value < v) {
                best_core = Some((decode(&x), value));
            }
        }
        let (core, core_shape_misfit) = best_core.expect("at least one start");
        let core_medium = given.with_family(PsfFamily::CoreTail(core));
        record(
            &mut trials,
            core_medium,
            "best",
            held.clone(),
            core_shape_misfit,
        );
        if opts.confirm {
            let seed = opts.seed_held_pair.then_some(held.as_slice());
            let (depths, misfit) = confirm(&core_medium, seed)?;
            record(&mut trials, core_medium, "confirm", depths.clone(), misfit);
            finalists.push((core_medium, misfit, depths, held.clone()));
        } else {
            finalists.push((core_medium, core_shape_misfit, held.clone(), held.clone()));
        }
    }
    // The lowest misfit wins (the selection's, else the shape search's); the
    // given medium's counts at `given_margin` of its value.
    let score = |f: &(Medium, f64, Vec<f64>, Vec<f64>)| {
        if f.0 == *given {
            f.1 * opts.given_margin.clamp(0.0, 1.0)
        } else {
            f.1
        }
    };
    let (medium, model_misfit, depths, held) = finalists
        .into_iter()
        .min_by(|a, b| score(a).total_cmp(&score(b)))
        .expect("a finalist");
    if !model_misfit.is_finite() {
        return Err(SolverError::NotEnoughData(
            "no trial medium gave a depth off the candidate grid's edges".into(),
        ));
    }
    Ok(MediumFit {
        medium,
        model_misfit,
        depths,
        held_depths: held,
        trials,
        seconds: started.elapsed().as_secs_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nelder_mead_finds_the_bottom_of_a_bowl() {
        let target = [0.3, -1.0, 2.0, 0.5, -0.2, 1.5];
        let (x, v) = nelder_mead([0.0; 6], [0.5; 6], 2000, &mut |x| {
            Ok(x.iter().zip(&target).map(|(a, b)| (a - b).powi(2)).sum())
        })
        .unwrap();
        assert!(v < 1e-6, "{v} at {x:?}");
    }

    #[test]
    fn search_coordinates_round_trip() {
        for c in default_starts() {
            let back = decode(&encode(&c));
            assert!((back.core_px - c.core_px).abs() < 1e-12);
            assert!((back.tail_weight - c.tail_weight).abs() < 1e-12);
            assert_eq!(back.weight_growth, c.weight_growth);
        }
    }
}
