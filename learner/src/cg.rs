//! Conjugate gradient for symmetric positive-definite systems given only matrix-vector products.

/// Result of [`conjugate_gradient`].
#[derive(Clone, Debug, PartialEq)]
pub struct CgSolution {
    pub x: Vec<f64>,
    pub iterations: usize,
    /// ‖b − A x‖² at exit (as tracked by the recursion).
    pub residual_sq: f64,
    /// xᵀ A x from the recursion: x = Σ αᵢ pᵢ over A-conjugate directions, so
    /// xᵀ A x = Σ αᵢ² pᵢᵀ A pᵢ = Σ αᵢ ‖rᵢ‖², with no product by A beyond those CG made.
    pub x_a_x: f64,
}

/// Solves `A x = b` with at most `iters` iterations, stopping early when ‖r‖² < `residual_tol`.
/// `a_times` computes `A v`; A must be symmetric positive definite.
pub fn conjugate_gradient(
    mut a_times: impl FnMut(&[f64]) -> Vec<f64>,
    b: &[f64],
    iters: usize,
    residual_tol: f64,
) -> CgSolution {
    let n = b.len();
    let mut x = vec![0.0; n];
    let mut r = b.to_vec();
    let mut p = b.to_vec();
    let mut rr = dot(&r, &r);
    let mut x_a_x = 0.0;
    let mut done = 0;
    for _ in 0..iters {
        if rr < residual_tol {
            break;
        }
        let ap = a_times(&p);
        let pap = dot(&p, &ap);
        if pap.is_nan() || pap <= 0.0 {
            // Not positive definite along p (or NaN): stop with what we have.
            break;
        }
        let alpha = rr / pap;
        x_a_x += alpha * rr;
        for i in 0..n {
            x[i] += alpha * p[i];
            r[i] -= alpha * ap[i];
        }
        let rr_new = dot(&r, &r);
        let beta = rr_new / rr;
        for i in 0..n {
            p[i] = r[i] + beta * p[i];
        }
        rr = rr_new;
        done += 1;
    }
    CgSolution {
        x,
        iterations: done,
        residual_sq: rr,
        x_a_x,
    }
}

pub fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use magail_sim::rng::Rng;

    fn random_spd(n: usize, rng: &mut Rng) -> Vec<Vec<f64>> {
        // A = Mᵀ M + n I is symmetric positive definite.
        let m: Vec<Vec<f64>> = (0..n)
            .map(|_| (0..n).map(|_| rng.normal_uncached()).collect())
            .collect();
        (0..n)
            .map(|i| {
                (0..n)
                    .map(|j| {
                        (0..n).map(|k| m[k][i] * m[k][j]).sum::<f64>()
                            + if i == j { n as f64 } else { 0.0 }
                    })
                    .collect()
            })
            .collect()
    }

    #[test]
    fn solves_a_random_spd_system() {
        let mut rng = Rng::new(3);
        let n = 12;
        let a = random_spd(n, &mut rng);
        let b: Vec<f64> = (0..n).map(|_| rng.normal_uncached()).collect();
        let mul = |v: &[f64]| a.iter().map(|row| dot(row, v)).collect::<Vec<_>>();
        let sol = conjugate_gradient(mul, &b, n, 1e-20);
        let ax = mul(&sol.x);
        let err = ax
            .iter()
            .zip(&b)
            .map(|(p, q)| (p - q).abs())
            .fold(0.0, f64::max);
        assert!(err < 1e-9, "max |Ax - b| = {err}");
        assert!(sol.iterations <= n);
    }

    #[test]
    fn ten_iterations_reduce_the_residual_on_a_larger_system() {
        let mut rng = Rng::new(4);
        let n = 60;
        let a = random_spd(n, &mut rng);
        let b: Vec<f64> = (0..n).map(|_| rng.normal_uncached()).collect();
        let mul = |v: &[f64]| a.iter().map(|row| dot(row, v)).collect::<Vec<_>>();
        let sol = conjugate_gradient(mul, &b, 10, 1e-10);
        assert_eq!(sol.iterations, 10);
        // Truncated after 10 of 60 iterations, the recursion's xᵀAx still equals the product.
        let explicit = dot(&sol.x, &mul(&sol.x));
        assert!(
            (sol.x_a_x - explicit).abs() < 1e-10 * explicit,
            "recursion {} vs explicit {explicit}",
            sol.x_a_x
        );
        assert!(
            sol.residual_sq < 1e-3 * dot(&b, &b),
            "residual {}",
            sol.residual_sq
        );
    }

    #[test]
    fn diagonal_system_closed_form() {
        let d = [1.0, 2.0, 4.0];
        let sol = conjugate_gradient(
            |v| v.iter().zip(&d).map(|(x, k)| x * k).collect(),
            &[1.0, 1.0, 1.0],
            10,
            1e-30,
        );
        for (x, k) in sol.x.iter().zip(&d) {
            assert!((x - 1.0 / k).abs() < 1e-12);
        }
    }
}
