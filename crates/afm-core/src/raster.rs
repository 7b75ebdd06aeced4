//! A CPU rasteriser that is exact per sample: every sample of a regular grid over the image
//! shoots the camera's ray (`Camera::ray`) and intersects it with the triangles whose
//! projected bounding box contains it. Used for visibility of surface points and by the
//! image renderer, so its samples are the spec's pixel-centre rays when `s = 1`.

use glam::{Mat4, Vec2, Vec3};
use rayon::prelude::*;

use crate::camera::{Camera, Projection};
use crate::mesh::Mesh;

/// What each sample of the grid sees: the nearest triangle along its ray.
#[derive(Clone, Debug, PartialEq)]
pub struct GBuffer {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Samples per pixel along each axis (`s`); the grid is `(width*s) x (height*s)`.
    pub samples_per_axis: u32,
    /// Per sample, camera-space +Z depth of the hit in world units (`f32::INFINITY` where
    /// the ray misses), row-major over the sample grid.
    pub depth: Vec<f32>,
    /// Per sample, the index of the hit triangle in `mesh.indices` (`u32::MAX` where empty).
    pub triangle: Vec<u32>,
    /// Per sample, barycentrics `(b1, b2)` of the hit with respect to vertices 1 and 2 of
    /// the triangle (vertex 0 has `1 - b1 - b2`); zero where empty.
    pub barycentric: Vec<Vec2>,
}

impl GBuffer {
    /// Width of the sample grid (`width * s`).
    pub fn sample_width(&self) -> u32 {
        self.width * self.samples_per_axis
    }

    /// Height of the sample grid (`height * s`).
    pub fn sample_height(&self) -> u32 {
        self.height * self.samples_per_axis
    }

    /// Index of sample `(sx, sy)` in the per-sample arrays. Sample `(sx, sy)` sits at
    /// continuous pixel coordinates `((sx + 0.5) / s, (sy + 0.5) / s)`.
    pub fn sample_index(&self, sx: u32, sy: u32) -> usize {
        sy as usize * self.sample_width() as usize + sx as usize
    }

    /// Whether sample `(sx, sy)` hit the mesh.
    pub fn is_hit(&self, sx: u32, sy: u32) -> bool {
        self.triangle[self.sample_index(sx, sy)] != u32::MAX
    }
}

/// Rows of samples per parallel band; small enough to balance load over a few cores, large
/// enough that binning stays cheap.
const BAND: usize = 8;

/// Barycentric slack so that a sample exactly on an edge shared by two triangles is not
/// lost to rounding in both (a crack); overlaps of this size are harmless.
const EDGE_EPS: f32 = 1e-6;

/// Rasterises `mesh` placed by `object_to_world` as seen by `camera`, with `s x s` samples
/// per pixel (`s = samples_per_axis`, at least 1). Triangles are double-sided; each sample
/// keeps the hit of smallest camera depth.
pub fn rasterize(
    mesh: &Mesh,
    object_to_world: Mat4,
    camera: &Camera,
    samples_per_axis: u32,
) -> GBuffer {
    let s = samples_per_axis.max(1);
    let sw = (camera.width * s) as usize;
    let sh = (camera.height * s) as usize;
    let n = sw * sh;
    let mut gbuf = GBuffer {
        width: camera.width,
        height: camera.height,
        samples_per_axis: s,
        depth: vec![f32::INFINITY; n],
        triangle: vec![u32::MAX; n],
        barycentric: vec![Vec2::ZERO; n],
    };
    if n == 0 {
        return gbuf;
    }
    let world: Vec<Vec3> = mesh
        .positions
        .iter()
        .map(|&p| object_to_world.transform_point3(p))
        .collect();
    // Projected once per vertex (not per triangle corner).
    let proj: Vec<Option<Vec2>> = world
        .iter()
        .map(|&p| camera.project(p).map(|(px, _)| px))
        .collect();

    // Sample-grid bounding boxes [x0, x1] x [y0, y1] (inclusive) per triangle, and bins.
    let n_bands = sh.div_ceil(BAND);
    let mut bins: Vec<Vec<u32>> = vec![Vec::new(); n_bands];
    let mut boxes: Vec<[usize; 4]> = vec![[0; 4]; mesh.indices.len()];
    let sf = s as f32;
    for (t, tri) in mesh.indices.iter().enumerate() {
        let corners = tri.map(|i| proj[i as usize]);
        let bbox = match corners {
            [Some(a), Some(b), Some(c)] => {
                // Sample sx is at pixel x = (sx + 0.5) / s, i.e. sx = x * s - 0.5; one sample
                // of margin because the exact test decides anyway.
                let lo = a.min(b).min(c) * sf - Vec2::splat(0.5);
                let hi = a.max(b).max(c) * sf - Vec2::splat(0.5);
                if !lo.is_finite() || !hi.is_finite() {
                    continue;
                }
                let x0 = (lo.x.floor() - 1.0).max(0.0);
                let y0 = (lo.y.floor() - 1.0).max(0.0);
                let x1 = (hi.x.ceil() + 1.0).min(sw as f32 - 1.0);
                let y1 = (hi.y.ceil() + 1.0).min(sh as f32 - 1.0);
                if x0 > x1 || y0 > y1 {
                    continue; // entirely off screen
                }
                [x0 as usize, x1 as usize, y0 as usize, y1 as usize]
            }
            // A corner behind a pinhole camera has no projection and the triangle's image
            // is unbounded: test every sample.
            _ => [0, sw - 1, 0, sh - 1],
        };
        boxes[t] = bbox;
        for bin in &mut bins[bbox[2] / BAND..=bbox[3] / BAND] {
            bin.push(t as u32);
        }
    }

    let forward = camera.forward_world();
    gbuf.depth
        .par_chunks_mut(BAND * sw)
        .zip(gbuf.triangle.par_chunks_mut(BAND * sw))
        .zip(gbuf.barycentric.par_chunks_mut(BAND * sw))
        .enumerate()
        .for_each(|(band, ((depth, tri_out), bary_out))| {
            let y_base = band * BAND;
            let rows = depth.len() / sw;
            // Rays of the band, computed once and shared by all its triangles: origin,
            // direction and the cosine that turns ray distance into camera depth.
            let rays: Vec<(Vec3, Vec3, f32)> = (0..rows * sw)
                .map(|k| {
                    let sx = (k % sw) as f32;
                    let sy = (y_base + k / sw) as f32;
                    let (o, d) = camera.ray((sx + 0.5) / sf, (sy + 0.5) / sf);
                    (o, d, d.dot(forward))
                })
                .collect();
            for &t in &bins[band] {
                let [i0, i1, i2] = mesh.indices[t as usize].map(|i| i as usize);
                let v0 = world[i0];
                let e1 = world[i1] - v0;
                let e2 = world[i2] - v0;
                let [x0, x1, y0, y1] = boxes[t as usize];
                let ya = y0.max(y_base);
                let yb = y1.min(y_base + rows - 1);
                for y in ya..=yb {
                    let row = (y - y_base) * sw;
                    for x in x0..=x1 {
                        let k = row + x;
                        let (o, d, cos) = rays[k];
                        let Some((tt, b1, b2)) = intersect(o, d, v0, e1, e2) else {
                            continue;
                        };
                        let z = tt * cos;
                        if z < depth[k] {
                            depth[k] = z;
                            tri_out[k] = t;
                            bary_out[k] = Vec2::new(b1, b2);
                        }
                    }
                }
            }
        });
    gbuf
}

/// Moller-Trumbore, double-sided: `(distance along d, b1, b2)` of the hit of the ray
/// `o + t d` (t > 0) with the triangle `v0, v0 + e1, v0 + e2`.
#[inline]
fn intersect(o: Vec3, d: Vec3, v0: Vec3, e1: Vec3, e2: Vec3) -> Option<(f32, f32, f32)> {
    let p = d.cross(e2);
    let det = e1.dot(p);
    if det.abs() < 1e-30 {
        return None; // ray parallel to the plane, or a degenerate triangle
    }
    let inv = 1.0 / det;
    let tv = o - v0;
    let b1 = tv.dot(p) * inv;
    if !(-EDGE_EPS..=1.0 + EDGE_EPS).contains(&b1) {
        return None;
    }
    let q = tv.cross(e1);
    let b2 = d.dot(q) * inv;
    if b2 < -EDGE_EPS || b1 + b2 > 1.0 + EDGE_EPS {
        return None;
    }
    let t = e2.dot(q) * inv;
    (t > 0.0 && t.is_finite()).then_some((t, b1, b2))
}

/// World-space spacing of neighbouring samples at camera depth `depth`.
fn sample_footprint(camera: &Camera, depth: f32, s: u32) -> f32 {
    match camera.projection {
        Projection::Pinhole { fl_x, fl_y, .. } => {
            depth.abs() / (fl_x.abs().min(fl_y.abs()) * s as f32)
        }
        Projection::Orthographic { width_world } => width_world / (camera.width * s) as f32,
    }
}

/// Whether a surface point is seen by `camera` in `gbuf` (rasterised from the same camera
/// and pose); returns its continuous pixel coordinates if so. The point must face the
/// camera (`n . direction_to_camera > 0`), project inside the image, and not lie behind
/// the surface seen by the sample nearest to its projection.
///
/// Depth test: the nearest sample's ray passes at most `0.71` sample spacings (`f`, world
/// units at the point's depth) beside the point, so on the point's own surface its depth
/// differs by at most about `0.71 f tan(theta)`, theta the angle between normal and view.
/// The point passes if the sample's depth is at least
/// `z - f (1.5 tan(theta) + 1) - 1e-4 z`: the factor 1.5 absorbs shading normals that differ
/// from the facet normal, the `+ f` curvature and tessellation, the last term float
/// rounding; `tan(theta)` is capped at 50 (`n . v` about 0.02). A part in front of the point
/// by more than that (about one sample footprint at normal incidence) hides it. A sample
/// that hits nothing hides nothing.
///
/// Why not the minimum depth of a 3x3 neighbourhood near silhouettes: that would be more
/// conservative next to occluding edges (mixed pixels), but samples up to 2.1 spacings
/// away on the point's own surface differ by `2.1 f tan(theta)`, so the tolerance would have
/// to triple exactly where `tan(theta)` is large, and a thin part in front of a grazing
/// point would then no longer hide it. The nearest sample keeps the tolerance tight; callers
/// that must avoid mixed pixels should erode masks or weight by `n . v` instead.
pub fn point_visible(
    gbuf: &GBuffer,
    camera: &Camera,
    p_world: Vec3,
    n_world: Vec3,
) -> Option<Vec2> {
    let n = n_world.try_normalize()?;
    let v = camera.direction_to_camera(p_world);
    let cos = n.dot(v);
    if cos.is_nan() || cos <= 0.0 {
        return None;
    }
    let (px, z) = camera.project(p_world)?;
    let (w, h) = (gbuf.width as f32, gbuf.height as f32);
    if !(px.x >= 0.0 && px.x < w && px.y >= 0.0 && px.y < h) {
        return None;
    }
    let s = gbuf.samples_per_axis;
    // Sample sx covers pixel x in [sx / s, (sx + 1) / s), so the nearest centre is floor(x s).
    let sx = ((px.x * s as f32) as u32).min(gbuf.sample_width() - 1);
    let sy = ((px.y * s as f32) as u32).min(gbuf.sample_height() - 1);
    let seen = gbuf.depth[gbuf.sample_index(sx, sy)];
    let tan = (1.0 - cos * cos).max(0.0).sqrt() / cos.max(1e-6);
    let tan = tan.min(50.0);
    let f = sample_footprint(camera, z, s);
    let tol = f * (1.5 * tan + 1.0) + 1e-4 * z.abs();
    (seen >= z - tol).then_some(px)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::points::SurfacePoints;

    /// Distance along the unit ray `o + t d` to the unit sphere at the origin, if it hits.
    fn ray_unit_sphere(o: Vec3, d: Vec3) -> Option<f32> {
        let b = o.dot(d);
        let disc = b * b - (o.length_squared() - 1.0);
        (disc >= 0.0).then(|| -b - disc.sqrt())
    }

    #[test]
    fn pinhole_sphere_coverage_and_depth_are_analytic() {
        let mesh = Mesh::uv_sphere(1.0, 96, 192);
        let dist = 3.0f32;
        let (w, h) = (384, 320);
        let cam = Camera::look_at_pinhole(Vec3::new(0.0, 0.0, dist), Vec3::ZERO, w, h, 0.8);
        let Projection::Pinhole { fl_x, .. } = cam.projection else {
            unreachable!()
        };
        for s in [1, 2] {
            let g = rasterize(&mesh, Mat4::IDENTITY, &cam, s);
            assert_eq!(g.depth.len(), (w * h * s * s) as usize);
            // The silhouette is the circle of radius fl tan(asin(1 / dist)) around the centre.
            let rho = fl_x / (dist * dist - 1.0).sqrt();
            let expect = std::f32::consts::PI * rho * rho / (w * h) as f32;
            let hits = g.triangle.iter().filter(|&&t| t != u32::MAX).count();
            let got = hits as f32 / g.triangle.len() as f32;
            assert!(
                (got / expect - 1.0).abs() < 0.02,
                "s={s}: coverage {got} vs {expect}"
            );
            let forward = cam.forward_world();
            let mut checked = 0;
            for sy in 0..g.sample_height() {
                for sx in 0..g.sample_width() {
                    let k = g.sample_index(sx, sy);
                    let px = Vec2::new((sx as f32 + 0.5) / s as f32, (sy as f32 + 0.5) / s as f32);
                    let (o, d) = cam.ray(px.x, px.y);
                    let Some(t) = ray_unit_sphere(o, d) else {
                        assert_eq!(g.triangle[k], u32::MAX);
                        continue;
                    };
                    let hit = o + d * t;
                    // Away from the limb the inscribed tessellation is within 3e-4 of the
                    // sphere along the normal, so within 1e-3 along rays at cos > 0.5.
                    if hit.dot(-d) < 0.5 {
                        continue;
                    }
                    assert_ne!(g.triangle[k], u32::MAX, "sample {sx},{sy} should hit");
                    let z = t * d.dot(forward);
                    assert!((g.depth[k] - z).abs() < 1e-3, "depth {} vs {z}", g.depth[k]);
                    // The barycentrics reproduce a point on the sample's ray at that depth.
                    let tri =
                        mesh.indices[g.triangle[k] as usize].map(|i| mesh.positions[i as usize]);
                    let b = g.barycentric[k];
                    let p = tri[0] * (1.0 - b.x - b.y) + tri[1] * b.x + tri[2] * b.y;
                    let (pp, pz) = cam.project(p).unwrap();
                    assert!((pp - px).length() < 1e-2 && (pz - g.depth[k]).abs() < 1e-4);
                    checked += 1;
                }
            }
            assert!(checked > 1000);
        }
    }

    #[test]
    fn orthographic_sphere_coverage_is_analytic() {
        let mesh = Mesh::uv_sphere(0.8, 64, 128);
        let cam = Camera::look_at_orthographic(Vec3::new(2.0, 1.0, 4.0), Vec3::ZERO, 200, 150, 2.4);
        let g = rasterize(
            &mesh,
            Mat4::from_translation(Vec3::new(0.1, -0.1, 0.0)),
            &cam,
            1,
        );
        let hits = g.triangle.iter().filter(|&&t| t != u32::MAX).count() as f32;
        let expect =
            std::f32::consts::PI * 0.8 * 0.8 / (2.4 * 2.4 * 150.0 / 200.0) * (200.0 * 150.0);
        assert!((hits / expect - 1.0).abs() < 0.02, "{hits} vs {expect}");
    }

    #[test]
    fn triangle_behind_a_pinhole_camera_still_rasterises() {
        // A huge floor quad reaching behind the camera: the corners behind it have no
        // projection, and the whole lower half of the image must still see the floor.
        let s = 50.0;
        let mesh = Mesh::from_parts(
            vec![
                Vec3::new(-s, -1.0, -s),
                Vec3::new(s, -1.0, -s),
                Vec3::new(s, -1.0, s),
                Vec3::new(-s, -1.0, s),
            ],
            None,
            None,
            vec![[0, 2, 1], [0, 3, 2]],
        )
        .unwrap();
        let cam = Camera::look_at_pinhole(Vec3::ZERO, Vec3::new(0.0, 0.0, -1.0), 64, 48, 1.0);
        let g = rasterize(&mesh, Mat4::IDENTITY, &cam, 1);
        for sx in 0..64 {
            assert!(g.is_hit(sx, 47) && g.is_hit(sx, 30));
            assert!(!g.is_hit(sx, 0) && !g.is_hit(sx, 20));
        }
        // Depth on the floor: camera depth z of the point where the ray meets y = -1.
        let (o, d) = cam.ray(32.5, 47.5);
        let t = (-1.0 - o.y) / d.y;
        assert!((g.depth[g.sample_index(32, 47)] - t * d.dot(cam.forward_world())).abs() < 1e-4);
    }

    #[test]
    fn rasterize_is_fast_enough() {
        let mesh = Mesh::uv_sphere(1.0, 48, 64); // about 6k triangles
        let cam = Camera::look_at_pinhole(Vec3::new(0.0, 0.5, 2.6), Vec3::ZERO, 512, 512, 0.9);
        let t0 = std::time::Instant::now();
        let g = rasterize(&mesh, Mat4::IDENTITY, &cam, 1);
        let dt = t0.elapsed().as_secs_f32();
        println!(
            "rasterize 512x512, {} triangles: {dt:.3} s",
            mesh.indices.len()
        );
        assert!(g.triangle.iter().any(|&t| t != u32::MAX));
        // Generous bound: the machine running tests may be shared.
        assert!(dt < 2.0, "{dt} s");
    }

    #[test]
    fn sphere_visibility_follows_the_facing_angle() {
        let mesh = Mesh::uv_sphere(1.0, 64, 128);
        let pts = SurfacePoints::uv_atlas(&mesh, 128, 64).unwrap();
        let xf = Mat4::from_translation(Vec3::new(0.1, 0.0, -0.2)) * Mat4::from_rotation_y(0.7);
        for cam in [
            Camera::look_at_pinhole(Vec3::new(0.4, 0.6, 3.0), Vec3::ZERO, 320, 240, 0.9),
            Camera::look_at_orthographic(Vec3::new(-1.0, 0.5, 4.0), Vec3::ZERO, 256, 256, 2.6),
        ] {
            let g = rasterize(&mesh, xf, &cam, 1);
            let (mut seen, mut hidden) = (0, 0);
            for (p, n) in pts.position_object.iter().zip(&pts.normal_object) {
                let pw = xf.transform_point3(*p);
                let nw = xf.transform_vector3(*n);
                let c = nw.dot(cam.direction_to_camera(pw));
                let vis = point_visible(&g, &cam, pw, nw);
                if c > 0.05 {
                    let px = vis.unwrap_or_else(|| panic!("n.v = {c} must be visible: {pw:?}"));
                    assert!((px - cam.project(pw).unwrap().0).length() < 1e-4);
                    seen += 1;
                } else if c < 0.0 {
                    assert!(vis.is_none(), "n.v = {c} must be hidden");
                    // The far side, even if its normal were turned to the camera, is behind
                    // the near side (by the chord 2 |n.v| along the ray).
                    if c < -0.3 {
                        assert!(
                            point_visible(&g, &cam, pw, -nw).is_none(),
                            "far side visible"
                        );
                        hidden += 1;
                    }
                }
            }
            assert!(seen > 1000 && hidden > 1000, "{seen} {hidden}");
        }
    }

    /// An axis-aligned square of half-size `r` centred at `c` in a plane z = const, facing +Z.
    fn square(c: Vec3, r: f32) -> (Vec<Vec3>, Vec<[u32; 3]>) {
        let p = vec![
            c + Vec3::new(-r, -r, 0.0),
            c + Vec3::new(r, -r, 0.0),
            c + Vec3::new(r, r, 0.0),
            c + Vec3::new(-r, r, 0.0),
        ];
        (p, vec![[0, 1, 2], [0, 2, 3]])
    }

    #[test]
    fn a_quad_behind_a_bigger_quad_is_hidden() {
        let parts = [
            square(Vec3::ZERO, 1.0),                 // occluder
            square(Vec3::new(0.0, 0.0, -0.05), 0.3), // just behind it: hidden
            square(Vec3::new(1.6, 0.0, -0.05), 0.3), // beside it: visible
        ];
        let mut positions = Vec::new();
        let mut indices = Vec::new();
        for (p, t) in parts {
            let base = positions.len() as u32;
            positions.extend(p);
            indices.extend(t.into_iter().map(|t| t.map(|i| i + base)));
        }
        let mesh = Mesh::from_parts(positions, None, None, indices).unwrap();
        let cam = Camera::look_at_pinhole(
            Vec3::new(0.3, 0.2, 4.0),
            Vec3::new(0.5, 0.0, 0.0),
            256,
            192,
            1.0,
        );
        for s in [1, 3] {
            let g = rasterize(&mesh, Mat4::IDENTITY, &cam, s);
            for k in 0..=10 {
                for l in 0..=10 {
                    let o = Vec3::new(-0.25 + 0.05 * k as f32, -0.25 + 0.05 * l as f32, 0.0);
                    let n = Vec3::Z;
                    assert!(
                        point_visible(&g, &cam, o, n).is_some(),
                        "occluder point {o:?}"
                    );
                    let behind = o + Vec3::new(0.0, 0.0, -0.05);
                    assert!(
                        point_visible(&g, &cam, behind, n).is_none(),
                        "hidden point {behind:?}"
                    );
                    let beside = behind + Vec3::new(1.6, 0.0, 0.0);
                    assert!(
                        point_visible(&g, &cam, beside, n).is_some(),
                        "side point {beside:?}"
                    );
                    // Outside the image or facing away: never visible.
                    assert!(point_visible(&g, &cam, o, -n).is_none());
                }
            }
            assert!(point_visible(&g, &cam, Vec3::new(40.0, 0.0, 0.0), Vec3::Z).is_none());
        }
    }
}
