//! On-device adaptation of the adapter (router adapter, new expert, residual decoder, gate) with
//! the bundle's `adapter_train_step` graph, base weights frozen (paper Sec. 3.3-3.4, appendix
//! "Details of Online Adaptation"; `docs/adaptation.md`).
//!
//! ```text
//! reference velocities (odometry; ground truth + noise in replay) ─▶ labels::ReferenceTrack
//! pipeline windows ─▶ cache row (feat|skip1|skip2|logits) + L0 label ─▶ online::AdaptFeed
//!    ─▶ slots ─▶ adaptation thread: buffer::OnlineBuffer (FIFO, held-back rows)
//!                 learner::Learner::round(): scorer (mismatch 1 - w'_c) -> Top-M -> train_step
//!                 (Adam in the graph) -> guard on held-back rows -> theta mailbox, sink (checkpoint)
//!    ◀─ new theta swapped into the model between windows (never waiting)
//! ```
//!
//! - [`train_step::TrainStep`]: the train-step graph with its optimiser state (ping-pong buffers).
//! - [`scorer::MismatchScorer`]: the calibrated router over cached rows.
//! - [`buffer::OnlineBuffer`]: fixed-capacity labelled windows, Top-M selection.
//! - [`anchors::AnchorSet`]: source-domain windows labelled by the frozen base model (rehearsal
//!   and guard against forgetting).
//! - [`labels`]: reference samples, L0 labels, simulated references for replay.
//! - [`learner::Learner`]: one update round (selection, steps, guard, report); offline or online.
//! - [`offline::collect_windows`]: a recorded sequence's windows into a learner.
//! - [`online::OnlineAdaptation`] / [`online::AdaptFeed`]: the adaptation thread and the
//!   inference side's hand-over.
//! - [`sink::CheckpointSink`]: allocation-free atomic checkpoints from the loop.
//! - [`domain::DomainShift`]: synthetic target domains (mounting rotation + sensor errors).
//! - [`rng::SplitMix`]: deterministic randomness.
//!
//! After initialisation nothing here allocates on the inference path or in the update loop.

pub mod anchors;
pub mod buffer;
pub mod domain;
pub mod labels;
pub mod learner;
pub mod offline;
pub mod online;
pub mod rng;
pub mod scorer;
pub mod sink;
pub mod train_step;

pub use anchors::AnchorSet;
pub use buffer::{OnlineBuffer, Placement, RowMeta};
pub use domain::DomainShift;
pub use labels::{
    read_reference_csv, reference_from_gt, LabelError, RefSample, ReferenceFile, ReferenceNoise, ReferenceTrack,
    MAX_REFERENCE_GAP_S, REFERENCE_CSV_HEADER,
};
pub use learner::{GuardOutcome, Learner, LearnerConfig, RoundReport};
pub use online::{
    AdaptFeed, AdaptationStatus, FeedCounters, FeedEvent, FinishRounds, OnlineAdaptation, OnlineConfig, ThreadSetup,
    WorkerSummary,
};
pub use scorer::MismatchScorer;
pub use sink::CheckpointSink;
pub use train_step::{carrier_prior, TrainStep};
