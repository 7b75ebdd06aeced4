//! The `RotationStage` trait shared by every backend, and the types it speaks in.
//!
//! Geometry of the angles (used by [`Angles::stage_rotation`] and by the plans): the stage
//! frame is right-handed with +Y up, the same convention as afm-core's world. Pan turns about
//! the stage's vertical axis +Y (positive = counter-clockwise seen from above); tilt turns
//! about the horizontal axis +X of the pan platform. On a pan-tilt unit the tilt joint rides
//! on the pan joint, so a point on the tilt platform maps to the stage frame as
//! `p_stage = R_y(pan) * R_x(tilt) * p_platform`. A turntable has only the pan axis; its
//! tilt is always 0.

use std::fmt;
use std::time::Duration;

use glam::{DQuat, Quat};
use serde::{Deserialize, Serialize};

use crate::Result;

/// Stage angles in degrees.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Angles {
    /// Rotation about the vertical axis.
    pub pan_deg: f64,
    /// Rotation about the pan platform's horizontal axis (0 on a turntable).
    pub tilt_deg: f64,
}

impl Angles {
    /// Pan and tilt in degrees.
    pub const fn new(pan_deg: f64, tilt_deg: f64) -> Self {
        Angles { pan_deg, tilt_deg }
    }

    /// A turntable angle (tilt 0).
    pub const fn pan(pan_deg: f64) -> Self {
        Angles {
            pan_deg,
            tilt_deg: 0.0,
        }
    }

    /// Rotation of the platform in the stage frame, `R_y(pan) * R_x(tilt)` (see the module
    /// docs). Registration to the camera's world is calibration's job, not this crate's.
    pub fn stage_rotation(&self) -> Quat {
        let q = DQuat::from_rotation_y(self.pan_deg.to_radians())
            * DQuat::from_rotation_x(self.tilt_deg.to_radians());
        q.as_quat()
    }

    /// Largest per-axis difference to `other`, in degrees.
    pub fn max_abs_diff(&self, other: &Angles) -> f64 {
        (self.pan_deg - other.pan_deg)
            .abs()
            .max((self.tilt_deg - other.tilt_deg).abs())
    }
}

impl fmt::Display for Angles {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "pan {:.4} deg, tilt {:.4} deg",
            self.pan_deg, self.tilt_deg
        )
    }
}

/// Which axes a stage has.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Axes {
    /// A turntable: pan only.
    Pan,
    /// A pan-tilt unit.
    PanTilt,
}

/// Travel limits in degrees, inclusive. An unlimited axis (a turntable without soft limits)
/// has infinite bounds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Limits {
    /// `(min, max)` pan in degrees.
    pub pan_deg: (f64, f64),
    /// `(min, max)` tilt in degrees; `None` on a single-axis stage.
    pub tilt_deg: Option<(f64, f64)>,
}

impl Limits {
    /// Checks `target` against the limits (and that a single-axis stage is not asked to
    /// tilt); `port` names the stage in the error.
    pub fn check(&self, port: &str, target: &Angles) -> Result<()> {
        let out = |axis: &str, t: f64, (lo, hi): (f64, f64)| crate::Error::OutOfRange {
            port: port.to_string(),
            axis: axis.to_string(),
            target_deg: t,
            min_deg: lo,
            max_deg: hi,
        };
        let inside = |t: f64, (lo, hi): (f64, f64)| t.is_finite() && t >= lo && t <= hi;
        if !inside(target.pan_deg, self.pan_deg) {
            return Err(out("pan", target.pan_deg, self.pan_deg));
        }
        match self.tilt_deg {
            Some(r) if !inside(target.tilt_deg, r) => Err(out("tilt", target.tilt_deg, r)),
            None if target.tilt_deg != 0.0 => Err(out("tilt", target.tilt_deg, (0.0, 0.0))),
            _ => Ok(()),
        }
    }
}

/// Degrees per motor step (or per controller unit) of each axis.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Resolution {
    /// Degrees per pan step.
    pub pan_deg: f64,
    /// Degrees per tilt step; `None` on a single-axis stage.
    pub tilt_deg: Option<f64>,
}

/// A motorised rotation stage.
///
/// Motion is split into [`move_to`](Self::move_to) (start) and
/// [`wait_idle`](Self::wait_idle) (block) so a caller can bound the wait. The pose is only
/// ever known from the stage itself: `move_to` forgets it, [`angles`](Self::angles) queries
/// it, and any error on the wire leaves [`last_angles`](Self::last_angles) at `None` until
/// the next successful query.
pub trait RotationStage: Send {
    /// The port (or `sim`) and kind, as used in error messages, e.g. `/dev/ttyUSB0`.
    fn port(&self) -> &str;
    /// Which axes the stage has.
    fn axes(&self) -> Axes;
    /// Travel limits, as queried from the controller at connection.
    fn limits(&self) -> Limits;
    /// Step size of each axis, as queried from the controller at connection.
    fn resolution(&self) -> Resolution;
    /// Starts a move to absolute `target` (checked against [`limits`](Self::limits) first;
    /// out-of-range targets are refused without sending anything).
    fn move_to(&mut self, target: Angles) -> Result<()>;
    /// Blocks until the stage has stopped, or fails after `timeout`.
    fn wait_idle(&mut self, timeout: Duration) -> Result<()>;
    /// Queries the controller for its current angles.
    fn angles(&mut self) -> Result<Angles>;
    /// The angles of the last successful query, or `None` when the pose is unknown (never
    /// queried, moving, or after an error).
    fn last_angles(&self) -> Option<Angles>;
    /// Homes (recalibrates) the stage, waiting at most `timeout`, and returns the angles
    /// queried afterwards.
    fn home(&mut self, timeout: Duration) -> Result<Angles>;
    /// Sets the speed of later moves on every axis, degrees per second (continuous capture
    /// sweeps slowly while a video is filmed). A stage that cannot set its speed refuses.
    fn set_speed(&mut self, deg_per_s: f64) -> Result<()> {
        Err(crate::Error::Invalid(format!(
            "{}: this stage cannot set its speed (asked for {deg_per_s} deg/s)",
            self.port()
        )))
    }
}

impl<S: RotationStage + ?Sized> RotationStage for Box<S> {
    fn port(&self) -> &str {
        (**self).port()
    }
    fn axes(&self) -> Axes {
        (**self).axes()
    }
    fn limits(&self) -> Limits {
        (**self).limits()
    }
    fn resolution(&self) -> Resolution {
        (**self).resolution()
    }
    fn move_to(&mut self, target: Angles) -> Result<()> {
        (**self).move_to(target)
    }
    fn wait_idle(&mut self, timeout: Duration) -> Result<()> {
        (**self).wait_idle(timeout)
    }
    fn angles(&mut self) -> Result<Angles> {
        (**self).angles()
    }
    fn last_angles(&self) -> Option<Angles> {
        (**self).last_angles()
    }
    fn home(&mut self, timeout: Duration) -> Result<Angles> {
        (**self).home(timeout)
    }
    fn set_speed(&mut self, deg_per_s: f64) -> Result<()> {
        (**self).set_speed(deg_per_s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Vec3;

    #[test]
    fn stage_rotation_is_pan_after_tilt() {
        // Tilt 90 deg takes the platform's +Y to +Z; pan 90 deg then takes +Z to +X.
        let q = Angles::new(90.0, 90.0).stage_rotation();
        let v = q * Vec3::Y;
        assert!((v - Vec3::X).length() < 1e-6, "{v}");
    }

    #[test]
    fn limits_check_names_axis_and_refuses_tilt_on_turntable() {
        let l = Limits {
            pan_deg: (-10.0, 10.0),
            tilt_deg: None,
        };
        assert!(l.check("p", &Angles::pan(10.0)).is_ok());
        let e = l.check("p", &Angles::pan(11.0)).unwrap_err().to_string();
        assert!(e.contains("pan") && e.contains("11"), "{e}");
        let e = l
            .check("p", &Angles::new(0.0, 5.0))
            .unwrap_err()
            .to_string();
        assert!(e.contains("tilt"), "{e}");
        assert!(l.check("p", &Angles::pan(f64::NAN)).is_err());
    }
}
