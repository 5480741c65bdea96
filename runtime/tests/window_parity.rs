//! Rust windows equal the export's Python windows built from the same data: the fixture's input
//! windows were made by `mosaic_export.frames.window_l0` from canonical sequences in `data/eval`
//! (ground-truth attitudes); the ring rebuilds them from the same samples and attitudes.

mod common;

use mosaic_runtime::ring::SampleRing;
use mosaic_runtime::sequence::Sequence;

#[test]
fn window_parity_rust_ring_matches_python_window_l0() {
    let dir = common::bundle_dir().join("fixture");
    let index: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("index.json")).expect("index")).expect("json");
    let sources: Vec<String> = index["window_sources"]
        .as_array()
        .expect("window_sources")
        .iter()
        .map(|v| v.as_str().expect("str").to_string())
        .collect();
    let imu = common::fixture("imu_l0");
    let mut checked = 0;
    let mut worst = 0f32;
    for (w, src) in sources.iter().enumerate() {
        let (name, start) = src.split_once('@').expect("name@start");
        let seq_dir = common::repo().join("data/eval").join(name);
        if !seq_dir.is_dir() {
            continue; // a fixture built from a raw (non-canonical) recording
        }
        let start: usize = start.parse().expect("start");
        let seq = Sequence::load(&seq_dir, None).expect("sequence");
        let gt = seq.gt.as_ref().expect("ground truth");
        let mut ring = SampleRing::<1024>::new(500, 250).expect("ring");
        for i in start..start + 500 {
            ring.push(seq.imu[i], gt[i].q_wb);
        }
        let mut out = vec![0f32; imu.row(w).len()]; // the bundle's layout: 6 or 9 channels
        ring.fill_window_l0(&mut out).expect("window");
        let d = common::max_abs_diff(&out, imu.row(w));
        worst = worst.max(d);
        checked += 1;
    }
    assert!(checked >= 2, "fixture windows from canonical sequences: {checked}");
    // Both sides compute in f64 and round once to f32: they agree to float32 rounding of ~10 m/s^2.
    assert!(worst <= 1e-6, "Rust vs Python window: max abs difference {worst}");
    eprintln!("{checked} windows, max abs difference {worst:e}");
}
