//! The C interface end to end: `tests/c/replay_csv.c` is compiled against `include/mosaic.h` and
//! linked with `libmosaic_edge.so` (built by cargo for the test's profile), streams EuRoC V1_01's first 20 s
//! through it and writes TUM lines; they must equal, character for character, those of the same
//! pipeline driven from Rust and those of `mosaic replay`, and its status must count every sample. The C program also checks
//! the error paths (a null argument, a missing bundle, an unknown carrier, a short status buffer).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::path::{Path, PathBuf};
use std::process::Command;

const SAMPLES: usize = 4000;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The file cargo builds for `target` (`--lib` or `--bin NAME`) of `package` in this test's
/// profile whose name ends with `suffix`. A test build makes the crate's rlib only, so the shared
/// library is asked for as a C project's build would; the `mosaic` binary is the replay to match.
fn built(package: &str, target: &[&str], name: &str, suffix: &str) -> PathBuf {
    let mut cargo = Command::new(env!("CARGO"));
    cargo.args(["build", "--offline", "--locked", "-p", package, "--message-format=json"]).args(target);
    if !cfg!(debug_assertions) {
        cargo.arg("--release");
    }
    let out = cargo.current_dir(repo()).output().unwrap();
    assert!(out.status.success(), "cargo build -p {package}:\n{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|m| m["reason"] == "compiler-artifact" && m["target"]["name"] == name)
        .flat_map(|m| m["filenames"].as_array().cloned().unwrap_or_default())
        .filter_map(|f| f.as_str().map(PathBuf::from))
        .find(|f| f.to_string_lossy().ends_with(suffix))
        .unwrap_or_else(|| panic!("cargo named no {name} file ending in {suffix}"))
}

/// The first `n` rows of EuRoC V1_01's canonical imu.csv, into `dir`.
fn euroc_head(dir: &Path, n: usize) -> PathBuf {
    let text = std::fs::read_to_string(repo().join("data/eval/euroc_V1_01_easy/imu.csv")).unwrap();
    let head: Vec<&str> = text.lines().take(n + 1).collect();
    let path = dir.join("imu.csv");
    std::fs::write(&path, head.join("\n") + "\n").unwrap();
    path
}

/// TUM lines of the pipeline driven from Rust, in `mosaic replay`'s format.
fn rust_tum(csv: &Path) -> Vec<String> {
    let bundle = repo().join("models/mosaic-v1");
    let mut p = mosaic_edge::open(bundle.to_str().unwrap(), "drone", None).expect("pipeline");
    let mut lines = Vec::new();
    for row in std::fs::read_to_string(csv).unwrap().lines().skip(1) {
        let v: Vec<f64> = row.split(',').skip(1).map(|c| c.parse().unwrap()).collect();
        let t_ns: i64 = row.split(',').next().unwrap().parse().unwrap();
        let mut pose = mosaic_edge::MosaicPose::default();
        // SAFETY: a pipeline from `open`, three doubles each, one pose.
        let r =
            unsafe { mosaic_edge::mosaic_pipeline_push(&mut p, t_ns, v[0..3].as_ptr(), v[3..6].as_ptr(), &mut pose) };
        assert_ne!(r, mosaic_edge::MOSAIC_ERROR);
        if r == mosaic_edge::MOSAIC_POSE {
            let (p, q) = (pose.p_w_m, pose.q_wb_wxyz);
            lines.push(format!(
                "{:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9}",
                pose.t_ns as f64 * 1e-9,
                p[0],
                p[1],
                p[2],
                q[1],
                q[2],
                q[3],
                q[0]
            ));
        }
    }
    lines
}

#[test]
fn c_program_streams_through_the_header_and_gets_the_rust_pipelines_poses() {
    let dir = std::env::temp_dir().join(format!("mosaic-capi-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let lib_dir = built("mosaic-capi", &["--lib"], "mosaic_edge", ".so").parent().unwrap().to_path_buf();
    let exe = dir.join("replay_csv");
    let cc = Command::new("cc")
        .args(["-std=c11", "-Wall", "-Wextra", "-Werror", "-pedantic"])
        .arg("-I")
        .arg(repo().join("capi/include"))
        .arg(repo().join("capi/tests/c/replay_csv.c"))
        .arg(format!("-L{}", lib_dir.display()))
        .arg("-lmosaic_edge")
        .arg(format!("-Wl,-rpath,{}", lib_dir.display()))
        .arg("-o")
        .arg(&exe)
        .output()
        .expect("cc (the C compiler Rust links with)");
    assert!(cc.status.success(), "cc failed:\n{}", String::from_utf8_lossy(&cc.stderr));
    // The header is C++ as well (its extern "C" block).
    let cxx = Command::new("c++")
        .args(["-std=c++17", "-fsyntax-only", "-Wall", "-Wextra", "-Werror", "-pedantic", "-x", "c++"])
        .arg(repo().join("capi/include/mosaic.h"))
        .output()
        .expect("c++");
    assert!(cxx.status.success(), "c++ failed on mosaic.h:\n{}", String::from_utf8_lossy(&cxx.stderr));
    let csv = euroc_head(&dir, SAMPLES);
    let tum = dir.join("c.tum");
    let run = Command::new(&exe)
        .current_dir(repo())
        .arg(repo().join("models/mosaic-v1"))
        .arg("drone")
        .arg(&csv)
        .arg(&tum)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "the C program failed ({}):\n{stderr}", run.status);
    let status: serde_json::Value = serde_json::from_str(String::from_utf8_lossy(&run.stdout).trim()).unwrap();
    assert_eq!(status["phase"], "running", "{status}");
    assert_eq!(status["counters"]["samples_in"], SAMPLES as u64, "{status}");
    assert!(status["counters"]["windows"].as_u64().unwrap() >= 10, "{status}");
    assert!(status["counters"]["updates_accepted"].as_u64().unwrap() >= 20, "{status}");
    assert!(status["init_problem"].is_null() && status["gyro_units_suspect"].is_null(), "{status}");
    let from_c: Vec<String> = std::fs::read_to_string(&tum).unwrap().lines().map(str::to_string).collect();
    let from_rust = rust_tum(&csv);
    assert!(from_c.len() > SAMPLES * 3 / 4, "{} poses", from_c.len());
    assert_eq!(from_c.len(), from_rust.len(), "pose count");
    for (i, (c, r)) in from_c.iter().zip(&from_rust).enumerate() {
        assert_eq!(c, r, "pose {i}");
    }
    assert!(stderr.contains(&format!("{SAMPLES} samples, {} poses", from_c.len())), "{stderr}");
    // And they are `mosaic replay`'s trajectory of the same samples, byte for byte: the C
    // interface runs the replay's pipeline (and so `serve --inline`'s).
    let mosaic = built("mosaic-firmware-host", &["--bin", "mosaic"], "mosaic", "/mosaic");
    std::fs::write(dir.join("meta.json"), r#"{"name":"c_abi","carrier":"drone","init":"static"}"#).unwrap();
    let replay = Command::new(mosaic)
        .current_dir(repo())
        .args(["replay", "--seq"])
        .arg(&dir)
        .arg("--out")
        .arg(dir.join("replay"))
        .output()
        .unwrap();
    assert!(replay.status.success(), "replay: {}", String::from_utf8_lossy(&replay.stderr));
    let replayed = std::fs::read_to_string(dir.join("replay/trajectory.tum")).unwrap();
    let replayed: Vec<&str> = replayed.lines().filter(|l| !l.starts_with('#')).collect();
    assert_eq!(replayed, from_c, "the C interface's poses against mosaic replay's");
    let _ = std::fs::remove_dir_all(&dir);
}
