//! GpuBruteForce against afm-core's CPU reference (`BruteForce`) on lavapipe or a real
//! GPU; every test skips with a message when the machine has no adapter.

mod common;

use afm_core::brdf::{Microfacet, ShadowTable};
use afm_core::cubemap::CubeMap;
use afm_core::integral::{BruteForce, Lighting, TraceBackend, TraceQuery};
use afm_core::ndf::TabulatedNdf;
use afm_gpu::GpuBruteForce;
use common::{context, rng, test_env, unit};
use glam::Vec3;

/// Six BRDFs: GGX and Beckmann lobes from sharp to rough, one with `G' = 1`, and a
/// Lambertian one.
fn materials(seed: &mut u64) -> Vec<Microfacet> {
    let mut albedo = |s: f32| Vec3::new(rng(seed), rng(seed), rng(seed)) * s;
    vec![
        Microfacet::new(
            albedo(0.5),
            Vec3::new(1.0, 2.0, 4.0),
            TabulatedNdf::ggx(0.08),
        ),
        Microfacet::new(albedo(0.5), albedo(3.0), TabulatedNdf::beckmann(0.15)),
        Microfacet::new(albedo(0.3), albedo(2.0), TabulatedNdf::ggx(0.3)),
        Microfacet::new(albedo(0.3), albedo(1.0), TabulatedNdf::beckmann(0.5)),
        Microfacet::with_shadow(
            albedo(0.2),
            albedo(2.0),
            TabulatedNdf::ggx(0.2),
            ShadowTable::none(),
        ),
        Microfacet::lambertian(albedo(1.0)),
    ]
}

/// `count` queries with random normals and views: mostly above the horizon, some at
/// grazing angles, and some below it (radiance 0 on both sides).
fn queries(seed: &mut u64, count: usize, materials: usize) -> Vec<TraceQuery> {
    (0..count)
        .map(|i| {
            let n = unit(seed);
            let mut v = unit(seed);
            match i % 10 {
                // Leave as drawn: about half of these are below the horizon.
                0 => {}
                // Grazing: n . v about 0.02 - 0.1.
                1 => v = (v - n * v.dot(n) + n * (0.02 + 0.08 * rng(seed))).normalize(),
                _ => {
                    if v.dot(n) < 0.1 {
                        v = (v + n * 1.5).normalize();
                    }
                }
            }
            TraceQuery {
                normal_world: n,
                view_world: v,
                material: (i % materials) as u32,
            }
        })
        .collect()
}

#[test]
fn gpu_brute_matches_cpu_reference() {
    let Some(ctx) = context() else { return };
    let gpu = GpuBruteForce::new(ctx).unwrap();
    let env = Lighting::new(test_env(32));
    let mut seed = 0x5eed_u64;
    let mats = materials(&mut seed);
    let qs = queries(&mut seed, 600, mats.len());
    let cpu = BruteForce.radiance(&env, &mats, &qs).unwrap();
    let out = gpu.radiance(&env, &mats, &qs).unwrap();
    assert_eq!(out.len(), qs.len());
    // Stated tolerance: 1e-3 of the query's brightest channel plus 1e-5 absolute. Both
    // sides sum the same terms in the same order in f32; the difference is per-term
    // rounding (acos, division and fused multiply-adds on the GPU).
    let mut worst = 0.0f32;
    for (i, (c, g)) in cpu.iter().zip(&out).enumerate() {
        let err = (*c - *g).abs().max_element();
        let tol = 1e-3 * c.max_element() + 1e-5;
        assert!(
            err <= tol,
            "query {i} ({:?}, material {}): cpu {c} vs gpu {g}",
            qs[i],
            qs[i].material
        );
        worst = worst.max(err / (c.max_element() + 1e-5));
        if qs[i].normal_world.dot(qs[i].view_world) <= 0.0 {
            assert_eq!(*g, Vec3::ZERO, "query {i} is below the horizon");
        }
    }
    eprintln!(
        "worst relative difference {worst:e} over {} queries",
        qs.len()
    );
    // The comparison must have covered lit, glossy configurations, not only zeros.
    assert!(cpu.iter().filter(|l| l.max_element() > 0.1).count() > qs.len() / 2);
}

#[test]
fn gpu_brute_integrates_a_sharp_lobe_on_children_like_the_cpu() {
    // GGX 0.02-0.05 lobes on a 16-texel map (texels about 0.1 rad, wider than their
    // cores): both sides split the texels near the mirror direction into children and
    // interpolate the map bilinearly across face seams. The window's hard edges make a
    // wrong child direction, solid angle or seam tap visible.
    let Some(ctx) = context() else { return };
    let gpu = GpuBruteForce::new(ctx).unwrap();
    let env = Lighting::new(test_env(16));
    let mats: Vec<Microfacet> = [0.02f32, 0.03, 0.05]
        .iter()
        .map(|&a| {
            Microfacet::new(
                Vec3::splat(0.1),
                Vec3::new(1.0, 2.0, 3.0),
                TabulatedNdf::ggx(a),
            )
        })
        .collect();
    let texel = std::f32::consts::FRAC_PI_2 / 16.0;
    for m in &mats {
        assert!(afm_core::integral::core_split(texel, m.half_energy_rad) > 1);
    }
    let mut seed = 0x5a11_u64;
    let qs = queries(&mut seed, 600, mats.len());
    let cpu = BruteForce.radiance(&env, &mats, &qs).unwrap();
    let out = gpu.radiance(&env, &mats, &qs).unwrap();
    // The tolerance of `gpu_brute_matches_cpu_reference`.
    for (i, (c, g)) in cpu.iter().zip(&out).enumerate() {
        let err = (*c - *g).abs().max_element();
        assert!(
            err <= 1e-3 * c.max_element() + 1e-5,
            "query {i} ({:?}): cpu {c} vs gpu {g}",
            qs[i]
        );
    }
    assert!(cpu.iter().filter(|l| l.max_element() > 0.1).count() > qs.len() / 2);
}

#[test]
fn lambertian_under_constant_environment_has_radiance_rho_d_times_e() {
    // Irradiance from a constant environment E is pi E, so L = rho_d E exactly (up to the
    // texel quadrature of the horizon, 2e-3 as in afm-core's test).
    let Some(ctx) = context() else { return };
    let gpu = GpuBruteForce::new(ctx).unwrap();
    let e = Vec3::new(0.7, 1.3, 2.1);
    let env = Lighting::new(CubeMap::constant(32, e));
    let rho = Vec3::new(0.2, 0.5, 0.8);
    let mats = [Microfacet::lambertian(rho)];
    let mut seed = 3u64;
    let qs: Vec<TraceQuery> = (0..200)
        .map(|_| {
            let n = unit(&mut seed);
            let mut v = unit(&mut seed);
            if v.dot(n) < 0.05 {
                v = (v + n * 2.0).normalize();
            }
            TraceQuery {
                normal_world: n,
                view_world: v,
                material: 0,
            }
        })
        .collect();
    for l in gpu.radiance(&env, &mats, &qs).unwrap() {
        assert!(
            (l - rho * e).abs().max_element() < 2e-3 * (rho * e).max_element(),
            "{l} vs {}",
            rho * e
        );
    }
}

#[test]
fn chunked_dispatches_match_one_dispatch() {
    let Some(ctx) = context() else { return };
    let whole = GpuBruteForce::new(ctx.clone()).unwrap();
    assert!(
        whole.chunk_size() >= 1000,
        "default chunk {}",
        whole.chunk_size()
    );
    let env = Lighting::new(test_env(16));
    let mut seed = 99u64;
    let mats = materials(&mut seed);
    let qs = queries(&mut seed, 1000, mats.len());
    let reference = whole.radiance(&env, &mats, &qs).unwrap();
    // 64 is a whole workgroup; 100 leaves a partial workgroup in every dispatch and a
    // short last chunk (1000 = 10 x 100 exactly, so also try 333).
    for chunk in [64, 100, 333] {
        let chunked = GpuBruteForce::new(ctx.clone())
            .unwrap()
            .with_chunk_size(chunk);
        assert_eq!(chunked.chunk_size(), chunk);
        let out = chunked.radiance(&env, &mats, &qs).unwrap();
        // The same kernel on the same inputs: bit-identical, whatever the chunking.
        assert_eq!(out, reference, "chunk size {chunk}");
    }
}

#[test]
fn bad_material_index_is_an_error_and_no_queries_is_empty() {
    let Some(ctx) = context() else { return };
    let gpu = GpuBruteForce::new(ctx).unwrap();
    let env = Lighting::new(CubeMap::constant(4, Vec3::ONE));
    let mats = [Microfacet::lambertian(Vec3::ONE)];
    assert!(gpu.radiance(&env, &mats, &[]).unwrap().is_empty());
    let q = TraceQuery {
        normal_world: Vec3::Y,
        view_world: Vec3::Y,
        material: 1,
    };
    let err = gpu.radiance(&env, &mats, &[q]).unwrap_err().to_string();
    assert!(err.contains("material 1"), "{err}");
    assert!(gpu.name().starts_with("gpu:"), "{}", gpu.name());
}
