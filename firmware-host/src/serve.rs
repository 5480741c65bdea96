//! `mosaic serve`: a serial IMU stream through the full pipeline, poses out as JSON lines.
//!
//! Every decoded sample goes through the same `Pipeline::push` as `mosaic replay`, so a recorded
//! sequence played by `mosaic emulate` gives the same trajectory as its replay. Poses go to
//! stdout, one JSON object per line (`t_ns`, `p_w_m`, `q_wxyz`, `v_w_mps`, `updated`), optionally
//! to a TUM file; a one-line live status goes to stderr. A disconnect is survived: the port is
//! reopened until it comes back (or, with `--exit-on-disconnect`, the command ends cleanly).

use std::io::Write;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use mosaic_runtime::bundle::CARRIERS;
use mosaic_runtime::pipeline::{Pipeline, PipelineConfig, PoseEstimate};

use crate::emulate::WireProtocol;
use crate::replay::{apply_zero_velocity_flags, open_model, write_tum_line, ReplayOptions, TUM_HEADER};
use crate::serial::{SerialImuSource, SourceError};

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
    /// Turn the zero-velocity updates off (on by default for pedestrians and quadrupeds; a walker
    /// riding a train reads still at speed).
    #[arg(long)]
    pub no_zupt: bool,
    /// Keep the network's segment updates over segments in which a zero-velocity update was
    /// applied (by default those segments are left to the zero-velocity updates, as in replay).
    #[arg(long)]
    pub keep_stance_segments: bool,
    /// Run every window as given, without the yaw averaging that the bundle's manifest asks for
    /// (`yaw_average`), as in replay.
    #[arg(long)]
    pub no_yaw_average: bool,
    /// Also write the trajectory as a TUM file.
    #[arg(long)]
    pub tum: Option<PathBuf>,
    /// Print every N-th pose on stdout (1 = every sample).
    #[arg(long, default_value_t = 1)]
    pub every: u64,
    /// No JSON poses on stdout (status and TUM only).
    #[arg(long)]
    pub no_stdout: bool,
    /// End when the stream disconnects instead of waiting for it to come back.
    #[arg(long)]
    pub exit_on_disconnect: bool,
    /// No live status line on stderr.
    #[arg(long)]
    pub quiet: bool,
}

/// One JSON line per pose (README, "Serial streaming"): world frame z up, SI units, 1-sigma
/// uncertainties from the filter's covariance diagonal.
fn write_pose(out: &mut impl Write, p: &PoseEstimate) -> std::io::Result<()> {
    let q = p.q_wb.quaternion();
    let (ps, vs, a) = (&p.p_sigma_m, &p.v_sigma_mps, &p.att_sigma_rad);
    writeln!(
        out,
        "{{\"t_ns\":{},\"p_w_m\":[{:.6},{:.6},{:.6}],\"q_wxyz\":[{:.9},{:.9},{:.9},{:.9}],\"v_w_mps\":[{:.6},{:.6},{:.6}],\"p_sigma_m\":[{:.6},{:.6},{:.6}],\"v_sigma_mps\":[{:.6},{:.6},{:.6}],\"att_sigma_rad\":[{:.6},{:.6},{:.6}],\"updated\":{}}}",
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
        vs.x,
        vs.y,
        vs.z,
        a.x,
        a.y,
        a.z,
        p.updated
    )
}

fn open_until_ready(args: &ServeArgs) -> Result<SerialImuSource> {
    let mut warned = false;
    loop {
        match SerialImuSource::open(&args.port, args.baud, args.protocol.into()) {
            Ok(s) => return Ok(s),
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

/// Runs the server until the stream ends (with `--exit-on-disconnect`) or forever.
pub fn run(args: &ServeArgs, rt: &mosaic_runtime::onnx::OrtRuntime) -> Result<()> {
    let carrier = CARRIERS
        .iter()
        .position(|c| *c == args.carrier)
        .with_context(|| format!("unknown carrier `{}`", args.carrier))?;
    let opts = ReplayOptions {
        yaw_average: !args.no_yaw_average,
        ..ReplayOptions::quiet(&args.model, args.adapter.as_deref())
    };
    let (bundle, model) = open_model(rt, &opts)?;
    let mut cfg = PipelineConfig { carrier, ..PipelineConfig::default() }.with_bundle_calibration(&bundle);
    apply_zero_velocity_flags(&mut cfg, args.no_zupt, args.keep_stance_segments);
    let mut pipe: Pipeline = Pipeline::new(Some(model), cfg)?;
    let mut src = open_until_ready(args)?;
    let stdout = std::io::stdout();
    let mut out = std::io::BufWriter::new(stdout.lock());
    let mut tum = match &args.tum {
        Some(p) => {
            let mut f =
                std::io::BufWriter::new(std::fs::File::create(p).with_context(|| format!("creating {}", p.display()))?);
            writeln!(f, "{TUM_HEADER}")?;
            Some(f)
        }
        None => None,
    };
    let mut n = 0u64;
    let mut last_status = Instant::now();
    let mut window_ms_max = 0f64;
    let mut window_ms_last = 0f64;
    let mut windows_seen = 0u64;
    loop {
        let sample = match src.next_sample() {
            Ok(Some(s)) => s,
            Ok(None) => continue,
            Err(e) if e.is_disconnect() => {
                if args.exit_on_disconnect {
                    if !args.quiet {
                        eprintln!("\n[serve] {e}: stream ended");
                    }
                    break;
                }
                eprintln!("\n[serve] {e}; reconnecting");
                loop {
                    match src.reconnect() {
                        Ok(()) => break,
                        Err(_) => std::thread::sleep(Duration::from_millis(500)),
                    }
                }
                continue;
            }
            Err(e) => return Err(e.into()),
        };
        let t0 = Instant::now();
        let pose = pipe.push(&sample);
        let c = pipe.counters();
        if c.windows != windows_seen {
            windows_seen = c.windows;
            window_ms_last = t0.elapsed().as_secs_f64() * 1e3;
            window_ms_max = window_ms_max.max(window_ms_last);
        }
        if let Some(p) = pose {
            if !args.no_stdout && n % args.every.max(1) == 0 {
                write_pose(&mut out, &p)?;
            }
            if let Some(f) = tum.as_mut() {
                write_tum_line(f, p.t_ns, &p.p_w_m, &p.q_wb)?;
            }
            n += 1;
        }
        if !args.quiet && last_status.elapsed() >= Duration::from_secs(1) {
            last_status = Instant::now();
            let s = src.stats();
            eprint!(
                "\r[serve] {:.0} Hz  samples {}  dropped {}  corrupt {}  gaps {}  windows {}  window {:.1} ms (max {:.1})  updates {}/{}  zero-velocity {} (segments left to them {})   ",
                s.rate_hz, s.samples, s.dropped_frames, s.corrupt_frames, s.seq_gaps, c.windows, window_ms_last, window_ms_max,
                c.updates_accepted, c.updates_accepted + c.updates_rejected_gate + c.updates_rejected_invalid,
                c.zero_velocity_accepted, c.segments_skipped_still
            );
            out.flush()?;
        }
    }
    out.flush()?;
    if let Some(mut f) = tum {
        f.flush()?;
    }
    if !args.quiet {
        let c = pipe.counters();
        eprintln!(
            "[serve] {} poses, {} windows, updates accepted {}, zero-velocity updates {} (segments left to them {})",
            n, c.windows, c.updates_accepted, c.zero_velocity_accepted, c.segments_skipped_still
        );
    }
    Ok(())
}
