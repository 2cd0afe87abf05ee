//! Where tile pixels come from: the [`TileSource`] trait the caller
//! implements (the daemon reads solved slices from disk one at a time), two
//! ready-made sources, and the crate's tile cache, which holds a tile only
//! while a pending step still needs it.

use std::collections::HashMap;
use std::sync::Arc;

use crate::error::{MosaicError, Result, TileSourceError};
use crate::image::Image;
use crate::layout::TileLayout;

/// Delivers the pixels of tile `index` (an index into the
/// [`TileLayout`]), one tile per call.
///
/// Registration and assembly ask for tiles in scan order and hold only
/// those still needed (about two rows of tiles), so a source that reads
/// each tile from disk on demand keeps the memory of a whole scan bounded.
/// Assembly asks for every tile exactly once; registration asks again.
pub trait TileSource {
    /// The tile's image; its size must be the layout's for that tile.
    fn tile(&self, index: usize) -> std::result::Result<Image, TileSourceError>;
}

impl<T: TileSource + ?Sized> TileSource for &T {
    fn tile(&self, index: usize) -> std::result::Result<Image, TileSourceError> {
        (**self).tile(index)
    }
}

/// Tiles held in memory (tests, small mosaics); each call clones one.
#[derive(Debug, Clone)]
pub struct InMemoryTiles {
    tiles: Vec<Image>,
}

impl InMemoryTiles {
    /// A source of these images, tile `i` being `tiles[i]`.
    pub fn new(tiles: Vec<Image>) -> Self {
        Self { tiles }
    }
}

impl TileSource for InMemoryTiles {
    fn tile(&self, index: usize) -> std::result::Result<Image, TileSourceError> {
        self.tiles
            .get(index)
            .cloned()
            .ok_or_else(|| format!("no tile {index}: the source holds {}", self.tiles.len()).into())
    }
}

/// A source backed by a closure, e.g. one that renders or loads tile `i`.
pub struct TileFn<F>(pub F);

impl<F> std::fmt::Debug for TileFn<F> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("TileFn")
    }
}

impl<F> TileSource for TileFn<F>
where
    F: Fn(usize) -> std::result::Result<Image, TileSourceError>,
{
    fn tile(&self, index: usize) -> std::result::Result<Image, TileSourceError> {
        (self.0)(index)
    }
}

/// Holds each tile from its first use to its last: the caller declares up
/// front how many times each tile will be [`release`](Self::release)d, and
/// a tile is dropped when that count reaches zero. With uses declared from
/// the real access pattern every tile is read exactly once.
pub(crate) struct TileCache<'a> {
    source: &'a dyn TileSource,
    layout: &'a TileLayout,
    loaded: HashMap<usize, Arc<Image>>,
    remaining_uses: Vec<u32>,
    reads: usize,
    peak_loaded: usize,
}

impl<'a> TileCache<'a> {
    pub(crate) fn new(
        source: &'a dyn TileSource,
        layout: &'a TileLayout,
        remaining_uses: Vec<u32>,
    ) -> Self {
        debug_assert_eq!(remaining_uses.len(), layout.len());
        Self {
            source,
            layout,
            loaded: HashMap::new(),
            remaining_uses,
            reads: 0,
            peak_loaded: 0,
        }
    }

    /// Tile `index`, read from the source if it is not held.
    pub(crate) fn get(&mut self, index: usize) -> Result<Arc<Image>> {
        if let Some(img) = self.loaded.get(&index) {
            return Ok(Arc::clone(img));
        }
        let img = self
            .source
            .tile(index)
            .map_err(|source| MosaicError::TileSource { index, source })?;
        self.reads += 1;
        let t = &self.layout.tiles()[index];
        if img.size() != (t.width, t.height) {
            return Err(MosaicError::TileSizeMismatch {
                index,
                expected: (t.width, t.height),
                got: img.size(),
            });
        }
        let img = Arc::new(img);
        self.loaded.insert(index, Arc::clone(&img));
        self.peak_loaded = self.peak_loaded.max(self.loaded.len());
        Ok(img)
    }

    /// One declared use of tile `index` is over; drops it after its last.
    pub(crate) fn release(&mut self, index: usize) {
        let uses = &mut self.remaining_uses[index];
        *uses = uses.saturating_sub(1);
        if *uses == 0 {
            self.loaded.remove(&index);
        }
    }

    /// How many tiles were read from the source so far.
    pub(crate) fn reads(&self) -> usize {
        self.reads
    }

    /// The most tiles held at once.
    pub(crate) fn peak_loaded(&self) -> usize {
        self.peak_loaded
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::layout::TileGeometry;
    use std::cell::Cell;

    fn layout(n: usize) -> TileLayout {
        TileLayout::new(
            (0..n)
                .map(|i| TileGeometry {
                    width: 2,
                    height: 2,
                    stage_x_mm: i as f64,
                    stage_y_mm: 0.0,
                })
                .collect(),
            1.0,
        )
        .unwrap()
    }

    #[test]
    fn holds_a_tile_until_its_last_use() {
        let reads = Cell::new(0);
        let src = TileFn(|_i| {
            reads.set(reads.get() + 1);
            Ok(Image::filled(2, 2, 1.0).unwrap())
        });
        let layout = layout(2);
        let mut cache = TileCache::new(&src, &layout, vec![2, 1]);
        cache.get(0).unwrap();
        cache.get(0).unwrap();
        cache.release(0);
        cache.get(0).unwrap();
        cache.release(0);
        assert_eq!(reads.get(), 1);
        cache.get(0).unwrap();
        assert_eq!(reads.get(), 2, "released after its last use, so read again");
        cache.get(1).unwrap();
        assert_eq!(cache.peak_loaded(), 2);
    }

    #[test]
    fn checks_the_tile_size() {
        let src = InMemoryTiles::new(vec![Image::filled(3, 2, 0.0).unwrap()]);
        let layout = layout(1);
        let mut cache = TileCache::new(&src, &layout, vec![1]);
        let e = cache.get(0).unwrap_err();
        assert_eq!(e.code(), "mosaic_tile_size_mismatch");
        let src = InMemoryTiles::new(vec![]);
        let mut cache = TileCache::new(&src, &layout, vec![1]);
        assert_eq!(cache.get(0).unwrap_err().code(), "mosaic_tile_source");
    }
}
