//! The 1-hour version of the soak run (the 24-hour run is `mosaic soak --hours 24`, its report in
//! `docs/soak/`): flat RSS, zero heap allocations after start-up, every injected fault counted,
//! no non-finite pose, no panic.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

#[test]
fn fault_soak_one_hour_flat_memory_no_allocations_faults_counted() {
    let out = std::env::temp_dir().join(format!("mosaic-soak-{}", std::process::id()));
    let st = common::mosaic()
        .args(["soak", "--hours", "1", "--out"])
        .arg(&out)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .status()
        .unwrap();
    assert!(st.success(), "soak exited with {st}");
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("soak_report.json")).unwrap()).unwrap();
    assert_eq!(r["allocations_after_init"], 0, "{r}");
    assert_eq!(r["non_finite_poses"], 0);
    assert!(
        r["rss_growth_kib_after_warmup"].as_i64().unwrap() < 1024,
        "RSS grew: {}",
        r["rss_growth_kib_after_warmup"]
    );
    assert!(r["faults_injected"].as_u64().unwrap() >= 6);
    let c = &r["counters"];
    assert!(c["dropped_non_finite"].as_u64().unwrap() >= 1, "{c}");
    assert!(c["dropped_time_not_advancing"].as_u64().unwrap() >= 2, "{c}");
    assert!(c["gaps"].as_u64().unwrap() >= 2, "{c}");
    assert!(c["saturated_samples"].as_u64().unwrap() >= 20, "{c}");
    assert!(c["windows"].as_u64().unwrap() > 2500, "{c}");
    assert!(r["final_position_error_m"].as_f64().unwrap().is_finite());
    let _ = std::fs::remove_dir_all(&out);
}
