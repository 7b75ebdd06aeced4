//! File primitives shared by every format: atomic writes, safe relative paths, float RGB
//! images (EXR / Radiance HDR), named-channel EXR files, 8-bit PNG, the sRGB transfer
//! function and equirectangular environment maps (see `shared/spec/formats.md`).

use std::io::{Cursor, Write};
use std::path::{Component, Path, PathBuf};

use crate::{Error, Result};

/// Writes `bytes` to `path` atomically: the data goes to a sibling temporary file
/// `<name>.tmp-<pid>`, which is fsynced and then renamed over `path`, so a reader never
/// sees a half-written file (a crash leaves either the old file or the new one).
/// Missing parent folders are created.
pub fn atomic_write(path: &Path, bytes: &[u8]) -> Result<()> {
    let name = path
        .file_name()
        .ok_or_else(|| Error::invalid(format!("{}: not a file path", path.display())))?;
    let parent = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    std::fs::create_dir_all(&parent).map_err(|e| Error::io(&parent, e))?;
    let mut tmp_name = name.to_os_string();
    tmp_name.push(format!(".tmp-{}", std::process::id()));
    // The temporary file is a sibling so that the rename stays on one file system
    // (rename across file systems is not atomic, and fails).
    let tmp = parent.join(tmp_name);
    let written = (|| -> std::io::Result<()> {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        // Without the fsync a crash after the rename could leave an empty file in place.
        f.sync_all()?;
        Ok(())
    })();
    if let Err(e) = written {
        let _ = std::fs::remove_file(&tmp);
        return Err(Error::io(&tmp, e));
    }
    if let Err(e) = std::fs::rename(&tmp, path) {
        let _ = std::fs::remove_file(&tmp);
        return Err(Error::io(path, e));
    }
    // Persist the rename itself; best effort, as not every platform can open a folder.
    if let Ok(d) = std::fs::File::open(&parent) {
        let _ = d.sync_all();
    }
    Ok(())
}

/// Joins a relative path read from a file (a `file_path` that afm is about to write to)
/// onto `root`, refusing anything that could land outside `root`: an empty path, an
/// absolute path (or a Windows drive / UNC prefix) and any `..` component. Both `/` and
/// `\` count as separators, because such files are also written on Windows.
pub fn safe_join(root: &Path, relative: &str) -> Result<PathBuf> {
    let refuse = |why: &str| {
        Error::invalid(format!(
            "refusing path {relative:?} (relative to {}): {why}",
            root.display()
        ))
    };
    if relative.is_empty() {
        return Err(refuse("the path is empty"));
    }
    if relative.starts_with('/') || relative.starts_with('\\') {
        return Err(refuse("absolute paths are not allowed"));
    }
    let b = relative.as_bytes();
    if b.len() >= 2 && b[1] == b':' && b[0].is_ascii_alphabetic() {
        return Err(refuse("a drive letter makes the path absolute"));
    }
    let mut named = false;
    for part in relative.split(['/', '\\']) {
        match part {
            ".." => return Err(refuse("\"..\" components are not allowed")),
            "" | "." => {}
            _ => named = true,
        }
    }
    let rel = Path::new(relative);
    // The string checks above cover this platform's rules too; this is the belt to them.
    if rel.is_absolute()
        || rel.components().any(|c| {
            matches!(
                c,
                Component::Prefix(_) | Component::RootDir | Component::ParentDir
            )
        })
    {
        return Err(refuse("the path is not a plain relative path"));
    }
    if !named {
        return Err(refuse("the path names no file"));
    }
    Ok(root.join(rel))
}

/// A linear float RGB image, row-major with the top row first.
#[derive(Clone, Debug, PartialEq)]
pub struct RgbImage {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `width * height` pixels; pixel `(x, y)` is at `y * width + x`.
    pub data: Vec<[f32; 3]>,
}

impl RgbImage {
    /// A black image.
    pub fn new(width: u32, height: u32) -> Self {
        RgbImage {
            width,
            height,
            data: vec![[0.0; 3]; width as usize * height as usize],
        }
    }

    /// The pixel at `(x, y)`.
    pub fn get(&self, x: u32, y: u32) -> [f32; 3] {
        self.data[y as usize * self.width as usize + x as usize]
    }
}

/// True when `bytes` start with the OpenEXR magic number.
pub(crate) fn is_exr(bytes: &[u8]) -> bool {
    bytes.starts_with(&[0x76, 0x2f, 0x31, 0x01])
}

/// True when `bytes` start like a Radiance RGBE file (`#?RADIANCE`, `#?RGBE`).
pub(crate) fn is_radiance_hdr(bytes: &[u8]) -> bool {
    bytes.starts_with(b"#?")
}

/// Reads a float RGB image: OpenEXR (the first layer's `R`, `G`, `B` channels, or a single
/// `Y` channel as gray) or Radiance HDR. The format is recognised by its magic number, not
/// by the file name. Any NaN, infinite or negative value is an error naming the file and the
/// pixel `(x, y)`, because radiance cannot be any of these and one such value would poison
/// every sum it enters.
pub fn read_rgb_f32(path: &Path) -> Result<RgbImage> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    decode_rgb_f32(path, &bytes)
}

/// [`read_rgb_f32`] on bytes already read from `path`.
pub(crate) fn decode_rgb_f32(path: &Path, bytes: &[u8]) -> Result<RgbImage> {
    let img = if is_exr(bytes) {
        decode_exr_rgb(path, bytes)?
    } else if is_radiance_hdr(bytes) {
        let dynamic = image::load_from_memory_with_format(bytes, image::ImageFormat::Hdr)
            .map_err(|e| Error::format(path, format!("cannot decode Radiance HDR: {e}")))?;
        let rgb = dynamic.into_rgb32f();
        RgbImage {
            width: rgb.width(),
            height: rgb.height(),
            data: rgb.pixels().map(|p| p.0).collect(),
        }
    } else {
        return Err(Error::format(
            path,
            "not an OpenEXR or Radiance HDR file (unrecognised magic number)",
        ));
    };
    check_radiance(path, &img)?;
    Ok(img)
}

/// Errors on the first NaN, infinite or negative value of `img`, naming the pixel.
pub(crate) fn check_radiance(path: &Path, img: &RgbImage) -> Result<()> {
    let w = img.width.max(1) as usize;
    for (k, px) in img.data.iter().enumerate() {
        for (c, &v) in px.iter().enumerate() {
            if !v.is_finite() || v < 0.0 {
                let what = if v.is_nan() {
                    "NaN"
                } else if !v.is_finite() {
                    "infinite"
                } else {
                    "negative"
                };
                return Err(Error::format(
                    path,
                    format!(
                        "pixel ({}, {}) has a {what} value {v} in channel {}; radiance must be finite and >= 0",
                        k % w,
                        k / w,
                        ["R", "G", "B"][c]
                    ),
                ));
            }
        }
    }
    Ok(())
}

/// `(width, height, [(channel name, values)])` of one EXR layer, values row-major, top row first.
pub type ExrChannels = (u32, u32, Vec<(String, Vec<f32>)>);

fn exr_error(path: &Path, e: exr::error::Error) -> Error {
    Error::format(path, format!("cannot read OpenEXR: {e}"))
}

fn decode_exr_channels(path: &Path, bytes: &[u8]) -> Result<ExrChannels> {
    use exr::prelude::{read, ReadChannels, ReadLayers};
    let image = read()
        .no_deep_data()
        .largest_resolution_level()
        .all_channels()
        .first_valid_layer()
        .all_attributes()
        .from_buffered(Cursor::new(bytes))
        .map_err(|e| exr_error(path, e))?;
    let layer = image.layer_data;
    let (w, h) = (layer.size.width(), layer.size.height());
    let channels = layer
        .channel_data
        .list
        .into_iter()
        .map(|c| (c.name.to_string(), c.sample_data.values_as_f32().collect()))
        .collect();
    Ok((w as u32, h as u32, channels))
}

fn decode_exr_rgb(path: &Path, bytes: &[u8]) -> Result<RgbImage> {
    let (width, height, channels) = decode_exr_channels(path, bytes)?;
    let find = |name: &str| channels.iter().find(|(n, _)| n == name).map(|(_, v)| v);
    let n = width as usize * height as usize;
    let data = match (find("R"), find("G"), find("B"), find("Y")) {
        (Some(r), Some(g), Some(b), _) => (0..n).map(|k| [r[k], g[k], b[k]]).collect(),
        (_, _, _, Some(y)) => y.iter().map(|&v| [v, v, v]).collect(),
        _ => {
            let names: Vec<&str> = channels.iter().map(|(n, _)| n.as_str()).collect();
            return Err(Error::format(
                path,
                format!("first layer has neither R, G, B nor Y channels (found {names:?})"),
            ));
        }
    };
    Ok(RgbImage {
        width,
        height,
        data,
    })
}

/// Writes `img` as a 32-bit float RGB OpenEXR file, atomically.
pub fn write_exr_rgb(path: &Path, img: &RgbImage) -> Result<()> {
    let n = img.width as usize * img.height as usize;
    if img.data.len() != n {
        return Err(Error::invalid(format!(
            "{}: image data has {} pixels, expected {}x{} = {n}",
            path.display(),
            img.data.len(),
            img.width,
            img.height
        )));
    }
    let split = |c: usize| img.data.iter().map(|p| p[c]).collect::<Vec<f32>>();
    let (r, g, b) = (split(0), split(1), split(2));
    write_exr_channels(
        path,
        img.width,
        img.height,
        &[("R", &r), ("G", &g), ("B", &b)],
    )
}

/// Writes an OpenEXR file with arbitrary named 32-bit float channels (each `width * height`
/// values, row-major, top row first), atomically. The file stores the channels sorted by
/// name, as OpenEXR requires.
pub fn write_exr_channels(
    path: &Path,
    width: u32,
    height: u32,
    channels: &[(&str, &[f32])],
) -> Result<()> {
    use exr::prelude::{
        AnyChannel, AnyChannels, Encoding, FlatSamples, Image, Layer, LayerAttributes, SmallVec,
        WritableImage,
    };
    let bad = |what: String| Error::invalid(format!("{}: {what}", path.display()));
    if width == 0 || height == 0 {
        return Err(bad(format!("cannot write an empty {width}x{height} image")));
    }
    if channels.is_empty() {
        return Err(bad("no channels to write".into()));
    }
    let n = width as usize * height as usize;
    let mut list: SmallVec<[AnyChannel<FlatSamples>; 4]> = SmallVec::new();
    for (k, (name, values)) in channels.iter().enumerate() {
        if name.is_empty() {
            return Err(bad(format!("channel {k} has an empty name")));
        }
        if channels[..k].iter().any(|(other, _)| other == name) {
            return Err(bad(format!("channel {name:?} appears twice")));
        }
        if values.len() != n {
            return Err(bad(format!(
                "channel {name:?} has {} values, expected {width}x{height} = {n}",
                values.len()
            )));
        }
        list.push(AnyChannel::new(*name, FlatSamples::F32(values.to_vec())));
    }
    // Zip-compressed scan lines: lossless, compact for float data and readable by every
    // OpenEXR reader (tiles are not).
    let layer = Layer::new(
        (width as usize, height as usize),
        LayerAttributes::default(),
        Encoding::SMALL_LOSSLESS,
        AnyChannels::sort(list),
    );
    let mut buf = Cursor::new(Vec::new());
    Image::from_layer(layer)
        .write()
        .to_buffered(&mut buf)
        .map_err(|e| bad(format!("cannot encode OpenEXR: {e}")))?;
    atomic_write(path, &buf.into_inner())
}

/// Reads every channel of the first layer of an OpenEXR file as `f32`:
/// `(width, height, [(name, values)])`, channels in file order (sorted by name),
/// values row-major with the top row first.
pub fn read_exr_channels(path: &Path) -> Result<ExrChannels> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    if !is_exr(&bytes) {
        return Err(Error::format(
            path,
            "not an OpenEXR file (bad magic number)",
        ));
    }
    decode_exr_channels(path, &bytes)
}

fn write_png(
    path: &Path,
    width: u32,
    height: u32,
    bytes: &[u8],
    color: image::ExtendedColorType,
) -> Result<()> {
    use image::ImageEncoder;
    let mut buf = Vec::new();
    image::codecs::png::PngEncoder::new(&mut buf)
        .write_image(bytes, width, height, color)
        .map_err(|e| Error::invalid(format!("{}: cannot encode PNG: {e}", path.display())))?;
    atomic_write(path, &buf)
}

fn check_len(path: &Path, width: u32, height: u32, len: usize) -> Result<()> {
    let n = width as usize * height as usize;
    if len != n || n == 0 {
        return Err(Error::invalid(format!(
            "{}: {len} pixels given for a {width}x{height} image",
            path.display()
        )));
    }
    Ok(())
}

/// Writes an 8-bit RGB PNG (row-major, top row first), atomically.
pub fn write_png_rgb8(path: &Path, width: u32, height: u32, rgb: &[[u8; 3]]) -> Result<()> {
    check_len(path, width, height, rgb.len())?;
    write_png(
        path,
        width,
        height,
        rgb.as_flattened(),
        image::ExtendedColorType::Rgb8,
    )
}

/// Writes an 8-bit grayscale PNG (row-major, top row first), atomically.
pub fn write_png_gray8(path: &Path, width: u32, height: u32, gray: &[u8]) -> Result<()> {
    check_len(path, width, height, gray.len())?;
    write_png(path, width, height, gray, image::ExtendedColorType::L8)
}

/// The sRGB transfer function (IEC 61966-2-1), linear to encoded, on `[0, 1]`.
/// Computed in `f64` so that an encode/decode round trip is exact to `f32` precision.
pub fn srgb_encode(linear: f32) -> f32 {
    let l = linear as f64;
    let e = if l <= 0.0031308 {
        12.92 * l
    } else {
        1.055 * l.powf(1.0 / 2.4) - 0.055
    };
    e as f32
}

/// The inverse sRGB transfer function (IEC 61966-2-1), encoded to linear, on `[0, 1]`.
pub fn srgb_decode(encoded: f32) -> f32 {
    let e = encoded as f64;
    let l = if e <= 0.04045 {
        e / 12.92
    } else {
        ((e + 0.055) / 1.055).powf(2.4)
    };
    l as f32
}

/// Reads an equirectangular environment map ([`read_rgb_f32`]) and checks that it is 2:1
/// (width = 2 x height), the only shape the lat-long convention of the spec allows.
pub fn read_envmap_equirect(path: &Path) -> Result<RgbImage> {
    let img = read_rgb_f32(path)?;
    if img.height == 0 || img.width != 2 * img.height {
        return Err(Error::format(
            path,
            format!(
                "environment map is {}x{}, expected 2:1 (width = 2 x height) equirectangular",
                img.width, img.height
            ),
        ));
    }
    Ok(img)
}

#[cfg(test)]
mod tests {
    use super::*;

    const ENVMAPS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared/data/envmaps/");

    #[test]
    fn safe_join_refuses_escapes_and_accepts_plain_relative_paths() {
        let root = Path::new("/tmp/out");
        for bad in [
            "/etc/x",
            "../x",
            "a/../../x",
            "",
            ".",
            "a\\..\\x",
            "C:/x",
            "\\\\srv\\x",
        ] {
            let err = safe_join(root, bad).expect_err(bad).to_string();
            assert!(err.contains(&format!("{bad:?}")), "{err}");
        }
        assert_eq!(
            safe_join(root, "frames/0.exr").unwrap(),
            Path::new("/tmp/out/frames/0.exr")
        );
        assert_eq!(
            safe_join(root, "./a.png").unwrap(),
            Path::new("/tmp/out/./a.png")
        );
    }

    #[test]
    fn atomic_write_creates_parents_replaces_and_leaves_no_temp_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sub/deeper/file.bin");
        atomic_write(&path, b"first").unwrap();
        atomic_write(&path, b"second").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"second");
        let names: Vec<_> = std::fs::read_dir(path.parent().unwrap())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, vec![std::ffi::OsString::from("file.bin")]);
    }

    #[test]
    fn srgb_matches_the_piecewise_definition_and_round_trips() {
        for v in 0..=255u32 {
            // The f32 an 8-bit value becomes, as load_frame computes it.
            let x = v as f32 / 255.0;
            let c = x as f64;
            // IEC 61966-2-1, written out independently of the implementation.
            let expected = if c <= 0.04045 {
                c / 12.92
            } else {
                ((c + 0.055) / 1.055).powf(2.4)
            };
            let got = srgb_decode(x) as f64;
            // Only the final rounding to f32 may differ (half an ulp, 6e-8 relative).
            assert!(
                (got - expected).abs() <= 6e-8 * expected,
                "{v}: {got} vs {expected}"
            );
            let back = srgb_encode(srgb_decode(x));
            // One f32 ulp near 1 is 1.2e-7; the round trip stays within it.
            assert!((back - x).abs() <= 1.2e-7, "{v}: {back} vs {x}");
        }
        assert_eq!(srgb_decode(0.0), 0.0);
        assert!((srgb_decode(1.0) - 1.0).abs() < 1e-7);
        // Both branches meet at the breakpoint.
        assert!((srgb_decode(0.04045) - 0.04045 / 12.92).abs() < 1e-7);
    }

    #[test]
    fn exr_channels_round_trip_with_33_channels() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ndf.exr");
        let (w, h) = (5u32, 3u32);
        let names: Vec<String> = (0..32)
            .map(|k| format!("D_{k}"))
            .chain(["lambda".to_string()])
            .collect();
        let values: Vec<Vec<f32>> = (0..33)
            .map(|c| {
                (0..15)
                    .map(|k| c as f32 * 100.0 + k as f32 * 0.25)
                    .collect()
            })
            .collect();
        let channels: Vec<(&str, &[f32])> = names
            .iter()
            .zip(&values)
            .map(|(n, v)| (n.as_str(), v.as_slice()))
            .collect();
        write_exr_channels(&path, w, h, &channels).unwrap();
        let (rw, rh, read) = read_exr_channels(&path).unwrap();
        assert_eq!((rw, rh), (w, h));
        assert_eq!(read.len(), 33);
        for (name, vals) in names.iter().zip(&values) {
            let got = &read.iter().find(|(n, _)| n == name).expect(name).1;
            assert_eq!(got, vals, "{name}");
        }
    }

    #[test]
    fn exr_rgb_round_trip_and_gray_y_channel() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("rgb.exr");
        let mut img = RgbImage::new(4, 2);
        for (k, p) in img.data.iter_mut().enumerate() {
            *p = [k as f32, 0.5 * k as f32, 1e4 + k as f32];
        }
        write_exr_rgb(&path, &img).unwrap();
        assert_eq!(read_rgb_f32(&path).unwrap(), img);
        // Row-major, top row first: pixel (1, 1) is index 5.
        assert_eq!(
            read_rgb_f32(&path).unwrap().get(1, 1),
            [5.0, 2.5, 1e4 + 5.0]
        );

        let gray = dir.path().join("y.exr");
        write_exr_channels(&gray, 2, 1, &[("Y", &[0.25, 3.0])]).unwrap();
        assert_eq!(read_rgb_f32(&gray).unwrap().data, vec![[0.25; 3], [3.0; 3]]);
    }

    #[test]
    fn non_finite_or_negative_pixels_are_errors_naming_file_and_pixel() {
        let dir = tempfile::tempdir().unwrap();
        for (bad, what) in [
            (f32::NAN, "NaN"),
            (f32::INFINITY, "infinite"),
            (-0.5, "negative"),
        ] {
            let path = dir.path().join("bad.exr");
            let mut img = RgbImage::new(3, 2);
            // Pixel (x, y) = (2, 1) of a 3-wide image is index 1 * 3 + 2.
            img.data[5] = [0.0, bad, 0.0];
            write_exr_rgb(&path, &img).unwrap();
            let err = read_rgb_f32(&path).unwrap_err().to_string();
            assert!(
                err.contains("bad.exr") && err.contains("(2, 1)") && err.contains(what),
                "{err}"
            );
        }
    }

    #[test]
    fn radiance_hdr_reads_as_float_rgb() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sky.hdr");
        // RGBE keeps 8 mantissa bits: powers of two survive exactly.
        let px = [[1.0, 0.5, 0.25], [4.0, 2.0, 0.0]].map(image::Rgb);
        let mut buf = Vec::new();
        image::codecs::hdr::HdrEncoder::new(&mut buf)
            .encode(&px, 2, 1)
            .unwrap();
        std::fs::write(&path, buf).unwrap();
        let img = read_envmap_equirect(&path).unwrap();
        assert_eq!((img.width, img.height), (2, 1));
        assert_eq!(img.data, vec![[1.0, 0.5, 0.25], [4.0, 2.0, 0.0]]);
        std::fs::write(&path, b"not an image").unwrap();
        let e = read_rgb_f32(&path).unwrap_err().to_string();
        assert!(e.contains("sky.hdr"), "{e}");
    }

    #[test]
    fn envmap_must_be_two_to_one() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("wide.exr");
        write_exr_rgb(&path, &RgbImage::new(6, 2)).unwrap();
        let err = read_envmap_equirect(&path).unwrap_err().to_string();
        assert!(
            err.contains("wide.exr") && err.contains("6x2") && err.contains("2:1"),
            "{err}"
        );
        let ok = dir.path().join("ok.exr");
        write_exr_rgb(&ok, &RgbImage::new(4, 2)).unwrap();
        assert_eq!(read_envmap_equirect(&ok).unwrap().width, 4);
    }

    #[test]
    fn png_writers_produce_decodable_files() {
        let dir = tempfile::tempdir().unwrap();
        let rgb = dir.path().join("c.png");
        write_png_rgb8(&rgb, 2, 1, &[[1, 2, 3], [250, 251, 252]]).unwrap();
        let img = image::open(&rgb).unwrap().into_rgb8();
        assert_eq!(img.as_raw(), &vec![1, 2, 3, 250, 251, 252]);
        let gray = dir.path().join("g.png");
        write_png_gray8(&gray, 1, 2, &[0, 255]).unwrap();
        assert_eq!(
            image::open(&gray).unwrap().into_luma8().as_raw(),
            &vec![0, 255]
        );
        assert!(write_png_gray8(&gray, 2, 2, &[0]).is_err());
    }

    #[test]
    fn real_studio_envmap_reads_with_the_documented_statistics() {
        let path = PathBuf::from(ENVMAPS).join("studio.exr");
        if !path.exists() {
            println!("skipping: {} not present", path.display());
            return;
        }
        let img = read_envmap_equirect(&path).unwrap();
        assert_eq!((img.width, img.height), (1024, 512));
        assert!(img
            .data
            .iter()
            .flatten()
            .all(|v| v.is_finite() && *v >= 0.0));
        let (mut num, mut den, mut max) = (0.0f64, 0.0f64, 0.0f64);
        for j in 0..img.height {
            let theta = std::f64::consts::PI * (j as f64 + 0.5) / img.height as f64;
            let w = theta.sin();
            for i in 0..img.width {
                let [r, g, b] = img.get(i, j);
                let lum = 0.2126 * r as f64 + 0.7152 * g as f64 + 0.0722 * b as f64;
                num += w * lum;
                den += w;
                max = max.max(lum);
            }
        }
        let mean = num / den;
        // shared/data/README.md: studio.exr luminance max 111, solid-angle weighted mean 0.34.
        assert!((mean - 0.34).abs() <= 0.05 * 0.34, "mean luminance {mean}");
        assert!((max - 111.0).abs() <= 0.05 * 111.0, "max luminance {max}");
    }
}
