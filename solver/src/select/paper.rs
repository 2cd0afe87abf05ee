//! The paper's depth selection (Eq. 16): the local maxima of the smoothed
//! count `f(T)` of pixels whose lasso (Eq. 15) uses candidate `T`.

use serde::{Deserialize, Serialize};

use super::profile::{DepthProfile, IllFitted};
use crate::error::{Result, SolverError};

/// Options of the paper's peak picking on `f(T)`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PaperSelection {
    /// Gaussian smoothing of `f(T)`, in candidate-grid steps (0 = none).
    pub smoothing_steps: f64,
    /// A peak must reach this fraction of the highest smoothed value.
    pub min_peak_fraction: f64,
    /// At most this many depths are returned (the highest peaks).
    pub max_depths: usize,
}

impl Default for PaperSelection {
    fn default() -> Self {
        Self {
            smoothing_steps: 1.0,
            min_peak_fraction: 0.05,
            max_depths: 4,
        }
    }
}

/// Gaussian smoothing with reflecting ends.
pub fn smooth(values: &[f64], sigma_steps: f64) -> Vec<f64> {
    if sigma_steps <= 0.0 || values.len() < 2 {
        return values.to_vec();
    }
    let radius = (3.0 * sigma_steps).ceil() as i64;
    let weights: Vec<f64> = (-radius..=radius)
        .map(|k| (-(k * k) as f64 / (2.0 * sigma_steps * sigma_steps)).exp())
        .collect();
    let n = values.len() as i64;
    let reflect = |i: i64| -> usize {
        let p = 2 * n;
        let m = i.rem_euclid(p);
        (if m < n { m } else { p - 1 - m }) as usize
    };
    (0..n)
        .map(|i| {
            let (mut s, mut wsum) = (0.0, 0.0);
            for (k, w) in (-radius..=radius).zip(&weights) {
                s += w * values[reflect(i + k)];
                wsum += w;
            }
            s / wsum
        })
        .collect()
}

/// Indices of local maxima (a plateau counts once, at its centre; the ends count
/// when they are higher than their neighbour).
pub fn local_maxima(values: &[f64]) -> Vec<usize> {
    let n = values.len();
    let mut out = Vec::new();
    let mut i = 0;
    while i < n {
        let mut j = i;
        while j + 1 < n && values[j + 1] == values[i] {
            j += 1;
        }
        let left_lower = i == 0 || values[i - 1] < values[i];
        let right_lower = j + 1 == n || values[j + 1] < values[i];
        if left_lower && right_lower && n > 1 && (i > 0 || j + 1 < n) {
            out.push((i + j) / 2);
        }
        i = j + 1;
    }
    out
}

/// The paper's Eq. 16 selection from per-candidate counts.
pub fn select_paper(
    candidates: &[f64],
    counts: &[u64],
    opts: &PaperSelection,
) -> Result<DepthProfile> {
    if candidates.len() != counts.len() {
        return Err(SolverError::SizeMismatch(format!(
            "{} counts for {} candidates",
            counts.len(),
            candidates.len()
        )));
    }
    let score: Vec<f64> = counts.iter().map(|&c| c as f64).collect();
    let smoothed = smooth(&score, opts.smoothing_steps);
    let top = smoothed.iter().cloned().fold(0.0, f64::max);
    if !(top > 0.0) {
        return Err(SolverError::NotEnoughData(
            "no pixel selected any depth (is the capture dark, or lambda too large?)".into(),
        ));
    }
    let mut peaks: Vec<usize> = local_maxima(&smoothed)
        .into_iter()
        .filter(|&i| smoothed[i] >= opts.min_peak_fraction * top)
        .collect();
    peaks.sort_by(|&a, &b| smoothed[b].total_cmp(&smoothed[a]));
    // A peak on the first or last candidate is an edge, not a layer.
    let n = candidates.len();
    let at_edge = |i: usize| i == 0 || i + 1 == n;
    let edge_peaks: Vec<f64> = peaks
        .iter()
        .take(opts.max_depths.max(1))
        .filter(|&&i| at_edge(i))
        .map(|&i| candidates[i])
        .collect();
    peaks.retain(|&i| !at_edge(i));
    peaks.truncate(opts.max_depths.max(1));
    peaks.sort_unstable();
    let ill_fitted = (!edge_peaks.is_empty()).then(|| {
        IllFitted::new(
            edge_peaks,
            candidates,
            peaks.iter().map(|&i| candidates[i]).collect(),
        )
    });
    Ok(DepthProfile {
        candidates: candidates.to_vec(),
        score,
        smoothed,
        selected: peaks,
        ill_fitted,
        confidence: Vec::new(),
        rival: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_the_two_bumps_and_ignores_small_noise() {
        let cands: Vec<f64> = (0..100).map(|i| 1.01 + 0.05 * i as f64).collect();
        let counts: Vec<u64> = (0..100)
            .map(|i| {
                let a = 1000.0 * (-((i as f64 - 20.0) / 3.0).powi(2)).exp();
                let b = 600.0 * (-((i as f64 - 70.0) / 4.0).powi(2)).exp();
                let noise = if i % 7 == 0 { 10.0 } else { 0.0 };
                (a + b + noise) as u64
            })
            .collect();
        let p = select_paper(&cands, &counts, &PaperSelection::default()).unwrap();
        assert_eq!(p.selected, vec![20, 70]);
        assert!((p.selected_depths()[1] - 4.51).abs() < 1e-9);
    }

    #[test]
    fn a_peak_on_the_last_candidate_is_not_a_layer() {
        // f(T) rising to the end of the range, and a smaller interior bump.
        let cands: Vec<f64> = (0..100).map(|i| 1.01 + 0.05 * i as f64).collect();
        let counts: Vec<u64> = (0..100)
            .map(|i| {
                let bump = 500.0 * (-((i as f64 - 30.0) / 3.0).powi(2)).exp();
                (bump + 10.0 * i as f64) as u64
            })
            .collect();
        let p = select_paper(&cands, &counts, &PaperSelection::default()).unwrap();
        assert_eq!(p.selected, vec![30]);
        let ill = p.ill_fitted.expect("the edge peak is reported");
        assert_eq!(ill.edge_depths, vec![cands[99]]);
        assert_eq!(ill.returned_depths, vec![cands[30]]);
        assert!(ill.message.contains("edge"), "{}", ill.message);
        // Interior peaks only: nothing to report.
        let inner: Vec<u64> = counts
            .iter()
            .enumerate()
            .map(|(i, &c)| c - 10 * i as u64)
            .collect();
        assert!(
            select_paper(&cands, &inner, &PaperSelection::default())
                .unwrap()
                .ill_fitted
                .is_none()
        );
    }

    #[test]
    fn local_maxima_handles_plateaus_and_ends() {
        assert_eq!(
            local_maxima(&[3.0, 1.0, 2.0, 2.0, 2.0, 0.0, 5.0]),
            vec![0, 3, 6]
        );
        assert_eq!(local_maxima(&[1.0, 1.0]), Vec::<usize>::new());
    }

    #[test]
    fn smoothing_preserves_mass_of_interior_bump() {
        let mut v = vec![0.0; 50];
        v[25] = 1.0;
        let s = smooth(&v, 2.0);
        assert!((s.iter().sum::<f64>() - 1.0).abs() < 1e-9);
        assert!(s[25] < 1.0 && s[25] > s[27]);
    }

    #[test]
    fn all_zero_counts_is_a_clear_error() {
        let e = select_paper(&[2.0, 3.0], &[0, 0], &PaperSelection::default()).unwrap_err();
        assert!(e.to_string().contains("no pixel"));
    }
}
