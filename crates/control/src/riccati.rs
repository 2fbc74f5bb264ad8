//! Algebraic Riccati equations and LQR gains on `nalgebra`.
//!
//! - [`care`]: `Aᵀ X + X A − X B R⁻¹ Bᵀ X + Q = 0` by the scaled matrix sign function of
//!   the Hamiltonian (Roberts; Byers' determinant scaling), then a least-squares solve on
//!   its stable invariant subspace;
//! - [`dare`]: `X = Aᵀ X A − Aᵀ X B (R + Bᵀ X B)⁻¹ Bᵀ X A + Q` by the structure-preserving
//!   doubling algorithm (quadratic convergence, no eigen-decomposition);
//! - [`lqr`], [`dlqr`]: the optimal gains; [`c2d_zoh`]: exact zero-order-hold
//!   discretisation through the matrix exponential.
//!
//! Both solvers need (A, B) stabilizable and (A, Q) detectable, R positive definite; they
//! report [`RiccatiError`] rather than returning a wrong matrix.

use nalgebra::DMatrix;
use std::fmt;

/// Why a Riccati equation could not be solved.
#[derive(Debug, Clone, PartialEq)]
pub enum RiccatiError {
    /// Matrix shapes do not fit together.
    Dimension(String),
    /// A matrix that must be invertible is not (R, or an iterate).
    Singular(&'static str),
    /// The iteration did not converge (no stabilizing solution, or ill-conditioned).
    NotConverged,
    /// An input holds NaN or infinity.
    NotFinite,
}

impl fmt::Display for RiccatiError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            RiccatiError::Dimension(s) => write!(f, "dimension mismatch: {s}"),
            RiccatiError::Singular(s) => write!(f, "singular matrix: {s}"),
            RiccatiError::NotConverged => write!(f, "Riccati iteration did not converge"),
            RiccatiError::NotFinite => write!(f, "input matrix is not finite"),
        }
    }
}

impl std::error::Error for RiccatiError {}

fn check(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
) -> Result<(), RiccatiError> {
    let n = a.nrows();
    let m = b.ncols();
    if a.ncols() != n || b.nrows() != n || q.shape() != (n, n) || r.shape() != (m, m) {
        return Err(RiccatiError::Dimension(format!(
            "A {:?}, B {:?}, Q {:?}, R {:?}",
            a.shape(),
            b.shape(),
            q.shape(),
            r.shape()
        )));
    }
    if [a, b, q, r]
        .iter()
        .any(|x| x.iter().any(|v| !v.is_finite()))
    {
        return Err(RiccatiError::NotFinite);
    }
    Ok(())
}

fn symmetrize(x: DMatrix<f64>) -> DMatrix<f64> {
    (&x + x.transpose()) * 0.5
}

/// The stabilizing solution X of the continuous algebraic Riccati equation.
pub fn care(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
) -> Result<DMatrix<f64>, RiccatiError> {
    check(a, b, q, r)?;
    let n = a.nrows();
    let r_inv = r.clone().try_inverse().ok_or(RiccatiError::Singular("R"))?;
    let g = b * r_inv * b.transpose();
    let mut h = DMatrix::zeros(2 * n, 2 * n);
    h.view_mut((0, 0), (n, n)).copy_from(a);
    h.view_mut((0, n), (n, n)).copy_from(&(-&g));
    h.view_mut((n, 0), (n, n)).copy_from(&(-q));
    h.view_mut((n, n), (n, n)).copy_from(&(-a.transpose()));

    // Z ← (Z/c + c Z⁻¹)/2 converges to sign(H); c = |det Z|^(1/2n) speeds it up.
    let mut z = h;
    let mut converged = false;
    for _ in 0..100 {
        let lu = z.clone().lu();
        let z_inv = lu
            .try_inverse()
            .ok_or(RiccatiError::Singular("Hamiltonian"))?;
        let det = z.clone().lu().determinant().abs();
        let c = if det.is_finite() && det > 0.0 {
            det.powf(1.0 / (2 * n) as f64)
        } else {
            1.0
        };
        let next = (&z / c + z_inv * c) * 0.5;
        let delta = (&next - &z).norm();
        let scale = next.norm();
        z = next;
        if delta <= 1e-13 * scale {
            converged = true;
            break;
        }
    }
    if !converged {
        return Err(RiccatiError::NotConverged);
    }
    let id = DMatrix::<f64>::identity(n, n);
    let mut lhs = DMatrix::zeros(2 * n, n);
    lhs.view_mut((0, 0), (n, n))
        .copy_from(&z.view((0, n), (n, n)));
    lhs.view_mut((n, 0), (n, n))
        .copy_from(&(z.view((n, n), (n, n)) + &id));
    let mut rhs = DMatrix::zeros(2 * n, n);
    rhs.view_mut((0, 0), (n, n))
        .copy_from(&(-(z.view((0, 0), (n, n)) + &id)));
    rhs.view_mut((n, 0), (n, n))
        .copy_from(&(-z.view((n, 0), (n, n))));
    let x = lhs
        .svd(true, true)
        .solve(&rhs, 1e-14)
        .map_err(|_| RiccatiError::NotConverged)?;
    let x = symmetrize(x);
    if x.iter().any(|v| !v.is_finite()) {
        return Err(RiccatiError::NotConverged);
    }
    Ok(x)
}

/// The stabilizing solution X of the discrete algebraic Riccati equation.
pub fn dare(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
) -> Result<DMatrix<f64>, RiccatiError> {
    check(a, b, q, r)?;
    let n = a.nrows();
    let r_inv = r.clone().try_inverse().ok_or(RiccatiError::Singular("R"))?;
    let id = DMatrix::<f64>::identity(n, n);
    let mut ak = a.clone();
    let mut gk = b * r_inv * b.transpose();
    let mut hk = q.clone();
    for _ in 0..200 {
        let w = (&id + &gk * &hk)
            .try_inverse()
            .ok_or(RiccatiError::Singular("I + G H"))?;
        let w_a = &w * &ak;
        let a_next = &ak * &w_a;
        let g_next = &gk + &ak * &w * &gk * ak.transpose();
        let h_next = &hk + ak.transpose() * &hk * &w_a;
        let delta = (&h_next - &hk).norm();
        let scale = h_next.norm();
        ak = a_next;
        gk = symmetrize(g_next);
        hk = symmetrize(h_next);
        if !scale.is_finite() {
            return Err(RiccatiError::NotConverged);
        }
        if delta <= 1e-13 * scale {
            return Ok(hk);
        }
    }
    Err(RiccatiError::NotConverged)
}

/// Continuous LQR: `K = R⁻¹ Bᵀ X` with X from [`care`]; returns `(K, X)`.
pub fn lqr(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
) -> Result<(DMatrix<f64>, DMatrix<f64>), RiccatiError> {
    let x = care(a, b, q, r)?;
    let r_inv = r.clone().try_inverse().ok_or(RiccatiError::Singular("R"))?;
    Ok((r_inv * b.transpose() * &x, x))
}

/// Discrete LQR: `K = (R + Bᵀ X B)⁻¹ Bᵀ X A` with X from [`dare`]; returns `(K, X)`.
pub fn dlqr(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
) -> Result<(DMatrix<f64>, DMatrix<f64>), RiccatiError> {
    let x = dare(a, b, q, r)?;
    let s = (r + b.transpose() * &x * b)
        .try_inverse()
        .ok_or(RiccatiError::Singular("R + Bᵀ X B"))?;
    Ok((s * b.transpose() * &x * a, x))
}

/// Zero-order-hold discretisation of `ẋ = A x + B u` with period `dt_s`: returns
/// `(A_d, B_d)` from `exp([[A, B], [0, 0]] dt)`.
pub fn c2d_zoh(a: &DMatrix<f64>, b: &DMatrix<f64>, dt_s: f64) -> (DMatrix<f64>, DMatrix<f64>) {
    let n = a.nrows();
    let m = b.ncols();
    let mut aug = DMatrix::zeros(n + m, n + m);
    aug.view_mut((0, 0), (n, n)).copy_from(&(a * dt_s));
    aug.view_mut((0, n), (n, m)).copy_from(&(b * dt_s));
    let e = aug.exp();
    (
        e.view((0, 0), (n, n)).into_owned(),
        e.view((0, n), (n, m)).into_owned(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn double_integrator() -> (DMatrix<f64>, DMatrix<f64>) {
        (
            DMatrix::from_row_slice(2, 2, &[0.0, 1.0, 0.0, 0.0]),
            DMatrix::from_row_slice(2, 1, &[0.0, 1.0]),
        )
    }

    #[test]
    fn care_matches_the_double_integrators_closed_form() {
        // K = [sqrt(q1/r), sqrt(q2/r + 2 sqrt(q1/r))] for diag(q1, q2), r.
        let (a, b) = double_integrator();
        for (q1, q2, r) in [(100.0, 100.0, 0.01), (1.0, 3.0, 0.5), (4.0, 0.0, 1.0)] {
            let q = DMatrix::from_diagonal(&nalgebra::DVector::from_vec(vec![q1, q2]));
            let rm = DMatrix::from_element(1, 1, r);
            let (k, x) = lqr(&a, &b, &q, &rm).unwrap();
            let k0 = (q1 / r).sqrt();
            let k1 = (q2 / r + 2.0 * k0).sqrt();
            assert!((k[0] - k0).abs() < 1e-9 * k0, "{k}");
            assert!((k[1] - k1).abs() < 1e-9 * k1, "{k}");
            // residual of the CARE itself
            let res = a.transpose() * &x + &x * &a - &x * &b * b.transpose() * &x / r + &q;
            assert!(res.norm() < 1e-8 * x.norm(), "residual {}", res.norm());
        }
    }

    #[test]
    fn care_on_a_coupled_unstable_system_has_zero_residual_and_stabilizes() {
        let a = DMatrix::from_row_slice(3, 3, &[0.5, 1.0, 0.0, -0.3, 0.2, 2.0, 1.0, 0.0, -1.0]);
        let b = DMatrix::from_row_slice(3, 2, &[1.0, 0.0, 0.0, 0.5, 0.3, 1.0]);
        let q = DMatrix::identity(3, 3) * 2.0;
        let r = DMatrix::from_row_slice(2, 2, &[1.0, 0.1, 0.1, 0.5]);
        let (k, x) = lqr(&a, &b, &q, &r).unwrap();
        let rinv = r.clone().try_inverse().unwrap();
        let res = a.transpose() * &x + &x * &a - &x * &b * &rinv * b.transpose() * &x + &q;
        assert!(res.norm() < 1e-9, "residual {}", res.norm());
        let acl = &a - &b * &k;
        assert!(acl.complex_eigenvalues().iter().all(|l| l.re < 0.0));
    }

    #[test]
    fn dare_matches_a_scalar_closed_form() {
        // x = a² x − a² b² x² / (r + b² x) + q: solve the quadratic directly.
        let (a, b, q, r) = (1.2_f64, 0.7_f64, 2.0_f64, 0.3_f64);
        // b² x² + (r − a² r − q b²) x − q r = 0
        let (qa, qb, qc) = (b * b, r - a * a * r - q * b * b, -q * r);
        let x_exact = (-qb + (qb * qb - 4.0 * qa * qc).sqrt()) / (2.0 * qa);
        let m = |v: f64| DMatrix::from_element(1, 1, v);
        let x = dare(&m(a), &m(b), &m(q), &m(r)).unwrap();
        assert!((x[0] - x_exact).abs() < 1e-10 * x_exact);
    }

    #[test]
    fn dlqr_at_4_ms_matches_the_reference_gain() {
        // scipy/python-control: ZOH double integrator at dt = 4 ms, Q·dt, R·dt.
        let (a, b) = double_integrator();
        let dt = 0.004;
        let (ad, bd) = c2d_zoh(&a, &b, dt);
        assert!((ad[(0, 1)] - dt).abs() < 1e-15 && (bd[0] - dt * dt / 2.0).abs() < 1e-15);
        let q = DMatrix::identity(2, 2) * (100.0 * dt);
        let r = DMatrix::from_element(1, 1, 0.01 * dt);
        let (k, _) = dlqr(&ad, &bd, &q, &r).unwrap();
        assert!((k[0] - 81.8174).abs() < 1e-3, "{k}");
        assert!((k[1] - 82.8114).abs() < 1e-3, "{k}");
    }

    #[test]
    fn bad_inputs_are_errors_not_panics() {
        let (a, b) = double_integrator();
        let q = DMatrix::identity(2, 2);
        assert!(matches!(
            care(&a, &b, &q, &DMatrix::zeros(1, 1)),
            Err(RiccatiError::Singular(_))
        ));
        assert!(matches!(
            care(&a, &b, &DMatrix::identity(3, 3), &DMatrix::identity(1, 1)),
            Err(RiccatiError::Dimension(_))
        ));
        let mut qn = q.clone();
        qn[0] = f64::NAN;
        assert_eq!(
            dare(&a, &b, &qn, &DMatrix::identity(1, 1)),
            Err(RiccatiError::NotFinite)
        );
    }
}
