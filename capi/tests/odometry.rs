//! `mosaic_pipeline_odom_from_world` through the C interface: applied to each pose pushed, it
//! gives a pose that steps only by the sample's motion, while the world-frame pose jumps at the
//! network's updates; inline and with the network on its own thread (whose results are applied
//! between pushes). A null argument is an error.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

#[path = "../../runtime/tests/common/odometry_steps.rs"]
mod odometry_steps;

use std::path::Path;

use nalgebra::{Isometry3, Point3, Quaternion, Translation3, UnitQuaternion, Vector3};

fn odom_from_world(p: &mosaic_edge::MosaicPipeline) -> Isometry3<f64> {
    let (mut t, mut q) = ([0.0f64; 3], [0.0f64; 4]);
    // SAFETY: a pipeline from `open`, three and four doubles.
    let r = unsafe { mosaic_edge::mosaic_pipeline_odom_from_world(p, t.as_mut_ptr(), q.as_mut_ptr()) };
    assert_eq!(r, 0);
    let q = Quaternion::new(q[0], q[1], q[2], q[3]);
    assert!((q.norm() - 1.0).abs() < 1e-9, "{q}");
    Isometry3::from_parts(Translation3::new(t[0], t[1], t[2]), UnitQuaternion::new_unchecked(q))
}

#[test]
fn c_odometry_frame_follows_the_pose_without_its_jumps() {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let bundle = repo.join("models/mosaic-v1");
    let euroc = mosaic_runtime::sequence::Sequence::load(repo.join("data/eval/euroc_V1_01_easy"), None).unwrap();
    for thread in [false, true] {
        let flags = if thread { mosaic_edge::MOSAIC_INFERENCE_THREAD } else { 0 };
        let options = mosaic_edge::Options { flags, ..mosaic_edge::Options::new(bundle.to_str().unwrap(), "drone") };
        let mut p = mosaic_edge::open(&options).expect("pipeline");
        assert_eq!(odom_from_world(&p), Isometry3::identity(), "before any pose");
        let mut pose = mosaic_edge::MosaicPose::default();
        let mut points: Vec<odometry_steps::OdomPoint> = Vec::new();
        for s in &euroc.imu[..12_000] {
            let (a, w) = (s.acc(), s.gyro());
            // SAFETY: a pipeline from `open`, three doubles each, one pose.
            let r = unsafe { mosaic_edge::mosaic_pipeline_push(&mut p, s.t_ns, a.as_ptr(), w.as_ptr(), &mut pose) };
            if thread {
                // A few times real time, so that results come back within a few pushes.
                std::thread::sleep(std::time::Duration::from_micros(500));
            }
            if r != mosaic_edge::MOSAIC_POSE {
                continue;
            }
            let t = odom_from_world(&p);
            let p_w = Vector3::from(pose.p_w_m);
            let p_o = t.transform_point(&Point3::from(p_w)).coords;
            points.push((p_w, p_o, (t.rotation * Vector3::from(pose.v_w_mps)).norm()));
        }
        let poses = points.len();
        let (world_max, _, unexplained_max) = odometry_steps::largest_steps(&points, 0.005);
        eprintln!("inference thread {thread}: {poses} poses, largest world step {world_max:.3} m, odometry beyond the motion {unexplained_max:.5} m");
        assert!(poses > 11_000, "{poses} poses");
        assert!(world_max > 0.05, "the world-frame pose should jump at the updates: {world_max} m");
        assert!(unexplained_max <= 0.0, "an odometry step {unexplained_max} m beyond the sample's motion");
        assert_ne!(odom_from_world(&p), Isometry3::identity(), "corrected, so no longer the world frame");
    }
    let (mut t, mut q) = ([0.0f64; 3], [0.0f64; 4]);
    // SAFETY: a null pipeline is an argument error, not a dereference.
    let r = unsafe { mosaic_edge::mosaic_pipeline_odom_from_world(std::ptr::null(), t.as_mut_ptr(), q.as_mut_ptr()) };
    assert_eq!(r, mosaic_edge::MOSAIC_ERROR);
}
