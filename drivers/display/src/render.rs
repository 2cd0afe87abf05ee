//! Pattern rendering: one function that turns a [`Pattern`] into XRGB8888
//! pixels, shared by the KMS dumb buffers and the X11 pixmaps.
//!
//! The values are exact: a checker is 0 or 255 in each of R, G and B, a
//! raster's 8-bit level is copied unchanged into R, G and B, and the unused
//! X byte is 0. Nothing is scaled or dithered; pixel `(x, y)` of the buffer
//! is pixel `(x, y)` of the pattern as [`Pattern::level`] defines it.

use lamina_drivers::Pattern;

/// Bytes per XRGB8888 pixel.
pub const BYTES_PER_PIXEL: usize = 4;

/// The 8-bit level [`render_xrgb8888`] writes for `pattern` at `(x, y)`:
/// `Pattern::level` scaled to 0..=255. Exposed so tests and screenshots
/// compare against the same definition.
pub fn level_u8(pattern: &Pattern, x: u32, y: u32) -> u8 {
    (pattern.level(x, y) * 255.0).round() as u8
}

/// Renders `pattern` into `out`, a `width`×`height` XRGB8888 image whose
/// rows start every `stride` bytes (a DRM dumb buffer's pitch, or
/// `width * 4` for a packed image). Each pixel is stored as the
/// little-endian `u32` `0x00RRGGBB` (bytes B, G, R, X), the layout of DRM's
/// `XRGB8888` and of a 24-bit TrueColor X11 ZPixmap on a little-endian
/// server. Bytes past `width * 4` in each row are left alone.
///
/// # Panics
/// If `stride < width * 4` or `out` is shorter than `stride * height`
/// (minus the last row's padding): a caller bug.
pub fn render_xrgb8888(pattern: &Pattern, width: u32, height: u32, stride: usize, out: &mut [u8]) {
    let row_bytes = width as usize * BYTES_PER_PIXEL;
    assert!(stride >= row_bytes, "stride {stride} < row {row_bytes}");
    if height == 0 || width == 0 {
        return;
    }
    let needed = stride * (height as usize - 1) + row_bytes;
    assert!(out.len() >= needed, "buffer {} < {needed} bytes", out.len());

    match pattern {
        Pattern::Black | Pattern::White => {
            let v = if matches!(pattern, Pattern::White) {
                255
            } else {
                0
            };
            for row in out.chunks_mut(stride).take(height as usize) {
                fill_gray(&mut row[..row_bytes], v);
            }
        }
        Pattern::Checker(lamina_drivers::CheckerPattern { pitch_px, shift_px }) => {
            // A checker row depends only on the parity of its cell row, so
            // two rendered rows serve the whole image.
            let p = i64::from((*pitch_px).max(1));
            let mut rows: [Option<Vec<u8>>; 2] = [None, None];
            for (y, row) in out.chunks_mut(stride).take(height as usize).enumerate() {
                let parity = (i64::from(y as u32) - shift_px[1])
                    .div_euclid(p)
                    .rem_euclid(2) as usize;
                let template = rows[parity].get_or_insert_with(|| {
                    let mut t = vec![0u8; row_bytes];
                    for x in 0..width {
                        put_gray(&mut t, x, level_u8(pattern, x, y as u32));
                    }
                    t
                });
                row[..row_bytes].copy_from_slice(template);
            }
        }
        Pattern::Raster {
            width: rw,
            height: rh,
            pixels,
        } => {
            for (y, row) in out.chunks_mut(stride).take(height as usize).enumerate() {
                let y = y as u32;
                let dst = &mut row[..row_bytes];
                if y >= *rh {
                    fill_gray(dst, 0);
                    continue;
                }
                let start = (y * rw) as usize;
                let src = &pixels[start..start + *rw as usize];
                for x in 0..width {
                    let v = if x < *rw { src[x as usize] } else { 0 };
                    put_gray(dst, x, v);
                }
            }
        }
    }
}

/// A freshly allocated, packed (`stride = width * 4`) XRGB8888 image of
/// `pattern`.
pub fn rendered_xrgb8888(pattern: &Pattern, width: u32, height: u32) -> Vec<u8> {
    let stride = width as usize * BYTES_PER_PIXEL;
    let mut out = vec![0u8; stride * height as usize];
    render_xrgb8888(pattern, width, height, stride, &mut out);
    out
}

fn put_gray(row: &mut [u8], x: u32, v: u8) {
    let i = x as usize * BYTES_PER_PIXEL;
    row[i..i + BYTES_PER_PIXEL].copy_from_slice(&[v, v, v, 0]);
}

fn fill_gray(row: &mut [u8], v: u8) {
    for px in row.chunks_exact_mut(BYTES_PER_PIXEL) {
        px.copy_from_slice(&[v, v, v, 0]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    /// Every pixel of `buf` (with `stride`) against `Pattern::level`.
    fn assert_matches(pattern: &Pattern, w: u32, h: u32, stride: usize, buf: &[u8]) {
        for y in 0..h {
            for x in 0..w {
                let i = y as usize * stride + x as usize * 4;
                let want = (pattern.level(x, y) * 255.0).round() as u8;
                assert_eq!(
                    &buf[i..i + 4],
                    &[want, want, want, 0],
                    "{} at ({x},{y})",
                    pattern.describe()
                );
            }
        }
    }

    #[test]
    fn all_capture_checkers_match_the_level_definition() {
        let (w, h) = (61, 37);
        for p in 3..=20u32 {
            for k in 0..3i64 {
                let s = (2 * k * i64::from(p) + 3) / 6;
                let pat = Pattern::Checker(lamina_drivers::CheckerPattern {
                    pitch_px: p,
                    shift_px: [s, s],
                });
                let buf = rendered_xrgb8888(&pat, w, h);
                assert_matches(&pat, w, h, w as usize * 4, &buf);
            }
        }
    }

    #[test]
    fn checker_values_are_only_0_and_255() {
        let pat = Pattern::Checker(lamina_drivers::CheckerPattern {
            pitch_px: 4,
            shift_px: [-3, 7],
        });
        let buf = rendered_xrgb8888(&pat, 40, 20);
        let mut seen: Vec<u8> = buf
            .chunks_exact(4)
            .flat_map(|px| px[..3].to_vec())
            .collect();
        seen.sort();
        seen.dedup();
        assert_eq!(seen, [0, 255]);
        // Top-left cell: (0+3)/4 = 0 and (0-7)/4 = -2 → even → on.
        assert_eq!(&buf[..4], &[255, 255, 255, 0]);
    }

    #[test]
    fn padded_rows_keep_their_padding() {
        let pat = Pattern::Checker(lamina_drivers::CheckerPattern {
            pitch_px: 3,
            shift_px: [1, 2],
        });
        let (w, h, stride) = (10u32, 5u32, 64usize);
        let mut buf = vec![0xAB; stride * h as usize];
        render_xrgb8888(&pat, w, h, stride, &mut buf);
        assert_matches(&pat, w, h, stride, &buf);
        for row in buf.chunks(stride) {
            assert!(row[40..].iter().all(|&b| b == 0xAB));
        }
    }

    #[test]
    fn black_white_and_raster_levels_are_exact() {
        for pat in [Pattern::Black, Pattern::White] {
            let buf = rendered_xrgb8888(&pat, 7, 3);
            assert_matches(&pat, 7, 3, 28, &buf);
        }
        // A raster with every 8-bit level, smaller than the image: the
        // rest is black, as `Pattern::level` says.
        let levels: Vec<u8> = (0..=255u8).collect();
        let pat = Pattern::Raster {
            width: 32,
            height: 8,
            pixels: Arc::from(levels),
        };
        let buf = rendered_xrgb8888(&pat, 40, 10);
        assert_matches(&pat, 40, 10, 160, &buf);
        assert_eq!(buf[(3 * 40 + 5) * 4], 3 * 32 + 5);
    }
}
