//! The gyroscope-units check ([`GyroUnitsCheck`]) on the committed evaluation sequences: every
//! one passes in rad/s, and every one is caught with its gyroscope converted to deg/s. Prints,
//! per sequence, the tilt blocks and their median observed / predicted turn in each unit, and
//! when the deg/s copy was caught; the limits in `units.rs` quote these figures.
//!
//! `MOSAIC_UNITS_SEQUENCES=DIR` runs the same on another folder of sequences (e.g. the
//! filter-tuning suite that `convert_eval --set tune` writes, which holds longer hand-held trials
//! and quadrotor flights than the evaluation set).
mod common;

use mosaic_runtime::imu::ImuSample;
use mosaic_runtime::sequence::Sequence;
use mosaic_runtime::units::{GyroUnitsCheck, GyroUnitsEvidence, MIN_TILT_BLOCKS};

const DEG_PER_RAD: f64 = 180.0 / std::f64::consts::PI;

struct Outcome {
    verdict: Option<(f64, GyroUnitsEvidence)>,
    blocks: u64,
    /// The smallest median over the run (judged from MIN_TILT_BLOCKS blocks on).
    min_median: Option<f64>,
}

fn check(seq: &Sequence, gyro_scale: f64) -> Outcome {
    let mut c = GyroUnitsCheck::for_carrier(seq.carrier.expect("carrier"), seq.gravity_mps2);
    let t0 = seq.imu[0].t_ns;
    let mut verdict = None;
    let mut min_median: Option<f64> = None;
    let mut blocks = 0;
    for s in &seq.imu {
        let g = s.gyro_rps.map(|w| w * gyro_scale);
        if let Some(e) = c.push(&ImuSample::new(s.t_ns, s.acc_mps2, g)) {
            verdict = Some(((s.t_ns - t0) as f64 * 1e-9, e));
        }
        if c.tilt_blocks() != blocks {
            blocks = c.tilt_blocks();
            if blocks >= MIN_TILT_BLOCKS as u64 {
                let m = c.median_ratio().expect("median");
                min_median = Some(min_median.map_or(m, |x: f64| x.min(m)));
            }
        }
    }
    Outcome { verdict, blocks, min_median }
}

/// The evaluation sequences, or those under `MOSAIC_UNITS_SEQUENCES`; true for the former.
fn sequences() -> (Vec<Sequence>, bool) {
    let other = std::env::var_os("MOSAIC_UNITS_SEQUENCES").map(std::path::PathBuf::from);
    let default = other.is_none();
    let root = other.unwrap_or_else(|| common::repo().join("data/eval"));
    let mut dirs: Vec<_> = std::fs::read_dir(&root).expect("data/eval").map(|e| e.expect("entry").path()).collect();
    dirs.sort();
    (dirs.iter().map(|d| Sequence::load(d, None).expect("sequence")).collect(), default)
}

#[test]
fn gyroscope_units_are_recognised_on_every_evaluation_sequence() {
    let (seqs, committed) = sequences();
    if committed {
        assert_eq!(seqs.len(), 15, "the committed evaluation set");
    }
    let show = |m: Option<f64>| m.map_or("-".to_string(), |m| format!("{m:.3}"));
    let mut caught_by_tilt = 0;
    for seq in &seqs {
        let ok = check(seq, 1.0);
        let deg = check(seq, DEG_PER_RAD);
        let (at_s, evidence) = deg.verdict.unwrap_or_else(|| panic!("{}: deg/s not caught", seq.name));
        println!(
            "{:22} {:10} rad/s: {:3} blocks, min median {:>6} | deg/s: {:3} blocks, min median {:>6}, caught at {:5.1} s: {evidence}",
            seq.name,
            seq.carrier_name(),
            ok.blocks,
            show(ok.min_median),
            deg.blocks,
            show(deg.min_median),
            at_s
        );
        assert!(ok.verdict.is_none(), "{}: rad/s flagged: {:?}", seq.name, ok.verdict);
        // Within the first minute (the car, the slowest, takes about 16 s).
        assert!(at_s < 60.0, "{}: caught only at {at_s} s", seq.name);
        if matches!(evidence, GyroUnitsEvidence::TiltMismatch { .. }) {
            caught_by_tilt += 1;
        }
    }
    // The two vehicles never turn fast enough for the over-range test; the tilt test is theirs.
    if committed {
        assert!(caught_by_tilt >= 2, "{caught_by_tilt}");
    }
}
