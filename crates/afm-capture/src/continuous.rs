//! Continuous capture: the stage sweeps through the plan while the user films a video, and
//! afm logs the angles the stage *reports* with timestamps, to be merged with the video's
//! frame times afterwards (`afm import-video --stage-log`).
//!
//! The plan's turning points ([`crate::plan::Plan::waypoints`]) are visited in order at a
//! set speed; during each move the stage is polled every `sample_interval` and each answer
//! is logged with the *midpoint* of its query on a monotonic clock (seconds from the start
//! of the run; the wall-clock start is in the log's header so that the video's recording
//! time can be matched to it). Between samples the motion is assumed linear, which is what
//! the import interpolates; at a sweep's end the stage is waited on and sampled at rest. A
//! stage that stops making progress before reaching a waypoint is an error
//! ([`Error::Stalled`]).
//!
//! Log (the format [`crate::video::StageLog`] reads): CSV `time_s,pan_deg,tilt_deg`, one
//! sample per line, `#` header comments. Every line is written whole and flushed as it is
//! taken, and synced to disk at least once a second, so an interrupted run (a cable pulled,
//! a crash) leaves every sample taken before the fault; a line torn by a crash mid-write has
//! no line end and is ignored by the reader.
//!
//! On a PTU the pan and tilt positions are two queries (`PP`, `TP`) a few milliseconds
//! apart; the sample's time is the midpoint of both.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use crate::clock::Clock;
use crate::stage::{Angles, RotationStage};
use crate::{Error, Result};

/// One logged sample.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AngleSample {
    /// Seconds since the start of the run, monotonic.
    pub time_s: f64,
    /// Angles the stage reported.
    pub angles: Angles,
}

/// An append-only stage log (see the module docs).
pub struct StageLogWriter {
    path: PathBuf,
    file: std::fs::File,
    last_sync_s: f64,
    samples: usize,
}

/// The UTC date and time of `unix_s` as ISO 8601 (`2026-05-20T14:03:07.250Z`).
pub fn iso8601_utc(unix_s: f64) -> String {
    let ms_total = (unix_s * 1000.0).round() as i64;
    let (secs, ms) = (ms_total.div_euclid(1000), ms_total.rem_euclid(1000));
    let (days, sod) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Civil date from days since 1970-01-01 (H. Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}.{ms:03}Z",
        sod / 3600,
        sod / 60 % 60,
        sod % 60
    )
}

impl StageLogWriter {
    /// Creates `path` (refusing to overwrite one) and writes the header: what drove the
    /// stage, the wall-clock start (`unix_start_s`, seconds since the Unix epoch) and the
    /// column names.
    pub fn create(path: &Path, description: &str, unix_start_s: f64) -> Result<Self> {
        let file_err = |source| Error::File {
            path: path.to_path_buf(),
            source,
        };
        let mut file = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(path)
            .map_err(file_err)?;
        let header = format!(
            "# afm continuous stage log: {}\n# wall_clock_start_unix_s={unix_start_s:.3} ({})\n# time_s: monotonic seconds since that start; angles as reported by the stage\ntime_s,pan_deg,tilt_deg\n",
            description.replace('\n', " "),
            iso8601_utc(unix_start_s)
        );
        file.write_all(header.as_bytes()).map_err(file_err)?;
        file.sync_data().map_err(file_err)?;
        Ok(StageLogWriter {
            path: path.to_path_buf(),
            file,
            last_sync_s: 0.0,
            samples: 0,
        })
    }

    /// The log's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Samples written.
    pub fn samples(&self) -> usize {
        self.samples
    }

    /// Appends one sample as a whole line (one write), syncing when a second has passed.
    pub fn append(&mut self, s: &AngleSample) -> Result<()> {
        let file_err = |source| Error::File {
            path: self.path.clone(),
            source,
        };
        let line = format!(
            "{:.6},{:.6},{:.6}\n",
            s.time_s, s.angles.pan_deg, s.angles.tilt_deg
        );
        self.file.write_all(line.as_bytes()).map_err(file_err)?;
        self.samples += 1;
        if s.time_s - self.last_sync_s >= 1.0 {
            self.file.sync_data().map_err(file_err)?;
            self.last_sync_s = s.time_s;
        }
        Ok(())
    }

    /// Syncs what was written.
    pub fn sync(&mut self) -> Result<()> {
        self.file.sync_data().map_err(|source| Error::File {
            path: self.path.clone(),
            source,
        })
    }
}

/// Options of [`run_continuous`].
#[derive(Clone, Debug)]
pub struct ContinuousOptions {
    /// Sweep speed, degrees per second on every axis; `None` keeps the stage's speed.
    pub speed_deg_per_s: Option<f64>,
    /// Time between angle queries.
    pub sample_interval: Duration,
    /// Longest wait for the stage to settle at a waypoint once it reports it there.
    pub move_timeout: Duration,
    /// A stage that moves less than `tolerance_deg` for this long before reaching its
    /// waypoint has stalled.
    pub stall_timeout: Duration,
    /// Angles within this of a waypoint count as reached; `None` uses 1.5 steps of the
    /// stage's resolution.
    pub tolerance_deg: Option<f64>,
}

impl Default for ContinuousOptions {
    fn default() -> Self {
        ContinuousOptions {
            speed_deg_per_s: None,
            sample_interval: Duration::from_millis(50),
            move_timeout: Duration::from_secs(30),
            stall_timeout: Duration::from_secs(5),
            tolerance_deg: None,
        }
    }
}

/// One move of a run: from where the stage was to a waypoint, starting at `start_s`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Segment {
    pub start_s: f64,
    pub from: Angles,
    pub to: Angles,
}

/// What [`run_continuous`] did.
#[derive(Clone, Debug, PartialEq)]
pub struct ContinuousSummary {
    /// Samples logged.
    pub samples: usize,
    /// Seconds from the first to the last sample.
    pub duration_s: f64,
    /// The moves, in order.
    pub segments: Vec<Segment>,
    /// Smallest and largest pan and tilt reported, degrees.
    pub pan_range_deg: (f64, f64),
    pub tilt_range_deg: (f64, f64),
}

/// Runs the stage through `waypoints` (see the module docs), logging every sample to
/// `log` and passing it to `progress(waypoint_index, sample)`. Times are `clock.now_s()`
/// minus its value at the start. On any error the samples taken so far are in the log.
pub fn run_continuous(
    stage: &mut dyn RotationStage,
    waypoints: &[Angles],
    opts: &ContinuousOptions,
    clock: &dyn Clock,
    log: &mut StageLogWriter,
    mut progress: impl FnMut(usize, &AngleSample),
) -> Result<ContinuousSummary> {
    if waypoints.is_empty() {
        return Err(Error::Invalid(
            "a continuous capture needs at least one waypoint".into(),
        ));
    }
    let limits = stage.limits();
    for (i, a) in waypoints.iter().enumerate() {
        limits
            .check(stage.port(), a)
            .map_err(|e| Error::Invalid(format!("waypoint {i}: {e}")))?;
    }
    let tolerance = opts.tolerance_deg.unwrap_or_else(|| {
        let r = stage.resolution();
        1.5 * r.pan_deg.max(r.tilt_deg.unwrap_or(0.0))
    });
    let t0 = clock.now_s();
    let mut summary = ContinuousSummary {
        samples: 0,
        duration_s: 0.0,
        segments: Vec::new(),
        pan_range_deg: (f64::INFINITY, f64::NEG_INFINITY),
        tilt_range_deg: (f64::INFINITY, f64::NEG_INFINITY),
    };
    let result = (|| -> Result<()> {
        let mut last_logged: Option<f64> = None;
        let mut sample = |stage: &mut dyn RotationStage,
                          wp: usize,
                          summary: &mut ContinuousSummary|
         -> Result<AngleSample> {
            let before = clock.now_s();
            let angles = stage.angles()?;
            let after = clock.now_s();
            let s = AngleSample {
                time_s: 0.5 * (before + after) - t0,
                angles,
            };
            // A log's times strictly increase (the reader refuses anything else); a query
            // answered within the clock's resolution of the last one adds nothing.
            if last_logged.is_some_and(|t| s.time_s <= t) {
                return Ok(s);
            }
            last_logged = Some(s.time_s);
            log.append(&s)?;
            summary.samples += 1;
            summary.pan_range_deg.0 = summary.pan_range_deg.0.min(angles.pan_deg);
            summary.pan_range_deg.1 = summary.pan_range_deg.1.max(angles.pan_deg);
            summary.tilt_range_deg.0 = summary.tilt_range_deg.0.min(angles.tilt_deg);
            summary.tilt_range_deg.1 = summary.tilt_range_deg.1.max(angles.tilt_deg);
            progress(wp, &s);
            Ok(s)
        };
        // Where it starts: the first waypoint, reached at the stage's own speed and
        // logged (the video may already be running).
        let mut here = sample(stage, 0, &mut summary)?.angles;
        for (wi, &target) in waypoints.iter().enumerate() {
            summary.segments.push(Segment {
                start_s: clock.now_s() - t0,
                from: here,
                to: target,
            });
            stage.move_to(target)?;
            let mut last_progress = (clock.now_s(), here);
            loop {
                clock.sleep(opts.sample_interval);
                let s = sample(stage, wi, &mut summary)?;
                if s.angles.max_abs_diff(&target) <= tolerance {
                    break;
                }
                if s.angles.max_abs_diff(&last_progress.1) > tolerance {
                    last_progress = (clock.now_s(), s.angles);
                } else if clock.now_s() - last_progress.0 > opts.stall_timeout.as_secs_f64() {
                    return Err(Error::Stalled {
                        port: stage.port().to_string(),
                        target: target.to_string(),
                        reported: s.angles.to_string(),
                        seconds: opts.stall_timeout.as_secs_f64(),
                    });
                }
            }
            stage.wait_idle(opts.move_timeout)?;
            here = sample(stage, wi, &mut summary)?.angles;
            // The slew to the start runs at the stage's own speed, the sweeps at the set one.
            if wi == 0 {
                if let Some(v) = opts.speed_deg_per_s {
                    stage.set_speed(v)?;
                }
            }
        }
        Ok(())
    })();
    // Whatever happened, what was written reaches the disk.
    let synced = log.sync();
    result?;
    synced?;
    summary.duration_s = clock.now_s() - t0;
    Ok(summary)
}

/// Seconds since the Unix epoch now (the wall-clock start written in a log's header).
pub fn unix_now_s() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::clock::VirtualClock;
    use crate::linalg::rotation_angle_deg;
    use crate::sim::{SimConfig, SimStage};
    use crate::video::StageLog;
    use std::sync::Arc;

    #[test]
    fn iso_dates() {
        assert_eq!(iso8601_utc(0.0), "1970-01-01T00:00:00.000Z");
        assert_eq!(iso8601_utc(951_782_400.5), "2000-02-29T00:00:00.500Z");
        assert_eq!(iso8601_utc(1_779_285_787.25), "2026-05-20T14:03:07.250Z");
    }

    /// Where the simulated stage is at `t` according to the segments (each axis at `v`
    /// deg/s from the segment's start towards its end).
    pub(crate) fn truth_at(segments: &[Segment], v: f64, t: f64) -> Angles {
        let k = segments.partition_point(|s| s.start_s <= t).max(1) - 1;
        let s = segments[k];
        let travel = v * (t - s.start_s).max(0.0);
        let axis = |a: f64, b: f64| {
            let d = b - a;
            if travel >= d.abs() {
                b
            } else {
                a + d.signum() * travel
            }
        };
        Angles::new(
            axis(s.from.pan_deg, s.to.pan_deg),
            axis(s.from.tilt_deg, s.to.tilt_deg),
        )
    }

    #[test]
    fn a_simulated_sweep_logs_monotonic_times_and_angles_that_follow_the_move() {
        let clock = VirtualClock::new();
        let mut stage =
            SimStage::with_clock(SimConfig::pan_tilt(), Arc::new(clock.clone())).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("stage_log.csv");
        let mut log = StageLogWriter::create(&path, "sim test", 1_779_285_787.0).unwrap();
        let waypoints = [
            Angles::new(-30.0, -10.0),
            Angles::new(30.0, -10.0),
            Angles::new(30.0, 10.0),
            Angles::new(-30.0, 10.0),
        ];
        let opts = ContinuousOptions {
            speed_deg_per_s: Some(20.0),
            sample_interval: Duration::from_millis(40),
            ..Default::default()
        };
        let mut seen = Vec::new();
        let sum = run_continuous(&mut stage, &waypoints, &opts, &clock, &mut log, |w, s| {
            seen.push((w, *s))
        })
        .unwrap();
        assert_eq!(sum.samples, log.samples());
        assert_eq!(sum.segments.len(), 4);
        // From 0,0 at 50 deg/s (the stage's own speed) to the first waypoint, then
        // 60 + 20 + 60 deg at 20 deg/s: 7 s, plus the polling granularity.
        assert!((7.6..7.9).contains(&sum.duration_s), "{}", sum.duration_s);
        let back = StageLog::load(&path, 0.0).unwrap();
        assert_eq!(back.samples.len(), sum.samples);
        let step = 185.1428 / 3600.0;
        for w in back.samples.windows(2) {
            assert!(w[1].0 > w[0].0, "times increase: {:?}", w);
        }
        // Every logged angle is where the stage was at that time (within a step: the sim
        // rounds targets to whole steps), during the moves at 20 deg/s.
        for (t, a) in back
            .samples
            .iter()
            .filter(|(t, _)| *t > sum.segments[1].start_s)
        {
            let want = truth_at(&sum.segments, 20.0, *t);
            assert!(a.max_abs_diff(&want) < step, "at {t} s: {a} vs {want}");
        }
        // The header names the start.
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.contains("wall_clock_start_unix_s=1779285787.000 (2026-05-20T14:03:07.000Z)"));
        assert_eq!(seen.last().unwrap().0, 3);
        assert!(seen.last().unwrap().1.angles.max_abs_diff(&waypoints[3]) < step);
        // A log is never overwritten.
        assert!(StageLogWriter::create(&path, "again", 0.0).is_err());

        // Merged with the frame times of a 30 fps video that started 0.8 s after the log:
        // a frame at video time t is at log time t + 0.8, so the log is loaded with offset
        // -0.8 (added to its times).
        let mount = crate::mount::Mount {
            stage_to_world: glam::DMat4::from_rotation_translation(
                glam::DQuat::from_rotation_z(0.05) * glam::DQuat::from_rotation_x(-0.2),
                glam::DVec3::new(0.0, 0.1, 3.0),
            ),
            object_to_platform: glam::DMat4::from_rotation_translation(
                glam::DQuat::from_rotation_y(1.0),
                glam::DVec3::new(0.02, 0.05, 0.0),
            ),
        };
        let log = StageLog::load(&path, -0.8).unwrap();
        let frames: Vec<(usize, f64)> = (0..200).map(|k| (k, k as f64 / 30.0)).collect();
        let poses = crate::video::poses_from_log(&frames, &log, 0.05, &mount).unwrap();
        let interval = opts.sample_interval.as_secs_f64();
        let mut checked = 0;
        for ((k, t), (a, pose)) in frames.iter().zip(&poses) {
            let t_log = t + 0.8;
            if t_log < sum.segments[1].start_s {
                continue;
            }
            let want = truth_at(&sum.segments, 20.0, t_log);
            // Within a segment the motion is linear and so is the interpolation (exact up
            // to the step rounding); within one sample interval of a waypoint the samples
            // straddle the corner and the interpolation cuts it, by up to v * interval / 2.
            let near_corner = sum
                .segments
                .iter()
                .map(|s| s.start_s)
                .chain(std::iter::once(sum.duration_s))
                .any(|c| (t_log - c).abs() < 2.0 * interval);
            let tol = if near_corner { 20.0 * interval } else { step };
            assert!(a.max_abs_diff(&want) <= tol, "frame {k}: {a} vs {want}");
            let want_pose = mount.pose(&want).as_mat4();
            let err = rotation_angle_deg(
                glam::DMat3::from_mat4(pose.as_dmat4()),
                glam::DMat3::from_mat4(want_pose.as_dmat4()),
            );
            assert!(err <= 1.5 * tol, "frame {k}: pose off by {err} deg");
            checked += 1;
        }
        assert!(checked > 150, "{checked}");
        // A frame after the log ends has no pose.
        let late = [(999, sum.duration_s)];
        let e = crate::video::poses_from_log(&late, &log, 0.05, &mount).unwrap_err();
        assert!(e.to_string().contains("frame 999"), "{e}");
    }

    /// Checks a log of one sweep from `from` to `to` at `v` deg/s on a real-time stage:
    /// times increase, the angle moves monotonically, the moving samples lie on a line of
    /// slope about `v` (serial round trips jitter the times by milliseconds), and it ends at
    /// the target.
    fn check_sweep(samples: &[(f64, Angles)], from: f64, to: f64, v: f64, step: f64) {
        for w in samples.windows(2) {
            assert!(w[1].0 > w[0].0, "times increase: {w:?}");
            let d = (w[1].1.pan_deg - w[0].1.pan_deg) * (to - from).signum();
            assert!(d >= -step, "monotonic: {w:?}");
        }
        let moving: Vec<&(f64, Angles)> = samples
            .iter()
            .filter(|(_, a)| (a.pan_deg - from).abs() > 1.0 && (a.pan_deg - to).abs() > 1.0)
            .collect();
        assert!(moving.len() >= 5, "{} samples while moving", moving.len());
        let (a, b) = (moving[0], moving[moving.len() - 1]);
        let slope = (b.1.pan_deg - a.1.pan_deg).abs() / (b.0 - a.0);
        assert!((slope - v).abs() < 0.2 * v, "slope {slope} deg/s, set {v}");
        let last = samples.last().unwrap().1;
        assert!((last.pan_deg - to).abs() <= step, "ends at {last}");
    }

    #[test]
    fn ptu_emulator_sweep_at_a_set_speed_is_logged_as_it_moves() {
        use crate::clock::MonotonicClock;
        use crate::emulator::ptu_d46;
        use crate::ptu::{PtuD46, PtuOptions};
        let (emu, port) = ptu_d46::start(Default::default()).unwrap();
        let mut ptu = PtuD46::from_port(
            Box::new(port),
            emu.port_name(),
            PtuOptions {
                reply_timeout: Duration::from_millis(300),
            },
        )
        .unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("log.csv");
        let mut log = StageLogWriter::create(&path, "ptu", unix_now_s()).unwrap();
        let opts = ContinuousOptions {
            speed_deg_per_s: Some(20.0),
            sample_interval: Duration::from_millis(15),
            ..Default::default()
        };
        let clock = MonotonicClock::new();
        let wps = [Angles::new(-5.0, 0.0), Angles::new(5.0, 0.0)];
        let sum = run_continuous(&mut ptu, &wps, &opts, &clock, &mut log, |_, _| {}).unwrap();
        let step = 185.1428 / 3600.0;
        // 20 deg/s is 389 positions per second on both axes.
        let got = emu.received();
        assert!(got.contains(&"PS389".to_string()) && got.contains(&"TS389".to_string()));
        let back = StageLog::load(&path, 0.0).unwrap();
        assert_eq!(back.samples.len(), sum.samples);
        let sweep: Vec<(f64, Angles)> = back
            .samples
            .iter()
            .copied()
            .filter(|(t, _)| *t >= sum.segments[1].start_s)
            .collect();
        check_sweep(&sweep, -5.0, 5.0, 20.0, step);
    }

    #[test]
    fn grbl_emulator_turntable_sweep_is_logged_as_it_moves() {
        use crate::clock::MonotonicClock;
        use crate::emulator::grbl;
        use crate::grbl::{Grbl, GrblOptions};
        let (emu, port) = grbl::start(Default::default()).unwrap();
        let mut g = Grbl::from_port(
            Box::new(port),
            emu.port_name(),
            GrblOptions {
                reply_timeout: Duration::from_millis(300),
                startup_timeout: Duration::from_millis(500),
                ..GrblOptions::default()
            },
        )
        .unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("log.csv");
        let mut log = StageLogWriter::create(&path, "grbl", unix_now_s()).unwrap();
        let opts = ContinuousOptions {
            speed_deg_per_s: Some(30.0),
            sample_interval: Duration::from_millis(15),
            ..Default::default()
        };
        let wps = [Angles::pan(0.0), Angles::pan(20.0)];
        let sum = run_continuous(
            &mut g,
            &wps,
            &opts,
            &MonotonicClock::new(),
            &mut log,
            |_, _| {},
        )
        .unwrap();
        assert!(emu
            .received()
            .iter()
            .any(|c| c == "G53 G1 X20.0000 F1800.000"));
        let back = StageLog::load(&path, 0.0).unwrap();
        let sweep: Vec<(f64, Angles)> = back
            .samples
            .iter()
            .copied()
            .filter(|(t, _)| *t >= sum.segments[1].start_s)
            .collect();
        check_sweep(&sweep, 0.0, 20.0, 30.0, 1.0 / 80.0);
    }

    /// The cable is pulled mid-sweep: the error names the port, and the log keeps every
    /// sample taken before, each a whole line.
    #[test]
    fn port_vanishing_mid_sweep_keeps_the_log_so_far() {
        use crate::clock::MonotonicClock;
        use crate::emulator::{ptu_d46, Fault};
        use crate::ptu::{PtuD46, PtuOptions};
        let (emu, port) = ptu_d46::start(Default::default()).unwrap();
        let mut ptu = PtuD46::from_port(
            Box::new(port),
            emu.port_name(),
            PtuOptions {
                reply_timeout: Duration::from_millis(300),
            },
        )
        .unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("log.csv");
        let mut log = StageLogWriter::create(&path, "ptu", unix_now_s()).unwrap();
        let opts = ContinuousOptions {
            speed_deg_per_s: Some(20.0),
            sample_interval: Duration::from_millis(15),
            ..Default::default()
        };
        let wps = [Angles::new(0.0, 0.0), Angles::new(10.0, 0.0)];
        let mut seen = 0;
        let e = run_continuous(
            &mut ptu,
            &wps,
            &opts,
            &MonotonicClock::new(),
            &mut log,
            |_, s| {
                seen += 1;
                // Mid-sweep, the next position query finds the port gone.
                if seen == 12 {
                    assert!(s.angles.pan_deg > 0.0 && s.angles.pan_deg < 10.0, "{s:?}");
                    emu.inject("PP", Fault::Vanish);
                }
            },
        )
        .unwrap_err();
        let msg = e.to_string();
        assert!(
            matches!(
                e,
                Error::Io { .. } | Error::Disconnected { .. } | Error::Timeout { .. }
            ),
            "{msg}"
        );
        assert!(msg.contains(emu.port_name()), "{msg}");
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.ends_with('\n'));
        let back = StageLog::load(&path, 0.0).unwrap();
        assert_eq!(back.samples.len(), 12);
        assert_eq!(log.samples(), 12);
    }
}
