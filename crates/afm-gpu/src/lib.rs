//! # afm-gpu
//!
//! A wgpu/WGSL implementation of afm-core's [`TraceBackend`](afm_core::integral::TraceBackend)
//! (the trace integral of eq. 6), plus the logic that picks a backend at run time.
//!
//! * [`GpuContext`]: the one place that opens an adapter and creates a device (Vulkan or
//!   GL, whatever the machine offers, including software rasterisers such as lavapipe).
//! * [`GpuBruteForce`]: every texel of the finest cube map for every query, a port of
//!   [`afm_core::integral::BruteForce`] to a compute shader; the parity tests hold it to
//!   the CPU reference.
//! * [`select_backend`]: `auto` / `cpu` / `gpu`, with `auto` deciding by adapter type and
//!   by timing both candidates on a small fixed workload.
//!
//! The WGSL sources live in the workspace's `shaders/` directory; [`shaders`] holds them
//! as compiled into this crate (the shared `brdf.wgsl` prepended by concatenation).

pub mod context;
pub mod error;
pub mod select;
pub mod shaders;
pub mod trace;

pub use context::GpuContext;
pub use error::GpuError;
pub use select::{select_backend, BackendChoice};
pub use trace::GpuBruteForce;
