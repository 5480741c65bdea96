//! Accuracy metrics of an estimated trajectory against ground truth (definitions in the README).
//!
//! Both trajectories are sampled at the same timestamps (the IMU's).
//! - **ATE** (m): RMSE of 3-D position after aligning the start pose: the estimate is rotated
//!   about z by the yaw difference at the first sample and translated so its first position
//!   equals ground truth's. No other alignment (no Umeyama fit), so drift is not hidden.
//! - **RTE-10s** (m): for windows starting every 100 samples, the estimated 10 s displacement is
//!   rotated by R_z(psi_gt - psi_est) at the window start (removing the yaw error accumulated
//!   until then) and compared with ground truth's; RMSE over windows.
//! - **z-drift** (m): absolute height error at the last sample after the start alignment.
//! - **Tilt RMS** (deg): RMS over samples of the angle between the world z axis seen from the
//!   body by the estimate and by ground truth (`R_est^T z` against `R_gt^T z`): the roll and pitch
//!   error, which no yaw alignment changes. Every degree of it leaks 0.17 m/s^2 of gravity into the
//!   horizontal acceleration the filter integrates and into the L0 window the network reads.
//! - **Heading RMS** (deg): RMS over samples of the rotation about world z of the attitude error
//!   `R_gt R_est^T` (its twist about z), relative to its value at the first sample (the same start
//!   alignment as the ATE's).
//! - **Position consistency** ([`position_consistency`]): with `e` the start-aligned position error
//!   and `P` the filter's position covariance turned by the same alignment, the share of samples
//!   with `|e| <= 3 sqrt(trace P)` ("within 3 sigma"), and the position ANEES, the mean over
//!   samples of the NEES `e^T P^-1 e` (3 degrees of freedom: 3 for a consistent filter, larger
//!   for an overconfident one).
//! - **Velocity against a reference** ([`velocity_against_reference`]): for a run without ground
//!   truth whose recording holds a velocity reference (`reference.csv` of `mosaic serve --record`
//!   with online adaptation), the estimate's velocity at each sample against the reference's,
//!   interpolated linearly: the RMS of the horizontal speed error and of the vertical velocity
//!   error (neither depends on the yaw between the two world frames), and of the horizontal
//!   velocity error after the one rotation about z that fits all pairs (least squares).

use nalgebra::{Cholesky, Matrix3, Rotation3, UnitQuaternion, Vector3};

use crate::adapt::{RefSample, ReferenceTrack};
use crate::sequence::GtState;

/// One estimated pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrajPoint {
    pub t_ns: i64,
    /// Position, world frame, m.
    pub p_w_m: Vector3<f64>,
    /// Attitude R_B^W.
    pub q_wb: UnitQuaternion<f64>,
}

/// Metrics of one trajectory.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Metrics {
    pub ate_m: f64,
    /// `None` when the sequence is shorter than 10 s.
    pub rte_10s_m: Option<f64>,
    pub z_drift_m: f64,
    pub path_length_m: f64,
    /// RMS roll-and-pitch error, degrees (module doc).
    pub tilt_rms_deg: f64,
    /// RMS heading error after the start alignment, degrees (module doc).
    pub heading_rms_deg: f64,
}

pub use crate::geometry::yaw_of_quat as yaw;

fn rz(psi: f64) -> Rotation3<f64> {
    Rotation3::from_matrix_unchecked(crate::geometry::rz(psi))
}

/// The rotation of the start alignment: about z by ground truth's yaw minus the estimate's at the
/// first sample (identity without samples).
fn start_rotation(est: &[TrajPoint], gt: &[GtState]) -> Rotation3<f64> {
    match (est.first(), gt.first()) {
        (Some(e0), Some(g0)) => rz(yaw(&g0.q_wb) - yaw(&e0.q_wb)),
        _ => Rotation3::identity(),
    }
}

/// Aligns the estimate's start pose (position and yaw) onto ground truth's.
pub fn align_start(est: &[TrajPoint], gt: &[GtState]) -> Vec<TrajPoint> {
    let (Some(e0), Some(g0)) = (est.first(), gt.first()) else { return est.to_vec() };
    let r = start_rotation(est, gt);
    let rq = UnitQuaternion::from_rotation_matrix(&r);
    est.iter()
        .map(|e| TrajPoint { t_ns: e.t_ns, p_w_m: g0.p_w_m + r * (e.p_w_m - e0.p_w_m), q_wb: rq * e.q_wb })
        .collect()
}

/// Path length of the ground truth, m.
pub fn path_length(gt: &[GtState]) -> f64 {
    gt.windows(2).map(|w| (w[1].p_w_m - w[0].p_w_m).norm()).sum()
}

/// Computes every metric. `est` and `gt` must have the same timestamps; the shorter length is used.
pub fn compute(est: &[TrajPoint], gt: &[GtState], rate_hz: f64) -> Metrics {
    let n = est.len().min(gt.len());
    let (est, gt) = (&est[..n], &gt[..n]);
    let al = align_start(est, gt);
    let ate = if n == 0 {
        f64::NAN
    } else {
        (al.iter().zip(gt).map(|(e, g)| (e.p_w_m - g.p_w_m).norm_squared()).sum::<f64>() / n as f64).sqrt()
    };
    let rte = rte(&al, gt, (10.0 * rate_hz).round() as usize, 100);
    let z_drift = match (al.last(), gt.last()) {
        (Some(e), Some(g)) => (e.p_w_m.z - g.p_w_m.z).abs(),
        _ => f64::NAN,
    };
    let (tilt, heading) = attitude_rms_deg(&al, gt);
    Metrics {
        ate_m: ate,
        rte_10s_m: rte,
        z_drift_m: z_drift,
        path_length_m: path_length(gt),
        tilt_rms_deg: tilt,
        heading_rms_deg: heading,
    }
}

/// Angle (rad, 0..pi) between the world z axis seen from the body by `q_est` and by `q_gt`, both
/// R_B^W: the tilt (roll and pitch) part of the attitude error.
pub fn tilt_error_rad(q_est: &UnitQuaternion<f64>, q_gt: &UnitQuaternion<f64>) -> f64 {
    let z = Vector3::z();
    let (a, b) = (q_est.inverse() * z, q_gt.inverse() * z);
    a.cross(&b).norm().atan2(a.dot(&b)) // well conditioned at small angles, unlike acos
}

/// Rotation about world z (rad, -pi..pi) of the attitude error R_gt R_est^T, both R_B^W: the
/// twist of its swing-twist decomposition about z. Unlike the difference of Euler yaws it stays
/// defined for a device pitched through 90 degrees (a hand-held phone, a foot at toe-off); it is
/// undefined only for an error that tilts by 180 degrees, where it returns 0.
pub fn heading_error_rad(q_est: &UnitQuaternion<f64>, q_gt: &UnitQuaternion<f64>) -> f64 {
    let e = (q_gt * q_est.inverse()).into_inner();
    if e.w.abs() < 1e-12 && e.k.abs() < 1e-12 {
        return 0.0;
    }
    crate::geometry::wrap_pi(2.0 * e.k.atan2(e.w))
}

/// (tilt RMS, heading RMS) in degrees over paired samples (module doc); NaN when empty.
fn attitude_rms_deg(est: &[TrajPoint], gt: &[GtState]) -> (f64, f64) {
    let n = est.len().min(gt.len());
    let (Some(e0), Some(g0)) = (est.first(), gt.first()) else { return (f64::NAN, f64::NAN) };
    let h0 = heading_error_rad(&e0.q_wb, &g0.q_wb);
    let (mut tilt2, mut head2) = (0.0, 0.0);
    for (e, g) in est.iter().zip(gt) {
        tilt2 += tilt_error_rad(&e.q_wb, &g.q_wb).powi(2);
        head2 += crate::geometry::wrap_pi(heading_error_rad(&e.q_wb, &g.q_wb) - h0).powi(2);
    }
    ((tilt2 / n as f64).sqrt().to_degrees(), (head2 / n as f64).sqrt().to_degrees())
}

/// How well the filter's position covariance covers its position error (module doc).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Consistency {
    /// Share of samples with `|e| <= 3 sqrt(trace P)`.
    pub within_3sigma: f64,
    /// Mean position NEES `e^T P^-1 e` over the samples whose `P` is positive definite (3 for a
    /// consistent filter).
    pub anees: f64,
    /// Samples whose `P` was not positive definite (left out of the ANEES).
    pub singular: usize,
}

/// One sample's start-aligned position error with the filter's own uncertainty of it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PositionError {
    pub t_ns: i64,
    /// Estimate minus ground truth after the start alignment, ground truth's world frame, m.
    pub err_m: Vector3<f64>,
    /// The filter's position covariance turned by the same alignment, m^2.
    pub cov_m2: Matrix3<f64>,
    /// `err^T cov^-1 err`; `None` when `cov` is not positive definite.
    pub nees: Option<f64>,
}

impl PositionError {
    /// Per-axis 1-sigma of the aligned covariance, m.
    pub fn sigma_m(&self) -> Vector3<f64> {
        self.cov_m2.diagonal().map(|v| v.max(0.0).sqrt())
    }
}

/// The per-sample position errors of `est` against `gt` after the ATE's start alignment, with the
/// filter's covariance `cov_w_m2` (world frame, m^2) turned the same way: `R P R^T`.
pub fn position_errors(est: &[TrajPoint], gt: &[GtState], cov_w_m2: &[Matrix3<f64>]) -> Vec<PositionError> {
    let n = est.len().min(gt.len()).min(cov_w_m2.len());
    let (est, gt) = (&est[..n], &gt[..n]);
    let r = start_rotation(est, gt);
    align_start(est, gt)
        .iter()
        .zip(gt)
        .zip(cov_w_m2)
        .map(|((e, g), p)| {
            let err_m = e.p_w_m - g.p_w_m;
            let cov_m2 = r.matrix() * p * r.matrix().transpose();
            let nees = Cholesky::new(cov_m2).map(|ch| err_m.dot(&ch.solve(&err_m))).filter(|v| v.is_finite());
            PositionError { t_ns: e.t_ns, err_m, cov_m2, nees }
        })
        .collect()
}

/// Position consistency of `est` (with the filter's position covariance `cov_w_m2` per sample,
/// world frame, m^2) against `gt`, after the start alignment of the ATE; `None` without samples
/// or without a single positive-definite covariance.
pub fn position_consistency(est: &[TrajPoint], gt: &[GtState], cov_w_m2: &[Matrix3<f64>]) -> Option<Consistency> {
    consistency_of(&position_errors(est, gt, cov_w_m2))
}

/// [`position_consistency`] of an error series already computed.
pub fn consistency_of(errors: &[PositionError]) -> Option<Consistency> {
    // The trace is unchanged by the alignment's rotation.
    let inside = errors.iter().filter(|e| e.err_m.norm() <= 3.0 * e.cov_m2.trace().max(0.0).sqrt()).count();
    let nees: Vec<f64> = errors.iter().filter_map(|e| e.nees).collect();
    (!nees.is_empty()).then(|| Consistency {
        within_3sigma: inside as f64 / errors.len() as f64,
        anees: nees.iter().sum::<f64>() / nees.len() as f64,
        singular: errors.len() - nees.len(),
    })
}

/// The estimate's velocity against a velocity reference (module doc).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ReferenceVelocity {
    /// Estimate samples paired with the reference: inside its span, between two of its samples
    /// at most `max_gap_s` apart.
    pub samples: usize,
    /// RMS of the horizontal speed error `|v_xy| - |v_xy,ref|`, m/s.
    pub speed_rmse_mps: f64,
    /// RMS of the vertical velocity error, m/s.
    pub vertical_rmse_mps: f64,
    /// RMS of the horizontal velocity error after the fitted rotation about z, m/s.
    pub horizontal_rmse_mps: f64,
    /// That rotation, from the filter's world frame to the reference's, deg.
    pub frame_yaw_deg: f64,
    /// Horizontal distance over the paired samples by the reference's velocity: the sum of its
    /// horizontal displacements over blocks of 1 s, m.
    pub distance_reference_m: f64,
    /// The same by the estimate's velocity, m.
    pub distance_estimate_m: f64,
}

/// The blocks of [`ReferenceVelocity`]'s distances, ns.
const DISTANCE_BLOCK_NS: i64 = 1_000_000_000;

/// [`ReferenceVelocity`] of `est` (time in ns on the IMU's clock, velocity in the filter's world
/// frame, m/s) against `refs` (time-ordered; samples that are not finite or do not advance are
/// left out); `None` when no sample pairs.
pub fn velocity_against_reference(
    est: &[(i64, Vector3<f64>)],
    refs: &[RefSample],
    max_gap_s: f64,
) -> Option<ReferenceVelocity> {
    // The labelling's track, holding every sample: the same refusals and interpolation.
    let mut track = ReferenceTrack::new(refs.len(), max_gap_s);
    for r in refs {
        track.push(*r);
    }
    let max_gap_ns = (max_gap_s * 1e9) as i64;
    // (t_ns, the estimate's velocity, the reference's), m/s.
    type Pair = (i64, Vector3<f64>, Vector3<f64>);
    let pairs: Vec<Pair> =
        est.iter().filter_map(|(t, v)| track.velocity_at(*t).map(|r| (*t, *v, Vector3::from(r)))).collect();
    if pairs.is_empty() {
        return None;
    }
    let n = pairs.len() as f64;
    let h = |v: &Vector3<f64>| v.xy().norm();
    let rms = |f: &dyn Fn(&Pair) -> f64| (pairs.iter().map(|p| f(p).powi(2)).sum::<f64>() / n).sqrt();
    let (mut dot, mut cross) = (0.0, 0.0);
    for (_, e, r) in &pairs {
        dot += e.x * r.x + e.y * r.y;
        cross += e.x * r.y - e.y * r.x;
    }
    let yaw = cross.atan2(dot);
    let rot = rz(yaw);
    // Distance as the sum of horizontal displacements over blocks of 1 s, so that the noise of a
    // velocity (which a sum of speeds would add up) cancels within each block.
    let (mut d_ref, mut d_est) = (0.0, 0.0);
    let (mut block_ref, mut block_est, mut block_ns) = (Vector3::zeros(), Vector3::zeros(), 0i64);
    for (k, w) in pairs.windows(2).enumerate() {
        let dt_ns = w[1].0 - w[0].0;
        if dt_ns <= max_gap_ns {
            let dt_s = dt_ns as f64 * 1e-9;
            block_ref += w[1].2 * dt_s;
            block_est += w[1].1 * dt_s;
            block_ns += dt_ns;
        }
        if dt_ns > max_gap_ns || block_ns >= DISTANCE_BLOCK_NS || k + 2 == pairs.len() {
            d_ref += h(&block_ref);
            d_est += h(&block_est);
            (block_ref, block_est, block_ns) = (Vector3::zeros(), Vector3::zeros(), 0);
        }
    }
    Some(ReferenceVelocity {
        samples: pairs.len(),
        speed_rmse_mps: rms(&|(_, e, r)| h(e) - h(r)),
        vertical_rmse_mps: rms(&|(_, e, r)| e.z - r.z),
        horizontal_rmse_mps: rms(&|(_, e, r)| ((rot * e) - r).xy().norm()),
        frame_yaw_deg: yaw.to_degrees(),
        distance_reference_m: d_ref,
        distance_estimate_m: d_est,
    })
}

/// RTE over `delta` samples with windows starting every `every` samples (see module doc).
pub fn rte(est: &[TrajPoint], gt: &[GtState], delta: usize, every: usize) -> Option<f64> {
    let n = est.len().min(gt.len());
    if delta == 0 || n <= delta {
        return None;
    }
    let mut sum = 0.0;
    let mut count = 0usize;
    let mut i = 0;
    while i + delta < n {
        let dyaw = yaw(&gt[i].q_wb) - yaw(&est[i].q_wb);
        let de = rz(dyaw) * (est[i + delta].p_w_m - est[i].p_w_m);
        let dg = gt[i + delta].p_w_m - gt[i].p_w_m;
        sum += (de - dg).norm_squared();
        count += 1;
        i += every.max(1);
    }
    Some((sum / count as f64).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A reference at 20 Hz, 2 m/s along a heading of 40 degrees in its frame, climbing at
    /// 0.5 m/s, with a 0.5 s hole; an estimate at 200 Hz in a frame turned by 30 degrees, at half
    /// the speed and 0.1 m/s too fast upwards. The fit finds the 30 degrees, the errors are those
    /// built in, the hole and the samples outside the reference's span are not paired.
    #[test]
    fn velocity_against_a_reference_in_another_frame() {
        let (yaw_ref, frame) = (40f64.to_radians(), 30f64.to_radians());
        let v_ref = Vector3::new(2.0 * yaw_ref.cos(), 2.0 * yaw_ref.sin(), 0.5);
        let refs: Vec<RefSample> = (0..=200)
            .map(|k| k * 50_000_000)
            .filter(|t| !(3_000_000_000..3_500_000_000).contains(t))
            .map(|t_ns| RefSample { t_ns, v_w_mps: v_ref.into(), yaw_rad: yaw_ref })
            .collect();
        let v_est = rz(-frame) * Vector3::new(v_ref.x * 0.5, v_ref.y * 0.5, 0.6);
        // From 1 s before the reference to 1 s after it.
        let est: Vec<(i64, Vector3<f64>)> = (-200..2200).map(|k| (k * 5_000_000, v_est)).collect();
        let r = velocity_against_reference(&est, &refs, 0.25).unwrap();
        // 10 s of pairs at 200 Hz, less the hole's 0.55 s between the samples around it.
        assert_eq!(r.samples, 2001 - 109, "{r:?}");
        assert!((r.frame_yaw_deg - 30.0).abs() < 1e-9, "{r:?}");
        assert!((r.speed_rmse_mps - 1.0).abs() < 1e-9, "{r:?}");
        assert!((r.horizontal_rmse_mps - 1.0).abs() < 1e-9, "{r:?}");
        assert!((r.vertical_rmse_mps - 0.1).abs() < 1e-9, "{r:?}");
        assert!((r.distance_estimate_m / r.distance_reference_m - 0.5).abs() < 1e-9, "{r:?}");
        assert!((r.distance_reference_m - 2.0 * 9.45).abs() < 0.02, "{r:?}");
        // The estimate turned onto the reference: no error left.
        let same: Vec<_> = est.iter().map(|(t, _)| (*t, v_ref)).collect();
        let r = velocity_against_reference(&same, &refs, 0.25).unwrap();
        assert!(r.frame_yaw_deg.abs() < 1e-9 && r.speed_rmse_mps < 1e-12 && r.horizontal_rmse_mps < 1e-12, "{r:?}");
        assert!(velocity_against_reference(&est[..100], &refs, 0.25).is_none(), "before the reference");
    }

    fn gt_line(n: usize, yaw0: f64) -> Vec<GtState> {
        (0..n)
            .map(|i| GtState {
                t_ns: i as i64 * 5_000_000,
                p_w_m: Vector3::new(i as f64 * 0.01, 0.0, 1.0),
                q_wb: UnitQuaternion::from_euler_angles(0.0, 0.0, yaw0),
                v_w_mps: Vector3::new(2.0, 0.0, 0.0),
            })
            .collect()
    }

    #[test]
    fn rigidly_moved_copy_has_zero_error() {
        let gt = gt_line(4000, 0.3);
        // The estimate is the ground truth expressed in another world frame (yaw 1.0, offset).
        let r = rz(1.0);
        let q = UnitQuaternion::from_rotation_matrix(&r);
        let est: Vec<TrajPoint> = gt
            .iter()
            .map(|g| TrajPoint { t_ns: g.t_ns, p_w_m: r * g.p_w_m + Vector3::new(5.0, -2.0, 3.0), q_wb: q * g.q_wb })
            .collect();
        let m = compute(&est, &gt, 200.0);
        assert!(m.ate_m < 1e-9 && m.rte_10s_m.expect("long enough") < 1e-9 && m.z_drift_m < 1e-9, "{m:?}");
        assert!((m.path_length_m - 39.99).abs() < 1e-9);
        assert!(m.tilt_rms_deg < 1e-6 && m.heading_rms_deg < 1e-6, "{m:?}");
    }

    #[test]
    fn position_consistency_turns_the_covariance_with_the_alignment() {
        // Ground truth heads along x at yaw 0. The estimate is the same line in a frame turned by
        // 90 degrees (so it runs along y at yaw 90 degrees), 1 m off across the track from the
        // second sample on. Its covariance is 4 m^2 along the track and 0.25 m^2 across it
        // (y and x in the estimate's frame): NEES = 1^2 / 0.25 = 4.
        let gt = gt_line(100, 0.0);
        let turn = UnitQuaternion::from_euler_angles(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        let est: Vec<TrajPoint> = gt
            .iter()
            .enumerate()
            .map(|(i, g)| {
                let off = if i == 0 { Vector3::zeros() } else { Vector3::new(0.0, 1.0, 0.0) };
                TrajPoint { t_ns: g.t_ns, p_w_m: turn * (g.p_w_m + off), q_wb: turn * g.q_wb }
            })
            .collect();
        let cov = vec![Matrix3::from_diagonal(&Vector3::new(0.25, 4.0, 1.0)); 100];
        let c = position_consistency(&est, &gt, &cov).expect("samples");
        assert!((c.anees - 4.0 * 99.0 / 100.0).abs() < 1e-9, "{c:?}");
        assert_eq!((c.within_3sigma, c.singular), (1.0, 0));
        // Unturned, the same covariance would put the 4 m^2 across the track: NEES 0.25.
        let cov_wrong = vec![Matrix3::from_diagonal(&Vector3::new(4.0, 0.25, 1.0)); 100];
        let w = position_consistency(&est, &gt, &cov_wrong).expect("samples");
        assert!((w.anees - 0.25 * 99.0 / 100.0).abs() < 1e-9, "{w:?}");
        // 3 sqrt(trace P) = 0.52 m < 1 m: only the first sample (no error yet) is within 3 sigma.
        let tight = vec![Matrix3::from_diagonal(&Vector3::repeat(0.01)); 100];
        let t = position_consistency(&est, &gt, &tight).expect("samples");
        assert!((t.within_3sigma - 0.01).abs() < 1e-12 && (t.anees - 99.0).abs() < 1e-9, "{t:?}");
        // A singular covariance is left out and counted; none at all gives no figure.
        let mut some_zero = cov.clone();
        some_zero[10] = Matrix3::zeros();
        assert_eq!(position_consistency(&est, &gt, &some_zero).expect("samples").singular, 1);
        assert_eq!(position_consistency(&est, &gt, &vec![Matrix3::zeros(); 100]), None);
        assert_eq!(position_consistency(&est, &gt, &[]), None);
    }

    #[test]
    fn constant_roll_offset_is_tilt_not_heading() {
        let gt = gt_line(1000, 0.7);
        let roll = UnitQuaternion::from_euler_angles(2f64.to_radians(), 0.0, 0.0);
        let est: Vec<TrajPoint> =
            gt.iter().map(|g| TrajPoint { t_ns: g.t_ns, p_w_m: g.p_w_m, q_wb: g.q_wb * roll }).collect();
        let m = compute(&est, &gt, 200.0);
        assert!((m.tilt_rms_deg - 2.0).abs() < 1e-9, "{m:?}");
        assert!(m.heading_rms_deg < 1e-9, "{m:?}");
        assert!(m.ate_m < 1e-12, "attitude alone moves no position: {m:?}");
    }

    #[test]
    fn heading_drift_gives_its_rms_and_no_tilt() {
        // The estimate's heading drifts by 0.01 deg per sample from the start on a pitched device.
        let gt: Vec<GtState> = gt_line(500, 0.0)
            .into_iter()
            .map(|g| GtState { q_wb: UnitQuaternion::from_euler_angles(0.3, -0.5, 1.2), ..g })
            .collect();
        let est: Vec<TrajPoint> = gt
            .iter()
            .enumerate()
            .map(|(i, g)| {
                let drift = UnitQuaternion::from_euler_angles(0.0, 0.0, (0.01 * i as f64).to_radians());
                TrajPoint { t_ns: g.t_ns, p_w_m: g.p_w_m, q_wb: drift * g.q_wb }
            })
            .collect();
        let m = compute(&est, &gt, 200.0);
        let want = ((0..500).map(|i| (0.01 * i as f64).powi(2)).sum::<f64>() / 500.0).sqrt();
        assert!((m.heading_rms_deg - want).abs() < 1e-6, "{} against {want}", m.heading_rms_deg);
        assert!(m.tilt_rms_deg < 1e-6, "{m:?}");
    }

    #[test]
    fn heading_error_is_defined_for_a_device_pitched_through_90_degrees() {
        // Euler yaw is undefined at pitch 90 degrees; the twist of the error about z is not.
        let gt = UnitQuaternion::from_euler_angles(0.4, std::f64::consts::FRAC_PI_2, -2.0);
        let est = UnitQuaternion::from_euler_angles(0.0, 0.0, 0.1) * gt;
        assert!((heading_error_rad(&est, &gt) + 0.1).abs() < 1e-9, "{}", heading_error_rad(&est, &gt));
        assert!(tilt_error_rad(&est, &gt) < 1e-9);
        let tilted = UnitQuaternion::from_euler_angles(0.05, 0.0, 0.0) * gt;
        assert!((tilt_error_rad(&tilted, &gt) - 0.05).abs() < 1e-9, "{}", tilt_error_rad(&tilted, &gt));
    }

    #[test]
    fn constant_offset_after_start_gives_known_ate() {
        let gt = gt_line(1000, 0.0);
        let mut est: Vec<TrajPoint> =
            gt.iter().map(|g| TrajPoint { t_ns: g.t_ns, p_w_m: g.p_w_m, q_wb: g.q_wb }).collect();
        for e in est.iter_mut().skip(1) {
            e.p_w_m.z += 0.5;
        }
        let m = compute(&est, &gt, 200.0);
        let want = (0.25 * 999.0 / 1000.0f64).sqrt();
        assert!((m.ate_m - want).abs() < 1e-12, "{}", m.ate_m);
        assert!((m.z_drift_m - 0.5).abs() < 1e-12);
        assert!(m.rte_10s_m.is_none(), "5 s sequence has no 10 s window");
    }
}
