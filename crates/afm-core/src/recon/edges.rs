//! §4.1 robust discontinuity detection: the lighting is blurred by a spherical Gaussian
//! (0.01 sr), sharpened by the shock filter of eq. 11 until it changes by less than 1%,
//! and its temporal gradient in each point's local frame (eq. 12) is kept only where the
//! gradients of a footprint-sized neighbourhood agree (`r > tau_r`, eq. 13).
//!
//! The temporal gradient in a point's local frame is the same map for every point of a
//! rigid object: with `R_t` the object's rotation, local direction `w` sees world
//! direction `R_t w`, so `grad_t E(R_t w) = E(R_{t+1} w) - E(R_t w)`, which at the world
//! direction `w' = R_t w` is `E(Rd w') - E(w')` with `Rd = R_{t+1} R_t^-1`. It depends only
//! on the frame-to-frame rotation `Rd`, so captures with a few constant rotation speeds need
//! only a few gradient maps; [`DeltaRotations`] groups frame pairs by `Rd`.

use crate::cubemap::{luminance, CubeGeometry, CubeMap};
use glam::{Mat3, Quat, Vec3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// The luminance of a map, as a scalar map stored in all three channels.
pub fn luminance_map(map: &CubeMap) -> CubeMap {
    map.map(|c| Vec3::splat(luminance(c)))
}

/// When the shock filter has converged (§4.1: "until the relative change is below 1%").
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ShockStop {
    /// The map's relative change in one step (summed over texels), as the
    /// initialisation's 1D filter tests it.
    Global,
    /// Every texel's relative change in one step: the default, and what parameter files
    /// without the key get.
    #[default]
    EveryTexel,
}

/// The shock filter of eq. 11, `E <- E - sign(lap E) |grad E| dt`, iterated until one
/// step changes the map by less than `tol` (the paper's 1%) or for `max_steps` steps. With
/// [`ShockStop::Global`] the change is the step's summed absolute change over the map's
/// summed absolute value (the 1D filter's test, [`crate::recon::init::shock_filter_1d`]);
/// with [`ShockStop::EveryTexel`] no texel may change by more than `tol` of its value,
/// which on recovered lightings takes 58-130 steps. The global test depends on how much of
/// the map lies near an edge: a single step edge changes a 64-texel map by less than 1% in
/// the first step. `dt` is half the texel angle (a CFL-stable step for unit-speed fronts).
/// Returns the filtered map and the number of steps.
pub fn shock_filter(
    map: &CubeMap,
    tol: f32,
    max_steps: usize,
    stop: ShockStop,
) -> (CubeMap, usize) {
    let geo = CubeGeometry::new(map.n);
    let mut e = map.clone();
    for step in 1..=max_steps {
        let next: Vec<Vec3> = geo
            .direction
            .par_iter()
            .zip(&geo.solid_angle_sr)
            .enumerate()
            .map(|(k, (&d, &sa))| shock_step(&e, k, d, sa.sqrt()))
            .collect();
        let change = match stop {
            ShockStop::Global => {
                let moved: f32 = next
                    .iter()
                    .zip(&e.data)
                    .map(|(a, b)| (*a - *b).abs().element_sum())
                    .sum();
                let total: f32 = e.data.iter().map(|v| v.abs().element_sum()).sum();
                if total > 0.0 {
                    moved / total
                } else {
                    0.0
                }
            }
            // No texel may change by more than `tol` of its value (texels darker than 1%
            // of the mean count at that floor, so black regions cannot stall it).
            ShockStop::EveryTexel => {
                let mean =
                    e.data.iter().map(|v| v.element_sum()).sum::<f32>() / (3 * e.len()) as f32;
                let floor = 0.01 * mean.max(1e-12);
                next.iter()
                    .zip(&e.data)
                    .map(|(a, b)| ((*a - *b).abs() / (b.abs() + Vec3::splat(floor))).max_element())
                    .fold(0.0f32, f32::max)
            }
        };
        e.data = next;
        if change < tol {
            return (e, step);
        }
    }
    (e, max_steps)
}

/// One explicit step of eq. 11 at texel `k`: upwind (minmod) gradient magnitude along two
/// tangent axes at one texel's distance `h`, the sign of the 5-point Laplacian, and a step
/// of `h / 2`, so a texel moves by at most half a one-sided difference, which keeps the
/// scheme monotone (no new extrema) where central differences would ring.
fn shock_step(e: &CubeMap, k: usize, d: Vec3, h: f32) -> Vec3 {
    let (t1, t2) = crate::cubemap::tangent_frame(d);
    let th = h.tan();
    let e0 = e.data[k];
    let xp = e.lookup((d + t1 * th).normalize());
    let xm = e.lookup((d - t1 * th).normalize());
    let yp = e.lookup((d + t2 * th).normalize());
    let ym = e.lookup((d - t2 * th).normalize());
    let minmod = |a: f32, b: f32| {
        if a * b > 0.0 {
            a.abs().min(b.abs())
        } else {
            0.0
        }
    };
    let mut out = e0;
    for c in 0..3 {
        let gx = minmod(xp[c] - e0[c], e0[c] - xm[c]);
        let gy = minmod(yp[c] - e0[c], e0[c] - ym[c]);
        let g = (gx * gx + gy * gy).sqrt();
        let lap = xp[c] + xm[c] + yp[c] + ym[c] - 4.0 * e0[c];
        out[c] = (e0[c] - lap.signum() * g * 0.5).max(0.0);
    }
    out
}

/// Blur (`blur_sr` steradians) then shock-filter: the enhanced lighting `E_s`.
pub fn enhance(
    map: &CubeMap,
    blur_sr: f32,
    tol: f32,
    max_steps: usize,
    stop: ShockStop,
) -> (CubeMap, usize) {
    let geo = CubeGeometry::new(map.n);
    shock_filter(&map.blur(&geo, blur_sr), tol, max_steps, stop)
}

/// Frame pairs grouped by their world-space rotation `Rd = R_{t+1} R_t^-1`.
#[derive(Clone, Debug)]
pub struct DeltaRotations {
    /// The distinct rotations.
    pub rotations: Vec<Mat3>,
    /// For each frame `t < frames - 1`, the index of its pair's rotation.
    pub of_pair: Vec<u32>,
}

impl DeltaRotations {
    /// Groups consecutive-frame rotations that differ by less than `tol_rad`.
    pub fn new(frame_rotations: &[Mat3], tol_rad: f32) -> DeltaRotations {
        let mut quats: Vec<Quat> = Vec::new();
        let mut of_pair = Vec::new();
        for t in 0..frame_rotations.len().saturating_sub(1) {
            let rd = frame_rotations[t + 1] * frame_rotations[t].transpose();
            let q = Quat::from_mat3(&rd).normalize();
            let found = quats.iter().position(|p| p.angle_between(q) < tol_rad);
            let id = match found {
                Some(i) => i,
                None => {
                    quats.push(q);
                    quats.len() - 1
                }
            };
            of_pair.push(id as u32);
        }
        DeltaRotations {
            rotations: quats.iter().map(|q| Mat3::from_quat(*q)).collect(),
            of_pair,
        }
    }
}

/// The temporal gradient `E(Rd w) - E(w)` of a scalar map at every texel.
pub fn temporal_gradient(map: &CubeMap, geo: &CubeGeometry, rd: Mat3) -> Vec<f32> {
    geo.direction
        .par_iter()
        .enumerate()
        .map(|(k, d)| map.lookup(rd * *d).x - map.data[k].x)
        .collect()
}

/// `r` of eq. 13 at every texel: `|sum_N g| / (sum_N |g| + 0.5)` over the disc of radius
/// `radius_rad` (the NDF footprint). The `0.5` is in units of the lighting, which the
/// reconstruction normalises to a mean luminance of 1 (so it plays the role it has in
/// Xu and Jia's image-domain formula on [0, 1] images).
pub fn coherence(grad: &[f32], geo: &CubeGeometry, radius_rad: f32) -> Vec<f32> {
    (0..geo.len())
        .into_par_iter()
        .map(|k| {
            let (mut sum, mut abs) = (0.0f32, 0.0f32);
            geo.for_each_in_cone(geo.direction[k], radius_rad, |j| {
                sum += grad[j];
                abs += grad[j].abs();
            });
            sum.abs() / (abs + 0.5)
        })
        .collect()
}

/// The dominant-edge texels of one footprint size (`r > tau` for some frame-pair
/// rotation), with a coarse spatial index.
#[derive(Clone, Debug)]
pub struct EdgeSet {
    /// Texel indices at the gradient level (the second field is unused, kept 0).
    pub texels: Vec<(u32, f32)>,
    /// For each texel of the coarse index level, the range into `order`.
    pub cell_start: Vec<u32>,
    /// `texels` indices sorted by coarse cell.
    pub order: Vec<u32>,
}

/// Edge length of the coarse spatial index over edge texels.
pub const EDGE_INDEX_N: usize = 8;

impl EdgeSet {
    /// Indexes the texels where `mask` is set.
    pub fn from_mask(mask: &[bool], geo: &CubeGeometry, index: &CubeMap) -> Self {
        let texels: Vec<(u32, f32)> = (0..mask.len())
            .filter(|&k| mask[k])
            .map(|k| (k as u32, 0.0))
            .collect();
        let cells = index.len();
        let cell_of: Vec<usize> = texels
            .iter()
            .map(|(k, _)| index.texel_of(geo.direction[*k as usize]))
            .collect();
        let mut counts = vec![0u32; cells + 1];
        for &c in &cell_of {
            counts[c + 1] += 1;
        }
        for c in 0..cells {
            counts[c + 1] += counts[c];
        }
        let mut fill = counts.clone();
        let mut order = vec![0u32; texels.len()];
        for (i, &c) in cell_of.iter().enumerate() {
            order[fill[c] as usize] = i as u32;
            fill[c] += 1;
        }
        EdgeSet {
            texels,
            cell_start: counts,
            order,
        }
    }

    /// Number of edge texels.
    pub fn len(&self) -> usize {
        self.texels.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.texels.is_empty()
    }

    /// Calls `f(texel, gradient)` for the edge texels within `half_angle` of `axis`
    /// (`index_geo` is the geometry of the coarse index level; `geo` of the texels').
    pub fn for_each_in_cone(
        &self,
        geo: &CubeGeometry,
        index_geo: &CubeGeometry,
        axis: Vec3,
        half_angle_rad: f32,
        mut f: impl FnMut(u32, f32),
    ) {
        if self.texels.is_empty() {
            return;
        }
        // A coarse cell's texels lie within its circumradius (about 0.9 * its edge angle
        // at the cube corners) of its centre.
        let cell_radius = 1.0 * std::f32::consts::FRAC_PI_2 / index_geo.n as f32 * 1.25;
        let cos_lim = half_angle_rad.min(std::f32::consts::PI).cos();
        index_geo.for_each_in_cone(axis, half_angle_rad + cell_radius, |c| {
            let (a, b) = (self.cell_start[c] as usize, self.cell_start[c + 1] as usize);
            for &i in &self.order[a..b] {
                let (k, g) = self.texels[i as usize];
                if geo.direction[k as usize].dot(axis) >= cos_lim {
                    f(k, g);
                }
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::envmap::Procedural;

    /// Mean absolute difference between a map and a reference over texels near the edge.
    fn edge_error(map: &CubeMap, truth: &CubeMap, geo: &CubeGeometry, normal: Vec3) -> f64 {
        let mut acc = 0.0f64;
        let mut n = 0;
        for (k, d) in geo.direction.iter().enumerate() {
            if d.dot(normal).abs() < 0.3 {
                acc += (map.data[k].x - truth.data[k].x).abs() as f64;
                n += 1;
            }
        }
        acc / n as f64
    }

    /// A contrast-4 step edge on a 64-texel map (its normal, the map, the map's geometry)
    /// and the same map blurred over 0.03 sr.
    fn blurred_step() -> (Vec3, CubeMap, CubeGeometry, CubeMap) {
        let normal = Vec3::new(0.2, 1.0, 0.3).normalize();
        let step = Procedural::StepEdge {
            contrast: 4.0,
            normal,
        }
        .to_cubemap(64);
        let geo = CubeGeometry::new(64);
        let blurred = step.blur(&geo, 0.03);
        (normal, step, geo, blurred)
    }

    #[test]
    fn shock_filter_sharpens_a_blurred_step_back_to_a_step() {
        let (normal, step, geo, blurred) = blurred_step();
        let (sharp, steps) = shock_filter(&blurred, 0.01, 60, ShockStop::EveryTexel);
        let before = edge_error(&blurred, &step, &geo, normal);
        let after = edge_error(&sharp, &step, &geo, normal);
        assert!(
            steps >= 2,
            "the filter must run until convergence, ran {steps}"
        );
        assert!(after < 0.5 * before, "edge error {before} -> {after}");
        // Away from the edge the plateaus keep their values.
        for (k, d) in geo.direction.iter().enumerate() {
            let s = d.dot(normal);
            if s > 0.5 {
                assert!((sharp.data[k].x - 4.0).abs() < 0.05);
            } else if s < -0.5 {
                assert!((sharp.data[k].x - 1.0).abs() < 0.05);
            }
        }
    }

    /// The global test stops at the first step whose summed change is below `tol` of the
    /// map's summed value (checked here step by step from outside the filter), long before
    /// every texel settles, and the step is still restored.
    #[test]
    fn the_global_shock_stop_ends_at_the_first_step_below_the_tolerance() {
        let (normal, step, geo, blurred) = blurred_step();
        // One edge moves a small share of a map's texels, so the summed change is small
        // from the first step: a tighter tolerance than the default makes several steps.
        const TOL: f32 = 0.001;
        let (sharp, steps) = shock_filter(&blurred, TOL, 200, ShockStop::Global);
        let (_, every) = shock_filter(&blurred, TOL, 200, ShockStop::EveryTexel);
        assert!(
            steps >= 2 && steps < every,
            "global {steps}, every texel {every}"
        );
        let relative_change = |a: &CubeMap, b: &CubeMap| -> f64 {
            let moved: f64 = a
                .data
                .iter()
                .zip(&b.data)
                .map(|(x, y)| (*x - *y).abs().element_sum() as f64)
                .sum();
            moved
                / b.data
                    .iter()
                    .map(|v| v.abs().element_sum() as f64)
                    .sum::<f64>()
        };
        let mut e = blurred.clone();
        for k in 1..=steps {
            let (next, _) = shock_filter(&e, 0.0, 1, ShockStop::EveryTexel);
            let change = relative_change(&next, &e);
            if k < steps {
                assert!(change >= TOL as f64, "step {k} changed {change}");
            } else {
                assert!(change < TOL as f64, "last step changed {change}");
                assert_eq!(next.data, sharp.data);
            }
            e = next;
        }
        let before = edge_error(&blurred, &step, &geo, normal);
        let after = edge_error(&sharp, &step, &geo, normal);
        assert!(after < 0.5 * before, "edge error {before} -> {after}");
    }

    #[test]
    fn temporal_gradient_of_a_rotating_step_lies_on_the_edge() {
        let normal = Vec3::Y;
        let step = Procedural::StepEdge {
            contrast: 3.0,
            normal,
        }
        .to_cubemap(32);
        let geo = CubeGeometry::new(32);
        let rd = Mat3::from_axis_angle(Vec3::X, 0.05);
        let g = temporal_gradient(&step, &geo, rd);
        for (k, d) in geo.direction.iter().enumerate() {
            if d.y.abs() > 0.25 {
                assert!(g[k].abs() < 1e-3, "gradient away from the edge at {d:?}");
            }
        }
        assert!(g.iter().any(|v| v.abs() > 0.5));
        // Coherence is high on the edge (gradients agree in sign) and low elsewhere.
        let r = coherence(&g, &geo, 0.2);
        let max = r.iter().cloned().fold(0.0, f32::max);
        assert!(max > 0.5, "max r {max}");
    }

    #[test]
    fn delta_rotations_group_constant_speed_turns() {
        let rots: Vec<Mat3> = (0..20)
            .map(|f| {
                if f < 10 {
                    Mat3::from_axis_angle(Vec3::X, 0.1 * f as f32)
                } else {
                    Mat3::from_axis_angle(Vec3::Y, 0.1 * (f - 10) as f32)
                }
            })
            .collect();
        let d = DeltaRotations::new(&rots, 1e-3);
        // Pairs 0..8 about X, pair 9 the switch, pairs 10..18 about Y.
        assert_eq!(d.rotations.len(), 3);
        assert!(d.of_pair[..9].iter().all(|&i| i == d.of_pair[0]));
        assert!(d.of_pair[10..].iter().all(|&i| i == d.of_pair[10]));
    }

    #[test]
    fn edge_set_cone_query_matches_brute_force() {
        let geo = CubeGeometry::new(32);
        let index = CubeMap::new(EDGE_INDEX_N);
        let index_geo = CubeGeometry::new(EDGE_INDEX_N);
        let grad: Vec<f32> = geo.direction.iter().map(|d| (d.x * 7.0).sin()).collect();
        let mask: Vec<bool> = grad.iter().map(|g| *g > 0.5).collect();
        let set = EdgeSet::from_mask(&mask, &geo, &index);
        for axis in [Vec3::X, Vec3::new(0.3, -0.8, 0.5).normalize()] {
            let mut got = Vec::new();
            set.for_each_in_cone(&geo, &index_geo, axis, 0.4, |k, _| got.push(k));
            got.sort_unstable();
            let want: Vec<u32> = (0..grad.len() as u32)
                .filter(|&k| {
                    grad[k as usize] > 0.5 && geo.direction[k as usize].dot(axis) >= 0.4f32.cos()
                })
                .collect();
            assert_eq!(got, want);
        }
    }
}
