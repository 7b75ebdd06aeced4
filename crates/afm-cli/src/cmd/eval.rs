//! `afm eval`: scores a result against a truth result (scale-invariant errors of relit
//! images under environments the capture did not use, of the albedos and of the NDFs;
//! see `afm_core::eval`).

use std::path::{Path, PathBuf};

use afm_core::envmap::Procedural;
use afm_core::eval::{
    albedo_error, albedo_error_weighted, image_error, ndf_error, novel_poses, Albedo, AlignedError,
};
use afm_core::integral::Lighting;
use afm_core::render::Shading;
use anyhow::{bail, Context};
use glam::Vec3;
use serde_json::{json, Value};

use super::relight::open_result;
use super::synth::{frame_camera, CameraKind};
use super::{backend, load_env, progress, Stages};

/// Arguments of `afm eval`.
#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    /// Result folder (or its result.json) to score.
    pub result: PathBuf,
    /// The truth result folder (a synthetic capture's `truth/`).
    #[arg(long)]
    pub truth: PathBuf,
    /// Environments to relight under (repeatable; files or procedural names). Default: those
    /// of studio, sky, room, step:4 that the capture did not use.
    #[arg(long = "env")]
    pub envs: Vec<String>,
    /// Multiplies every environment's radiance.
    #[arg(long, default_value_t = 1.0)]
    pub env_scale: f32,
    /// Number of novel views (random rotations away from the capture's poses).
    #[arg(long, default_value_t = 8)]
    pub views: usize,
    /// Seed of the novel views.
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Write the report as JSON here (atomically).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Mesh for both, instead of the ones of their captures.
    #[arg(long)]
    pub mesh: Option<PathBuf>,
    /// Cube-map texels per edge (a power of two).
    #[arg(long, default_value_t = 128)]
    pub env_n: usize,
    /// Write PNG figures here: per environment the first view as truth | recovered |
    /// error heat map, the recovered lighting, and the NDF plots per truth material.
    #[arg(long)]
    pub figures: Option<PathBuf>,
    /// Samples per pixel axis (odd).
    #[arg(long, default_value_t = 1)]
    pub spp: u32,
    /// How both are rendered: `points` shades each surface point and interpolates the
    /// radiance (fast; neighbours' highlights blend), `samples` shades every pixel sample
    /// with the interpolated maps (a continuous surface, as a renderer reading the maps as
    /// textures sees it; tens of times slower), `capture` the shading the truth's capture
    /// was rendered with (`points` when it does not say).
    #[arg(long, default_value = "capture", value_parser = ["capture", "points", "samples"])]
    pub shading: String,
    /// Also attribute the relit error: for every truth material (at most 8), for the
    /// points next to another material (on an atlas) and for the points of those
    /// materials together, and each of the NDF, both albedos, the diffuse albedo alone and
    /// the specular albedo alone, the relit error left when the result takes the truth's
    /// values of that part at those points (the truth's albedos brought into the result's
    /// units). The largest drop names what to fix first.
    #[arg(long)]
    pub attribute: bool,
    /// Trace backend: auto, cpu or gpu.
    #[arg(long, default_value = "auto")]
    pub backend: String,
}

/// The default relighting environments.
pub const DEFAULT_ENVS: [&str; 4] = ["studio", "sky", "room", "step:4"];

/// The procedural environment a capture's `truth.environment` names, if any.
fn capture_procedural(truth: Option<&Value>) -> Option<Procedural> {
    let name = truth?.get("environment")?.get("procedural")?.as_str()?;
    Procedural::parse(name)
}

fn aligned_json(e: &Option<AlignedError>) -> Value {
    match e {
        Some(e) => json!({ "error": e.error, "scale": e.scale, "count": e.count }),
        None => Value::Null,
    }
}

fn fmt_err(e: Option<f64>) -> String {
    e.map(|v| format!("{v:.5}")).unwrap_or_else(|| "n/a".into())
}

/// Runs `afm eval`.
pub fn run(a: EvalArgs) -> anyhow::Result<()> {
    let trace = backend(&a.backend)?;
    if a.spp == 0 || a.spp.is_multiple_of(2) {
        bail!("--spp {} must be odd", a.spp);
    }
    if a.views == 0 {
        bail!("--views must be at least 1");
    }
    let mut stages = Stages::default();
    stages.start("load");
    let truth = open_result(&a.truth).context("cannot read the truth")?;
    let result = open_result(&a.result).context("cannot read the result to score")?;
    let truth_model = truth.relightable(a.mesh.as_deref())?;
    // The result shares the truth's mesh unless its own capture says otherwise.
    let result_model = match (&a.mesh, &result.capture) {
        (Some(m), _) => result.relightable(Some(m.as_path()))?,
        (None, Some(_)) => result.relightable(None)?,
        (None, None) => {
            let mesh = truth_model.mesh.clone();
            afm_core::relight::Relightable::from_maps(mesh, &result.maps)
                .context("the result's maps do not fit the truth's mesh")?
        }
    };
    let capture = truth.capture.as_ref().or(result.capture.as_ref());
    let mut notes: Vec<String> = Vec::new();
    let camera = match capture {
        Some(c) => c.camera,
        None => {
            notes.push(
                "no capture could be read: framed a 128x128 pinhole camera on the mesh".into(),
            );
            frame_camera(
                CameraKind::Pinhole,
                truth_model.mesh.bounding_sphere().1,
                128,
                128,
            )
        }
    };
    let (centre, avoid) = match capture {
        Some(c) => (
            c.frames[0].object_to_world.w_axis.truncate(),
            c.frames.iter().map(|f| f.object_to_world).collect(),
        ),
        None => (Vec3::ZERO, Vec::new()),
    };
    let poses = novel_poses(a.views, a.seed, centre, &avoid, 5f32.to_radians());

    let envs: Vec<String> = if a.envs.is_empty() {
        let used = capture_procedural(truth.capture.as_ref().and_then(|c| c.truth.as_ref()));
        DEFAULT_ENVS
            .iter()
            .filter(|n| Procedural::parse(n) != used)
            .map(|s| s.to_string())
            .collect()
    } else {
        a.envs.clone()
    };

    let shading = match a.shading.as_str() {
        "samples" => Shading::Samples,
        "points" => Shading::Points,
        _ => match capture
            .and_then(|c| c.truth.as_ref())
            .and_then(|t| t.get("shading"))
            .and_then(|s| s.as_str())
        {
            Some("samples") => Shading::Samples,
            _ => Shading::Points,
        },
    };

    stages.start("relight");
    let bar = progress(envs.len() * poses.len() * 2, "relight");
    let mut rows = Vec::new();
    // Per environment its lighting and the truth's images, kept for the attribution.
    let mut truth_views: Vec<(Lighting, Vec<afm_core::render::RenderedImage>)> = Vec::new();
    for name in &envs {
        let (spec, cube) = load_env(name, a.env_n, a.env_scale)?;
        let lighting = Lighting::new(cube);
        let mut t_imgs = Vec::new();
        let mut r_imgs = Vec::new();
        for pose in &poses {
            let render = |model: &afm_core::relight::Relightable| {
                model.render_with(shading, &lighting, trace.as_ref(), &camera, *pose, a.spp)
            };
            t_imgs.push(render(&truth_model)?);
            bar.inc(1);
            r_imgs.push(render(&result_model)?);
            bar.inc(1);
        }
        let e = image_error(&t_imgs, &r_imgs)?;
        if let (Some(dir), Some(err)) = (&a.figures, &e) {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
            let label: String = spec
                .label()
                .chars()
                .map(|c| if c.is_ascii_alphanumeric() { c } else { '_' })
                .collect();
            super::figures::write_side_by_side(
                &dir.join(format!("relit_{label}.png")),
                &t_imgs[0],
                &r_imgs[0],
                err.scale,
            )?;
        }
        rows.push((spec.label(), e));
        if a.attribute {
            truth_views.push((lighting, t_imgs));
        }
    }
    bar.finish_and_clear();

    stages.start("maps");
    if let Some(dir) = &a.figures {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        super::figures::write_ndf_plots(&dir.join("ndf.png"), &truth.maps, &result.maps)?;
        if let Some(env) = result.lighting() {
            super::figures::write_lighting_png(&dir.join("lighting_recovered.png"), &env, 512)?;
        }
        if let Some(env) = truth.lighting() {
            super::figures::write_lighting_png(&dir.join("lighting_truth.png"), &env, 512)?;
        }
    }
    let map_err =
        |what: &str, r: afm_core::Result<Option<AlignedError>>, notes: &mut Vec<String>| match r {
            Ok(e) => e,
            Err(e) => {
                notes.push(format!("{what}: {e}"));
                None
            }
        };
    let diffuse = map_err(
        "diffuse albedo",
        albedo_error(&truth.maps, &result.maps, Albedo::Diffuse),
        &mut notes,
    );
    let specular = map_err(
        "specular albedo",
        albedo_error(&truth.maps, &result.maps, Albedo::Specular),
        &mut notes,
    );
    // On a UV atlas, the same errors over the surface: each texel weighted by the area it
    // stands for (an atlas crowds some of the surface, a sphere's its poles).
    let areas = match result.maps.layout {
        afm_core::points::PointLayout::Uv { width, height }
            if result_model.mesh.uvs.is_some() && truth.maps.layout == result.maps.layout =>
        {
            match afm_core::points::SurfacePoints::uv_texel_areas(&result_model.mesh, width, height)
            {
                Ok(a) => Some(a),
                Err(e) => {
                    notes.push(format!("albedo by area: {e}"));
                    None
                }
            }
        }
        _ => None,
    };
    let by_area = |which: Albedo, notes: &mut Vec<String>| {
        areas.as_ref().and_then(|w| {
            map_err(
                "albedo by area",
                albedo_error_weighted(&truth.maps, &result.maps, which, Some(w)),
                notes,
            )
        })
    };
    let diffuse_area = by_area(Albedo::Diffuse, &mut notes);
    let specular_area = by_area(Albedo::Specular, &mut notes);
    let ndf = match ndf_error(&truth.maps, &result.maps) {
        Ok(e) => e,
        Err(e) => {
            notes.push(format!("ndf: {e}"));
            None
        }
    };

    // The recovered lighting against the capture's, both as cube maps (scale aligned per
    // channel, solid-angle weighted); absent for a capture of real footage.
    let lighting = match (truth.lighting(), result.lighting()) {
        (Some(t), Some(r)) => afm_core::recon::oracle::lighting_error(&t, &r),
        _ => None,
    };

    let attribution = if a.attribute && truth.maps.layout != result.maps.layout {
        notes.push(format!(
            "attribution: the result's points {:?} differ from the truth's {:?}",
            result.maps.layout, truth.maps.layout
        ));
        Vec::new()
    } else if a.attribute {
        stages.start("attribute");
        attribute(
            &truth.maps,
            &result.maps,
            &result_model.mesh,
            specular.or(diffuse),
            &truth_views,
            |model, lighting, pose| {
                model.render_with(shading, lighting, trace.as_ref(), &camera, pose, a.spp)
            },
            &poses,
        )?
    } else {
        Vec::new()
    };

    let relit: Vec<f64> = rows
        .iter()
        .filter_map(|(_, e)| e.map(|e| e.error))
        .collect();
    let relit_mean = (!relit.is_empty()).then(|| relit.iter().sum::<f64>() / relit.len() as f64);

    println!("{:<28} {:>12} {:>10}", "relit under", "rel. RMSE", "pixels");
    for (name, e) in &rows {
        println!(
            "{:<28} {:>12} {:>10}",
            name,
            fmt_err(e.map(|e| e.error)),
            e.map(|e| e.count).unwrap_or(0)
        );
    }
    println!("{:<28} {:>12}", "mean", fmt_err(relit_mean));
    println!(
        "{:<28} {:>12} {:>10}",
        "diffuse albedo",
        fmt_err(diffuse.map(|e| e.error)),
        diffuse.map(|e| e.count).unwrap_or(0)
    );
    println!(
        "{:<28} {:>12} {:>10}",
        "specular albedo",
        fmt_err(specular.map(|e| e.error)),
        specular.map(|e| e.count).unwrap_or(0)
    );
    if areas.is_some() {
        println!(
            "{:<28} {:>12}",
            "diffuse albedo, by area",
            fmt_err(diffuse_area.map(|e| e.error))
        );
        println!(
            "{:<28} {:>12}",
            "specular albedo, by area",
            fmt_err(specular_area.map(|e| e.error))
        );
    }
    println!("{:<28} {:>12}", "NDF (mean rel. L2)", fmt_err(ndf));
    println!("{:<28} {:>12}", "lighting", fmt_err(lighting));
    println!("{:<28} {:>12}", "shading", shading.name());
    if !attribution.is_empty() {
        println!("relit error with the truth's part at a group of points:");
        println!(
            "{:<52} {:>7} {:>9} {:>9} {:>9} {:>9}",
            "points (truth material or group)", "count", "NDF", "albedos", "rho_d", "rho_s"
        );
        for r in &attribution {
            println!(
                "{:<52} {:>7} {:>9} {:>9} {:>9} {:>9}",
                r.label,
                r.points,
                fmt_err(r.ndf),
                fmt_err(r.albedos),
                fmt_err(r.rho_d),
                fmt_err(r.rho_s)
            );
        }
    }
    for n in &notes {
        println!("note: {n}");
    }

    let report = json!({
        "format": "afm-eval/1",
        "result": result.dir.display().to_string(),
        "truth": truth.dir.display().to_string(),
        "views": poses.len(),
        "seed": a.seed,
        "env_n": a.env_n,
        "env_scale": a.env_scale,
        "samples_per_axis": a.spp,
        "shading": shading.name(),
        "backend": trace.name(),
        "relight": rows
            .iter()
            .map(|(name, e)| {
                json!({
                    "env": name,
                    "error": e.map(|e| e.error),
                    "scale": e.map(|e| e.scale),
                    "pixels": e.map(|e| e.count),
                })
            })
            .collect::<Vec<_>>(),
        "relight_mean": relit_mean,
        "diffuse_albedo": aligned_json(&diffuse),
        "specular_albedo": aligned_json(&specular),
        "diffuse_albedo_by_area": aligned_json(&diffuse_area),
        "specular_albedo_by_area": aligned_json(&specular_area),
        "ndf": ndf,
        "lighting": lighting,
        "attribution": attribution
            .iter()
            .map(|r| json!({
                "material": r.label,
                "points": r.points,
                "with_true_ndf": r.ndf,
                "with_true_albedos": r.albedos,
                "with_true_diffuse_albedo": r.rho_d,
                "with_true_specular_albedo": r.rho_s,
            }))
            .collect::<Vec<_>>(),
        "notes": notes,
        "seconds": stages.seconds_json(),
    });
    if let Some(out) = &a.out {
        write_report(out, &report)?;
        println!("wrote {}", out.display());
    }
    println!("seconds: {}", stages.summary());
    Ok(())
}

/// One truth material's row of the attribution (or a group's: "material borders", "all
/// materials", named in the report's `material` key): the mean
/// relit error over the environments with the truth's NDF, with both its albedos, with
/// its diffuse albedo alone and with its specular albedo alone, at its points.
struct Attribution {
    label: String,
    points: usize,
    ndf: Option<f64>,
    albedos: Option<f64>,
    rho_d: Option<f64>,
    rho_s: Option<f64>,
}

/// The attribution table of `afm eval --attribute` (see [`EvalArgs::attribute`]).
/// `alignment` maps the result's albedos onto the truth's (its scales are inverted to
/// bring the truth into the result's units).
#[allow(clippy::too_many_arguments)]
fn attribute(
    truth: &afm_core::result::MaterialMaps,
    result: &afm_core::result::MaterialMaps,
    mesh: &afm_core::mesh::Mesh,
    alignment: Option<AlignedError>,
    views: &[(Lighting, Vec<afm_core::render::RenderedImage>)],
    render: impl Fn(
        &afm_core::relight::Relightable,
        &Lighting,
        glam::Mat4,
    ) -> afm_core::Result<afm_core::render::RenderedImage>,
    poses: &[glam::Mat4],
) -> anyhow::Result<Vec<Attribution>> {
    use afm_core::eval::{with_truth_at, Part};
    let truth_to_result = alignment
        .map(|e| {
            e.scale
                .map(|s| if s > 0.0 { (1.0 / s) as f32 } else { 1.0 })
        })
        .unwrap_or([1.0; 3]);
    let mut groups: Vec<(String, Vec<usize>)> =
        afm_core::recon::oracle::material_groups(truth, Some(result))
            .into_iter()
            .map(|members| {
                let t = members[0];
                let [d, s] = [truth.diffuse_albedo[t], truth.specular_albedo[t]];
                let mut label = format!("rho_d {:.2},{:.2},{:.2}", d[0], d[1], d[2]);
                if s != [0.0; 3] {
                    label += &format!(
                        " rho_s {:.2},{:.2},{:.2} GGX {:.3}",
                        s[0], s[1], s[2], truth.roughness[t][0]
                    );
                }
                (label, members)
            })
            .collect();
    if groups.len() > 1 {
        let all: Vec<usize> = groups.iter().flat_map(|g| g.1.iter().copied()).collect();
        // On an atlas, the points next to another material (4-neighbourhood): where a
        // pixel, and the capture's interpolation, mix two materials.
        if let afm_core::points::PointLayout::Uv { width, height } = truth.layout {
            let (w, h) = (width as usize, height as usize);
            let mut group_of = vec![usize::MAX; truth.len()];
            for (g, (_, members)) in groups.iter().enumerate() {
                for &t in members {
                    group_of[t] = g;
                }
            }
            let border: Vec<usize> = all
                .iter()
                .copied()
                .filter(|&t| {
                    let (i, j) = (t % w, t / w);
                    let mut next = Vec::with_capacity(4);
                    if i > 0 {
                        next.push(t - 1);
                    }
                    if i + 1 < w {
                        next.push(t + 1);
                    }
                    if j > 0 {
                        next.push(t - w);
                    }
                    if j + 1 < h {
                        next.push(t + w);
                    }
                    next.iter()
                        .any(|&u| group_of[u] != usize::MAX && group_of[u] != group_of[t])
                })
                .collect();
            if !border.is_empty() {
                groups.push(("material borders".into(), border));
            }
        }
        groups.push(("all materials".into(), all));
    }
    let bar = progress(groups.len() * 4 * views.len() * poses.len(), "attribute");
    let mut out = Vec::new();
    for (label, members) in groups {
        let score = |part: Part| -> anyhow::Result<Option<f64>> {
            let maps = with_truth_at(result, truth, &members, part, truth_to_result)?;
            let model = afm_core::relight::Relightable::from_maps(mesh.clone(), &maps)?;
            let mut errors = Vec::new();
            for (lighting, t_imgs) in views {
                let mut r_imgs = Vec::new();
                for pose in poses {
                    r_imgs.push(render(&model, lighting, *pose)?);
                    bar.inc(1);
                }
                if let Some(e) = image_error(t_imgs, &r_imgs)? {
                    errors.push(e.error);
                }
            }
            Ok((!errors.is_empty()).then(|| errors.iter().sum::<f64>() / errors.len() as f64))
        };
        out.push(Attribution {
            points: members.len(),
            ndf: score(Part::Ndf)?,
            albedos: score(Part::Albedos)?,
            rho_d: score(Part::DiffuseAlbedo)?,
            rho_s: score(Part::SpecularAlbedo)?,
            label,
        });
    }
    bar.finish_and_clear();
    Ok(out)
}

fn write_report(path: &Path, report: &Value) -> anyhow::Result<()> {
    let mut text = serde_json::to_string_pretty(report)?;
    text.push('\n');
    afm_core::io::atomic_write(path, text.as_bytes())?;
    Ok(())
}
