//! Procedural grayscale textures for simulated scenes (paper §5.1 uses 15 slice
//! textures, paired at random into two-layer scenes). Deterministic per id.
//!
//! Eight families (blobs, stripes, rings, rectangles, cells, value noise,
//! strokes, dots), each with its own parameters per id; values lie in [0.15, 1].

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::plane::Plane;

/// Number of distinct built-in textures (the paper uses 15).
pub const TEXTURE_COUNT: usize = 15;

/// Names of the families, by `id % 8`.
pub const FAMILIES: [&str; 8] = [
    "blobs",
    "stripes",
    "rings",
    "rectangles",
    "cells",
    "noise",
    "strokes",
    "dots",
];

/// Built-in texture `id` (any `usize`; ids repeat families with new parameters).
pub fn texture(id: usize, width: usize, height: usize) -> Plane {
    let mut rng =
        ChaCha8Rng::seed_from_u64(0x1a_3a_u64 ^ (id as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
    let (w, h) = (width as f64, height as f64);
    let scale = w.min(h);
    let raw = match id % 8 {
        0 => {
            let blobs: Vec<(f64, f64, f64, f64)> = (0..(8 + rng.random_range(0..16)))
                .map(|_| {
                    (
                        rng.random::<f64>() * w,
                        rng.random::<f64>() * h,
                        scale * rng.random_range(0.02..0.12),
                        rng.random_range(-1.0..1.0),
                    )
                })
                .collect();
            Plane::from_fn(width, height, |x, y| {
                blobs
                    .iter()
                    .map(|&(cx, cy, s, a)| {
                        a * (-((x as f64 - cx).powi(2) + (y as f64 - cy).powi(2)) / (2.0 * s * s))
                            .exp()
                    })
                    .sum::<f64>() as f32
            })
        }
        1 => {
            let angle: f64 = rng.random_range(0.0..std::f64::consts::PI);
            let period = scale * rng.random_range(0.05..0.2);
            let (c, s) = (angle.cos(), angle.sin());
            Plane::from_fn(width, height, |x, y| {
                let u = x as f64 * c + y as f64 * s;
                let v = -(x as f64) * s + y as f64 * c;
                ((u / period * std::f64::consts::TAU + 0.3 * (v / (3.0 * period)).sin()).sin())
                    as f32
            })
        }
        2 => {
            let (cx, cy) = (
                rng.random_range(0.2..0.8) * w,
                rng.random_range(0.2..0.8) * h,
            );
            let period = scale * rng.random_range(0.06..0.18);
            Plane::from_fn(width, height, |x, y| {
                let r = ((x as f64 - cx).powi(2) + (y as f64 - cy).powi(2)).sqrt();
                (r / period * std::f64::consts::TAU).cos() as f32
            })
        }
        3 => {
            let rects: Vec<[f64; 5]> = (0..(6 + rng.random_range(0..10)))
                .map(|_| {
                    let (x0, y0) = (rng.random::<f64>() * w, rng.random::<f64>() * h);
                    let (rw, rh) = (
                        scale * rng.random_range(0.08..0.4),
                        scale * rng.random_range(0.08..0.4),
                    );
                    [x0, y0, x0 + rw, y0 + rh, rng.random_range(0.3..1.0)]
                })
                .collect();
            Plane::from_fn(width, height, |x, y| {
                let (xf, yf) = (x as f64, y as f64);
                rects
                    .iter()
                    .filter(|r| xf >= r[0] && xf < r[2] && yf >= r[1] && yf < r[3])
                    .map(|r| r[4])
                    .fold(0.0, |a: f64, b| a.max(b)) as f32
            })
        }
        4 => {
            let seeds: Vec<(f64, f64, f64)> = (0..(10 + rng.random_range(0..20)))
                .map(|_| {
                    (
                        rng.random::<f64>() * w,
                        rng.random::<f64>() * h,
                        rng.random::<f64>(),
                    )
                })
                .collect();
            Plane::from_fn(width, height, |x, y| {
                seeds
                    .iter()
                    .min_by(|a, b| {
                        let da = (x as f64 - a.0).powi(2) + (y as f64 - a.1).powi(2);
                        let db = (x as f64 - b.0).powi(2) + (y as f64 - b.1).powi(2);
                        da.total_cmp(&db)
                    })
                    .map(|s| s.2)
                    .unwrap_or(0.0) as f32
            })
        }
        5 => {
            // Multi-octave value noise on lattices of decreasing cell size.
            let octaves: Vec<(f64, Vec<f64>, usize)> = [0.25, 0.12, 0.06]
                .iter()
                .map(|&f| {
                    let cell = (scale * f).max(2.0);
                    let n = (w.max(h) / cell) as usize + 2;
                    ((cell), (0..n * n).map(|_| rng.random::<f64>()).collect(), n)
                })
                .collect();
            Plane::from_fn(width, height, |x, y| {
                let mut v = 0.0;
                let mut amp = 1.0;
                for (cell, lattice, n) in &octaves {
                    let (fx, fy) = (x as f64 / cell, y as f64 / cell);
                    let (ix, iy) = (fx.floor() as usize, fy.floor() as usize);
                    let (tx, ty) = (fx - ix as f64, fy - iy as f64);
                    let (sx, sy) = (tx * tx * (3.0 - 2.0 * tx), ty * ty * (3.0 - 2.0 * ty));
                    let at = |i: usize, j: usize| lattice[(j.min(n - 1)) * n + i.min(n - 1)];
                    let top = at(ix, iy) * (1.0 - sx) + at(ix + 1, iy) * sx;
                    let bottom = at(ix, iy + 1) * (1.0 - sx) + at(ix + 1, iy + 1) * sx;
                    v += amp * (top * (1.0 - sy) + bottom * sy);
                    amp *= 0.5;
                }
                v as f32
            })
        }
        6 => {
            let strokes: Vec<[f64; 5]> = (0..(5 + rng.random_range(0..8)))
                .map(|_| {
                    [
                        rng.random::<f64>() * w,
                        rng.random::<f64>() * h,
                        rng.random::<f64>() * w,
                        rng.random::<f64>() * h,
                        scale * rng.random_range(0.01..0.04),
                    ]
                })
                .collect();
            Plane::from_fn(width, height, |x, y| {
                let (px, py) = (x as f64, y as f64);
                strokes
                    .iter()
                    .map(|s| {
                        let (dx, dy) = (s[2] - s[0], s[3] - s[1]);
                        let len2 = (dx * dx + dy * dy).max(1e-9);
                        let t = (((px - s[0]) * dx + (py - s[1]) * dy) / len2).clamp(0.0, 1.0);
                        let d =
                            ((px - s[0] - t * dx).powi(2) + (py - s[1] - t * dy).powi(2)).sqrt();
                        (1.0 - (d / s[4]).powi(2)).max(0.0)
                    })
                    .fold(0.0, f64::max) as f32
            })
        }
        _ => {
            let spacing = scale * rng.random_range(0.08..0.16);
            let radius = spacing * rng.random_range(0.2..0.4);
            let jitter: Vec<(f64, f64)> = (0..4096)
                .map(|_| (rng.random_range(-0.2..0.2), rng.random_range(-0.2..0.2)))
                .collect();
            Plane::from_fn(width, height, |x, y| {
                let (gx, gy) = (x as f64 / spacing, y as f64 / spacing);
                let (ix, iy) = (gx.round(), gy.round());
                let j =
                    jitter[((ix as i64).rem_euclid(64) * 64 + (iy as i64).rem_euclid(64)) as usize];
                let d = (((gx - ix - j.0).powi(2) + (gy - iy - j.1).powi(2)).sqrt()) * spacing;
                if d < radius { 1.0 } else { 0.0 }
            })
        }
    };
    normalise(raw, 0.15, 1.0)
}

/// Affinely map a plane's range onto `[lo, hi]` (a constant plane becomes `hi`).
pub fn normalise(mut p: Plane, lo: f32, hi: f32) -> Plane {
    let (mn, mx) = (p.min(), p.max());
    if !(mx > mn) {
        p.data.iter_mut().for_each(|v| *v = hi);
        return p;
    }
    let k = (hi - lo) / (mx - mn);
    p.data.iter_mut().for_each(|v| *v = lo + (*v - mn) * k);
    p
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::zncc;

    #[test]
    fn textures_are_deterministic_in_range_and_distinct() {
        let all: Vec<Plane> = (0..TEXTURE_COUNT).map(|i| texture(i, 64, 48)).collect();
        assert_eq!(all[3], texture(3, 64, 48));
        for t in &all {
            assert!(t.min() >= 0.15 - 1e-6 && t.max() <= 1.0 + 1e-6);
            assert!(t.max() - t.min() > 0.5);
        }
        for i in 0..TEXTURE_COUNT {
            for j in (i + 1)..TEXTURE_COUNT {
                assert!(
                    zncc(&all[i], &all[j]).abs() < 0.9,
                    "textures {i} and {j} too alike"
                );
            }
        }
    }
}
