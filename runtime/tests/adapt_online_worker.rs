//! Online adaptation with the network on the inference worker thread, as deployed
//! ([`InferenceWorker::with_cache_capture`], [`AdaptFeed::after_worker_apply`]): the worker hands
//! each window's adapter cache row back with its result, the feed labels and queues it, and kept
//! adapters go into the worker's model through its theta mailbox.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use std::time::{Duration, Instant};

use mosaic_runtime::adapt::{
    reference_from_gt, rng::SplitMix, AdaptFeed, DomainShift, LearnerConfig, OnlineAdaptation, OnlineConfig,
    ReferenceNoise,
};
use mosaic_runtime::bundle::Bundle;
use mosaic_runtime::inference_worker::{InferenceWorker, Submit};
use mosaic_runtime::model::{ModelOptions, MosaicModel};
use mosaic_runtime::onnx::OrtRuntime;
use mosaic_runtime::pipeline::{Pipeline, PipelineConfig};
use mosaic_runtime::sequence::Sequence;

fn config(bundle: &Bundle, carrier: usize, external: bool) -> PipelineConfig {
    let w = bundle.manifest.window;
    PipelineConfig {
        carrier,
        external_velocity: external,
        window_without_model: (w, w / 2),
        ..PipelineConfig::default()
    }
    .with_bundle_calibration(bundle)
}

fn model(rt: &OrtRuntime, bundle: &Bundle) -> MosaicModel {
    MosaicModel::new(rt, bundle, ModelOptions { adapter: true, theta: None }).expect("model")
}

/// Where the network runs.
enum Net {
    Inline,
    /// On the worker; `wait`: each result applied at its window's due sample (deterministic).
    Worker {
        worker: Box<InferenceWorker>,
        wait: bool,
    },
}

/// Streams `samples` of `seq` through a pipeline and `feed`, references from the ground truth
/// at 50 Hz arriving 0.1 s late.
fn stream(p: &mut Pipeline, net: &mut Net, feed: &mut AdaptFeed, seq: &Sequence, samples: std::ops::Range<usize>) {
    let gt = seq.gt.as_ref().expect("ground truth");
    let noise = ReferenceNoise { velocity_sigma_mps: 0.0, yaw_sigma_rad: 0.0 };
    let mut rng = SplitMix::new(1);
    let lag = 20;
    for i in samples {
        if i >= lag && (i - lag) % 4 == 0 {
            feed.push_reference(reference_from_gt(&gt[i - lag], &noise, &mut rng));
        }
        match net {
            Net::Inline => {
                p.push(&seq.imu[i]);
                feed.after_push(p).expect("feed");
            }
            Net::Worker { worker, wait } => {
                worker.poll_apply(p).expect("apply");
                feed.after_worker_apply(p, worker).expect("feed");
                p.push(&seq.imu[i]);
                if worker.submit(p) == Submit::Submitted && *wait {
                    worker.wait_idle();
                    assert!(worker.poll_apply(p).expect("apply").is_some(), "applied at its due sample {i}");
                    feed.after_worker_apply(p, worker).expect("feed");
                }
            }
        }
    }
}

fn wait_for(what: &str, limit: Duration, mut done: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !done() {
        assert!(t0.elapsed() < limit, "{what}: not within {limit:?}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// With each result applied at its due sample, the worker's feed buffers exactly what the
/// inline feed buffers: the same windows, with bit-identical cache rows, labels and times.
#[test]
fn the_worker_feed_buffers_the_inline_feeds_windows_bit_for_bit() {
    let rt = common::runtime(1);
    let bundle = Bundle::load(common::bundle_dir()).expect("bundle");
    let seq = Sequence::load(common::repo().join("data/eval/euroc_V1_01_easy"), None).expect("sequence");
    let n = 8000.min(seq.imu.len());
    // No round: the learner is never ready, so the buffers hold every window as it came.
    let cfg = OnlineConfig {
        learner: LearnerConfig { carrier: 3, min_train_rows: 10_000, ..LearnerConfig::default() },
        slots: 64,
        ..OnlineConfig::default()
    };
    let mut buffers = Vec::new();
    for worker in [false, true] {
        let (adapt, mut feed) = OnlineAdaptation::start(&rt, &bundle, cfg.clone()).expect("start");
        let (mut p, mut net) = if worker {
            let w = InferenceWorker::with_cache_capture(model(&rt, &bundle), || Ok(())).expect("worker");
            (
                Pipeline::new(None, config(&bundle, 3, true)).expect("pipeline"),
                Net::Worker { worker: Box::new(w), wait: true },
            )
        } else {
            (Pipeline::new(Some(model(&rt, &bundle)), config(&bundle, 3, false)).expect("pipeline"), Net::Inline)
        };
        stream(&mut p, &mut net, &mut feed, &seq, 0..n);
        let c = feed.counters();
        assert!(c.windows_queued >= 25, "{c:?}");
        wait_for("ingesting every queued window", Duration::from_secs(60), || adapt.ingested() == c.windows_queued);
        let summary = adapt.finish().expect("finish");
        assert_eq!(summary.rounds, 0);
        buffers.push((c, summary.learner, p.counters().windows));
    }
    let ((ci, li, wi), (cw, lw, ww)) = (&buffers[0], &buffers[1]);
    eprintln!("inline {ci:?}\nworker {cw:?}");
    assert_eq!(wi, ww, "windows");
    assert_eq!((ci.windows_seen, ci.windows_queued), (cw.windows_seen, cw.windows_queued));
    let (bi, bw) = (li.buffer(), lw.buffer());
    assert_eq!((bi.train_len(), bi.held_ids()), (bw.train_len(), bw.held_ids()));
    let mut rows = 0;
    for id in (0..bi.train_len()).chain(bi.held_ids()) {
        let ((cache_i, label_i, meta_i), (cache_w, label_w, meta_w)) =
            (bi.row(id).expect("row"), bw.row(id).expect("row"));
        assert_eq!(meta_i.t_end_ns, meta_w.t_end_ns, "row {id}: window time");
        assert!(cache_i.iter().zip(cache_w).all(|(a, b)| a.to_bits() == b.to_bits()), "row {id}: cache row differs");
        assert!(label_i.iter().zip(label_w).all(|(a, b)| a.to_bits() == b.to_bits()), "row {id}: labels differ");
        rows += 1;
    }
    assert_eq!(rows as u64, ci.windows_queued);
}

/// On a flight the base model has not seen (a remounted, vibrating, noisier IMU), a kept adapter
/// reaches the worker's model: the feed offers it and the worker swaps it in before its next
/// window (both count it).
#[test]
fn a_kept_adapter_reaches_the_workers_model() {
    let rt = common::runtime(1);
    let bundle = Bundle::load(common::bundle_dir()).expect("bundle");
    let base = Sequence::load(common::repo().join("data/eval/sim_drone_eval"), None).expect("sequence");
    let seq = DomainShift::demo().apply(&base);
    let cfg = OnlineConfig {
        learner: LearnerConfig { carrier: 3, ..LearnerConfig::default() },
        slots: 64,
        max_rounds: Some(8),
        ..OnlineConfig::default()
    };
    let (adapt, mut feed) = OnlineAdaptation::start(&rt, &bundle, cfg).expect("start");
    let w = InferenceWorker::with_cache_capture(model(&rt, &bundle), || Ok(())).expect("worker");
    let mut p: Pipeline = Pipeline::new(None, config(&bundle, 3, true)).expect("pipeline");
    let mut net = Net::Worker { worker: Box::new(w), wait: true };
    let half = seq.imu.len() / 2;
    stream(&mut p, &mut net, &mut feed, &seq, 0..half);
    // The initial adapter (version 0) went to the worker at the first window.
    assert_eq!(feed.counters().theta_swaps, 1, "{:?}", feed.counters());
    // Rounds train on what the first half gave; wait for one that is kept.
    wait_for("a kept round", Duration::from_secs(240), || {
        adapt.reports().iter().any(|r| r.guard.kept()) || !adapt.is_running()
    });
    assert!(
        adapt.reports().iter().any(|r| r.guard.kept()),
        "no round kept: {:?} {:?}",
        adapt.reports(),
        feed.counters()
    );
    stream(&mut p, &mut net, &mut feed, &seq, half..seq.imu.len());
    let Net::Worker { worker, .. } = &mut net else { unreachable!() };
    worker.finish();
    let (c, wc) = (feed.counters(), worker.counters());
    eprintln!("feed {c:?}\nworker {wc:?}");
    // The initial adapter and at least one kept since, each offered by the feed and swapped in
    // by the worker.
    // (A theta offered after the last window is not swapped in: the worker swaps before a window.)
    let swapped = 2..=c.theta_swaps;
    assert!(swapped.contains(&wc.theta_swaps) && wc.theta_errors == 0, "feed {c:?}, worker {wc:?}");
    assert!(c.windows_seen >= 20 && c.windows_queued + 2 >= c.windows_seen, "{c:?}");
    assert_eq!(c.capture_errors + c.dropped_no_slot, 0, "{c:?}");
    let summary = adapt.finish().expect("finish");
    assert_eq!(summary.round_errors, 0, "{:?}", summary.last_error);
}
