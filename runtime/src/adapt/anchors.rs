//! Source-domain anchors: a few windows of the base model's own training domains kept beside the
//! online buffer, so that adapting to a new domain does not change the output on the old ones.
//!
//! The bundle ships the windows (`anchors_imu_l0.f32`, chosen from the validation split of the
//! training windows by `python -m mosaic_export.anchors`). At start-up each one runs once through
//! the frozen base model (no adapter): its cache row goes into the set and its label is the base
//! model's own velocity prediction. Training on them (between target steps, with each anchor's own
//! carrier prior) teaches the adapter to leave source-like inputs alone: the gate closes and the
//! router correction stays near zero there. The learner's guard also rejects a round whose anchor
//! loss rose (`LearnerConfig::anchor_tolerance`). No ground truth of the source domains is needed
//! on the device.

use crate::bundle::Bundle;
use crate::model::{ModelOptions, MosaicModel, K};
use crate::onnx::OrtRuntime;
use crate::Error;

/// Cache rows and base-model labels of the anchor windows, grouped by carrier.
#[derive(Debug, Clone)]
pub struct AnchorSet {
    cache_len: usize,
    label_len: usize,
    /// `[N, D]` cache rows (feat | skip1 | skip2 | router logits).
    cache: Vec<f32>,
    /// `[N, T, 3]` base-model velocities, m/s, frame L0 of each window.
    labels: Vec<f32>,
    /// Carrier index of each row.
    carrier: Vec<usize>,
    /// Contiguous row ranges per carrier (see [`AnchorSet::groups`]).
    groups: heapless::Vec<(usize, usize, usize), K>,
}

impl AnchorSet {
    /// Runs the bundle's anchor windows through its base model. `None` when the bundle has none.
    pub fn from_bundle(rt: &OrtRuntime, bundle: &Bundle) -> Result<Option<Self>, Error> {
        let Some(w) = bundle.anchor_windows()? else { return Ok(None) };
        let mut model = MosaicModel::new(rt, bundle, ModelOptions { adapter: false, theta: None })?;
        let t = model.window();
        let (d, l) = (model.cache_len(), t * 3);
        let n = w.carrier.len();
        let mut set = Self {
            cache_len: d,
            label_len: l,
            cache: vec![0.0; n * d],
            labels: vec![0.0; n * l],
            carrier: Vec::with_capacity(n),
            groups: heapless::Vec::new(),
        };
        // Rows in carrier order, so that each carrier's rows are contiguous.
        let mut order: Vec<usize> = (0..n).collect();
        order.sort_by_key(|&i| w.carrier[i]);
        for (row, &i) in order.iter().enumerate() {
            let per = t * bundle.imu_channels();
            model.input_mut()?.copy_from_slice(&w.imu_l0[i * per..(i + 1) * per]);
            model.infer()?;
            model.write_cache_row(&mut set.cache[row * d..(row + 1) * d])?;
            let v = model.vel_l0();
            if v.iter().any(|x| !x.is_finite()) {
                return Err(Error::file(
                    bundle.path("manifest.json"),
                    format!("anchor window {i}: non-finite base output"),
                ));
            }
            set.labels[row * l..(row + 1) * l].copy_from_slice(v);
            set.carrier.push(w.carrier[i]);
        }
        let mut i = 0;
        while i < n {
            let c = set.carrier[i];
            let len = set.carrier[i..].iter().take_while(|&&x| x == c).count();
            // Rows are sorted by carrier and carriers are < K (checked by the bundle): no overflow.
            let _ = set.groups.push((c, i, len));
            i += len;
        }
        Ok(Some(set))
    }

    /// Number of anchor rows.
    pub fn len(&self) -> usize {
        self.carrier.len()
    }
    /// Whether the set is empty.
    pub fn is_empty(&self) -> bool {
        self.carrier.is_empty()
    }
    /// Length of one cache row.
    pub fn cache_len(&self) -> usize {
        self.cache_len
    }
    /// Length of one label (`T * 3`).
    pub fn label_len(&self) -> usize {
        self.label_len
    }
    /// Carrier of row `i`.
    pub fn carrier(&self, i: usize) -> Option<usize> {
        self.carrier.get(i).copied()
    }
    /// Row `i`: (cache row, label).
    pub fn row(&self, i: usize) -> Option<(&[f32], &[f32])> {
        (i < self.len()).then(|| {
            (
                &self.cache[i * self.cache_len..(i + 1) * self.cache_len],
                &self.labels[i * self.label_len..(i + 1) * self.label_len],
            )
        })
    }
    /// Contiguous row ranges per carrier: `(carrier, first row, rows)`, carriers with rows only.
    pub fn groups(&self) -> &[(usize, usize, usize)] {
        &self.groups
    }
}
