//! `afm synth`: renders a synthetic capture and its truth (see `afm_core::synth`).

use std::path::{Path, PathBuf};

use afm_core::camera::Camera;
use afm_core::mesh::Mesh;
use afm_core::relight::EnvSpec;
use afm_core::synth::{
    load_texture_linear, write_capture, MaterialLayout, MaterialParams, NdfFamily, Perturbations,
    RotationPlan, SynthScene, TruthRecord,
};
use anyhow::{bail, Context};
use glam::{Mat4, Vec3};
use serde_json::json;

use super::{backend, load_env, parse_rgb, parse_size, progress, Stages};

/// Camera model of a synthetic capture.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum CameraKind {
    Pinhole,
    Ortho,
}

/// Arguments of `afm synth`.
#[derive(clap::Args, Debug)]
pub struct SynthArgs {
    /// Output capture folder (created; refused if it already holds a capture.json, unless --force).
    #[arg(long)]
    pub out: PathBuf,
    /// Overwrite an existing capture in --out (old files the new capture does not name are left).
    #[arg(long)]
    pub force: bool,
    /// `sphere`, `cylinder` or a mesh file (OBJ, glTF/GLB, PLY).
    #[arg(long, default_value = "sphere")]
    pub shape: String,
    /// `homogeneous`, `patchwork`, `diffuse-patchwork` or `texture:PATH`.
    #[arg(long, default_value = "patchwork")]
    pub material: String,
    /// Diffuse albedo of `homogeneous`.
    #[arg(long, default_value = "0.4,0.25,0.15", value_parser = parse_rgb)]
    pub rho_d: Vec3,
    /// Specular albedo of `homogeneous` and of the glossy coat of `texture:`.
    #[arg(long, default_value = "2,2,2", value_parser = parse_rgb)]
    pub rho_s: Vec3,
    /// NDF family of `homogeneous` and of the coat of `texture:`.
    #[arg(long, default_value = "ggx", value_parser = ["ggx", "beckmann", "gaussian"])]
    pub ndf: String,
    /// GGX alpha, Beckmann m or Gaussian sigma (rad).
    #[arg(long, default_value_t = 0.15)]
    pub roughness: f32,
    /// Checker cells per UV axis of the patchworks.
    #[arg(long, default_value_t = 4)]
    pub cells: u32,
    /// Environment: an equirect EXR/HDR file or step[:contrast], sky, studio, room, constant[:v].
    #[arg(long, default_value = "studio")]
    pub env: String,
    /// Multiplies the environment's radiance.
    #[arg(long, default_value_t = 1.0)]
    pub env_scale: f32,
    /// Cube-map texels per edge (a power of two).
    #[arg(long, default_value_t = 128)]
    pub env_n: usize,
    /// Number of rotation axes in the X-Y plane (paper §6.4), a full turn about each.
    #[arg(long, default_value_t = 2)]
    pub axes: u32,
    /// One full turn about world +Y instead of --axes.
    #[arg(long, conflicts_with = "axes")]
    pub vertical: bool,
    /// Number of frames.
    #[arg(long, default_value_t = 360)]
    pub frames: usize,
    /// Camera model (pinhole: 30 degree horizontal field of view).
    #[arg(long, value_enum, default_value = "pinhole")]
    pub camera: CameraKind,
    /// Image width in pixels.
    #[arg(long, default_value_t = 256)]
    pub width: u32,
    /// Image height in pixels.
    #[arg(long, default_value_t = 256)]
    pub height: u32,
    /// Sensor noise: standard deviation relative to the radiance (plus the same fraction of the mean).
    #[arg(long, default_value_t = 0.0)]
    pub noise: f32,
    /// Maximum smooth (low-frequency) normal error in degrees (paper §6.3).
    #[arg(long, default_value_t = 0.0)]
    pub normal_low_deg: f32,
    /// Maximum incoherent (high-frequency) normal error in degrees.
    #[arg(long, default_value_t = 0.0)]
    pub normal_high_deg: f32,
    /// Recorded pose error at the last frame in degrees, growing linearly.
    #[arg(long, default_value_t = 0.0)]
    pub drift_deg: f32,
    /// Shading and truth atlas size WxH (meshes without UVs use their vertices).
    #[arg(long, default_value = "256x256", value_parser = parse_size)]
    pub points: (u32, u32),
    /// Samples per pixel axis (odd).
    #[arg(long, default_value_t = 3)]
    pub spp: u32,
    /// `points`: shade each surface point and interpolate the radiance (fast; neighbours'
    /// highlights bleed into each other's traces); `samples`: shade every pixel sample with
    /// the interpolated material (a continuous surface; about 40 times slower at `--spp 1`,
    /// 200 times at 3).
    #[arg(long, default_value = "points", value_parser = ["points", "samples"])]
    pub shading: String,
    /// Seed of the noise and perturbations.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Trace backend: auto, cpu or gpu.
    #[arg(long, default_value = "auto")]
    pub backend: String,
}

/// Horizontal field of view of the pinhole camera.
pub const PINHOLE_FOV_DEG: f32 = 30.0;

/// Margin around the bounding sphere when framing.
const FRAME_MARGIN: f32 = 1.1;

/// A camera on +Z looking at the origin that frames a sphere of `radius` at the origin
/// with a small margin.
pub fn frame_camera(kind: CameraKind, radius: f32, width: u32, height: u32) -> Camera {
    let r = radius.max(1e-6) * FRAME_MARGIN;
    match kind {
        CameraKind::Pinhole => {
            let fov_x = PINHOLE_FOV_DEG.to_radians();
            let half_x = 0.5 * fov_x;
            let half_y = (half_x.tan() * height as f32 / width as f32).atan();
            let d = r / half_x.min(half_y).sin();
            Camera::look_at_pinhole(Vec3::new(0.0, 0.0, d), Vec3::ZERO, width, height, fov_x)
        }
        CameraKind::Ortho => {
            let width_world = 2.0 * r * (width as f32 / height as f32).max(1.0);
            Camera::look_at_orthographic(
                Vec3::new(0.0, 0.0, 3.0 * r),
                Vec3::ZERO,
                width,
                height,
                width_world,
            )
        }
    }
}

fn load_shape(shape: &str) -> anyhow::Result<Mesh> {
    Ok(match shape {
        "sphere" => Mesh::uv_sphere(1.0, 48, 96),
        "cylinder" => Mesh::cylinder(0.6, 1.4, 96, 8, true),
        path => Mesh::load(Path::new(path)).with_context(|| {
            format!("--shape {path:?} is neither sphere, cylinder nor a readable mesh file")
        })?,
    })
}

fn material_layout(
    a: &SynthArgs,
    mesh: &Mesh,
) -> anyhow::Result<(MaterialLayout, serde_json::Value)> {
    let family = NdfFamily::parse(&a.ndf).context("--ndf must be ggx, beckmann or gaussian")?;
    if !(a.roughness.is_finite() && a.roughness > 0.0) {
        bail!("--roughness {} must be a positive number", a.roughness);
    }
    let describe = |m: &MaterialParams| {
        json!({
            "rho_d": m.rho_d.to_array(),
            "rho_s": m.rho_s.to_array(),
            "ndf": m.family.name(),
            "roughness": m.roughness,
        })
    };
    let coat = MaterialParams {
        rho_d: a.rho_d,
        rho_s: a.rho_s,
        family,
        roughness: a.roughness,
    };
    Ok(match a.material.as_str() {
        "homogeneous" => (
            MaterialLayout::Homogeneous(coat),
            json!({ "layout": "homogeneous", "materials": [describe(&coat)] }),
        ),
        "patchwork" | "diffuse-patchwork" => {
            let materials: Vec<MaterialParams> = if a.material == "patchwork" {
                MaterialParams::demo_four().to_vec()
            } else {
                MaterialParams::diffuse_four().to_vec()
            };
            if a.cells == 0 {
                bail!("--cells must be at least 1");
            }
            let desc = json!({
                "layout": a.material,
                "cells": a.cells,
                "checker": if mesh.uvs.is_some() { "uv" } else { "object-space" },
                "materials": materials.iter().map(describe).collect::<Vec<_>>(),
            });
            (
                MaterialLayout::Patchwork {
                    materials,
                    cells: a.cells,
                },
                desc,
            )
        }
        m if m.starts_with("texture:") => {
            let path = &m["texture:".len()..];
            if mesh.uvs.is_none() {
                bail!("--material {m}: the mesh has no texture coordinates to map the texture with");
            }
            let (width, height, texels) = load_texture_linear(Path::new(path))
                .with_context(|| format!("cannot read the texture of --material {m}"))?;
            let abs = std::fs::canonicalize(path).unwrap_or_else(|_| PathBuf::from(path));
            (
                MaterialLayout::DiffuseTexture {
                    width,
                    height,
                    texels,
                    coat,
                },
                json!({
                    "layout": "diffuse-texture",
                    "texture": abs.display().to_string(),
                    "texture_decoding": "sRGB for 8/16-bit, linear for float",
                    "coat": describe(&coat),
                }),
            )
        }
        other => bail!(
            "--material {other:?}: expected homogeneous, patchwork, diffuse-patchwork or texture:PATH"
        ),
    })
}

fn check_args(a: &SynthArgs) -> anyhow::Result<()> {
    if a.frames == 0 {
        bail!("--frames must be at least 1");
    }
    if a.spp == 0 || a.spp.is_multiple_of(2) {
        bail!(
            "--spp {} must be odd (one sample at the pixel centre)",
            a.spp
        );
    }
    if a.width == 0 || a.height == 0 {
        bail!("--width and --height must be positive");
    }
    if a.axes == 0 {
        bail!("--axes must be at least 1");
    }
    for (name, v) in [
        ("--noise", a.noise),
        ("--normal-low-deg", a.normal_low_deg),
        ("--normal-high-deg", a.normal_high_deg),
        ("--drift-deg", a.drift_deg),
    ] {
        if !(v.is_finite() && v >= 0.0) {
            bail!("{name} {v} must be finite and >= 0");
        }
    }
    Ok(())
}

/// Runs `afm synth`.
pub fn run(a: SynthArgs) -> anyhow::Result<()> {
    check_args(&a)?;
    let trace = backend(&a.backend)?;
    let mut stages = Stages::default();
    stages.start("prepare");
    if a.out.join("capture.json").exists() && !a.force {
        bail!(
            "{} already holds a capture.json; pass --force to overwrite it",
            a.out.display()
        );
    }
    // Centre the object on its bounding sphere, then write the mesh and read it back, so
    // that the scene is exactly what readers of mesh.obj will see.
    let mesh = load_shape(&a.shape)?;
    let (c, _) = mesh.bounding_sphere();
    let mesh = mesh.transformed(Mat4::from_translation(-c));
    // Every input is checked before anything is written.
    let (materials, mut brdf) = material_layout(&a, &mesh)?;
    let (env_spec, environment) = load_env(&a.env, a.env_n, a.env_scale)?;
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("cannot create the output folder {}", a.out.display()))?;
    let mesh_path = a.out.join("mesh.obj");
    mesh.write_obj(&mesh_path)?;
    let mesh = Mesh::load(&mesh_path)?;
    let (_, radius) = mesh.bounding_sphere();
    let env_record = match &env_spec {
        EnvSpec::Procedural(p) => {
            json!({ "procedural": p.name(), "scale": a.env_scale, "cube_n": a.env_n })
        }
        EnvSpec::File(p) => json!({
            "path": std::fs::canonicalize(p).unwrap_or_else(|_| p.clone()).display().to_string(),
            "scale": a.env_scale,
            "cube_n": a.env_n,
        }),
    };
    brdf["model"] = json!("microfacet: Lambert + tabulated isotropic NDF (32 samples), shadowing from the NDF, dielectric Fresnel");
    brdf["fresnel_ior"] = json!(afm_core::brdf::FRESNEL_IOR);
    let camera = frame_camera(a.camera, radius, a.width, a.height);
    let scene = SynthScene {
        mesh,
        materials,
        environment,
        camera,
        plan: if a.vertical {
            RotationPlan::Vertical
        } else {
            RotationPlan::Axes(a.axes)
        },
        frames: a.frames,
        centre_world: Vec3::ZERO,
        shading_points: a.points,
        samples_per_axis: a.spp,
        noise_rel: a.noise,
        perturb: Perturbations {
            normal_low_deg: a.normal_low_deg,
            normal_high_deg: a.normal_high_deg,
            drift_deg: a.drift_deg,
        },
        seed: a.seed,
    };

    stages.start("render");
    let bar = progress(a.frames, "render");
    let out = scene
        .render_with(
            trace.as_ref(),
            if a.shading == "samples" {
                afm_core::render::Shading::Samples
            } else {
                afm_core::render::Shading::Points
            },
            |_| bar.inc(1),
        )
        .context("rendering the synthetic frames failed")?;
    bar.finish_and_clear();

    stages.start("write");
    let bar = progress(a.frames, "write");
    let truth = TruthRecord {
        environment: env_record,
        brdf,
    };
    write_capture(&a.out, &scene, &out, &truth, |_| bar.inc(1))
        .with_context(|| format!("writing the capture to {} failed", a.out.display()))?;
    bar.finish_and_clear();

    let layout = match out.points.layout {
        afm_core::points::PointLayout::Uv { width, height } => format!("{width}x{height} UV atlas"),
        afm_core::points::PointLayout::Vertices { count } => format!("{count} vertices"),
    };
    println!(
        "wrote {}: {} frames of {}x{} ({:?} camera), mesh {} ({} vertices, {} triangles), \
         {} shading points ({layout}), material {}, environment {} x{} on a {}-texel cube map, backend {}",
        a.out.display(),
        a.frames,
        a.width,
        a.height,
        a.camera,
        a.shape,
        scene.mesh.positions.len(),
        scene.mesh.indices.len(),
        out.points.len(),
        a.material,
        env_spec.label(),
        a.env_scale,
        a.env_n,
        trace.name(),
    );
    println!("seconds: {}", stages.summary());
    Ok(())
}
