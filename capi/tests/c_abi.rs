//! The C interface end to end: `tests/c/replay_csv.c` is compiled against `include/mosaic.h` and
//! linked with `libmosaic_edge.so` (built by cargo for the test's profile), streams EuRoC V1_01's
//! first 20 s through it and writes TUM lines; they must equal, character for character, those of
//! the same pipeline driven from Rust and those of `mosaic replay`, and its status must count
//! every sample. The same 4,000 samples stamped 2.5 ms apart (a 400 Hz IMU) must give, told the
//! rate, the replay's resampled trajectory, and untold, no window update. With the network on
//! its own thread it must apply every window and track the inline run. Opened with
//! `MosaicOptions`, an adapter and each filter flag must give `mosaic replay`'s trajectory with
//! `--adapter` and that flag, and change it. The C program also checks the error paths (a null
//! argument, a missing bundle, an unknown carrier, a negative rate, an unknown flag, a short status
//! buffer, and options that are null, of another header, without a carrier, with too many threads,
//! with a missing adapter or a file that is not one), and the Rust side checks `MosaicOptions`'
//! layout against the C compiler's.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

#[path = "../../runtime/tests/common/tum_distance.rs"]
mod tum_distance;

use std::path::{Path, PathBuf};
use std::process::Command;

const SAMPLES: usize = 4000;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The files cargo builds for the workspace's libraries and binaries in this test's profile:
/// `libmosaic_edge.so` (a test build of this crate alone makes its rlib only, so the shared library
/// is asked for as a C project's build would) and the `mosaic` binary, the replay to match. The
/// whole workspace is asked for so that the dependencies resolve with the features of a workspace
/// test run, whose builds are then reused rather than rebuilt with this crate's features alone.
fn built(name: &str, suffix: &str) -> PathBuf {
    static OUTPUT: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    let stdout = OUTPUT.get_or_init(|| {
        let mut cargo = Command::new(env!("CARGO"));
        cargo.args(["build", "--offline", "--locked", "--workspace", "--lib", "--bins", "--message-format=json"]);
        if !cfg!(debug_assertions) {
            cargo.arg("--release");
        }
        let out = cargo.current_dir(repo()).output().unwrap();
        assert!(out.status.success(), "cargo build --workspace:\n{}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8_lossy(&out.stdout).into_owned()
    });
    stdout
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|m| m["reason"] == "compiler-artifact" && m["target"]["name"] == name)
        .flat_map(|m| m["filenames"].as_array().cloned().unwrap_or_default())
        .filter_map(|f| f.as_str().map(PathBuf::from))
        .find(|f| f.to_string_lossy().ends_with(suffix))
        .unwrap_or_else(|| panic!("cargo named no {name} file ending in {suffix}"))
}

/// A sequence folder `dir` with EuRoC V1_01's first `n` samples, their times from the first
/// divided by `time_div` (2: the same motion from a 400 Hz IMU), and a meta.json for replay.
fn euroc_head(dir: &Path, n: usize, time_div: i64) -> PathBuf {
    head_of("euroc_V1_01_easy", "drone", dir, n, time_div)
}

/// [`euroc_head`] of the evaluation sequence `name`, for `carrier`.
fn head_of(name: &str, carrier: &str, dir: &Path, n: usize, time_div: i64) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let text = std::fs::read_to_string(repo().join("data/eval").join(name).join("imu.csv")).unwrap();
    let mut lines = text.lines();
    let mut out = vec![lines.next().unwrap().to_string()];
    let mut t0 = None;
    for row in lines.take(n) {
        let (t, rest) = row.split_once(',').unwrap();
        let t: i64 = t.parse().unwrap();
        let first = *t0.get_or_insert(t);
        out.push(format!("{},{rest}", first + (t - first) / time_div));
    }
    std::fs::write(dir.join("imu.csv"), out.join("\n") + "\n").unwrap();
    let meta = serde_json::json!({"name": "c_abi", "carrier": carrier, "init": "static"});
    std::fs::write(dir.join("meta.json"), meta.to_string()).unwrap();
    dir.join("imu.csv")
}

/// One pose as a line of `mosaic replay`'s trajectory.tum.
fn tum_line(pose: &mosaic_edge::MosaicPose) -> String {
    let (p, q) = (pose.p_w_m, pose.q_wb_wxyz);
    format!(
        "{:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9}",
        pose.t_ns as f64 * 1e-9,
        p[0],
        p[1],
        p[2],
        q[1],
        q[2],
        q[3],
        q[0]
    )
}

/// TUM lines of the pipeline driven from Rust.
fn rust_tum(csv: &Path) -> Vec<String> {
    let mut p =
        mosaic_edge::open(&mosaic_edge::Options::new(repo().join("models/mosaic-v1"), "drone")).expect("pipeline");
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
            lines.push(tum_line(&pose));
        }
    }
    lines
}

/// `source` (under `capi/tests/`) compiled by `compiler` to the standard `std` with warnings as
/// errors, against `capi/include`, with the linker arguments `link`, into `dir/exe`.
fn compile(compiler: &str, std: &str, source: &str, link: &[String], exe: &Path) {
    let out = Command::new(compiler)
        .args([std, "-Wall", "-Wextra", "-Werror", "-pedantic"])
        .arg("-I")
        .arg(repo().join("capi/include"))
        .arg(repo().join("capi/tests").join(source))
        .args(link)
        .arg("-o")
        .arg(exe)
        .output()
        .unwrap_or_else(|e| panic!("{compiler}: {e}"));
    assert!(out.status.success(), "{compiler} {source} {link:?}:\n{}", String::from_utf8_lossy(&out.stderr));
}

/// The linker arguments for the shared library cargo built.
fn link_built() -> Vec<String> {
    let lib_dir = built("mosaic_edge", ".so").parent().unwrap().to_path_buf();
    vec![format!("-L{}", lib_dir.display()), "-lmosaic_edge".into(), format!("-Wl,-rpath,{}", lib_dir.display())]
}

/// The C program, compiled with warnings as errors and linked with the shared library.
fn c_program(dir: &Path) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let exe = dir.join("replay_csv");
    compile("cc", "-std=c11", "c/replay_csv.c", &link_built(), &exe);
    // The header is C++ as well (its extern "C" block).
    let cxx = Command::new("c++")
        .args(["-std=c++17", "-fsyntax-only", "-Wall", "-Wextra", "-Werror", "-pedantic", "-x", "c++"])
        .arg(repo().join("capi/include/mosaic.h"))
        .output()
        .expect("c++");
    assert!(cxx.status.success(), "c++ failed on mosaic.h:\n{}", String::from_utf8_lossy(&cxx.stderr));
    exe
}

/// The C++ program `tests/cpp/replay_csv.cpp` (the C program through `mosaic.hpp`), compiled
/// as C++17 with warnings as errors and linked with the shared library.
fn cpp_program(dir: &Path) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let exe = dir.join("replay_csv_cpp");
    compile("c++", "-std=c++17", "cpp/replay_csv.cpp", &link_built(), &exe);
    exe
}

/// Runs the C program on `csv` with `extra` arguments (rate, flags, pacing): its status document
/// and TUM lines.
fn run_c(exe: &Path, csv: &Path, extra: &[&str]) -> (serde_json::Value, Vec<String>) {
    run_c_with(exe, &repo().join("models/mosaic-v1"), "drone", csv, extra)
}

/// [`run_c`] with the bundle `bundle` and the carrier `carrier`.
fn run_c_with(
    exe: &Path,
    bundle: &Path,
    carrier: &str,
    csv: &Path,
    extra: &[&str],
) -> (serde_json::Value, Vec<String>) {
    run_c_env(exe, bundle, carrier, csv, extra, &[]).0
}

/// [`run_c_with`] with environment variables; also gives the program's stderr.
fn run_c_env(
    exe: &Path,
    bundle: &Path,
    carrier: &str,
    csv: &Path,
    extra: &[&str],
    env: &[(&str, &Path)],
) -> ((serde_json::Value, Vec<String>), String) {
    let tag: String = extra.join("_").chars().map(|c| if c.is_ascii_alphanumeric() { c } else { '_' }).collect();
    let tum = csv.with_file_name(format!("c_{tag}.tum"));
    let mut cmd = Command::new(exe);
    cmd.current_dir(repo()).arg(bundle).arg(carrier).arg(csv).arg(&tum).args(extra);
    for (k, v) in env {
        cmd.env(k, v);
    }
    let run = cmd.output().unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "the C program failed ({}):\n{stderr}", run.status);
    // The C compiler's layout of MosaicOptions is the library's.
    let layout = format!(
        "MosaicOptions: size {}, adapter_path at {}",
        std::mem::size_of::<mosaic_edge::MosaicOptions>(),
        std::mem::offset_of!(mosaic_edge::MosaicOptions, adapter_path)
    );
    assert!(stderr.contains(&layout), "{layout} not in:\n{stderr}");
    let status: serde_json::Value = serde_json::from_str(String::from_utf8_lossy(&run.stdout).trim()).unwrap();
    same_window(&status, &stderr);
    let lines: Vec<String> = std::fs::read_to_string(&tum).unwrap().lines().map(str::to_string).collect();
    let rows = std::fs::read_to_string(csv).unwrap().lines().count() - 1;
    assert!(stderr.contains(&format!("{rows} samples, {} poses", lines.len())), "{stderr}");
    ((status, lines), stderr.into_owned())
}

/// `mosaic_pipeline_last_window`'s struct, as the C program prints it, is the status document's
/// `last_window` (the f32 values compared as f32, printed with 9 digits; the yaw to 1e-12 rad),
/// with its window count;
/// before the first window there is neither.
fn same_window(status: &serde_json::Value, stderr: &str) {
    let line = stderr.lines().find_map(|l| l.strip_prefix("last window: "));
    let w = &status["last_window"];
    let Some(line) = line else {
        assert!(w.is_null(), "the status has a window the C call did not give: {w}");
        return;
    };
    let f: Vec<&str> = line.split(' ').collect();
    let f32_of = |j: &serde_json::Value| j.as_f64().unwrap() as f32;
    assert_eq!(f[0].parse::<i64>().unwrap(), w["t_end_ns"].as_i64().unwrap(), "{line} / {w}");
    for k in 0..4 {
        assert_eq!(f[1 + k].parse::<f32>().unwrap(), f32_of(&w["weights"][k]), "weight {k}: {line} / {w}");
    }
    assert_eq!(f[5].parse::<f32>().unwrap(), f32_of(&w["mismatch"]), "{line} / {w}");
    // serde_json's default float parsing may miss the last bit.
    assert!((f[6].parse::<f64>().unwrap() - w["psi0_rad"].as_f64().unwrap()).abs() < 1e-12, "{line} / {w}");
    assert_eq!(f[7].parse::<u64>().unwrap(), status["counters"]["windows"].as_u64().unwrap(), "{line}");
}

/// The routing weights of the status's last window, and its mismatch: the weights sum to 1 and
/// the mismatch is 1 - the weight of carrier `c`.
fn routing(status: &serde_json::Value, c: usize) -> [f32; 4] {
    let w = &status["last_window"];
    let weights: Vec<f32> = (0..4).map(|k| w["weights"][k].as_f64().unwrap() as f32).collect();
    let sum: f32 = weights.iter().sum();
    assert!((sum - 1.0).abs() < 1e-4, "weights sum to {sum}: {w}");
    let mismatch = w["mismatch"].as_f64().unwrap() as f32;
    assert!((mismatch - (1.0 - weights[c])).abs() < 1e-6, "mismatch {mismatch} for carrier {c}: {w}");
    [weights[0], weights[1], weights[2], weights[3]]
}

/// Asserts that two trajectories' TUM lines are equal, naming the first that differs.
fn same_lines(a: &[String], b: &[String], what: &str) {
    if let Some(i) = (0..a.len().min(b.len())).find(|&i| a[i] != b[i]) {
        panic!("{what}: pose {i} differs:\n  {}\n  {}", a[i], b[i]);
    }
    assert_eq!(a.len(), b.len(), "{what}: pose count");
}

/// `mosaic replay`'s trajectory of the sequence folder `seq`, without its header.
fn replay_tum(seq: &Path) -> Vec<String> {
    replay_tum_with(seq, &[])
}

/// [`replay_tum`] with `extra` arguments (a model, an adapter, filter flags).
fn replay_tum_with(seq: &Path, extra: &[&str]) -> Vec<String> {
    let mosaic = built("mosaic", "/mosaic");
    let tag: String = extra.concat().chars().filter(char::is_ascii_alphanumeric).collect();
    let out = seq.join(format!("replay_{tag}"));
    let replay = Command::new(mosaic)
        .current_dir(repo())
        .args(["replay", "--seq"])
        .arg(seq)
        .arg("--out")
        .arg(&out)
        .args(extra)
        .output();
    let replay = replay.unwrap();
    assert!(replay.status.success(), "replay: {}", String::from_utf8_lossy(&replay.stderr));
    let text = std::fs::read_to_string(out.join("trajectory.tum")).unwrap();
    text.lines().filter(|l| !l.starts_with('#')).map(str::to_string).collect()
}

#[test]
fn c_program_streams_through_the_header_and_gets_the_replays_poses() {
    let dir = std::env::temp_dir().join(format!("mosaic-capi-{}", std::process::id()));
    let exe = c_program(&dir);
    let csv = euroc_head(&dir.join("at_200"), SAMPLES, 1);
    let (status, from_c) = run_c(&exe, &csv, &[]);
    assert_eq!(status["phase"], "running", "{status}");
    assert_eq!(status["counters"]["samples_in"], SAMPLES as u64, "{status}");
    assert!(status["counters"]["windows"].as_u64().unwrap() >= 10, "{status}");
    assert!(status["counters"]["updates_accepted"].as_u64().unwrap() >= 20, "{status}");
    assert!(status["init_problem"].is_null() && status["gyro_units_suspect"].is_null(), "{status}");
    assert!(status["resampler"].is_null(), "{status}");
    assert!(from_c.len() > SAMPLES * 3 / 4, "{} poses", from_c.len());
    // The last window ends within the stream, at most a stride (250 samples) before its end.
    routing(&status, 3);
    let t_end = status["last_window"]["t_end_ns"].as_f64().unwrap() * 1e-9;
    let t_last: f64 = from_c.last().unwrap().split(' ').next().unwrap().parse().unwrap();
    assert!(t_end <= t_last + 1e-9 && t_end > t_last - 1.26, "window end {t_end} s, stream end {t_last} s");
    same_lines(&from_c, &rust_tum(&csv), "the C interface's poses against the Rust side's");
    // The replay's pipeline (and so `serve --inline`'s), byte for byte.
    same_lines(&from_c, &replay_tum(csv.parent().unwrap()), "the C interface's poses against mosaic replay's");

    // A 400 Hz IMU: told its rate, the C interface resamples it as replay does.
    let csv = euroc_head(&dir.join("at_400"), SAMPLES, 2);
    let (status, resampled) = run_c(&exe, &csv, &["400"]);
    assert_eq!(status["resampler"]["samples_in"], SAMPLES as u64, "{status}");
    assert_eq!(status["counters"]["windows_skipped_rate"], 0, "{status}");
    assert!(status["counters"]["updates_accepted"].as_u64().unwrap() >= 10, "{status}");
    same_lines(&resampled, &replay_tum(csv.parent().unwrap()), "at 400 Hz, against mosaic replay's resampling");
    // Untold, its windows span half the model's time and give no update.
    let (status, _) = run_c(&exe, &csv, &[]);
    assert!(status["counters"]["windows_skipped_rate"].as_u64().unwrap() >= 5, "{status}");
    assert_eq!(status["counters"]["updates_accepted"], 0, "{status}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// With `MOSAIC_INFERENCE_THREAD` and the 200 Hz stream pushed at 4x real time (1.25 ms per
/// sample), every window goes to the inference thread and is applied (none dropped or stale),
/// with the inline run's windows, and the trajectory stays within centimetres of the inline one
/// (an update lands a few samples after its due sample), as `serve`'s worker does.
#[test]
fn c_program_on_the_inference_thread_applies_every_window_and_tracks_the_inline_run() {
    let dir = std::env::temp_dir().join(format!("mosaic-capi-worker-{}", std::process::id()));
    let exe = c_program(&dir);
    let csv = euroc_head(&dir.join("seq"), SAMPLES, 1);
    let (inline_status, inline) = run_c(&exe, &csv, &[]);
    let (status, threaded) = run_c(&exe, &csv, &["0", "1", "1250"]);
    let w = &status["inference_worker"];
    let windows = inline_status["counters"]["windows"].as_u64().unwrap();
    assert!(windows >= 10, "{inline_status}");
    assert_eq!(status["counters"]["windows"], windows, "{status}");
    assert_eq!(w["submitted"], windows, "{w}");
    assert_eq!(w["applied"], windows, "{w}");
    for k in ["dropped_busy", "dropped_missed", "results_stale", "failed"] {
        assert_eq!(w[k], 0, "{k}: {w}");
    }
    assert!(inline_status["inference_worker"].is_null(), "{inline_status}");
    // The last window applied from the thread is the inline run's last window, routed alike (its
    // L0 frame comes from a filter a few samples behind, so not bit for bit).
    assert_eq!(status["last_window"]["t_end_ns"], inline_status["last_window"]["t_end_ns"], "{status}");
    let (a, b) = (routing(&status, 3), routing(&inline_status, 3));
    assert!((0..4).all(|k| (a[k] - b[k]).abs() < 0.02), "routing {a:?} against inline {b:?}");
    let (median, last, _) = tum_distance::position_distances(&threaded, &inline);
    eprintln!("inference thread against inline: median {median:.4} m, last {last:.4} m");
    assert!(median < 0.15 && last < 0.3, "median {median} m, last {last} m");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A copy of the shipped bundle in `dir` whose manifest asks for yaw averaging of pedestrian
/// windows (8 copies), so that `MOSAIC_NO_YAW_AVERAGE` has something to turn off.
fn bundle_with_yaw_average(dir: &Path) -> PathBuf {
    fn copy(from: &Path, to: &Path) {
        std::fs::create_dir_all(to).unwrap();
        for e in std::fs::read_dir(from).unwrap() {
            let e = e.unwrap();
            if e.file_type().unwrap().is_dir() {
                copy(&e.path(), &to.join(e.file_name()));
            } else {
                std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
            }
        }
    }
    let bundle = dir.join("bundle");
    copy(&repo().join("models/mosaic-v1"), &bundle);
    let path = bundle.join("manifest.json");
    let mut m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    m["yaw_average"] = serde_json::json!({"carriers": ["pedestrian"], "copies": 8});
    std::fs::write(&path, m.to_string()).unwrap();
    bundle
}

/// `MosaicOptions` on the foot-mounted walk's first 20 s (stance phases, so the zero-velocity
/// updates run): an adapter, `MOSAIC_NO_ZUPT`, `MOSAIC_KEEP_STANCE_SEGMENTS` and
/// `MOSAIC_NO_YAW_AVERAGE` each give `mosaic replay`'s trajectory with `--adapter` or that flag,
/// byte for byte, each changes the trajectory, and the status says what the pipeline runs with.
#[test]
fn c_options_apply_the_adapter_and_the_filter_flags_as_replay_does() {
    let dir = std::env::temp_dir().join(format!("mosaic-capi-options-{}", std::process::id()));
    let exe = c_program(&dir);
    let bundle = bundle_with_yaw_average(&dir);
    let model = bundle.to_str().unwrap();
    let csv = head_of("gaitmap_walk_left", "pedestrian", &dir.join("walk"), SAMPLES, 1);
    let seq = csv.parent().unwrap();
    let theta = repo().join("models/mosaic-v1/fixture/theta_alt.f32");
    let theta = theta.to_str().unwrap();
    let run = |extra: &[&str]| run_c_with(&exe, &bundle, "pedestrian", &csv, extra);

    let (base_status, base) = run(&[]);
    same_lines(&base, &replay_tum_with(seq, &["--model", model]), "the base run against mosaic replay's");
    let o = &base_status["options"];
    assert_eq!(o["carrier"], "pedestrian", "{o}");
    assert!(o["zero_velocity"] == true && o["keep_stance_segments"] == false && o["yaw_average"] == true, "{o}");
    assert!(o["adapter"].is_null() && o["adapter_provenance"].is_null(), "{o}");
    routing(&base_status, 1);
    let counters = &base_status["counters"];
    assert!(counters["zero_velocity_accepted"].as_u64().unwrap() > 0, "{counters}");
    assert!(counters["segments_skipped_still"].as_u64().unwrap() > 0, "{counters}");

    /// The C program's extra arguments, replay's, the status field it turns, the counter it zeroes.
    struct Case<'a>(&'a [&'a str], &'a [&'a str], &'a str, Option<&'a str>);
    let cases = [
        Case(&["0", "0", "0", theta], &["--adapter", theta], "adapter", None),
        Case(&["0", "2"], &["--no-zupt"], "zero_velocity", Some("zero_velocity_accepted")),
        Case(&["0", "4"], &["--keep-stance-segments"], "keep_stance_segments", Some("segments_skipped_still")),
        Case(&["0", "8"], &["--no-yaw-average"], "yaw_average", None),
    ];
    for Case(c_args, replay_args, field, zeroed) in cases {
        let (status, lines) = run(c_args);
        let mut args = vec!["--model", model];
        args.extend_from_slice(replay_args);
        same_lines(&lines, &replay_tum_with(seq, &args), &format!("{c_args:?} against mosaic replay {replay_args:?}"));
        assert!(lines != base, "{c_args:?} changed nothing");
        assert_ne!(status["options"][field], o[field], "{field}: {}", status["options"]);
        if let Some(k) = zeroed {
            assert_eq!(status["counters"][k], 0, "{k}: {}", status["counters"]);
        }
        if field == "adapter" {
            assert_eq!(status["options"]["adapter_provenance"]["source"], "raw theta file", "{}", status["options"]);
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// The C++ wrapper (`mosaic.hpp`) gives the C program's poses, status and last window, with the
/// base model and with an adapter, and throws with the reason on a missing bundle, an unknown
/// carrier and a missing adapter (checked by the C++ program).
#[test]
fn cpp_wrapper_gives_the_c_programs_poses() {
    let dir = std::env::temp_dir().join(format!("mosaic-capi-cpp-{}", std::process::id()));
    let (c, cpp) = (c_program(&dir), cpp_program(&dir));
    // One folder each: a run writes its TUM file beside the CSV.
    let (csv_c, csv_cpp) = (euroc_head(&dir.join("c"), SAMPLES, 1), euroc_head(&dir.join("cpp"), SAMPLES, 1));
    let theta = repo().join("models/mosaic-v1/fixture/theta_alt.f32");
    for extra in [vec![], vec!["0", "0", "0", theta.to_str().unwrap()]] {
        let (c_status, from_c) = run_c(&c, &csv_c, &extra);
        let (cpp_status, from_cpp) = run_c(&cpp, &csv_cpp, &extra);
        same_lines(&from_cpp, &from_c, &format!("C++ against C, {extra:?}"));
        assert_eq!(cpp_status["counters"], c_status["counters"], "{extra:?}");
        assert_eq!(cpp_status["last_window"], c_status["last_window"], "{extra:?}");
        assert_eq!(cpp_status["options"]["adapter"], c_status["options"]["adapter"], "{extra:?}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// `pkg-config QUERY NAME` against the `.pc` files installed under `prefix`: pkg-config itself
/// when the machine has it, else the file read here (its variables expanded; `--cflags --libs`
/// gives `Cflags` and `Libs`, `--variable=V` the variable V).
fn pkg_config(prefix: &Path, name: &str, query: &[&str]) -> String {
    let pc_dir = prefix.join("lib/pkgconfig");
    if let Ok(out) = Command::new("pkg-config").env("PKG_CONFIG_PATH", &pc_dir).args(query).arg(name).output() {
        assert!(out.status.success(), "pkg-config {query:?} {name}: {}", String::from_utf8_lossy(&out.stderr));
        return String::from_utf8_lossy(&out.stdout).trim().to_string();
    }
    eprintln!("no pkg-config on this machine: reading {name}.pc");
    let text = std::fs::read_to_string(pc_dir.join(format!("{name}.pc"))).unwrap();
    // pkg-config's own variable: the folder of the .pc file.
    let mut vars: Vec<(String, String)> = vec![("pcfiledir".to_string(), pc_dir.display().to_string())];
    let expand = |v: &str, vars: &[(String, String)]| {
        vars.iter().fold(v.to_string(), |acc, (k, val)| acc.replace(&format!("${{{k}}}"), val))
    };
    let mut fields = std::collections::HashMap::new();
    for line in text.lines() {
        if line.starts_with('#') {
            continue;
        }
        if let Some((k, v)) = line.split_once('=').filter(|(k, _)| !k.contains(':')) {
            let v = expand(v, &vars);
            vars.push((k.trim().to_string(), v));
        } else if let Some((k, v)) = line.split_once(": ") {
            fields.insert(k.to_string(), expand(v, &vars));
        }
    }
    match query {
        ["--cflags", "--libs"] => format!("{} {}", fields["Cflags"], fields["Libs"]),
        [q] => {
            let var = q.strip_prefix("--variable=").unwrap();
            vars.iter().find(|(k, _)| k == var).unwrap().1.clone()
        }
        _ => panic!("query {query:?}"),
    }
}

/// `scripts/install-capi.sh` installs a tree a C project builds against with pkg-config alone:
/// the C program, compiled with `mosaic_edge`'s flags (the shared library) and then, with the
/// shared library removed, with `mosaic_edge_static`'s, run from the install prefix (outside the
/// repository, so the repository's ONNX Runtime is not found) with the installed bundle and the
/// installed ONNX Runtime (the .pc files' `bundle_dir` and `ort_library`), gives the poses of the
/// repository build. Without the ONNX Runtime path it fails, naming the library it looked for.
/// The tree is moved after it is installed (as onto a target's root file system): the .pc files
/// find the prefix from their own folder.
#[test]
fn installed_tree_builds_with_pkg_config_and_runs_outside_the_repository() {
    let dir = std::env::temp_dir().join(format!("mosaic-capi-install-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let installed_at = dir.join("installed_at");
    let lib_dir = built("mosaic_edge", ".so").parent().unwrap().to_path_buf();
    assert_eq!(built("mosaic_edge", ".a").parent().unwrap(), lib_dir);
    let install = Command::new("bash")
        .arg(repo().join("scripts/install-capi.sh"))
        .arg(&installed_at)
        .env("MOSAIC_CAPI_LIB_DIR", &lib_dir)
        .output()
        .unwrap();
    assert!(install.status.success(), "install-capi.sh: {}", String::from_utf8_lossy(&install.stderr));
    let prefix = dir.join("moved");
    std::fs::rename(&installed_at, &prefix).unwrap();
    let csv = euroc_head(&dir.join("seq"), SAMPLES, 1);
    let (_, want) = run_c(&c_program(&dir.join("repo_build")), &csv, &[]);
    let bundle = pkg_config(&prefix, "mosaic_edge", &["--variable=bundle_dir"]);
    let ort = pkg_config(&prefix, "mosaic_edge", &["--variable=ort_library"]);
    let real = |p: &str| std::fs::canonicalize(p).unwrap_or_else(|e| panic!("{p}: {e}"));
    let prefix_real = std::fs::canonicalize(&prefix).unwrap();
    assert!(real(&bundle).starts_with(&prefix_real) && real(&ort).starts_with(&prefix_real), "{bundle} {ort}");
    // The installed Python binding finds the installed library by itself.
    let python = repo().join(".venv/bin/python");
    let probe = "import sys; sys.path.insert(0, sys.argv[1]); import mosaic_edge as m; print(m._find_library()); print(m.version())";
    let out = Command::new(&python)
        .current_dir(&prefix)
        .env_remove("MOSAIC_EDGE_LIB")
        .args(["-c", probe])
        .arg(prefix.join("share/mosaic/python"))
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.starts_with(&prefix.join("lib/libmosaic_edge.so").display().to_string()), "{stdout}");
    for name in ["mosaic_edge", "mosaic_edge_static"] {
        if name == "mosaic_edge_static" {
            // The static build must not need the shared library.
            std::fs::remove_file(prefix.join("lib/libmosaic_edge.so")).unwrap();
        }
        let exe = dir.join(name);
        let flags = pkg_config(&prefix, name, &["--cflags", "--libs"]);
        let mut link: Vec<String> = flags.split_whitespace().map(str::to_string).collect();
        link.push(format!("-Wl,-rpath,{}", prefix.join("lib").display()));
        compile("cc", "-std=c11", "c/replay_csv.c", &link, &exe);
        let tum = dir.join(format!("{name}.tum"));
        let run = |ort: Option<&str>| {
            let mut cmd = Command::new(&exe);
            cmd.current_dir(&prefix).env_remove("MOSAIC_ORT_LIB").args([bundle.as_str(), "drone"]).arg(&csv).arg(&tum);
            if let Some(ort) = ort {
                cmd.env("MOSAIC_ORT_LIB", ort);
            }
            cmd.output().unwrap()
        };
        let out = run(Some(&ort));
        assert!(out.status.success(), "{name}: {}", String::from_utf8_lossy(&out.stderr));
        let got: Vec<String> = std::fs::read_to_string(&tum).unwrap().lines().map(str::to_string).collect();
        same_lines(&got, &want, &format!("{name} from the install prefix against the repository build"));
        let out = run(None);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && stderr.contains("libonnxruntime.so") && stderr.contains("MOSAIC_ORT_LIB"),
            "{stderr}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A drone flight the base model has not seen: sim_drone_eval as a remounted, vibrating, noisier
/// IMU measures it (the adaptation demonstration's shift, `DomainShift::demo`), written as a
/// canonical imu.csv and a 20 Hz reference CSV (velocity and yaw from the ground truth) for the
/// C program.
fn shifted_flight(dir: &Path) -> (PathBuf, PathBuf) {
    use mosaic_runtime::adapt::DomainShift;
    use mosaic_runtime::geometry::yaw_of_quat;
    use mosaic_runtime::sequence::Sequence;
    std::fs::create_dir_all(dir).unwrap();
    let seq = DomainShift::demo().apply(&Sequence::load(repo().join("data/eval/sim_drone_eval"), None).unwrap());
    let mut imu = String::from("t_ns,acc_x_mps2,acc_y_mps2,acc_z_mps2,gyro_x_rps,gyro_y_rps,gyro_z_rps\n");
    for s in &seq.imu {
        let (a, w) = (s.acc(), s.gyro());
        imu += &format!("{},{},{},{},{},{},{}\n", s.t_ns, a[0], a[1], a[2], w[0], w[1], w[2]);
    }
    let mut reference = String::from("t_ns,v_x_mps,v_y_mps,v_z_mps,yaw_rad\n");
    for g in seq.gt.as_ref().unwrap().iter().step_by(10) {
        let v = g.v_w_mps;
        reference += &format!("{},{},{},{},{}\n", g.t_ns, v[0], v[1], v[2], yaw_of_quat(&g.q_wb));
    }
    let (imu_path, ref_path) = (dir.join("imu.csv"), dir.join("reference.csv"));
    std::fs::write(&imu_path, imu).unwrap();
    std::fs::write(&ref_path, reference).unwrap();
    (imu_path, ref_path)
}

/// Online adaptation through the C interface: on a shifted flight streamed at 2.5x real time
/// with 20 Hz reference velocities, every window is labelled and ingested by the adaptation
/// thread, every reference is kept (the NaN and the out-of-order one the program adds are
/// refused and counted), rounds run (the program waits for 6) and a kept one is written to the
/// checkpoint. The first 10 s (before a round can be kept) are those of the bundle's initial
/// adapter (`theta_init.f32` as `adapter_path`), byte for byte. A second pipeline on the
/// checkpoint resumes from it: its adapter is in use from the first window, so its first 10 s
/// differ from those.
#[test]
fn c_online_adaptation_trains_from_reference_velocities_and_resumes_from_its_checkpoint() {
    let dir = std::env::temp_dir().join(format!("mosaic-capi-online-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let exe = c_program(&dir);
    let (csv, reference) = shifted_flight(&dir.join("flight"));
    let ckpt = dir.join("online.ckpt");
    let bundle = repo().join("models/mosaic-v1");
    let env = [
        ("MOSAIC_TEST_ADAPT_CHECKPOINT", ckpt.as_path()),
        ("MOSAIC_TEST_REFERENCE", reference.as_path()),
        ("MOSAIC_TEST_MIN_ROUNDS", Path::new("6")),
    ];
    let theta_init = repo().join("models/mosaic-v1/theta_init.f32");
    let (_, initial) = run_c(&exe, &csv, &["0", "0", "0", theta_init.to_str().unwrap()]);
    let ((status, lines), stderr) = run_c_env(&exe, &bundle, "drone", &csv, &["0", "0", "2000"], &env);
    let a = &status["adaptation"];
    eprintln!("{a}");
    let refs = std::fs::read_to_string(&reference).unwrap().lines().count() - 1;
    assert!(stderr.contains(&format!("references: {refs} kept, 0 refused")), "{stderr}");
    assert_eq!(a["feed"]["reference_accepted"], refs as u64, "{a}");
    assert_eq!(a["feed"]["reference_rejected"], 2, "{a}");
    let windows = status["counters"]["windows"].as_u64().unwrap();
    assert!(windows >= 25 && a["feed"]["windows_seen"] == windows, "{windows} windows: {a}");
    assert!(a["feed"]["windows_queued"].as_u64().unwrap() >= windows - 4, "{a}");
    assert!(a["windows_ingested"].as_u64().unwrap() >= 16, "{a}");
    assert!(a["rounds"].as_u64().unwrap() >= 6, "{a}");
    assert!(a["resumed_from"].is_null(), "{a}");
    let kept = a["rounds_kept"].as_u64().unwrap();
    assert!(kept >= 1, "no round kept: {a}");
    assert!(ckpt.is_file(), "no checkpoint after {kept} kept rounds");
    assert!(lines.len() > 7000, "{} poses", lines.len());
    assert_eq!(status["options"]["adapt_checkpoint"], ckpt.display().to_string());
    // With the source anchors (the default): each round rehearses them.
    assert_eq!(status["options"]["adapt_anchors"], true);
    assert!(a["last_round"]["anchor_steps"].as_u64().unwrap() > 0, "{a}");
    let anchor_settings = |s: &serde_json::Value| {
        let o = &s["options"];
        (o["adapt_anchor_every"].clone(), o["adapt_anchor_tolerance"].clone(), o["adapt_anchor_per_carrier"].clone())
    };
    assert_eq!(anchor_settings(&status), (1.into(), 0.6.into(), false.into()), "{}", status["options"]);
    // Poses of the first 10 s (8 windows: before any round can have been kept).
    let head = |l: &[String]| -> Vec<String> {
        l.iter().take_while(|x| x.split(' ').next().unwrap().parse::<f64>().unwrap() < 10.0).cloned().collect()
    };
    same_lines(&head(&lines), &head(&initial), "the first 10 s online against the initial adapter");

    // A new pipeline on the same checkpoint starts from it; here with the anchors as a guard only
    // (adapt_anchor_every 0) and another tolerance, which reach the learner: its rounds take no
    // anchor step.
    let env_resumed = [
        env[0],
        env[1],
        env[2],
        ("MOSAIC_TEST_ADAPT_ANCHOR_EVERY", Path::new("0")),
        ("MOSAIC_TEST_ADAPT_ANCHOR_TOLERANCE", Path::new("0.9")),
    ];
    let ((status, resumed), _) = run_c_env(&exe, &bundle, "drone", &csv, &[], &env_resumed);
    let a = &status["adaptation"];
    assert_eq!(anchor_settings(&status), (0.into(), 0.9.into(), false.into()), "{}", status["options"]);
    assert!(a["rounds"].as_u64().unwrap() >= 6 && a["last_round"]["anchor_steps"] == 0, "{a}");
    assert_eq!(a["resumed_from"], ckpt.display().to_string(), "{a}");
    assert!(a["feed"]["theta_swaps"].as_u64().unwrap() >= 1, "{a}");
    assert!(head(&resumed) != head(&initial), "the resumed adapter changed nothing in the first 10 s");

    // The same with the network on the inference thread (a new checkpoint), and without the
    // source anchors (MOSAIC_ADAPT_NO_ANCHORS): every window whose result was applied is captured
    // and labelled, rounds run with no anchor step, and the kept adapters (and the initial one)
    // reach the inference thread's network.
    // After the stream, 3 final rounds (mosaic_pipeline_adapt_final_rounds) end the adaptation.
    let ckpt_thread = dir.join("online_thread.ckpt");
    let env = [
        ("MOSAIC_TEST_ADAPT_CHECKPOINT", ckpt_thread.as_path()),
        ("MOSAIC_TEST_REFERENCE", reference.as_path()),
        ("MOSAIC_TEST_MIN_ROUNDS", Path::new("6")),
        ("MOSAIC_TEST_FINAL_ROUNDS", Path::new("3")),
    ];
    let flags = (mosaic_edge::MOSAIC_INFERENCE_THREAD | mosaic_edge::MOSAIC_ADAPT_NO_ANCHORS).to_string();
    let ((status, lines), stderr) = run_c_env(&exe, &bundle, "drone", &csv, &["0", &flags, "2000"], &env);
    let (a, w) = (&status["adaptation"], &status["inference_worker"]);
    eprintln!("{a}\n{w}");
    assert!(stderr.contains("final rounds: 3 of 3"), "{stderr}");
    assert_eq!(a["running"], false, "{a}");
    assert!(a["rounds"].as_u64().unwrap() >= 9, "{a}");
    assert_eq!(status["options"]["adapt_anchors"], false);
    let null = serde_json::Value::Null;
    assert_eq!(anchor_settings(&status), (null.clone(), null.clone(), null), "{}", status["options"]);
    assert_eq!(a["last_round"]["anchor_steps"], 0, "{a}");
    let n = |v: &serde_json::Value| v.as_u64().unwrap_or_else(|| panic!("not a count: {v}"));
    let applied = n(&w["applied"]);
    assert!(applied >= 25 && n(&a["feed"]["windows_seen"]) == applied, "{applied} applied: {a}");
    assert!(n(&a["feed"]["windows_queued"]) + 4 >= applied && n(&a["rounds"]) >= 6, "{a}");
    assert!(n(&a["rounds_kept"]) >= 1 && ckpt_thread.is_file(), "{a}");
    let (offered, swapped) = (n(&a["feed"]["theta_swaps"]), n(&w["theta_swaps"]));
    assert!(offered >= 2 && (2..=offered).contains(&swapped) && n(&w["theta_errors"]) == 0, "{a}\n{w}");
    assert!(lines.len() > 7000, "{} poses", lines.len());
    let _ = std::fs::remove_dir_all(&dir);
}

/// A car that is already driving (comma2k19, `"init": "reference"`): started with
/// `mosaic_pipeline_init_state` from the first ground-truth row, as `mosaic replay` starts it,
/// the C program gives the replay's trajectory byte for byte; without it the pipeline has no
/// pose until it has initialised itself.
#[test]
fn c_init_state_starts_a_moving_car_as_replay_does() {
    let dir = std::env::temp_dir().join(format!("mosaic-capi-init-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let exe = c_program(&dir);
    let seq = repo().join("data/eval/comma2k19_example1");
    let csv = dir.join("car").join("imu.csv");
    std::fs::create_dir_all(csv.parent().unwrap()).unwrap();
    std::fs::copy(seq.join("imu.csv"), &csv).unwrap();
    // gt.csv: t_ns, p (3), q w x y z (4), v (3); the C program takes t, q, v, p.
    let gt = std::fs::read_to_string(seq.join("gt.csv")).unwrap();
    let f: Vec<&str> = gt.lines().nth(1).unwrap().split(',').collect();
    let state = [f[0], f[4], f[5], f[6], f[7], f[8], f[9], f[10], f[1], f[2], f[3]].join(",");
    let bundle = repo().join("models/mosaic-v1");
    let ((status, started), _) =
        run_c_env(&exe, &bundle, "vehicle", &csv, &[], &[("MOSAIC_TEST_INIT_STATE", Path::new(&state))]);
    assert_eq!(status["phase"], "running", "{status}");
    let out = dir.join("replay");
    let replay = Command::new(built("mosaic", "/mosaic"))
        .current_dir(repo())
        .args(["replay", "--seq"])
        .arg(&seq)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(replay.status.success(), "replay: {}", String::from_utf8_lossy(&replay.stderr));
    let text = std::fs::read_to_string(out.join("trajectory.tum")).unwrap();
    let want: Vec<String> = text.lines().filter(|l| !l.starts_with('#')).map(str::to_string).collect();
    same_lines(&started, &want, "started from the reference state, against mosaic replay");
    let (_, waited) = run_c_with(&exe, &bundle, "vehicle", &csv, &[]);
    // It has no pose until its static initialisation has seen half a second it takes for still
    // (on this smooth highway drive, the first: 11,884 poses against 11,983).
    assert!(waited.len() < want.len(), "{} poses without the initial state, {} with", waited.len(), want.len());

    // The same car as a 400 Hz IMU, resampled: the grid lags the input by the low-pass's delay
    // (7.6 ms), so a state given at the first input sample's time comes after the first grid
    // samples. They are dropped, counted apart from bad input, and the filter runs.
    let csv_400 = head_of("comma2k19_example1", "vehicle", &dir.join("car_400"), 4000, 2);
    let ((status, poses), _) =
        run_c_env(&exe, &bundle, "vehicle", &csv_400, &["400"], &[("MOSAIC_TEST_INIT_STATE", Path::new(&state))]);
    let c = &status["counters"];
    assert_eq!(status["phase"], "running", "{status}");
    assert_eq!(
        (c["dropped_before_initial_state"].as_u64(), c["dropped_time_not_advancing"].as_u64()),
        (Some(2), Some(0)),
        "{c}"
    );
    assert!(poses.len() > 1900 && c["windows"].as_u64().unwrap() >= 5, "{} poses: {c}", poses.len());
    let _ = std::fs::remove_dir_all(&dir);
}

/// The Python binding (`capi/python/mosaic_edge.py`, ctypes) gives the C program's poses,
/// counters and last window, with the base model and with an adapter, in the project's
/// `.venv` (`scripts/setup.sh`); the Python program checks its error paths.
#[test]
fn python_binding_gives_the_c_programs_poses() {
    let python = repo().join(".venv/bin/python");
    assert!(python.is_file(), "{} is missing: run scripts/setup.sh (make setup)", python.display());
    let dir = std::env::temp_dir().join(format!("mosaic-capi-python-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let c = c_program(&dir);
    let (csv_c, csv_py) = (euroc_head(&dir.join("c"), SAMPLES, 1), euroc_head(&dir.join("py"), SAMPLES, 1));
    let lib = built("mosaic_edge", ".so");
    let theta = repo().join("models/mosaic-v1/fixture/theta_alt.f32");
    let bundle = repo().join("models/mosaic-v1");
    for adapter in [None, Some(theta.as_path())] {
        let extra: Vec<&str> = adapter.map(|a| vec!["0", "0", "0", a.to_str().unwrap()]).unwrap_or_default();
        let (c_status, from_c) = run_c(&c, &csv_c, &extra);
        let tum = csv_py.with_file_name(format!("py_{}.tum", adapter.is_some()));
        let mut cmd = Command::new(&python);
        cmd.arg(repo().join("capi/tests/python/replay_csv.py"))
            .arg(&lib)
            .arg(&bundle)
            .arg("drone")
            .arg(&csv_py)
            .arg(&tum);
        if let Some(a) = adapter {
            cmd.arg(a);
        }
        let out = cmd.current_dir(repo()).output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "the Python program failed ({}):\n{stderr}", out.status);
        let status: serde_json::Value = serde_json::from_str(String::from_utf8_lossy(&out.stdout).trim()).unwrap();
        let from_py: Vec<String> = std::fs::read_to_string(&tum).unwrap().lines().map(str::to_string).collect();
        assert!(stderr.contains(&format!("{SAMPLES} samples, {} poses", from_py.len())), "{stderr}");
        same_lines(&from_py, &from_c, &format!("Python against C, adapter {adapter:?}"));
        assert_eq!(status["counters"], c_status["counters"]);
        assert_eq!(status["last_window"], c_status["last_window"]);
        assert_eq!(status["options"]["adapter"], c_status["options"]["adapter"]);
    }
    let _ = std::fs::remove_dir_all(&dir);
}
