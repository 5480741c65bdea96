//! The odometry frame of every pose (`PoseEstimate::p_o_m`, `q_ob`): where the world-frame pose
//! jumps at a correction (a window's segment update, a zero-velocity update), the odometry-frame
//! pose moves only by the sample's propagation; with no correction at all the two are the same;
//! and `Pipeline::odom_from_world` maps the one onto the other.

mod common;

use mosaic_runtime::ekf::ZuptConfig;
use mosaic_runtime::pipeline::{Pipeline, PipelineConfig, PoseEstimate};
use mosaic_runtime::sequence::Sequence;

/// Sample interval of the evaluation sequences, s.
const DT_S: f64 = 0.005;

/// Every pose of `seq` through the pipeline, with the reference's velocities scaled by
/// `velocity_scale` as the window velocities (so that the updates pull the filter off its own
/// dead reckoning and its pose jumps at them), and `odom_from_world` after each pose.
fn run(
    seq: &Sequence,
    updates: bool,
    zero_velocity: bool,
    velocity_scale: f64,
) -> Vec<(PoseEstimate, nalgebra::Isometry3<f64>)> {
    let gt = seq.gt.as_ref().expect("ground truth");
    let cfg = PipelineConfig {
        carrier: seq.carrier.unwrap_or(3),
        updates,
        external_velocity: true,
        zero_velocity: if zero_velocity { PipelineConfig::default().zero_velocity } else { ZuptConfig::off() },
        ..PipelineConfig::default()
    };
    let mut p: Pipeline = Pipeline::new(None, cfg).expect("pipeline");
    let mut out = Vec::new();
    let mut feed = common::oracle::OracleFeed::new(&p, velocity_scale);
    for (i, s) in seq.imu.iter().enumerate() {
        if let Some(pose) = p.push(s) {
            feed.pose(i, &pose, gt);
            out.push((pose, p.odom_from_world()));
        }
        feed.apply_pending(&mut p, gt);
    }
    assert!(out.len() > 1000, "{} poses", out.len());
    out
}

/// [`common::odometry_steps::largest_steps`] of these poses.
fn steps(poses: &[(PoseEstimate, nalgebra::Isometry3<f64>)]) -> (f64, f64, f64) {
    let points: Vec<_> = poses.iter().map(|(p, _)| (p.p_w_m, p.p_o_m, p.v_o_mps.norm())).collect();
    common::odometry_steps::largest_steps(&points, DT_S)
}

/// The odometry pose is the world pose through `odom_from_world`, at every sample.
fn assert_mapped(poses: &[(PoseEstimate, nalgebra::Isometry3<f64>)], what: &str) {
    for (k, (p, t)) in poses.iter().enumerate() {
        let p_o = t.transform_point(&nalgebra::Point3::from(p.p_w_m)).coords;
        assert!((p_o - p.p_o_m).norm() < 1e-9, "{what}: pose {k}: {p_o} against {}", p.p_o_m);
        assert!((t.rotation * p.q_wb).angle_to(&p.q_ob) < 1e-9, "{what}: pose {k}");
        assert!((t.rotation * p.v_w_mps - p.v_o_mps).norm() < 1e-9, "{what}: pose {k}");
    }
}

#[test]
fn odometry_frame_is_the_world_frame_while_nothing_corrects_the_pose() {
    let seq = Sequence::load(common::repo().join("data/eval/euroc_V1_01_easy"), None).expect("sequence");
    let poses = run(&seq, false, false, 1.0);
    for (k, (p, t)) in poses.iter().enumerate() {
        assert_eq!(*t, nalgebra::Isometry3::identity(), "pose {k}");
        assert_eq!((p.p_o_m, p.q_ob, p.v_o_mps), (p.p_w_m, p.q_wb, p.v_w_mps), "pose {k}");
    }
}

/// Segment updates with velocities read at 0.6 of the true speed pull the filter's pose by
/// centimetres at each update; in the odometry frame no step is more than the sample's motion.
#[test]
fn odometry_pose_does_not_jump_at_segment_updates() {
    let seq = Sequence::load(common::repo().join("data/eval/euroc_V1_01_easy"), None).expect("sequence");
    let poses = run(&seq, true, false, 0.6);
    // The odometry frame changes at each window's updates (two segments a window).
    let changes = poses.windows(2).filter(|w| w[0].1 != w[1].1).count();
    assert!(changes > 100, "the odometry frame changed {changes} times");
    let (world, odom, unexplained) = steps(&poses);
    eprintln!("largest step: world {world:.4} m, odometry {odom:.4} m, unexplained {unexplained:.5} m");
    assert!(world > 0.05, "the world-frame pose should jump at the updates: largest step {world} m");
    assert!(unexplained <= 0.0, "an odometry step {unexplained} m beyond the sample's motion");
    assert_mapped(&poses, "segment updates");
    // The frames part: the corrections add up (a heading and a position offset).
    let last = poses.last().map(|(_, t)| *t).expect("poses");
    assert!(last.translation.vector.norm() > 0.1, "{last}");
}

/// Zero-velocity updates correct the pose within the sample on the foot-mounted walk (a still
/// foot every step); the odometry pose steps only by the motion there too.
#[test]
fn odometry_pose_does_not_jump_at_zero_velocity_updates() {
    let seq = Sequence::load(common::repo().join("data/eval/gaitmap_walk_left"), None).expect("sequence");
    let poses = run(&seq, false, true, 1.0);
    let (world, odom, unexplained) = steps(&poses);
    eprintln!("largest step: world {world:.4} m, odometry {odom:.4} m, unexplained {unexplained:.5} m");
    assert!(world > 0.02, "the world-frame pose should jump at the zero-velocity updates: {world} m");
    assert!(unexplained <= 0.0, "an odometry step {unexplained} m beyond the sample's motion");
    assert_mapped(&poses, "zero-velocity updates");
    // The attitude is continuous as well: no step beyond the foot's rotation over one interval
    // (its rate peaks near 10 rad/s).
    let widest = poses.windows(2).map(|w| w[0].0.q_ob.angle_to(&w[1].0.q_ob)).fold(0.0, f64::max);
    assert!(widest < 12.0 * DT_S, "an odometry attitude step of {widest} rad");
}
