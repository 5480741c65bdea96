//! Zero Rust heap allocations after initialisation with online adaptation running: the
//! inference thread (pipeline with adapter, reference samples, window capture, label
//! completion, theta swaps between windows) and the adaptation thread (ingest, update rounds,
//! publishing theta, atomic checkpoint writes) at the same time. Counted by a global allocator
//! wrapper over every thread of the process but the test harness's main one
//! (`common/alloc_probe.rs`).
#[path = "common/alloc_probe.rs"]
mod alloc_probe;

mod common;

use alloc_probe::{moving_sample, start_counting, stop_counting, Counting};
use std::time::{Duration, Instant};

use mosaic_runtime::adapt::{LearnerConfig, OnlineAdaptation, OnlineConfig, RefSample};
use mosaic_runtime::bundle::Bundle;
use mosaic_runtime::model::{ModelOptions, MosaicModel};
use mosaic_runtime::pipeline::{Pipeline, PipelineConfig};

#[global_allocator]
static GLOBAL: Counting = Counting;

/// A reference for sample `i`: world velocity of the circle and its heading.
fn reference(i: usize) -> RefSample {
    let t = i as f64 / 200.0;
    let yaw = if t < 2.0 { 0.0 } else { 0.2 * (t - 2.0) };
    let speed = if t < 2.0 { 0.0 } else { 0.6 };
    RefSample { t_ns: (i as i64) * 5_000_000, v_w_mps: [speed * yaw.cos(), speed * yaw.sin(), 0.0], yaw_rad: yaw }
}

#[test]
fn adapt_no_alloc_online_inference_and_adaptation_threads() {
    let rt = common::runtime(1);
    let bundle = Bundle::load(common::bundle_dir()).expect("bundle");
    let model = MosaicModel::new(&rt, &bundle, ModelOptions { adapter: true, theta: None }).expect("model");
    let mut p: Pipeline =
        Pipeline::new(Some(model), PipelineConfig { carrier: 0, ..PipelineConfig::default() }).expect("pipeline");
    let dir = std::env::temp_dir().join(format!("mosaic-adapt-noalloc-online-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let cfg = OnlineConfig {
        learner: LearnerConfig {
            carrier: 0,
            capacity: 64,
            held_back: 8,
            held_back_every: 4,
            top_m: 16,
            min_train_rows: 8,
            ..LearnerConfig::default()
        },
        slots: 16,
        checkpoint: Some(dir.join("adapter.ckpt")),
        resume: false,
        idle_sleep: Duration::from_millis(2),
        ..OnlineConfig::default()
    };
    let (adapt, mut feed) = OnlineAdaptation::start(&rt, &bundle, cfg).expect("start");
    let pace = Duration::from_micros(150);
    let mut i = 0usize;
    let step = |p: &mut Pipeline, feed: &mut mosaic_runtime::adapt::AdaptFeed, i: usize| {
        if i.is_multiple_of(10) {
            feed.push_reference(reference(i));
        }
        let _ = p.push(&moving_sample(i));
        feed.after_push(p).expect("feed")
    };
    // Warm-up: until two rounds ran and their theta reached the model.
    let t0 = Instant::now();
    while adapt.rounds_done() < 2 || feed.counters().theta_swaps < 2 {
        step(&mut p, &mut feed, i);
        i += 1;
        std::thread::sleep(pace);
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "warm-up did not finish: {:?}, rounds {}",
            feed.counters(),
            adapt.rounds_done()
        );
    }
    let rounds0 = adapt.rounds_done();
    let c0 = feed.counters();

    start_counting();
    let counted_from = i;
    let t1 = Instant::now();
    while (i - counted_from < 10_000
        || adapt.rounds_done() < rounds0 + 3
        || feed.counters().theta_swaps < c0.theta_swaps + 2)
        && t1.elapsed() < Duration::from_secs(120)
    {
        step(&mut p, &mut feed, i);
        i += 1;
        std::thread::sleep(pace);
    }
    let allocs = stop_counting();
    let c1 = feed.counters();
    let rounds = adapt.rounds_done() - rounds0;
    let summary = adapt.finish().expect("join");
    eprintln!(
        "counted {} samples: {} windows queued, {rounds} rounds, {} theta swaps, {allocs} allocations",
        i - counted_from,
        c1.windows_queued - c0.windows_queued,
        c1.theta_swaps - c0.theta_swaps
    );
    assert!(rounds >= 3, "only {rounds} rounds while counting");
    assert!(c1.theta_swaps >= c0.theta_swaps + 2, "theta swaps {c0:?} -> {c1:?}");
    assert!(
        c1.windows_queued > c0.windows_queued + 20,
        "windows queued {} -> {}",
        c0.windows_queued,
        c1.windows_queued
    );
    assert!(summary.checkpoint_writes >= 2, "{summary:?}");
    assert_eq!(summary.round_errors, 0, "{:?}", summary.last_error);
    assert_eq!(allocs, 0, "{allocs} heap allocations while both threads ran");
    let _ = std::fs::remove_dir_all(&dir);
}
