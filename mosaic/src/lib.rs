//! `lamina-mosaic`: stitching the tiles of an unattended scan into mosaics
//! a conservator opens in QuPath, Fiji/Bio-Formats or napari.
//!
//! It owns the geometry and pixels of stitching and nothing else: it knows
//! no devices, no daemon and no capture format. Its input is a
//! [`TileLayout`] (each tile's size and the stage position it was taken at,
//! in mm, plus the pixel size) and a [`TileSource`] that delivers tile `i`
//! as an [`Image`] (one channel of `f32`, row-major) on demand; its outputs
//! are a pyramidal OME-TIFF, an 8-bit PNG preview and a registration report
//! (JSON).
//!
//! # Algorithm
//!
//! | step | module | what | after |
//! |---|---|---|---|
//! | nominal placement | `layout` | stage mm / pixel size | — |
//! | pairwise registration | `register`, `phase` | phase correlation of each overlap strip (Hann window, zero padding, sub-pixel parabola); reject featureless overlaps, shifts beyond [`RegistrationParams::max_shift_mm`], correlation below [`RegistrationParams::min_correlation`] | ASHLAR `EdgeAligner` (Muhlich et al., *Bioinformatics* 38:4613, 2022); Kuglin & Hines 1975 |
//! | global fit | `fit` | weighted least squares over all accepted offsets, one tile anchored at its stage position; worst edges above [`RegistrationParams::max_residual_px`] dropped and refitted; unconnected tiles placed by an affine stage model | Fiji Stitching / MIST global optimisation; ASHLAR `fit_model` |
//! | assembly | `assemble` | feather (distance-product) blending with bilinear sub-pixel placement, band by band; every tile read once | Preibisch et al., *Bioinformatics* 25:1463, 2009 (linear blending) |
//! | pyramid | `pyramid` | 2 x 2 means of covered samples, streamed, halving until one tile | — |
//! | file | `ome_tiff` | BigTIFF, 512-px deflate tiles, float32, SubIFD levels, OME-XML 2016-06 | OME-TIFF specification "Sub-resolutions"; ASHLAR `PyramidWriter` |
//!
//! Register once on one robust image per tile (e.g. the direct component
//! or the shallowest slice) and reuse the [`Placement`] for every depth
//! slice with [`write_mosaic`]: all slices of a tile share its geometry.
//! [`stitch`] does registration, one mosaic and the report in one call.
//!
//! Stage and image axes are taken to coincide (stage `x` along image
//! columns, stage `y` along rows, downwards); a rig whose camera is mirrored
//! or rotated against the stage converts its positions before building the
//! layout.
//!
//! # Threads
//!
//! Every call blocks the calling thread, which is the only one that calls
//! the [`TileSource`] (so it need not be `Sync`). Blending a band, reducing
//! it and deflating its TIFF tiles run on rayon's global pool.
//!
//! # Memory
//!
//! Nothing holds a whole mosaic level. Registration holds the tiles of
//! about two scan rows; assembly one band of `tile_size` rows at full width
//! per level being filled plus the tiles that band touches; the preview
//! one level of at most [`WriteOptions::preview_max_side`] per side.
//! `cargo bench -p lamina-mosaic --bench mosaic_20x20` measures a 20 x 20
//! scan of 512² tiles.
//!
//! # The OME-TIFF
//!
//! One float32 plane (`SizeC = SizeZ = SizeT = 1`, `DimensionOrder =
//! XYZCT`), the full resolution in the first IFD with the OME-XML in its
//! `ImageDescription` (`PhysicalSizeX/Y` in `mm`, the mosaic's stage
//! position as the `Plane`'s `PositionX/Y`), every reduced level in a
//! SubIFD with `NewSubfileType` = 1, BigTIFF, tiles of
//! [`WriteOptions::tile_size`] (512) px. Samples are float32, as the solver
//! produces them: uint16 would need a per-mosaic scale and offset that no
//! viewer applies, and clip negative values. Tiles are Adobe-deflated
//! without a predictor: Bio-Formats (QuPath, Fiji) undoes only the
//! horizontal predictor, which TIFF does not define for IEEE floats.
//! Pixels no tile covers hold [`WriteOptions::fill_value`].
//! Every file is written atomically (temporary file in the same directory,
//! fsync, rename, fsync of the directory), so a crash or an unreadable tile
//! never leaves a partial mosaic.
//!
//! # Errors
//!
//! [`MosaicError`], each variant with a stable [`code`](MosaicError::code)
//! and a [`help`](MosaicError::help) text.

mod assemble;
mod atomic;
mod error;
mod fit;
mod image;
mod layout;
mod ome_tiff;
mod phase;
mod preview;
mod pyramid;
mod reader;
mod register;
mod source;
mod writer;

pub use assemble::{AssembledMosaic, assemble_in_memory};
pub use error::{MosaicError, Result, TileSourceError};
pub use fit::{StageModel, StageModelKind, TilePlacedBy};
pub use image::Image;
pub use layout::{MAX_MOSAIC_SIDE, MosaicGeometry, Placement, TileGeometry, TileLayout};
pub use ome_tiff::Deflate;
pub use pyramid::downsample_2x2;
pub use reader::{PyramidLevel, PyramidReader};
pub use register::{
    OverlapReport, OverlapStatus, REPORT_FORMAT, Registration, RegistrationParams,
    RegistrationReport, TileReport, register,
};
pub use source::{InMemoryTiles, TileFn, TileSource};
pub use writer::{
    MosaicOutputs, MosaicSummary, PreviewSummary, StitchOutputs, Stitched, WriteOptions, stitch,
    write_mosaic,
};
