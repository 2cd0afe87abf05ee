//! Projector backends over HDMI/DVI (docs below).
#![doc = include_str!("../README.md")]

pub mod clock;
pub mod gamma;
#[cfg(any(feature = "kms", feature = "x11"))]
mod poll;
pub mod render;

#[cfg(feature = "kms")]
pub mod kms;
#[cfg(feature = "x11")]
pub mod x11;

#[cfg(feature = "kms")]
pub use kms::KmsFactory;
#[cfg(feature = "x11")]
pub use x11::X11Factory;
