//! [`WindowHandle`]: where the simulated camera's field of view lies on a
//! painting, in millimetres, shared between whoever moves the rig and the
//! camera that renders what is under it.

use std::sync::{Arc, Mutex};

/// The position of the field of view on the painting of a
/// [`MockScene::painting`](crate::MockScene::painting) scene: the stage
/// position, mm, at which the top-left corner of the projector's field lies
/// on the painting's top-left corner plus that many mm (`x` right, `y`
/// down, as the camera sees it). From [`MockRig::window`](crate::MockRig::window).
///
/// Cheap to clone (every clone is the same position) and `Send + Sync`.
///
/// # Who sets it
/// By default the rig's own [`MockStage`](crate::MockStage): each `home` or
/// `move_to` sets the window to where the stage arrives, once its travel
/// time is over (frames requested during the travel see the window where
/// the stage was). A rig whose camera is the mock's but whose stage is real
/// (the GRBL driver against its simulator) sets it from the real stage's
/// reported position instead, with [`set_position_mm`](Self::set_position_mm);
/// the mock stage should then not be moved as well, since the last writer
/// wins. At power-on the window is where the mock stage powers on (the
/// middle of its travel).
///
/// # When the camera reads it
/// Each exposure shows the window at the position it had when the exposure
/// was requested: a software `trigger`, a trigger board pulse (`fire`), or
/// a free-run `grab`. A pattern latched by the projector before a move is
/// rendered again at the new position; there is no motion blur.
///
/// # Threads
/// Any thread may call either method at any time: they take a small mutex
/// of their own, never the rig's (which is held while a pattern renders),
/// so a stage thread never waits for a render. The rig thread reads the
/// position (under the rig's lock) when it renders or requests an exposure.
/// In a scene that is not a painting the position is kept but changes
/// nothing.
#[derive(Clone, Debug)]
pub struct WindowHandle {
    /// The stage position and how far the painting has moved on its easel
    /// since the scene began, mm.
    position_mm: Arc<Mutex<([f64; 2], [f64; 2])>>,
}

impl WindowHandle {
    pub(crate) fn new(position_mm: [f64; 2]) -> Self {
        Self {
            position_mm: Arc::new(Mutex::new((position_mm, [0.0; 2]))),
        }
    }

    /// Puts the field of view's top-left corner at `xy_mm` on the painting
    /// (less any [`move_painting_mm`](Self::move_painting_mm)). Any value
    /// is accepted: beyond the painting the camera sees its background,
    /// and a coordinate that is not finite is beyond it.
    pub fn set_position_mm(&self, xy_mm: [f64; 2]) {
        self.position_mm.lock().unwrap_or_else(|p| p.into_inner()).0 = xy_mm;
    }

    /// The painting has been moved on its easel (someone bumped it while
    /// the rig was off) to `by_mm` from where it was at the start, `x`
    /// right and `y` down: from now on the camera at stage position `s`
    /// sees the painting at `s − by_mm`. `[0, 0]` puts it back.
    pub fn move_painting_mm(&self, by_mm: [f64; 2]) {
        self.position_mm.lock().unwrap_or_else(|p| p.into_inner()).1 = by_mm;
    }

    /// Where the field of view's top-left corner is on the painting, mm.
    pub fn position_mm(&self) -> [f64; 2] {
        let (stage, moved) = *self.position_mm.lock().unwrap_or_else(|p| p.into_inner());
        [stage[0] - moved[0], stage[1] - moved[1]]
    }
}
