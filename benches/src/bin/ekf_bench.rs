//! Clone-window EKF cost: per-sample propagation, per-window clone + segment update, a
//! zero-velocity update, and the full health check, for window sizes N = 4, 8, 16. Every call is
//! timed and recorded; the percentiles are nearest-rank over all of them.
//!
//! Usage: `cargo run --release -p mosaic-benches --bin ekf_bench [-- --samples 400000] [--json out.json]`
//!
//! The stream is a synthetic 200 Hz IMU (level body, slow turning, small accelerations); one
//! clone and one segment update every `STRIDE` samples (the model's window stride), as the
//! pipeline does, and one zero-velocity update half-way between (sigma 1 m/s, so the moving
//! stream is hardly disturbed; the pipeline makes up to 20 a second while a legged carrier is
//! still). Health faults abort the run (none are expected).

use std::time::Instant;

use anyhow::{bail, Context, Result};
use mosaic_benches::{percentiles, Percentiles};
use mosaic_runtime::ekf::{Ekf, EkfConfig, UpdateOutcome};
use mosaic_runtime::geometry::rz;
use nalgebra::{UnitQuaternion, Vector3};

const DT_NS: i64 = 5_000_000;
/// Samples between clones (window stride at 200 Hz).
const STRIDE: usize = 250;

#[derive(Debug, serde::Serialize)]
struct Row {
    n_clones: usize,
    full_check_on_update: bool,
    propagate: Percentiles,
    clone_pose: Percentiles,
    update_segment: Percentiles,
    update_zero_velocity: Percentiles,
    check_health: Percentiles,
}

fn elapsed_ns(t0: Instant) -> u64 {
    u64::try_from(t0.elapsed().as_nanos()).unwrap_or(u64::MAX)
}

fn bench<const N: usize>(samples: usize, full_check: bool) -> Result<Row> {
    let cfg = EkfConfig { full_check_on_update: full_check, ..EkfConfig::default() };
    let mut ekf = Ekf::<N>::new(cfg).map_err(anyhow::Error::msg)?;
    let q0 = UnitQuaternion::from_euler_angles(0.0, 0.0, 0.3);
    ekf.init_from_state(0, q0, Vector3::new(1.0, 0.0, 0.0), Vector3::zeros(), Vector3::zeros(), Vector3::zeros())
        .map_err(anyhow::Error::msg)?;
    let windows = samples / STRIDE + 1;
    let mut t_prop = Vec::with_capacity(samples);
    let mut t_clone = Vec::with_capacity(windows);
    let mut t_upd = Vec::with_capacity(windows);
    let mut t_zv = Vec::with_capacity(windows);
    let mut t_check = Vec::with_capacity(windows);
    let mut accepted = 0u64;
    let mut tag = 0u64;
    for k in 0..samples {
        let t = k as f64 * 5e-3;
        // Level body turning about z with small body-frame accelerations: bounded motion.
        let acc = Vector3::new(0.2 * (0.3 * t).sin(), 0.1 * (0.2 * t).cos(), 9.81 + 0.05 * (7.0 * t).sin());
        let gyro = Vector3::new(0.0, 0.0, 0.1 * (0.05 * t).sin());
        let t0 = Instant::now();
        let r = ekf.propagate(k as i64 * DT_NS, acc, gyro);
        t_prop.push(elapsed_ns(t0));
        r.map_err(anyhow::Error::msg).with_context(|| format!("propagate at sample {k}"))?;
        if k % STRIDE == STRIDE / 2 {
            let t0 = Instant::now();
            let r = ekf.update_zero_velocity(1.0, f64::INFINITY);
            t_zv.push(elapsed_ns(t0));
            r.map_err(anyhow::Error::msg).with_context(|| format!("zero-velocity update at sample {k}"))?;
        }
        if k % STRIDE != 0 {
            continue;
        }
        let t0 = Instant::now();
        let r = ekf.clone_pose(tag);
        t_clone.push(elapsed_ns(t0));
        r.map_err(anyhow::Error::msg)?;
        if tag > 0 {
            // A measurement consistent with the filter's own clones, in L_i.
            let (ci, cj) = match (ekf.clone_of(tag - 1), ekf.clone_of(tag)) {
                (Some(a), Some(b)) => (a, b),
                _ => bail!("clone missing"),
            };
            let psi_i = ekf.clone_yaw_rad(tag - 1).unwrap_or(0.0);
            let z = rz(psi_i).transpose() * (cj.p_w_m - ci.p_w_m) / ((cj.t_ns - ci.t_ns) as f64 * 1e-9);
            let t0 = Instant::now();
            let r = ekf.update_segment(tag - 1, tag, z, Vector3::repeat(1e-3), 1);
            t_upd.push(elapsed_ns(t0));
            if let UpdateOutcome::Accepted { .. } = r.map_err(anyhow::Error::msg)? {
                accepted += 1;
            }
            let t0 = Instant::now();
            let r = ekf.check_health();
            t_check.push(elapsed_ns(t0));
            r.map_err(anyhow::Error::msg)?;
        }
        tag += 1;
    }
    if accepted + 1 < t_upd.len() as u64 {
        bail!("only {accepted} of {} updates accepted", t_upd.len());
    }
    Ok(Row {
        n_clones: N,
        full_check_on_update: full_check,
        propagate: percentiles(&mut t_prop),
        clone_pose: percentiles(&mut t_clone),
        update_segment: percentiles(&mut t_upd),
        update_zero_velocity: percentiles(&mut t_zv),
        check_health: percentiles(&mut t_check),
    })
}

fn print_row(r: &Row) {
    let line = |name: &str, p: &Percentiles| {
        println!(
            "  {name:<16} n={:>7}  p50 {:>8.2}  p99 {:>8.2}  p99.9 {:>8.2}  max {:>9.2}  mean {:>8.2}",
            p.n, p.p50_us, p.p99_us, p.p999_us, p.max_us, p.mean_us
        );
    };
    println!("N = {} clones (full check on update: {}), microseconds:", r.n_clones, r.full_check_on_update);
    line("propagate", &r.propagate);
    line("clone_pose", &r.clone_pose);
    line("update_segment", &r.update_segment);
    line("update_zero_vel", &r.update_zero_velocity);
    line("check_health", &r.check_health);
}

fn main() -> Result<()> {
    let mut samples = 400_000usize;
    let mut json: Option<String> = None;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--samples" => samples = args.next().context("--samples needs a value")?.parse().context("--samples")?,
            "--json" => json = Some(args.next().context("--json needs a path")?),
            other => {
                bail!("unknown argument {other}; usage: ekf_bench [--samples N] [--json PATH]")
            }
        }
    }
    if samples < 10 * STRIDE {
        bail!("--samples must be at least {}", 10 * STRIDE);
    }
    println!("EKF cost, {samples} samples at 200 Hz, one clone + segment update every {STRIDE} samples");
    let mut rows = Vec::new();
    for full in [true, false] {
        rows.push(bench::<4>(samples, full)?);
        rows.push(bench::<8>(samples, full)?);
        rows.push(bench::<16>(samples, full)?);
    }
    for r in &rows {
        print_row(r);
    }
    if let Some(path) = json {
        std::fs::write(&path, serde_json::to_string_pretty(&rows)?).with_context(|| format!("writing {path}"))?;
        println!("wrote {path}");
    }
    Ok(())
}
