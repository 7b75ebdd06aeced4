//! # afm-capture
//!
//! Driving the rotation stage of an afm ("Appearance-from-Motion", Dong et al. 2014)
//! capture: one [`RotationStage`] trait with backends for a Directed Perception PTU-D46
//! pan-tilt unit ([`ptu::PtuD46`]), a GRBL 1.1 turntable ([`grbl::Grbl`]) and an in-process
//! simulation ([`sim::SimStage`]); a port-spec parser ([`open_stage`]); rotation plans
//! ([`plan`]); a step-and-shoot acquisition loop that can be resumed
//! ([`acquire::step_and_shoot`]) and a continuous one that logs the reported angles with
//! timestamps while a video is filmed ([`continuous`], on the clocks of [`clock`]); the mount
//! calibration that turns stage angles into poses ([`mount`]); camera calibration by Zhang's
//! method ([`calibrate`]),
//! video import through FFmpeg ([`video`]) and registration of the mesh to every frame,
//! the paper's §5 ([`register`]), on small dense solvers ([`linalg`]).
//!
//! Rule kept by every backend: a pose is never reported as known when it is not. Angles come
//! from querying the controller after it stopped, never from what was commanded, and after
//! any error on the wire the pose is unknown until queried again.
//!
//! The serial backends are tested against firmware emulators on pseudo-terminals
//! ([`emulator`], also available to the CLI with the `emulators` feature).

pub mod acquire;
pub mod calibrate;
pub mod clock;
pub mod continuous;
#[cfg(any(test, feature = "emulators"))]
pub mod emulator;
pub mod error;
pub mod grbl;
pub mod linalg;
mod link;
pub mod mount;
pub mod plan;
pub mod ptu;
pub mod register;
pub mod sim;
pub mod spec;
pub mod stage;
pub mod video;

pub use acquire::{step_and_shoot, FrameRecord, ShootOptions, Summary};
pub use error::{Error, Result};
pub use spec::{open_stage, StageSpec};
pub use stage::{Angles, Axes, Limits, Resolution, RotationStage};
