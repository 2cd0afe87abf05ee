//! Writers for a run's `results/` directory: recovered slices, the depth
//! profile (JSON + SVG plot) and the thickness map (TIFF + colour-mapped PNG).
//!
//! The SVG plot and the colour bar's digits are drawn by hand: a line plot and
//! a 3×5 pixel font are a few dozen lines, and no small, well-kept crate does
//! either without pulling in a font stack or a plotting framework.

use std::fmt::Write as _;
use std::path::Path;

use image::{Rgb, RgbImage};
use lamina_solver::Plane;
use serde::{Deserialize, Deserializer, Serialize};

use crate::error::{CaptureError, Result};
use crate::image_io::{
    encode_png, robust_range, write_bytes, write_png_u8_preview, write_tiff_f32,
};
use crate::ome_stack::{Provenance, write_ome_stack};

fn ensure_dir(dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| CaptureError::io(dir, e))
}

/// Write recovered slice `index`, at optical depth `depth`, as
/// `slice_<index>.tiff` (a one-plane OME-TIFF, 32-bit float, exact, with the
/// metadata of [`crate::ome_stack`]) and `slice_<index>.png` (8-bit preview
/// over [`robust_range`]). Creates `results_dir` if needed.
pub fn write_slice(
    results_dir: &Path,
    index: usize,
    plane: &Plane,
    depth: f64,
    provenance: &Provenance,
) -> Result<()> {
    ensure_dir(results_dir)?;
    write_ome_stack(
        &results_dir.join(format!("slice_{index}.tiff")),
        &[plane],
        &[depth],
        provenance,
    )?;
    write_png_u8_preview(
        &results_dir.join(format!("slice_{index}.png")),
        plane,
        robust_range(plane),
    )
}

/// A depth-selection score `f(T)` over the candidate depths, and the depths
/// selected from it.
///
/// Non-finite scores are written to JSON as `null` and read back as NaN.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct DepthProfile {
    /// Candidate optical depths `T`.
    pub candidates: Vec<f64>,
    /// The score at each candidate (same length).
    #[serde(deserialize_with = "nullable_f64s")]
    pub score: Vec<f64>,
    /// What the score is (axis label), e.g. `"f(T)"`.
    pub score_name: String,
    /// The selected depths.
    pub selected: Vec<f64>,
    /// How they were selected, e.g. `"peaks"`.
    pub method: String,
    /// Anything else worth keeping (thresholds, timings).
    #[serde(default)]
    pub extra: serde_json::Value,
    /// The model-based selection's evidence: for each selected depth, the
    /// model misfit as that depth moves with the others held, and whether it
    /// pins the depth. When present, the SVG plots these curves instead of
    /// `score` (absent for `--select paper` and in older results).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub confidence: Vec<lamina_solver::select::DepthConfidence>,
}

fn nullable_f64s<'de, D: Deserializer<'de>>(d: D) -> std::result::Result<Vec<f64>, D::Error> {
    let v: Vec<Option<f64>> = Vec::deserialize(d)?;
    Ok(v.into_iter().map(|x| x.unwrap_or(f64::NAN)).collect())
}

/// Write `depth_profile.json` and `depth_profile.svg` (a line plot of the score
/// over the candidates with each selected depth marked by a labelled vertical
/// line). Creates `results_dir` if needed.
pub fn write_depth_profile(results_dir: &Path, profile: &DepthProfile) -> Result<()> {
    let svg_path = results_dir.join("depth_profile.svg");
    let svg = depth_profile_svg(profile).map_err(|r| CaptureError::invalid(&svg_path, r))?;
    ensure_dir(results_dir)?;
    let json_path = results_dir.join("depth_profile.json");
    let mut json = serde_json::to_string_pretty(profile)
        .map_err(|e| CaptureError::invalid(&json_path, e.to_string()))?;
    json.push('\n');
    write_bytes(&json_path, json.as_bytes())?;
    write_bytes(&svg_path, svg.as_bytes())
}

fn xml_escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// Finite min and max of `values`, widened when empty or degenerate.
fn span(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
    if lo > hi {
        // No finite value at all.
        (0.0, 1.0)
    } else if hi - lo <= 1e-12 * lo.abs().max(1.0) {
        (lo - 0.5, hi + 0.5)
    } else {
        (lo, hi)
    }
}

/// "Nice" ticks (1, 2, 5 × 10^k) covering `[lo, hi]`, and the decimals to print.
fn nice_ticks(lo: f64, hi: f64, target: usize) -> (Vec<f64>, usize) {
    let raw = (hi - lo) / target.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    // The 1-2-5 step whose tick count is nearest the target.
    let count = |s: f64| ((hi - lo) / s - target as f64).abs();
    let step = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .min_by(|a, b| count(*a).total_cmp(&count(*b)))
        .expect("non-empty");
    let decimals = (-step.log10().floor()).max(0.0) as usize;
    let first = (lo / step).ceil() as i64;
    let last = (hi / step).floor() as i64;
    let ticks = (first..=last).map(|k| k as f64 * step).collect();
    (ticks, decimals)
}

/// Width and left, right and bottom margins of the depth-profile plots, px.
const W: f64 = 720.0;
const ML: f64 = 80.0;
const MR: f64 = 30.0;
const MB: f64 = 60.0;

/// The SVG text of [`write_depth_profile`]'s plot: the misfit curves of
/// [`DepthProfile::confidence`] when there are any, else the score over the
/// candidates. Fails when `candidates` and `score` differ in length.
pub fn depth_profile_svg(p: &DepthProfile) -> std::result::Result<String, String> {
    if !p.confidence.is_empty() {
        return misfit_curves_svg(p);
    }
    if p.candidates.len() != p.score.len() {
        return Err(format!(
            "{} candidates but {} scores",
            p.candidates.len(),
            p.score.len()
        ));
    }
    const H: f64 = 440.0;
    const MT: f64 = 50.0;
    let (x0, x1) = span(p.candidates.iter().chain(&p.selected).copied());
    let (y0, y1) = {
        let (a, b) = span(p.score.iter().copied());
        let pad = 0.05 * (b - a);
        (a - pad, b + pad)
    };
    let px = |x: f64| ML + (x - x0) / (x1 - x0) * (W - ML - MR);
    let py = |y: f64| H - MB - (y - y0) / (y1 - y0) * (H - MT - MB);
    let mut s = String::new();
    let _ = writeln!(
        s,
        r#"<?xml version="1.0" encoding="UTF-8"?>
<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" viewBox="0 0 {W} {H}" font-family="sans-serif" font-size="12">
<rect width="100%" height="100%" fill="white"/>
<text class="title" x="{}" y="24" text-anchor="middle" font-size="15">Which depths the pixels use: the peaks are the layers ({})</text>"#,
        W / 2.0,
        xml_escape(&p.method)
    );
    // Axes box and ticks, as paths (lines are reserved for the selected depths).
    let (bl, br, bt, bb) = (ML, W - MR, MT, H - MB);
    let (xt, xd) = nice_ticks(x0, x1, 8);
    let (yt, yd) = nice_ticks(y0, y1, 6);
    write_axes(
        &mut s,
        [bl, br, bt, bb, H],
        &labelled(&xt, xd, px),
        &labelled(&yt, yd, py),
        "candidate optical depth T",
        &p.score_name,
    );
    // The curve, broken where the score is not finite.
    let mut run: Vec<String> = Vec::new();
    let flush = |run: &mut Vec<String>, s: &mut String| {
        if !run.is_empty() {
            let _ = writeln!(
                s,
                r##"<polyline class="score" points="{}" fill="none" stroke="#1f77b4" stroke-width="1.5"/>"##,
                run.join(" ")
            );
            run.clear();
        }
    };
    for (&t, &v) in p.candidates.iter().zip(&p.score) {
        if t.is_finite() && v.is_finite() {
            run.push(format!("{:.2},{:.2}", px(t), py(v)));
        } else {
            flush(&mut run, &mut s);
        }
    }
    flush(&mut run, &mut s);
    for &d in &p.selected {
        let x = px(d);
        let _ = writeln!(
            s,
            r##"<line class="selected-depth" x1="{x:.2}" y1="{bt}" x2="{x:.2}" y2="{bb}" stroke="#d62728" stroke-dasharray="5 3"/>
<text class="selected-label" x="{:.2}" y="{}" fill="#d62728">T = {d:.2}</text>"##,
            x + 3.0,
            bt + 14.0
        );
    }
    s.push_str("</svg>\n");
    Ok(s)
}

/// Ticks `values` at their plot positions `at(value)`, labelled with
/// `decimals` decimals.
fn labelled(values: &[f64], decimals: usize, at: impl Fn(f64) -> f64) -> Vec<(f64, String)> {
    values
        .iter()
        .map(|&t| (at(t), format!("{t:.decimals$}")))
        .collect()
}

/// The axes box of a plot whose box is `[left, right, top, bottom]` in an
/// image `height` tall, its ticks at `(position, label)` and axis labels.
fn write_axes(
    s: &mut String,
    [bl, br, bt, bb, height]: [f64; 5],
    x_ticks: &[(f64, String)],
    y_ticks: &[(f64, String)],
    x_label: &str,
    y_label: &str,
) {
    let _ = writeln!(
        s,
        r#"<path class="axes" d="M{bl},{bt} L{bl},{bb} L{br},{bb}" fill="none" stroke="black"/>"#
    );
    let mut ticks_d = String::new();
    for (x, label) in x_ticks {
        let _ = write!(ticks_d, "M{x:.2},{bb} L{x:.2},{} ", bb + 5.0);
        let _ = writeln!(
            s,
            r#"<text class="tick" x="{x:.2}" y="{}" text-anchor="middle">{label}</text>"#,
            bb + 18.0
        );
    }
    for (y, label) in y_ticks {
        let _ = write!(ticks_d, "M{bl},{y:.2} L{},{y:.2} ", bl - 5.0);
        let _ = writeln!(
            s,
            r#"<text class="tick" x="{}" y="{:.2}" text-anchor="end">{label}</text>"#,
            bl - 8.0,
            y + 4.0
        );
    }
    let _ = writeln!(
        s,
        r#"<path class="ticks" d="{}" stroke="black"/>"#,
        ticks_d.trim_end()
    );
    let _ = writeln!(
        s,
        r#"<text class="axis-label" x="{}" y="{}" text-anchor="middle">{}</text>"#,
        (bl + br) / 2.0,
        height - 18.0,
        xml_escape(x_label)
    );
    let _ = writeln!(
        s,
        r#"<text class="axis-label" x="20" y="{0}" text-anchor="middle" transform="rotate(-90 20 {0})">{1}</text>"#,
        (bt + bb) / 2.0,
        xml_escape(y_label)
    );
}

/// Colours of the misfit curves, one per selected depth (matplotlib's tab10).
const CURVE_COLOURS: [&str; 4] = ["#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd"];

/// The plot of the model-based selection's evidence: for each selected depth
/// the model misfit (log scale) as that depth moves with the others held, the
/// selected minima marked, each with its interval and verdict.
fn misfit_curves_svg(p: &DepthProfile) -> std::result::Result<String, String> {
    for c in &p.confidence {
        if c.moved_to.len() != c.misfit.len() {
            return Err(format!(
                "the curve of T = {:.2} has {} depths but {} misfits",
                c.depth,
                c.moved_to.len(),
                c.misfit.len()
            ));
        }
    }
    const H: f64 = 460.0;
    const MT: f64 = 62.0;
    let log = |j: f64| if j > 0.0 { j.log10() } else { f64::NAN };
    let (x0, x1) = span(
        p.confidence
            .iter()
            .flat_map(|c| c.moved_to.iter().copied().chain([c.depth])),
    );
    let (x0, x1) = (x0 - 0.02 * (x1 - x0), x1 + 0.02 * (x1 - x0));
    let (y0, y1) = span(
        p.confidence
            .iter()
            .flat_map(|c| c.misfit.iter().map(|&j| log(j))),
    );
    // Whole decades, at least one.
    let (y0, y1) = (y0.floor(), y1.ceil().max(y0.floor() + 1.0));
    let px = |x: f64| ML + (x - x0) / (x1 - x0) * (W - ML - MR);
    let py = |y: f64| H - MB - (y - y0) / (y1 - y0) * (H - MT - MB);
    let (bl, br, bt, bb) = (ML, W - MR, MT, H - MB);
    let mut s = String::new();
    let _ = writeln!(
        s,
        r#"<?xml version="1.0" encoding="UTF-8"?>
<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" viewBox="0 0 {W} {H}" font-family="sans-serif" font-size="12">
<rect width="100%" height="100%" fill="white"/>
<text class="title" x="{0}" y="22" text-anchor="middle" font-size="15">How firmly the frames fix each selected depth</text>
<text class="subtitle" x="{0}" y="40" text-anchor="middle">model misfit as one depth moves with the others held: a sharp dip at the marked depth means it is well determined</text>"#,
        W / 2.0
    );
    let (xt, xd) = nice_ticks(x0, x1, 8);
    let decades = (y1 - y0).round() as i64;
    let every = (decades / 6).max(1) as usize;
    let y_ticks: Vec<(f64, String)> = (0..=decades)
        .step_by(every)
        .map(|k| {
            let e = y0 as i64 + k;
            (py(e as f64), format!("1e{e}"))
        })
        .collect();
    write_axes(
        &mut s,
        [bl, br, bt, bb, H],
        &labelled(&xt, xd, px),
        &y_ticks,
        "optical depth T the layer is moved to",
        "model misfit (share of the frames unexplained, log scale)",
    );
    for (i, c) in p.confidence.iter().enumerate() {
        let colour = CURVE_COLOURS[i % CURVE_COLOURS.len()];
        // The interval where the misfit stays near its minimum.
        if let [Some(lo), Some(hi)] = c.interval {
            let (a, b) = (px(lo.max(x0)), px(hi.min(x1)));
            let _ = writeln!(
                s,
                r#"<rect class="confidence-interval" x="{a:.2}" y="{bt}" width="{:.2}" height="{}" fill="{colour}" fill-opacity="0.15"/>"#,
                (b - a).max(1.0),
                bb - bt
            );
        }
        let points: Vec<String> = c
            .moved_to
            .iter()
            .zip(&c.misfit)
            .filter(|(t, j)| t.is_finite() && log(**j).is_finite())
            .map(|(&t, &j)| format!("{:.2},{:.2}", px(t), py(log(j))))
            .collect();
        let _ = writeln!(
            s,
            r#"<polyline class="misfit-curve" points="{}" fill="none" stroke="{colour}" stroke-width="1.5"/>"#,
            points.join(" ")
        );
        let at = c
            .moved_to
            .iter()
            .zip(&c.misfit)
            .find(|(t, _)| (**t - c.depth).abs() < 1e-6)
            .map(|(_, &j)| log(j));
        if let Some(y) = at.filter(|y| y.is_finite()) {
            let _ = writeln!(
                s,
                r#"<circle class="selected-minimum" cx="{:.2}" cy="{:.2}" r="4" fill="{colour}"/>"#,
                px(c.depth),
                py(y)
            );
        }
        let verdict = if c.well_determined {
            match c.interval {
                [Some(lo), Some(hi)] => format!("well determined ({lo:.2} to {hi:.2})"),
                _ => "well determined".to_string(),
            }
        } else {
            "ILL-DETERMINED".to_string()
        };
        let x = px(c.depth);
        let _ = writeln!(
            s,
            r##"<line class="selected-depth" x1="{x:.2}" y1="{bt}" x2="{x:.2}" y2="{bb}" stroke="{colour}" stroke-dasharray="5 3"/>
<text class="selected-label" x="{:.2}" y="{}" fill="{colour}">T = {:.2}: {}</text>"##,
            x + 3.0,
            bt + 14.0 + 14.0 * i as f64,
            c.depth,
            xml_escape(&verdict)
        );
    }
    s.push_str("</svg>\n");
    Ok(s)
}

/// Viridis, tabulated at 11 evenly spaced stops (matplotlib's values) and
/// interpolated linearly: perceptually uniform, colour-blind safe, and
/// monotonic in lightness so it prints in grayscale.
const VIRIDIS: [[u8; 3]; 11] = [
    [68, 1, 84],
    [72, 36, 117],
    [65, 68, 135],
    [53, 95, 141],
    [42, 120, 142],
    [33, 145, 140],
    [34, 168, 132],
    [68, 191, 112],
    [122, 209, 81],
    [189, 223, 38],
    [253, 231, 37],
];

/// The viridis colour at `t ∈ [0, 1]` (clamped); NaN gives mid gray.
pub fn viridis(t: f32) -> [u8; 3] {
    if t.is_nan() {
        return [128, 128, 128];
    }
    let x = t.clamp(0.0, 1.0) * (VIRIDIS.len() - 1) as f32;
    let i = (x.floor() as usize).min(VIRIDIS.len() - 2);
    let f = x - i as f32;
    let (a, b) = (VIRIDIS[i], VIRIDIS[i + 1]);
    std::array::from_fn(|c| (a[c] as f32 + (b[c] as f32 - a[c] as f32) * f).round() as u8)
}

/// A 3×5 pixel font for the characters numbers need; rows top to bottom,
/// bit 2 is the left column.
fn glyph(c: char) -> Option<[u8; 5]> {
    Some(match c {
        '0' => [0b111, 0b101, 0b101, 0b101, 0b111],
        '1' => [0b010, 0b110, 0b010, 0b010, 0b111],
        '2' => [0b111, 0b001, 0b111, 0b100, 0b111],
        '3' => [0b111, 0b001, 0b111, 0b001, 0b111],
        '4' => [0b101, 0b101, 0b111, 0b001, 0b001],
        '5' => [0b111, 0b100, 0b111, 0b001, 0b111],
        '6' => [0b111, 0b100, 0b111, 0b101, 0b111],
        '7' => [0b111, 0b001, 0b001, 0b001, 0b001],
        '8' => [0b111, 0b101, 0b111, 0b101, 0b111],
        '9' => [0b111, 0b101, 0b111, 0b001, 0b111],
        '.' => [0b000, 0b000, 0b000, 0b000, 0b010],
        '-' => [0b000, 0b000, 0b111, 0b000, 0b000],
        '+' => [0b000, 0b010, 0b111, 0b010, 0b000],
        'e' => [0b000, 0b111, 0b111, 0b100, 0b011],
        ' ' => [0; 5],
        _ => return None,
    })
}

const FONT_SCALE: u32 = 2;
const GLYPH_ADVANCE: u32 = 4 * FONT_SCALE;
const GLYPH_HEIGHT: u32 = 5 * FONT_SCALE;

fn text_width(text: &str) -> u32 {
    (text.chars().count() as u32 * GLYPH_ADVANCE).saturating_sub(FONT_SCALE)
}

/// Draw `text` with its top-left corner at `(x, y)`; unknown characters are skipped.
fn draw_text(img: &mut RgbImage, x: u32, y: u32, text: &str, color: [u8; 3]) {
    for (k, c) in text.chars().enumerate() {
        let Some(rows) = glyph(c) else { continue };
        let gx = x + k as u32 * GLYPH_ADVANCE;
        for (r, bits) in rows.iter().enumerate() {
            for col in 0..3u32 {
                if bits & (0b100 >> col) == 0 {
                    continue;
                }
                for dy in 0..FONT_SCALE {
                    for dx in 0..FONT_SCALE {
                        let (px, py) = (gx + col * FONT_SCALE + dx, y + r as u32 * FONT_SCALE + dy);
                        if px < img.width() && py < img.height() {
                            img.put_pixel(px, py, Rgb(color));
                        }
                    }
                }
            }
        }
    }
}

/// A short label for a colour-bar value: 3 significant digits, or scientific
/// notation for very small or large magnitudes.
fn bar_label(v: f32) -> String {
    let a = v.abs();
    if a == 0.0 {
        "0".into()
    } else if (1e-2..1e5).contains(&a) {
        let decimals = (2 - a.log10().floor() as i32).clamp(0, 4) as usize;
        format!("{v:.decimals$}")
    } else {
        format!("{v:.2e}")
    }
}

// Layout of the thickness PNG: the map at the top left, then a gap, the colour
// bar, and its labels.
const BAR_GAP: u32 = 12;
const BAR_WIDTH: u32 = 16;
const BAR_PAD: u32 = 10;
const LABEL_GAP: u32 = 6;
const MIN_CANVAS_HEIGHT: u32 = 80;

/// The thickness PNG's picture: the map in viridis over the finite min..max
/// (NaN in gray), with a colour bar to its right labelled with min (bottom) and
/// max (top) on a white background. A constant map uses `(min, min + 1)`.
pub fn thickness_image(plane: &Plane) -> std::result::Result<RgbImage, String> {
    if plane.width == 0 || plane.height == 0 || plane.data.len() != plane.width * plane.height {
        return Err(format!(
            "the plane is empty or malformed ({}x{})",
            plane.width, plane.height
        ));
    }
    let (w, h) = match (u32::try_from(plane.width), u32::try_from(plane.height)) {
        (Ok(w), Ok(h)) if w < 1 << 20 && h < 1 << 20 => (w, h),
        _ => return Err("the plane is too large".into()),
    };
    let (lo, hi) = {
        let (a, b) = plane
            .data
            .iter()
            .filter(|v| v.is_finite())
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| {
                (a.min(v), b.max(v))
            });
        crate::image_io::sane_range(if a <= b { (a, b) } else { (0.0, 1.0) })
    };
    let (lo_label, hi_label) = (bar_label(lo), bar_label(hi));
    let canvas_h = h.max(MIN_CANVAS_HEIGHT);
    let bar_x = w + BAR_GAP;
    let label_x = bar_x + BAR_WIDTH + LABEL_GAP;
    let canvas_w = label_x + text_width(&lo_label).max(text_width(&hi_label)) + 6;
    let mut img = RgbImage::from_pixel(canvas_w, canvas_h, Rgb([255, 255, 255]));
    let norm = |v: f32| (v - lo) / (hi - lo);
    for (i, &v) in plane.data.iter().enumerate() {
        let (x, y) = ((i % plane.width) as u32, (i / plane.width) as u32);
        img.put_pixel(x, y, Rgb(viridis(norm(v))));
    }
    let (top, bottom) = (BAR_PAD, canvas_h - 1 - BAR_PAD);
    let black = Rgb([0, 0, 0]);
    for y in top - 1..=bottom + 1 {
        for x in bar_x - 1..=bar_x + BAR_WIDTH {
            let inside = y >= top && y <= bottom && x >= bar_x && x < bar_x + BAR_WIDTH;
            let colour = if inside {
                Rgb(viridis((bottom - y) as f32 / (bottom - top) as f32))
            } else {
                black
            };
            img.put_pixel(x, y, colour);
        }
    }
    for (y, label) in [(top, &hi_label), (bottom, &lo_label)] {
        for x in bar_x + BAR_WIDTH..label_x - 2 {
            img.put_pixel(x, y, black);
        }
        let ty = (y.saturating_sub(GLYPH_HEIGHT / 2)).min(canvas_h - GLYPH_HEIGHT);
        draw_text(&mut img, label_x, ty, label, [0, 0, 0]);
    }
    Ok(img)
}

/// Write `thickness.tiff` (32-bit float, exact) and `thickness.png` (see
/// [`thickness_image`]). Creates `results_dir` if needed.
pub fn write_thickness(results_dir: &Path, plane: &Plane) -> Result<()> {
    let png_path = results_dir.join("thickness.png");
    let img = thickness_image(plane).map_err(|r| CaptureError::invalid(&png_path, r))?;
    ensure_dir(results_dir)?;
    write_tiff_f32(&results_dir.join("thickness.tiff"), plane)?;
    let bytes = encode_png(&png_path, &image::DynamicImage::ImageRgb8(img))?;
    write_bytes(&png_path, &bytes)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image_io::read_plane;

    #[test]
    fn slice_writes_exact_tiff_and_8_bit_preview() {
        let dir = tempfile::tempdir().unwrap();
        let res = dir.path().join("results");
        let plane = Plane::from_fn(50, 40, |x, y| (x + 50 * y) as f32 * 0.25 - 3.0);
        write_slice(&res, 2, &plane, 7.5, &Provenance::default()).unwrap();
        let back = read_plane(&res.join("slice_2.tiff")).unwrap();
        assert_eq!(back.data, plane.data);
        let png = image::open(res.join("slice_2.png")).unwrap();
        assert_eq!(png.color(), image::ColorType::L8);
        let px = png.into_luma8();
        let (lo, hi) = robust_range(&plane);
        // The first and last pixels are beyond the robust range; the middle is inside.
        assert_eq!(px.get_pixel(0, 0).0[0], 0);
        assert_eq!(px.get_pixel(49, 39).0[0], 255);
        let mid = plane.get(25, 20);
        let expect = ((mid - lo) / (hi - lo) * 255.0).round() as u8;
        assert_eq!(px.get_pixel(25, 20).0[0], expect);
        assert!(expect > 100 && expect < 155);
    }

    fn profile() -> DepthProfile {
        let candidates: Vec<f64> = (0..100).map(|i| 1.01 + 0.05 * i as f64).collect();
        let score = candidates
            .iter()
            .map(|t| (-(t - 3.0f64).powi(2)).exp() + 0.5 * (-(t - 5.0f64).powi(2)).exp())
            .collect();
        DepthProfile {
            candidates,
            score,
            score_name: "f(T) <ratio>".into(),
            selected: vec![3.01, 5.01],
            method: "peaks & threshold".into(),
            extra: serde_json::json!({"threshold": 0.1}),
            confidence: Vec::new(),
        }
    }

    #[test]
    fn a_model_selection_plots_the_misfit_around_each_depth() {
        use lamina_solver::select::{ConfidenceOptions, DepthConfidence};
        let curve = |depth: f64, width: f64| {
            let samples: Vec<(f64, f64)> = [-2.0, -1.0, -0.5, 0.0, 0.5, 1.0, 2.0]
                .iter()
                .map(|o| (depth + o, 1e-6 * (1.0 + (o / width) * (o / width))))
                .collect();
            DepthConfidence::from_samples(depth, &samples, &ConfidenceOptions::default())
        };
        let mut p = profile();
        // A sharp dip at 5, and a flat curve at 15.
        p.confidence = vec![curve(5.0, 0.1), curve(15.0, 50.0)];
        let svg = depth_profile_svg(&p).unwrap();
        assert_eq!(svg.matches(r#"class="misfit-curve""#).count(), 2);
        assert_eq!(svg.matches(r#"class="selected-minimum""#).count(), 2);
        assert_eq!(svg.matches(r#"class="selected-depth""#).count(), 2);
        assert!(svg.contains("T = 5.00: well determined"), "{svg}");
        assert!(svg.contains("T = 15.00: ILL-DETERMINED"), "{svg}");
        // Only the pinned depth has a bounded interval to shade.
        assert_eq!(svg.matches(r#"class="confidence-interval""#).count(), 1);
        assert!(svg.contains("How firmly the frames fix each selected depth"));
        assert!(!svg.contains("f(T)"), "the score is not plotted");
        // The misfit axis spans whole decades: the lowest (1e-6) on the axis.
        assert!(
            svg.contains(r#"y="404.00" text-anchor="end">1e-6</text>"#),
            "{svg}"
        );
        // The minimum sits at the lowest point of its curve (largest y).
        let ys: Vec<f64> = svg
            .lines()
            .find(|l| l.contains(r#"class="misfit-curve""#))
            .and_then(|l| l.split('"').nth(3))
            .unwrap()
            .split(' ')
            .map(|xy| xy.split(',').nth(1).unwrap().parse().unwrap())
            .collect();
        let dip = ys.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let circle = svg
            .lines()
            .find(|l| l.contains(r#"class="selected-minimum""#))
            .unwrap();
        assert!(
            circle.contains(&format!(r#"cy="{dip:.2}""#)),
            "{circle} vs {dip}"
        );
        // The JSON keeps the curves.
        let dir = tempfile::tempdir().unwrap();
        write_depth_profile(dir.path(), &p).unwrap();
        let back: DepthProfile = serde_json::from_str(
            &std::fs::read_to_string(dir.path().join("depth_profile.json")).unwrap(),
        )
        .unwrap();
        assert_eq!(back.confidence, p.confidence);
    }

    #[test]
    fn depth_profile_json_round_trips_and_svg_marks_each_depth() {
        let dir = tempfile::tempdir().unwrap();
        let mut p = profile();
        p.score[7] = f64::NAN;
        write_depth_profile(dir.path(), &p).unwrap();
        let text = std::fs::read_to_string(dir.path().join("depth_profile.json")).unwrap();
        let back: DepthProfile = serde_json::from_str(&text).unwrap();
        assert!(back.score[7].is_nan());
        assert_eq!(back.candidates, p.candidates);
        assert_eq!(back.selected, p.selected);
        assert_eq!(&back.score[..7], &p.score[..7]);
        let svg = std::fs::read_to_string(dir.path().join("depth_profile.svg")).unwrap();
        assert!(svg.contains("<svg") && svg.trim_end().ends_with("</svg>"));
        assert_eq!(svg.matches("<line").count(), 2);
        assert_eq!(svg.matches(r#"class="selected-depth""#).count(), 2);
        assert!(svg.contains("T = 3.01") && svg.contains("T = 5.01"));
        // The NaN splits the curve in two.
        assert_eq!(svg.matches("<polyline").count(), 2);
        // Text is escaped, axis labels and ticks are there.
        assert!(svg.contains("f(T) &lt;ratio&gt;") && svg.contains("peaks &amp; threshold"));
        assert!(!svg.contains("<ratio>"));
        assert!(svg.contains("candidate optical depth T"));
        assert!(svg.matches(r#"class="tick""#).count() >= 6);
        // Tags balance (a cheap well-formedness check).
        let opens = svg.matches("<text").count();
        assert_eq!(opens, svg.matches("</text>").count());
    }

    #[test]
    fn depth_profile_length_mismatch_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let mut p = profile();
        p.score.pop();
        let e = write_depth_profile(dir.path(), &p).unwrap_err();
        assert_eq!(e.code(), "capture_invalid_input");
        assert!(!dir.path().join("depth_profile.json").exists());
    }

    #[test]
    fn ticks_are_nice() {
        let (t, d) = nice_ticks(1.01, 20.01, 8);
        assert_eq!(
            t,
            vec![2.0, 4.0, 6.0, 8.0, 10.0, 12.0, 14.0, 16.0, 18.0, 20.0]
        );
        assert_eq!(d, 0);
        let (t, d) = nice_ticks(0.0, 0.37, 6);
        assert_eq!(d, 2);
        assert!((t[1] - 0.05).abs() < 1e-12);
    }

    #[test]
    fn viridis_endpoints_and_midpoint() {
        assert_eq!(viridis(0.0), [68, 1, 84]);
        assert_eq!(viridis(1.0), [253, 231, 37]);
        assert_eq!(viridis(0.5), [33, 145, 140]);
        assert_eq!(viridis(-3.0), viridis(0.0));
        assert_eq!(viridis(f32::NAN), [128, 128, 128]);
    }

    #[test]
    fn thickness_png_has_map_colour_bar_and_labels() {
        let dir = tempfile::tempdir().unwrap();
        let (w, h) = (40u32, 30u32);
        let mut plane = Plane::from_fn(w as usize, h as usize, |x, _| 2.0 + x as f32 / 39.0 * 8.0);
        plane.data[w as usize + 5] = f32::NAN;
        write_thickness(dir.path(), &plane).unwrap();
        let back = read_plane(&dir.path().join("thickness.tiff")).unwrap();
        assert_eq!(back.data[..10], plane.data[..10]);
        let img = image::open(dir.path().join("thickness.png"))
            .unwrap()
            .into_rgb8();
        assert!(img.width() > w + BAR_GAP + BAR_WIDTH);
        assert_eq!(img.height(), MIN_CANVAS_HEIGHT);
        // The map: min on the left, max on the right, NaN gray.
        assert_eq!(img.get_pixel(0, 0).0, viridis(0.0));
        assert_eq!(img.get_pixel(w - 1, 0).0, viridis(1.0));
        assert_eq!(img.get_pixel(5, 1).0, [128, 128, 128]);
        // Below the map: background.
        assert_eq!(img.get_pixel(0, h + 5).0, [255, 255, 255]);
        // The bar: max colour at the top, min at the bottom, a border around it.
        let cx = w + BAR_GAP + BAR_WIDTH / 2;
        let (top, bottom) = (BAR_PAD, MIN_CANVAS_HEIGHT - 1 - BAR_PAD);
        assert_eq!(img.get_pixel(cx, top).0, viridis(1.0));
        assert_eq!(img.get_pixel(cx, bottom).0, viridis(0.0));
        assert_eq!(
            img.get_pixel(cx, (top + bottom) / 2).0,
            viridis(0.5 + 0.5 / 59.0)
        );
        assert_eq!(img.get_pixel(cx, top - 1).0, [0, 0, 0]);
        assert_eq!(img.get_pixel(w + BAR_GAP - 1, 40).0, [0, 0, 0]);
        // Labels "10.0" at the top and "2.00" at the bottom: black ink beside each end.
        let label_x = w + BAR_GAP + BAR_WIDTH + LABEL_GAP;
        let ink = |y0: u32, y1: u32| {
            (label_x..img.width())
                .flat_map(|x| (y0..y1).map(move |y| (x, y)))
                .filter(|&(x, y)| img.get_pixel(x, y).0 == [0, 0, 0])
                .count()
        };
        assert!(ink(0, top + 6) > 20, "no max label");
        assert!(ink(bottom - 5, bottom + 6) > 20, "no min label");
        assert_eq!(ink(top + 10, bottom - 10), 0);
    }

    #[test]
    fn label_digits_are_drawn_from_the_font() {
        // "1" has its middle column set in every row and a full bottom row.
        let mut img = RgbImage::from_pixel(10, 12, Rgb([255, 255, 255]));
        draw_text(&mut img, 0, 0, "1", [0, 0, 0]);
        for r in 0..5 {
            assert_eq!(img.get_pixel(2, r * 2).0, [0, 0, 0]);
        }
        assert_eq!(img.get_pixel(0, 8).0, [0, 0, 0]);
        assert_eq!(img.get_pixel(0, 0).0, [255, 255, 255]);
        assert_eq!(bar_label(2.0), "2.00");
        assert_eq!(bar_label(10.0), "10.0");
        assert_eq!(bar_label(0.001234), "1.23e-3");
        assert_eq!(bar_label(-250.0), "-250");
    }
}
