//! The image renderer used by `afm synth` and `afm relight`: the object seen by the camera
//! at a pose, with a per-point svBRDF, under a distant environment.
//!
//! Two ways to shade, both with `s x s` samples per pixel that are averaged (samples that
//! miss the object are black):
//!
//! - [`render_shaded`] (`afm synth --shading samples`) shades every sample: the
//!   svBRDF and the shading normal are interpolated from the camera-facing surface points at the
//!   sample's surface position (bilinear in the atlas, barycentric over vertices; a blend
//!   of BRDFs is evaluated as the blend of their radiances), and the trace integral of
//!   eq. 6 is evaluated there. The surface is continuous, as a real object is, and a
//!   point's trace read at its own centre sees its own material and normal.
//! - [`shade_points`] + [`render_image`] (the default of `afm synth`, and `afm relight`)
//!   shade each point once and interpolate the radiance of the points that face the
//!   camera. Neighbouring points' highlights then bleed into each other's traces (on a
//!   24x24-point sphere neighbours' normals are 7.5 degrees apart, wider than a sharp
//!   lobe): at the truth, the forward-model residual of the demo's capture (96 px, one
//!   sample per pixel) is 6.9% this way and 4.4% with every sample shaded. Shading every
//!   sample costs one trace integral per sample and neighbouring material, about 40 times
//!   more there.
//!
//! Like the paper (§3) the renderer ignores interreflections and the object's shadowing of
//! its own environment, so synthetic captures obey exactly the model the reconstruction
//! inverts; only the camera's view is occluded (the rasteriser's depth test).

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

/// Whether each point faces the camera at the pose. Points facing away have no radiance
/// towards it: a sample on the visible surface next to the silhouette interpolates only the
/// points that face the camera (weights renormalised), or its hidden neighbours would darken
/// it.
pub(crate) fn facing_points(
    points: &SurfacePoints,
    camera: &Camera,
    object_to_world: Mat4,
) -> Vec<bool> {
    let rot = rotation_of(object_to_world);
    (0..points.len())
        .map(|p| {
            let pw = object_to_world.transform_point3(points.position_object[p]);
            (rot * points.normal_object[p]).dot(camera.direction_to_camera(pw)) > 0.0
        })
        .collect()
}

fn check_samples_per_axis(samples_per_axis: u32) -> crate::Result<()> {
    if samples_per_axis == 0 || samples_per_axis.is_multiple_of(2) {
        return Err(crate::Error::invalid(format!(
            "samples per pixel axis must be odd (one sample at the pixel centre), got {samples_per_axis}"
        )));
    }
    Ok(())
}

/// How [`crate::synth::SynthScene`] shades its frames (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Shading {
    /// Each surface point once, the radiance interpolated ([`render_image`]).
    Points,
    /// Every sample, the materials interpolated ([`render_shaded`]).
    Samples,
}

impl Shading {
    /// `"points"` or `"samples"`.
    pub fn name(self) -> &'static str {
        match self {
            Shading::Points => "points",
            Shading::Samples => "samples",
        }
    }
}

/// Renders the object shading every sample (see the module docs): rasterise with
/// `samples_per_axis^2` (odd) samples per pixel, interpolate the points' materials and
/// shading normals at each sample's surface position, evaluate eq. 6 there with
/// `backend`, average per pixel.
pub fn render_shaded(
    surface: &ShadedSurface,
    env: &Lighting,
    backend: &dyn TraceBackend,
    camera: &Camera,
    object_to_world: Mat4,
    samples_per_axis: u32,
) -> crate::Result<RenderedImage> {
    check_samples_per_axis(samples_per_axis)?;
    let s = samples_per_axis;
    let mesh = surface.mesh;
    let gbuf: GBuffer = rasterize(mesh, object_to_world, camera, s);
    let interp = PointInterpolator::new(mesh, surface.points);
    let facing = facing_points(surface.points, camera, object_to_world);
    let normals = surface
        .shading_normal_object
        .unwrap_or(&surface.points.normal_object);
    let rot = rotation_of(object_to_world);
    let (w, h) = (camera.width, camera.height);
    // Per image row: the queries of its samples (one per distinct material at a sample)
    // and, per query, the pixel and the weight it adds with.
    type Row = (Vec<TraceQuery>, Vec<(u32, f32)>);
    let rows: Vec<Row> = (0..h)
        .into_par_iter()
        .map(|y| {
            let mut wts = Vec::with_capacity(4);
            let mut by_material: Vec<(u32, f32)> = Vec::with_capacity(4);
            let mut queries = Vec::new();
            let mut targets = Vec::new();
            for x in 0..w {
                for sy in 0..s {
                    for sx in 0..s {
                        let k = gbuf.sample_index(x * s + sx, y * s + sy);
                        let tri = gbuf.triangle[k];
                        if tri == u32::MAX {
                            continue;
                        }
                        let bary = gbuf.barycentric[k];
                        interp.weights(tri, bary, &mut wts);
                        wts.retain(|(p, _)| facing[*p as usize]);
                        let wsum: f32 = wts.iter().map(|e| e.1).sum();
                        if wsum <= 0.0 {
                            continue;
                        }
                        let mut n = Vec3::ZERO;
                        by_material.clear();
                        for &(p, wt) in &wts {
                            let wt = wt / wsum;
                            n += normals[p as usize] * wt;
                            let m = surface.material_of_point[p as usize];
                            if m == u32::MAX {
                                continue;
                            }
                            match by_material.iter_mut().find(|e| e.0 == m) {
                                Some(e) => e.1 += wt,
                                None => by_material.push((m, wt)),
                            }
                        }
                        let idx = mesh.indices[tri as usize];
                        let pos = mesh.positions[idx[0] as usize] * (1.0 - bary.x - bary.y)
                            + mesh.positions[idx[1] as usize] * bary.x
                            + mesh.positions[idx[2] as usize] * bary.y;
                        let nw = (rot * n).normalize_or_zero();
                        let vw = camera.direction_to_camera(object_to_world.transform_point3(pos));
                        if nw.dot(vw) <= 0.0 {
                            continue;
                        }
                        for &(m, wt) in &by_material {
                            queries.push(TraceQuery {
                                normal_world: nw,
                                view_world: vw,
                                material: m,
                            });
                            targets.push((x, wt));
                        }
                    }
                }
            }
            (queries, targets)
        })
        .collect();
    let mut queries = Vec::new();
    let mut targets = Vec::new();
    for (y, (q, t)) in rows.into_iter().enumerate() {
        queries.extend(q);
        targets.extend(t.into_iter().map(|(x, wt)| (y as u32 * w + x, wt)));
    }
    let shaded = backend.radiance(env, surface.materials, &queries)?;
    let mut radiance = vec![Vec3::ZERO; (w * h) as usize];
    let norm = 1.0 / (s * s) as f32;
    for (l, (pix, wt)) in shaded.iter().zip(&targets) {
        radiance[*pix as usize] += *l * (wt * norm);
    }
    let mask = (0..h)
        .flat_map(|y| (0..w).map(move |x| (x, y)))
        .map(|(x, y)| gbuf.triangle[gbuf.sample_index(x * s + s / 2, y * s + s / 2)] != u32::MAX)
        .collect();
    Ok(RenderedImage {
        width: w,
        height: h,
        radiance,
        mask,
    })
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
    check_samples_per_axis(samples_per_axis)?;
    let s = samples_per_axis;
    let gbuf: GBuffer = rasterize(mesh, object_to_world, camera, s);
    let interp = PointInterpolator::new(mesh, points);
    let (w, h) = (camera.width, camera.height);
    let facing = facing_points(points, camera, object_to_world);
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
                        let (mut sum, mut wsum) = (Vec3::ZERO, 0.0f32);
                        for &(p, wt) in &wts {
                            if facing[p as usize] {
                                sum += point_radiance[p as usize] * wt;
                                wsum += wt;
                            }
                        }
                        if wsum > 0.0 {
                            acc += sum / wsum;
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cubemap::CubeMap;
    use crate::integral::Prefiltered;
    use crate::ndf::TabulatedNdf;

    #[test]
    fn both_shadings_give_a_lambertian_sphere_under_constant_light_its_analytic_radiance() {
        // Lambertian rho_d under a constant environment L: the irradiance is pi L at every
        // normal, so every pixel fully on the object has radiance rho_d L.
        let mesh = Mesh::uv_sphere(1.0, 24, 48);
        let points = SurfacePoints::uv_atlas(&mesh, 16, 16).unwrap();
        let materials = [Microfacet::new(
            Vec3::new(0.5, 0.25, 0.1),
            Vec3::ZERO,
            TabulatedNdf::ggx(0.2),
        )];
        let material_of_point = vec![0u32; points.len()];
        let surface = ShadedSurface {
            mesh: &mesh,
            points: &points,
            materials: &materials,
            material_of_point: &material_of_point,
            shading_normal_object: None,
        };
        let env = Lighting::new(CubeMap::constant(16, Vec3::splat(2.0)));
        let camera = Camera::look_at_pinhole(Vec3::new(0.0, 0.0, 3.6), Vec3::ZERO, 48, 48, 0.75);
        let pose = Mat4::from_rotation_y(0.4);
        let shaded = render_shaded(&surface, &env, &Prefiltered, &camera, pose, 3).unwrap();
        let rad = shade_points(&surface, &env, &Prefiltered, &camera, pose).unwrap();
        let interpolated = render_image(&mesh, &points, &rad, &camera, pose, 3).unwrap();
        let want = Vec3::new(1.0, 0.5, 0.2);
        let gbuf = rasterize(&mesh, pose, &camera, 3);
        let mut interior = 0;
        for y in 0..48u32 {
            for x in 0..48u32 {
                let full = (0..3).all(|sy| {
                    (0..3).all(|sx| {
                        gbuf.triangle[gbuf.sample_index(3 * x + sx, 3 * y + sy)] != u32::MAX
                    })
                });
                let i = (y * 48 + x) as usize;
                if !full {
                    continue;
                }
                interior += 1;
                // Up to the silhouette: interpolation skips the points that face away
                // (they would darken the pixels next to it by up to 25% here).
                for (name, img) in [("shaded", &shaded), ("interpolated", &interpolated)] {
                    let got = img.radiance[i];
                    assert!(
                        (got - want).abs().max_element() < 0.01,
                        "{name}: pixel ({x}, {y}) is {got}, want {want}"
                    );
                }
            }
        }
        assert!(interior > 300, "only {interior} interior pixels");
        assert_eq!(shaded.mask, interpolated.mask);
    }

    #[test]
    fn both_shadings_follow_the_normal_under_a_linear_environment() {
        // Under L(w) = a + b w_y a Lambertian point of normal n has radiance
        // rho_d (a + 2/3 b n_y) (Funk-Hecke), so every pixel's value tells whether the
        // renderer shaded it with the right (posed) normal. The expected value averages the
        // analytic radiance over the pixel's samples at the mesh's own normals; the points
        // interpolate normals of a 16x16 atlas, a few degrees off, hence the 2% tolerance.
        let (a, b) = (1.0f32, 0.8f32);
        let mesh = Mesh::uv_sphere(1.0, 24, 48);
        let points = SurfacePoints::uv_atlas(&mesh, 16, 16).unwrap();
        let rho_d = 0.5f32;
        let materials = [Microfacet::new(
            Vec3::splat(rho_d),
            Vec3::ZERO,
            TabulatedNdf::ggx(0.2),
        )];
        let material_of_point = vec![0u32; points.len()];
        let surface = ShadedSurface {
            mesh: &mesh,
            points: &points,
            materials: &materials,
            material_of_point: &material_of_point,
            shading_normal_object: None,
        };
        let env = Lighting::new(CubeMap::from_fn(32, |d| Vec3::splat(a + b * d.y)));
        let camera = Camera::look_at_pinhole(Vec3::new(0.0, 0.0, 3.6), Vec3::ZERO, 48, 48, 0.75);
        // A turn about X moves normals in y: an unposed normal would be caught.
        let pose = Mat4::from_rotation_x(0.6);
        let shaded = render_shaded(&surface, &env, &Prefiltered, &camera, pose, 3).unwrap();
        let rad = shade_points(&surface, &env, &Prefiltered, &camera, pose).unwrap();
        let interpolated = render_image(&mesh, &points, &rad, &camera, pose, 3).unwrap();
        let gbuf = rasterize(&mesh, pose, &camera, 3);
        let rot = rotation_of(pose);
        let mut checked = 0;
        for y in 0..48u32 {
            for x in 0..48u32 {
                let mut want = 0.0f32;
                let mut full = true;
                for sy in 0..3 {
                    for sx in 0..3 {
                        let k = gbuf.sample_index(3 * x + sx, 3 * y + sy);
                        let tri = gbuf.triangle[k];
                        if tri == u32::MAX {
                            full = false;
                            continue;
                        }
                        let idx = mesh.indices[tri as usize].map(|i| i as usize);
                        let bc = gbuf.barycentric[k];
                        let n = (mesh.normals[idx[0]] * (1.0 - bc.x - bc.y)
                            + mesh.normals[idx[1]] * bc.x
                            + mesh.normals[idx[2]] * bc.y)
                            .normalize();
                        want += rho_d * (a + 2.0 / 3.0 * b * (rot * n).y) / 9.0;
                    }
                }
                if !full {
                    continue;
                }
                checked += 1;
                let i = (y * 48 + x) as usize;
                for (name, img) in [("shaded", &shaded), ("interpolated", &interpolated)] {
                    let got = img.radiance[i].x;
                    assert!(
                        (got - want).abs() < 0.02 * want,
                        "{name}: pixel ({x}, {y}) is {got}, want {want}"
                    );
                }
            }
        }
        assert!(checked > 300, "only {checked} interior pixels");
    }
}
