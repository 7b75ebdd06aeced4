//! Video import: a real video (H.264/H.265 in MP4/MOV, anything FFmpeg decodes) to an
//! `afm-capture/1` folder (`shared/spec/formats.md`).
//!
//! Decoding goes through the `ffprobe` and `ffmpeg` programs, not linked libraries, so that
//! afm builds without FFmpeg's headers and a missing FFmpeg is one clear error at run time.
//! `ffprobe` gives the stream's size and every frame's presentation time; `ffmpeg` decodes
//! the first video stream to 16-bit RGB (`-f rawvideo -pix_fmt rgb48le`) on a pipe, one
//! output frame per decoded frame (`-vsync passthrough`), without auto-rotation
//! (`-noautorotate`: the calibration is of the sensor's orientation).
//!
//! Per kept frame (every `k`-th): crop, linearise (sRGB or a power-law gamma such as the
//! paper's 2.2), undistort with the calibrated intrinsics (the crop shifts the principal
//! point), write `frames/NNNNN.exr` (linear float RGB) and `masks/NNNNN.png`. The mask is a
//! *validity* mask: 0 where a channel was saturated in the video (its true value is unknown,
//! as the spec demands for 8-bit data) or where undistortion had no source pixel.
//!
//! Poses: with a stage-angle log (see [`StageLog`]) each frame's pose is the stage rotation
//! interpolated at the frame's time, placed by a mount transform; without one every frame
//! gets an identity placeholder and the capture's `stage` record says
//! `"poses": "placeholder"` until `afm register` fills them in.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use glam::Mat4;
use serde_json::{json, Value};

use crate::calibrate::{Intrinsics, UndistortMap};
use crate::mount::Mount;
use crate::stage::Angles;
use crate::{Error, Result};
use afm_core::camera::{Camera, Projection};
use afm_core::capture::{Capture, ColorEncoding, Frame};

/// The transfer function that encoded the video.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Transfer {
    /// IEC 61966-2-1 sRGB.
    Srgb,
    /// `linear = value^gamma` (the paper assumed 2.2 for its phone video).
    Gamma(f32),
    /// Already linear.
    Linear,
}

impl Transfer {
    /// Parses `srgb`, `linear` or a gamma value such as `2.2`.
    pub fn parse(s: &str) -> Result<Transfer> {
        match s {
            "srgb" => Ok(Transfer::Srgb),
            "linear" => Ok(Transfer::Linear),
            _ => match s.parse::<f32>() {
                Ok(g) if g.is_finite() && g > 0.0 => Ok(Transfer::Gamma(g)),
                _ => Err(Error::Invalid(format!(
                    "gamma {s:?}: expected \"srgb\", \"linear\" or a positive number such as 2.2"
                ))),
            },
        }
    }

    /// Linear value of an encoded value in `[0, 1]`.
    pub fn decode(&self, v: f32) -> f32 {
        match *self {
            Transfer::Srgb => afm_core::io::srgb_decode(v),
            Transfer::Gamma(g) => v.max(0.0).powf(g),
            Transfer::Linear => v,
        }
    }

    fn describe(&self) -> Value {
        match *self {
            Transfer::Srgb => json!("srgb"),
            // Through the shortest decimal form, so 2.2 is written as 2.2.
            Transfer::Gamma(g) => {
                json!({"gamma": g.to_string().parse::<f64>().unwrap_or(g as f64)})
            }
            Transfer::Linear => json!("linear"),
        }
    }
}

/// A crop rectangle in pixels of the decoded video.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Crop {
    pub x: u32,
    pub y: u32,
    pub w: u32,
    pub h: u32,
}

impl Crop {
    /// Parses `x,y,w,h`.
    pub fn parse(s: &str) -> Result<Crop> {
        let v: Vec<u32> = s
            .split(',')
            .map(|p| p.trim().parse::<u32>())
            .collect::<std::result::Result<_, _>>()
            .map_err(|_| Error::Invalid(format!("crop {s:?}: expected x,y,w,h in pixels")))?;
        match v[..] {
            [x, y, w, h] if w > 0 && h > 0 => Ok(Crop { x, y, w, h }),
            _ => Err(Error::Invalid(format!(
                "crop {s:?}: expected x,y,w,h with positive w and h"
            ))),
        }
    }
}

/// What `ffprobe` says about the first video stream.
#[derive(Clone, Debug, PartialEq)]
pub struct VideoInfo {
    pub width: u32,
    pub height: u32,
    pub codec: String,
    /// Presentation time of every frame in seconds, in presentation order.
    pub times_s: Vec<f64>,
}

/// Where the FFmpeg programs are (default: `ffprobe` and `ffmpeg` on `PATH`).
#[derive(Clone, Debug)]
pub struct Programs {
    pub ffprobe: PathBuf,
    pub ffmpeg: PathBuf,
}

impl Default for Programs {
    fn default() -> Self {
        Programs {
            ffprobe: "ffprobe".into(),
            ffmpeg: "ffmpeg".into(),
        }
    }
}

fn spawn_error(program: &Path, e: std::io::Error) -> Error {
    let what = if e.kind() == std::io::ErrorKind::NotFound {
        "not found; install FFmpeg (Debian/Ubuntu: apt-get install ffmpeg) or put it on PATH"
            .to_string()
    } else {
        format!("cannot run: {e}")
    };
    Error::Program {
        program: program.display().to_string(),
        what,
    }
}

/// Probes `video` with `ffprobe`: size, codec and per-frame presentation times (decoding
/// the whole stream once, which is what makes the times exact for variable frame rates).
pub fn probe(video: &Path, programs: &Programs) -> Result<VideoInfo> {
    if !video.is_file() {
        return Err(Error::input(video, "no such video file"));
    }
    let out = Command::new(&programs.ffprobe)
        .args([
            "-v",
            "error",
            "-select_streams",
            "v:0",
            "-show_entries",
            "stream=width,height,codec_name:frame=pts_time,best_effort_timestamp_time",
            "-of",
            "json",
        ])
        .arg(video)
        .stdin(Stdio::null())
        .output()
        .map_err(|e| spawn_error(&programs.ffprobe, e))?;
    if !out.status.success() {
        return Err(Error::input(
            video,
            format!(
                "ffprobe failed ({}): {}",
                out.status,
                String::from_utf8_lossy(&out.stderr).trim()
            ),
        ));
    }
    let v: Value = serde_json::from_slice(&out.stdout)
        .map_err(|e| Error::input(video, format!("cannot parse ffprobe's output: {e}")))?;
    let stream = v["streams"]
        .get(0)
        .ok_or_else(|| Error::input(video, "no video stream"))?;
    let dim = |k: &str| {
        stream[k]
            .as_u64()
            .filter(|&d| d > 0)
            .map(|d| d as u32)
            .ok_or_else(|| Error::input(video, format!("ffprobe gives no stream {k}")))
    };
    let (width, height) = (dim("width")?, dim("height")?);
    let codec = stream["codec_name"].as_str().unwrap_or("?").to_string();
    let frames = v["frames"].as_array().cloned().unwrap_or_default();
    let mut times_s = Vec::with_capacity(frames.len());
    for (i, f) in frames.iter().enumerate() {
        let t = [&f["pts_time"], &f["best_effort_timestamp_time"]]
            .iter()
            .find_map(|x| x.as_str().and_then(|s| s.parse::<f64>().ok()))
            .ok_or_else(|| Error::input(video, format!("frame {i} has no timestamp")))?;
        times_s.push(t);
    }
    if times_s.is_empty() {
        return Err(Error::input(video, "the video stream has no frames"));
    }
    Ok(VideoInfo {
        width,
        height,
        codec,
        times_s,
    })
}

/// Decodes every frame of the first video stream as 16-bit RGB, calling `each(index,
/// pixels)` in presentation order; returns the number of frames decoded.
pub fn decode_frames(
    video: &Path,
    info: &VideoInfo,
    programs: &Programs,
    mut each: impl FnMut(usize, &[u16]) -> Result<()>,
) -> Result<usize> {
    let mut child = Command::new(&programs.ffmpeg)
        .args(["-v", "error", "-nostdin", "-noautorotate", "-i"])
        .arg(video)
        .args([
            "-map",
            "0:v:0",
            "-vsync",
            "passthrough",
            "-f",
            "rawvideo",
            "-pix_fmt",
            "rgb48le",
            "-",
        ])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| spawn_error(&programs.ffmpeg, e))?;
    let mut stdout = child.stdout.take().expect("piped stdout");
    // Drain stderr on a thread so a chatty ffmpeg cannot block on a full pipe.
    let mut stderr = child.stderr.take().expect("piped stderr");
    let err_thread = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = stderr.read_to_string(&mut s);
        s
    });
    let n = info.width as usize * info.height as usize * 3;
    let mut bytes = vec![0u8; 2 * n];
    let mut pixels = vec![0u16; n];
    let mut count = 0;
    let result = loop {
        match read_full(&mut stdout, &mut bytes) {
            Ok(0) => break Ok(()),
            Ok(k) if k < bytes.len() => {
                break Err(Error::input(
                    video,
                    format!("frame {count} truncated ({k} of {} bytes)", bytes.len()),
                ))
            }
            Ok(_) => {}
            Err(e) => break Err(Error::input(video, format!("reading ffmpeg's output: {e}"))),
        }
        for (p, b) in pixels.iter_mut().zip(bytes.chunks_exact(2)) {
            *p = u16::from_le_bytes([b[0], b[1]]);
        }
        if let Err(e) = each(count, &pixels) {
            break Err(e);
        }
        count += 1;
    };
    drop(stdout);
    if result.is_err() {
        let _ = child.kill();
    }
    let status = child.wait().map_err(|e| spawn_error(&programs.ffmpeg, e))?;
    let stderr = err_thread.join().unwrap_or_default();
    result?;
    if !status.success() {
        return Err(Error::input(
            video,
            format!("ffmpeg failed ({status}): {}", stderr.trim()),
        ));
    }
    Ok(count)
}

fn read_full(r: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut got = 0;
    while got < buf.len() {
        match r.read(&mut buf[got..]) {
            Ok(0) => break,
            Ok(k) => got += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(got)
}

/// Stage angles against time, to give video frames their poses.
///
/// File format (CSV, one sample per line): `time_s,pan_deg[,tilt_deg]`, times in seconds on
/// the video's clock (add `offset_s` to shift them), increasing; blank lines, `#` comments
/// and a header line starting with a letter are skipped. `afm capture`'s continuous mode
/// writes this format.
#[derive(Clone, Debug, PartialEq)]
pub struct StageLog {
    /// `(time_s, angles)`, increasing in time.
    pub samples: Vec<(f64, Angles)>,
}

impl StageLog {
    /// Reads a log; errors name the file and line. A last line without its line end is
    /// ignored: a run interrupted while writing it leaves a torn line whose numbers may be
    /// cut short (`12.5,3` of `12.5,31.0`), which would pass for a sample.
    pub fn load(path: &Path, offset_s: f64) -> Result<StageLog> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::File {
            path: path.to_path_buf(),
            source: e,
        })?;
        let complete = match text.rfind('\n') {
            Some(i) => &text[..=i],
            None => "",
        };
        let mut samples: Vec<(f64, Angles)> = Vec::new();
        for (n, line) in complete.lines().enumerate() {
            let l = line.trim();
            if l.is_empty() || l.starts_with('#') || l.starts_with(|c: char| c.is_alphabetic()) {
                continue;
            }
            let bad = |what: &str| Error::input(path, format!("line {}: {what}: {l:?}", n + 1));
            let v: Vec<f64> = l
                .split(',')
                .map(|p| p.trim().parse::<f64>())
                .collect::<std::result::Result<_, _>>()
                .map_err(|_| bad("expected numbers time_s,pan_deg[,tilt_deg]"))?;
            let (t, a) = match v[..] {
                [t, p] => (t, Angles::pan(p)),
                [t, p, tl] => (t, Angles::new(p, tl)),
                _ => return Err(bad("expected 2 or 3 values")),
            };
            if !v.iter().all(|x| x.is_finite()) {
                return Err(bad("non-finite value"));
            }
            if let Some((last, _)) = samples.last() {
                if t + offset_s <= *last {
                    return Err(bad("times must increase"));
                }
            }
            samples.push((t + offset_s, a));
        }
        if samples.is_empty() {
            return Err(Error::input(path, "no samples"));
        }
        Ok(StageLog { samples })
    }

    /// Angles at `t` by linear interpolation between the bracketing samples; `None` more than
    /// `slack_s` outside the logged time range (the pose would be a guess).
    pub fn at(&self, t: f64, slack_s: f64) -> Option<Angles> {
        let s = &self.samples;
        let (t0, a0) = s[0];
        let (t1, a1) = s[s.len() - 1];
        if t < t0 - slack_s || t > t1 + slack_s {
            return None;
        }
        if t <= t0 {
            return Some(a0);
        }
        if t >= t1 {
            return Some(a1);
        }
        let k = s.partition_point(|(ts, _)| *ts <= t);
        let ((ta, a), (tb, b)) = (s[k - 1], s[k]);
        let f = (t - ta) / (tb - ta);
        Some(Angles::new(
            a.pan_deg + f * (b.pan_deg - a.pan_deg),
            a.tilt_deg + f * (b.tilt_deg - a.tilt_deg),
        ))
    }
}

/// Each frame's stage angles and pose from a stage log: `times` are `(frame index, time on
/// the video's clock)`, the angles are interpolated in `log` (whose times were shifted onto
/// the video's clock when it was loaded) and placed by `mount`. A frame more than `slack_s`
/// outside the log is an error naming it: its pose would be a guess.
pub fn poses_from_log(
    times: &[(usize, f64)],
    log: &StageLog,
    slack_s: f64,
    mount: &Mount,
) -> Result<Vec<(Angles, Mat4)>> {
    times
        .iter()
        .map(|&(i, t)| {
            let a = log.at(t, slack_s).ok_or_else(|| {
                Error::Invalid(format!(
                    "frame {i} at {t:.3} s is outside the stage log ({:.3} to {:.3} s); \
                     its pose would be unknown",
                    log.samples[0].0,
                    log.samples[log.samples.len() - 1].0
                ))
            })?;
            Ok((a, mount.pose(&a).as_mat4()))
        })
        .collect()
}

/// Options of [`import_video`].
#[derive(Clone, Debug)]
pub struct ImportOptions {
    /// Calibrated intrinsics of the full (uncropped) video frame.
    pub intrinsics: Intrinsics,
    /// The object's mesh (OBJ, glTF/GLB or PLY); copied into the capture as `mesh.obj`.
    pub mesh: PathBuf,
    /// Keep every `every`-th frame (1 = all).
    pub every: usize,
    /// Crop of the decoded frame.
    pub crop: Option<Crop>,
    /// Transfer function to undo.
    pub transfer: Transfer,
    /// Stage-angle log giving the poses.
    pub stage_log: Option<StageLog>,
    /// The mount (camera at the world origin looking down +Z): object pose =
    /// `stage_to_world * R_stage(angles) * object_to_platform` ([`Mount`]). Identity when
    /// not calibrated.
    pub mount: Mount,
    /// Whether `mount` is a calibration (recorded in `capture.json`).
    pub mount_calibrated: bool,
    /// Largest allowed distance in time from a frame to the stage log's range, seconds.
    pub log_slack_s: f64,
    /// The FFmpeg programs.
    pub programs: Programs,
}

impl ImportOptions {
    /// Defaults: every frame, no crop, sRGB, no log, identity mount.
    pub fn new(intrinsics: Intrinsics, mesh: PathBuf) -> Self {
        ImportOptions {
            intrinsics,
            mesh,
            every: 1,
            crop: None,
            transfer: Transfer::Srgb,
            stage_log: None,
            mount: Mount::IDENTITY,
            mount_calibrated: false,
            log_slack_s: 0.1,
            programs: Programs::default(),
        }
    }
}

/// What [`import_video`] did.
#[derive(Clone, Debug, PartialEq)]
pub struct ImportSummary {
    pub info: VideoInfo,
    /// Frames decoded.
    pub decoded: usize,
    /// Frames written.
    pub written: usize,
    /// Pixels flagged invalid (saturated or without source) over all written frames.
    pub invalid_pixels: usize,
}

/// Imports `video` into the capture folder `out` (see the module docs). `progress(done,
/// total)` is called after each decoded frame. `capture.json` is written last (atomically),
/// so a folder with one is complete.
pub fn import_video(
    video: &Path,
    out: &Path,
    opts: &ImportOptions,
    mut progress: impl FnMut(usize, usize),
) -> Result<ImportSummary> {
    if opts.every == 0 {
        return Err(Error::Invalid("--every must be at least 1".into()));
    }
    let info = probe(video, &opts.programs)?;
    let intr = &opts.intrinsics;
    if (intr.w, intr.h) != (info.width, info.height) {
        return Err(Error::input(
            video,
            format!(
                "video is {}x{} but the intrinsics are for {}x{}; calibrate this camera mode",
                info.width, info.height, intr.w, intr.h
            ),
        ));
    }
    let crop = opts.crop.unwrap_or(Crop {
        x: 0,
        y: 0,
        w: info.width,
        h: info.height,
    });
    if crop.x + crop.w > info.width || crop.y + crop.h > info.height {
        return Err(Error::Invalid(format!(
            "crop {},{},{},{} leaves the {}x{} frame",
            crop.x, crop.y, crop.w, crop.h, info.width, info.height
        )));
    }
    let cropped = intr.cropped(crop.x, crop.y, crop.w, crop.h);
    let distorted = cropped.k1 != 0.0 || cropped.k2 != 0.0;
    let map = distorted.then(|| UndistortMap::new(&cropped));
    // Poses up front, so a frame without a known pose stops the import before any writing.
    let kept: Vec<usize> = (0..info.times_s.len()).step_by(opts.every).collect();
    let (angles, poses): (Vec<Value>, Vec<Mat4>) = match &opts.stage_log {
        Some(log) => {
            let times: Vec<(usize, f64)> = kept.iter().map(|&i| (i, info.times_s[i])).collect();
            poses_from_log(&times, log, opts.log_slack_s, &opts.mount)?
                .into_iter()
                .map(|(a, m)| (json!([a.pan_deg, a.tilt_deg]), m))
                .unzip()
        }
        None => (Vec::new(), vec![Mat4::IDENTITY; kept.len()]),
    };
    let mesh = afm_core::mesh::Mesh::load(&opts.mesh)?;
    std::fs::create_dir_all(out.join("frames")).map_err(|e| Error::File {
        path: out.join("frames"),
        source: e,
    })?;
    mesh.write_obj(&out.join("mesh.obj"))?;

    let (fw, fh) = (info.width as usize, info.height as usize);
    let lut: Vec<f32> = (0..=u16::MAX)
        .map(|v| opts.transfer.decode(v as f32 / 65535.0))
        .collect();
    let total = info.times_s.len();
    let mut written = 0;
    let mut invalid_pixels = 0;
    let mut frames = Vec::with_capacity(kept.len());
    let decoded = decode_frames(video, &info, &opts.programs, |i, px| {
        progress(i + 1, total);
        if i % opts.every != 0 || i >= total {
            return Ok(());
        }
        let mut rgb = Vec::with_capacity(crop.w as usize * crop.h as usize);
        let mut valid = Vec::with_capacity(rgb.capacity());
        for y in crop.y as usize..(crop.y + crop.h) as usize {
            for x in crop.x as usize..(crop.x + crop.w) as usize {
                let k = 3 * (y * fw + x);
                let p = [px[k], px[k + 1], px[k + 2]];
                valid.push(p.iter().all(|&v| v < 65400));
                rgb.push(p.map(|v| lut[v as usize]));
            }
        }
        let _ = fh;
        if let Some(map) = &map {
            let (und, inside) = map.apply(&rgb);
            let vf: Vec<[f32; 1]> = valid.iter().map(|&v| [v as u8 as f32]).collect();
            let (vund, _) = map.apply(&vf);
            valid = inside
                .iter()
                .zip(&vund)
                .map(|(&a, v)| a && v[0] > 0.999)
                .collect();
            rgb = und;
        }
        let stem = afm_core::synth::frame_stem(written);
        let file_path = format!("frames/{stem}.exr");
        let img = afm_core::io::RgbImage {
            width: crop.w,
            height: crop.h,
            data: rgb,
        };
        afm_core::io::write_exr_rgb(&out.join(&file_path), &img)?;
        let bad = valid.iter().filter(|v| !**v).count();
        invalid_pixels += bad;
        let mask_path = if bad > 0 {
            let m = format!("masks/{stem}.png");
            let bytes: Vec<u8> = valid.iter().map(|&v| if v { 255 } else { 0 }).collect();
            afm_core::io::write_png_gray8(&out.join(&m), crop.w, crop.h, &bytes)?;
            Some(m)
        } else {
            None
        };
        frames.push(Frame {
            file_path,
            object_to_world: poses[written],
            time_s: Some(info.times_s[i]),
            mask_path,
        });
        written += 1;
        Ok(())
    })?;
    if decoded != total {
        return Err(Error::input(
            video,
            format!("ffprobe counted {total} frames but ffmpeg decoded {decoded}"),
        ));
    }
    let stage = match &opts.stage_log {
        Some(_) => json!({
            "poses": "stage-log",
            "mount_calibrated": opts.mount_calibrated,
            "angles_deg": angles,
            "mount": opts.mount.to_json(),
            "note": if opts.mount_calibrated { "poses = stage_to_world * R_y(pan) R_x(tilt) * object_to_platform" }
                    else { "poses = R_y(pan) R_x(tilt) with an uncalibrated (identity) mount; afm register --refine-mount calibrates it" },
        }),
        None => json!({
            "poses": "placeholder",
            "note": "every object_to_world is an identity placeholder: run afm register on this capture",
        }),
    };
    let capture = Capture {
        dir: out.to_path_buf(),
        camera: Camera {
            width: crop.w,
            height: crop.h,
            projection: Projection::Pinhole {
                fl_x: cropped.fl_x as f32,
                fl_y: cropped.fl_y as f32,
                cx: cropped.cx as f32,
                cy: cropped.cy as f32,
            },
            camera_to_world: Mat4::IDENTITY,
        },
        mesh: "mesh.obj".into(),
        color: ColorEncoding::Linear,
        exposure: 1.0,
        frames,
        stage: Some(json!({
            "kind": "video",
            "source": video.display().to_string(),
            "codec": info.codec,
            "decoded_frames": decoded,
            "every": opts.every,
            "crop": [crop.x, crop.y, crop.w, crop.h],
            "transfer": opts.transfer.describe(),
            "undistorted": { "k1": cropped.k1, "k2": cropped.k2 },
            "pose_source": stage,
        })),
        truth: None,
    };
    capture.save(out)?;
    Ok(ImportSummary {
        info,
        decoded,
        written,
        invalid_pixels,
    })
}

/// True when the capture's poses are import placeholders (see the module docs).
pub fn has_placeholder_poses(capture: &Capture) -> bool {
    capture
        .stage
        .as_ref()
        .and_then(|s| s["pose_source"]["poses"].as_str())
        == Some("placeholder")
}

#[cfg(test)]
mod tests {
    use super::*;
    use afm_core::synth::{MaterialLayout, MaterialParams, NdfFamily, RotationPlan, SynthScene};
    use glam::{DMat4, DQuat, Vec3};

    /// A small synthetic sequence: a patchwork sphere, 32x32, 24 frames.
    fn synth_frames() -> (Camera, Vec<Vec<[f32; 3]>>) {
        let mesh = afm_core::mesh::Mesh::uv_sphere(1.0, 12, 24);
        let camera = Camera::look_at_pinhole(Vec3::new(0.0, 0.0, 4.0), Vec3::ZERO, 32, 32, 0.7);
        let m = |r: f32, g: f32, b: f32| MaterialParams {
            rho_d: Vec3::new(r, g, b),
            rho_s: Vec3::ZERO,
            family: NdfFamily::Ggx,
            roughness: 0.3,
        };
        let scene = SynthScene {
            mesh,
            materials: MaterialLayout::Patchwork {
                materials: vec![m(0.8, 0.2, 0.1), m(0.1, 0.6, 0.3), m(0.2, 0.3, 0.9)],
                cells: 4,
            },
            environment: afm_core::cubemap::CubeMap::constant(8, Vec3::splat(0.9)),
            camera,
            plan: RotationPlan::Axes(2),
            frames: 24,
            centre_world: Vec3::ZERO,
            shading_points: (32, 16),
            samples_per_axis: 3,
            noise_rel: 0.0,
            perturb: Default::default(),
            seed: 1,
        };
        let out = scene
            .render(&afm_core::integral::Prefiltered, |_| {})
            .unwrap();
        let frames = out
            .frames
            .iter()
            .map(|f| {
                f.radiance
                    .iter()
                    .map(|r| r.min(Vec3::ONE).to_array())
                    .collect()
            })
            .collect();
        (camera, frames)
    }

    /// Encodes linear frames as an sRGB H.264 MP4 at 24 fps with the real ffmpeg.
    fn encode(frames: &[Vec<[f32; 3]>], w: u32, h: u32, path: &Path) {
        use std::io::Write;
        let mut child = Command::new("ffmpeg")
            .args([
                "-v", "error", "-y", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s",
            ])
            .arg(format!("{w}x{h}"))
            .args([
                "-r", "24", "-i", "-", "-c:v", "libx264", "-pix_fmt", "yuv444p", "-qp", "0",
            ])
            .arg(path)
            .stdin(Stdio::piped())
            .spawn()
            .expect("ffmpeg must be installed for this test (apt-get install ffmpeg)");
        let stdin = child.stdin.as_mut().unwrap();
        for f in frames {
            let bytes: Vec<u8> = f
                .iter()
                .flat_map(|p| p.map(|v| (afm_core::io::srgb_encode(v) * 255.0).round() as u8))
                .collect();
            stdin.write_all(&bytes).unwrap();
        }
        drop(child.stdin.take());
        assert!(child.wait().unwrap().success());
    }

    fn pinhole_intrinsics(camera: &Camera) -> Intrinsics {
        let Projection::Pinhole { fl_x, fl_y, cx, cy } = camera.projection else {
            unreachable!()
        };
        Intrinsics {
            w: camera.width,
            h: camera.height,
            fl_x: fl_x as f64,
            fl_y: fl_y as f64,
            cx: cx as f64,
            cy: cy as f64,
            k1: 0.0,
            k2: 0.0,
        }
    }

    #[test]
    fn h264_round_trip_keeps_count_times_and_linear_values() {
        let dir = tempfile::tempdir().unwrap();
        let (camera, frames) = synth_frames();
        let video = dir.path().join("turn.mp4");
        encode(&frames, 32, 32, &video);
        let mesh = dir.path().join("sphere.obj");
        afm_core::mesh::Mesh::uv_sphere(1.0, 12, 24)
            .write_obj(&mesh)
            .unwrap();
        let out = dir.path().join("cap");
        let opts = ImportOptions::new(pinhole_intrinsics(&camera), mesh.clone());
        let t0 = std::time::Instant::now();
        let sum = import_video(&video, &out, &opts, |_, _| {}).unwrap();
        let secs = t0.elapsed().as_secs_f64();
        assert_eq!((sum.decoded, sum.written), (24, 24));
        assert_eq!(sum.info.codec, "h264");
        let cap = Capture::load(&out).unwrap();
        assert_eq!(cap.frames.len(), 24);
        assert!(has_placeholder_poses(&cap));
        let (mut sum_err, mut max_err, mut n) = (0.0f64, 0.0f32, 0usize);
        for (i, f) in cap.frames.iter().enumerate() {
            let t = f.time_s.unwrap();
            assert!((t - i as f64 / 24.0).abs() < 1e-3, "frame {i} at {t}");
            assert_eq!(f.object_to_world, Mat4::IDENTITY);
            let img = cap.load_frame(i).unwrap();
            for (a, b) in img.radiance.iter().zip(&frames[i]) {
                for c in 0..3 {
                    let e = (a[c] - b[c]).abs();
                    sum_err += e as f64;
                    max_err = max_err.max(e);
                    n += 1;
                }
            }
        }
        let mean = sum_err / n as f64;
        eprintln!("import-video: 24 frames 32x32 in {secs:.2} s, linear error mean {mean:.5} max {max_err:.4}");
        assert!(mean < 0.003 && max_err < 0.03, "mean {mean} max {max_err}");

        // Sub-sampling, cropping and a stage log.
        let log = dir.path().join("stage.csv");
        std::fs::write(&log, "time_s,pan_deg,tilt_deg\n0.0,0,10\n1.0,90,10\n").unwrap();
        let mut opts = ImportOptions::new(pinhole_intrinsics(&camera), mesh);
        opts.every = 5;
        opts.crop = Some(Crop::parse("4,2,24,20").unwrap());
        opts.stage_log = Some(StageLog::load(&log, 0.0).unwrap());
        let out2 = dir.path().join("cap2");
        let sum = import_video(&video, &out2, &opts, |_, _| {}).unwrap();
        assert_eq!(sum.written, 5); // frames 0, 5, 10, 15, 20
        let cap = Capture::load(&out2).unwrap();
        assert!(!has_placeholder_poses(&cap));
        assert_eq!((cap.camera.width, cap.camera.height), (24, 20));
        let Projection::Pinhole { cx, cy, .. } = cap.camera.projection else {
            panic!()
        };
        assert_eq!((cx, cy), (12.0, 14.0));
        let img = cap.load_frame(2).unwrap();
        let orig = &frames[10];
        let e = (img.radiance[3 * 24 + 5][1] - orig[(3 + 2) * 32 + 5 + 4][1]).abs();
        assert!(e < 0.06, "cropped pixel off by {e}");
        // Frame 10 is at 10/24 s: pan 37.5 deg, tilt 10 deg.
        let q = DQuat::from_rotation_y(37.5f64.to_radians())
            * DQuat::from_rotation_x(10f64.to_radians());
        let want = DMat4::from_quat(q).as_mat4();
        assert!(cap.frames[2].object_to_world.abs_diff_eq(want, 1e-4));
    }

    #[test]
    fn missing_ffmpeg_and_bad_inputs_are_clear_errors() {
        let dir = tempfile::tempdir().unwrap();
        let video = dir.path().join("v.mp4");
        std::fs::write(&video, b"not a video").unwrap();
        let progs = Programs {
            ffprobe: "/nonexistent/ffprobe".into(),
            ffmpeg: "/nonexistent/ffmpeg".into(),
        };
        let e = probe(&video, &progs).unwrap_err().to_string();
        assert!(e.contains("ffprobe") && e.contains("install FFmpeg"), "{e}");
        let e = probe(&video, &Programs::default()).unwrap_err().to_string();
        assert!(e.contains("v.mp4") && e.contains("ffprobe failed"), "{e}");
        let e = probe(&dir.path().join("none.mp4"), &Programs::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("none.mp4"), "{e}");
        assert!(Transfer::parse("2.2").unwrap() == Transfer::Gamma(2.2));
        assert!(Transfer::parse("-1").is_err() && Crop::parse("1,2,3").is_err());
        let log = dir.path().join("log.csv");
        std::fs::write(&log, "0,1\n0.5,2\n0.4,3\n").unwrap();
        let e = StageLog::load(&log, 0.0).unwrap_err().to_string();
        assert!(e.contains("log.csv") && e.contains("line 3"), "{e}");
        std::fs::write(&log, "0,0\n1,10,2\n").unwrap();
        let l = StageLog::load(&log, 0.5).unwrap();
        assert_eq!(l.at(1.0, 0.0), Some(Angles::new(5.0, 1.0)));
        assert_eq!(l.at(0.0, 0.1), None);
    }
}
