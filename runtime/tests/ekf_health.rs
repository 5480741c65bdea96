//! Health, error handling, gating, static initialisation and the frame helpers of the filter.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod ekf_common;

use ekf_common::{gauss3, run, RunSpec, DT_NS};
use mosaic_runtime::ekf::measurement::{aggregate_uniform, inflate_to_gate, l0_to_li, var_l0_to_li};
use mosaic_runtime::ekf::{
    Ekf, EkfConfig, EkfError, HealthKind, Recovery, RecoveryPolicy, StaticInit, StaticInitProblem, UpdateOutcome,
};
use mosaic_runtime::geometry::{rz, yaw_of_quat};
use nalgebra::{DMatrix, Matrix3, UnitQuaternion, Vector3};
use rand::rngs::StdRng;
use rand::SeedableRng;

const G: f64 = 9.81;

fn still() -> (Vector3<f64>, Vector3<f64>) {
    (Vector3::new(0.0, 0.0, G), Vector3::zeros())
}

fn started(cfg: EkfConfig) -> Ekf<4> {
    let mut ekf = Ekf::<4>::new(cfg).unwrap();
    ekf.init_from_state(
        0,
        UnitQuaternion::identity(),
        Vector3::zeros(),
        Vector3::zeros(),
        Vector3::zeros(),
        Vector3::zeros(),
    )
    .unwrap();
    ekf
}

fn run_still<const N: usize>(ekf: &mut Ekf<N>, k0: i64, n: i64) {
    let (a, w) = still();
    for k in k0..k0 + n {
        ekf.propagate(k * DT_NS, a, w).unwrap();
    }
}

#[test]
fn ekf_config_validation_rejects_bad_values() {
    assert!(EkfConfig::default().validate().is_ok());
    let bad = [
        EkfConfig { imu_rate_hz: 0.0, ..EkfConfig::default() },
        EkfConfig { acc_noise_mps2: f64::NAN, ..EkfConfig::default() },
        EkfConfig { init_sigma_pos_m: 0.0, ..EkfConfig::default() },
        EkfConfig { lambda: [[1.0, -1.0, 1.0]; 4], ..EkfConfig::default() },
        EkfConfig { n0_floor_mps2: [1e-4, f64::INFINITY, 1e-4], ..EkfConfig::default() },
        EkfConfig { chi2_gate: 0.0, ..EkfConfig::default() },
        EkfConfig { gate_max_inflation: 0.5, ..EkfConfig::default() },
        EkfConfig { gate_max_inflation: f64::INFINITY, ..EkfConfig::default() },
        EkfConfig { static_init_sigma_gyro_bias_rps: 0.0, ..EkfConfig::default() },
    ];
    for cfg in bad {
        assert!(matches!(Ekf::<4>::new(cfg), Err(EkfError::InvalidConfig(_))), "{cfg:?}");
    }
    let dens = EkfConfig::default().with_noise_densities(2.0e-3, 1.7e-4, 200.0);
    assert!((dens.acc_noise_mps2 - 2.0e-3 * 200f64.sqrt()).abs() < 1e-15);
}

#[test]
fn ekf_calls_before_init_are_errors() {
    let mut ekf = Ekf::<4>::new(EkfConfig::default()).unwrap();
    let (a, w) = still();
    assert_eq!(ekf.propagate(0, a, w), Err(EkfError::NotInitialised));
    assert_eq!(ekf.clone_pose(1), Err(EkfError::NotInitialised));
    assert_eq!(ekf.update_segment(1, 2, Vector3::zeros(), Vector3::zeros(), 0), Err(EkfError::NotInitialised));
    let bad_q = UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(f64::NAN, 0.0, 0.0, 0.0));
    assert_eq!(
        ekf.init_from_state(0, bad_q, Vector3::zeros(), Vector3::zeros(), Vector3::zeros(), Vector3::zeros()),
        Err(EkfError::NonFiniteInit)
    );
    assert!(!ekf.is_running());
}

#[test]
fn ekf_bad_imu_samples_are_rejected_counted_and_leave_the_state() {
    let mut ekf = started(EkfConfig::default());
    run_still(&mut ekf, 0, 20);
    let before = *ekf.state();
    let t = ekf.time_ns();
    let cov = *ekf.covariance_current();
    let (a, w) = still();
    assert_eq!(
        ekf.propagate(t + DT_NS, Vector3::new(f64::NAN, 0.0, G), w),
        Err(EkfError::NonFiniteImu { t_ns: t + DT_NS })
    );
    assert_eq!(
        ekf.propagate(t + DT_NS, a, Vector3::new(0.0, f64::INFINITY, 0.0)),
        Err(EkfError::NonFiniteImu { t_ns: t + DT_NS })
    );
    assert_eq!(
        ekf.propagate(t + DT_NS, Vector3::new(5000.0, 0.0, G), w),
        Err(EkfError::ImuOutOfRange { t_ns: t + DT_NS })
    );
    assert_eq!(ekf.propagate(t - DT_NS, a, w), Err(EkfError::TimeNotMonotonic { t_ns: t - DT_NS, filter_t_ns: t }));
    let gap = (0.2e9) as i64;
    assert!(matches!(ekf.propagate(t + gap, a, w), Err(EkfError::TimeGap { gap_ns, .. }) if gap_ns == gap));
    assert_eq!(*ekf.state(), before);
    assert_eq!(*ekf.covariance_current(), cov);
    assert_eq!(ekf.time_ns(), t);
    assert_eq!(ekf.counters().imu_rejected, 5);
    // The filter carries on with good samples (a dropped sample just lengthens the step).
    ekf.propagate(t + 2 * DT_NS, a, w).unwrap();
    assert_eq!(ekf.time_ns(), t + 2 * DT_NS);
    assert!(ekf.check_health().is_ok());
}

#[test]
fn ekf_overflow_to_non_finite_is_detected_and_halts() {
    // No input limits: an absurd but finite sample overflows the velocity.
    let cfg = EkfConfig { max_abs_acc_mps2: f64::INFINITY, max_speed_mps: f64::INFINITY, ..EkfConfig::default() };
    let mut ekf = started(cfg);
    run_still(&mut ekf, 0, 5);
    let w = Vector3::zeros();
    let mut faults = Vec::new();
    let mut k = 5i64;
    while !ekf.is_halted() && k < 5000 {
        match ekf.propagate(k * DT_NS, Vector3::new(1e308, 1e308, 1e308), w) {
            Ok(()) => {}
            Err(EkfError::Fault(ev)) => faults.push(ev),
            Err(e) => panic!("unexpected {e:?}"),
        }
        k += 1;
    }
    // First the covariance overflows while the nominal state is finite (covariance reset), then
    // the nominal state itself (halt). Nothing non-finite is ever carried on silently.
    assert!(faults.len() >= 2, "{faults:?}");
    assert_eq!((faults[0].kind, faults[0].recovery), (HealthKind::NonFiniteCovariance, Recovery::CovarianceReset));
    let last = *faults.last().unwrap();
    assert_eq!((last.kind, last.recovery), (HealthKind::NonFiniteState, Recovery::Halted));
    assert!(ekf.is_halted());
    assert_eq!(ekf.propagate(k * DT_NS, Vector3::new(0.0, 0.0, G), w), Err(EkfError::Halted));
    assert_eq!(ekf.clone_pose(1), Err(EkfError::Halted));
    assert_eq!(ekf.check_health(), Err(EkfError::Halted));
    let ev = ekf.last_event().unwrap();
    assert_eq!((ev.t_ns, ev.kind, ev.index, ev.recovery), (last.t_ns, last.kind, last.index, last.recovery));
    assert!(!ev.value.is_finite() && (3..6).contains(&ev.index), "velocity overflowed first: {ev:?}");
    assert_eq!(ekf.counters().faults, faults.len() as u64);
    assert_eq!(ekf.events().count(), faults.len().min(mosaic_runtime::ekf::EVENT_HISTORY));
    // Re-initialisation brings it back.
    ekf.init_from_state(
        k * DT_NS,
        UnitQuaternion::identity(),
        Vector3::zeros(),
        Vector3::zeros(),
        Vector3::zeros(),
        Vector3::zeros(),
    )
    .unwrap();
    run_still(&mut ekf, k + 1, 10);
    assert!(ekf.is_running());
    assert_eq!(ekf.counters().faults, faults.len() as u64, "fault count survives re-initialisation");
}

#[test]
fn ekf_covariance_divergence_resets_and_keeps_running() {
    // Dead reckoning grows the velocity variance; a tight limit makes that a divergence event.
    let cfg = EkfConfig { max_variance: 1.5, ..EkfConfig::default() };
    let mut ekf = started(cfg);
    ekf.propagate(0, still().0, still().1).unwrap();
    ekf.clone_pose(0).unwrap();
    let (a, w) = still();
    let mut fault = None;
    for k in 1..20_000i64 {
        match ekf.propagate(k * DT_NS, a, w) {
            Ok(()) => {}
            Err(EkfError::Fault(ev)) => {
                fault = Some((k, ev));
                break;
            }
            Err(e) => panic!("unexpected {e:?}"),
        }
    }
    let (k, ev) = fault.expect("the variance limit must trip");
    assert_eq!(ev.kind, HealthKind::Diverged);
    assert!(ev.value > 1.5);
    assert_eq!(ev.recovery, Recovery::CovarianceReset);
    assert!(ekf.is_running());
    assert_eq!(ekf.clone_count(), 0, "clones are dropped by the reset");
    let d = ekf.covariance_diag();
    assert!((d[3] - 1.0).abs() < 1e-12, "velocity variance back to the initial 1 m/s sigma: {}", d[3]);
    assert!(ekf.propagate((k + 1) * DT_NS, a, w).is_ok());
    assert_eq!(ekf.events().count(), 1);
}

#[test]
fn ekf_speed_divergence_halts_and_halt_policy_always_halts() {
    let cfg = EkfConfig { max_speed_mps: 50.0, ..EkfConfig::default() };
    let mut ekf = started(cfg);
    let w = Vector3::zeros();
    let mut got = None;
    for k in 0..400i64 {
        if let Err(e) = ekf.propagate(k * DT_NS, Vector3::new(200.0, 0.0, G), w) {
            got = Some(e);
            break;
        }
    }
    let Some(EkfError::Fault(ev)) = got else { panic!("expected a divergence fault, got {got:?}") };
    assert_eq!((ev.kind, ev.recovery), (HealthKind::Diverged, Recovery::Halted));

    let cfg = EkfConfig { max_variance: 1.5, recovery: RecoveryPolicy::Halt, ..EkfConfig::default() };
    let mut ekf = started(cfg);
    let (a, w) = still();
    let err = (0..20_000i64).find_map(|k| ekf.propagate(k * DT_NS, a, w).err());
    assert!(matches!(err, Some(EkfError::Fault(ev)) if ev.recovery == Recovery::Halted));
    assert!(ekf.is_halted());
}

#[test]
fn ekf_clone_and_update_misuse_are_errors() {
    let mut ekf = started(EkfConfig::default());
    run_still(&mut ekf, 0, 10);
    ekf.clone_pose(1).unwrap();
    assert_eq!(ekf.clone_pose(1), Err(EkfError::DuplicateClone { tag: 1 }));
    assert!(matches!(ekf.clone_pose(2), Err(EkfError::CloneTimeTaken { tag: 2, existing: 1, .. })));
    run_still(&mut ekf, 10, 10);
    ekf.clone_pose(2).unwrap();
    let (z, v) = (Vector3::zeros(), Vector3::repeat(1e-3));
    assert_eq!(ekf.update_segment(1, 9, z, v, 0), Err(EkfError::UnknownClone { tag: 9 }));
    assert_eq!(ekf.update_segment(2, 1, z, v, 0), Err(EkfError::BadSegment { tag_i: 2, tag_j: 1, dt_ns: -10 * DT_NS }));
    assert_eq!(ekf.update_segment(1, 1, z, v, 0), Err(EkfError::BadSegment { tag_i: 1, tag_j: 1, dt_ns: 0 }));
    assert_eq!(ekf.update_segment(1, 2, z, v, 4), Err(EkfError::BadCarrier(4)));
    ekf.drop_clone(1).unwrap();
    assert!(!ekf.has_clone(1));
    assert_eq!(ekf.drop_clone(1), Err(EkfError::UnknownClone { tag: 1 }));
    let mut buf = [0.0; 10];
    assert!(matches!(ekf.write_dense_covariance(&mut buf), Err(EkfError::BufferTooSmall { need: 441, have: 10 })));
}

#[test]
fn ekf_invalid_measurements_are_counted_not_applied() {
    let mut ekf = started(EkfConfig::default());
    run_still(&mut ekf, 0, 10);
    ekf.clone_pose(1).unwrap();
    run_still(&mut ekf, 10, 200);
    ekf.clone_pose(2).unwrap();
    let before = *ekf.state();
    let v = Vector3::repeat(1e-3);
    let cases = [
        (Vector3::new(f64::NAN, 0.0, 0.0), v),
        (Vector3::zeros(), Vector3::new(1e-3, -1e-3, 1e-3)),
        (Vector3::zeros(), Vector3::new(1e-3, f64::INFINITY, 1e-3)),
    ];
    for (z, var) in cases {
        assert_eq!(ekf.update_segment(1, 2, z, var, 1).unwrap(), UpdateOutcome::RejectedInvalid);
    }
    assert_eq!(*ekf.state(), before);
    assert_eq!(ekf.counters().rejected_invalid, 3);
    assert_eq!(ekf.counters().accepted, 0);
    // A good one is applied.
    assert!(matches!(ekf.update_segment(1, 2, Vector3::zeros(), v, 1).unwrap(), UpdateOutcome::Accepted { .. }));
    assert_eq!(ekf.counters().accepted, 1);
}

#[test]
fn ekf_chi2_gate_applies_after_warmup_only() {
    let cfg = EkfConfig { gate_warmup_s: 2.0, ..EkfConfig::default() };
    let mut ekf = started(cfg);
    let var = Vector3::repeat(1e-4);
    let mut k = 0i64;
    let mut tag = 0u64;
    run_still(&mut ekf, k, 1);
    ekf.clone_pose(tag).unwrap();
    k += 1;
    // Still body: consistent measurements are zero velocity. Warm up with them.
    let mut outcomes = Vec::new();
    for _ in 0..4 {
        run_still(&mut ekf, k, 100);
        k += 100;
        tag += 1;
        ekf.clone_pose(tag).unwrap();
        outcomes.push(ekf.update_segment(tag - 1, tag, Vector3::zeros(), var, 0).unwrap());
    }
    assert!(outcomes.iter().all(|o| matches!(o, UpdateOutcome::Accepted { .. })), "{outcomes:?}");
    // t = 2.0 s now: an outlier of 1 m/s is gated, the state stays.
    run_still(&mut ekf, k, 100);
    k += 100;
    tag += 1;
    ekf.clone_pose(tag).unwrap();
    let before = *ekf.state();
    let out = ekf.update_segment(tag - 1, tag, Vector3::new(1.0, 0.0, 0.0), var, 0).unwrap();
    let UpdateOutcome::RejectedByGate { nis } = out else { panic!("outlier not gated: {out:?}") };
    assert!(nis > ekf.config().chi2_gate);
    assert_eq!(ekf.last_nis(), nis);
    assert_eq!(*ekf.state(), before);
    assert_eq!(ekf.counters().rejected_gate, 1);
    // The same outlier before the warm-up would have been accepted.
    let mut early = started(EkfConfig { gate_warmup_s: 2.0, ..EkfConfig::default() });
    run_still(&mut early, 0, 1);
    early.clone_pose(0).unwrap();
    run_still(&mut early, 1, 100);
    early.clone_pose(1).unwrap();
    assert!(matches!(
        early.update_segment(0, 1, Vector3::new(1.0, 0.0, 0.0), var, 0).unwrap(),
        UpdateOutcome::Accepted { .. }
    ));
    let _ = k;
}

fn nis_of(s: &Matrix3<f64>, r: &Vector3<f64>) -> f64 {
    r.dot(&s.cholesky().unwrap().solve(r))
}

#[test]
fn inflate_to_gate_finds_the_smallest_factor_that_passes() {
    let hph = Matrix3::new(0.02, 0.005, 0.0, 0.005, 0.03, 0.001, 0.0, 0.001, 0.01);
    let n = Vector3::new(0.01, 0.02, 0.005);
    let gate = 11.345;
    // Inside the gate: factor 1, S unchanged.
    let small = Vector3::new(0.05, -0.02, 0.01);
    let (f, s) = inflate_to_gate(&hph, &n, &small, gate, 100.0).unwrap();
    assert_eq!(f, 1.0);
    assert!((s - (hph + Matrix3::from_diagonal(&n))).abs().max() < 1e-15);
    // Above it: NIS(f) sits on the gate and a slightly smaller factor does not pass.
    let r = Vector3::new(1.0, -0.5, 0.4);
    assert!(nis_of(&(hph + Matrix3::from_diagonal(&n)), &r) > gate);
    let (f, s) = inflate_to_gate(&hph, &n, &r, gate, 1e4).unwrap();
    assert!(f > 1.0 && f < 1e4, "{f}");
    assert!((s - (hph + Matrix3::from_diagonal(&(n * f)))).abs().max() < 1e-12);
    let nis = nis_of(&s, &r);
    assert!(nis <= gate && nis > gate * (1.0 - 1e-4), "NIS {nis} at factor {f}");
    assert!(nis_of(&(hph + Matrix3::from_diagonal(&(n * f * 0.999))), &r) > gate);
    // A cap below the needed factor rejects; so do a cap below 1 and a non-finite one.
    assert!(inflate_to_gate(&hph, &n, &r, gate, f * 0.9).is_none());
    assert!(inflate_to_gate(&hph, &n, &r, gate, 0.5).is_none());
    assert!(inflate_to_gate(&hph, &n, &r, gate, f64::NAN).is_none());
    // The filter's own share alone exceeds the gate: no noise factor can help within the cap.
    let huge = Vector3::new(50.0, 0.0, 0.0);
    assert!(inflate_to_gate(&hph, &n, &huge, gate, 1e4).is_none());
}

/// A filter still for 2 s with 4 consistent zero-velocity updates (gate warm-up 2 s, so the next
/// update is gated), its last clone `tag` and sample index `k`.
fn warmed_up(cfg: EkfConfig) -> (Ekf<4>, u64, i64) {
    let mut ekf = started(EkfConfig { gate_warmup_s: 2.0, ..cfg });
    let var = Vector3::repeat(1e-4);
    let (mut k, mut tag) = (0i64, 0u64);
    run_still(&mut ekf, k, 1);
    ekf.clone_pose(tag).unwrap();
    k += 1;
    for _ in 0..5 {
        run_still(&mut ekf, k, 100);
        k += 100;
        tag += 1;
        ekf.clone_pose(tag).unwrap();
        if tag < 5 {
            assert!(matches!(
                ekf.update_segment(tag - 1, tag, Vector3::zeros(), var, 0).unwrap(),
                UpdateOutcome::Accepted { .. }
            ));
        }
    }
    (ekf, tag, k)
}

#[test]
fn ekf_gate_inflation_down_weights_outliers_and_rejects_beyond_its_cap() {
    let var = Vector3::repeat(1e-4);
    let z = Vector3::new(0.1, 0.0, 0.0);
    // Plain gate: rejected, state kept.
    let (mut plain, tag, _) = warmed_up(EkfConfig::default());
    let before = *plain.state();
    assert!(matches!(plain.update_segment(tag - 1, tag, z, var, 0).unwrap(), UpdateOutcome::RejectedByGate { .. }));
    assert_eq!(*plain.state(), before);
    // Gate switched off: the full update.
    let (mut open, tag, _) = warmed_up(EkfConfig { chi2_gate: 1e12, ..EkfConfig::default() });
    assert!(
        matches!(open.update_segment(tag - 1, tag, z, var, 0).unwrap(), UpdateOutcome::Accepted { inflation, .. } if inflation == 1.0)
    );
    let full_dv = open.state().v_w_mps.x - before.v_w_mps.x;
    // Inflation: accepted with a factor above 1, counted, and a smaller correction.
    let (mut robust, tag, _) = warmed_up(EkfConfig { gate_max_inflation: 100.0, ..EkfConfig::default() });
    let out = robust.update_segment(tag - 1, tag, z, var, 0).unwrap();
    let UpdateOutcome::Accepted { nis, inflation } = out else { panic!("not accepted: {out:?}") };
    assert!(nis > robust.config().chi2_gate && inflation > 1.0 && inflation < 100.0, "{out:?}");
    assert_eq!(robust.counters().inflated, 1);
    assert_eq!(robust.counters().accepted, 5);
    let dv = robust.state().v_w_mps.x - before.v_w_mps.x;
    assert!(dv > 0.0 && dv < 0.9 * full_dv, "inflated correction {dv} vs full {full_dv}");
    // An outlier that would need more than the cap is still rejected.
    let (mut capped, tag, _) = warmed_up(EkfConfig { gate_max_inflation: 100.0, ..EkfConfig::default() });
    let out = capped.update_segment(tag - 1, tag, Vector3::new(5.0, 0.0, 0.0), var, 0).unwrap();
    assert!(matches!(out, UpdateOutcome::RejectedByGate { .. }), "{out:?}");
    assert_eq!((capped.counters().rejected_gate, capped.counters().inflated), (1, 0));
}

#[test]
fn ekf_covariance_stays_symmetric_positive_definite_on_a_long_run() {
    let mut cfg = EkfConfig::default();
    cfg.lambda[3] = [2.0, 2.0, 3.0];
    // run() fails on any error, including a health fault from the per-update full check.
    let res = run::<6>(
        &cfg,
        &RunSpec {
            seed: 77,
            duration_s: 120.0,
            clone_every: 150,
            updates: true,
            var_li: [4e-3, 4e-3, 1e-3],
            carrier: 3,
            nees_every_clones: 1000,
        },
    );
    assert!(res.accepted > 150, "{} accepted", res.accepted);
    // And an explicit look at the spectrum of the full covariance between clones.
    let mut rng = StdRng::seed_from_u64(3);
    let mut ekf = started(EkfConfig::default());
    let mut k = 0i64;
    for tag in 0..12u64 {
        for _ in 0..60 {
            let acc = Vector3::new(0.0, 0.0, G) + gauss3(&mut rng) * 0.5;
            ekf.propagate(k * DT_NS, acc, gauss3(&mut rng) * 0.2).unwrap();
            k += 1;
        }
        ekf.clone_pose(tag).unwrap();
        if tag > 0 {
            ekf.update_segment(tag - 1, tag, gauss3(&mut rng) * 0.1, Vector3::repeat(1e-3), 0).unwrap();
        }
        ekf.propagate(k * DT_NS, Vector3::new(0.0, 0.0, G), Vector3::zeros()).unwrap();
        k += 1;
        let d = ekf.dim();
        let mut buf = vec![0.0; d * d];
        ekf.write_dense_covariance(&mut buf).unwrap();
        let m = DMatrix::from_row_slice(d, d, &buf);
        assert_eq!(m, m.transpose(), "not exactly symmetric");
        let min_eig = m.symmetric_eigenvalues().min();
        assert!(min_eig > 0.0, "min eigenvalue {min_eig} at clone {tag}");
        assert!(ekf.check_health().is_ok());
    }
    assert_eq!(ekf.clone_count(), 4);
}

#[test]
fn ekf_static_initialisation_recovers_tilt_and_gyro_bias() {
    let mut rng = StdRng::seed_from_u64(21);
    let (roll, pitch) = (0.12_f64, -0.08_f64);
    let r_true = UnitQuaternion::from_euler_angles(roll, pitch, 0.7);
    let bg = Vector3::new(-0.002, 0.021, 0.077);
    let f_body = r_true.inverse() * Vector3::new(0.0, 0.0, G);
    let mut acc = StaticInit::<400>::new(0.05, 0.02, 0.3);
    assert!(matches!(
        acc.estimate(G),
        Err(EkfError::StaticInit(StaticInitProblem::NotEnoughSamples { have: 0, need: 400 }))
    ));
    for k in 0..600i64 {
        acc.push(k * DT_NS, &(f_body + gauss3(&mut rng) * 0.02), &(bg + gauss3(&mut rng) * 0.005)).unwrap();
    }
    let est = acc.estimate(G).unwrap();
    assert_eq!(est.t_ns, 599 * DT_NS);
    let (er, ep, ey) = est.r_wb.euler_angles();
    assert!((er - roll).abs() < 3e-3 && (ep - pitch).abs() < 3e-3, "roll/pitch {er} {ep}");
    assert!(ey.abs() < 1e-12, "yaw must be 0");
    assert!((est.bg_rps - bg).norm() < 2e-3, "gyro bias {:?}", est.bg_rps);
    let mut ekf = Ekf::<4>::new(EkfConfig::default()).unwrap();
    ekf.init_static(&est).unwrap();
    assert_eq!(ekf.time_ns(), est.t_ns);
    assert!((ekf.covariance_diag()[3] - 0.05f64.powi(2)).abs() < 1e-15);
    // Dead reckoning while still stays near the origin with the estimated bias.
    for k in 600..1600i64 {
        ekf.propagate(k * DT_NS, f_body + gauss3(&mut rng) * 0.02, bg + gauss3(&mut rng) * 0.005).unwrap();
    }
    assert!(ekf.position_w_m().norm() < 0.5, "drifted {:?} in 5 s", ekf.position_w_m());
    // Motion and a wrong gravity are refused.
    let mut moving = StaticInit::<100>::new(0.05, 0.02, 0.3);
    for k in 0..100i64 {
        moving.push(k, &(f_body + Vector3::new((k as f64 * 0.3).sin(), 0.0, 0.0)), &bg).unwrap();
    }
    assert!(matches!(moving.estimate(G), Err(EkfError::StaticInit(StaticInitProblem::NotStill { .. }))));
    let mut heavy = StaticInit::<100>::new(0.05, 0.02, 0.3);
    for k in 0..100i64 {
        heavy.push(k, &(f_body * 1.1), &bg).unwrap();
    }
    assert!(matches!(heavy.estimate(G), Err(EkfError::StaticInit(StaticInitProblem::GravityMismatch { .. }))));
    assert!(heavy.push(0, &Vector3::new(f64::NAN, 0.0, 0.0), &bg).is_err());
}

#[test]
fn ekf_frame_helpers_and_aggregation() {
    let v_l0 = Vector3::new(1.0, 2.0, 0.5);
    let (psi0, psi_i) = (0.4, -0.3);
    // L0 -> world -> L_i by explicit rotations.
    let expected = rz(psi_i).transpose() * rz(psi0) * v_l0;
    assert!((l0_to_li(&v_l0, psi0, psi_i) - expected).norm() < 1e-14);
    let var = Vector3::new(0.04, 0.01, 0.02);
    let r = rz(psi0 - psi_i);
    let full = r * nalgebra::Matrix3::from_diagonal(&var) * r.transpose();
    assert!((var_l0_to_li(&var, psi0, psi_i) - full.diagonal()).norm() < 1e-15);
    // Uniform aggregation over samples 2..6 of a [T, 3] output.
    let vel: Vec<f32> = (0..30).map(|i| i as f32 * 0.1).collect();
    let s: Vec<f32> = (0..30).map(|_| 0.04).collect();
    let (z, zv) = aggregate_uniform(&vel, &s, 2..6).unwrap();
    let mean_x = (6.0 + 9.0 + 12.0 + 15.0) * 0.1 / 4.0;
    assert!((z.x - mean_x).abs() < 1e-6);
    assert!((zv.y - 0.04 / 4.0).abs() < 1e-9, "alpha^2 sum: {}", zv.y);
    assert!(matches!(aggregate_uniform(&vel, &s, 5..5), Err(EkfError::BadAggregation { .. })));
    assert!(matches!(aggregate_uniform(&vel, &s, 8..11), Err(EkfError::BadAggregation { .. })));
    // The filter helper uses the clone's current yaw.
    let mut ekf = Ekf::<4>::new(EkfConfig::default()).unwrap();
    let q = UnitQuaternion::from_euler_angles(0.0, 0.0, psi_i);
    ekf.init_from_state(0, q, Vector3::zeros(), Vector3::zeros(), Vector3::zeros(), Vector3::zeros()).unwrap();
    ekf.propagate(0, Vector3::new(0.0, 0.0, G), Vector3::zeros()).unwrap();
    ekf.clone_pose(5).unwrap();
    assert!((ekf.clone_yaw_rad(5).unwrap() - psi_i).abs() < 1e-12);
    assert!((yaw_of_quat(&ekf.clone_of(5).unwrap().r_wb) - psi_i).abs() < 1e-12);
    let (zi, vi) = ekf.l0_to_clone_frame(5, &v_l0, &var, psi0).unwrap();
    assert!((zi - expected).norm() < 1e-12 && (vi - full.diagonal()).norm() < 1e-12);
    assert!(ekf.l0_to_clone_frame(6, &v_l0, &var, psi0).is_none());
}

#[test]
fn ekf_long_run_far_from_origin_stays_healthy() {
    // Regression: a 30-minute self-consistent stream that drifts to ~6e5 m and ~700 m/s. The
    // absolute variances reach ~1e9 while clone-to-clone variances are ~1e-6; the strict Cholesky
    // check used to fail on a rounding-level pivot (-2e-7) after 1637 s and reset the covariance.
    let mut ekf = Ekf::<4>::new(EkfConfig::default()).unwrap();
    let q0 = UnitQuaternion::from_euler_angles(0.02, -0.01, 0.3);
    ekf.init_from_state(0, q0, Vector3::new(1.0, 0.0, 0.0), Vector3::zeros(), Vector3::zeros(), Vector3::zeros())
        .unwrap();
    let mut tag = 0u64;
    for k in 0..360_000usize {
        let t = k as f64 * 5e-3;
        let acc = Vector3::new(0.2 * (0.3 * t).sin(), 0.1 * (0.2 * t).cos(), G + 0.05 * (7.0 * t).sin());
        let gyro = Vector3::new(0.01 * (0.5 * t).sin(), 0.01 * (0.4 * t).cos(), 0.1 * (0.05 * t).sin());
        ekf.propagate(k as i64 * DT_NS, acc, gyro).unwrap();
        if k % 250 != 0 {
            continue;
        }
        ekf.clone_pose(tag).unwrap();
        if tag > 0 {
            let (ci, cj) = (ekf.clone_of(tag - 1).unwrap(), ekf.clone_of(tag).unwrap());
            let psi = ekf.clone_yaw_rad(tag - 1).unwrap();
            let z = rz(psi).transpose() * (cj.p_w_m - ci.p_w_m) / ((cj.t_ns - ci.t_ns) as f64 * 1e-9);
            let out = ekf.update_segment(tag - 1, tag, z, Vector3::repeat(1e-3), 1).unwrap();
            assert!(matches!(out, UpdateOutcome::Accepted { .. }));
        }
        tag += 1;
    }
    assert!(ekf.position_w_m().norm() > 1e5, "the stream should have drifted far");
    assert_eq!(ekf.counters().faults, 0);
    assert!(ekf.check_health().is_ok());
}
