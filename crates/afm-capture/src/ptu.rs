//! Directed Perception PTU-D46 pan-tilt unit over its ASCII protocol.
//!
//! # Byte exchange implemented
//!
//! Serial: 9600 baud 8N1, no flow control (the unit's default; another rate can be given in
//! the port spec). Every command is sent as ASCII followed by one space (the manual accepts
//! a space or CR as delimiter; a space keeps logs on one line). Replies are lines ended by
//! CR LF; a bare LF is accepted. `<n>` is a signed decimal step count.
//!
//! | step | host sends | unit replies (terse, echo off) | meaning |
//! |------|------------|--------------------------------|---------|
//! | open | `FT `      | `*`                            | terse feedback |
//! |      | `ED `      | `*`                            | echo disable |
//! |      | `PR `, `TR ` | `* 185.1428`                 | arc-seconds per step |
//! |      | `PN `, `PX `, `TN `, `TX ` | `* -3090`      | min/max position in steps |
//! |      | `PP `, `TP ` | `* <n>`                      | current position |
//! | move | `PP<n> `, `TP<n> ` | `*`                    | absolute move, immediate mode |
//! | wait | `A `       | `*` once both axes stopped     | await completion |
//! | home | `R `       | `*` after recalibration        | reset; followed by `A `, `PP `, `TP ` |
//! | speed | `PS<n> `, `TS<n> ` | `*`                   | target speed, positions per second (continuous capture) |
//!
//! Failure replies are `! <message>` (e.g. `! Maximum allowable Pan position is 3090`) and
//! become [`Error::Refused`] with the message. The unit starts in verbose mode with echo on,
//! so the replies to `FT`/`ED` may be preceded by the echoed command (`FT * ...`); a leading
//! echo of the command just sent is skipped. The asynchronous limit reports `!P` / `!T`
//! (pan / tilt limit hit; `!D` cable disconnect) come without a line end and so prefix the
//! next line (`!P*`); they are recognised by a letter right after the `!`, whereas error
//! messages have a space there. A limit report during any command other than `R` (whose
//! recalibration runs into the limits on purpose) is [`Error::LimitHit`]. Reports that
//! arrived between commands are read before the next command is sent.
//!
//! The pose is forgotten when a move is sent and after every error; only a successful
//! `PP `/`TP ` query sets it again.

use std::time::{Duration, Instant};

use serialport::{DataBits, FlowControl, Parity, SerialPort, StopBits};

use crate::link::Link;
use crate::stage::{Angles, Axes, Limits, Resolution, RotationStage};
use crate::{Error, Result};

/// Default baud rate of the unit.
pub const DEFAULT_BAUD: u32 = 9600;

/// Options of the PTU backend.
#[derive(Clone, Debug)]
pub struct PtuOptions {
    /// How long to wait for the reply to a command other than `A`/`R`.
    pub reply_timeout: Duration,
}

impl Default for PtuOptions {
    fn default() -> Self {
        PtuOptions {
            reply_timeout: Duration::from_secs(1),
        }
    }
}

/// A connected PTU-D46.
pub struct PtuD46 {
    link: Link,
    opts: PtuOptions,
    /// Arc-seconds per step, pan and tilt.
    res_arcsec: [f64; 2],
    /// `(min, max)` steps, pan and tilt.
    limit_steps: [(i64, i64); 2],
    known: Option<Angles>,
}

/// What one reply line said, once echo and asynchronous reports are stripped.
enum Reply {
    Ok(String),
    Refused(String),
}

impl PtuD46 {
    /// Opens `path` at `baud` 8N1 and initialises the unit (see the module docs).
    pub fn open(path: &str, baud: u32, opts: PtuOptions) -> Result<Self> {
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

    /// Initialises a unit on an already open port (a pty in tests); `name` is used in errors.
    pub fn from_port(
        port: Box<dyn SerialPort>,
        name: impl Into<String>,
        opts: PtuOptions,
    ) -> Result<Self> {
        let mut ptu = PtuD46 {
            link: Link::new(port, name.into()),
            opts,
            res_arcsec: [0.0; 2],
            limit_steps: [(0, 0); 2],
            known: None,
        };
        ptu.link.drain_lines("(open)")?;
        ptu.link.discard_pending();
        ptu.command("FT")?;
        ptu.command("ED")?;
        for (i, cmd) in ["PR", "TR"].into_iter().enumerate() {
            let r: f64 = ptu.query(cmd)?;
            if !(r.is_finite() && r > 0.0) {
                return Err(ptu.link.garbage(cmd, r.to_string().as_bytes()));
            }
            ptu.res_arcsec[i] = r;
        }
        for (i, [lo, hi]) in [["PN", "PX"], ["TN", "TX"]].into_iter().enumerate() {
            ptu.limit_steps[i] = (ptu.query(lo)?, ptu.query(hi)?);
        }
        ptu.angles()?;
        Ok(ptu)
    }

    /// Sends `cmd` and returns the text after `*`, waiting `reply_timeout`.
    fn command(&mut self, cmd: &str) -> Result<String> {
        let t = self.opts.reply_timeout;
        self.command_with(cmd, t, false)
    }

    /// Sends `cmd`, waits `timeout` for its reply; on any failure the pose becomes unknown.
    fn command_with(
        &mut self,
        cmd: &str,
        timeout: Duration,
        limits_expected: bool,
    ) -> Result<String> {
        let r = self.exchange(cmd, timeout, limits_expected);
        if r.is_err() {
            self.known = None;
        }
        r
    }

    fn exchange(&mut self, cmd: &str, timeout: Duration, limits_expected: bool) -> Result<String> {
        // Reports and stale replies (e.g. the `*` of an `A` that timed out) that arrived
        // since the last command must not be taken for this command's reply.
        let mut limit_hit: Option<char> = None;
        for line in self.link.drain_lines(cmd)? {
            let (_, hits) = strip_reports(&line);
            limit_hit = limit_hit.or(hits);
        }
        let mut wire = cmd.as_bytes().to_vec();
        wire.push(b' ');
        self.link.send(&wire, cmd)?;
        let deadline = Instant::now() + timeout;
        let reply = loop {
            let line = self.link.read_line(deadline, cmd, timeout)?;
            let (rest, hits) = strip_reports(&line);
            limit_hit = limit_hit.or(hits);
            let rest = strip_echo(rest, cmd);
            match rest.first() {
                None => continue,
                Some(b'*') => break Reply::Ok(text(&rest[1..])),
                Some(b'!') => break Reply::Refused(text(&rest[1..])),
                Some(_) => return Err(self.link.garbage(cmd, &line)),
            }
        };
        if let (Some(axis), false) = (limit_hit, limits_expected) {
            return Err(Error::LimitHit {
                port: self.link.name().to_string(),
                axis: match axis {
                    'P' => "pan".into(),
                    'T' => "tilt".into(),
                    _ => "cable (!D)".into(),
                },
                command: cmd.to_string(),
            });
        }
        match reply {
            Reply::Ok(v) => Ok(v),
            Reply::Refused(message) => Err(Error::Refused {
                port: self.link.name().to_string(),
                command: cmd.to_string(),
                message,
            }),
        }
    }

    /// A command whose `*` reply carries a number.
    fn query<T: std::str::FromStr>(&mut self, cmd: &str) -> Result<T> {
        let v = self.command(cmd)?;
        v.parse().map_err(|_| {
            self.known = None;
            self.link.garbage(cmd, format!("* {v}").as_bytes())
        })
    }

    fn deg(&self, axis: usize, steps: i64) -> f64 {
        steps as f64 * self.res_arcsec[axis] / 3600.0
    }

    fn steps(&self, axis: usize, deg: f64) -> i64 {
        (deg * 3600.0 / self.res_arcsec[axis]).round() as i64
    }
}

/// Removes asynchronous `!P`/`!T`/`!D` reports from the start of a line; returns the rest and
/// the first axis reported.
fn strip_reports(mut line: &[u8]) -> (&[u8], Option<char>) {
    let mut hit = None;
    while let [b'!', a @ (b'P' | b'T' | b'D'), rest @ ..] = line {
        if rest.first().is_some_and(|c| c.is_ascii_alphabetic()) {
            break;
        }
        hit = hit.or(Some(*a as char));
        line = rest;
    }
    (line, hit)
}

/// Skips an echo of `cmd` (and the spaces after it) at the start of a line.
fn strip_echo<'a>(line: &'a [u8], cmd: &str) -> &'a [u8] {
    let c = cmd.as_bytes();
    let rest = if line.len() >= c.len() && line[..c.len()].eq_ignore_ascii_case(c) {
        &line[c.len()..]
    } else {
        line
    };
    rest.trim_ascii_start()
}

fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).trim().to_string()
}

impl RotationStage for PtuD46 {
    fn port(&self) -> &str {
        self.link.name()
    }

    fn axes(&self) -> Axes {
        Axes::PanTilt
    }

    fn limits(&self) -> Limits {
        let [p, t] = self.limit_steps;
        Limits {
            pan_deg: (self.deg(0, p.0), self.deg(0, p.1)),
            tilt_deg: Some((self.deg(1, t.0), self.deg(1, t.1))),
        }
    }

    fn resolution(&self) -> Resolution {
        Resolution {
            pan_deg: self.res_arcsec[0] / 3600.0,
            tilt_deg: Some(self.res_arcsec[1] / 3600.0),
        }
    }

    fn move_to(&mut self, target: Angles) -> Result<()> {
        self.limits().check(self.link.name(), &target)?;
        let p = self.steps(0, target.pan_deg);
        let t = self.steps(1, target.tilt_deg);
        // Rounding to a step cannot leave the range by more than one step; clamp that.
        let p = p.clamp(self.limit_steps[0].0, self.limit_steps[0].1);
        let t = t.clamp(self.limit_steps[1].0, self.limit_steps[1].1);
        self.known = None;
        self.command(&format!("PP{p}"))?;
        self.command(&format!("TP{t}"))?;
        Ok(())
    }

    fn wait_idle(&mut self, timeout: Duration) -> Result<()> {
        self.command_with("A", timeout, false).map(drop)
    }

    fn angles(&mut self) -> Result<Angles> {
        self.known = None;
        let p: i64 = self.query("PP")?;
        let t: i64 = self.query("TP")?;
        let a = Angles::new(self.deg(0, p), self.deg(1, t));
        self.known = Some(a);
        Ok(a)
    }

    fn last_angles(&self) -> Option<Angles> {
        self.known
    }

    /// `PS<n>` and `TS<n>` with `n` the speed in positions (steps) per second, at least 1;
    /// the unit refuses speeds above its upper limit (`PU`) with `! Maximum allowable ...`.
    fn set_speed(&mut self, deg_per_s: f64) -> Result<()> {
        if !(deg_per_s.is_finite() && deg_per_s > 0.0) {
            return Err(Error::Invalid(format!(
                "{}: speed must be positive, got {deg_per_s} deg/s",
                self.link.name()
            )));
        }
        for (axis, cmd) in ["PS", "TS"].into_iter().enumerate() {
            let steps = (deg_per_s * 3600.0 / self.res_arcsec[axis])
                .round()
                .max(1.0) as i64;
            self.command(&format!("{cmd}{steps}"))?;
        }
        Ok(())
    }

    fn home(&mut self, timeout: Duration) -> Result<Angles> {
        self.known = None;
        let start = Instant::now();
        self.command_with("R", timeout, true)?;
        let left = timeout.saturating_sub(start.elapsed());
        self.command_with("A", left.max(Duration::from_millis(10)), false)?;
        self.angles()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::emulator::ptu_d46::{start, PtuConfig};
    use crate::emulator::{Emulator, Fault};

    fn connect() -> (Emulator, PtuD46) {
        let (emu, port) = start(PtuConfig::default()).unwrap();
        let name = emu.port_name().to_string();
        let opts = PtuOptions {
            reply_timeout: Duration::from_millis(300),
        };
        let ptu = PtuD46::from_port(Box::new(port), name, opts).unwrap();
        (emu, ptu)
    }

    #[test]
    fn ptu_start_up_sets_terse_no_echo_and_queries_resolution_and_limits() {
        let (emu, ptu) = connect();
        assert_eq!(
            emu.received(),
            ["FT", "ED", "PR", "TR", "PN", "PX", "TN", "TX", "PP", "TP"]
        );
        let r = ptu.resolution();
        assert!((r.pan_deg - 185.1428 / 3600.0).abs() < 1e-12);
        let l = ptu.limits();
        assert!((l.pan_deg.1 - 3090.0 * 185.1428 / 3600.0).abs() < 1e-9);
        assert!(l.tilt_deg.unwrap().0 < -46.0);
        assert_eq!(ptu.last_angles(), Some(Angles::new(0.0, 0.0)));
    }

    #[test]
    fn ptu_move_blocks_on_await_and_reports_stepped_angles() {
        let (emu, mut ptu) = connect();
        ptu.move_to(Angles::new(20.0, -10.0)).unwrap();
        assert_eq!(ptu.last_angles(), None, "moving: pose unknown");
        let t = Instant::now();
        ptu.wait_idle(Duration::from_secs(2)).unwrap();
        // 20 deg = 389 steps at 4000 steps/s: about 97 ms.
        assert!(
            t.elapsed() >= Duration::from_millis(70),
            "{:?}",
            t.elapsed()
        );
        let a = ptu.angles().unwrap();
        let step = 185.1428 / 3600.0;
        assert!((a.pan_deg - 389.0 * step).abs() < 1e-9, "{a}");
        assert!((a.tilt_deg + 194.0 * step).abs() < 1e-9, "{a}");
        assert!(emu.received().ends_with(&[
            "PP389".to_string(),
            "TP-194".into(),
            "A".into(),
            "PP".into(),
            "TP".into()
        ]));
        let e = ptu.move_to(Angles::new(170.0, 0.0)).unwrap_err();
        assert!(matches!(e, Error::OutOfRange { .. }), "{e}");
    }

    #[test]
    fn ptu_error_reply_is_refused_with_the_message() {
        let (emu, mut ptu) = connect();
        emu.inject("PP", Fault::Refuse("Illegal position argument".into()));
        let e = ptu.move_to(Angles::new(5.0, 0.0)).unwrap_err();
        let s = e.to_string();
        assert!(matches!(e, Error::Refused { .. }), "{s}");
        assert!(
            s.contains(emu.port_name()) && s.contains("PP97") && s.contains("Illegal position"),
            "{s}"
        );
        assert_eq!(ptu.last_angles(), None);
        assert_eq!(ptu.angles().unwrap(), Angles::default());
    }

    #[test]
    fn ptu_no_reply_is_a_timeout_naming_the_command() {
        let (emu, mut ptu) = connect();
        emu.inject("TP", Fault::Silent);
        let t = Instant::now();
        let e = ptu.angles().unwrap_err();
        let s = e.to_string();
        assert!(
            matches!(e, Error::Timeout { .. }) && s.contains("\"TP\"") && s.contains("300 ms"),
            "{s}"
        );
        assert!(t.elapsed() < Duration::from_millis(600));
        assert_eq!(ptu.last_angles(), None);
        ptu.angles().unwrap();
    }

    #[test]
    fn ptu_garbage_is_reported_as_hex() {
        let (emu, mut ptu) = connect();
        emu.inject("PP", Fault::Garbage(b"\xff\xfe\x00junk\r\n".to_vec()));
        let e = ptu.angles().unwrap_err();
        let s = e.to_string();
        assert!(
            matches!(e, Error::Garbage { .. }) && s.contains("ff fe 00 6a"),
            "{s}"
        );
        assert_eq!(ptu.last_angles(), None);
        assert_eq!(ptu.angles().unwrap(), Angles::default());
    }

    #[test]
    fn ptu_limit_hit_mid_move_leaves_pose_unknown_until_requeried() {
        let (emu, mut ptu) = connect();
        emu.inject("PP", Fault::LimitHitMidMove);
        ptu.move_to(Angles::new(20.0, 0.0)).unwrap();
        let e = ptu.wait_idle(Duration::from_secs(2)).unwrap_err();
        let s = e.to_string();
        assert!(
            matches!(e, Error::LimitHit { .. }) && s.contains("pan") && s.contains("\"A\""),
            "{s}"
        );
        assert_eq!(ptu.last_angles(), None);
        let a = ptu.angles().unwrap();
        assert!((a.pan_deg - 10.0).abs() < 0.1, "stopped half-way: {a}");
        // Homing recovers.
        assert_eq!(ptu.home(Duration::from_secs(2)).unwrap(), Angles::default());
    }

    #[test]
    fn ptu_port_vanishing_is_an_io_error_naming_the_port() {
        let (emu, mut ptu) = connect();
        emu.inject("A", Fault::Vanish);
        ptu.move_to(Angles::new(3.0, 0.0)).unwrap();
        let e = ptu.wait_idle(Duration::from_secs(1)).unwrap_err();
        let s = e.to_string();
        assert!(
            matches!(e, Error::Io { .. } | Error::Disconnected { .. })
                && s.contains(emu.port_name()),
            "{s}"
        );
        assert_eq!(ptu.last_angles(), None);
        assert!(ptu.angles().is_err());
    }
}
