//! Online adaptation beside the live pipeline: an adaptation thread that trains while the
//! inference path keeps running, and the inference side's feed into it.
//!
//! ```text
//! inference thread (real time)                         adaptation thread
//!   Pipeline::push(sample)                               loop:
//!   AdaptFeed::push_reference(ref)                         ingest READY slots -> OnlineBuffer
//!   AdaptFeed::after_push(&mut pipeline):                  Learner::round(): mismatch, Top-M,
//!     new window? cache row -> free slot (FILLING)           train steps, guard
//!     labels ready? slot -> READY  ───── slots ─────▶      kept? publish theta -> mailbox,
//!     new theta? try_lock mailbox -> set_theta ◀─ mailbox ─  checkpoint (atomic)
//! ```
//!
//! - **Slots**: a fixed set of staging rows (cache row + label + times), allocated at start. Each
//!   has an atomic state (free, filling, ready, taken) that hands ownership from one thread to
//!   the other; its data sits behind a mutex that only the current owner ever locks, so the
//!   inference side's `try_lock` always succeeds at once and never waits. When every slot is
//!   busy the window is dropped and counted; slots must cover a round's duration (8 slots at one
//!   window per 1.25 s cover 10 s).
//! - **Mailbox**: a theta buffer behind a mutex plus an atomic version. The adaptation thread
//!   copies a kept theta in (it may wait for the lock); the inference side polls the version and
//!   copies the theta into the model with `try_lock` between windows: if the lock is busy it
//!   tries again after the next sample. The inference path never blocks on training.
//! - Both threads run their own ONNX Runtime sessions from the same [`OrtRuntime`] (one global
//!   thread pool); a session is only ever used by the thread that owns it.
//!
//! Neither side allocates after [`OnlineAdaptation::start`]: not the feed (`after_push`,
//! `push_reference`), not the update loop (ingest, rounds, publishing, checkpoint writes).
//! Checked by `runtime/tests/adapt_no_alloc_*.rs`.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, AtomicU8, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::bundle::{sha256_file, Bundle, CARRIERS};
use crate::checkpoint::Checkpoint;
use crate::inference_worker::InferenceWorker;
use crate::onnx::OrtRuntime;
use crate::pipeline::{Pipeline, WindowInfo};
use crate::Error;

use super::labels::{LabelError, RefSample, ReferenceTrack};
use super::learner::{Learner, LearnerConfig, RoundReport};
use super::sink::CheckpointSink;

const FREE: u8 = 0;
const FILLING: u8 = 1;
const READY: u8 = 2;
const TAKEN: u8 = 3;

/// Most staging slots (the pending list is a fixed array of this size).
pub const MAX_SLOTS: usize = 64;

/// Settings of online adaptation.
#[derive(Debug, Clone)]
pub struct OnlineConfig {
    /// Buffer, selection, optimiser and guard settings.
    pub learner: LearnerConfig,
    /// Staging slots between the threads (2..=64).
    pub slots: usize,
    /// Reference samples kept for labelling (at 200 Hz, 4096 = 20 s).
    pub reference_capacity: usize,
    /// Largest gap between reference samples inside a window, s.
    pub max_reference_gap_s: f64,
    /// A captured window whose labels are still missing this long after a newer window ended is
    /// dropped (reference lagging or lost), s.
    pub max_label_wait_s: f64,
    /// Checkpoint file written after kept rounds (atomically), and loaded at start when it exists.
    pub checkpoint: Option<PathBuf>,
    /// Start from `checkpoint` when the file exists (otherwise from the bundle's theta_init).
    pub resume: bool,
    /// Write the checkpoint after every this-many kept rounds (>= 1).
    pub checkpoint_every: u32,
    /// Stop after this many rounds (`None`: run until stopped).
    pub max_rounds: Option<u32>,
    /// Least time between the starts of two rounds (0: back to back).
    pub min_round_interval: Duration,
    /// Sleep of the adaptation thread while it has nothing to do.
    pub idle_sleep: Duration,
    /// Round reports kept for readers (oldest dropped beyond).
    pub report_capacity: usize,
    /// Use the bundle's source-domain anchors when it has them (`super::anchors`).
    pub anchors: bool,
    /// Run first on the adaptation thread (e.g. to lower its scheduling priority below the
    /// inference thread's, as the C interface does, or to keep it off a real-time CPU, as `mosaic
    /// serve --cpu` does); `None`: nothing.
    pub thread_setup: Option<ThreadSetup>,
}

/// What the adaptation thread runs first ([`OnlineConfig::thread_setup`]): any closure, shared so
/// that the settings stay `Clone`.
#[derive(Clone)]
pub struct ThreadSetup(Arc<dyn Fn() + Send + Sync>);

impl ThreadSetup {
    pub fn new(f: impl Fn() + Send + Sync + 'static) -> Self {
        Self(Arc::new(f))
    }
}

impl std::fmt::Debug for ThreadSetup {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("ThreadSetup(..)")
    }
}

impl Default for OnlineConfig {
    fn default() -> Self {
        Self {
            learner: LearnerConfig::default(),
            slots: 8,
            reference_capacity: 4096,
            max_reference_gap_s: super::labels::MAX_REFERENCE_GAP_S,
            max_label_wait_s: 3.0,
            checkpoint: None,
            resume: true,
            checkpoint_every: 1,
            max_rounds: None,
            min_round_interval: Duration::ZERO,
            idle_sleep: Duration::from_millis(10),
            report_capacity: 4096,
            anchors: true,
            thread_setup: None,
        }
    }
}

#[derive(Debug)]
struct SlotData {
    cache: Vec<f32>,
    label: Vec<f32>,
    t0_ns: i64,
    t_end_ns: i64,
    mismatch: f32,
}

#[derive(Debug)]
struct Slot {
    state: AtomicU8,
    seq: AtomicU64,
    data: Mutex<SlotData>,
}

#[derive(Debug)]
struct Mailbox {
    theta: Vec<f32>,
    version: u64,
}

#[derive(Debug)]
struct ReportLog {
    ring: Vec<RoundReport>,
    cap: usize,
    total: u64,
}

impl ReportLog {
    fn push(&mut self, r: RoundReport) {
        if self.cap == 0 {
            return;
        }
        if self.ring.len() < self.cap {
            self.ring.push(r);
        } else {
            let i = (self.total % self.cap as u64) as usize;
            self.ring[i] = r;
        }
        self.total += 1;
    }

    /// Kept reports, oldest first.
    fn ordered(&self) -> Vec<RoundReport> {
        if self.ring.len() < self.cap {
            return self.ring.clone();
        }
        let start = (self.total % self.cap as u64) as usize;
        self.ring[start..].iter().chain(&self.ring[..start]).copied().collect()
    }
}

#[derive(Debug)]
struct Shared {
    slots: Vec<Slot>,
    mailbox: Mutex<Mailbox>,
    published: AtomicU64,
    reports: Mutex<ReportLog>,
    stop: AtomicBool,
    round_limit: AtomicU32,
    rounds_done: AtomicU32,
    ingested: AtomicU64,
    round_errors: AtomicU64,
    running: AtomicBool,
    in_round: AtomicBool,
    last_error: Mutex<Option<String>>,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    // A panic while holding these locks cannot leave their plain data inconsistent.
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

/// Counters of the inference side.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct FeedCounters {
    /// Windows the pipeline ran while the feed watched.
    pub windows_seen: u64,
    /// Windows handed to the adaptation thread (labels complete).
    pub windows_queued: u64,
    /// Windows dropped: no free slot (adaptation thread behind).
    pub dropped_no_slot: u64,
    /// Windows dropped: the reference had a gap inside them.
    pub dropped_reference_gap: u64,
    /// Windows dropped: they started before the oldest reference sample kept.
    pub dropped_reference_too_old: u64,
    /// Windows dropped: labels still missing `max_label_wait_s` after a newer window.
    pub dropped_label_timeout: u64,
    /// Windows dropped: the model's cache row could not be written.
    pub capture_errors: u64,
    /// Reference samples kept / refused.
    pub reference_accepted: u64,
    pub reference_rejected: u64,
    /// New thetas swapped into the model.
    pub theta_swaps: u64,
    /// Polls that found the mailbox busy (retried after the next sample).
    pub theta_swap_deferred: u64,
}

/// What [`AdaptFeed::after_push`] did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FeedEvent {
    /// A new window was captured into a slot.
    pub captured: bool,
    /// Windows whose labels completed (handed over).
    pub queued: u32,
    /// A new theta was swapped into the model (its version).
    pub swapped: Option<u64>,
}

/// The inference side: references in, windows out, new thetas in. Lives on the pipeline's thread.
#[derive(Debug)]
pub struct AdaptFeed {
    shared: Arc<Shared>,
    track: ReferenceTrack,
    pending: heapless::Vec<u16, MAX_SLOTS>,
    next_slot: usize,
    seq: u64,
    last_windows: u64,
    newest_t_end_ns: i64,
    applied_version: u64,
    window: usize,
    dt_ns: i64,
    max_wait_ns: i64,
    counters: FeedCounters,
}

impl AdaptFeed {
    /// Adds a reference sample (velocity and yaw of the IMU body, reference world frame).
    /// Non-finite or out-of-order samples are refused and counted.
    pub fn push_reference(&mut self, r: RefSample) -> bool {
        let ok = self.track.push(r);
        if ok {
            self.counters.reference_accepted += 1;
        } else {
            self.counters.reference_rejected += 1;
        }
        ok
    }

    /// Counters so far.
    pub fn counters(&self) -> FeedCounters {
        self.counters
    }

    /// Version of the theta last swapped into the model (`None` before the first swap).
    pub fn applied_version(&self) -> Option<u64> {
        (self.applied_version != u64::MAX).then_some(self.applied_version)
    }

    /// Call after every [`Pipeline::push`]: captures a window the push ran, completes pending
    /// labels, and swaps in a new theta when one is published (between windows, never waiting).
    /// The pipeline's model must have its adapter graphs open.
    pub fn after_push<const N: usize>(&mut self, p: &mut Pipeline<N>) -> Result<FeedEvent, Error> {
        let mut ev = FeedEvent::default();
        let windows = p.counters().windows;
        if windows != self.last_windows {
            self.last_windows = windows;
            self.counters.windows_seen += 1;
            ev.captured = self.capture(p);
        }
        if !self.pending.is_empty() {
            ev.queued = self.complete_pending();
        }
        ev.swapped = self.poll_theta(p)?;
        Ok(ev)
    }

    /// [`AdaptFeed::after_push`] for a pipeline whose network runs on an [`InferenceWorker`]
    /// (made with [`InferenceWorker::with_cache_capture`]): call it after every push, after
    /// [`InferenceWorker::poll_apply`]. Captures the window the worker's last applied result was
    /// for (its cache row comes with the result), completes pending labels, and offers a new
    /// theta to the worker, which swaps it in before its next window (never waiting).
    pub fn after_worker_apply<const N: usize>(
        &mut self,
        p: &Pipeline<N>,
        worker: &mut InferenceWorker,
    ) -> Result<FeedEvent, Error> {
        let mut ev = FeedEvent::default();
        if let (Some(info), Some(row)) = (p.last_window(), worker.take_applied_cache_row()) {
            self.counters.windows_seen += 1;
            ev.captured = self.capture_row(info, |dst| {
                dst.len() == row.len() && {
                    dst.copy_from_slice(row);
                    true
                }
            });
        }
        if !self.pending.is_empty() {
            ev.queued = self.complete_pending();
        }
        ev.swapped = self.offer_theta(worker);
        Ok(ev)
    }

    fn capture<const N: usize>(&mut self, p: &Pipeline<N>) -> bool {
        let (Some(info), Some(model)) = (p.last_window(), p.model()) else { return false };
        self.capture_row(info, |dst| model.write_cache_row(dst).is_ok())
    }

    /// Takes a free slot for the window `info` and fills its cache row with `write` (false: the
    /// row could not be written).
    fn capture_row(&mut self, info: WindowInfo, write: impl FnOnce(&mut [f32]) -> bool) -> bool {
        self.newest_t_end_ns = self.newest_t_end_ns.max(info.t_end_ns);
        let n = self.shared.slots.len();
        let mut found = None;
        for k in 0..n {
            let i = (self.next_slot + k) % n;
            if self.shared.slots[i].state.compare_exchange(FREE, FILLING, Ordering::Acquire, Ordering::Relaxed).is_ok()
            {
                found = Some(i);
                break;
            }
        }
        let Some(i) = found else {
            self.counters.dropped_no_slot += 1;
            return false;
        };
        self.next_slot = (i + 1) % n;
        let slot = &self.shared.slots[i];
        let ok = match slot.data.try_lock() {
            Ok(mut d) => {
                let wrote = write(&mut d.cache);
                d.t_end_ns = info.t_end_ns;
                d.t0_ns = info.t_end_ns - (self.window as i64 - 1) * self.dt_ns;
                d.mismatch = info.mismatch;
                wrote
            }
            Err(_) => false,
        };
        if !ok || self.pending.push(i as u16).is_err() {
            slot.state.store(FREE, Ordering::Release);
            self.counters.capture_errors += 1;
            return false;
        }
        slot.seq.store(self.seq, Ordering::Relaxed);
        self.seq += 1;
        true
    }

    fn complete_pending(&mut self) -> u32 {
        let Self { shared, track, pending, counters, window, dt_ns, max_wait_ns, newest_t_end_ns, .. } = self;
        let mut queued = 0u32;
        pending.retain(|&i| {
            let slot = &shared.slots[i as usize];
            let result = match slot.data.try_lock() {
                Ok(mut d) => {
                    let (t0, t_end) = (d.t0_ns, d.t_end_ns);
                    match track.fill_labels(t0, *dt_ns, *window, &mut d.label) {
                        Ok(_) => Ok(()),
                        Err(LabelError::NotYet) if *newest_t_end_ns - t_end <= *max_wait_ns => return true,
                        Err(LabelError::NotYet) => Err(&mut counters.dropped_label_timeout),
                        Err(LabelError::Gap) => Err(&mut counters.dropped_reference_gap),
                        Err(LabelError::TooOld) => Err(&mut counters.dropped_reference_too_old),
                        Err(LabelError::BadLength) => Err(&mut counters.capture_errors),
                    }
                }
                // Only this thread locks a FILLING slot; treat the impossible as a capture error.
                Err(_) => Err(&mut counters.capture_errors),
            };
            match result {
                Ok(()) => {
                    slot.state.store(READY, Ordering::Release);
                    counters.windows_queued += 1;
                    queued += 1;
                }
                Err(c) => {
                    *c += 1;
                    slot.state.store(FREE, Ordering::Release);
                }
            }
            false
        });
        queued
    }

    /// The worker-side [`AdaptFeed::poll_theta`]: a published theta goes into the worker's
    /// mailbox (it swaps it in before its next window).
    fn offer_theta(&mut self, worker: &InferenceWorker) -> Option<u64> {
        let mb = new_theta(&self.shared, self.applied_version, &mut self.counters)?;
        if !worker.offer_theta(&mb.theta) {
            self.counters.theta_swap_deferred += 1;
            return None;
        }
        self.applied_version = mb.version;
        self.counters.theta_swaps += 1;
        Some(mb.version)
    }

    fn poll_theta<const N: usize>(&mut self, p: &mut Pipeline<N>) -> Result<Option<u64>, Error> {
        let Some(mb) = new_theta(&self.shared, self.applied_version, &mut self.counters) else { return Ok(None) };
        let model =
            p.model_mut().ok_or_else(|| Error::Config("online adaptation needs a pipeline with a model".into()))?;
        if !model.adapter_enabled() {
            model.set_adapter_enabled(true)?;
        }
        model.set_theta(&mb.theta)?;
        self.applied_version = mb.version;
        self.counters.theta_swaps += 1;
        Ok(Some(mb.version))
    }
}

/// The mailbox, when it holds a theta newer than `applied_version` and is free right now (a
/// busy mailbox is counted as a deferred swap and tried again at the next sample).
fn new_theta<'a>(
    shared: &'a Shared,
    applied_version: u64,
    counters: &mut FeedCounters,
) -> Option<std::sync::MutexGuard<'a, Mailbox>> {
    if shared.published.load(Ordering::Acquire) == applied_version {
        return None;
    }
    let mb = shared.mailbox.try_lock().ok();
    if mb.is_none() {
        counters.theta_swap_deferred += 1;
    }
    mb
}

/// What the adaptation thread hands back when it ends.
#[derive(Debug)]
pub struct WorkerSummary {
    /// The learner with its final state (theta, Adam moments, buffer).
    pub learner: Learner,
    /// Rounds run.
    pub rounds: u32,
    /// Windows ingested into the buffer.
    pub ingested: u64,
    /// Rounds that failed with an error (the thread went on).
    pub round_errors: u64,
    /// Checkpoint writes that succeeded / failed.
    pub checkpoint_writes: u64,
    pub checkpoint_failures: u64,
    /// The last error message, if any.
    pub last_error: Option<String>,
}

/// Where online adaptation stands, for status documents (`mosaic serve --stats-json`, the C
/// interface's status).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct AdaptationStatus {
    /// Whether the adaptation thread is still running.
    pub running: bool,
    /// Rounds finished, and those whose theta was kept.
    pub rounds: u32,
    pub rounds_kept: usize,
    /// Windows ingested into the learner's buffer.
    pub windows_ingested: u64,
    /// Version of the adapter in use (`None` before the first swap).
    pub theta_version: Option<u64>,
    /// The checkpoint it resumed from, if any.
    pub resumed_from: Option<String>,
    /// The inference side's counters.
    pub feed: FeedCounters,
    /// The last round's report.
    pub last_round: Option<RoundReport>,
}

/// The adaptation thread and its controls.
#[derive(Debug)]
pub struct OnlineAdaptation {
    shared: Arc<Shared>,
    thread: Option<JoinHandle<WorkerSummary>>,
    resumed_from: Option<PathBuf>,
    /// The learner's `min_train_rows` and the share it holds back (every `held_back_every`-th
    /// window when `held_back` > 0, as `OnlineBuffer::push`): whether a round can still run.
    min_train_rows: usize,
    held_back_every: usize,
}

/// What [`OnlineAdaptation::finish_rounds`] did; the thread has ended or been asked to stop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FinishRounds {
    /// The rounds ran and the thread ended.
    Done,
    /// None was asked for: `train` training windows are buffered and a round needs `needed`.
    TooFewWindows { train: u64, needed: usize },
    /// They did not finish within 60 s + 30 s a round: the thread was asked to stop.
    TimedOut,
}

/// Provenance prefix of online checkpoints: bundle, base graph hashes, carrier.
fn provenance_prefix(bundle: &Bundle, carrier: usize) -> String {
    let hashes: Vec<String> = bundle.manifest.graphs.iter().map(|(n, g)| format!("{:?}:{:?}", n, g.sha256)).collect();
    format!(
        "{{\"source\":\"mosaic online adaptation\",\"bundle\":{:?},\"bundle_dir\":{:?},\"graphs_sha256\":{{{}}},\"carrier\":{:?}",
        bundle.manifest.name,
        bundle.dir.display().to_string(),
        hashes.join(","),
        CARRIERS.get(carrier).copied().unwrap_or("unknown")
    )
}

impl OnlineAdaptation {
    /// Opens the adaptation thread's sessions, allocates every buffer, loads the checkpoint when
    /// configured and present, and starts the thread. Returns the control handle and the feed
    /// for the inference thread.
    pub fn start(rt: &OrtRuntime, bundle: &Bundle, cfg: OnlineConfig) -> Result<(Self, AdaptFeed), Error> {
        if !(2..=MAX_SLOTS).contains(&cfg.slots) {
            return Err(Error::Config(format!("slots must be 2..={MAX_SLOTS}, got {}", cfg.slots)));
        }
        if cfg.checkpoint_every == 0 {
            return Err(Error::Config("checkpoint_every must be >= 1".into()));
        }
        if !(cfg.max_label_wait_s.is_finite()
            && cfg.max_label_wait_s >= 0.0
            && cfg.max_reference_gap_s.is_finite()
            && cfg.max_reference_gap_s > 0.0)
        {
            return Err(Error::Config("max_label_wait_s must be >= 0 and max_reference_gap_s > 0".into()));
        }
        let m = &bundle.manifest;
        if !(m.rate_hz.is_finite() && m.rate_hz > 0.0) {
            return Err(Error::file(bundle.path("manifest.json"), format!("rate_hz {} is not positive", m.rate_hz)));
        }
        let mut learner = Learner::new(rt, bundle, cfg.learner.clone())?;
        if cfg.anchors {
            learner.use_bundle_anchors(rt, bundle)?;
        }
        let mut resumed_from = None;
        if let (Some(path), true) = (&cfg.checkpoint, cfg.resume) {
            if path.is_file() {
                let ck = Checkpoint::load(path, Some(m.theta_len))?;
                learner.resume(&ck)?;
                resumed_from = Some(path.clone());
            }
        }
        let sink = match &cfg.checkpoint {
            Some(p) => Some(CheckpointSink::new(p, m.theta_len, &provenance_prefix(bundle, cfg.learner.carrier))?),
            None => None,
        };
        let (d, l) = (m.cache.len, m.window * 3);
        let slots = (0..cfg.slots)
            .map(|_| Slot {
                state: AtomicU8::new(FREE),
                seq: AtomicU64::new(0),
                data: Mutex::new(SlotData {
                    cache: vec![0.0; d],
                    label: vec![0.0; l],
                    t0_ns: 0,
                    t_end_ns: 0,
                    mismatch: 0.0,
                }),
            })
            .collect();
        let shared = Arc::new(Shared {
            slots,
            mailbox: Mutex::new(Mailbox { theta: learner.theta().to_vec(), version: 0 }),
            published: AtomicU64::new(0),
            reports: Mutex::new(ReportLog {
                ring: Vec::with_capacity(cfg.report_capacity),
                cap: cfg.report_capacity,
                total: 0,
            }),
            stop: AtomicBool::new(false),
            round_limit: AtomicU32::new(cfg.max_rounds.unwrap_or(u32::MAX)),
            rounds_done: AtomicU32::new(0),
            ingested: AtomicU64::new(0),
            round_errors: AtomicU64::new(0),
            running: AtomicBool::new(true),
            in_round: AtomicBool::new(false),
            last_error: Mutex::new(None),
        });
        let feed = AdaptFeed {
            shared: Arc::clone(&shared),
            track: ReferenceTrack::new(cfg.reference_capacity, cfg.max_reference_gap_s),
            pending: heapless::Vec::new(),
            next_slot: 0,
            seq: 0,
            last_windows: 0,
            newest_t_end_ns: i64::MIN / 2,
            applied_version: u64::MAX,
            window: m.window,
            dt_ns: (1e9 / m.rate_hz).round() as i64,
            max_wait_ns: (cfg.max_label_wait_s * 1e9) as i64,
            counters: FeedCounters::default(),
        };
        let worker_shared = Arc::clone(&shared);
        let wcfg = WorkerCfg {
            checkpoint_every: cfg.checkpoint_every,
            min_round_interval: cfg.min_round_interval,
            idle_sleep: cfg.idle_sleep,
        };
        let setup = cfg.thread_setup;
        let thread = std::thread::Builder::new()
            .name("mosaic-adapt".into())
            .spawn(move || {
                if let Some(f) = setup {
                    (f.0)();
                }
                worker(learner, sink, worker_shared, wcfg)
            })
            .map_err(|e| Error::Config(format!("cannot start the adaptation thread: {e}")))?;
        let held_back_every = if cfg.learner.held_back > 0 { cfg.learner.held_back_every } else { 0 };
        let min_train_rows = cfg.learner.min_train_rows;
        Ok((Self { shared, thread: Some(thread), resumed_from, min_train_rows, held_back_every }, feed))
    }

    /// The checkpoint the learner resumed from, if any.
    pub fn resumed_from(&self) -> Option<&std::path::Path> {
        self.resumed_from.as_deref()
    }
    /// Rounds finished so far.
    pub fn rounds_done(&self) -> u32 {
        self.shared.rounds_done.load(Ordering::Acquire)
    }
    /// Windows ingested into the buffer so far.
    pub fn ingested(&self) -> u64 {
        self.shared.ingested.load(Ordering::Acquire)
    }
    /// Whether the thread is still running.
    pub fn is_running(&self) -> bool {
        self.shared.running.load(Ordering::Acquire)
    }
    /// Whether an update round is running right now.
    pub fn round_in_progress(&self) -> bool {
        self.shared.in_round.load(Ordering::Acquire)
    }
    /// Round reports kept so far, oldest first (allocates: for readers, not the real-time path).
    pub fn reports(&self) -> Vec<RoundReport> {
        lock(&self.shared.reports).ordered()
    }
    /// Where it stands, with the inference side's `feed` (allocates: for status documents, not
    /// the real-time path).
    pub fn status(&self, feed: &AdaptFeed) -> AdaptationStatus {
        let reports = self.reports();
        AdaptationStatus {
            running: self.is_running(),
            rounds: self.rounds_done(),
            rounds_kept: reports.iter().filter(|r| r.guard.kept()).count(),
            windows_ingested: self.ingested(),
            theta_version: feed.applied_version(),
            resumed_from: self.resumed_from().map(|p| p.display().to_string()),
            feed: feed.counters(),
            last_round: reports.last().copied(),
        }
    }
    /// Lets the thread run `more` rounds beyond those finished, then end (e.g. buffer replay
    /// after the stream, as the paper's 10 extra epochs).
    pub fn stop_after(&self, more: u32) {
        let target = self.rounds_done().saturating_add(more);
        self.shared.round_limit.store(target, Ordering::Release);
    }
    /// After the stream: `more` rounds on the buffered windows (the paper's extra epochs), then the
    /// thread ends. Waits for them, at most 60 s + 30 s a round, calling `progress` with the
    /// rounds done each time one finishes. When the buffer holds fewer training windows than a
    /// round needs (they would never run), asks the thread to stop at once instead.
    pub fn finish_rounds(&self, more: u32, mut progress: impl FnMut(u32)) -> FinishRounds {
        let ingested = self.ingested();
        let train = ingested - if self.held_back_every > 0 { ingested / self.held_back_every as u64 } else { 0 };
        if more > 0 && train < self.min_train_rows as u64 {
            self.request_stop();
            return FinishRounds::TooFewWindows { train, needed: self.min_train_rows };
        }
        self.stop_after(more);
        let (t0, limit) = (Instant::now(), Duration::from_secs(60 + 30 * u64::from(more)));
        let mut last = self.rounds_done();
        while self.is_running() {
            if t0.elapsed() > limit {
                self.request_stop();
                return FinishRounds::TimedOut;
            }
            std::thread::sleep(Duration::from_millis(20));
            let r = self.rounds_done();
            if r != last {
                last = r;
                progress(r);
            }
        }
        FinishRounds::Done
    }
    /// Asks the thread to end after its current round.
    pub fn request_stop(&self) {
        self.shared.stop.store(true, Ordering::Release);
    }
    /// Waits for the thread to end (after [`Self::stop_after`], `max_rounds` or
    /// [`Self::request_stop`]) and returns its summary.
    pub fn join(mut self) -> Result<WorkerSummary, Error> {
        let Some(t) = self.thread.take() else { return Err(Error::Config("adaptation thread already joined".into())) };
        t.join().map_err(|_| Error::Config("the adaptation thread panicked".into()))
    }
    /// [`Self::request_stop`] then [`Self::join`].
    pub fn finish(self) -> Result<WorkerSummary, Error> {
        self.request_stop();
        self.join()
    }
}

impl Drop for OnlineAdaptation {
    fn drop(&mut self) {
        if let Some(t) = self.thread.take() {
            self.shared.stop.store(true, Ordering::Release);
            let _ = t.join();
        }
    }
}

#[derive(Debug, Clone, Copy)]
struct WorkerCfg {
    checkpoint_every: u32,
    min_round_interval: Duration,
    idle_sleep: Duration,
}

/// Copies READY slots into the learner's buffer, oldest first. Returns windows ingested.
fn ingest(shared: &Shared, learner: &mut Learner, ready: &mut heapless::Vec<(u64, u16), MAX_SLOTS>) -> u64 {
    ready.clear();
    for (i, s) in shared.slots.iter().enumerate() {
        if s.state.load(Ordering::Acquire) == READY {
            let _ = ready.push((s.seq.load(Ordering::Relaxed), i as u16));
        }
    }
    ready.sort_unstable();
    let mut n = 0;
    for &(_, i) in ready.iter() {
        let slot = &shared.slots[i as usize];
        if slot.state.compare_exchange(READY, TAKEN, Ordering::Acquire, Ordering::Relaxed).is_err() {
            continue;
        }
        {
            let d = lock(&slot.data);
            if learner.ingest(&d.cache, &d.label, d.t_end_ns, d.mismatch).is_ok() {
                n += 1;
            }
        }
        slot.state.store(FREE, Ordering::Release);
    }
    n
}

fn record_error(shared: &Shared, e: &Error) {
    shared.round_errors.fetch_add(1, Ordering::AcqRel);
    // Error path only: the message allocates.
    *lock(&shared.last_error) = Some(e.to_string());
}

fn worker(
    mut learner: Learner,
    mut sink: Option<CheckpointSink>,
    shared: Arc<Shared>,
    cfg: WorkerCfg,
) -> WorkerSummary {
    let mut ready: heapless::Vec<(u64, u16), MAX_SLOTS> = heapless::Vec::new();
    let mut last_start: Option<Instant> = None;
    let mut kept_since_write = 0u32;
    let mut ingested = 0u64;
    let mut consecutive_errors = 0u32;
    loop {
        if shared.stop.load(Ordering::Acquire) {
            break;
        }
        let got = ingest(&shared, &mut learner, &mut ready);
        if got > 0 {
            ingested += got;
            shared.ingested.store(ingested, Ordering::Release);
        }
        if learner.rounds() >= shared.round_limit.load(Ordering::Acquire) {
            break;
        }
        let interval_ok = last_start.is_none_or(|t| t.elapsed() >= cfg.min_round_interval);
        if !(learner.ready() && interval_ok) {
            std::thread::sleep(cfg.idle_sleep);
            continue;
        }
        last_start = Some(Instant::now());
        shared.in_round.store(true, Ordering::Release);
        let result = learner.round();
        shared.in_round.store(false, Ordering::Release);
        match result {
            Ok(rep) => {
                consecutive_errors = 0;
                if rep.guard.kept() {
                    {
                        let mut mb = lock(&shared.mailbox);
                        mb.theta.copy_from_slice(learner.theta());
                        mb.version = learner.theta_version();
                    }
                    shared.published.store(learner.theta_version(), Ordering::Release);
                    kept_since_write += 1;
                    if kept_since_write >= cfg.checkpoint_every {
                        if let Some(s) = sink.as_mut() {
                            match s.write(&learner) {
                                Ok(()) => kept_since_write = 0,
                                Err(e) => record_error(&shared, &e),
                            }
                        }
                    }
                }
                lock(&shared.reports).push(rep);
                shared.rounds_done.store(learner.rounds(), Ordering::Release);
            }
            Err(e) => {
                record_error(&shared, &e);
                consecutive_errors += 1;
                // Back off on repeated failures instead of spinning.
                std::thread::sleep(cfg.idle_sleep * consecutive_errors.min(100));
            }
        }
    }
    if kept_since_write > 0 {
        if let Some(s) = sink.as_mut() {
            if let Err(e) = s.write(&learner) {
                record_error(&shared, &e);
            }
        }
    }
    shared.running.store(false, Ordering::Release);
    let (writes, failures) = sink.as_ref().map_or((0, 0), |s| (s.writes(), s.failures()));
    WorkerSummary {
        rounds: learner.rounds(),
        ingested,
        round_errors: shared.round_errors.load(Ordering::Acquire),
        checkpoint_writes: writes,
        checkpoint_failures: failures,
        last_error: lock(&shared.last_error).clone(),
        learner,
    }
}

/// Hex sha256 of every graph file of `bundle` (name -> hash), read from disk now.
pub fn graph_hashes(bundle: &Bundle) -> Result<Vec<(String, String)>, Error> {
    bundle.manifest.graphs.iter().map(|(n, g)| Ok((n.clone(), sha256_file(&bundle.path(&g.file))?))).collect()
}
