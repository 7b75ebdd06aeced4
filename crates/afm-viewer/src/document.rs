//! What the viewer shows: a capture or a result, read from disk with afm-core's readers.

use std::path::{Path, PathBuf};

use afm_core::camera::Projection;
use afm_core::capture::{Capture, ColorEncoding};
use afm_core::io::RgbImage;
use afm_core::points::PointLayout;
use afm_core::result::{MaterialMaps, ResultFile};

/// An opened capture or result.
#[derive(Debug)]
pub enum Document {
    /// A capture folder (`capture.json`).
    Capture(Box<Capture>),
    /// A result folder (`result.json`).
    Result(Box<ResultDoc>),
}

/// An opened result: its description, the maps and the recovered lighting.
#[derive(Debug)]
pub struct ResultDoc {
    /// The result folder.
    pub dir: PathBuf,
    /// The contents of `result.json`.
    pub file: ResultFile,
    /// The material maps.
    pub maps: MaterialMaps,
    /// The recovered equirectangular lighting, or why it could not be read.
    pub lighting: Result<RgbImage, String>,
}

/// The maps of a result the viewer can show as an image.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum MapKind {
    /// RGB `rho_d`.
    DiffuseAlbedo,
    /// RGB `rho_s`.
    SpecularAlbedo,
    /// GGX alpha (red) and Beckmann m (green).
    Roughness,
    /// White where the point was solved.
    Valid,
    /// Confidence, shown divided by its largest value.
    Confidence,
}

impl MapKind {
    /// Every map, in the order of the combo box.
    pub const ALL: [MapKind; 5] = [
        MapKind::DiffuseAlbedo,
        MapKind::SpecularAlbedo,
        MapKind::Roughness,
        MapKind::Valid,
        MapKind::Confidence,
    ];

    /// The name shown in the UI.
    pub fn name(self) -> &'static str {
        match self {
            MapKind::DiffuseAlbedo => "diffuse albedo",
            MapKind::SpecularAlbedo => "specular albedo",
            MapKind::Roughness => "roughness",
            MapKind::Valid => "valid",
            MapKind::Confidence => "confidence",
        }
    }
}

/// Opens `path`: a capture or result folder, or a `capture.json` / `result.json` file
/// (recognised by its `format` key). Every error message names `path`.
pub fn open_document(path: &Path) -> Result<Document, String> {
    let fail = |why: String| format!("cannot open {}: {why}", path.display());
    if !path.exists() {
        return Err(fail("no such file or folder".into()));
    }
    let is_capture = if path.is_dir() {
        if path.join("capture.json").is_file() {
            true
        } else if path.join("result.json").is_file() {
            false
        } else {
            return Err(fail(
                "the folder holds neither capture.json nor result.json".into(),
            ));
        }
    } else {
        let text = std::fs::read_to_string(path).map_err(|e| fail(e.to_string()))?;
        let v: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| fail(format!("not JSON: {e}")))?;
        match v.get("format").and_then(|f| f.as_str()) {
            Some(f) if f.starts_with("afm-capture/") => true,
            Some(f) if f.starts_with("afm-result/") => false,
            other => {
                return Err(fail(format!(
                    "not an afm capture or result (\"format\" is {other:?})"
                )))
            }
        }
    };
    if is_capture {
        let capture = Capture::load(path).map_err(|e| fail(e.to_string()))?;
        Ok(Document::Capture(Box::new(capture)))
    } else {
        let (dir, file, maps) =
            afm_core::result::read_result(path).map_err(|e| fail(e.to_string()))?;
        let lighting = afm_core::io::read_envmap_equirect(&dir.join(&file.lighting))
            .map_err(|e| e.to_string());
        Ok(Document::Result(Box::new(ResultDoc {
            dir,
            file,
            maps,
            lighting,
        })))
    }
}

/// One line describing a capture's camera.
pub fn camera_summary(c: &Capture) -> String {
    let cam = &c.camera;
    match cam.projection {
        Projection::Pinhole { fl_x, fl_y, cx, cy } => format!(
            "camera: pinhole {}x{}, fl {fl_x:.1} x {fl_y:.1}, c ({cx:.1}, {cy:.1})",
            cam.width, cam.height
        ),
        Projection::Orthographic { width_world } => format!(
            "camera: orthographic {}x{}, width {width_world:.3}",
            cam.width, cam.height
        ),
    }
}

/// One line describing a capture's colour encoding and exposure.
pub fn color_summary(c: &Capture) -> String {
    let enc = match c.color {
        ColorEncoding::Linear => "linear".to_string(),
        ColorEncoding::Srgb => "srgb".to_string(),
        ColorEncoding::Gamma(g) => format!("gamma {g}"),
    };
    format!("color: {enc}, exposure {}", c.exposure)
}

/// Formats an RGB triple with 4 decimals.
pub fn fmt_rgb(p: [f32; 3]) -> String {
    format!("{:.4} {:.4} {:.4}", p[0], p[1], p[2])
}

impl ResultDoc {
    /// Size of the maps in texels (`count x 1` for vertex layouts).
    pub fn map_size(&self) -> (u32, u32) {
        self.maps.layout.map_size()
    }

    /// One line describing the points.
    pub fn points_summary(&self) -> String {
        let valid = self.maps.valid.iter().filter(|v| **v).count();
        let layout = match self.maps.layout {
            PointLayout::Uv { width, height } => format!("uv {width}x{height}"),
            PointLayout::Vertices { count } => format!("vertices {count}"),
        };
        format!("points: {layout}, valid {valid} / {}", self.maps.len())
    }

    /// The file a map comes from, relative to the result folder.
    pub fn map_file(&self, kind: MapKind) -> &str {
        let m = &self.file.maps;
        match kind {
            MapKind::DiffuseAlbedo => &m.diffuse_albedo,
            MapKind::SpecularAlbedo => &m.specular_albedo,
            MapKind::Roughness => &m.roughness,
            MapKind::Valid => &m.valid,
            MapKind::Confidence => &m.confidence,
        }
    }

    /// Largest finite confidence (1 when there is none above 0).
    pub fn confidence_max(&self) -> f32 {
        let m = self
            .maps
            .confidence
            .iter()
            .copied()
            .filter(|c| c.is_finite())
            .fold(0.0_f32, f32::max);
        if m > 0.0 {
            m
        } else {
            1.0
        }
    }

    /// Linear RGB values of a map for display, one per texel.
    pub fn map_rgb(&self, kind: MapKind) -> Vec<[f32; 3]> {
        let m = &self.maps;
        match kind {
            MapKind::DiffuseAlbedo => m.diffuse_albedo.clone(),
            MapKind::SpecularAlbedo => m.specular_albedo.clone(),
            MapKind::Roughness => m.roughness.iter().map(|r| [r[0], r[1], 0.0]).collect(),
            MapKind::Valid => m
                .valid
                .iter()
                .map(|&v| if v { [1.0; 3] } else { [0.0; 3] })
                .collect(),
            MapKind::Confidence => {
                let s = 1.0 / self.confidence_max();
                m.confidence.iter().map(|&c| [c * s; 3]).collect()
            }
        }
    }

    /// The value of map `kind` at texel index `k`, as text.
    pub fn map_value(&self, kind: MapKind, k: usize) -> String {
        let m = &self.maps;
        match kind {
            MapKind::DiffuseAlbedo => fmt_rgb(m.diffuse_albedo[k]),
            MapKind::SpecularAlbedo => fmt_rgb(m.specular_albedo[k]),
            MapKind::Roughness => format!(
                "GGX alpha {:.4}, Beckmann m {:.4}",
                m.roughness[k][0], m.roughness[k][1]
            ),
            MapKind::Valid => if m.valid[k] { "yes" } else { "no" }.to_string(),
            MapKind::Confidence => format!("{:.4}", m.confidence[k]),
        }
    }
}
