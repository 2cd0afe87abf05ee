//! The daemon's configuration: one TOML file, `deny_unknown_fields` at every
//! level, validated once at start (`lamina config check FILE`), with a
//! commented example (`lamina config example`, kept in sync with this code by
//! a test against `systemd/lamina.toml`).
//!
//! Precedence, highest first: command-line flags, environment
//! (`LAMINA_TOKEN`, `STATE_DIRECTORY` from systemd), the file, built-in
//! defaults. `lamina serve --mock` needs no file at all.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};

pub use crate::sequencer::plan::CaptureDefaults;

/// The whole file.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// HTTP server.
    pub server: ServerConfig,
    /// Where captures and the job index live.
    pub store: StoreConfig,
    /// Which devices make up the rig.
    pub rig: RigConfig,
    /// Defaults of a capture request.
    pub capture: CaptureDefaults,
    /// The scattering medium assumed when solving real captures.
    pub medium: MediumConfig,
    /// Rig calibration (alignment, fields, drift).
    pub calibration: CalibrationConfig,
    /// Unattended scans on the XY stage.
    pub scan: ScanConfig,
}

/// `[scan]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ScanConfig {
    /// Millimetres of painting per projector pixel: a tile's field of view
    /// is the projector grid times this. Unset: scans are refused
    /// (`scan_not_calibrated`) until it is given.
    pub mm_per_px: Option<f64>,
    /// The most tiles one scan may have.
    pub max_tiles: u32,
    /// Wait after each move before the tile's first frame, ms (the
    /// gantry's ringing dies down).
    pub settle_ms: u64,
    /// Run the drift check (`[calibration] drift_threshold_px`) before a
    /// scan's first tile and then every this many tiles; a drift over the
    /// threshold pauses the scan (`calibration_drift`). 0: never (a rig
    /// with no alignment has nothing to check against).
    pub drift_check_every: u32,
    /// A scan paused by a full disk resumes by itself once the next tile
    /// fits above `[store] reserve_mb` again. `false`: it stays paused
    /// until `POST /api/v1/scans/{id}/resume`. (A stage alarm, a device
    /// fault or a drift always waits for the operator.)
    pub resume_when_clear: bool,
    /// At start, queue again every scan a crash, a power cut or a stop
    /// left `interrupted`, as `POST …/resume` would: for an unattended
    /// restart by systemd. `false`: they wait for the operator.
    pub resume_scans: bool,
    /// When a scan runs again (after a crash, a power cut or a pause) with
    /// tiles left, the stage first returns to the last captured tile and
    /// one pitch is taken there again; its frames are compared with the
    /// tile's stored ones by phase correlation. `false`: no check.
    pub return_check: bool,
    /// The largest shift between them, camera px, that still counts as
    /// back in place; over it (or no correlation) the scan pauses
    /// (`scan_position_lost`): the stage lost steps, or the painting moved.
    pub return_tolerance_px: f64,
    /// When a scan selects its depths (on its sample tiles), every other
    /// tile runs the selection as well, for the record: the scan's result
    /// lists what it would have chosen alone on each tile
    /// (`selection_per_tile`). It costs a selection per tile on the solver
    /// thread; the slices do not change.
    pub record_selection: bool,
    /// The TIFF tile edge of a scan's mosaics, px (a multiple of 16, 16 to
    /// 8192): the pyramid halves each level until one tile holds it, and the
    /// console's deep-zoom viewer loads it tile by tile.
    pub mosaic_tile_px: u32,
}

impl Default for ScanConfig {
    fn default() -> Self {
        Self {
            mm_per_px: None,
            max_tiles: 400,
            settle_ms: 200,
            drift_check_every: 0,
            resume_when_clear: true,
            resume_scans: false,
            return_check: true,
            return_tolerance_px: 1.0,
            record_selection: true,
            mosaic_tile_px: 512,
        }
    }
}

/// When captures need an alignment.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RequireCalibration {
    /// When the camera's resolution differs from the projector's (a camera
    /// of the projector's size that is misaligned needs `always`).
    #[default]
    Auto,
    /// Always.
    Always,
    /// Never (captures of an unaligned camera use the plain resize).
    Never,
}

/// `[calibration]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CalibrationConfig {
    /// `auto`, `always` or `never`: when a capture without a valid
    /// alignment is refused (unless the request sets `allow_uncalibrated`).
    pub require: RequireCalibration,
    /// Drift over this many projector px fails the drift check.
    pub drift_threshold_px: f64,
    /// How camera frames are resampled onto the projector grid:
    /// `inverse` (default), `bicubic` or `bilinear`.
    pub interpolation: lamina_calibration::Interpolation,
}

impl Default for CalibrationConfig {
    fn default() -> Self {
        Self {
            require: RequireCalibration::Auto,
            drift_threshold_px: lamina_calibration::DEFAULT_THRESHOLD_PX,
            interpolation: lamina_calibration::Interpolation::Inverse,
        }
    }
}

/// `[server]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServerConfig {
    /// Address and port to listen on.
    pub listen: SocketAddr,
    /// Bearer token for the API (prefer `token_file` or `LAMINA_TOKEN`).
    pub token: Option<String>,
    /// File holding the bearer token (first line).
    pub token_file: Option<PathBuf>,
    /// Also require the token on read-only routes.
    pub auth_reads: bool,
    /// Largest accepted request body, bytes.
    pub max_body_bytes: usize,
    /// Most HTTP connections open at once. Over it, the connection idle the
    /// longest (no request under way) is closed to make room; when every one
    /// has a request under way, the new one gets a 503 and is closed.
    pub max_connections: usize,
    /// A connection must send complete request headers within this many ms
    /// of opening, or of the end of its previous answer (so an idle
    /// keep-alive connection is closed after it too).
    pub header_timeout_ms: u64,
    /// A request body that stops arriving, or an answer the client stops
    /// reading, for this many ms ends its connection.
    pub stall_timeout_ms: u64,
    /// On SIGTERM, requests under way get this many ms to finish (event
    /// streams end at once); the connections left then are dropped.
    pub shutdown_timeout_ms: u64,
    /// Host names accepted in the `Host` header besides loopback ones
    /// (`localhost`, `127.0.0.1`, `[::1]`) when listening on loopback, e.g.
    /// the name a reverse proxy on this machine passes on. Other names are
    /// refused (421), against DNS rebinding from a browser.
    pub allowed_hosts: Vec<String>,
    /// `POST /api/v1/calibrations` waits at most this many ms for its job
    /// (queued behind captures, then run) before answering 202 with the job
    /// to follow, as `?wait=false` does at once: no request is held open
    /// for as long as a queue may take.
    pub calibration_wait_ms: u64,
}

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            listen: SocketAddr::from(([127, 0, 0, 1], 7878)),
            token: None,
            token_file: None,
            auth_reads: false,
            max_body_bytes: 64 * 1024,
            max_connections: 256,
            header_timeout_ms: 10_000,
            stall_timeout_ms: 60_000,
            shutdown_timeout_ms: 3_000,
            allowed_hosts: Vec::new(),
            calibration_wait_ms: 300_000,
        }
    }
}

/// `[store]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StoreConfig {
    /// Data directory (default: `$STATE_DIRECTORY`, else `~/.local/state/lamina`).
    pub data_dir: Option<PathBuf>,
    /// Put captures interrupted by a crash back in the queue at start.
    pub requeue_interrupted: bool,
    /// Space kept free on the data directory's filesystem, MiB: a capture
    /// starts only with room for its frames and results on top of it, and
    /// stops (`disk_full`) before a stack would eat into it, so the job
    /// index always has room to record how the job ended.
    pub reserve_mb: u64,
}

impl Default for StoreConfig {
    fn default() -> Self {
        Self {
            data_dir: None,
            requeue_interrupted: false,
            reserve_mb: 256,
        }
    }
}

/// `[rig]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RigConfig {
    /// Use the simulated rig (`mock-hw`) instead of real devices.
    pub mock: bool,
    /// Scene file of the simulated rig (TOML); the built-in two-layer scene if absent.
    pub mock_scene: Option<PathBuf>,
    /// Faults injected into the simulated rig, `KIND@FRAME`.
    pub mock_faults: Vec<String>,
    /// The simulated camera also writes every frame it delivers here
    /// (`frame-<frame_id>.u16`), to check stored captures against it.
    pub mock_tap: Option<PathBuf>,
    /// The simulated rig's camera: `mock` (the mock camera), or `aravis-fake`
    /// (the aravis backend against Aravis's fake GigE Vision camera on
    /// 127.0.0.1, its frames rendered from the scene; needs the `aravis`
    /// feature, and supports only `drop` faults).
    pub mock_camera: String,
    /// Projector selector (`backend[:key=value,…]`).
    pub projector: Option<String>,
    /// Camera selector.
    pub camera: Option<String>,
    /// Trigger-controller selector. When set, the camera is started in
    /// hardware-trigger mode and the controller fires each exposure.
    /// `projector`: a DLP controller's TRIG_OUT_1 is wired to the camera and
    /// each pattern, shown once, fires its exposure (no trigger controller).
    pub trigger: Option<String>,
    /// The camera input line the trigger controller is wired to.
    pub trigger_line: u8,
    /// XY stage selector (unattended scans).
    pub stage: Option<String>,
    /// White reference target selector: a device that puts a white tile in
    /// front of the object for the `align`, `field` and `response`
    /// calibrations and takes it away after. Without one, the operator
    /// places the white target before asking for those calibrations. The
    /// simulated rig always has one (`mock`).
    pub reference: Option<String>,
    /// How long a capture waits for the rig when another holds it, seconds.
    pub lease_timeout_s: u64,
    /// The simulated rig's projector: `mock`, or a DLP controller selector
    /// (`dlpc350`, `dlpc900[:id=…]`) driven over USB with `[rig.dlp]` while
    /// the simulated camera renders the scene under the same patterns —
    /// bring-up of a projector before the camera is there (needs the
    /// `dlp-usb` feature).
    pub mock_projector: String,
    /// The simulated rig's stage: `mock` (the mock stage), or a real
    /// stage's selector (`grbl:path=/dev/ttyACM0`, or the pty that
    /// `lamina-grbl-sim` prints) whose read-back position moves the
    /// simulated camera's window over the painting: the GRBL backend and a
    /// controller (or its simulator) tried on the simulated painting; or
    /// `none`: a simulated rig without a stage (scans are refused with
    /// `stage_required`, as on a real rig without one).
    pub mock_stage: String,
    /// `[rig.dlp]`: a DLPC350/DLPC900 projector's stored patterns and timing.
    pub dlp: DlpConfig,
}

/// `[rig.dlp]`: how a DLPC350 or DLPC900 projector (`projector = "dlpc350"`
/// or `"dlpc900"`) shows the capture patterns stored in its flash.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DlpConfig {
    /// The pattern map `lamina dlp patterns` wrote (`dlp-patterns.toml`),
    /// whose images are uploaded to the flash. Without it the projector can
    /// show black only, and captures are refused.
    pub patterns: Option<PathBuf>,
    /// Exposure of each pattern, µs. The camera's exposure must fit in it.
    pub exposure_us: u32,
    /// Pattern period, µs (≥ exposure; on the DLPC350 equal to it or at
    /// least 230 µs longer).
    pub period_us: u32,
    /// TRIG_OUT_1 active low.
    pub trigger_out_invert: bool,
    /// TRIG_OUT_1 rising-edge delay, µs (DLPC350: −20.05..=2.787).
    pub trigger_out_rising_delay_us: f64,
    /// TRIG_OUT_1 falling-edge delay, µs.
    pub trigger_out_falling_delay_us: f64,
}

impl Default for DlpConfig {
    fn default() -> Self {
        Self {
            patterns: None,
            exposure_us: 16_667,
            period_us: 16_667,
            trigger_out_invert: false,
            trigger_out_rising_delay_us: 0.0,
            trigger_out_falling_delay_us: 0.0,
        }
    }
}

/// The DLP projector backends `[rig.dlp]` applies to.
pub const DLP_BACKENDS: [&str; 2] = ["dlpc350", "dlpc900"];

/// `[rig] trigger` when the projector's trigger output paces the camera.
pub const TRIGGER_FROM_PROJECTOR: &str = "projector";

impl Default for RigConfig {
    fn default() -> Self {
        Self {
            mock: false,
            mock_scene: None,
            mock_faults: Vec::new(),
            mock_tap: None,
            mock_camera: MOCK_CAMERAS[0].to_string(),
            projector: None,
            camera: None,
            trigger: None,
            trigger_line: 0,
            stage: None,
            reference: None,
            lease_timeout_s: 3600,
            mock_projector: "mock".into(),
            mock_stage: "mock".into(),
            dlp: DlpConfig::default(),
        }
    }
}

/// The largest `[server] max_connections`.
pub const MAX_CONNECTIONS_LIMIT: usize = 16_384;

/// `[rig] mock_stage` of a simulated rig without a stage.
pub const NO_STAGE: &str = "none";

/// The values of `[rig] mock_camera`.
pub const MOCK_CAMERAS: [&str; 2] = ["mock", "aravis-fake"];

/// `[medium]`: the PSF parameters used to solve captures of real objects
/// (the mock rig records its scene's own medium instead).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MediumConfig {
    /// Forward-scattering parameter q, in (−1, 1).
    pub q: f64,
    /// Extinction per projector pixel σ, 1/px.
    pub sigma_per_px: f64,
    /// Radius of the sampled PSF, px.
    pub psf_radius_px: usize,
    /// Fit the medium's PSF to each capture's frames before its depths are
    /// selected (only solves that select them; a request's `solve.medium`
    /// overrides it; a scan fits once, on its first tile, and reuses the
    /// fit): for media Eq. 4 does not describe. Minutes per capture.
    /// Default false.
    pub fit: bool,
    /// Side of the central crop the fit works on, px (at least 32; default
    /// 64): smaller is faster, larger sees more of the painting's texture.
    pub fit_crop_px: usize,
    /// Evaluations of each of the fit's shape searches (at least 1; default
    /// 60): fewer is faster and coarser.
    pub fit_evaluations: usize,
}

impl Default for MediumConfig {
    fn default() -> Self {
        let m = lamina_solver::Medium::default();
        Self {
            q: m.q,
            sigma_per_px: m.sigma_per_px,
            psf_radius_px: m.psf_radius_px,
            fit: false,
            fit_crop_px: FIT_DEFAULTS.0,
            fit_evaluations: FIT_DEFAULTS.1,
        }
    }
}

/// The fit's default crop side and evaluations per search (the solver's).
const FIT_DEFAULTS: (usize, usize) = (64, 60);

impl MediumConfig {
    /// What the medium fit does with `fit_crop_px` and `fit_evaluations`.
    pub fn fit_options(&self) -> lamina_solver::medium_fit::MediumFitOptions {
        lamina_solver::medium_fit::MediumFitOptions {
            confirm_crop_px: self.fit_crop_px,
            evaluations_per_start: self.fit_evaluations,
            ..Default::default()
        }
    }

    /// As the solver's medium.
    pub fn to_medium(&self) -> lamina_solver::Medium {
        lamina_solver::Medium {
            q: self.q,
            sigma_per_px: self.sigma_per_px,
            psf_radius_px: self.psf_radius_px,
            ..lamina_solver::Medium::default()
        }
    }
}

/// The commented example config (`lamina config example`); also installed as
/// `systemd/lamina.toml`.
pub const EXAMPLE: &str = include_str!("../systemd/lamina.toml");

impl Config {
    /// Reads and validates `path`.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading config {}", path.display()))?;
        Self::parse(&text).with_context(|| format!("config {}", path.display()))
    }

    /// Parses and validates TOML text.
    pub fn parse(text: &str) -> Result<Self> {
        let config: Config =
            toml::from_str(text).map_err(|e| anyhow::anyhow!("{}", e.message()))?;
        config.validate()?;
        Ok(config)
    }

    /// Checks every value once, so a bad file fails at start, not mid-scan.
    pub fn validate(&self) -> Result<()> {
        if self.server.token.is_some() && self.server.token_file.is_some() {
            bail!("[server] has both token and token_file; keep one");
        }
        if let Some(t) = &self.server.token {
            check_token(t).context("[server] token")?;
        }
        if !(self.calibration.drift_threshold_px > 0.0
            && self.calibration.drift_threshold_px <= 100.0)
        {
            bail!("[calibration] drift_threshold_px must be in (0, 100] projector px");
        }
        if self.server.max_body_bytes < 1024 {
            bail!("[server] max_body_bytes must be at least 1024");
        }
        if let Some(s) = self.scan.mm_per_px
            && !(s.is_finite() && s > 0.0 && s <= 100.0)
        {
            bail!("[scan] mm_per_px must be in (0, 100] mm per projector pixel");
        }
        let tolerance = self.scan.return_tolerance_px;
        if !(tolerance.is_finite() && tolerance > 0.0 && tolerance <= 100.0) {
            bail!("[scan] return_tolerance_px must be in (0, 100] camera px");
        }
        if self.scan.max_tiles == 0 {
            bail!("[scan] max_tiles must be at least 1");
        }
        let tile = self.scan.mosaic_tile_px;
        if !(16..=8192).contains(&tile) || !tile.is_multiple_of(16) {
            bail!("[scan] mosaic_tile_px must be a multiple of 16 from 16 to 8192 (it is {tile})");
        }
        self.validate_server_limits()?;
        if !self.rig.mock && (self.rig.projector.is_none() || self.rig.camera.is_none()) {
            bail!(
                "[rig] needs projector and camera selectors, or mock = true for the simulated rig"
            );
        }
        for s in self
            .rig
            .projector
            .iter()
            .chain(&self.rig.camera)
            .chain(&self.rig.trigger)
            .chain(&self.rig.stage)
            .chain(&self.rig.reference)
        {
            s.parse::<lamina_drivers::Selector>()
                .map_err(|e| anyhow::anyhow!("[rig] {e}; {}", e.help()))?;
        }
        for f in &self.rig.mock_faults {
            f.parse::<lamina_mock_hw::Fault>()
                .map_err(|e| anyhow::anyhow!("[rig] mock_faults: {e}"))?;
        }
        self.validate_mock_camera()?;
        self.validate_mock_stage()?;
        self.validate_dlp()?;
        let c = &self.capture;
        c.validate()
            .map_err(|e| anyhow::anyhow!("[capture] {}", e.message))?;
        if c.frame_timeout_ms == 0 {
            bail!("[capture] frame_timeout_ms must be positive");
        }
        self.medium
            .to_medium()
            .validate()
            .map_err(|e| anyhow::anyhow!("[medium] {e}"))?;
        if self.medium.fit_crop_px < 32 {
            bail!(
                "[medium] fit_crop_px = {} is too small (at least 32 px: the largest checker square must fit)",
                self.medium.fit_crop_px
            );
        }
        if self.medium.fit_evaluations == 0 {
            bail!("[medium] fit_evaluations must be at least 1");
        }
        Ok(())
    }

    /// `[server]`: the connection limit, the timeouts and the allowed hosts.
    fn validate_server_limits(&self) -> Result<()> {
        let s = &self.server;
        if !(1..=MAX_CONNECTIONS_LIMIT).contains(&s.max_connections) {
            bail!(
                "[server] max_connections must be 1 to {MAX_CONNECTIONS_LIMIT} (and below the file-descriptor limit, LimitNOFILE= in the unit)"
            );
        }
        if !(100..=600_000).contains(&s.header_timeout_ms) {
            bail!("[server] header_timeout_ms must be 100 to 600000 ms");
        }
        if !(100..=3_600_000).contains(&s.stall_timeout_ms) {
            bail!("[server] stall_timeout_ms must be 100 to 3600000 ms");
        }
        if s.shutdown_timeout_ms > 20_000 {
            bail!(
                "[server] shutdown_timeout_ms must be at most 20000 ms (systemd's TimeoutStopSec=30 must cover it and the devices' close)"
            );
        }
        for h in &s.allowed_hosts {
            let ok = !h.is_empty()
                && h.len() <= 253
                && h.bytes()
                    .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'.');
            if !ok {
                bail!(
                    "[server] allowed_hosts: '{h}' is not a host name (letters, digits, '-' and '.'; no port)"
                );
            }
        }
        Ok(())
    }

    /// `[rig] mock_camera`: a known value, built in, and compatible with the
    /// rest of the simulated rig.
    fn validate_mock_camera(&self) -> Result<()> {
        let camera = self.rig.mock_camera.as_str();
        if !MOCK_CAMERAS.contains(&camera) {
            bail!(
                "[rig] mock_camera = '{camera}': expected one of {}",
                MOCK_CAMERAS.join(", ")
            );
        }
        if camera != "aravis-fake" {
            return Ok(());
        }
        if !cfg!(feature = "aravis") {
            bail!(
                "[rig] mock_camera = 'aravis-fake' needs the aravis backend: rebuild with `cargo build --release --features aravis` (and libaravis-dev and libusb-1.0-0-dev installed)"
            );
        }
        if self.rig.trigger.is_some() {
            bail!(
                "[rig] mock_camera = 'aravis-fake' takes software triggers only; remove [rig] trigger"
            );
        }
        for f in &self.rig.mock_faults {
            if let Ok(fault) = f.parse::<lamina_mock_hw::Fault>()
                && fault.kind != lamina_mock_hw::FaultKind::Drop
            {
                bail!(
                    "[rig] mock_faults: '{f}': the aravis-fake camera supports only drop faults (the frame's packets are all lost)"
                );
            }
        }
        Ok(())
    }

    /// The DLP projector's backend (`dlpc350`/`dlpc900`) when the rig has one.
    pub fn dlp_backend(&self) -> Option<&str> {
        let sel = if self.rig.mock {
            Some(self.rig.mock_projector.as_str())
        } else {
            self.rig.projector.as_deref()
        }?;
        let backend = sel.split(':').next().unwrap_or_default();
        DLP_BACKENDS.iter().copied().find(|b| *b == backend)
    }

    /// Whether the projector's TRIG_OUT_1 fires the camera.
    pub fn projector_paces_camera(&self) -> bool {
        self.rig.trigger.as_deref() == Some(TRIGGER_FROM_PROJECTOR)
    }

    /// `[rig] mock_stage`: `mock`, or a selector of a stage backend built
    /// in, on a simulated rig.
    fn validate_mock_stage(&self) -> Result<()> {
        let stage = self.rig.mock_stage.as_str();
        if stage == "mock" || stage == NO_STAGE {
            return Ok(());
        }
        if !self.rig.mock {
            bail!(
                "[rig] mock_stage applies to the simulated rig (mock = true); for a real rig set stage"
            );
        }
        let sel: lamina_drivers::Selector = stage
            .parse()
            .map_err(|e| anyhow::anyhow!("[rig] mock_stage: {e}"))?;
        if sel.backend != "grbl" {
            bail!(
                "[rig] mock_stage = '{stage}': expected mock, none, or a GRBL stage (grbl:path=…)"
            );
        }
        if !cfg!(feature = "grbl") {
            bail!(
                "[rig] mock_stage = '{stage}' needs the GRBL backend: rebuild with `cargo build --release --features grbl`"
            );
        }
        Ok(())
    }

    /// `[rig] mock_projector`, `trigger = "projector"` and `[rig.dlp]`.
    fn validate_dlp(&self) -> Result<()> {
        let mock_projector = self.rig.mock_projector.as_str();
        if mock_projector != "mock" {
            if !self.rig.mock {
                bail!(
                    "[rig] mock_projector applies to the simulated rig (mock = true); for a real rig set projector"
                );
            }
            let sel: lamina_drivers::Selector = mock_projector
                .parse()
                .map_err(|e| anyhow::anyhow!("[rig] mock_projector: {e}"))?;
            if !DLP_BACKENDS.contains(&sel.backend.as_str()) {
                bail!(
                    "[rig] mock_projector = '{mock_projector}': expected mock, or a DLP controller ({})",
                    DLP_BACKENDS.join(", ")
                );
            }
            if !cfg!(feature = "dlp-usb") {
                bail!(
                    "[rig] mock_projector = '{mock_projector}' needs the DLP USB backend: rebuild with `cargo build --release --features dlp-usb`"
                );
            }
            if self.rig.mock_camera != "mock" {
                bail!("[rig] mock_projector needs mock_camera = 'mock'");
            }
        }
        let dlp = self.dlp_backend();
        if self.projector_paces_camera() && dlp.is_none() {
            bail!(
                "[rig] trigger = 'projector' needs a DLP projector (dlpc350 or dlpc900) whose TRIG_OUT_1 is wired to the camera's line {}",
                self.rig.trigger_line
            );
        }
        let d = &self.rig.dlp;
        if d.exposure_us == 0 || d.period_us < d.exposure_us {
            bail!(
                "[rig.dlp] exposure_us must be positive and period_us at least exposure_us (got {} and {})",
                d.exposure_us,
                d.period_us
            );
        }
        if let Some(path) = &d.patterns {
            if dlp.is_none() {
                bail!(
                    "[rig.dlp] patterns is set but the projector is not a DLP controller ({})",
                    DLP_BACKENDS.join(", ")
                );
            }
            #[cfg(feature = "dlp-usb")]
            {
                let map = lamina_driver_dlp::PatternMap::load(path)
                    .map_err(|e| anyhow::anyhow!("[rig.dlp] patterns: {e}"))?;
                if Some(map.controller.backend()) != dlp {
                    bail!(
                        "[rig.dlp] patterns {} is for a {}, but the projector is a {}",
                        path.display(),
                        map.controller.backend(),
                        dlp.unwrap_or_default()
                    );
                }
            }
            #[cfg(not(feature = "dlp-usb"))]
            let _ = path;
        }
        Ok(())
    }

    /// The bearer token: `LAMINA_TOKEN`, else the config's token or token file.
    pub fn token(&self) -> Result<Option<String>> {
        if let Ok(t) = std::env::var("LAMINA_TOKEN")
            && !t.is_empty()
        {
            check_token(&t).context("LAMINA_TOKEN")?;
            return Ok(Some(t));
        }
        if let Some(t) = &self.server.token {
            return Ok(Some(t.clone()));
        }
        if let Some(f) = &self.server.token_file {
            let text = std::fs::read_to_string(f)
                .with_context(|| format!("reading token file {}", f.display()))?;
            if let Some(warning) = exposed_secret(f) {
                tracing::warn!("{warning}");
            }
            let t = text.lines().next().unwrap_or("").trim().to_string();
            check_token(&t).with_context(|| format!("token file {}", f.display()))?;
            return Ok(Some(t));
        }
        Ok(None)
    }
}

/// A warning if the secret in `path` can be read or changed by anyone but
/// its owner (group or other permission bits set): it is still used, as
/// `ssh` would refuse to, but the operator is told how to fix it.
pub fn exposed_secret(path: &std::path::Path) -> Option<String> {
    use std::os::unix::fs::PermissionsExt;
    let mode = std::fs::metadata(path).ok()?.permissions().mode() & 0o777;
    (mode & 0o077 != 0).then(|| {
        format!(
            "the token file {} has mode {mode:03o}: other users of this machine can read the API token; `chmod 600 {}`",
            path.display(),
            path.display()
        )
    })
}

/// A token is 16 to 256 visible ASCII characters.
pub fn check_token(t: &str) -> Result<()> {
    if t.len() < 16 || t.len() > 256 || !t.chars().all(|c| c.is_ascii_graphic()) {
        bail!("a token must be 16 to 256 visible ASCII characters");
    }
    Ok(())
}

/// The default data directory: `$STATE_DIRECTORY` (systemd), else
/// `$XDG_STATE_HOME/lamina`, else `~/.local/state/lamina`.
pub fn default_data_dir() -> PathBuf {
    if let Some(d) = std::env::var_os("STATE_DIRECTORY").filter(|d| !d.is_empty()) {
        // systemd may pass several, colon-separated; the first is ours.
        let first = d
            .to_string_lossy()
            .split(':')
            .next()
            .unwrap_or("")
            .to_string();
        return PathBuf::from(first);
    }
    if let Some(d) = std::env::var_os("XDG_STATE_HOME").filter(|d| !d.is_empty()) {
        return PathBuf::from(d).join("lamina");
    }
    if let Some(h) = std::env::var_os("HOME").filter(|d| !d.is_empty()) {
        return PathBuf::from(h).join(".local/state/lamina");
    }
    PathBuf::from("lamina-data")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_token_file_others_can_read_is_warned_about() {
        use std::os::unix::fs::PermissionsExt;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("token");
        std::fs::write(&path, "0123456789abcdef0123\n").unwrap();
        for (mode, warned) in [
            (0o600, false),
            (0o400, false),
            (0o640, true),
            (0o644, true),
            (0o606, true),
        ] {
            std::fs::set_permissions(&path, std::fs::Permissions::from_mode(mode)).unwrap();
            let warning = exposed_secret(&path);
            assert_eq!(warning.is_some(), warned, "mode {mode:o}: {warning:?}");
            if let Some(w) = warning {
                assert!(
                    w.contains(&format!("{mode:03o}")) && w.contains("chmod 600"),
                    "{w}"
                );
            }
        }
        let mut config = Config::default();
        config.server.token_file = Some(path.clone());
        // Still used: the warning is the operator's to act on.
        assert_eq!(
            config.token().unwrap().as_deref(),
            Some("0123456789abcdef0123")
        );
    }

    #[test]
    fn the_example_parses_and_matches_the_defaults_it_documents() {
        let c = Config::parse(EXAMPLE).expect("example config is valid");
        // The example spells out the defaults (bar the rig, which it sets to
        // the mock so that it runs anywhere); a change of a default in the
        // code must be mirrored there.
        assert_eq!(c.server, ServerConfig::default());
        assert_eq!(c.store, StoreConfig::default());
        assert_eq!(c.capture, CaptureDefaults::default());
        assert_eq!(c.medium, MediumConfig::default());
        let solver = lamina_solver::medium_fit::MediumFitOptions::default();
        assert_eq!(
            FIT_DEFAULTS,
            (solver.confirm_crop_px, solver.evaluations_per_start),
            "the config's fit defaults are the solver's"
        );
        assert_eq!(c.calibration, CalibrationConfig::default());
        assert_eq!(c.scan, ScanConfig::default());
        assert!(c.rig.mock);
        assert_eq!(c.rig.lease_timeout_s, RigConfig::default().lease_timeout_s);
        assert_eq!(c.rig.mock_projector, RigConfig::default().mock_projector);
        assert_eq!(c.rig.dlp, DlpConfig::default());
    }

    #[test]
    fn every_field_of_the_code_appears_in_the_example() {
        // Serialise a fully populated config and check every key is mentioned
        // (commented out or not) in the example.
        let mut c = Config::default();
        c.server.token_file = Some("/etc/lamina/token".into());
        c.store.data_dir = Some("/var/lib/lamina".into());
        c.rig.mock_scene = Some("scene.toml".into());
        c.rig.projector = Some("mock".into());
        c.rig.camera = Some("mock".into());
        c.rig.trigger = Some("mock".into());
        c.rig.stage = Some("mock".into());
        c.rig.dlp.patterns = Some("dlp-patterns.toml".into());
        let value = toml::Value::try_from(&c).unwrap();
        fn check(section: &str, table: &toml::Table) {
            assert!(
                EXAMPLE.contains(&format!("[{section}]")),
                "[{section}] missing"
            );
            for (key, value) in table {
                match value.as_table() {
                    Some(sub) => check(&format!("{section}.{key}"), sub),
                    None => assert!(
                        EXAMPLE.contains(&format!("{key} =")),
                        "{section}.{key} is not documented in systemd/lamina.toml"
                    ),
                }
            }
        }
        for (section, table) in value.as_table().unwrap() {
            check(section, table.as_table().unwrap());
        }
        assert!(EXAMPLE.contains("token ="));
    }

    #[test]
    fn unknown_and_bad_values_are_refused_with_the_reason() {
        let cases = [
            ("[server]\nlisten = \"127.0.0.1:1\"\nbogus = 1\n", "bogus"),
            ("[rig]\nmock = true\n[capture]\npitches = [1]\n", "pitch"),
            ("[rig]\nmock = true\n[capture]\nphases = 1\n", "phases"),
            (
                "[rig]\nmock = true\n[capture]\nexposure_us = 0\n",
                "exposure",
            ),
            ("[rig]\nmock = true\nmock_faults = [\"melt@3\"]\n", "melt"),
            (
                "[rig]\nmock = true\nmock_projector = \"kms\"\n",
                "mock_projector = 'kms': expected mock, or a DLP controller",
            ),
            (
                "[rig]\nprojector = \"kms\"\ncamera = \"v4l\"\ntrigger = \"projector\"\n",
                "trigger = 'projector' needs a DLP projector",
            ),
            (
                "[rig]\nprojector = \"dlpc350\"\ncamera = \"v4l\"\n[rig.dlp]\nexposure_us = 2000\nperiod_us = 1000\n",
                "period_us at least exposure_us",
            ),
            (
                "[rig]\nprojector = \"kms\"\ncamera = \"v4l\"\n[rig.dlp]\npatterns = \"p.toml\"\n",
                "the projector is not a DLP controller",
            ),
            ("[rig]\nmock = true\n[rig.dlp]\nbogus = 1\n", "bogus"),
            ("[rig]\nprojector = \"mock\"\n", "camera"),
            ("[rig]\nmock = true\n[server]\ntoken = \"short\"\n", "token"),
            ("[rig]\nmock = true\n[medium]\nq = 1.5\n", "medium"),
            (
                "[rig]\nmock = true\n[server]\nmax_connections = 0\n",
                "max_connections",
            ),
            (
                "[rig]\nmock = true\n[server]\nheader_timeout_ms = 0\n",
                "header_timeout_ms",
            ),
            (
                "[rig]\nmock = true\n[server]\nstall_timeout_ms = 10\n",
                "stall_timeout_ms",
            ),
            (
                "[rig]\nmock = true\n[server]\nshutdown_timeout_ms = 60000\n",
                "shutdown_timeout_ms",
            ),
            (
                "[rig]\nmock = true\n[server]\nallowed_hosts = [\"lab:7878\"]\n",
                "allowed_hosts",
            ),
            (
                "[rig]\nmock = true\nmock_camera = \"webcam\"\n",
                "mock_camera",
            ),
            (
                "[rig]\nmock = true\nmock_camera = \"aravis-fake\"\nmock_faults = [\"stale@3\"]\n",
                if cfg!(feature = "aravis") {
                    "only drop faults"
                } else {
                    "--features aravis"
                },
            ),
        ];
        for (text, needle) in cases {
            let e = format!("{:#}", Config::parse(text).unwrap_err());
            assert!(e.contains(needle), "{text:?} → {e}");
        }
    }
}
