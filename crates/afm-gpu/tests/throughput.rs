//! Throughput of GpuBruteForce against afm-core's BruteForce on one fixed workload.
//! Ignored by default (it measures, it does not check); run with
//! `cargo test -p afm-gpu --test throughput -- --ignored --nocapture`.

mod common;

use afm_core::brdf::Microfacet;
use afm_core::integral::{BruteForce, Lighting, Prefiltered, TraceBackend, TraceQuery};
use afm_core::ndf::TabulatedNdf;
use afm_gpu::GpuBruteForce;
use common::{context, test_env, unit};
use glam::Vec3;
use std::time::Instant;

#[test]
#[ignore]
fn throughput_report() {
    let Some(ctx) = context() else { return };
    let n = 32;
    let count = 4096;
    let env = Lighting::new(test_env(n));
    let mats = vec![
        Microfacet::new(Vec3::splat(0.3), Vec3::splat(0.5), TabulatedNdf::ggx(0.2)),
        Microfacet::new(
            Vec3::splat(0.1),
            Vec3::splat(0.8),
            TabulatedNdf::beckmann(0.1),
        ),
    ];
    let mut seed = 7u64;
    let qs: Vec<TraceQuery> = (0..count)
        .map(|i| {
            let n = unit(&mut seed);
            let v = (n * 1.5 + unit(&mut seed)).normalize();
            TraceQuery {
                normal_world: n,
                view_world: v,
                material: (i % 2) as u32,
            }
        })
        .collect();
    let texels = 6 * n * n;
    let gpu = GpuBruteForce::new(ctx).unwrap();
    let backends: [&dyn TraceBackend; 3] = [&gpu, &BruteForce, &Prefiltered];
    println!("workload: {count} queries, 6 x {n} x {n} = {texels} texels");
    for b in backends {
        b.radiance(&env, &mats, &qs[..64]).unwrap(); // warm-up
        let mut best = f64::MAX;
        for _ in 0..3 {
            let t = Instant::now();
            b.radiance(&env, &mats, &qs).unwrap();
            best = best.min(t.elapsed().as_secs_f64());
        }
        println!(
            "{:>40}: {:8.1} ms, {:10.0} queries/s, {:8.2} M texel evaluations/s",
            b.name(),
            best * 1e3,
            count as f64 / best,
            (count * texels) as f64 / best / 1e6
        );
    }
}
