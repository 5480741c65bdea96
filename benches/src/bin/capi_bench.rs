//! What the C interface costs: the same full pipeline (network inline, bundle calibration and
//! yaw averaging, EuRoC V1_01's 28,940 samples) pushed through `mosaic_pipeline_push` (the
//! exported C function, called from Rust: pointer checks, the panic guard, the pose copy into
//! `MosaicPose`) and through `Pipeline::push` directly. Alternating runs, one thread pinned to
//! the first allowed CPU; prints each path's median time per sample over the runs and their
//! ratio.
//!
//! Usage: `cargo run --release -p mosaic-benches --bin capi_bench [-- --runs 7]`

use std::time::Instant;

use anyhow::{bail, Context, Result};
use mosaic_runtime::bundle::Bundle;
use mosaic_runtime::imu::ImuSample;
use mosaic_runtime::model::{ModelOptions, MosaicModel};
use mosaic_runtime::onnx::{OrtConfig, OrtRuntime};
use mosaic_runtime::pipeline::{Pipeline, PipelineConfig};
use mosaic_runtime::sequence::Sequence;

/// The bundle and the sequence, under the repository root.
const BUNDLE: &str = "models/mosaic-v1";
const SEQUENCE: &str = "data/eval/euroc_V1_01_easy";

/// `path` under the repository root (found from this crate's folder, so that the binary runs
/// from any working directory).
fn in_repo(path: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(path)
}
/// The drone carrier (index into `CARRIERS`).
const DRONE: usize = 3;

/// Seconds per sample of one replay through `Pipeline::push`, and the poses it gave.
fn rust_run(rt: &OrtRuntime, bundle: &Bundle, imu: &[ImuSample]) -> Result<(f64, usize)> {
    let model = MosaicModel::for_bundle(rt, bundle, ModelOptions { adapter: false, theta: None }, true)?;
    let cfg = PipelineConfig { carrier: DRONE, ..PipelineConfig::default() }.with_bundle_calibration(bundle);
    let mut p: Pipeline = Pipeline::new(Some(model), cfg)?;
    let t0 = Instant::now();
    let poses = imu.iter().filter(|s| p.push(s).is_some()).count();
    Ok((t0.elapsed().as_secs_f64() / imu.len() as f64, poses))
}

/// The same through the C interface.
fn c_run(imu: &[ImuSample]) -> Result<(f64, usize)> {
    let mut p = mosaic_edge::open(&mosaic_edge::Options::new(in_repo(BUNDLE), "drone")).map_err(anyhow::Error::msg)?;
    let mut pose = mosaic_edge::MosaicPose::default();
    let t0 = Instant::now();
    let mut poses = 0;
    for s in imu {
        let (acc, gyro): ([f64; 3], [f64; 3]) = (s.acc().into(), s.gyro().into());
        // SAFETY: a pipeline from `open`, three doubles each, one pose.
        let r = unsafe { mosaic_edge::mosaic_pipeline_push(&mut p, s.t_ns, acc.as_ptr(), gyro.as_ptr(), &mut pose) };
        if r == mosaic_edge::MOSAIC_ERROR {
            bail!("mosaic_pipeline_push failed at t_ns {}", s.t_ns);
        }
        poses += usize::from(r == mosaic_edge::MOSAIC_POSE);
    }
    Ok((t0.elapsed().as_secs_f64() / imu.len() as f64, poses))
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> Result<()> {
    let mut runs = 7usize;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--runs" => runs = args.next().context("--runs needs a value")?.parse().context("--runs")?,
            other => bail!("unknown argument {other}; usage: capi_bench [--runs N]"),
        }
    }
    if runs == 0 {
        bail!("--runs must be at least 1");
    }
    let cpu = *mosaic_sched::allowed_cpus().first().context("no CPU")?;
    mosaic_sched::pin_current_thread(&[cpu]).map_err(anyhow::Error::msg)?;
    let seq = Sequence::load(in_repo(SEQUENCE), None)?;
    let rt = OrtRuntime::new(OrtConfig::default())?;
    let bundle = Bundle::load(in_repo(BUNDLE))?;
    println!(
        "C interface against Pipeline::push: {} ({} samples), {runs} alternating runs of each, CPU {cpu}",
        seq.name,
        seq.imu.len()
    );
    let (mut rust, mut c) = (Vec::with_capacity(runs), Vec::with_capacity(runs));
    for k in 0..runs {
        let (r, rust_poses) = rust_run(&rt, &bundle, &seq.imu)?;
        let (x, c_poses) = c_run(&seq.imu)?;
        if rust_poses != c_poses {
            bail!("run {k}: {rust_poses} poses through Pipeline::push, {c_poses} through the C interface");
        }
        println!("  run {k}: Pipeline::push {:.3} us/sample, mosaic_pipeline_push {:.3} us/sample", r * 1e6, x * 1e6);
        rust.push(r);
        c.push(x);
    }
    let (r, x) = (median(&mut rust), median(&mut c));
    println!("median: Pipeline::push {:.3} us/sample, mosaic_pipeline_push {:.3} us/sample", r * 1e6, x * 1e6);
    println!("ratio C interface / Rust: {:.3}", x / r);
    Ok(())
}
