//! Filling a learner from recorded sequences (offline fine-tuning, benchmarks).
//!
//! The sequence runs through the same pipeline as a live stream; after every window the model's
//! cache row and the window's L0 label go into the learner's buffer. The labels come from the
//! sequence's ground truth (as a reference, optionally with noise) or from a reference recorded
//! beside the stream (`mosaic serve --record` with online adaptation writes `reference.csv`).

use crate::model::MosaicModel;
use crate::pipeline::{Pipeline, PipelineConfig};
use crate::sequence::Sequence;
use crate::Error;

use super::labels::{reference_from_gt, RefSample, ReferenceNoise, ReferenceTrack, MAX_REFERENCE_GAP_S};
use super::learner::Learner;
use super::rng::SplitMix;

/// Windows seen and added by [`collect_windows`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Collected {
    /// Windows the pipeline ran.
    pub windows: u64,
    /// Windows labelled and added to the buffer.
    pub added: u64,
}

/// Where [`collect_windows`] takes its labels from.
#[derive(Debug)]
pub enum LabelSource<'a> {
    /// The sequence's ground truth, one reference sample per IMU sample, with `noise` drawn
    /// from `rng` (zero noise: the ground truth itself).
    GroundTruth { noise: &'a ReferenceNoise, rng: &'a mut SplitMix },
    /// Reference samples on the IMU's clock, in time order (a recording's `reference.csv`).
    Reference(&'a [RefSample]),
}

/// How far past the IMU sample being pushed reference samples are taken into the track, ns (a
/// window's label needs the reference up to its last sample).
const REFERENCE_AHEAD_NS: i64 = 1_000_000_000;

/// Runs `seq` through a pipeline with `model` and adds every window it can label from `labels`
/// to `learner`. The pipeline uses `cfg` (carrier, filter); sequences that start moving start
/// from their initial state. `rate_hz` is the IMU rate (sample spacing of a window).
pub fn collect_windows(
    seq: &Sequence,
    model: MosaicModel,
    cfg: PipelineConfig,
    rate_hz: f64,
    learner: &mut Learner,
    labels: LabelSource<'_>,
) -> Result<Collected, Error> {
    if !(rate_hz.is_finite() && rate_hz > 0.0) {
        return Err(Error::Config(format!("rate_hz {rate_hz} must be positive")));
    }
    let mut labels = match labels {
        LabelSource::GroundTruth { noise, rng } => {
            let gt = seq.gt.as_ref().ok_or_else(|| Error::file(&seq.dir, "adaptation needs ground truth (gt.csv)"))?;
            Labels::GroundTruth { gt, noise, rng }
        }
        LabelSource::Reference(refs) => Labels::Reference { refs, next: 0 },
    };
    let window = model.window();
    let mut row = vec![0f32; model.cache_len()];
    let mut label = vec![0f32; window * 3];
    let mut p: Pipeline = Pipeline::new(Some(model), cfg)?;
    if let Some(state) = seq.initial_state() {
        p.init_at(&state)?;
    }
    // Ground truth comes one sample per IMU sample; a reference at any rate up to a few kHz.
    let (capacity, samples) = match &labels {
        Labels::GroundTruth { gt, .. } => (window * 4, &seq.imu[..seq.imu.len().min(gt.len())]),
        Labels::Reference { .. } => (window * 16, &seq.imu[..]),
    };
    let mut track = ReferenceTrack::new(capacity, MAX_REFERENCE_GAP_S);
    let dt_ns = (1e9 / rate_hz).round() as i64;
    let mut out = Collected::default();
    for (i, s) in samples.iter().enumerate() {
        match &mut labels {
            Labels::GroundTruth { gt, noise, rng } => {
                track.push(reference_from_gt(&gt[i], noise, rng));
            }
            Labels::Reference { refs, next } => {
                while let Some(r) = refs.get(*next).filter(|r| r.t_ns <= s.t_ns.saturating_add(REFERENCE_AHEAD_NS)) {
                    track.push(*r);
                    *next += 1;
                }
            }
        }
        p.push(s);
        if p.counters().windows == out.windows {
            continue;
        }
        out.windows = p.counters().windows;
        let (Some(info), Some(m)) = (p.last_window(), p.model()) else { continue };
        m.write_cache_row(&mut row)?;
        let t0 = info.t_end_ns - (window as i64 - 1) * dt_ns;
        if track.fill_labels(t0, dt_ns, window, &mut label).is_ok()
            && learner.ingest(&row, &label, info.t_end_ns, info.mismatch).is_ok()
        {
            out.added += 1;
        }
    }
    Ok(out)
}

/// [`LabelSource`] as the loop walks it.
enum Labels<'a> {
    GroundTruth { gt: &'a [crate::sequence::GtState], noise: &'a ReferenceNoise, rng: &'a mut SplitMix },
    Reference { refs: &'a [RefSample], next: usize },
}
