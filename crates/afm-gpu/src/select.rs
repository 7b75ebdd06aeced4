//! Choosing a trace backend at run time (`--backend auto|cpu|gpu`).

use crate::context::GpuContext;
use crate::error::GpuError;
use crate::trace::GpuBruteForce;
use afm_core::brdf::Microfacet;
use afm_core::cubemap::CubeMap;
use afm_core::integral::{Lighting, Prefiltered, TraceBackend, TraceQuery};
use afm_core::ndf::TabulatedNdf;
use glam::Vec3;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Which trace backend to use.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum BackendChoice {
    /// The GPU if there is a hardware adapter and it beats the CPU on a small benchmark.
    #[default]
    Auto,
    /// [`afm_core::integral::Prefiltered`].
    Cpu,
    /// [`GpuBruteForce`]; an error if there is no adapter.
    Gpu,
}

impl std::str::FromStr for BackendChoice {
    type Err = GpuError;

    /// Parses `"auto"`, `"cpu"` or `"gpu"` (case-insensitive).
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "auto" => Ok(BackendChoice::Auto),
            "cpu" => Ok(BackendChoice::Cpu),
            "gpu" => Ok(BackendChoice::Gpu),
            other => Err(GpuError::Invalid(format!(
                "unknown backend {other:?}: expected \"auto\", \"cpu\" or \"gpu\""
            ))),
        }
    }
}

/// Queries of the `auto` benchmark: enough for a GPU to fill its cores, few enough that
/// the CPU fast path takes about a tenth of a second on a laptop.
pub const AUTO_BENCH_QUERIES: usize = 2048;
/// Cube-map edge of the `auto` benchmark (6 x 32 x 32 texels).
pub const AUTO_BENCH_MAP_N: usize = 32;

/// Picks a backend. Returns it with a one-line reason for logs and `result.json`.
///
/// * `Cpu`: always [`Prefiltered`].
/// * `Gpu`: [`GpuBruteForce`] on the best adapter, or [`GpuError::NoAdapter`].
/// * `Auto`: the CPU when there is no adapter or only a software one (lavapipe and
///   llvmpipe run on the same cores as the CPU backend, which does far less work per
///   query); otherwise whichever of the two is faster on a fixed workload of
///   [`AUTO_BENCH_QUERIES`] queries on a [`AUTO_BENCH_MAP_N`]-texel map.
pub fn select_backend(choice: BackendChoice) -> Result<(Box<dyn TraceBackend>, String), GpuError> {
    match choice {
        BackendChoice::Cpu => Ok((Box::new(Prefiltered), "cpu: requested".into())),
        BackendChoice::Gpu => {
            let ctx = GpuContext::new()?.ok_or(GpuError::NoAdapter)?;
            let why = format!("gpu: requested, running on {}", ctx.describe());
            Ok((Box::new(GpuBruteForce::new(Arc::new(ctx))?), why))
        }
        BackendChoice::Auto => {
            let ctx = match GpuContext::new() {
                Ok(Some(ctx)) => ctx,
                Ok(None) => return Ok((Box::new(Prefiltered), "cpu: no GPU adapter".into())),
                // Auto must never fail where the CPU would work.
                Err(e) => {
                    return Ok((
                        Box::new(Prefiltered),
                        format!("cpu: the GPU adapter failed to open ({e})"),
                    ))
                }
            };
            if ctx.is_software() {
                let why = format!(
                    "cpu: the only adapter, {}, is a software one",
                    ctx.describe()
                );
                return Ok((Box::new(Prefiltered), why));
            }
            let describe = ctx.describe();
            let gpu = match GpuBruteForce::new(Arc::new(ctx)) {
                Ok(gpu) => gpu,
                Err(e) => {
                    let why = format!("cpu: the kernel failed on {describe} ({e})");
                    return Ok((Box::new(Prefiltered), why));
                }
            };
            let (env, materials, queries) = auto_bench_workload();
            let t_cpu = time_backend(&Prefiltered, &env, &materials, &queries);
            let t_gpu = time_backend(&gpu, &env, &materials, &queries);
            match (t_cpu, t_gpu) {
                (Some(c), Some(g)) if g < c => {
                    let why = format!(
                        "gpu: {describe} took {:.1} ms vs {:.1} ms on the CPU for {} queries",
                        g.as_secs_f64() * 1e3,
                        c.as_secs_f64() * 1e3,
                        queries.len()
                    );
                    Ok((Box::new(gpu), why))
                }
                (Some(c), Some(g)) => {
                    let why = format!(
                        "cpu: {:.1} ms vs {:.1} ms on {describe} for {} queries",
                        c.as_secs_f64() * 1e3,
                        g.as_secs_f64() * 1e3,
                        queries.len()
                    );
                    Ok((Box::new(Prefiltered), why))
                }
                _ => Ok((
                    Box::new(Prefiltered),
                    format!("cpu: the benchmark failed on {describe}"),
                )),
            }
        }
    }
}

/// Best of two timed runs after one warm-up (which absorbs pipeline compilation and
/// thread-pool start-up); `None` if the backend fails.
fn time_backend(
    backend: &dyn TraceBackend,
    env: &Lighting,
    materials: &[Microfacet],
    queries: &[TraceQuery],
) -> Option<Duration> {
    backend.radiance(env, materials, &queries[..64]).ok()?;
    let mut best = Duration::MAX;
    for _ in 0..2 {
        let t = Instant::now();
        backend.radiance(env, materials, queries).ok()?;
        best = best.min(t.elapsed());
    }
    Some(best)
}

/// The fixed `auto` workload: a sky with a bright window, two glossy materials, and
/// normals and views on a deterministic spiral.
pub fn auto_bench_workload() -> (Lighting, Vec<Microfacet>, Vec<TraceQuery>) {
    let env = Lighting::new(CubeMap::from_fn(AUTO_BENCH_MAP_N, |d| {
        let window = if d.x > 0.6 && d.y.abs() < 0.3 {
            8.0
        } else {
            0.0
        };
        Vec3::new(0.3, 0.4, 0.6) * (0.5 + 0.5 * d.y.max(0.0)) + Vec3::splat(window)
    }));
    let materials = vec![
        Microfacet::new(Vec3::splat(0.3), Vec3::splat(0.5), TabulatedNdf::ggx(0.2)),
        Microfacet::new(
            Vec3::splat(0.1),
            Vec3::splat(0.8),
            TabulatedNdf::beckmann(0.1),
        ),
    ];
    let golden = std::f32::consts::PI * (3.0 - 5f32.sqrt());
    let queries = (0..AUTO_BENCH_QUERIES)
        .map(|i| {
            let z = 1.0 - 2.0 * (i as f32 + 0.5) / AUTO_BENCH_QUERIES as f32;
            let r = (1.0 - z * z).sqrt();
            let phi = golden * i as f32;
            let n = Vec3::new(r * phi.cos(), z, r * phi.sin());
            // n . view >= 1.5 - 0.62 > 0: every query is above its horizon.
            let view = (n * 1.5 + Vec3::new(0.3, 0.5, 0.2)).normalize();
            TraceQuery {
                normal_world: n,
                view_world: view,
                material: (i % 2) as u32,
            }
        })
        .collect();
    (env, materials, queries)
}
