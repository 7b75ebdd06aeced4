//! Joint refinement of a point's NDF and diffuse albedo in the intensity domain (not in
//! the paper; run after each §4.1 solve).
//!
//! Under the current lighting `E`, each observation is linear in the diffuse albedo and
//! in the 32 samples of `Dbar = rho_s D`:
//!
//! `T(t) = rho_d E_irr(n_t) / pi + sum_k Dbar_k A_k(t)`,
//! `A_k(t) = sum_w hat_k(theta_h(w)) G F / (4 cos_o) E(w) dw`,
//!
//! so `(rho_d, Dbar)` follow from one non-negative least-squares solve with `Dbar`
//! monotonically decreasing (written as `Dbar_k = sum_{j >= k} u_j`, `u >= 0`). §4.1 works
//! on temporal gradients of the traces so that an inaccurate low-frequency lighting does
//! not bias the NDF; once the lighting is good, this fit uses every observation and no
//! finite-difference model of the lobe's motion, which the gradient form needs and which
//! is inexact when the object turns by several degrees between frames. It is solved in
//! luminance; the per-channel albedos come from §4.2 afterwards.
//!
//! `A_k` is integrated on a cube-map level whose texels are at most twice the spacing of
//! the hat functions in incoming directions (`2 lambda / 31`), and near the lobe's core on
//! a level whose texels are no wider than the current NDF's half width at half maximum
//! (within 16-128 texels per edge); the monotone constraint carries the shape between.

use crate::brdf::{specular_geometry, ShadowTable, FRESNEL_IOR};
use crate::cubemap::{luminance, CubeGeometry, CubeMap};
use crate::ndf::{TabulatedNdf, NDF_SAMPLES};
use crate::nnls::{nnls_normal, NormalEquations};
use glam::Vec3;

/// Finest level used for the `A_k` integrals.
pub const MAX_REFINE_N: usize = 128;
/// Coarsest level used for the `A_k` integrals.
pub const MIN_REFINE_N: usize = 16;

/// The lighting's luminance at the levels the refinement integrates on.
pub struct RefineLighting {
    levels: Vec<(CubeGeometry, Vec<f32>)>,
}

impl RefineLighting {
    /// Samples `env` (bilinearly) at every level from `MIN_REFINE_N` to `MAX_REFINE_N`.
    pub fn new(env: &CubeMap) -> RefineLighting {
        let mut levels = Vec::new();
        let mut n = MIN_REFINE_N;
        while n <= MAX_REFINE_N {
            let geo = CubeGeometry::new(n);
            let lum = geo
                .direction
                .iter()
                .map(|d| luminance(env.lookup(*d)))
                .collect();
            levels.push((geo, lum));
            n *= 2;
        }
        RefineLighting { levels }
    }

    /// The level whose texel edge is at most `spacing_rad` (the finest if none is).
    fn level_for(&self, spacing_rad: f32) -> &(CubeGeometry, Vec<f32>) {
        for l in &self.levels {
            if std::f32::consts::FRAC_PI_2 / l.0.n as f32 <= spacing_rad {
                return l;
            }
        }
        self.levels.last().expect("at least one level")
    }
}

/// One observation of one point.
#[derive(Clone, Copy, Debug)]
pub struct RefineObservation {
    pub normal_world: Vec3,
    pub view_world: Vec3,
    /// Observed luminance.
    pub observed: f32,
    /// `E_irr(n) / pi` (luminance).
    pub diffuse_trace: f32,
}

/// The result of one point's refinement.
#[derive(Clone, Copy, Debug)]
pub struct Refined {
    pub rho_d_lum: f32,
    /// `None` when the fit found no specular lobe (`Dbar = 0`).
    pub ndf: Option<TabulatedNdf>,
    pub rho_s_lum: f32,
}

/// `A_k(t)` for one observation (luminance). The footprint is integrated on the level
/// matched to the hat spacing; texels near the lobe's core (within eight times `core_rad`,
/// the current NDF's half width at half maximum) on children matched to the core.
pub fn design(
    light: &RefineLighting,
    n: Vec3,
    wo: Vec3,
    lambda_rad: f32,
    core_rad: f32,
    shadow: &ShadowTable,
) -> [f64; NDF_SAMPLES] {
    let mut a = [0.0f64; NDF_SAMPLES];
    let co = n.dot(wo);
    if co <= 1e-3 {
        return a;
    }
    let r = (2.0 * co * n - wo).normalize();
    // Texels up to twice the hat spacing: the monotone constraint carries the shape
    // between them.
    let spacing = 4.0 * lambda_rad / (NDF_SAMPLES - 1) as f32;
    let (geo, lum) = light.level_for(spacing);
    let (fgeo, flum) = light.level_for(core_rad.max(1e-3));
    let s = (fgeo.n / geo.n).max(1);
    let texel = std::f32::consts::FRAC_PI_2 / geo.n as f32;
    let cone = (2.0 * lambda_rad + 1.5 * texel).min(std::f32::consts::PI);
    let core_cos = (8.0 * core_rad + 1.5 * texel)
        .min(std::f32::consts::PI)
        .cos();
    let mut add = |wi: Vec3, dw: f32, e: f32| {
        if let Some((th, gf)) = specular_geometry(shadow, n, wi, wo, FRESNEL_IOR) {
            if let Some((j, f)) = TabulatedNdf::hat_weights(lambda_rad, th) {
                let c = (gf * dw * e) as f64;
                a[j] += c * (1.0 - f) as f64;
                a[j + 1] += c * f as f64;
            }
        }
    };
    let nn = geo.n;
    geo.for_each_in_cone(r, cone, |k| {
        let wi = geo.direction[k];
        if s > 1 && wi.dot(r) >= core_cos {
            let face = k / (nn * nn);
            let j = (k / nn) % nn;
            let i = k % nn;
            let fnn = nn * s;
            for b in 0..s {
                for c in 0..s {
                    let f = face * fnn * fnn + (j * s + b) * fnn + (i * s + c);
                    add(fgeo.direction[f], fgeo.solid_angle_sr[f], flum[f]);
                }
            }
        } else {
            add(wi, geo.solid_angle_sr[k], lum[k]);
        }
    });
    a
}

/// Fits `(rho_d, Dbar)` to one point's observations.
pub fn refine_point(
    obs: &[RefineObservation],
    light: &RefineLighting,
    lambda_rad: f32,
    core_rad: f32,
    shadow: &ShadowTable,
) -> Option<Refined> {
    const NV: usize = NDF_SAMPLES + 1;
    let mut eq = NormalEquations::new(NV);
    let mut row = [0.0f64; NV];
    for o in obs {
        let a = design(
            light,
            o.normal_world,
            o.view_world,
            lambda_rad,
            core_rad,
            shadow,
        );
        row[0] = o.diffuse_trace as f64;
        // u-columns: Dbar_k = sum_{j >= k} u_j, so column j of u is sum_{k <= j} a_k.
        let mut acc = 0.0f64;
        for j in 0..NDF_SAMPLES {
            acc += a[j];
            row[1 + j] = acc;
        }
        eq.add_row(&row, o.observed as f64, 1.0);
    }
    if obs.len() < 4 {
        return None;
    }
    // A tiny ridge keeps the normal equations definite where a hat gets no texel.
    for i in 0..NV {
        let d = eq.ata[i * NV + i];
        eq.ata[i * NV + i] = d + 1e-9 * d.max(1e-30);
    }
    let x = nnls_normal(&eq.ata, &eq.atb, NV);
    let mut ndf = TabulatedNdf {
        lambda_rad,
        samples: [0.0; NDF_SAMPLES],
    };
    let mut acc = 0.0f64;
    for k in (0..NDF_SAMPLES).rev() {
        acc += x[1 + k].max(0.0);
        ndf.samples[k] = acc as f32;
    }
    let rho = ndf.normalize();
    Some(Refined {
        rho_d_lum: x[0].max(0.0) as f32,
        ndf: rho.map(|_| ndf),
        rho_s_lum: rho.unwrap_or(0.0),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::brdf::Microfacet;
    use crate::envmap::Procedural;
    use crate::integral::{BruteForce, Lighting};

    #[test]
    fn recovers_ndf_and_diffuse_albedo_from_exact_traces() {
        // A point of a sphere turning about two axes under the studio map; observations
        // from the brute-force reference, the fit must give back D and rho_d.
        let env_map = Procedural::Studio.to_cubemap(64);
        let env = Lighting::new(env_map.clone());
        let truth = TabulatedNdf::ggx(0.12);
        let lambda = truth.lambda_rad;
        let brdf = Microfacet::new(Vec3::splat(0.3), Vec3::splat(6.0), truth);
        let light = RefineLighting::new(&env_map);
        let wo = Vec3::Z;
        let n0 = Vec3::new(0.2, 0.3, 1.0).normalize();
        let mut obs = Vec::new();
        for t in 0..240 {
            let a = t as f32 * 0.05;
            let rot = glam::Mat3::from_axis_angle(Vec3::X, a.sin() * 1.2)
                * glam::Mat3::from_axis_angle(Vec3::Y, a * 0.7);
            let n = rot * n0;
            if n.dot(wo) < 0.2 {
                continue;
            }
            obs.push(RefineObservation {
                normal_world: n,
                view_world: wo,
                observed: luminance(BruteForce::eval_one(&env, &brdf, n, wo)),
                diffuse_trace: luminance(env.irradiance(n)) / std::f32::consts::PI,
            });
        }
        let fit = refine_point(&obs, &light, lambda, truth.half_max_rad(), &brdf.shadow).unwrap();
        let got = fit.ndf.unwrap();
        let (mut num, mut den) = (0.0f64, 0.0f64);
        for i in 0..200 {
            let t = (i as f32 + 0.5) / 200.0 * lambda;
            let w = (t.sin() * t.cos()) as f64;
            num += w * ((got.eval(t) - truth.eval(t)) as f64).powi(2);
            den += w * (truth.eval(t) as f64).powi(2);
        }
        let err = (num / den).sqrt();
        assert!(err < 0.15, "NDF relative error {err}");
        assert!(
            (fit.rho_d_lum - 0.3).abs() < 0.03,
            "rho_d {}",
            fit.rho_d_lum
        );
        assert!((fit.rho_s_lum - 6.0).abs() < 0.6, "rho_s {}", fit.rho_s_lum);
    }
}
