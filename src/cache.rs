//! The on-disk cache of ratio matrices (Eq. 14), keyed by the SHA-256 of their
//! inputs. Lives in `$LAMINA_CACHE_DIR`, else `$XDG_CACHE_HOME/lamina`, else
//! `~/.cache/lamina`. A damaged entry is ignored and recomputed; a cache that
//! cannot be written only costs time (logged), never a failed solve.

use std::path::PathBuf;

use lamina_solver::ratio::RatioStore;

/// Magic of a cache file: `LAMINARATIO1`, then rows and cols as u64 LE, then f64 LE values.
const MAGIC: &[u8; 12] = b"LAMINARATIO1";

/// A directory of cached ratio matrices.
#[derive(Debug, Clone)]
pub struct DiskRatioStore {
    dir: Option<PathBuf>,
}

impl DiskRatioStore {
    /// The default cache directory (or none, when `disabled`).
    pub fn new(disabled: bool) -> Self {
        if disabled {
            return Self { dir: None };
        }
        let dir = std::env::var_os("LAMINA_CACHE_DIR")
            .map(PathBuf::from)
            .or_else(|| std::env::var_os("XDG_CACHE_HOME").map(|d| PathBuf::from(d).join("lamina")))
            .or_else(|| {
                std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache").join("lamina"))
            });
        Self {
            dir: dir.map(|d| d.join("ratio")),
        }
    }

    fn path(&self, key: &str) -> Option<PathBuf> {
        self.dir.as_ref().map(|d| d.join(format!("{key}.bin")))
    }
}

impl RatioStore for DiskRatioStore {
    fn load(&self, key: &str, rows: usize, cols: usize) -> Option<Vec<f64>> {
        let bytes = std::fs::read(self.path(key)?).ok()?;
        if bytes.len() != 12 + 16 + 8 * rows * cols || &bytes[..12] != MAGIC {
            tracing::warn!(key, "ignoring a damaged ratio cache entry");
            return None;
        }
        let r = u64::from_le_bytes(bytes[12..20].try_into().ok()?) as usize;
        let c = u64::from_le_bytes(bytes[20..28].try_into().ok()?) as usize;
        if (r, c) != (rows, cols) {
            return None;
        }
        Some(
            bytes[28..]
                .chunks_exact(8)
                .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")))
                .collect(),
        )
    }

    fn store(&self, key: &str, rows: usize, cols: usize, values: &[f64]) {
        let Some(path) = self.path(key) else { return };
        let mut bytes = Vec::with_capacity(28 + 8 * values.len());
        bytes.extend_from_slice(MAGIC);
        bytes.extend_from_slice(&(rows as u64).to_le_bytes());
        bytes.extend_from_slice(&(cols as u64).to_le_bytes());
        values
            .iter()
            .for_each(|v| bytes.extend_from_slice(&v.to_le_bytes()));
        let result = path
            .parent()
            .map(std::fs::create_dir_all)
            .unwrap_or(Ok(()))
            .and_then(|_| lamina_capture::write_atomic(&path, &bytes));
        if let Err(e) = result {
            tracing::warn!(path = %path.display(), error = %e, "could not write the ratio cache");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_damage_is_ignored() {
        let dir = tempfile::tempdir().unwrap();
        let store = DiskRatioStore {
            dir: Some(dir.path().join("ratio")),
        };
        store.store("abc", 2, 3, &[1.0, 2.0, 3.0, 4.0, 5.0, 6.5]);
        assert_eq!(
            store.load("abc", 2, 3).unwrap(),
            vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.5]
        );
        assert!(store.load("abc", 3, 2).is_none());
        let p = dir.path().join("ratio/abc.bin");
        let mut b = std::fs::read(&p).unwrap();
        b.truncate(b.len() - 3);
        std::fs::write(&p, b).unwrap();
        assert!(store.load("abc", 2, 3).is_none());
    }
}
