//! # lamina-montecarlo
//!
//! A physics the solver did not write, for its tests (issues 19 and 22): the
//! depth PSFs of a scattering slab from a Monte Carlo photon transport, and
//! layered captures rendered with them.
//!
//! | module | paper | what it owns |
//! |---|---|---|
//! | [`transport`] | the RTE that Eq. 4 approximates | photon transport in a slab, Henyey–Greenstein scattering, radial tally |
//! | [`kernel`] | Eq. 5 (role of `h_d`) | the pixel PSF of a layer from the tally, FWHM, second moment |
//! | [`analytic`] | — | closed-form moments (Lewis; Fermi–Eyges) that check the transport |
//! | [`reference`] | — | a second, differently written Monte Carlo for cross-checks |
//! | [`render`] | Eq. 18–19 | captures of layered scenes with these PSFs, on a margin-padded domain |
//! | [`textures`] | §5.1 scenes | natural-looking test slices: 1/f noise, piecewise-smooth, disc over gravel |
//!
//! Nothing here uses the solver's PSF or forward model; from `lamina-solver`
//! it takes only the checker-pattern geometry, the plane type and the camera
//! noise. Lengths are in pixels; a layer at optical depth `T` lies at
//! `z = T/μs` px.

pub mod analytic;
pub mod kernel;
pub mod reference;
pub mod render;
pub mod textures;
pub mod transport;

pub use kernel::{KernelShape, MonteCarloPsf, PixelKernel, monte_carlo_psf};
pub use transport::{SlabMedium, SlabRun, SlabTally, simulate_slab};
