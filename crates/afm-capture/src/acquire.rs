//! Step-and-shoot acquisition: move, wait, read back, trigger, record; resumable.
//!
//! The pose of each frame is the one the stage *reports* after it stopped, never the one
//! commanded, because steps are rounded and a stage can stall. Frames are handed to `record`
//! one by one as they are taken, so a crash loses at most the frame in flight; the frame log
//! helpers ([`append_record`], [`read_records`]) keep them in a JSON-lines file. Resuming
//! ([`ShootOptions::done`]) checks the recorded frames are exactly frames `0..k` of the same
//! plan and continues at `k`, so no frame is lost or taken twice.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};

use crate::stage::{Angles, RotationStage};
use crate::{Error, Result};

/// One frame taken.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FrameRecord {
    /// Index in the plan.
    pub index: usize,
    /// Angles the stage was sent to (used to match a resumed plan).
    pub commanded: Angles,
    /// Angles the stage reported after stopping: the pose of the frame.
    pub reported: Angles,
    /// The image the trigger produced.
    pub image: PathBuf,
    /// Wall-clock time of the trigger, seconds since the Unix epoch.
    pub time_s: f64,
}

/// Options of [`step_and_shoot`].
#[derive(Clone, Debug)]
pub struct ShootOptions {
    /// Longest wait for one move to finish.
    pub move_timeout: Duration,
    /// Largest allowed difference between commanded and reported angles; `None` uses 1.5
    /// steps of the stage's resolution (rounding to a step, plus slack).
    pub tolerance_deg: Option<f64>,
    /// Frames recorded by an interrupted run of the same plan, to resume after.
    pub done: Vec<FrameRecord>,
}

impl Default for ShootOptions {
    fn default() -> Self {
        ShootOptions {
            move_timeout: Duration::from_secs(30),
            tolerance_deg: None,
            done: Vec::new(),
        }
    }
}

/// What a run did.
#[derive(Clone, Debug, PartialEq)]
pub struct Summary {
    /// Frames taken by this run.
    pub shot: usize,
    /// Frames taken by earlier runs and skipped.
    pub resumed: usize,
    /// Frames in the plan.
    pub total: usize,
    /// Wall time of this run.
    pub elapsed: Duration,
}

/// Where to resume `plan` given the frames `done`: their count, after checking they are
/// frames `0..k` in order with the plan's commanded angles.
pub fn resume_point(plan: &[Angles], done: &[FrameRecord]) -> Result<usize> {
    if done.len() > plan.len() {
        return Err(Error::Resume(format!(
            "{} frames recorded but the plan has {}",
            done.len(),
            plan.len()
        )));
    }
    for (i, r) in done.iter().enumerate() {
        if r.index != i {
            return Err(Error::Resume(format!(
                "recorded frame {i} has index {} (frames must be 0..{} in order, each once)",
                r.index,
                done.len()
            )));
        }
        if r.commanded.max_abs_diff(&plan[i]) > 1e-9 {
            return Err(Error::Resume(format!(
                "frame {i} was recorded at {} but the plan says {}: not the same plan",
                r.commanded, plan[i]
            )));
        }
    }
    Ok(done.len())
}

/// Shoots `plan` on `stage`: for each frame not yet in `opts.done`, move, wait idle (at most
/// `opts.move_timeout`), read back the angles, check them against the command, call
/// `trigger(frame_index, &reported_angles)` for the image, and pass the [`FrameRecord`] to
/// `record`. Stops at the first error, after recording every frame completed before it.
pub fn step_and_shoot(
    stage: &mut dyn RotationStage,
    plan: &[Angles],
    opts: &ShootOptions,
    mut trigger: impl FnMut(usize, &Angles) -> Result<PathBuf>,
    mut record: impl FnMut(FrameRecord),
) -> Result<Summary> {
    let start = Instant::now();
    let first = resume_point(plan, &opts.done)?;
    let tolerance = opts.tolerance_deg.unwrap_or_else(|| {
        let r = stage.resolution();
        1.5 * r.pan_deg.max(r.tilt_deg.unwrap_or(0.0))
    });
    // Refuse the whole plan up front rather than stop half-way at an unreachable frame.
    let limits = stage.limits();
    for (i, a) in plan.iter().enumerate().skip(first) {
        limits
            .check(stage.port(), a)
            .map_err(|e| Error::Invalid(format!("plan frame {i}: {e}")))?;
    }
    for (i, &commanded) in plan.iter().enumerate().skip(first) {
        stage.move_to(commanded)?;
        stage.wait_idle(opts.move_timeout)?;
        let reported = stage.angles()?;
        if stage.last_angles() != Some(reported) || reported.max_abs_diff(&commanded) > tolerance {
            return Err(Error::NotReached {
                port: stage.port().to_string(),
                frame: i,
                commanded: commanded.to_string(),
                reported: reported.to_string(),
                tolerance_deg: tolerance,
            });
        }
        let image = trigger(i, &reported)?;
        let time_s = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0.0, |d| d.as_secs_f64());
        record(FrameRecord {
            index: i,
            commanded,
            reported,
            image,
            time_s,
        });
    }
    Ok(Summary {
        shot: plan.len() - first,
        resumed: first,
        total: plan.len(),
        elapsed: start.elapsed(),
    })
}

/// Appends `rec` as one JSON line to `path` and syncs it, so a crash right after still finds it.
pub fn append_record(path: &Path, rec: &FrameRecord) -> Result<()> {
    let file_err = |source| Error::File {
        path: path.to_path_buf(),
        source,
    };
    let mut line = serde_json::to_string(rec).map_err(|e| file_err(e.into()))?;
    line.push('\n');
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(file_err)?;
    f.write_all(line.as_bytes()).map_err(file_err)?;
    f.sync_data().map_err(file_err)
}

/// Reads a frame log written by [`append_record`]. A missing file is an empty log; a last line
/// without its newline is dropped (the run died writing it, so that frame is taken again).
pub fn read_records(path: &Path) -> Result<Vec<FrameRecord>> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(source) => {
            return Err(Error::File {
                path: path.to_path_buf(),
                source,
            })
        }
    };
    let complete = match text.rfind('\n') {
        Some(i) => &text[..i],
        None => "",
    };
    complete
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(n, l)| {
            serde_json::from_str(l).map_err(|e| Error::File {
                path: path.to_path_buf(),
                source: std::io::Error::new(
                    std::io::ErrorKind::InvalidData,
                    format!("line {}: {e}", n + 1),
                ),
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plan::{pan_tilt_sweeps, turntable};
    use crate::sim::{SimConfig, SimStage};

    fn image(i: usize) -> PathBuf {
        PathBuf::from(format!("frames/{i:05}.png"))
    }

    #[test]
    fn resume_after_trigger_error_takes_each_frame_exactly_once() {
        let plan = pan_tilt_sweeps(&[-20.0, 20.0], -45.0, 45.0, 5)
            .unwrap()
            .angles;
        let dir = tempfile::tempdir().unwrap();
        let log = dir.path().join("frames.jsonl");
        let mut stage = SimStage::new(SimConfig::pan_tilt()).unwrap();
        let mut shots = Vec::new();
        let e = step_and_shoot(
            &mut stage,
            &plan,
            &ShootOptions::default(),
            |i, _| {
                if i == 6 {
                    return Err(Error::trigger(i, "camera busy"));
                }
                shots.push(i);
                Ok(image(i))
            },
            |r| append_record(&log, &r).unwrap(),
        )
        .unwrap_err();
        assert!(e.to_string().contains("frame 6") && e.to_string().contains("camera busy"));
        // A crash while writing the next line leaves a torn line: it must be ignored.
        std::fs::OpenOptions::new()
            .append(true)
            .open(&log)
            .unwrap()
            .write_all(b"{\"index\":6,\"comm")
            .unwrap();

        let done = read_records(&log).unwrap();
        assert_eq!(done.len(), 6);
        let opts = ShootOptions {
            done,
            ..ShootOptions::default()
        };
        let mut stage = SimStage::new(SimConfig::pan_tilt()).unwrap();
        let mut all = opts.done.clone();
        let s = step_and_shoot(
            &mut stage,
            &plan,
            &opts,
            |i, _| {
                shots.push(i);
                Ok(image(i))
            },
            |r| all.push(r),
        )
        .unwrap();
        assert_eq!((s.shot, s.resumed, s.total), (4, 6, 10));
        assert_eq!(shots, (0..10).collect::<Vec<_>>());
        let idx: Vec<usize> = all.iter().map(|r| r.index).collect();
        assert_eq!(idx, (0..10).collect::<Vec<_>>());
        // Poses are the reported (step-rounded) angles, not the commanded ones.
        let step = 185.1428 / 3600.0;
        for r in &all {
            assert!(r.reported.max_abs_diff(&r.commanded) <= step / 2.0 + 1e-12);
            let steps = r.reported.pan_deg / step;
            assert!((steps - steps.round()).abs() < 1e-9, "{steps}");
        }
        assert_ne!(
            all[1].reported, all[1].commanded,
            "-22.5 deg is not a whole step"
        );
    }

    #[test]
    fn resume_refuses_records_that_do_not_fit_the_plan() {
        let plan = turntable(0.0, 90.0, 4).unwrap().angles;
        let rec = |index, pan| FrameRecord {
            index,
            commanded: Angles::pan(pan),
            reported: Angles::pan(pan),
            image: image(index),
            time_s: 0.0,
        };
        assert_eq!(
            resume_point(&plan, &[rec(0, 0.0), rec(1, 30.0)]).unwrap(),
            2
        );
        let e = resume_point(&plan, &[rec(0, 0.0), rec(0, 0.0)])
            .unwrap_err()
            .to_string();
        assert!(e.contains("each once"), "{e}");
        let e = resume_point(&plan, &[rec(0, 5.0)]).unwrap_err().to_string();
        assert!(e.contains("not the same plan"), "{e}");
        let five: Vec<_> = (0..5).map(|i| rec(i, 0.0)).collect();
        assert!(resume_point(&plan, &five).is_err());
    }

    #[test]
    fn unreachable_plan_is_refused_before_moving() {
        let mut stage = SimStage::new(SimConfig::pan_tilt()).unwrap();
        let plan = [Angles::new(0.0, 0.0), Angles::new(0.0, 80.0)];
        let e = step_and_shoot(
            &mut stage,
            &plan,
            &ShootOptions::default(),
            |_, _| Ok(image(0)),
            |_| {},
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("plan frame 1") && e.contains("tilt"), "{e}");
        assert_eq!(stage.clock(), Duration::ZERO);
    }

    /// The port vanishes mid-capture on a PTU; a fresh connection resumes where it stopped.
    #[test]
    fn ptu_capture_survives_port_vanishing_by_resume() {
        use crate::emulator::{ptu_d46, Fault};
        use crate::ptu::{PtuD46, PtuOptions};
        let plan = pan_tilt_sweeps(&[-10.0, 10.0], -6.0, 6.0, 3)
            .unwrap()
            .angles;
        let opts = PtuOptions {
            reply_timeout: Duration::from_millis(300),
        };
        let (emu, port) = ptu_d46::start(Default::default()).unwrap();
        let mut ptu = PtuD46::from_port(Box::new(port), emu.port_name(), opts.clone()).unwrap();
        let mut done = Vec::new();
        let e = step_and_shoot(
            &mut ptu,
            &plan,
            &ShootOptions::default(),
            |i, _| {
                // After frame 2 is shot, the cable is pulled during frame 3's `A`.
                if i == 2 {
                    emu.inject("A", Fault::Vanish);
                }
                Ok(image(i))
            },
            |r| done.push(r),
        )
        .unwrap_err();
        let s = e.to_string();
        assert!(
            matches!(e, Error::Io { .. } | Error::Disconnected { .. }),
            "{s}"
        );
        assert!(s.contains(emu.port_name()), "{s}");
        assert_eq!(done.len(), 3);
        assert_eq!(ptu.last_angles(), None);
        drop(ptu);
        drop(emu);

        let (emu2, port) = ptu_d46::start(Default::default()).unwrap();
        let mut ptu = PtuD46::from_port(Box::new(port), emu2.port_name(), opts).unwrap();
        let opts = ShootOptions {
            done: done.clone(),
            ..ShootOptions::default()
        };
        let s = step_and_shoot(
            &mut ptu,
            &plan,
            &opts,
            |i, _| Ok(image(i)),
            |r| done.push(r),
        )
        .unwrap();
        assert_eq!((s.shot, s.resumed), (3, 3));
        let idx: Vec<usize> = done.iter().map(|r| r.index).collect();
        assert_eq!(idx, (0..6).collect::<Vec<_>>());
        assert!(emu2.received().iter().filter(|c| *c == "A").count() == 3);
    }
}
