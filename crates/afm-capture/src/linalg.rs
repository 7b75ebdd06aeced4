//! Small dense linear algebra in f64 for calibration and registration: symmetric eigen
//! decomposition (cyclic Jacobi), Cholesky solves, the nearest rotation (polar
//! decomposition) and a Levenberg–Marquardt least-squares solver with a forward/central
//! difference Jacobian. Sizes here are tens of unknowns, so plain `Vec<f64>` row-major
//! matrices are enough.

use glam::{DMat3, DQuat, DVec3};

/// Eigen decomposition of the symmetric `n x n` row-major matrix `a` by cyclic Jacobi
/// rotations. Returns `(eigenvalues, eigenvectors)` sorted by increasing eigenvalue; the
/// eigenvectors are the rows of the second vector (`n` rows of `n`), unit length.
pub fn sym_eigen(a: &[f64], n: usize) -> (Vec<f64>, Vec<Vec<f64>>) {
    let mut m = a.to_vec();
    let mut v = vec![0.0; n * n];
    for i in 0..n {
        v[i * n + i] = 1.0;
    }
    for _sweep in 0..100 {
        let off: f64 = (0..n)
            .flat_map(|i| (0..n).filter(move |&j| j != i).map(move |j| (i, j)))
            .map(|(i, j)| m[i * n + j] * m[i * n + j])
            .sum();
        let scale: f64 = (0..n).map(|i| m[i * n + i] * m[i * n + i]).sum::<f64>() + 1e-300;
        if off <= 1e-30 * scale {
            break;
        }
        for p in 0..n {
            for q in p + 1..n {
                let apq = m[p * n + q];
                if apq.abs() < 1e-300 {
                    continue;
                }
                let app = m[p * n + p];
                let aqq = m[q * n + q];
                let theta = (aqq - app) / (2.0 * apq);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let t = if theta == 0.0 { 1.0 } else { t };
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for k in 0..n {
                    let mkp = m[k * n + p];
                    let mkq = m[k * n + q];
                    m[k * n + p] = c * mkp - s * mkq;
                    m[k * n + q] = s * mkp + c * mkq;
                }
                for k in 0..n {
                    let mpk = m[p * n + k];
                    let mqk = m[q * n + k];
                    m[p * n + k] = c * mpk - s * mqk;
                    m[q * n + k] = s * mpk + c * mqk;
                }
                for k in 0..n {
                    let vkp = v[k * n + p];
                    let vkq = v[k * n + q];
                    v[k * n + p] = c * vkp - s * vkq;
                    v[k * n + q] = s * vkp + c * vkq;
                }
            }
        }
    }
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&i, &j| m[i * n + i].total_cmp(&m[j * n + j]));
    let values = order.iter().map(|&i| m[i * n + i]).collect();
    let vectors = order
        .iter()
        .map(|&i| (0..n).map(|k| v[k * n + i]).collect())
        .collect();
    (values, vectors)
}

/// The unit vector `x` minimising `|A x|` for the `rows x n` row-major matrix `a` (the right
/// singular vector of the smallest singular value), from the eigenvectors of `A^T A`.
pub fn null_vector(a: &[f64], rows: usize, n: usize) -> Vec<f64> {
    let mut ata = vec![0.0; n * n];
    for r in 0..rows {
        let row = &a[r * n..(r + 1) * n];
        for i in 0..n {
            if row[i] == 0.0 {
                continue;
            }
            for j in 0..n {
                ata[i * n + j] += row[i] * row[j];
            }
        }
    }
    let (_, vecs) = sym_eigen(&ata, n);
    vecs.into_iter().next().unwrap_or_default()
}

/// Solves `A x = b` for symmetric positive definite `A` (`n x n`, row-major) by Cholesky.
/// `None` if `A` is not (numerically) positive definite.
pub fn cholesky_solve(a: &[f64], b: &[f64], n: usize) -> Option<Vec<f64>> {
    let mut l = vec![0.0; n * n];
    for i in 0..n {
        for j in 0..=i {
            let mut s = a[i * n + j];
            for k in 0..j {
                s -= l[i * n + k] * l[j * n + k];
            }
            if i == j {
                if s <= 0.0 || !s.is_finite() {
                    return None;
                }
                l[i * n + i] = s.sqrt();
            } else {
                l[i * n + j] = s / l[j * n + j];
            }
        }
    }
    let mut y = vec![0.0; n];
    for i in 0..n {
        let mut s = b[i];
        for k in 0..i {
            s -= l[i * n + k] * y[k];
        }
        y[i] = s / l[i * n + i];
    }
    let mut x = vec![0.0; n];
    for i in (0..n).rev() {
        let mut s = y[i];
        for k in i + 1..n {
            s -= l[k * n + i] * x[k];
        }
        x[i] = s / l[i * n + i];
    }
    Some(x)
}

/// The rotation nearest to `m` (its orthogonal polar factor), by the Newton iteration
/// `R <- (R + R^-T) / 2`, with the sign fixed so the determinant is +1.
pub fn nearest_rotation(m: DMat3) -> DMat3 {
    let mut r = if m.determinant() < 0.0 { -m } else { m };
    for _ in 0..50 {
        let inv_t = r.inverse().transpose();
        let next = (r + inv_t) * 0.5;
        let diff = (next - r)
            .to_cols_array()
            .iter()
            .map(|v| v.abs())
            .sum::<f64>();
        r = next;
        if diff < 1e-14 {
            break;
        }
    }
    r
}

/// The rotation of a rotation vector (axis times angle in radians).
pub fn rotation_from_vector(v: DVec3) -> DMat3 {
    DMat3::from_quat(DQuat::from_scaled_axis(v))
}

/// The rotation vector of a rotation matrix.
pub fn vector_from_rotation(r: DMat3) -> DVec3 {
    DQuat::from_mat3(&nearest_rotation(r))
        .normalize()
        .to_scaled_axis()
}

/// Angle in degrees between two rotations.
pub fn rotation_angle_deg(a: DMat3, b: DMat3) -> f64 {
    let rel = a.transpose() * b;
    let c = ((rel.x_axis.x + rel.y_axis.y + rel.z_axis.z - 1.0) * 0.5).clamp(-1.0, 1.0);
    c.acos().to_degrees()
}

/// Options of [`levenberg_marquardt`].
#[derive(Clone, Copy, Debug)]
pub struct LmOptions {
    /// Most iterations (accepted or rejected steps).
    pub max_iterations: usize,
    /// Stop when the cost drops by less than this fraction in an accepted step.
    pub rel_tolerance: f64,
}

impl Default for LmOptions {
    fn default() -> Self {
        LmOptions {
            max_iterations: 100,
            rel_tolerance: 1e-12,
        }
    }
}

/// What [`levenberg_marquardt`] did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LmReport {
    /// Sum of squared residuals before.
    pub initial_cost: f64,
    /// Sum of squared residuals after.
    pub final_cost: f64,
    /// Iterations used.
    pub iterations: usize,
}

/// Minimises `sum r_i(p)^2` over `params` by Levenberg–Marquardt (Marquardt's diagonal
/// scaling) with a central-difference Jacobian. `residuals(p, out)` fills `out` (length
/// `n_residuals`); non-finite residuals make a step be rejected.
pub fn levenberg_marquardt(
    params: &mut [f64],
    n_residuals: usize,
    residuals: impl Fn(&[f64], &mut [f64]),
    opts: LmOptions,
) -> LmReport {
    let n = params.len();
    let mut r = vec![0.0; n_residuals];
    residuals(params, &mut r);
    let cost = |r: &[f64]| -> f64 {
        let c: f64 = r.iter().map(|v| v * v).sum();
        if c.is_finite() {
            c
        } else {
            f64::INFINITY
        }
    };
    let initial = cost(&r);
    let mut current = initial;
    let mut lambda = 1e-3;
    let mut jac = vec![0.0; n_residuals * n];
    let mut rp = vec![0.0; n_residuals];
    let mut rm = vec![0.0; n_residuals];
    let mut trial = params.to_vec();
    let mut iterations = 0;
    let mut need_jacobian = true;
    let mut jtj = vec![0.0; n * n];
    let mut jtr = vec![0.0; n];
    while iterations < opts.max_iterations && current > 0.0 && current.is_finite() {
        iterations += 1;
        if need_jacobian {
            for k in 0..n {
                let h = 1e-6 * params[k].abs().max(1e-3);
                trial.copy_from_slice(params);
                trial[k] = params[k] + h;
                residuals(&trial, &mut rp);
                trial[k] = params[k] - h;
                residuals(&trial, &mut rm);
                for i in 0..n_residuals {
                    jac[i * n + k] = (rp[i] - rm[i]) / (2.0 * h);
                }
            }
            jtj.iter_mut().for_each(|v| *v = 0.0);
            jtr.iter_mut().for_each(|v| *v = 0.0);
            for i in 0..n_residuals {
                let row = &jac[i * n..(i + 1) * n];
                for a in 0..n {
                    if row[a] == 0.0 {
                        continue;
                    }
                    jtr[a] += row[a] * r[i];
                    for b in a..n {
                        jtj[a * n + b] += row[a] * row[b];
                    }
                }
            }
            for a in 0..n {
                for b in 0..a {
                    jtj[a * n + b] = jtj[b * n + a];
                }
            }
            need_jacobian = false;
        }
        let mut damped = jtj.clone();
        for a in 0..n {
            damped[a * n + a] += lambda * jtj[a * n + a].max(1e-12);
        }
        let neg: Vec<f64> = jtr.iter().map(|v| -v).collect();
        let Some(delta) = cholesky_solve(&damped, &neg, n) else {
            lambda *= 10.0;
            if lambda > 1e16 {
                break;
            }
            continue;
        };
        for k in 0..n {
            trial[k] = params[k] + delta[k];
        }
        residuals(&trial, &mut rp);
        let c = cost(&rp);
        if c < current {
            let gain = (current - c) / current;
            params.copy_from_slice(&trial);
            r.copy_from_slice(&rp);
            current = c;
            lambda = (lambda * 0.3).max(1e-12);
            need_jacobian = true;
            if gain < opts.rel_tolerance {
                break;
            }
        } else {
            lambda *= 10.0;
            if lambda > 1e16 {
                break;
            }
        }
    }
    LmReport {
        initial_cost: initial,
        final_cost: current,
        iterations,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jacobi_recovers_known_eigenpairs() {
        // A = Q diag(1, 2, 5) Q^T with Q a known rotation.
        let q = rotation_from_vector(DVec3::new(0.3, -0.5, 0.8));
        let d = DMat3::from_diagonal(DVec3::new(1.0, 2.0, 5.0));
        let a = q * d * q.transpose();
        let rows = a.transpose().to_cols_array(); // row-major
        let (vals, vecs) = sym_eigen(&rows, 3);
        for (v, e) in vals.iter().zip([1.0, 2.0, 5.0]) {
            assert!((v - e).abs() < 1e-10, "{vals:?}");
        }
        let v0 = DVec3::from_slice(&vecs[0]);
        assert!((v0.dot(q.x_axis).abs() - 1.0).abs() < 1e-10);
    }

    #[test]
    fn cholesky_solves_and_refuses_indefinite() {
        let a = [4.0, 2.0, 2.0, 3.0];
        let x = cholesky_solve(&a, &[2.0, 1.0], 2).unwrap();
        assert!((4.0 * x[0] + 2.0 * x[1] - 2.0).abs() < 1e-12);
        assert!((2.0 * x[0] + 3.0 * x[1] - 1.0).abs() < 1e-12);
        assert!(cholesky_solve(&[1.0, 2.0, 2.0, 1.0], &[1.0, 1.0], 2).is_none());
    }

    #[test]
    fn polar_factor_is_the_rotation_of_a_perturbed_rotation() {
        let r = rotation_from_vector(DVec3::new(0.1, 0.2, -0.3));
        let m = r * 2.0 + DMat3::from_diagonal(DVec3::splat(1e-4));
        let n = nearest_rotation(m * 0.5);
        assert!(rotation_angle_deg(n, r) < 0.01);
        assert!((n.determinant() - 1.0).abs() < 1e-12);
        let v = vector_from_rotation(r);
        assert!((v - DVec3::new(0.1, 0.2, -0.3)).length() < 1e-12);
    }

    #[test]
    fn lm_fits_an_exponential_exactly() {
        // y = 2 exp(-0.7 x) + 0.5 sampled without noise; start far away.
        let xs: Vec<f64> = (0..20).map(|i| i as f64 * 0.25).collect();
        let ys: Vec<f64> = xs.iter().map(|x| 2.0 * (-0.7 * x).exp() + 0.5).collect();
        let mut p = [1.0, -0.1, 0.0];
        let rep = levenberg_marquardt(
            &mut p,
            xs.len(),
            |p, out| {
                for (i, x) in xs.iter().enumerate() {
                    out[i] = p[0] * (p[1] * x).exp() + p[2] - ys[i];
                }
            },
            LmOptions::default(),
        );
        assert!(rep.final_cost < 1e-16, "{rep:?}");
        assert!(
            (p[0] - 2.0).abs() < 1e-6 && (p[1] + 0.7).abs() < 1e-6 && (p[2] - 0.5).abs() < 1e-6
        );
    }
}
