//! The mount calibration: where the stage's axes are in the world, and how the object sits on
//! the stage's platform.
//!
//! Model: a frame seen at stage angles `a` has the pose
//!
//! ```text
//! object_to_world = stage_to_world * R_stage(a) * object_to_platform
//! ```
//!
//! with `R_stage(a) = R_y(pan) R_x(tilt)` (see [`crate::stage`]: the pan axis is the stage's
//! +Y, the tilt axis the platform's +X, both through the stage origin), `stage_to_world` the
//! stage frame in the world (6 degrees of freedom: the axes' directions and where they cross)
//! and `object_to_platform` the object on the platform (6 more: the mesh's coordinates are the
//! scanner's, not the stage's). Where stage angles exist they give every frame's pose through
//! this model, so registration is only needed to *calibrate* it: [`fit_mount`] finds both
//! transforms by least squares from per-frame angles and registered poses, and the poses
//! recomputed from the angles share one rigid model instead of each carrying its own tracking
//! error and drift.
//!
//! Not modelled: a tilt axis that misses the pan axis (an offset between them), axes that are
//! not perpendicular, angle scale errors; each would leave a residual that
//! [`MountFit::rms_rotation_deg`] and [`MountFit::rms_translation`] report.
//!
//! With a single tilt (a turntable, or pan sweeps at one tilt) two of the twelve degrees of
//! freedom cannot be told apart from the data: a turn about the pan axis and a shift along it
//! can be moved between the two transforms. The fit then keeps those as its starting point
//! has them (a small ridge on every change).
//!
//! File (`afm-mount/1`, matrices row-major as in `capture.json`):
//!
//! ```json
//! { "format": "afm-mount/1",
//!   "stage_to_world": [[...],[...],[...],[0,0,0,1]],
//!   "object_to_platform": [[...],[...],[...],[0,0,0,1]],
//!   "fit": { "frames": 360, "rms_rotation_deg": 0.05, ... } }
//! ```

use std::path::Path;

use glam::{DMat3, DMat4, DQuat, DVec3};
use serde_json::{json, Value};

use crate::linalg::{
    cholesky_solve, levenberg_marquardt, nearest_rotation, rotation_angle_deg,
    rotation_from_vector, vector_from_rotation, LmOptions,
};
use crate::stage::Angles;
use crate::{Error, Result};

/// The value of the `format` key of a mount file.
pub const MOUNT_FORMAT: &str = "afm-mount/1";

/// A mount calibration (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Mount {
    /// The stage frame in the world.
    pub stage_to_world: DMat4,
    /// The object (mesh coordinates) on the platform.
    pub object_to_platform: DMat4,
}

impl Default for Mount {
    fn default() -> Self {
        Mount::IDENTITY
    }
}

/// `R_y(pan) R_x(tilt)` as a matrix.
pub fn stage_matrix(a: &Angles) -> DMat4 {
    DMat4::from_quat(
        DQuat::from_rotation_y(a.pan_deg.to_radians())
            * DQuat::from_rotation_x(a.tilt_deg.to_radians()),
    )
}

fn rigid(r: DMat3, t: DVec3) -> DMat4 {
    DMat4::from_cols(
        r.x_axis.extend(0.0),
        r.y_axis.extend(0.0),
        r.z_axis.extend(0.0),
        t.extend(1.0),
    )
}

fn parts(m: &DMat4) -> (DMat3, DVec3) {
    (DMat3::from_mat4(*m), m.w_axis.truncate())
}

fn rows(m: &DMat4) -> Value {
    let t = m.transpose().to_cols_array_2d();
    json!(t)
}

fn read_rigid(path: &Path, v: &Value, key: &str) -> Result<DMat4> {
    let bad = || Error::input(path, format!("\"{key}\" must be 4 rows of 4 numbers"));
    let r = v[key].as_array().filter(|r| r.len() == 4).ok_or_else(bad)?;
    let mut m = [[0.0f64; 4]; 4];
    for (i, row) in r.iter().enumerate() {
        let row = row.as_array().filter(|r| r.len() == 4).ok_or_else(bad)?;
        for (j, x) in row.iter().enumerate() {
            m[i][j] = x.as_f64().filter(|x| x.is_finite()).ok_or_else(bad)?;
        }
    }
    let mat = DMat4::from_cols_array_2d(&m).transpose();
    let r3 = DMat3::from_mat4(mat);
    let ortho = (r3.transpose() * r3 - DMat3::IDENTITY)
        .to_cols_array()
        .iter()
        .all(|e| e.abs() < 1e-6);
    if !ortho || (r3.determinant() - 1.0).abs() > 1e-6 || m[3] != [0.0, 0.0, 0.0, 1.0] {
        return Err(Error::input(
            path,
            format!("\"{key}\" is not a rigid transform"),
        ));
    }
    Ok(mat)
}

impl Mount {
    /// Both transforms identity: the stage frame is the world, the object sits at the
    /// platform's origin (what an uncalibrated capture assumes).
    pub const IDENTITY: Mount = Mount {
        stage_to_world: DMat4::IDENTITY,
        object_to_platform: DMat4::IDENTITY,
    };

    /// The object's pose at stage angles `a`.
    pub fn pose(&self, a: &Angles) -> DMat4 {
        self.stage_to_world * stage_matrix(a) * self.object_to_platform
    }

    /// The mount as JSON (the `afm-mount/1` keys, without `format`).
    pub fn to_json(&self) -> Value {
        json!({
            "stage_to_world": rows(&self.stage_to_world),
            "object_to_platform": rows(&self.object_to_platform),
        })
    }

    /// Reads an `afm-mount/1` file; errors name the file and the key.
    pub fn load(path: &Path) -> Result<Mount> {
        let v = crate::error::read_json(path, Some(MOUNT_FORMAT))?;
        Ok(Mount {
            stage_to_world: read_rigid(path, &v, "stage_to_world")?,
            object_to_platform: read_rigid(path, &v, "object_to_platform")?,
        })
    }

    /// Writes an `afm-mount/1` file (atomically), with the fit's figures when given.
    pub fn save(&self, path: &Path, fit: Option<&MountFit>) -> Result<()> {
        let mut v = self.to_json();
        v["format"] = json!(MOUNT_FORMAT);
        if let Some(f) = fit {
            v["fit"] = f.summary_json();
        }
        let text = serde_json::to_string_pretty(&v).expect("json") + "\n";
        afm_core::io::atomic_write(path, text.as_bytes())?;
        Ok(())
    }

    /// `exp(dr) R, t + dt` on both transforms, `p = [dr_s, dt_s, dr_m, dt_m]`.
    fn perturbed(&self, p: &[f64]) -> Mount {
        let (rs, ts) = parts(&self.stage_to_world);
        let (rm, tm) = parts(&self.object_to_platform);
        let v = |i: usize| DVec3::new(p[i], p[i + 1], p[i + 2]);
        Mount {
            stage_to_world: rigid(rotation_from_vector(v(0)) * rs, ts + v(3)),
            object_to_platform: rigid(rotation_from_vector(v(6)) * rm, tm + v(9)),
        }
    }
}

/// What [`fit_mount`] found.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MountFit {
    pub mount: Mount,
    /// Frames used.
    pub frames: usize,
    /// RMS and largest angle between each registered pose and the mount's pose, degrees.
    pub rms_rotation_deg: f64,
    pub max_rotation_deg: f64,
    /// RMS and largest distance between the object origins of the two, world units.
    pub rms_translation: f64,
    pub max_translation: f64,
    /// Whether the angles turn the object about more than one axis (with one, two degrees
    /// of freedom stay as the start had them; see the module docs).
    pub several_axes: bool,
}

impl MountFit {
    /// The figures recorded in `capture.json` and mount files.
    pub fn summary_json(&self) -> Value {
        json!({
            "frames": self.frames,
            "rms_rotation_deg": self.rms_rotation_deg,
            "max_rotation_deg": self.max_rotation_deg,
            "rms_translation": self.rms_translation,
            "max_translation": self.max_translation,
            "several_axes": self.several_axes,
        })
    }
}

/// The residuals of `mount` against `poses`: per frame the rotation vector (radians) of
/// `R_pose^T R_mount` and the translation difference divided by `length`.
fn residuals(mount: &Mount, angles: &[Angles], poses: &[DMat4], length: f64, out: &mut [f64]) {
    for (i, (a, p)) in angles.iter().zip(poses).enumerate() {
        let m = mount.pose(a);
        let (rm, tm) = parts(&m);
        let (rp, tp) = parts(p);
        let w = vector_from_rotation(nearest_rotation(rp.transpose() * rm));
        let d = (tm - tp) / length;
        out[6 * i..6 * i + 6].copy_from_slice(&[w.x, w.y, w.z, d.x, d.y, d.z]);
    }
}

/// A closed-form start: the platform rotation by aligning the rotation vectors of pairs of
/// frames (the object turns between frames `i` and `j` by `R_M^T (R_i^T R_j) R_M` when the
/// stage turns by `R_i^T R_j`), the stage rotation as the chordal mean of
/// `R_pose (R_stage R_M)^T`, the two translations by linear least squares.
fn closed_form(angles: &[Angles], poses: &[DMat4]) -> Option<Mount> {
    let n = angles.len();
    let stage_r: Vec<DMat3> = angles
        .iter()
        .map(|a| DMat3::from_mat4(stage_matrix(a)))
        .collect();
    let pose_r: Vec<DMat3> = poses.iter().map(|p| DMat3::from_mat4(*p)).collect();
    let mut b = DMat3::ZERO;
    let stride = (n / 400).max(1);
    for i in (0..n).step_by(stride) {
        for j in (i + 1..n).step_by(stride) {
            let ang = rotation_angle_deg(stage_r[i], stage_r[j]);
            if !(10.0..=170.0).contains(&ang) {
                continue;
            }
            let wp = vector_from_rotation(stage_r[i].transpose() * stage_r[j]);
            let wo = vector_from_rotation(pose_r[i].transpose() * pose_r[j]);
            // b += wp wo^T
            b += DMat3::from_cols(wp * wo.x, wp * wo.y, wp * wo.z);
        }
    }
    // A small pull to identity keeps the polar factor defined when every pair turns about
    // one axis (a turntable): the free turn about it stays at zero.
    let scale = b
        .to_cols_array()
        .iter()
        .map(|v| v.abs())
        .sum::<f64>()
        .max(1e-12);
    let rm = nearest_rotation(b + DMat3::IDENTITY * (1e-3 * scale));
    let mut c = DMat3::ZERO;
    for i in 0..n {
        c += pose_r[i] * (stage_r[i] * rm).transpose();
    }
    let rs = nearest_rotation(c);
    // t_pose = R_S R_stage t_M + t_S: unknowns (t_M, t_S).
    let mut ata = [0.0f64; 36];
    let mut atb = [0.0f64; 6];
    for i in 0..n {
        let a = rs * stage_r[i];
        let t = poses[i].w_axis.truncate();
        for r in 0..3 {
            let row = [
                a.col(0)[r],
                a.col(1)[r],
                a.col(2)[r],
                (r == 0) as u8 as f64,
                (r == 1) as u8 as f64,
                (r == 2) as u8 as f64,
            ];
            for p in 0..6 {
                atb[p] += row[p] * t[r];
                for q in 0..6 {
                    ata[p * 6 + q] += row[p] * row[q];
                }
            }
        }
    }
    for p in 0..6 {
        ata[p * 6 + p] += 1e-9 * (1.0 + ata[p * 6 + p]);
    }
    let x = cholesky_solve(&ata, &atb, 6)?;
    Some(Mount {
        stage_to_world: rigid(rs, DVec3::new(x[3], x[4], x[5])),
        object_to_platform: rigid(rm, DVec3::new(x[0], x[1], x[2])),
    })
}

/// Fits the mount to per-frame stage `angles` and registered `poses` (object to world) by
/// least squares on the rotation (radians) and translation (divided by `length`, e.g. the
/// object's radius, so that both count alike) differences, by Levenberg–Marquardt from
/// `start` or, without one, from a closed-form estimate. Needs at least 3 frames that turn
/// the object by 10 degrees or more between some of them.
pub fn fit_mount(
    angles: &[Angles],
    poses: &[DMat4],
    length: f64,
    start: Option<&Mount>,
) -> Result<MountFit> {
    let n = angles.len();
    if n != poses.len() {
        return Err(Error::Invalid(format!(
            "mount fit: {n} stage angles but {} poses",
            poses.len()
        )));
    }
    if n < 3 {
        return Err(Error::Solve(format!(
            "mount fit: {n} frames; at least 3 are needed"
        )));
    }
    let stage_r: Vec<DMat3> = angles
        .iter()
        .map(|a| DMat3::from_mat4(stage_matrix(a)))
        .collect();
    let spread = stage_r
        .iter()
        .map(|r| rotation_angle_deg(stage_r[0], *r))
        .fold(0.0, f64::max);
    if spread < 10.0 {
        return Err(Error::Solve(format!(
            "mount fit: the stage turns by only {spread:.1} deg over the frames; at least 10 are needed"
        )));
    }
    let tilts_differ = angles
        .iter()
        .any(|a| (a.tilt_deg - angles[0].tilt_deg).abs() > 5.0);
    let start = match start {
        Some(m) => *m,
        None => closed_form(angles, poses)
            .ok_or_else(|| Error::Solve("mount fit: the closed-form start is degenerate".into()))?,
    };
    let length = if length.is_finite() && length > 0.0 {
        length
    } else {
        1.0
    };
    // The ridge on every change fixes what the data leave free (see the module docs) and is
    // far below the data's weight where they do not.
    let ridge = 1e-4;
    let mut p = [0.0f64; 12];
    levenberg_marquardt(
        &mut p,
        6 * n + 12,
        |p, out| {
            residuals(
                &start.perturbed(p),
                angles,
                poses,
                length,
                &mut out[..6 * n],
            );
            for (o, v) in out[6 * n..].iter_mut().zip(p) {
                *o = ridge * v;
            }
        },
        LmOptions {
            max_iterations: 100,
            rel_tolerance: 1e-14,
        },
    );
    let mount = start.perturbed(&p);
    let (mut sr, mut mr, mut st, mut mt) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
    for (a, pose) in angles.iter().zip(poses) {
        let m = mount.pose(a);
        let r = rotation_angle_deg(DMat3::from_mat4(m), DMat3::from_mat4(*pose));
        let t = (m.w_axis - pose.w_axis).truncate().length();
        sr += r * r;
        mr = mr.max(r);
        st += t * t;
        mt = mt.max(t);
    }
    Ok(MountFit {
        mount,
        frames: n,
        rms_rotation_deg: (sr / n as f64).sqrt(),
        max_rotation_deg: mr,
        rms_translation: (st / n as f64).sqrt(),
        max_translation: mt,
        several_axes: tilts_differ,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mount_a() -> Mount {
        Mount {
            stage_to_world: rigid(
                rotation_from_vector(DVec3::new(0.05, -0.3, 0.02)),
                DVec3::new(0.1, -0.2, 0.05),
            ),
            object_to_platform: rigid(
                rotation_from_vector(DVec3::new(0.4, 1.1, -0.2)),
                DVec3::new(0.03, 0.12, -0.04),
            ),
        }
    }

    fn two_tilt_angles() -> Vec<Angles> {
        let mut a = Vec::new();
        for i in 0..60 {
            a.push(Angles::new(-90.0 + 3.0 * i as f64, -20.0));
        }
        for i in 0..60 {
            a.push(Angles::new(90.0 - 3.0 * i as f64, 20.0));
        }
        a
    }

    #[test]
    fn exact_poses_give_back_the_mount_from_the_closed_form_start() {
        let truth = mount_a();
        let angles = two_tilt_angles();
        let poses: Vec<DMat4> = angles.iter().map(|a| truth.pose(a)).collect();
        let fit = fit_mount(&angles, &poses, 1.0, None).unwrap();
        let m = fit.mount;
        let (rs, ts) = parts(&m.stage_to_world);
        let (rm, tm) = parts(&m.object_to_platform);
        let (rs0, ts0) = parts(&truth.stage_to_world);
        let (rm0, tm0) = parts(&truth.object_to_platform);
        assert!(rotation_angle_deg(rs, rs0) < 1e-4, "{m:?}");
        assert!(rotation_angle_deg(rm, rm0) < 1e-4, "{m:?}");
        assert!(
            (ts - ts0).length() < 1e-6 && (tm - tm0).length() < 1e-6,
            "{m:?}"
        );
        assert!(fit.rms_rotation_deg < 1e-4 && fit.rms_translation < 1e-6);
        assert!(fit.several_axes);
    }

    #[test]
    fn a_turntable_mount_reproduces_the_poses_and_file_round_trips() {
        let truth = mount_a();
        let angles: Vec<Angles> = (0..36).map(|i| Angles::pan(10.0 * i as f64)).collect();
        let poses: Vec<DMat4> = angles.iter().map(|a| truth.pose(a)).collect();
        let fit = fit_mount(&angles, &poses, 1.0, None).unwrap();
        // Two degrees of freedom are not determined by one axis, but every pose is.
        assert!(!fit.several_axes);
        assert!(
            fit.max_rotation_deg < 1e-4 && fit.max_translation < 1e-6,
            "{fit:?}"
        );
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("mount.json");
        fit.mount.save(&p, Some(&fit)).unwrap();
        let back = Mount::load(&p).unwrap();
        let a = Angles::new(33.0, 0.0);
        assert!(back.pose(&a).abs_diff_eq(fit.mount.pose(&a), 1e-12));
        std::fs::write(&p, r#"{"format":"afm-mount/1","stage_to_world":[[2,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]],"object_to_platform":[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}"#).unwrap();
        let e = Mount::load(&p).unwrap_err().to_string();
        assert!(
            e.contains("mount.json") && e.contains("stage_to_world"),
            "{e}"
        );
        let few = fit_mount(&angles[..2], &poses[..2], 1.0, None).unwrap_err();
        assert!(few.to_string().contains("3"), "{few}");
    }
}
