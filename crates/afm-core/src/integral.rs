//! The trace integral of eq. 6, `L(x, t) = sum_texels f_r E (n . w) dw`, for many
//! point-frames at once, behind one [`TraceBackend`] trait with two CPU implementations:
//!
//! * [`BruteForce`]: every texel of the finest cube map at its centre, and a lobe core
//!   narrower than those texels on children of the texels near it ([`core_split`]);
//! * [`Prefiltered`]: the diffuse term from a prefiltered irradiance cube map, and the
//!   specular term summed only over the NDF's footprint on the pyramid level whose texels
//!   match the lobe's width; a core narrower than the finest texels is integrated on
//!   children of the texels near it ([`subdivided_texel`]), as the lighting kernel of
//!   §4.3 integrates it, so the trace of a sharp lobe does not depend on where its mirror
//!   direction falls between texel centres.
//!
//! `afm-gpu` implements the same trait with WGSL compute shaders; the shared test suite
//! (`tests/` and `afm-gpu`'s tests) holds every backend to the brute-force reference.

#[cfg(doc)]
use crate::brdf::specular_geometry;
use crate::brdf::{fresnel_dielectric, Microfacet, ShadowTable, FRESNEL_IOR};
use crate::cubemap::{CubeGeometry, CubeMap};
use glam::Vec3;
use rayon::prelude::*;
use std::f32::consts::FRAC_1_PI;

/// One point-frame to evaluate: the world-space normal and the unit direction towards
/// the camera, and the index of the point's BRDF in the material slice.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TraceQuery {
    pub normal_world: Vec3,
    pub view_world: Vec3,
    pub material: u32,
}

/// Evaluates outgoing radiance for many point-frames under one environment.
pub trait TraceBackend: Send + Sync {
    /// A short name for logs and `result.json` (`"cpu-brute"`, `"cpu"`, `"gpu:<adapter>"`).
    fn name(&self) -> String;

    /// Outgoing radiance (eq. 6) of each query under `env`, with `materials[q.material]`.
    fn radiance(
        &self,
        env: &Lighting,
        materials: &[Microfacet],
        queries: &[TraceQuery],
    ) -> crate::Result<Vec<Vec3>>;
}

/// An environment prepared for evaluation: the finest map, its geometry, its dyadic
/// pyramid (with geometry per level) and the prefiltered diffuse irradiance.
#[derive(Clone, Debug)]
pub struct Lighting {
    /// Level 0 is the finest map; level `l` has `n >> l` texels per edge.
    pub levels: Vec<CubeMap>,
    pub geometry: Vec<CubeGeometry>,
    /// `E_d(n) = integral E(w) max(0, n . w) dw` sampled on a cube map.
    pub irradiance: CubeMap,
}

/// Edge length of the prefiltered irradiance map: irradiance is smooth (a cosine
/// convolution), so 32 texels per edge with bilinear lookups are accurate to well below 1%.
pub const IRRADIANCE_N: usize = 32;

/// The pyramid level used as the source when prefiltering irradiance (n = 16 unless the
/// map is coarser).
const IRRADIANCE_SOURCE_N: usize = 16;

impl Lighting {
    /// Prepares `env` (its `n` must be a power of two).
    pub fn new(env: CubeMap) -> Lighting {
        assert!(
            env.n.is_power_of_two(),
            "cube map size must be a power of two"
        );
        let mut levels = vec![env];
        while levels.last().unwrap().n > 1 {
            let next = levels.last().unwrap().downsample();
            levels.push(next);
        }
        let geometry: Vec<CubeGeometry> = levels.iter().map(|l| CubeGeometry::new(l.n)).collect();
        let src = levels
            .iter()
            .position(|l| l.n <= IRRADIANCE_SOURCE_N)
            .unwrap_or(levels.len() - 1);
        let irradiance = irradiance_map(&levels[src], &geometry[src], IRRADIANCE_N);
        Lighting {
            levels,
            geometry,
            irradiance,
        }
    }

    /// The finest map.
    pub fn finest(&self) -> &CubeMap {
        &self.levels[0]
    }

    /// Diffuse irradiance `integral E max(0, n . w) dw` around `normal_world`.
    #[inline]
    pub fn irradiance(&self, normal_world: Vec3) -> Vec3 {
        self.irradiance.lookup(normal_world)
    }

    /// The coarsest pyramid level whose texels resolve a lobe feature of angular size
    /// `width_rad`: texel edge (about `pi / (2 n)`) at most `width / 2`, so the feature
    /// spans at least ~4 texels across in incoming directions (where lobes are twice as
    /// wide as in half-vector space). Never coarser than 16 texels per edge, so that the
    /// horizon, which clips rough lobes, is resolved to about 0.1 rad.
    pub fn level_for_lambda(&self, width_rad: f32) -> usize {
        let needed_n = (std::f32::consts::PI / width_rad.max(1e-4)).ceil() as usize;
        let mut level = 0;
        for (l, map) in self.levels.iter().enumerate() {
            if map.n >= needed_n.max(16) {
                level = l;
            }
        }
        level
    }
}

/// Brute-force irradiance map: every target texel sums the whole source map.
pub fn irradiance_map(src: &CubeMap, src_geo: &CubeGeometry, n: usize) -> CubeMap {
    let weighted: Vec<(Vec3, Vec3)> = src_geo
        .direction
        .iter()
        .zip(&src.data)
        .zip(&src_geo.solid_angle_sr)
        .map(|((d, e), w)| (*d, *e * *w))
        .collect();
    CubeMap::from_fn(n, |nrm| {
        weighted
            .iter()
            .map(|(d, ew)| *ew * nrm.dot(*d).max(0.0))
            .sum()
    })
}

/// Reference backend: every texel of the finest level for every query, at its centre,
/// except where the lobe's core is narrower than those texels ([`core_split`] above 1):
/// the texels within `4 a + 1.5` texels of the mirror direction (`a` the half-energy
/// angle) are then integrated on children under the map's bilinear interpolation
/// ([`texel_children`]), as [`Prefiltered`] and the lighting kernel of §4.3 integrate
/// them, so a sharp lobe's trace does not alias with where the mirror direction falls
/// between texel centres. The white-furnace test of a sharp lobe holds both to an
/// independent quadrature.
#[derive(Clone, Copy, Debug, Default)]
pub struct BruteForce;

impl BruteForce {
    /// Outgoing radiance of one query.
    pub fn eval_one(env: &Lighting, brdf: &Microfacet, n: Vec3, wo: Vec3) -> Vec3 {
        let map = env.finest();
        let geo = &env.geometry[0];
        let co = n.dot(wo);
        if co <= 0.0 {
            return Vec3::ZERO;
        }
        let texel = std::f32::consts::FRAC_PI_2 / map.n as f32;
        let split = core_split(texel, brdf.half_energy_rad);
        let r = (2.0 * co * n - wo).normalize();
        let cos_core = if split > 1 {
            (4.0 * brdf.half_energy_rad + 1.5 * texel)
                .min(std::f32::consts::PI)
                .cos()
        } else {
            2.0 // no texel is split
        };
        let mut acc = Vec3::ZERO;
        for k in 0..map.len() {
            let wi = geo.direction[k];
            if wi.dot(r) >= cos_core {
                let mut texel_acc = Vec3::ZERO;
                texel_children(map.n, k, split, |wc, step, inv_len| {
                    if n.dot(wc) > 0.0 {
                        let dw = step * step * inv_len * inv_len * inv_len;
                        texel_acc += brdf.eval_cos(n, wc, wo) * map.lookup(wc) * dw;
                    }
                });
                acc += texel_acc;
                continue;
            }
            if n.dot(wi) <= 0.0 {
                continue;
            }
            acc += brdf.eval_cos(n, wi, wo) * map.data[k] * geo.solid_angle_sr[k];
        }
        acc
    }
}

impl TraceBackend for BruteForce {
    fn name(&self) -> String {
        "cpu-brute".into()
    }

    fn radiance(
        &self,
        env: &Lighting,
        materials: &[Microfacet],
        queries: &[TraceQuery],
    ) -> crate::Result<Vec<Vec3>> {
        eval_queries(env, materials, queries, Self::eval_one)
    }
}

/// Fast CPU backend (see the module docs).
#[derive(Clone, Copy, Debug, Default)]
pub struct Prefiltered;

impl Prefiltered {
    /// Specular radiance without `rho_s`: `sum_w f_s cos E dw` over the lobe's footprint.
    ///
    /// Microfacet lobes have a narrow core and (for GGX) long tails, so one pyramid level
    /// cannot serve both: the footprint (incoming directions within `2 lambda` of the
    /// mirror direction) is enumerated on a coarse level matched to `lambda`, and every
    /// coarse texel whose centre lies within `2 core + 1 coarse texel` of the mirror
    /// direction is replaced by its children on a fine level matched to the core width.
    /// Coarse texels partition the sphere and so do their children, so the sum covers the
    /// footprint exactly once.
    pub fn specular_one(env: &Lighting, brdf: &Microfacet, n: Vec3, wo: Vec3) -> Vec3 {
        let co = n.dot(wo);
        if co <= 1e-4 {
            return Vec3::ZERO;
        }
        let lambda = brdf.ndf.lambda_rad;
        let core = brdf.core_rad.min(lambda);
        // Towards grazing views the lobe is squeezed by about cos(theta_o) across the
        // plane of incidence in incoming directions, so resolve it on finer levels.
        let squeeze = co.max(0.15);
        let coarse = env.level_for_lambda(lambda * squeeze);
        let fine = env.level_for_lambda(core * squeeze).min(coarse);
        let cmap = &env.levels[coarse];
        let cgeo = &env.geometry[coarse];
        let fmap = &env.levels[fine];
        let fgeo = &env.geometry[fine];
        let factor = cmap.n.max(1);
        let factor = fmap.n / factor;
        let r = (2.0 * co * n - wo).normalize();
        let ctexel = std::f32::consts::FRAC_PI_2 / cmap.n as f32;
        // `w_i` is `w_o` turned half a turn about `h`, and `r` the same about `n`: the two
        // half turns compose to a rotation by `2 theta_h`, so half vectors with non-zero
        // `D` (within the support of n) give incoming directions within twice the support
        // of r; a texel diagonal more keeps texels whose centre is just outside.
        let cone = (2.0 * brdf.support_rad + 1.5 * ctexel).min(std::f32::consts::PI);
        let cos_inner = if factor > 1 {
            (2.0 * core + 1.5 * ctexel).min(std::f32::consts::PI).cos()
        } else {
            2.0 // never descend when both levels are the same
        };
        // Where even the fine level's texels are wider than the core, texel centres alias
        // the lobe (a core between centres is missed, one on a centre counts a whole
        // texel): texels near the core are integrated on children, under the bilinear
        // interpolation of the fine level, as the lighting kernel integrates them.
        let half = brdf.half_energy_rad;
        let ftexel = std::f32::consts::FRAC_PI_2 / fmap.n as f32;
        let split = core_split(ftexel, half);
        let cos_core = if split > 1 {
            (4.0 * half + 1.5 * ftexel).min(std::f32::consts::PI).cos()
        } else {
            2.0
        };
        let lobe = FastLobe::new(brdf, n, wo);
        let weight = |wi: Vec3| lobe.weight(wi);
        let fine_texel = |kf: usize| -> Vec3 {
            let wi = fgeo.direction[kf];
            if wi.dot(r) >= cos_core {
                subdivided_texel(fmap, kf, split, weight)
            } else {
                let w = weight(wi);
                if w > 0.0 {
                    fmap.data[kf] * (w * fgeo.solid_angle_sr[kf])
                } else {
                    Vec3::ZERO
                }
            }
        };
        let mut acc = Vec3::ZERO;
        let cn = cmap.n;
        cgeo.for_each_in_cone(r, cone, |k| {
            let wi = cgeo.direction[k];
            if factor == 1 {
                // One level serves both: the coarse texel is the fine one.
                acc += fine_texel(k);
            } else if wi.dot(r) >= cos_inner {
                let face = k / (cn * cn);
                let j = (k / cn) % cn;
                let i = k % cn;
                for b in 0..factor {
                    for a in 0..factor {
                        acc += fine_texel(fmap.index(face, i * factor + a, j * factor + b));
                    }
                }
            } else {
                let w = weight(wi);
                if w > 0.0 {
                    acc += cmap.data[k] * (w * cgeo.solid_angle_sr[k]);
                }
            }
        });
        acc
    }

    /// Outgoing radiance of one query.
    pub fn eval_one(env: &Lighting, brdf: &Microfacet, n: Vec3, wo: Vec3) -> Vec3 {
        if n.dot(wo) <= 0.0 {
            return Vec3::ZERO;
        }
        let diffuse = brdf.rho_d * FRAC_1_PI * env.irradiance(n);
        if brdf.rho_s == Vec3::ZERO {
            return diffuse;
        }
        diffuse + brdf.rho_s * Self::specular_one(env, brdf, n, wo)
    }
}

/// Most children per texel edge of the sub-texel integration of a lobe's core.
pub const MAX_CORE_SPLIT: usize = 4;

/// Children per texel edge that resolve a lobe whose NDF holds half its projected energy
/// within `half_energy_rad` ([`Microfacet::half_energy_rad`]) on texels `texel_rad` wide
/// (a power of two, at most [`MAX_CORE_SPLIT`]); 1 where the texels already do. An
/// incoming-direction lobe is about twice as wide as its NDF, so children no wider than
/// that angle give its core about four across (fewer where the cap binds: below a quarter
/// of the texel, sharper than any synthetic material here; the cap bounds the cost of the
/// recovered lobes' spikes).
#[inline]
pub fn core_split(texel_rad: f32, half_energy_rad: f32) -> usize {
    let s = (texel_rad / half_energy_rad.max(1e-4)).ceil().max(1.0) as usize;
    s.next_power_of_two().min(MAX_CORE_SPLIT)
}

/// The `split x split` children of texel `k` of a cube map with `n` texels per edge, in
/// row order: `f(w, step, inv_len)` with each child's unit centre direction `w`, its edge
/// `step` in face-plane coordinates and `1 / |d|` of its unnormalised direction, so that
/// its solid angle from the face plane's area element is `step^2 inv_len^3` (`ds dt /
/// r^3`, exact to second order in the child's size; the callers form that product
/// themselves, in one order with their other factors).
#[inline]
pub fn texel_children(n: usize, k: usize, split: usize, mut f: impl FnMut(Vec3, f32, f32)) {
    let face = k / (n * n);
    let j = (k / n) % n;
    let i = k % n;
    let step = 2.0 / (n * split) as f32;
    for b in 0..split {
        let t = ((j * split + b) as f32 + 0.5) * step - 1.0;
        for a in 0..split {
            let s = ((i * split + a) as f32 + 0.5) * step - 1.0;
            let d = crate::cubemap::face_to_direction(face, s, t);
            let inv_len = d.length().recip();
            f(d * inv_len, step, inv_len);
        }
    }
}

/// `integral over texel k of weight(wi) E(wi) dwi` on `split x split` children of texel
/// `k` of `map` ([`texel_children`]), with `E` the map's bilinear interpolation
/// ([`CubeMap::lookup`]).
pub fn subdivided_texel(
    map: &CubeMap,
    k: usize,
    split: usize,
    weight: impl Fn(Vec3) -> f32,
) -> Vec3 {
    let mut acc = Vec3::ZERO;
    texel_children(map.n, k, split, |wi, step, inv_len| {
        let w = weight(wi);
        if w > 0.0 {
            acc += map.lookup(wi) * (w * step * step * inv_len * inv_len * inv_len);
        }
    });
    acc
}

/// `acos` to about 7e-5 rad (Abramowitz and Stegun 4.4.45), several times cheaper than
/// the libm call; the fast path's texel loops spend most of their time here otherwise.
#[inline]
pub fn fast_acos(x: f32) -> f32 {
    let x = x.clamp(-1.0, 1.0);
    let a = x.abs();
    let r =
        (1.0 - a).sqrt() * (1.570_728_8 + a * (-0.212_114_4 + a * (0.074_261 - 0.018_729_3 * a)));
    if x >= 0.0 {
        r
    } else {
        std::f32::consts::PI - r
    }
}

/// [`specular_geometry`] for one `(n, wo)` with its per-query factors hoisted and texels
/// beyond the footprint `lambda` rejected before the arc cosine and the Fresnel term: the
/// hot loop of every footprint integral (the refinement's design, the lighting kernel, eq.
/// 10 through [`LobeGeometry::eval`], equal to [`specular_geometry`] to rounding; the fast
/// path's [`FastLobe`] with [`fast_acos`]).
#[derive(Clone, Copy)]
pub struct LobeGeometry<'a> {
    shadow: &'a ShadowTable,
    n: Vec3,
    wo: Vec3,
    cos_lambda: f32,
    outer: f32,
}

impl<'a> LobeGeometry<'a> {
    /// `None` where the view is at or below the horizon (`n . wo <= 1e-4`).
    pub fn new(shadow: &'a ShadowTable, n: Vec3, wo: Vec3, lambda_rad: f32) -> Option<Self> {
        let co = n.dot(wo);
        if co <= 1e-4 {
            return None;
        }
        Some(LobeGeometry {
            shadow,
            n,
            wo,
            cos_lambda: lambda_rad.min(std::f32::consts::PI).cos(),
            outer: shadow.eval_cos(co) / (4.0 * co),
        })
    }

    /// `(theta_h, G'(i) G'(o) F / (4 cos_o))` for incoming `wi`, as [`specular_geometry`]
    /// gives it; `None` below the horizon or where `theta_h > lambda`.
    #[inline]
    pub fn eval(&self, wi: Vec3) -> Option<(f32, f32)> {
        let (ci, ch, ci_h) = self.half_vector(wi)?;
        let f = fresnel_dielectric(ci_h, FRESNEL_IOR);
        Some((
            ch.clamp(-1.0, 1.0).acos(),
            f * self.shadow.eval_cos(ci) * self.outer,
        ))
    }

    /// `(n . wi, n . h, wi . h)`, or `None` below the horizon or beyond the footprint.
    #[inline(always)]
    fn half_vector(&self, wi: Vec3) -> Option<(f32, f32, f32)> {
        let ci = self.n.dot(wi);
        if ci <= 0.0 {
            return None;
        }
        let hv = wi + self.wo;
        let len2 = hv.length_squared();
        if len2 < 1e-12 {
            return None;
        }
        let inv = len2.sqrt().recip();
        let ch = self.n.dot(hv) * inv;
        if ch < self.cos_lambda {
            return None;
        }
        Some((ci, ch, wi.dot(hv) * inv))
    }
}

/// The specular integrand of one query: [`LobeGeometry`] times the NDF.
struct FastLobe<'a> {
    ndf: &'a crate::ndf::TabulatedNdf,
    geometry: Option<LobeGeometry<'a>>,
}

impl<'a> FastLobe<'a> {
    fn new(brdf: &'a Microfacet, n: Vec3, wo: Vec3) -> Self {
        FastLobe {
            ndf: &brdf.ndf,
            geometry: LobeGeometry::new(&brdf.shadow, n, wo, brdf.ndf.lambda_rad),
        }
    }

    #[inline]
    fn weight(&self, wi: Vec3) -> f32 {
        let Some(g) = &self.geometry else {
            return 0.0;
        };
        let Some((ci, ch, ci_h)) = g.half_vector(wi) else {
            return 0.0;
        };
        let d = self.ndf.eval(fast_acos(ch));
        if d <= 0.0 {
            return 0.0;
        }
        let f = fresnel_dielectric(ci_h, FRESNEL_IOR);
        d * f * g.shadow.eval_cos_fast(ci) * g.outer
    }
}

impl TraceBackend for Prefiltered {
    fn name(&self) -> String {
        "cpu".into()
    }

    fn radiance(
        &self,
        env: &Lighting,
        materials: &[Microfacet],
        queries: &[TraceQuery],
    ) -> crate::Result<Vec<Vec3>> {
        eval_queries(env, materials, queries, Self::eval_one)
    }
}

/// Evaluates every query in parallel with a per-query evaluator, after checking that each
/// names an existing material (shared by the CPU backends).
fn eval_queries(
    env: &Lighting,
    materials: &[Microfacet],
    queries: &[TraceQuery],
    eval: fn(&Lighting, &Microfacet, Vec3, Vec3) -> Vec3,
) -> crate::Result<Vec<Vec3>> {
    check_queries(materials, queries)?;
    Ok(queries
        .par_iter()
        .map(|q| {
            eval(
                env,
                &materials[q.material as usize],
                q.normal_world,
                q.view_world,
            )
        })
        .collect())
}

fn check_queries(materials: &[Microfacet], queries: &[TraceQuery]) -> crate::Result<()> {
    if let Some(q) = queries
        .iter()
        .find(|q| q.material as usize >= materials.len())
    {
        return Err(crate::Error::invalid(format!(
            "trace query names material {} but only {} materials were given",
            q.material,
            materials.len()
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ndf::TabulatedNdf;

    fn rng(seed: &mut u64) -> f32 {
        *seed ^= *seed << 13;
        *seed ^= *seed >> 7;
        *seed ^= *seed << 17;
        (*seed >> 11) as f32 / (1u64 << 53) as f32
    }

    fn unit(seed: &mut u64) -> Vec3 {
        loop {
            let v = Vec3::new(rng(seed), rng(seed), rng(seed)) * 2.0 - 1.0;
            let l = v.length();
            if l > 0.1 && l <= 1.0 {
                return v / l;
            }
        }
    }

    /// A lighting environment with sharp-edged lights and a smooth sky, band-limited
    /// enough for a 64-texel map.
    fn test_env(n: usize) -> CubeMap {
        CubeMap::from_fn_supersampled(n, 4, |d| {
            let sky = Vec3::new(0.3, 0.4, 0.6) * (0.5 + 0.5 * d.y.max(0.0));
            let ground = Vec3::new(0.2, 0.15, 0.1) * (d.y < 0.0) as u8 as f32;
            let window = if d.x > 0.6 && d.y.abs() < 0.3 && d.z.abs() < 0.4 {
                Vec3::splat(8.0)
            } else {
                Vec3::ZERO
            };
            sky + ground + window
        })
    }

    #[test]
    fn lambertian_sphere_under_constant_environment_has_radiance_rho_d_times_e() {
        // Irradiance from a constant environment E is pi E, so L = rho_d E exactly.
        let e = Vec3::new(0.7, 1.3, 2.1);
        let env = Lighting::new(CubeMap::constant(32, e));
        let rho = Vec3::new(0.2, 0.5, 0.8);
        let mats = [Microfacet::lambertian(rho)];
        let mut seed = 3;
        let queries: Vec<TraceQuery> = (0..200)
            .map(|_| {
                let n = unit(&mut seed);
                let mut v = unit(&mut seed);
                if v.dot(n) < 0.05 {
                    v = (v + n * 2.0).normalize();
                }
                TraceQuery {
                    normal_world: n,
                    view_world: v,
                    material: 0,
                }
            })
            .collect();
        for backend in [&BruteForce as &dyn TraceBackend, &Prefiltered] {
            let out = backend.radiance(&env, &mats, &queries).unwrap();
            for l in out {
                assert!(
                    (l - rho * e).abs().max_element() < 2e-3 * (rho * e).max_element(),
                    "{}: {l} vs {}",
                    backend.name(),
                    rho * e
                );
            }
        }
    }

    #[test]
    fn white_furnace_rough_sphere_conserves_energy() {
        // Under a constant white environment of radiance 1, L equals the directional
        // albedo, which is at most rho_d + rho_s <= 1 and at least rho_d.
        let env = Lighting::new(CubeMap::constant(64, Vec3::ONE));
        let mats = [Microfacet::new(
            Vec3::splat(0.5),
            Vec3::splat(0.5),
            TabulatedNdf::ggx(0.4),
        )];
        let n = Vec3::Y;
        for theta in [0.0f32, 0.6, 1.2] {
            let v = Vec3::new(theta.sin(), theta.cos(), 0.0);
            let q = [TraceQuery {
                normal_world: n,
                view_world: v,
                material: 0,
            }];
            for backend in [&BruteForce as &dyn TraceBackend, &Prefiltered] {
                let l = backend.radiance(&env, &mats, &q).unwrap()[0];
                assert!(l.max_element() <= 1.0 + 1e-3, "{}: {l}", backend.name());
                assert!(l.min_element() >= 0.5 * 0.99, "{}: {l}", backend.name());
            }
            // And it matches the directional albedo by independent quadrature.
            let wo_local = Vec3::new(theta.sin(), 0.0, theta.cos());
            let albedo = crate::brdf::directional_albedo(&mats[0], wo_local, 400, 256);
            let l = BruteForce::eval_one(&env, &mats[0], n, v);
            assert!((l - albedo).abs().max_element() < 5e-3, "{l} vs {albedo}");
        }
    }

    #[test]
    fn a_lobe_narrower_than_the_texels_keeps_its_energy_wherever_it_falls() {
        // A GGX 0.03 lobe on a 16-texel map (texels about 0.1 rad, three times the angle
        // holding half its energy) under a constant white environment: the radiance is the
        // directional albedo (independent quadrature) wherever the mirror direction falls
        // between texel centres. Summing texel centres alone, it was up to 47% off as the
        // lobe moved across a texel; `BruteForce` the same.
        let env = Lighting::new(CubeMap::constant(16, Vec3::ONE));
        let brdf = Microfacet::new(Vec3::ZERO, Vec3::ONE, TabulatedNdf::ggx(0.03));
        assert!(core_split(std::f32::consts::FRAC_PI_2 / 16.0, brdf.half_energy_rad) > 1);
        let mut seed = 23u64;
        for theta in [0.0f32, 0.6] {
            let wo_local = Vec3::new(theta.sin(), 0.0, theta.cos());
            let albedo = crate::brdf::directional_albedo(&brdf, wo_local, 1000, 1024).x;
            let mut worst = 0.0f32;
            for _ in 0..200 {
                let n = unit(&mut seed);
                let (t, _) = crate::cubemap::tangent_frame(n);
                let v = n * theta.cos() + t * theta.sin();
                let l = Prefiltered::specular_one(&env, &brdf, n, v).x;
                worst = worst.max((l / albedo - 1.0).abs());
                // The reference integrates the core on children too.
                let b = BruteForce::eval_one(&env, &brdf, n, v).x;
                worst = worst.max((b / albedo - 1.0).abs());
            }
            assert!(
                worst < 0.02,
                "theta_o {theta}: worst {worst} (albedo {albedo})"
            );
        }
    }

    #[test]
    fn brute_force_and_the_fast_path_integrate_sharp_lobes_over_edges_alike() {
        // GGX 0.02-0.05 on a 16-texel map with a hard-edged window: both split the texels
        // near the core into the same children under the same bilinear interpolation, so
        // they differ only by the fast path's arc cosine (7e-5 rad) and its irradiance map
        // (no diffuse term here).
        let env = Lighting::new(test_env(16));
        let mut seed = 5u64;
        let mut worst = 0.0f32;
        for alpha in [0.02f32, 0.03, 0.05] {
            let brdf = Microfacet::new(Vec3::ZERO, Vec3::ONE, TabulatedNdf::ggx(alpha));
            assert!(core_split(std::f32::consts::FRAC_PI_2 / 16.0, brdf.half_energy_rad) > 1);
            for _ in 0..300 {
                let n = unit(&mut seed);
                let mut v = unit(&mut seed);
                if v.dot(n) < 0.1 {
                    v = (v + n * 1.5).normalize();
                }
                let a = BruteForce::eval_one(&env, &brdf, n, v).x;
                let b = Prefiltered::specular_one(&env, &brdf, n, v).x;
                worst = worst.max((a - b).abs() / (a + 1e-3));
            }
        }
        // Measured 8e-4; with the reference summing texel centres it is off by factors
        // (a core between centres is missed).
        assert!(worst < 3e-3, "worst relative difference {worst}");
    }

    #[test]
    fn fast_path_agrees_with_brute_force_on_random_configurations() {
        // Stated tolerance, relative to the brute-force radiance (plus 1e-3 absolute), for
        // lobes of roughness 0.08-0.57 at any view on a 64-texel map: 1% on average and
        // 5% at worst (rough lobes at grazing views, clipped by the horizon).
        let env = Lighting::new(test_env(64));
        let mut seed = 11u64;
        let mats: Vec<Microfacet> = (0..8)
            .map(|k| {
                let alpha = 0.08 + 0.07 * k as f32;
                let ndf = if k % 2 == 0 {
                    TabulatedNdf::ggx(alpha)
                } else {
                    TabulatedNdf::beckmann(alpha)
                };
                Microfacet::new(
                    Vec3::new(rng(&mut seed), rng(&mut seed), rng(&mut seed)) * 0.5,
                    Vec3::new(1.0, 2.0, 4.0) * (1.0 + 3.0 * rng(&mut seed)),
                    ndf,
                )
            })
            .collect();
        let queries: Vec<TraceQuery> = (0..400)
            .map(|i| {
                let n = unit(&mut seed);
                let mut v = unit(&mut seed);
                if v.dot(n) < 0.1 {
                    v = (v + n * 1.5).normalize();
                }
                TraceQuery {
                    normal_world: n,
                    view_world: v,
                    material: (i % mats.len()) as u32,
                }
            })
            .collect();
        let a = BruteForce.radiance(&env, &mats, &queries).unwrap();
        let b = Prefiltered.radiance(&env, &mats, &queries).unwrap();
        let mut worst = 0.0f32;
        let mut mean = 0.0f32;
        for (x, y) in a.iter().zip(&b) {
            let err = (*x - *y).abs().max_element() / (x.max_element() + 1e-3);
            worst = worst.max(err);
            mean += err / a.len() as f32;
        }
        assert!(mean < 0.01, "mean relative difference {mean}");
        assert!(worst < 0.05, "worst relative difference {worst}");
    }
}
