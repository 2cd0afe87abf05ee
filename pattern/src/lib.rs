//! # lamina-pattern
//!
//! What the projector shows for multi-frequency illumination (paper §4.1,
//! §5), defined once: the checker pattern's geometry ([`CheckerPattern`])
//! and the phase-shift rule ([`phase_shift`], [`diagonal_shifts`]). The
//! drivers (`Pattern::Checker`), the solver (its forward model and
//! separation), the sequencer's plan and the capture manifest all use these,
//! so a pattern is drawn, planned and recorded by the same formula.
//!
//! A pattern of square size `p` px shifted by `(s_x, s_y)` px is 1 where
//! `⌊(y−s_y)/p⌋ + ⌊(x−s_x)/p⌋` is even and 0 elsewhere, with the origin at
//! the top-left pixel, `x` right and `y` down.
//!
//! ```
//! use lamina_pattern::{CheckerPattern, diagonal_shifts};
//!
//! let shifts = diagonal_shifts(10, 3);
//! assert_eq!(shifts, vec![[0, 0], [3, 3], [7, 7]]);
//! let p = CheckerPattern { pitch_px: 10, shift_px: shifts[1] };
//! assert_eq!(p.value(3, 3), 1.0);
//! assert_eq!(p.value(13, 3), 0.0);
//! ```

use serde::{Deserialize, Serialize};

/// One projected checker pattern: pitch (square size) and shift in
/// projector pixels.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct CheckerPattern {
    /// Square size `p` in projector pixels (≥ 1).
    pub pitch_px: u32,
    /// `(s_x, s_y)` in projector pixels.
    pub shift_px: [i64; 2],
}

impl CheckerPattern {
    /// Value (0 or 1) at pixel `(x, y)`; coordinates may be negative
    /// (padding). A pitch of 0 is drawn as 1.
    #[inline]
    pub fn value(&self, x: i64, y: i64) -> f32 {
        let p = i64::from(self.pitch_px.max(1));
        let cx = (x - self.shift_px[0]).div_euclid(p);
        let cy = (y - self.shift_px[1]).div_euclid(p);
        if (cx + cy).rem_euclid(2) == 0 {
            1.0
        } else {
            0.0
        }
    }

    /// Shifts reduced modulo the pattern period `2p` (patterns equal iff
    /// these are).
    pub fn reduced_shift(&self) -> [i64; 2] {
        let period = 2 * i64::from(self.pitch_px.max(1));
        [
            self.shift_px[0].rem_euclid(period),
            self.shift_px[1].rem_euclid(period),
        ]
    }
}

/// The phase-shift rule: shift number `k` of a pitch taken in `phases`
/// phases is `round(k·p/phases)` px (for 3 phases: a third of a square).
pub fn phase_shift(k: u32, phases: u32, pitch_px: u32) -> i64 {
    (f64::from(k) * f64::from(pitch_px) / f64::from(phases.max(1))).round() as i64
}

/// The diagonal shifts of a pitch: `s_x = s_y = phase_shift(k)`,
/// `k < phases` (for 3 phases, the design's `diagonal3` scheme).
pub fn diagonal_shifts(pitch_px: u32, phases: u32) -> Vec<[i64; 2]> {
    (0..phases)
        .map(|k| {
            let s = phase_shift(k, phases, pitch_px);
            [s, s]
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shift_moves_the_pattern() {
        let a = CheckerPattern {
            pitch_px: 5,
            shift_px: [0, 0],
        };
        let b = CheckerPattern {
            pitch_px: 5,
            shift_px: [2, 1],
        };
        for y in -7..7 {
            for x in -7..7 {
                assert_eq!(b.value(x + 2, y + 1), a.value(x, y));
            }
        }
    }

    #[test]
    fn squares_alternate_and_the_rule_takes_thirds() {
        let p = CheckerPattern {
            pitch_px: 3,
            shift_px: [0, 0],
        };
        let row: Vec<f32> = (0..9).map(|x| p.value(x, 0)).collect();
        assert_eq!(row, [1., 1., 1., 0., 0., 0., 1., 1., 1.]);
        assert_eq!(p.value(0, 3), 0.0);
        assert_eq!(p.value(-1, 0), 0.0);
        assert_eq!(diagonal_shifts(20, 3), vec![[0, 0], [7, 7], [13, 13]]);
        assert_eq!(phase_shift(5, 3, 3), 5);
        assert_eq!(
            CheckerPattern {
                pitch_px: 4,
                shift_px: [9, -1]
            }
            .reduced_shift(),
            [1, 7]
        );
    }
}
