//! What every rig job shares: its exclusive hold on the devices
//! ([`Leases`]) and why it stopped early ([`Stop`]). A leaf of the
//! sequencer's modules.

use std::time::Duration;

use lamina_drivers::{Camera, DriverError, Lease, Projector, TriggerController};

use crate::daemon::Daemon;
use crate::store::JobError;

/// Why a job stopped early.
pub enum Stop {
    /// Cancelled, or interrupted by the daemon's shutdown.
    Cancelled,
    /// Failed, with the job's error.
    Failed(JobError),
}

/// A failure with this code and message.
pub fn job_error(code: &str, message: impl Into<String>) -> Stop {
    Stop::Failed(JobError {
        code: code.to_string(),
        message: message.into(),
    })
}

/// A device error as a job's stop (`Cancelled` stays a cancel).
pub fn driver_stop(e: DriverError) -> Stop {
    match e {
        DriverError::Cancelled => Stop::Cancelled,
        e => job_error(e.code(), format!("{e}; {}", e.help())),
    }
}

/// A job's exclusive hold on the rig's devices, released on drop.
pub struct Leases {
    /// The projector.
    pub projector: Lease<Box<dyn Projector>>,
    /// The camera.
    pub camera: Lease<Box<dyn Camera>>,
    /// The trigger controller, if the rig has one.
    pub trigger: Option<Lease<Box<dyn TriggerController>>>,
}

/// How long a job waits for a device another job holds (`[rig]
/// lease_timeout_s`).
pub fn lease_timeout(daemon: &Daemon) -> Duration {
    Duration::from_secs(daemon.config.rig.lease_timeout_s)
}

impl Leases {
    /// Leases the projector, camera and trigger controller for `owner`.
    pub fn acquire(daemon: &Daemon, owner: &str) -> Result<Self, Stop> {
        let rig = &daemon.rig;
        let timeout = lease_timeout(daemon);
        Ok(Self {
            projector: rig.projector.acquire(owner, timeout).map_err(driver_stop)?,
            camera: rig.camera.acquire(owner, timeout).map_err(driver_stop)?,
            trigger: match &rig.trigger {
                Some(slot) => Some(slot.acquire(owner, timeout).map_err(driver_stop)?),
                None => None,
            },
        })
    }
}
