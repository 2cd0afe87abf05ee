//! [`Painting`]: a scene larger than the camera's field of view, and how
//! the simulated rig renders the window of it under the stage (the
//! forward model, Eq. 18–19, of the painting around the window), with the
//! bilinear resampling of its layers. The geometry and the rendering are
//! documented on [`Painting`].

use lamina_solver::forward::{ForwardModel, Layer, Scene};
use lamina_solver::pattern::CheckerPattern;
use lamina_solver::{Medium, Plane, SolverError};

use crate::window::WindowHandle;

/// Largest projector side (a field of view) a scene may have.
pub const MAX_FIELD_SIZE: u32 = 4096;

/// Largest painting side, px.
pub const MAX_PAINTING_SIZE: u32 = 16_384;

/// A scene that is a painting larger than the field of view (`[painting]`
/// in a scene file): its layers are the whole painting, the camera sees the
/// window under the stage.
///
/// # Geometry
/// The layer images are the whole painting, `px_per_mm` pixels per mm, and
/// one projector pixel is one painting pixel (the rig's mm per projector px
/// is `1 / px_per_mm`). With the stage (the [`WindowHandle`](crate::WindowHandle)) at `(x, y)`
/// mm, the field of view's top-left corner is at painting coordinate
/// `o = (x, y) · px_per_mm` px (resolved to 2⁻²⁰ px), and field pixel `(i, j)` sees the painting
/// around `o + (i + ½, j + ½)`: pixel `(i, j)` of each layer's window is the
/// bilinear interpolation of the painting's pixel centres at that point
/// (pixel `k` covers `[k, k + 1)`, centre `k + ½`). At whole-pixel positions
/// that is an exact copy; at fractional ones it is the sub-pixel shift
/// stitching must find. Beyond the painting's edge every layer has the
/// constant radiance `background` (0 by default: nothing reflects there);
/// interpolation across the edge blends into it.
///
/// # Rendering (Eq. 18–19)
/// Light scatters into the field from up to the PSF radius `r` around it,
/// so a window is not rendered as if it were the whole object (the solver's
/// `ForwardModel` mirrors a scene at its edge): each layer's window is
/// resampled grown by `r` on every side, that `(W + 2r) × (H + 2r)` scene
/// goes through the solver's `ForwardModel` with the pattern shifted by `r`
/// (so it stays on the projector's pixels), and the middle `W × H` is kept.
/// Checker and uniform patterns continue analytically beyond the field, as
/// in `ForwardModel::render`; a raster is dark beyond the projector's
/// pixels, as in `render_illumination`. So the frame at a position is the
/// forward model of the painting, not of an isolated tile: two windows
/// whole pixels apart under uniform light agree where they overlap (to
/// float rounding), to the edge.
/// Camera alignment and the sensor model come after, as for any scene.
#[derive(Clone, Debug, PartialEq)]
pub struct Painting {
    /// Pixels of the layer images per mm of painting (> 0). One projector
    /// pixel is one painting pixel: the rig's mm per projector px is
    /// `1 / px_per_mm`.
    pub px_per_mm: f64,
    /// Width of the field of view, projector px.
    pub field_width: u32,
    /// Height of the field of view, projector px.
    pub field_height: u32,
    /// Radiance of every layer beyond the painting's edge (>= 0).
    pub background: f32,
}

impl Painting {
    /// Checks the ranges; on failure gives `(field, reason)`.
    pub fn validate(&self) -> Result<(), (&'static str, String)> {
        if !(self.px_per_mm.is_finite() && self.px_per_mm > 0.0) {
            return Err((
                "px_per_mm",
                format!("{} must be a positive number", self.px_per_mm),
            ));
        }
        if !(self.background.is_finite() && self.background >= 0.0) {
            return Err((
                "background",
                format!("{} must be a number >= 0", self.background),
            ));
        }
        for (field, v) in [
            ("field_width", self.field_width),
            ("field_height", self.field_height),
        ] {
            if v == 0 || v > MAX_FIELD_SIZE {
                return Err((field, format!("{v} must be in 1..={}", MAX_FIELD_SIZE)));
            }
        }
        Ok(())
    }

    /// mm of painting per projector px.
    pub fn mm_per_px(&self) -> f64 {
        1.0 / self.px_per_mm
    }

    /// The painting coordinate, px, of the field's top-left corner with the
    /// stage at `xy_mm`: `xy_mm · px_per_mm`, resolved to 2⁻²⁰ px (about a
    /// millionth of a pixel), so that a whole number of pixels given in mm
    /// (`k / px_per_mm`) is exactly whole despite decimal rounding.
    pub fn origin_px(&self, xy_mm: [f64; 2]) -> [f64; 2] {
        const STEPS_PER_PX: f64 = (1u64 << 20) as f64;
        let px = |mm: f64| (mm * self.px_per_mm * STEPS_PER_PX).round() / STEPS_PER_PX;
        [px(xy_mm[0]), px(xy_mm[1])]
    }

    /// The field-of-view window of `plane` (one layer of the whole
    /// painting) with the stage at `xy_mm`.
    pub fn window(&self, plane: &Plane, xy_mm: [f64; 2]) -> Plane {
        resample_window(
            plane,
            self.origin_px(xy_mm),
            0,
            self.field_width as usize,
            self.field_height as usize,
            self.background,
        )
    }
}

/// The `(w + 2·margin) × (h + 2·margin)` window of `plane` whose pixel
/// `(margin, margin)` is centred on painting coordinate `origin + ½`,
/// bilinear between pixel centres, `background` beyond the plane. Every
/// margin gives the same samples where the windows overlap.
pub(crate) fn resample_window(
    plane: &Plane,
    origin_px: [f64; 2],
    margin: usize,
    w: usize,
    h: usize,
    background: f32,
) -> Plane {
    let (ow, oh) = (w + 2 * margin, h + 2 * margin);
    if !(origin_px[0].is_finite() && origin_px[1].is_finite()) {
        return Plane::filled(ow, oh, background);
    }
    // Whole and fractional parts once, so that every sample's index is
    // exact integer arithmetic and a whole-pixel origin copies.
    let split = |v: f64| {
        let whole = v.floor();
        (whole as i64, v - whole)
    };
    let ((ix, fx), (iy, fy)) = (split(origin_px[0]), split(origin_px[1]));
    let (pw, ph) = (plane.width as i64, plane.height as i64);
    let bg = f64::from(background);
    let at = |x: i64, y: i64| -> f64 {
        if (0..pw).contains(&x) && (0..ph).contains(&y) {
            f64::from(plane.data[(y * pw + x) as usize])
        } else {
            bg
        }
    };
    let m = margin as i64;
    Plane::from_fn(ow, oh, |u, v| {
        let x = ix.saturating_add(u as i64 - m);
        let y = iy.saturating_add(v as i64 - m);
        let top = (1.0 - fx) * at(x, y) + fx * at(x.saturating_add(1), y);
        let bottom = (1.0 - fx) * at(x, y.saturating_add(1))
            + fx * at(x.saturating_add(1), y.saturating_add(1));
        ((1.0 - fy) * top + fy * bottom) as f32
    })
}

/// What a render cache entry was rendered at: the window origin's bits (a
/// scene that is not a painting has one window, `[0, 0]`).
pub(crate) type WindowKey = [u64; 2];

/// The key of the window at `origin_px`.
pub(crate) fn window_key(origin_px: [f64; 2]) -> WindowKey {
    [origin_px[0].to_bits(), origin_px[1].to_bits()]
}

/// The forward model of the painting around one window: the window grown
/// by the PSF radius, rendered and cropped (see the module docs).
#[derive(Debug)]
pub(crate) struct WindowModel {
    key: WindowKey,
    width: usize,
    height: usize,
    margin: usize,
    model: ForwardModel,
}

impl WindowModel {
    /// The model of the window at `origin_px` of the painting `layers` in
    /// `medium`.
    pub(crate) fn new(
        medium: &Medium,
        layers: &[Layer],
        painting: &Painting,
        origin_px: [f64; 2],
    ) -> Result<Self, SolverError> {
        let (width, height) = (
            painting.field_width as usize,
            painting.field_height as usize,
        );
        let margin = medium.psf_radius_px;
        let scene = Scene {
            medium: *medium,
            layers: layers
                .iter()
                .map(|l| Layer {
                    depth_t: l.depth_t,
                    radiance: resample_window(
                        &l.radiance,
                        origin_px,
                        margin,
                        width,
                        height,
                        painting.background,
                    ),
                })
                .collect(),
        };
        Ok(Self {
            key: window_key(origin_px),
            width,
            height,
            margin,
            model: ForwardModel::new(&scene)?,
        })
    }

    fn crop(&self, grown: &Plane) -> Plane {
        grown.crop(self.margin, self.margin, self.width, self.height)
    }
}

/// The renderer of a rig's scene: one forward model for a scene that is
/// the field of view, or the model of the current window of a painting.
#[derive(Debug)]
pub(crate) enum SceneRenderer {
    /// The scene is the field of view.
    Field(ForwardModel),
    /// The window of a painting.
    Window(WindowModel),
}

impl SceneRenderer {
    /// The field of view, projector px.
    pub(crate) fn size(&self) -> (usize, usize) {
        match self {
            Self::Field(m) => (m.width(), m.height()),
            Self::Window(m) => (m.width, m.height),
        }
    }

    /// The window this renderer renders, if it renders a painting's.
    pub(crate) fn window_key(&self) -> Option<WindowKey> {
        match self {
            Self::Field(_) => None,
            Self::Window(m) => Some(m.key),
        }
    }

    /// Eq. 19 under a checker on the projector's pixels.
    pub(crate) fn render(&self, pattern: &CheckerPattern) -> Plane {
        match self {
            Self::Field(m) => m.render(pattern),
            Self::Window(m) => {
                let r = m.margin as i64;
                m.crop(&m.model.render(&CheckerPattern {
                    pitch_px: pattern.pitch_px,
                    shift_px: [pattern.shift_px[0] + r, pattern.shift_px[1] + r],
                }))
            }
        }
    }

    /// Eq. 19 under uniform light.
    pub(crate) fn render_uniform(&self, level: f32) -> Plane {
        match self {
            Self::Field(m) => m.render_uniform(level),
            Self::Window(m) => m.crop(&m.model.render_uniform(level)),
        }
    }

    /// Eq. 19 under an illumination image of the field's size, dark beyond.
    pub(crate) fn render_illumination(&self, illumination: &Plane) -> Result<Plane, SolverError> {
        match self {
            Self::Field(m) => m.render_illumination(illumination),
            Self::Window(m) => {
                if (illumination.width, illumination.height) != (m.width, m.height) {
                    return Err(SolverError::SizeMismatch(format!(
                        "illumination {}x{} for a {}x{} projector grid",
                        illumination.width, illumination.height, m.width, m.height
                    )));
                }
                let r = m.margin;
                let grown = Plane::from_fn(m.width + 2 * r, m.height + 2 * r, |x, y| {
                    if (r..r + m.width).contains(&x) && (r..r + m.height).contains(&y) {
                        illumination.get(x - r, y - r)
                    } else {
                        0.0
                    }
                });
                Ok(m.crop(&m.model.render_illumination(&grown)?))
            }
        }
    }
}

/// The window position the rig renders now, as painting px, for a scene
/// that is a painting.
pub(crate) fn origin_now(painting: &Painting, window: &WindowHandle) -> [f64; 2] {
    painting.origin_px(window.position_mm())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ramp() -> Plane {
        Plane::from_fn(6, 4, |x, y| (10 * y + x) as f32)
    }

    #[test]
    fn whole_pixel_windows_copy_and_fractional_ones_interpolate() {
        let p = ramp();
        let w = resample_window(&p, [2.0, 1.0], 0, 3, 2, -1.0);
        assert_eq!(w.data, vec![12.0, 13.0, 14.0, 22.0, 23.0, 24.0]);
        let half = resample_window(&p, [2.5, 1.0], 0, 2, 1, -1.0);
        assert_eq!(half.data, vec![12.5, 13.5]);
        let quarter = resample_window(&p, [0.0, 0.25], 0, 1, 1, -1.0);
        assert_eq!(quarter.data, vec![2.5]);
        // Whole pixels given in mm are whole.
        let p10 = Painting {
            px_per_mm: 10.0,
            field_width: 1,
            field_height: 1,
            background: 0.0,
        };
        assert_eq!(p10.origin_px([0.7, 2.9]), [7.0, 29.0]);
        assert_eq!(p10.origin_px([0.05, -0.15]), [0.5, -1.5]);
        // A margin adds samples around without changing the middle.
        let grown = resample_window(&p, [2.5, 1.0], 1, 2, 1, -1.0);
        assert_eq!(grown.crop(1, 1, 2, 1).data, half.data);
        assert_eq!(grown.get(0, 0), 1.5);
    }

    #[test]
    fn beyond_the_painting_is_background() {
        let p = ramp();
        let w = resample_window(&p, [-2.0, 3.0], 0, 3, 2, 0.5);
        assert_eq!(w.data, vec![0.5, 0.5, 30.0, 0.5, 0.5, 0.5]);
        // Half a pixel across the left edge blends with the background.
        let edge = resample_window(&p, [-0.5, 0.0], 0, 1, 1, 2.0);
        assert_eq!(edge.data, vec![1.0]);
        for far in [[1e300, 0.0], [f64::NAN, 0.0], [0.0, f64::NEG_INFINITY]] {
            let w = resample_window(&p, far, 0, 2, 2, 0.25);
            assert!(w.data.iter().all(|&v| v == 0.25), "{far:?}");
        }
    }
}
