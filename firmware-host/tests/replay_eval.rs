//! `mosaic replay` and `mosaic eval` end to end: determinism, sequences without ground truth,
//! ATE against evo's APE, and the evaluation suite.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use common::{drive_recording, mosaic, replay_with, repo};

fn tmp(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("mosaic-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn replay(seq: &Path, out: &Path) {
    replay_with(seq, out, &[]);
}

#[test]
fn replay_is_bit_identical_twice_and_writes_all_outputs() {
    let d = tmp("replay2");
    let seq = repo().join("data/eval/sim_pedestrian_eval");
    replay(&seq, &d.join("a"));
    replay(&seq, &d.join("b"));
    let a = std::fs::read(d.join("a/trajectory.tum")).unwrap();
    let b = std::fs::read(d.join("b/trajectory.tum")).unwrap();
    assert!(a.len() > 1000);
    assert_eq!(a, b, "two replays differ");
    for f in ["metrics.json", "trajectory.png", "dead_reckoning.tum", "odometry.tum"] {
        assert!(d.join("a").join(f).is_file(), "{f} written");
    }
    // One odometry-frame pose per pose, at the same times; it parts from the world-frame one
    // once the filter corrects its pose.
    let rows = |f: &str| -> Vec<Vec<f64>> {
        let text = std::fs::read_to_string(d.join("a").join(f)).unwrap();
        text.lines()
            .filter(|l| !l.starts_with('#'))
            .map(|l| l.split(' ').map(|v| v.parse().unwrap()).collect())
            .collect()
    };
    let (world, odom) = (rows("trajectory.tum"), rows("odometry.tum"));
    assert_eq!(world.len(), odom.len());
    assert!(world.iter().zip(&odom).all(|(w, o)| w[0] == o[0] && o.len() == 8));
    assert!(world.iter().zip(&odom).any(|(w, o)| (1..4).any(|i| (w[i] - o[i]).abs() > 1e-3)), "never corrected");
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("a/metrics.json")).unwrap()).unwrap();
    for k in [
        "sequence",
        "carrier",
        "duration_s",
        "path_length_m",
        "ate_m",
        "rte_10s_m",
        "z_drift_m",
        "tilt_rms_deg",
        "heading_rms_deg",
        "position_within_3sigma",
        "position_anees",
        "dead_reckoning_ate_m",
        "dead_reckoning_rte_10s_m",
        "realtime_factor",
        "updates_accepted",
        "updates_rejected",
    ] {
        assert!(m.get(k).is_some(), "metrics.json lacks {k}");
    }
    assert!(m["ate_m"].as_f64().unwrap().is_finite());
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn replay_without_ground_truth_writes_trajectory_and_omits_metrics() {
    let d = tmp("nogt");
    let seq = d.join("seq");
    std::fs::create_dir_all(&seq).unwrap();
    let src = repo().join("data/eval/sim_drone_eval");
    std::fs::copy(src.join("imu.csv"), seq.join("imu.csv")).unwrap();
    std::fs::write(seq.join("meta.json"), r#"{"name":"nogt","carrier":"drone","init":"static"}"#).unwrap();
    replay(&seq, &d.join("out"));
    let tum = std::fs::read_to_string(d.join("out/trajectory.tum")).unwrap();
    assert!(tum.lines().count() > 1000, "trajectory written");
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("out/metrics.json")).unwrap()).unwrap();
    assert!(m["ate_m"].is_null() && m["rte_10s_m"].is_null(), "metrics omitted: {m}");
    assert!(m.get("gyro_units_suspect").is_none(), "a gyroscope in rad/s: {m}");
    let _ = std::fs::remove_dir_all(&d);
}

/// The first `rows` samples of sim_drone_eval (no ground truth) with each IMU row rewritten by
/// `f` (time ns; specific force m/s^2, rate rad/s), into `seq`.
fn drone_copy_with(seq: &Path, rows: usize, f: impl Fn(&mut i64, &mut [f64])) {
    std::fs::create_dir_all(seq).unwrap();
    let text = std::fs::read_to_string(repo().join("data/eval/sim_drone_eval/imu.csv")).unwrap();
    let mut out = String::new();
    for (i, line) in text.lines().take(rows + 1).enumerate() {
        if i == 0 {
            out.push_str(line);
        } else {
            let (t, rest) = line.split_once(',').unwrap();
            let mut t: i64 = t.parse().unwrap();
            let mut v: Vec<f64> = rest.split(',').map(|c| c.parse().unwrap()).collect();
            f(&mut t, &mut v);
            out.push_str(&t.to_string());
            v.iter().for_each(|x| out.push_str(&format!(",{x}")));
        }
        out.push('\n');
    }
    std::fs::write(seq.join("imu.csv"), out).unwrap();
    std::fs::write(seq.join("meta.json"), r#"{"name":"units","carrier":"drone","init":"static"}"#).unwrap();
}

/// Wrong units in a recording: an accelerometer in g gives no pose, and replay fails saying why
/// rather than writing empty metrics; timestamps in microseconds are refused as a rate no IMU
/// has; a gyroscope in deg/s replays, with a warning and the evidence in `metrics.json`.
#[test]
fn replay_says_when_a_recording_is_in_the_wrong_units() {
    let d = tmp("units");
    drone_copy_with(&d.join("in_g"), 2000, |_, v| v[..3].iter_mut().for_each(|a| *a /= 9.81));
    let out = mosaic().args(["replay", "--seq"]).arg(d.join("in_g")).arg("--out").arg(d.join("o_g")).output().unwrap();
    assert!(!out.status.success(), "replay of an IMU that never initialised succeeded");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("units: no pose, the filter never initialised: mean specific force 0.99"), "{stderr}");
    assert!(stderr.contains("an accelerometer in g reads about 1"), "{stderr}");
    drone_copy_with(&d.join("in_us"), 2000, |t, _| *t /= 1000);
    let out =
        mosaic().args(["replay", "--seq"]).arg(d.join("in_us")).arg("--out").arg(d.join("o_us")).output().unwrap();
    assert!(!out.status.success(), "replay of a stream stamped in microseconds succeeded");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("input rate 200000 Hz") && stderr.contains("timestamps in microseconds"), "{stderr}");
    drone_copy_with(&d.join("in_deg"), 2000, |_, v| v[3..].iter_mut().for_each(|w| *w = w.to_degrees()));
    let out =
        mosaic().args(["replay", "--seq"]).arg(d.join("in_deg")).arg("--out").arg(d.join("o_deg")).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("warning         the gyroscope does not look like rad/s: 10 gyroscope readings"),
        "{stdout}"
    );
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("o_deg/metrics.json")).unwrap()).unwrap();
    assert_eq!(m["gyro_units_suspect"]["OverRange"]["samples"], 10, "{m}");
    let _ = std::fs::remove_dir_all(&d);
}

/// ATE from `metrics.json` equals evo's APE (translation RMSE, no alignment) computed on the
/// start-aligned trajectory against the ground truth at the same timestamps.
#[test]
fn replay_ate_matches_evo_ape() {
    let d = tmp("evo");
    let seq = repo().join("data/eval/euroc_V1_01_easy");
    replay(&seq, &d.join("out"));
    let py = repo().join(".venv/bin/python");
    let out = Command::new(py)
        .arg(repo().join("tests/python/evo_ape_check.py"))
        .arg(&seq)
        .arg(d.join("out"))
        .output()
        .unwrap();
    assert!(out.status.success(), "evo check failed: {}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    let evo: f64 = text.trim().lines().last().unwrap().parse().unwrap();
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("out/metrics.json")).unwrap()).unwrap();
    let ate = m["ate_m"].as_f64().unwrap();
    assert!((ate - evo).abs() <= 1e-6 * ate.max(1.0), "mosaic ATE {ate} vs evo APE {evo}");
    for key in ["tilt_rms_deg", "heading_rms_deg"] {
        let want: f64 = text
            .lines()
            .find_map(|l| l.strip_prefix(key).map(|v| v.trim().parse().unwrap()))
            .unwrap_or_else(|| panic!("the check printed no {key}"));
        let got = m[key].as_f64().unwrap();
        assert!(want > 0.0 && (got - want).abs() <= 1e-6 * want.max(1.0), "{key}: mosaic {got} vs numpy {want}");
    }
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn eval_suite_writes_the_per_carrier_table() {
    let d = tmp("eval");
    let st = mosaic()
        .args(["eval", "--no-plots", "--suite", "data/eval", "--out"])
        .arg(&d)
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success());
    let md = std::fs::read_to_string(d.join("eval.md")).unwrap();
    for c in ["vehicle", "pedestrian", "quadruped", "drone"] {
        assert!(md.contains(&format!("| {c} | MosaicIMU")), "table row for {c}");
        assert!(md.contains(&format!("| {c} | IMU dead reckoning")), "baseline row for {c}");
        assert!(md.contains(&format!("| {c} | ground-truth velocities (floor)")), "floor row for {c}");
    }
    let j: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d.join("eval.json")).unwrap()).unwrap();
    let seqs = j["sequences"].as_array().unwrap();
    assert!(seqs.len() >= 10);
    // Every sequence with ground truth has its floor (the same filter on ground-truth velocities).
    for s in seqs.iter().filter(|s| s["ate_m"].is_number()) {
        let floor = s["oracle_ate_m"].as_f64().unwrap_or_else(|| panic!("no floor for {}", s["sequence"]));
        assert!(floor.is_finite() && floor >= 0.0);
    }
    // The dead-reckoning ratio line agrees with the rows of eval.json.
    let rows = j["rows"].as_array().unwrap();
    let ate = |c: &str, m: &str| {
        rows.iter().find(|r| r["carrier"] == c && r["method"] == m).and_then(|r| r["ate_m"].as_f64()).unwrap()
    };
    let line = md.lines().find(|l| l.starts_with("Dead reckoning ATE / MosaicIMU ATE")).expect("ratio line");
    for c in ["vehicle", "pedestrian", "quadruped", "drone"] {
        let ratio = ate(c, "IMU dead reckoning") / ate(c, "MosaicIMU");
        assert!(line.contains(&format!("{c} {ratio:.1}x")), "{line} lacks {c} {ratio:.1}x");
    }
    // The recorded-only rows are the means over the sequences converted from recordings: the
    // simulated ones are marked so and left out (the quadruped has no recording at all).
    for s in seqs {
        let sim = s["sequence"].as_str().unwrap().starts_with("sim_");
        assert_eq!(s["origin"], if sim { "simulated" } else { "recorded" }, "{}", s["sequence"]);
    }
    let recorded = j["recorded_rows"].as_array().unwrap();
    assert!(!recorded.iter().any(|r| r["carrier"] == "quadruped"));
    for c in ["vehicle", "pedestrian", "drone"] {
        let mine: Vec<&serde_json::Value> =
            seqs.iter().filter(|s| s["carrier"] == c && s["origin"] == "recorded").collect();
        let pct = mine.iter().map(|s| 100.0 * s["ate_m"].as_f64().unwrap() / s["path_length_m"].as_f64().unwrap());
        let want = pct.sum::<f64>() / mine.len() as f64;
        let row = recorded.iter().find(|r| r["carrier"] == c && r["method"] == "MosaicIMU").unwrap();
        assert_eq!(row["sequences"].as_u64().unwrap() as usize, mine.len());
        let got = row["ate_percent_of_distance"].as_f64().unwrap();
        assert!((got - want).abs() < 1e-9, "{c}: recorded mean {got} vs {want}");
    }
    let lines: Vec<&str> = md.lines().filter(|l| l.starts_with("Dead reckoning ATE / MosaicIMU ATE")).collect();
    assert_eq!(lines.len(), 2, "a ratio line under each table");
    assert!(!lines[1].contains("quadruped"), "{}", lines[1]);
    // No evaluation sequence has a recorded velocity reference, so no such table.
    assert!(!md.contains("Against the velocity reference"), "{md}");
    let _ = std::fs::remove_dir_all(&d);
}

/// `--adapter-carrier`: the adapter runs on that carrier's sequences only; the others are the base
/// model's runs, bit for bit, and every report says which it was.
#[test]
fn eval_applies_an_adapter_to_its_carrier_only() {
    let d = tmp("eval-adapter");
    let suite = d.join("suite");
    std::fs::create_dir_all(&suite).unwrap();
    for s in ["sim_drone_eval", "sim_pedestrian_eval"] {
        std::os::unix::fs::symlink(repo().join("data/eval").join(s), suite.join(s)).unwrap();
    }
    let theta = repo().join("models/mosaic-v1/theta_init.f32");
    let run = |tag: &str, extra: &[&str]| -> serde_json::Value {
        let out = d.join(tag);
        let st = mosaic()
            .args(["eval", "--no-plots", "--suite"])
            .arg(&suite)
            .arg("--out")
            .arg(&out)
            .args(extra)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .unwrap();
        assert!(st.success(), "eval {extra:?}");
        serde_json::from_str(&std::fs::read_to_string(out.join("eval.json")).unwrap()).unwrap()
    };
    let theta_arg = theta.to_str().unwrap();
    let base = run("base", &[]);
    let scoped = run("scoped", &["--adapter", theta_arg, "--adapter-carrier", "drone"]);
    let all = run("all", &["--adapter", theta_arg]);
    let seq = |j: &serde_json::Value, name: &str| -> serde_json::Value {
        j["sequences"].as_array().unwrap().iter().find(|s| s["sequence"] == name).unwrap().clone()
    };
    assert!(seq(&scoped, "sim_drone_eval")["adapter"].is_string());
    assert!(seq(&scoped, "sim_pedestrian_eval")["adapter"].is_null(), "the walker runs the base model");
    assert_eq!(seq(&scoped, "sim_pedestrian_eval")["ate_m"], seq(&base, "sim_pedestrian_eval")["ate_m"]);
    assert!(seq(&all, "sim_pedestrian_eval")["adapter"].is_string(), "without the flag every sequence gets it");
    assert_eq!(scoped["adapter_carrier"], "drone");
    assert!(all["adapter_carrier"].is_null() && base["adapter"].is_null());
    let md = std::fs::read_to_string(d.join("scoped/eval.md")).unwrap();
    assert!(md.contains("on the drone sequences (the others: the base model)"), "{}", md.lines().next().unwrap());
    // A carrier name that is not one fails before anything runs; the flag needs --adapter.
    let bad = mosaic().args(["eval", "--adapter", theta_arg, "--adapter-carrier", "boat"]).output().unwrap();
    assert!(!bad.status.success() && String::from_utf8_lossy(&bad.stderr).contains("unknown carrier `boat`"));
    let lone = mosaic().args(["eval", "--adapter-carrier", "drone"]).output().unwrap();
    assert!(!lone.status.success() && String::from_utf8_lossy(&lone.stderr).contains("--adapter"));
    let _ = std::fs::remove_dir_all(&d);
}

/// A sequence whose gyroscope is in deg/s is named under the table with the evidence, so a
/// suite's figures do not hide it; a suite in rad/s has no such section.
#[test]
fn eval_names_the_sequences_whose_gyroscope_is_not_in_rad_per_second() {
    let d = tmp("eval-units");
    let suite = d.join("suite");
    let src = repo().join("data/eval/sim_pedestrian_eval");
    std::fs::create_dir_all(&suite).unwrap();
    std::os::unix::fs::symlink(&src, suite.join("sim_pedestrian_eval")).unwrap();
    let deg = suite.join("walk_in_deg");
    std::fs::create_dir_all(&deg).unwrap();
    let imu = std::fs::read_to_string(src.join("imu.csv")).unwrap();
    let mut out = String::new();
    for (i, line) in imu.lines().enumerate() {
        let cols: Vec<String> = line.split(',').map(str::to_string).collect();
        let row: Vec<String> = if i == 0 {
            cols
        } else {
            cols.iter()
                .enumerate()
                .map(|(k, c)| if k >= 4 { c.parse::<f64>().unwrap().to_degrees().to_string() } else { c.clone() })
                .collect()
        };
        out += &(row.join(",") + "\n");
    }
    std::fs::write(deg.join("imu.csv"), out).unwrap();
    std::fs::copy(src.join("gt.csv"), deg.join("gt.csv")).unwrap();
    let meta = std::fs::read_to_string(src.join("meta.json")).unwrap().replace("sim_pedestrian_eval", "walk_in_deg");
    std::fs::write(deg.join("meta.json"), meta).unwrap();
    let run = |suite: &Path, out: &Path| {
        let st = mosaic()
            .args(["eval", "--no-plots", "--suite"])
            .arg(suite)
            .arg("--out")
            .arg(out)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .unwrap();
        assert!(st.success(), "eval of {}", suite.display());
        std::fs::read_to_string(out.join("eval.md")).unwrap()
    };
    let md = run(&suite, &d.join("out"));
    let warnings = md.split("\nWarnings:").nth(1).unwrap_or_else(|| panic!("no warnings section:\n{md}"));
    assert!(warnings.contains("- `walk_in_deg`: "), "{warnings}");
    assert!(!warnings.contains("sim_pedestrian_eval"), "{warnings}");
    std::fs::remove_dir_all(&deg).unwrap();
    let md = run(&suite, &d.join("out_rad"));
    assert!(!md.contains("\nWarnings:"), "{md}");
    let _ = std::fs::remove_dir_all(&d);
}

/// A wrong ablation folder is reported by name before any sequence runs, and nothing is written.
#[test]
fn eval_checks_every_bundle_before_the_first_sequence() {
    let d = tmp("eval-bad-ablation");
    let out = d.join("out");
    let o = mosaic()
        .args(["eval", "--no-plots", "--suite", "data/eval", "--ablation"])
        .arg(format!("nobundle={}", d.join("missing").display()))
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("ablation nobundle") && err.contains("manifest.json"), "{err}");
    assert!(!err.contains("[eval]"), "a sequence ran before the check: {err}");
    assert!(!out.exists(), "eval wrote {} before failing", out.display());
    let _ = std::fs::remove_dir_all(&d);
}

/// `--oracle`: ground-truth velocities through the same filter. On all axes they track EuRoC to
/// well under 1 % of the distance (the floor the replay and eval report); with the speed axis
/// alone missing on the car, the run is reported as such and is far worse than the full oracle.
#[test]
fn replay_with_ground_truth_velocities_reports_the_filter_floor() {
    let d = tmp("oracle");
    let read = |dir: &Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(dir.join("metrics.json")).unwrap()).unwrap()
    };
    let euroc = repo().join("data/eval/euroc_V1_01_easy");
    let st = mosaic()
        .args(["replay", "--oracle", "xyz", "--seq"])
        .arg(&euroc)
        .arg("--out")
        .arg(d.join("euroc"))
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success());
    let m = read(&d.join("euroc"));
    assert_eq!(m["velocities"], "ground truth (xyz)");
    let (ate, dist) = (m["ate_m"].as_f64().unwrap(), m["path_length_m"].as_f64().unwrap());
    assert!(ate < 0.01 * dist, "oracle ATE {ate} m over {dist} m");
    // Fed velocities whose noise it is told, the filter's covariance covers its error.
    let inside = m["position_within_3sigma"].as_f64().unwrap();
    assert!(inside >= 0.99, "oracle run: position error within 3 sigma at only {inside}");
    // Its noise (1 (m/s)^2 per sample) is generous for ground truth, so the NEES stays below
    // the consistent 3.
    let anees = m["position_anees"].as_f64().unwrap();
    assert!(anees > 0.0 && anees < 3.0, "oracle run: position NEES {anees} on average");
    // The network replay reports the same floor next to its own ATE.
    replay(&euroc, &d.join("net"));
    let n = read(&d.join("net"));
    assert_eq!(n["velocities"], "network");
    assert!((n["oracle_ate_m"].as_f64().unwrap() - ate).abs() <= 1e-9 * ate.max(1.0), "{n}");
    let net_inside = n["position_within_3sigma"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&net_inside), "{n}");
    let net_anees = n["position_anees"].as_f64().unwrap();
    assert!(net_anees.is_finite() && net_anees > 0.0, "{n}");
    // errors.csv holds the series behind both figures: its RMS error is the ATE, its mean NEES the
    // ANEES (to the printed digits).
    let csv = std::fs::read_to_string(d.join("net/errors.csv")).unwrap();
    let mut lines = csv.lines();
    assert_eq!(lines.next(), Some("t_s,err_x_m,err_y_m,err_z_m,sigma_x_m,sigma_y_m,sigma_z_m,nees"));
    let rows: Vec<Vec<f64>> = lines.map(|l| l.split(',').map(|v| v.parse().unwrap()).collect()).collect();
    let rms = (rows.iter().map(|r| r[1] * r[1] + r[2] * r[2] + r[3] * r[3]).sum::<f64>() / rows.len() as f64).sqrt();
    let net_ate = n["ate_m"].as_f64().unwrap();
    assert!((rms - net_ate).abs() < 1e-5 * net_ate, "errors.csv RMS {rms} against ATE {net_ate}");
    let mean_nees = rows.iter().map(|r| r[7]).sum::<f64>() / rows.len() as f64;
    assert!((mean_nees - net_anees).abs() < 1e-4 * net_anees, "errors.csv NEES {mean_nees} against {net_anees}");
    assert!(d.join("net/errors.png").exists() || !d.join("net/trajectory.png").exists());
    let comma = repo().join("data/eval/comma2k19_example1");
    for axes in ["xyz", "yz"] {
        let st = mosaic()
            .args(["replay", "--oracle", axes, "--seq"])
            .arg(&comma)
            .arg("--out")
            .arg(d.join(axes))
            .stdout(Stdio::null())
            .status()
            .unwrap();
        assert!(st.success());
    }
    let (full, no_speed) =
        (read(&d.join("xyz"))["ate_m"].as_f64().unwrap(), read(&d.join("yz"))["ate_m"].as_f64().unwrap());
    assert!(full * 10.0 < no_speed, "car: all axes {full} m, speed unknown {no_speed} m");
    let bad = mosaic().args(["replay", "--oracle", "xw", "--seq"]).arg(&comma).output().unwrap();
    assert!(!bad.status.success() && String::from_utf8_lossy(&bad.stderr).contains("axis letters"));
    let _ = std::fs::remove_dir_all(&d);
}

/// The zero-velocity updates on the foot-mounted walk: on by default (counted in metrics.json,
/// dead reckoning bounded), off with `--no-zupt`, and off for a drone whatever the flag. The
/// network's segment updates over a stance are left out by default and kept with
/// `--keep-stance-segments`.
#[test]
fn replay_reports_zero_velocity_updates_and_no_zupt_turns_them_off() {
    let d = tmp("zupt");
    let foot = repo().join("data/eval/gaitmap_walk_right");
    let run = |seq: &Path, out: &Path, extra: &[&str]| {
        replay_with(seq, out, extra);
        let m: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
        m
    };
    let on = run(&foot, &d.join("on"), &[]);
    let off = run(&foot, &d.join("off"), &["--no-zupt"]);
    assert_eq!(on["zero_velocity"], "on");
    assert_eq!(off["zero_velocity"], "off (--no-zupt)");
    let count = |m: &serde_json::Value| m["counters"]["zero_velocity_accepted"].as_u64().unwrap();
    assert!(count(&on) > 50, "stance updates: {}", on["counters"]);
    assert_eq!(count(&off), 0);
    let dr = |m: &serde_json::Value| m["dead_reckoning_ate_m"].as_f64().unwrap();
    // Measured: 2.7 m against 44 m over the 44 m walk.
    assert!(dr(&on) * 5.0 < dr(&off), "dead reckoning {} m with, {} m without", dr(&on), dr(&off));
    let skipped = |m: &serde_json::Value| m["counters"]["segments_skipped_still"].as_u64().unwrap();
    let accepted = |m: &serde_json::Value| m["updates_accepted"].as_u64().unwrap();
    let kept = run(&foot, &d.join("kept"), &["--keep-stance-segments"]);
    assert_eq!(
        (on["stance_segments"].as_str(), kept["stance_segments"].as_str(), off["stance_segments"].as_str()),
        (Some("skipped"), Some("kept (--keep-stance-segments)"), Some("all kept (no zero-velocity updates)"))
    );
    assert!(skipped(&on) > 10, "segments over a stance: {}", on["counters"]);
    assert_eq!((skipped(&kept), skipped(&off)), (0, 0));
    assert!(accepted(&kept) > accepted(&on) + 10, "kept {} against {} segment updates", accepted(&kept), accepted(&on));
    assert_eq!(dr(&kept), dr(&on), "dead reckoning has no segment updates");
    let drone = run(&repo().join("data/eval/sim_drone_eval"), &d.join("drone"), &[]);
    assert_eq!(drone["zero_velocity"], "off (drone: for legged carriers only)");
    assert_eq!(drone["stance_segments"], "all kept (no zero-velocity updates)");
    assert_eq!(count(&drone), 0);
    let _ = std::fs::remove_dir_all(&d);
}

fn copy_dir(src: &Path, dst: &Path) {
    std::fs::create_dir_all(dst).unwrap();
    for e in std::fs::read_dir(src).unwrap() {
        let e = e.unwrap();
        let to = dst.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &to);
        } else {
            std::fs::copy(e.path(), &to).unwrap();
        }
    }
}

/// A bundle whose manifest asks for yaw averaging gets it in replay (named in metrics.json, a
/// different trajectory), `--no-yaw-average` runs its windows as given (the shipped bundle's
/// trajectory, bit for bit), and the shipped bundle reports it off.
#[test]
fn replay_applies_the_bundles_yaw_averaging_and_no_yaw_average_turns_it_off() {
    let d = tmp("yaw");
    let bundle = d.join("bundle");
    copy_dir(&repo().join("models/mosaic-v1"), &bundle);
    let mpath = bundle.join("manifest.json");
    let mut m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&mpath).unwrap()).unwrap();
    m["yaw_average"] = serde_json::json!({"carriers": ["pedestrian"], "copies": 8});
    std::fs::write(&mpath, serde_json::to_string_pretty(&m).unwrap()).unwrap();
    let seq = repo().join("data/eval/sim_pedestrian_eval");
    let model = bundle.to_str().unwrap();
    let run = |out: &str, extra: &[&str]| {
        replay_with(&seq, &d.join(out), extra);
        let m: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(d.join(out).join("metrics.json")).unwrap()).unwrap();
        (m, std::fs::read(d.join(out).join("trajectory.tum")).unwrap())
    };
    let (on, t_on) = run("on", &["--model", model]);
    let (off, t_off) = run("off", &["--model", model, "--no-yaw-average"]);
    let (shipped, t_shipped) = run("shipped", &[]);
    assert_eq!(on["yaw_average"], "pedestrian: 8 copies");
    assert_eq!(off["yaw_average"], "off (--no-yaw-average)");
    assert_eq!(shipped["yaw_average"], "off");
    assert_eq!(t_off, t_shipped, "--no-yaw-average runs the windows as given");
    assert_ne!(t_on, t_shipped, "yaw averaging changed nothing");
    let _ = std::fs::remove_dir_all(&d);
}

/// The first `seconds` of a canonical sequence: a truncated canonical copy, and an EuRoC/ASL
/// folder with the IMU linearly interpolated at `rate_hz` and the ground truth as a TUM file.
fn asl_copy_at(src: &Path, seconds: usize, rate_hz: f64, canonical: &Path, asl: &Path) {
    let n = seconds * 200;
    std::fs::create_dir_all(canonical).unwrap();
    for f in ["imu.csv", "gt.csv"] {
        let text = std::fs::read_to_string(src.join(f)).unwrap();
        let head: Vec<&str> = text.lines().take(n + 1).collect();
        std::fs::write(canonical.join(f), head.join("\n") + "\n").unwrap();
    }
    std::fs::copy(src.join("meta.json"), canonical.join("meta.json")).unwrap();
    let rows = |f: &str| -> Vec<(i64, Vec<f64>)> {
        let text = std::fs::read_to_string(canonical.join(f)).unwrap();
        text.lines()
            .skip(1)
            .map(|l| {
                let mut c = l.split(',');
                let t = c.next().unwrap().parse().unwrap();
                (t, c.map(|v| v.parse().unwrap()).collect())
            })
            .collect()
    };
    let imu = rows("imu.csv");
    std::fs::create_dir_all(asl.join("mav0/imu0")).unwrap();
    std::fs::create_dir_all(asl.join("mav0/groundtruth")).unwrap();
    // ASL columns: t [ns], gyro x y z [rad/s], accel x y z [m/s^2].
    let mut out = String::from("#timestamp [ns],w_RS_S_x,w_RS_S_y,w_RS_S_z,a_RS_S_x,a_RS_S_y,a_RS_S_z\n");
    let (t0, t_end) = (imu[0].0, imu[imu.len() - 1].0);
    let mut j = 0;
    for k in 0.. {
        let t = t0 + (k as f64 * 1e9 / rate_hz).round() as i64;
        if t > t_end {
            break;
        }
        while imu[j + 1].0 < t {
            j += 1;
        }
        let w = (t - imu[j].0) as f64 / (imu[j + 1].0 - imu[j].0) as f64;
        let v: Vec<f64> = (0..6).map(|c| imu[j].1[c] + w * (imu[j + 1].1[c] - imu[j].1[c])).collect();
        out.push_str(&format!("{t},{},{},{},{},{},{}\n", v[3], v[4], v[5], v[0], v[1], v[2]));
    }
    std::fs::write(asl.join("mav0/imu0/data.csv"), out).unwrap();
    // TUM: t_s x y z qx qy qz qw (gt.csv: p, then q_w q_x q_y q_z, then v).
    let tum: String = rows("gt.csv")
        .iter()
        .map(|(t, r)| {
            format!("{:.9} {} {} {} {} {} {} {}\n", *t as f64 * 1e-9, r[0], r[1], r[2], r[4], r[5], r[6], r[3])
        })
        .collect();
    std::fs::write(asl.join("mav0/groundtruth/gt.txt"), tum).unwrap();
}

#[test]
fn replay_resamples_a_recording_at_another_rate_onto_the_models_grid() {
    let d = tmp("asl400");
    let (canonical, asl) = (d.join("canonical"), d.join("asl400"));
    asl_copy_at(&repo().join("data/eval/euroc_V1_01_easy"), 60, 400.0, &canonical, &asl);
    replay(&canonical, &d.join("out_200"));
    replay_with(&asl, &d.join("out_400"), &["--carrier", "drone"]);
    let metrics = |dir: &str| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(d.join(dir).join("metrics.json")).unwrap()).unwrap()
    };
    let (m200, m400) = (metrics("out_200"), metrics("out_400"));
    assert!(m200.get("resampled_from_hz").is_none(), "{m200}");
    assert!((m400["resampled_from_hz"].as_f64().unwrap() - 400.0).abs() < 0.5, "{m400}");
    assert_eq!(m400["counters"]["windows_skipped_rate"], 0, "{m400}");
    assert_eq!(m400["windows"], m200["windows"], "the same windows");
    let (a200, a400) = (m200["ate_m"].as_f64().unwrap(), m400["ate_m"].as_f64().unwrap());
    assert!((a400 - a200).abs() <= 0.15 * a200 + 0.05, "ATE {a400} m at 400 Hz against {a200} m at 200 Hz");
    // The resampled IMU has the 200 Hz sample count, and so has the trajectory.
    let poses = |dir: &str| std::fs::read_to_string(d.join(dir).join("trajectory.tum")).unwrap().lines().count();
    assert!(poses("out_400").abs_diff(poses("out_200")) <= 2, "{} against {}", poses("out_400"), poses("out_200"));
    let _ = std::fs::remove_dir_all(&d);
}

/// A drive recorded without ground truth but with a velocity reference beside it, as `mosaic
/// serve --record` writes one with online adaptation (`reference.csv`; here comma2k19 started
/// from a given state, its ground truth at 20 Hz as the reference): the replay judges the run by
/// it. The network reads this car well short of its speed, which the distance against the
/// reference's shows; the same filter fed the ground truth's velocities (`--oracle xyz`, ground
/// truth put back for it) covers the reference's distance, with the frames' yaw fitted near 0 (the
/// filter starts from the reference's state). Without a reference the figures are absent; a
/// reference that holds no sample is refused, naming it.
#[test]
fn replay_judges_a_recording_without_ground_truth_by_its_recorded_reference() {
    let d = tmp("reference");
    let (src, seq) = (repo().join("data/eval/comma2k19_example1"), d.join("drive"));
    let rows = std::fs::read_to_string(src.join("imu.csv")).unwrap().lines().count() - 1;
    drive_recording(&seq, 0..rows, false);
    let read = |dir: &Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(dir.join("metrics.json")).unwrap()).unwrap()
    };
    let f = |v: &serde_json::Value, k: &str| v[k].as_f64().unwrap_or_else(|| panic!("no {k} in {v}"));
    replay(&seq, &d.join("net"));
    let m = read(&d.join("net"));
    assert!(m["ate_m"].is_null(), "no ground truth: {m}");
    let (r, dr) = (&m["reference_velocity"], &m["dead_reckoning_reference_velocity"]);
    assert!(f(r, "samples") > 10_000.0, "{r}");
    let d_ref = f(r, "distance_reference_m");
    assert!((d_ref - 1011.5).abs() < 30.0, "the reference's distance {d_ref} m against the drive's 1011.5 m");
    let read_fraction = f(r, "distance_estimate_m") / d_ref;
    // (0.41-0.52 of it, depending on whether the first sample is propagated: the car's filter is
    // that sensitive to its start, docs/accuracy.md.)
    assert!(read_fraction < 0.75, "the network covered {read_fraction} of the reference's distance: {r}");
    assert!(f(r, "speed_rmse_mps") > 5.0 && f(dr, "speed_rmse_mps") > 0.0, "{r}\n{dr}");
    // A suite of recordings lists them by their reference (the evaluation suite, which has none,
    // has no such table: `eval_suite_writes_the_per_carrier_table`).
    let st =
        mosaic().args(["eval", "--no-plots", "--suite"]).arg(&d).arg("--out").arg(d.join("eval")).output().unwrap();
    assert!(st.status.success(), "{}", String::from_utf8_lossy(&st.stderr));
    let md = std::fs::read_to_string(d.join("eval/eval.md")).unwrap();
    let row = md.lines().find(|l| l.starts_with("| drive | vehicle |") && l.contains(&format!("{d_ref:.1}")));
    assert!(md.contains("Against the velocity reference") && row.is_some(), "{md}");
    // The oracle needs ground truth: put it back beside the reference.
    drive_recording(&seq, 0..rows, true);
    replay_with(&seq, &d.join("oracle"), &["--oracle", "xyz"]);
    let o = read(&d.join("oracle"));
    let ro = &o["reference_velocity"];
    eprintln!("network {r}\ndead reckoning {dr}\noracle {ro}");
    let covered = f(ro, "distance_estimate_m") / f(ro, "distance_reference_m");
    assert!((covered - 1.0).abs() < 0.03, "the oracle covered {covered} of the reference's distance: {ro}");
    assert!(f(ro, "speed_rmse_mps") < 0.5 && f(ro, "speed_rmse_mps") < f(r, "speed_rmse_mps") / 10.0, "{ro}");
    assert!(f(ro, "frame_yaw_deg").abs() < 5.0, "{ro}");
    assert!(f(ro, "horizontal_rmse_mps") < 1.0, "{ro}");
    // No reference: no such figures. A reference without a sample: refused by name.
    std::fs::remove_file(seq.join("reference.csv")).unwrap();
    replay(&seq, &d.join("without"));
    assert!(read(&d.join("without")).get("reference_velocity").is_none());
    std::fs::write(seq.join("reference.csv"), "t_ns,v_x_mps,v_y_mps,v_z_mps,yaw_rad\nnot a sample\n").unwrap();
    let out = mosaic().args(["replay", "--seq"]).arg(&seq).arg("--out").arg(d.join("bad")).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("reference.csv"), "{stderr}");
    let _ = std::fs::remove_dir_all(&d);
}

/// The field loop on the one real car: the drive's first 30 s recorded with a reference and no
/// ground truth, the adapter trained on it at the desk (`mosaic adapt`, labelled by its
/// `reference.csv`; without the source anchors, whose guard keeps the base's other domains and
/// refuses most rounds this far from them), and the held-out second 30 s replayed with and without
/// it, against its ground truth. The base reads this car far short of its speed (no real car is
/// in its training data); 30 s of reference close most of it.
#[test]
fn an_adapter_trained_on_a_recorded_drive_carries_over_to_the_rest_of_it() {
    let d = tmp("field-loop");
    let rows =
        std::fs::read_to_string(repo().join("data/eval/comma2k19_example1/imu.csv")).unwrap().lines().count() - 1;
    let (first, second) = (d.join("first"), d.join("second"));
    drive_recording(&first, 0..rows / 2, false);
    drive_recording(&second, rows / 2..rows, true);
    let ckpt = d.join("car.ckpt");
    let out = mosaic()
        .args(["adapt", "--epochs", "60", "--no-anchors", "--seq"])
        .arg(&first)
        .arg("--out")
        .arg(&ckpt)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let read = |dir: &Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(dir.join("metrics.json")).unwrap()).unwrap()
    };
    replay(&second, &d.join("base"));
    replay_with(&second, &d.join("adapted"), &["--adapter", ckpt.to_str().unwrap()]);
    let (base, adapted) = (read(&d.join("base")), read(&d.join("adapted")));
    let f = |v: &serde_json::Value, k: &str| v[k].as_f64().unwrap_or_else(|| panic!("no {k} in {v}"));
    let (ate_base, ate_adapted, ate_dr) = (f(&base, "ate_m"), f(&adapted, "ate_m"), f(&base, "dead_reckoning_ate_m"));
    let speed = |m: &serde_json::Value| f(&m["reference_velocity"], "speed_rmse_mps");
    eprintln!(
        "second half ({:.0} m): ATE base {ate_base:.1} m, adapted {ate_adapted:.1} m, dead reckoning {ate_dr:.1} m; speed RMSE {:.2} -> {:.2} m/s",
        f(&base, "path_length_m"),
        speed(&base),
        speed(&adapted)
    );
    assert!(ate_adapted < 0.5 * ate_base, "ATE {ate_base} -> {ate_adapted} m");
    // (Adapter seeds 1 / 2 / 3 on this machine: ATE 23.5 / 25.1 / 30.4 m, speed RMSE 2.89 /
    // 3.42 / 3.60 m/s.)
    assert!(speed(&adapted) < 0.7 * speed(&base), "{} -> {}", speed(&base), speed(&adapted));
    let _ = std::fs::remove_dir_all(&d);
}

/// `mosaic adapt` stopped by SIGINT finishes the epoch it is in, then writes its checkpoint and a
/// report of the epochs it ran, and exits 0 (an hour of training interrupted is not lost).
#[cfg(unix)]
#[test]
fn adapt_stopped_by_a_signal_keeps_the_epochs_it_ran() {
    use std::io::{BufRead, BufReader, Read};
    let d = tmp("adapt-stop");
    let rows =
        std::fs::read_to_string(repo().join("data/eval/comma2k19_example1/imu.csv")).unwrap().lines().count() - 1;
    let first = d.join("first");
    drive_recording(&first, 0..rows / 2, false);
    let ckpt = d.join("car.ckpt");
    let mut adapt = mosaic()
        .args(["adapt", "--epochs", "1000", "--no-anchors", "--seq"])
        .arg(&first)
        .arg("--out")
        .arg(&ckpt)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // The epoch table's first row, then the signal.
    let mut stdout = BufReader::new(adapt.stdout.take().unwrap());
    let mut seen = String::new();
    loop {
        let mut line = String::new();
        assert!(stdout.read_line(&mut line).unwrap() > 0, "adapt ended before its first epoch: {seen}");
        seen.push_str(&line);
        if line.trim_start().starts_with("1 ") {
            break;
        }
    }
    assert!(Command::new("kill").args(["-INT", &adapt.id().to_string()]).status().unwrap().success());
    stdout.read_to_string(&mut seen).unwrap();
    let status = adapt.wait().unwrap();
    assert!(status.success(), "adapt ended with {status}: {seen}");
    assert!(seen.contains("SIGINT: stopping after"), "{seen}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("car.ckpt.report.json")).unwrap()).unwrap();
    let ran = report["epochs"].as_array().unwrap().len();
    assert!((1..1000).contains(&ran), "{ran} epochs in the report");
    assert_eq!((report["stopped_by"].as_str(), report["epochs_requested"].as_u64()), (Some("SIGINT"), Some(1000)));
    assert!(seen.contains(&format!("stopping after {ran} of 1000 epochs")), "{seen}");
    assert!(ckpt.is_file(), "no checkpoint");

    // Stopped while it collects the windows (the drive's half given 40 times, each read in turn):
    // it stops at the next sequence, writes nothing and says so.
    let ckpt = d.join("early.ckpt");
    let mut adapt = mosaic();
    adapt.args(["adapt", "--epochs", "5", "--no-anchors", "--out"]).arg(&ckpt);
    for _ in 0..40 {
        adapt.arg("--seq").arg(&first);
    }
    let mut adapt = adapt.stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let mut stdout = BufReader::new(adapt.stdout.take().unwrap());
    let mut seen = String::new();
    let mut line = String::new();
    assert!(stdout.read_line(&mut line).unwrap() > 0 && line.contains("labelled (by"), "{line}");
    assert!(Command::new("kill").args(["-INT", &adapt.id().to_string()]).status().unwrap().success());
    stdout.read_to_string(&mut seen).unwrap();
    let mut stderr = String::new();
    adapt.stderr.take().unwrap().read_to_string(&mut stderr).unwrap();
    let status = adapt.wait().unwrap();
    assert!(!status.success() && status.code().is_some(), "adapt ended with {status}: {seen}{stderr}");
    assert!(stderr.contains("SIGINT: stopped while collecting windows ("), "{stderr}");
    let read = 1 + seen.matches("labelled (by").count();
    assert!(read < 40, "{read} of 40 sequences read after the signal: {seen}");
    assert!(!seen.contains("epoch "), "training started: {seen}");
    assert!(!ckpt.exists() && !d.join("early.ckpt.report.json").exists(), "a checkpoint or report was written");
    let _ = std::fs::remove_dir_all(&d);
}
