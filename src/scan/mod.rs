//! Unattended scanning of a painting section (issue 18): an XY stage steps
//! the rig across a region, every tile is captured and solved at the same
//! depths, and every slice is stitched into a mosaic.
//!
//! - [`plan`]: the request and its tile plan (serpentine grid of
//!   overlapping fields of view);
//! - [`mosaic`]: the finished scan's slices stitched into OME-TIFF mosaics;
//! - [`align`]: whether two views of the painting line up (a resumed scan's
//!   check that the stage is back where it left off).
//!
//! The journal of tiles is the store's (`crate::store`, `scan_tiles`); the
//! runner is the sequencer's (`crate::sequencer::scan`).

pub mod align;
pub mod mosaic;
pub mod plan;

/// Where each scan's mosaics and registration report go, inside the data
/// directory: `scans/<id>/mosaics/`.
pub const SCANS_DIR: &str = "scans";
