//! Quality metrics of recovered slices against ground truth (paper §5.1): the
//! zero-mean normalised cross-correlation (ZNCC) in [−1, 1].

use crate::plane::Plane;

/// `ZNCC(a, b) = Σ (a−ā)(b−b̄) / √(Σ (a−ā)² Σ (b−b̄)²)`; 0 when either is constant.
pub fn zncc(a: &Plane, b: &Plane) -> f64 {
    assert!(a.same_size(b), "zncc of planes of different sizes");
    zncc_slices(&a.data, &b.data)
}

/// Crosstalk of another layer into a slice (issue 19): how far the slice's
/// ZNCC with the other layer's truth departs from what the slice's own truth
/// shares with it, `|ZNCC(slice, other) − ZNCC(own, other)|`. 0 for a perfect
/// slice even when the two truths correlate (two procedural textures of
/// Table 1 do at −0.43); a slice that carries the other layer's structure
/// scores up to 1.
pub fn crosstalk(slice: &Plane, own_truth: &Plane, other_truth: &Plane) -> f64 {
    (zncc(slice, other_truth) - zncc(own_truth, other_truth)).abs()
}

/// ZNCC of two equally long sample slices.
pub fn zncc_slices(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len());
    if a.is_empty() {
        return 0.0;
    }
    let n = a.len() as f64;
    let ma = a.iter().map(|&v| v as f64).sum::<f64>() / n;
    let mb = b.iter().map(|&v| v as f64).sum::<f64>() / n;
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (&x, &y) in a.iter().zip(b) {
        let (da, db) = (x as f64 - ma, y as f64 - mb);
        sab += da * db;
        saa += da * da;
        sbb += db * db;
    }
    if saa <= 0.0 || sbb <= 0.0 {
        return 0.0;
    }
    sab / (saa * sbb).sqrt()
}

/// ZNCC over the central region, `margin` px in from every edge (edges carry
/// the mirror-padding assumption of the model).
pub fn zncc_interior(a: &Plane, b: &Plane, margin: usize) -> f64 {
    assert!(a.same_size(b));
    if a.width <= 2 * margin || a.height <= 2 * margin {
        return zncc(a, b);
    }
    let (w, h) = (a.width - 2 * margin, a.height - 2 * margin);
    zncc(&a.crop(margin, margin, w, h), &b.crop(margin, margin, w, h))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crosstalk_discounts_what_the_truths_share() {
        // Two correlated truths (ZNCC 11/√130 ≈ 0.965, as above).
        let own = Plane::from_vec(2, 2, vec![1.0, 2.0, 3.0, 4.0]).unwrap();
        let other = Plane::from_vec(2, 2, vec![2.0, 4.0, 5.0, 9.0]).unwrap();
        // A perfect slice has none, however much the truths correlate.
        assert!(crosstalk(&own, &own, &other).abs() < 1e-12);
        // A slice of the other layer instead: 1 − 0.965.
        let swapped = crosstalk(&other, &own, &other);
        assert!((swapped - (1.0 - 11.0 / 130f64.sqrt())).abs() < 1e-12);
        // Uncorrelated truths: the slice's own ZNCC with the other layer.
        let a = Plane::from_vec(2, 2, vec![1.0, -1.0, 1.0, -1.0]).unwrap();
        let b = Plane::from_vec(2, 2, vec![1.0, 1.0, -1.0, -1.0]).unwrap();
        let mixed = Plane::from_vec(2, 2, vec![2.0, 0.0, 0.0, -2.0]).unwrap();
        assert!((zncc(&a, &b)).abs() < 1e-12);
        let expected = zncc(&mixed, &b);
        assert!((expected - 0.5f64.sqrt()).abs() < 1e-12);
        assert!((crosstalk(&mixed, &a, &b) - expected).abs() < 1e-12);
    }

    #[test]
    fn zncc_by_hand() {
        // a = [1,2,3,4], b = [2,4,5,9]: means 2.5 and 5; deviations [-1.5,-.5,.5,1.5] and
        // [-3,-1,0,4]; Σab = 4.5+0.5+0+6 = 11; Σa² = 5; Σb² = 26; ZNCC = 11/√130.
        let a = Plane::from_vec(2, 2, vec![1.0, 2.0, 3.0, 4.0]).unwrap();
        let b = Plane::from_vec(2, 2, vec![2.0, 4.0, 5.0, 9.0]).unwrap();
        assert!((zncc(&a, &b) - 11.0 / 130f64.sqrt()).abs() < 1e-12);
    }

    #[test]
    fn zncc_is_invariant_to_gain_and_offset_and_flips_sign() {
        let a = Plane::from_fn(8, 8, |x, y| ((x * 3 + y * 5) % 7) as f32);
        let mut b = a.clone();
        b.data.iter_mut().for_each(|v| *v = 3.0 * *v + 10.0);
        assert!((zncc(&a, &b) - 1.0).abs() < 1e-9);
        b.scale(-1.0);
        assert!((zncc(&a, &b) + 1.0).abs() < 1e-9);
        assert_eq!(zncc(&a, &Plane::filled(8, 8, 2.0)), 0.0);
    }
}
