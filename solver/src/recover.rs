//! Slice recovery at the selected depths (paper Eq. 17, also Eq. 13).
//!
//! `R(c) = Ã⁺ D(c)`: the least-squares solution of the small system whose columns
//! are the direct-component ratios of the selected depths. A non-negative variant
//! solves the same system per pixel with `R ≥ 0` (Lawson–Hanson NNLS).

use nalgebra::{DMatrix, DVector};
use rayon::prelude::*;

use crate::error::{Result, SolverError};
use crate::plane::Plane;

/// How Eq. 17 is solved.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Recovery {
    /// The pseudo-inverse, as in the paper.
    #[default]
    LeastSquares,
    /// Least squares with `R ≥ 0` per pixel.
    NonNegative,
}

/// Recover one slice per column of `a_selected` (m × k, rows = pitches in the
/// order of `direct`) from the direct components `direct` (m planes).
// The pixel index addresses m input planes and k output rows at once.
#[allow(clippy::needless_range_loop)]
pub fn recover_slices(
    a_selected: &DMatrix<f64>,
    direct: &[Plane],
    mode: Recovery,
) -> Result<Vec<Plane>> {
    let (m, k) = a_selected.shape();
    if direct.len() != m {
        return Err(SolverError::SizeMismatch(format!(
            "{} direct planes for {m} pitches",
            direct.len()
        )));
    }
    if k == 0 {
        return Err(SolverError::NotEnoughData("no depths selected".into()));
    }
    if m < k {
        return Err(SolverError::NotEnoughData(format!(
            "{k} depths need at least {k} pitches, have {m}"
        )));
    }
    let (w, h) = (direct[0].width, direct[0].height);
    for d in direct {
        direct[0].check_same_size(d, "direct components")?;
    }
    let pinv = a_selected
        .clone()
        .pseudo_inverse(1e-12)
        .map_err(|e| SolverError::InvalidParameter(format!("pseudo-inverse failed: {e}")))?;
    let mut out: Vec<Vec<f32>> = vec![vec![0.0; w * h]; k];
    // Rows of the output in parallel: each worker writes its own row of every slice.
    let rows: Vec<Vec<Vec<f32>>> = (0..h)
        .into_par_iter()
        .map(|y| {
            let mut slice_rows = vec![vec![0.0f32; w]; k];
            let mut dvec = DVector::<f64>::zeros(m);
            for x in 0..w {
                let idx = y * w + x;
                for i in 0..m {
                    dvec[i] = direct[i].data[idx] as f64;
                }
                let r = match mode {
                    Recovery::LeastSquares => &pinv * &dvec,
                    Recovery::NonNegative => nnls(a_selected, &dvec),
                };
                for j in 0..k {
                    slice_rows[j][x] = r[j] as f32;
                }
            }
            slice_rows
        })
        .collect();
    for (y, row) in rows.into_iter().enumerate() {
        for (j, r) in row.into_iter().enumerate() {
            out[j][y * w..(y + 1) * w].copy_from_slice(&r);
        }
    }
    out.into_iter().map(|d| Plane::from_vec(w, h, d)).collect()
}

/// Lawson–Hanson non-negative least squares `min ||A x − b||, x ≥ 0` for small `A`.
pub fn nnls(a: &DMatrix<f64>, b: &DVector<f64>) -> DVector<f64> {
    let n = a.ncols();
    let mut x = DVector::<f64>::zeros(n);
    let mut passive = vec![false; n];
    let tol = 1e-12 * a.norm().max(1e-300) * b.norm().max(1e-300);
    for _outer in 0..(3 * n + 10) {
        let w = a.transpose() * (b - a * &x);
        let cand = (0..n)
            .filter(|&j| !passive[j] && w[j] > tol)
            .max_by(|&i, &j| w[i].total_cmp(&w[j]));
        let Some(j) = cand else { break };
        passive[j] = true;
        for _inner in 0..(3 * n + 10) {
            let idx: Vec<usize> = (0..n).filter(|&j| passive[j]).collect();
            let sub = DMatrix::from_fn(a.nrows(), idx.len(), |r, c| a[(r, idx[c])]);
            let z = match sub.clone().svd(true, true).solve(b, 1e-12) {
                Ok(z) => z,
                Err(_) => break,
            };
            if z.iter().all(|&v| v > 0.0) {
                for (c, &j) in idx.iter().enumerate() {
                    x[j] = z[c];
                }
                break;
            }
            // Step back towards the feasible region and drop variables that hit zero.
            let mut alpha = f64::INFINITY;
            for (c, &j) in idx.iter().enumerate() {
                if z[c] <= 0.0 {
                    alpha = alpha.min(x[j] / (x[j] - z[c]));
                }
            }
            for (c, &j) in idx.iter().enumerate() {
                x[j] += alpha * (z[c] - x[j]);
                if x[j] <= 1e-15 {
                    x[j] = 0.0;
                    passive[j] = false;
                }
            }
        }
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;

    fn a_demo() -> DMatrix<f64> {
        DMatrix::from_fn(6, 2, |i, j| {
            1.0 - (-(3.0 + i as f64) / (2.0 + 6.0 * j as f64)).exp()
        })
    }

    #[test]
    fn least_squares_inverts_an_exact_mixture() {
        let a = a_demo();
        let (w, h) = (5, 4);
        let r0 = Plane::from_fn(w, h, |x, y| (x + 2 * y) as f32 * 0.1);
        let r1 = Plane::from_fn(w, h, |x, y| 1.0 - (x * y) as f32 * 0.03);
        let direct: Vec<Plane> = (0..6)
            .map(|i| {
                Plane::from_fn(w, h, |x, y| {
                    (a[(i, 0)] * r0.get(x, y) as f64 + a[(i, 1)] * r1.get(x, y) as f64) as f32
                })
            })
            .collect();
        let out = recover_slices(&a, &direct, Recovery::LeastSquares).unwrap();
        for k in 0..w * h {
            assert!((out[0].data[k] - r0.data[k]).abs() < 1e-4);
            assert!((out[1].data[k] - r1.data[k]).abs() < 1e-4);
        }
    }

    #[test]
    fn nnls_clips_where_least_squares_goes_negative() {
        let a = a_demo();
        // b = A·[1, -0.5]: the LS solution is negative in x1, NNLS must stay >= 0 and
        // satisfy the KKT conditions (gradient >= 0 on the zero set).
        let b = &a * DVector::from_vec(vec![1.0, -0.5]);
        let x = nnls(&a, &b);
        assert!(x.iter().all(|&v| v >= 0.0));
        let g = a.transpose() * (&a * &x - &b);
        for j in 0..2 {
            if x[j] == 0.0 {
                assert!(g[j] >= -1e-10);
            } else {
                assert!(g[j].abs() < 1e-9);
            }
        }
    }

    #[test]
    fn too_few_pitches_is_refused() {
        let a = DMatrix::from_element(1, 2, 1.0);
        assert!(recover_slices(&a, &[Plane::zeros(2, 2)], Recovery::LeastSquares).is_err());
    }
}
