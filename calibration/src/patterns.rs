//! Structured light for alignment: the Gray-code and phase-shift patterns
//! along both projector axes (each Gray bit with its inverse), and their
//! decoding into a sub-pixel projector coordinate per camera pixel, with
//! shadow and low-contrast masks.
//!
//! # Coordinates
//! Continuous pixel coordinates everywhere: pixel `i` covers `[i, i + 1)`,
//! its centre is `i + 0.5`; `x` right, `y` down. Both the camera and the
//! projector use this convention.
//!
//! # Code
//! * Phase shift: `steps` sinusoids of period `period_px`,
//!   `I_k(x) = ½ + ½·cos(2π·x/P − 2πk/N)` at the pixel centre `x`. The
//!   decoded phase gives `x mod P` to a small fraction of a pixel; a
//!   symmetric blur (lens, or subsurface scattering, Eq. 4–5) lowers the
//!   contrast but does not move the phase.
//! * Gray code: the period index comes from a reflected Gray code of the
//!   coarse cell `⌊x / (P/4)⌋`, one pattern and its inverse per bit, decoded
//!   by comparing the two (no threshold to tune). A cell boundary may decode
//!   one cell off; unwrapping tolerates that, because it only needs the
//!   coarse coordinate to within `P/2` (two cells).
//! * Plus one white and one black frame, for the shadow mask.

use lamina_solver::Plane;
use serde::{Deserialize, Serialize};

use crate::error::{CalibrationError, Result};

/// A projector axis.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Axis {
    /// Columns (`x`).
    X,
    /// Rows (`y`).
    Y,
}

/// What one calibration pattern encodes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum CodeKind {
    /// All white (full on).
    White,
    /// All black.
    Black,
    /// Gray-code bit `bit` (0 = most significant), or its inverse.
    Gray {
        /// Axis.
        axis: Axis,
        /// Bit, most significant first.
        bit: u32,
        /// The inverse of the bit pattern.
        inverted: bool,
    },
    /// Phase step `step` of `steps`.
    Phase {
        /// Axis.
        axis: Axis,
        /// Step `k`.
        step: u32,
    },
}

/// How the alignment patterns are built.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CodeOptions {
    /// Period of the phase-shift sinusoids, projector px (≥ 8, a multiple of 4).
    pub period_px: u32,
    /// Phase steps per axis (≥ 3).
    pub steps: u32,
    /// A camera pixel is in shadow when its white − black contrast is below
    /// this fraction of the image's bright (99th percentile) contrast.
    pub shadow_fraction: f64,
    /// A pixel has low contrast when the sinusoid's decoded amplitude is
    /// below this fraction of its white − black contrast.
    pub min_modulation: f64,
}

impl Default for CodeOptions {
    fn default() -> Self {
        Self {
            period_px: 16,
            steps: 6,
            shadow_fraction: 0.15,
            min_modulation: 0.15,
        }
    }
}

impl CodeOptions {
    /// Checks the ranges.
    pub fn validate(&self) -> Result<()> {
        if self.period_px < 8 || !self.period_px.is_multiple_of(4) || self.period_px > 1024 {
            return Err(CalibrationError::InvalidParameter(format!(
                "period_px {} must be a multiple of 4 in 8..=1024",
                self.period_px
            )));
        }
        if !(3..=32).contains(&self.steps) {
            return Err(CalibrationError::InvalidParameter(format!(
                "steps {} must be in 3..=32",
                self.steps
            )));
        }
        for (name, v) in [
            ("shadow_fraction", self.shadow_fraction),
            ("min_modulation", self.min_modulation),
        ] {
            if !(v > 0.0 && v < 1.0) {
                return Err(CalibrationError::InvalidParameter(format!(
                    "{name} {v} must be in (0, 1)"
                )));
            }
        }
        Ok(())
    }

    /// Gray-code cell size, px.
    fn cell_px(&self) -> u32 {
        self.period_px / 4
    }
}

/// One pattern to project: what it encodes and its 8-bit pixels at the
/// projector's size (row-major).
#[derive(Clone, Debug)]
pub struct CodePattern {
    /// What it encodes.
    pub kind: CodeKind,
    /// Row-major 8-bit levels, `width × height`.
    pub pixels: Vec<u8>,
}

/// The alignment pattern sequence for one projector size.
#[derive(Clone, Debug)]
pub struct CodeSet {
    /// Projector width, px.
    pub width: u32,
    /// Projector height, px.
    pub height: u32,
    /// How it was built.
    pub options: CodeOptions,
    /// What each pattern encodes, in projection order.
    pub kinds: Vec<CodeKind>,
}

/// Number of Gray bits that cover `n` pixels in cells of `cell` px.
fn gray_bits(n: u32, cell: u32) -> u32 {
    let cells = n.div_ceil(cell).max(2);
    32 - (cells - 1).leading_zeros()
}

fn gray(v: u32) -> u32 {
    v ^ (v >> 1)
}

fn gray_to_binary(mut g: u32) -> u32 {
    let mut b = g;
    while g > 0 {
        g >>= 1;
        b ^= g;
    }
    b
}

/// Level of a phase-step pattern at pixel centre `c` (px), in [0, 1].
pub fn phase_level(c: f64, period_px: u32, step: u32, steps: u32) -> f64 {
    let a = std::f64::consts::TAU * (c / f64::from(period_px) - f64::from(step) / f64::from(steps));
    0.5 + 0.5 * a.cos()
}

fn to_u8(v: f64) -> u8 {
    (v * 255.0).round().clamp(0.0, 255.0) as u8
}

impl CodeSet {
    /// The sequence for a `width × height` projector.
    pub fn new(width: u32, height: u32, options: CodeOptions) -> Result<Self> {
        options.validate()?;
        if width == 0 || height == 0 {
            return Err(CalibrationError::InvalidParameter(format!(
                "projector size {width}x{height}"
            )));
        }
        let mut kinds = vec![CodeKind::White, CodeKind::Black];
        for (axis, n) in [(Axis::X, width), (Axis::Y, height)] {
            for bit in 0..gray_bits(n, options.cell_px()) {
                for inverted in [false, true] {
                    kinds.push(CodeKind::Gray {
                        axis,
                        bit,
                        inverted,
                    });
                }
            }
            for step in 0..options.steps {
                kinds.push(CodeKind::Phase { axis, step });
            }
        }
        Ok(Self {
            width,
            height,
            options,
            kinds,
        })
    }

    /// Number of patterns.
    pub fn len(&self) -> usize {
        self.kinds.len()
    }

    /// Whether there are none (never, for a valid set).
    pub fn is_empty(&self) -> bool {
        self.kinds.is_empty()
    }

    /// The pixels of pattern `kind`.
    pub fn render(&self, kind: CodeKind) -> CodePattern {
        let (w, h) = (self.width, self.height);
        let o = self.options;
        let mut pixels = vec![0u8; (w * h) as usize];
        match kind {
            CodeKind::White => pixels.fill(255),
            CodeKind::Black => {}
            CodeKind::Gray {
                axis,
                bit,
                inverted,
            } => {
                let n = match axis {
                    Axis::X => w,
                    Axis::Y => h,
                };
                let bits = gray_bits(n, o.cell_px());
                let level = |i: u32| {
                    let on = (gray(i / o.cell_px()) >> (bits - 1 - bit)) & 1 == 1;
                    if on != inverted { 255 } else { 0 }
                };
                fill_axis(&mut pixels, w, h, axis, level);
            }
            CodeKind::Phase { axis, step } => {
                let level =
                    |i: u32| to_u8(phase_level(f64::from(i) + 0.5, o.period_px, step, o.steps));
                fill_axis(&mut pixels, w, h, axis, level);
            }
        }
        CodePattern { kind, pixels }
    }

    /// Every pattern, in projection order.
    pub fn patterns(&self) -> impl Iterator<Item = CodePattern> + '_ {
        self.kinds.iter().map(|&k| self.render(k))
    }

    /// Decodes the camera frames of the whole sequence (same order as
    /// [`kinds`](Self::kinds), any camera size, all the same size).
    pub fn decode(&self, frames: &[Plane]) -> Result<Decoded> {
        if frames.len() != self.kinds.len() {
            return Err(CalibrationError::InvalidParameter(format!(
                "{} frames for a sequence of {} patterns",
                frames.len(),
                self.kinds.len()
            )));
        }
        let (cw, ch) = (frames[0].width, frames[0].height);
        if let Some(f) = frames.iter().find(|f| (f.width, f.height) != (cw, ch)) {
            return Err(CalibrationError::InvalidParameter(format!(
                "frames of different sizes: {cw}x{ch} and {}x{}",
                f.width, f.height
            )));
        }
        let find = |k: CodeKind| {
            self.kinds
                .iter()
                .position(|&x| x == k)
                .map(|i| &frames[i])
                .expect("every kind is in the set")
        };
        let white = find(CodeKind::White);
        let black = find(CodeKind::Black);
        let contrast: Vec<f32> = white
            .data
            .iter()
            .zip(&black.data)
            .map(|(w, b)| w - b)
            .collect();
        let bright = percentile(&contrast, 0.99).max(f32::MIN_POSITIVE);
        let shadow_min = (self.options.shadow_fraction as f32) * bright;
        let n = cw * ch;
        let mut coords = [vec![f32::NAN; n], vec![f32::NAN; n]];
        let mut modulation = vec![0f32; n];
        let mut stats = DecodeStats {
            camera_pixels: n,
            ..DecodeStats::default()
        };
        let mut valid = vec![true; n];
        for (i, v) in valid.iter_mut().enumerate() {
            if !(contrast[i] >= shadow_min) {
                *v = false;
                stats.shadow += 1;
            }
        }
        for (a, axis) in [Axis::X, Axis::Y].into_iter().enumerate() {
            let size = match axis {
                Axis::X => self.width,
                Axis::Y => self.height,
            };
            let bits = gray_bits(size, self.options.cell_px());
            let pairs: Vec<(&Plane, &Plane)> = (0..bits)
                .map(|bit| {
                    (
                        find(CodeKind::Gray {
                            axis,
                            bit,
                            inverted: false,
                        }),
                        find(CodeKind::Gray {
                            axis,
                            bit,
                            inverted: true,
                        }),
                    )
                })
                .collect();
            let steps: Vec<&Plane> = (0..self.options.steps)
                .map(|step| find(CodeKind::Phase { axis, step }))
                .collect();
            let trig: Vec<(f64, f64)> = (0..self.options.steps)
                .map(|k| {
                    let a = std::f64::consts::TAU * f64::from(k) / f64::from(self.options.steps);
                    (a.cos(), a.sin())
                })
                .collect();
            let period = f64::from(self.options.period_px);
            let cell = f64::from(self.options.cell_px());
            for i in 0..n {
                if !valid[i] {
                    continue;
                }
                let mut g = 0u32;
                for (p, q) in &pairs {
                    g = (g << 1) | u32::from(p.data[i] > q.data[i]);
                }
                let coarse = (f64::from(gray_to_binary(g)) + 0.5) * cell;
                let (mut re, mut im) = (0.0f64, 0.0f64);
                for (s, (c, si)) in steps.iter().zip(&trig) {
                    let v = f64::from(s.data[i]);
                    re += v * c;
                    im += v * si;
                }
                let amp = 2.0 * (re * re + im * im).sqrt() / f64::from(self.options.steps);
                // Contrast of the ½ ± ½ sinusoid is half the white − black one.
                let m = (amp / (0.5 * f64::from(contrast[i]))) as f32;
                modulation[i] = modulation[i].max(m);
                if !(f64::from(m) >= self.options.min_modulation) {
                    valid[i] = false;
                    stats.low_contrast += 1;
                    continue;
                }
                let phase = im.atan2(re).rem_euclid(std::f64::consts::TAU);
                let fine = phase / std::f64::consts::TAU * period;
                let x = fine + period * ((coarse - fine) / period).round();
                if (x - coarse).abs() > 1.5 * cell {
                    valid[i] = false;
                    stats.inconsistent += 1;
                    continue;
                }
                // Within a pixel of the projector's edge the light falls
                // off and the phase no longer follows the position.
                if x < EDGE_PX || x > f64::from(size) - EDGE_PX {
                    valid[i] = false;
                    stats.edge += 1;
                    continue;
                }
                coords[a][i] = x as f32;
            }
        }
        let [x, y] = coords;
        // A pixel masked on one axis is masked on both.
        let valid_count = valid.iter().filter(|&&v| v).count();
        stats.valid = valid_count;
        let (x, y): (Vec<f32>, Vec<f32>) = x
            .into_iter()
            .zip(y)
            .zip(&valid)
            .map(|((x, y), &v)| if v { (x, y) } else { (f32::NAN, f32::NAN) })
            .unzip();
        Ok(Decoded {
            width: cw,
            height: ch,
            x,
            y,
            modulation,
            stats,
        })
    }
}

fn fill_axis(pixels: &mut [u8], w: u32, h: u32, axis: Axis, level: impl Fn(u32) -> u8) {
    match axis {
        Axis::X => {
            let row: Vec<u8> = (0..w).map(&level).collect();
            for r in pixels.chunks_exact_mut(w as usize) {
                r.copy_from_slice(&row);
            }
        }
        Axis::Y => {
            for (y, r) in pixels
                .chunks_exact_mut(w as usize)
                .enumerate()
                .take(h as usize)
            {
                r.fill(level(y as u32));
            }
        }
    }
}

/// The `q`-quantile (0..=1) of the finite values (0 if none).
pub(crate) fn percentile(values: &[f32], q: f64) -> f32 {
    let mut v: Vec<f32> = values.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return 0.0;
    }
    let k = ((v.len() - 1) as f64 * q).round() as usize;
    let (_, m, _) = v.select_nth_unstable_by(k, f32::total_cmp);
    *m
}

/// Counts of what decoding kept and why it dropped the rest.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct DecodeStats {
    /// Camera pixels.
    pub camera_pixels: usize,
    /// Pixels with a projector coordinate on both axes.
    pub valid: usize,
    /// Dropped: white − black contrast too low (outside the projector's
    /// light, or shadowed).
    pub shadow: usize,
    /// Dropped: sinusoid amplitude too low on an axis (blur, saturation).
    pub low_contrast: usize,
    /// Dropped: phase and Gray code disagree (a decoding error).
    pub inconsistent: usize,
    /// Dropped: within [`EDGE_PX`] of the projector's edge.
    pub edge: usize,
}

/// Decoded coordinates closer than this to the projector's edge are
/// dropped (the fit extrapolates the last pixel from the inside).
pub const EDGE_PX: f64 = 1.0;

/// A projector coordinate per camera pixel (NaN where masked).
#[derive(Clone, Debug)]
pub struct Decoded {
    /// Camera width, px.
    pub width: usize,
    /// Camera height, px.
    pub height: usize,
    /// Projector `x` of each camera pixel, row-major; NaN where masked.
    pub x: Vec<f32>,
    /// Projector `y`; NaN where masked.
    pub y: Vec<f32>,
    /// Relative sinusoid modulation (best axis), for diagnostics.
    pub modulation: Vec<f32>,
    /// What was kept.
    pub stats: DecodeStats,
}

impl Decoded {
    /// Whether camera pixel `i` has a coordinate.
    pub fn is_valid(&self, i: usize) -> bool {
        self.x[i].is_finite() && self.y[i].is_finite()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gray_code_round_trips_and_neighbours_differ_by_one_bit() {
        for v in 0..1024 {
            assert_eq!(gray_to_binary(gray(v)), v);
            assert_eq!((gray(v) ^ gray(v + 1)).count_ones(), 1);
        }
        assert_eq!(gray_bits(1024, 4), 8);
        assert_eq!(gray_bits(768, 4), 8);
        assert_eq!(gray_bits(96, 4), 5);
    }

    /// A camera that is the projector (identity) decodes every pixel to its
    /// own centre, to well under a hundredth of a pixel.
    #[test]
    fn identity_decodes_to_pixel_centres() {
        let set = CodeSet::new(64, 40, CodeOptions::default()).unwrap();
        let frames: Vec<Plane> = set
            .patterns()
            .map(|p| {
                Plane::from_vec(64, 40, p.pixels.iter().map(|&v| f32::from(v)).collect()).unwrap()
            })
            .collect();
        let d = set.decode(&frames).unwrap();
        // The outermost ring lies within EDGE_PX of the projector's edge.
        assert_eq!(d.stats.valid, 62 * 38);
        assert_eq!(d.stats.edge, 64 * 40 - 62 * 38);
        let mut worst = 0f32;
        for y in 1..39 {
            for x in 1..63 {
                let i = y * 64 + x;
                worst = worst.max((d.x[i] - (x as f32 + 0.5)).abs());
                worst = worst.max((d.y[i] - (y as f32 + 0.5)).abs());
            }
        }
        assert!(worst < 0.02, "worst error {worst} px");
    }

    #[test]
    fn shadowed_pixels_are_masked() {
        let set = CodeSet::new(32, 32, CodeOptions::default()).unwrap();
        let frames: Vec<Plane> = set
            .patterns()
            .map(|p| {
                let mut pl =
                    Plane::from_vec(32, 32, p.pixels.iter().map(|&v| f32::from(v)).collect())
                        .unwrap();
                for v in &mut pl.data[..64] {
                    *v = 3.0; // the first two rows see no projector light
                }
                pl
            })
            .collect();
        let d = set.decode(&frames).unwrap();
        assert_eq!(d.stats.shadow, 64);
        assert!(!d.is_valid(10) && d.is_valid(100));
        assert!(set.decode(&frames[1..]).is_err());
    }
}
