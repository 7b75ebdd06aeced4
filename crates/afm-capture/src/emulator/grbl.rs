//! An emulated GRBL 1.1 controller driving a turntable on its X axis.
//!
//! Lines end with LF (a CR is also accepted); every line is answered `ok` or `error:N`, except
//! that `G4 P0` answers only once the planner is empty and `$H` once homing is done. The
//! real-time bytes `?` (status report `<Idle|MPos:x,y,z|FS:f,s>`) and 0x18 (soft reset: the
//! startup banner `Grbl 1.1h ['$' for help]`) act at once, between lines. With homing
//! enabled the controller starts (and resets) in the alarm state with
//! `[MSG:'$H'|'$X' to unlock]`; G-code is then refused with `error:9`. A limit switch hit
//! (injected) halts motion, drops the pending `G4` without `ok`, and writes `ALARM:1` and
//! `[MSG:Reset to continue]`; lines are then ignored until a soft reset.

use std::collections::VecDeque;
use std::time::Instant;

use serialport::TTYPort;

use super::{spawn, Emulator, Fault, Firmware, Motion, Shared};

/// Parameters of the emulated controller.
#[derive(Clone, Debug)]
pub struct GrblConfig {
    /// `$100`: steps per unit on X.
    pub steps_per_unit: f64,
    /// `$110`: the G0 rate on X in units per minute.
    pub max_rate_per_min: f64,
    /// `$130`: X travel in units (reported; soft limits are not emulated).
    pub max_travel: f64,
    /// `$22`: homing cycle enabled (then the controller starts locked in alarm).
    pub homing: bool,
    /// Machine X at power-up.
    pub start: f64,
}

impl Default for GrblConfig {
    fn default() -> Self {
        GrblConfig {
            steps_per_unit: 80.0,
            // 200 units/s: 10 units in 50 ms.
            max_rate_per_min: 12000.0,
            max_travel: 360.0,
            homing: false,
            start: 0.0,
        }
    }
}

#[derive(Clone, Copy, PartialEq, Debug)]
enum State {
    Idle,
    Alarm,
    Home,
}

struct Move {
    to: f64,
    speed: f64,
    /// Halt with `ALARM:1` on arrival (an injected limit switch hit).
    limit_hit: bool,
}

struct Grbl {
    cfg: GrblConfig,
    state: State,
    /// After a hard limit: nothing but a soft reset is accepted.
    critical: bool,
    motion: Motion,
    current_limit_hit: bool,
    planner: VecDeque<Move>,
    lines: VecDeque<String>,
    line: Vec<u8>,
    sync_pending: bool,
    feed: Option<f64>,
    absolute: bool,
    rapid: bool,
    vanished: bool,
}

/// Starts an emulated GRBL 1.1 controller; returns its handle and the port for the backend.
pub fn start(cfg: GrblConfig) -> std::io::Result<(Emulator, TTYPort)> {
    let now = Instant::now();
    let grbl = Grbl {
        state: if cfg.homing {
            State::Alarm
        } else {
            State::Idle
        },
        critical: false,
        motion: Motion::at_rest(cfg.start, now),
        current_limit_hit: false,
        planner: VecDeque::new(),
        lines: VecDeque::new(),
        line: Vec::new(),
        sync_pending: false,
        feed: None,
        absolute: true,
        rapid: true,
        vanished: false,
        cfg,
    };
    spawn(grbl)
}

fn say(out: &mut Vec<u8>, text: &str) {
    out.extend_from_slice(text.as_bytes());
    out.extend_from_slice(b"\r\n");
}

impl Grbl {
    fn moving(&self, now: Instant) -> bool {
        !self.motion.done(now) || !self.planner.is_empty()
    }

    fn mpos(&self, now: Instant) -> f64 {
        // Steppers move in whole steps.
        (self.motion.pos(now) * self.cfg.steps_per_unit).round() / self.cfg.steps_per_unit
    }

    fn end_of_plan(&self) -> f64 {
        self.planner.back().map_or(self.motion.to, |m| m.to)
    }

    fn status(&self, now: Instant, out: &mut Vec<u8>) {
        let state = match self.state {
            State::Alarm => "Alarm",
            State::Home => "Home",
            State::Idle if self.moving(now) => "Run",
            State::Idle => "Idle",
        };
        let feed = if self.moving(now) {
            self.motion.speed * 60.0
        } else {
            0.0
        };
        say(
            out,
            &format!(
                "<{state}|MPos:{:.3},0.000,0.000|FS:{feed:.0},0>",
                self.mpos(now)
            ),
        );
    }

    fn reset(&mut self, now: Instant, out: &mut Vec<u8>) {
        let was_moving = self.moving(now) && self.state != State::Alarm;
        self.motion = Motion::at_rest(self.mpos(now), now);
        self.planner.clear();
        self.lines.clear();
        self.line.clear();
        self.sync_pending = false;
        self.critical = false;
        if was_moving {
            // Steps may have been lost while decelerating was skipped.
            say(out, "ALARM:3");
            self.state = State::Alarm;
        }
        out.extend_from_slice(b"\r\nGrbl 1.1h ['$' for help]\r\n");
        if self.state == State::Home {
            self.state = State::Alarm;
        }
        if self.cfg.homing && self.state == State::Alarm {
            say(out, "[MSG:'$H'|'$X' to unlock]");
        } else if self.state == State::Alarm {
            say(out, "[MSG:'$X' to unlock]");
        }
    }

    fn execute(&mut self, line: &str, now: Instant, out: &mut Vec<u8>, shared: &Shared) {
        let fault = shared.on_command(line);
        match &fault {
            Some(Fault::Refuse(msg)) => {
                let code: String = msg.chars().filter(char::is_ascii_digit).collect();
                let code = if code.is_empty() { "1".into() } else { code };
                return say(out, &format!("error:{code}"));
            }
            Some(Fault::Silent) => return,
            Some(Fault::Garbage(bytes)) => return out.extend_from_slice(bytes),
            Some(Fault::Vanish) => {
                self.vanished = true;
                return;
            }
            Some(Fault::LimitHitMidMove) | None => {}
        }
        let up: String = line
            .chars()
            .filter(|c| !c.is_whitespace())
            .collect::<String>()
            .to_ascii_uppercase();
        match up.as_str() {
            "" => return say(out, "ok"),
            "$X" => {
                if self.state == State::Alarm {
                    self.state = State::Idle;
                    say(out, "[MSG:Caution: Unlocked]");
                }
                return say(out, "ok");
            }
            "$H" => {
                if !self.cfg.homing {
                    return say(out, "error:5");
                }
                let from = self.mpos(now);
                self.motion = Motion {
                    from,
                    to: 0.0,
                    start: now,
                    speed: self.cfg.max_rate_per_min / 60.0,
                };
                self.state = State::Home;
                return;
            }
            "$$" => {
                let c = &self.cfg;
                for (k, v) in [
                    (20, 0.0),
                    (21, 0.0),
                    (22, f64::from(u8::from(c.homing))),
                    (100, c.steps_per_unit),
                    (110, c.max_rate_per_min),
                    (130, c.max_travel),
                ] {
                    let v = if v.fract() == 0.0 && k < 100 {
                        format!("{v:.0}")
                    } else {
                        format!("{v:.3}")
                    };
                    say(out, &format!("${k}={v}"));
                }
                return say(out, "ok");
            }
            s if s.starts_with('$') => return say(out, "error:3"),
            _ => {}
        }
        if self.state == State::Alarm {
            return say(out, "error:9");
        }
        // Words: a letter and a number each.
        let mut words = Vec::new();
        let bytes = up.as_bytes();
        let mut i = 0;
        while i < bytes.len() {
            let letter = bytes[i];
            if !letter.is_ascii_alphabetic() {
                return say(out, "error:1");
            }
            let start = i + 1;
            i = start;
            while i < bytes.len()
                && (bytes[i].is_ascii_digit() || bytes[i] == b'.' || bytes[i] == b'-')
            {
                i += 1;
            }
            let Ok(v) = up[start..i].parse::<f64>() else {
                return say(out, "error:2");
            };
            words.push((letter, v));
        }
        let (mut g53, mut dwell, mut x) = (false, false, None);
        let (mut rapid, mut absolute, mut feed) = (self.rapid, self.absolute, self.feed);
        for &(letter, v) in &words {
            match (letter, v) {
                (b'G', 0.0) => rapid = true,
                (b'G', 1.0) => rapid = false,
                (b'G', 4.0) => dwell = true,
                (b'G', 53.0) => g53 = true,
                (b'G', 90.0) => absolute = true,
                (b'G', 91.0) => absolute = false,
                (b'G', 17.0 | 21.0 | 94.0) => {}
                (b'G', _) => return say(out, "error:20"),
                (b'X', v) => x = Some(v),
                (b'F', v) => feed = Some(v),
                (b'P', _) => {}
                _ => return say(out, "error:20"),
            }
        }
        self.rapid = rapid;
        self.absolute = absolute;
        self.feed = feed;
        if dwell {
            // Dwell waits for the planner to empty; `ok` comes from tick().
            self.sync_pending = true;
            return;
        }
        if let Some(x) = x {
            let to = if g53 || absolute {
                x
            } else {
                self.end_of_plan() + x
            };
            let rate = if rapid {
                self.cfg.max_rate_per_min
            } else {
                match feed {
                    Some(f) if f > 0.0 => f.min(self.cfg.max_rate_per_min),
                    _ => return say(out, "error:22"),
                }
            };
            let limit_hit = fault == Some(Fault::LimitHitMidMove);
            let to = if limit_hit {
                let from = self.end_of_plan();
                from + (to - from) / 2.0
            } else {
                to
            };
            self.planner.push_back(Move {
                to,
                speed: rate / 60.0,
                limit_hit,
            });
        }
        say(out, "ok");
    }
}

impl Grbl {
    /// Executes queued lines until one blocks (dwell, homing) or the controller locks.
    fn process_lines(&mut self, now: Instant, out: &mut Vec<u8>, shared: &Shared) {
        while !self.sync_pending && self.state != State::Home && !self.critical {
            let Some(line) = self.lines.pop_front() else {
                break;
            };
            self.execute(&line, now, out, shared);
            if self.vanished {
                return;
            }
        }
        if self.critical {
            // Locked after a hard limit: the controller is not reading lines.
            self.lines.clear();
        }
    }
}

impl Firmware for Grbl {
    fn input(&mut self, byte: u8, now: Instant, out: &mut Vec<u8>, shared: &Shared) {
        match byte {
            b'?' => {
                match shared.on_command("?") {
                    Some(Fault::Silent) => {}
                    Some(Fault::Vanish) => self.vanished = true,
                    Some(Fault::Garbage(g)) => out.extend_from_slice(&g),
                    _ => self.status(now, out),
                }
                return;
            }
            0x18 => {
                shared.on_command("^X");
                return self.reset(now, out);
            }
            b'!' | b'~' => return,
            b'\n' | b'\r' => {
                if !self.line.is_empty() || byte == b'\n' {
                    let line = String::from_utf8_lossy(&self.line).into_owned();
                    self.line.clear();
                    if !line.is_empty() {
                        self.lines.push_back(line);
                    }
                }
            }
            b => self.line.push(b),
        }
        self.process_lines(now, out, shared);
    }

    fn tick(&mut self, now: Instant, out: &mut Vec<u8>, shared: &Shared) {
        loop {
            if !self.motion.done(now) {
                break;
            }
            if self.current_limit_hit {
                self.current_limit_hit = false;
                self.planner.clear();
                self.sync_pending = false;
                self.state = State::Alarm;
                self.critical = true;
                say(out, "ALARM:1");
                say(out, "[MSG:Reset to continue]");
                break;
            }
            let Some(m) = self.planner.pop_front() else {
                break;
            };
            let from = self.motion.to;
            self.motion = Motion {
                from,
                to: m.to,
                start: now,
                speed: m.speed,
            };
            self.current_limit_hit = m.limit_hit;
        }
        if self.state == State::Home && self.motion.done(now) {
            self.state = State::Idle;
            say(out, "ok");
        }
        if self.sync_pending && !self.moving(now) && !self.current_limit_hit {
            self.sync_pending = false;
            say(out, "ok");
        }
        self.process_lines(now, out, shared);
    }

    fn vanished(&self) -> bool {
        self.vanished
    }
}
