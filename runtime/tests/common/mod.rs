//! Shared helpers of the runtime's integration tests.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

pub mod odometry_steps;
pub mod oracle;

use mosaic_runtime::onnx::{OrtConfig, OrtRuntime};

/// Repository root.
pub fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The default bundle.
pub fn bundle_dir() -> PathBuf {
    repo().join("models/mosaic-v1")
}

/// An ONNX Runtime with `threads` intra-op threads: the library `MOSAIC_ORT_LIB` names, as the
/// runtime takes it first (another build, or the aarch64 one of `scripts/check_aarch64.sh`), else
/// the provisioned one.
pub fn runtime(threads: usize) -> OrtRuntime {
    let lib = std::env::var_os(mosaic_runtime::onnx::ORT_LIB_ENV)
        .map_or_else(|| repo().join(".ort").join(mosaic_runtime::onnx::ORT_LIB_FILE), PathBuf::from);
    match OrtRuntime::new(OrtConfig { library_path: Some(lib), intra_threads: threads, ..OrtConfig::default() }) {
        Ok(rt) => rt,
        Err(e) => panic!("ONNX Runtime unavailable (run scripts/setup.sh): {e}"),
    }
}

/// Runs `tests/python/<script>` with the project's `.venv` on the default bundle, writing into
/// `out`, with `extra` arguments after those two; panics unless it succeeds.
pub fn run_python_reference(script: &str, out: &Path, extra: &[&str]) {
    let py = repo().join(".venv/bin/python");
    let status = std::process::Command::new(&py)
        .arg(repo().join("tests/python").join(script))
        .arg(bundle_dir())
        .arg(out)
        .args(extra)
        .status()
        .unwrap_or_else(|e| panic!("running {} (run scripts/setup.sh): {e}", py.display()));
    assert!(status.success(), "tests/python/{script} failed");
}

/// A fixture array: (shape, values).
pub struct Array {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

impl Array {
    /// Row `i` along the first axis.
    pub fn row(&self, i: usize) -> &[f32] {
        let n: usize = self.shape[1..].iter().product();
        &self.data[i * n..(i + 1) * n]
    }
}

/// Reads array `name` of the bundle's fixture.
pub fn fixture(name: &str) -> Array {
    let dir = bundle_dir().join("fixture");
    let index: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("index.json")).expect("fixture index"))
            .expect("index json");
    let arrays = index["arrays"].as_array().expect("arrays");
    let a = arrays.iter().find(|a| a["name"] == name).unwrap_or_else(|| panic!("fixture has no array {name}"));
    let shape: Vec<usize> =
        a["shape"].as_array().expect("shape").iter().map(|v| v.as_u64().expect("dim") as usize).collect();
    let file = dir.join(a["file"].as_str().expect("file"));
    let data = mosaic_runtime::bundle::read_f32_file(&file, Some(shape.iter().product())).expect("fixture data");
    Array { shape, data }
}

/// Largest absolute difference.
pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "length");
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

/// Largest absolute difference relative to the reference's scale, max(1, max |b|). Float32
/// graphs run by two engines (PyTorch for the fixture, ONNX Runtime here) differ by ~1e-6 of the
/// output scale (operation order); untrained weights give outputs of ~10 m/s.
pub fn max_scaled_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "length");
    let scale = b.iter().fold(1f32, |m, v| m.max(v.abs()));
    max_abs_diff(a, b) / scale
}
