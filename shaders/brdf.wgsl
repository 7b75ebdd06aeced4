// Shared reflectance code for the afm compute shaders: a line-by-line port of afm-core's
// `brdf.rs` and `ndf.rs` (fresnel_dielectric, TabulatedNdf::eval, ShadowTable::eval_cos,
// specular_geometry, Microfacet::eval_cos). The GPU results are held to the CPU reference
// by afm-gpu's parity tests, so any change here must be mirrored there (and vice versa).
//
// This file is prepended to each kernel by string concatenation on the Rust side; it
// declares no bindings and no entry points so that it validates on its own too.

const FRAC_1_PI: f32 = 0.318309886183790671;
const FRAC_PI_2: f32 = 1.57079632679489662;
// The paper's fixed index of refraction (afm_core::brdf::FRESNEL_IOR).
const FRESNEL_IOR: f32 = 1.3;
const NDF_SAMPLES: u32 = 32u;
const SHADOW_SAMPLES: u32 = 64u;

// One BRDF, laid out as afm_gpu's `GpuMaterial` (432 bytes). Storage-buffer arrays of f32
// have a stride of 4, so the tables pack densely; `half_energy_rad` and the explicit
// padding after `lambda_rad` keep `shadow` where the Rust struct puts it (offset 176).
struct Material {
    rho_d: vec4<f32>,
    rho_s: vec4<f32>,
    ndf: array<f32, 32>,
    lambda_rad: f32,
    // afm_core::brdf::Microfacet::half_energy_rad.
    half_energy_rad: f32,
    pad1: f32,
    pad2: f32,
    shadow: array<f32, 64>,
}

// afm_core::brdf::fresnel_dielectric: exact unpolarised dielectric Fresnel reflectance.
fn fresnel_dielectric(cos_i: f32, eta: f32) -> f32 {
    let c = min(abs(cos_i), 1.0);
    let g2 = eta * eta - 1.0 + c * c;
    if g2 < 0.0 {
        return 1.0; // total internal reflection (eta < 1 only)
    }
    let g = sqrt(g2);
    let a = (g - c) / (g + c);
    let b = (c * (g + c) - 1.0) / (c * (g - c) + 1.0);
    return 0.5 * a * a * (1.0 + b * b);
}

// afm_core::ndf::TabulatedNdf::eval: D(theta_h), linear between the 32 samples spread
// uniformly over [0, lambda], zero beyond lambda.
fn ndf_eval(m: ptr<function, Material>, theta_h: f32) -> f32 {
    let lambda_rad = (*m).lambda_rad;
    // Written as a negated range test, like the Rust `!(0..=lambda).contains(&t)`, so that
    // a NaN angle also yields 0.
    if !(theta_h >= 0.0 && theta_h <= lambda_rad) {
        return 0.0;
    }
    let step = lambda_rad / f32(NDF_SAMPLES - 1u);
    let x = theta_h / step;
    let k = min(u32(x), NDF_SAMPLES - 2u);
    let f = x - f32(k);
    return (*m).ndf[k] * (1.0 - f) + (*m).ndf[k + 1u] * f;
}

// afm_core::brdf::ShadowTable::eval_cos: G'(theta) at cos(theta), linear in theta over
// 64 samples on [0, pi/2].
fn shadow_eval_cos(m: ptr<function, Material>, cos_theta: f32) -> f32 {
    let theta = acos(clamp(cos_theta, 0.0, 1.0));
    let x = theta / FRAC_PI_2 * f32(SHADOW_SAMPLES - 1u);
    let k = min(u32(x), SHADOW_SAMPLES - 2u);
    let f = x - f32(k);
    return (*m).shadow[k] * (1.0 - f) + (*m).shadow[k + 1u] * f;
}

// The Option<(theta_h, G F / (4 cos_o))> of afm_core::brdf::specular_geometry.
struct SpecularGeometry {
    valid: bool,
    theta_h: f32,
    gf_over_4co: f32,
}

// afm_core::brdf::specular_geometry: the geometric part of the specular term; invalid
// where the configuration is below either horizon or the half vector is undefined.
// The helpers take the whole material by pointer rather than pointers to its tables:
// naga 30's SPIR-V writer panics ("expression not cached") on a pointer argument formed
// from a member of another pointer argument.
fn specular_geometry(
    m: ptr<function, Material>,
    n: vec3<f32>,
    wi: vec3<f32>,
    wo: vec3<f32>,
    ior: f32,
) -> SpecularGeometry {
    let ci = dot(n, wi);
    let co = dot(n, wo);
    if ci <= 0.0 || co <= 1e-4 {
        return SpecularGeometry(false, 0.0, 0.0);
    }
    let hv = wi + wo;
    let len = length(hv);
    if len < 1e-6 {
        return SpecularGeometry(false, 0.0, 0.0);
    }
    let h = hv / len;
    let ch = clamp(dot(n, h), -1.0, 1.0);
    let theta_h = acos(ch);
    let f = fresnel_dielectric(dot(wi, h), ior);
    let g = shadow_eval_cos(m, ci) * shadow_eval_cos(m, co);
    return SpecularGeometry(true, theta_h, g * f / (4.0 * co));
}

// afm_core::brdf::Microfacet::eval_cos: f_r(wi, wo) (n . wi), the integrand of eq. 6
// without the lighting.
fn microfacet_eval_cos(m: ptr<function, Material>, n: vec3<f32>, wi: vec3<f32>, wo: vec3<f32>) -> vec3<f32> {
    let ci = dot(n, wi);
    if ci <= 0.0 || dot(n, wo) <= 0.0 {
        return vec3<f32>(0.0);
    }
    let sg = specular_geometry(m, n, wi, wo, FRESNEL_IOR);
    var spec = 0.0;
    if sg.valid {
        spec = ndf_eval(m, sg.theta_h) * sg.gf_over_4co;
    }
    return (*m).rho_d.xyz * (FRAC_1_PI * ci) + (*m).rho_s.xyz * spec;
}
