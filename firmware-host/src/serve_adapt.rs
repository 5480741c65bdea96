//! Online adaptation for `mosaic serve` (`--adapt-checkpoint`, `--reference`): reference
//! velocities come as CSV lines from a file or FIFO (another process: LiDAR-inertial odometry,
//! RTK GNSS), a thread reads and parses them into a bounded channel, and the reading thread feeds
//! them to the runtime's [`AdaptFeed`] before each sample and lets the feed capture, label and
//! swap after it (`mosaic_runtime::adapt::online`). The channel is allocated at start and its
//! `try_recv` allocates nothing, so the real-time loop stays allocation-free.

use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, TrySendError};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result};
use mosaic_runtime::adapt::{
    AdaptFeed, AdaptationStatus, FinishRounds, LearnerConfig, OnlineAdaptation, OnlineConfig, RefSample, ThreadSetup,
    REFERENCE_CSV_HEADER,
};
use mosaic_runtime::bundle::Bundle;
use mosaic_runtime::inference_worker::InferenceWorker;
use mosaic_runtime::onnx::OrtRuntime;
use mosaic_runtime::pipeline::Pipeline;

use crate::serve::Background;

/// Reference samples the channel holds (at 200 Hz, 5 s).
const CHANNEL: usize = 1024;

/// How far ahead of the IMU sample being pushed reference samples are handed to the feed, ns. A
/// reference file (a recording's `reference.csv`, say) is read far ahead of the stream, and the
/// feed keeps only its latest 4096 samples: the rest wait in the channel, and the file's reader
/// waits for room there.
const LOOKAHEAD_NS: i64 = 10_000_000_000;

/// The reference reader's counts.
#[derive(Debug, Default)]
struct ReaderCounts {
    lines: AtomicU64,
    unparsed: AtomicU64,
    /// Parsed but dropped: the channel was full (the reading thread behind).
    dropped_full: AtomicU64,
    /// With `--record`: writing the copy of the lines failed (and stopped).
    record_failed: AtomicBool,
}

/// Online adaptation beside the serve loop.
pub struct ServeAdaptation {
    adapt: OnlineAdaptation,
    feed: AdaptFeed,
    rx: Receiver<RefSample>,
    /// A reference sample taken from the channel that was more than [`LOOKAHEAD_NS`] ahead.
    held: Option<RefSample>,
    counts: Arc<ReaderCounts>,
    checkpoint: PathBuf,
}

/// What [`ServeAdaptation::start`] needs from the command line.
pub struct AdaptStart<'a> {
    /// The expected carrier (index into the model's carriers).
    pub carrier: usize,
    pub checkpoint: &'a Path,
    /// The reference stream (file or FIFO).
    pub reference: &'a Path,
    pub round_interval_s: f64,
    /// The source anchors' settings (`--no-anchors`, ...).
    pub anchors: &'a crate::adapt_cmd::AnchorArgs,
    /// With `--record`: where the reference lines go, each as it was read.
    pub record_reference: Option<PathBuf>,
}

impl AdaptStart<'_> {
    /// The checks that need nothing started: serve makes them before it creates a recording.
    pub fn check(&self) -> Result<()> {
        anyhow::ensure!(
            self.round_interval_s.is_finite() && self.round_interval_s >= 0.0,
            "--adapt-round-interval-s {}: seconds, 0 or more",
            self.round_interval_s
        );
        // A FIFO's open blocks until a writer opens it: it is opened on the reader thread, so that
        // serve starts at once; a path that is not there is an error now.
        anyhow::ensure!(self.reference.exists(), "the reference stream {} does not exist", self.reference.display());
        Ok(())
    }
}

impl ServeAdaptation {
    /// Starts the adaptation thread (its checkpoint resumed when it exists) and the reader of
    /// the reference stream, both placed by `background`.
    pub fn start(rt: &OrtRuntime, bundle: &Bundle, a: &AdaptStart<'_>, background: &Background) -> Result<Self> {
        a.check()?;
        // The recording's copy is created now, so that a folder that cannot take it fails at start.
        let mut copy = match &a.record_reference {
            Some(p) => Some(std::io::LineWriter::new(
                std::fs::File::create(p).with_context(|| format!("--record: creating {}", p.display()))?,
            )),
            None => None,
        };
        let cfg = OnlineConfig {
            learner: LearnerConfig { carrier: a.carrier, ..a.anchors.learner_defaults() },
            anchors: !a.anchors.no_anchors,
            checkpoint: Some(a.checkpoint.to_path_buf()),
            min_round_interval: Duration::from_secs_f64(a.round_interval_s),
            thread_setup: Some(ThreadSetup::new(background.setup("adapt"))),
            ..OnlineConfig::default()
        };
        let (adapt, feed) = OnlineAdaptation::start(rt, bundle, cfg)?;
        let (tx, rx) = sync_channel(CHANNEL);
        let counts = Arc::new(ReaderCounts::default());
        let c = Arc::clone(&counts);
        let (name, path) = (a.reference.display().to_string(), a.reference.to_path_buf());
        // A file is read at the stream's pace (the reader waits for room in the channel); a FIFO
        // as it comes, its lines dropped and counted when the channel is full, so that the
        // process writing it is never held up.
        let paced = std::fs::metadata(a.reference).is_ok_and(|m| m.is_file());
        let background = background.clone();
        std::thread::Builder::new()
            .name("mosaic-reference".into())
            .spawn(move || {
                background.enter("reference");
                let file = match std::fs::File::open(&path) {
                    Ok(f) => f,
                    Err(e) => {
                        eprintln!("\n[serve] cannot open the reference stream {name}: {e}");
                        return;
                    }
                };
                for line in std::io::BufReader::new(file).lines() {
                    let Ok(line) = line else {
                        eprintln!("\n[serve] the reference stream {name} could not be read further");
                        break;
                    };
                    c.lines.fetch_add(1, Ordering::Relaxed);
                    if let Some(w) = &mut copy {
                        if let Err(e) = writeln!(w, "{line}") {
                            eprintln!("\n[serve] warning: the recording of the reference stream stopped: {e}");
                            c.record_failed.store(true, Ordering::Relaxed);
                            copy = None;
                        }
                    }
                    let Some(r) = RefSample::parse_csv(&line) else {
                        if c.unparsed.fetch_add(1, Ordering::Relaxed) == 0 && c.lines.load(Ordering::Relaxed) > 1 {
                            eprintln!("\n[serve] reference line `{line}` is not {REFERENCE_CSV_HEADER}");
                        }
                        continue;
                    };
                    if paced {
                        if tx.send(r).is_err() {
                            break;
                        }
                        continue;
                    }
                    match tx.try_send(r) {
                        Ok(()) => {}
                        Err(TrySendError::Full(_)) => {
                            c.dropped_full.fetch_add(1, Ordering::Relaxed);
                        }
                        Err(TrySendError::Disconnected(_)) => break,
                    }
                }
            })
            .context("starting the reference reader")?;
        if let Some(r) = adapt.resumed_from() {
            eprintln!("[serve] online adaptation resumed from {}", r.display());
        }
        Ok(Self { adapt, feed, rx, held: None, counts, checkpoint: a.checkpoint.to_path_buf() })
    }

    /// Before the sample at `t_ns`: the reference samples that have arrived, up to
    /// [`LOOKAHEAD_NS`] after it.
    pub fn before_push(&mut self, t_ns: i64) {
        while let Some(r) = self.held.take().or_else(|| self.rx.try_recv().ok()) {
            if r.t_ns > t_ns.saturating_add(LOOKAHEAD_NS) {
                self.held = Some(r);
                break;
            }
            self.feed.push_reference(r);
        }
    }

    /// After a sample, the network inline: capture the window the push ran, complete labels,
    /// swap a kept adapter in.
    pub fn after_push(&mut self, pipe: &mut Pipeline) -> Result<()> {
        self.feed.after_push(pipe)?;
        Ok(())
    }

    /// After a sample, the network on the inference worker (made with cache capture): capture
    /// the window whose result was applied, complete labels, offer a kept adapter to the worker.
    pub fn after_worker_apply(&mut self, pipe: &Pipeline, worker: &mut InferenceWorker) -> Result<()> {
        self.feed.after_worker_apply(pipe, worker)?;
        Ok(())
    }

    /// After the stream: `rounds` more rounds on the buffer (the paper's extra epochs after the
    /// stream), then the thread ends ([`OnlineAdaptation::finish_rounds`]).
    pub fn final_rounds(&self, rounds: u32) {
        if rounds == 0 {
            return;
        }
        let before = self.adapt.rounds_done();
        match self.adapt.finish_rounds(rounds, |_| {}) {
            FinishRounds::Done => {
                let done = self.adapt.rounds_done();
                eprintln!("\n[serve] {} final adaptation rounds after the stream ({done} in all)", done - before);
            }
            FinishRounds::TooFewWindows { train, needed } => {
                eprintln!("\n[serve] no final adaptation rounds: {train} training windows, a round needs {needed}")
            }
            FinishRounds::TimedOut => {
                eprintln!("\n[serve] the final adaptation rounds did not finish in time; stopping")
            }
        }
    }

    /// The status line's part (formatted in place).
    pub fn status(&self) -> AdaptStatus<'_> {
        AdaptStatus(self)
    }

    /// The `--stats-json` section (allocates: at the end only).
    pub fn stats(&self) -> ServeAdaptationStats {
        ServeAdaptationStats {
            checkpoint: self.checkpoint.display().to_string(),
            status: self.adapt.status(&self.feed),
            reference_lines: self.counts.lines.load(Ordering::Relaxed),
            reference_lines_unparsed: self.counts.unparsed.load(Ordering::Relaxed),
            reference_dropped_channel_full: self.counts.dropped_full.load(Ordering::Relaxed),
            reference_record_failed: self.counts.record_failed.load(Ordering::Relaxed),
            reference_waiting_ahead: self.held.is_some(),
        }
    }
}

/// `--stats-json`'s `adaptation`: where the adaptation stands and what the reference reader read.
#[derive(Debug, serde::Serialize)]
pub struct ServeAdaptationStats {
    checkpoint: String,
    #[serde(flatten)]
    status: AdaptationStatus,
    reference_lines: u64,
    reference_lines_unparsed: u64,
    /// Parsed but dropped: the channel was full (the reading thread behind).
    reference_dropped_channel_full: u64,
    /// With `--record`: writing the reference lines into the recording failed (and stopped).
    reference_record_failed: bool,
    /// A reference sample more than 10 s ahead of the last IMU sample was waiting at the end (a
    /// file that goes on past the stream, or a reference on another clock than the IMU's).
    reference_waiting_ahead: bool,
}

/// `adapt rounds R, windows W labelled, references N`.
pub struct AdaptStatus<'a>(&'a ServeAdaptation);

impl std::fmt::Display for AdaptStatus<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let a = self.0;
        let c = a.feed.counters();
        write!(
            f,
            "adapt rounds {} (adapter v{}), windows labelled {}/{}, references {}",
            a.adapt.rounds_done(),
            a.feed.applied_version().unwrap_or(0),
            c.windows_queued,
            c.windows_seen,
            c.reference_accepted
        )
    }
}
