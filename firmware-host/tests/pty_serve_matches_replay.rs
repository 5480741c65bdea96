//! `mosaic emulate --pty` -> `mosaic serve --inline` over a pseudo-terminal gives the same
//! trajectory as `mosaic replay` of the same sequence, for both wire protocols: the code path
//! after decoding is the same `Pipeline::push`, with the network run at each window's due sample.
//! `mosaic serve` without `--inline` runs the network on an inference worker thread and applies
//! each window's updates a few samples later; it is checked against the replay for every window
//! applied and a trajectory within a few centimetres. Two set-up mistakes, an accelerometer in g
//! and a stream at 400 Hz, are checked for serve's warnings and counters, and the 400 Hz stream
//! for `--imu-rate-hz`, which resamples it.
//!
//! The wire carries f32 readings, so the sequences used here are the first 20 s of the committed
//! EuRoC V1_01 sequence and of the right foot-mounted walk with their readings rounded to f32
//! (replay reads exactly those values).
//! Xbus carries time since the first sample; its timestamps are compared relative to the start.
#![cfg(unix)]
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;
#[path = "../../runtime/tests/common/tum_distance.rs"]
mod tum_distance;

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, ExitStatus, Stdio};

use common::{mosaic, replay_with as replay_into, repo};

/// The first `n` samples of a committed sequence's `imu.csv`, rounded to f32, with `meta` as its
/// meta.json.
fn f32_sequence_of(dir: &Path, source: &str, n: usize, meta: &str) {
    std::fs::create_dir_all(dir).unwrap();
    let text = std::fs::read_to_string(repo().join("data/eval").join(source).join("imu.csv")).unwrap();
    let head: Vec<&str> = text.lines().take(n + 1).collect();
    std::fs::write(dir.join("imu.csv"), head.join("\n") + "\n").unwrap();
    rewrite_imu(dir, |t, v| {
        v.iter_mut().for_each(|x| *x = f64::from(*x as f32));
        t
    });
    std::fs::write(dir.join("meta.json"), meta).unwrap();
}

/// A temporary folder `<tag>-<pid>` with EuRoC's first 20 s as an f32 sequence (`seq/`) and its
/// replay (`replay/`); returns the folder and the sequence.
fn euroc_20s_replayed(tag: &str) -> (std::path::PathBuf, std::path::PathBuf) {
    let (dir, seq) = euroc_20s(tag);
    replay_into(&seq, &dir.join("replay"), &[]);
    (dir, seq)
}

/// [`euroc_20s_replayed`] without the replay, in a folder emptied first.
fn euroc_20s(tag: &str) -> (std::path::PathBuf, std::path::PathBuf) {
    let dir = fresh_dir(tag);
    let seq = dir.join("seq");
    f32_sequence(&seq, 4000);
    (dir, seq)
}

fn f32_sequence(dir: &Path, n: usize) {
    let meta = r#"{"name":"euroc_f32_20s","carrier":"drone","init":"static","rate_hz":200,"gravity_mps2":9.81}"#;
    f32_sequence_of(dir, "euroc_V1_01_easy", n, meta);
}

/// EuRoC's first 20 s as [`f32_sequence`], stamped 2.5 ms apart: a 400 Hz IMU.
fn f32_sequence_at_400_hz(dir: &Path) {
    f32_sequence(dir, 4000);
    let t0 = std::cell::Cell::new(None);
    rewrite_imu(dir, |t, _| {
        let first = *t0.get().get_or_insert(t);
        t0.set(Some(first));
        first + (t - first) / 2
    });
}

/// Serves `seq` from `mosaic emulate --pty` with `protocol` into a TUM file, the network inline
/// and the stream as fast as it goes; returns the serve process's stdout (JSON lines) and the TUM
/// rows.
fn serve_over_pty(seq: &Path, protocol: &str, out_tum: &Path, extra: &[&str]) -> (String, Vec<String>) {
    let mut args = vec!["--inline"];
    args.extend_from_slice(extra);
    serve_over_pty_at(seq, protocol, "0", out_tum, &args)
}

/// [`serve_over_pty`] with emulate's `--speed` and without `--inline` unless `extra` has it.
fn serve_over_pty_at(seq: &Path, protocol: &str, speed: &str, out_tum: &Path, extra: &[&str]) -> (String, Vec<String>) {
    let (mut emu, pty) = emulate(seq, protocol, speed);
    let serve = mosaic()
        .args(["serve", "--exit-on-disconnect", "--quiet", "--protocol", protocol, "--port", &pty, "--tum"])
        .arg(out_tum)
        .args(extra)
        .stderr(Stdio::null())
        .output()
        .unwrap();
    let _ = emu.wait();
    assert!(serve.status.success(), "serve ({protocol}) failed");
    (String::from_utf8_lossy(&serve.stdout).into_owned(), tum(out_tum, false))
}

/// Starts `mosaic emulate --pty` on `seq`; returns the process and the pty path it printed.
fn emulate(seq: &Path, protocol: &str, speed: &str) -> (std::process::Child, String) {
    emulate_with(seq, protocol, speed, &[], Stdio::null())
}

/// [`emulate`] with `extra` arguments and its stderr going to `stderr`.
fn emulate_with(
    seq: &Path,
    protocol: &str,
    speed: &str,
    extra: &[&str],
    stderr: Stdio,
) -> (std::process::Child, String) {
    let mut emu = mosaic()
        .args(["emulate", "--pty", "--speed", speed, "--protocol", protocol, "--seq"])
        .arg(seq)
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(stderr)
        .spawn()
        .unwrap();
    let mut first = String::new();
    BufReader::new(emu.stdout.take().unwrap()).read_line(&mut first).unwrap();
    let pty = first.trim().to_string();
    assert!(pty.starts_with("/dev/"), "emulate printed `{pty}`");
    (emu, pty)
}

/// A folder of the test's own in the temporary folder, made empty.
fn fresh_dir(tag: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// `mosaic serve` (postcard, drone) on a port that is not there, with `options` (option, value:
/// the outputs, mostly), stdout and stderr piped; with `wait`, once it says that it waits for the
/// port (killed and failed, with `what`, if it does not within 120 s).
fn serve_unplugged(
    port: &Path,
    options: &[(&str, std::path::PathBuf)],
    wait: Option<&str>,
) -> (std::process::Child, ChildLines) {
    spawn_unplugged(&mut serve_unplugged_command(port, options), wait)
}

/// [`serve_unplugged`]'s command, for a test that sets more on it (its environment).
fn serve_unplugged_command(port: &Path, options: &[(&str, std::path::PathBuf)]) -> Command {
    let mut c = mosaic();
    c.args(["serve", "--protocol", "postcard", "--carrier", "drone", "--port"]).arg(port);
    for (option, value) in options {
        c.arg(option).arg(value);
    }
    c
}

/// Spawns a [`serve_unplugged_command`] as [`serve_unplugged`] does.
fn spawn_unplugged(c: &mut Command, wait: Option<&str>) -> (std::process::Child, ChildLines) {
    let mut serve = c.stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let mut out = ChildLines::of(&mut serve);
    if let Some(what) = wait {
        if !out.until(120, |_, line| line.contains("retrying every 0.5 s")) {
            let _ = serve.kill();
            panic!("{what}: serve did not say that it waits for the port: {}", out.stderr);
        }
    }
    (serve, out)
}

fn tum(path: &Path, relative_time: bool) -> Vec<String> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let rows: Vec<Vec<String>> =
        text.lines().filter(|l| !l.starts_with('#')).map(|l| l.split(' ').map(String::from).collect()).collect();
    let t0: f64 = rows.first().map(|r| r[0].parse().unwrap()).unwrap_or(0.0);
    rows.into_iter()
        .map(|r| {
            let t: f64 = r[0].parse().unwrap();
            let t = if relative_time { format!("{:.6}", t - t0) } else { r[0].clone() };
            format!("{t} {}", r[1..].join(" "))
        })
        .collect()
}

/// The JSON-lines poses on stdout are the TUM file's poses, and each carries finite, positive
/// 1-sigma uncertainties (covariance diagonal) that grow while the filter integrates.
fn json_lines_match_tum(stdout: &str, tum_rows: &[String], protocol: &str) {
    let lines: Vec<serde_json::Value> = stdout.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), tum_rows.len(), "{protocol}: one JSON line per TUM pose");
    let v3 = |j: &serde_json::Value, k: &str| -> [f64; 3] {
        let a = j[k].as_array().unwrap_or_else(|| panic!("{protocol}: no {k} in {j}"));
        [a[0].as_f64().unwrap(), a[1].as_f64().unwrap(), a[2].as_f64().unwrap()]
    };
    for (j, row) in lines.iter().zip(tum_rows) {
        let p_tum: Vec<f64> = row.split(' ').skip(1).take(3).map(|v| v.parse().unwrap()).collect();
        let p = v3(j, "p_w_m");
        assert!((0..3).all(|i| (p[i] - p_tum[i]).abs() < 2e-6), "{protocol}: {p:?} against TUM {row}");
        for k in ["p_sigma_m", "v_sigma_mps", "att_sigma_rad"] {
            assert!(v3(j, k).iter().all(|s| s.is_finite() && *s > 0.0), "{protocol}: {k} in {j}");
        }
        // The covariance's diagonal is the square of p_sigma_m (printed to 1e-6 m).
        let cov: Vec<f64> = j["p_cov_m2"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        let s = v3(j, "p_sigma_m");
        for (d, sigma) in [(cov[0], s[0]), (cov[3], s[1]), (cov[5], s[2])] {
            assert!((d.sqrt() - sigma).abs() <= 1e-6, "{protocol}: p_cov_m2 {cov:?} against p_sigma_m {s:?}");
        }
        assert!(cov[1] * cov[1] <= cov[0] * cov[3] * (1.0 + 1e-5), "{protocol}: p_cov_m2 {cov:?} not PSD");
    }
    // The odometry-frame pose steps by the sample's motion alone (speed x 5 ms, and 1 mm for the
    // acceleration and the printed digits), the updates' corrections notwithstanding.
    for w in lines.windows(2) {
        let (a, b) = (v3(&w[0], "p_o_m"), v3(&w[1], "p_o_m"));
        let speed = |j: &serde_json::Value| v3(j, "v_o_mps").iter().map(|v| v * v).sum::<f64>().sqrt();
        let step = ((0..3).map(|i| (b[i] - a[i]).powi(2)).sum::<f64>()).sqrt();
        assert!(step <= speed(&w[0]).max(speed(&w[1])) * 0.005 + 1e-3, "{protocol}: odometry step {step} m: {w:?}");
        assert_eq!(w[1]["q_o_wxyz"].as_array().map(Vec::len), Some(4), "{protocol}: {}", w[1]);
    }
    let horizontal = |j: &serde_json::Value| v3(j, "p_sigma_m")[0].hypot(v3(j, "p_sigma_m")[1]);
    let (first, last) = (lines.first().unwrap(), lines.last().unwrap());
    assert!(horizontal(last) > horizontal(first), "{protocol}: position sigma {first} -> {last}");
}

#[test]
fn pty_emulate_to_serve_equals_replay_for_both_protocols() {
    let (dir, seq) = euroc_20s_replayed("mosaic-pty-serve");
    let replay_abs = tum(&dir.join("replay/trajectory.tum"), false);
    let replay_rel = tum(&dir.join("replay/trajectory.tum"), true);
    assert!(replay_abs.len() > 3000, "replay produced {} poses", replay_abs.len());

    for protocol in ["postcard", "xbus"] {
        let out_tum = dir.join(format!("serve_{protocol}.tum"));
        let (stdout, rows) = serve_over_pty(&seq, protocol, &out_tum, &[]);
        json_lines_match_tum(&stdout, &rows, protocol);
        // serve_over_pty's rows have absolute times; xbus carries time since its first sample.
        let (got, want) = if protocol == "xbus" { (tum(&out_tum, true), &replay_rel) } else { (rows, &replay_abs) };
        assert_eq!(got.len(), want.len(), "{protocol}: pose count");
        for (k, (g, w)) in got.iter().zip(want.iter()).enumerate() {
            assert_eq!(g, w, "{protocol}: pose {k} differs");
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// The same on the first 20 s of the right foot-mounted walk served as a pedestrian: the
/// zero-velocity updates run and segments with a stance are left to them, in serve as in replay;
/// with `--keep-stance-segments` given to both they keep those segments' updates, and agree again.
#[test]
fn pty_serve_equals_replay_on_a_foot_mounted_walk() {
    let dir = std::env::temp_dir().join(format!("mosaic-pty-serve-foot-{}", std::process::id()));
    let seq = dir.join("seq");
    let meta = r#"{"name":"foot_f32_20s","carrier":"pedestrian","init":"static","rate_hz":200,"gravity_mps2":9.81}"#;
    f32_sequence_of(&seq, "gaitmap_walk_right", 4000, meta);
    replay_into(&seq, &dir.join("replay"), &[]);
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("replay/metrics.json")).unwrap()).unwrap();
    let c = &m["counters"];
    assert!(
        c["zero_velocity_accepted"].as_u64().unwrap() > 20 && c["segments_skipped_still"].as_u64().unwrap() > 5,
        "{c}"
    );
    let want = tum(&dir.join("replay/trajectory.tum"), false);
    let (stdout, got) = serve_over_pty(&seq, "postcard", &dir.join("serve.tum"), &["--carrier", "pedestrian"]);
    json_lines_match_tum(&stdout, &got, "postcard");
    assert!(want.len() > 3000, "replay produced {} poses", want.len());
    assert_eq!(got, want, "serve and replay of the foot-mounted walk differ");
    let keep = ["--keep-stance-segments"];
    replay_into(&seq, &dir.join("replay_kept"), &keep);
    let want_kept = tum(&dir.join("replay_kept/trajectory.tum"), false);
    assert_ne!(want_kept, want, "keeping the stance segments changed nothing");
    let (_, got_kept) =
        serve_over_pty(&seq, "postcard", &dir.join("serve_kept.tum"), &["--carrier", "pedestrian", keep[0]]);
    assert_eq!(got_kept, want_kept, "serve and replay with --keep-stance-segments differ");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Without `--inline` the network runs on the inference worker thread, here with both threads
/// pinned by `--cpu` (read back in `--stats-json`). Streamed at 4x real time
/// (1.25 ms per sample), every window is handed over and applied, none dropped or stale, with the
/// same windows and segment updates as the replay, and the trajectory stays within centimetres of
/// the replay's once an update is applied a few samples later than at its due sample (measured
/// at 4x on these 20 s: median 2-9 cm per 250 samples, 5 cm at the end; dead reckoning drifts
/// metres in that time).
#[test]
fn pty_serve_on_the_inference_worker_applies_every_window_and_tracks_the_replay() {
    let (dir, seq) = euroc_20s_replayed("mosaic-pty-serve-worker");
    let replay = tum(&dir.join("replay/trajectory.tum"), false);
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("replay/metrics.json")).unwrap()).unwrap();
    let want = &m["counters"];
    let stats = dir.join("stats.json");
    let stats_arg = stats.to_str().unwrap();
    // Both threads pinned to the last CPU this test may use; the worker below the reading thread.
    let cpu = *mosaic_sched::allowed_cpus().last().unwrap();
    let cpu_arg = cpu.to_string();
    let extra = ["--stats-json", stats_arg, "--cpu", &cpu_arg];
    let (stdout, got) = serve_over_pty_at(&seq, "postcard", "4", &dir.join("serve.tum"), &extra);
    json_lines_match_tum(&stdout, &got, "postcard (worker)");
    let s: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&stats).unwrap()).unwrap();
    assert_eq!(s["network"], "worker", "{s}");
    for t in ["reader", "worker"] {
        assert_eq!(s["threads"][t]["cpus"], serde_json::json!([cpu]), "{t}: {}", s["threads"]);
    }
    if cfg!(target_os = "linux") {
        assert_eq!(s["threads"]["worker"]["policy"], "SCHED_OTHER nice 10", "{}", s["threads"]);
    }
    let (w, c) = (&s["worker"], &s["pipeline"]);
    let n = |v: &serde_json::Value, k: &str| v[k].as_u64().unwrap_or_else(|| panic!("no {k} in {v}"));
    assert!(n(want, "windows") >= 10, "the replay ran {} windows", n(want, "windows"));
    assert_eq!(n(w, "submitted"), n(want, "windows"), "windows handed to the worker: {w}");
    assert_eq!(n(w, "applied"), n(want, "windows"), "windows applied: {w}");
    for k in ["dropped_busy", "dropped_missed", "results_stale", "failed"] {
        assert_eq!(n(w, k), 0, "{k}: {w}");
    }
    for k in ["windows", "segments_missing_clone"] {
        assert_eq!(n(c, k), n(want, k), "{k}: serve {c} against replay {want}");
    }
    let updates = |v: &serde_json::Value| n(v, "updates_accepted") + n(v, "updates_rejected_gate");
    assert_eq!(updates(c), updates(want), "segment updates: serve {c} against replay {want}");
    assert_eq!(n(&s, "poses"), got.len() as u64);
    // The router's view, from the worker's results, is the replay's (its windows are the same;
    // their L0 frames come from a filter a few samples behind).
    assert_eq!(n(&s, "routing_windows"), n(want, "windows"), "{s}");
    let (mean, want_mean) = (&s["mean_routing_weights"], &m["mean_routing_weights"]);
    for k in 0..4 {
        let (a, b) = (mean[k].as_f64().unwrap(), want_mean[k].as_f64().unwrap());
        assert!((a - b).abs() < 0.01, "mean routing weights: serve {mean} against replay {want_mean}");
    }
    let lw = &s["last_window"];
    let w3 = lw["weights"][3].as_f64().unwrap();
    assert!((lw["mismatch"].as_f64().unwrap() - (1.0 - w3)).abs() < 1e-6, "the drone's mismatch: {lw}");

    let (median, last, max) = tum_distance::position_distances(&got, &replay);
    eprintln!("worker against replay: median {median:.4} m, last {last:.4} m, max {max:.4} m");
    assert!(median < 0.15 && last < 0.3, "worker trajectory off the replay: median {median} m, last {last} m");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Serves `seq` (emulate as fast as it goes, `--quiet`) and returns stdout, stderr and the
/// `--stats-json` document.
fn serve_capturing_stderr(seq: &Path, stats: &Path, extra: &[&str]) -> (String, String, serde_json::Value) {
    let (mut emu, pty) = emulate(seq, "postcard", "0");
    let serve = mosaic()
        .args(["serve", "--exit-on-disconnect", "--quiet", "--protocol", "postcard", "--carrier", "drone"])
        .args(["--port", &pty, "--stats-json"])
        .arg(stats)
        .args(extra)
        .output()
        .unwrap();
    let _ = emu.wait();
    assert!(serve.status.success(), "serve failed: {}", String::from_utf8_lossy(&serve.stderr));
    let doc = serde_json::from_str(&std::fs::read_to_string(stats).unwrap()).unwrap();
    (String::from_utf8_lossy(&serve.stdout).into_owned(), String::from_utf8_lossy(&serve.stderr).into_owned(), doc)
}

/// Rewrites a sequence's `imu.csv` row by row: `f(t_ns, values)`.
fn rewrite_imu(seq: &Path, f: impl Fn(i64, &mut [f64]) -> i64) {
    let text = std::fs::read_to_string(seq.join("imu.csv")).unwrap();
    let mut out = String::new();
    for (i, line) in text.lines().enumerate() {
        if i == 0 {
            out.push_str(line);
        } else {
            let mut cols = line.split(',');
            let t: i64 = cols.next().unwrap().parse().unwrap();
            let mut v: Vec<f64> = cols.map(|c| c.parse().unwrap()).collect();
            let t = f(t, &mut v);
            out.push_str(&t.to_string());
            v.iter().for_each(|x| out.push_str(&format!(",{x}")));
        }
        out.push('\n');
    }
    std::fs::write(seq.join("imu.csv"), out).unwrap();
}

/// The set-up mistakes `serve` warns about (an accelerometer in g, a gyroscope in deg/s, a stream
/// at another rate, an `--imu-rate-hz` that the timestamps contradict), and its resampling at a
/// rate given or measured (`--imu-rate-hz auto`).
#[test]
fn pty_serve_warns_about_set_up_mistakes_and_resamples_when_told_or_asked_to_measure() {
    let dir = std::env::temp_dir().join(format!("mosaic-pty-setup-{}", std::process::id()));
    // The accelerometer in g: no initialisation, no poses, and a warning that says so.
    let in_g = dir.join("in_g");
    f32_sequence(&in_g, 1000);
    rewrite_imu(&in_g, |t, v| {
        v[..3].iter_mut().for_each(|a| *a /= 9.81);
        t
    });
    let (stdout, stderr, doc) = serve_capturing_stderr(&in_g, &dir.join("in_g.json"), &[]);
    assert!(stdout.is_empty(), "poses from an IMU that never initialised: {stdout}");
    assert!(stderr.contains("cannot initialise, mean specific force 0.9"), "{stderr}");
    assert!(stderr.contains("an accelerometer in g"), "{stderr}");
    assert_eq!(doc["poses"], 0, "{doc}");
    assert!(doc["gyro_units_suspect"].is_null(), "{doc}");
    // The gyroscope in deg/s: poses (nothing else stops it), and a warning with the evidence.
    let in_deg = dir.join("in_deg");
    f32_sequence(&in_deg, 6000);
    rewrite_imu(&in_deg, |t, v| {
        v[3..].iter_mut().for_each(|w| *w = w.to_degrees());
        t
    });
    let (stdout, stderr, doc) = serve_capturing_stderr(&in_deg, &dir.join("in_deg.json"), &[]);
    assert!(stdout.lines().count() > 5000, "poses: {}", stdout.lines().count());
    assert!(
        stderr.contains("the gyroscope does not look like rad/s: 10 gyroscope readings above 36 rad/s"),
        "{stderr}"
    );
    assert_eq!(stderr.matches("does not look like rad/s").count(), 1, "{stderr}");
    assert_eq!(doc["gyro_units_suspect"]["OverRange"]["samples"], 10, "{doc}");
    // 20 s of samples stamped 2.5 ms apart (a 400 Hz IMU): poses, but no window updates.
    let fast = dir.join("fast");
    f32_sequence_at_400_hz(&fast);
    let (stdout, stderr, doc) = serve_capturing_stderr(&fast, &dir.join("fast.json"), &[]);
    assert!(stdout.lines().count() > 3000, "poses from the 400 Hz stream: {}", stdout.lines().count());
    assert!(stderr.contains("timestamps give 400 Hz"), "{stderr}");
    assert!(stderr.contains("windows need 200 Hz"), "{stderr}");
    let c = &doc["pipeline"];
    assert!(c["windows_skipped_rate"].as_u64().unwrap() >= 10, "{doc}");
    assert_eq!(c["updates_accepted"], 0, "{doc}");
    assert!(!stderr.contains("cannot initialise"), "{stderr}");
    assert!(doc["resampler"].is_null(), "{doc}");
    assert!(doc["gyro_units_suspect"].is_null(), "{doc}");
    // Told the rate, serve resamples the stream onto the model's grid: every window runs.
    let (stdout, stderr, doc) =
        serve_capturing_stderr(&fast, &dir.join("fast_resampled.json"), &["--imu-rate-hz", "400", "--inline"]);
    assert!(stderr.contains("the 400 Hz stream is low-passed at 90 Hz"), "{stderr}");
    assert!(!stderr.contains("warning"), "{stderr}");
    let (c, r) = (&doc["pipeline"], &doc["resampler"]);
    assert_eq!(r["samples_in"], 4000, "{doc}");
    assert!(r["samples_out"].as_u64().unwrap().abs_diff(2000) <= 1, "{doc}");
    assert_eq!(c["windows_skipped_rate"], 0, "{doc}");
    assert!(c["windows"].as_u64().unwrap() >= 5, "{doc}");
    assert!(c["updates_accepted"].as_u64().unwrap() >= 10, "{doc}");
    assert_eq!(stdout.lines().count() as u64, doc["poses"].as_u64().unwrap());
    // Told to measure the rate, it finds 400 Hz and does the same, with every sample used.
    let (stdout, stderr, doc) =
        serve_capturing_stderr(&fast, &dir.join("fast_auto.json"), &["--imu-rate-hz", "auto", "--inline"]);
    assert!(stderr.contains("--imu-rate-hz auto: the IMU's timestamps give 400 Hz"), "{stderr}");
    assert!(stderr.contains("the 400 Hz stream is low-passed at 90 Hz"), "{stderr}");
    assert!(!stderr.contains("warning"), "{stderr}");
    assert_eq!(doc["resampler"]["samples_in"], 4000, "{doc}");
    assert_eq!(doc["pipeline"]["windows_skipped_rate"], 0, "{doc}");
    assert!(doc["pipeline"]["updates_accepted"].as_u64().unwrap() >= 10, "{doc}");
    assert_eq!(stdout.lines().count() as u64, doc["poses"].as_u64().unwrap());
    // On a 200 Hz stream it measures the model's rate and changes nothing: the same poses as
    // without the flag, every sample in.
    let at_model = dir.join("at_model");
    f32_sequence(&at_model, 1000);
    let (plain, _, plain_doc) = serve_capturing_stderr(&at_model, &dir.join("plain.json"), &["--inline"]);
    let (auto, stderr, auto_doc) =
        serve_capturing_stderr(&at_model, &dir.join("auto.json"), &["--inline", "--imu-rate-hz", "auto"]);
    assert!(stderr.contains("the 200 Hz stream is the model's rate: used as it comes"), "{stderr}");
    assert!(auto_doc["resampler"].is_null(), "{auto_doc}");
    assert_eq!(auto_doc["pipeline"]["samples_in"], 1000, "{auto_doc}");
    assert_eq!(auto, plain);
    assert_eq!(auto_doc["pipeline"], plain_doc["pipeline"]);
    // Stamped in microseconds, it measures 200 kHz, says what that means and resamples nothing.
    let in_us = dir.join("in_us");
    f32_sequence(&in_us, 1000);
    rewrite_imu(&in_us, |t, _| t / 1000);
    let (_, stderr, doc) = serve_capturing_stderr(&in_us, &dir.join("in_us.json"), &["--imu-rate-hz", "auto"]);
    assert!(stderr.contains("auto: 200000 Hz is faster than any IMU"), "{stderr}");
    assert!(stderr.contains("microseconds read as ns"), "{stderr}");
    assert!(doc["resampler"].is_null(), "{doc}");
    // A stream too short to measure says so.
    let short = dir.join("short");
    f32_sequence(&short, 100);
    let (stdout, stderr, _) = serve_capturing_stderr(&short, &dir.join("short.json"), &["--imu-rate-hz", "auto"]);
    assert!(stdout.is_empty(), "{stdout}");
    assert!(stderr.contains("the stream ended after 100 samples, before --imu-rate-hz auto had 128"), "{stderr}");
    // Told the wrong rate, it says what the timestamps give.
    let (_, stderr, _) =
        serve_capturing_stderr(&fast, &dir.join("fast_250.json"), &["--imu-rate-hz", "250", "--inline"]);
    assert!(stderr.contains("--imu-rate-hz 250 but the IMU's timestamps give 400 Hz"), "{stderr}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Online adaptation on a live stream: `serve --adapt-checkpoint --reference FIFO` with EuRoC's
/// first 20 s at 2x real time and the ground truth's velocity and yaw at 20 Hz as the reference
/// (a header line first), written into a FIFO by another thread once serve runs; with the
/// network inline and on the inference worker. Every reference line but the header is kept,
/// every window the network ran is labelled and handed to the adaptation thread, rounds run
/// (back to back here, and 3 more after the stream, `--adapt-final-rounds`); on the worker, every
/// applied result's window is captured and the initial adapter reaches the worker's model, and
/// with `--cpu` and `--record` the background threads stay off the reading CPU and the recording
/// holds the reference lines as written. The reference as a file at 200 Hz that goes on past the
/// stream, far more than the reader's channel and the feed hold, is read at the stream's pace and
/// handed over up to 10 s ahead of it, none of it dropped. A reference path that does not exist
/// is refused.
#[test]
fn pty_serve_adapts_online_from_a_reference_stream() {
    let (dir, seq) = euroc_20s_replayed("mosaic-pty-serve-adapt");
    let euroc = mosaic_runtime::sequence::Sequence::load(repo().join("data/eval/euroc_V1_01_easy"), None).unwrap();
    let gt = euroc.gt.unwrap();
    let reference_every = |rows: usize, step: usize| {
        let mut lines = String::from("t_ns,v_x_mps,v_y_mps,v_z_mps,yaw_rad\n");
        for g in gt.iter().take(rows).step_by(step) {
            let (v, yaw) = (g.v_w_mps, mosaic_runtime::geometry::yaw_of_quat(&g.q_wb));
            lines += &format!("{},{},{},{},{yaw}\n", g.t_ns, v[0], v[1], v[2]);
        }
        lines
    };
    // The last IMU sample served.
    let last_t_ns: i64 = {
        let imu = std::fs::read_to_string(seq.join("imu.csv")).unwrap();
        imu.lines().last().unwrap().split(',').next().unwrap().parse().unwrap()
    };
    for tag in ["inline", "worker", "file"] {
        let inline = tag == "inline";
        // The FIFO runs at 20 Hz over the stream's 20 s. The file at 200 Hz over 40 s: eight
        // times what the reader's channel holds and twice what the feed keeps, all of it there at
        // the start. It is read at the stream's pace, none of it dropped, and handed to the feed
        // up to 10 s ahead of the last sample; the rest waits.
        let reference = if tag == "file" { reference_every(8000, 1) } else { reference_every(4000, 10) };
        let refs = if tag == "file" {
            gt.iter().take(8000).filter(|g| g.t_ns <= last_t_ns + 10_000_000_000).count() as u64
        } else {
            reference.lines().count() as u64 - 1
        };
        let ref_path = dir.join(format!("reference_{tag}.fifo"));
        let writer = if tag == "file" {
            std::fs::write(&ref_path, &reference).unwrap();
            None
        } else {
            Some(reference_fifo(&ref_path, reference.clone()))
        };
        let (ckpt, stats) = (dir.join(format!("online_{tag}.ckpt")), dir.join(format!("stats_{tag}.json")));
        let mut extra = vec![
            "--adapt-checkpoint",
            ckpt.to_str().unwrap(),
            "--reference",
            ref_path.to_str().unwrap(),
            "--adapt-round-interval-s",
            "0",
            "--adapt-final-rounds",
            "3",
            "--stats-json",
            stats.to_str().unwrap(),
        ];
        // On the worker, pinned (`--cpu`) and recorded: the background threads off the reading
        // CPU, and the reference lines recorded beside the stream.
        let cpu = *mosaic_sched::allowed_cpus().last().unwrap();
        let (cpu_arg, rec) = (cpu.to_string(), dir.join("recorded_worker"));
        if inline {
            extra.push("--inline");
        } else if tag == "worker" {
            extra.extend(["--cpu", &cpu_arg, "--record", rec.to_str().unwrap()]);
        }
        let (_, poses) = serve_over_pty_at(&seq, "postcard", "2", &dir.join(format!("serve_{tag}.tum")), &extra);
        if let Some(w) = writer {
            w.join().unwrap();
        }
        assert!(poses.len() > 3000, "{tag}: {} poses", poses.len());
        let s: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&stats).unwrap()).unwrap();
        let a = &s["adaptation"];
        eprintln!("{tag}: {a}\n{}", s["worker"]);
        let n = |v: &serde_json::Value| v.as_u64().unwrap_or_else(|| panic!("{tag}: not a count: {v} in {a}"));
        if tag != "file" {
            assert_eq!(n(&a["reference_lines"]), refs + 1, "{tag}: {a}");
        }
        assert_eq!(n(&a["reference_lines_unparsed"]), 1, "{tag}: the header: {a}");
        assert_eq!(n(&a["feed"]["reference_accepted"]), refs, "{tag}: {a}");
        assert_eq!(n(&a["reference_dropped_channel_full"]), 0, "{tag}: {a}");
        assert_eq!(a["reference_waiting_ahead"], tag == "file", "{tag}: {a}");
        // The windows the network ran: all of them inline, those whose results were applied on
        // the worker (at 2x real time, every one).
        let windows = n(&s["pipeline"]["windows"]);
        let ran = if inline { windows } else { n(&s["worker"]["applied"]) };
        assert!(
            windows >= 10 && ran == windows && n(&a["feed"]["windows_seen"]) == ran,
            "{tag}: {windows} windows: {a}"
        );
        assert!(n(&a["feed"]["windows_queued"]) + 1 >= windows, "{tag}: {a}");
        // Rounds while the stream ran depend on how fast this machine trains; three follow it.
        assert!(n(&a["rounds"]) >= 3 && a["running"] == false, "{tag}: {a}");
        if tag == "worker" {
            // The initial adapter, and any kept during the stream, offered and swapped in.
            let (offered, swapped) = (n(&a["feed"]["theta_swaps"]), n(&s["worker"]["theta_swaps"]));
            assert!(offered >= 1 && (1..=offered).contains(&swapped), "{a}\n{}", s["worker"]);
            assert_eq!(n(&s["worker"]["theta_errors"]), 0, "{}", s["worker"]);
            background_threads_off_the_reading_cpu(&s["threads"], cpu);
            let recorded = std::fs::read_to_string(rec.join("reference.csv")).unwrap();
            assert_eq!(recorded, reference, "the recorded reference lines");
            let m: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(rec.join("meta.json")).unwrap()).unwrap();
            assert_eq!(m["reference"]["file"], "reference.csv", "{m}");
            assert_eq!(m["reference"]["from"].as_str(), ref_path.to_str(), "{m}");
            assert_eq!(s["record"]["samples"], 4000, "{}", s["record"]);
            assert_eq!(a["reference_record_failed"], false, "{a}");
            // The recording adapts offline, its windows labelled by the recorded reference.
            let ckpt = dir.join("offline_from_recording.ckpt");
            let out = mosaic()
                .args(["adapt", "--epochs", "2", "--seq", rec.to_str().unwrap(), "--out", ckpt.to_str().unwrap()])
                .output()
                .unwrap();
            let stdout = String::from_utf8_lossy(&out.stdout);
            assert!(out.status.success(), "{stdout}{}", String::from_utf8_lossy(&out.stderr));
            eprintln!("{stdout}");
            let report: serde_json::Value = serde_json::from_str(
                &std::fs::read_to_string(dir.join("offline_from_recording.ckpt.report.json")).unwrap(),
            )
            .unwrap();
            assert!(report["labels"][0].as_str().unwrap().ends_with("reference.csv"), "{report}");
            // Every window but the last, which ends after the last 20 Hz reference sample.
            assert!(n(&report["windows"]) + 1 >= windows, "{windows} windows: {stdout}");
            assert!(ckpt.exists());
        }
    }
    let out = mosaic()
        .args(["serve", "--inline", "--protocol", "postcard", "--port", "/dev/null"])
        .args(["--adapt-checkpoint", dir.join("x.ckpt").to_str().unwrap(), "--reference", "/nonexistent-reference.csv"])
        .arg("--record")
        .arg(dir.join("not_recorded"))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("nonexistent-reference.csv"), "{stderr}");
    // Refused before a recording was started.
    assert!(!dir.join("not_recorded").exists());
    // Online adaptation's settings are refused without it, not ignored: the anchors' by serve,
    // naming each one given, the rounds' by the parser, as are the anchors' with --no-anchors.
    for (given, says) in [
        (&["--no-anchors"][..], "--no-anchors is a setting of online adaptation"),
        (&["--anchor-every", "1"][..], "--anchor-every is a setting of online adaptation"),
        (
            &["--anchor-tolerance", "0.6", "--anchor-per-carrier"][..],
            "--anchor-tolerance, --anchor-per-carrier are settings of online adaptation",
        ),
        (&["--adapt-round-interval-s", "0"][..], "--adapt-checkpoint"),
        // The anchors' settings with no anchors would do nothing either.
        (&["--no-anchors", "--anchor-tolerance", "0.3"][..], "'--no-anchors' cannot be used with '--anchor-tolerance"),
        // Nor is a stdout setting without stdout, or a period of 0.
        (&["--no-stdout", "--every", "10"][..], "'--no-stdout' cannot be used with '--every"),
        (&["--every", "0"][..], "--every <EVERY>"),
        (&["--adapt-final-rounds", "3"][..], "--adapt-checkpoint"),
    ] {
        // (--exit-on-disconnect: were a setting let through, serve would fail on /dev/null at once
        // rather than wait for the port to come back.)
        let out = mosaic()
            .args(["serve", "--inline", "--protocol", "postcard", "--port", "/dev/null", "--exit-on-disconnect"])
            .args(given)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && stderr.contains(says), "{given:?}: {stderr}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Makes the FIFO `path` and starts its writer, as another process would be: it opens the FIFO
/// (blocking until serve's reader has it open too) and writes every line of `lines`.
fn reference_fifo(path: &Path, lines: String) -> std::thread::JoinHandle<()> {
    assert!(Command::new("mkfifo").arg(path).status().unwrap().success(), "mkfifo {}", path.display());
    let fifo = path.to_path_buf();
    std::thread::spawn(move || std::fs::write(&fifo, lines).unwrap())
}

/// With `--cpu`, the reading and worker threads run on that CPU and the background threads
/// (adaptation, reference reader, recorder) at nice 10 on the other CPUs the test may use (on the
/// same one where it may use only one).
fn background_threads_off_the_reading_cpu(threads: &serde_json::Value, cpu: usize) {
    let others: Vec<usize> = mosaic_sched::allowed_cpus().into_iter().filter(|&c| c != cpu).collect();
    let background = if others.is_empty() { vec![cpu] } else { others };
    for t in ["reader", "worker"] {
        assert_eq!(threads[t]["cpus"], serde_json::json!([cpu]), "{t}: {threads}");
    }
    for t in ["adapt", "reference", "record"] {
        assert_eq!(threads[t]["cpus"], serde_json::json!(background), "{t}: {threads}");
        if cfg!(target_os = "linux") {
            assert_eq!(threads[t]["policy"], "SCHED_OTHER nice 10", "{t}: {threads}");
        }
    }
}

/// A car that is already driving (comma2k19's first 20 s, `"init": "reference"`): `serve
/// --init-state` with the first ground-truth row gives the replay's trajectory bit for bit, the
/// first sample (at the state's own time) counted apart from bad input. With `first` the state
/// holds 1 ns before the first sample, which is then propagated. Without a state, serve waits
/// for its static initialisation. A state that is not
/// one is refused at start, naming what is wrong.
#[test]
fn pty_serve_starts_a_moving_car_from_a_given_state_as_replay_does() {
    let dir = std::env::temp_dir().join(format!("mosaic-pty-serve-init-{}", std::process::id()));
    let seq = dir.join("seq");
    let source = "comma2k19_example1";
    let meta = r#"{"name":"car_f32_20s","carrier":"vehicle","init":"reference","rate_hz":200,"gravity_mps2":9.81}"#;
    f32_sequence_of(&seq, source, 4000, meta);
    let gt = std::fs::read_to_string(repo().join("data/eval").join(source).join("gt.csv")).unwrap();
    let head: Vec<&str> = gt.lines().take(4001).collect();
    std::fs::write(seq.join("gt.csv"), head.join("\n") + "\n").unwrap();
    replay_into(&seq, &dir.join("replay"), &[]);
    let want = tum(&dir.join("replay/trajectory.tum"), false);
    assert!(want.len() > 3900, "replay produced {} poses", want.len());
    // gt.csv: t_ns, p (3), q w x y z (4), v (3); --init-state takes t, q, v, p.
    let f: Vec<&str> = head[1].split(',').collect();
    let state = [f[0], f[4], f[5], f[6], f[7], f[8], f[9], f[10], f[1], f[2], f[3]].join(",");
    let vehicle = ["--carrier", "vehicle"];
    let stats = dir.join("stats.json");
    let extra = [&vehicle[..], &["--init-state", &state, "--stats-json", stats.to_str().unwrap()]].concat();
    let (_, got) = serve_over_pty(&seq, "postcard", &dir.join("serve.tum"), &extra);
    assert_eq!(got, want, "serve --init-state and replay of the moving car differ");
    let s: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&stats).unwrap()).unwrap();
    let c = &s["pipeline"];
    assert_eq!(
        (c["dropped_before_initial_state"].as_u64(), c["dropped_time_not_advancing"].as_u64()),
        (Some(1), Some(0)),
        "{c}"
    );

    // `first` is the state 1 ns before the first sample: one pose more (the first sample is
    // propagated), and the run given that time explicitly, byte for byte. It is not near the
    // replay's trajectory on this car: the network's short reads make the filter restart after 8
    // updates over the gate in one of them and not in the other (measured: 15 windows against 13,
    // 17 m apart at the median).
    let before = (f[0].parse::<i64>().unwrap() - 1).to_string();
    let run = |t: &str, name: &str| {
        let s = state.replacen(f[0], t, 1);
        serve_over_pty(&seq, "postcard", &dir.join(name), &[&vehicle[..], &["--init-state", &s]].concat()).1
    };
    let got_first = run("first", "first.tum");
    assert_eq!(got_first.len(), want.len() + 1, "`first`: the first sample is propagated");
    assert_eq!(got_first, run(&before, "before.tum"), "`first` is not the state 1 ns before the first sample");
    // Recorded, the state `first` resolved to goes into meta.json, and the replay of the
    // recording starts from it: serve's trajectory bit for bit.
    let rec = dir.join("recorded");
    let first = state.replacen(f[0], "first", 1);
    let args = [&vehicle[..], &["--init-state", &first, "--record", rec.to_str().unwrap()]].concat();
    let (_, served) = serve_over_pty(&seq, "postcard", &dir.join("recorded.tum"), &args);
    assert_eq!(served, got_first);
    let m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(rec.join("meta.json")).unwrap()).unwrap();
    assert_eq!((m["init"].as_str(), m["initial_state"]["t_ns"].as_i64()), (Some("given"), before.parse().ok()), "{m}");
    replay_into(&rec, &dir.join("replay_recorded"), &[]);
    assert_eq!(tum(&dir.join("replay_recorded/trajectory.tum"), false), served, "replay of the recording");
    let (_, waited) = serve_over_pty(&seq, "postcard", &dir.join("waited.tum"), &vehicle);
    assert!(waited.len() < want.len(), "{} poses without the state, {} with", waited.len(), want.len());

    for (bad, says) in [
        (state.replacen(&format!(",{}", f[4]), ",0", 1).replacen(&format!(",{}", f[5]), ",0", 1), "norm"),
        ([f[0], f[4], f[5]].join(","), "3 values"),
        (state.replacen(f[0], "soon", 1), "T_NS `soon`"),
        (state.replacen(&format!(",{}", f[8]), ",NaN", 1), "non-finite"),
    ] {
        let out = mosaic()
            .args(["serve", "--protocol", "postcard", "--port", "/dev/null", "--init-state", &bad])
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && stderr.contains(says), "--init-state {bad}: {stderr}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// `serve --record`: the stream as it came, written as a sequence. Replayed, it gives serve's
/// trajectory bit for bit (the network inline; a 200 Hz stream, and a 400 Hz one that both
/// resample), and its rows are the served sequence's values (bad samples are kept as they came: `serve_record`'s unit test). A folder
/// that holds a recording already is refused.
#[test]
fn pty_serve_records_a_stream_that_replays_to_its_trajectory() {
    let (dir, seq) = euroc_20s_replayed("mosaic-pty-serve-record");
    let rec = dir.join("recorded");
    let stats = dir.join("stats.json");
    let extra = ["--record", rec.to_str().unwrap(), "--stats-json", stats.to_str().unwrap()];
    let (_, served) = serve_over_pty(&seq, "postcard", &dir.join("serve.tum"), &extra);
    assert!(served.len() > 3000, "{} poses", served.len());
    let s: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&stats).unwrap()).unwrap();
    let (c, r) = (&s["pipeline"], &s["record"]);
    assert_eq!(c["samples_in"], 4000, "{c}");
    assert_eq!((r["samples"].as_u64(), r["dropped_full"].as_u64()), (Some(4000), Some(0)), "{r}");
    assert!(r["error"].is_null(), "{r}");
    // The rows: the served values.
    let parse = |path: &Path| -> Vec<Vec<f64>> {
        std::fs::read_to_string(path)
            .unwrap()
            .lines()
            .skip(1)
            .map(|l| l.split(',').map(|x| x.parse().unwrap()).collect())
            .collect()
    };
    let (sent, recorded) = (parse(&seq.join("imu.csv")), parse(&rec.join("imu.csv")));
    assert_eq!(sent.len(), recorded.len());
    for (k, (a, b)) in sent.iter().zip(&recorded).enumerate() {
        assert_eq!(a, b, "row {k}");
    }
    let m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(rec.join("meta.json")).unwrap()).unwrap();
    assert_eq!(
        (m["carrier"].as_str(), m["init"].as_str(), m["rate_hz"].as_f64()),
        (Some("drone"), Some("static"), Some(200.0)),
        "{m}"
    );
    replay_into(&rec, &dir.join("replay_recorded"), &[]);
    assert_eq!(tum(&dir.join("replay_recorded/trajectory.tum"), false), served, "replay of the recording");
    // The same 20 s as a 400 Hz IMU served with --imu-rate-hz 400: recorded at 400 Hz (before
    // the resampling), and replay, which resamples it the same way, gives serve's trajectory.
    let fast = dir.join("fast");
    f32_sequence_at_400_hz(&fast);
    let rec_fast = dir.join("recorded_fast");
    let extra = ["--imu-rate-hz", "400", "--record", rec_fast.to_str().unwrap()];
    let (_, served_fast) = serve_over_pty(&fast, "postcard", &dir.join("serve_fast.tum"), &extra);
    assert!(served_fast.len() > 1500, "{} poses", served_fast.len());
    assert_eq!(parse(&rec_fast.join("imu.csv")), parse(&fast.join("imu.csv")), "the 400 Hz rows");
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(rec_fast.join("meta.json")).unwrap()).unwrap();
    assert_eq!(m["rate_hz"].as_f64(), Some(400.0), "{m}");
    replay_into(&rec_fast, &dir.join("replay_fast"), &[]);
    assert_eq!(tum(&dir.join("replay_fast/trajectory.tum"), false), served_fast, "replay of the 400 Hz recording");
    // A second recording into the same folder would overwrite the first: refused at start.
    let out = mosaic()
        .args(["serve", "--protocol", "postcard", "--port", "/dev/null", "--record"])
        .arg(&rec)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("holds a recording already"), "{stderr}");
    // Without ground truth or a recorded reference there is nothing to adapt on: refused by name.
    let out = mosaic()
        .args(["adapt", "--seq", rec.to_str().unwrap(), "--out", dir.join("x.ckpt").to_str().unwrap()])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("reference.csv"), "{stderr}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Bad input over the wire (`mosaic emulate --faults`): lost, corrupt, stale and NaN frames in
/// EuRoC's first 20 s are each counted by serve where the README's bad-input policy says, one
/// for one, and the filter runs through them: every pose finite, and within 2 m of the clean
/// run's at the end. Frames stamped far ahead and readings beyond any IMU's range are dropped
/// alone, and nothing restarts.
#[test]
fn pty_serve_counts_every_fault_injected_on_the_wire() {
    let (dir, seq) = euroc_20s_replayed("mosaic-pty-serve-faults");
    // No stale frame right after a NaN one within the 4,000 frames: the pipeline does not take a
    // dropped NaN sample's time, so a stale frame repeating it would advance (stale@131 and
    // nan@97 meet at frame 2619).
    let (drop, corrupt, stale, nan) = (211u64, 173u64, 139u64, 97u64);
    // The emulator's rule: every N-th frame, the first kind that hits it.
    let (mut n_drop, mut n_corrupt, mut n_stale, mut n_nan, mut gaps) = (0u64, 0u64, 0u64, 0u64, 0u64);
    let mut lost_before = false;
    for k in 0..4000u64 {
        let hit = |n: u64| (k + 1) % n == 0;
        let lost = hit(drop) || hit(corrupt);
        if hit(drop) {
            n_drop += 1;
        } else if hit(corrupt) {
            n_corrupt += 1;
        } else if hit(stale) {
            n_stale += 1;
        } else if hit(nan) {
            n_nan += 1;
        }
        gaps += u64::from(lost && !lost_before);
        lost_before = lost;
    }
    let (stats, clean_stats) = (dir.join("stats.json"), dir.join("clean.json"));
    let faults = format!("drop@{drop},corrupt@{corrupt},stale@{stale},nan@{nan}");
    let (emu, pty) = emulate_with(&seq, "postcard", "0", &["--faults", &faults], Stdio::piped());
    let serve = mosaic()
        .args(["serve", "--exit-on-disconnect", "--quiet", "--inline", "--protocol", "postcard", "--port", &pty])
        .args(["--tum", dir.join("faults.tum").to_str().unwrap(), "--stats-json", stats.to_str().unwrap()])
        .output()
        .unwrap();
    let emu_out = emu.wait_with_output().unwrap();
    assert!(serve.status.success(), "serve: {}", String::from_utf8_lossy(&serve.stderr));
    let emu_err = String::from_utf8_lossy(&emu_out.stderr);
    let said = format!("faults injected: drop {n_drop}, corrupt {n_corrupt}, stale {n_stale}, nan {n_nan}");
    assert!(emu_err.contains(&said), "{said} not in:\n{emu_err}");
    let doc: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&stats).unwrap()).unwrap();
    let (c, src) = (&doc["pipeline"], &doc["source"]);
    let n = |v: &serde_json::Value| v.as_u64().unwrap_or_else(|| panic!("not a count: {v}"));
    assert_eq!(n(&src["corrupt_frames"]), n_corrupt, "{src}");
    assert_eq!((n(&src["dropped_frames"]), n(&src["seq_gaps"])), (n_drop + n_corrupt, gaps), "{src}");
    assert_eq!(n(&src["non_finite"]), n_nan, "{src}");
    assert_eq!(n(&c["samples_in"]), 4000 - n_drop - n_corrupt, "{c}");
    assert_eq!((n(&c["dropped_non_finite"]), n(&c["dropped_time_not_advancing"])), (n_nan, n_stale), "{c}");
    let dropped = n(&c["dropped_non_finite"]) + n(&c["dropped_time_not_advancing"]);
    assert!(n(&c["samples_used"]) + dropped <= n(&c["samples_in"]), "{c}");
    let faulty = tum(&dir.join("faults.tum"), false);
    let (_, clean) =
        serve_over_pty(&seq, "postcard", &dir.join("clean.tum"), &["--stats-json", clean_stats.to_str().unwrap()]);
    let clean_doc: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&clean_stats).unwrap()).unwrap();
    let last = |rows: &[String]| -> [f64; 3] {
        let f: Vec<f64> = rows.last().unwrap().split(' ').skip(1).take(3).map(|x| x.parse().unwrap()).collect();
        [f[0], f[1], f[2]]
    };
    for row in &faulty {
        assert!(row.split(' ').all(|x| x.parse::<f64>().is_ok_and(f64::is_finite)), "{row}");
    }
    let (a, b) = (last(&faulty), last(&clean));
    let d = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt();
    eprintln!("final position {d} m from the clean run's; {} poses against {}", faulty.len(), clean.len());
    // Measured: 0.65 m (each lost or dropped sample shifts the windows after it); IMU-only dead
    // reckoning drifts tens of metres in these 20 s.
    assert!(d < 2.0, "final position {d} m from the clean run's");

    // Every 900th frame stamped 1000 s ahead (frames 899, 1799, 2699, 3599): each is held until
    // the next frame, which comes between the last one taken and it, and dropped. Every 700th
    // frame (699 to 3499) reads 5000 m/s^2: dropped.
    let ahead_stats = dir.join("ahead.json");
    let (emu, pty) = emulate_with(&seq, "postcard", "0", &["--faults", "ahead@900,spike@700"], Stdio::piped());
    let serve = mosaic()
        .args(["serve", "--exit-on-disconnect", "--quiet", "--inline", "--protocol", "postcard", "--port", &pty])
        .args(["--tum", dir.join("ahead.tum").to_str().unwrap(), "--stats-json", ahead_stats.to_str().unwrap()])
        .output()
        .unwrap();
    let emu_err = String::from_utf8_lossy(&emu.wait_with_output().unwrap().stderr).into_owned();
    let serve_err = String::from_utf8_lossy(&serve.stderr);
    assert!(serve.status.success(), "serve: {serve_err}");
    assert!(emu_err.contains("nan 0, ahead 4, spike 5"), "{emu_err}");
    assert_eq!(serve_err.matches("warning: a frame stamped more than 50 ms ahead").count(), 1, "{serve_err}");
    let doc: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&ahead_stats).unwrap()).unwrap();
    let c = &doc["pipeline"];
    assert_eq!(
        (n(&c["samples_in"]), n(&c["dropped_stamped_ahead"]), n(&c["dropped_out_of_range"])),
        (4000, 4, 5),
        "{c}"
    );
    assert_eq!(n(&c["samples_used"]), n(&clean_doc["pipeline"]["samples_used"]) - 9, "{c}");
    // Nothing restarts, and every window the samples make gives its updates.
    let restarts = ["clock_jumps", "gaps", "dropped_after_gap", "dropped_time_not_advancing", "filter_restarts"];
    assert!(restarts.iter().all(|k| n(&c[*k]) == 0), "{c}");
    assert_eq!(n(&c["windows"]), (n(&c["samples_used"]) - 500) / 250 + 1, "{c}");
    assert_eq!(n(&c["updates_accepted"]), 2 * n(&c["windows"]), "{c}");
    let ahead = tum(&dir.join("ahead.tum"), false);
    for row in &ahead {
        assert!(row.split(' ').all(|x| x.parse::<f64>().is_ok_and(f64::is_finite)), "{row}");
    }
    // The poses go on to the last frame, on its time base.
    assert_eq!(ahead.last().unwrap().split(' ').next(), clean.last().unwrap().split(' ').next());
    let (a, b) = (last(&ahead), last(&clean));
    let d = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt();
    eprintln!("with frames stamped ahead: final position {d} m from the clean run's");
    // Measured: 0.13 m (2.10 m when each frame stamped ahead made a gap and a clock jump).
    assert!(d < 0.5, "with frames stamped ahead: final position {d} m from the clean run's");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Online adaptation on a vehicle the base model was not trained on: comma2k19's first 30 s
/// served as the car it is (started from its state, `--init-state`), the ground truth's velocity
/// and yaw at 20 Hz as the reference over a FIFO, without the source anchors (`--no-anchors`: their
/// guard refuses most rounds this far from the base's domains) and 60 rounds after the stream.
/// The checkpoint it writes, applied to the held-out second 30 s (`mosaic replay --adapter`),
/// more than halves the base model's ATE there.
#[test]
fn pty_serve_adapts_online_to_a_car_it_was_not_trained_on() {
    let dir = std::env::temp_dir().join(format!("mosaic-pty-serve-car-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let rows =
        std::fs::read_to_string(repo().join("data/eval/comma2k19_example1/imu.csv")).unwrap().lines().count() - 1;
    let (first, second) = (dir.join("first"), dir.join("second"));
    common::drive_recording(&first, 0..rows / 2, false);
    common::drive_recording(&second, rows / 2..rows, true);
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(first.join("meta.json")).unwrap()).unwrap();
    let s = &meta["initial_state"];
    let mut init = vec![s["t_ns"].to_string()];
    for (k, n) in [("q_wb_wxyz", 4), ("v_w_mps", 3), ("p_w_m", 3)] {
        init.extend((0..n).map(|i| s[k][i].to_string()));
    }
    let init = init.join(",");
    let fifo = dir.join("reference.fifo");
    let writer = reference_fifo(&fifo, std::fs::read_to_string(first.join("reference.csv")).unwrap());
    let (ckpt, stats) = (dir.join("car.ckpt"), dir.join("stats.json"));
    let extra = [
        "--carrier",
        "vehicle",
        "--init-state",
        &init,
        "--adapt-checkpoint",
        ckpt.to_str().unwrap(),
        "--reference",
        fifo.to_str().unwrap(),
        "--adapt-round-interval-s",
        "0",
        "--adapt-final-rounds",
        "60",
        "--no-anchors",
        "--stats-json",
        stats.to_str().unwrap(),
    ];
    let (_, poses) = serve_over_pty_at(&first, "postcard", "4", &dir.join("serve.tum"), &extra);
    writer.join().unwrap();
    assert!(poses.len() > 5000, "{} poses", poses.len());
    let st: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&stats).unwrap()).unwrap();
    let a = &st["adaptation"];
    let n = |v: &serde_json::Value| v.as_u64().unwrap_or_else(|| panic!("not a count: {v} in {a}"));
    assert!(n(&a["windows_ingested"]) >= 15 && n(&a["rounds"]) >= 60 && n(&a["rounds_kept"]) >= 1, "{a}");
    assert!(ckpt.is_file(), "{a}");
    replay_into(&second, &dir.join("base"), &[]);
    replay_into(&second, &dir.join("adapted"), &["--adapter", ckpt.to_str().unwrap()]);
    let ate = |d: &str| -> f64 {
        let m: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join(d).join("metrics.json")).unwrap()).unwrap();
        m["ate_m"].as_f64().unwrap()
    };
    let (base, adapted) = (ate("base"), ate("adapted"));
    eprintln!("second half: ATE {base:.1} m with the base model, {adapted:.1} m adapted online ({a})");
    assert!(adapted < 0.5 * base, "ATE {base} -> {adapted} m");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Without `--exit-on-disconnect` serve runs until it is stopped. SIGINT in the middle of a stream,
/// and SIGTERM or SIGHUP while it waits for the port to come back, each end it as the end of the
/// stream does: exit 0, every pose in the TUM file and on stdout, the recording's `imu.csv` and
/// `meta.json` complete, and `--stats-json` written, all agreeing on the counts. (Killed by the
/// signal's default action instead, serve would write no statistics and lose the buffered tails
/// of the TUM file and the recording.) A looping emulator stopped by SIGINT prints its counts.
#[test]
fn pty_serve_stopped_by_a_signal_completes_its_outputs() {
    let (dir, seq) = euroc_20s("mosaic-pty-serve-stop");
    // SIGINT once 200 poses are out of a stream played in real time; SIGTERM, and SIGHUP (the
    // terminal went away), once serve has read a stream played as fast as it goes and is
    // reconnecting.
    for (signal, speed) in [("INT", "1"), ("TERM", "0"), ("HUP", "0")] {
        // The real-time stream loops: the emulator, too, ends only when it is stopped.
        let looping: &[&str] = if signal == "INT" { &["--loop"] } else { &[] };
        let (mut emu, pty) = emulate_with(&seq, "postcard", speed, looping, Stdio::piped());
        let (tum_path, stats, rec) =
            (dir.join(format!("{signal}.tum")), dir.join(format!("{signal}.json")), dir.join(format!("rec_{signal}")));
        let mut serve = mosaic()
            .args(["serve", "--inline", "--protocol", "postcard", "--carrier", "drone", "--port", &pty, "--tum"])
            .arg(&tum_path)
            .arg("--stats-json")
            .arg(&stats)
            .arg("--record")
            .arg(&rec)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let mut out = ChildLines::of(&mut serve);
        let ready =
            |o: &ChildLines, line: &str| if signal == "INT" { o.stdout >= 200 } else { line.contains("reconnecting") };
        if !out.until(120, ready) {
            let _ = serve.kill();
            panic!("SIG{signal}: serve gave no sign of being ready for the signal: {}", out.stderr);
        }
        let status = stop_with(&mut serve, &mut out, signal, &format!("SIG{signal}"));
        let (poses_out, stderr) = (out.stdout, out.stderr);
        assert!(status.success(), "SIG{signal}: serve ended with {status}: {stderr}");
        let emulated = if signal == "INT" {
            // Stopped by SIGINT as well, the emulator prints its counts and exits 0.
            assert!(Command::new("kill").args(["-INT", &emu.id().to_string()]).status().unwrap().success());
            let status = wait_or_kill(&mut emu, 30).unwrap_or_else(|| panic!("emulate went on for 30 s after SIGINT"));
            let mut text = String::new();
            std::io::Read::read_to_string(&mut emu.stderr.take().unwrap(), &mut text).unwrap();
            assert!(status.success(), "emulate ended with {status}: {text}");
            let sent = text.split("stopped by SIGINT: ").nth(1).and_then(|t| t.split(' ').next());
            Some(sent.unwrap_or_else(|| panic!("emulate's counts: {text}")).parse::<u64>().unwrap())
        } else {
            let _ = emu.kill();
            let _ = emu.wait();
            None
        };
        assert!(stderr.contains(&format!("SIG{signal}: stopping")), "SIG{signal}: {stderr}");
        let doc: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&stats).unwrap()).unwrap();
        let poses = doc["poses"].as_u64().unwrap() as usize;
        assert_eq!(tum(&tum_path, false).len(), poses, "SIG{signal}: TUM rows against {doc}");
        assert_eq!(poses_out, poses, "SIG{signal}: JSON poses on stdout against {doc}");
        let samples = doc["pipeline"]["samples_in"].as_u64().unwrap();
        assert_eq!(doc["source"]["samples"].as_u64(), Some(samples), "SIG{signal}: {doc}");
        assert_eq!(doc["record"]["samples"].as_u64(), Some(samples), "SIG{signal}: {doc}");
        let m: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(rec.join("meta.json")).unwrap()).unwrap();
        assert_eq!(m["samples"].as_u64(), Some(samples), "SIG{signal}: the recording's meta.json {m}");
        let rows = std::fs::read_to_string(rec.join("imu.csv")).unwrap().lines().count() as u64 - 1;
        assert_eq!(rows, samples, "SIG{signal}: rows of the recording's imu.csv");
        if signal == "INT" {
            // Stopped in the middle: 200 poses take about 3 s of the stream's 20 s.
            assert!(samples > 200 && samples < 4000, "SIG{signal}: {samples} samples");
            let sent = emulated.unwrap();
            assert!(sent >= samples, "emulate sent {sent} frames, serve read {samples}");
        } else {
            // The whole stream was read before the port went away.
            assert_eq!(samples, 4000, "SIG{signal}: {doc}");
            assert!(stderr.contains("reconnecting"), "{stderr}");
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A stop before the port ever opened (a service stopped before its IMU was plugged in) ends
/// serve as a stop while reconnecting does: exit status 0, the TUM file with its header and no
/// pose, `--stats-json` with zero counts, the recording's `meta.json` with no sample.
#[test]
fn pty_serve_stopped_before_its_port_opens_exits_cleanly() {
    let dir = fresh_dir("mosaic-pty-serve-never-opened");
    let (port, tum_path, stats, rec) =
        (dir.join("not-plugged-in"), dir.join("a.tum"), dir.join("a.json"), dir.join("rec"));
    for signal in ["TERM", "INT"] {
        let outputs = [("--tum", tum_path.clone()), ("--stats-json", stats.clone()), ("--record", rec.clone())];
        let (mut serve, mut out) = serve_unplugged(&port, &outputs, Some(&format!("SIG{signal}")));
        let status = stop_with(&mut serve, &mut out, signal, &format!("SIG{signal}"));
        let stderr = &out.stderr;
        assert!(status.success(), "SIG{signal}: serve ended with {status}: {stderr}");
        assert!(stderr.contains("opened: nothing was served"), "SIG{signal}: {stderr}");
        assert!(!stderr.contains("stopping as at the end of the stream"), "SIG{signal}: said twice: {stderr}");
        assert_eq!(out.stdout, 0, "SIG{signal}: no JSON pose");
        let text = std::fs::read_to_string(&tum_path).unwrap();
        assert!(text.starts_with("# timestamp_s") && tum(&tum_path, false).is_empty(), "SIG{signal}: {text}");
        let doc: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&stats).unwrap()).unwrap();
        assert_eq!(doc["poses"].as_u64(), Some(0), "{doc}");
        assert_eq!(doc["pipeline"]["samples_in"].as_u64(), Some(0), "{doc}");
        assert_eq!(doc["source"]["samples"].as_u64(), Some(0), "{doc}");
        let m: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(rec.join("meta.json")).unwrap()).unwrap();
        assert_eq!(m["samples"].as_u64(), Some(0), "SIG{signal}: the recording's meta.json {m}");
        for f in [&tum_path, &stats] {
            std::fs::remove_file(f).unwrap();
        }
        std::fs::remove_dir_all(&rec).unwrap();
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Under a `Type=notify` systemd unit (`NOTIFY_SOCKET`, `WATCHDOG_USEC`), serve says it is ready
/// once its start is accepted, keeps the watchdog fed while it waits for a port that is not there
/// (that is not a hang), and says it is stopping; a watchdog that is another process's
/// (`WATCHDOG_PID`) gets no keep-alive.
#[test]
fn pty_serve_tells_systemd_it_is_ready_alive_and_stopping() {
    let dir = fresh_dir("mosaic-pty-serve-notify");
    let port = dir.join("not-plugged-in");
    for (watchdog_pid, what) in [(None, "its own watchdog"), (Some("1"), "another process's watchdog")] {
        let listener = NotifyListener::bind(dir.join("notify.sock"));
        let mut c = serve_unplugged_command(&port, &[]);
        c.env("NOTIFY_SOCKET", &listener.path).env("WATCHDOG_USEC", "1000000");
        match watchdog_pid {
            Some(pid) => c.env("WATCHDOG_PID", pid),
            None => c.env_remove("WATCHDOG_PID"),
        };
        let (mut serve, mut out) = spawn_unplugged(&mut c, Some(what));
        // Two and a half watchdog periods of waiting for the port.
        std::thread::sleep(std::time::Duration::from_millis(2500));
        let status = stop_with(&mut serve, &mut out, "TERM", what);
        assert!(status.success(), "{what}: {status}: {}", out.stderr);
        std::thread::sleep(std::time::Duration::from_millis(200));
        match watchdog_pid {
            None => {
                let keepalives = listener.check_run(1.0, what);
                assert!(keepalives >= 4, "{what}: {keepalives} keep-alives: {:?}", listener.messages());
            }
            Some(_) => {
                let texts: Vec<String> = listener.messages().into_iter().map(|(_, m)| m).collect();
                assert!(texts.first().is_some_and(|m| m.starts_with("READY=1")), "{what}: {texts:?}");
                assert!(texts.last().is_some_and(|m| m.starts_with("STOPPING=1")), "{what}: {texts:?}");
                assert!(!texts.iter().any(|m| m == "WATCHDOG=1"), "{what}: {texts:?}");
            }
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// An output path that cannot be written (under a file, here) stops serve at start, naming the
/// option, before it waits for the port: not once the IMU is plugged in (the TUM file), nor after
/// the whole run (the stats). A folder that does not exist yet is made, as `--record` makes its,
/// and a start refused for another reason leaves the outputs as they were: an earlier run's TUM
/// file, no file where there was none, no recording folder for a `--cpu` it may not use.
#[test]
fn pty_serve_refuses_an_output_it_cannot_write_at_start() {
    let dir = fresh_dir("mosaic-pty-serve-bad-output");
    let (a_file, port) = (dir.join("a-file"), dir.join("not-plugged-in"));
    std::fs::write(&a_file, "not a folder\n").unwrap();
    // Serve's stderr, once it has ended by itself with a failure.
    let refused = |args: &[(&str, std::path::PathBuf)], what: &str| {
        let (mut serve, mut out) = serve_unplugged(&port, args, None);
        let status = wait_or_kill(&mut serve, 60).unwrap_or_else(|| panic!("{what}: serve went on"));
        assert!(out.to_end(10) && !status.success(), "{what}: {status}: {}", out.stderr);
        out.stderr
    };
    for (option, file) in [("--tum", "a.tum"), ("--stats-json", "a.json")] {
        let stderr = refused(&[(option, a_file.join(file))], &format!("{option} under a file"));
        assert!(stderr.contains(option) && stderr.contains("a-file"), "{option}: {stderr}");
        assert!(!stderr.contains("retrying"), "{option}: serve got as far as the port: {stderr}");
    }
    // A start refused for another reason (a recording folder that holds one) leaves the TUM file
    // of an earlier run as it was.
    let (old_tum, old_rec) = (dir.join("old.tum"), dir.join("old-rec"));
    std::fs::create_dir_all(&old_rec).unwrap();
    std::fs::write(old_rec.join("imu.csv"), "t_ns\n").unwrap();
    std::fs::write(&old_tum, "an earlier run\n").unwrap();
    let stderr = refused(&[("--tum", old_tum.clone()), ("--record", old_rec.clone())], "--record of a recording");
    assert_eq!(std::fs::read_to_string(&old_tum).unwrap(), "an earlier run\n", "{stderr}");
    // Nor does it leave files where there were none.
    let (none_tum, none_stats) = (dir.join("none.tum"), dir.join("none.json"));
    let outputs = [("--tum", none_tum.clone()), ("--stats-json", none_stats.clone()), ("--record", old_rec)];
    let stderr = refused(&outputs, "--record of a recording, new outputs");
    assert!(!none_tum.exists() && !none_stats.exists(), "outputs left by a refused start: {stderr}");
    // A CPU the process may not use is refused before the recording folder is made.
    let new_rec = dir.join("new-rec");
    let stderr = refused(&[("--cpu", "4095".into()), ("--record", new_rec.clone())], "--cpu 4095");
    assert!(stderr.contains("--cpu 4095"), "{stderr}");
    assert!(!new_rec.exists(), "--cpu 4095: a recording folder was made for a refused start: {stderr}");
    // A start refused once the recording has begun (online adaptation cannot resume its
    // checkpoint) removes the recording again: a new folder is gone, one that was there is empty.
    let (checkpoint, reference) = (dir.join("corrupt.ckpt"), dir.join("reference.csv"));
    std::fs::write(&checkpoint, "not a checkpoint\n").unwrap();
    std::fs::write(&reference, "t_ns,v_x_mps,v_y_mps,v_z_mps,yaw_rad\n").unwrap();
    let empty_rec = dir.join("empty-rec");
    std::fs::create_dir_all(&empty_rec).unwrap();
    for rec in [new_rec.join("run"), empty_rec.clone()] {
        let outputs =
            [("--adapt-checkpoint", checkpoint.clone()), ("--reference", reference.clone()), ("--record", rec)];
        let stderr = refused(&outputs, "a corrupt checkpoint");
        assert!(stderr.contains("corrupt.ckpt"), "{stderr}");
    }
    assert!(!new_rec.exists(), "a corrupt checkpoint: the refused start left its recording folder");
    assert_eq!(std::fs::read_dir(&empty_rec).unwrap().count(), 0, "a corrupt checkpoint: files left in {empty_rec:?}");
    // The folder then takes the next start's recording, as a folder never used does.
    let outputs = [("--record", empty_rec.clone())];
    let (mut serve, mut out) = serve_unplugged(&port, &outputs, Some("--record after a refused start"));
    let status = stop_with(&mut serve, &mut out, "TERM", "--record after a refused start");
    assert!(status.success() && empty_rec.join("meta.json").is_file(), "{status}: {}", out.stderr);
    let new = dir.join("new/run");
    let outputs = [("--tum", new.join("a.tum")), ("--stats-json", new.join("a.json"))];
    let (mut serve, mut out) = serve_unplugged(&port, &outputs, Some("outputs in a new folder"));
    let status = stop_with(&mut serve, &mut out, "TERM", "outputs in a new folder");
    assert!(status.success(), "outputs in a new folder: {status}: {}", out.stderr);
    assert!(std::fs::read_to_string(new.join("a.tum")).unwrap().starts_with("# timestamp_s"));
    let doc: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(new.join("a.json")).unwrap()).unwrap();
    assert_eq!(doc["poses"].as_u64(), Some(0), "{doc}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The shell line of `docs/deploy/mosaic-serve.service`'s `ExecStart` as `/bin/sh` gets it
/// (continued lines joined, `$$` and `%%` unescaped as systemd does), with the unit's paths and
/// port replaced: `/var/lib/mosaic` by `state`, the binary, the models and the port by this
/// build's, and `--cpu 1 --fifo 50` (a second CPU, CAP_SYS_NICE) by `--cpu 0`.
fn unit_shell_line(state: &Path, port: &str) -> String {
    let unit = std::fs::read_to_string(repo().join("docs/deploy/mosaic-serve.service")).unwrap();
    let joined = unit.replace("\\\n", " ");
    let exec = joined.lines().find_map(|l| l.strip_prefix("ExecStart=")).expect("the unit has an ExecStart");
    let line =
        exec.strip_prefix("/bin/sh -c '").and_then(|l| l.strip_suffix('\'')).expect("ExecStart=/bin/sh -c '...'");
    let mut line = line.replace("%%", "%").replace("$$", "$");
    let models = repo().join("models");
    for (unit_value, here) in [
        ("/var/lib/mosaic", state.to_str().unwrap()),
        ("/opt/mosaic/bin/mosaic", env!("CARGO_BIN_EXE_mosaic")),
        ("/opt/mosaic/models", models.to_str().unwrap()),
        ("/dev/ttyTHS1", port),
        ("--cpu 1 --fifo 50", "--cpu 0"),
    ] {
        assert!(line.contains(unit_value), "the unit's ExecStart no longer has `{unit_value}`: {line}");
        line = line.replace(unit_value, here);
    }
    line
}

/// The systemd unit's command line serves a stream, and SIGTERM (`systemctl stop`) ends it with
/// status 0 and its run folder complete: the TUM file with every pose, the stats, the recording
/// of every sample. Started twice, it makes two run folders (a recording folder is never reused).
#[test]
fn pty_the_systemd_units_command_serves_and_stops_cleanly() {
    let (dir, seq) = euroc_20s("mosaic-pty-unit");
    let state = dir.join("state");
    std::fs::create_dir_all(&state).unwrap();
    let unit = std::fs::read_to_string(repo().join("docs/deploy/mosaic-serve.service")).unwrap();
    for setting in ["Type=notify", "NotifyAccess=main", "WatchdogSec="] {
        assert!(unit.lines().any(|l| l.starts_with(setting)), "the unit has no `{setting}`");
    }
    for start in 0..2 {
        // systemd's environment for the unit's notify protocol; the watchdog at 2 s instead of
        // the unit's WatchdogSec, so that the 5 s stream (at 4x) sees keep-alives.
        let listener = NotifyListener::bind(dir.join(format!("notify-{start}.sock")));
        let (mut emu, pty) = emulate_with(&seq, "xbus", "4", &[], Stdio::null());
        let mut serve = Command::new("/bin/sh")
            .arg("-c")
            .arg(unit_shell_line(&state, &pty))
            .env("MOSAIC_ORT_LIB", repo().join(".ort/libonnxruntime.so.1.32.0"))
            .env("NOTIFY_SOCKET", &listener.path)
            .env("WATCHDOG_USEC", "2000000")
            .env_remove("WATCHDOG_PID")
            .current_dir(&state)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let mut out = ChildLines::of(&mut serve);
        // The emulator ends after the stream: serve then waits for the port to come back.
        if !out.until(120, |_, line| line.contains("reconnecting")) {
            let _ = serve.kill();
            panic!("start {start}: the unit's serve did not read the stream to its end: {}", out.stderr);
        }
        let _ = emu.wait();
        // Reconnecting for longer than the watchdog: that is not a hang.
        std::thread::sleep(std::time::Duration::from_millis(2500));
        // `exec`: the shell's pid is serve's, as the unit's main process.
        let status = stop_with(&mut serve, &mut out, "TERM", &format!("start {start}"));
        assert!(status.success(), "start {start}: the unit's serve ended with {status}: {}", out.stderr);
        assert_eq!(out.stdout, 0, "--no-stdout");
        // A run folder per start; the run's clock is to the second, so the next start waits.
        let mut runs: Vec<_> = std::fs::read_dir(&state).unwrap().map(|e| e.unwrap().path()).collect();
        runs.sort();
        assert_eq!(runs.len(), start + 1, "run folders {runs:?}");
        let run = runs.last().unwrap();
        let doc: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(run.join("stats.json")).unwrap()).unwrap();
        let poses = doc["poses"].as_u64().unwrap() as usize;
        assert!(poses > 3000, "start {start}: {poses} poses: {doc}");
        assert_eq!(tum(&run.join("live.tum"), false).len(), poses, "start {start}: TUM rows against {doc}");
        let m: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(run.join("rec/meta.json")).unwrap()).unwrap();
        assert_eq!(m["samples"].as_u64(), Some(4000), "start {start}: the recording's meta.json {m}");
        // Ready, serving, reconnecting once the emulator ended, stopping; fed all along.
        let keepalives = listener.check_run(2.0, &format!("start {start}"));
        assert!(keepalives >= 3, "start {start}: {keepalives} keep-alives: {:?}", listener.messages());
        let texts: Vec<String> = listener.messages().into_iter().map(|(_, m)| m).collect();
        let at = |status: &str| texts.iter().position(|m| m.starts_with(status));
        let (serving, reconnecting) = (at("STATUS=serving"), at("STATUS=reconnecting"));
        assert!(serving.is_some() && serving < reconnecting, "start {start}: {texts:?}");
        // The live status for `systemctl status`, with the stream's counts.
        let live = texts.iter().find(|m| m.starts_with("STATUS=serving") && m.contains(" Hz, samples "));
        assert!(live.is_some(), "start {start}: no live status: {texts:?}");
        std::thread::sleep(std::time::Duration::from_millis(1100));
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// `--imu-rate-hz auto` measures the rate again after a reconnect: the port (a symlink, repointed
/// meanwhile) comes back as a 200 Hz IMU whose clock restarted, after 10 s of a 400 Hz one. Serve
/// resamples the first stream, measures 200 Hz on the second and takes it as it comes on its new
/// time base; every window has the model's span. The statistics keep the first stream's
/// resampler counts, and the recording's meta.json lists both rates. The recording, replayed,
/// resamples each stream from its own rate too, and gives the same windows.
#[test]
fn pty_serve_measures_the_rate_again_after_a_reconnect() {
    let (dir, slow) = euroc_20s("mosaic-pty-serve-rerate");
    let fast = dir.join("fast");
    // The same first 20 s stamped 2.5 ms apart: 10 s at 400 Hz from the first stream's start.
    f32_sequence_at_400_hz(&fast);
    let port = dir.join("imu");
    let point_at = |pty: &str| {
        let tmp = dir.join("imu.new");
        let _ = std::fs::remove_file(&tmp);
        std::os::unix::fs::symlink(pty, &tmp).unwrap();
        std::fs::rename(&tmp, &port).unwrap();
    };
    let (mut first, pty) = emulate(&fast, "postcard", "0");
    point_at(&pty);
    let (stats, rec) = (dir.join("stats.json"), dir.join("rec"));
    let mut serve = mosaic()
        .args(["serve", "--inline", "--no-stdout", "--protocol", "postcard", "--carrier", "drone"])
        .args(["--imu-rate-hz", "auto", "--port", port.to_str().unwrap(), "--stats-json", stats.to_str().unwrap()])
        .args(["--record", rec.to_str().unwrap()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut out = ChildLines::of(&mut serve);
    let reconnecting = |o: &ChildLines, _: &str| o.stderr.matches("reconnecting").count();
    let ok = out.until(120, |o, l| reconnecting(o, l) == 1);
    let _ = first.wait();
    if !ok {
        let _ = serve.kill();
        panic!("serve did not see the first stream end: {}", out.stderr);
    }
    let (mut second, pty) = emulate(&slow, "postcard", "0");
    point_at(&pty);
    let ok = out.until(120, |o, l| reconnecting(o, l) == 2);
    let _ = second.wait();
    assert!(Command::new("kill").args(["-TERM", &serve.id().to_string()]).status().unwrap().success());
    let ended = out.to_end(60);
    let status = serve.wait().unwrap();
    let stderr = &out.stderr;
    assert!(ok && ended && status.success(), "serve ({status}): {stderr}");
    let at_200 = stderr.find("auto: the IMU's timestamps give 200 Hz").unwrap_or_else(|| panic!("{stderr}"));
    let at_400 = stderr.find("auto: the IMU's timestamps give 400 Hz").unwrap_or_else(|| panic!("{stderr}"));
    assert!(at_400 < at_200, "{stderr}");
    assert!(stderr.contains("the 400 Hz stream is low-passed at 90 Hz"), "{stderr}");
    assert!(stderr.contains("the 200 Hz stream is the model's rate: used as it comes"), "{stderr}");
    let doc: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&stats).unwrap()).unwrap();
    let (c, r) = (&doc["pipeline"], &doc["resampler"]);
    // The resampler was the first stream's, replaced at the reconnect: its 4,000 samples are
    // still counted, with no clock jump of its own.
    assert_eq!((r["samples_in"].as_u64(), r["clock_jumps"].as_u64()), (Some(4000), Some(0)), "{r}");
    let grid = r["samples_out"].as_u64().unwrap();
    assert!(grid.abs_diff(2000) <= 2, "{r}");
    assert_eq!(c["samples_in"].as_u64(), Some(4000 + grid), "{c}");
    // The second stream's clock is behind the first's last sample: one new time base, of which
    // serve warns.
    assert_eq!(c["clock_jumps"], 1, "{c}");
    assert!(stderr.contains("warning: the IMU's clock jumped back (1 so far"), "{stderr}");
    let summed = format!("[serve] bad input: {} samples dropped (", c["dropped_time_not_advancing"]);
    assert!(stderr.contains(&summed) && stderr.contains("; 0 gaps, 1 clock jump (counters"), "{stderr}");
    assert_eq!(c["windows_skipped_rate"], 0, "{c}");
    // Windows come every 1.25 s once 2.5 s have filled the ring: at most 15 from the first 20 s,
    // so the second stream gave some too.
    assert!(c["windows"].as_u64().unwrap() >= 17, "{c}");
    // The recording holds both streams as they came, 200 then 400 Hz. Replayed, the second is
    // resampled from its own rate: the same windows, none skipped for its rate.
    let out = dir.join("replayed");
    let replay = mosaic()
        .args(["replay", "--seq", rec.to_str().unwrap(), "--out", out.to_str().unwrap(), "--carrier", "drone"])
        .output()
        .unwrap();
    let replay_err = String::from_utf8_lossy(&replay.stderr);
    assert!(replay.status.success(), "replay: {replay_err}");
    assert!(replay_err.contains("400.0 Hz from sample 0, 200.0 Hz from sample 4000"), "{replay_err}");
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(rec.join("meta.json")).unwrap()).unwrap();
    let rates = serde_json::json!([{"from_sample": 0, "rate_hz": 400.0}, {"from_sample": 4000, "rate_hz": 200.0}]);
    assert_eq!(meta["measured_rates"], rates, "{meta}");
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    let rc = &m["counters"];
    assert_eq!((rc["windows_skipped_rate"].as_u64(), rc["clock_jumps"].as_u64()), (Some(0), Some(1)), "{rc}");
    assert_eq!(rc["windows"], c["windows"], "replayed {rc}, served {c}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A stdout that closes (the process reading the poses went away) ends serve as the end of the
/// stream does, with its TUM file, recording and statistics complete, and then an error exit:
/// not a SIGPIPE that kills it with its files unfinished.
#[test]
fn pty_serve_whose_stdout_closes_ends_with_its_files_complete() {
    let (dir, seq) = euroc_20s("mosaic-pty-serve-stdout");
    let (mut emu, pty) = emulate(&seq, "postcard", "1");
    let (tum_path, stats, rec) = (dir.join("serve.tum"), dir.join("stats.json"), dir.join("rec"));
    let mut serve = mosaic()
        .args(["serve", "--inline", "--quiet", "--protocol", "postcard", "--carrier", "drone", "--port", &pty])
        .args(["--tum", tum_path.to_str().unwrap(), "--stats-json", stats.to_str().unwrap()])
        .args(["--record", rec.to_str().unwrap()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // The reader takes 100 poses and goes away.
    let mut lines = BufReader::new(serve.stdout.take().unwrap()).lines();
    for k in 0..100 {
        assert!(lines.next().is_some_and(|l| l.is_ok()), "pose {k} on stdout");
    }
    drop(lines);
    let status =
        wait_or_kill(&mut serve, 60).unwrap_or_else(|| panic!("serve went on for 60 s after its stdout closed"));
    let _ = emu.kill();
    let _ = emu.wait();
    let mut stderr = String::new();
    std::io::Read::read_to_string(&mut serve.stderr.take().unwrap(), &mut stderr).unwrap();
    assert_eq!(status.code(), Some(1), "{status}: {stderr}");
    assert!(stderr.contains("stopping as at the end of the stream"), "{stderr}");
    assert!(stderr.contains("writing the JSON poses to stdout"), "{stderr}");
    let doc: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&stats).unwrap()).unwrap();
    let poses = doc["poses"].as_u64().unwrap();
    assert!((100..3900).contains(&poses), "{doc}");
    assert_eq!(tum(&tum_path, false).len() as u64, poses, "TUM rows against {doc}");
    let samples = doc["pipeline"]["samples_in"].as_u64().unwrap();
    let m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(rec.join("meta.json")).unwrap()).unwrap();
    assert_eq!((m["samples"].as_u64(), doc["record"]["samples"].as_u64()), (Some(samples), Some(samples)), "{m}");

    // Stdout and stderr into one pipe that closes (`2>&1 | head`): the messages saying so cannot
    // be written either, and serve still ends the same way, without a panic (exit 101).
    let (mut emu, pty) = emulate(&seq, "postcard", "1");
    let (tum_path, stats) = (dir.join("both.tum"), dir.join("both.json"));
    let script = format!(
        "\"$MOSAIC\" serve --inline --protocol postcard --carrier drone --port {pty} --tum '{}' --stats-json '{}' \
         2>&1 | head -n 100 > /dev/null; echo ${{PIPESTATUS[0]}}",
        tum_path.display(),
        stats.display()
    );
    let out = Command::new("bash")
        .args(["-c", &script])
        .current_dir(repo())
        .env("MOSAIC", env!("CARGO_BIN_EXE_mosaic"))
        .env("MOSAIC_ORT_LIB", repo().join(".ort/libonnxruntime.so.1.32.0"))
        .env("RUST_BACKTRACE", "0")
        .output()
        .unwrap();
    let _ = emu.kill();
    let _ = emu.wait();
    assert_eq!(String::from_utf8_lossy(&out.stdout).trim(), "1", "serve's exit status with stderr closed too");
    let doc: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&stats).unwrap()).unwrap();
    assert_eq!(tum(&tum_path, false).len() as u64, doc["poses"].as_u64().unwrap(), "TUM rows against {doc}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The child's exit status once it ends within `limit_s`; otherwise it is killed and None.
fn wait_or_kill(child: &mut std::process::Child, limit_s: u64) -> Option<std::process::ExitStatus> {
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(limit_s);
    while std::time::Instant::now() < deadline {
        if let Some(status) = child.try_wait().unwrap() {
            return Some(status);
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let _ = child.kill();
    let _ = child.wait();
    None
}

/// Sends SIG`signal` to `serve` and waits for it to end: its exit status (killed, and the test
/// failed with `what` and its stderr, after 60 s).
fn stop_with(serve: &mut std::process::Child, out: &mut ChildLines, signal: &str, what: &str) -> ExitStatus {
    assert!(Command::new("kill").args([&format!("-{signal}"), &serve.id().to_string()]).status().unwrap().success());
    if !out.to_end(60) {
        let _ = serve.kill();
        panic!("{what}: serve did not end within 60 s of SIG{signal}: {}", out.stderr);
    }
    serve.wait().unwrap()
}

/// systemd's side of the notify protocol: a datagram socket that a serve given its path as
/// `NOTIFY_SOCKET` reports to, and the messages it got, each with its arrival (seconds since the
/// socket was bound).
struct NotifyListener {
    path: std::path::PathBuf,
    got: std::sync::Arc<std::sync::Mutex<Vec<(f64, String)>>>,
}

impl NotifyListener {
    fn bind(path: std::path::PathBuf) -> Self {
        let _ = std::fs::remove_file(&path);
        let socket = std::os::unix::net::UnixDatagram::bind(&path).unwrap();
        let got = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let (into, t0) = (std::sync::Arc::clone(&got), std::time::Instant::now());
        std::thread::spawn(move || {
            let mut buf = [0u8; 512];
            while let Ok(n) = socket.recv(&mut buf) {
                let message = String::from_utf8_lossy(&buf[..n]).into_owned();
                into.lock().unwrap().push((t0.elapsed().as_secs_f64(), message));
            }
        });
        Self { path, got }
    }

    fn messages(&self) -> Vec<(f64, String)> {
        self.got.lock().unwrap().clone()
    }

    /// The messages from `READY=1` to `STOPPING=1`, checked: one of each, in that order, with no
    /// two further apart than `watchdog_s` (systemd's watchdog would not have fired), and the
    /// number of keep-alives among them.
    fn check_run(&self, watchdog_s: f64, what: &str) -> usize {
        let got = self.messages();
        let texts: Vec<&str> = got.iter().map(|(_, m)| m.as_str()).collect();
        assert_eq!(texts.iter().filter(|m| m.starts_with("READY=1")).count(), 1, "{what}: {texts:?}");
        assert!(texts.first().is_some_and(|m| m.starts_with("READY=1\nSTATUS=waiting")), "{what}: {texts:?}");
        assert!(texts.last().is_some_and(|m| m.starts_with("STOPPING=1")), "{what}: {texts:?}");
        assert_eq!(texts.iter().filter(|m| m.starts_with("STOPPING=1")).count(), 1, "{what}: {texts:?}");
        let widest = got.windows(2).map(|w| w[1].0 - w[0].0).fold(0.0, f64::max);
        assert!(widest < watchdog_s, "{what}: {widest:.2} s between two messages: {got:?}");
        texts.iter().filter(|m| **m == "WATCHDOG=1").count()
    }
}

/// A child's stdout and stderr read line by line on threads (so that a full pipe never holds it
/// up): stdout's lines counted, stderr's kept.
struct ChildLines {
    rx: std::sync::mpsc::Receiver<(bool, String)>,
    readers: Vec<std::thread::JoinHandle<()>>,
    /// Lines read from stdout so far.
    stdout: usize,
    /// Stderr so far.
    stderr: String,
}

impl ChildLines {
    fn of(child: &mut std::process::Child) -> Self {
        let (tx, rx) = std::sync::mpsc::channel::<(bool, String)>();
        let pipes: [(bool, Box<dyn std::io::Read + Send>); 2] =
            [(true, Box::new(child.stdout.take().unwrap())), (false, Box::new(child.stderr.take().unwrap()))];
        let readers = pipes
            .into_iter()
            .map(|(is_stdout, pipe)| {
                let tx = tx.clone();
                std::thread::spawn(move || {
                    for line in BufReader::new(pipe).lines() {
                        let _ = tx.send((is_stdout, line.unwrap()));
                    }
                })
            })
            .collect();
        Self { rx, readers, stdout: 0, stderr: String::new() }
    }

    /// Takes one line read.
    fn take(&mut self, (is_stdout, line): &(bool, String)) {
        if *is_stdout {
            self.stdout += 1;
        } else {
            self.stderr.push_str(line);
            self.stderr.push('\n');
        }
    }

    /// Reads until `ready(self, the line just read)`; false if `limit_s` passed or both pipes
    /// closed first.
    fn until(&mut self, limit_s: u64, ready: impl Fn(&Self, &str) -> bool) -> bool {
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(limit_s);
        while let Ok(got) = self.rx.recv_timeout(deadline.saturating_duration_since(std::time::Instant::now())) {
            self.take(&got);
            if ready(self, &got.1) {
                return true;
            }
        }
        false
    }

    /// Reads until both pipes close (the child ended); false if `limit_s` passed first.
    fn to_end(&mut self, limit_s: u64) -> bool {
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(limit_s);
        loop {
            match self.rx.recv_timeout(deadline.saturating_duration_since(std::time::Instant::now())) {
                Ok(got) => self.take(&got),
                Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => break,
                Err(std::sync::mpsc::RecvTimeoutError::Timeout) => return false,
            }
        }
        self.readers.drain(..).for_each(|r| r.join().unwrap());
        true
    }
}
