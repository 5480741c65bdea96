//! `mosaic`: the MosaicIMU Edge command-line tool.

/// `eprintln!` that ignores a failed write instead of panicking, in place of std's in every module
/// below (textual scope): `serve` ignores SIGPIPE to handle a closed stdout, so a closed stderr
/// (a log pipe that went away) would otherwise turn any message into a panic.
macro_rules! eprintln {
    () => {{
        let _ = std::io::Write::write_all(&mut std::io::stderr(), b"\n");
    }};
    ($($arg:tt)*) => {{
        let _ = std::io::Write::write_fmt(&mut std::io::stderr(), format_args!("{}\n", format_args!($($arg)*)));
    }};
}

/// `eprint!` that ignores a failed write (see `eprintln!` above).
macro_rules! eprint {
    ($($arg:tt)*) => {{
        let _ = std::io::Write::write_fmt(&mut std::io::stderr(), format_args!($($arg)*));
    }};
}

mod adapt_cmd;
mod adapt_io;
mod alloc_count;
mod emulate;
mod eval;
mod notify;
mod plot;
mod replay;
mod seqio;
mod serial;
mod serve;
mod serve_adapt;
mod serve_record;
mod soak;
mod stop;

use std::path::PathBuf;

use anyhow::Result;
use clap::{Args, Parser, Subcommand};
use mosaic_runtime::onnx::{OrtConfig, OrtRuntime, Provider};

#[global_allocator]
static GLOBAL: alloc_count::CountingAlloc = alloc_count::CountingAlloc;

#[derive(Debug, Parser)]
#[command(name = "mosaic", version, about = "MosaicIMU Edge: neural inertial odometry on the edge")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// ONNX Runtime options common to every command that runs the network.
#[derive(Debug, Clone, Args)]
struct OrtArgs {
    /// Path of libonnxruntime.so (default: MOSAIC_ORT_LIB, then .ort/ found upwards).
    #[arg(long)]
    ort_lib: Option<PathBuf>,
    /// ONNX Runtime intra-op threads (1 or 2 on a 2-core board).
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Execution provider: cpu, cuda, tensorrt (GPU providers fail loudly when unavailable).
    #[arg(long, default_value = "cpu")]
    provider: String,
}

impl OrtArgs {
    fn runtime(&self) -> Result<OrtRuntime> {
        let provider: Provider = self.provider.parse()?;
        Ok(OrtRuntime::new(OrtConfig {
            library_path: self.ort_lib.clone(),
            intra_threads: self.threads,
            spinning: false,
            provider,
        })?)
    }
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Load a model bundle, verify it and print what it contains.
    Info {
        /// Model bundle folder (contains manifest.json).
        #[arg(long, default_value = "models/mosaic-v1")]
        model: PathBuf,
        #[command(flatten)]
        ort: OrtArgs,
    },
    /// Replay a recorded sequence through the live pipeline; writes trajectory.tum, metrics.json,
    /// trajectory.png.
    Replay {
        #[arg(long, default_value = "models/mosaic-v1")]
        model: PathBuf,
        /// Sequence folder (canonical imu.csv/gt.csv/meta.json, or EuRoC/ASL imu0/data.csv).
        #[arg(long)]
        seq: PathBuf,
        #[arg(long, default_value = "out/replay")]
        out: PathBuf,
        /// Adapter checkpoint (or raw theta) to apply.
        #[arg(long)]
        adapter: Option<PathBuf>,
        /// Expected carrier (vehicle, pedestrian, quadruped, drone); default: the sequence's.
        #[arg(long)]
        carrier: Option<String>,
        /// Ground-truth velocities on these L0 axes in place of the network (`xyz`: the filter's
        /// floor; `yz` on a car: lateral and vertical velocity known, the speed not).
        #[arg(long)]
        oracle: Option<replay::OracleAxes>,
        #[command(flatten)]
        filter: replay::FilterFlags,
        #[command(flatten)]
        ort: OrtArgs,
    },
    /// Evaluate every sequence of a suite folder; writes eval.md and eval.json.
    Eval {
        #[arg(long, default_value = "models/mosaic-v1")]
        model: PathBuf,
        #[arg(long, default_value = "data/eval")]
        suite: PathBuf,
        #[arg(long, default_value = "out/eval")]
        out: PathBuf,
        /// Ablation bundles as NAME=DIR (repeatable). Default: models/mosaic-v1-* folders that exist.
        #[arg(long)]
        ablation: Vec<String>,
        #[arg(long)]
        adapter: Option<PathBuf>,
        /// Apply --adapter only to the sequences of this carrier (vehicle, pedestrian, quadruped,
        /// drone: the domain it was trained for); the others run the base model. Default: all.
        #[arg(long, requires = "adapter")]
        adapter_carrier: Option<String>,
        /// Skip plots (faster).
        #[arg(long)]
        no_plots: bool,
        #[command(flatten)]
        filter: replay::FilterFlags,
        #[command(flatten)]
        ort: OrtArgs,
    },
    /// Read a serial IMU stream, run the full pipeline, stream poses out (JSON lines on stdout).
    Serve {
        #[command(flatten)]
        args: serve::ServeArgs,
        #[command(flatten)]
        ort: OrtArgs,
    },
    /// Hours of simulated stream with injected faults at full speed: RSS, allocations, events, error.
    Soak {
        #[command(flatten)]
        args: soak::SoakArgs,
        #[command(flatten)]
        ort: OrtArgs,
    },
    /// Play a sequence's imu.csv as a serial IMU (a serial port or a pseudo-terminal).
    Emulate(emulate::EmulateArgs),
    /// Offline fine-tuning of the adapter on target-domain sequences (writes an adapter checkpoint).
    Adapt(adapt_cmd::AdaptArgs),
    /// The online-adaptation demonstration: shifted target domain, online adaptation, before/after
    /// evaluation; writes OUT/adaptation_report.json.
    AdaptDemo(adapt_cmd::DemoArgs),
    /// The demo: replay of the bundled EuRoC V1_01 sequence with the default model.
    Demo {
        #[arg(long, default_value = "out/demo")]
        out: PathBuf,
        #[command(flatten)]
        ort: OrtArgs,
    },
}

fn default_ablations(model: &std::path::Path) -> Vec<(String, PathBuf)> {
    let Some(parent) = model.parent() else { return Vec::new() };
    let base = model.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let mut v: Vec<(String, PathBuf)> = std::fs::read_dir(parent)
        .map(|rd| {
            rd.filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.join("manifest.json").is_file())
                .filter_map(|p| {
                    let n = p.file_name()?.to_string_lossy().into_owned();
                    n.strip_prefix(&format!("{base}-")).map(|s| (s.to_string(), p.clone()))
                })
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

fn main() -> Result<()> {
    stop::default_sigpipe();
    let cli = Cli::parse();
    let interactive = std::io::IsTerminal::is_terminal(&std::io::stderr());
    match cli.command {
        Command::Info { model, ort } => {
            let rt = ort.runtime()?;
            let b = mosaic_runtime::bundle::Bundle::load(&model)?;
            let m = &b.manifest;
            println!("bundle {} ({}), format {}", m.name, model.display(), m.format_version);
            println!("window {} samples, stride {}, {} Hz; carriers {:?}", m.window, m.stride, m.rate_hz, m.carriers);
            let layout = match b.imu_channels() {
                mosaic_runtime::ring::IMU_UP_CHANNELS => "acc, gyro in L0 + up_imu (world z in the IMU frame)",
                _ => "acc, gyro in L0",
            };
            println!("network input: {} channels per sample ({layout})", b.imu_channels());
            for (name, g) in &m.graphs {
                let ins: Vec<String> = g.inputs.iter().map(|t| format!("{}{:?}", t.name, t.shape)).collect();
                let outs: Vec<String> = g.outputs.iter().map(|t| format!("{}{:?}", t.name, t.shape)).collect();
                println!("  {name:<20} {} -> {}", ins.join(", "), outs.join(", "));
            }
            println!("params {}  flops/window {}", m.params, m.flops_per_window);
            match &m.yaw_average {
                Some(y) => println!("yaw averaging: {} over {} rotated copies", y.carriers.join(", "), y.copies),
                None => println!("yaw averaging: off"),
            }
            let model = mosaic_runtime::model::MosaicModel::new(
                &rt,
                &b,
                mosaic_runtime::model::ModelOptions { adapter: b.has_adapter(), theta: None },
            )?;
            println!("sessions opened on {} (adapter {})", rt.library().display(), model.adapter_enabled());
            Ok(())
        }
        Command::Replay { model, seq, out, adapter, carrier, oracle, filter, ort } => {
            let rt = ort.runtime()?;
            let s = mosaic_runtime::sequence::Sequence::load(&seq, None)?;
            let opts = replay::ReplayOptions {
                carrier,
                progress: interactive,
                plot: true,
                oracle,
                floor: oracle.is_none(),
                filter,
                ..replay::ReplayOptions::quiet(&model, adapter.as_deref())
            };
            let r = replay::replay(&rt, &opts, &s, &out)?;
            replay::print_summary(&r);
            replay::print_written(&out, &r);
            Ok(())
        }
        Command::Eval { model, suite, out, ablation, adapter, adapter_carrier, no_plots, filter, ort } => {
            if let Some(c) = &adapter_carrier {
                replay::carrier_by_name(c).map_err(|e| anyhow::anyhow!("--adapter-carrier: {e}"))?;
            }
            let rt = ort.runtime()?;
            let abl: Vec<(String, PathBuf)> = if ablation.is_empty() {
                default_ablations(&model)
            } else {
                ablation
                    .iter()
                    .map(|a| match a.split_once('=') {
                        Some((n, d)) => Ok((n.to_string(), PathBuf::from(d))),
                        None => anyhow::bail!("--ablation expects NAME=DIR, got `{a}`"),
                    })
                    .collect::<Result<_>>()?
            };
            let opts = replay::ReplayOptions {
                progress: interactive,
                plot: !no_plots,
                floor: true,
                filter,
                ..replay::ReplayOptions::quiet(&model, adapter.as_deref())
            };
            let rep = eval::eval(&rt, &opts, &suite, &out, &abl, adapter_carrier.as_deref())?;
            println!("{}", eval::markdown(&rep));
            println!("wrote {}/eval.md and eval.json", out.display());
            Ok(())
        }
        Command::Emulate(args) => emulate::run(&args),
        Command::Soak { args, ort } => {
            let r = soak::run(&args, &ort.runtime()?)?;
            println!(
                "soak {:.1} h in {:.0} s ({:.0}x): RSS growth after warm-up {} KiB, allocations after init {}, faults {}, non-finite poses {}, final error {:.1} m over {:.0} m",
                r.hours, r.wall_s, r.realtime_factor, r.rss_growth_kib_after_warmup, r.allocations_after_init, r.faults_injected, r.non_finite_poses, r.final_position_error_m, r.final_distance_m
            );
            if let Some(signal) = r.stopped_by {
                println!("stopped by {signal}: {:.2} of the {} h asked for", r.hours, r.hours_requested);
            }
            println!("wrote {}/soak_report.json and soak.md", args.out.display());
            Ok(())
        }
        Command::Serve { args, ort } => serve::run(&args, &ort.runtime()?),
        Command::Adapt(a) => adapt_cmd::run_adapt(&a),
        Command::AdaptDemo(a) => adapt_cmd::run_demo(&a),
        Command::Demo { out, ort } => {
            let rt = ort.runtime()?;
            let seq = PathBuf::from("data/eval/euroc_V1_01_easy");
            let s = mosaic_runtime::sequence::Sequence::load(&seq, None)?;
            let opts = replay::ReplayOptions {
                model_dir: PathBuf::from("models/mosaic-v1"),
                adapter: None,
                carrier: None,
                progress: interactive,
                plot: true,
                oracle: None,
                floor: true,
                filter: replay::FilterFlags::default(),
            };
            println!("MosaicIMU Edge demo: replaying {} with models/mosaic-v1", seq.display());
            let r = replay::replay(&rt, &opts, &s, &out)?;
            replay::print_summary(&r);
            replay::print_written(&out, &r);
            Ok(())
        }
    }
}
