//! Window inference off the real-time thread.
//!
//! Run inline, the window-boundary sample pays for the whole network (encoder + router + head +
//! adapter residual: 1.4 ms back to back on one core, 3 to 6 ms paced with cold caches), so that
//! one sample's push can overrun a 5 ms period at 200 Hz, and under SCHED_FIFO the real-time
//! thread can end up waiting on whatever ONNX Runtime waits on. [`InferenceWorker`] moves the
//! network onto a thread of its own; the real-time thread keeps only the filter and two copies.
//!
//! # Data flow
//! ```text
//! real-time thread                                  worker thread (owns the MosaicModel)
//! push(sample) -> window due, pending
//! submit(): fill_pending_window_l0 -> staging
//!           try_lock slot: staging -> slot.input,
//!           state Queued, notify  ------------------> wakes: slot.input -> model input (lock held)
//!                                                     unlock; model.infer(); lock
//!                                                     vel, var, weights -> slot, state Done
//! push(next samples) ...
//! poll_apply(): try_lock slot, state Done  <---------
//!               apply_window(vel, var), state Idle
//! ```
//! The pipeline runs in external-velocity mode ([`crate::pipeline::PipelineConfig::external_velocity`],
//! built with `model: None`). The real-time side only ever `try_lock`s the slot: when the worker
//! happens to hold it (a copy of a few kB) the call returns and is retried on the next sample.
//! A window that becomes due while the worker is still busy with the previous one is dropped and
//! counted ([`Submit::Busy`]); a result whose window is no longer the pipeline's pending one is
//! discarded and counted. Inference errors are counted and free the slot.
//!
//! New adapter parameters (theta) go through a mailbox ([`InferenceWorker::offer_theta`] or a
//! [`ThetaHandle`] for another thread); the worker swaps them into its model before its next
//! window. With [`InferenceWorker::with_cache_capture`] each result also carries the window's
//! adapter cache row, which online adaptation trains on (`adapt::AdaptFeed::after_worker_apply`).
//!
//! # Latency of the update
//! The window's segment updates are applied when [`InferenceWorker::poll_apply`] sees the result:
//! one or a few samples after the window became due (inference time rounded up to the next poll),
//! instead of at the due sample itself. The filter's clones bound how late that may be: the
//! window's segments are anchored at clones that stay in the state for `seg_len` samples after the
//! window became due (125 samples, 0.625 s for mosaic-v1 with 4 clones), so a result within about
//! 600 ms updates both segments; later ones find their first clone marginalised and count it in
//! `segments_missing_clone`. Applied in the same place in the sample sequence, the result is the
//! synchronous pipeline's to the bit (`tests/async_inference.rs`).
//!
//! # Memory and threads
//! Every buffer (input `T*6`, velocity and variance `T*3`, the theta mailbox) is allocated in
//! [`InferenceWorker::new`]; afterwards neither side allocates (std's `Mutex` and `Condvar` are
//! futex based on Linux). CPU pinning and scheduling of the worker thread are the caller's: pass
//! a set-up closure to [`InferenceWorker::with_setup`], run on the worker thread before its first
//! window.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard, PoisonError, TryLockError};
use std::thread::JoinHandle;

use crate::model::{MosaicModel, K};
use crate::pipeline::Pipeline;
use crate::ring::{IMU_CHANNELS, IMU_UP_CHANNELS};
use crate::Error;

/// What [`InferenceWorker::submit`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Submit {
    /// No new window was pending (none due, or the pending one was already taken).
    Nothing,
    /// The pending window went to the worker.
    Submitted,
    /// The worker was still busy with an earlier window: this window was dropped (counted).
    Busy,
    /// The worker held the slot for a copy: the window stays staged and the next call retries.
    Retry,
    /// The pending window could not be read any more (samples were pushed after it became due):
    /// dropped (counted).
    Missed,
}

/// Counters of the worker (all since [`InferenceWorker::new`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct WorkerCounters {
    /// Windows handed to the worker.
    pub submitted: u64,
    /// Windows the worker finished.
    pub completed: u64,
    /// Results applied to the pipeline.
    pub applied: u64,
    /// Windows dropped because the worker was still busy with the previous one.
    pub dropped_busy: u64,
    /// Windows dropped because `submit` came after the next sample had been pushed.
    pub dropped_missed: u64,
    /// Results discarded because their window was no longer the pipeline's pending one.
    pub results_stale: u64,
    /// Windows whose inference failed (the slot was freed).
    pub failed: u64,
    /// Theta updates swapped into the worker's model.
    pub theta_swaps: u64,
    /// Theta updates the model refused.
    pub theta_errors: u64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum State {
    /// The worker thread has not finished its set-up yet.
    Starting,
    /// Free for a window.
    Idle,
    /// A window waits for the worker.
    Queued,
    /// The worker runs the network (it does not hold the lock meanwhile).
    Running,
    /// A result waits for [`InferenceWorker::poll_apply`].
    Done,
    /// The worker thread ended (set-up failed, or stopped).
    Exited,
}

#[derive(Debug)]
struct Slot {
    state: State,
    stop: bool,
    /// Ring index of the first sample of the window in the slot.
    start_index: u64,
    input: Vec<f32>,
    vel: Vec<f32>,
    var: Vec<f32>,
    weights: [f32; K],
    theta: Vec<f32>,
    theta_fresh: bool,
    /// With [`InferenceWorker::with_cache_capture`]: the window's adapter train-step cache row
    /// (`MosaicModel::write_cache_row`), for online adaptation; empty otherwise.
    cache: Vec<f32>,
    setup_error: Option<String>,
}

#[derive(Debug, Default)]
struct WorkerStats {
    completed: AtomicU64,
    failed: AtomicU64,
    theta_swaps: AtomicU64,
    theta_errors: AtomicU64,
}

#[derive(Debug)]
struct Shared {
    slot: Mutex<Slot>,
    cv: Condvar,
    stats: WorkerStats,
}

fn lock(m: &Mutex<Slot>) -> MutexGuard<'_, Slot> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

/// `Some(guard)` unless another thread holds the lock right now.
fn try_lock(m: &Mutex<Slot>) -> Option<MutexGuard<'_, Slot>> {
    match m.try_lock() {
        Ok(g) => Some(g),
        Err(TryLockError::Poisoned(e)) => Some(e.into_inner()),
        Err(TryLockError::WouldBlock) => None,
    }
}

/// Offers theta to the worker's model from any thread ([`InferenceWorker::theta_handle`]).
#[derive(Debug, Clone)]
pub struct ThetaHandle {
    shared: Arc<Shared>,
}

impl ThetaHandle {
    /// Copies `theta` into the mailbox without blocking; the worker swaps it in before its next
    /// window. False when the slot was locked right now (try again) or the length is not the
    /// model's theta length (or the model has no adapter).
    pub fn offer(&self, theta: &[f32]) -> bool {
        offer(&self.shared, theta)
    }
}

fn offer(shared: &Shared, theta: &[f32]) -> bool {
    let Some(mut g) = try_lock(&shared.slot) else { return false };
    if g.theta.is_empty() || g.theta.len() != theta.len() {
        return false;
    }
    g.theta.copy_from_slice(theta);
    g.theta_fresh = true;
    true
}

/// The network on a thread of its own, fed and read from the real-time thread without blocking.
#[derive(Debug)]
pub struct InferenceWorker {
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
    /// The window as filled at its due sample, until the slot takes it.
    staging: Vec<f32>,
    staged: Option<u64>,
    /// Start index of the last pending window seen (staged, submitted or dropped).
    last_seen: Option<u64>,
    submitted: u64,
    applied: u64,
    dropped_busy: u64,
    dropped_missed: u64,
    results_stale: u64,
    last_weights: Option<[f32; K]>,
    /// The cache row of the last applied window (with cache capture), and whether it has not
    /// been taken yet.
    applied_cache: Vec<f32>,
    applied_cache_fresh: bool,
}

impl InferenceWorker {
    /// Starts the worker thread with `model`, no thread set-up.
    pub fn new(model: MosaicModel) -> Result<Self, Error> {
        Self::with_setup(model, || Ok(()))
    }

    /// Starts the worker thread with `model`; `setup` runs first on that thread (pin it, lower
    /// its priority). A set-up error stops the thread and is returned here.
    pub fn with_setup<F>(model: MosaicModel, setup: F) -> Result<Self, Error>
    where
        F: FnOnce() -> Result<(), String> + Send + 'static,
    {
        Self::start(model, setup, false)
    }

    /// [`InferenceWorker::with_setup`], and each window's adapter train-step cache row is handed
    /// back with its result ([`InferenceWorker::take_applied_cache_row`]): online adaptation with
    /// the network on this thread (`adapt::AdaptFeed::after_worker_apply`). The model needs its
    /// adapter graphs open.
    pub fn with_cache_capture<F>(model: MosaicModel, setup: F) -> Result<Self, Error>
    where
        F: FnOnce() -> Result<(), String> + Send + 'static,
    {
        Self::start(model, setup, true)
    }

    fn start<F>(mut model: MosaicModel, setup: F, capture: bool) -> Result<Self, Error>
    where
        F: FnOnce() -> Result<(), String> + Send + 'static,
    {
        let t = model.window();
        let cache_len = if capture { model.cache_len() } else { 0 };
        let input_len = model.input_mut()?.len();
        let channels_ok = input_len == t * IMU_CHANNELS || input_len == t * IMU_UP_CHANNELS;
        if !channels_ok || model.vel_l0().len() != t * 3 || model.var_l0().len() != t * 3 {
            return Err(Error::Contract(format!("model buffers do not match window {t}")));
        }
        let shared = Arc::new(Shared {
            slot: Mutex::new(Slot {
                state: State::Starting,
                stop: false,
                start_index: 0,
                input: vec![0.0; input_len],
                vel: vec![0.0; t * 3],
                var: vec![0.0; t * 3],
                weights: [0.0; K],
                theta: vec![0.0; model.theta().len()],
                theta_fresh: false,
                cache: vec![0.0; cache_len],
                setup_error: None,
            }),
            cv: Condvar::new(),
            stats: WorkerStats::default(),
        });
        let worker_shared = Arc::clone(&shared);
        let thread = std::thread::Builder::new()
            .name("mosaic-infer".into())
            .spawn(move || worker_main(&worker_shared, &mut model, vec![0.0; cache_len], setup))
            .map_err(|e| Error::Config(format!("cannot start the inference worker thread: {e}")))?;
        let mut g = lock(&shared.slot);
        while g.state == State::Starting {
            g = shared.cv.wait(g).unwrap_or_else(PoisonError::into_inner);
        }
        let failed = (g.state == State::Exited).then(|| g.setup_error.take().unwrap_or_default());
        drop(g);
        if let Some(e) = failed {
            let _ = thread.join();
            return Err(Error::Config(format!("inference worker thread set-up: {e}")));
        }
        Ok(Self {
            shared,
            thread: Some(thread),
            staging: vec![0.0; input_len],
            staged: None,
            last_seen: None,
            submitted: 0,
            applied: 0,
            dropped_busy: 0,
            dropped_missed: 0,
            results_stale: 0,
            last_weights: None,
            applied_cache: vec![0.0; cache_len],
            applied_cache_fresh: false,
        })
    }

    /// Hands the pipeline's pending window to the worker; never blocks. Call it after every push
    /// (at least at the sample that made a window due: the window is read from the ring then).
    pub fn submit<const N: usize>(&mut self, p: &Pipeline<N>) -> Submit {
        if let Some(w) = p.pending_window() {
            if self.last_seen != Some(w.start_index) {
                self.last_seen = Some(w.start_index);
                if self.staged.is_some() {
                    // The previous window never reached the slot.
                    self.dropped_busy += 1;
                    self.staged = None;
                }
                if p.fill_pending_window_l0(&mut self.staging).is_err() {
                    self.dropped_missed += 1;
                    return Submit::Missed;
                }
                self.staged = Some(w.start_index);
            }
        }
        let Some(start) = self.staged else { return Submit::Nothing };
        let Some(mut g) = try_lock(&self.shared.slot) else { return Submit::Retry };
        if g.state != State::Idle {
            drop(g);
            self.staged = None;
            self.dropped_busy += 1;
            return Submit::Busy;
        }
        g.input.copy_from_slice(&self.staging);
        g.start_index = start;
        g.state = State::Queued;
        drop(g);
        self.shared.cv.notify_one();
        self.staged = None;
        self.submitted += 1;
        Submit::Submitted
    }

    /// Applies a finished result to the pipeline; never blocks. `Ok(None)`: nothing to apply
    /// (no result yet, the slot was locked right now, or the result was stale and discarded);
    /// `Ok(Some(accepted))`: applied, `accepted` when a segment update passed the gate.
    pub fn poll_apply<const N: usize>(&mut self, p: &mut Pipeline<N>) -> Result<Option<bool>, Error> {
        let Some(mut g) = try_lock(&self.shared.slot) else { return Ok(None) };
        if g.state != State::Done {
            return Ok(None);
        }
        g.state = State::Idle;
        if p.pending_window().is_none_or(|w| w.start_index != g.start_index) {
            self.results_stale += 1;
            return Ok(None);
        }
        self.last_weights = Some(g.weights);
        let accepted = p.apply_routed_window(&g.vel, &g.var, g.weights)?;
        self.applied += 1;
        if !self.applied_cache.is_empty() {
            // The buffers trade places (no copy on this thread); the worker fills the slot's anew.
            std::mem::swap(&mut self.applied_cache, &mut g.cache);
            self.applied_cache_fresh = true;
        }
        Ok(Some(accepted))
    }

    /// With cache capture: the adapter train-step cache row of the window
    /// [`InferenceWorker::poll_apply`] applied last, once (None after it was taken, before any,
    /// or without cache capture).
    pub fn take_applied_cache_row(&mut self) -> Option<&[f32]> {
        if !self.applied_cache_fresh {
            return None;
        }
        self.applied_cache_fresh = false;
        Some(&self.applied_cache)
    }

    /// Offers new adapter parameters to the worker's model (see [`ThetaHandle::offer`]).
    pub fn offer_theta(&self, theta: &[f32]) -> bool {
        offer(&self.shared, theta)
    }

    /// A handle another thread (the adaptation round) can offer theta through.
    pub fn theta_handle(&self) -> ThetaHandle {
        ThetaHandle { shared: Arc::clone(&self.shared) }
    }

    /// Routing weights of the last applied window.
    pub fn last_weights(&self) -> Option<[f32; K]> {
        self.last_weights
    }

    /// Mismatch 1 - w_c of the last applied window for carrier `c`.
    pub fn last_mismatch(&self, carrier: usize) -> Option<f32> {
        self.last_weights.map(|w| 1.0 - w.get(carrier).copied().unwrap_or(0.0))
    }

    /// Counters so far (lock-free).
    pub fn counters(&self) -> WorkerCounters {
        let s = &self.shared.stats;
        WorkerCounters {
            submitted: self.submitted,
            completed: s.completed.load(Ordering::Relaxed),
            applied: self.applied,
            dropped_busy: self.dropped_busy,
            dropped_missed: self.dropped_missed,
            results_stale: self.results_stale,
            failed: s.failed.load(Ordering::Relaxed),
            theta_swaps: s.theta_swaps.load(Ordering::Relaxed),
            theta_errors: s.theta_errors.load(Ordering::Relaxed),
        }
    }

    /// Blocks until the worker has no window queued or running (tests, shutdown; not for the
    /// real-time loop).
    pub fn wait_idle(&self) {
        let mut g = lock(&self.shared.slot);
        while matches!(g.state, State::Queued | State::Running) {
            g = self.shared.cv.wait(g).unwrap_or_else(PoisonError::into_inner);
        }
    }

    /// Waits for the window in flight, stops the worker thread and joins it; the counters stay
    /// readable.
    pub fn finish(&mut self) {
        self.wait_idle();
        self.stop();
    }

    fn stop(&mut self) {
        lock(&self.shared.slot).stop = true;
        self.shared.cv.notify_all();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for InferenceWorker {
    fn drop(&mut self) {
        self.stop();
    }
}

/// `row`: the worker's own cache-row buffer (empty without cache capture), filled outside the
/// lock and traded with the slot's under it.
fn worker_main<F>(shared: &Shared, model: &mut MosaicModel, mut row: Vec<f32>, setup: F)
where
    F: FnOnce() -> Result<(), String>,
{
    let setup = setup();
    let mut g = lock(&shared.slot);
    match setup {
        Ok(()) => g.state = State::Idle,
        Err(e) => {
            g.setup_error = Some(e);
            g.state = State::Exited;
            drop(g);
            shared.cv.notify_all();
            return;
        }
    }
    shared.cv.notify_all();
    loop {
        while !g.stop && g.state != State::Queued {
            g = shared.cv.wait(g).unwrap_or_else(PoisonError::into_inner);
        }
        if g.stop {
            break;
        }
        if g.theta_fresh {
            g.theta_fresh = false;
            let stat =
                if model.set_theta(&g.theta).is_ok() { &shared.stats.theta_swaps } else { &shared.stats.theta_errors };
            stat.fetch_add(1, Ordering::Relaxed);
        }
        let copied = match model.input_mut() {
            Ok(buf) if buf.len() == g.input.len() => {
                buf.copy_from_slice(&g.input);
                true
            }
            _ => false,
        };
        g.state = State::Running;
        drop(g);
        // The cache row is the window's encoder outputs; without it the window is not one the
        // adaptation can use, so its failure fails the window.
        let ok = copied && model.infer().is_ok() && (row.is_empty() || model.write_cache_row(&mut row).is_ok());
        g = lock(&shared.slot);
        if ok {
            std::mem::swap(&mut g.cache, &mut row);
            g.vel.copy_from_slice(model.vel_l0());
            g.var.copy_from_slice(model.var_l0());
            g.weights = model.routing_weights();
            g.state = State::Done;
            shared.stats.completed.fetch_add(1, Ordering::Relaxed);
        } else {
            g.state = State::Idle;
            shared.stats.failed.fetch_add(1, Ordering::Relaxed);
        }
        shared.cv.notify_all();
    }
    g.state = State::Exited;
    drop(g);
    shared.cv.notify_all();
}
