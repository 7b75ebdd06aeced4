//! Oracle diagnostics: each stage of the reconstruction run alone, with every other unknown
//! set to the ground truth of a synthetic capture. A stage that cannot recover its own
//! unknowns from the truth cannot do so inside the alternation either, so this separates a
//! stage's own error from the error it inherits (`afm validate oracle`).

use super::{Checkpoint, IterationStats, PointState, Progress, Solver, CHECKPOINT_FORMAT};
use crate::cubemap::{CubeGeometry, CubeMap};
use crate::eval::{albedo_error, aligned_error, ndf_error, Albedo};
use crate::result::MaterialMaps;

/// One line of the oracle table.
#[derive(Clone, Debug, serde::Serialize)]
pub struct OracleRow {
    /// What was solved, and what was given.
    pub experiment: String,
    pub metric: String,
    pub value: f64,
}

/// A checkpoint holding the truth: materials per point from `truth` (indexed through the
/// traces' point map) and `lighting`.
pub fn truth_checkpoint(solver: &Solver, truth: &MaterialMaps, lighting: &CubeMap) -> Checkpoint {
    let tr = solver.traces;
    let points: Vec<PointState> = (0..tr.n_points())
        .map(|p| {
            let t = tr.points.map_index[p] as usize;
            let seen = tr.count_valid(p) >= solver.params.min_observations;
            PointState {
                ndf: truth.ndf[t],
                lambda_rad: truth.ndf_lambda_rad[t],
                rho_d: truth.diffuse_albedo[t],
                rho_s: truth.specular_albedo[t],
                seen,
                crossed_edge: seen,
                edge_strength: if seen { 1.0 } else { 0.0 },
            }
        })
        .collect();
    Checkpoint {
        format: CHECKPOINT_FORMAT.into(),
        params: solver.params.clone(),
        input_signature: super::input_signature(tr),
        iteration: 1,
        tau_r_fraction: solver.params.tau_r_fraction,
        lighting_n: lighting.n,
        lighting: lighting.data.iter().map(|v| v.to_array()).collect(),
        points,
        history: vec![IterationStats::default()],
        seconds: Default::default(),
        converged: false,
        edges_n: 0,
        edges: Vec::new(),
    }
}

/// Scale-aligned relative error of a lighting against the truth, compared on a common
/// `n = 32` cube map texel by texel, weighted by solid angle.
pub fn lighting_error(truth: &CubeMap, result: &CubeMap) -> Option<f64> {
    let n = 32;
    let (t, r) = (truth.resampled(n), result.resampled(n));
    let geo = CubeGeometry::new(n);
    let w: Vec<f32> = geo.solid_angle_sr.iter().map(|s| s.sqrt()).collect();
    aligned_error((0..geo.len()).map(|k| (t.data[k] * w[k], r.data[k] * w[k]))).map(|e| e.error)
}

/// [`lighting_error`] split into where the truth is bright (texels above four times its
/// mean luminance: the light sources) and the rest, each scale aligned on its own (so a
/// light dimmed evenly scores little in its own texels), and the result's share of the
/// scene's energy in the truth's bright texels against the truth's own share (below 1:
/// the sources are smeared out, or dimmed).
pub fn lighting_error_parts(truth: &CubeMap, result: &CubeMap) -> [(String, f64); 3] {
    let n = 32;
    let (t, r) = (truth.resampled(n), result.resampled(n));
    let geo = CubeGeometry::new(n);
    let w: Vec<f32> = geo.solid_angle_sr.iter().map(|s| s.sqrt()).collect();
    let lum = |v: glam::Vec3| crate::cubemap::luminance(v);
    let total_sa: f32 = geo.solid_angle_sr.iter().sum();
    let mean = (0..geo.len())
        .map(|k| lum(t.data[k]) * geo.solid_angle_sr[k])
        .sum::<f32>()
        / total_sa;
    let bright: Vec<bool> = (0..geo.len())
        .map(|k| lum(t.data[k]) > 4.0 * mean)
        .collect();
    let bright = &bright;
    let (t, r, w) = (&t, &r, &w);
    let part = |b: bool| {
        aligned_error(
            (0..geo.len())
                .filter(move |&k| bright[k] == b)
                .map(|k| (t.data[k] * w[k], r.data[k] * w[k])),
        )
        .map(|e| e.error)
        .unwrap_or(f64::NAN)
    };
    let share = |m: &CubeMap| -> f64 {
        let (mut b, mut all) = (0.0f64, 0.0f64);
        for k in 0..geo.len() {
            let e = (lum(m.data[k]) * geo.solid_angle_sr[k]) as f64;
            all += e;
            if bright[k] {
                b += e;
            }
        }
        b / all.max(1e-300)
    };
    [
        ("lighting error, bright texels".into(), part(true)),
        ("lighting error, the rest".into(), part(false)),
        (
            "energy share in bright texels, result / truth".into(),
            share(r) / share(t).max(1e-300),
        ),
    ]
}

/// The points of each distinct truth material (at most 8 materials; patchworks have a
/// few), counting only points valid in the truth and, if given, in `result`.
pub fn material_groups(truth: &MaterialMaps, result: Option<&MaterialMaps>) -> Vec<Vec<usize>> {
    type Key = ([f32; 3], [f32; 3], f32);
    let mut keys: Vec<Key> = Vec::new();
    let mut groups: Vec<Vec<usize>> = Vec::new();
    for t in 0..truth.len() {
        if !truth.valid[t] || result.is_some_and(|r| !r.valid[t]) {
            continue;
        }
        let key = (
            truth.diffuse_albedo[t],
            truth.specular_albedo[t],
            truth.ndf[t][0],
        );
        match keys.iter().position(|k| *k == key) {
            Some(i) => groups[i].push(t),
            None if keys.len() < 8 => {
                keys.push(key);
                groups.push(vec![t]);
            }
            None => {}
        }
    }
    groups
}

/// Every texel's truth and result values as CSV (one row per texel: validity, the
/// luminances of both albedos, the NDFs' 50%- and 95%-energy angles in radians and their
/// peaks `D(0)` per steradian, both specular albedos per channel, then the result's NDF
/// support in radians and its 32 samples; lists separated by `;`), to find where a
/// result's errors are. Under a small light
/// a highlight's peak radiance follows `rho_s D(0)`, which the 95% angle does not show.
/// The two maps must have the same layout.
pub fn texel_table_csv(truth: &MaterialMaps, result: &MaterialMaps) -> Result<String, String> {
    if truth.layout != result.layout {
        return Err(format!(
            "the result's points {:?} differ from the truth's {:?}",
            result.layout, truth.layout
        ));
    }
    let lum = |c: [f32; 3]| 0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2];
    let of_ndf = |m: &MaterialMaps, t: usize, f: &dyn Fn(&crate::ndf::TabulatedNdf) -> f32| {
        crate::relight::point_ndf(m, t)
            .map(|n| f(&n))
            .unwrap_or(f32::NAN)
    };
    let angle = |m: &MaterialMaps, t: usize| of_ndf(m, t, &|n| n.energy_angle_rad(0.95));
    let half = |m: &MaterialMaps, t: usize| of_ndf(m, t, &|n| n.energy_angle_rad(0.5));
    let peak = |m: &MaterialMaps, t: usize| of_ndf(m, t, &|n| n.eval(0.0));
    let join = |v: &[f32]| {
        v.iter()
            .map(|x| x.to_string())
            .collect::<Vec<_>>()
            .join(";")
    };
    let mut out = String::from(
        "texel,truth_valid,result_valid,truth_rho_d,result_rho_d,truth_rho_s,result_rho_s,truth_ndf95_rad,result_ndf95_rad,truth_ndf50_rad,result_ndf50_rad,truth_ndf_peak_per_sr,result_ndf_peak_per_sr,truth_rho_s_rgb,result_rho_s_rgb,result_ndf_lambda_rad,result_ndf_samples\n",
    );
    for t in 0..truth.len() {
        out.push_str(&format!(
            "{t},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}\n",
            truth.valid[t] as u8,
            result.valid[t] as u8,
            lum(truth.diffuse_albedo[t]),
            lum(result.diffuse_albedo[t]),
            lum(truth.specular_albedo[t]),
            lum(result.specular_albedo[t]),
            angle(truth, t),
            angle(result, t),
            half(truth, t),
            half(result, t),
            peak(truth, t),
            peak(result, t),
            join(&truth.specular_albedo[t]),
            join(&result.specular_albedo[t]),
            result.ndf_lambda_rad[t],
            join(&result.ndf[t]),
        ));
    }
    Ok(out)
}

/// Errors of result maps against the truth, overall and per distinct truth material.
pub fn push_material_errors(
    rows: &mut Vec<OracleRow>,
    exp: &str,
    truth: &MaterialMaps,
    maps: &MaterialMaps,
) {
    let mut put = |metric: &str, v: Option<f64>| {
        if let Some(v) = v {
            rows.push(OracleRow {
                experiment: exp.into(),
                metric: metric.into(),
                value: v,
            });
        }
    };
    put(
        "diffuse albedo error",
        albedo_error(truth, maps, Albedo::Diffuse)
            .ok()
            .flatten()
            .map(|e| e.error),
    );
    put(
        "specular albedo error",
        albedo_error(truth, maps, Albedo::Specular)
            .ok()
            .flatten()
            .map(|e| e.error),
    );
    put("NDF error", ndf_error(truth, maps).ok().flatten());
    // Per distinct truth material (patchworks have a few): median ratios result / truth.
    let groups = material_groups(truth, Some(maps));
    for (gi, g) in groups.iter().enumerate() {
        let med = |f: &dyn Fn(usize) -> f32| -> f64 {
            let mut v: Vec<f32> = g.iter().map(|&t| f(t)).filter(|x| x.is_finite()).collect();
            v.sort_by(|a, b| a.total_cmp(b));
            v.get(v.len() / 2).copied().unwrap_or(f32::NAN) as f64
        };
        let lum = |c: [f32; 3]| 0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2];
        put(
            &format!("material {gi} ({} pts) rho_d ratio", g.len()),
            Some(med(&|t| {
                lum(maps.diffuse_albedo[t]) / lum(truth.diffuse_albedo[t])
            })),
        );
        if lum(truth.specular_albedo[g[0]]) > 0.0 {
            put(
                &format!("material {gi} rho_s ratio"),
                Some(med(&|t| {
                    lum(maps.specular_albedo[t]) / lum(truth.specular_albedo[t])
                })),
            );
            put(
                &format!("material {gi} NDF 95% angle ratio"),
                Some(med(&|t| {
                    let a = crate::relight::point_ndf(maps, t).map(|n| n.energy_angle_rad(0.95));
                    let b = crate::relight::point_ndf(truth, t).map(|n| n.energy_angle_rad(0.95));
                    match (a, b) {
                        (Some(a), Some(b)) => a / b,
                        _ => f32::NAN,
                    }
                })),
            );
        } else {
            put(
                &format!("material {gi} rho_s (truth 0)"),
                Some(med(&|t| lum(maps.specular_albedo[t]))),
            );
        }
    }
    let valid = maps.valid.iter().filter(|v| **v).count() as f64;
    put("valid points", Some(valid));
}

/// Where the forward model misses the data at `ck` (the truth, for a synthetic capture):
/// each bin's share of the squared residual and its own relative residual
/// `sum |r|^2 / sum |I|^2`, binned by `cos(normal, view)`, by the observation's radiance
/// relative to its point's brightest, and by truth material; and the model's bias
/// `sum (model - data) / sum data` (luminance) per bin. At the truth a perfect model
/// would score zero everywhere; what remains is what the reconstruction cannot fit
/// without moving away from the truth.
pub fn residual_breakdown(
    solver: &Solver,
    ck: &Checkpoint,
    truth: &MaterialMaps,
    label: &str,
) -> Vec<OracleRow> {
    use crate::integral::Lighting;
    use rayon::prelude::*;
    const COS_BINS: usize = 5;
    const PEAK_BINS: usize = 4;
    let tr = solver.traces;
    let env = Lighting::new(Solver::lighting_map(ck));
    let groups = material_groups(truth, None);
    let mut group_of = vec![usize::MAX; truth.len()];
    for (g, members) in groups.iter().enumerate() {
        for &t in members {
            group_of[t] = g;
        }
    }
    // Points of an atlas whose 8 neighbouring texels all hold their own truth material:
    // pixels there mix only points of one material.
    let interior = |t: usize| -> bool {
        let crate::points::PointLayout::Uv { width, height } = truth.layout else {
            return false;
        };
        let (w, h) = (width as i64, height as i64);
        let (i, j) = (t as i64 % w, t as i64 / w);
        (-1..=1).all(|dj| {
            (-1..=1).all(|di| {
                let (x, y) = ((i + di).rem_euclid(w), (j + dj).clamp(0, h - 1));
                group_of[(y * w + x) as usize] == group_of[t]
            })
        })
    };
    let n_bins = COS_BINS + PEAK_BINS + 2 * groups.len();
    // Per bin: squared residual, squared observation, signed luminance residual,
    // luminance observation.
    // Per-point sums collected in point order and added up sequentially, so the table is
    // the same whatever the threads do.
    let per_point: Vec<Vec<[f64; 4]>> = (0..tr.n_points())
        .into_par_iter()
        .filter(|&p| ck.points[p].seen)
        .map(|p| {
            let mut acc = vec![[0.0f64; 4]; n_bins];
            let m = Solver::material(&ck.points[p], ck.iteration > 0);
            let peak = (0..tr.n_frames())
                .filter(|&f| tr.valid[tr.index(p, f)])
                .map(|f| crate::cubemap::luminance(tr.radiance[tr.index(p, f)]))
                .fold(0.0f32, f32::max)
                .max(1e-12);
            let t = tr.points.map_index[p] as usize;
            let (g, inside) = (group_of[t], interior(t));
            for (f, obs, model) in solver.point_predictions(&env, p, &m) {
                let (n, v) = (tr.normal_world(p, f), tr.view_world(p, f));
                let r = model - obs;
                let lum = crate::cubemap::luminance(obs);
                let e = [
                    r.length_squared() as f64,
                    obs.length_squared() as f64,
                    crate::cubemap::luminance(r) as f64,
                    lum as f64,
                ];
                let cos_bin =
                    ((n.dot(v).clamp(0.0, 1.0) * COS_BINS as f32) as usize).min(COS_BINS - 1);
                let peak_bin =
                    ((lum / peak * PEAK_BINS as f32) as usize).min(PEAK_BINS - 1) + COS_BINS;
                let material_bin =
                    (g != usize::MAX).then(|| COS_BINS + PEAK_BINS + 2 * g + usize::from(!inside));
                for b in [Some(cos_bin), Some(peak_bin), material_bin]
                    .into_iter()
                    .flatten()
                {
                    for k in 0..4 {
                        acc[b][k] += e[k];
                    }
                }
            }
            acc
        })
        .collect();
    let mut sums = vec![[0.0f64; 4]; n_bins];
    for acc in &per_point {
        for (x, y) in sums.iter_mut().zip(acc) {
            for k in 0..4 {
                x[k] += y[k];
            }
        }
    }
    let total_r2: f64 = sums[..COS_BINS].iter().map(|b| b[0]).sum();
    let total_i2: f64 = sums[..COS_BINS].iter().map(|b| b[1]).sum();
    let mut rows = Vec::new();
    let mut push = |metric: String, v: f64| {
        rows.push(OracleRow {
            experiment: label.to_string(),
            metric,
            value: v,
        })
    };
    push("relative residual".into(), total_r2 / total_i2.max(1e-300));
    for (b, s) in sums.iter().enumerate() {
        let name = if b < COS_BINS {
            format!(
                "n.v {:.1}-{:.1}",
                b as f64 / COS_BINS as f64,
                (b + 1) as f64 / COS_BINS as f64
            )
        } else if b < COS_BINS + PEAK_BINS {
            let k = b - COS_BINS;
            format!(
                "I/peak {:.2}-{:.2}",
                k as f64 / PEAK_BINS as f64,
                (k + 1) as f64 / PEAK_BINS as f64
            )
        } else {
            let k = b - COS_BINS - PEAK_BINS;
            let at = if k.is_multiple_of(2) {
                "interior"
            } else {
                "border"
            };
            format!("material {} {at}", k / 2)
        };
        if s[1] <= 0.0 {
            continue;
        }
        push(format!("{name}: share"), s[0] / total_r2.max(1e-300));
        push(format!("{name}: rel."), s[0] / s[1]);
        push(format!("{name}: bias"), s[2] / s[3].max(1e-300));
    }
    rows
}

/// The experiments [`run`] knows, in the order it runs them.
pub const EXPERIMENTS: [&str; 7] = [
    "albedo",
    "ndf",
    "refine",
    "lighting",
    "alternate",
    "init",
    "init-true-diffuse",
];

/// Runs the oracle experiments and returns the table.
pub fn run(
    solver: &Solver,
    truth: &MaterialMaps,
    truth_lighting: &CubeMap,
    only: &[&str],
    progress: &dyn Progress,
) -> crate::Result<(Vec<OracleRow>, Option<MaterialMaps>)> {
    let mut given_lighting = None;
    let on = |name: &str| only.is_empty() || only.contains(&name);
    let mut rows = Vec::new();
    let row = |rows: &mut Vec<OracleRow>, e: &str, m: &str, v: f64| {
        rows.push(OracleRow {
            experiment: e.into(),
            metric: m.into(),
            value: v,
        })
    };
    let truth_ck = truth_checkpoint(solver, truth, truth_lighting);

    // 1. The forward model at the truth.
    let e = "truth (forward model)";
    row(&mut rows, e, "objective", solver.objective(&truth_ck));
    rows.extend(residual_breakdown(solver, &truth_ck, truth, e));

    if on("albedo") {
        // 2. Albedos given the true NDFs and lighting.
        progress.message("oracle: albedo | true NDF, true lighting");
        let mut ck = truth_ck.clone();
        for p in &mut ck.points {
            p.rho_d = [0.0; 3];
            p.rho_s = [1.0; 3];
        }
        solver.albedo_stage(&mut ck);
        let e = "albedo | true NDF + lighting";
        push_material_errors(&mut rows, e, truth, &solver.maps_of(&ck));
        row(&mut rows, e, "objective", solver.objective(&ck));
    }
    if on("ndf") {
        // 3. NDFs given the true lighting (and the true footprint), then the albedos.
        progress.message("oracle: NDF | true lighting");
        let mut ck = truth_ck.clone();
        let mut stats = IterationStats::default();
        let (_, enhanced) = solver.ndf_stage(&mut ck, &mut stats);
        let e = "NDF | true lighting + lambda";
        row(&mut rows, e, "edge texels", stats.edge_texels as f64);
        row(
            &mut rows,
            e,
            "points with edges",
            stats.points_with_edges as f64,
        );
        push_material_errors(&mut rows, e, truth, &solver.maps_of(&ck));
        let sharp = solver.refinement_lighting(&ck, &enhanced);
        solver.refine_stage(&mut ck, sharp.as_ref());
        let e = "NDF + refine | true lighting";
        push_material_errors(&mut rows, e, truth, &solver.maps_of(&ck));
        solver.albedo_stage(&mut ck);
        let e = "NDF + refine + albedo | true lighting";
        given_lighting = Some(solver.maps_of(&ck));
        push_material_errors(&mut rows, e, truth, &solver.maps_of(&ck));
        row(&mut rows, e, "objective", solver.objective(&ck));
        if solver.params.analytic_lobes > 0.0 {
            // The final maps' analytic lobes, as a reconstruction ends with them.
            let (changed, _) = solver.analytic_lobes(&mut ck, 0, true, None);
            let e = "NDF + refine + albedo + analytic | true lighting";
            row(&mut rows, e, "points changed", changed as f64);
            given_lighting = Some(solver.maps_of(&ck));
            push_material_errors(&mut rows, e, truth, &solver.maps_of(&ck));
            row(&mut rows, e, "objective", solver.objective(&ck));
        }
        if solver.params.lobe_consensus > 0.0 {
            // The final maps' lobe consensus, as a reconstruction ends with it (the
            // truth's lobes kept: the object-wide selection is not what is tested here).
            let changed = solver.lobe_consensus(&mut ck, 0, true);
            let e = "NDF + refine + albedo + consensus | true lighting";
            row(&mut rows, e, "points changed", changed as f64);
            given_lighting = Some(solver.maps_of(&ck));
            push_material_errors(&mut rows, e, truth, &solver.maps_of(&ck));
            row(&mut rows, e, "objective", solver.objective(&ck));
        }
    }
    if on("refine") {
        // 3b. The intensity-domain refinement alone, started from the true NDFs, under the
        // true lighting: whatever it changes, the data allowed (or preferred) it.
        progress.message("oracle: refinement | true NDF, true lighting");
        let mut ck = truth_ck.clone();
        solver.refine_stage(&mut ck, None);
        let e = "refine from truth | true lighting";
        push_material_errors(&mut rows, e, truth, &solver.maps_of(&ck));
        solver.albedo_stage(&mut ck);
        let e = "refine from truth + albedo | true lighting";
        push_material_errors(&mut rows, e, truth, &solver.maps_of(&ck));
        row(&mut rows, e, "objective", solver.objective(&ck));
    }
    if on("lighting") {
        // 4. The lighting given the true materials, from a constant start.
        progress.message("oracle: lighting | true materials");
        let geo = CubeGeometry::new(truth_lighting.n);
        let mean = truth_lighting.integral(&geo) / (4.0 * std::f32::consts::PI);
        let mut start = CubeMap::new(solver.params.lighting_min_n);
        for v in &mut start.data {
            *v = mean;
        }
        let (env, _levels) = solver.solve_lighting(&truth_ck, &start, Some(truth_lighting), 1)?;
        let e = "lighting | true materials (flat start)";
        row(
            &mut rows,
            e,
            "lighting error",
            lighting_error(truth_lighting, &env).unwrap_or(f64::NAN),
        );
        for (metric, v) in lighting_error_parts(truth_lighting, &env) {
            row(&mut rows, e, &metric, v);
        }
        row(
            &mut rows,
            e,
            "finest level solved",
            _levels.last().map(|l| l.n as f64).unwrap_or(0.0),
        );
        let mut ck = truth_ck.clone();
        ck.put_lighting(&env);
        row(&mut rows, e, "objective", solver.objective(&ck));
        let solved_n = _levels.last().map(|l| l.n).unwrap_or(env.n);
        let coarse = truth_lighting
            .resampled(solved_n)
            .resampled(truth_lighting.n);
        row(
            &mut rows,
            e,
            "truth at that level: lighting error",
            lighting_error(truth_lighting, &coarse).unwrap_or(f64::NAN),
        );
        let mut ck = truth_ck.clone();
        ck.put_lighting(&coarse);
        row(
            &mut rows,
            e,
            "truth at that level: objective",
            solver.objective(&ck),
        );
    }
    if on("alternate") {
        // 5. The whole alternation started from the truth: a stable fixed point keeps it,
        // an unstable one shows which unknown drifts first.
        progress.message("oracle: alternation from the truth");
        let mut ck = truth_ck.clone();
        for it in 1..=solver.params.iterations.max(1) {
            solver.iterate(&mut ck)?;
            let e = format!("alternation from truth, iteration {it}");
            push_state_rows(&mut rows, &e, solver, &ck, truth, truth_lighting);
        }
    }
    if on("init") {
        // 6. The initialisation alone.
        progress.message("oracle: initialisation");
        let ck = solver.initialise()?;
        push_state_rows(
            &mut rows,
            "initialisation",
            solver,
            &ck,
            truth,
            truth_lighting,
        );
    }
    if on("init-true-diffuse") {
        // 7. The initialisation with the truth's diffuse part as its Lambertian start, then
        // the alternation: whether the start's diffuse/specular split is what fails.
        progress.message("oracle: initialisation from the true diffuse part");
        let rho_d: Vec<glam::Vec3> = truth_ck
            .points
            .iter()
            .map(|p| glam::Vec3::from_array(p.rho_d))
            .collect();
        let diffuse = super::init::DiffuseFit::of_lighting(
            &rho_d,
            truth_lighting,
            solver.params.diffuse_init_order,
        )
        .ok_or_else(|| {
            crate::Error::Invalid(
                "init-true-diffuse: the true lighting has no diffuse part (a channel's \
                     mean is not positive)"
                    .into(),
            )
        })?;
        let mut ck = solver.initialise_with(Some(diffuse))?;
        for it in 0..=solver.params.iterations {
            if it > 0 {
                solver.iterate(&mut ck)?;
            }
            let e = format!("true-diffuse start, iteration {it}");
            push_state_rows(&mut rows, &e, solver, &ck, truth, truth_lighting);
        }
    }
    Ok((rows, given_lighting))
}

/// The rows that score a whole state: its materials, its lighting (and the lighting's
/// parts) and its objective.
fn push_state_rows(
    rows: &mut Vec<OracleRow>,
    experiment: &str,
    solver: &Solver,
    ck: &Checkpoint,
    truth: &MaterialMaps,
    truth_lighting: &CubeMap,
) {
    push_material_errors(rows, experiment, truth, &solver.maps_of(ck));
    let mut row = |metric: &str, value: f64| {
        rows.push(OracleRow {
            experiment: experiment.into(),
            metric: metric.into(),
            value,
        })
    };
    let env = Solver::lighting_map(ck);
    row(
        "lighting error",
        lighting_error(truth_lighting, &env).unwrap_or(f64::NAN),
    );
    for (metric, v) in lighting_error_parts(truth_lighting, &env) {
        row(&metric, v);
    }
    row("objective", solver.objective(ck));
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Vec3;

    /// A dim sky with a bright 2x2-texel light on one face of a 32-texel cube map.
    fn sky_with_a_light() -> CubeMap {
        let mut m = CubeMap::new(32);
        for v in &mut m.data {
            *v = Vec3::splat(0.2);
        }
        for (j, i) in [(10, 10), (10, 11), (11, 10), (11, 11)] {
            m.data[j * 32 + i] = Vec3::splat(500.0);
        }
        m
    }

    #[test]
    fn the_texel_table_has_one_field_per_column_and_the_lobes_own_figures() {
        use crate::points::PointLayout;
        let mut truth = MaterialMaps::new(PointLayout::Uv {
            width: 2,
            height: 1,
        });
        let alpha = 0.1f32;
        let ggx = crate::ndf::TabulatedNdf::ggx(alpha);
        for t in 0..2 {
            truth.valid[t] = true;
            truth.diffuse_albedo[t] = [0.5, 0.25, 0.125];
            truth.specular_albedo[t] = [3.0, 2.0, 1.0];
            truth.ndf[t] = ggx.samples;
            truth.ndf_lambda_rad[t] = ggx.lambda_rad;
            truth.roughness[t] = [alpha; 2];
        }
        let mut result = truth.clone();
        result.valid[1] = false;
        result.ndf[0] = crate::ndf::TabulatedNdf::ggx(2.0 * alpha).samples;
        result.ndf_lambda_rad[0] = crate::ndf::TabulatedNdf::ggx(2.0 * alpha).lambda_rad;
        let csv = texel_table_csv(&truth, &result).unwrap();
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(lines.len(), 3);
        let header: Vec<&str> = lines[0].split(',').collect();
        let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
        let row: Vec<&str> = lines[1].split(',').collect();
        assert_eq!(row.len(), header.len());
        let num = |name: &str| row[col(name)].parse::<f32>().unwrap();
        // GGX peaks at 1 / (pi alpha^2); the table is cut at its support and renormalised.
        let peak = 1.0 / (std::f32::consts::PI * alpha * alpha);
        let got = num("truth_ndf_peak_per_sr");
        assert!((got / peak - 1.0).abs() < 0.1, "{got} against {peak}");
        // Twice the roughness: a quarter of the peak, wider energy angles.
        let wide = num("result_ndf_peak_per_sr");
        assert!((wide / got - 0.25).abs() < 0.03, "{wide} against {got}");
        assert!(num("truth_ndf50_rad") < num("truth_ndf95_rad"));
        assert!(num("result_ndf50_rad") > 1.5 * num("truth_ndf50_rad"));
        assert_eq!(row[col("result_rho_s_rgb")], "3;2;1");
        let samples: Vec<f32> = row[col("result_ndf_samples")]
            .split(';')
            .map(|v| v.parse().unwrap())
            .collect();
        assert_eq!(samples, result.ndf[0].to_vec());
        // The texel the result does not hold says so.
        let row1: Vec<&str> = lines[2].split(',').collect();
        assert_eq!((row1[1], row1[2]), ("1", "0"));
        assert!(texel_table_csv(
            &truth,
            &MaterialMaps::new(PointLayout::Vertices { count: 2 })
        )
        .is_err());
    }

    #[test]
    fn lighting_error_parts_are_zero_at_the_truth_and_see_a_smeared_light() {
        let truth = sky_with_a_light();
        let [bright, rest, share] = lighting_error_parts(&truth, &truth).map(|(_, v)| v);
        assert!(bright < 1e-6 && rest < 1e-6, "{bright} {rest}");
        assert!((share - 1.0).abs() < 1e-9, "{share}");
        // Scaled: the errors are scale invariant, the energy share too.
        let mut scaled = truth.clone();
        for v in &mut scaled.data {
            *v *= 3.0;
        }
        let [bright, rest, share] = lighting_error_parts(&truth, &scaled).map(|(_, v)| v);
        assert!(bright < 1e-6 && rest < 1e-6 && (share - 1.0).abs() < 1e-6);
        // The light spread over four times its texels at a quarter of its radiance: the
        // same energy, but most of it outside the light's own texels.
        let smeared = truth.resampled(8).resampled(32);
        let [bright, rest, share] = lighting_error_parts(&truth, &smeared).map(|(_, v)| v);
        // Each part is scale aligned on its own, so the light's texels, dimmed about evenly,
        // score a smaller error than the sky around them, which now holds the light's
        // energy; the share sees the dimming.
        assert!(share < 0.5, "share {share}");
        assert!(rest > 0.9 && bright < rest, "{bright} {rest}");
    }
}
