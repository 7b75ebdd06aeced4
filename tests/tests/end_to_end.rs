//! End to end: synthesise a capture whose truth we know, reconstruct it, check the result.
//! Sizes are tiny so the test runs in a debug build; the accuracy figures of the issue are
//! measured with `afm synth` + `afm reconstruct` + `afm eval` in release builds.

use afm_core::camera::Camera;
use afm_core::cubemap::CubeMap;
use afm_core::envmap::Procedural;
use afm_core::eval::{image_error, novel_poses};
use afm_core::integral::{Lighting, Prefiltered};
use afm_core::mesh::Mesh;
use afm_core::points::SurfacePoints;
use afm_core::recon::{NoProgress, Params, Solver, TraceSet};
use afm_core::relight::Relightable;
use afm_core::synth::{MaterialLayout, MaterialParams, Perturbations, RotationPlan, SynthScene};
use glam::Vec3;

type Capture = (
    Mesh,
    SurfacePoints,
    TraceSet,
    Vec<afm_core::brdf::Microfacet>,
    Camera,
);

fn small_capture() -> Capture {
    capture(
        MaterialLayout::Patchwork {
            materials: MaterialParams::demo_four().to_vec(),
            cells: 2,
        },
        64,
        60,
    )
}

/// A sphere of `materials` under the studio map, turning about two axes, seen by an
/// orthographic camera of `image_px` pixels, 16x16 surface points.
fn capture(materials: MaterialLayout, image_px: u32, frames: usize) -> Capture {
    let mesh = Mesh::uv_sphere(1.0, 24, 48);
    let camera = Camera::look_at_orthographic(
        Vec3::new(0.0, 0.0, 5.0),
        Vec3::ZERO,
        image_px,
        image_px,
        2.3,
    );
    let scene = SynthScene {
        mesh: mesh.clone(),
        materials,
        environment: Procedural::Studio.to_cubemap(32),
        camera,
        plan: RotationPlan::Axes(2),
        frames,
        centre_world: Vec3::ZERO,
        shading_points: (16, 16),
        samples_per_axis: 1,
        noise_rel: 0.0,
        perturb: Perturbations::default(),
        seed: 3,
    };
    let out = scene.render(&Prefiltered, |_| {}).unwrap();
    let points = SurfacePoints::uv_atlas(&mesh, 16, 16).unwrap();
    let truth = scene.point_materials(&points);
    let mut traces = TraceSet::new(points.clone(), camera, out.recorded_poses.clone());
    traces
        .sample_frames(
            &mesh,
            |f| {
                let n = out.frames[f].radiance.len();
                Ok((out.frames[f].radiance.clone(), vec![true; n]))
            },
            |_| {},
        )
        .unwrap();
    (mesh, points, traces, truth, camera)
}

fn params() -> Params {
    Params {
        iterations: 2,
        lighting_points: 400,
        lighting_rows: 4000,
        ..Params::default()
    }
}

/// The initialisation and every iteration of the alternation, as `afm reconstruct` runs
/// them (the object-wide selection is made after the last).
fn alternate(solver: &Solver) -> afm_core::recon::Checkpoint {
    let mut ck = solver.initialise().unwrap();
    while ck.iteration < solver.params.iterations && !ck.converged {
        solver.iterate(&mut ck).unwrap();
    }
    ck
}

#[test]
fn reconstruction_lowers_the_objective_and_resumes_to_the_same_result() {
    let (mesh, points, traces, truth, camera) = small_capture();
    let solver = Solver::new(&traces, params(), &NoProgress);
    let mut ck = solver.initialise().unwrap();
    let init_objective = ck.history[0].objective;
    // Interrupt after one iteration: serialise the checkpoint as the CLI does.
    solver.iterate(&mut ck).unwrap();
    let saved = serde_json::to_string(&ck).unwrap();
    let mut edges = CubeMap::new(8);
    while ck.iteration < solver.params.iterations && !ck.converged {
        edges = solver.iterate(&mut ck).unwrap();
    }
    let uninterrupted = solver.finish(ck, edges);
    let mut resumed: afm_core::recon::Checkpoint = serde_json::from_str(&saved).unwrap();
    let mut edges = CubeMap::new(8);
    while resumed.iteration < solver.params.iterations && !resumed.converged {
        edges = solver.iterate(&mut resumed).unwrap();
    }
    // A run killed after its last iteration (while densifying or writing) resumes with
    // no iteration left to run: its edges come from the checkpoint.
    let finished: afm_core::recon::Checkpoint =
        serde_json::from_str(&serde_json::to_string(&resumed).unwrap()).unwrap();
    let resumed = solver.finish(resumed, edges);
    assert_eq!(
        uninterrupted.checkpoint.points, resumed.checkpoint.points,
        "resume must not change the result"
    );
    assert_eq!(uninterrupted.lighting, resumed.lighting);
    assert_eq!(finished.edges_map(), uninterrupted.checkpoint.edges_map());
    assert_eq!(finished.edges_map().as_ref(), Some(&uninterrupted.edges));
    assert!(uninterrupted
        .edges
        .data
        .iter()
        .any(|e| e.max_element() > 0.0));

    let last = uninterrupted.checkpoint.history.last().unwrap().objective;
    assert!(
        last < init_objective,
        "objective {init_objective} -> {last}"
    );
    let maps = &uninterrupted.maps;
    let valid = maps.valid.iter().filter(|v| **v).count();
    assert!(
        valid as f32 > 0.8 * points.len() as f32,
        "{valid} of {} valid",
        points.len()
    );
    for t in 0..maps.len() {
        for v in maps.diffuse_albedo[t]
            .iter()
            .chain(&maps.specular_albedo[t])
            .chain(&maps.ndf[t])
        {
            assert!(v.is_finite() && *v >= 0.0);
        }
    }
    // The diffuse-only patch must come out more diffuse (relative to its specular part)
    // than the metal-like one: a check that the albedo stage separates the two terms.
    let share = |pred: &dyn Fn(&afm_core::brdf::Microfacet) -> bool| -> f32 {
        let (mut d, mut s) = (0.0, 0.0);
        for p in 0..points.len() {
            let t = points.map_index[p] as usize;
            if maps.valid[t] && pred(&truth[p]) {
                d += Vec3::from_array(maps.diffuse_albedo[t]).element_sum();
                s += Vec3::from_array(maps.specular_albedo[t]).element_sum() * 0.017;
            }
        }
        d / (d + s).max(1e-12)
    };
    let diffuse_share = share(&|m| m.rho_s == Vec3::ZERO);
    let metal_share = share(&|m| m.rho_s.x > 10.0);
    assert!(
        diffuse_share > metal_share,
        "diffuse patch {diffuse_share} vs metal patch {metal_share}"
    );

    let err = relit_error(mesh, &points, &truth, maps, &traces, camera);
    eprintln!("relit error under room: {err:.4}");
    // A regression bound on what this tiny patchwork reaches (16x16 points, 60 frames, two
    // iterations, 4 pixels per point, so neighbouring materials bleed into each other's
    // traces); the homogeneous test below holds the 10%.
    assert!(err < RELIT_ERROR_BOUND, "relit error {err}");
}

/// Relit under an environment the capture did not use (the room), at poses it did not
/// contain: the scale-invariant relative RMSE of `afm eval`, truth against result.
fn relit_error(
    mesh: Mesh,
    points: &SurfacePoints,
    truth: &[afm_core::brdf::Microfacet],
    maps: &afm_core::result::MaterialMaps,
    traces: &TraceSet,
    camera: Camera,
) -> f64 {
    let truth_maps = afm_core::synth::truth_maps(points, truth);
    let truth_model = Relightable::from_maps(mesh.clone(), &truth_maps).unwrap();
    let result_model = Relightable::from_maps(mesh, maps).unwrap();
    let lighting = Lighting::new(Procedural::RoomWindows.to_cubemap(32));
    let poses = novel_poses(3, 5, Vec3::ZERO, &traces.poses, 5f32.to_radians());
    let render = |m: &Relightable| -> Vec<afm_core::render::RenderedImage> {
        poses
            .iter()
            .map(|p| m.render(&lighting, &Prefiltered, &camera, *p, 1).unwrap())
            .collect()
    };
    image_error(&render(&truth_model), &render(&result_model))
        .unwrap()
        .unwrap()
        .error
}

/// The glossy sphere of the end-to-end figure: Beckmann 0.15, 128 px, 72 frames.
fn glossy_capture() -> Capture {
    let material = MaterialParams {
        rho_d: Vec3::new(0.4, 0.3, 0.2),
        rho_s: Vec3::splat(0.8),
        family: afm_core::synth::NdfFamily::Beckmann,
        roughness: 0.15,
    };
    capture(MaterialLayout::Homogeneous(material), 128, 72)
}

/// The small end-to-end figure: a glossy sphere (Beckmann 0.15, specular to
/// diffuse luminance ratio about 2.6) reconstructed with the default parameters must relight
/// within 10% under an environment and at poses the capture did not contain.
#[test]
fn the_lighting_kernel_cap_thins_the_rows_of_the_levels_that_would_pass_it() {
    let (_, _, traces, _, _) = small_capture();
    let solve = |cap: usize| {
        let p = Params {
            lighting_max_kernel_entries: cap,
            ..params()
        };
        let solver = Solver::new(&traces, p, &NoProgress);
        solver.initialise().unwrap().history[0]
            .lighting_levels
            .clone()
    };
    let free = solve(usize::MAX);
    assert!(free.len() >= 2, "the solve must pass several levels");
    let largest = free.iter().map(|l| l.kernel_entries).max().unwrap();
    let cap = largest / 3;
    let capped = solve(cap);
    assert_eq!(capped.len(), free.len(), "the cap thins rows, not levels");
    // The first level is never thinned; every later one is predicted from the one
    // before it and stays near the cap.
    assert_eq!(capped[0].rows, free[0].rows);
    for (c, f) in capped.iter().zip(&free).skip(1) {
        assert!(
            (c.kernel_entries as f64) < 1.5 * cap as f64,
            "level {}: {} entries against the cap {cap}",
            c.n,
            c.kernel_entries
        );
        if f.kernel_entries > cap {
            assert!(c.rows < f.rows, "level {}: {} rows", c.n, c.rows);
        }
        assert!(c.objective_after.is_finite());
    }
}

#[test]
fn a_glossy_sphere_relights_within_ten_percent() {
    let (mesh, points, traces, truth, camera) = glossy_capture();
    let params = Params {
        iterations: 3,
        ..Params::default()
    };
    let solver = Solver::new(&traces, params, &NoProgress);
    let mut ck = solver.initialise().unwrap();
    let mut edges = CubeMap::new(8);
    while ck.iteration < solver.params.iterations && !ck.converged {
        edges = solver.iterate(&mut ck).unwrap();
    }
    let result = solver.finish(ck, edges);
    let err = relit_error(mesh, &points, &truth, &result.maps, &traces, camera);
    eprintln!("glossy sphere: relit error under room {err:.4}");
    assert!(err < 0.10, "relit error {err}");
}

/// Coarse to fine over the points: the same glossy sphere with the alternation run on at
/// most 64 of its 256 points and every point then fitted once under that lighting must
/// relight within the same 10%, and every point must get a material of its own.
#[test]
fn a_glossy_sphere_solved_on_a_quarter_of_its_points_densifies_within_ten_percent() {
    let (mesh, points, traces, truth, camera) = glossy_capture();
    let params = Params {
        iterations: 3,
        solve_points: 64,
        ..Params::default()
    };
    let subset = afm_core::recon::densify::solve_subset(&traces.points, params.solve_points);
    assert!(
        subset.len() <= 64 && subset.len() >= 32,
        "{} solved",
        subset.len()
    );
    let coarse = traces.subset(&subset);
    let solver = Solver::new(&coarse, params.clone(), &NoProgress);
    let mut ck = solver.initialise().unwrap();
    let mut edges = CubeMap::new(8);
    while ck.iteration < solver.params.iterations && !ck.converged {
        edges = solver.iterate(&mut ck).unwrap();
    }
    let full = Solver::new(&traces, params, &NoProgress);
    let result = full.densify(&ck, &subset, edges);
    assert_eq!(result.checkpoint.points.len(), points.len());
    let valid = result.maps.valid.iter().filter(|v| **v).count();
    assert!(valid as f32 > 0.8 * points.len() as f32, "{valid} valid");
    // The points outside the subset got albedos of their own: on this homogeneous sphere
    // their diffuse albedos agree with the solved points' (the median over each set).
    let median = |idx: &mut dyn Iterator<Item = usize>| -> f32 {
        let mut v: Vec<f32> = idx
            .filter(|&p| result.checkpoint.points[p].seen)
            .map(|p| Vec3::from_array(result.checkpoint.points[p].rho_d).element_sum())
            .collect();
        v.sort_by(|a, b| a.total_cmp(b));
        v[v.len() / 2]
    };
    // ... and they were fitted, not copied: few keep their nearest solved point's exactly.
    let near = afm_core::recon::densify::nearest_coarse(&coarse.points, &points);
    let others: Vec<usize> = (0..points.len())
        .filter(|p| subset.binary_search(p).is_err() && result.checkpoint.points[*p].seen)
        .collect();
    let copied = others
        .iter()
        .filter(|&&p| result.checkpoint.points[p].rho_d == ck.points[near[p]].rho_d)
        .count();
    assert!(
        copied * 10 < others.len(),
        "{copied} of {} densified points kept a copied albedo",
        others.len()
    );
    let solved = median(&mut subset.iter().cloned());
    let others = median(&mut (0..points.len()).filter(|p| subset.binary_search(p).is_err()));
    assert!(
        (others / solved - 1.0).abs() < 0.1,
        "diffuse albedo (sum of channels) {solved} solved, {others} densified"
    );
    let err = relit_error(mesh, &points, &truth, &result.maps, &traces, camera);
    eprintln!("glossy sphere, 64 points solved: relit error under room {err:.4}");
    assert!(err < 0.10, "relit error {err}");
}

/// What the small end-to-end capture must stay below. It reaches 15.9% since the traces
/// leave out views with `n . v < 0.2` and the lighting walk is guarded (`min_cos_view`,
/// `walk_guard`); it was 20.8% with the refinement's `E_s` at 64 texels per edge
/// (`refine_max_n`) before them, 18.5% at the former 32.
const RELIT_ERROR_BOUND: f64 = 0.19;

#[test]
fn a_capture_without_motion_is_refused_with_a_reason() {
    let mesh = Mesh::uv_sphere(1.0, 12, 24);
    let camera = Camera::look_at_orthographic(Vec3::new(0.0, 0.0, 5.0), Vec3::ZERO, 16, 16, 2.3);
    let points = SurfacePoints::uv_atlas(&mesh, 8, 8).unwrap();
    let traces = TraceSet::new(points, camera, vec![glam::Mat4::IDENTITY; 20]);
    let err = afm_core::recon::check_solvable(&traces, &Params::default()).unwrap_err();
    assert!(err.to_string().contains("no motion"), "{err}");
    let few = TraceSet::new(
        SurfacePoints::uv_atlas(&mesh, 8, 8).unwrap(),
        camera,
        vec![glam::Mat4::IDENTITY; 3],
    );
    let err = afm_core::recon::check_solvable(&few, &Params::default()).unwrap_err();
    assert!(err.to_string().contains("3 frames"), "{err}");
}

#[test]
fn the_monotone_guard_restores_exactly_the_materials_that_fit_worse() {
    // After the initialisation, spoil the even points' new specular albedos and the odd
    // points' previous ones (ten thousand times too bright, far worse than any start): under
    // the same lighting the guard must restore exactly the even points and keep the odd
    // points' new materials, so that every point ends with its unspoiled material.
    let (_mesh, _points, traces, _truth, _camera) = small_capture();
    let solver = Solver::new(&traces, params(), &NoProgress);
    let mut ck = solver.initialise().unwrap();
    let start = ck.points.clone();
    let mut before = ck.points.clone();
    let (mut spoiled_new, mut spoiled_old) = (0, 0);
    for (p, (new, old)) in ck.points.iter_mut().zip(before.iter_mut()).enumerate() {
        let lobe = new.rho_s.iter().sum::<f32>() > 0.1;
        if !(new.seen && new.crossed_edge && lobe) {
            continue;
        }
        if p % 2 == 0 {
            new.rho_s = new.rho_s.map(|v| v * 1e4);
            spoiled_new += 1;
        } else {
            old.rho_s = old.rho_s.map(|v| v * 1e4);
            spoiled_old += 1;
        }
    }
    assert!(
        spoiled_new > 20 && spoiled_old > 20,
        "{spoiled_new} and {spoiled_old} spoiled"
    );
    let kept = solver.keep_better_points(&mut ck, &before);
    assert_eq!(kept, spoiled_new);
    assert_eq!(ck.points, start);
}

/// A Lambertian sphere under the studio map: once the specular term is dropped, the
/// lighting fitted to the diffuse observations (`diffuse_only_lighting_n`) must give a
/// uniform albedo (the Fig. 13 asks for 2%), where the lighting the
/// initialisation left gives each point a bias that follows the normals it turned
/// through.
#[test]
fn a_diffuse_sphere_gets_a_uniform_albedo_from_its_own_lighting() {
    let (_mesh, _points, traces, _truth, _camera) = capture(
        MaterialLayout::Homogeneous(MaterialParams {
            rho_d: Vec3::new(0.6, 0.4, 0.3),
            rho_s: Vec3::ZERO,
            family: afm_core::synth::NdfFamily::Ggx,
            roughness: 0.3,
        }),
        96,
        60,
    );
    let spread = |lighting_n: usize| -> f32 {
        let p = Params {
            diffuse_only_lighting_n: lighting_n,
            ..params()
        };
        let solver = Solver::new(&traces, p, &NoProgress);
        let ck = alternate(&solver);
        let rho: Vec<Vec3> = ck
            .points
            .iter()
            .filter(|p| p.seen)
            .map(|p| {
                assert_eq!(p.rho_s, [0.0; 3], "the specular term must be dropped");
                Vec3::from_array(p.rho_d)
            })
            .collect();
        // Relative RMS deviation from the mean, the worst channel.
        let mean = rho.iter().copied().sum::<Vec3>() / rho.len() as f32;
        let var = rho
            .iter()
            .map(|r| (*r / mean - Vec3::ONE).powf(2.0))
            .sum::<Vec3>()
            / rho.len() as f32;
        var.max_element().sqrt()
    };
    let fitted = spread(8);
    let left = spread(0);
    eprintln!("diffuse albedo spread: {fitted:.4} with its own lighting, {left:.4} without");
    assert!(fitted < 0.02, "albedo spread {fitted}");
    assert!(
        fitted < 0.5 * left,
        "{fitted} against {left} without the fit"
    );
}

#[test]
fn the_residual_breakdown_finds_a_material_whose_data_is_ten_percent_brighter() {
    // Observations replaced by the forward model's own prediction at the truth, then those
    // of one material made 10% brighter: every bin of the other materials is exact, and
    // that material's bias is (1 - 1.1) / 1.1 = -0.0909.
    let (_mesh, points, mut traces, truth, _camera) = small_capture();
    let maps = afm_core::synth::truth_maps(&points, &truth);
    assert!(
        truth.iter().any(|m| m.rho_s.x > 10.0),
        "the patchwork has a metal"
    );
    let env = Procedural::Studio.to_cubemap(32);
    let lit = Lighting::new(env.clone());
    // The materials as the solver models them (tabulated NDFs, shadowing from them).
    let ck = {
        let solver = Solver::new(&traces, params(), &NoProgress);
        afm_core::recon::oracle::truth_checkpoint(&solver, &maps, &env)
    };
    for p in 0..traces.n_points() {
        let t = traces.points.map_index[p] as usize;
        let scale = if maps.specular_albedo[t][0] > 10.0 {
            1.1
        } else {
            1.0
        };
        let m = Solver::material(&ck.points[p], true);
        for f in 0..traces.n_frames() {
            let i = traces.index(p, f);
            if traces.valid[i] {
                let (n, v) = (traces.normal_world(p, f), traces.view_world(p, f));
                traces.radiance[i] = Prefiltered::eval_one(&lit, &m, n, v) * scale;
            }
        }
    }
    let solver = Solver::new(&traces, params(), &NoProgress);
    let rows = afm_core::recon::oracle::residual_breakdown(&solver, &ck, &maps, "truth");
    let groups = afm_core::recon::oracle::material_groups(&maps, None);
    let metal = groups
        .iter()
        .position(|g| maps.specular_albedo[g[0]][0] > 10.0)
        .unwrap();
    let value = |metric: &str| rows.iter().find(|r| r.metric == metric).map(|r| r.value);
    let mut checked = 0;
    for (g, _) in groups.iter().enumerate() {
        for at in ["interior", "border"] {
            let Some(bias) = value(&format!("material {g} {at}: bias")) else {
                continue;
            };
            let rel = value(&format!("material {g} {at}: rel.")).unwrap();
            if g == metal {
                assert!((bias + 0.1 / 1.1).abs() < 2e-3, "{at}: bias {bias}");
                assert!(
                    (rel - (0.1f64 / 1.1).powi(2)).abs() < 1e-3,
                    "{at}: rel {rel}"
                );
            } else {
                assert!(
                    bias.abs() < 1e-4 && rel < 1e-6,
                    "material {g} {at}: {bias} {rel}"
                );
            }
            checked += 1;
        }
    }
    assert!(checked >= 6, "{rows:?}");
    // The shares of the normal-angle bins add up to the whole.
    let shares: f64 = rows
        .iter()
        .filter(|r| r.metric.starts_with("n.v") && r.metric.ends_with("share"))
        .map(|r| r.value)
        .sum();
    assert!((shares - 1.0).abs() < 1e-9, "{shares}");
}

/// The checkpoint of a capture's truth: its points' true materials and `env`.
fn at_truth(
    solver: &Solver,
    points: &SurfacePoints,
    truth: &[afm_core::brdf::Microfacet],
    env: &CubeMap,
) -> afm_core::recon::Checkpoint {
    let maps = afm_core::synth::truth_maps(points, truth);
    afm_core::recon::oracle::truth_checkpoint(solver, &maps, env)
}

#[test]
fn an_initialisation_given_the_true_diffuse_part_keeps_its_albedos_up_to_one_scale() {
    // The oracle's `init-true-diffuse` start: the truth's diffuse albedos and its
    // lighting's diffuse shading replace the Lambertian fit, and must reach the
    // checkpoint unchanged but for the one scale per channel that carries them onto the
    // solved lighting's units.
    let (_mesh, points, traces, truth, _camera) = small_capture();
    let env = Procedural::Studio.to_cubemap(32);
    let solver = Solver::new(&traces, params(), &NoProgress);
    let truth_ck = at_truth(&solver, &points, &truth, &env);
    let rho: Vec<Vec3> = truth_ck
        .points
        .iter()
        .map(|p| Vec3::from_array(p.rho_d))
        .collect();
    let given = afm_core::recon::init::DiffuseFit::of_lighting(&rho, &env, 2).unwrap();
    let ck = solver.initialise_with(Some(given)).unwrap();
    let mut checked = 0;
    for c in 0..3 {
        let ratios: Vec<f32> = ck
            .points
            .iter()
            .zip(&rho)
            .filter(|(p, r)| p.seen && r[c] > 0.05)
            .map(|(p, r)| p.rho_d[c] / r[c])
            .collect();
        let first = ratios[0];
        assert!(
            first.is_finite() && first > 0.0,
            "channel {c}: scale {first}"
        );
        for r in &ratios {
            assert!(
                ((r - first) / first).abs() < 1e-4,
                "channel {c}: {r} vs {first}"
            );
        }
        checked += ratios.len();
    }
    assert!(checked > 100, "only {checked} albedos checked");
    // The fitted start is another split: its albedos are not the truth's up to a scale.
    let fitted = solver.initialise().unwrap();
    let spread = |ck: &afm_core::recon::Checkpoint| {
        let r: Vec<f32> = ck
            .points
            .iter()
            .zip(&rho)
            .filter(|(p, r)| p.seen && r[0] > 0.05)
            .map(|(p, r)| p.rho_d[0] / r[0])
            .collect();
        let mean = r.iter().sum::<f32>() / r.len() as f32;
        (r.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / r.len() as f32).sqrt() / mean
    };
    assert!(
        spread(&fitted) > 100.0 * spread(&ck).max(1e-7),
        "{}",
        spread(&fitted)
    );
}

#[test]
fn the_object_wide_model_selection_drops_the_lobes_of_a_diffuse_sphere_only() {
    // A Lambertian sphere: the albedo fit finds spurious broad lobes that take part of the
    // diffuse shading; with the object-wide selection (`specular_min_gain_global`, made
    // after the alternation by `specular_min_gain_own_lighting`) the specular term must go
    // at every point. On the patchwork, whose metal's highlights the specular term
    // explains, it must stay.
    let solve = |capture: &Capture, gain: f32| -> Vec<[f32; 3]> {
        let p = Params {
            specular_min_gain_global: gain,
            ..params()
        };
        let solver = Solver::new(&capture.2, p, &NoProgress);
        alternate(&solver)
            .points
            .iter()
            .filter(|p| p.seen)
            .map(|p| p.rho_s)
            .collect()
    };
    let lobed = |rho_s: &[[f32; 3]]| rho_s.iter().filter(|s| s.iter().sum::<f32>() > 0.0).count();
    let diffuse = capture(
        MaterialLayout::Homogeneous(MaterialParams {
            rho_d: Vec3::new(0.6, 0.4, 0.3),
            rho_s: Vec3::ZERO,
            family: afm_core::synth::NdfFamily::Ggx,
            roughness: 0.3,
        }),
        64,
        60,
    );
    let per_point = solve(&diffuse, 0.0);
    assert!(
        lobed(&per_point) > per_point.len() / 2,
        "without the selection {} of {} points have a lobe",
        lobed(&per_point),
        per_point.len()
    );
    let selected = solve(&diffuse, 0.5);
    assert_eq!(
        lobed(&selected),
        0,
        "{} points kept a lobe",
        lobed(&selected)
    );
    let patchwork = solve(&small_capture(), 0.5);
    assert!(
        lobed(&patchwork) > patchwork.len() / 2,
        "{} of {} patchwork points kept a lobe",
        lobed(&patchwork),
        patchwork.len()
    );
}

/// A textured sphere with a real glossy coat (a checker of two diffuse albedos under a GGX
/// 0.15 lobe, as on Spot): the object-wide selection, made against a diffuse model under
/// its own lighting (`specular_min_gain_own_lighting`), must keep the coat, where it drops
/// the lobes of a Lambertian sphere
/// (`the_object_wide_model_selection_drops_the_lobes_of_a_diffuse_sphere_only`).
#[test]
fn a_textured_sphere_keeps_its_real_coat() {
    let (a, b) = (Vec3::new(0.7, 0.5, 0.35), Vec3::new(0.15, 0.2, 0.3));
    let texels: Vec<Vec3> = (0..64)
        .map(|i| if (i % 8 + i / 8) % 2 == 0 { a } else { b })
        .collect();
    let (_mesh, _points, traces, _truth, _camera) = capture(
        MaterialLayout::DiffuseTexture {
            width: 8,
            height: 8,
            texels,
            coat: MaterialParams {
                rho_d: Vec3::ZERO,
                rho_s: Vec3::splat(2.0),
                family: afm_core::synth::NdfFamily::Ggx,
                roughness: 0.15,
            },
        },
        96,
        60,
    );
    let solver = Solver::new(&traces, params(), &NoProgress);
    let ck = alternate(&solver);
    let h = ck.history.last().unwrap();
    let (kept, coated) = (
        h.specular_kept,
        ck.points
            .iter()
            .filter(|p| p.seen && p.rho_s.iter().sum::<f32>() > 0.0)
            .count(),
    );
    eprintln!(
        "kept {kept:?}, gain {:?}, {coated} coated points",
        h.specular_gain_own_lighting
    );
    assert_eq!(kept, Some(true));
    assert!(coated > 100, "{coated} points with a coat");
}

#[test]
fn analytic_lobes_mend_staircases_the_trace_does_not_prefer() {
    // A homogeneous glossy sphere (Beckmann 0.15) at its truth under the true lighting,
    // every lobe spoiled into a staircase (the truth held flat over runs of eight samples,
    // as the monotone NNLS leaves where its trace barely decides). The analytic lobe
    // fitted to each trace has the truth's shape, which fits better: most points must
    // take it, and their median NDF error must be well under the staircase's (the forward
    // model's own error at the truth keeps the fits from being exact).
    let (_mesh, points, traces, truth, _camera) = glossy_capture();
    let p = Params {
        analytic_lobes: 0.1,
        ..params()
    };
    let solver = Solver::new(&traces, p, &NoProgress);
    let truth_ck = at_truth(&solver, &points, &truth, &Procedural::Studio.to_cubemap(32));
    let true_ndf = truth_ck.points[0].ndf();
    let mut stair = true_ndf;
    for k in 0..stair.samples.len() {
        stair.samples[k] = true_ndf.samples[k - k % 8];
    }
    stair.normalize().unwrap();
    let lobed = |p: &afm_core::recon::PointState| p.seen && p.rho_s.iter().any(|v| *v > 0.0);
    let mut ck = truth_ck.clone();
    let mut spoiled = 0;
    for ps in ck.points.iter_mut().filter(|p| lobed(p)) {
        ps.ndf = stair.samples;
        spoiled += 1;
    }
    assert!(spoiled > 100, "{spoiled}");
    let before = ck.points.clone();
    let (changed, _) = solver.analytic_lobes(&mut ck, 0, true, None);
    let error = |ndf: &afm_core::ndf::TabulatedNdf| -> f64 {
        afm_core::eval::ndf_pair_error(&true_ndf, ndf).expect("a true lobe")
    };
    let e_stair = error(&stair);
    let mut errors = Vec::new();
    for (ps, old) in ck.points.iter().zip(&before) {
        if !lobed(old) {
            assert_eq!(ps, old, "a point without a lobe changed");
        } else if ps.ndf != old.ndf {
            errors.push(error(&ps.ndf()));
        }
    }
    errors.sort_by(f64::total_cmp);
    let median = errors
        .get(errors.len() / 2)
        .copied()
        .unwrap_or(f64::INFINITY);
    assert_eq!(changed, errors.len());
    assert!(
        4 * changed >= 3 * spoiled && median < 0.6 * e_stair,
        "{changed} of {spoiled} took an analytic lobe, their median NDF error {median:.3} \
         against the staircase's {e_stair:.3}"
    );
}

#[test]
fn under_a_given_lighting_a_point_that_reflects_more_than_it_receives_takes_a_neighbours_lobe() {
    // A homogeneous glossy sphere at its truth under the true lighting, which is given (so
    // the albedos are absolute). Spoil one point in forty with a lobe eight times sharper
    // and a specular albedo 500 times the truth's (normal-incidence reflectance far above
    // 1): each must take a neighbour's (true) lobe back and, its albedos refitted under the
    // true lighting, the true albedos; no other point may change. Spoiled at one point in
    // seven, the lighting's scale is what is wrong: nothing may change.
    let (_mesh, points, traces, truth, _camera) = glossy_capture();
    let p = Params {
        lighting_given: true,
        ..params()
    };
    let solver = Solver::new(&traces, p, &NoProgress);
    let truth_ck = at_truth(&solver, &points, &truth, &Procedural::Studio.to_cubemap(32));
    let true_ndf = truth_ck.points[0].ndf;
    let spike = afm_core::ndf::TabulatedNdf::beckmann(0.15 / 8.0);
    let lobed = |p: &afm_core::recon::PointState| p.seen && p.rho_s.iter().any(|v| *v > 0.0);
    let spoil = |every: usize| {
        let mut ck = truth_ck.clone();
        let mut spoiled = vec![false; ck.points.len()];
        for (p, ps) in ck.points.iter_mut().enumerate() {
            if lobed(ps) && p % every == 0 {
                ps.ndf = spike.samples;
                ps.lambda_rad = spike.lambda_rad;
                ps.rho_s = (Vec3::from_array(ps.rho_s) * 500.0).to_array();
                spoiled[p] = true;
            }
        }
        (ck, spoiled)
    };
    let (mut many, _) = spoil(7);
    let before = many.clone();
    assert_eq!(solver.conserve_energy(&mut many, 0, true), 0);
    assert_eq!(many, before);
    let (mut ck, spoiled) = spoil(40);
    let n_spoiled = spoiled.iter().filter(|s| **s).count();
    assert!(n_spoiled >= 5, "{n_spoiled}");
    assert_eq!(solver.conserve_energy(&mut ck, 0, true), n_spoiled);
    // What §4.2 gives every point with its true lobe under the true lighting (the forward
    // model's own error at the truth moves it a little off the truth's albedos).
    let mut refit = truth_ck.clone();
    solver.albedo_stage(&mut refit);
    for (p, ps) in ck.points.iter().enumerate() {
        if !spoiled[p] {
            assert_eq!(*ps, truth_ck.points[p], "point {p} changed");
            continue;
        }
        assert_eq!(ps.ndf, true_ndf, "point {p} kept its spike");
        let (rs, ws) = (
            Vec3::from_array(ps.rho_s),
            Vec3::from_array(refit.points[p].rho_s),
        );
        assert!(
            (rs - ws).abs().max_element() < 0.05 * ws.max_element(),
            "point {p}: rho_s {rs} against {ws} refitted with its true lobe"
        );
    }
    // Without the given lighting the albedos have no absolute scale: nothing is done.
    let free = Solver::new(&traces, params(), &NoProgress);
    let mut ck = truth_ck.clone();
    ck.points[0].rho_s = [1e4; 3];
    assert_eq!(free.conserve_energy(&mut ck, 0, true), 0);
}

#[test]
fn the_lobe_consensus_mends_lone_spikes_and_keeps_a_lobe_its_trace_prefers() {
    // A homogeneous glossy sphere at its truth under the true lighting. Spoil one point in
    // five with a lobe four times sharper: each such point's medoid neighbourhood lobe is
    // the true one, which fits its trace better, so it must take it back. Then spoil the
    // other four in five instead: a true point's medoid is now a spoiled lobe, which fits
    // its trace worse, so it must keep its own.
    let (_mesh, points, traces, truth, _camera) = glossy_capture();
    let solver = Solver::new(&traces, params(), &NoProgress);
    let truth_ck = at_truth(&solver, &points, &truth, &Procedural::Studio.to_cubemap(32));
    let true_ndf = truth_ck.points[0].ndf;
    let spike = afm_core::ndf::TabulatedNdf::beckmann(0.15 / 4.0);
    let lobed = |p: &afm_core::recon::PointState| p.seen && p.rho_s.iter().any(|v| *v > 0.0);
    assert!(truth_ck.points.iter().all(|p| p.ndf == true_ndf));
    for lone in [true, false] {
        let mut ck = truth_ck.clone();
        let mut spoiled = vec![false; ck.points.len()];
        for (p, ps) in ck.points.iter_mut().enumerate() {
            if lobed(ps) && ((p % 5 == 0) == lone) {
                ps.ndf = spike.samples;
                ps.lambda_rad = spike.lambda_rad;
                spoiled[p] = true;
            }
        }
        let n_spoiled = spoiled.iter().filter(|s| **s).count();
        assert!(n_spoiled > 30, "{n_spoiled}");
        let before = ck.points.clone();
        let changed = solver.lobe_consensus(&mut ck, 0, true);
        let mut mended = 0;
        for (p, ps) in ck.points.iter().enumerate() {
            if spoiled[p] && ps.ndf == true_ndf {
                mended += 1;
            }
            // A true lobe is never traded: its point either was no candidate or, its
            // medoid fitting worse, got its whole state back as it came.
            if !spoiled[p] {
                assert_eq!(*ps, before[p], "point {p}");
            }
        }
        if lone {
            // Points at the rim can lack two lobed neighbours; nearly all are mended.
            assert!(
                10 * mended >= 9 * n_spoiled,
                "{mended} of {n_spoiled} mended"
            );
            assert_eq!(changed, mended);
        }
    }
}
