//! Static initialisation: roll and pitch from the mean specific force and the gyroscope bias from
//! the mean angular rate over a still period; yaw is set to 0 (unobservable without a heading
//! reference).
//!
//! A still IMU measures `f_B = R^T [0, 0, g]` (specific force, up axis positive), so with yaw 0 and
//! `R = R_y(pitch) R_x(roll)`: `f_B ~ g [-sin pitch, cos pitch sin roll, cos pitch cos roll]`, i.e.
//! `roll = atan2(f_y, f_z)`, `pitch = atan2(-f_x, sqrt(f_y^2 + f_z^2))`.

use core::fmt;

use heapless::HistoryBuf;
use nalgebra::{UnitQuaternion, Vector3};

use super::EkfError;
use crate::geometry::fm;

/// Why a static initialisation could not be produced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StaticInitProblem {
    /// Fewer samples than the accumulator's capacity have been pushed.
    NotEnoughSamples { have: usize, need: usize },
    /// The largest per-axis standard deviation exceeds the stillness limits.
    NotStill { acc_std_mps2: f64, gyro_std_rps: f64 },
    /// The mean specific-force magnitude is too far from gravity (m/s^2).
    GravityMismatch { measured_mps2: f64, expected_mps2: f64 },
    /// A pushed sample was not finite.
    NonFiniteSample,
}

impl fmt::Display for StaticInitProblem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            Self::NotEnoughSamples { have, need } => {
                write!(f, "{have} of {need} still samples collected")
            }
            Self::NotStill { acc_std_mps2, gyro_std_rps } => {
                write!(f, "not still: accelerometer std {acc_std_mps2:.4} m/s^2, gyroscope std {gyro_std_rps:.5} rad/s")
            }
            Self::GravityMismatch { measured_mps2, expected_mps2 } => {
                write!(f, "mean specific force {measured_mps2:.3} m/s^2, expected about {expected_mps2:.3}")
            }
            Self::NonFiniteSample => f.write_str("non-finite IMU sample"),
        }
    }
}

/// Result of a static initialisation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StaticEstimate {
    /// Time of the newest sample used, ns; the filter starts there.
    pub t_ns: i64,
    /// Attitude `R_B^W` with yaw 0.
    pub r_wb: UnitQuaternion<f64>,
    /// Gyroscope bias, body frame, rad/s.
    pub bg_rps: Vector3<f64>,
    /// `bg_rps` is the mean rate of a still period (true from [`StaticInit::estimate`]); false
    /// when the caller could not trust it (e.g. never still) and the filter should start with
    /// the unknown-bias sigma.
    pub bias_from_still: bool,
    /// Mean specific force, body frame, m/s^2.
    pub mean_acc_mps2: Vector3<f64>,
    /// Largest per-axis accelerometer standard deviation over the period, m/s^2.
    pub acc_std_mps2: f64,
    /// Largest per-axis gyroscope standard deviation over the period, rad/s.
    pub gyro_std_rps: f64,
}

/// Fixed-capacity accumulator of the last `M` IMU samples for a static initialisation.
///
/// Push every sample; once the last `M` are still, [`StaticInit::estimate`] succeeds. Holds
/// `M * 48` bytes inline, allocates nothing.
#[derive(Debug, Clone)]
pub struct StaticInit<const M: usize> {
    buf: HistoryBuf<[f64; 6], M>,
    t_last_ns: i64,
    /// Stillness limit on the accelerometer standard deviation (each axis), m/s^2.
    pub max_acc_std_mps2: f64,
    /// Stillness limit on the gyroscope standard deviation (each axis), rad/s.
    pub max_gyro_std_rps: f64,
    /// Largest accepted difference between the mean specific-force magnitude and gravity, m/s^2.
    pub gravity_tolerance_mps2: f64,
}

impl<const M: usize> StaticInit<M> {
    /// Accumulator with stillness limits (m/s^2, rad/s) and a gravity tolerance (m/s^2).
    pub fn new(max_acc_std_mps2: f64, max_gyro_std_rps: f64, gravity_tolerance_mps2: f64) -> Self {
        Self { buf: HistoryBuf::new(), t_last_ns: 0, max_acc_std_mps2, max_gyro_std_rps, gravity_tolerance_mps2 }
    }

    /// Adds a body-frame sample (specific force m/s^2, rate rad/s); the oldest drops out when full.
    pub fn push(&mut self, t_ns: i64, acc_mps2: &Vector3<f64>, gyro_rps: &Vector3<f64>) -> Result<(), EkfError> {
        if !acc_mps2.iter().chain(gyro_rps.iter()).all(|v| v.is_finite()) {
            return Err(EkfError::StaticInit(StaticInitProblem::NonFiniteSample));
        }
        self.buf.write([acc_mps2.x, acc_mps2.y, acc_mps2.z, gyro_rps.x, gyro_rps.y, gyro_rps.z]);
        self.t_last_ns = t_ns;
        Ok(())
    }

    /// Number of samples held.
    pub fn len(&self) -> usize {
        self.buf.len()
    }

    /// True when no sample is held.
    pub fn is_empty(&self) -> bool {
        self.buf.is_empty()
    }

    /// Forgets every sample (e.g. after motion was detected).
    pub fn clear(&mut self) {
        self.buf.clear();
    }

    /// Roll, pitch and gyroscope bias from the last `M` samples, if they are still.
    pub fn estimate(&self, gravity_mps2: f64) -> Result<StaticEstimate, EkfError> {
        self.estimate_with(gravity_mps2, self.max_acc_std_mps2, self.max_gyro_std_rps, self.gravity_tolerance_mps2)
    }

    /// As [`StaticInit::estimate`] with other stillness limits (m/s^2, rad/s) and gravity
    /// tolerance (m/s^2), e.g. infinite limits for a fallback when the IMU is never still.
    pub fn estimate_with(
        &self,
        gravity_mps2: f64,
        max_acc_std_mps2: f64,
        max_gyro_std_rps: f64,
        gravity_tolerance_mps2: f64,
    ) -> Result<StaticEstimate, EkfError> {
        let n = self.buf.len();
        if n < M || n == 0 {
            return Err(EkfError::StaticInit(StaticInitProblem::NotEnoughSamples { have: n, need: M }));
        }
        let mut mean = [0.0; 6];
        for s in self.buf.iter() {
            for (m, v) in mean.iter_mut().zip(s.iter()) {
                *m += v;
            }
        }
        for m in mean.iter_mut() {
            *m /= n as f64;
        }
        let mut var = [0.0; 6];
        for s in self.buf.iter() {
            for k in 0..6 {
                let d = s[k] - mean[k];
                var[k] += d * d;
            }
        }
        let denom = if n > 1 { (n - 1) as f64 } else { 1.0 };
        let acc_std = fm::sqrt(var[..3].iter().fold(0.0_f64, |a, &v| a.max(v)) / denom);
        let gyro_std = fm::sqrt(var[3..].iter().fold(0.0_f64, |a, &v| a.max(v)) / denom);
        // NaN limits or statistics never pass.
        let still = acc_std <= max_acc_std_mps2 && gyro_std <= max_gyro_std_rps;
        if !still {
            return Err(EkfError::StaticInit(StaticInitProblem::NotStill {
                acc_std_mps2: acc_std,
                gyro_std_rps: gyro_std,
            }));
        }
        let f = Vector3::new(mean[0], mean[1], mean[2]);
        let fnorm = f.norm();
        let gravity_ok = (fnorm - gravity_mps2).abs() <= gravity_tolerance_mps2;
        if !gravity_ok {
            return Err(EkfError::StaticInit(StaticInitProblem::GravityMismatch {
                measured_mps2: fnorm,
                expected_mps2: gravity_mps2,
            }));
        }
        let roll = fm::atan2(f.y, f.z);
        let pitch = fm::atan2(-f.x, fm::sqrt(f.y * f.y + f.z * f.z));
        Ok(StaticEstimate {
            t_ns: self.t_last_ns,
            r_wb: UnitQuaternion::from_euler_angles(roll, pitch, 0.0),
            bg_rps: Vector3::new(mean[3], mean[4], mean[5]),
            bias_from_still: true,
            mean_acc_mps2: f,
            acc_std_mps2: acc_std,
            gyro_std_rps: gyro_std,
        })
    }
}
