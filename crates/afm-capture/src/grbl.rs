//! A turntable on the X axis of a GRBL 1.1 controller.
//!
//! # Byte exchange implemented
//!
//! Serial: 115200 baud 8N1 by default. Lines sent end with LF; GRBL's lines end with CR LF.
//! Degrees per axis unit come from the user (`deg_per_unit`): GRBL only knows "mm".
//!
//! | step | host sends | controller replies | meaning |
//! |------|------------|--------------------|---------|
//! | open | 0x18 (Ctrl-X, no LF) | `Grbl 1.1h ['$' for help]` (after a blank line), maybe `[MSG:'$H'\|'$X' to unlock]` | soft reset, wait for the banner |
//! |      | `$$`       | `$100=80.000` ... then `ok` | settings: `$100` steps/unit (resolution), `$20` soft limits, `$130` X travel, `$22` homing |
//! |      | `?` (no LF) | `<Idle\|MPos:12.000,0.000,0.000\|FS:0,0>` | real-time status |
//! | move | `G53 G0 X<units>` (or `G53 G1 X<units> F<units/min>` with a feed set) | `ok` (queued) | absolute move in machine coordinates |
//! | wait | `G4 P0`    | `ok` once the planner is empty | zero dwell = synchronise |
//! | read | `?`        | `<Idle\|MPos:...>` | the pose is MPos X times `deg_per_unit` |
//! | home | 0x18, then `$H` | banner, then `ok` after the cycle | reset (clears a limit lock), home |
//! | unlock | `$X`     | `[MSG:Caution: Unlocked]`, `ok` | leave alarm without homing |
//!
//! Why `G53` rather than plain `G90 G0`: status reports give machine positions (MPos), while
//! `G90` targets are in the active work coordinate system (G54 plus offsets the user may have
//! set); `G53` makes the target and the reported pose the same coordinate, so no work offset
//! can silently shift the angles. A status report with only `WPos` (`$10=0`) is refused for the
//! same reason.
//!
//! `error:N` becomes [`Error::Refused`] with the code's meaning; `ALARM:1`/`ALARM:2`
//! (hard/soft limit, any time) become [`Error::LimitHit`], other `ALARM:N` and a status of
//! `Alarm` become [`Error::Alarm`]. Lines that arrived between commands (a late `ok` after a
//! timeout, an `ALARM:`) are read before the next command is sent. The pose is forgotten when
//! a move is sent and after every error; only an `Idle` status report sets it again.

use std::time::{Duration, Instant};

use serialport::{DataBits, FlowControl, Parity, SerialPort, StopBits};

use crate::link::Link;
use crate::stage::{Angles, Axes, Limits, Resolution, RotationStage};
use crate::{Error, Result};

/// Default baud rate of GRBL 1.1.
pub const DEFAULT_BAUD: u32 = 115_200;

/// Options of the GRBL backend.
#[derive(Clone, Debug)]
pub struct GrblOptions {
    /// Degrees of table rotation per GRBL unit of X (set by how `$100` was configured).
    pub deg_per_unit: f64,
    /// Table speed for moves (`G1 F`); `None` moves at the `$110` rate with `G0`.
    pub feed_deg_per_s: Option<f64>,
    /// How long to wait for a reply other than `G4 P0`/`$H`.
    pub reply_timeout: Duration,
    /// How long to wait for the banner after a reset (an Arduino also reboots on open).
    pub startup_timeout: Duration,
}

impl Default for GrblOptions {
    fn default() -> Self {
        GrblOptions {
            deg_per_unit: 1.0,
            feed_deg_per_s: None,
            reply_timeout: Duration::from_secs(1),
            startup_timeout: Duration::from_millis(2500),
        }
    }
}

/// A connected GRBL turntable.
pub struct Grbl {
    link: Link,
    opts: GrblOptions,
    steps_per_unit: f64,
    /// Soft-limit travel in units, `(min, max)`, when `$20=1`.
    travel: Option<(f64, f64)>,
    known: Option<Angles>,
    /// Whether the controller is in an alarm state (refuses motion).
    alarm: bool,
}

/// A parsed status report.
#[derive(Clone, Debug, PartialEq)]
struct Status {
    state: String,
    mpos_x: f64,
}

/// Meaning of GRBL 1.1 `error:N` codes (from the GRBL 1.1 interface documentation).
pub fn error_meaning(code: u32) -> &'static str {
    match code {
        1 => "G-code words consist of a letter and a value; letter was not found",
        2 => "numeric value format is not valid or missing an expected value",
        3 => "'$' system command was not recognized or supported",
        4 => "negative value received for an expected positive value",
        5 => "homing cycle is not enabled via settings",
        8 => "'$' command cannot be used unless Grbl is IDLE",
        9 => "G-code locked out during alarm or jog state",
        10 => "soft limits cannot be enabled without homing also enabled",
        11 => "max characters per line exceeded",
        15 => "jog target exceeds machine travel",
        20 => "unsupported or invalid g-code command",
        21 => "more than one g-code command from the same modal group",
        22 => "feed rate has not yet been set or is undefined",
        24 => "two G-code commands that both require XYZ axis words were detected",
        26 => "no axis words found in block for G-code command that requires them",
        30 => "G53 only allowed with G0 and G1 motion modes",
        33 => "motion command has an invalid target",
        _ => "see the GRBL 1.1 error code list",
    }
}

/// Meaning of GRBL 1.1 `ALARM:N` codes.
pub fn alarm_meaning(code: u32) -> &'static str {
    match code {
        1 => "hard limit triggered; machine position is likely lost",
        2 => "soft limit: motion target exceeds machine travel",
        3 => "reset while in motion; machine position is likely lost",
        4 | 5 => "probe fail",
        6 => "homing fail: reset during active homing cycle",
        7 => "homing fail: safety door opened during homing",
        8 => "homing fail: cycle failed to clear limit switch when pulling off",
        9 => "homing fail: could not find limit switch within search distance",
        _ => "unknown alarm",
    }
}

impl Grbl {
    /// Opens `path` at `baud` 8N1 and initialises the controller (see the module docs).
    pub fn open(path: &str, baud: u32, opts: GrblOptions) -> Result<Self> {
        let port = serialport::new(path, baud)
            .data_bits(DataBits::Eight)
            .parity(Parity::None)
            .stop_bits(StopBits::One)
            .flow_control(FlowControl::None)
            .timeout(opts.reply_timeout)
            .open()
            .map_err(|source| Error::Open {
                port: path.to_string(),
                source,
            })?;
        Self::from_port(port, path, opts)
    }

    /// Initialises a controller on an already open port (a pty in tests).
    pub fn from_port(
        port: Box<dyn SerialPort>,
        name: impl Into<String>,
        opts: GrblOptions,
    ) -> Result<Self> {
        let name = name.into();
        if !(opts.deg_per_unit.is_finite() && opts.deg_per_unit != 0.0) {
            return Err(Error::Spec {
                spec: name,
                what: format!(
                    "deg_per_unit must be finite and nonzero, got {}",
                    opts.deg_per_unit
                ),
            });
        }
        let mut g = Grbl {
            link: Link::new(port, name),
            opts,
            steps_per_unit: 0.0,
            travel: None,
            known: None,
            alarm: false,
        };
        g.reset()?;
        let mut settings = std::collections::HashMap::new();
        for line in g.command("$$", g.opts.reply_timeout)? {
            if let Some((k, v)) = line.strip_prefix('$').and_then(|l| l.split_once('=')) {
                if let (Ok(k), Ok(v)) = (k.parse::<u32>(), v.trim().parse::<f64>()) {
                    settings.insert(k, v);
                }
            }
        }
        g.steps_per_unit = match settings.get(&100) {
            Some(&s) if s > 0.0 => s,
            _ => return Err(g.link.garbage("$$", b"(no positive $100 in the settings)")),
        };
        if settings.get(&20) == Some(&1.0) {
            // With soft limits GRBL's machine space is [-$130, 0] after homing.
            g.travel = settings.get(&130).map(|&t| (-t, 0.0));
        }
        // Alarm at start-up (homing enabled) is not an error: the pose is simply unknown.
        match g.angles() {
            Ok(_) | Err(Error::Alarm { .. }) => Ok(g),
            Err(e) => Err(e),
        }
    }

    /// Soft reset (Ctrl-X) and wait for the banner. Clears a hard-limit lock; GRBL keeps its
    /// position over a reset only if it was not moving (else it raises `ALARM:3`).
    pub fn reset(&mut self) -> Result<()> {
        self.known = None;
        let cmd = "^X (soft reset)";
        self.link.drain_lines(cmd)?;
        self.link.discard_pending();
        self.link.send(&[0x18], cmd)?;
        let timeout = self.opts.startup_timeout;
        let deadline = Instant::now() + timeout;
        let mut noise = None;
        loop {
            match self.link.read_line(deadline, cmd, timeout) {
                Ok(line) if line.starts_with(b"Grbl ") => return Ok(()),
                Ok(_) => {}
                // A rebooting Arduino may print noise first; only report it if no banner came.
                Err(e @ Error::Garbage { .. }) => noise = Some(e),
                Err(e @ Error::Timeout { .. }) => return Err(noise.unwrap_or(e)),
                Err(e) => return Err(e),
            }
        }
    }

    /// Leaves the alarm state without homing (`$X`); the pose is re-queried.
    pub fn unlock(&mut self) -> Result<Angles> {
        self.command("$X", self.opts.reply_timeout)?;
        self.alarm = false;
        self.angles()
    }

    fn alarm_error(&mut self, code: u32, command: &str) -> Error {
        self.alarm = true;
        self.known = None;
        let port = self.link.name().to_string();
        match code {
            1 | 2 => Error::LimitHit {
                port,
                axis: format!(
                    "X ({} limit, ALARM:{code})",
                    if code == 1 { "hard" } else { "soft" }
                ),
                command: command.to_string(),
            },
            _ => Error::Alarm {
                port,
                what: format!("ALARM:{code}, {}, during {command:?}", alarm_meaning(code)),
            },
        }
    }

    /// Lines that arrived since the last command: stale `ok`s are dropped, alarms raised.
    fn drain(&mut self, command: &str) -> Result<()> {
        for line in self.link.drain_lines(command)? {
            if let Some(code) = alarm_code(&line) {
                return Err(self.alarm_error(code, command));
            }
        }
        Ok(())
    }

    /// Sends `line` + LF and collects the lines before its `ok`.
    fn command(&mut self, line: &str, timeout: Duration) -> Result<Vec<String>> {
        let r = self.exchange(line, timeout);
        if r.is_err() {
            self.known = None;
        }
        r
    }

    fn exchange(&mut self, line: &str, timeout: Duration) -> Result<Vec<String>> {
        self.drain(line)?;
        self.link.send(format!("{line}\n").as_bytes(), line)?;
        let deadline = Instant::now() + timeout;
        let mut info = Vec::new();
        loop {
            let reply = self.link.read_line(deadline, line, timeout)?;
            if reply == b"ok" {
                return Ok(info);
            }
            if let Some(code) = reply.strip_prefix(b"error:") {
                let code = std::str::from_utf8(code).ok().and_then(|c| c.parse().ok());
                let Some(code) = code else {
                    return Err(self.link.garbage(line, &reply));
                };
                return Err(Error::Refused {
                    port: self.link.name().to_string(),
                    command: line.to_string(),
                    message: format!("error:{code} ({})", error_meaning(code)),
                });
            }
            if let Some(code) = alarm_code(&reply) {
                return Err(self.alarm_error(code, line));
            }
            if reply.starts_with(b"Grbl ") {
                self.alarm = true;
                return Err(Error::Alarm {
                    port: self.link.name().to_string(),
                    what: format!("controller reset unexpectedly during {line:?}"),
                });
            }
            match reply.first() {
                None => {}
                Some(b'[' | b'$' | b'<') => info.push(String::from_utf8_lossy(&reply).into_owned()),
                Some(_) => return Err(self.link.garbage(line, &reply)),
            }
        }
    }

    fn status(&mut self) -> Result<Status> {
        let cmd = "?";
        self.drain(cmd)?;
        self.link.send(b"?", cmd)?;
        let timeout = self.opts.reply_timeout;
        let deadline = Instant::now() + timeout;
        loop {
            let reply = self.link.read_line(deadline, cmd, timeout)?;
            if let Some(code) = alarm_code(&reply) {
                return Err(self.alarm_error(code, cmd));
            }
            match reply.first() {
                Some(b'<') => {
                    return parse_status(&reply).ok_or_else(|| self.link.garbage(cmd, &reply))
                }
                // A late `ok` or a message: not the report.
                None | Some(b'[') => {}
                _ if reply == b"ok" => {}
                _ => return Err(self.link.garbage(cmd, &reply)),
            }
        }
    }
}

fn alarm_code(line: &[u8]) -> Option<u32> {
    let code = line.strip_prefix(b"ALARM:")?;
    std::str::from_utf8(code).ok()?.trim().parse().ok()
}

/// Parses `<State|MPos:x,y,z|...>`; `None` if it is not one (or lacks MPos).
fn parse_status(line: &[u8]) -> Option<Status> {
    let text = std::str::from_utf8(line).ok()?;
    let inner = text.strip_prefix('<')?.strip_suffix('>')?;
    let mut fields = inner.split('|');
    let state = fields.next()?.to_string();
    let mpos = fields.find_map(|f| f.strip_prefix("MPos:"))?;
    let mpos_x = mpos.split(',').next()?.trim().parse().ok()?;
    Some(Status { state, mpos_x })
}

impl RotationStage for Grbl {
    fn port(&self) -> &str {
        self.link.name()
    }

    fn axes(&self) -> Axes {
        Axes::Pan
    }

    fn limits(&self) -> Limits {
        let d = self.opts.deg_per_unit;
        let pan_deg = match self.travel {
            Some((lo, hi)) => {
                let (a, b) = (lo * d, hi * d);
                (a.min(b), a.max(b))
            }
            None => (f64::NEG_INFINITY, f64::INFINITY),
        };
        Limits {
            pan_deg,
            tilt_deg: None,
        }
    }

    fn resolution(&self) -> Resolution {
        Resolution {
            pan_deg: self.opts.deg_per_unit.abs() / self.steps_per_unit,
            tilt_deg: None,
        }
    }

    fn move_to(&mut self, target: Angles) -> Result<()> {
        self.limits().check(self.link.name(), &target)?;
        if self.alarm {
            return Err(Error::Alarm {
                port: self.link.name().to_string(),
                what: "the controller is locked".into(),
            });
        }
        self.known = None;
        let units = target.pan_deg / self.opts.deg_per_unit;
        let line = match self.opts.feed_deg_per_s {
            Some(f) => format!(
                "G53 G1 X{units:.4} F{:.3}",
                f.abs() * 60.0 / self.opts.deg_per_unit.abs()
            ),
            None => format!("G53 G0 X{units:.4}"),
        };
        self.command(&line, self.opts.reply_timeout).map(drop)
    }

    fn wait_idle(&mut self, timeout: Duration) -> Result<()> {
        self.command("G4 P0", timeout).map(drop)
    }

    fn angles(&mut self) -> Result<Angles> {
        self.known = None;
        let s = match self.status() {
            Ok(s) => s,
            Err(e) => {
                self.known = None;
                return Err(e);
            }
        };
        if s.state.starts_with("Alarm") {
            self.alarm = true;
            return Err(Error::Alarm {
                port: self.link.name().to_string(),
                what: "status reports <Alarm|...>, position not trusted".into(),
            });
        }
        let a = Angles::pan(s.mpos_x * self.opts.deg_per_unit);
        // A pose is only known at rest; while running it is a snapshot.
        if s.state == "Idle" {
            self.known = Some(a);
        }
        Ok(a)
    }

    fn last_angles(&self) -> Option<Angles> {
        self.known
    }

    /// Later moves use `G1` with this feed (GRBL caps it at the `$110` rate).
    fn set_speed(&mut self, deg_per_s: f64) -> Result<()> {
        if !(deg_per_s.is_finite() && deg_per_s > 0.0) {
            return Err(Error::Invalid(format!(
                "{}: speed must be positive, got {deg_per_s} deg/s",
                self.link.name()
            )));
        }
        self.opts.feed_deg_per_s = Some(deg_per_s);
        Ok(())
    }

    fn home(&mut self, timeout: Duration) -> Result<Angles> {
        self.reset()?;
        self.command("$H", timeout)?;
        self.alarm = false;
        self.angles()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::emulator::grbl::{start, GrblConfig};
    use crate::emulator::{Emulator, Fault};

    fn connect(cfg: GrblConfig, deg_per_unit: f64) -> (Emulator, Grbl) {
        let (emu, port) = start(cfg).unwrap();
        let name = emu.port_name().to_string();
        let opts = GrblOptions {
            deg_per_unit,
            reply_timeout: Duration::from_millis(300),
            startup_timeout: Duration::from_millis(500),
            ..GrblOptions::default()
        };
        let g = Grbl::from_port(Box::new(port), name, opts).unwrap();
        (emu, g)
    }

    #[test]
    fn status_reports_parse() {
        let s = parse_status(b"<Idle|MPos:12.500,0.000,0.000|FS:0,0>").unwrap();
        assert_eq!((s.state.as_str(), s.mpos_x), ("Idle", 12.5));
        assert_eq!(parse_status(b"<Idle|WPos:1.000,0.000,0.000>"), None);
        assert_eq!(parse_status(b"Idle|MPos:1,2,3"), None);
    }

    #[test]
    fn grbl_move_waits_on_dwell_and_reads_mpos() {
        let (emu, mut g) = connect(GrblConfig::default(), 2.0);
        assert_eq!(emu.received(), ["^X", "$$", "?"]);
        assert_eq!(g.resolution().pan_deg, 2.0 / 80.0);
        assert_eq!(g.last_angles(), Some(Angles::pan(0.0)));
        g.move_to(Angles::pan(30.0)).unwrap();
        assert_eq!(g.last_angles(), None);
        let t = Instant::now();
        g.wait_idle(Duration::from_secs(2)).unwrap();
        // 15 units at 200 units/s: 75 ms.
        assert!(
            t.elapsed() >= Duration::from_millis(55),
            "{:?}",
            t.elapsed()
        );
        assert_eq!(g.angles().unwrap(), Angles::pan(30.0));
        assert!(emu.received().ends_with(&[
            "G53 G0 X15.0000".to_string(),
            "G4 P0".into(),
            "?".into()
        ]));
        let e = g.move_to(Angles::new(0.0, 3.0)).unwrap_err();
        assert!(matches!(e, Error::OutOfRange { .. }), "{e}");
    }

    #[test]
    fn grbl_error_reply_names_code_and_meaning() {
        let (emu, mut g) = connect(GrblConfig::default(), 1.0);
        emu.inject("G53", Fault::Refuse("20".into()));
        let e = g.move_to(Angles::pan(5.0)).unwrap_err().to_string();
        assert!(
            e.contains("error:20") && e.contains("unsupported") && e.contains("G53 G0 X5.0000"),
            "{e}"
        );
        assert_eq!(g.last_angles(), None);
        // Homing disabled: $H is refused with error:5.
        let e = g.home(Duration::from_secs(1)).unwrap_err().to_string();
        assert!(e.contains("error:5") && e.contains("homing"), "{e}");
    }

    #[test]
    fn grbl_homing_enabled_starts_locked_and_homes() {
        let cfg = GrblConfig {
            homing: true,
            start: 7.0,
            ..GrblConfig::default()
        };
        let (_emu, mut g) = connect(cfg, 1.0);
        assert_eq!(g.last_angles(), None, "alarm at start-up: pose unknown");
        let e = g.move_to(Angles::pan(1.0)).unwrap_err();
        assert!(matches!(e, Error::Alarm { .. }), "{e}");
        assert_eq!(g.home(Duration::from_secs(1)).unwrap(), Angles::pan(0.0));
        g.move_to(Angles::pan(3.0)).unwrap();
        g.wait_idle(Duration::from_secs(1)).unwrap();
        assert_eq!(g.angles().unwrap(), Angles::pan(3.0));
    }

    #[test]
    fn grbl_limit_alarm_mid_move_loses_pose_until_homed() {
        let cfg = GrblConfig {
            homing: true,
            ..GrblConfig::default()
        };
        let (emu, mut g) = connect(cfg, 1.0);
        g.home(Duration::from_secs(1)).unwrap();
        emu.inject("G53", Fault::LimitHitMidMove);
        g.move_to(Angles::pan(20.0)).unwrap();
        let e = g.wait_idle(Duration::from_secs(1)).unwrap_err();
        let s = e.to_string();
        assert!(
            matches!(e, Error::LimitHit { .. }) && s.contains("ALARM:1") && s.contains("G4 P0"),
            "{s}"
        );
        assert_eq!(g.last_angles(), None);
        let e = g.angles().unwrap_err();
        assert!(matches!(e, Error::Alarm { .. }), "{e}");
        assert_eq!(g.home(Duration::from_secs(1)).unwrap(), Angles::pan(0.0));
    }

    #[test]
    fn grbl_timeout_garbage_and_vanish_name_port_and_command() {
        let (emu, mut g) = connect(GrblConfig::default(), 1.0);
        emu.inject("G4", Fault::Silent);
        g.move_to(Angles::pan(2.0)).unwrap();
        let e = g.wait_idle(Duration::from_millis(200)).unwrap_err();
        let s = e.to_string();
        assert!(
            matches!(e, Error::Timeout { .. })
                && s.contains("G4 P0")
                && s.contains(emu.port_name()),
            "{s}"
        );
        assert_eq!(g.angles().unwrap(), Angles::pan(2.0));

        emu.inject("?", Fault::Garbage(b"<Idle|\xc3\x28>\r\n".to_vec()));
        let e = g.angles().unwrap_err().to_string();
        assert!(e.contains("c3 28") && e.contains("\"?\""), "{e}");
        assert_eq!(g.last_angles(), None);
        assert_eq!(g.angles().unwrap(), Angles::pan(2.0));

        emu.inject("G4", Fault::Vanish);
        g.move_to(Angles::pan(4.0)).unwrap();
        let e = g.wait_idle(Duration::from_secs(1)).unwrap_err();
        let s = e.to_string();
        assert!(
            matches!(e, Error::Io { .. } | Error::Disconnected { .. })
                && s.contains(emu.port_name()),
            "{s}"
        );
        assert_eq!(g.last_angles(), None);
    }
}
