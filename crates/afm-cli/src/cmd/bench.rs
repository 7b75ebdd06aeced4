//! `afm bench`: throughput of the trace integral (eq. 6) per backend on a fixed synthetic
//! workload: random normals and views under the procedural studio environment, GGX lobes
//! of a few roughnesses, at two cube-map sizes.

use std::time::Instant;

use afm_core::brdf::Microfacet;
use afm_core::envmap::Procedural;
use afm_core::integral::{BruteForce, Lighting, Prefiltered, TraceBackend, TraceQuery};
use afm_core::ndf::TabulatedNdf;
use afm_core::synth::Rng;
use glam::Vec3;

/// Arguments of `afm bench`.
#[derive(clap::Args, Debug)]
pub struct BenchArgs {
    /// A small workload (seconds in a debug build), for tests and smoke checks.
    #[arg(long)]
    pub quick: bool,
}

/// One measured row.
struct Row {
    backend: String,
    n: usize,
    roughness: f32,
    queries: usize,
    seconds: f64,
}

fn random_unit(rng: &mut Rng) -> Vec3 {
    loop {
        let v = Vec3::new(rng.uniform(), rng.uniform(), rng.uniform()) * 2.0 - 1.0;
        let l = v.length();
        if l > 0.1 && l <= 1.0 {
            return v / l;
        }
    }
}

fn queries(count: usize, seed: u64) -> Vec<TraceQuery> {
    let mut rng = Rng::new(seed);
    (0..count)
        .map(|_| {
            let n = random_unit(&mut rng);
            let mut v = random_unit(&mut rng);
            if v.dot(n) < 0.05 {
                v = (v + 1.5 * n).normalize();
            }
            TraceQuery {
                normal_world: n,
                view_world: v,
                material: 0,
            }
        })
        .collect()
}

fn measure(
    backend: &dyn TraceBackend,
    env: &Lighting,
    materials: &[Microfacet],
    q: &[TraceQuery],
) -> anyhow::Result<f64> {
    // One small warm-up call so that thread-pool start-up is not timed.
    backend.radiance(env, materials, &q[..q.len().min(16)])?;
    let t0 = Instant::now();
    let out = backend.radiance(env, materials, q)?;
    let s = t0.elapsed().as_secs_f64();
    std::hint::black_box(out);
    Ok(s)
}

/// Runs `afm bench`.
pub fn run(a: BenchArgs) -> anyhow::Result<()> {
    let (sizes, roughnesses, n_brute, n_fast): (&[usize], &[f32], usize, usize) = if a.quick {
        (&[16, 32], &[0.1, 0.4], 64, 512)
    } else {
        (&[64, 128], &[0.05, 0.15, 0.4], 2_000, 100_000)
    };
    let cores = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    println!(
        "trace integral throughput: {cores} cores available, {} rayon threads{}",
        rayon::current_num_threads(),
        if a.quick { " (quick workload)" } else { "" }
    );
    let backends: [(&dyn TraceBackend, usize); 2] =
        [(&BruteForce, n_brute), (&Prefiltered, n_fast)];
    let t_all = Instant::now();
    let mut rows = Vec::new();
    for &n in sizes {
        let env = Lighting::new(Procedural::Studio.to_cubemap(n));
        for &r in roughnesses {
            let mats = [Microfacet::new(
                Vec3::splat(0.3),
                Vec3::splat(2.0),
                TabulatedNdf::ggx(r),
            )];
            for (backend, count) in backends {
                let q = queries(count, 17 + n as u64);
                let seconds = measure(backend, &env, &mats, &q)?;
                rows.push(Row {
                    backend: backend.name(),
                    n,
                    roughness: r,
                    queries: count,
                    seconds,
                });
            }
        }
    }
    println!(
        "{:<10} {:>5} {:>9} {:>9} {:>10} {:>16} {:>20}",
        "backend", "N", "GGX alpha", "queries", "seconds", "point-frames/s", "texel-evals/s (*)"
    );
    for r in &rows {
        let pf = r.queries as f64 / r.seconds.max(1e-12);
        let texels = 6 * r.n * r.n;
        println!(
            "{:<10} {:>5} {:>9.3} {:>9} {:>10.4} {:>16.0} {:>20.3e}",
            r.backend,
            r.n,
            r.roughness,
            r.queries,
            r.seconds,
            pf,
            pf * texels as f64
        );
    }
    println!(
        "(*) brute-force equivalent: point-frames/s x the 6 N^2 texels the reference integral visits per point-frame"
    );
    println!("seconds: total {:.2} s", t_all.elapsed().as_secs_f64());
    Ok(())
}
