//! Relative thickness map: Eq. 16 evaluated patch by patch (paper §5.2, Fig. 10).
//!
//! For every pixel, `f_patch(T)` counts the pixels of the `patch × patch`
//! neighbourhood (default 9 × 9) whose non-negative lasso solution (Eq. 15) is
//! non-zero at candidate `T`; the pixel's thickness is the `T` where `f_patch` is
//! largest (ties go to the shallower depth). Since `σ` is unknown in a real scene
//! the map is relative (but linear): `d = T/σ`.
//!
//! The patch histograms slide along each row (a column of the patch enters, one
//! leaves), so the cost is `O(patch · nnz)` per pixel plus the arg-max.

use rayon::prelude::*;

use crate::error::{Result, SolverError};
use crate::plane::Plane;

/// Default patch side (the paper's 9 × 9).
pub const DEFAULT_PATCH: usize = 9;

/// Thickness (optical depth `T` of the dominant patch peak) per pixel.
///
/// `support_of(k)` gives the candidate indices where pixel `k` (row-major) is
/// non-zero. Pixels whose patch has no support at all get `NaN`.
pub fn thickness_map<'a, F>(
    width: usize,
    height: usize,
    candidates: &[f64],
    support_of: F,
    patch: usize,
) -> Result<Plane>
where
    F: Fn(usize) -> &'a [u16] + Sync,
{
    if patch == 0 || patch.is_multiple_of(2) {
        return Err(SolverError::InvalidParameter(format!(
            "thickness patch {patch} must be odd and >= 1"
        )));
    }
    let n = candidates.len();
    let half = (patch / 2) as i64;
    let rows: Vec<Vec<f32>> = (0..height)
        .into_par_iter()
        .map(|y| {
            let mut hist = vec![0u32; n];
            let y0 = (y as i64 - half).max(0) as usize;
            let y1 = ((y as i64 + half) as usize).min(height - 1);
            let column = |hist: &mut [u32], x: i64, add: bool| {
                if x < 0 || x >= width as i64 {
                    return;
                }
                for yy in y0..=y1 {
                    for &j in support_of(yy * width + x as usize) {
                        let slot = &mut hist[j as usize];
                        if add { *slot += 1 } else { *slot -= 1 }
                    }
                }
            };
            for x in 0..=half {
                column(&mut hist, x, true);
            }
            let mut row = Vec::with_capacity(width);
            for x in 0..width as i64 {
                if x > 0 {
                    column(&mut hist, x + half, true);
                    column(&mut hist, x - half - 1, false);
                }
                let mut best = 0u32;
                let mut arg = usize::MAX;
                for (j, &c) in hist.iter().enumerate() {
                    if c > best {
                        best = c;
                        arg = j;
                    }
                }
                row.push(if arg == usize::MAX {
                    f32::NAN
                } else {
                    candidates[arg] as f32
                });
            }
            row
        })
        .collect();
    Plane::from_vec(width, height, rows.into_iter().flatten().collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn patch_majority_depth_is_reported() {
        // Left half of the image is non-zero at candidate 1, right half at candidate 3;
        // one stray pixel on the left says candidate 2 (outvoted by its patch).
        let (w, h) = (20, 11);
        let cands = [2.0, 5.0, 9.0, 14.0];
        let supports: Vec<Vec<u16>> = (0..w * h)
            .map(|k| {
                let (x, y) = (k % w, k / w);
                if x == 3 && y == 5 {
                    vec![2]
                } else if x < 10 {
                    vec![1]
                } else {
                    vec![3, 0]
                }
            })
            .collect();
        let t = thickness_map(w, h, &cands, |k| &supports[k], 9).unwrap();
        assert_eq!(t.get(3, 5), 5.0);
        assert_eq!(t.get(0, 0), 5.0);
        assert_eq!(t.get(19, 10), 2.0); // tie between 0 and 3 goes to the shallower
        assert_eq!(t.get(15, 3), 2.0);
        // Pixel 5 columns right of the boundary only sees the right half.
        assert_eq!(t.get(15, 5), 2.0);
    }

    #[test]
    fn brute_force_agrees_with_sliding_window() {
        let (w, h, n) = (17, 13, 6);
        let cands: Vec<f64> = (0..n).map(|i| 1.5 + i as f64).collect();
        let supports: Vec<Vec<u16>> = (0..w * h)
            .map(|k| {
                (0..n as u16)
                    .filter(|j| (k * 7 + *j as usize * 3).is_multiple_of(5))
                    .collect()
            })
            .collect();
        let t = thickness_map(w, h, &cands, |k| &supports[k], 5).unwrap();
        for y in 0..h {
            for x in 0..w {
                let mut hist = vec![0u32; n];
                for yy in y.saturating_sub(2)..=(y + 2).min(h - 1) {
                    for xx in x.saturating_sub(2)..=(x + 2).min(w - 1) {
                        for &j in &supports[yy * w + xx] {
                            hist[j as usize] += 1;
                        }
                    }
                }
                let best = *hist.iter().max().unwrap();
                let expect = if best == 0 {
                    f32::NAN
                } else {
                    cands[hist.iter().position(|&c| c == best).unwrap()] as f32
                };
                let got = t.get(x, y);
                assert!(
                    got == expect || (got.is_nan() && expect.is_nan()),
                    "({x},{y}) {got} vs {expect}"
                );
            }
        }
    }
}
