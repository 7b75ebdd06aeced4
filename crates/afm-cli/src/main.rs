//! `afm`: the Appearance-from-Motion command-line tool.
//!
//! The commands live in [`cmd`]; this file only parses the command line, dispatches and
//! prints errors (with their chain of causes) before exiting non-zero.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod cmd;

/// Appearance-from-Motion (Dong et al. 2014): synthetic captures, relighting, scoring.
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
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let outcome = match cli.command {
        Command::Synth(a) => cmd::synth::run(a),
        Command::Relight(a) => cmd::relight::run(a),
        Command::Eval(a) => cmd::eval::run(a),
        Command::Info(a) => cmd::info::run(a),
        Command::Bench(a) => cmd::bench::run(a),
    };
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
