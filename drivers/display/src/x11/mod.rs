//! The `x11` backend: a fullscreen override-redirect window on one RandR
//! output of an X server, drawn with `PutImage` into one of two pixmaps and
//! put on screen with the Present extension.
//!
//! [`X11Factory`] lists the outputs of a display and opens one as an
//! [`X11Projector`]. `show` returns once the server's Present
//! `CompleteNotify` says the pattern is on the output, with
//! [`Shown::at_ns`] from that event's `ust` (µs on `CLOCK_MONOTONIC`):
//! - after a *flip*, `ust` is the vblank at which the new buffer started
//!   scanning out, and is used as is;
//! - after a *copy*, the copy may have landed mid-frame, so `show` also
//!   waits (Present `NotifyMSC`) for the next vblank, the first frame that
//!   is entirely the new pattern, and reports that one.
//!
//! Each present targets a later vblank than the previous pattern's, so no
//! pattern replaces another within one frame and the timestamps strictly
//! increase.
//!
//! # Threads
//! The projector is used by the thread that owns it (it is `Send`, not
//! `Sync`). It never blocks without a bound: event waits poll the socket
//! with the caller's timeout (a late event is a recoverable
//! [`DriverError::Timeout`]), and every request, reply and flush goes
//! through [`stream::DeadlineStream`], so a stalled server also ends in a
//! timeout — after which the connection is dropped and later calls say
//! [`DriverError::Disconnected`].

mod outputs;
mod stream;

use std::net::{TcpStream, ToSocketAddrs};
use std::os::fd::AsFd;
use std::os::unix::net::UnixStream;
use std::time::{Duration, Instant};

use lamina_drivers::{
    DeviceInfo, DeviceRole, Discovery, DriverError, Pattern, Projector, ProjectorFactory, Result,
    Selector, Shown, Unusable,
};
use rustix::event::PollFlags;
use x11rb::connection::{Connection, RequestConnection};
use x11rb::errors::{ConnectError, ConnectionError, ReplyError, ReplyOrIdError};
use x11rb::protocol::Event;
use x11rb::protocol::present::{self, CompleteKind, CompleteMode, CompleteNotifyEvent};
use x11rb::protocol::randr;
use x11rb::protocol::xproto::{
    self, ConfigureWindowAux, ConnectionExt as _, CreateGCAux, CreateWindowAux, EventMask,
    ImageFormat, ImageOrder, Rectangle, StackMode, VisualClass, WindowClass,
};
use x11rb::reexports::x11rb_protocol::parse_display::{self, ConnectAddress};
use x11rb::reexports::x11rb_protocol::xauth;
use x11rb::rust_connection::{DefaultStream, RustConnection};
use x11rb::wrapper::ConnectionExt as _;

use crate::poll::wait_ready;
use crate::render;
use outputs::{OutputState, choose_output};
use stream::DeadlineStream;

/// Backend name, as in selectors (`x11:display=:0,output=DVI-I-1`).
pub const BACKEND: &str = "x11";

/// How long opening (connecting, querying RandR, creating the window) may
/// take in all.
const OPEN_TIMEOUT: Duration = Duration::from_secs(5);
/// The bound of [`Projector::blank`] and of the clean-up on drop.
const BLANK_TIMEOUT: Duration = Duration::from_secs(2);
/// Bytes of a `PutImage` request before its data.
const PUT_IMAGE_HEADER: usize = 24;

type Conn = RustConnection<DeadlineStream>;

/// Lists and opens X11 outputs as projectors.
///
/// Selector keys: `display` (`:0`; default `$DISPLAY` when the factory was
/// made), `output` (the RandR output name, `DVI-I-1`; may be left out when
/// exactly one output is active), or `id` = `display/output` as listed.
#[derive(Debug, Clone, Default)]
pub struct X11Factory {
    default_display: Option<String>,
}

impl X11Factory {
    /// A factory whose default display is `$DISPLAY`, read now.
    pub fn new() -> Self {
        Self::with_default_display(std::env::var("DISPLAY").ok())
    }

    /// A factory with an explicit default display (`None`: a selector must
    /// name one).
    pub fn with_default_display(display: Option<String>) -> Self {
        Self {
            default_display: display.filter(|d| !d.is_empty()),
        }
    }

    /// The display and output a selector names.
    fn target(&self, selector: &Selector) -> Result<(String, Option<String>)> {
        let (mut display, mut output) = (
            selector.get("display").map(str::to_string),
            selector.get("output").map(str::to_string),
        );
        if let Some(id) = selector.get("id") {
            let (d, o) = id
                .rsplit_once('/')
                .ok_or_else(|| DriverError::BadSelector {
                    selector: selector.to_string(),
                    reason: "an x11 id is `display/output`, e.g. `:0/DVI-I-1`".into(),
                })?;
            display.get_or_insert_with(|| d.to_string());
            output.get_or_insert_with(|| o.to_string());
        }
        let display = display
            .or_else(|| self.default_display.clone())
            .ok_or_else(|| DriverError::BadSelector {
                selector: selector.to_string(),
                reason: "no X display: set DISPLAY in the service's environment or give \
                         `display=:0` in the selector"
                    .into(),
            })?;
        Ok((display, output))
    }

    /// The outputs of `display`, with what `lamina devices` shows of each.
    fn survey(&self, display: &str) -> Result<(Vec<DeviceInfo>, Vec<Unusable>)> {
        let deadline = Instant::now() + OPEN_TIMEOUT;
        let device = display_device(display);
        let (conn, screen) = connect(display, deadline)?;
        let root = conn.setup().roots[screen].root;
        let outputs = outputs::query(&conn, root).map_err(|e| reply_error(&device, e))?;
        let mut devices = Vec::new();
        let mut unusable = Vec::new();
        for o in &outputs {
            match o.usable(&device) {
                Ok(()) => devices.push(output_info(display, o)),
                Err(e) if o.connected => {
                    unusable.push(Unusable::new(format!("{display}/{}", o.name), &e))
                }
                Err(_) => {}
            }
        }
        Ok((devices, unusable))
    }
}

impl ProjectorFactory for X11Factory {
    fn backend(&self) -> &'static str {
        BACKEND
    }

    fn list(&self) -> Result<Vec<DeviceInfo>> {
        let (display, _) = self.target(&Selector::backend(BACKEND))?;
        Ok(self.survey(&display)?.0)
    }

    fn discover(&self) -> Discovery {
        let listed = self
            .target(&Selector::backend(BACKEND))
            .and_then(|(display, _)| self.survey(&display));
        match listed {
            Ok((devices, unusable)) => Discovery {
                role: DeviceRole::Projector,
                backend: BACKEND.into(),
                devices,
                unusable,
            },
            Err(e) => Discovery::from_list(DeviceRole::Projector, BACKEND, Err(e)),
        }
    }

    fn open(&self, selector: &Selector) -> Result<Box<dyn Projector>> {
        let (display, output) = self.target(selector)?;
        Ok(Box::new(X11Projector::open(
            &display,
            output.as_deref(),
            selector,
        )?))
    }
}

fn display_device(display: &str) -> String {
    format!("X display {display}")
}

fn output_info(display: &str, o: &OutputState) -> DeviceInfo {
    let crtc = o.crtc.as_ref();
    let mut model = match crtc {
        Some(c) => format!("{}x{}+{}+{}", c.width, c.height, c.x, c.y),
        None => "off".into(),
    };
    if let Some((w, h)) = o.preferred.first() {
        model.push_str(&format!(", native {w}x{h}"));
    }
    DeviceInfo {
        role: DeviceRole::Projector,
        backend: BACKEND.into(),
        id: format!("{display}/{}", o.name),
        vendor: None,
        model: Some(model),
        serial: None,
    }
}

/// Connects to `display`, every step bounded by `deadline`.
fn connect(display: &str, deadline: Instant) -> Result<(Conn, usize)> {
    let device = display_device(display);
    let parsed =
        parse_display::parse_display(Some(display)).map_err(|e| DriverError::BadSelector {
            selector: format!("display={display}"),
            reason: e.to_string(),
        })?;
    let screen = usize::from(parsed.screen);
    let mut failure: Option<std::io::Error> = None;
    for addr in parsed.connect_instruction() {
        let stream = match addr {
            ConnectAddress::Hostname(host, port) => connect_tcp(host, port, deadline),
            ConnectAddress::Socket(path) => {
                connect_unix(&path).and_then(DefaultStream::from_unix_stream)
            }
            _ => continue,
        };
        let (stream, (family, address)) = match stream {
            Ok(s) => s,
            Err(e) => {
                failure = Some(e);
                continue;
            }
        };
        // No usable xauth entry: try without, as Xlib does.
        let (auth_name, auth_data) = xauth::get_auth(family, &address, parsed.display)
            .ok()
            .flatten()
            .unwrap_or_default();
        let stream = DeadlineStream::new(stream, deadline);
        let conn =
            RustConnection::connect_to_stream_with_auth_info(stream, screen, auth_name, auth_data)
                .map_err(|e| match e {
                    ConnectError::SetupAuthenticate(_) | ConnectError::SetupFailed(_) => {
                        DriverError::PermissionDenied {
                            device: format!(
                                "{device} (the server refused us: {e}; give the service the \
                         display's XAUTHORITY cookie or allow it with `xhost +si:localuser:lamina`)"
                            ),
                        }
                    }
                    ConnectError::IoError(io) if io.kind() == std::io::ErrorKind::TimedOut => {
                        DriverError::Timeout {
                            device: device.clone(),
                            operation: "connect",
                            after: OPEN_TIMEOUT,
                        }
                    }
                    ConnectError::InvalidScreen => DriverError::NotFound {
                        role: "projector",
                        selector: format!("x11:display={display} (no such screen)"),
                    },
                    other => DriverError::Disconnected {
                        device: device.clone(),
                        reason: format!("X11 connection setup failed: {other}"),
                    },
                })?;
        return Ok((conn, screen));
    }
    Err(DriverError::Disconnected {
        device,
        reason: format!(
            "no X server answers there (is it running, and is DISPLAY or display= right?){}",
            failure.map(|e| format!(": {e}")).unwrap_or_default()
        ),
    })
}

/// The server's abstract socket first (Linux X servers listen on both; it
/// stays reachable from a service with `PrivateTmp=yes`, which hides
/// `/tmp/.X11-unix`), then the socket file.
fn connect_unix(path: &str) -> std::io::Result<UnixStream> {
    use std::os::linux::net::SocketAddrExt;
    let abstract_addr = std::os::unix::net::SocketAddr::from_abstract_name(path.as_bytes())?;
    UnixStream::connect_addr(&abstract_addr).or_else(|_| UnixStream::connect(path))
}

fn connect_tcp(
    host: &str,
    port: u16,
    deadline: Instant,
) -> std::io::Result<(DefaultStream, (xauth::Family, Vec<u8>))> {
    let mut last = std::io::Error::other("host has no address");
    for addr in (host, port).to_socket_addrs()? {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Err(std::io::ErrorKind::TimedOut.into());
        }
        match TcpStream::connect_timeout(&addr, left) {
            Ok(s) => return DefaultStream::from_tcp_stream(s),
            Err(e) => last = e,
        }
    }
    Err(last)
}

fn reply_error(device: &str, e: ReplyError) -> DriverError {
    match e {
        ReplyError::ConnectionError(e) => connection_error(device, e, "request", OPEN_TIMEOUT),
        ReplyError::X11Error(e) => DriverError::Protocol {
            device: device.to_string(),
            reason: format!(
                "X error {:?} (request {}.{})",
                e.error_kind, e.major_opcode, e.minor_opcode
            ),
        },
    }
}

fn connection_error(
    device: &str,
    e: ConnectionError,
    operation: &'static str,
    after: Duration,
) -> DriverError {
    match e {
        ConnectionError::IoError(io) if io.kind() == std::io::ErrorKind::TimedOut => {
            DriverError::Timeout {
                device: device.to_string(),
                operation,
                after,
            }
        }
        ConnectionError::UnsupportedExtension => DriverError::Unsupported {
            device: device.to_string(),
            what: "an X extension lamina needs (Present, RandR)".into(),
        },
        other => DriverError::Disconnected {
            device: device.to_string(),
            reason: other.to_string(),
        },
    }
}

/// How many rows of `stride` bytes fit in one `PutImage` request.
fn rows_per_request(max_request_bytes: usize, stride: usize) -> usize {
    (max_request_bytes.saturating_sub(PUT_IMAGE_HEADER) / stride).max(1)
}

/// One of the two pixmaps the window is presented from.
#[derive(Debug)]
struct Buffer {
    pixmap: xproto::Pixmap,
    /// The serial of the present still using it (until its `IdleNotify`).
    busy: Option<u32>,
}

/// A fullscreen window on one X11 output; see the [module docs](self).
pub struct X11Projector {
    conn: Conn,
    info: DeviceInfo,
    device: String,
    window: xproto::Window,
    crtc: randr::Crtc,
    size: (u16, u16),
    gc: xproto::Gcontext,
    buffers: [Buffer; 2],
    next: usize,
    serial: u32,
    last_msc: Option<u64>,
    shows: u64,
    image: Vec<u8>,
    msb_first: bool,
    /// The CRTC's ramp before we set identity, restored on drop.
    saved_gamma: Option<[Vec<u16>; 3]>,
    /// Why the connection can no longer be used, once it cannot.
    broken: Option<String>,
    /// The timeout of the operation under way (for errors).
    timeout: Duration,
}

impl std::fmt::Debug for X11Projector {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("X11Projector")
            .field("device", &self.device)
            .field("size", &self.size)
            .field("shows", &self.shows)
            .field("broken", &self.broken)
            .finish_non_exhaustive()
    }
}

/// What `open` checks of the setup: a 24-bit TrueColor root visual with
/// 8 bits per channel and a 32-bit pixmap format.
fn check_visual(conn: &Conn, screen: usize, device: &str) -> Result<bool> {
    let setup = conn.setup();
    let root = &setup.roots[screen];
    let unsupported = |what: String| DriverError::Unsupported {
        device: device.to_string(),
        what,
    };
    if root.root_depth != 24 {
        return Err(unsupported(format!(
            "a root depth of {} (a 24-bit screen is needed: `DefaultDepth 24` in xorg.conf)",
            root.root_depth
        )));
    }
    let visual = root
        .allowed_depths
        .iter()
        .flat_map(|d| d.visuals.iter())
        .find(|v| v.visual_id == root.root_visual);
    match visual {
        Some(v)
            if v.class == VisualClass::TRUE_COLOR
                && (v.red_mask, v.green_mask, v.blue_mask) == (0xff0000, 0xff00, 0xff) => {}
        _ => {
            return Err(unsupported(
                "a root visual other than 24-bit TrueColor 8:8:8".into(),
            ));
        }
    }
    match setup.pixmap_formats.iter().find(|f| f.depth == 24) {
        Some(f) if f.bits_per_pixel == 32 => {}
        _ => {
            return Err(unsupported(
                "a 24-bit pixmap format other than 32 bits per pixel".into(),
            ));
        }
    }
    Ok(setup.image_byte_order == ImageOrder::MSB_FIRST)
}

impl X11Projector {
    /// Opens `output` (or the only active output) of `display`.
    pub fn open(display: &str, output: Option<&str>, selector: &Selector) -> Result<Self> {
        let deadline = Instant::now() + OPEN_TIMEOUT;
        let device = display_device(display);
        let (conn, screen) = connect(display, deadline)?;
        let rq = |e: ReplyError| reply_error(&device, e);
        let cx = |e: ConnectionError| connection_error(&device, e, "open", OPEN_TIMEOUT);
        let msb_first = check_visual(&conn, screen, &device)?;
        let root = conn.setup().roots[screen].root;
        let present_version = present::query_version(&conn, 1, 2)
            .map_err(cx)?
            .reply()
            .map_err(rq)?;
        tracing::debug!(
            major = present_version.major_version,
            minor = present_version.minor_version,
            "X Present"
        );

        // A compositing manager redirects even override-redirect windows
        // into an offscreen pixmap: Present would then complete when the
        // pixmap is updated, before the compositor puts it on screen.
        let cm = format!("_NET_WM_CM_S{screen}");
        let cm_atom = conn
            .intern_atom(false, cm.as_bytes())
            .map_err(cx)?
            .reply()
            .map_err(rq)?
            .atom;
        let owner = conn
            .get_selection_owner(cm_atom)
            .map_err(cx)?
            .reply()
            .map_err(rq)?
            .owner;
        let x_display = display;
        if owner != x11rb::NONE {
            tracing::warn!(
                "a compositing manager runs on {x_display}: shown-at times may precede the \
                 pattern on screen; stop it or have it unredirect fullscreen windows"
            );
        }

        let outputs = outputs::query(&conn, root).map_err(rq)?;
        let chosen = choose_output(&outputs, output, selector, &device)?;
        let crtc = chosen
            .crtc
            .clone()
            .expect("choose_output returns active outputs");
        outputs::check_transform(&conn, &crtc, &chosen.name, &device)?;
        let saved_gamma = outputs::set_identity_gamma(&conn, crtc.id, &chosen.name, &device)?;

        let size = (crtc.width, crtc.height);
        let window = new_id(&conn, &device)?;
        let cursor = invisible_cursor(&conn, root, &device)?;
        conn.create_window(
            24,
            window,
            root,
            crtc.x,
            crtc.y,
            size.0,
            size.1,
            0,
            WindowClass::INPUT_OUTPUT,
            0,
            &CreateWindowAux::new()
                .background_pixel(0)
                .border_pixel(0)
                .override_redirect(1)
                .cursor(cursor)
                .event_mask(EventMask::STRUCTURE_NOTIFY),
        )
        .map_err(cx)?;
        let name = format!("lamina projector ({})", chosen.name);
        conn.change_property8(
            xproto::PropMode::REPLACE,
            window,
            xproto::AtomEnum::WM_NAME,
            xproto::AtomEnum::STRING,
            name.as_bytes(),
        )
        .map_err(cx)?;
        let event_id = new_id(&conn, &device)?;
        present::select_input(
            &conn,
            event_id,
            window,
            present::EventMask::COMPLETE_NOTIFY | present::EventMask::IDLE_NOTIFY,
        )
        .map_err(cx)?;
        conn.map_window(window).map_err(cx)?;
        conn.configure_window(
            window,
            &ConfigureWindowAux::new().stack_mode(StackMode::ABOVE),
        )
        .map_err(cx)?;
        let gc = new_id(&conn, &device)?;
        conn.create_gc(gc, window, &CreateGCAux::new().graphics_exposures(0))
            .map_err(cx)?;
        let mut pixmaps = [0; 2];
        for p in &mut pixmaps {
            *p = new_id(&conn, &device)?;
            conn.create_pixmap(24, *p, window, size.0, size.1)
                .map_err(cx)?;
        }
        conn.prefetch_maximum_request_bytes();
        // One round trip: every request above is processed (and any error
        // reported) before we say the projector is open.
        conn.get_input_focus().map_err(cx)?.reply().map_err(rq)?;
        while let Some(ev) = conn.poll_for_event().map_err(cx)? {
            if let Event::Error(e) = ev {
                return Err(DriverError::Protocol {
                    device,
                    reason: format!("X error {:?} while creating the window", e.error_kind),
                });
            }
        }

        tracing::info!(
            x_display,
            output = %chosen.name,
            width = size.0,
            height = size.1,
            "x11 projector open"
        );

        let info = output_info(display, chosen);
        let mut p = Self {
            conn,
            info,
            device: format!("{device} output {}", chosen.name),
            window,
            crtc: crtc.id,
            size,
            gc,
            buffers: pixmaps.map(|pixmap| Buffer { pixmap, busy: None }),
            next: 0,
            serial: 0,
            last_msc: None,
            shows: 0,
            image: Vec::new(),
            msb_first,
            saved_gamma,
            broken: None,
            timeout: BLANK_TIMEOUT,
        };
        p.present(&Pattern::Black, Instant::now() + BLANK_TIMEOUT)?;
        Ok(p)
    }

    fn timeout_error(&self, operation: &'static str) -> DriverError {
        DriverError::Timeout {
            device: self.device.clone(),
            operation,
            after: self.timeout,
        }
    }

    /// Maps a connection failure and retires the connection: after a
    /// stalled or failed request its state is unknown.
    fn fail(&mut self, e: ConnectionError, operation: &'static str) -> DriverError {
        self.broken = Some(format!("the X connection failed during {operation}: {e}"));
        connection_error(&self.device, e, operation, self.timeout)
    }

    /// The next event, or `None` once `deadline` passes.
    fn next_event(&mut self, deadline: Instant) -> Result<Option<Event>> {
        loop {
            // Events already read (while waiting for a reply, say) sit in
            // x11rb's queue, so ask it before waiting on the socket.
            match self.conn.poll_for_event() {
                Ok(Some(ev)) => return Ok(Some(ev)),
                Ok(None) => {}
                Err(e) => return Err(self.fail(e, "reading events")),
            }
            let ready = wait_ready(self.conn.stream().as_fd(), PollFlags::IN, deadline);
            match ready {
                Ok(true) => {}
                Ok(false) => return Ok(None),
                Err(e) => return Err(self.fail(e.into(), "waiting for events")),
            }
        }
    }

    /// Folds `ev` into the buffer bookkeeping; returns it if it completes a
    /// present or notify of ours.
    fn note(&mut self, ev: Event) -> Result<Option<CompleteNotifyEvent>> {
        match ev {
            Event::PresentIdleNotify(idle) if idle.window == self.window => {
                for b in &mut self.buffers {
                    if b.pixmap == idle.pixmap && b.busy == Some(idle.serial) {
                        b.busy = None;
                    }
                }
                Ok(None)
            }
            Event::PresentCompleteNotify(c) if c.window == self.window => Ok(Some(c)),
            Event::Error(e) => Err(DriverError::Protocol {
                device: self.device.clone(),
                reason: format!(
                    "X error {:?} (request {}.{}, sequence {})",
                    e.error_kind, e.major_opcode, e.minor_opcode, e.sequence
                ),
            }),
            _ => Ok(None),
        }
    }

    /// Waits for the `CompleteNotify` of `kind` with `serial`.
    fn wait_complete(
        &mut self,
        kind: CompleteKind,
        serial: u32,
        deadline: Instant,
    ) -> Result<CompleteNotifyEvent> {
        loop {
            let Some(ev) = self.next_event(deadline)? else {
                return Err(self.timeout_error("show (waiting for Present CompleteNotify)"));
            };
            if let Some(c) = self.note(ev)? {
                // Late completions of a present that timed out are skipped.
                if c.kind == kind && c.serial == serial {
                    return Ok(c);
                }
            }
        }
    }

    /// Renders `pattern`, presents it at the vblank after the previous
    /// pattern's and waits until it is entirely on screen; returns that
    /// time in ns on `CLOCK_MONOTONIC`.
    fn present(&mut self, pattern: &Pattern, deadline: Instant) -> Result<u64> {
        if let Some(why) = &self.broken {
            return Err(DriverError::Disconnected {
                device: self.device.clone(),
                reason: format!("{why}; reopen the projector"),
            });
        }
        self.conn.stream().set_deadline(deadline);
        let slot = self.next;
        while self.buffers[slot].busy.is_some() {
            let Some(ev) = self.next_event(deadline)? else {
                return Err(self.timeout_error("show (waiting for a free buffer)"));
            };
            self.note(ev)?;
        }

        let (w, h) = self.size;
        let stride = usize::from(w) * render::BYTES_PER_PIXEL;
        self.image.resize(stride * usize::from(h), 0);
        render::render_xrgb8888(pattern, u32::from(w), u32::from(h), stride, &mut self.image);
        if self.msb_first {
            for px in self.image.chunks_exact_mut(4) {
                px.reverse();
            }
        }
        let pixmap = self.buffers[slot].pixmap;
        let serial = self.serial.wrapping_add(1);
        self.serial = serial;
        if let Err(e) = self.send_frame(pixmap, stride, serial) {
            return Err(self.fail(e, "show (sending the pattern)"));
        }
        self.buffers[slot].busy = Some(serial);
        self.next = 1 - slot;

        let done = self.wait_complete(CompleteKind::PIXMAP, serial, deadline)?;
        let (ust, msc) = match done.mode {
            CompleteMode::FLIP => (done.ust, done.msc),
            CompleteMode::COPY | CompleteMode::SUBOPTIMAL_COPY => {
                // The copy may have hit mid-scanout: wait for the first
                // frame that is all new pattern.
                let notify = self.serial.wrapping_add(1);
                self.serial = notify;
                let sent = present::notify_msc(&self.conn, self.window, notify, done.msc + 1, 0, 0)
                    .and_then(|_| self.conn.flush());
                if let Err(e) = sent {
                    return Err(self.fail(e, "show (asking for the next vblank)"));
                }
                let n = self.wait_complete(CompleteKind::NOTIFY_MSC, notify, deadline)?;
                (n.ust, n.msc)
            }
            other => {
                return Err(DriverError::Protocol {
                    device: self.device.clone(),
                    reason: format!("the X server skipped the present (mode {other:?})"),
                });
            }
        };
        self.last_msc = Some(msc);
        Ok(ust * 1000)
    }

    /// Uploads the rendered image into `pixmap` and presents it; all
    /// requests are unchecked (errors arrive as events) and flushed.
    fn send_frame(
        &self,
        pixmap: xproto::Pixmap,
        stride: usize,
        serial: u32,
    ) -> std::result::Result<(), ConnectionError> {
        let w = self.size.0;
        let rows = rows_per_request(self.conn.maximum_request_bytes(), stride);
        for (i, chunk) in self.image.chunks(rows * stride).enumerate() {
            let y = (i * rows) as i16;
            let n = (chunk.len() / stride) as u16;
            self.conn.put_image(
                ImageFormat::Z_PIXMAP,
                pixmap,
                self.gc,
                w,
                n,
                0,
                y,
                0,
                24,
                chunk,
            )?;
        }
        // Scans run for hours without input: keep the screen saver and
        // DPMS from blanking the projector.
        self.conn.force_screen_saver(xproto::ScreenSaver::RESET)?;
        let target_msc = self.last_msc.map_or(0, |m| m + 1);
        present::pixmap(
            &self.conn,
            self.window,
            pixmap,
            serial,
            x11rb::NONE,
            x11rb::NONE,
            0,
            0,
            self.crtc,
            x11rb::NONE,
            x11rb::NONE,
            present::Option::NONE.into(),
            target_msc,
            0,
            0,
            &[],
        )?;
        self.conn.flush()
    }
}

/// A fresh X resource id.
fn new_id(conn: &Conn, device: &str) -> Result<u32> {
    conn.generate_id().map_err(|e| match e {
        ReplyOrIdError::ConnectionError(e) => connection_error(device, e, "open", OPEN_TIMEOUT),
        other => DriverError::Protocol {
            device: device.to_string(),
            reason: format!("allocating an X resource id: {other}"),
        },
    })
}

/// A 1×1 cursor with an empty mask, so no pointer is ever drawn on the
/// pattern.
fn invisible_cursor(conn: &Conn, root: xproto::Window, device: &str) -> Result<xproto::Cursor> {
    let pixmap = new_id(conn, device)?;
    let gc = new_id(conn, device)?;
    let cursor = new_id(conn, device)?;
    let sent = (|| {
        conn.create_pixmap(1, pixmap, root, 1, 1)?;
        conn.create_gc(gc, pixmap, &CreateGCAux::new().foreground(0))?;
        conn.poly_fill_rectangle(
            pixmap,
            gc,
            &[Rectangle {
                x: 0,
                y: 0,
                width: 1,
                height: 1,
            }],
        )?;
        conn.create_cursor(cursor, pixmap, pixmap, 0, 0, 0, 0, 0, 0, 0, 0)?;
        conn.free_gc(gc)?;
        conn.free_pixmap(pixmap)
    })();
    sent.map_err(|e| connection_error(device, e, "open", OPEN_TIMEOUT))?;
    Ok(cursor)
}

impl Projector for X11Projector {
    fn info(&self) -> DeviceInfo {
        self.info.clone()
    }

    fn resolution(&self) -> (u32, u32) {
        (u32::from(self.size.0), u32::from(self.size.1))
    }

    /// Presents `pattern` and returns once it is entirely on the output;
    /// `index` counts the patterns shown since open (from 0).
    fn show(&mut self, pattern: &Pattern, timeout: Duration) -> Result<Shown> {
        self.timeout = timeout;
        let at_ns = self.present(pattern, Instant::now() + timeout)?;
        let index = self.shows;
        self.shows += 1;
        Ok(Shown { index, at_ns })
    }

    /// Presents black (not counted in `Shown::index`).
    fn blank(&mut self) -> Result<()> {
        self.timeout = BLANK_TIMEOUT;
        self.present(&Pattern::Black, Instant::now() + BLANK_TIMEOUT)
            .map(|_| ())
    }
}

impl Drop for X11Projector {
    /// Restores the CRTC's gamma ramp and closes the window (bounded by
    /// [`BLANK_TIMEOUT`]; failures are only logged).
    fn drop(&mut self) {
        if self.broken.is_some() {
            return;
        }
        self.conn
            .stream()
            .set_deadline(Instant::now() + BLANK_TIMEOUT);
        let restored = (|| {
            if let Some([r, g, b]) = &self.saved_gamma {
                randr::set_crtc_gamma(&self.conn, self.crtc, r, g, b)?;
            }
            for b in &self.buffers {
                self.conn.free_pixmap(b.pixmap)?;
            }
            self.conn.destroy_window(self.window)?;
            self.conn.flush()
        })();
        if let Err(e) = restored {
            tracing::warn!(device = %self.device, "closing the projector window: {e}");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn put_image_requests_fit_the_server_limit() {
        // 1024×768 without BIG-REQUESTS (262 140 bytes per request).
        let stride = 1024 * 4;
        let rows = rows_per_request(262_140, stride);
        assert_eq!(rows, 63);
        assert!(PUT_IMAGE_HEADER + rows * stride <= 262_140);
        assert!(PUT_IMAGE_HEADER + (rows + 1) * stride > 262_140);
        // With BIG-REQUESTS a whole 1024×768 frame is one request.
        assert!(rows_per_request(16 << 20, stride) >= 768);
        // A row longer than the limit still goes, one per request (the
        // server then says what it thinks).
        assert_eq!(rows_per_request(100, stride), 1);
    }

    #[test]
    fn selectors_name_display_and_output() {
        let f = X11Factory::with_default_display(Some(":7".into()));
        let t = |s: &str| f.target(&s.parse().unwrap());
        assert_eq!(t("x11").unwrap(), (":7".into(), None));
        assert_eq!(
            t("x11:display=:1,output=DVI-I-1").unwrap(),
            (":1".into(), Some("DVI-I-1".into()))
        );
        assert_eq!(
            t("x11:id=:2/HDMI-1").unwrap(),
            (":2".into(), Some("HDMI-1".into()))
        );
        assert_eq!(
            t("x11:id=HDMI-1").unwrap_err().code(),
            "device_bad_selector"
        );
        let none = X11Factory::with_default_display(None);
        let e = none.target(&"x11".parse().unwrap()).unwrap_err();
        assert_eq!(e.code(), "device_bad_selector");
        assert!(e.to_string().contains("DISPLAY"), "{e}");
        assert_eq!(
            X11Factory::with_default_display(Some(String::new())).default_display,
            None
        );
    }
}
