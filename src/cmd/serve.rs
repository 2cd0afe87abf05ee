//! `lamina serve`: the acquisition daemon. Opens the store and the rig,
//! starts the sequencer and solver threads, serves the HTTP API, talks to
//! systemd (`READY=1`, watchdog pings while the sequencer is alive,
//! `STOPPING=1`), and on SIGTERM/SIGINT stops taking captures, interrupts the
//! running one, and closes the devices in order.
//! The HTTP server and its limits are [`crate::server`].

use std::io::Write;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::Args as ClapArgs;

use crate::config::{self, Config};
use crate::daemon::{Daemon, Wake};
use crate::server::{Limits, bind, serve_http};

/// Arguments of `lamina serve`.
#[derive(Debug, ClapArgs)]
pub struct Args {
    /// Configuration file (TOML; see `lamina config example`).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Use the simulated rig: no hardware, no config needed.
    #[arg(long)]
    pub mock: bool,
    /// Scene of the simulated rig (TOML: [medium], [[layer]] image + depth_t).
    #[arg(long, value_name = "FILE")]
    pub mock_scene: Option<PathBuf>,
    /// Inject a fault into the simulated rig, KIND@FRAME (repeatable):
    /// drop, stale, timeout, disconnect, ignore-trigger, slow, shift.
    #[arg(long, value_name = "KIND@FRAME")]
    pub mock_fault: Vec<String>,
    /// The simulated camera also writes every frame it delivers to DIR
    /// (`frame-<frame_id>.u16`), to check the stored record against it.
    #[arg(long, value_name = "DIR")]
    pub mock_tap: Option<PathBuf>,
    /// Listen here instead (`127.0.0.1:0` picks a free port).
    #[arg(long, value_name = "ADDR:PORT")]
    pub listen: Option<std::net::SocketAddr>,
    /// Data directory (captures and the job index).
    #[arg(long)]
    pub data_dir: Option<PathBuf>,
}

/// Run the daemon until SIGTERM or SIGINT.
pub fn run(args: Args) -> Result<()> {
    let mut config = match &args.config {
        Some(p) => Config::load(p)?,
        None if args.mock || args.mock_scene.is_some() => Config::default(),
        None => anyhow::bail!(
            "no rig configured: pass --mock for the simulated rig, or --config FILE (see `lamina config example`)"
        ),
    };
    if args.mock || args.mock_scene.is_some() {
        config.rig.mock = true;
    }
    if args.mock_scene.is_some() {
        config.rig.mock_scene = args.mock_scene.clone();
    }
    config
        .rig
        .mock_faults
        .extend(args.mock_fault.iter().cloned());
    if args.mock_tap.is_some() {
        config.rig.mock_tap = args.mock_tap.clone();
    }
    if let Some(l) = args.listen {
        config.server.listen = l;
    }
    if args.data_dir.is_some() {
        config.store.data_dir = args.data_dir.clone();
    }
    config.validate()?;
    let limits = Limits::new(&config.server)?;
    let data_dir = config
        .store
        .data_dir
        .clone()
        .unwrap_or_else(config::default_data_dir);
    let (store, recovery) = crate::store::Store::open(
        &data_dir,
        crate::store::OpenOptions {
            requeue_interrupted: config.store.requeue_interrupted,
            resume_scans: config.scan.resume_scans,
        },
    )
    .map_err(|e| anyhow::anyhow!("{e}; {}", e.help()))?;
    for id in &recovery.interrupted {
        tracing::warn!(job = %id, "job was interrupted by the last shutdown or crash");
    }
    for id in &recovery.requeued {
        tracing::info!(job = %id, "queued again ([store] requeue_interrupted, [scan] resume_scans)");
    }
    let rig = crate::rig::open(&config)?;
    let (token, token_file) = match config.token()? {
        Some(t) => (t, None),
        None => {
            let (t, f) = local_token(&data_dir)?;
            (t, Some(f))
        }
    };
    let listen = config.server.listen;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("lamina-http")
        .build()
        .context("starting the async runtime")?;
    let listener = runtime
        .block_on(async { bind(listen) })
        .with_context(|| format!("cannot listen on {listen} (is another lamina running?)"))?;
    let local = listener.local_addr()?;
    if !local.ip().is_loopback() && !config.server.auth_reads {
        tracing::warn!(
            "listening on {local}, not a loopback address, with [server] auth_reads = false: anyone who can reach this port can read every capture, frame and event without the token"
        );
    }
    let rig_desc = format!(
        "{} rig {}x{} ({})",
        rig.kind,
        rig.resolution.0,
        rig.resolution.1,
        rig.devices
            .iter()
            .map(|d| d.display_name())
            .collect::<Vec<_>>()
            .join(", ")
    );
    let store = Arc::new(store);
    let (daemon, wake_rx) = Daemon::new(config, store, rig, Some(token));
    let (solver, solver_thread) = crate::sequencer::solve::spawn(daemon.clone())?;
    let sequencer_thread = crate::sequencer::spawn(daemon.clone(), wake_rx, solver)?;
    {
        let mut out = std::io::stdout().lock();
        writeln!(
            out,
            "lamina {} serving on http://{local}",
            env!("CARGO_PKG_VERSION")
        )?;
        writeln!(out, "  {rig_desc}")?;
        writeln!(
            out,
            "  console http://{local}/ (in a browser; sign in with the token)"
        )?;
        writeln!(out, "  data dir {}", data_dir.display())?;
        if let Some(f) = &token_file {
            writeln!(
                out,
                "  token in {} (send it as `Authorization: Bearer …`)",
                f.display()
            )?;
        }
        let partial = daemon.store.partial_dirs().map(|v| v.len()).unwrap_or(0);
        if partial > 0 {
            writeln!(
                out,
                "  {partial} unfinished attempt(s) kept for inspection in {}",
                daemon.store.data_dir().join("captures/.partial").display()
            )?;
        }
        if !recovery.interrupted.is_empty() {
            writeln!(
                out,
                "  {} capture(s) were interrupted by the last stop",
                recovery.interrupted.len()
            )?;
        }
        out.flush()?;
    }
    let app = crate::api::router(daemon.clone());
    let d2 = daemon.clone();
    runtime.block_on(async move {
        let _ = sd_notify::notify(false, &[sd_notify::NotifyState::Ready]);
        tokio::spawn(watchdog(d2.clone()));
        serve_http(listener, app, limits, shutdown_signal(d2)).await;
    });
    let _ = sd_notify::notify(false, &[sd_notify::NotifyState::Stopping]);
    daemon.wake(Wake::Shutdown);
    let _ = sequencer_thread.join();
    drop(daemon);
    // The solver thread ends when the sequencer's handle (its only sender)
    // is gone; a solve in progress is interrupted through its flag.
    let _ = solver_thread.join();
    // A blocking task still running (a device discovery) is not waited for.
    runtime.shutdown_timeout(Duration::from_millis(500));
    Ok(())
}

/// Pings the systemd watchdog, but only while the sequencer loop shows life:
/// a wedged sequencer stops the pings and systemd restarts the service.
async fn watchdog(d: Arc<Daemon>) {
    let mut usec = 0u64;
    if !sd_notify::watchdog_enabled(false, &mut usec) {
        return;
    }
    let period = Duration::from_micros(usec / 2).max(Duration::from_millis(100));
    let mut tick = tokio::time::interval(period);
    loop {
        tick.tick().await;
        if d.heartbeat.age() < Duration::from_micros(usec) {
            let _ = sd_notify::notify(false, &[sd_notify::NotifyState::Watchdog]);
        } else {
            tracing::error!(
                "the sequencer has shown no life for {:?}; withholding the watchdog ping",
                d.heartbeat.age()
            );
        }
    }
}

async fn shutdown_signal(d: Arc<Daemon>) {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    tokio::select! { _ = ctrl_c => {}, _ = term => {} }
    tracing::info!("shutting down: interrupting the running capture");
    // Event streams see it and end with a `shutdown` event.
    d.begin_shutdown();
}

/// The token of a daemon with none configured: kept in `<data_dir>/token`
/// (mode 0600) so clients on this machine find it and it survives restarts.
fn local_token(data_dir: &std::path::Path) -> Result<(String, PathBuf)> {
    use std::os::unix::fs::OpenOptionsExt;
    let path = data_dir.join("token");
    if let Ok(text) = std::fs::read_to_string(&path) {
        let t = text.trim().to_string();
        if config::check_token(&t).is_ok() {
            if let Some(warning) = config::exposed_secret(&path) {
                tracing::warn!("{warning}");
            }
            return Ok((t, path));
        }
    }
    let mut bytes = [0u8; 24];
    rand::fill(&mut bytes);
    let token: String = bytes.iter().map(|b| format!("{b:02x}")).collect();
    // Created 0600 from the start (never readable by others, even briefly),
    // then renamed into place like every other file we write.
    let tmp = data_dir.join(".token.tmp");
    let _ = std::fs::remove_file(&tmp);
    let write = || -> std::io::Result<()> {
        let mut f = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .mode(0o600)
            .open(&tmp)?;
        f.write_all(format!("{token}\n").as_bytes())?;
        f.sync_all()?;
        std::fs::rename(&tmp, &path)
    };
    write().with_context(|| format!("writing {}", path.display()))?;
    Ok((token, path))
}
