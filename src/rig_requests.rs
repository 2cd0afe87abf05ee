//! The queue of the console's requests to the idle rig (a camera preview,
//! a projector test pattern): filled by the API, drained by the rig thread
//! between jobs (`crate::sequencer::preview` serves them), with the test
//! pattern now on the projector and whether a job runs. A leaf: it knows
//! nothing of the daemon.

use std::collections::VecDeque;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, Ordering};

use lamina_drivers::{Frame, Pattern};
use tokio::sync::oneshot;

use crate::store::JobError;

/// What the console asks of the idle rig.
#[derive(Debug, Clone)]
pub enum RigRequest {
    /// One camera frame under the current test pattern, at this exposure
    /// (µs) and gain.
    Preview {
        /// Exposure, µs.
        exposure_us: u32,
        /// Camera gain (linear).
        gain: f64,
    },
    /// Show this pattern and leave it on.
    Show(Pattern),
}

/// What the rig answered.
#[derive(Debug)]
pub enum RigAnswer {
    /// The preview frame, exactly as the camera gave it.
    Frame(Frame),
    /// The pattern is on the projector.
    Shown,
}

/// Where a request's answer goes.
pub type Reply = oneshot::Sender<Result<RigAnswer, JobError>>;

/// The queue of console requests, and the test pattern now on the
/// projector (a preview is taken under it; white until one is chosen).
pub struct RigRequests {
    pending: Mutex<VecDeque<(RigRequest, Reply)>>,
    pattern: Mutex<Pattern>,
    /// A job runs on the rig thread now.
    busy: AtomicBool,
}

/// Marks the rig thread busy with a job while it lives.
pub struct RigBusy<'q>(&'q RigRequests);

impl<'q> RigBusy<'q> {
    /// The rig thread starts a job.
    pub fn mark(queue: &'q RigRequests) -> Self {
        queue.busy.store(true, Ordering::SeqCst);
        Self(queue)
    }
}

impl Drop for RigBusy<'_> {
    fn drop(&mut self) {
        self.0.busy.store(false, Ordering::SeqCst);
    }
}

impl Default for RigRequests {
    fn default() -> Self {
        Self {
            pending: Mutex::new(VecDeque::new()),
            pattern: Mutex::new(Pattern::White),
            busy: AtomicBool::new(false),
        }
    }
}

impl std::fmt::Debug for RigRequests {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RigRequests").finish_non_exhaustive()
    }
}

/// At most this many requests wait at once (a console polls once a second).
const MOST_PENDING: usize = 8;

impl RigRequests {
    /// Queues `request`; its answer comes on the returned receiver.
    /// `device_busy` while a job runs, or when too many wait already.
    pub fn push(
        &self,
        request: RigRequest,
    ) -> Result<oneshot::Receiver<Result<RigAnswer, JobError>>, JobError> {
        if self.busy.load(Ordering::SeqCst) {
            return Err(busy("a job is running"));
        }
        let (reply, answer) = oneshot::channel();
        let mut pending = self.pending.lock().expect("rig requests");
        pending.retain(|(_, reply)| !reply.is_closed());
        if pending.len() >= MOST_PENDING {
            return Err(busy("earlier console requests wait"));
        }
        pending.push_back((request, reply));
        Ok(answer)
    }

    /// The next waiting request whose asker still waits.
    pub fn pop(&self) -> Option<(RigRequest, Reply)> {
        let mut pending = self.pending.lock().expect("rig requests");
        while let Some((request, reply)) = pending.pop_front() {
            if !reply.is_closed() {
                return Some((request, reply));
            }
        }
        None
    }

    /// The test pattern now on the projector.
    pub fn pattern(&self) -> Pattern {
        self.pattern.lock().expect("rig pattern").clone()
    }

    /// Records the test pattern now on the projector.
    pub fn set_pattern(&self, pattern: Pattern) {
        *self.pattern.lock().expect("rig pattern") = pattern;
    }
}

/// 409 `device_busy`, saying why.
pub fn busy(why: &str) -> JobError {
    JobError {
        code: "device_busy".into(),
        message: format!(
            "the rig is busy ({why}); the preview and test patterns wait until it is idle"
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn requests_are_refused_while_a_job_runs_and_dropped_when_their_asker_left() {
        let q = RigRequests::default();
        {
            let _job = RigBusy::mark(&q);
            assert_eq!(
                q.push(RigRequest::Show(Pattern::Black)).unwrap_err().code,
                "device_busy"
            );
        }
        let gone = q.push(RigRequest::Show(Pattern::Black)).unwrap();
        drop(gone);
        let _waiting = q.push(RigRequest::Show(Pattern::White)).unwrap();
        let (request, _) = q.pop().expect("the waiting one");
        assert!(matches!(request, RigRequest::Show(Pattern::White)));
        assert!(q.pop().is_none());
        for _ in 0..MOST_PENDING {
            std::mem::forget(q.push(RigRequest::Show(Pattern::White)).unwrap());
        }
        assert_eq!(
            q.push(RigRequest::Show(Pattern::White)).unwrap_err().code,
            "device_busy"
        );
    }
}
