//! Synthetic captures whose truth we know: an object with a given svBRDF turning under a
//! given environment, filmed by a fixed camera (the setting of the paper's §6), written as
//! an `afm-capture/1` folder plus the truth as an `afm-result/1` folder.
//!
//! The rotation plans realise §6.4: `n` axes `(cos(pi i / n), sin(pi i / n), 0)` in the
//! world's X-Y plane, a full turn about each in turn (so the sequence is continuous), or
//! one vertical (world Y) axis. The perturbations realise §6.3: the frames are rendered
//! with perturbed normals and exact poses while the capture records the exact mesh and
//! poses with a cumulative drift, i.e. the reconstruction sees the errors.

use crate::brdf::Microfacet;
use crate::camera::Camera;
use crate::integral::{Lighting, TraceBackend};
use crate::mesh::Mesh;
use crate::ndf::TabulatedNdf;
use crate::points::SurfacePoints;
use crate::render::{
    render_image, render_shaded, shade_points, RenderedImage, ShadedSurface, Shading,
};
use glam::{Mat4, Quat, Vec2, Vec3};

/// NDF families for synthetic materials.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum NdfFamily {
    Ggx,
    Beckmann,
    /// The paper's Gaussian in `theta_h` (roughness = sigma in radians).
    Gaussian,
}

impl NdfFamily {
    /// Parses `ggx`, `beckmann`, `gaussian`.
    pub fn parse(s: &str) -> Option<NdfFamily> {
        match s {
            "ggx" => Some(NdfFamily::Ggx),
            "beckmann" => Some(NdfFamily::Beckmann),
            "gaussian" => Some(NdfFamily::Gaussian),
            _ => None,
        }
    }

    /// Name as parsed.
    pub fn name(&self) -> &'static str {
        match self {
            NdfFamily::Ggx => "ggx",
            NdfFamily::Beckmann => "beckmann",
            NdfFamily::Gaussian => "gaussian",
        }
    }

    /// The tabulated NDF of this family at `roughness`.
    pub fn ndf(&self, roughness: f32) -> TabulatedNdf {
        match self {
            NdfFamily::Ggx => TabulatedNdf::ggx(roughness),
            NdfFamily::Beckmann => TabulatedNdf::beckmann(roughness),
            NdfFamily::Gaussian => TabulatedNdf::gaussian(roughness),
        }
    }
}

/// The parameters of one synthetic material.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MaterialParams {
    pub rho_d: Vec3,
    pub rho_s: Vec3,
    pub family: NdfFamily,
    pub roughness: f32,
}

impl MaterialParams {
    /// The BRDF.
    pub fn brdf(&self) -> Microfacet {
        if self.rho_s == Vec3::ZERO {
            return Microfacet::lambertian(self.rho_d);
        }
        Microfacet::new(self.rho_d, self.rho_s, self.family.ndf(self.roughness))
    }

    /// The four diffuse-only materials of `afm synth --material diffuse-patchwork`: red,
    /// green, blue and a pale yellow, with no specular term.
    pub fn diffuse_four() -> [MaterialParams; 4] {
        [
            Vec3::new(0.70, 0.20, 0.15),
            Vec3::new(0.15, 0.50, 0.20),
            Vec3::new(0.15, 0.25, 0.70),
            Vec3::new(0.80, 0.75, 0.30),
        ]
        .map(|rho_d| MaterialParams {
            rho_d,
            rho_s: Vec3::ZERO,
            family: NdfFamily::Ggx,
            roughness: 0.3,
        })
    }

    /// The four materials of `afm demo`: a sharp glossy one, a rough glossy one, a
    /// coloured metal-like one and a diffuse one. With the paper's IOR of 1.3 the specular
    /// lobe reflects F(0) = 1.7% at normal incidence, so `rho_s` of a dielectric coat is
    /// about 1 and a metal-like reflector needs `rho_s` of tens.
    pub fn demo_four() -> [MaterialParams; 4] {
        [
            MaterialParams {
                rho_d: Vec3::new(0.10, 0.12, 0.35),
                rho_s: Vec3::splat(3.0),
                family: NdfFamily::Ggx,
                roughness: 0.05,
            },
            MaterialParams {
                rho_d: Vec3::new(0.45, 0.15, 0.10),
                rho_s: Vec3::splat(4.0),
                family: NdfFamily::Beckmann,
                roughness: 0.25,
            },
            MaterialParams {
                rho_d: Vec3::new(0.01, 0.01, 0.01),
                rho_s: Vec3::new(30.0, 20.0, 8.0),
                family: NdfFamily::Ggx,
                roughness: 0.12,
            },
            MaterialParams {
                rho_d: Vec3::new(0.55, 0.55, 0.45),
                rho_s: Vec3::ZERO,
                family: NdfFamily::Ggx,
                roughness: 0.3,
            },
        ]
    }
}

/// How materials are laid over the surface.
#[derive(Clone, Debug, PartialEq)]
pub enum MaterialLayout {
    /// One material everywhere.
    Homogeneous(MaterialParams),
    /// A checker of `cells x cells` in UV space (or in object space for meshes without
    /// UVs) cycling through the materials.
    Patchwork {
        materials: Vec<MaterialParams>,
        cells: u32,
    },
    /// Per-point diffuse albedo from a texture (sampled at the point's UV) over a shared
    /// specular coat.
    DiffuseTexture {
        width: u32,
        height: u32,
        /// Linear RGB, row-major, top row = v = 1.
        texels: Vec<Vec3>,
        coat: MaterialParams,
    },
}

/// The rotation plan.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum RotationPlan {
    /// `n` axes `(cos(pi i/n), sin(pi i/n), 0)`, a full turn about each, frames split
    /// evenly.
    Axes(u32),
    /// One full turn about world +Y.
    Vertical,
}

impl RotationPlan {
    /// Pose rotation of `frame` of `frames`.
    pub fn rotation(&self, frame: usize, frames: usize) -> Quat {
        match *self {
            RotationPlan::Vertical => {
                let a = std::f32::consts::TAU * frame as f32 / frames as f32;
                Quat::from_axis_angle(Vec3::Y, a)
            }
            RotationPlan::Axes(n) => {
                let n = n.max(1) as usize;
                let per_axis = frames.div_ceil(n);
                let axis_i = (frame / per_axis).min(n - 1);
                let start = axis_i * per_axis;
                let count = if axis_i == n - 1 {
                    frames - start
                } else {
                    per_axis
                };
                let k = frame - start;
                let phi = std::f32::consts::PI * axis_i as f32 / n as f32;
                let axis = Vec3::new(phi.cos(), phi.sin(), 0.0);
                let a = std::f32::consts::TAU * k as f32 / count as f32;
                Quat::from_axis_angle(axis, a)
            }
        }
    }
}

/// §6.3 perturbations.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Perturbations {
    /// Maximum deviation (degrees) of a smooth, spatially coherent normal error.
    pub normal_low_deg: f32,
    /// Maximum deviation (degrees) of an incoherent per-point normal error.
    pub normal_high_deg: f32,
    /// Rotation error (degrees) of the recorded pose at the last frame, growing linearly.
    pub drift_deg: f32,
}

/// Everything that defines a synthetic capture.
#[derive(Clone, Debug)]
pub struct SynthScene {
    pub mesh: Mesh,
    pub materials: MaterialLayout,
    pub environment: crate::cubemap::CubeMap,
    pub camera: Camera,
    pub plan: RotationPlan,
    pub frames: usize,
    /// Object centre in world space (the object turns about it).
    pub centre_world: Vec3,
    /// Atlas resolution of the shading (and of the truth maps).
    pub shading_points: (u32, u32),
    pub samples_per_axis: u32,
    /// Sensor noise: standard deviation relative to each pixel's radiance, plus the same
    /// fraction of the mean frame radiance as a floor.
    pub noise_rel: f32,
    pub perturb: Perturbations,
    pub seed: u64,
}

/// A deterministic xorshift generator (the synthesis must be reproducible from a seed).
#[derive(Clone, Debug)]
pub struct Rng(u64);

impl Rng {
    /// A generator from a seed (any value).
    pub fn new(seed: u64) -> Rng {
        Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }
    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 40) as f32 / (1u64 << 24) as f32
    }
    /// Standard normal (Box-Muller).
    pub fn normal(&mut self) -> f32 {
        let u1 = self.uniform().max(1e-7);
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
    }
}

/// A rendered synthetic sequence in memory.
pub struct SynthOutput {
    pub points: SurfacePoints,
    /// Truth material of each shading point.
    pub point_materials: Vec<Microfacet>,
    /// Truth poses (rendered) and recorded poses (with drift).
    pub true_poses: Vec<Mat4>,
    pub recorded_poses: Vec<Mat4>,
    pub frames: Vec<RenderedImage>,
    /// How the frames were shaded.
    pub shading: Shading,
}

impl SynthScene {
    /// Truth material per shading point.
    pub fn point_materials(&self, points: &SurfacePoints) -> Vec<Microfacet> {
        match &self.materials {
            MaterialLayout::Homogeneous(m) => vec![m.brdf(); points.len()],
            MaterialLayout::Patchwork { materials, cells } => {
                let brdfs: Vec<Microfacet> = materials.iter().map(|m| m.brdf()).collect();
                let cells = (*cells).max(1);
                let has_uv = self.mesh.uvs.is_some();
                (0..points.len())
                    .map(|p| {
                        let id = if has_uv {
                            let uv = points.uv[p];
                            let i = ((uv.x * cells as f32) as u32).min(cells - 1);
                            let j = ((uv.y * cells as f32) as u32).min(cells - 1);
                            (i + 2 * j) as usize
                        } else {
                            let q = points.position_object[p] * cells as f32;
                            (q.x.floor() + 2.0 * q.y.floor() + 3.0 * q.z.floor()).abs() as usize
                        };
                        brdfs[id % brdfs.len()]
                    })
                    .collect()
            }
            MaterialLayout::DiffuseTexture {
                width,
                height,
                texels,
                coat,
            } => {
                let base = coat.brdf();
                (0..points.len())
                    .map(|p| {
                        let uv = points.uv[p];
                        let x = ((uv.x.rem_euclid(1.0) * *width as f32) as u32).min(width - 1);
                        let y = (((1.0 - uv.y).rem_euclid(1.0) * *height as f32) as u32)
                            .min(height - 1);
                        let mut m = base;
                        m.rho_d = texels[(y * width + x) as usize];
                        m
                    })
                    .collect()
            }
        }
    }

    /// The shading points (an atlas for meshes with UVs, else the vertices).
    pub fn shading_points(&self) -> crate::Result<SurfacePoints> {
        if self.mesh.uvs.is_some() {
            SurfacePoints::uv_atlas(&self.mesh, self.shading_points.0, self.shading_points.1)
        } else {
            Ok(SurfacePoints::vertices(&self.mesh))
        }
    }

    /// Shading normals with the §6.3 perturbations applied.
    fn perturbed_normals(&self, points: &SurfacePoints) -> Option<Vec<Vec3>> {
        let p = self.perturb;
        if p.normal_low_deg <= 0.0 && p.normal_high_deg <= 0.0 {
            return None;
        }
        let mut rng = Rng::new(self.seed ^ 0x4e4f524d);
        // Smooth field: a few random low-frequency sinusoids of position.
        let waves: Vec<(Vec3, f32, Vec3)> = (0..6)
            .map(|_| {
                let k = Vec3::new(rng.normal(), rng.normal(), rng.normal()).normalize() * 3.0;
                let phase = rng.uniform() * std::f32::consts::TAU;
                let dir = Vec3::new(rng.normal(), rng.normal(), rng.normal()).normalize();
                (k, phase, dir)
            })
            .collect();
        Some(
            (0..points.len())
                .map(|i| {
                    let n = points.normal_object[i];
                    let x = points.position_object[i];
                    let (t1, t2) = crate::cubemap::tangent_frame(n);
                    let mut off = Vec2::ZERO;
                    if p.normal_low_deg > 0.0 {
                        let mut v = Vec3::ZERO;
                        for (k, ph, d) in &waves {
                            v += *d * (k.dot(x) + ph).sin();
                        }
                        let v2 = Vec2::new(v.dot(t1), v.dot(t2));
                        let len = v2.length().max(1e-6);
                        // Scale so the deviation never exceeds the maximum.
                        let mag = (len / waves.len() as f32).min(1.0);
                        off += v2 / len * mag * p.normal_low_deg.to_radians();
                    }
                    if p.normal_high_deg > 0.0 {
                        let a = rng.uniform() * std::f32::consts::TAU;
                        let mag = rng.uniform() * p.normal_high_deg.to_radians();
                        off += Vec2::new(a.cos(), a.sin()) * mag;
                    }
                    (n + t1 * off.x.tan() + t2 * off.y.tan()).normalize()
                })
                .collect(),
        )
    }

    /// Renders every frame, shading per point ([`Shading::Points`]).
    pub fn render(
        &self,
        backend: &dyn TraceBackend,
        progress: impl FnMut(usize),
    ) -> crate::Result<SynthOutput> {
        self.render_with(backend, Shading::Points, progress)
    }

    /// Renders every frame with the given shading.
    pub fn render_with(
        &self,
        backend: &dyn TraceBackend,
        shading: Shading,
        mut progress: impl FnMut(usize),
    ) -> crate::Result<SynthOutput> {
        let points = self.shading_points()?;
        let mats = self.point_materials(&points);
        let material_of_point: Vec<u32> = (0..points.len() as u32).collect();
        let normals = self.perturbed_normals(&points);
        let surface = ShadedSurface {
            mesh: &self.mesh,
            points: &points,
            materials: &mats,
            material_of_point: &material_of_point,
            shading_normal_object: normals.as_deref(),
        };
        let lighting = Lighting::new(self.environment.clone());
        let mut rng = Rng::new(self.seed);
        let mut frames = Vec::with_capacity(self.frames);
        let mut true_poses = Vec::with_capacity(self.frames);
        let mut recorded_poses = Vec::with_capacity(self.frames);
        let drift_axis = Vec3::new(0.3, 0.9, 0.3).normalize();
        for f in 0..self.frames {
            let rot = self.plan.rotation(f, self.frames);
            let pose = Mat4::from_translation(self.centre_world) * Mat4::from_quat(rot);
            let drift = if self.frames > 1 {
                self.perturb.drift_deg.to_radians() * f as f32 / (self.frames - 1) as f32
            } else {
                0.0
            };
            let recorded = Mat4::from_translation(self.centre_world)
                * Mat4::from_quat(Quat::from_axis_angle(drift_axis, drift) * rot);
            let mut img = match shading {
                Shading::Points => {
                    let radiance = shade_points(&surface, &lighting, backend, &self.camera, pose)?;
                    render_image(
                        &self.mesh,
                        &points,
                        &radiance,
                        &self.camera,
                        pose,
                        self.samples_per_axis,
                    )?
                }
                Shading::Samples => render_shaded(
                    &surface,
                    &lighting,
                    backend,
                    &self.camera,
                    pose,
                    self.samples_per_axis,
                )?,
            };
            if self.noise_rel > 0.0 {
                let covered: Vec<f32> = img
                    .radiance
                    .iter()
                    .zip(&img.mask)
                    .filter(|(_, m)| **m)
                    .map(|(r, _)| r.element_sum() / 3.0)
                    .collect();
                let mean = covered.iter().sum::<f32>() / covered.len().max(1) as f32;
                for (r, m) in img.radiance.iter_mut().zip(&img.mask) {
                    if *m {
                        let sigma = (*r + Vec3::splat(mean)) * self.noise_rel;
                        *r = (*r + Vec3::new(rng.normal(), rng.normal(), rng.normal()) * sigma)
                            .max(Vec3::ZERO);
                    }
                }
            }
            frames.push(img);
            true_poses.push(pose);
            recorded_poses.push(recorded);
            progress(f);
        }
        Ok(SynthOutput {
            points,
            point_materials: mats,
            true_poses,
            recorded_poses,
            frames,
            shading,
        })
    }
}

/// Reads a texture as linear RGB for [`MaterialLayout::DiffuseTexture`]: OpenEXR and
/// Radiance HDR files are linear as stored; 8- and 16-bit images (PNG, JPEG, TIFF) are
/// sRGB-decoded; float TIFFs are linear. Returns `(width, height, texels)`, top row first.
pub fn load_texture_linear(path: &std::path::Path) -> crate::Result<(u32, u32, Vec<Vec3>)> {
    let bytes = std::fs::read(path).map_err(|e| crate::Error::io(path, e))?;
    if bytes.starts_with(&[0x76, 0x2f, 0x31, 0x01]) || bytes.starts_with(b"#?") {
        let img = crate::io::read_rgb_f32(path)?;
        let texels = img.data.iter().map(|p| Vec3::from_array(*p)).collect();
        return Ok((img.width, img.height, texels));
    }
    let img = image::load_from_memory(&bytes)
        .map_err(|e| crate::Error::format(path, format!("cannot decode texture image: {e}")))?;
    let (w, h) = (img.width(), img.height());
    if w == 0 || h == 0 {
        return Err(crate::Error::format(path, "texture image is empty"));
    }
    let color = img.color();
    let bytes_per_sample = color.bytes_per_pixel() / color.channel_count().max(1);
    let texels = match bytes_per_sample {
        1 => {
            let lut: Vec<f32> = (0..256)
                .map(|v| crate::io::srgb_decode(v as f32 / 255.0))
                .collect();
            img.into_rgb8()
                .pixels()
                .map(|p| {
                    Vec3::new(
                        lut[p.0[0] as usize],
                        lut[p.0[1] as usize],
                        lut[p.0[2] as usize],
                    )
                })
                .collect()
        }
        2 => img
            .into_rgb16()
            .pixels()
            .map(|p| Vec3::from_array(p.0.map(|v| crate::io::srgb_decode(v as f32 / 65535.0))))
            .collect(),
        _ => img
            .into_rgb32f()
            .pixels()
            .map(|p| Vec3::from_array(p.0).max(Vec3::ZERO))
            .collect(),
    };
    Ok((w, h, texels))
}

/// What a synthetic capture's `truth` key records besides the truth result: free-form
/// descriptions of the environment (`{"procedural": name}` or `{"path": ...}`, and
/// `"scale"`) and of the BRDF model and its parameters.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TruthRecord {
    pub environment: serde_json::Value,
    pub brdf: serde_json::Value,
}

/// File name of frame `i` under `frames/` (and of its mask under `masks/`).
pub fn frame_stem(i: usize) -> String {
    format!("{i:05}")
}

/// The truth as `afm-result/1` maps: per point the material's albedos, tabulated NDF and
/// fitted roughness (`fit_ggx_alpha`, `fit_beckmann_m`, computed once per distinct NDF),
/// valid and confidence 1 where a point has a material; texels without a point stay
/// invalid with confidence 0.
pub fn truth_maps(points: &SurfacePoints, materials: &[Microfacet]) -> crate::result::MaterialMaps {
    use rayon::prelude::*;
    use std::collections::HashMap;
    let mut maps = crate::result::MaterialMaps::new(points.layout);
    let key = |n: &TabulatedNdf| -> Vec<u32> {
        std::iter::once(n.lambda_rad.to_bits())
            .chain(n.samples.iter().map(|d| d.to_bits()))
            .collect()
    };
    let mut distinct: HashMap<Vec<u32>, usize> = HashMap::new();
    let mut ndfs: Vec<TabulatedNdf> = Vec::new();
    for m in materials {
        distinct.entry(key(&m.ndf)).or_insert_with(|| {
            ndfs.push(m.ndf);
            ndfs.len() - 1
        });
    }
    let fits: Vec<[f32; 2]> = ndfs
        .par_iter()
        .map(|n| [n.fit_ggx_alpha(), n.fit_beckmann_m()])
        .collect();
    for (p, m) in materials.iter().enumerate().take(points.len()) {
        let t = points.map_index[p] as usize;
        maps.diffuse_albedo[t] = m.rho_d.to_array();
        maps.specular_albedo[t] = m.rho_s.to_array();
        maps.ndf[t] = m.ndf.samples;
        maps.ndf_lambda_rad[t] = m.ndf.lambda_rad;
        maps.roughness[t] = fits[distinct[&key(&m.ndf)]];
        maps.valid[t] = true;
        maps.confidence[t] = 1.0;
    }
    maps
}

/// Writes a rendered synthetic sequence as an `afm-capture/1` folder (see
/// `shared/spec/formats.md`):
///
/// * `dir/mesh.obj` (the scene's mesh, [`Mesh::write_obj`]);
/// * `dir/frames/00000.exr` (linear RGB) and `dir/masks/00000.png` (8-bit, 255 where the
///   pixel-centre ray hits the object) per frame, written in parallel;
/// * `dir/truth/`: the truth as an `afm-result/1` folder ([`truth_maps`], the environment
///   as `lighting.exr` (equirect, `4 n` wide, at least 64) and `lighting_cube.exr`
///   (horizontal cross), zero `edges.exr`);
/// * `dir/capture.json` last, so that a folder with one is complete: the camera, the
///   *recorded* (drifted) poses, a `stage` record of the plan and a `truth` key
///   `{"result": "truth/result.json", "environment": ..., "brdf": ..., "perturbations":
///   ..., "noise_rel": ...}`.
///
/// The scene's mesh should be what reading `mesh.obj` back gives (write it, load it, then
/// render), so that vertex points and atlases match what readers see. Every file is written
/// atomically; `progress` is called once per frame written.
pub fn write_capture(
    dir: &std::path::Path,
    scene: &SynthScene,
    out: &SynthOutput,
    truth: &TruthRecord,
    progress: impl Fn(usize) + Sync,
) -> crate::Result<()> {
    use crate::capture::{Capture, ColorEncoding, Frame};
    use crate::io::{write_exr_channels, write_exr_rgb, write_png_gray8, RgbImage};
    use rayon::prelude::*;
    use serde_json::json;

    if out.frames.len() != out.recorded_poses.len() {
        return Err(crate::Error::invalid(format!(
            "{} frames but {} recorded poses",
            out.frames.len(),
            out.recorded_poses.len()
        )));
    }
    std::fs::create_dir_all(dir).map_err(|e| crate::Error::io(dir, e))?;
    scene.mesh.write_obj(&dir.join("mesh.obj"))?;

    out.frames
        .par_iter()
        .enumerate()
        .try_for_each(|(i, img)| -> crate::Result<()> {
            let stem = frame_stem(i);
            let rgb = RgbImage {
                width: img.width,
                height: img.height,
                data: img.radiance.iter().map(|r| r.to_array()).collect(),
            };
            write_exr_rgb(&dir.join("frames").join(format!("{stem}.exr")), &rgb)?;
            let mask: Vec<u8> = img.mask.iter().map(|&m| if m { 255 } else { 0 }).collect();
            write_png_gray8(
                &dir.join("masks").join(format!("{stem}.png")),
                img.width,
                img.height,
                &mask,
            )?;
            progress(i);
            Ok(())
        })?;

    // The truth result.
    let tdir = dir.join("truth");
    let maps = truth_maps(&out.points, &out.point_materials);
    let env = &scene.environment;
    let (ew, eh, eq) = env.to_equirect((4 * env.n).max(64));
    let eq_img = |data: &[Vec3], w: usize, h: usize| RgbImage {
        width: w as u32,
        height: h as u32,
        data: data.iter().map(|v| v.to_array()).collect(),
    };
    let mut file = crate::result::ResultFile::new(
        "../capture.json",
        out.points.layout,
        crate::brdf::FRESNEL_IOR,
    );
    write_exr_rgb(&tdir.join(&file.lighting), &eq_img(&eq, ew, eh))?;
    let (cw, ch, cross) = env.to_horizontal_cross();
    write_exr_rgb(&tdir.join(&file.lighting_cube), &eq_img(&cross, cw, ch))?;
    let zeros = vec![0.0f32; ew * eh];
    write_exr_channels(
        &tdir.join(&file.edges),
        ew as u32,
        eh as u32,
        &[("Y", &zeros)],
    )?;
    file.scale_note = "ground truth of a synthetic capture: absolute albedos and lighting".into();
    file.stats = json!({ "backend": "truth", "kind": "synthetic ground truth" });
    crate::result::write_result(&tdir, &file, &maps)?;

    let plan = match scene.plan {
        RotationPlan::Axes(n) => json!({ "kind": "axes", "axes": n }),
        RotationPlan::Vertical => json!({ "kind": "vertical" }),
    };
    let p = scene.perturb;
    let capture = Capture {
        dir: dir.to_path_buf(),
        camera: scene.camera,
        mesh: "mesh.obj".into(),
        color: ColorEncoding::Linear,
        exposure: 1.0,
        frames: out
            .recorded_poses
            .iter()
            .enumerate()
            .map(|(i, pose)| Frame {
                file_path: format!("frames/{}.exr", frame_stem(i)),
                object_to_world: *pose,
                time_s: None,
                mask_path: Some(format!("masks/{}.png", frame_stem(i))),
            })
            .collect(),
        stage: Some(json!({
            "kind": "synthetic",
            "plan": plan,
            "frames": out.frames.len(),
            "centre_world": scene.centre_world.to_array(),
        })),
        truth: Some(json!({
            "result": "truth/result.json",
            "environment": truth.environment,
            "brdf": truth.brdf,
            "perturbations": {
                "normal_low_deg": p.normal_low_deg,
                "normal_high_deg": p.normal_high_deg,
                "drift_deg": p.drift_deg,
            },
            "noise_rel": scene.noise_rel,
            "samples_per_axis": scene.samples_per_axis,
            "shading": out.shading.name(),
            "seed": scene.seed,
        })),
    };
    capture.save(dir)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn multi_axis_plan_turns_fully_about_each_axis() {
        let plan = RotationPlan::Axes(2);
        let frames = 360;
        // First and last frame of each axis segment are one step from the identity.
        let q0 = plan.rotation(0, frames);
        assert!(q0.angle_between(Quat::IDENTITY) < 1e-5);
        let q180 = plan.rotation(180, frames);
        assert!(q180.angle_between(Quat::IDENTITY) < 1e-5);
        // Frame 90 is a half turn about X; frame 270 a half turn about Y.
        let v = plan.rotation(90, frames) * Vec3::Y;
        assert!((v + Vec3::Y).length() < 1e-4, "{v}");
        let v = plan.rotation(270, frames) * Vec3::X;
        assert!((v + Vec3::X).length() < 1e-4, "{v}");
        // Steps are all the same size (2 pi / 180).
        for f in 1..frames {
            let a = plan
                .rotation(f, frames)
                .angle_between(plan.rotation(f - 1, frames));
            assert!(
                (a - std::f32::consts::TAU / 180.0).abs() < 1e-3,
                "frame {f}: {a}"
            );
        }
    }

    #[test]
    fn rng_is_deterministic_and_roughly_normal() {
        let mut a = Rng::new(5);
        let mut b = Rng::new(5);
        let xs: Vec<f32> = (0..20000).map(|_| a.normal()).collect();
        let ys: Vec<f32> = (0..20000).map(|_| b.normal()).collect();
        assert_eq!(xs, ys);
        let mean = xs.iter().sum::<f32>() / xs.len() as f32;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / xs.len() as f32;
        assert!(
            mean.abs() < 0.03 && (var - 1.0).abs() < 0.05,
            "{mean} {var}"
        );
    }
}

#[cfg(test)]
mod write_tests {
    use super::*;

    #[test]
    fn obj_round_trip_keeps_every_triangle_and_attribute() {
        let dir = tempfile::tempdir().unwrap();
        for (name, mesh) in [
            ("cyl.obj", Mesh::cylinder(0.6, 1.4, 12, 3, true)),
            ("sphere.obj", Mesh::uv_sphere(1.0, 6, 12)),
        ] {
            let path = dir.path().join(name);
            mesh.write_obj(&path).unwrap();
            let back = Mesh::load(&path).unwrap();
            assert_eq!(back.indices.len(), mesh.indices.len());
            let (uv_a, uv_b) = (mesh.uvs.as_ref().unwrap(), back.uvs.as_ref().unwrap());
            for (ta, tb) in mesh.indices.iter().zip(&back.indices) {
                for (a, b) in ta.iter().zip(tb) {
                    let (a, b) = (*a as usize, *b as usize);
                    assert_eq!(mesh.positions[a], back.positions[b]);
                    assert_eq!(uv_a[a], uv_b[b]);
                    assert!((mesh.normals[a] - back.normals[b]).length() < 1e-6);
                }
            }
        }
    }

    #[test]
    fn truth_maps_hold_each_point_material() {
        let mesh = Mesh::uv_sphere(1.0, 8, 16);
        let points = SurfacePoints::uv_atlas(&mesh, 16, 8).unwrap();
        let m = MaterialParams::demo_four()[1].brdf();
        let maps = truth_maps(&points, &vec![m; points.len()]);
        let t = points.map_index[3] as usize;
        assert!(maps.valid[t] && maps.confidence[t] == 1.0);
        assert_eq!(maps.specular_albedo[t], m.rho_s.to_array());
        assert_eq!(maps.ndf[t], m.ndf.samples);
        // Beckmann m = 0.25 comes back from the moment fit.
        assert!(
            (maps.roughness[t][1] - 0.25).abs() < 0.03,
            "{:?}",
            maps.roughness[t]
        );
    }
}
