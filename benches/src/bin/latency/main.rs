//! `latency`: the real-time benchmark of MosaicIMU Edge on a small multi-core board, with its
//! peers, in one run. Writes `report.json` and `REPORT.md`.
//!
//! ```text
//! cargo run --release -p mosaic-benches --bin latency -- [--quick] [--out benches]
//! ```
//!
//! What one run measures (every iteration recorded, nearest-rank p50 / p99 / p99.9 / max):
//! - window inference: encoder + head, and encoder + adapter router + head + adapter residual,
//!   with 1 and 2 ONNX Runtime threads (one child process per thread count: ONNX Runtime's
//!   environment and thread pool are per process);
//! - the EKF: propagation per IMU sample and the segment updates per window for N = 4, 8, 16;
//! - the whole pipeline per sample (sample in -> pose out), window-boundary samples separately,
//!   and the real-time factor of the full replay on one thread;
//! - the wire decoders (MB/s), the adapter train step and the update round (M = 64 of 256);
//! - deadline misses at 200 Hz while windows run, and while update rounds run on the second core,
//!   with the network on an `InferenceWorker` thread beside the paced thread (as deployed) and,
//!   for comparison, inline on the paced thread;
//! - peers on the same graphs and data: the Python reference pipeline (onnxruntime + NumPy EKF)
//!   and PyTorch eager inference; the FMA peak; peak RSS; Rust and ONNX Runtime allocations.
//!
//! Options: `--quick` (CI smoke mode, well under a minute), `--out DIR` (default `benches`),
//! `--bundle DIR`, `--sequence DIR`, `--max-samples N`, `--python PATH`, `--export-dir DIR`
//! (where `mosaic_export` lives; default `$MOSAIC_EXPORT_DIR` or `export/`), `--no-peers`,
//! `--no-pin`, `--sched other|fifo|both` (scheduling policy of the paced 200 Hz thread; default
//! both), `--window-iters N`, `--deadline-seconds S`.

mod micro;
mod ortwork;
mod peers;

use std::alloc::{GlobalAlloc, Layout, System};
use std::path::{Path, PathBuf};
use std::process::{Command, ExitCode};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use anyhow::{bail, Context, Result};
use mosaic_benches::peak::fma_peak;
use mosaic_benches::report::{
    render_markdown, AllocRow, CeilingSection, MemRow, PeerInfo, PipelineRow, RatioRow, Report, Settings, TargetRow,
    WindowRow, HEADLINE_KEYS,
};
use mosaic_benches::sysinfo::{self, MachineInfo};
use mosaic_benches::{speed_ratio, split_samples, traj, Percentiles};

// ------------------------------------------------------------------------------------------------
// Allocation accounting: a counting global allocator (Rust) and libc malloc interposition (ONNX
// Runtime's C++ code, which the Rust allocator never sees). Symbols defined in the executable take
// precedence over libc's for the whole process, libonnxruntime.so included.

static RUST_ALLOCS: AtomicU64 = AtomicU64::new(0);
static RUST_VIA_MALLOC: AtomicU64 = AtomicU64::new(0);
static MALLOC_CALLS: AtomicU64 = AtomicU64::new(0);

/// Alignment up to which the system allocator calls plain malloc/calloc/realloc.
const MALLOC_ALIGN: usize = 16;

struct Counting;

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        count_rust(l.align(), l.size());
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.alloc(l) }
    }
    unsafe fn alloc_zeroed(&self, l: Layout) -> *mut u8 {
        count_rust(l.align(), l.size());
        // SAFETY: as above.
        unsafe { System.alloc_zeroed(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        // SAFETY: as above.
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        count_rust(l.align(), n);
        // SAFETY: as above.
        unsafe { System.realloc(p, l, n) }
    }
}

fn count_rust(align: usize, size: usize) {
    RUST_ALLOCS.fetch_add(1, Ordering::Relaxed);
    if align <= MALLOC_ALIGN && align <= size {
        RUST_VIA_MALLOC.fetch_add(1, Ordering::Relaxed);
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[cfg(all(target_os = "linux", target_env = "gnu"))]
mod interpose {
    #![allow(unsafe_code)]
    use super::{Ordering, MALLOC_CALLS};
    use core::ffi::c_void;

    unsafe extern "C" {
        fn __libc_malloc(size: usize) -> *mut c_void;
        fn __libc_calloc(n: usize, size: usize) -> *mut c_void;
        fn __libc_realloc(p: *mut c_void, size: usize) -> *mut c_void;
    }

    #[unsafe(no_mangle)]
    pub unsafe extern "C" fn malloc(size: usize) -> *mut c_void {
        MALLOC_CALLS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: glibc's own allocator entry point, same contract as malloc.
        unsafe { __libc_malloc(size) }
    }

    #[unsafe(no_mangle)]
    pub unsafe extern "C" fn calloc(n: usize, size: usize) -> *mut c_void {
        MALLOC_CALLS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: as above.
        unsafe { __libc_calloc(n, size) }
    }

    #[unsafe(no_mangle)]
    pub unsafe extern "C" fn realloc(p: *mut c_void, size: usize) -> *mut c_void {
        MALLOC_CALLS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: as above.
        unsafe { __libc_realloc(p, size) }
    }

    pub const ACTIVE: bool = true;
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
mod interpose {
    pub const ACTIVE: bool = false;
}

/// Allocation counters at one instant.
#[derive(Debug, Clone, Copy)]
pub struct AllocSnap {
    rust: u64,
    rust_via_malloc: u64,
    malloc: u64,
}

/// Reads the counters.
pub fn alloc_snapshot() -> AllocSnap {
    AllocSnap {
        rust: RUST_ALLOCS.load(Ordering::SeqCst),
        rust_via_malloc: RUST_VIA_MALLOC.load(Ordering::SeqCst),
        malloc: MALLOC_CALLS.load(Ordering::SeqCst),
    }
}

/// Allocations between two snapshots, per unit.
pub fn alloc_row(what: &str, per: &str, units: u64, a: AllocSnap, b: AllocSnap) -> AllocRow {
    let u = units.max(1) as f64;
    let rust = b.rust.saturating_sub(a.rust) as f64;
    let ort = if interpose::ACTIVE {
        let total = b.malloc.saturating_sub(a.malloc);
        let rust_share = b.rust_via_malloc.saturating_sub(a.rust_via_malloc);
        total.saturating_sub(rust_share) as f64 / u
    } else {
        f64::NAN
    };
    AllocRow { what: what.to_string(), per: per.to_string(), units, rust_per_unit: rust / u, ort_per_unit: ort }
}

// ------------------------------------------------------------------------------------------------
// Options

/// Command-line options (shared by the orchestrator and its child processes).
#[derive(Debug, Clone)]
pub struct Opts {
    pub quick: bool,
    pub out: PathBuf,
    pub repo: PathBuf,
    pub bundle: PathBuf,
    pub sequence: PathBuf,
    pub max_samples: Option<usize>,
    pub python: PathBuf,
    pub export_dir: PathBuf,
    pub no_peers: bool,
    pub pin: bool,
    /// Scheduling policies of the paced thread: `other`, `fifo` or `both`.
    pub sched: String,
    pub window_iters: usize,
    pub deadline_s: f64,
    /// Child role (`ort`) and its ONNX Runtime thread count and output file.
    pub child: Option<String>,
    pub threads: usize,
    pub child_out: Option<PathBuf>,
    pub work: PathBuf,
}

/// Iteration counts of one mode.
#[derive(Debug, Clone, Copy)]
pub struct Sizes {
    pub window_warm: usize,
    pub ekf_passes: usize,
    pub decoder_samples: usize,
    pub decoder_passes: usize,
    pub train_steps: usize,
    pub rounds: usize,
    pub buffer_distinct: usize,
    pub py_window_iters: usize,
    pub torch_iters: usize,
}

impl Opts {
    pub fn sizes(&self) -> Sizes {
        if self.quick {
            Sizes {
                window_warm: 5,
                ekf_passes: 1,
                decoder_samples: 20_000,
                decoder_passes: 3,
                train_steps: 4,
                rounds: 1,
                buffer_distinct: 16,
                py_window_iters: 20,
                torch_iters: 20,
            }
        } else {
            Sizes {
                window_warm: 50,
                ekf_passes: 8,
                decoder_samples: 50_000,
                decoder_passes: 30,
                train_steps: 100,
                rounds: 10,
                buffer_distinct: 256,
                py_window_iters: 500,
                torch_iters: 500,
            }
        }
    }

    /// Arguments that reproduce these options in a child process.
    fn child_args(&self, role: &str, threads: usize, out: &Path) -> Vec<String> {
        let mut a = vec![
            "--child".into(),
            role.into(),
            "--threads".into(),
            threads.to_string(),
            "--child-out".into(),
            out.display().to_string(),
            "--repo".into(),
            self.repo.display().to_string(),
            "--bundle".into(),
            self.bundle.display().to_string(),
            "--sequence".into(),
            self.sequence.display().to_string(),
            "--window-iters".into(),
            self.window_iters.to_string(),
            "--deadline-seconds".into(),
            self.deadline_s.to_string(),
            "--work".into(),
            self.work.display().to_string(),
        ];
        if let Some(n) = self.max_samples {
            a.push("--max-samples".into());
            a.push(n.to_string());
        }
        a.push("--sched".into());
        a.push(self.sched.clone());
        for (flag, on) in [("--quick", self.quick), ("--no-pin", !self.pin)] {
            if on {
                a.push(flag.into());
            }
        }
        a
    }
}

fn default_repo() -> PathBuf {
    let compiled = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    if compiled.join("Cargo.toml").is_file() {
        return compiled.canonicalize().unwrap_or(compiled);
    }
    std::env::current_dir().unwrap_or_else(|_| PathBuf::from("."))
}

fn parse_args() -> Result<Opts> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut quick = false;
    let mut out: Option<PathBuf> = None;
    let mut repo: Option<PathBuf> = None;
    let mut bundle: Option<PathBuf> = None;
    let mut sequence: Option<PathBuf> = None;
    let mut max_samples: Option<usize> = None;
    let mut python: Option<PathBuf> = None;
    let mut export_dir: Option<PathBuf> = std::env::var_os("MOSAIC_EXPORT_DIR").map(PathBuf::from);
    let (mut no_peers, mut pin) = (false, true);
    let mut sched = "both".to_string();
    let mut window_iters: Option<usize> = None;
    let mut deadline_s: Option<f64> = None;
    let mut child: Option<String> = None;
    let mut threads = 1usize;
    let mut child_out: Option<PathBuf> = None;
    let mut work: Option<PathBuf> = None;
    let mut it = args.iter();
    while let Some(a) = it.next() {
        let mut val =
            |name: &str| -> Result<String> { it.next().cloned().with_context(|| format!("{name} needs a value")) };
        match a.as_str() {
            "--quick" => quick = true,
            "--out" => out = Some(PathBuf::from(val("--out")?)),
            "--repo" => repo = Some(PathBuf::from(val("--repo")?)),
            "--bundle" => bundle = Some(PathBuf::from(val("--bundle")?)),
            "--sequence" => sequence = Some(PathBuf::from(val("--sequence")?)),
            "--max-samples" => max_samples = Some(val("--max-samples")?.parse().context("--max-samples")?),
            "--python" => python = Some(PathBuf::from(val("--python")?)),
            "--export-dir" => export_dir = Some(PathBuf::from(val("--export-dir")?)),
            "--no-peers" => no_peers = true,
            "--no-pin" => pin = false,
            "--sched" => sched = val("--sched")?,
            "--window-iters" => window_iters = Some(val("--window-iters")?.parse().context("--window-iters")?),
            "--deadline-seconds" => {
                deadline_s = Some(val("--deadline-seconds")?.parse().context("--deadline-seconds")?)
            }
            "--child" => child = Some(val("--child")?),
            "--threads" => threads = val("--threads")?.parse().context("--threads")?,
            "--child-out" => child_out = Some(PathBuf::from(val("--child-out")?)),
            "--work" => work = Some(PathBuf::from(val("--work")?)),
            "-h" | "--help" => {
                println!("{}", include_str!("usage.txt"));
                std::process::exit(0);
            }
            other => bail!("unknown argument `{other}` (see --help)"),
        }
    }
    let repo = repo.unwrap_or_else(default_repo);
    if quick && max_samples.is_none() {
        max_samples = Some(3000);
    }
    let deadline_s = deadline_s.unwrap_or(if quick { 2.0 } else { 30.0 });
    if !(deadline_s > 0.0 && deadline_s <= 3600.0) {
        bail!("--deadline-seconds must be in (0, 3600], got {deadline_s}");
    }
    if !matches!(sched.as_str(), "other" | "fifo" | "both") {
        bail!("--sched must be other, fifo or both, got `{sched}`");
    }
    if threads == 0 || threads > 16 {
        bail!("--threads must be 1..=16");
    }
    Ok(Opts {
        quick,
        out: out.unwrap_or_else(|| repo.join("benches")),
        bundle: bundle.unwrap_or_else(|| repo.join("models/mosaic-v1")),
        sequence: sequence.unwrap_or_else(|| repo.join("data/eval/euroc_V1_01_easy")),
        max_samples,
        python: python.unwrap_or_else(|| repo.join(".venv/bin/python")),
        export_dir: export_dir.unwrap_or_else(|| repo.join("export")),
        no_peers,
        pin,
        sched,
        window_iters: window_iters.unwrap_or(if quick { 30 } else { 2000 }).max(1),
        deadline_s,
        child,
        threads,
        child_out,
        work: work.unwrap_or_else(|| std::env::temp_dir().join(format!("mosaic-bench-{}", std::process::id()))),
        repo,
    })
}

fn main() -> ExitCode {
    let opts = match parse_args() {
        Ok(o) => o,
        Err(e) => {
            eprintln!("error: {e:#}");
            return ExitCode::from(2);
        }
    };
    let result = match opts.child.as_deref() {
        Some("ort") => ortwork::child_main(&opts),
        Some(other) => Err(anyhow::anyhow!("unknown child role `{other}`")),
        None => orchestrate(&opts),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// Progress line on stderr.
pub fn say(msg: &str) {
    eprintln!("[latency] {msg}");
}

fn mib(kib: Option<u64>) -> Option<f64> {
    kib.map(|k| k as f64 / 1024.0)
}

fn opt(x: f64) -> Option<f64> {
    x.is_finite().then_some(x)
}

fn run_child(opts: &Opts, threads: usize) -> Result<ortwork::OrtChildResult> {
    let out = opts.work.join(format!("ort{threads}.json"));
    let exe = std::env::current_exe().context("locating this executable")?;
    say(&format!("ONNX Runtime child with {threads} intra-op thread(s)"));
    let status = Command::new(&exe)
        .args(opts.child_args("ort", threads, &out))
        .status()
        .with_context(|| format!("starting {}", exe.display()))?;
    if !status.success() {
        bail!("the {threads}-thread ONNX Runtime child failed ({status}); see its output above");
    }
    let text = std::fs::read_to_string(&out).with_context(|| format!("reading {}", out.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", out.display()))
}

fn orchestrate(opts: &Opts) -> Result<()> {
    let command = std::iter::once("latency".to_string()).chain(std::env::args().skip(1)).collect::<Vec<_>>().join(" ");
    std::fs::create_dir_all(&opts.work).with_context(|| format!("creating {}", opts.work.display()))?;
    std::fs::create_dir_all(&opts.out).with_context(|| format!("creating {}", opts.out.display()))?;
    let sizes = opts.sizes();
    let mut notes: Vec<String> = Vec::new();
    let mut machine = MachineInfo::probe();
    let allowed = sysinfo::allowed_cpus();
    say(&format!(
        "{} on {} logical CPUs (allowed {:?}), load {:?}",
        machine.cpu_model, machine.logical_cpus, allowed, machine.load_avg_start
    ));
    let bundle = mosaic_runtime::bundle::Bundle::load(&opts.bundle)
        .with_context(|| format!("bundle {}", opts.bundle.display()))?;
    let seq = ortwork::load_sequence(opts)?;

    // 1. Ceiling: FMA peak on one thread and on every allowed CPU.
    say("FMA peak");
    // Best of several short repetitions: other jobs on the machine only ever lower the number.
    let peak_dur = Duration::from_millis(if opts.quick { 40 } else { 150 });
    let reps = if opts.quick { 5 } else { 12 };
    let peak1 = fma_peak(1, peak_dur, reps);
    let peak_all = fma_peak(allowed.len().max(1), peak_dur, reps);

    // 2. CPU-only micro benchmarks on the first allowed CPU.
    let pinned_main = opts.pin && pin_to(&allowed, 0, &mut notes);
    say("wire decoders");
    let decoders = micro::decoders(&seq, sizes.decoder_samples, sizes.decoder_passes)?;
    say("EKF N = 4, 8, 16");
    let mut ekf_rows = vec![
        micro::ekf_bench::<4>(&seq, sizes.ekf_passes)?,
        micro::ekf_bench::<8>(&seq, sizes.ekf_passes)?,
        micro::ekf_bench::<16>(&seq, sizes.ekf_passes)?,
    ];
    if pinned_main {
        // Children and peers start from the full mask.
        if let Err(e) = sysinfo::pin_current_thread(&allowed) {
            notes.push(format!("could not restore the CPU mask: {e}"));
        }
    }

    // 3. ONNX Runtime children.
    let one = run_child(opts, 1)?;
    let two = run_child(opts, 2)?;
    notes.extend(one.notes.iter().cloned());

    // 4. Peers.
    let mut peer_infos = Vec::new();
    let (py, torch) = if opts.no_peers {
        notes.push("peers skipped (--no-peers): the ratios are missing".into());
        (None, None)
    } else {
        let py = peers::run_reference(opts, &sizes);
        let torch = peers::run_torch(opts, &sizes);
        (Some(py), Some(torch))
    };

    // 5. Assemble.
    let flops_base = bundle.manifest.flops_per_window.get("base").and_then(|v| v.as_f64());
    let flops_adapter = bundle.manifest.flops_per_window.get("adapter").and_then(|v| v.as_f64());
    let flops_adapted = flops_base.zip(flops_adapter).map(|(a, b)| a + b);
    let peak_for = |threads: usize| {
        if threads <= 1 {
            peak1.gflops
        } else {
            peak_all.gflops * (threads.min(peak_all.threads) as f64 / peak_all.threads as f64)
        }
    };
    let window_row = |implementation: &str, variant: &str, threads: usize, p: Percentiles| {
        let fl = if variant == "adapted" { flops_adapted } else { flops_base };
        let gf = fl.map(|x| x / (p.p50_us * 1e3));
        let gf = gf.filter(|g| g.is_finite());
        WindowRow {
            implementation: implementation.into(),
            variant: variant.into(),
            threads,
            latency: p,
            gflops_p50: gf,
            fraction_of_peak: gf.map(|g| g / peak_for(threads)),
        }
    };
    let mut windows = vec![
        window_row("rust-ort", "base", 1, one.window_base),
        window_row("rust-ort", "adapted", 1, one.window_adapted),
        window_row("rust-ort", "base", 2, two.window_base),
        window_row("rust-ort", "adapted", 2, two.window_adapted),
    ];
    let mut pipeline_rows: Vec<PipelineRow> = one.pipeline.iter().cloned().collect();
    let rust_pipe = one.pipeline.clone().context("the 1-thread child ran no pipeline replay")?;
    let mut memory = vec![
        MemRow {
            process: "rust latency child, 1 ORT thread (models, pipeline, adaptation buffer)".into(),
            peak_rss_mib: mib(one.peak_rss_kib),
        },
        MemRow {
            process: "rust latency child, 2 ORT threads (window inference)".into(),
            peak_rss_mib: mib(two.peak_rss_kib),
        },
    ];
    let mut allocations = one.allocations.clone();
    allocations.extend(two.allocations.iter().cloned());

    let mut traj_diff = None;
    let mut counters_match = None;
    let mut py_cycle_p50 = f64::NAN;
    match &py {
        Some(Ok(r)) => {
            let split = split_samples(&r.sample_ns, &r.window_flags()).map_err(anyhow::Error::msg)?;
            py_cycle_p50 = split.cycle.p50_us;
            pipeline_rows.push(PipelineRow {
                implementation: "python-reference".into(),
                threads: r.threads,
                samples: r.sample_ns.len(),
                windows: r.counters.get("windows").and_then(|v| v.as_u64()).unwrap_or(0),
                duration_s: r.duration_s,
                wall_s: r.wall_s,
                realtime_factor: if r.wall_s > 0.0 { r.duration_s / r.wall_s } else { f64::NAN },
                per_sample: split,
                counters: r.counters.clone(),
            });
            windows.push(window_row(
                "python-ort",
                "base",
                r.threads,
                mosaic_benches::percentiles_of(&r.window_base_ns),
            ));
            windows.push(window_row(
                "python-ort",
                "adapted",
                r.threads,
                mosaic_benches::percentiles_of(&r.window_adapted_ns),
            ));
            ekf_rows.extend(r.ekf_rows());
            memory.push(MemRow {
                process: "python reference pipeline (numpy + onnxruntime)".into(),
                peak_rss_mib: mib(r.peak_rss_kib),
            });
            match (one.trajectory_csv.as_ref(), traj::read_csv(Path::new(&r.trajectory_csv))) {
                (Some(rust_csv), Ok(py_traj)) => {
                    let rust_traj = traj::read_csv(Path::new(rust_csv)).map_err(anyhow::Error::msg)?;
                    traj_diff = Some(traj::compare(&rust_traj, &py_traj));
                }
                (_, Err(e)) => notes.push(format!("python trajectory unreadable: {e}")),
                (None, _) => notes.push("the Rust child wrote no trajectory".into()),
            }
            counters_match = Some(peers::counters_agree(&rust_pipe.counters, &r.counters));
            peer_infos.push(PeerInfo {
                name: "python reference pipeline".into(),
                available: true,
                reason: None,
                command: r.command.clone(),
                versions: r.versions.clone(),
                details: serde_json::json!({ "pinned_cpu": r.pinned_cpu, "threads": r.threads, "ekf": "numpy, dense covariance, same equations as runtime/src/ekf" }),
            });
        }
        Some(Err(e)) => {
            notes.push(format!("python reference pipeline failed: {e}"));
            peer_infos.push(PeerInfo::unavailable(
                "python reference pipeline",
                e.clone(),
                String::new(),
                serde_json::Value::Null,
            ));
        }
        None => {}
    }
    let mut torch_1t_p50 = f64::NAN;
    let mut torch_best_p50 = f64::NAN;
    match &torch {
        Some(Ok(t)) if t.available => {
            for run in &t.runs {
                let p = mosaic_benches::percentiles_of(&run.ns);
                if run.variant == "base" {
                    if run.threads == 1 {
                        torch_1t_p50 = p.p50_us;
                    }
                    torch_best_p50 = if torch_best_p50.is_nan() { p.p50_us } else { torch_best_p50.min(p.p50_us) };
                }
                windows.push(window_row("torch-eager", &run.variant, run.threads, p));
            }
            memory.push(MemRow { process: "pytorch eager peer".into(), peak_rss_mib: mib(t.peak_rss_kib) });
            peer_infos.push(PeerInfo {
                name: "pytorch eager".into(),
                available: true,
                reason: None,
                command: t.command.clone(),
                versions: t.versions.clone(),
                details: serde_json::json!({ "parity_vs_onnxruntime": t.parity, "weights": t.weights }),
            });
        }
        Some(Ok(t)) => {
            let why = t.reason.clone().unwrap_or_else(|| "unavailable".into());
            notes.push(format!("pytorch eager peer unavailable: {why}"));
            peer_infos.push(PeerInfo::unavailable("pytorch eager", why, t.command.clone(), t.versions.clone()));
        }
        Some(Err(e)) => {
            notes.push(format!("pytorch eager peer failed: {e}"));
            peer_infos.push(PeerInfo::unavailable("pytorch eager", e.clone(), String::new(), serde_json::Value::Null));
        }
        None => {}
    }
    memory.push(MemRow {
        process: "rust orchestrator (FMA, decoders, EKF)".into(),
        peak_rss_mib: mib(sysinfo::peak_rss_kib()),
    });

    // Headline.
    let rust_cycle_p50 = rust_pipe.per_sample.cycle.p50_us;
    let py_ratio = opt(speed_ratio(py_cycle_p50, rust_cycle_p50));
    let torch_ratio = opt(speed_ratio(torch_1t_p50, rust_cycle_p50));
    let torch_best_ratio = opt(speed_ratio(torch_best_p50, rust_cycle_p50));
    let rtf = opt(rust_pipe.realtime_factor);
    let w1 = one.window_base;
    let win_p50 = opt(w1.p50_ms());
    let win_p999 = opt(w1.p999_ms());
    // Headline: the rows under SCHED_FIFO (how the estimator thread is deployed) when they ran,
    // else the time-sharing rows; both are in the table.
    // The inline-inference rows are a comparison, not the deployed configuration.
    let deployed: Vec<_> = one.deadline.iter().filter(|d| !d.is_inline()).collect();
    let fifo_rows: Vec<_> = deployed.iter().copied().filter(|d| d.policy == "SCHED_FIFO").collect();
    let other_rows: Vec<_> = deployed.iter().copied().filter(|d| d.policy != "SCHED_FIFO").collect();
    let headline_rows = if fifo_rows.is_empty() { &other_rows } else { &fifo_rows };
    let deadline_policy = headline_rows.first().map_or("none".to_string(), |d| d.policy.clone());
    let misses: u64 = headline_rows.iter().map(|d| d.misses_response).sum();
    let misses_timesharing: Option<u64> =
        (!other_rows.is_empty()).then(|| other_rows.iter().map(|d| d.misses_response).sum());
    let misses_processing: u64 = deployed.iter().map(|d| d.misses_processing).sum();
    let frac = windows.first().and_then(|w| w.fraction_of_peak);
    let ort_py_window =
        windows.iter().find(|w| w.implementation == "python-ort" && w.variant == "base").map(|w| w.latency.p50_us);
    let ratios = vec![
        RatioRow {
            name: "pipeline_vs_python_ratio".into(),
            value: py_ratio,
            definition: "Python reference (onnxruntime + NumPy EKF) / Rust pipeline: median time of one window cycle (250 samples ending with a window: EKF per sample, ring, window assembly, encoder + head, segment updates), both 1 thread on CPU 0".into(),
        },
        RatioRow {
            name: "pipeline_vs_torch_ratio".into(),
            value: torch_ratio,
            definition: "PyTorch eager inference of one window alone (encoder + head, 1 thread, median) / Rust full pipeline for one window cycle (1 thread, median)".into(),
        },
        RatioRow {
            name: "pipeline_vs_torch_best_ratio".into(),
            value: torch_best_ratio,
            definition: "as above, against PyTorch's faster thread count (1 or 2 threads)".into(),
        },
        RatioRow {
            name: "rust_ort_vs_python_ort_window".into(),
            value: ort_py_window.and_then(|p| opt(speed_ratio(p, w1.p50_us))),
            definition: "window inference (encoder + head, 1 thread) through onnxruntime's Python API / through the Rust runtime: the binding overhead alone".into(),
        },
        RatioRow {
            name: "paced_window_vs_back_to_back".into(),
            value: one
                .deadline
                .iter()
                .find(|d| d.is_inline() && d.policy == deadline_policy)
                .and_then(|d| opt(speed_ratio(d.window_processing.p50_us, one.window_adapted.p50_us))),
            definition: "window-boundary sample of the paced 200 Hz comparison run with the network inline (adapted model, median, headline policy) / the same graphs back to back in the window benchmark: the cost of cold caches and of other work between windows".into(),
        },
        RatioRow {
            name: "rust_ort_vs_torch_window".into(),
            value: opt(speed_ratio(torch_1t_p50, w1.p50_us)),
            definition: "window inference (encoder + head, 1 thread): PyTorch eager / Rust ONNX Runtime".into(),
        },
    ];
    let target = |name: &str, value: Option<f64>, threshold: &str, ok: &dyn Fn(f64) -> bool| TargetRow {
        target: name.into(),
        value,
        threshold: threshold.into(),
        pass: value.map(ok),
    };
    let targets = vec![
        target("full pipeline vs Python reference", py_ratio, ">= 5x", &|v| v >= 5.0),
        target("full pipeline vs PyTorch eager inference alone", torch_ratio, "> 1x", &|v| v > 1.0),
        target("real-time factor, 1 thread", rtf, ">= 200x", &|v| v >= 200.0),
        target(
            &format!("deadline misses at 200 Hz, window and adaptation scenarios ({deadline_policy})"),
            Some(misses as f64),
            "0",
            &|v| v == 0.0,
        ),
    ];
    for t in &targets {
        if t.pass == Some(false) {
            notes.push(format!(
                "target not met on this run: {} = {} (want {})",
                t.target,
                t.value.map_or("n/a".into(), |v| format!("{v:.3}")),
                t.threshold
            ));
        }
    }
    machine.load_avg_end = sysinfo::load_avg().unwrap_or([f64::NAN; 3]);
    let reproduce = format!(
        "cargo run --release -p mosaic-benches --bin latency -- {}--out benches",
        if opts.quick { "--quick " } else { "" }
    );
    let report = Report {
        pipeline_vs_python_ratio: py_ratio,
        pipeline_vs_torch_ratio: torch_ratio,
        realtime_factor_1thread: rtf,
        window_latency_ms_p50: win_p50,
        window_latency_ms_p999: win_p999,
        deadline_misses: misses,
        deadline_policy,
        deadline_misses_timesharing: misses_timesharing,
        deadline_misses_processing: misses_processing,
        fraction_of_peak_flops: frac,
        settings: Settings {
            mode: if opts.quick { "quick" } else { "full" }.into(),
            command,
            reproduce,
            generated_unix_s: std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs()),
            bundle: rel(&opts.repo, &opts.bundle),
            bundle_weights: bundle.manifest.provenance.get("training_data").and_then(|v| v.as_str()).unwrap_or("unknown").to_string(),
            sequence: format!("{} ({})", seq.name, rel(&opts.repo, &opts.sequence)),
            sequence_samples: seq.imu.len(),
            sequence_duration_s: seq.duration_s(),
            ort_library: one.library.clone(),
            pinned: opts.pin,
            sched: opts.sched.clone(),
            window_iters: opts.window_iters,
            deadline_seconds_per_scenario: opts.deadline_s,
            python: py.as_ref().and_then(|r| r.as_ref().ok()).map_or_else(|| opts.python.display().to_string(), |r| r.versions.to_string()),
            caveat: "Numbers from a 2-core virtual machine that may share its cores with other jobs (see the load averages and steal time); tails and deadline misses include that interference.".into(),
        },
        machine,
        targets,
        ratios,
        window_inference: windows,
        pipeline: pipeline_rows,
        reference_trajectory_diff: traj_diff,
        reference_counters_match: counters_match,
        ekf: ekf_rows,
        decoders,
        adaptation: one.adaptation.clone(),
        deadline: one.deadline.clone(),
        ceiling: CeilingSection {
            flops_per_window_base: flops_base,
            flops_per_window_adapted: flops_adapted,
            flops_source: "bundle manifest flops_per_window (torch FlopCounterMode at export: 2 x multiply-accumulates of conv, linear and matmul)".into(),
            peak_1thread: peak1,
            peak_all_threads: peak_all,
        },
        memory,
        allocations,
        peers: peer_infos,
        notes,
    };
    let json = serde_json::to_string_pretty(&report)?;
    let value: serde_json::Value = serde_json::from_str(&json)?;
    for k in HEADLINE_KEYS {
        if value.get(k).is_none() {
            bail!("internal: report lacks `{k}`");
        }
    }
    let jpath = opts.out.join("report.json");
    let mpath = opts.out.join("REPORT.md");
    std::fs::write(&jpath, json + "\n").with_context(|| format!("writing {}", jpath.display()))?;
    std::fs::write(&mpath, render_markdown(&report)).with_context(|| format!("writing {}", mpath.display()))?;
    let _ = std::fs::remove_dir_all(&opts.work);
    say(&format!(
        "wrote {} and {}: pipeline vs python {}x, vs torch {}x, RTF {}x, window p50 {} ms p99.9 {} ms, misses {}, peak fraction {}",
        jpath.display(),
        mpath.display(),
        fmt(py_ratio),
        fmt(torch_ratio),
        fmt(rtf),
        fmt(win_p50),
        fmt(win_p999),
        misses,
        fmt(frac)
    ));
    Ok(())
}

fn fmt(v: Option<f64>) -> String {
    v.map_or("n/a".into(), |x| format!("{x:.3}"))
}

fn rel(repo: &Path, p: &Path) -> String {
    let canon = p.canonicalize().unwrap_or_else(|_| p.to_path_buf());
    canon.strip_prefix(repo).map(|r| r.display().to_string()).unwrap_or_else(|_| p.display().to_string())
}

/// Pins the calling thread to the `k`-th allowed CPU; false (and a note) when that fails.
pub fn pin_to(allowed: &[usize], k: usize, notes: &mut Vec<String>) -> bool {
    let Some(&cpu) = allowed.get(k) else {
        notes.push(format!("no CPU #{k} to pin to (allowed: {allowed:?})"));
        return false;
    };
    match sysinfo::pin_current_thread(&[cpu]) {
        Ok(()) => true,
        Err(e) => {
            notes.push(e);
            false
        }
    }
}
