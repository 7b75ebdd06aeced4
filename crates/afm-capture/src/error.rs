//! The one error type of afm-capture. Every stage error names the port (or `sim`) and what
//! happened on it, so an operator can tell a cabling fault from a firmware refusal without
//! reading the source.

use std::path::PathBuf;
use std::time::Duration;

/// Errors raised by afm-capture.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The serial port could not be opened or configured.
    #[error("{port}: cannot open serial port: {source}")]
    Open {
        port: String,
        #[source]
        source: serialport::Error,
    },
    /// The firmware refused a command (`! message` on a PTU, `error:N` on GRBL).
    #[error("{port}: {command:?} refused by the stage: {message}")]
    Refused {
        port: String,
        command: String,
        message: String,
    },
    /// No (complete) reply came in time.
    #[error("{port}: no reply to {command:?} within {} ms", timeout.as_millis())]
    Timeout {
        port: String,
        command: String,
        timeout: Duration,
    },
    /// Bytes that are not a reply of the protocol (wrong baud rate, wrong device, line noise).
    #[error("{port}: unexpected bytes in reply to {command:?}: {excerpt}")]
    Garbage {
        port: String,
        command: String,
        /// Hex dump of (the start of) the offending bytes, with a printable rendering.
        excerpt: String,
    },
    /// An axis ran into a limit switch (`!P`/`!T` on a PTU, `ALARM:1`/`ALARM:2` on GRBL).
    /// The stage stopped somewhere short of its target; its pose is unknown until re-queried.
    #[error("{port}: {axis} limit hit during {command:?}; the pose is unknown until re-queried")]
    LimitHit {
        port: String,
        axis: String,
        command: String,
    },
    /// The controller is in an alarm state (GRBL `ALARM:N` or `<Alarm|...>`): it refuses
    /// motion and its position cannot be trusted until it is homed or unlocked.
    #[error("{port}: stage in alarm ({what}); home it (or unlock it) before moving")]
    Alarm { port: String, what: String },
    /// The port failed or vanished (unplugged, emulator gone).
    #[error("{port}: I/O error during {command:?}: {source}")]
    Io {
        port: String,
        command: String,
        #[source]
        source: std::io::Error,
    },
    /// The port reported end of file: the other side closed it.
    #[error("{port}: port closed (end of file) during {command:?}")]
    Disconnected { port: String, command: String },
    /// A target outside the stage's travel; nothing was sent.
    #[error(
        "{port}: {axis} target {target_deg} deg is outside the limits [{min_deg}, {max_deg}] deg"
    )]
    OutOfRange {
        port: String,
        axis: String,
        target_deg: f64,
        min_deg: f64,
        max_deg: f64,
    },
    /// The stage settled somewhere other than where it was sent.
    #[error("{port}: frame {frame}: commanded {commanded}, stage reports {reported} (tolerance {tolerance_deg} deg)")]
    NotReached {
        port: String,
        frame: usize,
        commanded: String,
        reported: String,
        tolerance_deg: f64,
    },
    /// The stage stopped making progress before reaching where it was sent (continuous
    /// capture: a stall, an obstacle, a motor fault).
    #[error("{port}: stalled at {reported} on the way to {target} (no progress for {seconds} s)")]
    Stalled {
        port: String,
        target: String,
        reported: String,
        seconds: f64,
    },
    /// A port spec such as `ptu-d46:/dev/ttyUSB0@9600` that cannot be parsed.
    #[error("port spec {spec:?}: {what}")]
    Spec { spec: String, what: String },
    /// The camera trigger (or whatever the caller runs per frame) failed.
    #[error("frame {frame}: trigger failed: {message}")]
    Trigger { frame: usize, message: String },
    /// Frames recorded by an earlier run that do not fit the plan being resumed.
    #[error("cannot resume: {0}")]
    Resume(String),
    /// An I/O failure on a named file (the frame log).
    #[error("{}: {source}", path.display())]
    File {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// An argument that cannot be used.
    #[error("{0}")]
    Invalid(String),
    /// A named input file (image, video, intrinsics, correspondences, stage log) whose
    /// contents cannot be used: the board not found in a calibration image, a bad key, ...
    #[error("{}: {what}", path.display())]
    Input { path: PathBuf, what: String },
    /// An external program (ffmpeg, ffprobe) missing or failing.
    #[error("{program}: {what}")]
    Program { program: String, what: String },
    /// A computation that cannot proceed with the data given (too few views, degenerate
    /// geometry, tracking lost at a frame).
    #[error("{0}")]
    Solve(String),
    /// An error of afm-core (capture, mesh and image files).
    #[error(transparent)]
    Core(#[from] afm_core::Error),
}

/// Result alias used throughout afm-capture.
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// A trigger failure on `frame`.
    pub fn trigger(frame: usize, message: impl Into<String>) -> Self {
        Error::Trigger {
            frame,
            message: message.into(),
        }
    }

    /// An [`Error::Input`] on `path`.
    pub fn input(path: impl AsRef<std::path::Path>, what: impl Into<String>) -> Self {
        Error::Input {
            path: path.as_ref().to_path_buf(),
            what: what.into(),
        }
    }

    /// True for errors after which the stage's pose cannot be trusted (everything that
    /// happened on the wire, as opposed to a refused argument checked before sending).
    pub fn loses_pose(&self) -> bool {
        !matches!(
            self,
            Error::OutOfRange { .. }
                | Error::Spec { .. }
                | Error::Trigger { .. }
                | Error::Resume(_)
                | Error::File { .. }
                | Error::Invalid(_)
                | Error::Input { .. }
                | Error::Program { .. }
                | Error::Solve(_)
                | Error::Core(_)
        )
    }
}

/// Reads `path` as JSON; with `format`, its `"format"` key must equal it. Errors name the
/// file.
pub fn read_json(path: &std::path::Path, format: Option<&str>) -> Result<serde_json::Value> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::File {
        path: path.to_path_buf(),
        source: e,
    })?;
    let v: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| Error::input(path, format!("not JSON: {e}")))?;
    if let Some(f) = format {
        if v["format"] != f {
            return Err(Error::input(path, format!("\"format\" must be {f:?}")));
        }
    }
    Ok(v)
}

/// Hex dump of at most the first 32 bytes, then a printable rendering, e.g.
/// `ff fe 00 6a 75 6e 6b 0d 0a (9 bytes) "\xff\xfe\0junk\r\n"`.
pub fn hex_excerpt(bytes: &[u8]) -> String {
    const MAX: usize = 32;
    let shown = &bytes[..bytes.len().min(MAX)];
    let hex: Vec<String> = shown.iter().map(|b| format!("{b:02x}")).collect();
    let more = if bytes.len() > MAX { " ..." } else { "" };
    format!(
        "{}{more} ({} bytes) \"{}\"",
        hex.join(" "),
        bytes.len(),
        shown.escape_ascii()
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hex_excerpt_shows_hex_count_and_text() {
        let s = hex_excerpt(b"\xff\xfe\x00junk\r\n");
        assert_eq!(
            s,
            "ff fe 00 6a 75 6e 6b 0d 0a (9 bytes) \"\\xff\\xfe\\x00junk\\r\\n\""
        );
        let long = hex_excerpt(&[b'a'; 40]);
        assert!(long.contains("... (40 bytes)"), "{long}");
    }
}
