//! Host side of a serial IMU: open a port, decode frames, hand out [`ImuSample`]s and statistics.
//!
//! This is the API `mosaic serve` builds on; until that command lands, only tests use parts of it.
#![allow(dead_code)]
//!
//! ```no_run
//! # fn demo() -> Result<(), Box<dyn std::error::Error>> {
//! use mosaic_runtime::wire::Protocol;
//! let mut src = SerialImuSource::open("/dev/ttyUSB0", 921_600, Protocol::Xbus)?;
//! loop {
//!     match src.next_sample() {
//!         Ok(Some(sample)) => { /* body-frame sample, t_ns, acc m/s^2, gyro rad/s */ }
//!         Ok(None) => { /* nothing within the timeout: check liveness */ }
//!         Err(e) if e.is_disconnect() => src.reconnect()?,
//!         Err(e) => return Err(e.into()),
//!     }
//! }
//! # }
//! ```
//!
//! The decoders are those of `mosaic_runtime::wire` behind `embedded-io-adapters`' `FromStd`, so
//! the host runs the same code as a microcontroller would.

use std::io;
use std::time::{Duration, Instant};

use embedded_io_adapters::std::FromStd;
use mosaic_runtime::imu::ImuSample;
use mosaic_runtime::wire::{AnyDecoder, Protocol, ReadError, WireDecoder, WireReader, WireSample, WireStats};

/// Default time [`SerialImuSource::next_sample`] waits for a sample before returning `Ok(None)`.
pub const DEFAULT_TIMEOUT: Duration = Duration::from_millis(200);

/// Failures of a serial IMU source.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    /// The port could not be opened (missing device, permissions, busy).
    #[error("cannot open serial port {path} at {baud} baud")]
    Open {
        /// Device path.
        path: String,
        /// Baud rate asked for.
        baud: u32,
        /// Cause.
        #[source]
        source: serialport::Error,
    },
    /// The device went away (unplugged, the emulator exited, the pty closed) or reading failed
    /// for good. [`SerialImuSource::reconnect`] may bring it back.
    #[error("serial IMU {name} disconnected: {reason}")]
    Disconnected {
        /// Device path or stream name.
        name: String,
        /// What the operating system said.
        reason: String,
    },
    /// The source cannot be reopened (a stream given with [`SerialImuSource::from_reader`]).
    #[error("{name} is not a serial port and cannot be reopened")]
    NotReopenable {
        /// Stream name.
        name: String,
    },
}

impl SourceError {
    /// True for [`SourceError::Disconnected`]: reconnecting may help.
    pub fn is_disconnect(&self) -> bool {
        matches!(self, Self::Disconnected { .. })
    }
}

/// Stands in for the port between closing it and reopening it; reads fail as disconnected.
struct Closed;

impl io::Read for Closed {
    fn read(&mut self, _: &mut [u8]) -> io::Result<usize> {
        Err(io::Error::new(io::ErrorKind::NotConnected, "port closed (reconnect did not succeed)"))
    }
}

/// Statistics of a source, for a status line or a health check.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct SourceStats {
    /// Samples returned so far.
    pub samples: u64,
    /// Sample arrival rate over the last completed one-second window, Hz (host clock); 0 until
    /// a window has completed.
    pub rate_hz: f64,
    /// The device's sample rate from its timestamps and sequence numbers (frames lost on the way
    /// included) over all samples so far, Hz; 0 with fewer than two samples.
    pub device_rate_hz: f64,
    /// Frames the device sent that never arrived, estimated from sequence numbers.
    pub dropped_frames: u64,
    /// Frames rejected as corrupt (checksum, malformed, oversize).
    pub corrupt_frames: u64,
    /// Breaks in the sequence numbers (each gap counts once).
    pub seq_gaps: u64,
    /// Samples with NaN or infinite readings (returned anyway; the pipeline rejects them).
    pub non_finite: u64,
    /// `next_sample` calls that returned `Ok(None)` (no sample within the timeout).
    pub timeouts: u64,
    /// Successful reconnects.
    pub reconnects: u64,
    /// The decoder's own counters (bytes, frames, rejections).
    pub wire: WireStats,
}

/// Where the bytes come from.
enum Origin {
    Serial { path: String, baud: u32 },
    Stream { name: String },
}

type ByteSource = FromStd<Box<dyn io::Read + Send>>;

/// A live IMU on a serial line (or any byte stream), decoded with one wire protocol.
pub struct SerialImuSource {
    origin: Origin,
    reader: WireReader<ByteSource, AnyDecoder>,
    timeout: Duration,
    samples: u64,
    timeouts: u64,
    reconnects: u64,
    /// Time and sequence number of the first sample and the latest one.
    first: Option<(i64, u32)>,
    last: (i64, u32),
    window_start: Option<Instant>,
    window_count: u64,
    rate_hz: f64,
}

impl std::fmt::Debug for SerialImuSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SerialImuSource")
            .field("name", &self.name())
            .field("protocol", &self.protocol())
            .field("samples", &self.samples)
            .finish_non_exhaustive()
    }
}

fn open_port(path: &str, baud: u32, timeout: Duration) -> Result<Box<dyn io::Read + Send>, SourceError> {
    let port = serialport::new(path, baud).timeout(timeout).open().map_err(|source| SourceError::Open {
        path: path.to_string(),
        baud,
        source,
    })?;
    Ok(Box::new(port))
}

impl SerialImuSource {
    /// Opens `path` (e.g. `/dev/ttyUSB0`, a pty slave) at `baud`, 8N1, no flow control.
    pub fn open(path: &str, baud: u32, protocol: Protocol) -> Result<Self, SourceError> {
        Self::open_with_timeout(path, baud, protocol, DEFAULT_TIMEOUT)
    }

    /// As [`SerialImuSource::open`], with the time `next_sample` waits before returning `Ok(None)`.
    pub fn open_with_timeout(
        path: &str,
        baud: u32,
        protocol: Protocol,
        timeout: Duration,
    ) -> Result<Self, SourceError> {
        let port = open_port(path, baud, timeout)?;
        Ok(Self::build(Origin::Serial { path: path.to_string(), baud }, port, protocol, timeout))
    }

    /// Decodes any byte stream (a capture file, a socket). `name` appears in errors. A read that
    /// returns 0 bytes is end of stream and reported as [`SourceError::Disconnected`]; a read
    /// error of kind `TimedOut` or `WouldBlock` is a timeout.
    pub fn from_reader(name: &str, reader: Box<dyn io::Read + Send>, protocol: Protocol, timeout: Duration) -> Self {
        Self::build(Origin::Stream { name: name.to_string() }, reader, protocol, timeout)
    }

    fn build(origin: Origin, port: Box<dyn io::Read + Send>, protocol: Protocol, timeout: Duration) -> Self {
        Self {
            origin,
            reader: WireReader::new(FromStd::new(port), protocol.decoder()),
            timeout,
            samples: 0,
            timeouts: 0,
            reconnects: 0,
            first: None,
            last: (0, 0),
            window_start: None,
            window_count: 0,
            rate_hz: 0.0,
        }
    }

    /// Device path or stream name.
    pub fn name(&self) -> &str {
        match &self.origin {
            Origin::Serial { path, .. } => path,
            Origin::Stream { name } => name,
        }
    }

    /// The wire protocol being decoded.
    pub fn protocol(&self) -> Protocol {
        self.reader.decoder().protocol()
    }

    /// The next sample, converted to the runtime's type (sensor axes taken as the body frame).
    /// `Ok(None)`: no complete sample within the timeout (nothing arrived, or only garbage).
    pub fn next_sample(&mut self) -> Result<Option<ImuSample>, SourceError> {
        Ok(self.next_wire_sample()?.map(|s| s.to_imu_sample()))
    }

    /// The next sample as decoded from the wire (f32 values, sequence number, status bits).
    pub fn next_wire_sample(&mut self) -> Result<Option<WireSample>, SourceError> {
        let deadline = Instant::now() + self.timeout;
        loop {
            let reader = &mut self.reader;
            if let Some(s) = reader.try_buffered() {
                self.account(&s);
                return Ok(Some(s));
            }
            if Instant::now() >= deadline {
                // Bytes keep coming but no frame completes (wrong protocol or baud rate?).
                self.timeouts += 1;
                return Ok(None);
            }
            match reader.fill() {
                Ok(_) => {}
                Err(ReadError::Io(e)) if matches!(e.kind(), io::ErrorKind::TimedOut | io::ErrorKind::WouldBlock) => {
                    self.timeouts += 1;
                    return Ok(None);
                }
                Err(ReadError::Io(e)) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(ReadError::Io(e)) => {
                    return Err(SourceError::Disconnected { name: self.name().to_string(), reason: e.to_string() });
                }
                Err(ReadError::Eof) => {
                    return Err(SourceError::Disconnected {
                        name: self.name().to_string(),
                        reason: "end of stream".into(),
                    });
                }
            }
        }
    }

    fn account(&mut self, s: &WireSample) {
        self.samples += 1;
        if self.first.is_none() {
            self.first = Some((s.t_ns, s.seq));
        }
        self.last = (s.t_ns, s.seq);
        let now = Instant::now();
        let start = *self.window_start.get_or_insert(now);
        self.window_count += 1;
        let elapsed = now.duration_since(start).as_secs_f64();
        if elapsed >= 1.0 {
            self.rate_hz = (self.window_count - 1) as f64 / elapsed;
            self.window_start = Some(now);
            self.window_count = 1;
        }
    }

    /// Closes and reopens the port with the same settings. Counters, sequence and clock history
    /// are kept, so samples lost while disconnected show up as a sequence gap; a partial frame
    /// from before the disconnect is dropped (counted as skipped bytes).
    pub fn reconnect(&mut self) -> Result<(), SourceError> {
        let (path, baud) = match &self.origin {
            Origin::Serial { path, baud } => (path.clone(), *baud),
            Origin::Stream { name } => return Err(SourceError::NotReopenable { name: name.clone() }),
        };
        // Close the old port before opening the new one (it may be held with exclusive access).
        let closed: Box<dyn io::Read + Send> = Box::new(Closed);
        *self.reader.reader_mut() = FromStd::new(closed);
        let port = open_port(&path, baud, self.timeout)?;
        *self.reader.reader_mut() = FromStd::new(port);
        self.reader.decoder_mut().discard_partial();
        self.reconnects += 1;
        self.window_start = None;
        self.window_count = 0;
        Ok(())
    }

    /// Statistics so far.
    pub fn stats(&self) -> SourceStats {
        let wire = *self.reader.stats();
        // Frames the device produced between the first and the latest sample (lost ones
        // included) over the device time between them.
        let device_rate_hz = match self.first {
            Some((t0, seq0)) if self.samples >= 2 && self.last.0 > t0 => {
                f64::from(self.last.1.wrapping_sub(seq0)) / ((self.last.0 - t0) as f64 * 1e-9)
            }
            _ => 0.0,
        };
        SourceStats {
            samples: self.samples,
            rate_hz: self.rate_hz,
            device_rate_hz,
            dropped_frames: wire.seq_missing,
            corrupt_frames: wire.frames_rejected(),
            seq_gaps: wire.seq_gaps,
            non_finite: wire.non_finite,
            timeouts: self.timeouts,
            reconnects: self.reconnects,
            wire,
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
    use super::*;

    fn frames(p: Protocol, n: u32, skip: &[u32]) -> Vec<u8> {
        let mut out = Vec::new();
        let mut buf = [0u8; 64];
        for i in (0..n).filter(|i| !skip.contains(i)) {
            let s = WireSample {
                seq: i,
                t_ns: i64::from(i) * 5_000_000,
                acc_mps2: [0.0, 0.0, 9.81],
                ..WireSample::default()
            };
            let k = p.encode(&s, &mut buf).unwrap();
            out.extend_from_slice(&buf[..k]);
        }
        out
    }

    #[test]
    fn stream_source_decodes_and_reports_end_of_stream() {
        for p in [Protocol::Postcard, Protocol::Xbus] {
            // Frames 4 and 5 never arrive.
            let bytes = frames(p, 10, &[4, 5]);
            let mut src =
                SerialImuSource::from_reader("capture", Box::new(std::io::Cursor::new(bytes)), p, DEFAULT_TIMEOUT);
            let mut n = 0;
            let err = loop {
                match src.next_sample() {
                    Ok(Some(s)) => {
                        assert_eq!(s.acc_mps2[2], f64::from(9.81f32));
                        n += 1;
                    }
                    Ok(None) => panic!("a cursor never times out"),
                    Err(e) => break e,
                }
            };
            assert_eq!(n, 8);
            assert!(err.is_disconnect(), "{err}");
            let st = src.stats();
            assert_eq!((st.samples, st.dropped_frames, st.seq_gaps), (8, 2, 1));
            assert!((st.device_rate_hz - 200.0).abs() < 1e-6, "{}", st.device_rate_hz);
            assert!(matches!(src.reconnect(), Err(SourceError::NotReopenable { .. })));
        }
    }

    #[test]
    fn timeouts_are_not_disconnects() {
        struct Slow;
        impl io::Read for Slow {
            fn read(&mut self, _: &mut [u8]) -> io::Result<usize> {
                Err(io::ErrorKind::TimedOut.into())
            }
        }
        let mut src = SerialImuSource::from_reader("slow", Box::new(Slow), Protocol::Xbus, DEFAULT_TIMEOUT);
        assert!(matches!(src.next_sample(), Ok(None)));
        assert_eq!(src.stats().timeouts, 1);
    }

    #[test]
    fn endless_garbage_returns_none_at_the_deadline() {
        struct Noise;
        impl io::Read for Noise {
            fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
                buf.fill(0x55);
                Ok(buf.len())
            }
        }
        let mut src =
            SerialImuSource::from_reader("noise", Box::new(Noise), Protocol::Postcard, Duration::from_millis(50));
        let t = Instant::now();
        assert!(matches!(src.next_sample(), Ok(None)));
        assert!(t.elapsed() < Duration::from_secs(2));
        assert!(src.stats().wire.oversize > 0);
    }

    #[test]
    fn missing_port_is_an_open_error() {
        let e = SerialImuSource::open("/dev/does-not-exist-mosaic", 115_200, Protocol::Xbus).unwrap_err();
        assert!(matches!(e, SourceError::Open { .. }), "{e}");
        assert!(!e.is_disconnect());
    }
}
