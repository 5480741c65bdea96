//! Jacobians of the filter against finite differences, the block-structured covariance algebra
//! against the dense formulas of the paper, and yaw invariance of the measurement.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod ekf_common;

use ekf_common::{gauss3, DT_NS};
use mosaic_runtime::ekf::measurement::{segment_model, segment_noise};
use mosaic_runtime::ekf::propagation::{nominal_step, BA, BG, POS, THETA, VEL};
use mosaic_runtime::ekf::{Ekf, EkfConfig, NavState, Transition, UpdateOutcome, Vector15};
use mosaic_runtime::geometry::{rz, so3_exp, so3_log};
use nalgebra::{DMatrix, DVector, Matrix3, UnitQuaternion, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

const G: f64 = 9.81;

fn random_state(rng: &mut StdRng) -> NavState {
    NavState {
        r_wb: UnitQuaternion::from_scaled_axis(gauss3(rng) * 0.8),
        v_w_mps: gauss3(rng) * 2.0,
        p_w_m: gauss3(rng) * 10.0,
        bg_rps: gauss3(rng) * 0.01,
        ba_mps2: gauss3(rng) * 0.1,
    }
}

fn random_imu(rng: &mut StdRng) -> (Vector3<f64>, Vector3<f64>) {
    (gauss3(rng) * 2.0 + Vector3::new(0.0, 0.0, G), gauss3(rng) * 1.5)
}

fn max_abs(m: &DMatrix<f64>) -> f64 {
    m.iter().fold(0.0_f64, |a, v| a.max(v.abs()))
}

#[test]
fn ekf_transition_a_matches_finite_differences() {
    let mut rng = StdRng::seed_from_u64(1);
    let g_w = Vector3::new(0.0, 0.0, -G);
    for _ in 0..5 {
        let x = random_state(&mut rng);
        let (acc, gyro) = random_imu(&mut rng);
        // A long step makes every block large enough to check tightly.
        let dt = 0.05;
        let a = Transition::new(&x, &acc, &gyro, dt).a_dense();
        let base = nominal_step(&x, &acc, &gyro, dt, &g_w);
        let eps = 1e-6;
        for k in 0..15 {
            let mut d = Vector15::zeros();
            d[k] = eps;
            let plus = nominal_step(&x.boxplus(&d), &acc, &gyro, dt, &g_w).boxminus(&base);
            let minus = nominal_step(&x.boxplus(&(-d)), &acc, &gyro, dt, &g_w).boxminus(&base);
            let col = (plus - minus) / (2.0 * eps);
            let err = (col - a.column(k)).norm();
            assert!(err < 1e-7, "A column {k}: fd {col:?} vs {:?} (err {err})", a.column(k));
        }
    }
}

#[test]
fn ekf_noise_jacobian_b_matches_finite_differences() {
    let mut rng = StdRng::seed_from_u64(2);
    let g_w = Vector3::new(0.0, 0.0, -G);
    for _ in 0..5 {
        let x = random_state(&mut rng);
        let (acc, gyro) = random_imu(&mut rng);
        let dt = 0.05;
        let b = Transition::new(&x, &acc, &gyro, dt).b_dense();
        let base = nominal_step(&x, &acc, &gyro, dt, &g_w);
        let eps = 1e-6;
        for k in 0..6 {
            // Noise n enters as omega_true = gyro - bg + n_g, a_true = acc - ba + n_a.
            let mut n = [Vector3::zeros(); 2];
            n[k / 3][k % 3] = eps;
            let plus = nominal_step(&x, &(acc + n[1]), &(gyro + n[0]), dt, &g_w).boxminus(&base);
            let minus = nominal_step(&x, &(acc - n[1]), &(gyro - n[0]), dt, &g_w).boxminus(&base);
            let col = (plus - minus) / (2.0 * eps);
            assert!((col - b.column(k)).norm() < 1e-7, "B column {k}: fd {col:?} vs {:?}", b.column(k));
        }
    }
}

#[test]
fn ekf_sparse_transition_application_equals_dense_product() {
    let mut rng = StdRng::seed_from_u64(3);
    let x = random_state(&mut rng);
    let (acc, gyro) = random_imu(&mut rng);
    let tr = Transition::new(&x, &acc, &gyro, 0.005);
    let m = nalgebra::SMatrix::<f64, 15, 7>::from_fn(|_, _| rng.gen_range(-1.0..1.0));
    let mut sparse = m;
    tr.apply_rows(&mut sparse);
    let dense = tr.a_dense() * m;
    assert!((sparse - dense).norm() < 1e-13);
}

#[test]
fn ekf_measurement_jacobian_matches_finite_differences() {
    let mut rng = StdRng::seed_from_u64(4);
    for trial in 0..20 {
        // Include large pitch (up to ~75 deg) so the off-yaw entries of j_psi matter.
        let r_i = *UnitQuaternion::from_euler_angles(
            rng.gen_range(-1.3..1.3),
            rng.gen_range(-1.3..1.3),
            rng.gen_range(-3.1..3.1),
        )
        .to_rotation_matrix()
        .matrix();
        let p_i = gauss3(&mut rng) * 5.0;
        let p_j = p_i + gauss3(&mut rng) * 2.0;
        let dt = rng.gen_range(0.5..2.0);
        let m = segment_model(&r_i, &p_i, &p_j, dt).unwrap();
        let eps = 1e-6;
        for k in 0..3 {
            let mut d = Vector3::zeros();
            d[k] = eps;
            let h =
                |r: &Matrix3<f64>, pi: &Vector3<f64>, pj: &Vector3<f64>| segment_model(r, pi, pj, dt).unwrap().h_mps;
            let fd_theta = (h(&(so3_exp(&d) * r_i), &p_i, &p_j) - h(&(so3_exp(&(-d)) * r_i), &p_i, &p_j)) / (2.0 * eps);
            let fd_pi = (h(&r_i, &(p_i + d), &p_j) - h(&r_i, &(p_i - d), &p_j)) / (2.0 * eps);
            let fd_pj = (h(&r_i, &p_i, &(p_j + d)) - h(&r_i, &p_i, &(p_j - d))) / (2.0 * eps);
            assert!(
                (fd_theta - m.h_theta_i.column(k)).norm() < 1e-6,
                "trial {trial}: H_theta_i column {k}: fd {fd_theta:?} vs {:?}",
                m.h_theta_i.column(k)
            );
            assert!((fd_pi - m.h_p_i.column(k)).norm() < 1e-8, "H_p_i column {k}");
            assert!((fd_pj - m.h_p_j.column(k)).norm() < 1e-8, "H_p_j column {k}");
        }
        // The prediction is the yaw-frame average velocity.
        assert!((m.h_mps - rz(mosaic_runtime::geometry::yaw_of(&r_i)).transpose() * (p_j - p_i) / dt).norm() < 1e-12);
    }
}

#[test]
fn ekf_measurement_invariant_to_global_yaw_property() {
    let mut rng = StdRng::seed_from_u64(5);
    for _ in 0..500 {
        let r_i = *UnitQuaternion::from_scaled_axis(gauss3(&mut rng)).to_rotation_matrix().matrix();
        let p_i = gauss3(&mut rng) * 50.0;
        let p_j = p_i + gauss3(&mut rng) * 3.0;
        let dt = rng.gen_range(0.2..3.0);
        let psi = rng.gen_range(-std::f64::consts::PI..std::f64::consts::PI);
        let rg = rz(psi);
        let (Some(a), Some(b)) =
            (segment_model(&r_i, &p_i, &p_j, dt), segment_model(&(rg * r_i), &(rg * p_i), &(rg * p_j), dt))
        else {
            continue; // gimbal lock: yaw undefined
        };
        assert!((a.h_mps - b.h_mps).norm() < 1e-9 * (1.0 + a.h_mps.norm()), "h changed under global yaw {psi}");
        // The global-yaw direction is in the null space of H at every linearisation point:
        // dtheta_i = e_z, dp_i = e_z x p_i, dp_j = e_z x p_j.
        let ez = Vector3::z();
        let hn = a.h_theta_i * ez + a.h_p_i * ez.cross(&p_i) + a.h_p_j * ez.cross(&p_j);
        assert!(hn.norm() < 1e-9 * (1.0 + p_i.norm()), "H N = {hn:?}");
    }
}

/// Random IMU stream (smooth enough) for filter-level tests.
fn drive<const N: usize>(ekf: &mut Ekf<N>, rng: &mut StdRng, k0: i64, steps: i64) {
    for k in k0..k0 + steps {
        let acc = Vector3::new(0.3, -0.2, G) + gauss3(rng) * 0.5;
        let gyro = Vector3::new(0.05, -0.1, 0.2) + gauss3(rng) * 0.3;
        ekf.propagate(k * DT_NS, acc, gyro).unwrap();
    }
}

fn dense<const N: usize>(ekf: &Ekf<N>) -> DMatrix<f64> {
    let d = ekf.dim();
    let mut buf = vec![0.0; d * d];
    assert_eq!(ekf.write_dense_covariance(&mut buf).unwrap(), d);
    DMatrix::from_row_slice(d, d, &buf)
}

fn filter_cfg() -> EkfConfig {
    EkfConfig { gate_warmup_s: 1e9, ..EkfConfig::default() }
}

fn init<const N: usize>(rng: &mut StdRng) -> Ekf<N> {
    let mut ekf = Ekf::<N>::new(filter_cfg()).unwrap();
    let x = random_state(rng);
    ekf.init_from_state(0, x.r_wb, x.v_w_mps, x.p_w_m, x.bg_rps, x.ba_mps2).unwrap();
    ekf
}

#[test]
fn ekf_block_propagation_equals_dense_formula() {
    let mut rng = StdRng::seed_from_u64(6);
    let mut ekf = init::<4>(&mut rng);
    let cfg = *ekf.config();
    drive(&mut ekf, &mut rng, 0, 50);
    ekf.clone_pose(1).unwrap();
    drive(&mut ekf, &mut rng, 50, 40);
    ekf.clone_pose(2).unwrap();
    drive(&mut ekf, &mut rng, 90, 7);
    // One more step, compared with Sigma' = A_aug Sigma A_aug^T + B_aug W B_aug^T + G Q G^T dt.
    let before = dense(&ekf);
    let x = *ekf.state();
    let (acc_prev, gyro_prev) = (Vector3::new(0.1, 0.2, G), Vector3::new(0.3, -0.2, 0.1));
    // The step from t_96 to t_97 uses the sample at t_96: feed a known one at t_96 first... the
    // filter already holds the t_96 sample, so re-feed it as a duplicate-time replacement.
    ekf.propagate(96 * DT_NS, acc_prev, gyro_prev).unwrap();
    assert!((ekf.state().p_w_m - x.p_w_m).norm() == 0.0, "a same-time sample must not move the state");
    ekf.propagate(97 * DT_NS, Vector3::new(9.0, 1.0, 2.0), Vector3::zeros()).unwrap();
    let after = dense(&ekf);
    let dt = DT_NS as f64 * 1e-9;
    let tr = Transition::new(&x, &acc_prev, &gyro_prev, dt);
    let d = before.nrows();
    let mut a_aug = DMatrix::<f64>::identity(d, d);
    a_aug.view_mut((0, 0), (15, 15)).copy_from(&tr.a_dense());
    let mut b_aug = DMatrix::<f64>::zeros(d, 6);
    b_aug.view_mut((0, 0), (15, 6)).copy_from(&tr.b_dense());
    let w = DMatrix::from_diagonal(&DVector::from_vec(vec![
        cfg.gyro_noise_rps.powi(2),
        cfg.gyro_noise_rps.powi(2),
        cfg.gyro_noise_rps.powi(2),
        cfg.acc_noise_mps2.powi(2),
        cfg.acc_noise_mps2.powi(2),
        cfg.acc_noise_mps2.powi(2),
    ]));
    let mut gqg = DMatrix::<f64>::zeros(d, d);
    for k in 0..3 {
        gqg[(BG + k, BG + k)] = cfg.gyro_bias_rw_rps_sqrt_s.powi(2) * dt;
        gqg[(BA + k, BA + k)] = cfg.acc_bias_rw_mps2_sqrt_s.powi(2) * dt;
    }
    let expected = &a_aug * &before * a_aug.transpose() + &b_aug * w * b_aug.transpose() + gqg;
    let err = max_abs(&(&after - &expected)) / max_abs(&expected);
    assert!(err < 1e-12, "block propagation differs from the dense formula: relative {err:e}");
    // The nominal moved exactly as the paper's equations say.
    let x_exp = nominal_step(&x, &acc_prev, &gyro_prev, dt, &Vector3::new(0.0, 0.0, -G));
    assert!((ekf.state().p_w_m - x_exp.p_w_m).norm() < 1e-12 && (ekf.state().v_w_mps - x_exp.v_w_mps).norm() < 1e-12);
}

#[test]
fn ekf_clone_augmentation_equals_paper_augmented_transition() {
    // Paper: cloning during a step uses A_aug = [I 0; 0 J_c; 0 A_k] (J_c = theta and p rows of
    // A_k) and B_aug = [0; B_c; B_k]. The filter propagates, then copies: must be identical.
    let mut rng = StdRng::seed_from_u64(7);
    let mut ekf = init::<4>(&mut rng);
    let cfg = *ekf.config();
    drive(&mut ekf, &mut rng, 0, 30);
    ekf.clone_pose(10).unwrap();
    drive(&mut ekf, &mut rng, 30, 30);
    let before = dense(&ekf); // 15 + 6
    let x = *ekf.state();
    let (acc, gyro) = (Vector3::new(-0.4, 0.3, G + 0.2), Vector3::new(0.2, 0.1, -0.3));
    ekf.propagate(59 * DT_NS, acc, gyro).unwrap(); // replaces the held sample at t_59
    ekf.propagate(60 * DT_NS, acc, gyro).unwrap();
    ekf.clone_pose(11).unwrap();
    let after = dense(&ekf); // 15 + 12, new clone last
    let dt = DT_NS as f64 * 1e-9;
    let tr = Transition::new(&x, &acc, &gyro, dt);
    let (a_k, b_k) = (tr.a_dense(), tr.b_dense());
    let d0 = before.nrows();
    let d1 = after.nrows();
    assert_eq!(d1, d0 + 6);
    let mut a_aug = DMatrix::<f64>::zeros(d1, d0);
    a_aug.view_mut((0, 0), (15, 15)).copy_from(&a_k);
    for k in 0..6 {
        a_aug[(15 + k, 15 + k)] = 1.0; // old clone
    }
    let mut b_aug = DMatrix::<f64>::zeros(d1, 6);
    b_aug.view_mut((0, 0), (15, 6)).copy_from(&b_k);
    for k in 0..3 {
        // J_c and B_c: theta and p rows of A_k and B_k.
        a_aug.view_mut((d0 + k, 0), (1, 15)).copy_from(&a_k.row(THETA + k));
        a_aug.view_mut((d0 + 3 + k, 0), (1, 15)).copy_from(&a_k.row(POS + k));
        b_aug.view_mut((d0 + k, 0), (1, 6)).copy_from(&b_k.row(THETA + k));
        b_aug.view_mut((d0 + 3 + k, 0), (1, 6)).copy_from(&b_k.row(POS + k));
    }
    let mut w = DMatrix::<f64>::zeros(6, 6);
    let mut gqg = DMatrix::<f64>::zeros(d1, d1);
    for k in 0..3 {
        w[(k, k)] = cfg.gyro_noise_rps.powi(2);
        w[(3 + k, 3 + k)] = cfg.acc_noise_mps2.powi(2);
        gqg[(BG + k, BG + k)] = cfg.gyro_bias_rw_rps_sqrt_s.powi(2) * dt;
        gqg[(BA + k, BA + k)] = cfg.acc_bias_rw_mps2_sqrt_s.powi(2) * dt;
    }
    let expected = &a_aug * &before * a_aug.transpose() + &b_aug * w * b_aug.transpose() + gqg;
    let err = max_abs(&(&after - &expected)) / max_abs(&expected);
    assert!(err < 1e-12, "clone augmentation differs from the paper's A_aug: relative {err:e}");
    let c = ekf.clone_of(11).unwrap();
    assert_eq!(c.p_w_m, ekf.position_w_m());
    assert_eq!(c.t_ns, 60 * DT_NS);
}

#[test]
fn ekf_marginalisation_deletes_oldest_rows_and_columns() {
    let mut rng = StdRng::seed_from_u64(8);
    let mut ekf = init::<3>(&mut rng);
    for c in 0..3u64 {
        drive(&mut ekf, &mut rng, 20 * c as i64, 20);
        ekf.clone_pose(c).unwrap();
    }
    drive(&mut ekf, &mut rng, 60, 20);
    let before = dense(&ekf); // current + clones 0, 1, 2
    assert_eq!(ekf.clone_pose(3).unwrap(), Some(0), "the oldest clone must be marginalised");
    let after = dense(&ekf); // current + clones 1, 2, 3
    assert_eq!(after.nrows(), before.nrows());
    let keep: Vec<usize> = (0..15).chain(21..33).collect();
    for (a, &ra) in keep.iter().enumerate() {
        for (b, &rb) in keep.iter().enumerate() {
            assert!(
                (after[(a, b)] - before[(ra, rb)]).abs() <= 1e-15 * before[(ra, rb)].abs().max(1e-30),
                "entry ({a},{b})"
            );
        }
    }
    assert!(!ekf.has_clone(0) && ekf.has_clone(1) && ekf.has_clone(3));
    assert_eq!(ekf.oldest_clone_tag(), Some(1));
    assert_eq!(ekf.counters().marginalised, 1);
}

#[test]
fn ekf_joseph_update_equals_dense_formula() {
    let mut rng = StdRng::seed_from_u64(9);
    let mut ekf = init::<4>(&mut rng);
    let cfg = *ekf.config();
    for c in 0..4u64 {
        drive(&mut ekf, &mut rng, 40 * c as i64, 40);
        ekf.clone_pose(c).unwrap();
    }
    drive(&mut ekf, &mut rng, 160, 13);
    let sigma = dense(&ekf);
    let d = sigma.nrows();
    let x = *ekf.state();
    let (ci, cj) = (ekf.clone_of(1).unwrap(), ekf.clone_of(3).unwrap());
    let others = [ekf.clone_of(0).unwrap(), ekf.clone_of(2).unwrap()];
    let dt = (cj.t_ns - ci.t_ns) as f64 * 1e-9;
    let r_i = *ci.r_wb.to_rotation_matrix().matrix();
    let m = segment_model(&r_i, &ci.p_w_m, &cj.p_w_m, dt).unwrap();
    let var = Vector3::new(0.01, 0.02, 0.005);
    let carrier = 2;
    let n = Matrix3::from_diagonal(&segment_noise(&var, &cfg.lambda[carrier], &cfg.n0_floor_mps2));
    let z = m.h_mps + Vector3::new(0.05, -0.08, 0.02);
    // Dense H in the order current, clones 0, 1, 2, 3 (oldest first).
    let mut h = DMatrix::<f64>::zeros(3, d);
    let off = |c: usize| 15 + 6 * c;
    h.view_mut((0, off(1)), (3, 3)).copy_from(&m.h_theta_i);
    h.view_mut((0, off(1) + 3), (3, 3)).copy_from(&m.h_p_i);
    h.view_mut((0, off(3) + 3), (3, 3)).copy_from(&m.h_p_j);
    let nd = DMatrix::from_fn(3, 3, |r, c| n[(r, c)]);
    let s = &h * &sigma * h.transpose() + &nd;
    let s_inv = s.clone().try_inverse().unwrap();
    let k = &sigma * h.transpose() * &s_inv;
    let ikh = DMatrix::<f64>::identity(d, d) - &k * &h;
    let joseph = &ikh * &sigma * ikh.transpose() + &k * &nd * k.transpose();
    let expected = (&joseph + joseph.transpose()) * 0.5;
    let r = DVector::from_column_slice((z - m.h_mps).as_slice());
    let nis_expected = (r.transpose() * &s_inv * &r)[(0, 0)];
    let dx = &k * &r;

    let out = ekf.update_segment(1, 3, z, var, carrier).unwrap();
    let UpdateOutcome::Accepted { nis, .. } = out else { panic!("update not accepted: {out:?}") };
    assert!((nis - nis_expected).abs() < 1e-9 * nis_expected, "NIS {nis} vs {nis_expected}");
    let after = dense(&ekf);
    let err = max_abs(&(&after - &expected)) / max_abs(&expected);
    assert!(err < 1e-10, "block Joseph update differs from the dense formula: relative {err:e}");
    assert_eq!(after, after.transpose(), "covariance must be exactly symmetric");
    // Injection of dx = K r into the current state and every clone.
    let dx_c = Vector15::from_fn(|i, _| dx[i]);
    let x_exp = x.boxplus(&dx_c);
    assert!((ekf.state().boxminus(&x_exp)).norm() < 1e-12);
    for (idx, c_before) in [(0usize, others[0]), (1, ci), (2, others[1]), (3, cj)] {
        let c_after = ekf.clone_of(c_before.tag).unwrap();
        let dth = Vector3::new(dx[off(idx)], dx[off(idx) + 1], dx[off(idx) + 2]);
        let dp = Vector3::new(dx[off(idx) + 3], dx[off(idx) + 4], dx[off(idx) + 5]);
        assert!((c_after.p_w_m - (c_before.p_w_m + dp)).norm() < 1e-12);
        let r_exp = so3_exp(&dth) * c_before.r_wb.to_rotation_matrix().matrix();
        assert!(so3_log(&(c_after.r_wb.to_rotation_matrix().matrix() * r_exp.transpose())).norm() < 1e-12);
    }
    let _ = (THETA, VEL);
}

#[test]
fn ekf_filter_update_invariant_to_global_yaw_property() {
    // Two filters whose whole state (attitude, velocity, position, clones) differs by a global yaw
    // rotation see the same body-frame IMU and the same L_i measurements: the NIS must agree and
    // the corrected positions must stay rotated copies of each other.
    let mut rng = StdRng::seed_from_u64(10);
    for trial in 0..20 {
        let psi = rng.gen_range(-3.0..3.0);
        let q = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), psi);
        let rg = rz(psi);
        let x = random_state(&mut rng);
        let mut a = Ekf::<4>::new(filter_cfg()).unwrap();
        let mut b = Ekf::<4>::new(filter_cfg()).unwrap();
        a.init_from_state(0, x.r_wb, x.v_w_mps, x.p_w_m, x.bg_rps, x.ba_mps2).unwrap();
        b.init_from_state(0, q * x.r_wb, rg * x.v_w_mps, rg * x.p_w_m, x.bg_rps, x.ba_mps2).unwrap();
        let mut k = 0i64;
        for tag in 0..6u64 {
            for _ in 0..60 {
                let acc = Vector3::new(0.3, -0.2, G) + gauss3(&mut rng) * 0.5;
                let gyro = gauss3(&mut rng) * 0.3;
                a.propagate(k * DT_NS, acc, gyro).unwrap();
                b.propagate(k * DT_NS, acc, gyro).unwrap();
                k += 1;
            }
            a.clone_pose(tag).unwrap();
            b.clone_pose(tag).unwrap();
            if tag > 0 {
                let z = gauss3(&mut rng);
                let var = Vector3::new(0.01, 0.01, 0.004);
                let (oa, ob) = (
                    a.update_segment(tag - 1, tag, z, var, 0).unwrap(),
                    b.update_segment(tag - 1, tag, z, var, 0).unwrap(),
                );
                let (UpdateOutcome::Accepted { nis: na, .. }, UpdateOutcome::Accepted { nis: nb, .. }) = (oa, ob)
                else {
                    panic!("{oa:?} {ob:?}")
                };
                assert!(
                    (na - nb).abs() <= 1e-6 * na.max(1.0),
                    "trial {trial}: NIS {na} vs {nb} under global yaw {psi}"
                );
            }
        }
        let pa = rg * a.position_w_m();
        assert!(
            (pa - b.position_w_m()).norm() < 1e-6 * (1.0 + pa.norm()),
            "trial {trial}: positions diverged under global yaw"
        );
        assert!(
            (a.covariance_diag()[THETA + 2] - b.covariance_diag()[THETA + 2]).abs()
                < 1e-9 * a.covariance_diag()[THETA + 2]
        );
    }
}

/// Global-yaw direction in the dense error order: current (theta, v, p from the given nominal),
/// then clones oldest first (theta, p at their first estimates).
fn yaw_direction<const N: usize>(ekf: &Ekf<N>, v: &Vector3<f64>, p: &Vector3<f64>) -> DVector<f64> {
    let ez = Vector3::z();
    let mut clones = [ekf.clone_of(ekf.oldest_clone_tag().unwrap()).unwrap(); N];
    let n = ekf.clones_oldest_first(&mut clones);
    let mut out = DVector::zeros(15 + 6 * n);
    out.fixed_rows_mut::<3>(THETA).copy_from(&ez);
    out.fixed_rows_mut::<3>(VEL).copy_from(&ez.cross(v));
    out.fixed_rows_mut::<3>(POS).copy_from(&ez.cross(p));
    for (i, c) in clones[..n].iter().enumerate() {
        out.fixed_rows_mut::<3>(15 + 6 * i).copy_from(&ez);
        out.fixed_rows_mut::<3>(18 + 6 * i).copy_from(&ez.cross(&c.p_first_w_m));
    }
    out
}

fn info_along<const N: usize>(ekf: &Ekf<N>, dir: &DVector<f64>) -> f64 {
    let s = dense(ekf);
    (dir.transpose() * s.try_inverse().unwrap() * dir)[(0, 0)]
}

fn info_current(ekf: &Ekf<4>, dir: &DVector<f64>) -> f64 {
    let inv = ekf.covariance_current().try_inverse().unwrap();
    let d = nalgebra::SVector::<f64, 15>::from_fn(|i, _| dir[i]);
    (d.transpose() * inv * d)[(0, 0)]
}

fn fej_scenario(fej: bool, noise: bool) -> (Ekf<4>, StdRng, i64) {
    let mut rng = StdRng::seed_from_u64(12);
    let scale = if noise { 0.1 } else { 0.0 };
    let cfg = EkfConfig {
        gyro_noise_rps: 0.01 * scale,
        acc_noise_mps2: 0.03 * scale,
        gyro_bias_rw_rps_sqrt_s: 0.0,
        acc_bias_rw_mps2_sqrt_s: 0.0,
        init_sigma_yaw_rad: 0.05,
        gate_warmup_s: 1e9,
        // Without process noise the clones are exact functions of each other (the full matrix is
        // singular), so skip the full check there.
        full_check_on_update: noise,
        first_estimate_jacobians: fej,
        ..EkfConfig::default()
    };
    let mut ekf = Ekf::<4>::new(cfg).unwrap();
    let x = random_state(&mut rng);
    ekf.init_from_state(0, x.r_wb, x.v_w_mps, x.p_w_m, x.bg_rps, x.ba_mps2).unwrap();
    let mut k = 0i64;
    for tag in 0..4u64 {
        drive(&mut ekf, &mut rng, k, 80);
        k += 80;
        ekf.clone_pose(tag).unwrap();
        if tag > 0 {
            // Large residuals so the updates move the clones away from their first estimates.
            ekf.update_segment(tag - 1, tag, gauss3(&mut rng) * 0.5, Vector3::repeat(1e-3), 0).unwrap();
        }
    }
    drive(&mut ekf, &mut rng, k, 3);
    (ekf, rng, k + 3)
}

/// Relative change of the global-yaw information across one update (full covariance).
fn yaw_information_change_update(fej: bool) -> f64 {
    let (mut ekf, mut rng, _) = fej_scenario(fej, true);
    let (v0, p0) = (ekf.velocity_w_mps(), ekf.position_w_m());
    let i0 = info_along(&ekf, &yaw_direction(&ekf, &v0, &p0));
    ekf.update_segment(1, 3, gauss3(&mut rng) * 0.5, Vector3::repeat(1e-3), 0).unwrap();
    // The covariance's direction still refers to the prior current state (v0, p0).
    let i1 = info_along(&ekf, &yaw_direction(&ekf, &v0, &p0));
    (i1 - i0) / i0
}

/// Relative change, across the first propagation step after an update (no process noise), of the
/// current-state information along the global-yaw direction: before the step along the prior's
/// direction, after it along the new nominal's.
fn yaw_information_change_step(fej: bool) -> f64 {
    let (mut ekf, mut rng, k) = fej_scenario(fej, false);
    let (v0, p0) = (ekf.velocity_w_mps(), ekf.position_w_m());
    ekf.update_segment(1, 3, gauss3(&mut rng) * 0.5, Vector3::repeat(1e-3), 0).unwrap();
    let i1 = info_current(&ekf, &yaw_direction(&ekf, &v0, &p0));
    drive(&mut ekf, &mut rng, k, 1);
    let i2 = info_current(&ekf, &yaw_direction(&ekf, &ekf.velocity_w_mps(), &ekf.position_w_m()));
    (i2 - i1) / i1
}

#[test]
fn ekf_first_estimate_jacobians_keep_global_yaw_unobservable() {
    // Information along the unobservable global-yaw direction can only come from linearisation
    // inconsistency. With FEJ an update adds none (H N = 0 for the direction the covariance
    // carries) and the next step maps that direction exactly onto the one at the new nominal.
    let (upd, step) = (yaw_information_change_update(true), yaw_information_change_step(true));
    assert!(upd.abs() < 1e-6 && step.abs() < 1e-6, "FEJ: yaw information changed by {upd:e} (update), {step:e} (step)");
    // Without FEJ the step after an update (linearised at the corrected nominal) does not map the
    // carried direction onto the new one: the filter's heading information changes (here by a few
    // percent per update), which over minutes makes yaw and gyro-z bias overconfident.
    let (upd_plain, step_plain) = (yaw_information_change_update(false), yaw_information_change_step(false));
    println!("relative yaw-information change without FEJ: update {upd_plain:e}, step {step_plain:e}");
    assert!(step_plain.abs() > 1e-3, "expected a yaw-information change without FEJ: {step_plain:e}");
}
