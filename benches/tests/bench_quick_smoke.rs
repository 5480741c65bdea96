//! CI smoke test of the benchmark harness: `latency --quick` into a temporary folder must write
//! `report.json` with every headline key present and finite, the fairness checks of the Python
//! reference (same counters, trajectory within 1 mm of the Rust one), and `REPORT.md` with the
//! command that regenerates it. No timing is asserted: the numbers belong to the machine; the
//! test only proves the harness and its peers run end to end and produce a coherent report.
//!
//! Needs what the harness needs: `scripts/setup.sh` (ONNX Runtime library, `.venv` with numpy,
//! onnxruntime, torch) and the `mosaic_export` package under `export/` (or `MOSAIC_EXPORT_DIR`).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::process::Command;

use mosaic_benches::report::HEADLINE_KEYS;

#[test]
fn bench_quick_smoke() {
    let out = std::env::temp_dir().join(format!("mosaic-bench-smoke-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let status = Command::new(env!("CARGO_BIN_EXE_latency"))
        .arg("--quick")
        .arg("--out")
        .arg(&out)
        .status()
        .expect("start latency");
    assert!(status.success(), "latency --quick failed: {status}");

    let text = std::fs::read_to_string(out.join("report.json")).expect("report.json written");
    let v: serde_json::Value = serde_json::from_str(&text).expect("report.json is JSON");
    for k in HEADLINE_KEYS {
        let x = v.get(k).unwrap_or_else(|| panic!("report.json lacks `{k}`"));
        let f = x.as_f64().unwrap_or_else(|| panic!("`{k}` is not a number: {x} (notes: {})", v["notes"]));
        assert!(f.is_finite() && f >= 0.0, "`{k}` = {f}");
    }
    let num = |k: &str| v[k].as_f64().unwrap();
    assert!(v["deadline_misses"].is_u64(), "deadline_misses is a count");
    assert!(num("window_latency_ms_p50") > 0.0 && num("window_latency_ms_p999") >= num("window_latency_ms_p50"));
    for k in
        ["pipeline_vs_python_ratio", "pipeline_vs_torch_ratio", "realtime_factor_1thread", "fraction_of_peak_flops"]
    {
        assert!(num(k) > 0.0, "`{k}` must be positive");
    }
    assert_eq!(v["settings"]["mode"], "quick");

    // Every measured section is there, with every iteration counted.
    let windows = v["window_inference"].as_array().expect("window rows");
    for imp in ["rust-ort", "python-ort", "torch-eager"] {
        for variant in ["base", "adapted"] {
            assert!(
                windows.iter().any(|w| w["implementation"] == imp
                    && w["variant"] == variant
                    && w["latency"]["n"].as_u64().unwrap_or(0) > 0),
                "no {imp} {variant} window row"
            );
        }
    }
    let threads: Vec<u64> =
        windows.iter().filter(|w| w["implementation"] == "rust-ort").filter_map(|w| w["threads"].as_u64()).collect();
    assert!(threads.contains(&1) && threads.contains(&2), "rust window rows for 1 and 2 threads: {threads:?}");
    let ekf_n: Vec<u64> = v["ekf"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|e| e["implementation"] == "rust")
        .filter_map(|e| e["n_clones"].as_u64())
        .collect();
    assert_eq!(ekf_n, vec![4, 8, 16]);
    let deadline = v["deadline"].as_array().unwrap();
    assert!(deadline.len() == 3 || deadline.len() == 6, "one or two policies x two scenarios + inline comparison");
    assert_eq!(deadline.iter().filter(|d| d["inference"] == "inline").count() * 3, deadline.len());
    for d in deadline {
        assert!(d["samples"].as_u64().unwrap() >= 200 && d["windows"].as_u64().unwrap() >= 1, "{d}");
        if d["scenario"].as_str().unwrap().contains("adaptation") {
            assert!(d["background_rounds"].as_u64().unwrap() >= 1, "an update round ran in the background: {d}");
        }
    }
    assert!(deadline.iter().any(|d| d["policy"] == v["deadline_policy"]));
    assert_eq!(v["decoders"].as_array().unwrap().len(), 2);
    assert!(v["adaptation"]["train_step"]["n"].as_u64().unwrap() >= 1);

    // Fairness of the Python comparison: same filter, same decisions, same trajectory.
    assert_eq!(v["reference_counters_match"], true, "python reference counters differ: {}", v["pipeline"]);
    let d = &v["reference_trajectory_diff"];
    assert!(d["matched"].as_u64().unwrap() > 1000, "{d}");
    assert!(d["max_m"].as_f64().unwrap() < 1e-3, "python reference trajectory differs: {d}");

    let md = std::fs::read_to_string(out.join("REPORT.md")).expect("REPORT.md written");
    assert!(md.contains("cargo run --release -p mosaic-benches --bin latency"), "REPORT.md shows the command");
    assert!(md.contains("## Deadlines at 200 Hz"));
    let _ = std::fs::remove_dir_all(&out);
}

/// `capi_bench --runs 1` runs the replay through both paths (it fails if their pose counts
/// differ) and prints a positive, finite ratio. No timing is asserted.
#[test]
fn capi_bench_smoke() {
    let out = Command::new(env!("CARGO_BIN_EXE_capi_bench")).args(["--runs", "1"]).output().expect("start capi_bench");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "capi_bench failed:\n{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    let ratio: f64 = stdout
        .lines()
        .find_map(|l| l.strip_prefix("ratio C interface / Rust: "))
        .unwrap_or_else(|| panic!("no ratio in:\n{stdout}"))
        .parse()
        .unwrap();
    assert!(ratio.is_finite() && ratio > 0.0, "ratio {ratio}");
}
