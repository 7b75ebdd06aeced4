//! The capture commands: `afm stage`, `afm capture`, `afm import-video`, `afm calibrate` and
//! `afm register`, thin layers over `afm_capture`.

use std::path::{Path, PathBuf};
use std::time::Duration;

use afm_capture::acquire::{append_record, read_records, ShootOptions};
use afm_capture::calibrate::{calibrate_files, Board, Intrinsics};
use afm_capture::register::{
    load_pose, register_capture, Correspondences, FirstPose, MountRefinement, RegisterOptions,
};
use afm_capture::video::{import_video, Crop, ImportOptions, StageLog, Transfer};
use afm_capture::{open_stage, Angles};
use anyhow::{bail, Context};

use super::{progress, Stages};

/// What `afm stage` does.
#[derive(clap::Subcommand, Debug)]
pub enum StageAction {
    /// Print the stage's axes, limits, resolution and angles.
    Status,
    /// Home the stage (PTU: reset; GRBL: `$H`).
    Home,
    /// Move to PAN [TILT] degrees and wait until idle.
    Move {
        /// Pan angle, degrees.
        #[arg(allow_hyphen_values = true)]
        pan: f64,
        /// Tilt angle, degrees (pan-tilt units only).
        #[arg(allow_hyphen_values = true)]
        tilt: Option<f64>,
    },
}

/// Arguments of `afm stage`.
#[derive(clap::Args, Debug)]
pub struct StageArgs {
    /// Port spec: `ptu-d46:/dev/ttyUSB0[@9600]`, `grbl:/dev/ttyACM0[@115200]`, `sim`.
    pub spec: String,
    #[command(subcommand)]
    pub action: StageAction,
    /// Longest wait for a move or homing, seconds.
    #[arg(long, default_value_t = 60.0)]
    pub timeout: f64,
}

/// Runs `afm stage`.
pub fn stage(a: StageArgs) -> anyhow::Result<()> {
    let mut st = open_stage(&a.spec).with_context(|| format!("cannot open stage {:?}", a.spec))?;
    let timeout = Duration::from_secs_f64(a.timeout.max(0.0));
    match a.action {
        StageAction::Status => {
            let ang = st.angles()?;
            let l = st.limits();
            let r = st.resolution();
            println!("port: {}", st.port());
            println!("axes: {:?}", st.axes());
            println!(
                "pan limits: [{}, {}] deg, resolution {} deg",
                l.pan_deg.0, l.pan_deg.1, r.pan_deg
            );
            if let (Some(t), Some(rt)) = (l.tilt_deg, r.tilt_deg) {
                println!("tilt limits: [{}, {}] deg, resolution {rt} deg", t.0, t.1);
            }
            println!("angles: {ang}");
        }
        StageAction::Home => {
            let ang = st.home(timeout)?;
            println!("homed: {ang}");
        }
        StageAction::Move { pan, tilt } => {
            let target = Angles::new(pan, tilt.unwrap_or(0.0));
            st.move_to(target)?;
            st.wait_idle(timeout)?;
            println!("at: {}", st.angles()?);
        }
    }
    Ok(())
}

/// Arguments of `afm capture`.
#[derive(clap::Args, Debug)]
pub struct CaptureArgs {
    /// Port spec of the stage (see `afm stage`).
    #[arg(long)]
    pub stage: String,
    /// Plan: `axes=N,frames=F[,tilt=T]` (N pan sweeps at tilts spread over +-T deg,
    /// default 30; `axes=1` is a turntable turn).
    #[arg(long, default_value = "axes=2,frames=360")]
    pub plan: String,
    /// Shell command run per frame to take the picture; `{path}` is replaced by the image
    /// path afm wants (e.g. `gphoto2 --capture-image-and-download --filename {path}`).
    /// Required for step-and-shoot.
    #[arg(long, required_unless_present = "continuous")]
    pub camera_cmd: Option<String>,
    /// Continuous mode: sweep through the plan without stopping while you film a video, and
    /// log the stage's reported angles with timestamps to OUT/stage_log.csv, for
    /// `afm import-video --stage-log`.
    #[arg(long, conflicts_with_all = ["camera_cmd", "resume"])]
    pub continuous: bool,
    /// Continuous mode: sweep speed, degrees per second.
    #[arg(long, default_value_t = 10.0)]
    pub speed: f64,
    /// Continuous mode: milliseconds between angle queries.
    #[arg(long, default_value_t = 50)]
    pub sample_ms: u64,
    /// Image file extension the camera command writes.
    #[arg(long, default_value = "jpg")]
    pub ext: String,
    /// Output folder (frames/, frames.jsonl, and capture.json when --intrinsics is given).
    #[arg(long)]
    pub out: PathBuf,
    /// Continue an interrupted capture from frames.jsonl.
    #[arg(long)]
    pub resume: bool,
    /// Camera intrinsics (afm-intrinsics/1) to write capture.json with.
    #[arg(long)]
    pub intrinsics: Option<PathBuf>,
    /// Mesh to name in capture.json.
    #[arg(long, default_value = "mesh.obj")]
    pub mesh: String,
    /// Longest wait per move, seconds.
    #[arg(long, default_value_t = 60.0)]
    pub move_timeout: f64,
}

fn parse_plan(
    s: &str,
    st: &dyn afm_capture::RotationStage,
) -> anyhow::Result<afm_capture::plan::Plan> {
    let (mut axes, mut frames, mut tilt) = (2usize, 360usize, 30.0f64);
    for kv in s.split(',') {
        let (k, v) = kv
            .split_once('=')
            .with_context(|| format!("--plan {s:?}: {kv:?} is not key=value"))?;
        match k.trim() {
            "axes" => {
                axes = v
                    .trim()
                    .parse()
                    .with_context(|| format!("--plan: axes={v:?}"))?
            }
            "frames" => {
                frames = v
                    .trim()
                    .parse()
                    .with_context(|| format!("--plan: frames={v:?}"))?
            }
            "tilt" => {
                tilt = v
                    .trim()
                    .parse()
                    .with_context(|| format!("--plan: tilt={v:?}"))?
            }
            other => bail!("--plan {s:?}: unknown key {other:?} (axes, frames, tilt)"),
        }
    }
    if axes == 0 || frames < axes {
        bail!("--plan {s:?}: need axes >= 1 and at least one frame per axis");
    }
    let limits = st.limits();
    let plan = match limits.tilt_deg {
        Some((tmin, tmax)) if axes > 1 => {
            let (lo, hi) = ((-tilt).max(tmin), tilt.min(tmax));
            let tilts: Vec<f64> = (0..axes)
                .map(|i| lo + (hi - lo) * i as f64 / (axes - 1) as f64)
                .collect();
            let (pmin, pmax) = limits.pan_deg;
            let (p0, p1) = (pmin.max(-180.0), pmax.min(180.0));
            afm_capture::plan::pan_tilt_sweeps(&tilts, p0, p1, frames / axes)?
        }
        _ => {
            // A full turn where the stage turns freely, else a sweep over its travel.
            let (pmin, pmax) = limits.pan_deg;
            if pmax - pmin >= 360.0 {
                let step = 360.0 / frames as f64;
                afm_capture::plan::turntable(0.0, 360.0 - step, frames)?
            } else {
                afm_capture::plan::turntable(pmin, pmax, frames)?
            }
        }
    };
    Ok(plan)
}

fn shell_quote(s: &str) -> String {
    format!("'{}'", s.replace('\'', "'\\''"))
}

/// Runs `afm capture --continuous`.
fn capture_continuous(a: &CaptureArgs) -> anyhow::Result<()> {
    use afm_capture::clock::{Clock, MonotonicClock, VirtualClock};
    use afm_capture::continuous::{run_continuous, unix_now_s, ContinuousOptions, StageLogWriter};
    let mut stages = Stages::default();
    stages.start("open");
    let spec = afm_capture::StageSpec::parse(&a.stage)
        .with_context(|| format!("cannot open stage {:?}", a.stage))?;
    // A simulated stage without `realtime=1` runs on a virtual clock shared with the loop:
    // the sweep takes no wall time and the log's times are the simulation's.
    let virtual_clock = matches!(
        spec,
        afm_capture::StageSpec::Sim {
            realtime: false,
            ..
        }
    );
    let clock: std::sync::Arc<dyn Clock> = if virtual_clock {
        std::sync::Arc::new(VirtualClock::new())
    } else {
        std::sync::Arc::new(MonotonicClock::new())
    };
    let mut st = spec
        .open_with_clock(virtual_clock.then(|| clock.clone()))
        .with_context(|| format!("cannot open stage {:?}", a.stage))?;
    let plan = parse_plan(&a.plan, st.as_ref())?;
    for w in &plan.warnings {
        eprintln!("warning: {w}");
    }
    let waypoints = plan.waypoints();
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("cannot create {}", a.out.display()))?;
    let path = a.out.join("stage_log.csv");
    if path.exists() {
        bail!(
            "{} exists: a continuous capture never overwrites its log; use another --out",
            path.display()
        );
    }
    let mut log = StageLogWriter::create(
        &path,
        &format!("stage {} ({}), plan {}", a.stage, st.port(), a.plan),
        unix_now_s(),
    )?;
    let opts = ContinuousOptions {
        speed_deg_per_s: Some(a.speed),
        sample_interval: Duration::from_millis(a.sample_ms.max(1)),
        move_timeout: Duration::from_secs_f64(a.move_timeout),
        ..ContinuousOptions::default()
    };
    eprintln!(
        "continuous capture: {} waypoints at {} deg/s{}; start the video now",
        waypoints.len(),
        a.speed,
        if virtual_clock {
            " (simulated stage on a virtual clock)"
        } else {
            ""
        }
    );
    stages.start("sweep");
    let n = waypoints.len();
    let mut announced = vec![false; n];
    let result = run_continuous(
        st.as_mut(),
        &waypoints,
        &opts,
        clock.as_ref(),
        &mut log,
        |wi, s| {
            if !announced[wi] && s.angles.max_abs_diff(&waypoints[wi]) < 0.1 {
                announced[wi] = true;
                eprintln!(
                    "  [{:7.1} s] waypoint {}/{n} reached: {}",
                    s.time_s,
                    wi + 1,
                    s.angles
                );
            }
        },
    );
    let summary = result.with_context(|| {
        format!(
            "continuous capture stopped; the {} samples logged so far are in {}",
            log.samples(),
            path.display()
        )
    })?;
    eprintln!(
        "logged {} samples over {:.1} s (pan {:.2} to {:.2} deg, tilt {:.2} to {:.2} deg) into {}; {}",
        summary.samples,
        summary.duration_s,
        summary.pan_range_deg.0,
        summary.pan_range_deg.1,
        summary.tilt_range_deg.0,
        summary.tilt_range_deg.1,
        path.display(),
        stages.summary()
    );
    eprintln!(
        "next: afm import-video VIDEO --mesh MESH --camera INTRINSICS --stage-log {} --stage-offset S --out DIR, with S = log start - video start in seconds (e.g. -2.5 if filming began 2.5 s after the log; the log's wall-clock start is in its header)",
        path.display()
    );
    Ok(())
}

/// Runs `afm capture` (step-and-shoot, or continuous with `--continuous`).
pub fn capture(a: CaptureArgs) -> anyhow::Result<()> {
    if a.continuous {
        return capture_continuous(&a);
    }
    let camera_cmd = a
        .camera_cmd
        .clone()
        .context("step-and-shoot needs --camera-cmd (or use --continuous)")?;
    let mut stages = Stages::default();
    stages.start("open");
    let mut st =
        open_stage(&a.stage).with_context(|| format!("cannot open stage {:?}", a.stage))?;
    let plan = parse_plan(&a.plan, st.as_ref())?;
    for w in &plan.warnings {
        eprintln!("warning: {w}");
    }
    let frames_dir = a.out.join("frames");
    std::fs::create_dir_all(&frames_dir)
        .with_context(|| format!("cannot create {}", frames_dir.display()))?;
    let log = a.out.join("frames.jsonl");
    let done = if a.resume {
        read_records(&log)?
    } else {
        if log.exists() {
            bail!(
                "{} exists: pass --resume to continue that capture, or use another --out",
                log.display()
            );
        }
        Vec::new()
    };
    let opts = ShootOptions {
        move_timeout: Duration::from_secs_f64(a.move_timeout),
        tolerance_deg: None,
        done: done.clone(),
    };
    stages.start("shoot");
    let bar = progress(plan.angles.len(), "shoot");
    bar.set_position(done.len() as u64);
    let mut records = done;
    let mut log_err: Option<anyhow::Error> = None;
    let summary = afm_capture::step_and_shoot(
        st.as_mut(),
        &plan.angles,
        &opts,
        |i, _angles| {
            let path = frames_dir.join(format!("{i:05}.{}", a.ext));
            let cmd = camera_cmd.replace("{path}", &shell_quote(&path.to_string_lossy()));
            let out = std::process::Command::new("sh")
                .arg("-c")
                .arg(&cmd)
                .output()
                .map_err(|e| afm_capture::Error::trigger(i, format!("cannot run sh: {e}")))?;
            if !out.status.success() {
                return Err(afm_capture::Error::trigger(
                    i,
                    format!(
                        "{cmd:?} exited with {}: {}",
                        out.status,
                        String::from_utf8_lossy(&out.stderr).trim()
                    ),
                ));
            }
            if !path.exists() {
                return Err(afm_capture::Error::trigger(
                    i,
                    format!("{cmd:?} did not write {}", path.display()),
                ));
            }
            Ok(path)
        },
        |rec| {
            if let Err(e) = append_record(&log, &rec) {
                log_err.get_or_insert(e.into());
            }
            records.push(rec);
            bar.inc(1);
        },
    );
    bar.finish_and_clear();
    if let Some(e) = log_err {
        return Err(e.context("cannot write the frame log"));
    }
    let summary = summary.with_context(|| {
        format!(
            "capture stopped after {} frames; rerun with --resume to continue",
            records.len()
        )
    })?;
    if let Some(ip) = &a.intrinsics {
        stages.start("write");
        let intr = Intrinsics::load(ip)?;
        let cap = afm_core::capture::Capture {
            dir: a.out.clone(),
            camera: afm_core::camera::Camera {
                width: intr.w,
                height: intr.h,
                projection: afm_core::camera::Projection::Pinhole {
                    fl_x: intr.fl_x as f32,
                    fl_y: intr.fl_y as f32,
                    cx: intr.cx as f32,
                    cy: intr.cy as f32,
                },
                camera_to_world: glam::Mat4::IDENTITY,
            },
            mesh: a.mesh.clone(),
            color: afm_core::capture::ColorEncoding::Srgb,
            exposure: 1.0,
            frames: records
                .iter()
                .map(|r| afm_core::capture::Frame {
                    file_path: format!(
                        "frames/{}",
                        r.image
                            .file_name()
                            .map(|f| f.to_string_lossy().into_owned())
                            .unwrap_or_default()
                    ),
                    object_to_world: glam::Mat4::from_quat(r.reported.stage_rotation()),
                    time_s: Some(r.time_s),
                    mask_path: None,
                })
                .collect(),
            stage: Some(serde_json::json!({
                "kind": "step-and-shoot",
                "spec": a.stage,
                "plan": a.plan,
                "angles_deg": records.iter().map(|r| [r.reported.pan_deg, r.reported.tilt_deg]).collect::<Vec<_>>(),
                "pose_source": {"poses": "stage", "mount_calibrated": false,
                    "note": "poses = R_y(pan) R_x(tilt) of the reported angles with an uncalibrated (identity) mount"},
                "distortion": {"k1": intr.k1, "k2": intr.k2, "undistorted": false},
            })),
            truth: None,
        };
        cap.save(&a.out)?;
    }
    eprintln!(
        "captured {} frames ({} resumed, {} in the plan) into {}; {}",
        summary.shot,
        summary.resumed,
        summary.total,
        a.out.display(),
        stages.summary()
    );
    Ok(())
}

/// Arguments of `afm import-video`.
#[derive(clap::Args, Debug)]
pub struct ImportVideoArgs {
    /// The video (anything FFmpeg decodes: H.264/H.265 in MP4/MOV, ...).
    pub file: PathBuf,
    /// The object's mesh (OBJ, glTF/GLB, PLY).
    #[arg(long)]
    pub mesh: PathBuf,
    /// Camera intrinsics (afm-intrinsics/1, from `afm calibrate`).
    #[arg(long)]
    pub camera: PathBuf,
    /// Output capture folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Keep every K-th frame.
    #[arg(long, default_value_t = 1)]
    pub every: usize,
    /// Crop `x,y,w,h` in pixels of the video frame.
    #[arg(long)]
    pub crop: Option<String>,
    /// Transfer function to undo: `srgb`, `2.2` (any gamma) or `linear`.
    #[arg(long, default_value = "srgb")]
    pub gamma: String,
    /// Stage-angle log (CSV `time_s,pan_deg[,tilt_deg]` on the video's clock).
    #[arg(long)]
    pub stage_log: Option<PathBuf>,
    /// Seconds added to the stage log's times to put them on the video's clock: a frame at
    /// video time t gets the angles logged at t - OFFSET (e.g. -2.5 when the video was
    /// started 2.5 s after the log).
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    pub stage_offset: f64,
    /// Mount calibration (afm-mount/1, from `afm register --refine-mount --mount-out`)
    /// placing the stage angles: pose = stage_to_world * R_y(pan) R_x(tilt) *
    /// object_to_platform. Without it the mount is identity and uncalibrated.
    #[arg(long, requires = "stage_log")]
    pub mount: Option<PathBuf>,
}

/// Runs `afm import-video`.
pub fn import(a: ImportVideoArgs) -> anyhow::Result<()> {
    let mut stages = Stages::default();
    stages.start("probe");
    let intr = Intrinsics::load(&a.camera)?;
    let mut opts = ImportOptions::new(intr, a.mesh.clone());
    opts.every = a.every;
    opts.crop = a.crop.as_deref().map(Crop::parse).transpose()?;
    opts.transfer = Transfer::parse(&a.gamma)?;
    opts.stage_log = a
        .stage_log
        .as_deref()
        .map(|p| StageLog::load(p, a.stage_offset))
        .transpose()?;
    if let Some(m) = &a.mount {
        opts.mount = afm_capture::mount::Mount::load(m)?;
        opts.mount_calibrated = true;
    }
    stages.start("decode+write");
    let bar = progress(0, "import");
    let sum = import_video(&a.file, &a.out, &opts, |done, total| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    })?;
    bar.finish_and_clear();
    eprintln!(
        "{}: {} ({}x{}), {} frames decoded, {} written to {}, {} pixels flagged invalid; {}",
        a.file.display(),
        sum.info.codec,
        sum.info.width,
        sum.info.height,
        sum.decoded,
        sum.written,
        a.out.display(),
        sum.invalid_pixels,
        stages.summary()
    );
    if opts.stage_log.is_none() {
        eprintln!(
            "poses are identity placeholders: run `afm register {}`",
            a.out.display()
        );
    }
    Ok(())
}

/// Arguments of `afm calibrate`.
#[derive(clap::Args, Debug)]
pub struct CalibrateArgs {
    /// Folder of checkerboard photos (PNG, JPEG, TIFF).
    #[arg(long)]
    pub images: PathBuf,
    /// Inner corners `COLSxROWS`, e.g. 9x6.
    #[arg(long)]
    pub board: String,
    /// Side of a square, in world units (e.g. metres).
    #[arg(long)]
    pub square: f64,
    /// Output intrinsics file.
    #[arg(long, default_value = "intrinsics.json")]
    pub out: PathBuf,
    /// Leave out photos where the board is not found (listed) instead of failing.
    #[arg(long)]
    pub skip_unfound: bool,
}

fn list_images(dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("cannot read {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension()
                .and_then(|e| e.to_str())
                .map(|e| {
                    matches!(
                        e.to_ascii_lowercase().as_str(),
                        "png" | "jpg" | "jpeg" | "tif" | "tiff"
                    )
                })
                .unwrap_or(false)
        })
        .collect();
    v.sort();
    if v.is_empty() {
        bail!("{}: no PNG, JPEG or TIFF images", dir.display());
    }
    Ok(v)
}

/// Runs `afm calibrate`.
pub fn calibrate(a: CalibrateArgs) -> anyhow::Result<()> {
    let mut stages = Stages::default();
    stages.start("detect+solve");
    let board = Board::parse(&a.board, a.square)?;
    let paths = list_images(&a.images)?;
    let bar = progress(paths.len(), "corners");
    let (cal, skipped) = calibrate_files(&paths, &board, a.skip_unfound, |i| {
        bar.set_position(i as u64 + 1)
    })?;
    bar.finish_and_clear();
    for (p, why) in &skipped {
        eprintln!("skipped {}: {why}", p.display());
    }
    let c = cal.intrinsics;
    c.save(&a.out, Some(cal.rms_px), Some(cal.poses.len()))?;
    println!(
        "{} views: fl_x {:.3} fl_y {:.3} cx {:.3} cy {:.3} k1 {:.5} k2 {:.5}; RMS reprojection {:.3} px",
        cal.poses.len(),
        c.fl_x,
        c.fl_y,
        c.cx,
        c.cy,
        c.k1,
        c.k2,
        cal.rms_px
    );
    eprintln!("wrote {}; {}", a.out.display(), stages.summary());
    Ok(())
}

/// Arguments of `afm register`.
#[derive(clap::Args, Debug)]
#[command(group(clap::ArgGroup::new("first").required(true).args(["first_pose", "correspondences"])))]
pub struct RegisterArgs {
    /// Capture folder (or its capture.json); updated in place.
    pub capture: PathBuf,
    /// Pose file `{"object_to_world": [[..]..]}` of frame 0.
    #[arg(long)]
    pub first_pose: Option<PathBuf>,
    /// 2D-3D correspondences of frame 0 (afm-correspondences/1).
    #[arg(long)]
    pub correspondences: Option<PathBuf>,
    /// Most points tracked at once.
    #[arg(long, default_value_t = 200)]
    pub max_points: usize,
    /// Where the capture has stage angles (`stage.angles_deg`), use the registration only to
    /// calibrate the mount, and write the poses of the reported angles placed by it.
    #[arg(long)]
    pub refine_mount: bool,
    /// Start the mount fit from this calibration (afm-mount/1) instead of a closed-form
    /// estimate.
    #[arg(long, requires = "refine_mount")]
    pub mount: Option<PathBuf>,
    /// Also write the refined mount to this file (afm-mount/1), for `afm import-video --mount`.
    #[arg(long, requires = "refine_mount")]
    pub mount_out: Option<PathBuf>,
}

/// Runs `afm register`.
pub fn register(a: RegisterArgs) -> anyhow::Result<()> {
    let mut stages = Stages::default();
    stages.start("register");
    let first = match (&a.first_pose, &a.correspondences) {
        (Some(p), _) => FirstPose::Pose(load_pose(p)?),
        (None, Some(c)) => FirstPose::Correspondences(Correspondences::load(c)?),
        _ => bail!("give --first-pose or --correspondences"),
    };
    let dir = if a.capture.is_dir() {
        a.capture.clone()
    } else {
        a.capture
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_else(|| PathBuf::from("."))
    };
    let n = afm_core::capture::Capture::load(&dir)?.frames.len();
    let opts = RegisterOptions {
        max_points: a.max_points,
        min_points: (a.max_points * 3 / 5).max(12),
        ..Default::default()
    };
    let refinement = if a.refine_mount {
        MountRefinement::Refine {
            start: a
                .mount
                .as_deref()
                .map(afm_capture::mount::Mount::load)
                .transpose()?
                .map(Box::new),
        }
    } else {
        MountRefinement::Off
    };
    let bar = progress(n, "track");
    let reg = register_capture(&dir, &first, &opts, &refinement, |i, _| {
        bar.set_position(i as u64 + 1)
    })?;
    bar.finish_and_clear();
    if let Some(fit) = &reg.mount {
        println!(
            "mount refined over {} frames: residual RMS {:.3} deg (max {:.3}), {:.4} (max {:.4}) in translation{}",
            fit.frames,
            fit.rms_rotation_deg,
            fit.max_rotation_deg,
            fit.rms_translation,
            fit.max_translation,
            if fit.several_axes {
                ""
            } else {
                "; one rotation axis: the turn about it and the shift along it are not calibrated"
            }
        );
        if let Some(out) = &a.mount_out {
            fit.mount.save(out, Some(fit))?;
            eprintln!("wrote the mount to {}", out.display());
        }
    }
    let s = reg.summary_json();
    println!(
        "{} frames registered: mean RMS {:.3} px (worst {:.3}), fewest inliers {}, {} re-detections, {:.1} deg turned",
        s["frames"], s["mean_rms_px"].as_f64().unwrap_or(0.0), s["worst_rms_px"].as_f64().unwrap_or(0.0),
        s["min_inliers"], s["redetections"], s["total_rotation_deg"].as_f64().unwrap_or(0.0)
    );
    eprintln!(
        "wrote object_to_world per frame{} into {}; {}",
        if reg.mount.is_some() {
            " (stage angles + refined mount)"
        } else {
            ""
        },
        dir.join("capture.json").display(),
        stages.summary()
    );
    Ok(())
}
