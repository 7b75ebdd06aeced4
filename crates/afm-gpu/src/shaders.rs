//! The WGSL sources, embedded at compile time from the workspace's `shaders/` directory.
//!
//! Kernels share code by plain string concatenation (no preprocessor): the shared file
//! declares only types, constants and functions, and each kernel is compiled as
//! `BRDF_WGSL + kernel`.

/// `shaders/brdf.wgsl`: the shared reflectance model (Fresnel, NDF, shadowing, specular
/// geometry, `Microfacet::eval_cos`).
pub const BRDF_WGSL: &str = include_str!("../../../shaders/brdf.wgsl");

/// `shaders/brdf.wgsl` followed by `shaders/trace_brute.wgsl`: the complete brute-force
/// trace kernel (entry point `main`).
pub const TRACE_BRUTE_WGSL: &str = concat!(
    include_str!("../../../shaders/brdf.wgsl"),
    "\n",
    include_str!("../../../shaders/trace_brute.wgsl")
);
