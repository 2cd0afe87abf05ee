//! [`MosaicError`]: every way registering or writing a mosaic can fail, each
//! with a stable machine-readable [`code`](MosaicError::code) and an
//! actionable [`help`](MosaicError::help) text.

use std::path::PathBuf;

/// `Result` with [`MosaicError`] as the default error.
pub type Result<T, E = MosaicError> = std::result::Result<T, E>;

/// What a [`TileSource`](crate::TileSource) returns when it cannot deliver a
/// tile: any error of the caller's (a capture that cannot be read, a missing
/// file), kept as the [`source`](std::error::Error::source) of
/// [`MosaicError::TileSource`].
pub type TileSourceError = Box<dyn std::error::Error + Send + Sync + 'static>;

/// An error registering tiles or writing a mosaic.
///
/// [`code`](Self::code) is stable (snake_case, never renamed) for scripts
/// and logs; [`help`](Self::help) says what to do about it. Every message
/// about a file names it.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum MosaicError {
    /// The tile layout cannot be stitched: no tiles, a zero-sized tile, a
    /// non-finite stage position or pixel size, a placement of another
    /// length than the layout.
    #[error("invalid tile layout: {reason}")]
    InvalidLayout {
        /// What is wrong with it.
        reason: String,
    },
    /// A registration or writing parameter is out of range.
    #[error("invalid parameter {name}: {reason}")]
    InvalidParameter {
        /// The parameter's field name.
        name: &'static str,
        /// What is wrong with its value.
        reason: String,
    },
    /// An image's pixel buffer does not have `width * height` samples.
    #[error("invalid image: {reason}")]
    InvalidImage {
        /// What is wrong with it.
        reason: String,
    },
    /// The tile source could not deliver a tile.
    #[error("cannot read tile {index}: {source}")]
    TileSource {
        /// The tile's index in the layout.
        index: usize,
        /// The source's own error.
        #[source]
        source: TileSourceError,
    },
    /// A tile delivered by the source does not have the size the layout
    /// declares for it.
    #[error(
        "tile {index} is {}x{} but the layout says {}x{}",
        got.0, got.1, expected.0, expected.1
    )]
    TileSizeMismatch {
        /// The tile's index in the layout.
        index: usize,
        /// `(width, height)` in the layout.
        expected: (u32, u32),
        /// `(width, height)` of the delivered image.
        got: (u32, u32),
    },
    /// The mosaic's pixel size exceeds what this writer supports.
    #[error("a mosaic of {width}x{height} pixels is too large: {reason}")]
    TooLarge {
        /// Mosaic width in pixels.
        width: u64,
        /// Mosaic height in pixels.
        height: u64,
        /// Which limit it exceeds.
        reason: String,
    },
    /// An operating-system error on a file or directory.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// The TIFF encoder failed.
    #[error("{}: TIFF encoding failed: {source}", path.display())]
    Tiff {
        /// The file being written.
        path: PathBuf,
        /// The `tiff` crate's error.
        #[source]
        source: tiff::TiffError,
    },
    /// The PNG preview could not be encoded.
    #[error("{}: PNG encoding failed: {source}", path.display())]
    Png {
        /// The file being written.
        path: PathBuf,
        /// The `image` crate's error.
        #[source]
        source: image::ImageError,
    },
    /// The registration report could not be serialised.
    #[error("{}: cannot serialise the registration report: {source}", path.display())]
    Report {
        /// The file being written.
        path: PathBuf,
        /// The serialiser's error.
        #[source]
        source: serde_json::Error,
    },
    /// An internal consistency check failed (a bug in lamina-mosaic).
    #[error("{}: cannot read the mosaic ({reason})", path.display())]
    Unreadable {
        /// The file.
        path: std::path::PathBuf,
        /// What failed.
        reason: String,
    },

    #[error("no such {what}")]
    OutOfRange {
        /// What was asked for, and what there is.
        what: String,
    },

    #[error("internal error: {reason}")]
    Internal {
        /// Which check failed.
        reason: String,
    },
}

impl MosaicError {
    /// Stable snake_case identifier of the error kind.
    pub fn code(&self) -> &'static str {
        match self {
            Self::InvalidLayout { .. } => "mosaic_invalid_layout",
            Self::InvalidParameter { .. } => "mosaic_invalid_parameter",
            Self::InvalidImage { .. } => "mosaic_invalid_image",
            Self::TileSource { .. } => "mosaic_tile_source",
            Self::TileSizeMismatch { .. } => "mosaic_tile_size_mismatch",
            Self::TooLarge { .. } => "mosaic_too_large",
            Self::Io { .. } => "mosaic_io",
            Self::Tiff { .. } => "mosaic_tiff",
            Self::Png { .. } => "mosaic_png",
            Self::Report { .. } => "mosaic_report",
            Self::Unreadable { .. } => "mosaic_unreadable",
            Self::OutOfRange { .. } => "mosaic_out_of_range",
            Self::Internal { .. } => "mosaic_internal",
        }
    }

    /// What to do about it, in one or two sentences.
    pub fn help(&self) -> &'static str {
        match self {
            Self::InvalidLayout { .. } => {
                "Pass at least one tile, each with a non-zero width and height and finite stage \
                 coordinates, a positive pixel size, and one placement per tile."
            }
            Self::InvalidParameter { .. } => {
                "Use a value in the documented range (see RegistrationParams and WriteOptions); \
                 the defaults suit a scan with 10-25 % overlap."
            }
            Self::InvalidImage { .. } => {
                "This is a bug in the caller: an image needs exactly width * height samples, \
                 row-major."
            }
            Self::TileSource { .. } => {
                "Check that the tile's capture or slice file exists and is readable; the source's \
                 own error says more. The mosaic can be rebuilt once the tile is back."
            }
            Self::TileSizeMismatch { .. } => {
                "Every tile must have the size the layout declares for it: solve all tiles of a \
                 scan on the same grid, or fix the layout."
            }
            Self::TooLarge { .. } => {
                "Split the region into several mosaics, or stitch a coarser slice."
            }
            Self::Io { .. } => {
                "Check that the output directory exists and is writable and that the disk is not \
                 full; nothing was left at the destination."
            }
            Self::Tiff { .. } | Self::Png { .. } | Self::Report { .. } => {
                "Encoding failed, which usually follows a write error: check the disk. Nothing was \
                 left at the destination."
            }
            Self::Unreadable { .. } => {
                "The file is not a mosaic lamina wrote, or it is damaged; the tiles' own results \
                 are in the scan's capture directories."
            }
            Self::OutOfRange { .. } => {
                "Ask for a level and tile the mosaic has: its levels and their tile counts are in \
                 the pyramid description."
            }
            Self::Internal { .. } => {
                "This is a bug in lamina-mosaic: report it with the tile layout that triggers it."
            }
        }
    }

    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            source,
        }
    }

    pub(crate) fn tiff(path: impl Into<PathBuf>, source: tiff::TiffError) -> Self {
        Self::Tiff {
            path: path.into(),
            source,
        }
    }

    pub(crate) fn parameter(name: &'static str, reason: impl Into<String>) -> Self {
        Self::InvalidParameter {
            name,
            reason: reason.into(),
        }
    }

    pub(crate) fn layout(reason: impl Into<String>) -> Self {
        Self::InvalidLayout {
            reason: reason.into(),
        }
    }

    pub(crate) fn internal(reason: impl Into<String>) -> Self {
        Self::Internal {
            reason: reason.into(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn errors_cross_threads() {
        fn send_sync<T: Send + Sync + 'static>() {}
        send_sync::<MosaicError>();
    }

    #[test]
    fn codes_are_distinct_and_prefixed() {
        let errors = [
            MosaicError::layout("x"),
            MosaicError::parameter("p", "x"),
            MosaicError::InvalidImage { reason: "x".into() },
            MosaicError::TileSource {
                index: 0,
                source: "x".into(),
            },
            MosaicError::TileSizeMismatch {
                index: 0,
                expected: (1, 1),
                got: (2, 2),
            },
            MosaicError::TooLarge {
                width: 1,
                height: 1,
                reason: "x".into(),
            },
            MosaicError::io("/x", std::io::Error::other("x")),
            MosaicError::tiff("/x", tiff::TiffError::LimitsExceeded),
            MosaicError::Png {
                path: "/x".into(),
                source: image::ImageError::IoError(std::io::Error::other("x")),
            },
            MosaicError::Report {
                path: "/x".into(),
                source: serde_json::from_str::<u8>("x").unwrap_err(),
            },
            MosaicError::internal("x"),
        ];
        let mut codes: Vec<_> = errors.iter().map(MosaicError::code).collect();
        assert!(codes.iter().all(|c| c.starts_with("mosaic_")));
        assert!(errors.iter().all(|e| !e.help().is_empty()));
        codes.sort_unstable();
        codes.dedup();
        assert_eq!(codes.len(), errors.len());
    }
}
