//! An emulated Directed Perception PTU-D46 controller (ASCII protocol, immediate mode).
//!
//! It starts as the unit does after power-up: verbose feedback and echo on. Commands end with
//! a space, CR or LF; replies are `*` (success, optionally followed by a value) or `! message`
//! (failure), each ended by CR LF. `A` replies only once both axes have stopped; `R` moves both
//! axes home and replies when they are there. `PS`/`TS` query or set an axis's speed in
//! positions per second (`! Maximum allowable Pan speed is N` above the limit); a move
//! already under way continues at the speed it started with. A limit hit writes the
//! asynchronous `!P`/`!T`
//! with no line end, as the unit does, so it prefixes whatever line comes next.

use std::time::Instant;

use serialport::TTYPort;

use super::{spawn, Emulator, Fault, Firmware, Motion, Shared};

/// Parameters of the emulated unit.
#[derive(Clone, Debug)]
pub struct PtuConfig {
    /// Arc-seconds per step on both axes (185.1428 on a PTU-D46-17).
    pub res_arcsec: f64,
    /// Pan `(PN, PX)` in steps.
    pub pan_limits: (i64, i64),
    /// Tilt `(TN, TX)` in steps.
    pub tilt_limits: (i64, i64),
    /// Steps per second on both axes at power-up.
    pub speed_steps_per_s: f64,
    /// Largest speed `PS`/`TS` accept, steps per second.
    pub max_speed_steps_per_s: f64,
    /// Steps at power-up.
    pub start: (i64, i64),
}

impl Default for PtuConfig {
    fn default() -> Self {
        PtuConfig {
            res_arcsec: 185.1428,
            pan_limits: (-3090, 3090),
            tilt_limits: (-907, 604),
            // Fast enough for tests: 10 deg (about 195 steps) in about 50 ms.
            speed_steps_per_s: 4000.0,
            max_speed_steps_per_s: 8000.0,
            start: (0, 0),
        }
    }
}

struct Axis {
    name: &'static str,
    letter: char,
    limits: (i64, i64),
    motion: Motion,
    /// Set when an injected limit hit stops this axis short; cleared once reported.
    limit_pending: bool,
    /// Speed of the next move, steps per second.
    speed: f64,
}

impl Axis {
    fn steps(&self, now: Instant) -> i64 {
        self.motion.pos(now).round() as i64
    }
}

struct Ptu {
    cfg: PtuConfig,
    axes: [Axis; 2],
    echo: bool,
    terse: bool,
    token: Vec<u8>,
    await_pending: bool,
    vanished: bool,
}

/// Starts an emulated PTU-D46; returns its handle and the port the backend should use.
pub fn start(cfg: PtuConfig) -> std::io::Result<(Emulator, TTYPort)> {
    let now = Instant::now();
    let speed = cfg.speed_steps_per_s;
    let axis = |name, letter, limits, pos: i64| Axis {
        name,
        letter,
        limits,
        motion: Motion::at_rest(pos as f64, now),
        limit_pending: false,
        speed,
    };
    let ptu = Ptu {
        axes: [
            axis("Pan", 'P', cfg.pan_limits, cfg.start.0),
            axis("Tilt", 'T', cfg.tilt_limits, cfg.start.1),
        ],
        cfg,
        echo: true,
        terse: false,
        token: Vec::new(),
        await_pending: false,
        vanished: false,
    };
    spawn(ptu)
}

fn reply(out: &mut Vec<u8>, text: &str) {
    out.extend_from_slice(text.as_bytes());
    out.extend_from_slice(b"\r\n");
}

impl Ptu {
    fn execute(&mut self, cmd: &str, now: Instant, out: &mut Vec<u8>, shared: &Shared) {
        let fault = shared.on_command(cmd);
        match &fault {
            Some(Fault::Refuse(msg)) => return reply(out, &format!("! {msg}")),
            Some(Fault::Silent) => return,
            Some(Fault::Garbage(bytes)) => return out.extend_from_slice(bytes),
            Some(Fault::Vanish) => {
                self.vanished = true;
                return;
            }
            Some(Fault::LimitHitMidMove) | None => {}
        }
        let limit_fault = fault == Some(Fault::LimitHitMidMove);
        let terse = self.terse;
        if !cmd.is_ascii() {
            return reply(out, "! Illegal Command");
        }
        let up = cmd.to_ascii_uppercase();
        let (head, arg) = up.split_at(up.len().min(2));
        match (head, arg) {
            ("FT", "") | ("FV", "") => {
                self.terse = head == "FT";
                reply(out, if self.terse { "*" } else { "* Verbose mode" });
            }
            ("ED", "") | ("EE", "") => {
                self.echo = head == "EE";
                reply(out, "*");
            }
            ("PR", "") | ("TR", "") => {
                let name = if head == "PR" { "Pan" } else { "Tilt" };
                let r = self.cfg.res_arcsec;
                if terse {
                    reply(out, &format!("* {r}"));
                } else {
                    reply(
                        out,
                        &format!("* {name} resolution is {r} seconds arc per position"),
                    );
                }
            }
            ("PN" | "PX" | "TN" | "TX", "") => {
                let axis = &self.axes[usize::from(head.starts_with('T'))];
                let v = if head.ends_with('N') {
                    axis.limits.0
                } else {
                    axis.limits.1
                };
                reply(out, &format!("* {v}"));
            }
            ("PP" | "TP", "") => {
                let axis = &self.axes[usize::from(head == "TP")];
                let v = axis.steps(now);
                if terse {
                    reply(out, &format!("* {v}"));
                } else {
                    reply(out, &format!("* Current {} position is {v}", axis.name));
                }
            }
            ("PP" | "TP", _) => {
                let Ok(target) = arg.parse::<i64>() else {
                    return reply(out, "! Illegal position argument");
                };
                let axis = &mut self.axes[usize::from(head == "TP")];
                let speed = axis.speed;
                if target > axis.limits.1 {
                    let msg = format!(
                        "! Maximum allowable {} position is {}",
                        axis.name, axis.limits.1
                    );
                    return reply(out, &msg);
                }
                if target < axis.limits.0 {
                    let msg = format!(
                        "! Minimum allowable {} position is {}",
                        axis.name, axis.limits.0
                    );
                    return reply(out, &msg);
                }
                let from = axis.motion.pos(now);
                let to = if limit_fault {
                    // An obstacle (or a slipped cable) half-way: the switch trips there.
                    axis.limit_pending = true;
                    (from + (target as f64 - from) / 2.0).round()
                } else {
                    target as f64
                };
                axis.motion = Motion {
                    from,
                    to,
                    start: now,
                    speed,
                };
                reply(out, "*");
            }
            ("PS" | "TS", "") => {
                let axis = &self.axes[usize::from(head == "TS")];
                let v = axis.speed.round() as i64;
                if terse {
                    reply(out, &format!("* {v}"));
                } else {
                    reply(
                        out,
                        &format!("* Target {} speed is {v} positions/sec", axis.name),
                    );
                }
            }
            ("PS" | "TS", _) => {
                let Ok(v) = arg.parse::<i64>() else {
                    return reply(out, "! Illegal speed argument");
                };
                let max = self.cfg.max_speed_steps_per_s;
                let axis = &mut self.axes[usize::from(head == "TS")];
                if v as f64 > max {
                    return reply(
                        out,
                        &format!("! Maximum allowable {} speed is {}", axis.name, max as i64),
                    );
                }
                if v <= 0 {
                    return reply(out, "! Illegal speed argument");
                }
                axis.speed = v as f64;
                reply(out, "*");
            }
            ("A", "") => self.await_pending = true,
            ("R", "") => {
                for axis in &mut self.axes {
                    let from = axis.motion.pos(now);
                    axis.motion = Motion {
                        from,
                        to: 0.0,
                        start: now,
                        speed: 2.0 * self.cfg.speed_steps_per_s,
                    };
                }
                self.await_pending = true;
            }
            ("H", "") => {
                for axis in &mut self.axes {
                    axis.motion = Motion::at_rest(axis.steps(now) as f64, now);
                }
                reply(out, "*");
            }
            _ => reply(out, "! Illegal Command"),
        }
    }
}

impl Firmware for Ptu {
    fn input(&mut self, byte: u8, now: Instant, out: &mut Vec<u8>, shared: &Shared) {
        if self.echo {
            out.push(byte);
        }
        if matches!(byte, b' ' | b'\r' | b'\n') {
            if !self.token.is_empty() {
                let cmd = String::from_utf8_lossy(&self.token).into_owned();
                self.token.clear();
                self.execute(&cmd, now, out, shared);
            }
        } else {
            self.token.push(byte);
        }
    }

    fn tick(&mut self, now: Instant, out: &mut Vec<u8>, _shared: &Shared) {
        for axis in &mut self.axes {
            if axis.limit_pending && axis.motion.done(now) {
                axis.limit_pending = false;
                out.extend_from_slice(format!("!{}", axis.letter).as_bytes());
            }
        }
        if self.await_pending && self.axes.iter().all(|a| a.motion.done(now)) {
            self.await_pending = false;
            reply(out, "*");
        }
    }

    fn vanished(&self) -> bool {
        self.vanished
    }
}
