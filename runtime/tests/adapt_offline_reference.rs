//! Offline adaptation labelled by a recorded reference stream (`offline::LabelSource::Reference`:
//! a `mosaic serve --record` recording's `reference.csv`) instead of the sequence's ground truth.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use mosaic_runtime::adapt::offline::{collect_windows, Collected, LabelSource};
use mosaic_runtime::adapt::{
    reference_from_gt, rng::SplitMix, Learner, LearnerConfig, OnlineBuffer, RefSample, ReferenceNoise,
};
use mosaic_runtime::bundle::Bundle;
use mosaic_runtime::model::{ModelOptions, MosaicModel};
use mosaic_runtime::onnx::OrtRuntime;
use mosaic_runtime::pipeline::PipelineConfig;
use mosaic_runtime::sequence::Sequence;

const DRONE: usize = 3;

/// Collects `seq`'s windows into a fresh learner, labelled by `labels`.
fn collect(rt: &OrtRuntime, bundle: &Bundle, seq: &Sequence, labels: LabelSource<'_>) -> (Collected, Learner) {
    let cfg = LearnerConfig { carrier: DRONE, ..LearnerConfig::default() };
    let mut learner = Learner::new(rt, bundle, cfg).expect("learner");
    let model = MosaicModel::new(rt, bundle, ModelOptions { adapter: true, theta: None }).expect("model");
    let pcfg = PipelineConfig { carrier: DRONE, ..PipelineConfig::default() }.with_bundle_calibration(bundle);
    let c = collect_windows(seq, model, pcfg, bundle.manifest.rate_hz, &mut learner, labels).expect("collect");
    (c, learner)
}

/// Every buffered row of `b` (train rows, then held-back ones).
fn rows(b: &OnlineBuffer) -> Vec<(Vec<f32>, Vec<f32>, i64)> {
    (0..b.train_len())
        .chain(b.held_ids())
        .map(|id| {
            let (cache, label, meta) = b.row(id).expect("row");
            (cache.to_vec(), label.to_vec(), meta.t_end_ns)
        })
        .collect()
}

/// EuRoC's first 40 s. Labelled by a reference that is the ground truth at every sample, the
/// learner buffers exactly what the ground truth gives it: the same windows, cache rows and labels,
/// bit for bit. A 20 Hz reference labels the same windows to within a few mm/s (interpolated); one
/// that stops after 20 s labels only the windows that end before it stops.
#[test]
fn a_recorded_reference_labels_windows_as_the_ground_truth_does() {
    let rt = common::runtime(1);
    let bundle = Bundle::load(common::bundle_dir()).expect("bundle");
    let mut seq = Sequence::load(common::repo().join("data/eval/euroc_V1_01_easy"), None).expect("sequence");
    seq.imu.truncate(8000);
    let gt = seq.gt.as_mut().expect("ground truth");
    gt.truncate(8000);
    let exact = ReferenceNoise { velocity_sigma_mps: 0.0, yaw_sigma_rad: 0.0 };
    let mut rng = SplitMix::new(1);
    let refs: Vec<RefSample> = gt.iter().map(|g| reference_from_gt(g, &exact, &mut rng)).collect();

    let (c_gt, l_gt) = collect(&rt, &bundle, &seq, LabelSource::GroundTruth { noise: &exact, rng: &mut rng });
    let (c_ref, l_ref) = collect(&rt, &bundle, &seq, LabelSource::Reference(&refs));
    assert!(c_gt.windows >= 25 && c_gt.added + 2 >= c_gt.windows, "{c_gt:?}");
    assert_eq!(c_ref, c_gt);
    let (r_gt, r_ref) = (rows(l_gt.buffer()), rows(l_ref.buffer()));
    assert_eq!(r_gt.len() as u64, c_gt.added);
    for (k, (a, b)) in r_gt.iter().zip(&r_ref).enumerate() {
        assert_eq!(a.2, b.2, "row {k}: window time");
        assert!(a.0.iter().zip(&b.0).all(|(x, y)| x.to_bits() == y.to_bits()), "row {k}: cache row");
        assert!(a.1.iter().zip(&b.1).all(|(x, y)| x.to_bits() == y.to_bits()), "row {k}: labels");
    }

    let sparse: Vec<RefSample> = refs.iter().step_by(10).copied().collect();
    let (c_sparse, l_sparse) = collect(&rt, &bundle, &seq, LabelSource::Reference(&sparse));
    let r_sparse = rows(l_sparse.buffer());
    // The last window may end after the last 20 Hz sample.
    assert!(c_sparse.added + 1 >= c_gt.added && c_sparse.added <= c_gt.added, "{c_sparse:?} against {c_gt:?}");
    let mut worst = 0f32;
    for (a, b) in r_gt.iter().zip(&r_sparse) {
        assert_eq!(a.2, b.2, "window time");
        worst = a.1.iter().zip(&b.1).fold(worst, |w, (x, y)| w.max((x - y).abs()));
    }
    eprintln!("20 Hz reference: largest label difference {worst} m/s");
    assert!(worst > 0.0 && worst < 0.02, "{worst} m/s");

    let half: Vec<RefSample> = refs[..4000].to_vec();
    let (c_half, l_half) = collect(&rt, &bundle, &seq, LabelSource::Reference(&half));
    let last_ref = half.last().unwrap().t_ns;
    let r_half = rows(l_half.buffer());
    assert!(c_half.added >= 10 && c_half.added < c_gt.added, "{c_half:?}");
    assert!(r_half.iter().all(|r| r.2 <= last_ref), "a window after the reference was labelled");
    let ending_before = r_gt.iter().filter(|r| r.2 <= last_ref).count() as u64;
    assert_eq!(c_half.added, ending_before);
}
