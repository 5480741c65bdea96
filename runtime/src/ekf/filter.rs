//! The clone-window error-state Kalman filter [`Ekf`].

extern crate alloc;

use alloc::boxed::Box;
use alloc::vec;

use heapless::HistoryBuf;
use nalgebra::{Cholesky, Matrix3, Matrix6, SMatrix, UnitQuaternion, Vector3};

use super::config::{EkfConfig, RecoveryPolicy, CARRIERS};
use super::health::{cholesky_in_place, HealthEvent, HealthKind, Recovery};
use super::measurement::{inflate_to_gate, l0_to_li, segment_model_fej, segment_noise, var_l0_to_li};
use super::propagation::{
    nominal_step, Matrix15, Matrix15x6, NavState, Transition, Vector15, BA, BG, CUR, POS, THETA, VEL,
};
use super::static_init::StaticEstimate;
use super::EkfError;
use crate::geometry::{exp_quat, skew, yaw_of_quat};

type Matrix6x3 = SMatrix<f64, 6, 3>;
type Matrix15x3 = SMatrix<f64, 15, 3>;
type Matrix3x6 = SMatrix<f64, 3, 6>;

/// How many health events the filter remembers.
pub const EVENT_HISTORY: usize = 8;

/// A cloned pose: attitude and position of the current state at time `t_ns`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClonePose {
    /// Caller's tag for the clone (e.g. the sample index).
    pub tag: u64,
    /// Time of the clone, ns.
    pub t_ns: i64,
    /// Attitude `R_B^W` (current estimate, corrected by updates).
    pub r_wb: UnitQuaternion<f64>,
    /// Position, world frame, m (current estimate, corrected by updates).
    pub p_w_m: Vector3<f64>,
    /// Position when cloned (before any update corrected it), world frame, m: the first estimate
    /// used by the yaw block of the measurement Jacobian.
    pub p_first_w_m: Vector3<f64>,
}

#[derive(Debug, Clone, Copy)]
struct Slot {
    pose: ClonePose,
    /// Insertion order; the smallest active `seq` is the oldest clone.
    seq: u64,
    active: bool,
}

impl Slot {
    const EMPTY: Self = Self {
        pose: ClonePose {
            tag: 0,
            t_ns: 0,
            r_wb: UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(1.0, 0.0, 0.0, 0.0)),
            p_w_m: Vector3::new(0.0, 0.0, 0.0),
            p_first_w_m: Vector3::new(0.0, 0.0, 0.0),
        },
        seq: 0,
        active: false,
    };
}

/// Result of [`Ekf::update_segment`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum UpdateOutcome {
    /// The update was applied; `nis` is the normalised innovation squared `r^T S^-1 r` before any
    /// inflation, `inflation` the factor its measurement noise was multiplied by to pass the gate
    /// (1.0: not inflated; see [`EkfConfig::gate_max_inflation`]).
    Accepted { nis: f64, inflation: f64 },
    /// The chi-square gate rejected it (state unchanged).
    RejectedByGate { nis: f64 },
    /// The measurement was unusable (non-finite or negative values, yaw undefined at clone i,
    /// innovation covariance not positive definite); state unchanged.
    RejectedInvalid,
}

/// Counters since the last initialisation (`faults` counts over the filter's lifetime).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counters {
    /// IMU samples integrated (including the first one at the start time).
    pub imu_used: u64,
    /// IMU samples rejected (non-finite, out of range, time going backwards, gap).
    pub imu_rejected: u64,
    /// Poses cloned.
    pub clones: u64,
    /// Clones marginalised because the window was full.
    pub marginalised: u64,
    /// Segment updates applied.
    pub accepted: u64,
    /// Segment updates rejected by the chi-square gate.
    pub rejected_gate: u64,
    /// Accepted segment updates whose measurement noise was inflated to pass the gate.
    pub inflated: u64,
    /// Segment updates rejected as invalid (non-finite, negative variance, degenerate).
    pub rejected_invalid: u64,
    /// Health faults over the filter's lifetime.
    pub faults: u64,
    /// Zero-velocity updates applied ([`Ekf::update_zero_velocity`]).
    pub zero_velocity_accepted: u64,
    /// Zero-velocity updates rejected by their gate or as degenerate.
    pub zero_velocity_rejected: u64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Status {
    Uninitialised,
    Running,
    Halted,
}

/// History-aware clone-window EKF with up to `N` cloned poses (`N >= 2`).
///
/// See the [module documentation](super) for the state, equations and covariance layout.
/// [`Ekf::new`] performs every heap allocation the filter ever makes.
pub struct Ekf<const N: usize> {
    cfg: EkfConfig,
    g_w: Vector3<f64>,
    status: Status,
    t_ns: i64,
    t_init_ns: i64,
    x: NavState,
    /// The sample that drives the next interval (zero-order hold from its time stamp).
    last_imu: Option<(Vector3<f64>, Vector3<f64>)>,
    /// Velocity and position corrections applied by updates since the last propagation step
    /// (first-estimate Jacobians: the next step linearises at the prior, before them).
    fej_dv: Vector3<f64>,
    fej_dp: Vector3<f64>,
    /// Sigma^2 of the current state at initialisation (used by the covariance reset).
    init_var: Vector15,
    /// Current-state covariance (15 x 15).
    p_cc: Box<Matrix15>,
    /// Cross-covariance current state / clone slot s, stored *before* `phi`: the actual block is
    /// `phi * p_cx[s]`.
    p_cx: Box<[Matrix15x6]>,
    /// Clone-clone covariance, slot a and b at `a * N + b` (both triangles kept, exact transposes).
    p_xx: Box<[Matrix6<f64>]>,
    /// Accumulated transition of the current state since the cross blocks were last refreshed.
    phi: Box<Matrix15>,
    phi_is_identity: bool,
    slots: [Slot; N],
    next_seq: u64,
    // Update scratch, one block per slot.
    m_x: Box<[Matrix6x3]>,
    k_x: Box<[Matrix6x3]>,
    ks_x: Box<[Matrix6x3]>,
    /// Dense covariance scratch for the positive-definiteness check, (15 + 6N)^2.
    dense: Box<[f64]>,
    counters: Counters,
    last_nis: f64,
    last_residual: Vector3<f64>,
    last_s: Matrix3<f64>,
    events: HistoryBuf<HealthEvent, EVENT_HISTORY>,
}

impl<const N: usize> core::fmt::Debug for Ekf<N> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Ekf")
            .field("n_max", &N)
            .field("status", &self.status)
            .field("t_ns", &self.t_ns)
            .field("state", &self.x)
            .field("clones", &self.clone_count())
            .field("counters", &self.counters)
            .finish_non_exhaustive()
    }
}

impl<const N: usize> Ekf<N> {
    const WINDOW_OK: () = assert!(N >= 2, "the clone window needs at least 2 clones");
    /// Size of the full error state with every clone slot in use.
    pub const MAX_DIM: usize = CUR + 6 * N;

    /// Allocates the filter (the only allocation it makes). Not initialised yet: call
    /// [`Ekf::init_from_state`] or [`Ekf::init_static`].
    pub fn new(cfg: EkfConfig) -> Result<Self, EkfError> {
        #[allow(clippy::let_unit_value)]
        let () = Self::WINDOW_OK;
        cfg.validate()?;
        Ok(Self {
            g_w: Vector3::new(0.0, 0.0, -cfg.gravity_mps2),
            cfg,
            status: Status::Uninitialised,
            t_ns: 0,
            t_init_ns: 0,
            x: NavState::identity(),
            last_imu: None,
            fej_dv: Vector3::zeros(),
            fej_dp: Vector3::zeros(),
            init_var: Vector15::zeros(),
            p_cc: Box::new(Matrix15::zeros()),
            p_cx: vec![Matrix15x6::zeros(); N].into_boxed_slice(),
            p_xx: vec![Matrix6::zeros(); N * N].into_boxed_slice(),
            phi: Box::new(Matrix15::identity()),
            phi_is_identity: true,
            slots: [Slot::EMPTY; N],
            next_seq: 0,
            m_x: vec![Matrix6x3::zeros(); N].into_boxed_slice(),
            k_x: vec![Matrix6x3::zeros(); N].into_boxed_slice(),
            ks_x: vec![Matrix6x3::zeros(); N].into_boxed_slice(),
            dense: vec![0.0; Self::MAX_DIM * Self::MAX_DIM].into_boxed_slice(),
            counters: Counters::default(),
            last_nis: f64::NAN,
            last_residual: Vector3::repeat(f64::NAN),
            last_s: Matrix3::repeat(f64::NAN),
            events: HistoryBuf::new(),
        })
    }

    // ----------------------------------------------------------------------------------------
    // Initialisation

    /// Starts the filter at time `t_ns` from a given state (e.g. ground truth, as TLIO does),
    /// with the configured initial sigmas. Drops every clone and resets the counters.
    pub fn init_from_state(
        &mut self,
        t_ns: i64,
        r_wb: UnitQuaternion<f64>,
        v_w_mps: Vector3<f64>,
        p_w_m: Vector3<f64>,
        bg_rps: Vector3<f64>,
        ba_mps2: Vector3<f64>,
    ) -> Result<(), EkfError> {
        let x = NavState { r_wb: UnitQuaternion::new_normalize(r_wb.into_inner()), v_w_mps, p_w_m, bg_rps, ba_mps2 };
        if !x.is_finite() {
            return Err(EkfError::NonFiniteInit);
        }
        let c = &self.cfg;
        let mut var = Vector15::zeros();
        let sq = |v: f64| v * v;
        var[THETA] = sq(c.init_sigma_roll_pitch_rad);
        var[THETA + 1] = sq(c.init_sigma_roll_pitch_rad);
        var[THETA + 2] = sq(c.init_sigma_yaw_rad);
        for k in 0..3 {
            var[VEL + k] = sq(c.init_sigma_vel_mps);
            var[POS + k] = sq(c.init_sigma_pos_m);
            var[BG + k] = sq(c.init_sigma_gyro_bias_rps);
            var[BA + k] = sq(c.init_sigma_acc_bias_mps2);
        }
        self.x = x;
        self.t_ns = t_ns;
        self.t_init_ns = t_ns;
        self.last_imu = None;
        self.init_var = var;
        self.reset_covariance();
        self.next_seq = 0;
        let faults = self.counters.faults;
        self.counters = Counters { faults, ..Counters::default() };
        self.last_nis = f64::NAN;
        self.status = Status::Running;
        Ok(())
    }

    /// Starts the filter from a static initialisation (velocity 0 with the configured static
    /// velocity sigma, position 0, yaw 0, accelerometer bias 0; gyroscope bias from the still
    /// period with `static_init_sigma_gyro_bias_rps` when `est.bias_from_still`).
    pub fn init_static(&mut self, est: &StaticEstimate) -> Result<(), EkfError> {
        self.init_from_state(est.t_ns, est.r_wb, Vector3::zeros(), Vector3::zeros(), est.bg_rps, Vector3::zeros())?;
        let s2 = self.cfg.static_init_sigma_vel_mps * self.cfg.static_init_sigma_vel_mps;
        let bg2 = self.cfg.static_init_sigma_gyro_bias_rps * self.cfg.static_init_sigma_gyro_bias_rps;
        for k in 0..3 {
            self.init_var[VEL + k] = s2;
            if est.bias_from_still {
                self.init_var[BG + k] = bg2;
            }
        }
        self.reset_covariance();
        Ok(())
    }

    /// Current-state covariance back to the initial sigmas; every clone dropped.
    fn reset_covariance(&mut self) {
        *self.p_cc = Matrix15::from_diagonal(&self.init_var);
        for s in 0..N {
            self.drop_slot(s);
        }
        *self.phi = Matrix15::identity();
        self.phi_is_identity = true;
        self.fej_dv = Vector3::zeros();
        self.fej_dp = Vector3::zeros();
    }

    fn ensure_running(&self) -> Result<(), EkfError> {
        match self.status {
            Status::Running => Ok(()),
            Status::Uninitialised => Err(EkfError::NotInitialised),
            Status::Halted => Err(EkfError::Halted),
        }
    }

    // ----------------------------------------------------------------------------------------
    // Propagation

    /// Integrates one raw IMU sample (body frame: specific force m/s^2, rate rad/s) taken at
    /// `t_ns`.
    ///
    /// The interval from the filter time to `t_ns` is integrated with the *previous* sample held
    /// (the paper's `omega_k, a_k` at `t_k`); the first sample after initialisation drives its own
    /// interval. Rejected samples (non-finite, beyond the configured magnitude limits, older than
    /// the filter time, or after a gap longer than `max_gap_s`) leave the filter unchanged and are
    /// counted. A detected health fault returns [`EkfError::Fault`] after the recovery policy was
    /// applied (the sample itself was integrated).
    pub fn propagate(&mut self, t_ns: i64, acc_mps2: Vector3<f64>, gyro_rps: Vector3<f64>) -> Result<(), EkfError> {
        self.ensure_running()?;
        if !acc_mps2.iter().chain(gyro_rps.iter()).all(|v| v.is_finite()) {
            self.counters.imu_rejected += 1;
            return Err(EkfError::NonFiniteImu { t_ns });
        }
        if acc_mps2.iter().any(|v| v.abs() > self.cfg.max_abs_acc_mps2)
            || gyro_rps.iter().any(|v| v.abs() > self.cfg.max_abs_gyro_rps)
        {
            self.counters.imu_rejected += 1;
            return Err(EkfError::ImuOutOfRange { t_ns });
        }
        let dt_ns = t_ns.saturating_sub(self.t_ns);
        if dt_ns < 0 {
            self.counters.imu_rejected += 1;
            return Err(EkfError::TimeNotMonotonic { t_ns, filter_t_ns: self.t_ns });
        }
        let max_gap_ns = (self.cfg.max_gap_s * 1e9) as i64;
        if dt_ns > max_gap_ns {
            self.counters.imu_rejected += 1;
            return Err(EkfError::TimeGap { t_ns, gap_ns: dt_ns, max_gap_ns });
        }
        if dt_ns > 0 {
            let (acc_k, gyro_k) = self.last_imu.unwrap_or((acc_mps2, gyro_rps));
            self.step(&acc_k, &gyro_k, dt_ns as f64 * 1e-9);
        }
        self.last_imu = Some((acc_mps2, gyro_rps));
        self.t_ns = t_ns;
        self.counters.imu_used += 1;
        self.check_cheap()
    }

    /// One nominal and covariance step of `dt_s` with sample `(acc, gyro)`.
    fn step(&mut self, acc: &Vector3<f64>, gyro: &Vector3<f64>, dt_s: f64) {
        let mut tr = Transition::new(&self.x, acc, gyro, dt_s);
        if self.cfg.first_estimate_jacobians {
            // Linearise at the prior (before the last updates' corrections): with
            // A_v,theta = -[v'_prior - v_prior - g dt]x and A_p,theta likewise, A maps the
            // global-yaw direction of the prior onto that of the next prior exactly.
            tr.a_v_theta -= skew(&self.fej_dv);
            tr.a_p_theta -= skew(&(self.fej_dp + self.fej_dv * dt_s));
        }
        self.fej_dv = Vector3::zeros();
        self.fej_dp = Vector3::zeros();
        self.x = nominal_step(&self.x, acc, gyro, dt_s, &self.g_w);
        // Sigma_cc <- A Sigma_cc A^T: rows of A Sigma, transpose, rows again (Sigma symmetric).
        tr.apply_rows(&mut self.p_cc);
        self.p_cc.transpose_mut();
        tr.apply_rows(&mut self.p_cc);
        symmetrize(&mut self.p_cc);
        // W per step at this dt: per-sample sigma^2 at the nominal rate, scaled by dt_nominal/dt
        // (same noise density).
        let scale = self.cfg.nominal_dt_s() / dt_s;
        let sg2 = self.cfg.gyro_noise_rps * self.cfg.gyro_noise_rps * scale;
        let sa2 = self.cfg.acc_noise_mps2 * self.cfg.acc_noise_mps2 * scale;
        let qg = self.cfg.gyro_bias_rw_rps_sqrt_s * self.cfg.gyro_bias_rw_rps_sqrt_s;
        let qa = self.cfg.acc_bias_rw_mps2_sqrt_s * self.cfg.acc_bias_rw_mps2_sqrt_s;
        tr.add_noise(&mut self.p_cc, sg2, sa2, qg, qa);
        // Cross blocks: Sigma_c,s <- A Sigma_c,s, deferred into phi (one 15 x 15 product per
        // sample whatever the number of clones).
        if self.slots.iter().any(|s| s.active) {
            tr.apply_rows(&mut self.phi);
            self.phi_is_identity = false;
        }
    }

    /// Applies the accumulated transition to every cross block (`Sigma_c,s <- phi Sigma_c,s`).
    fn flush_cross(&mut self) {
        if self.phi_is_identity {
            return;
        }
        for s in 0..N {
            if self.slots[s].active {
                let updated = *self.phi * self.p_cx[s];
                self.p_cx[s] = updated;
            }
        }
        *self.phi = Matrix15::identity();
        self.phi_is_identity = true;
    }

    // ----------------------------------------------------------------------------------------
    // Clones

    /// Clones the current pose (at the filter time) under `tag`. When the window is full, the
    /// oldest clone is marginalised first; its tag is returned.
    ///
    /// Augmentation: the new clone's error is `J dx_c` with `J` the attitude and position rows of
    /// the identity (the current state is already propagated to the clone time; composed with the
    /// last step this is the paper's `J_c`, the attitude and position rows of `A_k`).
    pub fn clone_pose(&mut self, tag: u64) -> Result<Option<u64>, EkfError> {
        self.ensure_running()?;
        if self.slot_of(tag).is_some() {
            return Err(EkfError::DuplicateClone { tag });
        }
        if let Some(newest) = self.newest_clone_tag().and_then(|t| self.clone_of(t)) {
            if newest.t_ns == self.t_ns {
                return Err(EkfError::CloneTimeTaken { tag, existing: newest.tag, t_ns: self.t_ns });
            }
        }
        let mut marginalised = None;
        let s = match self.slots.iter().position(|sl| !sl.active) {
            Some(free) => free,
            None => {
                // Window full: marginalise the oldest clone and reuse its slot.
                let mut oldest = 0;
                for k in 1..N {
                    if self.slots[k].seq < self.slots[oldest].seq {
                        oldest = k;
                    }
                }
                marginalised = Some(self.slots[oldest].pose.tag);
                self.drop_slot(oldest);
                self.counters.marginalised += 1;
                oldest
            }
        };
        self.flush_cross();
        // Sigma_c,s = Sigma_cc J^T (the theta and p columns of Sigma_cc).
        let mut cx = Matrix15x6::zeros();
        for k in 0..3 {
            cx.set_column(k, &self.p_cc.column(THETA + k));
            cx.set_column(3 + k, &self.p_cc.column(POS + k));
        }
        self.p_cx[s] = cx;
        self.p_xx[s * N + s] = select_rows(&cx);
        for l in 0..N {
            if l != s && self.slots[l].active {
                let b = select_rows(&self.p_cx[l]);
                self.p_xx[s * N + l] = b;
                self.p_xx[l * N + s] = b.transpose();
            }
        }
        // First estimate: the position before updates made since the last propagation step
        // (the covariance's global-yaw direction refers to it).
        let p_first = if self.cfg.first_estimate_jacobians { self.x.p_w_m - self.fej_dp } else { self.x.p_w_m };
        self.slots[s] = Slot {
            pose: ClonePose { tag, t_ns: self.t_ns, r_wb: self.x.r_wb, p_w_m: self.x.p_w_m, p_first_w_m: p_first },
            seq: self.next_seq,
            active: true,
        };
        self.next_seq += 1;
        self.counters.clones += 1;
        Ok(marginalised)
    }

    /// Marginalises the clone `tag` (removes its state and covariance rows and columns).
    pub fn drop_clone(&mut self, tag: u64) -> Result<(), EkfError> {
        let s = self.slot_of(tag).ok_or(EkfError::UnknownClone { tag })?;
        self.drop_slot(s);
        Ok(())
    }

    fn drop_slot(&mut self, s: usize) {
        self.slots[s].active = false;
        self.p_cx[s] = Matrix15x6::zeros();
        for l in 0..N {
            self.p_xx[s * N + l] = Matrix6::zeros();
            self.p_xx[l * N + s] = Matrix6::zeros();
        }
    }

    fn slot_of(&self, tag: u64) -> Option<usize> {
        self.slots.iter().position(|s| s.active && s.pose.tag == tag)
    }

    fn oldest_slot(&self) -> Option<usize> {
        (0..N).filter(|&s| self.slots[s].active).min_by_key(|&s| self.slots[s].seq)
    }

    /// Active slots, oldest first, and their number.
    fn ordered_slots(&self) -> ([usize; N], usize) {
        let mut order = [0usize; N];
        let mut n = 0;
        for s in 0..N {
            if self.slots[s].active {
                // insertion sort by seq
                let mut i = n;
                while i > 0 && self.slots[order[i - 1]].seq > self.slots[s].seq {
                    order[i] = order[i - 1];
                    i -= 1;
                }
                order[i] = s;
                n += 1;
            }
        }
        (order, n)
    }

    // ----------------------------------------------------------------------------------------
    // Segment update

    /// Segment update between clones `tag_i` (start) and `tag_j` (end).
    ///
    /// `z_li_mps`: segment-average velocity in clone i's yaw frame `L_i` (m/s); `var_li_mps2`: the
    /// aggregated diagonal variance `sum alpha_t^2 s_t` in `L_i` ((m/s)^2), before `Lambda_c` and
    /// `N_0`, which this function applies; `carrier`: index `0..4` (vehicle, pedestrian,
    /// quadruped, drone) choosing `Lambda_c`.
    ///
    /// Errors are for misuse (unknown clone, wrong order, bad carrier, not running) and health
    /// faults after the update; unusable measurement values are a counted
    /// [`UpdateOutcome::RejectedInvalid`].
    pub fn update_segment(
        &mut self,
        tag_i: u64,
        tag_j: u64,
        z_li_mps: Vector3<f64>,
        var_li_mps2: Vector3<f64>,
        carrier: usize,
    ) -> Result<UpdateOutcome, EkfError> {
        self.ensure_running()?;
        if carrier >= CARRIERS {
            return Err(EkfError::BadCarrier(carrier));
        }
        let si = self.slot_of(tag_i).ok_or(EkfError::UnknownClone { tag: tag_i })?;
        let sj = self.slot_of(tag_j).ok_or(EkfError::UnknownClone { tag: tag_j })?;
        let ci = self.slots[si].pose;
        let cj = self.slots[sj].pose;
        let dt_ns = cj.t_ns.saturating_sub(ci.t_ns);
        if dt_ns <= 0 {
            return Err(EkfError::BadSegment { tag_i, tag_j, dt_ns });
        }
        let valid = z_li_mps.iter().all(|v| v.is_finite()) && var_li_mps2.iter().all(|v| v.is_finite() && *v >= 0.0);
        if !valid {
            self.counters.rejected_invalid += 1;
            return Ok(UpdateOutcome::RejectedInvalid);
        }
        let r_i = *ci.r_wb.to_rotation_matrix().matrix();
        let (fe_i, fe_j) =
            if self.cfg.first_estimate_jacobians { (ci.p_first_w_m, cj.p_first_w_m) } else { (ci.p_w_m, cj.p_w_m) };
        let Some(model) = segment_model_fej(&r_i, &ci.p_w_m, &cj.p_w_m, &fe_i, &fe_j, dt_ns as f64 * 1e-9) else {
            self.counters.rejected_invalid += 1;
            return Ok(UpdateOutcome::RejectedInvalid);
        };
        let n_diag = segment_noise(&var_li_mps2, &self.cfg.lambda[carrier], &self.cfg.n0_floor_mps2);
        self.flush_cross();

        // H blocks on slot i ([H_theta_i | H_p_i]) and slot j ([0 | H_p_j]).
        let mut h_i = Matrix3x6::zeros();
        h_i.fixed_view_mut::<3, 3>(0, 0).copy_from(&model.h_theta_i);
        h_i.fixed_view_mut::<3, 3>(0, 3).copy_from(&model.h_p_i);
        let mut h_j = Matrix3x6::zeros();
        h_j.fixed_view_mut::<3, 3>(0, 3).copy_from(&model.h_p_j);
        let h_i_t = h_i.transpose();
        let h_j_t = h_j.transpose();

        // M = Sigma H^T, by block rows.
        let m_c: Matrix15x3 = self.p_cx[si] * h_i_t + self.p_cx[sj] * h_j_t;
        for k in 0..N {
            self.m_x[k] = if self.slots[k].active {
                self.p_xx[k * N + si] * h_i_t + self.p_xx[k * N + sj] * h_j_t
            } else {
                Matrix6x3::zeros()
            };
        }
        let mut s_mat: Matrix3<f64> = h_i * self.m_x[si] + h_j * self.m_x[sj] + Matrix3::from_diagonal(&n_diag);
        s_mat = (s_mat + s_mat.transpose()) * 0.5;
        let Some(chol) = Cholesky::new(s_mat) else {
            self.counters.rejected_invalid += 1;
            // An indefinite S means the covariance itself is suspect.
            self.check_full()?;
            return Ok(UpdateOutcome::RejectedInvalid);
        };
        let s_inv = chol.inverse();
        let r = z_li_mps - model.h_mps;
        let nis = (r.transpose() * s_inv * r)[(0, 0)];
        if !nis.is_finite() {
            self.counters.rejected_invalid += 1;
            return Ok(UpdateOutcome::RejectedInvalid);
        }
        self.last_nis = nis;
        self.last_residual = r;
        self.last_s = s_mat;
        let elapsed_s = self.t_ns.saturating_sub(self.t_init_ns) as f64 * 1e-9;
        let mut inflation = 1.0;
        let mut s_inv = s_inv;
        if elapsed_s >= self.cfg.gate_warmup_s && nis > self.cfg.chi2_gate {
            // A cap of 1 (the plain gate) finds no factor: NIS(1) is above the gate.
            let hph = s_mat - Matrix3::from_diagonal(&n_diag);
            let inflated = inflate_to_gate(&hph, &n_diag, &r, self.cfg.chi2_gate, self.cfg.gate_max_inflation);
            let Some((f, s_f)) = inflated else {
                self.counters.rejected_gate += 1;
                return Ok(UpdateOutcome::RejectedByGate { nis });
            };
            let Some(chol_f) = Cholesky::new(s_f) else {
                self.counters.rejected_gate += 1;
                return Ok(UpdateOutcome::RejectedByGate { nis });
            };
            inflation = f;
            s_mat = s_f;
            s_inv = chol_f.inverse();
            self.counters.inflated += 1;
        }

        self.apply_gain(m_c, s_mat, s_inv, r);
        self.counters.accepted += 1;
        self.check_after_update()?;
        Ok(UpdateOutcome::Accepted { nis, inflation })
    }

    /// Zero-velocity update: the current velocity (world frame) is measured as 0 with sigma
    /// `sigma_mps` per axis (see [`super::zupt`] for when that holds). `H` selects the velocity
    /// block of the current state; the correlations carry the correction to attitude, biases and
    /// every clone. An update whose NIS exceeds `chi2_gate` is rejected, never inflated
    /// (`f64::INFINITY`: no gate; see [`super::ZuptConfig::chi2_gate`]).
    ///
    /// Counted in [`Counters::zero_velocity_accepted`] / [`Counters::zero_velocity_rejected`],
    /// not with the segment updates; the segment diagnostics ([`Ekf::last_nis`]) are left alone.
    pub fn update_zero_velocity(&mut self, sigma_mps: f64, chi2_gate: f64) -> Result<UpdateOutcome, EkfError> {
        self.ensure_running()?;
        if !(sigma_mps.is_finite() && sigma_mps > 0.0 && chi2_gate > 0.0) {
            return Err(EkfError::InvalidConfig("zero-velocity sigma_mps must be finite and > 0, chi2_gate > 0"));
        }
        self.flush_cross();
        // M = Sigma H^T: the velocity columns of the current state's rows of Sigma.
        let m_c: Matrix15x3 = self.p_cc.fixed_columns::<3>(VEL).into_owned();
        for k in 0..N {
            self.m_x[k] =
                if self.slots[k].active { self.p_cx[k].fixed_rows::<3>(VEL).transpose() } else { Matrix6x3::zeros() };
        }
        let mut s_mat: Matrix3<f64> = m_c.fixed_rows::<3>(VEL).into_owned();
        s_mat = (s_mat + s_mat.transpose()) * 0.5 + Matrix3::identity() * (sigma_mps * sigma_mps);
        let r = -self.x.v_w_mps;
        let Some(chol) = Cholesky::new(s_mat) else {
            self.counters.zero_velocity_rejected += 1;
            self.check_full()?;
            return Ok(UpdateOutcome::RejectedInvalid);
        };
        let s_inv = chol.inverse();
        let nis = (r.transpose() * s_inv * r)[(0, 0)];
        if !nis.is_finite() {
            self.counters.zero_velocity_rejected += 1;
            return Ok(UpdateOutcome::RejectedInvalid);
        }
        if nis > chi2_gate {
            self.counters.zero_velocity_rejected += 1;
            return Ok(UpdateOutcome::RejectedByGate { nis });
        }
        self.apply_gain(m_c, s_mat, s_inv, r);
        self.counters.zero_velocity_accepted += 1;
        self.check_after_update()?;
        Ok(UpdateOutcome::Accepted { nis, inflation: 1.0 })
    }

    /// The state and covariance part of an update, shared by every measurement: with
    /// `M = Sigma H^T` (`m_c` for the current state, `self.m_x` per clone slot), `S` and `S^-1`,
    /// applies the Joseph form block by block and injects `dX = K r` into the current state and
    /// every clone.
    fn apply_gain(&mut self, m_c: Matrix15x3, s_mat: Matrix3<f64>, s_inv: Matrix3<f64>, r: Vector3<f64>) {
        // Gains K = M S^-1 and K S.
        let k_c: Matrix15x3 = m_c * s_inv;
        let ks_c: Matrix15x3 = k_c * s_mat;
        for k in 0..N {
            if self.slots[k].active {
                self.k_x[k] = self.m_x[k] * s_inv;
                self.ks_x[k] = self.k_x[k] * s_mat;
            }
        }
        // Joseph form (I - K H) Sigma (I - K H)^T + K N K^T, expanded by blocks:
        // Sigma_ab <- Sigma_ab - K_a M_b^T - M_a K_b^T + K_a S K_b^T (exact for any gain K).
        let d_cc: Matrix15 = -(k_c * m_c.transpose()) - m_c * k_c.transpose() + ks_c * k_c.transpose();
        *self.p_cc += d_cc;
        symmetrize(&mut self.p_cc);
        for k in 0..N {
            if !self.slots[k].active {
                continue;
            }
            let (kk, mk) = (self.k_x[k], self.m_x[k]);
            self.p_cx[k] += -(k_c * mk.transpose()) - m_c * kk.transpose() + ks_c * kk.transpose();
            for l in k..N {
                if !self.slots[l].active {
                    continue;
                }
                let (kl, ml, ksk) = (self.k_x[l], self.m_x[l], self.ks_x[k]);
                let d = -(kk * ml.transpose()) - mk * kl.transpose() + ksk * kl.transpose();
                if l == k {
                    let b = self.p_xx[k * N + k] + d;
                    self.p_xx[k * N + k] = (b + b.transpose()) * 0.5;
                } else {
                    let b = self.p_xx[k * N + l] + d;
                    self.p_xx[k * N + l] = b;
                    self.p_xx[l * N + k] = b.transpose();
                }
            }
        }
        // Inject dx = K r into the current state and every clone.
        let dx_c: Vector15 = k_c * r;
        self.x = self.x.boxplus(&dx_c);
        self.fej_dv += dx_c.fixed_rows::<3>(VEL);
        self.fej_dp += dx_c.fixed_rows::<3>(POS);
        for k in 0..N {
            if self.slots[k].active {
                let d = self.k_x[k] * r;
                let pose = &mut self.slots[k].pose;
                pose.r_wb = exp_quat(&Vector3::new(d[0], d[1], d[2])) * pose.r_wb;
                pose.p_w_m += Vector3::new(d[3], d[4], d[5]);
            }
        }
    }

    /// Rotates a network output from the window frame `L0` (yaw `psi0_rad` of the window's first
    /// sample, as used to build the window) into clone `tag`'s frame `L_i` with the clone's current
    /// yaw: `(v^{L_i}, diag var^{L_i})`. `None` if the clone is unknown.
    pub fn l0_to_clone_frame(
        &self,
        tag: u64,
        v_l0_mps: &Vector3<f64>,
        var_l0_mps2: &Vector3<f64>,
        psi0_rad: f64,
    ) -> Option<(Vector3<f64>, Vector3<f64>)> {
        let psi_i = self.clone_yaw_rad(tag)?;
        Some((l0_to_li(v_l0_mps, psi0_rad, psi_i), var_l0_to_li(var_l0_mps2, psi0_rad, psi_i)))
    }

    // ----------------------------------------------------------------------------------------
    // Health

    /// Full health check: finite state, finite positive diagonal within limits, and a Cholesky
    /// factorisation of the whole covariance (positive definiteness). A fault is recorded as an
    /// event, the recovery policy applied, and [`EkfError::Fault`] returned.
    pub fn check_health(&mut self) -> Result<(), EkfError> {
        self.ensure_running()?;
        self.check_full()
    }

    /// The check after an accepted update: full or cheap as configured.
    fn check_after_update(&mut self) -> Result<(), EkfError> {
        if self.cfg.full_check_on_update {
            self.check_full()
        } else {
            self.check_cheap()
        }
    }

    fn check_cheap(&mut self) -> Result<(), EkfError> {
        if !self.x.is_finite() {
            let bad = first_non_finite(&self.x);
            return self.fault(HealthKind::NonFiniteState, bad.0, bad.1);
        }
        let speed = self.x.v_w_mps.norm();
        if speed > self.cfg.max_speed_mps {
            return self.fault(HealthKind::Diverged, u16::MAX, speed);
        }
        if let Some(i) = self.p_cc.iter().position(|v| !v.is_finite()) {
            return self.fault(HealthKind::NonFiniteCovariance, (i % CUR) as u16, self.p_cc[i]);
        }
        for i in 0..CUR {
            let d = self.p_cc[(i, i)];
            if d.is_nan() || d <= 0.0 {
                return self.fault(HealthKind::NotPositiveDefinite, i as u16, d);
            }
            if d > self.cfg.max_variance {
                return self.fault(HealthKind::Diverged, i as u16, d);
            }
        }
        Ok(())
    }

    fn check_full(&mut self) -> Result<(), EkfError> {
        self.check_cheap()?;
        if self.slots.iter().any(|s| {
            s.active && !(s.pose.r_wb.as_ref().coords.iter().chain(s.pose.p_w_m.iter()).all(|v| v.is_finite()))
        }) {
            return self.fault(HealthKind::NonFiniteState, u16::MAX, f64::NAN);
        }
        self.flush_cross();
        let mut buf: Box<[f64]> = core::mem::take(&mut self.dense);
        // A clone taken at the filter time is an exact copy of the current attitude and position
        // (the covariance is singular by construction until the next propagation): leave it out.
        let dim = self.fill_dense(&mut buf, false);
        let result = if let Some(i) = buf[..dim * dim].iter().position(|v| !v.is_finite()) {
            Err((HealthKind::NonFiniteCovariance, (i % dim) as u16, buf[i]))
        } else {
            cholesky_in_place(&mut buf, dim).map_err(|(i, v)| (HealthKind::NotPositiveDefinite, i as u16, v))
        };
        self.dense = buf;
        match result {
            Ok(()) => Ok(()),
            Err((kind, i, v)) => self.fault(kind, i, v),
        }
    }

    fn fault(&mut self, kind: HealthKind, index: u16, value: f64) -> Result<(), EkfError> {
        let nominal_ok = self.x.is_finite() && self.x.v_w_mps.norm() <= self.cfg.max_speed_mps;
        let recovery = match self.cfg.recovery {
            RecoveryPolicy::ResetCovariance if nominal_ok => {
                self.reset_covariance();
                Recovery::CovarianceReset
            }
            _ => {
                self.status = Status::Halted;
                Recovery::Halted
            }
        };
        let event = HealthEvent { t_ns: self.t_ns, kind, index, value, recovery };
        self.events.write(event);
        self.counters.faults += 1;
        Err(EkfError::Fault(event))
    }

    /// Writes the dense covariance into `out` (row-major), returns its dimension. Cross blocks
    /// are multiplied by `phi`, so it need not be flushed. With `include_now == false`, clones
    /// taken at the filter time are left out.
    fn fill_dense(&self, out: &mut [f64], include_now: bool) -> usize {
        let (mut order, mut n) = self.ordered_slots();
        if !include_now {
            let mut kept = 0;
            for i in 0..n {
                if self.slots[order[i]].pose.t_ns != self.t_ns {
                    order[kept] = order[i];
                    kept += 1;
                }
            }
            n = kept;
        }
        let dim = CUR + 6 * n;
        for r in 0..CUR {
            for c in 0..CUR {
                out[r * dim + c] = self.p_cc[(r, c)];
            }
        }
        for (a, &sa) in order[..n].iter().enumerate() {
            let cx = if self.phi_is_identity { self.p_cx[sa] } else { *self.phi * self.p_cx[sa] };
            let off_a = CUR + 6 * a;
            for r in 0..CUR {
                for c in 0..6 {
                    out[r * dim + off_a + c] = cx[(r, c)];
                    out[(off_a + c) * dim + r] = cx[(r, c)];
                }
            }
            for (b, &sb) in order[..n].iter().enumerate() {
                let off_b = CUR + 6 * b;
                let blk = &self.p_xx[sa * N + sb];
                for r in 0..6 {
                    for c in 0..6 {
                        out[(off_a + r) * dim + off_b + c] = blk[(r, c)];
                    }
                }
            }
        }
        dim
    }

    // ----------------------------------------------------------------------------------------
    // Accessors

    /// Configuration in use.
    pub fn config(&self) -> &EkfConfig {
        &self.cfg
    }
    /// True once initialised and not halted.
    pub fn is_running(&self) -> bool {
        self.status == Status::Running
    }
    /// True after a fault with the halt recovery (re-initialise to continue).
    pub fn is_halted(&self) -> bool {
        self.status == Status::Halted
    }
    /// Filter time (time of the last integrated sample), ns.
    pub fn time_ns(&self) -> i64 {
        self.t_ns
    }
    /// Nominal current state.
    pub fn state(&self) -> &NavState {
        &self.x
    }
    /// Attitude `R_B^W`.
    pub fn attitude(&self) -> UnitQuaternion<f64> {
        self.x.r_wb
    }
    /// Yaw of the current attitude, rad.
    pub fn yaw_rad(&self) -> f64 {
        yaw_of_quat(&self.x.r_wb)
    }
    /// Velocity, world frame, m/s.
    pub fn velocity_w_mps(&self) -> Vector3<f64> {
        self.x.v_w_mps
    }
    /// Position, world frame, m.
    pub fn position_w_m(&self) -> Vector3<f64> {
        self.x.p_w_m
    }
    /// Gyroscope bias, rad/s.
    pub fn gyro_bias_rps(&self) -> Vector3<f64> {
        self.x.bg_rps
    }
    /// Accelerometer bias, m/s^2.
    pub fn acc_bias_mps2(&self) -> Vector3<f64> {
        self.x.ba_mps2
    }
    /// Counters since the last initialisation.
    pub fn counters(&self) -> Counters {
        self.counters
    }
    /// NIS of the last update that reached the gate (accepted or gated), or NaN.
    pub fn last_nis(&self) -> f64 {
        self.last_nis
    }
    /// Residual `r = z - h` (frame L_i, m/s) and innovation covariance `S` ((m/s)^2) of the last
    /// update that reached the gate; NaN before any.
    pub fn last_innovation(&self) -> (Vector3<f64>, Matrix3<f64>) {
        (self.last_residual, self.last_s)
    }
    /// Current-state covariance (15 x 15, order theta, v, p, bg, ba).
    pub fn covariance_current(&self) -> &Matrix15 {
        &self.p_cc
    }
    /// Diagonal of the current-state covariance.
    pub fn covariance_diag(&self) -> Vector15 {
        self.p_cc.diagonal()
    }
    /// Dimension of the full error state now (15 + 6 per clone).
    pub fn dim(&self) -> usize {
        CUR + 6 * self.clone_count()
    }
    /// Writes the full covariance, row-major, into `out` in the order current state (15), then
    /// clones oldest first (theta, p each); returns the dimension.
    pub fn write_dense_covariance(&self, out: &mut [f64]) -> Result<usize, EkfError> {
        let dim = self.dim();
        if out.len() < dim * dim {
            return Err(EkfError::BufferTooSmall { need: dim * dim, have: out.len() });
        }
        Ok(self.fill_dense(out, true))
    }
    /// Number of clones in the window.
    pub fn clone_count(&self) -> usize {
        self.slots.iter().filter(|s| s.active).count()
    }
    /// True if a clone with `tag` is in the window.
    pub fn has_clone(&self, tag: u64) -> bool {
        self.slot_of(tag).is_some()
    }
    /// Clone `tag` (current estimate), if in the window.
    pub fn clone_of(&self, tag: u64) -> Option<ClonePose> {
        self.slot_of(tag).map(|s| self.slots[s].pose)
    }
    /// Yaw of clone `tag`'s attitude, rad (defines its frame `L_i`).
    pub fn clone_yaw_rad(&self, tag: u64) -> Option<f64> {
        self.clone_of(tag).map(|c| yaw_of_quat(&c.r_wb))
    }
    /// Clones oldest first, written into `out`; returns how many.
    pub fn clones_oldest_first(&self, out: &mut [ClonePose; N]) -> usize {
        let (order, n) = self.ordered_slots();
        for (o, &s) in out.iter_mut().zip(order[..n].iter()) {
            *o = self.slots[s].pose;
        }
        n
    }
    /// Tag of the oldest clone.
    pub fn oldest_clone_tag(&self) -> Option<u64> {
        self.oldest_slot().map(|s| self.slots[s].pose.tag)
    }
    /// Tag of the newest clone.
    pub fn newest_clone_tag(&self) -> Option<u64> {
        (0..N).filter(|&s| self.slots[s].active).max_by_key(|&s| self.slots[s].seq).map(|s| self.slots[s].pose.tag)
    }
    /// Health events, oldest first (the last [`EVENT_HISTORY`]).
    pub fn events(&self) -> impl Iterator<Item = &HealthEvent> + '_ {
        self.events.oldest_ordered()
    }
    /// Most recent health event.
    pub fn last_event(&self) -> Option<HealthEvent> {
        self.events.recent().copied()
    }
}

/// Error-state index and value of the first non-finite nominal component (attitude as index 0
/// with the offending quaternion coefficient).
fn first_non_finite(x: &NavState) -> (u16, f64) {
    if let Some(v) = x.r_wb.as_ref().coords.iter().find(|v| !v.is_finite()) {
        return (THETA as u16, *v);
    }
    let groups = [(VEL, &x.v_w_mps), (POS, &x.p_w_m), (BG, &x.bg_rps), (BA, &x.ba_mps2)];
    for (off, v) in groups {
        if let Some(i) = v.iter().position(|c| !c.is_finite()) {
            return ((off + i) as u16, v[i]);
        }
    }
    (u16::MAX, f64::NAN)
}

/// `m <- (m + m^T) / 2` in place.
fn symmetrize(m: &mut Matrix15) {
    for r in 0..CUR {
        for c in (r + 1)..CUR {
            let v = 0.5 * (m[(r, c)] + m[(c, r)]);
            m[(r, c)] = v;
            m[(c, r)] = v;
        }
    }
}

/// Attitude and position rows (theta 0..3, p 6..9) of a 15 x 6 block.
fn select_rows(m: &Matrix15x6) -> Matrix6<f64> {
    let mut out = Matrix6::zeros();
    for c in 0..6 {
        for k in 0..3 {
            out[(k, c)] = m[(THETA + k, c)];
            out[(3 + k, c)] = m[(POS + k, c)];
        }
    }
    out
}
