//! [`GrblStage`]: the [`Stage`] that speaks GRBL 1.1 through any
//! [`Transport`].
//!
//! Every line GRBL sends is taken in by one function (`Link::note`), which
//! keeps the protocol's state: the lines in flight (character counting),
//! their answers, the last status report, and the two things that make a
//! position untrusted — an unasked welcome line (the controller reset) and
//! an `ALARM:N`. Each public call first takes in what arrived since the
//! last one, so a reset between two moves is seen before the next move is
//! sent.
//!
//! Waits end on their first timed-out read: a read with a timeout of the
//! time left returns "timed out" only once that time has passed, so no
//! wait needs a clock of its own, and a [`ScriptedPort`](crate::ScriptedPort)
//! plays the passing of time by having nothing to read.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use lamina_driver_serial::{Transport, to_driver_error};
use lamina_drivers::{
    DeviceInfo, DriverError, Position, Result, Stage, StageLimits, StageState, StageStatus,
};

use crate::codes::Alarm;
use crate::error::{GrblError, RefusedBy, Untrusted};
use crate::frame::{Frame, Origin, reachable_machine_box};
use crate::motion::LinearMove;
use crate::protocol::{
    Axes, CYCLE_START, FEED_HOLD, Firmware, JOG_CANCEL, MAX_LINE_LEN, MSG_RESET_TO_CONTINUE,
    MachineState, Message, RX_BUDGET, SOFT_RESET, STATUS_QUERY, StatusReport, Welcome, escape,
    is_realtime, jog_line,
};
use crate::settings::{MachineConfig, Settings};

/// How long `open` waits for the welcome line before it sends a soft reset
/// and waits as long again (an Arduino Uno spends ~1.5 s in its boot loader
/// after the port opens; a native-USB board does not reset at all).
pub const DEFAULT_BOOT_TIMEOUT: Duration = Duration::from_millis(2500);
/// The status poll interval while waiting for motion: 5 Hz, the most
/// gnea/grbl's interface notes recommend. Configurable only slower.
pub const POLL_INTERVAL: Duration = Duration::from_millis(200);
/// How long an ordinary line (`$$`, `$X`, a single jog) may take to be
/// answered.
pub const COMMAND_TIMEOUT: Duration = Duration::from_secs(2);
/// How long the welcome line may take after a soft reset (GRBL pauses
/// 500 ms after printing an alarm).
pub const RESET_TIMEOUT: Duration = Duration::from_secs(3);
/// Status polls in a row without a report before lamina gives up on a
/// controller that has gone quiet (one second at 5 Hz).
pub const UNANSWERED_POLLS: u32 = 5;
/// Added to 1.5 × the planned duration of a move to get its timeout.
pub const MOVE_MARGIN: Duration = Duration::from_secs(2);
/// Added to 1.5 × the longest possible homing cycle to get its timeout.
pub const HOMING_MARGIN: Duration = Duration::from_secs(5);
/// After an alarm during homing, how long `home` still waits for the
/// answer to `$H` (and GRBL's own reset) before it reports.
const ALARM_GRACE: Duration = Duration::from_secs(2);
/// How long one read waits while taking in what has already arrived.
const DRAIN_WAIT: Duration = Duration::from_millis(1);
/// GRBL rounds positions to 0.001 mm: half of that on top of one step.
const REPORT_ROUNDING_MM: f64 = 0.0005;

/// How a [`GrblStage`] maps, moves and waits (the selector's keys).
#[derive(Clone, Debug, PartialEq)]
pub struct GrblOptions {
    /// Where painting (0, 0) is (`origin=`).
    pub origin: Origin,
    /// Jog feed rate, mm/min (`feed=`); default the faster of `$110` and
    /// `$111` (GRBL's planner keeps each axis within its own rate).
    pub feed_mm_min: Option<f64>,
    /// See [`DEFAULT_BOOT_TIMEOUT`] (`boot_ms=`).
    pub boot_timeout: Duration,
    /// Status poll interval while moving, at least [`POLL_INTERVAL`]
    /// (`poll_ms=`).
    pub poll_interval: Duration,
}

impl Default for GrblOptions {
    fn default() -> Self {
        Self {
            origin: Origin::TravelMinimum,
            feed_mm_min: None,
            boot_timeout: DEFAULT_BOOT_TIMEOUT,
            poll_interval: POLL_INTERVAL,
        }
    }
}

/// When a wait ends, and how long it was allowed (for the error).
#[derive(Clone, Copy, Debug)]
struct Deadline {
    at: Instant,
    budget: Duration,
}

impl Deadline {
    fn after(budget: Duration) -> Self {
        Self {
            at: Instant::now() + budget,
            budget,
        }
    }

    fn passed(&self) -> bool {
        Instant::now() >= self.at
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Answer {
    Ok,
    Error(u8),
    /// The controller reset before answering: GRBL empties its buffers.
    Lost,
}

#[derive(Debug)]
struct InFlight {
    id: u64,
    bytes: usize,
}

#[derive(Clone, Debug)]
enum Event {
    Reset(String),
    Alarm(Alarm),
}

/// The protocol's state over one transport.
#[derive(Debug)]
struct Link<T> {
    transport: T,
    device: String,
    firmware: Firmware,
    next_id: u64,
    in_flight: VecDeque<InFlight>,
    answers: VecDeque<(u64, Answer)>,
    /// Resets and alarms since the current operation began.
    events: Vec<Event>,
    /// Why the position is not trusted (`None`: homed and trusted).
    untrusted: Option<Untrusted>,
    /// A welcome line is expected (after lamina's soft reset, or GRBL's own
    /// after a failed homing cycle), not a sign of a silent reset.
    expect_welcome: bool,
    last_welcome: String,
    /// `$H` is running (an alarm now is followed by GRBL's own reset).
    homing: bool,
    /// A critical alarm: GRBL ignores everything but a soft reset.
    critical: bool,
    alarm: Option<Alarm>,
    last_report: Option<StatusReport>,
    last_wco: Option<Axes>,
    last_mpos: Option<Axes>,
    last_poll: Option<Instant>,
    collecting: Option<Settings>,
}

impl<T: Transport> Link<T> {
    fn new(transport: T, device: String) -> Self {
        Self {
            transport,
            device,
            firmware: Firmware::Grbl,
            next_id: 0,
            in_flight: VecDeque::new(),
            answers: VecDeque::new(),
            events: Vec::new(),
            untrusted: Some(Untrusted::NeverHomed),
            expect_welcome: true,
            last_welcome: String::new(),
            homing: false,
            critical: false,
            alarm: None,
            last_report: None,
            last_wco: None,
            last_mpos: None,
            last_poll: None,
            collecting: None,
        }
    }

    fn io_error(&self, operation: &'static str, after: Duration, e: std::io::Error) -> DriverError {
        to_driver_error(&self.device, operation, after, e)
    }

    /// Reads and takes in one line, waiting at most `timeout`; `None` once
    /// the timeout has passed with no line.
    fn read(&mut self, timeout: Duration, operation: &'static str) -> Result<Option<Message>> {
        match self.transport.read_line(timeout) {
            Ok(raw) => {
                let message = Message::parse(&raw);
                self.note(&message);
                Ok(Some(message))
            }
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => Ok(None),
            Err(e) => Err(self.io_error(operation, timeout, e)),
        }
    }

    fn read_until(
        &mut self,
        deadline: Instant,
        operation: &'static str,
    ) -> Result<Option<Message>> {
        let left = deadline.saturating_duration_since(Instant::now());
        self.read(left, operation)
    }

    /// Takes in everything that has already arrived.
    fn drain(&mut self, operation: &'static str) -> Result<()> {
        while self.read(DRAIN_WAIT, operation)?.is_some() {}
        Ok(())
    }

    /// The one place received lines change the state.
    fn note(&mut self, message: &Message) {
        match message {
            Message::Ok | Message::Error(_) => {
                // An answer with nothing in flight is late (a line answered
                // after lamina gave up on it): ignored.
                if let Some(sent) = self.in_flight.pop_front() {
                    let answer = match message {
                        Message::Error(code) => Answer::Error(*code),
                        _ => Answer::Ok,
                    };
                    self.answers.push_back((sent.id, answer));
                }
            }
            Message::Alarm(number) => {
                let alarm = Alarm::new(*number, self.firmware);
                self.alarm = Some(alarm);
                self.untrusted = Some(Untrusted::Alarm(alarm));
                self.critical |= alarm.is_critical();
                if self.homing {
                    // A failed homing cycle resets GRBL: its welcome follows.
                    self.expect_welcome = true;
                }
                self.events.push(Event::Alarm(alarm));
            }
            Message::Feedback(text) if text == MSG_RESET_TO_CONTINUE => self.critical = true,
            Message::Welcome(welcome) => {
                self.firmware = welcome.firmware;
                self.last_welcome = welcome.line.trim().to_string();
                self.critical = false;
                // GRBL empties its receive buffer on reset.
                for sent in self.in_flight.drain(..) {
                    self.answers.push_back((sent.id, Answer::Lost));
                }
                if self.expect_welcome {
                    self.expect_welcome = false;
                } else {
                    self.untrusted = Some(Untrusted::Reset {
                        welcome: self.last_welcome.clone(),
                    });
                    self.events.push(Event::Reset(self.last_welcome.clone()));
                }
            }
            Message::Status(report) => {
                if let Some(wco) = report.wco {
                    self.last_wco = Some(wco);
                }
                if let Some(m) = report.machine_position(self.last_wco) {
                    self.last_mpos = Some(m);
                }
                if report.state == MachineState::Alarm && self.untrusted.is_none() {
                    self.untrusted = Some(Untrusted::Alarm(
                        self.alarm.unwrap_or(Alarm::new(0, self.firmware)),
                    ));
                }
                self.last_report = Some(report.clone());
            }
            Message::Setting(number, Some(value)) => {
                if let Some(s) = &mut self.collecting {
                    s.set(*number, *value);
                }
            }
            _ => {}
        }
    }

    fn in_flight_bytes(&self) -> usize {
        self.in_flight.iter().map(|s| s.bytes).sum()
    }

    /// Whether `line` and its `\n` fit in GRBL's buffer with what is in
    /// flight (a line is always sent when nothing is).
    fn has_room(&self, line: &str) -> bool {
        self.in_flight.is_empty() || self.in_flight_bytes() + line.len() < RX_BUDGET
    }

    /// Writes `line` (checked by the caller) and counts it in flight.
    fn write_counted(&mut self, line: &str, operation: &'static str) -> Result<u64> {
        self.transport
            .write_line(line)
            .map_err(|e| self.io_error(operation, COMMAND_TIMEOUT, e))?;
        let id = self.next_id;
        self.next_id += 1;
        self.in_flight.push_back(InFlight {
            id,
            bytes: line.len() + 1,
        });
        Ok(id)
    }

    fn write_realtime(&mut self, byte: u8, operation: &'static str) -> Result<()> {
        self.transport
            .write_bytes(&[byte])
            .map_err(|e| self.io_error(operation, COMMAND_TIMEOUT, e))
    }

    fn take_answer(&mut self, id: u64) -> Option<Answer> {
        let at = self.answers.iter().position(|(i, _)| *i == id)?;
        self.answers.remove(at).map(|(_, a)| a)
    }
}

/// A GRBL-driven XY stage behind a [`Transport`].
///
/// Open it with [`connect`](Self::connect) (the factory does, on a
/// [`SerialTransport`](lamina_driver_serial::SerialTransport)); it is
/// untrusted until [`home`](Stage::home) succeeds.
#[derive(Debug)]
pub struct GrblStage<T: Transport> {
    link: Link<T>,
    info: DeviceInfo,
    options: GrblOptions,
    welcome: Welcome,
    settings: Settings,
    config: MachineConfig,
    frame: Frame,
}

impl<T: Transport> GrblStage<T> {
    /// Waits for the controller's welcome line (sending a soft reset if
    /// none comes within the boot timeout), reads its settings (`$$`) and
    /// its status. The stage is then open but not homed.
    pub fn connect(transport: T, mut info: DeviceInfo, options: GrblOptions) -> Result<Self> {
        let mut link = Link::new(transport, info.id.clone());
        let welcome = match wait_welcome(&mut link, options.boot_timeout)? {
            Some(w) => w,
            None => {
                link.expect_welcome = true;
                link.write_realtime(SOFT_RESET, "welcome")?;
                wait_welcome(&mut link, options.boot_timeout)?.ok_or_else(|| {
                    DriverError::Timeout {
                        device: info.id.clone(),
                        operation: "waiting for GRBL's welcome line (at 115200 baud), also after a soft reset",
                        after: options.boot_timeout * 2,
                    }
                })?
            }
        };
        if !welcome.is_supported() {
            return Err(DriverError::Unsupported {
                device: info.id.clone(),
                what: format!(
                    "`{}`: lamina speaks Grbl 1.1, grblHAL and FluidNC",
                    welcome.line.trim()
                ),
            });
        }
        info.model = Some(format!("{} {}", welcome.firmware, welcome.version));
        let settings = read_settings(&mut link)?;
        let config = MachineConfig::from_settings(&settings)
            .map_err(|p| GrblError::Settings { reason: p.0 }.on(&info.id))?;
        let frame = Frame::new(options.origin, &config);
        let mut stage = Self {
            link,
            info,
            options,
            welcome,
            settings,
            config,
            frame,
        };
        stage.query_status("status")?;
        stage.link.untrusted = Some(Untrusted::NeverHomed);
        Ok(stage)
    }

    /// The welcome line the controller printed when the port opened.
    pub fn welcome(&self) -> &Welcome {
        &self.welcome
    }

    /// The `$$` settings read at open.
    pub fn settings(&self) -> &Settings {
        &self.settings
    }

    /// The machine configuration from them.
    pub fn config(&self) -> &MachineConfig {
        &self.config
    }

    /// The painting frame.
    pub fn frame(&self) -> &Frame {
        &self.frame
    }

    /// The last status report received.
    pub fn last_report(&self) -> Option<&StatusReport> {
        self.link.last_report.as_ref()
    }

    /// Why the position is not trusted, `None` once homed.
    pub fn untrusted(&self) -> Option<&Untrusted> {
        self.link.untrusted.as_ref()
    }

    /// The transport (tests look at what was written).
    pub fn transport(&self) -> &T {
        &self.link.transport
    }

    /// The jog feed rate, mm/min.
    pub fn feed_mm_min(&self) -> f64 {
        self.options
            .feed_mm_min
            .unwrap_or(self.config.max_rate_mm_min[0].max(self.config.max_rate_mm_min[1]))
    }

    fn device(&self) -> &str {
        &self.link.device
    }

    /// Takes in what arrived since the last call and starts a new
    /// operation's event window.
    fn begin(&mut self, operation: &'static str) -> Result<()> {
        self.link.drain(operation)?;
        self.link.events.clear();
        Ok(())
    }

    /// The first reset or alarm of this operation as its error.
    fn check_events(&self, during: &'static str) -> Result<()> {
        match self.link.events.first() {
            None => Ok(()),
            Some(Event::Reset(welcome)) => Err(GrblError::Reset {
                during,
                welcome: welcome.clone(),
            }
            .on(self.device())),
            Some(Event::Alarm(alarm)) => Err(GrblError::Alarm {
                alarm: *alarm,
                during,
            }
            .on(self.device())),
        }
    }

    fn lost(&self, during: &'static str) -> DriverError {
        GrblError::Reset {
            during,
            welcome: self.link.last_welcome.clone(),
        }
        .on(self.device())
    }

    /// The error for `error:code` in answer to `line`.
    fn refused(&self, line: &str, code: u8) -> DriverError {
        let line = line.to_string();
        match code {
            5 => GrblError::HomingDisabled,
            8 | 9 => GrblError::Locked { line, code },
            _ => GrblError::Rejected { line, code },
        }
        .on(self.device())
    }

    fn check_line(&self, line: &str) -> Result<()> {
        if line.len() > MAX_LINE_LEN {
            return Err(GrblError::LineTooLong {
                line: line.to_string(),
            }
            .on(self.device()));
        }
        if line.bytes().any(|b| is_realtime(b) || b.is_ascii_control()) {
            return Err(DriverError::InvalidSetting {
                device: self.device().to_string(),
                reason: format!(
                    "`{}` contains a control or real-time character",
                    escape(line.as_bytes())
                ),
            });
        }
        Ok(())
    }

    /// Streams `lines` by character counting (as many in flight as fit in
    /// GRBL's receive buffer) and waits for all their answers. After the
    /// first `error:N` no more lines are sent; the ones in flight are
    /// still awaited. Returns the first refused line and its code.
    fn stream(
        &mut self,
        lines: &[String],
        deadline: Deadline,
        during: &'static str,
    ) -> Result<Option<(usize, u8)>> {
        for line in lines {
            self.check_line(line)?;
        }
        let mut sent: VecDeque<(usize, u64)> = VecDeque::new();
        let mut next = 0;
        let mut refused = None;
        loop {
            while let Some(&(index, id)) = sent.front() {
                match self.link.take_answer(id) {
                    None => break,
                    Some(Answer::Ok) => {}
                    Some(Answer::Error(code)) => {
                        refused.get_or_insert((index, code));
                    }
                    Some(Answer::Lost) => {
                        self.check_events(during)?;
                        return Err(self.lost(during));
                    }
                }
                sent.pop_front();
            }
            self.check_events(during)?;
            let sending = next < lines.len() && refused.is_none();
            if !sending && sent.is_empty() {
                return Ok(refused);
            }
            if sending && self.link.has_room(&lines[next]) {
                let id = self.link.write_counted(&lines[next], during)?;
                sent.push_back((next, id));
                next += 1;
                continue;
            }
            if self.link.read_until(deadline.at, during)?.is_none() {
                return Err(self.timeout(during, deadline));
            }
        }
    }

    fn timeout(&self, operation: &'static str, deadline: Deadline) -> DriverError {
        DriverError::Timeout {
            device: self.device().to_string(),
            operation,
            after: deadline.budget,
        }
    }

    /// Sends one line and waits for its `ok` (bounded by
    /// [`COMMAND_TIMEOUT`]): for settings and other `$` commands. Lines
    /// over [`MAX_LINE_LEN`] are refused before sending.
    pub fn send_command(&mut self, line: &str) -> Result<()> {
        self.begin("command")?;
        let deadline = Deadline::after(COMMAND_TIMEOUT);
        match self.stream(&[line.to_string()], deadline, "command")? {
            None => Ok(()),
            Some((_, code)) => Err(self.refused(line, code)),
        }
    }

    /// Waits until `deadline`, taking in pushes; returns early on an event.
    fn wait_until(&mut self, deadline: Instant, operation: &'static str) -> Result<()> {
        while self.link.events.is_empty() && self.link.read_until(deadline, operation)?.is_some() {}
        Ok(())
    }

    /// Sends `?` (one poll interval after the last at the soonest) and
    /// waits one interval for the report.
    fn poll_once(&mut self, operation: &'static str) -> Result<Option<StatusReport>> {
        if let Some(last) = self.link.last_poll {
            self.wait_until(last + self.options.poll_interval, operation)?;
            if !self.link.events.is_empty() {
                return Ok(None);
            }
        }
        self.link.write_realtime(STATUS_QUERY, operation)?;
        let now = Instant::now();
        self.link.last_poll = Some(now);
        let due = now + self.options.poll_interval;
        loop {
            match self.link.read_until(due, operation)? {
                None => return Ok(None),
                Some(Message::Status(report)) => return Ok(Some(report)),
                Some(_) if !self.link.events.is_empty() => return Ok(None),
                Some(_) => {}
            }
        }
    }

    fn status_timeout(&self, operation: &'static str) -> DriverError {
        DriverError::Timeout {
            device: self.device().to_string(),
            operation,
            after: self.options.poll_interval * UNANSWERED_POLLS,
        }
    }

    /// Polls until a status report comes ([`UNANSWERED_POLLS`] at most).
    fn query_status(&mut self, operation: &'static str) -> Result<StatusReport> {
        for _ in 0..UNANSWERED_POLLS {
            if let Some(report) = self.poll_once(operation)? {
                return Ok(report);
            }
            self.check_events(operation)?;
        }
        Err(self.status_timeout("status report"))
    }

    fn position_now(&self) -> Position {
        let m = self.link.last_mpos.unwrap_or([0.0; 3]);
        Position {
            xy_mm: self.frame.to_painting([m[0], m[1]]),
            homed: self.link.untrusted.is_none(),
        }
    }

    /// Best effort: cancel jogs after a failed wait (the error that made
    /// us give up is the one reported).
    fn cancel_jogs(&mut self) {
        let _ = self.link.write_realtime(JOG_CANCEL, "jog cancel");
    }

    /// Waits until the controller reports Idle and checks it reached
    /// `target` (machine) within one step.
    fn settle(
        &mut self,
        target: [f64; 2],
        deadline: Deadline,
        during: &'static str,
    ) -> Result<Position> {
        let mut unanswered = 0;
        let mut unusual: Option<String> = None;
        loop {
            let report = self.poll_once(during)?;
            self.check_events(during)?;
            match report {
                None => {
                    unanswered += 1;
                    if unanswered >= UNANSWERED_POLLS {
                        self.cancel_jogs();
                        return Err(self.status_timeout("status report"));
                    }
                }
                Some(report) => {
                    unanswered = 0;
                    match &report.state {
                        MachineState::Idle => {
                            if let Some(m) = report.machine_position(self.link.last_wco) {
                                return self.verify(target, [m[0], m[1]], unusual);
                            }
                            // WPos without a known WCO: GRBL sends one soon.
                        }
                        MachineState::Jog | MachineState::Run => {}
                        MachineState::Alarm => {
                            let alarm =
                                self.link.alarm.unwrap_or(Alarm::new(0, self.link.firmware));
                            return Err(GrblError::Alarm { alarm, during }.on(self.device()));
                        }
                        other => unusual = Some(other.to_string()),
                    }
                }
            }
            if deadline.passed() {
                self.cancel_jogs();
                return Err(self.timeout(during, deadline));
            }
        }
    }

    fn verify(
        &self,
        target: [f64; 2],
        reached: [f64; 2],
        unusual: Option<String>,
    ) -> Result<Position> {
        let tolerance = [0, 1].map(|i| self.config.step_mm(i) + REPORT_ROUNDING_MM + 1e-9);
        if (0..2).any(|i| (reached[i] - target[i]).abs() > tolerance[i]) {
            return Err(GrblError::PositionMismatch {
                target_mm: self.frame.to_painting(target),
                reached_mm: self.frame.to_painting(reached),
                tolerance_mm: tolerance[0].max(tolerance[1]),
                state_seen: unusual,
            }
            .on(self.device()));
        }
        Ok(Position {
            xy_mm: self.frame.to_painting(reached),
            homed: self.link.untrusted.is_none(),
        })
    }

    /// The machine target of painting position `xy`, or why it is not
    /// sent. Within GRBL's travel but too close to a home switch: refused
    /// here. Beyond the travel: left to GRBL (`error:15`) when its soft
    /// limits are on, refused here when they are off.
    fn machine_target(&self, xy: [f64; 2]) -> Result<[f64; 2]> {
        if !(xy[0].is_finite() && xy[1].is_finite()) {
            return Err(DriverError::InvalidSetting {
                device: self.device().to_string(),
                reason: format!("target ({}, {}) mm is not a number", xy[0], xy[1]),
            });
        }
        let m = self.frame.to_machine(xy);
        let reach = reachable_machine_box(&self.config);
        let eps = 1e-9;
        let inside =
            |b: [[f64; 2]; 2]| (0..2).all(|i| m[i] >= b[i][0] - eps && m[i] <= b[i][1] + eps);
        if inside(reach) {
            return Ok(m);
        }
        let travel = [0, 1].map(|i| [-self.config.max_travel_mm[i], 0.0]);
        if self.config.soft_limits && !inside(travel) {
            return Ok(m);
        }
        Err(self.soft_limit(xy, RefusedBy::Lamina))
    }

    fn soft_limit(&self, xy: [f64; 2], refused_by: RefusedBy) -> DriverError {
        GrblError::SoftLimit {
            target_mm: xy,
            reachable_mm: self
                .frame
                .box_to_painting(reachable_machine_box(&self.config)),
            refused_by,
        }
        .on(self.device())
    }

    /// Moves through `waypoints` (painting frame) in straight jogs,
    /// streamed by character counting so the controller never waits for
    /// the next one, and returns once at rest at the last, checked within
    /// one step. Every waypoint is checked before anything is sent.
    pub fn move_path(&mut self, waypoints: &[[f64; 2]]) -> Result<Position> {
        self.begin("move")?;
        if let Some(why) = &self.link.untrusted {
            return Err(GrblError::NotHomed { why: why.clone() }.on(self.device()));
        }
        if waypoints.is_empty() {
            return self.position();
        }
        let targets = waypoints
            .iter()
            .map(|xy| self.machine_target(*xy))
            .collect::<Result<Vec<_>>>()?;
        let feed = self.feed_mm_min();
        if !(feed > 0.0) {
            return Err(DriverError::InvalidSetting {
                device: self.device().to_string(),
                reason: format!("feed {feed} mm/min must be positive"),
            });
        }
        let lines: Vec<String> = targets.iter().map(|t| jog_line(*t, feed)).collect();
        let deadline = Deadline::after(self.timeout_for(&targets, feed));
        if let Some((index, code)) = self.stream(&lines, deadline, "move")? {
            if index > 0 {
                // Earlier jogs of the path are moving: stop them.
                let _ = self.stop();
            }
            return Err(match code {
                15 => self.soft_limit(waypoints[index], RefusedBy::Firmware),
                _ => self.refused(&lines[index], code),
            });
        }
        self.settle(targets[targets.len() - 1], deadline, "move")
    }

    /// How long a move through `waypoints` (painting frame) may take
    /// before it is a `device_timeout`: 1.5 × the planned duration of its
    /// jogs from the last known position at the jog feed, plus
    /// [`MOVE_MARGIN`] and two poll intervals.
    pub fn move_timeout(&self, waypoints: &[[f64; 2]]) -> Duration {
        let targets: Vec<[f64; 2]> = waypoints
            .iter()
            .map(|w| self.frame.to_machine(*w))
            .collect();
        self.timeout_for(&targets, self.feed_mm_min())
    }

    fn timeout_for(&self, targets: &[[f64; 2]], feed_mm_min: f64) -> Duration {
        let c = &self.config;
        let mut from = match self.link.last_mpos {
            Some(m) => m,
            // Unknown: as far as the travel allows.
            None => [-c.max_travel_mm[0], -c.max_travel_mm[1], 0.0],
        };
        let mut seconds = 0.0;
        for t in targets {
            let to = [t[0], t[1], from[2]];
            seconds += LinearMove::plan(
                from,
                to,
                feed_mm_min,
                c.max_rate_mm_min,
                c.acceleration_mm_s2,
            )
            .duration();
            from = to;
        }
        Duration::from_secs_f64(seconds * 1.5) + MOVE_MARGIN + self.options.poll_interval * 2
    }

    /// Soft reset (ctrl-x): GRBL stops at once (in motion: `ALARM:3`),
    /// empties its buffers and prints its welcome line, which this waits
    /// for. A critical alarm is left this way only. The position is
    /// untrusted afterwards.
    pub fn reset(&mut self) -> Result<()> {
        self.link.expect_welcome = true;
        self.link.write_realtime(SOFT_RESET, "reset")?;
        if self.link.untrusted.is_none() {
            self.link.untrusted = Some(Untrusted::ResetByLamina);
        }
        let deadline = Instant::now() + RESET_TIMEOUT;
        while self.link.expect_welcome {
            if self.link.read_until(deadline, "reset")?.is_none() {
                return Err(DriverError::Timeout {
                    device: self.device().to_string(),
                    operation: "reset (waiting for the welcome line after ctrl-x)",
                    after: RESET_TIMEOUT,
                });
            }
        }
        Ok(())
    }

    /// Feed hold (`!`). GRBL cancels a jog on it; G-code motion pauses
    /// until [`resume`](Self::resume). Sent as is, whatever the state (in
    /// Idle it leaves GRBL in `Hold:0`, which `~` ends).
    pub fn feed_hold(&mut self) -> Result<()> {
        self.link.write_realtime(FEED_HOLD, "feed hold")
    }

    /// Cycle start / resume (`~`).
    pub fn resume(&mut self) -> Result<()> {
        self.link.write_realtime(CYCLE_START, "resume")
    }

    fn homing_timeout(&self) -> Duration {
        Duration::from_secs_f64(self.config.homing_seconds() * 1.5) + HOMING_MARGIN
    }

    fn home_inner(&mut self) -> Result<Position> {
        self.begin("homing")?;
        if self.link.critical {
            self.reset()?;
            self.link.events.clear();
        } else if self
            .link
            .last_report
            .as_ref()
            .is_some_and(|r| matches!(r.state, MachineState::Jog | MachineState::Run))
        {
            // Left moving by a failed call: `$H` needs Idle.
            self.stop()?;
            self.link.events.clear();
        }
        self.link.untrusted = Some(Untrusted::HomingFailed);
        let line = "$H".to_string();
        self.check_line(&line)?;
        let deadline = Deadline::after(self.homing_timeout());
        self.link.homing = true;
        let id = self.link.write_counted(&line, "homing")?;
        let mut alarm: Option<(Alarm, Instant)> = None;
        let answer = loop {
            if let Some(a) = self.link.take_answer(id) {
                break a;
            }
            for event in &self.link.events {
                match event {
                    Event::Alarm(a) if alarm.is_none() => alarm = Some((*a, Instant::now())),
                    Event::Reset(_) if alarm.is_none() => return Err(self.lost("homing")),
                    _ => {}
                }
            }
            let until = match alarm {
                Some((_, at)) => deadline.at.min(at + ALARM_GRACE),
                None => deadline.at,
            };
            if self.link.read_until(until, "homing")?.is_none() {
                if alarm.is_some() {
                    break Answer::Lost;
                }
                // A cycle that never ends: stop the motors.
                let _ = self.reset();
                return Err(self.timeout("homing", deadline));
            }
        };
        if let Some((alarm, _)) = alarm {
            return Err(GrblError::Alarm {
                alarm,
                during: "homing",
            }
            .on(self.device()));
        }
        match answer {
            Answer::Ok => {}
            Answer::Error(code) => return Err(self.refused(&line, code)),
            Answer::Lost => return Err(self.lost("homing")),
        }
        self.link.homing = false;
        self.link.untrusted = None;
        self.link.alarm = None;
        self.link.critical = false;
        self.link.expect_welcome = false;
        let report = self.query_status("status")?;
        let m = report
            .machine_position(self.link.last_wco)
            .or(self.link.last_mpos)
            .unwrap_or([0.0; 3]);
        Ok(Position {
            xy_mm: self.frame.to_painting([m[0], m[1]]),
            homed: true,
        })
    }
}

fn wait_welcome<T: Transport>(link: &mut Link<T>, timeout: Duration) -> Result<Option<Welcome>> {
    let deadline = Instant::now() + timeout;
    loop {
        match link.read_until(deadline, "welcome")? {
            None => return Ok(None),
            Some(Message::Welcome(w)) => return Ok(Some(w)),
            Some(_) => {}
        }
    }
}

fn read_settings<T: Transport>(link: &mut Link<T>) -> Result<Settings> {
    link.collecting = Some(Settings::default());
    let deadline = Instant::now() + COMMAND_TIMEOUT;
    let id = link.write_counted("$$", "settings")?;
    let answer = loop {
        if let Some(a) = link.take_answer(id) {
            break a;
        }
        if link.read_until(deadline, "settings")?.is_none() {
            return Err(DriverError::Timeout {
                device: link.device.clone(),
                operation: "settings ($$)",
                after: COMMAND_TIMEOUT,
            });
        }
    };
    let settings = link.collecting.take().unwrap_or_default();
    match answer {
        Answer::Ok => Ok(settings),
        Answer::Error(code) => Err(GrblError::Rejected {
            line: "$$".into(),
            code,
        }
        .on(&link.device)),
        Answer::Lost => Err(GrblError::Reset {
            during: "reading the settings",
            welcome: link.last_welcome.clone(),
        }
        .on(&link.device)),
    }
}

impl<T: Transport> Stage for GrblStage<T> {
    fn info(&self) -> DeviceInfo {
        self.info.clone()
    }

    /// `$H` (after a soft reset if a critical alarm holds the controller),
    /// waiting up to 1.5 × the longest cycle the settings allow plus
    /// [`HOMING_MARGIN`]; then the position is trusted.
    fn home(&mut self) -> Result<Position> {
        let result = self.home_inner();
        self.link.homing = false;
        result
    }

    /// One jog (`$J=G53 G90 X… Y… F…`), then `?` at the poll interval
    /// until Idle, checked within one step of the target.
    fn move_to(&mut self, xy_mm: [f64; 2]) -> Result<Position> {
        self.move_path(&[xy_mm])
    }

    /// Polls `?` once; in a critical alarm (GRBL answers nothing but a
    /// reset) the last known position, not homed.
    fn position(&mut self) -> Result<Position> {
        self.begin("position")?;
        if !self.link.critical {
            self.query_status("position")?;
        }
        Ok(self.position_now())
    }

    fn status(&mut self) -> Result<StageStatus> {
        self.begin("status")?;
        let state = if self.link.critical {
            StageState::Alarm
        } else {
            match self.query_status("status")?.state {
                MachineState::Idle | MachineState::Check => StageState::Idle,
                MachineState::Run | MachineState::Jog => StageState::Moving,
                MachineState::Hold(_) | MachineState::Door(_) | MachineState::Other(_) => {
                    StageState::Held
                }
                MachineState::Alarm | MachineState::Sleep => StageState::Alarm,
                MachineState::Home => StageState::Homing,
            }
        };
        let switches = self
            .link
            .last_report
            .as_ref()
            .map(|r| r.pins.chars().map(String::from).collect())
            .unwrap_or_default();
        Ok(StageStatus {
            state,
            position: self.position_now(),
            alarm: self.link.alarm.map(|a| a.to_string()),
            switches,
        })
    }

    /// Jog cancel (0x85): decelerates, flushes queued jogs; then waits for
    /// Idle. The position stays trusted (GRBL counted every step).
    fn stop(&mut self) -> Result<()> {
        self.begin("stop")?;
        if self.link.critical {
            return Ok(());
        }
        self.link.write_realtime(JOG_CANCEL, "stop")?;
        let deadline = Deadline::after(MOVE_MARGIN + self.options.poll_interval * UNANSWERED_POLLS);
        loop {
            let report = self.query_status("stop")?;
            if !matches!(report.state, MachineState::Jog | MachineState::Run) {
                return Ok(());
            }
            if deadline.passed() {
                return Err(self.timeout("stop", deadline));
            }
        }
    }

    /// `$X` (after a soft reset if a critical alarm holds the
    /// controller). GRBL then accepts commands, but lamina still refuses
    /// moves until [`home`](Stage::home).
    fn unlock(&mut self) -> Result<()> {
        self.begin("unlock")?;
        if self.link.critical {
            self.reset()?;
        }
        self.send_command("$X")?;
        self.link.alarm = None;
        Ok(())
    }

    fn limits(&self) -> Option<StageLimits> {
        let c = &self.config;
        Some(StageLimits {
            range_mm: self.frame.box_to_painting(reachable_machine_box(c)),
            max_speed_mm_s: [c.max_rate_mm_min[0] / 60.0, c.max_rate_mm_min[1] / 60.0],
            acceleration_mm_s2: [c.acceleration_mm_s2[0], c.acceleration_mm_s2[1]],
        })
    }
}

#[cfg(test)]
mod tests;
