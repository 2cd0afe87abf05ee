//! Reads back the pyramidal OME-TIFF [`crate::write_mosaic`] writes, one
//! TIFF tile of one level at a time: what the daemon serves as deep-zoom
//! tiles. Level 0 is the full-resolution plane (the main IFD); level `k`
//! is the `k`-th entry of its `SubIFDs` tag, each half the one before.
//!
//! The `tiff` crate decodes only images of the main IFD chain, so a reduced
//! level is decoded through a view of the file whose BigTIFF header points
//! at that level's IFD instead ([`HeaderAt`]): the bytes themselves are
//! never copied, and only the tile asked for is read.

use std::fs::File;
use std::io::{Cursor, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use tiff::decoder::{Decoder, DecodingResult};
use tiff::tags::Tag;

use crate::error::{MosaicError, Result};
use crate::preview::{percentile_range, stretch_to_u8};

/// One level of the pyramid.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PyramidLevel {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Tiles across.
    pub columns: u32,
    /// Tiles down.
    pub rows: u32,
    /// The level's IFD, bytes from the start of the file.
    ifd: u64,
}

/// An opened pyramidal OME-TIFF.
#[derive(Debug, Clone)]
pub struct PyramidReader {
    path: PathBuf,
    levels: Vec<PyramidLevel>,
    tile_px: u32,
    range: Option<[f32; 2]>,
}

/// The file seen with its BigTIFF header's first-IFD offset (bytes 8..16)
/// replaced: a decoder opened on it decodes that IFD as its first image.
struct HeaderAt<R> {
    inner: R,
    header: [u8; 16],
    position: u64,
}

impl<R: Read + Seek> HeaderAt<R> {
    fn new(mut inner: R, ifd: u64) -> std::io::Result<Self> {
        let mut header = [0u8; 16];
        inner.seek(SeekFrom::Start(0))?;
        inner.read_exact(&mut header)?;
        header[8..16].copy_from_slice(&ifd.to_le_bytes());
        inner.seek(SeekFrom::Start(0))?;
        Ok(Self {
            inner,
            header,
            position: 0,
        })
    }
}

impl<R: Read + Seek> Read for HeaderAt<R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        if self.position < 16 {
            let start = self.position as usize;
            let n = buf.len().min(16 - start);
            buf[..n].copy_from_slice(&self.header[start..start + n]);
            self.position += n as u64;
            self.inner.seek(SeekFrom::Start(self.position))?;
            return Ok(n);
        }
        let n = self.inner.read(buf)?;
        self.position += n as u64;
        Ok(n)
    }
}

impl<R: Read + Seek> Seek for HeaderAt<R> {
    fn seek(&mut self, to: SeekFrom) -> std::io::Result<u64> {
        self.position = self.inner.seek(to)?;
        Ok(self.position)
    }
}

fn tiff_error(path: &Path, what: &str, e: impl std::fmt::Display) -> MosaicError {
    MosaicError::Unreadable {
        path: path.to_path_buf(),
        reason: format!("{what}: {e}"),
    }
}

impl PyramidReader {
    /// Opens `path`: reads the level sizes and tile edge, and the display
    /// range (the 0.5 and 99.5 percentiles of the smallest level's samples
    /// other than the fill value 0, as the PNG preview's).
    pub fn open(path: &Path) -> Result<Self> {
        let file = File::open(path).map_err(|e| tiff_error(path, "cannot open", e))?;
        let mut header = [0u8; 16];
        (&file)
            .read_exact(&mut header)
            .map_err(|e| tiff_error(path, "cannot read the header", e))?;
        if &header[..4] != b"II\x2b\x00" {
            return Err(tiff_error(
                path,
                "not a mosaic",
                "not a little-endian BigTIFF",
            ));
        }
        let main_ifd = u64::from_le_bytes(header[8..16].try_into().expect("8 bytes"));
        let mut dec = Self::decoder_at(path, &file, main_ifd)?;
        let tile_px = dec.chunk_dimensions().0;
        let mut ifds = vec![main_ifd];
        ifds.extend(
            dec.find_tag_unsigned_vec::<u64>(Tag::SubIfd)
                .map_err(|e| tiff_error(path, "bad SubIFDs tag", e))?
                .unwrap_or_default(),
        );
        let mut levels = Vec::with_capacity(ifds.len());
        for ifd in ifds {
            let mut dec = Self::decoder_at(path, &file, ifd)?;
            let (width, height) = dec
                .dimensions()
                .map_err(|e| tiff_error(path, "bad level", e))?;
            let (tw, th) = dec.chunk_dimensions();
            if (tw, th) != (tile_px, tile_px) {
                return Err(tiff_error(
                    path,
                    "not a mosaic",
                    format!("a level is tiled {tw} × {th}, the first {tile_px}"),
                ));
            }
            levels.push(PyramidLevel {
                width,
                height,
                columns: width.div_ceil(tile_px),
                rows: height.div_ceil(tile_px),
                ifd,
            });
        }
        let mut reader = Self {
            path: path.to_path_buf(),
            levels,
            tile_px,
            range: None,
        };
        let smallest = reader.levels.len() - 1;
        let level = reader.levels[smallest];
        let mut samples = Vec::new();
        for row in 0..level.rows {
            for col in 0..level.columns {
                samples.extend(reader.read_tile(smallest, col, row)?.2);
            }
        }
        let covered: Vec<bool> = samples.iter().map(|&v| v != 0.0).collect();
        reader.range = percentile_range(&samples, &covered, [0.5, 99.5]);
        Ok(reader)
    }

    fn decoder_at<'f>(
        path: &Path,
        file: &'f File,
        ifd: u64,
    ) -> Result<Decoder<HeaderAt<&'f File>>> {
        let view = HeaderAt::new(file, ifd).map_err(|e| tiff_error(path, "cannot read", e))?;
        Decoder::new(view).map_err(|e| tiff_error(path, "bad level IFD", e))
    }

    /// The levels, full resolution first.
    pub fn levels(&self) -> &[PyramidLevel] {
        &self.levels
    }

    /// The TIFF tile edge, pixels.
    pub fn tile_px(&self) -> u32 {
        self.tile_px
    }

    /// The sample values the PNG tiles map to 0 and 255.
    pub fn range(&self) -> Option<[f32; 2]> {
        self.range
    }

    /// Tile (`col`, `row`) of `level`: its width, height (smaller at the
    /// right and bottom edges) and float samples, row by row.
    pub fn read_tile(&self, level: usize, col: u32, row: u32) -> Result<(u32, u32, Vec<f32>)> {
        let l = *self
            .levels
            .get(level)
            .ok_or_else(|| MosaicError::OutOfRange {
                what: format!("level {level} (the mosaic has {})", self.levels.len()),
            })?;
        if col >= l.columns || row >= l.rows {
            return Err(MosaicError::OutOfRange {
                what: format!(
                    "tile {col},{row} of level {level} ({} × {} tiles)",
                    l.columns, l.rows
                ),
            });
        }
        let file = File::open(&self.path).map_err(|e| tiff_error(&self.path, "cannot open", e))?;
        let mut dec = Self::decoder_at(&self.path, &file, l.ifd)?;
        let index = row * l.columns + col;
        let (w, h) = dec.chunk_data_dimensions(index);
        let data = dec
            .read_chunk(index)
            .map_err(|e| tiff_error(&self.path, "bad tile", e))?;
        let DecodingResult::F32(samples) = data else {
            return Err(tiff_error(
                &self.path,
                "not a mosaic",
                "samples are not float32",
            ));
        };
        // A tile at the edge is stored at the full tile size (TIFF pads it);
        // keep its data part.
        let stored_w = if samples.len() as u64 == u64::from(w) * u64::from(h) {
            w
        } else {
            self.tile_px
        };
        let mut out = Vec::with_capacity((w * h) as usize);
        for y in 0..h as usize {
            let start = y * stored_w as usize;
            out.extend_from_slice(samples.get(start..start + w as usize).ok_or_else(|| {
                tiff_error(&self.path, "bad tile", "fewer samples than its size")
            })?);
        }
        Ok((w, h, out))
    }

    /// Tile (`col`, `row`) of `level` as an 8-bit grayscale PNG over
    /// [`Self::range`] (the fill value 0 black).
    pub fn tile_png(&self, level: usize, col: u32, row: u32) -> Result<Vec<u8>> {
        let (w, h, samples) = self.read_tile(level, col, row)?;
        let covered: Vec<bool> = samples.iter().map(|&v| v != 0.0).collect();
        let gray = stretch_to_u8(&samples, &covered, self.range.unwrap_or([0.0, 1.0]));
        let img = image::GrayImage::from_raw(w, h, gray)
            .ok_or_else(|| MosaicError::internal("tile buffer does not match its size"))?;
        let mut bytes = Cursor::new(Vec::new());
        img.write_to(&mut bytes, image::ImageFormat::Png)
            .map_err(|source| MosaicError::Png {
                path: self.path.clone(),
                source,
            })?;
        Ok(bytes.into_inner())
    }
}
