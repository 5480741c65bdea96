//! `mosaic eval`: every sequence of a suite, the per-carrier accuracy table (Markdown and JSON).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use mosaic_runtime::bundle::Bundle;
use mosaic_runtime::onnx::OrtRuntime;
use mosaic_runtime::sequence::{Origin, Sequence};
use serde::Serialize;

use crate::replay::{replay, suite_sequences, ReplayOptions, ReplayReport};

/// One row of the table: a method on one carrier (means over its sequences).
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    pub carrier: String,
    pub method: String,
    pub sequences: usize,
    pub distance_m: f64,
    pub ate_m: f64,
    pub ate_percent_of_distance: f64,
    pub rte_10s_m: Option<f64>,
    pub z_drift_m: f64,
    pub realtime_factor: Option<f64>,
}

/// The whole evaluation.
#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    pub suite: String,
    pub model: String,
    /// The adapter applied to the main model's runs (`None`: the base model throughout).
    pub adapter: Option<String>,
    /// The carrier whose sequences got the adapter (`None`: every sequence).
    pub adapter_carrier: Option<String>,
    pub rows: Vec<Row>,
    /// The same rows over the recorded sequences alone (the simulated evaluation sequences left
    /// out): the figures to hold against goals set for recordings.
    pub recorded_rows: Vec<Row>,
    pub sequences: Vec<ReplayReport>,
    pub ablations: BTreeMap<String, Vec<ReplayReport>>,
}

fn mean(v: &[f64]) -> f64 {
    if v.is_empty() {
        f64::NAN
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

/// Which run of a [`ReplayReport`] a row summarises.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Which {
    /// The network-aided filter (or an ablation bundle's).
    Main,
    /// IMU-only dead reckoning through the same filter.
    DeadReckoning,
    /// Ground-truth velocities on all axes through the same filter (the floor).
    Oracle,
}

fn rows_for(method: &str, reports: &[&ReplayReport], which: Which) -> Vec<Row> {
    let pick = |r: &ReplayReport| match which {
        Which::Main => (r.ate_m, r.rte_10s_m),
        Which::DeadReckoning => (r.dead_reckoning_ate_m, r.dead_reckoning_rte_10s_m),
        Which::Oracle => (r.oracle_ate_m, r.oracle_rte_10s_m),
    };
    let mut by: BTreeMap<String, Vec<&ReplayReport>> = BTreeMap::new();
    for &r in reports.iter().filter(|r| r.ate_m.is_some() && pick(r).0.is_some()) {
        by.entry(r.carrier.clone()).or_default().push(r);
    }
    by.into_iter()
        .map(|(carrier, rs)| {
            let ate: Vec<f64> = rs.iter().filter_map(|r| pick(r).0).collect();
            let rte: Vec<f64> = rs.iter().filter_map(|r| pick(r).1).collect();
            let dist: Vec<f64> = rs.iter().filter_map(|r| r.path_length_m).collect();
            let z: Vec<f64> = rs.iter().filter_map(|r| r.z_drift_m).collect();
            let pct: Vec<f64> = rs
                .iter()
                .filter_map(|r| {
                    let a = pick(r).0?;
                    let d = r.path_length_m?;
                    (d > 0.0).then_some(100.0 * a / d)
                })
                .collect();
            let main = which == Which::Main;
            Row {
                carrier,
                method: method.to_string(),
                sequences: rs.len(),
                distance_m: mean(&dist),
                ate_m: mean(&ate),
                ate_percent_of_distance: mean(&pct),
                rte_10s_m: (!rte.is_empty()).then(|| mean(&rte)),
                z_drift_m: if main { mean(&z) } else { f64::NAN },
                realtime_factor: main.then(|| mean(&rs.iter().map(|r| r.realtime_factor).collect::<Vec<_>>())),
            }
        })
        .collect()
}

/// Two decimals, or a dash for a missing (non-finite) figure.
fn two_decimals(v: f64) -> String {
    if v.is_finite() {
        format!("{v:.2}")
    } else {
        "–".into()
    }
}

/// Method names of the network-aided rows and the IMU-only baseline rows.
const MOSAIC: &str = "MosaicIMU";
const DEAD_RECKONING: &str = "IMU dead reckoning";
const ORACLE: &str = "ground-truth velocities (floor)";

/// One line: per carrier, mean dead-reckoning ATE over mean MosaicIMU ATE (how many times the
/// network-aided filter beats IMU-only integration through the same filter).
fn dead_reckoning_ratios(rows: &[Row]) -> String {
    let mut parts = Vec::new();
    for r in rows.iter().filter(|r| r.method == MOSAIC) {
        let dr = rows.iter().find(|d| d.carrier == r.carrier && d.method == DEAD_RECKONING);
        if let Some(d) = dr {
            if r.ate_m > 0.0 && d.ate_m.is_finite() {
                parts.push(format!("{} {:.1}x", r.carrier, d.ate_m / r.ate_m));
            }
        }
    }
    if parts.is_empty() {
        return String::new();
    }
    format!("\nDead reckoning ATE / MosaicIMU ATE (carrier means): {}.\n", parts.join(", "))
}

/// The per-carrier table of `rows` (sorted by carrier, in their order within one) and the
/// dead-reckoning ratio line under it.
fn rows_table(rows: &[Row]) -> String {
    let f = two_decimals;
    let mut s = String::new();
    s.push_str("| carrier | method | seqs | distance [m] | ATE [m] | ATE / distance | RTE-10s [m] | z-drift [m] | real-time factor |\n");
    s.push_str("|---|---|---:|---:|---:|---:|---:|---:|---:|\n");
    let mut rows = rows.to_vec();
    rows.sort_by(|a, b| a.carrier.cmp(&b.carrier));
    for r in &rows {
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} | {}% | {} | {} | {} |\n",
            r.carrier,
            r.method,
            r.sequences,
            f(r.distance_m),
            f(r.ate_m),
            f(r.ate_percent_of_distance),
            r.rte_10s_m.map_or("–".into(), f),
            f(r.z_drift_m),
            r.realtime_factor.map_or("–".into(), |v| format!("{v:.0}x")),
        ));
    }
    s.push_str(&dead_reckoning_ratios(&rows));
    s
}

/// Renders the table as Markdown.
pub fn markdown(rep: &EvalReport) -> String {
    let f = two_decimals;
    let mut s = String::new();
    let adapter = match (&rep.adapter, &rep.adapter_carrier) {
        (Some(a), Some(c)) => format!(", adapter `{a}` on the {c} sequences (the others: the base model)"),
        (Some(a), None) => format!(", adapter `{a}` on every sequence"),
        (None, _) => String::new(),
    };
    s.push_str(&format!(
        "Suite `{}`, model `{}`{adapter} (generated by `mosaic eval`; means per carrier).\n\n",
        rep.suite, rep.model
    ));
    s.push_str(&rows_table(&rep.rows));
    if !rep.recorded_rows.is_empty() && rep.recorded_rows.len() < rep.rows.len() {
        s.push_str("\nRecorded sequences only (the simulated ones left out; means per carrier):\n\n");
        s.push_str(&rows_table(&rep.recorded_rows));
    }
    s.push_str("\nPer sequence (MosaicIMU; ATE floor: the same filter fed ground-truth velocities instead of the network's, `mosaic replay --oracle xyz`; zero-velocity updates: applied while the IMU read still, pedestrians and quadrupeds only, and in brackets the network segment updates left out because the segment had one; within 3 sigma: the samples whose position error is inside 3 times the filter's own position sigma, near 100 % for a consistent filter; NEES: the mean over samples of the position error's e^T P^-1 e with the filter's position covariance P, 3 for a consistent filter):\n\n| sequence | carrier | duration [s] | distance [m] | ATE [m] | RTE-10s [m] | dead reckoning ATE [m] | ATE floor [m] | tilt / heading RMS [deg] | within 3 sigma / NEES | updates accepted (inflated) / rejected | zero-velocity updates (segments left to them) |\n|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n");
    for r in &rep.sequences {
        let o = |v: Option<f64>| v.map_or("–".into(), f);
        s.push_str(&format!(
            "| {} | {} | {:.1} | {} | {} | {} | {} | {} | {} / {} | {} / {} | {} ({}) / {} | {} ({}) |\n",
            r.sequence,
            r.carrier,
            r.duration_s,
            o(r.path_length_m),
            o(r.ate_m),
            o(r.rte_10s_m),
            o(r.dead_reckoning_ate_m),
            o(r.oracle_ate_m),
            r.tilt_rms_deg.map_or("–".into(), |v| format!("{v:.1}")),
            r.heading_rms_deg.map_or("–".into(), |v| format!("{v:.1}")),
            r.position_within_3sigma.map_or("–".into(), |v| format!("{:.0}%", 100.0 * v)),
            r.position_anees.map_or("–".into(), anees_text),
            r.updates_accepted,
            r.counters.updates_inflated,
            r.updates_rejected,
            r.counters.zero_velocity_accepted,
            r.counters.segments_skipped_still
        ));
    }
    s.push_str(&reference_table(&rep.sequences));
    let suspect: Vec<_> = rep.sequences.iter().filter_map(|r| r.gyro_units_suspect.map(|e| (&r.sequence, e))).collect();
    if !suspect.is_empty() {
        s.push_str(
            "\nWarnings: the figures of these sequences rest on a gyroscope that does not look like rad/s (replay uses it as it comes; README, \"Bad input policy\"):\n\n",
        );
        for (name, e) in suspect {
            s.push_str(&format!("- `{name}`: {e}\n"));
        }
    }
    s
}

/// The sequences judged by a velocity reference recorded beside them (`reference.csv`: field
/// recordings, which have no ground truth); empty when none has one.
fn reference_table(reports: &[ReplayReport]) -> String {
    let with: Vec<_> = reports.iter().filter_map(|r| r.reference_velocity.as_ref().map(|v| (r, v))).collect();
    if with.is_empty() {
        return String::new();
    }
    let mut s = String::from(
        "\nAgainst the velocity reference recorded beside the sequence (`reference.csv`; README, \"Metric definitions\"): the distance by the reference's and by the estimate's velocity, the RMS of the horizontal speed error (MosaicIMU and dead reckoning), of the vertical velocity error, and of the horizontal velocity error after the rotation about z that fits best:\n\n| sequence | carrier | samples | distance, reference [m] | distance, estimate [m] | speed RMSE [m/s] | dead reckoning speed RMSE [m/s] | vertical RMSE [m/s] | horizontal RMSE [m/s] (fitted yaw [deg]) |\n|---|---|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for (r, v) in with {
        let dr =
            r.dead_reckoning_reference_velocity.as_ref().map_or("–".into(), |d| format!("{:.2}", d.speed_rmse_mps));
        s.push_str(&format!(
            "| {} | {} | {} | {:.1} | {:.1} | {:.2} | {dr} | {:.2} | {:.2} ({:.1}) |\n",
            r.sequence,
            r.carrier,
            v.samples,
            v.distance_reference_m,
            v.distance_estimate_m,
            v.speed_rmse_mps,
            v.vertical_rmse_mps,
            v.horizontal_rmse_mps,
            v.frame_yaw_deg
        ));
    }
    s
}

/// A mean NEES in the table: one decimal below 100, whole numbers above.
fn anees_text(v: f64) -> String {
    if v < 100.0 {
        format!("{v:.1}")
    } else {
        format!("{v:.0}")
    }
}

/// Runs the suite with the main model and each ablation bundle (name, folder). With
/// `adapter_carrier`, `opts.adapter` is applied only to that carrier's sequences (an adapter is
/// trained for one domain); the other sequences run the base model, and their reports say so
/// (`adapter: null`).
pub fn eval(
    rt: &OrtRuntime,
    opts: &ReplayOptions,
    suite: &Path,
    out: &Path,
    ablations: &[(String, PathBuf)],
    adapter_carrier: Option<&str>,
) -> Result<EvalReport> {
    // Every bundle is read before the first sequence runs, so a wrong folder fails in a second
    // with its name instead of after the main model's whole suite.
    Bundle::load(&opts.model_dir).with_context(|| format!("model {}", opts.model_dir.display()))?;
    for (name, dir) in ablations {
        Bundle::load(dir).with_context(|| format!("ablation {name} ({})", dir.display()))?;
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let seqs = suite_sequences(suite)?;
    let mut reports = Vec::new();
    let mut loaded = Vec::new();
    for dir in &seqs {
        let seq = Sequence::load(dir, None)?;
        eprintln!("[eval] {} ({}, {:.0} s)", seq.name, seq.carrier_name(), seq.duration_s());
        let base_only = adapter_carrier.is_some_and(|c| c != seq.carrier_name());
        let o = if base_only { ReplayOptions { adapter: None, ..opts.clone() } } else { opts.clone() };
        let r = replay(rt, &o, &seq, &out.join(&seq.name))?;
        reports.push(r);
        loaded.push(seq);
    }
    let baseline_rows = |reports: &[&ReplayReport]| {
        let mut rows = rows_for(MOSAIC, reports, Which::Main);
        rows.extend(rows_for(DEAD_RECKONING, reports, Which::DeadReckoning));
        rows.extend(rows_for(ORACLE, reports, Which::Oracle));
        rows
    };
    fn all(reports: &[ReplayReport]) -> Vec<&ReplayReport> {
        reports.iter().collect()
    }
    fn recorded(reports: &[ReplayReport]) -> Vec<&ReplayReport> {
        reports.iter().filter(|r| r.origin == Origin::Recorded).collect()
    }
    let mut rows = baseline_rows(&all(&reports));
    let mut recorded_rows = baseline_rows(&recorded(&reports));
    let mut abl = BTreeMap::new();
    for (name, dir) in ablations {
        let o = ReplayOptions { model_dir: dir.clone(), adapter: None, plot: false, floor: false, ..opts.clone() };
        let mut rs = Vec::new();
        for seq in &loaded {
            eprintln!("[eval] ablation {name}: {}", seq.name);
            rs.push(replay(rt, &o, seq, &out.join("ablations").join(name).join(&seq.name))?);
        }
        rows.extend(rows_for(name, &all(&rs), Which::Main));
        recorded_rows.extend(rows_for(name, &recorded(&rs), Which::Main));
        abl.insert(name.clone(), rs);
    }
    let rep = EvalReport {
        suite: suite.display().to_string(),
        model: opts.model_dir.display().to_string(),
        adapter: opts.adapter.as_ref().map(|p| p.display().to_string()),
        adapter_carrier: opts.adapter.as_ref().and(adapter_carrier.map(str::to_string)),
        rows,
        recorded_rows,
        sequences: reports,
        ablations: abl,
    };
    std::fs::write(out.join("eval.json"), serde_json::to_string_pretty(&rep)? + "\n")?;
    std::fs::write(out.join("eval.md"), markdown(&rep))?;
    Ok(rep)
}
