//! Temporal traces `T_x(t)` (§4.1): the radiance each surface point shows in each frame,
//! sampled from the capture's images where the point is visible.
//!
//! Layout: point-major (`radiance[p * frames + f]`), because every stage of the
//! reconstruction works on one point's whole trace at a time; observations are `f32` RGB
//! plus one validity byte, so memory is `13 * points * frames` bytes (256 x 256 points x
//! 1,000 frames: 0.85 GB) plus the per-frame poses. Normals and view directions are not
//! stored: they follow from the point, the pose and the camera in a few flops.

use crate::camera::Camera;
use crate::capture::Capture;
use crate::mesh::Mesh;
use crate::points::SurfacePoints;
use crate::raster::{point_visible, rasterize};
use glam::{Mat3, Mat4, Vec3};
use rayon::prelude::*;

/// Points that face the camera more obliquely than this (`n . v`) are not sampled by
/// default ([`TraceSet::with_min_cos_view`], `Params::min_cos_view`): their footprint spans
/// many texels and their pixels mix with the silhouette. Between 0.1 (the former cut) and
/// 0.2 lay most of the forward model's residual at the truth: 98% of it on a nearly
/// diffuse sphere (relative residual 0.00141 to 0.00003 without them) and 76% on a
/// 48x48-point patchwork (0.028 to 0.0068); docs/measurements.md.
pub const MIN_COS_VIEW: f32 = 0.2;

/// The observations of every point in every frame.
#[derive(Clone, Debug)]
pub struct TraceSet {
    pub points: SurfacePoints,
    pub camera: Camera,
    /// Per-frame `object_to_world`.
    pub poses: Vec<Mat4>,
    rotations: Vec<Mat3>,
    /// `radiance[p * frames + f]`, linear RGB.
    pub radiance: Vec<Vec3>,
    /// Whether `radiance[p * frames + f]` is an observation.
    pub valid: Vec<bool>,
    /// Views with `n . v` below this are not sampled (default [`MIN_COS_VIEW`]).
    pub min_cos_view: f32,
}

impl TraceSet {
    /// An empty trace set (no observations) for points seen at the given poses.
    pub fn new(points: SurfacePoints, camera: Camera, poses: Vec<Mat4>) -> TraceSet {
        let n = points.len() * poses.len();
        let rotations = poses.iter().map(|m| Mat3::from_mat4(*m)).collect();
        TraceSet {
            points,
            camera,
            poses,
            rotations,
            radiance: vec![Vec3::ZERO; n],
            valid: vec![false; n],
            min_cos_view: MIN_COS_VIEW,
        }
    }

    /// The same empty set, sampling only views with `n . v >= min_cos_view` (call before
    /// sampling; a value below 0 samples every view that faces the camera at all).
    pub fn with_min_cos_view(mut self, min_cos_view: f32) -> TraceSet {
        self.min_cos_view = min_cos_view;
        self
    }

    /// The traces of the points `idx` (increasing) only.
    pub fn subset(&self, idx: &[usize]) -> TraceSet {
        let nf = self.n_frames();
        let mut radiance = Vec::with_capacity(idx.len() * nf);
        let mut valid = Vec::with_capacity(idx.len() * nf);
        for &p in idx {
            radiance.extend_from_slice(&self.radiance[p * nf..(p + 1) * nf]);
            valid.extend_from_slice(&self.valid[p * nf..(p + 1) * nf]);
        }
        TraceSet {
            points: self.points.subset(idx),
            camera: self.camera,
            poses: self.poses.clone(),
            rotations: self.rotations.clone(),
            radiance,
            valid,
            min_cos_view: self.min_cos_view,
        }
    }

    /// Number of points.
    pub fn n_points(&self) -> usize {
        self.points.len()
    }

    /// Number of frames.
    pub fn n_frames(&self) -> usize {
        self.poses.len()
    }

    /// Index of point `p` in frame `f`.
    #[inline]
    pub fn index(&self, p: usize, f: usize) -> usize {
        p * self.poses.len() + f
    }

    /// World-space normal of point `p` in frame `f`.
    #[inline]
    pub fn normal_world(&self, p: usize, f: usize) -> Vec3 {
        (self.rotations[f] * self.points.normal_object[p]).normalize()
    }

    /// World-space position of point `p` in frame `f`.
    #[inline]
    pub fn position_world(&self, p: usize, f: usize) -> Vec3 {
        self.poses[f].transform_point3(self.points.position_object[p])
    }

    /// Unit direction from point `p` towards the camera in frame `f`.
    #[inline]
    pub fn view_world(&self, p: usize, f: usize) -> Vec3 {
        self.camera.direction_to_camera(self.position_world(p, f))
    }

    /// World rotation of frame `f`.
    #[inline]
    pub fn rotation(&self, f: usize) -> Mat3 {
        self.rotations[f]
    }

    /// The frames in which point `p` is valid, thinned evenly to at most `cap` (every
    /// `ceil(len / cap)`-th from the first; all of them where `cap` is 0).
    pub fn thinned_valid_frames(&self, p: usize, cap: usize) -> Vec<usize> {
        let frames: Vec<usize> = (0..self.n_frames())
            .filter(|&f| self.valid[self.index(p, f)])
            .collect();
        let stride = match cap {
            0 => 1,
            c => frames.len().div_ceil(c).max(1),
        };
        frames.into_iter().step_by(stride).collect()
    }

    /// Number of valid observations of point `p`.
    pub fn count_valid(&self, p: usize) -> usize {
        let f = self.n_frames();
        self.valid[p * f..(p + 1) * f]
            .iter()
            .filter(|v| **v)
            .count()
    }

    /// Fills the traces from already decoded frames (used by tests and the synthesiser):
    /// `frame(f)` returns `(radiance, valid)` per pixel of the camera's image.
    pub fn sample_frames(
        &mut self,
        mesh: &Mesh,
        mut frame: impl FnMut(usize) -> crate::Result<(Vec<Vec3>, Vec<bool>)>,
        mut progress: impl FnMut(usize),
    ) -> crate::Result<()> {
        let nf = self.n_frames();
        for f in 0..nf {
            let (img, ok) = frame(f)?;
            self.sample_one_frame(mesh, f, &img, &ok);
            progress(f);
        }
        Ok(())
    }

    /// Samples frame `f` into the traces.
    pub fn sample_one_frame(&mut self, mesh: &Mesh, f: usize, img: &[Vec3], ok: &[bool]) {
        let cam = self.camera;
        let pose = self.poses[f];
        let gbuf = rasterize(mesh, pose, &cam, 1);
        let (w, h) = (cam.width as i64, cam.height as i64);
        let nf = self.n_frames();
        let samples: Vec<Option<Vec3>> = (0..self.n_points())
            .into_par_iter()
            .map(|p| {
                let pw = self.position_world(p, f);
                let nw = self.normal_world(p, f);
                if nw.dot(cam.direction_to_camera(pw)) < self.min_cos_view {
                    return None;
                }
                let px = point_visible(&gbuf, &cam, pw, nw)?;
                // Bilinear sample between pixel centres; every tap must be a valid pixel
                // that shows the object (not background, not saturated).
                let x = px.x - 0.5;
                let y = px.y - 0.5;
                let (x0, y0) = (x.floor() as i64, y.floor() as i64);
                let (fx, fy) = (x - x0 as f32, y - y0 as f32);
                let mut acc = Vec3::ZERO;
                for (dx, dy, wt) in [
                    (0, 0, (1.0 - fx) * (1.0 - fy)),
                    (1, 0, fx * (1.0 - fy)),
                    (0, 1, (1.0 - fx) * fy),
                    (1, 1, fx * fy),
                ] {
                    let (xi, yi) = (x0 + dx, y0 + dy);
                    if xi < 0 || yi < 0 || xi >= w || yi >= h {
                        return None;
                    }
                    let k = (yi * w + xi) as usize;
                    if !ok[k] || gbuf.triangle[k] == u32::MAX {
                        return None;
                    }
                    acc += img[k] * wt;
                }
                Some(acc)
            })
            .collect();
        for (p, s) in samples.into_iter().enumerate() {
            let i = p * nf + f;
            if let Some(v) = s {
                self.radiance[i] = v;
                self.valid[i] = true;
            }
        }
    }

    /// Reads every frame of `capture` (decoded per its colour encoding and exposure) and
    /// samples the points' traces at the views with `n . v >= min_cos_view`.
    pub fn from_capture(
        capture: &Capture,
        mesh: &Mesh,
        points: SurfacePoints,
        min_cos_view: f32,
        mut progress: impl FnMut(usize),
    ) -> crate::Result<TraceSet> {
        let poses: Vec<Mat4> = capture.frames.iter().map(|f| f.object_to_world).collect();
        let mut set = TraceSet::new(points, capture.camera, poses).with_min_cos_view(min_cos_view);
        // Decode a few frames in parallel, sample them in order (deterministic).
        let nf = set.n_frames();
        let chunk = rayon::current_num_threads().max(1) * 2;
        let mut f0 = 0;
        while f0 < nf {
            let f1 = (f0 + chunk).min(nf);
            let decoded: Vec<crate::Result<crate::capture::FrameImage>> = (f0..f1)
                .into_par_iter()
                .map(|f| capture.load_frame(f))
                .collect();
            for (k, img) in decoded.into_iter().enumerate() {
                let img = img?;
                let rad: Vec<Vec3> = img.radiance.iter().map(|c| Vec3::from_array(*c)).collect();
                set.sample_one_frame(mesh, f0 + k, &rad, &img.valid);
                progress(f0 + k);
            }
            f0 = f1;
        }
        Ok(set)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One frame of a sphere under an orthographic camera, every pixel a valid white.
    fn sampled(min_cos_view: f32) -> TraceSet {
        let mesh = Mesh::uv_sphere(1.0, 24, 48);
        let camera =
            Camera::look_at_orthographic(Vec3::new(0.0, 0.0, 5.0), Vec3::ZERO, 96, 96, 2.3);
        let points = SurfacePoints::uv_atlas(&mesh, 32, 32).unwrap();
        let mut set =
            TraceSet::new(points, camera, vec![Mat4::IDENTITY]).with_min_cos_view(min_cos_view);
        let px = (camera.width * camera.height) as usize;
        set.sample_one_frame(&mesh, 0, &vec![Vec3::ONE; px], &vec![true; px]);
        set
    }

    #[test]
    fn views_more_oblique_than_the_cut_are_not_sampled() {
        let strict = sampled(MIN_COS_VIEW);
        let loose = sampled(0.05);
        let cos = |s: &TraceSet, p: usize| s.normal_world(p, 0).dot(s.view_world(p, 0));
        let (mut n_strict, mut n_loose, mut between) = (0, 0, 0);
        for p in 0..strict.n_points() {
            if strict.valid[p] {
                n_strict += 1;
                assert!(
                    cos(&strict, p) >= MIN_COS_VIEW - 1e-6,
                    "point {p}: {}",
                    cos(&strict, p)
                );
                assert!(
                    loose.valid[p],
                    "point {p} is sampled at the strict cut only"
                );
            }
            if loose.valid[p] {
                n_loose += 1;
                assert!(cos(&loose, p) >= 0.05 - 1e-6);
                if cos(&loose, p) < MIN_COS_VIEW {
                    between += 1;
                }
            }
        }
        // The band between the two cuts is exactly what the strict set lacks.
        assert!(n_strict > 100, "{n_strict} sampled");
        assert_eq!(n_loose - n_strict, between);
        assert!(between > 0);
        assert_eq!(strict.subset(&[0, 1]).min_cos_view, MIN_COS_VIEW);
        // A reconstruction whose key disagrees with how its traces were sampled is refused.
        let params = crate::recon::Params {
            min_cos_view: 0.05,
            ..Default::default()
        };
        let err = crate::recon::check_solvable(&strict, &params)
            .unwrap_err()
            .to_string();
        assert!(err.contains("min_cos_view is 0.05"), "{err}");
        assert!(crate::recon::check_solvable(&loose, &params)
            .unwrap_err()
            .to_string()
            .contains("frames"));
    }
}
