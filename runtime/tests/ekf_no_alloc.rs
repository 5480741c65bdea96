//! The filter allocates only in `Ekf::new`: a counting global allocator watches a run of
//! propagation, cloning, marginalisation, accepted / gated / invalid updates, error paths, health
//! checks, a fault with covariance reset, re-initialisation and static initialisation.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

#[path = "common/thread_alloc.rs"]
mod thread_alloc;

use mosaic_runtime::ekf::{Ekf, EkfConfig, EkfError, StaticInit, UpdateOutcome};
use nalgebra::{UnitQuaternion, Vector3};
use thread_alloc::{counted, ThreadCounting};

#[global_allocator]
static GLOBAL: ThreadCounting = ThreadCounting;

/// Deterministic pseudo-noise without an allocating RNG.
fn wobble(k: i64, a: f64) -> f64 {
    ((k as f64) * a).sin()
}

const DT_NS: i64 = 5_000_000;

fn scenario<const N: usize>(ekf: &mut Ekf<N>, dense: &mut [f64]) -> (u64, u64, u64) {
    let q = UnitQuaternion::from_euler_angles(0.05, -0.03, 1.0);
    ekf.init_from_state(0, q, Vector3::new(1.0, 0.5, 0.0), Vector3::zeros(), Vector3::zeros(), Vector3::zeros())
        .unwrap();
    let mut tag = 0u64;
    let mut marginalised = 0;
    for k in 0..6000i64 {
        let acc = Vector3::new(0.2 * wobble(k, 0.01), 0.1 * wobble(k, 0.013), 9.81 + 0.05 * wobble(k, 0.7));
        let gyro = Vector3::new(0.02 * wobble(k, 0.02), -0.01 * wobble(k, 0.03), 0.1 * wobble(k, 0.005));
        ekf.propagate(k * DT_NS, acc, gyro).unwrap();
        if k % 100 == 0 {
            if ekf.clone_pose(tag).unwrap().is_some() {
                marginalised += 1;
            }
            if tag > 0 {
                // A measurement consistent with the filter's own clones (in L_i, via the L0
                // helper with psi0 = clone yaw), with an outlier every 7th segment.
                let (ci, cj) = (ekf.clone_of(tag - 1).unwrap(), ekf.clone_of(tag).unwrap());
                let psi_i = ekf.clone_yaw_rad(tag - 1).unwrap();
                let v_w = (cj.p_w_m - ci.p_w_m) / ((cj.t_ns - ci.t_ns) as f64 * 1e-9);
                let v_l0 = mosaic_runtime::geometry::rz(psi_i).transpose() * v_w;
                let (z, var) = ekf.l0_to_clone_frame(tag - 1, &v_l0, &Vector3::repeat(1e-3), psi_i).unwrap();
                let z = if tag.is_multiple_of(7) { z + Vector3::new(5.0, 0.0, 0.0) } else { z };
                let out = ekf.update_segment(tag - 1, tag, z, var, (tag % 4) as usize).unwrap();
                assert!(!matches!(out, UpdateOutcome::RejectedInvalid));
                // Invalid values and misuse on the same path.
                let bad = ekf.update_segment(tag - 1, tag, Vector3::new(f64::NAN, 0.0, 0.0), var, 0).unwrap();
                assert_eq!(bad, UpdateOutcome::RejectedInvalid);
                assert_eq!(
                    ekf.update_segment(tag, tag + 100, z, var, 0),
                    Err(EkfError::UnknownClone { tag: tag + 100 })
                );
            }
            tag += 1;
        }
        if k % 500 == 250 {
            // A zero-velocity update (gated: the scenario moves, so some are rejected).
            let _ = ekf.update_zero_velocity(0.5, 16.27).unwrap();
        }
        if k % 1000 == 999 {
            ekf.check_health().unwrap();
            let _ = ekf.write_dense_covariance(dense).unwrap();
            let _ = ekf.propagate(k * DT_NS - 1, acc, gyro); // rejected: time went backwards
        }
    }
    let c = ekf.counters();
    assert_eq!(c.zero_velocity_accepted + c.zero_velocity_rejected, 12, "zero-velocity updates: {c:?}");
    (c.accepted, c.rejected_gate, marginalised)
}

#[test]
fn ekf_no_alloc_after_init() {
    // new() is where every allocation happens (this also proves the counter sees them).
    let (made, allocs_new) = counted(|| Ekf::<8>::new(EkfConfig::default()));
    let mut ekf = made.unwrap();
    assert!(allocs_new > 0, "the counting allocator did not see Ekf::new allocate");
    let mut dense = vec![0.0; Ekf::<8>::MAX_DIM * Ekf::<8>::MAX_DIM];

    let ((accepted, gated, marginalised), allocs) = counted(|| scenario(&mut ekf, &mut dense));
    assert_eq!(allocs, 0, "the filter allocated {allocs} times after initialisation");
    assert!(
        accepted > 40 && gated > 3 && marginalised > 40,
        "scenario too weak: {accepted} accepted, {gated} gated, {marginalised} marginalised"
    );

    // A fault with covariance reset, then re-initialisation and a static initialisation.
    let mut tight = Ekf::<4>::new(EkfConfig { max_variance: 1.2, ..EkfConfig::default() }).unwrap();
    let mut still = StaticInit::<200>::new(0.05, 0.01, 0.2);
    let (faults, allocs) = counted(|| {
        let mut faults = 0;
        tight
            .init_from_state(
                0,
                UnitQuaternion::identity(),
                Vector3::zeros(),
                Vector3::zeros(),
                Vector3::zeros(),
                Vector3::zeros(),
            )
            .unwrap();
        for k in 0..4000i64 {
            if let Err(EkfError::Fault(_)) = tight.propagate(k * DT_NS, Vector3::new(0.0, 0.0, 9.81), Vector3::zeros())
            {
                faults += 1;
            }
        }
        let _ = tight.events().count();
        for k in 0..300i64 {
            still
                .push(k * DT_NS, &Vector3::new(0.01 * wobble(k, 1.3), 0.0, 9.81), &Vector3::new(0.001, 0.0, 0.002))
                .unwrap();
        }
        let est = still.estimate(9.81).unwrap();
        tight.init_static(&est).unwrap();
        tight.propagate(est.t_ns + DT_NS, Vector3::new(0.0, 0.0, 9.81), Vector3::zeros()).unwrap();
        faults
    });
    assert_eq!(allocs, 0, "fault handling or initialisation allocated {allocs} times");
    assert!(faults >= 1, "the tight variance limit never tripped");
}
