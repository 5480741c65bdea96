//! The generated benchmark report: `report.json` (this module's [`Report`], serialised) and
//! `REPORT.md` ([`render_markdown`]). Every number in both comes from one run of the `latency`
//! binary; the command that produced it is part of the report.

use std::fmt::Write as _;

use serde::{Deserialize, Serialize};

use crate::peak::PeakResult;
use crate::sysinfo::MachineInfo;
use crate::traj::TrajDiff;
use crate::{Percentiles, SampleSplit};

/// Top-level keys every report has (the CI smoke test checks them).
pub const HEADLINE_KEYS: [&str; 7] = [
    "pipeline_vs_python_ratio",
    "pipeline_vs_torch_ratio",
    "realtime_factor_1thread",
    "window_latency_ms_p50",
    "window_latency_ms_p999",
    "deadline_misses",
    "fraction_of_peak_flops",
];

/// The whole report.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Report {
    /// Python reference pipeline time / Rust pipeline time, medians of one window cycle
    /// (S = 250 samples ending with a window), one thread each.
    pub pipeline_vs_python_ratio: Option<f64>,
    /// PyTorch eager inference of one window (1 thread, median) / Rust full pipeline for one
    /// window cycle (1 thread, median).
    pub pipeline_vs_torch_ratio: Option<f64>,
    /// Sequence duration / wall time of the full replay, one ONNX Runtime thread, one core.
    pub realtime_factor_1thread: Option<f64>,
    /// Rust window inference, encoder + head, 1 thread: median, ms.
    pub window_latency_ms_p50: Option<f64>,
    /// Same, 99.9th percentile, ms.
    pub window_latency_ms_p999: Option<f64>,
    /// Samples whose pose came out later than 5 ms after the sample's release, over both
    /// deadline scenarios (window inference; adaptation round on the second core), under
    /// `deadline_policy`.
    pub deadline_misses: u64,
    /// Scheduling policy of the paced thread in the rows `deadline_misses` counts (`SCHED_FIFO`
    /// when it could be set, else `SCHED_OTHER`).
    pub deadline_policy: String,
    /// The same count under plain time-sharing (`SCHED_OTHER`), when those rows ran.
    pub deadline_misses_timesharing: Option<u64>,
    /// Samples whose own processing (the push alone) took longer than 5 ms, both scenarios.
    pub deadline_misses_processing: u64,
    /// Achieved GFLOP/s of the encoder + head window (1 thread, median) / measured 1-core FMA peak.
    pub fraction_of_peak_flops: Option<f64>,
    pub settings: Settings,
    pub machine: MachineInfo,
    pub targets: Vec<TargetRow>,
    pub ratios: Vec<RatioRow>,
    pub window_inference: Vec<WindowRow>,
    pub pipeline: Vec<PipelineRow>,
    /// Rust vs Python reference trajectory on the same sequence (fairness check).
    pub reference_trajectory_diff: Option<TrajDiff>,
    /// Whether the Rust and Python pipelines counted the same windows and update outcomes.
    pub reference_counters_match: Option<bool>,
    pub ekf: Vec<EkfRow>,
    pub decoders: Vec<DecoderRow>,
    pub adaptation: Option<AdaptSection>,
    pub deadline: Vec<DeadlineRow>,
    pub ceiling: CeilingSection,
    pub memory: Vec<MemRow>,
    pub allocations: Vec<AllocRow>,
    pub peers: Vec<PeerInfo>,
    /// Anything that did not run, and why.
    pub notes: Vec<String>,
}

/// How the run was configured.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Settings {
    /// `full` or `quick`.
    pub mode: String,
    /// The command line that produced this report.
    pub command: String,
    /// The documented command that regenerates the committed report.
    pub reproduce: String,
    pub generated_unix_s: u64,
    pub bundle: String,
    /// The bundle's `provenance.training_data` (e.g. untrained weights).
    pub bundle_weights: String,
    pub sequence: String,
    pub sequence_samples: usize,
    pub sequence_duration_s: f64,
    pub ort_library: String,
    /// Whether single-thread measurements were pinned to CPU 0 (and the background round to CPU 1).
    pub pinned: bool,
    /// Scheduling policies the paced thread ran under (`other`, `fifo`, `both`).
    pub sched: String,
    pub window_iters: usize,
    pub deadline_seconds_per_scenario: f64,
    pub python: String,
    pub caveat: String,
}

/// One acceptance target.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TargetRow {
    pub target: String,
    pub value: Option<f64>,
    pub threshold: String,
    /// `None` when the value is missing.
    pub pass: Option<bool>,
}

/// One speed ratio and how it is defined.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RatioRow {
    pub name: String,
    pub value: Option<f64>,
    pub definition: String,
}

/// Window inference latency of one implementation and configuration.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct WindowRow {
    /// `rust-ort`, `python-ort` or `torch-eager`.
    pub implementation: String,
    /// `base` (encoder + head) or `adapted` (encoder + adapter router + head + adapter residual).
    pub variant: String,
    pub threads: usize,
    pub latency: Percentiles,
    /// FLOPs per window / median time, GFLOP/s.
    pub gflops_p50: Option<f64>,
    /// `gflops_p50` / FMA peak with the same number of threads.
    pub fraction_of_peak: Option<f64>,
}

/// Whole pipeline per sample, one implementation.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PipelineRow {
    /// `rust` or `python-reference`.
    pub implementation: String,
    pub threads: usize,
    pub samples: usize,
    pub windows: u64,
    pub duration_s: f64,
    pub wall_s: f64,
    pub realtime_factor: f64,
    pub per_sample: SampleSplit,
    /// The pipeline's own counters (windows, updates accepted / gated / invalid, faults).
    pub counters: serde_json::Value,
}

/// EKF cost at one clone-window size.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EkfRow {
    /// `rust` or `python-numpy`.
    pub implementation: String,
    pub n_clones: usize,
    /// Per IMU sample.
    pub propagate: Percentiles,
    /// Per clone (every 125 samples).
    pub clone: Option<Percentiles>,
    /// Per window: the window's segment updates (2 for mosaic-v1).
    pub update_window: Percentiles,
    pub updates_accepted: u64,
    pub updates_rejected: u64,
}

/// Wire decoder throughput.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DecoderRow {
    pub protocol: String,
    pub frame_bytes: usize,
    pub samples_per_pass: usize,
    pub bytes_per_pass: usize,
    /// Time of one pass over the whole stream.
    pub pass: Percentiles,
    pub mb_per_s_p50: f64,
    pub ns_per_sample_p50: f64,
    /// Samples the decoder returned per pass (must equal `samples_per_pass`).
    pub decoded_per_pass: usize,
}

/// Adapter train step and update round.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct AdaptSection {
    /// `runtime::adapt` or `graph-runner` (the train-step graph run directly).
    pub method: String,
    pub train_batch: usize,
    pub buffer_windows: usize,
    pub selected_windows: usize,
    pub train_steps_per_round: usize,
    pub train_step: Percentiles,
    pub score_buffer: Percentiles,
    pub select_top: Percentiles,
    pub round: Percentiles,
    /// Loss before the first and after the last measured step (sanity: finite).
    pub loss_first: f64,
    pub loss_last: f64,
}

/// One deadline scenario at 200 Hz.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DeadlineRow {
    pub scenario: String,
    /// Scheduling policy of the paced thread: `SCHED_OTHER` or `SCHED_FIFO`.
    pub policy: String,
    pub method: String,
    pub period_ms: f64,
    pub samples: usize,
    pub windows: u64,
    /// Samples whose pose came out more than one period after the sample's release.
    pub misses_response: u64,
    /// Samples whose own processing took more than one period.
    pub misses_processing: u64,
    /// Release to pose out.
    pub response: Percentiles,
    /// Processing of the sample alone.
    pub processing: Percentiles,
    /// Release to the start of processing (operating-system wake-up).
    pub wake_latency: Percentiles,
    /// Processing of the window-boundary samples alone (network + segment updates + EKF step).
    pub window_processing: Percentiles,
    /// CPU time the hypervisor took from the real-time CPU during the run (`steal` in
    /// `/proc/stat`), ms; `None` when not readable.
    pub steal_ms_main_cpu: Option<f64>,
    pub background_rounds: u64,
    pub background_round: Option<Percentiles>,
    pub theta_swaps: u64,
    pub main_cpu: Option<usize>,
    pub background_cpu: Option<usize>,
    /// Where the window's network ran: `worker thread` (an `InferenceWorker` beside the paced
    /// thread, as deployed) or `inline` (on the paced thread at the window-boundary sample, kept
    /// for comparison; not counted in the headline).
    #[serde(default)]
    pub inference: String,
    /// Scheduling and CPU of the inference worker thread (worker rows).
    #[serde(default)]
    pub worker_policy: Option<String>,
    /// Windows dropped because the worker was still busy with the previous one.
    #[serde(default)]
    pub windows_dropped_busy: u64,
    /// Windows lost otherwise: read too late, stale or failed results (worker rows).
    #[serde(default)]
    pub windows_lost_other: u64,
    /// Samples from a window becoming due to its result applied to the filter: median and
    /// maximum (worker rows; 5 ms per sample).
    #[serde(default)]
    pub result_delay_samples_p50: Option<f64>,
    #[serde(default)]
    pub result_delay_samples_max: Option<u64>,
}

impl DeadlineRow {
    /// Whether the network ran inline on the paced thread (the comparison rows).
    pub fn is_inline(&self) -> bool {
        self.inference == "inline"
    }
}

/// The compute ceiling.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CeilingSection {
    pub flops_per_window_base: Option<f64>,
    pub flops_per_window_adapted: Option<f64>,
    pub flops_source: String,
    pub peak_1thread: PeakResult,
    pub peak_all_threads: PeakResult,
}

/// Peak resident memory of one process.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct MemRow {
    pub process: String,
    pub peak_rss_mib: Option<f64>,
}

/// Heap allocations of one operation in steady state.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct AllocRow {
    pub what: String,
    /// Unit the per-unit numbers refer to (window, sample, step, round).
    pub per: String,
    pub units: u64,
    /// Rust global-allocator calls (alloc + realloc) per unit.
    pub rust_per_unit: f64,
    /// ONNX Runtime's own malloc/calloc/realloc calls per unit (libc interposition minus the
    /// Rust allocator's share).
    pub ort_per_unit: f64,
}

/// A peer implementation and whether it ran.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PeerInfo {
    pub name: String,
    pub available: bool,
    pub reason: Option<String>,
    pub command: String,
    pub versions: serde_json::Value,
    pub details: serde_json::Value,
}

impl PeerInfo {
    /// A peer that did not run (`reason` says why), with its command and versions when known.
    pub fn unavailable(name: &str, reason: String, command: String, versions: serde_json::Value) -> Self {
        Self {
            name: name.into(),
            available: false,
            reason: Some(reason),
            command,
            versions,
            details: serde_json::Value::Null,
        }
    }
}

fn f(v: Option<f64>, digits: usize) -> String {
    match v {
        Some(x) if x.is_finite() => format!("{x:.digits$}"),
        _ => "n/a".into(),
    }
}

fn us(v: f64) -> String {
    if !v.is_finite() {
        "n/a".into()
    } else if v >= 1000.0 {
        format!("{:.2} ms", v / 1e3)
    } else if v >= 10.0 {
        format!("{v:.0} µs")
    } else {
        format!("{v:.2} µs")
    }
}

fn prow(p: &Percentiles) -> String {
    format!("{} | {} | {} | {} | {}", p.n, us(p.p50_us), us(p.p99_us), us(p.p999_us), us(p.max_us))
}

/// Renders the Markdown report.
pub fn render_markdown(r: &Report) -> String {
    let mut s = String::new();
    let s_ = &r.settings;
    let _ = writeln!(s, "# MosaicIMU Edge: latency on 2 cores\n");
    let _ = writeln!(s, "Generated by the benchmark harness; do not edit by hand. Regenerate with:\n");
    let _ = writeln!(s, "```\n{}\n```\n", s_.reproduce);
    let _ = writeln!(s, "This file came from: `{}` ({} mode).\n", s_.command, s_.mode);
    let _ = writeln!(s, "> {}\n", s_.caveat);
    let _ = writeln!(s, "## Headline (one run)\n");
    let _ = writeln!(s, "| metric | value |\n|---|---|");
    let _ = writeln!(
        s,
        "| full pipeline vs Python reference (median window cycle, 1 thread) | {}x |",
        f(r.pipeline_vs_python_ratio, 1)
    );
    let _ = writeln!(
        s,
        "| full pipeline vs PyTorch eager inference alone (1 thread) | {}x |",
        f(r.pipeline_vs_torch_ratio, 2)
    );
    let _ = writeln!(s, "| real-time factor, full replay, 1 thread | {}x |", f(r.realtime_factor_1thread, 0));
    let _ = writeln!(
        s,
        "| window inference (encoder + head, 1 thread) p50 / p99.9 | {} / {} ms |",
        f(r.window_latency_ms_p50, 3),
        f(r.window_latency_ms_p999, 3)
    );
    let _ = writeln!(
        s,
        "| deadline misses at 200 Hz (5 ms, release to pose out), {} | {} |",
        r.deadline_policy, r.deadline_misses
    );
    if let Some(m) = r.deadline_misses_timesharing {
        let _ = writeln!(s, "| same, paced thread under plain time-sharing (SCHED_OTHER) | {m} |");
    }
    let _ = writeln!(s, "| samples whose processing alone exceeded 5 ms | {} |", r.deadline_misses_processing);
    let _ = writeln!(
        s,
        "| fraction of 1-core FMA peak (encoder + head) | {} |\n",
        f(r.fraction_of_peak_flops.map(|x| x * 100.0), 1) + " %"
    );

    let _ = writeln!(s, "## Targets\n\n| target | value | threshold | pass |\n|---|---|---|---|");
    for t in &r.targets {
        let pass = match t.pass {
            Some(true) => "yes",
            Some(false) => "**no**",
            None => "n/a",
        };
        let _ = writeln!(s, "| {} | {} | {} | {} |", t.target, f(t.value, 2), t.threshold, pass);
    }
    let _ = writeln!(s, "\n## Speed ratios\n\n| ratio | value | definition |\n|---|---|---|");
    for x in &r.ratios {
        let _ = writeln!(s, "| {} | {} | {} |", x.name, f(x.value, 2), x.definition);
    }

    let m = &r.machine;
    let _ = writeln!(s, "\n## Machine and settings\n");
    let _ = writeln!(s, "| | |\n|---|---|");
    let _ = writeln!(
        s,
        "| CPU | {} ({} logical CPUs, {}, {}) |",
        m.cpu_model,
        m.logical_cpus,
        m.arch,
        if m.virtualised { "virtual machine" } else { "bare metal" }
    );
    let _ = writeln!(
        s,
        "| kernel / governor / nice | {} / {} / {} |",
        m.kernel,
        m.governor,
        m.nice.map_or("n/a".into(), |n| n.to_string())
    );
    let _ = writeln!(
        s,
        "| load average at start / end | {:.2} {:.2} {:.2} / {:.2} {:.2} {:.2} |",
        m.load_avg_start[0],
        m.load_avg_start[1],
        m.load_avg_start[2],
        m.load_avg_end[0],
        m.load_avg_end[1],
        m.load_avg_end[2]
    );
    let _ = writeln!(s, "| bundle | {} ({}) |", s_.bundle, s_.bundle_weights);
    let _ = writeln!(
        s,
        "| sequence | {} ({} samples, {:.1} s) |",
        s_.sequence, s_.sequence_samples, s_.sequence_duration_s
    );
    let _ = writeln!(s, "| ONNX Runtime | {} |", s_.ort_library);
    let _ = writeln!(
        s,
        "| pinning / paced-thread scheduling | {} / {} |",
        if s_.pinned { "single-thread work on the first allowed CPU, background round on the second" } else { "off" },
        s_.sched
    );
    let _ = writeln!(
        s,
        "| window iterations / deadline run per scenario | {} / {:.0} s |",
        s_.window_iters, s_.deadline_seconds_per_scenario
    );
    let _ = writeln!(s, "| Python | {} |", s_.python);

    let _ = writeln!(s, "\n## Window inference\n\nEvery iteration recorded; nearest-rank percentiles. GFLOP/s = FLOPs per window / median.\n");
    let _ = writeln!(s, "| implementation | graphs | threads | n | p50 | p99 | p99.9 | max | GFLOP/s | of peak |\n|---|---|---|---|---|---|---|---|---|---|");
    for w in &r.window_inference {
        let graphs = if w.variant == "adapted" { "encoder + router + head + residual" } else { "encoder + head" };
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {} |",
            w.implementation,
            graphs,
            w.threads,
            prow(&w.latency),
            f(w.gflops_p50, 1),
            f(w.fraction_of_peak.map(|x| x * 100.0), 1) + " %"
        );
    }

    let _ = writeln!(s, "\n## Whole pipeline per sample (sample in -> pose out)\n");
    let _ = writeln!(s, "| implementation | samples | p50 | p99 | p99.9 | max | window-boundary p50 / max | window cycle p50 | real-time factor |\n|---|---|---|---|---|---|---|---|---|");
    for p in &r.pipeline {
        let a = &p.per_sample.all;
        let b = &p.per_sample.window_boundary;
        let _ = writeln!(
            s,
            "| {} ({} thread) | {} | {} | {} | {} | {} | {} / {} | {} | {:.0}x |",
            p.implementation,
            p.threads,
            a.n,
            us(a.p50_us),
            us(a.p99_us),
            us(a.p999_us),
            us(a.max_us),
            us(b.p50_us),
            us(b.max_us),
            us(p.per_sample.cycle.p50_us),
            p.realtime_factor
        );
    }
    if let Some(d) = &r.reference_trajectory_diff {
        let _ = writeln!(
            s,
            "\nRust vs Python reference trajectory: {} shared poses, max {:.3e} m ({:.1e} of the path), RMS {:.3e} m, final {:.3e} m over a {:.1} m path; counters match: {}.",
            d.matched,
            d.max_m,
            d.max_m / d.path_length_m,
            d.rms_m,
            d.final_m,
            d.path_length_m,
            r.reference_counters_match.map_or("n/a", |b| if b { "yes" } else { "no" })
        );
    }

    let _ = writeln!(s, "\n## EKF\n\nPer IMU sample (propagation) and per window (its segment updates), N clones.\n");
    let _ = writeln!(s, "| implementation | N | propagate p50 / p99.9 / max | clone p50 | window update p50 / p99.9 / max | updates accepted / rejected |\n|---|---|---|---|---|---|");
    for e in &r.ekf {
        let _ = writeln!(
            s,
            "| {} | {} | {} / {} / {} | {} | {} / {} / {} | {} / {} |",
            e.implementation,
            e.n_clones,
            us(e.propagate.p50_us),
            us(e.propagate.p999_us),
            us(e.propagate.max_us),
            e.clone.map_or("n/a".into(), |c| us(c.p50_us)),
            us(e.update_window.p50_us),
            us(e.update_window.p999_us),
            us(e.update_window.max_us),
            e.updates_accepted,
            e.updates_rejected
        );
    }

    let _ = writeln!(s, "\n## Wire decoders\n\n| protocol | frame bytes | MB/s (p50 pass) | ns per sample | passes | pass p50 / max |\n|---|---|---|---|---|---|");
    for d in &r.decoders {
        let _ = writeln!(
            s,
            "| {} | {} | {:.1} | {:.0} | {} | {} / {} |",
            d.protocol,
            d.frame_bytes,
            d.mb_per_s_p50,
            d.ns_per_sample_p50,
            d.pass.n,
            us(d.pass.p50_us),
            us(d.pass.max_us)
        );
    }

    if let Some(a) = &r.adaptation {
        let _ = writeln!(
            s,
            "\n## Adaptation ({})\n\nUpdate round = score {} buffered windows (adapter router) + select the top {} by mismatch + {} train steps of batch {}.\n",
            a.method, a.buffer_windows, a.selected_windows, a.train_steps_per_round, a.train_batch
        );
        let _ = writeln!(s, "| part | n | p50 | p99 | p99.9 | max |\n|---|---|---|---|---|---|");
        for (name, p) in [
            ("train step", &a.train_step),
            ("score buffer", &a.score_buffer),
            ("select top", &a.select_top),
            ("whole round", &a.round),
        ] {
            let _ = writeln!(s, "| {name} | {} |", prow(p));
        }
        let _ = writeln!(s, "\nLoss first / last measured step: {:.4} / {:.4}.", a.loss_first, a.loss_last);
    }

    let _ = writeln!(s, "\n## Deadlines at 200 Hz\n");
    let mut seen: Vec<&str> = Vec::new();
    for d in &r.deadline {
        if !seen.contains(&d.scenario.as_str()) {
            seen.push(&d.scenario);
            let _ = writeln!(s, "- **{}**: {}", d.scenario, d.method);
        }
    }
    let _ = writeln!(s, "\n| scenario | policy | inference | samples | windows | misses (response) | misses (processing) | response p50 / p99.9 / max | processing p99.9 / max | window-sample processing p50 / max | wake-up p99.9 / max | windows dropped (busy / other) | result delay p50 / max (samples) | steal on the real-time CPU | background rounds (p50) |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    for d in &r.deadline {
        let delay = match (d.result_delay_samples_p50, d.result_delay_samples_max) {
            (Some(p), Some(m)) => format!("{p:.0} / {m}"),
            _ => "-".into(),
        };
        let dropped = if d.is_inline() {
            "-".to_string()
        } else {
            format!("{} / {}", d.windows_dropped_busy, d.windows_lost_other)
        };
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {} | {} | {} / {} / {} | {} / {} | {} / {} | {} / {} | {} | {} | {} | {}{} |",
            d.scenario,
            d.policy,
            d.worker_policy.as_ref().map_or_else(|| d.inference.clone(), |w| format!("{} ({w})", d.inference)),
            d.samples,
            d.windows,
            d.misses_response,
            d.misses_processing,
            us(d.response.p50_us),
            us(d.response.p999_us),
            us(d.response.max_us),
            us(d.processing.p999_us),
            us(d.processing.max_us),
            us(d.window_processing.p50_us),
            us(d.window_processing.max_us),
            us(d.wake_latency.p999_us),
            us(d.wake_latency.max_us),
            dropped,
            delay,
            f(d.steal_ms_main_cpu, 0) + " ms",
            d.background_rounds,
            d.background_round.map_or(String::new(), |p| format!(" ({})", us(p.p50_us)))
        );
    }

    let c = &r.ceiling;
    let _ = writeln!(s, "\n## Ceiling\n");
    let _ = writeln!(
        s,
        "FLOPs per window: encoder + head {} MFLOP, adapted (with router and residual) {} MFLOP ({}). FMA peak ({}, {} lanes, from each thread's CPU time): {:.1} GFLOP/s on 1 thread, {:.1} GFLOP/s on {} threads (wall clock: {:.1} and {:.1}).\n",
        f(c.flops_per_window_base.map(|x| x / 1e6), 1),
        f(c.flops_per_window_adapted.map(|x| x / 1e6), 1),
        c.flops_source,
        c.peak_1thread.isa,
        c.peak_1thread.lanes,
        c.peak_1thread.gflops,
        c.peak_all_threads.gflops,
        c.peak_all_threads.threads,
        c.peak_1thread.gflops_wall,
        c.peak_all_threads.gflops_wall
    );
    let _ = writeln!(s, "## Memory and allocations\n\n| process | peak RSS |\n|---|---|");
    for m in &r.memory {
        let _ = writeln!(s, "| {} | {} MiB |", m.process, f(m.peak_rss_mib, 1));
    }
    let _ = writeln!(s, "\n| operation (steady state) | per | units | Rust allocations per unit | ONNX Runtime mallocs per unit |\n|---|---|---|---|---|");
    for a in &r.allocations {
        let _ =
            writeln!(s, "| {} | {} | {} | {:.2} | {:.1} |", a.what, a.per, a.units, a.rust_per_unit, a.ort_per_unit);
    }

    let _ = writeln!(s, "\n## Peers\n");
    for p in &r.peers {
        if p.available {
            let _ = writeln!(s, "- **{}**: `{}`; versions {}", p.name, p.command, p.versions);
        } else {
            let _ = writeln!(s, "- **{}**: not run ({})", p.name, p.reason.as_deref().unwrap_or("unknown reason"));
        }
    }
    if !r.notes.is_empty() {
        let _ = writeln!(s, "\n## Notes\n");
        for n in &r.notes {
            let _ = writeln!(s, "- {n}");
        }
    }
    s
}

#[cfg(test)]
#[allow(clippy::expect_used, clippy::unwrap_used, clippy::panic)]
mod tests {
    use super::*;

    fn pct(v: f64) -> Percentiles {
        Percentiles { n: 10, p50_us: v, p99_us: v, p999_us: v, max_us: v, mean_us: v }
    }

    fn sample_report() -> Report {
        let peak = PeakResult {
            isa: "scalar".into(),
            lanes: 1,
            threads: 1,
            gflops: 10.0,
            gflops_wall: 9.0,
            gflops_per_thread: 10.0,
        };
        Report {
            pipeline_vs_python_ratio: Some(12.5),
            pipeline_vs_torch_ratio: Some(1.5),
            realtime_factor_1thread: Some(300.0),
            window_latency_ms_p50: Some(3.0),
            window_latency_ms_p999: None,
            deadline_misses: 0,
            deadline_policy: "SCHED_FIFO".into(),
            deadline_misses_timesharing: Some(2),
            deadline_misses_processing: 0,
            fraction_of_peak_flops: Some(0.2),
            settings: Settings {
                mode: "quick".into(),
                command: "latency --quick".into(),
                reproduce: "cargo run --release -p mosaic-benches --bin latency -- --out benches".into(),
                generated_unix_s: 0,
                bundle: "models/mosaic-v1".into(),
                bundle_weights: "untrained".into(),
                sequence: "seq".into(),
                sequence_samples: 100,
                sequence_duration_s: 0.5,
                ort_library: "lib".into(),
                pinned: true,
                sched: "both".into(),
                window_iters: 5,
                deadline_seconds_per_scenario: 1.0,
                python: "py".into(),
                caveat: "shared machine".into(),
            },
            machine: MachineInfo::probe(),
            targets: vec![TargetRow {
                target: "t".into(),
                value: Some(1.0),
                threshold: ">= 5".into(),
                pass: Some(false),
            }],
            ratios: vec![],
            window_inference: vec![WindowRow {
                implementation: "rust-ort".into(),
                variant: "base".into(),
                threads: 1,
                latency: pct(3000.0),
                gflops_p50: Some(30.0),
                fraction_of_peak: Some(0.3),
            }],
            pipeline: vec![],
            reference_trajectory_diff: None,
            reference_counters_match: None,
            ekf: vec![],
            decoders: vec![],
            adaptation: None,
            deadline: vec![],
            ceiling: CeilingSection {
                flops_per_window_base: Some(1e8),
                flops_per_window_adapted: None,
                flops_source: "manifest".into(),
                peak_1thread: peak.clone(),
                peak_all_threads: peak,
            },
            memory: vec![MemRow { process: "rust".into(), peak_rss_mib: Some(50.0) }],
            allocations: vec![],
            peers: vec![PeerInfo {
                name: "torch".into(),
                available: false,
                reason: Some("missing".into()),
                command: String::new(),
                versions: serde_json::Value::Null,
                details: serde_json::Value::Null,
            }],
            notes: vec!["a note".into()],
        }
    }

    #[test]
    fn json_has_headline_keys_and_roundtrips() {
        let r = sample_report();
        let v = serde_json::to_value(&r).expect("serialise");
        for k in HEADLINE_KEYS {
            assert!(v.get(k).is_some(), "missing {k}");
        }
        assert!(v["window_latency_ms_p999"].is_null());
        let back: Report = serde_json::from_value(v).expect("deserialise");
        assert_eq!(back.pipeline_vs_python_ratio, Some(12.5));
    }

    #[test]
    fn markdown_shows_values_and_failures() {
        let md = render_markdown(&sample_report());
        assert!(md.contains("12.5x"), "{md}");
        assert!(md.contains("**no**"));
        assert!(md.contains("3.00 ms"));
        assert!(md.contains("not run (missing)"));
        assert!(md.contains("plain time-sharing (SCHED_OTHER) | 2 |"));
        assert!(md.contains("cargo run --release -p mosaic-benches --bin latency -- --out benches"));
    }
}
