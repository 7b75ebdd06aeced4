//! §4.1 NDF recovery in the temporal-gradient domain (eq. 10): for one point, each pair of
//! consecutive frames gives a row
//!
//! `grad_t T(t) = sum_k Dbar_k sum_{w in edges} hat_k(theta_h(w)) G F / (4 cos_o) dw grad_t E_s(w)`
//!
//! where `hat_k` are the linear-interpolation basis functions of the 32-sample table, the
//! sum runs over the dominant-edge texels (`r > tau_r`, eq. 12-13) inside the footprint
//! (`2 lambda` around the mirror direction), and `Dbar = rho_s D`. A non-negative,
//! monotonically decreasing least-squares solve gives `Dbar`; its projected integral is
//! the (luminance) specular albedo and `Dbar / integral` the normalised NDF.
//!
//! One deliberate departure from eq. 9: the paper takes the lighting's gradient in the
//! point's local frame with `omega_o` held fixed, i.e. it moves the lighting against the
//! lobe by the object's own rotation. With a fixed camera the lobe follows the mirror
//! direction, which turns at twice the object's angular speed and in a direction that
//! depends on the normal and the view, so that model mis-scales and mis-orients every
//! row (a 2x error in the apparent edge speed at normal view; worse near grazing). We keep
//! the paper's structure (edge texels only, the same gradient maps for the edge detection)
//! but evaluate `grad_t E_s(w) = E_s(Q_t w) - E_s(w)` with `Q_t` the rotation taking this
//! frame's mirror direction to the next frame's, which is the lobe's actual motion.
//! Rows at grazing views (`n . v < MIN_COS_VIEW_NDF`), where the lobe also changes shape
//! quickly, are left out.

use super::edges::EdgeSet;
use crate::brdf::ShadowTable;
use crate::cubemap::CubeGeometry;
use crate::cubemap::CubeMap;
use crate::integral::LobeGeometry;
use crate::ndf::{TabulatedNdf, NDF_SAMPLES};
use crate::nnls::{nnls_monotone_decreasing, NormalEquations};
use glam::{Quat, Vec3};

/// What one point's NDF solve produced.
#[derive(Clone, Copy, Debug)]
pub struct NdfFit {
    /// The normalised NDF; `None` where the gradients carry no specular signal (`Dbar = 0`,
    /// e.g. a diffuse point): the footprint met edges, but the shape is unconstrained.
    pub ndf: Option<TabulatedNdf>,
    /// Projected integral of `Dbar` (luminance specular albedo implied by the gradients).
    pub rho_s_lum: f32,
    /// Frame pairs whose footprint met an edge.
    pub rows: u32,
    /// `sum_t |grad E_s|` over the footprint, the paper's `w_c` confidence.
    pub edge_strength: f32,
}

/// Rows with `n . v` below this are not used (see the module docs).
pub const MIN_COS_VIEW_NDF: f32 = 0.2;

/// One frame pair of one point, as the NDF solve needs it.
#[derive(Clone, Copy, Debug)]
pub struct PairObservation {
    pub normal_world: Vec3,
    pub view_world: Vec3,
    /// The mirror direction in the next frame.
    pub next_mirror_world: Vec3,
    /// `T(t+1) - T(t)` (luminance).
    pub gradient: f32,
}

/// Solves eq. 10 for one point; `None` if no frame pair's footprint met an edge. `enhanced` is the shock-filtered luminance `E_s` at the level of
/// `geo`; `edges` the dominant-edge texels for this point's footprint.
pub fn fit_point(
    pairs: &[PairObservation],
    enhanced: &CubeMap,
    edges: &EdgeSet,
    geo: &CubeGeometry,
    index_geo: &CubeGeometry,
    lambda_rad: f32,
    shadow: &ShadowTable,
) -> Option<NdfFit> {
    let mut eq = NormalEquations::new(NDF_SAMPLES);
    let mut row = [0.0f64; NDF_SAMPLES];
    let mut rows = 0u32;
    let mut strength = 0.0f32;
    let cone = (2.0 * lambda_rad).min(std::f32::consts::PI);
    for pair in pairs {
        let n = pair.normal_world;
        let wo = pair.view_world;
        let co = n.dot(wo);
        if co < MIN_COS_VIEW_NDF {
            continue;
        }
        let r = (2.0 * co * n - wo).normalize();
        let q = Quat::from_rotation_arc(r, pair.next_mirror_world);
        row.fill(0.0);
        let mut any = false;
        let Some(lobe) = LobeGeometry::new(shadow, n, wo, lambda_rad) else {
            continue;
        };
        edges.for_each_in_cone(geo, index_geo, r, cone, |k, _| {
            let wi = geo.direction[k as usize];
            if let Some((theta_h, gf)) = lobe.eval(wi) {
                if let Some((j, f)) = TabulatedNdf::hat_weights(lambda_rad, theta_h) {
                    let g = enhanced.lookup(q * wi).x - enhanced.data[k as usize].x;
                    let c = (gf * geo.solid_angle_sr[k as usize] * g) as f64;
                    row[j] += c * (1.0 - f) as f64;
                    row[j + 1] += c * f as f64;
                    any = true;
                    strength += g.abs();
                }
            }
        });
        if any {
            eq.add_row(&row, pair.gradient as f64, 1.0);
            rows += 1;
        }
    }
    if rows == 0 {
        return None;
    }
    let d = nnls_monotone_decreasing(&eq.ata, &eq.atb, NDF_SAMPLES);
    let mut ndf = TabulatedNdf {
        lambda_rad,
        samples: [0.0; NDF_SAMPLES],
    };
    for k in 0..NDF_SAMPLES {
        ndf.samples[k] = d[k] as f32;
    }
    let rho = ndf.normalize();
    Some(NdfFit {
        ndf: rho.map(|_| ndf),
        rho_s_lum: rho.unwrap_or(0.0),
        rows,
        edge_strength: strength,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::brdf::Microfacet;
    use crate::cubemap::{luminance, CubeMap};
    use crate::envmap::Procedural;
    use crate::integral::{BruteForce, Lighting};
    use crate::recon::edges::{coherence, temporal_gradient, EDGE_INDEX_N};
    use glam::Mat3;

    #[test]
    fn recovers_a_gaussian_ndf_from_synthetic_gradients_under_a_step_edge() {
        // A point on a sphere turning about X under a step-edge environment; the
        // observed gradients come from brute-force forward rendering with the true BRDF,
        // the edge maps from the true (unblurred) lighting.
        let n_map = 64;
        let env_map = Procedural::StepEdge {
            contrast: 4.0,
            normal: Vec3::new(0.0, 1.0, 0.15).normalize(),
        }
        .to_cubemap(n_map);
        let env = Lighting::new(env_map.clone());
        let geo = CubeGeometry::new(n_map);
        let truth_ndf = TabulatedNdf::gaussian(0.08);
        let lambda = truth_ndf.energy_angle_rad(0.995).max(0.2);
        let brdf = Microfacet::new(Vec3::ZERO, Vec3::splat(2.0), truth_ndf);
        let step = 0.01f32;
        let rd = Mat3::from_axis_angle(Vec3::X, step);
        let lum = env_map.map(|c| Vec3::splat(luminance(c)));
        let grad = temporal_gradient(&lum, &geo, rd);
        let r = coherence(&grad, &geo, lambda);
        let rmax = r.iter().cloned().fold(0.0, f32::max);
        let index = CubeMap::new(EDGE_INDEX_N);
        let mask: Vec<bool> = r.iter().map(|v| *v > 0.1 * rmax).collect();
        let edges = EdgeSet::from_mask(&mask, &geo, &index);
        let n0 = Vec3::new(0.0, 0.3, 1.0).normalize();
        let wo = Vec3::Z;
        let mut pairs = Vec::new();
        for t in 0..240 {
            let rot = Mat3::from_axis_angle(Vec3::X, step * t as f32 - 1.2);
            let n1 = rot * n0;
            let n2 = rd * n1;
            let l1 = luminance(BruteForce::eval_one(&env, &brdf, n1, wo));
            let l2 = luminance(BruteForce::eval_one(&env, &brdf, n2, wo));
            pairs.push(PairObservation {
                normal_world: n1,
                view_world: wo,
                next_mirror_world: (2.0 * n2.dot(wo) * n2 - wo).normalize(),
                gradient: l2 - l1,
            });
        }
        let index_geo = CubeGeometry::new(EDGE_INDEX_N);
        let fit = fit_point(&pairs, &lum, &edges, &geo, &index_geo, lambda, &brdf.shadow).unwrap();
        assert!(fit.rows > 10);
        // Compare the normalised NDFs on a common grid (relative L2 weighted by the
        // projected measure).
        let (mut num, mut den) = (0.0f64, 0.0f64);
        for i in 0..200 {
            let t = (i as f32 + 0.5) / 200.0 * lambda;
            let w = (t.sin() * t.cos()) as f64;
            num += w * ((fit.ndf.unwrap().eval(t) - truth_ndf.eval(t)) as f64).powi(2);
            den += w * (truth_ndf.eval(t) as f64).powi(2);
        }
        let err = (num / den).sqrt();
        assert!(err < 0.2, "NDF relative error {err}");
        // The design includes G F / (4 cos_o), so the integral of Dbar is rho_s itself.
        assert!((fit.rho_s_lum - 2.0).abs() < 0.3, "rho {}", fit.rho_s_lum);
    }
}
