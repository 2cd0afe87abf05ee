//! What every rig job shares: its exclusive hold on the devices
//! ([`Leases`]), why it stopped early ([`Stop`]), and the check that what
//! it writes fits above the disk's reserve ([`check_space`]). A leaf of
//! the sequencer's modules (it uses only [`super::plan`]'s settings).

use std::time::Duration;

use lamina_drivers::{Camera, DriverError, Lease, Projector, TriggerController};

use super::plan::CaptureSettings;
use crate::daemon::Daemon;
use crate::store::JobError;

/// Why a job stopped early.
pub enum Stop {
    /// Cancelled, or interrupted by the daemon's shutdown.
    Cancelled,
    /// Failed, with the job's error.
    Failed(JobError),
    /// A scan waits at a tile boundary (`paused`), with the reason: the
    /// operator asked (`operator_pause`), or a suspender tripped.
    Paused(JobError),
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

/// Bytes one stored frame of a `camera`-sized sensor takes (16-bit TIFF,
/// uncompressed, plus its header).
pub fn frame_bytes(camera: (u32, u32)) -> u64 {
    u64::from(camera.0) * u64::from(camera.1) * 2 + 4096
}

/// A generous estimate of what a capture's solve writes on a `grid`:
/// up to eight slices as 32-bit TIFF and PNG, the thickness map and the
/// depth profile; nothing when the solve is skipped.
pub fn result_bytes(grid: (u32, u32), settings: &CaptureSettings) -> u64 {
    if settings.solve.is_none() {
        return 0;
    }
    let plane = u64::from(grid.0) * u64::from(grid.1) * 4;
    10 * 2 * plane + (1 << 20)
}

/// Fails with `disk_full` unless `needed` bytes fit on the data
/// directory's filesystem above `[store] reserve_mb`.
pub fn check_space(daemon: &Daemon, needed: u64, what: &str) -> Result<(), Stop> {
    let available = match daemon.space.available() {
        Ok(a) => a,
        Err(e) => {
            tracing::warn!("cannot tell the free space of the data directory: {e}");
            return Ok(());
        }
    };
    let reserve = daemon.config.store.reserve_mb << 20;
    if available >= reserve.saturating_add(needed) {
        return Ok(());
    }
    let mib = |b: u64| b as f64 / f64::from(1u32 << 20);
    Err(job_error(
        "disk_full",
        format!(
            "{what} need {:.1} MiB on top of the {} MiB reserve, and {:.1} MiB are free in {}: free some space (or lower [store] reserve_mb)",
            mib(needed),
            daemon.config.store.reserve_mb,
            mib(available),
            daemon.store.data_dir().display()
        ),
    ))
}

/// What capture `settings` needs on disk before it starts: every frame
/// and the results (the capture's up-front check).
pub fn capture_bytes(daemon: &Daemon, settings: &CaptureSettings) -> u64 {
    settings.frame_count() as u64 * frame_bytes(daemon.rig.camera_resolution)
        + result_bytes(daemon.rig.resolution, settings)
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
