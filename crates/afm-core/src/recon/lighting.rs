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
//! Before the walk, each level runs a presolve (not in the paper): by default iteratively
//! reweighted least squares with conjugate gradients ([`Presolve::IrlsCg`]) on the whole
//! observation, diffuse included ([`WalkParams::presolve_diffuse`]); the walk then holds
//! the diffuse part at the presolved lighting, as the paper does at the previous scale's.
//!
//! Scales (the paper gives none; chosen so the paper's constants keep their meaning): the
//! data term is divided by `sum w I^2`, the prior is the mean over texels of
//! `sum_{4 neighbours} |E_m - E_j|^0.8 / 2` divided by `mean(E)^0.8`, the min term is
//! `min(E) / mean(E)`; the quantum `psi` is a fraction of the channel's mean radiance.

use crate::brdf::Microfacet;
use crate::cubemap::{CubeGeometry, CubeMap};
use crate::integral::LobeGeometry;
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
    /// Weight `lambda` of the `|grad E|^0.8` prior. The paper's 0.01 weighs a sum of
    /// squared residuals over every observation in its own (unstated) units; under our
    /// scales (see the module docs) it is far stronger, and a sparse-gradient prior lowers
    /// its cost by spreading a light source's energy: given the true materials of the
    /// `studio.exr` patchwork (`afm validate oracle --only lighting`), the texels that
    /// hold the truth's light sources kept 55% of their energy at 0.01 and 69% at 0.001,
    /// and the lighting error fell from 72% to 58%. Default 0.001 (measured in the whole
    /// reconstruction in docs/measurements.md).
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
    /// Iterations of the presolve that precedes the random walk at every level (not in
    /// the paper; 0 turns it off): gradient steps for [`Presolve::Bb`], conjugate-gradient
    /// steps per round for [`Presolve::IrlsCg`]. Algorithm 1 moves one texel by one
    /// quantum per accepted step, so on fine levels its budget runs out long before the
    /// lighting settles; the presolve on the same objective (the `|d|^0.8` prior smoothed
    /// at 1% of the mean) brings it close first, and the walk, which only accepts
    /// decreases of the exact objective, refines from there.
    pub presolve_iterations: usize,
    /// How the presolve descends (see [`Presolve`]).
    pub presolve_method: Presolve,
    /// Reweighting rounds of the [`Presolve::IrlsCg`] presolve.
    pub presolve_rounds: usize,
    /// The [`Presolve::IrlsCg`] presolve fits the whole observation, diffuse included
    /// (`rho_d / pi * sum_t cos(n, w_t) sum_{f in t} E_f dw_f` over the texels `t` of a
    /// cube map of [`Self::presolve_diffuse_n`] texels per edge, plus the specular kernel),
    /// instead of the specular kernel against the observation less a diffuse part held at
    /// the previous scale's lighting. Where the specular signal is a small share of the
    /// radiance, a lighting fitted to the specular share alone can change the irradiance
    /// by more than the whole specular signal; the joint fit cannot. The data term stays
    /// normalised by the specular signal, so lambda keeps its weight.
    pub presolve_diffuse: bool,
    /// Texels per edge of the cube map on which the joint presolve integrates irradiance
    /// (the cosine is taken at its texel centres; at most the level's own).
    pub presolve_diffuse_n: usize,
    /// Keep a channel's presolved lighting where Algorithm 1 raised the joint objective
    /// (not in the paper). The walk holds the diffuse part at the presolved lighting, but
    /// every texel it moves changes the irradiance too; where the specular signal is a small
    /// share of the radiance, its steps raise the whole residual many times over (a
    /// `rho_s / rho_d` 0.05 sphere given its true materials: relative residual 0.0011
    /// presolved, 0.022 after the walk, at every level). Checked per channel and level on
    /// eq. 16 with the diffuse part in the residual (the joint presolve's data term, the
    /// prior unsmoothed, no minimum-intensity term), only where the presolve is joint
    /// ([`Self::presolve_diffuse`]). Measured in docs/measurements.md. Checkpoints written
    /// before this key ran without it.
    #[serde(default)]
    pub walk_guard: bool,
}

/// The descent method of the presolve that precedes Algorithm 1.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Presolve {
    /// Projected Barzilai-Borwein gradient steps on the smoothed objective.
    Bb,
    /// Iteratively reweighted least squares: the smoothed `|d|^0.8` prior is majorised by
    /// a quadratic at the current lighting (the tangent in `d^2`), and that quadratic
    /// problem is solved by Jacobi-preconditioned conjugate gradients on the texels not
    /// held at zero, then projected onto `E >= 0` with a backtracking check of the true
    /// smoothed objective, so every round lowers it.
    IrlsCg,
}

impl Default for WalkParams {
    fn default() -> Self {
        WalkParams {
            iterations: 100,
            reset_probability: 0.0005,
            min_acceptance: 0.4,
            quantum: 0.05,
            quantum_modifier: 0.5,
            lambda: 0.001,
            exponent: 0.8,
            lambda_reg: 0.01,
            max_work_per_level: 2e7,
            presolve_iterations: 20,
            presolve_method: Presolve::IrlsCg,
            presolve_rounds: 3,
            presolve_diffuse: true,
            presolve_diffuse_n: 8,
            walk_guard: true,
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
    /// Observed radiance (the diffuse part kept), for the joint presolve
    /// ([`WalkParams::presolve_diffuse`]).
    pub observed: Vec3,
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
    diffuse: Option<DiffuseOperator>,
}

/// The diffuse part of every row, `rho_d / pi * sum_t cos(n, w_t) sum_{f in t} E_f dw_f`,
/// with the cosine taken at the centres `t` of a coarse cube map.
struct DiffuseOperator {
    coarse_len: usize,
    /// Coarse texel of every texel of the level.
    coarse_of: Vec<u32>,
    solid_angle_sr: Vec<f32>,
    /// `max(0, n_i . w_t) / pi`, row-major (rows x coarse texels).
    cos_over_pi: Vec<f32>,
    rho_d: Vec<Vec3>,
}

impl DiffuseOperator {
    fn new(
        geo: &CubeGeometry,
        obs: &[LightingObservation],
        materials: &[Microfacet],
        diffuse_n: usize,
    ) -> Self {
        let dn = geo.n.min(diffuse_n.max(1));
        let coarse = CubeMap::new(dn);
        let cgeo = CubeGeometry::new(dn);
        let coarse_of = geo
            .direction
            .iter()
            .map(|d| coarse.texel_of(*d) as u32)
            .collect();
        let cl = cgeo.len();
        let mut cos_over_pi = vec![0.0f32; obs.len() * cl];
        cos_over_pi
            .par_chunks_mut(cl)
            .zip(obs.par_iter())
            .for_each(|(row, o)| {
                for (t, v) in row.iter_mut().enumerate() {
                    *v = o.normal_world.dot(cgeo.direction[t]).max(0.0)
                        * std::f32::consts::FRAC_1_PI;
                }
            });
        DiffuseOperator {
            coarse_len: cl,
            coarse_of,
            solid_angle_sr: geo.solid_angle_sr.clone(),
            cos_over_pi,
            rho_d: obs
                .iter()
                .map(|o| materials[o.material as usize].rho_d)
                .collect(),
        }
    }

    /// The three channels of the diffuse radiance of every row under `e` (one pass over the
    /// cosine table for all three; each channel summed in the same order).
    fn apply_rgb(&self, e: &[[f32; 3]]) -> Vec<[f32; 3]> {
        let mut coarse = vec![[0.0f32; 3]; self.coarse_len];
        for (f, v) in e.iter().enumerate() {
            let t = &mut coarse[self.coarse_of[f] as usize];
            for c in 0..3 {
                t[c] += v[c] * self.solid_angle_sr[f];
            }
        }
        self.cos_over_pi
            .par_chunks(self.coarse_len)
            .zip(self.rho_d.par_iter())
            .map(|(row, rd)| {
                let mut acc = [0.0f32; 3];
                for (a, b) in row.iter().zip(&coarse) {
                    for c in 0..3 {
                        acc[c] += a * b[c];
                    }
                }
                [rd[0] * acc[0], rd[1] * acc[1], rd[2] * acc[2]]
            })
            .collect()
    }

    /// The transpose of [`Self::apply_rgb`] applied to `x` (three values per row). Rows are
    /// summed in fixed blocks, then the blocks in order, so the result does not depend on
    /// how rayon splits the work.
    fn transpose_rgb(&self, x: &[[f32; 3]]) -> Vec<[f32; 3]> {
        const BLOCK_ROWS: usize = 256;
        let cl = self.coarse_len;
        let partial: Vec<Vec<[f64; 3]>> = self
            .cos_over_pi
            .par_chunks(cl * BLOCK_ROWS)
            .enumerate()
            .map(|(b, rows)| {
                let mut acc = vec![[0.0f64; 3]; cl];
                for (r, row) in rows.chunks(cl).enumerate() {
                    let i = b * BLOCK_ROWS + r;
                    let s: [f64; 3] = std::array::from_fn(|c| (self.rho_d[i][c] * x[i][c]) as f64);
                    if s == [0.0; 3] {
                        continue;
                    }
                    for (a, v) in acc.iter_mut().zip(row) {
                        for c in 0..3 {
                            a[c] += s[c] * *v as f64;
                        }
                    }
                }
                acc
            })
            .collect();
        let mut coarse = vec![[0.0f64; 3]; cl];
        for block in &partial {
            for (a, b) in coarse.iter_mut().zip(block) {
                for c in 0..3 {
                    a[c] += b[c];
                }
            }
        }
        self.coarse_of
            .iter()
            .zip(&self.solid_angle_sr)
            .map(|(t, w)| {
                let v = coarse[*t as usize];
                std::array::from_fn(|c| (v[c] * *w as f64) as f32)
            })
            .collect()
    }

    /// `sum_i w_i (rho_d,i cos_i dw_f)^2` for every texel `f` (the diagonal of the diffuse
    /// part of the normal equations).
    fn diag(&self, c: usize, w: &[f32]) -> Vec<f64> {
        let mut coarse = vec![0.0f64; self.coarse_len];
        for (i, row) in self.cos_over_pi.chunks(self.coarse_len).enumerate() {
            let s = (w[i] * self.rho_d[i][c] * self.rho_d[i][c]) as f64;
            if s != 0.0 {
                for (a, v) in coarse.iter_mut().zip(row) {
                    *a += s * (*v as f64) * (*v as f64);
                }
            }
        }
        self.coarse_of
            .iter()
            .zip(&self.solid_angle_sr)
            .map(|(t, dw)| coarse[*t as usize] * (*dw as f64) * (*dw as f64))
            .collect()
    }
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
    /// Channels whose presolved lighting was kept because the walk raised the joint
    /// objective ([`WalkParams::walk_guard`]).
    #[serde(default)]
    pub walk_reverted: usize,
}

/// The mean texel value of `e` and the prior's weight `lambda / (K mean^exponent)` that
/// makes eq. 16's prior independent of the lighting's scale and texel count.
fn prior_scale(e: &[f32], p: &WalkParams) -> (f64, f64) {
    let k_texels = e.len();
    let mean_e = (e.iter().map(|v| *v as f64).sum::<f64>() / k_texels as f64).max(1e-12);
    (
        mean_e,
        p.lambda as f64 / (k_texels as f64 * mean_e.powf(p.exponent as f64)),
    )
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
                // `D` is zero beyond its support, and an incoming direction lies within
                // `2 theta_h` of r (`Prefiltered::specular_one`).
                let cone = (2.0 * m.support_rad + 1.5 * texel).min(std::f32::consts::PI);
                let s = split[o.material as usize];
                let fgeo = fine.iter().find(|(f, _)| *f == s).map(|(_, g)| g);
                // Texels whose centre lies within this angle of r hold the core.
                let core_cos = (6.0 * m.ndf.half_max_rad() + 1.5 * texel)
                    .min(std::f32::consts::PI)
                    .cos();
                let Some(lobe) = LobeGeometry::new(&m.shadow, nrm, wo, m.ndf.lambda_rad) else {
                    return out;
                };
                let kernel = |wi: Vec3, dw: f32| -> f32 {
                    match lobe.eval(wi) {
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
                // The bilinear taps repeat texels, so the merged row is often far shorter
                // than the capacity it was given.
                merged.shrink_to_fit();
                merged
            })
            .collect();
        let mut row_start = Vec::with_capacity(rows.len() + 1);
        row_start.push(0u32);
        let total: usize = rows.iter().map(|r| r.len()).sum();
        let mut row_texel = Vec::with_capacity(total);
        let mut row_value = Vec::with_capacity(total);
        // Each row is freed once copied, so the row lists and the flat arrays never all
        // live at once (the peak is two copies of the kernel, not three).
        for r in rows {
            for (k, v) in r {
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
        for i in 0..row_start.len() - 1 {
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
            diffuse: None,
        }
    }

    /// Adds the diffuse operator that [`WalkParams::presolve_diffuse`] needs (`materials`
    /// as given to [`Self::new`]), on a cube map of `diffuse_n` texels per edge (at most
    /// this level's).
    pub fn with_diffuse(mut self, materials: &[Microfacet], diffuse_n: usize) -> Self {
        self.diffuse = Some(DiffuseOperator::new(
            &self.geo, &self.obs, materials, diffuse_n,
        ));
        self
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
        let mut e0: [Vec<f32>; 3] =
            std::array::from_fn(|c| init.data.iter().map(|v| v[c]).collect());
        let mut res0: [Vec<f32>; 3] = std::array::from_fn(|c| {
            self.obs
                .iter()
                .zip(&pred)
                .map(|(o, p)| o.specular_observed[c] - p[c])
                .collect()
        });
        if params.presolve_method == Presolve::IrlsCg {
            (e0, res0) = self.presolve_irls_rgb(e0, res0, params);
        }
        let guard = params.walk_guard && params.presolve_diffuse && self.diffuse.is_some();
        let presolved = guard.then(|| e0.clone());
        let starts: Vec<(usize, Vec<f32>, Vec<f32>)> = e0
            .into_iter()
            .zip(res0)
            .enumerate()
            .map(|(c, (e, r))| (c, e, r))
            .collect();
        let channels: Vec<(Vec<f32>, f64, f64, u64, f32)> = starts
            .into_par_iter()
            .map(|(c, e0, res0)| {
                let (e0, res0) = match params.presolve_method {
                    Presolve::Bb => self.presolve_channel(c, e0, res0, params),
                    Presolve::IrlsCg => (e0, res0),
                };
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
        let mut walked: [Vec<f32>; 3] = Default::default();
        for (c, (e, b, a, acc, q)) in channels.into_iter().enumerate() {
            walked[c] = e;
            before += b / 3.0;
            after += a / 3.0;
            stats.accepted += acc;
            stats.final_quantum = stats.final_quantum.max(q);
        }
        if let Some(presolved) = presolved {
            let f_walked = self.joint_objective(&walked, params);
            let f_presolved = self.joint_objective(&presolved, params);
            for (c, e) in presolved.into_iter().enumerate() {
                if f_presolved[c] < f_walked[c] {
                    walked[c] = e;
                    stats.walk_reverted += 1;
                }
            }
        }
        for (c, e) in walked.into_iter().enumerate() {
            for (k, v) in e.into_iter().enumerate() {
                out.data[k][c] = v;
            }
        }
        stats.objective_before = before;
        stats.objective_after = after;
        (out, stats)
    }

    /// `sum w y_s^2` of channel `c`: what eq. 16's data term is divided by.
    fn specular_energy(&self, c: usize) -> f64 {
        self.obs
            .iter()
            .map(|o| (o.weight * o.specular_observed[c] * o.specular_observed[c]) as f64)
            .sum::<f64>()
            .max(1e-30)
    }

    /// Eq. 16 per channel with the diffuse part in the residual, as the joint presolve fits
    /// it (data normalised by the specular signal), the prior unsmoothed; for
    /// [`WalkParams::walk_guard`]. Needs the diffuse operator.
    fn joint_objective(&self, e: &[Vec<f32>; 3], p: &WalkParams) -> [f64; 3] {
        let Some(d) = self.diffuse.as_ref() else {
            return [f64::INFINITY; 3];
        };
        let e3: Vec<[f32; 3]> = (0..e[0].len())
            .map(|k| [e[0][k], e[1][k], e[2][k]])
            .collect();
        let specular = self.apply_rgb(&e3);
        let diffuse = d.apply_rgb(&e3);
        let w: Vec<f32> = self.obs.iter().map(|o| o.weight).collect();
        std::array::from_fn(|c| {
            let z = self.specular_energy(c);
            let res: Vec<f32> = self
                .obs
                .iter()
                .zip(specular.iter().zip(&diffuse))
                .map(|(o, (s, d))| o.observed[c] - s[c] - d[c])
                .collect();
            let (_, prior_scale) = prior_scale(&e[c], p);
            let (data, prior) = self.data_and_prior(&e[c], &res, &w, z, p.exponent, 0.0);
            data + prior * prior_scale
        })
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
        let wx: Vec<f32> = w.iter().zip(x).map(|(a, b)| a * b).collect();
        self.transpose_apply_unweighted(rho, &wx)
    }

    /// `sum_i rho_i k_im x_i` for every texel `m`.
    fn transpose_apply_unweighted(&self, rho: &[f32], x: &[f32]) -> Vec<f32> {
        (0..self.geo.len())
            .into_par_iter()
            .map(|m| {
                let mut acc = 0.0f32;
                for j in self.col_start[m] as usize..self.col_start[m + 1] as usize {
                    let i = self.col_row[j] as usize;
                    acc += rho[i] * self.col_value[j] * x[i];
                }
                acc
            })
            .collect()
    }

    /// `rho_s,i (K e)_i` for every row, the three channels in one pass over the kernel
    /// (each summed in [`Self::apply`]'s order).
    fn apply_rgb(&self, e: &[[f32; 3]]) -> Vec<[f32; 3]> {
        (0..self.obs.len())
            .into_par_iter()
            .map(|i| {
                let mut acc = [0.0f32; 3];
                for k in self.row_start[i] as usize..self.row_start[i + 1] as usize {
                    let v = e[self.row_texel[k] as usize];
                    let kv = self.row_value[k];
                    for c in 0..3 {
                        acc[c] += v[c] * kv;
                    }
                }
                let r = self.rho_s[i];
                [acc[0] * r.x, acc[1] * r.y, acc[2] * r.z]
            })
            .collect()
    }

    /// `sum_i rho_s,i k_im x_i` for every texel `m`, the three channels in one pass.
    fn transpose_rgb(&self, x: &[[f32; 3]]) -> Vec<[f32; 3]> {
        (0..self.geo.len())
            .into_par_iter()
            .map(|m| {
                let mut acc = [0.0f32; 3];
                for j in self.col_start[m] as usize..self.col_start[m + 1] as usize {
                    let i = self.col_row[j] as usize;
                    let r = self.rho_s[i].to_array();
                    for c in 0..3 {
                        acc[c] += r[c] * self.col_value[j] * x[i][c];
                    }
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
        let z = self.specular_energy(c);
        let (mean_e, prior_scale) = prior_scale(&e, p);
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
}

/// The three channels of `v` as slices.
fn refs(v: &[Vec<f32>; 3]) -> [&[f32]; 3] {
    [&v[0], &v[1], &v[2]]
}

impl LightingProblem {
    /// [`Presolve::IrlsCg`] on the three channels at once; returns the lighting and its
    /// residuals per channel. The kernel products are memory-bound, so every product reads
    /// the kernel once for all three channels; each channel keeps its own majoriser, free
    /// set, CG scalars and step, so a channel's result does not depend on the others'.
    #[allow(clippy::needless_range_loop)]
    fn presolve_irls_rgb(
        &self,
        mut e: [Vec<f32>; 3],
        mut res: [Vec<f32>; 3],
        p: &WalkParams,
    ) -> ([Vec<f32>; 3], [Vec<f32>; 3]) {
        if p.presolve_iterations == 0 || p.presolve_rounds == 0 || self.obs.is_empty() {
            return (e, res);
        }
        let k_texels = e[0].len();
        let w: Vec<f32> = self.obs.iter().map(|o| o.weight).collect();
        let diffuse = self.diffuse.as_ref().filter(|_| p.presolve_diffuse);
        // Normalised by the specular signal either way, so that lambda keeps its weight.
        let z: [f64; 3] = std::array::from_fn(|c| self.specular_energy(c));
        let y: [Vec<f32>; 3] = std::array::from_fn(|c| match diffuse {
            Some(_) => self.obs.iter().map(|o| o.observed[c]).collect(),
            None => self.obs.iter().map(|o| o.specular_observed[c]).collect(),
        });
        let interleave = |v: [&[f32]; 3]| -> Vec<[f32; 3]> {
            (0..v[0].len())
                .map(|i| [v[0][i], v[1][i], v[2][i]])
                .collect()
        };
        let split = |v: Vec<[f32; 3]>| -> [Vec<f32>; 3] {
            std::array::from_fn(|c| v.iter().map(|x| x[c]).collect())
        };
        // The forward operator and its transpose (diffuse included where asked).
        let forward = |e: [&[f32]; 3]| -> [Vec<f32>; 3] {
            let e3 = interleave(e);
            let mut out = self.apply_rgb(&e3);
            if let Some(d) = diffuse {
                for (a, b) in out.iter_mut().zip(d.apply_rgb(&e3)) {
                    for c in 0..3 {
                        a[c] += b[c];
                    }
                }
            }
            split(out)
        };
        let adjoint = |x: [&[f32]; 3]| -> [Vec<f32>; 3] {
            let x3 = interleave(x);
            let mut out = self.transpose_rgb(&x3);
            if let Some(d) = diffuse {
                for (a, b) in out.iter_mut().zip(d.transpose_rgb(&x3)) {
                    for c in 0..3 {
                        a[c] += b[c];
                    }
                }
            }
            split(out)
        };
        if diffuse.is_some() {
            let pred = forward(refs(&e));
            res = std::array::from_fn(|c| y[c].iter().zip(&pred[c]).map(|(a, b)| a - b).collect());
        }
        let half_p = 0.5 * p.exponent as f64;
        let mut prior_weight = [0.0f64; 3];
        let mut eps2 = [0.0f64; 3];
        for c in 0..3 {
            let mean_e;
            (mean_e, prior_weight[c]) = prior_scale(&e[c], p);
            eps2[c] = (0.01 * mean_e).powi(2);
        }
        let f_of = |c: usize, e: &[f32], res: &[f32]| -> f64 {
            let (data, prior) = self.data_and_prior(e, res, &w, z[c], p.exponent, eps2[c]);
            data + prior * prior_weight[c]
        };
        // Data part of the Hessian's diagonal: 2 / z sum_i w_i (rho_i k_im)^2.
        let diffuse_diag: Option<[Vec<f64>; 3]> =
            diffuse.map(|d| std::array::from_fn(|c| d.diag(c, &w)));
        let data_diag: Vec<[f64; 3]> = (0..k_texels)
            .into_par_iter()
            .map(|m| {
                let mut acc = [0.0f64; 3];
                for j in self.col_start[m] as usize..self.col_start[m + 1] as usize {
                    let i = self.col_row[j] as usize;
                    let r = self.rho_s[i].to_array();
                    for c in 0..3 {
                        let k = (r[c] * self.col_value[j]) as f64;
                        acc[c] += w[i] as f64 * k * k;
                    }
                }
                std::array::from_fn(|c| {
                    let dd = diffuse_diag.as_ref().map_or(0.0, |d| d[c][m]);
                    2.0 * (acc[c] + dd) / z[c]
                })
            })
            .collect();
        let mut f: [f64; 3] = std::array::from_fn(|c| f_of(c, &e[c], &res[c]));
        // Channels still descending (a channel whose step found no decrease stops).
        let mut live = [true; 3];
        for _ in 0..p.presolve_rounds {
            if !live.iter().any(|l| *l) {
                break;
            }
            // The quadratic majoriser: c_mj d^2 per directed neighbour pair, with
            // c_mj = 0.5 * (p / 2) (d0^2 + eps2)^(p / 2 - 1), times the prior scale.
            let cw: [Vec<[f64; 4]>; 3] = std::array::from_fn(|c| {
                (0..k_texels)
                    .map(|m| {
                        let mut out = [0.0f64; 4];
                        for (slot, &j) in self.neighbours[m].iter().enumerate() {
                            let d = (e[c][m] - e[c][j as usize]) as f64;
                            out[slot] = prior_weight[c]
                                * 0.5
                                * half_p
                                * (d * d + eps2[c]).powf(half_p - 1.0);
                        }
                        out
                    })
                    .collect()
            });
            // Gradient and Hessian-vector product of the quadratic (prior part).
            let prior_apply = |c: usize, v: &[f32]| -> Vec<f64> {
                let mut out = vec![0.0f64; k_texels];
                for m in 0..k_texels {
                    for (slot, &j) in self.neighbours[m].iter().enumerate() {
                        let d = 2.0 * cw[c][m][slot] * (v[m] - v[j as usize]) as f64;
                        out[m] += d;
                        out[j as usize] -= d;
                    }
                }
                out
            };
            let mut precond: [Vec<f64>; 3] = std::array::from_fn(|_| vec![0.0f64; k_texels]);
            for (c, pc) in precond.iter_mut().enumerate() {
                let mut prior_diag = vec![0.0f64; k_texels];
                for m in 0..k_texels {
                    for (slot, &j) in self.neighbours[m].iter().enumerate() {
                        if j as usize != m {
                            prior_diag[m] += 2.0 * cw[c][m][slot];
                            prior_diag[j as usize] += 2.0 * cw[c][m][slot];
                        }
                    }
                }
                for m in 0..k_texels {
                    pc[m] = 1.0 / (data_diag[m][c] + prior_diag[m]).max(1e-30);
                }
            }
            let wres: [Vec<f32>; 3] =
                std::array::from_fn(|c| res[c].iter().zip(&w).map(|(a, b)| a * b).collect());
            let g_data = adjoint(refs(&wres));
            let grad: [Vec<f64>; 3] = std::array::from_fn(|c| {
                let g_prior = prior_apply(c, &e[c]);
                (0..k_texels)
                    .map(|m| -2.0 * g_data[c][m] as f64 / z[c] + g_prior[m])
                    .collect()
            });
            // Texels at zero that the gradient pushes below zero stay there this round.
            let free: [Vec<bool>; 3] = std::array::from_fn(|c| {
                (0..k_texels)
                    .map(|m| live[c] && (e[c][m] > 0.0 || grad[c][m] < 0.0))
                    .collect()
            });
            let hess = |v: &[Vec<f32>; 3]| -> [Vec<f64>; 3] {
                let kv = forward(refs(v));
                let wkv: [Vec<f32>; 3] =
                    std::array::from_fn(|c| kv[c].iter().zip(&w).map(|(a, b)| a * b).collect());
                let at = adjoint(refs(&wkv));
                std::array::from_fn(|c| {
                    let pv = prior_apply(c, &v[c]);
                    (0..k_texels)
                        .map(|m| {
                            if free[c][m] {
                                2.0 * at[c][m] as f64 / z[c] + pv[m]
                            } else {
                                0.0
                            }
                        })
                        .collect()
                })
            };
            // PCG on H s = -grad over the free texels, from s = 0, per channel.
            let mut r: [Vec<f64>; 3] = std::array::from_fn(|c| {
                (0..k_texels)
                    .map(|m| if free[c][m] { -grad[c][m] } else { 0.0 })
                    .collect()
            });
            let mut zv: [Vec<f64>; 3] =
                std::array::from_fn(|c| r[c].iter().zip(&precond[c]).map(|(a, b)| a * b).collect());
            let mut dir = zv.clone();
            let mut rz: [f64; 3] =
                std::array::from_fn(|c| r[c].iter().zip(&zv[c]).map(|(a, b)| a * b).sum());
            let rz0 = rz;
            let mut cg_on: [bool; 3] = std::array::from_fn(|c| live[c]);
            let mut s: [Vec<f64>; 3] = std::array::from_fn(|_| vec![0.0f64; k_texels]);
            for _ in 0..p.presolve_iterations {
                for c in 0..3 {
                    if rz[c] <= 1e-12 * rz0[c] || rz[c] <= 0.0 {
                        cg_on[c] = false;
                    }
                }
                if !cg_on.iter().any(|v| *v) {
                    break;
                }
                let dir32: [Vec<f32>; 3] = std::array::from_fn(|c| {
                    if cg_on[c] {
                        dir[c].iter().map(|v| *v as f32).collect()
                    } else {
                        vec![0.0f32; k_texels]
                    }
                });
                let hd = hess(&dir32);
                for c in 0..3 {
                    if !cg_on[c] {
                        continue;
                    }
                    let dhd: f64 = dir[c].iter().zip(&hd[c]).map(|(a, b)| a * b).sum();
                    if dhd <= 0.0 {
                        cg_on[c] = false;
                        continue;
                    }
                    let alpha = rz[c] / dhd;
                    for m in 0..k_texels {
                        s[c][m] += alpha * dir[c][m];
                        r[c][m] -= alpha * hd[c][m];
                    }
                    for m in 0..k_texels {
                        zv[c][m] = r[c][m] * precond[c][m];
                    }
                    let rz_new: f64 = r[c].iter().zip(&zv[c]).map(|(a, b)| a * b).sum();
                    let beta = rz_new / rz[c];
                    rz[c] = rz_new;
                    for m in 0..k_texels {
                        dir[c][m] = zv[c][m] + beta * dir[c][m];
                    }
                }
            }
            // Projected backtracking along s on the smoothed objective, per channel.
            let mut t = [1.0f64; 3];
            let mut pending = live;
            for _ in 0..12 {
                if !pending.iter().any(|v| *v) {
                    break;
                }
                let e_new: [Vec<f32>; 3] = std::array::from_fn(|c| {
                    e[c].iter()
                        .zip(&s[c])
                        .map(|(v, sv)| (*v as f64 + t[c] * sv).max(0.0) as f32)
                        .collect()
                });
                let pred = forward(refs(&e_new));
                for c in 0..3 {
                    if !pending[c] {
                        continue;
                    }
                    let res_new: Vec<f32> = y[c].iter().zip(&pred[c]).map(|(a, b)| a - b).collect();
                    let f_new = f_of(c, &e_new[c], &res_new);
                    if f_new < f[c] {
                        e[c] = e_new[c].clone();
                        res[c] = res_new;
                        f[c] = f_new;
                        pending[c] = false;
                    } else {
                        t[c] *= 0.5;
                    }
                }
            }
            for c in 0..3 {
                if pending[c] {
                    live[c] = false;
                }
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
        let z = self.specular_energy(c);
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
    fn the_kernel_and_the_fast_path_integrate_a_sharp_lobe_over_an_edge_alike() {
        // A GGX 0.03 lobe on a 16-texel map with a hard edge (x > 0 bright): both the
        // kernel (children of an exact finer geometry, bilinear taps) and
        // `Prefiltered::specular_one` (children on the face plane, bilinear lookups)
        // integrate the lobe over the bilinearly interpolated map, with mirror directions
        // near the edge, where nearest-texel children or a wrong child geometry differ.
        let n = 16;
        let env = CubeMap::from_fn(n, |d| Vec3::splat(if d.x > 0.0 { 4.0 } else { 1.0 }));
        let brdf = Microfacet::new(Vec3::ZERO, Vec3::ONE, TabulatedNdf::ggx(0.03));
        assert!(
            crate::integral::core_split(
                std::f32::consts::FRAC_PI_2 / n as f32,
                brdf.half_energy_rad
            ) > 1
        );
        let mut rng = Rng::new(5);
        let mut rnd = || rng.uniform();
        let obs: Vec<LightingObservation> = (0..200)
            .map(|_| {
                // A mirror direction within 0.15 rad of the edge's great circle x = 0.
                let phi = rnd() * std::f32::consts::TAU;
                let r = Vec3::new(0.3 * (rnd() - 0.5), phi.cos(), phi.sin()).normalize();
                let theta = 0.5 * rnd();
                let (t, _) = crate::cubemap::tangent_frame(r);
                let nrm = (r * theta.cos() + t * theta.sin()).normalize();
                let v = (2.0 * r.dot(nrm) * nrm - r).normalize();
                LightingObservation {
                    normal_world: nrm,
                    view_world: v,
                    specular_observed: Vec3::ZERO,
                    observed: Vec3::ZERO,
                    weight: 1.0,
                    material: 0,
                }
            })
            .collect();
        let kernel = LightingProblem::new(n, obs.clone(), &[brdf]).predict(&env);
        let lighting = Lighting::new(env);
        let mut worst = 0.0f32;
        for (o, k) in obs.iter().zip(&kernel) {
            let f = Prefiltered::specular_one(&lighting, &brdf, o.normal_world, o.view_world);
            worst = worst.max((f.x - k.x).abs() / k.x.max(1e-3));
        }
        assert!(worst < 0.05, "worst relative difference {worst}");
    }

    #[test]
    fn random_walk_lowers_the_objective_of_a_toy_deconvolution() {
        // Observations of a glossy sphere under a studio map; the walk starts from a
        // flat grey map and must lower eq. 16 and move towards the truth.
        let n = 16;
        let (truth, lighting, mats) = glossy_under_studio(n, 0.15);
        let obs = observations(&lighting, &mats[0], 1500, 3);
        let problem = LightingProblem::new(n, obs, &mats);
        let init = flat_like(&truth);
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
        // The projected-gradient start (40 steps), on the same walk budget, ends lower still.
        let with_presolve = WalkParams {
            iterations: 30,
            presolve_method: Presolve::Bb,
            presolve_iterations: 40,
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

    /// The studio map at `n`, its lighting, and one glossy GGX material without diffuse.
    fn glossy_under_studio(n: usize, roughness: f32) -> (CubeMap, Lighting, Vec<Microfacet>) {
        under_studio(n, 0.0, 20.0, roughness)
    }

    /// The procedural studio at `n` texels per edge and one grey GGX material.
    fn under_studio(
        n: usize,
        rho_d: f32,
        rho_s: f32,
        roughness: f32,
    ) -> (CubeMap, Lighting, Vec<Microfacet>) {
        let truth = Procedural::Studio.to_cubemap(n);
        let lighting = Lighting::new(truth.clone());
        let mats = vec![Microfacet::new(
            Vec3::splat(rho_d),
            Vec3::splat(rho_s),
            TabulatedNdf::ggx(roughness),
        )];
        (truth, lighting, mats)
    }

    /// A constant map with the mean grey of `m`.
    fn flat_like(m: &CubeMap) -> CubeMap {
        let mean = m.data.iter().map(|v| v.element_sum() / 3.0).sum::<f32>() / m.len() as f32;
        CubeMap::constant(m.n, Vec3::splat(mean))
    }

    /// Observations of one material at random normals and views under `env`.
    fn observations(
        env: &Lighting,
        mat: &Microfacet,
        count: usize,
        seed: u64,
    ) -> Vec<LightingObservation> {
        let mut rng = Rng::new(seed);
        (0..count)
            .map(|_| {
                let nrm = Vec3::new(rng.normal(), rng.normal(), rng.normal()).normalize();
                let wo =
                    (nrm + Vec3::new(rng.normal(), rng.normal(), rng.normal()) * 0.4).normalize();
                let wo = if wo.dot(nrm) < 0.2 { nrm } else { wo };
                let full = Prefiltered::eval_one(env, mat, nrm, wo);
                let diffuse = mat.rho_d * env.irradiance(nrm) * std::f32::consts::FRAC_1_PI;
                LightingObservation {
                    normal_world: nrm,
                    view_world: wo,
                    specular_observed: (full - diffuse).max(Vec3::ZERO),
                    observed: full,
                    weight: 1.0,
                    material: 0,
                }
            })
            .collect()
    }

    #[test]
    fn diffuse_operator_integrates_a_constant_environment_and_is_its_own_adjoint() {
        // A Lambertian surface under a constant environment L reflects rho_d L exactly.
        let n = 32;
        let mats = vec![Microfacet::new(
            Vec3::new(0.5, 0.25, 0.8),
            Vec3::ZERO,
            TabulatedNdf::ggx(0.2),
        )];
        let env = Lighting::new(CubeMap::constant(n, Vec3::splat(2.0)));
        let obs = observations(&env, &mats[0], 300, 5);
        let problem = LightingProblem::new(n, obs.clone(), &mats).with_diffuse(&mats, 8);
        let d = problem.diffuse.as_ref().unwrap();
        let e = vec![[2.0f32; 3]; problem.geo.len()];
        let pred = d.apply_rgb(&e);
        for c in 0..3 {
            for (p, o) in pred.iter().zip(&obs) {
                let want = 2.0 * mats[0].rho_d[c];
                assert!(
                    (p[c] - want).abs() < 0.01 * want,
                    "{} vs {want} at {:?}",
                    p[c],
                    o.normal_world
                );
            }
        }
        // <A e, x> = <e, A^T x> for arbitrary vectors, per channel, for the diffuse operator
        // and for the specular kernel.
        let mut rng = Rng::new(9);
        let e: Vec<[f32; 3]> = (0..problem.geo.len())
            .map(|_| [rng.uniform(), rng.uniform(), rng.uniform()])
            .collect();
        let x: Vec<[f32; 3]> = (0..obs.len())
            .map(|_| [rng.normal(), rng.normal(), rng.normal()])
            .collect();
        let glossy = vec![Microfacet::new(
            Vec3::new(0.5, 0.25, 0.8),
            Vec3::new(1.0, 2.0, 3.0),
            TabulatedNdf::ggx(0.2),
        )];
        let kernel = LightingProblem::new(n, obs.clone(), &glossy);
        let pairs = [
            (d.apply_rgb(&e), d.transpose_rgb(&x)),
            (kernel.apply_rgb(&e), kernel.transpose_rgb(&x)),
        ];
        for (ae, atx) in pairs {
            for c in 0..3 {
                let lhs: f64 = ae.iter().zip(&x).map(|(a, b)| (a[c] * b[c]) as f64).sum();
                let rhs: f64 = e.iter().zip(&atx).map(|(a, b)| (a[c] * b[c]) as f64).sum();
                assert!(
                    lhs.abs() > 1e-3 && (lhs - rhs).abs() < 1e-4 * lhs.abs().max(1.0),
                    "channel {c}: {lhs} vs {rhs}"
                );
            }
        }
    }

    #[test]
    fn rgb_presolve_keeps_the_channels_independent() {
        // The three channels share every kernel pass but nothing else: solving the data
        // (a, b, c) and the data (a, a, a) must give the same channel a, bit for bit.
        let n = 8;
        let truth = Procedural::Studio.to_cubemap(n);
        let lighting = Lighting::new(truth.clone());
        let mat = Microfacet::new(
            Vec3::new(0.3, 0.5, 0.2),
            Vec3::new(2.0, 6.0, 12.0),
            TabulatedNdf::ggx(0.15),
        );
        let obs = observations(&lighting, &mat, 400, 3);
        let params = WalkParams {
            presolve_iterations: 10,
            presolve_rounds: 3,
            ..Default::default()
        };
        let init = flat_like(&truth);
        let run = |obs: Vec<LightingObservation>, mat: &Microfacet| {
            let mats = vec![*mat];
            let problem = LightingProblem::new(n, obs, &mats).with_diffuse(&mats, 4);
            let pred = problem.predict(&init);
            let e0: [Vec<f32>; 3] =
                std::array::from_fn(|c| init.data.iter().map(|v| v[c]).collect());
            let res0: [Vec<f32>; 3] = std::array::from_fn(|c| {
                problem
                    .obs
                    .iter()
                    .zip(&pred)
                    .map(|(o, p)| o.specular_observed[c] - p[c])
                    .collect()
            });
            problem.presolve_irls_rgb(e0, res0, &params).0
        };
        let rgb = run(obs.clone(), &mat);
        let red = |v: Vec3| Vec3::splat(v.x);
        let obs_red: Vec<LightingObservation> = obs
            .iter()
            .map(|o| LightingObservation {
                specular_observed: red(o.specular_observed),
                observed: red(o.observed),
                ..*o
            })
            .collect();
        let mut mat_red = mat;
        mat_red.rho_d = red(mat.rho_d);
        mat_red.rho_s = red(mat.rho_s);
        let solo = run(obs_red, &mat_red);
        assert_eq!(rgb[0], solo[0]);
        assert_eq!(solo[0], solo[1]);
        assert_eq!(solo[0], solo[2]);
        // Not a vacuous comparison: the solve moved, and the channels differ.
        let start: Vec<f32> = init.data.iter().map(|v| v.x).collect();
        assert_ne!(rgb[0], start);
        assert_ne!(rgb[0], rgb[2]);
    }

    #[test]
    fn irls_cg_presolve_fits_exact_data_better_than_gradient_steps() {
        // Exact data from a known lighting at the problem's own level, a flat start and a
        // weak prior: both presolves must descend, the conjugate-gradient one further on
        // as many operator applications, and closer to the known lighting.
        let n = 16;
        let (truth, lighting, mats) = glossy_under_studio(n, 0.1);
        let mut obs = observations(&lighting, &mats[0], 2000, 11);
        let problem0 = LightingProblem::new(n, obs.clone(), &mats);
        for (o, p) in obs.iter_mut().zip(problem0.predict(&truth)) {
            o.specular_observed = p;
            o.observed = p;
        }
        let problem = LightingProblem::new(n, obs, &mats);
        let init = flat_like(&truth);
        let run = |method: Presolve, iterations: usize, rounds: usize| {
            let params = WalkParams {
                iterations: 1,
                lambda: 1e-4,
                presolve_method: method,
                presolve_iterations: iterations,
                presolve_rounds: rounds,
                max_work_per_level: 1.0,
                ..Default::default()
            };
            problem.solve(&init, &params, 0.05, 1)
        };
        let err = |m: &CubeMap| -> f64 {
            let num: f64 = m
                .data
                .iter()
                .zip(&truth.data)
                .map(|(a, b)| (*a - *b).length_squared() as f64)
                .sum();
            let den: f64 = truth.data.iter().map(|b| b.length_squared() as f64).sum();
            (num / den).sqrt()
        };
        let (flat, s0) = run(Presolve::Bb, 0, 0);
        // 100 gradient steps (each one forward and one transpose product at least) against
        // 4 rounds of 25 conjugate-gradient steps (one of each per step).
        let (bb, s_bb) = run(Presolve::Bb, 100, 0);
        let (cg, s_cg) = run(Presolve::IrlsCg, 25, 4);
        assert!(
            s_bb.objective_after < s0.objective_after,
            "{s_bb:?} vs {s0:?}"
        );
        assert!(
            s_cg.objective_after < s_bb.objective_after,
            "{s_cg:?} vs {s_bb:?}"
        );
        assert!(
            err(&cg) < err(&bb) && err(&bb) < err(&flat),
            "{} {} {}",
            err(&cg),
            err(&bb),
            err(&flat)
        );
        assert!(cg.data.iter().all(|v| v.min_element() >= 0.0));
    }

    #[test]
    fn joint_presolve_keeps_the_irradiance_of_a_mostly_diffuse_surface() {
        // A surface whose specular part is a small share of its radiance, solved from a
        // start whose low frequencies are wrong: fitted to the specular share alone, the
        // lighting is free to leave the irradiance wrong; the joint fit must repair it.
        let n = 16;
        let (truth, lighting, mats) = under_studio(n, 0.5, 2.0, 0.1);
        let mut obs = observations(&lighting, &mats[0], 2000, 13);
        let mut start = truth.clone();
        let geo = CubeGeometry::new(n);
        for (v, d) in start.data.iter_mut().zip(&geo.direction) {
            *v *= 1.0 + 0.5 * d.y;
        }
        // As in the pipeline, the specular share is what remains after removing the diffuse
        // part predicted by the start's (wrong) lighting.
        let start_lighting = Lighting::new(start.clone());
        for o in &mut obs {
            let diffuse =
                mats[0].rho_d * start_lighting.irradiance(o.normal_world) / std::f32::consts::PI;
            o.specular_observed = (o.observed - diffuse).max(Vec3::ZERO);
        }
        let irradiance_error = |m: &CubeMap| -> f64 {
            let l = Lighting::new(m.clone());
            let (mut num, mut den) = (0.0f64, 0.0f64);
            for o in &obs {
                let a = l.irradiance(o.normal_world);
                let b = lighting.irradiance(o.normal_world);
                num += (a - b).length_squared() as f64;
                den += b.length_squared() as f64;
            }
            (num / den).sqrt()
        };
        let solve = |joint: bool| {
            let problem = LightingProblem::new(n, obs.clone(), &mats);
            let problem = if joint {
                problem.with_diffuse(&mats, 8)
            } else {
                problem
            };
            let params = WalkParams {
                iterations: 1,
                presolve_method: Presolve::IrlsCg,
                presolve_diffuse: joint,
                presolve_iterations: 25,
                presolve_rounds: 4,
                max_work_per_level: 1.0,
                ..Default::default()
            };
            problem.solve(&start, &params, 0.05, 1).0
        };
        let before = irradiance_error(&start);
        let joint = irradiance_error(&solve(true));
        let alone = irradiance_error(&solve(false));
        assert!(joint < 0.25 * before, "joint {joint} vs start {before}");
        // The diffuse operator is what repairs it: the specular-only fit does worse.
        assert!(
            joint < 0.5 * alone,
            "joint {joint} vs specular only {alone}"
        );
    }

    /// One grey GGX 0.1 material under the studio (16 texels per edge), solved from a flat
    /// start by the presolve alone, by the walk, and by the guarded walk; each lighting's
    /// relative residual against the observations (the forward model at that lighting).
    struct GuardCase {
        r_presolved: f64,
        r_walked: f64,
        r_guarded: f64,
        walked: CubeMap,
        guarded: CubeMap,
        stats: LevelStats,
    }

    fn guard_case(rho_d: f32, rho_s: f32, seed: u64, presolve: (usize, usize)) -> GuardCase {
        let n = 16;
        let (truth, lighting, mats) = under_studio(n, rho_d, rho_s, 0.1);
        let obs = observations(&lighting, &mats[0], 1500, seed);
        let geo = CubeGeometry::new(n);
        let mean = truth.integral(&geo) / (4.0 * std::f32::consts::PI);
        let start = CubeMap::constant(n, mean);
        let residual = |m: &CubeMap| -> f64 {
            let l = Lighting::new(m.clone());
            let (mut num, mut den) = (0.0f64, 0.0f64);
            for o in &obs {
                let p = Prefiltered::eval_one(&l, &mats[0], o.normal_world, o.view_world);
                num += (p - o.observed).length_squared() as f64;
                den += o.observed.length_squared() as f64;
            }
            (num / den).sqrt()
        };
        let solve = |guard: bool, quantum: f32| {
            let problem = LightingProblem::new(n, obs.clone(), &mats).with_diffuse(&mats, 8);
            let params = WalkParams {
                iterations: 4,
                quantum,
                walk_guard: guard,
                presolve_rounds: presolve.0,
                presolve_iterations: presolve.1,
                ..Default::default()
            };
            problem.solve(&start, &params, 0.05, 1)
        };
        let (presolved, _) = solve(false, 0.0);
        let (walked, _) = solve(false, WalkParams::default().quantum);
        let (guarded, stats) = solve(true, WalkParams::default().quantum);
        let case = GuardCase {
            r_presolved: residual(&presolved),
            r_walked: residual(&walked),
            r_guarded: residual(&guarded),
            walked,
            guarded,
            stats,
        };
        eprintln!(
            "residual: presolved {}, walked {}, guarded {}; {:?}",
            case.r_presolved, case.r_walked, case.r_guarded, case.stats
        );
        case
    }

    #[test]
    fn the_walk_guard_keeps_the_presolved_lighting_of_a_nearly_diffuse_surface() {
        // A surface whose specular signal is a tiny share of its radiance (rho_s 0.025 at
        // F(0) = 1.7%): Algorithm 1 fits that share with the diffuse part held, and every
        // step it takes moves the irradiance by more.
        let c = guard_case(0.5, 0.025, 17, (6, 40));
        let (r_pre, r_walk, r_guard) = (c.r_presolved, c.r_walked, c.r_guarded);
        assert!(
            r_walk > 1.5 * r_pre,
            "the unguarded walk must raise the residual here: {r_walk} against {r_pre} presolved"
        );
        assert!(c.stats.walk_reverted > 0, "{:?}", c.stats);
        assert!(
            r_guard <= r_pre * 1.000_001,
            "guarded {r_guard} against presolved {r_pre} (walked {r_walk})"
        );
    }

    #[test]
    fn the_walk_guard_keeps_the_walk_where_it_lowers_the_residual() {
        // The guard's other side: on a glossy surface whose specular signal dominates, the
        // walk sharpens a short presolve's lighting and lowers the residual against the
        // observations; a guard that reverted it (or always reverted) fails here.
        let c = guard_case(0.1, 20.0, 19, (1, 5));
        let (r_pre, r_walk) = (c.r_presolved, c.r_walked);
        assert!(
            r_walk < 0.95 * r_pre,
            "the walk must lower the residual here: {r_walk} against {r_pre} presolved"
        );
        assert_eq!(c.stats.walk_reverted, 0, "{:?}", c.stats);
        assert_eq!(
            c.guarded.data, c.walked.data,
            "the guard changed a walk that helped"
        );
    }
}
