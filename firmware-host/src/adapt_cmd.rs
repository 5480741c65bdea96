//! `mosaic adapt` (offline fine-tuning of the adapter) and `mosaic adapt-demo` (the online
//! adaptation demonstration). Both train only the adapter (theta) through the bundle's
//! `adapter_train_step` graph; the base graphs are never written (`docs/adaptation.md`).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::Args;
use mosaic_runtime::adapt::domain::DomainShift;
use mosaic_runtime::adapt::offline::{collect_windows, LabelSource};
use mosaic_runtime::adapt::online::graph_hashes;
use mosaic_runtime::adapt::rng::SplitMix;
use mosaic_runtime::adapt::{
    read_reference_csv, reference_from_gt, CheckpointSink, FeedCounters, FinishRounds, Learner, LearnerConfig,
    OnlineAdaptation, OnlineConfig, ReferenceNoise, RoundReport,
};
use mosaic_runtime::bundle::{Bundle, CARRIERS};
use mosaic_runtime::checkpoint::Checkpoint;
use mosaic_runtime::metrics::{Metrics, TrajPoint};
use mosaic_runtime::model::{ModelOptions, MosaicModel};
use mosaic_runtime::onnx::OrtRuntime;
use mosaic_runtime::pipeline::{Pipeline, PipelineConfig, RoutingTally};
use mosaic_runtime::sequence::Sequence;
use serde::Serialize;

use crate::replay::{self, ReplayOptions, Run};
use crate::serve_record::REFERENCE_FILE;
use crate::OrtArgs;

fn carrier_of(name: Option<&str>, seq: &Sequence) -> Result<usize> {
    match name {
        Some(n) => CARRIERS
            .iter()
            .position(|c| *c == n)
            .with_context(|| format!("unknown carrier `{n}` (one of {CARRIERS:?})")),
        None => seq.carrier.with_context(|| format!("{}: carrier unknown; pass --carrier", seq.name)),
    }
}

fn pipeline_config(carrier: usize, seq: &Sequence, bundle: &Bundle) -> PipelineConfig {
    let mut cfg = PipelineConfig { carrier, ..PipelineConfig::default() }.with_bundle_calibration(bundle);
    cfg.ekf.gravity_mps2 = seq.gravity_mps2;
    cfg
}

fn init_pipeline(p: &mut Pipeline, seq: &Sequence) -> Result<()> {
    if let Some(state) = seq.initial_state() {
        p.init_at(&state)?;
    }
    Ok(())
}

fn parse_shift(name: &str, mount_deg: Option<[f64; 3]>) -> Result<Option<DomainShift>> {
    let mut s = match name {
        "none" => return Ok(None),
        "demo" => DomainShift::demo(),
        other => bail!("unknown --shift `{other}` (none, demo)"),
    };
    if let Some(m) = mount_deg {
        s.mounting_rpy_deg = m;
    }
    if !s.is_finite() {
        bail!("domain shift parameters must be finite");
    }
    Ok(Some(s))
}

// ------------------------------------------------------------------------------------------------
// Offline fine-tuning

/// Source-domain anchors of the bundle (rehearsal and source guard), shared by `adapt`,
/// `adapt-demo` and `serve`'s online adaptation. A setting left out takes the learner's default
/// ([`LearnerConfig::default`]), so the defaults are written once. The parser refuses the anchors'
/// settings together with `--no-anchors`, which would leave them unused.
#[derive(Debug, Clone, Args)]
pub struct AnchorArgs {
    /// Ignore the bundle's source-domain anchors (no rehearsal, no source guard).
    #[arg(long)]
    pub no_anchors: bool,
    /// One anchor train step after every this-many target steps (0: anchors only guard)
    /// [default: 1].
    #[arg(long, value_name = "STEPS", conflicts_with = "no_anchors")]
    anchor_every: Option<usize>,
    /// The guard rejects a round whose anchor loss exceeds its first-round value by more than this
    /// (loss units of the train-step graph) [default: 0.6].
    #[arg(long, value_name = "LOSS", conflicts_with = "no_anchors")]
    anchor_tolerance: Option<f32>,
    /// Apply the anchor tolerance to each source carrier's anchors alone as well (stricter: keeps
    /// fewer rounds, protects every source carrier, not only their mean).
    #[arg(long, conflicts_with = "no_anchors")]
    anchor_per_carrier: bool,
}

impl AnchorArgs {
    /// The learner defaults with these anchor settings (rehearsal period, tolerance, per-carrier).
    pub fn learner_defaults(&self) -> LearnerConfig {
        let d = LearnerConfig::default();
        LearnerConfig {
            anchor_every: self.anchor_every.unwrap_or(d.anchor_every),
            anchor_tolerance: self.anchor_tolerance.unwrap_or(d.anchor_tolerance),
            anchor_per_carrier: self.anchor_per_carrier,
            ..d
        }
    }

    /// The options given on the command line, by flag (empty when every one was left out): `serve`
    /// refuses them without online adaptation rather than ignore them.
    pub fn given(&self) -> Vec<&'static str> {
        [
            (self.no_anchors, "--no-anchors"),
            (self.anchor_every.is_some(), "--anchor-every"),
            (self.anchor_tolerance.is_some(), "--anchor-tolerance"),
            (self.anchor_per_carrier, "--anchor-per-carrier"),
        ]
        .into_iter()
        .filter_map(|(given, flag)| given.then_some(flag))
        .collect()
    }
}

/// `mosaic adapt`: offline fine-tuning of the adapter on target-domain sequences.
#[derive(Debug, Args)]
pub struct AdaptArgs {
    /// Model bundle folder.
    #[arg(long, default_value = "models/mosaic-v1")]
    model: PathBuf,
    /// Target-domain sequences (repeatable), labelled by their ground truth, or where they have
    /// none by the reference stream recorded beside them (`reference.csv`: a `mosaic serve
    /// --record` recording of a run with online adaptation).
    #[arg(long, required = true)]
    seq: Vec<PathBuf>,
    /// Adapter checkpoint to write (atomically, after every kept epoch).
    #[arg(long)]
    out: PathBuf,
    /// Expected carrier (vehicle, pedestrian, quadruped, drone); default: the first sequence's.
    #[arg(long)]
    carrier: Option<String>,
    /// Passes over the buffered windows. SIGINT, SIGTERM or SIGHUP stops the training after the
    /// epoch it comes in, with the checkpoint and the report of the epochs run.
    #[arg(long, default_value_t = 20)]
    epochs: u32,
    /// Adam learning rate.
    #[arg(long, default_value_t = 1e-3)]
    lr: f32,
    /// Windows per epoch, highest mismatch first (0: all).
    #[arg(long, default_value_t = 0)]
    top_m: usize,
    /// Synthetic domain shift applied to the sequences first: none, demo (the adapt-demo's).
    #[arg(long, default_value = "none")]
    shift: String,
    /// Start from this checkpoint (theta, Adam state, step) instead of the bundle's theta_init.
    #[arg(long)]
    resume: Option<PathBuf>,
    /// Most windows kept (train rows).
    #[arg(long, default_value_t = 1024)]
    capacity: usize,
    /// Every this-many-th window is held back for the guard.
    #[arg(long, default_value_t = 8)]
    held_back_every: usize,
    /// Seed of the batch order.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    #[command(flatten)]
    anchors: AnchorArgs,
    #[command(flatten)]
    ort: OrtArgs,
}

/// What `mosaic adapt` writes next to the checkpoint (`<out>.report.json`).
#[derive(Debug, Serialize)]
struct AdaptReport {
    bundle: String,
    sequences: Vec<String>,
    /// What labelled each sequence's windows: `ground truth` or its reference file.
    labels: Vec<String>,
    carrier: String,
    shift: Option<DomainShift>,
    windows: u64,
    held_back: usize,
    epochs: Vec<RoundReport>,
    /// `--epochs`: fewer were run when a signal stopped the training (`stopped_by`).
    epochs_requested: u32,
    /// "SIGINT", "SIGTERM" or "SIGHUP" when a signal stopped the training after the epoch it was
    /// in; null otherwise.
    stopped_by: Option<&'static str>,
    checkpoint: String,
    adam_step: u64,
    wall_s: f64,
}

/// `mosaic adapt`.
pub fn run_adapt(a: &AdaptArgs) -> Result<()> {
    let t0 = Instant::now();
    // A signal stops the training after the epoch it comes in, with the checkpoint and the report
    // of the epochs run.
    crate::stop::install().context("installing the SIGINT / SIGTERM / SIGHUP handler")?;
    let rt = a.ort.runtime()?;
    let bundle = Bundle::load(&a.model)?;
    let p_len = bundle.manifest.theta_len;
    let shift = parse_shift(&a.shift, None)?;
    let mut seqs = Vec::new();
    // Per sequence: the reference file that labels it, where it has no ground truth.
    let mut references = Vec::new();
    let max_gap_s = PipelineConfig::default().max_gap_s;
    for d in &a.seq {
        let s = Sequence::load(d, None)?;
        let reference = match &s.gt {
            Some(_) => None,
            None => {
                let path = d.join(REFERENCE_FILE);
                anyhow::ensure!(
                    path.exists(),
                    "{}: no ground truth (gt.csv) and no reference ({REFERENCE_FILE}, as `mosaic serve --record` writes with online adaptation) to label its windows",
                    d.display()
                );
                anyhow::ensure!(
                    shift.is_none(),
                    "{}: --shift rotates ground truth, and this sequence is labelled by its reference",
                    d.display()
                );
                let r = read_reference_csv(&path)?;
                if r.skipped_lines > 0 {
                    println!("{}: {} lines that are not reference samples skipped", path.display(), r.skipped_lines);
                }
                Some((path, r.samples))
            }
        };
        references.push(reference);
        let s = match replay::at_model_rate(&s, bundle.manifest.rate_hz, max_gap_s)? {
            Some((resampled, _)) => resampled,
            None => s,
        };
        seqs.push(match &shift {
            Some(sh) => sh.apply(&s),
            None => s,
        });
    }
    let carrier = carrier_of(a.carrier.as_deref(), &seqs[0])?;
    let cfg = LearnerConfig {
        carrier,
        top_m: a.top_m,
        lr: a.lr,
        capacity: a.capacity,
        held_back: (a.capacity / a.held_back_every.max(2)).max(8),
        held_back_every: a.held_back_every,
        seed: a.seed,
        ..a.anchors.learner_defaults()
    };
    let mut learner = Learner::new(&rt, &bundle, cfg)?;
    if !a.anchors.no_anchors {
        let n = learner.use_bundle_anchors(&rt, &bundle)?;
        if n > 0 {
            println!("source anchors: {n} windows of the bundle's training domains");
        }
    }
    if let Some(r) = &a.resume {
        learner.resume(&Checkpoint::load(r, Some(p_len))?)?;
        println!("resumed from {}", r.display());
    }
    let noise = ReferenceNoise { velocity_sigma_mps: 0.0, yaw_sigma_rad: 0.0 };
    let mut rng = SplitMix::new(a.seed);
    let mut windows = 0;
    let labelled_by: Vec<String> = references
        .iter()
        .map(|r| r.as_ref().map_or_else(|| "ground truth".to_string(), |(p, _)| p.display().to_string()))
        .collect();
    for (k, ((s, reference), by)) in seqs.iter().zip(&references).zip(&labelled_by).enumerate() {
        if let Some(signal) = crate::stop::requested() {
            // Nothing is trained yet, so nothing is written: the checkpoint would be the start.
            bail!(
                "{signal}: stopped while collecting windows ({k} of {} sequences read); nothing trained, no \
                 checkpoint written",
                seqs.len()
            );
        }
        let model =
            MosaicModel::new(&rt, &bundle, ModelOptions { adapter: true, theta: Some(learner.theta().to_vec()) })?;
        let labels = match reference {
            Some((_, refs)) => LabelSource::Reference(refs),
            None => LabelSource::GroundTruth { noise: &noise, rng: &mut rng },
        };
        let cfg = pipeline_config(carrier, s, &bundle);
        let c = collect_windows(s, model, cfg, bundle.manifest.rate_hz, &mut learner, labels)?;
        println!("{:<40} {} windows, {} labelled (by {by})", s.name, c.windows, c.added);
        windows += c.added;
    }
    if !learner.ready() {
        bail!(
            "only {} train windows collected; need at least {}",
            learner.buffer().train_len(),
            learner.config().min_train_rows
        );
    }
    let prov = format!(
        "{{\"source\":\"mosaic adapt (offline)\",\"bundle\":{:?},\"sequences\":{:?},\"carrier\":{:?},\"shift\":{:?},\"lr\":{}",
        bundle.manifest.name,
        seqs.iter().map(|s| s.name.clone()).collect::<Vec<_>>(),
        CARRIERS[carrier],
        a.shift,
        a.lr
    );
    if let Some(parent) = a.out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
    }
    let mut sink = CheckpointSink::new(&a.out, p_len, &prov)?;
    let mut epochs = Vec::new();
    let mut stopped_by = None;
    println!("epoch  rows  held  steps  train loss  held-back loss      guard      time");
    for _ in 0..a.epochs {
        if let Some(signal) = crate::stop::requested() {
            println!("{signal}: stopping after {} of {} epochs", epochs.len(), a.epochs);
            stopped_by = Some(signal);
            break;
        }
        let r = learner.round()?;
        println!(
            "{:>5} {:>5} {:>5} {:>6} {:>11.4} {:>9} -> {:<9} {:<10} {:.2} s",
            r.round,
            r.top_m,
            r.held_rows,
            r.steps,
            r.train_loss,
            fmt_opt(r.held_loss_before),
            fmt_opt(r.held_loss_after),
            format!("{:?}", r.guard),
            r.round_time_s
        );
        if r.guard.kept() {
            sink.write(&learner)?;
        }
        epochs.push(r);
    }
    if sink.writes() == 0 {
        // No epoch improved the held-back loss: write the starting state so the file exists.
        sink.write(&learner)?;
    }
    let report = AdaptReport {
        bundle: bundle.manifest.name.clone(),
        sequences: seqs.iter().map(|s| s.name.clone()).collect(),
        labels: labelled_by,
        carrier: CARRIERS[carrier].into(),
        shift,
        windows,
        held_back: learner.buffer().held_len(),
        epochs,
        epochs_requested: a.epochs,
        stopped_by,
        checkpoint: a.out.display().to_string(),
        adam_step: learner.train_step().step(),
        wall_s: t0.elapsed().as_secs_f64(),
    };
    let rpath = PathBuf::from(format!("{}.report.json", a.out.display()));
    std::fs::write(&rpath, serde_json::to_string_pretty(&report)? + "\n")?;
    println!("wrote {} (adam step {}) and {}", a.out.display(), report.adam_step, rpath.display());
    Ok(())
}

fn fmt_opt(v: Option<f32>) -> String {
    v.map_or("n/a".into(), |x| format!("{x:.4}"))
}

// ------------------------------------------------------------------------------------------------
// The demonstration

/// `mosaic adapt-demo`: the whole online-adaptation demonstration in one command.
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Output folder (adaptation_report.json, adapter.ckpt, plots, target-domain sequences).
    #[arg(long, default_value = "out/adapt-demo")]
    out: PathBuf,
    /// Model bundle folder.
    #[arg(long, default_value = "models/mosaic-v1")]
    model: PathBuf,
    /// Sequence the robot adapts on, online (before the domain shift is applied).
    #[arg(long, default_value = "data/eval/ansfl_h13")]
    adapt_seq: PathBuf,
    /// A different sequence of the same domain, for evaluation only.
    #[arg(long, default_value = "data/eval/ansfl_h15")]
    test_seq: PathBuf,
    /// The original evaluation sequences (source domain) for the forgetting check.
    #[arg(long, default_value = "data/eval")]
    source_suite: PathBuf,
    /// Skip the source-domain check (faster).
    #[arg(long)]
    no_source: bool,
    /// Mounting of the shifted IMU on the original body: roll,pitch,yaw in degrees.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true, default_values_t = [20.0, -15.0, 90.0])]
    mount_deg: Vec<f64>,
    /// The target flights flown this many times slower (1: as recorded), before the shift: 2 (the
    /// default) gives a slower airframe whose flights the base router only half recognises.
    #[arg(long, default_value_t = 2.0)]
    time_stretch: f64,
    /// Factor on the target domain's propeller vibration amplitudes (0: no vibration).
    #[arg(long, default_value_t = 1.0)]
    vibration_scale: f64,
    /// Stream speed: 1 = real time, 2 = twice as fast, 0 = as fast as possible (no deadlines).
    #[arg(long, default_value_t = 1.0)]
    speed: f64,
    /// Use only the first this-many seconds of the adaptation sequence.
    #[arg(long)]
    max_stream_s: Option<f64>,
    /// Extra rounds of buffer replay after the stream ends (the paper uses 10 extra epochs; 20
    /// gives this demonstration's 30 % criterion a margin: -31 % with 10, -47 % with 20).
    #[arg(long, default_value_t = 20)]
    replay_rounds: u32,
    /// Latency deadline per IMU sample at real time, ms (divided by --speed).
    #[arg(long, default_value_t = 20.0)]
    deadline_ms: f64,
    /// Reference (simulated odometry) rate, Hz.
    #[arg(long, default_value_t = 20.0)]
    ref_rate_hz: f64,
    /// Reference latency, s.
    #[arg(long, default_value_t = 0.1)]
    ref_latency_s: f64,
    /// Reference velocity noise, m/s (1 sigma, white).
    #[arg(long, default_value_t = 0.05)]
    ref_noise_mps: f64,
    /// Reference yaw noise, degrees (1 sigma, white).
    #[arg(long, default_value_t = 0.5)]
    ref_yaw_noise_deg: f64,
    /// Windows per round (Top-M by mismatch).
    #[arg(long, default_value_t = 64)]
    top_m: usize,
    /// Passes over the Top-M per round.
    #[arg(long, default_value_t = 1)]
    epochs_per_round: usize,
    /// Adam learning rate.
    #[arg(long, default_value_t = 1e-3)]
    lr: f32,
    /// Least time between the starts of two rounds, in stream seconds (divided by --speed).
    /// 1.25 (default): a round per new window, so the run does not depend on how fast this
    /// machine trains; 0: rounds back to back, as many as the machine manages.
    #[arg(long, default_value_t = 1.25)]
    round_interval_s: f64,
    /// The guard keeps a round's theta when the held-back loss rises by at most this fraction.
    #[arg(long, default_value_t = 0.0)]
    guard_tolerance: f32,
    /// Mismatch above which a window counts as selected (weight on the carrier below 1 - this).
    #[arg(long, default_value_t = 0.2)]
    mismatch_threshold: f32,
    /// Seed (reference noise, batch order).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Start from OUT/adapter.ckpt when it exists (default: a fresh adapter).
    #[arg(long)]
    resume: bool,
    #[command(flatten)]
    anchors: AnchorArgs,
    #[command(flatten)]
    ort: OrtArgs,
}

/// One source-domain sequence before and after adaptation.
#[derive(Debug, Serialize)]
struct SourceRow {
    sequence: String,
    carrier: String,
    ate_before_m: f64,
    ate_after_m: f64,
}

/// Timing of the inference path during the online stream.
#[derive(Debug, Default, Serialize)]
struct StreamStats {
    sequence: String,
    stream_s: f64,
    wall_s: f64,
    speed: f64,
    samples: usize,
    windows: u64,
    deadline_ms: Option<f64>,
    deadline_misses: Option<u64>,
    latency_p50_ms: Option<f64>,
    latency_p99_ms: Option<f64>,
    latency_max_ms: Option<f64>,
    /// Per-window network time on the inference thread (encoder, router, head, adapter), ms.
    window_compute_p50_ms: Option<f64>,
    window_compute_max_ms: Option<f64>,
    rounds_during_stream: u32,
    /// Samples and windows processed while an update round was running on the other thread,
    /// and the deadline misses among those samples.
    samples_during_rounds: u64,
    windows_during_rounds: u64,
    deadline_misses_during_rounds: Option<u64>,
    /// Filter updates from the network accepted / rejected during the stream.
    updates_accepted: u64,
    updates_rejected: u64,
    feed: FeedCounters,
}

/// `<out>/adaptation_report.json`.
#[derive(Debug, Serialize)]
struct DemoReport {
    ate_before_m: Option<f64>,
    ate_after_m: Option<f64>,
    ate_change: Option<f64>,
    source_ate_before_m: Option<f64>,
    source_ate_after_m: Option<f64>,
    source_ate_change: Option<f64>,
    /// Median over source sequences of ATE after / ATE before.
    source_ate_ratio_median: Option<f64>,
    base_sha256_unchanged: bool,
    selected_ratio_by_round: Vec<f32>,
    round_time_s: Vec<f64>,
    criteria: BTreeMap<String, Option<bool>>,
    note: String,
    bundle: String,
    bundle_provenance: serde_json::Value,
    carrier: String,
    domain_shift: DomainShift,
    adapt_sequence: String,
    test_sequence: String,
    adapt_sequence_ate_base_m: Option<f64>,
    adapt_sequence_ate_online_m: Option<f64>,
    loss_by_round: Vec<f32>,
    held_back_loss_by_round: Vec<Option<f32>>,
    /// Loss of the source-domain anchors after each round's steps, and at the first round.
    anchor_loss_by_round: Vec<Option<f32>>,
    anchor_loss_ref: Option<f32>,
    anchor_steps_by_round: Vec<u32>,
    guard_by_round: Vec<String>,
    new_window_selected_ratio_by_round: Vec<Option<f32>>,
    mean_mismatch_by_round: Vec<f32>,
    train_step_time_mean_s: Option<f64>,
    train_step_time_max_s: Option<f64>,
    rounds: u32,
    rounds_during_stream: u32,
    stream: StreamStats,
    source: Vec<SourceRow>,
    base_sha256_before: BTreeMap<String, String>,
    base_sha256_after: BTreeMap<String, String>,
    checkpoint: String,
    checkpoint_reloaded_matches: bool,
    settings: serde_json::Value,
    wall_s: f64,
}

fn mean(v: &[f64]) -> Option<f64> {
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

fn median(mut v: Vec<f64>) -> Option<f64> {
    v.retain(|x| x.is_finite());
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    Some(if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) })
}

fn pct(sorted_us: &[u32], q: f64) -> Option<f64> {
    if sorted_us.is_empty() {
        return None;
    }
    let i = ((q * sorted_us.len() as f64).ceil() as usize).clamp(1, sorted_us.len()) - 1;
    Some(f64::from(sorted_us[i]) / 1e3)
}

/// Replays `seq` through the pipeline (base model, or the adapter from `adapter`) and returns the
/// run and its metrics.
fn evaluate(
    rt: &OrtRuntime,
    model_dir: &Path,
    adapter: Option<&Path>,
    seq: &Sequence,
    carrier: usize,
) -> Result<(Run, Option<Metrics>)> {
    let opts = ReplayOptions::quiet(model_dir, adapter);
    let (b, model) = replay::open_model(rt, &opts)?;
    let run = replay::run_pipeline(seq, Some(model), pipeline_config(carrier, seq, &b), false)?;
    let m = replay::metrics_of(&run, seq);
    Ok((run, m))
}

/// Writes a sequence in the canonical format (`docs/contracts.md`).
fn write_canonical(dir: &Path, seq: &Sequence, original: &Path, shift: &DomainShift) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut imu = String::with_capacity(seq.imu.len() * 120);
    imu.push_str("t_ns,acc_x_mps2,acc_y_mps2,acc_z_mps2,gyro_x_rps,gyro_y_rps,gyro_z_rps\n");
    for s in &seq.imu {
        let (a, g) = (s.acc_mps2, s.gyro_rps);
        let _ = writeln!(imu, "{},{:.9},{:.9},{:.9},{:.9},{:.9},{:.9}", s.t_ns, a[0], a[1], a[2], g[0], g[1], g[2]);
    }
    std::fs::write(dir.join("imu.csv"), imu)?;
    let mut path_length = None;
    if let Some(gt) = &seq.gt {
        let mut out = String::with_capacity(gt.len() * 160);
        out.push_str("t_ns,p_x_m,p_y_m,p_z_m,q_w,q_x,q_y,q_z,v_x_mps,v_y_mps,v_z_mps\n");
        for g in gt {
            let q = g.q_wb.quaternion();
            let _ = writeln!(
                out,
                "{},{:.6},{:.6},{:.6},{:.9},{:.9},{:.9},{:.9},{:.6},{:.6},{:.6}",
                g.t_ns, g.p_w_m.x, g.p_w_m.y, g.p_w_m.z, q.w, q.i, q.j, q.k, g.v_w_mps.x, g.v_w_mps.y, g.v_w_mps.z
            );
        }
        std::fs::write(dir.join("gt.csv"), out)?;
        path_length = Some(mosaic_runtime::metrics::path_length(gt));
    }
    let orig: serde_json::Value = std::fs::read_to_string(original.join("meta.json"))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or(serde_json::Value::Null);
    let meta = serde_json::json!({
        "name": seq.name,
        "carrier": seq.carrier_name(),
        "rate_hz": 200,
        "gravity_mps2": seq.gravity_mps2,
        "duration_s": seq.duration_s(),
        "path_length_m": path_length,
        "has_ground_truth": seq.gt.is_some(),
        "init": seq.init.name(),
        "initial_state": seq.init.initial_state_json(),
        "source": {
            "dataset": orig.pointer("/source/dataset").cloned().unwrap_or(serde_json::Value::Null),
            "files": [original.display().to_string()],
            "license": orig.pointer("/source/license").cloned().unwrap_or(serde_json::Value::Null),
            "conversion": format!("mosaic adapt-demo synthetic target domain from {}: {:?}", original.display(), shift),
        },
        "notes": "Target domain for the adaptation demonstration: the flight flown slower (--time-stretch), the IMU remounted, given a low-cost error profile and hard-mounted (propeller vibration); ground-truth position and velocity unchanged, attitude is the new IMU's (R_B^W R_S^B).",
    });
    std::fs::write(dir.join("meta.json"), serde_json::to_string_pretty(&meta)? + "\n")?;
    Ok(())
}

/// The online stream: the pipeline paced at `speed` on this thread, references from ground truth
/// (noise, rate, latency), the adaptation thread training beside it.
#[allow(clippy::too_many_arguments)]
fn stream_online(
    seq: &Sequence,
    mut p: Pipeline,
    feed: &mut mosaic_runtime::adapt::AdaptFeed,
    adapt: &OnlineAdaptation,
    a: &DemoArgs,
    noise: &ReferenceNoise,
    rng: &mut SplitMix,
) -> Result<(Run, StreamStats)> {
    let gt = seq.gt.as_ref().context("the adaptation sequence needs ground truth")?;
    let n = seq.imu.len();
    let ref_every = ((200.0 / a.ref_rate_hz.max(0.1)).round() as usize).max(1);
    let lag = (a.ref_latency_s.max(0.0) * 200.0).round() as usize;
    let paced = a.speed > 0.0 && a.speed.is_finite();
    let deadline_us = (a.deadline_ms * 1e3 / if paced { a.speed } else { 1.0 }) as u64;
    let mut latency_us: Vec<u32> = Vec::with_capacity(n);
    let mut window_us: Vec<u32> = Vec::with_capacity(n / 200 + 8);
    let mut run = Run::with_capacity(n);
    let mut misses = 0u64;
    let (mut samples_in_round, mut windows_in_round, mut misses_in_round) = (0u64, 0u64, 0u64);
    let mut routing = RoutingTally::default();
    let t_first = seq.imu.first().map_or(0, |s| s.t_ns);
    let start = Instant::now();
    let mut next_progress = 5.0;
    for (i, s) in seq.imu.iter().enumerate() {
        let due =
            start + Duration::from_nanos(if paced { ((s.t_ns - t_first) as f64 / a.speed).max(0.0) as u64 } else { 0 });
        if paced {
            let now = Instant::now();
            if due > now {
                std::thread::sleep(due - now);
            }
        }
        if i >= lag && (i - lag).is_multiple_of(ref_every) {
            feed.push_reference(reference_from_gt(&gt[i - lag], noise, rng));
        }
        let w_before = p.counters().windows;
        let (rounds_before, busy_before) = (adapt.rounds_done(), adapt.round_in_progress());
        let t_push = Instant::now();
        let pose = p.push(s);
        let push_us = t_push.elapsed().as_micros() as u32;
        feed.after_push(&mut p)?;
        let done = Instant::now();
        // Training overlapped this sample if a round was running before or after it, or one
        // finished in between.
        let in_round = busy_before || adapt.round_in_progress() || adapt.rounds_done() != rounds_before;
        samples_in_round += u64::from(in_round);
        if paced {
            let l = done.saturating_duration_since(due).as_micros() as u64;
            latency_us.push(l.min(u64::from(u32::MAX)) as u32);
            if l > deadline_us {
                misses += 1;
                misses_in_round += u64::from(in_round);
            }
        }
        if p.counters().windows != w_before {
            window_us.push(push_us);
            windows_in_round += u64::from(in_round);
        }
        routing.observe(&p);
        if let Some(pose) = pose {
            run.push_pose(i, &pose);
        }
        let t_s = (s.t_ns - t_first) as f64 * 1e-9;
        if t_s >= next_progress {
            next_progress += 5.0;
            let reps = adapt.reports();
            let last = reps.last();
            eprintln!(
                "  t {:>6.1}/{:.1} s  windows {:>4}  buffered {:>4}  rounds {:>3}  selected {}  loss {}  theta swaps {}",
                t_s,
                seq.duration_s(),
                p.counters().windows,
                adapt.ingested(),
                adapt.rounds_done(),
                last.map_or("n/a".into(), |r| format!("{:.2}", r.selected_ratio)),
                last.map_or("n/a".into(), |r| format!("{:.3}", r.train_loss)),
                feed.counters().theta_swaps
            );
        }
    }
    let wall_s = start.elapsed().as_secs_f64();
    latency_us.sort_unstable();
    window_us.sort_unstable();
    let stats = StreamStats {
        sequence: seq.name.clone(),
        stream_s: seq.duration_s(),
        wall_s,
        speed: if paced { a.speed } else { 0.0 },
        samples: n,
        windows: p.counters().windows,
        deadline_ms: paced.then(|| deadline_us as f64 / 1e3),
        deadline_misses: paced.then_some(misses),
        latency_p50_ms: pct(&latency_us, 0.5),
        latency_p99_ms: pct(&latency_us, 0.99),
        latency_max_ms: pct(&latency_us, 1.0),
        window_compute_p50_ms: pct(&window_us, 0.5),
        window_compute_max_ms: pct(&window_us, 1.0),
        rounds_during_stream: adapt.rounds_done(),
        samples_during_rounds: samples_in_round,
        windows_during_rounds: windows_in_round,
        deadline_misses_during_rounds: paced.then_some(misses_in_round),
        updates_accepted: p.counters().updates_accepted,
        updates_rejected: p.counters().updates_rejected_gate + p.counters().updates_rejected_invalid,
        feed: feed.counters(),
    };
    Ok((run.finish(&p, wall_s, &routing), stats))
}

/// `mosaic adapt-demo`.
pub fn run_demo(a: &DemoArgs) -> Result<()> {
    let t_start = Instant::now();
    let out = &a.out;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let rt = a.ort.runtime()?;
    let bundle = Bundle::load(&a.model)?;
    let p_len = bundle.manifest.theta_len;
    let mount: [f64; 3] =
        a.mount_deg.clone().try_into().map_err(|_| anyhow::anyhow!("--mount-deg needs roll,pitch,yaw"))?;
    let Some(mut shift) = parse_shift("demo", Some(mount))? else { bail!("no domain shift") };
    if !(a.vibration_scale.is_finite() && a.vibration_scale >= 0.0) {
        bail!("--vibration-scale must be a finite number >= 0, got {}", a.vibration_scale);
    }
    shift.acc_vibration_mps2 = shift.acc_vibration_mps2.map(|v| v * a.vibration_scale);
    shift.gyro_vibration_rps = shift.gyro_vibration_rps.map(|v| v * a.vibration_scale);

    println!("[1/6] bundle {} ({}): hashing the base graphs", bundle.manifest.name, a.model.display());
    let hashes_before: BTreeMap<String, String> = graph_hashes(&bundle)?.into_iter().collect();

    println!(
        "[2/6] target domain `{}`: flights {}x slower, mounting rpy {:?} deg, gyro bias {:?} rad/s, acc bias {:?} m/s^2, vibration {:?} m/s^2 at {} Hz",
        shift.name, a.time_stretch, shift.mounting_rpy_deg, shift.gyro_bias_rps, shift.acc_bias_mps2, shift.acc_vibration_mps2, shift.vibration_hz
    );
    let adapt_orig = Sequence::load(&a.adapt_seq, None)?;
    let test_orig = Sequence::load(&a.test_seq, None)?;
    if adapt_orig.gt.is_none() || test_orig.gt.is_none() {
        bail!("the adaptation and test sequences need ground truth");
    }
    let stretch = |seq: Sequence| -> Result<Sequence> {
        if a.time_stretch == 1.0 {
            return Ok(seq);
        }
        mosaic_runtime::adapt::domain::time_stretch(&seq, a.time_stretch)
            .map_err(|e| anyhow::anyhow!("{}: {e}", seq.name))
    };
    let (adapt_orig, test_orig) = (stretch(adapt_orig)?, stretch(test_orig)?);
    let mut adapt_seq = shift.apply(&adapt_orig);
    if let Some(max_s) = a.max_stream_s {
        let n = ((max_s * 200.0) as usize).max(1000);
        adapt_seq = mosaic_runtime::adapt::domain::slice_sequence(&adapt_seq, 0, n);
    }
    let test_seq = shift.apply(&test_orig);
    let carrier = carrier_of(None, &adapt_seq)?;
    let domain_dir = out.join("target_domain");
    write_canonical(&domain_dir.join(&adapt_seq.name), &adapt_seq, &a.adapt_seq, &shift)?;
    write_canonical(&domain_dir.join(&test_seq.name), &test_seq, &a.test_seq, &shift)?;
    println!(
        "      adapt on {} ({:.1} s), test on {} ({:.1} s), carrier {}; written to {}",
        adapt_seq.name,
        adapt_seq.duration_s(),
        test_seq.name,
        test_seq.duration_s(),
        CARRIERS[carrier],
        domain_dir.display()
    );

    println!(
        "[3/6] before adaptation: base model on the target domain{}",
        if a.no_source { "" } else { " and the source suite" }
    );
    let (test_before_run, test_before) = evaluate(&rt, &a.model, None, &test_seq, carrier)?;
    let (_, adapt_before) = evaluate(&rt, &a.model, None, &adapt_seq, carrier)?;
    println!("      {} ATE {} m (base)", test_seq.name, fmt_m(test_before.map(|m| m.ate_m)));
    let mut source_seqs = Vec::new();
    if !a.no_source {
        for d in replay::suite_sequences(&a.source_suite)? {
            let s = Sequence::load(&d, None)?;
            if s.gt.is_some() && s.carrier.is_some() {
                source_seqs.push(s);
            }
        }
    }
    let mut source_before = Vec::new();
    for s in &source_seqs {
        let (_, m) = evaluate(&rt, &a.model, None, s, s.carrier.unwrap_or(carrier))?;
        source_before.push(m.map(|m| m.ate_m));
    }

    println!(
        "[4/6] online adaptation on {} at {}x real time ({} rounds of buffer replay after the stream)",
        adapt_seq.name, a.speed, a.replay_rounds
    );
    let ckpt = out.join("adapter.ckpt");
    if !a.resume && ckpt.exists() {
        std::fs::remove_file(&ckpt).with_context(|| format!("removing the old {}", ckpt.display()))?;
    }
    let cfg = OnlineConfig {
        learner: LearnerConfig {
            carrier,
            top_m: a.top_m,
            epochs_per_round: a.epochs_per_round,
            lr: a.lr,
            mismatch_threshold: a.mismatch_threshold,
            guard_tolerance: a.guard_tolerance,
            seed: a.seed,
            ..a.anchors.learner_defaults()
        },
        anchors: !a.anchors.no_anchors,
        slots: 16,
        min_round_interval: if a.speed > 0.0 && a.speed.is_finite() {
            Duration::from_secs_f64((a.round_interval_s / a.speed).max(0.0))
        } else {
            Duration::ZERO
        },
        checkpoint: Some(ckpt.clone()),
        resume: a.resume,
        ..OnlineConfig::default()
    };
    let (adapt, mut feed) = OnlineAdaptation::start(&rt, &bundle, cfg.clone())?;
    if let Some(r) = adapt.resumed_from() {
        println!("      resumed from {}", r.display());
    }
    let model = MosaicModel::new(&rt, &bundle, ModelOptions { adapter: true, theta: None })?;
    let mut p: Pipeline = Pipeline::new(Some(model), pipeline_config(carrier, &adapt_seq, &bundle))?;
    init_pipeline(&mut p, &adapt_seq)?;
    let noise = ReferenceNoise { velocity_sigma_mps: a.ref_noise_mps, yaw_sigma_rad: a.ref_yaw_noise_deg.to_radians() };
    let mut rng = SplitMix::new(a.seed);
    let (online_run, stream) = stream_online(&adapt_seq, p, &mut feed, &adapt, a, &noise, &mut rng)?;
    let online_metrics = replay::metrics_of(&online_run, &adapt_seq);
    println!(
        "      stream done: {} windows, {} rounds so far, deadline misses {}, latency p99 {} ms",
        stream.windows,
        stream.rounds_during_stream,
        stream.deadline_misses.map_or("n/a".into(), |m| m.to_string()),
        stream.latency_p99_ms.map_or("n/a".into(), |v| format!("{v:.2}"))
    );
    match adapt.finish_rounds(a.replay_rounds, |r| {
        if r % 5 == 0 {
            eprintln!("  replay: {r} rounds");
        }
    }) {
        FinishRounds::Done => {}
        FinishRounds::TooFewWindows { train, needed } => {
            eprintln!("  no replay rounds: {train} training windows buffered, a round needs {needed}")
        }
        FinishRounds::TimedOut => eprintln!("  replay rounds did not finish in time; stopping"),
    }
    let reports = adapt.reports();
    let summary = adapt.join()?;
    if let Some(e) = &summary.last_error {
        eprintln!("  adaptation thread reported an error: {e}");
    }
    let final_theta = summary.learner.theta().to_vec();
    // The sink writes after kept rounds; make sure the file holds the final state.
    if !ckpt.is_file() {
        let mut sink = CheckpointSink::new(&ckpt, p_len, "{\"source\":\"mosaic adapt-demo (no round kept)\"")?;
        sink.write(&summary.learner)?;
    }
    let reloaded = Checkpoint::load(&ckpt, Some(p_len))?;
    let reload_ok = reloaded.theta == final_theta;
    println!(
        "      {} rounds ({} kept), checkpoint {} (reload matches: {reload_ok})",
        summary.rounds,
        reports.iter().filter(|r| r.guard.kept()).count(),
        ckpt.display()
    );

    println!("[5/6] after adaptation: adapter from {}", ckpt.display());
    let (test_after_run, test_after) = evaluate(&rt, &a.model, Some(&ckpt), &test_seq, carrier)?;
    println!(
        "      {} ATE {} m (adapted; base {} m)",
        test_seq.name,
        fmt_m(test_after.map(|m| m.ate_m)),
        fmt_m(test_before.map(|m| m.ate_m))
    );
    let mut source = Vec::new();
    for (s, before) in source_seqs.iter().zip(&source_before) {
        let (_, m) = evaluate(&rt, &a.model, Some(&ckpt), s, s.carrier.unwrap_or(carrier))?;
        if let (Some(b), Some(after)) = (before, m.map(|m| m.ate_m)) {
            source.push(SourceRow {
                sequence: s.name.clone(),
                carrier: s.carrier_name().into(),
                ate_before_m: *b,
                ate_after_m: after,
            });
        }
    }

    println!("[6/6] report");
    let fresh = Bundle::load(&a.model)?;
    let hashes_after: BTreeMap<String, String> = graph_hashes(&fresh)?.into_iter().collect();
    let unchanged = hashes_before == hashes_after
        && hashes_before
            .iter()
            .all(|(n, h)| bundle.manifest.graphs.get(n).is_some_and(|g| g.sha256.eq_ignore_ascii_case(h)));
    let ate_before = test_before.map(|m| m.ate_m);
    let ate_after = test_after.map(|m| m.ate_m);
    let change = |b: Option<f64>, a: Option<f64>| match (b, a) {
        (Some(b), Some(a)) if b > 0.0 => Some((a - b) / b),
        _ => None,
    };
    let src_before = mean(&source.iter().map(|r| r.ate_before_m).collect::<Vec<_>>());
    let src_after = mean(&source.iter().map(|r| r.ate_after_m).collect::<Vec<_>>());
    let ratios: Vec<f32> = reports.iter().map(|r| r.selected_ratio).collect();
    let k = (ratios.len() / 4).max(1);
    let falls = (ratios.len() >= 4).then(|| {
        let head = ratios[..k].iter().sum::<f32>() / k as f32;
        let tail = ratios[ratios.len() - k..].iter().sum::<f32>() / k as f32;
        tail < head
    });
    let steps: u32 = reports.iter().map(|r| r.steps).sum();
    let train_time: f64 = reports.iter().map(|r| r.train_time_s).sum();
    let mut criteria = BTreeMap::new();
    criteria.insert("ate_drops_30_percent".to_string(), change(ate_before, ate_after).map(|c| c <= -0.30));
    criteria
        .insert("source_ate_at_most_10_percent_worse".to_string(), change(src_before, src_after).map(|c| c <= 0.10));
    criteria.insert("base_sha256_unchanged".to_string(), Some(unchanged));
    criteria.insert("selected_ratio_falls".to_string(), falls);
    criteria.insert("zero_deadline_misses".to_string(), stream.deadline_misses.map(|m| m == 0));
    criteria.insert("checkpoint_reloads".to_string(), Some(reload_ok));
    let untrained = bundle.manifest.provenance.to_string().to_lowercase().contains("untrained");
    let note = format!(
        "Numbers as measured on this run{}. ATE: RMSE of position after start alignment (position + yaw), m; ate_change and source_ate_change are (after - before) / before. Source = mean ATE over {} original evaluation sequences with ground truth.",
        if untrained { " with a bundle whose provenance says it is untrained" } else { "" },
        source.len()
    );
    let report = DemoReport {
        ate_before_m: ate_before,
        ate_after_m: ate_after,
        ate_change: change(ate_before, ate_after),
        source_ate_before_m: src_before,
        source_ate_after_m: src_after,
        source_ate_change: change(src_before, src_after),
        source_ate_ratio_median: median(
            source.iter().filter(|r| r.ate_before_m > 0.0).map(|r| r.ate_after_m / r.ate_before_m).collect(),
        ),
        base_sha256_unchanged: unchanged,
        selected_ratio_by_round: ratios.clone(),
        round_time_s: reports.iter().map(|r| r.round_time_s).collect(),
        criteria,
        note,
        bundle: bundle.manifest.name.clone(),
        bundle_provenance: bundle.manifest.provenance.clone(),
        carrier: CARRIERS[carrier].into(),
        domain_shift: shift.clone(),
        adapt_sequence: adapt_seq.name.clone(),
        test_sequence: test_seq.name.clone(),
        adapt_sequence_ate_base_m: adapt_before.map(|m| m.ate_m),
        adapt_sequence_ate_online_m: online_metrics.map(|m| m.ate_m),
        loss_by_round: reports.iter().map(|r| r.train_loss).collect(),
        held_back_loss_by_round: reports.iter().map(|r| r.held_loss_after).collect(),
        anchor_loss_by_round: reports.iter().map(|r| r.anchor_loss_after).collect(),
        anchor_loss_ref: reports.first().and_then(|r| r.anchor_loss_ref),
        anchor_steps_by_round: reports.iter().map(|r| r.anchor_steps).collect(),
        guard_by_round: reports.iter().map(|r| format!("{:?}", r.guard)).collect(),
        new_window_selected_ratio_by_round: reports.iter().map(|r| r.new_selected_ratio).collect(),
        mean_mismatch_by_round: reports.iter().map(|r| r.mean_mismatch).collect(),
        train_step_time_mean_s: (steps > 0).then(|| train_time / f64::from(steps)),
        train_step_time_max_s: reports.iter().map(|r| r.max_step_time_s).reduce(f64::max),
        rounds: summary.rounds,
        rounds_during_stream: stream.rounds_during_stream,
        stream,
        source,
        base_sha256_before: hashes_before,
        base_sha256_after: hashes_after,
        checkpoint: ckpt.display().to_string(),
        checkpoint_reloaded_matches: reload_ok,
        settings: serde_json::json!({
            "adapt_seq": a.adapt_seq, "test_seq": a.test_seq, "source_suite": a.source_suite, "no_source": a.no_source,
            "speed": a.speed, "max_stream_s": a.max_stream_s, "replay_rounds": a.replay_rounds, "deadline_ms": a.deadline_ms,
            "ref_rate_hz": a.ref_rate_hz, "ref_latency_s": a.ref_latency_s, "ref_noise_mps": a.ref_noise_mps,
            "ref_yaw_noise_deg": a.ref_yaw_noise_deg, "top_m": a.top_m, "epochs_per_round": a.epochs_per_round, "lr": a.lr,
            "mismatch_threshold": a.mismatch_threshold, "round_interval_s": a.round_interval_s, "guard_tolerance": a.guard_tolerance, "seed": a.seed, "resume": a.resume, "slots": cfg.slots,
            "buffer_capacity": cfg.learner.capacity, "held_back": cfg.learner.held_back, "held_back_every": cfg.learner.held_back_every,
            "anchors": !a.anchors.no_anchors, "anchor_every": cfg.learner.anchor_every, "anchor_tolerance": cfg.learner.anchor_tolerance, "anchor_per_carrier": cfg.learner.anchor_per_carrier,
            "time_stretch": a.time_stretch, "vibration_scale": a.vibration_scale,
            "ort_threads": a.ort.threads,
        }),
        wall_s: t_start.elapsed().as_secs_f64(),
    };
    let rpath = out.join("adaptation_report.json");
    let mut f = std::fs::File::create(&rpath).with_context(|| format!("creating {}", rpath.display()))?;
    f.write_all((serde_json::to_string_pretty(&report)? + "\n").as_bytes())?;
    plot_rounds(&out.join("adaptation_rounds.png"), &reports, report.rounds_during_stream, a.mismatch_threshold)?;
    plot_test(&out.join("test_trajectory.png"), &test_seq, &test_before_run, &test_after_run)?;
    print_demo_summary(&report);
    println!(
        "wrote {}/{{adaptation_report.json, adaptation_rounds.png, test_trajectory.png, adapter.ckpt, target_domain/}}",
        out.display()
    );
    Ok(())
}

fn fmt_m(v: Option<f64>) -> String {
    v.map_or("n/a".into(), |x| format!("{x:.3}"))
}

fn print_demo_summary(r: &DemoReport) {
    let pctf = |v: Option<f64>| v.map_or("n/a".into(), |x| format!("{:+.1} %", 100.0 * x));
    let yes = |v: Option<&Option<bool>>| match v {
        Some(Some(true)) => "yes",
        Some(Some(false)) => "NO",
        _ => "n/a",
    };
    println!("target domain   {} -> {} ({})", r.adapt_sequence, r.test_sequence, r.carrier);
    println!(
        "test ATE        {} m -> {} m  ({})   [>= 30 % drop: {}]",
        fmt_m(r.ate_before_m),
        fmt_m(r.ate_after_m),
        pctf(r.ate_change),
        yes(r.criteria.get("ate_drops_30_percent"))
    );
    println!(
        "source ATE      {} m -> {} m  ({})   [<= 10 % worse: {}]",
        fmt_m(r.source_ate_before_m),
        fmt_m(r.source_ate_after_m),
        pctf(r.source_ate_change),
        yes(r.criteria.get("source_ate_at_most_10_percent_worse"))
    );
    println!("base sha256     unchanged: {}", r.base_sha256_unchanged);
    let first = r.selected_ratio_by_round.first().copied().unwrap_or(f32::NAN);
    let last = r.selected_ratio_by_round.last().copied().unwrap_or(f32::NAN);
    println!(
        "selected ratio  {first:.2} (round 0) -> {last:.2} (round {})   [falls: {}]",
        r.rounds.saturating_sub(1),
        yes(r.criteria.get("selected_ratio_falls"))
    );
    let rt = &r.round_time_s;
    println!(
        "rounds          {} ({} during the stream), {:.2} s mean per round, train step {} ms",
        r.rounds,
        r.rounds_during_stream,
        mean(rt).unwrap_or(f64::NAN),
        r.train_step_time_mean_s.map_or("n/a".into(), |v| format!("{:.1}", v * 1e3))
    );
    println!(
        "real time       deadline {} ms: {} misses, latency p99 {} ms, max {} ms   [zero misses: {}]",
        r.stream.deadline_ms.map_or("n/a".into(), |v| format!("{v:.1}")),
        r.stream.deadline_misses.map_or("n/a".into(), |v| v.to_string()),
        r.stream.latency_p99_ms.map_or("n/a".into(), |v| format!("{v:.2}")),
        r.stream.latency_max_ms.map_or("n/a".into(), |v| format!("{v:.2}")),
        yes(r.criteria.get("zero_deadline_misses"))
    );
}

/// The online figure: selected-sample ratio, losses and round time per round.
fn plot_rounds(path: &Path, reports: &[RoundReport], stream_rounds: u32, threshold: f32) -> Result<()> {
    use plotters::prelude::*;
    let root = crate::plot::canvas(path, (1400, 900))?;
    let root = root.titled(
        &format!(
            "router-guided online adaptation: {} rounds (stream ended after round {})",
            reports.len(),
            stream_rounds
        ),
        (crate::plot::FONT, 22),
    )?;
    let panels = root.split_evenly((3, 1));
    let n = reports.len().max(1) as f64;
    let xr = -0.5..n - 0.5;
    let stream_x = f64::from(stream_rounds) - 0.5;
    let red = RGBColor(220, 60, 30);
    let blue = RGBColor(60, 120, 220);
    let gray = RGBColor(150, 150, 150);

    let mut c = ChartBuilder::on(&panels[0])
        .caption(format!("selected-sample ratio (mismatch 1 - w'_c > {threshold})"), (crate::plot::FONT, 18))
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(50)
        .build_cartesian_2d(xr.clone(), 0.0..1.05)?;
    c.configure_mesh().x_desc("round").y_desc("ratio").x_label_formatter(&|x| format!("{x:.0}")).draw()?;
    c.draw_series(LineSeries::new(
        reports.iter().enumerate().map(|(i, r)| (i as f64, f64::from(r.selected_ratio))),
        red.stroke_width(2),
    ))?
    .label("buffered windows")
    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], red.stroke_width(3)));
    c.draw_series(
        reports
            .iter()
            .enumerate()
            .filter_map(|(i, r)| r.new_selected_ratio.map(|v| Circle::new((i as f64, f64::from(v)), 3, blue.filled()))),
    )?
    .label("windows new in the round")
    .legend(move |(x, y)| Circle::new((x + 9, y), 3, blue.filled()));
    c.draw_series(LineSeries::new([(stream_x, 0.0), (stream_x, 1.05)], gray.stroke_width(1)))?;
    c.configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .position(SeriesLabelPosition::UpperRight)
        .draw()?;

    let losses: Vec<f64> = reports
        .iter()
        .flat_map(|r| [Some(r.train_loss), r.held_loss_after])
        .flatten()
        .map(f64::from)
        .filter(|v| v.is_finite())
        .collect();
    let (lo, hi) = losses.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
    let (lo, hi) =
        if lo.is_finite() { (lo - 0.05 * (hi - lo).max(1e-3), hi + 0.05 * (hi - lo).max(1e-3)) } else { (0.0, 1.0) };
    let mut c = ChartBuilder::on(&panels[1])
        .caption(
            "loss (NLL + velocity MSE + 0.1 KL to the carrier prior); x: round rejected by the guard",
            (crate::plot::FONT, 18),
        )
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(50)
        .build_cartesian_2d(xr.clone(), lo..hi)?;
    c.configure_mesh().x_desc("round").y_desc("loss").x_label_formatter(&|x| format!("{x:.0}")).draw()?;
    c.draw_series(LineSeries::new(
        reports
            .iter()
            .enumerate()
            .filter(|(_, r)| r.train_loss.is_finite())
            .map(|(i, r)| (i as f64, f64::from(r.train_loss))),
        red.stroke_width(2),
    ))?
    .label("train (Top-M)")
    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], red.stroke_width(3)));
    c.draw_series(LineSeries::new(
        reports.iter().enumerate().filter_map(|(i, r)| r.held_loss_after.map(|v| (i as f64, f64::from(v)))),
        blue.stroke_width(2),
    ))?
    .label("held-back, after the round")
    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], blue.stroke_width(3)));
    c.draw_series(reports.iter().enumerate().filter(|(_, r)| !r.guard.kept()).filter_map(|(i, r)| {
        r.held_loss_after.map(|v| Cross::new((i as f64, f64::from(v)), 5, BLACK.stroke_width(2)))
    }))?;
    c.draw_series(LineSeries::new([(stream_x, lo), (stream_x, hi)], gray.stroke_width(1)))?;
    c.configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .position(SeriesLabelPosition::UpperRight)
        .draw()?;

    let tmax = reports.iter().map(|r| r.round_time_s).fold(0.0, f64::max).max(1e-3) * 1.1;
    let mut c = ChartBuilder::on(&panels[2])
        .caption("time per round (scoring + train steps + guard), s", (crate::plot::FONT, 18))
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(50)
        .build_cartesian_2d(xr, 0.0..tmax)?;
    c.configure_mesh().x_desc("round").y_desc("s").x_label_formatter(&|x| format!("{x:.0}")).draw()?;
    c.draw_series(LineSeries::new(
        reports.iter().enumerate().map(|(i, r)| (i as f64, r.round_time_s)),
        red.stroke_width(2),
    ))?;
    c.draw_series(LineSeries::new([(stream_x, 0.0), (stream_x, tmax)], gray.stroke_width(1)))?;
    root.present().with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// Test-sequence trajectories before and after adaptation (project plot style).
fn plot_test(path: &Path, seq: &Sequence, before: &Run, after: &Run) -> Result<()> {
    use plotters::style::RGBColor;
    let Some(gt) = seq.gt.as_ref() else { return Ok(()) };
    let t0 = seq.imu.first().map_or(0, |s| s.t_ns);
    let pts = |r: &Run| -> Vec<(f64, f64, f64, f64)> {
        let est: Vec<TrajPoint> = r.points.iter().map(|(_, p)| *p).collect();
        let g: Vec<_> = r.points.iter().filter_map(|(i, _)| gt.get(*i).copied()).collect();
        mosaic_runtime::metrics::align_start(&est, &g)
            .iter()
            .map(|p| ((p.t_ns - t0) as f64 * 1e-9, p.p_w_m.x, p.p_w_m.y, p.p_w_m.z))
            .collect()
    };
    let gtp: Vec<(f64, f64, f64, f64)> =
        gt.iter().map(|s| ((s.t_ns - t0) as f64 * 1e-9, s.p_w_m.x, s.p_w_m.y, s.p_w_m.z)).collect();
    let (b, a) = (pts(before), pts(after));
    let tracks = [
        crate::plot::Track { label: "ground truth", color: RGBColor(40, 40, 40), points: &gtp },
        crate::plot::Track { label: "after adaptation", color: RGBColor(220, 60, 30), points: &a },
        crate::plot::Track { label: "before (base model)", color: RGBColor(60, 120, 220), points: &b },
    ];
    let title = format!("{} (held-out target-domain sequence), start-aligned", seq.name);
    crate::plot::trajectory_png(path, &title, &tracks, &[0, 1])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn target_domain_written_in_the_canonical_format_reads_back() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let orig_dir = root.join("data/eval/sim_vehicle_eval");
        let orig = Sequence::load(&orig_dir, None).expect("sequence");
        let short = mosaic_runtime::adapt::domain::slice_sequence(&orig, 0, 600);
        let shift = DomainShift::demo();
        let shifted = shift.apply(&short);
        let dir = std::env::temp_dir().join(format!("mosaic-adapt-canonical-{}", std::process::id()));
        write_canonical(&dir, &shifted, &orig_dir, &shift).expect("write");
        let back = Sequence::load(&dir, None).expect("read back");
        assert_eq!((back.imu.len(), back.carrier, back.init), (600, orig.carrier, orig.init));
        assert_eq!(back.name, shifted.name);
        for (a, b) in back.imu.iter().zip(&shifted.imu) {
            assert_eq!(a.t_ns, b.t_ns);
            assert!((a.acc() - b.acc()).norm() < 1e-7 && (a.gyro() - b.gyro()).norm() < 1e-7);
        }
        let (gb, gs) = (back.gt.as_ref().expect("gt"), shifted.gt.as_ref().expect("gt"));
        for (a, b) in gb.iter().zip(gs) {
            assert!(
                a.q_wb.angle_to(&b.q_wb) < 1e-6
                    && (a.p_w_m - b.p_w_m).norm() < 1e-5
                    && (a.v_w_mps - b.v_w_mps).norm() < 1e-5
            );
        }
        let meta: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("meta.json")).expect("meta")).expect("json");
        assert_eq!(meta["carrier"], "vehicle");
        assert!(meta["source"]["conversion"].as_str().is_some_and(|c| c.contains("mount90-lowcost")));
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn median_and_percentiles() {
        assert_eq!(median(vec![3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(vec![4.0, 1.0, f64::NAN, 2.0, 3.0]), Some(2.5));
        assert_eq!(median(vec![]), None);
        let v: Vec<u32> = (1..=100).map(|x| x * 1000).collect();
        assert_eq!((pct(&v, 0.5), pct(&v, 0.99), pct(&v, 1.0)), (Some(50.0), Some(99.0), Some(100.0)));
        assert_eq!(pct(&[], 0.5), None);
    }

    #[test]
    fn unknown_shift_and_carrier_are_errors() {
        assert!(parse_shift("tilted", None).is_err());
        assert!(parse_shift("none", None).expect("none").is_none());
        let s = parse_shift("demo", Some([1.0, 2.0, 3.0])).expect("demo").expect("shift");
        assert_eq!(s.mounting_rpy_deg, [1.0, 2.0, 3.0]);
        assert!(parse_shift("demo", Some([f64::NAN, 0.0, 0.0])).is_err());
    }
}
