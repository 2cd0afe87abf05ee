//! The direct-component ratio matrix `A` (paper Eq. 14, used in Eq. 12–17).
//!
//! `α(h_T, p)` is the direct component that Eq. 6 measures on a uniform, unit
//! layer at depth `T` under the capture's actual shifts of pitch `p`: the mean over
//! pixels of (max over phases − min over phases) of `(l_p * h_T) * h_T`.
//!
//! The paper writes Eq. 14 as the image max minus the image min of one phase; for
//! three phases that literal form is off from what Eq. 6 measures by a
//! `(p, T)`-dependent factor of 1.3–2.5, so we compute the quantity Eq. 6 really
//! measures. The pattern is periodic with period `2p`, so `(l * h) * h` is computed
//! exactly on a `2p × 2p` torus: the kernel is folded onto the torus and the two
//! convolutions become products of small DFTs (rustfft).
//!
//! `A` is costly for fine candidate grids (381 depths × 18 pitches), so it can be
//! cached by the caller through [`RatioStore`], keyed by a SHA-256 of its inputs.

use nalgebra::DMatrix;
use rayon::prelude::*;
use rustfft::FftPlanner;
use rustfft::num_complex::Complex64;
use serde::Serialize;
use sha2::{Digest, Sha256};

use crate::error::{Result, SolverError};
use crate::pattern::CheckerPattern;
use crate::psf::{Kernel, Medium, depth_psf};

/// Everything `A` depends on.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RatioInputs {
    /// The medium (q, σ, kernel sampling).
    pub medium: Medium,
    /// Candidate optical depths (columns of `A`).
    pub candidates: Vec<f64>,
    /// Each pitch (rows of `A`, in this order) with the shifts the capture took.
    pub pitches: Vec<PitchShifts>,
}

/// One pitch and its shifts.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct PitchShifts {
    /// Square size, px.
    pub pitch_px: u32,
    /// `(s_x, s_y)` of each phase.
    pub shifts: Vec<[i64; 2]>,
}

impl RatioInputs {
    /// A stable hex key for caching: SHA-256 of the canonical JSON of the inputs
    /// plus an algorithm version.
    pub fn cache_key(&self) -> String {
        let mut h = Sha256::new();
        h.update(b"lamina-ratio-v1\n");
        h.update(serde_json::to_vec(self).expect("inputs serialise"));
        h.finalize().iter().map(|b| format!("{b:02x}")).collect()
    }
}

/// A place to keep computed ratio matrices (disk, memory). The solver itself does no I/O.
pub trait RatioStore: Sync {
    /// The stored matrix entries (row-major, `rows × cols`) for `key`, if any.
    fn load(&self, key: &str, rows: usize, cols: usize) -> Option<Vec<f64>>;
    /// Keep the entries for `key`; failures are the store's business (log and go on).
    fn store(&self, key: &str, rows: usize, cols: usize, values: &[f64]);
}

/// A store that keeps nothing.
#[derive(Debug, Default, Clone, Copy)]
pub struct NoStore;

impl RatioStore for NoStore {
    fn load(&self, _: &str, _: usize, _: usize) -> Option<Vec<f64>> {
        None
    }
    fn store(&self, _: &str, _: usize, _: usize, _: &[f64]) {}
}

/// Fold a centred kernel onto an `n × n` torus.
fn fold_kernel(kernel: &Kernel, n: usize) -> Vec<Complex64> {
    let mut t = vec![Complex64::new(0.0, 0.0); n * n];
    let r = kernel.radius as i64;
    for dy in -r..=r {
        for dx in -r..=r {
            let v = kernel.at(dx, dy);
            if v != 0.0 {
                let (x, y) = (
                    dx.rem_euclid(n as i64) as usize,
                    dy.rem_euclid(n as i64) as usize,
                );
                t[y * n + x].re += v;
            }
        }
    }
    t
}

/// In-place 2-D DFT of an `n × n` array (rows, then columns).
fn dft2(data: &mut [Complex64], n: usize, inverse: bool) {
    let mut planner = FftPlanner::<f64>::new();
    let fft = if inverse {
        planner.plan_fft_inverse(n)
    } else {
        planner.plan_fft_forward(n)
    };
    for row in data.chunks_mut(n) {
        fft.process(row);
    }
    let mut col = vec![Complex64::new(0.0, 0.0); n];
    for x in 0..n {
        for y in 0..n {
            col[y] = data[y * n + x];
        }
        fft.process(&mut col);
        for y in 0..n {
            data[y * n + x] = col[y];
        }
    }
    if inverse {
        let k = 1.0 / (n * n) as f64;
        data.iter_mut().for_each(|v| *v *= k);
    }
}

/// `(l * h) * h` on the `2p × 2p` torus for each shift of `pitch` (row-major).
pub fn torus_responses(kernel: &Kernel, pitch: &PitchShifts) -> Vec<Vec<f64>> {
    let n = 2 * pitch.pitch_px as usize;
    let mut h = fold_kernel(kernel, n);
    dft2(&mut h, n, false);
    let h2: Vec<Complex64> = h.iter().map(|v| v * v).collect();
    pitch
        .shifts
        .iter()
        .map(|s| {
            let pat = CheckerPattern {
                pitch_px: pitch.pitch_px,
                shift_px: *s,
            };
            let mut l: Vec<Complex64> = (0..n * n)
                .map(|i| Complex64::new(pat.value((i % n) as i64, (i / n) as i64) as f64, 0.0))
                .collect();
            dft2(&mut l, n, false);
            l.iter_mut().zip(&h2).for_each(|(a, b)| *a *= b);
            dft2(&mut l, n, true);
            l.iter().map(|v| v.re).collect()
        })
        .collect()
}

/// `l * h` on the `2p × 2p` torus for the unshifted pattern of `pitch_px`
/// (row-major): one period of the blurred illumination, exact on any domain.
pub(crate) fn torus_blurred_pattern(kernel: &Kernel, pitch_px: u32) -> Vec<f64> {
    let n = 2 * pitch_px as usize;
    let mut h = fold_kernel(kernel, n);
    dft2(&mut h, n, false);
    let pat = CheckerPattern {
        pitch_px,
        shift_px: [0, 0],
    };
    let mut l: Vec<Complex64> = (0..n * n)
        .map(|i| Complex64::new(pat.value((i % n) as i64, (i / n) as i64) as f64, 0.0))
        .collect();
    dft2(&mut l, n, false);
    l.iter_mut().zip(&h).for_each(|(a, b)| *a *= b);
    dft2(&mut l, n, true);
    l.iter().map(|v| v.re).collect()
}

/// `α(h, p)` for one kernel and one pitch with its shifts (Eq. 14 as Eq. 6 measures it).
pub fn direct_component_ratio(kernel: &Kernel, pitch: &PitchShifts) -> Result<f64> {
    if pitch.shifts.len() < 2 {
        return Err(SolverError::NotEnoughData(format!(
            "pitch {} px has {} phase(s); the ratio needs at least 2",
            pitch.pitch_px,
            pitch.shifts.len()
        )));
    }
    let responses = torus_responses(kernel, pitch);
    let cells = responses[0].len();
    let mut total = 0.0;
    for i in 0..cells {
        let (mut mx, mut mn) = (f64::NEG_INFINITY, f64::INFINITY);
        for r in &responses {
            mx = mx.max(r[i]);
            mn = mn.min(r[i]);
        }
        total += mx - mn;
    }
    Ok(total / cells as f64)
}

/// The matrix `A` (rows: pitches in input order; columns: candidates), computed
/// or taken from `store`.
pub fn ratio_matrix(inputs: &RatioInputs, store: &dyn RatioStore) -> Result<DMatrix<f64>> {
    inputs.medium.validate()?;
    let (rows, cols) = (inputs.pitches.len(), inputs.candidates.len());
    if rows == 0 || cols == 0 {
        return Err(SolverError::NotEnoughData(
            "no pitches or no candidate depths".into(),
        ));
    }
    let key = inputs.cache_key();
    if let Some(v) = store.load(&key, rows, cols)
        && v.len() == rows * cols
    {
        return Ok(DMatrix::from_row_slice(rows, cols, &v));
    }
    let columns: Vec<Vec<f64>> = inputs
        .candidates
        .par_iter()
        .map(|&t| {
            let kernel = depth_psf(t, &inputs.medium)?;
            inputs
                .pitches
                .iter()
                .map(|p| direct_component_ratio(&kernel, p))
                .collect::<Result<Vec<f64>>>()
        })
        .collect::<Result<_>>()?;
    let a = DMatrix::from_fn(rows, cols, |i, j| columns[j][i]);
    let row_major: Vec<f64> = (0..rows)
        .flat_map(|i| (0..cols).map(move |j| (i, j)))
        .map(|(i, j)| a[(i, j)])
        .collect();
    store.store(&key, rows, cols, &row_major);
    Ok(a)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pattern::PhaseScheme;
    use crate::plane::Plane;
    use crate::psf::sample_psf;

    fn pitch(p: u32, scheme: PhaseScheme) -> PitchShifts {
        PitchShifts {
            pitch_px: p,
            shifts: scheme.shifts(p),
        }
    }

    #[test]
    fn ratio_falls_with_depth_and_rises_with_pitch() {
        // Eq. 8: D_d(p_i) < D_d(p_j) for p_i < p_j; and deeper layers keep less direct light.
        let m = Medium::new(0.9, 4.0);
        let depths = [1.5, 3.0, 5.0, 10.0, 15.0];
        let pitches: Vec<PitchShifts> =
            (3..=20).map(|p| pitch(p, PhaseScheme::Diagonal3)).collect();
        let a = ratio_matrix(
            &RatioInputs {
                medium: m,
                candidates: depths.to_vec(),
                pitches,
            },
            &NoStore,
        )
        .unwrap();
        for j in 0..depths.len() {
            for i in 1..18 {
                assert!(
                    a[(i, j)] > a[(i - 1, j)],
                    "pitch rise at T={} row {i}",
                    depths[j]
                );
            }
        }
        for i in 0..18 {
            for j in 1..depths.len() {
                assert!(
                    a[(i, j)] < a[(i, j - 1)],
                    "depth fall at row {i} T={}",
                    depths[j]
                );
            }
        }
        // A delta-like PSF under 18 phases separates perfectly: D of a unit layer → 1.
        assert!(a[(17, 0)] > 0.0 && a[(17, 0)] <= 1.0);
    }

    /// Direct spatial computation of (l*h)*h on a large plane, then Eq. 6 over the
    /// phases in the centre: must equal the torus value.
    #[test]
    fn torus_ratio_equals_direct_spatial_eq6() {
        let m = Medium {
            psf_radius_px: 6,
            ..Medium::new(0.9, 1.5)
        };
        let kernel = sample_psf(4.0, &m).unwrap();
        let p = 5u32;
        let ps = pitch(p, PhaseScheme::Diagonal3);
        let torus = direct_component_ratio(&kernel, &ps).unwrap();
        let r = kernel.radius as i64;
        // Region of interest: one full period 2p x 2p, computed by direct convolution.
        let n = 2 * p as i64;
        let mut maxv = vec![f64::NEG_INFINITY; (n * n) as usize];
        let mut minv = vec![f64::INFINITY; (n * n) as usize];
        for s in &ps.shifts {
            let pat = CheckerPattern {
                pitch_px: p,
                shift_px: *s,
            };
            // lh on a window padded by r.
            let w = (n + 2 * r) as usize;
            let lh = Plane::from_fn(w, w, |x, y| {
                let (cx, cy) = (x as i64 - r, y as i64 - r);
                let mut acc = 0.0;
                for dy in -r..=r {
                    for dx in -r..=r {
                        acc += kernel.at(dx, dy) * pat.value(cx - dx, cy - dy) as f64;
                    }
                }
                acc as f32
            });
            for y in 0..n {
                for x in 0..n {
                    let mut acc = 0.0;
                    for dy in -r..=r {
                        for dx in -r..=r {
                            acc += kernel.at(dx, dy)
                                * lh.get((x - dx + r) as usize, (y - dy + r) as usize) as f64;
                        }
                    }
                    let i = (y * n + x) as usize;
                    maxv[i] = maxv[i].max(acc);
                    minv[i] = minv[i].min(acc);
                }
            }
        }
        let direct = maxv.iter().zip(&minv).map(|(a, b)| a - b).sum::<f64>() / (n * n) as f64;
        assert!(
            (direct - torus).abs() < 1e-5,
            "direct {direct} torus {torus}"
        );
    }

    #[test]
    fn literal_one_phase_max_minus_min_differs_from_what_eq6_measures() {
        // Documented deviation from the paper's literal Eq. 14 (factor 1.3–2.5).
        let m = Medium::new(0.9, 4.0);
        let kernel = sample_psf(5.0, &m).unwrap();
        let ps = pitch(6, PhaseScheme::Diagonal3);
        let measured = direct_component_ratio(&kernel, &ps).unwrap();
        let one = PitchShifts {
            pitch_px: 6,
            shifts: vec![[0, 0]],
        };
        let image = &torus_responses(&kernel, &one)[0];
        let literal = image.iter().cloned().fold(f64::MIN, f64::max)
            - image.iter().cloned().fold(f64::MAX, f64::min);
        let factor = literal / measured;
        assert!(
            factor > 1.2 && factor < 3.0,
            "literal {literal} measured {measured}"
        );
    }

    #[test]
    fn cache_key_changes_with_inputs_and_store_is_used() {
        use std::sync::Mutex;
        #[derive(Default)]
        struct Mem(Mutex<Vec<(String, Vec<f64>)>>);
        impl RatioStore for Mem {
            fn load(&self, key: &str, _: usize, _: usize) -> Option<Vec<f64>> {
                self.0
                    .lock()
                    .unwrap()
                    .iter()
                    .find(|(k, _)| k == key)
                    .map(|(_, v)| v.clone())
            }
            fn store(&self, key: &str, _: usize, _: usize, values: &[f64]) {
                self.0
                    .lock()
                    .unwrap()
                    .push((key.to_string(), values.to_vec()));
            }
        }
        let mut inputs = RatioInputs {
            medium: Medium::new(0.9, 4.0),
            candidates: vec![2.0, 3.0],
            pitches: vec![
                pitch(3, PhaseScheme::Diagonal3),
                pitch(4, PhaseScheme::Diagonal3),
            ],
        };
        let k1 = inputs.cache_key();
        let store = Mem::default();
        let a = ratio_matrix(&inputs, &store).unwrap();
        assert_eq!(store.0.lock().unwrap().len(), 1);
        // Poison the stored copy: a second call must return the stored values.
        store.0.lock().unwrap()[0].1[0] = 42.0;
        let b = ratio_matrix(&inputs, &store).unwrap();
        assert_eq!(b[(0, 0)], 42.0);
        assert_eq!(b[(1, 1)], a[(1, 1)]);
        inputs.pitches[0].shifts[1] = [2, 2];
        assert_ne!(k1, inputs.cache_key());
    }
}
