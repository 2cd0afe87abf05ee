//! Reading and writing single [`Plane`]s as grayscale TIFF and PNG files.
//!
//! TIFF goes through the `tiff` crate, PNG through `image`. Files are recognised
//! by their leading bytes, not their extension. Every write is atomic
//! ([`write_atomic`]).

use std::io::Cursor;
use std::path::Path;

use lamina_solver::Plane;
use tiff::decoder::{Decoder, DecodingResult};
use tiff::encoder::{TiffEncoder, colortype};
use tiff::tags::Tag;

use crate::atomic::write_atomic;
use crate::error::{CaptureError, Result};

const PNG_MAGIC: &[u8] = b"\x89PNG\r\n\x1a\n";

fn unreadable(path: &Path, reason: impl Into<String>) -> CaptureError {
    CaptureError::UnreadableFrame {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

/// Read a grayscale PNG or TIFF into a [`Plane`].
///
/// Integer samples (8- or 16-bit) become `f32` counts with their value as is
/// (`u8` 255 → 255.0, `u16` 65535 → 65535.0, no rescaling); 32-bit (and 64-bit)
/// float TIFF samples are taken as they are. Colour, alpha, palette and signed
/// integer images are refused. Only the first image of a multi-page TIFF is read.
pub fn read_plane(path: &Path) -> Result<Plane> {
    let bytes = std::fs::read(path).map_err(|e| CaptureError::read(path, e))?;
    decode_plane(path, &bytes)
}

/// Read a grayscale image as a relative radiance slice of `width × height`:
/// resampled bilinearly when its size differs, and scaled to `[0, 1]` by its
/// maximum (a constant image is left as it is). This is how `lamina simulate`
/// and the mock rig's scene files turn pictures into layers.
pub fn read_radiance(path: &Path, width: usize, height: usize) -> Result<Plane> {
    let plane = read_plane(path)?;
    let (mn, mx) = (plane.min(), plane.max());
    let mut p = if plane.width == width && plane.height == height {
        plane
    } else {
        plane.resize_bilinear(width, height)
    };
    if mx > 0.0 && mx > mn {
        p.scale(1.0 / mx);
    }
    Ok(p)
}

/// Decode the bytes of a PNG or TIFF file; `path` is only used in errors.
pub fn decode_plane(path: &Path, bytes: &[u8]) -> Result<Plane> {
    if bytes.starts_with(PNG_MAGIC) {
        decode_png(path, bytes)
    } else if bytes.starts_with(b"II*\0")
        || bytes.starts_with(b"MM\0*")
        || bytes.starts_with(b"II+\0")
        || bytes.starts_with(b"MM\0+")
    {
        decode_tiff(path, bytes)
    } else if bytes.is_empty() {
        Err(unreadable(path, "the file is empty"))
    } else {
        Err(unreadable(path, "neither a PNG nor a TIFF file"))
    }
}

fn decode_png(path: &Path, bytes: &[u8]) -> Result<Plane> {
    let img = image::load_from_memory_with_format(bytes, image::ImageFormat::Png)
        .map_err(|e| unreadable(path, format!("PNG: {e}")))?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    let data: Vec<f32> = match img {
        image::DynamicImage::ImageLuma8(b) => b.into_raw().into_iter().map(f32::from).collect(),
        image::DynamicImage::ImageLuma16(b) => b.into_raw().into_iter().map(f32::from).collect(),
        other => {
            return Err(unreadable(
                path,
                format!(
                    "PNG has colour type {:?}; frames must be single-channel grayscale",
                    other.color()
                ),
            ));
        }
    };
    Ok(Plane::from_vec(w, h, data).expect("decoder returned width*height samples"))
}

fn decode_tiff(path: &Path, bytes: &[u8]) -> Result<Plane> {
    let tiff_err = |e: tiff::TiffError| unreadable(path, format!("TIFF: {e}"));
    let mut dec = Decoder::new(Cursor::new(bytes)).map_err(tiff_err)?;
    let (w, h) = dec.dimensions().map_err(tiff_err)?;
    match dec.colortype().map_err(tiff_err)? {
        tiff::ColorType::Gray(_) => {}
        other => {
            return Err(unreadable(
                path,
                format!("TIFF has colour type {other:?}; frames must be single-channel grayscale"),
            ));
        }
    }
    let data: Vec<f32> = match dec.read_image().map_err(tiff_err)? {
        DecodingResult::U8(v) => v.into_iter().map(f32::from).collect(),
        DecodingResult::U16(v) => v.into_iter().map(f32::from).collect(),
        DecodingResult::F32(v) => v,
        DecodingResult::F64(v) => v.into_iter().map(|x| x as f32).collect(),
        other => {
            return Err(unreadable(
                path,
                format!(
                    "TIFF sample type {} is not supported; use 8- or 16-bit unsigned or 32-bit float",
                    sample_name(&other)
                ),
            ));
        }
    };
    let (w, h) = (w as usize, h as usize);
    if data.len() != w * h {
        return Err(unreadable(
            path,
            format!("TIFF holds {} samples for a {w}x{h} image", data.len()),
        ));
    }
    Ok(Plane::from_vec(w, h, data).expect("length checked"))
}

fn sample_name(r: &DecodingResult) -> &'static str {
    match r {
        DecodingResult::U8(_) => "u8",
        DecodingResult::U16(_) => "u16",
        DecodingResult::U32(_) => "u32",
        DecodingResult::U64(_) => "u64",
        DecodingResult::F16(_) => "f16",
        DecodingResult::F32(_) => "f32",
        DecodingResult::F64(_) => "f64",
        DecodingResult::I8(_) => "i8",
        DecodingResult::I16(_) => "i16",
        DecodingResult::I32(_) => "i32",
        DecodingResult::I64(_) => "i64",
    }
}

/// `(width, height)` as `u32`, refusing empty and oversized planes.
fn dims(path: &Path, plane: &Plane) -> Result<(u32, u32)> {
    if plane.width == 0 || plane.height == 0 {
        return Err(CaptureError::invalid(
            path,
            format!("the plane is empty ({}x{})", plane.width, plane.height),
        ));
    }
    if plane.data.len() != plane.width * plane.height {
        return Err(CaptureError::invalid(
            path,
            format!(
                "the plane holds {} samples for {}x{}",
                plane.data.len(),
                plane.width,
                plane.height
            ),
        ));
    }
    match (u32::try_from(plane.width), u32::try_from(plane.height)) {
        (Ok(w), Ok(h)) => Ok((w, h)),
        _ => Err(CaptureError::invalid(path, "the plane is too large")),
    }
}

/// A sample as a 16-bit count: clamped to `[0, 65535]` and rounded to nearest
/// (NaN becomes 0).
#[inline]
pub fn quantize_u16(v: f32) -> u16 {
    // `as` saturates and maps NaN to 0.
    v.round().clamp(0.0, 65535.0) as u16
}

fn encode_err(path: &Path, e: impl std::fmt::Display) -> CaptureError {
    CaptureError::invalid(path, format!("encoder failed: {e}"))
}

/// Encode as an uncompressed 32-bit float grayscale TIFF.
pub fn encode_tiff_f32(path: &Path, plane: &Plane) -> Result<Vec<u8>> {
    encode_tiff_f32_described(path, plane, None)
}

/// [`encode_tiff_f32`] with an `ImageDescription` tag.
pub fn encode_tiff_f32_described(
    path: &Path,
    plane: &Plane,
    description: Option<&str>,
) -> Result<Vec<u8>> {
    let (w, h) = dims(path, plane)?;
    encode_tiff::<colortype::Gray32Float>(path, w, h, &plane.data, description)
}

/// Encode as an uncompressed 16-bit grayscale TIFF (see [`quantize_u16`]).
pub fn encode_tiff_u16(path: &Path, plane: &Plane) -> Result<Vec<u8>> {
    encode_tiff_u16_described(path, plane, None)
}

/// [`encode_tiff_u16`] with an `ImageDescription` tag.
pub fn encode_tiff_u16_described(
    path: &Path,
    plane: &Plane,
    description: Option<&str>,
) -> Result<Vec<u8>> {
    let (w, h) = dims(path, plane)?;
    let data: Vec<u16> = plane.data.iter().map(|&v| quantize_u16(v)).collect();
    encode_tiff::<colortype::Gray16>(path, w, h, &data, description)
}

/// One uncompressed image of colour type `C`, with `description` as its
/// `ImageDescription` when given.
fn encode_tiff<C: colortype::ColorType>(
    path: &Path,
    width: u32,
    height: u32,
    data: &[C::Inner],
    description: Option<&str>,
) -> Result<Vec<u8>>
where
    [C::Inner]: tiff::encoder::TiffValue,
{
    let mut buf = Cursor::new(Vec::new());
    TiffEncoder::new(&mut buf)
        .and_then(|mut enc| {
            let mut image = enc.new_image::<C>(width, height)?;
            if let Some(d) = description {
                image.encoder().write_tag(Tag::ImageDescription, d)?;
            }
            image.write_data(data)
        })
        .map_err(|e| encode_err(path, e))?;
    Ok(buf.into_inner())
}

/// Encode as a 16-bit grayscale PNG (see [`quantize_u16`]).
pub fn encode_png_u16(path: &Path, plane: &Plane) -> Result<Vec<u8>> {
    let (w, h) = dims(path, plane)?;
    let data: Vec<u16> = plane.data.iter().map(|&v| quantize_u16(v)).collect();
    let img = image::ImageBuffer::<image::Luma<u16>, _>::from_raw(w, h, data)
        .expect("width*height samples");
    encode_png(path, &image::DynamicImage::ImageLuma16(img))
}

pub(crate) fn encode_png(path: &Path, img: &image::DynamicImage) -> Result<Vec<u8>> {
    let mut buf = Cursor::new(Vec::new());
    img.write_to(&mut buf, image::ImageFormat::Png)
        .map_err(|e| encode_err(path, e))?;
    Ok(buf.into_inner())
}

pub(crate) fn write_bytes(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic(path, bytes).map_err(|e| CaptureError::io(path, e))
}

/// Write a 32-bit float grayscale TIFF (lossless), atomically.
pub fn write_tiff_f32(path: &Path, plane: &Plane) -> Result<()> {
    write_bytes(path, &encode_tiff_f32(path, plane)?)
}

/// Write a 16-bit grayscale TIFF, atomically. Samples are counts: clamped to
/// `[0, 65535]` and rounded to nearest; NaN becomes 0.
pub fn write_tiff_u16(path: &Path, plane: &Plane) -> Result<()> {
    write_bytes(path, &encode_tiff_u16(path, plane)?)
}

/// Write a 16-bit grayscale PNG, atomically. Samples are counts: clamped to
/// `[0, 65535]` and rounded to nearest; NaN becomes 0.
pub fn write_png_u16(path: &Path, plane: &Plane) -> Result<()> {
    write_bytes(path, &encode_png_u16(path, plane)?)
}

/// Write an 8-bit grayscale PNG for viewing: `range.0` maps to 0 and `range.1`
/// to 255, linearly, clamped; NaN becomes 0. A degenerate range (`hi <= lo` or
/// not finite) is replaced by `(lo, lo + 1)`.
pub fn write_png_u8_preview(path: &Path, plane: &Plane, range: (f32, f32)) -> Result<()> {
    let (w, h) = dims(path, plane)?;
    let (lo, hi) = sane_range(range);
    let scale = 255.0 / (hi - lo);
    let data: Vec<u8> = plane
        .data
        .iter()
        .map(|&v| ((v - lo) * scale).round().clamp(0.0, 255.0) as u8)
        .collect();
    let img = image::GrayImage::from_raw(w, h, data).expect("width*height samples");
    write_bytes(
        path,
        &encode_png(path, &image::DynamicImage::ImageLuma8(img))?,
    )
}

pub(crate) fn sane_range((lo, hi): (f32, f32)) -> (f32, f32) {
    let lo = if lo.is_finite() { lo } else { 0.0 };
    if hi.is_finite() && hi > lo {
        (lo, hi)
    } else {
        (lo, lo + 1.0)
    }
}

/// The 0.5th and 99.5th percentiles of the finite samples (nearest rank), a
/// display range that ignores hot pixels and NaNs.
///
/// Degenerate cases give `(min, min + 1)`: a constant plane, or one whose
/// percentiles coincide; a plane with no finite sample gives `(0, 1)`.
pub fn robust_range(plane: &Plane) -> (f32, f32) {
    let mut v: Vec<f32> = plane
        .data
        .iter()
        .copied()
        .filter(|x| x.is_finite())
        .collect();
    if v.is_empty() {
        return (0.0, 1.0);
    }
    let n = v.len();
    let rank = |p: f64| ((p * (n - 1) as f64).round() as usize).min(n - 1);
    let (i_lo, i_hi) = (rank(0.005), rank(0.995));
    let hi = *v.select_nth_unstable_by(i_hi, f32::total_cmp).1;
    // Everything before i_hi is now <= hi, so the low rank is found in that prefix.
    let lo = if i_lo < i_hi {
        *v[..i_hi].select_nth_unstable_by(i_lo, f32::total_cmp).1
    } else {
        hi
    };
    if hi > lo {
        (lo, hi)
    } else {
        let min = v.iter().copied().fold(f32::INFINITY, f32::min);
        (min, min + 1.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ramp(w: usize, h: usize, scale: f32) -> Plane {
        Plane::from_fn(w, h, |x, y| (y * w + x) as f32 * scale)
    }

    #[test]
    fn f32_tiff_round_trip_is_exact() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.tiff");
        let mut plane = ramp(7, 5, 0.1234567);
        plane.data[3] = -1.5e-7;
        plane.data[4] = f32::NAN;
        write_tiff_f32(&p, &plane).unwrap();
        let back = read_plane(&p).unwrap();
        assert_eq!((back.width, back.height), (7, 5));
        for (a, b) in plane.data.iter().zip(&back.data) {
            assert_eq!(a.to_bits(), b.to_bits());
        }
    }

    #[test]
    fn u16_formats_round_and_clamp() {
        let dir = tempfile::tempdir().unwrap();
        let plane = Plane::from_vec(3, 2, vec![-5.0, 0.4, 1.6, 65535.7, 1e9, 1234.5]).unwrap();
        let expect = [0.0, 0.0, 2.0, 65535.0, 65535.0, 1235.0];
        for (name, f) in [
            ("a.tiff", write_tiff_u16 as fn(&Path, &Plane) -> Result<()>),
            ("a.png", write_png_u16),
        ] {
            let p = dir.path().join(name);
            f(&p, &plane).unwrap();
            let back = read_plane(&p).unwrap();
            assert_eq!(back.data, expect, "{name}");
        }
    }

    #[test]
    fn eight_bit_png_and_tiff_are_read_as_counts() {
        let dir = tempfile::tempdir().unwrap();
        let raw: Vec<u8> = (0..12).map(|i| (i * 23) as u8).collect();
        let png = dir.path().join("g8.png");
        image::GrayImage::from_raw(4, 3, raw.clone())
            .unwrap()
            .save(&png)
            .unwrap();
        let tif = dir.path().join("g8.tif");
        let mut f = std::fs::File::create(&tif).unwrap();
        TiffEncoder::new(&mut f)
            .unwrap()
            .write_image::<colortype::Gray8>(4, 3, &raw)
            .unwrap();
        drop(f);
        let expect: Vec<f32> = raw.iter().map(|&b| b as f32).collect();
        for p in [png, tif] {
            let back = read_plane(&p).unwrap();
            assert_eq!((back.width, back.height), (4, 3));
            assert_eq!(back.data, expect);
        }
    }

    #[test]
    fn colour_images_are_refused_with_the_file_name() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("rgb.png");
        image::RgbImage::new(2, 2).save(&p).unwrap();
        let e = read_plane(&p).unwrap_err();
        assert_eq!(e.code(), "capture_unreadable_frame");
        assert!(e.to_string().contains("rgb.png"), "{e}");
        assert!(e.to_string().contains("grayscale"), "{e}");
    }

    #[test]
    fn garbage_and_missing_files_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("junk.tiff");
        std::fs::write(&p, b"II*\0garbage").unwrap();
        let e = read_plane(&p).unwrap_err();
        assert_eq!(e.code(), "capture_unreadable_frame");
        assert!(e.to_string().contains("junk.tiff"));
        let e = read_plane(&dir.path().join("nope.png")).unwrap_err();
        assert_eq!(e.code(), "capture_missing_file");
        assert!(e.to_string().contains("nope.png"));
    }

    #[test]
    fn robust_range_ignores_outliers_and_nan() {
        // 1000 samples 0..999, plus NaN and a hot pixel.
        let mut data: Vec<f32> = (0..1000).map(|i| i as f32).collect();
        data.push(f32::NAN);
        data.push(1e9);
        let plane = Plane::from_vec(data.len(), 1, data).unwrap();
        let (lo, hi) = robust_range(&plane);
        // n = 1001 finite; ranks round(0.005*1000)=5, round(0.995*1000)=995.
        assert_eq!((lo, hi), (5.0, 995.0));
    }

    #[test]
    fn robust_range_degenerate_cases() {
        assert_eq!(robust_range(&Plane::filled(4, 4, 3.0)), (3.0, 4.0));
        assert_eq!(robust_range(&Plane::filled(2, 2, f32::NAN)), (0.0, 1.0));
    }

    #[test]
    fn preview_maps_range_to_full_8_bit_scale() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("prev.png");
        let plane = Plane::from_vec(5, 1, vec![-10.0, 10.0, 15.0, 20.0, 99.0]).unwrap();
        write_png_u8_preview(&p, &plane, (10.0, 20.0)).unwrap();
        let img = image::open(&p).unwrap();
        assert_eq!(img.color(), image::ColorType::L8);
        assert_eq!(img.into_luma8().into_raw(), vec![0, 0, 128, 255, 255]);
    }

    #[test]
    fn empty_planes_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let e = write_tiff_f32(&dir.path().join("e.tiff"), &Plane::zeros(0, 3)).unwrap_err();
        assert_eq!(e.code(), "capture_invalid_input");
    }
}
