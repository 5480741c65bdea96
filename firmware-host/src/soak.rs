//! `mosaic soak`: hours of simulated IMU stream (moving and stationary segments, injected faults)
//! through the full pipeline at full speed; reports RSS over time, heap allocations after
//! start-up, events and the error against the simulated ground truth.
//!
//! The stream: a planar carrier that alternates still periods (10-60 s) with drives (1-5 min) at
//! 0.5-2.5 m/s with turns, speed changes ramped over 2 s; exact IMU from the kinematics plus white
//! noise and a constant bias. Every 5 simulated minutes one fault is injected, cycling through
//! the ten of the README's bad-input policy, so that one simulated hour has each: NaN sample,
//! duplicate timestamp, out-of-order sample, 200 ms gap, 3 s stall, 20-sample saturation burst,
//! a sample stamped 1000 s ahead, a reading beyond any IMU's range, a clock restarted 60 s
//! back (every later timestamp with it), gyro bias jump.

use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use mosaic_runtime::imu::ImuSample;
use mosaic_runtime::inference_worker::{InferenceWorker, Submit, WorkerCounters};
use mosaic_runtime::pipeline::{Pipeline, PipelineConfig, PipelineCounters, PoseEstimate};
use nalgebra::{UnitQuaternion, Vector3};
use serde::Serialize;

use crate::replay::{open_model, ReplayOptions};

/// Arguments of `mosaic soak`.
#[derive(Debug, Clone, clap::Args)]
pub struct SoakArgs {
    /// Simulated duration, hours.
    #[arg(long, default_value_t = 24.0)]
    pub hours: f64,
    #[arg(long, default_value = "models/mosaic-v1")]
    pub model: PathBuf,
    /// Output folder (soak_report.json, soak.md).
    #[arg(long, default_value = "out/soak")]
    pub out: PathBuf,
    /// Random seed of the stream.
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Expected carrier.
    #[arg(long, default_value = "vehicle")]
    pub carrier: String,
    /// Run the network on an inference worker thread, as `mosaic serve` does: each window is
    /// handed over at its due sample and its result applied before the next sample, so the
    /// stream still runs at full speed and the trajectory is the inline one (the thread hand-off
    /// and its buffers are what the run exercises for hours).
    #[arg(long)]
    pub worker: bool,
}

/// Simulated seconds before the RSS baseline is read and allocations are counted.
const WARMUP_S: f64 = 300.0;

/// The pipeline and, with `--worker`, the thread its network runs on.
struct Estimator {
    pipe: Pipeline,
    worker: Option<InferenceWorker>,
}

impl Estimator {
    /// Pushes one sample; a window that falls due goes to the worker and its result is applied
    /// before this returns (the pose returned is the one before the update, as inline's is
    /// after it: the next sample's pose carries the update either way).
    fn push(&mut self, s: &ImuSample) -> Result<Option<PoseEstimate>> {
        let pose = self.pipe.push(s);
        if let Some(w) = self.worker.as_mut() {
            if w.submit(&self.pipe) == Submit::Submitted {
                w.wait_idle();
                w.poll_apply(&mut self.pipe)?;
            }
        }
        Ok(pose)
    }
}

/// A small deterministic generator (SplitMix64), so the stream never allocates.
struct Rng(u64);
impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    fn normal(&mut self) -> f64 {
        let u1 = self.uniform(1e-12, 1.0);
        let u2 = self.uniform(0.0, 1.0);
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }
}

/// Planar kinematics integrated at the IMU rate; IMU readings from the exact derivatives.
struct Stream {
    rng: Rng,
    t_s: f64,
    p: Vector3<f64>,
    yaw: f64,
    speed: f64,
    target_speed: f64,
    yaw_rate: f64,
    segment_left_s: f64,
    moving: bool,
    bias_gyro: Vector3<f64>,
    bias_acc: Vector3<f64>,
}

const DT: f64 = 0.005;

impl Stream {
    fn new(seed: u64) -> Self {
        let mut rng = Rng(seed);
        let bias_gyro = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.002;
        let bias_acc = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.02;
        Self {
            rng,
            t_s: 0.0,
            p: Vector3::zeros(),
            yaw: 0.0,
            speed: 0.0,
            target_speed: 0.0,
            yaw_rate: 0.0,
            segment_left_s: 20.0,
            moving: false,
            bias_gyro,
            bias_acc,
        }
    }

    /// Advances one sample; returns the IMU sample and the true position after it.
    fn step(&mut self) -> (ImuSample, Vector3<f64>, UnitQuaternion<f64>) {
        self.segment_left_s -= DT;
        if self.segment_left_s <= 0.0 {
            self.moving = !self.moving;
            if self.moving {
                self.segment_left_s = self.rng.uniform(60.0, 300.0);
                self.target_speed = self.rng.uniform(0.5, 2.5);
            } else {
                self.segment_left_s = self.rng.uniform(10.0, 60.0);
                self.target_speed = 0.0;
            }
        }
        if self.moving && self.rng.uniform(0.0, 1.0) < DT / 8.0 {
            self.yaw_rate = self.rng.uniform(-0.25, 0.25);
        }
        if !self.moving || self.speed < 0.2 {
            self.yaw_rate *= 0.98;
        }
        // Speed ramps at up to 1.25 m/s^2 (a 2.5 m/s change in 2 s).
        let dv = (self.target_speed - self.speed).clamp(-1.25 * DT, 1.25 * DT);
        let along = dv / DT;
        self.speed += dv;
        let w = if self.speed > 0.05 { self.yaw_rate } else { 0.0 };
        let heading = Vector3::new(self.yaw.cos(), self.yaw.sin(), 0.0);
        let normal = Vector3::new(-self.yaw.sin(), self.yaw.cos(), 0.0);
        let acc_w = heading * along + normal * (self.speed * w);
        let q = UnitQuaternion::from_euler_angles(0.0, 0.0, self.yaw);
        let f_b = q.inverse() * (acc_w + Vector3::new(0.0, 0.0, 9.81));
        let noise_a = Vector3::new(self.rng.normal(), self.rng.normal(), self.rng.normal()) * 0.03;
        let noise_g = Vector3::new(self.rng.normal(), self.rng.normal(), self.rng.normal()) * 0.003;
        let a = f_b + self.bias_acc + noise_a;
        let g = Vector3::new(0.0, 0.0, w) + self.bias_gyro + noise_g;
        let s = ImuSample::new((self.t_s * 1e9).round() as i64, [a.x, a.y, a.z], [g.x, g.y, g.z]);
        // Truth after this sample (same integration convention as the filter: midpoint).
        self.p += heading * (self.speed - 0.5 * dv) * DT;
        self.yaw += w * DT;
        self.t_s += DT;
        (s, self.p, q)
    }
}

/// One row of the time series.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct SoakPoint {
    pub sim_hours: f64,
    pub rss_kib: u64,
    pub allocations_after_init: u64,
    pub position_error_m: f64,
}

/// The soak report.
#[derive(Debug, Clone, Serialize)]
pub struct SoakReport {
    /// Simulated hours run: `hours_requested`, or fewer when a signal stopped the run.
    pub hours: f64,
    /// `--hours`.
    pub hours_requested: f64,
    /// "SIGINT", "SIGTERM" or "SIGHUP" when a signal stopped the run before `hours_requested`
    /// (the report then covers the hours run); null otherwise.
    pub stopped_by: Option<&'static str>,
    pub wall_s: f64,
    pub samples: u64,
    pub realtime_factor: f64,
    pub rss_kib_after_warmup: u64,
    pub rss_kib_end: u64,
    pub rss_growth_kib_after_warmup: i64,
    pub allocations_after_init: u64,
    pub faults_injected: u64,
    pub counters: PipelineCounters,
    /// Where the network ran: `inline` or `worker` (`--worker`).
    pub network: &'static str,
    /// The worker's counters (`--worker` only).
    pub worker: Option<WorkerCounters>,
    pub final_position_error_m: f64,
    pub max_position_error_m: f64,
    pub final_distance_m: f64,
    pub non_finite_poses: u64,
    /// Why the gyroscope did not look like rad/s, had the pipeline said so (it should not: the
    /// soak's IMU is in rad/s); absent otherwise.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gyro_units_suspect: Option<mosaic_runtime::units::GyroUnitsEvidence>,
    pub series: Vec<SoakPoint>,
    pub command: String,
}

/// Runs the soak.
pub fn run(args: &SoakArgs, rt: &mosaic_runtime::onnx::OrtRuntime) -> Result<SoakReport> {
    // The memory figures are taken from the end of the warm-up on: a run shorter than twice the
    // warm-up has too little after it (and with none, the "growth" was the start-up's).
    if args.hours.is_nan() || args.hours * 3600.0 < 2.0 * WARMUP_S {
        bail!(
            "--hours {}: at least {:.3} (the first {WARMUP_S} simulated seconds are the warm-up)",
            args.hours,
            2.0 * WARMUP_S / 3600.0
        );
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    // A long run stopped by Ctrl-C or SIGTERM still reports the hours it ran.
    crate::stop::install().context("installing the SIGINT / SIGTERM / SIGHUP handler")?;
    let carrier =
        mosaic_runtime::bundle::CARRIERS.iter().position(|c| *c == args.carrier).context("unknown carrier")?;
    let opts = ReplayOptions::quiet(&args.model, None);
    let (bundle, model) = open_model(rt, &opts)?;
    let cfg = PipelineConfig { carrier, ..PipelineConfig::default() }.with_bundle_calibration(&bundle);
    let mut pipe = if args.worker {
        let pipe = Pipeline::new(None, cfg.for_model_elsewhere(&model))?;
        Estimator { pipe, worker: Some(InferenceWorker::new(model)?) }
    } else {
        Estimator { pipe: Pipeline::new(Some(model), cfg)?, worker: None }
    };
    let mut stream = Stream::new(args.seed);
    let total = (args.hours * 3600.0 / DT) as u64;
    let every = (600.0 / DT) as u64; // 10 simulated minutes
    let fault_every = every / 2;
    let mut series = Vec::with_capacity((total / every + 2) as usize);
    let mut allocs_inside = 0u64;
    let mut faults = 0u64;
    let mut non_finite = 0u64;
    let mut last_err = 0f64;
    let mut max_err = 0f64;
    let mut distance = 0f64;
    let mut last_truth = Vector3::zeros();
    let mut frame_offset: Option<(Vector3<f64>, Vector3<f64>)> = None;
    let mut stall_left = 0u64;
    // How far the stream's clock has been set back by the injected restarts, ns.
    let mut clock_back_ns = 0i64;
    let mut rss_warm = 0u64;
    let warmup = (WARMUP_S / DT) as u64;
    let t0 = Instant::now();
    let mut prev_sample: Option<ImuSample> = None;
    let (mut samples, mut stopped_by) = (total, None);
    for k in 0..total {
        if let Some(signal) = crate::stop::requested() {
            if k <= warmup {
                bail!("stopped by {signal} within the {WARMUP_S} s warm-up: nothing to report");
            }
            eprint!("\n[soak] {signal}: stopping, the report covers the {:.2} h simulated", k as f64 * DT / 3600.0);
            (samples, stopped_by) = (k, Some(signal));
            break;
        }
        let (mut s, truth, _q) = stream.step();
        s.t_ns -= clock_back_ns;
        distance += (truth - last_truth).norm();
        last_truth = truth;
        if stall_left > 0 {
            stall_left -= 1;
            continue;
        }
        // Fault injection, cycling every 5 simulated minutes (offset 2.5 min).
        let kind = (k / fault_every) % FAULT_KINDS;
        if k % fault_every == fault_every / 2 {
            faults += 1;
            match kind {
                0 => s.acc_mps2[0] = f64::NAN,
                1 => {
                    if let Some(p) = prev_sample {
                        push_counted(&mut pipe, &p, &mut allocs_inside)?;
                    }
                }
                2 => {
                    let mut old = s;
                    old.t_ns -= 50_000_000;
                    push_counted(&mut pipe, &old, &mut allocs_inside)?;
                }
                3 => stall_left = 40,
                4 => stall_left = 600,
                5 => stream_saturate(&mut s),
                6 => s.t_ns += 1_000_000_000_000,
                7 => s.acc_mps2[0] = 5000.0,
                8 => {
                    clock_back_ns += 60_000_000_000;
                    s.t_ns -= 60_000_000_000;
                }
                _ => stream.bias_gyro.z += 0.01,
            }
        }
        if kind == 5 && k % fault_every > fault_every / 2 && k % fault_every < fault_every / 2 + 20 {
            stream_saturate(&mut s);
        }
        prev_sample = Some(s);
        let a0 = crate::alloc_count::allocations();
        let pose = pipe.push(&s)?;
        if k > warmup {
            allocs_inside += crate::alloc_count::allocations() - a0;
        }
        if let Some(p) = pose {
            if !(p.p_w_m.iter().all(|v| v.is_finite()) && p.q_wb.coords.iter().all(|v| v.is_finite())) {
                non_finite += 1;
                continue;
            }
            // The filter's world frame starts where static initialisation put it (origin, yaw 0).
            let (po, to) = *frame_offset.get_or_insert((p.p_w_m, truth));
            last_err = ((p.p_w_m - po) - (truth - to)).norm();
            max_err = max_err.max(last_err);
        }
        if k == warmup {
            rss_warm = crate::alloc_count::rss_kib();
        }
        if k % every == 0 {
            let point = SoakPoint {
                sim_hours: k as f64 * DT / 3600.0,
                rss_kib: crate::alloc_count::rss_kib(),
                allocations_after_init: allocs_inside,
                position_error_m: last_err,
            };
            eprint!(
                "\r[soak] {:.2} / {:.1} h simulated, RSS {} KiB, allocations after init {}, error {:.1} m   ",
                point.sim_hours, args.hours, point.rss_kib, allocs_inside, last_err
            );
            series.push(point);
        }
    }
    eprintln!();
    let wall_s = t0.elapsed().as_secs_f64();
    let rss_end = crate::alloc_count::rss_kib();
    let hours = if stopped_by.is_some() { samples as f64 * DT / 3600.0 } else { args.hours };
    let report = SoakReport {
        hours,
        hours_requested: args.hours,
        stopped_by,
        wall_s,
        samples,
        realtime_factor: hours * 3600.0 / wall_s.max(1e-9),
        rss_kib_after_warmup: rss_warm,
        rss_kib_end: rss_end,
        rss_growth_kib_after_warmup: rss_end as i64 - rss_warm as i64,
        allocations_after_init: allocs_inside,
        faults_injected: faults,
        counters: pipe.pipe.counters(),
        network: if args.worker { "worker" } else { "inline" },
        worker: pipe.worker.as_ref().map(InferenceWorker::counters),
        final_position_error_m: last_err,
        max_position_error_m: max_err,
        final_distance_m: distance,
        non_finite_poses: non_finite,
        gyro_units_suspect: pipe.pipe.gyro_units_problem(),
        series,
        command: format!(
            "mosaic soak --hours {} --model {} --seed {} --carrier {}{}",
            args.hours,
            args.model.display(),
            args.seed,
            args.carrier,
            if args.worker { " --worker" } else { "" }
        ),
    };
    std::fs::write(args.out.join("soak_report.json"), serde_json::to_string_pretty(&report)? + "\n")?;
    let mut md = std::fs::File::create(args.out.join("soak.md"))?;
    writeln!(md, "# Soak run\n\n`{}`\n", report.command)?;
    if let Some(signal) = report.stopped_by {
        writeln!(
            md,
            "Stopped by {signal} after {:.2} of the {} simulated hours asked for.\n",
            report.hours, args.hours
        )?;
    }
    writeln!(md, "| simulated | wall | real-time factor | RSS after warm-up | RSS growth | allocations after init | faults injected | non-finite poses | final error | distance |")?;
    writeln!(md, "|---|---|---|---|---|---|---|---|---|---|")?;
    writeln!(
        md,
        "| {:.1} h | {:.0} s | {:.0}x | {} KiB | {} KiB | {} | {} | {} | {:.1} m | {:.0} m |",
        report.hours,
        report.wall_s,
        report.realtime_factor,
        report.rss_kib_after_warmup,
        report.rss_growth_kib_after_warmup,
        report.allocations_after_init,
        report.faults_injected,
        report.non_finite_poses,
        report.final_position_error_m,
        report.final_distance_m
    )?;
    writeln!(md, "\nCounters: `{}`", serde_json::to_string(&report.counters)?)?;
    if let Some(w) = &report.worker {
        writeln!(md, "\nInference worker: `{}`", serde_json::to_string(w)?)?;
    }
    Ok(report)
}

/// Pushes a fault sample (its pose, if any, is not scored), counting allocations.
fn push_counted(pipe: &mut Estimator, s: &ImuSample, allocs: &mut u64) -> Result<()> {
    let a0 = crate::alloc_count::allocations();
    let _ = pipe.push(s)?;
    *allocs += crate::alloc_count::allocations() - a0;
    Ok(())
}

/// Kinds of fault the soak injects in turn (module docs).
const FAULT_KINDS: u64 = 10;

fn stream_saturate(s: &mut ImuSample) {
    s.acc_mps2[2] = 157.0;
}
