//! IMU samples as they enter the runtime.

use nalgebra::{UnitQuaternion, Vector3};

/// One IMU sample in the body frame B (after the sensor-to-body mounting rotation).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct ImuSample {
    /// Sample time, nanoseconds (monotonic clock of the IMU or host).
    pub t_ns: i64,
    /// Specific force, body frame, m/s^2 (a still IMU reads about +9.81 on its up axis).
    pub acc_mps2: [f64; 3],
    /// Angular rate, body frame, rad/s.
    pub gyro_rps: [f64; 3],
}

impl ImuSample {
    /// Creates a sample from body-frame readings.
    pub const fn new(t_ns: i64, acc_mps2: [f64; 3], gyro_rps: [f64; 3]) -> Self {
        Self { t_ns, acc_mps2, gyro_rps }
    }

    /// Specific force as a vector, body frame, m/s^2.
    pub fn acc(&self) -> Vector3<f64> {
        Vector3::from(self.acc_mps2)
    }

    /// Angular rate as a vector, body frame, rad/s.
    pub fn gyro(&self) -> Vector3<f64> {
        Vector3::from(self.gyro_rps)
    }

    /// True when every value is finite.
    pub fn is_finite(&self) -> bool {
        self.acc_mps2.iter().chain(self.gyro_rps.iter()).all(|v| v.is_finite())
    }

    /// Whether every specific-force component is within `max_abs_acc_mps2` and every rate
    /// component within `max_abs_gyro_rps` (a NaN is not within).
    pub fn within(&self, max_abs_acc_mps2: f64, max_abs_gyro_rps: f64) -> bool {
        self.acc_mps2.iter().all(|v| v.abs() <= max_abs_acc_mps2)
            && self.gyro_rps.iter().all(|v| v.abs() <= max_abs_gyro_rps)
    }
}

/// Largest specific-force component taken, m/s^2 (about 100 g). The IMUs of these carriers read
/// +-16 g at most (157 m/s^2, where they saturate), so a value beyond it is a corrupt reading (a
/// frame that passed its checksum, a glitch of the sensor's bus), not motion: the pipeline and the
/// resampler drop it as they drop a NaN, instead of integrating it or restarting the filter.
pub const MAX_ABS_ACC_MPS2: f64 = 1000.0;
/// Largest angular-rate component taken, rad/s (5,700 deg/s; +-2000 deg/s parts saturate at
/// 35 rad/s). See [`MAX_ABS_ACC_MPS2`].
pub const MAX_ABS_GYRO_RPS: f64 = 100.0;

/// The fixed rotation from the sensor frame S to the body frame B (how the IMU is mounted).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mounting {
    /// R_S^B: maps sensor-frame vectors into the body frame.
    pub r_body_sensor: UnitQuaternion<f64>,
}

impl Default for Mounting {
    fn default() -> Self {
        Self { r_body_sensor: UnitQuaternion::identity() }
    }
}

impl Mounting {
    /// Mounting from roll, pitch, yaw in radians (R = Rz(yaw) Ry(pitch) Rx(roll)).
    pub fn from_euler_rad(roll: f64, pitch: f64, yaw: f64) -> Self {
        Self { r_body_sensor: UnitQuaternion::from_euler_angles(roll, pitch, yaw) }
    }

    /// Applies the mounting rotation to a sensor-frame sample, giving the body-frame sample.
    pub fn to_body(&self, t_ns: i64, acc_sensor_mps2: [f64; 3], gyro_sensor_rps: [f64; 3]) -> ImuSample {
        let a = self.r_body_sensor * Vector3::from(acc_sensor_mps2);
        let w = self.r_body_sensor * Vector3::from(gyro_sensor_rps);
        ImuSample::new(t_ns, [a.x, a.y, a.z], [w.x, w.y, w.z])
    }
}

/// Consecutive samples behind the last one taken, each after the one before it by at most the
/// longest bridged gap, that make a new time base (0.1 s at 200 Hz): a stream on a clock that
/// jumped back ([`ClockJumpDetector`]).
pub const CLOCK_JUMP_SAMPLES: u32 = 20;
/// How far behind the last sample taken such a run must be, s, to make a new time base. A run
/// less far behind (samples re-sent after a reconnect, say) catches up within that time, so its
/// samples are dropped as time not advancing instead of being integrated twice.
pub const CLOCK_JUMP_MIN_S: f64 = 1.0;

/// Holds back a sample that comes more than the longest bridged interval after the last one
/// taken, until the next sample tells which it is: the start of a gap (the stream goes on after
/// it) or a single sample stamped ahead (a glitched timestamp: the stream goes on between the
/// last one taken and it). Taken at once, a stamp ahead would restart the window and the filter,
/// and every later sample would be behind it until the clock is taken to have jumped back
/// ([`ClockJumpDetector`]). The pipeline and the resampler hold such a sample and drop it either
/// way: a real gap is then one sample interval longer, and a stamp ahead costs one sample.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct GapHold {
    held: Option<ImuSample>,
}

/// What the sample held by [`GapHold`] turned out to be.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum HeldSample {
    /// None was held.
    None,
    /// Stamped ahead: the next sample lies between the last one taken and it. Drop it.
    StampedAhead(ImuSample),
    /// Not shown to be stamped ahead (the next sample is not between the last one taken and it):
    /// the first sample after a real gap.
    AfterGap(ImuSample),
}

impl GapHold {
    /// Holds `s`, more than the longest bridged interval after the last sample taken.
    pub fn hold(&mut self, s: ImuSample) {
        self.held = Some(s);
    }

    /// The next sample comes at `t_ns`, with `last_t_ns` the last one taken: what the held
    /// sample was (it is no longer held).
    pub fn resolve(&mut self, t_ns: i64, last_t_ns: i64) -> HeldSample {
        match self.held.take() {
            None => HeldSample::None,
            Some(h) if t_ns > last_t_ns && t_ns < h.t_ns => HeldSample::StampedAhead(h),
            Some(h) => HeldSample::AfterGap(h),
        }
    }

    /// Whether a sample is held, waiting for the next one.
    pub fn is_holding(&self) -> bool {
        self.held.is_some()
    }

    /// Forgets the held sample (a new start).
    pub fn clear(&mut self) {
        self.held = None;
    }
}

/// Tells a clock that jumped back (a device that restarted its clock, or samples stamped far ahead
/// two or more in a row, after which every sample is behind them; one alone is [`GapHold`]'s)
/// from samples that are merely out of order: fed
/// each sample at or before the last one taken, it says when [`CLOCK_JUMP_SAMPLES`] of them in a
/// row advance among themselves and are more than [`CLOCK_JUMP_MIN_S`] behind. The pipeline and
/// the resampler then take the new time base instead of dropping every sample until the stream
/// is past the old one.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ClockJumpDetector {
    /// Length of the current run of samples behind.
    run: u32,
    /// Time of its last sample, ns.
    prev_t_ns: i64,
}

impl ClockJumpDetector {
    /// A sample at `t_ns`, at or before `last_t_ns` (the last sample taken): whether it makes a
    /// new time base. `max_gap_ns` is the longest interval within a run.
    pub fn behind(&mut self, t_ns: i64, last_t_ns: i64, max_gap_ns: i64) -> bool {
        let follows = self.run > 0 && t_ns > self.prev_t_ns && t_ns - self.prev_t_ns <= max_gap_ns;
        self.run = if follows { self.run + 1 } else { 1 };
        self.prev_t_ns = t_ns;
        let jumped = self.run >= CLOCK_JUMP_SAMPLES && (last_t_ns - t_ns) as f64 * 1e-9 > CLOCK_JUMP_MIN_S;
        if jumped {
            self.reset();
        }
        jumped
    }

    /// A sample was taken (after the last one, or as the first of a new time base).
    pub fn reset(&mut self) {
        self.run = 0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mounting_rotates_both_vectors() {
        let m = Mounting::from_euler_rad(0.0, 0.0, core::f64::consts::FRAC_PI_2);
        let s = m.to_body(5, [1.0, 0.0, 9.81], [0.0, 0.1, 0.0]);
        assert!((s.acc_mps2[1] - 1.0).abs() < 1e-12 && s.acc_mps2[0].abs() < 1e-12);
        assert!((s.gyro_rps[0] + 0.1).abs() < 1e-12);
        assert_eq!(s.t_ns, 5);
    }

    #[test]
    fn a_held_sample_is_told_apart_by_the_next_one() {
        let at = |t_ns| ImuSample::new(t_ns, [0.0, 0.0, 9.81], [0.0; 3]);
        let last = 1_000_000_000;
        let mut h = GapHold::default();
        assert_eq!(h.resolve(last + 5_000_000, last), HeldSample::None);
        // 1000 s ahead, then the stream goes on 5 ms after the last sample taken: stamped ahead.
        h.hold(at(last + 1_000_000_000_000));
        assert_eq!(h.resolve(last + 5_000_000, last), HeldSample::StampedAhead(at(last + 1_000_000_000_000)));
        assert_eq!(h.resolve(last + 10_000_000, last), HeldSample::None, "no longer held");
        // 200 ms ahead, then 5 ms after it: a gap.
        h.hold(at(last + 200_000_000));
        assert_eq!(h.resolve(last + 205_000_000, last), HeldSample::AfterGap(at(last + 200_000_000)));
        // The same stamp again, or one behind the last taken: a gap all the same (the next
        // sample is then dropped or starts a clock jump's run, as without the hold).
        for next in [last + 200_000_000, last - 5_000_000, last] {
            h.hold(at(last + 200_000_000));
            assert_eq!(h.resolve(next, last), HeldSample::AfterGap(at(last + 200_000_000)), "{next}");
        }
        h.hold(at(last + 200_000_000));
        h.clear();
        assert_eq!(h.resolve(last + 5_000_000, last), HeldSample::None);
    }

    #[test]
    fn nan_is_detected() {
        let s = ImuSample::new(0, [f64::NAN, 0.0, 0.0], [0.0; 3]);
        assert!(!s.is_finite());
        assert!(ImuSample::new(0, [0.0; 3], [0.0; 3]).is_finite());
    }
}
