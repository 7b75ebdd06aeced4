//! Small dense non-negative least squares (Lawson-Hanson active set) on normal
//! equations, and the monotone-decreasing reparametrisation used for NDFs (§4.1).

/// Solves `min |A x - b|^2, x >= 0` given `ata = A^T A` (row-major `n x n`) and
/// `atb = A^T b`. Returns `x`. Degenerate directions are handled by a tiny ridge.
pub fn nnls_normal(ata: &[f64], atb: &[f64], n: usize) -> Vec<f64> {
    debug_assert_eq!(ata.len(), n * n);
    let scale = (0..n)
        .map(|i| ata[i * n + i])
        .fold(0.0f64, f64::max)
        .max(1e-300);
    let ridge = 1e-10 * scale;
    let tol = 1e-12 * scale.max(atb.iter().fold(0.0f64, |m, v| m.max(v.abs())));
    let mut x = vec![0.0f64; n];
    let mut passive = vec![false; n];
    let grad = |x: &[f64]| -> Vec<f64> {
        (0..n)
            .map(|i| atb[i] - (0..n).map(|j| ata[i * n + j] * x[j]).sum::<f64>())
            .collect()
    };
    for _outer in 0..3 * n + 10 {
        let w = grad(&x);
        let cand = (0..n)
            .filter(|&j| !passive[j] && w[j] > tol)
            .max_by(|&a, &b| w[a].total_cmp(&w[b]));
        let Some(t) = cand else { break };
        passive[t] = true;
        for _inner in 0..3 * n + 10 {
            let idx: Vec<usize> = (0..n).filter(|&j| passive[j]).collect();
            let z_p = solve_spd_subset(ata, atb, n, &idx, ridge);
            let mut z = vec![0.0; n];
            for (k, &j) in idx.iter().enumerate() {
                z[j] = z_p[k];
            }
            if idx.iter().all(|&j| z[j] > 0.0) {
                x = z;
                break;
            }
            // Step from x towards z until the first passive variable hits zero.
            let mut alpha = 1.0f64;
            for &j in &idx {
                if z[j] <= 0.0 {
                    let a = x[j] / (x[j] - z[j]);
                    if a < alpha {
                        alpha = a;
                    }
                }
            }
            for j in 0..n {
                x[j] += alpha * (z[j] - x[j]);
            }
            for &j in &idx {
                if x[j] <= 1e-15 * scale.sqrt() {
                    x[j] = 0.0;
                    passive[j] = false;
                }
            }
        }
    }
    x
}

/// Cholesky solve of the sub-system of `ata` on `idx`.
fn solve_spd_subset(ata: &[f64], atb: &[f64], n: usize, idx: &[usize], ridge: f64) -> Vec<f64> {
    let m = idx.len();
    let mut l = vec![0.0f64; m * m];
    for a in 0..m {
        for b in 0..=a {
            let mut s = ata[idx[a] * n + idx[b]];
            if a == b {
                s += ridge;
            }
            for k in 0..b {
                s -= l[a * m + k] * l[b * m + k];
            }
            if a == b {
                l[a * m + a] = s.max(ridge).sqrt();
            } else {
                l[a * m + b] = s / l[b * m + b];
            }
        }
    }
    let mut y = vec![0.0f64; m];
    for a in 0..m {
        let mut s = atb[idx[a]];
        for k in 0..a {
            s -= l[a * m + k] * y[k];
        }
        y[a] = s / l[a * m + a];
    }
    let mut x = vec![0.0f64; m];
    for a in (0..m).rev() {
        let mut s = y[a];
        for k in a + 1..m {
            s -= l[k * m + a] * x[k];
        }
        x[a] = s / l[a * m + a];
    }
    x
}

/// Solves `min |A d - b|^2` subject to `d_0 >= d_1 >= ... >= d_{n-1} >= 0` (a
/// non-negative, monotonically decreasing table), given `ata` and `atb` of the
/// unconstrained problem. Writes `d = U c` with `U` the upper-triangular matrix of ones
/// and `c >= 0`, so the constraint becomes plain non-negativity.
pub fn nnls_monotone_decreasing(ata: &[f64], atb: &[f64], n: usize) -> Vec<f64> {
    // (A U)^T (A U) = U^T ata U; (A U)^T b = U^T atb. U[k][j] = 1 for j >= k.
    // (U^T M U)[a][b] = sum_{k <= a} sum_{l <= b} M[k][l]: 2D prefix sums.
    let mut pre = vec![0.0f64; n * n];
    for a in 0..n {
        for b in 0..n {
            let mut v = ata[a * n + b];
            if a > 0 {
                v += pre[(a - 1) * n + b];
            }
            if b > 0 {
                v += pre[a * n + b - 1];
            }
            if a > 0 && b > 0 {
                v -= pre[(a - 1) * n + b - 1];
            }
            pre[a * n + b] = v;
        }
    }
    let mut utb = vec![0.0f64; n];
    let mut acc = 0.0;
    for a in 0..n {
        acc += atb[a];
        utb[a] = acc;
    }
    let c = nnls_normal(&pre, &utb, n);
    // d_k = sum_{j >= k} c_j.
    let mut d = vec![0.0f64; n];
    let mut acc = 0.0;
    for k in (0..n).rev() {
        acc += c[k];
        d[k] = acc;
    }
    d
}

/// Accumulates `A^T A` and `A^T b` row by row.
#[derive(Clone, Debug)]
pub struct NormalEquations {
    pub n: usize,
    pub ata: Vec<f64>,
    pub atb: Vec<f64>,
    pub rows: usize,
}

impl NormalEquations {
    /// Empty equations for `n` unknowns.
    pub fn new(n: usize) -> Self {
        NormalEquations {
            n,
            ata: vec![0.0; n * n],
            atb: vec![0.0; n],
            rows: 0,
        }
    }

    /// Adds the row `a . x = b` with weight `w`.
    pub fn add_row(&mut self, a: &[f64], b: f64, w: f64) {
        let n = self.n;
        for i in 0..n {
            if a[i] == 0.0 {
                continue;
            }
            let wai = w * a[i];
            self.atb[i] += wai * b;
            for j in 0..n {
                self.ata[i * n + j] += wai * a[j];
            }
        }
        self.rows += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rng(seed: &mut u64) -> f64 {
        *seed ^= *seed << 13;
        *seed ^= *seed >> 7;
        *seed ^= *seed << 17;
        (*seed >> 11) as f64 / (1u64 << 53) as f64
    }

    #[test]
    fn nnls_recovers_a_nonnegative_solution_from_exact_data() {
        let mut seed = 99u64;
        let (m, n) = (60, 8);
        let a: Vec<f64> = (0..m * n).map(|_| rng(&mut seed)).collect();
        let x_true = [0.0, 2.0, 0.5, 0.0, 1.0, 3.0, 0.0, 0.25];
        let mut eq = NormalEquations::new(n);
        for r in 0..m {
            let row = &a[r * n..(r + 1) * n];
            let b: f64 = row.iter().zip(&x_true).map(|(p, q)| p * q).sum();
            eq.add_row(row, b, 1.0);
        }
        let x = nnls_normal(&eq.ata, &eq.atb, n);
        for (p, q) in x.iter().zip(&x_true) {
            assert!((p - q).abs() < 1e-6, "{x:?}");
        }
    }

    #[test]
    fn nnls_clamps_where_the_unconstrained_solution_is_negative() {
        // min (x0 - 1)^2 + (x1 + 2)^2 -> x = (1, 0).
        let ata = [1.0, 0.0, 0.0, 1.0];
        let atb = [1.0, -2.0];
        let x = nnls_normal(&ata, &atb, 2);
        assert!((x[0] - 1.0).abs() < 1e-9 && x[1] == 0.0, "{x:?}");
    }

    #[test]
    fn monotone_nnls_recovers_a_known_monotone_ndf_from_exact_data() {
        // A blurred-observation design (each row a smooth kernel over the 32 samples),
        // exact data from a decreasing table: the constrained solve must return it.
        let n = 32;
        let truth: Vec<f64> = (0..n)
            .map(|k| (-(k as f64 / 6.0).powi(2)).exp() * 5.0)
            .collect();
        let mut eq = NormalEquations::new(n);
        let mut seed = 5u64;
        for r in 0..200 {
            let c = rng(&mut seed) * n as f64;
            let w = 1.0 + 3.0 * rng(&mut seed);
            let row: Vec<f64> = (0..n)
                .map(|k| (-((k as f64 - c) / w).powi(2)).exp() * (1.0 + (r % 3) as f64))
                .collect();
            let b: f64 = row.iter().zip(&truth).map(|(p, q)| p * q).sum();
            eq.add_row(&row, b, 1.0);
        }
        let d = nnls_monotone_decreasing(&eq.ata, &eq.atb, n);
        for k in 0..n {
            assert!(
                (d[k] - truth[k]).abs() < 1e-4 * 5.0,
                "k={k}: {} vs {}",
                d[k],
                truth[k]
            );
        }
        for k in 1..n {
            assert!(d[k] <= d[k - 1] + 1e-12);
        }
    }

    #[test]
    fn monotone_nnls_projects_non_monotone_data() {
        // Identity design with a bump: the monotone fit is the isotonic regression
        // (pool adjacent violators): [3, 1, 2] -> [3, 1.5, 1.5].
        let ata = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
        let atb = [3.0, 1.0, 2.0];
        let d = nnls_monotone_decreasing(&ata, &atb, 3);
        assert!(
            (d[0] - 3.0).abs() < 1e-9 && (d[1] - 1.5).abs() < 1e-9 && (d[2] - 1.5).abs() < 1e-9
        );
    }
}
