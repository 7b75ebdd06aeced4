//! The `afm-capture/1` format: a fixed camera, a mesh and frames of a rigidly moving object
//! (`capture.json` in a capture folder; see `shared/spec/formats.md`).

use std::path::{Path, PathBuf};

use glam::Mat4;
use serde::Serialize;
use serde_json::{Map, Value};

use crate::camera::{Camera, Projection};
use crate::io::{decode_rgb_f32, is_exr, is_radiance_hdr, srgb_decode};
use crate::json::{key_path, mat4_to_rows, read_json, short_f64, Doc};
use crate::{Error, Result};

/// The value of the `format` key of a capture file.
pub const CAPTURE_FORMAT: &str = "afm-capture/1";

/// How 8/16-bit frames encode linear radiance (the spec's `color`). Float frames (EXR, HDR)
/// are always linear and ignore it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ColorEncoding {
    /// Values are linear.
    Linear,
    /// The sRGB transfer function (IEC 61966-2-1).
    Srgb,
    /// A pure power law: linear = value^gamma.
    Gamma(f32),
}

impl ColorEncoding {
    /// Linear value of an encoded value in `[0, 1]`.
    pub fn decode(&self, encoded: f32) -> f32 {
        match *self {
            ColorEncoding::Linear => encoded,
            ColorEncoding::Srgb => srgb_decode(encoded),
            ColorEncoding::Gamma(g) => encoded.powf(g),
        }
    }
}

/// One frame of a capture.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    /// The image file, relative to the capture folder, as written in the file.
    pub file_path: String,
    /// Rigid pose of the object in this frame: `p_world = object_to_world * p_local`.
    pub object_to_world: Mat4,
    /// Capture time in seconds, if recorded.
    pub time_s: Option<f64>,
    /// Optional mask image (relative path); pixels with mask value 0 are not the object.
    pub mask_path: Option<String>,
}

/// A capture as read from (or to be written to) `capture.json`.
#[derive(Clone, Debug, PartialEq)]
pub struct Capture {
    /// The folder holding `capture.json`; relative paths resolve against it.
    pub dir: PathBuf,
    /// The fixed camera.
    pub camera: Camera,
    /// Mesh file (OBJ, glTF/GLB or PLY), relative to `dir`.
    pub mesh: String,
    /// How 8/16-bit frames are encoded.
    pub color: ColorEncoding,
    /// Radiance = decoded pixel / exposure (> 0).
    pub exposure: f32,
    /// The frames, at least one.
    pub frames: Vec<Frame>,
    /// Free-form record of what drove the rotation, kept as read.
    pub stage: Option<Value>,
    /// Ground truth of a synthetic capture, kept as read (reconstruction never reads it).
    pub truth: Option<Value>,
}

/// A decoded frame: linear radiance and which pixels can be trusted.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameImage {
    /// Width in pixels (the camera's).
    pub width: u32,
    /// Height in pixels (the camera's).
    pub height: u32,
    /// Linear radiance per pixel (decoded value / exposure), row-major, top row first.
    /// Invalid pixels keep their decoded value; use `valid` to skip them.
    pub radiance: Vec<[f32; 3]>,
    /// False for saturated 8-bit pixels and for pixels outside the mask.
    pub valid: Vec<bool>,
}

impl Capture {
    /// Reads and validates a capture; `path` is a `capture.json` (any file name) or the folder
    /// holding `capture.json`. Every error names the file and the offending key.
    pub fn load(path: &Path) -> Result<Capture> {
        let json_path = if path.is_dir() {
            path.join("capture.json")
        } else {
            path.to_path_buf()
        };
        let dir = match json_path.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        let root = read_json(&json_path)?;
        let doc = Doc { path: &json_path };
        let top = doc.obj(&root, "")?;

        let format = doc.req_str(top, "", "format")?;
        if format != CAPTURE_FORMAT {
            return Err(doc.err(format!(
                "\"format\" is {format:?}, expected {CAPTURE_FORMAT:?}"
            )));
        }
        let camera = parse_camera(&doc, doc.req(top, "", "camera")?)?;
        let mesh = doc.req_str(top, "", "mesh")?.to_string();
        let color = parse_color(&doc, doc.req(top, "", "color")?)?;
        let exposure = match doc.opt(top, "exposure") {
            Some(v) => doc.as_positive(v, "exposure")? as f32,
            None => 1.0,
        };
        let frames_v = doc.req(top, "", "frames")?;
        let list = frames_v
            .as_array()
            .ok_or_else(|| doc.err("\"frames\" must be an array"))?;
        if list.is_empty() {
            return Err(doc.err("\"frames\" is empty; a capture needs at least one frame"));
        }
        let frames = list
            .iter()
            .enumerate()
            .map(|(i, v)| parse_frame(&doc, v, i))
            .collect::<Result<Vec<_>>>()?;
        Ok(Capture {
            dir,
            camera,
            mesh,
            color,
            exposure,
            frames,
            stage: doc.opt(top, "stage").cloned(),
            truth: doc.opt(top, "truth").cloned(),
        })
    }

    /// Writes `dir/capture.json` (pretty JSON, atomically) with exactly the keys of the spec,
    /// matrices row-major. `self.dir` is not used: the paths are written as they are.
    pub fn save(&self, dir: &Path) -> Result<()> {
        let path = dir.join("capture.json");
        if self.frames.is_empty() {
            return Err(Error::invalid(format!(
                "{}: a capture needs at least one frame",
                path.display()
            )));
        }
        let camera = match self.camera.projection {
            Projection::Pinhole { fl_x, fl_y, cx, cy } => CameraOut {
                model: "pinhole",
                w: self.camera.width,
                h: self.camera.height,
                fl_x: Some(short_f64(fl_x)),
                fl_y: Some(short_f64(fl_y)),
                cx: Some(short_f64(cx)),
                cy: Some(short_f64(cy)),
                ortho_width: None,
                camera_to_world: mat4_to_rows(&self.camera.camera_to_world),
            },
            Projection::Orthographic { width_world } => CameraOut {
                model: "orthographic",
                w: self.camera.width,
                h: self.camera.height,
                fl_x: None,
                fl_y: None,
                cx: None,
                cy: None,
                ortho_width: Some(short_f64(width_world)),
                camera_to_world: mat4_to_rows(&self.camera.camera_to_world),
            },
        };
        let color = match self.color {
            ColorEncoding::Linear => ColorOut {
                encoding: "linear",
                gamma: None,
            },
            ColorEncoding::Srgb => ColorOut {
                encoding: "srgb",
                gamma: None,
            },
            ColorEncoding::Gamma(g) => ColorOut {
                encoding: "gamma",
                gamma: Some(short_f64(g)),
            },
        };
        let out = CaptureOut {
            format: CAPTURE_FORMAT,
            camera,
            mesh: &self.mesh,
            color,
            exposure: short_f64(self.exposure),
            frames: self
                .frames
                .iter()
                .map(|f| FrameOut {
                    file_path: &f.file_path,
                    object_to_world: mat4_to_rows(&f.object_to_world),
                    time_s: f.time_s,
                    mask_path: f.mask_path.as_deref(),
                })
                .collect(),
            stage: self.stage.as_ref(),
            truth: self.truth.as_ref(),
        };
        let mut text = serde_json::to_string_pretty(&out)
            .map_err(|e| Error::invalid(format!("{}: cannot serialise: {e}", path.display())))?;
        text.push('\n');
        crate::io::atomic_write(&path, text.as_bytes())
    }

    /// The mesh file's path.
    pub fn mesh_path(&self) -> PathBuf {
        self.dir.join(&self.mesh)
    }

    /// The image file of frame `i`. Panics if `i` is out of range.
    pub fn frame_path(&self, i: usize) -> PathBuf {
        self.dir.join(&self.frames[i].file_path)
    }

    /// Decodes frame `i` to linear radiance with a validity mask:
    /// EXR/HDR are linear floats as stored (NaN, infinite or negative values are errors
    /// naming the file and pixel); 8/16-bit PNG/JPEG/TIFF are decoded with `color` on
    /// value/255 (value/65535), and an 8-bit pixel with any channel at 255 is invalid
    /// (saturated, so its true value is unknown). Radiance is divided by `exposure`; a mask
    /// makes its zero pixels invalid. A frame or mask of another size than the camera is an
    /// error naming the file and both sizes.
    pub fn load_frame(&self, i: usize) -> Result<FrameImage> {
        let frame = self.frames.get(i).ok_or_else(|| {
            Error::invalid(format!(
                "frame {i} requested but the capture in {} has {} frames",
                self.dir.display(),
                self.frames.len()
            ))
        })?;
        let path = self.frame_path(i);
        let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
        let (w, h) = (self.camera.width, self.camera.height);
        let n = w as usize * h as usize;
        let (mut radiance, mut valid) = if is_exr(&bytes) || is_radiance_hdr(&bytes) {
            let img = decode_rgb_f32(&path, &bytes)?;
            check_size(&path, "frame", (img.width, img.height), (w, h))?;
            (img.data, vec![true; n])
        } else {
            let img = image::load_from_memory(&bytes)
                .map_err(|e| Error::format(&path, format!("cannot decode image: {e}")))?;
            check_size(&path, "frame", (img.width(), img.height()), (w, h))?;
            self.decode_integer_or_float(&path, img)?
        };
        let inv_exposure = 1.0 / self.exposure;
        for p in &mut radiance {
            for c in p.iter_mut() {
                *c *= inv_exposure;
            }
        }
        if let Some(mask) = &frame.mask_path {
            let mpath = self.dir.join(mask);
            let bytes = std::fs::read(&mpath).map_err(|e| Error::io(&mpath, e))?;
            let img = image::load_from_memory(&bytes)
                .map_err(|e| Error::format(&mpath, format!("cannot decode mask: {e}")))?;
            check_size(&mpath, "mask", (img.width(), img.height()), (w, h))?;
            // Any nonzero channel marks the object; to_rgb16 keeps small 8-bit values nonzero.
            for (v, p) in valid.iter_mut().zip(img.to_rgb16().pixels()) {
                if p.0 == [0, 0, 0] {
                    *v = false;
                }
            }
        }
        Ok(FrameImage {
            width: w,
            height: h,
            radiance,
            valid,
        })
    }

    /// Decodes a non-EXR/HDR image by its sample depth (8-bit, 16-bit or float).
    fn decode_integer_or_float(
        &self,
        path: &Path,
        img: image::DynamicImage,
    ) -> Result<(Vec<[f32; 3]>, Vec<bool>)> {
        let color = img.color();
        let bytes_per_sample = color.bytes_per_pixel() / color.channel_count().max(1);
        // A lookup table both speeds up and pins the decoding of the 256 possible values.
        match bytes_per_sample {
            1 => {
                let lut: Vec<f32> = (0..256)
                    .map(|v| self.color.decode(v as f32 / 255.0))
                    .collect();
                let rgb = img.into_rgb8();
                Ok(rgb
                    .pixels()
                    .map(|p| {
                        let [r, g, b] = p.0;
                        let saturated = r == 255 || g == 255 || b == 255;
                        (
                            [lut[r as usize], lut[g as usize], lut[b as usize]],
                            !saturated,
                        )
                    })
                    .unzip())
            }
            2 => {
                let rgb = img.into_rgb16();
                Ok(rgb
                    .pixels()
                    .map(|p| (p.0.map(|v| self.color.decode(v as f32 / 65535.0)), true))
                    .unzip())
            }
            _ => {
                // Float TIFFs: linear floats like EXR, held to the same checks.
                let rgb = img.into_rgb32f();
                let data = crate::io::RgbImage {
                    width: rgb.width(),
                    height: rgb.height(),
                    data: rgb.pixels().map(|p| p.0).collect(),
                };
                crate::io::check_radiance(path, &data)?;
                let n = data.data.len();
                Ok((data.data, vec![true; n]))
            }
        }
    }
}

fn check_size(path: &Path, what: &str, found: (u32, u32), expected: (u32, u32)) -> Result<()> {
    if found != expected {
        return Err(Error::format(
            path,
            format!(
                "{what} is {}x{} but the camera is {}x{} (camera.w x camera.h)",
                found.0, found.1, expected.0, expected.1
            ),
        ));
    }
    Ok(())
}

fn parse_camera(doc: &Doc, v: &Value) -> Result<Camera> {
    let o = doc.obj(v, "camera")?;
    let p = "camera";
    let num = |key: &str| doc.as_f64(doc.req(o, p, key)?, &key_path(p, key));
    let positive = |key: &str| doc.as_positive(doc.req(o, p, key)?, &key_path(p, key));
    let model = doc.req_str(o, p, "model")?;
    let width = doc.as_positive_u32(doc.req(o, p, "w")?, "camera.w")?;
    let height = doc.as_positive_u32(doc.req(o, p, "h")?, "camera.h")?;
    let projection = match model {
        "pinhole" => Projection::Pinhole {
            fl_x: positive("fl_x")? as f32,
            fl_y: positive("fl_y")? as f32,
            cx: num("cx")? as f32,
            cy: num("cy")? as f32,
        },
        "orthographic" => Projection::Orthographic {
            width_world: positive("ortho_width")? as f32,
        },
        other => {
            return Err(doc.err(format!(
                "\"camera.model\" is {other:?}, expected \"pinhole\" or \"orthographic\""
            )))
        }
    };
    let camera_to_world =
        doc.rigid_mat4(doc.req(o, p, "camera_to_world")?, "camera.camera_to_world")?;
    Ok(Camera {
        width,
        height,
        projection,
        camera_to_world,
    })
}

/// Accepts `{"encoding": ...}` (the spec's form, which `save` writes) and, leniently, a bare
/// string `"linear"` / `"srgb"`.
fn parse_color(doc: &Doc, v: &Value) -> Result<ColorEncoding> {
    let (encoding, o): (&str, Option<&Map<String, Value>>) = match v {
        Value::String(s) => (s.as_str(), None),
        _ => {
            let o = doc.obj(v, "color")?;
            (doc.req_str(o, "color", "encoding")?, Some(o))
        }
    };
    match encoding {
        "linear" => Ok(ColorEncoding::Linear),
        "srgb" => Ok(ColorEncoding::Srgb),
        "gamma" => {
            let o = o.ok_or_else(|| {
                doc.err("\"color\" is \"gamma\" without a value; write {\"encoding\":\"gamma\",\"gamma\":2.2}")
            })?;
            let g = doc.as_positive(doc.req(o, "color", "gamma")?, "color.gamma")?;
            Ok(ColorEncoding::Gamma(g as f32))
        }
        other => Err(doc.err(format!(
            "\"color.encoding\" is {other:?}, expected \"linear\", \"srgb\" or \"gamma\""
        ))),
    }
}

fn parse_frame(doc: &Doc, v: &Value, i: usize) -> Result<Frame> {
    let p = format!("frames[{i}]");
    let o = doc.obj(v, &p)?;
    let file_path = doc.req_str(o, &p, "file_path")?.to_string();
    if file_path.is_empty() {
        return Err(doc.err(format!("\"{p}.file_path\" is empty")));
    }
    let object_to_world = doc.rigid_mat4(
        doc.req(o, &p, "object_to_world")?,
        &key_path(&p, "object_to_world"),
    )?;
    let time_s = match doc.opt(o, "time_s") {
        Some(t) => Some(doc.as_f64(t, &key_path(&p, "time_s"))?),
        None => None,
    };
    let mask_path = match doc.opt(o, "mask_path") {
        Some(m) => Some(doc.as_str(m, &key_path(&p, "mask_path"))?.to_string()),
        None => None,
    };
    Ok(Frame {
        file_path,
        object_to_world,
        time_s,
        mask_path,
    })
}

// Output mirrors of the spec, so the keys come out in the spec's order.

#[derive(Serialize)]
struct CaptureOut<'a> {
    format: &'static str,
    camera: CameraOut,
    mesh: &'a str,
    color: ColorOut,
    exposure: f64,
    frames: Vec<FrameOut<'a>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    stage: Option<&'a Value>,
    #[serde(skip_serializing_if = "Option::is_none")]
    truth: Option<&'a Value>,
}

#[derive(Serialize)]
struct CameraOut {
    model: &'static str,
    w: u32,
    h: u32,
    #[serde(skip_serializing_if = "Option::is_none")]
    fl_x: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    fl_y: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    cx: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    cy: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    ortho_width: Option<f64>,
    camera_to_world: [[f64; 4]; 4],
}

#[derive(Serialize)]
struct ColorOut {
    encoding: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    gamma: Option<f64>,
}

#[derive(Serialize)]
struct FrameOut<'a> {
    file_path: &'a str,
    object_to_world: [[f64; 4]; 4],
    #[serde(skip_serializing_if = "Option::is_none")]
    time_s: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    mask_path: Option<&'a str>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::{write_exr_rgb, RgbImage};
    use glam::{Quat, Vec3};
    use serde_json::json;

    fn pinhole() -> Camera {
        Camera::look_at_pinhole(Vec3::new(0.3, 0.5, 4.0), Vec3::ZERO, 4, 3, 0.7)
    }

    fn sample(camera: Camera) -> Capture {
        let frames = (0..3)
            .map(|i| Frame {
                file_path: format!("frames/{i:05}.exr"),
                object_to_world: Mat4::from_rotation_translation(
                    Quat::from_rotation_y(0.4 * i as f32),
                    Vec3::new(0.1 * i as f32, -0.2, 0.3),
                ),
                time_s: if i == 1 { None } else { Some(0.5 * i as f64) },
                mask_path: if i == 2 {
                    Some("masks/2.png".into())
                } else {
                    None
                },
            })
            .collect();
        Capture {
            dir: PathBuf::new(),
            camera,
            mesh: "mesh.obj".into(),
            color: ColorEncoding::Gamma(2.2),
            exposure: 0.5,
            frames,
            stage: Some(json!({"kind": "turntable", "deg_per_s": 12.5})),
            truth: None,
        }
    }

    fn assert_mat_close(a: &Mat4, b: &Mat4) {
        let (a, b) = (a.to_cols_array(), b.to_cols_array());
        for k in 0..16 {
            assert!((a[k] - b[k]).abs() < 1e-6, "{a:?} vs {b:?}");
        }
    }

    fn assert_same(loaded: &Capture, original: &Capture, dir: &Path) {
        assert_eq!(loaded.dir, dir);
        assert_eq!(loaded.camera.width, original.camera.width);
        assert_eq!(loaded.camera.height, original.camera.height);
        assert_eq!(loaded.camera.projection, original.camera.projection);
        assert_mat_close(
            &loaded.camera.camera_to_world,
            &original.camera.camera_to_world,
        );
        assert_eq!(loaded.mesh, original.mesh);
        assert_eq!(loaded.color, original.color);
        assert_eq!(loaded.exposure, original.exposure);
        assert_eq!(loaded.stage, original.stage);
        assert_eq!(loaded.truth, original.truth);
        assert_eq!(loaded.frames.len(), original.frames.len());
        for (l, o) in loaded.frames.iter().zip(&original.frames) {
            assert_eq!(l.file_path, o.file_path);
            assert_eq!(l.time_s, o.time_s);
            assert_eq!(l.mask_path, o.mask_path);
            assert_mat_close(&l.object_to_world, &o.object_to_world);
        }
    }

    #[test]
    fn save_load_round_trip_pinhole_and_orthographic() {
        let ortho = Camera::look_at_orthographic(Vec3::new(0.0, 1.0, 5.0), Vec3::ZERO, 8, 6, 2.4);
        for camera in [pinhole(), ortho] {
            let dir = tempfile::tempdir().unwrap();
            let mut original = sample(camera);
            original.truth = Some(json!({"env": "studio.exr", "scale": 1.0}));
            original.save(dir.path()).unwrap();
            // Both the folder and the file itself are accepted.
            let a = Capture::load(dir.path()).unwrap();
            let b = Capture::load(&dir.path().join("capture.json")).unwrap();
            assert_same(&a, &original, dir.path());
            assert_same(&b, &original, dir.path());
            assert_eq!(a.frame_path(2), dir.path().join("frames/00002.exr"));
            assert_eq!(a.mesh_path(), dir.path().join("mesh.obj"));

            // Only the spec's keys, in the spec's shapes.
            let text = std::fs::read_to_string(dir.path().join("capture.json")).unwrap();
            let v: Value = serde_json::from_str(&text).unwrap();
            assert_eq!(v["format"], "afm-capture/1");
            assert_eq!(v["color"], json!({"encoding": "gamma", "gamma": 2.2}));
            let cam = v["camera"].as_object().unwrap();
            let keys: Vec<&str> = cam.keys().map(String::as_str).collect();
            match camera.projection {
                Projection::Pinhole { .. } => {
                    assert_eq!(cam["model"], "pinhole");
                    assert!(!keys.contains(&"ortho_width"));
                    assert_eq!(keys.len(), 8, "{keys:?}");
                }
                Projection::Orthographic { .. } => {
                    assert_eq!(cam["model"], "orthographic");
                    assert_eq!(cam["ortho_width"], 2.4);
                    assert!(!keys.contains(&"fl_x"));
                    assert_eq!(keys.len(), 5, "{keys:?}");
                }
            }
            assert!(v["frames"][1].get("time_s").is_none());
            assert!(v["frames"][0].get("mask_path").is_none());
            // Row-major on disk: the translation is the last column of the first three rows.
            let t = camera.camera_to_world.w_axis;
            let m = &v["camera"]["camera_to_world"];
            assert!((m[0][3].as_f64().unwrap() - t.x as f64).abs() < 1e-6);
            assert!((m[2][3].as_f64().unwrap() - t.z as f64).abs() < 1e-6);
            assert_eq!(m[3], json!([0.0, 0.0, 0.0, 1.0]));
        }
    }

    fn write_json(dir: &Path, v: &Value) -> PathBuf {
        let path = dir.join("capture.json");
        std::fs::write(&path, serde_json::to_string_pretty(v).unwrap()).unwrap();
        path
    }

    fn identity_rows() -> Value {
        json!([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    }

    /// A hand-written capture.json, as another tool would produce it.
    fn handwritten(w: u32, h: u32, files: &[&str]) -> Value {
        json!({
            "format": "afm-capture/1",
            "camera": {
                "model": "pinhole", "w": w, "h": h,
                "fl_x": 10.0, "fl_y": 10.0, "cx": w as f64 / 2.0, "cy": h as f64 / 2.0,
                "camera_to_world": identity_rows(),
                "lens_notes": "unknown keys are ignored"
            },
            "mesh": "mesh.obj",
            "color": {"encoding": "srgb"},
            "frames": files.iter().map(|f| json!({
                "file_path": f,
                "object_to_world": [[1, 0, 0, 1], [0, 1, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]]
            })).collect::<Vec<_>>(),
            "rig": {"unknown": true}
        })
    }

    #[test]
    fn row_major_translation_loads_as_column_vector_transform() {
        let dir = tempfile::tempdir().unwrap();
        let path = write_json(dir.path(), &handwritten(4, 3, &["f.exr"]));
        let cap = Capture::load(&path).unwrap();
        let p = cap.frames[0].object_to_world.transform_point3(Vec3::ZERO);
        assert_eq!(p, Vec3::new(1.0, 2.0, 3.0));
        assert_eq!(cap.exposure, 1.0, "exposure is optional, default 1");
        assert_eq!(cap.color, ColorEncoding::Srgb);
        assert!(cap.stage.is_none() && cap.frames[0].time_s.is_none());
    }

    fn load_err(v: &Value) -> String {
        let dir = tempfile::tempdir().unwrap();
        let path = write_json(dir.path(), v);
        Capture::load(&path).unwrap_err().to_string()
    }

    #[test]
    fn bad_captures_are_errors_naming_file_and_key() {
        let good = handwritten(4, 3, &["a.exr", "b.exr"]);

        let mut v = good.clone();
        v.as_object_mut().unwrap().remove("camera");
        let e = load_err(&v);
        assert!(
            e.contains("capture.json") && e.contains("\"camera\"") && e.contains("missing"),
            "{e}"
        );

        let mut v = good.clone();
        v["format"] = json!("afm-capture/2");
        let e = load_err(&v);
        assert!(
            e.contains("capture.json") && e.contains("format") && e.contains("afm-capture/2"),
            "{e}"
        );

        let mut v = good.clone();
        v["frames"][1]["object_to_world"] =
            json!([[2, 0, 0, 0], [0, 2, 0, 0], [0, 0, 2, 0], [0, 0, 0, 1]]);
        let e = load_err(&v);
        assert!(
            e.contains("capture.json")
                && e.contains("frames[1].object_to_world")
                && e.contains("rigid"),
            "{e}"
        );

        let mut v = good.clone();
        v["frames"][1]
            .as_object_mut()
            .unwrap()
            .remove("object_to_world");
        let e = load_err(&v);
        assert!(
            e.contains("\"frames[1].object_to_world\"") && e.contains("missing"),
            "{e}"
        );

        let mut v = good.clone();
        v["frames"][0]["object_to_world"] =
            json!([[-1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]);
        let e = load_err(&v);
        assert!(
            e.contains("frames[0].object_to_world") && e.contains("determinant"),
            "{e}"
        );

        let mut v = good.clone();
        v["camera"]["camera_to_world"] =
            json!([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0.5, 0, 1]]);
        let e = load_err(&v);
        assert!(
            e.contains("camera.camera_to_world") && e.contains("last row"),
            "{e}"
        );

        let mut v = good.clone();
        v["camera"]["fl_x"] = json!(0.0);
        assert!(load_err(&v).contains("camera.fl_x"));
        let mut v = good.clone();
        v["camera"]["w"] = json!(0);
        assert!(load_err(&v).contains("camera.w"));
        let mut v = good.clone();
        v["camera"]["model"] = json!("orthographic");
        assert!(load_err(&v).contains("camera.ortho_width"));
        let mut v = good.clone();
        v["exposure"] = json!(-1.0);
        assert!(load_err(&v).contains("exposure"));
        let mut v = good.clone();
        v["frames"] = json!([]);
        assert!(load_err(&v).contains("frames"));
        let mut v = good.clone();
        v["color"] = json!({"encoding": "gamma"});
        assert!(load_err(&v).contains("color.gamma"));
        let mut v = good.clone();
        v.as_object_mut().unwrap().remove("mesh");
        assert!(load_err(&v).contains("\"mesh\""));

        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("capture.json"), "{ not json").unwrap();
        let e = Capture::load(dir.path()).unwrap_err().to_string();
        assert!(e.contains("capture.json") && e.contains("JSON"), "{e}");
    }

    fn capture_with(dir: &Path, w: u32, h: u32, files: &[&str]) -> Capture {
        let path = write_json(dir, &handwritten(w, h, files));
        Capture::load(&path).unwrap()
    }

    #[test]
    fn float_frames_load_as_linear_radiance_over_exposure() {
        let dir = tempfile::tempdir().unwrap();
        let mut cap = capture_with(dir.path(), 3, 2, &["frames/f.exr"]);
        cap.exposure = 2.0;
        let mut img = RgbImage::new(3, 2);
        img.data[4] = [4.0, 1.0, 0.5];
        write_exr_rgb(&dir.path().join("frames/f.exr"), &img).unwrap();
        let f = cap.load_frame(0).unwrap();
        assert_eq!((f.width, f.height), (3, 2));
        assert_eq!(f.radiance[4], [2.0, 0.5, 0.25]);
        assert!(f.valid.iter().all(|&v| v));
        assert!(cap.load_frame(1).is_err());
    }

    #[test]
    fn bad_frames_are_errors_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let cap = capture_with(
            dir.path(),
            4,
            3,
            &["wrong_size.exr", "nan.exr", "missing.exr"],
        );
        write_exr_rgb(&dir.path().join("wrong_size.exr"), &RgbImage::new(5, 3)).unwrap();
        let e = cap.load_frame(0).unwrap_err().to_string();
        assert!(
            e.contains("wrong_size.exr") && e.contains("5x3") && e.contains("4x3"),
            "{e}"
        );

        let mut img = RgbImage::new(4, 3);
        img.data[2 * 4 + 1] = [0.0, 0.0, f32::NAN]; // pixel (1, 2)
        write_exr_rgb(&dir.path().join("nan.exr"), &img).unwrap();
        let e = cap.load_frame(1).unwrap_err().to_string();
        assert!(
            e.contains("nan.exr") && e.contains("(1, 2)") && e.contains("NaN"),
            "{e}"
        );

        let e = cap.load_frame(2).unwrap_err().to_string();
        assert!(e.contains("missing.exr"), "{e}");
    }

    #[test]
    fn eight_bit_frames_decode_srgb_flag_saturation_and_apply_masks() {
        let dir = tempfile::tempdir().unwrap();
        let mut cap = capture_with(dir.path(), 3, 1, &["f.png"]);
        cap.exposure = 0.5;
        cap.frames[0].mask_path = Some("m.png".into());
        crate::io::write_png_rgb8(
            &dir.path().join("f.png"),
            3,
            1,
            &[[0, 10, 128], [200, 255, 3], [54, 54, 254]],
        )
        .unwrap();
        crate::io::write_png_gray8(&dir.path().join("m.png"), 3, 1, &[1, 255, 0]).unwrap();
        let f = cap.load_frame(0).unwrap();
        // IEC 61966-2-1 written out here, independent of io::srgb_decode.
        let srgb = |v: u8| {
            let c = v as f64 / 255.0;
            if c <= 0.04045 {
                c / 12.92
            } else {
                ((c + 0.055) / 1.055).powf(2.4)
            }
        };
        for (k, px) in [[0u8, 10, 128], [200, 255, 3], [54, 54, 254]]
            .iter()
            .enumerate()
        {
            for c in 0..3 {
                let expected = srgb(px[c]) / 0.5;
                assert!((f.radiance[k][c] as f64 - expected).abs() < 1e-6, "{k} {c}");
            }
        }
        // Pixel 1 has a saturated channel; pixel 2 is outside the mask.
        assert_eq!(f.valid, vec![true, false, false]);

        cap.frames[0].mask_path = None;
        cap.color = ColorEncoding::Gamma(2.0);
        cap.exposure = 1.0;
        let f = cap.load_frame(0).unwrap();
        assert_eq!(f.valid, vec![true, false, true]);
        assert!((f.radiance[0][2] - (128.0f32 / 255.0).powf(2.0)).abs() < 1e-6);

        cap.frames[0].mask_path = Some("small.png".into());
        crate::io::write_png_gray8(&dir.path().join("small.png"), 2, 1, &[1, 1]).unwrap();
        let e = cap.load_frame(0).unwrap_err().to_string();
        assert!(e.contains("small.png") && e.contains("2x1"), "{e}");
    }

    #[test]
    fn sixteen_bit_frames_decode_linearly_without_saturation_flags() {
        let dir = tempfile::tempdir().unwrap();
        let mut cap = capture_with(dir.path(), 2, 1, &["f16.png"]);
        cap.color = ColorEncoding::Linear;
        let img = image::ImageBuffer::<image::Rgb<u16>, _>::from_raw(
            2,
            1,
            vec![65535u16, 0, 32768, 1000, 2000, 3000],
        )
        .unwrap();
        img.save(dir.path().join("f16.png")).unwrap();
        let f = cap.load_frame(0).unwrap();
        assert!((f.radiance[0][2] - 32768.0 / 65535.0).abs() < 1e-7);
        assert!((f.radiance[1][1] - 2000.0 / 65535.0).abs() < 1e-7);
        assert_eq!(f.valid, vec![true, true]);
    }
}
