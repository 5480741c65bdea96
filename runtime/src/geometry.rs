//! Rotation helpers shared by the filter and the window builder (no_std, f64).
//!
//! Conventions (see `docs/contracts.md`):
//! - `R = R_B^W` maps body-frame vectors into the world frame W (gravity-aligned, z up).
//! - Rotation perturbations are **left**: `R <- Exp(dtheta) R`, with `dtheta` a world-frame
//!   rotation vector in radians.
//! - Yaw `psi = atan2(R[1,0], R[0,0])` (ZYX convention); `R_z(psi)` is the yaw-only rotation about
//!   world z.
//!
//! Functions: [`skew`], [`vee`], [`so3_exp`] / [`so3_log`] (matrix exponential and logarithm of
//! SO(3)), [`exp_quat`], [`right_jacobian`], [`yaw_of`], [`rz`], and [`yaw_jacobian_left`], the
//! derivative of the yaw with respect to a left perturbation.

use nalgebra::{Matrix3, Quaternion, RowVector3, UnitQuaternion, Vector3};

/// Scalar maths that works with and without `std` (through nalgebra's `libm` backend).
pub(crate) mod fm {
    use nalgebra::{ComplexField, RealField};
    #[inline]
    pub fn sin(x: f64) -> f64 {
        ComplexField::sin(x)
    }
    #[inline]
    pub fn cos(x: f64) -> f64 {
        ComplexField::cos(x)
    }
    #[inline]
    pub fn sqrt(x: f64) -> f64 {
        ComplexField::sqrt(x)
    }
    #[inline]
    pub fn atan2(y: f64, x: f64) -> f64 {
        RealField::atan2(y, x)
    }
    #[inline]
    pub fn ln(x: f64) -> f64 {
        ComplexField::ln(x)
    }
    #[inline]
    pub fn exp(x: f64) -> f64 {
        ComplexField::exp(x)
    }
    #[inline]
    pub fn tan(x: f64) -> f64 {
        ComplexField::tan(x)
    }
    #[inline]
    pub fn round(x: f64) -> f64 {
        ComplexField::round(x)
    }
}

/// Angles below this (radians) use Taylor series in [`so3_exp`], [`so3_log`] and
/// [`right_jacobian`].
const SMALL_ANGLE_RAD: f64 = 1e-6;

/// Skew-symmetric matrix `[v]x`, such that `[v]x w = v x w`.
pub fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Inverse of [`skew`]: the vector of a skew-symmetric matrix (the antisymmetric part of `m`).
pub fn vee(m: &Matrix3<f64>) -> Vector3<f64> {
    Vector3::new(m[(2, 1)] - m[(1, 2)], m[(0, 2)] - m[(2, 0)], m[(1, 0)] - m[(0, 1)]) * 0.5
}

/// SO(3) exponential: the rotation matrix of rotation vector `phi` (radians, axis times angle).
pub fn so3_exp(phi: &Vector3<f64>) -> Matrix3<f64> {
    let theta2 = phi.norm_squared();
    let k = skew(phi);
    let (a, b) = if theta2 < SMALL_ANGLE_RAD * SMALL_ANGLE_RAD {
        // sin(t)/t ~ 1 - t^2/6, (1 - cos t)/t^2 ~ 1/2 - t^2/24
        (1.0 - theta2 / 6.0, 0.5 - theta2 / 24.0)
    } else {
        let theta = fm::sqrt(theta2);
        (fm::sin(theta) / theta, (1.0 - fm::cos(theta)) / theta2)
    };
    Matrix3::identity() + k * a + k * k * b
}

/// SO(3) exponential as a unit quaternion (same rotation as [`so3_exp`]).
pub fn exp_quat(phi: &Vector3<f64>) -> UnitQuaternion<f64> {
    let theta2 = phi.norm_squared();
    let (w, s) = if theta2 < SMALL_ANGLE_RAD * SMALL_ANGLE_RAD {
        // cos(t/2) ~ 1 - t^2/8, sin(t/2)/t ~ 1/2 - t^2/48
        (1.0 - theta2 / 8.0, 0.5 - theta2 / 48.0)
    } else {
        let theta = fm::sqrt(theta2);
        (fm::cos(0.5 * theta), fm::sin(0.5 * theta) / theta)
    };
    UnitQuaternion::new_normalize(Quaternion::new(w, phi.x * s, phi.y * s, phi.z * s))
}

/// SO(3) logarithm: the rotation vector (radians) of a rotation matrix, angle in [0, pi].
///
/// Goes through a quaternion (Shepperd's method in nalgebra), so it stays accurate near pi where
/// the skew part of `r` vanishes. `r` must be a rotation matrix (orthonormal, det +1).
pub fn so3_log(r: &Matrix3<f64>) -> Vector3<f64> {
    let q = UnitQuaternion::from_matrix(r);
    quat_log(&q)
}

/// Rotation vector (radians) of a unit quaternion, angle in [0, pi].
pub fn quat_log(q: &UnitQuaternion<f64>) -> Vector3<f64> {
    let q = q.as_ref();
    // q and -q are the same rotation: pick w >= 0 so the angle is in [0, pi].
    let (w, v) = if q.w < 0.0 { (-q.w, -q.imag()) } else { (q.w, q.imag()) };
    let n = v.norm();
    if n < SMALL_ANGLE_RAD {
        // theta = 2 atan2(n, w) ~ 2 n / w (1 - n^2 / (3 w^2))
        v * (2.0 / w) * (1.0 - n * n / (3.0 * w * w))
    } else {
        v * (2.0 * fm::atan2(n, w) / n)
    }
}

/// Right Jacobian of SO(3): `Exp(phi + d) ~ Exp(phi) Exp(J_r(phi) d)` for small `d`.
///
/// `J_r(phi) = I - (1 - cos t)/t^2 [phi]x + (t - sin t)/t^3 [phi]x^2`, `t = |phi|`.
pub fn right_jacobian(phi: &Vector3<f64>) -> Matrix3<f64> {
    let theta2 = phi.norm_squared();
    let k = skew(phi);
    let (a, b) = if theta2 < SMALL_ANGLE_RAD * SMALL_ANGLE_RAD {
        (0.5 - theta2 / 24.0, 1.0 / 6.0 - theta2 / 120.0)
    } else {
        let theta = fm::sqrt(theta2);
        ((1.0 - fm::cos(theta)) / theta2, (theta - fm::sin(theta)) / (theta2 * theta))
    };
    Matrix3::identity() - k * a + k * k * b
}

/// Yaw of a rotation, radians in (-pi, pi]: `psi = atan2(R[1,0], R[0,0])` (ZYX convention).
pub fn yaw_of(r: &Matrix3<f64>) -> f64 {
    fm::atan2(r[(1, 0)], r[(0, 0)])
}

/// Yaw of a unit quaternion (same as [`yaw_of`] on its rotation matrix), radians.
pub fn yaw_of_quat(q: &UnitQuaternion<f64>) -> f64 {
    let (w, x, y, z) = (q.w, q.i, q.j, q.k);
    // R[1,0] = 2(xy + wz), R[0,0] = 1 - 2(y^2 + z^2)
    fm::atan2(2.0 * (x * y + w * z), 1.0 - 2.0 * (y * y + z * z))
}

/// Yaw-only rotation about world z by `psi` radians.
pub fn rz(psi: f64) -> Matrix3<f64> {
    let (s, c) = (fm::sin(psi), fm::cos(psi));
    Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}

/// Below this value of `R[0,0]^2 + R[1,0]^2` (= cos^2 pitch) the yaw is undefined (gimbal lock).
pub const YAW_DEGENERATE_COS2: f64 = 1e-10;

/// Yaw-extraction Jacobian for the **left** perturbation: `psi(Exp(d) R) ~ psi(R) + j d`.
///
/// Derivation: only the first column `c = R e_x` enters the yaw. Under `Exp(d) R ~ (I + [d]x) R`,
/// `c <- c + d x c`, so `dR00 = d_y c_z - d_z c_y` and `dR10 = d_z c_x - d_x c_z`. With
/// `psi = atan2(R10, R00)`, `dpsi = (R00 dR10 - R10 dR00) / (R00^2 + R10^2)`, giving
///
/// `j = [ -R00 R20, -R10 R20, R00^2 + R10^2 ] / (R00^2 + R10^2)`.
///
/// For `R = R_z(psi) R_y(pitch) R_x(roll)` this equals `[cos psi tan pitch, sin psi tan pitch, 1]`.
/// Returns `None` at gimbal lock (pitch = +-90 deg), where the yaw has no derivative.
pub fn yaw_jacobian_left(r: &Matrix3<f64>) -> Option<RowVector3<f64>> {
    let (r00, r10, r20) = (r[(0, 0)], r[(1, 0)], r[(2, 0)]);
    let d = r00 * r00 + r10 * r10;
    if d.is_nan() || d <= YAW_DEGENERATE_COS2 {
        return None;
    }
    Some(RowVector3::new(-r00 * r20 / d, -r10 * r20 / d, 1.0))
}

/// Wraps an angle to (-pi, pi].
pub fn wrap_pi(a: f64) -> f64 {
    fm::atan2(fm::sin(a), fm::cos(a))
}

#[cfg(test)]
#[allow(clippy::panic, clippy::unwrap_used)]
mod tests {
    use super::*;

    fn rot(roll: f64, pitch: f64, yaw: f64) -> Matrix3<f64> {
        *UnitQuaternion::from_euler_angles(roll, pitch, yaw).to_rotation_matrix().matrix()
    }

    fn max_abs(m: &Matrix3<f64>) -> f64 {
        m.iter().fold(0.0_f64, |a, v| a.max(v.abs()))
    }

    const PHIS: [[f64; 3]; 6] =
        [[0.0, 0.0, 0.0], [1e-9, -2e-9, 3e-9], [0.3, -0.2, 0.1], [1.0, 2.0, -0.5], [0.0, 0.0, 3.1], [2.0, -1.0, 1.5]];

    #[test]
    fn skew_and_vee_are_inverse_and_give_cross_product() {
        let v = Vector3::new(0.3, -1.2, 2.5);
        let w = Vector3::new(-0.7, 0.4, 1.1);
        assert!((skew(&v) * w - v.cross(&w)).norm() < 1e-15);
        assert!((vee(&skew(&v)) - v).norm() < 1e-15);
    }

    #[test]
    fn exp_matches_nalgebra_and_log_inverts_it() {
        for p in PHIS {
            let phi = Vector3::from(p);
            let r = so3_exp(&phi);
            let reference = *nalgebra::Rotation3::new(phi).matrix();
            assert!(max_abs(&(r - reference)) < 1e-14, "exp mismatch for {phi:?}");
            assert!(max_abs(&(r.transpose() * r - Matrix3::identity())) < 1e-14);
            assert!((so3_log(&r) - phi).norm() < 1e-12, "log(exp) for {phi:?}");
            let q = exp_quat(&phi);
            assert!(max_abs(&(q.to_rotation_matrix().matrix() - r)) < 1e-14);
            assert!((quat_log(&q) - phi).norm() < 1e-12);
        }
    }

    #[test]
    fn log_is_accurate_near_pi() {
        let axis = Vector3::new(1.0, 2.0, -2.0).normalize();
        let phi = axis * (core::f64::consts::PI - 1e-7);
        let back = so3_log(&so3_exp(&phi));
        assert!((back - phi).norm() < 1e-6, "{back:?} vs {phi:?}");
    }

    #[test]
    fn right_jacobian_matches_finite_differences() {
        let eps = 1e-6;
        for p in PHIS {
            let phi = Vector3::from(p);
            let jr = right_jacobian(&phi);
            let r0_inv = so3_exp(&phi).transpose();
            for k in 0..3 {
                let mut d = Vector3::zeros();
                d[k] = eps;
                // Exp(phi)^T Exp(phi + d) = Exp(J_r d)
                let col = so3_log(&(r0_inv * so3_exp(&(phi + d)))) / eps;
                assert!((col - jr.column(k)).norm() < 1e-5, "J_r column {k} for {phi:?}: {col:?}");
            }
        }
    }

    #[test]
    fn yaw_and_rz_roundtrip() {
        for &(roll, pitch, yaw) in &[(0.1, -0.2, 0.3), (0.0, 0.0, -3.0), (-0.4, 0.7, 2.9)] {
            let r = rot(roll, pitch, yaw);
            assert!((yaw_of(&r) - yaw).abs() < 1e-12);
            assert!((yaw_of_quat(&UnitQuaternion::from_matrix(&r)) - yaw).abs() < 1e-12);
            // Removing the yaw leaves a rotation with zero yaw.
            assert!(yaw_of(&(rz(yaw).transpose() * r)).abs() < 1e-12);
        }
        assert!(max_abs(&(rz(0.7) - rot(0.0, 0.0, 0.7))) < 1e-15);
    }

    #[test]
    fn yaw_jacobian_matches_finite_differences_and_closed_form() {
        let eps = 1e-7;
        for &(roll, pitch, yaw) in &[(0.1, -0.2, 0.3), (0.5, 1.2, -2.0), (-1.0, -0.9, 3.0), (0.0, 0.0, 0.0)] {
            let r = rot(roll, pitch, yaw);
            let j = yaw_jacobian_left(&r).unwrap_or_else(|| panic!("degenerate at pitch {pitch}"));
            for k in 0..3 {
                let mut d = Vector3::zeros();
                d[k] = eps;
                let plus = yaw_of(&(so3_exp(&d) * r));
                let minus = yaw_of(&(so3_exp(&(-d)) * r));
                let fd = wrap_pi(plus - minus) / (2.0 * eps);
                assert!((fd - j[k]).abs() < 1e-6, "j_psi[{k}] = {} vs fd {fd} at rpy ({roll},{pitch},{yaw})", j[k]);
            }
            // The paper's yaw-pitch-roll form holds for this convention.
            let t = fm::sin(pitch) / fm::cos(pitch);
            let closed = RowVector3::new(fm::cos(yaw) * t, fm::sin(yaw) * t, 1.0);
            assert!((closed - j).norm() < 1e-9);
        }
        assert!(yaw_jacobian_left(&rot(0.2, core::f64::consts::FRAC_PI_2, 0.1)).is_none());
    }
}
