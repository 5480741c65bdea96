//! Online adaptation for `mosaic serve` (`--adapt-checkpoint`, `--reference`): reference
//! velocities come as CSV lines from a file or FIFO (another process: LiDAR-inertial odometry,
//! RTK GNSS), a thread reads and parses them into a bounded channel, and the reading thread feeds
//! them to the runtime's [`AdaptFeed`] before each sample and lets the feed capture, label and
//! swap after it (`mosaic_runtime::adapt::online`). The channel is allocated at start and its
//! `try_recv` allocates nothing, so the real-time loop stays allocation-free.

use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, TrySendError};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result};
use mosaic_runtime::adapt::{
    AdaptFeed, AdaptationStatus, FinishRounds, LearnerConfig, OnlineAdaptation, OnlineConfig, RefSample,
};
use mosaic_runtime::bundle::Bundle;
use mosaic_runtime::inference_worker::InferenceWorker;
use mosaic_runtime::onnx::OrtRuntime;
use mosaic_runtime::pipeline::Pipeline;

/// Reference samples the channel holds (at 200 Hz, 5 s).
const CHANNEL: usize = 1024;

/// The reference reader's counts.
#[derive(Debug, Default)]
struct ReaderCounts {
    lines: AtomicU64,
    unparsed: AtomicU64,
    /// Parsed but dropped: the channel was full (the reading thread behind).
    dropped_full: AtomicU64,
}

/// Online adaptation beside the serve loop.
pub struct ServeAdaptation {
    adapt: OnlineAdaptation,
    feed: AdaptFeed,
    rx: Receiver<RefSample>,
    counts: Arc<ReaderCounts>,
    checkpoint: PathBuf,
}

/// One reference line `t_ns,v_x_mps,v_y_mps,v_z_mps,yaw_rad`; `None` for anything else (a header,
/// a comment, a short or garbled line).
pub fn parse_reference(line: &str) -> Option<RefSample> {
    let mut f = line.trim().split(',');
    let t_ns = f.next()?.trim().parse().ok()?;
    let mut v = [0f64; 4];
    for x in &mut v {
        *x = f.next()?.trim().parse().ok()?;
    }
    if f.next().is_some() {
        return None;
    }
    Some(RefSample { t_ns, v_w_mps: [v[0], v[1], v[2]], yaw_rad: v[3] })
}

impl ServeAdaptation {
    /// Starts the adaptation thread (its checkpoint resumed when it exists) and the reader of
    /// `reference`.
    pub fn start(
        rt: &OrtRuntime,
        bundle: &Bundle,
        carrier: usize,
        checkpoint: &Path,
        reference: &Path,
        round_interval_s: f64,
    ) -> Result<Self> {
        anyhow::ensure!(
            round_interval_s.is_finite() && round_interval_s >= 0.0,
            "--adapt-round-interval-s {round_interval_s}: seconds, 0 or more"
        );
        // A FIFO's open blocks until a writer opens it: it is opened on the reader thread, so that
        // serve starts at once; a path that is not there is an error now.
        anyhow::ensure!(reference.exists(), "the reference stream {} does not exist", reference.display());
        let cfg = OnlineConfig {
            learner: LearnerConfig { carrier, ..LearnerConfig::default() },
            checkpoint: Some(checkpoint.to_path_buf()),
            min_round_interval: Duration::from_secs_f64(round_interval_s),
            thread_setup: Some(|| {
                let _ = mosaic_sched::set_low_priority(mosaic_sched::LowPriority::Nice(10));
            }),
            ..OnlineConfig::default()
        };
        let (adapt, feed) = OnlineAdaptation::start(rt, bundle, cfg)?;
        let (tx, rx) = sync_channel(CHANNEL);
        let counts = Arc::new(ReaderCounts::default());
        let c = Arc::clone(&counts);
        let (name, path) = (reference.display().to_string(), reference.to_path_buf());
        std::thread::Builder::new()
            .name("mosaic-reference".into())
            .spawn(move || {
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
                    let Some(r) = parse_reference(&line) else {
                        if c.unparsed.fetch_add(1, Ordering::Relaxed) == 0 && c.lines.load(Ordering::Relaxed) > 1 {
                            eprintln!("\n[serve] reference line `{line}` is not t_ns,v_x_mps,v_y_mps,v_z_mps,yaw_rad");
                        }
                        continue;
                    };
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
        Ok(Self { adapt, feed, rx, counts, checkpoint: checkpoint.to_path_buf() })
    }

    /// Before a sample: the reference samples that have arrived.
    pub fn before_push(&mut self) {
        while let Ok(r) = self.rx.try_recv() {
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

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn reference_lines_parse_or_are_refused() {
        let r = parse_reference("1000, 1.5,-2,0.25, 3.0").unwrap();
        assert_eq!((r.t_ns, r.v_w_mps, r.yaw_rad), (1000, [1.5, -2.0, 0.25], 3.0));
        for bad in
            ["t_ns,v_x_mps,v_y_mps,v_z_mps,yaw_rad", "1000,1,2,3", "1000,1,2,3,4,5", "", "# comment", "1.5,1,2,3,4"]
        {
            assert!(parse_reference(bad).is_none(), "{bad:?}");
        }
    }
}
