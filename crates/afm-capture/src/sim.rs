//! An in-process simulated stage for demos and for testing the layers above.
//!
//! Deterministic: targets are rounded to whole steps, and a move takes
//! `max axis travel / speed` on a virtual clock, so the same commands always give the same
//! angles and timings. With `realtime` it also sleeps for that long, for demos.

use std::time::Duration;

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
    pos: Angles,
    target: Option<Angles>,
    known: Option<Angles>,
    clock: Duration,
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
        self.target = Some(Angles::default());
        self.known = None;
        self.wait_idle(timeout)?;
        self.angles()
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
}
