//! Shared helpers of afm-gpu's integration tests.
#![allow(dead_code)] // each test binary uses a different subset

use afm_core::cubemap::CubeMap;
use afm_gpu::GpuContext;
use glam::Vec3;
use std::sync::{Arc, OnceLock};

/// One device per test binary (tests run on parallel threads and share it), or `None`
/// with a message when the machine has no adapter at all. A device that exists but fails
/// to open is a test failure, not a skip.
pub fn context() -> Option<Arc<GpuContext>> {
    static CTX: OnceLock<Option<Arc<GpuContext>>> = OnceLock::new();
    let ctx = CTX.get_or_init(|| match GpuContext::new() {
        Ok(Some(ctx)) => {
            eprintln!("running on {}", ctx.describe());
            Some(Arc::new(ctx))
        }
        Ok(None) => None,
        Err(e) => panic!("a GPU adapter exists but could not be opened: {e}"),
    });
    if ctx.is_none() {
        eprintln!("SKIPPED: no GPU adapter (Vulkan or GL) on this machine");
    }
    ctx.clone()
}

/// Deterministic xorshift in [0, 1), as in afm-core's tests.
pub fn rng(seed: &mut u64) -> f32 {
    *seed ^= *seed << 13;
    *seed ^= *seed >> 7;
    *seed ^= *seed << 17;
    (*seed >> 11) as f32 / (1u64 << 53) as f32
}

/// A uniformly distributed unit vector.
pub fn unit(seed: &mut u64) -> Vec3 {
    loop {
        let v = Vec3::new(rng(seed), rng(seed), rng(seed)) * 2.0 - 1.0;
        let l = v.length();
        if l > 0.1 && l <= 1.0 {
            return v / l;
        }
    }
}

/// afm-core's `test_env`: a smooth sky, a ground, and a sharp-edged bright window.
pub fn test_env(n: usize) -> CubeMap {
    CubeMap::from_fn_supersampled(n, 4, |d| {
        let sky = Vec3::new(0.3, 0.4, 0.6) * (0.5 + 0.5 * d.y.max(0.0));
        let ground = Vec3::new(0.2, 0.15, 0.1) * (d.y < 0.0) as u8 as f32;
        let window = if d.x > 0.6 && d.y.abs() < 0.3 && d.z.abs() < 0.4 {
            Vec3::splat(8.0)
        } else {
            Vec3::ZERO
        };
        sky + ground + window
    })
}
