//! [`SimulatedGrbl`]: Grbl 1.1's behaviour as seen from its serial port,
//! with a carriage that moves in (simulated) time. It is driven with
//! explicit times, so its tests are exact; [`GrblSimulator`](super::GrblSimulator)
//! drives it from the real clock on a pseudo-terminal.
//!
//! Two positions are kept: GRBL's step count (what it reports) and where
//! the carriage really is. They differ after a power-up (the count starts
//! at 0 wherever the carriage stands) or lost steps, and only homing brings
//! them together again. The home switches sit at machine 0 (or at
//! `-travel` for an axis whose `$23` bit is set) in the carriage's frame;
//! there are no switches at the far ends.
//!
//! What is simplified: jogs and G-code run one segment after another, each
//! from rest to rest (GRBL blends corners); G-code is `G0`/`G1` with
//! `G53`, `G90`/`G91`, `G21`, `X Y Z F` and line numbers; work offsets
//! are zero; status replies are immediate.

use std::collections::VecDeque;
use std::fmt;
use std::str::FromStr;
use std::time::Duration;

use crate::motion::{LinearMove, Trapezoid};
use crate::protocol::{
    Axes, CYCLE_START, FEED_HOLD, JOG_CANCEL, LINE_BUFFER_SIZE, MSG_ALARM_LOCK,
    MSG_RESET_TO_CONTINUE, MSG_UNLOCKED, RX_BUFFER_SIZE, SOFT_RESET, STATUS_QUERY, format_mm,
    is_realtime,
};
use crate::settings::{MachineConfig, Settings};

/// Grbl 1.1h's welcome line.
pub const GRBL_WELCOME: &str = "Grbl 1.1h ['$' for help]";
/// Planner blocks (`[OPT:…,15,128]` on an Uno).
pub const PLANNER_BLOCKS: usize = 15;

/// A misbehaviour of the simulated controller. "Move n" counts the motion
/// commands (jogs, `G0`, `G1`) accepted since the simulator started, from
/// 1; a fault of a move strikes halfway through it, once.
#[derive(Clone, Debug, PartialEq)]
pub enum Fault {
    /// A limit switch trips: immediate stop, `ALARM:1`,
    /// `[MSG:Reset to continue]`, then nothing but ctrl-x is heard.
    HardLimitAtMove(u32),
    /// The controller resets by itself (a brown-out): after the boot delay
    /// its welcome line, counts at 0, locked in Alarm if homing is on.
    SilentResetAtMove(u32),
    /// The USB cable is pulled: the pseudo-terminal hangs up.
    UnplugAtMove(u32),
    /// The carriage loses `mm` (x, y) during the move: GRBL reports the
    /// target, the carriage is elsewhere (only homing notices).
    LostStepsAtMove(u32, [f64; 2]),
    /// Someone presses a feed-hold button: a jog is cancelled (it stops
    /// short of its target, Idle), G-code holds.
    HoldButtonAtMove(u32),
    /// The controller hangs: it answers nothing until the port is reopened.
    MuteAtMove(u32),
    /// The home switches are missing: `$H` searches and fails (`ALARM:9`).
    NoHomeSwitches,
}

impl Fault {
    fn move_number(&self) -> Option<u32> {
        match self {
            Self::HardLimitAtMove(n)
            | Self::SilentResetAtMove(n)
            | Self::UnplugAtMove(n)
            | Self::LostStepsAtMove(n, _)
            | Self::HoldButtonAtMove(n)
            | Self::MuteAtMove(n) => Some(*n),
            Self::NoHomeSwitches => None,
        }
    }
}

/// `hard-limit@N`, `reset@N`, `unplug@N`, `lost-steps@N:DX:DY`,
/// `hold@N`, `mute@N`, `no-home-switches`.
impl FromStr for Fault {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let bad = || {
            format!(
                "'{s}': a fault is hard-limit@N, reset@N, unplug@N, lost-steps@N:DX:DY, hold@N, mute@N or no-home-switches"
            )
        };
        if s == "no-home-switches" {
            return Ok(Self::NoHomeSwitches);
        }
        let (kind, arg) = s.split_once('@').ok_or_else(bad)?;
        let mut parts = arg.split(':');
        let n: u32 = parts
            .next()
            .and_then(|n| n.parse().ok())
            .filter(|n| *n > 0)
            .ok_or_else(bad)?;
        let mut mm = || -> Result<f64, String> {
            parts
                .next()
                .and_then(|v| v.parse().ok())
                .filter(|v: &f64| v.is_finite())
                .ok_or_else(bad)
        };
        let fault = match kind {
            "hard-limit" => Self::HardLimitAtMove(n),
            "reset" => Self::SilentResetAtMove(n),
            "unplug" => Self::UnplugAtMove(n),
            "lost-steps" => Self::LostStepsAtMove(n, [mm()?, mm()?]),
            "hold" => Self::HoldButtonAtMove(n),
            "mute" => Self::MuteAtMove(n),
            _ => return Err(bad()),
        };
        if parts.next().is_some() {
            return Err(bad());
        }
        Ok(fault)
    }
}

impl fmt::Display for Fault {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::HardLimitAtMove(n) => write!(f, "hard-limit@{n}"),
            Self::SilentResetAtMove(n) => write!(f, "reset@{n}"),
            Self::UnplugAtMove(n) => write!(f, "unplug@{n}"),
            Self::LostStepsAtMove(n, [x, y]) => write!(f, "lost-steps@{n}:{x}:{y}"),
            Self::HoldButtonAtMove(n) => write!(f, "hold@{n}"),
            Self::MuteAtMove(n) => write!(f, "mute@{n}"),
            Self::NoHomeSwitches => f.write_str("no-home-switches"),
        }
    }
}

/// How the simulated controller is set up.
#[derive(Clone, Debug, PartialEq)]
pub struct SimConfig {
    /// Its `$$` settings (default [`Settings::scanner_defaults`]).
    pub settings: Settings,
    /// The welcome line it prints (default [`GRBL_WELCOME`]).
    pub welcome: String,
    /// Real time from a reset (opening the port, a brown-out) to the
    /// welcome line; bytes sent meanwhile are lost (the boot loader runs).
    pub boot_delay: Duration,
    /// Real seconds per simulated second (0.01: motion 100 × faster; 0:
    /// every motion ends at once). The boot delay is not scaled.
    pub time_scale: f64,
    /// Faults to show.
    pub faults: Vec<Fault>,
    /// Where the carriage stands at the first power-up, machine mm.
    pub carriage_mm: Axes,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            settings: Settings::scanner_defaults(),
            welcome: GRBL_WELCOME.to_string(),
            boot_delay: Duration::ZERO,
            time_scale: 1.0,
            faults: Vec::new(),
            carriage_mm: [-100.0, -100.0, -100.0],
        }
    }
}

/// What the simulated controller received, in order.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Received {
    /// A line, as received (without its `\n`).
    Line(String),
    /// A real-time byte.
    Realtime(u8),
}

/// The machine state, as its status reports name it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SimState {
    /// Ready.
    Idle,
    /// Locked.
    Alarm,
    /// Jogging.
    Jog,
    /// Running G-code.
    Run,
    /// Feed hold; `true` once stopped (`Hold:0`).
    Hold(bool),
    /// Homing.
    Home,
}

impl fmt::Display for SimState {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Idle => "Idle",
            Self::Alarm => "Alarm",
            Self::Jog => "Jog",
            Self::Run => "Run",
            Self::Hold(true) => "Hold:0",
            Self::Hold(false) => "Hold:1",
            Self::Home => "Home",
        })
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Kind {
    Jog,
    Gcode,
}

#[derive(Clone, Copy, Debug)]
struct Planned {
    to: Axes,
    feed_mm_min: f64,
    kind: Kind,
    number: u32,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Strike {
    Fault(usize),
    /// The carriage reaches a home switch with hard limits on.
    Switch,
}

#[derive(Clone, Copy, Debug)]
struct Segment {
    line: LinearMove,
    started: f64,
    planned: Planned,
    /// Decelerating to a stop (a hold or a jog cancel).
    braking: bool,
    strike: Option<(f64, Strike)>,
}

#[derive(Clone, Copy, Debug)]
struct Homing {
    done_at: f64,
    fails: bool,
}

/// A snapshot of the simulated controller.
#[derive(Clone, Debug, PartialEq)]
pub struct SimSnapshot {
    /// Its state.
    pub state: SimState,
    /// What it reports (its step count), machine mm.
    pub reported_mm: Axes,
    /// Where the carriage really is, machine mm.
    pub carriage_mm: Axes,
    /// Whether it hears nothing but ctrl-x (after a critical alarm).
    pub critical: bool,
    /// Whether it is booting (deaf).
    pub booting: bool,
    /// Whether it hangs (a `mute` fault struck): it answers nothing until
    /// the port is opened again.
    pub muted: bool,
    /// Motion commands accepted so far.
    pub moves: u32,
    /// Successful homing cycles.
    pub homed: u32,
    /// Resets (power-up, brown-out, ctrl-x).
    pub resets: u32,
    /// Bytes dropped because the receive buffer was full.
    pub dropped: usize,
}

/// Grbl 1.1 as a state machine over simulated seconds.
#[derive(Debug)]
pub struct SimulatedGrbl {
    settings: Settings,
    config: MachineConfig,
    welcome: String,
    boot_delay_s: f64,
    faults: Vec<(Fault, bool)>,
    now: f64,
    state: SimState,
    /// GRBL's count, mm.
    position: Axes,
    /// carriage = position + offset.
    offset: Axes,
    segment: Option<Segment>,
    queue: VecDeque<Planned>,
    /// A held G-code move's target.
    held: Option<Planned>,
    homing: Option<Homing>,
    booting_until: Option<f64>,
    critical: bool,
    mute: bool,
    unplugged: bool,
    rx: VecDeque<u8>,
    /// The line being read: as received (for the log), and as GRBL keeps
    /// it (no white space, upper case), with its overflow flag.
    raw_line: Vec<u8>,
    line: String,
    overflow: bool,
    /// A line read that waits for room in the planner.
    blocked: Option<String>,
    out: Vec<u8>,
    moves: u32,
    homed: u32,
    resets: u32,
    dropped: usize,
    wco_countdown: u32,
    absolute: bool,
    gcode_feed: Option<f64>,
    received: Vec<Received>,
}

impl SimulatedGrbl {
    /// A controller, powered off; [`power_up`](Self::power_up) starts it.
    pub fn new(config: &SimConfig) -> Self {
        let machine = MachineConfig::from_settings(&config.settings)
            .expect("the simulator's settings must describe a usable machine");
        let scale = config.time_scale.max(1e-9);
        Self {
            settings: config.settings.clone(),
            config: machine,
            welcome: config.welcome.clone(),
            boot_delay_s: config.boot_delay.as_secs_f64() / scale,
            faults: config.faults.iter().cloned().map(|f| (f, false)).collect(),
            now: 0.0,
            state: SimState::Alarm,
            position: [0.0; 3],
            offset: config.carriage_mm,
            segment: None,
            queue: VecDeque::new(),
            held: None,
            homing: None,
            booting_until: None,
            critical: false,
            mute: false,
            unplugged: false,
            rx: VecDeque::new(),
            raw_line: Vec::new(),
            line: String::new(),
            overflow: false,
            blocked: None,
            out: Vec::new(),
            moves: 0,
            homed: 0,
            resets: 0,
            dropped: 0,
            wco_countdown: 0,
            absolute: true,
            gcode_feed: None,
            received: Vec::new(),
        }
    }

    /// Adds a fault from now on.
    pub fn inject(&mut self, fault: Fault) {
        self.faults.push((fault, false));
    }

    /// What it sent since the last call.
    pub fn take_output(&mut self) -> Vec<u8> {
        std::mem::take(&mut self.out)
    }

    /// Everything it received.
    pub fn received(&self) -> &[Received] {
        &self.received
    }

    /// Whether the USB cable has been pulled ([`Fault::UnplugAtMove`]).
    pub fn unplugged(&self) -> bool {
        self.unplugged
    }

    /// Whether it is booting.
    pub fn booting(&self) -> bool {
        self.booting_until.is_some()
    }

    /// Its state now.
    pub fn snapshot(&self) -> SimSnapshot {
        let reported = self.position_at(self.now);
        SimSnapshot {
            state: self.state,
            reported_mm: self.quantise(reported),
            carriage_mm: [0, 1, 2].map(|i| reported[i] + self.offset[i]),
            critical: self.critical,
            booting: self.booting(),
            muted: self.mute,
            moves: self.moves,
            homed: self.homed,
            resets: self.resets,
            dropped: self.dropped,
        }
    }

    fn say(&mut self, line: &str) {
        if !self.mute {
            self.out.extend_from_slice(line.as_bytes());
            self.out.extend_from_slice(b"\r\n");
        }
    }

    /// A power-up or hardware reset (the port opened and pulled DTR, or a
    /// brown-out): motion stops where it is, the count restarts at 0, and
    /// after the boot delay the welcome line comes.
    pub fn power_up(&mut self, now: f64) {
        self.advance(now);
        self.hardware_reset();
        self.advance(now);
    }

    fn hardware_reset(&mut self) {
        let now = self.now;
        let here = self.position_at(now);
        self.offset = [0, 1, 2].map(|i| here[i] + self.offset[i]);
        self.position = [0.0; 3];
        self.segment = None;
        self.queue.clear();
        self.held = None;
        self.homing = None;
        self.clear_input();
        self.critical = false;
        self.mute = false;
        self.resets += 1;
        self.state = if self.config.homing {
            SimState::Alarm
        } else {
            SimState::Idle
        };
        self.booting_until = Some(now + self.boot_delay_s);
    }

    fn boot_done(&mut self) {
        self.booting_until = None;
        self.wco_countdown = 0;
        self.absolute = true;
        self.gcode_feed = None;
        self.say("");
        let welcome = self.welcome.clone();
        self.say(&welcome);
        if self.state == SimState::Alarm {
            self.say(&format!("[MSG:{MSG_ALARM_LOCK}]"));
        }
    }

    /// Ctrl-x: stops at once (in motion: `ALARM:3`, homing: `ALARM:6`),
    /// empties its buffers, keeps the count, prints its welcome.
    fn soft_reset(&mut self) {
        let now = self.now;
        let moving = self.segment.is_some() || self.homing.is_some();
        if moving {
            self.position = self.quantise(self.position_at(now));
            let alarm = if self.homing.is_some() { 6 } else { 3 };
            self.say(&format!("ALARM:{alarm}"));
            self.state = SimState::Alarm;
        } else if self.state != SimState::Alarm {
            self.state = SimState::Idle;
        }
        self.segment = None;
        self.queue.clear();
        self.held = None;
        self.homing = None;
        self.clear_input();
        self.critical = false;
        self.resets += 1;
        self.boot_done();
    }

    /// Bytes from the host at `now`.
    pub fn receive(&mut self, bytes: &[u8], now: f64) {
        self.advance(now);
        for &b in bytes {
            if self.mute || self.booting() {
                continue; // the boot loader or a hung controller
            }
            if is_realtime(b) {
                self.received.push(Received::Realtime(b));
                self.realtime(b);
            } else if self.critical {
                // Deaf until ctrl-x.
            } else if self.rx.len() < RX_BUFFER_SIZE {
                self.rx.push_back(b);
            } else {
                self.dropped += 1;
            }
            // GRBL's main loop reads the buffer as bytes arrive, unless it
            // is busy (homing, a full planner).
            self.process_lines();
        }
    }

    fn clear_input(&mut self) {
        self.rx.clear();
        self.raw_line.clear();
        self.line.clear();
        self.overflow = false;
        self.blocked = None;
    }

    fn realtime(&mut self, byte: u8) {
        match byte {
            SOFT_RESET => self.soft_reset(),
            _ if self.critical => {}
            STATUS_QUERY if self.homing.is_none() => self.report(),
            FEED_HOLD => self.hold(),
            CYCLE_START => self.cycle_start(),
            JOG_CANCEL if self.state == SimState::Jog => self.brake(),
            _ => {} // safety door, overrides: not modelled
        }
    }

    fn hold(&mut self) {
        match self.state {
            SimState::Jog => self.brake(),
            SimState::Run => {
                self.held = self.segment.map(|s| s.planned);
                self.brake();
                self.state = SimState::Hold(false);
            }
            SimState::Idle => self.state = SimState::Hold(true),
            _ => {}
        }
    }

    fn cycle_start(&mut self) {
        if self.state != SimState::Hold(true) {
            return;
        }
        match self.held.take() {
            Some(planned) => {
                self.queue.push_front(planned);
                self.state = match planned.kind {
                    Kind::Jog => SimState::Jog,
                    Kind::Gcode => SimState::Run,
                };
                self.start_next();
            }
            None => self.state = SimState::Idle,
        }
    }

    /// Decelerates the current segment to a stop; a jog's queue is flushed.
    fn brake(&mut self) {
        let now = self.now;
        if self.state == SimState::Jog {
            self.queue.clear();
        }
        if let Some(seg) = self.segment
            && !seg.braking
        {
            let t = now - seg.started;
            let from = seg.line.position_at(t);
            let (to, _) = seg.line.stop_at(t);
            let braking = Trapezoid::braking(seg.line.profile.speed_at(t), seg.line.profile.accel);
            self.segment = Some(Segment {
                line: LinearMove {
                    from,
                    to,
                    profile: braking,
                },
                started: now,
                planned: seg.planned,
                braking: true,
                strike: None,
            });
        }
        if self.segment.is_none() && self.state == SimState::Jog {
            self.state = SimState::Idle;
        }
    }

    /// The reported position (the step count) at `t`.
    fn position_at(&self, t: f64) -> Axes {
        match &self.segment {
            Some(seg) => seg.line.position_at(t - seg.started),
            None => self.position,
        }
    }

    fn quantise(&self, p: Axes) -> Axes {
        [0, 1, 2].map(|i| {
            let steps = self.config.steps_per_mm[i];
            if steps > 0.0 {
                (p[i] * steps).round() / steps
            } else {
                p[i]
            }
        })
    }

    fn report(&mut self) {
        let now = self.now;
        let p = self.quantise(self.position_at(now));
        let carriage = [0, 1, 2].map(|i| p[i] + self.offset[i]);
        let speed = self
            .segment
            .map(|s| s.line.profile.speed_at(now - s.started) * 60.0)
            .unwrap_or(0.0);
        let kind = if self.config.reports_machine_position {
            "MPos"
        } else {
            "WPos"
        };
        let mut line = format!(
            "<{}|{kind}:{},{},{}|FS:{:.0},0",
            self.state,
            format_mm(p[0]),
            format_mm(p[1]),
            format_mm(p[2]),
            speed
        );
        let pins: String = (0..3)
            .filter(|&i| self.at_switch(i, carriage[i]))
            .map(|i| ['X', 'Y', 'Z'][i])
            .collect();
        if !pins.is_empty() {
            line.push_str(&format!("|Pn:{pins}"));
        }
        if self.wco_countdown == 0 {
            line.push_str("|WCO:0.000,0.000,0.000");
            self.wco_countdown = if self.segment.is_some() { 30 } else { 10 };
        } else {
            self.wco_countdown -= 1;
        }
        line.push('>');
        self.say(&line);
    }

    /// Where axis `i`'s home switch is, in the carriage's frame.
    fn switch_at(&self, i: usize) -> f64 {
        if self.config.homes_to_plus(i) {
            0.0
        } else {
            -self.config.max_travel_mm[i]
        }
    }

    fn at_switch(&self, i: usize, carriage: f64) -> bool {
        if self.config.max_travel_mm[i] <= 0.0 {
            return false;
        }
        if self.config.homes_to_plus(i) {
            carriage >= self.switch_at(i)
        } else {
            carriage <= self.switch_at(i)
        }
    }

    fn process_lines(&mut self) {
        loop {
            if self.booting() || self.critical || self.mute || self.homing.is_some() {
                return;
            }
            if let Some(line) = self.blocked.take() {
                if self.planner_full() {
                    self.blocked = Some(line);
                    return;
                }
                self.execute(&line);
                continue;
            }
            let Some(b) = self.rx.pop_front() else {
                return;
            };
            if b != b'\n' && b != b'\r' {
                if self.raw_line.len() < 4 * LINE_BUFFER_SIZE {
                    self.raw_line.push(b);
                }
                // GRBL drops white space and control characters, upcases,
                // and keeps one character less than its line buffer.
                if b > b' ' {
                    if self.line.len() >= LINE_BUFFER_SIZE - 1 {
                        self.overflow = true;
                    } else {
                        self.line.push(char::from(b).to_ascii_uppercase());
                    }
                }
                continue;
            }
            let raw = std::mem::take(&mut self.raw_line);
            self.received
                .push(Received::Line(String::from_utf8_lossy(&raw).into_owned()));
            let line = std::mem::take(&mut self.line);
            if std::mem::take(&mut self.overflow) {
                self.say("error:11");
                continue;
            }
            if is_motion(&line) && self.planner_full() {
                self.blocked = Some(line);
                return;
            }
            self.execute(&line);
        }
    }

    fn planner_full(&self) -> bool {
        self.queue.len() + usize::from(self.segment.is_some()) >= PLANNER_BLOCKS
    }

    fn answer(&mut self, result: Result<(), u8>) {
        match result {
            Ok(()) => self.say("ok"),
            Err(code) => self.say(&format!("error:{code}")),
        }
    }

    fn execute(&mut self, line: &str) {
        if line.is_empty() {
            return self.say("ok");
        }
        if let Some(system) = line.strip_prefix('$') {
            let result = self.system(system);
            // `$H` answers when the cycle ends.
            if self.homing.is_none() || result.is_err() {
                self.answer(result);
            }
            return;
        }
        let result = self.gcode(line);
        // A critical alarm answers nothing.
        if !self.critical {
            self.answer(result);
        }
    }

    fn system(&mut self, cmd: &str) -> Result<(), u8> {
        let busy = matches!(self.state, SimState::Run | SimState::Hold(_));
        match cmd {
            "" => {
                self.say("[HLP:$$ $# $G $I $N $x=val $Nx=line $J=line $SLP $C $X $H ~ ! ? ctrl-x]");
                Ok(())
            }
            "$" => {
                if busy {
                    return Err(8);
                }
                for line in self.settings.listing() {
                    self.say(&line);
                }
                Ok(())
            }
            "I" => {
                self.say("[VER:1.1h.20190830:]");
                self.say(&format!("[OPT:V,{PLANNER_BLOCKS},{RX_BUFFER_SIZE}]"));
                Ok(())
            }
            "G" => {
                let mode = if self.absolute { "G90" } else { "G91" };
                self.say(&format!(
                    "[GC:G0 G54 G17 G21 {mode} G94 M5 M9 T0 F{} S0]",
                    self.gcode_feed.unwrap_or(0.0)
                ));
                Ok(())
            }
            "X" => match self.state {
                SimState::Alarm => {
                    self.state = SimState::Idle;
                    self.say(&format!("[MSG:{MSG_UNLOCKED}]"));
                    Ok(())
                }
                SimState::Idle => Ok(()),
                _ => Err(8),
            },
            "H" => self.start_homing(),
            _ => {
                if let Some(jog) = cmd.strip_prefix("J=") {
                    return self.jog(jog);
                }
                self.write_setting(cmd)
            }
        }
    }

    fn write_setting(&mut self, cmd: &str) -> Result<(), u8> {
        let (n, v) = cmd.split_once('=').ok_or(3)?;
        let n: u16 = n.parse().map_err(|_| 3)?;
        if self.settings.get(n).is_none() {
            return Err(3);
        }
        if !matches!(self.state, SimState::Idle | SimState::Alarm) {
            return Err(8);
        }
        let v: f64 = v.parse().map_err(|_| 2)?;
        if v < 0.0 {
            return Err(4);
        }
        let mut next = self.settings.clone();
        next.set(n, v);
        if next.get(20) == Some(1.0) && next.get(22) != Some(1.0) {
            return Err(10);
        }
        let config = MachineConfig::from_settings(&next).map_err(|_| 3)?;
        self.settings = next;
        self.config = config;
        Ok(())
    }

    fn start_homing(&mut self) -> Result<(), u8> {
        if !self.config.homing {
            return Err(5);
        }
        if !matches!(self.state, SimState::Idle | SimState::Alarm) {
            return Err(8);
        }
        let c = self.config;
        let missing = self.faults.iter().any(|(f, _)| *f == Fault::NoHomeSwitches);
        let seek = c.homing_seek_mm_min / 60.0;
        let feed = c.homing_feed_mm_min / 60.0;
        let carriage = [0, 1, 2].map(|i| self.position[i] + self.offset[i]);
        let mut duration = 0.0;
        let mut fails = false;
        let cycles: &[&[usize]] = if c.has_z() {
            &[&[2], &[0, 1]]
        } else {
            &[&[0, 1]]
        };
        for axes in cycles {
            let mut seek_s: f64 = 0.0;
            for &i in *axes {
                let distance = (self.switch_at(i) - carriage[i]).abs();
                let search = 1.5 * c.max_travel_mm[i];
                if missing || distance > search {
                    fails = true;
                    seek_s = seek_s.max(search / seek);
                } else {
                    seek_s = seek_s.max(distance / seek);
                }
            }
            duration += seek_s;
            if fails {
                break;
            }
            duration += 2.0 * c.homing_pulloff_mm / feed
                + c.homing_pulloff_mm / seek
                + 2.0 * c.homing_debounce_ms / 1000.0;
        }
        self.state = SimState::Home;
        self.homing = Some(Homing {
            done_at: self.now + duration,
            fails,
        });
        Ok(())
    }

    fn homing_done(&mut self, fails: bool) {
        self.homing = None;
        if fails {
            // GRBL: the alarm, the answer to `$H`, then it resets itself.
            self.say("ALARM:9");
            self.say("ok");
            self.state = SimState::Alarm;
            self.resets += 1;
            self.boot_done();
            self.process_lines();
            return;
        }
        let c = self.config;
        for i in 0..3 {
            if c.max_travel_mm[i] <= 0.0 {
                continue;
            }
            let parked = if c.homes_to_plus(i) {
                -c.homing_pulloff_mm
            } else {
                -c.max_travel_mm[i] + c.homing_pulloff_mm
            };
            self.position[i] = parked;
            self.offset[i] = 0.0;
        }
        self.position = self.quantise(self.position);
        self.homed += 1;
        self.state = SimState::Idle;
        self.say("ok");
        self.process_lines();
    }

    /// Parses `X… Y… Z… F… G53 G90 G91 G21 N…` words.
    fn words(&self, text: &str, jog: bool) -> Result<Words, u8> {
        let mut w = Words::default();
        let bytes = text.as_bytes();
        let mut i = 0;
        while i < bytes.len() {
            let letter = bytes[i] as char;
            if !letter.is_ascii_alphabetic() {
                return Err(1);
            }
            let start = i + 1;
            let mut end = start;
            while end < bytes.len()
                && (bytes[end].is_ascii_digit() || matches!(bytes[end], b'.' | b'-' | b'+'))
            {
                end += 1;
            }
            let value: f64 = text[start..end].parse().map_err(|_| 2)?;
            i = end;
            let axis = |w: &mut Words, k: usize| {
                if w.axes[k].is_some() {
                    return Err(25);
                }
                w.axes[k] = Some(value);
                Ok(())
            };
            match letter {
                'X' => axis(&mut w, 0)?,
                'Y' => axis(&mut w, 1)?,
                'Z' => axis(&mut w, 2)?,
                'F' => w.feed = Some(value),
                'N' => {}
                // In tenths: G38.2 is 382.
                'G' => match (value * 10.0).round() as i64 {
                    530 => w.machine = true,
                    900 => w.absolute = Some(true),
                    910 => w.absolute = Some(false),
                    210 => {}
                    0 if !jog => w.motion = Some(Motion::Rapid),
                    10 if !jog => w.motion = Some(Motion::Linear),
                    _ if jog => return Err(16),
                    _ => return Err(20),
                },
                _ if jog => return Err(16),
                _ => return Err(20),
            }
        }
        Ok(w)
    }

    fn target(&self, w: &Words) -> Axes {
        let from = self.planned_end();
        let absolute = w.machine || w.absolute.unwrap_or(self.absolute);
        [0, 1, 2].map(|i| match w.axes[i] {
            None => from[i],
            Some(v) if absolute => v,
            Some(v) => from[i] + v,
        })
    }

    /// Where the queued motion ends (or the position if none).
    fn planned_end(&self) -> Axes {
        self.queue
            .back()
            .map(|p| p.to)
            .or(self.segment.filter(|s| !s.braking).map(|s| s.planned.to))
            .unwrap_or_else(|| self.position_at(self.now))
    }

    fn beyond_travel(&self, target: Axes) -> bool {
        (0..3).any(|i| {
            let travel = self.config.max_travel_mm[i];
            travel > 0.0 && (target[i] > 0.0 || target[i] < -travel)
        })
    }

    fn jog(&mut self, text: &str) -> Result<(), u8> {
        if !matches!(self.state, SimState::Idle | SimState::Jog) {
            return Err(8);
        }
        let w = self.words(text, true)?;
        let feed = w.feed.ok_or(22)?;
        if w.axes.iter().all(Option::is_none) {
            return Err(26);
        }
        let target = self.target(&w);
        if self.config.soft_limits && self.beyond_travel(target) {
            return Err(15);
        }
        self.plan(target, feed, Kind::Jog);
        Ok(())
    }

    fn gcode(&mut self, line: &str) -> Result<(), u8> {
        if matches!(self.state, SimState::Alarm | SimState::Jog) {
            return Err(9);
        }
        let w = self.words(line, false)?;
        if let Some(a) = w.absolute {
            self.absolute = a;
        }
        if let Some(f) = w.feed {
            self.gcode_feed = Some(f);
        }
        let Some(motion) = w.motion else {
            return if w.axes.iter().any(Option::is_some) {
                Err(31)
            } else {
                Ok(())
            };
        };
        if w.axes.iter().all(Option::is_none) {
            return Ok(());
        }
        let target = self.target(&w);
        let feed = match motion {
            Motion::Rapid => f64::INFINITY, // at the axes' rates
            Motion::Linear => self.gcode_feed.ok_or(22)?,
        };
        if self.config.soft_limits && self.beyond_travel(target) {
            // GRBL: a G-code target beyond the travel is a critical alarm.
            self.brake();
            self.queue.clear();
            self.segment = None;
            self.state = SimState::Alarm;
            self.critical = true;
            self.say("ALARM:2");
            self.say(&format!("[MSG:{MSG_RESET_TO_CONTINUE}]"));
            return Ok(());
        }
        self.plan(target, feed, Kind::Gcode);
        Ok(())
    }

    fn plan(&mut self, to: Axes, feed_mm_min: f64, kind: Kind) {
        self.moves += 1;
        self.queue.push_back(Planned {
            to,
            feed_mm_min,
            kind,
            number: self.moves,
        });
        if self.segment.is_none() {
            self.state = match kind {
                Kind::Jog => SimState::Jog,
                Kind::Gcode => SimState::Run,
            };
            self.start_next();
        }
    }

    fn start_next(&mut self) {
        let Some(planned) = self.queue.pop_front() else {
            return;
        };
        let c = self.config;
        let from = self.position;
        let line = LinearMove::plan(
            from,
            planned.to,
            planned.feed_mm_min,
            c.max_rate_mm_min,
            c.acceleration_mm_s2,
        );
        let mut strike = None;
        if let Some(k) = self
            .faults
            .iter()
            .position(|(f, done)| !done && f.move_number() == Some(planned.number))
        {
            self.faults[k].1 = true;
            strike = Some((self.now + line.duration() / 2.0, Strike::Fault(k)));
        }
        if c.hard_limits
            && let Some(t) = self.switch_crossing(&line)
            && strike.is_none_or(|(at, _)| self.now + t < at)
        {
            strike = Some((self.now + t, Strike::Switch));
        }
        self.segment = Some(Segment {
            line,
            started: self.now,
            planned,
            braking: false,
            strike,
        });
    }

    /// When (seconds into `line`) the carriage first reaches a home switch.
    fn switch_crossing(&self, line: &LinearMove) -> Option<f64> {
        let at = |t: f64| {
            let p = line.position_at(t);
            (0..3).any(|i| self.at_switch(i, p[i] + self.offset[i]))
        };
        let end = line.duration();
        if at(0.0) || !at(end) {
            return None;
        }
        let (mut lo, mut hi) = (0.0, end);
        for _ in 0..60 {
            let mid = 0.5 * (lo + hi);
            if at(mid) { hi = mid } else { lo = mid }
        }
        Some(hi)
    }

    fn strike(&mut self, what: Strike) {
        match what {
            Strike::Switch => self.hard_limit(),
            Strike::Fault(k) => match self.faults[k].0.clone() {
                Fault::HardLimitAtMove(_) => self.hard_limit(),
                Fault::SilentResetAtMove(_) => self.hardware_reset(),
                Fault::UnplugAtMove(_) => self.unplugged = true,
                Fault::MuteAtMove(_) => self.mute = true,
                Fault::HoldButtonAtMove(_) => self.hold(),
                Fault::LostStepsAtMove(_, [dx, dy]) => {
                    self.offset[0] += dx;
                    self.offset[1] += dy;
                }
                Fault::NoHomeSwitches => {}
            },
        }
    }

    /// A limit switch: stop dead, `ALARM:1`, deaf until ctrl-x.
    pub fn hard_limit(&mut self) {
        let here = self.position_at(self.now);
        self.position = self.quantise(here);
        self.segment = None;
        self.queue.clear();
        self.held = None;
        self.blocked = None;
        self.state = SimState::Alarm;
        self.critical = true;
        self.say("ALARM:1");
        self.say(&format!("[MSG:{MSG_RESET_TO_CONTINUE}]"));
    }

    /// The next moment something happens by itself, simulated seconds.
    pub fn next_event(&self) -> Option<f64> {
        let segment = self.segment.map(|s| match s.strike {
            Some((at, _)) => at,
            None => s.started + s.line.duration(),
        });
        [self.booting_until, self.homing.map(|h| h.done_at), segment]
            .into_iter()
            .flatten()
            .reduce(f64::min)
    }

    /// Lets time pass until `now`.
    pub fn advance(&mut self, now: f64) {
        while let Some(t) = self.next_event().filter(|t| *t <= now) {
            self.now = self.now.max(t);
            if self.booting_until.is_some_and(|b| b <= t) {
                self.boot_done();
                continue;
            }
            if let Some(h) = self.homing.filter(|h| h.done_at <= t) {
                self.homing_done(h.fails);
                continue;
            }
            let Some(seg) = self.segment else { break };
            if let Some((at, what)) = seg.strike.filter(|(at, _)| *at <= t) {
                let _ = at;
                if let Some(s) = &mut self.segment {
                    s.strike = None;
                }
                self.strike(what);
                continue;
            }
            self.segment_done(seg);
        }
        self.now = self.now.max(now);
    }

    fn segment_done(&mut self, seg: Segment) {
        self.position = self.quantise(seg.line.to);
        self.segment = None;
        if seg.braking {
            // A hold keeps the queue for `~`; a jog cancel emptied it.
            self.state = match self.state {
                SimState::Hold(_) => SimState::Hold(true),
                _ => SimState::Idle,
            };
        } else if self.queue.is_empty() {
            self.state = SimState::Idle;
        } else {
            self.start_next();
        }
        self.process_lines();
    }
}

/// `G0` or `G1`.
#[derive(Clone, Copy, Debug)]
enum Motion {
    Rapid,
    Linear,
}

/// The words of one line.
#[derive(Debug, Default)]
struct Words {
    axes: [Option<f64>; 3],
    feed: Option<f64>,
    /// `G53`: machine coordinates.
    machine: bool,
    /// `G90` (true) or `G91`.
    absolute: Option<bool>,
    motion: Option<Motion>,
}

fn is_motion(line: &str) -> bool {
    line.starts_with("$J=")
        || line.starts_with('G')
        || line.starts_with('X')
        || line.starts_with('Y')
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 300 × 200 × 50 mm machine: 100 steps/mm, 600 mm/min (10 mm/s),
    /// 100 mm/s², homing seek 600 mm/min, locate 60 mm/min, 1 mm pull-off.
    fn config(faults: Vec<Fault>) -> SimConfig {
        let mut s = Settings::scanner_defaults();
        for (n, v) in [
            (100, 100.0),
            (101, 100.0),
            (102, 100.0),
            (110, 600.0),
            (111, 600.0),
            (112, 600.0),
            (120, 100.0),
            (121, 100.0),
            (122, 100.0),
            (130, 300.0),
            (131, 200.0),
            (132, 50.0),
            (24, 60.0),
            (25, 600.0),
            (26, 0.0),
        ] {
            s.set(n, v);
        }
        SimConfig {
            settings: s,
            boot_delay: Duration::from_secs(1),
            faults,
            carriage_mm: [-100.0, -100.0, -10.0],
            ..SimConfig::default()
        }
    }

    fn text(m: &mut SimulatedGrbl) -> String {
        String::from_utf8(m.take_output())
            .unwrap()
            .replace("\r\n", "\n")
    }

    fn send(m: &mut SimulatedGrbl, bytes: &str, t: f64) -> String {
        m.receive(bytes.as_bytes(), t);
        text(m)
    }

    /// Powered up at 0, booted at 1 s, homed at 2 s.
    fn homed(faults: Vec<Fault>) -> SimulatedGrbl {
        let mut m = SimulatedGrbl::new(&config(faults));
        m.power_up(0.0);
        m.advance(1.0);
        text(&mut m);
        assert_eq!(send(&mut m, "$H\n", 2.0), "");
        m.advance(100.0);
        assert_eq!(text(&mut m), "ok\n");
        m
    }

    #[test]
    fn power_up_boots_deaf_then_welcomes_locked_in_alarm() {
        let mut m = SimulatedGrbl::new(&config(vec![]));
        m.power_up(0.0);
        assert_eq!(
            send(&mut m, "$$\n?", 0.5),
            "",
            "the boot loader hears nothing"
        );
        m.advance(1.0);
        assert_eq!(
            text(&mut m),
            "\nGrbl 1.1h ['$' for help]\n[MSG:'$H'|'$X' to unlock]\n"
        );
        assert_eq!(
            send(&mut m, "?", 1.1),
            "<Alarm|MPos:0.000,0.000,0.000|FS:0,0|WCO:0.000,0.000,0.000>\n"
        );
        let listing = send(&mut m, "$$\n", 1.2);
        assert!(listing.starts_with("$0=10\n$1=255\n"), "{listing}");
        assert!(listing.contains("$130=300.000\n") && listing.ends_with("ok\n"));
        assert_eq!(send(&mut m, "$J=G53 X-1 F100\n", 1.3), "error:8\n");
        assert_eq!(send(&mut m, "G0 X-1\n", 1.3), "error:9\n");
        assert_eq!(send(&mut m, "$X\n", 1.4), "[MSG:Caution: Unlocked]\nok\n");
        assert_eq!(m.snapshot().state, SimState::Idle);
        // The count starts at 0 wherever the carriage is.
        assert_eq!(m.snapshot().carriage_mm, [-100.0, -100.0, -10.0]);
    }

    #[test]
    fn homing_answers_at_the_end_reports_nothing_meanwhile_and_parks_at_the_pull_off() {
        let mut m = SimulatedGrbl::new(&config(vec![]));
        m.power_up(0.0);
        m.advance(1.0);
        text(&mut m);
        assert_eq!(send(&mut m, "$H\n", 2.0), "");
        assert_eq!(send(&mut m, "?", 3.0), "", "no status while homing");
        // Z: 10 mm at 10 mm/s; XY: 100 mm; then 2 × 1 mm at 1 mm/s and
        // 1 mm at 10 mm/s per cycle.
        let cycle = 2.0 + 0.1;
        m.advance(2.0 + 1.0 + 10.0 + 2.0 * cycle - 0.01);
        assert_eq!(text(&mut m), "");
        m.advance(2.0 + 1.0 + 10.0 + 2.0 * cycle + 0.01);
        assert_eq!(text(&mut m), "ok\n");
        let s = m.snapshot();
        assert_eq!((s.state, s.homed), (SimState::Idle, 1));
        assert_eq!(s.reported_mm, [-1.0, -1.0, -1.0]);
        assert_eq!(s.carriage_mm, [-1.0, -1.0, -1.0]);
    }

    #[test]
    fn a_jog_moves_on_a_trapezoid_and_reports_mid_move() {
        let mut m = homed(vec![]);
        assert_eq!(
            send(&mut m, "$J=G53 G90 X-101.000 Y-1.000 F600\n", 200.0),
            "ok\n"
        );
        // 100 mm at 10 mm/s, 100 mm/s²: 10.1 s; halfway at 50 mm.
        let mid = send(&mut m, "?", 205.05);
        assert_eq!(
            mid,
            "<Jog|MPos:-51.000,-1.000,-1.000|FS:600,0|WCO:0.000,0.000,0.000>\n"
        );
        assert_eq!(send(&mut m, "?", 210.09).split('|').next(), Some("<Jog"));
        assert_eq!(
            send(&mut m, "?", 210.11),
            "<Idle|MPos:-101.000,-1.000,-1.000|FS:0,0>\n"
        );
        assert_eq!(m.snapshot().moves, 1);
    }

    #[test]
    fn soft_limits_refuse_jogs_and_alarm_on_gcode() {
        let mut m = homed(vec![]);
        assert_eq!(
            send(&mut m, "$J=G53 G90 X-301 Y-1 F600\n", 200.0),
            "error:15\n"
        );
        assert_eq!(send(&mut m, "$J=G91 Y5 F600\n", 200.0), "error:15\n");
        assert_eq!(send(&mut m, "$J=G53 X-2 S100 F600\n", 200.0), "error:16\n");
        assert_eq!(send(&mut m, "$J=G53 X-2\n", 200.0), "error:22\n");
        assert_eq!(m.snapshot().moves, 0);
        assert_eq!(
            send(&mut m, "G0 X-400\n", 201.0),
            "ALARM:2\n[MSG:Reset to continue]\n"
        );
        assert_eq!(send(&mut m, "?$X\n", 202.0), "", "deaf until reset");
        assert_eq!(
            send(&mut m, "\x18", 203.0),
            "\nGrbl 1.1h ['$' for help]\n[MSG:'$H'|'$X' to unlock]\n"
        );
        assert_eq!(send(&mut m, "?", 203.0).split('|').next(), Some("<Alarm"));
    }

    #[test]
    fn a_hard_limit_at_move_n_stops_dead_and_only_ctrl_x_is_heard() {
        let mut m = homed(vec![Fault::HardLimitAtMove(2)]);
        assert_eq!(send(&mut m, "$J=G53 X-11 F600\n", 200.0), "ok\n");
        m.advance(210.0);
        assert_eq!(send(&mut m, "$J=G53 X-111 F600\n", 210.0), "ok\n");
        m.advance(215.0);
        assert_eq!(text(&mut m), "", "halfway is at 215.05");
        m.advance(215.1);
        assert_eq!(text(&mut m), "ALARM:1\n[MSG:Reset to continue]\n");
        let s = m.snapshot();
        assert!(s.critical && s.state == SimState::Alarm);
        assert!((s.reported_mm[0] + 61.0).abs() < 0.02, "{s:?}");
        assert_eq!(send(&mut m, "?$H\n", 216.0), "");
        assert_eq!(
            send(&mut m, "\x18", 217.0),
            "\nGrbl 1.1h ['$' for help]\n[MSG:'$H'|'$X' to unlock]\n"
        );
        assert_eq!(send(&mut m, "$H\n", 218.0), "");
        m.advance(400.0);
        assert_eq!(text(&mut m), "ok\n");
    }

    #[test]
    fn a_silent_reset_at_move_n_loses_the_count_not_the_carriage() {
        let mut m = homed(vec![Fault::SilentResetAtMove(1)]);
        assert_eq!(send(&mut m, "$J=G53 X-101 F600\n", 200.0), "ok\n");
        m.advance(205.05);
        assert_eq!(text(&mut m), "", "booting");
        m.advance(206.1);
        assert_eq!(
            text(&mut m),
            "\nGrbl 1.1h ['$' for help]\n[MSG:'$H'|'$X' to unlock]\n"
        );
        let s = m.snapshot();
        assert_eq!(s.reported_mm, [0.0; 3]);
        assert!((s.carriage_mm[0] + 51.0).abs() < 1e-6, "{s:?}");
        assert_eq!(s.resets, 2);
    }

    #[test]
    fn lost_steps_show_only_in_the_carriage_until_homing() {
        let mut m = homed(vec![Fault::LostStepsAtMove(1, [0.5, 0.0])]);
        assert_eq!(send(&mut m, "$J=G53 X-101 F600\n", 200.0), "ok\n");
        m.advance(220.0);
        let s = m.snapshot();
        assert_eq!(s.reported_mm[0], -101.0);
        assert!((s.carriage_mm[0] + 100.5).abs() < 1e-9);
        assert_eq!(send(&mut m, "$H\n", 221.0), "");
        m.advance(400.0);
        assert_eq!(text(&mut m), "ok\n");
        let s = m.snapshot();
        assert_eq!(s.carriage_mm, s.reported_mm);
    }

    #[test]
    fn with_hard_limits_a_carriage_that_drifted_hits_the_switch() {
        let mut m = homed(vec![Fault::LostStepsAtMove(1, [2.0, 0.0])]);
        assert_eq!(send(&mut m, "$J=G53 X-51 F600\n", 200.0), "ok\n");
        m.advance(210.0);
        // Back to the parked count -1: the carriage would be at +1.
        assert_eq!(send(&mut m, "$J=G53 X-1 F600\n", 210.0), "ok\n");
        m.advance(230.0);
        assert_eq!(text(&mut m), "ALARM:1\n[MSG:Reset to continue]\n");
        assert!((m.snapshot().carriage_mm[0]).abs() < 1e-3);
    }

    #[test]
    fn feed_hold_holds_gcode_and_cancels_a_jog() {
        let mut m = homed(vec![]);
        assert_eq!(send(&mut m, "G1 G53 X-101 F600\n", 200.0), "ok\n");
        assert_eq!(send(&mut m, "!", 205.0), "");
        assert_eq!(send(&mut m, "?", 205.05).split('|').next(), Some("<Hold:1"));
        let held = send(&mut m, "?", 206.0);
        // At 10 mm/s, 49.5 mm in; braking at 100 mm/s² adds 0.5 mm.
        assert!(held.starts_with("<Hold:0|MPos:-51.000,"), "{held}");
        assert_eq!(send(&mut m, "~", 207.0), "");
        assert_eq!(send(&mut m, "?", 207.5).split('|').next(), Some("<Run"));
        m.advance(300.0);
        assert_eq!(m.snapshot().reported_mm[0], -101.0);
        assert_eq!(m.snapshot().state, SimState::Idle);

        assert_eq!(send(&mut m, "$J=G53 X-201 F600\n", 300.0), "ok\n");
        assert_eq!(send(&mut m, "$J=G53 X-251 F600\n", 300.0), "ok\n");
        assert_eq!(send(&mut m, "\u{85}", 305.0), "");
        m.advance(306.0);
        let s = m.snapshot();
        assert_eq!(s.state, SimState::Idle);
        assert!((s.reported_mm[0] + 151.0).abs() < 0.01, "{s:?}");
        m.advance(400.0);
        assert_eq!(
            m.snapshot().reported_mm,
            s.reported_mm,
            "the queued jog is gone"
        );
    }

    #[test]
    fn ctrl_x_in_motion_is_alarm_3() {
        let mut m = homed(vec![]);
        assert_eq!(send(&mut m, "$J=G53 X-101 F600\n", 200.0), "ok\n");
        assert_eq!(
            send(&mut m, "\x18", 201.0),
            "ALARM:3\n\nGrbl 1.1h ['$' for help]\n[MSG:'$H'|'$X' to unlock]\n"
        );
    }

    #[test]
    fn long_lines_are_error_11_and_a_flood_overflows_the_receive_buffer() {
        let mut m = homed(vec![]);
        let long = format!("$J=G53 X-1.{} F600\n", "0".repeat(80));
        assert_eq!(send(&mut m, &long, 200.0), "error:11\n");
        // Spaces do not count: 79 characters after removing them are fine.
        let spaced = format!("G0 X-1.{}\n", " 0".repeat(72));
        assert_eq!(send(&mut m, &spaced, 200.0), "ok\n");
        m.advance(210.0);
        // 25 jogs at once: 15 fill the planner, the 16th waits for room,
        // the next 128 bytes wait in the receive buffer, the rest is lost.
        let jogs: String = (0..25)
            .map(|i| format!("$J=G53 X-{}.000 Y-1.000 F600\n", 2 + i))
            .collect();
        let out = send(&mut m, &jogs, 210.0);
        assert_eq!(out.matches("ok").count(), PLANNER_BLOCKS);
        assert!(m.snapshot().dropped > 0);
    }

    #[test]
    fn failed_homing_is_alarm_9_then_grbl_resets_itself() {
        let mut m = SimulatedGrbl::new(&config(vec![Fault::NoHomeSwitches]));
        m.power_up(0.0);
        m.advance(1.0);
        text(&mut m);
        assert_eq!(send(&mut m, "$H\n", 2.0), "");
        m.advance(100.0);
        assert_eq!(
            text(&mut m),
            "ALARM:9\nok\n\nGrbl 1.1h ['$' for help]\n[MSG:'$H'|'$X' to unlock]\n"
        );
    }

    #[test]
    fn faults_parse_and_print() {
        for s in [
            "hard-limit@3",
            "reset@1",
            "unplug@7",
            "lost-steps@2:0.5:-1",
            "hold@4",
            "mute@5",
            "no-home-switches",
        ] {
            let f: Fault = s.parse().unwrap();
            assert_eq!(f.to_string(), s);
        }
        for bad in [
            "",
            "alarm@1",
            "reset@0",
            "reset@x",
            "lost-steps@1:1",
            "hold@1:2",
        ] {
            assert!(bad.parse::<Fault>().is_err(), "{bad}");
        }
    }
}
