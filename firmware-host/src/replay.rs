//! `mosaic replay` and `mosaic eval`: recorded sequences through the live code path, metrics,
//! trajectories (TUM) and plots.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use mosaic_runtime::adapt::{read_reference_csv, RefSample, MAX_REFERENCE_GAP_S};
use mosaic_runtime::bundle::{Bundle, CARRIERS};
use mosaic_runtime::ekf::StaticInitProblem;
use mosaic_runtime::geometry::rz;
use mosaic_runtime::metrics::{self, Metrics, TrajPoint};
use mosaic_runtime::model::{ModelOptions, MosaicModel};
use mosaic_runtime::onnx::OrtRuntime;
use mosaic_runtime::pipeline::{default_filter_config, Pipeline, PipelineConfig, PipelineCounters, RoutingTally};
use mosaic_runtime::resample::ResampleCounters;
use mosaic_runtime::sequence::{rates_differ, GtState, Origin, Sequence};
use mosaic_runtime::units::GyroUnitsEvidence;
use serde::Serialize;

/// The filter and window flags of `replay`, `eval` and `serve`, so that the three run the same
/// filter on the same windows.
#[derive(Debug, Clone, Copy, Default, clap::Args)]
pub struct FilterFlags {
    /// Turn the zero-velocity updates off (on by default for pedestrians and quadrupeds; a walker
    /// riding a train reads still at speed).
    #[arg(long)]
    pub no_zupt: bool,
    /// Keep the network's segment updates over segments in which a zero-velocity update was
    /// applied (by default those segments are left to the zero-velocity updates).
    #[arg(long)]
    pub keep_stance_segments: bool,
    /// Run every window as given, without the yaw averaging that the bundle's manifest asks for
    /// (`yaw_average`).
    #[arg(long)]
    pub no_yaw_average: bool,
}

impl FilterFlags {
    /// The zero-velocity settings of these flags: `--no-zupt` turns the updates off,
    /// `--keep-stance-segments` keeps the network's segment updates over a stance.
    pub fn apply_zero_velocity(&self, cfg: &mut PipelineConfig) {
        *cfg = cfg.clone().with_zero_velocity_switches(self.no_zupt, self.keep_stance_segments);
    }
}

/// Options shared by replay and eval.
#[derive(Debug, Clone)]
pub struct ReplayOptions {
    pub model_dir: PathBuf,
    /// Adapter theta file (raw f32 or checkpoint); `None` runs the base model.
    pub adapter: Option<PathBuf>,
    /// Carrier override (name); otherwise the sequence's.
    pub carrier: Option<String>,
    pub progress: bool,
    pub plot: bool,
    /// Ground-truth velocities on these L0 axes in place of the network (`None`: the network).
    pub oracle: Option<OracleAxes>,
    /// Also run the filter on ground-truth velocities on all axes (the floor under the
    /// network-aided ATE) when the sequence has ground truth.
    pub floor: bool,
    /// The zero-velocity and yaw-averaging flags, for every run of the replay (network, floor,
    /// dead reckoning); the default keeps the bundle's yaw averaging and the zero-velocity
    /// updates of the carriers that use them (`PipelineConfig::zero_velocity`).
    pub filter: FilterFlags,
}

impl ReplayOptions {
    /// The network of `model_dir` (with `adapter`), no plots, no progress, no oracle run.
    pub fn quiet(model_dir: &Path, adapter: Option<&Path>) -> Self {
        Self {
            model_dir: model_dir.to_path_buf(),
            adapter: adapter.map(Path::to_path_buf),
            carrier: None,
            progress: false,
            plot: false,
            oracle: None,
            floor: false,
            filter: FilterFlags::default(),
        }
    }
}

/// Ground-truth velocities in place of the network ("oracle") on a subset of the window's L0
/// axes (x: the IMU's heading at the window start, y: left of it, z: up).
///
/// With all three axes it measures what the filter makes of a perfect network: the floor under
/// the network-aided ATE, set by the reference's own quality, by heading drift (velocities in
/// the heading frame leave yaw unobserved) and by the filter. With some axes it measures what
/// partial knowledge is worth, e.g. `yz` on a car: lateral and vertical velocity known, the
/// speed not.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OracleAxes {
    /// Whether L0 axis x, y, z carries the ground truth; the others carry no information.
    pub known: [bool; 3],
}

impl OracleAxes {
    /// Every axis.
    pub const ALL: Self = Self { known: [true; 3] };

    /// The axis letters, e.g. `xyz` or `yz`.
    pub fn label(&self) -> String {
        ['x', 'y', 'z'].iter().zip(self.known).filter(|(_, k)| *k).map(|(c, _)| *c).collect()
    }
}

impl std::str::FromStr for OracleAxes {
    type Err = anyhow::Error;

    fn from_str(s: &str) -> Result<Self> {
        let mut known = [false; 3];
        for ch in s.chars() {
            let i = match ch {
                'x' => 0,
                'y' => 1,
                'z' => 2,
                _ => bail!("oracle axes `{s}`: use the L0 axis letters x, y, z (e.g. `xyz`, `yz`)"),
            };
            if known[i] {
                bail!("oracle axes `{s}`: `{ch}` is given twice");
            }
            known[i] = true;
        }
        if !known.contains(&true) {
            bail!("oracle axes: give at least one of x, y, z");
        }
        Ok(Self { known })
    }
}

/// Per-sample variance of a ground-truth velocity axis ((m/s)^2). A 125-sample segment
/// aggregates it to 0.09 m/s (1-sigma), the order of the references' own velocity error (10 Hz
/// RTK, mocap and fused poses, differentiated): a tighter value makes the gate fight the
/// reference's noise instead of measuring the filter.
pub const ORACLE_VAR_M2PS2: f32 = 1.0;

/// Per-sample variance of an axis without information ((m/s)^2; 89 m/s per segment).
pub const ORACLE_UNKNOWN_VAR_M2PS2: f32 = 1e6;

/// Everything `metrics.json` holds.
#[derive(Debug, Clone, Serialize)]
pub struct ReplayReport {
    pub sequence: String,
    pub carrier: String,
    /// `recorded`, `simulated` or `unknown` (from the sequence's `meta.json`).
    pub origin: Origin,
    pub duration_s: f64,
    pub path_length_m: Option<f64>,
    pub ate_m: Option<f64>,
    pub rte_10s_m: Option<f64>,
    pub z_drift_m: Option<f64>,
    /// RMS roll-and-pitch error against ground truth, degrees (`metrics` module doc).
    pub tilt_rms_deg: Option<f64>,
    /// RMS heading error against ground truth after the start alignment, degrees.
    pub heading_rms_deg: Option<f64>,
    /// Fraction of samples whose position error is within 3 times the filter's own position
    /// sigma (square root of the position covariance's trace; `metrics::position_consistency`):
    /// near 1 for a consistent filter, well below for an overconfident one.
    pub position_within_3sigma: Option<f64>,
    /// Mean position NEES over the samples (`metrics::position_consistency`): 3 for a consistent
    /// filter, larger for an overconfident one.
    pub position_anees: Option<f64>,
    pub dead_reckoning_ate_m: Option<f64>,
    pub dead_reckoning_rte_10s_m: Option<f64>,
    /// ATE (m) with ground-truth velocities on all axes instead of the network: the filter's
    /// floor (`None` without ground truth or when not asked for).
    pub oracle_ate_m: Option<f64>,
    /// RTE over 10 s (m) of the same run.
    pub oracle_rte_10s_m: Option<f64>,
    pub realtime_factor: f64,
    pub updates_accepted: u64,
    pub updates_rejected: u64,
    pub windows: u64,
    pub init: String,
    pub model: String,
    pub adapter: Option<String>,
    /// Where the velocities of the main run came from: `network`, or `ground truth (<axes>)`.
    pub velocities: String,
    /// Zero-velocity updates: `on`, or `off` with the reason (the carrier is not a legged one, or
    /// `--no-zupt`); their counts are in `counters`. Serialised as that text.
    pub zero_velocity: ZeroVelocityUse,
    /// Network segment updates over a segment with a zero-velocity update: `skipped` (the
    /// default; counted in `counters.segments_skipped_still`), `kept (--keep-stance-segments)`, or
    /// `all kept (no zero-velocity updates)` where `zero_velocity` is off.
    pub stance_segments: &'static str,
    /// Yaw averaging of the network's windows (`mosaic_runtime::model::YawAverage`): `off`
    /// (the bundle asks for none), `off (--no-yaw-average)`, or the averaged carriers and copies.
    pub yaw_average: String,
    /// The sequence's IMU rate (median interval, Hz) when it was not the model's and the replay
    /// resampled it onto the model's grid (`mosaic_runtime::resample`); absent otherwise.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub resampled_from_hz: Option<f64>,
    pub counters: PipelineCounters,
    pub mean_routing_weights: [f64; 4],
    /// Why the gyroscope does not look like rad/s (`mosaic_runtime::units`), when the pipeline
    /// said so; absent otherwise.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gyro_units_suspect: Option<GyroUnitsEvidence>,
    /// With a velocity reference recorded beside the sequence (`reference.csv`, as `mosaic serve
    /// --record` writes with online adaptation): the run's velocity against it (speed, vertical
    /// and horizontal RMS error, distance; `metrics::velocity_against_reference`). What a field
    /// recording without ground truth is judged by. Absent without one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reference_velocity: Option<metrics::ReferenceVelocity>,
    /// The same for IMU dead reckoning through the same filter.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub dead_reckoning_reference_velocity: Option<metrics::ReferenceVelocity>,
}

/// Whether a run used zero-velocity updates, and why not when it did not.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ZeroVelocityUse {
    On,
    /// Switched off by `--no-zupt`.
    OffByFlag,
    /// Off because the carrier (its name, from `CARRIERS`) is not a legged one.
    OffForCarrier(&'static str),
}

impl std::fmt::Display for ZeroVelocityUse {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::On => f.write_str("on"),
            Self::OffByFlag => f.write_str("off (--no-zupt)"),
            Self::OffForCarrier(c) => write!(f, "off ({c}: for legged carriers only)"),
        }
    }
}

impl Serialize for ZeroVelocityUse {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

/// A run's trajectory: one point per IMU sample after initialisation, with its IMU index.
pub struct Run {
    pub points: Vec<(usize, TrajPoint)>,
    /// Per point: the filter's position covariance, world frame, m^2.
    pub p_cov_m2: Vec<nalgebra::Matrix3<f64>>,
    /// Per point: the filter's velocity, world frame, m/s.
    pub v_w_mps: Vec<nalgebra::Vector3<f64>>,
    /// Per point: the pose in the odometry frame (`PoseEstimate::p_o_m`, `q_ob`: continuous
    /// through the filter's corrections), for `odometry.tum`.
    pub odom: Vec<TrajPoint>,
    pub counters: PipelineCounters,
    pub wall_s: f64,
    pub mean_weights: [f64; 4],
    /// The pipeline's gyroscope-units verdict at the end of the run.
    pub gyro_units: Option<GyroUnitsEvidence>,
}

impl Run {
    /// A run of no poses yet, with room for `n`.
    pub fn with_capacity(n: usize) -> Self {
        Self {
            points: Vec::with_capacity(n),
            p_cov_m2: Vec::with_capacity(n),
            v_w_mps: Vec::with_capacity(n),
            odom: Vec::with_capacity(n),
            counters: PipelineCounters::default(),
            wall_s: 0.0,
            mean_weights: [0.0; 4],
            gyro_units: None,
        }
    }

    /// Adds the pose of IMU sample `i`.
    pub fn push_pose(&mut self, i: usize, pose: &mosaic_runtime::pipeline::PoseEstimate) {
        self.points.push((i, TrajPoint { t_ns: pose.t_ns, p_w_m: pose.p_w_m, q_wb: pose.q_wb }));
        self.p_cov_m2.push(pose.p_cov_m2);
        self.v_w_mps.push(pose.v_w_mps);
        self.odom.push(TrajPoint { t_ns: pose.t_ns, p_w_m: pose.p_o_m, q_wb: pose.q_ob });
    }

    /// Ends the run with the pipeline's counters and verdicts, the wall time and the routing.
    pub fn finish(mut self, p: &Pipeline, wall_s: f64, routing: &RoutingTally) -> Self {
        self.counters = p.counters();
        self.wall_s = wall_s;
        self.mean_weights = routing.mean_weights();
        self.gyro_units = p.gyro_units_problem();
        self
    }

    /// The velocity against the recorded reference `refs` ([`metrics::velocity_against_reference`]).
    pub fn against_reference(&self, refs: &[RefSample]) -> Option<metrics::ReferenceVelocity> {
        let est: Vec<(i64, nalgebra::Vector3<f64>)> =
            self.points.iter().zip(&self.v_w_mps).map(|((_, p), v)| (p.t_ns, *v)).collect();
        metrics::velocity_against_reference(&est, refs, MAX_REFERENCE_GAP_S)
    }
}

/// Streams `seq` through a pipeline, sample by sample.
pub fn run_pipeline(seq: &Sequence, model: Option<MosaicModel>, cfg: PipelineConfig, progress: bool) -> Result<Run> {
    run_with(seq, model, cfg, progress, None)
}

/// Streams `seq` through a pipeline whose windows get the ground-truth velocities on `axes`
/// (rotated into each window's L0 frame) instead of a network's; the filter keeps `cfg`'s
/// settings except Lambda_c, which is the uncalibrated default (the calibration describes a
/// network's variances, not these).
pub fn run_oracle(seq: &Sequence, mut cfg: PipelineConfig, axes: OracleAxes, progress: bool) -> Result<Run> {
    if seq.gt.is_none() {
        bail!("{}: ground-truth velocities need a sequence with ground truth", seq.name);
    }
    cfg.updates = true;
    cfg.external_velocity = true;
    cfg.ekf.lambda = default_filter_config().lambda;
    run_with(seq, None, cfg, progress, Some(axes))
}

/// Fills `vel`/`var` (`[T, 3]`) for the pending window `w` from the ground truth: the IMU index of
/// ring sample k is `points[k].0` (the pipeline emits one pose per sample it rings).
fn fill_oracle(
    w: &mosaic_runtime::pipeline::PendingWindow,
    points: &[(usize, TrajPoint)],
    gt: &[GtState],
    r_fw_gw: &nalgebra::Matrix3<f64>,
    axes: OracleAxes,
    vel: &mut [f32],
    var: &mut [f32],
) {
    let r_l0 = rz(w.psi0_rad).transpose() * r_fw_gw;
    for k in 0..w.len {
        let truth = points.get(w.start_index as usize + k).and_then(|(i, _)| gt.get(*i)).map(|g| r_l0 * g.v_w_mps);
        for ax in 0..3 {
            let (v, s2) = match truth {
                Some(v) if axes.known[ax] => (v[ax] as f32, ORACLE_VAR_M2PS2),
                _ => (0.0, ORACLE_UNKNOWN_VAR_M2PS2),
            };
            vel[3 * k + ax] = v;
            var[3 * k + ax] = s2;
        }
    }
}

fn run_with(
    seq: &Sequence,
    model: Option<MosaicModel>,
    cfg: PipelineConfig,
    progress: bool,
    oracle: Option<OracleAxes>,
) -> Result<Run> {
    let mut p: Pipeline = Pipeline::new(model, cfg)?;
    if let Some(state) = seq.initial_state() {
        p.init_at(&state)?;
    }
    let bar = if progress {
        let b = indicatif::ProgressBar::new(seq.imu.len() as u64);
        b.set_style(
            indicatif::ProgressStyle::with_template("{prefix:>24} [{bar:40}] {pos}/{len} samples {per_sec} eta {eta}")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
                .progress_chars("=> "),
        );
        b.set_prefix(seq.name.clone());
        Some(b)
    } else {
        None
    };
    let mut run = Run::with_capacity(seq.imu.len());
    let mut routing = RoutingTally::default();
    let gt = seq.gt.as_deref().unwrap_or(&[]);
    let (mut vel, mut var) = (vec![0f32; p.window_len() * 3], vec![0f32; p.window_len() * 3]);
    // The filter's world frame differs from the reference's by a yaw (a static start begins at
    // yaw 0): ground-truth velocities are rotated into the filter's world frame.
    let mut r_fw_gw = None;
    let t0 = Instant::now();
    for (i, s) in seq.imu.iter().enumerate() {
        if let Some(pose) = p.push(s) {
            if r_fw_gw.is_none() {
                r_fw_gw = gt.get(i).map(|g| rz(metrics::yaw(&pose.q_wb) - metrics::yaw(&g.q_wb)));
            }
            run.push_pose(i, &pose);
        }
        if let (Some(axes), Some(w)) = (oracle, p.pending_window()) {
            let r = r_fw_gw.unwrap_or_else(nalgebra::Matrix3::identity);
            fill_oracle(&w, &run.points, gt, &r, axes, &mut vel, &mut var);
            p.apply_window(&vel, &var)?;
        }
        routing.observe(&p);
        if let Some(b) = &bar {
            if i % 2000 == 0 {
                b.set_position(i as u64);
            }
        }
    }
    let wall_s = t0.elapsed().as_secs_f64();
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    if run.points.is_empty() {
        // Metrics of no trajectory are no result: say why instead.
        let why = match p.init_problem() {
            Some(problem @ StaticInitProblem::GravityMismatch { .. }) => {
                format!("{problem} (sequences carry m/s^2 and rad/s; an accelerometer in g reads about 1)")
            }
            Some(problem) => problem.to_string(),
            None => "no sample was used".to_string(),
        };
        bail!("{}: no pose, the filter never initialised: {why}", seq.name);
    }
    Ok(run.finish(&p, wall_s, &routing))
}

/// ATE, RTE and z-drift of a run against the sequence's ground truth (`None` without it).
pub fn metrics_of(run: &Run, seq: &Sequence) -> Option<Metrics> {
    let (est, g) = run.paired_with(seq)?;
    Some(metrics::compute(&est, &g, 200.0))
}

impl Run {
    /// The estimate and the ground truth at the same IMU samples; `None` without ground truth
    /// (or when an index falls outside it).
    pub fn paired_with(&self, seq: &Sequence) -> Option<(Vec<TrajPoint>, Vec<GtState>)> {
        let gt = seq.gt.as_ref()?;
        let est: Vec<TrajPoint> = self.points.iter().map(|(_, p)| *p).collect();
        let g: Vec<GtState> = self.points.iter().filter_map(|(i, _)| gt.get(*i).copied()).collect();
        (g.len() == est.len() && !est.is_empty()).then_some((est, g))
    }
}

/// Writes one TUM line (`t_s x y z qx qy qz qw`).
pub fn write_tum_line(
    out: &mut impl Write,
    t_ns: i64,
    p: &nalgebra::Vector3<f64>,
    q_wb: &nalgebra::UnitQuaternion<f64>,
) -> std::io::Result<()> {
    let q = q_wb.quaternion();
    writeln!(
        out,
        "{:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9}",
        t_ns as f64 * 1e-9,
        p.x,
        p.y,
        p.z,
        q.i,
        q.j,
        q.k,
        q.w
    )
}

/// Header line of the project's TUM files.
pub const TUM_HEADER: &str = "# timestamp_s tx ty tz qx qy qz qw  (world frame z up, body-to-world attitude)";

/// Header line of `odometry.tum`.
const ODOM_TUM_HEADER: &str =
    "# timestamp_s tx ty tz qx qy qz qw  (odometry frame: the world frame moved by each correction, z up, body-to-odometry attitude)";

/// Writes a TUM trajectory (`t_s x y z qx qy qz qw`).
pub fn write_tum(path: &Path, points: &[(usize, TrajPoint)]) -> Result<()> {
    write_tum_with(path, TUM_HEADER, points.iter().map(|(_, p)| p))
}

/// Writes a TUM trajectory under `header` (the frame it is in).
fn write_tum_with<'a>(path: &Path, header: &str, points: impl Iterator<Item = &'a TrajPoint>) -> Result<()> {
    let mut f =
        std::io::BufWriter::new(std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?);
    writeln!(f, "{header}")?;
    for p in points {
        write_tum_line(&mut f, p.t_ns, &p.p_w_m, &p.q_wb)?;
    }
    f.flush()?;
    Ok(())
}

/// Loads the runtime, bundle and model for `opts`.
pub fn open_model(rt: &OrtRuntime, opts: &ReplayOptions) -> Result<(Bundle, MosaicModel)> {
    let bundle = Bundle::load(&opts.model_dir)?;
    let theta = match &opts.adapter {
        Some(p) => Some(crate::adapt_io::load_theta(p, bundle.manifest.theta_len)?),
        None => None,
    };
    let opts_model = ModelOptions { adapter: theta.is_some(), theta };
    let model = MosaicModel::for_bundle(rt, &bundle, opts_model, !opts.filter.no_yaw_average)?;
    Ok((bundle, model))
}

/// Index in `CARRIERS` of a carrier name, or an error that lists the names.
pub fn carrier_by_name(name: &str) -> Result<usize> {
    CARRIERS.iter().position(|c| *c == name).with_context(|| format!("unknown carrier `{name}` (one of {CARRIERS:?})"))
}

fn carrier_index(opts: &ReplayOptions, seq: &Sequence) -> Result<usize> {
    match &opts.carrier {
        Some(name) => carrier_by_name(name),
        None => Ok(seq.carrier.unwrap_or(3)),
    }
}

/// `seq` resampled onto the model's grid (`model_rate_hz`) when its IMU is at another rate, with
/// that rate (median interval, Hz) and a note on stderr; None when it is at the model's rate.
/// Shared by `replay`, `eval` and `adapt`.
pub fn at_model_rate(seq: &Sequence, model_rate_hz: f64, max_gap_s: f64) -> Result<Option<(Sequence, f64)>> {
    let bases = seq.imu_time_bases(max_gap_s);
    let resampled = seq.resampled_over(&bases, model_rate_hz, max_gap_s)?;
    if let Some((_, from)) = &resampled {
        if !rates_differ(&bases, *from) {
            eprintln!("[{}] IMU at {from:.1} Hz, resampled onto the model's {model_rate_hz} Hz grid", seq.name);
        } else {
            let rates: Vec<String> =
                bases.iter().map(|b| format!("{:.1} Hz from sample {}", b.rate_hz, b.first)).collect();
            eprintln!(
                "[{}] IMU at different rates in its {} time bases ({}): each resampled from its own onto the \
                 model's {model_rate_hz} Hz grid (one at that rate is left as it is)",
                seq.name,
                bases.len(),
                rates.join(", ")
            );
        }
    }
    Ok(resampled)
}

/// Replays one sequence into `out` and returns its report.
pub fn replay(rt: &OrtRuntime, opts: &ReplayOptions, seq: &Sequence, out: &Path) -> Result<ReplayReport> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let reference_path = seq.dir.join(crate::serve_record::REFERENCE_FILE);
    let reference = if reference_path.is_file() { Some(read_reference_csv(&reference_path)?) } else { None };
    let (bundle, model) = open_model(rt, opts)?;
    let carrier = carrier_index(opts, seq)?;
    let mut cfg = PipelineConfig { carrier, ..PipelineConfig::default() }.with_bundle_calibration(&bundle);
    // A recording at another rate than the model's (an ASL folder at 400 Hz, say) is put on the
    // model's grid as a live stream would be (`serve --imu-rate-hz`); canonical sequences are
    // at 200 Hz already.
    let resampled = at_model_rate(seq, cfg.model_rate_hz, cfg.max_gap_s)?;
    let (seq, resampled_from_hz) = match &resampled {
        Some((r, from)) => (r, Some(*from)),
        None => (seq, None),
    };
    cfg.ekf.gravity_mps2 = seq.gravity_mps2;
    opts.filter.apply_zero_velocity(&mut cfg);
    let zero_velocity = if opts.filter.no_zupt {
        ZeroVelocityUse::OffByFlag
    } else if cfg.zero_velocity.enabled_for(carrier) {
        ZeroVelocityUse::On
    } else {
        ZeroVelocityUse::OffForCarrier(CARRIERS[carrier])
    };
    let stance_segments = match (&zero_velocity, cfg.zero_velocity.skip_segments_with_stance) {
        (ZeroVelocityUse::On, true) => "skipped",
        (ZeroVelocityUse::On, false) => "kept (--keep-stance-segments)",
        _ => "all kept (no zero-velocity updates)",
    };
    let yaw_average = match (model.yaw_average(), bundle.manifest.yaw_average.as_ref()) {
        (Some(y), _) => {
            let names: Vec<&str> = (0..CARRIERS.len()).filter(|&c| y.averages(c)).map(|c| CARRIERS[c]).collect();
            format!("{}: {} copies", names.join(", "), y.copies())
        }
        (None, Some(_)) => "off (--no-yaw-average)".to_string(),
        (None, None) => "off".to_string(),
    };
    let (run, velocities) = match opts.oracle {
        Some(axes) => (run_oracle(seq, cfg.clone(), axes, opts.progress)?, format!("ground truth ({})", axes.label())),
        None => (run_pipeline(seq, Some(model), cfg.clone(), opts.progress)?, "network".to_string()),
    };
    let floor = match (opts.floor, &seq.gt) {
        (true, Some(_)) => metrics_of(&run_oracle(seq, cfg.clone(), OracleAxes::ALL, false)?, seq),
        _ => None,
    };
    let dr = run_pipeline(seq, None, PipelineConfig { updates: false, ..cfg }, false)?;
    write_tum(&out.join("trajectory.tum"), &run.points)?;
    write_tum(&out.join("dead_reckoning.tum"), &dr.points)?;
    write_tum_with(&out.join("odometry.tum"), ODOM_TUM_HEADER, run.odom.iter())?;
    // One pairing with the ground truth serves the metrics and the consistency check.
    let paired = run.paired_with(seq);
    let m = paired.as_ref().map(|(e, g)| metrics::compute(e, g, 200.0));
    let errors = paired.as_ref().map(|(e, g)| metrics::position_errors(e, g, &run.p_cov_m2));
    let consistency = errors.as_deref().and_then(metrics::consistency_of);
    if let Some(errors) = &errors {
        write_errors_csv(&out.join("errors.csv"), seq, errors)?;
    }
    let mdr = metrics_of(&dr, seq);
    let c = run.counters;
    let report = ReplayReport {
        sequence: seq.name.clone(),
        carrier: CARRIERS[carrier].to_string(),
        origin: seq.origin,
        duration_s: seq.duration_s(),
        path_length_m: m.map(|m| m.path_length_m),
        ate_m: m.map(|m| m.ate_m),
        rte_10s_m: m.and_then(|m| m.rte_10s_m),
        z_drift_m: m.map(|m| m.z_drift_m),
        tilt_rms_deg: m.map(|m| m.tilt_rms_deg),
        heading_rms_deg: m.map(|m| m.heading_rms_deg),
        position_within_3sigma: consistency.map(|c| c.within_3sigma),
        position_anees: consistency.map(|c| c.anees),
        dead_reckoning_ate_m: mdr.map(|m| m.ate_m),
        dead_reckoning_rte_10s_m: mdr.and_then(|m| m.rte_10s_m),
        oracle_ate_m: floor.map(|m| m.ate_m),
        oracle_rte_10s_m: floor.and_then(|m| m.rte_10s_m),
        realtime_factor: if run.wall_s > 0.0 { seq.duration_s() / run.wall_s } else { f64::INFINITY },
        updates_accepted: c.updates_accepted,
        updates_rejected: c.updates_rejected_gate + c.updates_rejected_invalid,
        windows: c.windows,
        init: seq.init.name().to_string(),
        model: opts.model_dir.display().to_string(),
        adapter: opts.adapter.as_ref().map(|p| p.display().to_string()),
        velocities,
        zero_velocity,
        stance_segments,
        yaw_average,
        resampled_from_hz,
        counters: c,
        mean_routing_weights: run.mean_weights,
        gyro_units_suspect: run.gyro_units,
        reference_velocity: reference.as_ref().and_then(|r| run.against_reference(&r.samples)),
        dead_reckoning_reference_velocity: reference.as_ref().and_then(|r| dr.against_reference(&r.samples)),
    };
    let json = serde_json::to_string_pretty(&report)?;
    std::fs::write(out.join("metrics.json"), json + "\n")?;
    if opts.plot {
        let label = if opts.oracle.is_some() { "ground-truth velocities + EKF" } else { "MosaicIMU + EKF" };
        plot_run(out, seq, &run, &dr, label)?;
        if let Some(errors) = &errors {
            let t0 = seq.imu.first().map_or(0, |s| s.t_ns);
            let samples: Vec<crate::plot::ErrorSample> = errors
                .iter()
                .map(|e| {
                    let s = e.sigma_m();
                    ((e.t_ns - t0) as f64 * 1e-9, [e.err_m.x, e.err_m.y, e.err_m.z], [s.x, s.y, s.z])
                })
                .collect();
            let title = format!("{} ({}): position error and the filter's 3 sigma", seq.name, seq.carrier_name());
            crate::plot::errors_png(&out.join("errors.png"), &title, &samples)?;
        }
    }
    Ok(report)
}

/// Writes the per-sample position error against ground truth (start-aligned, as the ATE) with the
/// filter's own sigma per axis and the NEES: `errors.csv`, one row per IMU sample after
/// initialisation.
fn write_errors_csv(path: &Path, seq: &Sequence, errors: &[metrics::PositionError]) -> Result<()> {
    let t0 = seq.imu.first().map_or(0, |s| s.t_ns);
    let mut f =
        std::io::BufWriter::new(std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?);
    writeln!(f, "t_s,err_x_m,err_y_m,err_z_m,sigma_x_m,sigma_y_m,sigma_z_m,nees")?;
    for e in errors {
        let s = e.sigma_m();
        let nees = e.nees.map_or(String::new(), |v| format!("{v:.6e}"));
        writeln!(
            f,
            "{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{nees}",
            (e.t_ns - t0) as f64 * 1e-9,
            e.err_m.x,
            e.err_m.y,
            e.err_m.z,
            s.x,
            s.y,
            s.z
        )?;
    }
    f.flush().with_context(|| format!("writing {}", path.display()))
}

fn plot_run(out: &Path, seq: &Sequence, run: &Run, dr: &Run, label: &'static str) -> Result<()> {
    use plotters::style::RGBColor;
    let t0 = seq.imu.first().map_or(0, |s| s.t_ns);
    // Start-aligned onto the ground truth when there is one, as the metrics are.
    let to_pts = |r: &Run| -> Vec<(f64, f64, f64, f64)> {
        let est = match r.paired_with(seq) {
            Some((est, g)) => metrics::align_start(&est, &g),
            None => r.points.iter().map(|(_, p)| *p).collect(),
        };
        est.iter().map(|p| ((p.t_ns - t0) as f64 * 1e-9, p.p_w_m.x, p.p_w_m.y, p.p_w_m.z)).collect()
    };
    let est = to_pts(run);
    let drp = to_pts(dr);
    let gtp: Vec<(f64, f64, f64, f64)> = seq
        .gt
        .as_ref()
        .map(|g| g.iter().map(|s| ((s.t_ns - t0) as f64 * 1e-9, s.p_w_m.x, s.p_w_m.y, s.p_w_m.z)).collect())
        .unwrap_or_default();
    let mut tracks = Vec::new();
    let mut range_from = Vec::new();
    if !gtp.is_empty() {
        range_from.push(tracks.len());
        tracks.push(crate::plot::Track { label: "ground truth", color: RGBColor(40, 40, 40), points: &gtp });
    }
    range_from.push(tracks.len());
    tracks.push(crate::plot::Track { label, color: RGBColor(220, 60, 30), points: &est });
    tracks.push(crate::plot::Track { label: "IMU dead reckoning", color: RGBColor(60, 120, 220), points: &drp });
    let title = format!("{} ({}), start-aligned", seq.name, seq.carrier_name());
    crate::plot::trajectory_png(&out.join("trajectory.png"), &title, &tracks, &range_from)
}

/// Prints which files a plotted replay wrote into `out` (the error series and plot need ground
/// truth).
pub fn print_written(out: &Path, r: &ReplayReport) {
    let errors = if r.ate_m.is_some() { ", errors.csv, errors.png" } else { "" };
    println!(
        "wrote {}/{{trajectory.tum, odometry.tum, dead_reckoning.tum, metrics.json, trajectory.png{errors}}}",
        out.display()
    );
}

/// Prints a replay summary.
pub fn print_summary(r: &ReplayReport) {
    let f = |v: Option<f64>| v.map_or("n/a".to_string(), |x| format!("{x:.3}"));
    println!("sequence        {} ({}, {:.1} s, init {})", r.sequence, r.carrier, r.duration_s, r.init);
    println!("velocities      {}", r.velocities);
    if let Some(e) = &r.gyro_units_suspect {
        println!("warning         the gyroscope does not look like rad/s: {e}");
    }
    println!("path length     {} m", f(r.path_length_m));
    println!("ATE             {} m   (dead reckoning {} m)", f(r.ate_m), f(r.dead_reckoning_ate_m));
    println!("RTE-10s         {} m   (dead reckoning {} m)", f(r.rte_10s_m), f(r.dead_reckoning_rte_10s_m));
    if r.oracle_ate_m.is_some() {
        println!(
            "ATE floor       {} m   (ground-truth velocities on all axes through the same filter)",
            f(r.oracle_ate_m)
        );
    }
    println!("z-drift         {} m", f(r.z_drift_m));
    println!("attitude RMS    tilt {} deg, heading {} deg", f(r.tilt_rms_deg), f(r.heading_rms_deg));
    if let Some(w) = r.position_within_3sigma {
        println!(
            "consistency     position error within 3 sigma of the filter's covariance at {:.1} % of samples",
            100.0 * w
        );
    }
    if let Some(a) = r.position_anees {
        println!("NEES            position {a:.1} on average (3 for a consistent filter)");
    }
    if let Some(v) = &r.reference_velocity {
        let dr = r.dead_reckoning_reference_velocity.as_ref();
        let dr_speed = dr.map_or("n/a".to_string(), |d| format!("{:.3}", d.speed_rmse_mps));
        println!(
            "reference       speed RMSE {:.3} m/s (dead reckoning {dr_speed}), vertical {:.3} m/s, horizontal {:.3} m/s after a {:.1} deg frame yaw; distance {:.1} m against the reference's {:.1} m ({} samples of reference.csv)",
            v.speed_rmse_mps,
            v.vertical_rmse_mps,
            v.horizontal_rmse_mps,
            v.frame_yaw_deg,
            v.distance_estimate_m,
            v.distance_reference_m,
            v.samples
        );
    }
    println!(
        "windows         {}   updates accepted {} (inflated {}) rejected {}",
        r.windows, r.updates_accepted, r.counters.updates_inflated, r.updates_rejected
    );
    if let Some(line) = bad_input(&r.counters, None) {
        println!("bad input       {line} (counters in metrics.json)");
    }
    if r.zero_velocity == ZeroVelocityUse::On {
        println!(
            "zero-velocity   {} updates (rejected {}); network segment updates over a stance {} ({})",
            r.counters.zero_velocity_accepted,
            r.counters.zero_velocity_rejected,
            r.stance_segments,
            r.counters.segments_skipped_still
        );
    } else {
        println!("zero-velocity   {}", r.zero_velocity);
    }
    println!(
        "routing (mean)  veh {:.2} ped {:.2} quad {:.2} drone {:.2}",
        r.mean_routing_weights[0], r.mean_routing_weights[1], r.mean_routing_weights[2], r.mean_routing_weights[3]
    );
    println!("real-time factor {:.0}x (one pipeline thread)", r.realtime_factor);
}

/// What the pipeline dropped or restarted on for bad input (README, "Bad input policy"), as a
/// summary line; None when the stream had none. A resampler in front of it (`serve
/// --imu-rate-hz`) drops input samples, the pipeline grid samples, so its drops are added; a gap
/// or a clock jump in the input reaches the pipeline too, so those are the pipeline's.
pub fn bad_input(c: &PipelineCounters, resampler: Option<&ResampleCounters>) -> Option<String> {
    let r = resampler.copied().unwrap_or_default();
    let dropped = [
        (c.dropped_non_finite + r.dropped_non_finite, "non-finite"),
        (c.dropped_out_of_range + r.dropped_out_of_range, "beyond any IMU's range"),
        (c.dropped_time_not_advancing + r.dropped_time_not_advancing, "time not advancing"),
        (c.dropped_stamped_ahead + r.dropped_stamped_ahead, "stamped ahead"),
        (c.dropped_after_gap + r.dropped_after_gap, "first after a gap"),
    ];
    let total: u64 = dropped.iter().map(|(n, _)| n).sum();
    let held = c.held_unresolved + r.held_unresolved;
    if total + c.gaps + c.clock_jumps + held == 0 {
        return None;
    }
    let kinds: Vec<String> = dropped.iter().filter(|(n, _)| *n > 0).map(|(n, what)| format!("{n} {what}")).collect();
    let plural = |n: u64, one: &str, many: &str| format!("{n} {}", if n == 1 { one } else { many });
    let mut line = plural(total, "sample dropped", "samples dropped");
    if !kinds.is_empty() {
        line += &format!(" ({})", kinds.join(", "));
    }
    line = format!("{line}; {}, {}", plural(c.gaps, "gap", "gaps"), plural(c.clock_jumps, "clock jump", "clock jumps"));
    if held > 0 {
        // The stream ended on a sample more than max_gap_s after the one before it.
        line += &format!(
            "; {} at the end, after a gap or stamped ahead (no sample after it to tell), not used",
            plural(held, "sample held", "samples held")
        );
    }
    Some(line)
}

/// Sequence folders of a suite (each subfolder with `imu.csv` or `imu0/data.csv`), sorted.
pub fn suite_sequences(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("reading suite {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("imu.csv").is_file() || p.join("imu0/data.csv").is_file())
        .collect();
    v.sort();
    if v.is_empty() {
        bail!("{}: no sequences (folders with imu.csv) found", dir.display());
    }
    Ok(v)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use mosaic_runtime::pipeline::PendingWindow;
    use nalgebra::{UnitQuaternion, Vector3};

    #[test]
    fn bad_input_is_summed_up_only_when_there_was_some() {
        assert_eq!(bad_input(&PipelineCounters::default(), None), None);
        let c = PipelineCounters { dropped_stamped_ahead: 1, ..PipelineCounters::default() };
        assert_eq!(bad_input(&c, None).as_deref(), Some("1 sample dropped (1 stamped ahead); 0 gaps, 0 clock jumps"));
        let c = PipelineCounters {
            dropped_non_finite: 2,
            dropped_time_not_advancing: 19,
            dropped_after_gap: 1,
            gaps: 1,
            clock_jumps: 1,
            ..PipelineCounters::default()
        };
        assert_eq!(
            bad_input(&c, None).as_deref(),
            Some("22 samples dropped (2 non-finite, 19 time not advancing, 1 first after a gap); 1 gap, 1 clock jump")
        );
        // A stream that ends on a held sample says so, even with nothing else.
        let held = mosaic_runtime::resample::ResampleCounters { held_unresolved: 1, ..Default::default() };
        assert_eq!(
            bad_input(&PipelineCounters::default(), Some(&held)).as_deref(),
            Some(
                "0 samples dropped; 0 gaps, 0 clock jumps; 1 sample held at the end, after a gap or stamped ahead \
                 (no sample after it to tell), not used"
            )
        );
    }

    #[test]
    fn oracle_axes_parse_and_reject_what_is_not_an_axis() {
        let a: OracleAxes = "yz".parse().unwrap();
        assert_eq!(a.known, [false, true, true]);
        assert_eq!(a.label(), "yz");
        assert_eq!("zyx".parse::<OracleAxes>().unwrap(), OracleAxes::ALL);
        for bad in ["", "xw", "xx", "X"] {
            assert!(bad.parse::<OracleAxes>().is_err(), "`{bad}` accepted");
        }
    }

    /// Ground truth reaches the window in its L0 frame, on the known axes only; samples without
    /// ground truth and unknown axes carry no information.
    #[test]
    fn oracle_window_holds_the_ground_truth_in_l0_on_the_known_axes() {
        let len = 4;
        let gt: Vec<GtState> = (0..3)
            .map(|i| GtState {
                t_ns: i,
                p_w_m: Vector3::zeros(),
                q_wb: UnitQuaternion::identity(),
                v_w_mps: Vector3::new(2.0, 0.0, 0.5),
            })
            .collect();
        // Ring samples 0..4 are IMU samples 0, 1, 2 and 7 (no ground truth for the last one).
        let points: Vec<(usize, TrajPoint)> = [0usize, 1, 2, 7]
            .iter()
            .map(|&i| (i, TrajPoint { t_ns: i as i64, p_w_m: Vector3::zeros(), q_wb: UnitQuaternion::identity() }))
            .collect();
        let w = PendingWindow { start_index: 0, len, psi0_rad: std::f64::consts::FRAC_PI_2 };
        let (mut vel, mut var) = (vec![f32::NAN; len * 3], vec![f32::NAN; len * 3]);
        let axes: OracleAxes = "xz".parse().unwrap();
        fill_oracle(&w, &points, &gt, &nalgebra::Matrix3::identity(), axes, &mut vel, &mut var);
        for k in 0..3 {
            // World (2, 0, 0.5) seen from a heading of +90 deg: (0, -2, 0.5); y is unknown.
            assert!(vel[3 * k].abs() < 1e-6, "x {}", vel[3 * k]);
            assert_eq!(var[3 * k], ORACLE_VAR_M2PS2);
            assert_eq!((vel[3 * k + 1], var[3 * k + 1]), (0.0, ORACLE_UNKNOWN_VAR_M2PS2));
            assert!((vel[3 * k + 2] - 0.5).abs() < 1e-6);
            assert_eq!(var[3 * k + 2], ORACLE_VAR_M2PS2);
        }
        assert_eq!(&var[9..12], &[ORACLE_UNKNOWN_VAR_M2PS2; 3], "a sample without ground truth");
        // The full set of axes on the same window: y now carries -2 m/s.
        fill_oracle(&w, &points, &gt, &nalgebra::Matrix3::identity(), OracleAxes::ALL, &mut vel, &mut var);
        assert!((vel[1] + 2.0).abs() < 1e-6 && var[1] == ORACLE_VAR_M2PS2);
    }
}
