//! A capture request (the body of `POST /api/v1/captures`), its validation,
//! and the plan it compiles to: a list of frames, each with a stable index,
//! grouped into stacks (one stack per pitch: the phases Eq. 6 separates
//! together, re-taken as a unit).

use lamina_drivers::Pattern;
use lamina_solver::Medium;
use lamina_solver::medium_fit::MediumFitOptions;
use lamina_solver::pattern::CheckerPattern;
use lamina_solver::pipeline::{DepthChoice, MediumChoice, Method, SelectMethod, SolveOptions};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

/// Smallest pitch: at 1 px the phases of a third of a square coincide.
pub const MIN_PITCH_PX: u32 = 2;
/// Phases per pitch: at least 2 (Eq. 6 needs a max and a min), at most 8.
pub const PHASES_RANGE: (u32, u32) = (2, 8);
/// Exposure range, µs (1 µs to 10 s).
pub const EXPOSURE_RANGE_US: (u32, u32) = (1, 10_000_000);
/// Gain range (linear).
pub const GAIN_RANGE: (f64, f64) = (0.1, 64.0);
/// Largest pitch of the plan (a projector may hold less: half its shorter side).
pub const MAX_PITCH_PX: u32 = 1024;
/// Most pitches in a capture.
pub const MAX_PITCHES: usize = 64;
/// Most depths a solve recovers.
pub const MAX_DEPTHS: usize = 8;
/// Longest label, characters.
pub const MAX_LABEL_CHARS: usize = 200;

/// A label as the API document states it: no control characters (what
/// `char::is_control` finds: U+0000 to U+001F and U+007F to U+009F).
pub fn label_pattern() -> &'static str {
    "^[^\\u0000-\\u001F\\u007F-\\u009F]*$"
}

/// Whether `label` is one a capture or scan takes.
pub fn label_ok(label: &str) -> bool {
    label.chars().count() <= MAX_LABEL_CHARS && !label.chars().any(char::is_control)
}

/// `[capture]`: what a capture request gets for each field it leaves out.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CaptureDefaults {
    /// Checker pitches, px.
    pub pitches: Vec<u32>,
    /// Phases per pitch (diagonal shifts of `round(k·p/phases)`).
    pub phases: u32,
    /// Exposure, µs.
    pub exposure_us: u32,
    /// Camera gain (linear).
    pub gain: f64,
    /// Take a dark frame (projector black) before the patterns.
    pub dark_frame: bool,
    /// Take a flat frame (projector white) before the patterns.
    pub flat_frame: bool,
    /// Time allowed for one frame beyond its exposure and readout, ms.
    pub frame_timeout_ms: u64,
    /// Re-takes of a pitch's stack allowed per capture before it fails.
    pub max_retakes: u32,
}

impl Default for CaptureDefaults {
    fn default() -> Self {
        Self {
            pitches: (3..=20).collect(),
            phases: 3,
            exposure_us: 10_000,
            gain: 1.0,
            dark_frame: false,
            flat_frame: false,
            frame_timeout_ms: 2_000,
            max_retakes: 3,
        }
    }
}

impl CaptureDefaults {
    /// The pitches, phases, exposure and gain are in the ranges a request's
    /// are held to.
    pub fn validate(&self) -> Result<(), InvalidField> {
        check_pitches(&self.pitches, self.phases)?;
        check_exposure(self.exposure_us, self.gain)
    }
}

/// A field of a request that is out of range.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct InvalidField {
    /// The field (`pitches`, `exposure_us`…).
    pub field: &'static str,
    /// What is wrong, with the accepted range.
    pub message: String,
}

fn invalid(field: &'static str, message: impl Into<String>) -> InvalidField {
    InvalidField {
        field,
        message: message.into(),
    }
}

/// `POST /api/v1/captures`: every field is optional; `{}` captures with the
/// daemon's defaults. Unknown fields are refused.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CaptureRequest {
    /// Checker pitches in projector px (default 3…20).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pitches: Option<Vec<u32>>,
    /// Phases per pitch (default 3): diagonal shifts `round(k·p/phases)`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub phases: Option<u32>,
    /// Camera exposure, µs.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub exposure_us: Option<u32>,
    /// Camera gain (linear).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gain: Option<f64>,
    /// Free text shown in listings (≤ 200 characters).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub label: Option<String>,
    /// Take a dark frame first.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dark_frame: Option<bool>,
    /// Take a flat (white) frame first.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub flat_frame: Option<bool>,
    /// How to solve the capture once its frames are in.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub solve: Option<SolveRequest>,
    /// Capture even though the rig needs an alignment and has none (the
    /// camera frame is then stretched onto the projector grid).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub allow_uncalibrated: Option<bool>,
    /// Run the drift check first and fail if the rig moved more than
    /// `[calibration] drift_threshold_px` since its alignment.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub drift_check: Option<bool>,
}

/// Solve options of a capture (the `lamina solve` flags of the same names).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SolveRequest {
    /// Optical depths to recover; absent = select them automatically.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub depths: Option<Vec<f64>>,
    /// `model` (default) or `hfi`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<String>)]
    pub method: Option<Method>,
    /// `model` (default) or `paper`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<String>)]
    pub select: Option<SelectMethod>,
    /// Relative λ of Eq. 15, in (0, 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lambda: Option<f64>,
    /// Also compute the relative thickness map.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub thickness: Option<bool>,
    /// Skip the solve: store the raw capture only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub skip: Option<bool>,
    /// With `depths`: run the depth selection as well and record what it
    /// would have chosen alone (the summary's diagnostics,
    /// `selection_alone`), without changing the slices. A scan asks it of
    /// its tiles when it selected their depths on sample tiles.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub record_selection: Option<bool>,
    /// `given` (solve with the rig's medium, or `medium_parameters`) or
    /// `fit` (fit the medium's PSF to this capture's frames first, which
    /// takes minutes: see the README's "Fitting the medium"; the fit selects
    /// the depths, so not with `depths`). Absent: `fit` when the config says
    /// `[medium] fit = true` and the depths are selected, else `given`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<String>)]
    pub medium: Option<MediumMode>,
    /// The medium to solve with instead of the rig's: a `summary.json`'s
    /// `medium.parameters` (`q`, `sigma_per_px`, `psf_radius_px`, and
    /// `psf_family` for a fitted one). A scan passes the medium it fitted
    /// on its first tile to every other tile so.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Object>)]
    pub medium_parameters: Option<Medium>,
}

/// `solve.medium`: which medium a solve uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum MediumMode {
    /// The rig's (or the request's `medium_parameters`).
    Given,
    /// Fitted to the capture's frames before the depths are selected.
    Fit,
}

/// Which kind of frame a planned frame is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PlannedKind {
    /// Projector black.
    Dark,
    /// Projector white.
    Flat,
    /// A checker pattern.
    Pattern,
}

/// One frame of the plan.
#[derive(Clone, Debug, PartialEq)]
pub struct PlannedFrame {
    /// Position in the plan, 0-based, stable across re-takes.
    pub index: usize,
    /// Dark, flat or pattern.
    pub kind: PlannedKind,
    /// The checker, for pattern frames.
    pub checker: Option<CheckerPattern>,
    /// Phase number within its pitch (0-based; 0 for dark/flat).
    pub phase: u32,
}

impl PlannedFrame {
    /// What the projector shows.
    pub fn pattern(&self) -> Pattern {
        match (self.kind, self.checker) {
            (PlannedKind::Dark, _) => Pattern::Black,
            (PlannedKind::Flat, _) => Pattern::White,
            (PlannedKind::Pattern, Some(c)) => Pattern::Checker(c),
            (PlannedKind::Pattern, None) => unreachable!("pattern frames carry a checker"),
        }
    }
}

/// A validated capture: every field resolved against the defaults.
#[derive(Clone, Debug)]
pub struct CaptureSettings {
    /// Pitches, px, in capture order.
    pub pitches: Vec<u32>,
    /// Phases per pitch.
    pub phases: u32,
    /// Exposure, µs.
    pub exposure_us: u32,
    /// Gain.
    pub gain: f64,
    /// Label.
    pub label: Option<String>,
    /// Dark frame first.
    pub dark_frame: bool,
    /// Flat frame first.
    pub flat_frame: bool,
    /// Solver options; `None` = do not solve.
    pub solve: Option<SolveOptions>,
    /// Frame timeout beyond exposure + readout, ms.
    pub frame_timeout_ms: u64,
    /// Stack re-takes allowed.
    pub max_retakes: u32,
    /// Capture without a needed alignment.
    pub allow_uncalibrated: bool,
    /// Drift check before the patterns.
    pub drift_check: bool,
    /// The request's `solve.medium` (absent: the config decides).
    pub medium: Option<MediumMode>,
    /// The request's `solve.medium_parameters`.
    pub medium_parameters: Option<Medium>,
}

impl CaptureSettings {
    /// The medium a solve of this capture starts from, and its options
    /// (`None` when it is not solved): the request's `medium_parameters`,
    /// else `recorded` (the capture's or the rig's); the medium is fitted
    /// first when the request asks, or, when it says nothing and selects
    /// its depths, when `fit_by_default` (`[medium] fit`): given depths are
    /// optical depths of the given medium.
    pub fn solve_with(
        &self,
        recorded: Medium,
        fit_by_default: bool,
        fit: &MediumFitOptions,
    ) -> Option<(Medium, SolveOptions)> {
        let mut opts = self.solve.clone()?;
        let fits = match self.medium {
            Some(MediumMode::Fit) => true,
            Some(MediumMode::Given) => false,
            None => fit_by_default && opts.depths == DepthChoice::Auto,
        };
        opts.medium = if fits {
            MediumChoice::Fit(fit.clone())
        } else {
            MediumChoice::Given
        };
        Some((self.medium_parameters.unwrap_or(recorded), opts))
    }

    /// The frames, stack by stack: dark and flat (one stack each), then one
    /// stack per pitch.
    pub fn stacks(&self) -> Vec<Vec<PlannedFrame>> {
        let mut stacks = Vec::new();
        let mut index = 0;
        let mut single = |kind| {
            let f = PlannedFrame {
                index,
                kind,
                checker: None,
                phase: 0,
            };
            index += 1;
            vec![f]
        };
        if self.dark_frame {
            stacks.push(single(PlannedKind::Dark));
        }
        if self.flat_frame {
            stacks.push(single(PlannedKind::Flat));
        }
        for &p in &self.pitches {
            let stack: Vec<PlannedFrame> = phase_shifts(p, self.phases)
                .into_iter()
                .enumerate()
                .map(|(k, s)| PlannedFrame {
                    index: index + k,
                    kind: PlannedKind::Pattern,
                    checker: Some(CheckerPattern {
                        pitch_px: p,
                        shift_px: s,
                    }),
                    phase: k as u32,
                })
                .collect();
            index += stack.len();
            stacks.push(stack);
        }
        stacks
    }

    /// Number of frames in the plan.
    pub fn frame_count(&self) -> usize {
        self.pitches.len() * self.phases as usize
            + usize::from(self.dark_frame)
            + usize::from(self.flat_frame)
    }
}

/// Diagonal shifts of a pitch: `s_x = s_y = round(k·p/phases)`, `k < phases`
/// (for 3 phases this is the `diagonal3` scheme).
pub fn phase_shifts(pitch_px: u32, phases: u32) -> Vec<[i64; 2]> {
    lamina_pattern::diagonal_shifts(pitch_px, phases)
}

/// Pitches must be ≥ 2, distinct, at least `phases` (so the shifts differ) and
/// at most 1024 px.
pub fn check_pitches(pitches: &[u32], phases: u32) -> Result<(), InvalidField> {
    if !(PHASES_RANGE.0..=PHASES_RANGE.1).contains(&phases) {
        return Err(invalid(
            "phases",
            format!(
                "phases {phases} is out of range: Eq. 6 needs {} to {} phases per pitch",
                PHASES_RANGE.0, PHASES_RANGE.1
            ),
        ));
    }
    if pitches.is_empty() {
        return Err(invalid("pitches", "at least one pitch is needed"));
    }
    if pitches.len() > MAX_PITCHES {
        return Err(invalid("pitches", format!("at most {MAX_PITCHES} pitches")));
    }
    for (i, &p) in pitches.iter().enumerate() {
        if p < MIN_PITCH_PX.max(phases) || p > MAX_PITCH_PX {
            return Err(invalid(
                "pitches",
                format!(
                    "pitch {p} px is out of range: pitches must be {} to {MAX_PITCH_PX} px (at least the number of phases, {phases})",
                    MIN_PITCH_PX.max(phases)
                ),
            ));
        }
        if pitches[..i].contains(&p) {
            return Err(invalid("pitches", format!("pitch {p} px appears twice")));
        }
    }
    Ok(())
}

/// Exposure and gain in range.
pub fn check_exposure(exposure_us: u32, gain: f64) -> Result<(), InvalidField> {
    if !(EXPOSURE_RANGE_US.0..=EXPOSURE_RANGE_US.1).contains(&exposure_us) {
        return Err(invalid(
            "exposure_us",
            format!(
                "exposure {exposure_us} µs is out of range ({} µs to {} s)",
                EXPOSURE_RANGE_US.0,
                EXPOSURE_RANGE_US.1 / 1_000_000
            ),
        ));
    }
    if !(gain >= GAIN_RANGE.0 && gain <= GAIN_RANGE.1) {
        return Err(invalid(
            "gain",
            format!(
                "gain {gain} is out of range ({} to {})",
                GAIN_RANGE.0, GAIN_RANGE.1
            ),
        ));
    }
    Ok(())
}

impl CaptureRequest {
    /// Resolves the request against `defaults` and checks every field; the
    /// largest pitch must also fit the projector (`projector` = width, height).
    pub fn resolve(
        &self,
        defaults: &CaptureDefaults,
        projector: (u32, u32),
    ) -> Result<CaptureSettings, InvalidField> {
        let phases = self.phases.unwrap_or(defaults.phases);
        // Without pitches, the default ones this phase count and this
        // projector allow (more phases than a pitch has pixels would repeat
        // shifts; a pitch over half the projector has no checker).
        let pitches = self.pitches.clone().unwrap_or_else(|| {
            let side = projector.0.min(projector.1);
            defaults
                .pitches
                .iter()
                .copied()
                .filter(|&p| p >= MIN_PITCH_PX.max(phases) && 2 * p <= side)
                .collect()
        });
        check_pitches(&pitches, phases)?;
        let side = projector.0.min(projector.1);
        if let Some(&p) = pitches.iter().find(|&&p| 2 * p > side) {
            return Err(invalid(
                "pitches",
                format!(
                    "pitch {p} px does not fit the {}x{} projector: at most {} px",
                    projector.0,
                    projector.1,
                    side / 2
                ),
            ));
        }
        let exposure_us = self.exposure_us.unwrap_or(defaults.exposure_us);
        let gain = self.gain.unwrap_or(defaults.gain);
        check_exposure(exposure_us, gain)?;
        if let Some(l) = &self.label
            && !label_ok(l)
        {
            return Err(invalid(
                "label",
                format!(
                    "a label is at most {MAX_LABEL_CHARS} characters, without control characters"
                ),
            ));
        }
        let solve = match &self.solve {
            Some(s) if s.skip == Some(true) => None,
            s => Some(solve_options(s.as_ref())?),
        };
        if let Some(s) = &self.solve
            && s.medium == Some(MediumMode::Fit)
            && s.depths.is_some()
        {
            return Err(invalid(
                "solve.medium",
                "a fitted medium selects the depths itself (its depths are not the optical \
                 depths of Eq. 4): leave out solve.depths, or solve with medium \"given\"",
            ));
        }
        let medium_parameters = self.solve.as_ref().and_then(|s| s.medium_parameters);
        if let Some(m) = &medium_parameters {
            m.validate()
                .map_err(|e| invalid("solve.medium_parameters", e.to_string()))?;
        }
        Ok(CaptureSettings {
            pitches,
            phases,
            exposure_us,
            gain,
            label: self.label.clone(),
            dark_frame: self.dark_frame.unwrap_or(defaults.dark_frame),
            flat_frame: self.flat_frame.unwrap_or(defaults.flat_frame),
            solve,
            frame_timeout_ms: defaults.frame_timeout_ms,
            max_retakes: defaults.max_retakes,
            allow_uncalibrated: self.allow_uncalibrated.unwrap_or(false),
            drift_check: self.drift_check.unwrap_or(false),
            medium: self.solve.as_ref().and_then(|s| s.medium),
            medium_parameters,
        })
    }
}

fn solve_options(s: Option<&SolveRequest>) -> Result<SolveOptions, InvalidField> {
    let mut opts = SolveOptions::default();
    let Some(s) = s else { return Ok(opts) };
    if let Some(d) = &s.depths {
        if d.is_empty() || d.len() > MAX_DEPTHS {
            return Err(invalid(
                "solve.depths",
                format!("give 1 to {MAX_DEPTHS} depths, or leave it out"),
            ));
        }
        if let Some(t) = d.iter().find(|&&t| !(t > 1.0 && t <= 1000.0)) {
            return Err(invalid(
                "solve.depths",
                format!(
                    "optical depth T = {t} must be in (1, 1000] (the RTE series diverges at T <= 1)"
                ),
            ));
        }
        let mut sorted = d.clone();
        sorted.sort_by(f64::total_cmp);
        opts.depths = if s.record_selection == Some(true) {
            DepthChoice::GivenRecordingSelection(sorted)
        } else {
            DepthChoice::Given(sorted)
        };
    }
    // `record_selection` without depths asks for nothing more: the
    // selection chooses the depths anyway, and its choice is the result.
    if let Some(m) = s.method {
        opts.method = m;
    }
    if let Some(m) = s.select {
        opts.select = m;
    }
    if let Some(l) = s.lambda {
        if !(l > 0.0 && l < 1.0) {
            return Err(invalid(
                "solve.lambda",
                format!("lambda {l} must be in (0, 1): it is relative to λ_max of each pixel"),
            ));
        }
        opts.lambda_rel = l;
    }
    if s.thickness == Some(true) {
        opts.thickness_patch = Some(lamina_solver::thickness::DEFAULT_PATCH);
    }
    Ok(opts)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn resolve(json: &str) -> Result<CaptureSettings, InvalidField> {
        let req: CaptureRequest = serde_json::from_str(json).unwrap();
        req.resolve(&CaptureDefaults::default(), (96, 96))
    }

    #[test]
    fn empty_request_is_the_papers_54_frame_plan() {
        let s = resolve("{}").unwrap();
        let stacks = s.stacks();
        assert_eq!(stacks.len(), 18);
        assert_eq!(s.frame_count(), 54);
        let frames: Vec<_> = stacks.concat();
        assert_eq!(frames.len(), 54);
        for (i, f) in frames.iter().enumerate() {
            assert_eq!(f.index, i);
        }
        // Same shifts as the solver's diagonal3 scheme.
        let want = lamina_solver::pattern::PhaseScheme::Diagonal3
            .plan(&lamina_solver::pattern::default_pitches());
        let got: Vec<_> = frames.iter().map(|f| f.checker.unwrap()).collect();
        assert_eq!(got, want);
        assert!(s.solve.is_some());
    }

    #[test]
    fn dark_and_flat_come_first_as_their_own_stacks() {
        let s = resolve(r#"{"dark_frame": true, "flat_frame": true, "pitches": [4, 8]}"#).unwrap();
        let stacks = s.stacks();
        assert_eq!(stacks.len(), 4);
        assert_eq!(stacks[0][0].pattern(), Pattern::Black);
        assert_eq!(stacks[1][0].pattern(), Pattern::White);
        assert_eq!(stacks[3][2].index, 7);
        assert_eq!(s.frame_count(), 8);
    }

    #[test]
    fn out_of_range_fields_name_the_field() {
        for (json, field) in [
            (r#"{"pitches": [0]}"#, "pitches"),
            (r#"{"pitches": [1]}"#, "pitches"),
            (r#"{"pitches": [100000]}"#, "pitches"),
            (r#"{"pitches": [50]}"#, "pitches"), // 2·50 > 96
            (r#"{"pitches": []}"#, "pitches"),
            (r#"{"pitches": [5, 5]}"#, "pitches"),
            (r#"{"phases": 1}"#, "phases"),
            (r#"{"phases": 0}"#, "phases"),
            (r#"{"exposure_us": 0}"#, "exposure_us"),
            (r#"{"exposure_us": 4000000000}"#, "exposure_us"),
            (r#"{"gain": -1}"#, "gain"),
            (r#"{"gain": 1e9}"#, "gain"),
            (r#"{"solve": {"depths": [0.5]}}"#, "solve.depths"),
            (r#"{"solve": {"lambda": 2}}"#, "solve.lambda"),
        ] {
            let e = resolve(json).unwrap_err();
            assert_eq!(e.field, field, "{json}: {}", e.message);
        }
    }

    #[test]
    fn unknown_fields_and_negative_exposures_do_not_parse() {
        for json in [
            r#"{"pitch": [3]}"#,
            r#"{"exposure_us": -5}"#,
            r#"{"solve": {"depth": [5]}}"#,
            r#"{"solve": {"method": "magic"}}"#,
        ] {
            assert!(
                serde_json::from_str::<CaptureRequest>(json).is_err(),
                "{json}"
            );
        }
    }

    #[test]
    fn the_medium_is_fitted_when_the_request_or_else_the_config_asks() {
        let rig = Medium::default();
        let fit = |json: &str, by_default: bool| {
            let (medium, opts) = resolve(json)
                .unwrap()
                .solve_with(rig, by_default, &MediumFitOptions::default())
                .unwrap();
            (medium, matches!(opts.medium, MediumChoice::Fit(_)))
        };
        assert_eq!(fit("{}", false), (rig, false));
        assert_eq!(fit("{}", true), (rig, true), "[medium] fit = true");
        assert_eq!(fit(r#"{"solve": {"medium": "given"}}"#, true), (rig, false));
        assert_eq!(fit(r#"{"solve": {"medium": "fit"}}"#, false), (rig, true));
        // Given depths are optical depths of the given medium.
        assert_eq!(fit(r#"{"solve": {"depths": [5, 15]}}"#, true), (rig, false));
        let both = resolve(r#"{"solve": {"medium": "fit", "depths": [5, 15]}}"#).unwrap_err();
        assert_eq!(both.field, "solve.medium");
        // A scan's tile solved with the medium fitted on its first tile.
        let fitted = r#"{"solve": {"medium": "given", "medium_parameters": {"q": 0.5,
            "sigma_per_px": 2.0, "psf_family": {"kind": "core_tail", "core_px": 0.4,
            "core_growth": 0.6, "tail_px": 1.5, "tail_growth": 0.8, "tail_weight": 0.3,
            "weight_growth": 0.5}}}}"#;
        let (medium, fitting) = fit(fitted, true);
        assert!(!fitting);
        assert_eq!((medium.q, medium.sigma_per_px), (0.5, 2.0));
        assert!(!medium.psf_family.is_rte());
        // Not solved: nothing to fit.
        assert!(
            resolve(r#"{"solve": {"skip": true}}"#)
                .unwrap()
                .solve_with(rig, true, &MediumFitOptions::default())
                .is_none()
        );
        // A medium out of range is refused with the field.
        let bad = resolve(r#"{"solve": {"medium_parameters": {"q": 1.5}}}"#).unwrap_err();
        assert_eq!(bad.field, "solve.medium_parameters");
        assert!(bad.message.contains("q = 1.5"), "{}", bad.message);
    }

    #[test]
    fn solve_options_follow_the_request() {
        let s = resolve(r#"{"solve": {"depths": [15, 5], "method": "hfi", "thickness": true}}"#)
            .unwrap();
        let o = s.solve.unwrap();
        assert_eq!(o.depths, DepthChoice::Given(vec![5.0, 15.0]));
        assert_eq!(o.method, Method::Hfi);
        assert!(o.thickness_patch.is_some());
        assert!(
            resolve(r#"{"solve": {"skip": true}}"#)
                .unwrap()
                .solve
                .is_none()
        );
    }
}
