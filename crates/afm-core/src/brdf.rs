//! The reflectance model of the paper's §3 (eq. 1-4): a dichromatic BRDF
//! `f_r = rho_d / pi + rho_s D G F / (4 cos_i cos_o)` with RGB albedos, one tabulated NDF
//! per point, shadowing/masking derived from the NDF (Ashikhmin et al. 2000) and exact
//! unpolarised dielectric Fresnel with a fixed index of refraction of 1.3.

use crate::ndf::{TabulatedNdf, NDF_SAMPLES};

/// Node of the 2-point Gauss-Legendre rule on [-1, 1] (weights 1).
const GAUSS2: f64 = 0.577_350_269_189_625_8;
use glam::Vec3;
use std::f32::consts::{FRAC_1_PI, FRAC_PI_2, PI};

/// The paper's fixed index of refraction.
pub const FRESNEL_IOR: f32 = 1.3;

/// Energy fraction that defines a lobe's core ([`Microfacet::core_rad`]).
pub const CORE_ENERGY: f32 = 0.9;

/// Number of samples of the tabulated `G'(theta)` over `[0, pi/2]`.
pub const SHADOW_SAMPLES: usize = 64;

/// Exact unpolarised Fresnel reflectance of a dielectric with relative index `eta` for
/// an incidence cosine `cos_i` (against the microfacet normal).
#[inline]
pub fn fresnel_dielectric(cos_i: f32, eta: f32) -> f32 {
    let c = cos_i.abs().min(1.0);
    let g2 = eta * eta - 1.0 + c * c;
    if g2 < 0.0 {
        return 1.0; // total internal reflection (eta < 1 only)
    }
    let g = g2.sqrt();
    let a = (g - c) / (g + c);
    let b = (c * (g + c) - 1.0) / (c * (g - c) + 1.0);
    0.5 * a * a * (1.0 + b * b)
}

/// `G'(theta)` of eq. 4 tabulated at `SHADOW_SAMPLES` angles over `[0, pi/2]`:
/// `G'(w) = (w . n) / integral max(0, h . w) D(h) dw_h`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ShadowTable {
    pub samples: [f32; SHADOW_SAMPLES],
}

/// `integral_0^{2 pi} max(0, a + b cos phi) d phi` for `b >= 0`.
#[inline]
fn clamped_cos_azimuth_integral(a: f64, b: f64) -> f64 {
    if a >= b {
        std::f64::consts::TAU * a
    } else if a <= -b {
        0.0
    } else {
        let phi0 = (-a / b).acos();
        2.0 * (a * phi0 + b * phi0.sin())
    }
}

impl ShadowTable {
    /// Tabulates `G'` of an NDF. The azimuthal integral of the clamped cosine is done in
    /// closed form, leaving a 1D quadrature over `theta_h` per table entry.
    pub fn from_ndf(ndf: &TabulatedNdf) -> ShadowTable {
        let mut samples = [0.0f32; SHADOW_SAMPLES];
        let step = ndf.lambda_rad as f64 / (NDF_SAMPLES - 1) as f64;
        // D is linear on each segment and the rest of the integrand is smooth, so a
        // 2-point Gauss rule per segment is accurate (exact for cubics). The nodes do not
        // depend on the table entry: their weight `step/2 D sin`, `sin` and `cos` are
        // computed once (the same products in the same order as per entry).
        let mut nodes = [(0.0f64, 0.0f64, 0.0f64); 2 * (NDF_SAMPLES - 1)];
        for seg in 0..NDF_SAMPLES - 1 {
            let a = seg as f64 * step;
            let (d0, d1) = (ndf.samples[seg] as f64, ndf.samples[seg + 1] as f64);
            for (m, x) in [-GAUSS2, GAUSS2].into_iter().enumerate() {
                let u = 0.5 + 0.5 * x;
                let th = a + u * step;
                let d = d0 + (d1 - d0) * u;
                let (sh, ch) = th.sin_cos();
                nodes[2 * seg + m] = (0.5 * step * d * sh, sh, ch);
            }
        }
        for (k, g) in samples.iter_mut().enumerate() {
            let theta = k as f64 / (SHADOW_SAMPLES - 1) as f64 * std::f64::consts::FRAC_PI_2;
            let (st, ct) = theta.sin_cos();
            if k == SHADOW_SAMPLES - 1 {
                *g = 0.0;
                continue;
            }
            let mut denom = 0.0;
            for &(w, sh, ch) in &nodes {
                denom += w * clamped_cos_azimuth_integral(ch * ct, sh * st);
            }
            *g = if denom > 0.0 {
                (ct / denom).clamp(0.0, 1.0) as f32
            } else {
                1.0
            };
        }
        ShadowTable { samples }
    }

    /// No shadowing or masking (`G' = 1`), the paper's initial value (§4.4).
    pub fn none() -> ShadowTable {
        ShadowTable {
            samples: [1.0; SHADOW_SAMPLES],
        }
    }

    /// [`ShadowTable::eval_cos`] with a polynomial `acos` (to about 7e-5 rad).
    #[inline]
    pub fn eval_cos_fast(&self, cos_theta: f32) -> f32 {
        let theta = crate::integral::fast_acos(cos_theta.clamp(0.0, 1.0));
        let x = theta / FRAC_PI_2 * (SHADOW_SAMPLES - 1) as f32;
        let k = (x as usize).min(SHADOW_SAMPLES - 2);
        let f = x - k as f32;
        self.samples[k] * (1.0 - f) + self.samples[k + 1] * f
    }

    /// `G'` at `cos(theta)`, linearly interpolated in `theta`.
    #[inline]
    pub fn eval_cos(&self, cos_theta: f32) -> f32 {
        let theta = cos_theta.clamp(0.0, 1.0).acos();
        let x = theta / FRAC_PI_2 * (SHADOW_SAMPLES - 1) as f32;
        let k = (x as usize).min(SHADOW_SAMPLES - 2);
        let f = x - k as f32;
        self.samples[k] * (1.0 - f) + self.samples[k + 1] * f
    }
}

/// One surface point's BRDF.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Microfacet {
    /// Diffuse albedo `rho_d` (RGB).
    pub rho_d: Vec3,
    /// Specular albedo `rho_s` (RGB).
    pub rho_s: Vec3,
    /// Normalised NDF.
    pub ndf: TabulatedNdf,
    /// `G'` derived from `ndf` (or `ShadowTable::none()`).
    pub shadow: ShadowTable,
    /// Angle (rad) holding 90% of the NDF's projected energy: the lobe's core, which
    /// fast evaluation resolves on a finer level than the tails.
    pub core_rad: f32,
    /// Angle (rad) holding half of the NDF's projected energy: where it is narrower than
    /// the finest texels, fast evaluation integrates the core below the texel
    /// ([`crate::integral::core_split`]). A spike on a broad lobe holds little energy and
    /// leaves it wide, so it costs nothing there.
    pub half_energy_rad: f32,
    /// Where the NDF is zero from on ([`TabulatedNdf::support_rad`]): fast evaluation
    /// gathers texels within twice this angle of the mirror direction, since an incoming
    /// direction `w_i` lies within `2 theta_h` of it.
    pub support_rad: f32,
}

/// The geometric part of the specular term for unit vectors in any common frame:
/// returns `(theta_h, G F / (4 cos_o))` so that the specular BRDF times `cos_i` is
/// `rho_s D(theta_h) G F / (4 cos_o)` (the `cos_i` of eq. 6 cancels the one of eq. 2).
/// `None` where the configuration is below either horizon.
#[inline]
pub fn specular_geometry(
    shadow: &ShadowTable,
    n: Vec3,
    wi: Vec3,
    wo: Vec3,
    ior: f32,
) -> Option<(f32, f32)> {
    let ci = n.dot(wi);
    let co = n.dot(wo);
    if ci <= 0.0 || co <= 1e-4 {
        return None;
    }
    let hv = wi + wo;
    let len = hv.length();
    if len < 1e-6 {
        return None;
    }
    let h = hv / len;
    let ch = n.dot(h).clamp(-1.0, 1.0);
    let theta_h = ch.acos();
    let f = fresnel_dielectric(wi.dot(h), ior);
    let g = shadow.eval_cos(ci) * shadow.eval_cos(co);
    Some((theta_h, g * f / (4.0 * co)))
}

impl Microfacet {
    /// A BRDF with its shadowing derived from the NDF.
    pub fn new(rho_d: Vec3, rho_s: Vec3, ndf: TabulatedNdf) -> Microfacet {
        Microfacet::with_shadow(rho_d, rho_s, ndf, ShadowTable::from_ndf(&ndf))
    }

    /// A BRDF with a given shadowing table (e.g. `ShadowTable::none()` in the first
    /// iteration of the reconstruction, or one from the previous iteration's NDF).
    pub fn with_shadow(
        rho_d: Vec3,
        rho_s: Vec3,
        ndf: TabulatedNdf,
        shadow: ShadowTable,
    ) -> Microfacet {
        let [core_rad, half_energy_rad] = ndf.energy_angles_rad([CORE_ENERGY, 0.5]);
        Microfacet {
            rho_d,
            rho_s,
            ndf,
            shadow,
            core_rad,
            half_energy_rad,
            support_rad: ndf.support_rad(),
        }
    }

    /// A Lambertian BRDF (no specular term).
    pub fn lambertian(rho_d: Vec3) -> Microfacet {
        let ndf = TabulatedNdf::from_fn(FRAC_PI_2, |_| 1.0);
        Microfacet::with_shadow(rho_d, Vec3::ZERO, ndf, ShadowTable::none())
    }

    /// The specular lobe `f_s = D G F / (4 cos_i cos_o)` without `rho_s`.
    pub fn eval_specular(&self, n: Vec3, wi: Vec3, wo: Vec3) -> f32 {
        match specular_geometry(&self.shadow, n, wi, wo, FRESNEL_IOR) {
            Some((theta_h, gf_over_4co)) => {
                self.ndf.eval(theta_h) * gf_over_4co / n.dot(wi).max(1e-6)
            }
            None => 0.0,
        }
    }

    /// `f_r(wi, wo)` (1/sr) for unit vectors around the normal `n`.
    pub fn eval(&self, n: Vec3, wi: Vec3, wo: Vec3) -> Vec3 {
        if n.dot(wi) <= 0.0 || n.dot(wo) <= 0.0 {
            return Vec3::ZERO;
        }
        self.rho_d * FRAC_1_PI + self.rho_s * self.eval_specular(n, wi, wo)
    }

    /// `f_r(wi, wo) (n . wi)`, the integrand of eq. 6 without the lighting.
    #[inline]
    pub fn eval_cos(&self, n: Vec3, wi: Vec3, wo: Vec3) -> Vec3 {
        let ci = n.dot(wi);
        if ci <= 0.0 || n.dot(wo) <= 0.0 {
            return Vec3::ZERO;
        }
        let spec = match specular_geometry(&self.shadow, n, wi, wo, FRESNEL_IOR) {
            Some((theta_h, gf)) => self.ndf.eval(theta_h) * gf,
            None => 0.0,
        };
        self.rho_d * (FRAC_1_PI * ci) + self.rho_s * spec
    }
}

/// Directional albedo `integral f_r cos dw_i` for outgoing `wo` (around `n = +Z`), by
/// stratified quadrature; used by energy tests and `afm validate`.
pub fn directional_albedo(brdf: &Microfacet, wo: Vec3, n_theta: usize, n_phi: usize) -> Vec3 {
    let n = Vec3::Z;
    let mut acc = Vec3::ZERO;
    for a in 0..n_theta {
        // Quadrature in mu = cos(theta) concentrates samples near the normal, where sharp
        // lobes live for near-normal viewing.
        let t0 = a as f32 / n_theta as f32 * FRAC_PI_2;
        let t1 = (a + 1) as f32 / n_theta as f32 * FRAC_PI_2;
        let theta = 0.5 * (t0 + t1);
        let dmu = t0.cos() - t1.cos();
        for b in 0..n_phi {
            let phi = (b as f32 + 0.5) / n_phi as f32 * 2.0 * PI;
            let wi = Vec3::new(
                theta.sin() * phi.cos(),
                theta.sin() * phi.sin(),
                theta.cos(),
            );
            acc += brdf.eval_cos(n, wi, wo) * (dmu * 2.0 * PI / n_phi as f32);
        }
    }
    acc
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rng(seed: &mut u64) -> f32 {
        *seed ^= *seed << 13;
        *seed ^= *seed >> 7;
        *seed ^= *seed << 17;
        (*seed >> 11) as f32 / (1u64 << 53) as f32
    }

    fn hemi(seed: &mut u64) -> Vec3 {
        loop {
            let v = Vec3::new(rng(seed) * 2.0 - 1.0, rng(seed) * 2.0 - 1.0, rng(seed));
            let l = v.length();
            if l > 0.05 && l <= 1.0 && v.z > 0.02 {
                return v / l;
            }
        }
    }

    #[test]
    fn fresnel_at_normal_incidence_is_the_textbook_value() {
        for eta in [1.3f32, 1.5, 2.0] {
            let expected = ((eta - 1.0) / (eta + 1.0)).powi(2);
            assert!((fresnel_dielectric(1.0, eta) - expected).abs() < 1e-6);
        }
        // Grazing incidence reflects everything; Fresnel grows monotonically.
        assert!((fresnel_dielectric(1e-6, 1.3) - 1.0).abs() < 1e-3);
        let mut prev = 0.0;
        for k in (0..=100).rev() {
            let f = fresnel_dielectric(k as f32 / 100.0, 1.3);
            assert!(f >= prev - 1e-6);
            prev = f;
        }
    }

    #[test]
    fn shadowing_is_in_unit_range_and_one_at_normal() {
        for ndf in [
            TabulatedNdf::beckmann(0.05),
            TabulatedNdf::ggx(0.5),
            TabulatedNdf::from_fn(FRAC_PI_2, |_| 1.0),
        ] {
            let g = ShadowTable::from_ndf(&ndf);
            assert!(
                (g.samples[0] - 1.0).abs() < 2e-3,
                "G'(0) = {}",
                g.samples[0]
            );
            assert!(g.samples.iter().all(|v| (0.0..=1.0).contains(v)));
            // Non-increasing with theta.
            for k in 1..SHADOW_SAMPLES {
                assert!(g.samples[k] <= g.samples[k - 1] + 1e-4);
            }
        }
        // Rougher surfaces shadow more at a grazing angle.
        let smooth = ShadowTable::from_ndf(&TabulatedNdf::beckmann(0.05));
        let rough = ShadowTable::from_ndf(&TabulatedNdf::beckmann(0.5));
        assert!(rough.eval_cos(0.2) < smooth.eval_cos(0.2));
    }

    #[test]
    fn shadowing_matches_smith_for_beckmann() {
        // Ashikhmin's G' for a Beckmann NDF equals Smith's G1 in closed form:
        // G1 = 2 / (1 + erf(a) + exp(-a^2) / (a sqrt(pi))), a = 1 / (m tan theta).
        let m = 0.3f32;
        let g = ShadowTable::from_ndf(&TabulatedNdf::beckmann(m));
        for theta in [0.5f32, 1.0, 1.3] {
            let a = 1.0 / (m * theta.tan()) as f64;
            let erf = erf(a);
            let smith = 2.0 / (1.0 + erf + (-a * a).exp() / (a * std::f64::consts::PI.sqrt()));
            let ours = g.eval_cos(theta.cos()) as f64;
            assert!(
                (ours - smith).abs() < 0.02,
                "theta {theta}: {ours} vs {smith}"
            );
        }
    }

    fn erf(x: f64) -> f64 {
        // Abramowitz-Stegun 7.1.26 (|error| < 1.5e-7).
        let t = 1.0 / (1.0 + 0.327_591_1 * x.abs());
        let y = 1.0
            - (((((1.061_405_429 * t - 1.453_152_027) * t) + 1.421_413_741) * t - 0.284_496_736)
                * t
                + 0.254_829_592)
                * t
                * (-x * x).exp();
        y.copysign(x)
    }

    #[test]
    fn brdf_is_reciprocal() {
        let mut seed = 7u64;
        let brdf = Microfacet::new(
            Vec3::new(0.3, 0.2, 0.1),
            Vec3::new(0.5, 0.6, 0.7),
            TabulatedNdf::ggx(0.25),
        );
        for _ in 0..2000 {
            let wi = hemi(&mut seed);
            let wo = hemi(&mut seed);
            let a = brdf.eval(Vec3::Z, wi, wo);
            let b = brdf.eval(Vec3::Z, wo, wi);
            assert!((a - b).abs().max_element() <= 1e-4 * a.max_element().max(1.0));
        }
    }

    #[test]
    fn white_furnace_energy_is_bounded() {
        // rho_d + rho_s <= 1 must reflect at most what arrives, for any view direction.
        for ndf in [
            TabulatedNdf::ggx(0.1),
            TabulatedNdf::beckmann(0.4),
            TabulatedNdf::ggx(0.6),
        ] {
            let brdf = Microfacet::new(Vec3::splat(0.4), Vec3::splat(0.6), ndf);
            for theta_o in [0.0f32, 0.5, 1.0, 1.4] {
                let wo = Vec3::new(theta_o.sin(), 0.0, theta_o.cos());
                let a = directional_albedo(&brdf, wo, 400, 256);
                assert!(a.max_element() <= 1.0 + 1e-3, "theta_o {theta_o}: {a}");
                assert!(
                    a.min_element() > 0.4 * 0.95,
                    "diffuse part alone is 0.4: {a}"
                );
            }
        }
        // Pure specular with F = 1 would be <= 1 by the microfacet construction; with
        // Fresnel at 1.3 and a normal view the albedo is close to F(0) = 0.017.
        let spec = Microfacet::new(Vec3::ZERO, Vec3::ONE, TabulatedNdf::ggx(0.2));
        let a = directional_albedo(&spec, Vec3::Z, 600, 128).x;
        let f0 = fresnel_dielectric(1.0, FRESNEL_IOR);
        assert!(a > 0.8 * f0 && a < 1.3 * f0, "albedo {a} vs F0 {f0}");
    }

    #[test]
    fn lambertian_albedo_is_rho_d() {
        let brdf = Microfacet::lambertian(Vec3::new(0.2, 0.5, 0.9));
        let a = directional_albedo(&brdf, Vec3::new(0.3, 0.0, 0.95).normalize(), 200, 64);
        assert!(
            (a - Vec3::new(0.2, 0.5, 0.9)).abs().max_element() < 2e-3,
            "{a}"
        );
    }
}
