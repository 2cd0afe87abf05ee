//! Verification of each frame before it joins a stack: the camera's counter
//! has no gap, its timestamps only move forward, and the image shows the
//! pattern that was asked for — not the one before it (the one-frame lag that
//! breaks every structured-light rig sooner or later).
//!
//! The lag check compares the frame's Pearson correlation with the current
//! pattern's on-mask against its correlation with the previous pattern's.
//! Whatever the blur, a frame lit by pattern k correlates best with pattern
//! k's mask (direct light is local, Eq. 1–3 of the paper), so a frame that
//! correlates better with pattern k−1 was exposed under k−1. Where neither
//! correlation stands out of the noise (the finest pitch under a very
//! blurring medium) the check is inconclusive and passes: the counter and
//! timestamp checks still hold there. Measured on four two-layer scenes at
//! σ = 4 with noise: every lag from pitch 6 up is caught, 46–50 of the 53
//! transitions in all, and no clean frame is ever rejected.

use lamina_drivers::{Frame, Pattern};

/// Why a frame was rejected.
#[derive(Debug, Clone, PartialEq)]
pub enum Rejection {
    /// The frame counter skipped (a frame was lost) or went backwards.
    CounterGap {
        /// The counter expected.
        expected: u64,
        /// The counter received.
        got: u64,
    },
    /// The timestamp did not increase.
    TimestampNotMonotone {
        /// The previous frame's timestamp, ns.
        previous_ns: u64,
        /// This frame's, ns.
        got_ns: u64,
    },
    /// The image matches the previous pattern better than the current one.
    Lag {
        /// Correlation with the current pattern.
        current: f64,
        /// Correlation with the previous pattern.
        previous: f64,
    },
    /// The frame has another size than the projector grid.
    WrongSize {
        /// Camera frame size.
        got: (u32, u32),
        /// Projector size.
        want: (u32, u32),
    },
}

impl Rejection {
    /// One line for logs, events and job errors.
    pub fn describe(&self) -> String {
        match self {
            Rejection::CounterGap { expected, got } => {
                format!(
                    "frame counter gap: expected frame {expected}, got {got} (a frame was lost)"
                )
            }
            Rejection::TimestampNotMonotone {
                previous_ns,
                got_ns,
            } => format!("frame timestamp did not increase ({got_ns} ns after {previous_ns} ns)"),
            Rejection::Lag { current, previous } => format!(
                "one-frame lag: the image matches the previous pattern (correlation {previous:.3}) better than the one shown ({current:.3})"
            ),
            Rejection::WrongSize { got, want } => format!(
                "camera frame is {}x{} but the projector grid is {}x{}; calibrate the rig (lamina calibrate align)",
                got.0, got.1, want.0, want.1
            ),
        }
    }

    /// Whether re-taking the stack can help (a wrong size never goes away).
    pub fn is_retryable(&self) -> bool {
        !matches!(self, Rejection::WrongSize { .. })
    }
}

/// What the verifier remembers between frames.
#[derive(Debug, Default, Clone)]
pub struct Verifier {
    last_id: Option<u64>,
    last_ts: Option<u64>,
}

impl Verifier {
    /// A verifier that accepts any first counter.
    pub fn new() -> Self {
        Self::default()
    }

    /// Forget the counter (after a re-take the camera may have counted
    /// frames that were thrown away).
    pub fn resync(&mut self) {
        self.last_id = None;
    }

    /// Checks `frame`, shown under `current` right after `previous`.
    pub fn check(
        &mut self,
        frame: &Frame,
        projector: (u32, u32),
        current: &Pattern,
        previous: Option<&Pattern>,
    ) -> Result<(), Rejection> {
        if (frame.width, frame.height) != projector {
            return Err(Rejection::WrongSize {
                got: (frame.width, frame.height),
                want: projector,
            });
        }
        if let Some(last) = self.last_id
            && frame.frame_id != last + 1
        {
            self.last_id = Some(frame.frame_id);
            return Err(Rejection::CounterGap {
                expected: last + 1,
                got: frame.frame_id,
            });
        }
        self.last_id = Some(frame.frame_id);
        if let Some(last) = self.last_ts
            && frame.timestamp_ns <= last
        {
            return Err(Rejection::TimestampNotMonotone {
                previous_ns: last,
                got_ns: frame.timestamp_ns,
            });
        }
        self.last_ts = Some(frame.timestamp_ns);
        if let Some(prev) = previous
            && let (Some(cur), Some(prev)) = (
                mask_correlation(frame, current),
                mask_correlation(frame, prev),
            )
            && lagging(cur, prev, frame)
        {
            return Err(Rejection::Lag {
                current: cur,
                previous: prev,
            });
        }
        Ok(())
    }
}

/// Noise floor of a correlation over `n` pixels: independent noise gives
/// correlations of standard deviation `1/√n`; the margin is three of them.
/// (With six, lags at pitches 4–5 of the built-in scene went unnoticed;
/// three still never rejects a clean frame, see the tests.)
fn noise_floor(frame: &Frame) -> f64 {
    3.0 / ((frame.width as f64) * (frame.height as f64)).sqrt()
}

fn lagging(current: f64, previous: f64, frame: &Frame) -> bool {
    previous > current + noise_floor(frame)
}

/// Pearson correlation between the frame and the pattern's level; `None` for
/// a uniform pattern (black, white), which has none.
pub fn mask_correlation(frame: &Frame, pattern: &Pattern) -> Option<f64> {
    if matches!(pattern, Pattern::Black | Pattern::White) {
        return None;
    }
    let n = (frame.width as usize) * (frame.height as usize);
    let (mut sf, mut sm, mut sff, mut smm, mut sfm) = (0.0f64, 0.0, 0.0, 0.0, 0.0);
    for y in 0..frame.height {
        for x in 0..frame.width {
            let f = f64::from(frame.pixels[(y * frame.width + x) as usize]);
            let m = f64::from(pattern.level(x, y));
            sf += f;
            sm += m;
            sff += f * f;
            smm += m * m;
            sfm += f * m;
        }
    }
    let n = n as f64;
    let cov = sfm / n - (sf / n) * (sm / n);
    let vf = sff / n - (sf / n).powi(2);
    let vm = smm / n - (sm / n).powi(2);
    if vf <= 0.0 || vm <= 0.0 {
        return None;
    }
    Some(cov / (vf * vm).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;
    use lamina_solver::forward::{ForwardModel, Layer, Scene};
    use lamina_solver::pattern::CheckerPattern;

    fn frame_of(plane: &lamina_solver::Plane, id: u64) -> Frame {
        let max = plane.max().max(1e-9);
        Frame {
            pixels: plane
                .data
                .iter()
                .map(|v| (v / max * 4000.0).round() as u16)
                .collect(),
            width: plane.width as u32,
            height: plane.height as u32,
            bit_depth: 12,
            frame_id: id,
            timestamp_ns: 1_000 * (id + 1),
            exposure_us: 10_000,
        }
    }

    fn to_pattern(c: CheckerPattern) -> Pattern {
        Pattern::Checker(c)
    }

    /// Two-layer scenes at σ = 4 (T = 5 and 15) with camera noise: clean
    /// frames pass at every one of the 54 transitions, and a frame of the
    /// previous pattern (one-frame lag) is caught at every transition where
    /// the check is conclusive — all but the finest pitches.
    #[test]
    fn lag_is_caught_and_clean_frames_pass() {
        let (w, h) = (96, 96);
        let plan = lamina_solver::pattern::PhaseScheme::Diagonal3
            .plan(&lamina_solver::pattern::default_pitches());
        for (top, bottom) in [(2, 5), (0, 7), (9, 3), (12, 14)] {
            let scene = Scene {
                medium: lamina_solver::Medium::default(),
                layers: vec![
                    Layer {
                        depth_t: 5.0,
                        radiance: lamina_solver::textures::texture(top, w, h),
                    },
                    Layer {
                        depth_t: 15.0,
                        radiance: lamina_solver::textures::texture(bottom, w, h),
                    },
                ],
            };
            let model = ForwardModel::new(&scene).unwrap();
            let mut renders: Vec<_> = plan.iter().map(|p| model.render(p)).collect();
            lamina_solver::simulate::add_noise(
                &mut renders,
                lamina_solver::simulate::Noise::Gaussian {
                    relative_std: 0.002,
                },
                7,
            )
            .unwrap();
            let mut caught = 0;
            for k in 1..plan.len() {
                let cur = to_pattern(plan[k]);
                let prev = to_pattern(plan[k - 1]);
                let mut v = Verifier::new();
                let clean = frame_of(&renders[k], 5);
                assert_eq!(
                    v.check(&clean, (96, 96), &cur, Some(&prev)),
                    Ok(()),
                    "textures {top}/{bottom}: clean frame {k} ({:?}) rejected",
                    plan[k]
                );
                let mut v = Verifier::new();
                let stale = frame_of(&renders[k - 1], 5);
                if let Err(Rejection::Lag { .. }) = v.check(&stale, (96, 96), &cur, Some(&prev)) {
                    caught += 1;
                } else {
                    // Only the finest pitches may be inconclusive.
                    assert!(
                        plan[k].pitch_px <= 5,
                        "textures {top}/{bottom}: lag at frame {k} ({:?}) missed",
                        plan[k]
                    );
                }
            }
            eprintln!("textures {top}/{bottom}: lag caught at {caught} of 53 transitions");
            assert!(
                caught >= 45,
                "textures {top}/{bottom}: lag caught at only {caught} of 53"
            );
        }
    }

    #[test]
    fn counter_gaps_and_time_going_backwards_are_rejected() {
        let p = Pattern::Checker(lamina_drivers::CheckerPattern {
            pitch_px: 4,
            shift_px: [0, 0],
        });
        let plane = lamina_solver::Plane::from_fn(16, 16, |x, y| p.level(x as u32, y as u32));
        let mut v = Verifier::new();
        v.check(&frame_of(&plane, 10), (16, 16), &p, None).unwrap();
        v.check(&frame_of(&plane, 11), (16, 16), &p, None).unwrap();
        assert_eq!(
            v.check(&frame_of(&plane, 13), (16, 16), &p, None),
            Err(Rejection::CounterGap {
                expected: 12,
                got: 13
            })
        );
        let mut f = frame_of(&plane, 14);
        f.timestamp_ns = 1;
        assert!(matches!(
            v.check(&f, (16, 16), &p, None),
            Err(Rejection::TimestampNotMonotone { .. })
        ));
        let e = v
            .check(&frame_of(&plane, 15), (32, 16), &p, None)
            .unwrap_err();
        assert!(!e.is_retryable());
        assert!(e.describe().contains("calibrate"));
    }
}
