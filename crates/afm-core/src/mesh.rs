//! Triangle meshes: loading (OBJ, glTF/GLB, PLY), validation, smooth normals and a few
//! analytic shapes used by tests and synthetic captures.
//!
//! Every attribute shares one index (`indices`), as a GPU vertex buffer would: a vertex on a
//! UV seam is stored once per UV. UVs follow the OBJ convention (origin at the bottom left,
//! v up), which is the convention of the spec's atlas (`shared/spec/formats.md`); glTF UVs
//! (v down) are flipped on load to match.

use std::f32::consts::PI;
use std::path::Path;

use glam::{Mat3, Mat4, Vec2, Vec3};

use crate::{Error, Result};

/// An indexed triangle mesh in object space (units of the file), one index for all attributes.
#[derive(Clone, Debug, PartialEq)]
pub struct Mesh {
    /// Vertex positions, object space.
    pub positions: Vec<Vec3>,
    /// Unit vertex normals, object space; always as long as `positions`.
    pub normals: Vec<Vec3>,
    /// Texture coordinates (OBJ convention: v up), as long as `positions` when present.
    pub uvs: Option<Vec<Vec2>>,
    /// Triangles as indices into the vertex arrays; counter-clockwise seen from outside where
    /// the source says so (nothing here depends on the winding).
    pub indices: Vec<[u32; 3]>,
}

impl Mesh {
    /// Loads a mesh by file extension: `.obj` (triangulated, attributes unified to one index),
    /// `.gltf`/`.glb` (every triangle primitive of every mesh instanced in the default scene,
    /// node transforms applied, merged into one mesh) or `.ply` (ascii or binary). Missing
    /// or invalid normals are replaced by smooth area-weighted ones.
    pub fn load(path: &Path) -> Result<Mesh> {
        // Checked first so that a missing file is an I/O error naming it, whatever the format.
        std::fs::metadata(path).map_err(|e| Error::io(path, e))?;
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .map(|e| e.to_ascii_lowercase())
            .unwrap_or_default();
        let (positions, normals, uvs, indices) = match ext.as_str() {
            "obj" => load_obj(path)?,
            "gltf" | "glb" => load_gltf(path)?,
            "ply" => load_ply(path)?,
            _ => {
                return Err(Error::format(
                    path,
                    format!("unknown mesh extension '{ext}' (expected .obj, .gltf, .glb or .ply)"),
                ))
            }
        };
        build(positions, normals, uvs, indices).map_err(|what| Error::format(path, what))
    }

    /// Builds a mesh from object-space arrays. Checks that there is at least one face, that
    /// indices are in range, that positions (and given normals/UVs) are finite and that
    /// attribute arrays are as long as `positions`. Where `normals` is `None`, or for each
    /// vertex whose given normal is zero or not finite, the smooth area-weighted normal is
    /// used; given normals are renormalised.
    pub fn from_parts(
        positions: Vec<Vec3>,
        normals: Option<Vec<Vec3>>,
        uvs: Option<Vec<Vec2>>,
        indices: Vec<[u32; 3]>,
    ) -> Result<Mesh> {
        build(positions, normals, uvs, indices).map_err(Error::invalid)
    }

    /// Replaces `normals` by smooth area-weighted vertex normals (sum of the unnormalised
    /// face cross products at each vertex). Vertices on no non-degenerate face get +Y.
    pub fn recompute_smooth_normals(&mut self) {
        self.normals = smooth_normals(&self.positions, &self.indices);
    }

    /// A UV sphere of `radius` centred at the origin, with `n_lat` rings from +Y to -Y
    /// (at least 2) and `n_lon` segments around (at least 3). The direction at polar angle
    /// theta (from +Y) and azimuth phi is `(sin theta sin phi, cos theta, -sin theta cos phi)`,
    /// as in the spec's environment maps; `u = phi / (2 pi)`, `v = 1 - theta / pi`. Seam and
    /// pole vertices are duplicated per UV (a pole vertex at the mid-longitude of its quad);
    /// normals are analytic; faces wind outward.
    pub fn uv_sphere(radius: f32, n_lat: u32, n_lon: u32) -> Mesh {
        let n_lat = n_lat.max(2);
        let n_lon = n_lon.max(3);
        let cols = n_lon + 1;
        let mut positions = Vec::with_capacity(((n_lat + 1) * cols) as usize);
        let mut normals = Vec::with_capacity(positions.capacity());
        let mut uvs = Vec::with_capacity(positions.capacity());
        for k in 0..=n_lat {
            let theta = PI * k as f32 / n_lat as f32;
            for l in 0..=n_lon {
                let phi = 2.0 * PI * l as f32 / n_lon as f32;
                let d = sphere_dir(theta, phi);
                positions.push(d * radius);
                normals.push(d);
                // A pole vertex serves the one quad to its right, so it sits at that quad's
                // mid-longitude in UV: the pole triangles then map symmetrically.
                let u = if k == 0 || k == n_lat {
                    ((l as f32 + 0.5) / n_lon as f32).min(1.0)
                } else {
                    l as f32 / n_lon as f32
                };
                uvs.push(Vec2::new(u, 1.0 - k as f32 / n_lat as f32));
            }
        }
        let mut indices = Vec::new();
        for k in 0..n_lat {
            for l in 0..n_lon {
                let a = k * cols + l;
                let b = a + cols;
                let c = b + 1;
                let d = a + 1;
                // At a pole the quad is a triangle: one face, using pole vertex `l`.
                if k == 0 {
                    indices.push([a, c, b]);
                } else if k == n_lat - 1 {
                    indices.push([a, d, b]);
                } else {
                    indices.push([a, d, c]);
                    indices.push([a, c, b]);
                }
            }
        }
        Mesh {
            positions,
            normals,
            uvs: Some(uvs),
            indices,
        }
    }

    /// A cylinder of `radius` around +Y, from `y = -height/2` to `+height/2`, with
    /// `n_around` segments (at least 3) and `n_height` rows (at least 1), optionally capped.
    /// Side UVs: u = phi / (2 pi) around (phi as in [`Mesh::uv_sphere`]), v along the height,
    /// in `[0.25, 1]` when capped (else `[0, 1]`); the caps are discs in the squares
    /// `[0, 0.25]^2` (top) and `[0.25, 0.5] x [0, 0.25]` (bottom), so no part of the atlas
    /// overlaps. Caps have their own vertices with flat normals +-Y.
    pub fn cylinder(radius: f32, height: f32, n_around: u32, n_height: u32, capped: bool) -> Mesh {
        let n_around = n_around.max(3);
        let n_height = n_height.max(1);
        let (v0, v_span) = if capped { (0.25, 0.75) } else { (0.0, 1.0) };
        let cols = n_around + 1;
        let mut positions = Vec::new();
        let mut normals = Vec::new();
        let mut uvs = Vec::new();
        for m in 0..=n_height {
            let t = m as f32 / n_height as f32;
            let y = (t - 0.5) * height;
            for l in 0..=n_around {
                let phi = 2.0 * PI * l as f32 / n_around as f32;
                let d = Vec3::new(phi.sin(), 0.0, -phi.cos());
                positions.push(d * radius + Vec3::new(0.0, y, 0.0));
                normals.push(d);
                uvs.push(Vec2::new(l as f32 / n_around as f32, v0 + v_span * t));
            }
        }
        let mut indices = Vec::new();
        for m in 0..n_height {
            for l in 0..n_around {
                let a = m * cols + l;
                let b = a + cols;
                indices.push([a, b, b + 1]);
                indices.push([a, b + 1, a + 1]);
            }
        }
        if capped {
            // Disc radius 0.11 in its 0.25-wide square keeps a margin of more than half a
            // texel to the neighbouring chart for atlases up to ~70 texels high.
            let caps = [
                (1.0f32, Vec2::new(0.125, 0.125)),
                (-1.0, Vec2::new(0.375, 0.125)),
            ];
            for (sign, centre_uv) in caps {
                let y = 0.5 * height * sign;
                let centre = positions.len() as u32;
                positions.push(Vec3::new(0.0, y, 0.0));
                normals.push(Vec3::Y * sign);
                uvs.push(centre_uv);
                for l in 0..n_around {
                    let phi = 2.0 * PI * l as f32 / n_around as f32;
                    positions.push(Vec3::new(radius * phi.sin(), y, -radius * phi.cos()));
                    normals.push(Vec3::Y * sign);
                    uvs.push(centre_uv + 0.11 * Vec2::new(phi.sin(), phi.cos() * sign));
                }
                for l in 0..n_around {
                    let p = centre + 1 + l;
                    let q = centre + 1 + (l + 1) % n_around;
                    // Outward winding: counter-clockwise seen from +Y on top, from -Y below.
                    if sign > 0.0 {
                        indices.push([centre, q, p]);
                    } else {
                        indices.push([centre, p, q]);
                    }
                }
            }
        }
        Mesh {
            positions,
            normals,
            uvs: Some(uvs),
            indices,
        }
    }

    /// A bounding sphere in object space: the centre of the axis-aligned bounding box and
    /// the largest distance from it to a vertex (not minimal, but cheap and deterministic).
    pub fn bounding_sphere(&self) -> (Vec3, f32) {
        if self.positions.is_empty() {
            return (Vec3::ZERO, 0.0);
        }
        let (lo, hi) = self.positions.iter().fold(
            (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY)),
            |(lo, hi), &p| (lo.min(p), hi.max(p)),
        );
        let centre = 0.5 * (lo + hi);
        let r2 = self
            .positions
            .iter()
            .map(|p| p.distance_squared(centre))
            .fold(0.0f32, f32::max);
        (centre, r2.sqrt())
    }

    /// The mesh with positions mapped by `m` and normals by the inverse transpose of its
    /// linear part, renormalised. A mirroring `m` (negative determinant) also reverses the
    /// winding of every triangle so that outward faces stay counter-clockwise.
    pub fn transformed(&self, m: Mat4) -> Mesh {
        let (normals, indices) = transform_attributes(&self.normals, &self.indices, m);
        Mesh {
            positions: self
                .positions
                .iter()
                .map(|&p| m.transform_point3(p))
                .collect(),
            normals,
            uvs: self.uvs.clone(),
            indices,
        }
    }
}

/// Unit direction at polar angle `theta` from +Y and azimuth `phi` (the spec's env-map frame).
fn sphere_dir(theta: f32, phi: f32) -> Vec3 {
    Vec3::new(
        theta.sin() * phi.sin(),
        theta.cos(),
        -theta.sin() * phi.cos(),
    )
}

fn transform_attributes(
    normals: &[Vec3],
    indices: &[[u32; 3]],
    m: Mat4,
) -> (Vec<Vec3>, Vec<[u32; 3]>) {
    let lin = Mat3::from_mat4(m);
    let nm = lin.inverse().transpose();
    let normals = normals
        .iter()
        .map(|&n| (nm * n).normalize_or(Vec3::Y))
        .collect();
    let indices = if lin.determinant() < 0.0 {
        indices.iter().map(|&[a, b, c]| [a, c, b]).collect()
    } else {
        indices.to_vec()
    };
    (normals, indices)
}

/// Area-weighted smooth normals: the unnormalised cross product of a face is twice its area
/// times its unit normal, so summing it weights each face by area.
fn smooth_normals(positions: &[Vec3], indices: &[[u32; 3]]) -> Vec<Vec3> {
    let mut acc = vec![Vec3::ZERO; positions.len()];
    for t in indices {
        let [a, b, c] = t.map(|i| i as usize);
        let n = (positions[b] - positions[a]).cross(positions[c] - positions[a]);
        if n.is_finite() {
            acc[a] += n;
            acc[b] += n;
            acc[c] += n;
        }
    }
    acc.into_iter().map(|n| n.normalize_or(Vec3::Y)).collect()
}

type Parts = (
    Vec<Vec3>,
    Option<Vec<Vec3>>,
    Option<Vec<Vec2>>,
    Vec<[u32; 3]>,
);

/// Validation shared by `from_parts` and `load`; the message is wrapped with the file name
/// by the caller where there is one.
fn build(
    positions: Vec<Vec3>,
    normals: Option<Vec<Vec3>>,
    uvs: Option<Vec<Vec2>>,
    indices: Vec<[u32; 3]>,
) -> std::result::Result<Mesh, String> {
    let n = positions.len();
    if indices.is_empty() {
        return Err(format!("mesh has no faces ({n} vertices, 0 triangles)"));
    }
    if let Some(i) = positions.iter().position(|p| !p.is_finite()) {
        return Err(format!(
            "vertex {i} has a non-finite position {:?} (NaN or infinity)",
            positions[i]
        ));
    }
    for (f, t) in indices.iter().enumerate() {
        if let Some(&bad) = t.iter().find(|&&i| i as usize >= n) {
            return Err(format!(
                "face {f} uses vertex index {bad}, out of range for {n} vertices"
            ));
        }
    }
    if let Some(uv) = &uvs {
        if uv.len() != n {
            return Err(format!("{} UVs for {n} vertices", uv.len()));
        }
        if let Some(i) = uv.iter().position(|t| !t.is_finite()) {
            return Err(format!("vertex {i} has a non-finite UV {:?}", uv[i]));
        }
    }
    if let Some(nr) = &normals {
        if nr.len() != n {
            return Err(format!("{} normals for {n} vertices", nr.len()));
        }
    }
    let normals = match normals {
        None => smooth_normals(&positions, &indices),
        Some(given) => {
            let bad = |v: &Vec3| !v.is_finite() || v.length_squared() < 1e-24;
            if given.iter().any(bad) {
                let smooth = smooth_normals(&positions, &indices);
                given
                    .iter()
                    .zip(smooth)
                    .map(|(g, s)| if bad(g) { s } else { g.normalize() })
                    .collect()
            } else {
                given.into_iter().map(Vec3::normalize).collect()
            }
        }
    };
    Ok(Mesh {
        positions,
        normals,
        uvs,
        indices,
    })
}

/// Appends one part (with its own 0-based indices) to the merged arrays. UVs survive only if
/// every part has them; normals are kept where given and marked zero (recomputed) elsewhere.
#[derive(Default)]
struct Merger {
    positions: Vec<Vec3>,
    normals: Vec<Vec3>,
    any_normals: bool,
    uvs: Vec<Vec2>,
    all_uvs: bool,
    indices: Vec<[u32; 3]>,
    parts: usize,
}

impl Merger {
    fn push(
        &mut self,
        positions: Vec<Vec3>,
        normals: Option<Vec<Vec3>>,
        uvs: Option<Vec<Vec2>>,
        indices: impl IntoIterator<Item = [u32; 3]>,
    ) {
        let base = self.positions.len() as u32;
        let n = positions.len();
        self.all_uvs =
            (self.parts == 0 || self.all_uvs) && uvs.as_ref().is_some_and(|u| u.len() == n);
        match normals {
            Some(nr) if nr.len() == n => {
                self.any_normals = true;
                self.normals.extend(nr);
            }
            _ => self.normals.extend(std::iter::repeat_n(Vec3::ZERO, n)),
        }
        match uvs {
            Some(uv) if uv.len() == n => self.uvs.extend(uv),
            _ => self.uvs.extend(std::iter::repeat_n(Vec2::ZERO, n)),
        }
        self.positions.extend(positions);
        // Offsets saturate so that an out-of-range index stays out of range for validation.
        self.indices.extend(
            indices
                .into_iter()
                .map(|t| t.map(|i| i.saturating_add(base))),
        );
        self.parts += 1;
    }

    fn finish(self) -> Parts {
        (
            self.positions,
            self.any_normals.then_some(self.normals),
            (self.all_uvs && self.parts > 0).then_some(self.uvs),
            self.indices,
        )
    }
}

fn load_obj(path: &Path) -> Result<Parts> {
    let opts = tobj::LoadOptions {
        triangulate: true,
        single_index: true,
        ignore_points: true,
        ignore_lines: true,
    };
    // Materials are irrelevant here; a missing .mtl must not fail the load.
    let (models, _materials) = tobj::load_obj(path, &opts)
        .map_err(|e| Error::format(path, format!("cannot parse OBJ: {e}")))?;
    let mut merger = Merger::default();
    for model in models {
        let m = model.mesh;
        let positions: Vec<Vec3> = m
            .positions
            .chunks_exact(3)
            .map(|c| Vec3::new(c[0], c[1], c[2]))
            .collect();
        let normals = (!m.normals.is_empty()).then(|| {
            m.normals
                .chunks_exact(3)
                .map(|c| Vec3::new(c[0], c[1], c[2]))
                .collect()
        });
        let uvs = (!m.texcoords.is_empty()).then(|| {
            m.texcoords
                .chunks_exact(2)
                .map(|c| Vec2::new(c[0], c[1]))
                .collect()
        });
        let tris: Vec<[u32; 3]> = m
            .indices
            .chunks_exact(3)
            .map(|c| [c[0], c[1], c[2]])
            .collect();
        merger.push(positions, normals, uvs, tris);
    }
    Ok(merger.finish())
}

fn load_gltf(path: &Path) -> Result<Parts> {
    let gerr = |e: gltf::Error| Error::format(path, format!("cannot read glTF: {e}"));
    let gltf::Gltf { document, blob } = gltf::Gltf::open(path).map_err(gerr)?;
    // Buffers only: images are not needed and their decoders are not compiled in.
    let buffers = gltf::import_buffers(&document, path.parent(), blob).map_err(gerr)?;
    let mut merger = Merger::default();
    let mut add_mesh = |mesh: gltf::Mesh, m: Mat4| -> Result<()> {
        for prim in mesh.primitives() {
            let reader = prim.reader(|b| buffers.get(b.index()).map(|d| &d.0[..]));
            let Some(pos) = reader.read_positions() else {
                continue;
            };
            let positions: Vec<Vec3> = pos.map(|p| m.transform_point3(Vec3::from(p))).collect();
            let n = positions.len() as u32;
            let idx: Vec<u32> = match reader.read_indices() {
                Some(i) => i.into_u32().collect(),
                None => (0..n).collect(),
            };
            let tris: Vec<[u32; 3]> = match prim.mode() {
                gltf::mesh::Mode::Triangles => {
                    idx.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
                }
                gltf::mesh::Mode::TriangleStrip => (2..idx.len())
                    .map(|k| {
                        // Every other strip triangle is flipped to keep a consistent winding.
                        if k % 2 == 0 {
                            [idx[k - 2], idx[k - 1], idx[k]]
                        } else {
                            [idx[k - 1], idx[k - 2], idx[k]]
                        }
                    })
                    .collect(),
                gltf::mesh::Mode::TriangleFan => (2..idx.len())
                    .map(|k| [idx[0], idx[k - 1], idx[k]])
                    .collect(),
                _ => continue, // points and lines have no surface
            };
            let normals: Option<Vec<Vec3>> =
                reader.read_normals().map(|it| it.map(Vec3::from).collect());
            let (normals, tris) = match normals {
                Some(nr) => {
                    let (nr, t) = transform_attributes(&nr, &tris, m);
                    (Some(nr), t)
                }
                None => (None, transform_attributes(&[], &tris, m).1),
            };
            // glTF puts the UV origin at the top left; the atlas (and OBJ) at the bottom left.
            let uvs = reader
                .read_tex_coords(0)
                .map(|t| t.into_f32().map(|[u, v]| Vec2::new(u, 1.0 - v)).collect());
            merger.push(positions, normals, uvs, tris);
        }
        Ok(())
    };
    fn walk(
        node: gltf::Node,
        parent: Mat4,
        f: &mut dyn FnMut(gltf::Mesh, Mat4) -> Result<()>,
    ) -> Result<()> {
        let m = parent * Mat4::from_cols_array_2d(&node.transform().matrix());
        if let Some(mesh) = node.mesh() {
            f(mesh, m)?;
        }
        for child in node.children() {
            walk(child, m, f)?;
        }
        Ok(())
    }
    match document
        .default_scene()
        .or_else(|| document.scenes().next())
    {
        Some(scene) => {
            for node in scene.nodes() {
                walk(node, Mat4::IDENTITY, &mut add_mesh)?;
            }
        }
        // A file with meshes but no scene: take the meshes as they are.
        None => {
            for mesh in document.meshes() {
                add_mesh(mesh, Mat4::IDENTITY)?;
            }
        }
    }
    Ok(merger.finish())
}

// ---------------------------------------------------------------------------------------
// PLY

#[derive(Clone, Copy, Debug)]
enum PlyType {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl PlyType {
    fn parse(s: &str) -> Option<PlyType> {
        Some(match s {
            "char" | "int8" => PlyType::I8,
            "uchar" | "uint8" => PlyType::U8,
            "short" | "int16" => PlyType::I16,
            "ushort" | "uint16" => PlyType::U16,
            "int" | "int32" => PlyType::I32,
            "uint" | "uint32" => PlyType::U32,
            "float" | "float32" => PlyType::F32,
            "double" | "float64" => PlyType::F64,
            _ => return None,
        })
    }
    fn size(self) -> usize {
        match self {
            PlyType::I8 | PlyType::U8 => 1,
            PlyType::I16 | PlyType::U16 => 2,
            PlyType::I32 | PlyType::U32 | PlyType::F32 => 4,
            PlyType::F64 => 8,
        }
    }
}

#[derive(Debug)]
struct PlyProperty {
    name: String,
    /// `Some(count type)` for a list property.
    list: Option<PlyType>,
    ty: PlyType,
}

#[derive(Debug)]
struct PlyElement {
    name: String,
    count: usize,
    props: Vec<PlyProperty>,
}

#[derive(Clone, Copy, PartialEq)]
enum PlyFormat {
    Ascii,
    BinaryLe,
    BinaryBe,
}

/// The body of a PLY file as a stream of numbers, whatever its encoding.
enum PlyBody<'a> {
    Ascii(std::str::SplitAsciiWhitespace<'a>),
    Binary {
        data: &'a [u8],
        pos: usize,
        big_endian: bool,
    },
}

impl PlyBody<'_> {
    /// Reads one value as f64 (exact for every PLY integer type).
    fn read(&mut self, ty: PlyType) -> std::result::Result<f64, String> {
        match self {
            PlyBody::Ascii(tokens) => {
                let tok = tokens.next().ok_or("unexpected end of data")?;
                tok.parse::<f64>()
                    .map_err(|_| format!("'{tok}' is not a number"))
            }
            PlyBody::Binary {
                data,
                pos,
                big_endian,
            } => {
                let n = ty.size();
                let bytes = data.get(*pos..*pos + n).ok_or("unexpected end of data")?;
                *pos += n;
                let mut b = [0u8; 8];
                b[..n].copy_from_slice(bytes);
                if *big_endian {
                    b[..n].reverse();
                }
                Ok(match ty {
                    PlyType::I8 => i8::from_le_bytes([b[0]]) as f64,
                    PlyType::U8 => b[0] as f64,
                    PlyType::I16 => i16::from_le_bytes([b[0], b[1]]) as f64,
                    PlyType::U16 => u16::from_le_bytes([b[0], b[1]]) as f64,
                    PlyType::I32 => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                    PlyType::U32 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                    PlyType::F32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                    PlyType::F64 => f64::from_le_bytes(b),
                })
            }
        }
    }
}

fn load_ply(path: &Path) -> Result<Parts> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    parse_ply(&bytes).map_err(|what| Error::format(path, what))
}

fn parse_ply(bytes: &[u8]) -> std::result::Result<Parts, String> {
    const END: &[u8] = b"end_header";
    if !bytes.starts_with(b"ply") {
        return Err("malformed PLY header: the file does not start with 'ply'".into());
    }
    let end = bytes
        .windows(END.len())
        .position(|w| w == END)
        .ok_or("malformed PLY header: no 'end_header' line")?;
    // The body starts after the end_header line's terminator (LF or CRLF).
    let mut body_start = end + END.len();
    while body_start < bytes.len() && bytes[body_start] != b'\n' {
        body_start += 1;
    }
    body_start = (body_start + 1).min(bytes.len());
    let header =
        std::str::from_utf8(&bytes[..end]).map_err(|_| "malformed PLY header: not ASCII text")?;
    let mut lines = header.lines().map(str::trim).filter(|l| !l.is_empty());
    if lines.next() != Some("ply") {
        return Err("malformed PLY header: the file does not start with 'ply'".into());
    }
    let mut format = None;
    let mut elements: Vec<PlyElement> = Vec::new();
    for line in lines {
        let words: Vec<&str> = line.split_whitespace().collect();
        match words[0] {
            "comment" | "obj_info" => {}
            "format" => {
                format = Some(match words.get(1).copied() {
                    Some("ascii") => PlyFormat::Ascii,
                    Some("binary_little_endian") => PlyFormat::BinaryLe,
                    Some("binary_big_endian") => PlyFormat::BinaryBe,
                    other => {
                        return Err(format!(
                            "malformed PLY header: unknown format {other:?} (expected ascii, \
                             binary_little_endian or binary_big_endian)"
                        ))
                    }
                })
            }
            "element" => {
                let (Some(name), Some(count)) = (words.get(1), words.get(2)) else {
                    return Err(format!("malformed PLY header line '{line}'"));
                };
                let count = count
                    .parse()
                    .map_err(|_| format!("malformed PLY header: bad element count in '{line}'"))?;
                elements.push(PlyElement {
                    name: name.to_string(),
                    count,
                    props: Vec::new(),
                });
            }
            "property" => {
                let el = elements.last_mut().ok_or_else(|| {
                    format!("malformed PLY header: property before any element: '{line}'")
                })?;
                let bad_type = || format!("malformed PLY header: unknown type in '{line}'");
                let prop = if words.get(1) == Some(&"list") {
                    if words.len() != 5 {
                        return Err(format!("malformed PLY header line '{line}'"));
                    }
                    PlyProperty {
                        name: words[4].to_string(),
                        list: Some(PlyType::parse(words[2]).ok_or_else(bad_type)?),
                        ty: PlyType::parse(words[3]).ok_or_else(bad_type)?,
                    }
                } else {
                    if words.len() != 3 {
                        return Err(format!("malformed PLY header line '{line}'"));
                    }
                    PlyProperty {
                        name: words[2].to_string(),
                        list: None,
                        ty: PlyType::parse(words[1]).ok_or_else(bad_type)?,
                    }
                };
                el.props.push(prop);
            }
            _ => return Err(format!("malformed PLY header: unexpected line '{line}'")),
        }
    }
    let format = format.ok_or("malformed PLY header: no 'format' line")?;
    let data = &bytes[body_start..];
    let mut body = match format {
        PlyFormat::Ascii => PlyBody::Ascii(
            std::str::from_utf8(data)
                .map_err(|_| "ascii PLY body is not text")?
                .split_ascii_whitespace(),
        ),
        _ => PlyBody::Binary {
            data,
            pos: 0,
            big_endian: format == PlyFormat::BinaryBe,
        },
    };

    let mut positions = Vec::new();
    let mut normals = Vec::new();
    let mut uvs = Vec::new();
    let mut indices = Vec::new();
    let mut has_normals = false;
    let mut has_uvs = false;
    let mut saw_vertex = false;
    for el in &elements {
        let find = |names: &[&str]| {
            el.props
                .iter()
                .position(|p| p.list.is_none() && names.contains(&p.name.as_str()))
        };
        let mut row = vec![0.0f64; el.props.len()];
        match el.name.as_str() {
            "vertex" => {
                saw_vertex = true;
                let xyz = [find(&["x"]), find(&["y"]), find(&["z"])];
                let [Some(x), Some(y), Some(z)] = xyz else {
                    return Err("PLY vertex element lacks an x, y or z property".into());
                };
                let nxyz = [find(&["nx"]), find(&["ny"]), find(&["nz"])];
                let uv = [
                    find(&["u", "s", "texture_u", "texture_s"]),
                    find(&["v", "t", "texture_v", "texture_t"]),
                ];
                has_normals = nxyz.iter().all(Option::is_some);
                has_uvs = uv.iter().all(Option::is_some);
                for r in 0..el.count {
                    for (k, p) in el.props.iter().enumerate() {
                        row[k] = read_prop(&mut body, p)
                            .map_err(|e| format!("{e} in PLY vertex {r}"))?;
                    }
                    positions.push(Vec3::new(row[x] as f32, row[y] as f32, row[z] as f32));
                    if let [Some(a), Some(b), Some(c)] = nxyz {
                        normals.push(Vec3::new(row[a] as f32, row[b] as f32, row[c] as f32));
                    }
                    if let [Some(a), Some(b)] = uv {
                        uvs.push(Vec2::new(row[a] as f32, row[b] as f32));
                    }
                }
            }
            "face" => {
                let list = el.props.iter().position(|p| {
                    p.list.is_some() && (p.name == "vertex_indices" || p.name == "vertex_index")
                });
                let Some(list) = list else {
                    return Err("PLY face element lacks a vertex_indices list".into());
                };
                let mut poly: Vec<u32> = Vec::new();
                for r in 0..el.count {
                    for (k, p) in el.props.iter().enumerate() {
                        if k == list {
                            poly.clear();
                            let n = body
                                .read(p.list.unwrap_or(PlyType::U8))
                                .map_err(|e| format!("{e} in PLY face {r}"))?;
                            for _ in 0..n as usize {
                                let i = body
                                    .read(p.ty)
                                    .map_err(|e| format!("{e} in PLY face {r}"))?;
                                if i < 0.0 || i.fract() != 0.0 || i >= u32::MAX as f64 {
                                    return Err(format!(
                                        "PLY face {r} has an invalid vertex index {i}"
                                    ));
                                }
                                poly.push(i as u32);
                            }
                        } else {
                            read_prop(&mut body, p).map_err(|e| format!("{e} in PLY face {r}"))?;
                        }
                    }
                    // Polygons become fans around their first vertex (exact for convex ones).
                    for k in 2..poly.len() {
                        indices.push([poly[0], poly[k - 1], poly[k]]);
                    }
                }
            }
            _ => {
                // Other elements (edges, materials, ...) are read past and ignored.
                for r in 0..el.count {
                    for p in &el.props {
                        read_prop(&mut body, p)
                            .map_err(|e| format!("{e} in PLY element '{}' {r}", el.name))?;
                    }
                }
            }
        }
    }
    if !saw_vertex {
        return Err("PLY file has no vertex element".into());
    }
    Ok((
        positions,
        has_normals.then_some(normals),
        has_uvs.then_some(uvs),
        indices,
    ))
}

/// Reads one property; a list's items are skipped and 0 returned.
fn read_prop(body: &mut PlyBody, p: &PlyProperty) -> std::result::Result<f64, String> {
    match p.list {
        None => body.read(p.ty),
        Some(count_ty) => {
            let n = body.read(count_ty)?;
            for _ in 0..n as usize {
                body.read(p.ty)?;
            }
            Ok(0.0)
        }
    }
}

impl Mesh {
    /// Writes the mesh as a Wavefront OBJ file, atomically: `v` (and `vt` where the mesh has
    /// UVs, OBJ convention v up) and `vn` lines, one per vertex, and faces that use the same
    /// 1-based index for every attribute (`f a/a/a`, or `f a//a` without UVs). Coordinates
    /// are written with the shortest decimal that reads back to the same `f32`, so
    /// [`Mesh::load`] returns the same triangles with the same attributes; it may renumber
    /// the vertices (the OBJ loader numbers them in order of first use by a face and drops
    /// unused ones), so write, then load, where vertex indices must match the file.
    pub fn write_obj(&self, path: &Path) -> Result<()> {
        use std::fmt::Write as _;
        let mut s = String::with_capacity(self.positions.len() * 96 + self.indices.len() * 40);
        s.push_str("# written by afm\n");
        // Writing into a String cannot fail.
        for p in &self.positions {
            let _ = writeln!(s, "v {} {} {}", p.x, p.y, p.z);
        }
        if let Some(uvs) = &self.uvs {
            for t in uvs {
                let _ = writeln!(s, "vt {} {}", t.x, t.y);
            }
        }
        for n in &self.normals {
            let _ = writeln!(s, "vn {} {} {}", n.x, n.y, n.z);
        }
        let with_uv = self.uvs.is_some();
        for t in &self.indices {
            let [a, b, c] = t.map(|i| i as u64 + 1);
            let _ = if with_uv {
                writeln!(s, "f {a}/{a}/{a} {b}/{b}/{b} {c}/{c}/{c}")
            } else {
                writeln!(s, "f {a}//{a} {b}//{b} {c}//{c}")
            };
        }
        crate::io::atomic_write(path, s.as_bytes())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    fn write_temp(suffix: &str, bytes: &[u8]) -> tempfile::NamedTempFile {
        let mut f = tempfile::Builder::new().suffix(suffix).tempfile().unwrap();
        f.write_all(bytes).unwrap();
        f.flush().unwrap();
        f
    }

    /// Directory of the shared test meshes, or `None` (tests then skip).
    fn shared_meshes() -> Option<std::path::PathBuf> {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/meshes");
        if dir.is_dir() {
            Some(dir)
        } else {
            println!("skipping: {} not found", dir.display());
            None
        }
    }

    fn outward(mesh: &Mesh, centre_of: impl Fn(Vec3) -> Vec3) {
        for t in &mesh.indices {
            let [a, b, c] = t.map(|i| mesh.positions[i as usize]);
            let n = (b - a).cross(c - a);
            assert!(n.length() > 0.0, "degenerate face {t:?}");
            let centroid = (a + b + c) / 3.0;
            assert!(
                n.dot(centroid - centre_of(centroid)) > 0.0,
                "face {t:?} winds inward"
            );
        }
    }

    #[test]
    fn obj_round_trip_with_uvs_and_quads() {
        let obj = b"# a unit quad split by the loader, plus a triangle\n\
            v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 0 1\n\
            vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nvt 0.5 0.5\n\
            f 1/1 2/2 3/3 4/4\nf 1/1 2/2 5/5\n";
        let f = write_temp(".obj", obj);
        let m = Mesh::load(f.path()).unwrap();
        assert_eq!(m.indices.len(), 3);
        let uvs = m.uvs.as_ref().expect("uvs");
        assert_eq!(uvs.len(), m.positions.len());
        // Each vertex keeps the UV it was given: position (x, y, 0) had UV (x, y) here.
        for (p, t) in m.positions.iter().zip(uvs) {
            if p.z == 0.0 {
                assert_eq!(Vec2::new(p.x, p.y), *t);
            } else {
                assert_eq!(*t, Vec2::splat(0.5));
            }
        }
        // Quad area 1 (in the z = 0 plane) plus triangle area 0.5.
        let area: f32 = m
            .indices
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|i| m.positions[i as usize]);
                0.5 * (b - a).cross(c - a).length()
            })
            .sum();
        assert!((area - 1.5).abs() < 1e-6);
        for n in &m.normals {
            assert!((n.length() - 1.0).abs() < 1e-5);
        }
    }

    #[test]
    fn obj_without_uvs_has_none() {
        let f = write_temp(".obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n");
        let m = Mesh::load(f.path()).unwrap();
        assert!(m.uvs.is_none());
        // Smooth normal of a single counter-clockwise triangle in z = 0 is +Z.
        for n in &m.normals {
            assert!((*n - Vec3::Z).length() < 1e-6);
        }
    }

    const PLY_ASCII: &str = "ply\nformat ascii 1.0\ncomment hand written\n\
        element vertex 5\nproperty float x\nproperty float y\nproperty float z\n\
        property float nx\nproperty float ny\nproperty float nz\n\
        property float s\nproperty float t\n\
        element face 2\nproperty list uchar int vertex_indices\n\
        element edge 1\nproperty int vertex1\nproperty int vertex2\n\
        end_header\n\
        0 0 0 0 0 2 0 0\n1 0 0 0 0 1 1 0\n1 1 0 0 0 1 1 1\n0 1 0 0 0 1 0 1\n\
        0 0 1 0 0 0 0.5 0.5\n\
        4 0 1 2 3\n3 0 1 4\n0 1\n";

    #[test]
    fn ply_ascii_with_quad_normals_and_st() {
        let f = write_temp(".ply", PLY_ASCII.as_bytes());
        let m = Mesh::load(f.path()).unwrap();
        assert_eq!(m.positions.len(), 5);
        assert_eq!(m.indices, vec![[0, 1, 2], [0, 2, 3], [0, 1, 4]]);
        assert_eq!(m.positions[2], Vec3::new(1.0, 1.0, 0.0));
        assert_eq!(m.uvs.as_ref().unwrap()[2], Vec2::new(1.0, 1.0));
        // Given normals are renormalised; the zero one is replaced by the smooth normal,
        // which for vertex 4 (only on the triangle in the y = 0 plane) is -Y.
        assert!((m.normals[0] - Vec3::Z).length() < 1e-6);
        assert!((m.normals[4] - Vec3::NEG_Y).length() < 1e-6);
    }

    /// The same mesh as `PLY_ASCII`, in binary, with unusual property and index types.
    fn ply_binary(big_endian: bool) -> Vec<u8> {
        let header = if big_endian {
            "binary_big_endian"
        } else {
            "binary_little_endian"
        };
        let mut b = format!("ply\r\nformat {header} 1.0\r\n").into_bytes();
        // Appends a value's bytes in the file's byte order.
        let put = |b: &mut Vec<u8>, le: &[u8]| {
            let start = b.len();
            b.extend_from_slice(le);
            if big_endian {
                b[start..].reverse();
            }
        };
        b.extend_from_slice(
            b"\
            element vertex 5\r\nproperty double x\r\nproperty float y\r\nproperty float z\r\n\
            property uchar red\r\nproperty float texture_u\r\nproperty float texture_v\r\n\
            element face 2\r\nproperty uchar flags\r\nproperty list ushort uint vertex_index\r\n\
            end_header\r\n",
        );
        let verts: [[f64; 5]; 5] = [
            [0.0, 0.0, 0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0, 1.0, 0.0],
            [1.0, 1.0, 0.0, 1.0, 1.0],
            [0.0, 1.0, 0.0, 0.0, 1.0],
            [0.0, 0.0, 1.0, 0.5, 0.5],
        ];
        for v in verts {
            put(&mut b, &v[0].to_le_bytes());
            put(&mut b, &(v[1] as f32).to_le_bytes());
            put(&mut b, &(v[2] as f32).to_le_bytes());
            b.push(200);
            put(&mut b, &(v[3] as f32).to_le_bytes());
            put(&mut b, &(v[4] as f32).to_le_bytes());
        }
        for face in [&[0u32, 1, 2, 3][..], &[0, 1, 4]] {
            b.push(7);
            put(&mut b, &(face.len() as u16).to_le_bytes());
            for i in face {
                put(&mut b, &i.to_le_bytes());
            }
        }
        b
    }

    #[test]
    fn ply_binary_matches_ascii() {
        let be = Mesh::load(write_temp(".ply", &ply_binary(true)).path()).unwrap();
        let f = write_temp(".ply", &ply_binary(false));
        let m = Mesh::load(f.path()).unwrap();
        let a = Mesh::load(write_temp(".ply", PLY_ASCII.as_bytes()).path()).unwrap();
        assert_eq!(m.positions, a.positions);
        assert_eq!(m.indices, a.indices);
        assert_eq!(m.uvs, a.uvs);
        // No normals in the file: smooth ones, unit length.
        for n in &m.normals {
            assert!((n.length() - 1.0).abs() < 1e-5);
        }
        assert_eq!(be, m);
    }

    #[test]
    fn ply_truncated_binary_and_bad_header_are_errors() {
        let mut b = ply_binary(false);
        b.truncate(b.len() - 3);
        let f = write_temp(".ply", &b);
        let e = Mesh::load(f.path()).unwrap_err().to_string();
        println!("{e}");
        assert!(e.contains(&f.path().display().to_string()), "{e}");
        assert!(e.contains("end of data"), "{e}");
        let f = write_temp(
            ".ply",
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty flt x\nend_header\n",
        );
        let e = Mesh::load(f.path()).unwrap_err().to_string();
        println!("{e}");
        assert!(e.contains("malformed PLY header"), "{e}");
        let f = write_temp(".ply", b"not a ply\n");
        let e = Mesh::load(f.path()).unwrap_err().to_string();
        println!("{e}");
        assert!(e.contains("malformed PLY header"), "{e}");
    }

    #[test]
    fn load_errors_name_the_file_and_the_problem() {
        let missing = Path::new("/nonexistent/dir/mesh.obj");
        let e = Mesh::load(missing).unwrap_err().to_string();
        assert!(e.contains("/nonexistent/dir/mesh.obj"), "{e}");

        let f = write_temp(".obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\n");
        let e = Mesh::load(f.path()).unwrap_err().to_string();
        println!("{e}");
        assert!(
            e.contains(&f.path().display().to_string()) && e.contains("no faces"),
            "{e}"
        );

        let ply = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n\
            property float y\nproperty float z\nelement face 1\n\
            property list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n";
        let f = write_temp(".ply", ply.as_bytes());
        let e = Mesh::load(f.path()).unwrap_err().to_string();
        println!("{e}");
        assert!(e.contains(&f.path().display().to_string()), "{e}");
        assert!(e.contains("out of range") && e.contains('7'), "{e}");

        let ply = ply.replace("1 0 0\n0 1 0\n3 0 1 7", "nan 0 0\n0 1 0\n3 0 1 2");
        let f = write_temp(".ply", ply.as_bytes());
        let e = Mesh::load(f.path()).unwrap_err().to_string();
        println!("{e}");
        assert!(e.contains("non-finite"), "{e}");

        let f = write_temp(".obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n");
        let e = Mesh::load(f.path()).unwrap_err().to_string();
        println!("{e}");
        assert!(e.contains(&f.path().display().to_string()), "{e}");

        let f = write_temp(".stl", b"solid x\n");
        let e = Mesh::load(f.path()).unwrap_err().to_string();
        println!("{e}");
        assert!(
            e.contains(&f.path().display().to_string()) && e.contains("unknown mesh extension"),
            "{e}"
        );
    }

    #[test]
    fn from_parts_validates() {
        let p = vec![Vec3::ZERO, Vec3::X, Vec3::Y];
        assert!(Mesh::from_parts(p.clone(), None, None, vec![]).is_err());
        assert!(Mesh::from_parts(p.clone(), None, None, vec![[0, 1, 3]]).is_err());
        assert!(Mesh::from_parts(p.clone(), Some(vec![Vec3::Z]), None, vec![[0, 1, 2]]).is_err());
        assert!(
            Mesh::from_parts(p.clone(), None, Some(vec![Vec2::ZERO; 2]), vec![[0, 1, 2]]).is_err()
        );
        let m = Mesh::from_parts(
            p,
            Some(vec![
                Vec3::new(0.0, 0.0, 3.0),
                Vec3::ZERO,
                Vec3::splat(f32::NAN),
            ]),
            None,
            vec![[0, 1, 2]],
        )
        .unwrap();
        assert_eq!(m.normals, vec![Vec3::Z; 3]);
    }

    #[test]
    fn uv_sphere_normals_positions_and_uvs() {
        let r = 2.5;
        let mut m = Mesh::uv_sphere(r, 24, 48);
        outward(&m, |_| Vec3::ZERO);
        let uvs = m.uvs.clone().unwrap();
        for ((p, n), t) in m.positions.iter().zip(&m.normals).zip(&uvs) {
            assert!((p.length() - r).abs() < 1e-5);
            assert!((*n - *p / r).length() < 1e-5);
            // v = 1 - theta / pi with cos theta = y / r.
            let theta = (p.y / r).clamp(-1.0, 1.0).acos();
            assert!((t.y - (1.0 - theta / PI)).abs() < 1e-4, "{t:?} at {p:?}");
            if theta > 1e-3 && theta < PI - 1e-3 {
                // phi from the spec's direction formula: x = sin(theta) sin(phi), z = -sin(theta) cos(phi).
                let phi = p.x.atan2(-p.z).rem_euclid(2.0 * PI);
                let u = phi / (2.0 * PI);
                let du = (t.x - u).abs();
                assert!(du < 1e-4 || (du - 1.0).abs() < 1e-4, "{t:?} at {p:?}");
            }
        }
        // Smooth normals of the tessellation approximate the analytic ones.
        let analytic = m.normals.clone();
        m.recompute_smooth_normals();
        for (p, (a, s)) in m.positions.iter().zip(analytic.iter().zip(&m.normals)) {
            // The seam and poles are split, so their vertices see only part of the ring.
            let pole = p.y.abs() > 0.999 * r;
            if !pole {
                assert!(a.dot(*s) > 0.99, "{a:?} vs {s:?}");
            }
        }
        let (c, rad) = m.bounding_sphere();
        assert!(c.length() < 1e-5 && (rad - r).abs() < 1e-5);
    }

    #[test]
    fn cylinder_shape_and_atlas_regions() {
        let (r, h) = (0.5, 2.0);
        let m = Mesh::cylinder(r, h, 32, 4, true);
        outward(&m, |c| {
            if c.y.abs() > 0.5 * h - 1e-4 {
                Vec3::ZERO
            } else {
                Vec3::new(0.0, c.y, 0.0)
            }
        });
        let uvs = m.uvs.as_ref().unwrap();
        for ((p, n), t) in m.positions.iter().zip(&m.normals).zip(uvs) {
            assert!(p.y.abs() <= 0.5 * h + 1e-6);
            let on_cap = n.y.abs() > 0.5;
            if on_cap {
                assert!(t.y <= 0.25 && t.x <= 0.5, "{t:?}");
                assert_eq!(p.y.signum(), n.y.signum());
            } else {
                assert!((Vec2::new(p.x, p.z).length() - r).abs() < 1e-5);
                assert!(t.y >= 0.25 && t.y <= 1.0);
                // v grows with height.
                assert!((t.y - (0.25 + 0.75 * (p.y / h + 0.5))).abs() < 1e-5);
            }
        }
        let open = Mesh::cylinder(r, h, 16, 1, false);
        assert_eq!(open.indices.len(), 32);
    }

    #[test]
    fn transformed_maps_normals_by_inverse_transpose() {
        let m = Mesh::uv_sphere(1.0, 8, 16);
        let xf = Mat4::from_translation(Vec3::new(1.0, 2.0, 3.0))
            * Mat4::from_scale(Vec3::new(2.0, 1.0, 0.5));
        let t = m.transformed(xf);
        // The ellipsoid x^2/4 + y^2 + 4 z^2 = 1 has normal along (x/4, y, 4 z).
        for (p, n) in t.positions.iter().zip(&t.normals) {
            let q = *p - Vec3::new(1.0, 2.0, 3.0);
            let g = Vec3::new(q.x / 4.0, q.y, 4.0 * q.z).normalize();
            assert!((g - *n).length() < 1e-4, "{g:?} vs {n:?}");
        }
        let mirrored = m.transformed(Mat4::from_scale(Vec3::new(-1.0, 1.0, 1.0)));
        outward(&mirrored, |_| Vec3::ZERO);
    }

    #[test]
    fn gltf_merges_instances_with_node_transforms_and_flips_v() {
        let dir = tempfile::tempdir().unwrap();
        let mut bin = Vec::new();
        for v in [0.0f32, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0] {
            bin.extend_from_slice(&v.to_le_bytes());
        }
        for v in [0.0f32, 0.0, 1.0, 0.0, 0.0, 0.25] {
            bin.extend_from_slice(&v.to_le_bytes());
        }
        for i in [0u16, 1, 2] {
            bin.extend_from_slice(&i.to_le_bytes());
        }
        std::fs::write(dir.path().join("tri.bin"), &bin).unwrap();
        let json = r#"{
          "asset": {"version": "2.0"},
          "scene": 0,
          "scenes": [{"nodes": [0, 2]}],
          "nodes": [
            {"translation": [1, 2, 3], "children": [1]},
            {"scale": [2, 2, 2], "mesh": 0},
            {"mesh": 0}
          ],
          "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "TEXCOORD_0": 1}, "indices": 2}]}],
          "buffers": [{"uri": "tri.bin", "byteLength": 66}],
          "bufferViews": [
            {"buffer": 0, "byteOffset": 0, "byteLength": 36},
            {"buffer": 0, "byteOffset": 36, "byteLength": 24},
            {"buffer": 0, "byteOffset": 60, "byteLength": 6}
          ],
          "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3",
             "min": [0, 0, 0], "max": [1, 1, 0]},
            {"bufferView": 1, "componentType": 5126, "count": 3, "type": "VEC2"},
            {"bufferView": 2, "componentType": 5123, "count": 3, "type": "SCALAR"}
          ]
        }"#;
        let path = dir.path().join("tri.gltf");
        std::fs::write(&path, json).unwrap();
        let m = Mesh::load(&path).unwrap();
        assert_eq!(m.indices.len(), 2);
        let local = [Vec3::ZERO, Vec3::X, Vec3::Y];
        // First instance: translate(1, 2, 3) * scale(2); second: identity.
        for (k, p) in local.iter().enumerate() {
            assert!((m.positions[k] - (Vec3::new(1.0, 2.0, 3.0) + 2.0 * *p)).length() < 1e-6);
            assert!((m.positions[3 + k] - *p).length() < 1e-6);
        }
        // glTF v runs down the image; the mesh's UVs run up.
        let uvs = m.uvs.as_ref().unwrap();
        assert_eq!(uvs[0], Vec2::new(0.0, 1.0));
        assert_eq!(uvs[1], Vec2::new(1.0, 1.0));
        assert_eq!(uvs[2], Vec2::new(0.0, 0.75));
        assert!(m.normals.iter().all(|n| (*n - Vec3::Z).length() < 1e-6));
    }

    #[test]
    fn shared_meshes_load_with_their_face_counts() {
        let Some(dir) = shared_meshes() else { return };
        for (name, faces, has_uv) in [
            ("spot.obj", 5856, true),
            ("teapot.ply", 992, false),
            ("bunny.obj", 3674, false),
        ] {
            let path = dir.join(name);
            if !path.exists() {
                println!("skipping {name}: not found");
                continue;
            }
            let m = Mesh::load(&path).unwrap();
            assert_eq!(m.indices.len(), faces, "{name}");
            assert_eq!(m.uvs.is_some(), has_uv, "{name}");
            assert_eq!(m.normals.len(), m.positions.len());
            assert!(m.normals.iter().all(|n| (n.length() - 1.0).abs() < 1e-4));
            let (_, r) = m.bounding_sphere();
            assert!(r > 0.0 && r.is_finite());
        }
    }
}
