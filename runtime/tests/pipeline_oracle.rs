//! The pipeline with ground-truth velocities in place of the network ("oracle"): checks the
//! frames, segment timing and clone bookkeeping of the whole chain on a real recording. With
//! perfect segment velocities the filter must track the reference closely, far better than dead
//! reckoning through the same filter.

mod common;

use mosaic_runtime::ekf::ZuptConfig;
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
    let mut est = Vec::new();
    let mut gts = Vec::new();
    // Ground-truth world velocity in each window's L0 frame (the filter's yaw at its start).
    let mut feed = common::oracle::OracleFeed::new(&p, 1.0);
    for (i, s) in seq.imu.iter().enumerate() {
        if let Some(pose) = p.push(s) {
            feed.pose(i, &pose, gt);
            est.push(TrajPoint { t_ns: pose.t_ns, p_w_m: pose.p_w_m, q_wb: pose.q_wb });
            gts.push(gt[i]);
        }
        feed.apply_pending(&mut p, gt);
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
