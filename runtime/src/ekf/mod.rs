//! History-aware clone-window error-state EKF (MosaicIMU paper, Sec. 3.2 and appendix
//! "Details of History-Aware EKF"). `no_std`; every heap allocation happens in [`Ekf::new`].
//!
//! # State
//! Nominal current state `x = (R_B^W, v^W, p^W, b_g, b_a)`: attitude (body to world), velocity and
//! position in the world frame W (gravity-aligned, z up, `g = [0, 0, -g]`), gyroscope and
//! accelerometer biases (body frame). Plus up to `N` cloned poses `C = {(R_{B_n}^W, p_n^W)}`, each
//! tagged by the caller and time-stamped.
//!
//! # Error state
//! Left perturbation for rotations, `R <- Exp(dtheta) R` (`dtheta` in the world frame), additive
//! for the rest. Ordering used here (the paper lists the clones first; the order is only a
//! bookkeeping choice):
//!
//! ```text
//! dX = [ dtheta, dv, dp, dbg, dba  |  dtheta_1, dp_1  | ... |  dtheta_N, dp_N ]
//!        0..3   3..6 6..9 9..12 12..15  15 + 6(n-1) ...
//! ```
//!
//! [`Ekf::write_dense_covariance`] writes the covariance in this order, clones oldest first.
//!
//! # Propagation (per IMU sample, [`propagation`])
//! With `omega_k = gyro_k - b_g`, `a_k = acc_k - b_a`, `dt = t_{k+1} - t_k`:
//! `R_{k+1} = R_k Exp(omega_k dt)`, `v_{k+1} = v_k + R_k a_k dt + g dt`,
//! `p_{k+1} = p_k + v_k dt + 1/2 R_k a_k dt^2 + 1/2 g dt^2`, biases constant.
//! The error transition `A_k` (identity plus `A_v,theta = -[dv_k]x`, `A_p,theta = -[dp_k]x`,
//! `A_p,v = I dt`, `A_theta,bg = -R_{k+1} J_r(omega_k dt) dt`, `A_v,ba = -R_k dt`,
//! `A_p,ba = -1/2 R_k dt^2`) and the noise Jacobian `B_k` are those of the appendix;
//! `Sigma <- A^aug Sigma A^aug^T + B^aug W B^aug^T + G_b Q G_b^T dt` with `A^aug = diag(A_k, I)`
//! (old clones do not move).
//!
//! # Covariance layout (block structure)
//! ```text
//! Sigma = [ S_cc   S_c1  ...  S_cN ]     S_cc: 15 x 15 (current state)
//!         [ S_1c   S_11  ...  S_1N ]     S_cn: 15 x 6  (current / clone n)
//!         [  ...                   ]     S_nm: 6 x 6   (clone n / clone m)
//! ```
//! Stored as one boxed 15 x 15 block, `N` boxed 15 x 6 blocks and `N x N` boxed 6 x 6 blocks, all
//! allocated in [`Ekf::new`]. A propagation step only changes `S_cc <- A S_cc A^T + noise` and
//! `S_cn <- A S_cn`; the clone-clone blocks are untouched. The cross-block products are deferred:
//! the filter accumulates `Phi = A_k ... A_{m}` since the last clone or update (the paper's
//! accumulated transition) and applies `S_cn <- Phi S_cn` only when a clone or an update needs
//! them, so the per-sample cost does not depend on `N`. `A` is applied through its 3 x 3 blocks
//! ([`propagation::Transition::apply_rows`]), never as a dense product.
//!
//! # Cloning and marginalisation
//! [`Ekf::clone_pose`] copies the current `(R, p)` at the filter time; the new clone's error is the
//! attitude and position rows of the current error (`J_c`: rows theta and p of the accumulated
//! transition, here composed with the propagation already applied), so
//! `S_nn = J S_cc J^T`, `S_cn = S_cc J^T`, `S_nm = J S_cm`. When the window holds `N` clones the
//! oldest is marginalised first (its rows and columns removed).
//!
//! # Measurement ([`measurement`])
//! Between clones `i` and `j`: `z_ij` (segment-average network velocity in clone i's yaw frame
//! `L_i`), `N_ij = Lambda_c (sum alpha_t^2 diag(s_t)) Lambda_c + N_0`,
//! `h_ij = R_{z,i}^T (p_j - p_i) / dt_ij`; Jacobian blocks `H_p_i = -R_{z,i}^T / dt_ij`,
//! `H_p_j = R_{z,i}^T / dt_ij`, `H_theta_i = [h_ij]x e_z j_psi(R_i)` (`j_psi` derived for the left
//! perturbation in [`crate::geometry::yaw_jacobian_left`]). The update uses
//! `M = Sigma H^T` (block rows: only clone i's and j's columns of `Sigma` enter), `S = H M + N`,
//! `K = M S^-1`, the Joseph form
//! `(I - KH) Sigma (I - KH)^T + K N K^T = Sigma - K M^T - M K^T + K S K^T` applied block by block,
//! symmetrisation, and injection of `dX = K r` into the current state and every clone. A
//! chi-square gate on `r^T S^-1 r` (after a warm-up) rejects outliers; counters record accepted,
//! gated and invalid updates.
//!
//! # Consistency: first-estimate Jacobians (deviation from the plain paper EKF, on by default)
//! The global yaw is unobservable: rotating every attitude, velocity and position about world z
//! leaves every measurement unchanged. In this error state that direction is
//! `N = [e_z, e_z x v, e_z x p, 0, 0 | e_z, e_z x p_n ...]` and depends on the nominal. `H N = 0`
//! and `A_k N(x_k) = N(x_{k+1})` hold at any single linearisation point, but each update moves the
//! nominal, so the covariance keeps the direction of the *prior* while the next Jacobians use the
//! *posterior*. Spurious heading information then builds up. In 60 s Monte-Carlo runs the effect
//! is small, but over minutes the yaw and gyro-z-bias NEES grew to about 16 (normalised) and a
//! 10-minute run ended with a 27 deg heading error. With
//! [`EkfConfig::first_estimate_jacobians`] the filter linearises consistently (as MSCKF 2.0 does):
//! the first propagation step after an update evaluates `A_v,theta`, `A_p,theta` at the prior
//! velocity and position, and the yaw block of `H` uses the clone positions as first estimated.
//! The paper's Jacobians are otherwise unchanged ([`propagation::Transition`] and
//! [`measurement::segment_model`] are exactly the appendix's and are tested against finite
//! differences).
//!
//! # Initialisation and health
//! [`Ekf::init_from_state`] (e.g. from ground truth) or [`Ekf::init_static`] with a
//! [`StaticInit`] accumulator (roll/pitch from the mean specific force, gyro bias from the mean
//! rate). After every step the filter checks that the state and current covariance are finite,
//! the diagonal positive and within limits; after every update (configurable) the whole covariance
//! is Cholesky-factorised (a clone taken at the filter time is left out of that check: it is an
//! exact copy of the current attitude and position, so the full matrix is singular by
//! construction until the next propagation). Pivots within [`health::PIVOT_TOLERANCE`] of the
//! largest variance count as zero: unbounded absolute variances (global position, yaw times
//! distance) next to tiny clone-to-clone variances put rounding right at such pivots after long
//! runs, and resetting the covariance for that would discard real uncertainty. A fault is recorded as a [`HealthEvent`], handled by the
//! [`RecoveryPolicy`], and returned as [`EkfError::Fault`]; it is never silently propagated.
//!
//! # Zero-velocity updates ([`zupt`])
//! An addition to the paper's filter: [`Ekf::update_zero_velocity`] measures the current velocity
//! as 0 (`H` = the velocity rows of the current state), gated and never inflated. The pipeline
//! applies it while [`zupt::StillnessDetector`] reads the IMU as still, for legged carriers only.
//!
//! Dead reckoning is the same filter without [`Ekf::update_segment`] calls (zero-velocity updates
//! use the IMU alone, so dead reckoning keeps them).

pub mod config;
mod filter;
pub mod health;
pub mod measurement;
pub mod propagation;
pub mod static_init;
pub mod zupt;

pub use config::{Carrier, EkfConfig, RecoveryPolicy, CARRIERS};
pub use filter::{ClonePose, Counters, Ekf, UpdateOutcome, EVENT_HISTORY};
pub use health::{HealthEvent, HealthKind, Recovery};
pub use propagation::{Matrix15, Matrix15x6, NavState, Transition, Vector15};
pub use static_init::{StaticEstimate, StaticInit, StaticInitProblem};
pub use zupt::{StillnessDetector, ZuptConfig};

/// Faults and misuse the filter reports.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum EkfError {
    /// `propagate`, `clone_pose` or `update_segment` before an initialisation.
    #[error("filter not initialised: call init_from_state or init_static first")]
    NotInitialised,
    /// The filter halted after a fault.
    #[error("filter halted after a fault: re-initialise it (init_from_state or init_static)")]
    Halted,
    /// A configuration value is invalid.
    #[error("invalid filter configuration: {0}")]
    InvalidConfig(&'static str),
    /// The initial state has a NaN or infinite component.
    #[error("initial state is not finite")]
    NonFiniteInit,
    /// An IMU sample with a NaN or infinite value (rejected, filter unchanged).
    #[error("IMU sample at {t_ns} ns is not finite (rejected)")]
    NonFiniteImu { t_ns: i64 },
    /// An IMU sample beyond the configured magnitude limits (rejected, filter unchanged).
    #[error("IMU sample at {t_ns} ns exceeds max_abs_acc_mps2 / max_abs_gyro_rps (rejected)")]
    ImuOutOfRange { t_ns: i64 },
    /// An IMU sample older than the filter time (rejected, filter unchanged).
    #[error("IMU sample at {t_ns} ns is older than the filter time {filter_t_ns} ns (rejected)")]
    TimeNotMonotonic { t_ns: i64, filter_t_ns: i64 },
    /// The gap since the last sample exceeds `max_gap_s` (rejected, filter unchanged at its old
    /// time; re-initialise to continue past the gap).
    #[error("IMU gap of {gap_ns} ns before the sample at {t_ns} ns exceeds {max_gap_ns} ns: re-initialise the filter")]
    TimeGap { t_ns: i64, gap_ns: i64, max_gap_ns: i64 },
    /// `clone_pose` with a tag already in the window.
    #[error("clone tag {tag} is already in the window")]
    DuplicateClone { tag: u64 },
    /// `clone_pose` at a filter time that already has a clone (no propagation in between).
    #[error("clone tag {tag}: clone {existing} was already taken at t = {t_ns} ns; propagate first")]
    CloneTimeTaken { tag: u64, existing: u64, t_ns: i64 },
    /// A clone tag that is not (or no longer) in the window.
    #[error("clone tag {tag} is not in the window (never cloned, or marginalised)")]
    UnknownClone { tag: u64 },
    /// Segment end clone not later than its start clone.
    #[error("segment {tag_i} -> {tag_j}: the end clone must be later than the start clone (dt = {dt_ns} ns)")]
    BadSegment { tag_i: u64, tag_j: u64, dt_ns: i64 },
    /// Carrier index outside `0..4`.
    #[error("carrier index {0} out of range 0..4 (vehicle, pedestrian, quadruped, drone)")]
    BadCarrier(usize),
    /// Output buffer too small.
    #[error("buffer too small: need {need} values, have {have}")]
    BufferTooSmall { need: usize, have: usize },
    /// Aggregation range outside the network output.
    #[error("segment samples {start}..{end} empty or outside the {len}-sample network output")]
    BadAggregation { start: usize, end: usize, len: usize },
    /// Static initialisation not possible.
    #[error("static initialisation: {0}")]
    StaticInit(StaticInitProblem),
    /// A health fault was detected and handled by the recovery policy.
    #[error("filter fault: {0}")]
    Fault(HealthEvent),
}
