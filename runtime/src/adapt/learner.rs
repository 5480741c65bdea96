//! One update round of router-guided adaptation, shared by the online thread and `mosaic adapt`.
//!
//! A round (paper Sec. 3.4 and appendix "Details of Online Adaptation"):
//! 1. recompute the mismatch `1 - w'_c` of every buffered train row with the current theta;
//! 2. keep the Top-M rows by mismatch (M = 64 by default; all rows when fewer);
//! 3. snapshot theta and the Adam state, and evaluate the loss on the held-back rows;
//! 4. run `epochs_per_round` passes of train steps over the Top-M rows in shuffled batches of B
//!    (the last batch of a pass wraps around to fill B rows);
//! 5. guard: evaluate the held-back loss again; if it got worse by more than
//!    `guard_tolerance * |before|`, restore the snapshot (theta, moments, step) and halve the
//!    learning rate for the next round (down to 1/8; restored step by step after accepted rounds).
//!
//! The round's report gives the selected-sample ratio (train rows whose mismatch exceeds
//! `mismatch_threshold`, i.e. weight on the expected carrier below 1 - threshold), losses and
//! timings. With source-domain anchors ([`Learner::set_anchors`], `super::anchors`) one anchor
//! step (an anchor batch of one carrier, labelled by the frozen base model, with that carrier's
//! prior) follows every `anchor_every` target steps, and the guard also rejects a round when the
//! anchor loss exceeds its value at the first round by more than `anchor_tolerance`.
//! No heap allocation after [`Learner::new`] and [`Learner::set_anchors`].

use std::time::Instant;

use crate::bundle::{Bundle, CARRIERS};
use crate::checkpoint::Checkpoint;
use crate::model::K;
use crate::onnx::OrtRuntime;
use crate::Error;

use super::anchors::AnchorSet;
use super::buffer::{OnlineBuffer, Placement, RowMeta};
use super::rng::SplitMix;
use super::scorer::MismatchScorer;
use super::train_step::{carrier_prior, TrainStep, PRIOR_ON};

/// Lower bound of the learning-rate factor after repeated rejections (three halvings): a run
/// of rejections slows learning down but never stops it.
pub const MIN_LR_SCALE: f32 = 0.125;

/// Settings of the learner (buffer sizes, selection, optimiser, guard).
#[derive(Debug, Clone, PartialEq)]
pub struct LearnerConfig {
    /// Expected carrier (index into [`CARRIERS`]): mismatch and the carrier prior.
    pub carrier: usize,
    /// Weight of the expected carrier in the prior q of the loss's KL term.
    pub prior_on: f32,
    /// Rows per round (Top-M by mismatch); 0 trains on every buffered row.
    pub top_m: usize,
    /// Passes over the Top-M rows per round.
    pub epochs_per_round: usize,
    /// Adam learning rate.
    pub lr: f32,
    /// A row counts as "selected" (high mismatch) when `1 - w'_c` exceeds this.
    pub mismatch_threshold: f32,
    /// Accept a round when the held-back loss rises by at most this fraction of its magnitude.
    pub guard_tolerance: f32,
    /// Learning-rate factor after a rejected round (and its inverse, capped at 1, after accepted ones).
    pub lr_backoff: f32,
    /// Train rows of the buffer (FIFO).
    pub capacity: usize,
    /// Held-back rows for the guard (FIFO); 0 disables the guard.
    pub held_back: usize,
    /// Every this-many-th ingested window is held back.
    pub held_back_every: usize,
    /// Train rows needed before a round runs (at least 1).
    pub min_train_rows: usize,
    /// Seed of the batch shuffling.
    pub seed: u64,
    /// With anchors: one anchor train step after every this-many target steps (0: the anchors
    /// only guard, they are not trained on).
    pub anchor_every: usize,
    /// With anchors: the guard rejects a round whose anchor loss is more than this above the
    /// anchor loss at the first round (loss units of the train-step graph: NLL + MSE in (m/s)^2
    /// + 0.1 KL per window; the base model's own output scores the minimum).
    pub anchor_tolerance: f32,
    /// With anchors: apply `anchor_tolerance` to each carrier's anchors alone as well, so a round
    /// that harms one source carrier while the mean holds is rejected too. Off by default: on the
    /// adaptation demonstration it kept 5 rounds instead of 8, the target gain fell from -35.7 %
    /// to -10.1 % and the source change from +8.5 % (median +19 %) to +1.9 % (median +9 %).
    pub anchor_per_carrier: bool,
}

impl Default for LearnerConfig {
    fn default() -> Self {
        Self {
            carrier: 3,
            prior_on: PRIOR_ON,
            top_m: 64,
            epochs_per_round: 1,
            lr: 1e-3,
            mismatch_threshold: 0.2,
            guard_tolerance: 0.0,
            lr_backoff: 0.5,
            capacity: 256,
            held_back: 16,
            held_back_every: 8,
            min_train_rows: 8,
            seed: 1,
            anchor_every: 1,
            anchor_tolerance: 0.6,
            anchor_per_carrier: false,
        }
    }
}

/// What the guard decided.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum GuardOutcome {
    /// The new theta was kept.
    #[default]
    Accepted,
    /// The held-back loss got worse: the previous theta was restored.
    Rejected,
    /// A train step produced non-finite values: the previous theta was restored.
    RejectedNonFinite,
    /// The target held-back loss was fine but the source anchors' loss rose past the tolerance:
    /// the previous theta was restored.
    RejectedSource,
    /// No held-back rows yet: the new theta was kept unchecked.
    Unchecked,
}

impl GuardOutcome {
    /// True when the round's theta was kept.
    pub fn kept(self) -> bool {
        matches!(self, Self::Accepted | Self::Unchecked)
    }
}

/// Report of one update round.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct RoundReport {
    /// Round number (0-based).
    pub round: u32,
    /// Train / held-back rows in the buffer at the round's start.
    pub train_rows: u32,
    pub held_rows: u32,
    /// Train rows ingested since the previous round.
    pub new_rows: u32,
    /// Train rows whose mismatch exceeded the threshold at the round's start.
    pub selected: u32,
    /// `selected / train_rows`.
    pub selected_ratio: f32,
    /// The same ratio among the new rows (`None` without new rows).
    pub new_selected_ratio: Option<f32>,
    /// Mean mismatch of the train rows.
    pub mean_mismatch: f32,
    /// Rows trained on (Top-M).
    pub top_m: u32,
    /// Train steps run.
    pub steps: u32,
    /// Mean train-step loss (each at its input theta).
    pub train_loss: f32,
    /// Held-back loss before and after the round's steps.
    pub held_loss_before: Option<f32>,
    pub held_loss_after: Option<f32>,
    /// Anchor (source-domain) loss at the first round, and after this round's steps.
    pub anchor_loss_ref: Option<f32>,
    pub anchor_loss_after: Option<f32>,
    /// Anchor train steps run.
    pub anchor_steps: u32,
    pub guard: GuardOutcome,
    /// Learning rate used.
    pub lr: f32,
    /// Adam steps after the round (after a rejection: restored count).
    pub adam_step: u64,
    /// Version of the kept theta (incremented by every kept round).
    pub theta_version: u64,
    /// Time spent scoring, training, guarding, and in total, s.
    pub score_time_s: f64,
    pub train_time_s: f64,
    pub guard_time_s: f64,
    pub round_time_s: f64,
    /// Slowest train step of the round, s.
    pub max_step_time_s: f64,
}

/// The adaptation state: train step, mismatch scorer, buffer, guard snapshot.
#[derive(Debug)]
pub struct Learner {
    cfg: LearnerConfig,
    ts: TrainStep,
    scorer: MismatchScorer,
    buf: OnlineBuffer,
    order: Vec<u32>,
    snap_theta: Vec<f32>,
    snap_m: Vec<f32>,
    snap_v: Vec<f32>,
    rng: SplitMix,
    rounds: u32,
    version: u64,
    lr_scale: f32,
    anchors: Option<AnchorSet>,
    anchor_next: usize,
    anchor_ref: Option<f32>,
    /// Per anchor group (carrier): loss at the first round (NaN: no such group).
    anchor_ref_groups: [f32; K],
}

impl Learner {
    /// Opens the train-step and router graphs and allocates the buffer and every scratch array.
    pub fn new(rt: &OrtRuntime, bundle: &Bundle, cfg: LearnerConfig) -> Result<Self, Error> {
        if cfg.carrier >= K {
            return Err(Error::Config(format!("carrier index {} out of range (carriers {CARRIERS:?})", cfg.carrier)));
        }
        let lr_ok = cfg.lr.is_finite() && cfg.lr > 0.0;
        let backoff_ok = cfg.lr_backoff > 0.0 && cfg.lr_backoff <= 1.0;
        if !lr_ok || !backoff_ok {
            return Err(Error::Config(format!(
                "lr {} must be > 0 and lr_backoff {} in (0, 1]",
                cfg.lr, cfg.lr_backoff
            )));
        }
        if !(0.0..1.0).contains(&cfg.prior_on) || cfg.prior_on < 0.25 {
            return Err(Error::Config(format!("prior_on {} must be in [0.25, 1)", cfg.prior_on)));
        }
        let tolerance_ok = cfg.guard_tolerance.is_finite()
            && cfg.guard_tolerance >= 0.0
            && cfg.anchor_tolerance.is_finite()
            && cfg.anchor_tolerance >= 0.0;
        if cfg.epochs_per_round == 0 || !tolerance_ok {
            return Err(Error::Config(
                "epochs_per_round must be >= 1, guard_tolerance and anchor_tolerance >= 0".into(),
            ));
        }
        let mut ts = TrainStep::new(rt, bundle)?;
        ts.set_carrier_prior(&carrier_prior(cfg.carrier, cfg.prior_on))?;
        let scorer = MismatchScorer::new(rt, bundle)?;
        let buf = OnlineBuffer::new(ts.cache_len(), ts.label_len(), cfg.capacity, cfg.held_back, cfg.held_back_every)?;
        let p = ts.theta_len();
        Ok(Self {
            order: Vec::with_capacity(cfg.capacity),
            snap_theta: vec![0.0; p],
            snap_m: vec![0.0; p],
            snap_v: vec![0.0; p],
            rng: SplitMix::new(cfg.seed),
            rounds: 0,
            version: 0,
            lr_scale: 1.0,
            anchors: None,
            anchor_next: 0,
            anchor_ref: None,
            anchor_ref_groups: [f32::NAN; K],
            cfg,
            ts,
            scorer,
            buf,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &LearnerConfig {
        &self.cfg
    }
    /// The buffer.
    pub fn buffer(&self) -> &OnlineBuffer {
        &self.buf
    }
    /// The train-step runner (theta, moments, step).
    pub fn train_step(&self) -> &TrainStep {
        &self.ts
    }
    /// Current theta.
    pub fn theta(&self) -> &[f32] {
        self.ts.theta()
    }
    /// Rounds run.
    pub fn rounds(&self) -> u32 {
        self.rounds
    }
    /// Version of the kept theta (0 = the starting theta).
    pub fn theta_version(&self) -> u64 {
        self.version
    }
    /// Whether the buffer holds enough train rows for a round.
    pub fn ready(&self) -> bool {
        self.buf.train_len() >= self.cfg.min_train_rows.max(1)
    }

    /// Keeps source-domain anchors beside the buffer (trained on and guarded, see the module
    /// documentation). Their rows must match the train-step graph.
    pub fn set_anchors(&mut self, anchors: AnchorSet) -> Result<(), Error> {
        if anchors.cache_len() != self.ts.cache_len() || anchors.label_len() != self.ts.label_len() {
            return Err(Error::Contract(format!(
                "anchor rows of {} / {} values, the train step takes {} / {}",
                anchors.cache_len(),
                anchors.label_len(),
                self.ts.cache_len(),
                self.ts.label_len()
            )));
        }
        self.anchors = (!anchors.is_empty()).then_some(anchors);
        self.anchor_ref = None;
        self.anchor_ref_groups = [f32::NAN; K];
        Ok(())
    }
    /// Attaches the bundle's anchors when it has them ([`AnchorSet::from_bundle`]); returns how
    /// many rows were attached (0 without anchors).
    pub fn use_bundle_anchors(&mut self, rt: &OrtRuntime, bundle: &Bundle) -> Result<usize, Error> {
        match AnchorSet::from_bundle(rt, bundle)? {
            Some(a) => {
                self.set_anchors(a)?;
                Ok(self.anchor_count())
            }
            None => Ok(0),
        }
    }
    /// Number of anchor rows (0 without anchors).
    pub fn anchor_count(&self) -> usize {
        self.anchors.as_ref().map_or(0, AnchorSet::len)
    }

    /// Loads anchor batch `k` (round-robin over the carriers, then over each carrier's rows) and
    /// sets that carrier's prior. The caller restores the expected carrier's prior.
    fn load_anchor_batch(&mut self, k: usize) -> Result<bool, Error> {
        let Some(a) = self.anchors.as_ref() else { return Ok(false) };
        let groups = a.groups();
        if groups.is_empty() {
            return Ok(false);
        }
        let (c, first, n) = groups[k % groups.len()];
        let b = self.ts.batch();
        let start = (k / groups.len()) * b;
        for j in 0..b {
            let (cache, label) =
                a.row(first + (start + j) % n).ok_or_else(|| Error::Contract("anchor row out of range".into()))?;
            self.ts.set_row(j, cache, label)?;
        }
        self.ts.set_carrier_prior(&carrier_prior(c, self.cfg.prior_on))?;
        Ok(true)
    }

    fn restore_prior(&mut self) -> Result<(), Error> {
        self.ts.set_carrier_prior(&carrier_prior(self.cfg.carrier, self.cfg.prior_on))
    }

    /// Mean loss over every anchor row (each carrier's batches with its own prior) at the current
    /// theta; `None` without anchors.
    pub fn anchor_loss(&mut self) -> Result<Option<f32>, Error> {
        let mut per_group = [f32::NAN; K];
        self.anchor_losses(&mut per_group)
    }

    /// [`Self::anchor_loss`], and each anchor group's (carrier's) mean batch loss in `per_group`
    /// (NaN for groups that do not exist).
    pub fn anchor_losses(&mut self, per_group: &mut [f32; K]) -> Result<Option<f32>, Error> {
        per_group.fill(f32::NAN);
        let Some(a) = self.anchors.as_ref() else { return Ok(None) };
        // A copy on the stack (at most K entries): the loop below needs `self` mutably.
        let groups: heapless::Vec<(usize, usize, usize), K> = a.groups().iter().copied().collect();
        let b = self.ts.batch();
        let (mut sum, mut count) = (0f64, 0u32);
        for (gi, &(_, _, n)) in groups.iter().enumerate() {
            let (mut g_sum, mut g_count) = (0f64, 0u32);
            for batch in 0..n.div_ceil(b) {
                self.load_anchor_batch(gi + batch * groups.len())?;
                g_sum += f64::from(self.ts.evaluate()?);
                g_count += 1;
            }
            if let (Some(slot), true) = (per_group.get_mut(gi), g_count > 0) {
                *slot = (g_sum / f64::from(g_count)) as f32;
            }
            sum += g_sum;
            count += g_count;
        }
        self.restore_prior()?;
        Ok((count > 0).then(|| (sum / f64::from(count)) as f32))
    }

    /// Starts from a checkpoint's theta, Adam state and step.
    pub fn resume(&mut self, ck: &Checkpoint) -> Result<(), Error> {
        self.ts.set_state(&ck.theta, &ck.adam_m, &ck.adam_v, ck.step)
    }

    /// Copies the current state into `ck` (its vectors must already have length P; no allocation).
    pub fn export_into(&self, ck: &mut Checkpoint) -> Result<(), Error> {
        let p = self.ts.theta_len();
        if ck.theta.len() != p || ck.adam_m.len() != p || ck.adam_v.len() != p {
            return Err(Error::Config(format!("checkpoint buffers hold {} values, theta has {p}", ck.theta.len())));
        }
        ck.theta.copy_from_slice(self.ts.theta());
        ck.adam_m.copy_from_slice(self.ts.adam_m());
        ck.adam_v.copy_from_slice(self.ts.adam_v());
        ck.step = self.ts.step();
        Ok(())
    }

    /// Adds a labelled window to the buffer.
    pub fn ingest(
        &mut self,
        cache: &[f32],
        label: &[f32],
        t_end_ns: i64,
        mismatch_at_capture: f32,
    ) -> Result<Placement, Error> {
        let meta = RowMeta {
            t_end_ns,
            mismatch_at_capture,
            mismatch: mismatch_at_capture,
            ingest_round: self.rounds,
            ..RowMeta::default()
        };
        self.buf.push(cache, label, meta)
    }

    /// Loads batch rows from `ids[start..]`, wrapping around to fill the batch.
    fn load_batch(&mut self, ids_are_order: bool, start: usize) -> Result<(), Error> {
        let b = self.ts.batch();
        for k in 0..b {
            let id = if ids_are_order {
                self.order[(start + k) % self.order.len()] as usize
            } else {
                let held = self.buf.held_ids();
                held.start + (start + k) % held.len()
            };
            let (cache, label, _) =
                self.buf.row(id).ok_or_else(|| Error::Contract(format!("buffer row {id} is empty")))?;
            self.ts.set_row(k, cache, label)?;
        }
        Ok(())
    }

    /// Mean loss over the held-back rows at the current theta (`None` without held-back rows).
    pub fn held_back_loss(&mut self) -> Result<Option<f32>, Error> {
        let n = self.buf.held_len();
        if n == 0 {
            return Ok(None);
        }
        let b = self.ts.batch();
        let batches = n.div_ceil(b);
        let mut sum = 0f64;
        for i in 0..batches {
            self.load_batch(false, i * b)?;
            sum += f64::from(self.ts.evaluate()?);
        }
        Ok(Some((sum / batches as f64) as f32))
    }

    /// Runs one update round (see the module documentation).
    pub fn round(&mut self) -> Result<RoundReport, Error> {
        if !self.ready() {
            return Err(Error::Config(format!(
                "an update round needs {} train rows, the buffer has {}",
                self.cfg.min_train_rows.max(1),
                self.buf.train_len()
            )));
        }
        let t_round = Instant::now();
        let mut rep = RoundReport { round: self.rounds, ..RoundReport::default() };
        let n = self.buf.train_len();
        rep.train_rows = n as u32;
        rep.held_rows = self.buf.held_len() as u32;

        // 1. Mismatch with the calibrated router at the current theta.
        self.scorer.set_theta(self.ts.theta())?;
        let (mut sum, mut new_rows, mut new_sel) = (0f64, 0u32, 0u32);
        for id in 0..n {
            let m = match self.buf.row(id) {
                Some((cache, _, _)) => self.scorer.mismatch(cache, self.cfg.carrier)?,
                None => continue,
            };
            let Some(meta) = self.buf.meta_mut(id) else { continue };
            meta.mismatch = m;
            let high = m > self.cfg.mismatch_threshold;
            if high {
                rep.selected += 1;
            }
            if meta.ingest_round == self.rounds {
                new_rows += 1;
                new_sel += u32::from(high);
            }
            sum += f64::from(m);
        }
        rep.selected_ratio = rep.selected as f32 / n as f32;
        rep.mean_mismatch = (sum / n as f64) as f32;
        rep.new_rows = new_rows;
        rep.new_selected_ratio = (new_rows > 0).then(|| new_sel as f32 / new_rows as f32);
        rep.score_time_s = t_round.elapsed().as_secs_f64();

        // 2. Top-M.
        self.buf.select_top_m(self.cfg.top_m, &mut self.order)?;
        rep.top_m = self.order.len() as u32;
        for k in 0..self.order.len() {
            let id = self.order[k] as usize;
            if let Some(meta) = self.buf.meta_mut(id) {
                meta.times_selected += 1;
            }
        }

        // 3. Snapshot and held-back loss before.
        let t_guard = Instant::now();
        self.snap_theta.copy_from_slice(self.ts.theta());
        self.snap_m.copy_from_slice(self.ts.adam_m());
        self.snap_v.copy_from_slice(self.ts.adam_v());
        let snap_step = self.ts.step();
        rep.held_loss_before = self.held_back_loss()?;
        if self.anchor_ref.is_none() {
            let mut per_group = [f32::NAN; K];
            self.anchor_ref = self.anchor_losses(&mut per_group)?;
            self.anchor_ref_groups = per_group;
        }
        rep.anchor_loss_ref = self.anchor_ref;
        let mut guard_time = t_guard.elapsed().as_secs_f64();

        // 4. Train.
        let t_train = Instant::now();
        let lr = self.cfg.lr * self.lr_scale;
        rep.lr = lr;
        let b = self.ts.batch();
        let mut loss_sum = 0f64;
        let mut non_finite = false;
        'epochs: for _ in 0..self.cfg.epochs_per_round {
            self.rng.shuffle(&mut self.order);
            let steps = self.order.len().div_ceil(b);
            for s in 0..steps {
                let t_step = Instant::now();
                self.load_batch(true, s * b)?;
                match self.ts.train(lr)? {
                    Some(l) => loss_sum += f64::from(l),
                    None => {
                        non_finite = true;
                        break 'epochs;
                    }
                }
                rep.steps += 1;
                rep.max_step_time_s = rep.max_step_time_s.max(t_step.elapsed().as_secs_f64());
                let every = self.cfg.anchor_every;
                if every > 0
                    && (rep.steps as usize).is_multiple_of(every)
                    && self.load_anchor_batch(self.anchor_next)?
                {
                    self.anchor_next = self.anchor_next.wrapping_add(1);
                    let out = self.ts.train(lr);
                    self.restore_prior()?;
                    if out?.is_none() {
                        non_finite = true;
                        break 'epochs;
                    }
                    rep.anchor_steps += 1;
                }
            }
        }
        rep.train_loss = if rep.steps > 0 { (loss_sum / f64::from(rep.steps)) as f32 } else { f32::NAN };
        rep.train_time_s = t_train.elapsed().as_secs_f64();

        // 5. Guard.
        let t_guard = Instant::now();
        rep.guard = if non_finite {
            GuardOutcome::RejectedNonFinite
        } else {
            rep.held_loss_after = self.held_back_loss()?;
            let mut per_group = [f32::NAN; K];
            rep.anchor_loss_after = self.anchor_losses(&mut per_group)?;
            let tol = self.cfg.anchor_tolerance;
            let groups_ok = self
                .anchor_ref_groups
                .iter()
                .zip(per_group.iter())
                .all(|(r, a)| !self.cfg.anchor_per_carrier || r.is_nan() || (a.is_finite() && *a <= r + tol));
            let source_ok = match (self.anchor_ref, rep.anchor_loss_after) {
                (Some(r), Some(after)) => after.is_finite() && after <= r + tol && groups_ok,
                _ => true,
            };
            let target = match (rep.held_loss_before, rep.held_loss_after) {
                (Some(before), Some(after)) => {
                    if after.is_finite() && after <= before + self.cfg.guard_tolerance * before.abs() {
                        GuardOutcome::Accepted
                    } else {
                        GuardOutcome::Rejected
                    }
                }
                _ => GuardOutcome::Unchecked,
            };
            if target.kept() && !source_ok {
                GuardOutcome::RejectedSource
            } else {
                target
            }
        };
        if rep.guard.kept() {
            self.version += 1;
            self.lr_scale = (self.lr_scale / self.cfg.lr_backoff).min(1.0);
        } else {
            self.ts.set_state(&self.snap_theta, &self.snap_m, &self.snap_v, snap_step)?;
            self.lr_scale = (self.lr_scale * self.cfg.lr_backoff).max(MIN_LR_SCALE);
        }
        guard_time += t_guard.elapsed().as_secs_f64();
        rep.guard_time_s = guard_time;
        rep.adam_step = self.ts.step();
        rep.theta_version = self.version;
        self.rounds += 1;
        rep.round_time_s = t_round.elapsed().as_secs_f64();
        Ok(rep)
    }
}
