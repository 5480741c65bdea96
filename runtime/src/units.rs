//! Is the gyroscope in rad/s? A check for the commonest unit mistake on the gyroscope side.
//!
//! The wire and [`ImuSample`] carry rad/s, but many IMU drivers and datasets report deg/s (two of
//! the recordings this project evaluates on do). A deg/s gyroscope read as rad/s turns the filter
//! 57.3 times too fast and nothing else fails loudly: the accelerometer-in-g mistake stops the
//! static initialisation ([`crate::ekf::StaticInitProblem::GravityMismatch`]), this one does not.
//! A still gyroscope cannot tell the two units apart (deg/s reads like a larger bias in rad/s),
//! so [`GyroUnitsCheck`] looks at motion, with three physical tests:
//!
//! - **Over range**: a reading above [`OVER_RANGE_RPS`] (36 rad/s, 2,060 deg/s) on any axis. A
//!   2,000 deg/s part clips at 34.9 rad/s, so such readings mean another unit. In deg/s, any turn
//!   faster than 0.63 rad/s gives them, which walking, trotting and flying do within seconds.
//!   [`OVER_RANGE_SAMPLES`] of them give the verdict.
//! - **Tilt against gravity**: over a block of [`BLOCK`] samples whose two ends read a specific
//!   force near gravity (the [`CHUNK`]-sample means within 1.5 m/s^2 of `g`), the gyroscope's
//!   rotation about axes across the first end's specific force must turn that specific force by
//!   about as much (gravity is fixed in the world). Blocks where the gyroscope says the tilt
//!   changed by at least 10 degrees give the ratio observed / predicted turn; the median of the
//!   last 64 such ratios, once there are [`MIN_TILT_BLOCKS`], must not be below
//!   [`MAX_TILT_RATIO`]. A deg/s gyroscope predicts 57 times the turn, so the ratio falls to a few
//!   hundredths. This is the test a car needs: it rarely turns fast enough for the first.
//!
//! - **Sustained rate** (the vehicle only): every reading of a whole second above
//!   [`VEHICLE_SUSTAINED_RPS`] (2.5 rad/s, 143 deg/s). A road vehicle does not turn that fast
//!   for that long (a U-turn takes several seconds; a car that spins out turns about as fast
//!   for a moment), while in deg/s any turn at 2.5 deg/s or more for a second reads so. This is
//!   the test for a turn about the vertical alone: gravity does not move, so the tilt test has
//!   nothing to judge, and a car turning at 20 deg/s reads 20, under the over-range limit.
//!
//! The tilt test is off for the drone carrier ([`GyroUnitsCheck::for_carrier`]): a multirotor's
//! accelerometer reads its thrust, which tilts with the airframe, so the measured specific force
//! hardly turns whatever the gyroscope says (median ratio 0.05 on a simulated quadrotor in rad/s,
//! 0.14-0.26 on the recorded flights, which have more drag). Flights turn fast enough for the
//! over-range test. The limits were set on the project's recordings and simulations, each run in
//! rad/s and converted to deg/s (`runtime/tests/gyro_units.rs`, on the evaluation sequences, the
//! filter-tuning suite and the 95 training recordings): in rad/s the median never fell below
//! 0.97 on the other carriers (hand-held trials, a simulated foot) and no sequence was flagged; in
//! deg/s the median reached 0.11 or less (the car 0.099, a simulated quadruped 0.106) and every
//! sequence was caught, the last after 30 s (a slow vertical quadrotor flight).
//!
//! The check only reports (the pipeline logs `GyroUnitsSuspect` once and gives the evidence): it
//! does not rescale a stream it is not sure about. `no_std`, allocation-free.

use core::fmt;

use heapless::HistoryBuf;
use nalgebra::Vector3;

use crate::geometry::fm;
use crate::imu::ImuSample;

/// Samples per tilt block (0.5 s at 200 Hz).
pub const BLOCK: usize = 100;
/// Samples averaged at each end of a block for its specific force (50 ms at 200 Hz).
pub const CHUNK: usize = 10;
/// A reading above this on any gyroscope axis is beyond a 2,000 deg/s part's range, rad/s.
pub const OVER_RANGE_RPS: f64 = 36.0;
/// Over-range readings that give the verdict.
pub const OVER_RANGE_SAMPLES: u32 = 10;
/// Tilt blocks needed before their median is judged.
pub const MIN_TILT_BLOCKS: usize = 12;
/// The median observed / predicted turn below which the gyroscope is suspect.
pub const MAX_TILT_RATIO: f64 = 0.3;
/// A vehicle's gyroscope reading above this (norm) for [`SUSTAINED_NS`] is not in rad/s, rad/s.
pub const VEHICLE_SUSTAINED_RPS: f64 = 2.5;
/// How long the sustained-rate test's readings must stay above its limit, ns (1 s).
pub const SUSTAINED_NS: i64 = 1_000_000_000;
/// Index of the vehicle in the carrier order (vehicle, pedestrian, quadruped, drone).
const VEHICLE: usize = 0;
/// Index of the drone in the carrier order.
const DRONE: usize = 3;
/// Each end's specific force must be within this of gravity for the block to count, m/s^2.
const GRAVITY_BAND_MPS2: f64 = 1.5;
/// Least predicted tilt change for a block to count, rad (10 degrees).
const MIN_PREDICTED_TILT_RAD: f64 = 0.174_532_925_199_432_95;
/// An interval longer than this (or not advancing) restarts the block, ns.
const MAX_INTERVAL_NS: i64 = 50_000_000;
/// Ratios kept for the median.
const HISTORY: usize = 64;

/// Why the gyroscope looks like it is not in rad/s.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub enum GyroUnitsEvidence {
    /// Readings beyond any 2,000 deg/s part's range: how many, and the largest, rad/s.
    OverRange { samples: u32, peak_rps: f64 },
    /// The gyroscope turns the measured gravity far more than it turns: the median observed /
    /// predicted turn over the last `blocks` tilt blocks (at most 64), and the carrier's limit.
    TiltMismatch { blocks: usize, median_ratio: f64, limit: f64 },
    /// Every reading of `seconds` above `limit_rps` (the vehicle's sustained-rate test): the
    /// smallest of them, rad/s.
    SustainedRate { seconds: f64, min_rps: f64, limit_rps: f64 },
}

impl fmt::Display for GyroUnitsEvidence {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            Self::OverRange { samples, peak_rps } => write!(
                f,
                "{samples} gyroscope readings above {OVER_RANGE_RPS} rad/s (peak {peak_rps:.1} rad/s), beyond a \
                 2000 deg/s part's range"
            ),
            Self::TiltMismatch { blocks, median_ratio, limit } => write!(
                f,
                "the measured gravity turned {median_ratio:.3} times as much as the gyroscope says (median over \
                 {blocks} half-seconds, limit {limit}; deg/s read as rad/s gives about 0.02)"
            ),
            Self::SustainedRate { seconds, min_rps, limit_rps } => write!(
                f,
                "the gyroscope read at least {min_rps:.2} rad/s for {seconds:.1} s, which no road vehicle turns \
                 (limit {limit_rps} rad/s; a turn at {limit_rps} deg/s or more reads so in deg/s)"
            ),
        }
    }
}

/// Streaming check of the gyroscope's units; feed it every sample (see the module docs).
#[derive(Debug, Clone)]
pub struct GyroUnitsCheck {
    gravity_mps2: f64,
    max_tilt_ratio: f64,
    /// Position of the next sample in the block.
    k: usize,
    acc_start_sum: Vector3<f64>,
    acc_end_sum: Vector3<f64>,
    /// Rotation vector from the middle of the first chunk to the middle of the last, rad.
    rot_rad: Vector3<f64>,
    /// Time and rate of the previous sample in the block.
    prev: Option<(i64, Vector3<f64>)>,
    over_range: u32,
    peak_rps: f64,
    ratios: HistoryBuf<f32, HISTORY>,
    tilt_blocks: u64,
    /// The sustained-rate test's limit, rad/s (0: off).
    sustained_rps: f64,
    /// The current run of readings above `sustained_rps`: its first sample's time and its
    /// smallest reading, rad/s.
    sustained_run: Option<(i64, f64)>,
    verdict: Option<GyroUnitsEvidence>,
}

impl GyroUnitsCheck {
    /// A check with `max_tilt_ratio` as the tilt test's limit (0: the tilt test off), for gravity
    /// `gravity_mps2`.
    pub fn new(gravity_mps2: f64, max_tilt_ratio: f64) -> Self {
        Self {
            gravity_mps2,
            max_tilt_ratio,
            k: 0,
            acc_start_sum: Vector3::zeros(),
            acc_end_sum: Vector3::zeros(),
            rot_rad: Vector3::zeros(),
            prev: None,
            over_range: 0,
            peak_rps: 0.0,
            ratios: HistoryBuf::new(),
            tilt_blocks: 0,
            sustained_rps: 0.0,
            sustained_run: None,
            verdict: None,
        }
    }

    /// The check for a carrier index (vehicle, pedestrian, quadruped, drone): the tilt test at
    /// [`MAX_TILT_RATIO`], off for the drone; the sustained-rate test at
    /// [`VEHICLE_SUSTAINED_RPS`] for the vehicle.
    pub fn for_carrier(carrier: usize, gravity_mps2: f64) -> Self {
        let check = Self::new(gravity_mps2, if carrier == DRONE { 0.0 } else { MAX_TILT_RATIO });
        if carrier == VEHICLE {
            check.with_sustained_rate(VEHICLE_SUSTAINED_RPS)
        } else {
            check
        }
    }

    /// With the sustained-rate test at `limit_rps` (0: off).
    pub fn with_sustained_rate(self, limit_rps: f64) -> Self {
        Self { sustained_rps: limit_rps, ..self }
    }

    /// Tilt blocks judged so far (both ends near gravity, predicted turn at least 10 degrees).
    pub fn tilt_blocks(&self) -> u64 {
        self.tilt_blocks
    }

    /// Readings above [`OVER_RANGE_RPS`] so far.
    pub fn over_range_samples(&self) -> u32 {
        self.over_range
    }

    /// The evidence, once the gyroscope looks like it is not in rad/s (it then stays).
    pub fn verdict(&self) -> Option<GyroUnitsEvidence> {
        self.verdict
    }

    /// Median observed / predicted turn of the last (up to 64) tilt blocks, if any.
    pub fn median_ratio(&self) -> Option<f64> {
        let n = self.ratios.len();
        if n == 0 {
            return None;
        }
        let mut v = [0.0_f32; HISTORY];
        v[..n].copy_from_slice(self.ratios.as_slice());
        let v = &mut v[..n];
        v.sort_unstable_by(f32::total_cmp);
        let m = if n % 2 == 1 { f64::from(v[n / 2]) } else { 0.5 * (f64::from(v[n / 2 - 1]) + f64::from(v[n / 2])) };
        Some(m)
    }

    fn restart_block(&mut self) {
        self.k = 0;
        self.acc_start_sum = Vector3::zeros();
        self.acc_end_sum = Vector3::zeros();
        self.rot_rad = Vector3::zeros();
        self.prev = None;
    }

    /// Takes one sample (non-finite ones are ignored). Returns the evidence at the sample that
    /// gives the verdict, `None` otherwise.
    pub fn push(&mut self, s: &ImuSample) -> Option<GyroUnitsEvidence> {
        if !s.is_finite() {
            return None;
        }
        let gyro = s.gyro();
        let peak = gyro.amax();
        if peak > OVER_RANGE_RPS {
            self.over_range = self.over_range.saturating_add(1);
            self.peak_rps = self.peak_rps.max(peak);
        }
        if let Some((t_prev, _)) = self.prev {
            let dt = s.t_ns - t_prev;
            if dt <= 0 || dt > MAX_INTERVAL_NS {
                self.restart_block();
                self.sustained_run = None;
            }
        }
        let sustained = self.sustained_run(s.t_ns, gyro.norm());
        let k = self.k;
        if let Some((t_prev, g_prev)) = self.prev {
            // Rectangle rule from the middle of the first chunk to the middle of the last.
            if k > CHUNK / 2 && k <= BLOCK - CHUNK / 2 {
                self.rot_rad += g_prev * ((s.t_ns - t_prev) as f64 * 1e-9);
            }
        }
        if k < CHUNK {
            self.acc_start_sum += s.acc();
        }
        if k >= BLOCK - CHUNK {
            self.acc_end_sum += s.acc();
        }
        self.prev = Some((s.t_ns, gyro));
        self.k += 1;
        let judged = self.k == BLOCK && self.judge_block();
        if self.k == BLOCK {
            self.restart_block();
        }
        if self.verdict.is_some() {
            return None;
        }
        if self.over_range >= OVER_RANGE_SAMPLES {
            self.verdict = Some(GyroUnitsEvidence::OverRange { samples: self.over_range, peak_rps: self.peak_rps });
        } else if let Some(e) = sustained {
            self.verdict = Some(e);
        } else if judged && self.ratios.len() >= MIN_TILT_BLOCKS {
            let limit = self.max_tilt_ratio;
            self.verdict = self
                .median_ratio()
                .filter(|&m| m < limit)
                .map(|median_ratio| GyroUnitsEvidence::TiltMismatch { blocks: self.ratios.len(), median_ratio, limit });
        }
        self.verdict
    }

    /// Extends or ends the run of readings above the sustained-rate limit with a reading of
    /// `rate_rps` at `t_ns`; the evidence once the run has lasted [`SUSTAINED_NS`].
    fn sustained_run(&mut self, t_ns: i64, rate_rps: f64) -> Option<GyroUnitsEvidence> {
        if self.sustained_rps <= 0.0 || rate_rps <= self.sustained_rps {
            self.sustained_run = None;
            return None;
        }
        let (since, min) = self.sustained_run.map_or((t_ns, rate_rps), |(t, m)| (t, m.min(rate_rps)));
        self.sustained_run = Some((since, min));
        (t_ns - since >= SUSTAINED_NS).then(|| GyroUnitsEvidence::SustainedRate {
            seconds: (t_ns - since) as f64 * 1e-9,
            min_rps: min,
            limit_rps: self.sustained_rps,
        })
    }

    /// Judges the completed block; true when it gave a ratio.
    fn judge_block(&mut self) -> bool {
        let a_s = self.acc_start_sum / CHUNK as f64;
        let a_e = self.acc_end_sum / CHUNK as f64;
        let g = self.gravity_mps2;
        if (a_s.norm() - g).abs() > GRAVITY_BAND_MPS2 || (a_e.norm() - g).abs() > GRAVITY_BAND_MPS2 {
            return false;
        }
        // Rotation about the specific force's own axis does not move it; only the rest can.
        let u = a_s / a_s.norm();
        let predicted = (self.rot_rad - u * self.rot_rad.dot(&u)).norm();
        if predicted.is_nan() || predicted < MIN_PREDICTED_TILT_RAD {
            return false;
        }
        let observed = fm::atan2(a_s.cross(&a_e).norm(), a_s.dot(&a_e));
        self.ratios.write((observed / predicted) as f32);
        self.tilt_blocks += 1;
        true
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;
    use crate::geometry::so3_exp;

    const G: f64 = 9.81;
    const DT_NS: i64 = 5_000_000;

    /// An IMU rocking about its x axis (amplitude `amp_rad`, period `period_s`) in gravity, with
    /// the gyroscope scaled by `gyro_scale`; n samples at 200 Hz.
    fn rocking(n: usize, amp_rad: f64, period_s: f64, gyro_scale: f64) -> impl Iterator<Item = ImuSample> {
        let w = 2.0 * core::f64::consts::PI / period_s;
        (0..n).map(move |i| {
            let t = i as f64 * 0.005;
            let angle = amp_rad * fm::sin(w * t);
            let rate = amp_rad * w * fm::cos(w * t);
            // R_WB = Rx(angle): the body reads f = R^T [0, 0, g].
            let r = so3_exp(&Vector3::new(angle, 0.0, 0.0));
            let f = r.transpose() * Vector3::new(0.0, 0.0, G);
            ImuSample::new(i as i64 * DT_NS, [f.x, f.y, f.z], [rate * gyro_scale, 0.0, 0.0])
        })
    }

    fn run(check: &mut GyroUnitsCheck, it: impl Iterator<Item = ImuSample>) -> Option<(usize, GyroUnitsEvidence)> {
        let mut first = None;
        for (i, s) in it.enumerate() {
            if let Some(e) = check.push(&s) {
                assert!(first.is_none(), "the verdict is reported once");
                first = Some((i, e));
            }
        }
        first
    }

    #[test]
    fn a_gyroscope_that_agrees_with_gravity_is_not_suspect() {
        // 0.3 rad amplitude over 4 s: up to 0.47 rad/s, so no over-range reading either way.
        let mut c = GyroUnitsCheck::new(G, MAX_TILT_RATIO);
        assert_eq!(run(&mut c, rocking(20_000, 0.3, 4.0, 1.0)), None);
        assert!(c.tilt_blocks() >= 50, "{}", c.tilt_blocks());
        let m = c.median_ratio().expect("ratios");
        assert!((m - 1.0).abs() < 0.1, "observed / predicted {m}");
        assert_eq!(c.over_range_samples(), 0);
    }

    #[test]
    fn a_slow_gyroscope_in_degrees_per_second_fails_the_tilt_test() {
        // The same rocking with the rate in deg/s: 27 "rad/s" at most, under the over-range limit.
        let mut c = GyroUnitsCheck::new(G, MAX_TILT_RATIO);
        let (at, e) = run(&mut c, rocking(20_000, 0.3, 4.0, 180.0 / core::f64::consts::PI)).expect("verdict");
        match e {
            GyroUnitsEvidence::TiltMismatch { blocks, median_ratio, limit } => {
                assert_eq!(blocks, MIN_TILT_BLOCKS);
                assert!(median_ratio < 0.03, "{median_ratio}");
                assert_eq!(limit, MAX_TILT_RATIO);
            }
            other => panic!("expected the tilt test, got {other:?}"),
        }
        // Judged as soon as enough blocks were seen: well within the 100 s.
        assert!(at < 20_000 / 2, "{at}");
        assert_eq!(c.over_range_samples(), 0);
        assert_eq!(c.verdict(), Some(e));
    }

    #[test]
    fn readings_beyond_the_range_give_the_verdict_after_ten() {
        let mut c = GyroUnitsCheck::new(G, MAX_TILT_RATIO);
        let fast = |i: i64, w: f64| ImuSample::new(i * DT_NS, [0.0, 0.0, G], [0.0, w, 0.0]);
        for i in 0..9 {
            assert_eq!(c.push(&fast(i, 40.0)), None);
        }
        // Readings at the 2,000 deg/s clip are not over range.
        assert_eq!(c.push(&fast(9, 34.9)), None);
        match c.push(&fast(10, -57.0)) {
            Some(GyroUnitsEvidence::OverRange { samples, peak_rps }) => {
                assert_eq!(samples, 10);
                assert_eq!(peak_rps, 57.0);
            }
            other => panic!("expected over range, got {other:?}"),
        }
    }

    #[test]
    fn rotation_about_gravity_and_blocks_off_gravity_are_not_judged() {
        let mut c = GyroUnitsCheck::new(G, MAX_TILT_RATIO);
        // A turntable at 1 rad/s about the up axis: the specific force does not move, and the
        // gyroscope says it should not.
        for i in 0..4000 {
            c.push(&ImuSample::new(i * DT_NS, [0.0, 0.0, G], [0.0, 0.0, 1.0]));
        }
        assert_eq!(c.tilt_blocks(), 0);
        // Accelerating at 3 m/s^2 along x while rocking: the ends are off gravity by > 1.5 m/s^2.
        let mut d = GyroUnitsCheck::new(G, MAX_TILT_RATIO);
        for mut s in rocking(4000, 0.3, 4.0, 57.3) {
            s.acc_mps2[0] += 6.0;
            d.push(&s);
        }
        assert_eq!(d.tilt_blocks(), 0);
        assert_eq!(d.verdict(), None);
    }

    #[test]
    fn gaps_restart_the_block_and_bad_samples_are_ignored() {
        let mut c = GyroUnitsCheck::new(G, MAX_TILT_RATIO);
        let mut n = 0;
        for (i, mut s) in rocking(20_000, 0.3, 4.0, 1.0).enumerate() {
            // A 1 s gap every 80 samples: no block ever completes.
            s.t_ns += (i / 80) as i64 * 1_000_000_000;
            if i % 7 == 0 {
                s.gyro_rps[1] = f64::NAN;
            }
            c.push(&s);
            n += 1;
        }
        assert_eq!(n, 20_000);
        assert_eq!(c.tilt_blocks(), 0);
        assert_eq!(c.verdict(), None);
    }

    /// A car on level ground turning about the vertical alone: 20 deg/s for 4.5 s (a 90-degree
    /// turn), between straight stretches. In rad/s (0.35 rad/s) nothing is suspect; in deg/s
    /// (20 "rad/s", under the over-range limit, and no tilt to judge) the vehicle's check catches
    /// it a second into the turn, the pedestrian's does not.
    #[test]
    fn a_yaw_only_turn_in_degrees_per_second_fails_the_vehicles_sustained_rate_test() {
        let turn = |scale: f64| {
            (0..4000).map(move |i: i64| {
                let t = i as f64 * 0.005;
                let rate = if (5.0..9.5).contains(&t) { 20.0_f64.to_radians() } else { 0.0 };
                ImuSample::new(i * DT_NS, [0.0, 0.0, G], [0.0, 0.0, rate * scale])
            })
        };
        let deg = 180.0 / core::f64::consts::PI;
        let mut car = GyroUnitsCheck::for_carrier(VEHICLE, G);
        assert_eq!(run(&mut car, turn(1.0)), None);
        let mut car = GyroUnitsCheck::for_carrier(VEHICLE, G);
        let (at, e) = run(&mut car, turn(deg)).expect("verdict");
        // The turn starts at sample 1000; the run has lasted 1 s at sample 1200.
        assert_eq!(at, 1200);
        match e {
            GyroUnitsEvidence::SustainedRate { seconds, min_rps, limit_rps } => {
                assert_eq!((seconds, limit_rps), (1.0, VEHICLE_SUSTAINED_RPS));
                assert!((min_rps - 20.0).abs() < 1e-9, "{min_rps}");
            }
            other => panic!("expected the sustained-rate test, got {other:?}"),
        }
        assert_eq!(car.tilt_blocks(), 0);
        let mut walker = GyroUnitsCheck::for_carrier(1, G);
        assert_eq!(run(&mut walker, turn(deg)), None);
        // A turn under a second, or one broken by a gap, is not enough.
        let mut car = GyroUnitsCheck::for_carrier(VEHICLE, G);
        let short = (0..190).map(|i: i64| ImuSample::new(i * DT_NS, [0.0, 0.0, G], [0.0, 0.0, 20.0]));
        assert_eq!(run(&mut car, short), None);
        let gapped =
            (0..400).map(|i: i64| ImuSample::new(i * DT_NS + (i / 150) * 100_000_000, [0.0, 0.0, G], [0.0, 0.0, 20.0]));
        let mut car = GyroUnitsCheck::for_carrier(VEHICLE, G);
        assert_eq!(run(&mut car, gapped), None);
    }

    #[test]
    fn the_drone_carrier_has_no_tilt_test() {
        for c in 0..3 {
            let mut check = GyroUnitsCheck::for_carrier(c, G);
            assert!(run(&mut check, rocking(20_000, 0.3, 4.0, 57.3)).is_some(), "carrier {c}");
        }
        let mut drone = GyroUnitsCheck::for_carrier(3, G);
        assert_eq!(run(&mut drone, rocking(20_000, 0.3, 4.0, 57.3)), None);
        // It still judges the blocks (the median is there to read), and over range still counts.
        assert!(drone.median_ratio().is_some_and(|m| m < 0.03));
        for i in 0..10 {
            drone.push(&ImuSample::new(200_000_000_000 + i * DT_NS, [0.0, 0.0, G], [40.0, 0.0, 0.0]));
        }
        assert!(matches!(drone.verdict(), Some(GyroUnitsEvidence::OverRange { samples: 10, .. })));
    }
}
