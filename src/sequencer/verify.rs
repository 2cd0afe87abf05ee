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
//!
//! The lag check needs two different checkers, so it cannot see a frame of
//! a uniform pattern (black, white) delivered for a checker, the first
//! frame of a capture or the one after its dark or flat. [`Levels`] does:
//! illumination is linear, so a frame's mean brightness above the dark
//! level is the pattern's lit fraction times the flat's, whatever the
//! medium and the pitch (a 50 % checker gives half the flat; a black frame
//! for it gives none, a white one twice). Each capture stack is checked
//! against that, and frames of a uniform pattern against the dark frame.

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
    /// The frame's brightness is not its pattern's: the camera delivered a
    /// frame of another pattern (a black, white or stale one).
    Level {
        /// What was shown (`checker p=5 s=(2,2)`, `white`).
        pattern: String,
        /// The mean brightness above dark the pattern should give, ADU.
        expected: f64,
        /// The frame's, ADU.
        got: f64,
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
            Rejection::Level {
                pattern,
                expected,
                got,
            } => format!(
                "frame brightness {got:.1} ADU above dark does not match the {pattern} shown (about {expected:.1} expected): the camera delivered a frame of another pattern"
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

/// A frame's mean and pixel standard deviation, ADU.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Brightness {
    /// Mean over the frame.
    pub mean: f64,
    /// Standard deviation over the frame.
    pub std: f64,
}

impl Brightness {
    /// Of `samples`.
    pub fn of(samples: impl ExactSizeIterator<Item = f64> + Clone) -> Self {
        let n = samples.len().max(1) as f64;
        let mean = samples.clone().sum::<f64>() / n;
        let var = samples.map(|v| (v - mean).powi(2)).sum::<f64>() / n;
        Self {
            mean,
            std: var.sqrt(),
        }
    }
}

/// The lit fraction of `pattern` on a `width × height` grid: 0 for black,
/// 1 for white, the exact share of lit pixels for a checker (counted per
/// row and column parity, not per pixel); `None` for a raster.
pub fn lit_fraction(pattern: &Pattern, width: u32, height: u32) -> Option<f64> {
    match pattern {
        Pattern::Black => Some(0.0),
        Pattern::White => Some(1.0),
        Pattern::Checker(c) => {
            let p = i64::from(c.pitch_px.max(1));
            let even = |n: u32, shift: i64| {
                (0..i64::from(n))
                    .filter(|v| (v - shift).div_euclid(p).rem_euclid(2) == 0)
                    .count() as f64
            };
            let (w, h) = (f64::from(width), f64::from(height));
            let (ex, ey) = (even(width, c.shift_px[0]), even(height, c.shift_px[1]));
            // Lit where the column and row cells have the same parity.
            let lit = ex * ey + (w - ex) * (h - ey);
            Some(lit / (w * h).max(1.0))
        }
        Pattern::Raster { .. } => None,
    }
}

/// The brightness model of one capture ([module docs](self)): the dark
/// frame's level, the flat frame's, and the level the checker stacks
/// accepted so far imply.
#[derive(Debug, Default, Clone)]
pub struct Levels {
    dark: Option<Brightness>,
    /// Flat minus dark, ADU: the brightness of a fully lit frame.
    flat: Option<f64>,
    /// `(mean − dark) / lit fraction` of every accepted checker frame.
    accepted: Vec<f64>,
}

/// How far a checker frame's brightness may stray from what its lit
/// fraction predicts, as a share of the fully lit level. The scene's own
/// texture correlating with a coarse checker moves it by 10–15 %; a frame
/// of black or white delivered for a checker by 100 %.
pub const LEVEL_TOLERANCE: f64 = 0.4;

impl Levels {
    /// Checks one stack (a dark, a flat, or the phases of one pitch), each
    /// frame as `(pattern, brightness, grid size)`, and learns from it when
    /// it passes.
    ///
    /// - A dark frame sets the dark level.
    /// - A flat frame must stand out of the dark one (by five times its
    ///   pixel noise and at least 1 ADU): a stale flat shows black.
    /// - A checker frame's brightness above dark, divided by its lit
    ///   fraction, must be within [`LEVEL_TOLERANCE`] of the fully lit
    ///   level: the flat's when there is one, else the median of the
    ///   checker frames accepted so far, else this stack's median (so of
    ///   the first stack's phases, the one that is not like the others is
    ///   rejected).
    pub fn check_stack(
        &mut self,
        stack: &[(&Pattern, Brightness, (u32, u32))],
    ) -> Result<(), Rejection> {
        let dark = self.dark.map_or(0.0, |d| d.mean);
        let mut checkers = Vec::new();
        for (pattern, b, (w, h)) in stack {
            match pattern {
                Pattern::Black => {}
                Pattern::White => {
                    if let Some(d) = self.dark {
                        let floor = (5.0 * d.std).max(1.0);
                        if b.mean - d.mean < floor {
                            return Err(Rejection::Level {
                                pattern: pattern.describe(),
                                expected: floor,
                                got: b.mean - d.mean,
                            });
                        }
                    }
                }
                Pattern::Checker(_) => {
                    if let Some(fill) = lit_fraction(pattern, *w, *h).filter(|f| *f > 0.05) {
                        checkers.push(((b.mean - dark) / fill, fill, pattern));
                    }
                }
                Pattern::Raster { .. } => {}
            }
        }
        let reference = self
            .flat
            .or_else(|| median(self.accepted.iter().copied()))
            .or_else(|| median(checkers.iter().map(|(level, _, _)| *level)));
        if let Some(full) = reference.filter(|r| *r > 0.0) {
            for (level, fill, pattern) in &checkers {
                if (level - full).abs() > LEVEL_TOLERANCE * full {
                    return Err(Rejection::Level {
                        pattern: pattern.describe(),
                        expected: full * fill,
                        got: level * fill,
                    });
                }
            }
        }
        // Passed: learn.
        for (pattern, b, _) in stack {
            match pattern {
                Pattern::Black if self.dark.is_none() => self.dark = Some(*b),
                Pattern::White if self.flat.is_none() => {
                    self.flat = Some(b.mean - self.dark.map_or(0.0, |d| d.mean));
                }
                _ => {}
            }
        }
        self.accepted
            .extend(checkers.iter().map(|(level, _, _)| *level));
        Ok(())
    }
}

fn median(values: impl Iterator<Item = f64>) -> Option<f64> {
    let mut v: Vec<f64> = values.collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let m = v.len() / 2;
    Some(if v.len() % 2 == 1 {
        v[m]
    } else {
        (v[m - 1] + v[m]) / 2.0
    })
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
                let cur = Pattern::Checker(plan[k]);
                let prev = Pattern::Checker(plan[k - 1]);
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

    #[test]
    fn the_lit_fraction_is_the_share_of_lit_pixels() {
        for (pitch, shift, w, h) in [
            (3, [0, 0], 96, 96),
            (20, [7, 7], 96, 64),
            (5, [-2, 3], 17, 9),
        ] {
            let p = Pattern::Checker(CheckerPattern {
                pitch_px: pitch,
                shift_px: shift,
            });
            let counted = (0..h)
                .flat_map(|y| (0..w).map(move |x| (x, y)))
                .filter(|&(x, y)| p.level(x, y) > 0.5)
                .count() as f64
                / f64::from(w * h);
            assert_eq!(
                lit_fraction(&p, w, h),
                Some(counted),
                "p={pitch} s={shift:?}"
            );
        }
        assert_eq!(lit_fraction(&Pattern::Black, 4, 4), Some(0.0));
        assert_eq!(lit_fraction(&Pattern::White, 4, 4), Some(1.0));
    }

    /// Frames of the built-in two-layer scene through the forward model:
    /// every clean stack passes, and a black or white frame delivered for a
    /// checker is rejected whether or not a flat frame came first, as is a
    /// flat that shows black.
    #[test]
    fn frames_of_another_brightness_than_their_pattern_are_rejected() {
        let scene = Scene {
            medium: lamina_solver::Medium {
                psf_radius_px: 12,
                ..Default::default()
            },
            layers: vec![
                Layer {
                    depth_t: 5.0,
                    radiance: lamina_solver::textures::texture(2, 64, 64),
                },
                Layer {
                    depth_t: 15.0,
                    radiance: lamina_solver::textures::texture(7, 64, 64),
                },
            ],
        };
        let model = ForwardModel::new(&scene).unwrap();
        let dark = 40.0;
        let shot = |p: &Pattern| -> Brightness {
            let plane = match p {
                Pattern::Checker(c) => model.render(c),
                Pattern::White => model.render_uniform(1.0),
                _ => model.render_uniform(0.0),
            };
            Brightness::of(plane.data.iter().map(|&v| dark + 2000.0 * f64::from(v)))
        };
        let size = (64, 64);
        let stacks: Vec<Vec<Pattern>> = lamina_solver::pattern::default_pitches()
            .iter()
            .map(|&p| {
                lamina_pattern::diagonal_shifts(p, 3)
                    .into_iter()
                    .map(|s| {
                        Pattern::Checker(CheckerPattern {
                            pitch_px: p,
                            shift_px: s,
                        })
                    })
                    .collect()
            })
            .collect();
        let check = |levels: &mut Levels, stack: &[Pattern], shown: &[Pattern]| {
            let frames: Vec<_> = stack
                .iter()
                .zip(shown)
                .map(|(p, s)| (p, shot(s), size))
                .collect();
            levels.check_stack(&frames)
        };
        for with_flat in [false, true] {
            // Clean: dark, flat (or not), every pitch.
            let mut levels = Levels::default();
            check(&mut levels, &[Pattern::Black], &[Pattern::Black]).unwrap();
            if with_flat {
                check(&mut levels, &[Pattern::White], &[Pattern::White]).unwrap();
            }
            for stack in &stacks {
                check(&mut levels, stack, stack).unwrap();
            }
            // The first stack with its first frame black, or white.
            for wrong in [Pattern::Black, Pattern::White] {
                let mut levels = Levels::default();
                check(&mut levels, &[Pattern::Black], &[Pattern::Black]).unwrap();
                if with_flat {
                    check(&mut levels, &[Pattern::White], &[Pattern::White]).unwrap();
                }
                let mut shown = stacks[0].clone();
                shown[0] = wrong.clone();
                let e = check(&mut levels, &stacks[0], &shown).unwrap_err();
                assert!(matches!(e, Rejection::Level { .. }), "{e:?}");
                assert!(e.describe().contains("brightness"), "{}", e.describe());
                // The re-take passes, and so does the rest.
                for stack in &stacks {
                    check(&mut levels, stack, stack).unwrap();
                }
                // Later, with the level learnt, one wrong frame is enough.
                let mut shown = stacks[5].clone();
                shown[2] = wrong;
                assert!(check(&mut levels, &stacks[5], &shown).is_err());
            }
        }
        // A flat frame that shows black.
        let mut levels = Levels::default();
        check(&mut levels, &[Pattern::Black], &[Pattern::Black]).unwrap();
        assert!(check(&mut levels, &[Pattern::White], &[Pattern::Black]).is_err());
    }
}
