//! Pushing samples through the C interface allocates nothing once the pipeline runs: EuRoC
//! V1_01's first 60 s (42 windows of network inference after the warm-up), counted by a global
//! allocator on the pushing thread, and an error return (a null argument) counted apart.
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
    let rows: Vec<(i64, [f64; 6])> = std::fs::read_to_string(repo.join("data/eval/euroc_V1_01_easy/imu.csv"))
        .unwrap()
        .lines()
        .skip(1)
        .take(12_000)
        .map(|l| {
            let v: Vec<&str> = l.split(',').collect();
            let mut x = [0.0; 6];
            for (k, s) in v[1..7].iter().enumerate() {
                x[k] = s.parse().unwrap();
            }
            (v[0].parse().unwrap(), x)
        })
        .collect();
    let mut p = mosaic_edge::open(bundle.to_str().unwrap(), "drone", 0.0, None).expect("pipeline");
    let mut pose = mosaic_edge::MosaicPose::default();
    let mut push = |p: &mut mosaic_edge::MosaicPipeline, (t, x): &(i64, [f64; 6])| {
        // SAFETY: a pipeline from `open`, three doubles each, one pose.
        unsafe { mosaic_edge::mosaic_pipeline_push(p, *t, x[..3].as_ptr(), x[3..].as_ptr(), &mut pose) }
    };
    // Warm-up: the static initialisation and the first windows (ONNX Runtime's lazy set-up).
    let warm = 1500;
    for r in &rows[..warm] {
        assert_ne!(push(&mut p, r), mosaic_edge::MOSAIC_ERROR);
    }
    let windows_before: u64 = serde_json::from_str::<serde_json::Value>(&mosaic_edge::status_json(&p)).unwrap()
        ["counters"]["windows"]
        .as_u64()
        .unwrap();
    assert!(windows_before >= 1, "the warm-up ran a window");
    let (poses, allocs) =
        counted(|| rows[warm..].iter().filter(|r| push(&mut p, r) == mosaic_edge::MOSAIC_POSE).count());
    let status: serde_json::Value = serde_json::from_str(&mosaic_edge::status_json(&p)).unwrap();
    let windows = status["counters"]["windows"].as_u64().unwrap() - windows_before;
    assert_eq!(poses, rows.len() - warm, "{status}");
    eprintln!("{poses} pushes, {windows} windows, {allocs} allocations");
    assert!(windows >= 40, "{windows} windows in the counted stretch: {status}");
    assert_eq!(allocs, 0, "{allocs} allocations over {poses} pushes and {windows} windows");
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
