//! Test support for the EKF tests: a smooth 3-D trajectory with analytic derivatives, the exact
//! IMU it produces (plus noise and random-walk biases), and a driver that runs the filter on it
//! with simulated segment measurements.
#![allow(dead_code, clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use mosaic_runtime::ekf::{Ekf, EkfConfig, NavState, UpdateOutcome};
use mosaic_runtime::geometry::{rz, so3_exp, so3_log, yaw_of};
use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};

pub const RATE_HZ: f64 = 200.0;
pub const DT_NS: i64 = 5_000_000;

/// `a sin(w t + phi)` with derivatives.
#[derive(Debug, Clone, Copy)]
pub struct Sine {
    pub a: f64,
    pub w: f64,
    pub phi: f64,
}

impl Sine {
    fn f(&self, t: f64) -> f64 {
        self.a * (self.w * t + self.phi).sin()
    }
    fn d1(&self, t: f64) -> f64 {
        self.a * self.w * (self.w * t + self.phi).cos()
    }
    fn d2(&self, t: f64) -> f64 {
        -self.a * self.w * self.w * (self.w * t + self.phi).sin()
    }
}

/// Smooth 3-D motion: each position axis and each Euler angle is a sum of sines (yaw also has a
/// constant turn rate). Attitude `R = R_z(yaw) R_y(pitch) R_x(roll)`.
#[derive(Debug, Clone)]
pub struct Trajectory {
    pub pos: [[Sine; 3]; 3],
    pub roll: [Sine; 2],
    pub pitch: [Sine; 2],
    pub yaw: [Sine; 2],
    pub yaw0: f64,
    pub yaw_rate: f64,
}

/// True kinematics at one instant.
#[derive(Debug, Clone, Copy)]
pub struct Kin {
    pub r: Matrix3<f64>,
    pub p: Vector3<f64>,
    pub v: Vector3<f64>,
    pub a: Vector3<f64>,
    /// Body-frame angular rate, rad/s.
    pub w_b: Vector3<f64>,
}

fn sum(s: &[Sine], t: f64) -> (f64, f64, f64) {
    s.iter().fold((0.0, 0.0, 0.0), |(a, b, c), x| (a + x.f(t), b + x.d1(t), c + x.d2(t)))
}

impl Trajectory {
    /// A random trajectory: about 1-2 m/s, accelerations of a few tenths of m/s^2, roll and pitch
    /// within about +-8 deg, continuous turning.
    pub fn random(rng: &mut StdRng) -> Self {
        let mut s = |a_lo: f64, a_hi: f64, w_lo: f64, w_hi: f64| Sine {
            a: rng.gen_range(a_lo..a_hi),
            w: rng.gen_range(w_lo..w_hi),
            phi: rng.gen_range(0.0..std::f64::consts::TAU),
        };
        let pos = [
            [s(15.0, 30.0, 0.02, 0.05), s(1.0, 3.0, 0.2, 0.4), s(0.1, 0.3, 1.0, 2.0)],
            [s(15.0, 30.0, 0.02, 0.05), s(1.0, 3.0, 0.2, 0.4), s(0.1, 0.3, 1.0, 2.0)],
            [s(1.0, 3.0, 0.03, 0.08), s(0.2, 0.5, 0.3, 0.6), s(0.02, 0.05, 1.0, 2.0)],
        ];
        let roll = [s(0.03, 0.1, 0.1, 0.4), s(0.005, 0.02, 1.0, 3.0)];
        let pitch = [s(0.03, 0.1, 0.1, 0.4), s(0.005, 0.02, 1.0, 3.0)];
        let yaw = [s(0.2, 0.6, 0.05, 0.3), s(0.01, 0.03, 1.0, 3.0)];
        let yaw0 = rng.gen_range(-3.0..3.0);
        let yaw_rate = rng.gen_range(-0.1..0.1);
        Self { pos, roll, pitch, yaw, yaw0, yaw_rate }
    }

    pub fn kin(&self, t: f64) -> Kin {
        let mut p = Vector3::zeros();
        let mut v = Vector3::zeros();
        let mut a = Vector3::zeros();
        for k in 0..3 {
            let (f, d1, d2) = sum(&self.pos[k], t);
            p[k] = f;
            v[k] = d1;
            a[k] = d2;
        }
        let (phi, dphi, _) = sum(&self.roll, t);
        let (th, dth, _) = sum(&self.pitch, t);
        let (ps, dps, _) = sum(&self.yaw, t);
        let psi = ps + self.yaw0 + self.yaw_rate * t;
        let dpsi = dps + self.yaw_rate;
        let r = *UnitQuaternion::from_euler_angles(phi, th, psi).to_rotation_matrix().matrix();
        // Body rate of R = Rz(psi) Ry(theta) Rx(phi).
        let w_b = Vector3::new(
            dphi - dpsi * th.sin(),
            dth * phi.cos() + dpsi * phi.sin() * th.cos(),
            -dth * phi.sin() + dpsi * phi.cos() * th.cos(),
        );
        Kin { r, p, v, a, w_b }
    }

    /// Noise-free point-sampled IMU (specific force, body rate) at time `t` for gravity `g`.
    pub fn imu(&self, t: f64, g: f64) -> (Vector3<f64>, Vector3<f64>) {
        let k = self.kin(t);
        let f = k.r.transpose() * (k.a + Vector3::new(0.0, 0.0, g));
        (f, k.w_b)
    }

    /// Noise-free integrating IMU: the sample stamped `t` is the exact average over `[t, t + dt]`
    /// as a delta-angle / delta-velocity IMU reports it: `gyro = Log(R(t)^T R(t+dt)) / dt`,
    /// `acc = R(t)^T ((v(t+dt) - v(t)) / dt + [0, 0, g])`. With it the filter's zero-order-hold
    /// attitude and velocity steps are exact (position up to the trapezoid rule), so a
    /// consistency test measures the estimator, not the sampling convention.
    pub fn imu_interval(&self, t: f64, dt: f64, g: f64) -> (Vector3<f64>, Vector3<f64>) {
        let k0 = self.kin(t);
        let k1 = self.kin(t + dt);
        let w = so3_log(&(k0.r.transpose() * k1.r)) / dt;
        let f = k0.r.transpose() * ((k1.v - k0.v) / dt + Vector3::new(0.0, 0.0, g));
        (f, w)
    }
}

pub fn gauss3(rng: &mut StdRng) -> Vector3<f64> {
    Vector3::new(StandardNormal.sample(rng), StandardNormal.sample(rng), StandardNormal.sample(rng))
}

pub fn gauss(rng: &mut StdRng) -> f64 {
    StandardNormal.sample(rng)
}

/// Simulated IMU with white noise and random-walk biases, matching the filter's noise model.
#[derive(Debug, Clone)]
pub struct ImuSim {
    pub bg: Vector3<f64>,
    pub ba: Vector3<f64>,
    pub cfg: EkfConfig,
}

impl ImuSim {
    /// Biases drawn from the filter's initial bias sigmas.
    pub fn new(cfg: &EkfConfig, rng: &mut StdRng) -> Self {
        Self {
            bg: gauss3(rng) * cfg.init_sigma_gyro_bias_rps,
            ba: gauss3(rng) * cfg.init_sigma_acc_bias_mps2,
            cfg: *cfg,
        }
    }

    /// Measured sample at `t` (integrating IMU over `[t, t + dt]`), then advances the biases by
    /// one step of `dt`.
    pub fn sample(&mut self, traj: &Trajectory, t: f64, dt: f64, rng: &mut StdRng) -> (Vector3<f64>, Vector3<f64>) {
        let (f, w) = traj.imu_interval(t, dt, self.cfg.gravity_mps2);
        let acc = f + self.ba + gauss3(rng) * self.cfg.acc_noise_mps2;
        let gyro = w + self.bg + gauss3(rng) * self.cfg.gyro_noise_rps;
        self.bg += gauss3(rng) * (self.cfg.gyro_bias_rw_rps_sqrt_s * dt.sqrt());
        self.ba += gauss3(rng) * (self.cfg.acc_bias_rw_mps2_sqrt_s * dt.sqrt());
        (acc, gyro)
    }

    pub fn true_state(&self, k: &Kin) -> NavState {
        NavState {
            r_wb: UnitQuaternion::from_matrix(&k.r),
            v_w_mps: k.v,
            p_w_m: k.p,
            bg_rps: self.bg,
            ba_mps2: self.ba,
        }
    }
}

/// Initial filter state: the truth minus an error drawn from the filter's initial covariance.
pub fn perturbed_init(truth: &NavState, cfg: &EkfConfig, rng: &mut StdRng) -> NavState {
    let dth = Vector3::new(
        gauss(rng) * cfg.init_sigma_roll_pitch_rad,
        gauss(rng) * cfg.init_sigma_roll_pitch_rad,
        gauss(rng) * cfg.init_sigma_yaw_rad,
    );
    NavState {
        r_wb: UnitQuaternion::from_matrix(&(so3_exp(&(-dth)) * truth.r_wb.to_rotation_matrix().matrix())),
        v_w_mps: truth.v_w_mps - gauss3(rng) * cfg.init_sigma_vel_mps,
        p_w_m: truth.p_w_m - gauss3(rng) * cfg.init_sigma_pos_m,
        bg_rps: Vector3::zeros(),
        ba_mps2: Vector3::zeros(),
    }
}

/// Settings of one simulated run.
#[derive(Debug, Clone, Copy)]
pub struct RunSpec {
    pub seed: u64,
    pub duration_s: f64,
    /// Samples between clones (one segment update per new clone).
    pub clone_every: usize,
    pub updates: bool,
    /// Aggregated network variance per axis (before Lambda and N0), (m/s)^2.
    pub var_li: [f64; 3],
    pub carrier: usize,
    /// Record NEES every this many clones.
    pub nees_every_clones: usize,
}

#[derive(Debug, Default, Clone)]
pub struct RunResult {
    /// (time s, NEES of the 15-dim current state) at the checkpoints.
    pub nees: Vec<(f64, f64)>,
    /// NIS of every update that reached the gate.
    pub nis: Vec<f64>,
    /// 3-D position error at every clone, m.
    pub pos_err: Vec<f64>,
    pub accepted: u64,
    pub gated: u64,
    pub invalid: u64,
}

/// Runs filter `Ekf<N>` on a random trajectory with simulated segment measurements.
pub fn run<const N: usize>(cfg: &EkfConfig, spec: &RunSpec) -> RunResult {
    let mut rng = StdRng::seed_from_u64(spec.seed);
    let traj = Trajectory::random(&mut rng);
    let mut imu = ImuSim::new(cfg, &mut rng);
    let mut ekf = Ekf::<N>::new(*cfg).expect("config");
    let k0 = traj.kin(0.0);
    let x0 = perturbed_init(&imu.true_state(&k0), cfg, &mut rng);
    ekf.init_from_state(0, x0.r_wb, x0.v_w_mps, x0.p_w_m, x0.bg_rps, x0.ba_mps2).expect("init");
    let dt = 1.0 / RATE_HZ;
    let steps = (spec.duration_s * RATE_HZ).round() as usize;
    let lambda = cfg.lambda[spec.carrier];
    let n_sigma: Vec<f64> =
        (0..3).map(|a| (lambda[a] * lambda[a] * spec.var_li[a] + cfg.n0_floor_mps2[a]).sqrt()).collect();
    let mut prev_clone: Option<(u64, Kin)> = None;
    let mut out = RunResult::default();
    let mut clones = 0usize;
    for k in 0..=steps {
        let t = k as f64 * dt;
        let kin = traj.kin(t);
        let truth = imu.true_state(&kin);
        let (acc, gyro) = imu.sample(&traj, t, dt, &mut rng);
        ekf.propagate(k as i64 * DT_NS, acc, gyro).expect("propagate");
        if k % spec.clone_every != 0 {
            continue;
        }
        let tag = k as u64;
        ekf.clone_pose(tag).expect("clone");
        clones += 1;
        if spec.updates {
            if let Some((tag_i, kin_i)) = prev_clone {
                let dt_ij = (tag - tag_i) as f64 * dt;
                let h_true = rz(yaw_of(&kin_i.r)).transpose() * (kin.p - kin_i.p) / dt_ij;
                let z = h_true
                    + Vector3::new(
                        gauss(&mut rng) * n_sigma[0],
                        gauss(&mut rng) * n_sigma[1],
                        gauss(&mut rng) * n_sigma[2],
                    );
                match ekf.update_segment(tag_i, tag, z, Vector3::from(spec.var_li), spec.carrier).expect("update") {
                    UpdateOutcome::Accepted { nis, .. } => out.nis.push(nis),
                    UpdateOutcome::RejectedByGate { nis } => out.nis.push(nis),
                    UpdateOutcome::RejectedInvalid => {}
                }
            }
        }
        prev_clone = Some((tag, kin));
        out.pos_err.push((ekf.position_w_m() - truth.p_w_m).norm());
        if clones.is_multiple_of(spec.nees_every_clones) {
            let e = truth.boxminus(ekf.state());
            let p = ekf.covariance_current();
            let nees = (e.transpose() * p.try_inverse().expect("P invertible") * e)[(0, 0)];
            out.nees.push((t, nees));
        }
    }
    let c = ekf.counters();
    out.accepted = c.accepted;
    out.gated = c.rejected_gate;
    out.invalid = c.rejected_invalid;
    out
}

/// Two-sided 95% interval of a chi-square variable with `dof` degrees of freedom divided by
/// `scale` (Wilson-Hilferty approximation; accurate to well below 1% for dof >= 10).
pub fn chi2_interval_95(dof: f64, scale: f64) -> (f64, f64) {
    let z = 1.959964;
    let c = 2.0 / (9.0 * dof);
    let q = |zz: f64| dof * (1.0 - c + zz * c.sqrt()).powi(3);
    (q(-z) / scale, q(z) / scale)
}
