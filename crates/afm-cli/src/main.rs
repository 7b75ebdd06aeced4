//! `afm`: the Appearance-from-Motion command-line tool.
//!
//! The commands live in [`cmd`]; this file only parses the command line, dispatches and
//! prints errors (with their chain of causes) before exiting non-zero.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod cmd;

/// Appearance-from-Motion (Dong et al. 2014): reconstruction, synthetic captures, relighting, scoring.
#[derive(Parser, Debug)]
#[command(name = "afm", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Render a synthetic capture (frames, masks, mesh, capture.json) and its truth.
    Synth(cmd::synth::SynthArgs),
    /// Render a result's recovered materials under another environment.
    Relight(cmd::relight::RelightArgs),
    /// Score a result against a truth result by relighting both and comparing maps.
    Eval(cmd::eval::EvalArgs),
    /// Describe a capture or result folder and report what is wrong with it.
    Info(cmd::info::InfoArgs),
    /// Measure the trace integral's throughput on each backend.
    Bench(cmd::bench::BenchArgs),
    /// Recover diffuse/specular albedo, NDF and lighting from a capture (the paper's §4).
    Reconstruct(cmd::reconstruct::ReconstructArgs),
    /// Diagnostics against ground truth (each stage alone given the truth).
    Validate(cmd::validate::ValidateArgs),
    /// Drive a rotation stage: status, home, move (bring-up).
    Stage(cmd::capture::StageArgs),
    /// Step-and-shoot capture with a rotation stage and a camera command (resumable), or a
    /// continuous sweep logging the stage's angles while a video is filmed.
    Capture(cmd::capture::CaptureArgs),
    /// Import a video (via ffmpeg) as a capture folder: timestamps, crop, linearise, undistort.
    ImportVideo(cmd::capture::ImportVideoArgs),
    /// Calibrate a camera from checkerboard photos (Zhang's method, radial distortion).
    Calibrate(cmd::capture::CalibrateArgs),
    /// Register the mesh to every frame of a capture (PnP, then Lucas-Kanade tracking); with
    /// stage angles, calibrate the mount from it.
    Register(cmd::capture::RegisterArgs),
    /// The embedded default job: synthesise a patchwork sphere, reconstruct it, score it.
    Demo(DemoArgs),
}

/// Arguments of `afm demo`.
#[derive(clap::Args, Debug)]
struct DemoArgs {
    /// Output folder (capture/, result/ and report.json inside).
    #[arg(long, default_value = "afm-demo")]
    out: std::path::PathBuf,
    /// Surface points per atlas axis.
    #[arg(long, default_value_t = 24)]
    points: u32,
    /// Frames of the capture.
    #[arg(long, default_value_t = 96)]
    frames: u32,
    /// Iterations of the reconstruction after the initialisation.
    #[arg(long, default_value_t = 3)]
    iterations: u32,
}

/// `afm demo`: four materials on a sphere under the procedural studio (sharp-edged soft
/// boxes), two rotation axes; reconstruct; relight under the other procedural
/// environments at novel poses and print the error table. Nothing is read from disk.
fn demo(a: DemoArgs) -> anyhow::Result<()> {
    let cap = a.out.join("capture");
    let res = a.out.join("result");
    let s = |p: &std::path::Path| p.to_string_lossy().into_owned();
    let pts = format!("{0}x{0}", a.points);
    // Four pixels per point along each axis: the traces then sample each point's own
    // radiance rather than a blend of its neighbours'.
    let img = (4 * a.points).to_string();
    let iterations = a.iterations.to_string();
    let frames = a.frames.to_string();
    let steps: Vec<Vec<String>> = vec![
        vec![
            "afm",
            "synth",
            "--out",
            &s(&cap),
            "--force",
            "--shape",
            "sphere",
            "--material",
            "patchwork",
            "--env",
            "studio",
            "--env-n",
            "64",
            "--axes",
            "2",
            "--frames",
            &frames,
            "--camera",
            "ortho",
            "--width",
            &img,
            "--height",
            &img,
            "--points",
            &pts,
        ]
        .into_iter()
        .map(String::from)
        .collect(),
        vec![
            "afm",
            "reconstruct",
            &s(&cap),
            "--out",
            &s(&res),
            "--points",
            &pts,
            "--iterations",
            &iterations,
        ]
        .into_iter()
        .map(String::from)
        .collect(),
        vec![
            "afm",
            "eval",
            &s(&res),
            "--truth",
            &s(&cap.join("truth")),
            "--env-n",
            "64",
            "--out",
            &s(&a.out.join("report.json")),
            "--figures",
            &s(&a.out.join("figures")),
        ]
        .into_iter()
        .map(String::from)
        .collect(),
    ];
    let t0 = std::time::Instant::now();
    for argv in steps {
        eprintln!("$ {}", argv.join(" "));
        let cli = Cli::try_parse_from(&argv)?;
        dispatch(cli.command)?;
    }
    eprintln!(
        "demo finished in {:.1} s{}; outputs in {}",
        t0.elapsed().as_secs_f64(),
        cmd::peak_rss_summary()
            .map(|m| format!(", {m}"))
            .unwrap_or_default(),
        a.out.display()
    );
    Ok(())
}

fn dispatch(c: Command) -> anyhow::Result<()> {
    match c {
        Command::Synth(a) => cmd::synth::run(a),
        Command::Relight(a) => cmd::relight::run(a),
        Command::Eval(a) => cmd::eval::run(a),
        Command::Info(a) => cmd::info::run(a),
        Command::Bench(a) => cmd::bench::run(a),
        Command::Reconstruct(a) => cmd::reconstruct::run(a),
        Command::Validate(a) => cmd::validate::run(a),
        Command::Stage(a) => cmd::capture::stage(a),
        Command::Capture(a) => cmd::capture::capture(a),
        Command::ImportVideo(a) => cmd::capture::import(a),
        Command::Calibrate(a) => cmd::capture::calibrate(a),
        Command::Register(a) => cmd::capture::register(a),
        Command::Demo(a) => demo(a),
    }
}

/// Restores the default action of `SIGPIPE` (terminate quietly), which the Rust runtime
/// sets to ignore: `afm validate ... | head` would otherwise panic in `println!` once
/// `head` closes the pipe. Every Unix tool behaves this way.
#[cfg(unix)]
#[allow(unsafe_code)]
fn default_sigpipe() {
    // SAFETY: called once at the start of `main`, before any other thread exists;
    // `signal` with `SIG_DFL` installs no handler code of ours.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

fn main() -> ExitCode {
    #[cfg(unix)]
    default_sigpipe();
    let cli = Cli::parse();
    let outcome = dispatch(cli.command);
    match outcome {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // Printed by hand: anyhow's Debug form would add a backtrace under RUST_BACKTRACE.
            eprintln!("error: {e}");
            for cause in e.chain().skip(1) {
                eprintln!("  caused by: {cause}");
            }
            ExitCode::FAILURE
        }
    }
}
