//! The sample-to-pose harness shared by the `pipeline` fuzz target (`fuzz/`) and the corpus
//! replay test: arbitrary bytes become a stream of IMU samples (any f32 bit pattern, time steps
//! that repeat, go back, jump or jitter) and window velocities; the pipeline must never panic and
//! never output a non-finite pose.

use crate::imu::ImuSample;
use crate::pipeline::{Pipeline, PipelineConfig};

fn f32_at(b: &[u8], i: usize) -> f32 {
    let mut w = [0u8; 4];
    for (k, v) in w.iter_mut().enumerate() {
        *v = b.get(i + k).copied().unwrap_or(0);
    }
    f32::from_le_bytes(w)
}

/// Runs the bytes through a pipeline; `Err` describes a violated invariant.
pub fn run_pipeline_bytes(data: &[u8]) -> Result<u64, &'static str> {
    let cfg = PipelineConfig {
        carrier: data.first().map_or(0, |b| usize::from(b % 4)),
        external_velocity: true,
        ..PipelineConfig::default()
    };
    let mut p: Pipeline = Pipeline::new(None, cfg).map_err(|_| "pipeline construction failed")?;
    let mut t_ns: i64 = 1_000_000_000;
    let mut poses = 0u64;
    let vel = [0.3f32; 1500];
    let var = [0.05f32; 1500];
    // Each record: 1 byte of time step, 6 f32 readings; a short input is repeated to reach
    // windows (a still prefix lets static initialisation succeed).
    let rec = 25;
    let n_records = if data.len() >= rec { data.len() / rec } else { 0 };
    for i in 0..4000usize {
        let s = if i < 300 || n_records == 0 {
            t_ns += 5_000_000;
            ImuSample::new(t_ns, [0.0, 0.0, 9.81], [0.0; 3])
        } else {
            let r = &data[((i - 300) % n_records) * rec..];
            let step = match r[0] {
                0 => 0,
                255 => -7_000_000,
                254 => 400_000_000,
                253 => 3_000_000_000,
                c => 4_000_000 + i64::from(c) * 8_000,
            };
            t_ns = t_ns.saturating_add(step);
            let f = |k: usize| f64::from(f32_at(r, 1 + 4 * k));
            let base = ImuSample::new(t_ns, [0.0, 0.0, 9.81], [0.0; 3]);
            let mut s = ImuSample::new(t_ns, [f(0), f(1), f(2)], [f(3), f(4), f(5)]);
            // Keep half the records plausible so the filter runs for long stretches.
            if r[0].is_multiple_of(2) {
                for k in 0..3 {
                    s.acc_mps2[k] = base.acc_mps2[k] + (s.acc_mps2[k] % 3.0).clamp(-3.0, 3.0);
                    s.gyro_rps[k] = (s.gyro_rps[k] % 0.5).clamp(-0.5, 0.5);
                }
            }
            s
        };
        if let Some(pose) = p.push(&s) {
            poses += 1;
            if !(pose.p_w_m.iter().chain(pose.v_w_mps.iter()).all(|v| v.is_finite())
                && pose.q_wb.coords.iter().all(|v| v.is_finite()))
            {
                return Err("non-finite pose");
            }
        }
        if p.pending_window().is_some() && p.apply_window(&vel, &var).is_err() {
            return Err("apply_window failed on a pending window");
        }
    }
    Ok(poses)
}
