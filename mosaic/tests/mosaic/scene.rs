//! A synthetic natural-looking scene and a scan of it: random-phase noise
//! with a 1/f^1.7 amplitude spectrum (the statistics of natural images and
//! of painted surfaces: Field 1987) plus a few elongated "brush strokes",
//! cut into a grid of overlapping tiles at known true positions, with the
//! stage's reported positions off by a few pixels and a little sensor
//! noise on each tile.

use lamina_mosaic::{Image, InMemoryTiles, TileGeometry, TileLayout};
use rustfft::FftPlanner;
use rustfft::num_complex::Complex;

/// A deterministic generator (splitmix64), so every run sees the same scan.
#[derive(Debug)]
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Approximately standard normal (sum of 12 uniforms).
    pub fn normal(&mut self) -> f64 {
        (0..12).map(|_| self.uniform()).sum::<f64>() - 6.0
    }
}

/// A `size` x `size` scene, values around 0.5 with a standard deviation of
/// about 0.15.
#[derive(Debug)]
pub struct Scene {
    pub size: usize,
    pub pixels: Vec<f64>,
}

impl Scene {
    pub fn new(size: usize, seed: u64) -> Self {
        let mut rng = Rng::new(seed);
        let n = size.next_power_of_two();
        let mut spectrum = vec![Complex::new(0.0, 0.0); n * n];
        for ky in 0..n {
            for kx in 0..n {
                let fx = if kx <= n / 2 {
                    kx as f64
                } else {
                    kx as f64 - n as f64
                };
                let fy = if ky <= n / 2 {
                    ky as f64
                } else {
                    ky as f64 - n as f64
                };
                let f = fx.hypot(fy);
                if f == 0.0 {
                    continue;
                }
                let amplitude = f.powf(-1.7);
                let phase = rng.uniform() * std::f64::consts::TAU;
                spectrum[ky * n + kx] = Complex::from_polar(amplitude, phase);
            }
        }
        let mut planner = FftPlanner::<f64>::new();
        let fft = planner.plan_fft_inverse(n);
        fft.process(&mut spectrum);
        let mut columns = vec![Complex::new(0.0, 0.0); n * n];
        for y in 0..n {
            for x in 0..n {
                columns[x * n + y] = spectrum[y * n + x];
            }
        }
        fft.process(&mut columns);
        let mut pixels: Vec<f64> = (0..size * size)
            .map(|i| columns[(i % size) * n + i / size].re)
            .collect();
        let n_px = pixels.len() as f64;
        let mean = pixels.iter().sum::<f64>() / n_px;
        let std = (pixels.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n_px).sqrt();
        for p in &mut pixels {
            *p = 0.5 + 0.15 * (*p - mean) / std;
        }
        // Brush strokes: elongated Gaussian ridges of random orientation.
        for _ in 0..25 {
            let (cx, cy) = (rng.uniform() * size as f64, rng.uniform() * size as f64);
            let angle = rng.uniform() * std::f64::consts::PI;
            let (length, width) = (20.0 + 60.0 * rng.uniform(), 1.5 + 3.0 * rng.uniform());
            let strength = (rng.uniform() - 0.5) * 0.6;
            let (c, s) = (angle.cos(), angle.sin());
            for (i, p) in pixels.iter_mut().enumerate() {
                let (dx, dy) = ((i % size) as f64 - cx, (i / size) as f64 - cy);
                let (along, across) = (dx * c + dy * s, -dx * s + dy * c);
                *p += strength * (-(along / length).powi(2) - (across / width).powi(2)).exp();
            }
        }
        Self { size, pixels }
    }

    pub fn get(&self, x: usize, y: usize) -> f64 {
        self.pixels[y * self.size + x]
    }

    /// Bilinear interpolation at a real position inside the scene.
    pub fn sample(&self, x: f64, y: f64) -> Option<f64> {
        if x < 0.0 || y < 0.0 || x > (self.size - 1) as f64 || y > (self.size - 1) as f64 {
            return None;
        }
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(self.size - 1), (y0 + 1).min(self.size - 1));
        let (a, b) = (x - x0 as f64, y - y0 as f64);
        Some(
            (1.0 - b) * ((1.0 - a) * self.get(x0, y0) + a * self.get(x1, y0))
                + b * ((1.0 - a) * self.get(x0, y1) + a * self.get(x1, y1)),
        )
    }
}

/// A scan of a [`Scene`]: tiles, their true positions and the layout the
/// stage reports.
#[derive(Debug)]
pub struct Scan {
    pub scene: Scene,
    pub layout: TileLayout,
    pub tiles: InMemoryTiles,
    pub images: Vec<Image>,
    /// True position (scene pixels) of each tile's pixel (0, 0).
    pub truth: Vec<[i64; 2]>,
    pub columns: usize,
    pub rows: usize,
}

pub const PIXEL_SIZE_MM: f64 = 0.025;

/// `columns` x `rows` tiles of `tile` px, `step` px apart (plus up to ±2 px
/// of true irregularity), the stage reporting each position off by up to
/// ±`stage_error_px`.
pub fn scan(
    columns: usize,
    rows: usize,
    tile: u32,
    step: u32,
    stage_error_px: f64,
    seed: u64,
) -> Scan {
    let margin = 8i64;
    let size =
        (2 * margin as usize + (columns - 1).max(rows - 1) * step as usize + tile as usize + 4)
            .next_multiple_of(16);
    let scene = Scene::new(size, seed);
    let mut rng = Rng::new(seed ^ 0x5EED);
    let mut truth = Vec::new();
    let mut geometry = Vec::new();
    let mut images = Vec::new();
    for r in 0..rows {
        for c in 0..columns {
            let jitter = |rng: &mut Rng| (rng.next_u64() % 5) as i64 - 2;
            let t = [
                margin + (c as u32 * step) as i64 + jitter(&mut rng),
                margin + (r as u32 * step) as i64 + jitter(&mut rng),
            ];
            let err = [
                (rng.uniform() * 2.0 - 1.0) * stage_error_px,
                (rng.uniform() * 2.0 - 1.0) * stage_error_px,
            ];
            geometry.push(TileGeometry {
                width: tile,
                height: tile,
                stage_x_mm: (t[0] as f64 + err[0]) * PIXEL_SIZE_MM,
                stage_y_mm: (t[1] as f64 + err[1]) * PIXEL_SIZE_MM,
            });
            let mut pixels = Vec::with_capacity((tile * tile) as usize);
            for y in 0..tile as i64 {
                for x in 0..tile as i64 {
                    let v = scene.get((t[0] + x) as usize, (t[1] + y) as usize);
                    pixels.push((v + 0.004 * rng.normal()) as f32);
                }
            }
            images.push(Image::new(tile, tile, pixels).unwrap());
            truth.push(t);
        }
    }
    Scan {
        scene,
        layout: TileLayout::new(geometry, PIXEL_SIZE_MM).unwrap(),
        tiles: InMemoryTiles::new(images.clone()),
        images,
        truth,
        columns,
        rows,
    }
}

/// Zero-mean normalised cross-correlation of two equally long series.
pub fn zncc(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len() as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let mut cov = 0.0;
    let mut va = 0.0;
    let mut vb = 0.0;
    for (x, y) in a.iter().zip(b) {
        cov += (x - ma) * (y - mb);
        va += (x - ma).powi(2);
        vb += (y - mb).powi(2);
    }
    cov / (va * vb).sqrt()
}
