//! Rotation plans: the list of stage angles to shoot.
//!
//! Why several axes: a turntable turns the object about one axis, so every surface point
//! moves on a circle about it. Points near the poles (where that axis leaves the object)
//! barely move: they are seen and lit from nearly the same directions in every frame, so
//! their normals and reflectance are poorly constrained, and a point exactly at a pole not
//! at all. A pan-tilt unit fixes this: at tilt `t` a pan sweep turns the object about the
//! world vertical, which in the object's (platform's) frame is the axis
//! `R_x(-t) * Y = (0, cos t, -sin t)` (see [`crate::stage`] for the joint order). Sweeps at
//! `n` distinct tilts therefore turn the object about `n` distinct axes spread over the tilt
//! range, and a pole of one sweep is on the moving "equator" of another.

use glam::DVec3;

use crate::stage::{Angles, Limits};
use crate::{Error, Result};

/// Frames to shoot, in order, with warnings about what the plan cannot recover.
#[derive(Clone, Debug, PartialEq)]
pub struct Plan {
    /// Stage angles, one per frame.
    pub angles: Vec<Angles>,
    /// Human-readable warnings (e.g. a single rotation axis).
    pub warnings: Vec<String>,
}

/// The warning given for a single rotation axis.
pub const ONE_AXIS_WARNING: &str = "a single rotation axis cannot recover the poles: surface \
     near where the axis leaves the object is seen from almost the same directions in every \
     frame; tilt the object and capture again, or use a pan-tilt unit";

fn sweep(from: f64, to: f64, frames: usize) -> Result<Vec<f64>> {
    if frames == 0 || !from.is_finite() || !to.is_finite() {
        return Err(Error::Invalid(format!(
            "a sweep needs at least one frame and finite ends, got {frames} frames from {from} to {to} deg"
        )));
    }
    if frames == 1 {
        return Ok(vec![from]);
    }
    let step = (to - from) / (frames - 1) as f64;
    Ok((0..frames).map(|i| from + step * i as f64).collect())
}

/// Pan sweeps from `pan_from` to `pan_to` (`frames_per_sweep` frames, ends included) at each
/// of `tilts_deg`. Sweeps alternate direction so each starts where the last ended, saving a
/// full slew between sweeps.
pub fn pan_tilt_sweeps(
    tilts_deg: &[f64],
    pan_from: f64,
    pan_to: f64,
    frames_per_sweep: usize,
) -> Result<Plan> {
    if tilts_deg.is_empty() {
        return Err(Error::Invalid(
            "a pan-tilt plan needs at least one tilt".into(),
        ));
    }
    let pans = sweep(pan_from, pan_to, frames_per_sweep)?;
    let mut angles = Vec::with_capacity(pans.len() * tilts_deg.len());
    for (k, &t) in tilts_deg.iter().enumerate() {
        let forward = k % 2 == 0;
        let ordered: Box<dyn Iterator<Item = &f64>> = if forward {
            Box::new(pans.iter())
        } else {
            Box::new(pans.iter().rev())
        };
        angles.extend(ordered.map(|&p| Angles::new(p, t)));
    }
    let mut distinct: Vec<f64> = tilts_deg.to_vec();
    distinct.sort_by(f64::total_cmp);
    distinct.dedup();
    let warnings = if distinct.len() < 2 {
        vec![ONE_AXIS_WARNING.to_string()]
    } else {
        Vec::new()
    };
    Ok(Plan { angles, warnings })
}

/// One turntable sweep of `frames` frames from `from` to `to`, with [`ONE_AXIS_WARNING`].
pub fn turntable(from: f64, to: f64, frames: usize) -> Result<Plan> {
    Ok(Plan {
        angles: sweep(from, to, frames)?
            .into_iter()
            .map(Angles::pan)
            .collect(),
        warnings: vec![ONE_AXIS_WARNING.to_string()],
    })
}

/// The rotation axis of a pan sweep at `tilt_deg`, in the platform (object) frame.
pub fn sweep_axis_in_object(tilt_deg: f64) -> DVec3 {
    let t = tilt_deg.to_radians();
    DVec3::new(0.0, t.cos(), -t.sin())
}

impl Plan {
    /// Checks every frame against `limits`; the error names the frame.
    pub fn check(&self, port: &str, limits: &Limits) -> Result<()> {
        for (i, a) in self.angles.iter().enumerate() {
            limits
                .check(port, a)
                .map_err(|e| Error::Invalid(format!("plan frame {i}: {e}")))?;
        }
        Ok(())
    }

    /// The plan's turning points, for a continuous capture: the first frame, every frame
    /// after which the motion changes direction or axis (a sweep's end, a tilt step), and
    /// the last frame. Visiting them in order at a constant speed passes through every frame
    /// of the plan.
    pub fn waypoints(&self) -> Vec<Angles> {
        let a = &self.angles;
        let mut out: Vec<Angles> = Vec::new();
        let dir = |p: &Angles, q: &Angles| {
            let d = (q.pan_deg - p.pan_deg, q.tilt_deg - p.tilt_deg);
            let n = d.0.hypot(d.1);
            if n == 0.0 {
                (0.0, 0.0)
            } else {
                (d.0 / n, d.1 / n)
            }
        };
        for i in 0..a.len() {
            let turning = i == 0 || i + 1 == a.len() || {
                let (u, v) = (dir(&a[i - 1], &a[i]), dir(&a[i], &a[i + 1]));
                (u.0 - v.0).abs() + (u.1 - v.1).abs() > 1e-9
            };
            if turning && out.last() != Some(&a[i]) {
                out.push(a[i]);
            }
        }
        out
    }

    /// The distinct rotation axes (in the object frame) the plan's pan sweeps turn about.
    pub fn object_axes(&self) -> Vec<DVec3> {
        let mut tilts: Vec<f64> = self.angles.iter().map(|a| a.tilt_deg).collect();
        tilts.sort_by(f64::total_cmp);
        tilts.dedup();
        tilts.into_iter().map(sweep_axis_in_object).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stage::Angles;

    #[test]
    fn pan_tilt_plan_serpentines_over_distinct_axes() {
        let p = pan_tilt_sweeps(&[-30.0, 0.0, 30.0], -90.0, 90.0, 7).unwrap();
        assert_eq!(p.angles.len(), 21);
        assert!(p.warnings.is_empty());
        assert_eq!(p.angles[0], Angles::new(-90.0, -30.0));
        assert_eq!(p.angles[6], Angles::new(90.0, -30.0));
        assert_eq!(
            p.angles[7],
            Angles::new(90.0, 0.0),
            "second sweep runs back"
        );
        let axes = p.object_axes();
        assert_eq!(axes.len(), 3);
        // The axes are 30 deg apart in the object frame, and the stage maps each one to the
        // world vertical at its tilt.
        assert!((axes[0].angle_between(axes[1]).to_degrees() - 30.0).abs() < 1e-9);
        let q = Angles::new(0.0, 30.0).stage_rotation().as_dquat();
        assert!((q * sweep_axis_in_object(30.0) - DVec3::Y).length() < 1e-6);
        let limits = Limits {
            pan_deg: (-80.0, 80.0),
            tilt_deg: Some((-40.0, 40.0)),
        };
        let e = p.check("x", &limits).unwrap_err().to_string();
        assert!(e.contains("plan frame 0"), "{e}");
        // A continuous capture visits the sweeps' ends: there, the tilt step, and back.
        assert_eq!(
            p.waypoints(),
            vec![
                Angles::new(-90.0, -30.0),
                Angles::new(90.0, -30.0),
                Angles::new(90.0, 0.0),
                Angles::new(-90.0, 0.0),
                Angles::new(-90.0, 30.0),
                Angles::new(90.0, 30.0),
            ]
        );
        assert_eq!(
            turntable(0.0, 350.0, 36).unwrap().waypoints(),
            vec![Angles::pan(0.0), Angles::pan(350.0)]
        );
    }

    #[test]
    fn turntable_plan_warns_about_the_poles() {
        let p = turntable(0.0, 350.0, 36).unwrap();
        assert_eq!(p.angles.len(), 36);
        assert_eq!(p.angles[35], Angles::pan(350.0));
        assert!(p.warnings[0].contains("poles"));
        assert!(pan_tilt_sweeps(&[10.0, 10.0], 0.0, 1.0, 2)
            .unwrap()
            .warnings[0]
            .contains("poles"));
        assert!(turntable(0.0, 1.0, 0).is_err());
    }
}
