//! The pyramidal OME-TIFF writer (OME-TIFF specification, "Sub-resolutions",
//! Bio-Formats 6.0.0+; the layout ASHLAR's `PyramidWriter` produces):
//!
//! - BigTIFF, always (`TiffEncoder::new_big`): a scan can pass 4 GiB and
//!   every reader we target opens BigTIFF.
//! - Tiled, `tile` x `tile` samples (512 by default), float32
//!   (`SampleFormat` 3), one sample per pixel, min-is-black, Adobe deflate
//!   (compression 8) without a predictor: Bio-Formats (QuPath, Fiji)
//!   undoes only predictor 2 (`TiffCompression.undifference` fails on any
//!   other), and predictor 2 is not defined for IEEE floats (the `tiff`
//!   crate's encoder refuses it), so neither predictor is both readable
//!   everywhere and meaningful here.
//! - The full-resolution plane is the first and only IFD of the main
//!   chain, with the OME-XML in its `ImageDescription`; each reduced level
//!   is an IFD outside the chain, with `NewSubfileType` = 1, listed largest
//!   to smallest in the full-resolution IFD's `SubIFDs` tag (330, `IFD8`).
//! - `XResolution`/`YResolution` in pixels per cm, for readers that ignore
//!   the OME-XML.
//!
//! # How tiles are laid out with the `tiff` crate
//!
//! The crate has no tiled encoder, so tiles are compressed here and written
//! as raw bytes through `DirectoryEncoder::write_data` as the bands arrive,
//! interleaved across levels. One directory encoder carries all of them and
//! is finished last as the smallest level's SubIFD (or as the main IFD when
//! there is one level); the other levels' SubIFDs follow, then the main IFD,
//! which needs all their offsets. The file is written atomically.

use std::io::{Seek, Write};
use std::path::Path;

use rayon::prelude::*;
use tiff::encoder::compression::{CompressionAlgorithm, Deflate as DeflateCodec, DeflateLevel};
use tiff::encoder::{DirectoryEncoder, Ifd8, Rational, TiffEncoder, TiffKindBig};
use tiff::tags::{
    CompressionMethod, PhotometricInterpretation, PlanarConfiguration, SampleFormat, Tag,
};

use crate::assemble::Band;
use crate::atomic::AtomicFile;
use crate::error::{MosaicError, Result};

/// Deflate effort of the TIFF tiles.
///
/// Float32 samples compress little whatever the level (their low mantissa
/// bits are noise): on the 20 x 20 benchmark scan level 6 made the file
/// 0.25 % smaller than level 1 and the write 4-5 times slower, hence the
/// default.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Deflate {
    /// zlib level 1.
    #[default]
    Fast,
    /// zlib level 6.
    Balanced,
    /// zlib level 9.
    Best,
}

impl Deflate {
    fn level(self) -> DeflateLevel {
        match self {
            Self::Fast => DeflateLevel::Fast,
            Self::Balanced => DeflateLevel::Balanced,
            Self::Best => DeflateLevel::Best,
        }
    }
}

/// What the OME-XML says about the image.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct OmeXmlFields<'a> {
    pub name: &'a str,
    pub description: Option<&'a str>,
    pub channel_name: Option<&'a str>,
    pub width: u32,
    pub height: u32,
    pub pixel_size_mm: f64,
    /// Stage position (mm) of pixel (0, 0), written as the plane's position.
    pub origin_mm: [f64; 2],
}

const OME_NAMESPACE: &str = "http://www.openmicroscopy.org/Schemas/OME/2016-06";

/// The OME-XML block (schema 2016-06) for one float32 plane stored in IFD 0.
pub(crate) fn ome_xml(f: &OmeXmlFields<'_>) -> String {
    let description = f
        .description
        .map(|d| format!("\n    <Description>{}</Description>", escape_xml(d)))
        .unwrap_or_default();
    let channel_name = f
        .channel_name
        .map(|c| format!(" Name=\"{}\"", escape_xml(c)))
        .unwrap_or_default();
    format!(
        r#"<?xml version="1.0" encoding="UTF-8"?>
<!-- Warning: this comment is an OME-XML metadata block, which contains
crucial dimensional parameters and other important metadata. Please edit
cautiously (if at all), and back up the original data before doing so.
For more information, see the OME-TIFF documentation:
https://docs.openmicroscopy.org/latest/ome-model/ome-tiff/ -->
<OME xmlns="{ns}" xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:schemaLocation="{ns} {ns}/ome.xsd" Creator="lamina-mosaic {version}">
  <Image ID="Image:0" Name="{name}">{description}
    <Pixels ID="Pixels:0" DimensionOrder="XYZCT" Type="float" SignificantBits="32" Interleaved="false" BigEndian="{big_endian}" SizeX="{w}" SizeY="{h}" SizeZ="1" SizeC="1" SizeT="1" PhysicalSizeX="{ps}" PhysicalSizeXUnit="mm" PhysicalSizeY="{ps}" PhysicalSizeYUnit="mm">
      <Channel ID="Channel:0:0"{channel_name} SamplesPerPixel="1"/>
      <TiffData IFD="0" PlaneCount="1" FirstZ="0" FirstT="0" FirstC="0"/>
      <Plane TheZ="0" TheT="0" TheC="0" PositionX="{ox}" PositionXUnit="mm" PositionY="{oy}" PositionYUnit="mm"/>
    </Pixels>
  </Image>
</OME>
"#,
        ns = OME_NAMESPACE,
        version = env!("CARGO_PKG_VERSION"),
        name = escape_xml(f.name),
        big_endian = cfg!(target_endian = "big"),
        w = f.width,
        h = f.height,
        ps = f.pixel_size_mm,
        ox = f.origin_mm[0],
        oy = f.origin_mm[1],
    )
}

/// `text` for an XML attribute or element: markup characters as entities,
/// non-ASCII as character references (TIFF ASCII holds 7-bit text only),
/// control characters XML 1.0 forbids as spaces.
pub(crate) fn escape_xml(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&apos;"),
            '\t' | '\n' | '\r' => out.push(c),
            c if (c as u32) < 0x20 => out.push(' '),
            c if c.is_ascii() => out.push(c),
            c => out.push_str(&format!("&#x{:X};", c as u32)),
        }
    }
    out
}

/// Receives the bands of every level (see [`write_pyramidal_ome_tiff`]).
pub(crate) type LevelBandWriter<'w> = dyn FnMut(usize, &Band) -> Result<()> + 'w;

/// Write a pyramidal OME-TIFF with levels of `sizes` (full resolution
/// first) atomically to `path`. `produce` is called once and must hand
/// every level's bands, each level top to bottom, `tile` rows per band
/// (fewer for a level's last), to the writer it is given. Returns the
/// file's size in bytes.
pub(crate) fn write_pyramidal_ome_tiff(
    path: &Path,
    sizes: &[(u32, u32)],
    tile: u32,
    description: &str,
    pixel_size_mm: f64,
    deflate: Deflate,
    produce: impl FnOnce(&mut LevelBandWriter<'_>) -> Result<()>,
) -> Result<u64> {
    let mut file = AtomicFile::create(path)?;
    let tiff_error = |e| MosaicError::tiff(path, e);
    {
        let mut encoder = TiffEncoder::new_big(file.writer()).map_err(tiff_error)?;
        let last = sizes.len() - 1;
        let mut offsets: Vec<Vec<u64>> = vec![Vec::new(); sizes.len()];
        let mut byte_counts: Vec<Vec<u64>> = vec![Vec::new(); sizes.len()];
        // The directory that carries every tile's bytes, finished last as
        // the smallest level (the main IFD if there is only one level).
        let mut carrier = if last == 0 {
            encoder.image_directory()
        } else {
            encoder.extra_directory()
        }
        .map_err(tiff_error)?;
        {
            let mut write_band = |level: usize, band: &Band| -> Result<()> {
                for bytes in compress_band_tiles(band, tile, deflate) {
                    let offset = carrier.write_data(&bytes[..]).map_err(tiff_error)?;
                    offsets[level].push(offset);
                    byte_counts[level].push(bytes.len() as u64);
                }
                Ok(())
            };
            produce(&mut write_band)?;
        }
        for (level, &(w, h)) in sizes.iter().enumerate() {
            let expected = w.div_ceil(tile) as usize * h.div_ceil(tile) as usize;
            if offsets[level].len() != expected {
                return Err(MosaicError::internal(format!(
                    "level {level}: {} tiles written, {expected} expected",
                    offsets[level].len()
                )));
            }
        }
        let level_tags = |level: usize| LevelTags {
            size: sizes[level],
            tile,
            reduced: level > 0,
            offsets: &offsets[level],
            byte_counts: &byte_counts[level],
            pixels_per_cm: 10.0 / pixel_size_mm * f64::from(sizes[level].0) / f64::from(sizes[0].0),
        };
        if last == 0 {
            level_tags(0).write(&mut carrier).map_err(tiff_error)?;
            carrier
                .write_tag(Tag::ImageDescription, description)
                .map_err(tiff_error)?;
            carrier.finish().map_err(tiff_error)?;
        } else {
            level_tags(last).write(&mut carrier).map_err(tiff_error)?;
            let smallest = carrier.finish_with_offsets().map_err(tiff_error)?;
            let mut sub_ifds = Vec::with_capacity(last);
            for level in 1..last {
                let mut dir = encoder.extra_directory().map_err(tiff_error)?;
                level_tags(level).write(&mut dir).map_err(tiff_error)?;
                sub_ifds.push(Ifd8(
                    dir.finish_with_offsets().map_err(tiff_error)?.pointer.0,
                ));
            }
            sub_ifds.push(Ifd8(smallest.pointer.0));
            let mut main = encoder.image_directory().map_err(tiff_error)?;
            level_tags(0).write(&mut main).map_err(tiff_error)?;
            main.write_tag(Tag::ImageDescription, description)
                .map_err(tiff_error)?;
            main.write_tag(Tag::SubIfd, &sub_ifds[..])
                .map_err(tiff_error)?;
            main.finish().map_err(tiff_error)?;
        }
    }
    let temporary = file.temporary_path().to_path_buf();
    let bytes = file
        .writer()
        .stream_position()
        .map_err(|e| MosaicError::io(&temporary, e))?;
    file.commit()?;
    Ok(bytes)
}

/// The tags of one level's IFD.
struct LevelTags<'a> {
    size: (u32, u32),
    tile: u32,
    reduced: bool,
    offsets: &'a [u64],
    byte_counts: &'a [u64],
    pixels_per_cm: f64,
}

impl LevelTags<'_> {
    fn write<W: Write + Seek>(
        &self,
        dir: &mut DirectoryEncoder<'_, W, TiffKindBig>,
    ) -> tiff::TiffResult<()> {
        dir.write_tag(Tag::NewSubfileType, u32::from(self.reduced))?;
        dir.write_tag(Tag::ImageWidth, self.size.0)?;
        dir.write_tag(Tag::ImageLength, self.size.1)?;
        dir.write_tag(Tag::BitsPerSample, 32u16)?;
        dir.write_tag(Tag::Compression, CompressionMethod::Deflate.to_u16())?;
        dir.write_tag(
            Tag::PhotometricInterpretation,
            PhotometricInterpretation::BlackIsZero.to_u16(),
        )?;
        dir.write_tag(Tag::SamplesPerPixel, 1u16)?;
        dir.write_tag(Tag::XResolution, rational(self.pixels_per_cm))?;
        dir.write_tag(Tag::YResolution, rational(self.pixels_per_cm))?;
        dir.write_tag(
            Tag::PlanarConfiguration,
            PlanarConfiguration::Chunky.to_u16(),
        )?;
        // 3 = centimetre.
        dir.write_tag(Tag::ResolutionUnit, 3u16)?;
        dir.write_tag(
            Tag::Software,
            concat!("lamina-mosaic ", env!("CARGO_PKG_VERSION")),
        )?;
        dir.write_tag(Tag::TileWidth, self.tile)?;
        dir.write_tag(Tag::TileLength, self.tile)?;
        dir.write_tag(Tag::TileOffsets, self.offsets)?;
        dir.write_tag(Tag::TileByteCounts, self.byte_counts)?;
        dir.write_tag(Tag::SampleFormat, SampleFormat::IEEEFP.to_u16())?;
        Ok(())
    }
}

/// `value` as a TIFF rational with as many decimals as fit.
fn rational(value: f64) -> Rational {
    let mut d = 1_000_000u32;
    while d > 1 && value * f64::from(d) > f64::from(u32::MAX) {
        d /= 10;
    }
    Rational {
        n: (value * f64::from(d))
            .round()
            .clamp(1.0, f64::from(u32::MAX)) as u32,
        d,
    }
}

/// The band's row of TIFF tiles, each padded with zeros to `tile` x `tile`
/// and deflated, left to right (compressed in parallel).
fn compress_band_tiles(band: &Band, tile: u32, deflate: Deflate) -> Vec<Vec<u8>> {
    let tile = tile as usize;
    let width = band.width as usize;
    let across = width.div_ceil(tile);
    (0..across)
        .into_par_iter()
        .map(|tx| {
            let x0 = tx * tile;
            let columns = tile.min(width - x0);
            let mut raw = vec![0u8; tile * tile * 4];
            for r in 0..band.rows as usize {
                let src = &band.values[r * width + x0..r * width + x0 + columns];
                let dst = &mut raw[r * tile * 4..(r * tile + columns) * 4];
                for (d, v) in dst.chunks_exact_mut(4).zip(src) {
                    d.copy_from_slice(&v.to_ne_bytes());
                }
            }
            let mut out = Vec::with_capacity(raw.len() / 2);
            DeflateCodec::with_level(deflate.level())
                .write_to(&mut out, &raw)
                .expect("writing to a Vec cannot fail");
            out
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn escapes_markup_and_non_ascii() {
        assert_eq!(
            escape_xml("a<b & \"c\" 'd'>"),
            "a&lt;b &amp; &quot;c&quot; &apos;d&apos;&gt;"
        );
        assert_eq!(escape_xml("Vermeer–ü\u{1}"), "Vermeer&#x2013;&#xFC; ");
    }

    #[test]
    fn xml_has_the_required_attributes() {
        let xml = ome_xml(&OmeXmlFields {
            name: "scan <1>",
            description: Some("slice 3"),
            channel_name: Some("depth 1.5"),
            width: 1000,
            height: 700,
            pixel_size_mm: 0.025,
            origin_mm: [12.5, -3.0],
        });
        assert!(xml.is_ascii());
        for needle in [
            r#"SizeX="1000""#,
            r#"SizeY="700""#,
            r#"SizeZ="1" SizeC="1" SizeT="1""#,
            r#"DimensionOrder="XYZCT""#,
            r#"Type="float""#,
            r#"PhysicalSizeX="0.025" PhysicalSizeXUnit="mm""#,
            r#"PhysicalSizeY="0.025" PhysicalSizeYUnit="mm""#,
            r#"<TiffData IFD="0" PlaneCount="1""#,
            r#"PositionX="12.5" PositionXUnit="mm" PositionY="-3""#,
            r#"Name="scan &lt;1&gt;""#,
            "<Description>slice 3</Description>",
            r#"Name="depth 1.5""#,
        ] {
            assert!(xml.contains(needle), "missing {needle} in\n{xml}");
        }
    }

    #[test]
    fn rationals_keep_precision_and_range() {
        let r = rational(400.0);
        assert_eq!(f64::from(r.n) / f64::from(r.d), 400.0);
        let r = rational(1.0 / 3.0);
        assert!((f64::from(r.n) / f64::from(r.d) - 1.0 / 3.0).abs() < 1e-6);
        let r = rational(1e9);
        assert_eq!((r.n, r.d), (1_000_000_000, 1));
    }
}
