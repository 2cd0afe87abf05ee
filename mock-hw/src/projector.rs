//! [`MockProjector`]: latches patterns on the simulated mirror after the
//! projector latency; the camera then sees their forward-model rendering.

use std::sync::Arc;
use std::time::Duration;

use lamina_drivers::{DeviceInfo, DeviceRole, DriverError, Pattern, Projector, Result, Shown};

use crate::clock::fits;
use crate::info::info;
use crate::state::{PROJECTOR, Shared};

/// The simulated projector (from [`MockRig::projector`](crate::MockRig::projector)).
///
/// Its resolution is the scene's size. [`Pattern::Checker`] is rendered by
/// the solver's `ForwardModel::render`, `White` by `render_uniform(1.0)`,
/// `Black` is zero, and a `Raster` (which must have the projector's size) by
/// `render_illumination`, dark beyond the projector's pixels. Renderings are
/// cached per pattern (and window, on a painting: the projector's field is
/// the window, see [`WindowHandle`](crate::WindowHandle)).
#[derive(Debug)]
pub struct MockProjector {
    shared: Arc<Shared>,
    shows: u64,
}

impl MockProjector {
    pub(crate) fn new(shared: Arc<Shared>) -> Self {
        Self { shared, shows: 0 }
    }

    /// Waits the latency (bounded by `timeout`), renders and latches.
    fn latch(&mut self, pattern: &Pattern, timeout: Duration) -> Result<u64> {
        let latency_ns = self.shared.scene.timing.projector_latency_us * 1_000;
        // Render first (under the lock: the cache is shared), so a bad
        // pattern fails before any waiting.
        let image = {
            let mut st = self.shared.lock();
            let image = st.render(&self.shared.scene, pattern)?;
            if !fits(&st.clock, latency_ns, timeout) {
                let real = st.clock.real(st.clock.sim_ns(timeout));
                let ns = st.clock.sim_ns(timeout);
                st.clock.advance(ns);
                drop(st);
                std::thread::sleep(real);
                return Err(DriverError::Timeout {
                    device: PROJECTOR.into(),
                    operation: "show",
                    after: timeout,
                });
            }
            image
        };
        let real = self.shared.lock().clock.real(latency_ns);
        if !real.is_zero() {
            std::thread::sleep(real);
        }
        let mut st = self.shared.lock();
        st.clock.advance(latency_ns);
        st.latch(image);
        Ok(st.clock.now_ns())
    }
}

impl Projector for MockProjector {
    fn info(&self) -> DeviceInfo {
        info(DeviceRole::Projector)
    }

    fn resolution(&self) -> (u32, u32) {
        self.shared.scene.size()
    }

    /// Latches `pattern` after the projector latency; `Shown::index` is 0 for
    /// the first pattern since this projector was opened.
    fn show(&mut self, pattern: &Pattern, timeout: Duration) -> Result<Shown> {
        let at_ns = self.latch(pattern, timeout)?;
        let index = self.shows;
        self.shows += 1;
        Ok(Shown { index, at_ns })
    }

    /// Latches black (after the latency; not counted in `Shown::index`).
    fn blank(&mut self) -> Result<()> {
        self.latch(&Pattern::Black, Duration::MAX).map(|_| ())
    }
}
