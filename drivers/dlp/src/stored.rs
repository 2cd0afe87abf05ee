//! The stored-pattern map: which flash image and bit plane of a DLPC350 or
//! DLPC900 holds each lamina pattern, and the images to upload.
//!
//! Over USB these controllers show only patterns stored in their flash
//! (see the crate docs). The operator does this once per projector:
//! 1. `lamina dlp patterns --controller dlpc350 --out DIR` renders every
//!    pattern the captures use (checkers of each pitch and phase, and white)
//!    as 1-bit planes packed 24 to a 24-bit BMP (`image-00.bmp`, …) and
//!    writes `dlp-patterns.toml`, this map.
//! 2. TI's LightCrafter GUI stores `image-NN.bmp` as flash image `NN`.
//! 3. `[rig.dlp] patterns = "DIR/dlp-patterns.toml"` tells the daemon where
//!    each pattern is; a capture whose plan needs a pattern not in the map
//!    is refused before its first frame.
//!
//! # Bit planes
//! Plane `b` of a 24-bit image is, as in DLPU010 Table 2-66 and DLPU018:
//! `b` 0–7 the green bits G0–G7, 8–15 the red bits R0–R7, 16–23 the blue
//! bits B0–B7. A pixel is lit where the pattern's level is ≥ ½.
//!
//! # File format `lamina.dlp-patterns/1` (TOML)
//! ```toml
//! format = "lamina.dlp-patterns/1"
//! controller = "dlpc350"
//! width = 912
//! height = 1140
//! [[pattern]]
//! image = 0
//! bit_plane = 0
//! kind = "checker"      # or "white"
//! pitch_px = 3
//! shift_px = [0, 0]
//! ```

use std::path::{Path, PathBuf};

use lamina_drivers::Pattern;
use serde::{Deserialize, Serialize};

use crate::codec::Controller;

/// Where one lamina pattern lives in the controller's flash.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StoredPattern {
    /// Flash image index.
    pub image_index: u8,
    /// 1-bit plane 0..=23 of that image.
    pub bit_plane: u8,
}

/// The map file's format tag.
pub const FORMAT: &str = "lamina.dlp-patterns/1";
/// The map's file name in a pattern directory.
pub const MAP_FILE: &str = "dlp-patterns.toml";
/// 1-bit planes per 24-bit image.
pub const PLANES_PER_IMAGE: usize = 24;
/// Flash images the map may name (the DLPC350's LUT indexes 0..=255).
pub const MAX_IMAGES: usize = 256;

/// What is wrong with a pattern map.
#[derive(Debug, thiserror::Error)]
pub enum MapError {
    /// The file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file is not a valid map.
    #[error("{path}: {message}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// The patterns cannot be stored.
    #[error("{0}")]
    Unstorable(String),
}

/// Where each pattern is stored on one controller.
#[derive(Clone, Debug, PartialEq)]
pub struct PatternMap {
    /// The controller the images are for.
    pub controller: Controller,
    /// Image width, px (the DMD's).
    pub width: u32,
    /// Image height, px.
    pub height: u32,
    /// Each pattern and where it is.
    pub entries: Vec<(Pattern, StoredPattern)>,
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct MapFile {
    format: String,
    controller: String,
    width: u32,
    height: u32,
    #[serde(default, rename = "pattern")]
    patterns: Vec<EntryFile>,
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct EntryFile {
    image: u8,
    bit_plane: u8,
    kind: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pitch_px: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    shift_px: Option<[i64; 2]>,
}

impl PatternMap {
    /// Assigns `patterns`, in order, to consecutive planes of images 0, 1, …
    /// of a `width`×`height` DMD. Black needs no plane (the LEDs go off) and
    /// is skipped, as are repeats; rasters cannot be stored by this tool.
    pub fn assign(
        controller: Controller,
        (width, height): (u32, u32),
        patterns: &[Pattern],
    ) -> Result<Self, MapError> {
        let mut entries: Vec<(Pattern, StoredPattern)> = Vec::new();
        for p in patterns {
            match p {
                Pattern::Black => continue,
                Pattern::Raster { .. } => {
                    return Err(MapError::Unstorable(format!(
                        "{}: only checkers and white can be stored by lamina",
                        p.describe()
                    )));
                }
                Pattern::Checker(lamina_drivers::CheckerPattern { .. }) | Pattern::White => {}
            }
            if entries.iter().any(|(q, _)| q == p) {
                continue;
            }
            let n = entries.len();
            if n / PLANES_PER_IMAGE >= MAX_IMAGES {
                return Err(MapError::Unstorable(format!(
                    "{} patterns need more than {MAX_IMAGES} flash images",
                    patterns.len()
                )));
            }
            entries.push((
                p.clone(),
                StoredPattern {
                    image_index: (n / PLANES_PER_IMAGE) as u8,
                    bit_plane: (n % PLANES_PER_IMAGE) as u8,
                },
            ));
        }
        Ok(Self {
            controller,
            width,
            height,
            entries,
        })
    }

    /// How many flash images the map uses.
    pub fn image_count(&self) -> usize {
        self.entries
            .iter()
            .map(|(_, s)| usize::from(s.image_index) + 1)
            .max()
            .unwrap_or(0)
    }

    /// Where `pattern` is stored.
    pub fn find(&self, pattern: &Pattern) -> Option<StoredPattern> {
        self.entries
            .iter()
            .find(|(p, _)| p == pattern)
            .map(|(_, s)| *s)
    }

    /// Image `index` as 24-bit RGB, row-major, 3 bytes a pixel.
    pub fn render_image(&self, index: u8) -> Vec<u8> {
        let (w, h) = (self.width as usize, self.height as usize);
        let mut rgb = vec![0u8; w * h * 3];
        for (pattern, stored) in self.entries.iter().filter(|(_, s)| s.image_index == index) {
            let (channel, bit) = plane_channel_bit(stored.bit_plane);
            for y in 0..h {
                for x in 0..w {
                    if pattern.level(x as u32, y as u32) >= 0.5 {
                        rgb[(y * w + x) * 3 + channel] |= 1 << bit;
                    }
                }
            }
        }
        rgb
    }

    /// Writes the map (`dlp-patterns.toml`) and its images
    /// (`image-NN.bmp`) into `dir`; returns the files written.
    pub fn save(&self, dir: &Path) -> Result<Vec<PathBuf>, MapError> {
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| MapError::Io { path, source }
        };
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let mut written = Vec::new();
        for index in 0..self.image_count() {
            let path = dir.join(image_file_name(index as u8));
            let rgb = self.render_image(index as u8);
            let img = image::RgbImage::from_raw(self.width, self.height, rgb)
                .expect("the buffer has width×height×3 bytes");
            img.save_with_format(&path, image::ImageFormat::Bmp)
                .map_err(|e| MapError::Invalid {
                    path: path.clone(),
                    message: format!("writing the BMP: {e}"),
                })?;
            written.push(path);
        }
        let path = dir.join(MAP_FILE);
        let text = toml::to_string(&self.to_file()).expect("the map serialises");
        let header = format!(
            "# Where each lamina pattern is stored in the {} flash: upload image-NN.bmp\n# as flash image NN with TI's GUI, then set [rig.dlp] patterns to this file.\n",
            self.controller.model()
        );
        std::fs::write(&path, header + &text).map_err(io(&path))?;
        written.push(path);
        Ok(written)
    }

    /// Reads a map written by [`save`](Self::save) (or by hand).
    pub fn load(path: &Path) -> Result<Self, MapError> {
        let text = std::fs::read_to_string(path).map_err(|source| MapError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let invalid = |message: String| MapError::Invalid {
            path: path.to_path_buf(),
            message,
        };
        let file: MapFile = toml::from_str(&text).map_err(|e| invalid(e.to_string()))?;
        if file.format != FORMAT {
            return Err(invalid(format!(
                "format '{}' is not {FORMAT}; write the map with `lamina dlp patterns`",
                file.format
            )));
        }
        let Some(controller) = Controller::from_backend(&file.controller) else {
            return Err(invalid(format!(
                "controller '{}' is neither dlpc350 nor dlpc900",
                file.controller
            )));
        };
        if file.width == 0 || file.height == 0 {
            return Err(invalid("width and height must be positive".into()));
        }
        let mut entries: Vec<(Pattern, StoredPattern)> = Vec::new();
        for (i, e) in file.patterns.iter().enumerate() {
            let at = format!(
                "pattern {} (image {}, plane {})",
                i + 1,
                e.image,
                e.bit_plane
            );
            if usize::from(e.bit_plane) >= PLANES_PER_IMAGE {
                return Err(invalid(format!("{at}: bit_plane must be 0..=23")));
            }
            let pattern = match (e.kind.as_str(), e.pitch_px, e.shift_px) {
                ("checker", Some(pitch_px), Some(shift_px)) if pitch_px >= 1 => {
                    Pattern::Checker(lamina_drivers::CheckerPattern { pitch_px, shift_px })
                }
                ("checker", _, _) => {
                    return Err(invalid(format!(
                        "{at}: a checker needs pitch_px ≥ 1 and shift_px = [x, y]"
                    )));
                }
                ("white", None, None) => Pattern::White,
                (kind, _, _) => {
                    return Err(invalid(format!(
                        "{at}: kind '{kind}' must be 'checker' (with pitch_px, shift_px) or 'white'"
                    )));
                }
            };
            let stored = StoredPattern {
                image_index: e.image,
                bit_plane: e.bit_plane,
            };
            if let Some((p, _)) = entries.iter().find(|(_, s)| *s == stored) {
                return Err(invalid(format!(
                    "{at}: that plane already holds {}",
                    p.describe()
                )));
            }
            if entries.iter().any(|(p, _)| *p == pattern) {
                return Err(invalid(format!(
                    "{at}: {} is listed twice",
                    pattern.describe()
                )));
            }
            entries.push((pattern, stored));
        }
        Ok(Self {
            controller,
            width: file.width,
            height: file.height,
            entries,
        })
    }

    fn to_file(&self) -> MapFile {
        MapFile {
            format: FORMAT.into(),
            controller: self.controller.backend().into(),
            width: self.width,
            height: self.height,
            patterns: self
                .entries
                .iter()
                .map(|(p, s)| {
                    let (kind, pitch_px, shift_px) = match p {
                        Pattern::Checker(lamina_drivers::CheckerPattern { pitch_px, shift_px }) => {
                            ("checker", Some(*pitch_px), Some(*shift_px))
                        }
                        _ => ("white", None, None),
                    };
                    EntryFile {
                        image: s.image_index,
                        bit_plane: s.bit_plane,
                        kind: kind.into(),
                        pitch_px,
                        shift_px,
                    }
                })
                .collect(),
        }
    }
}

/// `image-NN.bmp`.
pub fn image_file_name(index: u8) -> String {
    format!("image-{index:02}.bmp")
}

/// The RGB channel (0 R, 1 G, 2 B) and bit of bit plane `plane`: G0–G7,
/// R0–R7, B0–B7.
pub fn plane_channel_bit(plane: u8) -> (usize, u8) {
    match plane {
        0..=7 => (1, plane),
        8..=15 => (0, plane - 8),
        _ => (2, plane - 16),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn checkers() -> Vec<Pattern> {
        let mut v = vec![Pattern::Black, Pattern::White];
        for p in 3..=20u32 {
            for k in 0..3u32 {
                let s = (f64::from(k * p) / 3.0).round() as i64;
                v.push(Pattern::Checker(lamina_drivers::CheckerPattern {
                    pitch_px: p,
                    shift_px: [s, s],
                }));
            }
        }
        v
    }

    #[test]
    fn a_full_capture_fits_three_images() {
        let map = PatternMap::assign(Controller::Dlpc350, (912, 1140), &checkers()).unwrap();
        // White and 54 checkers; black needs no plane.
        assert_eq!(map.entries.len(), 55);
        assert_eq!(map.image_count(), 3);
        assert_eq!(
            map.find(&Pattern::White),
            Some(StoredPattern {
                image_index: 0,
                bit_plane: 0
            })
        );
        assert_eq!(map.entries[54].1.image_index, 2);
        assert_eq!(map.entries[54].1.bit_plane, 54 - 48);
        assert_eq!(map.find(&Pattern::Black), None);
    }

    #[test]
    fn the_saved_images_hold_each_pattern_in_its_plane() {
        let dir = tempfile::tempdir().unwrap();
        let patterns = checkers();
        let map = PatternMap::assign(Controller::Dlpc900, (64, 48), &patterns).unwrap();
        let written = map.save(dir.path()).unwrap();
        assert_eq!(written.len(), 4);
        let images: Vec<image::RgbImage> = (0..3u8)
            .map(|i| {
                image::open(dir.path().join(image_file_name(i)))
                    .unwrap()
                    .to_rgb8()
            })
            .collect();
        for (pattern, stored) in &map.entries {
            let (channel, bit) = plane_channel_bit(stored.bit_plane);
            let img = &images[usize::from(stored.image_index)];
            for y in 0..48 {
                for x in 0..64 {
                    let lit = img.get_pixel(x, y).0[channel] >> bit & 1 == 1;
                    assert_eq!(
                        lit,
                        pattern.level(x, y) >= 0.5,
                        "{} at ({x},{y})",
                        pattern.describe()
                    );
                }
            }
        }
        let loaded = PatternMap::load(&dir.path().join(MAP_FILE)).unwrap();
        assert_eq!(loaded, map);
    }

    #[test]
    fn plane_order_is_green_red_blue() {
        assert_eq!(plane_channel_bit(0), (1, 0));
        assert_eq!(plane_channel_bit(7), (1, 7));
        assert_eq!(plane_channel_bit(8), (0, 0));
        assert_eq!(plane_channel_bit(23), (2, 7));
    }

    #[test]
    fn bad_maps_name_the_entry() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.toml");
        let head = "format = \"lamina.dlp-patterns/1\"\ncontroller = \"dlpc350\"\nwidth = 912\nheight = 1140\n";
        for (body, needle) in [
            (
                "[[pattern]]\nimage = 0\nbit_plane = 24\nkind = \"white\"\n",
                "pattern 1 (image 0, plane 24): bit_plane must be 0..=23",
            ),
            (
                "[[pattern]]\nimage = 0\nbit_plane = 1\nkind = \"white\"\n[[pattern]]\nimage = 0\nbit_plane = 1\nkind = \"checker\"\npitch_px = 4\nshift_px = [0, 0]\n",
                "pattern 2 (image 0, plane 1): that plane already holds white",
            ),
            (
                "[[pattern]]\nimage = 0\nbit_plane = 1\nkind = \"checker\"\n",
                "a checker needs pitch_px",
            ),
        ] {
            std::fs::write(&path, format!("{head}{body}")).unwrap();
            let e = PatternMap::load(&path).unwrap_err().to_string();
            assert!(e.contains(needle), "{e}");
        }
        std::fs::write(&path, head.replace("/1", "/9")).unwrap();
        let e = PatternMap::load(&path).unwrap_err().to_string();
        assert!(e.contains("is not lamina.dlp-patterns/1"), "{e}");
    }
}
