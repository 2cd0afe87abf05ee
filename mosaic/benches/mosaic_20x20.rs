//! A scan-sized stitch, measured once: a 20 x 20 grid of 512² tiles (10 %
//! overlap, stage positions off by up to ±3 px) rendered on the fly, one
//! tile per request, from a procedural scene, registered and written as a pyramidal OME-TIFF with
//! its preview into a temporary directory. Prints the elapsed time of each
//! step and the process's peak resident memory (`VmHWM`).
//!
//! ```text
//! cargo bench -p lamina-mosaic --bench mosaic_20x20
//! LAMINA_MOSAIC_BENCH_GRID=8 cargo bench -p lamina-mosaic --bench mosaic_20x20
//! LAMINA_MOSAIC_BENCH_DEFLATE=balanced cargo bench -p lamina-mosaic --bench mosaic_20x20
//! ```
//!
//! The target is a peak RSS below 1 GB: no tile set and no mosaic level is
//! ever held whole.

use std::time::Instant;

use std::sync::atomic::{AtomicU64, Ordering};

use lamina_mosaic::{
    Deflate, Image, MosaicOutputs, RegistrationParams, TileFn, TileGeometry, TileLayout,
    TileSourceError, WriteOptions, register, write_mosaic,
};
use rayon::prelude::*;

const PIXEL_SIZE_MM: f64 = 0.02;

fn env_or(name: &str, default: u32) -> u32 {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// Peak resident set size of this process, in MiB, from /proc/self/status.
fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn lattice(x: i64, y: i64, octave: u64) -> f32 {
    let h = splitmix(
        (x as u64).wrapping_mul(0x1F1F_1F1F)
            ^ (y as u64).wrapping_mul(0x7FFF_0001)
            ^ (octave << 56),
    );
    (h >> 40) as f32 / (1u64 << 24) as f32 - 0.5
}

/// Multi-octave value noise (a painting-like 1/f texture) at pixel (x, y).
fn value_noise(x: i64, y: i64, seed: u64) -> f32 {
    let mut value = 0.0;
    for (octave, scale) in [128i64, 48, 16, 6].into_iter().enumerate() {
        let (gx, gy) = (x.div_euclid(scale), y.div_euclid(scale));
        let fx = x.rem_euclid(scale) as f32 / scale as f32;
        let fy = y.rem_euclid(scale) as f32 / scale as f32;
        let (sx, sy) = (fx * fx * (3.0 - 2.0 * fx), fy * fy * (3.0 - 2.0 * fy));
        let o = octave as u64 + 8 * seed;
        let top = lattice(gx, gy, o) * (1.0 - sx) + lattice(gx + 1, gy, o) * sx;
        let bottom = lattice(gx, gy + 1, o) * (1.0 - sx) + lattice(gx + 1, gy + 1, o) * sx;
        value += (top * (1.0 - sy) + bottom * sy) * (scale as f32).powf(0.7);
    }
    value
}

/// The scene: the sum of two value-noise textures with coprime periods
/// (1021 and 1543 px), so it does not repeat within the mosaic while each
/// tile renders from 14 MB of tables at the speed of two memory reads per
/// pixel (the bench measures stitching, not the renderer).
struct Scene {
    periods: [usize; 2],
    tables: [Vec<f32>; 2],
}

impl Scene {
    fn new() -> Self {
        let periods = [1021usize, 1543];
        let tables = periods.map(|p| {
            let mut t = vec![0f32; p * p];
            t.par_chunks_mut(p).enumerate().for_each(|(y, row)| {
                for (x, v) in row.iter_mut().enumerate() {
                    *v = value_noise(x as i64, y as i64, p as u64);
                }
            });
            t
        });
        Self { periods, tables }
    }

    fn at(&self, x: i64, y: i64) -> f32 {
        let mut v = 0.0;
        for (p, t) in self.periods.iter().zip(&self.tables) {
            let (px, py) = (
                x.rem_euclid(*p as i64) as usize,
                y.rem_euclid(*p as i64) as usize,
            );
            v += t[py * p + px];
        }
        v
    }
}

fn main() {
    let grid = env_or("LAMINA_MOSAIC_BENCH_GRID", 20);
    let tile = env_or("LAMINA_MOSAIC_BENCH_TILE", 512);
    let step = tile - tile / 10;
    let n = (grid * grid) as usize;
    // True positions: a grid with a few pixels of irregularity; the stage
    // reports them off by up to ±3 px.
    let truth: Vec<[i64; 2]> = (0..n)
        .map(|i| {
            let (c, r) = ((i as u32 % grid) as i64, (i as u32 / grid) as i64);
            let h = splitmix(i as u64);
            [
                c * i64::from(step) + (h % 5) as i64 - 2,
                r * i64::from(step) + ((h >> 8) % 5) as i64 - 2,
            ]
        })
        .collect();
    let tiles: Vec<TileGeometry> = truth
        .iter()
        .enumerate()
        .map(|(i, t)| {
            let h = splitmix(i as u64 ^ 0xABCD);
            let err = |k: u32| ((h >> k) % 601) as f64 / 100.0 - 3.0;
            TileGeometry {
                width: tile,
                height: tile,
                stage_x_mm: (t[0] as f64 + err(0)) * PIXEL_SIZE_MM,
                stage_y_mm: (t[1] as f64 + err(16)) * PIXEL_SIZE_MM,
            }
        })
        .collect();
    let layout = TileLayout::new(tiles, PIXEL_SIZE_MM).expect("layout");
    let scene = Scene::new();
    // Time spent rendering tiles, to tell it apart from stitching.
    let render_ns = AtomicU64::new(0);
    let source = TileFn(|i: usize| -> Result<Image, TileSourceError> {
        let rendering = Instant::now();
        let [x0, y0] = truth[i];
        let mut pixels = vec![0f32; (tile * tile) as usize];
        pixels
            .par_chunks_mut(tile as usize)
            .enumerate()
            .for_each(|(y, row)| {
                for (x, v) in row.iter_mut().enumerate() {
                    *v = scene.at(x0 + x as i64, y0 + y as i64);
                }
            });
        render_ns.fetch_add(rendering.elapsed().as_nanos() as u64, Ordering::Relaxed);
        Ok(Image::new(tile, tile, pixels)?)
    });
    let rendered = |since: u64| (render_ns.load(Ordering::Relaxed) - since) as f64 * 1e-9;
    let deflate = match std::env::var("LAMINA_MOSAIC_BENCH_DEFLATE").as_deref() {
        Ok("balanced") => Deflate::Balanced,
        Ok("best") => Deflate::Best,
        _ => Deflate::Fast,
    };

    let dir = tempfile::tempdir().expect("temporary directory");
    println!(
        "mosaic_20x20: {grid} x {grid} tiles of {tile}² px ({} MiB of f32 pixels in all), {} threads",
        (n as u64 * u64::from(tile * tile) * 4) >> 20,
        rayon::current_num_threads()
    );
    let start = Instant::now();
    let registration =
        register(&layout, &source, &RegistrationParams::default()).expect("register");
    let registered = start.elapsed();
    let report = &registration.report;
    let positions = registration.placement.positions_px();
    let anchor = report.anchor;
    let worst_error = (0..n)
        .map(|i| {
            let dx =
                (positions[i][0] - positions[anchor][0]) - (truth[i][0] - truth[anchor][0]) as f64;
            let dy =
                (positions[i][1] - positions[anchor][1]) - (truth[i][1] - truth[anchor][1]) as f64;
            dx.hypot(dy)
        })
        .fold(0.0f64, f64::max);
    println!(
        "register: {:.2} s ({:.2} s of it rendering tiles), {} overlaps accepted, {} rejected, RMS residual {:.3} px, worst position error vs truth {:.3} px, peak RSS {:.0} MiB",
        registered.as_secs_f64(),
        rendered(0),
        report.accepted,
        report.rejected,
        report.rms_residual_px.unwrap_or(f64::NAN),
        worst_error,
        peak_rss_mib().unwrap_or(f64::NAN)
    );

    let outputs = MosaicOutputs {
        ome_tiff: dir.path().join("bench.ome.tif"),
        preview_png: Some(dir.path().join("bench.png")),
    };
    let render_before_write = render_ns.load(Ordering::Relaxed);
    let write_start = Instant::now();
    let summary = write_mosaic(
        &layout,
        &registration.placement,
        &source,
        &outputs,
        &WriteOptions {
            deflate,
            ..Default::default()
        },
    )
    .expect("write");
    let written = write_start.elapsed();
    println!(
        "write:    {:.2} s ({:.2} s of it rendering tiles; deflate {deflate:?}), {}x{} px, {} levels, {:.0} MiB file, {} tiles read, at most {} held",
        written.as_secs_f64(),
        rendered(render_before_write),
        summary.width,
        summary.height,
        summary.levels.len(),
        summary.file_bytes as f64 / (1024.0 * 1024.0),
        summary.tiles_read,
        summary.peak_tiles_held
    );
    let total = start.elapsed();
    let peak = peak_rss_mib().unwrap_or(f64::NAN);
    println!(
        "total:    {:.2} s, peak RSS (VmHWM) {peak:.0} MiB (target < 1024 MiB)",
        total.as_secs_f64()
    );
    assert!(worst_error < 0.5, "registration is off by {worst_error} px");
    assert!(peak < 1024.0, "peak RSS {peak} MiB");
}
