//! The [`Projector`] role: show a [`Pattern`] and report when it is really on
//! the mirror.

use std::sync::Arc;
use std::time::Duration;

use lamina_pattern::CheckerPattern;
use serde::{Deserialize, Serialize};

use crate::error::Result;
use crate::info::{DeviceInfo, Selector};

/// Lists and opens projectors of one backend.
pub trait ProjectorFactory: Send + Sync {
    /// Backend name, as used in selectors.
    fn backend(&self) -> &'static str;
    /// The projectors this backend can see now.
    fn list(&self) -> Result<Vec<DeviceInfo>>;
    /// What this backend sees, including devices it cannot open and why.
    /// The default wraps [`list`](Self::list); backends that can tell a
    /// device they may not open (permission, busy) override it.
    fn discover(&self) -> crate::Discovery {
        crate::Discovery::from_list(crate::DeviceRole::Projector, self.backend(), self.list())
    }
    /// Opens the projector `selector` names.
    fn open(&self, selector: &Selector) -> Result<Box<dyn Projector>>;
}

/// What to put on the projector. Pure geometry, in projector pixels.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum Pattern {
    /// A checker of the capture plan, as [`lamina_pattern`] defines it: 1
    /// where `⌊(y−s_y)/p⌋ + ⌊(x−s_x)/p⌋` is even, 0 elsewhere; origin at the
    /// top-left pixel, `x` right, `y` down. (Serialised as `kind =
    /// "checker"` with its `pitch_px` and `shift_px`.)
    Checker(CheckerPattern),
    /// All pixels off.
    Black,
    /// All pixels fully on.
    White,
    /// An arbitrary 8-bit image of the projector's size (calibration codes).
    Raster {
        /// Width in pixels.
        width: u32,
        /// Height in pixels.
        height: u32,
        /// Row-major 8-bit levels.
        #[serde(skip)]
        pixels: Arc<[u8]>,
    },
}

impl Pattern {
    /// Level in `[0, 1]` at pixel `(x, y)`.
    pub fn level(&self, x: u32, y: u32) -> f32 {
        match self {
            Pattern::Checker(checker) => checker.value(i64::from(x), i64::from(y)),
            Pattern::Black => 0.0,
            Pattern::White => 1.0,
            Pattern::Raster {
                width,
                height,
                pixels,
            } => {
                if x < *width && y < *height {
                    f32::from(pixels[(y * width + x) as usize]) / 255.0
                } else {
                    0.0
                }
            }
        }
    }

    /// Short description for logs (`checker p=5 s=(2,2)`).
    pub fn describe(&self) -> String {
        match self {
            Pattern::Checker(CheckerPattern { pitch_px, shift_px }) => {
                format!("checker p={pitch_px} s=({},{})", shift_px[0], shift_px[1])
            }
            Pattern::Black => "black".into(),
            Pattern::White => "white".into(),
            Pattern::Raster { width, height, .. } => format!("raster {width}x{height}"),
        }
    }
}

/// Proof that a pattern is on the mirror.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shown {
    /// The projector's own count of patterns shown since it was opened.
    pub index: u64,
    /// When it was latched (page flip, trigger out), nanoseconds on the
    /// projector's clock (monotone, arbitrary origin).
    pub at_ns: u64,
}

/// A projector, owned by one thread.
pub trait Projector: Send {
    /// What this projector is.
    fn info(&self) -> DeviceInfo;
    /// Native resolution `(width, height)` in pixels.
    fn resolution(&self) -> (u32, u32);
    /// Shows `pattern` and waits, up to `timeout`, until it is on the mirror.
    fn show(&mut self, pattern: &Pattern, timeout: Duration) -> Result<Shown>;
    /// Switches all pixels off.
    fn blank(&mut self) -> Result<()>;
    /// Whether this projector can show `pattern` at all. A capture checks
    /// its whole plan with this before the first frame, so a projector that
    /// shows only a stored set (a DLP controller over USB) fails the
    /// capture up front rather than half-way. Default: every pattern.
    fn can_show(&self, pattern: &Pattern) -> bool {
        let _ = pattern;
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn checker_matches_the_convention() {
        let p = Pattern::Checker(CheckerPattern {
            pitch_px: 3,
            shift_px: [1, 0],
        });
        // x = 0 lies in the square left of the shifted origin: odd, so off.
        let row: Vec<f32> = (0..8).map(|x| p.level(x, 0)).collect();
        assert_eq!(row, [0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
        assert_eq!(p.level(1, 3), 0.0);
        assert_eq!(Pattern::White.level(5, 5), 1.0);
        let r = Pattern::Raster {
            width: 2,
            height: 1,
            pixels: Arc::from(vec![0u8, 255]),
        };
        assert_eq!(
            (r.level(0, 0), r.level(1, 0), r.level(2, 0)),
            (0.0, 1.0, 0.0)
        );
        assert_eq!(p.describe(), "checker p=3 s=(1,0)");
    }
}
