//! [`natural_texture`]: a procedural grayscale layer that looks like paint
//! and can be registered anywhere: an underpainting of fractal value noise
//! with features at every scale from 2 px to half the image, under
//! translucent brush strokes of many widths and lengths that follow a
//! slowly turning flow, streaked like bristles. Nothing in it repeats (the
//! noise lattices are hashed, not tiled, and each octave is rotated
//! differently), and no area is flat (the finest octaves are everywhere and
//! show through the strokes), so phase correlation of any two overlapping
//! windows has one clear peak. The layers of
//! [`MockScene::builtin_painting`](crate::MockScene::builtin_painting) are
//! two of these; a scene file asks for one as `natural:SEED`.
//!
//! Deterministic per `(seed, width, height)`. The noise does not depend on
//! the size (a larger texture extends a smaller one), the number of strokes
//! grows with the area, and the values are scaled to `[0.15, 1]` like the
//! solver's built-in textures.

use lamina_solver::Plane;
use lamina_solver::textures::normalise;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

/// Smallest noise cell, px.
const FINEST_CELL_PX: f64 = 2.0;
/// Ratio of successive octaves' cell sizes (not 2, so no two lattices align).
const OCTAVE_RATIO: f64 = 1.93;
/// Octave amplitude grows as `cell^ROUGHNESS` (0: white, 1: natural 1/f).
const ROUGHNESS: f64 = 0.5;
/// One brush stroke per this many pixels of area.
const PX_PER_STROKE: f64 = 400.0;
/// Cell of the flow field the strokes follow, px.
const FLOW_CELL_PX: f64 = 60.0;

/// A natural-looking texture of `width × height`, values in `[0.15, 1]`:
/// an underpainting of fractal noise, then translucent strokes with
/// bristle streaks that follow a slowly turning flow, each starting from
/// the colour under it.
pub fn natural_texture(seed: u64, width: usize, height: usize) -> Plane {
    if width == 0 || height == 0 {
        return Plane::zeros(width, height);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6e61_7475_7261_6c00);
    let mut plane = normalise(fractal_noise(&mut rng, seed, width, height), 0.0, 1.0);
    let flow = [
        random_octave(&mut rng, seed, 100, FLOW_CELL_PX, 1.0),
        random_octave(&mut rng, seed, 101, 2.3 * FLOW_CELL_PX, 1.0),
    ];
    let strokes = ((width * height) as f64 / PX_PER_STROKE).ceil() as usize;
    for i in 0..strokes {
        paint_stroke(
            &mut rng,
            mix(seed ^ mix(0x5700 + i as u64)),
            &flow,
            &mut plane,
        );
    }
    normalise(plane, 0.15, 1.0)
}

/// One octave of value noise: a lattice of `cell_u × cell_v` px cells,
/// rotated and offset, with hashed values in `[-1, 1]` at its nodes.
struct Octave {
    cell_u: f64,
    cell_v: f64,
    cos: f64,
    sin: f64,
    offset: [f64; 2],
    amplitude: f64,
    salt: u64,
}

impl Octave {
    fn at(&self, x: f64, y: f64) -> f64 {
        let u = (x * self.cos + y * self.sin) / self.cell_u + self.offset[0];
        let v = (-x * self.sin + y * self.cos) / self.cell_v + self.offset[1];
        let (iu, iv) = (u.floor(), v.floor());
        let (fu, fv) = (fade(u - iu), fade(v - iv));
        let (i, j) = (iu as i64, iv as i64);
        let node = |a: i64, b: i64| lattice_value(self.salt, a, b);
        let top = node(i, j) * (1.0 - fu) + node(i + 1, j) * fu;
        let bottom = node(i, j + 1) * (1.0 - fu) + node(i + 1, j + 1) * fu;
        self.amplitude * (top * (1.0 - fv) + bottom * fv)
    }
}

/// An isotropic octave of cell `cell` px at a random angle and offset.
fn random_octave(rng: &mut ChaCha8Rng, seed: u64, index: u64, cell: f64, amplitude: f64) -> Octave {
    let angle: f64 = rng.random_range(0.0..std::f64::consts::TAU);
    Octave {
        cell_u: cell,
        cell_v: cell,
        cos: angle.cos(),
        sin: angle.sin(),
        offset: [rng.random(), rng.random()],
        amplitude,
        salt: mix(seed ^ mix(index + 1)),
    }
}

/// Sum of octaves from [`FINEST_CELL_PX`] up to half the larger side.
fn fractal_noise(rng: &mut ChaCha8Rng, seed: u64, width: usize, height: usize) -> Plane {
    let largest = 0.5 * width.max(height) as f64;
    let mut octaves = Vec::new();
    let mut cell = FINEST_CELL_PX;
    while cell <= largest.max(FINEST_CELL_PX) {
        let index = octaves.len() as u64;
        octaves.push(random_octave(rng, seed, index, cell, cell.powf(ROUGHNESS)));
        cell *= OCTAVE_RATIO;
    }
    let mut data = vec![0.0f32; width * height];
    data.par_chunks_mut(width).enumerate().for_each(|(y, row)| {
        for (x, v) in row.iter_mut().enumerate() {
            let (px, py) = (x as f64 + 0.5, y as f64 + 0.5);
            *v = octaves.iter().map(|o| o.at(px, py)).sum::<f64>() as f32;
        }
    });
    Plane::from_vec(width, height, data).expect("width × height samples")
}

/// One translucent stroke of a round brush (width 1.2–8 px, length 6–60
/// px) along the flow, its colour the paint under its start give or take,
/// streaked along its direction like bristles.
fn paint_stroke(rng: &mut ChaCha8Rng, salt: u64, flow: &[Octave; 2], plane: &mut Plane) {
    let (w, h) = (plane.width as f64, plane.height as f64);
    let radius = 0.5 * rng.random_range(1.2..8.0f64);
    let length = rng.random_range(6.0..30.0f64);
    let opacity = rng.random_range(0.35..0.9f64);
    let (mut x, mut y) = (rng.random::<f64>() * w, rng.random::<f64>() * h);
    let under = f64::from(plane.get(
        (x as usize).min(plane.width - 1),
        (y as usize).min(plane.height - 1),
    ));
    let colour = (under + rng.random_range(-0.35..0.35f64)).clamp(0.0, 1.0);
    let flow_at = |x: f64, y: f64| 2.0 * (flow[0].at(x, y) + 0.5 * flow[1].at(x, y));
    let bend = rng.random_range(-0.6..0.6f64);
    let heading0 = flow_at(x, y) + bend;
    let step = (0.5 * radius).max(0.4);
    let mut path = Vec::with_capacity((length / step) as usize + 1);
    let mut travelled = 0.0;
    while travelled <= length {
        path.push((x, y));
        let heading = flow_at(x, y) + bend;
        x += step * heading.cos();
        y += step * heading.sin();
        travelled += step;
    }
    // Bristle streaks: noise stretched along the stroke's first heading.
    let streaks = Octave {
        cell_u: rng.random_range(3.0..8.0),
        cell_v: rng.random_range(0.7..1.5),
        cos: heading0.cos(),
        sin: heading0.sin(),
        offset: [rng.random(), rng.random()],
        amplitude: rng.random_range(0.05..0.2),
        salt,
    };
    // Coverage of the brush, the largest over the path's stamps, on the
    // path's bounding box; then one composite, so overlapping stamps do not
    // build up.
    let reach = radius + 1.0;
    let (x0, x1) = bounds(path.iter().map(|p| p.0), reach, plane.width);
    let (y0, y1) = bounds(path.iter().map(|p| p.1), reach, plane.height);
    if x0 >= x1 || y0 >= y1 {
        return;
    }
    let bw = x1 - x0;
    let mut coverage = vec![0.0f64; bw * (y1 - y0)];
    for &(px, py) in &path {
        let (sx0, sx1) = bounds(std::iter::once(px), reach, plane.width);
        let (sy0, sy1) = bounds(std::iter::once(py), reach, plane.height);
        for yy in sy0..sy1 {
            for xx in sx0..sx1 {
                let d = ((xx as f64 + 0.5 - px).powi(2) + (yy as f64 + 0.5 - py).powi(2)).sqrt();
                let c = (radius + 0.5 - d).clamp(0.0, 1.0);
                let cell = &mut coverage[(yy - y0) * bw + (xx - x0)];
                *cell = cell.max(c);
            }
        }
    }
    for yy in y0..y1 {
        for xx in x0..x1 {
            let a = opacity * coverage[(yy - y0) * bw + (xx - x0)];
            if a > 0.0 {
                let paint = colour + streaks.at(xx as f64 + 0.5, yy as f64 + 0.5);
                let v = plane.get_mut(xx, yy);
                *v = (f64::from(*v) * (1.0 - a) + paint * a) as f32;
            }
        }
    }
}

/// The pixel range `[lo, hi)` covering `values ± reach`, within `0..n`.
fn bounds(values: impl Iterator<Item = f64>, reach: f64, n: usize) -> (usize, usize) {
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
        (lo.min(v), hi.max(v))
    });
    let lo = (lo - reach).floor().clamp(0.0, n as f64) as usize;
    let hi = (hi + reach).ceil().clamp(0.0, n as f64) as usize;
    (lo, hi)
}

/// Quintic fade: C² continuous, so the noise has no creases at cell edges.
fn fade(t: f64) -> f64 {
    t * t * t * (t * (t * 6.0 - 15.0) + 10.0)
}

/// The value in `[-1, 1]` at lattice node `(i, j)` of the octave `salt`.
fn lattice_value(salt: u64, i: i64, j: i64) -> f64 {
    let z = mix(salt ^ mix((i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ mix(j as u64)));
    (z >> 11) as f64 / (1u64 << 52) as f64 - 1.0
}

/// SplitMix64's finaliser: a cheap, well-mixed 64-bit hash.
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn natural_textures_are_deterministic_in_range_and_distinct() {
        let a = natural_texture(1, 60, 40);
        assert_eq!(a, natural_texture(1, 60, 40));
        assert!(a.min() >= 0.15 - 1e-6 && a.max() <= 1.0 + 1e-6);
        assert!((a.min() - 0.15).abs() < 1e-6 && (a.max() - 1.0).abs() < 1e-6);
        let b = natural_texture(2, 60, 40);
        let r = lamina_solver::metrics::zncc(&a, &b);
        assert!(r.abs() < 0.4, "two seeds are unrelated, zncc {r}");
        assert_eq!(natural_texture(3, 0, 5).len(), 0);
    }

    #[test]
    fn no_block_of_a_natural_texture_is_flat() {
        let t = natural_texture(7, 96, 64);
        for by in 0..8 {
            for bx in 0..12 {
                let block = t.crop(bx * 8, by * 8, 8, 8);
                let mean = block.mean();
                let var = block
                    .data
                    .iter()
                    .map(|&v| (f64::from(v) - mean).powi(2))
                    .sum::<f64>()
                    / 64.0;
                assert!(var.sqrt() > 0.01, "block ({bx}, {by}) std {}", var.sqrt());
            }
        }
    }
}
