//! An in-process simulated stage for demos and for testing the layers above.
//!
//! Deterministic: targets are rounded to whole steps, and a move takes
//! `max axis travel / speed` on a virtual clock, so the same commands always give the same
//! angles and timings. With `realtime` it also sleeps for that long, for demos.
//!
//! With a [`Clock`] attached ([`SimStage::with_clock`]) the motion is timed: each axis moves
//! at the set speed from where it was when the move was sent, `angles()` while moving
//! reports where the axes are at that instant (as a controller's position query does), and
//! `wait_idle` waits on the clock. Continuous capture needs that; with a
//! [`VirtualClock`](crate::clock::VirtualClock) shared with the acquisition loop it runs
//! instantly and reproducibly.

use std::time::Duration;

use crate::clock::SharedClock;
use crate::stage::{Angles, Axes, Limits, Resolution, RotationStage};
use crate::{Error, Result};

/// Parameters of a [`SimStage`].
#[derive(Clone, Debug)]
pub struct SimConfig {
    /// Pan-tilt or turntable.
    pub axes: Axes,
    /// Degrees per second on every axis (> 0).
    pub speed_deg_per_s: f64,
    /// Travel limits.
    pub limits: Limits,
    /// Step size; targets are rounded to it.
    pub resolution: Resolution,
    /// Sleep for the duration of each move (demos) instead of only advancing the virtual clock.
    pub realtime: bool,
}

impl SimConfig {
    /// A stage like a PTU-D46-17: 185.1428 arc-seconds per step, pan +-158.9 deg,
    /// tilt -46.6..+31.1 deg, 50 deg/s.
    pub fn pan_tilt() -> Self {
        let step = 185.1428 / 3600.0;
        SimConfig {
            axes: Axes::PanTilt,
            speed_deg_per_s: 50.0,
            limits: Limits {
                pan_deg: (-3090.0 * step, 3090.0 * step),
                tilt_deg: Some((-907.0 * step, 604.0 * step)),
            },
            resolution: Resolution {
                pan_deg: step,
                tilt_deg: Some(step),
            },
            realtime: false,
        }
    }

    /// An unlimited turntable with 0.01 deg steps at 30 deg/s.
    pub fn turntable() -> Self {
        SimConfig {
            axes: Axes::Pan,
            speed_deg_per_s: 30.0,
            limits: Limits {
                pan_deg: (f64::NEG_INFINITY, f64::INFINITY),
                tilt_deg: None,
            },
            resolution: Resolution {
                pan_deg: 0.01,
                tilt_deg: None,
            },
            realtime: false,
        }
    }
}

/// A simulated stage.
pub struct SimStage {
    cfg: SimConfig,
    /// Where the axes were when the current move started (or are, at rest).
    pos: Angles,
    target: Option<Angles>,
    known: Option<Angles>,
    clock: Duration,
    /// Timed motion: the clock and the time the current move started on it.
    timed: Option<(SharedClock, f64)>,
}

impl SimStage {
    /// A stage at angles 0 with `cfg`.
    pub fn new(cfg: SimConfig) -> Result<Self> {
        if !(cfg.speed_deg_per_s.is_finite() && cfg.speed_deg_per_s > 0.0) {
            return Err(Error::Invalid(format!(
                "sim: speed must be positive, got {} deg/s",
                cfg.speed_deg_per_s
            )));
        }
        Ok(SimStage {
            cfg,
            pos: Angles::default(),
            target: None,
            known: None,
            clock: Duration::ZERO,
            timed: None,
        })
    }

    /// A stage whose motion is timed on `clock` (see the module docs).
    pub fn with_clock(cfg: SimConfig, clock: SharedClock) -> Result<Self> {
        let mut s = Self::new(cfg)?;
        s.timed = Some((clock, 0.0));
        Ok(s)
    }

    /// Where the axes are `elapsed_s` after the current move started: each axis at the
    /// configured speed towards its target.
    fn position_after(&self, elapsed_s: f64) -> Angles {
        let Some(t) = self.target else {
            return self.pos;
        };
        let travel = self.cfg.speed_deg_per_s * elapsed_s.max(0.0);
        let axis = |from: f64, to: f64| {
            let d = to - from;
            if travel >= d.abs() {
                to
            } else {
                from + d.signum() * travel
            }
        };
        Angles::new(
            axis(self.pos.pan_deg, t.pan_deg),
            axis(self.pos.tilt_deg, t.tilt_deg),
        )
    }

    /// Seconds the current move takes in all.
    fn move_duration_s(&self) -> f64 {
        self.target.map_or(0.0, |t| {
            self.pos.max_abs_diff(&t) / self.cfg.speed_deg_per_s
        })
    }

    /// Virtual time spent moving so far.
    pub fn clock(&self) -> Duration {
        self.clock
    }

    fn quantise(v: f64, step: Option<f64>) -> f64 {
        match step {
            Some(s) if s > 0.0 => (v / s).round() * s,
            _ => v,
        }
    }
}

impl RotationStage for SimStage {
    fn port(&self) -> &str {
        "sim"
    }
    fn axes(&self) -> Axes {
        self.cfg.axes
    }
    fn limits(&self) -> Limits {
        self.cfg.limits
    }
    fn resolution(&self) -> Resolution {
        self.cfg.resolution
    }

    fn move_to(&mut self, target: Angles) -> Result<()> {
        self.cfg.limits.check("sim", &target)?;
        if let Some((clock, start)) = &self.timed {
            let now = clock.now_s();
            self.pos = self.position_after(now - start);
            self.timed = Some((clock.clone(), now));
        }
        let r = self.cfg.resolution;
        self.target = Some(Angles::new(
            Self::quantise(target.pan_deg, Some(r.pan_deg)),
            Self::quantise(target.tilt_deg, r.tilt_deg),
        ));
        self.known = None;
        Ok(())
    }

    fn wait_idle(&mut self, timeout: Duration) -> Result<()> {
        let Some(target) = self.target else {
            return Ok(());
        };
        if let Some((clock, start)) = self.timed.clone() {
            let left = self.move_duration_s() - (clock.now_s() - start);
            if left > timeout.as_secs_f64() {
                clock.sleep(timeout);
                self.known = None;
                self.clock += timeout;
                return Err(Error::Timeout {
                    port: "sim".into(),
                    command: "wait_idle".into(),
                    timeout,
                });
            }
            let left = Duration::from_secs_f64(left.max(0.0));
            clock.sleep(left);
            self.clock += left;
            self.pos = target;
            self.target = None;
            return Ok(());
        }
        let secs = self.pos.max_abs_diff(&target) / self.cfg.speed_deg_per_s;
        let d = Duration::from_secs_f64(secs);
        if d > timeout {
            // Deterministically report what a real stage would: it is still moving.
            self.pos = target;
            self.target = None;
            self.known = None;
            self.clock += timeout;
            return Err(Error::Timeout {
                port: "sim".into(),
                command: "wait_idle".into(),
                timeout,
            });
        }
        if self.cfg.realtime {
            std::thread::sleep(d);
        }
        self.clock += d;
        self.pos = target;
        self.target = None;
        Ok(())
    }

    fn angles(&mut self) -> Result<Angles> {
        if let Some((clock, start)) = &self.timed {
            let elapsed = clock.now_s() - start;
            if self.target.is_some() && elapsed < self.move_duration_s() {
                // Moving: where the axes are now; a snapshot, not a pose at rest.
                self.known = None;
                return Ok(self.position_after(elapsed));
            }
            if let Some(t) = self.target.take() {
                self.pos = t;
            }
            self.known = Some(self.pos);
            return Ok(self.pos);
        }
        if self.target.is_some() {
            // Moving: a snapshot is not a pose.
            self.known = None;
            return Ok(self.pos);
        }
        self.known = Some(self.pos);
        Ok(self.pos)
    }

    fn last_angles(&self) -> Option<Angles> {
        self.known
    }

    fn home(&mut self, timeout: Duration) -> Result<Angles> {
        self.move_to(Angles::default())?;
        self.wait_idle(timeout)?;
        self.angles()
    }

    fn set_speed(&mut self, deg_per_s: f64) -> Result<()> {
        if !(deg_per_s.is_finite() && deg_per_s > 0.0) {
            return Err(Error::Invalid(format!(
                "sim: speed must be positive, got {deg_per_s} deg/s"
            )));
        }
        // A move under way keeps going from where it is, at the new speed.
        if let Some((clock, start)) = &self.timed {
            let now = clock.now_s();
            self.pos = self.position_after(now - start);
            self.timed = Some((clock.clone(), now));
        }
        self.cfg.speed_deg_per_s = deg_per_s;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sim_rounds_to_steps_and_times_moves_deterministically() {
        let mut s = SimStage::new(SimConfig::turntable()).unwrap();
        assert_eq!(s.last_angles(), None);
        s.move_to(Angles::pan(12.3456)).unwrap();
        s.wait_idle(Duration::from_secs(1)).unwrap();
        let a = s.angles().unwrap();
        assert!((a.pan_deg - 12.35).abs() < 1e-9, "{a}");
        assert_eq!(s.clock(), Duration::from_secs_f64(12.35 / 30.0));
        assert!(s.move_to(Angles::new(0.0, 1.0)).is_err());

        let mut p = SimStage::new(SimConfig::pan_tilt()).unwrap();
        assert!(p.move_to(Angles::new(170.0, 0.0)).is_err());
        p.move_to(Angles::new(150.0, 0.0)).unwrap();
        let e = p.wait_idle(Duration::from_secs(1)).unwrap_err();
        assert!(matches!(e, Error::Timeout { .. }), "{e}");
        assert_eq!(p.last_angles(), None);
        assert_eq!(p.home(Duration::from_secs(4)).unwrap(), Angles::default());
    }

    #[test]
    fn timed_sim_reports_positions_along_the_move() {
        use crate::clock::{Clock, VirtualClock};
        let clock = VirtualClock::new();
        let mut s =
            SimStage::with_clock(SimConfig::turntable(), std::sync::Arc::new(clock.clone()))
                .unwrap();
        s.set_speed(10.0).unwrap();
        s.move_to(Angles::pan(30.0)).unwrap();
        clock.sleep(Duration::from_secs(1));
        let a = s.angles().unwrap();
        assert!((a.pan_deg - 10.0).abs() < 1e-9, "{a}");
        assert_eq!(s.last_angles(), None, "moving: a snapshot is not a pose");
        // Redirected mid-move: it turns back from where it is.
        s.move_to(Angles::pan(0.0)).unwrap();
        clock.sleep(Duration::from_millis(500));
        assert!((s.angles().unwrap().pan_deg - 5.0).abs() < 1e-9);
        assert!(s.wait_idle(Duration::from_millis(100)).is_err());
        s.wait_idle(Duration::from_secs(5)).unwrap();
        assert_eq!(s.angles().unwrap(), Angles::pan(0.0));
        assert_eq!(s.last_angles(), Some(Angles::pan(0.0)));
        assert!((clock.now_s() - 2.0).abs() < 1e-9, "{}", clock.now_s());
        assert!(s.set_speed(0.0).is_err());
    }
}
