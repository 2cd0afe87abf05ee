//! Paper Eq. 15: the exact non-negative lasso, solved independently per pixel.
//!
//! # Objective
//!
//! For a pixel `c` with direct components `D(c) ∈ R^m` (one per pitch) and the ratio
//! matrix `A ∈ R^{m×n}` of Eq. 14 (row `i` = pitch `i`, column `j` = candidate depth
//! `j`), we return
//!
//! ```text
//! R̃(c) = argmin_{R ≥ 0}  ‖A R − D(c)‖²₂ + λ ‖R‖₁        (no ½ on the squared norm)
//! ```
//!
//! # λ convention (relative, brightness invariant)
//!
//! The caller passes a *relative* `lam`; the absolute weight is
//! `λ = lam · λ_max(D)` with `λ_max(D) = 2 · max_j a_jᵀ D` (`a_j` = column `j`). For
//! `λ ≥ λ_max` (or `λ_max ≤ 0`) the minimiser is `R = 0`. Scaling `D` by `k > 0` scales
//! `λ` by `k`, hence the whole solution by `k`: the selected depths do not depend on
//! brightness. [`DEFAULT_RELATIVE_LAMBDA`] is `0.05`.
//!
//! # Algorithm
//!
//! With `μ = λ/2`, `G = AᵀA` and `c = AᵀD`, Eq. 15 is the convex QP
//! `min_{R ≥ 0} RᵀGR − 2bᵀR + DᵀD` with `b = c − μ1`. Its KKT conditions, in terms of
//! the dual residual `w = b − GR = Aᵀ(D − AR) − μ1`, are `w_j = 0, R_j > 0` on the
//! support `S` and `w_j ≤ 0` off it (equivalently `2(GR − c)_j + λ = 0` on `S` and
//! `≥ 0` off it). We solve it with a primal active-set method of Lawson–Hanson type
//! on the Gram matrix, run directly at the target `λ`:
//!
//! 1. `w = b − G_{:,S} R_S` (recomputed from scratch, so no error accumulates);
//!    if `max_{j∉S} w_j ≤ 10⁻¹³·scale`, stop. Otherwise the column with the largest
//!    `w_j²/G_jj` (the objective decrease if `R_j` alone moved; lowest index on ties)
//!    enters. Normalising by `G_jj` matters: with the plain largest `w_j` the support
//!    slides through neighbouring depths (≈11 steps per pixel instead of ≈1.7).
//! 2. Inner loop: solve the equality subproblem `G_SS z = b_S` by Cholesky. If
//!    `z > 0`, accept it; else step from `R` towards `z` until the first coefficient
//!    hits 0, remove the zeros, repeat.
//!
//! The objective strictly decreases at every step, so no active set repeats and the
//! method terminates at the exact minimiser (finitely many supports). A homotopy
//! (LARS) path from `λ_max` was tried first and rejected: on the highly correlated
//! depth grid the support slides one neighbouring depth at a time, so the path has
//! hundreds of breakpoints where this method needs about `|S|` steps.
//!
//! `G_SS` is held as a Cholesky factor, bordered by one row on entry and
//! re-triangularised by Givens rotations on removal, so a step costs `O(|S|²)` plus
//! the `O(n|S|)` residual update.
//!
//! # Guarantees
//!
//! * The result is exact up to floating point: on return with `converged = true` the
//!   KKT conditions hold to [`KKT_TOLERANCE`] relative to `max(2‖AᵀD‖∞, λ)` (checked
//!   on the final, freshly recomputed point; see [`NonNegativeLasso::kkt_violation`]).
//!   All returned coefficients are `> 0`.
//! * Near-singular active sets are refused: a column whose Schur complement against
//!   the active set is below [`DEPENDENCE_TOLERANCE`] times its squared norm is treated
//!   as dependent (as is any column once `min(m, n)` are active). A dependent column
//!   with a positive residual is swapped in along the null direction `e_j − β`
//!   (`β = G_SS⁻¹G_Sj`, `AR` unchanged, ℓ1 decreasing) for the first active column it
//!   drives to 0; if no such swap exists it is blocked until the active set shrinks.
//! * Ties are broken deterministically (lowest column index / position); results
//!   do not depend on thread count or scheduling.
//! * Never panics and never loops forever: at most `10·m + 50` steps; non-finite
//!   data, an invalid `lam`, an exhausted budget or a final KKT violation above the
//!   tolerance yield `converged = false` (the best feasible point found is returned).

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use nalgebra::DMatrix;
use rayon::prelude::*;

use crate::error::{Result, SolverError};
use crate::plane::Plane;

/// Default relative weight `lam` of the ℓ1 term, `λ = lam · λ_max(D)`.
///
/// `0.05` keeps the supports small (a handful of depths per pixel, as Eq. 16 counts
/// them) while fitting the data to within a few percent of `λ_max`; smaller values
/// approach the (ill-posed, dense) NNLS fit, larger ones keep only the single most
/// correlated depth.
pub const DEFAULT_RELATIVE_LAMBDA: f64 = 0.05;

/// Relative KKT violation accepted as "converged".
pub const KKT_TOLERANCE: f64 = 1e-9;

/// A column `j` is treated as linearly dependent on the active set when its Schur
/// complement `G_jj − G_jS G_SS⁻¹ G_Sj` is below this fraction of `G_jj`
/// (i.e. the sine of its angle to the active span is below ~3·10⁻⁶).
pub const DEPENDENCE_TOLERANCE: f64 = 1e-11;

/// Column block width of the correlation kernel.
const BLOCK: usize = 16;

/// Pixels per work item of [`solve_image`]; cancel and progress are polled per item.
const CHUNK_PIXELS: usize = 2048;

/// The per-pixel problem of Eq. 15 for a fixed ratio matrix `A`.
///
/// Precomputes `G = AᵀA` (column-major, `n × n`) and keeps `A` row-major so that the
/// hot loop works on contiguous `f64` slices: nalgebra's dynamic views would add a
/// bounds-checked indirection per access and allocate for products, whereas the loop
/// needs only fused axpys over columns of `G`.
#[derive(Clone, Debug)]
pub struct NonNegativeLasso {
    a: DMatrix<f64>,
    m: usize,
    n: usize,
    /// Row-major `A`: `a_rows[i*n + j] = A[(i, j)]`.
    a_rows: Vec<f64>,
    /// `G = AᵀA`, column `j` at `gram[j*n .. (j+1)*n]` (symmetric).
    gram: Vec<f64>,
    /// `A` in 16-column blocks: `a_blocks[(jb*m + i)*16 + t] = A[(i, 16*jb + t)]`, zero
    /// padded.
    a_blocks: Vec<f64>,
    /// `1 / G_jj` (0 for a zero column).
    inv_diag: Vec<f64>,
    max_active: usize,
    max_iterations: usize,
}

/// Scratch space of one solver thread; reuse it across pixels (no allocation per pixel).
#[derive(Clone, Debug)]
pub struct LassoWorkspace {
    m: usize,
    n: usize,
    d: Vec<f64>,
    c: Vec<f64>,
    /// Dual residual `w = b − G R` at the current point (`b = c − λ/2`).
    w: Vec<f64>,
    /// Entering weights: `1/G_jj` for free columns, 0 for active or blocked ones.
    mask: Vec<f64>,
    blocked: Vec<usize>,
    /// Active columns in insertion order (the order of the Cholesky factor).
    active: Vec<usize>,
    /// Lower-triangular Cholesky factor of `G_SS`, row-major with stride `max_active`.
    chol: Vec<f64>,
    /// Coefficients of the active columns, in `active` order.
    r: Vec<f64>,
    /// Subproblem solution / null direction.
    z: Vec<f64>,
    /// `L⁻¹ G_Sj` of the last bordering attempt.
    lrow: Vec<f64>,
    /// Sorted result of the last solve.
    out: Vec<(usize, f64)>,
}

/// The solution of one pixel.
#[derive(Clone, Debug, PartialEq)]
pub struct LassoSolution {
    /// Indices of the nonzero coefficients, ascending.
    pub support: Vec<usize>,
    /// Coefficients in the order of `support`, all `> 0`.
    pub coefficients: Vec<f64>,
    /// The absolute `λ` solved for.
    pub lambda: f64,
    /// Number of path events (entries, removals, refused entries).
    pub iterations: usize,
    /// Whether the path reached `λ` within the budget and the KKT check passed.
    pub converged: bool,
}

impl LassoSolution {
    /// The dense coefficient vector of length `n`.
    pub fn dense(&self, n: usize) -> Vec<f64> {
        let mut x = vec![0.0; n];
        for (&j, &v) in self.support.iter().zip(&self.coefficients) {
            if j < n {
                x[j] = v;
            }
        }
        x
    }
}

/// Outcome of the hot-loop solve; the support is left in the workspace.
#[derive(Clone, Copy, Debug)]
struct Status {
    lambda: f64,
    iterations: usize,
    converged: bool,
}

impl NonNegativeLasso {
    /// `a`: `m × n`, row `i` = pitch `i`, column `j` = candidate depth `j`.
    pub fn new(a: &DMatrix<f64>) -> Result<Self> {
        let (m, n) = a.shape();
        if m == 0 || n == 0 {
            return Err(SolverError::NotEnoughData(format!(
                "the lasso needs a non-empty ratio matrix, got {m}x{n}"
            )));
        }
        if n > u16::MAX as usize + 1 {
            return Err(SolverError::InvalidParameter(format!(
                "{n} candidate depths; at most {} are supported",
                u16::MAX as usize + 1
            )));
        }
        if a.iter().any(|v| !v.is_finite()) {
            return Err(SolverError::InvalidParameter(
                "the ratio matrix A has non-finite entries".into(),
            ));
        }
        let mut a_rows = vec![0.0; m * n];
        for i in 0..m {
            for j in 0..n {
                a_rows[i * n + j] = a[(i, j)];
            }
        }
        let gm = a.transpose() * a;
        let mut gram = vec![0.0; n * n];
        for j in 0..n {
            for i in 0..n {
                // Symmetrise exactly so that row and column reads agree.
                gram[j * n + i] = 0.5 * (gm[(i, j)] + gm[(j, i)]);
            }
        }
        let nb = n.div_ceil(BLOCK);
        let mut a_blocks = vec![0.0; nb * m * BLOCK];
        for j in 0..n {
            let (jb, t) = (j / BLOCK, j % BLOCK);
            for i in 0..m {
                a_blocks[(jb * m + i) * BLOCK + t] = a[(i, j)];
            }
        }
        let inv_diag = (0..n)
            .map(|j| {
                let g = gram[j * n + j];
                if g > 0.0 { 1.0 / g } else { 0.0 }
            })
            .collect();
        Ok(Self {
            a_blocks,
            inv_diag,
            a: a.clone(),
            m,
            n,
            a_rows,
            gram,
            max_active: m.min(n),
            max_iterations: 10 * m + 50,
        })
    }

    /// Number of pitches `m`.
    pub fn rows(&self) -> usize {
        self.m
    }

    /// Number of candidate depths `n`.
    pub fn cols(&self) -> usize {
        self.n
    }

    /// The ratio matrix `A`.
    pub fn matrix(&self) -> &DMatrix<f64> {
        &self.a
    }

    /// `λ_max(D) = 2 · max_j a_jᵀ D`: the smallest `λ` with solution 0 (if positive).
    pub fn lambda_max(&self, d: &[f64]) -> f64 {
        let mut c = vec![0.0; self.n];
        self.correlate(d, &mut c);
        2.0 * c.iter().copied().fold(f64::NEG_INFINITY, f64::max)
    }

    /// A fresh workspace sized for this problem.
    pub fn workspace(&self) -> LassoWorkspace {
        let (m, n, k) = (self.m, self.n, self.max_active);
        LassoWorkspace {
            m,
            n,
            d: vec![0.0; m],
            c: vec![0.0; n],
            w: vec![0.0; n],
            mask: vec![0.0; n],
            blocked: Vec::with_capacity(n),
            active: Vec::with_capacity(k),
            chol: vec![0.0; k * k],
            r: vec![0.0; k + 1],
            z: vec![0.0; k + 1],
            lrow: vec![0.0; k + 1],
            out: Vec::with_capacity(k),
        }
    }

    /// Solve one pixel; `lambda_rel` = `lam` (relative, see the module docs).
    ///
    /// A `d` of the wrong length, non-finite data or an invalid `lambda_rel` give an
    /// empty, non-converged solution.
    pub fn solve(&self, d: &[f64], lambda_rel: f64, ws: &mut LassoWorkspace) -> LassoSolution {
        let st = self.solve_in_place(d, lambda_rel, ws);
        LassoSolution {
            support: ws.out.iter().map(|p| p.0).collect(),
            coefficients: ws.out.iter().map(|p| p.1).collect(),
            lambda: st.lambda,
            iterations: st.iterations,
            converged: st.converged,
        }
    }

    /// Max relative KKT violation of `sol` for data `d` at the absolute `sol.lambda`.
    ///
    /// With `g = 2(G R − c) + λ` (the gradient of the smooth part plus `λ`), the
    /// violation is `max(max_{j∈S} |g_j|, max_{j∉S} max(0, −g_j))`, divided by
    /// `max(2‖c‖∞, λ)`. A malformed solution (unsorted or out-of-range support,
    /// non-positive or non-finite coefficient, mismatched lengths) gives `∞`.
    pub fn kkt_violation(&self, d: &[f64], sol: &LassoSolution) -> f64 {
        let n = self.n;
        if d.len() != self.m
            || sol.support.len() != sol.coefficients.len()
            || !sol.lambda.is_finite()
            || sol.lambda < 0.0
            || d.iter().any(|v| !v.is_finite())
        {
            return f64::INFINITY;
        }
        if sol.support.windows(2).any(|p| p[0] >= p[1])
            || sol.support.iter().any(|&j| j >= n)
            || sol
                .coefficients
                .iter()
                .any(|&v| !(v > 0.0 && v.is_finite()))
        {
            return f64::INFINITY;
        }
        let mut c = vec![0.0; n];
        self.correlate(d, &mut c);
        let mut w = c.clone();
        for (&k, &rk) in sol.support.iter().zip(&sol.coefficients) {
            let col = &self.gram[k * n..(k + 1) * n];
            for (wj, gj) in w.iter_mut().zip(col) {
                *wj -= rk * gj;
            }
        }
        let mu = 0.5 * sol.lambda;
        let mut in_support = vec![false; n];
        for &j in &sol.support {
            in_support[j] = true;
        }
        let mut viol: f64 = 0.0;
        for j in 0..n {
            let g = 2.0 * (mu - w[j]);
            let v = if in_support[j] {
                g.abs()
            } else {
                (-g).max(0.0)
            };
            viol = viol.max(v);
        }
        let scale = (2.0 * c.iter().fold(0.0f64, |s, v| s.max(v.abs())))
            .max(sol.lambda)
            .max(f64::MIN_POSITIVE);
        viol / scale
    }

    /// The objective `‖A R − D‖² + λ‖R‖₁` of a solution.
    pub fn objective(&self, d: &[f64], sol: &LassoSolution) -> f64 {
        let n = self.n;
        let mut res: Vec<f64> = d.iter().map(|v| -v).collect();
        for (&j, &v) in sol.support.iter().zip(&sol.coefficients) {
            for (i, ri) in res.iter_mut().enumerate() {
                *ri += self.a_rows[i * n + j] * v;
            }
        }
        res.iter().map(|v| v * v).sum::<f64>()
            + sol.lambda * sol.coefficients.iter().map(|v| v.abs()).sum::<f64>()
    }

    /// `c = AᵀD`, sixteen columns at a time with the accumulators in registers
    /// (`a_blocks` holds each 8-column block of `A` row after row).
    fn correlate(&self, d: &[f64], c: &mut [f64]) {
        let m = self.m;
        for (jb, cb) in c.chunks_mut(BLOCK).enumerate() {
            let blk = &self.a_blocks[jb * m * BLOCK..(jb + 1) * m * BLOCK];
            let mut acc = [0.0f64; BLOCK];
            for (row, &di) in blk.chunks_exact(BLOCK).zip(d) {
                for t in 0..BLOCK {
                    acc[t] += di * row[t];
                }
            }
            cb.copy_from_slice(&acc[..cb.len()]);
        }
    }

    /// The hot loop: solve, leave the sorted support in `ws.out`.
    fn solve_in_place(&self, d: &[f64], lambda_rel: f64, ws: &mut LassoWorkspace) -> Status {
        ws.out.clear();
        let bad = Status {
            lambda: 0.0,
            iterations: 0,
            converged: false,
        };
        if ws.m != self.m || ws.n != self.n {
            *ws = self.workspace();
        }
        if d.len() != self.m || !(lambda_rel >= 0.0 && lambda_rel.is_finite()) {
            return bad;
        }
        if d.iter().any(|v| !v.is_finite()) {
            return bad;
        }
        ws.d.copy_from_slice(d);
        let LassoWorkspace {
            d,
            c,
            w,
            mask,
            blocked,
            active,
            chol,
            r,
            z,
            lrow,
            out,
            ..
        } = ws;
        self.correlate(d, c);

        let (cmax, cmin) = max_min(c);
        let cabs = cmax.abs().max(cmin.abs());
        let lambda_max = 2.0 * cmax;
        let lambda = lambda_rel * lambda_max.max(0.0);
        if lambda_max <= 0.0 || lambda >= lambda_max {
            return Status {
                lambda,
                iterations: 0,
                converged: true,
            };
        }
        let mu = 0.5 * lambda;
        let scale = (2.0 * cabs).max(lambda).max(f64::MIN_POSITIVE);
        // An inactive column enters only if its dual residual exceeds round-off.
        let enter_tol = 1e-13 * scale;
        // b = c − μ 1: the QP is min_{R ≥ 0} RᵀGR − 2bᵀR.
        for cj in c.iter_mut() {
            *cj -= mu;
        }
        let b = &*c;

        mask.copy_from_slice(&self.inv_diag);
        blocked.clear();
        active.clear();
        let mut iterations = 0;
        let mut budget_ok = true;

        loop {
            // Dual residual w = b − G_{:,S} R_S, fresh from the current point.
            self.residual(b, active, &r[..active.len()], w);
            // Entering column: largest w_j²/G_jj among free columns with w_j > tol
            // (the decrease of the objective when R_j alone moves), lowest index on
            // ties. Two passes keep the max reduction branch-free and vectorised.
            let enter = argmax_score(w, mask, enter_tol);
            if enter == usize::MAX {
                break;
            }
            if iterations >= self.max_iterations {
                budget_ok = false;
                break;
            }
            iterations += 1;
            let j = enter;
            let k = active.len();
            match self.chol_add(j, active, chol, lrow) {
                Ok(()) => {
                    r[k] = 0.0;
                    mask[j] = 0.0;
                }
                Err(schur) => {
                    // `j` lies (numerically) in the span of the active columns. Move
                    // along the null direction e_j − β (β = G_SS⁻¹ G_Sj), which keeps
                    // A R fixed and lowers the ℓ1 term, until an active coefficient
                    // hits 0; then swap that column for `j`.
                    if !self.try_swap(j, w[j], schur, active, chol, lrow, r, z, mask) {
                        mask[j] = 0.0;
                        blocked.push(j);
                        continue;
                    }
                    for &q in blocked.iter() {
                        mask[q] = self.inv_diag[q];
                    }
                    blocked.clear();
                }
            }
            let just_added = j;

            // Inner loop: subproblem optimum on S, stepping back to feasibility.
            let mut first = true;
            loop {
                let k = active.len();
                for (zp, &s) in z.iter_mut().zip(active.iter()) {
                    *zp = b[s];
                }
                self.chol_solve_in_place(k, chol, &mut z[..k]);
                if z[..k].iter().all(|&v| v > 0.0) {
                    r[..k].copy_from_slice(&z[..k]);
                    break;
                }
                let pos_new = active.iter().position(|&s| s == just_added);
                if first && pos_new.is_some_and(|p| z[p] <= 0.0) {
                    // Round-off made the entering column useless: undo and block it.
                    let p = pos_new.unwrap_or(0);
                    self.chol_remove(p, active, chol);
                    remove_at(r, p, k);
                    mask[just_added] = 0.0;
                    blocked.push(just_added);
                    break;
                }
                first = false;
                if iterations >= self.max_iterations {
                    budget_ok = false;
                    break;
                }
                iterations += 1;
                // Largest step towards z keeping R ≥ 0 (lowest position on ties).
                let mut alpha = 1.0;
                let mut hit = usize::MAX;
                for p in 0..k {
                    if z[p] <= 0.0 {
                        let den = r[p] - z[p];
                        let t = if den > 0.0 { r[p] / den } else { 0.0 };
                        if t < alpha || hit == usize::MAX {
                            alpha = alpha.min(t);
                            hit = p;
                        }
                    }
                }
                for p in 0..k {
                    r[p] += alpha * (z[p] - r[p]);
                }
                r[hit] = 0.0;
                // Remove every coefficient that reached 0, from the back. The entering
                // column stays unless it is the blocking one: with α = 0 it still sits
                // at 0 and would otherwise be removed and re-chosen forever.
                for p in (0..k).rev() {
                    if r[p] <= 0.0 && (p == hit || active[p] != just_added) {
                        let s = active[p];
                        self.chol_remove(p, active, chol);
                        remove_at(r, p, active.len() + 1);
                        mask[s] = self.inv_diag[s];
                    }
                }
                for &q in blocked.iter() {
                    mask[q] = self.inv_diag[q];
                }
                blocked.clear();
                if active.is_empty() {
                    break;
                }
            }
            if !budget_ok {
                break;
            }
        }

        // KKT at the final point (w is fresh for the final R unless the budget ran out).
        if !budget_ok {
            self.residual(b, active, &r[..active.len()], w);
        }
        // Off S: w_j ≤ 0; on S: w_j = 0 (|w| there also bounds max(w, 0)).
        let mut viol = 2.0 * max_positive(w);
        for &sj in active.iter() {
            viol = viol.max(2.0 * w[sj].abs());
        }
        for (p, &s) in active.iter().enumerate() {
            if r[p] > 0.0 {
                out.push((s, r[p]));
            }
        }
        out.sort_unstable_by_key(|p| p.0);
        let converged = budget_ok && viol <= KKT_TOLERANCE * scale;
        Status {
            lambda,
            iterations,
            converged,
        }
    }

    /// `w = b − Σ_p r_p · G[:, active_p]`: one pass that reads `b`, then in-place
    /// passes over two columns at a time (halving the traffic on `w`).
    #[inline]
    fn residual(&self, b: &[f64], active: &[usize], r: &[f64], w: &mut [f64]) {
        let n = self.n;
        let col = |s: usize| &self.gram[s * n..(s + 1) * n];
        let k = active.len();
        let rest = match k {
            0 => {
                w.copy_from_slice(b);
                return;
            }
            _ if k % 2 == 1 => {
                let (c0, r0) = (col(active[0]), r[0]);
                for ((wj, bj), g0) in w.iter_mut().zip(b).zip(c0) {
                    *wj = bj - r0 * g0;
                }
                1
            }
            _ => {
                let (c0, c1, r0, r1) = (col(active[0]), col(active[1]), r[0], r[1]);
                for (((wj, bj), g0), g1) in w.iter_mut().zip(b).zip(c0).zip(c1) {
                    *wj = bj - (r0 * g0 + r1 * g1);
                }
                2
            }
        };
        for (s, rp) in active[rest..k]
            .chunks_exact(2)
            .zip(r[rest..k].chunks_exact(2))
        {
            let (c0, c1, r0, r1) = (col(s[0]), col(s[1]), rp[0], rp[1]);
            for ((wj, g0), g1) in w.iter_mut().zip(c0).zip(c1) {
                *wj -= r0 * g0 + r1 * g1;
            }
        }
    }

    /// Swap a dependent entering column `j` (dual residual `wj > 0`, Schur complement
    /// `schur`) for the first active column driven to 0 along `e_j − β`.
    #[allow(clippy::too_many_arguments)]
    fn try_swap(
        &self,
        j: usize,
        wj: f64,
        schur: f64,
        active: &mut Vec<usize>,
        chol: &mut [f64],
        lrow: &mut [f64],
        r: &mut [f64],
        beta: &mut [f64],
        mask: &mut [f64],
    ) -> bool {
        let k = active.len();
        if k == 0 {
            return false;
        }
        // β = L⁻ᵀ l with l = L⁻¹ G_Sj (left in `lrow` by chol_add).
        beta[..k].copy_from_slice(&lrow[..k]);
        self.chol_back_in_place(k, chol, &mut beta[..k]);
        let mut s_hit = f64::INFINITY;
        let mut hit = usize::MAX;
        for p in 0..k {
            if beta[p] > 0.0 {
                let t = r[p] / beta[p];
                if t < s_hit {
                    s_hit = t;
                    hit = p;
                }
            }
        }
        // Along e_j − β the objective is −2 s w_j + s² schur: it must still descend
        // when the first coefficient hits 0.
        if hit == usize::MAX || (schur > 0.0 && wj / schur < s_hit) {
            return false;
        }
        let removed = active[hit];
        #[cfg(test)]
        tests::SWAPS.with(|c| c.set(c.get() + 1));
        for p in 0..k {
            r[p] = (r[p] - s_hit * beta[p]).max(0.0);
        }
        r[hit] = 0.0;
        self.chol_remove(hit, active, chol);
        remove_at(r, hit, k);
        mask[removed] = self.inv_diag[removed];
        if self.chol_add(j, active, chol, lrow).is_ok() {
            r[k - 1] = s_hit;
            mask[j] = 0.0;
            true
        } else {
            // Still dependent: restore the removed column (it was independent of the
            // rest before) and give up on `j`.
            for p in 0..k - 1 {
                r[p] += s_hit * beta[if p < hit { p } else { p + 1 }];
            }
            if self.chol_add(removed, active, chol, lrow).is_ok() {
                r[k - 1] = s_hit * beta[hit];
                mask[removed] = 0.0;
            }
            false
        }
    }

    /// Border the Cholesky factor with column `j`. `l = L⁻¹ G_Sj` is left in `lrow`.
    /// `Err(schur)` if `j` is (numerically) dependent on the active set or the set is
    /// full.
    fn chol_add(
        &self,
        j: usize,
        active: &mut Vec<usize>,
        chol: &mut [f64],
        lrow: &mut [f64],
    ) -> std::result::Result<(), f64> {
        let k = active.len();
        let ld = self.max_active;
        let n = self.n;
        let gjj = self.gram[j * n + j];
        if gjj.is_nan() || gjj <= 0.0 {
            return Err(0.0);
        }
        // Solve L l = G_Sj.
        let gcol = &self.gram[j * n..(j + 1) * n];
        let mut ss = 0.0;
        for i in 0..k {
            let row = &chol[i * ld..i * ld + i];
            let dot: f64 = row.iter().zip(&lrow[..i]).map(|(a, b)| a * b).sum();
            let l = (gcol[active[i]] - dot) / chol[i * ld + i];
            lrow[i] = l;
            ss += l * l;
        }
        let schur = gjj - ss;
        if k >= ld || schur.is_nan() || schur <= DEPENDENCE_TOLERANCE * gjj {
            return Err(schur.max(0.0));
        }
        chol[k * ld..k * ld + k].copy_from_slice(&lrow[..k]);
        chol[k * ld + k] = schur.sqrt();
        active.push(j);
        Ok(())
    }

    /// Remove position `p` from the active set and restore the factor by Givens
    /// rotations.
    fn chol_remove(&self, p: usize, active: &mut Vec<usize>, chol: &mut [f64]) {
        let ld = self.max_active;
        let k = active.len();
        // Shift rows p+1.. up by one (row i keeps its k columns).
        for i in p..k - 1 {
            for q in 0..=i + 1 {
                chol[i * ld + q] = chol[(i + 1) * ld + q];
            }
        }
        // Rows p..k-2 now have one superdiagonal entry at column i+1.
        for i in p..k - 1 {
            let a = chol[i * ld + i];
            let b = chol[i * ld + i + 1];
            let h = a.hypot(b);
            if h == 0.0 {
                continue;
            }
            let (cs, sn) = (a / h, b / h);
            for row in i..k - 1 {
                let x = chol[row * ld + i];
                let y = chol[row * ld + i + 1];
                chol[row * ld + i] = cs * x + sn * y;
                chol[row * ld + i + 1] = -sn * x + cs * y;
            }
            chol[i * ld + i + 1] = 0.0;
        }
        active.remove(p);
    }

    /// Solve `L Lᵀ x = b` in place for the leading `k × k` factor.
    fn chol_solve_in_place(&self, k: usize, chol: &[f64], x: &mut [f64]) {
        let ld = self.max_active;
        for i in 0..k {
            let row = &chol[i * ld..i * ld + i];
            let dot: f64 = row.iter().zip(&x[..i]).map(|(a, b)| a * b).sum();
            x[i] = (x[i] - dot) / chol[i * ld + i];
        }
        self.chol_back_in_place(k, chol, x);
    }

    /// Solve `Lᵀ x = y` in place.
    fn chol_back_in_place(&self, k: usize, chol: &[f64], x: &mut [f64]) {
        let ld = self.max_active;
        for i in (0..k).rev() {
            let mut v = x[i];
            for q in i + 1..k {
                v -= chol[q * ld + i] * x[q];
            }
            x[i] = v / chol[i * ld + i];
        }
    }
}

/// `(max, min)` of a non-empty slice of finite values, in a vectorisable form.
fn max_min(v: &[f64]) -> (f64, f64) {
    let mut hi = [f64::NEG_INFINITY; 4];
    let mut lo = [f64::INFINITY; 4];
    let mut chunks = v.chunks_exact(4);
    for ch in &mut chunks {
        for t in 0..4 {
            hi[t] = if ch[t] > hi[t] { ch[t] } else { hi[t] };
            lo[t] = if ch[t] < lo[t] { ch[t] } else { lo[t] };
        }
    }
    for &x in chunks.remainder() {
        hi[0] = if x > hi[0] { x } else { hi[0] };
        lo[0] = if x < lo[0] { x } else { lo[0] };
    }
    let h = hi[0].max(hi[1]).max(hi[2].max(hi[3]));
    let l = lo[0].min(lo[1]).min(lo[2].min(lo[3]));
    (h, l)
}

/// `max(0, max_j v_j)`.
fn max_positive(v: &[f64]) -> f64 {
    let mut hi = [0.0f64; 4];
    let mut chunks = v.chunks_exact(4);
    for ch in &mut chunks {
        for t in 0..4 {
            hi[t] = if ch[t] > hi[t] { ch[t] } else { hi[t] };
        }
    }
    for &x in chunks.remainder() {
        hi[0] = if x > hi[0] { x } else { hi[0] };
    }
    hi[0].max(hi[1]).max(hi[2].max(hi[3]))
}

/// Entering score `max(w_j, 0)² · mask_j`, branch-free so that the scan vectorises.
#[inline(always)]
fn score(wj: f64, mj: f64) -> f64 {
    let p = if wj > 0.0 { wj } else { 0.0 };
    p * p * mj
}

/// First index of the largest score among columns with `w_j > tol`, `usize::MAX` if
/// there is none.
fn argmax_score(w: &[f64], mask: &[f64], tol: f64) -> usize {
    let mut hi = [0.0f64; 4];
    let mut wc = w.chunks_exact(4);
    let mut mc = mask.chunks_exact(4);
    for (cw, cm) in (&mut wc).zip(&mut mc) {
        for t in 0..4 {
            let s = score(cw[t], cm[t]);
            hi[t] = if s > hi[t] { s } else { hi[t] };
        }
    }
    for (&x, &m) in wc.remainder().iter().zip(mc.remainder()) {
        let s = score(x, m);
        hi[0] = if s > hi[0] { s } else { hi[0] };
    }
    let best = hi[0].max(hi[1]).max(hi[2].max(hi[3]));
    if best.is_nan() || best <= 0.0 {
        return usize::MAX;
    }
    let j = w
        .iter()
        .zip(mask)
        .position(|(&x, &m)| score(x, m) == best)
        .unwrap_or(usize::MAX);
    if j < w.len() && w[j] > tol {
        return j;
    }
    // Rare: the best score belongs to a round-off residual; scan exactly.
    let mut best = 0.0;
    let mut arg = usize::MAX;
    for (i, (&x, &m)) in w.iter().zip(mask).enumerate() {
        let s = score(x, m);
        if x > tol && s > best {
            best = s;
            arg = i;
        }
    }
    arg
}

/// Remove entry `p` of the first `len` entries of `v`, shifting the rest down.
fn remove_at(v: &mut [f64], p: usize, len: usize) {
    v.copy_within(p + 1..len, p);
}

/// Compact per-pixel sparse solutions (CSR).
///
/// Pixel `k` (row-major, `k = y·width + x`) has its nonzeros at
/// `indices[offsets[k]..offsets[k+1]]` (ascending candidate indices) with `values`.
#[derive(Clone, Debug, PartialEq)]
pub struct PixelSupports {
    /// Image width.
    pub width: usize,
    /// Image height.
    pub height: usize,
    /// Number of candidate depths `n`.
    pub n_candidates: usize,
    /// `width·height + 1` offsets into `indices`/`values`.
    pub offsets: Vec<u32>,
    /// Candidate indices of the nonzeros.
    pub indices: Vec<u16>,
    /// Coefficients of the nonzeros.
    pub values: Vec<f32>,
    /// Number of pixels whose solve did not converge.
    pub non_converged: usize,
}

impl PixelSupports {
    /// Number of pixels.
    pub fn len(&self) -> usize {
        self.offsets.len().saturating_sub(1)
    }

    /// Whether there are no pixels.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The nonzeros of pixel `k`: `(candidate indices, coefficients)`.
    pub fn pixel(&self, k: usize) -> (&[u16], &[f32]) {
        let a = self.offsets[k] as usize;
        let b = self.offsets[k + 1] as usize;
        (&self.indices[a..b], &self.values[a..b])
    }

    /// Eq. 16 `f(T)`: for each candidate `j`, the number of pixels with a nonzero at `j`.
    pub fn counts_per_candidate(&self) -> Vec<u64> {
        let mut counts = vec![0u64; self.n_candidates];
        for &j in &self.indices {
            if let Some(cnt) = counts.get_mut(j as usize) {
                *cnt += 1;
            }
        }
        counts
    }
}

struct Chunk {
    counts: Vec<u32>,
    indices: Vec<u16>,
    values: Vec<f32>,
    non_converged: usize,
}

/// All pixels of an image. `direct[i]` is the plane `D(p_i, ·)` for pitch `i`
/// (`m` planes, equal sizes).
///
/// Runs rayon-parallel over chunks of pixels with one [`LassoWorkspace`] per worker.
/// `cancel` is polled every few thousand pixels; returns `Err(SolverError::Cancelled)`
/// when it returns true. `progress(done_pixels)` may be called from worker threads
/// every few thousand pixels.
pub fn solve_image(
    problem: &NonNegativeLasso,
    direct: &[Plane],
    lambda_rel: f64,
    cancel: &(dyn Fn() -> bool + Sync),
    progress: &(dyn Fn(usize) + Sync),
) -> Result<PixelSupports> {
    let m = problem.rows();
    if direct.len() != m {
        return Err(SolverError::SizeMismatch(format!(
            "{} direct planes for a ratio matrix with {m} pitches",
            direct.len()
        )));
    }
    if !(lambda_rel >= 0.0 && lambda_rel.is_finite()) {
        return Err(SolverError::InvalidParameter(format!(
            "relative lasso weight lam = {lambda_rel} must be finite and >= 0"
        )));
    }
    let (width, height) = (direct[0].width, direct[0].height);
    for (i, p) in direct.iter().enumerate() {
        if p.width != width || p.height != height || p.data.len() != width * height {
            return Err(SolverError::SizeMismatch(format!(
                "direct plane {i} is {}x{} ({} samples), plane 0 is {width}x{height}",
                p.width,
                p.height,
                p.data.len()
            )));
        }
    }
    let total = width * height;
    let n_chunks = total.div_ceil(CHUNK_PIXELS);
    let cancelled = AtomicBool::new(false);
    let done = AtomicUsize::new(0);

    let chunks: Vec<Option<Chunk>> = (0..n_chunks)
        .into_par_iter()
        .map_init(
            || (problem.workspace(), vec![0.0f64; m]),
            |(ws, d), ci| {
                if cancelled.load(Ordering::Relaxed) || cancel() {
                    cancelled.store(true, Ordering::Relaxed);
                    return None;
                }
                let start = ci * CHUNK_PIXELS;
                let end = (start + CHUNK_PIXELS).min(total);
                let mut chunk = Chunk {
                    counts: Vec::with_capacity(end - start),
                    indices: Vec::with_capacity(4 * (end - start)),
                    values: Vec::with_capacity(4 * (end - start)),
                    non_converged: 0,
                };
                for px in start..end {
                    for (di, plane) in d.iter_mut().zip(direct) {
                        *di = f64::from(plane.data[px]);
                    }
                    let st = problem.solve_in_place(d, lambda_rel, ws);
                    if !st.converged {
                        chunk.non_converged += 1;
                    }
                    chunk.counts.push(ws.out.len() as u32);
                    for &(j, v) in &ws.out {
                        chunk.indices.push(j as u16);
                        chunk.values.push(v as f32);
                    }
                }
                let so_far = done.fetch_add(end - start, Ordering::Relaxed) + (end - start);
                progress(so_far);
                Some(chunk)
            },
        )
        .collect();

    if cancelled.load(Ordering::Relaxed) || chunks.iter().any(Option::is_none) {
        return Err(SolverError::Cancelled);
    }
    let nnz: usize = chunks.iter().flatten().map(|c| c.indices.len()).sum();
    if nnz > u32::MAX as usize {
        return Err(SolverError::InvalidParameter(format!(
            "{nnz} nonzeros exceed the u32 offsets of PixelSupports; lower the image size or raise lam"
        )));
    }
    let mut offsets = Vec::with_capacity(total + 1);
    let mut indices = Vec::with_capacity(nnz);
    let mut values = Vec::with_capacity(nnz);
    let mut non_converged = 0;
    offsets.push(0u32);
    let mut acc = 0u32;
    for chunk in chunks.into_iter().flatten() {
        for cnt in chunk.counts {
            acc += cnt;
            offsets.push(acc);
        }
        indices.extend_from_slice(&chunk.indices);
        values.extend_from_slice(&chunk.values);
        non_converged += chunk.non_converged;
    }
    Ok(PixelSupports {
        width,
        height,
        n_candidates: problem.cols(),
        offsets,
        indices,
        values,
        non_converged,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    thread_local! {
        /// Dependent-column swaps taken on this thread (tests check the path is hit).
        pub(super) static SWAPS: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
    }

    /// The paper-like grid: pitches 3..=20, depths 1.01..=20.01 step 0.05 (381).
    fn depth_matrix(shape: fn(f64, f64) -> f64) -> DMatrix<f64> {
        let pitches: Vec<f64> = (3..=20).map(f64::from).collect();
        let depths: Vec<f64> = (0..381).map(|j| 1.01 + 0.05 * j as f64).collect();
        DMatrix::from_fn(pitches.len(), depths.len(), |i, j| {
            shape(pitches[i], depths[j])
        })
    }

    fn shape_exp(p: f64, t: f64) -> f64 {
        (-p / t).exp()
    }

    fn shape_sat(p: f64, t: f64) -> f64 {
        1.0 - (-p / t).exp()
    }

    /// `A x_true + noise` with a sparse non-negative truth.
    fn sparse_data(a: &DMatrix<f64>, rng: &mut ChaCha8Rng, noise: f64) -> Vec<f64> {
        let (m, n) = a.shape();
        let mut x = vec![0.0; n];
        for _ in 0..rng.random_range(1..=3) {
            x[rng.random_range(0..n)] += rng.random_range(0.2..2.0);
        }
        let nd = Normal::new(0.0, noise).unwrap();
        (0..m)
            .map(|i| (0..n).map(|j| a[(i, j)] * x[j]).sum::<f64>() + nd.sample(rng))
            .collect()
    }

    fn check_kkt(problem: &NonNegativeLasso, d: &[f64], lam: f64, ws: &mut LassoWorkspace) {
        let sol = problem.solve(d, lam, ws);
        let v = problem.kkt_violation(d, &sol);
        assert!(
            sol.converged,
            "not converged: lam={lam} sol={sol:?} kkt={v}"
        );
        assert!(v < 1e-8, "KKT violation {v} at lam={lam}: {sol:?}");
        assert!(sol.support.windows(2).all(|p| p[0] < p[1]));
        assert!(sol.coefficients.iter().all(|&x| x > 0.0));
        let lmax = problem.lambda_max(d).max(0.0);
        assert!((sol.lambda - lam * lmax).abs() <= 1e-12 * lmax);
    }

    #[test]
    fn kkt_on_correlated_depth_grids() {
        for (shape, seed) in [(shape_exp as fn(f64, f64) -> f64, 1), (shape_sat, 2)] {
            let a = depth_matrix(shape);
            let problem = NonNegativeLasso::new(&a).unwrap();
            assert_eq!((problem.rows(), problem.cols()), (18, 381));
            let mut ws = problem.workspace();
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            for trial in 0..150 {
                let noise = [0.0, 1e-3, 1e-2][trial % 3];
                let d = sparse_data(&a, &mut rng, noise);
                for lam in [0.9, 0.3, 0.1, DEFAULT_RELATIVE_LAMBDA, 0.02, 0.005, 1e-3] {
                    check_kkt(&problem, &d, lam, &mut ws);
                }
            }
        }
    }

    #[test]
    fn kkt_down_to_tiny_lambda_on_depth_grids() {
        for shape in [shape_exp as fn(f64, f64) -> f64, shape_sat] {
            let a = depth_matrix(shape);
            let problem = NonNegativeLasso::new(&a).unwrap();
            let mut ws = problem.workspace();
            let mut rng = ChaCha8Rng::seed_from_u64(99);
            for lam in [1e-3, 1e-4, 1e-5, 1e-6, 1e-8, 0.0] {
                let mut nc = 0;
                let mut maxv: f64 = 0.0;
                let mut maxit = 0;
                let mut maxs = 0;
                for _ in 0..200 {
                    let d = sparse_data(&a, &mut rng, 1e-3);
                    let sol = problem.solve(&d, lam, &mut ws);
                    if !sol.converged {
                        nc += 1;
                    }
                    maxv = maxv.max(problem.kkt_violation(&d, &sol));
                    maxit = maxit.max(sol.iterations);
                    maxs = maxs.max(sol.support.len());
                }
                eprintln!(
                    "lam {lam:e}: nonconv {nc} maxviol {maxv:e} maxit {maxit} maxsupp {maxs}"
                );
                assert_eq!(nc, 0, "lam {lam}");
                assert!(maxv < 1e-8, "lam {lam}: {maxv}");
                assert!(maxs >= 3);
            }
        }
    }

    /// The normalised entering rule finds the support in about |S| steps on the
    /// correlated grid (the plain max-residual rule slides along neighbouring depths).
    #[test]
    fn few_steps_per_pixel_on_depth_grid() {
        let a = depth_matrix(shape_sat);
        let problem = NonNegativeLasso::new(&a).unwrap();
        let mut ws = problem.workspace();
        let mut rng = ChaCha8Rng::seed_from_u64(99);
        let (mut steps, mut nnz) = (0, 0);
        let pixels = 2000;
        for _ in 0..pixels {
            let d = sparse_data(&a, &mut rng, 1e-2);
            let sol = problem.solve(&d, DEFAULT_RELATIVE_LAMBDA, &mut ws);
            assert!(sol.converged);
            steps += sol.iterations;
            nnz += sol.support.len();
        }
        let per_px = steps as f64 / pixels as f64;
        assert!(per_px < 3.0, "{per_px} steps per pixel");
        assert!(nnz >= pixels, "supports unexpectedly empty");
    }

    /// With more active columns than pitches allow (m = 2, λ → 0), entering columns
    /// are dependent and must be swapped in along the null direction; the result
    /// still matches the exhaustive solve.
    #[test]
    fn dependent_columns_are_swapped_exactly() {
        let mut rng = ChaCha8Rng::seed_from_u64(31);
        let before = SWAPS.with(|c| c.get());
        for _ in 0..300 {
            let (m, n) = (2, 7);
            let a = DMatrix::from_fn(m, n, |_, _| rng.random_range(0.1..1.0));
            let d: Vec<f64> = (0..m).map(|_| rng.random_range(0.1..1.0)).collect();
            let problem = NonNegativeLasso::new(&a).unwrap();
            let mut ws = problem.workspace();
            for lam in [1e-2, 1e-4, 1e-7] {
                let sol = problem.solve(&d, lam, &mut ws);
                assert!(sol.converged, "{sol:?}");
                assert!(problem.kkt_violation(&d, &sol) < 1e-8);
                let (_, obj_bf) = brute_force(&a, &d, sol.lambda);
                let obj = problem.objective(&d, &sol);
                assert!((obj - obj_bf).abs() <= 1e-9 * obj_bf.abs().max(1e-300));
            }
        }
        let swaps = SWAPS.with(|c| c.get()) - before;
        assert!(swaps > 0, "the swap path was never taken");
    }

    #[test]
    fn kkt_on_random_gaussian_problems() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let nd = Normal::new(0.0, 1.0).unwrap();
        for &(m, n) in &[(5, 12), (18, 381), (10, 10), (12, 4), (1, 5), (3, 1)] {
            let a = DMatrix::from_fn(m, n, |_, _| nd.sample(&mut rng));
            let problem = NonNegativeLasso::new(&a).unwrap();
            let mut ws = problem.workspace();
            for _ in 0..40 {
                let d: Vec<f64> = (0..m).map(|_| nd.sample(&mut rng)).collect();
                for lam in [0.7, 0.2, 0.05, 0.01] {
                    check_kkt(&problem, &d, lam, &mut ws);
                }
            }
        }
    }

    /// Exhaustive solve: every support S, stationarity on S, full KKT, least objective.
    fn brute_force(a: &DMatrix<f64>, d: &[f64], lambda: f64) -> (Vec<f64>, f64) {
        let n = a.ncols();
        let problem = NonNegativeLasso::new(a).unwrap();
        let g = a.transpose() * a;
        let c = a.transpose() * nalgebra::DVector::from_column_slice(d);
        let mut best: Option<(Vec<f64>, f64)> = None;
        for mask in 0u32..(1 << n) {
            let s: Vec<usize> = (0..n).filter(|j| mask & (1 << j) != 0).collect();
            let k = s.len();
            let mut coef = vec![];
            if k > 0 {
                let gs = DMatrix::from_fn(k, k, |i, j| g[(s[i], s[j])]);
                let rhs = nalgebra::DVector::from_fn(k, |i, _| c[s[i]] - 0.5 * lambda);
                let Some(x) = gs.lu().solve(&rhs) else {
                    continue;
                };
                if x.iter().any(|&v| v <= 0.0) {
                    continue;
                }
                coef = x.iter().copied().collect();
            }
            let sol = LassoSolution {
                support: s,
                coefficients: coef,
                lambda,
                iterations: 0,
                converged: true,
            };
            if problem.kkt_violation(d, &sol) > 1e-9 {
                continue;
            }
            let obj = problem.objective(d, &sol);
            if best.as_ref().is_none_or(|b| obj < b.1) {
                best = Some((sol.dense(n), obj));
            }
        }
        best.expect("a KKT point always exists")
    }

    #[test]
    fn matches_brute_force_on_small_problems() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let nd = Normal::new(0.0, 1.0).unwrap();
        let mut nonzero_cases = 0;
        for trial in 0..300 {
            let (m, n) = [(4, 6), (3, 6), (5, 5), (6, 4)][trial % 4];
            let a = DMatrix::from_fn(m, n, |_, _| nd.sample(&mut rng));
            let d: Vec<f64> = (0..m).map(|_| nd.sample(&mut rng)).collect();
            let problem = NonNegativeLasso::new(&a).unwrap();
            let mut ws = problem.workspace();
            for lam in [0.6, 0.25, 0.05, 0.01, 1e-4] {
                let sol = problem.solve(&d, lam, &mut ws);
                assert!(sol.converged);
                let (x_bf, obj_bf) = brute_force(&a, &d, sol.lambda);
                let x = sol.dense(n);
                let norm = x_bf.iter().fold(1.0f64, |s, v| s.max(v.abs()));
                for j in 0..n {
                    assert!(
                        (x[j] - x_bf[j]).abs() <= 1e-8 * norm,
                        "trial {trial} lam {lam}: {x:?} vs {x_bf:?}"
                    );
                }
                let obj = problem.objective(&d, &sol);
                assert!((obj - obj_bf).abs() <= 1e-10 * obj_bf.abs().max(1e-300));
                if !sol.support.is_empty() {
                    nonzero_cases += 1;
                }
            }
        }
        assert!(
            nonzero_cases > 500,
            "too few nontrivial cases: {nonzero_cases}"
        );
    }

    #[test]
    fn zero_at_and_above_lambda_max() {
        let a = depth_matrix(shape_exp);
        let problem = NonNegativeLasso::new(&a).unwrap();
        let mut ws = problem.workspace();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let d = sparse_data(&a, &mut rng, 1e-3);
        for lam in [1.0, 1.5, 10.0] {
            let sol = problem.solve(&d, lam, &mut ws);
            assert!(sol.support.is_empty() && sol.converged);
            assert!(problem.kkt_violation(&d, &sol) == 0.0);
        }
        // Just below λ_max: exactly one column, the most correlated one.
        let sol = problem.solve(&d, 1.0 - 1e-9, &mut ws);
        assert_eq!(sol.support.len(), 1);
        // λ_max ≤ 0: all-negative data on a positive A.
        let neg: Vec<f64> = d.iter().map(|v| -v.abs() - 0.1).collect();
        assert!(problem.lambda_max(&neg) <= 0.0);
        let sol = problem.solve(&neg, 0.05, &mut ws);
        assert!(sol.support.is_empty() && sol.converged);
        let sol = problem.solve(&[0.0; 18], 0.05, &mut ws);
        assert!(sol.support.is_empty() && sol.converged);
    }

    /// Exhaustive NNLS (`λ = 0`) for a small full-column-rank problem.
    fn nnls_brute_force(a: &DMatrix<f64>, d: &[f64]) -> Vec<f64> {
        brute_force(a, d, 0.0).0
    }

    #[test]
    fn small_lambda_reaches_nnls_when_well_posed() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let nd = Normal::new(0.0, 1.0).unwrap();
        for _ in 0..100 {
            let (m, n) = (8, 5);
            let a = DMatrix::from_fn(m, n, |_, _| nd.sample(&mut rng));
            let d: Vec<f64> = (0..m).map(|_| nd.sample(&mut rng)).collect();
            let problem = NonNegativeLasso::new(&a).unwrap();
            let mut ws = problem.workspace();
            let x_nnls = nnls_brute_force(&a, &d);
            let norm = x_nnls.iter().fold(1.0f64, |s, v| s.max(v.abs()));
            if problem.lambda_max(&d) <= 0.0 {
                assert!(x_nnls.iter().all(|&v| v == 0.0));
                continue;
            }
            for lam in [0.0, 1e-12] {
                let sol = problem.solve(&d, lam, &mut ws);
                assert!(sol.converged);
                let x = sol.dense(n);
                for j in 0..n {
                    assert!(
                        (x[j] - x_nnls[j]).abs() <= 1e-8 * norm,
                        "{x:?} vs {x_nnls:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn scaling_data_scales_solution() {
        let a = depth_matrix(shape_sat);
        let problem = NonNegativeLasso::new(&a).unwrap();
        let mut ws = problem.workspace();
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        for _ in 0..50 {
            let d = sparse_data(&a, &mut rng, 5e-3);
            let base = problem.solve(&d, DEFAULT_RELATIVE_LAMBDA, &mut ws);
            assert!(!base.support.is_empty());
            for k in [1e-3, 0.5, 3.7, 1e4] {
                let dk: Vec<f64> = d.iter().map(|v| v * k).collect();
                let sol = problem.solve(&dk, DEFAULT_RELATIVE_LAMBDA, &mut ws);
                assert_eq!(sol.support, base.support);
                assert!((sol.lambda - k * base.lambda).abs() <= 1e-12 * sol.lambda);
                for (x, y) in sol.coefficients.iter().zip(&base.coefficients) {
                    assert!((x - k * y).abs() <= 1e-7 * k * y, "{x} vs {}", k * y);
                }
            }
        }
    }

    #[test]
    fn kkt_violation_detects_wrong_solutions() {
        let a = depth_matrix(shape_exp);
        let problem = NonNegativeLasso::new(&a).unwrap();
        let mut ws = problem.workspace();
        let mut rng = ChaCha8Rng::seed_from_u64(13);
        let d = sparse_data(&a, &mut rng, 1e-3);
        let sol = problem.solve(&d, 0.05, &mut ws);
        assert!(problem.kkt_violation(&d, &sol) < 1e-9);
        let mut bad = sol.clone();
        bad.coefficients[0] *= 1.01;
        assert!(problem.kkt_violation(&d, &bad) > 1e-6);
        let mut zero = sol.clone();
        zero.support.clear();
        zero.coefficients.clear();
        assert!(problem.kkt_violation(&d, &zero) > 1e-3);
        let mut neg = sol.clone();
        neg.coefficients[0] = -1.0;
        assert!(problem.kkt_violation(&d, &neg).is_infinite());
        let mut unsorted = sol.clone();
        unsorted.support.push(0);
        unsorted.coefficients.push(1.0);
        assert!(problem.kkt_violation(&d, &unsorted).is_infinite());
    }

    #[test]
    fn degenerate_inputs_never_panic() {
        // Duplicate and zero columns, non-finite data.
        let mut a = depth_matrix(shape_exp).columns(0, 20).into_owned();
        for i in 0..18 {
            a[(i, 5)] = a[(i, 6)];
            a[(i, 7)] = 0.0;
        }
        let problem = NonNegativeLasso::new(&a).unwrap();
        let mut ws = problem.workspace();
        let mut rng = ChaCha8Rng::seed_from_u64(17);
        for _ in 0..50 {
            let d = sparse_data(&a, &mut rng, 1e-3);
            for lam in [0.3, 0.05, 1e-3, 0.0] {
                let sol = problem.solve(&d, lam, &mut ws);
                assert!(sol.iterations <= 10 * 18 + 50);
                if sol.converged {
                    assert!(problem.kkt_violation(&d, &sol) <= KKT_TOLERANCE);
                }
            }
        }
        let mut d = vec![1.0; 18];
        d[3] = f64::NAN;
        let sol = problem.solve(&d, 0.05, &mut ws);
        assert!(!sol.converged && sol.support.is_empty());
        let sol = problem.solve(&[1.0; 3], 0.05, &mut ws);
        assert!(!sol.converged);
        let sol = problem.solve(&[1.0; 18], -1.0, &mut ws);
        assert!(!sol.converged);
        assert!(NonNegativeLasso::new(&DMatrix::zeros(0, 3)).is_err());
        let mut inf = DMatrix::zeros(2, 3);
        inf[(0, 0)] = f64::INFINITY;
        assert!(NonNegativeLasso::new(&inf).is_err());
    }

    fn planes_for(a: &DMatrix<f64>, w: usize, h: usize, seed: u64) -> Vec<Plane> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut planes: Vec<Plane> = (0..a.nrows()).map(|_| Plane::zeros(w, h)).collect();
        for k in 0..w * h {
            let d = sparse_data(a, &mut rng, 1e-2);
            for (p, v) in planes.iter_mut().zip(d) {
                p.data[k] = v as f32;
            }
        }
        planes
    }

    #[test]
    fn solve_image_matches_per_pixel_solve() {
        let a = depth_matrix(shape_exp);
        let problem = NonNegativeLasso::new(&a).unwrap();
        let (w, h) = (73, 61); // several chunks, a ragged last one
        let planes = planes_for(&a, w, h, 21);
        let calls = AtomicUsize::new(0);
        let max_done = AtomicUsize::new(0);
        let out = solve_image(
            &problem,
            &planes,
            DEFAULT_RELATIVE_LAMBDA,
            &|| false,
            &|done| {
                calls.fetch_add(1, Ordering::Relaxed);
                max_done.fetch_max(done, Ordering::Relaxed);
            },
        )
        .unwrap();
        assert_eq!((out.width, out.height, out.n_candidates), (w, h, 381));
        assert_eq!(out.len(), w * h);
        assert_eq!(out.non_converged, 0);
        assert_eq!(
            calls.load(Ordering::Relaxed),
            (w * h).div_ceil(CHUNK_PIXELS)
        );
        assert_eq!(max_done.load(Ordering::Relaxed), w * h);
        let mut ws = problem.workspace();
        let mut counts = vec![0u64; 381];
        for k in 0..w * h {
            let d: Vec<f64> = planes.iter().map(|p| f64::from(p.data[k])).collect();
            let sol = problem.solve(&d, DEFAULT_RELATIVE_LAMBDA, &mut ws);
            let (idx, val) = out.pixel(k);
            let want_idx: Vec<u16> = sol.support.iter().map(|&j| j as u16).collect();
            let want_val: Vec<f32> = sol.coefficients.iter().map(|&v| v as f32).collect();
            assert_eq!(idx, &want_idx[..]);
            assert_eq!(val, &want_val[..]);
            for &j in &sol.support {
                counts[j] += 1;
            }
        }
        assert_eq!(out.counts_per_candidate(), counts);
    }

    #[test]
    fn solve_image_honours_cancel_and_checks_sizes() {
        let a = depth_matrix(shape_exp);
        let problem = NonNegativeLasso::new(&a).unwrap();
        let planes = planes_for(&a, 100, 100, 23);
        let r = solve_image(&problem, &planes, 0.05, &|| true, &|_| {});
        assert!(matches!(r, Err(SolverError::Cancelled)));
        // Cancel after a couple of polls.
        let polls = AtomicUsize::new(0);
        let r = solve_image(
            &problem,
            &planes,
            0.05,
            &|| polls.fetch_add(1, Ordering::Relaxed) >= 2,
            &|_| {},
        );
        assert!(matches!(r, Err(SolverError::Cancelled)));
        let r = solve_image(&problem, &planes[..17], 0.05, &|| false, &|_| {});
        assert!(matches!(r, Err(SolverError::SizeMismatch(_))));
        let mut bad = planes.clone();
        bad[4] = Plane::zeros(100, 99);
        let r = solve_image(&problem, &bad, 0.05, &|| false, &|_| {});
        assert!(matches!(r, Err(SolverError::SizeMismatch(_))));
        let r = solve_image(&problem, &planes, f64::NAN, &|| false, &|_| {});
        assert!(matches!(r, Err(SolverError::InvalidParameter(_))));
        // An empty image is fine.
        let empty: Vec<Plane> = (0..18).map(|_| Plane::zeros(0, 0)).collect();
        let out = solve_image(&problem, &empty, 0.05, &|| false, &|_| {}).unwrap();
        assert!(out.is_empty());
    }

    #[test]
    fn counts_per_candidate_on_hand_made_supports() {
        let s = PixelSupports {
            width: 2,
            height: 2,
            n_candidates: 5,
            offsets: vec![0, 2, 2, 5, 6],
            indices: vec![1, 3, 0, 1, 4, 1],
            values: vec![0.5, 1.0, 2.0, 0.1, 0.2, 0.3],
            non_converged: 0,
        };
        assert_eq!(s.counts_per_candidate(), vec![1, 3, 0, 1, 1]);
        assert_eq!(s.pixel(0), (&[1u16, 3][..], &[0.5f32, 1.0][..]));
        assert_eq!(s.pixel(1).0.len(), 0);
        assert_eq!(s.pixel(3), (&[1u16][..], &[0.3f32][..]));
    }
}
