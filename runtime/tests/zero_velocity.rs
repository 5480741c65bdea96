//! Zero-velocity updates: the filter's update on synthetic still data, and the pipeline's use of
//! it on the foot-mounted evaluation walk (dead reckoning, no network, so no ONNX Runtime).

mod common;

use mosaic_runtime::ekf::{Ekf, EkfConfig, EkfError, UpdateOutcome, ZuptConfig};
use mosaic_runtime::metrics::{self, TrajPoint};
use mosaic_runtime::pipeline::{Pipeline, PipelineConfig, PipelineCounters};
use mosaic_runtime::sequence::{InitMode, Sequence};
use nalgebra::{UnitQuaternion, Vector3};

const DT_NS: i64 = 5_000_000;
const G: f64 = 9.81;

/// A filter at a tilted attitude, started with the velocity `v0` (truth: at rest), propagated
/// still for one second with a clone taken half-way.
fn still_filter(cfg: EkfConfig, v0: Vector3<f64>) -> Ekf<4> {
    let mut ekf = Ekf::<4>::new(cfg).expect("filter");
    let q = UnitQuaternion::from_euler_angles(0.1, -0.05, 0.7);
    ekf.init_from_state(0, q, v0, Vector3::zeros(), Vector3::zeros(), Vector3::zeros()).expect("init");
    let f_b = q.inverse() * Vector3::new(0.0, 0.0, G);
    for k in 0..200 {
        ekf.propagate(k * DT_NS, f_b, Vector3::zeros()).expect("propagate");
        if k == 100 {
            ekf.clone_pose(1).expect("clone");
        }
    }
    ekf
}

#[test]
fn zero_velocity_update_brings_a_wrong_velocity_to_rest_and_keeps_the_covariance_definite() {
    let v0 = Vector3::new(0.4, -0.3, 0.1);
    let mut ekf = still_filter(EkfConfig::default(), v0);
    let var_before = ekf.covariance_diag();
    let clone_before = ekf.clone_of(1).expect("clone").p_w_m;
    // The filter drifted with the wrong velocity for a second.
    assert!((ekf.velocity_w_mps() - v0).norm() < 1e-6);
    let out = ekf.update_zero_velocity(0.05, f64::INFINITY).expect("update");
    let UpdateOutcome::Accepted { nis, inflation } = out else {
        panic!("expected an accepted update, got {out:?}");
    };
    // r = -v, S ~ P_vv + sigma^2 with P_vv ~ 1 (initial sigma 1 m/s): NIS ~ |v0|^2.
    assert!(nis > 0.1 && nis < 0.3, "NIS {nis}");
    assert_eq!(inflation, 1.0);
    let v = ekf.velocity_w_mps();
    assert!(v.norm() < 0.01, "velocity after the update {v:?}");
    let var = ekf.covariance_diag();
    for k in 3..6 {
        assert!(var[k] < 0.01 * var_before[k], "velocity variance {k}: {} -> {}", var_before[k], var[k]);
        assert!(var[k] > 0.0025 * 0.5, "not below the measurement's sigma^2: {}", var[k]);
    }
    // The drift since the clone is attributed to the velocity: the current position moves back
    // towards the clone-time estimate, and the clone, correlated with it, moves too.
    let clone_after = ekf.clone_of(1).expect("clone").p_w_m;
    assert!((clone_after - clone_before).norm() > 1e-3, "clone untouched: {clone_before:?}");
    ekf.check_health().expect("covariance positive definite after the update");
    let c = ekf.counters();
    assert_eq!((c.zero_velocity_accepted, c.zero_velocity_rejected, c.accepted), (1, 0, 0));
}

#[test]
fn zero_velocity_gate_rejects_stillness_against_a_confident_velocity() {
    // A filter sure of 1 m/s (sigma 0.01, a quiet accelerometer, a well-known tilt): a still reading is constant
    // motion, not rest.
    let cfg = EkfConfig {
        init_sigma_vel_mps: 0.01,
        acc_noise_mps2: 1e-3,
        init_sigma_roll_pitch_rad: 0.1_f64.to_radians(),
        ..EkfConfig::default()
    };
    let v0 = Vector3::new(1.0, 0.0, 0.0);
    let mut ekf = still_filter(cfg, v0);
    let (p_before, v_before) = (ekf.position_w_m(), ekf.velocity_w_mps());
    assert!((v_before - v0).norm() < 1e-9);
    match ekf.update_zero_velocity(0.05, 16.27).expect("update") {
        UpdateOutcome::RejectedByGate { nis } => assert!(nis > 100.0, "NIS {nis}"),
        other => panic!("expected a gate rejection, got {other:?}"),
    }
    assert_eq!(ekf.velocity_w_mps(), v_before, "a rejected update leaves the state alone");
    assert_eq!(ekf.position_w_m(), p_before);
    assert_eq!(ekf.counters().zero_velocity_rejected, 1);
    // Without the gate the same reading is applied.
    assert!(matches!(ekf.update_zero_velocity(0.05, f64::INFINITY), Ok(UpdateOutcome::Accepted { .. })));
    assert!(ekf.velocity_w_mps().norm() < 0.9);
}

#[test]
fn zero_velocity_update_refuses_bad_arguments_and_an_idle_filter() {
    let mut idle = Ekf::<4>::new(EkfConfig::default()).expect("filter");
    assert_eq!(idle.update_zero_velocity(0.05, 16.0), Err(EkfError::NotInitialised));
    let mut ekf = still_filter(EkfConfig::default(), Vector3::zeros());
    for (sigma, gate) in [(0.0, 16.0), (f64::NAN, 16.0), (f64::INFINITY, 16.0), (0.05, 0.0), (0.05, f64::NAN)] {
        assert!(
            matches!(ekf.update_zero_velocity(sigma, gate), Err(EkfError::InvalidConfig(_))),
            "sigma {sigma}, gate {gate}"
        );
    }
    assert_eq!(ekf.counters().zero_velocity_accepted + ekf.counters().zero_velocity_rejected, 0);
}

/// Dead reckoning (no network) of a sequence with the given zero-velocity settings and carrier.
fn dead_reckoning(seq: &Sequence, zupt: ZuptConfig, carrier: usize) -> (metrics::Metrics, PipelineCounters) {
    let gt = seq.gt.as_ref().expect("ground truth");
    let mut cfg = PipelineConfig { carrier, updates: false, zero_velocity: zupt, ..PipelineConfig::default() };
    cfg.ekf.gravity_mps2 = seq.gravity_mps2;
    let mut p: Pipeline = Pipeline::new(None, cfg).expect("pipeline");
    if seq.init == InitMode::Reference {
        let g = gt[0];
        p.init_from_state(g.t_ns, g.q_wb, g.v_w_mps, g.p_w_m).expect("init");
    }
    let (mut est, mut gts) = (Vec::new(), Vec::new());
    for (i, s) in seq.imu.iter().enumerate() {
        if let Some(pose) = p.push(s) {
            est.push(TrajPoint { t_ns: pose.t_ns, p_w_m: pose.p_w_m, q_wb: pose.q_wb });
            gts.push(gt[i]);
        }
    }
    (metrics::compute(&est, &gts, 200.0), p.counters())
}

/// A foot in stance is still: with zero-velocity updates, IMU-only dead reckoning of the
/// foot-mounted walk stays within a few metres instead of drifting by tens.
#[test]
fn zero_velocity_updates_bound_dead_reckoning_of_the_foot_mounted_walk() {
    let seq = Sequence::load(common::repo().join("data/eval/gaitmap_walk_right"), None).expect("sequence");
    assert_eq!(seq.carrier, Some(1), "a pedestrian sequence");
    let (with, cw) = dead_reckoning(&seq, ZuptConfig::default(), 1);
    let (without, co) = dead_reckoning(&seq, ZuptConfig::off(), 1);
    eprintln!("with: {with:?} {cw:?}\nwithout: {without:?} {co:?}");
    // About 30 steps, a few updates in each stance phase.
    assert!(cw.zero_velocity_accepted > 60, "stance updates: {cw:?}");
    assert_eq!(cw.zero_velocity_rejected, 0, "no gate by default");
    assert_eq!(co.zero_velocity_accepted + co.zero_velocity_rejected, 0);
    // Measured: 2.7 m with, 43.9 m without, over a 44 m walk.
    assert!(with.ate_m < 0.15 * with.path_length_m, "ATE {} m over {} m", with.ate_m, with.path_length_m);
    assert!(with.ate_m * 5.0 < without.ate_m, "with {} m, without {} m", with.ate_m, without.ate_m);
}

/// Zero-velocity updates follow the expected carrier: the same walk declared a vehicle (a car
/// reads still at constant speed) gets none, and the run is the same as with them off.
#[test]
fn zero_velocity_updates_are_off_for_carriers_that_hold_a_speed_still() {
    let seq = Sequence::load(common::repo().join("data/eval/gaitmap_walk_right"), None).expect("sequence");
    for carrier in [0, 3] {
        let (m, c) = dead_reckoning(&seq, ZuptConfig::default(), carrier);
        let (m_off, _) = dead_reckoning(&seq, ZuptConfig::off(), carrier);
        assert_eq!(c.zero_velocity_accepted + c.zero_velocity_rejected, 0, "carrier {carrier}: {c:?}");
        assert_eq!(m.ate_m, m_off.ate_m, "carrier {carrier}");
    }
    let bad = PipelineConfig {
        zero_velocity: ZuptConfig { every_samples: 0, ..ZuptConfig::default() },
        ..PipelineConfig::default()
    };
    assert!(Pipeline::<4>::new(None, bad).is_err(), "an invalid zero-velocity setting is refused");
}

/// A walker standing on an escalator or a train reads still at a constant speed. A still period
/// from the start of the stream is never taken for rest, and one that follows motion (stepping
/// on) is used for at most `max_run_samples` (1 s).
#[test]
fn a_glide_at_constant_speed_gets_no_updates_or_one_second_of_them_after_a_step() {
    let v = Vector3::new(0.5, 0.0, 0.0);
    let sample = |k: i64, jolt: bool| {
        let az = if jolt { G + 3.0 } else { G };
        mosaic_runtime::imu::ImuSample::new(k * DT_NS, [0.0, 0.0, az], [0.0, 0.0, 0.0])
    };
    for step_on in [false, true] {
        let cfg = PipelineConfig { carrier: 1, updates: false, ..PipelineConfig::default() };
        let mut p: Pipeline = Pipeline::new(None, cfg).expect("pipeline");
        p.init_from_state(-DT_NS, UnitQuaternion::identity(), v, Vector3::zeros()).expect("init");
        for k in 0..6000 {
            // The step: a 0.1 s jolt 2 s in (the jolt's vertical velocity error is left to the
            // filter; only the counts matter here).
            let jolt = step_on && (400..420).contains(&k);
            p.push(&sample(k, jolt));
        }
        let c = p.counters();
        let n = c.zero_velocity_accepted + c.zero_velocity_rejected;
        if step_on {
            // 0.1 s to the first update, then one every 10 samples up to 1 s: 19.
            assert_eq!(n, 19, "{c:?}");
        } else {
            assert_eq!(n, 0, "{c:?}");
            assert!((p.ekf().velocity_w_mps() - v).norm() < 1e-6, "the glide is left alone");
        }
    }
}
