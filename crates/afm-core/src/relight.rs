//! Relighting a result: the recovered per-point svBRDF of an `afm-result/1` folder rendered
//! under another environment from other poses (`afm relight`, `afm eval`).
//!
//! The maps become one [`Microfacet`] per valid point (invalid points render black), the
//! points are those of the result's layout on the capture's mesh, and the image renderer is
//! [`crate::render`]'s, with every pixel whose centre ray misses the mesh set to zero, as
//! `shared/spec/formats.md` requires of relit images.

use std::collections::HashMap;
use std::f32::consts::FRAC_PI_2;
use std::path::PathBuf;

use glam::{Mat4, Vec3};
use rayon::prelude::*;

use crate::brdf::{Microfacet, ShadowTable};
use crate::camera::Camera;
use crate::cubemap::CubeMap;
use crate::envmap::Procedural;
use crate::integral::{Lighting, TraceBackend};
use crate::mesh::Mesh;
use crate::ndf::{TabulatedNdf, MIN_LAMBDA_RAD};
use crate::points::{PointLayout, SurfacePoints};
use crate::render::{
    render_image, render_shaded, shade_points, RenderedImage, ShadedSurface, Shading,
};
use crate::result::MaterialMaps;
use crate::{Error, Result};

/// An environment named on the command line: a procedural one (`step:4`, `sky`, `studio`,
/// `room`, `constant:1`; see [`Procedural::parse`]) or an equirectangular image file.
#[derive(Clone, Debug, PartialEq)]
pub enum EnvSpec {
    /// Generated in code.
    Procedural(Procedural),
    /// An equirect (2:1) EXR or HDR file.
    File(PathBuf),
}

impl EnvSpec {
    /// A procedural name if `spec` parses as one, else a file path.
    pub fn parse(spec: &str) -> EnvSpec {
        match Procedural::parse(spec) {
            Some(p) => EnvSpec::Procedural(p),
            None => EnvSpec::File(PathBuf::from(spec)),
        }
    }

    /// A short label: the procedural name or the file path.
    pub fn label(&self) -> String {
        match self {
            EnvSpec::Procedural(p) => p.name(),
            EnvSpec::File(p) => p.display().to_string(),
        }
    }

    /// The environment as a cube map of `n` texels per edge (a power of two, at least 2),
    /// radiance multiplied by `scale` (finite, >= 0). File errors name the file.
    pub fn to_cubemap(&self, n: usize, scale: f32) -> Result<CubeMap> {
        if n < 2 || !n.is_power_of_two() {
            return Err(Error::invalid(format!(
                "cube map size {n} must be a power of two of at least 2 (e.g. 128)"
            )));
        }
        if !(scale.is_finite() && scale >= 0.0) {
            return Err(Error::invalid(format!(
                "environment scale {scale} must be finite and >= 0"
            )));
        }
        let map = match self {
            EnvSpec::Procedural(p) => p.to_cubemap(n),
            EnvSpec::File(path) => {
                if !path.exists() {
                    return Err(Error::format(
                        path,
                        "no such environment map file, and not a procedural name \
                         (step[:contrast], sky, studio, room, constant[:value])",
                    ));
                }
                let img = crate::io::read_envmap_equirect(path)?;
                let pixels: Vec<Vec3> = img.data.iter().map(|p| Vec3::from_array(*p)).collect();
                CubeMap::from_equirect(img.width as usize, img.height as usize, &pixels, n)
            }
        };
        Ok(if scale == 1.0 {
            map
        } else {
            map.map(|e| e * scale)
        })
    }
}

/// The BRDF of map texel `t`, or `None` for an invalid point. Non-finite or negative
/// albedos are errors naming the texel; a point without specular albedo (or with an NDF
/// whose integral is not positive) is Lambertian. The NDF is clamped to the table's valid
/// footprint and renormalised. `shadow` supplies the shadowing table of an NDF (so that
/// callers can share tables between identical NDFs).
fn point_brdf(
    maps: &MaterialMaps,
    t: usize,
    shadow: impl Fn(&TabulatedNdf) -> ShadowTable,
) -> Result<Option<Microfacet>> {
    if !maps.valid[t] {
        return Ok(None);
    }
    let rho_d = Vec3::from_array(maps.diffuse_albedo[t]);
    let rho_s = Vec3::from_array(maps.specular_albedo[t]);
    let (w, _) = maps.layout.map_size();
    let at = || format!("texel ({}, {})", t as u32 % w, t as u32 / w);
    for (name, v) in [("diffuse", rho_d), ("specular", rho_s)] {
        if !v.is_finite() || v.min_element() < 0.0 {
            return Err(Error::invalid(format!(
                "{} has {name} albedo {v}; albedos must be finite and >= 0",
                at()
            )));
        }
    }
    match point_ndf(maps, t) {
        Some(ndf) if rho_s != Vec3::ZERO => Ok(Some(Microfacet::with_shadow(
            rho_d,
            rho_s,
            ndf,
            shadow(&ndf),
        ))),
        _ => Ok(Some(Microfacet::lambertian(rho_d))),
    }
}

/// The normalised NDF of map texel `t`, or `None` where the stored table is unusable
/// (non-finite, not positive).
pub fn point_ndf(maps: &MaterialMaps, t: usize) -> Option<TabulatedNdf> {
    let lambda = maps.ndf_lambda_rad[t];
    let samples = maps.ndf[t];
    if !lambda.is_finite() || lambda <= 0.0 || samples.iter().any(|d| !d.is_finite()) {
        return None;
    }
    let mut ndf = TabulatedNdf {
        lambda_rad: lambda.clamp(MIN_LAMBDA_RAD, FRAC_PI_2),
        samples: samples.map(|d| d.max(0.0)),
    };
    ndf.normalize()?;
    Some(ndf)
}

/// Bit pattern of an NDF, for sharing identical tables.
fn ndf_key(ndf: &TabulatedNdf) -> Vec<u32> {
    std::iter::once(ndf.lambda_rad.to_bits())
        .chain(ndf.samples.iter().map(|d| d.to_bits()))
        .collect()
}

/// A result ready to render: the mesh, its surface points and a BRDF per valid point.
pub struct Relightable {
    pub mesh: Mesh,
    pub points: SurfacePoints,
    /// One BRDF per valid point.
    pub materials: Vec<Microfacet>,
    /// Index into `materials` per point, `u32::MAX` for invalid points.
    pub material_of_point: Vec<u32>,
}

impl Relightable {
    /// Builds the BRDFs of `maps` on the points of their layout on `mesh`
    /// (`SurfacePoints::uv_atlas` at the map size, or the vertices, whose count must match).
    pub fn from_maps(mesh: Mesh, maps: &MaterialMaps) -> Result<Relightable> {
        let points = match maps.layout {
            PointLayout::Uv { width, height } => SurfacePoints::uv_atlas(&mesh, width, height)?,
            PointLayout::Vertices { count } => {
                if count as usize != mesh.positions.len() {
                    return Err(Error::invalid(format!(
                        "the result has {count} vertex points but the mesh has {} vertices",
                        mesh.positions.len()
                    )));
                }
                SurfacePoints::vertices(&mesh)
            }
        };
        if points.layout != maps.layout {
            return Err(Error::invalid(format!(
                "the mesh's points {:?} differ from the result's {:?}",
                points.layout, maps.layout
            )));
        }
        // Shadowing tables cost a quadrature each: compute one per distinct NDF, in parallel.
        let mut distinct: HashMap<Vec<u32>, usize> = HashMap::new();
        let mut ndfs = Vec::new();
        for &t in &points.map_index {
            let t = t as usize;
            if !maps.valid[t] {
                continue;
            }
            if let Some(ndf) = point_ndf(maps, t) {
                distinct.entry(ndf_key(&ndf)).or_insert_with(|| {
                    ndfs.push(ndf);
                    ndfs.len() - 1
                });
            }
        }
        let tables: Vec<ShadowTable> = ndfs.par_iter().map(ShadowTable::from_ndf).collect();
        let shadow = |ndf: &TabulatedNdf| {
            distinct
                .get(&ndf_key(ndf))
                .map(|&i| tables[i])
                .unwrap_or_else(|| ShadowTable::from_ndf(ndf))
        };
        let brdfs: Vec<Option<Microfacet>> = points
            .map_index
            .par_iter()
            .map(|&t| point_brdf(maps, t as usize, shadow))
            .collect::<Result<_>>()?;
        let mut materials = Vec::new();
        let material_of_point = brdfs
            .into_iter()
            .map(|b| match b {
                Some(m) => {
                    materials.push(m);
                    (materials.len() - 1) as u32
                }
                None => u32::MAX,
            })
            .collect();
        Ok(Relightable {
            mesh,
            points,
            materials,
            material_of_point,
        })
    }

    /// Renders the object at pose `object_to_world` under `lighting` with
    /// `samples_per_axis^2` (odd) samples per pixel; pixels whose centre ray misses the mesh
    /// are zero.
    pub fn render(
        &self,
        lighting: &Lighting,
        backend: &dyn TraceBackend,
        camera: &Camera,
        object_to_world: Mat4,
        samples_per_axis: u32,
    ) -> Result<RenderedImage> {
        self.render_with(
            Shading::Points,
            lighting,
            backend,
            camera,
            object_to_world,
            samples_per_axis,
        )
    }

    /// [`Self::render`] with the given shading: [`Shading::Points`] shades every point
    /// once and interpolates the radiance (fast; neighbouring points' highlights blend),
    /// [`Shading::Samples`] shades every pixel sample with the interpolated maps, as a
    /// renderer that reads them as textures does.
    pub fn render_with(
        &self,
        shading: Shading,
        lighting: &Lighting,
        backend: &dyn TraceBackend,
        camera: &Camera,
        object_to_world: Mat4,
        samples_per_axis: u32,
    ) -> Result<RenderedImage> {
        let surface = ShadedSurface {
            mesh: &self.mesh,
            points: &self.points,
            materials: &self.materials,
            material_of_point: &self.material_of_point,
            shading_normal_object: None,
        };
        let mut img = match shading {
            Shading::Points => {
                let radiance = shade_points(&surface, lighting, backend, camera, object_to_world)?;
                render_image(
                    &self.mesh,
                    &self.points,
                    &radiance,
                    camera,
                    object_to_world,
                    samples_per_axis,
                )?
            }
            Shading::Samples => render_shaded(
                &surface,
                lighting,
                backend,
                camera,
                object_to_world,
                samples_per_axis,
            )?,
        };
        for (r, &m) in img.radiance.iter_mut().zip(&img.mask) {
            if !m {
                *r = Vec3::ZERO;
            }
        }
        Ok(img)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A unit UV sphere whose `width x height` points all hold `set`'s material, rendered
    /// from +Z at `px x px` under `env` with `shading`.
    fn render_sphere(
        width: u32,
        height: u32,
        set: impl Fn(&mut MaterialMaps, usize),
        env: &Lighting,
        px: u32,
        shading: Shading,
    ) -> RenderedImage {
        let mut maps = MaterialMaps::new(PointLayout::Uv { width, height });
        for t in 0..maps.len() {
            maps.valid[t] = true;
            set(&mut maps, t);
        }
        let r = Relightable::from_maps(Mesh::uv_sphere(1.0, 16, 32), &maps).unwrap();
        let cam = Camera::look_at_pinhole(Vec3::new(0.0, 0.0, 5.0), Vec3::ZERO, px, px, 0.6);
        r.render_with(
            shading,
            env,
            &crate::integral::Prefiltered,
            &cam,
            Mat4::IDENTITY,
            1,
        )
        .unwrap()
    }

    #[test]
    fn lambertian_sphere_under_constant_light_renders_albedo_and_black_outside() {
        let env = Lighting::new(CubeMap::constant(16, Vec3::splat(2.0)));
        let set = |m: &mut MaterialMaps, t: usize| m.diffuse_albedo[t] = [0.5, 0.25, 0.125];
        // A Lambertian surface under constant radiance L reflects rho L everywhere it is
        // seen, whichever way it is shaded.
        for shading in [Shading::Points, Shading::Samples] {
            let img = render_sphere(32, 16, set, &env, 24, shading);
            for (px, m) in img.radiance.iter().zip(&img.mask) {
                if *m {
                    assert!(
                        (*px - Vec3::new(1.0, 0.5, 0.25)).abs().max_element() < 0.02,
                        "{shading:?}: {px}"
                    );
                } else {
                    assert_eq!(*px, Vec3::ZERO);
                }
            }
            assert!(img.mask.iter().any(|m| !m) && img.mask.iter().any(|m| *m));
        }
    }

    #[test]
    fn the_two_shadings_differ_on_a_glossy_sphere_and_cover_the_same_pixels() {
        // Per point, a sharp lobe is evaluated at the points' normals and the radiance
        // interpolated; per sample, at the interpolated normal. Under a studio map the two
        // must differ, or `Shading::Samples` is not what renders.
        let ndf = TabulatedNdf::ggx(0.05);
        let set = |m: &mut MaterialMaps, t: usize| {
            m.diffuse_albedo[t] = [0.1; 3];
            m.specular_albedo[t] = [3.0; 3];
            m.ndf[t] = ndf.samples;
            m.ndf_lambda_rad[t] = ndf.lambda_rad;
        };
        let env = Lighting::new(Procedural::Studio.to_cubemap(32));
        let render = |shading| render_sphere(16, 8, set, &env, 32, shading);
        let (points, samples) = (render(Shading::Points), render(Shading::Samples));
        assert_eq!(points.mask, samples.mask);
        let (mut diff, mut norm) = (0.0f64, 0.0f64);
        for (a, b) in points.radiance.iter().zip(&samples.radiance) {
            diff += (*a - *b).length_squared() as f64;
            norm += a.length_squared() as f64;
        }
        assert!(norm > 0.0);
        assert!((diff / norm).sqrt() > 0.01, "{}", (diff / norm).sqrt());
    }

    #[test]
    fn env_spec_parses_names_and_rejects_bad_sizes() {
        assert!(matches!(EnvSpec::parse("studio"), EnvSpec::Procedural(_)));
        assert!(matches!(EnvSpec::parse("x/y.exr"), EnvSpec::File(_)));
        assert!(EnvSpec::parse("sky").to_cubemap(12, 1.0).is_err());
        let missing = EnvSpec::parse("/nonexistent/env.exr").to_cubemap(8, 1.0);
        assert!(missing
            .unwrap_err()
            .to_string()
            .contains("/nonexistent/env.exr"));
        let c = EnvSpec::parse("constant:2").to_cubemap(4, 0.5).unwrap();
        assert!((c.data[0] - Vec3::ONE).abs().max_element() < 1e-6);
    }
}
