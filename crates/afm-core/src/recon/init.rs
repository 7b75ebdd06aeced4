//! §4.4 initialisation.
//!
//! * **First NDF** (footprint `lambda = pi/2`): each point's trace is used as its own,
//!   hallucinated lighting, expanded orthogonally to the path its mirror direction traces
//!   on the sphere (Fig. 4a). Such a lighting is constant across the path, so the lobe's
//!   2D integral against its temporal gradient reduces to a 1D convolution along the path
//!   with the lobe's projection `P(s) = integral D(theta_h(s, u)) du`, where `s` is the arc
//!   length along the path and `u` the offset across it; we use `theta_h = |w_i - r| / 2`
//!   (exact at normal view, an approximation elsewhere that only this first estimate
//!   uses). The trace is sharpened with a 1D shock filter (the 1D form of eq. 11) before
//!   differencing, and eq. 10 is solved with the same monotone NNLS as later iterations.
//! * **Relative specular albedos** from pairs of intersecting traces (Fig. 4b): where two
//!   points' mirror paths cross, both see the same lighting, so the ratio of their
//!   (diffuse-floor-subtracted) trace values is the ratio of their specular albedos. The
//!   crossings are found with a spatial index (a cube-map grid over mirror directions),
//!   and `log rho_a - log rho_b = log(v_a / v_b)` is solved over all pairs by Gauss-Seidel
//!   up to one global scale.
//! * **Initial lighting** `E = I` (Algorithm 1, line 1): observations back-projected to
//!   their mirror directions, divided by the specular albedo and the Fresnel factor.
//! * **Diffuse correction** (eq. 17) after the first lighting solve.

use super::low_frequency::{sh9, SH_COUNT};
use crate::brdf::{fresnel_dielectric, FRESNEL_IOR};
use crate::cubemap::{luminance, CubeGeometry, CubeMap};
use crate::integral::irradiance_map;
use crate::ndf::{TabulatedNdf, NDF_SAMPLES};
use crate::nnls::{nnls_monotone_decreasing, NormalEquations};
use glam::Vec3;
use std::f32::consts::{FRAC_PI_2, PI};
use std::sync::OnceLock;

/// Number of arc-length samples of the projected basis table.
const PROFILE_SAMPLES: usize = 512;

/// `P_k(s)` for the 32 hat functions of a `lambda = pi/2` table, `s` in `[0, pi]`.
fn projected_basis() -> &'static Vec<[f32; NDF_SAMPLES]> {
    static TABLE: OnceLock<Vec<[f32; NDF_SAMPLES]>> = OnceLock::new();
    TABLE.get_or_init(|| {
        let lambda = FRAC_PI_2;
        let smax = 2.0 * lambda;
        (0..PROFILE_SAMPLES)
            .map(|i| {
                let s = i as f32 / (PROFILE_SAMPLES - 1) as f32 * smax;
                let mut row = [0.0f32; NDF_SAMPLES];
                let umax = (smax * smax - s * s).max(0.0).sqrt();
                let steps = 256;
                let du = umax / steps as f32;
                for j in 0..steps {
                    let u = (j as f32 + 0.5) * du;
                    let th = (s * s + u * u).sqrt() * 0.5;
                    if let Some((k, f)) = TabulatedNdf::hat_weights(lambda, th) {
                        // Both signs of u.
                        row[k] += 2.0 * du * (1.0 - f);
                        row[k + 1] += 2.0 * du * f;
                    }
                }
                row
            })
            .collect()
    })
}

fn profile_at(s: f32) -> Option<&'static [f32; NDF_SAMPLES]> {
    let table = projected_basis();
    let x = s.abs() / PI * (PROFILE_SAMPLES - 1) as f32;
    let i = x.round() as usize;
    table.get(i)
}

/// 1D shock filter (eq. 11 on a sampled curve) after a light blur, until the relative
/// change is below `tol`.
pub fn shock_filter_1d(values: &[f32], tol: f32, max_steps: usize) -> Vec<f32> {
    let n = values.len();
    if n < 3 {
        return values.to_vec();
    }
    // [1 2 1] / 4 blur against noise and ringing.
    let mut e: Vec<f32> = (0..n)
        .map(|i| {
            let a = values[i.saturating_sub(1)];
            let c = values[(i + 1).min(n - 1)];
            0.25 * a + 0.5 * values[i] + 0.25 * c
        })
        .collect();
    for _ in 0..max_steps {
        let next: Vec<f32> = (0..n)
            .map(|i| {
                let a = e[i.saturating_sub(1)];
                let c = e[(i + 1).min(n - 1)];
                let lap = a + c - 2.0 * e[i];
                // Upwind gradient magnitude (minmod of one-sided differences keeps the
                // front from overshooting).
                let gp = c - e[i];
                let gm = e[i] - a;
                let g = if gp * gm > 0.0 {
                    gp.abs().min(gm.abs())
                } else {
                    0.0
                };
                e[i] - lap.signum() * g * 0.5
            })
            .collect();
        let change: f32 = next.iter().zip(&e).map(|(a, b)| (a - b).abs()).sum();
        let total: f32 = e.iter().map(|v| v.abs()).sum();
        e = next;
        if total <= 0.0 || change / total < tol {
            break;
        }
    }
    e
}

/// One point's trace as the first-NDF estimate needs it: runs of consecutive valid
/// frames, each a list of `(luminance, mirror direction)`.
pub type TraceRuns = Vec<Vec<(f32, Vec3)>>;

/// The first NDF of one point (footprint pi/2), or `None` if its trace has no edge.
pub fn initial_ndf(runs: &TraceRuns, shock_tol: f32, edge_fraction: f32) -> Option<TabulatedNdf> {
    // Sharpened traces and their gradients, located at the mid-arc between samples.
    struct Run {
        mid: Vec<f32>,
        step: Vec<f32>,
        obs: Vec<f32>,
        grad: Vec<f32>,
    }
    let mut prepared = Vec::new();
    let mut gmax = 0.0f32;
    for run in runs {
        if run.len() < 4 {
            continue;
        }
        let vals: Vec<f32> = run.iter().map(|s| s.0).collect();
        let sharp = shock_filter_1d(&vals, shock_tol, 40);
        let mut arc = vec![0.0f32; run.len()];
        for i in 1..run.len() {
            arc[i] = arc[i - 1] + run[i - 1].1.dot(run[i].1).clamp(-1.0, 1.0).acos();
        }
        let m = run.len() - 1;
        let mid: Vec<f32> = (0..m).map(|i| 0.5 * (arc[i] + arc[i + 1])).collect();
        let step: Vec<f32> = (0..m).map(|i| arc[i + 1] - arc[i]).collect();
        let obs: Vec<f32> = (0..m).map(|i| vals[i + 1] - vals[i]).collect();
        let grad: Vec<f32> = (0..m).map(|i| sharp[i + 1] - sharp[i]).collect();
        gmax = grad.iter().fold(gmax, |g, v| g.max(v.abs()));
        prepared.push(Run {
            mid,
            step,
            obs,
            grad,
        });
    }
    if gmax <= 0.0 {
        return None;
    }
    let thresh = edge_fraction * gmax;
    let mut eq = NormalEquations::new(NDF_SAMPLES);
    let mut row = [0.0f64; NDF_SAMPLES];
    for run in &prepared {
        let edges: Vec<usize> = (0..run.grad.len())
            .filter(|&j| run.grad[j].abs() > thresh)
            .collect();
        if edges.is_empty() {
            continue;
        }
        for i in 0..run.obs.len() {
            row.fill(0.0);
            let mut any = false;
            for &j in &edges {
                let s = run.mid[i] - run.mid[j];
                if s.abs() > PI {
                    continue;
                }
                if let Some(p) = profile_at(s) {
                    let c = (run.grad[j] * run.step[i]) as f64;
                    for k in 0..NDF_SAMPLES {
                        row[k] += c * p[k] as f64;
                    }
                    any = true;
                }
            }
            if any {
                eq.add_row(&row, run.obs[i] as f64, 1.0);
            }
        }
    }
    if eq.rows == 0 {
        return None;
    }
    let d = nnls_monotone_decreasing(&eq.ata, &eq.atb, NDF_SAMPLES);
    let mut ndf = TabulatedNdf {
        lambda_rad: FRAC_PI_2,
        samples: [0.0; NDF_SAMPLES],
    };
    for k in 0..NDF_SAMPLES {
        ndf.samples[k] = d[k] as f32;
    }
    ndf.normalize()?;
    Some(ndf)
}

/// Spherical harmonics of the diffuse shading: orders 0, 1, 2 and 4 (a Lambertian
/// surface's irradiance has no order 3, and none of any odd order above 1).
pub const DIFFUSE_SH: usize = 18;

/// The real spherical harmonics of orders 0-2 ([`sh9`]) followed by the nine of order 4
/// (`Y_4-4 .. Y_44`), orthonormal on the sphere, at the unit direction `d`.
pub fn sh_diffuse(d: Vec3) -> [f32; DIFFUSE_SH] {
    let low = sh9(d);
    let (x, y, z) = (d.x, d.y, d.z);
    let (x2, y2, z2) = (x * x, y * y, z * z);
    let mut out = [0.0f32; DIFFUSE_SH];
    out[..SH_COUNT].copy_from_slice(&low);
    out[9] = 2.503_343 * x * y * (x2 - y2);
    out[10] = 1.770_130_8 * y * z * (3.0 * x2 - y2);
    out[11] = 0.946_174_7 * x * y * (7.0 * z2 - 1.0);
    out[12] = 0.669_046_5 * y * z * (7.0 * z2 - 3.0);
    out[13] = 0.105_785_55 * (35.0 * z2 * z2 - 30.0 * z2 + 3.0);
    out[14] = 0.669_046_5 * x * z * (7.0 * z2 - 3.0);
    out[15] = 0.473_087_35 * (x2 - y2) * (7.0 * z2 - 1.0);
    out[16] = 1.770_130_8 * x * z * (x2 - 3.0 * y2);
    out[17] = 0.625_835_7 * (x2 * x2 - 6.0 * x2 * y2 + y2 * y2);
    out
}

/// How many of [`sh_diffuse`]'s functions a diffuse shading of `order` (2 or 4) uses.
pub fn diffuse_sh_count(order: usize) -> usize {
    if order >= 4 {
        DIFFUSE_SH
    } else {
        SH_COUNT
    }
}

/// What [`fit_diffuse`] found: per point a diffuse albedo, and the diffuse shading
/// `S_c(n) = sum_k coeffs[c][k] Y_k(n)` (spherical harmonics of the world normal, orders
/// 0-2 or 0-4 as fitted, [`sh_diffuse`]) they multiply. The pair is known up to one scale
/// per channel: `S` has mean 1 over the sphere.
#[derive(Clone, Debug, PartialEq)]
pub struct DiffuseFit {
    pub rho_d: Vec<Vec3>,
    pub coeffs: [[f32; DIFFUSE_SH]; 3],
}

/// Irradiance / pi of a lighting with SH coefficients `L` is `(A_l / pi) L_lm`, with
/// `A_0 / pi = 1`, `A_1 / pi = 2 / 3`, `A_2 / pi = 1 / 4`, `A_4 / pi = -1 / 24`
/// (Ramamoorthi and Hanrahan 2001).
const SH_IRRADIANCE_OVER_PI: [f32; DIFFUSE_SH] = [
    1.0,
    2.0 / 3.0,
    2.0 / 3.0,
    2.0 / 3.0,
    0.25,
    0.25,
    0.25,
    0.25,
    0.25,
    -1.0 / 24.0,
    -1.0 / 24.0,
    -1.0 / 24.0,
    -1.0 / 24.0,
    -1.0 / 24.0,
    -1.0 / 24.0,
    -1.0 / 24.0,
    -1.0 / 24.0,
    -1.0 / 24.0,
];

impl DiffuseFit {
    /// The lighting (of the shading's orders) whose irradiance / pi is the shading
    /// (clamped at zero), at `n` texels per cube edge.
    pub fn lighting(&self, n: usize) -> CubeMap {
        CubeMap::from_fn(n, |w| {
            let y = sh_diffuse(w);
            Vec3::from_array(std::array::from_fn(|c| {
                (0..DIFFUSE_SH)
                    .map(|k| self.coeffs[c][k] / SH_IRRADIANCE_OVER_PI[k] * y[k])
                    .sum::<f32>()
                    .max(0.0)
            }))
        })
    }

    /// The shading at world normal `n` (clamped at zero).
    pub fn shading(&self, n: Vec3) -> Vec3 {
        let y = sh_diffuse(n);
        Vec3::from_array(std::array::from_fn(|c| {
            self.coeffs[c]
                .iter()
                .zip(&y)
                .map(|(a, b)| a * b)
                .sum::<f32>()
                .max(0.0)
        }))
    }

    /// The diffuse radiance predicted for `point` at world normal `n`.
    pub fn predict(&self, point: usize, n: Vec3) -> Vec3 {
        self.rho_d[point] * self.shading(n)
    }

    /// The scale per channel that carries the shading onto the irradiance of `env`
    /// (`rho_d = rho_fit / k` then reflects `rho_d Irr(env) / pi` ~ the fitted diffuse): the
    /// least-squares match of `S` to the projection of `Irr(env) / pi` on the shading's
    /// harmonics. `None` where `env` has no such component.
    pub fn scale_to(&self, env: &CubeMap) -> Option<Vec3> {
        let proj = sh_projection(env);
        let mut k = [0.0f32; 3];
        for c in 0..3 {
            let (mut num, mut den) = (0.0f64, 0.0f64);
            for j in 0..DIFFUSE_SH {
                let b = self.coeffs[c][j] as f64;
                num += b * SH_IRRADIANCE_OVER_PI[j] as f64 * proj[c][j];
                den += b * b;
            }
            k[c] = if den > 0.0 { (num / den) as f32 } else { 0.0 };
        }
        if k.iter().any(|v| !(v.is_finite() && *v > 0.0)) {
            return None;
        }
        Some(Vec3::from_array(k))
    }

    /// The diffuse part that the albedos `rho_d` show under `env`: the irradiance / pi of
    /// `env` up to `order` (2 or 4; orders 0-2 carry more than 99% of a Lambertian
    /// surface's irradiance under smooth lighting, less under small bright lights), scaled
    /// to a mean of 1, with the albedos carrying the scale. `None` where `env` has no
    /// positive mean in some channel.
    pub fn of_lighting(rho_d: &[Vec3], env: &CubeMap, order: usize) -> Option<DiffuseFit> {
        let proj = sh_projection(env);
        let y00 = sh9(Vec3::Z)[0] as f64;
        let mut coeffs = [[0.0f32; DIFFUSE_SH]; 3];
        let mut scale = [0.0f64; 3];
        for c in 0..3 {
            scale[c] = proj[c][0] * y00;
            if !(scale[c].is_finite() && scale[c] > 0.0) {
                return None;
            }
            for j in 0..diffuse_sh_count(order) {
                coeffs[c][j] = (SH_IRRADIANCE_OVER_PI[j] as f64 * proj[c][j] / scale[c]) as f32;
            }
        }
        let rho_d = rho_d
            .iter()
            .map(|r| Vec3::from_array(std::array::from_fn(|c| (r[c] as f64 * scale[c]) as f32)))
            .collect();
        Some(DiffuseFit { rho_d, coeffs })
    }
}

/// The coefficients of `env` on [`sh_diffuse`]'s harmonics, per channel.
fn sh_projection(env: &CubeMap) -> [[f64; DIFFUSE_SH]; 3] {
    let geo = CubeGeometry::new(env.n);
    let mut proj = [[0.0f64; DIFFUSE_SH]; 3];
    for (k, d) in geo.direction.iter().enumerate() {
        let y = sh_diffuse(*d);
        let v = env.data[k] * geo.solid_angle_sr[k];
        for c in 0..3 {
            for j in 0..DIFFUSE_SH {
                proj[c][j] += (v[c] * y[j]) as f64;
            }
        }
    }
    proj
}

/// A Lambertian fit to every seen point's observations, before anything else is known
/// (not in the paper, whose initialisation sets `rho_d = 0`): per point a diffuse albedo
/// and one smooth shading of the world normal shared by all points, by alternating least
/// squares. Specular highlights sit above the diffuse floor, so residuals above the
/// prediction get Cauchy weights with twice the residuals' robust scale and those below
/// it full weight: the fit follows each trace's lower envelope. `points[p]` holds the
/// point's `(world normal, radiance)` pairs (empty for points not seen). Each channel is
/// fitted on its own. `None` if no point has observations.
pub fn fit_diffuse(
    points: &[Vec<(Vec3, Vec3)>],
    rounds: usize,
    order: usize,
) -> Option<DiffuseFit> {
    let m = diffuse_sh_count(order);
    let total: usize = points.iter().map(Vec::len).sum();
    if total == 0 {
        return None;
    }
    let ys: Vec<Vec<[f32; DIFFUSE_SH]>> = points
        .iter()
        .map(|obs| obs.iter().map(|(n, _)| sh_diffuse(*n)).collect())
        .collect();
    let mut rho = vec![Vec3::ZERO; points.len()];
    let mut coeffs = [[0.0f32; DIFFUSE_SH]; 3];
    let y00 = sh9(Vec3::Z)[0];
    for c in 0..3 {
        // Start: constant shading, each point at its trace's 30% quantile.
        let mut b = [0.0f64; DIFFUSE_SH];
        b[0] = 1.0 / y00 as f64;
        let mut r: Vec<f64> = points
            .iter()
            .map(|obs| {
                let mut v: Vec<f32> = obs.iter().map(|(_, i)| i[c]).collect();
                if v.is_empty() {
                    return 0.0;
                }
                let k = (0.3 * (v.len() - 1) as f32) as usize;
                *v.select_nth_unstable_by(k, f32::total_cmp).1 as f64
            })
            .collect();
        let shade = |b: &[f64; DIFFUSE_SH], y: &[f32; DIFFUSE_SH]| -> f64 {
            b.iter()
                .zip(y)
                .map(|(a, v)| a * *v as f64)
                .sum::<f64>()
                .max(0.0)
        };
        for _ in 0..rounds {
            // Robust scale of the residuals.
            let mut abs: Vec<f64> = Vec::with_capacity(total);
            for (p, obs) in points.iter().enumerate() {
                for (o, y) in obs.iter().zip(&ys[p]) {
                    abs.push((o.1[c] as f64 - r[p] * shade(&b, y)).abs());
                }
            }
            let mid = abs.len() / 2;
            let sigma = 2.0 * 1.4826 * *abs.select_nth_unstable_by(mid, f64::total_cmp).1;
            let sigma = sigma.max(1e-12);
            let weight = |res: f64| -> f64 {
                if res <= 0.0 {
                    1.0
                } else {
                    1.0 / (1.0 + (res / sigma).powi(2))
                }
            };
            // The shading given the albedos.
            let mut ata = vec![0.0f64; m * m];
            let mut atb = vec![0.0f64; m];
            for (p, obs) in points.iter().enumerate() {
                for (o, y) in obs.iter().zip(&ys[p]) {
                    let i = o.1[c] as f64;
                    let w = weight(i - r[p] * shade(&b, y));
                    for j in 0..m {
                        let aj = r[p] * y[j] as f64;
                        atb[j] += w * aj * i;
                        for k in 0..m {
                            ata[j * m + k] += w * aj * r[p] * y[k] as f64;
                        }
                    }
                }
            }
            let tr: f64 = (0..m).map(|j| ata[j * m + j]).sum::<f64>();
            for j in 0..m {
                ata[j * m + j] += 1e-9 * tr.max(1e-30);
            }
            let Some(x) = super::low_frequency::solve_spd(&ata, &atb, m) else {
                break;
            };
            if x[0].is_nan() || x[0] <= 0.0 {
                break;
            }
            // Mean shading 1 over the sphere; the albedos carry the scale.
            let s = x[0] * y00 as f64;
            for j in 0..m {
                b[j] = x[j] / s;
            }
            for v in &mut r {
                *v *= s;
            }
            // The albedos given the shading.
            for (p, obs) in points.iter().enumerate() {
                let (mut num, mut den) = (0.0f64, 0.0f64);
                for (o, y) in obs.iter().zip(&ys[p]) {
                    let sh = shade(&b, y);
                    let i = o.1[c] as f64;
                    let w = weight(i - r[p] * sh);
                    num += w * i * sh;
                    den += w * sh * sh;
                }
                r[p] = if den > 0.0 { (num / den).max(0.0) } else { 0.0 };
            }
        }
        for (p, v) in r.iter().enumerate() {
            rho[p][c] = *v as f32;
        }
        for j in 0..DIFFUSE_SH {
            coeffs[c][j] = b[j] as f32;
        }
    }
    Some(DiffuseFit { rho_d: rho, coeffs })
}

/// One sample for the intersection index: point, mirror direction, trace value above
/// the point's diffuse floor.
#[derive(Clone, Copy, Debug)]
pub struct MirrorSample {
    pub point: u32,
    pub direction: Vec3,
    pub value: f32,
}

/// Relative specular albedos (geometric mean 1 over connected points) from crossings
/// of mirror paths, with `prior_pairs` pseudo-pairs pulling each point towards the common
/// level. Returns `(albedo per point, number of pair equations)`.
pub fn relative_specular_albedo(
    n_points: usize,
    samples: &[MirrorSample],
    grid_n: usize,
    max_angle_rad: f32,
    max_per_cell: usize,
    prior_pairs: f32,
) -> (Vec<f32>, usize) {
    let grid = CubeMap::new(grid_n);
    let mut cells: Vec<Vec<u32>> = vec![Vec::new(); grid.len()];
    for (i, s) in samples.iter().enumerate() {
        if s.value > 0.0 {
            cells[grid.texel_of(s.direction)].push(i as u32);
        }
    }
    let cos_lim = max_angle_rad.cos();
    // Pair equations: (a, b, log(v_a / v_b)).
    let mut eqs: Vec<(u32, u32, f32)> = Vec::new();
    for cell in &mut cells {
        if cell.len() > max_per_cell {
            // Deterministic thinning: keep an evenly spaced subset.
            let stride = cell.len() as f32 / max_per_cell as f32;
            let kept: Vec<u32> = (0..max_per_cell)
                .map(|k| cell[(k as f32 * stride) as usize])
                .collect();
            *cell = kept;
        }
        for x in 0..cell.len() {
            for y in x + 1..cell.len() {
                let a = &samples[cell[x] as usize];
                let b = &samples[cell[y] as usize];
                if a.point != b.point && a.direction.dot(b.direction) >= cos_lim {
                    eqs.push((a.point, b.point, (a.value / b.value).ln()));
                }
            }
        }
    }
    let mut adj: Vec<Vec<(u32, f32)>> = vec![Vec::new(); n_points];
    for &(a, b, d) in &eqs {
        adj[a as usize].push((b, d));
        adj[b as usize].push((a, -d));
    }
    // Gauss-Seidel on the log ratios, with a weak prior (`prior_pairs` pseudo-pairs) that
    // pulls every point towards the common level: a point joined to the rest only through
    // a chain of one or two partners (a pole of a sparse capture) otherwise inherits the
    // chain's errors, which reached 10^4 times the median on a 16x16-point, 60-frame
    // patchwork sphere. Points with many pairs are barely moved by it.
    let mut x = vec![0.0f32; n_points];
    for _ in 0..200 {
        for p in 0..n_points {
            if adj[p].is_empty() {
                continue;
            }
            let s: f32 = adj[p].iter().map(|(q, d)| x[*q as usize] + d).sum();
            x[p] = s / (adj[p].len() as f32 + prior_pairs.max(0.0));
        }
    }
    let connected: Vec<f32> = (0..n_points)
        .filter(|&p| !adj[p].is_empty())
        .map(|p| x[p])
        .collect();
    let mean = if connected.is_empty() {
        0.0
    } else {
        connected.iter().sum::<f32>() / connected.len() as f32
    };
    let rho = (0..n_points)
        .map(|p| {
            if adj[p].is_empty() {
                1.0
            } else {
                (x[p] - mean).exp()
            }
        })
        .collect();
    (rho, eqs.len())
}

/// `E = I`: observations back-projected to mirror directions on an `n`-texel map,
/// each divided by its point's specular albedo and the Fresnel factor at its view angle;
/// empty texels are filled from coarser levels (push-pull).
pub fn back_project(n: usize, samples: &[(Vec3, Vec3, f32)]) -> CubeMap {
    // samples: (mirror direction, observed radiance, cos(theta_o)), already divided by
    // the specular albedo.
    let mut sum = CubeMap::new(n);
    let mut count = vec![0.0f32; sum.len()];
    for (d, v, cos_o) in samples {
        let f = fresnel_dielectric(*cos_o, FRESNEL_IOR).max(1e-3);
        let k = sum.texel_of(*d);
        sum.data[k] += *v / f;
        count[k] += 1.0;
    }
    for (s, c) in sum.data.iter_mut().zip(&count) {
        if *c > 0.0 {
            *s /= *c;
        }
    }
    fill_holes(sum, count)
}

fn fill_holes(map: CubeMap, count: Vec<f32>) -> CubeMap {
    if count.iter().all(|c| *c > 0.0) || map.n == 1 {
        return map;
    }
    // Coarser level from the filled texels only.
    let n = map.n;
    let m = n / 2;
    let mut coarse = CubeMap::new(m);
    let mut ccount = vec![0.0f32; coarse.len()];
    for face in 0..6 {
        for j in 0..n {
            for i in 0..n {
                let k = map.index(face, i, j);
                if count[k] > 0.0 {
                    let kc = coarse.index(face, i / 2, j / 2);
                    coarse.data[kc] += map.data[k];
                    ccount[kc] += 1.0;
                }
            }
        }
    }
    for (s, c) in coarse.data.iter_mut().zip(&ccount) {
        if *c > 0.0 {
            *s /= *c;
        }
    }
    let coarse = fill_holes(coarse, ccount);
    let mut out = map;
    let geo = CubeGeometry::new(n);
    for k in 0..out.len() {
        if count[k] <= 0.0 {
            out.data[k] = coarse.lookup(geo.direction[k]);
        }
    }
    out
}

/// Eq. 17: subtracts the largest diffuse reflection of the lighting from itself,
/// `E' = E - rho'/pi integral E(w) (w_i . w) dw` with `rho'` per channel chosen so that
/// `min E' = 0` (`quantile = 0`, the paper's choice) or, more robustly, so that the given
/// fraction of the texels ends at zero. A single dark texel (a hole the initial lighting
/// filled poorly, a texel the non-negative solve clamped) pins the paper's minimum at
/// zero and with it the whole correction. Returns the corrected map and `rho'`.
pub fn diffuse_correction(env: &CubeMap, quantile: f32) -> (CubeMap, Vec3) {
    let src_n = env.n.min(16);
    let src = env.resampled(src_n);
    let irr = irradiance_map(&src, &CubeGeometry::new(src_n), env.n.min(32));
    let geo = CubeGeometry::new(env.n);
    let mut ratios: [Vec<f32>; 3] = Default::default();
    for (k, d) in geo.direction.iter().enumerate() {
        let e = env.data[k];
        let i = irr.lookup(*d) / PI;
        for c in 0..3 {
            if i[c] > 0.0 && e[c].is_finite() {
                ratios[c].push(e[c] / i[c]);
            }
        }
    }
    let pick = |mut v: Vec<f32>| -> f32 {
        if v.is_empty() {
            return 0.0;
        }
        v.sort_by(|a, b| a.total_cmp(b));
        let k =
            ((quantile.clamp(0.0, 1.0) * (v.len() - 1) as f32).round() as usize).min(v.len() - 1);
        v[k].max(0.0)
    };
    let [r, g, b] = ratios;
    let rho = Vec3::new(pick(r), pick(g), pick(b));
    let out = CubeMap {
        n: env.n,
        data: geo
            .direction
            .iter()
            .zip(&env.data)
            .map(|(d, e)| (*e - rho * irr.lookup(*d) / PI).max(Vec3::ZERO))
            .collect(),
    };
    (out, rho)
}

/// Luminance of an RGB observation (the NDF and the intersections work on it).
#[inline]
pub fn lum(v: Vec3) -> f32 {
    luminance(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lambertian_start_recovers_known_albedos_through_highlights() {
        // Points with known albedos under a smooth lighting E(w) = a + b w_z (per channel),
        // whose irradiance / pi is a + (2/3) b n_z exactly; every fifth observation carries
        // a highlight on top. The fit, carried onto E's irradiance by `scale_to`, must
        // give the albedos themselves.
        let a = Vec3::new(1.0, 0.8, 0.6);
        let b = Vec3::new(0.5, -0.3, 0.2);
        let env = CubeMap::from_fn(32, |w| a + b * w.z);
        let irr_over_pi = |n: Vec3| a + b * (2.0 / 3.0) * n.z;
        let mut rng = crate::synth::Rng::new(5);
        let rho: Vec<Vec3> = (0..40)
            .map(|_| {
                Vec3::new(rng.uniform(), rng.uniform(), rng.uniform()) * 0.8 + Vec3::splat(0.1)
            })
            .collect();
        let points: Vec<Vec<(Vec3, Vec3)>> = rho
            .iter()
            .enumerate()
            .map(|(p, r)| {
                if p == 7 {
                    return Vec::new(); // a point never seen
                }
                (0..60)
                    .map(|t| {
                        let n = Vec3::new(rng.normal(), rng.normal(), rng.normal()).normalize();
                        let highlight = if t % 5 == 0 {
                            2.0 * rng.uniform() + 0.5
                        } else {
                            0.0
                        };
                        (n, *r * irr_over_pi(n) + Vec3::splat(highlight))
                    })
                    .collect()
            })
            .collect();
        let fit = fit_diffuse(&points, 8, 2).unwrap();
        let k = fit.scale_to(&env).unwrap();
        let mut worst = 0.0f32;
        for (p, r) in rho.iter().enumerate() {
            if p == 7 {
                assert_eq!(fit.rho_d[p], Vec3::ZERO);
                continue;
            }
            let got = fit.rho_d[p] / k;
            worst = worst.max(((got - *r) / *r).abs().max_element());
        }
        assert!(worst < 0.03, "worst relative albedo error {worst}");
        // The shading follows the irradiance's shape.
        for n in [Vec3::Z, -Vec3::Z, Vec3::X] {
            let want = irr_over_pi(n);
            let got = fit.shading(n) * k;
            assert!(
                ((got - want) / want).abs().max_element() < 0.03,
                "{got} vs {want} at {n}"
            );
        }
        // Its lighting has that shading as irradiance, and is E itself up to the scale.
        let own = crate::integral::Lighting::new(fit.lighting(32));
        for n in [Vec3::Z, -Vec3::Z, Vec3::X] {
            let want = fit.shading(n);
            let got = own.irradiance(n) / PI;
            assert!(
                ((got - want) / want).abs().max_element() < 0.02,
                "{got} vs {want} at {n}"
            );
            let e = fit.lighting(32).lookup(n) * k;
            assert!(
                ((e - (a + b * n.z)) / (a + b * n.z)).abs().max_element() < 0.05,
                "{e} at {n}"
            );
        }
        // A plain least-squares fit would be pulled up by the highlights.
        let plain: f32 = points[0].iter().map(|(_, i)| i.x).sum::<f32>() / points[0].len() as f32;
        let mean_diffuse: f32 = points[0]
            .iter()
            .map(|(n, _)| rho[0].x * irr_over_pi(*n).x)
            .sum::<f32>()
            / 60.0;
        assert!(plain > 1.1 * mean_diffuse);
    }

    #[test]
    fn the_diffuse_harmonics_are_orthonormal() {
        // Integrated over a fine cube map, Y_j Y_k must give the identity.
        let geo = CubeGeometry::new(64);
        let mut gram = [[0.0f64; DIFFUSE_SH]; DIFFUSE_SH];
        for (d, w) in geo.direction.iter().zip(&geo.solid_angle_sr) {
            let y = sh_diffuse(*d);
            for j in 0..DIFFUSE_SH {
                for k in 0..DIFFUSE_SH {
                    gram[j][k] += (y[j] * y[k] * w) as f64;
                }
            }
        }
        for (j, row) in gram.iter().enumerate() {
            for (k, g) in row.iter().enumerate() {
                let want = if j == k { 1.0 } else { 0.0 };
                assert!((g - want).abs() < 2e-3, "<Y_{j}, Y_{k}> = {g}");
            }
        }
    }

    #[test]
    fn an_order_four_start_fits_the_albedos_under_sharp_lights() {
        // Lambertian points under the procedural studio (brute-force irradiance): the
        // order-4 shading's albedos are closer to the truth, up to one scale, than
        // order 2's.
        let env = crate::envmap::Procedural::Studio.to_cubemap(32);
        let lighting = crate::integral::Lighting::new(env.clone());
        let mut rng = crate::synth::Rng::new(11);
        let rho: Vec<f32> = (0..30).map(|_| 0.1 + 0.8 * rng.uniform()).collect();
        let points: Vec<Vec<(Vec3, Vec3)>> = rho
            .iter()
            .map(|r| {
                (0..80)
                    .map(|_| {
                        let n = Vec3::new(rng.normal(), rng.normal(), rng.normal()).normalize();
                        (n, *r * lighting.irradiance(n) / PI)
                    })
                    .collect()
            })
            .collect();
        let spread = |order: usize| -> f32 {
            let fit = fit_diffuse(&points, 8, order).unwrap();
            let ratio: Vec<f32> = fit.rho_d.iter().zip(&rho).map(|(g, r)| g.x / r).collect();
            let mean = ratio.iter().sum::<f32>() / ratio.len() as f32;
            (ratio.iter().map(|q| (q / mean - 1.0).powi(2)).sum::<f32>() / ratio.len() as f32)
                .sqrt()
        };
        let (two, four) = (spread(2), spread(4));
        eprintln!("albedo spread under the studio: order 2 {two:.4}, order 4 {four:.4}");
        assert!(
            four < 0.5 * two && four < 0.01,
            "order 4 {four}, order 2 {two}"
        );
    }

    #[test]
    fn diffuse_part_of_a_lighting_predicts_the_lambertian_radiance() {
        // A lighting of orders 0-2 has an irradiance of orders 0-2, which the prediction
        // must give exactly (up to the cube map's quadrature); under the procedural
        // studio's sharp lights the orders above 2 that it drops carry a few percent
        // (Ramamoorthi and Hanrahan 2001: over 99% of the energy is in orders 0-2).
        let smooth = CubeMap::from_fn(32, |w| {
            Vec3::new(1.0, 0.7, 0.4)
                + Vec3::new(0.5, -0.2, 0.1) * w.z
                + Vec3::splat(0.3) * w.x * w.y
        });
        assert!(
            relative_rms(&smooth, 2) < 0.01,
            "{}",
            relative_rms(&smooth, 2)
        );
        assert!(
            relative_rms(&smooth, 4) < 0.01,
            "{}",
            relative_rms(&smooth, 4)
        );
        let studio = crate::envmap::Procedural::Studio.to_cubemap(32);
        let (two, four) = (relative_rms(&studio, 2), relative_rms(&studio, 4));
        eprintln!("prediction under the studio: order 2 {two:.4}, order 4 {four:.4}");
        assert!(two < 0.08, "{two}");
        // Order 4 holds most of what order 2 drops (the Lambertian kernel's order-4 term is
        // A_4 / A_0 = -1/24; orders 6 and up are below 1/64).
        assert!(four < 0.5 * two, "order 4 {four}, order 2 {two}");
        // A black lighting has no diffuse part to scale.
        assert!(DiffuseFit::of_lighting(&[Vec3::ONE], &CubeMap::new(8), 2).is_none());
    }

    /// The relative RMS difference of [`DiffuseFit::of_lighting`]'s prediction from the
    /// brute-force Lambertian radiance under `env`, over normals spread over the sphere.
    fn relative_rms(env: &CubeMap, order: usize) -> f32 {
        let lighting = crate::integral::Lighting::new(env.clone());
        let rho = [Vec3::new(0.5, 0.3, 0.1), Vec3::new(0.05, 0.2, 0.9)];
        let fit = DiffuseFit::of_lighting(&rho, env, order).unwrap();
        let (mut num, mut den) = (Vec3::ZERO, Vec3::ZERO);
        for (p, r) in rho.iter().enumerate() {
            for k in 0..200 {
                // A spiral over the whole sphere.
                let z = 1.0 - 2.0 * (k as f32 + 0.5) / 200.0;
                let a = k as f32 * 2.399_963;
                let s = (1.0 - z * z).sqrt();
                let n = Vec3::new(s * a.cos(), s * a.sin(), z);
                let want = *r * lighting.irradiance(n) / PI;
                let got = fit.predict(p, n);
                num += (got - want) * (got - want);
                den += want * want;
            }
        }
        (num / den).max_element().sqrt()
    }

    /// Point `p`'s mirror path: a great circle (its own axis) sampled at 720 directions,
    /// each observed as `rho * e(direction)`.
    fn great_circle_samples(p: usize, rho: f32, e: &dyn Fn(Vec3) -> f32) -> Vec<MirrorSample> {
        let axis = Vec3::new((p as f32 * 1.3).cos(), (p as f32 * 0.7).sin(), 0.4).normalize();
        let (t1, t2) = crate::cubemap::tangent_frame(axis);
        (0..720)
            .map(|k| {
                let a = k as f32 / 720.0 * std::f32::consts::TAU;
                let d = (t1 * a.cos() + t2 * a.sin()).normalize();
                MirrorSample {
                    point: p as u32,
                    direction: d,
                    value: rho * e(d),
                }
            })
            .collect()
    }

    #[test]
    fn trace_intersection_ratios_recover_known_relative_albedos() {
        // Five points whose mirror paths are great circles through a shared lighting;
        // the observed value is rho_p * E(direction).
        let rho_true = [1.0f32, 2.0, 0.5, 4.0, 1.5];
        let e = |d: Vec3| 1.0 + 0.5 * d.x + 0.3 * d.y * d.z + 0.8 * (d.z > 0.3) as u8 as f32;
        let mut samples = Vec::new();
        for (p, rho) in rho_true.iter().enumerate() {
            samples.extend(great_circle_samples(p, *rho, &e));
        }
        let (rho, eqs) = relative_specular_albedo(5, &samples, 32, 0.02, 64, 2.0);
        assert!(eqs > 10, "{eqs} equations");
        // Compare up to the global scale: ratios to point 0.
        for p in 1..5 {
            let got = rho[p] / rho[0];
            let want = rho_true[p] / rho_true[0];
            assert!(
                (got / want - 1.0).abs() < 0.05,
                "point {p}: {got} vs {want}"
            );
        }
    }

    #[test]
    fn a_point_joined_by_one_wild_pair_stays_near_the_common_level() {
        // Four well-connected points of albedo 1 under a varying lighting, and a fifth
        // whose only crossing (a handful of pairs with point 0's neighbouring samples) says
        // 10^4: the prior pulls it at least ten times towards the others. The rest of those
        // pairs' residual falls on point 0, so the others stay within 15% (without the
        // prior they are exact and the fifth point takes the pairs' 10^4).
        let e = |d: Vec3| 1.0 + 0.5 * d.x + 0.8 * (d.z > 0.3) as u8 as f32;
        let mut samples = Vec::new();
        for p in 0..4 {
            samples.extend(great_circle_samples(p, 1.0, &e));
        }
        let d0 = samples[0].direction;
        samples.push(MirrorSample {
            point: 4,
            direction: d0,
            value: 1e4 * e(d0),
        });
        let (rho, _) = relative_specular_albedo(5, &samples, 32, 0.02, 64, 2.0);
        for p in 1..4 {
            assert!(
                (rho[p] / rho[0] - 1.0).abs() < 0.15,
                "point {p}: {}",
                rho[p] / rho[0]
            );
        }
        let wild = rho[4] / rho[0];
        assert!(wild > 1.0 && wild < 1e3, "wild point at {wild}");
    }

    #[test]
    fn shock_filter_1d_sharpens_a_ramp() {
        let v: Vec<f32> = (0..60)
            .map(|i| (((i as f32) - 30.0) / 6.0).tanh())
            .collect();
        let s = shock_filter_1d(&v, 0.01, 60);
        let steep = |x: &[f32]| {
            (1..x.len())
                .map(|i| (x[i] - x[i - 1]).abs())
                .fold(0.0, f32::max)
        };
        assert!(
            steep(&s) > 2.0 * steep(&v),
            "{} vs {}",
            steep(&s),
            steep(&v)
        );
        assert!((s[5] - v[5]).abs() < 0.05 && (s[55] - v[55]).abs() < 0.05);
    }

    #[test]
    fn diffuse_correction_removes_a_constant_floor() {
        // A lighting that is a Lambertian reflection's worth brighter everywhere: after
        // the correction its minimum is zero and bright features survive.
        let base = crate::envmap::Procedural::Studio.to_cubemap(16);
        let (out, rho) = diffuse_correction(&base, 0.0);
        let min = out
            .data
            .iter()
            .map(|v| v.min_element())
            .fold(f32::INFINITY, f32::min);
        assert!(min.abs() < 1e-4, "min {min}");
        assert!(rho.min_element() >= 0.0);
        let max_in = base
            .data
            .iter()
            .map(|v| v.max_element())
            .fold(0.0, f32::max);
        let max_out = out.data.iter().map(|v| v.max_element()).fold(0.0, f32::max);
        assert!(max_out > 0.8 * max_in);
    }

    #[test]
    fn diffuse_correction_by_quantile_ignores_a_few_dark_texels() {
        // A procedural map plus a uniform floor of 0.5, with 1% of its texels zeroed: the
        // paper's minimum finds rho' = 0 and removes nothing; the 5% quantile removes
        // most of the floor.
        let n = 16;
        let studio = crate::envmap::Procedural::Studio.to_cubemap(n);
        let mean = studio
            .data
            .iter()
            .map(|v| v.element_sum() / 3.0)
            .sum::<f32>()
            / studio.len() as f32;
        let mut env = studio.map(|v| v + Vec3::splat(0.5 * mean));
        let dark = env.len() / 100;
        let len = env.len();
        for k in 0..dark {
            env.data[k * 97 % len] = Vec3::ZERO;
        }
        let (_, rho_min) = diffuse_correction(&env, 0.0);
        assert_eq!(rho_min, Vec3::ZERO);
        let (out, rho) = diffuse_correction(&env, 0.05);
        assert!(rho.min_element() > 0.0, "{rho}");
        let floor = |m: &CubeMap| -> f32 {
            let mut v: Vec<f32> = m.data.iter().map(|c| c.element_sum() / 3.0).collect();
            v.sort_by(|a, b| a.total_cmp(b));
            v[v.len() / 5]
        };
        // The 20th-percentile level drops by more than half the added floor.
        assert!(
            floor(&out) < floor(&env) - 0.25 * mean,
            "{} vs {}",
            floor(&out),
            floor(&env)
        );
    }
}
