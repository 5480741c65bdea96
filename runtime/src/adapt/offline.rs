//! Filling a learner from recorded sequences (offline fine-tuning, benchmarks).
//!
//! The sequence runs through the same pipeline as a live stream; after every window the model's
//! cache row and the window's L0 label from the ground truth (as a reference, optionally with
//! noise) go into the learner's buffer.

use crate::model::MosaicModel;
use crate::pipeline::{Pipeline, PipelineConfig};
use crate::sequence::Sequence;
use crate::Error;

use super::labels::{reference_from_gt, ReferenceNoise, ReferenceTrack};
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

/// Runs `seq` (with ground truth) through a pipeline with `model` and adds every window to
/// `learner`. The pipeline uses `cfg` (carrier, filter); reference-initialised sequences start
/// from their first ground-truth state. `rate_hz` is the IMU rate (sample spacing of a window).
pub fn collect_windows(
    seq: &Sequence,
    model: MosaicModel,
    cfg: PipelineConfig,
    rate_hz: f64,
    learner: &mut Learner,
    noise: &ReferenceNoise,
    rng: &mut SplitMix,
) -> Result<Collected, Error> {
    let gt = seq.gt.as_ref().ok_or_else(|| Error::file(&seq.dir, "adaptation needs ground truth (gt.csv)"))?;
    if !(rate_hz.is_finite() && rate_hz > 0.0) {
        return Err(Error::Config(format!("rate_hz {rate_hz} must be positive")));
    }
    let window = model.window();
    let mut row = vec![0f32; model.cache_len()];
    let mut label = vec![0f32; window * 3];
    let mut p: Pipeline = Pipeline::new(Some(model), cfg)?;
    if let Some(state) = seq.initial_state() {
        p.init_at(&state)?;
    }
    let mut track = ReferenceTrack::new(window * 4, 0.25);
    let dt_ns = (1e9 / rate_hz).round() as i64;
    let mut out = Collected::default();
    for (s, g) in seq.imu.iter().zip(gt) {
        track.push(reference_from_gt(g, noise, rng));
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
