//! Low-frequency lighting correction from every observation (not in the paper; run after
//! each §4.3 solve).
//!
//! §4.3 recovers the lighting from the *specular* part of the observations of the points
//! that inform it best (`w_s = rho_s / (rho_s + rho_d)`), with the diffuse part removed
//! using the previous scale's lighting. Nothing ever fits the lighting to what the
//! diffuse-dominated points see, so on weakly specular objects (the diffuse-only
//! patchwork, the diffuse tiles of a patchwork) the irradiance that the albedo fit
//! divides by is whatever the specular solve left at low frequencies, and spurious lobes
//! absorb the difference.
//!
//! This step reshapes the lighting by the smooth positive factor
//! `E'_c(w) = E_c(w) exp(sum_k c_{c,k} Y_k(w))`, with `Y_k` the real spherical harmonics up
//! to order 2 (nine functions; they carry more than 99% of a Lambertian surface's
//! irradiance, Ramamoorthi and Hanrahan 2001), that best explains, with the materials
//! fixed, *every* valid observation of every seen point. Gauss-Newton: linearised at
//! `c = 0`, the residual is
//!
//! `I - L(E) = sum_k c_{c,k} (rho_d,c Irr[E_c Y_k](n) / pi + rho_s,c S[E_c Y_k](n, v))`,
//!
//! exact in our discretisation because the forward model is linear in the lighting
//! (`Irr` and `S` are the prefiltered irradiance and specular integrals of the maps
//! `E_c Y_k`); a few passes relinearise. Each pass is solved per channel by iteratively
//! reweighted least squares (Huber weights). A factor rather than an added term keeps the
//! lighting positive without clamping: an added smooth term must go negative to dim a
//! light on a dark background, and clamping it there undoes most of the correction (on
//! the unit test's studio map an additive form reached 17% irradiance error after four
//! passes, against 45% before). With the materials fixed it cannot trade diffuse albedo
//! for lighting (the §6.2 ambiguity): where the current materials and lighting explain
//! the observations, the correction is zero.

use crate::brdf::Microfacet;
use crate::cubemap::{CubeGeometry, CubeMap};
use crate::integral::{Lighting, Prefiltered};
use crate::nnls::NormalEquations;
use glam::Vec3;

/// Real spherical harmonics up to order 2.
pub const SH_COUNT: usize = 9;

/// The nine real spherical harmonics `Y_00, Y_1-1, Y_10, Y_11, Y_2-2, Y_2-1, Y_20, Y_21,
/// Y_22` at the unit direction `d` (orthonormal on the sphere).
pub fn sh9(d: Vec3) -> [f32; SH_COUNT] {
    let (x, y, z) = (d.x, d.y, d.z);
    [
        0.282_094_8,
        0.488_602_5 * y,
        0.488_602_5 * z,
        0.488_602_5 * x,
        1.092_548_4 * x * y,
        1.092_548_4 * y * z,
        0.315_391_57 * (3.0 * z * z - 1.0),
        1.092_548_4 * x * z,
        0.546_274_2 * (x * x - y * y),
    ]
}

/// The maps `E_c Y_k` prepared for evaluation (map `k` carries `E_c Y_k` in channel `c`).
pub struct Basis {
    lightings: Vec<Lighting>,
}

impl Basis {
    /// The basis of the lighting `env` (its `n` a power of two).
    pub fn new(env: &CubeMap) -> Basis {
        let geo = CubeGeometry::new(env.n);
        let y: Vec<[f32; SH_COUNT]> = geo.direction.iter().map(|d| sh9(*d)).collect();
        let lightings = (0..SH_COUNT)
            .map(|k| {
                Lighting::new(CubeMap {
                    n: env.n,
                    data: env.data.iter().zip(&y).map(|(e, y)| *e * y[k]).collect(),
                })
            })
            .collect();
        Basis { lightings }
    }

    /// `rho_d,c Irr[E_c Y_k](n) / pi + rho_s,c S[E_c Y_k](n, v)` for every channel `c` and
    /// basis function `k`: the response of the observation to a unit coefficient.
    pub fn response(&self, material: &Microfacet, n: Vec3, v: Vec3) -> [[f32; SH_COUNT]; 3] {
        let mut out = [[0.0f32; SH_COUNT]; 3];
        if n.dot(v) <= 0.0 {
            return out;
        }
        let specular = material.rho_s != Vec3::ZERO;
        for (k, l) in self.lightings.iter().enumerate() {
            let mut r = material.rho_d * l.irradiance(n) * std::f32::consts::FRAC_1_PI;
            if specular {
                r += material.rho_s * Prefiltered::specular_one(l, material, n, v);
            }
            for c in 0..3 {
                out[c][k] = r[c];
            }
        }
        out
    }
}

/// One observation: its response to the basis and its residual under the current
/// lighting.
#[derive(Clone, Copy, Debug)]
pub struct CorrectionRow {
    pub response: [[f32; SH_COUNT]; 3],
    /// Observed minus predicted radiance.
    pub residual: Vec3,
    pub weight: f32,
}

/// Statistics of a correction.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct CorrectionStats {
    pub rows: usize,
    /// Weighted RMS residual before and after (radiance units).
    pub rms_before: f64,
    pub rms_after: f64,
}

/// The coefficients `c_{c,k}` that minimise the Huber-weighted squared residual of `rows`.
/// `huber` is the residual (radiance units) beyond which rows count linearly; `irls` the
/// number of reweighting passes.
pub fn fit(
    rows: &[CorrectionRow],
    huber: f32,
    irls: usize,
) -> ([[f32; SH_COUNT]; 3], CorrectionStats) {
    let mut coeffs = [[0.0f32; SH_COUNT]; 3];
    let rms = |coeffs: &[[f32; SH_COUNT]; 3]| -> f64 {
        let (mut s, mut w) = (0.0f64, 0.0f64);
        for r in rows {
            for c in 0..3 {
                let p: f32 = (0..SH_COUNT).map(|k| r.response[c][k] * coeffs[c][k]).sum();
                s += (r.weight * (r.residual[c] - p).powi(2)) as f64;
            }
            w += 3.0 * r.weight as f64;
        }
        if w > 0.0 {
            (s / w).sqrt()
        } else {
            0.0
        }
    };
    let before = rms(&coeffs);
    for c in 0..3 {
        for _ in 0..irls.max(1) {
            let mut eq = NormalEquations::new(SH_COUNT);
            let mut a = [0.0f64; SH_COUNT];
            for r in rows {
                let p: f32 = (0..SH_COUNT).map(|k| r.response[c][k] * coeffs[c][k]).sum();
                let e = (r.residual[c] - p).abs();
                let hw = if e > huber { huber / e } else { 1.0 };
                for k in 0..SH_COUNT {
                    a[k] = r.response[c][k] as f64;
                }
                eq.add_row(&a, r.residual[c] as f64, (r.weight * hw) as f64);
            }
            // A ridge of 1e-6 of the mean diagonal keeps directions no point responds to
            // (rare: the basis is global) at zero.
            let mean_diag =
                (0..SH_COUNT).map(|k| eq.ata[k * SH_COUNT + k]).sum::<f64>() / SH_COUNT as f64;
            if mean_diag <= 0.0 {
                break;
            }
            for k in 0..SH_COUNT {
                eq.ata[k * SH_COUNT + k] += 1e-6 * mean_diag;
            }
            match solve_spd(&eq.ata, &eq.atb, SH_COUNT) {
                Some(x) => {
                    for k in 0..SH_COUNT {
                        coeffs[c][k] = x[k] as f32;
                    }
                }
                None => break,
            }
        }
    }
    let after = rms(&coeffs);
    (
        coeffs,
        CorrectionStats {
            rows: rows.len(),
            rms_before: before,
            rms_after: after,
        },
    )
}

/// `passes` Gauss-Newton rounds of [`fit`] and [`apply`] from `map`: `rows_of(lighting,
/// basis)` gives the rows, with their residuals under `lighting` and their responses to
/// `basis`. Rows count linearly beyond 1.5 times their median
/// absolute residual (luminance), so mis-registered or shadowed observations do not pull
/// the fit. The statistics span all rounds (the first's residual before, the last's after).
pub fn correct(
    map: &CubeMap,
    passes: usize,
    rows_of: impl Fn(&Lighting, &Basis) -> Vec<CorrectionRow>,
) -> (CubeMap, CorrectionStats) {
    let mut map = map.clone();
    let mut total = CorrectionStats::default();
    for pass in 0..passes.max(1) {
        let rows = rows_of(&Lighting::new(map.clone()), &Basis::new(&map));
        let mut abs: Vec<f32> = rows
            .iter()
            .map(|r| crate::cubemap::luminance(r.residual.abs()))
            .collect();
        abs.sort_by(f32::total_cmp);
        let med = abs.get(abs.len() / 2).copied().unwrap_or(0.0);
        let (coeffs, stats) = fit(&rows, (1.5 * med).max(1e-6), 3);
        if pass == 0 {
            total.rms_before = stats.rms_before;
        }
        total.rows = stats.rows;
        total.rms_after = stats.rms_after;
        map = apply(&map, &coeffs);
    }
    (map, total)
}

/// `E_c exp(sum_k c_{c,k} Y_k)`, the exponent limited to +-3 (a factor of 20).
pub fn apply(env: &CubeMap, coeffs: &[[f32; SH_COUNT]; 3]) -> CubeMap {
    let geo = CubeGeometry::new(env.n);
    let data = env
        .data
        .iter()
        .zip(&geo.direction)
        .map(|(e, d)| {
            let y = sh9(*d);
            let mut v = *e;
            for c in 0..3 {
                let x: f32 = (0..SH_COUNT).map(|k| coeffs[c][k] * y[k]).sum();
                v[c] *= x.clamp(-3.0, 3.0).exp();
            }
            v
        })
        .collect();
    CubeMap { n: env.n, data }
}

/// Cholesky solve of the symmetric positive definite `a x = b` (`None` if not definite).
pub(crate) fn solve_spd(a: &[f64], b: &[f64], n: usize) -> Option<Vec<f64>> {
    let mut l = vec![0.0f64; n * n];
    for i in 0..n {
        for j in 0..=i {
            let mut s = a[i * n + j];
            for k in 0..j {
                s -= l[i * n + k] * l[j * n + k];
            }
            if i == j {
                if s <= 0.0 {
                    return None;
                }
                l[i * n + i] = s.sqrt();
            } else {
                l[i * n + j] = s / l[j * n + j];
            }
        }
    }
    let mut y = vec![0.0f64; n];
    for i in 0..n {
        let s: f64 = (0..i).map(|k| l[i * n + k] * y[k]).sum();
        y[i] = (b[i] - s) / l[i * n + i];
    }
    let mut x = vec![0.0f64; n];
    for i in (0..n).rev() {
        let s: f64 = (i + 1..n).map(|k| l[k * n + i] * x[k]).sum();
        x[i] = (y[i] - s) / l[i * n + i];
    }
    Some(x)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::envmap::Procedural;
    use crate::integral::BruteForce;
    use crate::ndf::TabulatedNdf;

    #[test]
    fn basis_is_orthonormal_on_the_sphere() {
        let n = 32;
        let geo = CubeGeometry::new(n);
        for i in 0..SH_COUNT {
            for j in 0..SH_COUNT {
                let s: f64 = geo
                    .direction
                    .iter()
                    .zip(&geo.solid_angle_sr)
                    .map(|(d, w)| {
                        let y = sh9(*d);
                        (y[i] * y[j] * w) as f64
                    })
                    .sum();
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((s - want).abs() < 2e-3, "<Y{i}, Y{j}> = {s}");
            }
        }
    }

    #[test]
    fn irradiance_of_the_basis_follows_funk_hecke() {
        // Irr[Y_lm](n) = A_l Y_lm(n) with A_0 = pi, A_1 = 2 pi / 3, A_2 = pi / 4 (the
        // basis of the constant lighting 1 is the harmonics themselves).
        let basis = Basis::new(&CubeMap::constant(32, Vec3::ONE));
        let a = [
            std::f32::consts::PI,
            2.0 * std::f32::consts::PI / 3.0,
            std::f32::consts::PI / 4.0,
        ];
        let band = [0, 1, 1, 1, 2, 2, 2, 2, 2];
        for d in [
            Vec3::Z,
            Vec3::new(0.3, -0.5, 0.8).normalize(),
            Vec3::new(-0.9, 0.1, -0.2).normalize(),
        ] {
            let y = sh9(d);
            for k in 0..SH_COUNT {
                let got = basis.lightings[k].irradiance(d)[k % 3];
                let want = a[band[k]] * y[k];
                assert!(
                    (got - want).abs() < 0.02,
                    "Irr[Y{k}]({d}) = {got}, want {want}"
                );
            }
        }
    }

    #[test]
    fn correction_recovers_a_lambertian_objects_irradiance() {
        // Lambertian points with known albedos, observed (brute force) under the studio
        // map; the lighting handed to the fit lacks a low-frequency gradient and has a
        // wrong colour balance. The correction must bring the irradiance back.
        let truth = Procedural::Studio.to_cubemap(32);
        let truth_l = Lighting::new(truth.clone());
        let wrong = truth.map(|e| e * Vec3::new(0.7, 1.0, 1.3));
        let wrong = CubeMap::from_fn(32, |d| wrong.lookup(d) * (1.0 + 0.6 * d.y).max(0.05));
        let wrong_l = Lighting::new(wrong.clone());
        let geo = CubeGeometry::new(8);
        let points: Vec<(Vec3, Vec3, Microfacet)> = geo
            .direction
            .iter()
            .enumerate()
            .map(|(i, nrm)| {
                let albedo = 0.2 + 0.6 * ((i * 37) % 11) as f32 / 10.0;
                let m = Microfacet::new(Vec3::splat(albedo), Vec3::ZERO, TabulatedNdf::ggx(0.3));
                (*nrm, (*nrm + Vec3::new(0.1, 0.0, 0.3)).normalize(), m)
            })
            .collect();
        let observed: Vec<Vec3> = points
            .iter()
            .map(|(n, v, m)| BruteForce::eval_one(&truth_l, m, *n, *v))
            .collect();
        let (fixed, stats) = correct(&wrong, 3, |l, basis| {
            points
                .iter()
                .zip(&observed)
                .map(|((n, v, m), o)| CorrectionRow {
                    response: basis.response(m, *n, *v),
                    residual: *o - Prefiltered::eval_one(l, m, *n, *v),
                    weight: 1.0,
                })
                .collect()
        });
        let fixed = Lighting::new(fixed);
        let err = |l: &Lighting| -> f32 {
            let (mut e, mut t) = (0.0f32, 0.0f32);
            for d in CubeGeometry::new(16).direction {
                e += (l.irradiance(d) - truth_l.irradiance(d)).length_squared();
                t += truth_l.irradiance(d).length_squared();
            }
            (e / t).sqrt()
        };
        let (before, after) = (err(&wrong_l), err(&fixed));
        assert!(
            before > 0.2,
            "the test's perturbation is too small: {before}"
        );
        assert!(after < 0.03, "irradiance error {before} -> {after}");
        assert!(stats.rms_after < 0.1 * stats.rms_before, "{stats:?}");
    }
}
