//! The 1-hour version of the soak run (the 24-hour run is `mosaic soak --hours 24`, its report in
//! `docs/soak/`): flat RSS, zero heap allocations after start-up, every injected fault counted,
//! no non-finite pose, no panic.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

/// Runs `mosaic soak --hours 1` with `extra` into `out` and returns its report.
fn soak(out: &std::path::Path, extra: &[&str]) -> serde_json::Value {
    let st = common::mosaic()
        .args(["soak", "--hours", "1", "--out"])
        .arg(out)
        .args(extra)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .status()
        .unwrap();
    assert!(st.success(), "soak {extra:?} exited with {st}");
    serde_json::from_str(&std::fs::read_to_string(out.join("soak_report.json")).unwrap()).unwrap()
}

#[test]
fn fault_soak_one_hour_flat_memory_no_allocations_faults_counted() {
    let out = std::env::temp_dir().join(format!("mosaic-soak-{}", std::process::id()));
    let r = soak(&out, &[]);
    assert_eq!(r["network"], "inline");
    assert_eq!(r["allocations_after_init"], 0, "{r}");
    assert_eq!(r["non_finite_poses"], 0);
    assert!(r["gyro_units_suspect"].is_null(), "{r}");
    assert!(
        r["rss_growth_kib_after_warmup"].as_i64().unwrap() < 1024,
        "RSS grew: {}",
        r["rss_growth_kib_after_warmup"]
    );
    // One fault every 5 simulated minutes, each of the ten kinds within the hour.
    assert_eq!(r["faults_injected"].as_u64(), Some(12), "{r}");
    let c = &r["counters"];
    let n = |k: &str| c[k].as_u64().unwrap_or_else(|| panic!("{k}: {c}"));
    assert!(n("dropped_non_finite") >= 1 && n("dropped_out_of_range") >= 1, "{c}");
    // The duplicate, the sample out of order, and the 19 samples before the restarted clock's
    // new time base.
    assert!(n("clock_jumps") >= 1 && n("dropped_time_not_advancing") >= 2 + 19, "{c}");
    assert!(n("dropped_stamped_ahead") >= 1, "{c}");
    assert!(n("gaps") >= 2 && n("dropped_after_gap") == n("gaps"), "{c}");
    assert!(n("saturated_samples") >= 20, "{c}");
    assert!(c["windows"].as_u64().unwrap() > 2500, "{c}");
    assert!(r["final_position_error_m"].as_f64().unwrap().is_finite());
    let _ = std::fs::remove_dir_all(&out);
}

/// The same hour with the network on the inference worker thread (`--worker`, the deployed
/// arrangement): each of the hour's windows crosses to the worker and back, none dropped or
/// stale, no allocation after start-up on either thread, and since each result is applied at its
/// due sample the filter makes exactly the inline run's decisions and ends at the same error.
#[test]
fn fault_soak_one_hour_on_the_inference_worker_makes_the_inline_decisions() {
    let dir = std::env::temp_dir().join(format!("mosaic-soak-worker-{}", std::process::id()));
    let inline = soak(&dir.join("inline"), &[]);
    let worker = soak(&dir.join("worker"), &["--worker"]);
    assert_eq!(worker["network"], "worker");
    assert_eq!(worker["allocations_after_init"], 0, "{worker}");
    assert_eq!(worker["non_finite_poses"], 0);
    let w = &worker["worker"];
    let windows = worker["counters"]["windows"].as_u64().unwrap();
    assert!(windows > 2500 && w["applied"].as_u64() == Some(windows), "{w}");
    for k in ["dropped_busy", "dropped_missed", "results_stale", "failed"] {
        assert_eq!(w[k], 0, "{k}: {w}");
    }
    assert_eq!(worker["counters"], inline["counters"], "the worker run's filter decisions differ");
    assert_eq!(worker["final_position_error_m"], inline["final_position_error_m"]);
    let _ = std::fs::remove_dir_all(&dir);
}

/// A run too short to have memory figures after its warm-up is refused, not reported.
#[test]
fn soak_refuses_a_run_too_short_for_its_warm_up() {
    let out = std::env::temp_dir().join(format!("mosaic-soak-short-{}", std::process::id()));
    for hours in ["0", "0.1", "NaN"] {
        let o = common::mosaic().args(["soak", "--hours", hours, "--out"]).arg(&out).output().unwrap();
        assert!(!o.status.success(), "soak --hours {hours} ran");
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert!(stderr.contains(&format!("--hours {hours}: at least 0.167")), "{stderr}");
        assert!(!out.join("soak_report.json").exists(), "a report for --hours {hours}");
    }
}

/// A soak stopped by SIGTERM after its warm-up reports the hours it ran, says that it was
/// stopped, and exits 0 (a 24-hour run interrupted late is not lost).
#[cfg(unix)]
#[test]
fn soak_stopped_by_a_signal_reports_the_hours_it_ran() {
    use std::io::Read;
    let out = std::env::temp_dir().join(format!("mosaic-soak-stopped-{}", std::process::id()));
    let mut soak = common::mosaic()
        .args(["soak", "--hours", "1", "--out"])
        .arg(&out)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // The progress line (`\r`-separated) reaches 10 simulated minutes, past the 5-minute warm-up.
    let mut stderr = soak.stderr.take().unwrap();
    let (mut seen, mut buf) = (String::new(), [0u8; 256]);
    while !seen.contains("[soak] 0.17 / 1.0 h") {
        let n = stderr.read(&mut buf).unwrap();
        assert!(n > 0, "soak ended before 10 simulated minutes: {seen}");
        seen.push_str(&String::from_utf8_lossy(&buf[..n]));
    }
    let pid = soak.id().to_string();
    assert!(std::process::Command::new("kill").args(["-TERM", &pid]).status().unwrap().success());
    stderr.read_to_string(&mut seen).unwrap();
    let mut stdout = String::new();
    soak.stdout.take().unwrap().read_to_string(&mut stdout).unwrap();
    let status = soak.wait().unwrap();
    assert!(status.success(), "soak ended with {status}: {seen}");
    assert!(stdout.contains("stopped by SIGTERM"), "{stdout}");
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("soak_report.json")).unwrap()).unwrap();
    assert_eq!((r["stopped_by"].as_str(), r["hours_requested"].as_f64()), (Some("SIGTERM"), Some(1.0)), "{r}");
    let hours = r["hours"].as_f64().unwrap();
    assert!(hours > 1.0 / 6.0 && hours < 1.0, "{hours} h");
    // 200 Hz samples: the report's count is the hours it gives.
    assert!((r["samples"].as_f64().unwrap() / 720_000.0 - hours).abs() < 1e-9, "{r}");
    assert!(!r["series"].as_array().unwrap().is_empty(), "{r}");
    assert_eq!(r["allocations_after_init"], 0, "{r}");
    let md = std::fs::read_to_string(out.join("soak.md")).unwrap();
    assert!(md.contains("Stopped by SIGTERM after"), "{md}");
    let _ = std::fs::remove_dir_all(&out);
}
