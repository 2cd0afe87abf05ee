//! [`CaptureError`]: every way reading or writing a capture can fail, each with a
//! stable machine-readable [`code`](CaptureError::code) and an actionable
//! [`help`](CaptureError::help) text.

use std::path::PathBuf;

/// `Result` with [`CaptureError`] as the default error.
pub type Result<T, E = CaptureError> = std::result::Result<T, E>;

/// An error reading or writing a capture directory or a result file.
///
/// Every message names the file it is about. [`code`](Self::code) is stable
/// (snake_case, never renamed) for scripts and logs; [`help`](Self::help) says
/// what to do about it.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CaptureError {
    /// The manifest's `format` is neither [`FORMAT`](crate::FORMAT) nor
    /// [`FORMAT_RAW`](crate::FORMAT_RAW).
    #[error(
        "unsupported capture format '{found}': this lamina reads {} and {}",
        crate::FORMAT,
        crate::FORMAT_RAW
    )]
    UnsupportedFormat {
        /// The `format` string found in the manifest.
        found: String,
    },
    /// The manifest is not valid JSON, misses or misspells a field, or fails
    /// validation (sizes, pitches, file names).
    #[error("bad manifest {}: {reason}", path.display())]
    BadManifest {
        /// The manifest file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// A file named by the manifest (or the manifest itself) does not exist.
    #[error("missing file {}", path.display())]
    MissingFile {
        /// The missing file.
        path: PathBuf,
    },
    /// A frame or image file exists but cannot be decoded as a grayscale image.
    #[error("cannot read image {}: {reason}", path.display())]
    UnreadableFrame {
        /// The image file.
        path: PathBuf,
        /// Why it could not be decoded.
        reason: String,
    },
    /// An image does not have the size of the capture's projector grid.
    #[error(
        "{}: image is {}x{} but the capture is {}x{}",
        path.display(), got.0, got.1, expected.0, expected.1
    )]
    WrongSize {
        /// The image file.
        path: PathBuf,
        /// `(width, height)` the manifest declares.
        expected: (u32, u32),
        /// `(width, height)` of the image.
        got: (u32, u32),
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
    /// A frame index past the end of the manifest's frame list.
    #[error("no frame {index}: the capture has {count} frames")]
    NoSuchFrame {
        /// The requested index.
        index: usize,
        /// Number of frames in the manifest.
        count: usize,
    },
    /// A directory already holds a complete capture (`manifest.json`), which a
    /// writer refuses to overwrite.
    #[error("{} already holds a capture (manifest.json exists)", path.display())]
    AlreadyExists {
        /// The existing manifest.
        path: PathBuf,
    },
    /// Data handed to a writer cannot be written (empty plane, mismatched
    /// lengths, a size too large for the file format).
    #[error("cannot write {}: {reason}", path.display())]
    InvalidInput {
        /// The file that was to be written.
        path: PathBuf,
        /// What is wrong with the data.
        reason: String,
    },
}

/// A write that failed because the filesystem (or a quota) is full.
fn is_disk_full(e: &std::io::Error) -> bool {
    matches!(
        e.kind(),
        std::io::ErrorKind::StorageFull | std::io::ErrorKind::QuotaExceeded
    )
}

impl CaptureError {
    /// Stable snake_case identifier of the error kind.
    pub fn code(&self) -> &'static str {
        match self {
            Self::UnsupportedFormat { .. } => "capture_unsupported_format",
            Self::BadManifest { .. } => "capture_bad_manifest",
            Self::MissingFile { .. } => "capture_missing_file",
            Self::UnreadableFrame { .. } => "capture_unreadable_frame",
            Self::WrongSize { .. } => "capture_wrong_size",
            Self::Io { source, .. } if is_disk_full(source) => "disk_full",
            Self::Io { .. } => "capture_io",
            Self::NoSuchFrame { .. } => "capture_no_such_frame",
            Self::AlreadyExists { .. } => "capture_already_exists",
            Self::InvalidInput { .. } => "capture_invalid_input",
        }
    }

    /// What to do about it, in one or two sentences.
    pub fn help(&self) -> &'static str {
        match self {
            Self::UnsupportedFormat { .. } => {
                "The capture was written by a different version of lamina. Use a lamina that \
                 reads that format, or convert the capture to lamina.capture/1."
            }
            Self::BadManifest { .. } => {
                "Fix manifest.json as the reason says. Unknown fields are refused so that typos \
                 are caught; free-form data belongs under \"metadata\"."
            }
            Self::MissingFile { .. } => {
                "Check that the path points at a capture directory and that every file listed \
                 in manifest.json was copied along with it (paths are relative to the directory)."
            }
            Self::UnreadableFrame { .. } => {
                "Frames must be single-channel (grayscale) 8- or 16-bit PNG or TIFF, or 32-bit \
                 float TIFF. Re-export the file, or check that it was not truncated."
            }
            Self::WrongSize { .. } => {
                "Every frame must be on the projector grid given by the manifest's width and \
                 height. Warp or crop the camera images to the projector grid first."
            }
            Self::Io { source, .. } if is_disk_full(source) => {
                "The filesystem is full (or the user's quota used up). Free space on it or \
                 point the data directory elsewhere; what was written before stays whole."
            }
            Self::Io { .. } => {
                "Check that the path exists, that you have permission to read or write it, and \
                 that the disk is not full."
            }
            Self::NoSuchFrame { .. } => "Use a frame index below the number of frames.",
            Self::AlreadyExists { .. } => {
                "Write the new capture into an empty directory, or remove the old capture first."
            }
            Self::InvalidInput { .. } => {
                "This is a bug in the caller: pass a non-empty plane of the expected size and \
                 matching array lengths."
            }
        }
    }

    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            source,
        }
    }

    /// An I/O error on reading `path`, with `NotFound` turned into [`MissingFile`](Self::MissingFile).
    pub(crate) fn read(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        let path = path.into();
        if source.kind() == std::io::ErrorKind::NotFound {
            Self::MissingFile { path }
        } else {
            Self::Io { path, source }
        }
    }

    pub(crate) fn invalid(path: impl Into<PathBuf>, reason: impl Into<String>) -> Self {
        Self::InvalidInput {
            path: path.into(),
            reason: reason.into(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_full_disk_is_disk_full_not_an_io_error() {
        let full = |errno| CaptureError::Io {
            path: "frames/f.tiff".into(),
            source: std::io::Error::from_raw_os_error(errno),
        };
        // ENOSPC and EDQUOT (Linux).
        for errno in [28, 122] {
            assert_eq!(full(errno).code(), "disk_full", "errno {errno}");
            assert!(full(errno).help().contains("Free space"));
        }
        // EACCES stays what it was.
        assert_eq!(full(13).code(), "capture_io");
    }
}
