//! Model-based depth selection (beyond the paper): depth sets scored by
//! how well the image-formation model (Eq. 19) fitted with them explains the
//! frames, the number of layers by the Bayesian information criterion.

use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};

use super::confidence::{ConfidenceOptions, DepthConfidence, RivalDepths};
use super::profile::{DepthProfile, IllFitted, depths_at_edge};
use crate::error::{Result, SolverError};

use crate::model::{ModelOptions, PenaltyWeights, invert};
use crate::pattern::CheckerPattern;
use crate::plane::Plane;
use crate::psf::Medium;
use crate::ratio::{PitchShifts, RatioInputs, ratio_matrix};
use crate::recover::{Recovery, recover_slices};

/// Options of the model-based depth search.
///
/// **Stage 1** scores every set of one or two candidates (and three, with a
/// pair fixed) by how well the span of their ratio columns explains the direct
/// components of all pixels (the Eq. 12 residual, computed in `O(1)` per set
/// from the `m × m` second-moment matrix of `D`). That landscape is a long flat
/// valley (a shallower top layer trades against a shallower bottom one), so it
/// only supplies starting points. **Stage 2** scores depth sets by the residual
/// of the full image-formation model (Eq. 19) fitted to the raw frames of a
/// central crop (of every third pitch, [`ModelSelection::pitch_stride`]): one
/// depth by a golden-section search, a pair along the Eq. 12 valley and then by
/// a pattern search over joint moves (steep ones included: the model's valley
/// is curved and diagonal), a third depth near its Eq. 12 seed. The first two
/// searches only supply starting points and stop at a bracket of 0.5 in `T`
/// ([`ModelSelection::coarse_search_t`]). The number of layers is chosen by
/// the Bayesian information criterion, and no further layer is tried once a
/// model fits to [`ModelSelection::exact_misfit`]. A very noisy capture gets a
/// second, careful pass ([`ModelSelection::noisy_misfit`]).
///
/// **Two regimes.** The fits of the search carry a gradient penalty
/// ([`ModelSelection::fit_regularization`]) and stop at the noise floor, and
/// each starts from the fit of the nearest set already scored: on noisy
/// captures the unpenalised fits do not converge in any affordable number of
/// iterations, and their residuals then measure convergence, not depth
/// (measured on a 128² diagonal3 capture, σ = 4, noise 0.002, 100 iterations:
/// the wrong single depth T = 8.11 fitted better than (5, 15), and the search
/// returned it). On noise-free data the penalty is what is left of the
/// residual, and a spurious third depth absorbs it (a Table-1 scene: the pair
/// (4.71, 14.16) at 4.0e-6, the triple (4.56, 13.16, 16.16) at 9.6e-7). So the
/// best pair is refitted without the penalty: when that fit falls below
/// [`ModelSelection::exact_regime_ratio`] of the penalised misfit (2.5e-7
/// against 4.0e-6 there; on the noisy capture 1.9e-4 against 1.0e-5), the data
/// are fitted exactly and the pair is refined, the third depth tried and the
/// layers counted with unpenalised fits run to convergence, each from its
/// Eq. 17 start and with every joint move at every step size: that landscape's
/// minimum is sharp and its valley narrow, and warm-started fits or axis-only
/// fine steps stopped short in it (a 64² Table-1 scene: (4.46, 13.71), where
/// the truth fits to below 1e-8). A pair cannot fit three noise-free layers
/// exactly, so three layers get a regime test of their own
/// ([`ModelSelection::triple_exact_regime`]). The slices of depths scored in
/// the exact regime are fitted with a trace of the penalty
/// ([`ModelSelection::exact_slice_regularization`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelSelection {
    /// Largest number of layers considered (1 to 3).
    pub max_layers: usize,
    /// Side of the central crop the model is fitted on, px.
    pub crop_px: usize,
    /// When the crop is smaller than the capture, frame pixels this close to the
    /// crop's edge are left out of the fits.
    pub crop_border_px: usize,
    /// Phases per pitch used for the fits (the first ones of each pitch).
    pub phases_per_pitch: usize,
    /// Every this many-th pitch of the capture is used for the fits (default 3:
    /// of the 18 default pitches 3, 6, …, 18), but never fewer than six pitches
    /// when the capture has them. The cost of a fit is proportional to its
    /// frames; on the 1024² diagonal3 capture of the benchmark the search took
    /// 20.9 s with every pitch, 11.6 s with every other one and 8.8 s with every
    /// third, with the same depths found (within 0.1) on it and on 128²
    /// diagonal3 (σ = 4, 8) and 96² Table-1 scenes.
    #[serde(default = "default_pitch_stride")]
    pub pitch_stride: usize,
    /// Iteration cap of each model fit (the penalised fits usually stop at
    /// the noise floor long before).
    pub fit_iterations: usize,
    /// Depths of one set are at least this far apart.
    pub min_separation: f64,
    /// Half-width in `T` of the golden-section refinement of a single depth
    /// and of the third depth.
    pub refine_window: f64,
    /// The golden-section searches that supply starting points (the single
    /// depth, the pair along the Eq. 12 valley) stop when their bracket is this
    /// narrow in `T` (default 0.5). The single depth is then searched to the
    /// candidate step around its best point only when it may decide the layer
    /// count: always in the exact regime, and in the penalised one when the
    /// best pair does not fit below [`Self::single_refine_ratio`] of its misfit.
    #[serde(default = "default_coarse_search_t")]
    pub coarse_search_t: f64,
    /// See [`Self::coarse_search_t`] (default 0.3; a noisy two-layer capture
    /// measured 0.07–0.12, spurious second layers fit within a few % of one).
    #[serde(default = "default_single_refine_ratio")]
    pub single_refine_ratio: f64,
    /// Misfit below which a model is taken as exact (no further layer is tried).
    pub exact_misfit: f64,
    /// Gradient penalty `μ` of the search's fits ([`ModelOptions::regularization`]),
    /// default 1e-3 (the slices' default).
    #[serde(default = "default_fit_regularization")]
    pub fit_regularization: f64,
    /// How the search's fits share the penalty between the layers
    /// ([`ModelOptions::penalty_weights`]). Default by determination, as the
    /// final fit: a uniform penalty smooths the shallow layer, which a
    /// shallower deep layer's sharper kernel then makes up for, so the
    /// penalised fits favour pairs short of the truth (`lamina demo --size
    /// 64x64`: T = 4.21 / 12.51 with a uniform penalty, 5.01 / 15.36 shared;
    /// Table 1 20 / 20 either way; the 54-frame photographs 6 / 8 uniform,
    /// 8 / 8 shared). The fast pass's fits have no warm-up, so their shares
    /// stay below 1 on noisy frames; the careful pass's fits have one, and on
    /// frames noisy enough for that pass their shares are back at 1 (measured
    /// at 1 % and 2 % noise: the same depths within 0.35 in `T` either way).
    #[serde(default = "default_fit_penalty_weights")]
    pub fit_penalty_weights: PenaltyWeights,
    /// Stall stop of the search's fits ([`ModelOptions::stall_tolerance`]),
    /// default 2e-3.
    #[serde(default = "default_fit_stall_tolerance")]
    pub fit_stall_tolerance: f64,
    /// The exact regime (see above) is entered when the unpenalised refit of the
    /// best pair reaches below this fraction of its penalised misfit (default 0.5).
    #[serde(default = "default_exact_regime_ratio")]
    pub exact_regime_ratio: f64,
    /// Step sizes in `T` of the pattern search over a pair (default 1, 0.35);
    /// steps below 0.5 move along the axes and diagonals only.
    #[serde(default = "default_pattern_steps")]
    pub pattern_steps: Vec<f64>,
    /// Step sizes of the pair's refinement in the exact regime (default 0.5, 0.2).
    #[serde(default = "default_exact_pattern_steps")]
    pub exact_pattern_steps: Vec<f64>,
    /// Warm starts in the exact regime too (default false, see above).
    #[serde(default)]
    pub exact_warm_start: bool,
    /// Warm starts in the penalised search (default true, see above).
    #[serde(default = "default_true")]
    pub warm_start: bool,
    /// When the best pair's misfit stays above this (default 1e-4, a relative
    /// residual of 1%), the capture is noisy: the model residuals of depth pairs
    /// then differ by about 1%, no more than the spread of warm-started,
    /// stall-stopped fits on a subset of the pitches, and the search is run
    /// again with every pitch, cold starts and [`Self::careful_stall_tolerance`]
    /// (96² diagonal3, σ = 4, noise 0.01: T = 7.86 alone in 5 s, then
    /// 4.76 / 14.36 after 20 s in all). Its fits on every pitch get the model
    /// inversion's warm-up ([`ModelOptions::warm_up_pitch_stride`]), which
    /// halved the pass's time (39 s to 20 s there, 83 s to 35 s at 128²).
    #[serde(default = "default_noisy_misfit")]
    pub noisy_misfit: f64,
    /// Stall stop of the careful pass's fits (default 2e-4).
    #[serde(default = "default_careful_stall_tolerance")]
    pub careful_stall_tolerance: f64,
    /// The third depth is refined only when adding it at its Eq. 12 seed
    /// already lowers the pair's misfit by this fraction (default 0.05; the
    /// information criterion asks for about 50% with the default crop and frames).
    #[serde(default = "default_third_layer_gain")]
    pub third_layer_gain: f64,
    /// When the pair's regime test kept the penalty, the three layers get
    /// a regime test of their own (default true): when their unpenalised fit
    /// reaches below [`Self::exact_regime_ratio`] of the penalised one, they
    /// are refined by a pattern search over all three depths without the
    /// penalty, and the fewer layers are scored the same way.
    #[serde(default = "default_true")]
    pub triple_exact_regime: bool,
    /// Iteration cap of the three layers' fits without the penalty (default
    /// 300): at [`Self::fit_iterations`] they stop near 6e-9 wherever the
    /// middle depth is (T = 3, 8, 15: 8.3 to 9.2 within 5 % of each other, 8.81
    /// chosen); at 300 the truth fits to 9e-11 and its neighbours 0.2 away
    /// to 1.1e-10 or more.
    #[serde(default = "default_triple_exact_iterations")]
    pub triple_exact_iterations: usize,
    /// Depth pairs the pair search also starts from (default none): each is
    /// moved to the nearest candidates, fitted and pattern-searched like the
    /// best pair along the Eq. 12 valley, and the lowest misfit of all is the
    /// pair's. The medium fit's confirmation seeds the selection with the pair
    /// it fitted the shape at ([`crate::medium_fit`]), so that a medium is never
    /// scored worse than at the depths it was fitted for.
    #[serde(default)]
    pub seed_pairs: Vec<[f64; 2]>,
    /// Gradient penalty `μ` of the final fit of the slices when the depths
    /// were selected in the exact regime (default 1e-7, where the slices'
    /// default is 1e-3), with at least [`Self::exact_slice_iterations`]: the
    /// frames are then fitted exactly, and the penalty only smooths. Measured
    /// noise-free, at the depths found: Table 1 (20 scenes, 96², the true
    /// depths) 0.9989 / 0.9886 at 1e-3, 1.000 / 1.000 at 1e-5 to 1e-7 (29 s,
    /// 34 s and, with 150 iterations, 41 s for the 20 fits beside a test
    /// run); three layers at T = 3, 8, 15 (found at 3.06 / 8.01 / 15.01):
    /// 0.990 / 0.545 / 0.835, crosstalk 0.828 at 1e-3; 0.999 / 0.899 / 0.934
    /// at 1e-5; 1.000 / 0.965 / 0.973, crosstalk 0.116 at 1e-6 (60 or 150
    /// iterations alike); 1.000 / 0.991 / 0.994, crosstalk 0.073 at 1e-7
    /// with 150 (0.962 / 0.974 with 60: it converges more slowly).
    #[serde(default = "default_exact_slice_regularization")]
    pub exact_slice_regularization: f64,
    /// Iteration cap of the final fit (warm-up and full fit each) of an
    /// exactly fitted capture, at least (default 150; see above).
    #[serde(default = "default_exact_slice_iterations")]
    pub exact_slice_iterations: usize,
    /// The confidence scan of the selected depths ([`DepthConfidence`]): where
    /// each is refitted, and when it counts as pinned.
    #[serde(default)]
    pub confidence: ConfidenceOptions,
    /// Pairs of other basins searched besides the best one's (default 2): see
    /// the search's comment on other valleys.
    #[serde(default = "default_alternative_basins")]
    pub alternative_basins: usize,
    /// A penalised pair within this factor of the best pair's misfit starts a
    /// search of its basin (default 3).
    #[serde(default = "default_alternative_basin_ratio")]
    pub alternative_basin_ratio: f64,
    /// Pairs farther apart than this in either depth are in other basins
    /// (default 1.5 in `T`).
    #[serde(default = "default_alternative_basin_distance")]
    pub alternative_basin_distance: f64,
    /// How many times the search may move to a better point its confidence
    /// scan found and search again from there (default 3; 0 turns it off).
    #[serde(default = "default_confidence_moves")]
    pub confidence_moves: usize,
}

fn default_confidence_moves() -> usize {
    3
}

fn default_alternative_basins() -> usize {
    2
}

fn default_alternative_basin_ratio() -> f64 {
    3.0
}

fn default_alternative_basin_distance() -> f64 {
    1.5
}

fn default_noisy_misfit() -> f64 {
    1e-4
}

fn default_careful_stall_tolerance() -> f64 {
    2e-4
}

fn default_true() -> bool {
    true
}

fn default_coarse_search_t() -> f64 {
    0.5
}

fn default_single_refine_ratio() -> f64 {
    0.3
}

fn default_pitch_stride() -> usize {
    3
}

/// [`ModelSelection::pitch_stride`] never leaves fewer pitches than this.
const MIN_SELECTION_PITCHES: usize = 6;

fn default_fit_regularization() -> f64 {
    1e-3
}

fn default_fit_penalty_weights() -> PenaltyWeights {
    PenaltyWeights::default()
}

fn default_fit_stall_tolerance() -> f64 {
    2e-3
}

fn default_exact_regime_ratio() -> f64 {
    0.5
}

fn default_pattern_steps() -> Vec<f64> {
    vec![1.0, 0.35]
}

fn default_exact_pattern_steps() -> Vec<f64> {
    vec![0.5, 0.2]
}

fn default_exact_slice_regularization() -> f64 {
    1e-7
}

fn default_exact_slice_iterations() -> usize {
    150
}

fn default_triple_exact_iterations() -> usize {
    300
}

fn default_third_layer_gain() -> f64 {
    0.05
}

impl Default for ModelSelection {
    fn default() -> Self {
        Self {
            max_layers: 3,
            crop_px: 128,
            crop_border_px: 16,
            phases_per_pitch: 3,
            pitch_stride: default_pitch_stride(),
            fit_iterations: 100,
            min_separation: 1.0,
            refine_window: 2.0,
            coarse_search_t: default_coarse_search_t(),
            single_refine_ratio: default_single_refine_ratio(),
            exact_misfit: 1e-6,
            fit_regularization: default_fit_regularization(),
            fit_penalty_weights: default_fit_penalty_weights(),
            fit_stall_tolerance: default_fit_stall_tolerance(),
            exact_regime_ratio: default_exact_regime_ratio(),
            pattern_steps: default_pattern_steps(),
            exact_pattern_steps: default_exact_pattern_steps(),
            third_layer_gain: default_third_layer_gain(),
            triple_exact_regime: true,
            triple_exact_iterations: default_triple_exact_iterations(),
            exact_slice_regularization: default_exact_slice_regularization(),
            exact_slice_iterations: default_exact_slice_iterations(),
            exact_warm_start: false,
            warm_start: true,
            noisy_misfit: default_noisy_misfit(),
            careful_stall_tolerance: default_careful_stall_tolerance(),
            seed_pairs: Vec::new(),
            confidence: ConfidenceOptions::default(),
            alternative_basins: default_alternative_basins(),
            alternative_basin_ratio: default_alternative_basin_ratio(),
            alternative_basin_distance: default_alternative_basin_distance(),
            confidence_moves: default_confidence_moves(),
        }
    }
}

/// One model fit the search made.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Evaluation {
    /// The depth set.
    pub depths: Vec<f64>,
    /// Relative residual `||model − frames||² / ||frames||²` on the crop.
    pub misfit: f64,
    /// Gradient penalty `μ` of the fit (0 in the exact regime).
    #[serde(default)]
    pub regularization: f64,
    /// Frames the fit used ([`ModelSelection::pitch_stride`]).
    #[serde(default)]
    pub frames: usize,
}

/// What the model-based search decided, and how.
#[derive(Clone, Debug)]
pub struct ModelSelectionResult {
    /// Per-candidate score and the selected depths.
    pub profile: DepthProfile,
    /// What the score is.
    pub score_name: String,
    /// Every fit evaluated, in order.
    pub trace: Vec<Evaluation>,
    /// The best set found for each number of layers, with its criterion.
    pub by_layer_count: Vec<LayerCountFit>,
    /// Whether this is the careful pass's result ([`ModelSelection::noisy_misfit`]).
    pub careful_pass: bool,
    /// Whether the depths were scored in the exact regime: fits without the
    /// penalty explained the frames far better than penalised ones, so the
    /// frames are (nearly) noise-free ([`ModelSelection::exact_slice_regularization`]).
    pub exact_fit: bool,
    /// The best pair found in another basin than the selected pair's (see
    /// [`ModelSelection::alternative_basins`]), with its misfit.
    pub other_basin: Option<LayerCountFit>,
}

/// The best depth set of one size.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LayerCountFit {
    /// The depths, shallow to deep.
    pub depths: Vec<f64>,
    /// Its relative residual.
    pub misfit: f64,
    /// Bayesian information criterion (lower is better).
    pub bic: f64,
}

/// What makes two fits' misfits comparable: the penalty, the stall stop and
/// the iteration cap.
#[derive(Clone, Copy, Debug, PartialEq)]
struct FitSettings {
    regularization: f64,
    stall_tolerance: f64,
    max_iterations: usize,
}

impl FitSettings {
    fn of(opts: &ModelOptions) -> Self {
        Self {
            regularization: opts.regularization,
            stall_tolerance: opts.stall_tolerance,
            max_iterations: opts.max_iterations,
        }
    }
}

/// Stage 1: Eq. 12 residual of depth sets, from `C = Σ_c D(c) D(c)ᵀ`.
#[derive(Debug)]
struct SubspaceScorer {
    /// `AᵀA`.
    gram: DMatrix<f64>,
    /// `AᵀCA`.
    gram_c: DMatrix<f64>,
    trace_c: f64,
}

impl SubspaceScorer {
    fn new(a: &DMatrix<f64>, direct: &[Plane]) -> Self {
        let m = direct.len();
        let mut c = DMatrix::<f64>::zeros(m, m);
        let px = direct[0].len();
        let mut v = vec![0.0; m];
        for k in 0..px {
            for i in 0..m {
                v[i] = direct[i].data[k] as f64;
            }
            for i in 0..m {
                for j in i..m {
                    c[(i, j)] += v[i] * v[j];
                }
            }
        }
        for i in 0..m {
            for j in 0..i {
                c[(i, j)] = c[(j, i)];
            }
        }
        let gram = a.transpose() * a;
        let gram_c = a.transpose() * &c * a;
        Self {
            gram,
            gram_c,
            trace_c: c.trace().max(1e-300),
        }
    }

    /// Fraction of `Σ ||D||²` outside the span of the columns `set`.
    fn residual(&self, set: &[usize]) -> f64 {
        // Orthonormalise the columns in the Gram metric (Gram–Schmidt on coefficient vectors).
        let k = set.len();
        let mut basis: Vec<Vec<f64>> = Vec::with_capacity(k); // coefficients over `set`
        let inner = |x: &[f64], y: &[f64], g: &DMatrix<f64>| -> f64 {
            let mut s = 0.0;
            for (a, &xa) in x.iter().enumerate() {
                for (b, &yb) in y.iter().enumerate() {
                    s += xa * yb * g[(set[a], set[b])];
                }
            }
            s
        };
        let mut explained = 0.0;
        for i in 0..k {
            let mut v = vec![0.0; k];
            v[i] = 1.0;
            for q in &basis {
                let proj = inner(q, &v, &self.gram);
                for (vi, qi) in v.iter_mut().zip(q) {
                    *vi -= proj * qi;
                }
            }
            let norm2 = inner(&v, &v, &self.gram);
            if norm2 <= 1e-24 * self.gram[(set[i], set[i])] {
                continue;
            }
            let norm = norm2.sqrt();
            v.iter_mut().for_each(|x| *x /= norm);
            explained += inner(&v, &v, &self.gram_c);
            basis.push(v);
        }
        (1.0 - explained / self.trace_c).max(0.0)
    }
}

/// Stage 1 alone: the depth set of `layers` (1 or 2) candidates, at least
/// `min_separation` apart, whose ratio columns best span the direct
/// components (Eq. 12), with its residual (the fraction of `Σ ||D||²` left
/// outside the span). The medium fit scores PSF families by it.
pub fn best_subspace_fit(
    a_full: &DMatrix<f64>,
    direct: &[Plane],
    candidates: &[f64],
    layers: usize,
    min_separation: f64,
) -> Result<(Vec<f64>, f64)> {
    if a_full.ncols() != candidates.len() || a_full.nrows() != direct.len() || direct.is_empty() {
        return Err(SolverError::SizeMismatch(
            "ratio matrix does not match candidates and pitches".into(),
        ));
    }
    let scorer = SubspaceScorer::new(a_full, direct);
    let n = candidates.len();
    let best = match layers {
        1 => (0..n)
            .map(|i| (vec![i], scorer.residual(&[i])))
            .min_by(|a, b| a.1.total_cmp(&b.1)),
        2 => (0..n)
            .flat_map(|i| (i + 1..n).map(move |j| (i, j)))
            .filter(|&(i, j)| candidates[j] - candidates[i] >= min_separation)
            .map(|(i, j)| (vec![i, j], scorer.residual(&[i, j])))
            .min_by(|a, b| a.1.total_cmp(&b.1)),
        _ => {
            return Err(SolverError::InvalidParameter(format!(
                "the Eq. 12 fit takes 1 or 2 layers, not {layers}"
            )));
        }
    };
    let (set, residual) =
        best.ok_or_else(|| SolverError::NotEnoughData("no depth set to score".into()))?;
    Ok((set.iter().map(|&i| candidates[i]).collect(), residual))
}

/// The crop and frame subset the model fits run on.
pub(crate) fn selection_data(
    frames: &[(CheckerPattern, Plane)],
    direct: &[Plane],
    opts: &ModelSelection,
) -> (Vec<(CheckerPattern, Plane)>, Vec<Plane>) {
    let (w, h) = (direct[0].width, direct[0].height);
    let side_w = opts.crop_px.min(w);
    let side_h = opts.crop_px.min(h);
    let (x0, y0) = ((w - side_w) / 2, (h - side_h) / 2);
    let (stride, kept) = crate::pattern::every_nth_pitch(
        frames.iter().map(|(p, _)| p.pitch_px),
        opts.pitch_stride,
        MIN_SELECTION_PITCHES,
    );
    let mut per_pitch: std::collections::BTreeMap<u32, usize> = Default::default();
    let mut sub = Vec::new();
    for (pat, frame) in frames.iter().filter(|(p, _)| kept.contains(&p.pitch_px)) {
        let n = per_pitch.entry(pat.pitch_px).or_default();
        if *n < opts.phases_per_pitch.max(2) {
            *n += 1;
            // Shift the pattern so that it stays registered with the cropped pixels.
            let shifted = CheckerPattern {
                pitch_px: pat.pitch_px,
                shift_px: [pat.shift_px[0] - x0 as i64, pat.shift_px[1] - y0 as i64],
            };
            sub.push((shifted, frame.crop(x0, y0, side_w, side_h)));
        }
    }
    // `direct` is in ascending pitch order, like `pitches`.
    let direct_crop = direct
        .iter()
        .step_by(stride)
        .map(|d| d.crop(x0, y0, side_w, side_h))
        .collect();
    (sub, direct_crop)
}

/// One model fit of the search.
struct Scored {
    /// Penalty, stall tolerance and iteration cap of the fit.
    settings: FitSettings,
    depths: Vec<f64>,
    misfit: f64,
    slices: Vec<Plane>,
}

/// Model fits with memo, warm starts and trace.
struct Evaluator<'a> {
    frames: Vec<(CheckerPattern, Plane)>,
    direct: Vec<Plane>,
    pitches: Vec<PitchShifts>,
    medium: Medium,
    model_opts: ModelOptions,
    /// Every fit made: its fit settings ([`FitSettings`]), depths,
    /// misfit and fitted slices.
    scored: Vec<Scored>,
    /// Start fits from the nearest fitted set (else always from Eq. 17).
    warm_start: bool,
    /// Without warm starts: start each fit from a fit at the same depths
    /// with these settings (scored too), else from Eq. 17.
    start_from: Option<ModelOptions>,
    trace: Vec<Evaluation>,
    cancel: &'a (dyn Fn() -> bool + Sync),
    progress: &'a (dyn Fn(u64, u64) + Sync),
    budget: u64,
}

impl Evaluator<'_> {
    /// Change the fit settings: only the fits made with the same settings are
    /// scores; the others serve as starting points.
    fn set_fit_options(&mut self, opts: ModelOptions) {
        self.model_opts = opts;
    }

    fn settings(&self) -> FitSettings {
        FitSettings::of(&self.model_opts)
    }

    /// Relative residual of the model fitted at `depths`. The fit starts from the
    /// slices of the nearest set already scored (same size, every depth within 1),
    /// else from the Eq. 17 solution.
    fn misfit(&mut self, depths: &[f64]) -> Result<f64> {
        if (self.cancel)() {
            return Err(SolverError::Cancelled);
        }
        let mut key: Vec<f64> = depths.iter().map(|t| (t * 1e6).round() / 1e6).collect();
        key.sort_by(f64::total_cmp);
        let settings = self.settings();
        if let Some(done) = self
            .scored
            .iter()
            .find(|done| done.settings == settings && done.depths == key)
        {
            return Ok(done.misfit);
        }
        let nearest = |sets: &mut dyn Iterator<Item = (&Vec<f64>, &Vec<Plane>)>| {
            sets.filter(|(d, _)| d.len() == key.len())
                .map(|(d, slices)| {
                    let dist = d
                        .iter()
                        .zip(&key)
                        .map(|(a, b)| (a - b).abs())
                        .fold(0.0, f64::max);
                    (dist, slices)
                })
                .filter(|(dist, _)| *dist <= 1.0)
                .min_by(|a, b| a.0.total_cmp(&b.0))
                .map(|(_, slices)| slices.clone())
        };
        let near = if self.warm_start {
            let same = self.scored.iter().filter(|d| d.settings == settings);
            nearest(&mut same.map(|d| (&d.depths, &d.slices)))
                .or_else(|| nearest(&mut self.scored.iter().map(|d| (&d.depths, &d.slices))))
        } else {
            None
        };
        let first = match (&near, self.start_from) {
            (None, Some(start)) if start != self.model_opts => {
                let own = std::mem::replace(&mut self.model_opts, start);
                let fitted = self.misfit(&key);
                self.model_opts = own;
                fitted?;
                let start_settings = FitSettings::of(&start);
                self.scored
                    .iter()
                    .find(|done| done.settings == start_settings && done.depths == key)
                    .map(|done| done.slices.clone())
            }
            _ => None,
        };
        let init = match near.or(first) {
            Some(slices) => slices,
            None => {
                let a = ratio_matrix(
                    &RatioInputs {
                        medium: self.medium,
                        candidates: key.clone(),
                        pitches: self.pitches.clone(),
                    },
                    &crate::ratio::NoStore,
                )?;
                recover_slices(&a, &self.direct, Recovery::LeastSquares)?
            }
        };
        let fit = invert(
            &self.frames,
            &key,
            &self.medium,
            Some(&init),
            &self.model_opts,
            self.cancel,
            &|_, _| {},
        )?;
        let misfit = fit.relative_residual * fit.relative_residual;
        self.scored.push(Scored {
            settings,
            depths: key.clone(),
            misfit,
            slices: fit.slices,
        });
        self.trace.push(Evaluation {
            depths: key,
            misfit,
            regularization: self.model_opts.regularization,
            frames: self.frames.len(),
        });
        self.budget = self.budget.max(self.trace.len() as u64 + 1);
        (self.progress)(self.trace.len() as u64, self.budget);
        Ok(misfit)
    }

    /// Discrete golden-section search of `f(i)` over `0..len` (assumed unimodal);
    /// returns the best index seen and its value. It stops when the bracket is
    /// `stop` indices wide; a bracket of 3 or fewer is evaluated in full.
    fn golden(
        &mut self,
        len: usize,
        stop: usize,
        mut f: impl FnMut(&mut Self, usize) -> Result<f64>,
    ) -> Result<(usize, f64)> {
        if len == 0 {
            return Err(SolverError::NotEnoughData("empty search range".into()));
        }
        let mut seen: Vec<(usize, f64)> = Vec::new();
        let mut eval = |this: &mut Self, i: usize, seen: &mut Vec<(usize, f64)>| -> Result<f64> {
            if let Some(&(_, v)) = seen.iter().find(|(j, _)| *j == i) {
                return Ok(v);
            }
            let v = f(this, i)?;
            seen.push((i, v));
            Ok(v)
        };
        let (mut lo, mut hi) = (0usize, len - 1);
        const INV_PHI: f64 = 0.618_033_988_75;
        while hi - lo > stop.max(3) {
            let span = (hi - lo) as f64;
            let a = lo + (span * (1.0 - INV_PHI)).round() as usize;
            let b = lo + (span * INV_PHI).round() as usize;
            let (a, b) = if a == b { (a, b + 1) } else { (a, b) };
            if eval(self, a, &mut seen)? <= eval(self, b, &mut seen)? {
                hi = b
            } else {
                lo = a
            }
        }
        if stop <= 3 {
            for i in lo..=hi {
                eval(self, i, &mut seen)?;
            }
        } else if seen.is_empty() {
            eval(self, (lo + hi) / 2, &mut seen)?;
        }
        Ok(seen
            .into_iter()
            .min_by(|x, y| x.1.total_cmp(&y.1))
            .expect("evaluated"))
    }

    /// Pattern search of a pair on the candidate grid from `(pair, value)`: at each
    /// step size, joint moves are tried until none helps, and a move that helps
    /// is repeated along its direction.
    fn pattern_search(
        &mut self,
        candidates: &[f64],
        min_separation: f64,
        steps: &[f64],
        steep_fine_steps: bool,
        mut pair: [f64; 2],
        mut value: f64,
    ) -> Result<([f64; 2], f64)> {
        // The model's valley is curved and diagonal: depth-by-depth searches stall
        // in it (measured: truth 1.2e-7 against 4.9e-7 where they stopped).
        // Steep joint moves walk along it.
        const DIRECTIONS: [(f64, f64); 8] = [
            (0.0, 1.0),
            (1.0, 0.0),
            (1.0, 1.0),
            (1.0, -1.0),
            (0.15, 1.0),
            (-0.15, 1.0),
            (0.3, 1.0),
            (-0.3, 1.0),
        ];
        for &step in steps {
            // Fine steps only refine: the axes and the diagonals.
            let directions = if step < 0.5 && !steep_fine_steps {
                &DIRECTIONS[..4]
            } else {
                &DIRECTIONS[..]
            };
            let mut moved = true;
            let mut sweeps = 0;
            while moved && sweeps < 6 {
                moved = false;
                sweeps += 1;
                let sweep_start = pair;
                for &(a, b) in directions {
                    for sign in [-1.0, 1.0] {
                        loop {
                            let trial = [
                                candidates[nearest_index(candidates, pair[0] + sign * a * step)],
                                candidates[nearest_index(candidates, pair[1] + sign * b * step)],
                            ];
                            if trial == pair || trial[1] - trial[0] < min_separation {
                                break;
                            }
                            let v = self.misfit(&trial)?;
                            if v >= value {
                                break;
                            }
                            pair = trial;
                            value = v;
                            moved = true;
                        }
                    }
                }
                // Hooke–Jeeves' pattern move: the sweep's whole displacement,
                // repeated while it helps. A sweep moves along the valley floor,
                // so this follows a long curved valley in a few fits where the
                // joint moves crawl (moon over gravel, Table-1 protocol: the
                // sweeps stopped at (4.46, 13.36) for the truth (5, 15)).
                let mut shift = [pair[0] - sweep_start[0], pair[1] - sweep_start[1]];
                while moved && (shift[0] != 0.0 || shift[1] != 0.0) {
                    let trial = [
                        candidates[nearest_index(candidates, pair[0] + shift[0])],
                        candidates[nearest_index(candidates, pair[1] + shift[1])],
                    ];
                    if trial == pair || trial[1] - trial[0] < min_separation {
                        break;
                    }
                    let v = self.misfit(&trial)?;
                    if v >= value {
                        break;
                    }
                    shift = [trial[0] - pair[0], trial[1] - pair[1]];
                    pair = trial;
                    value = v;
                }
            }
        }
        Ok((pair, value))
    }

    /// Pattern search of a set of any size on the candidate grid (the three
    /// layers' refinement in the exact regime): at each step size, moves of
    /// one depth and joint moves of two (together and apart) are tried until
    /// none helps, each repeated while it helps, then the sweep's whole
    /// displacement (Hooke–Jeeves), as [`Self::pattern_search`] does for a pair.
    fn pattern_search_set(
        &mut self,
        candidates: &[f64],
        min_separation: f64,
        steps: &[f64],
        mut set: Vec<f64>,
        mut value: f64,
    ) -> Result<(Vec<f64>, f64)> {
        let k = set.len();
        let mut directions: Vec<Vec<f64>> = Vec::new();
        for i in 0..k {
            let mut d = vec![0.0; k];
            d[i] = 1.0;
            directions.push(d);
        }
        for i in 0..k {
            for j in i + 1..k {
                for b in [1.0, -1.0] {
                    let mut d = vec![0.0; k];
                    d[i] = 1.0;
                    d[j] = b;
                    directions.push(d);
                }
            }
        }
        let snap = |set: &[f64], shift: &[f64]| -> Option<Vec<f64>> {
            let trial: Vec<f64> = set
                .iter()
                .zip(shift)
                .map(|(t, s)| candidates[nearest_index(candidates, t + s)])
                .collect();
            let spaced = trial.windows(2).all(|w| w[1] - w[0] >= min_separation);
            (spaced && trial != set).then_some(trial)
        };
        for &step in steps {
            let mut moved = true;
            let mut sweeps = 0;
            while moved && sweeps < 6 {
                moved = false;
                sweeps += 1;
                let sweep_start = set.clone();
                for d in &directions {
                    for sign in [-1.0, 1.0] {
                        let shift: Vec<f64> = d.iter().map(|v| sign * v * step).collect();
                        while let Some(trial) = snap(&set, &shift) {
                            let v = self.misfit(&trial)?;
                            if v >= value {
                                break;
                            }
                            (set, value, moved) = (trial, v, true);
                        }
                    }
                }
                let mut shift: Vec<f64> =
                    set.iter().zip(&sweep_start).map(|(a, b)| a - b).collect();
                while moved && shift.iter().any(|&v| v != 0.0) {
                    let Some(trial) = snap(&set, &shift) else {
                        break;
                    };
                    let v = self.misfit(&trial)?;
                    if v >= value {
                        break;
                    }
                    shift = trial.iter().zip(&set).map(|(a, b)| a - b).collect();
                    (set, value) = (trial, v);
                }
            }
        }
        Ok((set, value))
    }
}

/// Starting pairs in other basins: pairs fitted with `settings` whose misfit
/// is at most `ceiling`, farther than `distance` (in either depth) from
/// `best` and from each other, lowest first, at most `count`.
fn alternative_starts(
    ev: &Evaluator<'_>,
    settings: FitSettings,
    best: [f64; 2],
    ceiling: f64,
    distance: f64,
    count: usize,
) -> Vec<[f64; 2]> {
    let mut pairs: Vec<(&[f64], f64)> = ev
        .scored
        .iter()
        .filter(|s| s.settings == settings && s.depths.len() == 2 && s.misfit <= ceiling)
        .map(|s| (s.depths.as_slice(), s.misfit))
        .collect();
    pairs.sort_by(|a, b| a.1.total_cmp(&b.1));
    let apart = |a: &[f64], b: &[f64]| (a[0] - b[0]).abs().max((a[1] - b[1]).abs()) > distance;
    let mut starts: Vec<[f64; 2]> = Vec::new();
    for (d, _) in pairs {
        if starts.len() >= count {
            break;
        }
        if apart(d, &best) && starts.iter().all(|s| apart(d, s)) {
            starts.push([d[0], d[1]]);
        }
    }
    starts
}

/// The misfit curve of each depth of `chosen` ([`DepthConfidence`]): the set
/// refitted with that depth moved by each of `opts.offsets` (to the nearest
/// candidate, inside the range and `sep` from the others), with the
/// evaluator's current fit settings, which scored `chosen`.
fn confidence_scan(
    ev: &mut Evaluator<'_>,
    candidates: &[f64],
    chosen: &[f64],
    sep: f64,
    opts: &ConfidenceOptions,
) -> Result<Vec<DepthConfidence>> {
    let at = ev.misfit(chosen)?;
    let (t_lo, t_hi) = (candidates[0], candidates[candidates.len() - 1]);
    let mut out = Vec::with_capacity(chosen.len());
    for layer in 0..chosen.len() {
        let mut samples = vec![(chosen[layer], at)];
        for &offset in &opts.offsets {
            let t = chosen[layer] + offset;
            if t < t_lo - 1e-9 || t > t_hi + 1e-9 {
                continue;
            }
            let t = candidates[nearest_index(candidates, t)];
            let clear = chosen
                .iter()
                .enumerate()
                .all(|(other, &d)| other == layer || (d - t).abs() >= sep - 1e-9);
            if !clear || samples.iter().any(|s| (s.0 - t).abs() < 1e-9) {
                continue;
            }
            let mut trial = chosen.to_vec();
            trial[layer] = t;
            samples.push((t, ev.misfit(&trial)?));
        }
        out.push(DepthConfidence::from_samples(chosen[layer], &samples, opts));
    }
    Ok(out)
}

/// The scan's best fit below `value` whose moved depth stays in order: which
/// layer moved, where to, and its misfit.
fn better_point_of_scan(
    confidence: &[DepthConfidence],
    chosen: &[f64],
    value: f64,
) -> Option<(usize, f64, f64)> {
    confidence
        .iter()
        .enumerate()
        .flat_map(|(layer, c)| {
            c.moved_to
                .iter()
                .zip(&c.misfit)
                .map(move |(&t, &j)| (layer, t, j))
        })
        .filter(|&(layer, t, j)| {
            let below = layer == 0 || chosen[layer - 1] < t;
            let above = layer + 1 == chosen.len() || t < chosen[layer + 1];
            j < value * (1.0 - 1e-9) && below && above
        })
        .min_by(|a, b| a.2.total_cmp(&b.2))
}

/// Index of the candidate nearest to `t` (`candidates` non-empty).
fn nearest_index(candidates: &[f64], t: f64) -> usize {
    (0..candidates.len())
        .min_by(|&a, &b| {
            (candidates[a] - t)
                .abs()
                .total_cmp(&(candidates[b] - t).abs())
        })
        .expect("candidates are not empty")
}

/// Model-based selection of the informative depths (see [`ModelSelection`]).
#[allow(clippy::too_many_arguments)]
pub fn select_model(
    frames: &[(CheckerPattern, Plane)],
    direct: &[Plane],
    a_full: &DMatrix<f64>,
    candidates: &[f64],
    medium: &Medium,
    opts: &ModelSelection,
    cancel: &(dyn Fn() -> bool + Sync),
    progress: &(dyn Fn(u64, u64) + Sync),
) -> Result<ModelSelectionResult> {
    if frames.is_empty() {
        return Err(SolverError::NotEnoughData(
            "the model-based selection needs the raw frames".into(),
        ));
    }
    if a_full.ncols() != candidates.len() || a_full.nrows() != direct.len() {
        return Err(SolverError::SizeMismatch(
            "ratio matrix does not match candidates and pitches".into(),
        ));
    }
    let input = SearchInput {
        frames,
        direct,
        a_full,
        candidates,
        medium,
        cancel,
    };
    let careful_opts = ModelSelection {
        pitch_stride: 1,
        warm_start: false,
        fit_stall_tolerance: opts.careful_stall_tolerance,
        ..opts.clone()
    };
    let fast = search(input, opts, careful_opts != *opts, progress)?;
    let noisy = fast
        .by_layer_count
        .get(1)
        .is_some_and(|pair| pair.misfit > opts.noisy_misfit);
    if !noisy || careful_opts == *opts {
        return Ok(without_edge_depths(fast, candidates));
    }
    // The careful pass: every pitch, cold starts, fits run closer to convergence.
    let done = fast.trace.len() as u64;
    let mut careful = search(input, &careful_opts, false, &|d, t| {
        progress(done + d, done + t)
    })?;
    careful.careful_pass = true;
    let mut trace = fast.trace;
    trace.append(&mut careful.trace);
    careful.trace = trace;
    Ok(without_edge_depths(careful, candidates))
}

/// The edge rule of the model-based search: when the chosen set has a depth on
/// the first or last candidate, the best set by the information criterion
/// with no depth on an edge is returned instead (none, when every set has
/// one), and the result is marked ill-fitted.
fn without_edge_depths(
    mut result: ModelSelectionResult,
    candidates: &[f64],
) -> ModelSelectionResult {
    let edge = depths_at_edge(candidates, &result.profile.selected_depths());
    if edge.is_empty() {
        return result;
    }
    let fallback = result
        .by_layer_count
        .iter()
        .filter(|fit| depths_at_edge(candidates, &fit.depths).is_empty())
        .min_by(|a, b| a.bic.total_cmp(&b.bic))
        .map(|fit| fit.depths.clone())
        .unwrap_or_default();
    result.profile.selected = fallback
        .iter()
        .map(|&t| nearest_index(candidates, t))
        .collect();
    result.profile.ill_fitted = Some(IllFitted::new(edge, candidates, fallback));
    // The curves were of the set with the edge depth.
    result.profile.confidence.clear();
    result.profile.rival = None;
    result
}

/// What every pass of the model-based search reads.
#[derive(Clone, Copy)]
struct SearchInput<'a> {
    frames: &'a [(CheckerPattern, Plane)],
    direct: &'a [Plane],
    a_full: &'a DMatrix<f64>,
    candidates: &'a [f64],
    medium: &'a Medium,
    cancel: &'a (dyn Fn() -> bool + Sync),
}

/// One pass of the model-based search with `opts` (see [`select_model`]).
/// The confidence scan of its result is skipped when `redone_when_noisy`
/// and the capture is noisy: the careful pass then replaces this result.
fn search(
    input: SearchInput<'_>,
    opts: &ModelSelection,
    redone_when_noisy: bool,
    progress: &(dyn Fn(u64, u64) + Sync),
) -> Result<ModelSelectionResult> {
    let SearchInput {
        frames,
        direct,
        a_full,
        candidates,
        medium,
        cancel,
    } = input;
    let n = candidates.len();
    let max_layers = opts.max_layers.clamp(1, 3);
    let sep = opts.min_separation;
    let scorer = SubspaceScorer::new(a_full, direct);
    let (sub_frames, direct_crop) = selection_data(frames, direct, opts);
    let mut pitch_shifts: std::collections::BTreeMap<u32, Vec<[i64; 2]>> = Default::default();
    for (p, _) in &sub_frames {
        pitch_shifts.entry(p.pitch_px).or_default().push(p.shift_px);
    }
    let pitches: Vec<PitchShifts> = pitch_shifts
        .into_iter()
        .map(|(pitch_px, shifts)| PitchShifts { pitch_px, shifts })
        .collect();
    // A crop of a larger capture has edges the mirror padding does not model:
    // leave a band of frame pixels out of the fits.
    let cropped =
        direct_crop[0].width < direct[0].width || direct_crop[0].height < direct[0].height;
    let ignore_border_px = if cropped {
        opts.crop_border_px
            .min(direct_crop[0].width.min(direct_crop[0].height) / 4)
    } else {
        0
    };
    let pixels = direct_crop[0].len() as f64;
    let n_meas = pixels * sub_frames.len() as f64;
    let penalised = ModelOptions {
        max_iterations: opts.fit_iterations,
        ignore_border_px,
        regularization: opts.fit_regularization,
        penalty_weights: opts.fit_penalty_weights,
        stall_tolerance: opts.fit_stall_tolerance,
        ..ModelOptions::default()
    };
    // The exact regime's fits: no penalty, run to the tolerance or the cap.
    let exact = ModelOptions {
        regularization: 0.0,
        stall_tolerance: 0.0,
        ..penalised
    };
    let mut ev = Evaluator {
        frames: sub_frames,
        direct: direct_crop,
        pitches,
        medium: *medium,
        model_opts: penalised,
        scored: Vec::new(),
        warm_start: opts.warm_start,
        start_from: None,
        trace: Vec::new(),
        cancel,
        progress,
        budget: 30 * max_layers as u64,
    };
    // Indices within `window` of `t`, optionally bounded.
    let window = |t: f64, lo: f64, hi: f64| -> Vec<usize> {
        (0..n)
            .filter(|&i| {
                (candidates[i] - t).abs() <= opts.refine_window
                    && candidates[i] >= lo
                    && candidates[i] <= hi
            })
            .collect()
    };
    let (t_lo, t_hi) = (candidates[0], candidates[n - 1]);

    // One layer: the best single depth by Eq. 12, refined locally.
    let seed1 = (0..n)
        .min_by(|&a, &b| scorer.residual(&[a]).total_cmp(&scorer.residual(&[b])))
        .expect("n > 0");
    // Golden-section brackets in candidate indices.
    let grid_step = if n > 1 {
        (candidates[n - 1] - candidates[0]) / (n - 1) as f64
    } else {
        1.0
    };
    let coarse_stop = (opts.coarse_search_t / grid_step).round() as usize;
    let idx1 = window(candidates[seed1], t_lo, t_hi);
    let (b1, j1) = ev.golden(idx1.len(), coarse_stop, |e, m| {
        e.misfit(&[candidates[idx1[m]]])
    })?;
    let i1 = idx1[b1];
    let mut best: Vec<(Vec<f64>, f64)> = vec![(vec![candidates[i1]], j1)];

    // Two layers: along the Eq. 12 valley, then a pattern search.
    let mut exact_regime = false;
    // The best pair of another basin, when one was searched.
    let mut runner_up: Option<(Vec<f64>, f64)> = None;
    if max_layers >= 2 && j1 > opts.exact_misfit {
        let valley: Vec<(usize, usize)> = (0..n)
            .filter_map(|i| {
                (0..n)
                    .filter(|&j| candidates[j] - candidates[i] >= sep)
                    .map(|j| (j, scorer.residual(&[i, j])))
                    .min_by(|a, b| a.1.total_cmp(&b.1))
                    .map(|(j, _)| (i, j))
            })
            .collect();
        let (k, value) = ev.golden(valley.len(), coarse_stop, |e, k| {
            let (i, j) = valley[k];
            e.misfit(&[candidates[i], candidates[j]])
        })?;
        let start = [candidates[valley[k].0], candidates[valley[k].1]];
        let (mut pair, mut value) =
            ev.pattern_search(candidates, sep, &opts.pattern_steps, false, start, value)?;
        // The seeds, each searched the same way.
        for seed in &opts.seed_pairs {
            let (lo, hi) = (seed[0].min(seed[1]), seed[0].max(seed[1]));
            let from = [
                candidates[nearest_index(candidates, lo)],
                candidates[nearest_index(candidates, hi)],
            ];
            if from[1] - from[0] < sep || from == pair {
                continue;
            }
            let v = ev.misfit(&from)?;
            let (p, v) = ev.pattern_search(candidates, sep, &opts.pattern_steps, false, from, v)?;
            if v < value {
                (pair, value) = (p, v);
            }
        }
        // The regime test: the best pair fitted without the penalty.
        let penalised_value = value;
        let penalised_pair = pair;
        let penalised_settings = ev.settings();
        ev.set_fit_options(exact);
        let exact_value = ev.misfit(&pair)?;
        if exact_value < opts.exact_regime_ratio * penalised_value {
            exact_regime = true;
            ev.warm_start = opts.exact_warm_start;
            (pair, value) = ev.pattern_search(
                candidates,
                sep,
                &opts.exact_pattern_steps,
                true,
                pair,
                exact_value,
            )?;
            // The single depth's misfit in the same terms.
            best[0].1 = ev.misfit(&best[0].0)?;
        } else {
            ev.set_fit_options(penalised);
            value = penalised_value;
        }
        // Other valleys (issue 19): on photographs with large smooth regions
        // the misfit along the Eq. 12 valley has more than one basin, and the
        // golden-section search can settle in the wrong one (moon over brick,
        // Table-1 protocol: (1.56, 9.56) fitted exactly to 9.8e-7, the truth
        // (5, 15) to 1e-8; the penalised fits had put (5.26, 16.01) at 2.3×
        // the best). Pairs of the penalised search far from the best and
        // within `alternative_basin_ratio` of its misfit are searched too.
        let mut starts = alternative_starts(
            &ev,
            penalised_settings,
            penalised_pair,
            penalised_value * opts.alternative_basin_ratio,
            opts.alternative_basin_distance,
            opts.alternative_basins,
        );
        // In the exact regime the valley itself is searched again without the
        // penalty: the penalty favours pairs whose slices are smoother, which
        // are shallower when the bottom layer is finely textured (moon over
        // gravel: the penalised fits ranked (1.91, 10.81) first at 4.5e-6 and
        // the truth (5, 15) at 6.3e-6).
        if exact_regime {
            let (k, _) = ev.golden(valley.len(), coarse_stop, |e, k| {
                let (i, j) = valley[k];
                e.misfit(&[candidates[i], candidates[j]])
            })?;
            let start = [candidates[valley[k].0], candidates[valley[k].1]];
            if (start[0] - pair[0]).abs().max((start[1] - pair[1]).abs())
                > opts.alternative_basin_distance
            {
                starts.insert(0, start);
            }
        }
        for start in starts {
            let v = ev.misfit(&start)?;
            let steps = if exact_regime {
                &opts.exact_pattern_steps
            } else {
                &opts.pattern_steps
            };
            let (p, v) = ev.pattern_search(candidates, sep, steps, exact_regime, start, v)?;
            let far = (p[0] - pair[0]).abs().max((p[1] - pair[1]).abs())
                > opts.alternative_basin_distance;
            if v < value {
                if far {
                    runner_up = Some((pair.to_vec(), value));
                }
                (pair, value) = (p, v);
            } else if far && runner_up.as_ref().is_none_or(|r| v < r.1) {
                runner_up = Some((p.to_vec(), v));
            }
        }
        best.push((pair.to_vec(), value));
    }

    // The single depth to the candidate step, when it may decide the layer count.
    if coarse_stop > 3
        && (best.len() < 2 || exact_regime || best[1].1 > opts.single_refine_ratio * best[0].1)
    {
        let centre = best[0].0[0];
        let idx: Vec<usize> = (0..n)
            .filter(|&i| (candidates[i] - centre).abs() <= opts.coarse_search_t)
            .collect();
        let (b, v) = ev.golden(idx.len(), 0, |e, m| e.misfit(&[candidates[idx[m]]]))?;
        if v < best[0].1 {
            best[0] = (vec![candidates[idx[b]]], v);
        }
    }

    // Number of layers by BIC: N ln(J_k) + k P ln N (N measurements, P unknowns per layer).
    let bic = |k: usize, j: f64| n_meas * j.max(1e-300).ln() + k as f64 * pixels * n_meas.ln();
    let accept = |prev: &(Vec<f64>, f64), next: &(Vec<f64>, f64)| {
        prev.1 > opts.exact_misfit && bic(next.0.len(), next.1) < bic(prev.0.len(), prev.1)
    };

    // Three layers: the best pair plus the best third depth by Eq. 12, refined
    // when it helps at all.
    if max_layers >= 3
        && best.len() == 2
        && accept(&best[0], &best[1])
        && best[1].1 > opts.exact_misfit
    {
        let pair_idx: Vec<usize> = best[1]
            .0
            .iter()
            .map(|&t| nearest_index(candidates, t))
            .collect();
        let third = (0..n)
            .filter(|&l| {
                pair_idx
                    .iter()
                    .all(|&p| (candidates[p] - candidates[l]).abs() >= sep)
            })
            .min_by(|&a, &b| {
                let ra = scorer.residual(&[pair_idx[0], pair_idx[1], a]);
                let rb = scorer.residual(&[pair_idx[0], pair_idx[1], b]);
                ra.total_cmp(&rb)
            });
        if let Some(l) = third {
            let mut set = vec![best[1].0[0], best[1].0[1], candidates[l]];
            set.sort_by(f64::total_cmp);
            let mut value = ev.misfit(&set)?;
            if value < best[1].1 * (1.0 - opts.third_layer_gain) {
                for layer in 0..3 {
                    let lo = if layer == 0 {
                        t_lo
                    } else {
                        set[layer - 1] + sep
                    };
                    let hi = if layer == 2 {
                        t_hi
                    } else {
                        set[layer + 1] - sep
                    };
                    let idx = window(set[layer], lo, hi);
                    if idx.is_empty() {
                        continue;
                    }
                    let fixed = set.clone();
                    let (b, v) = ev.golden(idx.len(), 0, |e, m| {
                        let mut trial = fixed.clone();
                        trial[layer] = candidates[idx[m]];
                        e.misfit(&trial)
                    })?;
                    if v <= value {
                        set[layer] = candidates[idx[b]];
                        value = v;
                    }
                }
                // The regime test again, for the three layers: a pair cannot
                // fit three noise-free layers exactly, so the pair's test
                // keeps the penalty, and the penalised fits then pull the
                // deeper two apart (T = 3, 8, 15: 3.11 / 10.61 / 30.46).
                if !exact_regime && opts.triple_exact_regime {
                    let penalised_value = value;
                    ev.set_fit_options(ModelOptions {
                        max_iterations: opts.triple_exact_iterations,
                        ..exact
                    });
                    let exact_value = ev.misfit(&set)?;
                    if exact_value < opts.exact_regime_ratio * penalised_value {
                        exact_regime = true;
                        // Three-layer fits without the penalty do not
                        // converge from Eq. 17 within the cap (measured:
                        // 1.3e-3 where a warm start reached 3.1e-8), and
                        // warm starts from a neighbour make the misfit
                        // depend on the path (the shallow depth stuck at
                        // 2.36 for 3). Each fit starts from the penalised
                        // fit at its own depths.
                        ev.warm_start = false;
                        ev.start_from = Some(penalised);
                        let mut steps = vec![1.0];
                        steps.extend(opts.exact_pattern_steps.iter().copied());
                        (set, value) =
                            ev.pattern_search_set(candidates, sep, &steps, set, exact_value)?;
                        // The fewer layers' misfits in the same terms.
                        for fewer in best.iter_mut() {
                            fewer.1 = ev.misfit(&fewer.0)?;
                        }
                    } else {
                        ev.set_fit_options(penalised);
                    }
                }
            }
            best.push((set, value));
        }
    }

    let mut k_best = 0;
    while k_best + 1 < best.len() && accept(&best[k_best], &best[k_best + 1]) {
        k_best += 1;
    }
    let mut chosen = best[k_best].0.clone();
    let noisy = best.get(1).is_some_and(|pair| pair.1 > opts.noisy_misfit);
    let mut confidence = if redone_when_noisy && noisy {
        Vec::new()
    } else {
        confidence_scan(&mut ev, candidates, &chosen, sep, &opts.confidence)?
    };
    // The scan refits each depth with the others held. When one of those fits
    // is better than the selected set, the search stopped short: move there,
    // search again from it, and scan again (`lamina demo --size 64x64`: the
    // search stopped at (4.21, 12.36), the scan fitted (4.21, 12.86) better).
    let steps = if exact_regime {
        &opts.exact_pattern_steps
    } else {
        &opts.pattern_steps
    };
    for _ in 0..opts.confidence_moves {
        let value = best[k_best].1;
        let Some((layer, t, v)) = better_point_of_scan(&confidence, &chosen, value) else {
            break;
        };
        let mut set = chosen.clone();
        set[layer] = t;
        let mut v = v;
        if set.len() == 2 {
            let (p, pv) =
                ev.pattern_search(candidates, sep, steps, exact_regime, [set[0], set[1]], v)?;
            (set, v) = (p.to_vec(), pv);
        }
        if v >= value {
            break;
        }
        best[k_best] = (set.clone(), v);
        chosen = set;
        confidence = confidence_scan(&mut ev, candidates, &chosen, sep, &opts.confidence)?;
    }
    let chosen_idx: Vec<usize> = chosen
        .iter()
        .map(|&t| nearest_index(candidates, t))
        .collect();
    // Another basin's pair that fits as well, when the pair was chosen.
    let rival = runner_up
        .as_ref()
        .filter(|(d, j)| {
            let far = d
                .iter()
                .zip(&chosen)
                .any(|(a, b)| (a - b).abs() > opts.alternative_basin_distance);
            chosen.len() == 2 && far && *j <= best[1].1 * (1.0 + opts.confidence.rise)
        })
        .map(|(d, j)| RivalDepths {
            depths: d.clone(),
            misfit: *j,
            selected_misfit: best[1].1,
        });
    // The plotted score: Eq. 12 fit of the chosen set with one depth moved to T.
    let score: Vec<f64> = (0..n)
        .map(|i| {
            let r = (0..chosen_idx.len())
                .map(|moved| {
                    let mut set = chosen_idx.clone();
                    set[moved] = i;
                    scorer.residual(&set)
                })
                .fold(f64::INFINITY, f64::min);
            -(r.max(1e-300)).log10()
        })
        .collect();
    let by_layer_count = best
        .iter()
        .map(|(d, j)| LayerCountFit {
            depths: d.clone(),
            misfit: *j,
            bic: bic(d.len(), *j),
        })
        .collect();
    Ok(ModelSelectionResult {
        profile: DepthProfile {
            candidates: candidates.to_vec(),
            smoothed: score.clone(),
            score,
            selected: chosen_idx,
            ill_fitted: None,
            confidence,
            rival,
        },
        score_name: "-log10 Eq. 12 residual with one selected depth moved to T".into(),
        trace: ev.trace,
        by_layer_count,
        careful_pass: false,
        exact_fit: exact_regime,
        other_basin: runner_up.map(|(d, j)| LayerCountFit {
            bic: bic(d.len(), j),
            depths: d,
            misfit: j,
        }),
    })
}

#[cfg(test)]
mod model_selection_tests {
    use super::*;

    /// Frames of `pitches` × 3 phases whose value is the pitch, and one direct
    /// plane per pitch holding it too.
    fn capture(pitches: &[u32]) -> (Vec<(CheckerPattern, Plane)>, Vec<Plane>) {
        let frames = pitches
            .iter()
            .flat_map(|&p| {
                (0..3).map(move |k| {
                    let s = (k * p as i64) / 3;
                    (
                        CheckerPattern {
                            pitch_px: p,
                            shift_px: [s, s],
                        },
                        Plane::filled(40, 30, p as f32),
                    )
                })
            })
            .collect();
        let direct = pitches
            .iter()
            .map(|&p| Plane::filled(40, 30, p as f32))
            .collect();
        (frames, direct)
    }

    #[test]
    fn selection_data_keeps_every_third_pitch_and_its_direct_plane() {
        let pitches: Vec<u32> = (3..=20).collect();
        let (frames, direct) = capture(&pitches);
        let opts = ModelSelection {
            crop_px: 16,
            ..ModelSelection::default()
        };
        let (sub, direct_crop) = selection_data(&frames, &direct, &opts);
        let kept: Vec<u32> = direct_crop.iter().map(|d| d.get(0, 0) as u32).collect();
        assert_eq!(kept, vec![3, 6, 9, 12, 15, 18]);
        assert_eq!(sub.len(), 18);
        for (pat, frame) in &sub {
            assert!(kept.contains(&pat.pitch_px));
            assert_eq!(frame.get(0, 0), pat.pitch_px as f32);
            assert_eq!((frame.width, frame.height), (16, 16));
        }
        // The patterns move with the crop (origin at (12, 7)).
        assert_eq!(sub[1].0.shift_px, [1 - 12, 1 - 7]);
    }

    #[test]
    fn selection_data_keeps_six_pitches_when_the_capture_has_few() {
        let (frames, direct) = capture(&[3, 5, 7, 9, 11, 13, 15, 17]);
        let (sub, direct_crop) = selection_data(&frames, &direct, &ModelSelection::default());
        assert_eq!(direct_crop.len(), 8);
        assert_eq!(sub.len(), 24);
        let (frames, direct) = capture(&(3..=14).collect::<Vec<_>>());
        let (_, direct_crop) = selection_data(&frames, &direct, &ModelSelection::default());
        let kept: Vec<u32> = direct_crop.iter().map(|d| d.get(0, 0) as u32).collect();
        assert_eq!(kept, vec![3, 5, 7, 9, 11, 13]);
    }

    #[test]
    fn golden_search_stops_at_its_bracket_or_searches_to_the_step() {
        let (cancel, progress) = (|| false, |_: u64, _: u64| {});
        let mut ev = Evaluator {
            frames: Vec::new(),
            direct: Vec::new(),
            pitches: Vec::new(),
            medium: Medium::new(0.9, 4.0),
            model_opts: ModelOptions::default(),
            scored: Vec::new(),
            warm_start: true,
            start_from: None,
            trace: Vec::new(),
            cancel: &cancel,
            progress: &progress,
            budget: 0,
        };
        let calls = std::cell::Cell::new(0);
        let bowl = |_: &mut Evaluator, i: usize| {
            calls.set(calls.get() + 1);
            Ok((i as f64 - 37.0).powi(2))
        };
        let (fine, value) = ev.golden(81, 0, bowl).unwrap();
        assert_eq!((fine, value), (37, 0.0));
        let fine_calls = calls.replace(0);
        let (coarse, _) = ev.golden(81, 10, bowl).unwrap();
        assert!(coarse.abs_diff(37) <= 5, "coarse search ended at {coarse}");
        let calls = calls.get();
        assert!(calls < fine_calls, "{calls} calls against {fine_calls}");
    }
}
