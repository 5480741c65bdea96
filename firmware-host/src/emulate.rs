//! `mosaic emulate`: plays a sequence's `imu.csv` as a serial IMU.
//!
//! Frames go out at the sequence's own rate (or `--speed` times it), paced by absolute deadlines
//! from the start of playback, so timing errors never accumulate. With `--pty` the emulator opens
//! a pseudo-terminal, prints the path of its slave side on stdout (one line, nothing else) and
//! waits for a reader to open it before it starts; another process then reads it like a real
//! serial port.
//!
//! What the frames carry:
//! - postcard: `seq` = frame number from 0, `t_ns` = the file's timestamp (plus one sequence
//!   length per lap with `--loop`), f32 readings, `status` 0.
//! - Xbus: `PacketCounter` = frame number mod 2^16, `SampleTimeFine` = time since the first
//!   sample in 100 us ticks (a device clock that starts at 0), `StatusWord` 0.
//!
//! Like a real sensor, a real-time emulator does not wait for a slow or absent reader: frames
//! that cannot be written within 100 ms of their deadline, or while no reader has the pty open,
//! are dropped and counted. With `--speed 0` it goes as fast as the reader takes the bytes and
//! drops nothing. `--faults` injects lost, corrupt, stale, NaN, far-ahead and out-of-range frames on
//! purpose.

use std::io::{IsTerminal, Write};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use mosaic_runtime::imu::ImuSample;
use mosaic_runtime::wire::{Protocol, WireSample};

use crate::seqio;

/// Wire protocol names on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum WireProtocol {
    /// The project's COBS-framed postcard frame with CRC-16.
    Postcard,
    /// Xsens MTi Xbus MTData2.
    Xbus,
}

impl From<WireProtocol> for Protocol {
    fn from(p: WireProtocol) -> Self {
        match p {
            WireProtocol::Postcard => Protocol::Postcard,
            WireProtocol::Xbus => Protocol::Xbus,
        }
    }
}

/// Arguments of `mosaic emulate`.
#[derive(Debug, clap::Args)]
#[command(group(clap::ArgGroup::new("output").required(true).args(["port", "pty"])))]
pub struct EmulateArgs {
    /// Sequence folder (containing imu.csv) or an imu.csv file.
    #[arg(long)]
    pub seq: PathBuf,
    /// Wire protocol to speak.
    #[arg(long, value_enum)]
    pub protocol: WireProtocol,
    /// Serial device to write to, e.g. /dev/ttyUSB0.
    #[arg(long)]
    pub port: Option<String>,
    /// Baud rate for --port (8N1; a pty ignores it).
    #[arg(long, default_value_t = 921_600)]
    pub baud: u32,
    /// Open a pseudo-terminal and print the path of its slave side on stdout.
    #[arg(long)]
    pub pty: bool,
    /// Playback speed factor (2 = twice real time); 0 = as fast as the reader takes it.
    #[arg(long, default_value_t = 1.0)]
    pub speed: f64,
    /// After the last sample start again from the first; timestamps and frame numbers go on
    /// until SIGINT (Ctrl-C), SIGTERM or SIGHUP, which end the play with the counts printed.
    #[arg(long = "loop")]
    pub looping: bool,
    /// Inject faults, to rehearse a reader's bad-input handling over the wire: a comma-separated
    /// list of `KIND@N`, each hitting every N-th frame (frames N-1, 2N-1, ...; N >= 2), at most
    /// one fault a frame (the first of drop, corrupt, stale, nan, ahead, spike that hits it).
    /// `drop`: the frame is not sent (a sequence gap); `corrupt`: one byte of its payload is
    /// flipped (a checksum failure, and a gap); `stale`: it carries the timestamp of the last frame
    /// sent intact (time not advancing); `nan`: its x specific force is NaN; `ahead`: it is stamped
    /// 1000 s ahead (a clock glitch; the next frame comes back on time); `spike`: its x specific
    /// force is 5000 m/s^2 (a corrupt value beyond any IMU's range). The counts are printed at
    /// the end (also when stopped by SIGINT, SIGTERM or SIGHUP).
    #[arg(long, value_parser = parse_faults)]
    pub faults: Option<Faults>,
}

/// `--faults`: the period of each kind of injected fault (0: none).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Faults {
    pub drop: u64,
    pub corrupt: u64,
    pub stale: u64,
    pub nan: u64,
    pub ahead: u64,
    pub spike: u64,
}

/// One injected fault.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fault {
    Drop,
    Corrupt,
    Stale,
    Nan,
    Ahead,
    Spike,
}

/// The x specific force of a `spike` frame, m/s^2.
pub const SPIKE_MPS2: f32 = 5000.0;

/// How far ahead an `ahead` frame is stamped, ns.
pub const AHEAD_NS: i64 = 1_000_000_000_000;

impl Faults {
    /// The fault frame `k` gets, if any.
    pub fn at(&self, k: u64) -> Option<Fault> {
        let hits = |n: u64| n >= 2 && (k + 1).is_multiple_of(n);
        [
            (self.drop, Fault::Drop),
            (self.corrupt, Fault::Corrupt),
            (self.stale, Fault::Stale),
            (self.nan, Fault::Nan),
            (self.ahead, Fault::Ahead),
            (self.spike, Fault::Spike),
        ]
        .into_iter()
        .find(|(n, _)| hits(*n))
        .map(|(_, f)| f)
    }
}

fn parse_faults(s: &str) -> std::result::Result<Faults, String> {
    let mut f = Faults::default();
    for item in s.split(',').map(str::trim) {
        let (kind, every) = item.split_once('@').ok_or_else(|| format!("`{item}`: KIND@N, e.g. nan@500"))?;
        let n: u64 = every.parse().map_err(|_| format!("`{item}`: N must be a whole number"))?;
        if n < 2 {
            return Err(format!("`{item}`: N must be 2 or more"));
        }
        let slot = match kind {
            "drop" => &mut f.drop,
            "corrupt" => &mut f.corrupt,
            "stale" => &mut f.stale,
            "nan" => &mut f.nan,
            "ahead" => &mut f.ahead,
            "spike" => &mut f.spike,
            _ => return Err(format!("`{kind}`: the kinds are drop, corrupt, stale, nan, ahead, spike")),
        };
        if *slot != 0 {
            return Err(format!("`{kind}` given twice"));
        }
        *slot = n;
    }
    Ok(f)
}

/// Faults injected so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Injected {
    pub drop: u64,
    pub corrupt: u64,
    pub stale: u64,
    pub nan: u64,
    pub ahead: u64,
    pub spike: u64,
}

/// Nominal IMU period when a sequence has a single sample, ns (200 Hz).
const NOMINAL_PERIOD_NS: i64 = 5_000_000;
/// A real-time frame still unwritten this long after its deadline is dropped.
const MAX_WRITE_LAG: Duration = Duration::from_millis(100);
/// A frame written this long after its deadline counts as late.
const LATE_AFTER: Duration = Duration::from_millis(5);
/// How long to wait at the end for a pty reader to take the last bytes (a pty loses unread bytes
/// when the emulator closes it).
const PTY_LINGER: Duration = Duration::from_secs(1);

/// The frames of a playback: frame `k` is sample `k mod n` of lap `k / n`.
#[derive(Debug)]
pub struct Playlist<'a> {
    samples: &'a [ImuSample],
    protocol: Protocol,
    looping: bool,
    /// Time from one lap's first sample to the next lap's, ns.
    lap_ns: i64,
}

impl<'a> Playlist<'a> {
    /// A playlist over `samples` (at least one, timestamps increasing).
    pub fn new(samples: &'a [ImuSample], protocol: Protocol, looping: bool) -> Result<Self> {
        let (Some(first), Some(last)) = (samples.first(), samples.last()) else {
            bail!("the sequence has no samples");
        };
        let span = last.t_ns - first.t_ns;
        let period = if samples.len() > 1 {
            let gaps = i64::try_from(samples.len() - 1).context("sequence too long")?;
            (span + gaps / 2) / gaps
        } else {
            NOMINAL_PERIOD_NS
        };
        Ok(Self { samples, protocol, looping, lap_ns: span + period })
    }

    /// Frames in one lap.
    pub fn lap_len(&self) -> u64 {
        self.samples.len() as u64
    }

    /// Frame `k`: its time since the first sample of the playback (ns) and what it carries.
    /// `None` past the end (never with looping).
    pub fn frame(&self, k: u64) -> Option<(i64, WireSample)> {
        let n = self.lap_len();
        let lap = k / n;
        if lap > 0 && !self.looping {
            return None;
        }
        let i = usize::try_from(k % n).ok()?;
        let s = self.samples.get(i)?;
        let t0 = self.samples.first()?.t_ns;
        let lap_offset = i64::try_from(lap).ok()?.checked_mul(self.lap_ns)?;
        let t_ns = s.t_ns.checked_add(lap_offset)?;
        let since_start = t_ns - t0;
        #[allow(clippy::cast_possible_truncation)]
        let seq = k as u32;
        let mut w = WireSample::from_imu_sample(seq, s, 0);
        w.t_ns = match self.protocol {
            Protocol::Postcard => t_ns,
            Protocol::Xbus => since_start,
        };
        Some((since_start, w))
    }
}

/// Where the frames go.
enum Sink {
    Port {
        name: String,
        port: Box<dyn serialport::SerialPort>,
    },
    #[cfg(unix)]
    Pty {
        path: String,
        master: serialport::TTYPort,
    },
}

/// What became of one frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Sent {
    All,
    /// Nobody has the pty open.
    NoReader,
    /// The reader did not take the bytes in time; `usize` bytes of the frame went out.
    Stalled(usize),
}

#[cfg(unix)]
fn pty_reader_present(master: &serialport::TTYPort) -> bool {
    use std::os::fd::AsRawFd;
    let mut p = libc::pollfd { fd: master.as_raw_fd(), events: libc::POLLOUT, revents: 0 };
    // SAFETY: `p` is one valid pollfd for the duration of the call, and the timeout is 0.
    let r = unsafe { libc::poll(&mut p, 1, 0) };
    // The master side of a pty reports POLLHUP while no process has the slave side open.
    r >= 0 && (p.revents & libc::POLLHUP) == 0
}

impl Sink {
    fn name(&self) -> &str {
        match self {
            Self::Port { name, .. } => name,
            #[cfg(unix)]
            Self::Pty { path, .. } => path,
        }
    }

    fn reader_present(&self) -> bool {
        match self {
            Self::Port { .. } => true,
            #[cfg(unix)]
            Self::Pty { master, .. } => pty_reader_present(master),
        }
    }

    fn writer(&mut self) -> &mut dyn Write {
        match self {
            Self::Port { port, .. } => port,
            #[cfg(unix)]
            Self::Pty { master, .. } => master,
        }
    }

    /// Writes one frame. `give_up_at`: when to drop it if the reader does not take it (`None`:
    /// wait as long as it takes, for `--speed 0`).
    fn send(&mut self, frame: &[u8], give_up_at: Option<Instant>) -> Result<Sent> {
        let mut off = 0;
        while off < frame.len() {
            if !self.reader_present() {
                if give_up_at.is_none() {
                    std::thread::sleep(Duration::from_millis(10));
                    continue;
                }
                return Ok(if off == 0 { Sent::NoReader } else { Sent::Stalled(off) });
            }
            match self.writer().write(&frame[off..]) {
                Ok(n) if n > 0 => off += n,
                Ok(_) => {}
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::TimedOut | std::io::ErrorKind::WouldBlock | std::io::ErrorKind::Interrupted
                    ) => {}
                // A pty whose reader just closed it.
                Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe && !matches!(self, Self::Port { .. }) => {}
                Err(e) => return Err(e).with_context(|| format!("writing to {}", self.name())),
            }
            if off < frame.len() && give_up_at.is_some_and(|t| Instant::now() >= t) {
                return Ok(Sent::Stalled(off));
            }
        }
        Ok(Sent::All)
    }
}

/// Counters of a playback.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PlayStats {
    /// Frames written completely.
    pub sent: u64,
    /// Frames not written because no reader had the pty open.
    pub no_reader: u64,
    /// Frames cut short or not written because the reader did not take them in time.
    pub stalled: u64,
    /// Frames written more than 5 ms after their deadline.
    pub late: u64,
}

fn sleep_until(deadline: Instant) {
    let now = Instant::now();
    if deadline > now {
        std::thread::sleep(deadline - now);
    }
}

/// Runs `mosaic emulate`.
pub fn run(args: &EmulateArgs) -> Result<()> {
    if !args.speed.is_finite() || args.speed < 0.0 {
        bail!("--speed must be a finite number >= 0 (got {})", args.speed);
    }
    let protocol = Protocol::from(args.protocol);
    let samples = seqio::read_imu_csv(&args.seq)?;
    let playlist = Playlist::new(&samples, protocol, args.looping)?;
    let duration_s = playlist.lap_ns as f64 * 1e-9;
    let rate_hz = playlist.lap_len() as f64 / duration_s;

    let mut sink = open_sink(args, protocol, rate_hz)?;
    eprintln!(
        "mosaic emulate: {} samples ({duration_s:.1} s, {rate_hz:.1} Hz) from {} as {protocol} on {}, speed {}{}",
        samples.len(),
        seqio::imu_csv_path(&args.seq).display(),
        sink.name(),
        if args.speed == 0.0 { "max".to_string() } else { format!("{}x", args.speed) },
        if args.looping { ", looping" } else { "" },
    );
    // A physical port is always "connected"; a pty waits for its first reader.
    // Ctrl-C or SIGTERM ends the play (a `--loop` has no other end) with the counts printed.
    crate::stop::install().context("installing the SIGINT / SIGTERM / SIGHUP handler")?;
    if !matches!(sink, Sink::Port { .. }) {
        eprintln!("mosaic emulate: waiting for a reader to open {} ...", sink.name());
        while !sink.reader_present() {
            if let Some(signal) = crate::stop::requested() {
                eprintln!("mosaic emulate: stopped by {signal} before a reader connected: nothing sent");
                return Ok(());
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        // Let the reader finish configuring the line (raw mode) before the first byte.
        std::thread::sleep(Duration::from_millis(100));
        eprintln!("mosaic emulate: reader connected, playing");
    }

    let (stats, injected) = play(&playlist, &mut sink, args.speed, args.faults.unwrap_or_default())?;
    #[cfg(unix)]
    if let Sink::Pty { .. } = sink {
        let until = Instant::now() + PTY_LINGER;
        while sink.reader_present() && Instant::now() < until {
            std::thread::sleep(Duration::from_millis(10));
        }
    }
    eprintln!(
        "mosaic emulate: {}: {} frames sent, {} dropped without a reader, {} dropped by a stalled reader, {} late",
        crate::stop::requested().map_or_else(|| "done".to_string(), |signal| format!("stopped by {signal}")),
        stats.sent,
        stats.no_reader,
        stats.stalled,
        stats.late
    );
    if args.faults.is_some() {
        eprintln!(
            "mosaic emulate: faults injected: drop {}, corrupt {}, stale {}, nan {}, ahead {}, spike {}",
            injected.drop, injected.corrupt, injected.stale, injected.nan, injected.ahead, injected.spike
        );
    }
    Ok(())
}

fn open_sink(args: &EmulateArgs, protocol: Protocol, rate_hz: f64) -> Result<Sink> {
    if let Some(name) = &args.port {
        let needed = protocol.max_frame_len() as f64 * rate_hz * args.speed.max(1.0) * 10.0;
        if needed > f64::from(args.baud) {
            eprintln!(
                "mosaic emulate: warning: {protocol} at {rate_hz:.0} Hz needs about {needed:.0} baud, more than {}: frames will queue up",
                args.baud
            );
        }
        let port = serialport::new(name, args.baud)
            .timeout(Duration::from_millis(20))
            .open()
            .with_context(|| format!("opening serial port {name} at {} baud", args.baud))?;
        return Ok(Sink::Port { name: name.clone(), port });
    }
    open_pty()
}

#[cfg(unix)]
fn open_pty() -> Result<Sink> {
    let (mut master, slave) = serialport::TTYPort::pair().context("opening a pseudo-terminal pair")?;
    let path = serialport::SerialPort::name(&slave).context("the pseudo-terminal has no slave path")?;
    serialport::SerialPort::set_timeout(&mut master, Duration::from_millis(20))
        .context("setting the pseudo-terminal timeout")?;
    // Close our own slave handle: the master then reports whether anyone else has it open.
    drop(slave);
    let mut out = std::io::stdout().lock();
    writeln!(out, "{path}").and_then(|()| out.flush()).context("printing the pty path")?;
    Ok(Sink::Pty { path, master })
}

#[cfg(not(unix))]
fn open_pty() -> Result<Sink> {
    bail!("--pty needs a Unix pseudo-terminal; use --port with a virtual COM port pair instead")
}

fn play(playlist: &Playlist<'_>, sink: &mut Sink, speed: f64, faults: Faults) -> Result<(PlayStats, Injected)> {
    let mut stats = PlayStats::default();
    let mut injected = Injected::default();
    let mut frame = [0u8; 64];
    let mut prev_t_ns: Option<i64> = None;
    let start = Instant::now();
    let tty = std::io::stderr().is_terminal();
    let mut next_status = start + Duration::from_secs(1);
    let mut had_reader = true;
    let mut k = 0u64;
    while let Some((since_start_ns, mut sample)) = playlist.frame(k) {
        if crate::stop::requested().is_some() {
            break;
        }
        let deadline = if speed > 0.0 {
            let d = start + Duration::from_secs_f64((since_start_ns as f64 * 1e-9 / speed).max(0.0));
            sleep_until(d);
            Some(d)
        } else {
            None
        };
        let fault = faults.at(k);
        match fault {
            Some(Fault::Drop) => {
                injected.drop += 1;
                k += 1;
                continue;
            }
            Some(Fault::Stale) => {
                if let Some(t) = prev_t_ns {
                    sample.t_ns = t;
                    injected.stale += 1;
                }
            }
            Some(Fault::Nan) => {
                sample.acc_mps2[0] = f32::NAN;
                injected.nan += 1;
            }
            Some(Fault::Ahead) => {
                sample.t_ns = sample.t_ns.saturating_add(AHEAD_NS);
                injected.ahead += 1;
            }
            Some(Fault::Spike) => {
                sample.acc_mps2[0] = SPIKE_MPS2;
                injected.spike += 1;
            }
            Some(Fault::Corrupt) | None => {}
        }
        if fault != Some(Fault::Corrupt) {
            prev_t_ns = Some(sample.t_ns);
        }
        let n = playlist.protocol.encode(&sample, &mut frame).context("encoding a frame")?;
        if fault == Some(Fault::Corrupt) && n >= 4 {
            // A payload byte (before the checksum and, for postcard, the 0x00 delimiter), flipped
            // to a value that is not 0x00, so the frame stays one frame and fails its check.
            let b = &mut frame[n - 3];
            *b ^= if *b ^ 0x55 == 0 { 0xaa } else { 0x55 };
            injected.corrupt += 1;
        }
        let outcome = sink.send(&frame[..n], deadline.map(|d| d + MAX_WRITE_LAG))?;
        match outcome {
            Sent::All => {
                stats.sent += 1;
                if deadline.is_some_and(|d| Instant::now() > d + LATE_AFTER) {
                    stats.late += 1;
                }
            }
            Sent::NoReader => stats.no_reader += 1,
            Sent::Stalled(_) => stats.stalled += 1,
        }
        let reader = outcome != Sent::NoReader;
        if reader != had_reader {
            eprintln!(
                "{}mosaic emulate: reader {}",
                if tty { "\n" } else { "" },
                if reader { "back" } else { "gone; dropping frames" }
            );
            had_reader = reader;
        }
        let now = Instant::now();
        if now >= next_status {
            let elapsed = now.duration_since(start).as_secs_f64();
            let line = format!(
                "mosaic emulate: {elapsed:6.1} s | frame {} (lap {}) | {:.1} frames/s | dropped {} | late {}",
                k + 1,
                k / playlist.lap_len() + 1,
                stats.sent as f64 / elapsed,
                stats.no_reader + stats.stalled,
                stats.late
            );
            if tty {
                eprint!("\r{line}   ");
            } else if (now.duration_since(start).as_secs()).is_multiple_of(10) {
                eprintln!("{line}");
            }
            next_status = now + Duration::from_secs(1);
        }
        k += 1;
    }
    if tty {
        eprintln!();
    }
    Ok((stats, injected))
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
    use super::*;

    fn samples(n: usize) -> Vec<ImuSample> {
        (0..n)
            .map(|i| ImuSample::new(1_000_000_000 + i as i64 * 5_000_000, [0.1, 0.2, 9.81], [0.0, 0.0, 0.01]))
            .collect()
    }

    #[test]
    fn playlist_without_loop_ends() {
        let s = samples(3);
        let p = Playlist::new(&s, Protocol::Postcard, false).unwrap();
        assert_eq!(p.frame(0).unwrap().0, 0);
        let (off, w) = p.frame(2).unwrap();
        assert_eq!((off, w.seq, w.t_ns), (10_000_000, 2, 1_010_000_000));
        assert!(p.frame(3).is_none());
    }

    #[test]
    fn playlist_loop_continues_time_and_sequence() {
        let s = samples(3);
        let p = Playlist::new(&s, Protocol::Postcard, true).unwrap();
        // Lap 2 starts one period after lap 1's last sample.
        let (off, w) = p.frame(3).unwrap();
        assert_eq!((off, w.seq, w.t_ns), (15_000_000, 3, 1_015_000_000));
        let times: Vec<i64> = (0..10).map(|k| p.frame(k).unwrap().1.t_ns).collect();
        assert!(times.windows(2).all(|w| w[1] - w[0] == 5_000_000), "{times:?}");
    }

    #[test]
    fn xbus_time_starts_at_zero() {
        let s = samples(4);
        let p = Playlist::new(&s, Protocol::Xbus, false).unwrap();
        assert_eq!(p.frame(0).unwrap().1.t_ns, 0);
        assert_eq!(p.frame(3).unwrap().1.t_ns, 15_000_000);
    }

    #[test]
    fn faults_hit_every_nth_frame_one_a_frame() {
        let f = parse_faults("nan@3,drop@4, stale@6").unwrap();
        assert_eq!(f, Faults { drop: 4, corrupt: 0, stale: 6, nan: 3, ahead: 0, spike: 0 });
        assert_eq!(parse_faults("ahead@500,spike@7").unwrap(), Faults { ahead: 500, spike: 7, ..Faults::default() });
        let got: Vec<Option<Fault>> = (0..12).map(|k| f.at(k)).collect();
        use Fault::{Drop, Nan, Stale};
        // Frame 11 is hit by drop (12) and nan and stale: drop comes first; frame 5 by nan and
        // stale: stale first.
        let want =
            [None, None, Some(Nan), Some(Drop), None, Some(Stale), None, Some(Drop), Some(Nan), None, None, Some(Drop)];
        assert_eq!(got, want);
        for bad in ["nan", "nan@1", "nan@x", "boom@5", "nan@5,nan@7"] {
            assert!(parse_faults(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn single_sample_uses_nominal_period() {
        let s = samples(1);
        let p = Playlist::new(&s, Protocol::Postcard, true).unwrap();
        assert_eq!(p.frame(1).unwrap().0, NOMINAL_PERIOD_NS);
        assert!(Playlist::new(&[], Protocol::Postcard, true).is_err());
    }
}
