//! Filter configuration: noise model, initial uncertainty, measurement calibration, gating and
//! health limits. All values are SI; names carry their units.

use super::EkfError;

/// Number of carrier classes; the carrier index of a measurement is `0..CARRIERS`.
pub const CARRIERS: usize = 4;

/// Carrier classes in the order of the model manifest's `carriers` list.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Carrier {
    Vehicle = 0,
    Pedestrian = 1,
    Quadruped = 2,
    Drone = 3,
}

impl Carrier {
    /// The carrier of a manifest index (`0..4`), or `None`.
    pub const fn from_index(i: usize) -> Option<Self> {
        match i {
            0 => Some(Self::Vehicle),
            1 => Some(Self::Pedestrian),
            2 => Some(Self::Quadruped),
            3 => Some(Self::Drone),
            _ => None,
        }
    }
}

/// What the filter does after a health fault (NaN, non-positive-definite covariance, divergence).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RecoveryPolicy {
    /// If the nominal state is still finite: reset the current-state covariance to the initial
    /// sigmas, drop every clone (their correlations are no longer trustworthy) and keep the
    /// nominal state. Otherwise halt.
    ResetCovariance,
    /// Always halt: every later call returns [`EkfError::Halted`] until the filter is
    /// re-initialised.
    Halt,
}

/// Configuration of [`super::Ekf`].
///
/// Noise convention (as in TLIO and the paper's `W`, `Q`): the IMU white-noise sigmas are
/// **per-sample** standard deviations at the nominal IMU rate `imu_rate_hz`
/// (`sigma = density * sqrt(rate)`); a step of another length `dt` uses the same density, i.e.
/// `W` is scaled by `dt_nominal / dt`. Bias random walks are continuous densities: the bias
/// variance grows by `sigma^2 * dt`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EkfConfig {
    /// Nominal IMU sample rate, Hz (200 for MosaicIMU).
    pub imu_rate_hz: f64,
    /// Gyroscope white noise, per-sample sigma at `imu_rate_hz`, rad/s.
    pub gyro_noise_rps: f64,
    /// Accelerometer white noise, per-sample sigma at `imu_rate_hz`, m/s^2.
    pub acc_noise_mps2: f64,
    /// Gyroscope bias random walk, rad/s per sqrt(s).
    pub gyro_bias_rw_rps_sqrt_s: f64,
    /// Accelerometer bias random walk, m/s^2 per sqrt(s).
    pub acc_bias_rw_mps2_sqrt_s: f64,
    /// Initial roll and pitch sigma (world x and y components of the attitude error), rad.
    pub init_sigma_roll_pitch_rad: f64,
    /// Initial yaw sigma (world z component of the attitude error), rad.
    pub init_sigma_yaw_rad: f64,
    /// Initial velocity sigma, m/s (each world axis).
    pub init_sigma_vel_mps: f64,
    /// Initial position sigma, m (each world axis). Must be > 0 so the covariance is definite.
    pub init_sigma_pos_m: f64,
    /// Initial gyroscope-bias sigma when the bias is unknown (a start in motion from a reference
    /// state, or a static initialisation that never found a still period), rad/s.
    pub init_sigma_gyro_bias_rps: f64,
    /// Initial accelerometer-bias sigma, m/s^2.
    pub init_sigma_acc_bias_mps2: f64,
    /// Velocity sigma used by the static initialisation (the body is still), m/s.
    pub static_init_sigma_vel_mps: f64,
    /// Gyroscope-bias sigma after a static initialisation that measured the bias as the still
    /// period's mean rate, rad/s.
    pub static_init_sigma_gyro_bias_rps: f64,
    /// Gravity magnitude, m/s^2; the world gravity vector is `[0, 0, -gravity_mps2]`.
    pub gravity_mps2: f64,
    /// Covariance floor `N_0` of the segment measurement (diagonal, frame L_i), (m/s)^2.
    pub n0_floor_mps2: [f64; 3],
    /// Carrier reliability scaling `Lambda_c = diag(lambda)` per carrier (index as [`Carrier`]),
    /// dimensionless; the aggregated variance is multiplied by `lambda^2` per axis.
    pub lambda: [[f64; 3]; CARRIERS],
    /// Chi-square gate on the normalised innovation squared (3 dof; 11.345 = 99%).
    pub chi2_gate: f64,
    /// Robust gating: an update whose NIS exceeds `chi2_gate` has its measurement noise `N`
    /// inflated by the smallest factor in `[1, gate_max_inflation]` that brings the NIS down to
    /// the gate, and is applied with it; only when even this factor is not enough is it rejected.
    /// 1.0 is the plain gate (reject every update above it). Dimensionless, >= 1.
    pub gate_max_inflation: f64,
    /// The gate applies only once the filter has run this long since initialisation, s.
    pub gate_warmup_s: f64,
    /// Largest accepted gap between IMU samples, s; a longer gap is an error.
    pub max_gap_s: f64,
    /// IMU samples with any accelerometer component beyond this magnitude are rejected, m/s^2.
    pub max_abs_acc_mps2: f64,
    /// IMU samples with any gyroscope component beyond this magnitude are rejected, rad/s.
    pub max_abs_gyro_rps: f64,
    /// Divergence: nominal speed above this, m/s.
    pub max_speed_mps: f64,
    /// Divergence: any current-state covariance diagonal entry above this (units of the state).
    pub max_variance: f64,
    /// Run the full positive-definiteness check (Cholesky of the whole covariance) after every
    /// accepted update. The cheap checks (finite state, positive finite diagonal) always run.
    pub full_check_on_update: bool,
    /// What to do after a health fault.
    pub recovery: RecoveryPolicy,
    /// First-estimate Jacobians (FEJ) for the global-yaw direction: the first propagation step
    /// after an update linearises `A_v,theta`, `A_p,theta` at the prior velocity and position, and
    /// the yaw block of `H` uses the clone positions as first estimated. Keeps absolute heading
    /// unobservable (consistent) over long runs; `false` gives the plain EKF of the paper.
    pub first_estimate_jacobians: bool,
}

impl Default for EkfConfig {
    /// TLIO-like defaults (per-sample sigmas at 200 Hz), gate 11.345 after 10 s.
    fn default() -> Self {
        Self {
            imu_rate_hz: 200.0,
            gyro_noise_rps: 0.01,
            acc_noise_mps2: 0.0316,
            gyro_bias_rw_rps_sqrt_s: 1e-6,
            acc_bias_rw_mps2_sqrt_s: 1e-4,
            init_sigma_roll_pitch_rad: 1.0_f64.to_radians(),
            init_sigma_yaw_rad: 0.1_f64.to_radians(),
            init_sigma_vel_mps: 1.0,
            init_sigma_pos_m: 1e-3,
            init_sigma_gyro_bias_rps: 1e-3,
            init_sigma_acc_bias_mps2: 0.02,
            static_init_sigma_vel_mps: 0.05,
            static_init_sigma_gyro_bias_rps: 1e-3,
            gravity_mps2: 9.81,
            n0_floor_mps2: [1e-4; 3],
            lambda: [[1.0; 3]; CARRIERS],
            chi2_gate: 11.345,
            gate_max_inflation: 1.0,
            gate_warmup_s: 10.0,
            max_gap_s: 0.1,
            max_abs_acc_mps2: crate::imu::MAX_ABS_ACC_MPS2,
            max_abs_gyro_rps: crate::imu::MAX_ABS_GYRO_RPS,
            max_speed_mps: 1e4,
            max_variance: 1e12,
            full_check_on_update: true,
            recovery: RecoveryPolicy::ResetCovariance,
            first_estimate_jacobians: true,
        }
    }
}

impl EkfConfig {
    /// Sets the IMU white noise from noise densities (m/s^2/sqrt(Hz), rad/s/sqrt(Hz)) at `rate_hz`.
    pub fn with_noise_densities(mut self, acc_density: f64, gyro_density: f64, rate_hz: f64) -> Self {
        let s = libm_sqrt(rate_hz);
        self.imu_rate_hz = rate_hz;
        self.acc_noise_mps2 = acc_density * s;
        self.gyro_noise_rps = gyro_density * s;
        self
    }

    /// Checks every field; the filter refuses a configuration that fails.
    pub fn validate(&self) -> Result<(), EkfError> {
        let pos = |v: f64| v.is_finite() && v > 0.0;
        let nonneg = |v: f64| v.is_finite() && v >= 0.0;
        let checks: [(bool, &'static str); 22] = [
            (pos(self.imu_rate_hz), "imu_rate_hz must be > 0"),
            (nonneg(self.gyro_noise_rps), "gyro_noise_rps must be finite and >= 0"),
            (nonneg(self.acc_noise_mps2), "acc_noise_mps2 must be finite and >= 0"),
            (nonneg(self.gyro_bias_rw_rps_sqrt_s), "gyro_bias_rw_rps_sqrt_s must be finite and >= 0"),
            (nonneg(self.acc_bias_rw_mps2_sqrt_s), "acc_bias_rw_mps2_sqrt_s must be finite and >= 0"),
            (pos(self.init_sigma_roll_pitch_rad), "init_sigma_roll_pitch_rad must be > 0"),
            (pos(self.init_sigma_yaw_rad), "init_sigma_yaw_rad must be > 0"),
            (pos(self.init_sigma_vel_mps), "init_sigma_vel_mps must be > 0"),
            (pos(self.init_sigma_pos_m), "init_sigma_pos_m must be > 0"),
            (pos(self.init_sigma_gyro_bias_rps), "init_sigma_gyro_bias_rps must be > 0"),
            (pos(self.init_sigma_acc_bias_mps2), "init_sigma_acc_bias_mps2 must be > 0"),
            (pos(self.static_init_sigma_vel_mps), "static_init_sigma_vel_mps must be > 0"),
            (pos(self.static_init_sigma_gyro_bias_rps), "static_init_sigma_gyro_bias_rps must be > 0"),
            (pos(self.gravity_mps2), "gravity_mps2 must be > 0"),
            (self.n0_floor_mps2.iter().all(|&v| nonneg(v)), "n0_floor_mps2 must be finite and >= 0"),
            (self.lambda.iter().flatten().all(|&v| pos(v)), "lambda entries must be finite and > 0"),
            (pos(self.chi2_gate), "chi2_gate must be > 0"),
            (
                self.gate_max_inflation.is_finite() && self.gate_max_inflation >= 1.0,
                "gate_max_inflation must be finite and >= 1",
            ),
            (nonneg(self.gate_warmup_s), "gate_warmup_s must be finite and >= 0"),
            (pos(self.max_gap_s) && self.max_gap_s < 9.0e9, "max_gap_s must be > 0 (and below 9e9)"),
            (
                self.max_abs_acc_mps2 > 0.0 && self.max_abs_gyro_rps > 0.0,
                "max_abs_acc_mps2 and max_abs_gyro_rps must be > 0 (may be infinite)",
            ),
            (self.max_speed_mps > 0.0 && self.max_variance > 0.0, "max_speed_mps and max_variance must be > 0"),
        ];
        for (ok, what) in checks {
            if !ok {
                return Err(EkfError::InvalidConfig(what));
            }
        }
        Ok(())
    }

    /// Nominal IMU sample interval, s.
    pub fn nominal_dt_s(&self) -> f64 {
        1.0 / self.imu_rate_hz
    }
}

fn libm_sqrt(x: f64) -> f64 {
    crate::geometry::fm::sqrt(x)
}
