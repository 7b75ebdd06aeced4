//! Registration of the mesh to every frame (the paper's §5).
//!
//! * **First frame**: from marked 2D-3D correspondences ([`Correspondences`], at least 6
//!   non-coplanar points) by PnP: the direct linear transform on normalised image
//!   coordinates, then Levenberg–Marquardt on the reprojection error ([`pnp`]); or from a
//!   given pose.
//! * **Tracking**: Shi-Tomasi corners ([`shi_tomasi`]) inside the object's image (the mesh
//!   rasterised at the current pose, eroded away from the silhouette), lifted onto the mesh
//!   by casting each corner's exact ray at the triangles the rasteriser saw around it. Every
//!   lifted point is a *landmark* kept for the whole sequence (reference patch, the window of
//!   surface points behind it, object position). Per frame: pyramidal Lucas–Kanade
//!   ([`track_lk`], Bouguet's iteration, forward-backward check) from the previous frame,
//!   then alignment to the landmark's *fixed* reference patch at the window the geometry
//!   predicts (translation, affine correction, gain, offset, gain gradient); a robust pose by
//!   RANSAC (4-point samples solved by LM from the constant-velocity prediction) and LM on the
//!   inliers; landmarks that face the camera again are found by an NCC search around their
//!   predicted position (refused when a second peak is nearly as good: repetitive texture);
//!   new corners are lifted where fewer than [`RegisterOptions::min_points`] remain.
//! * **Loop closure and adjustment**: when enough landmarks found again after a long absence
//!   agree on a pose but not with the tracked one, every pose so far is adjusted jointly
//!   (each landmark is its reference ray lifted onto the mesh at its reference frame's pose,
//!   so no point unknowns) and every landmark re-lifted; the same adjustment runs over the
//!   whole sequence at the end.
//! * **Report**: per frame the tracked and inlier counts, RMS reprojection error,
//!   re-detections, landmarks found again and loop closures ([`FrameReport`]); the poses are
//!   written as `object_to_world`.
//!
//! Accuracy (synthetic textured sphere, 256x256, 1% noise, 2°/frame): 360 frames about two
//! axes, mean rotation error 0.17°, 0.08° at the last frame (the ignored
//! `registration_360_frames_two_axes_table` test prints the table; ARCHITECTURE.md).
//!
//! Correspondence file (`afm-correspondences/1`), pixels with centres at `x + 0.5`, object
//! points in the mesh's object space:
//!
//! ```json
//! { "format": "afm-correspondences/1", "frame": 0,
//!   "points": [ { "pixel": [412.5, 220.0], "object": [0.10, 0.52, -0.03] }, ... ] }
//! ```
//!
//! A pose file for `--first-pose` is `{"object_to_world": [[...],[...],[...],[0,0,0,1]]}`
//! (row-major as in `capture.json`).

use std::path::Path;

use glam::{DMat3, DMat4, DVec2, DVec3, Mat4, Vec3};
use serde_json::{json, Value};

use crate::calibrate::{gaussian_blur, GrayImage};
use crate::linalg::{
    levenberg_marquardt, nearest_rotation, null_vector, rotation_angle_deg, rotation_from_vector,
    LmOptions,
};
use crate::mount::{fit_mount, Mount, MountFit};
use crate::stage::Angles;
use crate::{Error, Result};
use afm_core::camera::{Camera, Projection};
use afm_core::capture::Capture;
use afm_core::mesh::Mesh;
use afm_core::raster::rasterize;

/// The value of the `format` key of a correspondence file.
pub const CORRESPONDENCES_FORMAT: &str = "afm-correspondences/1";

/// Pinhole intrinsics of a capture camera, f64.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pinhole {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Pinhole {
    /// The pinhole of `camera`; an orthographic camera is an error.
    pub fn of(camera: &Camera) -> Result<Pinhole> {
        match camera.projection {
            Projection::Pinhole { fl_x, fl_y, cx, cy } => Ok(Pinhole {
                fx: fl_x as f64,
                fy: fl_y as f64,
                cx: cx as f64,
                cy: cy as f64,
            }),
            Projection::Orthographic { .. } => Err(Error::Invalid(
                "registration needs a pinhole camera (the capture's camera is orthographic)".into(),
            )),
        }
    }

    /// Projects a camera-space point; `None` behind the camera.
    pub fn project(&self, p: DVec3) -> Option<DVec2> {
        (p.z > 1e-9)
            .then(|| DVec2::new(self.fx * p.x / p.z + self.cx, self.fy * p.y / p.z + self.cy))
    }
}

/// A rigid object-to-camera transform `p_cam = r p_obj + t`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    pub r: DMat3,
    pub t: DVec3,
}

impl Pose {
    /// As a 4x4 matrix.
    pub fn to_mat4(&self) -> DMat4 {
        DMat4::from_cols(
            self.r.x_axis.extend(0.0),
            self.r.y_axis.extend(0.0),
            self.r.z_axis.extend(0.0),
            self.t.extend(1.0),
        )
    }

    /// From a rigid 4x4 matrix.
    pub fn from_mat4(m: DMat4) -> Pose {
        Pose {
            r: nearest_rotation(DMat3::from_mat4(m)),
            t: m.w_axis.truncate(),
        }
    }

    /// `exp(dr) * self` with translation `t + dt`: the local parametrisation of the solvers.
    fn perturbed(&self, p: &[f64]) -> Pose {
        Pose {
            r: rotation_from_vector(DVec3::new(p[0], p[1], p[2])) * self.r,
            t: self.t + DVec3::new(p[3], p[4], p[5]),
        }
    }

    fn apply(&self, x: DVec3) -> DVec3 {
        self.r * x + self.t
    }

    /// The inverse transform (camera to object).
    pub fn inverse(&self) -> Pose {
        let rt = self.r.transpose();
        Pose {
            r: rt,
            t: -(rt * self.t),
        }
    }
}

/// Marked 2D-3D correspondences of one frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Correspondences {
    /// The frame they were marked in.
    pub frame: usize,
    /// `(pixel, object point)` pairs.
    pub points: Vec<(DVec2, DVec3)>,
}

impl Correspondences {
    /// Reads an `afm-correspondences/1` file; errors name the file and the key.
    pub fn load(path: &Path) -> Result<Correspondences> {
        let v = crate::error::read_json(path, Some(CORRESPONDENCES_FORMAT))?;
        let frame = match v.get("frame") {
            None => 0,
            Some(f) => f
                .as_u64()
                .ok_or_else(|| Error::input(path, "\"frame\" must be a frame index"))?
                as usize,
        };
        let list = v["points"]
            .as_array()
            .ok_or_else(|| Error::input(path, "\"points\" missing or not an array"))?;
        let nums = |p: &Value, key: &str, i: usize, n: usize| -> Result<Vec<f64>> {
            let a = p[key].as_array().filter(|a| a.len() == n).ok_or_else(|| {
                Error::input(path, format!("\"points[{i}].{key}\" must be {n} numbers"))
            })?;
            a.iter()
                .map(|x| {
                    x.as_f64().filter(|x| x.is_finite()).ok_or_else(|| {
                        Error::input(
                            path,
                            format!("\"points[{i}].{key}\" must be finite numbers"),
                        )
                    })
                })
                .collect()
        };
        let mut points = Vec::with_capacity(list.len());
        for (i, p) in list.iter().enumerate() {
            let px = nums(p, "pixel", i, 2)?;
            let ob = nums(p, "object", i, 3)?;
            points.push((DVec2::new(px[0], px[1]), DVec3::new(ob[0], ob[1], ob[2])));
        }
        if points.len() < 6 {
            return Err(Error::input(
                path,
                format!(
                    "{} points; PnP needs at least 6 (not all coplanar)",
                    points.len()
                ),
            ));
        }
        Ok(Correspondences { frame, points })
    }

    /// Writes the file (atomically).
    pub fn save(&self, path: &Path) -> Result<()> {
        let v = json!({
            "format": CORRESPONDENCES_FORMAT,
            "frame": self.frame,
            "points": self.points.iter().map(|(p, x)| json!({"pixel": [p.x, p.y], "object": [x.x, x.y, x.z]})).collect::<Vec<_>>(),
        });
        let text = serde_json::to_string_pretty(&v).expect("json") + "\n";
        afm_core::io::atomic_write(path, text.as_bytes())?;
        Ok(())
    }
}

/// Reads a pose file `{"object_to_world": [[..],[..],[..],[0,0,0,1]]}` (row-major).
pub fn load_pose(path: &Path) -> Result<Mat4> {
    let v = crate::error::read_json(path, None)?;
    let rows = v["object_to_world"]
        .as_array()
        .filter(|r| r.len() == 4)
        .ok_or_else(|| Error::input(path, "\"object_to_world\" must be 4 rows of 4 numbers"))?;
    let mut m = [[0.0f32; 4]; 4];
    for (i, r) in rows.iter().enumerate() {
        let r = r.as_array().filter(|r| r.len() == 4).ok_or_else(|| {
            Error::input(path, format!("\"object_to_world[{i}]\" must be 4 numbers"))
        })?;
        for (j, x) in r.iter().enumerate() {
            m[i][j] = x.as_f64().ok_or_else(|| {
                Error::input(
                    path,
                    format!("\"object_to_world[{i}][{j}]\" is not a number"),
                )
            })? as f32;
        }
    }
    let mat = Mat4::from_cols_array_2d(&m).transpose();
    let r = glam::Mat3::from_mat4(mat);
    let ortho = (r.transpose() * r - glam::Mat3::IDENTITY)
        .to_cols_array()
        .iter()
        .all(|e| e.abs() < 1e-3);
    if !ortho || (r.determinant() - 1.0).abs() > 1e-3 || m[3] != [0.0, 0.0, 0.0, 1.0] {
        return Err(Error::input(
            path,
            "\"object_to_world\" is not a rigid transform",
        ));
    }
    Ok(mat)
}

/// Reprojection residuals of `pose` (pixels), `2n` values; points behind the camera get a
/// large residual.
fn reprojection(k: &Pinhole, pose: &Pose, pts: &[(DVec2, DVec3)], out: &mut [f64]) {
    for (i, (px, x)) in pts.iter().enumerate() {
        match k.project(pose.apply(*x)) {
            Some(p) => {
                out[2 * i] = p.x - px.x;
                out[2 * i + 1] = p.y - px.y;
            }
            None => {
                out[2 * i] = 1e4;
                out[2 * i + 1] = 1e4;
            }
        }
    }
}

/// LM on the reprojection error from `start`; returns the pose and RMS error (pixels).
pub fn refine_pose(
    k: &Pinhole,
    start: &Pose,
    pts: &[(DVec2, DVec3)],
    iterations: usize,
) -> (Pose, f64) {
    let mut p = [0.0; 6];
    levenberg_marquardt(
        &mut p,
        2 * pts.len(),
        |p, out| reprojection(k, &start.perturbed(p), pts, out),
        LmOptions {
            max_iterations: iterations,
            rel_tolerance: 1e-10,
        },
    );
    let pose = start.perturbed(&p);
    let mut r = vec![0.0; 2 * pts.len()];
    reprojection(k, &pose, pts, &mut r);
    let rms = (r.iter().map(|e| e * e).sum::<f64>() / pts.len().max(1) as f64).sqrt();
    (pose, rms)
}

/// PnP from at least 6 non-coplanar correspondences: DLT on normalised image coordinates
/// (with Hartley normalisation of the object points), the nearest rotation, then LM.
/// Returns the object-to-camera pose and its RMS reprojection error in pixels.
pub fn pnp(k: &Pinhole, pts: &[(DVec2, DVec3)]) -> Result<(Pose, f64)> {
    let n = pts.len();
    if n < 6 {
        return Err(Error::Solve(format!(
            "PnP needs at least 6 correspondences, got {n}"
        )));
    }
    let c = pts.iter().map(|p| p.1).sum::<DVec3>() / n as f64;
    let s =
        3f64.sqrt() / (pts.iter().map(|p| (p.1 - c).length()).sum::<f64>() / n as f64).max(1e-12);
    let mut a = vec![0.0; 2 * n * 12];
    for (i, (px, x)) in pts.iter().enumerate() {
        let u = (px.x - k.cx) / k.fx;
        let v = (px.y - k.cy) / k.fy;
        let xn = (*x - c) * s;
        let (x, y, z) = (xn.x, xn.y, xn.z);
        a[(2 * i) * 12..(2 * i + 1) * 12].copy_from_slice(&[
            x,
            y,
            z,
            1.0,
            0.0,
            0.0,
            0.0,
            0.0,
            -u * x,
            -u * y,
            -u * z,
            -u,
        ]);
        a[(2 * i + 1) * 12..(2 * i + 2) * 12].copy_from_slice(&[
            0.0,
            0.0,
            0.0,
            0.0,
            x,
            y,
            z,
            1.0,
            -v * x,
            -v * y,
            -v * z,
            -v,
        ]);
    }
    let p = null_vector(&a, 2 * n, 12);
    let m = DMat3::from_cols(
        DVec3::new(p[0], p[4], p[8]),
        DVec3::new(p[1], p[5], p[9]),
        DVec3::new(p[2], p[6], p[10]),
    );
    let mut t = DVec3::new(p[3], p[7], p[11]);
    let det = m.determinant();
    if !det.is_finite() || det.abs() < 1e-300 {
        return Err(Error::Solve(
            "PnP: degenerate points (all coplanar or collinear?)".into(),
        ));
    }
    // P is known up to a scale of either sign; det(M / scale) = +1 fixes both.
    let scale = det.cbrt();
    let r = nearest_rotation(m * (1.0 / scale));
    t /= scale;
    // Undo the normalisation: p_cam = R s (X - c) + t  => per unit object: R' = R, t' = t - R s c, scaled by 1/s.
    let pose = Pose {
        r,
        t: (t - r * (c * s)) / s,
    };
    let (pose, rms) = refine_pose(k, &pose, pts, 100);
    if pts.iter().any(|(_, x)| pose.apply(*x).z <= 0.0) {
        return Err(Error::Solve(
            "PnP: no pose puts every point in front of the camera".into(),
        ));
    }
    Ok((pose, rms))
}

// ---------------------------------------------------------------------------------------
// Features

/// Shi-Tomasi corners: the smaller eigenvalue of the 5x5 structure tensor of the image
/// (blurred with sigma 1), local maxima above `quality` times the best, at least
/// `min_distance` pixels from each other and from `avoid`, where `allowed(x, y)` holds, the
/// strongest first, at most `max`. Positions are pixel centres (`x + 0.5`).
pub fn shi_tomasi(
    img: &GrayImage,
    max: usize,
    quality: f32,
    min_distance: f64,
    allowed: impl Fn(u32, u32) -> bool,
    avoid: &[DVec2],
) -> Vec<DVec2> {
    let b = gaussian_blur(img, 1.0);
    let (w, h) = (img.width as i64, img.height as i64);
    let mut gxx = vec![0.0f32; b.data.len()];
    let mut gxy = vec![0.0f32; b.data.len()];
    let mut gyy = vec![0.0f32; b.data.len()];
    for y in 0..h {
        for x in 0..w {
            let gx = 0.5 * (b.at(x + 1, y) - b.at(x - 1, y));
            let gy = 0.5 * (b.at(x, y + 1) - b.at(x, y - 1));
            let k = (y * w + x) as usize;
            gxx[k] = gx * gx;
            gxy[k] = gx * gy;
            gyy[k] = gy * gy;
        }
    }
    let mut score = vec![0.0f32; b.data.len()];
    let mut best = 0.0f32;
    for y in 3..h - 3 {
        for x in 3..w - 3 {
            let (mut a, mut bb, mut c) = (0.0, 0.0, 0.0);
            for dy in -2..=2 {
                for dx in -2..=2 {
                    let k = ((y + dy) * w + x + dx) as usize;
                    a += gxx[k];
                    bb += gxy[k];
                    c += gyy[k];
                }
            }
            let l = 0.5 * (a + c) - (0.25 * (a - c) * (a - c) + bb * bb).sqrt();
            let k = (y * w + x) as usize;
            score[k] = l;
            if allowed(x as u32, y as u32) {
                best = best.max(l);
            }
        }
    }
    if best <= 0.0 {
        return Vec::new();
    }
    let mut cand: Vec<(f32, i64, i64)> = Vec::new();
    for y in 3..h - 3 {
        for x in 3..w - 3 {
            let s = score[(y * w + x) as usize];
            if s < quality * best || !allowed(x as u32, y as u32) {
                continue;
            }
            let is_max = (-1..=1).all(|dy: i64| {
                (-1..=1).all(|dx: i64| {
                    (dx, dy) == (0, 0) || score[((y + dy) * w + x + dx) as usize] <= s
                })
            });
            if is_max {
                cand.push((s, x, y));
            }
        }
    }
    cand.sort_by(|a, b| b.0.total_cmp(&a.0));
    let mut out: Vec<DVec2> = Vec::new();
    let d2 = min_distance * min_distance;
    for (_, x, y) in cand {
        let p = DVec2::new(x as f64 + 0.5, y as f64 + 0.5);
        if out
            .iter()
            .chain(avoid)
            .any(|q| (*q - p).length_squared() < d2)
        {
            continue;
        }
        out.push(p);
        if out.len() >= max {
            break;
        }
    }
    out
}

/// An image pyramid for Lucas–Kanade: level 0 the image, each next level half the size
/// (2x2 means of a lightly blurred level).
#[derive(Clone, Debug)]
pub struct Pyramid {
    pub levels: Vec<GrayImage>,
}

impl Pyramid {
    /// Builds `levels` levels (level 0 blurred with sigma 1; fewer when the image gets smaller than 16 pixels).
    pub fn new(img: &GrayImage, levels: usize) -> Pyramid {
        // Level 0 is lightly smoothed too: bilinear interpolation of sharp edges biases
        // sub-pixel displacements by up to a tenth of a pixel.
        let mut out = vec![gaussian_blur(img, 1.0)];
        while out.len() < levels.max(1) {
            let prev = gaussian_blur(out.last().expect("level"), 0.7);
            let (w, h) = (prev.width / 2, prev.height / 2);
            if w < 16 || h < 16 {
                break;
            }
            let mut data = Vec::with_capacity((w * h) as usize);
            for y in 0..h as i64 {
                for x in 0..w as i64 {
                    data.push(
                        0.25 * (prev.at(2 * x, 2 * y)
                            + prev.at(2 * x + 1, 2 * y)
                            + prev.at(2 * x, 2 * y + 1)
                            + prev.at(2 * x + 1, 2 * y + 1)),
                    );
                }
            }
            out.push(GrayImage {
                width: w,
                height: h,
                data,
            });
        }
        Pyramid { levels: out }
    }
}

/// Pyramidal Lucas–Kanade (Bouguet): where the point `p` of `prev` (pixel coordinates,
/// centres at `x + 0.5`) is in `next`, starting from the displacement `guess`, with a
/// `(2 half + 1)^2` window. `None` when the window has no texture or leaves the image.
pub fn track_lk(
    prev: &Pyramid,
    next: &Pyramid,
    p: DVec2,
    guess: DVec2,
    half: i64,
) -> Option<DVec2> {
    let levels = prev.levels.len().min(next.levels.len());
    let mut g = guess / (1u64 << (levels - 1)) as f64;
    let sample = |img: &GrayImage, q: DVec2| img.bilinear(q.x - 0.5, q.y - 0.5) as f64;
    let n = (2 * half + 1) as usize;
    let mut tmpl = vec![0.0f64; n * n];
    let mut grads = vec![DVec2::ZERO; n * n];
    for l in (0..levels).rev() {
        let scale = (1u64 << l) as f64;
        let (ip, jn) = (&prev.levels[l], &next.levels[l]);
        let pl = p / scale;
        let (mut a, mut b, mut c) = (0.0, 0.0, 0.0);
        for dy in -half..=half {
            for dx in -half..=half {
                let q = pl + DVec2::new(dx as f64, dy as f64);
                let k = ((dy + half) * (2 * half + 1) + dx + half) as usize;
                tmpl[k] = sample(ip, q);
                let gx = 0.5 * (sample(ip, q + DVec2::X) - sample(ip, q - DVec2::X));
                let gy = 0.5 * (sample(ip, q + DVec2::Y) - sample(ip, q - DVec2::Y));
                grads[k] = DVec2::new(gx, gy);
                a += gx * gx;
                b += gx * gy;
                c += gy * gy;
            }
        }
        let det = a * c - b * b;
        let min_eig = 0.5 * (a + c) - (0.25 * (a - c) * (a - c) + b * b).sqrt();
        if det <= 1e-12 || min_eig / (n * n) as f64 <= 1e-7 {
            return None;
        }
        let mut d = DVec2::ZERO;
        for _ in 0..30 {
            let mut e = DVec2::ZERO;
            for dy in -half..=half {
                for dx in -half..=half {
                    let k = ((dy + half) * (2 * half + 1) + dx + half) as usize;
                    let q = pl + g + d + DVec2::new(dx as f64, dy as f64);
                    let diff = tmpl[k] - sample(jn, q);
                    e += grads[k] * diff;
                }
            }
            let step = DVec2::new((c * e.x - b * e.y) / det, (a * e.y - b * e.x) / det);
            d += step;
            if step.length() < 0.005 {
                break;
            }
        }
        if l > 0 {
            g = 2.0 * (g + d);
        } else {
            g += d;
        }
    }
    // Affine refinement at full resolution: the window's motion is not a pure translation
    // on a turning object (foreshortening), and a translation-only fit would follow the
    // gradient-weighted centroid of the window rather than its centre, drifting over frames.
    g = affine_refine(&prev.levels[0], &next.levels[0], p, g, half).unwrap_or(g);
    let q = p + g;
    let (w, h) = (prev.levels[0].width as f64, prev.levels[0].height as f64);
    (q.is_finite() && q.x >= 0.0 && q.y >= 0.0 && q.x < w && q.y < h).then_some(q)
}

/// Forward-additive affine Lucas–Kanade with a linear gain and an offset: `next(p + d + A w)
/// = (1 + a + g.w) prev(p + w) + b` over the window offsets `w`, from `d = guess`, `A = 0`; returns
/// `d` (the motion of the window's centre). The affine part absorbs foreshortening (a
/// translation-only fit follows the window's gradient-weighted centroid, not its centre),
/// the gain and offset the shading change of a surface turning under fixed lighting, and
/// the gain's gradient `g` the shading that stays put in the image while the texture moves
/// through it (a turning sphere keeps its normal field; a constant gain would make the
/// static shading gradient hold the window back).
fn affine_refine(
    prev: &GrayImage,
    next: &GrayImage,
    p: DVec2,
    guess: DVec2,
    half: i64,
) -> Option<DVec2> {
    const N: usize = 10;
    let sample = |img: &GrayImage, q: DVec2| img.bilinear(q.x - 0.5, q.y - 0.5) as f64;
    let n = (2 * half + 1) as usize;
    let mut rows: Vec<([f64; N], f64, DVec2)> = Vec::with_capacity(n * n);
    let mut hess = [0.0f64; N * N];
    for dy in -half..=half {
        for dx in -half..=half {
            let w = DVec2::new(dx as f64, dy as f64);
            let q = p + w;
            let gx = 0.5 * (sample(prev, q + DVec2::X) - sample(prev, q - DVec2::X));
            let gy = 0.5 * (sample(prev, q + DVec2::Y) - sample(prev, q - DVec2::Y));
            let t = sample(prev, q);
            let j = [
                gx,
                gy,
                gx * w.x,
                gx * w.y,
                gy * w.x,
                gy * w.y,
                -t,
                -1.0,
                -t * w.x,
                -t * w.y,
            ];
            for a in 0..N {
                for b in 0..N {
                    hess[a * N + b] += j[a] * j[b];
                }
            }
            rows.push((j, t, w));
        }
    }
    for a in 0..N {
        hess[a * N + a] *= 1.0 + 1e-6;
    }
    let mut x = [guess.x, guess.y, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    for _ in 0..30 {
        let mut b = [0.0f64; N];
        for (j, t, w) in &rows {
            let q = p
                + DVec2::new(x[0], x[1])
                + DVec2::new(x[2] * w.x + x[3] * w.y, x[4] * w.x + x[5] * w.y)
                + *w;
            let e = (1.0 + x[6] + x[8] * w.x + x[9] * w.y) * t + x[7] - sample(next, q);
            for a in 0..N {
                b[a] += j[a] * e;
            }
        }
        let step = crate::linalg::cholesky_solve(&hess, &b, N)?;
        for a in 0..N {
            x[a] += step[a];
        }
        if x[2..6].iter().any(|v| v.abs() > 0.5) || x[6].abs() > 0.5 {
            return None;
        }
        if step[0].hypot(step[1]) < 0.001 {
            break;
        }
    }
    let d = DVec2::new(x[0], x[1]);
    ((d - guess).length() < 2.0).then_some(d)
}

// ---------------------------------------------------------------------------------------
// Reference patches: a landmark's appearance where it was lifted

/// The appearance of a landmark in its reference frame: the blurred level-0 image around
/// the reference pixel, `(2 half + 1)^2` values at integer offsets, row-major.
#[derive(Clone, Debug)]
struct Patch {
    half: i64,
    vals: Vec<f64>,
}

impl Patch {
    /// Samples `img` (pixel centres at `x + 0.5`) around `p`.
    fn new(img: &GrayImage, p: DVec2, half: i64) -> Patch {
        let sample = |q: DVec2| img.bilinear(q.x - 0.5, q.y - 0.5) as f64;
        let n = (2 * half + 1) as usize;
        let mut vals = Vec::with_capacity(n * n);
        for dy in -half..=half {
            for dx in -half..=half {
                vals.push(sample(p + DVec2::new(dx as f64, dy as f64)));
            }
        }
        Patch { half, vals }
    }

    fn offsets(&self) -> impl Iterator<Item = DVec2> + '_ {
        let h = self.half;
        (-h..=h).flat_map(move |dy| (-h..=h).map(move |dx| DVec2::new(dx as f64, dy as f64)))
    }
}

/// Normalised cross-correlation of two equally long value lists (0 when either is flat).
fn ncc(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len() as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        let (x, y) = (x - ma, y - mb);
        sab += x * y;
        saa += x * x;
        sbb += y * y;
    }
    if saa <= 1e-12 || sbb <= 1e-12 {
        0.0
    } else {
        sab / (saa * sbb).sqrt()
    }
}

/// Aligns a reference patch into `img`. `pred[k]` is where the geometry puts the surface
/// point seen at window offset `k` of the reference (the landmark's window of surface points
/// projected at the current pose estimate, shifted so that its centre is at the start
/// position); the fit finds the translation `d` and affine correction `A` with
/// `img(pred_k + d + A (pred_k - pred_c)) = (1 + a + g.w_k) patch(w_k) + b`, `pred_c` the
/// centre. Gauss–Newton with the image's gradients at the warped positions; the gain, offset
/// and gain gradient absorb the shading change of a surface turning under fixed light.
/// Returns the centre's position and the NCC of the patch with the aligned window, or `None`
/// when the fit diverges, moves more than `max_shift_px`, or the correction grows large.
///
/// Why the predicted window rather than an affine warp of the reference: the image of a
/// curved surface is not an affine map of its image from another view, and fitting one moves
/// the centre by about `H E[w^2] / 2` (`H` the map's second derivative): on a sphere of 95
/// pixels' radius turned by 30 degrees that is 0.05 px for a 15x15 window, always behind the
/// motion. Aligning to the *fixed* reference (instead of frame to frame, or to a reference
/// renewed every few degrees) keeps that and every other small bias from accumulating over a
/// landmark's lifetime; removing the curvature bias keeps it from accumulating over the lift
/// generations, since each lift is made at a pose fitted to these positions.
fn align_patch(
    patch: &Patch,
    img: &GrayImage,
    pred: &[DVec2],
    max_shift_px: f64,
) -> Option<(DVec2, f64)> {
    const N: usize = 10;
    let sample = |q: DVec2| img.bilinear(q.x - 0.5, q.y - 0.5) as f64;
    let c = pred[pred.len() / 2];
    let mut x = [0.0f64; N];
    let warp = |x: &[f64; N], p: DVec2| {
        let r = p - c;
        p + DVec2::new(x[0], x[1]) + DVec2::new(x[2] * r.x + x[3] * r.y, x[4] * r.x + x[5] * r.y)
    };
    let mut seen = vec![0.0; pred.len()];
    for _ in 0..30 {
        let mut hess = [0.0f64; N * N];
        let mut b = [0.0f64; N];
        for (((p, w), t), v) in pred
            .iter()
            .zip(patch.offsets())
            .zip(&patch.vals)
            .zip(&mut seen)
        {
            let q = warp(&x, *p);
            let g = DVec2::new(
                0.5 * (sample(q + DVec2::X) - sample(q - DVec2::X)),
                0.5 * (sample(q + DVec2::Y) - sample(q - DVec2::Y)),
            );
            let r = *p - c;
            let j = [
                g.x,
                g.y,
                g.x * r.x,
                g.x * r.y,
                g.y * r.x,
                g.y * r.y,
                -t,
                -1.0,
                -t * w.x,
                -t * w.y,
            ];
            *v = sample(q);
            let e = (1.0 + x[6] + x[8] * w.x + x[9] * w.y) * t + x[7] - *v;
            for a in 0..N {
                b[a] += j[a] * e;
                for bb in a..N {
                    hess[a * N + bb] += j[a] * j[bb];
                }
            }
        }
        for a in 0..N {
            for bb in 0..a {
                hess[a * N + bb] = hess[bb * N + a];
            }
            hess[a * N + a] *= 1.0 + 1e-6;
        }
        let step = crate::linalg::cholesky_solve(&hess, &b, N)?;
        for a in 0..N {
            x[a] += step[a];
        }
        if x[2..6].iter().any(|v| v.abs() > 0.5)
            || x[6].abs() > 0.5
            || x[0].hypot(x[1]) > max_shift_px
        {
            return None;
        }
        if step[0].hypot(step[1]) < 0.001 {
            break;
        }
    }
    for (p, v) in pred.iter().zip(&mut seen) {
        *v = sample(warp(&x, *p));
    }
    Some((c + DVec2::new(x[0], x[1]), ncc(&patch.vals, &seen)))
}

/// The integer shift `s` within `radius_px` that maximises the NCC of the patch, placed at
/// the predicted window positions `pred` (see [`align_patch`]) moved by `s`, with `img`;
/// returns the window moved by the best shift, that NCC and the NCC of the second-best
/// peak (one nearly as good means a repetitive texture: the match is ambiguous). Used to find a landmark again after it was out of view, when the pose may have
/// drifted by a few pixels' worth.
fn search_patch(
    patch: &Patch,
    img: &GrayImage,
    pred: &[DVec2],
    radius_px: i64,
) -> (Vec<DVec2>, f64, f64) {
    let sample = |q: DVec2| img.bilinear(q.x - 0.5, q.y - 0.5) as f64;
    let side = (2 * radius_px + 1) as usize;
    let mut scores = Vec::with_capacity(side * side);
    let mut seen = vec![0.0; pred.len()];
    for sy in -radius_px..=radius_px {
        for sx in -radius_px..=radius_px {
            let s = DVec2::new(sx as f64, sy as f64);
            for (v, p) in seen.iter_mut().zip(pred) {
                *v = sample(*p + s);
            }
            scores.push((s, ncc(&patch.vals, &seen)));
        }
    }
    // Peaks: shifts whose NCC is the largest of their 3x3 neighbourhood. Along an edge of the
    // texture the NCC falls off slowly but has no second peak, so comparing peaks (not
    // merely distant shifts) tells a repeated texture from an edge.
    let at = |x: i64, y: i64| -> f64 {
        if x.abs() > radius_px || y.abs() > radius_px {
            f64::NEG_INFINITY
        } else {
            scores[((y + radius_px) * (2 * radius_px + 1) + x + radius_px) as usize].1
        }
    };
    let mut peaks: Vec<(DVec2, f64)> = scores
        .iter()
        .copied()
        .filter(|(s, v)| {
            let (x, y) = (s.x as i64, s.y as i64);
            (-1..=1).all(|dy| (-1..=1).all(|dx| (dx, dy) == (0, 0) || at(x + dx, y + dy) <= *v))
        })
        .collect();
    peaks.sort_by(|a, b| b.1.total_cmp(&a.1));
    let best = peaks
        .first()
        .copied()
        .unwrap_or((DVec2::ZERO, f64::NEG_INFINITY));
    let second = peaks.get(1).map_or(f64::NEG_INFINITY, |p| p.1);
    (pred.iter().map(|p| *p + best.0).collect(), best.1, second)
}

// ---------------------------------------------------------------------------------------
// The tracker

/// Options of [`register_sequence`].
#[derive(Clone, Debug)]
pub struct RegisterOptions {
    /// Most points tracked at once.
    pub max_points: usize,
    /// Lift new corners when fewer than this many points survive a frame.
    pub min_points: usize,
    /// Lucas–Kanade window half-size (pixels at each level), also the reference patch's.
    pub window_half: i64,
    /// Pyramid levels.
    pub levels: usize,
    /// RANSAC hypotheses per frame.
    pub ransac_iterations: usize,
    /// Inlier threshold, pixels.
    pub inlier_px: f64,
    /// Forward-backward tracking threshold, pixels.
    pub fb_px: f64,
    /// Pixels kept between the silhouette and a tracked point (more than the window).
    pub erode_px: u32,
    /// Smallest distance between corners, pixels.
    pub min_distance_px: f64,
    /// Smallest cosine between a point's normal and its view direction: grazing points
    /// track worst (foreshortening changes fastest there) and bias the pose most.
    pub min_cos: f64,
    /// Smallest cosine at which a corner is *lifted*: a pixel's error moves the lifted point
    /// by `1 / cos` along the surface, so new points are taken where the surface faces the
    /// camera, and tracked from there down to `min_cos`.
    pub lift_min_cos: f64,
    /// Points whose residual exceeds 3x the median (but at least this, pixels) are dropped.
    pub prune_px: f64,
    /// How far (pixels) around its predicted position a landmark that comes back into view
    /// is searched for.
    pub reacquire_radius_px: i64,
    /// Smallest NCC between a landmark's reference patch and its aligned window.
    pub min_ncc: f64,
    /// Levenberg–Marquardt iterations of each adjustment of all poses (loop closures and
    /// the final one; 0: keep the tracker's poses).
    pub bundle_iterations: usize,
    /// Fewest frames between two loop closures.
    pub closure_interval: usize,
    /// A loop is closed when the anchors' median residual at the tracked pose exceeds this,
    /// pixels.
    pub closure_px: f64,
    /// Huber scale of the final adjustment, pixels.
    pub bundle_huber_px: f64,
    /// Seed of the RANSAC sampling.
    pub seed: u64,
}

impl Default for RegisterOptions {
    fn default() -> Self {
        RegisterOptions {
            max_points: 200,
            min_points: 120,
            window_half: 7,
            levels: 3,
            ransac_iterations: 40,
            inlier_px: 1.5,
            fb_px: 0.5,
            erode_px: 9,
            min_distance_px: 5.0,
            min_cos: 0.7,
            lift_min_cos: 0.8,
            prune_px: 0.5,
            reacquire_radius_px: 8,
            min_ncc: 0.9,
            bundle_iterations: 10,
            closure_interval: 10,
            closure_px: 0.5,
            bundle_huber_px: 1.0,
            seed: 7,
        }
    }
}

/// What happened at one frame.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameReport {
    pub frame: usize,
    /// Points tracked into this frame (before RANSAC).
    pub tracked: usize,
    /// Inliers of the pose.
    pub inliers: usize,
    /// RMS reprojection error of the inliers, pixels.
    pub rms_px: f64,
    /// Corners lifted after this frame's pose.
    pub added: usize,
    /// Landmarks lifted in earlier frames found again in this one.
    pub reacquired: usize,
    /// Whether a loop was closed at this frame (landmarks of an earlier stretch found
    /// again, every pose so far adjusted).
    pub loop_closed: bool,
    /// Rotation from the previous frame's pose, degrees.
    pub step_deg: f64,
}

/// The result of a registration.
#[derive(Clone, Debug)]
pub struct Registration {
    /// `object_to_world` per frame.
    pub poses: Vec<Mat4>,
    pub reports: Vec<FrameReport>,
    /// Surface points lifted onto the mesh (object space), for the whole sequence.
    pub landmarks: usize,
    /// Landmark observations recorded by the tracker (inputs of the final adjustment).
    pub observations: usize,
    /// The adjustments made at loop closures, in order.
    pub closures: Vec<BundleReport>,
    /// The final adjustment, when run.
    pub bundle: Option<BundleReport>,
    /// The mount fitted to these poses and the capture's stage angles
    /// ([`register_capture`] with [`MountRefinement::Refine`]).
    pub mount: Option<MountFit>,
}

impl Registration {
    /// The summary recorded in `capture.json` (`stage.registration`).
    pub fn summary_json(&self) -> Value {
        let n = self.reports.len().max(1) as f64;
        let mean_rms = self.reports.iter().map(|r| r.rms_px).sum::<f64>() / n;
        let worst = self.reports.iter().map(|r| r.rms_px).fold(0.0, f64::max);
        let total: f64 = self.reports.iter().map(|r| r.step_deg).sum();
        json!({
            "method": "PnP first frame; pyramidal Lucas-Kanade on Shi-Tomasi corners lifted onto the mesh, aligned to each landmark's reference patch at the window the geometry predicts; persistent landmarks found again when they come back into view; RANSAC + LM per frame; loop closures and a final adjustment of all poses",
            "frames": self.reports.len(),
            "mean_rms_px": mean_rms,
            "worst_rms_px": worst,
            "min_inliers": self.reports.iter().map(|r| r.inliers).min().unwrap_or(0),
            "redetections": self.reports.iter().filter(|r| r.added > 0).count(),
            "reacquired": self.reports.iter().map(|r| r.reacquired).sum::<usize>(),
            "landmarks": self.landmarks,
            "loop_closures": self.closures.len(),
            "observations": self.observations,
            "adjustment": self.bundle.map(|b| json!({
                "observations": b.observations,
                "rms_before_px": b.rms_before_px,
                "rms_after_px": b.rms_after_px,
                "outlier_share": b.outlier_share,
                "iterations": b.iterations,
            })),
            "total_rotation_deg": total,
            "drift_note": "drift cannot be measured without ground truth; between loop closures it grows with each lift at an estimated pose, and each closure (landmarks of an earlier stretch found again) and the final adjustment spread it out",
        })
    }
}

/// A surface point lifted onto the mesh, kept for the whole registration.
#[derive(Clone, Debug)]
struct Landmark {
    object: DVec3,
    normal: DVec3,
    /// Appearance at the reference pixel `ref_px` of the frame it was lifted in, seen at
    /// the pose estimated then; every later position is aligned to it.
    patch: Patch,
    /// The object points seen through the reference window (row-major, centre in the
    /// middle): where the geometry says each template pixel is in another view.
    surface: Vec<DVec3>,
    ref_px: DVec2,
    ref_frame: usize,
    /// The facet the reference ray hit, as a plane (a point of it is `surface`'s centre at
    /// lift time): the final adjustment re-lifts the reference ray onto it at refined poses.
    facet_point: DVec3,
    facet_normal: DVec3,
    /// The last frame it was measured in.
    last_seen: usize,
    /// Found again after a long absence and not yet part of a loop closure.
    anchor: bool,
    /// Position in the current frame while tracked.
    live: Option<DVec2>,
    /// Times it was found but rejected (outlier, bad match); retired after a few.
    strikes: u32,
}

impl Landmark {
    /// The landmark as the adjustment sees it.
    fn ray(&self, k: &Pinhole) -> LandmarkRay {
        LandmarkRay {
            ref_frame: self.ref_frame,
            ray: DVec3::new(
                (self.ref_px.x - k.cx) / k.fx,
                (self.ref_px.y - k.cy) / k.fy,
                1.0,
            ),
            facet_point: self.facet_point,
            facet_normal: self.facet_normal,
        }
    }
}

fn ray_triangle(o: DVec3, d: DVec3, a: DVec3, b: DVec3, c: DVec3) -> Option<(f64, f64, f64)> {
    let (e1, e2) = (b - a, c - a);
    let p = d.cross(e2);
    let det = e1.dot(p);
    if det.abs() < 1e-14 {
        return None;
    }
    let inv = 1.0 / det;
    let s = o - a;
    let u = s.dot(p) * inv;
    let q = s.cross(e1);
    let v = d.dot(q) * inv;
    let eps = 1e-6;
    if u < -eps || v < -eps || u + v > 1.0 + eps {
        return None;
    }
    let t = e2.dot(q) * inv;
    (t > 0.0).then_some((t, u, v))
}

struct Scene<'a> {
    k: Pinhole,
    /// Smallest cosine between a tracked point's normal and its view direction.
    min_cos: f64,
    mesh: &'a Mesh,
    cam_from_world: DMat4,
}

impl Scene<'_> {
    fn object_to_world(&self, pose: &Pose) -> Mat4 {
        (self.cam_from_world.inverse() * pose.to_mat4()).as_mat4()
    }

    /// Lifts pixel `p` onto the mesh at `pose`: the object point and normal where its ray
    /// first hits a triangle the rasteriser saw around it.
    fn lift(
        &self,
        pose: &Pose,
        p: DVec2,
        gbuf: &afm_core::raster::GBuffer,
    ) -> Option<(DVec3, DVec3)> {
        self.lift_facet(pose, p, gbuf).map(|(x, n, _)| (x, n))
    }

    /// [`lift`](Self::lift) and the normal of the facet hit.
    fn lift_facet(
        &self,
        pose: &Pose,
        p: DVec2,
        gbuf: &afm_core::raster::GBuffer,
    ) -> Option<(DVec3, DVec3, DVec3)> {
        let (w, h) = (gbuf.width as i64, gbuf.height as i64);
        let pose_inv = pose.inverse();
        let dc = DVec3::new(
            (p.x - self.k.cx) / self.k.fx,
            (p.y - self.k.cy) / self.k.fy,
            1.0,
        )
        .normalize();
        let o = pose_inv.t;
        let d = pose_inv.r * dc;
        let (ix, iy) = (p.x.floor() as i64, p.y.floor() as i64);
        let mut best: Option<(f64, DVec3, DVec3, DVec3)> = None;
        for dy in -1..=1 {
            for dx in -1..=1 {
                let (x, y) = (ix + dx, iy + dy);
                if x < 0 || y < 0 || x >= w || y >= h {
                    continue;
                }
                let tri = gbuf.triangle[gbuf.sample_index(x as u32, y as u32)];
                if tri == u32::MAX {
                    continue;
                }
                let idx = self.mesh.indices[tri as usize].map(|i| i as usize);
                let v = idx.map(|i| self.mesh.positions[i].as_dvec3());
                if let Some((t, u, vv)) = ray_triangle(o, d, v[0], v[1], v[2]) {
                    if best.is_none_or(|b| t < b.0) {
                        let nrm = idx.map(|i| self.mesh.normals[i].as_dvec3());
                        let n = (nrm[0] * (1.0 - u - vv) + nrm[1] * u + nrm[2] * vv).normalize();
                        let facet = (v[1] - v[0]).cross(v[2] - v[0]).normalize();
                        best = Some((t, o + d * t, n, facet));
                    }
                }
            }
        }
        best.map(|(_, x, n, facet)| (x, n, facet))
    }

    /// Cosine between the surface normal and the direction to the camera at `pose`.
    fn facing(&self, pose: &Pose, object: DVec3, normal: DVec3) -> f64 {
        let pc = pose.apply(object);
        (pose.r * normal).dot(-pc.normalize())
    }

    /// Where `l` is seen at `pose` when it faces the camera and is not occluded.
    fn visible(
        &self,
        pose: &Pose,
        object: DVec3,
        normal: DVec3,
        gbuf: &afm_core::raster::GBuffer,
    ) -> Option<DVec2> {
        if self.facing(pose, object, normal) < self.min_cos {
            return None;
        }
        let pc = pose.apply(object);
        let px = self.k.project(pc)?;
        let (x, y) = (px.x.floor() as i64, px.y.floor() as i64);
        if x < 0 || y < 0 || x >= gbuf.width as i64 || y >= gbuf.height as i64 {
            return None;
        }
        let depth = gbuf.depth[gbuf.sample_index(x as u32, y as u32)] as f64;
        (depth.is_finite() && (pc.z - depth).abs() < 0.02 * pc.z).then_some(px)
    }

    /// Where the landmark's window of surface points is seen at `pose`, moved so that its
    /// centre is at `centre` when given; `None` when a point falls behind the camera.
    fn predicted_window(
        &self,
        l: &Landmark,
        pose: &Pose,
        centre: Option<DVec2>,
    ) -> Option<Vec<DVec2>> {
        let mut v: Vec<DVec2> = l
            .surface
            .iter()
            .map(|x| self.k.project(pose.apply(*x)))
            .collect::<Option<_>>()?;
        if let Some(c) = centre {
            let s = c - v[v.len() / 2];
            v.iter_mut().for_each(|p| *p += s);
        }
        Some(v)
    }

    /// The object points seen through the window of pixels around `p` at `pose` (the mesh
    /// where the rays hit it, the tangent plane at `x, n` where they miss).
    fn surface_window(
        &self,
        pose: &Pose,
        p: DVec2,
        x: DVec3,
        n: DVec3,
        half: i64,
        gbuf: &afm_core::raster::GBuffer,
    ) -> Vec<DVec3> {
        let k = &self.k;
        let inv = pose.inverse();
        let mut out = Vec::with_capacity(((2 * half + 1) * (2 * half + 1)) as usize);
        for dy in -half..=half {
            for dx in -half..=half {
                let u = p + DVec2::new(dx as f64, dy as f64);
                let hit = if (dx, dy) == (0, 0) {
                    Some(x)
                } else {
                    self.lift(pose, u, gbuf).map(|(y, _)| y)
                };
                out.push(hit.unwrap_or_else(|| {
                    let d = inv.r * DVec3::new((u.x - k.cx) / k.fx, (u.y - k.cy) / k.fy, 1.0);
                    let den = n.dot(d);
                    let s = if den.abs() > 1e-9 {
                        n.dot(x - inv.t) / den
                    } else {
                        0.0
                    };
                    inv.t + d * s
                }));
            }
        }
        out
    }

    fn object_mask(&self, gbuf: &afm_core::raster::GBuffer, erode: u32) -> Vec<bool> {
        let (w, h) = (gbuf.width as i64, gbuf.height as i64);
        let e = erode as i64;
        let hit =
            |x: i64, y: i64| x >= 0 && y >= 0 && x < w && y < h && gbuf.is_hit(x as u32, y as u32);
        let mut m = vec![false; (w * h) as usize];
        for y in 0..h {
            for x in 0..w {
                m[(y * w + x) as usize] = (-e..=e).all(|dy| (-e..=e).all(|dx| hit(x + dx, y + dy)));
            }
        }
        m
    }
}

/// Robust pose: RANSAC over 4-point LM solves from `prior` scored by their inliers, then LM
/// on the inliers; then points beyond 3x the median residual (at least `prune_px`) are
/// dropped and the pose refined once more. Returns the pose and the inlier flags.
fn robust_pose(
    k: &Pinhole,
    prior: &Pose,
    pts: &[(DVec2, DVec3)],
    opts: &RegisterOptions,
    rng: &mut afm_core::synth::Rng,
) -> Option<(Pose, Vec<bool>)> {
    if pts.len() < 6 {
        return None;
    }
    let residuals = |pose: &Pose| -> Vec<f64> {
        let mut r = vec![0.0; 2 * pts.len()];
        reprojection(k, pose, pts, &mut r);
        (0..pts.len())
            .map(|i| r[2 * i].hypot(r[2 * i + 1]))
            .collect()
    };
    let inliers_of = |pose: &Pose| -> Vec<bool> {
        residuals(pose)
            .iter()
            .map(|r| *r < opts.inlier_px)
            .collect()
    };
    let count = |v: &[bool]| v.iter().filter(|b| **b).count();
    let mut best_pose = *prior;
    let mut best = inliers_of(prior);
    for _ in 0..opts.ransac_iterations {
        let mut sample: Vec<usize> = Vec::with_capacity(4);
        while sample.len() < 4 {
            let i = ((rng.uniform() as f64) * pts.len() as f64) as usize % pts.len();
            if !sample.contains(&i) {
                sample.push(i);
            }
        }
        let sub: Vec<(DVec2, DVec3)> = sample.iter().map(|&i| pts[i]).collect();
        let (pose, _) = refine_pose(k, prior, &sub, 15);
        let inl = inliers_of(&pose);
        if count(&inl) > count(&best) {
            best = inl;
            best_pose = pose;
        }
    }
    let subset = |flags: &[bool]| -> Vec<(DVec2, DVec3)> {
        pts.iter()
            .zip(flags)
            .filter(|(_, b)| **b)
            .map(|(p, _)| *p)
            .collect()
    };
    for _ in 0..3 {
        let sub = subset(&best);
        if sub.len() < 6 {
            return None;
        }
        best_pose = refine_pose(k, &best_pose, &sub, 50).0;
        best = inliers_of(&best_pose);
    }
    // Prune beyond 3x the median residual (at least `prune_px`): tracks slowly slipping
    // off their surface point would otherwise stay inliers and pull the pose.
    let res = residuals(&best_pose);
    let mut sorted: Vec<f64> = res
        .iter()
        .zip(&best)
        .filter(|(_, b)| **b)
        .map(|(r, _)| *r)
        .collect();
    sorted.sort_by(f64::total_cmp);
    let median = sorted.get(sorted.len() / 2).copied().unwrap_or(0.0);
    let cut = (3.0 * median).max(opts.prune_px).min(opts.inlier_px);
    let pruned: Vec<bool> = best.iter().zip(&res).map(|(b, r)| *b && *r < cut).collect();
    let sub = subset(&pruned);
    if sub.len() < 6 {
        return Some((best_pose, best));
    }
    Some((refine_pose(k, &best_pose, &sub, 30).0, pruned))
}

/// Fewest landmarks found again after a long absence that must agree on a pose before they
/// close a loop (a few could be false matches on a repetitive texture).
const MIN_ANCHORS: usize = 8;

/// A landmark found again after at least this many frames out of sight is an *anchor*: its
/// object position comes from an earlier, independent stretch of the track.
const ANCHOR_GAP_FRAMES: usize = 15;

/// Tracks the object through `n_frames` frames (`frame(i)` gives frame `i` as gray values,
/// perceptually encoded for best results) from the known `first` object-to-world pose of
/// frame 0. `progress(i, object_to_world)` is called after each frame with the tracker's
/// pose; the poses returned are those of the final adjustment.
///
/// Every lifted point is a *landmark* kept for the whole sequence: its reference patch and
/// pixel, the window of surface points behind that patch, and its object position. Per
/// frame: live landmarks are tracked by pyramidal LK from the previous frame and then aligned
/// to their reference patch at the window the geometry predicts ([`align_patch`]); the pose
/// is a RANSAC + LM fit; landmarks that face the camera again are searched for around their
/// predicted position (NCC over a few pixels, then the alignment); corners are lifted where
/// too few points remain. On a rotating object every surface region comes back: when at
/// least [`MIN_ANCHORS`] landmarks are found again after a long absence, agree on a pose
/// among themselves and disagree with the tracked one, the loop is closed by adjusting every
/// pose so far ([`bundle_adjust`]) and re-lifting every landmark at its refined reference
/// pose; the same adjustment runs once more over the whole sequence at the end.
pub fn register_sequence(
    camera: &Camera,
    mesh: &Mesh,
    n_frames: usize,
    first: Mat4,
    opts: &RegisterOptions,
    mut frame: impl FnMut(usize) -> Result<GrayImage>,
    mut progress: impl FnMut(usize, Mat4),
) -> Result<Registration> {
    let k = Pinhole::of(camera)?;
    let scene = Scene {
        k,
        min_cos: opts.min_cos,
        mesh,
        cam_from_world: camera.camera_to_world.as_dmat4().inverse(),
    };
    let (w, h) = (camera.width, camera.height);
    let mut rng = afm_core::synth::Rng::new(opts.seed);
    let mut pose = Pose::from_mat4(scene.cam_from_world * first.as_dmat4());
    let mut prev_pose = pose;
    let check_size = |f: usize, img: &GrayImage| -> Result<()> {
        if (img.width, img.height) != (w, h) {
            return Err(Error::Invalid(format!(
                "frame {f} is {}x{} but the camera is {w}x{h}",
                img.width, img.height
            )));
        }
        Ok(())
    };
    let in_mask = |mask: &[bool], q: DVec2| {
        let (x, y) = (q.x.floor() as i64, q.y.floor() as i64);
        x >= 0 && y >= 0 && x < w as i64 && y < h as i64 && mask[(y * w as i64 + x) as usize]
    };
    let img0 = frame(0)?;
    check_size(0, &img0)?;
    let mut pyr = Pyramid::new(&img0, opts.levels);
    let gbuf = rasterize(mesh, scene.object_to_world(&pose), camera, 1);
    let mask = scene.object_mask(&gbuf, opts.erode_px);
    let mut landmarks: Vec<Landmark> = Vec::new();
    let added = lift_corners(
        &scene,
        &pose,
        0,
        &pyr.levels[0],
        &img0,
        &gbuf,
        &mask,
        opts,
        opts.max_points,
        &mut landmarks,
    );
    if added < 6 {
        return Err(Error::Solve(format!(
            "frame 0: only {added} trackable corners on the object at the first pose (is the pose right, the object textured?)"
        )));
    }
    let mut cam_poses = vec![pose];
    let mut observations: Vec<Observation> = Vec::new();
    let mut closures: Vec<BundleReport> = Vec::new();
    let mut last_closure = 0;
    let mut reports = vec![FrameReport {
        frame: 0,
        tracked: added,
        inliers: added,
        rms_px: 0.0,
        added,
        reacquired: 0,
        loop_closed: false,
        step_deg: 0.0,
    }];
    progress(0, scene.object_to_world(&pose));
    for f in 1..n_frames {
        let img = frame(f)?;
        check_size(f, &img)?;
        let next = Pyramid::new(&img, opts.levels);
        let level0 = &next.levels[0];
        // Constant-velocity prediction of the pose and of each point's displacement.
        let vel_r = pose.r * prev_pose.r.transpose();
        let predicted = Pose {
            r: nearest_rotation(vel_r * pose.r),
            t: pose.t + (pose.t - prev_pose.t),
        };
        // 1. Track the live landmarks, each re-aligned to its reference patch.
        let mut measured: Vec<(usize, DVec2)> = Vec::new();
        for (i, l) in landmarks.iter_mut().enumerate() {
            let Some(p) = l.live.take() else { continue };
            let guess = k
                .project(predicted.apply(l.object))
                .map_or(DVec2::ZERO, |q| q - p);
            let Some(q) = track_lk(&pyr, &next, p, guess, opts.window_half) else {
                continue;
            };
            let Some(back) = track_lk(&next, &pyr, q, p - q, opts.window_half) else {
                continue;
            };
            if (back - p).length() > opts.fb_px {
                continue;
            }
            let Some(pred) = scene.predicted_window(l, &predicted, Some(q)) else {
                continue;
            };
            match align_patch(&l.patch, level0, &pred, 0.75) {
                Some((q, s)) if s >= opts.min_ncc => measured.push((i, q)),
                _ => l.strikes += 1,
            }
        }
        let tracked = measured.len();
        let fit = |measured: &[(usize, DVec2)],
                   landmarks: &[Landmark],
                   prior: &Pose,
                   rng: &mut afm_core::synth::Rng| {
            let corr: Vec<(DVec2, DVec3)> = measured
                .iter()
                .map(|(i, q)| (*q, landmarks[*i].object))
                .collect();
            robust_pose(&k, prior, &corr, opts, rng)
        };
        let (mut new_pose, mut inl) =
            fit(&measured, &landmarks, &predicted, &mut rng).ok_or_else(|| {
                Error::Solve(format!(
                    "frame {f}: tracking lost ({tracked} points tracked, too few agree on a pose)"
                ))
            })?;
        let mut gbuf = rasterize(mesh, scene.object_to_world(&new_pose), camera, 1);
        let mut mask = scene.object_mask(&gbuf, opts.erode_px);
        // 2. Find landmarks again that face the camera at this pose, the earliest lifted
        //    first, up to `max_points` live (at least a quarter of it).
        let live_px: Vec<DVec2> = measured.iter().map(|(_, q)| *q).collect();
        let measured_set: std::collections::HashSet<usize> =
            measured.iter().map(|(i, _)| *i).collect();
        let d2 = opts.min_distance_px * opts.min_distance_px;
        let mut cands: Vec<(usize, DVec2)> = Vec::new();
        for (i, l) in landmarks.iter_mut().enumerate() {
            if measured_set.contains(&i) {
                continue;
            }
            match scene.visible(&new_pose, l.object, l.normal, &gbuf) {
                // Out of view: the next time it comes back it gets fresh tries.
                None => l.strikes = 0,
                Some(q) => {
                    if l.strikes < 3
                        && in_mask(&mask, q)
                        && !live_px.iter().any(|p| (*p - q).length_squared() < d2)
                    {
                        cands.push((i, q));
                    }
                }
            }
        }
        cands.sort_by_key(|(i, _)| (landmarks[*i].ref_frame, *i));
        let mut found: Vec<(usize, DVec2)> = Vec::new();
        let budget = opts
            .max_points
            .saturating_sub(measured.len())
            .max(opts.max_points / 4);
        for (i, q0) in cands {
            if found.len() >= budget {
                break;
            }
            if found.iter().any(|(_, p)| (*p - q0).length_squared() < d2) {
                continue;
            }
            let l = &landmarks[i];
            let Some(pred) = scene.predicted_window(l, &new_pose, None) else {
                continue;
            };
            let (pred, s, second) = search_patch(&l.patch, level0, &pred, opts.reacquire_radius_px);
            if s < opts.min_ncc - 0.1 || second > s - 0.1 {
                continue;
            }
            match align_patch(&l.patch, level0, &pred, 1.5) {
                Some((q, s)) if s >= opts.min_ncc && in_mask(&mask, q) => {
                    if f - l.last_seen >= ANCHOR_GAP_FRAMES {
                        landmarks[i].anchor = true;
                    }
                    found.push((i, q));
                }
                _ => landmarks[i].strikes += 1,
            }
        }
        let reacquired = found.len();
        if reacquired > 0 {
            measured.extend(found.iter().copied());
            if let Some((p2, inl2)) = fit(&measured, &landmarks, &new_pose, &mut rng) {
                new_pose = p2;
                inl = inl2;
            }
        }
        // Every landmark found in this frame is an observation for the adjustments, the
        // outliers of this pose too: at a loop closure they are the anchors that disagree
        // with the drifted chain.
        observations.extend(measured.iter().map(|(i, q)| Observation {
            frame: f,
            landmark: *i,
            px: *q,
        }));
        // 3. Close the loop: anchors measured in this frame that agree on a pose among
        //    themselves but not with the tracked pose.
        let anchors: Vec<(DVec2, DVec3)> = measured
            .iter()
            .filter(|(i, _)| landmarks[*i].anchor)
            .map(|(i, q)| (*q, landmarks[*i].object))
            .collect();
        let mut loop_closed = false;
        if anchors.len() >= MIN_ANCHORS && f >= last_closure + opts.closure_interval {
            let agree = robust_pose(&k, &new_pose, &anchors, opts, &mut rng)
                .map_or(0, |(_, a)| a.iter().filter(|b| **b).count());
            let mut r = vec![0.0; 2 * anchors.len()];
            reprojection(&k, &new_pose, &anchors, &mut r);
            let mut off: Vec<f64> = (0..anchors.len())
                .map(|j| r[2 * j].hypot(r[2 * j + 1]))
                .collect();
            off.sort_by(f64::total_cmp);
            if agree >= MIN_ANCHORS && off[off.len() / 2] > opts.closure_px {
                cam_poses.push(new_pose);
                let rays: Vec<LandmarkRay> = landmarks.iter().map(|l| l.ray(&k)).collect();
                let rep = bundle_adjust(
                    &k,
                    &mut cam_poses,
                    &rays,
                    &observations,
                    opts.bundle_iterations,
                    opts.bundle_huber_px,
                );
                new_pose = cam_poses.pop().expect("pose of this frame");
                // The previous frame's refined pose (the velocity comes from it at the end
                // of this frame).
                if let Some(p) = cam_poses.last() {
                    pose = *p;
                }
                for (l, ray) in landmarks.iter_mut().zip(&rays) {
                    if let Some(x) =
                        ray.lift(&cam_poses.get(l.ref_frame).copied().unwrap_or(new_pose))
                    {
                        let shift = x - l.object;
                        l.surface.iter_mut().for_each(|p| *p += shift);
                        l.object = x;
                    }
                    l.anchor = false;
                }
                let corr: Vec<(DVec2, DVec3)> = measured
                    .iter()
                    .map(|(i, q)| (*q, landmarks[*i].object))
                    .collect();
                let mut r = vec![0.0; 2 * corr.len()];
                reprojection(&k, &new_pose, &corr, &mut r);
                inl = (0..corr.len())
                    .map(|j| r[2 * j].hypot(r[2 * j + 1]) < opts.inlier_px)
                    .collect();
                gbuf = rasterize(mesh, scene.object_to_world(&new_pose), camera, 1);
                mask = scene.object_mask(&gbuf, opts.erode_px);
                closures.push(rep);
                last_closure = f;
                loop_closed = true;
            }
        }
        if reacquired > 0 && !loop_closed {
            gbuf = rasterize(mesh, scene.object_to_world(&new_pose), camera, 1);
            mask = scene.object_mask(&gbuf, opts.erode_px);
        }
        let corr: Vec<(DVec2, DVec3)> = measured
            .iter()
            .zip(&inl)
            .filter(|(_, b)| **b)
            .map(|((i, q), _)| (*q, landmarks[*i].object))
            .collect();
        let mut res = vec![0.0; 2 * corr.len()];
        reprojection(&k, &new_pose, &corr, &mut res);
        let rms = (res.iter().map(|e| e * e).sum::<f64>() / corr.len().max(1) as f64).sqrt();
        // 4. Keep the landmarks that are inliers, face the camera and stay inside the object.
        let mut live = 0;
        for ((i, q), b) in measured.iter().zip(&inl) {
            let l = &mut landmarks[*i];
            l.last_seen = f;
            if !*b {
                l.strikes += 1;
                continue;
            }
            if scene
                .visible(&new_pose, l.object, l.normal, &gbuf)
                .is_some()
                && in_mask(&mask, *q)
            {
                l.live = Some(*q);
                l.strikes = 0;
                live += 1;
            }
        }
        // 5. Lift new corners where too few points remain.
        let mut added = 0;
        if live < opts.min_points {
            added = lift_corners(
                &scene,
                &new_pose,
                f,
                level0,
                &img,
                &gbuf,
                &mask,
                opts,
                opts.max_points.saturating_sub(live),
                &mut landmarks,
            );
        }
        reports.push(FrameReport {
            frame: f,
            tracked,
            inliers: corr.len(),
            rms_px: rms,
            added,
            reacquired,
            loop_closed,
            step_deg: rotation_angle_deg(pose.r, new_pose.r),
        });
        prev_pose = pose;
        pose = new_pose;
        cam_poses.push(pose);
        pyr = next;
        progress(f, scene.object_to_world(&pose));
    }
    let bundle = (opts.bundle_iterations > 0).then(|| {
        let rays: Vec<LandmarkRay> = landmarks.iter().map(|l| l.ray(&k)).collect();
        bundle_adjust(
            &k,
            &mut cam_poses,
            &rays,
            &observations,
            opts.bundle_iterations,
            opts.bundle_huber_px,
        )
    });
    Ok(Registration {
        poses: cam_poses.iter().map(|p| scene.object_to_world(p)).collect(),
        reports,
        landmarks: landmarks.len(),
        observations: observations.len(),
        closures,
        bundle,
        mount: None,
    })
}

/// One landmark seen in one frame, for [`bundle_adjust`].
#[derive(Clone, Copy, Debug)]
struct Observation {
    frame: usize,
    landmark: usize,
    px: DVec2,
}

/// A landmark as the final adjustment sees it: the camera-space ray of its reference pixel
/// in its reference frame, and the mesh facet (a plane in object space) that ray hit.
#[derive(Clone, Copy, Debug)]
struct LandmarkRay {
    ref_frame: usize,
    ray: DVec3,
    facet_point: DVec3,
    facet_normal: DVec3,
}

impl LandmarkRay {
    /// The object point of the ray at the reference pose `pose`.
    fn lift(&self, pose: &Pose) -> Option<DVec3> {
        let inv = pose.inverse();
        let d = inv.r * self.ray;
        let den = self.facet_normal.dot(d);
        if den.abs() < 1e-12 {
            return None;
        }
        let s = self.facet_normal.dot(self.facet_point - inv.t) / den;
        (s > 0.0).then(|| inv.t + d * s)
    }
}

/// What [`bundle_adjust`] did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BundleReport {
    /// Observations used (those of a landmark outside its reference frame).
    pub observations: usize,
    /// RMS reprojection error before and after, pixels (observations within 4 Huber
    /// scales of the final poses).
    pub rms_before_px: f64,
    pub rms_after_px: f64,
    /// Share of the observations beyond 4 Huber scales after the adjustment (false matches,
    /// slipped tracks).
    pub outlier_share: f64,
    /// Levenberg–Marquardt iterations accepted.
    pub iterations: usize,
}

/// The final adjustment: every pose but the first (the given one, which fixes the gauge)
/// refined jointly so that each landmark observation reprojects where it was measured, a
/// landmark being its reference ray lifted onto its facet *at its reference frame's pose*.
/// So a landmark found again 160 frames after it was lifted ties that frame to its reference
/// frame directly, and the joint solve spreads the correction over the chain of frames in
/// between, which a frame-by-frame tracker cannot do (it only ever pulls the current frame).
/// There are no point unknowns: a point's position follows from its reference pose and the
/// known mesh, which also keeps the scale and depth that points free in space would let
/// drift. Levenberg–Marquardt on the dense normal equations (`6 (frames - 1)` unknowns;
/// numerical 2x12 Jacobians per observation), Huber loss with scale `huber_px` (false matches
/// on repetitive texture and slipped tracks are in the data).
///
/// The lift onto the facet plane rather than the mesh is exact while a correction keeps the
/// reference ray on the same facet, and off by the facet's curvature sag beyond it.
fn bundle_adjust(
    k: &Pinhole,
    poses: &mut [Pose],
    rays: &[LandmarkRay],
    obs: &[Observation],
    iterations: usize,
    huber_px: f64,
) -> BundleReport {
    let nf = poses.len();
    let n = 6 * nf.saturating_sub(1);
    let obs: Vec<Observation> = obs
        .iter()
        .filter(|o| rays[o.landmark].ref_frame != o.frame)
        .copied()
        .collect();
    let residual = |poses: &[Pose], o: &Observation| -> Option<DVec2> {
        let l = &rays[o.landmark];
        let x = l.lift(&poses[l.ref_frame])?;
        Some(k.project(poses[o.frame].apply(x))? - o.px)
    };
    let rho = |r: f64| {
        if r <= huber_px {
            r * r
        } else {
            2.0 * huber_px * r - huber_px * huber_px
        }
    };
    // Observations further than this from where the tracker's poses put them are dropped.
    let gross_px = 10.0;
    let keep: Vec<Observation> = obs
        .iter()
        .filter(|o| residual(poses, o).is_some_and(|r| r.length() < gross_px))
        .copied()
        .collect();
    let cost = |poses: &[Pose]| -> f64 {
        keep.iter()
            .map(|o| residual(poses, o).map_or(rho(gross_px), |r| rho(r.length())))
            .sum()
    };
    let stats = |poses: &[Pose]| -> (f64, f64) {
        let (mut s, mut m, mut out) = (0.0f64, 0.0f64, 0.0f64);
        for o in &keep {
            match residual(poses, o) {
                Some(r) if r.length() < 4.0 * huber_px => {
                    s += r.length_squared();
                    m += 1.0;
                }
                _ => out += 1.0,
            }
        }
        ((s / m.max(1.0)).sqrt(), out / (m + out).max(1.0))
    };
    let (rms_before, _) = stats(poses);
    let mut current = cost(poses);
    let mut lambda = 1e-4;
    let mut accepted = 0;
    let perturb = |poses: &[Pose], delta: &[f64]| -> Vec<Pose> {
        poses
            .iter()
            .enumerate()
            .map(|(f, p)| {
                if f == 0 {
                    *p
                } else {
                    p.perturbed(&delta[6 * (f - 1)..6 * f])
                }
            })
            .collect()
    };
    for _ in 0..iterations {
        if n == 0 {
            break;
        }
        let mut hess = vec![0.0; n * n];
        let mut grad = vec![0.0; n];
        for o in &keep {
            let Some(r) = residual(poses, o) else {
                continue;
            };
            let rl = r.length();
            let w = if rl <= huber_px { 1.0 } else { huber_px / rl };
            let ref_f = rays[o.landmark].ref_frame;
            let l = &rays[o.landmark];
            // Residual with the observing and the reference pose given separately.
            let res2 = |po: &Pose, pr: &Pose| -> Option<DVec2> {
                Some(k.project(po.apply(l.lift(pr)?))? - o.px)
            };
            let mut cols: Vec<(usize, DVec2)> = Vec::with_capacity(12);
            for (which, &f) in [o.frame, ref_f].iter().enumerate() {
                if f == 0 {
                    continue;
                }
                for c in 0..6 {
                    let h = 1e-6;
                    let mut d = [0.0; 6];
                    d[c] = h;
                    let pp = poses[f].perturbed(&d);
                    d[c] = -h;
                    let pm = poses[f].perturbed(&d);
                    let (rp, rm) = if which == 0 {
                        (res2(&pp, &poses[ref_f]), res2(&pm, &poses[ref_f]))
                    } else {
                        (res2(&poses[o.frame], &pp), res2(&poses[o.frame], &pm))
                    };
                    if let (Some(a), Some(b)) = (rp, rm) {
                        cols.push((6 * (f - 1) + c, (a - b) / (2.0 * h)));
                    }
                }
            }
            for &(i, ji) in &cols {
                grad[i] += w * ji.dot(r);
                for &(j, jj) in &cols {
                    hess[i * n + j] += w * ji.dot(jj);
                }
            }
        }
        let mut improved = false;
        for _ in 0..8 {
            let mut damped = hess.clone();
            for i in 0..n {
                damped[i * n + i] += lambda * hess[i * n + i].max(1e-9) + 1e-12;
            }
            let neg: Vec<f64> = grad.iter().map(|g| -g).collect();
            let Some(delta) = crate::linalg::cholesky_solve(&damped, &neg, n) else {
                lambda *= 10.0;
                continue;
            };
            let trial = perturb(poses, &delta);
            let c = cost(&trial);
            if c < current {
                poses.copy_from_slice(&trial);
                let rel = (current - c) / current.max(1e-300);
                current = c;
                lambda = (lambda * 0.1).max(1e-9);
                accepted += 1;
                improved = rel > 1e-7;
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    let (rms_after, outlier_share) = stats(poses);
    BundleReport {
        observations: keep.len(),
        rms_before_px: rms_before,
        rms_after_px: rms_after,
        outlier_share,
        iterations: accepted,
    }
}

/// Detects up to `want` Shi-Tomasi corners of `img` inside `mask`, away from the live
/// landmarks, lifts those facing the camera by at least `lift_min_cos` onto the mesh at
/// `pose` and adds them as live landmarks of frame `frame_index` with their reference patch
/// from `blurred` (level 0 of the frame's pyramid). Returns how many were added.
#[allow(clippy::too_many_arguments)]
fn lift_corners(
    scene: &Scene,
    pose: &Pose,
    frame_index: usize,
    blurred: &GrayImage,
    img: &GrayImage,
    gbuf: &afm_core::raster::GBuffer,
    mask: &[bool],
    opts: &RegisterOptions,
    want: usize,
    landmarks: &mut Vec<Landmark>,
) -> usize {
    let w = img.width;

    let have: Vec<DVec2> = landmarks.iter().filter_map(|l| l.live).collect();
    // More corners than wanted: some fail the facing test.
    let corners = shi_tomasi(
        img,
        2 * want,
        0.01,
        opts.min_distance_px,
        |x, y| mask[(y * w + x) as usize],
        &have,
    );
    let mut added = 0;
    for p in corners {
        if added >= want {
            break;
        }
        let Some((x, n, facet)) = scene.lift_facet(pose, p, gbuf) else {
            continue;
        };
        if scene.facing(pose, x, n) < opts.lift_min_cos || scene.visible(pose, x, n, gbuf).is_none()
        {
            continue;
        }
        landmarks.push(Landmark {
            object: x,
            normal: n,
            patch: Patch::new(blurred, p, opts.window_half),
            surface: scene.surface_window(pose, p, x, n, opts.window_half, gbuf),
            ref_px: p,
            ref_frame: frame_index,
            facet_point: x,
            facet_normal: facet,
            last_seen: frame_index,
            anchor: false,
            live: Some(p),
            strikes: 0,
        });
        added += 1;
    }
    added
}

/// Gray values for tracking from linear radiance: luma, sRGB-encoded (so that dark texture
/// has contrast), invalid pixels kept as they are.
pub fn tracking_gray(width: u32, height: u32, radiance: &[[f32; 3]]) -> GrayImage {
    let mut g = GrayImage::from_rgb(width, height, radiance);
    g.data
        .iter_mut()
        .for_each(|v| *v = afm_core::io::srgb_encode(v.clamp(0.0, 1.0)));
    g
}

/// How the first frame's pose is given to [`register_capture`].
#[derive(Clone, Debug)]
pub enum FirstPose {
    /// The object-to-world pose of frame 0.
    Pose(Mat4),
    /// Marked correspondences (in frame 0).
    Correspondences(Correspondences),
}

/// What [`register_capture`] does with stage angles recorded in the capture.
#[derive(Clone, Debug, Default, PartialEq)]
pub enum MountRefinement {
    /// Write the registered poses.
    #[default]
    Off,
    /// Fit the mount calibration ([`crate::mount`]) to the registered poses and the stage
    /// angles in `stage.angles_deg`, from `start` (or a closed-form estimate), and write the
    /// poses of the reported angles placed by it.
    Refine { start: Option<Box<Mount>> },
}

/// The stage angles recorded in a capture's `stage.angles_deg` (`afm capture`) or
/// `stage.pose_source.angles_deg` (`afm import-video --stage-log`), `[[pan, tilt], ...]`, one
/// per frame; errors name `capture.json` and the key.
pub fn capture_stage_angles(cap: &Capture) -> Result<Vec<Angles>> {
    let path = cap.dir.join("capture.json");
    let list = cap
        .stage
        .as_ref()
        .and_then(|s| {
            s["angles_deg"]
                .as_array()
                .or_else(|| s["pose_source"]["angles_deg"].as_array())
        })
        .ok_or_else(|| {
            Error::input(
                &path,
                "no \"stage.angles_deg\": the frames have no recorded stage angles (captured without a stage, or imported without --stage-log)",
            )
        })?;
    if list.len() != cap.frames.len() {
        return Err(Error::input(
            &path,
            format!(
                "\"stage.angles_deg\" has {} entries for {} frames",
                list.len(),
                cap.frames.len()
            ),
        ));
    }
    list.iter()
        .enumerate()
        .map(|(i, v)| {
            let a = v
                .as_array()
                .filter(|a| a.len() == 2)
                .and_then(|a| Some((a[0].as_f64()?, a[1].as_f64()?)))
                .filter(|(p, t)| p.is_finite() && t.is_finite())
                .ok_or_else(|| {
                    Error::input(
                        &path,
                        format!("\"stage.angles_deg[{i}]\" must be [pan, tilt] in degrees"),
                    )
                })?;
            Ok(Angles::new(a.0, a.1))
        })
        .collect()
}

/// Registers a capture folder in place: frame 0's pose by `first`, then tracking; writes every
/// frame's `object_to_world` and `stage.registration` (a summary and per-frame report) into
/// `capture.json` (atomically). With [`MountRefinement::Refine`] the registration only
/// calibrates the mount: the poses written are those of the recorded stage angles placed by
/// the fitted mount, `stage.mount` holds it with the fit's residuals, and
/// `stage.pose_source.mount_calibrated` becomes true. Returns the registration (with the
/// mount fit, when made).
pub fn register_capture(
    dir: &Path,
    first: &FirstPose,
    opts: &RegisterOptions,
    mount: &MountRefinement,
    progress: impl FnMut(usize, Mat4),
) -> Result<Registration> {
    let mut cap = Capture::load(dir)?;
    // Checked before the (long) tracking.
    let angles = match mount {
        MountRefinement::Off => None,
        MountRefinement::Refine { .. } => Some(capture_stage_angles(&cap)?),
    };
    let mesh = Mesh::load(&cap.mesh_path())?;
    let k = Pinhole::of(&cap.camera)?;
    let (first_pose, pnp_rms) = match first {
        FirstPose::Pose(m) => (*m, None),
        FirstPose::Correspondences(c) => {
            if c.frame != 0 {
                return Err(Error::Invalid(format!(
                    "correspondences are for frame {}; mark them in frame 0",
                    c.frame
                )));
            }
            let (pose, rms) = pnp(&k, &c.points)?;
            let m = (cap.camera.camera_to_world.as_dmat4() * pose.to_mat4()).as_mat4();
            (m, Some(rms))
        }
    };
    let n = cap.frames.len();
    let mut reg = register_sequence(
        &cap.camera,
        &mesh,
        n,
        first_pose,
        opts,
        |i| {
            let f = cap.load_frame(i)?;
            Ok(tracking_gray(f.width, f.height, &f.radiance))
        },
        progress,
    )?;
    let mut written = reg.poses.clone();
    if let (Some(angles), MountRefinement::Refine { start }) = (&angles, mount) {
        // Translations are compared in units of the object's size, like the rotations in
        // radians (a point on its surface moves by about that much).
        let c = mesh.positions.iter().map(|p| p.as_dvec3()).sum::<DVec3>()
            / mesh.positions.len().max(1) as f64;
        let radius = mesh
            .positions
            .iter()
            .map(|p| (p.as_dvec3() - c).length())
            .fold(0.0, f64::max);
        let registered: Vec<DMat4> = reg.poses.iter().map(|p| p.as_dmat4()).collect();
        let fit = fit_mount(angles, &registered, radius, start.as_deref())?;
        written = angles.iter().map(|a| fit.mount.pose(a).as_mat4()).collect();
        reg.mount = Some(fit);
    }
    for (f, p) in cap.frames.iter_mut().zip(&written) {
        f.object_to_world = *p;
    }
    let mut summary = reg.summary_json();
    summary["first_pose"] = match pnp_rms {
        Some(r) => json!({"from": "correspondences", "pnp_rms_px": r}),
        None => json!({"from": "given pose"}),
    };
    summary["per_frame"] = json!(reg
        .reports
        .iter()
        .map(|r| json!([
            r.tracked,
            r.inliers,
            (r.rms_px * 1000.0).round() / 1000.0,
            r.added
        ]))
        .collect::<Vec<_>>());
    summary["per_frame_columns"] = json!(["tracked", "inliers", "rms_px", "added"]);
    let mut stage = cap.stage.take().unwrap_or_else(|| json!({}));
    if !stage.is_object() {
        stage = json!({ "previous": stage });
    }
    stage["registration"] = summary;
    match (&reg.mount, mount) {
        (Some(fit), MountRefinement::Refine { start }) => {
            let mut m = fit.mount.to_json();
            m["fit"] = fit.summary_json();
            m["start"] = json!(if start.is_some() {
                "given mount"
            } else {
                "closed form"
            });
            stage["mount"] = m;
            // Merged into the record, which may hold the angles themselves (video imports).
            if !stage["pose_source"].is_object() {
                stage["pose_source"] = json!({});
            }
            let ps = &mut stage["pose_source"];
            ps["poses"] = json!("stage+mount");
            ps["mount_calibrated"] = json!(true);
            ps["note"] = json!("object_to_world = stage_to_world * R_y(pan) R_x(tilt) * object_to_platform of the reported angles; the mount fitted to the registered poses (stage.mount.fit: residuals)");
        }
        _ => {
            if stage.get("pose_source").is_some() {
                stage["pose_source"]["poses"] = json!("registered");
            }
        }
    }
    cap.stage = Some(stage);
    cap.save(dir)?;
    Ok(reg)
}

/// Mean and last-frame rotation error (degrees) of `estimated` against `truth` poses.
pub fn rotation_errors(estimated: &[Mat4], truth: &[Mat4]) -> Vec<f64> {
    estimated
        .iter()
        .zip(truth)
        .map(|(a, b)| {
            rotation_angle_deg(
                DMat3::from_mat4(a.as_dmat4()),
                DMat3::from_mat4(b.as_dmat4()),
            )
        })
        .collect()
}

/// A textured synthetic sequence for registration tests and measurements: a UV sphere with
/// a random-rectangle diffuse texture (afm-core's `MaterialLayout::DiffuseTexture`) under a
/// sky-gradient environment, rendered by afm-core at the poses of a 2-axis plan of
/// `plan_frames` frames (only the first `frames` rendered), pinhole `size x size`, relative
/// noise `noise`. Returns the camera, the mesh, the gray tracking frames and the true poses.
pub fn synthetic_textured_sequence(
    size: u32,
    plan_frames: usize,
    frames: usize,
    noise: f32,
    seed: u64,
) -> Result<(Camera, Mesh, Vec<GrayImage>, Vec<Mat4>)> {
    let plan = afm_core::synth::RotationPlan::Axes(2);
    let truth: Vec<Mat4> = (0..frames)
        .map(|f| Mat4::from_quat(plan.rotation(f, plan_frames)))
        .collect();
    let (camera, mesh, imgs) = synthetic_textured_frames(size, &truth, noise, seed)?;
    Ok((camera, mesh, imgs, truth))
}

/// The textured sphere of [`synthetic_textured_sequence`] rendered at the given
/// object-to-world `poses` (the object's centre should stay near the world origin, where the
/// camera looks from 3.6 units down +Z).
pub fn synthetic_textured_frames(
    size: u32,
    poses: &[Mat4],
    noise: f32,
    seed: u64,
) -> Result<(Camera, Mesh, Vec<GrayImage>)> {
    use afm_core::synth::{
        MaterialLayout, MaterialParams, NdfFamily, Rng, RotationPlan, SynthScene,
    };
    let mesh = Mesh::uv_sphere(1.0, 24, 48);
    let camera = Camera::look_at_pinhole(Vec3::new(0.0, 0.0, 3.6), Vec3::ZERO, size, size, 0.75);
    let (tw, th) = (256u32, 128u32);
    let mut rng = Rng::new(seed ^ 0x7e47);
    let mut texels = vec![Vec3::splat(0.45); (tw * th) as usize];
    // Rectangles of uniform size and density on the sphere (not in UV space, which would
    // crowd thin slivers at the poles): rows drawn with probability cos(latitude), widths
    // stretched by 1/cos(latitude).
    let mut placed = 0;
    while placed < 420 {
        let (x0, y0) = (
            (rng.uniform() * tw as f32) as u32,
            (rng.uniform() * th as f32) as u32,
        );
        let lat = std::f32::consts::PI * (0.5 - (y0 as f32 + 0.5) / th as f32);
        if rng.uniform() > lat.cos() {
            continue;
        }
        placed += 1;
        let stretch = 1.0 / lat.cos().max(0.12);
        let (rw, rh) = (
            ((3.0 + rng.uniform() * 14.0) * stretch).min(tw as f32) as u32,
            2 + (rng.uniform() * 8.0) as u32,
        );
        let c = Vec3::new(rng.uniform(), rng.uniform(), rng.uniform()) * 0.8 + Vec3::splat(0.05);
        for y in y0..(y0 + rh).min(th) {
            for x in x0..x0 + rw {
                texels[(y * tw + x % tw) as usize] = c;
            }
        }
    }
    let coat = MaterialParams {
        rho_d: Vec3::splat(0.5),
        rho_s: Vec3::ZERO,
        family: NdfFamily::Ggx,
        roughness: 0.3,
    };
    let scene = SynthScene {
        mesh: mesh.clone(),
        materials: MaterialLayout::DiffuseTexture {
            width: tw,
            height: th,
            texels,
            coat,
        },
        environment: afm_core::cubemap::CubeMap::from_fn(16, |d| {
            Vec3::splat(0.7 + 0.5 * d.y.max(-0.6))
        }),
        camera,
        plan: RotationPlan::Axes(2),
        frames: poses.len(),
        centre_world: Vec3::ZERO,
        shading_points: (512, 256),
        samples_per_axis: 3,
        noise_rel: noise,
        perturb: Default::default(),
        seed,
    };
    let points = scene.shading_points()?;
    let mats = scene.point_materials(&points);
    let mop: Vec<u32> = (0..points.len() as u32).collect();
    let surface = afm_core::render::ShadedSurface {
        mesh: &mesh,
        points: &points,
        materials: &mats,
        material_of_point: &mop,
        shading_normal_object: None,
    };
    let lighting = afm_core::integral::Lighting::new(scene.environment.clone());
    let mut noise_rng = Rng::new(seed);
    let mut imgs = Vec::with_capacity(poses.len());
    for &pose in poses {
        let rad = afm_core::render::shade_points(
            &surface,
            &lighting,
            &afm_core::integral::Prefiltered,
            &camera,
            pose,
        )?;
        let img = afm_core::render::render_image(&mesh, &points, &rad, &camera, pose, 3)?;
        let noisy: Vec<[f32; 3]> = img
            .radiance
            .iter()
            .map(|r| {
                let s = (*r + Vec3::splat(0.05)) * noise;
                (*r + Vec3::new(noise_rng.normal(), noise_rng.normal(), noise_rng.normal()) * s)
                    .max(Vec3::ZERO)
                    .to_array()
            })
            .collect();
        imgs.push(tracking_gray(size, size, &noisy));
    }
    Ok((camera, mesh, imgs))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn camera() -> Camera {
        Camera::look_at_pinhole(Vec3::new(0.3, -0.2, 4.0), Vec3::ZERO, 160, 120, 0.8)
    }

    #[test]
    fn pnp_recovers_a_pose_from_noisy_correspondences() {
        let cam = camera();
        let k = Pinhole::of(&cam).unwrap();
        let truth = Pose {
            r: rotation_from_vector(DVec3::new(0.4, -1.2, 2.5)),
            t: DVec3::new(0.1, -0.2, 4.2),
        };
        let mut rng = afm_core::synth::Rng::new(3);
        let pts: Vec<(DVec2, DVec3)> = (0..12)
            .map(|_| {
                let x = DVec3::new(
                    rng.normal() as f64,
                    rng.normal() as f64,
                    rng.normal() as f64,
                ) * 0.5;
                let px = k.project(truth.apply(x)).unwrap()
                    + DVec2::new(rng.normal() as f64, rng.normal() as f64) * 0.3;
                (px, x)
            })
            .collect();
        let (pose, rms) = pnp(&k, &pts).unwrap();
        assert!(rotation_angle_deg(pose.r, truth.r) < 0.5, "{pose:?}");
        assert!((pose.t - truth.t).length() < 0.05, "{pose:?}");
        assert!(rms < 0.6, "{rms}");
        assert!(pnp(&k, &pts[..5]).is_err());
    }

    #[test]
    fn lucas_kanade_follows_a_shifted_texture() {
        let mut rng = afm_core::synth::Rng::new(9);
        let base: Vec<f32> = (0..96 * 96).map(|_| rng.uniform()).collect();
        let img = gaussian_blur(
            &GrayImage {
                width: 96,
                height: 96,
                data: base,
            },
            1.5,
        );
        let shift = DVec2::new(3.3, -2.4);
        let moved = GrayImage {
            width: 96,
            height: 96,
            data: (0..96 * 96)
                .map(|k| img.bilinear((k % 96) as f64 - shift.x, (k / 96) as f64 - shift.y))
                .collect(),
        };
        let (a, b) = (Pyramid::new(&img, 3), Pyramid::new(&moved, 3));
        let p = DVec2::new(48.5, 40.5);
        let q = track_lk(&a, &b, p, DVec2::ZERO, 5).unwrap();
        assert!((q - p - shift).length() < 0.05, "{q}");
        let corners = shi_tomasi(&img, 30, 0.01, 5.0, |_, _| true, &[]);
        assert_eq!(corners.len(), 30);
    }

    #[test]
    fn tracking_40_frames_of_a_textured_sphere_keeps_the_pose() {
        let t0 = std::time::Instant::now();
        let (cam, mesh, imgs, truth) = synthetic_textured_sequence(256, 360, 40, 0.01, 5).unwrap();
        let t_render = t0.elapsed().as_secs_f64();
        let reg = register_sequence(
            &cam,
            &mesh,
            imgs.len(),
            truth[0],
            &RegisterOptions::default(),
            |i| Ok(imgs[i].clone()),
            |_, _| {},
        )
        .unwrap();
        let errs = rotation_errors(&reg.poses, &truth);
        let mean = errs.iter().sum::<f64>() / errs.len() as f64;
        let last = *errs.last().unwrap();
        eprintln!(
            "register 40 frames: mean {mean:.3} deg, last {last:.3} deg, render {t_render:.1} s, track {:.1} s",
            t0.elapsed().as_secs_f64() - t_render
        );
        // Measured: mean 0.18 deg, last 0.14 deg.
        assert!(mean < 0.5 && last < 1.0, "mean {mean} last {last}");
        assert!(reg.reports.iter().all(|r| r.inliers >= 20));
    }

    /// The full measurement (a table on stdout): `cargo test -p afm-capture --release --lib
    /// -- --ignored --nocapture registration_360`. Prints the error of the tracker's pose
    /// (online, before any adjustment reached that frame) and of the returned pose per frame.
    #[test]
    #[ignore]
    fn registration_360_frames_two_axes_table() {
        let t0 = std::time::Instant::now();
        let (cam, mesh, imgs, truth) =
            synthetic_textured_sequence(256, 360, 360, 0.01, 11).unwrap();
        let t_render = t0.elapsed().as_secs_f64();
        let t1 = std::time::Instant::now();
        let online = std::cell::RefCell::new(Vec::new());
        let outcome = register_sequence(
            &cam,
            &mesh,
            imgs.len(),
            truth[0],
            &RegisterOptions::default(),
            |i| Ok(imgs[i].clone()),
            |f, pose| {
                online
                    .borrow_mut()
                    .push(rotation_errors(&[pose], &truth[f..=f])[0])
            },
        );
        let t_track = t1.elapsed().as_secs_f64();
        let online = online.into_inner();
        let reg = match outcome {
            Ok(reg) => reg,
            Err(e) => {
                let n = online.len();
                println!(
                    "tracking lost after {n} of 360 frames ({e}); online mean {:.3} deg",
                    online.iter().sum::<f64>() / n as f64
                );
                panic!("{e}");
            }
        };
        let errs = rotation_errors(&reg.poses, &truth);
        println!("frame  rot_err_deg  online_deg  tracked inliers reacquired added loop");
        for (f, e) in errs.iter().enumerate() {
            if f % 20 == 0 || f + 1 == errs.len() || reg.reports[f].loop_closed {
                let r = &reg.reports[f];
                println!(
                    "{f:5}  {e:11.3}  {:10.3}  {:7} {:7} {:10} {:5} {:4}",
                    online[f],
                    r.tracked,
                    r.inliers,
                    r.reacquired,
                    r.added,
                    if r.loop_closed { "yes" } else { "" }
                );
            }
        }
        let n = errs.len() as f64;
        let mean = errs.iter().sum::<f64>() / n;
        let max = errs.iter().copied().fold(0.0, f64::max);
        let online_mean = online.iter().sum::<f64>() / n;
        println!(
            "360 frames, 2 axes, 256x256 pinhole, 1% noise: mean rotation error {mean:.3} deg (max {max:.3}), drift at last frame {:.3} deg; online (tracker only): mean {online_mean:.3}, last {:.3} deg; {} loop closures, final adjustment {:?}; render {t_render:.1} s, track {t_track:.1} s ({:.1} ms/frame)",
            errs[errs.len() - 1],
            online[online.len() - 1],
            reg.closures.len(),
            reg.bundle,
            1000.0 * t_track / n
        );
        assert!(mean < 0.5, "mean rotation error {mean} deg");
        assert!(
            errs[errs.len() - 1] < 2.0,
            "drift {} deg",
            errs[errs.len() - 1]
        );
    }

    /// Drift needs a long sequence; a full turn about one axis at 6 degrees per frame is
    /// short but brings the first frame's surface back, so it checks both the tracker (the
    /// error before the turn closes) and the loop closure with the final adjustment.
    #[test]
    fn one_turn_closes_the_loop_and_keeps_the_drift_small() {
        let (cam, mesh, imgs, truth) = synthetic_textured_sequence(160, 120, 60, 0.01, 3).unwrap();
        let run = |opts: &RegisterOptions| {
            register_sequence(
                &cam,
                &mesh,
                imgs.len(),
                truth[0],
                opts,
                |i| Ok(imgs[i].clone()),
                |_, _| {},
            )
            .unwrap()
        };
        let reg = run(&RegisterOptions::default());
        let errs = rotation_errors(&reg.poses, &truth);
        let mean = errs.iter().sum::<f64>() / errs.len() as f64;
        let last = errs[errs.len() - 1];
        let found: usize = reg.reports[40..].iter().map(|r| r.reacquired).sum();
        eprintln!(
            "one turn, 60 frames: mean {mean:.3} deg, last {last:.3} deg, {found} found again after frame 40, {} closures, adjustment {:?}",
            reg.closures.len(),
            reg.bundle
        );
        // The frame-0 surface comes back in the last ~15 frames; its landmarks are found again.
        assert!(found >= 10, "{found} landmarks found again");
        assert!(mean < 0.5 && last < 1.0, "mean {mean} last {last}");
        let b = reg.bundle.expect("final adjustment");
        assert!(
            b.rms_after_px <= b.rms_before_px && b.rms_after_px < 0.5,
            "{b:?}"
        );
        // The tracker alone (no loop closure, no final adjustment) ends further off: measured
        // 3.0 deg at the last frame, against 0.3 with them.
        let alone = run(&RegisterOptions {
            bundle_iterations: 0,
            ..Default::default()
        });
        let last_alone = *rotation_errors(&alone.poses, &truth).last().unwrap();
        assert!(
            last_alone > last,
            "tracker alone {last_alone} deg, adjusted {last} deg"
        );
    }

    /// Writes `imgs` (tracking gray, sRGB-encoded) as a linear EXR capture folder with
    /// identity placeholder poses and the `stage` record given.
    fn write_capture(dir: &Path, cam: &Camera, mesh: &Mesh, imgs: &[GrayImage], stage: Value) {
        mesh.write_obj(&dir.join("mesh.obj")).unwrap();
        let mut frames = Vec::new();
        for (i, g) in imgs.iter().enumerate() {
            let path = format!("frames/{i:05}.exr");
            let data = g
                .data
                .iter()
                .map(|v| [afm_core::io::srgb_decode(*v); 3])
                .collect();
            let img = afm_core::io::RgbImage {
                width: g.width,
                height: g.height,
                data,
            };
            afm_core::io::write_exr_rgb(&dir.join(&path), &img).unwrap();
            frames.push(afm_core::capture::Frame {
                file_path: path,
                object_to_world: Mat4::IDENTITY,
                time_s: None,
                mask_path: None,
            });
        }
        Capture {
            dir: dir.to_path_buf(),
            camera: *cam,
            mesh: "mesh.obj".into(),
            color: afm_core::capture::ColorEncoding::Linear,
            exposure: 1.0,
            frames,
            stage: Some(stage),
            truth: None,
        }
        .save(dir)
        .unwrap();
    }

    /// A stage capture with a known mount: a pan sweep at tilt -25, the tilt turned to +25,
    /// a pan sweep back, 3 deg per frame; the object tilted and off-centre on the platform
    /// and the stage's axes a few degrees off the world's. Registration from the true first
    /// pose, then the mount fitted from a start perturbed by 3 degrees and 0.03 units.
    #[test]
    fn mount_refined_by_registration_recovers_the_mount_and_beats_the_registration() {
        use crate::mount::Mount;
        let mut angles = Vec::new();
        for i in 0..=40 {
            angles.push(Angles::new(-60.0 + 3.0 * i as f64, -25.0));
        }
        for i in 1..=16 {
            angles.push(Angles::new(60.0, -25.0 + 3.125 * i as f64));
        }
        for i in 1..=40 {
            angles.push(Angles::new(60.0 - 3.0 * i as f64, 25.0));
        }
        let rt = |axis: DVec3, deg: f64, t: DVec3| {
            DMat4::from_rotation_translation(
                glam::DQuat::from_axis_angle(axis.normalize(), deg.to_radians()),
                t,
            )
        };
        let truth = Mount {
            stage_to_world: rt(
                DVec3::new(1.0, 0.0, 0.3),
                4.0,
                DVec3::new(0.02, -0.04, 0.03),
            ),
            object_to_platform: rt(
                DVec3::new(0.3, 1.0, -0.5),
                70.0,
                DVec3::new(0.05, 0.03, -0.04),
            ),
        };
        let poses: Vec<Mat4> = angles.iter().map(|a| truth.pose(a).as_mat4()).collect();
        let (cam, mesh, imgs) = synthetic_textured_frames(192, &poses, 0.01, 8).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let stage = json!({
            "kind": "step-and-shoot",
            "angles_deg": angles.iter().map(|a| [a.pan_deg, a.tilt_deg]).collect::<Vec<_>>(),
            "pose_source": {"poses": "stage", "mount_calibrated": false},
        });
        write_capture(dir.path(), &cam, &mesh, &imgs, stage);
        let start = Mount {
            stage_to_world: rt(DVec3::new(0.2, 0.9, 0.1), 3.0, DVec3::new(0.03, 0.0, -0.02))
                * truth.stage_to_world,
            object_to_platform: rt(DVec3::new(-0.7, 0.1, 0.6), 3.0, DVec3::new(0.0, -0.03, 0.0))
                * truth.object_to_platform,
        };
        let reg = register_capture(
            dir.path(),
            &FirstPose::Pose(poses[0]),
            &RegisterOptions::default(),
            &MountRefinement::Refine {
                start: Some(Box::new(start)),
            },
            |_, _| {},
        )
        .unwrap();
        let fit = reg.mount.expect("mount fit");
        let reg_err = rotation_errors(&reg.poses, &poses);
        let back = Capture::load(dir.path()).unwrap();
        let written: Vec<Mat4> = back.frames.iter().map(|f| f.object_to_world).collect();
        let mount_err = rotation_errors(&written, &poses);
        let mean = |e: &[f64]| e.iter().sum::<f64>() / e.len() as f64;
        let max = |e: &[f64]| e.iter().copied().fold(0.0, f64::max);
        let rot =
            |a: &DMat4, b: &DMat4| rotation_angle_deg(DMat3::from_mat4(*a), DMat3::from_mat4(*b));
        let s_err = rot(&fit.mount.stage_to_world, &truth.stage_to_world);
        let m_err = rot(&fit.mount.object_to_platform, &truth.object_to_platform);
        let t_err = |a: &DMat4, b: &DMat4| (a.w_axis - b.w_axis).truncate().length();
        eprintln!(
            "mount: stage {s_err:.3} deg / {:.4}, object {m_err:.3} deg / {:.4} off; fit rms {:.3} deg, {:.4}; registration mean {:.3} max {:.3} deg, mount poses mean {:.3} max {:.3} deg",
            t_err(&fit.mount.stage_to_world, &truth.stage_to_world),
            t_err(&fit.mount.object_to_platform, &truth.object_to_platform),
            fit.rms_rotation_deg,
            fit.rms_translation,
            mean(&reg_err),
            max(&reg_err),
            mean(&mount_err),
            max(&mount_err)
        );
        // The start was 3 degrees off each; the fit averages the registration's per-frame
        // errors (mean ~0.2 deg, partly correlated along the sequence) over 97 frames, so it
        // should land within a fraction of them: 0.25 deg allows the correlated part.
        assert!(
            s_err < 0.25 && m_err < 0.25,
            "stage {s_err} object {m_err} deg off"
        );
        assert!(
            t_err(&fit.mount.stage_to_world, &truth.stage_to_world) < 0.02
                && t_err(&fit.mount.object_to_platform, &truth.object_to_platform) < 0.02,
            "{:?}",
            fit.mount
        );
        assert!(fit.several_axes);
        assert!(mean(&mount_err) < mean(&reg_err), "mount poses not better");
        assert!(max(&mount_err) < max(&reg_err));
        // The poses written are the mount's, and the record says so.
        for (a, w) in angles.iter().zip(&written) {
            assert!(w.abs_diff_eq(fit.mount.pose(a).as_mat4(), 1e-5));
        }
        let st = back.stage.unwrap();
        assert_eq!(st["pose_source"]["mount_calibrated"], true);
        assert_eq!(st["pose_source"]["poses"], "stage+mount");
        assert_eq!(st["mount"]["start"], "given mount");
        assert!(st["mount"]["fit"]["rms_rotation_deg"].as_f64().unwrap() < 1.0);
        // Without a start, the closed form lands in the same minimum.
        let registered: Vec<DMat4> = reg.poses.iter().map(|p| p.as_dmat4()).collect();
        let free = crate::mount::fit_mount(&angles, &registered, 1.0, None).unwrap();
        for a in [angles[0], angles[50], angles[96]] {
            let d = rotation_angle_deg(
                DMat3::from_mat4(free.mount.pose(&a)),
                DMat3::from_mat4(fit.mount.pose(&a)),
            );
            assert!(d < 0.01, "{d}");
        }
    }

    #[test]
    fn stage_angles_are_read_where_capture_and_import_record_them() {
        let cap = |stage: Value| Capture {
            dir: "/x".into(),
            camera: camera(),
            mesh: "m.obj".into(),
            color: afm_core::capture::ColorEncoding::Linear,
            exposure: 1.0,
            frames: vec![
                afm_core::capture::Frame {
                    file_path: "a.exr".into(),
                    object_to_world: Mat4::IDENTITY,
                    time_s: None,
                    mask_path: None,
                };
                2
            ],
            stage: Some(stage),
            truth: None,
        };
        let a = capture_stage_angles(&cap(json!({"angles_deg": [[1.0, 2.0], [3.0, 4.0]]})));
        assert_eq!(a.unwrap()[1], Angles::new(3.0, 4.0));
        let b = capture_stage_angles(&cap(
            json!({"pose_source": {"angles_deg": [[1.0, 2.0], [5.0, 6.0]]}}),
        ));
        assert_eq!(b.unwrap()[1], Angles::new(5.0, 6.0));
        let e = capture_stage_angles(&cap(json!({"angles_deg": [[1.0, 2.0]]})))
            .unwrap_err()
            .to_string();
        assert!(e.contains("1 entries for 2 frames"), "{e}");
        let e = capture_stage_angles(&cap(json!({"angles_deg": [[1.0], [2.0, "x"]]})))
            .unwrap_err()
            .to_string();
        assert!(e.contains("angles_deg[0]"), "{e}");
    }

    #[test]
    fn refining_a_mount_needs_stage_angles() {
        let (cam, mesh, imgs, truth) = synthetic_textured_sequence(96, 360, 3, 0.01, 2).unwrap();
        let dir = tempfile::tempdir().unwrap();
        write_capture(dir.path(), &cam, &mesh, &imgs, json!({"kind": "video"}));
        let e = register_capture(
            dir.path(),
            &FirstPose::Pose(truth[0]),
            &RegisterOptions::default(),
            &MountRefinement::Refine { start: None },
            |_, _| {},
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("capture.json") && e.contains("stage.angles_deg"),
            "{e}"
        );
    }

    #[test]
    fn register_capture_from_correspondences_writes_the_poses() {
        let (cam, mesh, imgs, truth) = synthetic_textured_sequence(192, 360, 16, 0.01, 2).unwrap();
        let dir = tempfile::tempdir().unwrap();
        mesh.write_obj(&dir.path().join("mesh.obj")).unwrap();
        let mut frames = Vec::new();
        for (i, g) in imgs.iter().enumerate() {
            let path = format!("frames/{i:05}.exr");
            let data = g
                .data
                .iter()
                .map(|v| [afm_core::io::srgb_decode(*v); 3])
                .collect();
            let img = afm_core::io::RgbImage {
                width: g.width,
                height: g.height,
                data,
            };
            afm_core::io::write_exr_rgb(&dir.path().join(&path), &img).unwrap();
            frames.push(afm_core::capture::Frame {
                file_path: path,
                object_to_world: Mat4::IDENTITY,
                time_s: None,
                mask_path: None,
            });
        }
        let cap = Capture {
            dir: dir.path().to_path_buf(),
            camera: cam,
            mesh: "mesh.obj".into(),
            color: afm_core::capture::ColorEncoding::Linear,
            exposure: 1.0,
            frames,
            stage: Some(json!({"pose_source": {"poses": "placeholder"}})),
            truth: None,
        };
        cap.save(dir.path()).unwrap();
        // Marks: visible mesh vertices at the true first pose, clicked to 0.3 px.
        let k = Pinhole::of(&cam).unwrap();
        let p0 = Pose::from_mat4(cam.camera_to_world.as_dmat4().inverse() * truth[0].as_dmat4());
        let mut rng = afm_core::synth::Rng::new(4);
        let points: Vec<(DVec2, DVec3)> = mesh
            .positions
            .iter()
            .step_by(37)
            .map(|p| p.as_dvec3())
            .filter(|x| p0.apply(*x).z < 3.3)
            .take(10)
            .map(|x| {
                let px = k.project(p0.apply(x)).unwrap()
                    + DVec2::new(rng.normal() as f64, rng.normal() as f64) * 0.3;
                (px, x)
            })
            .collect();
        assert!(points.len() >= 6);
        let marks = Correspondences { frame: 0, points };
        let reg = register_capture(
            dir.path(),
            &FirstPose::Correspondences(marks),
            &RegisterOptions::default(),
            &MountRefinement::Off,
            |_, _| {},
        )
        .unwrap();
        let back = Capture::load(dir.path()).unwrap();
        let written: Vec<Mat4> = back.frames.iter().map(|f| f.object_to_world).collect();
        let errs = rotation_errors(&written, &truth);
        let mean = errs.iter().sum::<f64>() / errs.len() as f64;
        assert!(mean < 1.0 && errs[0] < 1.0, "{errs:?}");
        assert_eq!(reg.poses.len(), 16);
        let st = back.stage.unwrap();
        assert_eq!(st["pose_source"]["poses"], "registered");
        assert_eq!(st["registration"]["frames"], 16);
        assert_eq!(st["registration"]["first_pose"]["from"], "correspondences");
    }

    #[test]
    fn bad_correspondence_and_pose_files_name_file_and_key() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("marks.json");
        std::fs::write(
            &p,
            r#"{"format":"afm-correspondences/1","points":[{"pixel":[1,2],"object":[1,2]}]}"#,
        )
        .unwrap();
        let e = Correspondences::load(&p).unwrap_err().to_string();
        assert!(
            e.contains("marks.json") && e.contains("points[0].object"),
            "{e}"
        );
        let c = Correspondences {
            frame: 0,
            points: (0..6)
                .map(|i| (DVec2::splat(i as f64), DVec3::splat(i as f64)))
                .collect(),
        };
        c.save(&p).unwrap();
        assert_eq!(Correspondences::load(&p).unwrap(), c);
        let q = dir.path().join("pose.json");
        std::fs::write(
            &q,
            r#"{"object_to_world":[[2,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}"#,
        )
        .unwrap();
        assert!(load_pose(&q).unwrap_err().to_string().contains("rigid"));
        std::fs::write(
            &q,
            r#"{"object_to_world":[[1,0,0,5],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}"#,
        )
        .unwrap();
        assert_eq!(load_pose(&q).unwrap().w_axis.x, 5.0);
    }
}
