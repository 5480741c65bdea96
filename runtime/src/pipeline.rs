//! The sample-to-pose pipeline: validation -> EKF propagation -> ring -> window -> network ->
//! segment observations -> EKF update. The same code path serves replay and live streams.
//!
//! # Segments and clones
//! Windows of T samples arrive every S = T/2 samples. Of each window only the middle half
//! `[T/4, 3T/4)` is used, split into `segments_per_window` segments bounded by clones; because
//! S = T/2 these middle halves tile the timeline exactly, so each IMU sample's network output
//! enters the filter once, and always from the part of a window with the most context on both
//! sides. For mosaic-v1 (T = 500, S = 250, 2 segments) clones are taken every 125 samples
//! (0.625 s) and a window's update covers samples 125..375 of it; at most three clones are live
//! at an update, so the default clone window N = 4 suffices.
//!
//! # Bad input
//! Non-finite samples, samples beyond any IMU's range (the filter's `max_abs_acc_mps2` /
//! `max_abs_gyro_rps`: a corrupt reading) and samples whose timestamp does not advance are
//! dropped and counted.
//! A sample more than `max_gap_s` after the last one taken is held until the next one comes
//! ([`GapHold`]): if that one lies between the two, the held sample was stamped ahead (a glitched
//! timestamp) and is dropped (`dropped_stamped_ahead`); otherwise it started a real gap, and is
//! dropped as well (`dropped_after_gap`: one sample interval more of the gap), and the gap
//! restarts the window at the next sample (the ring is cleared; propagation bridges the gap when
//! the filter accepts it, otherwise the filter is re-initialised from its current state).
//! A clock that jumps back (a device that restarted its clock, or samples stamped far ahead two
//! or more in a row) shows as a run of samples that advance among themselves but not past the
//! last one taken: [`CLOCK_JUMP_SAMPLES`] of them, more than [`CLOCK_JUMP_MIN_S`] behind, and the
//! pipeline takes the new time base (`ClockJump`: the filter re-initialised from its own state,
//! the window restarted). A window whose time span is not the model's (a stream at another rate
//! than the manifest's `rate_hz`) gives no update. A gyroscope that does not look like it reads
//! rad/s (`crate::units`) is reported once (`GyroUnitsSuspect`). Filter faults are reported as
//! events; poses are never non-finite.

use nalgebra::{Isometry3, Matrix3, Translation3, UnitQuaternion, Vector3};

use crate::ekf::measurement::aggregate_uniform;
use crate::ekf::propagation::{POS, THETA, VEL};
use crate::ekf::{
    Ekf, EkfConfig, EkfError, StaticInit, StaticInitProblem, StillnessDetector, UpdateOutcome, ZuptConfig,
};
use crate::imu::{ClockJumpDetector, GapHold, HeldSample, ImuSample};
use crate::model::{MosaicModel, K};
use crate::ring::SampleRing;
use crate::units::{GyroUnitsCheck, GyroUnitsEvidence};
use crate::Error;

/// Ring capacity (samples): at least the model's window.
pub const RING_CAP: usize = 1024;
/// Static-initialisation accumulator capacity (samples): a still half-second at 200 Hz. (A full
/// second missed the foot-mounted walk's only still period, half a second before the first
/// step, and the relaxed start from a walking second's mean tilted the filter.)
pub const STATIC_CAP: usize = 100;
/// Gravity tolerance of the relaxed static initialisation (m/s^2): the mean specific force of a
/// moving IMU is gravity plus its mean acceleration.
const RELAXED_GRAVITY_TOLERANCE_MPS2: f64 = 5.0;
pub use crate::imu::{CLOCK_JUMP_MIN_S, CLOCK_JUMP_SAMPLES};

/// Pipeline configuration.
#[derive(Debug, Clone)]
pub struct PipelineConfig {
    /// Expected carrier (index into [`crate::bundle::CARRIERS`]): picks Lambda_c and the
    /// mismatch score.
    pub carrier: usize,
    /// Filter configuration.
    pub ekf: EkfConfig,
    /// Apply network updates (false: IMU-only dead reckoning through the same filter).
    pub updates: bool,
    /// Clone-bounded segments per window's used middle half.
    pub segments_per_window: usize,
    /// A timestamp gap above this restarts the window (s).
    pub max_gap_s: f64,
    /// Window geometry used without a model: (T, S).
    pub window_without_model: (usize, usize),
    /// Without a model: leave due windows pending for [`Pipeline::apply_window`] (velocities
    /// from elsewhere: another network runtime, or ground truth in tests) instead of skipping.
    pub external_velocity: bool,
    /// A reading at or beyond this magnitude on any accelerometer axis counts as saturated
    /// (m/s^2; 16 g parts clip at ~156.9).
    pub acc_saturation_mps2: f64,
    /// Saturation threshold of the gyroscope (rad/s; 2000 deg/s parts clip at ~34.9).
    pub gyro_saturation_rps: f64,
    /// After this many consecutive segment updates over the gate (rejected, or accepted only with
    /// inflated noise), the filter's covariance is re-initialised around its current state: a
    /// run of them means the filter itself is inconsistent (e.g. after a bias jump).
    pub max_consecutive_rejections: u32,
    /// Static initialisation waits this long for a still half-second before it relaxes (s).
    pub static_init_timeout_s: f64,
    /// Zero-velocity updates while the IMU reads still, for the carriers it lists
    /// ([`crate::ekf::zupt`]; default: pedestrian and quadruped). They use the IMU alone, so dead
    /// reckoning (`updates = false`) keeps them; [`ZuptConfig::off`] turns them off.
    pub zero_velocity: ZuptConfig,
    /// IMU rate the network was trained at, Hz (the bundle's `rate_hz`, which
    /// [`PipelineConfig::with_bundle_calibration`] copies): a window's T samples should span
    /// (T - 1) / `model_rate_hz` seconds.
    pub model_rate_hz: f64,
    /// A window whose time span is off (T - 1) / `model_rate_hz` by more than this fraction gives
    /// no update, counted in `windows_skipped_rate` (event `RateMismatch`): the stream is not at
    /// the model's rate (a 400 Hz IMU would hand the network 1.25 s of motion as 2.5 s), or the
    /// window lost a tenth of its time to bridged gaps. The filter still propagates every sample.
    pub window_span_tolerance: f64,
}

/// Filter tuning used by the pipeline: the EKF defaults with
/// - a per-sample accelerometer noise of 0.3 m/s^2. Datasheet white noise (ADIS16448:
///   0.0283 m/s^2 per sample at 200 Hz) leaves out vibration (rotors, engines, footfalls) and
///   integration error; with it the filter becomes overconfident and its chi-square gate rejects
///   even ground-truth segment velocities on EuRoC V1_01 (measured: 19 of 226 accepted, ATE
///   982 m), while 0.3 m/s^2 accepts all 226 and tracks to 0.09 m ATE over 58 m
///   (`tests/pipeline_oracle.rs`);
/// - an unknown-bias gyroscope sigma of 0.005 rad/s (0.29 deg/s, the order of a consumer MEMS
///   gyroscope's turn-on bias) for starts in motion, and 0.001 rad/s after a bias measured still;
/// - robust gating by noise inflation up to 100x (sigma x10) instead of rejection.
///
/// The last two were chosen on the filter-tuning suite (training recordings and simulation,
/// `convert_eval --set tune`; never the evaluation sequences), network in the loop, mean ATE /
/// distance before -> after: quadrotor flights 90 % -> 11.7 % (the 0.001 rad/s bias sigma left
/// the filter unable to absorb the flight IMU's bias; its gate then rejected a third of the
/// updates and the state ran free between them), hand-held trials 41 % -> 25 %. A rejected
/// segment leaves the velocity to IMU integration alone, which costs more than a down-weighted
/// one; a cap of 10x instead of 100x changed only two updates there.
pub fn default_filter_config() -> EkfConfig {
    EkfConfig {
        acc_noise_mps2: 0.3,
        init_sigma_gyro_bias_rps: 5e-3,
        static_init_sigma_gyro_bias_rps: 1e-3,
        gate_max_inflation: 100.0,
        ..EkfConfig::default()
    }
}

impl PipelineConfig {
    /// For a network that runs elsewhere, on `model` (an [`crate::inference_worker::InferenceWorker`]
    /// thread): external-velocity mode with that model's window geometry, as `Pipeline::new`
    /// takes it from a model it owns (T, T/2).
    pub fn for_model_elsewhere(mut self, model: &crate::model::MosaicModel) -> Self {
        self.external_velocity = true;
        self.window_without_model = (model.window(), model.window() / 2);
        self
    }

    /// The zero-velocity switches of the CLI (`--no-zupt`, `--keep-stance-segments`) and the C
    /// interface (`MOSAIC_NO_ZUPT`, `MOSAIC_KEEP_STANCE_SEGMENTS`): `off` turns the updates off
    /// for every carrier, `keep_stance_segments` keeps the network's segment updates over a
    /// segment in which a zero-velocity update was applied.
    pub fn with_zero_velocity_switches(mut self, off: bool, keep_stance_segments: bool) -> Self {
        if off {
            self.zero_velocity = ZuptConfig::off();
        }
        if keep_stance_segments {
            self.zero_velocity.skip_segments_with_stance = false;
        }
        self
    }

    /// Applies a bundle's filter calibration (per-carrier Lambda_c) when its manifest has one,
    /// and its IMU rate (`model_rate_hz`).
    pub fn with_bundle_calibration(mut self, bundle: &crate::bundle::Bundle) -> Self {
        if let Some(l) = bundle.ekf_lambda() {
            self.ekf.lambda = l;
        }
        self.model_rate_hz = bundle.manifest.rate_hz;
        self
    }
}

impl Default for PipelineConfig {
    fn default() -> Self {
        Self {
            carrier: 3,
            ekf: default_filter_config(),
            updates: true,
            segments_per_window: 2,
            max_gap_s: 0.05,
            window_without_model: (500, 250),
            external_velocity: false,
            acc_saturation_mps2: 156.0,
            gyro_saturation_rps: 34.5,
            max_consecutive_rejections: 8,
            static_init_timeout_s: 3.0,
            zero_velocity: ZuptConfig::default(),
            model_rate_hz: 200.0,
            window_span_tolerance: 0.1,
        }
    }
}

/// Where the pipeline is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// Waiting for a still period (static initialisation) or an external initial state.
    Initialising,
    /// Estimating.
    Running,
}

/// One output pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseEstimate {
    pub t_ns: i64,
    /// Position, world frame (z up), m.
    pub p_w_m: Vector3<f64>,
    /// Attitude R_B^W.
    pub q_wb: UnitQuaternion<f64>,
    /// Velocity, world frame, m/s.
    pub v_w_mps: Vector3<f64>,
    /// 1-sigma of the position error per world axis (x, y, z), m: square roots of the filter
    /// covariance's diagonal. What a consumer fusing this pose with other sensors weights it by.
    pub p_sigma_m: Vector3<f64>,
    /// Position covariance, world frame, m^2: the filter's 3x3 position block (`p_sigma_m` is
    /// the square root of its diagonal). For consistency checks (NEES) and for fusing the pose
    /// with its correlations.
    pub p_cov_m2: Matrix3<f64>,
    /// 1-sigma of the velocity error per world axis, m/s.
    pub v_sigma_mps: Vector3<f64>,
    /// 1-sigma of the attitude error about each world axis, rad (the filter's error state is the
    /// world-frame left perturbation `R <- Exp(dtheta) R`; z is the heading).
    pub att_sigma_rad: Vector3<f64>,
    pub phase: Phase,
    /// True when a window update was applied at this sample.
    pub updated: bool,
    /// Position in the odometry frame O, m: the world frame moved by every correction the filter
    /// has applied (window and zero-velocity updates, a restart, a given state), so that this
    /// position never jumps. It drifts as dead reckoning between corrections would, and is what a
    /// controller differentiates or closes a loop on (the `odom` frame of ROS REP-105, with the
    /// world frame as `map`). O is the world frame until the first correction;
    /// [`Pipeline::odom_from_world`] maps world to O.
    pub p_o_m: Vector3<f64>,
    /// Attitude in the odometry frame, R_B^O (continuous as `p_o_m` is).
    pub q_ob: UnitQuaternion<f64>,
    /// Velocity in the odometry frame, m/s (`v_w_mps` rotated into O).
    pub v_o_mps: Vector3<f64>,
}

/// A quaternion whose norm is this far from 1 is refused rather than normalised
/// ([`InitialState::new`]): a zero or garbage quaternion, not rounding.
pub const QUATERNION_NORM_TOLERANCE: f64 = 0.1;

/// A known state to start the filter from, checked ([`Pipeline::init_at`]): a vehicle already
/// driving, a drone launched in flight, a sequence with ground truth at its first sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InitialState {
    /// Time the state holds at, ns (the IMU's clock).
    pub t_ns: i64,
    /// Attitude R_B^W (body to world, world z up).
    pub q_wb: UnitQuaternion<f64>,
    /// Velocity of the IMU body, world frame, m/s.
    pub v_w_mps: Vector3<f64>,
    /// Position of the IMU body, world frame, m.
    pub p_w_m: Vector3<f64>,
}

/// Why an initial state is refused.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum InitialStateError {
    /// NaN or infinity in the quaternion, velocity or position.
    #[error("a non-finite value (q_wb w x y z {q_wxyz:?}, v_w_mps {v_w_mps:?}, p_w_m {p_w_m:?})")]
    NonFinite { q_wxyz: [f64; 4], v_w_mps: [f64; 3], p_w_m: [f64; 3] },
    /// The quaternion's norm is more than [`QUATERNION_NORM_TOLERANCE`] off 1.
    #[error("the attitude quaternion's norm is {norm:.4}, not 1 (a quaternion w x y z of R_B^W is expected)")]
    QuaternionNorm { norm: f64 },
}

impl InitialState {
    /// Checks and builds a state from plain arrays: attitude R_B^W as w x y z (normalised when
    /// within [`QUATERNION_NORM_TOLERANCE`] of unit norm), velocity and position in the world frame.
    pub fn new(t_ns: i64, q_wxyz: [f64; 4], v_w_mps: [f64; 3], p_w_m: [f64; 3]) -> Result<Self, InitialStateError> {
        if !q_wxyz.iter().chain(&v_w_mps).chain(&p_w_m).all(|x| x.is_finite()) {
            return Err(InitialStateError::NonFinite { q_wxyz, v_w_mps, p_w_m });
        }
        let q = nalgebra::Quaternion::new(q_wxyz[0], q_wxyz[1], q_wxyz[2], q_wxyz[3]);
        if (q.norm() - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
            return Err(InitialStateError::QuaternionNorm { norm: q.norm() });
        }
        Ok(Self {
            t_ns,
            q_wb: UnitQuaternion::from_quaternion(q),
            v_w_mps: Vector3::from(v_w_mps),
            p_w_m: Vector3::from(p_w_m),
        })
    }
}

/// Counters of everything that happened (reported in `metrics.json` and the live status).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct PipelineCounters {
    pub samples_in: u64,
    pub samples_used: u64,
    pub dropped_non_finite: u64,
    /// Samples with a component beyond the filter's `max_abs_acc_mps2` / `max_abs_gyro_rps`
    /// ([`crate::imu::MAX_ABS_ACC_MPS2`]: beyond any IMU's range, a corrupt reading), dropped.
    pub dropped_out_of_range: u64,
    pub dropped_time_not_advancing: u64,
    /// Times the stream's clock jumped back and its new time base was taken
    /// ([`EventKind::ClockJump`]; the run's samples before the one that made it are in
    /// `dropped_time_not_advancing`).
    pub clock_jumps: u64,
    /// Samples more than `max_gap_s` after the last one taken whose next sample came between
    /// the two (a glitched timestamp: [`crate::imu::GapHold`]), dropped. Taken, each would have
    /// restarted the window (and past 100 ms the filter), and the samples after it would have
    /// been behind it, dropped until the stream passed it or a clock jump.
    pub dropped_stamped_ahead: u64,
    /// Samples held as [`dropped_stamped_ahead`]'s are (more than `max_gap_s` after the last one
    /// taken) whose next sample did not come between the two: the first sample after a real gap,
    /// dropped. The gap (`gaps`) restarts the window at the sample after it.
    ///
    /// [`dropped_stamped_ahead`]: PipelineCounters::dropped_stamped_ahead
    pub dropped_after_gap: u64,
    /// 1 while a sample is held for the next one to tell whether it was stamped ahead or came
    /// after a gap ([`crate::imu::GapHold`]), else 0. A stream that ends with one held leaves it
    /// here: counted in `samples_in`, neither taken nor dropped.
    pub held_unresolved: u64,
    /// Samples at or before the time of a state given by [`Pipeline::init_from_state`], pushed
    /// before the first sample after it (the state already holds them): dropped, but not counted
    /// as bad input in `dropped_time_not_advancing`. A resampled stream gives one or two when the
    /// state is given at an input sample's time, since its grid lags by the low-pass's delay.
    pub dropped_before_initial_state: u64,
    pub gaps: u64,
    pub filter_rejected_samples: u64,
    pub filter_restarts: u64,
    pub windows: u64,
    pub updates_accepted: u64,
    /// Accepted updates whose measurement noise was inflated to pass the gate (counted in
    /// `updates_accepted` too).
    pub updates_inflated: u64,
    pub updates_rejected_gate: u64,
    pub updates_rejected_invalid: u64,
    pub segments_missing_clone: u64,
    pub model_errors: u64,
    pub filter_faults: u64,
    pub saturated_samples: u64,
    pub windows_skipped_saturation: u64,
    /// Windows not used because their time span is not the model's ([`PipelineConfig::window_span_tolerance`]).
    pub windows_skipped_rate: u64,
    pub rejection_resets: u64,
    /// Zero-velocity updates applied (the IMU read still; see [`PipelineConfig::zero_velocity`]).
    pub zero_velocity_accepted: u64,
    /// Zero-velocity updates rejected by their gate (still IMU, but a confident non-zero velocity)
    /// or as degenerate.
    pub zero_velocity_rejected: u64,
    /// Network segment updates not applied because a zero-velocity update was applied within the
    /// segment ([`ZuptConfig::skip_segments_with_stance`]).
    pub segments_skipped_still: u64,
}

/// What happened, for the event log ([`Pipeline::events`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum EventKind {
    /// A sample with NaN/Inf was dropped.
    DroppedNonFinite,
    /// A sample beyond the filter's `max_abs_acc_mps2` / `max_abs_gyro_rps` (beyond any IMU's
    /// range: a corrupt reading) was dropped.
    DroppedOutOfRange,
    /// A sample whose timestamp did not advance (duplicate or out of order) was dropped.
    DroppedTimeNotAdvancing,
    /// The stream's clock jumped back ([`CLOCK_JUMP_SAMPLES`] samples behind the last one taken,
    /// by more than [`CLOCK_JUMP_MIN_S`]): its new time base was taken, the filter re-initialised
    /// from its own state and the window restarted.
    ClockJump,
    /// A sample stamped more than `max_gap_s` ahead of the one before and the one after it was
    /// dropped (its time is that sample's).
    DroppedStampedAhead,
    /// A gap longer than `max_gap_s`: the window restarted.
    GapWindowRestart,
    /// The filter refused a sample (gap too long to bridge, out of range): re-initialised from
    /// its current state.
    FilterRestart,
    /// A saturated reading was seen: windows containing it are not used for updates.
    Saturated,
    /// A window's time span is not the model's (the stream is not at the model's IMU rate): it
    /// gives no update. Logged at the first such window after one that matched.
    RateMismatch,
    /// Too many consecutive updates over the gate (rejected or inflated): covariance
    /// re-initialised around the state.
    RejectionReset,
    /// No still half-second within `static_init_timeout_s`: initialised from the last half-second's mean
    /// specific force anyway (roll/pitch less accurate; gyro bias left to the filter).
    StaticInitRelaxed,
    /// Static initialisation cannot start even relaxed: the mean specific force is not gravity
    /// (an accelerometer in g or in raw counts, say). Logged once; [`Pipeline::init_problem`]
    /// gives the measured magnitude.
    StaticInitGravityMismatch,
    /// The filter detected a health fault and applied its recovery policy.
    FilterFault,
    /// The network failed on a window (the window was skipped).
    ModelError,
    /// The gyroscope does not look like it reads rad/s (deg/s, say: [`crate::units`]). Logged
    /// once; [`Pipeline::gyro_units_problem`] gives the evidence. The stream is used as it comes.
    GyroUnitsSuspect,
}

/// One logged event.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct PipelineEvent {
    /// Time of the sample that triggered it, ns.
    pub t_ns: i64,
    pub kind: EventKind,
}

/// Per-window information of the last window (routing, mismatch).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct WindowInfo {
    /// Time of the window's last sample, ns.
    pub t_end_ns: i64,
    /// Routing weights (vehicle, pedestrian, quadruped, drone).
    pub weights: [f32; 4],
    /// 1 - weight of the expected carrier.
    pub mismatch: f32,
    /// Yaw of the window's L0 frame, rad.
    pub psi0_rad: f64,
    /// Ring index of the window's first sample.
    pub start_index: u64,
}

/// The router's weights over a run: call [`RoutingTally::observe`] after every push (or applied
/// inference result); it counts each window the pipeline ran once, inline or from a worker.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RoutingTally {
    /// Windows counted.
    pub windows: u64,
    /// Sum of their routing weights (vehicle, pedestrian, quadruped, drone).
    sum: [f64; 4],
    /// The pipeline's window counter at the last observation.
    seen: u64,
    /// The last window counted.
    pub last_window: Option<WindowInfo>,
}

impl RoutingTally {
    /// Counts the pipeline's last window if it ran a new one since the previous call.
    pub fn observe<const N: usize>(&mut self, p: &Pipeline<N>) {
        let c = p.counters().windows;
        if c == self.seen {
            return;
        }
        self.seen = c;
        if let Some(w) = p.last_window() {
            for (a, b) in self.sum.iter_mut().zip(w.weights) {
                *a += f64::from(b);
            }
            self.windows += 1;
            self.last_window = Some(w);
        }
    }

    /// Mean routing weights over the windows counted (zeros before the first).
    pub fn mean_weights(&self) -> [f64; 4] {
        if self.windows == 0 {
            return [0.0; 4];
        }
        self.sum.map(|v| v / self.windows as f64)
    }
}

/// The pipeline. `N` is the EKF clone window.
#[derive(Debug)]
pub struct Pipeline<const N: usize = 4> {
    cfg: PipelineConfig,
    model: Option<MosaicModel>,
    ekf: Ekf<N>,
    ring: SampleRing<RING_CAP>,
    static_init: StaticInit<STATIC_CAP>,
    static_first_t_ns: Option<i64>,
    /// Why the last static-initialisation attempt failed (None once running).
    init_problem: Option<StaticInitProblem>,
    /// `StaticInitGravityMismatch` has been logged.
    gravity_mismatch_logged: bool,
    /// Whether the gyroscope reads rad/s, judged from every sample in either phase.
    gyro_units: GyroUnitsCheck,
    /// Stillness detector for the zero-velocity updates (fed only when they are enabled).
    still: StillnessDetector,
    phase: Phase,
    window: usize,
    seg_len: usize,
    quarter: usize,
    /// Ring index of the first sample after the last restart.
    epoch_start: u64,
    /// Ring index the next pushed sample gets.
    next_index: u64,
    last_t_ns: Option<i64>,
    /// Samples behind `last_t_ns`: a clock that jumped back? (Those before the one that makes a
    /// new time base are dropped and counted in `dropped_time_not_advancing`.)
    clock_jump: ClockJumpDetector,
    /// A sample more than `max_gap_s` after `last_t_ns`, held until the next one tells a gap
    /// from a stamp ahead.
    gap_hold: GapHold,
    /// A state was given ([`Pipeline::init_from_state`]) and no sample after it pushed yet:
    /// `last_t_ns` is the state's time.
    at_given_state: bool,
    counters: PipelineCounters,
    last_window: Option<WindowInfo>,
    /// The window waiting for external velocities: its last sample's ring index, its L0 yaw
    /// (rad) and its last sample's time (ns).
    pending: Option<(u64, f64, i64)>,
    /// Ring index of the last saturated sample, if any.
    last_saturated: Option<u64>,
    /// The last window's span was off the model's (`RateMismatch` already logged).
    rate_mismatched: bool,
    consecutive_rejections: u32,
    /// Position uncertainty carried over filter restarts, world frame, m^2 (see `restart_filter`):
    /// added to the filter's own position covariance in every pose.
    carried_p_cov_m2: Matrix3<f64>,
    events: heapless::HistoryBuf<PipelineEvent, 64>,
    /// Per recent clone: (its ring index, `zero_velocity_accepted` at that sample), so that the
    /// zero-velocity updates within a segment are the difference between its two clones.
    clone_zupts: heapless::HistoryBuf<(u64, u64), CLONE_ZUPT_HISTORY>,
    /// World to odometry frame ([`PoseEstimate::p_o_m`]): every correction `C` of the body pose
    /// (`X_after = C X_before`) is composed in as `T <- T C^-1`, so that `T X` is continuous.
    odom_from_world: Isometry3<f64>,
    /// The filter's body-to-world pose at the last pose returned, if any.
    last_out: Option<Isometry3<f64>>,
}

/// The static-initialisation problem inside a filter error, if it is one.
fn problem_of(e: EkfError) -> Option<StaticInitProblem> {
    match e {
        EkfError::StaticInit(p) => Some(p),
        _ => None,
    }
}

/// Clones remembered for [`ZuptConfig::skip_segments_with_stance`]: a window's segments end at
/// most three clones back (more if inference runs behind), and the filter keeps at most `N`.
const CLONE_ZUPT_HISTORY: usize = 16;

/// A window waiting for external velocities ([`PipelineConfig::external_velocity`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PendingWindow {
    /// Ring index of the window's first sample (samples counted since the pipeline started).
    pub start_index: u64,
    /// Window length, samples.
    pub len: usize,
    /// Yaw of the window's L0 frame (filter attitude at its first sample), rad.
    pub psi0_rad: f64,
}

impl<const N: usize> Pipeline<N> {
    /// Builds the pipeline. Without a model (or with `updates = false`) it dead-reckons.
    pub fn new(model: Option<MosaicModel>, cfg: PipelineConfig) -> Result<Self, Error> {
        let (window, stride) = match &model {
            Some(m) => (m.window(), m.window() / 2),
            None => cfg.window_without_model,
        };
        if window % 4 != 0 || stride * 2 != window {
            return Err(Error::Config(format!(
                "window {window} must be a multiple of 4 with stride = window/2 (got {stride})"
            )));
        }
        let quarter = window / 4;
        let spw = cfg.segments_per_window.max(1);
        if (window / 2) % spw != 0 {
            return Err(Error::Config(format!("segments_per_window {spw} must divide window/2 = {}", window / 2)));
        }
        if cfg.carrier >= 4 {
            return Err(Error::Config(format!("carrier index {} out of range 0..4", cfg.carrier)));
        }
        if !(cfg.model_rate_hz.is_finite() && cfg.model_rate_hz > 0.0) {
            return Err(Error::Config(format!("model_rate_hz {} must be a positive rate", cfg.model_rate_hz)));
        }
        if !(cfg.window_span_tolerance > 0.0 && cfg.window_span_tolerance < 1.0) {
            return Err(Error::Config(format!(
                "window_span_tolerance {} must be a fraction in (0, 1)",
                cfg.window_span_tolerance
            )));
        }
        let ring = SampleRing::new(window, stride).map_err(|e| Error::Config(e.to_string()))?;
        let ekf = Ekf::new(cfg.ekf).map_err(Error::Filter)?;
        cfg.zero_velocity.validate().map_err(Error::Filter)?;
        Ok(Self {
            still: StillnessDetector::new(cfg.zero_velocity, cfg.ekf.gravity_mps2),
            model,
            ekf,
            ring,
            static_init: StaticInit::new(0.5, 0.1, 1.5),
            static_first_t_ns: None,
            init_problem: None,
            gravity_mismatch_logged: false,
            gyro_units: GyroUnitsCheck::for_carrier(cfg.carrier, cfg.ekf.gravity_mps2),
            phase: Phase::Initialising,
            window,
            seg_len: (window / 2) / spw,
            quarter,
            epoch_start: 0,
            next_index: 0,
            last_t_ns: None,
            clock_jump: ClockJumpDetector::default(),
            gap_hold: GapHold::default(),
            at_given_state: false,
            counters: PipelineCounters::default(),
            last_window: None,
            pending: None,
            last_saturated: None,
            rate_mismatched: false,
            consecutive_rejections: 0,
            carried_p_cov_m2: Matrix3::zeros(),
            odom_from_world: Isometry3::identity(),
            last_out: None,
            events: heapless::HistoryBuf::new(),
            clone_zupts: heapless::HistoryBuf::new(),
            cfg,
        })
    }

    /// Starts from a known state (e.g. ground truth at the first sample), zero biases: attitude
    /// R_B^W, velocity and position in the world frame (z up) at `t_ns`. Samples pushed next
    /// at or before `t_ns` are dropped and counted in
    /// [`PipelineCounters::dropped_before_initial_state`]; the first one after it is propagated
    /// from the state.
    pub fn init_from_state(
        &mut self,
        t_ns: i64,
        q_wb: UnitQuaternion<f64>,
        v_w_mps: Vector3<f64>,
        p_w_m: Vector3<f64>,
    ) -> Result<(), Error> {
        self.ekf
            .init_from_state(t_ns, q_wb, v_w_mps, p_w_m, Vector3::zeros(), Vector3::zeros())
            .map_err(Error::Filter)?;
        self.restart_epoch();
        self.carried_p_cov_m2 = Matrix3::zeros();
        self.last_t_ns = Some(t_ns);
        self.clock_jump.reset();
        self.gap_hold.clear();
        self.at_given_state = true;
        self.phase = Phase::Running;
        Ok(())
    }

    /// [`Pipeline::init_from_state`] from a checked [`InitialState`].
    pub fn init_at(&mut self, s: &InitialState) -> Result<(), Error> {
        self.init_from_state(s.t_ns, s.q_wb, s.v_w_mps, s.p_w_m)
    }

    fn restart_epoch(&mut self) {
        self.ring.clear();
        self.still.reset();
        self.epoch_start = self.next_index;
    }

    /// The configuration it runs with.
    pub fn config(&self) -> &PipelineConfig {
        &self.cfg
    }

    /// The current phase.
    pub fn phase(&self) -> Phase {
        self.phase
    }
    /// While initialising: why the static initialisation has not started yet (too few samples,
    /// not still, or a specific force that is not gravity, with the measured values). None once
    /// running. A stream that stays in [`Phase::Initialising`] with
    /// [`StaticInitProblem::GravityMismatch`] is in the wrong units (the wire and
    /// [`ImuSample`] carry m/s^2 and rad/s).
    pub fn init_problem(&self) -> Option<StaticInitProblem> {
        match self.phase {
            Phase::Initialising => self.init_problem,
            Phase::Running => None,
        }
    }
    /// Why the gyroscope looks like it is not in rad/s (a deg/s gyroscope read as rad/s turns the
    /// filter 57 times too fast), once [`crate::units::GyroUnitsCheck`] has seen enough motion
    /// to say so; None otherwise. The pipeline goes on with the stream as it comes.
    pub fn gyro_units_problem(&self) -> Option<GyroUnitsEvidence> {
        self.gyro_units.verdict()
    }
    /// Counters so far (filter counters folded in).
    pub fn counters(&self) -> PipelineCounters {
        PipelineCounters { held_unresolved: u64::from(self.gap_hold.is_holding()), ..self.counters }
    }
    /// The filter.
    pub fn ekf(&self) -> &Ekf<N> {
        &self.ekf
    }
    /// The model, when present.
    pub fn model(&self) -> Option<&MosaicModel> {
        self.model.as_ref()
    }
    /// Mutable model access (theta swaps between windows).
    pub fn model_mut(&mut self) -> Option<&mut MosaicModel> {
        self.model.as_mut()
    }
    /// Information on the last window run.
    pub fn last_window(&self) -> Option<WindowInfo> {
        self.last_window
    }
    /// Window length in samples.
    pub fn window_len(&self) -> usize {
        self.window
    }
    /// The last 64 events, oldest first.
    pub fn events(&self) -> impl Iterator<Item = &PipelineEvent> + '_ {
        self.events.oldest_ordered()
    }

    fn event(&mut self, t_ns: i64, kind: EventKind) {
        self.events.write(PipelineEvent { t_ns, kind });
    }

    /// The filter's body-to-world pose now.
    fn body_to_world(&self) -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::from(self.ekf.position_w_m()), self.ekf.attitude())
    }

    /// Composes the corrections applied since the last pose into the odometry frame: the pose
    /// moved from `last_out` to `before` (before this sample's propagation: results applied
    /// between two samples, a given state) and from `propagated` to now (within this sample:
    /// zero-velocity and window updates, a restart). Only the propagation, `before` to
    /// `propagated`, is motion.
    /// Returns the body pose now (the pose's position and attitude).
    fn absorb_corrections(&mut self, before: &Isometry3<f64>, propagated: &Isometry3<f64>) -> Isometry3<f64> {
        let now = self.body_to_world();
        let mut t = self.odom_from_world;
        // A pose that did not move is no correction, and is left out: without corrections the
        // odometry frame stays the world frame exactly, not to rounding.
        let mut corrected = false;
        if let Some(last) = self.last_out.filter(|last| last != before) {
            t = t * last * before.inverse();
            corrected = true;
        }
        if propagated != &now {
            t = t * propagated * now.inverse();
            corrected = true;
        }
        t.rotation.renormalize();
        // A correction that is not finite would be one of a pose that is not: the filter is
        // restarted for that (`pose_is_finite`), and the odometry frame is kept as it was.
        let finite = t.translation.vector.iter().chain(t.rotation.coords.iter()).all(|v| v.is_finite());
        if corrected && finite {
            self.odom_from_world = t;
        }
        self.last_out = Some(now);
        now
    }

    /// World to odometry frame ([`PoseEstimate::p_o_m`]): `p_o = T p_w`, `R_B^O = T.rotation R_B^W`.
    /// The identity until the filter first corrects its pose; it changes at every correction
    /// (the world-frame pose jumps there, the odometry-frame pose does not).
    pub fn odom_from_world(&self) -> Isometry3<f64> {
        self.odom_from_world
    }

    /// The pose at `body` (the filter's body-to-world pose now).
    fn pose(&self, t_ns: i64, updated: bool, body: &Isometry3<f64>) -> PoseEstimate {
        let d = self.ekf.covariance_diag();
        // A covariance diagonal is non-negative; max(0) keeps a rounding-level negative from a NaN.
        let sigma =
            |at: usize| Vector3::new(d[at].max(0.0).sqrt(), d[at + 1].max(0.0).sqrt(), d[at + 2].max(0.0).sqrt());
        let p_cov_m2 = self.ekf.covariance_current().fixed_view::<3, 3>(POS, POS) + self.carried_p_cov_m2;
        let (p_w_m, q_wb, v_w_mps) = (body.translation.vector, body.rotation, self.ekf.velocity_w_mps());
        let t = &self.odom_from_world;
        PoseEstimate {
            t_ns,
            p_w_m,
            q_wb,
            v_w_mps,
            p_o_m: t.transform_point(&nalgebra::Point3::from(p_w_m)).coords,
            q_ob: t.rotation * q_wb,
            v_o_mps: t.rotation * v_w_mps,
            p_sigma_m: p_cov_m2.diagonal().map(|v| v.max(0.0).sqrt()),
            p_cov_m2,
            v_sigma_mps: sigma(VEL),
            att_sigma_rad: sigma(THETA),
            phase: self.phase,
            updated,
        }
    }

    /// Feeds one body-frame sample. Returns the pose after it, or `None` while initialising or
    /// when the sample was dropped (counted) or is held ([`GapHold`]). Each pose is of the
    /// sample pushed.
    pub fn push(&mut self, s: &ImuSample) -> Option<PoseEstimate> {
        self.counters.samples_in += 1;
        if !s.is_finite() {
            self.counters.dropped_non_finite += 1;
            self.event(s.t_ns, EventKind::DroppedNonFinite);
            return None;
        }
        if !s.within(self.cfg.ekf.max_abs_acc_mps2, self.cfg.ekf.max_abs_gyro_rps) {
            // Beyond any IMU's range: a corrupt reading, dropped as a NaN is (its time not taken).
            self.counters.dropped_out_of_range += 1;
            self.event(s.t_ns, EventKind::DroppedOutOfRange);
            return None;
        }
        // Whether the sample held before this one started a real gap.
        let mut after_gap = false;
        if let Some(last) = self.last_t_ns {
            match self.gap_hold.resolve(s.t_ns, last) {
                HeldSample::None => {}
                HeldSample::StampedAhead(h) => {
                    self.counters.dropped_stamped_ahead += 1;
                    self.event(h.t_ns, EventKind::DroppedStampedAhead);
                }
                HeldSample::AfterGap(_) => {
                    self.counters.dropped_after_gap += 1;
                    after_gap = true;
                }
            }
        }
        if let Some(last) = self.last_t_ns {
            if s.t_ns <= last {
                if self.at_given_state {
                    self.counters.dropped_before_initial_state += 1;
                    return None;
                }
                let max_gap_ns = (self.cfg.max_gap_s * 1e9) as i64;
                if !self.clock_jump.behind(s.t_ns, last, max_gap_ns) {
                    self.counters.dropped_time_not_advancing += 1;
                    self.event(s.t_ns, EventKind::DroppedTimeNotAdvancing);
                    return None;
                }
                if !self.start_time_base(s.t_ns) {
                    return None;
                }
            } else if (s.t_ns - last) as f64 * 1e-9 > self.cfg.max_gap_s {
                if !after_gap {
                    // A gap, or a sample stamped ahead: the next sample tells.
                    self.gap_hold.hold(*s);
                    return None;
                }
                self.counters.gaps += 1;
                self.event(s.t_ns, EventKind::GapWindowRestart);
                self.restart_epoch();
            }
        }
        self.last_t_ns = Some(s.t_ns);
        self.clock_jump.reset();
        self.at_given_state = false;
        if self.gyro_units.push(s).is_some() {
            self.event(s.t_ns, EventKind::GyroUnitsSuspect);
        }
        match self.phase {
            Phase::Initialising => {
                self.try_static_init(s);
                None
            }
            Phase::Running => self.step(s),
        }
    }

    /// The stream's clock jumped back ([`ClockJumpDetector`]): a new time base from the sample at
    /// `t_ns`. Running, the filter restarts from its own state; initialising, the static
    /// initialisation starts over. False when the filter could not restart (the sample is then
    /// not taken).
    fn start_time_base(&mut self, t_ns: i64) -> bool {
        self.counters.clock_jumps += 1;
        self.event(t_ns, EventKind::ClockJump);
        match self.phase {
            Phase::Running => self.restart_filter(t_ns).is_ok(),
            Phase::Initialising => {
                self.static_init.clear();
                self.static_first_t_ns = None;
                self.restart_epoch();
                true
            }
        }
    }

    fn try_static_init(&mut self, s: &ImuSample) {
        let first = *self.static_first_t_ns.get_or_insert(s.t_ns);
        if let Err(e) = self.static_init.push(s.t_ns, &s.acc(), &s.gyro()) {
            self.static_init.clear();
            self.init_problem = problem_of(e);
            return;
        }
        if self.static_init.len() < STATIC_CAP {
            self.init_problem =
                Some(StaticInitProblem::NotEnoughSamples { have: self.static_init.len(), need: STATIC_CAP });
            return;
        }
        let g = self.cfg.ekf.gravity_mps2;
        let est = match self.static_init.estimate(g) {
            Ok(est) => est,
            Err(strict) if (s.t_ns - first) as f64 * 1e-9 >= self.cfg.static_init_timeout_s => {
                // Never still (e.g. a start in motion): gravity from the mean of the last
                // half-second; the gyro bias is not trusted, starts at zero with the unknown-bias sigma.
                match self.static_init.estimate_with(g, f64::INFINITY, f64::INFINITY, RELAXED_GRAVITY_TOLERANCE_MPS2) {
                    Ok(mut est) => {
                        est.bg_rps = Vector3::zeros();
                        est.bias_from_still = false;
                        self.event(s.t_ns, EventKind::StaticInitRelaxed);
                        est
                    }
                    Err(relaxed) => {
                        let relaxed = problem_of(relaxed);
                        let gravity = matches!(relaxed, Some(StaticInitProblem::GravityMismatch { .. }));
                        if gravity && !self.gravity_mismatch_logged {
                            self.gravity_mismatch_logged = true;
                            self.event(s.t_ns, EventKind::StaticInitGravityMismatch);
                        }
                        // The relaxed attempt's problem when it is the gravity (it will not pass
                        // by waiting), else the strict one's (why the IMU is not still).
                        self.init_problem = if gravity { relaxed } else { problem_of(strict) };
                        return;
                    }
                }
            }
            // Not still yet: keep sliding over the newest samples.
            Err(e) => {
                self.init_problem = problem_of(e);
                return;
            }
        };
        if self.ekf.init_static(&est).is_ok() {
            self.phase = Phase::Running;
            self.restart_epoch();
            self.carried_p_cov_m2 = Matrix3::zeros();
        }
    }

    fn step(&mut self, s: &ImuSample) -> Option<PoseEstimate> {
        let before = self.body_to_world();
        match self.ekf.propagate(s.t_ns, s.acc(), s.gyro()) {
            Ok(()) => {}
            Err(EkfError::Fault(_)) => {
                // Recovery already applied by the filter; the sample was integrated.
                self.counters.filter_faults += 1;
                self.event(s.t_ns, EventKind::FilterFault);
            }
            Err(_) => {
                self.counters.filter_rejected_samples += 1;
                self.event(s.t_ns, EventKind::FilterRestart);
                // The filter refused the sample (e.g. a gap too long to bridge): restart it from
                // its own current state so the stream continues.
                if self.restart_filter(s.t_ns).is_err() {
                    return None;
                }
            }
        }
        self.counters.samples_used += 1;
        let propagated = self.body_to_world();
        self.zero_velocity_step(s);
        let index = self.next_index;
        self.next_index += 1;
        let sat_a = self.cfg.acc_saturation_mps2;
        let sat_g = self.cfg.gyro_saturation_rps;
        if s.acc_mps2.iter().any(|v| v.abs() >= sat_a) || s.gyro_rps.iter().any(|v| v.abs() >= sat_g) {
            self.counters.saturated_samples += 1;
            if self.last_saturated.is_none_or(|l| index > l + 1) {
                self.event(s.t_ns, EventKind::Saturated);
            }
            self.last_saturated = Some(index);
        }
        let due = self.ring.push(*s, self.ekf.attitude());
        // Clone at segment boundaries: every seg_len samples from epoch_start + T/4.
        let rel = index.saturating_sub(self.epoch_start);
        if rel >= self.quarter as u64 && (rel - self.quarter as u64).is_multiple_of(self.seg_len as u64) {
            self.clone_zupts.write((index, self.counters.zero_velocity_accepted));
            if self.ekf.clone_pose(index).is_err() {
                self.counters.filter_faults += 1;
            }
        }
        let mut updated = false;
        if due {
            updated = self.run_window(index);
        }
        if !self.pose_is_finite() {
            self.counters.filter_faults += 1;
            let _ = self.restart_filter(s.t_ns);
        }
        let body = self.absorb_corrections(&before, &propagated);
        Some(self.pose(s.t_ns, updated, &body))
    }

    /// Feeds the stillness detector and applies a zero-velocity update when one is due.
    fn zero_velocity_step(&mut self, s: &ImuSample) {
        let z = &self.cfg.zero_velocity;
        if !z.enabled_for(self.cfg.carrier) || !self.ekf.is_running() || !self.still.push(&s.acc(), &s.gyro()) {
            return;
        }
        match self.ekf.update_zero_velocity(z.sigma_mps, z.chi2_gate) {
            Ok(UpdateOutcome::Accepted { .. }) => self.counters.zero_velocity_accepted += 1,
            Ok(_) => self.counters.zero_velocity_rejected += 1,
            Err(EkfError::Fault(_)) => {
                self.counters.filter_faults += 1;
                self.event(s.t_ns, EventKind::FilterFault);
            }
            Err(_) => self.counters.zero_velocity_rejected += 1,
        }
    }

    /// Whether a zero-velocity update was applied after the clone at ring index `tag_i` and up to
    /// the one at `tag_j` (false when either clone is no longer remembered).
    fn zero_velocity_between(&self, tag_i: u64, tag_j: u64) -> bool {
        let at = |tag: u64| self.clone_zupts.oldest_ordered().find(|(t, _)| *t == tag).map(|(_, n)| *n);
        matches!((at(tag_i), at(tag_j)), (Some(a), Some(b)) if b > a)
    }

    fn pose_is_finite(&self) -> bool {
        self.ekf.position_w_m().iter().chain(self.ekf.velocity_w_mps().iter()).all(|v| v.is_finite())
            && self.ekf.attitude().coords.iter().all(|v| v.is_finite())
    }

    /// Re-initialises the filter from its own state (a long gap, a run of over-gate updates).
    ///
    /// The filter starts over with its initial sigmas, 1 mm for the position by default, but a
    /// restart learns nothing about where the carrier is: the position uncertainty the filter
    /// had is carried (`carried_p_cov_m2`) and added to its own in every pose, so the reported
    /// `p_sigma_m` / `p_cov_m2` do not collapse at each restart. It stays outside the filter:
    /// its measurements see the position only through clone differences, so a common offset
    /// would change nothing there, while a variance grown over hours next to velocity and
    /// attitude terms would cost the filter's arithmetic its precision. From a non-finite state
    /// the filter starts over at the origin and nothing is carried for that epoch.
    fn restart_filter(&mut self, t_ns: i64) -> Result<(), EkfError> {
        self.counters.filter_restarts += 1;
        let finite_pose = self.pose_is_finite();
        let (q, v, p) = if finite_pose {
            (self.ekf.attitude(), self.ekf.velocity_w_mps(), self.ekf.position_w_m())
        } else {
            (UnitQuaternion::identity(), Vector3::zeros(), Vector3::zeros())
        };
        let p_cov: Matrix3<f64> = self.ekf.covariance_current().fixed_view::<3, 3>(POS, POS).into_owned();
        let (bg, ba) = (self.ekf.gyro_bias_rps(), self.ekf.acc_bias_mps2());
        let finite = |x: &Vector3<f64>| if x.iter().all(|v| v.is_finite()) { *x } else { Vector3::zeros() };
        self.ekf.init_from_state(t_ns, q, v, p, finite(&bg), finite(&ba))?;
        if finite_pose && p_cov.iter().all(|v| v.is_finite()) && p_cov.diagonal().iter().all(|v| *v >= 0.0) {
            self.carried_p_cov_m2 += (p_cov + p_cov.transpose()) * 0.5;
        }
        self.restart_epoch();
        Ok(())
    }

    /// Runs the network on the window ending at ring index `end_index` and applies its segment
    /// updates. Returns whether any update was accepted.
    fn run_window(&mut self, end_index: u64) -> bool {
        if !self.cfg.updates {
            return false;
        }
        let start = end_index + 1 - self.window as u64;
        if self.last_saturated.is_some_and(|l| l >= start) {
            // The network never saw clipped data in training: a saturated window is not used.
            self.counters.windows_skipped_saturation += 1;
            return false;
        }
        if !self.window_span_matches_model() {
            self.counters.windows_skipped_rate += 1;
            if !self.rate_mismatched {
                self.rate_mismatched = true;
                self.event(self.last_t_ns.unwrap_or(0), EventKind::RateMismatch);
            }
            return false;
        }
        self.rate_mismatched = false;
        let Some(model) = self.model.as_mut() else {
            if self.cfg.external_velocity {
                // The ring's own psi0 (as `fill_window_l0` returns it), so that velocities computed
                // on a window read back with `fill_pending_window_l0` are applied in exactly the
                // frame the synchronous path uses.
                if let Some(psi0) = self.ring.window_psi0() {
                    self.pending = Some((end_index, psi0, self.last_t_ns.unwrap_or(0)));
                }
            }
            return false;
        };
        let psi0 = match model.input_mut() {
            Ok(buf) => match self.ring.fill_window_l0(buf) {
                Ok(p) => p,
                Err(_) => return false,
            },
            Err(_) => {
                self.counters.model_errors += 1;
                return false;
            }
        };
        if model.infer().is_err() {
            self.counters.model_errors += 1;
            let t = self.last_t_ns.unwrap_or(0);
            self.event(t, EventKind::ModelError);
            return false;
        }
        self.counters.windows += 1;
        let t_end_ns = self.last_t_ns.unwrap_or(0);
        self.last_window = Some(WindowInfo {
            t_end_ns,
            weights: model.routing_weights(),
            mismatch: model.mismatch(self.cfg.carrier),
            psi0_rad: psi0,
            start_index: start,
        });
        let Some(model) = self.model.take() else { return false };
        let any = self.apply_segments(start, psi0, model.vel_l0(), model.var_l0());
        self.model = Some(model);
        any
    }

    /// Whether the due window's samples span (T - 1) / `model_rate_hz` within
    /// `window_span_tolerance`.
    fn window_span_matches_model(&self) -> bool {
        let (Some(first), Some(last_t_ns)) = (self.ring.window_start(), self.last_t_ns) else {
            return false;
        };
        let span_s = (last_t_ns - first.sample.t_ns) as f64 * 1e-9;
        let nominal_s = (self.window - 1) as f64 / self.cfg.model_rate_hz;
        (span_s / nominal_s - 1.0).abs() <= self.cfg.window_span_tolerance
    }

    /// The window waiting for external velocities, if any.
    pub fn pending_window(&self) -> Option<PendingWindow> {
        self.pending.map(|(end, psi0, _)| PendingWindow {
            start_index: end + 1 - self.window as u64,
            len: self.window,
            psi0_rad: psi0,
        })
    }

    /// Writes the pending window's IMU in its L0 frame into `out` (`[T, C]` row-major f32, the
    /// network input, exactly as the synchronous path fills it) and returns its psi0 (rad).
    ///
    /// Call it at the sample that made the window due: once another sample has been pushed the
    /// ring no longer ends at that window and this is an error, as is a call without a pending
    /// window or with `out` of the wrong length. Allocates nothing on success.
    pub fn fill_pending_window_l0(&self, out: &mut [f32]) -> Result<f64, Error> {
        let Some((end, _, _)) = self.pending else {
            return Err(Error::Config("no window is pending".into()));
        };
        if self.next_index != end + 1 {
            return Err(Error::Config(format!(
                "the pending window ended at sample {end}, the ring has moved on to {} samples",
                self.next_index
            )));
        }
        self.ring.fill_window_l0(out).map_err(|e| Error::Config(format!("pending window: {e}")))
    }

    /// Applies externally computed dense velocities (`[T, 3]`, m/s, frame L0 of the pending
    /// window) and variances to the pending window. Returns whether an update was accepted.
    pub fn apply_window(&mut self, vel_l0: &[f32], var_l0: &[f32]) -> Result<bool, Error> {
        let Some((end, psi0, _)) = self.pending.take() else {
            return Err(Error::Config("no window is pending".into()));
        };
        if vel_l0.len() != self.window * 3 || var_l0.len() != self.window * 3 {
            return Err(Error::Config(format!("window velocities need {} values", self.window * 3)));
        }
        self.counters.windows += 1;
        Ok(self.apply_segments(end + 1 - self.window as u64, psi0, vel_l0, var_l0))
    }

    /// [`Pipeline::apply_window`] for the output of a MosaicIMU network run elsewhere (the
    /// inference worker), with its routing weights (vehicle, pedestrian, quadruped, drone): they
    /// become [`Pipeline::last_window`], with the mismatch for the expected carrier, as on the
    /// inline path, so a monitor of the router reads the same either way.
    pub fn apply_routed_window(&mut self, vel_l0: &[f32], var_l0: &[f32], weights: [f32; K]) -> Result<bool, Error> {
        let Some((end, psi0, t_end_ns)) = self.pending else {
            return Err(Error::Config("no window is pending".into()));
        };
        let accepted = self.apply_window(vel_l0, var_l0)?;
        self.last_window = Some(WindowInfo {
            t_end_ns,
            weights,
            mismatch: 1.0 - weights.get(self.cfg.carrier).copied().unwrap_or(0.0),
            psi0_rad: psi0,
            start_index: end + 1 - self.window as u64,
        });
        Ok(accepted)
    }

    fn apply_segments(&mut self, start: u64, psi0: f64, vel_l0: &[f32], var_l0: &[f32]) -> bool {
        let mut any = false;
        let spw = (self.window / 2) / self.seg_len;
        for m in 0..spw {
            let a = self.quarter + m * self.seg_len;
            let b = a + self.seg_len;
            let (tag_i, tag_j) = (start + a as u64, start + b as u64);
            if !(self.ekf.has_clone(tag_i) && self.ekf.has_clone(tag_j)) {
                self.counters.segments_missing_clone += 1;
                continue;
            }
            if self.cfg.zero_velocity.skip_segments_with_stance && self.zero_velocity_between(tag_i, tag_j) {
                self.counters.segments_skipped_still += 1;
                continue;
            }
            let Ok((z_l0, var_l0)) = aggregate_uniform(vel_l0, var_l0, a..b) else {
                self.counters.updates_rejected_invalid += 1;
                continue;
            };
            let Some((z_li, var_li)) = self.ekf.l0_to_clone_frame(tag_i, &z_l0, &var_l0, psi0) else {
                self.counters.segments_missing_clone += 1;
                continue;
            };
            let over_gate = match self.ekf.update_segment(tag_i, tag_j, z_li, var_li, self.cfg.carrier) {
                Ok(UpdateOutcome::Accepted { inflation, .. }) => {
                    self.counters.updates_accepted += 1;
                    any = true;
                    if inflation > 1.0 {
                        self.counters.updates_inflated += 1;
                    }
                    inflation > 1.0
                }
                Ok(UpdateOutcome::RejectedByGate { .. }) => {
                    self.counters.updates_rejected_gate += 1;
                    true
                }
                Ok(UpdateOutcome::RejectedInvalid) => {
                    self.counters.updates_rejected_invalid += 1;
                    continue;
                }
                Err(EkfError::Fault(_)) => {
                    self.counters.filter_faults += 1;
                    continue;
                }
                Err(_) => {
                    self.counters.updates_rejected_invalid += 1;
                    continue;
                }
            };
            if !over_gate {
                self.consecutive_rejections = 0;
                continue;
            }
            self.consecutive_rejections += 1;
            if self.consecutive_rejections >= self.cfg.max_consecutive_rejections {
                self.consecutive_rejections = 0;
                self.counters.rejection_resets += 1;
                let t = self.last_t_ns.unwrap_or(0);
                self.event(t, EventKind::RejectionReset);
                if self.restart_filter(t).is_err() {
                    self.counters.filter_faults += 1;
                }
                return any;
            }
        }
        any
    }
}
