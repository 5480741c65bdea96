//! Pushing samples through the C interface allocates nothing once the pipeline runs: EuRoC
//! V1_01's first 60 s (after a 15 s warm-up, 36 windows of network inference), and the same
//! samples as a 400 Hz IMU through the resampler, and with the network on its own thread, counted
//! by a global allocator on the pushing thread, each push followed by a read of the last window
//! and of the odometry frame's transform,
//! and with online adaptation (references pushed at 20 Hz, rounds and theta swaps during the
//! counted stretch), inline and with the network on its own thread; an error return (a null
//! argument) is counted apart.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

#[path = "../../runtime/tests/common/thread_alloc.rs"]
mod thread_alloc;

use std::path::Path;

use thread_alloc::{counted, ThreadCounting};

#[global_allocator]
static GLOBAL: ThreadCounting = ThreadCounting;

#[test]
fn c_push_allocates_nothing_after_the_first_window() {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let bundle = repo.join("models/mosaic-v1");
    let euroc = mosaic_runtime::sequence::Sequence::load(repo.join("data/eval/euroc_V1_01_easy"), None).unwrap();
    let rows: Vec<(i64, [f64; 6])> = euroc.imu[..12_000]
        .iter()
        .map(|s| {
            let (a, w) = (s.acc(), s.gyro());
            (s.t_ns, [a[0], a[1], a[2], w[0], w[1], w[2]])
        })
        .collect();
    let bundle = bundle.to_str().unwrap();
    // At the model's rate; then the same samples as a 400 Hz IMU through the resampler, whose
    // every other push gives no pose.
    let at_400: Vec<(i64, [f64; 6])> = rows.iter().map(|&(t, x)| (rows[0].0 + (t - rows[0].0) / 2, x)).collect();
    // Reference velocity and yaw (world frame) at every tenth sample, from the ground truth, for
    // online adaptation.
    let references: Vec<(i64, [f64; 3], f64)> = euroc
        .gt
        .as_ref()
        .unwrap()
        .iter()
        .map(|g| (g.t_ns, g.v_w_mps.into(), mosaic_runtime::geometry::yaw_of_quat(&g.q_wb)))
        .collect();
    let checkpoint = std::env::temp_dir().join(format!("mosaic-capi-alloc-{}.ckpt", std::process::id()));
    let _ = std::fs::remove_file(&checkpoint);
    // And with the network on its own thread (its allocations are that thread's; the pushing
    // thread hands windows over and applies results), and with online adaptation (the pushing
    // thread captures and labels windows, pushes references and swaps kept adapters in; the
    // adaptation thread's training allocations are its own).
    for (rate, rows, poses_per_push, thread, online) in [
        (0.0, &rows, 1.0, false, false),
        (400.0, &at_400, 0.5, false, false),
        (0.0, &rows, 1.0, true, false),
        (0.0, &rows, 1.0, false, true),
        (0.0, &rows, 1.0, true, true),
    ] {
        let flags = if thread { mosaic_edge::MOSAIC_INFERENCE_THREAD } else { 0 };
        let options = mosaic_edge::Options {
            imu_rate_hz: rate,
            flags,
            adapt_checkpoint: online.then(|| checkpoint.clone()),
            // Back to back, so that rounds (and theta swaps) fall in the counted stretch.
            adapt_round_interval_s: 0.0,
            ..mosaic_edge::Options::new(bundle, "drone")
        };
        let mut p = mosaic_edge::open(&options).expect("pipeline");
        let mut pose = mosaic_edge::MosaicPose::default();
        let mut next_ref = 0usize;
        let mut push = |p: &mut mosaic_edge::MosaicPipeline, (t, x): &(i64, [f64; 6])| {
            while online && next_ref < references.len() && references[next_ref].0 <= *t {
                let (t_ref, v, yaw) = references[next_ref];
                next_ref += 10;
                // SAFETY: a pipeline from `open`, three doubles.
                let k = unsafe { mosaic_edge::mosaic_pipeline_push_reference(p, t_ref, v.as_ptr(), yaw) };
                assert_eq!(k, mosaic_edge::MOSAIC_REFERENCE_KEPT);
            }
            if thread || online {
                // 10x real time, so that the inference thread keeps up (a result is applied a
                // few pushes after its window).
                std::thread::sleep(std::time::Duration::from_micros(500));
            }
            // SAFETY: a pipeline from `open`, three doubles each, one pose.
            unsafe { mosaic_edge::mosaic_pipeline_push(p, *t, x[..3].as_ptr(), x[3..].as_ptr(), &mut pose) }
        };
        // Warm-up: the static initialisation and the first windows (ONNX Runtime's lazy set-up).
        let warm = 3000;
        for r in &rows[..warm] {
            assert_ne!(push(&mut p, r), mosaic_edge::MOSAIC_ERROR);
        }
        // Windows run: by the network inline, or applied from the inference thread.
        let windows_of = |p: &mosaic_edge::MosaicPipeline| {
            let status: serde_json::Value = serde_json::from_str(&mosaic_edge::status_json(p)).unwrap();
            match status["inference_worker"]["applied"].as_u64() {
                Some(applied) => applied,
                None => status["counters"]["windows"].as_u64().unwrap(),
            }
        };
        let windows_before = windows_of(&p);
        assert!(windows_before >= 1, "the warm-up ran a window");
        // Every push, and the last window read after each (a monitor of the router's mismatch).
        let mut window = mosaic_edge::MosaicWindow::default();
        let (poses, allocs) = counted(|| {
            rows[warm..]
                .iter()
                .filter(|r| {
                    let r = push(&mut p, r);
                    // SAFETY: a pipeline from `open`, one window.
                    let w = unsafe { mosaic_edge::mosaic_pipeline_last_window(&p, &mut window) };
                    assert_eq!(w, mosaic_edge::MOSAIC_WINDOW);
                    // And the odometry frame's transform (a controller following both frames).
                    let (mut t_m, mut q) = ([0.0f64; 3], [0.0f64; 4]);
                    // SAFETY: a pipeline from `open`, three and four doubles.
                    let o =
                        unsafe { mosaic_edge::mosaic_pipeline_odom_from_world(&p, t_m.as_mut_ptr(), q.as_mut_ptr()) };
                    assert_eq!(o, 0);
                    r == mosaic_edge::MOSAIC_POSE
                })
                .count()
        });
        let windows = windows_of(&p) - windows_before;
        let pushes = rows.len() - warm;
        let status: serde_json::Value = serde_json::from_str(&mosaic_edge::status_json(&p)).unwrap();
        let adaptation = &status["adaptation"];
        eprintln!(
            "at {rate} Hz (inference thread: {thread}, online adaptation: {online}): {pushes} pushes, {poses} poses, \
             {windows} windows, {allocs} allocations; adaptation {adaptation}"
        );
        if online {
            let feed = &adaptation["feed"];
            assert!(
                feed["windows_queued"].as_u64().unwrap() >= 30 && adaptation["rounds"].as_u64().unwrap() >= 1,
                "{adaptation}"
            );
        }
        assert!((poses as f64 - pushes as f64 * poses_per_push).abs() <= 1.0, "{poses} poses of {pushes} pushes");
        assert!(windows as f64 >= 34.0 * poses_per_push, "{windows} windows in the counted stretch");
        assert_eq!(allocs, 0, "{allocs} allocations over {pushes} pushes and {windows} windows at {rate} Hz");
    }
    let _ = std::fs::remove_file(&checkpoint);
    let mut pose = mosaic_edge::MosaicPose::default();
    // The counter works: an error return writes its message (one allocation at least).
    let (r, error_allocs) = counted(|| {
        // SAFETY: a null pipeline is an argument error, not a dereference.
        unsafe {
            mosaic_edge::mosaic_pipeline_push(std::ptr::null_mut(), 0, [0.0; 3].as_ptr(), [0.0; 3].as_ptr(), &mut pose)
        }
    });
    assert_eq!(r, mosaic_edge::MOSAIC_ERROR);
    assert!(error_allocs > 0, "the allocation counter saw nothing");
}
