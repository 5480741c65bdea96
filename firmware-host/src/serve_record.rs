//! `mosaic serve --record DIR`: the decoded stream written as a sequence that `mosaic replay`
//! reads, so a field run can be replayed, evaluated against a reference recorded beside it, or
//! handed over as a bug report.
//!
//! Every sample is recorded as it came off the wire, before any resampling and whatever the
//! pipeline later does with it (a NaN, a repeated timestamp or a gap is kept, so the replay meets
//! it as serve did). `DIR/imu.csv` is in the canonical columns (`docs/contracts.md`) at the IMU's
//! own rate and timestamps; `DIR/meta.json` names the carrier, the rate (with `--imu-rate-hz
//! auto`, each rate measured and the recorded sample it holds from: a device that reconnects at
//! another rate gives two), the port and protocol, and with `--init-state` the state the filter
//! started from (`"init": "given"`), so that `mosaic replay --seq DIR` starts as serve did. A
//! 200 Hz stream served with `--inline` then replays to serve's trajectory bit for bit.
//!
//! The reading thread only hands each sample to a writer thread through a bounded channel
//! allocated at start (`try_send`: no allocation, no blocking on a slow disk); a sample that finds
//! the channel full is not recorded and is counted. The writer formats the rows into a buffered
//! file and rewrites `meta.json` (atomically) when the initial state is known and when the stream
//! ends.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};
use std::thread::JoinHandle;

use anyhow::{Context, Result};
use mosaic_runtime::adapt::REFERENCE_CSV_HEADER;
use mosaic_runtime::checkpoint::write_atomic;
use mosaic_runtime::imu::ImuSample;
use mosaic_runtime::pipeline::InitialState;
use mosaic_runtime::sequence::InitMode;

/// Samples the channel holds (at 200 Hz, 20 s of a stalled disk).
const CHANNEL: usize = 4096;

/// With online adaptation (`--reference`): the reference stream's lines, each as it was read, in
/// this file of the recording.
pub const REFERENCE_FILE: &str = "reference.csv";

/// What the reading thread hands the writer.
enum Record {
    Sample(ImuSample),
    /// The filter started from this state (`--init-state`, resolved at the first sample).
    Initial(InitialState),
    /// The stream's rate as measured (`--imu-rate-hz auto`), Hz, from this recorded sample on
    /// (0-based row of `imu.csv`: the first sample of the connection it was measured on).
    Rate {
        hz: f64,
        from_sample: u64,
    },
}

/// What the recording is of, for its `meta.json`.
#[derive(Debug, Clone)]
pub struct RecordSource {
    pub carrier: String,
    pub gravity_mps2: f64,
    /// The IMU's rate, Hz: as given (`--imu-rate-hz`), else the model's; None with `auto`
    /// (meta.json then names the first rate measured).
    pub rate_hz: Option<f64>,
    pub port: String,
    pub protocol: String,
    /// The reference stream recorded beside it ([`REFERENCE_FILE`]), if any: its path as given.
    pub reference: Option<String>,
}

/// Counts of the recording (`--stats-json`'s `record`).
#[derive(Debug, Clone, serde::Serialize)]
pub struct RecordStats {
    pub dir: PathBuf,
    /// Samples handed to the writer (all written to `imu.csv` once the command ends).
    pub samples: u64,
    /// Samples not recorded because the writer was behind (the channel full).
    pub dropped_full: u64,
    /// Samples not recorded because the writer had stopped on an error (`error`).
    pub dropped_writer_stopped: u64,
    /// Why the writer stopped (a full disk, say), if it did.
    pub error: Option<String>,
}

/// The recorder beside the serve loop.
pub struct Recorder {
    dir: PathBuf,
    tx: Option<SyncSender<Record>>,
    writer: Option<JoinHandle<Result<()>>>,
    samples: u64,
    dropped_full: u64,
    dropped_writer_stopped: u64,
    /// The recorded sample the current connection's samples start at.
    connection_from: u64,
    /// Whether serve's start went through ([`Recorder::accept`]). A recorder dropped before that
    /// removes what it wrote, so that a refused start leaves no recording folder behind.
    accepted: bool,
    /// The folders [`Recorder::start`] made (`dir` first, then the parents it made), removed with
    /// the recording of a refused start.
    made: Vec<PathBuf>,
}

/// One rate measured by `--imu-rate-hz auto`: Hz, from this recorded sample on.
#[derive(Debug, Clone, Copy, serde::Serialize)]
struct MeasuredRate {
    from_sample: u64,
    rate_hz: f64,
}

/// `meta.json` for the recording so far.
fn meta(
    dir: &Path,
    src: &RecordSource,
    init: InitMode,
    first_last: Option<(i64, i64)>,
    samples: u64,
    rates: &[MeasuredRate],
) -> serde_json::Value {
    let name = dir.file_name().map_or_else(|| "serve_record".to_string(), |n| n.to_string_lossy().into_owned());
    serde_json::json!({
        "name": name,
        "carrier": src.carrier,
        "rate_hz": src.rate_hz.or_else(|| rates.first().map(|r| r.rate_hz)),
        "measured_rates": rates,
        "gravity_mps2": src.gravity_mps2,
        "duration_s": first_last.map(|(a, b)| (b - a) as f64 * 1e-9),
        "path_length_m": null,
        "has_ground_truth": false,
        "init": init.name(),
        "initial_state": init.initial_state_json(),
        "samples": samples,
        "reference": src.reference.as_ref().map(|from| serde_json::json!({
            "file": REFERENCE_FILE,
            "from": from,
            "columns": format!("{REFERENCE_CSV_HEADER} (the IMU body's velocity and ZYX yaw in a world frame with z up, on the IMU's clock), every line as it was read"),
        })),
        "source": {
            "dataset": "mosaic serve --record",
            "files": [src.port],
            "license": null,
            "conversion": format!(
                "{} frames decoded by mosaic serve, each sample as it came (before any resampling; bad samples kept)",
                src.protocol
            ),
        },
        "notes": "Recorded live by mosaic serve: IMU body frame, specific force m/s^2 and rate rad/s as the wire carries them, timestamps on the wire's clock (Xbus counts from its first sample). No ground truth.",
    })
}

/// Writes `value` to `path` atomically (the checkpoints' temporary file, fsync and rename).
fn write_json_atomically(path: &Path, value: &serde_json::Value) -> Result<()> {
    Ok(write_atomic(path, (serde_json::to_string_pretty(value)? + "\n").as_bytes())?)
}

/// The writer thread: rows into `imu.csv`; `meta.json` rewritten when the initial state comes and
/// when the channel closes.
fn write_loop(dir: PathBuf, src: RecordSource, mut init: InitMode, rx: Receiver<Record>) -> Result<()> {
    let path = dir.join("imu.csv");
    let file =
        std::fs::OpenOptions::new().append(true).open(&path).with_context(|| format!("opening {}", path.display()))?;
    let mut out = std::io::BufWriter::with_capacity(1 << 16, file);
    let (mut first_last, mut samples) = (None::<(i64, i64)>, 0u64);
    let mut rates: Vec<MeasuredRate> = Vec::new();
    let meta_path = dir.join("meta.json");
    for r in rx {
        match r {
            Record::Sample(s) => {
                let (a, g) = (s.acc_mps2, s.gyro_rps);
                // f64's Display is the shortest text that parses back to the same value.
                writeln!(out, "{},{},{},{},{},{},{}", s.t_ns, a[0], a[1], a[2], g[0], g[1], g[2])
                    .with_context(|| format!("writing {}", path.display()))?;
                first_last = Some(first_last.map_or((s.t_ns, s.t_ns), |(f, _)| (f, s.t_ns)));
                samples += 1;
            }
            Record::Initial(state) => {
                init = InitMode::Given(state);
                write_json_atomically(&meta_path, &meta(&dir, &src, init, first_last, samples, &rates))?;
            }
            Record::Rate { hz, from_sample } => rates.push(MeasuredRate { from_sample, rate_hz: hz }),
        }
    }
    out.flush().with_context(|| format!("writing {}", path.display()))?;
    write_json_atomically(&meta_path, &meta(&dir, &src, init, first_last, samples, &rates))
}

impl Recorder {
    /// Creates `dir` (refusing one that holds a recording already), writes the header and a first
    /// `meta.json`, and starts the writer thread, which runs `setup` first (serve's places it at
    /// nice 10, off the real-time CPU). `init`: a state given with an explicit time, if any; one
    /// given as `first` comes with [`Recorder::initial_state`].
    pub fn start(
        dir: &Path,
        source: RecordSource,
        init: Option<InitialState>,
        setup: impl FnOnce() + Send + 'static,
    ) -> Result<Self> {
        let made: Vec<PathBuf> =
            dir.ancestors().take_while(|d| !d.as_os_str().is_empty() && !d.exists()).map(Path::to_path_buf).collect();
        std::fs::create_dir_all(dir).with_context(|| format!("--record: creating {}", dir.display()))?;
        let imu = dir.join("imu.csv");
        anyhow::ensure!(
            !imu.exists(),
            "--record {}: it holds a recording already (imu.csv); give a new folder",
            dir.display()
        );
        std::fs::write(&imu, "t_ns,acc_x_mps2,acc_y_mps2,acc_z_mps2,gyro_x_rps,gyro_y_rps,gyro_z_rps\n")
            .with_context(|| format!("--record: writing {}", imu.display()))?;
        let init = init.map_or(InitMode::Static, InitMode::Given);
        write_json_atomically(&dir.join("meta.json"), &meta(dir, &source, init, None, 0, &[]))?;
        let (tx, rx) = sync_channel(CHANNEL);
        let d = dir.to_path_buf();
        let writer = std::thread::Builder::new()
            .name("mosaic-record".into())
            .spawn(move || {
                // Formatting and disk writes are background work: below the reading thread.
                setup();
                write_loop(d, source, init, rx)
            })
            .context("starting the recorder thread")?;
        Ok(Self {
            dir: dir.to_path_buf(),
            tx: Some(tx),
            writer: Some(writer),
            samples: 0,
            dropped_full: 0,
            dropped_writer_stopped: 0,
            connection_from: 0,
            accepted: false,
            made,
        })
    }

    /// Serve's start went through: the recording stays from now on, even one that ends with no
    /// sample (a stop before the port opened) or on an error.
    pub fn accept(&mut self) {
        self.accepted = true;
    }

    /// A start refused after the recorder was started: the writer is stopped and the recording's
    /// files ([`REFERENCE_FILE`] included) and the folders `start` made are removed again, so that
    /// the folder can be given to the next start. A folder that was there before is left, with
    /// whatever else it holds.
    fn discard(&mut self) {
        let _ = self.finish();
        for name in ["imu.csv", "meta.json", REFERENCE_FILE] {
            let path = self.dir.join(name);
            match std::fs::remove_file(&path) {
                Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                    eprintln!("[serve] warning: could not remove {} of the refused start: {e}", path.display());
                }
                _ => {}
            }
        }
        for d in &self.made {
            if std::fs::remove_dir(d).is_err() {
                break;
            }
        }
    }

    /// The recording's folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    fn send(&mut self, r: Record) -> Result<(), TrySendError<Record>> {
        match &self.tx {
            Some(tx) => tx.try_send(r),
            None => Err(TrySendError::Disconnected(r)),
        }
    }

    /// Records one sample as it came (allocation-free, never blocks).
    pub fn sample(&mut self, s: &ImuSample) {
        match self.send(Record::Sample(*s)) {
            Ok(()) => self.samples += 1,
            Err(TrySendError::Full(_)) => self.dropped_full += 1,
            // The writer ended on an error: `finish` reports it.
            Err(TrySendError::Disconnected(_)) => self.dropped_writer_stopped += 1,
        }
    }

    /// The state the filter started from (written to `meta.json` as `"init": "given"`).
    pub fn initial_state(&mut self, s: &InitialState) {
        // The channel holds far more than the samples before the first one; a full channel here
        // would mean the writer is stuck, which `finish` reports.
        let _ = self.send(Record::Initial(*s));
    }

    /// The source reconnected: the samples from now on are of the next connection (whose rate
    /// `auto` measures again).
    pub fn reconnected(&mut self) {
        self.connection_from = self.samples;
    }

    /// The rate of the current connection as measured (`--imu-rate-hz auto`): `meta.json`'s
    /// `measured_rates` gets it from the connection's first recorded sample on, and its `rate_hz`
    /// is the first one measured.
    pub fn measured_rate(&mut self, hz: f64) {
        let _ = self.send(Record::Rate { hz, from_sample: self.connection_from });
    }

    /// Closes the channel and waits for the writer to write everything and `meta.json`.
    pub fn finish(&mut self) -> RecordStats {
        self.tx = None;
        let error = match self.writer.take().map(JoinHandle::join) {
            None | Some(Ok(Ok(()))) => None,
            Some(Ok(Err(e))) => Some(format!("{e:#}")),
            Some(Err(_)) => Some("the recorder thread panicked".to_string()),
        };
        RecordStats {
            dir: self.dir.clone(),
            samples: self.samples,
            dropped_full: self.dropped_full,
            dropped_writer_stopped: self.dropped_writer_stopped,
            error,
        }
    }
}

impl Drop for Recorder {
    /// A serve that ends on an error still leaves a complete recording of what it read; a start
    /// refused before [`Recorder::accept`] leaves none.
    fn drop(&mut self) {
        if !self.accepted {
            self.discard();
        } else if self.writer.is_some() {
            let _ = self.finish();
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    use super::*;
    use mosaic_runtime::sequence::Sequence;
    use nalgebra::{UnitQuaternion, Vector3};

    fn source() -> RecordSource {
        RecordSource {
            carrier: "vehicle".into(),
            gravity_mps2: 9.81,
            rate_hz: None,
            port: "/dev/ttyUSB0".into(),
            protocol: "xbus".into(),
            reference: None,
        }
    }

    /// Samples as they came, bad ones too (a NaN, a repeated and an earlier timestamp, values
    /// that need all 17 digits), load back as the same samples; the initial state and the
    /// measured rate reach meta.json; a second recording into the folder is refused.
    #[test]
    fn a_recording_loads_back_as_the_samples_and_state_it_was_given() {
        let dir = std::env::temp_dir().join(format!("mosaic-record-unit-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mut r = Recorder::start(&dir, source(), None, || {}).unwrap();
        r.accept();
        let mut sent = Vec::new();
        for i in 0..500_i64 {
            let x = 0.1 + i as f64 / 3.0;
            sent.push(ImuSample::new(1_000_000 + i * 2_500_000, [x, -x * 1e-7, 9.81], [1.0 / 7.0, 0.0, -x]));
        }
        sent[10].acc_mps2[1] = f64::NAN;
        sent[20].gyro_rps[2] = f64::INFINITY;
        sent[31].t_ns = sent[30].t_ns;
        sent[40].t_ns = sent[39].t_ns - 1;
        let state = InitialState {
            t_ns: 999_999,
            q_wb: UnitQuaternion::from_euler_angles(0.1, -0.2, 3.0),
            v_w_mps: Vector3::new(16.5, -0.25, 0.125),
            p_w_m: Vector3::new(1.0, 2.0, -3.0),
        };
        r.initial_state(&state);
        for s in &sent {
            r.sample(s);
        }
        r.measured_rate(400.0);
        let stats = r.finish();
        assert_eq!((stats.samples, stats.dropped_full, stats.error.as_deref()), (500, 0, None));
        let seq = Sequence::load(&dir, None).unwrap();
        assert_eq!(seq.imu.len(), sent.len());
        for (k, (a, b)) in sent.iter().zip(&seq.imu).enumerate() {
            let same = |x: f64, y: f64| x.to_bits() == y.to_bits() || (x.is_nan() && y.is_nan());
            let ok = a.t_ns == b.t_ns
                && a.acc_mps2.iter().zip(&b.acc_mps2).all(|(x, y)| same(*x, *y))
                && a.gyro_rps.iter().zip(&b.gyro_rps).all(|(x, y)| same(*x, *y));
            assert!(ok, "sample {k}: {a:?} loaded as {b:?}");
        }
        match seq.init {
            InitMode::Given(s) => {
                assert_eq!((s.t_ns, s.v_w_mps, s.p_w_m), (state.t_ns, state.v_w_mps, state.p_w_m));
                assert!(s.q_wb.angle_to(&state.q_wb) < 1e-12, "{s:?}");
            }
            other => panic!("init {other:?}"),
        }
        assert_eq!(seq.carrier_name(), "vehicle");
        let m: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("meta.json")).unwrap()).unwrap();
        assert_eq!((m["rate_hz"].as_f64(), m["samples"].as_u64()), (Some(400.0), Some(500)), "{m}");
        assert_eq!(m["measured_rates"], serde_json::json!([{"from_sample": 0, "rate_hz": 400.0}]), "{m}");
        assert_eq!(m["source"]["files"][0], "/dev/ttyUSB0", "{m}");
        let Err(again) = Recorder::start(&dir, source(), None, || {}) else {
            panic!("a second recording was not refused")
        };
        assert!(again.to_string().contains("holds a recording already"), "{again}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// A device that reconnects at another rate: meta.json lists each connection's rate from
    /// its first recorded sample, measured after some of its samples came, and keeps the first
    /// as `rate_hz`.
    #[test]
    fn each_connections_rate_is_listed_from_its_first_sample() {
        let dir = std::env::temp_dir().join(format!("mosaic-record-unit-rates-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mut r = Recorder::start(&dir, source(), None, || {}).unwrap();
        r.accept();
        let still = |t_ns: i64| ImuSample::new(t_ns, [0.0, 0.0, 9.81], [0.0; 3]);
        for i in 0..300_i64 {
            r.sample(&still(i * 2_500_000));
            if i == 250 {
                r.measured_rate(400.0);
            }
        }
        r.reconnected();
        for i in 0..300_i64 {
            r.sample(&still(i * 5_000_000));
            if i == 250 {
                r.measured_rate(200.0);
            }
        }
        assert_eq!(r.finish().error, None);
        let m: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("meta.json")).unwrap()).unwrap();
        let listed = serde_json::json!([{"from_sample": 0, "rate_hz": 400.0}, {"from_sample": 300, "rate_hz": 200.0}]);
        assert_eq!((&m["measured_rates"], m["rate_hz"].as_f64()), (&listed, Some(400.0)), "{m}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// A start refused after the recorder started (serve never accepted it) leaves no recording:
    /// the folders it made are gone, and a folder that was there keeps what else it held.
    #[test]
    fn a_recorder_of_a_refused_start_removes_what_it_made() {
        let base = std::env::temp_dir().join(format!("mosaic-record-unit-refused-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&base);
        let new = base.join("runs/1");
        let r = Recorder::start(&new, source(), None, || {}).unwrap();
        std::fs::write(new.join(REFERENCE_FILE), "t_ns\n").unwrap();
        assert!(new.join("imu.csv").is_file() && new.join("meta.json").is_file());
        drop(r);
        assert!(!base.exists(), "left: {:?}", std::fs::read_dir(&base).map(|d| d.count()));
        let old = base.join("kept");
        std::fs::create_dir_all(&old).unwrap();
        std::fs::write(old.join("notes.txt"), "mine\n").unwrap();
        drop(Recorder::start(&old, source(), None, || {}).unwrap());
        let left: Vec<_> = std::fs::read_dir(&old).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(left, ["notes.txt"]);
        // The same folder then takes the next start's recording, which stays once accepted.
        let mut r = Recorder::start(&old, source(), None, || {}).unwrap();
        r.accept();
        drop(r);
        let m: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(old.join("meta.json")).unwrap()).unwrap();
        assert_eq!(m["samples"].as_u64(), Some(0), "{m}");
        assert!(old.join("imu.csv").is_file() && old.join("notes.txt").is_file());
        let _ = std::fs::remove_dir_all(&base);
    }

    /// A state the loader would not take is refused by name when the folder is loaded.
    #[test]
    fn a_given_state_that_is_not_one_is_refused_on_load() {
        let dir = std::env::temp_dir().join(format!("mosaic-record-unit-bad-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mut r = Recorder::start(&dir, source(), None, || {}).unwrap();
        r.accept();
        r.sample(&ImuSample::new(0, [0.0, 0.0, 9.81], [0.0; 3]));
        let _ = r.finish();
        let meta = dir.join("meta.json");
        let mut m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&meta).unwrap()).unwrap();
        m["init"] = "given".into();
        m["initial_state"] =
            serde_json::json!({"t_ns": 0, "q_wb_wxyz": [0, 0, 0, 0], "v_w_mps": [0, 0, 0], "p_w_m": [0, 0, 0]});
        std::fs::write(&meta, m.to_string()).unwrap();
        let e = Sequence::load(&dir, None).expect_err("a zero quaternion is refused");
        assert!(e.to_string().contains("norm is 0.0000"), "{e}");
        m["initial_state"] =
            serde_json::json!({"t_ns": 0, "q_wb_wxyz": [1, 0, 0], "v_w_mps": [0, 0, 0], "p_w_m": [0, 0, 0]});
        std::fs::write(&meta, m.to_string()).unwrap();
        let e = Sequence::load(&dir, None).expect_err("three numbers for a quaternion are refused");
        assert!(e.to_string().contains("q_wb_wxyz"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
