//! Development harness: synthesise, reconstruct, score (run with --ignored --nocapture).
use afm_core::camera::Camera;
use afm_core::envmap::Procedural;
use afm_core::integral::{Lighting, Prefiltered};
use afm_core::mesh::Mesh;
use afm_core::points::SurfacePoints;
use afm_core::recon::{NoProgress, Params, Progress, Solver, TraceSet};
use afm_core::synth::*;
use glam::{Quat, Vec3};

struct Print;
impl Progress for Print {
    fn message(&self, m: &str) {
        eprintln!("{m}");
    }
}

#[test]
#[ignore]
fn dev_patchwork_sphere() {
    let pts: u32 = std::env::var("PTS").ok().and_then(|v| v.parse().ok()).unwrap_or(48);
    let frames: usize = std::env::var("FRAMES").ok().and_then(|v| v.parse().ok()).unwrap_or(180);
    let img: u32 = std::env::var("IMG").ok().and_then(|v| v.parse().ok()).unwrap_or(96);
    let env_name = std::env::var("ENV").unwrap_or("studio".into());
    let mesh = Mesh::uv_sphere(1.0, 48, 96);
    let camera = Camera::look_at_orthographic(Vec3::new(0.0, 0.0, 5.0), Vec3::ZERO, img, img, 2.3);
    let env = Procedural::parse(&env_name).unwrap().to_cubemap(64);
    let scene = SynthScene {
        mesh: mesh.clone(),
        materials: MaterialLayout::Patchwork { materials: MaterialParams::demo_four().to_vec(), cells: 4 },
        environment: env.clone(),
        camera,
        plan: RotationPlan::Axes(2),
        frames,
        centre_world: Vec3::ZERO,
        shading_points: (pts, pts),
        samples_per_axis: 3,
        noise_rel: 0.0,
        perturb: Perturbations::default(),
        seed: 1,
    };
    let t = std::time::Instant::now();
    let out = scene.render(&Prefiltered, |_| {}).unwrap();
    eprintln!("synth {:.1}s", t.elapsed().as_secs_f64());
    let points = SurfacePoints::uv_atlas(&mesh, pts, pts).unwrap();
    let mut traces = TraceSet::new(points.clone(), camera, out.recorded_poses.clone());
    let t = std::time::Instant::now();
    traces
        .sample_frames(&mesh, |f| Ok((out.frames[f].radiance.clone(), vec![true; out.frames[f].radiance.len()])), |_| {})
        .unwrap();
    eprintln!("traces {:.1}s", t.elapsed().as_secs_f64());
    let params = Params::default();
    let solver = Solver::new(&traces, params, &Print);
    let t = std::time::Instant::now();
    let mut ck = solver.initialise().unwrap();
    eprintln!("init {:.1}s", t.elapsed().as_secs_f64());
    let mut edges = afm_core::cubemap::CubeMap::new(8);
    for _ in 0..solver.params.iterations {
        edges = solver.iterate(&mut ck).unwrap();
        if ck.converged { break; }
    }
    let rec = solver.finish(ck, edges);
    eprintln!("total {:.1}s seconds {:?}", t.elapsed().as_secs_f64(), rec.checkpoint.seconds);
    // Score: per-point radiance under another environment at novel poses, truth vs recovered.
    let truth_mats = scene.point_materials(&points);
    let novel = Lighting::new(Procedural::parse("room").unwrap().to_cubemap(64));
    let _ = NoProgress;
    let mut sums = [[0.0f64; 3]; 3]; // tt, tr, rr per channel
    for k in 0..6 {
        let q = Quat::from_axis_angle(Vec3::new(0.3, 0.8, 0.5).normalize(), 0.7 + k as f32);
        for p in 0..points.len() {
            let t_idx = points.map_index[p] as usize;
            if !rec.maps.valid[t_idx] { continue; }
            let n = q * points.normal_object[p];
            let v = Vec3::Z;
            if n.dot(v) <= 0.1 { continue; }
            let lt = Prefiltered::eval_one(&novel, &truth_mats[p], n, v);
            let ndf = afm_core::ndf::TabulatedNdf { lambda_rad: rec.maps.ndf_lambda_rad[t_idx], samples: rec.maps.ndf[t_idx] };
            let m = afm_core::brdf::Microfacet::new(Vec3::from_array(rec.maps.diffuse_albedo[t_idx]), Vec3::from_array(rec.maps.specular_albedo[t_idx]), ndf);
            let lr = Prefiltered::eval_one(&novel, &m, n, v);
            for c in 0..3 {
                sums[c][0] += (lt[c] * lt[c]) as f64;
                sums[c][1] += (lt[c] * lr[c]) as f64;
                sums[c][2] += (lr[c] * lr[c]) as f64;
            }
        }
    }
    let mut num = 0.0; let mut den = 0.0;
    for c in 0..3 {
        let s = sums[c][1] / sums[c][2];
        num += sums[c][0] - 2.0 * s * sums[c][1] + s * s * sums[c][2];
        den += sums[c][0];
    }
    let valid = rec.maps.valid.iter().filter(|v| **v).count();
    eprintln!("relit scale-invariant error {:.4} over {} valid points of {}", (num / den).sqrt(), valid, points.len());
}
