//! Zero-velocity updates: the filter's update on synthetic still data, and the pipeline's use of
//! it on the foot-mounted evaluation walk (dead reckoning, no network, so no ONNX Runtime).

mod common;

use mosaic_runtime::ekf::{Ekf, EkfConfig, EkfError, UpdateOutcome, ZuptConfig};
use mosaic_runtime::metrics::{self, TrajPoint};
use mosaic_runtime::pipeline::{Pipeline, PipelineConfig, PipelineCounters};
use mosaic_runtime::sequence::Sequence;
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

/// The block-wise update against a textbook dense Kalman update of the whole state (current
/// state and clones): gain, Joseph-form covariance and the injected correction.
#[test]
fn zero_velocity_update_equals_the_dense_kalman_update_over_current_state_and_clones() {
    let mut ekf = Ekf::<4>::new(EkfConfig::default()).expect("filter");
    let q = UnitQuaternion::from_euler_angles(0.05, -0.02, 0.4);
    ekf.init_from_state(0, q, Vector3::new(0.8, -0.3, 0.05), Vector3::zeros(), Vector3::zeros(), Vector3::zeros())
        .expect("init");
    // Moving and turning, three clones along the way: cross-covariances everywhere.
    for k in 0..600i64 {
        let t = k as f64 * 5e-3;
        let acc = Vector3::new(0.3 * (1.3 * t).sin(), -0.2 * (0.7 * t).cos(), G + 0.1 * (3.0 * t).sin());
        let gyro = Vector3::new(0.02 * (0.9 * t).sin(), -0.03, 0.2 * (0.5 * t).cos());
        ekf.propagate(k * DT_NS, acc, gyro).expect("propagate");
        if k % 150 == 149 {
            ekf.clone_pose(k as u64).expect("clone");
        }
    }
    let n = ekf.dim();
    assert_eq!(n, 15 + 6 * 4);
    let mut p = vec![0.0; n * n];
    ekf.write_dense_covariance(&mut p).expect("dense");
    let p = nalgebra::DMatrix::from_row_slice(n, n, &p);
    let sigma = 0.1;
    let mut h = nalgebra::DMatrix::<f64>::zeros(3, n);
    for a in 0..3 {
        h[(a, 3 + a)] = 1.0;
    }
    let s = &h * &p * h.transpose() + nalgebra::DMatrix::<f64>::identity(3, 3) * sigma * sigma;
    let k = &p * h.transpose() * s.clone().try_inverse().expect("S invertible");
    let v = ekf.velocity_w_mps();
    let r = nalgebra::DVector::from_column_slice(&[-v.x, -v.y, -v.z]);
    let dx = &k * &r;
    let ikh = nalgebra::DMatrix::<f64>::identity(n, n) - &k * &h;
    let p_expect =
        &ikh * &p * ikh.transpose() + &k * (nalgebra::DMatrix::<f64>::identity(3, 3) * sigma * sigma) * k.transpose();
    let nis_expect = (r.transpose() * s.try_inverse().expect("S^-1") * &r)[(0, 0)];

    let (p0, clones0) = (ekf.position_w_m(), {
        let mut c = [mosaic_runtime::ekf::ClonePose {
            tag: 0,
            t_ns: 0,
            r_wb: UnitQuaternion::identity(),
            p_w_m: Vector3::zeros(),
            p_first_w_m: Vector3::zeros(),
        }; 4];
        ekf.clones_oldest_first(&mut c);
        c
    });
    let UpdateOutcome::Accepted { nis, .. } = ekf.update_zero_velocity(sigma, f64::INFINITY).expect("update") else {
        panic!("not accepted");
    };
    assert!((nis - nis_expect).abs() < 1e-9 * nis_expect.max(1.0), "NIS {nis} vs {nis_expect}");
    let mut p_after = vec![0.0; n * n];
    ekf.write_dense_covariance(&mut p_after).expect("dense");
    let scale = p.amax();
    for (i, (a, b)) in p_after.iter().zip(p_expect.transpose().iter()).enumerate() {
        // p_expect is column-major; its transpose iterates in row-major order like p_after.
        assert!((a - b).abs() < 1e-9 * scale, "covariance entry ({}, {}): {a} vs {b}", i / n, i % n);
    }
    let dv = ekf.velocity_w_mps() - v;
    let dp = ekf.position_w_m() - p0;
    for a in 0..3 {
        assert!((dv[a] - dx[3 + a]).abs() < 1e-9, "velocity correction {a}");
        assert!((dp[a] - dx[6 + a]).abs() < 1e-9, "position correction {a}");
    }
    let mut clones1 = clones0;
    ekf.clones_oldest_first(&mut clones1);
    for (c, (before, after)) in clones0.iter().zip(clones1.iter()).enumerate() {
        let d = after.p_w_m - before.p_w_m;
        for a in 0..3 {
            let e = dx[15 + 6 * c + 3 + a];
            assert!((d[a] - e).abs() < 1e-9, "clone {c} position correction {a}: {} vs {e}", d[a]);
        }
    }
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
    if let Some(state) = seq.initial_state() {
        p.init_at(&state).expect("init");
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
/// on) is used for at most `max_run_samples` (1 s); only the segments within that second are
/// left to it (2 of 46 here), the others get the (true) external velocities.
#[test]
fn a_glide_at_constant_speed_gets_no_updates_or_one_second_of_them_after_a_step() {
    let v = Vector3::new(0.5, 0.0, 0.0);
    let sample = |k: i64, jolt: bool| {
        let az = if jolt { G + 3.0 } else { G };
        mosaic_runtime::imu::ImuSample::new(k * DT_NS, [0.0, 0.0, az], [0.0, 0.0, 0.0])
    };
    for step_on in [false, true] {
        // External velocities: the glide's own, as a network that reads it right would give.
        let cfg = PipelineConfig { carrier: 1, external_velocity: true, ..PipelineConfig::default() };
        let mut p: Pipeline = Pipeline::new(None, cfg).expect("pipeline");
        p.init_from_state(-DT_NS, UnitQuaternion::identity(), v, Vector3::zeros()).expect("init");
        let vel: Vec<f32> = (0..p.window_len()).flat_map(|_| [v.x as f32, v.y as f32, v.z as f32]).collect();
        let var = vec![0.01f32; p.window_len() * 3];
        for k in 0..6000 {
            // The step: a 0.1 s jolt 2 s in (the jolt's vertical velocity error is left to the
            // filter; only the counts matter here).
            let jolt = step_on && (400..420).contains(&k);
            p.push(&sample(k, jolt));
            if p.pending_window().is_some() {
                p.apply_window(&vel, &var).expect("apply");
            }
        }
        let c = p.counters();
        let n = c.zero_velocity_accepted + c.zero_velocity_rejected;
        if step_on {
            // 0.1 s to the first update, then one every 10 samples up to 1 s: 19.
            assert_eq!(n, 19, "{c:?}");
            // That second spans at most three segments; the glide's other segments are updated.
            assert!((1..=3).contains(&c.segments_skipped_still), "{c:?}");
            assert!(c.updates_accepted + 3 >= 2 * c.windows, "{c:?}");
        } else {
            assert_eq!((n, c.segments_skipped_still), (0, 0), "{c:?}");
            assert!((p.ekf().velocity_w_mps() - v).norm() < 1e-6, "the glide is left alone");
        }
    }
}

/// A network segment update is left out exactly when a zero-velocity update was applied within
/// its segment (after its first clone, up to its second), and only while
/// `skip_segments_with_stance` is set: a stride-like stream, 1.5 s of motion then 0.5 s still,
/// with external velocities applied to every window.
#[test]
fn a_segment_with_a_zero_velocity_update_gets_no_network_update() {
    let sample = |k: i64| {
        // Motion: a vertical oscillation of 2 m/s^2 at 10 Hz fails the stillness test on most samples.
        let moving = k % 400 < 300;
        let az = if moving { G + 2.0 * (2.0 * std::f64::consts::PI * k as f64 / 20.0).sin() } else { G };
        mosaic_runtime::imu::ImuSample::new(k * DT_NS, [0.0, 0.0, az], [0.0, 0.0, 0.0])
    };
    let mut zupts = Vec::new();
    for skip in [true, false] {
        let mut cfg =
            PipelineConfig { carrier: 1, updates: true, external_velocity: true, ..PipelineConfig::default() };
        cfg.zero_velocity.skip_segments_with_stance = skip;
        let mut p: Pipeline = Pipeline::new(None, cfg).expect("pipeline");
        p.init_from_state(-DT_NS, UnitQuaternion::identity(), Vector3::zeros(), Vector3::zeros()).expect("init");
        let vel = vec![0f32; p.window_len() * 3];
        let var = vec![0.01f32; p.window_len() * 3];
        let (mut zupt_at, mut segments) = (Vec::new(), Vec::new());
        for k in 0..8000 {
            let before = p.counters().zero_velocity_accepted;
            p.push(&sample(k));
            if p.counters().zero_velocity_accepted > before {
                // The ring index of this sample (every sample is used after init_from_state).
                zupt_at.push(k as u64);
            }
            if let Some(w) = p.pending_window() {
                let (q, seg) = (w.len as u64 / 4, w.len as u64 / 4);
                segments.push((w.start_index + q, w.start_index + q + seg));
                segments.push((w.start_index + q + seg, w.start_index + q + 2 * seg));
                p.apply_window(&vel, &var).expect("apply");
            }
        }
        let c = p.counters();
        let with_stance = segments.iter().filter(|(a, b)| zupt_at.iter().any(|&z| *a < z && z <= *b)).count() as u64;
        eprintln!("skip {skip}: {} segments, {with_stance} with a stance update; {c:?}", segments.len());
        assert!(c.zero_velocity_accepted > 100, "still periods after motion: {c:?}");
        assert!(with_stance > 10 && with_stance * 4 < segments.len() as u64 * 3, "a mix of segments: {with_stance}");
        let applied = c.updates_accepted + c.updates_rejected_gate + c.updates_rejected_invalid;
        assert_eq!(applied + c.segments_skipped_still + c.segments_missing_clone, segments.len() as u64, "{c:?}");
        assert_eq!(c.segments_skipped_still, if skip { with_stance } else { 0 }, "{c:?}");
        zupts.push(c.zero_velocity_accepted);
    }
    assert_eq!(zupts[0], zupts[1], "the stillness detector reads the IMU alone");
}
