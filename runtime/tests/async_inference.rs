//! Window inference on an [`InferenceWorker`] thread (pipeline in external-velocity mode) against
//! the synchronous pipeline: bit-for-bit equivalence when each result is applied at the due
//! sample, a free-running replay as the real-time loop runs it, zero Rust heap allocations on
//! both sides after warm-up, and the errors of `fill_pending_window_l0`.
//!
//! The tests share one counting global allocator, so they take [`SERIAL`] to keep other tests'
//! allocations out of the counted span.
#[path = "common/alloc_probe.rs"]
mod alloc_probe;

mod common;

use std::sync::Mutex;
use std::time::Duration;

use alloc_probe::{moving_sample, start_counting, stop_counting, Counting};
use mosaic_runtime::bundle::Bundle;
use mosaic_runtime::inference_worker::{InferenceWorker, Submit};
use mosaic_runtime::metrics::{self, TrajPoint};
use mosaic_runtime::model::{ModelOptions, MosaicModel};
use mosaic_runtime::onnx::OrtRuntime;
use mosaic_runtime::pipeline::{Pipeline, PipelineConfig, PipelineCounters, PoseEstimate};
use mosaic_runtime::sequence::Sequence;

#[global_allocator]
static GLOBAL: Counting = Counting;

static SERIAL: Mutex<()> = Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

fn sequence() -> Sequence {
    Sequence::load(common::repo().join("data/eval/euroc_V1_01_easy"), None).expect("sequence")
}

fn config(seq: Option<&Sequence>, bundle: &Bundle, external: bool) -> PipelineConfig {
    let w = bundle.manifest.window;
    let mut cfg = PipelineConfig {
        carrier: seq.and_then(|s| s.carrier).unwrap_or(3),
        external_velocity: external,
        window_without_model: (w, w / 2),
        ..PipelineConfig::default()
    }
    .with_bundle_calibration(bundle);
    if let Some(s) = seq {
        cfg.ekf.gravity_mps2 = s.gravity_mps2;
    }
    cfg
}

fn model(rt: &OrtRuntime, bundle: &Bundle) -> MosaicModel {
    MosaicModel::new(rt, bundle, ModelOptions { adapter: true, theta: None }).expect("model")
}

fn start(p: &mut Pipeline, seq: &Sequence) {
    if let Some(state) = seq.initial_state() {
        p.init_at(&state).expect("init");
    }
}

/// Position, velocity and attitude coefficients of a pose, for exact comparison.
fn state_of(pose: &PoseEstimate) -> [f64; 10] {
    let (p, v, q) = (pose.p_w_m, pose.v_w_mps, pose.q_wb.coords);
    [p.x, p.y, p.z, v.x, v.y, v.z, q.x, q.y, q.z, q.w]
}

fn state_of_pipeline(p: &Pipeline) -> [f64; 10] {
    let (pos, v, q) = (p.ekf().position_w_m(), p.ekf().velocity_w_mps(), p.ekf().attitude().coords);
    [pos.x, pos.y, pos.z, v.x, v.y, v.z, q.x, q.y, q.z, q.w]
}

fn max_diff(a: &[f64; 10], b: &[f64; 10]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max)
}

/// The synchronous pipeline over `seq`: the pose after each sample (`None` while initialising).
fn synchronous(rt: &OrtRuntime, bundle: &Bundle, seq: &Sequence) -> (Vec<Option<PoseEstimate>>, Pipeline) {
    let mut p: Pipeline = Pipeline::new(Some(model(rt, bundle)), config(Some(seq), bundle, false)).expect("pipeline");
    start(&mut p, seq);
    let poses = seq.imu.iter().map(|s| p.push(s)).collect();
    (poses, p)
}

fn ate(poses: &[Option<PoseEstimate>], seq: &Sequence) -> f64 {
    let gt = seq.gt.as_ref().expect("ground truth");
    let (mut est, mut gts) = (Vec::new(), Vec::new());
    for (pose, g) in poses.iter().zip(gt) {
        if let Some(pose) = pose {
            est.push(TrajPoint { t_ns: pose.t_ns, p_w_m: pose.p_w_m, q_wb: pose.q_wb });
            gts.push(*g);
        }
    }
    metrics::compute(&est, &gts, 200.0).ate_m
}

#[test]
fn worker_applied_at_the_due_sample_matches_the_synchronous_pipeline_bit_for_bit() {
    let _s = serial();
    let rt = common::runtime(1);
    let bundle = Bundle::load(common::bundle_dir()).expect("bundle");
    let euroc = worker_against_synchronous(&rt, &bundle, &sequence());
    assert_eq!(euroc.zero_velocity_accepted, 0, "a drone: no zero-velocity updates");
    // A foot-mounted walk: zero-velocity updates, and segments with a stance left to them.
    let foot = Sequence::load(common::repo().join("data/eval/gaitmap_walk_right"), None).expect("sequence");
    let c = worker_against_synchronous(&rt, &bundle, &foot);
    assert!(c.zero_velocity_accepted > 50 && c.segments_skipped_still > 10, "{c:?}");
}

/// Runs `seq` through the inference worker (each result applied at its due sample) and through
/// the synchronous pipeline, checks they agree bit for bit, and returns the worker run's counters.
fn worker_against_synchronous(rt: &OrtRuntime, bundle: &Bundle, seq: &Sequence) -> PipelineCounters {
    let (sync_poses, sync_p) = synchronous(rt, bundle, seq);

    let mut p: Pipeline = Pipeline::new(None, config(Some(seq), bundle, true)).expect("pipeline");
    start(&mut p, seq);
    let mut worker = InferenceWorker::new(model(rt, bundle)).expect("worker");
    let mut first_update = None;
    let mut worst = 0f64;
    let mut compared = 0usize;
    for (i, s) in seq.imu.iter().enumerate() {
        let pose = p.push(s);
        match worker.submit(&p) {
            Submit::Submitted => {
                worker.wait_idle();
                assert!(worker.poll_apply(&mut p).expect("apply").is_some(), "result applied at sample {i}");
                first_update.get_or_insert(i);
                // The synchronous pose of the due sample already carries the update.
                let want = sync_poses[i].as_ref().expect("synchronous pose at a window");
                worst = worst.max(max_diff(&state_of_pipeline(&p), &state_of(want)));
                compared += 1;
            }
            Submit::Nothing => {
                if first_update.is_some() {
                    let (got, want) = (pose.expect("async pose"), sync_poses[i].expect("sync pose"));
                    worst = worst.max(max_diff(&state_of(&got), &state_of(&want)));
                    compared += 1;
                }
            }
            other => panic!("sample {i}: {other:?}"),
        }
    }
    worker.finish();
    let c = worker.counters();
    let (pc, sc) = (p.counters(), sync_p.counters());
    eprintln!("worker {c:?}\nasync {pc:?}\nsync {sc:?}\nworst difference {worst:e} over {compared} states");
    assert!(first_update.is_some() && c.applied >= 20 && c.applied == pc.windows, "windows applied: {c:?}");
    assert_eq!((c.dropped_busy, c.dropped_missed, c.results_stale, c.failed), (0, 0, 0, 0), "{c:?}");
    assert_eq!(pc.windows, sc.windows);
    assert_eq!(pc.updates_accepted, sc.updates_accepted);
    assert_eq!(pc.updates_rejected_gate, sc.updates_rejected_gate);
    assert_eq!(pc.segments_missing_clone, sc.segments_missing_clone);
    assert_eq!(pc.segments_skipped_still, sc.segments_skipped_still);
    assert_eq!(pc.zero_velocity_accepted, sc.zero_velocity_accepted);
    assert_eq!(state_of_pipeline(&p), state_of_pipeline(&sync_p), "final state bit for bit");
    // The worker's routing weights reach the pipeline as the inline network's do.
    assert!(p.last_window().is_some());
    assert_eq!(p.last_window(), sync_p.last_window(), "the last window's routing, mismatch, frame and time");
    assert_eq!(worst, 0.0, "every state after the first update bit for bit");
    pc
}

/// Samples after a window's due sample by which the free-running test waits for its result
/// (the clones of its segments are still in the filter's window well beyond that).
const MAX_LAG: usize = 60;

#[test]
fn free_running_worker_keeps_every_window_and_tracks_like_the_synchronous_pipeline() {
    let _s = serial();
    let rt = common::runtime(1);
    let bundle = Bundle::load(common::bundle_dir()).expect("bundle");
    let mut seq = sequence();
    // 60 s of the recording: 48 windows.
    seq.imu.truncate(12_000);
    if let Some(g) = seq.gt.as_mut() {
        g.truncate(12_000);
    }
    let (sync_poses, _) = synchronous(&rt, &bundle, &seq);

    let mut p: Pipeline = Pipeline::new(None, config(Some(&seq), &bundle, true)).expect("pipeline");
    start(&mut p, &seq);
    let mut worker = InferenceWorker::new(model(&rt, &bundle)).expect("worker");
    let mut poses = Vec::with_capacity(seq.imu.len());
    let mut due_at = None;
    let mut in_flight = false;
    let mut waits = 0usize;
    let mut delays = Vec::new();
    for (i, s) in seq.imu.iter().enumerate() {
        poses.push(p.push(s));
        if worker.submit(&p) == Submit::Submitted {
            due_at = Some(i);
            in_flight = true;
        }
        // The stream runs about 50 times faster than real time (5 ms per sample at 200 Hz). A
        // result still out MAX_LAG samples after its window was due (0.3 s of real time) is
        // waited for, so that a stall of a loaded test machine is not taken for a network that
        // cannot keep up; the waits are counted in the log line below.
        if in_flight && due_at.is_some_and(|d| i - d >= MAX_LAG) {
            worker.wait_idle();
            waits += 1;
        }
        if worker.poll_apply(&mut p).expect("apply").is_some() {
            delays.push(i - due_at.expect("a submitted window"));
            in_flight = false;
        }
        std::thread::sleep(Duration::from_micros(100));
    }
    worker.finish();
    let c = worker.counters();
    let pc = p.counters();
    let (a_sync, a_async) = (ate(&sync_poses, &seq), ate(&poses, &seq));
    delays.sort_unstable();
    eprintln!(
        "worker {c:?}\npipeline {pc:?}\nATE sync {a_sync:.3} m, async {a_async:.3} m; result delay (samples) min {:?} \
         median {:?} max {:?}; waited for {waits} results",
        delays.first(),
        delays.get(delays.len() / 2),
        delays.last()
    );
    assert!(c.submitted >= 40, "{c:?}");
    assert_eq!((c.dropped_busy, c.dropped_missed, c.results_stale, c.failed), (0, 0, 0, 0), "{c:?}");
    assert!(c.applied + 1 >= c.submitted, "{c:?}");
    assert!(pc.updates_accepted > 50, "{pc:?}");
    assert_eq!(pc.segments_missing_clone, 0, "{pc:?}");
    assert!(poses.iter().flatten().all(|q| state_of(q).iter().all(|v| v.is_finite())));
    assert!(a_async.is_finite() && a_async <= 2.0 * a_sync, "ATE async {a_async} vs sync {a_sync}");
}

#[test]
fn no_alloc_on_either_side_after_warm_up_with_theta_offers() {
    let _s = serial();
    let rt = common::runtime(1);
    let bundle = Bundle::load(common::bundle_dir()).expect("bundle");
    let base = bundle.theta_init().expect("theta");
    let mut alt = base.clone();
    for (k, v) in alt.iter_mut().enumerate() {
        *v += 1e-3 * ((k % 7) as f32 - 3.0);
    }
    let mut p: Pipeline = Pipeline::new(None, config(None, &bundle, true)).expect("pipeline");
    let mut worker = InferenceWorker::new(model(&rt, &bundle)).expect("worker");
    let theta = worker.theta_handle();
    // Warm-up: static initialisation and the first windows (ONNX Runtime's lazy set-up is init).
    let warm = 1500;
    for i in 0..warm {
        let _ = step(&mut p, &mut worker, i);
    }
    worker.wait_idle();
    let _ = worker.poll_apply(&mut p).expect("apply");
    let before = worker.counters();
    assert!(before.applied >= 1, "warm-up applied a window: {before:?}");
    start_counting();
    let mut poses = 0u64;
    let mut offered = 0u64;
    for i in warm..warm + 10_000 {
        if step(&mut p, &mut worker, i) {
            poses += 1;
        }
        if i % 2_500 == 0 {
            let t = if offered.is_multiple_of(2) { &alt[..] } else { &base[..] };
            if theta.offer(t) || worker.offer_theta(t) {
                offered += 1;
            }
        }
    }
    worker.wait_idle();
    let _ = worker.poll_apply(&mut p).expect("apply");
    let allocs = stop_counting();
    worker.finish();
    let c = worker.counters();
    eprintln!("worker {c:?}\npipeline {:?}", p.counters());
    assert_eq!(poses, 10_000);
    assert!(c.applied - before.applied >= 35, "{c:?}");
    assert!(offered >= 3 && c.theta_swaps >= 1 && c.theta_errors == 0, "offered {offered}: {c:?}");
    assert_eq!(allocs, 0, "Rust heap allocations after warm-up ({c:?})");
}

/// One real-time loop iteration: push, submit, apply what is ready; true when a pose came out.
fn step(p: &mut Pipeline, worker: &mut InferenceWorker, i: usize) -> bool {
    let pose = p.push(&moving_sample(i));
    let _ = worker.submit(p);
    let _ = worker.poll_apply(p).expect("apply");
    std::thread::sleep(Duration::from_micros(50));
    pose.is_some()
}

#[test]
fn fill_pending_window_l0_errors() {
    let _s = serial();
    let cfg = PipelineConfig { external_velocity: true, ..PipelineConfig::default() };
    let (t, _) = cfg.window_without_model;
    let mut p: Pipeline = Pipeline::new(None, cfg).expect("pipeline");
    let mut out = vec![0f32; t * 6];
    assert!(p.fill_pending_window_l0(&mut out).is_err(), "nothing pending");
    let mut i = 0;
    while p.pending_window().is_none() {
        let _ = p.push(&moving_sample(i));
        i += 1;
        assert!(i < 5_000, "a window became due");
    }
    assert!(p.fill_pending_window_l0(&mut out[..t * 6 - 1]).is_err(), "wrong output length");
    let psi0 = p.fill_pending_window_l0(&mut out).expect("at the due sample");
    let w = p.pending_window().expect("still pending");
    assert_eq!(psi0, w.psi0_rad, "psi0 of the fill and of the pending window");
    assert!(out.iter().all(|v| v.is_finite()) && out.iter().any(|v| *v != 0.0));
    let _ = p.push(&moving_sample(i));
    assert!(p.pending_window().is_some(), "still pending after the next sample");
    assert!(p.fill_pending_window_l0(&mut out).is_err(), "the ring moved on");
    let vel = vec![0f32; t * 3];
    let var = vec![0.01f32; t * 3];
    let _ = p.apply_window(&vel, &var).expect("apply");
    assert!(p.fill_pending_window_l0(&mut out).is_err(), "applied: nothing pending");
}
