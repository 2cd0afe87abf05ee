//! Direct/global separation per pitch (paper Eq. 6, after Nayar et al.).
//!
//! `D(p, c) = L_max(c) − L_min(c)` and `G(p, c) = 2 L_min(c)`, the max and min taken
//! over the phases (shifts) of pitch `p`. Separation streams: frames are pushed one
//! at a time, in any order, and only a running max and min per pitch are kept, so
//! `D` and `G` of a pitch are ready the moment its last phase arrives.

use std::collections::BTreeMap;

use crate::error::{Result, SolverError};
use crate::pattern::CheckerPattern;
use crate::plane::Plane;

/// Direct and global components of one pitch.
#[derive(Clone, Debug)]
pub struct Separation {
    /// Square size of the pitch, px.
    pub pitch_px: u32,
    /// Number of phases that went in.
    pub phases: usize,
    /// `D = L_max − L_min`.
    pub direct: Plane,
    /// `G = 2 L_min`.
    pub global: Plane,
}

/// Running max/min of one pitch.
#[derive(Clone, Debug)]
pub struct PitchAccumulator {
    pitch_px: u32,
    phases: usize,
    max: Plane,
    min: Plane,
}

impl PitchAccumulator {
    /// An empty accumulator for frames of `width x height`.
    pub fn new(pitch_px: u32, width: usize, height: usize) -> Self {
        Self {
            pitch_px,
            phases: 0,
            max: Plane::filled(width, height, f32::NEG_INFINITY),
            min: Plane::filled(width, height, f32::INFINITY),
        }
    }

    /// Fold one phase in.
    pub fn push(&mut self, frame: &Plane) -> Result<()> {
        self.max
            .check_same_size(frame, "frame vs earlier frames of the pitch")?;
        for ((mx, mn), &v) in self
            .max
            .data
            .iter_mut()
            .zip(self.min.data.iter_mut())
            .zip(&frame.data)
        {
            *mx = mx.max(v);
            *mn = mn.min(v);
        }
        self.phases += 1;
        Ok(())
    }

    /// Phases pushed so far.
    pub fn phases(&self) -> usize {
        self.phases
    }

    /// Eq. 6. Fails with fewer than two phases (no max−min to take).
    pub fn finish(self) -> Result<Separation> {
        if self.phases < 2 {
            return Err(SolverError::NotEnoughData(format!(
                "pitch {} px has {} phase(s); Eq. 6 needs at least 2",
                self.pitch_px, self.phases
            )));
        }
        let mut direct = self.max;
        let mut global = self.min;
        for (d, g) in direct.data.iter_mut().zip(global.data.iter_mut()) {
            *d -= *g;
            *g *= 2.0;
        }
        Ok(Separation {
            pitch_px: self.pitch_px,
            phases: self.phases,
            direct,
            global,
        })
    }
}

/// Separation of a whole capture, frames in any order.
#[derive(Debug, Default)]
pub struct StreamingSeparator {
    size: Option<(usize, usize)>,
    pitches: BTreeMap<u32, PitchAccumulator>,
}

impl StreamingSeparator {
    /// An empty separator; the frame size is taken from the first frame.
    pub fn new() -> Self {
        Self::default()
    }

    /// Fold in one frame taken under `pattern`.
    pub fn push(&mut self, pattern: &CheckerPattern, frame: &Plane) -> Result<()> {
        let size = *self.size.get_or_insert((frame.width, frame.height));
        if size != (frame.width, frame.height) {
            return Err(SolverError::SizeMismatch(format!(
                "frame of pitch {} is {}x{}, earlier frames {}x{}",
                pattern.pitch_px, frame.width, frame.height, size.0, size.1
            )));
        }
        self.pitches
            .entry(pattern.pitch_px)
            .or_insert_with(|| PitchAccumulator::new(pattern.pitch_px, size.0, size.1))
            .push(frame)
    }

    /// Phases received per pitch so far.
    pub fn phases_per_pitch(&self) -> Vec<(u32, usize)> {
        self.pitches.iter().map(|(&p, a)| (p, a.phases())).collect()
    }

    /// Eq. 6 for every pitch, in ascending pitch order.
    pub fn finish(self) -> Result<Vec<Separation>> {
        if self.pitches.is_empty() {
            return Err(SolverError::NotEnoughData("no frames".into()));
        }
        self.pitches
            .into_values()
            .map(PitchAccumulator::finish)
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pattern::PhaseScheme;

    #[test]
    fn separation_is_exact_on_direct_plus_global_mixtures() {
        // Frames L_k(c) = D(c)·l_k(c) + G(c)/2: Eq. 6 must give back D and G exactly
        // wherever some phase lights the pixel and some phase leaves it dark.
        let (w, h) = (37, 23);
        let direct = Plane::from_fn(w, h, |x, y| 0.3 + 0.01 * x as f32 + 0.02 * y as f32);
        let global = Plane::from_fn(w, h, |x, y| 0.5 + 0.1 * ((x * y) % 7) as f32);
        let mut sep = StreamingSeparator::new();
        for p in [3u32, 4, 7] {
            for s in PhaseScheme::Full18.shifts(p) {
                let pat = CheckerPattern {
                    pitch_px: p,
                    shift_px: s,
                };
                let frame = Plane::from_fn(w, h, |x, y| {
                    direct.get(x, y) * pat.value(x as i64, y as i64) + global.get(x, y) / 2.0
                });
                sep.push(&pat, &frame).unwrap();
            }
        }
        let out = sep.finish().unwrap();
        assert_eq!(out.len(), 3);
        for s in out {
            assert_eq!(s.phases, 18);
            for i in 0..w * h {
                assert!((s.direct.data[i] - direct.data[i]).abs() < 1e-6);
                assert!((s.global.data[i] - global.data[i]).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn one_phase_is_refused() {
        let mut sep = StreamingSeparator::new();
        let pat = CheckerPattern {
            pitch_px: 3,
            shift_px: [0, 0],
        };
        sep.push(&pat, &Plane::zeros(4, 4)).unwrap();
        assert!(matches!(sep.finish(), Err(SolverError::NotEnoughData(_))));
    }

    #[test]
    fn size_change_is_refused() {
        let mut sep = StreamingSeparator::new();
        let pat = CheckerPattern {
            pitch_px: 3,
            shift_px: [0, 0],
        };
        sep.push(&pat, &Plane::zeros(4, 4)).unwrap();
        assert!(sep.push(&pat, &Plane::zeros(5, 4)).is_err());
    }
}
