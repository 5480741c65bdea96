//! `mosaic serve`: a serial IMU stream through the full pipeline, poses out as JSON lines.
//!
//! Every decoded sample goes through the same `Pipeline::push` as `mosaic replay`. The network
//! runs as deployed, on an [`InferenceWorker`] thread: at a window's due sample the reading thread
//! copies the window over and reads on, and the window's segment updates are applied at the first
//! sample after the result is back (1-2 samples at 200 Hz). A window that falls due while the
//! worker is still busy with the previous one is dropped and counted. With `--inline` the reading
//! thread runs the network itself at the due sample, as `mosaic replay` does, so a recorded
//! sequence played by `mosaic emulate` gives the replay's trajectory bit for bit.
//!
//! Poses go to stdout, one JSON object per line (`t_ns`, `p_w_m`, `q_wxyz`, `v_w_mps`,
//! `updated`), optionally to a TUM file; a one-line live status goes to stderr, and `--stats-json`
//! writes the final counters. A disconnect is survived: the port is reopened until it comes back
//! (or, with `--exit-on-disconnect`, the command ends cleanly).

use std::io::Write;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use mosaic_runtime::bundle::CARRIERS;
use mosaic_runtime::ekf::StaticInitProblem;
use mosaic_runtime::imu::ImuSample;
use mosaic_runtime::inference_worker::{InferenceWorker, Submit, WorkerCounters};
use mosaic_runtime::pipeline::{InitialState, Pipeline, PipelineConfig, PipelineCounters, PoseEstimate, RoutingTally};
use mosaic_runtime::resample::{RateProbe, ResampleCounters, Resampler, MAX_INPUT_HZ, PROBE_INTERVALS};

use crate::emulate::WireProtocol;
use crate::notify::Notifier;
use crate::replay::{open_model, write_tum_line, FilterFlags, ReplayOptions, TUM_HEADER};
use crate::serial::{SerialImuSource, SourceError, SourceStats};
use crate::serve_adapt::ServeAdaptation;
use crate::serve_record::{RecordSource, RecordStats, Recorder};

/// Arguments of `mosaic serve`.
#[derive(Debug, Clone, clap::Args)]
pub struct ServeArgs {
    /// Serial device (e.g. /dev/ttyUSB0 or the pty path printed by `mosaic emulate --pty`).
    #[arg(long)]
    pub port: String,
    /// Baud rate (8N1).
    #[arg(long, default_value_t = 921_600)]
    pub baud: u32,
    /// Wire protocol.
    #[arg(long, value_enum)]
    pub protocol: WireProtocol,
    /// Model bundle.
    #[arg(long, default_value = "models/mosaic-v1")]
    pub model: PathBuf,
    /// Adapter checkpoint to apply.
    #[arg(long)]
    pub adapter: Option<PathBuf>,
    /// Expected carrier: vehicle, pedestrian, quadruped, drone.
    #[arg(long, default_value = "drone")]
    pub carrier: String,
    #[command(flatten)]
    pub filter: FilterFlags,
    /// Run the network on the reading thread at each window's due sample, as `mosaic replay`
    /// does (a recorded sequence then gives the replay's trajectory bit for bit), instead of on
    /// an inference worker thread. The sample that makes a window due then waits for the whole
    /// network.
    #[arg(long)]
    pub inline: bool,
    /// Pin the reading thread and the network's worker thread to this CPU (0-based; one of the
    /// CPUs the process may use). The background threads (online adaptation, the reference
    /// reader, the recorder; nice 10) are then kept on the process's other CPUs, where it has any.
    /// `--stats-json`'s `threads` says where each thread ran.
    #[arg(long)]
    pub cpu: Option<usize>,
    /// Run the reading thread (the filter, and with `--inline` the network) under SCHED_FIFO at
    /// this priority (1..=99). Needs CAP_SYS_NICE. The worker thread runs at SCHED_OTHER nice 10
    /// in any case, so that the reading thread preempts it.
    #[arg(long, value_parser = clap::value_parser!(i32).range(1..=99))]
    pub fifo: Option<i32>,
    /// The IMU's output data rate (Hz) when it is not the model's (the manifest's `rate_hz`,
    /// 200 Hz): the stream is then low-passed (above the model's rate) and interpolated onto the
    /// model's sample grid, as the training data were (`mosaic_runtime::resample`). `auto`
    /// measures it from the device timestamps (the median of the first 128 intervals; those
    /// samples are held, then used), and again after each reconnect. Without it the stream is
    /// taken to be at the model's rate, and windows of another span give no update.
    #[arg(long, value_parser = parse_imu_rate)]
    pub imu_rate_hz: Option<ImuRate>,
    /// Start the filter from a known state instead of waiting for a still half-second (a car
    /// already driving, a drone launched in flight): `T_NS,QW,QX,QY,QZ,VX,VY,VZ,PX,PY,PZ`, the IMU
    /// body's attitude R_B^W (w x y z), velocity (m/s) and position (m) in the world frame the
    /// poses are in (z up), holding at T_NS on the wire's clock (Xbus counts from its first
    /// sample). T_NS may be `first`: the state then holds 1 ns before the first sample, which is
    /// propagated from it. As `mosaic replay` starts a sequence whose meta.json says
    /// `"init": "reference"`, and as `mosaic_pipeline_init_state` in the C interface.
    #[arg(long, value_parser = parse_init_state, allow_hyphen_values = true)]
    pub init_state: Option<InitSpec>,
    /// Record the stream into this folder as a sequence `mosaic replay` reads (`imu.csv` as the
    /// samples came, before any resampling, and `meta.json`; the initial state of
    /// `--init-state` included), written by a background thread. The folder must not hold a
    /// recording already.
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// Also write the trajectory as a TUM file.
    #[arg(long)]
    pub tum: Option<PathBuf>,
    /// Write the final counters (pipeline, inference worker, serial source) to this JSON file
    /// when the command ends.
    #[arg(long)]
    pub stats_json: Option<PathBuf>,
    /// Online adaptation: the adapter checkpoint an adaptation thread (nice 10) writes after each
    /// round it keeps, and resumes from when it exists. Needs `--reference` and no `--adapter`.
    /// With the inference worker, each window's adapter cache row comes back with its result and
    /// kept adapters go to the worker's model; with `--inline` both happen on the reading thread.
    #[arg(long, requires = "reference")]
    pub adapt_checkpoint: Option<PathBuf>,
    /// The reference velocities that label online adaptation's windows: a file or FIFO of CSV
    /// lines `t_ns,v_x_mps,v_y_mps,v_z_mps,yaw_rad` (the IMU body's velocity and ZYX yaw in any
    /// world frame with z up, at times on the IMU's clock, in order, at 4 Hz or faster); other
    /// lines are counted and skipped. A FIFO is read as its lines come (dropped and counted when
    /// serve falls behind); a file at the stream's pace, its samples handed over up to 10 s ahead
    /// of the IMU's (a recording's `reference.csv` re-runs its adaptation).
    #[arg(long, requires = "adapt_checkpoint")]
    pub reference: Option<PathBuf>,
    /// Least time between the starts of two adaptation rounds, s (0: back to back).
    #[arg(long, default_value_t = 1.25, requires = "adapt_checkpoint")]
    pub adapt_round_interval_s: f64,
    /// When the stream ends (`--exit-on-disconnect`) or serve is stopped (SIGINT, SIGTERM,
    /// SIGHUP): this many more adaptation rounds on the buffered windows before the command ends
    /// (their kept adapters are checkpointed; a second signal ends the command at once).
    #[arg(long, default_value_t = 0, requires = "adapt_checkpoint")]
    pub adapt_final_rounds: u32,
    /// Online adaptation's source anchors (`--no-anchors` for a domain far from the base's, such
    /// as a vehicle it was not trained on, where their guard refuses most rounds).
    #[command(flatten)]
    pub anchors: crate::adapt_cmd::AnchorArgs,
    /// Print every N-th pose on stdout (1 = every sample; not with `--no-stdout`).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..), conflicts_with = "no_stdout")]
    pub every: u64,
    /// No JSON poses on stdout (status and TUM only).
    #[arg(long)]
    pub no_stdout: bool,
    /// End when the stream disconnects instead of waiting for it to come back. Without it serve
    /// runs until SIGINT (Ctrl-C), SIGTERM or SIGHUP, and then ends in the same way: the TUM
    /// file, the recording and `--stats-json` completed (a second signal ends it at once).
    #[arg(long)]
    pub exit_on_disconnect: bool,
    /// No live status line on stderr.
    #[arg(long)]
    pub quiet: bool,
}

/// One JSON line per pose (README, "Serial streaming"): world frame z up, SI units, 1-sigma
/// uncertainties from the filter's covariance diagonal, the position covariance's upper
/// triangle (xx, xy, xz, yy, yz, zz), and the pose in the odometry frame (continuous through the
/// filter's corrections).
fn write_pose(out: &mut impl Write, p: &PoseEstimate) -> std::io::Result<()> {
    let (q, qo) = (p.q_wb.quaternion(), p.q_ob.quaternion());
    let (ps, vs, a, c) = (&p.p_sigma_m, &p.v_sigma_mps, &p.att_sigma_rad, &p.p_cov_m2);
    writeln!(
        out,
        "{{\"t_ns\":{},\"p_w_m\":[{:.6},{:.6},{:.6}],\"q_wxyz\":[{:.9},{:.9},{:.9},{:.9}],\"v_w_mps\":[{:.6},{:.6},{:.6}],\"p_sigma_m\":[{:.6},{:.6},{:.6}],\"p_cov_m2\":[{:.6e},{:.6e},{:.6e},{:.6e},{:.6e},{:.6e}],\"v_sigma_mps\":[{:.6},{:.6},{:.6}],\"att_sigma_rad\":[{:.6},{:.6},{:.6}],\"updated\":{},\"p_o_m\":[{:.6},{:.6},{:.6}],\"q_o_wxyz\":[{:.9},{:.9},{:.9},{:.9}],\"v_o_mps\":[{:.6},{:.6},{:.6}]}}",
        p.t_ns,
        p.p_w_m.x,
        p.p_w_m.y,
        p.p_w_m.z,
        q.w,
        q.i,
        q.j,
        q.k,
        p.v_w_mps.x,
        p.v_w_mps.y,
        p.v_w_mps.z,
        ps.x,
        ps.y,
        ps.z,
        c[(0, 0)],
        c[(0, 1)],
        c[(0, 2)],
        c[(1, 1)],
        c[(1, 2)],
        c[(2, 2)],
        vs.x,
        vs.y,
        vs.z,
        a.x,
        a.y,
        a.z,
        p.updated,
        p.p_o_m.x,
        p.p_o_m.y,
        p.p_o_m.z,
        qo.w,
        qo.i,
        qo.j,
        qo.k,
        p.v_o_mps.x,
        p.v_o_mps.y,
        p.v_o_mps.z
    )
}

/// Opens the port, retrying every 0.5 s while it is not there (a device not yet plugged in or
/// enumerated). None: serve was asked to stop first, and then ends as at the end of an empty
/// stream (exit status 0, its outputs written with no pose), as a stop while reconnecting does.
fn open_until_ready(args: &ServeArgs, notify: &mut Notifier) -> Result<Option<SerialImuSource>> {
    let mut warned = false;
    loop {
        notify.tick();
        if let Some(signal) = crate::stop::requested() {
            eprintln!("\n[serve] {signal} before {} opened: nothing was served", args.port);
            return Ok(None);
        }
        match SerialImuSource::open(&args.port, args.baud, args.protocol.into()) {
            Ok(s) => {
                notify.serving();
                return Ok(Some(s));
            }
            Err(e @ SourceError::Open { .. }) => {
                if args.exit_on_disconnect {
                    return Err(e.into());
                }
                if !warned {
                    eprintln!("[serve] {e}; retrying every 0.5 s");
                    warned = true;
                }
                std::thread::sleep(Duration::from_millis(500));
            }
            Err(e) => return Err(e.into()),
        }
    }
}

/// Where the network runs, and what the status line reports about it.
enum Network {
    /// On the reading thread, at the window's due sample.
    Inline {
        /// Time of the last window's due sample (ms), the network included.
        window_ms_last: f64,
        window_ms_max: f64,
        windows_seen: u64,
    },
    /// On an inference worker thread.
    Worker {
        worker: InferenceWorker,
        /// Sample count at which the window in flight was handed over.
        due_at: Option<u64>,
        /// Samples from a window's due sample to the first sample whose pose carries its update.
        delay_last: u64,
        delay_max: u64,
    },
}

impl Network {
    /// Before `push`: applies a result the worker has finished. True when a segment update of
    /// it passed the gate (the pose of this sample then carries it).
    fn apply_finished(&mut self, pipe: &mut Pipeline, samples: u64) -> Result<bool> {
        let Network::Worker { worker, due_at, delay_last, delay_max } = self else { return Ok(false) };
        let Some(accepted) = worker.poll_apply(pipe)? else { return Ok(false) };
        if let Some(d) = due_at.take() {
            // `d` counts the due sample itself; the update is in the pose of sample `samples`.
            *delay_last = samples + 1 - d;
            *delay_max = (*delay_max).max(*delay_last);
        }
        Ok(accepted)
    }

    /// After `push`: hands a window that has just fallen due to the worker, or (inline) notes
    /// the time of the sample that ran the network.
    fn after_push(&mut self, pipe: &Pipeline, samples: u64, t0: Instant) {
        match self {
            Network::Inline { window_ms_last, window_ms_max, windows_seen } => {
                let windows = pipe.counters().windows;
                if windows != *windows_seen {
                    *windows_seen = windows;
                    *window_ms_last = t0.elapsed().as_secs_f64() * 1e3;
                    *window_ms_max = window_ms_max.max(*window_ms_last);
                }
            }
            Network::Worker { worker, due_at, .. } => {
                if worker.submit(pipe) == Submit::Submitted {
                    *due_at = Some(samples);
                }
            }
        }
    }

    fn worker_counters(&self) -> Option<WorkerCounters> {
        match self {
            Network::Inline { .. } => None,
            Network::Worker { worker, .. } => Some(worker.counters()),
        }
    }

    /// The status line's part about the network (formatted in place: no allocation in the loop).
    fn status(&self) -> NetworkStatus<'_> {
        NetworkStatus(self)
    }

    /// Waits for the window in flight and stops the worker thread.
    fn finish(&mut self) {
        if let Network::Worker { worker, .. } = self {
            worker.finish();
        }
    }
}

/// The status line's router field: the carrier the last window was routed to, with its weight,
/// and the mismatch for the expected carrier (the score on-device adaptation ranks windows by).
struct RouterStatus(Option<mosaic_runtime::pipeline::WindowInfo>);

impl std::fmt::Display for RouterStatus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let Some(w) = self.0 else { return f.write_str("router -") };
        let top = (0..CARRIERS.len()).fold(0, |b, k| if w.weights[k] > w.weights[b] { k } else { b });
        write!(f, "router {} {:.2} (mismatch {:.2})", CARRIERS[top], w.weights[top], w.mismatch)
    }
}

/// Where a thread runs, as read back from the kernel after its set-up.
#[derive(Debug, Clone, serde::Serialize)]
pub(crate) struct ThreadPlacement {
    /// CPUs the thread may run on.
    cpus: Vec<usize>,
    /// Its scheduling policy, e.g. `SCHED_FIFO 50` (`unknown` where it cannot be read).
    policy: String,
}

impl ThreadPlacement {
    /// The calling thread's.
    fn current() -> Self {
        let policy = mosaic_sched::current_thread_policy().map_or_else(|| "unknown".to_string(), |p| p.describe());
        Self { cpus: mosaic_sched::allowed_cpus(), policy }
    }
}

impl std::fmt::Display for ThreadPlacement {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "CPUs {:?}, {}", self.cpus, self.policy)
    }
}

/// Where serve's background threads run (online adaptation's trainer, the reference reader, the
/// recorder): at SCHED_OTHER nice 10 and, with `--cpu`, on the process's other CPUs, so that a
/// training round or a slow disk never takes the CPU of the reading and worker threads (with one
/// CPU allowed, they share it). Each thread reports where it ended up, for the `threads` list.
#[derive(Clone)]
pub(crate) struct Background {
    /// CPUs to pin to; `None` (no `--cpu`): the process's.
    cpus: Option<Vec<usize>>,
    report: std::sync::mpsc::Sender<(&'static str, ThreadPlacement, Option<String>)>,
}

/// The receiving end of [`Background`]'s reports.
type BackgroundReports = std::sync::mpsc::Receiver<(&'static str, ThreadPlacement, Option<String>)>;

impl Background {
    fn new(args: &ServeArgs) -> (Self, BackgroundReports) {
        let cpus = args.cpu.map(|cpu| {
            let others: Vec<usize> = mosaic_sched::allowed_cpus().into_iter().filter(|&c| c != cpu).collect();
            if others.is_empty() {
                vec![cpu]
            } else {
                others
            }
        });
        let (report, rx) = std::sync::mpsc::channel();
        (Self { cpus, report }, rx)
    }

    /// Run first on the background thread `name`: its CPUs, its priority, and the report.
    pub(crate) fn enter(&self, name: &'static str) {
        let (placement, problem) = lower_this_thread(self.cpus.as_deref());
        // serve waits for the report right after starting its threads; it cannot be gone.
        let _ = self.report.send((name, placement, problem));
    }

    /// [`Background::enter`] as a set-up closure for a thread another crate starts.
    pub(crate) fn setup(&self, name: &'static str) -> impl Fn() + Send + Sync + 'static {
        let me = self.clone();
        move || me.enter(name)
    }
}

/// Puts the calling thread at SCHED_OTHER nice 10 (below the reading thread, whatever its policy),
/// on `cpus` when given (else on the CPUs it inherited); returns where it ended up and what
/// could not be done.
fn lower_this_thread(cpus: Option<&[usize]>) -> (ThreadPlacement, Option<String>) {
    let mut problems = Vec::new();
    if let Some(cpus) = cpus {
        if let Err(e) = mosaic_sched::pin_current_thread(cpus) {
            problems.push(e);
        }
    }
    if let Err(e) = mosaic_sched::set_low_priority(mosaic_sched::LowPriority::Nice(10)) {
        problems.push(e);
    }
    (ThreadPlacement::current(), (!problems.is_empty()).then(|| problems.join("; ")))
}

/// Waits for the reports of the `expected` background threads started; one missing after a few
/// seconds is an error (its thread did not start).
fn background_placements(rx: &BackgroundReports, expected: usize) -> Result<Vec<(&'static str, ThreadPlacement)>> {
    let mut out = Vec::with_capacity(expected);
    for _ in 0..expected {
        let (name, placement, problem) = rx
            .recv_timeout(std::time::Duration::from_secs(10))
            .context("a background thread did not report where it runs")?;
        if let Some(p) = problem {
            eprintln!("[serve] warning: the {name} thread could not be placed as asked: {p}");
        }
        out.push((name, placement));
    }
    out.sort_by_key(|(name, _)| *name);
    Ok(out)
}

/// Pins the reading thread (`--cpu`) and puts it under SCHED_FIFO (`--fifo`), as
/// [`check_reading_thread_placement`] found possible at start.
fn place_reading_thread(args: &ServeArgs) -> Result<ThreadPlacement> {
    if let Some(cpu) = args.cpu {
        mosaic_sched::pin_current_thread(&[cpu]).map_err(|e| anyhow::anyhow!("--cpu {cpu}: {e}"))?;
    }
    if let Some(prio) = args.fifo {
        mosaic_sched::set_fifo(prio).map_err(|e| fifo_refused(prio, &e))?;
    }
    Ok(ThreadPlacement::current())
}

/// Whether the reading thread can be placed as asked, before anything is started or written (a
/// start refused later would leave a `--record` folder that the next start may not reuse):
/// `--cpu` among the process's CPUs, and `--fifo` tried and undone on this thread.
fn check_reading_thread_placement(args: &ServeArgs) -> Result<()> {
    if let Some(cpu) = args.cpu {
        let allowed = mosaic_sched::allowed_cpus();
        anyhow::ensure!(allowed.contains(&cpu), "--cpu {cpu}: this process may only use CPUs {allowed:?}");
    }
    if let Some(prio) = args.fifo {
        mosaic_sched::set_fifo(prio).map_err(|e| fifo_refused(prio, &e))?;
        mosaic_sched::set_normal().map_err(|e| anyhow::anyhow!("--fifo {prio}: undoing the check: {e}"))?;
    }
    Ok(())
}

fn fifo_refused(prio: i32, e: &str) -> anyhow::Error {
    anyhow::anyhow!(
        "--fifo {prio}: {e}; SCHED_FIFO needs CAP_SYS_NICE (run as root, `sudo setcap cap_sys_nice+ep` on the binary, or an rtprio limit in /etc/security/limits.conf)"
    )
}

/// Starts the worker thread with `model`: pinned like the reading thread (inherited) and at
/// SCHED_OTHER nice 10 (explicitly, since a SCHED_FIFO reading thread passes its policy on).
/// Returns the worker, where it runs, and why its priority could not be lowered (not Linux).
/// With `capture`, each result carries its window's adapter cache row (online adaptation).
fn start_worker(
    model: mosaic_runtime::model::MosaicModel,
    capture: bool,
) -> Result<(InferenceWorker, ThreadPlacement, Option<String>)> {
    let (tx, rx) = std::sync::mpsc::channel();
    let setup = move || {
        // The receiver waits for this message right after the set-up; it cannot be gone.
        let _ = tx.send(lower_this_thread(None));
        Ok(())
    };
    let worker = if capture {
        InferenceWorker::with_cache_capture(model, setup)?
    } else {
        InferenceWorker::with_setup(model, setup)?
    };
    let (placement, warning) = rx.recv().context("the inference worker thread did not report its placement")?;
    Ok((worker, placement, warning))
}

/// [`Network::status`].
struct NetworkStatus<'a>(&'a Network);

impl std::fmt::Display for NetworkStatus<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.0 {
            Network::Inline { window_ms_last, window_ms_max, .. } => {
                write!(f, "window {window_ms_last:.1} ms (max {window_ms_max:.1})")
            }
            Network::Worker { worker, delay_last, delay_max, .. } => {
                let c = worker.counters();
                write!(
                    f,
                    "update delay {delay_last} samples (max {delay_max})  windows dropped busy {} stale {} failed {}",
                    c.dropped_busy + c.dropped_missed,
                    c.results_stale,
                    c.failed
                )
            }
        }
    }
}

/// Two mistakes of a new IMU set-up that leave `serve` running without what it is for, each
/// reported once on stderr, even with `--quiet`: a specific force that is not gravity (no
/// initialisation, so no poses) and a stream at another rate than the model's (no network
/// updates, so the poses are dead reckoning).
/// With `--imu-rate-hz`, a third: the timestamps say another rate than the one given (the
/// resampler's low-pass is then designed for the wrong rate).
#[derive(Debug, Default)]
struct SetupWarnings {
    rate: bool,
    gravity: bool,
    given_rate: bool,
    gyro_units: bool,
    /// A frame stamped ahead was reported.
    stamped_ahead: bool,
    /// Clock jumps already reported.
    clock_jumps: u64,
}

impl SetupWarnings {
    fn check(&mut self, pipe: &Pipeline, s: &SourceStats, model_rate_hz: f64, resampling: &Resampling) {
        if let (false, Some(r)) = (self.given_rate, &resampling.current) {
            let c = r.counters();
            if c.samples_in >= 200 && c.intervals_off_rate > c.samples_in / 2 {
                self.given_rate = true;
                eprintln!(
                    "\n[serve] warning: --imu-rate-hz {} but the IMU's timestamps give {:.0} Hz ({} of {} intervals \
                     more than 10 % off): give the rate the IMU runs at",
                    r.input_rate_hz(),
                    s.device_rate_hz,
                    c.intervals_off_rate,
                    c.samples_in
                );
            }
        }
        if !self.rate && pipe.counters().windows_skipped_rate > 0 {
            self.rate = true;
            eprintln!(
                "\n[serve] warning: the IMU's timestamps give {:.0} Hz (arriving at {:.0} Hz) but the model's \
                 windows need {model_rate_hz} Hz: windows skipped, no network updates (counter \
                 windows_skipped_rate). Give the IMU's rate with --imu-rate-hz (or auto) to resample it; timestamps are in ns",
                s.device_rate_hz, s.rate_hz
            );
        }
        let jumps = pipe.counters().clock_jumps;
        if jumps > self.clock_jumps {
            self.clock_jumps = jumps;
            eprintln!(
                "\n[serve] warning: the IMU's clock jumped back ({jumps} so far: a device that restarted its clock, or \
                 frames stamped far ahead in a row): the stream goes on from the new time base, the filter restarted \
                 from its own state (counter clock_jumps)"
            );
        }
        let ahead = pipe.counters().dropped_stamped_ahead + resampling.totals().map_or(0, |r| r.dropped_stamped_ahead);
        if !self.stamped_ahead && ahead > 0 {
            self.stamped_ahead = true;
            eprintln!(
                "\n[serve] warning: a frame stamped more than {:.0} ms ahead of the frames before and after it was \
                 dropped (a glitched timestamp; counter dropped_stamped_ahead counts them, this warning is not repeated)",
                pipe.config().max_gap_s * 1e3
            );
        }
        if let (false, Some(evidence)) = (self.gyro_units, pipe.gyro_units_problem()) {
            self.gyro_units = true;
            eprintln!(
                "\n[serve] warning: the gyroscope does not look like rad/s: {evidence}. A gyroscope in deg/s \
                 turns the filter 57 times too fast: convert it before the wire (rad/s = deg/s x pi/180)"
            );
        }
        if let (false, Some(problem @ StaticInitProblem::GravityMismatch { .. })) = (self.gravity, pipe.init_problem())
        {
            self.gravity = true;
            eprintln!(
                "\n[serve] warning: cannot initialise, {problem}: the stream must carry m/s^2 and rad/s \
                 (an accelerometer in g reads about 1)"
            );
        }
    }
}

/// `--imu-rate-hz`: a rate, or `auto`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ImuRate {
    /// The IMU's output data rate, Hz.
    Hz(f64),
    /// Measured from the device timestamps ([`RateProbe`]).
    Auto,
}

fn parse_imu_rate(s: &str) -> std::result::Result<ImuRate, String> {
    if s.eq_ignore_ascii_case("auto") {
        return Ok(ImuRate::Auto);
    }
    s.parse::<f64>().map(ImuRate::Hz).map_err(|_| format!("`{s}`: a rate in Hz, or `auto`"))
}

/// `--init-state`: the state, and when it holds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InitSpec {
    /// None: 1 ns before the first sample.
    t_ns: Option<i64>,
    state: InitialState,
}

impl InitSpec {
    /// The state, at its time or just before the first sample (at `first_t_ns`).
    fn at(&self, first_t_ns: i64) -> InitialState {
        InitialState { t_ns: self.t_ns.unwrap_or(first_t_ns - 1), ..self.state }
    }

    /// The state when its time was given (not `first`), known before any sample.
    fn explicit(&self) -> Option<InitialState> {
        self.t_ns.map(|t_ns| InitialState { t_ns, ..self.state })
    }
}

fn parse_init_state(s: &str) -> std::result::Result<InitSpec, String> {
    let fields: Vec<&str> = s.split(',').map(str::trim).collect();
    let [t, rest @ ..] = fields.as_slice() else { return Err("empty".to_string()) };
    if rest.len() != 10 {
        return Err(format!(
            "{} values: give T_NS,QW,QX,QY,QZ,VX,VY,VZ,PX,PY,PZ (11, comma-separated; T_NS may be `first`)",
            fields.len()
        ));
    }
    let t_ns = if t.eq_ignore_ascii_case("first") {
        None
    } else {
        Some(
            t.parse::<i64>()
                .map_err(|_| format!("T_NS `{t}`: an integer time in ns on the wire's clock, or `first`"))?,
        )
    };
    let mut x = [0.0f64; 10];
    for (v, f) in x.iter_mut().zip(rest) {
        *v = f.parse().map_err(|_| format!("`{f}` is not a number"))?;
    }
    let state = InitialState::new(t_ns.unwrap_or(0), [x[0], x[1], x[2], x[3]], [x[4], x[5], x[6]], [x[7], x[8], x[9]])
        .map_err(|e| e.to_string())?;
    Ok(InitSpec { t_ns, state })
}

/// `--imu-rate-hz auto` until the rate is known: the probe and the samples it has seen.
struct AutoRate {
    probe: RateProbe,
    held: Vec<ImuSample>,
}

impl AutoRate {
    fn new() -> Self {
        // Room for the probe's intervals twice over: every sample but the first gives one, unless
        // its stamp does not advance.
        Self { probe: RateProbe::new(), held: Vec::with_capacity(2 * PROBE_INTERVALS) }
    }

    /// Holds `s`; the measured rate once the probe has it.
    fn take(&mut self, s: ImuSample) -> Option<f64> {
        // A stream whose stamps do not advance would be held without end: past twice the probe's
        // intervals the oldest held sample is let go (the pipeline would drop such samples).
        if self.held.len() == self.held.capacity() {
            self.held.remove(0);
        }
        self.held.push(s);
        self.probe.push(s.t_ns)
    }
}

/// The resampler for the stream's current rate, and the counts of those it replaced:
/// `--imu-rate-hz auto` measures the rate again after each reconnect, and a device back at
/// another rate gets another resampler (or none at the model's rate).
#[derive(Default)]
struct Resampling {
    current: Option<Resampler>,
    /// The replaced resamplers' counts, summed; None while none was replaced.
    replaced: Option<ResampleCounters>,
}

impl Resampling {
    /// The resampler from now on (None: the stream is used as it comes).
    fn replace(&mut self, next: Option<Resampler>) {
        if let Some(r) = self.current.take() {
            self.replaced.get_or_insert_with(ResampleCounters::default).add(&r.counters());
        }
        self.current = next;
    }

    /// The run's counts over every resampler it had; None when it had none.
    fn totals(&self) -> Option<ResampleCounters> {
        let mut sum = match (&self.current, self.replaced) {
            (None, None) => return None,
            (_, replaced) => replaced.unwrap_or_default(),
        };
        if let Some(r) = &self.current {
            sum.add(&r.counters());
        }
        Some(sum)
    }
}

/// The resampler for `--imu-rate-hz`, or none when the stream is at the model's rate
/// ([`Resampler::unless_at`]).
fn resampler_for(rate: f64, model_rate_hz: f64, max_gap_s: f64) -> Result<Option<Resampler>> {
    let Some(r) =
        Resampler::unless_at(rate, model_rate_hz, max_gap_s).with_context(|| format!("--imu-rate-hz {rate}"))?
    else {
        return Ok(None);
    };
    let filter = if r.filters() {
        format!(
            "low-passed at {} Hz (twice, as the training data), delay {:.2} ms compensated, then ",
            mosaic_runtime::resample::ANTI_ALIAS_HZ,
            r.delay_ns() as f64 * 1e-6
        )
    } else {
        String::new()
    };
    eprintln!("[serve] the {rate} Hz stream is {filter}interpolated onto the model's {model_rate_hz} Hz grid");
    Ok(Some(r))
}

/// The `--stats-json` document: counters at the end of the run.
#[derive(serde::Serialize)]
struct StatsDoc<'a> {
    /// "inline" or "worker".
    network: &'static str,
    /// Each thread's CPUs and policy as read back from the kernel.
    threads: std::collections::BTreeMap<&'a str, &'a ThreadPlacement>,
    poses: u64,
    pipeline: PipelineCounters,
    worker: Option<WorkerCounters>,
    source: SourceStats,
    /// With `--imu-rate-hz`: summed over the run's resamplers (after a reconnect at another
    /// rate, `auto` replaces the resampler).
    resampler: Option<ResampleCounters>,
    /// Why the gyroscope does not look like rad/s, when the pipeline said so.
    gyro_units_suspect: Option<mosaic_runtime::units::GyroUnitsEvidence>,
    /// Windows the router weighed, their mean weights (vehicle, pedestrian, quadruped, drone;
    /// as replay's `metrics.json`) and the last one (weights, mismatch for `--carrier`).
    routing_windows: u64,
    mean_routing_weights: [f64; 4],
    last_window: Option<mosaic_runtime::pipeline::WindowInfo>,
    /// With `--adapt-checkpoint`: rounds run and kept, windows labelled and ingested, the
    /// reference lines read.
    adaptation: Option<crate::serve_adapt::ServeAdaptationStats>,
    /// With `--record`: the samples recorded and any not.
    record: Option<RecordStats>,
}

/// Whether the output file of `option` can be written, leaving it as it was: its folder is made
/// if need be (as `--record` and `mosaic replay --out` make theirs), a file there is opened for
/// appending and left alone, and where there is none one is created and removed again.
fn check_writable(option: &str, path: &std::path::Path) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("{option}: creating the folder {}", dir.display()))?;
    }
    let existed = path.exists();
    std::fs::OpenOptions::new()
        .append(true)
        .create(true)
        .open(path)
        .with_context(|| format!("{option}: {} cannot be written", path.display()))?;
    if !existed {
        std::fs::remove_file(path).with_context(|| format!("{option}: removing the check's {}", path.display()))?;
    }
    Ok(())
}

fn write_stats(path: &std::path::Path, doc: &StatsDoc<'_>) -> Result<()> {
    let text = serde_json::to_string_pretty(doc)?;
    std::fs::write(path, text + "\n").with_context(|| format!("writing {}", path.display()))
}

/// Runs the server until the stream ends (with `--exit-on-disconnect`), SIGINT, SIGTERM or
/// SIGHUP, or stdout closes (an error, once everything else is written).
pub fn run(args: &ServeArgs, rt: &mosaic_runtime::onnx::OrtRuntime) -> Result<()> {
    crate::stop::install().context("installing the SIGINT / SIGTERM / SIGHUP handler")?;
    // A stdout that closes (the process reading the poses went away) is a write error that ends
    // serve as the end of the stream does, not a SIGPIPE that kills it with its files unfinished.
    crate::stop::ignore_sigpipe();
    let carrier = CARRIERS
        .iter()
        .position(|c| *c == args.carrier)
        .with_context(|| format!("unknown carrier `{}`", args.carrier))?;
    if args.adapt_checkpoint.is_some() {
        anyhow::ensure!(
            args.adapter.is_none(),
            "--adapt-checkpoint starts from its checkpoint when it exists: leave --adapter out"
        );
    }
    if args.adapt_checkpoint.is_none() {
        // (--adapt-round-interval-s and --adapt-final-rounds are refused by the parser.)
        let given = args.anchors.given();
        anyhow::ensure!(
            given.is_empty(),
            "{} {} online adaptation: give --adapt-checkpoint and --reference, or leave {} out",
            given.join(", "),
            if given.len() == 1 { "is a setting of" } else { "are settings of" },
            if given.len() == 1 { "it" } else { "them" },
        );
    }
    check_reading_thread_placement(args)?;
    // The output files are checked first: a path that cannot be written then stops serve at once,
    // instead of once the port has opened (the TUM file) or after the whole run (the stats).
    for (option, path) in [("--tum", &args.tum), ("--stats-json", &args.stats_json)] {
        if let Some(p) = path {
            check_writable(option, p)?;
        }
    }
    let opts = ReplayOptions { filter: args.filter, ..ReplayOptions::quiet(&args.model, args.adapter.as_deref()) };
    let (bundle, mut model) = open_model(rt, &opts)?;
    let (background, background_reports) = Background::new(args);
    let mut background_threads = 0;
    // Online adaptation's settings, checked before a recording is created; the recording's copy of
    // the reference stream is named once the recorder has its folder.
    let mut adapt_start = match (&args.adapt_checkpoint, &args.reference) {
        (Some(checkpoint), Some(reference)) => {
            let a = crate::serve_adapt::AdaptStart {
                carrier,
                checkpoint,
                reference,
                round_interval_s: args.adapt_round_interval_s,
                anchors: &args.anchors,
                record_reference: None,
            };
            a.check()?;
            Some(a)
        }
        _ => None,
    };
    let mut cfg = PipelineConfig { carrier, ..PipelineConfig::default() }.with_bundle_calibration(&bundle);
    args.filter.apply_zero_velocity(&mut cfg);
    let model_rate_hz = cfg.model_rate_hz;
    let max_gap_s = cfg.max_gap_s;
    let mut resampling = Resampling::default();
    let mut auto_rate = match args.imu_rate_hz {
        None => None,
        Some(ImuRate::Hz(rate)) => {
            resampling.replace(resampler_for(rate, model_rate_hz, max_gap_s)?);
            None
        }
        Some(ImuRate::Auto) => Some(AutoRate::new()),
    };
    // With `auto`: the rate measured first (measured again after each reconnect).
    let mut measured_rate: Option<f64> = None;
    // Samples held while the rate was measured, fed before the next ones from the source.
    let mut backlog =
        std::collections::VecDeque::with_capacity(if auto_rate.is_some() { 2 * PROBE_INTERVALS } else { 0 });
    let mut recorder = match &args.record {
        Some(dir) => {
            let source = RecordSource {
                carrier: args.carrier.clone(),
                gravity_mps2: cfg.ekf.gravity_mps2,
                rate_hz: match args.imu_rate_hz {
                    None => Some(model_rate_hz),
                    Some(ImuRate::Hz(hz)) => Some(hz),
                    Some(ImuRate::Auto) => None,
                },
                port: args.port.clone(),
                protocol: format!("{:?}", args.protocol).to_lowercase(),
                reference: adapt_start.as_ref().map(|a| a.reference.display().to_string()),
            };
            let init = args.init_state.and_then(|spec| spec.explicit());
            let recorder = Recorder::start(dir, source, init, background.setup("record"))?;
            background_threads += 1;
            Some(recorder)
        }
        None => None,
    };
    let mut online = match adapt_start.as_mut() {
        Some(start) => {
            // Kept adapters are swapped into the adapter graphs, which are then open from the start.
            let m = mosaic_runtime::model::ModelOptions { adapter: true, theta: None };
            model = mosaic_runtime::model::MosaicModel::for_bundle(rt, &bundle, m, !args.filter.no_yaw_average)?;
            start.record_reference = recorder.as_ref().map(|r| r.dir().join(crate::serve_record::REFERENCE_FILE));
            let a = ServeAdaptation::start(rt, &bundle, start, &background)?;
            background_threads += 2;
            Some(a)
        }
        None => None,
    };
    let reader = place_reading_thread(args)?;
    let mut threads = vec![("reader", reader)];
    threads.extend(background_placements(&background_reports, background_threads)?);
    let (mut pipe, mut net): (Pipeline, Network) = if args.inline {
        let net = Network::Inline { window_ms_last: 0.0, window_ms_max: 0.0, windows_seen: 0 };
        (Pipeline::new(Some(model), cfg)?, net)
    } else {
        // The pipeline leaves due windows pending; the worker owns the model.
        let pipe = Pipeline::new(None, cfg.for_model_elsewhere(&model))?;
        let (worker, placement, warning) = start_worker(model, online.is_some())?;
        if let Some(w) = warning {
            eprintln!("[serve] the worker thread keeps the reading thread's priority: {w}");
        }
        threads.push(("worker", placement));
        (pipe, Network::Worker { worker, due_at: None, delay_last: 0, delay_max: 0 })
    };
    if !args.quiet {
        let list: Vec<String> = threads.iter().map(|(name, p)| format!("{name}: {p}")).collect();
        eprintln!("[serve] threads: {}", list.join("; "));
    }
    // The TUM file is created only now that everything else has been checked: a refused start
    // leaves an earlier run's as it was.
    let mut tum = match &args.tum {
        Some(p) => {
            let f = std::fs::File::create(p).with_context(|| format!("--tum: creating {}", p.display()))?;
            let mut f = std::io::BufWriter::new(f);
            writeln!(f, "{TUM_HEADER}")?;
            Some(f)
        }
        None => None,
    };
    // Under a `Type=notify` systemd unit: the start is accepted once this point is reached.
    let mut notify = Notifier::from_env(&args.port);
    if notify.active() && !args.quiet {
        match notify.keepalive() {
            Some(every) => eprintln!("[serve] systemd: notified of the start; watchdog keep-alive every {every:?}"),
            None => eprintln!("[serve] systemd: notified of the start (no watchdog)"),
        }
    }
    notify.ready();
    // None: stopped before the port opened (the loop then ends at once, as on a stop).
    let mut source = open_until_ready(args, &mut notify)?;
    // The start went through (the port is open, or serve was stopped first): the recording stays.
    if let Some(r) = recorder.as_mut() {
        r.accept();
    }
    let stdout = std::io::stdout();
    let mut out = std::io::BufWriter::new(stdout.lock());
    let mut n = 0u64;
    let mut samples = 0u64;
    let mut last_status = Instant::now();
    let mut routing = RoutingTally::default();
    let mut warnings = SetupWarnings::default();
    let mut init_state = args.init_state;
    // Why the JSON poses could not be written further (the process reading stdout went away):
    // serve then ends as at the end of the stream, and fails with it.
    let mut stdout_failed: Option<std::io::Error> = None;
    'stream: loop {
        notify.tick();
        if let Some(signal) = crate::stop::requested() {
            // (A stop before the port opened has said so already.)
            if !args.quiet && source.is_some() {
                eprintln!("\n[serve] {signal}: stopping as at the end of the stream (a second {signal} ends at once)");
            }
            break;
        }
        let Some(src) = source.as_mut() else { break };
        let sample = match backlog.pop_front() {
            Some(s) => s,
            None => match src.next_sample() {
                Ok(Some(s)) => {
                    if let Some(r) = recorder.as_mut() {
                        r.sample(&s);
                    }
                    s
                }
                Ok(None) => continue,
                Err(e) if e.is_disconnect() => {
                    if args.exit_on_disconnect {
                        if !args.quiet {
                            eprintln!("\n[serve] {e}: stream ended");
                        }
                        break;
                    }
                    eprintln!("\n[serve] {e}; reconnecting");
                    notify.reconnecting();
                    // Until the port is back, or serve is asked to stop (the loop's top then ends it).
                    while crate::stop::requested().is_none() {
                        notify.tick();
                        match src.reconnect() {
                            Ok(()) => {
                                notify.serving();
                                if let Some(r) = recorder.as_mut() {
                                    r.reconnected();
                                }
                                if args.imu_rate_hz == Some(ImuRate::Auto) {
                                    // The device may have come back at another rate (another
                                    // unit, or one configured afresh): measured again.
                                    auto_rate = Some(AutoRate::new());
                                }
                                break;
                            }
                            Err(_) => std::thread::sleep(Duration::from_millis(500)),
                        }
                    }
                    continue;
                }
                Err(e) => return Err(e.into()),
            },
        };
        if let Some(auto) = auto_rate.as_mut() {
            let Some(rate) = auto.take(sample) else { continue };
            let first_rate = measured_rate;
            eprintln!(
                "{}[serve] --imu-rate-hz auto: the IMU's timestamps give {rate} Hz (median of {PROBE_INTERVALS} intervals)",
                if first_rate.is_some() { "\n" } else { "" }
            );
            measured_rate.get_or_insert(rate);
            if rate > MAX_INPUT_HZ {
                // Not resampled: the pipeline's rate check then skips the windows and says so.
                resampling.replace(None);
                eprintln!(
                    "\n[serve] warning: --imu-rate-hz auto: {rate} Hz is faster than any IMU (over \
                     {MAX_INPUT_HZ} Hz): the timestamps must be in ns (microseconds read as ns give 1000 \
                     times the rate); not resampled"
                );
            } else {
                if let Some(r) = recorder.as_mut() {
                    r.measured_rate(rate);
                    match first_rate {
                        Some(first) if (rate / first - 1.0).abs() > mosaic_runtime::resample::SAME_RATE_TOLERANCE => {
                            eprintln!(
                                "[serve] note: the recording now holds samples at {first} and {rate} Hz (its \
                                 meta.json lists each connection's rate under measured_rates; mosaic replay and \
                                 adapt resample each time base from its own rate)"
                            );
                        }
                        _ => {}
                    }
                }
                resampling.replace(resampler_for(rate, model_rate_hz, max_gap_s)?);
                if resampling.current.is_none() {
                    eprintln!("[serve] the {rate} Hz stream is the model's rate: used as it comes");
                }
            }
            backlog.extend(auto.held.drain(..));
            auto_rate = None;
            continue;
        }
        // The sample as it came, or the model-grid samples it completes.
        let (one, resampled);
        let grid: &[ImuSample] = match resampling.current.as_mut() {
            Some(r) => {
                resampled = r.push(&sample);
                &resampled
            }
            None => {
                one = [sample];
                &one
            }
        };
        for sample in grid {
            let t0 = Instant::now();
            let applied = net.apply_finished(&mut pipe, samples)?;
            if let Some(o) = online.as_mut() {
                o.before_push(sample.t_ns);
            }
            if let Some(spec) = init_state.take() {
                let state = spec.at(sample.t_ns);
                pipe.init_at(&state)?;
                if let Some(r) = recorder.as_mut() {
                    r.initial_state(&state);
                }
                if !args.quiet {
                    eprintln!(
                        "[serve] started from the given state at t {} ns (first sample {} ns): no static initialisation",
                        state.t_ns, sample.t_ns
                    );
                }
            }
            let pose = pipe.push(sample);
            samples += 1;
            net.after_push(&pipe, samples, t0);
            if let Some(o) = online.as_mut() {
                match &mut net {
                    Network::Inline { .. } => o.after_push(&mut pipe)?,
                    Network::Worker { worker, .. } => o.after_worker_apply(&pipe, worker)?,
                }
            }
            routing.observe(&pipe);
            if let Some(mut p) = pose {
                p.updated |= applied;
                if !args.no_stdout && n.is_multiple_of(args.every) {
                    if let Err(e) = write_pose(&mut out, &p) {
                        stdout_failed = Some(e);
                        break 'stream;
                    }
                }
                if let Some(f) = tum.as_mut() {
                    write_tum_line(f, p.t_ns, &p.p_w_m, &p.q_wb)?;
                }
                n += 1;
            }
        }
        if last_status.elapsed() >= Duration::from_secs(1) {
            last_status = Instant::now();
            let s = src.stats();
            let c = pipe.counters();
            warnings.check(&pipe, &s, model_rate_hz, &resampling);
            let init_problem = pipe.init_problem();
            match init_problem {
                Some(problem) => notify.live_status(format_args!(
                    "serving {}: {:.0} Hz, samples {}, initialising: {problem}",
                    args.port, s.rate_hz, s.samples
                )),
                None => notify.live_status(format_args!(
                    "serving {}: {:.0} Hz, samples {}, dropped {}, corrupt {}, gaps {}, windows {}, updates {}/{}",
                    args.port,
                    s.rate_hz,
                    s.samples,
                    s.dropped_frames,
                    s.corrupt_frames,
                    s.seq_gaps,
                    c.windows,
                    c.updates_accepted,
                    c.updates_accepted + c.updates_rejected_gate + c.updates_rejected_invalid
                )),
            }
            if args.quiet {
                continue;
            }
            if let Some(problem) = init_problem {
                eprint!("\r[serve] {:.0} Hz  samples {}  initialising: {problem}   ", s.rate_hz, s.samples);
                continue;
            }
            eprint!(
                "\r[serve] {:.0} Hz  samples {}  dropped {}  corrupt {}  gaps {}  windows {}  {}  updates {}/{}  zero-velocity {} (segments left to them {})  {}   ",
                s.rate_hz, s.samples, s.dropped_frames, s.corrupt_frames, s.seq_gaps, c.windows, net.status(),
                c.updates_accepted, c.updates_accepted + c.updates_rejected_gate + c.updates_rejected_invalid,
                c.zero_velocity_accepted, c.segments_skipped_still, RouterStatus(routing.last_window)
            );
            if let Some(o) = &online {
                eprint!(" {}   ", o.status());
            }
            if let Err(e) = out.flush() {
                stdout_failed = Some(e);
                break 'stream;
            }
        }
    }
    notify.stopping();
    if let Some(e) = &stdout_failed {
        eprintln!("\n[serve] stdout: {e}: stopping as at the end of the stream");
    }
    if let Some(auto) = auto_rate.filter(|a| !a.held.is_empty()) {
        eprintln!(
            "\n[serve] warning: the stream ended after {} samples, before --imu-rate-hz auto had {PROBE_INTERVALS} \
             intervals to measure: none was used",
            auto.held.len()
        );
    }
    let source_stats = source.as_ref().map_or_else(SourceStats::default, SerialImuSource::stats);
    // A stream shorter than a status period still gets its warnings.
    warnings.check(&pipe, &source_stats, model_rate_hz, &resampling);
    // A result still in flight when the stream ended is not applied: no sample follows it.
    net.finish();
    if let Some(o) = &online {
        o.final_rounds(args.adapt_final_rounds);
    }
    if stdout_failed.is_none() {
        stdout_failed = out.flush().err();
    }
    if let Some(mut f) = tum {
        f.flush()?;
    }
    let record = recorder.as_mut().map(Recorder::finish);
    if let Some(r) = &record {
        match &r.error {
            Some(e) => eprintln!("[serve] warning: the recording in {} stopped: {e}", r.dir.display()),
            None if !args.quiet => eprintln!(
                "[serve] recorded {} samples into {} ({} not: the writer was behind)",
                r.samples,
                r.dir.display(),
                r.dropped_full
            ),
            None => {}
        }
    }
    let c = pipe.counters();
    if let Some(path) = &args.stats_json {
        let doc = StatsDoc {
            network: if args.inline { "inline" } else { "worker" },
            threads: threads.iter().map(|(name, p)| (*name, p)).collect(),
            poses: n,
            pipeline: c,
            worker: net.worker_counters(),
            source: source_stats,
            resampler: resampling.totals(),
            gyro_units_suspect: pipe.gyro_units_problem(),
            routing_windows: routing.windows,
            mean_routing_weights: routing.mean_weights(),
            last_window: routing.last_window,
            adaptation: online.as_ref().map(ServeAdaptation::stats),
            record,
        };
        write_stats(path, &doc)?;
    }
    if !args.quiet {
        eprintln!(
            "[serve] {} poses, {} windows, updates accepted {}, zero-velocity updates {} (segments left to them {}), {}",
            n, c.windows, c.updates_accepted, c.zero_velocity_accepted, c.segments_skipped_still, net.status()
        );
        if let Some(line) = crate::replay::bad_input(&c, resampling.totals().as_ref()) {
            eprintln!("[serve] bad input: {line} (counters in --stats-json)");
        }
    }
    match stdout_failed {
        // Everything else is written: the failure is the poses that stdout could not take.
        Some(e) => {
            Err(anyhow::Error::new(e).context("writing the JSON poses to stdout (the process reading it went away?)"))
        }
        None => Ok(()),
    }
}
