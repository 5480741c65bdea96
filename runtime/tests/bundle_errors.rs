//! Missing, truncated, corrupted or mismatched model files are rejected with an error that names
//! the file and the problem; nothing panics.

mod common;

use std::path::{Path, PathBuf};

use mosaic_runtime::bundle::{sha256_file, Bundle};
use mosaic_runtime::model::{ModelOptions, MosaicModel};

fn copy_bundle(tag: &str) -> PathBuf {
    let dst = std::env::temp_dir().join(format!("mosaic-bundle-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dst);
    copy_dir(&common::bundle_dir(), &dst);
    dst
}

fn copy_dir(src: &Path, dst: &Path) {
    std::fs::create_dir_all(dst).expect("mkdir");
    for e in std::fs::read_dir(src).expect("read_dir") {
        let e = e.expect("entry");
        let to = dst.join(e.file_name());
        if e.path().is_dir() {
            copy_dir(&e.path(), &to);
        } else {
            std::fs::copy(e.path(), &to).expect("copy");
        }
    }
}

fn manifest(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("manifest.json")).expect("read")).expect("json")
}

fn write_manifest(dir: &Path, m: &serde_json::Value) {
    std::fs::write(dir.join("manifest.json"), serde_json::to_string_pretty(m).expect("json")).expect("write");
}

/// Re-hashes `file` into the manifest (so only the deeper check can catch the problem).
fn rehash(dir: &Path, graph: Option<&str>, file: &str) {
    let mut m = manifest(dir);
    let h = sha256_file(&dir.join(file)).expect("hash");
    match graph {
        Some(g) => m["graphs"][g]["sha256"] = serde_json::Value::String(h),
        None => m["files"][file] = serde_json::Value::String(h),
    }
    write_manifest(dir, &m);
}

fn load_err(dir: &Path) -> String {
    Bundle::load(dir).expect_err("must be rejected").to_string()
}

fn open_err(dir: &Path, opts: ModelOptions) -> String {
    let rt = common::runtime(1);
    let b = match Bundle::load(dir) {
        Ok(b) => b,
        Err(e) => return e.to_string(),
    };
    MosaicModel::new(&rt, &b, opts).expect_err("must be rejected").to_string()
}

#[test]
fn bundle_missing_manifest_or_graph_names_the_file() {
    let d = copy_bundle("missing");
    std::fs::remove_file(d.join("head.onnx")).expect("rm");
    let e = load_err(&d);
    assert!(e.contains("head.onnx") && e.contains("missing"), "{e}");
    std::fs::remove_file(d.join("manifest.json")).expect("rm");
    let e = load_err(&d);
    assert!(e.contains("manifest.json") && e.contains("cannot read"), "{e}");
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn bundle_truncated_or_corrupted_files_fail_the_sha256_check() {
    let d = copy_bundle("corrupt");
    let f = d.join("encoder.onnx");
    let bytes = std::fs::read(&f).expect("read");
    std::fs::write(&f, &bytes[..bytes.len() / 2]).expect("truncate");
    let e = load_err(&d);
    assert!(e.contains("encoder.onnx") && e.contains("sha256 mismatch"), "{e}");
    let mut flipped = bytes.clone();
    flipped[bytes.len() / 3] ^= 0x01;
    std::fs::write(&f, &flipped).expect("flip");
    let e = load_err(&d);
    assert!(e.contains("encoder.onnx") && e.contains("sha256 mismatch"), "{e}");
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn bundle_invalid_manifest_and_version_are_named() {
    let d = copy_bundle("manifest");
    let mut m = manifest(&d);
    m["format_version"] = serde_json::json!(2);
    write_manifest(&d, &m);
    let e = load_err(&d);
    assert!(e.contains("manifest.json") && e.contains("format_version 2"), "{e}");
    std::fs::write(d.join("manifest.json"), "{ not json").expect("write");
    let e = load_err(&d);
    assert!(e.contains("manifest.json") && e.contains("invalid manifest"), "{e}");
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn bundle_shape_mismatch_between_manifest_and_graph_is_reported_precisely() {
    let d = copy_bundle("shape");
    let mut m = manifest(&d);
    m["graphs"]["head"]["outputs"][0]["shape"] = serde_json::json!([1, 499, 3]);
    write_manifest(&d, &m);
    let e = open_err(&d, ModelOptions::default());
    assert!(e.contains("head.onnx") && e.contains("vel_l0") && e.contains("499"), "{e}");
    let mut m = manifest(&d);
    m["graphs"]["head"]["outputs"][0]["shape"] = serde_json::json!([1, 500, 3]);
    m["graphs"]["encoder"]["outputs"][0]["name"] = serde_json::json!("features");
    write_manifest(&d, &m);
    let e = load_err(&d);
    assert!(e.contains("encoder") && e.contains("features") && e.contains("contract"), "{e}");
    // The input layout is 6 or 9 channels; anything else is named with both layouts.
    let mut m = manifest(&d);
    m["graphs"]["encoder"]["outputs"][0]["name"] = serde_json::json!("feat");
    let channels = m["graphs"]["encoder"]["inputs"][0]["shape"][2].as_u64().expect("channels");
    m["graphs"]["encoder"]["inputs"][0]["shape"] = serde_json::json!([1, 500, 7]);
    write_manifest(&d, &m);
    let e = load_err(&d);
    assert!(e.contains("encoder.onnx") && e.contains("[1, 500, 7]") && e.contains("6 or 9"), "{e}");
    // A manifest that declares the other valid layout disagrees with the graph itself.
    m["graphs"]["encoder"]["inputs"][0]["shape"] = serde_json::json!([1, 500, if channels == 6 { 9 } else { 6 }]);
    write_manifest(&d, &m);
    let e = open_err(&d, ModelOptions::default());
    assert!(e.contains("encoder.onnx") && e.contains("imu_l0"), "{e}");
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn bundle_graph_that_is_not_onnx_or_has_an_unknown_opset_is_rejected_with_its_name() {
    let d = copy_bundle("opset");
    std::fs::write(d.join("head.onnx"), b"definitely not a protobuf").expect("write");
    rehash(&d, Some("head"), "head.onnx");
    let e = open_err(&d, ModelOptions::default());
    assert!(e.contains("head.onnx"), "{e}");
    // An opset newer than any ONNX Runtime knows.
    let py = common::repo().join(".venv/bin/python");
    let script = "import onnx,sys; m=onnx.load(sys.argv[1]); [setattr(o,'version',99) for o in m.opset_import if o.domain in ('','ai.onnx')]; onnx.save(m, sys.argv[1])";
    let st = std::process::Command::new(py).args(["-c", script]).arg(d.join("encoder.onnx")).status().expect("python");
    assert!(st.success());
    rehash(&d, Some("encoder"), "encoder.onnx");
    let e = open_err(&d, ModelOptions::default());
    assert!(e.contains("encoder.onnx") && e.to_lowercase().contains("opset"), "{e}");
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn bundle_wrong_theta_length_is_rejected() {
    let d = copy_bundle("theta");
    let m = manifest(&d);
    let file = m["theta_init"].as_str().expect("theta_init").to_string();
    let bytes = std::fs::read(d.join(&file)).expect("read");
    std::fs::write(d.join(&file), &bytes[..bytes.len() - 8]).expect("write");
    rehash(&d, None, &file);
    let e = open_err(&d, ModelOptions { adapter: true, theta: None });
    assert!(e.contains(&file) && e.contains("expected"), "{e}");
    let e = open_err(&common::bundle_dir(), ModelOptions { adapter: true, theta: Some(vec![0.0; 10]) });
    assert!(e.contains("theta has 10 values"), "{e}");
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn bundle_anchor_entries_that_do_not_match_their_file_are_named() {
    // Truncated anchor file, re-hashed so that only the length check can catch it.
    let dir = copy_bundle("anchors-short");
    let file = dir.join("anchors_imu_l0.f32");
    let bytes = std::fs::read(&file).expect("read");
    std::fs::write(&file, &bytes[..bytes.len() - 4 * 6 * 500]).expect("write");
    rehash(&dir, None, "anchors_imu_l0.f32");
    let b = Bundle::load(&dir).expect("the bundle itself still loads");
    let e = b.anchor_windows().expect_err("short anchor file").to_string();
    assert!(e.contains("anchors_imu_l0.f32") && e.contains("expected"), "{e}");
    // A carrier list that does not match the count, and an out-of-range carrier.
    let dir = copy_bundle("anchors-carriers");
    let mut m = manifest(&dir);
    m["anchors"]["carrier"].as_array_mut().expect("list").pop();
    write_manifest(&dir, &m);
    let e = Bundle::load(&dir).expect("loads").anchor_windows().expect_err("count").to_string();
    assert!(e.contains("manifest.json") && e.contains("carrier entries"), "{e}");
    m["anchors"]["carrier"].as_array_mut().expect("list").push(serde_json::json!(7));
    write_manifest(&dir, &m);
    let e = Bundle::load(&dir).expect("loads").anchor_windows().expect_err("range").to_string();
    assert!(e.contains("carrier indices"), "{e}");
    // No anchors at all is fine: adaptation then runs without them.
    m.as_object_mut().expect("object").remove("anchors");
    write_manifest(&dir, &m);
    assert!(Bundle::load(&dir).expect("loads").anchor_windows().expect("ok").is_none());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bundle_yaw_average_setting_is_checked_at_load() {
    let d = copy_bundle("yaw");
    let mut m = manifest(&d);
    m["yaw_average"] = serde_json::json!({"carriers": ["pedestrian"], "copies": 8});
    write_manifest(&d, &m);
    let b = Bundle::load(&d).expect("a valid yaw_average loads");
    let y = mosaic_runtime::model::YawAverage::of_bundle(&b).expect("setting").expect("present");
    assert_eq!(y.copies(), 8);
    assert!(y.averages(1) && !y.averages(0) && !y.averages(3));
    for (bad, want) in [
        (serde_json::json!({"carriers": ["walker"], "copies": 8}), "unknown carrier `walker`"),
        (serde_json::json!({"carriers": ["pedestrian"], "copies": 1}), "2..=64 copies, got 1"),
        (serde_json::json!({"carriers": ["pedestrian"], "copies": 65}), "2..=64 copies, got 65"),
        (serde_json::json!({"carriers": ["pedestrian"], "copies": 8, "every": 2}), "unknown field `every`"),
    ] {
        m["yaw_average"] = bad;
        write_manifest(&d, &m);
        let e = load_err(&d);
        assert!(e.contains("manifest.json") && e.contains(want), "{e}");
    }
    let _ = std::fs::remove_dir_all(&d);
}
