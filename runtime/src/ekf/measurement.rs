//! The segment-level velocity-consistency measurement (paper Sec. 3.2 and appendix).
//!
//! For a segment bounded by clones `i` (start) and `j` (end):
//!
//! ```text
//! z_ij  = sum_t alpha_t v_t^{L_i}                      (network velocities in clone i's yaw frame)
//! N_ij  = Lambda_c (sum_t alpha_t^2 diag(s_t^{L_i})) Lambda_c + N_0
//! h_ij  = R_{z,i}^T (p_j - p_i) / dt_ij,   R_{z,i} = R_z(psi(R_i)),  dt_ij = t_j - t_i
//! r_ij  = z_ij - h_ij
//! H_p_i = -R_{z,i}^T / dt_ij,   H_p_j = R_{z,i}^T / dt_ij
//! H_theta_i = [h_ij]x e_z j_psi(R_i)                   (1 x 3 yaw-extraction Jacobian, left perturbation)
//! ```
//!
//! All other blocks of `H_ij` are zero: the current state and clone j's attitude do not enter.
//! The prediction is invariant to a global yaw rotation `R_psi` applied to positions and attitudes:
//! `(R_psi R_z,i)^T R_psi (p_j - p_i) = R_z,i^T (p_j - p_i)`, so the update never observes absolute
//! heading.
//!
//! Frame helpers: the network predicts in the window frame `L0` (yaw `psi0` of the window's first
//! sample removed); [`l0_to_li`] re-expresses a velocity in `L_i` (yaw of clone i):
//! `v^{L_i} = R_z(psi_i)^T R_z(psi0) v^{L0} = R_z(psi0 - psi_i) v^{L0}`.

use core::ops::Range;

use nalgebra::{Cholesky, Matrix3, Vector3};

use super::EkfError;
use crate::geometry::{fm, rz, skew, yaw_jacobian_left, yaw_of};

/// Prediction and Jacobian blocks of one segment measurement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SegmentModel {
    /// Predicted average velocity in `L_i`, m/s.
    pub h_mps: Vector3<f64>,
    /// Jacobian with respect to clone i's attitude error (left perturbation, rad).
    pub h_theta_i: Matrix3<f64>,
    /// Jacobian with respect to clone i's position error (m).
    pub h_p_i: Matrix3<f64>,
    /// Jacobian with respect to clone j's position error (m).
    pub h_p_j: Matrix3<f64>,
}

/// Prediction `h_ij` and its Jacobian for clone i attitude `r_i` (R_B^W), positions `p_i_m`,
/// `p_j_m` (world, m) and segment length `dt_s` (> 0).
///
/// Returns `None` when clone i's yaw is undefined (pitch at +-90 deg) or `dt_s` is not positive.
pub fn segment_model(
    r_i: &Matrix3<f64>,
    p_i_m: &Vector3<f64>,
    p_j_m: &Vector3<f64>,
    dt_s: f64,
) -> Option<SegmentModel> {
    segment_model_fej(r_i, p_i_m, p_j_m, p_i_m, p_j_m, dt_s)
}

/// [`segment_model`] with first-estimate Jacobians: the prediction `h_mps` uses the current
/// positions, the yaw block `H_theta_i = [R_{z,i}^T (p_j_fe - p_i_fe) / dt]x e_z j_psi` the clone
/// positions as first estimated (when cloned). Then `H N = 0` holds for the global-yaw direction
/// `N` the covariance actually carries (`dtheta = e_z`, `dp_n = e_z x p_n_fe`), so the update does
/// not gain spurious information about absolute heading (see the module docs of [`super`]).
pub fn segment_model_fej(
    r_i: &Matrix3<f64>,
    p_i_m: &Vector3<f64>,
    p_j_m: &Vector3<f64>,
    p_i_fe_m: &Vector3<f64>,
    p_j_fe_m: &Vector3<f64>,
    dt_s: f64,
) -> Option<SegmentModel> {
    if dt_s.is_nan() || dt_s <= 0.0 {
        return None;
    }
    let j_psi = yaw_jacobian_left(r_i)?;
    let rz_t = rz(yaw_of(r_i)).transpose();
    let h = rz_t * (p_j_m - p_i_m) / dt_s;
    let h_lin = rz_t * (p_j_fe_m - p_i_fe_m) / dt_s;
    // d(R_z(psi)^T q)/dpsi = [R_z^T q]x e_z
    let dh_dpsi = skew(&h_lin) * Vector3::z();
    Some(SegmentModel { h_mps: h, h_theta_i: dh_dpsi * j_psi, h_p_i: -rz_t / dt_s, h_p_j: rz_t / dt_s })
}

/// Diagonal of `N_ij = Lambda (diag(var)) Lambda + N_0`, (m/s)^2.
pub fn segment_noise(var_li_mps2: &Vector3<f64>, lambda: &[f64; 3], n0_mps2: &[f64; 3]) -> Vector3<f64> {
    Vector3::new(
        lambda[0] * lambda[0] * var_li_mps2.x + n0_mps2[0],
        lambda[1] * lambda[1] * var_li_mps2.y + n0_mps2[1],
        lambda[2] * lambda[2] * var_li_mps2.z + n0_mps2[2],
    )
}

/// Robust gating by noise inflation: the smallest factor `f` in `[1, max_factor]` for which the
/// innovation `r` with covariance `S(f) = HPH^T + f diag(n)` has a normalised innovation squared
/// `r^T S(f)^-1 r` at or below `gate`, with that `S(f)`. `None` when even `max_factor` leaves it
/// above the gate (or `S` is not positive definite).
///
/// `hph` is the filter's share of the innovation covariance ((m/s)^2), `n_diag` the measurement
/// noise diagonal ((m/s)^2). The NIS decreases monotonically in `f` (S grows in the positive
/// semi-definite order), so a bisection on `ln f` finds `f` to a relative 1e-6 in 48 steps of a
/// 3x3 Cholesky factorisation; no allocation.
pub fn inflate_to_gate(
    hph: &Matrix3<f64>,
    n_diag: &Vector3<f64>,
    r: &Vector3<f64>,
    gate: f64,
    max_factor: f64,
) -> Option<(f64, Matrix3<f64>)> {
    let nis_at = |f: f64| -> Option<(f64, Matrix3<f64>)> {
        let s = hph + Matrix3::from_diagonal(&(n_diag * f));
        let chol = Cholesky::new(s)?;
        let nis = r.dot(&chol.solve(r));
        nis.is_finite().then_some((nis, s))
    };
    if !(max_factor.is_finite() && max_factor >= 1.0 && gate > 0.0) {
        return None;
    }
    let (nis1, s1) = nis_at(1.0)?;
    if nis1 <= gate {
        return Some((1.0, s1));
    }
    let (nis_max, s_max) = nis_at(max_factor)?;
    if nis_max > gate {
        return None;
    }
    // Invariant: NIS(exp(lo)) > gate >= NIS(exp(hi)).
    let (mut lo, mut hi, mut s_hi) = (0.0_f64, fm::ln(max_factor), s_max);
    for _ in 0..48 {
        let mid = 0.5 * (lo + hi);
        let (nis, s) = nis_at(fm::exp(mid))?;
        if nis > gate {
            lo = mid;
        } else {
            hi = mid;
            s_hi = s;
        }
        if hi - lo < 1e-6 {
            break;
        }
    }
    Some((fm::exp(hi), s_hi))
}

/// Re-expresses a velocity from the window frame `L0` (yaw `psi0_rad`) in clone i's frame `L_i`
/// (yaw `psi_i_rad`), m/s.
pub fn l0_to_li(v_l0_mps: &Vector3<f64>, psi0_rad: f64, psi_i_rad: f64) -> Vector3<f64> {
    rz(psi0_rad - psi_i_rad) * v_l0_mps
}

/// Re-expresses a diagonal velocity variance from `L0` in `L_i`: the diagonal of
/// `R diag(var) R^T` with `R = R_z(psi0 - psi_i)` ((m/s)^2). The measurement model keeps `N_ij`
/// diagonal (as the paper does), so the off-diagonal terms of the rotated covariance (small when
/// the two yaws are close) are dropped.
pub fn var_l0_to_li(var_l0_mps2: &Vector3<f64>, psi0_rad: f64, psi_i_rad: f64) -> Vector3<f64> {
    let d = psi0_rad - psi_i_rad;
    let (s, c) = (fm::sin(d), fm::cos(d));
    Vector3::new(
        c * c * var_l0_mps2.x + s * s * var_l0_mps2.y,
        s * s * var_l0_mps2.x + c * c * var_l0_mps2.y,
        var_l0_mps2.z,
    )
}

/// Uniform segment aggregation (`alpha_t = 1/n`) of dense network outputs in `L0`.
///
/// `vel_l0` and `var_l0` are time-major `[T, 3]` flattened (the `vel_l0`/`var_l0` graph outputs),
/// `samples` the segment's sample indices within the window. Returns
/// `(sum alpha v_t, sum alpha^2 s_t)`, both in `L0`: the velocity in m/s and the aggregated
/// variance in (m/s)^2 (before `Lambda_c` and `N_0`).
pub fn aggregate_uniform(
    vel_l0: &[f32],
    var_l0: &[f32],
    samples: Range<usize>,
) -> Result<(Vector3<f64>, Vector3<f64>), EkfError> {
    let n = samples.end.saturating_sub(samples.start);
    let end = samples.end.saturating_mul(3);
    if n == 0 || end > vel_l0.len() || end > var_l0.len() {
        return Err(EkfError::BadAggregation {
            start: samples.start,
            end: samples.end,
            len: vel_l0.len().min(var_l0.len()) / 3,
        });
    }
    let alpha = 1.0 / n as f64;
    let mut z = Vector3::zeros();
    let mut v = Vector3::zeros();
    for t in samples {
        for a in 0..3 {
            z[a] += f64::from(vel_l0[3 * t + a]);
            v[a] += f64::from(var_l0[3 * t + a]);
        }
    }
    Ok((z * alpha, v * (alpha * alpha)))
}
