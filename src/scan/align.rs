//! Whether two views of the painting line up: the translation between two
//! equally sized images by normalised cross-correlation (ZNCC) over every
//! whole-pixel shift within a reach, refined to a fraction of a pixel by a
//! parabola through the best shift and its neighbours. A resumed scan uses
//! it to check that the stage returned where it left off
//! (`crate::sequencer` scan runner, `[scan] return_check`).
//!
//! Written here rather than taken from the mosaic crate's phase
//! correlation: that one whitens the spectrum, which finds large shifts in
//! narrow overlaps well but lets camera noise dominate on two blurry views
//! of the same field (a 4-px move read as 4.5 px, no move as 1.1 px); the
//! direct correlation of a small reach is exact on those and cheap (a
//! 1024 × 768 frame at a reach of 8 px is about 0.2 G multiply-adds).

/// How `b` lies against `a`: `b(u) ≈ a(u + shift)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Alignment {
    /// `[x, y]` px.
    pub shift_px: [f64; 2],
    /// The ZNCC at the best whole-pixel shift (1: identical up to
    /// brightness and contrast).
    pub zncc: f64,
}

/// The ZNCC of `a(u + d)` and `b(u)` over the pixels where both exist.
fn zncc_at(a: &[f64], b: &[f64], width: usize, height: usize, d: [i64; 2]) -> Option<f64> {
    let (w, h) = (width as i64, height as i64);
    let (x0, x1) = ((-d[0]).max(0), (w - d[0]).min(w));
    let (y0, y1) = ((-d[1]).max(0), (h - d[1]).min(h));
    if x1 - x0 < 4 || y1 - y0 < 4 {
        return None;
    }
    let n = ((x1 - x0) * (y1 - y0)) as f64;
    let (mut sa, mut sb, mut saa, mut sbb, mut sab) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for y in y0..y1 {
        let rb = y * w;
        let ra = (y + d[1]) * w + d[0];
        for x in x0..x1 {
            let (va, vb) = (a[(ra + x) as usize], b[(rb + x) as usize]);
            sa += va;
            sb += vb;
            saa += va * va;
            sbb += vb * vb;
            sab += va * vb;
        }
    }
    let cov = sab - sa * sb / n;
    let var = (saa - sa * sa / n) * (sbb - sb * sb / n);
    (var > 0.0).then(|| cov / var.sqrt())
}

/// The best shift of `b` against `a` (both `width` × `height`, row-major)
/// within `reach` px on each axis; `None` when the images differ in size,
/// are flat, or the reach leaves less than 4 × 4 px in common.
pub fn align(a: &[f64], b: &[f64], width: usize, height: usize, reach: u32) -> Option<Alignment> {
    if a.len() != width * height || b.len() != width * height {
        return None;
    }
    let r = i64::from(reach);
    let side = (2 * r + 1) as usize;
    let mut scores = vec![f64::NEG_INFINITY; side * side];
    let mut best: Option<([i64; 2], f64)> = None;
    for dy in -r..=r {
        for dx in -r..=r {
            if let Some(z) = zncc_at(a, b, width, height, [dx, dy]) {
                scores[((dy + r) as usize) * side + (dx + r) as usize] = z;
                if best.is_none_or(|(_, s)| z > s) {
                    best = Some(([dx, dy], z));
                }
            }
        }
    }
    let ([bx, by], peak) = best?;
    let score = |dx: i64, dy: i64| {
        if dx.abs() > r || dy.abs() > r {
            return None;
        }
        let s = scores[((dy + r) as usize) * side + (dx + r) as usize];
        s.is_finite().then_some(s)
    };
    // A parabola through the best and its two neighbours on each axis.
    let refine = |left: Option<f64>, right: Option<f64>| match (left, right) {
        (Some(l), Some(rt)) => {
            let curvature = l - 2.0 * peak + rt;
            if curvature < 0.0 {
                (0.5 * (l - rt) / curvature).clamp(-0.5, 0.5)
            } else {
                0.0
            }
        }
        _ => 0.0,
    };
    let fx = refine(score(bx - 1, by), score(bx + 1, by));
    let fy = refine(score(bx, by - 1), score(bx, by + 1));
    Some(Alignment {
        shift_px: [bx as f64 + fx, by as f64 + fy],
        zncc: peak,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A smooth texture with features at several scales, sampled at
    /// `(x + ox, y + oy)` (fractional offsets interpolate exactly).
    fn texture(w: usize, h: usize, ox: f64, oy: f64) -> Vec<f64> {
        let mut v = Vec::with_capacity(w * h);
        for y in 0..h {
            for x in 0..w {
                let (x, y) = (x as f64 + ox, y as f64 + oy);
                v.push(
                    (x * 0.31).sin() * (y * 0.23).cos()
                        + 0.5 * (x * 0.11 + y * 0.07).sin()
                        + 0.3 * ((x - y) * 0.53).cos(),
                );
            }
        }
        v
    }

    #[test]
    fn finds_whole_and_fractional_shifts_and_none_where_there_is_none() {
        let (w, h) = (48, 40);
        let a = texture(w, h, 0.0, 0.0);
        for (ox, oy) in [(0.0, 0.0), (4.0, 0.0), (-3.0, 2.0), (1.3, -0.6)] {
            let b = texture(w, h, ox, oy);
            let found = align(&a, &b, w, h, 8).unwrap();
            assert!(
                (found.shift_px[0] - ox).abs() < 0.15 && (found.shift_px[1] - oy).abs() < 0.15,
                "{ox}, {oy}: {found:?}"
            );
            assert!(found.zncc > 0.99, "{found:?}");
        }
        // Brightness and contrast do not matter.
        let b: Vec<f64> = texture(w, h, 2.0, 1.0)
            .iter()
            .map(|v| 3.0 * v + 7.0)
            .collect();
        let found = align(&a, &b, w, h, 8).unwrap();
        assert!((found.shift_px[0] - 2.0).abs() < 0.15 && (found.shift_px[1] - 1.0).abs() < 0.15);
        // A flat image, or images of other sizes, have no alignment.
        assert_eq!(align(&a, &vec![1.0; w * h], w, h, 8), None);
        assert_eq!(align(&a, &a[..w * (h - 1)], w, h, 8), None);
        // An unrelated view correlates poorly at its best.
        let other: Vec<f64> = (0..w * h)
            .map(|i| ((i * 7919 % 104729) as f64 * 0.37).sin())
            .collect();
        assert!(align(&a, &other, w, h, 4).unwrap().zncc < 0.5);
    }
}
