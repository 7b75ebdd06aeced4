//! The `afm` commands, one module each, and the helpers they share: the trace backend
//! choice, progress bars, stage timing and small argument parsers.

pub mod bench;
pub mod capture;
pub mod eval;
pub mod figures;
pub mod info;
pub mod reconstruct;
pub mod relight;
pub mod synth;
pub mod validate;

use std::time::{Duration, Instant};

use afm_core::integral::{Prefiltered, TraceBackend};
use anyhow::{bail, Context};
use glam::Vec3;
use indicatif::{ProgressBar, ProgressStyle};

/// The trace backend for `--backend auto|cpu|gpu` (see `afm_gpu::select_backend`: `auto`
/// picks by the adapter and by a timing of both; on a software rasteriser such as
/// lavapipe it keeps the CPU).
pub fn backend(choice: &str) -> anyhow::Result<Box<dyn TraceBackend>> {
    let c: afm_gpu::BackendChoice = choice
        .parse()
        .map_err(|e| anyhow::anyhow!("--backend: {e}"))?;
    if matches!(c, afm_gpu::BackendChoice::Cpu) {
        return Ok(Box::new(Prefiltered));
    }
    let (b, why) =
        afm_gpu::select_backend(c).map_err(|e| anyhow::anyhow!("--backend {choice}: {e}"))?;
    eprintln!("trace backend: {} ({why})", b.name());
    Ok(b)
}

/// A progress bar on stderr for `len` steps (hidden when stderr is not a terminal).
pub fn progress(len: usize, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len as u64);
    bar.set_style(
        ProgressStyle::with_template("{msg:>10} [{bar:40}] {pos}/{len} ({elapsed}, eta {eta})")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    bar.set_message(what.to_string());
    bar
}

/// Wall-clock seconds per named stage, for the summary every long command ends with.
#[derive(Default)]
pub struct Stages {
    done: Vec<(String, Duration)>,
    current: Option<(String, Instant)>,
}

impl Stages {
    /// Ends the running stage (if any) and starts `name`.
    pub fn start(&mut self, name: &str) {
        self.finish();
        self.current = Some((name.to_string(), Instant::now()));
    }

    /// Seconds since the running stage started (0 if none).
    pub fn elapsed_current(&self) -> f64 {
        self.current
            .as_ref()
            .map(|(_, t)| t.elapsed().as_secs_f64())
            .unwrap_or(0.0)
    }

    /// Ends the running stage.
    pub fn finish(&mut self) {
        if let Some((name, t0)) = self.current.take() {
            self.done.push((name, t0.elapsed()));
        }
    }

    /// `"stage 1.23 s, stage 0.45 s (total 1.68 s)"`.
    pub fn summary(&mut self) -> String {
        self.finish();
        let total: f64 = self.done.iter().map(|(_, d)| d.as_secs_f64()).sum();
        let parts: Vec<String> = self
            .done
            .iter()
            .map(|(n, d)| format!("{n} {:.2} s", d.as_secs_f64()))
            .collect();
        format!("{} (total {total:.2} s)", parts.join(", "))
    }

    /// Seconds per stage as a JSON object.
    pub fn seconds_json(&mut self) -> serde_json::Value {
        self.finish();
        let mut m = serde_json::Map::new();
        for (n, d) in &self.done {
            m.insert(n.clone(), serde_json::json!(d.as_secs_f64()));
        }
        serde_json::Value::Object(m)
    }
}

/// The process's peak resident set size so far (bytes): `VmHWM` in `/proc/self/status`.
/// `None` where the system has no such file (not Linux) or it cannot be read. It is
/// process-wide, so in `afm demo`, which runs every step in one process, a step's figure
/// includes the steps before it.
pub fn peak_rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let mut words = line.split_whitespace().skip(1);
    let value: u64 = words.next()?.parse().ok()?;
    (words.next() == Some("kB")).then_some(value * 1024)
}

/// `"peak memory 1.83 GB (resident)"`, or `None` where it is unknown.
pub fn peak_rss_summary() -> Option<String> {
    peak_rss_bytes().map(|b| format!("peak memory {:.2} GB (resident)", b as f64 / 1e9))
}

/// Parses `R,G,B` (or one value for all three channels).
pub fn parse_rgb(s: &str) -> Result<Vec3, String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    let nums: Vec<f32> = parts
        .iter()
        .map(|p| p.parse::<f32>())
        .collect::<Result<_, _>>()
        .map_err(|_| format!("{s:?} is not R,G,B (three numbers separated by commas)"))?;
    let v = match nums.as_slice() {
        [x] => Vec3::splat(*x),
        [r, g, b] => Vec3::new(*r, *g, *b),
        _ => return Err(format!("{s:?} is not R,G,B (three numbers)")),
    };
    if !v.is_finite() || v.min_element() < 0.0 {
        return Err(format!("{s:?}: values must be finite and >= 0"));
    }
    Ok(v)
}

/// Parses `WxH` (positive integers).
pub fn parse_size(s: &str) -> Result<(u32, u32), String> {
    let bad = || format!("{s:?} is not WIDTHxHEIGHT (e.g. 256x256)");
    let (w, h) = s.split_once(['x', 'X']).ok_or_else(bad)?;
    let w: u32 = w.trim().parse().map_err(|_| bad())?;
    let h: u32 = h.trim().parse().map_err(|_| bad())?;
    if w == 0 || h == 0 {
        return Err(bad());
    }
    Ok((w, h))
}

/// Checks that a cube-map size is a power of two of at least 2.
pub fn check_cube_size(n: usize) -> anyhow::Result<()> {
    if n < 2 || !n.is_power_of_two() {
        bail!("--env-n {n}: the cube map size must be a power of two of at least 2 (e.g. 128)");
    }
    Ok(())
}

/// Loads an environment by name or path as a cube map, with context naming the option.
pub fn load_env(
    spec: &str,
    n: usize,
    scale: f32,
) -> anyhow::Result<(afm_core::relight::EnvSpec, afm_core::cubemap::CubeMap)> {
    check_cube_size(n)?;
    let env = afm_core::relight::EnvSpec::parse(spec);
    let map = env
        .to_cubemap(n, scale)
        .with_context(|| format!("cannot load environment {spec:?}"))?;
    Ok((env, map))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parsers_accept_good_and_name_bad_input() {
        assert_eq!(parse_rgb("1,2,3").unwrap(), Vec3::new(1.0, 2.0, 3.0));
        assert_eq!(parse_rgb("0.5").unwrap(), Vec3::splat(0.5));
        assert!(parse_rgb("1,2").unwrap_err().contains("1,2"));
        assert!(parse_rgb("-1,0,0").is_err());
        assert_eq!(parse_size("24x16").unwrap(), (24, 16));
        assert!(parse_size("24").is_err());
        assert!(parse_size("0x4").is_err());
        let bad = backend("tpu")
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(bad.contains("tpu"), "{bad}");
        assert_eq!(backend("cpu").unwrap().name(), "cpu");
        // `auto` picks by the adapter (the CPU on lavapipe or without any adapter).
        assert!(backend("auto").is_ok());
    }
}
