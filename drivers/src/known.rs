//! [`KnownScene`]: what a camera knows it is looking at, when it knows.
//!
//! A real camera in front of a painting knows nothing of the layers inside
//! it, and reports nothing ([`crate::Camera::known_scene`] is `None`). A
//! camera whose scene is known, the simulated rig's, or one in front of a
//! manufactured phantom with measured layers, reports the medium and the
//! layers; the daemon records them in the capture's manifest as its ground
//! truth, so that the slices can be scored against them. The daemon treats
//! both the same: it does not know which kind of camera it has.

use serde::{Deserialize, Serialize};

/// The scattering medium of a known scene, in the solver's terms (Eq. 4 of
/// Tanaka et al.): forward-scattering `q`, extinction `σ` per projector
/// pixel, the PSF disc radius, and whether kernels are scaled to unit sum.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct KnownMedium {
    /// Forward-scattering parameter `q`, in (−1, 1).
    pub q: f64,
    /// Extinction per projector pixel, 1/px.
    pub sigma_per_px: f64,
    /// Radius of the sampled kernel disc, px.
    pub psf_radius_px: usize,
    /// Kernels scaled so their samples sum to 1 (else raw Eq. 4 values).
    pub unit_sum: bool,
}

/// One layer of a known scene: its optical depth and radiance on the
/// projector grid.
#[derive(Clone, Debug, PartialEq)]
pub struct KnownLayer {
    /// Optical depth `T` of the layer.
    pub depth_t: f64,
    /// Grid width, px.
    pub width: usize,
    /// Grid height, px.
    pub height: usize,
    /// Row-major radiance, `width × height`.
    pub radiance: Vec<f32>,
}

/// What a camera knows about the scene in front of it.
#[derive(Clone, Debug, PartialEq)]
pub struct KnownScene {
    /// The medium the layers are embedded in.
    pub medium: KnownMedium,
    /// The layers, top first.
    pub layers: Vec<KnownLayer>,
}
