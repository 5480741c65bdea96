//! On-device adaptation costs on this machine, every iteration recorded:
//! - one train step (batch B, Adam in the graph) and one evaluation step (lr = 0);
//! - the calibrated router's mismatch score of one buffered window;
//! - one update round with M = 64 (scores of the whole buffer, Top-M, ceil(M / B) steps, as many
//!   rehearsal steps on the bundle's source anchors, guard on held-back rows and anchors);
//! - the real-time inference path (pipeline paced at the IMU rate) with and without the
//!   adaptation thread running rounds beside it: per-sample latency from the sample's due time
//!   to its pose, and deadline misses.
//!
//! ```sh
//! cargo run --release -p mosaic-benches --bin adapt_bench -- [--steps 100] [--rounds 20]
//!     [--realtime-s 30] [--deadline-ms 20] [--out out/bench/adapt_bench.json]
//! ```

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use mosaic_benches::{percentiles, Percentiles};
use mosaic_runtime::adapt::offline::{collect_windows, LabelSource};
use mosaic_runtime::adapt::rng::SplitMix;
use mosaic_runtime::adapt::{
    reference_from_gt, Learner, LearnerConfig, MismatchScorer, OnlineAdaptation, OnlineConfig, ReferenceNoise,
    TrainStep,
};
use mosaic_runtime::bundle::Bundle;
use mosaic_runtime::model::{ModelOptions, MosaicModel};
use mosaic_runtime::onnx::{OrtConfig, OrtRuntime};
use mosaic_runtime::pipeline::{Pipeline, PipelineConfig};
use mosaic_runtime::sequence::Sequence;
use serde::Serialize;

struct Args {
    model: PathBuf,
    steps: usize,
    rounds: usize,
    realtime_s: f64,
    deadline_ms: f64,
    threads: usize,
    out: Option<PathBuf>,
}

fn parse_args() -> Result<Args> {
    let mut a = Args {
        model: PathBuf::from("models/mosaic-v1"),
        steps: 100,
        rounds: 20,
        realtime_s: 30.0,
        deadline_ms: 20.0,
        threads: 1,
        out: None,
    };
    let mut it = std::env::args().skip(1);
    while let Some(k) = it.next() {
        let mut v = || it.next().with_context(|| format!("{k} needs a value"));
        match k.as_str() {
            "--model" => a.model = PathBuf::from(v()?),
            "--steps" => a.steps = v()?.parse()?,
            "--rounds" => a.rounds = v()?.parse()?,
            "--realtime-s" => a.realtime_s = v()?.parse()?,
            "--deadline-ms" => a.deadline_ms = v()?.parse()?,
            "--threads" => a.threads = v()?.parse()?,
            "--out" => a.out = Some(PathBuf::from(v()?)),
            "--bench" => {}
            other => {
                bail!("unknown argument {other} (--model --steps --rounds --realtime-s --deadline-ms --threads --out)")
            }
        }
    }
    Ok(a)
}

#[derive(Debug, Serialize)]
struct RealTime {
    adaptation_running: bool,
    sequence: String,
    stream_s: f64,
    samples: usize,
    windows: u64,
    deadline_ms: f64,
    deadline_misses: u64,
    /// Samples processed while an update round ran on the other thread, and misses among them.
    samples_during_rounds: u64,
    windows_during_rounds: u64,
    deadline_misses_during_rounds: u64,
    rounds: u32,
    latency: Percentiles,
    window_compute: Percentiles,
}

#[derive(Debug, Serialize)]
struct Report {
    machine: String,
    ort_threads: usize,
    bundle: String,
    batch: usize,
    theta_len: usize,
    cache_len: usize,
    buffered_windows: usize,
    train_step: Percentiles,
    eval_step: Percentiles,
    mismatch_score_per_window: Percentiles,
    round_m64: Percentiles,
    round_m64_steps: u32,
    round_m64_score_s_mean: f64,
    round_m64_guard_s_mean: f64,
    realtime_without_adaptation: RealTime,
    realtime_with_adaptation: RealTime,
}

fn load(path: &Path) -> Result<Sequence> {
    Sequence::load(path, None).with_context(|| format!("loading {}", path.display()))
}

fn cfg_for(seq: &Sequence) -> PipelineConfig {
    let mut c = PipelineConfig { carrier: seq.carrier.unwrap_or(3), ..PipelineConfig::default() };
    c.ekf.gravity_mps2 = seq.gravity_mps2;
    c
}

/// The pipeline paced at the IMU rate over `seq` (first `seconds`), optionally with online
/// adaptation beside it.
fn realtime(
    rt: &OrtRuntime,
    bundle: &Bundle,
    seq: &Sequence,
    seconds: f64,
    deadline_ms: f64,
    adapt: bool,
) -> Result<RealTime> {
    let gt = seq.gt.as_ref().context("ground truth")?;
    let model = MosaicModel::new(rt, bundle, ModelOptions { adapter: true, theta: None })?;
    let mut p: Pipeline = Pipeline::new(Some(model), cfg_for(seq))?;
    if let Some(state) = seq.initial_state() {
        p.init_at(&state)?;
    }
    let online = if adapt {
        let cfg = OnlineConfig {
            learner: LearnerConfig { carrier: seq.carrier.unwrap_or(3), ..LearnerConfig::default() },
            slots: 16,
            ..OnlineConfig::default()
        };
        Some(OnlineAdaptation::start(rt, bundle, cfg)?)
    } else {
        None
    };
    let (handle, mut feed) = match online {
        Some((h, f)) => (Some(h), Some(f)),
        None => (None, None),
    };
    let n = ((seconds * 200.0) as usize).min(seq.imu.len());
    let noise = ReferenceNoise::default();
    let mut rng = SplitMix::new(3);
    let mut lat: Vec<u64> = Vec::with_capacity(n);
    let mut win: Vec<u64> = Vec::with_capacity(n / 200 + 4);
    let (mut misses, mut in_round, mut misses_in_round, mut windows_in_round) = (0u64, 0u64, 0u64, 0u64);
    let deadline_ns = (deadline_ms * 1e6) as u64;
    let t_first = seq.imu[0].t_ns;
    let start = Instant::now();
    for (i, s) in seq.imu.iter().enumerate().take(n) {
        let due = start + Duration::from_nanos((s.t_ns - t_first).max(0) as u64);
        let now = Instant::now();
        if due > now {
            std::thread::sleep(due - now);
        }
        let busy = handle.as_ref().is_some_and(|h| h.round_in_progress());
        let r0 = handle.as_ref().map_or(0, |h| h.rounds_done());
        if let Some(f) = feed.as_mut() {
            if i % 10 == 0 {
                f.push_reference(reference_from_gt(&gt[i], &noise, &mut rng));
            }
        }
        let w0 = p.counters().windows;
        let t = Instant::now();
        p.push(s);
        let push_ns = t.elapsed().as_nanos() as u64;
        if let Some(f) = feed.as_mut() {
            f.after_push(&mut p)?;
        }
        let l = Instant::now().saturating_duration_since(due).as_nanos() as u64;
        lat.push(l);
        let during = busy || handle.as_ref().is_some_and(|h| h.round_in_progress() || h.rounds_done() != r0);
        in_round += u64::from(during);
        if l > deadline_ns {
            misses += 1;
            misses_in_round += u64::from(during);
        }
        if p.counters().windows != w0 {
            win.push(push_ns);
            windows_in_round += u64::from(during);
        }
    }
    let rounds = handle.as_ref().map_or(0, |h| h.rounds_done());
    if let Some(h) = handle {
        h.finish()?;
    }
    Ok(RealTime {
        adaptation_running: adapt,
        sequence: seq.name.clone(),
        stream_s: n as f64 / 200.0,
        samples: n,
        windows: p.counters().windows,
        deadline_ms,
        deadline_misses: misses,
        samples_during_rounds: in_round,
        windows_during_rounds: windows_in_round,
        deadline_misses_during_rounds: misses_in_round,
        rounds,
        latency: percentiles(&mut lat),
        window_compute: percentiles(&mut win),
    })
}

fn main() -> Result<()> {
    let a = parse_args()?;
    let rt = OrtRuntime::new(OrtConfig { intra_threads: a.threads, ..OrtConfig::default() })?;
    let bundle = Bundle::load(&a.model)?;
    let m = &bundle.manifest;
    let root = a.model.parent().and_then(Path::parent).map(Path::to_path_buf).unwrap_or_default();
    let data = |name: &str| root.join("data/eval").join(name);

    // A buffer of real windows (labels from ground truth): two sequences give > 200 windows.
    eprintln!("filling the buffer from euroc_V1_01_easy and sim_quadruped_eval ...");
    let mut learner = Learner::new(&rt, &bundle, LearnerConfig { carrier: 3, top_m: 64, ..LearnerConfig::default() })?;
    // As the demonstration and online adaptation run by default: with the bundle's source anchors
    // (one rehearsal step per target step, anchor guard).
    eprintln!("source anchors: {} windows", learner.use_bundle_anchors(&rt, &bundle)?);
    let mut rng = SplitMix::new(1);
    let noise = ReferenceNoise { velocity_sigma_mps: 0.0, yaw_sigma_rad: 0.0 };
    for name in ["euroc_V1_01_easy", "sim_quadruped_eval"] {
        let s = load(&data(name))?;
        let model = MosaicModel::new(&rt, &bundle, ModelOptions { adapter: true, theta: None })?;
        let labels = LabelSource::GroundTruth { noise: &noise, rng: &mut rng };
        collect_windows(&s, model, cfg_for(&s), m.rate_hz, &mut learner, labels)?;
    }
    let buffered = learner.buffer().train_len();
    if buffered < 64 {
        bail!("only {buffered} windows buffered");
    }

    // Train and evaluation steps on batches drawn from the buffer.
    eprintln!("train steps ({}) ...", a.steps);
    let mut ts = TrainStep::new(&rt, &bundle)?;
    let b = ts.batch();
    let load_batch = |ts: &mut TrainStep, k: usize| -> Result<()> {
        for j in 0..b {
            let (c, l, _) = learner.buffer().row((k * b + j) % buffered).context("row")?;
            ts.set_row(j, c, l)?;
        }
        Ok(())
    };
    for k in 0..3 {
        load_batch(&mut ts, k)?;
        ts.train(1e-3)?;
    }
    let mut train_ns = Vec::with_capacity(a.steps);
    for k in 0..a.steps {
        load_batch(&mut ts, k)?;
        let t = Instant::now();
        ts.train(1e-3)?;
        train_ns.push(t.elapsed().as_nanos() as u64);
    }
    let mut eval_ns = Vec::with_capacity(a.steps / 2 + 1);
    for k in 0..a.steps / 2 + 1 {
        load_batch(&mut ts, k)?;
        let t = Instant::now();
        ts.evaluate()?;
        eval_ns.push(t.elapsed().as_nanos() as u64);
    }

    eprintln!("mismatch scores ...");
    let mut scorer = MismatchScorer::new(&rt, &bundle)?;
    let mut score_ns = Vec::with_capacity(buffered * 2);
    for k in 0..buffered * 2 {
        let (c, _, _) = learner.buffer().row(k % buffered).context("row")?;
        let t = Instant::now();
        scorer.mismatch(c, 3)?;
        score_ns.push(t.elapsed().as_nanos() as u64);
    }

    eprintln!("update rounds, M = 64 ({}) ...", a.rounds);
    learner.round()?;
    let mut round_ns = Vec::with_capacity(a.rounds);
    let (mut steps, mut score_s, mut guard_s) = (0, 0.0, 0.0);
    for _ in 0..a.rounds {
        let t = Instant::now();
        let r = learner.round()?;
        round_ns.push(t.elapsed().as_nanos() as u64);
        steps = r.steps;
        score_s += r.score_time_s;
        guard_s += r.guard_time_s;
    }

    let rt_seq = load(&data("sim_vehicle_eval"))?;
    eprintln!("real time without adaptation ({:.0} s) ...", a.realtime_s);
    let base = realtime(&rt, &bundle, &rt_seq, a.realtime_s, a.deadline_ms, false)?;
    eprintln!("real time with the adaptation thread ({:.0} s) ...", a.realtime_s);
    let with = realtime(&rt, &bundle, &rt_seq, a.realtime_s, a.deadline_ms, true)?;

    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    let report = Report {
        machine: format!("{} CPU cores available ({})", cores, std::env::consts::ARCH),
        ort_threads: a.threads,
        bundle: m.name.clone(),
        batch: b,
        theta_len: m.theta_len,
        cache_len: m.cache.len,
        buffered_windows: buffered,
        train_step: percentiles(&mut train_ns),
        eval_step: percentiles(&mut eval_ns),
        mismatch_score_per_window: percentiles(&mut score_ns),
        round_m64: percentiles(&mut round_ns),
        round_m64_steps: steps,
        round_m64_score_s_mean: score_s / a.rounds.max(1) as f64,
        round_m64_guard_s_mean: guard_s / a.rounds.max(1) as f64,
        realtime_without_adaptation: base,
        realtime_with_adaptation: with,
    };
    let json = serde_json::to_string_pretty(&report)?;
    println!("{json}");
    if let Some(out) = &a.out {
        if let Some(d) = out.parent() {
            std::fs::create_dir_all(d)?;
        }
        std::fs::write(out, json + "\n")?;
        eprintln!("wrote {}", out.display());
    }
    let ms = |p: &Percentiles| {
        format!("p50 {:.2} / p99 {:.2} / max {:.2} ms", p.p50_us / 1e3, p.p99_us / 1e3, p.max_us / 1e3)
    };
    eprintln!("train step (B = {b})       {}", ms(&report.train_step));
    eprintln!("eval step                  {}", ms(&report.eval_step));
    eprintln!("mismatch score / window    {}", ms(&report.mismatch_score_per_window));
    eprintln!("round, M = 64 ({} steps)    {}", steps, ms(&report.round_m64));
    for r in [&report.realtime_without_adaptation, &report.realtime_with_adaptation] {
        eprintln!(
            "real time, adaptation {:<5}: {} samples ({} during rounds, {} windows during rounds, {} rounds), misses > {} ms: {}, latency {}",
            r.adaptation_running,
            r.samples,
            r.samples_during_rounds,
            r.windows_during_rounds,
            r.rounds,
            r.deadline_ms,
            r.deadline_misses,
            ms(&r.latency)
        );
    }
    Ok(())
}
