//! A stream at another IMU rate through [`Resampler`] into the full pipeline (network and
//! filter) tracks like the 200 Hz stream. The other-rate streams are made from the committed
//! EuRoC V1_01 sequence (200 Hz) by linear interpolation at 250 Hz (a common flight-controller
//! rate, not a multiple of 200) and at 400 Hz, over its first 60 s.
mod common;

use mosaic_runtime::bundle::Bundle;
use mosaic_runtime::imu::ImuSample;
use mosaic_runtime::metrics::{self, TrajPoint};
use mosaic_runtime::model::{ModelOptions, MosaicModel};
use mosaic_runtime::onnx::OrtRuntime;
use mosaic_runtime::pipeline::{Pipeline, PipelineConfig, PipelineCounters, PoseEstimate};
use mosaic_runtime::resample::Resampler;
use mosaic_runtime::sequence::{GtState, Sequence};

const SECONDS: usize = 60;

fn pipeline(rt: &OrtRuntime, bundle: &Bundle, seq: &Sequence) -> Pipeline {
    let model = MosaicModel::new(rt, bundle, ModelOptions { adapter: false, theta: None }).expect("model");
    let mut cfg = PipelineConfig { carrier: seq.carrier.unwrap_or(3), ..PipelineConfig::default() }
        .with_bundle_calibration(bundle);
    cfg.ekf.gravity_mps2 = seq.gravity_mps2;
    Pipeline::new(Some(model), cfg).expect("pipeline")
}

/// The sequence's IMU at `rate_hz` by linear interpolation between its 200 Hz samples.
fn at_rate(imu: &[ImuSample], rate_hz: f64) -> Vec<ImuSample> {
    let (t0, t_end) = (imu[0].t_ns, imu[imu.len() - 1].t_ns);
    let mut out = Vec::new();
    let mut j = 0;
    for k in 0.. {
        let t = t0 + (k as f64 * 1e9 / rate_hz).round() as i64;
        if t > t_end {
            break;
        }
        while imu[j + 1].t_ns < t {
            j += 1;
        }
        let (a, b) = (&imu[j], &imu[j + 1]);
        let w = (t - a.t_ns) as f64 / (b.t_ns - a.t_ns) as f64;
        let lerp = |x: &[f64; 3], y: &[f64; 3]| -> [f64; 3] { std::array::from_fn(|i| x[i] + w * (y[i] - x[i])) };
        out.push(ImuSample::new(t, lerp(&a.acc_mps2, &b.acc_mps2), lerp(&a.gyro_rps, &b.gyro_rps)));
    }
    out
}

/// ATE of `poses` against the ground truth interpolated at their times (start-aligned, as the
/// evaluation computes it).
fn ate(poses: &[PoseEstimate], gt: &[GtState]) -> f64 {
    let (mut est, mut gts) = (Vec::new(), Vec::new());
    let mut j = 0;
    for p in poses {
        while j + 2 < gt.len() && gt[j + 1].t_ns < p.t_ns {
            j += 1;
        }
        let (a, b) = (&gt[j], &gt[j + 1]);
        if p.t_ns < a.t_ns || p.t_ns > b.t_ns {
            continue;
        }
        let w = (p.t_ns - a.t_ns) as f64 / (b.t_ns - a.t_ns) as f64;
        gts.push(GtState { t_ns: p.t_ns, p_w_m: a.p_w_m + w * (b.p_w_m - a.p_w_m), ..*a });
        est.push(TrajPoint { t_ns: p.t_ns, p_w_m: p.p_w_m, q_wb: p.q_wb });
    }
    metrics::compute(&est, &gts, 200.0).ate_m
}

fn run(p: &mut Pipeline, imu: &[ImuSample], resampler: Option<&mut Resampler>) -> Vec<PoseEstimate> {
    match resampler {
        None => imu.iter().filter_map(|s| p.push(s)).collect(),
        Some(r) => imu.iter().flat_map(|s| r.push(s)).filter_map(|s| p.push(&s)).collect(),
    }
}

#[test]
fn resampled_250_and_400_hz_streams_track_like_the_200_hz_one() {
    let rt = common::runtime(1);
    let bundle = Bundle::load(common::bundle_dir()).expect("bundle");
    let mut seq = Sequence::load(common::repo().join("data/eval/euroc_V1_01_easy"), None).expect("sequence");
    seq.imu.truncate(SECONDS * 200);
    let gt = seq.gt.clone().expect("ground truth");

    let mut p = pipeline(&rt, &bundle, &seq);
    let reference = run(&mut p, &seq.imu, None);
    let c_ref: PipelineCounters = p.counters();
    let ate_ref = ate(&reference, &gt);
    assert!(c_ref.windows >= 40 && ate_ref.is_finite(), "200 Hz: ATE {ate_ref} m, {c_ref:?}");

    for rate in [250.0, 400.0] {
        let stream = at_rate(&seq.imu, rate);
        // As it comes, every window is refused for its span.
        let mut raw = pipeline(&rt, &bundle, &seq);
        let dead = run(&mut raw, &stream, None);
        let c_raw = raw.counters();
        assert_eq!(c_raw.windows, 0, "{rate} Hz without resampling: {c_raw:?}");
        assert!(c_raw.windows_skipped_rate >= 40, "{rate} Hz without resampling: {c_raw:?}");
        // Resampled: the 200 Hz stream's windows and updates, and its accuracy.
        let mut r = Resampler::new(rate, bundle.manifest.rate_hz, 0.05).expect("resampler");
        assert!(r.filters(), "{rate} Hz is low-passed before the grid");
        let mut q = pipeline(&rt, &bundle, &seq);
        let poses = run(&mut q, &stream, Some(&mut r));
        let c = q.counters();
        let ate_rs = ate(&poses, &gt);
        let ate_dead = ate(&dead, &gt);
        eprintln!(
            "{rate} Hz: ATE resampled {ate_rs:.3} m, 200 Hz {ate_ref:.3} m, without resampling {ate_dead:.1} m; \
             windows {} / {}, updates {} / {}",
            c.windows, c_ref.windows, c.updates_accepted, c_ref.updates_accepted
        );
        assert_eq!(c.windows_skipped_rate, 0, "{rate} Hz: {c:?}");
        assert!(c.windows.abs_diff(c_ref.windows) <= 1, "{rate} Hz: windows {} against {}", c.windows, c_ref.windows);
        assert!(c.updates_accepted + 2 >= c_ref.updates_accepted, "{rate} Hz: {c:?} against {c_ref:?}");
        let rc = r.counters();
        assert_eq!(rc.dropped_non_finite + rc.dropped_time_not_advancing + rc.gaps, 0, "{rc:?}");
        assert!(rc.samples_out.abs_diff(seq.imu.len() as u64) <= 2, "{rc:?}");
        assert!((ate_rs - ate_ref).abs() <= 0.15 * ate_ref + 0.05, "{rate} Hz: ATE {ate_rs} m against {ate_ref} m");
        assert!(ate_dead > 5.0 * ate_rs, "{rate} Hz: dead reckoning's {ate_dead} m against {ate_rs} m");
    }
}
