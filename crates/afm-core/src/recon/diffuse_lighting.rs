//! The lighting of a diffuse-only object (not in the paper).
//!
//! §4.3 recovers the lighting from the specular part of the observations. Where the
//! object-wide model selection ([`crate::recon::Params::specular_min_gain_global`]) has
//! dropped the specular term there is none, and the lighting would stay the one the
//! initialisation left: the order-2 lighting of the Lambertian start, or a solve on
//! lobes that no longer exist. Under small bright lights an order-2 irradiance misses a few
//! percent (4.8% RMS under the procedural studio), and each point's albedo takes that
//! error as a bias that follows the normals the point turned through (a band of +-3.5%
//! with latitude on the diffuse-only patchwork).
//!
//! Here the lighting is fitted to the diffuse observations themselves: a non-negative
//! cube map of `n` texels per edge (a texel a point light at its centre, as the
//! irradiance map of [`crate::integral::Lighting`] treats it), alternating with the
//! points' albedos,
//!
//! `min_{E >= 0, rho} sum_p sum_f |I_pf - rho_p sum_t E_t max(0, n_pf . w_t) dw_t / pi|^2`,
//!
//! per colour channel: given the albedos the lighting is one non-negative least squares
//! problem (Lawson-Hanson on the normal equations, [`crate::nnls::nnls_normal`]); given the
//! lighting each albedo is a ratio. The irradiance of such a map holds every order the
//! cosine passes, not orders 0-2 only; non-negativity is what keeps the lighting's
//! unobservable part (orders 3, 5, ... and above the cosine's cut-off) bounded. The
//! product is known up to one scale per channel, which the caller's normalisation fixes.

use crate::cubemap::{CubeGeometry, CubeMap};
use crate::nnls::nnls_normal;
use glam::Vec3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// One point's observations: `(world normal, radiance)`.
pub type PointObservations = Vec<(Vec3, Vec3)>;

/// What [`solve`] did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct DiffuseLightingStats {
    pub rows: usize,
    /// RMS residual over the three channels (radiance units) after the first lighting
    /// solve and at the end.
    pub rms_before: f64,
    pub rms_after: f64,
}

/// Irradiance / pi of a unit texel: `max(0, n . w_t) dw_t / pi` for every texel `t`.
fn kernel(geo: &CubeGeometry, n: Vec3, out: &mut [f64]) {
    for ((o, d), sa) in out.iter_mut().zip(&geo.direction).zip(&geo.solid_angle_sr) {
        *o = (n.dot(*d).max(0.0) * sa) as f64 * std::f64::consts::FRAC_1_PI;
    }
}

/// The RMS residual of the diffuse model with `env` and `rho`.
fn rms(points: &[PointObservations], rho: &[Vec3], env: &CubeMap, geo: &CubeGeometry) -> f64 {
    let m = geo.direction.len();
    let (r2, count) = points
        .par_iter()
        .zip(rho)
        .map(|(obs, r)| {
            let mut k = vec![0.0f64; m];
            let mut acc = (0.0f64, 0usize);
            for (n, i) in obs {
                kernel(geo, *n, &mut k);
                let e = irradiance(&k, env);
                acc.0 += (*i - *r * e).length_squared() as f64;
                acc.1 += 1;
            }
            acc
        })
        .reduce(|| (0.0, 0), |a, b| (a.0 + b.0, a.1 + b.1));
    if count == 0 {
        0.0
    } else {
        (r2 / (3 * count) as f64).sqrt()
    }
}

fn irradiance(k: &[f64], env: &CubeMap) -> Vec3 {
    let mut e = [0.0f64; 3];
    for (w, l) in k.iter().zip(&env.data) {
        if *w > 0.0 {
            for c in 0..3 {
                e[c] += w * l[c] as f64;
            }
        }
    }
    Vec3::new(e[0] as f32, e[1] as f32, e[2] as f32)
}

/// Fits a non-negative lighting of `n` texels per edge and the albedos to `points`
/// (one entry per point; empty for points that take no part), starting from the albedos
/// `rho_start`, over `rounds` alternations. Returns the lighting, the albedos and what
/// the fit did; `None` where no point has observations or the start has no albedo.
pub fn solve(
    points: &[PointObservations],
    rho_start: &[Vec3],
    n: usize,
    rounds: usize,
) -> Option<(CubeMap, Vec<Vec3>, DiffuseLightingStats)> {
    assert_eq!(points.len(), rho_start.len());
    let rows: usize = points.iter().map(Vec::len).sum();
    if rows == 0 || !rho_start.iter().any(|r| r.max_element() > 0.0) {
        return None;
    }
    let geo = CubeGeometry::new(n);
    let m = geo.direction.len();
    let mut rho: Vec<Vec3> = rho_start.to_vec();
    let mut env = CubeMap::new(n);
    let mut rms_before = None;
    for _ in 0..rounds.max(1) {
        // The lighting given the albedos: normal equations per channel, accumulated in
        // parallel over chunks of points (each kernel row touches the texels of one
        // hemisphere only).
        let chunk = points
            .len()
            .div_ceil(4 * rayon::current_num_threads().max(1))
            .max(1);
        let partial: Vec<Vec<[f64; 3]>> = points
            .par_chunks(chunk)
            .zip(rho.par_chunks(chunk))
            .map(|(obs_chunk, rho_chunk)| {
                let mut acc = vec![[0.0f64; 3]; m * m + m];
                let mut k = vec![0.0f64; m];
                let mut lit: Vec<usize> = Vec::with_capacity(m);
                for (obs, r) in obs_chunk.iter().zip(rho_chunk) {
                    for (nrm, i) in obs {
                        kernel(&geo, *nrm, &mut k);
                        lit.clear();
                        lit.extend((0..m).filter(|&t| k[t] > 0.0));
                        for c in 0..3 {
                            let r2 = (r[c] as f64).powi(2);
                            let ri = r[c] as f64 * i[c] as f64;
                            for &a in &lit {
                                acc[m * m + a][c] += ri * k[a];
                                let row = &mut acc[a * m..(a + 1) * m];
                                let ka = r2 * k[a];
                                for &b in &lit {
                                    row[b][c] += ka * k[b];
                                }
                            }
                        }
                    }
                }
                acc
            })
            .collect();
        let mut sums = vec![[0.0f64; 3]; m * m + m];
        for part in &partial {
            for (x, y) in sums.iter_mut().zip(part) {
                for c in 0..3 {
                    x[c] += y[c];
                }
            }
        }
        drop(partial);
        let solved: Vec<Vec<f64>> = (0..3)
            .into_par_iter()
            .map(|c| {
                let ata: Vec<f64> = sums[..m * m].iter().map(|v| v[c]).collect();
                let atb: Vec<f64> = sums[m * m..].iter().map(|v| v[c]).collect();
                nnls_normal(&ata, &atb, m)
            })
            .collect();
        for (t, l) in env.data.iter_mut().enumerate() {
            *l = Vec3::new(
                solved[0][t] as f32,
                solved[1][t] as f32,
                solved[2][t] as f32,
            );
        }
        if rms_before.is_none() {
            rms_before = Some(rms(points, &rho, &env, &geo));
        }
        // The albedos given the lighting.
        rho = points
            .par_iter()
            .zip(&rho)
            .map(|(obs, r)| {
                if obs.is_empty() {
                    return *r;
                }
                let mut k = vec![0.0f64; m];
                let (mut ie, mut ee) = ([0.0f64; 3], [0.0f64; 3]);
                for (nrm, i) in obs {
                    kernel(&geo, *nrm, &mut k);
                    let e = irradiance(&k, &env);
                    for c in 0..3 {
                        ie[c] += (i[c] * e[c]) as f64;
                        ee[c] += (e[c] * e[c]) as f64;
                    }
                }
                Vec3::from_array(std::array::from_fn(|c| {
                    if ee[c] > 0.0 {
                        (ie[c] / ee[c]).max(0.0) as f32
                    } else {
                        r[c]
                    }
                }))
            })
            .collect();
    }
    let stats = DiffuseLightingStats {
        rows,
        rms_before: rms_before.unwrap_or(0.0),
        rms_after: rms(points, &rho, &env, &geo),
    };
    env.data
        .iter()
        .all(|v| v.is_finite())
        .then_some((env, rho, stats))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::envmap::Procedural;

    /// Irradiance / pi of `env` at `n`, brute force over its texels.
    fn irradiance_of(env: &CubeMap, n: Vec3) -> Vec3 {
        let geo = CubeGeometry::new(env.n);
        let mut k = vec![0.0f64; geo.direction.len()];
        kernel(&geo, n, &mut k);
        irradiance(&k, env)
    }

    #[test]
    fn recovers_the_albedos_of_a_lambertian_object_under_sharp_lights() {
        // Points with known albedos, each seen at normals along its own great circle,
        // under the procedural studio (small bright lights) at 32 texels per edge: the
        // fit at 8 texels must recover the albedos up to one scale per channel far
        // better than the order-2 irradiance that the Lambertian start assumes.
        let truth = Procedural::Studio.to_cubemap(32);
        let mut rng = crate::synth::Rng::new(3);
        let np = 60;
        let rho: Vec<Vec3> = (0..np)
            .map(|_| Vec3::new(0.2 + 0.6 * rng.uniform(), 0.3, 0.1 + 0.5 * rng.uniform()))
            .collect();
        let points: Vec<PointObservations> = (0..np)
            .map(|p| {
                let axis = Vec3::new(rng.normal(), rng.normal(), rng.normal()).normalize();
                let u = axis.any_orthonormal_vector();
                let v = axis.cross(u);
                (0..48)
                    .map(|f| {
                        let a = std::f32::consts::TAU * f as f32 / 48.0;
                        let n = (u * a.cos() + v * a.sin()).normalize();
                        (n, rho[p] * irradiance_of(&truth, n))
                    })
                    .collect()
            })
            .collect();
        let start = vec![Vec3::splat(0.5); np];
        let (env, fitted, stats) = solve(&points, &start, 8, 6).unwrap();
        assert!(env.data.iter().all(|v| v.min_element() >= 0.0));
        assert!(stats.rms_after < stats.rms_before, "{stats:?}");
        // The order-2 Lambertian fit of the start on the same observations.
        let order2 = crate::recon::init::fit_diffuse(&points, 8, 2).unwrap();
        // Relative albedo error per channel after the best scale.
        let spread_of = |fit: &[Vec3], c: usize| -> f32 {
            let s = rho.iter().zip(fit).map(|(t, r)| t[c] * r[c]).sum::<f32>()
                / fit.iter().map(|r| r[c] * r[c]).sum::<f32>();
            let num: f32 = rho
                .iter()
                .zip(fit)
                .map(|(t, r)| (t[c] - s * r[c]).powi(2))
                .sum();
            let den: f32 = rho.iter().map(|t| t[c] * t[c]).sum();
            (num / den).sqrt()
        };
        for c in 0..3 {
            let (ours, sh2) = (spread_of(&fitted, c), spread_of(&order2.rho_d, c));
            eprintln!("channel {c}: albedo error {ours:.5}, order-2 start {sh2:.5}");
            assert!(
                ours < 0.005 && ours < 0.5 * sh2,
                "channel {c}: {ours} against {sh2}"
            );
        }
        // The fitted lighting explains the observations to a fraction of a percent.
        let mean_obs = (points
            .iter()
            .flatten()
            .map(|(_, i)| i.length_squared() as f64)
            .sum::<f64>()
            / (3 * stats.rows) as f64)
            .sqrt();
        assert!(
            stats.rms_after < 0.005 * mean_obs,
            "{stats:?} against {mean_obs}"
        );
    }

    #[test]
    fn nothing_to_fit_gives_none() {
        assert!(solve(&[Vec::new()], &[Vec3::ONE], 4, 2).is_none());
        let obs = vec![vec![(Vec3::Z, Vec3::ONE)]];
        assert!(solve(&obs, &[Vec3::ZERO], 4, 2).is_none());
    }
}
