//! Registration of the mesh to every frame (the paper's §5).
//!
//! * **First frame**: from marked 2D-3D correspondences ([`Correspondences`], at least 6
//!   non-coplanar points) by PnP: the direct linear transform on normalised image
//!   coordinates, then Levenberg–Marquardt on the reprojection error ([`pnp`]); or from a
//!   given pose.
//! * **Tracking**: Shi-Tomasi corners ([`shi_tomasi`]) inside the object's image (the mesh
//!   rasterised at the current pose, eroded away from the silhouette), lifted onto the mesh
//!   by casting each corner's exact ray at the triangles the rasteriser saw around it; then
//!   per frame, pyramidal Lucas–Kanade ([`track_lk`], Bouguet's iteration, with a
//!   forward-backward check) to the next frame, a robust pose by RANSAC (4-point samples,
//!   each solved by LM from the constant-velocity prediction, scored by inliers) and LM on
//!   the inliers; points that turn away, become occluded or are outliers are dropped, and
//!   new corners are detected when fewer than [`RegisterOptions::min_points`] remain.
//! * **Report**: per frame the tracked and inlier counts, RMS reprojection error and
//!   re-detections ([`FrameReport`]); the poses are written as `object_to_world`.
//!
//! Accuracy (synthetic textured sphere, 256x256, 1% noise, 2°/frame): 0.18° mean over 40
//! frames; over a 360-frame 2-axis turn it drifts past ~120 frames and can lose track (see
//! the ignored `registration_360_frames_two_axes_table` test and ARCHITECTURE.md).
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
        let text = std::fs::read_to_string(path).map_err(|e| Error::File {
            path: path.to_path_buf(),
            source: e,
        })?;
        let v: Value = serde_json::from_str(&text)
            .map_err(|e| Error::input(path, format!("not JSON: {e}")))?;
        if v["format"] != CORRESPONDENCES_FORMAT {
            return Err(Error::input(
                path,
                format!("\"format\" must be {CORRESPONDENCES_FORMAT:?}"),
            ));
        }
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
    let text = std::fs::read_to_string(path).map_err(|e| Error::File {
        path: path.to_path_buf(),
        source: e,
    })?;
    let v: Value =
        serde_json::from_str(&text).map_err(|e| Error::input(path, format!("not JSON: {e}")))?;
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
// The tracker

/// Options of [`register_sequence`].
#[derive(Clone, Debug)]
pub struct RegisterOptions {
    /// Most points tracked at once.
    pub max_points: usize,
    /// Re-detect corners when fewer than this many points survive a frame.
    pub min_points: usize,
    /// Lucas–Kanade window half-size (pixels at each level).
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
    /// Points whose residual exceeds 3x the median (but at least this, pixels) are dropped.
    pub prune_px: f64,
    /// Degrees the view may turn before a point's reference appearance is renewed.
    pub refresh_deg: f64,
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
            prune_px: 0.5,
            refresh_deg: 10.0,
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
    /// Corners added after this frame's pose.
    pub added: usize,
    /// Rotation from the previous frame's pose, degrees.
    pub step_deg: f64,
}

/// The result of a registration.
#[derive(Clone, Debug)]
pub struct Registration {
    /// `object_to_world` per frame.
    pub poses: Vec<Mat4>,
    pub reports: Vec<FrameReport>,
}

impl Registration {
    /// The summary recorded in `capture.json` (`stage.registration`).
    pub fn summary_json(&self) -> Value {
        let n = self.reports.len().max(1) as f64;
        let mean_rms = self.reports.iter().map(|r| r.rms_px).sum::<f64>() / n;
        let worst = self.reports.iter().map(|r| r.rms_px).fold(0.0, f64::max);
        let total: f64 = self.reports.iter().map(|r| r.step_deg).sum();
        json!({
            "method": "PnP first frame; pyramidal Lucas-Kanade on Shi-Tomasi corners lifted onto the mesh; RANSAC + LM per frame",
            "frames": self.reports.len(),
            "mean_rms_px": mean_rms,
            "worst_rms_px": worst,
            "min_inliers": self.reports.iter().map(|r| r.inliers).min().unwrap_or(0),
            "redetections": self.reports.iter().filter(|r| r.added > 0).count(),
            "total_rotation_deg": total,
            "drift_note": "drift cannot be measured without ground truth; it grows with each re-detection (points lifted at an estimated pose)",
        })
    }
}

/// A tracked surface point.
#[derive(Clone, Copy, Debug)]
struct Track {
    px: DVec2,
    object: DVec3,
    normal: DVec3,
    /// Frame where the point was detected, and its position there: each frame's position is
    /// re-aligned to that first appearance, so that tracking errors do not accumulate.
    ref_frame: usize,
    ref_px: DVec2,
    /// The pose's rotation at the reference frame.
    ref_rot: DMat3,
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

    /// Lifts `pixels` onto the mesh at `pose`; returns the tracks of those that hit the
    /// surface inside the eroded object region facing the camera.
    fn lift(
        &self,
        pose: &Pose,
        pixels: &[DVec2],
        gbuf: &afm_core::raster::GBuffer,
        frame: usize,
    ) -> Vec<Track> {
        let (w, h) = (gbuf.width as i64, gbuf.height as i64);
        let pose_inv = Pose {
            r: pose.r.transpose(),
            t: -(pose.r.transpose() * pose.t),
        };
        let mut out = Vec::new();
        for &p in pixels {
            // The ray in object space.
            let dc = DVec3::new(
                (p.x - self.k.cx) / self.k.fx,
                (p.y - self.k.cy) / self.k.fy,
                1.0,
            )
            .normalize();
            let o = pose_inv.t;
            let d = pose_inv.r * dc;
            let (ix, iy) = (p.x.floor() as i64, p.y.floor() as i64);
            let mut best: Option<(f64, DVec3, DVec3)> = None;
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
                            let n =
                                (nrm[0] * (1.0 - u - vv) + nrm[1] * u + nrm[2] * vv).normalize();
                            best = Some((t, o + d * t, n));
                        }
                    }
                }
            }
            if let Some((_, x, n)) = best {
                out.push(Track {
                    px: p,
                    object: x,
                    normal: n,
                    ref_frame: frame,
                    ref_px: p,
                    ref_rot: pose.r,
                });
            }
        }
        out
    }

    /// Whether the track's surface point faces the camera and is not occluded at `pose`.
    fn visible(&self, pose: &Pose, t: &Track, gbuf: &afm_core::raster::GBuffer) -> bool {
        let pc = pose.apply(t.object);
        let n = pose.r * t.normal;
        if n.dot(-pc.normalize()) < self.min_cos {
            return false;
        }
        let Some(px) = self.k.project(pc) else {
            return false;
        };
        let (x, y) = (px.x.floor() as i64, px.y.floor() as i64);
        if x < 0 || y < 0 || x >= gbuf.width as i64 || y >= gbuf.height as i64 {
            return false;
        }
        let depth = gbuf.depth[gbuf.sample_index(x as u32, y as u32)] as f64;
        depth.is_finite() && (pc.z - depth).abs() < 0.02 * pc.z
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

fn ransac_pose(
    k: &Pinhole,
    prior: &Pose,
    pts: &[(DVec2, DVec3)],
    opts: &RegisterOptions,
    rng: &mut afm_core::synth::Rng,
) -> Option<(Pose, Vec<bool>)> {
    if pts.len() < 6 {
        return None;
    }
    let inliers_of = |pose: &Pose| -> Vec<bool> {
        let mut r = vec![0.0; 2 * pts.len()];
        reprojection(k, pose, pts, &mut r);
        (0..pts.len())
            .map(|i| (r[2 * i] * r[2 * i] + r[2 * i + 1] * r[2 * i + 1]).sqrt() < opts.inlier_px)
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
    for _ in 0..3 {
        let sub: Vec<(DVec2, DVec3)> = pts
            .iter()
            .zip(&best)
            .filter(|(_, b)| **b)
            .map(|(p, _)| *p)
            .collect();
        if sub.len() < 6 {
            return None;
        }
        let (pose, _) = refine_pose(k, &best_pose, &sub, 50);
        best_pose = pose;
        best = inliers_of(&pose);
    }
    (count(&best) >= 6).then_some((best_pose, best))
}

/// Tracks the object through `n_frames` frames (`frame(i)` gives frame `i` as gray values,
/// perceptually encoded for best results) from the known `first` object-to-world pose of
/// frame 0. `progress(i, object_to_world)` is called after each frame.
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
    let mut rng = afm_core::synth::Rng::new(opts.seed);
    let mut pose = Pose::from_mat4(scene.cam_from_world * first.as_dmat4());
    let mut prev_pose = pose;
    let img0 = frame(0)?;
    if (img0.width, img0.height) != (camera.width, camera.height) {
        return Err(Error::Invalid(format!(
            "frame 0 is {}x{} but the camera is {}x{}",
            img0.width, img0.height, camera.width, camera.height
        )));
    }
    let mut pyr = Pyramid::new(&img0, opts.levels);
    let mut refs: std::collections::HashMap<usize, GrayImage> = std::collections::HashMap::new();
    refs.insert(0, pyr.levels[0].clone());
    let gbuf = rasterize(mesh, scene.object_to_world(&pose), camera, 1);
    let mask = scene.object_mask(&gbuf, opts.erode_px);
    let w = camera.width;
    let corners = shi_tomasi(
        &img0,
        opts.max_points,
        0.01,
        opts.min_distance_px,
        |x, y| mask[(y * w + x) as usize],
        &[],
    );
    let mut tracks: Vec<Track> = scene
        .lift(&pose, &corners, &gbuf, 0)
        .into_iter()
        .filter(|t| scene.visible(&pose, t, &gbuf))
        .collect();
    if tracks.len() < 6 {
        return Err(Error::Solve(format!(
            "frame 0: only {} trackable corners on the object at the first pose (is the pose right, the object textured?)",
            tracks.len()
        )));
    }
    let mut poses = vec![scene.object_to_world(&pose)];
    let mut reports = vec![FrameReport {
        frame: 0,
        tracked: tracks.len(),
        inliers: tracks.len(),
        rms_px: 0.0,
        added: tracks.len(),
        step_deg: 0.0,
    }];
    progress(0, poses[0]);
    for f in 1..n_frames {
        let img = frame(f)?;
        if (img.width, img.height) != (camera.width, camera.height) {
            return Err(Error::Invalid(format!(
                "frame {f} is {}x{} but the camera is {}x{}",
                img.width, img.height, camera.width, camera.height
            )));
        }
        let next = Pyramid::new(&img, opts.levels);
        // Constant-velocity prediction of the pose and of each point's displacement.
        let vel_r = pose.r * prev_pose.r.transpose();
        let predicted = Pose {
            r: nearest_rotation(vel_r * pose.r),
            t: pose.t + (pose.t - prev_pose.t),
        };
        let mut moved: Vec<(DVec2, Track)> = Vec::new();
        for t in &tracks {
            let guess = k
                .project(predicted.apply(t.object))
                .map_or(DVec2::ZERO, |q| q - t.px);
            let Some(q) = track_lk(&pyr, &next, t.px, guess, opts.window_half) else {
                continue;
            };
            let Some(back) = track_lk(&next, &pyr, q, t.px - q, opts.window_half) else {
                continue;
            };
            if (back - t.px).length() > opts.fb_px {
                continue;
            }
            // Re-align to the point's first appearance (affine + gain absorb the change of
            // view); a point that no longer matches it is dropped.
            let q = match refs.get(&t.ref_frame) {
                Some(r) if t.ref_frame + 1 < f => {
                    match affine_refine(
                        r,
                        &next.levels[0],
                        t.ref_px,
                        q - t.ref_px,
                        opts.window_half,
                    ) {
                        Some(d) if (t.ref_px + d - q).length() < 0.75 => t.ref_px + d,
                        _ => continue,
                    }
                }
                _ => q,
            };
            moved.push((q, *t));
        }
        let corr: Vec<(DVec2, DVec3)> = moved.iter().map(|(q, t)| (*q, t.object)).collect();
        let (new_pose, inl) =
            ransac_pose(&k, &predicted, &corr, opts, &mut rng).ok_or_else(|| {
                Error::Solve(format!(
                    "frame {f}: tracking lost ({} of {} points tracked, too few agree on a pose)",
                    moved.len(),
                    tracks.len()
                ))
            })?;
        // Prune beyond 3x the median residual (at least `prune_px`): tracks slowly slipping
        // off their surface point would otherwise stay inliers and pull the pose.
        let mut all_res = vec![0.0; 2 * corr.len()];
        reprojection(&k, &new_pose, &corr, &mut all_res);
        let norms: Vec<f64> = (0..corr.len())
            .map(|i| all_res[2 * i].hypot(all_res[2 * i + 1]))
            .collect();
        let mut sorted: Vec<f64> = norms
            .iter()
            .zip(&inl)
            .filter(|(_, b)| **b)
            .map(|(r, _)| *r)
            .collect();
        sorted.sort_by(f64::total_cmp);
        let median = sorted.get(sorted.len() / 2).copied().unwrap_or(0.0);
        let cut = (3.0 * median).max(opts.prune_px).min(opts.inlier_px);
        let inl: Vec<bool> = inl
            .iter()
            .zip(&norms)
            .map(|(b, r)| *b && *r < cut)
            .collect();
        let inlier_corr: Vec<(DVec2, DVec3)> = corr
            .iter()
            .zip(&inl)
            .filter(|(_, b)| **b)
            .map(|(c, _)| *c)
            .collect();
        let new_pose = if inlier_corr.len() >= 6 {
            refine_pose(&k, &new_pose, &inlier_corr, 30).0
        } else {
            new_pose
        };
        let mut res = vec![0.0; 2 * inlier_corr.len()];
        reprojection(&k, &new_pose, &inlier_corr, &mut res);
        let rms = (res.iter().map(|e| e * e).sum::<f64>() / inlier_corr.len().max(1) as f64).sqrt();
        let gbuf = rasterize(mesh, scene.object_to_world(&new_pose), camera, 1);
        tracks = moved
            .iter()
            .zip(&inl)
            .filter(|(_, b)| **b)
            .map(|((q, t), _)| Track { px: *q, ..*t })
            .filter(|t| scene.visible(&new_pose, t, &gbuf))
            .collect();
        // Refresh the reference appearance of points seen from a view turned by more than
        // `refresh_deg` since: the 2D template moves on, the lifted 3D point stays.
        let mut refreshed = false;
        for t in &mut tracks {
            if rotation_angle_deg(t.ref_rot, new_pose.r) > opts.refresh_deg {
                t.ref_frame = f;
                t.ref_px = t.px;
                t.ref_rot = new_pose.r;
                refreshed = true;
            }
        }
        if refreshed {
            refs.insert(f, next.levels[0].clone());
        }
        // Windows must stay off the silhouette (the background does not move with the object).
        let mask = scene.object_mask(&gbuf, opts.erode_px);
        tracks.retain(|t| {
            let (x, y) = (t.px.x.floor() as i64, t.px.y.floor() as i64);
            x >= 0
                && y >= 0
                && x < w as i64
                && y < camera.height as i64
                && mask[(y * w as i64 + x) as usize]
        });
        let mut added = 0;
        if tracks.len() < opts.min_points {
            let have: Vec<DVec2> = tracks.iter().map(|t| t.px).collect();
            let want = opts.max_points.saturating_sub(tracks.len());
            let corners = shi_tomasi(
                &img,
                want,
                0.01,
                opts.min_distance_px,
                |x, y| mask[(y * w + x) as usize],
                &have,
            );
            let fresh: Vec<Track> = scene
                .lift(&new_pose, &corners, &gbuf, f)
                .into_iter()
                .filter(|t| scene.visible(&new_pose, t, &gbuf))
                .collect();
            added = fresh.len();
            tracks.extend(fresh);
            refs.insert(f, next.levels[0].clone());
        }
        // Forget reference images no live point refers to.
        refs.retain(|r, _| tracks.iter().any(|t| t.ref_frame == *r));
        reports.push(FrameReport {
            frame: f,
            tracked: moved.len(),
            inliers: inlier_corr.len(),
            rms_px: rms,
            added,
            step_deg: rotation_angle_deg(pose.r, new_pose.r),
        });
        prev_pose = pose;
        pose = new_pose;
        poses.push(scene.object_to_world(&pose));
        pyr = next;
        progress(f, poses[f]);
    }
    Ok(Registration { poses, reports })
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

/// Registers a capture folder in place: frame 0's pose by `first`, then tracking; writes every
/// frame's `object_to_world` and `stage.registration` (a summary and per-frame report) into
/// `capture.json` (atomically). Returns the registration.
pub fn register_capture(
    dir: &Path,
    first: &FirstPose,
    opts: &RegisterOptions,
    progress: impl FnMut(usize, Mat4),
) -> Result<Registration> {
    let mut cap = Capture::load(dir)?;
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
    let reg = register_sequence(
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
    for (f, p) in cap.frames.iter_mut().zip(&reg.poses) {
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
    if stage.get("pose_source").is_some() {
        stage["pose_source"]["poses"] = json!("registered");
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
        frames: plan_frames,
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
    let mut imgs = Vec::with_capacity(frames);
    let mut truth = Vec::with_capacity(frames);
    for f in 0..frames {
        let pose = Mat4::from_quat(scene.plan.rotation(f, plan_frames));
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
        truth.push(pose);
    }
    Ok((camera, mesh, imgs, truth))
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

    /// The full measurement (a table on stdout): `cargo test -p afm-capture --lib --
    /// --ignored --nocapture registration_360`. It reports how far tracking got when it is
    /// lost instead of failing, and asserts only the part measured to work (see the report
    /// in ARCHITECTURE.md).
    #[test]
    #[ignore]
    fn registration_360_frames_two_axes_table() {
        let t0 = std::time::Instant::now();
        let (cam, mesh, imgs, truth) =
            synthetic_textured_sequence(256, 360, 360, 0.01, 11).unwrap();
        let t_render = t0.elapsed().as_secs_f64();
        let t1 = std::time::Instant::now();
        let errs = std::cell::RefCell::new(Vec::new());
        let outcome = register_sequence(
            &cam,
            &mesh,
            imgs.len(),
            truth[0],
            &RegisterOptions::default(),
            |i| Ok(imgs[i].clone()),
            |f, pose| {
                errs.borrow_mut()
                    .push(rotation_errors(&[pose], &truth[f..=f])[0])
            },
        );
        let t_track = t1.elapsed().as_secs_f64();
        let errs = errs.into_inner();
        println!("frame  rot_err_deg");
        for (f, e) in errs.iter().enumerate() {
            if f % 20 == 0 || f + 1 == errs.len() {
                println!("{f:5}  {e:11.3}");
            }
        }
        let n = errs.len();
        let mean = errs.iter().sum::<f64>() / n as f64;
        match &outcome {
            Ok(_) => println!(
                "360 frames, 2 axes, 256x256 pinhole, 1% noise: mean rotation error {mean:.3} deg, drift at last frame {:.3} deg; render {t_render:.1} s, track {t_track:.1} s ({:.1} ms/frame)",
                errs[n - 1],
                1000.0 * t_track / n as f64
            ),
            Err(e) => println!(
                "tracking lost after {n} of 360 frames ({e}); mean rotation error over them {mean:.3} deg, at the last {:.3} deg; track {t_track:.1} s",
                errs[n - 1]
            ),
        }
        let first_half: f64 = errs.iter().take(90).sum::<f64>() / 90.0;
        assert!(
            first_half < 0.5,
            "mean error over frames 0..90: {first_half}"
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
