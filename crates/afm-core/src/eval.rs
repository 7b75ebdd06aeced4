//! Scoring a result against the truth of a synthetic capture (`afm eval`).
//!
//! Every error is *scale invariant per colour channel*, because albedos and lighting share
//! one unrecoverable global factor (the result's `scale_note`): for channel `c` the result
//! is first multiplied by the least-squares scale `s_c = sum(t r) / sum(r r)`, and the
//! error is the relative RMSE `sqrt(sum_c sum |t - s_c r|^2 / sum_c sum |t|^2)`.
//!
//! * relit images ([`image_error`]): over the pixels where either image's pixel-centre ray
//!   hits the object, over all views of one environment together;
//! * albedos ([`albedo_error`]): over the points valid in both results;
//! * NDFs ([`ndf_error`]): the mean over points valid in both (and specular in the truth)
//!   of the relative L2 difference of the normalised NDFs sampled on a common `theta_h` grid.

use glam::{Mat4, Quat, Vec3};
use serde::Serialize;

use crate::relight::point_ndf;
use crate::render::RenderedImage;
use crate::result::MaterialMaps;
use crate::synth::Rng;
use crate::{Error, Result};

/// A scale-aligned relative error.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct AlignedError {
    /// `sqrt(sum |t - s r|^2 / sum |t|^2)`.
    pub error: f64,
    /// The per-channel scales `s_c` applied to the result.
    pub scale: [f64; 3],
    /// Number of samples (pixels or points) compared.
    pub count: usize,
}

/// Scale-aligned relative RMSE of `result` against `truth` (pairs of RGB samples); `None`
/// when there is nothing to compare or the truth is zero everywhere (no relative error).
/// A channel where the result is zero everywhere gets scale 0.
pub fn aligned_error(pairs: impl Iterator<Item = (Vec3, Vec3)> + Clone) -> Option<AlignedError> {
    aligned_error_weighted(pairs.map(|(t, r)| (t, r, 1.0)))
}

/// [`aligned_error`] with a non-negative weight per sample (e.g. the surface area a texel
/// stands for): `sqrt(sum w |t - s r|^2 / sum w |t|^2)`, the scales fitted under the same
/// weights. Samples of weight zero (or not finite) are left out of `count`.
pub fn aligned_error_weighted(
    samples: impl Iterator<Item = (Vec3, Vec3, f32)> + Clone,
) -> Option<AlignedError> {
    let samples = samples.filter(|(_, _, w)| w.is_finite() && *w > 0.0);
    let mut tr = [0.0f64; 3];
    let mut rr = [0.0f64; 3];
    let mut tt = [0.0f64; 3];
    let mut count = 0;
    for (t, r, w) in samples.clone() {
        let w = w as f64;
        for c in 0..3 {
            let (t, r) = (t[c] as f64, r[c] as f64);
            tr[c] += w * t * r;
            rr[c] += w * r * r;
            tt[c] += w * t * t;
        }
        count += 1;
    }
    let total: f64 = tt.iter().sum();
    if count == 0 || total <= 0.0 {
        return None;
    }
    let scale: [f64; 3] = std::array::from_fn(|c| if rr[c] > 0.0 { tr[c] / rr[c] } else { 0.0 });
    let mut diff = 0.0f64;
    for (t, r, w) in samples {
        for c in 0..3 {
            diff += w as f64 * (t[c] as f64 - scale[c] * r[c] as f64).powi(2);
        }
    }
    Some(AlignedError {
        error: (diff / total).sqrt(),
        scale,
        count,
    })
}

/// Scale-aligned error of relit `result` images against `truth` images (same views, same
/// sizes) over object pixels (either mask set), all views together.
pub fn image_error(
    truth: &[RenderedImage],
    result: &[RenderedImage],
) -> Result<Option<AlignedError>> {
    if truth.len() != result.len() {
        return Err(Error::invalid(format!(
            "{} truth images but {} result images",
            truth.len(),
            result.len()
        )));
    }
    for (k, (t, r)) in truth.iter().zip(result).enumerate() {
        if (t.width, t.height) != (r.width, r.height) {
            return Err(Error::invalid(format!(
                "view {k}: truth image is {}x{} but result image is {}x{}",
                t.width, t.height, r.width, r.height
            )));
        }
    }
    let pairs = truth.iter().zip(result).flat_map(|(t, r)| {
        (0..t.radiance.len())
            .filter(move |&p| t.mask[p] || r.mask[p])
            .map(move |p| (t.radiance[p], r.radiance[p]))
    });
    Ok(aligned_error(pairs))
}

/// Which albedo map to score.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Albedo {
    Diffuse,
    Specular,
}

fn check_layouts(truth: &MaterialMaps, result: &MaterialMaps) -> Result<()> {
    if truth.layout != result.layout {
        return Err(Error::invalid(format!(
            "the result's points {:?} differ from the truth's {:?}; per-point errors need the same layout",
            result.layout, truth.layout
        )));
    }
    Ok(())
}

/// Scale-aligned error of one albedo map over the points valid in both.
pub fn albedo_error(
    truth: &MaterialMaps,
    result: &MaterialMaps,
    which: Albedo,
) -> Result<Option<AlignedError>> {
    albedo_error_weighted(truth, result, which, None)
}

/// [`albedo_error`] with each point weighted by `weights` (one per map entry, e.g.
/// [`crate::points::SurfacePoints::uv_texel_areas`] for the error over the surface rather
/// than over the atlas's texels); `None` weighs every point alike.
pub fn albedo_error_weighted(
    truth: &MaterialMaps,
    result: &MaterialMaps,
    which: Albedo,
    weights: Option<&[f32]>,
) -> Result<Option<AlignedError>> {
    check_layouts(truth, result)?;
    if let Some(w) = weights {
        if w.len() != truth.len() {
            return Err(Error::invalid(format!(
                "{} weights for {} map entries",
                w.len(),
                truth.len()
            )));
        }
    }
    let pick = |m: &MaterialMaps, t: usize| {
        Vec3::from_array(match which {
            Albedo::Diffuse => m.diffuse_albedo[t],
            Albedo::Specular => m.specular_albedo[t],
        })
    };
    let samples = (0..truth.len())
        .filter(|&t| truth.valid[t] && result.valid[t])
        .map(|t| {
            (
                pick(truth, t),
                pick(result, t),
                weights.map_or(1.0, |w| w[t]),
            )
        });
    Ok(aligned_error_weighted(samples))
}

/// The part of a result [`with_truth_at`] replaces.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Part {
    /// The tabulated NDF, its support and its fitted roughness.
    Ndf,
    /// Both albedos.
    Albedos,
    /// The diffuse albedo alone.
    DiffuseAlbedo,
    /// The specular albedo alone.
    SpecularAlbedo,
}

/// `result` with the truth's `part` at `points` (those valid in both), to attribute a
/// result's relit error to one material and one part of the model: the error that is
/// left once that part is right. The truth's albedos are brought into the result's units
/// by `truth_to_result` per channel (the result's global scale, see the module docs).
pub fn with_truth_at(
    result: &MaterialMaps,
    truth: &MaterialMaps,
    points: &[usize],
    part: Part,
    truth_to_result: [f32; 3],
) -> Result<MaterialMaps> {
    check_layouts(truth, result)?;
    let mut out = result.clone();
    for &t in points {
        if t >= truth.len() || !(truth.valid[t] && result.valid[t]) {
            continue;
        }
        match part {
            Part::Ndf => {
                out.ndf[t] = truth.ndf[t];
                out.ndf_lambda_rad[t] = truth.ndf_lambda_rad[t];
                out.roughness[t] = truth.roughness[t];
            }
            Part::Albedos | Part::DiffuseAlbedo | Part::SpecularAlbedo => {
                for c in 0..3 {
                    if part != Part::SpecularAlbedo {
                        out.diffuse_albedo[t][c] = truth.diffuse_albedo[t][c] * truth_to_result[c];
                    }
                    if part != Part::DiffuseAlbedo {
                        out.specular_albedo[t][c] =
                            truth.specular_albedo[t][c] * truth_to_result[c];
                    }
                }
            }
        }
    }
    Ok(out)
}

/// Points of the common `theta_h` grid of [`ndf_error`].
pub const NDF_GRID: usize = 64;

/// Mean relative L2 error of the normalised NDFs over the points valid in both whose truth
/// has a specular lobe (`rho_s` not zero; elsewhere the NDF means nothing): each pair is
/// sampled at `NDF_GRID` angles over `[0, max(lambda_t, lambda_r)]` and scored
/// `sqrt(int (D_t - D_r)^2 dw / int D_t^2 dw)`, the L2 norm on the hemisphere of half
/// vectors (`dw = sin(theta) dtheta dphi`, trapezoidal in `theta`). A result point whose
/// NDF is unusable scores 1. `None` when no point qualifies.
///
/// The solid-angle measure matters for sharp lobes: weighting `theta` uniformly, the few
/// microsteradians under a GGX 0.02 peak, which no trace constrains, dominated the score
/// (the refinement started from the true Gaussian 0.06 NDF under the true lighting moved
/// the 95% angle by 6% and scored 103%).
pub fn ndf_error(truth: &MaterialMaps, result: &MaterialMaps) -> Result<Option<f64>> {
    check_layouts(truth, result)?;
    let mut sum = 0.0f64;
    let mut count = 0usize;
    for t in 0..truth.len() {
        if !(truth.valid[t] && result.valid[t]) || truth.specular_albedo[t] == [0.0; 3] {
            continue;
        }
        let Some(dt) = point_ndf(truth, t) else {
            continue;
        };
        let err = match point_ndf(result, t) {
            None => 1.0,
            Some(dr) => match ndf_pair_error(&dt, &dr) {
                Some(e) => e,
                None => continue,
            },
        };
        sum += err;
        count += 1;
    }
    Ok((count > 0).then(|| sum / count as f64))
}

/// The relative L2 error of one NDF against a true one on the hemisphere of half vectors,
/// as [`ndf_error`] scores each point (`None` where the truth is zero on the grid).
pub fn ndf_pair_error(
    truth: &crate::ndf::TabulatedNdf,
    result: &crate::ndf::TabulatedNdf,
) -> Option<f64> {
    let lim = truth.lambda_rad.max(result.lambda_rad);
    let (mut num, mut den) = (0.0f64, 0.0f64);
    for k in 0..NDF_GRID {
        let theta = lim * k as f32 / (NDF_GRID - 1) as f32;
        let (a, b) = (truth.eval(theta) as f64, result.eval(theta) as f64);
        let end = if k == 0 || k == NDF_GRID - 1 {
            0.5
        } else {
            1.0
        };
        let w = end * (theta as f64).sin();
        num += w * (a - b).powi(2);
        den += w * a * a;
    }
    (den > 0.0).then(|| (num / den).sqrt())
}

/// `n` object poses for evaluation: uniformly random rotations (from `seed`) about
/// `centre_world`, each at least `min_angle_rad` away from every pose in `avoid`
/// (the capture's), so the views test what the capture did not show directly.
pub fn novel_poses(
    n: usize,
    seed: u64,
    centre_world: Vec3,
    avoid: &[Mat4],
    min_angle_rad: f32,
) -> Vec<Mat4> {
    let avoid: Vec<Quat> = avoid
        .iter()
        .map(|m| Quat::from_mat3(&glam::Mat3::from_mat4(*m)).normalize())
        .collect();
    let mut rng = Rng::new(seed);
    let mut out = Vec::with_capacity(n);
    let mut tries = 0;
    while out.len() < n {
        // Shoemake's uniform random rotation.
        let (u1, u2, u3) = (rng.uniform(), rng.uniform(), rng.uniform());
        let (a, b) = ((1.0 - u1).sqrt(), u1.sqrt());
        let tau = std::f32::consts::TAU;
        let q = Quat::from_xyzw(
            a * (tau * u2).sin(),
            a * (tau * u2).cos(),
            b * (tau * u3).sin(),
            b * (tau * u3).cos(),
        )
        .normalize();
        tries += 1;
        // Give up on the distance after many tries rather than loop forever on a dense plan.
        if tries < 1000 && avoid.iter().any(|p| p.angle_between(q) < min_angle_rad) {
            continue;
        }
        out.push(Mat4::from_translation(centre_world) * Mat4::from_quat(q));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::points::PointLayout;

    #[test]
    fn aligned_error_is_scale_invariant_per_channel() {
        let t: Vec<Vec3> = (0..50)
            .map(|i| Vec3::new(i as f32, 1.0 + i as f32 * 0.5, 2.0))
            .collect();
        let r: Vec<Vec3> = t.iter().map(|v| *v * Vec3::new(2.0, 0.5, 3.0)).collect();
        let e = aligned_error(t.iter().copied().zip(r.iter().copied())).unwrap();
        assert!(e.error < 1e-6, "{e:?}");
        assert!((e.scale[0] - 0.5).abs() < 1e-6);
        // Halving half of the samples is not a scale and shows.
        let r2: Vec<Vec3> = t
            .iter()
            .enumerate()
            .map(|(i, v)| if i % 2 == 0 { *v * 0.5 } else { *v })
            .collect();
        let e2 = aligned_error(t.iter().copied().zip(r2.iter().copied())).unwrap();
        assert!(e2.error > 0.1, "{e2:?}");
        assert!(aligned_error(std::iter::empty()).is_none());
    }

    #[test]
    fn a_weight_counts_as_that_many_copies_of_a_sample() {
        let t = [
            Vec3::new(1.0, 2.0, 3.0),
            Vec3::new(0.5, 0.1, 2.0),
            Vec3::new(4.0, 1.0, 1.0),
        ];
        let r = [
            Vec3::new(1.1, 1.8, 3.3),
            Vec3::new(0.4, 0.3, 2.2),
            Vec3::new(3.0, 1.5, 0.7),
        ];
        // Weights 1, 3, 0 against the samples listed 1, 3 and 0 times.
        let weighted = aligned_error_weighted(
            t.iter()
                .zip(&r)
                .zip([1.0, 3.0, 0.0])
                .map(|((a, b), w)| (*a, *b, w)),
        )
        .unwrap();
        let copies: Vec<(Vec3, Vec3)> =
            vec![(t[0], r[0]), (t[1], r[1]), (t[1], r[1]), (t[1], r[1])];
        let listed = aligned_error(copies.into_iter()).unwrap();
        assert!(
            (weighted.error - listed.error).abs() < 1e-12,
            "{weighted:?} vs {listed:?}"
        );
        for c in 0..3 {
            assert!((weighted.scale[c] - listed.scale[c]).abs() < 1e-12);
        }
        // A weight of zero leaves its sample out entirely.
        assert_eq!(weighted.count, 2);
        let unit = aligned_error_weighted(t.iter().zip(&r).map(|(a, b)| (*a, *b, 1.0))).unwrap();
        let plain = aligned_error(t.iter().zip(&r).map(|(a, b)| (*a, *b))).unwrap();
        assert_eq!(unit.error, plain.error);
        assert!(aligned_error_weighted([(t[0], r[0], 0.0)].into_iter()).is_none());
    }

    #[test]
    fn with_truth_at_replaces_one_part_at_the_given_points_only() {
        let layout = PointLayout::Vertices { count: 3 };
        let lobe = |alpha: f32, rho: f32| {
            let mut m = MaterialMaps::new(layout);
            let ndf = crate::ndf::TabulatedNdf::ggx(alpha);
            for t in 0..3 {
                m.valid[t] = true;
                m.diffuse_albedo[t] = [rho, 0.5 * rho, 0.25 * rho];
                m.specular_albedo[t] = [2.0 * rho; 3];
                m.ndf[t] = ndf.samples;
                m.ndf_lambda_rad[t] = ndf.lambda_rad;
                m.roughness[t] = [alpha, alpha];
            }
            m
        };
        let truth = lobe(0.1, 1.0);
        // The result: a wider lobe, in units half the truth's.
        let mut result = lobe(0.3, 0.5);
        result.valid[2] = false;
        let ndf = with_truth_at(&result, &truth, &[0, 2], Part::Ndf, [0.5; 3]).unwrap();
        assert_eq!(ndf.ndf[0], truth.ndf[0]);
        assert_eq!(ndf.ndf_lambda_rad[0], truth.ndf_lambda_rad[0]);
        assert_eq!(ndf.diffuse_albedo[0], result.diffuse_albedo[0]);
        assert_eq!(ndf.ndf[1], result.ndf[1], "point 1 was not named");
        assert_eq!(
            ndf.ndf[2], result.ndf[2],
            "point 2 is not valid in the result"
        );
        let alb = with_truth_at(&result, &truth, &[0, 1, 2], Part::Albedos, [0.5; 3]).unwrap();
        // The albedos are the truth's in the result's units, so they equal the result's.
        assert_eq!(alb.diffuse_albedo[1], result.diffuse_albedo[1]);
        assert_eq!(alb.specular_albedo[0], result.specular_albedo[0]);
        assert_eq!(alb.ndf[0], result.ndf[0]);
        let scaled = with_truth_at(&result, &truth, &[0], Part::Albedos, [2.0; 3]).unwrap();
        assert_eq!(scaled.specular_albedo[0], [4.0; 3]);
        // One albedo alone: the other keeps the result's value.
        let d = with_truth_at(&result, &truth, &[0], Part::DiffuseAlbedo, [2.0; 3]).unwrap();
        assert_eq!(d.diffuse_albedo[0], [2.0, 1.0, 0.5]);
        assert_eq!(d.specular_albedo[0], result.specular_albedo[0]);
        let s = with_truth_at(&result, &truth, &[0], Part::SpecularAlbedo, [2.0; 3]).unwrap();
        assert_eq!(s.specular_albedo[0], [4.0; 3]);
        assert_eq!(s.diffuse_albedo[0], result.diffuse_albedo[0]);
        let other = MaterialMaps::new(PointLayout::Vertices { count: 2 });
        assert!(with_truth_at(&result, &other, &[0], Part::Ndf, [1.0; 3]).is_err());
    }

    #[test]
    fn ndf_error_is_zero_for_equal_and_positive_for_different_lobes() {
        let layout = PointLayout::Vertices { count: 2 };
        let mut a = MaterialMaps::new(layout);
        for t in 0..2 {
            let ndf = crate::ndf::TabulatedNdf::ggx(0.1 + 0.2 * t as f32);
            a.valid[t] = true;
            a.specular_albedo[t] = [1.0; 3];
            a.ndf[t] = ndf.samples;
            a.ndf_lambda_rad[t] = ndf.lambda_rad;
        }
        assert!(ndf_error(&a, &a).unwrap().unwrap() < 1e-9);
        let mut b = a.clone();
        let other = crate::ndf::TabulatedNdf::beckmann(0.4);
        b.ndf[0] = other.samples;
        b.ndf_lambda_rad[0] = other.lambda_rad;
        assert!(ndf_error(&a, &b).unwrap().unwrap() > 0.1);
    }

    #[test]
    fn ndf_error_is_the_hemisphere_l2_of_two_gaussian_lobes() {
        // For narrow lobes D_i ~ exp(-theta^2 / 2 s_i^2) / (2 pi s_i^2) over the plane
        // (theta dtheta dphi), the relative L2 error of D_2 against D_1 is
        // sqrt(1 + s_1^2 / s_2^2 - 4 s_1^2 / (s_1^2 + s_2^2)): 0.1284 for s_2 = 1.1 s_1.
        let layout = PointLayout::Vertices { count: 1 };
        let lobe = |sigma: f32| {
            let mut m = MaterialMaps::new(layout);
            let ndf = crate::ndf::TabulatedNdf::gaussian(sigma);
            m.valid[0] = true;
            m.specular_albedo[0] = [1.0; 3];
            m.ndf[0] = ndf.samples;
            m.ndf_lambda_rad[0] = ndf.lambda_rad;
            m
        };
        let r: f64 = 1.0 / 1.21;
        let expected = (1.0 + r - 4.0 * r / (1.0 + r)).sqrt();
        let got = ndf_error(&lobe(0.06), &lobe(0.066)).unwrap().unwrap();
        assert!((got - expected).abs() < 0.012, "{got} vs {expected}");
    }

    #[test]
    fn novel_poses_avoid_the_given_ones() {
        let avoid: Vec<Mat4> = (0..36)
            .map(|k| Mat4::from_rotation_y(k as f32 * 0.1745))
            .collect();
        let poses = novel_poses(8, 3, Vec3::ZERO, &avoid, 0.2);
        assert_eq!(poses.len(), 8);
        for p in &poses {
            let q = Quat::from_mat4(p);
            for a in &avoid {
                assert!(Quat::from_mat4(a).angle_between(q) >= 0.2);
            }
        }
    }
}
