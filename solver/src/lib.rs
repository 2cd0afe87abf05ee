//! # lamina-solver
//!
//! The pure numerics of multi-frequency illumination (Tanaka et al., "Recovering
//! Inner Slices of Translucent Objects by Multi-frequency Illumination", CVPR 2015).
//! No I/O, no devices: planes of pixels in, planes of pixels out.
//!
//! One module per equation of the paper:
//!
//! | module | paper | what it owns |
//! |---|---|---|
//! | [`psf`] | Eq. 4–5 | the RTE series and the depth-dependent PSF `h_T`, with a kernel cache; a core-tail PSF family for media that are not Eq. 4 |
//! | [`medium_fit`] | beyond (Eq. 19) | the medium's PSF family and parameters fitted from the capture by the depth search's misfit |
//! | [`pattern`] | §5 | checker patterns, their shifts and the phase schemes |
//! | [`forward`] | Eq. 18–19 | the image-formation model, FFT convolutions with mirror padding |
//! | [`separate`] | Eq. 6 | streaming direct/global separation per pitch |
//! | [`ratio`] | Eq. 14 | the direct-component ratio matrix `A` |
//! | [`lasso`] | Eq. 15 | exact non-negative lasso per pixel |
//! | [`select`] | Eq. 16 | informative depths: the paper's counting, and a model-based search |
//! | [`recover`] | Eq. 17 | slice recovery by (non-negative) least squares |
//! | [`model`] | Eq. 19 | model-based inversion: slices fitted to all frames at once |
//! | [`thickness`] | §5.2 | patch-based Eq. 16, a relative thickness map |
//! | [`metrics`] | §5.1 | ZNCC |
//!
//! Conventions (fixed so that captures from other tools line up): depth is an
//! optical depth `T`; `σ` [1/px] sets the lateral scale, `d = T/σ` px. Images are
//! row-major `f32` planes, `x` right, `y` down, origin at the top-left pixel.

pub mod error;
pub mod experiments;
pub mod fft;
pub mod forward;
pub mod lasso;
pub mod medium_fit;
pub mod metrics;
pub mod model;
pub mod pattern;
pub mod pipeline;
pub mod plane;
pub mod psf;
pub mod ratio;
pub mod recover;
pub mod select;
pub mod separate;
pub mod simulate;
pub mod textures;
pub mod thickness;

pub use error::{Result, SolverError};
pub use plane::Plane;
pub use psf::{CoreTailPsf, Medium, PsfFamily, PsfNormalization};
