//! Checker patterns of the multi-frequency illumination (paper §4.1, §5).
//!
//! The pattern's geometry and the phase-shift rule are `lamina-pattern`'s
//! (re-exported here): a pattern of square size `p` px shifted by
//! `(s_x, s_y)` px is 1 where `⌊(y−s_y)/p⌋ + ⌊(x−s_x)/p⌋` is even. A capture
//! lists every frame's exact shift, so the phase scheme only decides which
//! shifts are taken.

use serde::{Deserialize, Serialize};

use crate::error::{Result, SolverError};
use crate::plane::Plane;

/// One projected pattern (its geometry is `lamina-pattern`'s, shared with
/// the drivers and the capture manifest).
pub use lamina_pattern::CheckerPattern;

/// `pattern` over the rectangle whose top-left pixel is `(x0, y0)` in
/// pattern coordinates (`x0 = -pad` renders a domain padded by `pad`).
pub fn render(pattern: &CheckerPattern, x0: i64, y0: i64, width: usize, height: usize) -> Plane {
    Plane::from_fn(width, height, |x, y| {
        pattern.value(x0 + x as i64, y0 + y as i64)
    })
}

/// Which shifts of each pitch a capture takes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum PhaseScheme {
    /// `s_x = s_y = round(k·p/3)`, `k = 0, 1, 2`: 3 phases, the design default (54 frames).
    #[default]
    Diagonal3,
    /// `s_x = round(k·p/3)`, `s_y = 0`, `k = 0, 1, 2`.
    X3,
    /// `s_x = round(i·p/3)`, `s_y = round(j·p/3)`, `i, j < 3`: 9 phases.
    Grid9,
    /// Every distinct `p/3` shift: `s_x = round(i·p/3)`, `i < 6`; `s_y = round(j·p/3)`, `j < 3`.
    Full18,
}

impl PhaseScheme {
    /// All scheme names, for help texts.
    pub const NAMES: [&'static str; 4] = ["diagonal3", "x3", "grid9", "full18"];

    /// The shifts `(s_x, s_y)` taken for pitch `p`.
    pub fn shifts(&self, pitch_px: u32) -> Vec<[i64; 2]> {
        let third = |k: u32| lamina_pattern::phase_shift(k, 3, pitch_px);
        match self {
            PhaseScheme::Diagonal3 => (0..3).map(|k| [third(k), third(k)]).collect(),
            PhaseScheme::X3 => (0..3).map(|k| [third(k), 0]).collect(),
            PhaseScheme::Grid9 => (0..3)
                .flat_map(|j| (0..3).map(move |i| (i, j)))
                .map(|(i, j)| [third(i), third(j)])
                .collect(),
            PhaseScheme::Full18 => (0..3)
                .flat_map(|j| (0..6).map(move |i| (i, j)))
                .map(|(i, j)| [third(i), third(j)])
                .collect(),
        }
    }

    /// The patterns of a whole capture, pitch by pitch.
    pub fn plan(&self, pitches: &[u32]) -> Vec<CheckerPattern> {
        pitches
            .iter()
            .flat_map(|&p| {
                self.shifts(p).into_iter().map(move |s| CheckerPattern {
                    pitch_px: p,
                    shift_px: s,
                })
            })
            .collect()
    }
}

impl std::str::FromStr for PhaseScheme {
    type Err = SolverError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "diagonal3" => Ok(Self::Diagonal3),
            "x3" => Ok(Self::X3),
            "grid9" => Ok(Self::Grid9),
            "full18" => Ok(Self::Full18),
            other => Err(SolverError::InvalidParameter(format!(
                "unknown phase scheme '{other}' (expected one of {})",
                Self::NAMES.join(", ")
            ))),
        }
    }
}

impl std::fmt::Display for PhaseScheme {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let i = *self as usize;
        f.write_str(Self::NAMES[i])
    }
}

/// The paper's pitches: 3 to 20 px in steps of 1 (18 pitches).
pub fn default_pitches() -> Vec<u32> {
    (3..=20).collect()
}

/// Every `stride`-th of the distinct `pitches`, ascending from the finest, with
/// the stride lowered as far as needed to keep at least `min_kept` of them
/// (all when there are fewer); returns the stride used (≥ 1) and the kept
/// pitches. The depth search and the model inversion's warm-up thin a capture
/// this way.
pub fn every_nth_pitch(
    pitches: impl IntoIterator<Item = u32>,
    stride: usize,
    min_kept: usize,
) -> (usize, std::collections::BTreeSet<u32>) {
    let all: std::collections::BTreeSet<u32> = pitches.into_iter().collect();
    let stride = stride.min(all.len() / min_kept.max(1)).max(1);
    (stride, all.into_iter().step_by(stride).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_nth_pitch_keeps_at_least_the_minimum() {
        let (stride, kept) = every_nth_pitch(default_pitches(), 3, 6);
        assert_eq!(stride, 3);
        assert_eq!(
            kept.into_iter().collect::<Vec<_>>(),
            vec![3, 6, 9, 12, 15, 18]
        );
        // Repeated pitches (three phases each) count once.
        let phases = default_pitches().into_iter().flat_map(|p| [p, p, p]);
        assert_eq!(every_nth_pitch(phases, 3, 6).1.len(), 6);
        // 17 pitches allow a stride of 2, 11 none; fewer than the minimum: all.
        assert_eq!(every_nth_pitch(3..=19, 3, 6).0, 2);
        assert_eq!(every_nth_pitch(3..=13, 3, 6), (1, (3..=13).collect()));
        assert_eq!(every_nth_pitch(3..=5, 3, 6), (1, (3..=5).collect()));
    }

    #[test]
    fn origin_square_is_white_and_alternates() {
        let p = CheckerPattern {
            pitch_px: 3,
            shift_px: [0, 0],
        };
        assert_eq!(p.value(0, 0), 1.0);
        assert_eq!(p.value(2, 2), 1.0);
        assert_eq!(p.value(3, 0), 0.0);
        assert_eq!(p.value(3, 3), 1.0);
        assert_eq!(p.value(-1, 0), 0.0);
    }

    #[test]
    fn schemes_have_their_frame_counts() {
        let pitches = default_pitches();
        assert_eq!(pitches.len(), 18);
        assert_eq!(PhaseScheme::Diagonal3.plan(&pitches).len(), 54);
        assert_eq!(PhaseScheme::Full18.plan(&pitches).len(), 18 * 18);
        assert_eq!(
            PhaseScheme::Diagonal3.shifts(10),
            vec![[0, 0], [3, 3], [7, 7]]
        );
        assert_eq!(PhaseScheme::Full18.shifts(3)[5], [5, 0]);
    }

    #[test]
    fn full18_shifts_are_distinct_patterns() {
        for p in 3..=20 {
            let mut seen = std::collections::HashSet::new();
            for s in PhaseScheme::Full18.shifts(p) {
                assert!(
                    seen.insert(
                        CheckerPattern {
                            pitch_px: p,
                            shift_px: s
                        }
                        .reduced_shift()
                    )
                );
            }
        }
    }
}
