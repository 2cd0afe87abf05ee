//! Atomic file creation: write a temporary file in the destination's
//! directory, fsync it, rename it over the destination, fsync the
//! directory. A reader sees the old file (or none) or the complete new one,
//! never a prefix; on any failure, including a panic or an early return, the
//! temporary file is removed.

use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use crate::error::{MosaicError, Result};

/// A file being written under a temporary name next to its destination.
pub(crate) struct AtomicFile {
    destination: PathBuf,
    temporary: PathBuf,
    writer: Option<BufWriter<File>>,
}

impl AtomicFile {
    /// Creates the temporary file `.NAME.tmp-PID-N` in the destination's
    /// directory (which must exist).
    pub(crate) fn create(destination: &Path) -> Result<Self> {
        let name = destination.file_name().ok_or_else(|| {
            MosaicError::io(
                destination,
                std::io::Error::new(
                    std::io::ErrorKind::InvalidInput,
                    "the path has no file name",
                ),
            )
        })?;
        static COUNTER: AtomicU64 = AtomicU64::new(0);
        let temporary = parent_dir(destination).join(format!(
            ".{}.tmp-{}-{}",
            name.to_string_lossy(),
            std::process::id(),
            COUNTER.fetch_add(1, Ordering::Relaxed)
        ));
        let file = OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&temporary)
            .map_err(|e| MosaicError::io(&temporary, e))?;
        Ok(Self {
            destination: destination.to_path_buf(),
            temporary,
            writer: Some(BufWriter::with_capacity(1 << 20, file)),
        })
    }

    /// The buffered writer of the temporary file.
    pub(crate) fn writer(&mut self) -> &mut BufWriter<File> {
        self.writer.as_mut().expect("open until committed")
    }

    /// The temporary file's path (for error messages).
    pub(crate) fn temporary_path(&self) -> &Path {
        &self.temporary
    }

    /// Flush, fsync, rename over the destination, fsync the directory.
    pub(crate) fn commit(mut self) -> Result<()> {
        let writer = self.writer.take().expect("open until committed");
        let file = writer
            .into_inner()
            .map_err(|e| MosaicError::io(&self.temporary, e.into_error()))?;
        file.sync_all()
            .map_err(|e| MosaicError::io(&self.temporary, e))?;
        drop(file);
        std::fs::rename(&self.temporary, &self.destination)
            .map_err(|e| MosaicError::io(&self.destination, e))?;
        // The rename happened: nothing left to clean up.
        self.temporary = PathBuf::new();
        sync_dir(&parent_dir(&self.destination))
    }
}

impl Drop for AtomicFile {
    fn drop(&mut self) {
        if !self.temporary.as_os_str().is_empty() {
            self.writer = None;
            let _ = std::fs::remove_file(&self.temporary);
        }
    }
}

/// Write `bytes` to `destination` atomically.
pub(crate) fn write_bytes_atomically(destination: &Path, bytes: &[u8]) -> Result<()> {
    let mut file = AtomicFile::create(destination)?;
    let tmp = file.temporary_path().to_path_buf();
    file.writer()
        .write_all(bytes)
        .map_err(|e| MosaicError::io(tmp, e))?;
    file.commit()
}

fn parent_dir(path: &Path) -> PathBuf {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    }
}

/// fsync a directory, so that a rename in it is durable (a no-op where
/// directories cannot be opened).
fn sync_dir(dir: &Path) -> Result<()> {
    #[cfg(unix)]
    {
        File::open(dir)
            .and_then(|d| d.sync_all())
            .map_err(|e| MosaicError::io(dir, e))
    }
    #[cfg(not(unix))]
    {
        let _ = dir;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(dir: &Path) -> Vec<String> {
        let mut v: Vec<_> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        v.sort();
        v
    }

    #[test]
    fn commit_replaces_the_destination() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.bin");
        write_bytes_atomically(&p, b"first").unwrap();
        write_bytes_atomically(&p, b"second").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"second");
        assert_eq!(names(dir.path()), vec!["a.bin"]);
    }

    #[test]
    fn dropping_without_commit_leaves_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("b.bin");
        {
            let mut f = AtomicFile::create(&p).unwrap();
            f.writer().write_all(b"partial").unwrap();
        }
        assert!(names(dir.path()).is_empty());
    }

    #[test]
    fn a_missing_directory_is_an_io_error() {
        let dir = tempfile::tempdir().unwrap();
        let e = write_bytes_atomically(&dir.path().join("no/such/c.bin"), b"x").unwrap_err();
        assert_eq!(e.code(), "mosaic_io");
    }
}
