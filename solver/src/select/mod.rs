//! Informative depths (paper Eq. 16, and a model-based search beyond the paper).
//!
//! **The paper's method** (`--select paper`): after the per-pixel non-negative
//! lasso of Eq. 15, `f(T) = Σ_c ||R̃_T(c)||_0` counts the pixels that use candidate
//! `T`; the informative depths are the local maxima of `f`. We smooth `f` with a
//! Gaussian of [`PaperSelection::smoothing_steps`] grid steps (default 1.0) before
//! looking for maxima, and keep only maxima of at least
//! [`PaperSelection::min_peak_fraction`] (default 5%) of the largest value, with at
//! most [`PaperSelection::max_depths`] (default 4) kept, highest first; the
//! returned depths are sorted shallow to deep.
//!
//! On the paper's own Table-1 protocol this counting is biased deep and finds
//! spurious peaks; the model-based search lives in [`model`].
//!
//! **No depth at the edge** (issue 22). A depth on the first or last candidate
//! is where the data pushed the search against the end of its range: the model
//! cannot explain the capture there, and the depth is not a layer. Neither
//! selection returns one: the paper's drops a peak of `f(T)` at an end, the
//! model-based search falls back to its best set (by the information
//! criterion) with no depth on an edge, and both say so in
//! [`DepthProfile::ill_fitted`] ([`IllFitted`]). The pipeline first widens
//! the range and searches again when it can (`SolveOptions::max_candidate_t`).
//!
//! **How sure** (issue 19). The model-based search refits each selected
//! depth moved with the others held and reports the misfit curve, its
//! curvature and interval per depth ([`DepthConfidence`]); a depth the curve
//! does not pin, or whose curve is lower elsewhere, makes the selection
//! ill-determined ([`DepthProfile::ill_determined`]).
//!
//! The module's rooms: [`profile`] (what a selection returns, and the edge
//! rule both selections share), [`paper`] (Eq. 16 counting), [`model`]
//! (the model-based search) and [`confidence`] (its misfit curves).

pub mod confidence;
pub mod model;
pub mod paper;
pub mod profile;

pub use confidence::{ConfidenceOptions, DepthConfidence, RivalDepths};
pub use model::{
    Evaluation, LayerCountFit, ModelSelection, ModelSelectionResult, best_subspace_fit,
    select_model,
};
pub use paper::{PaperSelection, local_maxima, select_paper, smooth};
pub use profile::{DepthProfile, IllFitted, depths_at_edge};
