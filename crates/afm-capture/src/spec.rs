//! Port specs: the one string a user types to pick a stage.
//!
//! ```text
//! ptu-d46:/dev/ttyUSB0[@9600]
//! grbl:/dev/ttyACM0[@115200][?deg_per_unit=1&feed_deg_per_s=30]
//! sim[?axes=1|2&speed=50&realtime=0|1]
//! ```
//! Baud rates default to the firmware's (9600 for the PTU, 115200 for GRBL). Unknown
//! options are errors, so a typo cannot silently select a default.

use crate::clock::{MonotonicClock, SharedClock};
use crate::grbl::{Grbl, GrblOptions};
use crate::ptu::{PtuD46, PtuOptions};
use crate::sim::{SimConfig, SimStage};
use crate::stage::RotationStage;
use crate::{Error, Result};

/// A parsed port spec.
#[derive(Clone, Debug, PartialEq)]
pub enum StageSpec {
    /// A PTU-D46 on `path`.
    PtuD46 { path: String, baud: u32 },
    /// A GRBL turntable on `path`.
    Grbl {
        path: String,
        baud: u32,
        deg_per_unit: f64,
        feed_deg_per_s: Option<f64>,
    },
    /// The simulated stage.
    Sim {
        pan_tilt: bool,
        speed_deg_per_s: Option<f64>,
        realtime: bool,
    },
}

impl StageSpec {
    /// Parses a spec (see the module docs).
    pub fn parse(spec: &str) -> Result<Self> {
        let err = |what: String| Error::Spec {
            spec: spec.to_string(),
            what,
        };
        let (main, query) = match spec.split_once('?') {
            Some((m, q)) => (m, Some(q)),
            None => (spec, None),
        };
        let mut options: Vec<(&str, &str)> = Vec::new();
        for kv in query.unwrap_or("").split('&').filter(|s| !s.is_empty()) {
            let (k, v) = kv
                .split_once('=')
                .ok_or_else(|| err(format!("option {kv:?} is not key=value")))?;
            options.push((k, v));
        }
        let num = |k: &str, v: &str| -> Result<f64> {
            match v.parse::<f64>() {
                Ok(x) if x.is_finite() => Ok(x),
                _ => Err(err(format!("{k}={v:?} is not a number"))),
            }
        };
        if main == "sim" {
            let (mut pan_tilt, mut speed, mut realtime) = (true, None, false);
            for (k, v) in options {
                match (k, v) {
                    ("axes", "1") => pan_tilt = false,
                    ("axes", "2") => pan_tilt = true,
                    ("speed", _) if num(k, v)? > 0.0 => speed = Some(num(k, v)?),
                    ("realtime", "0" | "1") => realtime = v == "1",
                    _ => return Err(err(format!("unknown or bad sim option {k}={v}"))),
                }
            }
            return Ok(StageSpec::Sim {
                pan_tilt,
                speed_deg_per_s: speed,
                realtime,
            });
        }
        let (kind, rest) = main
            .split_once(':')
            .ok_or_else(|| err("expected ptu-d46:PATH[@BAUD], grbl:PATH[@BAUD] or sim".into()))?;
        let (path, baud) = match rest.rsplit_once('@') {
            Some((p, b)) => {
                let b: u32 = b
                    .parse()
                    .ok()
                    .filter(|&b| b > 0)
                    .ok_or_else(|| err(format!("baud rate {b:?} is not a positive integer")))?;
                (p, Some(b))
            }
            None => (rest, None),
        };
        if path.is_empty() {
            return Err(err("the port path is empty".into()));
        }
        match kind {
            "ptu-d46" | "ptu" => {
                if let Some((k, _)) = options.first() {
                    return Err(err(format!("ptu-d46 takes no option {k:?}")));
                }
                Ok(StageSpec::PtuD46 {
                    path: path.into(),
                    baud: baud.unwrap_or(crate::ptu::DEFAULT_BAUD),
                })
            }
            "grbl" => {
                let (mut deg_per_unit, mut feed) = (1.0, None);
                for (k, v) in options {
                    match k {
                        "deg_per_unit" => deg_per_unit = num(k, v)?,
                        "feed_deg_per_s" => feed = Some(num(k, v)?),
                        _ => return Err(err(format!("unknown grbl option {k:?}"))),
                    }
                }
                if deg_per_unit == 0.0 {
                    return Err(err("deg_per_unit must be nonzero".into()));
                }
                if feed.is_some_and(|f| f <= 0.0) {
                    return Err(err("feed_deg_per_s must be positive".into()));
                }
                Ok(StageSpec::Grbl {
                    path: path.into(),
                    baud: baud.unwrap_or(crate::grbl::DEFAULT_BAUD),
                    deg_per_unit,
                    feed_deg_per_s: feed,
                })
            }
            _ => Err(err(format!(
                "unknown stage kind {kind:?} (ptu-d46, grbl or sim)"
            ))),
        }
    }

    /// Connects to the stage.
    pub fn open(&self) -> Result<Box<dyn RotationStage>> {
        self.open_with_clock(None)
    }

    /// Connects to the stage; a simulated stage times its motion on `clock` when given (a
    /// [`VirtualClock`](crate::clock::VirtualClock) shared with the acquisition loop), on the
    /// monotonic clock with `realtime=1`, and not at all otherwise. Serial stages move in
    /// real time whatever the clock.
    pub fn open_with_clock(&self, clock: Option<SharedClock>) -> Result<Box<dyn RotationStage>> {
        Ok(match self {
            StageSpec::PtuD46 { path, baud } => {
                Box::new(PtuD46::open(path, *baud, PtuOptions::default())?)
            }
            StageSpec::Grbl {
                path,
                baud,
                deg_per_unit,
                feed_deg_per_s,
            } => Box::new(Grbl::open(
                path,
                *baud,
                GrblOptions {
                    deg_per_unit: *deg_per_unit,
                    feed_deg_per_s: *feed_deg_per_s,
                    ..GrblOptions::default()
                },
            )?),
            StageSpec::Sim {
                pan_tilt,
                speed_deg_per_s,
                realtime,
            } => {
                let mut cfg = if *pan_tilt {
                    SimConfig::pan_tilt()
                } else {
                    SimConfig::turntable()
                };
                if let Some(s) = speed_deg_per_s {
                    cfg.speed_deg_per_s = *s;
                }
                cfg.realtime = *realtime;
                match clock {
                    Some(c) => Box::new(SimStage::with_clock(cfg, c)?),
                    None if *realtime => Box::new(SimStage::with_clock(
                        cfg,
                        std::sync::Arc::new(MonotonicClock::new()),
                    )?),
                    None => Box::new(SimStage::new(cfg)?),
                }
            }
        })
    }
}

/// Parses `spec` and connects: `ptu-d46:/dev/ttyUSB0@9600`, `grbl:/dev/ttyACM0?deg_per_unit=1`,
/// `sim`.
pub fn open_stage(spec: &str) -> Result<Box<dyn RotationStage>> {
    StageSpec::parse(spec)?.open()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stage::Axes;

    #[test]
    fn specs_parse_with_defaults_and_options() {
        assert_eq!(
            StageSpec::parse("ptu-d46:/dev/ttyUSB0@9600").unwrap(),
            StageSpec::PtuD46 {
                path: "/dev/ttyUSB0".into(),
                baud: 9600
            }
        );
        assert_eq!(
            StageSpec::parse("ptu-d46:COM3").unwrap(),
            StageSpec::PtuD46 {
                path: "COM3".into(),
                baud: 9600
            }
        );
        assert_eq!(
            StageSpec::parse("grbl:/dev/ttyACM0").unwrap(),
            StageSpec::Grbl {
                path: "/dev/ttyACM0".into(),
                baud: 115200,
                deg_per_unit: 1.0,
                feed_deg_per_s: None
            }
        );
        assert_eq!(
            StageSpec::parse("grbl:/dev/ttyACM0@57600?deg_per_unit=0.5&feed_deg_per_s=20").unwrap(),
            StageSpec::Grbl {
                path: "/dev/ttyACM0".into(),
                baud: 57600,
                deg_per_unit: 0.5,
                feed_deg_per_s: Some(20.0)
            }
        );
        let s = open_stage("sim?axes=1&speed=90").unwrap();
        assert_eq!((s.port(), s.axes()), ("sim", Axes::Pan));
    }

    #[test]
    fn bad_specs_say_what_is_wrong() {
        for (spec, needle) in [
            ("ptu-d46:/dev/ttyUSB0@fast", "baud"),
            ("grbl:/dev/ttyACM0?deg_per_unit=x", "deg_per_unit"),
            ("grbl:/dev/ttyACM0?degs=1", "degs"),
            ("grbl:/dev/ttyACM0?deg_per_unit=0", "nonzero"),
            ("pelco:/dev/ttyS0", "pelco"),
            ("/dev/ttyUSB0", "expected"),
            ("ptu-d46:@9600", "empty"),
            ("sim?axes=3", "axes"),
        ] {
            let e = StageSpec::parse(spec).unwrap_err().to_string();
            assert!(e.contains(spec) && e.contains(needle), "{spec}: {e}");
        }
        let e = open_stage("ptu-d46:/dev/afm-no-such-port")
            .err()
            .unwrap()
            .to_string();
        assert!(
            e.contains("/dev/afm-no-such-port") && e.contains("cannot open"),
            "{e}"
        );
    }

    #[test]
    fn spec_opens_a_ptu_by_device_path() {
        let (emu, port) = crate::emulator::ptu_d46::start(Default::default()).unwrap();
        let path = emu.port_name().to_string();
        // Close the pair's slave so the spec opens the device node itself, as for a real port.
        drop(port);
        let mut s = open_stage(&format!("ptu-d46:{path}@9600")).unwrap();
        assert_eq!(s.port(), path);
        assert_eq!(s.axes(), Axes::PanTilt);
        assert_eq!(s.angles().unwrap(), crate::Angles::default());
    }
}
