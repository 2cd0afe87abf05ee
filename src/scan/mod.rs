//! Unattended scanning of a painting section (issue 18): an XY stage steps
//! the rig across a region, every tile is captured and solved at the same
//! depths, and every slice is stitched into a mosaic.
//!
//! - [`plan`]: the request and its tile plan (serpentine grid of
//!   overlapping fields of view).
//!
//! Work in progress: the journal, the runner and the mosaics come next.

pub mod plan;
