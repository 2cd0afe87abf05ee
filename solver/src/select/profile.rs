//! What a depth selection returns ([`DepthProfile`]: the score over the
//! candidates and what was picked), and the rule both selections share: no
//! depth on the first or last candidate ([`depths_at_edge`], [`IllFitted`]).

use serde::{Deserialize, Serialize};

use super::confidence::{DepthConfidence, RivalDepths};

/// `f(T)` and what was picked from it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DepthProfile {
    /// The candidate depths `T`.
    pub candidates: Vec<f64>,
    /// The raw score (`f(T)`, pixel counts, for the paper's method).
    pub score: Vec<f64>,
    /// The smoothed score the peaks were found on.
    pub smoothed: Vec<f64>,
    /// Indices into `candidates` of the selected depths, shallow to deep.
    pub selected: Vec<usize>,
    /// Set when the selection put a depth on the first or last candidate
    /// (which is then not among `selected`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ill_fitted: Option<IllFitted>,
    /// The model-based search's misfit curve around each selected depth and
    /// whether it pins the depth ([`DepthConfidence`]); empty for the paper's
    /// selection.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub confidence: Vec<DepthConfidence>,
    /// A depth set of another basin that fits within the confidence scan's
    /// rise of the selected one, if the search found one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rival: Option<RivalDepths>,
}

/// Why a selection is not trusted: it put depths on the edge of its range.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct IllFitted {
    /// The depths the selection put on the first or last candidate.
    pub edge_depths: Vec<f64>,
    /// The first and last candidate searched.
    pub candidate_range: [f64; 2],
    /// The depths returned instead (none: no set without an edge depth).
    pub returned_depths: Vec<f64>,
    /// The range searched before it was widened, if it was.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub widened_from: Option<[f64; 2]>,
    /// One plain sentence for the operator.
    pub message: String,
}

impl IllFitted {
    pub(super) fn new(
        edge_depths: Vec<f64>,
        candidates: &[f64],
        returned_depths: Vec<f64>,
    ) -> Self {
        let range = [candidates[0], candidates[candidates.len() - 1]];
        let list = |d: &[f64]| {
            d.iter()
                .map(|t| format!("{t:.2}"))
                .collect::<Vec<_>>()
                .join(", ")
        };
        let message = format!(
            "the best fit put a depth on the edge of the searched range T = {:.2}..{:.2} (T = {}): \
             the medium model does not explain this capture; {}",
            range[0],
            range[1],
            list(&edge_depths),
            if returned_depths.is_empty() {
                "no depth set without an edge depth was found".to_string()
            } else {
                format!(
                    "returned the best set without an edge depth instead (T = {})",
                    list(&returned_depths)
                )
            }
        );
        Self {
            edge_depths,
            candidate_range: range,
            returned_depths,
            widened_from: None,
            message,
        }
    }
}

/// The depths of `depths` on the first or last of `candidates` (within half
/// a grid step).
pub fn depths_at_edge(candidates: &[f64], depths: &[f64]) -> Vec<f64> {
    let n = candidates.len();
    if n == 0 {
        return Vec::new();
    }
    let half_step = if n > 1 {
        0.5 * (candidates[n - 1] - candidates[0]).abs() / (n - 1) as f64
    } else {
        0.0
    };
    depths
        .iter()
        .copied()
        .filter(|t| {
            (t - candidates[0]).abs() <= half_step || (t - candidates[n - 1]).abs() <= half_step
        })
        .collect()
}

impl DepthProfile {
    /// The selected optical depths.
    pub fn selected_depths(&self) -> Vec<f64> {
        self.selected.iter().map(|&i| self.candidates[i]).collect()
    }

    /// One sentence when a selected depth is ill-determined
    /// ([`DepthConfidence::well_determined`]), else `None`.
    pub fn ill_determined(&self) -> Option<String> {
        super::confidence::ill_determined_message(&self.confidence, self.rival.as_ref())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn depths_at_edge_are_within_half_a_step_of_an_end() {
        let cands = [1.01, 1.06, 1.11, 1.16];
        assert_eq!(
            depths_at_edge(&cands, &[1.01, 1.06, 1.14, 1.18]),
            vec![1.01, 1.14, 1.18]
        );
        assert!(depths_at_edge(&cands, &[1.1]).is_empty());
    }
}
