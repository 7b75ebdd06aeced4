//! `afm reconstruct CAPTURE --out RESULT`: the paper's §4 on a capture folder, written as an
//! `afm-result/1` folder; checkpoints after every iteration so `--resume` continues after
//! an interruption.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use afm_core::capture::Capture;
use afm_core::io::{atomic_write, write_exr_rgb, RgbImage};
use afm_core::mesh::Mesh;
use afm_core::points::{PointLayout, SurfacePoints};
use afm_core::recon::{Checkpoint, Params, Progress, Solver, TraceSet, CHECKPOINT_FORMAT};
use afm_core::result::{write_result, ResultFile};
use anyhow::{bail, Context};
use clap::Args;
use indicatif::ProgressBar;

use super::{progress, Stages};

/// Arguments of `afm reconstruct`.
#[derive(Args, Debug, Clone)]
pub struct ReconstructArgs {
    /// The capture folder (or its capture.json).
    pub capture: PathBuf,
    /// Output result folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Surface points: `WxH` texels of the mesh's UV atlas, or `vertices`.
    #[arg(long, default_value = "128x128")]
    pub points: String,
    /// Maximum iterations after the initialisation.
    #[arg(long)]
    pub iterations: Option<usize>,
    /// Seed of every random choice (the result is deterministic for a seed).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Continue from the checkpoint in the output folder. Every parameter must match the
    /// checkpoint's except `--iterations`, so a finished run can be continued for more, and
    /// the final pass's `densify_*` keys, which apply to the pass that follows (on a
    /// finished checkpoint, that pass alone is redone).
    #[arg(long)]
    pub resume: bool,
    /// A JSON file of `Params` overrides (any subset of the keys in result.json "params").
    #[arg(long)]
    pub params: Option<PathBuf>,
    /// The lighting, where it is known (an HDR light probe shot with the capture, in the
    /// environment-map convention of the formats spec; a path or a procedural name): it is
    /// held fixed and only the materials are recovered, in its units. Sets the
    /// `lighting_given` key, and unless the `--params` file sets them `analytic_lobes` 0.3
    /// and `specular_min_gain_global` to `specular_min_gain_own_lighting`'s 0.27 (the
    /// object-wide selection then compares both models under the same true lighting).
    #[arg(long)]
    pub lighting: Option<String>,
    /// Cube-map size the given `--lighting` is resampled to.
    #[arg(long, default_value_t = 64)]
    pub lighting_n: usize,
    /// Factor the given `--lighting` is multiplied by, to bring a probe shot at another
    /// exposure into the capture's units (a probe shot two stops darker than the frames
    /// needs 4). The albedos come out in the scaled probe's units.
    #[arg(long, default_value_t = 1.0)]
    pub lighting_scale: f32,
}

/// indicatif behind the core's `Progress` trait.
pub struct Bars {
    bar: Mutex<Option<ProgressBar>>,
}

impl Bars {
    /// No bar yet; each stage makes its own.
    pub fn new() -> Bars {
        Bars {
            bar: Mutex::new(None),
        }
    }
}

impl Default for Bars {
    fn default() -> Self {
        Self::new()
    }
}

impl Progress for Bars {
    fn stage(&self, name: &str, total: u64) {
        let mut b = self.bar.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(old) = b.take() {
            old.finish_and_clear();
        }
        *b = Some(progress(total as usize, name));
    }
    fn advance(&self, n: u64) {
        if let Some(b) = self.bar.lock().unwrap_or_else(|e| e.into_inner()).as_ref() {
            b.inc(n);
        }
    }
    fn message(&self, msg: &str) {
        let b = self.bar.lock().unwrap_or_else(|e| e.into_inner());
        match b.as_ref() {
            Some(bar) if !bar.is_hidden() => bar.println(msg),
            _ => eprintln!("{msg}"),
        }
    }
}

/// Parses `--points`.
pub fn parse_points(s: &str) -> anyhow::Result<Option<(u32, u32)>> {
    if s == "vertices" {
        return Ok(None);
    }
    let (w, h) = s
        .split_once('x')
        .with_context(|| format!("--points {s:?}: expected WxH (e.g. 128x128) or 'vertices'"))?;
    let w: u32 = w
        .parse()
        .with_context(|| format!("--points {s:?}: bad width"))?;
    let h: u32 = h
        .parse()
        .with_context(|| format!("--points {s:?}: bad height"))?;
    if w == 0 || h == 0 || w > 4096 || h > 4096 {
        bail!("--points {s:?}: sizes must be 1..4096");
    }
    Ok(Some((w, h)))
}

fn checkpoint_path(out: &Path) -> PathBuf {
    out.join("checkpoint.json")
}

/// Loads a capture, its mesh and the traces of the `--points` point set, sampled at the
/// views with `n . v >= min_cos_view` (`Params::min_cos_view`).
pub fn load_traces(
    capture: &Path,
    points: &str,
    min_cos_view: f32,
) -> anyhow::Result<(Capture, TraceSet)> {
    let (capture, _, traces) = load_capture_traces(capture, points, min_cos_view)?;
    Ok((capture, traces))
}

/// [`load_traces`] with the capture's mesh.
pub fn load_capture_traces(
    capture: &Path,
    points: &str,
    min_cos_view: f32,
) -> anyhow::Result<(Capture, Mesh, TraceSet)> {
    let capture = Capture::load(capture)?;
    let mesh = Mesh::load(&capture.mesh_path()).with_context(|| {
        format!(
            "loading the mesh named by {}",
            capture.dir.join("capture.json").display()
        )
    })?;
    let set = match parse_points(points)? {
        Some((w, h)) => SurfacePoints::uv_atlas(&mesh, w, h)?,
        None => SurfacePoints::vertices(&mesh),
    };
    if set.is_empty() {
        bail!(
            "the mesh {} gives no surface points at --points {}",
            capture.mesh_path().display(),
            points
        );
    }
    let bar = progress(capture.frames.len(), "traces");
    let traces = TraceSet::from_capture(&capture, &mesh, set, min_cos_view, |_| bar.inc(1))?;
    bar.finish_and_clear();
    Ok((capture, mesh, traces))
}

/// `analytic_lobes` where the lighting is given: with `--lighting`, the issue's
/// 128x128-point patchwork relights at 10.6% with it against 15.0% without (docs/measurements.md).
pub const GIVEN_LIGHTING_ANALYTIC_LOBES: f32 = 0.3;

/// Runs the command.
pub fn run(a: ReconstructArgs) -> anyhow::Result<()> {
    let mut stages = Stages::default();
    stages.start("preprocessing");
    if !(a.lighting_scale.is_finite() && a.lighting_scale > 0.0) {
        bail!(
            "--lighting-scale {}: the factor must be finite and positive",
            a.lighting_scale
        );
    }
    if a.lighting.is_none() && a.lighting_scale != 1.0 {
        bail!("--lighting-scale scales the lighting given with --lighting, and none was given");
    }
    let given = match &a.lighting {
        Some(spec) => Some(
            super::load_env(spec, a.lighting_n, a.lighting_scale)
                .with_context(|| format!("--lighting {spec}"))?
                .1,
        ),
        None => None,
    };
    if let (Some(env), Some(spec)) = (&given, &a.lighting) {
        let bad = env
            .data
            .iter()
            .position(|v| !(v.is_finite() && v.min_element() >= 0.0));
        if let Some(k) = bad {
            bail!("--lighting {spec}: texel {k} of its {}-texel cube map is {} (radiance must be finite and non-negative)", env.n, env.data[k]);
        }
        if env.data.iter().all(|v| v.max_element() <= 0.0) {
            bail!("--lighting {spec}: the lighting is black everywhere");
        }
    }
    let mut params = load_params(
        a.params.as_deref(),
        Params {
            seed: a.seed,
            lighting_given: given.is_some(),
            analytic_lobes: match given {
                Some(_) => GIVEN_LIGHTING_ANALYTIC_LOBES,
                None => Params::default().analytic_lobes,
            },
            specular_min_gain_global: match given {
                Some(_) => Params::default().specular_min_gain_own_lighting,
                None => Params::default().specular_min_gain_global,
            },
            ..Params::default()
        },
    )?;
    if params.lighting_given != given.is_some() {
        bail!(
            "the `lighting_given` key says {} but --lighting is {}: give the lighting with --lighting",
            params.lighting_given,
            if given.is_some() { "given" } else { "missing" }
        );
    }
    if let Some(n) = a.iterations {
        params.iterations = n;
    }
    let (capture, mesh, traces) = load_capture_traces(&a.capture, &a.points, params.min_cos_view)?;
    let observations = traces.valid.iter().filter(|v| **v).count();
    eprintln!(
        "{} points x {} frames, {observations} observations ({:.0} MiB of traces)",
        traces.n_points(),
        traces.n_frames(),
        (traces.radiance.len() * 13) as f64 / (1 << 20) as f64
    );
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let bars = Bars::new();
    // Coarse to fine over the points: the alternation runs on an even subset of them.
    let subset = afm_core::recon::densify::solve_subset(&traces.points, params.solve_points);
    let solve_traces = (subset.len() < traces.n_points()).then(|| {
        eprintln!(
            "the alternation runs on {} of the {} points (solve_points); the rest are fitted once under its final lighting",
            subset.len(),
            traces.n_points()
        );
        traces.subset(&subset)
    });
    let solver = Solver::new(
        solve_traces.as_ref().unwrap_or(&traces),
        params.clone(),
        &bars,
    );
    let sig = afm_core::recon::input_signature(solver.traces);
    let cpath = checkpoint_path(&a.out);
    let preprocessing_s = stages.elapsed_current();
    stages.start("initialisation");
    let mut ck: Checkpoint = if a.resume && cpath.exists() {
        let text = std::fs::read_to_string(&cpath)
            .with_context(|| format!("reading {}", cpath.display()))?;
        let mut ck: Checkpoint = serde_json::from_str(&text)
            .with_context(|| format!("{}: not a checkpoint", cpath.display()))?;
        if ck.format != CHECKPOINT_FORMAT {
            bail!(
                "{}: format {:?}, expected {CHECKPOINT_FORMAT:?}",
                cpath.display(),
                ck.format
            );
        }
        // `--iterations` may differ: a resumed run can go on past the old limit (or stop
        // at a lower one); so may the final pass's parameters. Every other one must match.
        if let (Some(env), Some(spec)) = (&given, &a.lighting) {
            let same = ck.lighting_n == env.n
                && ck.lighting.iter().zip(&env.data).all(|(c, e)| {
                    (glam::Vec3::from_array(*c) - *e).abs().max_element()
                        <= 1e-6 * e.max_element().max(1.0)
                });
            if !same {
                bail!(
                    "{}: the checkpoint was made with another lighting than --lighting {spec} at --lighting-n {} and --lighting-scale {}; remove it or run without --resume",
                    cpath.display(),
                    a.lighting_n,
                    a.lighting_scale
                );
            }
        }
        if ck.input_signature != sig || !ck.resumable_with(&params) {
            bail!(
                "{}: the checkpoint was made from another capture, point set or parameters; remove it or run without --resume",
                cpath.display()
            );
        }
        // The keys a resumed run may change are checked as a fresh run checks them.
        afm_core::recon::check_solvable(&traces, &params)?;
        eprintln!(
            "resuming after iteration {}{}",
            ck.iteration,
            if ck.converged { " (converged)" } else { "" }
        );
        ck.params = params.clone();
        ck
    } else {
        let mut ck = match &given {
            Some(env) => solver.initialise_under(env)?,
            None => solver.initialise()?,
        };
        ck.seconds.preprocessing = preprocessing_s;
        save_checkpoint(&cpath, &ck)?;
        ck
    };
    stages.start("iterations");
    while ck.iteration < params.iterations && !ck.converged {
        solver.iterate(&mut ck)?;
        save_checkpoint(&cpath, &ck)?;
    }
    // The last iteration's edges, from the checkpoint whether or not this run made it.
    let edges = ck
        .edges_map()
        .unwrap_or_else(|| afm_core::cubemap::CubeMap::new(8));
    // The final pass and the footprint solve run over every point: the alternation's
    // solver where it had them all, else one over the whole trace set. `cap` is the
    // observations per point the final albedo fit used.
    let dense;
    let (full, rec, cap) = match &solve_traces {
        Some(_) => {
            stages.start("densifying");
            dense = Solver::new(&traces, params.clone(), &bars);
            let rec = dense.densify(&ck, &subset, edges);
            (&dense, rec, params.densify_observations)
        }
        None => (&solver, solver.finish(ck, edges), 0),
    };
    // A diffuse-only object's albedos over the pixel footprints of their observations.
    if full.footprint_applies(&rec.checkpoint) {
        stages.start("pixel footprints");
    }
    let (rec, footprint) = full.footprint_albedos(&mesh, rec, cap);
    stages.start("writing");
    let layout = traces.points.layout;
    let mut file = ResultFile::new(
        relative_capture(&a.out, &capture.dir),
        layout,
        afm_core::brdf::FRESNEL_IOR,
    );
    file.params = serde_json::to_value(&params)?;
    let (w, h, eq) = rec.lighting.to_equirect(512);
    write_exr_rgb(&a.out.join(&file.lighting), &rgb(w, h, &eq))?;
    let (cw, ch, cross) = rec.lighting.to_horizontal_cross();
    write_exr_rgb(&a.out.join(&file.lighting_cube), &rgb(cw, ch, &cross))?;
    let (ew, eh, e) = rec.edges.to_equirect(512);
    write_exr_rgb(&a.out.join(&file.edges), &rgb(ew, eh, &e))?;
    let secs = &rec.checkpoint.seconds;
    file.stats = serde_json::json!({
        "iterations": rec.checkpoint.history,
        "seconds": secs,
        "converged": rec.checkpoint.converged,
        "backend": "cpu",
        "points": traces.n_points(),
        "frames": traces.n_frames(),
        "observations": observations,
        "footprint": footprint,
        // Up to here: writing the maps below is not counted.
        "peak_rss_bytes": super::peak_rss_bytes(),
    });
    write_result(&a.out, &file, &rec.maps)?;
    let valid = rec.maps.valid.iter().filter(|v| **v).count();
    let summary = stages.summary();
    eprintln!(
        "reconstructed {} points ({valid} valid) from {} frames in {} iterations{}; wrote {}",
        traces.n_points(),
        traces.n_frames(),
        rec.checkpoint.iteration,
        if rec.checkpoint.converged {
            " (converged)"
        } else {
            ""
        },
        a.out.display()
    );
    eprintln!(
        "paper's breakdown: preprocessing {:.1} s, initialisation {:.1} s, NDF {:.1} s, albedo {:.1} s, lighting {:.1} s",
        secs.preprocessing, secs.initialisation, secs.ndf, secs.albedo, secs.lighting
    );
    eprintln!("stages: {summary}");
    if let Some(m) = super::peak_rss_summary() {
        eprintln!("{m}");
    }
    if let PointLayout::Uv { .. } = layout {
        if valid == 0 {
            eprintln!("warning: no point crossed a dominant edge of the lighting; all points are marked invalid");
        }
    }
    Ok(())
}

fn rgb(w: usize, h: usize, px: &[glam::Vec3]) -> RgbImage {
    RgbImage {
        width: w as u32,
        height: h as u32,
        data: px.iter().map(|v| v.to_array()).collect(),
    }
}

fn save_checkpoint(path: &Path, ck: &Checkpoint) -> anyhow::Result<()> {
    let text = serde_json::to_vec(ck)?;
    atomic_write(path, &text)?;
    Ok(())
}

/// The capture's path relative to the result folder when both are relative to the same
/// place, else absolute.
fn relative_capture(out: &Path, capture_dir: &Path) -> String {
    let cap = capture_dir.join("capture.json");
    let abs = |p: &Path| std::fs::canonicalize(p).unwrap_or_else(|_| p.to_path_buf());
    let (o, c) = (abs(out), abs(&cap));
    let oc: Vec<_> = o.components().collect();
    let cc: Vec<_> = c.components().collect();
    let common = oc.iter().zip(&cc).take_while(|(a, b)| a == b).count();
    let mut rel = PathBuf::new();
    for _ in common..oc.len() {
        rel.push("..");
    }
    for part in &cc[common..] {
        rel.push(part);
    }
    rel.to_string_lossy().into_owned()
}

/// `base` with the overrides of a JSON file of `Params` keys applied.
pub fn load_params(file: Option<&Path>, base: Params) -> anyhow::Result<Params> {
    let Some(p) = file else {
        return Ok(base);
    };
    let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
    let mut value = serde_json::to_value(&base)?;
    let over: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{}: not JSON", p.display()))?;
    merge(&mut value, over);
    serde_json::from_value(value).with_context(|| format!("{}: bad parameter values", p.display()))
}

fn merge(base: &mut serde_json::Value, over: serde_json::Value) {
    match (base, over) {
        (serde_json::Value::Object(b), serde_json::Value::Object(o)) => {
            for (k, v) in o {
                match b.get_mut(&k) {
                    Some(slot) => merge(slot, v),
                    None => {
                        b.insert(k, v);
                    }
                }
            }
        }
        (slot, v) => *slot = v,
    }
}
