//! §4.2 albedo recovery: with the lighting and the point's normalised NDF fixed, the trace
//! is `T = rho_d T_d + rho_s T_s` (eq. 14) with the normalised diffuse trace
//! `T_d = E_d(n) / pi` and specular trace `T_s = sum f_s cos E dw`; eq. 15 is a
//! non-negative two-variable least-squares fit per colour channel, made robust by
//! iteratively reweighted least squares with Huber weights (outliers: unmodelled
//! interreflections, mis-registered or mixed pixels).

use glam::Vec3;

/// One observation of one point.
#[derive(Clone, Copy, Debug)]
pub struct AlbedoObservation {
    pub observed: Vec3,
    /// `E_d(n) / pi` per channel.
    pub diffuse_trace: Vec3,
    /// `sum f_s cos E dw` per channel (with the normalised NDF, no `rho_s`).
    pub specular_trace: Vec3,
}

/// Huber threshold in units of the robust residual scale (1.345 gives 95% efficiency
/// under Gaussian noise).
const HUBER_K: f32 = 1.345;

/// A prior on the split between the two albedos (not in the paper): per channel the
/// expected specular fraction `f = rho_s / (rho_d + rho_s)` (from the point's neighbours)
/// and a dimensionless strength.
///
/// On a sphere seen by an orthographic camera both the diffuse and the specular shading
/// are functions of the world normal alone, so where the lobe is broad and the lighting
/// smooth the two traces are nearly collinear and eq. 15 alone splits a point's energy
/// between them at random (on a diffuse-only patchwork `rho_s / rho_d` spread from 0 to
/// 76 across points, and the diffuse albedo error followed it). The prior penalises the
/// split's deviation from `f` in the fit's column-normalised coordinates, where the data's
/// curvature along the ill-determined direction is `1 - |r|` (`r`: the correlation of the
/// two traces): it decides only what the data leaves undetermined, and a strength of
/// 0.01 moves a well-conditioned fit (|r| < 0.8) by a few percent at most.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SplitPrior {
    pub specular_fraction: Vec3,
    pub strength: f32,
}

/// Fits `(rho_d, rho_s)` per channel; also returns the weighted RMS residual per channel.
pub fn fit_albedo(obs: &[AlbedoObservation], irls_iterations: usize) -> (Vec3, Vec3, Vec3) {
    fit_albedo_prior(obs, irls_iterations, None)
}

/// [`fit_albedo`] with an optional [`SplitPrior`].
pub fn fit_albedo_prior(
    obs: &[AlbedoObservation],
    irls_iterations: usize,
    prior: Option<SplitPrior>,
) -> (Vec3, Vec3, Vec3) {
    let mut rho_d = Vec3::ZERO;
    let mut rho_s = Vec3::ZERO;
    let mut rms = Vec3::ZERO;
    for c in 0..3 {
        let (d, s, r) = fit_channel(
            obs.iter()
                .map(|o| (o.observed[c], o.diffuse_trace[c], o.specular_trace[c])),
            irls_iterations,
            prior.map(|p| {
                (
                    p.specular_fraction[c].clamp(0.0, 1.0) as f64,
                    p.strength as f64,
                )
            }),
        );
        rho_d[c] = d;
        rho_s[c] = s;
        rms[c] = r;
    }
    (rho_d, rho_s, rms)
}

/// Both models of a point's trace for model selection (not in the paper): the fit with the
/// specular term ([`fit_albedo_prior`]) and the diffuse-only fit, each with its plain
/// (unweighted) sum of squared luminance residuals.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AlbedoCandidates {
    pub rho_d: Vec3,
    pub rho_s: Vec3,
    pub rms: Vec3,
    pub squared_residual: f64,
    pub diffuse_only_rho_d: Vec3,
    pub diffuse_only_rms: Vec3,
    pub diffuse_only_squared_residual: f64,
}

impl AlbedoCandidates {
    /// `(rho_d, rho_s, rms)` of the model chosen: with the specular term or without.
    pub fn choose(&self, specular: bool) -> (Vec3, Vec3, Vec3) {
        if specular {
            (self.rho_d, self.rho_s, self.rms)
        } else {
            (self.diffuse_only_rho_d, Vec3::ZERO, self.diffuse_only_rms)
        }
    }
}

/// Fits both models of [`AlbedoCandidates`].
pub fn fit_albedo_candidates(
    obs: &[AlbedoObservation],
    irls_iterations: usize,
    prior: Option<SplitPrior>,
) -> AlbedoCandidates {
    let (d, s, rms) = fit_albedo_prior(obs, irls_iterations, prior);
    let diffuse_only: Vec<AlbedoObservation> = obs
        .iter()
        .map(|o| AlbedoObservation {
            specular_trace: Vec3::ZERO,
            ..*o
        })
        .collect();
    let (d0, _, rms0) = fit_albedo(&diffuse_only, irls_iterations);
    // Plain (unweighted) residuals: the robust weights of a diffuse-only fit would treat
    // the highlights themselves as outliers.
    let plain = |d: Vec3, s: Vec3| -> f64 {
        obs.iter()
            .map(|o| {
                let r = o.observed - d * o.diffuse_trace - s * o.specular_trace;
                crate::cubemap::luminance(r * r) as f64
            })
            .sum::<f64>()
    };
    AlbedoCandidates {
        rho_d: d,
        rho_s: s,
        rms,
        squared_residual: plain(d, s),
        diffuse_only_rho_d: d0,
        diffuse_only_rms: rms0,
        diffuse_only_squared_residual: plain(d0, Vec3::ZERO),
    }
}

/// Fewest observations [`fit_diffuse_only`] keeps after its view cut; with fewer it uses
/// them all.
pub const MIN_DIFFUSE_ONLY_OBSERVATIONS: usize = 8;

/// Which of a point's views (by `n . v`) a diffuse-only fit uses: those with `cos_view`
/// at least `min_cos_view`, or all of them where fewer than
/// [`MIN_DIFFUSE_ONLY_OBSERVATIONS`] are.
pub fn frontal_views(cos_view: &[f32], min_cos_view: f32) -> Vec<bool> {
    let frontal = cos_view.iter().filter(|&&c| c >= min_cos_view).count();
    let cut = frontal >= MIN_DIFFUSE_ONLY_OBSERVATIONS;
    cos_view
        .iter()
        .map(|&c| !cut || c >= min_cos_view)
        .collect()
}

/// The diffuse albedo of a point whose specular term model selection dropped (not in the
/// paper), fitted to the observations whose `cos_view` (`n . v`, one per observation) is
/// at least `min_cos_view`, or to all of them where fewer than
/// [`MIN_DIFFUSE_ONLY_OBSERVATIONS`] are (see
/// [`crate::recon::Params::diffuse_only_min_cos_view`]). Returns `(rho_d, rms)`.
pub fn fit_diffuse_only(
    obs: &[AlbedoObservation],
    cos_view: &[f32],
    min_cos_view: f32,
    irls_iterations: usize,
) -> (Vec3, Vec3) {
    debug_assert_eq!(obs.len(), cos_view.len());
    let keep = frontal_views(cos_view, min_cos_view);
    let rows: Vec<AlbedoObservation> = obs
        .iter()
        .zip(keep)
        .filter(|(_, k)| *k)
        .map(|(o, _)| AlbedoObservation {
            specular_trace: Vec3::ZERO,
            ..*o
        })
        .collect();
    let (d, _, rms) = fit_albedo(&rows, irls_iterations);
    (d, rms)
}

/// Whether a specular term earns its place: it lowers the RMS residual of the
/// diffuse-only model (`squared_without`, a sum of squares) by at least `min_gain` (a
/// fraction). Always where `min_gain <= 0`.
pub fn specular_earns_its_place(squared_with: f64, squared_without: f64, min_gain: f32) -> bool {
    min_gain <= 0.0 || squared_with.sqrt() <= (1.0 - min_gain as f64) * squared_without.sqrt()
}

/// [`fit_albedo`] with model selection (not in the paper): the specular term is kept only
/// where it lowers the RMS residual (luminance-weighted) of the diffuse-only fit by at least
/// `min_gain` (a fraction). A broad lobe can otherwise absorb the shading of a diffuse
/// point, and its albedo spreads. Returns `(rho_d, rho_s, rms, specular_kept)`.
pub fn fit_albedo_selected(
    obs: &[AlbedoObservation],
    irls_iterations: usize,
    min_gain: f32,
    prior: Option<SplitPrior>,
) -> (Vec3, Vec3, Vec3, bool) {
    if min_gain <= 0.0 {
        let (d, s, rms) = fit_albedo_prior(obs, irls_iterations, prior);
        return (d, s, rms, s != Vec3::ZERO);
    }
    let c = fit_albedo_candidates(obs, irls_iterations, prior);
    if c.rho_s == Vec3::ZERO {
        return (c.rho_d, c.rho_s, c.rms, false);
    }
    let keep = specular_earns_its_place(
        c.squared_residual,
        c.diffuse_only_squared_residual,
        min_gain,
    );
    let (d, s, rms) = c.choose(keep);
    (d, s, rms, keep)
}

fn fit_channel(
    obs: impl Iterator<Item = (f32, f32, f32)> + Clone,
    iterations: usize,
    prior: Option<(f64, f64)>,
) -> (f32, f32, f32) {
    let data: Vec<(f64, f64, f64)> = obs
        .map(|(t, a, b)| (t as f64, a as f64, b as f64))
        .collect();
    if data.is_empty() {
        return (0.0, 0.0, 0.0);
    }
    let mut w = vec![1.0f64; data.len()];
    let mut sol = (0.0f64, 0.0f64);
    for it in 0..=iterations {
        sol = nnls2(&data, &w, prior);
        if it == iterations {
            break;
        }
        let res: Vec<f64> = data
            .iter()
            .map(|(t, a, b)| t - sol.0 * a - sol.1 * b)
            .collect();
        // Robust scale: 1.4826 * median absolute residual.
        let mut abs: Vec<f64> = res.iter().map(|r| r.abs()).collect();
        abs.sort_by(|a, b| a.total_cmp(b));
        let mad = 1.4826 * abs[abs.len() / 2];
        let scale = mad
            .max(1e-6 * data.iter().map(|d| d.0.abs()).fold(0.0, f64::max))
            .max(1e-12);
        for (wi, r) in w.iter_mut().zip(&res) {
            let u = r.abs() / scale;
            *wi = if u <= HUBER_K as f64 {
                1.0
            } else {
                HUBER_K as f64 / u
            };
        }
    }
    let (mut num, mut den) = (0.0f64, 0.0f64);
    for ((t, a, b), wi) in data.iter().zip(&w) {
        num += wi * (t - sol.0 * a - sol.1 * b).powi(2);
        den += wi;
    }
    (
        sol.0 as f32,
        sol.1 as f32,
        (num / den.max(1e-300)).sqrt() as f32,
    )
}

/// Weighted NNLS in two variables: the unconstrained solution if both are non-negative,
/// else the better of the two single-variable fits (the KKT cases of the 2D problem).
/// `prior = (f, beta)` adds `beta (u x + v y)^2`, which vanishes where
/// `y / (x + y) = f` and is scaled to the columns' norms (see [`SplitPrior`]).
fn nnls2(data: &[(f64, f64, f64)], w: &[f64], prior: Option<(f64, f64)>) -> (f64, f64) {
    let (mut aa, mut ab, mut bb, mut at, mut bt) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for ((t, a, b), wi) in data.iter().zip(w) {
        aa += wi * a * a;
        ab += wi * a * b;
        bb += wi * b * b;
        at += wi * a * t;
        bt += wi * b * t;
    }
    // The penalty's row (u, v) and weight: in column-normalised coordinates
    // (x sqrt(aa), y sqrt(bb)) the prior direction is (cos th, sin th) and the penalty
    // the squared component orthogonal to it, with curvature beta.
    let (mut u, mut v, mut mu) = (0.0, 0.0, 0.0);
    if let Some((f, beta)) = prior {
        if beta > 0.0 && aa > 0.0 && bb > 0.0 {
            let (sa, sb) = (aa.sqrt(), bb.sqrt());
            let th = (f * sb).atan2((1.0 - f) * sa);
            (u, v, mu) = (-th.sin() * sa, th.cos() * sb, beta);
            aa += mu * u * u;
            ab += mu * u * v;
            bb += mu * v * v;
        }
    }
    let det = aa * bb - ab * ab;
    if det > 1e-12 * (aa * bb).max(1e-300) {
        let x = (at * bb - bt * ab) / det;
        let y = (bt * aa - at * ab) / det;
        if x >= 0.0 && y >= 0.0 {
            return (x, y);
        }
    }
    let cost = |x: f64, y: f64| -> f64 {
        data.iter()
            .zip(w)
            .map(|((t, a, b), wi)| wi * (t - x * a - y * b).powi(2))
            .sum::<f64>()
            + mu * (u * x + v * y).powi(2)
    };
    let xd = if aa > 0.0 { (at / aa).max(0.0) } else { 0.0 };
    let ys = if bb > 0.0 { (bt / bb).max(0.0) } else { 0.0 };
    if cost(xd, 0.0) <= cost(0.0, ys) {
        (xd, 0.0)
    } else {
        (0.0, ys)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn model_selection_drops_a_lobe_that_explains_little_and_keeps_a_real_one() {
        // Diffuse truth with noise: the lobe's trace explains nothing and must be
        // dropped; with a highlight of that shape in the data it must be kept.
        let mut rng = crate::synth::Rng::new(5);
        let mk = |spec_in_truth: f32, rng: &mut crate::synth::Rng| -> Vec<AlbedoObservation> {
            (0..200)
                .map(|i| {
                    let x = i as f32 / 200.0;
                    let diffuse = 0.5 + 0.4 * (6.0 * x).sin();
                    let spec = (-(x - 0.5).powi(2) / 0.002).exp();
                    let t = 0.4 * diffuse + spec_in_truth * spec + 0.01 * rng.normal();
                    AlbedoObservation {
                        observed: Vec3::splat(t),
                        diffuse_trace: Vec3::splat(diffuse),
                        specular_trace: Vec3::splat(spec),
                    }
                })
                .collect()
        };
        let (d, s, _, kept) = fit_albedo_selected(&mk(0.0, &mut rng), 4, 0.3, None);
        assert!(!kept && s == Vec3::ZERO, "kept {kept} rho_s {s}");
        assert!((d.x - 0.4).abs() < 0.01, "rho_d {d}");
        let (d, s, _, kept) = fit_albedo_selected(&mk(2.0, &mut rng), 4, 0.3, None);
        assert!(kept, "a real highlight must keep its lobe");
        assert!(
            (s.x - 2.0).abs() < 0.2 && (d.x - 0.4).abs() < 0.05,
            "rho_d {d} rho_s {s}"
        );
    }

    #[test]
    fn the_diffuse_only_fit_leaves_out_grazing_views_that_mix_in_a_neighbour() {
        // A diffuse point (albedo 0.3) whose grazing views (n . v < 0.5, a third of them)
        // mix in 40% of a brighter neighbour (albedo 0.9), as a pixel that covers a long
        // strip of surface does: a bias too smooth for the robust weights to reject.
        let n = 90;
        let cos_view: Vec<f32> = (0..n).map(|i| 0.1 + 0.9 * i as f32 / n as f32).collect();
        let obs: Vec<AlbedoObservation> = cos_view
            .iter()
            .enumerate()
            .map(|(i, &c)| {
                let e = 0.6 + 0.3 * (0.2 * i as f32).cos();
                let rho = if c < 0.5 { 0.6 * 0.3 + 0.4 * 0.9 } else { 0.3 };
                AlbedoObservation {
                    observed: Vec3::splat(rho * e),
                    diffuse_trace: Vec3::splat(e),
                    specular_trace: Vec3::splat(0.2 * e * e),
                }
            })
            .collect();
        let (cut, _) = fit_diffuse_only(&obs, &cos_view, 0.5, 4);
        assert!((cut.x - 0.3).abs() < 1e-4, "{cut}");
        // Every view: what the candidates' diffuse-only model (the one model selection
        // compares) fits.
        let (all, _) = fit_diffuse_only(&obs, &cos_view, 0.0, 4);
        assert!(
            all.x > 0.31,
            "the grazing views must bias the uncut fit: {all}"
        );
        let candidates = fit_albedo_candidates(&obs, 4, None);
        assert_eq!(candidates.diffuse_only_rho_d, all);
        // With fewer than MIN_DIFFUSE_ONLY_OBSERVATIONS frontal views every view is used.
        let (few, _) = fit_diffuse_only(&obs, &cos_view, 0.99, 4);
        assert_eq!(few, all);
    }

    #[test]
    fn split_prior_decides_only_what_the_data_leaves_open() {
        // A broad lobe under smooth lighting: the specular trace is the diffuse one up to
        // 0.1% noise, and the noise of the diffuse truth's observations happens to follow
        // it, so eq. 15 alone hands all the energy to the lobe.
        let mut rng = crate::synth::Rng::new(11);
        let collinear: Vec<AlbedoObservation> = (0..300)
            .map(|i| {
                let x = i as f32 / 300.0;
                let diffuse = 0.5 + 0.4 * (5.0 * x).sin();
                let noise = 1.0 + 0.001 * rng.normal();
                AlbedoObservation {
                    observed: Vec3::splat(0.4 * diffuse * noise),
                    diffuse_trace: Vec3::splat(diffuse),
                    specular_trace: Vec3::splat(2.0 * diffuse * noise),
                }
            })
            .collect();
        let (d, s, _) = fit_albedo_prior(&collinear, 4, None);
        assert!(
            d.x < 0.01 && (s.x - 0.2).abs() < 0.01,
            "rho_d {d} rho_s {s}"
        );
        let diffuse_prior = SplitPrior {
            specular_fraction: Vec3::ZERO,
            strength: 0.01,
        };
        let (d, s, _) = fit_albedo_prior(&collinear, 4, Some(diffuse_prior));
        assert!(
            (d.x - 0.4).abs() < 0.008 && s.x < 0.004,
            "rho_d {d} rho_s {s}"
        );
        // The prior's split is followed where the data cannot tell: half the energy each.
        let half = SplitPrior {
            specular_fraction: Vec3::splat(0.5),
            strength: 0.01,
        };
        let (d, s, _) = fit_albedo_prior(&collinear, 4, Some(half));
        let energy = d.x + 2.0 * s.x;
        assert!((energy - 0.4).abs() < 0.008, "energy {energy}");
        assert!(
            (s.x / (d.x + s.x) - 0.5).abs() < 0.05,
            "rho_d {d} rho_s {s}"
        );
        // A real highlight is kept against a prior that says there is none.
        let highlight: Vec<AlbedoObservation> = (0..300)
            .map(|i| {
                let x = i as f32 / 300.0;
                let diffuse = 0.5 + 0.4 * (5.0 * x).sin();
                let spec = (-(x - 0.4).powi(2) / 0.004).exp();
                AlbedoObservation {
                    observed: Vec3::splat(0.4 * diffuse + 1.5 * spec),
                    diffuse_trace: Vec3::splat(diffuse),
                    specular_trace: Vec3::splat(spec),
                }
            })
            .collect();
        let (d, s, _) = fit_albedo_prior(&highlight, 4, Some(diffuse_prior));
        assert!(
            (s.x - 1.5).abs() < 0.075 && (d.x - 0.4).abs() < 0.02,
            "rho_d {d} rho_s {s}"
        );
    }

    #[test]
    fn recovers_known_albedos_and_resists_outliers() {
        let (rd, rs) = (Vec3::new(0.3, 0.5, 0.7), Vec3::new(2.0, 1.0, 0.5));
        let mut obs: Vec<AlbedoObservation> = (0..200)
            .map(|i| {
                let t = i as f32 * 0.05;
                let d = Vec3::splat(0.5 + 0.3 * t.sin());
                let s = Vec3::splat((t * 1.7).cos().max(0.0).powi(4));
                AlbedoObservation {
                    observed: rd * d + rs * s,
                    diffuse_trace: d,
                    specular_trace: s,
                }
            })
            .collect();
        // 5% gross outliers (e.g. a mixed silhouette pixel).
        for i in (0..200).step_by(20) {
            obs[i].observed *= 3.0;
        }
        let (d, s, _) = fit_albedo(&obs, 6);
        assert!((d - rd).abs().max_element() < 0.02, "{d}");
        assert!((s - rs).abs().max_element() < 0.05, "{s}");
    }

    #[test]
    fn enforces_non_negativity() {
        // Data that the unconstrained fit would explain with a negative specular albedo.
        let obs: Vec<AlbedoObservation> = (0..50)
            .map(|i| {
                let s = (i % 5) as f32 * 0.1;
                AlbedoObservation {
                    observed: Vec3::splat(0.4 - 0.2 * s),
                    diffuse_trace: Vec3::ONE,
                    specular_trace: Vec3::splat(s),
                }
            })
            .collect();
        let (d, s, _) = fit_albedo(&obs, 0);
        assert!(s.min_element() >= 0.0 && d.min_element() >= 0.0);
        assert_eq!(s, Vec3::ZERO);
    }
}
