//! Preconditioners of the conjugate gradients of Eq. 19 (see the parent
//! module's documentation for what each one is worth): the frequency-block
//! preconditioner, the per-frequency `L × L` blocks of the stationary part of
//! the normal operator inverted by Cholesky ([`BlockPreconditioner`],
//! [`hermitian_inverse`]). The Jacobi diagonal is `Operator::diagonal`, a
//! method of the operator.

use rayon::prelude::*;

use super::operator::{Operator, Workspace};
use crate::fft::{Complex32, Fft2d, Spectrum};

/// Inverse per-frequency blocks of the stationary normal operator.
pub(super) struct BlockPreconditioner {
    layers: usize,
    /// `layers²` values per bin, row-major block, bin-major like [`Spectrum`].
    inverse: Vec<Complex32>,
}

impl BlockPreconditioner {
    /// The stationary blocks without regulariser; `lambda_of` turns the DC curvature
    /// into `λ`, which is added as `λ |D̂(k)|²` before inversion.
    /// `weights`: each layer's share of `λ` (`super::PenaltyWeights`).
    pub(super) fn new(op: &Operator, mu: f64, weights: &[f64]) -> Self {
        let fft = &op.fft;
        let l = op.layers;
        let (gw, gh) = (fft.width(), fft.height());
        let r = op.r;
        let pairs: Vec<(usize, usize)> = (0..l).flat_map(|i| (i..l).map(move |j| (i, j))).collect();
        // c_ij(τ) = Σ_f mean_u P_{i,f}(u) P_{j,f}(u − τ), exactly, from one period
        // (2p × 2p) of each pattern: P is l * h with the kernel wrapped onto the
        // period torus, and the cross-correlation is an FFT on that torus. This is
        // the stationary average over an infinite domain, and positive semi-definite.
        let lag = 2 * r as i64;
        let side = (2 * lag + 1) as usize;
        // A BTreeMap and an ordered reduction: deterministic sums.
        let mut by_pitch: std::collections::BTreeMap<u32, Vec<usize>> = Default::default();
        for (f, p) in op.patterns.iter().enumerate() {
            by_pitch.entry(p.pitch_px).or_default().push(f);
        }
        let zero_c = || vec![vec![0.0f64; side * side]; pairs.len()];
        let corr: Vec<Vec<f64>> = by_pitch
            .into_par_iter()
            .map(|(pitch, fs)| {
                let n = 2 * pitch as usize;
                let tfft = Fft2d::new(n, n);
                let wrapped: Vec<Spectrum> =
                    op.kernels.iter().map(|k| tfft.kernel_spectrum(k)).collect();
                let mut acc = zero_c();
                let mut grid = tfft.grid_zeros();
                let mut lspec = tfft.spectrum_zeros();
                for f in fs {
                    let pat = op.patterns[f];
                    for (y, row) in grid.chunks_exact_mut(n).enumerate() {
                        for (x, v) in row.iter_mut().enumerate() {
                            *v = pat.value(x as i64, y as i64);
                        }
                    }
                    tfft.forward_seq(&grid, &mut lspec);
                    let pspec: Vec<Spectrum> = wrapped
                        .iter()
                        .map(|hk| {
                            let mut p = lspec.clone();
                            p.mul_assign(hk);
                            p
                        })
                        .collect();
                    for (k, &(i, j)) in pairs.iter().enumerate() {
                        let mut c = tfft.spectrum_zeros();
                        c.mul_conj_acc(&pspec[i], &pspec[j]);
                        tfft.inverse_seq(&mut c, &mut grid);
                        let norm = 1.0 / (n * n) as f64;
                        for ty in -lag..=lag {
                            let py = ty.rem_euclid(n as i64) as usize;
                            let row = &mut acc[k][(ty + lag) as usize * side..][..side];
                            for (tx, o) in (-lag..=lag).zip(row.iter_mut()) {
                                let px = tx.rem_euclid(n as i64) as usize;
                                *o += grid[py * n + px] as f64 * norm;
                            }
                        }
                    }
                }
                acc
            })
            .collect::<Vec<_>>()
            .into_iter()
            .fold(zero_c(), |mut a, b| {
                for (x, y) in a.iter_mut().zip(b) {
                    x.iter_mut().zip(y).for_each(|(u, v)| *u += v);
                }
                a
            });
        // K_ij(τ) = c_ij(τ) g_ij(τ) with g_ij = h_i ⋆ h_j (zero beyond 2r); its
        // spectrum per pair.
        let blocks: Vec<Spectrum> = pairs
            .par_iter()
            .zip(corr)
            .map(|(&(i, j), c)| {
                let mut g = fft.spectrum_zeros();
                g.data
                    .iter_mut()
                    .zip(op.kspec[i].data.iter().zip(&op.kspec[j].data))
                    .for_each(|(o, (&a, &b))| *o = a.conj() * b);
                let mut gg = fft.grid_zeros();
                fft.inverse_seq(&mut g, &mut gg);
                let mut k = fft.grid_zeros();
                for ty in -lag..=lag {
                    let gy = ty.rem_euclid(gh as i64) as usize;
                    for tx in -lag..=lag {
                        let gx = tx.rem_euclid(gw as i64) as usize;
                        let idx = gy * gw + gx;
                        let ci = (ty + lag) as usize * side + (tx + lag) as usize;
                        k[idx] = (c[ci] * gg[idx] as f64) as f32;
                    }
                }
                let mut s = fft.spectrum_zeros();
                fft.forward_seq(&k, &mut s);
                s
            })
            .collect();
        let pair_index = |i: usize, j: usize| {
            let (a, b) = if i <= j { (i, j) } else { (j, i) };
            pairs.iter().position(|&p| p == (a, b)).expect("pair")
        };
        let dc_curvature = (0..l)
            .map(|i| blocks[pair_index(i, i)].data[0].re as f64)
            .sum::<f64>()
            / l as f64;
        let lambda = mu * dc_curvature;
        let ridge = 1e-6 * dc_curvature;
        let bins = fft.bins();
        let mut inverse = vec![Complex32::new(0.0, 0.0); bins * gh * l * l];
        inverse
            .par_chunks_mut(gh * l * l)
            .enumerate()
            .for_each(|(kx, chunk)| {
                let sx = (std::f64::consts::PI * kx as f64 / gw as f64).sin();
                let mut m = vec![(0.0f64, 0.0f64); l * l];
                for ky in 0..gh {
                    let sy = (std::f64::consts::PI * ky as f64 / gh as f64).sin();
                    let d2 = 4.0 * (sx * sx + sy * sy);
                    let b = kx * gh + ky;
                    for i in 0..l {
                        for j in 0..l {
                            let v = blocks[pair_index(i, j)].data[b];
                            // Blocks hold (i ≤ j); the lower triangle is the conjugate.
                            m[i * l + j] = if i <= j {
                                (v.re as f64, v.im as f64)
                            } else {
                                (v.re as f64, -v.im as f64)
                            };
                        }
                        m[i * l + i].0 += lambda * weights[i] * d2 + ridge;
                        m[i * l + i].1 = 0.0;
                    }
                    let inv = hermitian_inverse(&m, l, ridge);
                    for (o, v) in chunk[ky * l * l..(ky + 1) * l * l].iter_mut().zip(inv) {
                        *o = Complex32::new(v.0 as f32, v.1 as f32);
                    }
                }
            });
        Self { layers: l, inverse }
    }

    /// `z = M⁻¹ s`, slices on the domain.
    pub(super) fn apply(&self, op: &Operator, s: &[Vec<f32>]) -> Vec<Vec<f32>> {
        let fft = &op.fft;
        let (w, h) = (op.w, op.h);
        let l = self.layers;
        // The operator's pooled workspaces, one per layer: `acc` holds the
        // gradient's spectrum, `tmp` the preconditioned one.
        let mut bufs: Vec<Workspace> = (0..l).map(|_| op.take_workspace()).collect();
        bufs.par_iter_mut().zip(s).for_each(|(b, si)| {
            fft.forward_seq_rows_with(&mut b.acc, 0..h, |y, row| {
                row[..w].copy_from_slice(&si[y * w..(y + 1) * w]);
                row[w..].fill(0.0);
            });
        });
        let mut outs: Vec<Spectrum> = bufs
            .iter_mut()
            .map(|b| std::mem::replace(&mut b.tmp, Spectrum::zeros(0, 0)))
            .collect();
        let n = outs[0].data.len();
        for b in 0..n {
            let blk = &self.inverse[b * l * l..(b + 1) * l * l];
            for (i, o) in outs.iter_mut().enumerate() {
                let mut acc = Complex32::new(0.0, 0.0);
                for (j, sj) in bufs.iter().enumerate() {
                    acc += blk[i * l + j] * sj.acc.data[b];
                }
                o.data[b] = acc;
            }
        }
        let z = bufs
            .par_iter_mut()
            .zip(outs)
            .map(|(b, mut o)| {
                let mut z = vec![0.0f32; w * h];
                fft.inverse_seq_rows_with(&mut o, 0..h, |y, row, norm| {
                    for (d, &v) in z[y * w..(y + 1) * w].iter_mut().zip(&row[..w]) {
                        *d = v * norm;
                    }
                });
                b.tmp = o;
                z
            })
            .collect();
        op.put_workspaces(bufs);
        z
    }
}

/// Inverse of a Hermitian positive `l × l` matrix (complex as `(re, im)`), by
/// Cholesky; the ridge is increased until the factorisation succeeds.
fn hermitian_inverse(m: &[(f64, f64)], l: usize, ridge: f64) -> Vec<(f64, f64)> {
    type C = (f64, f64);
    let mul = |a: C, b: C| (a.0 * b.0 - a.1 * b.1, a.0 * b.1 + a.1 * b.0);
    let conj = |a: C| (a.0, -a.1);
    let mut extra = 0.0;
    loop {
        let mut lo = vec![(0.0f64, 0.0f64); l * l];
        let mut ok = true;
        for j in 0..l {
            let mut d = m[j * l + j].0 + extra;
            for k in 0..j {
                let v = lo[j * l + k];
                d -= v.0 * v.0 + v.1 * v.1;
            }
            if d.is_nan() || d <= 0.0 {
                ok = false;
                break;
            }
            let d = d.sqrt();
            lo[j * l + j] = (d, 0.0);
            for i in j + 1..l {
                let mut s = m[i * l + j];
                for k in 0..j {
                    let t = mul(lo[i * l + k], conj(lo[j * l + k]));
                    s = (s.0 - t.0, s.1 - t.1);
                }
                lo[i * l + j] = (s.0 / d, s.1 / d);
            }
        }
        if ok {
            // inverse = L⁻ᴴ L⁻¹: solve column by column.
            let mut inv = vec![(0.0f64, 0.0f64); l * l];
            for c in 0..l {
                // Forward: L y = e_c.
                let mut y = vec![(0.0f64, 0.0f64); l];
                for i in 0..l {
                    let mut s = if i == c { (1.0, 0.0) } else { (0.0, 0.0) };
                    for k in 0..i {
                        let t = mul(lo[i * l + k], y[k]);
                        s = (s.0 - t.0, s.1 - t.1);
                    }
                    let d = lo[i * l + i].0;
                    y[i] = (s.0 / d, s.1 / d);
                }
                // Backward: Lᴴ x = y.
                let mut x = vec![(0.0f64, 0.0f64); l];
                for i in (0..l).rev() {
                    let mut s = y[i];
                    for k in i + 1..l {
                        let t = mul(conj(lo[k * l + i]), x[k]);
                        s = (s.0 - t.0, s.1 - t.1);
                    }
                    let d = lo[i * l + i].0;
                    x[i] = (s.0 / d, s.1 / d);
                }
                for i in 0..l {
                    inv[i * l + c] = x[i];
                }
            }
            return inv;
        }
        extra = if extra == 0.0 {
            ridge.max(1e-30)
        } else {
            extra * 10.0
        };
    }
}
