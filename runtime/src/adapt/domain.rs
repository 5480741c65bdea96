//! Synthetic target domains: a recorded sequence as a differently mounted, lower-grade IMU would
//! have measured it.
//!
//! The sensor S is mounted on the original IMU body B with a fixed rotation `R_S^B` (ZYX Euler
//! angles). It measures the same motion in its own axes, through its own error model:
//!
//! ```text
//! x_S = R_S^B^T x_B                         (specific force m/s^2, angular rate rad/s)
//! y   = (1 + scale) * x_S + bias + vib(t) + n,   n ~ N(0, sigma^2) white, per sample and axis
//! vib(t) = A sin(phi(t) + phase_axis),  phi' = 2 pi f0 (1 + 0.1 sin(2 pi 0.05 t))
//! ```
//!
//! `vib` is the vibration an IMU picks up on an airframe without damping: a propeller tone at f0
//! whose frequency wanders by +-10 % as the motors change speed, on every axis (amplitude A per
//! axis, accelerometer and gyroscope).
//!
//! The shifted sequence's body frame is the sensor frame (`docs/contracts.md`: B is the IMU frame
//! after mounting), so its ground-truth attitude becomes `R_S^W = R_B^W R_S^B`; positions and
//! velocities of the body stay as they are (the sensor sits at the same point). Everything is
//! deterministic for a seed.

use nalgebra::{UnitQuaternion, Vector3};

use crate::imu::ImuSample;
use crate::pipeline::InitialState;
use crate::sequence::{GtState, InitMode, Sequence};

use super::rng::SplitMix;

/// A mounting rotation plus a sensor error profile.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct DomainShift {
    /// Name appended to the sequence's (`<name>+<shift>`).
    pub name: String,
    /// Mounting of the new sensor on the original body: roll, pitch, yaw (ZYX), degrees.
    pub mounting_rpy_deg: [f64; 3],
    /// Constant gyroscope bias, sensor axes, rad/s.
    pub gyro_bias_rps: [f64; 3],
    /// Constant accelerometer bias, sensor axes, m/s^2.
    pub acc_bias_mps2: [f64; 3],
    /// Gyroscope scale-factor error per axis (fraction: 0.02 = +2 %).
    pub gyro_scale: [f64; 3],
    /// Accelerometer scale-factor error per axis (fraction).
    pub acc_scale: [f64; 3],
    /// White gyroscope noise per sample, rad/s (1 sigma).
    pub gyro_noise_rps: f64,
    /// White accelerometer noise per sample, m/s^2 (1 sigma).
    pub acc_noise_mps2: f64,
    /// Vibration amplitude on the accelerometer, sensor axes, m/s^2 (0: none).
    pub acc_vibration_mps2: [f64; 3],
    /// Vibration amplitude on the gyroscope, sensor axes, rad/s.
    pub gyro_vibration_rps: [f64; 3],
    /// Vibration fundamental (propeller tone), Hz; below the 100 Hz Nyquist limit of 200 Hz data.
    pub vibration_hz: f64,
    /// Seed of the noise.
    pub seed: u64,
}

impl DomainShift {
    /// The demonstration's target domain: the IMU turned 90 deg about its up axis and tilted
    /// (roll 20 deg, pitch -15 deg), with a consumer-grade error profile (gyro bias ~0.4 deg/s,
    /// accelerometer bias ~0.1 m/s^2, 1.5-3 % scale errors, noise of a low-cost MEMS part at
    /// 200 Hz), hard-mounted on the airframe so that it picks up a 45 Hz propeller tone
    /// (2-3 m/s^2, 0.05-0.08 rad/s).
    pub fn demo() -> Self {
        Self {
            name: "mount90-lowcost-vib".into(),
            mounting_rpy_deg: [20.0, -15.0, 90.0],
            gyro_bias_rps: [0.006, -0.008, 0.005],
            acc_bias_mps2: [0.12, -0.09, 0.15],
            gyro_scale: [0.02, -0.015, 0.03],
            acc_scale: [-0.02, 0.025, 0.015],
            gyro_noise_rps: 0.004,
            acc_noise_mps2: 0.06,
            acc_vibration_mps2: [2.0, 2.5, 3.0],
            gyro_vibration_rps: [0.05, 0.06, 0.08],
            vibration_hz: 45.0,
            seed: 20_250_801,
        }
    }

    /// `R_S^B`: maps sensor-frame vectors into the original body frame.
    pub fn r_body_sensor(&self) -> UnitQuaternion<f64> {
        let [r, p, y] = self.mounting_rpy_deg.map(f64::to_radians);
        UnitQuaternion::from_euler_angles(r, p, y)
    }

    /// Whether every parameter is finite.
    pub fn is_finite(&self) -> bool {
        self.mounting_rpy_deg
            .iter()
            .chain(&self.gyro_bias_rps)
            .chain(&self.acc_bias_mps2)
            .chain(&self.gyro_scale)
            .chain(&self.acc_scale)
            .chain(&self.acc_vibration_mps2)
            .chain(&self.gyro_vibration_rps)
            .chain([&self.gyro_noise_rps, &self.acc_noise_mps2, &self.vibration_hz])
            .all(|v| v.is_finite())
            && self.gyro_noise_rps >= 0.0
            && self.acc_noise_mps2 >= 0.0
            && (0.0..100.0).contains(&self.vibration_hz)
    }

    /// The sequence as the shifted sensor measures it (same timestamps and trajectory).
    pub fn apply(&self, seq: &Sequence) -> Sequence {
        let r_bs = self.r_body_sensor();
        let r_sb = r_bs.inverse();
        let mut rng = SplitMix::new(self.seed);
        // Phase of the propeller tone, integrated sample by sample from its wandering frequency.
        let t0_ns = seq.imu.first().map_or(0, |s| s.t_ns);
        let mut phase = 0.0f64;
        let mut last_t_s = 0.0f64;
        let imu: Vec<ImuSample> = seq
            .imu
            .iter()
            .map(|s| {
                let t_s = (s.t_ns - t0_ns) as f64 * 1e-9;
                let f_hz = self.vibration_hz * (1.0 + 0.1 * (std::f64::consts::TAU * 0.05 * t_s).sin());
                phase += std::f64::consts::TAU * f_hz * (t_s - last_t_s);
                last_t_s = t_s;
                let a = r_sb * s.acc();
                let w = r_sb * s.gyro();
                let mut acc = [0f64; 3];
                let mut gyro = [0f64; 3];
                for i in 0..3 {
                    // A different phase per axis (the tone reaches each axis through the frame).
                    let vib = (phase + 2.1 * i as f64).sin();
                    acc[i] = (1.0 + self.acc_scale[i]) * a[i]
                        + self.acc_bias_mps2[i]
                        + self.acc_vibration_mps2[i] * vib
                        + self.acc_noise_mps2 * rng.normal();
                    gyro[i] = (1.0 + self.gyro_scale[i]) * w[i]
                        + self.gyro_bias_rps[i]
                        + self.gyro_vibration_rps[i] * vib
                        + self.gyro_noise_rps * rng.normal();
                }
                ImuSample::new(s.t_ns, acc, gyro)
            })
            .collect();
        let gt = seq.gt.as_ref().map(|g| {
            g.iter()
                .map(|x| GtState { t_ns: x.t_ns, p_w_m: x.p_w_m, q_wb: x.q_wb * r_bs, v_w_mps: x.v_w_mps })
                .collect()
        });
        Sequence {
            name: format!("{}+{}", seq.name, self.name),
            dir: seq.dir.clone(),
            carrier: seq.carrier,
            imu,
            gt,
            // A given initial attitude is the old sensor's, as the ground truth's is.
            init: match seq.init {
                InitMode::Given(s) => InitMode::Given(InitialState { q_wb: s.q_wb * r_bs, ..s }),
                other => other,
            },
            gravity_mps2: seq.gravity_mps2,
            origin: seq.origin,
        }
    }
}

/// Keeps samples `start..end` of a sequence (clamped), for shortened runs. A given initial
/// state holds at the first sample only: a slice that starts later initialises itself.
pub fn slice_sequence(seq: &Sequence, start: usize, end: usize) -> Sequence {
    let end = end.min(seq.imu.len());
    let start = start.min(end);
    let init = match seq.init {
        InitMode::Given(_) if start > 0 => InitMode::Static,
        other => other,
    };
    Sequence {
        name: seq.name.clone(),
        dir: seq.dir.clone(),
        carrier: seq.carrier,
        imu: seq.imu[start..end].to_vec(),
        gt: seq.gt.as_ref().map(|g| g[start.min(g.len())..end.min(g.len())].to_vec()),
        init,
        gravity_mps2: seq.gravity_mps2,
        origin: seq.origin,
    }
}

/// The same flight flown `k` times slower (`k` > 1) or faster (`k` < 1): the trajectory
/// `p'(t) = p(t / k)`, attitude `q'(t) = q(t / k)`, resampled at the original rate. The IMU is
/// recomputed from the recorded one: angular rate `w' = w / k`, specific force
/// `f' = f / k^2 + (1 - 1/k^2) R^T g_up` (the kinematic part scales with 1/k^2, gravity stays),
/// velocity `v' = v / k`. Needs ground truth sampled with the IMU (the canonical format); the
/// recorded sensor errors scale with the motion, a [`DomainShift`] applied afterwards adds new ones.
pub fn time_stretch(seq: &Sequence, k: f64) -> Result<Sequence, String> {
    if !(k.is_finite() && (0.25..=4.0).contains(&k)) {
        return Err(format!("time stretch {k} outside 0.25..4"));
    }
    let gt = seq.gt.as_ref().ok_or("time stretch needs ground truth")?;
    let n = seq.imu.len();
    if n < 2 || gt.len() != n || gt.iter().zip(&seq.imu).any(|(g, s)| g.t_ns != s.t_ns) {
        return Err("time stretch needs ground truth at every IMU sample".into());
    }
    let t0 = seq.imu[0].t_ns;
    let dt_ns = (seq.imu[n - 1].t_ns - t0) as f64 / (n - 1) as f64;
    let m = ((n - 1) as f64 * k).floor() as usize + 1;
    let g = seq.gravity_mps2;
    let inv_k2 = 1.0 / (k * k);
    let mut imu = Vec::with_capacity(m);
    let mut out_gt = Vec::with_capacity(m);
    for j in 0..m {
        let src = (j as f64 / k).min((n - 1) as f64);
        let i = (src.floor() as usize).min(n - 2);
        let a = src - i as f64;
        let lerp = |x: Vector3<f64>, y: Vector3<f64>| x * (1.0 - a) + y * a;
        let (s0, s1, g0, g1) = (&seq.imu[i], &seq.imu[i + 1], &gt[i], &gt[i + 1]);
        let q = g0.q_wb.slerp(&g1.q_wb, a);
        let f = lerp(s0.acc(), s1.acc()) * inv_k2 + still_specific_force(&q, g) * (1.0 - inv_k2);
        let w = lerp(s0.gyro(), s1.gyro()) / k;
        let t_ns = t0 + (j as f64 * dt_ns).round() as i64;
        imu.push(ImuSample::new(t_ns, [f.x, f.y, f.z], [w.x, w.y, w.z]));
        out_gt.push(GtState {
            t_ns,
            p_w_m: lerp(g0.p_w_m, g1.p_w_m),
            q_wb: q,
            v_w_mps: lerp(g0.v_w_mps, g1.v_w_mps) / k,
        });
    }
    Ok(Sequence {
        name: format!("{}+slow{k}", seq.name),
        dir: seq.dir.clone(),
        carrier: seq.carrier,
        imu,
        gt: Some(out_gt),
        init: match seq.init {
            InitMode::Given(s) => InitMode::Given(InitialState { v_w_mps: s.v_w_mps / k, ..s }),
            other => other,
        },
        gravity_mps2: seq.gravity_mps2,
        origin: seq.origin,
    })
}

/// Specific force (m/s^2, body frame) a still body with attitude `q_wb` measures.
pub fn still_specific_force(q_wb: &UnitQuaternion<f64>, gravity_mps2: f64) -> Vector3<f64> {
    q_wb.inverse() * Vector3::new(0.0, 0.0, gravity_mps2)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sequence::InitMode;

    fn still_sequence(n: usize, q: UnitQuaternion<f64>) -> Sequence {
        let f = still_specific_force(&q, 9.81);
        Sequence {
            name: "still".into(),
            dir: std::path::PathBuf::from("."),
            carrier: Some(0),
            imu: (0..n).map(|i| ImuSample::new(i as i64 * 5_000_000, [f.x, f.y, f.z], [0.0, 0.0, 0.1])).collect(),
            gt: Some(
                (0..n)
                    .map(|i| GtState {
                        t_ns: i as i64 * 5_000_000,
                        p_w_m: Vector3::new(i as f64, 0.0, 0.0),
                        q_wb: q,
                        v_w_mps: Vector3::new(200.0, 0.0, 0.0),
                    })
                    .collect(),
            ),
            init: InitMode::Static,
            gravity_mps2: 9.81,
            origin: crate::sequence::Origin::Simulated,
        }
    }

    #[test]
    fn error_free_shift_is_a_consistent_remounting() {
        let q = UnitQuaternion::from_euler_angles(0.1, -0.2, 0.7);
        let seq = still_sequence(10, q);
        let shift = DomainShift {
            gyro_bias_rps: [0.0; 3],
            acc_bias_mps2: [0.0; 3],
            gyro_scale: [0.0; 3],
            acc_scale: [0.0; 3],
            gyro_noise_rps: 0.0,
            acc_noise_mps2: 0.0,
            acc_vibration_mps2: [0.0; 3],
            gyro_vibration_rps: [0.0; 3],
            ..DomainShift::demo()
        };
        let out = shift.apply(&seq);
        let gt = out.gt.as_ref().expect("gt");
        for (s, g) in out.imu.iter().zip(gt) {
            // The new attitude explains the new readings: still specific force in sensor axes.
            let want = still_specific_force(&g.q_wb, 9.81);
            assert!((s.acc() - want).norm() < 1e-9, "{:?} vs {want:?}", s.acc());
            // Angular rate is the same physical vector, now in sensor axes.
            let w_b = shift.r_body_sensor() * s.gyro();
            assert!((w_b - Vector3::new(0.0, 0.0, 0.1)).norm() < 1e-12);
        }
        assert_eq!(gt[3].p_w_m, seq.gt.as_ref().expect("gt")[3].p_w_m);
        assert_eq!(gt[3].v_w_mps, Vector3::new(200.0, 0.0, 0.0));
        assert_eq!(out.name, "still+mount90-lowcost-vib");
    }

    #[test]
    fn errors_are_applied_and_deterministic() {
        let seq = still_sequence(20_000, UnitQuaternion::identity());
        let vibrating = DomainShift { mounting_rpy_deg: [0.0; 3], ..DomainShift::demo() };
        let shift = DomainShift { acc_vibration_mps2: [0.0; 3], gyro_vibration_rps: [0.0; 3], ..vibrating.clone() };
        let a = shift.apply(&seq);
        let b = shift.apply(&seq);
        assert_eq!(a.imu, b.imu);
        let n = a.imu.len() as f64;
        let mean = |f: &dyn Fn(&ImuSample) -> f64| a.imu.iter().map(f).sum::<f64>() / n;
        // z accel: (1 + 0.015) * 9.81 + 0.15; x gyro: bias only; z gyro: (1 + 0.03) * 0.1 + 0.005.
        assert!((mean(&|s| s.acc_mps2[2]) - (1.015 * 9.81 + 0.15)).abs() < 3e-3);
        assert!((mean(&|s| s.gyro_rps[0]) - 0.006).abs() < 2e-4);
        assert!((mean(&|s| s.gyro_rps[2]) - (1.03 * 0.1 + 0.005)).abs() < 2e-4);
        let var = a.imu.iter().map(|s| (s.acc_mps2[0] - 0.12).powi(2)).sum::<f64>() / n;
        assert!((var.sqrt() - 0.06).abs() < 3e-3, "acc noise {}", var.sqrt());
        let other = DomainShift { seed: 1, ..shift.clone() }.apply(&seq);
        assert_ne!(other.imu, a.imu);
        // The propeller tone adds A^2 / 2 of variance and (over 100 s) no mean.
        let v = vibrating.apply(&seq);
        let mean_v = v.imu.iter().map(|s| s.acc_mps2[0]).sum::<f64>() / n;
        assert!((mean_v - 0.12).abs() < 5e-3, "mean with vibration {mean_v}");
        let rms = (v.imu.iter().map(|s| (s.acc_mps2[0] - 0.12).powi(2)).sum::<f64>() / n).sqrt();
        let want = (0.06f64.powi(2) + 2.0f64.powi(2) / 2.0).sqrt();
        assert!((rms - want).abs() < 0.01 * want, "acc rms with vibration {rms}, want {want}");
        let g_rms = (v.imu.iter().map(|s| (s.gyro_rps[2] - (1.03 * 0.1 + 0.005)).powi(2)).sum::<f64>() / n).sqrt();
        let g_want = (0.004f64.powi(2) + 0.08f64.powi(2) / 2.0).sqrt();
        assert!((g_rms - g_want).abs() < 0.01 * g_want, "gyro rms with vibration {g_rms}, want {g_want}");
    }

    #[test]
    fn time_stretch_slows_the_motion_and_keeps_gravity() {
        // Tilted body accelerating at a_w = (1, 0, 0.5) m/s^2 while turning at 0.1 rad/s about
        // body z (attitude from ground truth, as the canonical format has it).
        let n = 401;
        let dt = 0.005;
        let a_w = Vector3::new(1.0, 0.0, 0.5);
        let att = |t: f64| {
            UnitQuaternion::from_euler_angles(0.2, -0.1, 0.0) * UnitQuaternion::from_euler_angles(0.0, 0.0, 0.1 * t)
        };
        let mut seq = still_sequence(n, UnitQuaternion::identity());
        let gt: Vec<GtState> = (0..n)
            .map(|i| {
                let t = i as f64 * dt;
                GtState { t_ns: seq.imu[i].t_ns, p_w_m: a_w * (0.5 * t * t), q_wb: att(t), v_w_mps: a_w * t }
            })
            .collect();
        for (s, g) in seq.imu.iter_mut().zip(&gt) {
            let f = g.q_wb.inverse() * (a_w + Vector3::new(0.0, 0.0, 9.81));
            *s = ImuSample::new(s.t_ns, [f.x, f.y, f.z], [0.0, 0.0, 0.1]);
        }
        seq.gt = Some(gt);
        let k = 2.0;
        let out = time_stretch(&seq, k).expect("stretch");
        let og = out.gt.as_ref().expect("gt");
        assert_eq!(out.imu.len(), 801);
        assert_eq!(out.imu[1].t_ns - out.imu[0].t_ns, 5_000_000, "same rate");
        for (s, g) in out.imu.iter().zip(og).step_by(37) {
            let t = (s.t_ns - out.imu[0].t_ns) as f64 * 1e-9;
            // Slower motion: acceleration / k^2, angular rate / k, velocity / k; gravity unchanged.
            let f_want = g.q_wb.inverse() * (a_w / (k * k) + Vector3::new(0.0, 0.0, 9.81));
            assert!((s.acc() - f_want).norm() < 1e-3, "t {t}: {:?} vs {f_want:?}", s.acc());
            assert!((s.gyro() - Vector3::new(0.0, 0.0, 0.05)).norm() < 1e-12);
            assert!((g.v_w_mps - a_w * (t / k) / k).norm() < 1e-9, "t {t}");
            assert!((g.p_w_m - a_w * (0.5 * (t / k) * (t / k))).norm() < 1e-4, "t {t}");
            assert!(g.q_wb.angle_to(&att(t / k)) < 1e-9);
        }
        assert_eq!(out.name, "still+slow2");
        assert!(time_stretch(&seq, 0.0).is_err());
        assert!(time_stretch(&Sequence { gt: None, ..seq.clone() }, 2.0).is_err());
    }

    #[test]
    fn slicing_keeps_imu_and_gt_aligned() {
        let seq = still_sequence(100, UnitQuaternion::identity());
        let s = slice_sequence(&seq, 10, 40);
        assert_eq!((s.imu.len(), s.gt.as_ref().map(Vec::len)), (30, Some(30)));
        assert_eq!(s.imu[0].t_ns, s.gt.as_ref().expect("gt")[0].t_ns);
        assert_eq!(slice_sequence(&seq, 90, 500).imu.len(), 10);
    }
}
