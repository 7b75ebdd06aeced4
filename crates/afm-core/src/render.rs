//! The image renderer used by `afm synth` and `afm relight`: the object seen by the camera
//! at a pose, with a per-point svBRDF, under a distant environment.
//!
//! Shading happens in texture space: every surface point (atlas texel or vertex) that faces
//! the camera gets its outgoing radiance from the trace integral of eq. 6, and each of the
//! image's `s x s` samples per pixel interpolates the shaded points at its surface
//! position (bilinear in the atlas, barycentric over vertices). Pixels average their
//! samples; samples that miss the object are black. Like the paper (§3) the renderer
//! ignores interreflections and the object's shadowing of its own environment, so synthetic
//! captures obey exactly the model the reconstruction inverts; only the camera's view is
//! occluded (the rasteriser's depth test).

use crate::brdf::Microfacet;
use crate::camera::Camera;
use crate::integral::{Lighting, TraceBackend, TraceQuery};
use crate::mesh::Mesh;
use crate::points::{PointLayout, SurfacePoints};
use crate::raster::{rasterize, GBuffer};
use glam::{Mat3, Mat4, Vec2, Vec3};
use rayon::prelude::*;

/// A surface to shade: its points, the material of each point, and optionally the normals
/// to shade with (object space), which may differ from the mesh's (the perturbations of
/// the paper's §6.3).
pub struct ShadedSurface<'a> {
    pub mesh: &'a Mesh,
    pub points: &'a SurfacePoints,
    pub materials: &'a [Microfacet],
    /// Index into `materials` for each point; `u32::MAX` marks a point without material
    /// (rendered black).
    pub material_of_point: &'a [u32],
    pub shading_normal_object: Option<&'a [Vec3]>,
}

/// A rendered frame.
#[derive(Clone, Debug)]
pub struct RenderedImage {
    pub width: u32,
    pub height: u32,
    /// Linear radiance per pixel, row-major.
    pub radiance: Vec<Vec3>,
    /// Whether the pixel-centre ray hits the mesh.
    pub mask: Vec<bool>,
}

/// Rotation part of a rigid transform (normals transform with it).
pub fn rotation_of(m: Mat4) -> Mat3 {
    Mat3::from_mat4(m)
}

/// Outgoing radiance of every point towards the camera at pose `object_to_world`
/// (zero for points facing away or without material).
pub fn shade_points(
    surface: &ShadedSurface,
    env: &Lighting,
    backend: &dyn TraceBackend,
    camera: &Camera,
    object_to_world: Mat4,
) -> crate::Result<Vec<Vec3>> {
    let rot = rotation_of(object_to_world);
    let normals = surface
        .shading_normal_object
        .unwrap_or(&surface.points.normal_object);
    let mut queries = Vec::with_capacity(surface.points.len());
    let mut slot = vec![u32::MAX; surface.points.len()];
    for p in 0..surface.points.len() {
        let m = surface.material_of_point[p];
        if m == u32::MAX {
            continue;
        }
        let pw = object_to_world.transform_point3(surface.points.position_object[p]);
        let nw = (rot * normals[p]).normalize();
        let vw = camera.direction_to_camera(pw);
        if nw.dot(vw) <= 0.0 {
            continue;
        }
        slot[p] = queries.len() as u32;
        queries.push(TraceQuery {
            normal_world: nw,
            view_world: vw,
            material: m,
        });
    }
    let radiance = backend.radiance(env, surface.materials, &queries)?;
    Ok(slot
        .iter()
        .map(|&s| {
            if s == u32::MAX {
                Vec3::ZERO
            } else {
                radiance[s as usize]
            }
        })
        .collect())
}

/// Interpolates per-point values at a surface position given by a triangle and its
/// barycentrics.
pub struct PointInterpolator<'a> {
    mesh: &'a Mesh,
    layout: PointLayout,
    /// For atlases: point index of each texel (`u32::MAX` where no point).
    texel_to_point: Vec<u32>,
}

impl<'a> PointInterpolator<'a> {
    /// Prepares interpolation over `points` of `mesh`.
    pub fn new(mesh: &'a Mesh, points: &SurfacePoints) -> Self {
        let (w, h) = points.layout.map_size();
        let mut texel_to_point = vec![u32::MAX; (w * h) as usize];
        for (p, &t) in points.map_index.iter().enumerate() {
            texel_to_point[t as usize] = p as u32;
        }
        PointInterpolator {
            mesh,
            layout: points.layout,
            texel_to_point,
        }
    }

    /// `(point, weight)` pairs (weights sum to 1) at the surface position; empty if no
    /// point is near.
    pub fn weights(&self, triangle: u32, bary: Vec2, out: &mut Vec<(u32, f32)>) {
        out.clear();
        let tri = self.mesh.indices[triangle as usize];
        let b0 = 1.0 - bary.x - bary.y;
        match self.layout {
            PointLayout::Vertices { .. } => {
                for (v, b) in tri.iter().zip([b0, bary.x, bary.y]) {
                    if b > 0.0 {
                        out.push((*v, b));
                    }
                }
            }
            PointLayout::Uv { width, height } => {
                let Some(uvs) = &self.mesh.uvs else { return };
                let uv = uvs[tri[0] as usize] * b0
                    + uvs[tri[1] as usize] * bary.x
                    + uvs[tri[2] as usize] * bary.y;
                let x = uv.x * width as f32 - 0.5;
                let y = (1.0 - uv.y) * height as f32 - 0.5;
                let (x0, y0) = (x.floor(), y.floor());
                let (fx, fy) = (x - x0, y - y0);
                let mut wsum = 0.0;
                for (dx, dy, w) in [
                    (0, 0, (1.0 - fx) * (1.0 - fy)),
                    (1, 0, fx * (1.0 - fy)),
                    (0, 1, (1.0 - fx) * fy),
                    (1, 1, fx * fy),
                ] {
                    let i = (x0 as i64 + dx).clamp(0, width as i64 - 1) as u32;
                    let j = (y0 as i64 + dy).clamp(0, height as i64 - 1) as u32;
                    let p = self.texel_to_point[(j * width + i) as usize];
                    if p != u32::MAX && w > 0.0 {
                        out.push((p, w));
                        wsum += w;
                    }
                }
                if wsum > 0.0 {
                    for e in out.iter_mut() {
                        e.1 /= wsum;
                    }
                }
            }
        }
    }
}

/// Renders the object: rasterise with `samples_per_axis^2` samples per pixel, interpolate
/// the shaded points at each sample, average per pixel. `samples_per_axis` must be odd so
/// that one sample sits at the pixel centre, which defines the mask.
pub fn render_image(
    mesh: &Mesh,
    points: &SurfacePoints,
    point_radiance: &[Vec3],
    camera: &Camera,
    object_to_world: Mat4,
    samples_per_axis: u32,
) -> crate::Result<RenderedImage> {
    if samples_per_axis == 0 || samples_per_axis.is_multiple_of(2) {
        return Err(crate::Error::invalid(format!(
            "samples per pixel axis must be odd (one sample at the pixel centre), got {samples_per_axis}"
        )));
    }
    let s = samples_per_axis;
    let gbuf: GBuffer = rasterize(mesh, object_to_world, camera, s);
    let interp = PointInterpolator::new(mesh, points);
    let (w, h) = (camera.width, camera.height);
    let rows: Vec<(Vec<Vec3>, Vec<bool>)> = (0..h)
        .into_par_iter()
        .map(|y| {
            let mut wts = Vec::with_capacity(4);
            let mut row = Vec::with_capacity(w as usize);
            let mut mrow = Vec::with_capacity(w as usize);
            for x in 0..w {
                let mut acc = Vec3::ZERO;
                for sy in 0..s {
                    for sx in 0..s {
                        let k = gbuf.sample_index(x * s + sx, y * s + sy);
                        let tri = gbuf.triangle[k];
                        if tri == u32::MAX {
                            continue;
                        }
                        interp.weights(tri, gbuf.barycentric[k], &mut wts);
                        for &(p, wt) in &wts {
                            acc += point_radiance[p as usize] * wt;
                        }
                    }
                }
                row.push(acc / (s * s) as f32);
                let c = gbuf.sample_index(x * s + s / 2, y * s + s / 2);
                mrow.push(gbuf.triangle[c] != u32::MAX);
            }
            (row, mrow)
        })
        .collect();
    let mut radiance = Vec::with_capacity((w * h) as usize);
    let mut mask = Vec::with_capacity((w * h) as usize);
    for (r, m) in rows {
        radiance.extend(r);
        mask.extend(m);
    }
    Ok(RenderedImage {
        width: w,
        height: h,
        radiance,
        mask,
    })
}
