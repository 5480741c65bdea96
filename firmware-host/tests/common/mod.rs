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

/// The rows `rows` of comma2k19 as a drive recorded by `serve --record` with online adaptation:
/// `imu.csv`, `meta.json` started from the ground truth's state 1 ns before the first sample (as
/// `serve --init-state first`), and the ground truth's velocity and yaw at 20 Hz as its
/// `reference.csv`; the ground truth itself as well with `keep_gt`.
pub fn drive_recording(seq: &Path, rows: std::ops::Range<usize>, keep_gt: bool) {
    let src = repo().join("data/eval/comma2k19_example1");
    std::fs::create_dir_all(seq).unwrap();
    let (imu, gt) =
        (std::fs::read_to_string(src.join("imu.csv")).unwrap(), std::fs::read_to_string(src.join("gt.csv")).unwrap());
    let slice = |text: &str| -> Vec<String> {
        let lines: Vec<&str> = text.lines().collect();
        std::iter::once(lines[0]).chain(lines[1 + rows.start..1 + rows.end].iter().copied()).map(String::from).collect()
    };
    std::fs::write(seq.join("imu.csv"), slice(&imu).join("\n") + "\n").unwrap();
    let gt_rows = slice(&gt);
    let parse = |l: &str| -> (i64, Vec<f64>) {
        let (t, rest) = l.split_once(',').unwrap();
        (t.parse().unwrap(), rest.split(',').map(|v| v.parse().unwrap()).collect())
    };
    let (t0, g) = parse(&gt_rows[1]);
    let meta = format!(
        r#"{{"name":"drive","carrier":"vehicle","init":"given","has_ground_truth":{keep_gt},"initial_state":{{"t_ns":{},"q_wb_wxyz":[{},{},{},{}],"v_w_mps":[{},{},{}],"p_w_m":[{},{},{}]}}}}"#,
        t0 - 1,
        g[3],
        g[4],
        g[5],
        g[6],
        g[7],
        g[8],
        g[9],
        g[0],
        g[1],
        g[2]
    );
    std::fs::write(seq.join("meta.json"), meta).unwrap();
    let mut reference = String::from("t_ns,v_x_mps,v_y_mps,v_z_mps,yaw_rad\n");
    for l in gt_rows.iter().skip(1).step_by(10) {
        let (t, r) = parse(l);
        let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(r[3], r[4], r[5], r[6]));
        reference += &format!("{t},{},{},{},{}\n", r[7], r[8], r[9], q.euler_angles().2);
    }
    std::fs::write(seq.join("reference.csv"), reference).unwrap();
    if keep_gt {
        std::fs::write(seq.join("gt.csv"), gt_rows.join("\n") + "\n").unwrap();
    } else {
        let _ = std::fs::remove_file(seq.join("gt.csv"));
    }
}
