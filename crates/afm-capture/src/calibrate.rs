//! Camera calibration by Zhang's method (Z. Zhang, "A flexible new technique for camera
//! calibration", PAMI 2000), as the paper calibrated its camera.
//!
//! 1. **Corners**: checkerboard inner corners ("X-junctions") in a grayscale image: the
//!    saddle response `-(Lxx Lyy - Lxy^2)` of the Gaussian-blurred image, non-maximum
//!    suppression, a ring test (exactly two dark and two bright arcs around the candidate),
//!    gradient-orthogonality sub-pixel refinement (the `cornerSubPix` iteration), then
//!    ordering into the `cols x rows` grid by growing it from a seed corner
//!    ([`find_corners`]).
//! 2. **Homographies**: board plane to image per view by normalised DLT, refined by
//!    Levenberg–Marquardt on the reprojection error ([`homography`]).
//! 3. **Closed form**: the image of the absolute conic `B = K^-T K^-1` from the homographies,
//!    with zero skew imposed, gives `fx, fy, cx, cy` ([`closed_form`]); each view's pose
//!    follows from `K^-1 H` ([`view_pose`]).
//! 4. **Refinement**: all intrinsics, radial distortion `k1, k2` and every view's pose by
//!    Levenberg–Marquardt on the reprojection error ([`calibrate`]).
//!
//! Pixel coordinates follow the capture spec: pixel `(x, y)` has its centre at
//! `(x + 0.5, y + 0.5)`, so `cx, cy` can be written into a `capture.json` as they are.
//! Distortion is the radial model on normalised coordinates:
//! `x_d = x (1 + k1 r^2 + k2 r^4)`, `u = fx x_d + cx`.
//!
//! Intrinsics are stored as JSON (`afm-intrinsics/1`, [`Intrinsics::save`]):
//! `{"format": "afm-intrinsics/1", "w": 640, "h": 480, "fl_x": .., "fl_y": .., "cx": ..,
//! "cy": .., "k1": .., "k2": .., "rms_px": .., "views": 12}` (`rms_px` and `views` optional).

use std::path::{Path, PathBuf};

use glam::{DMat3, DVec2, DVec3};
use serde::{Deserialize, Serialize};

use crate::linalg::{
    levenberg_marquardt, nearest_rotation, null_vector, rotation_from_vector, vector_from_rotation,
    LmOptions,
};
use crate::{Error, Result};

/// The value of the `format` key of an intrinsics file.
pub const INTRINSICS_FORMAT: &str = "afm-intrinsics/1";

/// A grayscale image, row-major, top row first, values about `[0, 1]`.
#[derive(Clone, Debug, PartialEq)]
pub struct GrayImage {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `width * height` values.
    pub data: Vec<f32>,
}

impl GrayImage {
    /// A constant image.
    pub fn new(width: u32, height: u32, value: f32) -> Self {
        GrayImage {
            width,
            height,
            data: vec![value; width as usize * height as usize],
        }
    }

    /// Reads any image the `image` crate decodes, as luma in `[0, 1]` (no linearisation:
    /// corner positions do not depend on the tone curve).
    pub fn load(path: &Path) -> Result<GrayImage> {
        let img =
            image::open(path).map_err(|e| Error::input(path, format!("cannot read image: {e}")))?;
        let luma = img.into_luma16();
        Ok(GrayImage {
            width: luma.width(),
            height: luma.height(),
            data: luma.pixels().map(|p| p.0[0] as f32 / 65535.0).collect(),
        })
    }

    /// Luma from linear or encoded RGB (Rec. 709 weights).
    pub fn from_rgb(width: u32, height: u32, rgb: &[[f32; 3]]) -> Self {
        GrayImage {
            width,
            height,
            data: rgb
                .iter()
                .map(|p| 0.2126 * p[0] + 0.7152 * p[1] + 0.0722 * p[2])
                .collect(),
        }
    }

    /// Writes an 8-bit PNG (values clamped to `[0, 1]`).
    pub fn save_png(&self, path: &Path) -> Result<()> {
        let bytes: Vec<u8> = self
            .data
            .iter()
            .map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
            .collect();
        afm_core::io::write_png_gray8(path, self.width, self.height, &bytes)?;
        Ok(())
    }

    /// The value at integer `(x, y)`, clamped to the border.
    pub fn at(&self, x: i64, y: i64) -> f32 {
        let xi = x.clamp(0, self.width as i64 - 1) as usize;
        let yi = y.clamp(0, self.height as i64 - 1) as usize;
        self.data[yi * self.width as usize + xi]
    }

    /// Bilinear value at continuous *index* coordinates (pixel `(x, y)` is at `(x, y)`).
    pub fn bilinear(&self, x: f64, y: f64) -> f32 {
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = ((x - x0) as f32, (y - y0) as f32);
        let (x0, y0) = (x0 as i64, y0 as i64);
        let a = self.at(x0, y0) * (1.0 - fx) + self.at(x0 + 1, y0) * fx;
        let b = self.at(x0, y0 + 1) * (1.0 - fx) + self.at(x0 + 1, y0 + 1) * fx;
        a * (1.0 - fy) + b * fy
    }
}

/// Separable Gaussian blur (border clamped), `sigma` in pixels.
pub fn gaussian_blur(img: &GrayImage, sigma: f64) -> GrayImage {
    if sigma <= 0.0 {
        return img.clone();
    }
    let r = (3.0 * sigma).ceil() as i64;
    let kernel: Vec<f32> = (-r..=r)
        .map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp() as f32)
        .collect();
    let sum: f32 = kernel.iter().sum();
    let kernel: Vec<f32> = kernel.iter().map(|k| k / sum).collect();
    let (w, h) = (img.width as i64, img.height as i64);
    let mut tmp = vec![0.0f32; img.data.len()];
    for y in 0..h {
        for x in 0..w {
            let mut s = 0.0;
            for (k, kv) in kernel.iter().enumerate() {
                s += kv * img.at(x + k as i64 - r, y);
            }
            tmp[(y * w + x) as usize] = s;
        }
    }
    let tmp = GrayImage {
        width: img.width,
        height: img.height,
        data: tmp,
    };
    let mut out = vec![0.0f32; img.data.len()];
    for y in 0..h {
        for x in 0..w {
            let mut s = 0.0;
            for (k, kv) in kernel.iter().enumerate() {
                s += kv * tmp.at(x, y + k as i64 - r);
            }
            out[(y * w + x) as usize] = s;
        }
    }
    GrayImage {
        width: img.width,
        height: img.height,
        data: out,
    }
}

/// A planar checkerboard: `cols x rows` *inner* corners, `square` world units apart.
/// Corner `(i, j)` (column `i`, row `j`) is at board point `(i * square, j * square, 0)`
/// and has index `j * cols + i`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Board {
    /// Inner corners along a row.
    pub cols: usize,
    /// Inner corners along a column.
    pub rows: usize,
    /// Side of a square in world units.
    pub square: f64,
}

impl Board {
    /// Parses `COLSxROWS` (e.g. `9x6`) with the square size.
    pub fn parse(spec: &str, square: f64) -> Result<Board> {
        let bad = |what: &str| Error::Invalid(format!("board {spec:?}: {what}"));
        let (c, r) = spec
            .split_once(['x', 'X'])
            .ok_or_else(|| bad("expected COLSxROWS inner corners, e.g. 9x6"))?;
        let cols: usize = c.trim().parse().map_err(|_| bad("COLS is not a number"))?;
        let rows: usize = r.trim().parse().map_err(|_| bad("ROWS is not a number"))?;
        if cols < 3 || rows < 3 {
            return Err(bad("a board needs at least 3x3 inner corners"));
        }
        if !(square.is_finite() && square > 0.0) {
            return Err(Error::Invalid(format!(
                "square size {square} must be positive"
            )));
        }
        Ok(Board { cols, rows, square })
    }

    /// Number of inner corners.
    pub fn len(&self) -> usize {
        self.cols * self.rows
    }

    /// Always false (a board has at least 3x3 corners).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The corners on the board plane, in index order.
    pub fn points(&self) -> Vec<DVec2> {
        (0..self.rows)
            .flat_map(|j| (0..self.cols).map(move |i| DVec2::new(i as f64, j as f64) * self.square))
            .collect()
    }
}

/// Pinhole intrinsics with radial distortion, in pixels (pixel centres at `x + 0.5`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    /// Image width in pixels.
    pub w: u32,
    /// Image height in pixels.
    pub h: u32,
    /// Focal length along x, pixels.
    pub fl_x: f64,
    /// Focal length along y, pixels.
    pub fl_y: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
    /// Radial distortion, `r^2` coefficient.
    #[serde(default)]
    pub k1: f64,
    /// Radial distortion, `r^4` coefficient.
    #[serde(default)]
    pub k2: f64,
}

#[derive(Serialize, Deserialize)]
struct IntrinsicsFile {
    format: String,
    #[serde(flatten)]
    intrinsics: Intrinsics,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    rms_px: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    views: Option<usize>,
}

impl Intrinsics {
    /// The camera matrix `K` (zero skew).
    pub fn k(&self) -> DMat3 {
        DMat3::from_cols(
            DVec3::new(self.fl_x, 0.0, 0.0),
            DVec3::new(0.0, self.fl_y, 0.0),
            DVec3::new(self.cx, self.cy, 1.0),
        )
    }

    /// Applies the radial distortion to normalised coordinates.
    pub fn distort(&self, p: DVec2) -> DVec2 {
        let r2 = p.length_squared();
        p * (1.0 + self.k1 * r2 + self.k2 * r2 * r2)
    }

    /// Inverts [`Intrinsics::distort`] by fixed-point iteration (exact for zero distortion).
    pub fn undistort(&self, pd: DVec2) -> DVec2 {
        let mut p = pd;
        for _ in 0..20 {
            let r2 = p.length_squared();
            let f = 1.0 + self.k1 * r2 + self.k2 * r2 * r2;
            if f.abs() < 1e-6 {
                break;
            }
            p = pd / f;
        }
        p
    }

    /// Projects a camera-space point (OpenCV axes) to distorted pixel coordinates.
    pub fn project(&self, p_cam: DVec3) -> DVec2 {
        let n = DVec2::new(p_cam.x / p_cam.z, p_cam.y / p_cam.z);
        let d = self.distort(n);
        DVec2::new(self.fl_x * d.x + self.cx, self.fl_y * d.y + self.cy)
    }

    /// Undistorted normalised coordinates of a (distorted) pixel position.
    pub fn normalized(&self, px: DVec2) -> DVec2 {
        self.undistort(DVec2::new(
            (px.x - self.cx) / self.fl_x,
            (px.y - self.cy) / self.fl_y,
        ))
    }

    /// Checks the values are usable (positive focal lengths and size, finite values).
    pub fn validate(&self, path: &Path) -> Result<()> {
        let vals = [self.fl_x, self.fl_y, self.cx, self.cy, self.k1, self.k2];
        if self.w == 0 || self.h == 0 {
            return Err(Error::input(path, "\"w\" and \"h\" must be positive"));
        }
        if !(self.fl_x > 0.0 && self.fl_y > 0.0) || vals.iter().any(|v| !v.is_finite()) {
            return Err(Error::input(
                path,
                "\"fl_x\", \"fl_y\" must be positive and every value finite",
            ));
        }
        Ok(())
    }

    /// Writes an `afm-intrinsics/1` file (atomically), with the calibration's RMS
    /// reprojection error and view count when known.
    pub fn save(&self, path: &Path, rms_px: Option<f64>, views: Option<usize>) -> Result<()> {
        let file = IntrinsicsFile {
            format: INTRINSICS_FORMAT.into(),
            intrinsics: *self,
            rms_px,
            views,
        };
        let mut text = serde_json::to_string_pretty(&file)
            .map_err(|e| Error::input(path, format!("cannot serialise: {e}")))?;
        text.push('\n');
        afm_core::io::atomic_write(path, text.as_bytes())?;
        Ok(())
    }

    /// Reads an `afm-intrinsics/1` file; errors name the file and the key.
    pub fn load(path: &Path) -> Result<Intrinsics> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::File {
            path: path.to_path_buf(),
            source: e,
        })?;
        let file: IntrinsicsFile = serde_json::from_str(&text)
            .map_err(|e| Error::input(path, format!("not an intrinsics file: {e}")))?;
        if file.format != INTRINSICS_FORMAT {
            return Err(Error::input(
                path,
                format!(
                    "\"format\" is {:?}, expected {INTRINSICS_FORMAT:?}",
                    file.format
                ),
            ));
        }
        file.intrinsics.validate(path)?;
        Ok(file.intrinsics)
    }

    /// The same intrinsics for an image cropped at `(x, y)` to `w x h`.
    pub fn cropped(&self, x: u32, y: u32, w: u32, h: u32) -> Intrinsics {
        Intrinsics {
            w,
            h,
            cx: self.cx - x as f64,
            cy: self.cy - y as f64,
            ..*self
        }
    }
}

/// A precomputed undistortion: for each pixel of the undistorted image (same `K`, no
/// distortion), where to sample the distorted image.
#[derive(Clone, Debug)]
pub struct UndistortMap {
    w: u32,
    h: u32,
    /// Index-space source coordinates per output pixel (`None` outside the source).
    src: Vec<Option<(f32, f32)>>,
}

impl UndistortMap {
    /// The map of `intr` (output has the same size and `K`).
    pub fn new(intr: &Intrinsics) -> UndistortMap {
        let (w, h) = (intr.w, intr.h);
        let mut src = Vec::with_capacity(w as usize * h as usize);
        for y in 0..h {
            for x in 0..w {
                let n = DVec2::new(
                    (x as f64 + 0.5 - intr.cx) / intr.fl_x,
                    (y as f64 + 0.5 - intr.cy) / intr.fl_y,
                );
                let d = intr.distort(n);
                let (u, v) = (
                    intr.fl_x * d.x + intr.cx - 0.5,
                    intr.fl_y * d.y + intr.cy - 0.5,
                );
                let inside = u >= -0.5 && v >= -0.5 && u <= w as f64 - 0.5 && v <= h as f64 - 0.5;
                src.push(inside.then_some((u as f32, v as f32)));
            }
        }
        UndistortMap { w, h, src }
    }

    /// Resamples a `w x h` image with `C` channels (bilinear); pixels whose source is
    /// outside the image are zero and reported false in the returned mask.
    pub fn apply<const C: usize>(&self, img: &[[f32; C]]) -> (Vec<[f32; C]>, Vec<bool>) {
        let (w, h) = (self.w as i64, self.h as i64);
        let at = |x: i64, y: i64| img[(y.clamp(0, h - 1) * w + x.clamp(0, w - 1)) as usize];
        self.src
            .iter()
            .map(|s| match *s {
                None => ([0.0; C], false),
                Some((u, v)) => {
                    let (x0, y0) = (u.floor(), v.floor());
                    let (fx, fy) = (u - x0, v - y0);
                    let (x0, y0) = (x0 as i64, y0 as i64);
                    let (a, b, c, d) = (
                        at(x0, y0),
                        at(x0 + 1, y0),
                        at(x0, y0 + 1),
                        at(x0 + 1, y0 + 1),
                    );
                    let mut out = [0.0; C];
                    for k in 0..C {
                        out[k] = (a[k] * (1.0 - fx) + b[k] * fx) * (1.0 - fy)
                            + (c[k] * (1.0 - fx) + d[k] * fx) * fy;
                    }
                    (out, true)
                }
            })
            .unzip()
    }
}

/// Undistorts one image of `intr`'s size (see [`UndistortMap`]; build the map once for many
/// frames).
pub fn undistort<const C: usize>(img: &[[f32; C]], intr: &Intrinsics) -> Vec<[f32; C]> {
    UndistortMap::new(intr).apply(img).0
}

// ---------------------------------------------------------------------------------------
// Corner detection

/// Finds the board's inner corners in `img`, in board index order (see [`Board`]), in
/// pixel coordinates (pixel centres at `x + 0.5`). The error says what was found instead.
pub fn find_corners(img: &GrayImage, board: &Board) -> std::result::Result<Vec<DVec2>, String> {
    if img.width < 16 || img.height < 16 {
        return Err(format!("image is {}x{}, too small", img.width, img.height));
    }
    let sigma = 1.5 * (img.width.min(img.height) as f64 / 720.0).max(1.0);
    let blurred = gaussian_blur(img, sigma);
    let (w, h) = (img.width as i64, img.height as i64);
    let mut resp = vec![0.0f32; img.data.len()];
    let mut max_resp = 0.0f32;
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            let c = blurred.at(x, y);
            let lxx = blurred.at(x + 1, y) - 2.0 * c + blurred.at(x - 1, y);
            let lyy = blurred.at(x, y + 1) - 2.0 * c + blurred.at(x, y - 1);
            let lxy = 0.25
                * (blurred.at(x + 1, y + 1) - blurred.at(x + 1, y - 1) - blurred.at(x - 1, y + 1)
                    + blurred.at(x - 1, y - 1));
            let s = lxy * lxy - lxx * lyy;
            resp[(y * w + x) as usize] = s;
            max_resp = max_resp.max(s);
        }
    }
    if max_resp <= 0.0 {
        return Err("no saddle points (is the image blank?)".into());
    }
    let (lo, hi) = img
        .data
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| {
            (a.min(v), b.max(v))
        });
    let range = (hi - lo).max(1e-6);
    let nms = (2.0 * sigma).round().max(3.0) as i64;
    let ring_r = (3.0 * sigma).max(4.0);
    let border = ring_r.ceil() as i64 + 2;
    let threshold = 0.05 * max_resp;
    let mut candidates = Vec::new();
    for y in border..h - border {
        for x in border..w - border {
            let s = resp[(y * w + x) as usize];
            if s < threshold {
                continue;
            }
            let mut is_max = true;
            'win: for dy in -nms..=nms {
                for dx in -nms..=nms {
                    if (dx, dy) == (0, 0) {
                        continue;
                    }
                    let t = resp[((y + dy) * w + x + dx) as usize];
                    if t > s || (t == s && (dy, dx) < (0, 0)) {
                        is_max = false;
                        break 'win;
                    }
                }
            }
            if is_max && ring_test(&blurred, x as f64, y as f64, ring_r, range) {
                candidates.push(DVec2::new(x as f64 + 0.5, y as f64 + 0.5));
            }
        }
    }
    let grad_img = gaussian_blur(img, 1.0);
    let win = ring_r.ceil() as i64;
    let refined: Vec<DVec2> = candidates
        .iter()
        .map(|&c| refine_corner(&grad_img, c, win))
        .collect();
    assemble_grid(&refined, board.cols, board.rows)
}

/// Exactly two bright and two dark arcs on a circle around an X-junction.
fn ring_test(img: &GrayImage, x: f64, y: f64, r: f64, range: f32) -> bool {
    const N: usize = 32;
    let vals: Vec<f32> = (0..N)
        .map(|k| {
            let a = std::f64::consts::TAU * k as f64 / N as f64;
            img.bilinear(x + r * a.cos(), y + r * a.sin())
        })
        .collect();
    let (mn, mx) = vals
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| {
            (a.min(v), b.max(v))
        });
    if mx - mn < 0.15 * range {
        return false;
    }
    let mid = 0.5 * (mn + mx);
    let bits: Vec<bool> = vals.iter().map(|&v| v > mid).collect();
    let mut runs = Vec::new();
    let start = (0..N).find(|&k| bits[k] != bits[(k + N - 1) % N]);
    let Some(start) = start else { return false };
    let mut len = 0;
    for k in 0..N {
        let i = (start + k) % N;
        if k > 0 && bits[i] != bits[(i + N - 1) % N] {
            runs.push(len);
            len = 0;
        }
        len += 1;
    }
    runs.push(len);
    runs.len() == 4 && runs.iter().all(|&l| l >= 3)
}

/// Sub-pixel corner: the point `q` that every gradient in the window is orthogonal to
/// `q - p` for (`sum g g^T (q - p) = 0`), iterated with a Gaussian window.
fn refine_corner(img: &GrayImage, start: DVec2, win: i64) -> DVec2 {
    let mut q = start;
    let sig = win as f64 * 0.6;
    for _ in 0..30 {
        let (ix, iy) = ((q.x - 0.5).round() as i64, (q.y - 0.5).round() as i64);
        let mut a = [0.0f64; 3];
        let mut b = DVec2::ZERO;
        for dy in -win..=win {
            for dx in -win..=win {
                let (x, y) = (ix + dx, iy + dy);
                let gx = 0.5 * (img.at(x + 1, y) - img.at(x - 1, y)) as f64;
                let gy = 0.5 * (img.at(x, y + 1) - img.at(x, y - 1)) as f64;
                let p = DVec2::new(x as f64 + 0.5, y as f64 + 0.5);
                let wgt = (-(p - q).length_squared() / (2.0 * sig * sig)).exp();
                let (gxx, gxy, gyy) = (gx * gx * wgt, gx * gy * wgt, gy * gy * wgt);
                a[0] += gxx;
                a[1] += gxy;
                a[2] += gyy;
                b += DVec2::new(gxx * p.x + gxy * p.y, gxy * p.x + gyy * p.y);
            }
        }
        let det = a[0] * a[2] - a[1] * a[1];
        if det.abs() < 1e-18 {
            break;
        }
        let next = DVec2::new(
            (a[2] * b.x - a[1] * b.y) / det,
            (a[0] * b.y - a[1] * b.x) / det,
        );
        if (next - start).length() > win as f64 {
            return start; // ran away: keep the integer estimate
        }
        let moved = (next - q).length();
        q = next;
        if moved < 1e-4 {
            break;
        }
    }
    q
}

/// Orders candidate corners into a `cols x rows` grid by growing it from seeds near the
/// middle of the candidates: each new cell is predicted from its neighbour's local grid
/// steps and takes the nearest candidate within a third of a step.
fn assemble_grid(
    pts: &[DVec2],
    cols: usize,
    rows: usize,
) -> std::result::Result<Vec<DVec2>, String> {
    use std::collections::{HashMap, VecDeque};
    let need = cols * rows;
    if pts.len() < need {
        return Err(format!(
            "found {} corner candidates, fewer than the board's {cols}x{rows} = {need}",
            pts.len()
        ));
    }
    let centroid = pts.iter().copied().sum::<DVec2>() / pts.len() as f64;
    let mut seeds: Vec<usize> = (0..pts.len()).collect();
    seeds.sort_by(|&a, &b| {
        (pts[a] - centroid)
            .length_squared()
            .total_cmp(&(pts[b] - centroid).length_squared())
    });
    let nearest = |p: DVec2, exclude: &dyn Fn(usize) -> bool| -> Option<(usize, f64)> {
        pts.iter()
            .enumerate()
            .filter(|(i, _)| !exclude(*i))
            .map(|(i, q)| (i, (*q - p).length()))
            .min_by(|a, b| a.1.total_cmp(&b.1))
    };
    let mut best = String::from("no grid could be grown");
    for &seed in seeds.iter().take(8) {
        // Local steps from the seed's nearest neighbours.
        let mut by_dist: Vec<usize> = (0..pts.len()).filter(|&i| i != seed).collect();
        by_dist.sort_by(|&a, &b| {
            (pts[a] - pts[seed])
                .length_squared()
                .total_cmp(&(pts[b] - pts[seed]).length_squared())
        });
        let u = pts[by_dist[0]] - pts[seed];
        let Some(&vi) = by_dist.iter().take(4).skip(1).find(|&&i| {
            let v = pts[i] - pts[seed];
            (u.dot(v) / (u.length() * v.length())).abs() < 0.5
        }) else {
            continue;
        };
        let v = pts[vi] - pts[seed];
        let mut cell_of: HashMap<(i64, i64), (usize, DVec2, DVec2)> = HashMap::new();
        let mut used = vec![false; pts.len()];
        cell_of.insert((0, 0), (seed, u, v));
        used[seed] = true;
        let mut queue = VecDeque::from([(0i64, 0i64)]);
        while let Some((i, j)) = queue.pop_front() {
            let (pi, su, sv) = cell_of[&(i, j)];
            let p = pts[pi];
            for (di, dj) in [(1i64, 0i64), (-1, 0), (0, 1), (0, -1)] {
                let c = (i + di, j + dj);
                if cell_of.contains_key(&c) {
                    continue;
                }
                let step = if di != 0 {
                    su * di as f64
                } else {
                    sv * dj as f64
                };
                let back = (i - di, j - dj);
                let pred = match cell_of.get(&back) {
                    Some(&(bi, _, _)) => p + (p - pts[bi]),
                    None => p + step,
                };
                let tol = 0.35 * step.length();
                if let Some((k, d)) = nearest(pred, &|k| used[k]) {
                    if d < tol {
                        let actual = pts[k] - p;
                        let (nu, nv) = if di != 0 {
                            (actual * di as f64, sv)
                        } else {
                            (su, actual * dj as f64)
                        };
                        used[k] = true;
                        cell_of.insert(c, (k, nu, nv));
                        queue.push_back(c);
                    }
                }
            }
        }
        let (mut i0, mut i1, mut j0, mut j1) = (i64::MAX, i64::MIN, i64::MAX, i64::MIN);
        for &(i, j) in cell_of.keys() {
            i0 = i0.min(i);
            i1 = i1.max(i);
            j0 = j0.min(j);
            j1 = j1.max(j);
        }
        let (gw, gh) = ((i1 - i0 + 1) as usize, (j1 - j0 + 1) as usize);
        let full = cell_of.len() == gw * gh;
        let transposed = if full && (gw, gh) == (cols, rows) {
            false
        } else if full && (gw, gh) == (rows, cols) {
            true
        } else {
            best = format!(
                "the corners found form a {gw}x{gh} grid with {} of {} cells filled, not the board's {cols}x{rows}",
                cell_of.len(),
                gw * gh
            );
            continue;
        };
        let mut grid = vec![DVec2::ZERO; need];
        for (&(i, j), &(k, _, _)) in &cell_of {
            let (a, b) = ((i - i0) as usize, (j - j0) as usize);
            let (ci, cj) = if transposed { (b, a) } else { (a, b) };
            grid[cj * cols + ci] = pts[k];
        }
        // Canonical handedness: image +i to +j turns clockwise on screen (y down), and the
        // first corner is the one nearer the image origin.
        let du = grid[cols - 1] - grid[0];
        let dv = grid[(rows - 1) * cols] - grid[0];
        if du.x * dv.y - du.y * dv.x < 0.0 {
            let flipped: Vec<DVec2> = (0..need)
                .map(|k| grid[(rows - 1 - k / cols) * cols + k % cols])
                .collect();
            grid = flipped;
        }
        let first = grid[0];
        let last = grid[need - 1];
        if last.x + last.y < first.x + first.y {
            grid.reverse();
        }
        return Ok(grid);
    }
    Err(best)
}

/// Loads `path` and finds the board in it; the error names the file and what was found.
pub fn detect_file(path: &Path, board: &Board) -> Result<(GrayImage, Vec<DVec2>)> {
    let img = GrayImage::load(path)?;
    let corners = find_corners(&img, board).map_err(|what| {
        Error::input(
            path,
            format!(
                "checkerboard of {}x{} inner corners not found: {what}",
                board.cols, board.rows
            ),
        )
    })?;
    Ok((img, corners))
}

// ---------------------------------------------------------------------------------------
// Homographies, closed form, refinement

/// The similarity normalising `pts` to centroid 0 and mean distance sqrt(2) (Hartley).
fn normalizer(pts: &[DVec2]) -> DMat3 {
    let c = pts.iter().copied().sum::<DVec2>() / pts.len() as f64;
    let d = pts.iter().map(|p| (*p - c).length()).sum::<f64>() / pts.len() as f64;
    let s = std::f64::consts::SQRT_2 / d.max(1e-12);
    DMat3::from_cols(
        DVec3::new(s, 0.0, 0.0),
        DVec3::new(0.0, s, 0.0),
        DVec3::new(-s * c.x, -s * c.y, 1.0),
    )
}

fn apply_h(h: &DMat3, p: DVec2) -> DVec2 {
    let q = *h * p.extend(1.0);
    DVec2::new(q.x / q.z, q.y / q.z)
}

/// The homography mapping board points `from` to image points `to` (at least 4): normalised
/// DLT, then Levenberg–Marquardt on the image reprojection error. `H[2][2]` is scaled to 1.
pub fn homography(from: &[DVec2], to: &[DVec2]) -> Result<DMat3> {
    if from.len() != to.len() || from.len() < 4 {
        return Err(Error::Solve(format!(
            "a homography needs at least 4 point pairs, got {}",
            from.len().min(to.len())
        )));
    }
    let (na, nb) = (normalizer(from), normalizer(to));
    let n = from.len();
    let mut a = vec![0.0; 2 * n * 9];
    for k in 0..n {
        let p = apply_h(&na, from[k]);
        let q = apply_h(&nb, to[k]);
        let r0 = &mut a[(2 * k) * 9..(2 * k + 1) * 9];
        r0.copy_from_slice(&[-p.x, -p.y, -1.0, 0.0, 0.0, 0.0, q.x * p.x, q.x * p.y, q.x]);
        let r1 = &mut a[(2 * k + 1) * 9..(2 * k + 2) * 9];
        r1.copy_from_slice(&[0.0, 0.0, 0.0, -p.x, -p.y, -1.0, q.y * p.x, q.y * p.y, q.y]);
    }
    let hv = null_vector(&a, 2 * n, 9);
    // hv is row-major; DMat3 takes columns.
    let hn = DMat3::from_cols(
        DVec3::new(hv[0], hv[3], hv[6]),
        DVec3::new(hv[1], hv[4], hv[7]),
        DVec3::new(hv[2], hv[5], hv[8]),
    );
    let h = nb.inverse() * hn * na;
    if !h.is_finite() || h.z_axis.z.abs() < 1e-300 {
        return Err(Error::Solve(
            "degenerate homography (collinear points?)".into(),
        ));
    }
    let h = h * (1.0 / h.z_axis.z);
    let mut p = [
        h.x_axis.x, h.y_axis.x, h.z_axis.x, h.x_axis.y, h.y_axis.y, h.z_axis.y, h.x_axis.z,
        h.y_axis.z,
    ];
    let to_mat = |p: &[f64]| {
        DMat3::from_cols(
            DVec3::new(p[0], p[3], p[6]),
            DVec3::new(p[1], p[4], p[7]),
            DVec3::new(p[2], p[5], 1.0),
        )
    };
    levenberg_marquardt(
        &mut p,
        2 * n,
        |p, out| {
            let hm = to_mat(p);
            for k in 0..n {
                let e = apply_h(&hm, from[k]) - to[k];
                out[2 * k] = e.x;
                out[2 * k + 1] = e.y;
            }
        },
        LmOptions {
            max_iterations: 30,
            ..Default::default()
        },
    );
    Ok(to_mat(&p))
}

/// Zhang's closed form: zero-skew intrinsics `(fx, fy, cx, cy)` from at least two
/// board-to-image homographies (three or more recommended), computed on image
/// coordinates normalised by the image size for conditioning.
pub fn closed_form(
    homographies: &[DMat3],
    width: u32,
    height: u32,
) -> Result<(f64, f64, f64, f64)> {
    if homographies.len() < 2 {
        return Err(Error::Solve(format!(
            "the closed form needs at least 2 views, got {}",
            homographies.len()
        )));
    }
    let s = 2.0 / (width + height) as f64;
    let norm = DMat3::from_cols(
        DVec3::new(s, 0.0, 0.0),
        DVec3::new(0.0, s, 0.0),
        DVec3::new(-s * width as f64 * 0.5, -s * height as f64 * 0.5, 1.0),
    );
    let vij = |h: &DMat3, i: usize, j: usize| -> [f64; 6] {
        let hi = h.col(i);
        let hj = h.col(j);
        [
            hi.x * hj.x,
            hi.x * hj.y + hi.y * hj.x,
            hi.y * hj.y,
            hi.z * hj.x + hi.x * hj.z,
            hi.z * hj.y + hi.y * hj.z,
            hi.z * hj.z,
        ]
    };
    let mut rows: Vec<f64> = Vec::new();
    for h in homographies {
        let hn = norm * *h;
        let hn = hn * (1.0 / hn.col(2).length().max(1e-300));
        let v12 = vij(&hn, 0, 1);
        let v11 = vij(&hn, 0, 0);
        let v22 = vij(&hn, 1, 1);
        rows.extend_from_slice(&v12);
        rows.extend((0..6).map(|k| v11[k] - v22[k]));
    }
    // Zero skew: B12 = 0, weighted to dominate.
    rows.extend_from_slice(&[0.0, 1e3, 0.0, 0.0, 0.0, 0.0]);
    let m = rows.len() / 6;
    let mut b = null_vector(&rows, m, 6);
    if b[0] < 0.0 {
        b.iter_mut().for_each(|v| *v = -*v);
    }
    let (b11, b12, b22, b13, b23, b33) = (b[0], b[1], b[2], b[3], b[4], b[5]);
    let den = b11 * b22 - b12 * b12;
    let degenerate = || {
        Error::Solve(
            "the views do not determine the intrinsics (boards all parallel to each other or \
             to the image? tilt the board differently in each photo)"
                .into(),
        )
    };
    if den <= 0.0 || b11 <= 0.0 {
        return Err(degenerate());
    }
    let v0 = (b12 * b13 - b11 * b23) / den;
    let lambda = b33 - (b13 * b13 + v0 * (b12 * b13 - b11 * b23)) / b11;
    let alpha2 = lambda / b11;
    let beta2 = lambda * b11 / den;
    if alpha2 <= 0.0 || beta2 <= 0.0 {
        return Err(degenerate());
    }
    let (alpha, beta) = (alpha2.sqrt(), beta2.sqrt());
    let u0 = -b13 * alpha2 / lambda;
    // Undo the normalisation: K = N^-1 K_n.
    let fx = alpha / s;
    let fy = beta / s;
    let cx = u0 / s + width as f64 * 0.5;
    let cy = v0 / s + height as f64 * 0.5;
    if ![fx, fy, cx, cy].iter().all(|v| v.is_finite()) {
        return Err(degenerate());
    }
    Ok((fx, fy, cx, cy))
}

/// The pose `(R, t)` of a board (board point `X` maps to camera `R (X, Y, 0) + t`) from its
/// homography and the zero-distortion camera matrix `k`, with the board in front.
pub fn view_pose(h: &DMat3, k: &DMat3) -> (DMat3, DVec3) {
    let kinv = k.inverse();
    let a = kinv * *h;
    let mut lambda = 1.0 / a.col(0).length();
    if (a.col(2) * lambda).z < 0.0 {
        lambda = -lambda;
    }
    let r1 = a.col(0) * lambda;
    let r2 = a.col(1) * lambda;
    let r3 = r1.cross(r2);
    let t = a.col(2) * lambda;
    (nearest_rotation(DMat3::from_cols(r1, r2, r3)), t)
}

/// A finished calibration.
#[derive(Clone, Debug)]
pub struct Calibration {
    /// Refined intrinsics with distortion.
    pub intrinsics: Intrinsics,
    /// The closed-form estimate before refinement (no distortion).
    pub initial: Intrinsics,
    /// Each view's board pose `(R, t)`.
    pub poses: Vec<(DMat3, DVec3)>,
    /// RMS reprojection error over all corners, pixels.
    pub rms_px: f64,
    /// Per view RMS reprojection error, pixels.
    pub view_rms_px: Vec<f64>,
}

/// Zhang's method on detected corners: `views[v]` are the board's corners in view `v`
/// (board index order), for images of `width x height`. Closed form, then
/// Levenberg–Marquardt over `fx, fy, cx, cy, k1, k2` and every view's pose.
pub fn calibrate(
    views: &[Vec<DVec2>],
    board: &Board,
    width: u32,
    height: u32,
) -> Result<Calibration> {
    if views.len() < 3 {
        return Err(Error::Solve(format!(
            "calibration needs at least 3 views of the board, got {}",
            views.len()
        )));
    }
    let obj = board.points();
    for (v, c) in views.iter().enumerate() {
        if c.len() != obj.len() {
            return Err(Error::Solve(format!(
                "view {v} has {} corners, the board {}",
                c.len(),
                obj.len()
            )));
        }
    }
    let hs = views
        .iter()
        .map(|c| homography(&obj, c))
        .collect::<Result<Vec<_>>>()?;
    let (fx, fy, cx, cy) = closed_form(&hs, width, height)?;
    let initial = Intrinsics {
        w: width,
        h: height,
        fl_x: fx,
        fl_y: fy,
        cx,
        cy,
        k1: 0.0,
        k2: 0.0,
    };
    let k = initial.k();
    let mut params = vec![fx, fy, cx, cy, 0.0, 0.0];
    for h in &hs {
        let (r, t) = view_pose(h, &k);
        let rv = vector_from_rotation(r);
        params.extend_from_slice(&[rv.x, rv.y, rv.z, t.x, t.y, t.z]);
    }
    let n_views = views.len();
    let n_pts = obj.len();
    let unpack = |p: &[f64]| Intrinsics {
        w: width,
        h: height,
        fl_x: p[0],
        fl_y: p[1],
        cx: p[2],
        cy: p[3],
        k1: p[4],
        k2: p[5],
    };
    let residuals = |p: &[f64], out: &mut [f64]| {
        let intr = unpack(p);
        for v in 0..n_views {
            let q = &p[6 + 6 * v..12 + 6 * v];
            let r = rotation_from_vector(DVec3::new(q[0], q[1], q[2]));
            let t = DVec3::new(q[3], q[4], q[5]);
            for k in 0..n_pts {
                let pc = r * obj[k].extend(0.0) + t;
                let e = intr.project(pc) - views[v][k];
                out[2 * (v * n_pts + k)] = e.x;
                out[2 * (v * n_pts + k) + 1] = e.y;
            }
        }
    };
    let n_res = 2 * n_views * n_pts;
    levenberg_marquardt(&mut params, n_res, residuals, LmOptions::default());
    let intrinsics = unpack(&params);
    let mut res = vec![0.0; n_res];
    residuals(&params, &mut res);
    let view_rms_px: Vec<f64> = (0..n_views)
        .map(|v| {
            let s: f64 = res[2 * v * n_pts..2 * (v + 1) * n_pts]
                .iter()
                .map(|e| e * e)
                .sum();
            (s / n_pts as f64).sqrt()
        })
        .collect();
    let rms_px = (res.iter().map(|e| e * e).sum::<f64>() / (n_views * n_pts) as f64).sqrt();
    let poses = (0..n_views)
        .map(|v| {
            let q = &params[6 + 6 * v..12 + 6 * v];
            (
                rotation_from_vector(DVec3::new(q[0], q[1], q[2])),
                DVec3::new(q[3], q[4], q[5]),
            )
        })
        .collect();
    if !intrinsics.fl_x.is_finite() || intrinsics.fl_x <= 0.0 || intrinsics.fl_y <= 0.0 {
        return Err(Error::Solve("refinement diverged".into()));
    }
    Ok(Calibration {
        intrinsics,
        initial,
        poses,
        rms_px,
        view_rms_px,
    })
}

/// Calibrates from image files (all the same size): detects the board in each and runs
/// [`calibrate`]. With `skip_unfound`, images where the board is not found are left out and
/// returned with the reason; otherwise the first such image is an error naming it.
pub fn calibrate_files(
    paths: &[PathBuf],
    board: &Board,
    skip_unfound: bool,
    mut progress: impl FnMut(usize),
) -> Result<(Calibration, Vec<(PathBuf, String)>)> {
    let mut views = Vec::new();
    let mut skipped = Vec::new();
    let mut size: Option<(u32, u32, PathBuf)> = None;
    for (i, p) in paths.iter().enumerate() {
        let res = detect_file(p, board);
        progress(i);
        let (img, corners) = match res {
            Ok(v) => v,
            Err(e @ Error::Input { .. }) if skip_unfound => {
                skipped.push((p.clone(), e.to_string()));
                continue;
            }
            Err(e) => return Err(e),
        };
        match &size {
            Some((w, h, first)) if (*w, *h) != (img.width, img.height) => {
                return Err(Error::input(
                    p,
                    format!(
                        "image is {}x{} but {} is {w}x{h}; calibrate one camera mode at a time",
                        img.width,
                        img.height,
                        first.display()
                    ),
                ))
            }
            Some(_) => {}
            None => size = Some((img.width, img.height, p.clone())),
        }
        views.push(corners);
    }
    let Some((w, h, _)) = size else {
        return Err(Error::Solve(format!(
            "the board was found in none of the {} images",
            paths.len()
        )));
    };
    Ok((calibrate(&views, board, w, h)?, skipped))
}

// ---------------------------------------------------------------------------------------
// Synthetic boards (tests, demos)

/// Renders a checkerboard photo for tests and demos: the board (`cols+1 x rows+1` squares,
/// alternating dark and light, with a half-square white margin) on
/// a mid-gray background, seen by `intr` (with its distortion) with the board at pose
/// `(r, t)` (board point `X` at camera `r X + t`); `ss x ss` samples per pixel (box
/// antialiasing) and Gaussian noise of standard deviation `noise`, seeded.
pub fn render_board(
    board: &Board,
    intr: &Intrinsics,
    r: DMat3,
    t: DVec3,
    ss: u32,
    noise: f32,
    seed: u64,
) -> GrayImage {
    let (w, h) = (intr.w, intr.h);
    let mut img = GrayImage::new(w, h, 0.0);
    let n = r.col(2);
    let nt = n.dot(t);
    let rt = r.transpose();
    let s = board.square;
    let ss = ss.max(1);
    let mut rng = afm_core::synth::Rng::new(seed);
    for y in 0..h {
        for x in 0..w {
            let mut acc = 0.0f32;
            for sy in 0..ss {
                for sx in 0..ss {
                    let px = DVec2::new(
                        x as f64 + (sx as f64 + 0.5) / ss as f64,
                        y as f64 + (sy as f64 + 0.5) / ss as f64,
                    );
                    let d = intr.normalized(px).extend(1.0);
                    let denom = n.dot(d);
                    let v = if denom.abs() < 1e-12 || nt / denom <= 0.0 {
                        0.5
                    } else {
                        let p = d * (nt / denom);
                        let b = rt * (p - t);
                        let (bx, by) = (b.x / s, b.y / s);
                        let inside = bx >= -1.5
                            && by >= -1.5
                            && bx <= board.cols as f64 + 0.5
                            && by <= board.rows as f64 + 0.5;
                        if !inside {
                            0.5
                        } else if bx < -1.0
                            || by < -1.0
                            || bx > board.cols as f64
                            || by > board.rows as f64
                        {
                            0.92
                        } else {
                            let (a, c) = (bx.floor() as i64, by.floor() as i64);
                            if (a + c).rem_euclid(2) == 1 {
                                0.08
                            } else {
                                0.92
                            }
                        }
                    };
                    acc += v as f32;
                }
            }
            let v = acc / (ss * ss) as f32 + noise * rng.normal();
            img.data[(y * w + x) as usize] = v;
        }
    }
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    fn truth() -> Intrinsics {
        Intrinsics {
            w: 480,
            h: 360,
            fl_x: 410.0,
            fl_y: 405.0,
            cx: 243.0,
            cy: 178.5,
            k1: -0.12,
            k2: 0.03,
        }
    }

    /// Board poses: the board centre on the optical axis at `dist`, tilted about several axes.
    fn poses(board: &Board, dist: f64) -> Vec<(DMat3, DVec3)> {
        let centre = DVec3::new(
            (board.cols - 1) as f64 * board.square * 0.5,
            (board.rows - 1) as f64 * board.square * 0.5,
            0.0,
        );
        let tilts = [
            DVec3::new(0.0, 0.0, 0.05),
            DVec3::new(0.5, 0.0, 0.0),
            DVec3::new(-0.45, 0.1, 0.1),
            DVec3::new(0.0, 0.5, -0.1),
            DVec3::new(0.1, -0.5, 0.2),
            DVec3::new(0.35, 0.35, 0.0),
            DVec3::new(-0.3, -0.35, -0.15),
            DVec3::new(0.25, -0.3, 0.3),
        ];
        tilts
            .iter()
            .enumerate()
            .map(|(i, rv)| {
                let r = rotation_from_vector(*rv);
                let off = DVec3::new(
                    ((i as f64) * 1.7).sin() * 0.8,
                    ((i as f64) * 2.3).cos() * 0.6,
                    dist + (i as f64 - 3.5) * 0.4,
                );
                (r, off - r * centre)
            })
            .collect()
    }

    #[test]
    fn closed_form_is_exact_on_exact_corners() {
        let board = Board::parse("8x6", 1.0).unwrap();
        let intr = Intrinsics {
            k1: 0.0,
            k2: 0.0,
            ..truth()
        };
        let hs: Vec<DMat3> = poses(&board, 12.0)
            .iter()
            .map(|(r, t)| {
                let img: Vec<DVec2> = board
                    .points()
                    .iter()
                    .map(|p| intr.project(*r * p.extend(0.0) + *t))
                    .collect();
                homography(&board.points(), &img).unwrap()
            })
            .collect();
        let (fx, fy, cx, cy) = closed_form(&hs, intr.w, intr.h).unwrap();
        for (got, want) in [
            (fx, intr.fl_x),
            (fy, intr.fl_y),
            (cx, intr.cx),
            (cy, intr.cy),
        ] {
            assert!((got - want).abs() < 1e-5 * want, "{got} vs {want}");
        }
        // The pose of the first view comes back too.
        let (r0, t0) = poses(&board, 12.0)[0];
        let (r, t) = view_pose(&hs[0], &intr.k());
        assert!(crate::linalg::rotation_angle_deg(r, r0) < 1e-5);
        assert!((t - t0).length() < 1e-6 * t0.length());
        // Fewer than two views cannot work.
        assert!(closed_form(&hs[..1], intr.w, intr.h).is_err());
    }

    #[test]
    fn corners_are_found_in_order_with_sub_pixel_accuracy() {
        let board = Board::parse("8x6", 1.0).unwrap();
        let intr = truth();
        for (v, (r, t)) in poses(&board, 12.0).into_iter().enumerate().take(4) {
            let img = render_board(&board, &intr, r, t, 4, 0.01, v as u64);
            let found = find_corners(&img, &board).unwrap();
            let expected: Vec<DVec2> = board
                .points()
                .iter()
                .map(|p| intr.project(r * p.extend(0.0) + t))
                .collect();
            // Same points, up to the board's symmetry (reversed order).
            let errs = |rev: bool| -> Vec<f64> {
                let it: Box<dyn Iterator<Item = &DVec2>> = if rev {
                    Box::new(found.iter().rev())
                } else {
                    Box::new(found.iter())
                };
                it.zip(&expected).map(|(a, b)| (*a - *b).length()).collect()
            };
            let (d, r) = (errs(false), errs(true));
            let e = if d.iter().sum::<f64>() < r.iter().sum::<f64>() {
                d
            } else {
                r
            };
            let max = e.iter().copied().fold(0.0, f64::max);
            let mean = e.iter().sum::<f64>() / e.len() as f64;
            assert!(
                max < 0.25 && mean < 0.12,
                "view {v}: corner error max {max} mean {mean} px"
            );
        }
    }

    #[test]
    fn zhang_recovers_focal_length_within_half_a_percent() {
        let board = Board::parse("8x6", 1.0).unwrap();
        let intr = truth();
        let views: Vec<Vec<DVec2>> = poses(&board, 12.0)
            .into_iter()
            .enumerate()
            .map(|(v, (r, t))| {
                let img = render_board(&board, &intr, r, t, 4, 0.01, 100 + v as u64);
                find_corners(&img, &board).unwrap()
            })
            .collect();
        let cal = calibrate(&views, &board, intr.w, intr.h).unwrap();
        let c = cal.intrinsics;
        let ex = (c.fl_x - intr.fl_x).abs() / intr.fl_x;
        let ey = (c.fl_y - intr.fl_y).abs() / intr.fl_y;
        eprintln!(
            "calibration: fx {:.3} ({:.4}%), fy {:.3} ({:.4}%), cx {:.2}, cy {:.2}, k1 {:.4}, k2 {:.4}, rms {:.4} px; closed form fx {:.2}",
            c.fl_x, ex * 100.0, c.fl_y, ey * 100.0, c.cx, c.cy, c.k1, c.k2, cal.rms_px, cal.initial.fl_x
        );
        assert!(ex < 0.005 && ey < 0.005, "{c:?}");
        assert!(
            (c.cx - intr.cx).abs() < 2.0 && (c.cy - intr.cy).abs() < 2.0,
            "{c:?}"
        );
        assert!((c.k1 - intr.k1).abs() < 0.02, "{c:?}");
        assert!(cal.rms_px < 0.2, "rms {}", cal.rms_px);
    }

    #[test]
    fn undistort_straightens_the_board() {
        let board = Board::parse("8x6", 1.0).unwrap();
        let intr = truth();
        let (r, t) = poses(&board, 12.0)[1];
        let img = render_board(&board, &intr, r, t, 3, 0.0, 1);
        let rgb: Vec<[f32; 1]> = img.data.iter().map(|v| [*v]).collect();
        let und = undistort(&rgb, &intr);
        let und = GrayImage {
            width: img.width,
            height: img.height,
            data: und.iter().map(|v| v[0]).collect(),
        };
        let found = find_corners(&und, &board).unwrap();
        let pinhole = Intrinsics {
            k1: 0.0,
            k2: 0.0,
            ..intr
        };
        let expected: Vec<DVec2> = board
            .points()
            .iter()
            .map(|p| pinhole.project(r * p.extend(0.0) + t))
            .collect();
        let err = found
            .iter()
            .zip(&expected)
            .map(|(a, b)| (*a - *b).length())
            .fold(0.0, f64::max)
            .min(
                found
                    .iter()
                    .rev()
                    .zip(&expected)
                    .map(|(a, b)| (*a - *b).length())
                    .fold(0.0, f64::max),
            );
        assert!(
            err < 0.25,
            "undistorted corners off the pinhole projection by {err} px"
        );
        // Distortion round trip.
        let p = DVec2::new(0.4, -0.3);
        assert!((intr.undistort(intr.distort(p)) - p).length() < 1e-9);
    }

    #[test]
    fn missing_board_is_an_error_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("blank_0003.png");
        let mut img = GrayImage::new(64, 48, 0.5);
        let mut rng = afm_core::synth::Rng::new(3);
        img.data.iter_mut().for_each(|v| *v += 0.05 * rng.normal());
        img.save_png(&path).unwrap();
        let board = Board::parse("8x6", 1.0).unwrap();
        let e = detect_file(&path, &board).unwrap_err().to_string();
        assert!(e.contains("blank_0003.png") && e.contains("8x6"), "{e}");
        let e = detect_file(&dir.path().join("nope.png"), &board)
            .unwrap_err()
            .to_string();
        assert!(e.contains("nope.png"), "{e}");
        assert!(Board::parse("8by6", 1.0).is_err());
        assert!(Board::parse("8x6", 0.0).is_err());
    }

    #[test]
    fn intrinsics_round_trip_and_bad_files_name_the_key() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("intrinsics.json");
        truth().save(&path, Some(0.1), Some(8)).unwrap();
        assert_eq!(Intrinsics::load(&path).unwrap(), truth());
        std::fs::write(
            &path,
            r#"{"format":"afm-intrinsics/1","w":4,"h":3,"fl_y":1,"cx":1,"cy":1}"#,
        )
        .unwrap();
        let e = Intrinsics::load(&path).unwrap_err().to_string();
        assert!(e.contains("intrinsics.json") && e.contains("fl_x"), "{e}");
        std::fs::write(
            &path,
            r#"{"format":"afm-intrinsics/1","w":4,"h":3,"fl_x":-1,"fl_y":1,"cx":1,"cy":1}"#,
        )
        .unwrap();
        assert!(Intrinsics::load(&path)
            .unwrap_err()
            .to_string()
            .contains("fl_x"));
    }
}
