//! The lighting representation of the paper's §3: a cube map of 6 x N x N RGB texels.
//!
//! Face order and texel mapping follow the OpenGL convention (`+X, -X, +Y, -Y, +Z, -Z`).
//! Texel `(i, j)` of a face has face coordinates `s = 2 (i + 0.5) / N - 1`,
//! `t = 2 (j + 0.5) / N - 1` and stands for the (unnormalised) direction
//!
//! | face | direction      |
//! |------|----------------|
//! | +X   | `( 1, -t, -s)` |
//! | -X   | `(-1, -t,  s)` |
//! | +Y   | `( s,  1,  t)` |
//! | -Y   | `( s, -1, -t)` |
//! | +Z   | `( s, -t,  1)` |
//! | -Z   | `(-s, -t, -1)` |
//!
//! With this mapping the horizontal cross (`-X +Z +X -Z` in the middle row, `+Y` above
//! and `-Y` below `+Z`) is seamless without flipping any face.
//!
//! All operators work on the sphere, not on the face grid: solid angles are exact, the
//! Gaussian blur has a kernel given in steradians (so it varies across a face), and the
//! gradient and Laplacian are angular.

use glam::Vec3;
use rayon::prelude::*;

/// Number of faces of a cube map.
pub const FACES: usize = 6;

/// `(face, column, row)` of each face in the horizontal cross (in units of `n`).
const CROSS_PLACEMENT: [(usize, usize, usize); 6] = [
    (0, 2, 1),
    (1, 0, 1),
    (2, 1, 0),
    (3, 1, 2),
    (4, 1, 1),
    (5, 3, 1),
];

/// A cube map of RGB radiance (linear, the capture's units).
#[derive(Clone, Debug, PartialEq)]
pub struct CubeMap {
    /// Texels along each face edge.
    pub n: usize,
    /// `6 * n * n` texels, face-major, then row `j`, then column `i`.
    pub data: Vec<Vec3>,
}

/// Face coordinates `(s, t)` in `[-1, 1]` of a unit direction, and its face index.
#[inline]
pub fn direction_to_face(d: Vec3) -> (usize, f32, f32) {
    let a = d.abs();
    if a.x >= a.y && a.x >= a.z {
        if d.x > 0.0 {
            (0, -d.z / a.x, -d.y / a.x)
        } else {
            (1, d.z / a.x, -d.y / a.x)
        }
    } else if a.y >= a.z {
        if d.y > 0.0 {
            (2, d.x / a.y, d.z / a.y)
        } else {
            (3, d.x / a.y, -d.z / a.y)
        }
    } else if d.z > 0.0 {
        (4, d.x / a.z, -d.y / a.z)
    } else {
        (5, -d.x / a.z, -d.y / a.z)
    }
}

/// The unnormalised direction of face coordinates `(s, t)` on `face` (may lie outside
/// `[-1, 1]`, which extends the face's plane).
#[inline]
pub fn face_to_direction(face: usize, s: f32, t: f32) -> Vec3 {
    match face {
        0 => Vec3::new(1.0, -t, -s),
        1 => Vec3::new(-1.0, -t, s),
        2 => Vec3::new(s, 1.0, t),
        3 => Vec3::new(s, -1.0, -t),
        4 => Vec3::new(s, -t, 1.0),
        _ => Vec3::new(-s, -t, -1.0),
    }
}

/// The axis (outward normal) of a face.
#[inline]
pub fn face_axis(face: usize) -> Vec3 {
    face_to_direction(face, 0.0, 0.0)
}

/// Solid angle (sr) of the part of a face with `s < x`, `t < y` measured from the face
/// centre, the standard closed form `atan2(x y, sqrt(x^2 + y^2 + 1))`.
#[inline]
fn area_element(x: f64, y: f64) -> f64 {
    (x * y).atan2((x * x + y * y + 1.0).sqrt())
}

/// Exact solid angle (sr) of texel `(i, j)` of a face with `n x n` texels.
pub fn texel_solid_angle(n: usize, i: usize, j: usize) -> f32 {
    let inv = 2.0 / n as f64;
    let x0 = i as f64 * inv - 1.0;
    let y0 = j as f64 * inv - 1.0;
    let x1 = x0 + inv;
    let y1 = y0 + inv;
    (area_element(x0, y0) - area_element(x0, y1) - area_element(x1, y0) + area_element(x1, y1))
        as f32
}

/// An orthonormal tangent pair for a unit vector (Duff et al. 2017, branchless).
#[inline]
pub fn tangent_frame(n: Vec3) -> (Vec3, Vec3) {
    let sign = 1.0f32.copysign(n.z);
    let a = -1.0 / (sign + n.z);
    let b = n.x * n.y * a;
    (
        Vec3::new(1.0 + sign * n.x * n.x * a, sign * b, -sign * n.x),
        Vec3::new(b, sign + n.y * n.y * a, -n.y),
    )
}

/// The per-level geometry of a cube map (texel directions and solid angles), shared by
/// every map of that size.
#[derive(Clone, Debug)]
pub struct CubeGeometry {
    pub n: usize,
    /// Unit direction of each texel centre.
    pub direction: Vec<Vec3>,
    /// Exact solid angle (sr) of each texel.
    pub solid_angle_sr: Vec<f32>,
}

impl CubeGeometry {
    /// Geometry of a `6 x n x n` map.
    pub fn new(n: usize) -> Self {
        let mut direction = Vec::with_capacity(FACES * n * n);
        let mut solid_angle_sr = Vec::with_capacity(FACES * n * n);
        let face_sa: Vec<f32> = (0..n * n)
            .map(|k| texel_solid_angle(n, k % n, k / n))
            .collect();
        for face in 0..FACES {
            for j in 0..n {
                for i in 0..n {
                    let s = 2.0 * (i as f32 + 0.5) / n as f32 - 1.0;
                    let t = 2.0 * (j as f32 + 0.5) / n as f32 - 1.0;
                    direction.push(face_to_direction(face, s, t).normalize());
                    solid_angle_sr.push(face_sa[j * n + i]);
                }
            }
        }
        CubeGeometry {
            n,
            direction,
            solid_angle_sr,
        }
    }

    /// Number of texels.
    pub fn len(&self) -> usize {
        self.direction.len()
    }

    /// Whether the geometry has no texels.
    pub fn is_empty(&self) -> bool {
        self.direction.is_empty()
    }

    /// Calls `f(texel)` for every texel whose centre lies within `half_angle_rad` of the
    /// unit direction `axis`. Only the faces (and the face regions) that the cone can
    /// reach are visited, so a narrow cone on a fine map costs little.
    pub fn for_each_in_cone(&self, axis: Vec3, half_angle_rad: f32, mut f: impl FnMut(usize)) {
        let cos_limit = half_angle_rad.min(std::f32::consts::PI).cos();
        let n = self.n;
        if half_angle_rad >= 0.7 {
            for (k, d) in self.direction.iter().enumerate() {
                if d.dot(axis) >= cos_limit {
                    f(k);
                }
            }
            return;
        }
        // Boundary samples of the cone; their gnomonic projections onto a face plane bound
        // the cone's (convex) projection there, up to the margin added below.
        let (t1, t2) = tangent_frame(axis);
        let (sb, cb) = half_angle_rad.sin_cos();
        let mut samples = [Vec3::ZERO; 17];
        samples[0] = axis;
        for (m, sample) in samples.iter_mut().enumerate().skip(1) {
            let phi = (m - 1) as f32 * std::f32::consts::TAU / 16.0;
            *sample = axis * cb + (t1 * phi.cos() + t2 * phi.sin()) * sb;
        }
        let margin = 0.1 * half_angle_rad + 2.0 / n as f32;
        for face in 0..FACES {
            let fa = face_axis(face);
            // The cone reaches a face only if its axis is within half_angle + 54.74 deg
            // (the angle from a face axis to the cube corner) of the face axis.
            if fa.dot(axis) < (half_angle_rad + 0.9553).min(std::f32::consts::PI).cos() {
                continue;
            }
            let (mut s0, mut s1, mut t0, mut t1b) = (1.0f32, -1.0f32, 1.0f32, -1.0f32);
            let mut full = false;
            for &p in &samples {
                let major = p.dot(fa);
                if major <= 0.05 {
                    full = true;
                    break;
                }
                let q = p / major;
                // Invert face_to_direction for this face's plane.
                let (s, t) = match face {
                    0 => (-q.z, -q.y),
                    1 => (q.z, -q.y),
                    2 => (q.x, q.z),
                    3 => (q.x, -q.z),
                    4 => (q.x, -q.y),
                    _ => (-q.x, -q.y),
                };
                s0 = s0.min(s);
                s1 = s1.max(s);
                t0 = t0.min(t);
                t1b = t1b.max(t);
            }
            if full {
                s0 = -1.0;
                s1 = 1.0;
                t0 = -1.0;
                t1b = 1.0;
            }
            let to_index = |c: f32| ((c + 1.0) * 0.5 * n as f32).floor();
            let i0 = to_index(s0 - margin).max(0.0) as usize;
            let i1 = (to_index(s1 + margin).max(-1.0) as isize).min(n as isize - 1);
            let j0 = to_index(t0 - margin).max(0.0) as usize;
            let j1 = (to_index(t1b + margin).max(-1.0) as isize).min(n as isize - 1);
            if i1 < 0 || j1 < 0 {
                continue;
            }
            for j in j0..=j1 as usize {
                let row = face * n * n + j * n;
                for i in i0..=i1 as usize {
                    let k = row + i;
                    if self.direction[k].dot(axis) >= cos_limit {
                        f(k);
                    }
                }
            }
        }
    }
}

impl CubeMap {
    /// A black map with `n` texels along each edge.
    pub fn new(n: usize) -> Self {
        CubeMap {
            n,
            data: vec![Vec3::ZERO; FACES * n * n],
        }
    }

    /// A map of constant radiance.
    pub fn constant(n: usize, radiance: Vec3) -> Self {
        CubeMap {
            n,
            data: vec![radiance; FACES * n * n],
        }
    }

    /// A map whose texel radiance is `f(direction)` at each texel centre.
    pub fn from_fn(n: usize, f: impl Fn(Vec3) -> Vec3 + Sync) -> Self {
        let geo = CubeGeometry::new(n);
        CubeMap {
            n,
            data: geo.direction.par_iter().map(|&d| f(d)).collect(),
        }
    }

    /// A map whose texels average `f` over their area (`k x k` solid-angle-weighted
    /// sub-samples per texel), so that sharp features are box-filtered, not aliased.
    pub fn from_fn_supersampled(n: usize, k: usize, f: impl Fn(Vec3) -> Vec3 + Sync) -> Self {
        let k = k.max(1);
        let data = (0..FACES * n * n)
            .into_par_iter()
            .map(|idx| {
                let face = idx / (n * n);
                let j = (idx / n) % n;
                let i = idx % n;
                let mut acc = Vec3::ZERO;
                let mut wsum = 0.0f32;
                for b in 0..k {
                    for a in 0..k {
                        let s = 2.0 * (i as f32 + (a as f32 + 0.5) / k as f32) / n as f32 - 1.0;
                        let t = 2.0 * (j as f32 + (b as f32 + 0.5) / k as f32) / n as f32 - 1.0;
                        let d = face_to_direction(face, s, t);
                        // Solid angle of a face sample is proportional to 1 / |d|^3.
                        let w = d.length_squared().powf(-1.5);
                        acc += f(d.normalize()) * w;
                        wsum += w;
                    }
                }
                acc / wsum
            })
            .collect();
        CubeMap { n, data }
    }

    /// Number of texels.
    pub fn len(&self) -> usize {
        self.data.len()
    }

    /// Whether the map has no texels.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// Index of texel `(i, j)` of `face`.
    #[inline]
    pub fn index(&self, face: usize, i: usize, j: usize) -> usize {
        face * self.n * self.n + j * self.n + i
    }

    /// The texel whose area contains direction `d` (nearest lookup).
    #[inline]
    pub fn texel_of(&self, d: Vec3) -> usize {
        let (face, s, t) = direction_to_face(d);
        let n = self.n as f32;
        let i = (((s + 1.0) * 0.5 * n) as isize).clamp(0, self.n as isize - 1) as usize;
        let j = (((t + 1.0) * 0.5 * n) as isize).clamp(0, self.n as isize - 1) as usize;
        self.index(face, i, j)
    }

    /// Nearest-texel lookup.
    #[inline]
    pub fn lookup_nearest(&self, d: Vec3) -> Vec3 {
        self.data[self.texel_of(d)]
    }

    /// Bilinear lookup, continuous across face seams: neighbours that fall off the face
    /// are fetched from the adjacent face at the direction of the extended face plane.
    pub fn lookup(&self, d: Vec3) -> Vec3 {
        let (face, s, t) = direction_to_face(d);
        let n = self.n as f32;
        let u = (s + 1.0) * 0.5 * n - 0.5;
        let v = (t + 1.0) * 0.5 * n - 0.5;
        let i0 = u.floor();
        let j0 = v.floor();
        let fu = u - i0;
        let fv = v - j0;
        let fetch = |i: f32, j: f32| -> Vec3 {
            if i >= 0.0 && j >= 0.0 && i < n && j < n {
                self.data[self.index(face, i as usize, j as usize)]
            } else {
                // A texel off this face: interpolate the adjacent face where the extended
                // face plane's texel centre points.
                let s = 2.0 * (i + 0.5) / n - 1.0;
                let t = 2.0 * (j + 0.5) / n - 1.0;
                let (f2, s2, t2) = direction_to_face(face_to_direction(face, s, t));
                self.lookup_on_face(f2, s2, t2)
            }
        };
        let a = fetch(i0, j0);
        let b = fetch(i0 + 1.0, j0);
        let c = fetch(i0, j0 + 1.0);
        let e = fetch(i0 + 1.0, j0 + 1.0);
        (a * (1.0 - fu) + b * fu) * (1.0 - fv) + (c * (1.0 - fu) + e * fu) * fv
    }

    /// The texels and weights of [`CubeMap::lookup`] at `d`: `lookup(d)` equals
    /// `sum w_k data[k]` over the taps `f(k, w_k)` reports (up to 16 across seams; a
    /// texel may be reported more than once). Used to build forward operators that are
    /// exactly linear in a bilinearly interpolated map.
    pub fn bilinear_taps(&self, d: Vec3, mut f: impl FnMut(usize, f32)) {
        let (face, s, t) = direction_to_face(d);
        let n = self.n as f32;
        let u = (s + 1.0) * 0.5 * n - 0.5;
        let v = (t + 1.0) * 0.5 * n - 0.5;
        let i0 = u.floor();
        let j0 = v.floor();
        let fu = u - i0;
        let fv = v - j0;
        let mut fetch = |i: f32, j: f32, w: f32| {
            if w == 0.0 {
                return;
            }
            if i >= 0.0 && j >= 0.0 && i < n && j < n {
                f(self.index(face, i as usize, j as usize), w);
            } else {
                let s = 2.0 * (i + 0.5) / n - 1.0;
                let t = 2.0 * (j + 0.5) / n - 1.0;
                let (f2, s2, t2) = direction_to_face(face_to_direction(face, s, t));
                self.taps_on_face(f2, s2, t2, w, &mut f);
            }
        };
        fetch(i0, j0, (1.0 - fu) * (1.0 - fv));
        fetch(i0 + 1.0, j0, fu * (1.0 - fv));
        fetch(i0, j0 + 1.0, (1.0 - fu) * fv);
        fetch(i0 + 1.0, j0 + 1.0, fu * fv);
    }

    fn taps_on_face(&self, face: usize, s: f32, t: f32, w: f32, f: &mut impl FnMut(usize, f32)) {
        if self.n == 1 {
            f(face, w);
            return;
        }
        let n = self.n as f32;
        let u = ((s + 1.0) * 0.5 * n - 0.5).clamp(0.0, n - 1.0);
        let v = ((t + 1.0) * 0.5 * n - 0.5).clamp(0.0, n - 1.0);
        let i0 = (u.floor() as usize).min(self.n.saturating_sub(2));
        let j0 = (v.floor() as usize).min(self.n.saturating_sub(2));
        let fu = u - i0 as f32;
        let fv = v - j0 as f32;
        for (i, j, wk) in [
            (i0, j0, (1.0 - fu) * (1.0 - fv)),
            (i0 + 1, j0, fu * (1.0 - fv)),
            (i0, j0 + 1, (1.0 - fu) * fv),
            (i0 + 1, j0 + 1, fu * fv),
        ] {
            if wk != 0.0 {
                f(self.index(face, i, j), w * wk);
            }
        }
    }

    /// Bilinear lookup within one face, clamping at its edges.
    fn lookup_on_face(&self, face: usize, s: f32, t: f32) -> Vec3 {
        let n = self.n as f32;
        let u = ((s + 1.0) * 0.5 * n - 0.5).clamp(0.0, n - 1.0);
        let v = ((t + 1.0) * 0.5 * n - 0.5).clamp(0.0, n - 1.0);
        let i0 = (u.floor() as usize).min(self.n.saturating_sub(2));
        let j0 = (v.floor() as usize).min(self.n.saturating_sub(2));
        if self.n == 1 {
            return self.data[face];
        }
        let fu = u - i0 as f32;
        let fv = v - j0 as f32;
        let p = |i: usize, j: usize| self.data[self.index(face, i, j)];
        (p(i0, j0) * (1.0 - fu) + p(i0 + 1, j0) * fu) * (1.0 - fv)
            + (p(i0, j0 + 1) * (1.0 - fu) + p(i0 + 1, j0 + 1) * fu) * fv
    }

    /// Integral of radiance over the sphere, `sum_k E_k dw_k` (W/m^2 per unit radiance).
    pub fn integral(&self, geo: &CubeGeometry) -> Vec3 {
        debug_assert_eq!(geo.n, self.n);
        self.data
            .iter()
            .zip(&geo.solid_angle_sr)
            .map(|(e, w)| *e * *w)
            .sum()
    }

    /// The next coarser pyramid level (n / 2): each texel is the solid-angle-weighted mean
    /// of its four children, so the integral of radiance is conserved exactly.
    pub fn downsample(&self) -> CubeMap {
        assert!(
            self.n >= 2 && self.n.is_multiple_of(2),
            "downsample needs even n"
        );
        let n = self.n;
        let m = n / 2;
        let sa: Vec<f32> = (0..n * n)
            .map(|k| texel_solid_angle(n, k % n, k / n))
            .collect();
        let mut out = CubeMap::new(m);
        for face in 0..FACES {
            for j in 0..m {
                for i in 0..m {
                    let mut acc = Vec3::ZERO;
                    let mut w = 0.0;
                    for (di, dj) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                        let (ci, cj) = (2 * i + di, 2 * j + dj);
                        let wk = sa[cj * n + ci];
                        acc += self.data[self.index(face, ci, cj)] * wk;
                        w += wk;
                    }
                    let k = out.index(face, i, j);
                    out.data[k] = acc / w;
                }
            }
        }
        out
    }

    /// The next finer level (2 n), each child taking a bilinear lookup at its centre.
    pub fn upsample(&self) -> CubeMap {
        CubeMap::from_fn(self.n * 2, |d| self.lookup(d))
    }

    /// Resamples to `n` texels per edge (area-weighted when shrinking).
    pub fn resampled(&self, n: usize) -> CubeMap {
        if n == self.n {
            return self.clone();
        }
        if n < self.n && self.n.is_multiple_of(n) && (self.n / n).is_power_of_two() {
            let mut m = self.clone();
            while m.n > n {
                m = m.downsample();
            }
            return m;
        }
        let k = (2 * self.n).div_ceil(n).max(1);
        CubeMap::from_fn_supersampled(n, k, |d| self.lookup(d))
    }

    /// Builds a map from an equirectangular image in the convention of
    /// `shared/spec/formats.md` (u = 0 faces -Z, top row is +Y). Each texel averages the
    /// equirect map over its area, with enough sub-samples that shrinking does not alias.
    pub fn from_equirect(width: usize, height: usize, pixels: &[Vec3], n: usize) -> CubeMap {
        assert_eq!(pixels.len(), width * height);
        // Cube texel edge ~ (pi/2)/n rad; equirect pixel ~ pi/height rad.
        let ratio = (height as f32 / (2.0 * n as f32)).max(1.0);
        let k = (2.0 * ratio).ceil() as usize + 1;
        CubeMap::from_fn_supersampled(n, k, |d| equirect_lookup(width, height, pixels, d))
    }

    /// Renders the map as an equirectangular image of `width x width/2` pixels in the
    /// spec's convention, each pixel averaging the cube map over its area.
    pub fn to_equirect(&self, width: usize) -> (usize, usize, Vec<Vec3>) {
        let height = width / 2;
        let ratio = (2.0 * self.n as f32 / height as f32).max(1.0);
        let k = ratio.ceil() as usize;
        let data = (0..width * height)
            .into_par_iter()
            .map(|p| {
                let (x, y) = (p % width, p / width);
                let mut acc = Vec3::ZERO;
                let mut wsum = 0.0;
                for b in 0..k {
                    for a in 0..k {
                        let u = (x as f32 + (a as f32 + 0.5) / k as f32) / width as f32;
                        let v = (y as f32 + (b as f32 + 0.5) / k as f32) / height as f32;
                        let theta = std::f32::consts::PI * v;
                        let w = theta.sin().max(1e-6);
                        acc += self.lookup(equirect_direction(u, v)) * w;
                        wsum += w;
                    }
                }
                acc / wsum
            })
            .collect();
        (width, height, data)
    }

    /// The horizontal cross layout (`4n x 3n`, black outside the faces) with `-X +Z +X -Z`
    /// in the middle row, `+Y` above and `-Y` below `+Z`.
    pub fn to_horizontal_cross(&self) -> (usize, usize, Vec<Vec3>) {
        let n = self.n;
        let (w, h) = (4 * n, 3 * n);
        let mut img = vec![Vec3::ZERO; w * h];
        // (face, column, row) of each face in the cross.
        for (face, cx, cy) in CROSS_PLACEMENT {
            for j in 0..n {
                for i in 0..n {
                    img[(cy * n + j) * w + cx * n + i] = self.data[self.index(face, i, j)];
                }
            }
        }
        (w, h, img)
    }

    /// Reads a horizontal cross written by [`CubeMap::to_horizontal_cross`].
    pub fn from_horizontal_cross(w: usize, h: usize, img: &[Vec3]) -> Option<CubeMap> {
        if !w.is_multiple_of(4) || !h.is_multiple_of(3) || w / 4 != h / 3 || img.len() != w * h {
            return None;
        }
        let n = w / 4;
        let mut out = CubeMap::new(n);
        for (face, cx, cy) in CROSS_PLACEMENT {
            for j in 0..n {
                for i in 0..n {
                    let k = out.index(face, i, j);
                    out.data[k] = img[(cy * n + j) * w + cx * n + i];
                }
            }
        }
        Some(out)
    }

    /// Applies `f` to every texel.
    pub fn map(&self, f: impl Fn(Vec3) -> Vec3 + Sync) -> CubeMap {
        CubeMap {
            n: self.n,
            data: self.data.par_iter().map(|&e| f(e)).collect(),
        }
    }

    /// Spherical Gaussian blur. `kernel_sr` is the kernel's size in steradians, taken as
    /// the solid angle `2 pi sigma^2` of the (unnormalised) Gaussian `exp(-theta^2 / 2
    /// sigma^2)`, so `sigma = sqrt(kernel_sr / 2 pi)` radians; the kernel is the same on
    /// the sphere everywhere, which makes it vary in texel units across a face.
    pub fn blur(&self, geo: &CubeGeometry, kernel_sr: f32) -> CubeMap {
        let sigma = (kernel_sr / std::f32::consts::TAU).sqrt();
        let texel_rad = std::f32::consts::FRAC_PI_2 / self.n as f32;
        if sigma < 0.25 * texel_rad {
            return self.clone();
        }
        let half = 3.0 * sigma;
        let steps = ((2.0 * half / (0.5 * texel_rad)).ceil() as usize).clamp(5, 31) | 1;
        let step = 2.0 * half / (steps - 1) as f32;
        let mut taps = Vec::with_capacity(steps * steps);
        for b in 0..steps {
            for a in 0..steps {
                let x = -half + a as f32 * step;
                let y = -half + b as f32 * step;
                let r2 = x * x + y * y;
                let theta = r2.sqrt().atan();
                // Gnomonic offsets (x, y) on the tangent plane; cos^3 is the Jacobian from
                // plane area to solid angle.
                let w = (-theta * theta / (2.0 * sigma * sigma)).exp() * theta.cos().powi(3);
                if theta <= half {
                    taps.push((x, y, w));
                }
            }
        }
        let data = geo
            .direction
            .par_iter()
            .map(|&d| {
                let (t1, t2) = tangent_frame(d);
                let mut acc = Vec3::ZERO;
                let mut wsum = 0.0;
                for &(x, y, w) in &taps {
                    acc += self.lookup((d + t1 * x + t2 * y).normalize()) * w;
                    wsum += w;
                }
                acc / wsum
            })
            .collect();
        CubeMap { n: self.n, data }
    }

    /// Angular finite differences at every texel: returns `(|grad E|, laplacian E)` per
    /// channel. The step `h` is two local texel sizes: the off-centre taps are bilinear
    /// lookups whose interpolation error (of order `texel^2 E''`) would otherwise be as
    /// large as the second difference itself.
    pub fn gradient_and_laplacian(&self, geo: &CubeGeometry) -> (CubeMap, CubeMap) {
        let pairs: Vec<(Vec3, Vec3)> = geo
            .direction
            .par_iter()
            .zip(&geo.solid_angle_sr)
            .map(|(&d, &sa)| {
                let h = 2.0 * sa.sqrt();
                let (t1, t2) = tangent_frame(d);
                let th = h.tan();
                let e0 = self.lookup(d);
                let ex_p = self.lookup((d + t1 * th).normalize());
                let ex_m = self.lookup((d - t1 * th).normalize());
                let ey_p = self.lookup((d + t2 * th).normalize());
                let ey_m = self.lookup((d - t2 * th).normalize());
                let gx = (ex_p - ex_m) / (2.0 * h);
                let gy = (ey_p - ey_m) / (2.0 * h);
                let grad = (gx * gx + gy * gy).map(f32::sqrt);
                let lap = (ex_p + ex_m + ey_p + ey_m - e0 * 4.0) / (h * h);
                (grad, lap)
            })
            .collect();
        let (g, l): (Vec<Vec3>, Vec<Vec3>) = pairs.into_iter().unzip();
        (
            CubeMap { n: self.n, data: g },
            CubeMap { n: self.n, data: l },
        )
    }

    /// Per-texel luminance (Rec.709).
    pub fn luminance(&self) -> Vec<f32> {
        self.data.iter().map(|e| luminance(*e)).collect()
    }
}

/// Rec.709 luminance of linear RGB.
#[inline]
pub fn luminance(c: Vec3) -> f32 {
    0.2126 * c.x + 0.7152 * c.y + 0.0722 * c.z
}

/// World direction of equirect coordinates `(u, v)` in `[0, 1]^2` (spec convention).
#[inline]
pub fn equirect_direction(u: f32, v: f32) -> Vec3 {
    let phi = std::f32::consts::TAU * u;
    let theta = std::f32::consts::PI * v;
    Vec3::new(
        theta.sin() * phi.sin(),
        theta.cos(),
        -theta.sin() * phi.cos(),
    )
}

/// Equirect coordinates `(u, v)` of a unit world direction (inverse of
/// [`equirect_direction`]).
#[inline]
pub fn direction_to_equirect(d: Vec3) -> (f32, f32) {
    let theta = d.y.clamp(-1.0, 1.0).acos();
    let mut phi = d.x.atan2(-d.z);
    if phi < 0.0 {
        phi += std::f32::consts::TAU;
    }
    (phi / std::f32::consts::TAU, theta / std::f32::consts::PI)
}

/// Bilinear lookup in an equirect image: pixel centres at `(i + 0.5)/W`, wrapping in u,
/// clamped at the poles.
pub fn equirect_lookup(width: usize, height: usize, pixels: &[Vec3], d: Vec3) -> Vec3 {
    let (u, v) = direction_to_equirect(d);
    let x = u * width as f32 - 0.5;
    let y = (v * height as f32 - 0.5).clamp(0.0, height as f32 - 1.0);
    let x0 = x.floor();
    let y0 = y.floor();
    let fx = x - x0;
    let fy = y - y0;
    let xi0 = (x0 as isize).rem_euclid(width as isize) as usize;
    let xi1 = (xi0 + 1) % width;
    let yi0 = y0 as usize;
    let yi1 = (yi0 + 1).min(height - 1);
    let p = |xx: usize, yy: usize| pixels[yy * width + xx];
    (p(xi0, yi0) * (1.0 - fx) + p(xi1, yi0) * fx) * (1.0 - fy)
        + (p(xi0, yi1) * (1.0 - fx) + p(xi1, yi1) * fx) * fy
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bilinear_taps_reproduce_lookup() {
        let map = CubeMap::from_fn(8, |d| {
            Vec3::new(d.x.exp(), (2.0 * d.y).sin() + 2.0, d.z * d.z)
        });
        let mut rng = crate::synth::Rng::new(11);
        for _ in 0..2000 {
            let d = Vec3::new(rng.normal(), rng.normal(), rng.normal()).normalize();
            let mut acc = Vec3::ZERO;
            let mut wsum = 0.0;
            map.bilinear_taps(d, |k, w| {
                acc += map.data[k] * w;
                wsum += w;
            });
            let want = map.lookup(d);
            assert!(
                (acc - want).abs().max_element() < 1e-4,
                "{d}: {acc} vs {want}"
            );
            assert!((wsum - 1.0).abs() < 1e-4);
        }
    }
    use std::f32::consts::PI;

    #[test]
    fn solid_angles_sum_to_the_sphere() {
        for n in [1usize, 4, 32, 128] {
            let geo = CubeGeometry::new(n);
            let total: f64 = geo.solid_angle_sr.iter().map(|&w| w as f64).sum();
            assert!(
                (total - 4.0 * std::f64::consts::PI).abs() < 1e-4,
                "n={n}: {total}"
            );
        }
    }

    #[test]
    fn face_mapping_round_trips() {
        let geo = CubeGeometry::new(16);
        let map = CubeMap::new(16);
        for (k, d) in geo.direction.iter().enumerate() {
            assert_eq!(map.texel_of(*d), k);
        }
    }

    #[test]
    fn horizontal_cross_is_seamless() {
        // A smooth function of direction sampled into a cross: horizontally and vertically
        // adjacent cross pixels belonging to different faces must have close values.
        let f = |d: Vec3| Vec3::splat(d.x + 2.0 * d.y + 3.0 * d.z);
        let n = 32;
        let map = CubeMap::from_fn(n, f);
        let (w, h, img) = map.to_horizontal_cross();
        let step = 2.0 * 6.0f32.sqrt() * (PI / 2.0 / n as f32) * 1.5;
        // middle row: seams between columns
        for y in n..2 * n {
            for x in [n, 2 * n, 3 * n] {
                let a = img[y * w + x - 1].x;
                let b = img[y * w + x].x;
                assert!((a - b).abs() < step, "seam at x={x}, y={y}: {a} vs {b}");
            }
        }
        for x in n..2 * n {
            for y in [n, 2 * n] {
                let a = img[(y - 1) * w + x].x;
                let b = img[y * w + x].x;
                assert!((a - b).abs() < step, "seam at x={x}, y={y}: {a} vs {b}");
            }
        }
        let back = CubeMap::from_horizontal_cross(w, h, &img).unwrap();
        assert_eq!(back, map);
    }

    #[test]
    fn bilinear_lookup_is_continuous_across_seams() {
        let map = CubeMap::from_fn(16, |d| Vec3::splat(1.0 + d.x + 0.5 * d.y - 0.3 * d.z));
        // Walk along a great circle crossing several faces; successive samples must change
        // by at most the function's own change plus a small interpolation error.
        let mut prev = map.lookup(Vec3::X);
        for k in 1..2000 {
            let a = k as f32 * std::f32::consts::TAU / 2000.0;
            let d = Vec3::new(a.cos(), 0.3 * a.sin(), a.sin()).normalize();
            let v = map.lookup(d);
            assert!((v - prev).abs().max_element() < 0.02, "jump at {d:?}");
            prev = v;
        }
    }

    #[test]
    fn downsample_conserves_the_integral() {
        let map = CubeMap::from_fn(64, |d| {
            Vec3::new(
                (d.x * 9.0).sin().abs(),
                if d.y > 0.7 { 5.0 } else { 0.1 },
                d.z * d.z,
            )
        });
        let i0 = map.integral(&CubeGeometry::new(64));
        let mut m = map.clone();
        while m.n > 1 {
            m = m.downsample();
            let i = m.integral(&CubeGeometry::new(m.n));
            assert!(
                (i - i0).abs().max_element() < 1e-3 * i0.max_element(),
                "{i} vs {i0}"
            );
        }
    }

    #[test]
    fn equirect_round_trip_preserves_a_smooth_map_and_the_integral() {
        let (w, h) = (256usize, 128usize);
        let f = |d: Vec3| Vec3::new(1.0 + d.y, 1.0 + 0.5 * d.x, 2.0 - d.z);
        let px: Vec<Vec3> = (0..w * h)
            .map(|p| {
                let u = ((p % w) as f32 + 0.5) / w as f32;
                let v = ((p / w) as f32 + 0.5) / h as f32;
                f(equirect_direction(u, v))
            })
            .collect();
        let cube = CubeMap::from_equirect(w, h, &px, 32);
        let geo = CubeGeometry::new(32);
        for (d, e) in geo.direction.iter().zip(&cube.data) {
            assert!(
                (*e - f(*d)).abs().max_element() < 0.02,
                "{d:?}: {e} vs {}",
                f(*d)
            );
        }
        // Integral of (1 + d.y) over the sphere is 4 pi.
        let i = cube.integral(&geo);
        assert!((i.x - 4.0 * PI).abs() < 1e-2 * 4.0 * PI);
        let (_, _, back) = cube.to_equirect(w);
        for p in (0..w * h).step_by(97) {
            assert!((back[p] - px[p]).abs().max_element() < 0.03);
        }
    }

    #[test]
    fn equirect_convention_matches_the_spec() {
        // Top row is +Y, the centre column faces +Z, u = 0 faces -Z.
        assert!((equirect_direction(0.5, 0.0) - Vec3::Y).length() < 1e-6);
        assert!((equirect_direction(0.5, 0.5) - Vec3::Z).length() < 1e-6);
        assert!((equirect_direction(0.0, 0.5) + Vec3::Z).length() < 1e-6);
        assert!((equirect_direction(0.25, 0.5) - Vec3::X).length() < 1e-6);
        for &(u, v) in &[(0.1, 0.3), (0.6, 0.9), (0.99, 0.5)] {
            let (u2, v2) = direction_to_equirect(equirect_direction(u, v));
            assert!((u - u2).abs() < 1e-5 && (v - v2).abs() < 1e-5);
        }
    }

    #[test]
    fn shrinking_an_equirect_does_not_alias() {
        // A fine checker (64 cells around) averages to its mean when shrunk to 8 texels.
        let (w, h) = (512usize, 256usize);
        let px: Vec<Vec3> = (0..w * h)
            .map(|p| {
                let c = ((p % w) / 4 + (p / w) / 4) % 2;
                Vec3::splat(c as f32 * 2.0)
            })
            .collect();
        let cube = CubeMap::from_equirect(w, h, &px, 8);
        for e in &cube.data {
            assert!((e.x - 1.0).abs() < 0.15, "aliased texel {e}");
        }
    }

    #[test]
    fn blur_keeps_constants_and_widens_with_kernel() {
        let geo = CubeGeometry::new(32);
        let c = CubeMap::constant(32, Vec3::splat(2.0));
        let b = c.blur(&geo, 0.01);
        for e in &b.data {
            assert!((e.x - 2.0).abs() < 1e-4);
        }
        // Blur of a point-like spike: the blurred profile's second moment matches sigma^2
        // (for a 2D Gaussian, E[theta^2] = 2 sigma^2).
        let mut spike = CubeMap::new(64);
        let k = spike.texel_of(Vec3::new(0.3, 0.2, 1.0).normalize());
        spike.data[k] = Vec3::ONE;
        let geo = CubeGeometry::new(64);
        let axis = geo.direction[k];
        for kernel_sr in [0.01f32, 0.04] {
            let b = spike.blur(&geo, kernel_sr);
            let sigma2 = kernel_sr / std::f32::consts::TAU;
            let (mut m0, mut m2) = (0.0f64, 0.0f64);
            for (d, (e, w)) in geo
                .direction
                .iter()
                .zip(b.data.iter().zip(&geo.solid_angle_sr))
            {
                let th = d.dot(axis).clamp(-1.0, 1.0).acos() as f64;
                m0 += (e.x * w) as f64;
                m2 += (e.x * w) as f64 * th * th;
            }
            let measured = (m2 / m0) as f32 / 2.0;
            assert!(
                (measured - sigma2).abs() < 0.2 * sigma2,
                "kernel {kernel_sr}: sigma^2 {measured} vs {sigma2}"
            );
        }
    }

    #[test]
    fn gradient_and_laplacian_of_known_functions() {
        // E = d.z: |grad| on the sphere is sin(theta), the Laplacian is -2 cos(theta).
        let geo = CubeGeometry::new(64);
        let map = CubeMap::from_fn(64, |d| Vec3::splat(d.z));
        let (g, l) = map.gradient_and_laplacian(&geo);
        let (mut grad_err, mut lap_err) = (0.0f64, 0.0f64);
        for (k, d) in geo.direction.iter().enumerate() {
            let sin_t = (1.0 - d.z * d.z).max(0.0).sqrt();
            let (gk, lk) = (g.data[k].x, l.data[k].x);
            assert!((gk - sin_t).abs() < 0.05, "grad {gk} vs {sin_t} at {d:?}");
            // The shock filter needs the Laplacian's sign wherever it is not small.
            if d.z.abs() > 0.15 {
                assert_eq!(lk.signum(), (-d.z).signum(), "lap {lk} at {d:?}");
            }
            assert!(
                (lk + 2.0 * d.z).abs() < 0.5,
                "lap {lk} vs {} at {d:?}",
                -2.0 * d.z
            );
            grad_err += (gk - sin_t).abs() as f64;
            lap_err += (lk + 2.0 * d.z).abs() as f64;
        }
        let n = geo.len() as f64;
        assert!(grad_err / n < 0.01, "mean gradient error {}", grad_err / n);
        assert!(lap_err / n < 0.1, "mean Laplacian error {}", lap_err / n);
    }

    #[test]
    fn cone_enumeration_matches_brute_force() {
        let geo = CubeGeometry::new(32);
        let mut rng = 12345u64;
        let mut next = || {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            (rng >> 11) as f32 / (1u64 << 53) as f32
        };
        for _ in 0..200 {
            let axis =
                Vec3::new(next() * 2.0 - 1.0, next() * 2.0 - 1.0, next() * 2.0 - 1.0).normalize();
            let half = 0.02 + next() * 1.2;
            let mut fast = Vec::new();
            geo.for_each_in_cone(axis, half, |k| fast.push(k));
            fast.sort_unstable();
            let brute: Vec<usize> = (0..geo.len())
                .filter(|&k| geo.direction[k].dot(axis) >= half.cos())
                .collect();
            assert_eq!(fast, brute, "axis {axis:?} half {half}");
        }
    }
}
