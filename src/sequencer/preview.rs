//! The console's rig requests: a live camera preview (one frame under the
//! projector's current test pattern) and test patterns (white, black, a
//! checker of a chosen pitch) left on the projector for focusing and
//! framing. They are served on the rig thread, between jobs only
//! ([`serve_pending`], before the sequencer takes the next queued job), so a
//! preview never exposes during a capture, a calibration or a scan. An API
//! handler queues one with [`ask`] and waits for the answer
//! with a timeout; while a job runs it is refused at once.

use std::time::Duration;

use lamina_drivers::{CheckerPattern, Frame, Pattern};

use super::job::{Leases, Stop, job_error};
use super::lockstep::{Lockstep, Take};
use crate::daemon::{Daemon, Wake};
use crate::rig_requests::{RigAnswer, RigRequest, busy};
use crate::store::JobError;

/// Queues `request` for the rig thread and waits up to `timeout` for its
/// answer. `device_busy` when a job holds the rig now, or took it before
/// the request's turn came.
pub async fn ask(
    daemon: &Daemon,
    request: RigRequest,
    timeout: Duration,
) -> Result<RigAnswer, JobError> {
    if let Some(holder) = daemon
        .rig
        .camera
        .holder()
        .or_else(|| daemon.rig.projector.holder())
    {
        return Err(busy(&format!("held by {holder}")));
    }
    let answer = daemon.rig_requests.push(request)?;
    daemon.wake(Wake::Rig);
    match tokio::time::timeout(timeout, answer).await {
        Ok(Ok(answer)) => answer,
        Ok(Err(_)) => Err(JobError {
            code: "shutting_down".into(),
            message: "the daemon is stopping".into(),
        }),
        Err(_) => Err(busy("a job that started first")),
    }
}

/// A checker test pattern of `pitch_px`, unshifted.
pub fn checker(pitch_px: u32) -> Pattern {
    Pattern::Checker(CheckerPattern {
        pitch_px,
        shift_px: [0, 0],
    })
}

/// Serves every waiting console request (on the rig thread, idle).
pub fn serve_pending(daemon: &Daemon) {
    while let Some((request, reply)) = daemon.rig_requests.pop() {
        let answer = serve(daemon, &request).map_err(|stop| match stop {
            Stop::Failed(e) | Stop::Paused(e) => e,
            Stop::Cancelled => JobError {
                code: "shutting_down".into(),
                message: "the daemon is stopping".into(),
            },
        });
        let _ = reply.send(answer);
    }
}

fn serve(daemon: &Daemon, request: &RigRequest) -> Result<RigAnswer, Stop> {
    let mut leases = Leases::acquire(daemon, "console")?;
    match request {
        RigRequest::Show(pattern) => {
            if !leases.projector.can_show(pattern) {
                return Err(job_error(
                    "pattern_not_stored",
                    format!(
                        "the projector cannot show {} (a DLP controller shows its stored patterns only)",
                        pattern.describe()
                    ),
                ));
            }
            leases
                .projector
                .show(pattern, super::lockstep::SHOW_TIMEOUT)
                .map_err(super::job::driver_stop)?;
            daemon.rig_requests.set_pattern(pattern.clone());
            Ok(RigAnswer::Shown)
        }
        RigRequest::Preview { exposure_us, gain } => {
            let pattern = daemon.rig_requests.pattern();
            let settings = &daemon.config.capture;
            let cancel = std::sync::atomic::AtomicBool::new(false);
            let timeout = Duration::from_micros(u64::from(*exposure_us))
                + Duration::from_millis(settings.frame_timeout_ms);
            let size = daemon.rig.camera_resolution;
            let frame = {
                let mut step = Lockstep::over(&mut leases, daemon, timeout, &cancel);
                step.configure(*exposure_us, *gain)?;
                step.start()?;
                let taken = step.take(&pattern, &|_| Ok(None), size, false);
                // Stop blanks the projector: the test pattern goes back on.
                let stopped = step.stop();
                let frame = match taken? {
                    Take::Accepted(shot) => shot.frame,
                    Take::Rejected(why) => {
                        return Err(job_error(
                            "frame_rejected",
                            format!("the preview frame was rejected: {why}"),
                        ));
                    }
                };
                stopped?;
                frame
            };
            if pattern != Pattern::Black {
                leases
                    .projector
                    .show(&pattern, super::lockstep::SHOW_TIMEOUT)
                    .map_err(super::job::driver_stop)?;
            }
            Ok(RigAnswer::Frame(frame))
        }
    }
}

/// The share of `frame`'s pixels at the camera's largest code (clipped).
pub fn saturated_fraction(frame: &Frame) -> f64 {
    let top = ((1u32 << frame.bit_depth.clamp(1, 16)) - 1) as u16;
    let clipped = frame.pixels.iter().filter(|&&v| v >= top).count();
    clipped as f64 / frame.pixels.len().max(1) as f64
}

/// `frame` as an 8-bit grayscale PNG, contrast-stretched between its 0.5
/// and 99.5 percentiles (a preview to look at, not data).
pub fn preview_png(frame: &Frame) -> Result<Vec<u8>, String> {
    let mut sorted = frame.pixels.clone();
    sorted.sort_unstable();
    let at = |p: f64| {
        sorted
            .get(((sorted.len().saturating_sub(1)) as f64 * p).round() as usize)
            .copied()
            .unwrap_or(0)
    };
    let (low, high) = (f32::from(at(0.005)), f32::from(at(0.995)));
    let span = (high - low).max(1.0);
    let gray: Vec<u8> = frame
        .pixels
        .iter()
        .map(|&v| (((f32::from(v) - low) / span).clamp(0.0, 1.0) * 255.0).round() as u8)
        .collect();
    let img = image::GrayImage::from_raw(frame.width, frame.height, gray)
        .ok_or("the frame's pixels do not match its size")?;
    let mut bytes = std::io::Cursor::new(Vec::new());
    img.write_to(&mut bytes, image::ImageFormat::Png)
        .map_err(|e| e.to_string())?;
    Ok(bytes.into_inner())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_preview_png_stretches_the_frame() {
        let pixels: Vec<u16> = (0..100u16).map(|i| 1000 + i * 10).collect();
        let frame = Frame {
            pixels,
            width: 10,
            height: 10,
            bit_depth: 12,
            frame_id: 1,
            timestamp_ns: 0,
            exposure_us: 10_000,
        };
        let png = preview_png(&frame).unwrap();
        let back = image::load_from_memory(&png).unwrap().into_luma8();
        assert_eq!(back.dimensions(), (10, 10));
        let raw = back.into_raw();
        assert_eq!(raw[0], 0);
        assert_eq!(raw[99], 255);
        assert!(raw.windows(2).all(|w| w[0] <= w[1]), "monotone");
        assert_eq!(saturated_fraction(&frame), 0.0);
        let clipped = Frame {
            pixels: vec![4095, 4095, 100, 4095],
            width: 2,
            height: 2,
            ..frame
        };
        assert_eq!(saturated_fraction(&clipped), 0.75);
    }
}
