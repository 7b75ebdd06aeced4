//! Surface points: the texels of a UV atlas or the vertices of a mesh.

/// How the surface points of a reconstruction are laid out (the spec's `points`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PointLayout {
    /// Texel `(i, j)` of a `width x height` atlas is the point at UV
    /// `((i + 0.5) / width, 1 - (j + 0.5) / height)`.
    Uv { width: u32, height: u32 },
    /// One point per mesh vertex.
    Vertices { count: u32 },
}

impl PointLayout {
    /// Width and height of the maps that store per-point values (`count x 1` for vertices).
    pub fn map_size(&self) -> (u32, u32) {
        match *self {
            PointLayout::Uv { width, height } => (width, height),
            PointLayout::Vertices { count } => (count, 1),
        }
    }
}

use glam::{Vec2, Vec3};
use rayon::prelude::*;

use crate::mesh::Mesh;
use crate::{Error, Result};

/// The surface points of a reconstruction with their object-space geometry.
#[derive(Clone, Debug, PartialEq)]
pub struct SurfacePoints {
    /// The layout the points belong to.
    pub layout: PointLayout,
    /// Point positions, object space.
    pub position_object: Vec<Vec3>,
    /// Unit (interpolated, renormalised) normals, object space.
    pub normal_object: Vec<Vec3>,
    /// UV of each point: the texel centre `((i + 0.5) / width, 1 - (j + 0.5) / height)` for
    /// an atlas; the vertex UV (or zero where the mesh has none) for vertices.
    pub uv: Vec<Vec2>,
    /// Index into the layout's map: `j * width + i` for `Uv`, the vertex index for `Vertices`.
    /// Increasing, so points are in map order.
    pub map_index: Vec<u32>,
}

/// Per texel: the triangle that claims it, its barycentrics, and (for the seam pass) the
/// distance in texels from the texel centre to the triangle.
#[derive(Clone, Copy)]
struct Claim {
    triangle: u32,
    bary: Vec3,
    dist: f32,
}

impl SurfacePoints {
    /// The texels of a `width x height` UV atlas that lie on the mesh. Texel `(i, j)` stands
    /// for UV `((i + 0.5) / width, 1 - (j + 0.5) / height)` (spec `points.kind = "uv"`).
    ///
    /// A texel whose centre is inside a triangle's UV image takes that triangle (the first
    /// one in index order where charts overlap). So that chart borders and seams leave no
    /// holes, a texel covered by no triangle but whose centre lies within half a texel of
    /// one takes the nearest such triangle, at the barycentrics of the nearest point on it.
    /// Position and normal are interpolated from the vertices, the normal renormalised.
    /// Texels on no triangle are absent.
    pub fn uv_atlas(mesh: &Mesh, width: u32, height: u32) -> Result<SurfacePoints> {
        let claims = atlas_claims(mesh, width, height)?;
        let w = width as usize;
        let mut pts = SurfacePoints {
            layout: PointLayout::Uv { width, height },
            position_object: Vec::new(),
            normal_object: Vec::new(),
            uv: Vec::new(),
            map_index: Vec::new(),
        };
        for (k, claim) in claims.iter().enumerate() {
            let Some(c) = claim else { continue };
            let [a, b, cc] = mesh.indices[c.triangle as usize].map(|i| i as usize);
            let p = mesh.positions[a] * c.bary.x
                + mesh.positions[b] * c.bary.y
                + mesh.positions[cc] * c.bary.z;
            let face = (mesh.positions[b] - mesh.positions[a])
                .cross(mesh.positions[cc] - mesh.positions[a])
                .normalize_or(Vec3::Y);
            // Opposite vertex normals can cancel; the face normal is the honest fallback.
            let n = (mesh.normals[a] * c.bary.x
                + mesh.normals[b] * c.bary.y
                + mesh.normals[cc] * c.bary.z)
                .normalize_or(face);
            let (i, j) = (k % w, k / w);
            pts.position_object.push(p);
            pts.normal_object.push(n);
            pts.uv.push(Vec2::new(
                (i as f32 + 0.5) / width as f32,
                1.0 - (j as f32 + 0.5) / height as f32,
            ));
            pts.map_index.push(k as u32);
        }
        Ok(pts)
    }

    /// The object-space surface area each texel of the `width x height` UV atlas of
    /// [`Self::uv_atlas`] stands for, in map order (`j * width + i`; zero for texels on no
    /// triangle): the area of its claiming triangle per unit of that triangle's area in
    /// texels. An atlas samples the surface unevenly (a sphere's UV atlas crowds its
    /// poles), so an error summed over texels weighs some of the surface more than the
    /// rest; weighting by these areas gives the error over the surface itself.
    pub fn uv_texel_areas(mesh: &Mesh, width: u32, height: u32) -> Result<Vec<f32>> {
        let claims = atlas_claims(mesh, width, height)?;
        let uvs = mesh.uvs.as_ref().expect("atlas_claims checked the UVs");
        let to_texel = |t: Vec2| Vec2::new(t.x * width as f32, (1.0 - t.y) * height as f32);
        Ok(claims
            .iter()
            .map(|claim| {
                let Some(c) = claim else { return 0.0 };
                let [a, b, cc] = mesh.indices[c.triangle as usize].map(|i| i as usize);
                let p = &mesh.positions;
                let surface = 0.5 * (p[b] - p[a]).cross(p[cc] - p[a]).length();
                let (ta, tb, tc) = (to_texel(uvs[a]), to_texel(uvs[b]), to_texel(uvs[cc]));
                let texels = 0.5 * (tb - ta).perp_dot(tc - ta).abs();
                if texels > 0.0 && surface.is_finite() {
                    surface / texels
                } else {
                    0.0
                }
            })
            .collect())
    }

    /// One point per mesh vertex, in vertex order (spec `points.kind = "vertices"`).
    pub fn vertices(mesh: &Mesh) -> SurfacePoints {
        let n = mesh.positions.len();
        SurfacePoints {
            layout: PointLayout::Vertices { count: n as u32 },
            position_object: mesh.positions.clone(),
            normal_object: mesh.normals.clone(),
            uv: mesh.uvs.clone().unwrap_or_else(|| vec![Vec2::ZERO; n]),
            map_index: (0..n as u32).collect(),
        }
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.position_object.len()
    }

    /// Whether there are no points.
    pub fn is_empty(&self) -> bool {
        self.position_object.is_empty()
    }

    /// The points `idx` (increasing) of this set, in that order, under the same layout:
    /// their map indices still address the full set's maps.
    pub fn subset(&self, idx: &[usize]) -> SurfacePoints {
        SurfacePoints {
            layout: self.layout,
            position_object: idx.iter().map(|&i| self.position_object[i]).collect(),
            normal_object: idx.iter().map(|&i| self.normal_object[i]).collect(),
            uv: idx.iter().map(|&i| self.uv[i]).collect(),
            map_index: idx.iter().map(|&i| self.map_index[i]).collect(),
        }
    }
}

/// Which triangle claims each texel of a `width x height` UV atlas, at which barycentrics
/// (see [`SurfacePoints::uv_atlas`]), in map order.
fn atlas_claims(mesh: &Mesh, width: u32, height: u32) -> Result<Vec<Option<Claim>>> {
    let Some(uvs) = &mesh.uvs else {
        return Err(Error::invalid(
            "the mesh has no texture coordinates, so it has no UV atlas; \
                 use `--points vertices` (one point per vertex) instead",
        ));
    };
    if width == 0 || height == 0 {
        return Err(Error::invalid(format!(
            "UV atlas size {width} x {height} must be at least 1 x 1"
        )));
    }
    let (w, h) = (width as usize, height as usize);
    // Texel space: x = u * width, y = (1 - v) * height, texel centres at (i + 0.5, j + 0.5).
    let to_texel = |t: Vec2| Vec2::new(t.x * width as f32, (1.0 - t.y) * height as f32);
    let tris: Vec<[Vec2; 3]> = mesh
        .indices
        .iter()
        .map(|t| t.map(|i| to_texel(uvs[i as usize])))
        .collect();
    // Bands of rows in parallel: each band scans every triangle's bounding box, which is
    // cheap next to the per-texel work and keeps "first triangle wins" deterministic.
    const BAND: usize = 16;
    let mut claims: Vec<Option<Claim>> = vec![None; w * h];
    claims
        .par_chunks_mut(BAND * w)
        .enumerate()
        .for_each(|(band, out)| {
            let j0 = band * BAND;
            let j1 = (j0 + BAND).min(h);
            // Pass 1: texel centres inside a triangle.
            for (t, tri) in tris.iter().enumerate() {
                let Some((i_lo, i_hi, j_lo, j_hi)) = texel_range(tri, 0.0, w, j0, j1) else {
                    continue;
                };
                for j in j_lo..j_hi {
                    for i in i_lo..i_hi {
                        let slot = &mut out[(j - j0) * w + i];
                        if slot.is_some() {
                            continue;
                        }
                        let c = Vec2::new(i as f32 + 0.5, j as f32 + 0.5);
                        if let Some(b) = barycentric_inside(tri, c) {
                            *slot = Some(Claim {
                                triangle: t as u32,
                                bary: b,
                                dist: 0.0,
                            });
                        }
                    }
                }
            }
            // Pass 2: uncovered texels within half a texel of a triangle, nearest wins.
            let covered: Vec<bool> = out.iter().map(Option::is_some).collect();
            for (t, tri) in tris.iter().enumerate() {
                let Some((i_lo, i_hi, j_lo, j_hi)) = texel_range(tri, 0.5, w, j0, j1) else {
                    continue;
                };
                for j in j_lo..j_hi {
                    for i in i_lo..i_hi {
                        let k = (j - j0) * w + i;
                        if covered[k] {
                            continue;
                        }
                        let c = Vec2::new(i as f32 + 0.5, j as f32 + 0.5);
                        let Some((b, d)) = nearest_on_triangle(tri, c) else {
                            continue;
                        };
                        if d <= 0.5 && out[k].is_none_or(|o| d < o.dist) {
                            out[k] = Some(Claim {
                                triangle: t as u32,
                                bary: b,
                                dist: d,
                            });
                        }
                    }
                }
            }
        });

    Ok(claims)
}

/// Texel index ranges `[i_lo, i_hi) x [j_lo, j_hi)` whose centres may lie within `margin`
/// texels of the triangle, restricted to rows `[j0, j1)`; `None` if empty.
fn texel_range(
    tri: &[Vec2; 3],
    margin: f32,
    w: usize,
    j0: usize,
    j1: usize,
) -> Option<(usize, usize, usize, usize)> {
    let lo = tri[0].min(tri[1]).min(tri[2]) - Vec2::splat(margin);
    let hi = tri[0].max(tri[1]).max(tri[2]) + Vec2::splat(margin);
    if !lo.is_finite() || !hi.is_finite() {
        return None;
    }
    // Centre c = i + 0.5 lies in [lo, hi] for i in [ceil(lo - 0.5), floor(hi - 0.5)].
    let range = |l: f32, h: f32, n0: usize, n1: usize| {
        let a = ((l - 0.5).ceil().max(n0 as f32) as usize).max(n0);
        let b = ((h - 0.5).floor() + 1.0).clamp(0.0, n1 as f32) as usize;
        (a, b.min(n1))
    };
    let (i_lo, i_hi) = range(lo.x, hi.x, 0, w);
    let (j_lo, j_hi) = range(lo.y, hi.y, j0, j1);
    (i_lo < i_hi && j_lo < j_hi).then_some((i_lo, i_hi, j_lo, j_hi))
}

/// Barycentrics of `p` if it lies inside (or on the boundary of) the triangle; `None` for
/// outside points and zero-area triangles.
fn barycentric_inside(tri: &[Vec2; 3], p: Vec2) -> Option<Vec3> {
    let b = barycentric(tri, p)?;
    // A tiny tolerance so that a centre exactly on a shared edge is not lost to rounding.
    (b.min_element() >= -1e-6).then_some(b)
}

fn barycentric(tri: &[Vec2; 3], p: Vec2) -> Option<Vec3> {
    let [a, b, c] = *tri;
    let area = (b - a).perp_dot(c - a);
    if area.abs() < 1e-12 {
        return None;
    }
    // p - a = b1 (b - a) + b2 (c - a); cross with (c - a) and (b - a) in turn.
    let b1 = (p - a).perp_dot(c - a) / area;
    let b2 = (b - a).perp_dot(p - a) / area;
    Some(Vec3::new(1.0 - b1 - b2, b1, b2))
}

/// Barycentrics of the point of the triangle nearest to `p` and the distance to it;
/// `None` for zero-area triangles (they cover no texel, so they fill no seam either).
fn nearest_on_triangle(tri: &[Vec2; 3], p: Vec2) -> Option<(Vec3, f32)> {
    let b = barycentric(tri, p)?;
    if b.min_element() >= 0.0 {
        return Some((b, 0.0));
    }
    let mut best: Option<(Vec3, f32)> = None;
    for e in 0..3 {
        let (ia, ib) = (e, (e + 1) % 3);
        let (a, bb) = (tri[ia], tri[ib]);
        let ab = bb - a;
        let t = ((p - a).dot(ab) / ab.length_squared().max(1e-30)).clamp(0.0, 1.0);
        let q = a + ab * t;
        let d = q.distance(p);
        if best.is_none_or(|(_, bd)| d < bd) {
            let mut bary = Vec3::ZERO;
            bary[ia] = 1.0 - t;
            bary[ib] = t;
            best = Some((bary, d));
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn texel_areas_of_a_sphere_follow_its_latitude_and_sum_to_its_area() {
        // A latitude-longitude atlas of a sphere of radius r: texel row j (polar angle
        // theta_j at its centre) stands for r^2 (2 pi / w) (pi / h) sin(theta_j). The
        // mesh is flat per triangle, so a texel gets the sine at one of its band's two
        // rings: relatively up to d_theta / tan(theta) off.
        let r = 1.5;
        let n_lat = 96;
        let mesh = Mesh::uv_sphere(r, n_lat, 192);
        let (w, h) = (64u32, 32u32);
        let areas = SurfacePoints::uv_texel_areas(&mesh, w, h).unwrap();
        assert_eq!(areas.len(), (w * h) as usize);
        let total: f64 = areas.iter().map(|a| *a as f64).sum();
        let sphere = 4.0 * std::f64::consts::PI * (r as f64).powi(2);
        assert!(
            (total / sphere - 1.0).abs() < 0.01,
            "{total} against {sphere}"
        );
        let pi = std::f32::consts::PI;
        for j in 1..h - 1 {
            let theta = pi * (j as f32 + 0.5) / h as f32;
            let expected = r * r * (2.0 * pi / w as f32) * (pi / h as f32) * theta.sin();
            let tol = 0.01 + (pi / n_lat as f32) / theta.tan().abs();
            for i in 0..w {
                let a = areas[(j * w + i) as usize];
                assert!(
                    (a / expected - 1.0).abs() < tol,
                    "texel ({i}, {j}): {a} against {expected}"
                );
            }
        }
        // A mesh without UVs has no atlas.
        let mut bare = mesh.clone();
        bare.uvs = None;
        assert!(SurfacePoints::uv_texel_areas(&bare, w, h).is_err());
    }

    #[test]
    fn uv_atlas_of_a_sphere_covers_it_and_lies_on_it() {
        let r = 1.5;
        let (n_lat, n_lon) = (96, 192);
        let mesh = Mesh::uv_sphere(r, n_lat, n_lon);
        let (w, h) = (64, 32);
        let pts = SurfacePoints::uv_atlas(&mesh, w, h).unwrap();
        assert_eq!(
            pts.layout,
            PointLayout::Uv {
                width: w,
                height: h
            }
        );
        // The sphere's charts tile the whole unit square.
        assert!(
            pts.len() as f32 >= 0.99 * (w * h) as f32,
            "{} of {}",
            pts.len(),
            w * h
        );
        // Chordal error of the tessellation: about r (pi / 96)^2 / 4, i.e. 4e-4.
        for (p, n) in pts.position_object.iter().zip(&pts.normal_object) {
            assert!((p.length() - r).abs() < 1e-3, "{p:?}");
            assert!((*n - *p / p.length()).length() < 0.03, "{n:?} at {p:?}");
            assert!((n.length() - 1.0).abs() < 1e-5);
        }
        // Texel (i, j) sits at the spec's UV, and the point there is the sphere point with
        // that UV: theta = pi (1 - v), phi = 2 pi u (up to the linear interpolation across a
        // cell, except in the pole fans, where longitude collapses).
        for ((&k, t), p) in pts.map_index.iter().zip(&pts.uv).zip(&pts.position_object) {
            let (i, j) = (k % w, k / w);
            let expect = Vec2::new(
                (i as f32 + 0.5) / w as f32,
                1.0 - (j as f32 + 0.5) / h as f32,
            );
            assert_eq!(*t, expect);
            let theta = std::f32::consts::PI * (1.0 - t.y);
            let ring = std::f32::consts::PI / n_lat as f32;
            if theta < ring || theta > std::f32::consts::PI - ring {
                continue;
            }
            let phi = 2.0 * std::f32::consts::PI * t.x;
            let d = Vec3::new(
                theta.sin() * phi.sin(),
                theta.cos(),
                -theta.sin() * phi.cos(),
            );
            assert!(
                (*p - d * r).length() < 1e-3,
                "texel {i},{j}: {p:?} vs {:?}",
                d * r
            );
        }
        assert!(pts.map_index.windows(2).all(|w| w[0] < w[1]));
    }

    #[test]
    fn uv_atlas_maps_texels_to_the_spec_uv_on_a_flat_chart() {
        // A square whose position equals its UV: the atlas point of texel (i, j) must be
        // ((i + 0.5) / w, 1 - (j + 0.5) / h, 0) exactly.
        let mesh = Mesh::from_parts(
            vec![Vec3::ZERO, Vec3::X, Vec3::new(1.0, 1.0, 0.0), Vec3::Y],
            None,
            Some(vec![Vec2::ZERO, Vec2::X, Vec2::ONE, Vec2::Y]),
            vec![[0, 1, 2], [0, 2, 3]],
        )
        .unwrap();
        let (w, h) = (7, 5);
        let pts = SurfacePoints::uv_atlas(&mesh, w, h).unwrap();
        assert_eq!(pts.len(), (w * h) as usize);
        for (k, (p, n)) in pts
            .position_object
            .iter()
            .zip(&pts.normal_object)
            .enumerate()
        {
            let (i, j) = (k as u32 % w, k as u32 / w);
            let uv = Vec2::new(
                (i as f32 + 0.5) / w as f32,
                1.0 - (j as f32 + 0.5) / h as f32,
            );
            assert!((*p - uv.extend(0.0)).length() < 1e-6, "{p:?} vs {uv:?}");
            assert!((*n - Vec3::Z).length() < 1e-6);
        }
    }

    #[test]
    fn uv_atlas_fills_seams_but_not_beyond_half_a_texel() {
        // A chart covering u, v in [0.09, 0.91]. At 10 x 10 texels (texel space [0.9, 9.1],
        // centres at k + 0.5) the centres of the border ring are 0.4 texel outside it, so
        // they are filled too, except the 4 corners (0.4 * sqrt 2 > 0.5 away).
        let c = [
            Vec2::splat(0.09),
            Vec2::new(0.91, 0.09),
            Vec2::splat(0.91),
            Vec2::new(0.09, 0.91),
        ];
        let mesh = Mesh::from_parts(
            c.iter().map(|t| t.extend(0.0)).collect(),
            None,
            Some(c.to_vec()),
            vec![[0, 1, 2], [0, 2, 3]],
        )
        .unwrap();
        let inside_chart = |pts: &SurfacePoints| {
            pts.position_object.iter().all(|p| {
                p.x >= 0.09 - 1e-6 && p.x <= 0.91 + 1e-6 && p.y >= 0.09 - 1e-6 && p.y <= 0.91 + 1e-6
            })
        };
        let pts = SurfacePoints::uv_atlas(&mesh, 10, 10).unwrap();
        assert_eq!(pts.len(), 96);
        assert!(inside_chart(&pts));
        // At 20 x 20 (chart [1.8, 18.2]) 16 centres per axis are inside, the next ring is 0.3
        // texel away (corners 0.42) and filled, the one after (1.3) stays empty.
        let pts = SurfacePoints::uv_atlas(&mesh, 20, 20).unwrap();
        assert_eq!(pts.len(), 18 * 18);
        assert!(inside_chart(&pts));
    }

    #[test]
    fn uv_atlas_needs_uvs_and_vertices_layout() {
        let mut mesh = Mesh::uv_sphere(1.0, 4, 8);
        mesh.uvs = None;
        let e = SurfacePoints::uv_atlas(&mesh, 8, 8)
            .unwrap_err()
            .to_string();
        assert!(e.contains("--points vertices"), "{e}");
        let v = SurfacePoints::vertices(&mesh);
        assert_eq!(v.len(), mesh.positions.len());
        assert_eq!(
            v.layout,
            PointLayout::Vertices {
                count: mesh.positions.len() as u32
            }
        );
        assert_eq!(v.layout.map_size(), (mesh.positions.len() as u32, 1));
        assert_eq!(v.map_index[3], 3);
        assert!(!v.is_empty());
    }

    #[test]
    fn uv_atlas_of_spot() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../../shared/data/meshes/spot.obj");
        if !path.exists() {
            println!("skipping: {} not found", path.display());
            return;
        }
        let mesh = Mesh::load(&path).unwrap();
        let pts = SurfacePoints::uv_atlas(&mesh, 128, 128).unwrap();
        assert!(pts.len() > 1000);
        let (c, r) = mesh.bounding_sphere();
        for p in &pts.position_object {
            assert!(p.distance(c) <= r * 1.0001);
        }
    }
}
