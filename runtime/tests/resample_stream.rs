//! A stream at another IMU rate through [`Resampler`] into the full pipeline (network and
//! filter) tracks like the 200 Hz stream. The other-rate streams are made from the committed
//! EuRoC V1_01 sequence (200 Hz) by linear interpolation at 250 Hz (a common flight-controller
//! rate, not a multiple of 200) and at 400 Hz, over its first 60 s. The resampler's output is
//! also compared with the export's conversion (`tests/python/resample_reference.py`).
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

#[test]
fn resampler_matches_the_exports_conversion_of_the_training_data() {
    // EuRoC's first 20 s as a 400 Hz stream, through the Rust resampler and through the export's
    // resample_imu (a forward-backward Butterworth, then interpolation) at the same output times.
    let mut seq = Sequence::load(common::repo().join("data/eval/euroc_V1_01_easy"), None).expect("sequence");
    seq.imu.truncate(20 * 200);
    let stream = at_rate(&seq.imu, 400.0);
    let mut r = Resampler::new(400.0, 200.0, 0.05).expect("resampler");
    let grid: Vec<ImuSample> = stream.iter().flat_map(|s| r.push(s)).collect();
    let out = std::env::temp_dir().join(format!("mosaic-resample-xlang-{}", std::process::id()));
    std::fs::create_dir_all(&out).expect("out dir");
    let t0 = stream[0].t_ns;
    let rel = |t: i64| (t - t0) as f64 * 1e-9;
    let mut text = String::new();
    for s in &stream {
        let (a, g) = (s.acc_mps2, s.gyro_rps);
        text.push_str(&format!("{:.9},{},{},{},{},{},{}\n", rel(s.t_ns), a[0], a[1], a[2], g[0], g[1], g[2]));
    }
    std::fs::write(out.join("stream.csv"), text).expect("stream.csv");
    let times: String = grid.iter().map(|s| format!("{:.9}\n", rel(s.t_ns))).collect();
    std::fs::write(out.join("grid_t.csv"), times).expect("grid_t.csv");
    common::run_python_reference("resample_reference.py", &out, &[]);
    let py: Vec<Vec<f64>> = std::fs::read_to_string(out.join("python.csv"))
        .expect("python.csv")
        .lines()
        .map(|l| l.split(',').map(|v| v.parse().expect("number")).collect())
        .collect();
    assert_eq!(py.len(), grid.len());
    // Away from the ends (the forward-backward pass and the causal start both settle there),
    // per channel. The two filters have the same magnitude response but not the same phase near
    // their corner (the forward-backward pass has none, the causal one a group delay that grows
    // towards 90 Hz and is compensated at 0 Hz), so the samples are compared below 20 Hz (a
    // centred 41-tap windowed-sinc low-pass) against the channel's variation there, and the
    // content above 20 Hz by its RMS. EuRoC's rotors put about half of the accelerometer's
    // variation above 40 Hz.
    let taps = low_pass_taps(20.0, 200.0, 20);
    let low = |x: &dyn Fn(usize) -> f64, i: usize| taps.iter().enumerate().map(|(k, h)| h * x(i + k - 20)).sum::<f64>();
    let keep = 200..grid.len() - 200;
    let n = keep.len() as f64;
    let rms = |f: &dyn Fn(usize) -> f64| (keep.clone().map(|i| f(i).powi(2)).sum::<f64>() / n).sqrt();
    for ch in 0..6 {
        let rust = |i: usize| if ch < 3 { grid[i].acc_mps2[ch] } else { grid[i].gyro_rps[ch - 3] };
        let python = |i: usize| py[i][ch];
        let mean = keep.clone().map(|i| low(&python, i)).sum::<f64>() / n;
        let spread = rms(&|i| low(&python, i) - mean);
        let diff = rms(&|i| low(&rust, i) - low(&python, i));
        let high_rust = rms(&|i| rust(i) - low(&rust, i));
        let high_python = rms(&|i| python(i) - low(&python, i));
        eprintln!(
            "channel {ch}: below 20 Hz RMS difference {diff:.5} against a spread of {spread:.5}; \
             above, RMS {high_rust:.5} (Rust) against {high_python:.5} (export)"
        );
        assert!(diff < 0.02 * spread, "channel {ch}: RMS difference {diff} against a spread of {spread}");
        assert!((high_rust / high_python - 1.0).abs() < 0.1, "channel {ch}: {high_rust} against {high_python}");
    }
    let _ = std::fs::remove_dir_all(&out);
}

/// A centred low-pass FIR of `2 m + 1` taps (windowed sinc, Hamming window, unit gain at 0 Hz).
fn low_pass_taps(corner_hz: f64, rate_hz: f64, m: usize) -> Vec<f64> {
    let fc = corner_hz / rate_hz;
    let h: Vec<f64> = (0..=2 * m)
        .map(|k| {
            let x = k as f64 - m as f64;
            let sinc = if x == 0.0 {
                2.0 * fc
            } else {
                (2.0 * std::f64::consts::PI * fc * x).sin() / (std::f64::consts::PI * x)
            };
            sinc * (0.54 - 0.46 * (std::f64::consts::PI * k as f64 / m as f64).cos())
        })
        .collect();
    let sum: f64 = h.iter().sum();
    h.into_iter().map(|v| v / sum).collect()
}
