//! CPU-only micro benchmarks: the wire decoders and the clone-window EKF.

use std::time::Instant;

use anyhow::{anyhow, bail, Context, Result};
use mosaic_benches::report::{DecoderRow, EkfRow};
use mosaic_benches::{elapsed_ns, percentiles};
use mosaic_runtime::ekf::{Ekf, EkfError, StaticInit, UpdateOutcome};
use mosaic_runtime::geometry::rz;
use mosaic_runtime::imu::ImuSample;
use mosaic_runtime::pipeline::default_filter_config;
use mosaic_runtime::sequence::Sequence;
use mosaic_runtime::wire::{Protocol, WireDecoder, WireSample};
use nalgebra::Vector3;

/// Window geometry of the pipeline (mosaic-v1): T = 500, S = 250, 2 segments of 125 samples.
const WINDOW: usize = 500;
const STRIDE: usize = 250;
const QUARTER: usize = WINDOW / 4;
const SEG: usize = 125;
/// Bytes handed to a decoder at once (one UART DMA buffer).
const CHUNK: usize = 4096;

/// Decodes a stream of `samples` frames per protocol, `passes` times; every pass timed.
pub fn decoders(seq: &Sequence, samples: usize, passes: usize) -> Result<Vec<DecoderRow>> {
    let n = seq.imu.len();
    if n == 0 {
        bail!("sequence {} has no samples", seq.name);
    }
    let mut rows = Vec::new();
    for proto in [Protocol::Postcard, Protocol::Xbus] {
        let mut frame = vec![0u8; proto.max_frame_len()];
        let mut stream = Vec::with_capacity(samples * proto.max_frame_len());
        for k in 0..samples {
            let s = &seq.imu[k % n];
            let s = ImuSample::new(k as i64 * 5_000_000, s.acc_mps2, s.gyro_rps);
            let w = WireSample::from_imu_sample(k as u32, &s, 0);
            let len = proto.encode(&w, &mut frame).map_err(|e| anyhow!("encoding a {proto} frame: {e:?}"))?;
            stream.extend_from_slice(&frame[..len]);
        }
        let mut times = Vec::with_capacity(passes);
        let mut decoded = 0usize;
        for _ in 0..passes.max(1) {
            let mut dec = proto.decoder();
            let mut count = 0usize;
            let mut sum = 0f32;
            let t0 = Instant::now();
            for chunk in stream.chunks(CHUNK) {
                for s in dec.feed(chunk) {
                    count += 1;
                    sum += s.acc_mps2[0];
                }
            }
            times.push(elapsed_ns(t0));
            std::hint::black_box(sum);
            if count != samples {
                bail!("{proto} decoder returned {count} of {samples} samples ({:?})", dec.stats());
            }
            decoded = count;
        }
        let p = percentiles(&mut times);
        let secs = p.p50_us * 1e-6;
        rows.push(DecoderRow {
            protocol: proto.name().to_string(),
            frame_bytes: stream.len() / samples.max(1),
            samples_per_pass: samples,
            bytes_per_pass: stream.len(),
            pass: p,
            mb_per_s_p50: stream.len() as f64 / secs / 1e6,
            ns_per_sample_p50: p.p50_us * 1e3 / samples.max(1) as f64,
            decoded_per_pass: decoded,
        });
    }
    Ok(rows)
}

/// Samples of the still period the gyroscope bias is estimated from (as the pipeline does).
const STILL: usize = 200;
/// How far into the sequence the still period is searched for.
const STILL_SEARCH: usize = 4000;

/// The filter alone on the sequence: every propagation, every clone (every 125 samples, as the
/// pipeline clones) and every window's segment updates (ground-truth segment velocities in the
/// clone frame, 0.01 (m/s)^2) timed.
///
/// Start: as the pipeline's static initialisation, the estimate slides over the first samples
/// until 200 consecutive ones are still; the filter starts from the ground-truth state at the last
/// of them with that gyroscope bias (EuRoC's 4.4 deg/s z bias would otherwise turn the heading
/// away within seconds and the gate would reject instead of update). Without a still period in
/// the first `STILL_SEARCH` samples: ground truth at sample 0, zero biases. The Python reference
/// runs the same workload.
pub fn ekf_bench<const N: usize>(seq: &Sequence, passes: usize) -> Result<EkfRow> {
    let gt = seq
        .gt
        .as_ref()
        .with_context(|| format!("the EKF benchmark needs ground truth ({} has no gt.csv)", seq.name))?;
    let n = seq.imu.len().min(gt.len());
    if n < WINDOW + STILL {
        bail!("sequence {} has {n} samples, the EKF benchmark needs at least {WINDOW}", seq.name);
    }
    let mut cfg = default_filter_config();
    cfg.gravity_mps2 = seq.gravity_mps2;
    let mut ekf = Ekf::<N>::new(cfg).map_err(|e| anyhow!("filter: {e}"))?;
    let passes = passes.max(1);
    let mut prop = Vec::with_capacity(n * passes);
    let mut clone = Vec::with_capacity(n / SEG * passes + 1);
    let mut upd = Vec::with_capacity(n / STRIDE * passes + 1);
    let (mut accepted, mut rejected) = (0u64, 0u64);
    let mut still = StaticInit::<STILL>::new(0.5, 0.1, 1.5);
    let (mut k0, mut bg) = (0, Vector3::zeros());
    for (k, s) in seq.imu.iter().enumerate().take(STILL_SEARCH.min(n - WINDOW)) {
        if still.push(s.t_ns, &s.acc(), &s.gyro()).is_err() {
            still.clear();
            continue;
        }
        if let Ok(est) = still.estimate(seq.gravity_mps2) {
            (k0, bg) = (k + 1, est.bg_rps);
            break;
        }
    }
    let g0 = &gt[k0.saturating_sub(1)];
    for _ in 0..passes {
        ekf.init_from_state(g0.t_ns, g0.q_wb, g0.v_w_mps, g0.p_w_m, bg, Vector3::zeros())
            .map_err(|e| anyhow!("init: {e}"))?;
        for k in k0..n {
            let rel = k - k0;
            let s = &seq.imu[k];
            let t0 = Instant::now();
            let r = ekf.propagate(s.t_ns, s.acc(), s.gyro());
            prop.push(elapsed_ns(t0));
            match r {
                Ok(()) | Err(EkfError::Fault(_)) => {}
                Err(e) => bail!("EKF rejected sample {k} of {}: {e}", seq.name),
            }
            if rel >= QUARTER && (rel - QUARTER).is_multiple_of(SEG) {
                let t0 = Instant::now();
                let r = ekf.clone_pose(k as u64);
                clone.push(elapsed_ns(t0));
                r.map_err(|e| anyhow!("clone at {k}: {e}"))?;
            }
            if rel + 1 >= WINDOW && (rel + 1 - WINDOW).is_multiple_of(STRIDE) {
                let start = k + 1 - WINDOW;
                let mut meas: [Option<(u64, u64, Vector3<f64>)>; 2] = [None, None];
                for (m, slot) in meas.iter_mut().enumerate() {
                    let a = start + QUARTER + m * SEG;
                    let b = a + SEG;
                    let (Some(psi_i), true) = (ekf.clone_yaw_rad(a as u64), ekf.has_clone(b as u64)) else { continue };
                    let dt = (gt[b].t_ns - gt[a].t_ns) as f64 * 1e-9;
                    let v_w = (gt[b].p_w_m - gt[a].p_w_m) / dt;
                    *slot = Some((a as u64, b as u64, rz(psi_i).transpose() * v_w));
                }
                let var = Vector3::repeat(0.01);
                let t0 = Instant::now();
                let mut outcomes = [None, None];
                for (o, m) in outcomes.iter_mut().zip(meas.iter()) {
                    if let Some((a, b, z)) = m {
                        *o = Some(ekf.update_segment(*a, *b, *z, var, 3));
                    }
                }
                upd.push(elapsed_ns(t0));
                for o in outcomes.into_iter().flatten() {
                    match o {
                        Ok(UpdateOutcome::Accepted { .. }) => accepted += 1,
                        Ok(_) | Err(EkfError::Fault(_)) => rejected += 1,
                        Err(e) => bail!("segment update at {k}: {e}"),
                    }
                }
            }
        }
    }
    Ok(EkfRow {
        implementation: "rust".into(),
        n_clones: N,
        propagate: percentiles(&mut prop),
        clone: Some(percentiles(&mut clone)),
        update_window: percentiles(&mut upd),
        updates_accepted: accepted,
        updates_rejected: rejected,
    })
}
