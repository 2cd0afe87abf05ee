//! How well the data pin each selected depth (issue 19): the model misfit
//! (Eq. 19, fitted as the model-based search fits it) as one selected depth
//! moves with the others held, and what that curve says.
//!
//! A depth is **well determined** when its curve has its minimum at the
//! selected depth and rises by [`ConfidenceOptions::rise`] of the minimum
//! within [`ConfidenceOptions::max_half_width`] on both sides: the *interval*
//! is where the misfit stays within that rise. Its *curvature* is the second
//! derivative of the relative misfit `J(T)/J(T*)` at the depth, from a
//! parabola through the samples within one `T` of it. A flat curve (a depth the
//! frames do not constrain, as on a smooth layer the illumination's
//! frequencies cannot tell apart), or one whose lowest sample is elsewhere (a
//! search that stopped in the wrong valley) is flagged, and the capture is
//! reported ill-determined instead of returned silently.

use serde::{Deserialize, Serialize};

/// Settings of the confidence scan.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ConfidenceOptions {
    /// Offsets in `T` at which each selected depth is refitted (the others held).
    pub offsets: Vec<f64>,
    /// Relative rise of the misfit that bounds the interval (default 0.02).
    pub rise: f64,
    /// A depth whose interval reaches further than this from it, on either
    /// side, as a fraction of the depth (default 0.1, the tolerance of
    /// "found"), is ill-determined; never less than [`Self::min_half_width_t`].
    pub max_half_width: f64,
    /// Floor of the allowed half-width, in `T` (default 0.5).
    pub min_half_width_t: f64,
}

impl Default for ConfidenceOptions {
    fn default() -> Self {
        Self {
            offsets: vec![-2.0, -1.0, -0.5, 0.5, 1.0, 2.0],
            rise: 0.02,
            max_half_width: 0.1,
            min_half_width_t: 0.5,
        }
    }
}

/// The misfit curve of one selected depth and what it says.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "schemars", derive(schemars::JsonSchema))]
pub struct DepthConfidence {
    /// The selected depth `T*`.
    pub depth: f64,
    /// Where this depth was moved to (the others held), ascending; `T*` is
    /// among them.
    pub moved_to: Vec<f64>,
    /// The relative model misfit `||model − frames||² / ||frames||²` at each.
    pub misfit: Vec<f64>,
    /// Second derivative of `J(T)/J(T*)` at `T*`, per `T²` (larger: sharper).
    pub curvature: f64,
    /// Where the misfit stays within `rise` of its value at `T*`; an end is
    /// null when the curve does not rise that much on that side.
    pub interval: [Option<f64>; 2],
    /// The curve's minimum is at `T*` and the interval is narrow.
    pub well_determined: bool,
    /// Why not, in one plain sentence (absent when well determined).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
}

impl DepthConfidence {
    /// Analyse the samples `(T, misfit)` of the depth `depth` (one of them at
    /// `depth`; any order).
    pub fn from_samples(depth: f64, samples: &[(f64, f64)], opts: &ConfidenceOptions) -> Self {
        let mut s: Vec<(f64, f64)> = samples
            .iter()
            .copied()
            .filter(|(t, j)| t.is_finite() && j.is_finite())
            .collect();
        s.sort_by(|a, b| a.0.total_cmp(&b.0));
        s.dedup_by(|a, b| (a.0 - b.0).abs() < 1e-9);
        let at = s
            .iter()
            .find(|(t, _)| (t - depth).abs() < 1e-6)
            .map(|&(_, j)| j)
            .unwrap_or(f64::NAN);
        let floor = at.max(1e-300);
        let relative = |j: f64| j / floor - 1.0;
        // Parabola through the samples within 1 T (least squares in the offset).
        let near: Vec<(f64, f64)> = s
            .iter()
            .filter(|(t, _)| (t - depth).abs() <= 1.0 + 1e-9)
            .map(|&(t, j)| (t - depth, relative(j)))
            .collect();
        let curvature = parabola_curvature(&near).unwrap_or(f64::NAN);
        // Where the relative misfit first reaches `rise`, on each side.
        let crossing = |side: &mut dyn Iterator<Item = &(f64, f64)>| -> Option<f64> {
            let (mut prev_t, mut prev_r) = (depth, 0.0);
            for &(t, j) in side {
                let r = relative(j);
                if r >= opts.rise {
                    let f = ((opts.rise - prev_r) / (r - prev_r)).clamp(0.0, 1.0);
                    return Some(prev_t + f * (t - prev_t));
                }
                (prev_t, prev_r) = (t, r.max(prev_r));
            }
            None
        };
        let lower = crossing(&mut s.iter().rev().filter(|(t, _)| *t < depth - 1e-9));
        let upper = crossing(&mut s.iter().filter(|(t, _)| *t > depth + 1e-9));
        let allowed = (opts.max_half_width * depth.abs()).max(opts.min_half_width_t);
        let lowest = s
            .iter()
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .copied()
            .unwrap_or((depth, at));
        let reason = if !at.is_finite() {
            Some(format!("the depth T = {depth:.2} was not refitted"))
        } else if lowest.1 < at * (1.0 - 1e-9) && (lowest.0 - depth).abs() > 1e-6 {
            Some(format!(
                "the model fits better with this depth at T = {:.2} than at T = {depth:.2} \
                 (misfit {:.3e} against {at:.3e})",
                lowest.0, lowest.1
            ))
        } else {
            let wide = |end: Option<f64>| end.is_none_or(|e| (e - depth).abs() > allowed);
            if wide(lower) || wide(upper) {
                let show = |e: Option<f64>, beyond: f64| {
                    e.map(|e| format!("{e:.2}"))
                        .unwrap_or_else(|| format!("beyond {beyond:.2}"))
                };
                let first = s.first().map(|x| x.0).unwrap_or(depth);
                let last = s.last().map(|x| x.0).unwrap_or(depth);
                Some(format!(
                    "the misfit stays within {:.0}% of its minimum from T = {} to {}, wider than \
                     ±{allowed:.2} around T = {depth:.2}: the frames do not pin this depth",
                    opts.rise * 100.0,
                    show(lower, first),
                    show(upper, last)
                ))
            } else {
                None
            }
        };
        Self {
            depth,
            moved_to: s.iter().map(|x| x.0).collect(),
            misfit: s.iter().map(|x| x.1).collect(),
            curvature,
            interval: [lower, upper],
            well_determined: reason.is_none(),
            reason,
        }
    }
}

/// `2c` of the least-squares parabola `a + b·x + c·x²` through `points`
/// (at least three distinct `x`), else `None`.
fn parabola_curvature(points: &[(f64, f64)]) -> Option<f64> {
    if points.len() < 3 {
        return None;
    }
    let mut m = nalgebra::Matrix3::<f64>::zeros();
    let mut v = nalgebra::Vector3::<f64>::zeros();
    for &(x, y) in points {
        let row = nalgebra::Vector3::new(1.0, x, x * x);
        m += row * row.transpose();
        v += row * y;
    }
    m.lu().solve(&v).map(|c| 2.0 * c[2])
}

/// A depth set of another basin of the search that fits about as well as the
/// selected one (within [`ConfidenceOptions::rise`]): the frames cannot tell
/// the two apart.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "schemars", derive(schemars::JsonSchema))]
pub struct RivalDepths {
    /// Its depths.
    pub depths: Vec<f64>,
    /// Its misfit.
    pub misfit: f64,
    /// The selected set's misfit.
    pub selected_misfit: f64,
}

/// One sentence on a set of depth confidences when any is not well
/// determined or a rival set fits as well (`None` otherwise).
pub fn ill_determined_message(
    confidence: &[DepthConfidence],
    rival: Option<&RivalDepths>,
) -> Option<String> {
    let mut bad: Vec<String> = confidence.iter().filter_map(|c| c.reason.clone()).collect();
    if let Some(r) = rival {
        bad.push(format!(
            "another depth set, T = {}, fits about as well (misfit {:.3e} against {:.3e})",
            r.depths
                .iter()
                .map(|t| format!("{t:.2}"))
                .collect::<Vec<_>>()
                .join(", "),
            r.misfit,
            r.selected_misfit
        ));
    }
    (!bad.is_empty()).then(|| {
        format!(
            "the selected depths are ill-determined: {}; check the depth profile, or give \
             the depths if they are known",
            bad.join("; ")
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn samples(depth: f64, f: impl Fn(f64) -> f64) -> Vec<(f64, f64)> {
        let opts = ConfidenceOptions::default();
        std::iter::once(0.0)
            .chain(opts.offsets.iter().copied())
            .map(|o| (depth + o, f(depth + o)))
            .collect()
    }

    #[test]
    fn a_sharp_bowl_is_well_determined_with_its_curvature() {
        // J = J0 (1 + 3 (T − 5)²): relative curvature 6, interval ±sqrt(0.02/3).
        let c = DepthConfidence::from_samples(
            5.0,
            &samples(5.0, |t| 1e-6 * (1.0 + 3.0 * (t - 5.0).powi(2))),
            &ConfidenceOptions::default(),
        );
        assert!(c.well_determined, "{c:?}");
        assert!((c.curvature - 6.0).abs() < 1e-6, "{}", c.curvature);
        let [lo, hi] = c.interval;
        // Linear interpolation between 4.5 (r = 0.75) and 5 (r = 0): 5 − 0.5·0.02/0.75.
        assert!(
            (lo.unwrap() - (5.0 - 0.5 * 0.02 / 0.75)).abs() < 1e-9,
            "{lo:?}"
        );
        assert!(
            (hi.unwrap() - (5.0 + 0.5 * 0.02 / 0.75)).abs() < 1e-9,
            "{hi:?}"
        );
        assert_eq!(c.moved_to, vec![3.0, 4.0, 4.5, 5.0, 5.5, 6.0, 7.0]);
        assert!(c.reason.is_none());
    }

    #[test]
    fn a_rival_set_that_fits_as_well_makes_the_selection_ill_determined() {
        let sharp = DepthConfidence::from_samples(
            5.0,
            &samples(5.0, |t| 1e-6 * (1.0 + 3.0 * (t - 5.0).powi(2))),
            &ConfidenceOptions::default(),
        );
        let one = std::slice::from_ref(&sharp);
        assert_eq!(ill_determined_message(one, None), None);
        let rival = RivalDepths {
            depths: vec![2.5, 11.0],
            misfit: 1.01e-6,
            selected_misfit: 1e-6,
        };
        let why = ill_determined_message(one, Some(&rival)).unwrap();
        assert!(why.contains("T = 2.50, 11.00"), "{why}");
    }

    #[test]
    fn a_flat_curve_is_ill_determined() {
        // Rises by 1% over 2 T: never reaches the 2% bound.
        let c = DepthConfidence::from_samples(
            15.0,
            &samples(15.0, |t| 1e-4 * (1.0 + 0.0025 * (t - 15.0).powi(2))),
            &ConfidenceOptions::default(),
        );
        assert!(!c.well_determined);
        assert_eq!(c.interval, [None, None]);
        let reason = c.reason.unwrap();
        assert!(reason.contains("do not pin"), "{reason}");
        assert!(reason.contains("beyond 13.00"), "{reason}");
    }

    #[test]
    fn a_lower_misfit_elsewhere_is_ill_determined() {
        // The bowl's bottom is at 6, the depth was selected at 5.
        let c = DepthConfidence::from_samples(
            5.0,
            &samples(5.0, |t| 1e-6 * (1.0 + (t - 6.0).powi(2))),
            &ConfidenceOptions::default(),
        );
        assert!(!c.well_determined);
        let reason = c.reason.clone().unwrap();
        assert!(reason.contains("at T = 6.00"), "{reason}");
        assert!(ill_determined_message(std::slice::from_ref(&c), None).is_some());
    }

    #[test]
    fn a_bowl_wider_than_a_tenth_of_the_depth_is_ill_determined_on_that_side() {
        // Steep below, shallow above: the upper crossing lies 1.5 T above 10.
        let c = DepthConfidence::from_samples(
            10.0,
            &samples(10.0, |t| {
                let x = t - 10.0;
                1e-6 * (1.0 + if x < 0.0 { 1.0 } else { 0.02 / 2.25 } * x * x)
            }),
            &ConfidenceOptions::default(),
        );
        assert!(!c.well_determined, "{c:?}");
        let hi = c.interval[1].unwrap();
        assert!(hi > 11.0 && hi < 12.0, "{hi}");
        assert!(c.interval[0].unwrap() > 9.8);
    }
}
