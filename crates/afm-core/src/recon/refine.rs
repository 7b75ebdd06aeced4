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

use crate::brdf::ShadowTable;
use crate::cubemap::{luminance, CubeGeometry, CubeMap};
use crate::integral::LobeGeometry;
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
    /// The lobe is the analytic shape [`best_parametric`] found, which fitted the trace
    /// within the tolerance of the tabulated fit.
    pub parametric: bool,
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
    let Some(lobe) = LobeGeometry::new(shadow, n, wo, lambda_rad) else {
        return a;
    };
    let mut add = |wi: Vec3, dw: f32, e: f32| {
        if let Some((th, gf)) = lobe.eval(wi) {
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
    refine_point_pooled(obs, &[], light, lambda_rad, core_rad, shadow, 0.0, 0.0)
}

/// A neighbour's observation lent to a point's fit: its luminance with the neighbour's
/// own diffuse reflection removed, so that it informs only `Dbar`, and its weight.
#[derive(Clone, Copy, Debug)]
pub struct PooledObservation {
    pub normal_world: Vec3,
    pub view_world: Vec3,
    /// Observed luminance minus the neighbour's current diffuse prediction.
    pub specular_observed: f32,
    pub weight: f32,
}

/// [`refine_point`] with neighbours' observations added to the least-squares fit of
/// `Dbar` (they do not inform the point's diffuse albedo).
pub fn refine_point_pooled(
    obs: &[RefineObservation],
    pooled: &[PooledObservation],
    light: &RefineLighting,
    lambda_rad: f32,
    core_rad: f32,
    shadow: &ShadowTable,
    smoothness: f32,
    parametric_tolerance: f32,
) -> Option<Refined> {
    const NV: usize = NDF_SAMPLES + 1;
    let mut eq = NormalEquations::new(NV);
    let mut btb = 0.0f64;
    // One row: the diffuse column, then the u-columns (Dbar_k = sum_{j >= k} u_j, so
    // column j of u is sum_{k <= j} a_k).
    let mut add = |n: Vec3, wo: Vec3, diffuse: f32, observed: f32, weight: f32| {
        let a = design(light, n, wo, lambda_rad, core_rad, shadow);
        let mut row = [0.0f64; NV];
        row[0] = diffuse as f64;
        let mut acc = 0.0f64;
        for j in 0..NDF_SAMPLES {
            acc += a[j];
            row[1 + j] = acc;
        }
        eq.add_row(&row, observed as f64, weight as f64);
        btb += weight as f64 * (observed as f64).powi(2);
    };
    for o in pooled {
        add(
            o.normal_world,
            o.view_world,
            0.0,
            o.specular_observed,
            o.weight,
        );
    }
    for o in obs {
        add(
            o.normal_world,
            o.view_world,
            o.diffuse_trace,
            o.observed,
            1.0,
        );
    }
    if obs.len() < 4 {
        return None;
    }
    // The data's own equations, before the prior and the ridge, to compare fits by.
    let data = (parametric_tolerance > 0.0).then(|| eq.clone());
    // The smoothness prior: rows on the second differences of Dbar, which are the first
    // differences of u (`Dbar_{k-1} - 2 Dbar_k + Dbar_{k+1} = u_{k-1} - u_k`), weighted
    // relative to the mean diagonal of the u-block of the data's normal equations.
    if smoothness > 0.0 {
        let mean_diag = (1..NV).map(|i| eq.ata[i * NV + i]).sum::<f64>() / NDF_SAMPLES as f64;
        let w = smoothness as f64 * mean_diag;
        for k in 1..NDF_SAMPLES - 1 {
            let mut row = [0.0f64; NV];
            row[k] = 1.0;
            row[1 + k] = -1.0;
            eq.add_row(&row, 0.0, w);
        }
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
    let tabulated = Refined {
        rho_d_lum: x[0].max(0.0) as f32,
        ndf: rho.map(|_| ndf),
        rho_s_lum: rho.unwrap_or(0.0),
        parametric: false,
    };
    if let Some(data) = data.filter(|_| tabulated.ndf.is_some()) {
        let own = squared_residual(&data, btb, &x);
        if let Some((res, fit)) = best_parametric(&data, btb, lambda_rad) {
            // A fit within 0.5% RMS of the data is as good as exact: the integrals'
            // discretisation leaves that much.
            if parametric_tolerance.is_infinite()
                || res <= (1.0 + parametric_tolerance as f64) * own + 2.5e-5 * btb
            {
                return Some(fit);
            }
        }
    }
    Some(tabulated)
}

/// `|A x - b|^2` (weighted) from the normal equations and `b^T W b`.
fn squared_residual(eq: &NormalEquations, btb: f64, x: &[f64]) -> f64 {
    let n = eq.n;
    let mut r = btb;
    for i in 0..n {
        let mut ax = 0.0;
        for j in 0..n {
            ax += eq.ata[i * n + j] * x[j];
        }
        r += x[i] * ax - 2.0 * x[i] * eq.atb[i];
    }
    r.max(0.0)
}

/// The analytic lobe shapes the refinement tries against its tabulated fit
/// ([`best_parametric`]): generalised Trowbridge-Reitz `1 / (1 + (a^2 - 1) cos^2)^gamma`
/// for `gamma` 1, 1.5, 2 (GGX) and 3, and Beckmann (the limit of large `gamma`).
pub const PARAMETRIC_FAMILIES: [f32; 5] = [1.0, 1.5, 2.0, 3.0, f32::INFINITY];

/// An analytic lobe shape (unnormalised): GTR of exponent `gamma`, Beckmann for an
/// infinite one, of roughness `alpha`.
pub fn parametric_shape(gamma: f32, alpha: f32, theta_h_rad: f32) -> f32 {
    if gamma.is_infinite() {
        let t = theta_h_rad.tan();
        let c2 = theta_h_rad.cos().powi(2);
        return (-(t * t) / (alpha * alpha)).exp() / (c2 * c2).max(1e-12);
    }
    let c2 = theta_h_rad.cos().powi(2);
    (1.0 + (alpha * alpha - 1.0) * c2).max(1e-12).powf(-gamma)
}

/// The best fit of `(rho_d, Dbar = s D)` with `D` an analytic shape of
/// [`PARAMETRIC_FAMILIES`] tabulated on the point's 32 samples: every family on a grid of
/// roughness (0.004-1.2, logarithmic; lobes whose half maximum is within the first sample
/// spacing are skipped), then a golden-section search around the best. Each
/// candidate costs one product with the normal equations, so the search is cheap next to
/// building them. Returns the squared residual and the fit.
fn best_parametric(eq: &NormalEquations, btb: f64, lambda_rad: f32) -> Option<(f64, Refined)> {
    const GRID: usize = 48;
    let (lo, hi) = (0.004f32.ln(), 1.2f32.ln());
    let alpha_at = |t: f32| (lo + (hi - lo) * t).exp();
    let eval = |gamma: f32, alpha: f32| -> Option<(f64, f64, f64, TabulatedNdf)> {
        let mut ndf = TabulatedNdf {
            lambda_rad,
            samples: [0.0; NDF_SAMPLES],
        };
        for k in 0..NDF_SAMPLES {
            ndf.samples[k] = parametric_shape(gamma, alpha, ndf.sample_angle_rad(k));
        }
        let peak = ndf.samples[0];
        if !(peak.is_finite() && peak > 0.0) {
            return None;
        }
        for v in &mut ndf.samples {
            *v /= peak;
        }
        // A core narrower than the samples' spacing is not that lobe on the table but a
        // spike of the hat at 0, which no trace resolves.
        if ndf.samples[1] < 0.5 {
            return None;
        }
        let (r, rd, s) = fit_scaled(eq, btb, &ndf.samples)?;
        Some((r, rd, s, ndf))
    };
    let mut best: Option<(f64, f32, f32)> = None;
    for &gamma in &PARAMETRIC_FAMILIES {
        for i in 0..GRID {
            let t = i as f32 / (GRID - 1) as f32;
            if let Some((r, ..)) = eval(gamma, alpha_at(t)) {
                if best.is_none_or(|b| r < b.0) {
                    best = Some((r, gamma, t));
                }
            }
        }
    }
    let (_, gamma, t0) = best?;
    let dt = 1.0 / (GRID - 1) as f32;
    let cost = |t: f32| eval(gamma, alpha_at(t)).map_or(f32::INFINITY, |e| e.0 as f32);
    let t = crate::ndf::golden_section(cost, (t0 - dt).max(0.0), (t0 + dt).min(1.0), 16);
    let t = if cost(t0) <= cost(t) { t0 } else { t };
    let (r, rd, s, mut ndf) = eval(gamma, alpha_at(t))?;
    let rho = ndf.normalize()?;
    Some((
        r,
        Refined {
            rho_d_lum: rd as f32,
            ndf: Some(ndf),
            rho_s_lum: (s * rho as f64) as f32,
            parametric: true,
        },
    ))
}

/// The non-negative least-squares fit of `(rho_d, s)` with `Dbar = s d` for a fixed
/// table `d` (`d_0 = 1`): the squared residual, `rho_d` and `s`.
fn fit_scaled(eq: &NormalEquations, btb: f64, d: &[f32; NDF_SAMPLES]) -> Option<(f64, f64, f64)> {
    let n = eq.n;
    // u_j = d_j - d_{j+1}: the table in the u-coordinates of the equations.
    let mut v = vec![0.0f64; n];
    for j in 0..NDF_SAMPLES {
        let next = if j + 1 < NDF_SAMPLES { d[j + 1] } else { 0.0 };
        v[1 + j] = (d[j] - next) as f64;
    }
    // Only monotonically decreasing lobes are NDFs here (GTR beyond `alpha` 1 and
    // Beckmann beyond `1 / sqrt 2` rise away from the pole).
    if v.iter().any(|u| *u < 0.0) {
        return None;
    }
    let a = |i: usize, j: usize| eq.ata[i * n + j];
    let a00 = a(0, 0);
    let (mut a0v, mut avv, mut bv) = (0.0, 0.0, 0.0);
    for i in 1..n {
        if v[i] == 0.0 {
            continue;
        }
        a0v += a(0, i) * v[i];
        bv += eq.atb[i] * v[i];
        let mut s = 0.0;
        for j in 1..n {
            s += a(i, j) * v[j];
        }
        avv += v[i] * s;
    }
    let b0 = eq.atb[0];
    let res = |x0: f64, x1: f64| {
        (btb + x0 * x0 * a00 + 2.0 * x0 * x1 * a0v + x1 * x1 * avv - 2.0 * (x0 * b0 + x1 * bv))
            .max(0.0)
    };
    if avv.is_nan() || avv <= 0.0 {
        return None;
    }
    let mut cands = vec![(0.0, (bv / avv).max(0.0))];
    if a00 > 0.0 {
        cands.push(((b0 / a00).max(0.0), 0.0));
        let det = a00 * avv - a0v * a0v;
        if det > 1e-12 * a00 * avv {
            let x0 = (b0 * avv - bv * a0v) / det;
            let x1 = (a00 * bv - a0v * b0) / det;
            if x0 >= 0.0 && x1 >= 0.0 {
                cands.push((x0, x1));
            }
        }
    }
    let (x0, x1) = cands
        .into_iter()
        .min_by(|p, q| res(p.0, p.1).total_cmp(&res(q.0, q.1)))?;
    // Where no lobe fits best, this shape is no candidate.
    (x1 > 0.0).then(|| (res(x0, x1), x0, x1))
}

/// Up to `k` nearest other points of each point (object space, a uniform grid), within
/// `radius_factor` times the median nearest-neighbour distance and with normals less than
/// 60 degrees apart (so the two sides of a thin part are not neighbours).
pub fn neighbours(
    points: &crate::points::SurfacePoints,
    k: usize,
    radius_factor: f32,
) -> Vec<Vec<u32>> {
    use rayon::prelude::*;
    let pos = &points.position_object;
    let n = pos.len();
    if n < 2 || k == 0 {
        return vec![Vec::new(); n];
    }
    let (mut lo, mut hi) = (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY));
    for p in pos {
        lo = lo.min(*p);
        hi = hi.max(*p);
    }
    let extent = (hi - lo).max_element().max(1e-6);
    // About two points per occupied cell on a surface: cells of the mean spacing.
    let cell = (extent / (n as f32).sqrt()).max(extent * 1e-4);
    let key = |p: Vec3| -> (i32, i32, i32) {
        let c = (p - lo) / cell;
        (c.x.floor() as i32, c.y.floor() as i32, c.z.floor() as i32)
    };
    let mut grid: std::collections::HashMap<(i32, i32, i32), Vec<u32>> = Default::default();
    for (i, p) in pos.iter().enumerate() {
        grid.entry(key(*p)).or_default().push(i as u32);
    }
    let search = |i: usize, reach: i32, max_d: f32| -> Vec<(f32, u32)> {
        let (cx, cy, cz) = key(pos[i]);
        let mut found = Vec::new();
        for dz in -reach..=reach {
            for dy in -reach..=reach {
                for dx in -reach..=reach {
                    if let Some(v) = grid.get(&(cx + dx, cy + dy, cz + dz)) {
                        for &j in v {
                            let d = pos[j as usize].distance(pos[i]);
                            if j as usize != i
                                && d <= max_d
                                && points.normal_object[j as usize].dot(points.normal_object[i])
                                    > 0.5
                            {
                                found.push((d, j));
                            }
                        }
                    }
                }
            }
        }
        found.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        found
    };
    let mut nearest: Vec<f32> = (0..n)
        .into_par_iter()
        .map(|i| {
            search(i, 1, f32::INFINITY)
                .first()
                .map(|x| x.0)
                .unwrap_or(f32::INFINITY)
        })
        .collect();
    nearest.retain(|d| d.is_finite());
    if nearest.is_empty() {
        return vec![Vec::new(); n];
    }
    nearest.sort_by(|a, b| a.total_cmp(b));
    let radius = nearest[nearest.len() / 2] * radius_factor;
    let reach = (radius / cell).ceil() as i32;
    (0..n)
        .into_par_iter()
        .map(|i| {
            search(i, reach, radius)
                .into_iter()
                .take(k)
                .map(|(_, j)| j)
                .collect()
        })
        .collect()
}

/// `Dbar = rho_s D` of a point on a fixed grid of half-vector angles (0 to 0.8 rad), to
/// compare neighbours' lobes.
pub fn lobe_profile(ndf: &TabulatedNdf, rho_s_lum: f32) -> [f32; 24] {
    let mut out = [0.0f32; 24];
    for (i, o) in out.iter_mut().enumerate() {
        *o = rho_s_lum * ndf.eval(i as f32 * 0.8 / 23.0);
    }
    out
}

/// The relative L2 difference `|a - b| / (|a| + |b|)` of two lobe profiles, in `[0, 1]`
/// (0 for two empty profiles).
pub fn lobe_distance(a: &[f32; 24], b: &[f32; 24]) -> f32 {
    let na = a.iter().map(|x| x * x).sum::<f32>().sqrt();
    let nb = b.iter().map(|x| x * x).sum::<f32>().sqrt();
    if na + nb <= 0.0 {
        return 0.0;
    }
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).powi(2))
        .sum::<f32>()
        .sqrt()
        / (na + nb)
}

/// Similarity of two lobe profiles in `[0, 1]`: `exp(-(d / sigma)^2)` of their relative
/// L2 difference `d = |a - b| / (|a| + |b|)` (0 where either has no lobe).
pub fn lobe_similarity(a: &[f32; 24], b: &[f32; 24], sigma: f32) -> f32 {
    let norm = |p: &[f32; 24]| p.iter().map(|x| x * x).sum::<f32>().sqrt();
    if !(norm(a) > 0.0 && norm(b) > 0.0 && sigma > 0.0) {
        return 0.0;
    }
    (-(lobe_distance(a, b) / sigma).powi(2)).exp()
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
        let n0 = Vec3::new(0.2, 0.3, 1.0).normalize();
        let obs = turning_observations(&env, &brdf, n0, 240, 1);
        let fit = refine_point(&obs, &light, lambda, truth.half_max_rad(), &brdf.shadow).unwrap();
        let err = ndf_error(&fit.ndf.unwrap(), &truth);
        assert!(err < 0.15, "NDF relative error {err}");
        assert!(
            (fit.rho_d_lum - 0.3).abs() < 0.03,
            "rho_d {}",
            fit.rho_d_lum
        );
        assert!((fit.rho_s_lum - 6.0).abs() < 0.6, "rho_s {}", fit.rho_s_lum);
    }

    #[test]
    fn smoothness_prior_recovers_a_gaussian_lobe_from_one_step_edge() {
        // The paper's Fig. 9 setting: a Gaussian 0.06 NDF seen crossing a single step edge
        // of contrast 4 (brute-force observations, 60 frames, 2% noise). The monotone
        // NNLS alone fits the noise with a staircase; the second-difference prior must
        // give the lobe back within 12%, and better than the fit alone.
        let env_map = Procedural::StepEdge {
            contrast: 4.0,
            normal: Vec3::new(0.3, 0.9, 0.2).normalize(),
        }
        .to_cubemap(64);
        let env = Lighting::new(env_map.clone());
        let truth = TabulatedNdf::gaussian(0.06);
        let brdf = Microfacet::new(Vec3::splat(0.2), Vec3::splat(4.0), truth);
        let light = RefineLighting::new(&env_map);
        let n0 = Vec3::new(0.2, 0.3, 1.0).normalize();
        let mut obs = turning_observations(&env, &brdf, n0, 120, 2);
        // 2% noise (of the brightest observation), as a camera and the bleeding of
        // neighbouring pixels give.
        let peak = obs.iter().map(|o| o.observed).fold(0.0f32, f32::max);
        let mut rng = crate::synth::Rng::new(3);
        for o in &mut obs {
            o.observed += 0.02 * peak * rng.normal();
        }
        let fit = |smoothness: f32| {
            let core = truth.half_max_rad();
            let f = refine_point_pooled(
                &obs,
                &[],
                &light,
                truth.lambda_rad,
                core,
                &brdf.shadow,
                smoothness,
                0.0,
            );
            ndf_error(&f.unwrap().ndf.unwrap(), &truth)
        };
        let (rough, smooth) = (fit(0.0), fit(0.1));
        eprintln!("NDF error: alone {rough:.4}, with the prior {smooth:.4}");
        assert!(
            smooth < 0.12 && smooth < rough,
            "NDF error {smooth} (alone {rough})"
        );
    }

    #[test]
    fn an_analytic_lobe_replaces_the_table_where_it_explains_the_trace() {
        // Exact traces of a GGX 0.12 lobe: the search must find an analytic shape that fits
        // within 5% of the monotone table's residual, and its lobe must be at least as
        // close to the truth as the table's.
        let truth = TabulatedNdf::ggx(0.12);
        let (light, brdf, obs) = studio_observations(truth);
        let fit = |tol: f32| fit_alone(&obs, &light, &truth, &brdf, tol);
        let (table, analytic) = (fit(0.0), fit(0.05));
        assert!(!table.parametric);
        assert!(analytic.parametric, "no analytic lobe was kept");
        let (e_table, e_analytic) = (
            ndf_error(&table.ndf.unwrap(), &truth),
            ndf_error(&analytic.ndf.unwrap(), &truth),
        );
        assert!(
            e_analytic < 0.05 && e_analytic <= e_table,
            "NDF error: analytic {e_analytic}, table {e_table}"
        );
        assert!(
            (analytic.rho_s_lum - 6.0).abs() < 0.3 && (analytic.rho_d_lum - 0.3).abs() < 0.02,
            "rho_s {}, rho_d {}",
            analytic.rho_s_lum,
            analytic.rho_d_lum
        );
    }

    #[test]
    fn the_table_stays_where_no_analytic_lobe_explains_the_trace() {
        // A flat-topped lobe (constant to 0.1 rad, falling linearly to zero at 0.2): no
        // analytic shape has a plateau, so the table must be kept, and close to the truth.
        let mut truth = TabulatedNdf::from_fn(0.31, |t| (2.0 - t / 0.1).clamp(0.0, 1.0));
        truth.normalize();
        let (light, brdf, obs) = studio_observations(truth);
        let fit = fit_alone(&obs, &light, &truth, &brdf, 0.05);
        assert!(!fit.parametric, "an analytic lobe replaced a plateau");
        let err = ndf_error(&fit.ndf.unwrap(), &truth);
        assert!(err < 0.15, "NDF error {err}");
    }

    #[test]
    fn the_analytic_shapes_are_the_named_lobes() {
        // GTR 2 is GGX and the infinite exponent Beckmann, up to normalisation.
        for &t in &[0.0f32, 0.1, 0.3, 0.7] {
            let ratio = |a: f32, b: f32| a / b;
            let g0 = ratio(parametric_shape(2.0, 0.2, t), crate::ndf::ggx_d(0.2, t));
            let g1 = ratio(parametric_shape(2.0, 0.2, 0.0), crate::ndf::ggx_d(0.2, 0.0));
            assert!((g0 / g1 - 1.0).abs() < 1e-4, "GGX at {t}");
            let b0 = ratio(
                parametric_shape(f32::INFINITY, 0.2, t),
                crate::ndf::beckmann_d(0.2, t),
            );
            let b1 = ratio(
                parametric_shape(f32::INFINITY, 0.2, 0.0),
                crate::ndf::beckmann_d(0.2, 0.0),
            );
            assert!((b0 / b1 - 1.0).abs() < 1e-4, "Beckmann at {t}");
        }
    }

    /// A point (`rho_d` 0.3, `rho_s` 6, NDF `truth`) turning about two axes under the
    /// procedural studio: the refinement's lighting, the BRDF and 240 exact observations.
    /// One point's refinement with no pooling and no smoothness prior, over the truth's
    /// support and core, analytic lobes kept within `tol`.
    fn fit_alone(
        obs: &[RefineObservation],
        light: &RefineLighting,
        truth: &TabulatedNdf,
        brdf: &Microfacet,
        tol: f32,
    ) -> Refined {
        let core = truth.half_max_rad();
        refine_point_pooled(
            obs,
            &[],
            light,
            truth.lambda_rad,
            core,
            &brdf.shadow,
            0.0,
            tol,
        )
        .unwrap()
    }

    fn studio_observations(
        truth: TabulatedNdf,
    ) -> (RefineLighting, Microfacet, Vec<RefineObservation>) {
        let env_map = Procedural::Studio.to_cubemap(64);
        let env = Lighting::new(env_map.clone());
        let brdf = Microfacet::new(Vec3::splat(0.3), Vec3::splat(6.0), truth);
        let n0 = Vec3::new(0.2, 0.3, 1.0).normalize();
        let obs = turning_observations(&env, &brdf, n0, 240, 1);
        (RefineLighting::new(&env_map), brdf, obs)
    }

    /// Observations of a point with normal `n0` turning about two axes, with `brdf`
    /// under `env` (brute-force reference), every `step`-th frame of `frames`.
    fn turning_observations(
        env: &Lighting,
        brdf: &Microfacet,
        n0: Vec3,
        frames: usize,
        step: usize,
    ) -> Vec<RefineObservation> {
        let wo = Vec3::Z;
        let mut obs = Vec::new();
        for t in (0..frames).step_by(step) {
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
                observed: luminance(BruteForce::eval_one(env, brdf, n, wo)),
                diffuse_trace: luminance(env.irradiance(n)) / std::f32::consts::PI,
            });
        }
        obs
    }

    fn ndf_error(got: &TabulatedNdf, truth: &TabulatedNdf) -> f64 {
        let (mut num, mut den) = (0.0f64, 0.0f64);
        for i in 0..200 {
            let t = (i as f32 + 0.5) / 200.0 * truth.lambda_rad;
            let w = (t.sin() * t.cos()) as f64;
            num += w * ((got.eval(t) - truth.eval(t)) as f64).powi(2);
            den += w * (truth.eval(t) as f64).powi(2);
        }
        (num / den).sqrt()
    }

    #[test]
    fn neighbours_lend_their_lobe_observations_without_their_diffuse_albedo() {
        // A point seen in only 12 frames; four neighbours of the same lobe but other
        // diffuse albedos, seen in 240. Pooled with their diffuse part removed, the fit
        // must recover the lobe and still the point's own diffuse albedo.
        let env_map = Procedural::Studio.to_cubemap(64);
        let env = Lighting::new(env_map.clone());
        let truth = TabulatedNdf::ggx(0.12);
        let light = RefineLighting::new(&env_map);
        let own = Microfacet::new(Vec3::splat(0.3), Vec3::splat(6.0), truth);
        let n0 = Vec3::new(0.2, 0.3, 1.0).normalize();
        let obs = turning_observations(&env, &own, n0, 240, 20);
        let mut pooled = Vec::new();
        for (i, rho_d) in [0.05f32, 0.2, 0.5, 0.8].into_iter().enumerate() {
            let brdf = Microfacet::new(Vec3::splat(rho_d), Vec3::splat(6.0), truth);
            let n = (n0 + 0.05 * Vec3::new(i as f32 - 1.5, 0.5 - (i % 2) as f32, 0.0)).normalize();
            for o in turning_observations(&env, &brdf, n, 240, 1) {
                pooled.push(PooledObservation {
                    normal_world: o.normal_world,
                    view_world: o.view_world,
                    specular_observed: o.observed - rho_d * o.diffuse_trace,
                    weight: 0.1,
                });
            }
        }
        let shadow = own.shadow;
        let core = truth.half_max_rad();
        let alone = refine_point(&obs, &light, truth.lambda_rad, core, &shadow).unwrap();
        let with = refine_point_pooled(
            &obs,
            &pooled,
            &light,
            truth.lambda_rad,
            core,
            &shadow,
            0.0,
            0.0,
        )
        .unwrap();
        let e_alone = alone.ndf.map(|n| ndf_error(&n, &truth)).unwrap_or(1.0);
        let e_with = ndf_error(&with.ndf.unwrap(), &truth);
        assert!(e_with < 0.15, "pooled NDF error {e_with}");
        assert!(e_with < e_alone, "pooled {e_with} vs alone {e_alone}");
        assert!(
            (with.rho_d_lum - 0.3).abs() < 0.03,
            "rho_d {}",
            with.rho_d_lum
        );
        assert!(
            (with.rho_s_lum - 6.0).abs() < 0.6,
            "rho_s {}",
            with.rho_s_lum
        );
    }

    #[test]
    fn neighbours_are_the_nearest_points_on_the_same_side() {
        // Two parallel 6x6 grids of unit spacing, 0.2 apart, facing away from each other:
        // an interior point's 8 neighbours are the ring around it on its own sheet.
        let mut position_object = Vec::new();
        let mut normal_object = Vec::new();
        for side in [0.0f32, 0.2] {
            for j in 0..6 {
                for i in 0..6 {
                    position_object.push(Vec3::new(i as f32, j as f32, side));
                    normal_object.push(if side == 0.0 { -Vec3::Z } else { Vec3::Z });
                }
            }
        }
        let n = position_object.len();
        let points = crate::points::SurfacePoints {
            layout: crate::points::PointLayout::Vertices { count: n as u32 },
            position_object,
            normal_object,
            uv: vec![glam::Vec2::ZERO; n],
            map_index: (0..n as u32).collect(),
        };
        let nb = neighbours(&points, 8, 2.5);
        let p = 2 * 6 + 2;
        let mut got = nb[p].clone();
        got.sort_unstable();
        let want: Vec<u32> = [7, 8, 9, 13, 15, 19, 20, 21].to_vec();
        assert_eq!(got, want);
        assert!(nb
            .iter()
            .enumerate()
            .all(|(i, v)| v.iter().all(|&j| (j as usize / 36) == i / 36)));
    }

    #[test]
    fn lobe_similarity_is_one_for_equal_lobes_and_falls_with_their_difference() {
        let a = lobe_profile(&TabulatedNdf::ggx(0.1), 2.0);
        let b = lobe_profile(&TabulatedNdf::ggx(0.1), 4.0);
        assert!((lobe_similarity(&a, &a, 0.3) - 1.0).abs() < 1e-6);
        // |a - 2a| / (|a| + |2a|) = 1/3.
        let want = (-(1.0f32 / 3.0 / 0.3).powi(2)).exp();
        assert!((lobe_similarity(&a, &b, 0.3) - want).abs() < 1e-4);
        assert_eq!(lobe_similarity(&a, &[0.0; 24], 0.3), 0.0);
    }
}
