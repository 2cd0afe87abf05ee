//! Radiometric response: a projector ramp (uniform levels at a fixed
//! exposure) and a camera ramp (white at increasing exposures). The method
//! assumes light adds linearly (Eq. 1–3, 6): the projector's levels must be
//! linear in emitted light (gamma 1) and the camera must not saturate at the
//! capture exposure. [`analyse`] fits both and says what is wrong.

use serde::{Deserialize, Serialize};

/// One point of the projector ramp.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ProjectorPoint {
    /// Projector level, 0..=1.
    pub level: f64,
    /// Mean camera signal above black, ADU.
    pub signal_adu: f64,
}

/// One point of the camera ramp.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraPoint {
    /// Exposure, µs.
    pub exposure_us: u32,
    /// Mean camera signal above black, ADU.
    pub signal_adu: f64,
    /// Fraction of pixels at the ADC's full scale.
    pub saturated_fraction: f64,
}

/// Limits the report checks against.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ResponseLimits {
    /// Largest |γ − 1| accepted.
    pub gamma_tolerance: f64,
    /// Largest fraction of saturated pixels accepted at the capture exposure.
    pub max_saturated_fraction: f64,
    /// Largest RMS deviation from a straight line, relative to full signal.
    pub max_nonlinearity: f64,
}

impl Default for ResponseLimits {
    fn default() -> Self {
        Self {
            gamma_tolerance: 0.05,
            max_saturated_fraction: 0.001,
            max_nonlinearity: 0.02,
        }
    }
}

/// What the ramps show.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ResponseReport {
    /// Fitted projector gamma (signal ∝ level^γ); 1 is linear.
    pub projector_gamma: f64,
    /// RMS deviation of the projector ramp from a line through 0, relative.
    pub projector_nonlinearity: f64,
    /// RMS deviation of the camera ramp (unsaturated points) from a line
    /// through 0, relative.
    pub camera_nonlinearity: f64,
    /// Saturated fraction at the capture exposure.
    pub saturated_fraction: f64,
    /// The capture exposure checked, µs.
    pub capture_exposure_us: u32,
    /// The projector ramp.
    pub projector: Vec<ProjectorPoint>,
    /// The camera ramp.
    pub camera: Vec<CameraPoint>,
    /// One line per problem found; empty when the rig is linear.
    pub warnings: Vec<String>,
}

fn line_through_zero(xy: &[(f64, f64)]) -> (f64, f64) {
    let sxy: f64 = xy.iter().map(|(x, y)| x * y).sum();
    let sxx: f64 = xy.iter().map(|(x, _)| x * x).sum();
    let k = if sxx > 0.0 { sxy / sxx } else { 0.0 };
    let full = xy
        .iter()
        .map(|(_, y)| y.abs())
        .fold(0.0, f64::max)
        .max(1e-12);
    let rms = (xy.iter().map(|(x, y)| (y - k * x).powi(2)).sum::<f64>() / xy.len().max(1) as f64)
        .sqrt()
        / full;
    (k, rms)
}

/// Fits the ramps; `saturated_fraction` is measured under white at the
/// capture exposure.
pub fn analyse(
    projector: Vec<ProjectorPoint>,
    camera: Vec<CameraPoint>,
    capture_exposure_us: u32,
    saturated_fraction: f64,
    limits: &ResponseLimits,
) -> ResponseReport {
    let full = projector
        .iter()
        .map(|p| p.signal_adu)
        .fold(0.0, f64::max)
        .max(1e-12);
    // γ from log(signal/full) = γ·log(level) over the levels ≥ 0.1 whose
    // signal stands out of the noise.
    let pts: Vec<(f64, f64)> = projector
        .iter()
        .filter(|p| p.level >= 0.1 && p.level < 1.0 && p.signal_adu > 1e-3 * full)
        .map(|p| (p.level.ln(), (p.signal_adu / full).ln()))
        .collect();
    let (gamma, _) = line_through_zero(&pts);
    let (_, projector_nonlinearity) = line_through_zero(
        &projector
            .iter()
            .map(|p| (p.level, p.signal_adu))
            .collect::<Vec<_>>(),
    );
    let unsaturated: Vec<(f64, f64)> = camera
        .iter()
        .filter(|c| c.saturated_fraction < limits.max_saturated_fraction)
        .map(|c| (f64::from(c.exposure_us), c.signal_adu))
        .collect();
    let (_, camera_nonlinearity) = line_through_zero(&unsaturated);
    let mut warnings = Vec::new();
    if (gamma - 1.0).abs() > limits.gamma_tolerance {
        warnings.push(format!(
            "projector gamma is {gamma:.2}, not 1: set the projector to a linear (gamma 1.0) mode, or the separation of direct and global light is biased"
        ));
    }
    if projector_nonlinearity > limits.max_nonlinearity {
        warnings.push(format!(
            "projector response deviates from a line by {:.1}% RMS",
            100.0 * projector_nonlinearity
        ));
    }
    if camera_nonlinearity > limits.max_nonlinearity {
        warnings.push(format!(
            "camera response deviates from a line by {:.1}% RMS below saturation",
            100.0 * camera_nonlinearity
        ));
    }
    if saturated_fraction > limits.max_saturated_fraction {
        warnings.push(format!(
            "{:.2}% of the camera pixels saturate under white at {} µs: lower the exposure or the gain",
            100.0 * saturated_fraction,
            capture_exposure_us
        ));
    }
    ResponseReport {
        projector_gamma: gamma,
        projector_nonlinearity,
        camera_nonlinearity,
        saturated_fraction,
        capture_exposure_us,
        projector,
        camera,
        warnings,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ramp(gamma: f64) -> Vec<ProjectorPoint> {
        (0..=10)
            .map(|k| {
                let level = f64::from(k) / 10.0;
                ProjectorPoint {
                    level,
                    signal_adu: 3000.0 * level.powf(gamma),
                }
            })
            .collect()
    }

    #[test]
    fn linear_rig_has_no_warnings_and_gamma_is_measured() {
        let cam: Vec<CameraPoint> = [1000, 2000, 4000]
            .iter()
            .map(|&e| CameraPoint {
                exposure_us: e,
                signal_adu: f64::from(e) * 0.5,
                saturated_fraction: 0.0,
            })
            .collect();
        let r = analyse(
            ramp(1.0),
            cam.clone(),
            4000,
            0.0,
            &ResponseLimits::default(),
        );
        assert!((r.projector_gamma - 1.0).abs() < 1e-9);
        assert!(r.warnings.is_empty(), "{:?}", r.warnings);
        let r = analyse(
            ramp(2.2),
            cam.clone(),
            4000,
            0.0,
            &ResponseLimits::default(),
        );
        assert!((r.projector_gamma - 2.2).abs() < 1e-6);
        assert!(r.warnings.iter().any(|w| w.contains("gamma")));
        let r = analyse(ramp(1.0), cam, 4000, 0.2, &ResponseLimits::default());
        assert!(r.warnings.iter().any(|w| w.contains("saturate")));
    }
}
