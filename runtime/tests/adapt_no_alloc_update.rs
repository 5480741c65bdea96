//! Zero Rust heap allocations in the adaptation update loop after initialisation: ingesting
//! windows, update rounds (mismatch scores, Top-M, train steps, guard evaluations, a rejected
//! round's restore), and atomic checkpoint writes. Counted by a global allocator wrapper over
//! every thread of the process but the harness's main one. (ONNX Runtime's own C++ allocations
//! go through libc malloc and are not counted here; see `ort_malloc_budget.rs` for those on the
//! inference path.)
#[path = "common/alloc_probe.rs"]
mod alloc_probe;

mod common;

use alloc_probe::{start_counting, stop_counting, Counting};

use mosaic_runtime::adapt::{CheckpointSink, GuardOutcome, Learner, LearnerConfig};
use mosaic_runtime::bundle::Bundle;
use mosaic_runtime::checkpoint::Checkpoint;

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn adapt_no_alloc_update_rounds_and_checkpoint_writes() {
    let rt = common::runtime(1);
    let bundle = Bundle::load(common::bundle_dir()).expect("bundle");
    let cfg = LearnerConfig {
        carrier: 0,
        capacity: 24,
        held_back: 4,
        held_back_every: 4,
        top_m: 16,
        lr: 1e-3,
        ..LearnerConfig::default()
    };
    let mut l = Learner::new(&rt, &bundle, cfg).expect("learner");
    let cache = common::fixture("train_step/cache");
    let target = common::fixture("train_step/target_vel");
    let dir = std::env::temp_dir().join(format!("mosaic-adapt-noalloc-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let path = dir.join("adapter.ckpt");
    let mut sink =
        CheckpointSink::new(&path, bundle.manifest.theta_len, "{\"source\":\"no-alloc test\"").expect("sink");
    // Warm-up: fill the buffer, one round and one write (ONNX Runtime's lazy set-up is init).
    let mut label = target.row(0).to_vec();
    for k in 0..16 {
        l.ingest(cache.row(k % 8), target.row(k % 8), k as i64, 0.5).expect("ingest");
    }
    l.round().expect("warm-up round");
    sink.write(&l).expect("warm-up write");

    start_counting();
    let mut kept = 0u32;
    let mut losses = [0f32; 6];
    for (r, loss) in losses.iter_mut().enumerate() {
        // New windows arrive between rounds (FIFO replacement once full).
        for k in 0..6 {
            label.copy_from_slice(target.row((r + k) % 8));
            label[0] += 0.01 * k as f32;
            l.ingest(cache.row((r + k) % 8), &label, (100 + 10 * r + k) as i64, 0.3).expect("ingest");
        }
        let rep = l.round().expect("round");
        *loss = rep.train_loss;
        if rep.guard.kept() {
            kept += 1;
            sink.write(&l).expect("checkpoint write");
        }
    }
    let allocs = stop_counting();
    assert!(losses.iter().all(|v| v.is_finite()), "{losses:?}");
    assert!(kept >= 1 && sink.writes() == u64::from(kept) + 1, "kept {kept}, writes {}", sink.writes());
    assert_eq!(l.buffer().train_len(), 24);
    assert_eq!(allocs, 0, "{allocs} heap allocations in 6 rounds (36 ingests, {kept} checkpoint writes)");

    // A rejected round (restore of the snapshot) is allocation-free as well.
    let mut wild = Learner::new(
        &rt,
        &bundle,
        LearnerConfig { lr: 50.0, held_back_every: 2, held_back: 8, ..LearnerConfig::default() },
    )
    .expect("learner");
    for k in 0..16 {
        wild.ingest(cache.row(k / 2), target.row(k / 2), k as i64, 0.5).expect("ingest");
    }
    wild.round().expect("warm-up");
    start_counting();
    let rep = wild.round().expect("round");
    let allocs = stop_counting();
    assert!(matches!(rep.guard, GuardOutcome::Rejected | GuardOutcome::RejectedNonFinite), "{rep:?}");
    assert_eq!(allocs, 0, "allocations in a round with guard {:?}", rep.guard);

    let ck = Checkpoint::load(&path, Some(bundle.manifest.theta_len)).expect("checkpoint loads");
    assert_eq!(ck.theta, l.theta());
    assert_eq!(ck.step, l.train_step().step());
    let _ = std::fs::remove_dir_all(&dir);
}
