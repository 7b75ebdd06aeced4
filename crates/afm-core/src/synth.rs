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
use crate::render::{render_image, shade_points, RenderedImage, ShadedSurface};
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

    /// Renders every frame.
    pub fn render(
        &self,
        backend: &dyn TraceBackend,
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
            let radiance = shade_points(&surface, &lighting, backend, &self.camera, pose)?;
            let mut img = render_image(
                &self.mesh,
                &points,
                &radiance,
                &self.camera,
                pose,
                self.samples_per_axis,
            )?;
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
        })
    }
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
