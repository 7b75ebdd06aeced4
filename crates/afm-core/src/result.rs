//! The `afm-result/1` format: per-point material maps and the recovered lighting
//! (`result.json` in a result folder; see `shared/spec/formats.md`).

use std::path::{Path, PathBuf};

use serde::Serialize;
use serde_json::Value;

use crate::io::{read_exr_channels, safe_join, write_exr_channels, write_png_gray8};
use crate::json::{read_json, short_f64, Doc};
use crate::points::PointLayout;
use crate::{Error, Result};

/// The value of the `format` key of a result file.
pub const RESULT_FORMAT: &str = "afm-result/1";

/// Number of tabulated NDF samples per point (`D_0 .. D_31`).
pub const NDF_SAMPLES: usize = 32;

/// The spec's `scale_note`, written by default.
pub const DEFAULT_SCALE_NOTE: &str =
    "albedos and lighting share one global scale factor (unrecoverable without a reference)";

/// Per-point material maps; every vector has one entry per map texel
/// (`layout.map_size()`, row-major; vertex layouts are `count x 1`).
#[derive(Clone, Debug, PartialEq)]
pub struct MaterialMaps {
    /// The surface points the entries stand for.
    pub layout: PointLayout,
    /// Diffuse albedo `rho_d` (RGB).
    pub diffuse_albedo: Vec<[f32; 3]>,
    /// Specular albedo `rho_s` (RGB).
    pub specular_albedo: Vec<[f32; 3]>,
    /// Tabulated NDF: sample `k` is D at `theta_h = k * lambda / 31`.
    pub ndf: Vec<[f32; NDF_SAMPLES]>,
    /// The NDF's support `lambda` in radians (D is zero beyond it).
    pub ndf_lambda_rad: Vec<f32>,
    /// Fitted `[GGX alpha, Beckmann m]`, for display and export.
    pub roughness: Vec<[f32; 2]>,
    /// Points seen well enough to be solved.
    pub valid: Vec<bool>,
    /// Higher = better constrained.
    pub confidence: Vec<f32>,
}

impl MaterialMaps {
    /// All-zero maps with every point invalid.
    pub fn new(layout: PointLayout) -> Self {
        let (w, h) = layout.map_size();
        let n = w as usize * h as usize;
        MaterialMaps {
            layout,
            diffuse_albedo: vec![[0.0; 3]; n],
            specular_albedo: vec![[0.0; 3]; n],
            ndf: vec![[0.0; NDF_SAMPLES]; n],
            ndf_lambda_rad: vec![0.0; n],
            roughness: vec![[0.0; 2]; n],
            valid: vec![false; n],
            confidence: vec![0.0; n],
        }
    }

    /// Number of points (map texels).
    pub fn len(&self) -> usize {
        self.valid.len()
    }

    /// True when there are no points.
    pub fn is_empty(&self) -> bool {
        self.valid.is_empty()
    }

    /// Errors unless every vector has `layout.map_size()` entries.
    fn check_lengths(&self) -> Result<()> {
        let (w, h) = self.layout.map_size();
        let n = w as usize * h as usize;
        let lens = [
            ("diffuse_albedo", self.diffuse_albedo.len()),
            ("specular_albedo", self.specular_albedo.len()),
            ("ndf", self.ndf.len()),
            ("ndf_lambda_rad", self.ndf_lambda_rad.len()),
            ("roughness", self.roughness.len()),
            ("valid", self.valid.len()),
            ("confidence", self.confidence.len()),
        ];
        for (name, len) in lens {
            if len != n {
                return Err(Error::invalid(format!(
                    "material map {name} has {len} entries, expected {w}x{h} = {n}"
                )));
            }
        }
        Ok(())
    }
}

/// File names of the maps, relative to the result folder (the spec's `maps`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ResultMapPaths {
    /// RGB `rho_d`.
    pub diffuse_albedo: String,
    /// RGB `rho_s`.
    pub specular_albedo: String,
    /// Channels `D_0 .. D_31` and `lambda`.
    pub ndf: String,
    /// R = GGX alpha, G = Beckmann m.
    pub roughness: String,
    /// 8-bit, 255 = valid.
    pub valid: String,
    /// Single channel `Y`.
    pub confidence: String,
}

impl Default for ResultMapPaths {
    /// The spec's file names.
    fn default() -> Self {
        ResultMapPaths {
            diffuse_albedo: "diffuse_albedo.exr".into(),
            specular_albedo: "specular_albedo.exr".into(),
            ndf: "ndf.exr".into(),
            roughness: "roughness.exr".into(),
            valid: "valid.png".into(),
            confidence: "confidence.exr".into(),
        }
    }
}

/// The contents of `result.json`.
#[derive(Clone, Debug, PartialEq)]
pub struct ResultFile {
    /// Path of the capture this was reconstructed from (as written, usually relative).
    pub capture: String,
    /// The surface points.
    pub layout: PointLayout,
    /// Index of refraction of the Fresnel term.
    pub fresnel_ior: f32,
    /// Map file names.
    pub maps: ResultMapPaths,
    /// Recovered environment, equirectangular.
    pub lighting: String,
    /// The internal cube map, horizontal cross.
    pub lighting_cube: String,
    /// Dominant edges of the last iteration.
    pub edges: String,
    /// What the global scale ambiguity means.
    pub scale_note: String,
    /// Free-form statistics (`iterations`, `seconds`, `backend`, ...).
    pub stats: Value,
    /// Reconstruction parameters (an afm extension key `params`; readers may ignore it).
    pub params: Value,
}

impl ResultFile {
    /// A result description with the spec's default file names, the default scale note and
    /// empty `stats` / `params`.
    pub fn new(capture: impl Into<String>, layout: PointLayout, fresnel_ior: f32) -> Self {
        ResultFile {
            capture: capture.into(),
            layout,
            fresnel_ior,
            maps: ResultMapPaths::default(),
            lighting: "lighting.exr".into(),
            lighting_cube: "lighting_cube.exr".into(),
            edges: "edges.exr".into(),
            scale_note: DEFAULT_SCALE_NOTE.into(),
            stats: Value::Object(Default::default()),
            params: Value::Object(Default::default()),
        }
    }
}

/// Name of channel `k` of the NDF map.
fn ndf_channel(k: usize) -> String {
    format!("D_{k}")
}

/// Writes the material maps and then `dir/result.json` (atomically, last, so a folder with a
/// `result.json` always holds complete maps). The lighting files are the caller's to write
/// before. Map paths must stay inside `dir`.
pub fn write_result(dir: &Path, file: &ResultFile, maps: &MaterialMaps) -> Result<()> {
    if maps.layout != file.layout {
        return Err(Error::invalid(format!(
            "result layout {:?} differs from the maps' layout {:?}",
            file.layout, maps.layout
        )));
    }
    maps.check_lengths()?;
    let (w, h) = maps.layout.map_size();
    let m = &file.maps;

    let rgb_channels = |data: &[[f32; 3]]| -> [Vec<f32>; 3] {
        [0, 1, 2].map(|c| data.iter().map(|p| p[c]).collect())
    };
    for (name, data) in [
        (&m.diffuse_albedo, &maps.diffuse_albedo),
        (&m.specular_albedo, &maps.specular_albedo),
    ] {
        let [r, g, b] = rgb_channels(data);
        write_exr_channels(
            &safe_join(dir, name)?,
            w,
            h,
            &[("R", &r), ("G", &g), ("B", &b)],
        )?;
    }

    let names: Vec<String> = (0..NDF_SAMPLES).map(ndf_channel).collect();
    let ndf_values: Vec<Vec<f32>> = (0..NDF_SAMPLES)
        .map(|k| maps.ndf.iter().map(|d| d[k]).collect())
        .collect();
    let mut channels: Vec<(&str, &[f32])> = names
        .iter()
        .zip(&ndf_values)
        .map(|(n, v)| (n.as_str(), v.as_slice()))
        .collect();
    channels.push(("lambda", &maps.ndf_lambda_rad));
    write_exr_channels(&safe_join(dir, &m.ndf)?, w, h, &channels)?;

    let alpha: Vec<f32> = maps.roughness.iter().map(|r| r[0]).collect();
    let beckmann: Vec<f32> = maps.roughness.iter().map(|r| r[1]).collect();
    let zeros = vec![0.0f32; maps.len()];
    write_exr_channels(
        &safe_join(dir, &m.roughness)?,
        w,
        h,
        &[("R", &alpha), ("G", &beckmann), ("B", &zeros)],
    )?;

    let valid: Vec<u8> = maps
        .valid
        .iter()
        .map(|&v| if v { 255 } else { 0 })
        .collect();
    write_png_gray8(&safe_join(dir, &m.valid)?, w, h, &valid)?;
    write_exr_channels(
        &safe_join(dir, &m.confidence)?,
        w,
        h,
        &[("Y", &maps.confidence)],
    )?;

    let points = match file.layout {
        PointLayout::Uv { width, height } => PointsOut {
            kind: "uv",
            width: Some(width),
            height: Some(height),
            count: None,
        },
        PointLayout::Vertices { count } => PointsOut {
            kind: "vertices",
            width: None,
            height: None,
            count: Some(count),
        },
    };
    let out = ResultOut {
        format: RESULT_FORMAT,
        capture: &file.capture,
        points,
        ndf: NdfOut {
            samples: NDF_SAMPLES,
            parameter: "theta_h",
            monotone: true,
        },
        fresnel_ior: short_f64(file.fresnel_ior),
        maps: MapsOut {
            diffuse_albedo: &m.diffuse_albedo,
            specular_albedo: &m.specular_albedo,
            ndf: &m.ndf,
            roughness: &m.roughness,
            valid: &m.valid,
            confidence: &m.confidence,
        },
        lighting: &file.lighting,
        lighting_cube: &file.lighting_cube,
        edges: &file.edges,
        scale_note: &file.scale_note,
        stats: &file.stats,
        params: &file.params,
    };
    let json_path = dir.join("result.json");
    let mut text = serde_json::to_string_pretty(&out)
        .map_err(|e| Error::invalid(format!("{}: cannot serialise: {e}", json_path.display())))?;
    text.push('\n');
    crate::io::atomic_write(&json_path, text.as_bytes())
}

/// Reads a result: `dir_or_json` is a result folder or its `result.json`. Validates the
/// format and every key (errors name the file and key) and the maps' sizes.
/// Returns the result folder, the description and the maps.
pub fn read_result(dir_or_json: &Path) -> Result<(PathBuf, ResultFile, MaterialMaps)> {
    let json_path = if dir_or_json.is_dir() {
        dir_or_json.join("result.json")
    } else {
        dir_or_json.to_path_buf()
    };
    let dir = match json_path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let root = read_json(&json_path)?;
    let doc = Doc { path: &json_path };
    let top = doc.obj(&root, "")?;
    let format = doc.req_str(top, "", "format")?;
    if format != RESULT_FORMAT {
        return Err(doc.err(format!(
            "\"format\" is {format:?}, expected {RESULT_FORMAT:?}"
        )));
    }
    let capture = doc.req_str(top, "", "capture")?.to_string();

    let pv = doc.req(top, "", "points")?;
    let po = doc.obj(pv, "points")?;
    let layout = match doc.req_str(po, "points", "kind")? {
        "uv" => PointLayout::Uv {
            width: doc.as_positive_u32(doc.req(po, "points", "width")?, "points.width")?,
            height: doc.as_positive_u32(doc.req(po, "points", "height")?, "points.height")?,
        },
        "vertices" => PointLayout::Vertices {
            count: doc.as_positive_u32(doc.req(po, "points", "count")?, "points.count")?,
        },
        other => {
            return Err(doc.err(format!(
                "\"points.kind\" is {other:?}, expected \"uv\" or \"vertices\""
            )))
        }
    };

    let nv = doc.req(top, "", "ndf")?;
    let no = doc.obj(nv, "ndf")?;
    let samples = doc.req(no, "ndf", "samples")?;
    if samples.as_u64() != Some(NDF_SAMPLES as u64) {
        return Err(doc.err(format!(
            "\"ndf.samples\" is {samples}, expected {NDF_SAMPLES}"
        )));
    }
    let parameter = doc.req_str(no, "ndf", "parameter")?;
    if parameter != "theta_h" {
        return Err(doc.err(format!(
            "\"ndf.parameter\" is {parameter:?}, expected \"theta_h\""
        )));
    }

    let fresnel_ior = doc.as_positive(doc.req(top, "", "fresnel_ior")?, "fresnel_ior")? as f32;
    let mv = doc.req(top, "", "maps")?;
    let mo = doc.obj(mv, "maps")?;
    let map = |key: &str| doc.req_str(mo, "maps", key).map(str::to_string);
    let paths = ResultMapPaths {
        diffuse_albedo: map("diffuse_albedo")?,
        specular_albedo: map("specular_albedo")?,
        ndf: map("ndf")?,
        roughness: map("roughness")?,
        valid: map("valid")?,
        confidence: map("confidence")?,
    };
    let file = ResultFile {
        capture,
        layout,
        fresnel_ior,
        lighting: doc.req_str(top, "", "lighting")?.to_string(),
        lighting_cube: doc.req_str(top, "", "lighting_cube")?.to_string(),
        edges: doc.req_str(top, "", "edges")?.to_string(),
        scale_note: match doc.opt(top, "scale_note") {
            Some(v) => doc.as_str(v, "scale_note")?.to_string(),
            None => DEFAULT_SCALE_NOTE.to_string(),
        },
        stats: doc.opt(top, "stats").cloned().unwrap_or(Value::Null),
        params: doc.opt(top, "params").cloned().unwrap_or(Value::Null),
        maps: paths,
    };

    let (w, h) = layout.map_size();
    let n = w as usize * h as usize;
    let load = |name: &str, wanted: &[&str]| -> Result<Vec<Vec<f32>>> {
        let path = dir.join(name);
        let (fw, fh, channels) = read_exr_channels(&path)?;
        if (fw, fh) != (w, h) {
            return Err(Error::format(
                &path,
                format!("map is {fw}x{fh}, expected {w}x{h} for points {layout:?}"),
            ));
        }
        wanted
            .iter()
            .map(|c| {
                channels
                    .iter()
                    .find(|(name, _)| name == c)
                    .map(|(_, v)| v.clone())
                    .ok_or_else(|| Error::format(&path, format!("missing channel {c:?}")))
            })
            .collect()
    };
    let to_rgb = |ch: Vec<Vec<f32>>| -> Vec<[f32; 3]> {
        (0..n).map(|k| [ch[0][k], ch[1][k], ch[2][k]]).collect()
    };
    let m = &file.maps;
    let diffuse_albedo = to_rgb(load(&m.diffuse_albedo, &["R", "G", "B"])?);
    let specular_albedo = to_rgb(load(&m.specular_albedo, &["R", "G", "B"])?);
    let mut names: Vec<String> = (0..NDF_SAMPLES).map(ndf_channel).collect();
    names.push("lambda".into());
    let name_refs: Vec<&str> = names.iter().map(String::as_str).collect();
    let mut ndf_ch = load(&m.ndf, &name_refs)?;
    let ndf_lambda_rad = ndf_ch.pop().unwrap_or_default();
    let ndf = (0..n)
        .map(|k| std::array::from_fn(|s| ndf_ch[s][k]))
        .collect();
    let rough = load(&m.roughness, &["R", "G"])?;
    let roughness = (0..n).map(|k| [rough[0][k], rough[1][k]]).collect();
    let confidence = load(&m.confidence, &["Y"])?.pop().unwrap_or_default();

    let vpath = dir.join(&m.valid);
    let bytes = std::fs::read(&vpath).map_err(|e| Error::io(&vpath, e))?;
    let vimg = image::load_from_memory(&bytes)
        .map_err(|e| Error::format(&vpath, format!("cannot decode image: {e}")))?;
    if (vimg.width(), vimg.height()) != (w, h) {
        return Err(Error::format(
            &vpath,
            format!(
                "map is {}x{}, expected {w}x{h} for points {layout:?}",
                vimg.width(),
                vimg.height()
            ),
        ));
    }
    // 255 is written for valid; anything at or above half counts, so a resaved file survives.
    let valid = vimg.into_luma8().pixels().map(|p| p.0[0] >= 128).collect();

    let maps = MaterialMaps {
        layout,
        diffuse_albedo,
        specular_albedo,
        ndf,
        ndf_lambda_rad,
        roughness,
        valid,
        confidence,
    };
    Ok((dir, file, maps))
}

// Output mirrors of the spec, so the keys come out in the spec's order.

#[derive(Serialize)]
struct ResultOut<'a> {
    format: &'static str,
    capture: &'a str,
    points: PointsOut,
    ndf: NdfOut,
    fresnel_ior: f64,
    maps: MapsOut<'a>,
    lighting: &'a str,
    lighting_cube: &'a str,
    edges: &'a str,
    scale_note: &'a str,
    stats: &'a Value,
    params: &'a Value,
}

#[derive(Serialize)]
struct PointsOut {
    kind: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    width: Option<u32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    height: Option<u32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    count: Option<u32>,
}

#[derive(Serialize)]
struct NdfOut {
    samples: usize,
    parameter: &'static str,
    monotone: bool,
}

#[derive(Serialize)]
struct MapsOut<'a> {
    diffuse_albedo: &'a str,
    specular_albedo: &'a str,
    ndf: &'a str,
    roughness: &'a str,
    valid: &'a str,
    confidence: &'a str,
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn filled(layout: PointLayout) -> MaterialMaps {
        let mut m = MaterialMaps::new(layout);
        for k in 0..m.len() {
            let x = k as f32;
            m.diffuse_albedo[k] = [0.1 * x, 0.2, 0.3];
            m.specular_albedo[k] = [0.05, 0.01 * x, 0.5];
            m.ndf[k] = std::array::from_fn(|s| (32 - s) as f32 * (1.0 + x));
            m.ndf_lambda_rad[k] = 0.5 + 0.01 * x;
            m.roughness[k] = [0.2 + 0.01 * x, 0.3];
            m.valid[k] = k % 3 != 0;
            m.confidence[k] = 10.0 * x;
        }
        m
    }

    #[test]
    fn new_maps_are_zero_and_invalid() {
        let m = MaterialMaps::new(PointLayout::Uv {
            width: 3,
            height: 2,
        });
        assert_eq!(m.len(), 6);
        assert!(!m.is_empty());
        assert!(m.valid.iter().all(|v| !v));
        assert!(m.ndf.iter().flatten().all(|&d| d == 0.0));
        assert_eq!(
            MaterialMaps::new(PointLayout::Vertices { count: 7 }).len(),
            7
        );
    }

    #[test]
    fn result_round_trip_uv_and_vertices() {
        for layout in [
            PointLayout::Uv {
                width: 4,
                height: 3,
            },
            PointLayout::Vertices { count: 5 },
        ] {
            let dir = tempfile::tempdir().unwrap();
            let maps = filled(layout);
            let mut file = ResultFile::new("../capture/capture.json", layout, 1.3);
            file.stats = json!({"iterations": [{"residual": 0.5}], "backend": "cpu"});
            file.params = json!({"lambda_smooth": 0.1});
            write_result(dir.path(), &file, &maps).unwrap();

            let (rdir, rfile, rmaps) = read_result(dir.path()).unwrap();
            assert_eq!(rdir, dir.path());
            assert_eq!(rfile, file);
            assert_eq!(rmaps, maps);
            let (_, _, again) = read_result(&dir.path().join("result.json")).unwrap();
            assert_eq!(again, maps);

            // The files are what the spec says.
            let v: Value = serde_json::from_str(
                &std::fs::read_to_string(dir.path().join("result.json")).unwrap(),
            )
            .unwrap();
            assert_eq!(v["format"], "afm-result/1");
            assert_eq!(
                v["ndf"],
                json!({"samples": 32, "parameter": "theta_h", "monotone": true})
            );
            assert_eq!(v["fresnel_ior"], 1.3);
            match layout {
                PointLayout::Uv { .. } => {
                    assert_eq!(v["points"], json!({"kind": "uv", "width": 4, "height": 3}))
                }
                PointLayout::Vertices { .. } => {
                    assert_eq!(v["points"], json!({"kind": "vertices", "count": 5}))
                }
            }
            let (w, h) = layout.map_size();
            let (nw, nh, ch) = read_exr_channels(&dir.path().join("ndf.exr")).unwrap();
            assert_eq!((nw, nh), (w, h));
            let mut names: Vec<&str> = ch.iter().map(|(n, _)| n.as_str()).collect();
            names.sort();
            let mut expected: Vec<String> = (0..32).map(|k| format!("D_{k}")).collect();
            expected.push("lambda".into());
            expected.sort();
            assert_eq!(names, expected);
            let (_, _, rough) = read_exr_channels(&dir.path().join("roughness.exr")).unwrap();
            let b = &rough.iter().find(|(n, _)| n == "B").unwrap().1;
            assert!(b.iter().all(|&x| x == 0.0));
            let valid = image::open(dir.path().join("valid.png")).unwrap();
            assert_eq!(valid.color(), image::ColorType::L8);
            assert!(valid
                .into_luma8()
                .pixels()
                .all(|p| p.0[0] == 0 || p.0[0] == 255));
            let (_, _, conf) = read_exr_channels(&dir.path().join("confidence.exr")).unwrap();
            assert_eq!(conf.len(), 1);
            assert_eq!(conf[0].0, "Y");
        }
    }

    #[test]
    fn write_refuses_mismatched_maps_and_escaping_paths() {
        let dir = tempfile::tempdir().unwrap();
        let layout = PointLayout::Uv {
            width: 2,
            height: 2,
        };
        let file = ResultFile::new("c.json", layout, 1.5);
        let mut maps = filled(layout);
        maps.confidence.pop();
        assert!(write_result(dir.path(), &file, &maps).is_err());
        let other = filled(PointLayout::Vertices { count: 4 });
        assert!(write_result(dir.path(), &file, &other).is_err());
        let mut bad = file.clone();
        bad.maps.ndf = "../ndf.exr".into();
        let e = write_result(dir.path(), &bad, &filled(layout))
            .unwrap_err()
            .to_string();
        assert!(e.contains("../ndf.exr"), "{e}");
        assert!(
            !dir.path().join("result.json").exists(),
            "result.json is written last"
        );
    }

    #[test]
    fn bad_results_are_errors_naming_file_and_key() {
        let dir = tempfile::tempdir().unwrap();
        let layout = PointLayout::Uv {
            width: 2,
            height: 1,
        };
        write_result(
            dir.path(),
            &ResultFile::new("c.json", layout, 1.3),
            &filled(layout),
        )
        .unwrap();
        let path = dir.path().join("result.json");
        let good: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        let check = |v: &Value, needle: &str| {
            std::fs::write(&path, serde_json::to_string(v).unwrap()).unwrap();
            let e = read_result(&path).unwrap_err().to_string();
            assert!(e.contains("result.json") && e.contains(needle), "{e}");
        };
        let mut v = good.clone();
        v["format"] = json!("afm-result/0");
        check(&v, "format");
        let mut v = good.clone();
        v["maps"].as_object_mut().unwrap().remove("ndf");
        check(&v, "\"maps.ndf\"");
        let mut v = good.clone();
        v["ndf"]["samples"] = json!(16);
        check(&v, "ndf.samples");
        let mut v = good.clone();
        v["points"] = json!({"kind": "uv", "width": 2});
        check(&v, "points.height");
        // A map of another size than the points names the map file.
        let mut v = good.clone();
        v["points"] = json!({"kind": "uv", "width": 1, "height": 2});
        std::fs::write(&path, serde_json::to_string(&v).unwrap()).unwrap();
        let e = read_result(&path).unwrap_err().to_string();
        assert!(e.contains("diffuse_albedo.exr") && e.contains("2x1"), "{e}");
    }
}
