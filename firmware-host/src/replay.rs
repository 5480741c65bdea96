//! `mosaic replay` and `mosaic eval`: recorded sequences through the live code path, metrics,
//! trajectories (TUM) and plots.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use mosaic_runtime::bundle::{Bundle, CARRIERS};
use mosaic_runtime::metrics::{self, Metrics, TrajPoint};
use mosaic_runtime::model::{ModelOptions, MosaicModel};
use mosaic_runtime::onnx::OrtRuntime;
use mosaic_runtime::pipeline::{Pipeline, PipelineConfig, PipelineCounters};
use mosaic_runtime::sequence::{GtState, InitMode, Sequence};
use serde::Serialize;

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
}

/// Everything `metrics.json` holds.
#[derive(Debug, Clone, Serialize)]
pub struct ReplayReport {
    pub sequence: String,
    pub carrier: String,
    pub duration_s: f64,
    pub path_length_m: Option<f64>,
    pub ate_m: Option<f64>,
    pub rte_10s_m: Option<f64>,
    pub z_drift_m: Option<f64>,
    pub dead_reckoning_ate_m: Option<f64>,
    pub dead_reckoning_rte_10s_m: Option<f64>,
    pub realtime_factor: f64,
    pub updates_accepted: u64,
    pub updates_rejected: u64,
    pub windows: u64,
    pub init: String,
    pub model: String,
    pub adapter: Option<String>,
    pub counters: PipelineCounters,
    pub mean_routing_weights: [f64; 4],
}

/// A run's trajectory: one point per IMU sample after initialisation, with its IMU index.
pub struct Run {
    pub points: Vec<(usize, TrajPoint)>,
    pub counters: PipelineCounters,
    pub wall_s: f64,
    pub mean_weights: [f64; 4],
}

/// Streams `seq` through a pipeline, sample by sample.
pub fn run_pipeline(seq: &Sequence, model: Option<MosaicModel>, cfg: PipelineConfig, progress: bool) -> Result<Run> {
    let mut p: Pipeline = Pipeline::new(model, cfg)?;
    if seq.init == InitMode::Reference {
        let gt = seq.gt.as_ref().and_then(|g| g.first()).context("reference initialisation needs ground truth")?;
        p.init_from_state(gt.t_ns, gt.q_wb, gt.v_w_mps, gt.p_w_m)?;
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
    let mut points = Vec::with_capacity(seq.imu.len());
    let mut wsum = [0f64; 4];
    let mut wn = 0u64;
    let mut last_windows = 0;
    let t0 = Instant::now();
    for (i, s) in seq.imu.iter().enumerate() {
        if let Some(pose) = p.push(s) {
            points.push((i, TrajPoint { t_ns: pose.t_ns, p_w_m: pose.p_w_m, q_wb: pose.q_wb }));
        }
        let c = p.counters().windows;
        if c != last_windows {
            last_windows = c;
            if let Some(w) = p.last_window() {
                for (a, b) in wsum.iter_mut().zip(w.weights) {
                    *a += f64::from(b);
                }
                wn += 1;
            }
        }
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
    let mean_weights = if wn > 0 { wsum.map(|v| v / wn as f64) } else { [0.0; 4] };
    Ok(Run { points, counters: p.counters(), wall_s, mean_weights })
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

/// Writes a TUM trajectory (`t_s x y z qx qy qz qw`).
pub fn write_tum(path: &Path, points: &[(usize, TrajPoint)]) -> Result<()> {
    let mut f =
        std::io::BufWriter::new(std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?);
    writeln!(f, "{TUM_HEADER}")?;
    for (_, p) in points {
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
    let model = MosaicModel::new(rt, &bundle, ModelOptions { adapter: theta.is_some(), theta })?;
    Ok((bundle, model))
}

fn carrier_index(opts: &ReplayOptions, seq: &Sequence) -> Result<usize> {
    match &opts.carrier {
        Some(name) => CARRIERS
            .iter()
            .position(|c| c == name)
            .with_context(|| format!("unknown carrier `{name}` (one of {CARRIERS:?})")),
        None => Ok(seq.carrier.unwrap_or(3)),
    }
}

/// Replays one sequence into `out` and returns its report.
pub fn replay(rt: &OrtRuntime, opts: &ReplayOptions, seq: &Sequence, out: &Path) -> Result<ReplayReport> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let (bundle, model) = open_model(rt, opts)?;
    let carrier = carrier_index(opts, seq)?;
    let mut cfg = PipelineConfig { carrier, ..PipelineConfig::default() }.with_bundle_calibration(&bundle);
    cfg.ekf.gravity_mps2 = seq.gravity_mps2;
    let run = run_pipeline(seq, Some(model), cfg.clone(), opts.progress)?;
    let dr = run_pipeline(seq, None, PipelineConfig { updates: false, ..cfg }, false)?;
    write_tum(&out.join("trajectory.tum"), &run.points)?;
    write_tum(&out.join("dead_reckoning.tum"), &dr.points)?;
    let m = metrics_of(&run, seq);
    let mdr = metrics_of(&dr, seq);
    let c = run.counters;
    let report = ReplayReport {
        sequence: seq.name.clone(),
        carrier: CARRIERS[carrier].to_string(),
        duration_s: seq.duration_s(),
        path_length_m: m.map(|m| m.path_length_m),
        ate_m: m.map(|m| m.ate_m),
        rte_10s_m: m.and_then(|m| m.rte_10s_m),
        z_drift_m: m.map(|m| m.z_drift_m),
        dead_reckoning_ate_m: mdr.map(|m| m.ate_m),
        dead_reckoning_rte_10s_m: mdr.and_then(|m| m.rte_10s_m),
        realtime_factor: if run.wall_s > 0.0 { seq.duration_s() / run.wall_s } else { f64::INFINITY },
        updates_accepted: c.updates_accepted,
        updates_rejected: c.updates_rejected_gate + c.updates_rejected_invalid,
        windows: c.windows,
        init: format!("{:?}", seq.init).to_lowercase(),
        model: opts.model_dir.display().to_string(),
        adapter: opts.adapter.as_ref().map(|p| p.display().to_string()),
        counters: c,
        mean_routing_weights: run.mean_weights,
    };
    let json = serde_json::to_string_pretty(&report)?;
    std::fs::write(out.join("metrics.json"), json + "\n")?;
    if opts.plot {
        plot_run(out, seq, &run, &dr)?;
    }
    Ok(report)
}

fn plot_run(out: &Path, seq: &Sequence, run: &Run, dr: &Run) -> Result<()> {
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
    tracks.push(crate::plot::Track { label: "MosaicIMU + EKF", color: RGBColor(220, 60, 30), points: &est });
    tracks.push(crate::plot::Track { label: "IMU dead reckoning", color: RGBColor(60, 120, 220), points: &drp });
    let title = format!("{} ({}), start-aligned", seq.name, seq.carrier_name());
    crate::plot::trajectory_png(&out.join("trajectory.png"), &title, &tracks, &range_from)
}

/// Prints a replay summary.
pub fn print_summary(r: &ReplayReport) {
    let f = |v: Option<f64>| v.map_or("n/a".to_string(), |x| format!("{x:.3}"));
    println!("sequence        {} ({}, {:.1} s, init {})", r.sequence, r.carrier, r.duration_s, r.init);
    println!("path length     {} m", f(r.path_length_m));
    println!("ATE             {} m   (dead reckoning {} m)", f(r.ate_m), f(r.dead_reckoning_ate_m));
    println!("RTE-10s         {} m   (dead reckoning {} m)", f(r.rte_10s_m), f(r.dead_reckoning_rte_10s_m));
    println!("z-drift         {} m", f(r.z_drift_m));
    println!(
        "windows         {}   updates accepted {} (inflated {}) rejected {}",
        r.windows, r.updates_accepted, r.counters.updates_inflated, r.updates_rejected
    );
    println!(
        "routing (mean)  veh {:.2} ped {:.2} quad {:.2} drone {:.2}",
        r.mean_routing_weights[0], r.mean_routing_weights[1], r.mean_routing_weights[2], r.mean_routing_weights[3]
    );
    println!("real-time factor {:.0}x (one pipeline thread)", r.realtime_factor);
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
