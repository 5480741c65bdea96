//! Everything that needs ONNX Runtime, run in a child process with a fixed intra-op thread count:
//! window inference, the whole pipeline per sample, the adapter train step and update round, and
//! the paced 200 Hz deadline scenarios.
//!
//! With one intra-op thread ONNX Runtime runs each graph on the calling thread, so pinning the
//! calling thread pins the inference: the real-time thread sits on the first allowed CPU and the
//! background update round on the second.

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use mosaic_benches::report::{AdaptSection, AllocRow, DeadlineRow, PipelineRow};
use mosaic_benches::sysinfo::LowPriority;
use mosaic_benches::{count_over, elapsed_ns, percentiles, percentiles_of, split_samples, sysinfo, traj, Percentiles};
use mosaic_runtime::bundle::{read_f32_file, Bundle};
use mosaic_runtime::ekf::ZuptConfig;
use mosaic_runtime::geometry::rz;
use mosaic_runtime::imu::ImuSample;
use mosaic_runtime::inference_worker::{InferenceWorker, Submit};
use mosaic_runtime::model::{softmax, ModelOptions, MosaicModel, K};
use mosaic_runtime::onnx::{GraphRunner, OrtConfig, OrtRuntime};
use mosaic_runtime::pipeline::{Phase, Pipeline, PipelineConfig, RING_CAP};
use mosaic_runtime::ring::SampleRing;
use mosaic_runtime::sequence::Sequence;
use serde::{Deserialize, Serialize};

use crate::{alloc_row, alloc_snapshot, pin_to, say, Opts};

/// Sample period at 200 Hz.
const PERIOD_NS: u64 = 5_000_000;
/// Windows kept for the update round, and how many of them one round trains on.
const BUFFER_WINDOWS: usize = 256;
const TOP_M: usize = 64;
/// Adam learning rate of the measured train steps.
const LR: f32 = 1e-3;

/// What one child reports.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct OrtChildResult {
    pub threads: usize,
    pub library: String,
    pub pinned_cpu: Option<usize>,
    pub window_base: Percentiles,
    pub window_adapted: Percentiles,
    pub pipeline: Option<PipelineRow>,
    pub trajectory_csv: Option<String>,
    pub adaptation: Option<AdaptSection>,
    pub deadline: Vec<DeadlineRow>,
    pub allocations: Vec<AllocRow>,
    pub peak_rss_kib: Option<u64>,
    pub notes: Vec<String>,
}

/// Loads the benchmark sequence, cut to `--max-samples`.
pub fn load_sequence(opts: &Opts) -> Result<Sequence> {
    let mut seq =
        Sequence::load(&opts.sequence, None).with_context(|| format!("sequence {}", opts.sequence.display()))?;
    if let Some(n) = opts.max_samples {
        seq.imu.truncate(n);
        if let Some(g) = seq.gt.as_mut() {
            g.truncate(n);
        }
    }
    if seq.imu.len() < 1000 {
        bail!("sequence {} has {} samples; the benchmark needs at least 1000", seq.name, seq.imu.len());
    }
    Ok(seq)
}

/// The bundle fixture's input windows (`imu_l0`, [T, C] each, C = 6 or 9): the same windows the Python and
/// PyTorch peers time.
pub fn fixture_windows(bundle: &Bundle) -> Result<Vec<Vec<f32>>> {
    let dir = bundle.path("fixture");
    let index_path = dir.join("index.json");
    let index: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&index_path).with_context(|| index_path.display().to_string())?)?;
    let entry = index["arrays"]
        .as_array()
        .and_then(|a| a.iter().find(|e| e["name"] == "imu_l0"))
        .with_context(|| format!("{}: no imu_l0 array", index_path.display()))?;
    let shape: Vec<usize> = entry["shape"]
        .as_array()
        .context("imu_l0 shape")?
        .iter()
        .filter_map(|v| v.as_u64().map(|x| x as usize))
        .collect();
    let file = dir.join(entry["file"].as_str().context("imu_l0 file")?);
    let data = read_f32_file(&file, Some(shape.iter().product()))?;
    let c = bundle.imu_channels();
    let per = bundle.manifest.window * c;
    if data.is_empty() || data.len() % per != 0 {
        bail!("{}: {} values are not whole [{}, {c}] windows", file.display(), data.len(), bundle.manifest.window);
    }
    Ok(data.chunks(per).map(<[f32]>::to_vec).collect())
}

/// Whether this process may use SCHED_FIFO (tried on a short-lived thread).
fn fifo_allowed() -> Result<()> {
    std::thread::spawn(|| sysinfo::set_fifo(50))
        .join()
        .map_err(|_| anyhow!("probe thread panicked"))?
        .map_err(|e| anyhow!(e))
}

/// Entry point of `latency --child ort --threads N`.
pub fn child_main(opts: &Opts) -> Result<()> {
    let out = opts.child_out.clone().context("--child-out is required with --child")?;
    let mut notes = Vec::new();
    let allowed = sysinfo::allowed_cpus();
    let single = opts.threads == 1;
    let pinned = opts.pin && single && pin_to(&allowed, 0, &mut notes);
    // MOSAIC_ORT_LIB first, then .ort/ next to the working directory or the executable.
    let rt = OrtRuntime::new(OrtConfig { library_path: None, intra_threads: opts.threads, ..OrtConfig::default() })?;
    let bundle = Bundle::load(&opts.bundle)?;
    let seq = load_sequence(opts)?;
    let carrier = seq.carrier.unwrap_or(3);
    let fixture = fixture_windows(&bundle)?;
    let sizes = opts.sizes();
    let t = opts.threads;
    let mut allocations = Vec::new();

    say(&format!("[{t} thread] window inference, encoder + head, {} iterations", opts.window_iters));
    let (window_base, a) = window_bench(
        &rt,
        &bundle,
        false,
        &fixture,
        opts.window_iters,
        sizes.window_warm,
        &format!("window inference, encoder + head, {t} thread(s)"),
    )?;
    allocations.push(a);
    say(&format!("[{t} thread] window inference, encoder + router + head + residual"));
    let (window_adapted, a) = window_bench(
        &rt,
        &bundle,
        true,
        &fixture,
        opts.window_iters,
        sizes.window_warm,
        &format!("window inference, adapted, {t} thread(s)"),
    )?;
    allocations.push(a);

    let mut result = OrtChildResult {
        threads: t,
        library: rt.library().display().to_string(),
        pinned_cpu: pinned.then(|| allowed[0]),
        window_base,
        window_adapted,
        pipeline: None,
        trajectory_csv: None,
        adaptation: None,
        deadline: Vec::new(),
        allocations: Vec::new(),
        peak_rss_kib: None,
        notes: Vec::new(),
    };
    let work = Workload { rt: &rt, bundle: &bundle, seq: &seq, carrier, fixture: &fixture };
    if single {
        say(&format!("[1 thread] whole pipeline, {} samples of {}", seq.imu.len(), seq.name));
        let traj_path = opts.work.join("rust_traj.csv");
        let (row, a) = pipeline_replay(work, &traj_path)?;
        allocations.push(a);
        result.pipeline = Some(row);
        result.trajectory_csv = Some(traj_path.display().to_string());

        say("[1 thread] adaptation: train step and update round");
        let (cache, targets) = build_buffer(&rt, &bundle, &seq, sizes.buffer_distinct)?;
        let mut state = AdaptState::new(&rt, &bundle, cache, targets, carrier)?;
        let (section, a) = adapt_bench(&mut state, sizes.train_steps, sizes.rounds)?;
        allocations.extend(a);
        result.adaptation = Some(section);

        let bg_cpu = if opts.pin { allowed.get(1).copied() } else { None };
        if opts.pin && bg_cpu.is_none() {
            notes.push("only one CPU allowed: the background round shares the real-time CPU".into());
        }
        let mut policies: Vec<bool> = Vec::new();
        if opts.sched != "fifo" {
            policies.push(false);
        }
        if opts.sched != "other" {
            match fifo_allowed() {
                Ok(()) => policies.push(true),
                Err(e) => notes.push(format!("SCHED_FIFO unavailable, deadline rows under time-sharing only: {e}")),
            }
        }
        if policies.is_empty() {
            policies.push(false);
        }
        let main_cpu = pinned.then(|| allowed[0]);
        let worker = Inference::Worker(WORKER_POLICY);
        for fifo in policies {
            let pol = if fifo { "SCHED_FIFO" } else { "SCHED_OTHER" };
            let scenarios = [
                ("windows only", false, worker),
                ("update rounds on the second core", true, worker),
                ("update rounds on the second core, network inline (comparison)", true, Inference::Inline),
            ];
            for (what, rounds, inference) in scenarios {
                say(&format!("[1 thread] deadline, {pol}: {:.0} s paced at 200 Hz, {what}", opts.deadline_s));
                let background = if rounds { Some(&mut state) } else { None };
                let scenario = DeadlineScenario { fifo, background, main_cpu, bg_cpu, inference };
                result.deadline.push(deadline_run(work, opts, scenario)?);
            }
        }
    }
    result.allocations = allocations;
    result.peak_rss_kib = sysinfo::peak_rss_kib();
    result.notes = notes;
    std::fs::write(&out, serde_json::to_string(&result)?).with_context(|| format!("writing {}", out.display()))?;
    Ok(())
}

fn window_bench(
    rt: &OrtRuntime,
    bundle: &Bundle,
    adapter: bool,
    windows: &[Vec<f32>],
    iters: usize,
    warm: usize,
    label: &str,
) -> Result<(Percentiles, AllocRow)> {
    let mut m = MosaicModel::new(rt, bundle, ModelOptions { adapter, theta: None })?;
    for w in windows.iter().cycle().take(warm.max(1)) {
        m.input_mut()?.copy_from_slice(w);
        m.infer()?;
    }
    let mut rec = Vec::with_capacity(iters);
    let a0 = alloc_snapshot();
    for w in windows.iter().cycle().take(iters) {
        m.input_mut()?.copy_from_slice(w);
        let t0 = Instant::now();
        m.infer()?;
        rec.push(elapsed_ns(t0));
    }
    let a1 = alloc_snapshot();
    Ok((percentiles(&mut rec), alloc_row(label, "window", iters as u64, a0, a1)))
}

/// The pipeline as the product runs it, except for the zero-velocity updates: the Python
/// reference pipeline the run is compared with (same counters, same trajectory) has none, so they
/// are off here whatever the sequence's carrier (the default EuRoC flight is a drone and would not
/// use them anyway).
fn pipeline_config(seq: &Sequence, carrier: usize, bundle: &Bundle) -> PipelineConfig {
    let mut cfg = PipelineConfig { carrier, zero_velocity: ZuptConfig::off(), ..PipelineConfig::default() }
        .with_bundle_calibration(bundle);
    cfg.ekf.gravity_mps2 = seq.gravity_mps2;
    cfg
}

fn start_pipeline(model: MosaicModel, seq: &Sequence, carrier: usize, bundle: &Bundle) -> Result<Pipeline> {
    let mut p: Pipeline = Pipeline::new(Some(model), pipeline_config(seq, carrier, bundle))?;
    init_reference(&mut p, seq)?;
    Ok(p)
}

/// Initialises from ground truth where the sequence starts moving.
fn init_reference(p: &mut Pipeline, seq: &Sequence) -> Result<()> {
    if let Some(state) = seq.initial_state() {
        p.init_at(&state)?;
    }
    Ok(())
}

/// The whole sequence through the pipeline (base model, as `mosaic replay`), every push timed.
fn pipeline_replay(work: Workload<'_>, traj_path: &Path) -> Result<(PipelineRow, AllocRow)> {
    let Workload { rt, bundle, seq, carrier, fixture } = work;
    let mut model = MosaicModel::new(rt, bundle, ModelOptions::default())?;
    for w in fixture.iter().cycle().take(5) {
        model.input_mut()?.copy_from_slice(w);
        model.infer()?;
    }
    let mut p = start_pipeline(model, seq, carrier, bundle)?;
    let n = seq.imu.len();
    let mut times = Vec::with_capacity(n);
    let mut flags = Vec::with_capacity(n);
    let mut poses = Vec::with_capacity(n);
    let a0 = alloc_snapshot();
    let t_all = Instant::now();
    for s in &seq.imu {
        let w0 = p.counters().windows;
        let t0 = Instant::now();
        let pose = p.push(s);
        times.push(elapsed_ns(t0));
        flags.push(p.counters().windows != w0);
        if let Some(pose) = pose {
            poses.push((pose.t_ns, [pose.p_w_m.x, pose.p_w_m.y, pose.p_w_m.z]));
        }
    }
    let wall_s = t_all.elapsed().as_secs_f64();
    let a1 = alloc_snapshot();
    traj::write_csv(traj_path, &poses).map_err(|e| anyhow!(e))?;
    let c = p.counters();
    let split = split_samples(&times, &flags).map_err(|e| anyhow!(e))?;
    let row = PipelineRow {
        implementation: "rust".into(),
        threads: 1,
        samples: n,
        windows: c.windows,
        duration_s: seq.duration_s(),
        wall_s,
        realtime_factor: if wall_s > 0.0 { seq.duration_s() / wall_s } else { f64::NAN },
        per_sample: split,
        counters: serde_json::to_value(c)?,
    };
    Ok((
        row,
        alloc_row(
            &format!("whole pipeline replay ({n} samples, base model)"),
            "window cycle",
            c.windows.max(1),
            a0,
            a1,
        ),
    ))
}

/// `n` training-style windows of the sequence (ground-truth attitude, L0 of each window's first
/// sample), encoded into cache rows, with their L0 velocity targets; repeated up to 256 rows.
fn build_buffer(rt: &OrtRuntime, bundle: &Bundle, seq: &Sequence, distinct: usize) -> Result<(Vec<f32>, Vec<f32>)> {
    let gt = seq.gt.as_ref().context("the adaptation buffer needs ground truth")?;
    let w = bundle.manifest.window;
    let n = seq.imu.len().min(gt.len());
    if n < w {
        bail!("sequence shorter than a window");
    }
    let mut model = MosaicModel::new(rt, bundle, ModelOptions::default())?;
    let d = model.cache_len();
    if d != bundle.manifest.cache.len {
        bail!("cache row of the model {d} != manifest {}", bundle.manifest.cache.len);
    }
    let distinct = distinct.clamp(1, BUFFER_WINDOWS);
    let span = n - w;
    let step = (span / distinct).max(1);
    let mut cache = vec![0f32; BUFFER_WINDOWS * d];
    let mut targets = vec![0f32; BUFFER_WINDOWS * w * 3];
    // The ring writes the window in the bundle's layout, exactly as the pipeline does; pushing a
    // whole window makes the ring's current window those samples.
    let mut ring = SampleRing::<RING_CAP>::new(w, w).map_err(|e| anyhow!("window ring: {e}"))?;
    for k in 0..distinct {
        let s0 = (k * step) % (span + 1);
        for t in 0..w {
            ring.push(seq.imu[s0 + t], gt[s0 + t].q_wb);
        }
        let psi0 = ring.fill_window_l0(model.input_mut()?).map_err(|e| anyhow!("window {k}: {e}"))?;
        let r_l0 = rz(psi0).transpose();
        for t in 0..w {
            let v = r_l0 * gt[s0 + t].v_w_mps;
            targets[(k * w + t) * 3..(k * w + t) * 3 + 3].copy_from_slice(&[v.x as f32, v.y as f32, v.z as f32]);
        }
        model.infer()?;
        model.write_cache_row(&mut cache[k * d..(k + 1) * d])?;
    }
    for k in distinct..BUFFER_WINDOWS {
        let src = k % distinct;
        cache.copy_within(src * d..(src + 1) * d, k * d);
        targets.copy_within(src * w * 3..(src + 1) * w * 3, k * w * 3);
    }
    Ok((cache, targets))
}

/// The adapter's update round, run directly on the graphs (`adapter_router`, `adapter_train_step`
/// with the inputs of `docs/contracts.md`): score every buffered window's mismatch `1 - w'_c`,
/// keep the top M, train on them in batches. Every buffer is allocated in [`AdaptState::new`].
pub struct AdaptState {
    router: GraphRunner,
    step: GraphRunner,
    d: usize,
    feat_len: usize,
    t3: usize,
    batch: usize,
    cache: Vec<f32>,
    targets: Vec<f32>,
    mismatch: Vec<f32>,
    order: Vec<usize>,
    theta: Vec<f32>,
    adam: Vec<f32>,
    theta_out: Vec<f32>,
    adam_out: Vec<f32>,
    step_count: f32,
    carrier: usize,
    beta: f32,
}

impl AdaptState {
    fn new(rt: &OrtRuntime, bundle: &Bundle, cache: Vec<f32>, targets: Vec<f32>, carrier: usize) -> Result<Self> {
        let m = &bundle.manifest;
        let open = |name: &str| -> Result<GraphRunner> {
            let spec = bundle.graph(name)?;
            let shapes = |v: &[mosaic_runtime::bundle::TensorSpec]| {
                v.iter().map(|t| (t.name.clone(), t.shape.clone())).collect::<Vec<_>>()
            };
            Ok(GraphRunner::new(rt, name, &bundle.path(&spec.file), &shapes(&spec.inputs), &shapes(&spec.outputs))?)
        };
        let router = open("adapter_router")?;
        let mut step = open("adapter_train_step")?;
        let prior = step.input_mut(2)?;
        if prior.len() != K {
            bail!("carrier_prior has {} values, expected {K}", prior.len());
        }
        for (k, v) in prior.iter_mut().enumerate() {
            *v = if k == carrier { 0.85 } else { 0.05 };
        }
        let theta = bundle.theta_init()?;
        let p = theta.len();
        let d = m.cache.len;
        let batch = m.train_batch;
        if step.input_mut(0)?.len() != batch * d || step.input_mut(4)?.len() != 2 * p {
            bail!("adapter_train_step inputs do not match the manifest's train_batch / cache / theta_len");
        }
        Ok(Self {
            router,
            step,
            d,
            feat_len: m.cache.feat[0] * m.cache.feat[1],
            t3: m.window * 3,
            batch,
            mismatch: vec![0.0; cache.len() / d],
            order: (0..cache.len() / d).collect(),
            cache,
            targets,
            theta_out: vec![0.0; p],
            adam: vec![0.0; 2 * p],
            adam_out: vec![0.0; 2 * p],
            theta,
            step_count: 0.0,
            carrier,
            beta: m.beta,
        })
    }

    fn rows(&self) -> usize {
        self.cache.len() / self.d
    }

    /// Steps per round: the top M in batches.
    fn steps_per_round(&self) -> usize {
        TOP_M / self.batch.max(1)
    }

    /// Mismatch of every buffered window under the current theta.
    fn score(&mut self) -> Result<()> {
        self.router.input_mut(1)?.copy_from_slice(&self.theta);
        for r in 0..self.rows() {
            let row = &self.cache[r * self.d..(r + 1) * self.d];
            self.router.input_mut(0)?.copy_from_slice(&row[..self.feat_len]);
            let mut delta = [0f32; K];
            self.router.run(&mut [&mut delta])?;
            let l = &row[self.d - K..];
            let mut logits = [0f32; K];
            for k in 0..K {
                logits[k] = l[k] + self.beta * delta[k];
            }
            self.mismatch[r] = 1.0 - softmax(&logits)[self.carrier];
        }
        Ok(())
    }

    /// Top-M windows by mismatch into `order[..M]` (no allocation).
    fn select(&mut self) {
        for (i, o) in self.order.iter_mut().enumerate() {
            *o = i;
        }
        let m = &self.mismatch;
        let top = TOP_M.min(self.order.len());
        if top > 0 {
            self.order.select_nth_unstable_by(top - 1, |a, b| m[*b].total_cmp(&m[*a]));
        }
    }

    /// One Adam step on batch `b` of the selected windows; returns the loss at the input theta.
    fn train_step(&mut self, b: usize) -> Result<f32> {
        let (d, t3, bs) = (self.d, self.t3, self.batch);
        let sel = &self.order[(b * bs) % TOP_M..][..bs];
        let c = self.step.input_mut(0)?;
        for (k, &r) in sel.iter().enumerate() {
            c[k * d..(k + 1) * d].copy_from_slice(&self.cache[r * d..(r + 1) * d]);
        }
        let tv = self.step.input_mut(1)?;
        for (k, &r) in sel.iter().enumerate() {
            tv[k * t3..(k + 1) * t3].copy_from_slice(&self.targets[r * t3..(r + 1) * t3]);
        }
        self.step.input_mut(3)?.copy_from_slice(&self.theta);
        self.step.input_mut(4)?.copy_from_slice(&self.adam);
        self.step_count += 1.0;
        self.step.input_mut(5)?.copy_from_slice(&[self.step_count, LR]);
        let mut loss = [0f32; 1];
        self.step.run(&mut [&mut loss, &mut self.theta_out[..], &mut self.adam_out[..]])?;
        std::mem::swap(&mut self.theta, &mut self.theta_out);
        std::mem::swap(&mut self.adam, &mut self.adam_out);
        Ok(loss[0])
    }

    /// A whole round; the parts' durations go into `parts` when given.
    fn round(&mut self, parts: Option<&mut RoundParts>) -> Result<f32> {
        let t0 = Instant::now();
        self.score()?;
        let t1 = Instant::now();
        self.select();
        let t2 = Instant::now();
        let mut loss = f32::NAN;
        for b in 0..self.steps_per_round() {
            loss = self.train_step(b)?;
        }
        if let Some(p) = parts {
            p.score.push(u64::try_from((t1 - t0).as_nanos()).unwrap_or(u64::MAX));
            p.select.push(u64::try_from((t2 - t1).as_nanos()).unwrap_or(u64::MAX));
        }
        Ok(loss)
    }
}

#[derive(Default)]
struct RoundParts {
    score: Vec<u64>,
    select: Vec<u64>,
}

fn adapt_bench(state: &mut AdaptState, steps: usize, rounds: usize) -> Result<(AdaptSection, Vec<AllocRow>)> {
    // Warm-up: one round (first runs plan memory), which also fills the selection.
    state.round(None)?;
    let mut rec = Vec::with_capacity(steps);
    let mut loss_first = f32::NAN;
    let mut loss_last = f32::NAN;
    let a0 = alloc_snapshot();
    for i in 0..steps.max(1) {
        let t0 = Instant::now();
        let l = state.train_step(i % state.steps_per_round())?;
        rec.push(elapsed_ns(t0));
        if i == 0 {
            loss_first = l;
        }
        loss_last = l;
    }
    let a1 = alloc_snapshot();
    let mut parts = RoundParts { score: Vec::with_capacity(rounds), select: Vec::with_capacity(rounds) };
    let mut whole = Vec::with_capacity(rounds);
    let b0 = alloc_snapshot();
    for _ in 0..rounds.max(1) {
        let t0 = Instant::now();
        state.round(Some(&mut parts))?;
        whole.push(elapsed_ns(t0));
    }
    let b1 = alloc_snapshot();
    if !(loss_first.is_finite() && loss_last.is_finite()) {
        bail!("train step loss is not finite ({loss_first}, {loss_last})");
    }
    let section = AdaptSection {
        method: "graph-runner: adapter_router + adapter_train_step run directly (runtime::adapt not in this tree)"
            .into(),
        train_batch: state.batch,
        buffer_windows: state.rows(),
        selected_windows: TOP_M,
        train_steps_per_round: state.steps_per_round(),
        train_step: percentiles(&mut rec),
        score_buffer: percentiles(&mut parts.score),
        select_top: percentiles(&mut parts.select),
        round: percentiles(&mut whole),
        loss_first: f64::from(loss_first),
        loss_last: f64::from(loss_last),
    };
    let rows = vec![
        alloc_row(&format!("adapter train step (batch {})", state.batch), "step", steps.max(1) as u64, a0, a1),
        alloc_row("adapter update round (score 256, top 64, 8 steps)", "round", rounds.max(1) as u64, b0, b1),
    ];
    Ok((section, rows))
}

/// Where the paced thread's window velocities come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Inference {
    /// An [`InferenceWorker`] thread on the paced thread's CPU under this low-priority policy
    /// (how the estimator is deployed).
    Worker(LowPriority),
    /// The network inline on the paced thread at the window-boundary sample (for comparison).
    Inline,
}

/// Scheduling of the inference worker thread in the deadline runs, on the paced thread's CPU.
/// Measured on the 2-core VM with a fuzzer (nice 0) busy on both CPUs, 10 s per row: with nice 10
/// every result was applied within 9 samples (45 ms) and no window was dropped; SCHED_IDLE
/// starved the worker behind the other load (result delay up to 202 samples, one window
/// dropped) without lowering the paced thread's wake-up tail, which comes from outside the
/// worker (it is as long under SCHED_FIFO, where the worker cannot delay the paced thread).
pub const WORKER_POLICY: LowPriority = LowPriority::Nice(10);

/// Runs the sequence unpaced until the filter runs and two windows went through (with the worker:
/// each window's result waited for, as at start-up).
fn warm_up(p: &mut Pipeline, worker: Option<&mut InferenceWorker>, seq: &Sequence) -> Result<(usize, i64)> {
    let n = seq.imu.len();
    let mut k = 0;
    let mut t_ns = 0i64;
    let mut worker = worker;
    while k < n && !(p.phase() == Phase::Running && p.counters().windows >= 2) {
        let _ = p.push(&seq.imu[k]);
        if let Some(w) = worker.as_deref_mut() {
            if w.submit(p) == Submit::Submitted {
                w.wait_idle();
                let _ = w.poll_apply(p)?;
            }
        }
        t_ns = seq.imu[k].t_ns;
        k += 1;
    }
    if p.phase() != Phase::Running {
        bail!("the pipeline never initialised on {} (no still period?)", seq.name);
    }
    Ok((k, t_ns))
}

/// What every pipeline run of the benchmark shares: the runtime, the bundle, the replayed sequence
/// (its carrier index) and the bundle's fixture windows for warming the sessions up.
#[derive(Clone, Copy)]
struct Workload<'a> {
    rt: &'a OrtRuntime,
    bundle: &'a Bundle,
    seq: &'a Sequence,
    carrier: usize,
    fixture: &'a [Vec<f32>],
}

/// One deadline row's conditions: scheduling policy of the paced thread, the optional background
/// adaptation rounds, CPU pinning of the paced and background threads, and where the network runs.
struct DeadlineScenario<'a> {
    fifo: bool,
    background: Option<&'a mut AdaptState>,
    main_cpu: Option<usize>,
    bg_cpu: Option<usize>,
    inference: Inference,
}

/// One paced run at 200 Hz through the pipeline with the adapted model.
///
/// Sample k is released at `t0 + k * 5 ms`; the thread sleeps until then, applies a finished
/// window result (worker rows), pushes the sample, hands a newly due window to the worker and
/// takes the time. A response miss is a sample finished later than release + 5 ms; a processing
/// miss is a sample whose own work took longer than 5 ms. With [`Inference::Worker`] the network
/// runs on an [`InferenceWorker`] thread pinned to the paced thread's CPU at a lower priority;
/// with [`Inference::Inline`] the window-boundary sample runs it itself. With a `background` state,
/// update rounds run back to back on the second CPU and each finished round's theta goes to the
/// model between windows (the worker's mailbox, or a mailbox the paced thread only `try_lock`s).
fn deadline_run(work: Workload<'_>, opts: &Opts, scenario: DeadlineScenario<'_>) -> Result<DeadlineRow> {
    let Workload { rt, bundle, seq, carrier, fixture } = work;
    let DeadlineScenario { fifo, background, main_cpu, bg_cpu, inference } = scenario;
    let mut model = MosaicModel::new(rt, bundle, ModelOptions { adapter: true, theta: None })?;
    for w in fixture.iter().cycle().take(5) {
        model.input_mut()?.copy_from_slice(w);
        model.infer()?;
    }
    let theta_len = model.theta().len();
    let (mut p, mut worker) = match inference {
        Inference::Inline => (start_pipeline(model, seq, carrier, bundle)?, None),
        Inference::Worker(low) => {
            let cfg = pipeline_config(seq, carrier, bundle).for_model_elsewhere(&model);
            let mut p: Pipeline = Pipeline::new(None, cfg)?;
            init_reference(&mut p, seq)?;
            let worker = InferenceWorker::with_setup(model, move || {
                if let Some(c) = main_cpu {
                    sysinfo::pin_current_thread(&[c])?;
                }
                sysinfo::set_low_priority(low)
            })?;
            (p, Some(worker))
        }
    };
    let (k, mut t_ns) = warm_up(&mut p, worker.as_mut(), seq)?;
    let n = seq.imu.len();
    let m = (opts.deadline_s * 1e9 / PERIOD_NS as f64).round().max(1.0) as usize;
    let mut response = Vec::with_capacity(m);
    let mut processing = Vec::with_capacity(m);
    let mut wake = Vec::with_capacity(m);
    let mut window_proc = Vec::with_capacity(m / 200 + 2);
    let mut delays: Vec<u64> = Vec::with_capacity(m / 200 + 2);
    let mut windows = 0u64;
    let mut swaps = 0u64;
    let mut swap_errors = 0u64;
    let mut apply_errors = 0u64;
    let worker_c0 = worker.as_ref().map(InferenceWorker::counters).unwrap_or_default();
    let mut last_due = p.pending_window().map(|w| w.start_index);
    let mut due_at: Option<usize> = None;
    let mailbox: Mutex<(bool, Vec<f32>)> = Mutex::new((false, vec![0.0; theta_len]));
    let theta_handle = worker.as_ref().map(InferenceWorker::theta_handle);
    let stop = AtomicBool::new(false);
    let has_bg = background.is_some();
    let steal0 = main_cpu.and_then(sysinfo::cpu_steal_ms);
    let bg_result = std::thread::scope(|sc| {
        let handle = background.map(|state| {
            let (mailbox, stop) = (&mailbox, &stop);
            sc.spawn(move || -> Result<Vec<u64>> {
                if let Some(c) = bg_cpu {
                    sysinfo::pin_current_thread(&[c]).map_err(|e| anyhow!(e))?;
                }
                let mut times = Vec::with_capacity(4096);
                while !stop.load(Ordering::Relaxed) {
                    let t0 = Instant::now();
                    state.round(None)?;
                    if times.len() < times.capacity() {
                        times.push(elapsed_ns(t0));
                    }
                    match &theta_handle {
                        // The mailbox is only busy while the worker copies a window in or out.
                        Some(h) => {
                            for _ in 0..1000 {
                                if h.offer(&state.theta) || stop.load(Ordering::Relaxed) {
                                    break;
                                }
                                std::thread::sleep(Duration::from_micros(100));
                            }
                        }
                        None => {
                            if let Ok(mut g) = mailbox.lock() {
                                g.1.copy_from_slice(&state.theta);
                                g.0 = true;
                            }
                        }
                    }
                }
                Ok(times)
            })
        });
        let fifo_set = if fifo { sysinfo::set_fifo(50) } else { Ok(()) };
        let start = Instant::now() + Duration::from_millis(20);
        for j in 0..m {
            let release = start + Duration::from_nanos(j as u64 * PERIOD_NS);
            let now = Instant::now();
            if now < release {
                std::thread::sleep(release - now);
            }
            let t_begin = Instant::now();
            if let Some(w) = worker.as_mut() {
                match w.poll_apply(&mut p) {
                    Ok(Some(_)) => {
                        if let (Some(d), true) = (due_at.take(), delays.len() < delays.capacity()) {
                            delays.push((j - d) as u64);
                        }
                    }
                    Ok(None) => {}
                    Err(_) => apply_errors += 1,
                }
            } else if has_bg {
                if let Ok(mut g) = mailbox.try_lock() {
                    if g.0 {
                        g.0 = false;
                        match p.model_mut().map(|mm| mm.set_theta(&g.1)) {
                            Some(Ok(())) => swaps += 1,
                            _ => swap_errors += 1,
                        }
                    }
                }
            }
            let src = &seq.imu[(k + j) % n];
            t_ns += PERIOD_NS as i64;
            let s = ImuSample::new(t_ns, src.acc_mps2, src.gyro_rps);
            let w0 = p.counters().windows;
            let _ = p.push(&s);
            let is_window = match worker.as_mut() {
                Some(w) => {
                    let _ = w.submit(&p);
                    let due = p.pending_window().map(|pw| pw.start_index);
                    let new = due.is_some() && due != last_due;
                    if new {
                        last_due = due;
                        due_at = Some(j);
                    }
                    new
                }
                None => p.counters().windows != w0,
            };
            let t_end = Instant::now();
            let proc_ns = u64::try_from((t_end - t_begin).as_nanos()).unwrap_or(u64::MAX);
            if is_window {
                windows += 1;
                if window_proc.len() < window_proc.capacity() {
                    window_proc.push(proc_ns);
                }
            }
            response.push(u64::try_from(t_end.saturating_duration_since(release).as_nanos()).unwrap_or(u64::MAX));
            processing.push(proc_ns);
            wake.push(u64::try_from(t_begin.saturating_duration_since(release).as_nanos()).unwrap_or(u64::MAX));
        }
        let normal = if fifo { sysinfo::set_normal() } else { Ok(()) };
        stop.store(true, Ordering::Relaxed);
        let bg = handle.map(|h| h.join().unwrap_or_else(|_| Err(anyhow!("the background round thread panicked"))));
        (bg, fifo_set.and(normal))
    });
    let (bg_result, sched_result): (Option<Result<Vec<u64>>>, Result<(), String>) = bg_result;
    sched_result.map_err(|e| anyhow!("scheduling policy of the paced thread: {e}"))?;
    let steal = steal0.zip(main_cpu.and_then(sysinfo::cpu_steal_ms)).map(|(a, b)| b - a);
    if swap_errors > 0 || apply_errors > 0 {
        bail!("{swap_errors} theta swaps and {apply_errors} window applications failed");
    }
    let worker_c = worker.as_mut().map(|w| {
        w.finish();
        w.counters()
    });
    let (rounds, round_p) = match bg_result {
        Some(r) => {
            let times = r?;
            (times.len() as u64, Some(percentiles_of(&times)))
        }
        None => (0, None),
    };
    let (dropped_busy, lost_other) = match worker_c {
        Some(c) => {
            swaps = c.theta_swaps - worker_c0.theta_swaps;
            (
                c.dropped_busy - worker_c0.dropped_busy,
                (c.dropped_missed + c.results_stale + c.failed)
                    - (worker_c0.dropped_missed + worker_c0.results_stale + worker_c0.failed),
            )
        }
        None => (0, 0),
    };
    delays.sort_unstable();
    let misses_response = count_over(&response, PERIOD_NS);
    let misses_processing = count_over(&processing, PERIOD_NS);
    let worker_policy = match inference {
        Inference::Worker(low) => {
            Some(format!("{}{}", low.describe(), main_cpu.map_or(String::new(), |c| format!(", CPU {c}"))))
        }
        Inference::Inline => None,
    };
    let bg_text = if has_bg {
        format!(
            "; update rounds back to back on {}, each new theta {}",
            bg_cpu.map_or("any CPU".to_string(), |c| format!("CPU {c}")),
            if worker.is_some() {
                "offered to the worker's mailbox and swapped in before its next window"
            } else {
                "swapped into the model between samples"
            }
        )
    } else {
        String::new()
    };
    let method = match &worker_policy {
        Some(wp) => format!(
            "paced: sample k released at t0 + k x 5 ms, the thread{} sleeps until the release, applies a finished window result, pushes the sample through the pipeline (external-velocity mode: EKF every sample) and, at a window boundary, copies the window to the InferenceWorker thread ({wp}: encoder + router + head + residual there), under the policy of the row (SCHED_FIFO priority 50 or time-sharing); response = release to the end of that work (pose out and window handed over), a miss when > 5 ms; processing = that work alone; result delay = samples from a window becoming due to its update applied{bg_text}",
            main_cpu.map_or(String::new(), |c| format!(" (pinned to CPU {c})")),
        ),
        None => format!(
            "for comparison, the network inline: the paced thread{} pushes each sample through the pipeline with the adapted model, running encoder + router + head + residual itself at window boundaries, under the policy of the row; response and processing as above{bg_text}",
            main_cpu.map_or(String::new(), |c| format!(" (pinned to CPU {c})")),
        ),
    };
    let mut scenario =
        if has_bg { "windows + adaptation rounds on the second core" } else { "windows (adapted model)" }.to_string();
    if worker.is_none() {
        scenario = format!("inline inference (for comparison): {scenario}");
    }
    Ok(DeadlineRow {
        scenario,
        policy: if fifo { "SCHED_FIFO".into() } else { "SCHED_OTHER".into() },
        method,
        period_ms: PERIOD_NS as f64 / 1e6,
        samples: m,
        windows,
        misses_response,
        misses_processing,
        response: percentiles(&mut response),
        processing: percentiles(&mut processing),
        wake_latency: percentiles(&mut wake),
        window_processing: percentiles(&mut window_proc),
        steal_ms_main_cpu: steal,
        background_rounds: rounds,
        background_round: round_p,
        theta_swaps: swaps,
        main_cpu,
        background_cpu: if has_bg { bg_cpu } else { None },
        inference: if worker.is_some() { "worker thread".into() } else { "inline".into() },
        worker_policy,
        windows_dropped_busy: dropped_busy,
        windows_lost_other: lost_other,
        result_delay_samples_p50: (!delays.is_empty()).then(|| delays[delays.len() / 2] as f64),
        result_delay_samples_max: delays.last().copied(),
    })
}
