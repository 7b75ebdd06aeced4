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
