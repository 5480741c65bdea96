//! The peers, run as Python child processes on the same bundle, sequence and fixture windows:
//! `benches/python/reference_pipeline.py` (onnxruntime's Python API + a NumPy port of the EKF)
//! and `benches/python/torch_eager.py` (PyTorch eager inference of the same model). Each writes
//! a JSON file with every iteration's duration; the percentiles are computed here, with the same
//! code as the Rust numbers.

use std::path::Path;
use std::process::Command;

use mosaic_benches::percentiles_of;
use mosaic_benches::report::EkfRow;
use mosaic_benches::sysinfo;
use serde::Deserialize;

use crate::{say, Opts, Sizes};

/// Output of `reference_pipeline.py`.
#[derive(Debug, Clone, Deserialize)]
pub struct PyRefResult {
    #[serde(default)]
    pub command: String,
    pub versions: serde_json::Value,
    pub threads: usize,
    pub pinned_cpu: Option<usize>,
    pub duration_s: f64,
    pub wall_s: f64,
    /// Every `push`, ns.
    pub sample_ns: Vec<u64>,
    /// Indices of the samples at which a window ran.
    pub window_at: Vec<usize>,
    pub window_base_ns: Vec<u64>,
    pub window_adapted_ns: Vec<u64>,
    pub ekf: Vec<PyEkf>,
    pub counters: serde_json::Value,
    pub peak_rss_kib: Option<u64>,
    pub trajectory_csv: String,
}

/// The NumPy filter on the EKF benchmark workload.
#[derive(Debug, Clone, Deserialize)]
pub struct PyEkf {
    pub n_clones: usize,
    pub propagate_ns: Vec<u64>,
    pub clone_ns: Vec<u64>,
    pub update_ns: Vec<u64>,
    pub accepted: u64,
    pub rejected: u64,
}

impl PyRefResult {
    /// Per-sample window flags from `window_at`.
    pub fn window_flags(&self) -> Vec<bool> {
        let mut f = vec![false; self.sample_ns.len()];
        for &i in &self.window_at {
            if let Some(x) = f.get_mut(i) {
                *x = true;
            }
        }
        f
    }

    /// EKF rows of the NumPy filter.
    pub fn ekf_rows(&self) -> Vec<EkfRow> {
        self.ekf
            .iter()
            .map(|e| EkfRow {
                implementation: "python-numpy".into(),
                n_clones: e.n_clones,
                propagate: percentiles_of(&e.propagate_ns),
                clone: Some(percentiles_of(&e.clone_ns)),
                update_window: percentiles_of(&e.update_ns),
                updates_accepted: e.accepted,
                updates_rejected: e.rejected,
            })
            .collect()
    }
}

/// Output of `torch_eager.py`.
#[derive(Debug, Clone, Deserialize)]
pub struct TorchResult {
    #[serde(default)]
    pub command: String,
    pub available: bool,
    #[serde(default)]
    pub reason: Option<String>,
    #[serde(default)]
    pub versions: serde_json::Value,
    #[serde(default)]
    pub parity: serde_json::Value,
    #[serde(default)]
    pub weights: serde_json::Value,
    #[serde(default)]
    pub runs: Vec<TorchRun>,
    #[serde(default)]
    pub peak_rss_kib: Option<u64>,
}

/// One timed configuration of the PyTorch peer.
#[derive(Debug, Clone, Deserialize)]
pub struct TorchRun {
    pub threads: usize,
    pub variant: String,
    pub ns: Vec<u64>,
}

fn run_python(opts: &Opts, script: &str, args: &[String], out: &Path) -> Result<String, String> {
    let py = &opts.python;
    if !py.exists() {
        return Err(format!("{} not found (run scripts/setup.sh, or pass --python)", py.display()));
    }
    let path = opts.repo.join("benches/python").join(script);
    let mut cmd = Command::new(py);
    cmd.arg(&path).args(args).current_dir(&opts.repo);
    let shown =
        format!("{} {} {}", py.display(), path.strip_prefix(&opts.repo).unwrap_or(&path).display(), args.join(" "));
    say(&format!("peer: {shown}"));
    let status = cmd.status().map_err(|e| format!("starting {}: {e}", py.display()))?;
    if !status.success() {
        return Err(format!("`{shown}` failed ({status}); see its output above"));
    }
    std::fs::read_to_string(out).map_err(|e| format!("{}: {e}", out.display())).map(|_| shown)
}

fn cpu_arg(opts: &Opts) -> Vec<String> {
    match (opts.pin, sysinfo::allowed_cpus().first()) {
        (true, Some(c)) => vec!["--pin-cpu".into(), c.to_string()],
        _ => Vec::new(),
    }
}

/// Runs the Python reference pipeline.
pub fn run_reference(opts: &Opts, sizes: &Sizes) -> Result<PyRefResult, String> {
    let out = opts.work.join("py_ref.json");
    let traj = opts.work.join("py_traj.csv");
    let mut args = vec![
        "--bundle".into(),
        opts.bundle.display().to_string(),
        "--sequence".into(),
        opts.sequence.display().to_string(),
        "--threads".into(),
        "1".into(),
        "--window-iters".into(),
        sizes.py_window_iters.to_string(),
        "--ekf-passes".into(),
        "1".into(),
        "--out-json".into(),
        out.display().to_string(),
        "--traj-out".into(),
        traj.display().to_string(),
    ];
    if let Some(n) = opts.max_samples {
        args.push("--max-samples".into());
        args.push(n.to_string());
    }
    args.extend(cpu_arg(opts));
    let shown = run_python(opts, "reference_pipeline.py", &args, &out)?;
    let text = std::fs::read_to_string(&out).map_err(|e| format!("{}: {e}", out.display()))?;
    let mut r: PyRefResult = serde_json::from_str(&text).map_err(|e| format!("{}: {e}", out.display()))?;
    r.command = shown;
    Ok(r)
}

/// Runs the PyTorch eager peer (1 and 2 threads).
pub fn run_torch(opts: &Opts, sizes: &Sizes) -> Result<TorchResult, String> {
    let out = opts.work.join("torch.json");
    let mut args = vec![
        "--bundle".into(),
        opts.bundle.display().to_string(),
        "--export-dir".into(),
        opts.export_dir.display().to_string(),
        "--iters".into(),
        sizes.torch_iters.to_string(),
        "--threads".into(),
        "1,2".into(),
        "--out-json".into(),
        out.display().to_string(),
    ];
    args.extend(cpu_arg(opts));
    let shown = run_python(opts, "torch_eager.py", &args, &out)?;
    let text = std::fs::read_to_string(&out).map_err(|e| format!("{}: {e}", out.display()))?;
    let mut r: TorchResult = serde_json::from_str(&text).map_err(|e| format!("{}: {e}", out.display()))?;
    r.command = shown;
    Ok(r)
}

/// Counters both pipelines must agree on for the comparison to be like for like.
pub const COMPARED_COUNTERS: [&str; 9] = [
    "samples_used",
    "windows",
    "updates_accepted",
    "updates_inflated",
    "updates_rejected_gate",
    "updates_rejected_invalid",
    "segments_missing_clone",
    "filter_faults",
    "rejection_resets",
];

/// True when every compared counter is present in both and equal.
pub fn counters_agree(rust: &serde_json::Value, py: &serde_json::Value) -> bool {
    COMPARED_COUNTERS.iter().all(|k| match (rust.get(k).and_then(|v| v.as_u64()), py.get(k).and_then(|v| v.as_u64())) {
        (Some(a), Some(b)) => a == b,
        _ => false,
    })
}

#[cfg(test)]
#[allow(clippy::expect_used, clippy::unwrap_used, clippy::panic)]
mod tests {
    use super::*;

    #[test]
    fn counters_compare_all_keys() {
        let a = serde_json::json!({"samples_used": 10, "windows": 2, "updates_accepted": 3, "updates_inflated": 1, "updates_rejected_gate": 1, "updates_rejected_invalid": 0, "segments_missing_clone": 0, "filter_faults": 0, "rejection_resets": 0, "gaps": 5});
        let mut b = a.clone();
        b["gaps"] = serde_json::json!(0);
        assert!(counters_agree(&a, &b));
        b["updates_accepted"] = serde_json::json!(4);
        assert!(!counters_agree(&a, &b));
        assert!(!counters_agree(&a, &serde_json::json!({})));
    }
}
