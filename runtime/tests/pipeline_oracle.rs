//! The pipeline with ground-truth velocities in place of the network ("oracle"): checks the
//! frames, segment timing and clone bookkeeping of the whole chain on a real recording. With
//! perfect segment velocities the filter must track the reference closely, far better than dead
//! reckoning through the same filter.

mod common;

use mosaic_runtime::ekf::ZuptConfig;
use mosaic_runtime::geometry::rz;
use mosaic_runtime::metrics::{self, TrajPoint};
use mosaic_runtime::pipeline::{Pipeline, PipelineConfig};
use mosaic_runtime::sequence::{InitMode, Sequence};

fn run(seq: &Sequence, oracle: bool) -> (metrics::Metrics, u64) {
    let gt = seq.gt.as_ref().expect("ground truth");
    let cfg = PipelineConfig {
        carrier: seq.carrier.unwrap_or(3),
        updates: oracle,
        external_velocity: oracle,
        // What these tests measure is the segment chain and the static start alone; on the foot
        // zero-velocity updates would also observe the tilt (tests/zero_velocity.rs).
        zero_velocity: ZuptConfig::off(),
        ..PipelineConfig::default()
    };
    let mut p: Pipeline = Pipeline::new(None, cfg).expect("pipeline");
    if let Some(state) = seq.initial_state() {
        p.init_at(&state).expect("init");
    }
    let mut imu_index_of_ring: Vec<usize> = Vec::new();
    let mut est = Vec::new();
    let mut gts = Vec::new();
    let mut vel = vec![0f32; p.window_len() * 3];
    let var = vec![0.01f32; p.window_len() * 3];
    // The filter's world frame differs from the reference's by a yaw (static initialisation
    // starts at yaw 0): GT velocities are rotated into the filter's world frame.
    let mut r_fw_gw = None;
    for (i, s) in seq.imu.iter().enumerate() {
        if let Some(pose) = p.push(s) {
            if r_fw_gw.is_none() {
                r_fw_gw = Some(rz(metrics::yaw(&pose.q_wb) - metrics::yaw(&gt[i].q_wb)));
            }
            imu_index_of_ring.push(i);
            est.push(TrajPoint { t_ns: pose.t_ns, p_w_m: pose.p_w_m, q_wb: pose.q_wb });
            gts.push(gt[i]);
        }
        if let Some(w) = p.pending_window() {
            // Ground-truth world velocity in the window's L0 frame (the filter's yaw at its start).
            let r_l0 = rz(w.psi0_rad).transpose() * r_fw_gw.unwrap_or_else(|| rz(0.0));
            for k in 0..w.len {
                let imu_i = imu_index_of_ring[(w.start_index as usize) + k];
                let v = r_l0 * gt[imu_i].v_w_mps;
                vel[3 * k..3 * k + 3].copy_from_slice(&[v.x as f32, v.y as f32, v.z as f32]);
            }
            p.apply_window(&vel, &var).expect("apply");
        }
    }
    (metrics::compute(&est, &gts, 200.0), p.counters().updates_accepted)
}

#[test]
fn pipeline_oracle_velocities_track_euroc_far_better_than_dead_reckoning() {
    let seq = Sequence::load(common::repo().join("data/eval/euroc_V1_01_easy"), None).expect("sequence");
    let (m, accepted) = run(&seq, true);
    let (dr, _) = run(&seq, false);
    eprintln!("oracle: {m:?} accepted {accepted}; dead reckoning: {dr:?}");
    assert!(accepted > 200, "nearly all of the ~226 segments accepted: {accepted}");
    assert!(m.ate_m < 0.01 * m.path_length_m, "oracle ATE {} m over {} m", m.ate_m, m.path_length_m);
    assert!(m.ate_m * 10.0 < dr.ate_m, "oracle {} vs dead reckoning {}", m.ate_m, dr.ate_m);
}

/// The foot-mounted walk is still for only its first half-second before the first step: the
/// static initialisation must catch it (a relaxed start from a walking second's mean specific
/// force tilts the filter, and even perfect velocities then gave 33 m ATE over 42 m).
#[test]
fn pipeline_oracle_velocities_track_the_foot_mounted_walk_from_its_short_still_start() {
    let seq = Sequence::load(common::repo().join("data/eval/gaitmap_walk_left"), None).expect("sequence");
    assert_eq!(seq.init, InitMode::Static);
    let (m, accepted) = run(&seq, true);
    eprintln!("oracle: {m:?} accepted {accepted}");
    assert!(accepted > 30, "most of the ~50 segments accepted: {accepted}");
    // Measured 6.2 m over 43.9 m; with a one-second static window, 98 m.
    assert!(m.ate_m < 0.25 * m.path_length_m, "oracle ATE {} m over {} m", m.ate_m, m.path_length_m);
}
