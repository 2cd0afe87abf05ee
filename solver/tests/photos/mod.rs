//! Photographs as layer radiances: scenes unlike the built-in procedural
//! textures (large smooth regions, strong low frequencies, text), from images
//! this project did not make. They come from scikit-image's sample data, which
//! Debian ships in `python3-skimage` (the README's test command installs it);
//! `LAMINA_PHOTO_DIR` points elsewhere.
//!
//! Shared by the natural-scene tests and the `photo_scenes` example.

// Shared by the `photo_scenes` example and the tests; each uses a part.
#![allow(dead_code)]

use lamina_solver::Plane;
use std::path::PathBuf;

/// Where the photographs are.
pub fn photo_dir() -> PathBuf {
    std::env::var_os("LAMINA_PHOTO_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("/usr/lib/python3/dist-packages/skimage/data"))
}

/// Photograph `name` (e.g. `"camera.png"`) as a `size`² plane: its luma, the
/// largest centred square, area-averaged down to `size` and stretched to
/// [0.15, 1] like the built-in textures. Panics with the fix when it is missing.
pub fn photo(name: &str, size: usize) -> Plane {
    let path = photo_dir().join(name);
    let img = image::open(&path)
        .unwrap_or_else(|e| {
            panic!(
                "cannot read the test photograph {}: {e}; install Debian's python3-skimage \
                 (the README's test command does) or set LAMINA_PHOTO_DIR",
                path.display()
            )
        })
        .into_luma16();
    let (w, h) = (img.width() as usize, img.height() as usize);
    let side = w.min(h);
    let (x0, y0) = ((w - side) / 2, (h - side) / 2);
    let mut plane = Plane::zeros(size, size);
    for y in 0..size {
        for x in 0..size {
            // The source pixels whose centres fall in this output pixel.
            let (sx0, sx1) = (
                x * side / size,
                ((x + 1) * side / size).max(x * side / size + 1),
            );
            let (sy0, sy1) = (
                y * side / size,
                ((y + 1) * side / size).max(y * side / size + 1),
            );
            let mut sum = 0.0f64;
            for sy in sy0..sy1 {
                for sx in sx0..sx1 {
                    sum += img.get_pixel((x0 + sx) as u32, (y0 + sy) as u32).0[0] as f64;
                }
            }
            plane.data[y * size + x] = (sum / ((sx1 - sx0) * (sy1 - sy0)) as f64) as f32;
        }
    }
    lamina_solver::textures::normalise(plane, 0.15, 1.0)
}

/// Two-layer scenes of photographs (top, bottom): smooth photographs over
/// fine textures, smooth over smooth, text, and a large disc-like subject
/// (the moon, coins) over gravel.
pub const PHOTO_PAIRS: [(&str, &str); 8] = [
    ("camera.png", "gravel.png"),
    ("moon.png", "brick.png"),
    ("coins.png", "grass.png"),
    ("astronaut.png", "text.png"),
    ("coffee.png", "camera.png"),
    ("chelsea.png", "moon.png"),
    ("page.png", "cell.png"),
    ("moon.png", "gravel.png"),
];
