//! The tabulated isotropic NDF of the paper's §3: 32 samples of `D(theta_h)` uniformly over
//! `[0, lambda]`, linearly interpolated, zero beyond `lambda <= pi/2`, normalised so that
//! `integral D(h) (h . n) dw_h = 1` over the hemisphere.

use std::f32::consts::{FRAC_PI_2, PI, TAU};

/// Number of NDF samples (the paper's 32).
pub const NDF_SAMPLES: usize = 32;

/// Fraction of the lobe's projected energy an adaptive footprint keeps when tabulating an
/// analytic NDF.
pub const DEFAULT_ENERGY_FRACTION: f32 = 0.995;

/// Smallest footprint allowed (rad): below this the 32 samples would resolve structure far
/// finer than a 6 x 128 x 128 cube map can light.
pub const MIN_LAMBDA_RAD: f32 = 0.004;

/// A tabulated NDF.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TabulatedNdf {
    /// Footprint `lambda` (rad): sample `k` is at `theta_h = k * lambda / 31`.
    pub lambda_rad: f32,
    /// `D` at the sample angles (1/sr).
    pub samples: [f32; NDF_SAMPLES],
}

/// 8-point Gauss-Legendre nodes and weights on [-1, 1].
const GL8: [(f64, f64); 8] = [
    (-0.960_289_856_497_536_3, 0.101_228_536_290_376_26),
    (-0.796_666_477_413_626_7, 0.222_381_034_453_374_47),
    (-0.525_532_409_916_329, 0.313_706_645_877_887_3),
    (-0.183_434_642_495_649_8, 0.362_683_783_378_362),
    (0.183_434_642_495_649_8, 0.362_683_783_378_362),
    (0.525_532_409_916_329, 0.313_706_645_877_887_3),
    (0.796_666_477_413_626_7, 0.222_381_034_453_374_47),
    (0.960_289_856_497_536_3, 0.101_228_536_290_376_26),
];

/// Integral of `f` over `[a, b]` by 8-point Gauss-Legendre.
pub(crate) fn gauss8(a: f64, b: f64, f: impl Fn(f64) -> f64) -> f64 {
    let h = 0.5 * (b - a);
    let m = 0.5 * (a + b);
    GL8.iter().map(|&(x, w)| w * f(m + h * x)).sum::<f64>() * h
}

impl TabulatedNdf {
    /// Sample spacing (rad).
    #[inline]
    pub fn step_rad(&self) -> f32 {
        self.lambda_rad / (NDF_SAMPLES - 1) as f32
    }

    /// Angle (rad) of sample `k`.
    #[inline]
    pub fn sample_angle_rad(&self, k: usize) -> f32 {
        k as f32 * self.step_rad()
    }

    /// `D(theta_h)` (1/sr), linear between samples and zero beyond `lambda`.
    #[inline]
    pub fn eval(&self, theta_h_rad: f32) -> f32 {
        if !(0.0..=self.lambda_rad).contains(&theta_h_rad) {
            return 0.0;
        }
        let x = theta_h_rad / self.step_rad();
        let k = (x as usize).min(NDF_SAMPLES - 2);
        let f = x - k as f32;
        self.samples[k] * (1.0 - f) + self.samples[k + 1] * f
    }

    /// `D` at the half vector with `cos(theta_h) = cos_theta_h`.
    #[inline]
    pub fn eval_cos(&self, cos_theta_h: f32) -> f32 {
        self.eval(cos_theta_h.clamp(-1.0, 1.0).acos())
    }

    /// Half width at half maximum (rad): where `D` first falls to half of `D(0)` (the
    /// support `lambda` if it never does). The scale on which a lobe's core varies.
    pub fn half_max_rad(&self) -> f32 {
        let half = 0.5 * self.samples[0];
        for k in 1..NDF_SAMPLES {
            let (a, b) = (self.samples[k - 1], self.samples[k]);
            if b <= half {
                let f = if a > b { (a - half) / (a - b) } else { 0.0 };
                return (k as f32 - 1.0 + f.clamp(0.0, 1.0)) * self.step_rad();
            }
        }
        self.lambda_rad
    }

    /// Weights of the 32 samples in `D(theta_h)` (the hat basis): `D = sum_k w_k D_k`.
    /// Returns the lower index and the weight of the upper one, or `None` beyond lambda.
    #[inline]
    pub fn hat_weights(lambda_rad: f32, theta_h_rad: f32) -> Option<(usize, f32)> {
        if !(0.0..=lambda_rad).contains(&theta_h_rad) {
            return None;
        }
        let x = theta_h_rad / (lambda_rad / (NDF_SAMPLES - 1) as f32);
        let k = (x as usize).min(NDF_SAMPLES - 2);
        Some((k, x - k as f32))
    }

    /// `2 pi integral_0^lambda hat_k(theta) cos(theta) sin(theta) d theta` for each sample
    /// `k`: the projected integral of each hat basis function, so that the normalisation
    /// integral of `D` is `sum_k D_k m_k`.
    pub fn basis_moments(lambda_rad: f32) -> [f32; NDF_SAMPLES] {
        let step = lambda_rad as f64 / (NDF_SAMPLES - 1) as f64;
        let mut m = [0.0f32; NDF_SAMPLES];
        for seg in 0..NDF_SAMPLES - 1 {
            let a = seg as f64 * step;
            let b = a + step;
            let lo = gauss8(a, b, |t| (b - t) / step * t.cos() * t.sin());
            let hi = gauss8(a, b, |t| (t - a) / step * t.cos() * t.sin());
            m[seg] += (TAU as f64 * lo) as f32;
            m[seg + 1] += (TAU as f64 * hi) as f32;
        }
        m
    }

    /// `integral D(h) (h . n) dw_h` (1 for a normalised NDF).
    pub fn projected_integral(&self) -> f32 {
        Self::basis_moments(self.lambda_rad)
            .iter()
            .zip(&self.samples)
            .map(|(m, d)| m * d)
            .sum()
    }

    /// Scales the samples to unit projected integral. Returns the integral before scaling
    /// (the specular albedo folded into an unnormalised NDF), or `None` if it was not
    /// positive.
    pub fn normalize(&mut self) -> Option<f32> {
        let s = self.projected_integral();
        if !(s > 0.0 && s.is_finite()) {
            return None;
        }
        for d in &mut self.samples {
            *d /= s;
        }
        Some(s)
    }

    /// Tabulates `d(theta_h)` on `[0, lambda]` and normalises it.
    pub fn from_fn(lambda_rad: f32, d: impl Fn(f32) -> f32) -> TabulatedNdf {
        let lambda_rad = lambda_rad.clamp(MIN_LAMBDA_RAD, FRAC_PI_2);
        let mut ndf = TabulatedNdf {
            lambda_rad,
            samples: [0.0; NDF_SAMPLES],
        };
        for k in 0..NDF_SAMPLES {
            ndf.samples[k] = d(ndf.sample_angle_rad(k)).max(0.0);
        }
        ndf.normalize();
        ndf
    }

    /// Tabulates an analytic `d(theta_h)` with the footprint chosen to hold `energy`
    /// (e.g. 0.995) of its projected integral over the hemisphere.
    pub fn from_fn_adaptive(energy: f32, d: impl Fn(f32) -> f32) -> TabulatedNdf {
        let lambda = energy_angle(&d, FRAC_PI_2, energy);
        TabulatedNdf::from_fn(lambda, d)
    }

    /// Beckmann NDF with RMS slope `m`.
    pub fn beckmann(m: f32) -> TabulatedNdf {
        TabulatedNdf::from_fn_adaptive(DEFAULT_ENERGY_FRACTION, |t| beckmann_d(m, t))
    }

    /// GGX (Trowbridge-Reitz) NDF with roughness `alpha`.
    pub fn ggx(alpha: f32) -> TabulatedNdf {
        TabulatedNdf::from_fn_adaptive(DEFAULT_ENERGY_FRACTION, |t| ggx_d(alpha, t))
    }

    /// The paper's Gaussian-in-`theta_h` lobe `exp(-theta_h^2 / (2 sigma^2))` (§6.1,
    /// Fig. 9), normalised.
    pub fn gaussian(sigma_rad: f32) -> TabulatedNdf {
        TabulatedNdf::from_fn_adaptive(DEFAULT_ENERGY_FRACTION, |t| {
            (-(t * t) / (2.0 * sigma_rad * sigma_rad)).exp()
        })
    }

    /// Where `D` is exactly zero from on (rad): the angle of the first sample after the
    /// last non-zero one (the piecewise-linear table vanishes beyond it), at most
    /// `lambda`; 0 for an all-zero table. A monotone fit often ends in zeros well inside
    /// its footprint, and an integral over the lobe need not look past this.
    pub fn support_rad(&self) -> f32 {
        match self.samples.iter().rposition(|d| *d > 0.0) {
            Some(k) => ((k + 1).min(NDF_SAMPLES - 1) as f32 * self.step_rad()).min(self.lambda_rad),
            None => 0.0,
        }
    }

    /// Smallest `theta` holding `energy` of this NDF's projected integral (per-segment
    /// quadrature of the piecewise-linear table, linear within the segment).
    pub fn energy_angle_rad(&self, energy: f32) -> f32 {
        self.energy_angles_rad([energy])[0]
    }

    /// [`TabulatedNdf::energy_angle_rad`] of several energy fractions, on one pass of the
    /// cumulative integral.
    pub fn energy_angles_rad<const N: usize>(&self, energies: [f32; N]) -> [f32; N] {
        let step = self.step_rad() as f64;
        let mut cum = [0.0f64; NDF_SAMPLES];
        for seg in 0..NDF_SAMPLES - 1 {
            let a = seg as f64 * step;
            let (d0, d1) = (self.samples[seg] as f64, self.samples[seg + 1] as f64);
            cum[seg + 1] = cum[seg]
                + gauss8(a, a + step, |t| {
                    (d0 + (d1 - d0) * (t - a) / step) * t.cos() * t.sin()
                });
        }
        let total = cum[NDF_SAMPLES - 1];
        energies.map(|energy| {
            if total <= 0.0 {
                return self.lambda_rad;
            }
            angle_at_cumulative(&cum, energy.clamp(0.0, 1.0) as f64 * total, step) as f32
        })
    }

    /// This NDF resampled on a new footprint `lambda` (zero beyond the old one) and
    /// renormalised.
    pub fn with_lambda(&self, lambda_rad: f32) -> TabulatedNdf {
        TabulatedNdf::from_fn(lambda_rad, |t| self.eval(t))
    }

    /// This NDF with its angles stretched by `factor` (`D'(theta) ~ D(theta / factor)` on a
    /// footprint `factor` times wider, clamped to the hemisphere) and renormalised: a lobe
    /// about `factor` times as wide, of the same shape.
    pub fn widened(&self, factor: f32) -> TabulatedNdf {
        let factor = factor.max(1e-3);
        TabulatedNdf::from_fn(self.lambda_rad * factor, |t| self.eval(t / factor))
    }

    /// Standard deviation (rad) of `theta_h` under the projected distribution
    /// `D cos sin` (the `sigma` of the paper's `w_d = 1 / sigma`).
    pub fn std_dev_rad(&self) -> f32 {
        let (m0, m2) = moments(&|t| self.eval(t), self.lambda_rad, |t| t * t);
        if m0 > 0.0 {
            (m2 / m0).sqrt() as f32
        } else {
            0.0
        }
    }

    /// Beckmann `m` by moment matching: for a Beckmann lobe `E[tan^2 theta_h] = m^2`
    /// under the projected distribution.
    pub fn fit_beckmann_m(&self) -> f32 {
        let (m0, m2) = moments(&|t| self.eval(t), self.lambda_rad, |t| t.tan().powi(2));
        if m0 > 0.0 {
            (m2 / m0).sqrt() as f32
        } else {
            0.0
        }
    }

    /// GGX `alpha` by least squares on the projected lobe over the footprint: GGX has no
    /// finite `E[tan^2]`, so moment matching is not available; a golden-section search on
    /// `log alpha` minimises `sum (D - D_ggx)^2 sin cos` over the 32 samples.
    pub fn fit_ggx_alpha(&self) -> f32 {
        let cost = |log_a: f32| -> f32 {
            let a = log_a.exp();
            // Compare with GGX renormalised over the same footprint, since the table is.
            let norm = {
                let (m0, _) = moments(&|t| ggx_d(a, t), self.lambda_rad, |_| 0.0);
                (m0 * TAU as f64) as f32
            };
            (0..NDF_SAMPLES)
                .map(|k| {
                    let t = self.sample_angle_rad(k);
                    let w = (t.sin() * t.cos()).max(1e-4);
                    (self.samples[k] - ggx_d(a, t) / norm).powi(2) * w
                })
                .sum()
        };
        golden_section(cost, (0.002f32).ln(), (1.5f32).ln(), 60).exp()
    }
}

/// Beckmann `D(theta_h)` (1/sr).
pub fn beckmann_d(m: f32, theta_h: f32) -> f32 {
    if theta_h >= FRAC_PI_2 {
        return 0.0;
    }
    let c = theta_h.cos();
    let t2 = theta_h.tan().powi(2);
    (-t2 / (m * m)).exp() / (PI * m * m * c.powi(4))
}

/// GGX `D(theta_h)` (1/sr).
pub fn ggx_d(alpha: f32, theta_h: f32) -> f32 {
    if theta_h >= FRAC_PI_2 {
        return 0.0;
    }
    let c2 = theta_h.cos().powi(2);
    let a2 = alpha * alpha;
    let denom = c2 * (a2 - 1.0) + 1.0;
    a2 / (PI * denom * denom)
}

/// `(integral_0^lim d cos sin, integral_0^lim d cos sin g)` by composite Gauss-Legendre.
fn moments(d: &dyn Fn(f32) -> f32, lim: f32, g: impl Fn(f64) -> f64) -> (f64, f64) {
    let segs = 64;
    let h = lim as f64 / segs as f64;
    let mut m0 = 0.0;
    let mut m1 = 0.0;
    for s in 0..segs {
        let a = s as f64 * h;
        m0 += gauss8(a, a + h, |t| d(t as f32) as f64 * t.cos() * t.sin());
        m1 += gauss8(a, a + h, |t| d(t as f32) as f64 * t.cos() * t.sin() * g(t));
    }
    (m0, m1)
}

/// Smallest angle in `[0, lim]` holding `energy` of `d`'s projected integral on `[0, lim]`.
fn energy_angle(d: &dyn Fn(f32) -> f32, lim: f32, energy: f32) -> f32 {
    let segs = 2048;
    let h = lim as f64 / segs as f64;
    let mut cum = Vec::with_capacity(segs + 1);
    cum.push(0.0f64);
    let mut acc = 0.0;
    for s in 0..segs {
        let a = s as f64 * h;
        acc += gauss8(a, a + h, |t| d(t as f32) as f64 * t.cos() * t.sin());
        cum.push(acc);
    }
    if acc <= 0.0 {
        return lim;
    }
    angle_at_cumulative(&cum, energy.clamp(0.0, 1.0) as f64 * acc, h) as f32
}

/// The angle where a cumulative energy `cum` (non-decreasing, `cum[0] = 0`, sample `k` at
/// angle `k step`) reaches `target`, linear between samples; 0 where `target` is 0.
fn angle_at_cumulative(cum: &[f64], target: f64, step: f64) -> f64 {
    let k = cum.partition_point(|&c| c < target).clamp(1, cum.len() - 1);
    let (c0, c1) = (cum[k - 1], cum[k]);
    let f = if c1 > c0 {
        (target - c0) / (c1 - c0)
    } else {
        0.0
    };
    ((k - 1) as f64 + f) * step
}

/// The minimiser of a unimodal `f` on `[a, b]` by `iterations` golden-section steps (the
/// midpoint of the last bracket).
pub(crate) fn golden_section(
    f: impl Fn(f32) -> f32,
    mut a: f32,
    mut b: f32,
    iterations: usize,
) -> f32 {
    let g = 0.618_034f32;
    let mut c = b - g * (b - a);
    let mut d = a + g * (b - a);
    let (mut fc, mut fd) = (f(c), f(d));
    for _ in 0..iterations {
        if fc < fd {
            b = d;
            d = c;
            fd = fc;
            c = b - g * (b - a);
            fc = f(c);
        } else {
            a = c;
            c = d;
            fc = fd;
            d = a + g * (b - a);
            fd = f(d);
        }
    }
    0.5 * (a + b)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Projected integral by brute-force quadrature over the hemisphere (independent of
    /// `basis_moments`).
    fn brute_projected_integral(ndf: &TabulatedNdf) -> f64 {
        let n = 4000;
        let mut acc = 0.0f64;
        for i in 0..n {
            let t = (i as f64 + 0.5) / n as f64 * std::f64::consts::FRAC_PI_2;
            acc += ndf.eval(t as f32) as f64 * t.cos() * t.sin();
        }
        acc * std::f64::consts::FRAC_PI_2 / n as f64 * std::f64::consts::TAU
    }

    #[test]
    fn builders_are_normalised() {
        for ndf in [
            TabulatedNdf::beckmann(0.05),
            TabulatedNdf::beckmann(0.4),
            TabulatedNdf::ggx(0.02),
            TabulatedNdf::ggx(0.5),
            TabulatedNdf::gaussian(0.04),
            TabulatedNdf::gaussian(0.12),
        ] {
            let brute = brute_projected_integral(&ndf);
            assert!((brute - 1.0).abs() < 2e-3, "{ndf:?}: {brute}");
            assert!((ndf.projected_integral() - 1.0).abs() < 1e-4);
            assert!(ndf.samples.iter().all(|d| d.is_finite() && *d >= 0.0));
        }
    }

    #[test]
    fn a_widened_gaussian_is_the_gaussian_of_the_wider_sigma() {
        // exp(-t^2 / 2 s^2) stretched by k is exp(-t^2 / 2 (k s)^2): after normalisation the
        // two tables must agree, up to their tabulation.
        for (sigma, k) in [(0.04f32, 2.0f32), (0.06, 1.5)] {
            let wide = TabulatedNdf::gaussian(sigma).widened(k);
            let want = TabulatedNdf::gaussian(sigma * k);
            assert!((brute_projected_integral(&wide) - 1.0).abs() < 3e-3);
            let peak = want.eval(0.0);
            for i in 0..40 {
                let t = i as f32 * 0.1 * sigma * k;
                let (a, b) = (wide.eval(t), want.eval(t));
                assert!(
                    (a - b).abs() < 0.02 * peak,
                    "sigma {sigma} x {k} at {t}: {a} against {b}"
                );
            }
        }
    }

    #[test]
    fn adaptive_lambda_holds_the_lobe() {
        // The footprint of the analytic lobe must contain 99.5% of its projected energy:
        // compare against brute-force integration of the analytic Beckmann.
        for m in [0.05f32, 0.2, 0.5] {
            let ndf = TabulatedNdf::beckmann(m);
            let total = brute_energy(|t| beckmann_d(m, t), FRAC_PI_2);
            let inside = brute_energy(|t| beckmann_d(m, t), ndf.lambda_rad);
            assert!(
                (inside / total - 0.995).abs() < 2e-3,
                "m={m}: {}",
                inside / total
            );
            assert!(ndf.lambda_rad <= FRAC_PI_2);
        }
        // Sharper lobes get smaller footprints.
        assert!(TabulatedNdf::ggx(0.02).lambda_rad < TabulatedNdf::ggx(0.2).lambda_rad);
    }

    fn brute_energy(d: impl Fn(f32) -> f32, lim: f32) -> f64 {
        let n = 20000;
        (0..n)
            .map(|i| {
                let t = (i as f64 + 0.5) / n as f64 * lim as f64;
                d(t as f32) as f64 * t.cos() * t.sin()
            })
            .sum::<f64>()
            * lim as f64
            / n as f64
    }

    #[test]
    fn analytic_lobes_are_unit_on_the_hemisphere() {
        // The analytic formulas themselves (used by builders and by synthetic truth).
        for a in [0.05f32, 0.3] {
            let e = brute_energy(|t| ggx_d(a, t), FRAC_PI_2) * std::f64::consts::TAU;
            assert!((e - 1.0).abs() < 5e-3, "ggx {a}: {e}");
            let e = brute_energy(|t| beckmann_d(a, t), FRAC_PI_2) * std::f64::consts::TAU;
            assert!((e - 1.0).abs() < 5e-3, "beckmann {a}: {e}");
        }
    }

    #[test]
    fn linear_interpolation_and_zero_beyond_lambda() {
        let mut ndf = TabulatedNdf {
            lambda_rad: 0.31,
            samples: [0.0; NDF_SAMPLES],
        };
        for k in 0..NDF_SAMPLES {
            ndf.samples[k] = (NDF_SAMPLES - k) as f32;
        }
        assert_eq!(ndf.eval(0.0), 32.0);
        assert!((ndf.eval(0.015) - 30.5).abs() < 1e-4);
        assert!((ndf.eval(0.31) - 1.0).abs() < 1e-4);
        assert_eq!(ndf.eval(0.3101), 0.0);
    }

    #[test]
    fn roughness_fits_recover_the_generating_parameters() {
        for m in [0.05f32, 0.1, 0.3] {
            let fit = TabulatedNdf::beckmann(m).fit_beckmann_m();
            // The 99.5% truncation removes the tail, so allow a few percent.
            assert!((fit - m).abs() < 0.06 * m, "beckmann {m}: fit {fit}");
        }
        for a in [0.03f32, 0.1, 0.4] {
            let fit = TabulatedNdf::ggx(a).fit_ggx_alpha();
            assert!((fit - a).abs() < 0.05 * a, "ggx {a}: fit {fit}");
        }
    }
}
