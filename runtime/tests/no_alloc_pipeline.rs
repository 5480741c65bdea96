//! Zero Rust heap allocations on the real-time path after initialisation: 10,000 samples with
//! more than 30 windows through the full pipeline (network with adapter and yaw averaging, EKF
//! updates), including one theta swap between windows, then a stretch at another IMU rate (its
//! windows skipped) and the same rate through the resampler. Counted by a global allocator
//! wrapper on the test's thread, the one the whole real-time path runs on here (the network
//! inline, ONNX Runtime with one intra-op thread): the harness's own allocations, such as its
//! notice that a test has run for over 60 s (on a slow or emulated machine), are not the
//! pipeline's.
#[path = "common/alloc_probe.rs"]
mod alloc_probe;
#[path = "common/thread_alloc.rs"]
mod thread_alloc;

mod common;

use alloc_probe::moving_sample;
use thread_alloc::{counted, ThreadCounting};

use mosaic_runtime::bundle::Bundle;
use mosaic_runtime::imu::ImuSample;
use mosaic_runtime::model::{ModelOptions, MosaicModel, YawAverage};
use mosaic_runtime::pipeline::{Pipeline, PipelineConfig};
use mosaic_runtime::resample::Resampler;

#[global_allocator]
static GLOBAL: ThreadCounting = ThreadCounting;

/// The probe stream with a 3 m/s^2 vertical jolt: for 10 s, one of 0.1 s every second (still
/// between them: stance-like), then for 10 s one of 10 ms every 0.1 s (never still for the
/// detector's 0.1 s), and so on.
fn with_jolts(i: usize) -> ImuSample {
    let mut s = moving_sample(i);
    let stance_like = (i / 2000).is_multiple_of(2);
    if (stance_like && i % 200 < 20) || (!stance_like && i % 20 < 2) {
        s.acc_mps2[2] += 3.0;
    }
    s
}

#[test]
fn no_alloc_pipeline_10k_samples_with_adapter_and_theta_swap() {
    let rt = common::runtime(1);
    let bundle = Bundle::load(common::bundle_dir()).expect("bundle");
    let mut model = MosaicModel::new(&rt, &bundle, ModelOptions { adapter: true, theta: None }).expect("model");
    // Every window, whatever its routing, is run as 8 rotated copies.
    model.set_yaw_average(Some(YawAverage::new([true; 4], 8).expect("yaw averaging"))).expect("yaw buffers");
    let mut alt = bundle.theta_init().expect("theta");
    for (k, v) in alt.iter_mut().enumerate() {
        *v += 1e-3 * ((k % 7) as f32 - 3.0);
    }
    // Pedestrian, with footfall-like jolts: between the once-a-second jolts the probe stream
    // (0.2 rad/s, little acceleration) reads still, so the zero-velocity path runs too and those
    // segments are left to it; the 10 s of frequent jolts get network segment updates.
    let mut p: Pipeline =
        Pipeline::new(Some(model), PipelineConfig { carrier: 1, ..PipelineConfig::default() }).expect("pipeline");
    // Warm-up (static initialisation, first windows: ONNX Runtime's lazy set-up is init).
    let warm = 1000;
    for i in 0..warm {
        let _ = p.push(&with_jolts(i));
    }
    let before = p.counters();
    let windows_before = before.windows;
    assert!(windows_before >= 1, "warm-up ran a window");
    let mut resampler = Resampler::new(400.0, 200.0, 0.05).expect("resampler");
    let ((poses, windows, skipped), allocs) = counted(|| {
        let mut poses = 0u64;
        for i in warm..warm + 10_000 {
            if p.push(&with_jolts(i)).is_some() {
                poses += 1;
            }
            if i == warm + 5_000 {
                if let Some(m) = p.model_mut() {
                    m.set_theta(&alt).expect("theta swap");
                }
            }
        }
        let windows = p.counters().windows - windows_before;
        // Then the IMU is switched to 400 Hz: its windows are skipped for their span and the
        // mismatch is logged, on the same allocation-free path; then the same IMU through the
        // resampler, whose windows run again.
        let t_switch = with_jolts(warm + 10_000 - 1).t_ns;
        let at_400_hz = |k: usize| {
            let mut s = with_jolts(warm + 10_000 + k);
            s.t_ns = t_switch + k as i64 * 2_500_000;
            s
        };
        for k in 1..=2_000usize {
            let _ = p.push(&at_400_hz(k));
        }
        let skipped = p.counters();
        for k in 2_001..=6_000usize {
            for s in &resampler.push(&at_400_hz(k)) {
                let _ = p.push(s);
            }
        }
        (poses, windows, skipped)
    });
    let c = p.counters();
    assert!(skipped.windows_skipped_rate >= 6, "the 400 Hz part's windows: {skipped:?}");
    assert!(c.windows >= skipped.windows + 5, "the resampled part's windows: {c:?}");
    assert_eq!(resampler.counters().samples_out, 2_000, "{:?}", resampler.counters());
    assert!(c.zero_velocity_accepted > 100, "zero-velocity path not exercised: {c:?}");
    // Both kinds of segment: left to the zero-velocity updates, and updated by the network.
    assert!(c.segments_skipped_still - before.segments_skipped_still >= 10, "{c:?}");
    let tried = |c: &mosaic_runtime::pipeline::PipelineCounters| {
        c.updates_accepted + c.updates_rejected_gate + c.updates_rejected_invalid
    };
    assert!(tried(&c) - tried(&before) >= 10, "segment updates not exercised: {c:?}");
    assert_eq!(poses, 10_000, "every sample gave a pose: {:?}", p.counters());
    assert_eq!(p.model_mut().map(|m| m.last_copies()), Some(8), "the windows were yaw-averaged");
    assert!(windows >= 30, "windows run: {windows}");
    assert_eq!(allocs, 0, "Rust heap allocations after init over 16,000 samples / {windows} windows");
}
