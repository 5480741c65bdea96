//! Helpers shared by the `mosaic` CLI tests: the repository root, the binary with the bundled
//! ONNX Runtime, and a replay that must succeed.
#![allow(dead_code, clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

/// The repository root (the workspace above `firmware-host/`).
pub fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The `mosaic` binary, run from the repository root with `.ort/`'s ONNX Runtime.
pub fn mosaic() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_mosaic"));
    c.current_dir(repo()).env("MOSAIC_ORT_LIB", repo().join(".ort/libonnxruntime.so.1.32.0"));
    c
}

/// `mosaic replay` of `seq` into `out` (trajectory.tum, metrics.json, ...) with `extra`
/// arguments; panics if it fails.
pub fn replay_with(seq: &Path, out: &Path, extra: &[&str]) {
    let st = mosaic()
        .args(["replay", "--seq"])
        .arg(seq)
        .arg("--out")
        .arg(out)
        .args(extra)
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success(), "replay {extra:?} of {} failed", seq.display());
}
