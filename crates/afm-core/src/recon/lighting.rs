//! §4.3 lighting recovery: eq. 16,
//!
//! `argmin_E sum_t sum_x w(x) |I - L|^2 + lambda |grad E|^0.8 (+ lambda_reg min E, §6.2)`
//!
//! solved at each level of the dyadic cube-map pyramid by the stochastic random-walk
//! deconvolution of Algorithm 1 (after Gregson et al. 2013), coarse to fine. The diffuse
//! part of each observation (computed from the previous scale's lighting) is removed first,
//! so the forward operator is the sparse specular kernel: each observation row touches only
//! the texels of its lobe's footprint. Rows are stored both by row and by texel (column):
//! a proposed change of `psi` at texel `m` changes the data term by
//! `sum_{i in col m} w_i (-2 psi k_im r_i + psi^2 k_im^2)`, and an accepted change updates
//! the residuals of exactly those rows.
//!
//! Scales (the paper gives none; chosen so the paper's constants keep their meaning): the
//! data term is divided by `sum w I^2`, the prior is the mean over texels of
//! `sum_{4 neighbours} |E_m - E_j|^0.8 / 2` divided by `mean(E)^0.8`, the min term is
//! `min(E) / mean(E)`; the quantum `psi` is a fraction of the channel's mean radiance.

use crate::brdf::{specular_geometry, Microfacet, FRESNEL_IOR};
use crate::cubemap::{CubeGeometry, CubeMap};
use crate::synth::Rng;
use glam::Vec3;
use rayon::prelude::*;

/// Parameters of Algorithm 1 and eq. 16 (defaults are the paper's).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct WalkParams {
    /// Outer iterations `N` (100).
    pub iterations: usize,
    /// Reset probability `Xi` (0.0005).
    pub reset_probability: f32,
    /// Minimum acceptance rate `A` (0.4).
    pub min_acceptance: f32,
    /// Lighting quantum `psi` as a fraction of the mean radiance (0.05).
    pub quantum: f32,
    /// Quantum modifier `gamma` (0.5).
    pub quantum_modifier: f32,
    /// Weight `lambda` of the `|grad E|^0.8` prior (0.01).
    pub lambda: f32,
    /// Exponent of the sparse gradient prior (0.8).
    pub exponent: f32,
    /// Weight `lambda_reg` of the minimum-intensity term (0.01).
    pub lambda_reg: f32,
    /// Work cap: column entries visited per level and channel. With `K` = texel count
    /// proposals per outer iteration, fine levels would cost far more than the rest of
    /// the reconstruction; where `N * K * mean column length` exceeds this, `N` is
    /// reduced (reported in the statistics).
    pub max_work_per_level: f64,
    /// Projected-gradient iterations that precede the random walk at every level (not
    /// in the paper; 0 turns them off). Algorithm 1 moves one texel by one quantum per
    /// accepted step, so on fine levels its budget runs out long before the lighting
    /// settles; a few dozen projected Barzilai-Borwein steps on the same objective (the
    /// `|d|^0.8` prior smoothed at 1% of the mean) bring it close first, and the walk,
    /// which only accepts decreases of the exact objective, refines from there.
    pub presolve_iterations: usize,
}

impl Default for WalkParams {
    fn default() -> Self {
        WalkParams {
            iterations: 100,
            reset_probability: 0.0005,
            min_acceptance: 0.4,
            quantum: 0.05,
            quantum_modifier: 0.5,
            lambda: 0.01,
            exponent: 0.8,
            lambda_reg: 0.01,
            max_work_per_level: 2e7,
            presolve_iterations: 40,
        }
    }
}

/// Most children per texel edge when integrating a kernel on a finer level.
pub const MAX_KERNEL_SPLIT: usize = 16;
/// Finest level the kernel integration descends to.
pub const MAX_KERNEL_N: usize = 512;

/// One observation for the lighting solve.
#[derive(Clone, Copy, Debug)]
pub struct LightingObservation {
    pub normal_world: Vec3,
    pub view_world: Vec3,
    /// Observed radiance with the diffuse part removed.
    pub specular_observed: Vec3,
    /// `w(x) = w_c w_d w_s` of the point.
    pub weight: f32,
    /// Index of the point's BRDF.
    pub material: u32,
}

/// The sparse forward operator at one level.
pub struct LightingProblem {
    pub n: usize,
    geo: CubeGeometry,
    obs: Vec<LightingObservation>,
    rho_s: Vec<Vec3>,
    row_start: Vec<u32>,
    row_texel: Vec<u32>,
    row_value: Vec<f32>,
    col_start: Vec<u32>,
    col_row: Vec<u32>,
    col_value: Vec<f32>,
    neighbours: Vec<[u32; 4]>,
}

/// Statistics of one level's solve.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LevelStats {
    pub n: usize,
    pub rows: usize,
    pub kernel_entries: usize,
    pub outer_iterations: usize,
    pub objective_before: f64,
    pub objective_after: f64,
    pub accepted: u64,
    pub final_quantum: f32,
}

/// Face-local 4-neighbours of every texel (across seams through the adjacent face).
fn neighbour_table(geo: &CubeGeometry) -> Vec<[u32; 4]> {
    let n = geo.n;
    let map = CubeMap::new(n);
    (0..geo.len())
        .map(|k| {
            let face = k / (n * n);
            let j = (k / n) % n;
            let i = k % n;
            let mut out = [0u32; 4];
            for (slot, (di, dj)) in [(1i64, 0i64), (-1, 0), (0, 1), (0, -1)].iter().enumerate() {
                let (ii, jj) = (i as i64 + di, j as i64 + dj);
                out[slot] = if ii >= 0 && jj >= 0 && ii < n as i64 && jj < n as i64 {
                    map.index(face, ii as usize, jj as usize) as u32
                } else {
                    let s = 2.0 * (ii as f32 + 0.5) / n as f32 - 1.0;
                    let t = 2.0 * (jj as f32 + 0.5) / n as f32 - 1.0;
                    map.texel_of(crate::cubemap::face_to_direction(face, s, t).normalize()) as u32
                };
            }
            out
        })
        .collect()
}

impl LightingProblem {
    /// Builds the kernel `k_im / rho_s = integral over texel m of D(theta_h) G F / (4 cos_o) dw`
    /// of every observation over the texels of level `n`.
    ///
    /// A sharp lobe varies within one coarse texel, and sampling the kernel at texel
    /// centres alone aliases it (a lobe that falls between centres gets no kernel at all).
    /// Texels near the lobe's core are therefore integrated on their children at a finer
    /// level whose texels are no wider than the core's half width at half maximum, each
    /// child spread over the coarse texels by the weights of the bilinear lookup: the row
    /// is then exactly the lobe's integral of the bilinearly interpolated lighting, which
    /// is what the lighting means everywhere else (it is stored upsampled).
    pub fn new(n: usize, obs: Vec<LightingObservation>, materials: &[Microfacet]) -> Self {
        let geo = CubeGeometry::new(n);
        let texel = std::f32::consts::FRAC_PI_2 / n as f32;
        // Subdivision factor per material, and the fine geometries it needs.
        let split: Vec<usize> = materials
            .iter()
            .map(|m| {
                let hw = m.ndf.half_max_rad().max(1e-4);
                // A w_i lobe is about twice as wide as its NDF; children no wider than hw.
                let s = (texel / hw).ceil().max(1.0) as usize;
                s.next_power_of_two()
                    .min(MAX_KERNEL_SPLIT)
                    .min((MAX_KERNEL_N / n).max(1))
            })
            .collect();
        let mut levels: Vec<usize> = split.iter().filter(|&&s| s > 1).cloned().collect();
        levels.sort_unstable();
        levels.dedup();
        let fine: Vec<(usize, CubeGeometry)> = levels
            .par_iter()
            .map(|&s| (s, CubeGeometry::new(n * s)))
            .collect();
        let coarse = CubeMap::new(n);
        let rows: Vec<Vec<(u32, f32)>> = obs
            .par_iter()
            .map(|o| {
                let m = &materials[o.material as usize];
                let nrm = o.normal_world;
                let wo = o.view_world;
                let co = nrm.dot(wo);
                let mut out = Vec::new();
                if co <= 1e-3 {
                    return out;
                }
                let r = (2.0 * co * nrm - wo).normalize();
                let cone = (2.0 * m.ndf.lambda_rad + 1.5 * texel).min(std::f32::consts::PI);
                let s = split[o.material as usize];
                let fgeo = fine.iter().find(|(f, _)| *f == s).map(|(_, g)| g);
                // Texels whose centre lies within this angle of r hold the core.
                let core_cos = (6.0 * m.ndf.half_max_rad() + 1.5 * texel)
                    .min(std::f32::consts::PI)
                    .cos();
                let kernel = |wi: Vec3, dw: f32| -> f32 {
                    match specular_geometry(&m.shadow, nrm, wi, wo, FRESNEL_IOR) {
                        Some((th, gf)) => m.ndf.eval(th) * gf * dw,
                        None => 0.0,
                    }
                };
                geo.for_each_in_cone(r, cone, |k| {
                    let wi = geo.direction[k];
                    match fgeo {
                        Some(fg) if wi.dot(r) >= core_cos => {
                            let face = k / (n * n);
                            let j = (k / n) % n;
                            let i = k % n;
                            let fnn = n * s;
                            for b in 0..s {
                                for a in 0..s {
                                    let c = face * fnn * fnn + (j * s + b) * fnn + (i * s + a);
                                    let v = kernel(fg.direction[c], fg.solid_angle_sr[c]);
                                    if v > 0.0 {
                                        coarse.bilinear_taps(fg.direction[c], |t, w| {
                                            out.push((t as u32, v * w));
                                        });
                                    }
                                }
                            }
                        }
                        _ => {
                            let v = kernel(wi, geo.solid_angle_sr[k]);
                            if v > 0.0 {
                                out.push((k as u32, v));
                            }
                        }
                    }
                });
                // Merge the taps per texel.
                out.sort_unstable_by_key(|e| e.0);
                let mut merged: Vec<(u32, f32)> = Vec::with_capacity(out.len());
                for (t, v) in out {
                    match merged.last_mut() {
                        Some(last) if last.0 == t => last.1 += v,
                        _ => merged.push((t, v)),
                    }
                }
                merged
            })
            .collect();
        let mut row_start = Vec::with_capacity(rows.len() + 1);
        row_start.push(0u32);
        let total: usize = rows.iter().map(|r| r.len()).sum();
        let mut row_texel = Vec::with_capacity(total);
        let mut row_value = Vec::with_capacity(total);
        for r in &rows {
            for &(k, v) in r {
                row_texel.push(k);
                row_value.push(v);
            }
            row_start.push(row_texel.len() as u32);
        }
        // Transpose.
        let mut col_start = vec![0u32; geo.len() + 1];
        for &k in &row_texel {
            col_start[k as usize + 1] += 1;
        }
        for k in 0..geo.len() {
            col_start[k + 1] += col_start[k];
        }
        let mut fill = col_start.clone();
        let mut col_row = vec![0u32; total];
        let mut col_value = vec![0f32; total];
        for i in 0..rows.len() {
            for e in row_start[i] as usize..row_start[i + 1] as usize {
                let k = row_texel[e] as usize;
                let slot = fill[k] as usize;
                col_row[slot] = i as u32;
                col_value[slot] = row_value[e];
                fill[k] += 1;
            }
        }
        let rho_s = obs
            .iter()
            .map(|o| materials[o.material as usize].rho_s)
            .collect();
        let neighbours = neighbour_table(&geo);
        LightingProblem {
            n,
            geo,
            obs,
            rho_s,
            row_start,
            row_texel,
            row_value,
            col_start,
            col_row,
            col_value,
            neighbours,
        }
    }

    /// Number of kernel entries.
    pub fn entries(&self) -> usize {
        self.row_texel.len()
    }

    /// Predicted specular radiance of every row under `env` (same level).
    pub fn predict(&self, env: &CubeMap) -> Vec<Vec3> {
        (0..self.obs.len())
            .into_par_iter()
            .map(|i| {
                let mut acc = Vec3::ZERO;
                for e in self.row_start[i] as usize..self.row_start[i + 1] as usize {
                    acc += env.data[self.row_texel[e] as usize] * self.row_value[e];
                }
                acc * self.rho_s[i]
            })
            .collect()
    }

    /// Runs Algorithm 1 from `init` (at this level); returns the lighting and statistics.
    pub fn solve(
        &self,
        init: &CubeMap,
        params: &WalkParams,
        sigma_rad: f32,
        seed: u64,
    ) -> (CubeMap, LevelStats) {
        assert_eq!(init.n, self.n);
        let k_texels = self.geo.len();
        let mean_col = self.entries() as f64 / k_texels as f64;
        let per_outer = k_texels as f64 * (mean_col + 8.0);
        let outer = ((params.max_work_per_level / per_outer.max(1.0)) as usize)
            .clamp(1, params.iterations.max(1));
        let mut out = init.clone();
        let mut stats = LevelStats {
            n: self.n,
            rows: self.obs.len(),
            kernel_entries: self.entries(),
            outer_iterations: outer,
            ..Default::default()
        };
        let pred = self.predict(init);
        let mut before = 0.0;
        let mut after = 0.0;
        let channels: Vec<(Vec<f32>, f64, f64, u64, f32)> = (0..3)
            .into_par_iter()
            .map(|c| {
                let e0: Vec<f32> = init.data.iter().map(|v| v[c]).collect();
                let res0: Vec<f32> = self
                    .obs
                    .iter()
                    .zip(&pred)
                    .map(|(o, p)| o.specular_observed[c] - p[c])
                    .collect();
                let (e0, res0) = self.presolve_channel(c, e0, res0, params);
                self.walk_channel(
                    c,
                    e0,
                    res0,
                    params,
                    outer,
                    sigma_rad,
                    seed ^ (c as u64 * 0x9E37),
                )
            })
            .collect();
        for (c, (e, b, a, acc, q)) in channels.into_iter().enumerate() {
            for (k, v) in e.into_iter().enumerate() {
                out.data[k][c] = v;
            }
            before += b / 3.0;
            after += a / 3.0;
            stats.accepted += acc;
            stats.final_quantum = stats.final_quantum.max(q);
        }
        stats.objective_before = before;
        stats.objective_after = after;
        (out, stats)
    }

    /// Eq. 16's data term `sum w r^2 / z` and its prior `sum_{m, 4 neighbours}
    /// (d^2 + eps2)^(exponent / 2) / 2` (the exact `|d|^exponent` at `eps2 = 0`).
    fn data_and_prior(
        &self,
        e: &[f32],
        res: &[f32],
        w: &[f32],
        z: f64,
        exponent: f32,
        eps2: f64,
    ) -> (f64, f64) {
        let data: f64 = res
            .iter()
            .zip(w)
            .map(|(r, wi)| (wi * r * r) as f64)
            .sum::<f64>()
            / z;
        let half_p = 0.5 * exponent as f64;
        let mut prior = 0.0f64;
        for (m, nb) in self.neighbours.iter().enumerate() {
            for &j in nb {
                let d = (e[m] - e[j as usize]) as f64;
                prior += 0.5 * (d * d + eps2).powf(half_p);
            }
        }
        (data, prior)
    }

    /// `sum_i w_i rho_i k_im x_i` for every texel `m` (the operator's transpose).
    fn transpose_apply(&self, rho: &[f32], w: &[f32], x: &[f32]) -> Vec<f32> {
        (0..self.geo.len())
            .into_par_iter()
            .map(|m| {
                let mut acc = 0.0f32;
                for j in self.col_start[m] as usize..self.col_start[m + 1] as usize {
                    let i = self.col_row[j] as usize;
                    acc += w[i] * rho[i] * self.col_value[j] * x[i];
                }
                acc
            })
            .collect()
    }

    /// `rho_i (K e)_i` for every row.
    fn apply(&self, rho: &[f32], e: &[f32]) -> Vec<f32> {
        (0..self.obs.len())
            .into_par_iter()
            .map(|i| {
                let mut acc = 0.0f32;
                for k in self.row_start[i] as usize..self.row_start[i + 1] as usize {
                    acc += e[self.row_texel[k] as usize] * self.row_value[k];
                }
                acc * rho[i]
            })
            .collect()
    }

    /// Projected Barzilai-Borwein descent on eq. 16 with the prior smoothed (see
    /// [`WalkParams::presolve_iterations`]); returns the lighting and its residuals.
    fn presolve_channel(
        &self,
        c: usize,
        mut e: Vec<f32>,
        mut res: Vec<f32>,
        p: &WalkParams,
    ) -> (Vec<f32>, Vec<f32>) {
        if p.presolve_iterations == 0 || self.obs.is_empty() {
            return (e, res);
        }
        let k_texels = e.len();
        let w: Vec<f32> = self.obs.iter().map(|o| o.weight).collect();
        let rho: Vec<f32> = self.rho_s.iter().map(|r| r[c]).collect();
        let y: Vec<f32> = self.obs.iter().map(|o| o.specular_observed[c]).collect();
        let z: f64 = y
            .iter()
            .zip(&w)
            .map(|(v, wi)| (wi * v * v) as f64)
            .sum::<f64>()
            .max(1e-30);
        let mean_e = (e.iter().map(|v| *v as f64).sum::<f64>() / k_texels as f64).max(1e-12);
        let prior_scale = p.lambda as f64 / (k_texels as f64 * mean_e.powf(p.exponent as f64));
        let eps2 = (0.01 * mean_e).powi(2);
        let half_p = 0.5 * p.exponent as f64;
        let f_of = |e: &[f32], res: &[f32]| -> f64 {
            let (data, prior) = self.data_and_prior(e, res, &w, z, p.exponent, eps2);
            data + prior * prior_scale
        };
        let grad_of = |e: &[f32], res: &[f32]| -> Vec<f32> {
            let g = self.transpose_apply(&rho, &w, res);
            (0..k_texels)
                .map(|m| {
                    let mut gp = 0.0f64;
                    for &j in &self.neighbours[m] {
                        let d = (e[m] - e[j as usize]) as f64;
                        // Both (m, j) and (j, m) terms carry d: 2 * 0.5 * phi'(d).
                        gp += p.exponent as f64 * d * (d * d + eps2).powf(half_p - 1.0);
                    }
                    (-2.0 * g[m] as f64 / z + prior_scale * gp) as f32
                })
                .collect()
        };
        let mut f = f_of(&e, &res);
        let mut g = grad_of(&e, &res);
        // First step: a fraction of the mean over the gradient's size.
        let gmax = g.iter().fold(0.0f32, |a, b| a.max(b.abs())).max(1e-30);
        let mut step = (0.05 * mean_e as f32) / gmax;
        for _ in 0..p.presolve_iterations {
            let mut accepted = false;
            for _ in 0..20 {
                let e_new: Vec<f32> = e
                    .iter()
                    .zip(&g)
                    .map(|(v, gv)| (v - step * gv).max(0.0))
                    .collect();
                let pred = self.apply(&rho, &e_new);
                let res_new: Vec<f32> = y.iter().zip(&pred).map(|(a, b)| a - b).collect();
                let f_new = f_of(&e_new, &res_new);
                if f_new <= f {
                    let g_new = grad_of(&e_new, &res_new);
                    // Barzilai-Borwein (BB1) step for the next iteration.
                    let (mut ss, mut sy) = (0.0f64, 0.0f64);
                    for m in 0..k_texels {
                        let sd = (e_new[m] - e[m]) as f64;
                        let yd = (g_new[m] - g[m]) as f64;
                        ss += sd * sd;
                        sy += sd * yd;
                    }
                    step = if sy > 0.0 {
                        (ss / sy) as f32
                    } else {
                        step * 2.0
                    };
                    e = e_new;
                    res = res_new;
                    f = f_new;
                    g = g_new;
                    accepted = true;
                    break;
                }
                step *= 0.3;
            }
            if !accepted {
                break;
            }
        }
        (e, res)
    }

    #[allow(clippy::type_complexity)]
    fn walk_channel(
        &self,
        c: usize,
        mut e: Vec<f32>,
        mut res: Vec<f32>,
        p: &WalkParams,
        outer: usize,
        sigma_rad: f32,
        seed: u64,
    ) -> (Vec<f32>, f64, f64, u64, f32) {
        let k_texels = e.len();
        let w: Vec<f32> = self.obs.iter().map(|o| o.weight).collect();
        let rho: Vec<f32> = self.rho_s.iter().map(|r| r[c]).collect();
        let z: f64 = self
            .obs
            .iter()
            .map(|o| (o.weight * o.specular_observed[c] * o.specular_observed[c]) as f64)
            .sum::<f64>()
            .max(1e-30);
        let mean_e = (e.iter().map(|v| *v as f64).sum::<f64>() / k_texels as f64).max(1e-12) as f32;
        // Column sums of w k^2 do not change during the walk.
        let s2: Vec<f64> = (0..k_texels)
            .map(|m| {
                (self.col_start[m] as usize..self.col_start[m + 1] as usize)
                    .map(|j| {
                        let i = self.col_row[j] as usize;
                        let k = (rho[i] * self.col_value[j]) as f64;
                        w[i] as f64 * k * k
                    })
                    .sum()
            })
            .collect();
        let prior_scale =
            p.lambda as f64 / (k_texels as f64 * (mean_e as f64).powf(p.exponent as f64));
        let min_scale = p.lambda_reg as f64 / mean_e as f64;
        let objective = |e: &[f32], res: &[f32]| -> f64 {
            let (data, prior) = self.data_and_prior(e, res, &w, z, p.exponent, 0.0);
            let min = e.iter().cloned().fold(f32::INFINITY, f32::min) as f64;
            data + prior * prior_scale + min * min_scale
        };
        let before = objective(&e, &res);
        let mut rng = Rng::new(seed);
        let mut psi = p.quantum * mean_e;
        let mut current_min = e.iter().cloned().fold(f32::INFINITY, f32::min);
        let mut accepted = 0u64;
        let pw = p.exponent;
        // Change in the objective if `delta` is added at texel m.
        let delta_at = |m: usize, delta: f32, e: &[f32], res: &[f32], current_min: f32| -> f64 {
            if e[m] + delta < 0.0 {
                return f64::INFINITY;
            }
            let mut s1 = 0.0f64;
            for j in self.col_start[m] as usize..self.col_start[m + 1] as usize {
                let i = self.col_row[j] as usize;
                s1 += (w[i] * rho[i] * self.col_value[j] * res[i]) as f64;
            }
            let d = delta as f64;
            let data = (-2.0 * d * s1 + d * d * s2[m]) / z;
            let mut prior = 0.0f64;
            for &j in &self.neighbours[m] {
                let ej = e[j as usize];
                prior += ((e[m] + delta - ej).abs().powf(pw) - (e[m] - ej).abs().powf(pw)) as f64;
            }
            let new_min = e[m] + delta;
            let min_change = if new_min < current_min {
                (new_min - current_min) as f64
            } else {
                0.0
            };
            data + prior * prior_scale + min_change * min_scale
        };
        let best = |m: usize, psi: f32, e: &[f32], res: &[f32], cm: f32| -> (f64, f32) {
            let up = delta_at(m, psi, e, res, cm);
            let down = delta_at(m, -psi, e, res, cm);
            if up <= down {
                (up, psi)
            } else {
                (down, -psi)
            }
        };
        let random_texel =
            |rng: &mut Rng| ((rng.uniform() * k_texels as f32) as usize).min(k_texels - 1);
        let map = CubeMap::new(self.n);
        for _ in 0..outer {
            let mut alpha = 0.0f32;
            let mut centre = random_texel(&mut rng);
            let (mut d_c, _) = best(centre, psi, &e, &res, current_min);
            for step in 0..k_texels {
                let m = if rng.uniform() >= p.reset_probability {
                    let d = self.geo.direction[centre];
                    let (t1, t2) = crate::cubemap::tangent_frame(d);
                    let dir = (d + (t1 * rng.normal() + t2 * rng.normal()) * sigma_rad).normalize();
                    map.texel_of(dir)
                } else {
                    random_texel(&mut rng)
                };
                let (d_m, delta) = best(m, psi, &e, &res, current_min);
                if d_m < 0.0 {
                    alpha += 1.0 / k_texels as f32;
                    e[m] += delta;
                    current_min = current_min.min(e[m]);
                    for j in self.col_start[m] as usize..self.col_start[m + 1] as usize {
                        let i = self.col_row[j] as usize;
                        res[i] -= rho[i] * self.col_value[j] * delta;
                    }
                    accepted += 1;
                }
                // Algorithm 1, line 18: move the centre to a sample at least as good, or
                // at random with probability d_m / d_c.
                let ratio = if d_c != 0.0 { d_m / d_c } else { 0.0 };
                if d_m <= d_c || (rng.uniform() as f64) < ratio {
                    centre = m;
                    d_c = d_m;
                }
                if step % 4096 == 4095 {
                    current_min = e.iter().cloned().fold(f32::INFINITY, f32::min);
                }
            }
            if alpha < p.min_acceptance {
                psi *= p.quantum_modifier;
            }
        }
        let after = objective(&e, &res);
        (e, before, after, accepted, psi)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::envmap::Procedural;
    use crate::integral::{Lighting, Prefiltered};
    use crate::ndf::TabulatedNdf;

    #[test]
    fn random_walk_lowers_the_objective_of_a_toy_deconvolution() {
        // Observations of a glossy sphere under a studio map; the walk starts from a
        // flat grey map and must lower eq. 16 and move towards the truth.
        let n = 16;
        let truth = Procedural::Studio.to_cubemap(n);
        let lighting = Lighting::new(truth.clone());
        let mats = vec![Microfacet::new(
            Vec3::ZERO,
            Vec3::splat(20.0),
            TabulatedNdf::ggx(0.15),
        )];
        let mut rng = Rng::new(3);
        let obs: Vec<LightingObservation> = (0..1500)
            .map(|_| {
                let nrm = Vec3::new(rng.normal(), rng.normal(), rng.normal()).normalize();
                let wo =
                    (nrm + Vec3::new(rng.normal(), rng.normal(), rng.normal()) * 0.4).normalize();
                let wo = if wo.dot(nrm) < 0.2 { nrm } else { wo };
                LightingObservation {
                    normal_world: nrm,
                    view_world: wo,
                    specular_observed: Prefiltered::eval_one(&lighting, &mats[0], nrm, wo),
                    weight: 1.0,
                    material: 0,
                }
            })
            .collect();
        let problem = LightingProblem::new(n, obs, &mats);
        let mean = truth
            .data
            .iter()
            .map(|v| v.element_sum() / 3.0)
            .sum::<f32>()
            / truth.len() as f32;
        let init = CubeMap::constant(n, Vec3::splat(mean));
        // Algorithm 1 alone (no projected-gradient start).
        let params = WalkParams {
            iterations: 30,
            presolve_iterations: 0,
            ..Default::default()
        };
        let (out, stats) = problem.solve(&init, &params, 0.1, 7);
        assert!(
            stats.objective_after < 0.5 * stats.objective_before,
            "{stats:?}"
        );
        let err = |m: &CubeMap| -> f32 {
            m.data
                .iter()
                .zip(&truth.data)
                .map(|(a, b)| (*a - *b).abs().element_sum())
                .sum()
        };
        assert!(err(&out) < err(&init), "{} vs {}", err(&out), err(&init));
        assert!(out.data.iter().all(|v| v.min_element() >= 0.0));
        // The projected-gradient start, on the same walk budget, ends lower still.
        let with_presolve = WalkParams {
            iterations: 30,
            ..Default::default()
        };
        let (out2, stats2) = problem.solve(&init, &with_presolve, 0.1, 7);
        assert!(
            stats2.objective_after < stats.objective_after,
            "{} vs {}",
            stats2.objective_after,
            stats.objective_after
        );
        assert!(out2.data.iter().all(|v| v.min_element() >= 0.0));
    }
}
