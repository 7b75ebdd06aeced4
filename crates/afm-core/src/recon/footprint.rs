//! Pixel footprints (not in the paper): the diffuse albedos of a diffuse-only object solved
//! jointly over neighbouring points.
//!
//! A trace sample is not the point's own radiance. The camera's pixel integrates the
//! surface over its footprint, and the trace interpolates bilinearly between pixel centres
//! ([`TraceSet::sample_one_frame`]), so a point next to another material sees some of it,
//! and a point near a pole, where many points share a pixel, sees all of them. §4.2 fits
//! each point to its own trace alone and takes that blend into the point's albedo: on the
//! issue-size capture of the diffuse-only patchwork (128x128 points, 256 px) the points
//! next to a cell border were 5.4% off and those near the poles 9.3%, against 1.6%
//! elsewhere; solved here, 1.6% and 3.4% (docs/measurements.md).
//!
//! Here every observation of a diffuse-only object is modelled as what the result maps
//! predict when a renderer reads them as textures: the atlas's bilinear interpolation
//! between points ([`PointInterpolator`]), averaged over `s x s` samples per pixel, then
//! the trace's four bilinear taps:
//!
//! `o_p(f) = sum_q W_pq(f) rho_q E(n_q(f)) / pi`,
//!
//! with `W_pq(f)` the weight point `q` gets in that sample (they sum to 1 where every
//! sample hits the object). The albedos of all points then solve one sparse linear least
//! squares per channel, by conjugate gradients on the normal equations started from the
//! per-point fits and damped towards them ([`DAMPING`]), projected onto `rho >= 0` at the
//! end, and kept where they explain the observations clearly better ([`MIN_GAIN`]). The
//! observations are those the per-point fit uses ([`crate::recon::Solver::albedo_stage`]'s
//! thinning to `densify_observations`, then [`albedo::frontal_views`]).
//!
//! Only the diffuse-only case is solved this way: with a specular term every entry of
//! `W_pq(f)` would need the specular trace of the neighbour `q` at that frame as well, about
//! ten lobe integrals per row where the per-point fit needs one (rows on one frame subset
//! shared by all points would bring that near one; not tried).

use glam::Vec3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::integral::Lighting;
use crate::mesh::Mesh;
use crate::raster::{rasterize, GBuffer};
use crate::recon::albedo;
use crate::recon::traces::TraceSet;
use crate::render::{facing_points, PointInterpolator};

/// Weight of the damping towards the per-point fits, relative to each point's own diagonal
/// of the normal equations: small enough to leave the data in charge, large enough that a
/// point no observation pins down keeps its per-point albedo.
pub const DAMPING: f64 = 1e-2;

/// Conjugate-gradient steps of the joint solve (the system is a blur with a dominant own
/// weight; the residual settles within a few tens of steps).
pub const CG_ITERATIONS: usize = 60;

/// Most samples per pixel axis [`Params::footprint_samples_per_axis`] may ask for (the
/// g-buffers of [`FRAME_CHUNK`] frames grow with its square).
///
/// [`Params::footprint_samples_per_axis`]: crate::recon::Params::footprint_samples_per_axis
pub const MAX_SAMPLES_PER_AXIS: u32 = 9;

/// The joint solve replaces the per-point fits only where it lowers the rows' relative
/// RMS residual by at least this fraction. Where the object is not diffuse-only after all
/// (a faint lobe that model selection dropped), the footprints cannot explain what is
/// left, and the joint solve spreads it over the neighbours instead: on the three such
/// spheres of the sweep it lowered the residual by 5% and raised the albedo
/// error from 0.38% to 0.52%, where the diffuse patchworks it is meant for lose 80-99% of
/// their residual.
pub const MIN_GAIN: f64 = 0.25;

/// Frames rasterised at once (bounds the g-buffers held in memory).
const FRAME_CHUNK: usize = 8;

/// What [`solve_diffuse_albedos`] did.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct FootprintStats {
    /// Observations (rows) in the solve.
    pub rows: usize,
    /// Non-zero weights over all rows.
    pub entries: usize,
    /// RMS residual of the rows (relative to the RMS observation) under the per-point
    /// albedos, the model above.
    pub relative_rms_before: f64,
    /// The same under the jointly solved albedos.
    pub relative_rms_after: f64,
    /// Whether the joint solve was kept: it lowered the residual by at least
    /// [`MIN_GAIN`] (otherwise the per-point fits stay).
    pub kept: bool,
    /// Seconds spent building the rows.
    pub seconds_rows: f64,
    /// Seconds spent solving.
    pub seconds_solve: f64,
}

/// One point's rows: `observed[r]` against `sum entries[start[r]..start[r + 1]]`, each entry
/// a point index and its coefficient per channel (`W_pq E(n_q) / pi`).
#[derive(Default)]
struct PointRows {
    observed: Vec<Vec3>,
    start: Vec<u32>,
    entries: Vec<(u32, Vec3)>,
}

/// The frames of point `p` that the per-point diffuse-only fit uses: its valid frames
/// thinned evenly to at most `cap` (all where 0), then the frontal ones
/// ([`albedo::frontal_views`]).
pub fn fitted_frames(traces: &TraceSet, p: usize, cap: usize, min_cos_view: f32) -> Vec<usize> {
    let thinned = traces.thinned_valid_frames(p, cap);
    let cos: Vec<f32> = thinned
        .iter()
        .map(|&f| traces.normal_world(p, f).dot(traces.view_world(p, f)))
        .collect();
    thinned
        .into_iter()
        .zip(albedo::frontal_views(&cos, min_cos_view))
        .filter(|(_, k)| *k)
        .map(|(f, _)| f)
        .collect()
}

/// `(point, weight)` of the trace sample of a point projected at pixel coordinates `px` in
/// a frame rasterised as `gbuf`: the four bilinear taps between pixel centres, each the
/// mean over its `s x s` samples of the atlas interpolation among the points facing the
/// camera, as `render::render_image` forms a pixel. Merged by point, in point order.
fn sample_weights(
    gbuf: &GBuffer,
    interp: &PointInterpolator,
    facing: &[bool],
    px: glam::Vec2,
    scratch: &mut Vec<(u32, f32)>,
    out: &mut Vec<(u32, f32)>,
) {
    out.clear();
    let s = gbuf.samples_per_axis;
    let (w, h) = (gbuf.width as i64, gbuf.height as i64);
    let x = px.x - 0.5;
    let y = px.y - 0.5;
    let (x0, y0) = (x.floor() as i64, y.floor() as i64);
    let (fx, fy) = (x - x0 as f32, y - y0 as f32);
    let per_sample = 1.0 / (s * s) as f32;
    for (dx, dy, tap) in [
        (0, 0, (1.0 - fx) * (1.0 - fy)),
        (1, 0, fx * (1.0 - fy)),
        (0, 1, (1.0 - fx) * fy),
        (1, 1, fx * fy),
    ] {
        let (xi, yi) = (x0 + dx, y0 + dy);
        if tap <= 0.0 || xi < 0 || yi < 0 || xi >= w || yi >= h {
            continue;
        }
        for sy in 0..s {
            for sx in 0..s {
                let k = gbuf.sample_index(xi as u32 * s + sx, yi as u32 * s + sy);
                let tri = gbuf.triangle[k];
                if tri == u32::MAX {
                    continue;
                }
                interp.weights(tri, gbuf.barycentric[k], scratch);
                let wsum: f32 = scratch
                    .iter()
                    .filter(|(q, _)| facing[*q as usize])
                    .map(|(_, wt)| *wt)
                    .sum();
                if wsum <= 0.0 {
                    continue;
                }
                let f = tap * per_sample / wsum;
                for &(q, wt) in scratch.iter() {
                    if facing[q as usize] {
                        out.push((q, wt * f));
                    }
                }
            }
        }
    }
    out.sort_by_key(|(q, _)| *q);
    out.dedup_by(|b, a| {
        if a.0 == b.0 {
            a.1 += b.1;
            true
        } else {
            false
        }
    });
}

/// Solves the diffuse albedos of every point jointly under `lighting` (module docs).
/// `rho_d` holds the per-point fits on entry (the start and the damping's target; points
/// with `solve[p]` false are held there) and the solved albedos on return, where the
/// solve lowered the residual by at least [`MIN_GAIN`] (`kept`); otherwise it is left as
/// it was. `frames[p]` are the frames whose observations of point `p` enter, in increasing
/// order (empty for points not solved).
pub fn solve_diffuse_albedos(
    traces: &TraceSet,
    mesh: &Mesh,
    lighting: &Lighting,
    frames: &[Vec<usize>],
    solve: &[bool],
    rho_d: &mut [Vec3],
    samples_per_axis: u32,
    mut progress: impl FnMut(usize),
) -> FootprintStats {
    let np = traces.n_points();
    debug_assert_eq!(frames.len(), np);
    debug_assert_eq!(rho_d.len(), np);
    let t = std::time::Instant::now();
    let interp = PointInterpolator::new(mesh, &traces.points);
    // Which (point, frame) pairs enter, by frame.
    let nf = traces.n_frames();
    let mut rows: Vec<PointRows> = (0..np).map(|_| PointRows::default()).collect();
    let mut f0 = 0;
    while f0 < nf {
        let f1 = (f0 + FRAME_CHUNK).min(nf);
        let gbufs: Vec<(GBuffer, Vec<bool>)> = (f0..f1)
            .into_par_iter()
            .map(|f| {
                let pose = traces.poses[f];
                (
                    rasterize(mesh, pose, &traces.camera, samples_per_axis),
                    facing_points(&traces.points, &traces.camera, pose),
                )
            })
            .collect();
        rows.par_iter_mut().enumerate().for_each(|(p, pr)| {
            if !solve[p] {
                return;
            }
            let (mut scratch, mut wts) = (Vec::new(), Vec::new());
            let lo = frames[p].partition_point(|&f| f < f0);
            let hi = frames[p].partition_point(|&f| f < f1);
            for &f in &frames[p][lo..hi] {
                let (gbuf, facing) = &gbufs[f - f0];
                let Some((px, _)) = traces.camera.project(traces.position_world(p, f)) else {
                    continue;
                };
                sample_weights(gbuf, &interp, facing, px, &mut scratch, &mut wts);
                if wts.is_empty() {
                    continue;
                }
                if pr.start.is_empty() {
                    pr.start.push(0);
                }
                pr.observed.push(traces.radiance[traces.index(p, f)]);
                for &(q, wt) in &wts {
                    let e = lighting.irradiance(traces.normal_world(q as usize, f))
                        / std::f32::consts::PI;
                    pr.entries.push((q, e * wt));
                }
                pr.start.push(pr.entries.len() as u32);
            }
        });
        progress(f1 - f0);
        f0 = f1;
    }
    let seconds_rows = t.elapsed().as_secs_f64();
    let t = std::time::Instant::now();
    let mut stats = solve_rows(&rows, solve, rho_d);
    stats.seconds_rows = seconds_rows;
    stats.seconds_solve = t.elapsed().as_secs_f64();
    stats
}

/// `A x` per row, all points' rows in point order.
fn apply(rows: &[PointRows], x: &[[f64; 3]]) -> Vec<Vec<[f64; 3]>> {
    rows.par_iter()
        .map(|pr| {
            (0..pr.observed.len())
                .map(|r| {
                    let mut acc = [0.0f64; 3];
                    for &(q, c) in &pr.entries[pr.start[r] as usize..pr.start[r + 1] as usize] {
                        for k in 0..3 {
                            acc[k] += c[k] as f64 * x[q as usize][k];
                        }
                    }
                    acc
                })
                .collect()
        })
        .collect()
}

/// Column lists of the transpose: for every point `q`, `(point p, row r, entry e)` of the
/// entries that name it, in `(p, r)` order, so that `A^T y` is a deterministic gather.
fn transpose(rows: &[PointRows], np: usize) -> Vec<Vec<(u32, u32, u32)>> {
    let mut cols: Vec<Vec<(u32, u32, u32)>> = vec![Vec::new(); np];
    for (p, pr) in rows.iter().enumerate() {
        for r in 0..pr.observed.len() {
            for e in pr.start[r]..pr.start[r + 1] {
                let q = pr.entries[e as usize].0 as usize;
                cols[q].push((p as u32, r as u32, e));
            }
        }
    }
    cols
}

fn apply_transpose(
    rows: &[PointRows],
    cols: &[Vec<(u32, u32, u32)>],
    y: &[Vec<[f64; 3]>],
) -> Vec<[f64; 3]> {
    cols.par_iter()
        .map(|list| {
            let mut acc = [0.0f64; 3];
            for &(p, r, e) in list {
                let c = rows[p as usize].entries[e as usize].1;
                let v = y[p as usize][r as usize];
                for k in 0..3 {
                    acc[k] += c[k] as f64 * v[k];
                }
            }
            acc
        })
        .collect()
}

/// Damped least squares `min |A x - o|^2 + mu sum_q d_q |x_q - x0_q|^2` per channel
/// (`d_q` the diagonal of `A^T A`, `mu` [`DAMPING`]), by Jacobi-preconditioned conjugate
/// gradients on the normal equations for `x - x0`; points outside `solve` are held at `x0`.
fn solve_rows(rows: &[PointRows], solve: &[bool], rho_d: &mut [Vec3]) -> FootprintStats {
    let np = rho_d.len();
    let cols = transpose(rows, np);
    let x0: Vec<[f64; 3]> = rho_d
        .iter()
        .map(|v| [v.x as f64, v.y as f64, v.z as f64])
        .collect();
    let observed: Vec<&[Vec3]> = rows.iter().map(|pr| pr.observed.as_slice()).collect();
    let entries: usize = rows.iter().map(|pr| pr.entries.len()).sum();
    let n_rows: usize = observed.iter().map(|o| o.len()).sum();
    let oo: f64 = observed
        .iter()
        .flat_map(|o| o.iter())
        .map(|v| v.length_squared() as f64)
        .sum();
    // Residual o - A x0.
    let ax0 = apply(rows, &x0);
    let res0: Vec<Vec<[f64; 3]>> = ax0
        .iter()
        .zip(&observed)
        .map(|(a, o)| {
            a.iter()
                .zip(o.iter())
                .map(|(a, o)| [o.x as f64 - a[0], o.y as f64 - a[1], o.z as f64 - a[2]])
                .collect()
        })
        .collect();
    let sq = |r: &[Vec<[f64; 3]>]| -> f64 {
        r.iter()
            .flat_map(|v| v.iter())
            .map(|v| v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
            .sum()
    };
    let rel = |s: f64| if oo > 0.0 { (s / oo).sqrt() } else { 0.0 };
    let before = rel(sq(&res0));
    // Diagonal of A^T A per channel.
    let diag: Vec<[f64; 3]> = cols
        .par_iter()
        .map(|list| {
            let mut d = [0.0f64; 3];
            for &(p, _, e) in list {
                let c = rows[p as usize].entries[e as usize].1;
                for k in 0..3 {
                    d[k] += (c[k] as f64).powi(2);
                }
            }
            d
        })
        .collect();
    let active: Vec<[bool; 3]> = (0..np)
        .map(|q| std::array::from_fn(|k| solve[q] && diag[q][k] > 0.0))
        .collect();
    let mask = |v: &mut [[f64; 3]]| {
        for (x, a) in v.iter_mut().zip(&active) {
            for k in 0..3 {
                if !a[k] {
                    x[k] = 0.0;
                }
            }
        }
    };
    // Normal-equation operator M d = A^T A d + mu D d on the active unknowns.
    let op = |d: &[[f64; 3]]| -> Vec<[f64; 3]> {
        let mut out = apply_transpose(rows, &cols, &apply(rows, d));
        for q in 0..np {
            for k in 0..3 {
                out[q][k] += DAMPING * diag[q][k] * d[q][k];
            }
        }
        mask(&mut out);
        out
    };
    let precond: Vec<[f64; 3]> = diag
        .iter()
        .map(|d| {
            std::array::from_fn(|k| {
                if d[k] > 0.0 {
                    1.0 / ((1.0 + DAMPING) * d[k])
                } else {
                    0.0
                }
            })
        })
        .collect();
    let mut b = apply_transpose(rows, &cols, &res0);
    mask(&mut b);
    let dot = |a: &[[f64; 3]], b: &[[f64; 3]]| -> [f64; 3] {
        let mut s = [0.0f64; 3];
        for (x, y) in a.iter().zip(b) {
            for k in 0..3 {
                s[k] += x[k] * y[k];
            }
        }
        s
    };
    let mut d = vec![[0.0f64; 3]; np];
    let mut r = b;
    let mut z: Vec<[f64; 3]> = r
        .iter()
        .zip(&precond)
        .map(|(r, m)| std::array::from_fn(|k| r[k] * m[k]))
        .collect();
    let mut dir = z.clone();
    let mut rz = dot(&r, &z);
    for _ in 0..CG_ITERATIONS {
        if rz.iter().all(|v| *v <= 0.0) {
            break;
        }
        let md = op(&dir);
        let dmd = dot(&dir, &md);
        let alpha: [f64; 3] =
            std::array::from_fn(|k| if dmd[k] > 0.0 { rz[k] / dmd[k] } else { 0.0 });
        for q in 0..np {
            for k in 0..3 {
                d[q][k] += alpha[k] * dir[q][k];
                r[q][k] -= alpha[k] * md[q][k];
            }
        }
        for q in 0..np {
            for k in 0..3 {
                z[q][k] = r[q][k] * precond[q][k];
            }
        }
        let rz_new = dot(&r, &z);
        let beta: [f64; 3] =
            std::array::from_fn(|k| if rz[k] > 0.0 { rz_new[k] / rz[k] } else { 0.0 });
        for q in 0..np {
            for k in 0..3 {
                dir[q][k] = z[q][k] + beta[k] * dir[q][k];
            }
        }
        rz = rz_new;
    }
    let x: Vec<[f64; 3]> = x0
        .iter()
        .zip(&d)
        .map(|(x, d)| std::array::from_fn(|k| (x[k] + d[k]).max(0.0)))
        .collect();
    let ax = apply(rows, &x);
    let after: f64 = ax
        .iter()
        .zip(&observed)
        .flat_map(|(a, o)| a.iter().zip(o.iter()))
        .map(|(a, o)| {
            (o.x as f64 - a[0]).powi(2) + (o.y as f64 - a[1]).powi(2) + (o.z as f64 - a[2]).powi(2)
        })
        .sum();
    let after = rel(after);
    let kept = after.is_finite() && after <= (1.0 - MIN_GAIN) * before;
    if kept {
        for (v, x) in rho_d.iter_mut().zip(&x) {
            if x.iter().all(|c| c.is_finite()) {
                *v = Vec3::new(x[0] as f32, x[1] as f32, x[2] as f32);
            }
        }
    }
    FootprintStats {
        rows: n_rows,
        entries,
        relative_rms_before: before,
        relative_rms_after: after,
        kept,
        seconds_rows: 0.0,
        seconds_solve: 0.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Camera;
    use crate::envmap::Procedural;
    use crate::integral::Prefiltered;
    use crate::points::SurfacePoints;
    use crate::synth::{MaterialLayout, MaterialParams, Perturbations, RotationPlan, SynthScene};

    /// A diffuse patchwork sphere (2x2 cells of four colours, 16x16 points, 64 px,
    /// orthographic, two axes) rendered as `afm synth` renders it: every point shaded, the
    /// radiance interpolated over the atlas and averaged over 3x3 samples per pixel.
    fn diffuse_capture(frames: usize) -> (Mesh, TraceSet, Lighting, Vec<Vec3>) {
        let mesh = Mesh::uv_sphere(1.0, 24, 48);
        let camera =
            Camera::look_at_orthographic(Vec3::new(0.0, 0.0, 5.0), Vec3::ZERO, 64, 64, 2.3);
        let materials = MaterialParams::diffuse_four().to_vec();
        let environment = Procedural::Studio.to_cubemap(16);
        let scene = SynthScene {
            mesh: mesh.clone(),
            materials: MaterialLayout::Patchwork {
                materials,
                cells: 2,
            },
            environment: environment.clone(),
            camera,
            plan: RotationPlan::Axes(2),
            frames,
            centre_world: Vec3::ZERO,
            shading_points: (16, 16),
            samples_per_axis: 3,
            noise_rel: 0.0,
            perturb: Perturbations::default(),
            seed: 5,
        };
        let out = scene.render(&Prefiltered, |_| {}).unwrap();
        let points = SurfacePoints::uv_atlas(&mesh, 16, 16).unwrap();
        let truth: Vec<Vec3> = scene
            .point_materials(&points)
            .iter()
            .map(|m| m.rho_d)
            .collect();
        let mut traces = TraceSet::new(points, camera, out.recorded_poses.clone());
        traces
            .sample_frames(
                &mesh,
                |f| {
                    Ok((
                        out.frames[f].radiance.clone(),
                        vec![true; out.frames[f].radiance.len()],
                    ))
                },
                |_| {},
            )
            .unwrap();
        (mesh, traces, Lighting::new(environment), truth)
    }

    /// Each point alone: `rho_c = sum o E / sum E^2` over its frames (the undamped §4.2 fit
    /// of a diffuse-only point).
    fn per_point_fits(traces: &TraceSet, lighting: &Lighting, frames: &[Vec<usize>]) -> Vec<Vec3> {
        (0..traces.n_points())
            .map(|p| {
                let (mut oe, mut ee) = (Vec3::ZERO, Vec3::ZERO);
                for &f in &frames[p] {
                    let e = lighting.irradiance(traces.normal_world(p, f)) / std::f32::consts::PI;
                    oe += traces.radiance[traces.index(p, f)] * e;
                    ee += e * e;
                }
                if ee.min_element() > 0.0 {
                    oe / ee
                } else {
                    Vec3::ZERO
                }
            })
            .collect()
    }

    /// Relative RMS error of `rho` against `truth` per channel over the points with frames.
    fn albedo_error(rho: &[Vec3], truth: &[Vec3], frames: &[Vec<usize>]) -> f32 {
        let (mut e2, mut n) = (0.0f32, 0);
        for ((r, t), f) in rho.iter().zip(truth).zip(frames) {
            if !f.is_empty() {
                e2 += ((*r - *t) / *t).length_squared() / 3.0;
                n += 1;
            }
        }
        (e2 / n as f32).sqrt()
    }

    #[test]
    fn the_footprint_model_reproduces_the_rendered_traces_and_recovers_the_albedos() {
        let (mesh, traces, lighting, truth) = diffuse_capture(24);
        let frames: Vec<Vec<usize>> = (0..traces.n_points())
            .map(|p| fitted_frames(&traces, p, 0, 0.5))
            .collect();
        let solve: Vec<bool> = frames.iter().map(|f| !f.is_empty()).collect();
        assert!(
            solve.iter().filter(|s| **s).count() > 200,
            "most points are seen"
        );
        let run = |traces: &TraceSet, solve: &[bool], rho: &mut [Vec3]| {
            solve_diffuse_albedos(traces, &mesh, &lighting, &frames, solve, rho, 3, |_| {})
        };
        // At the truth the model explains every observation to rounding (the renderer
        // interpolates and averages the very radiances the rows weigh), ...
        let mut at_truth = truth.clone();
        let exact = run(&traces, &solve, &mut at_truth);
        assert!(exact.rows > 1000, "{} rows", exact.rows);
        assert!(
            exact.relative_rms_before < 1e-4,
            "residual at the truth {}",
            exact.relative_rms_before
        );
        // ... where each point's own radiance alone does not: its trace blends the cells
        // next to it.
        let own = per_point_fits(&traces, &lighting, &frames);
        let own_error = albedo_error(&own, &truth, &frames);
        assert!(own_error > 0.02, "per-point fits are {own_error} off");
        // Started from the per-point fits, the joint solve recovers the truth.
        let mut rho = own.clone();
        let stats = run(&traces, &solve, &mut rho);
        let joint_error = albedo_error(&rho, &truth, &frames);
        assert!(
            joint_error < 0.005 && joint_error < 0.2 * own_error,
            "joint solve {joint_error} against per-point {own_error}"
        );
        assert!(
            stats.relative_rms_after < 0.2 * stats.relative_rms_before,
            "{stats:?}"
        );
        assert!(stats.kept);
        // Where most of the residual is something the footprints cannot explain (here 20%
        // noise on every sample, against the 3% the blends leave), the solve gains little
        // and the per-point fits stay.
        let mut noisy = traces.clone();
        let mut rng = crate::synth::Rng::new(9);
        for v in noisy.radiance.iter_mut() {
            *v *= 1.0 + 0.2 * (2.0 * rng.uniform() - 1.0);
        }
        let mut rho = own.clone();
        let stats = run(&noisy, &solve, &mut rho);
        assert!(!stats.kept, "{stats:?}");
        assert_eq!(rho, own);
        // Points outside `solve` are held at their start.
        let mut held = own.clone();
        let only: Vec<bool> = (0..held.len()).map(|p| solve[p] && p % 2 == 0).collect();
        run(&traces, &only, &mut held);
        for p in (1..held.len()).step_by(2) {
            assert_eq!(held[p], own[p], "point {p} moved");
        }
    }

    #[test]
    fn sample_weights_sum_to_one_inside_the_object_and_merge_by_point() {
        let (mesh, traces, _, _) = diffuse_capture(4);
        let pose = traces.poses[1];
        let gbuf = rasterize(&mesh, pose, &traces.camera, 3);
        let facing = facing_points(&traces.points, &traces.camera, pose);
        let interp = PointInterpolator::new(&mesh, &traces.points);
        let (mut scratch, mut wts) = (Vec::new(), Vec::new());
        // The image centre lies well inside the sphere's disc.
        sample_weights(
            &gbuf,
            &interp,
            &facing,
            glam::Vec2::new(32.3, 31.8),
            &mut scratch,
            &mut wts,
        );
        let sum: f32 = wts.iter().map(|(_, w)| w).sum();
        assert!((sum - 1.0).abs() < 1e-5, "weights sum to {sum}");
        assert!(
            wts.windows(2).all(|w| w[0].0 < w[1].0),
            "merged and sorted: {wts:?}"
        );
        assert!(wts.iter().all(|(q, w)| *w > 0.0 && facing[*q as usize]));
        // Outside the disc nothing is seen.
        sample_weights(
            &gbuf,
            &interp,
            &facing,
            glam::Vec2::new(1.5, 1.5),
            &mut scratch,
            &mut wts,
        );
        assert!(wts.is_empty());
    }
}
