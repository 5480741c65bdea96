//! Serial IMU wire protocols: incremental decoders and encoders, `no_std`, no heap.
//!
//! Two framings are understood, both decoded byte by byte from an unsynchronised stream and
//! resynchronised after garbage:
//!
//! - [`postcard_frame`]: the project's own frame, a postcard-serialised [`PostcardImuFrame`]
//!   followed by a CRC-16 of the postcard bytes, COBS-encoded between `0x00` delimiters.
//! - [`xbus`]: Xsens MTi Xbus `MTData2` messages (`0xFA 0xFF 0x36 LEN DATA CS`).
//!
//! Every decoder implements [`WireDecoder`]: a push API ([`WireDecoder::push`] one byte at a time,
//! [`WireDecoder::feed`] a slice) and, through [`WireReader`], a pull API over any
//! [`embedded_io::Read`] (a UART on a microcontroller, a serial port on a host through
//! `embedded-io-adapters`). Decoders output a [`WireSample`] (readings in the sensor's axes as it
//! sent them, f32) and keep [`WireStats`] counters. [`WireSample::to_imu_sample`] converts to the
//! runtime's [`ImuSample`].
//!
//! Accounting rule, kept by every decoder at every point of a stream (the fuzz targets check it):
//! `bytes_in == bytes_framed + bytes_skipped + pending_len()`.

pub mod check;
pub mod cobs;
pub mod postcard_frame;
pub mod xbus;

use crate::imu::{ImuSample, Mounting};

pub use postcard_frame::{PostcardDecoder, PostcardImuFrame};
pub use xbus::{XbusDecoder, XbusMtData2};

/// One IMU reading as decoded from the wire, before conversion to [`ImuSample`].
///
/// Values are in the sensor's own axes (the body frame when the IMU is mounted with the
/// identity rotation); use [`WireSample::to_body`] to apply a mounting rotation.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct WireSample {
    /// Frame sequence number. Postcard frames carry it directly; for Xbus it is the 16-bit
    /// `PacketCounter` unwrapped into 32 bits (or a running count when the device sends none).
    pub seq: u32,
    /// Sample time, nanoseconds. Postcard frames carry it directly; for Xbus it is
    /// `SampleTimeFine` (10 kHz ticks of the device clock) unwrapped across its 2^32 wrap.
    pub t_ns: i64,
    /// Specific force, sensor axes, m/s^2.
    pub acc_mps2: [f32; 3],
    /// Angular rate, sensor axes, rad/s.
    pub gyro_rps: [f32; 3],
    /// Device status bits (postcard: 16 bits; Xbus: `StatusWord`). 0 when the device sends none.
    pub status: u32,
}

impl WireSample {
    /// True when all six readings are finite. Non-finite samples are still returned by the
    /// decoders (and counted in [`WireStats::non_finite`]); the pipeline rejects them.
    pub fn is_finite(&self) -> bool {
        self.acc_mps2.iter().chain(self.gyro_rps.iter()).all(|v| v.is_finite())
    }

    /// Converts to the runtime's sample type, taking the sensor axes as the body frame.
    /// f32 to f64 is exact; a NaN stays NaN, so [`ImuSample::is_finite`] still flags it.
    pub fn to_imu_sample(&self) -> ImuSample {
        ImuSample::new(self.t_ns, widen(self.acc_mps2), widen(self.gyro_rps))
    }

    /// Converts to the runtime's sample type, rotating sensor axes into the body frame.
    pub fn to_body(&self, mounting: &Mounting) -> ImuSample {
        mounting.to_body(self.t_ns, widen(self.acc_mps2), widen(self.gyro_rps))
    }

    /// Builds a wire sample from a runtime sample (f64 narrowed to f32, nearest).
    pub fn from_imu_sample(seq: u32, sample: &ImuSample, status: u32) -> Self {
        Self { seq, t_ns: sample.t_ns, acc_mps2: narrow(sample.acc_mps2), gyro_rps: narrow(sample.gyro_rps), status }
    }

    /// Bit-exact equality (NaN payloads compare by their bits, unlike `==`).
    pub fn bits_eq(&self, other: &Self) -> bool {
        self.seq == other.seq
            && self.t_ns == other.t_ns
            && self.status == other.status
            && floats_bits_eq(&self.acc_mps2, &other.acc_mps2)
            && floats_bits_eq(&self.gyro_rps, &other.gyro_rps)
    }
}

fn widen(v: [f32; 3]) -> [f64; 3] {
    [f64::from(v[0]), f64::from(v[1]), f64::from(v[2])]
}

#[allow(clippy::cast_possible_truncation)]
fn narrow(v: [f64; 3]) -> [f32; 3] {
    [v[0] as f32, v[1] as f32, v[2] as f32]
}

pub(crate) fn floats_bits_eq(a: &[f32; 3], b: &[f32; 3]) -> bool {
    a.iter().zip(b.iter()).all(|(x, y)| x.to_bits() == y.to_bits())
}

/// Counters every decoder keeps. They only grow (a decoder never resets them).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
pub struct WireStats {
    /// Bytes offered to the decoder.
    pub bytes_in: u64,
    /// Bytes of frames that passed their checksum and were consumed whole (delimiters and
    /// headers included), whether they carried a sample or not; for postcard also the zeros of
    /// empty frames (the leading delimiter, an idle line).
    pub bytes_framed: u64,
    /// Bytes discarded: garbage while hunting for a frame and the bytes of rejected frames.
    pub bytes_skipped: u64,
    /// Frames decoded into a [`WireSample`].
    pub frames_ok: u64,
    /// Frames whose CRC (postcard) or checksum (Xbus) did not match.
    pub checksum_errors: u64,
    /// Frames with a valid check value but content that does not decode (bad COBS, bad postcard,
    /// trailing bytes, Xbus data items that overrun or have the wrong size, required items missing).
    pub malformed: u64,
    /// Frames longer than the decoder's buffer (for Xbus: announced lengths too large).
    pub oversize: u64,
    /// Valid frames that carry no IMU sample (Xbus messages other than `MTData2`).
    pub other_messages: u64,
    /// Decoded samples whose sequence number did not follow the previous one by exactly 1.
    pub seq_gaps: u64,
    /// Estimated frames lost: the sum of forward jumps minus one over all gaps.
    pub seq_missing: u64,
    /// Decoded samples with a NaN or infinite reading (still returned, see [`WireSample::is_finite`]).
    pub non_finite: u64,
}

impl WireStats {
    /// All counters zero (a `const` [`Default`], for decoders in `static`s).
    pub const ZERO: Self = Self {
        bytes_in: 0,
        bytes_framed: 0,
        bytes_skipped: 0,
        frames_ok: 0,
        checksum_errors: 0,
        malformed: 0,
        oversize: 0,
        other_messages: 0,
        seq_gaps: 0,
        seq_missing: 0,
        non_finite: 0,
    };

    /// Frames rejected for any reason (checksum, malformed, oversize).
    pub fn frames_rejected(&self) -> u64 {
        self.checksum_errors + self.malformed + self.oversize
    }
}

/// Follows a 32-bit sequence number and counts gaps.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct SeqTracker {
    last: Option<u32>,
}

impl SeqTracker {
    pub(crate) const NEW: Self = Self { last: None };

    /// Records `seq`; updates the gap counters in `stats`.
    pub(crate) fn observe(&mut self, seq: u32, stats: &mut WireStats) {
        if let Some(prev) = self.last {
            let step = seq.wrapping_sub(prev);
            if step != 1 {
                stats.seq_gaps += 1;
                // A forward jump of less than half the range is a loss; anything else is a
                // restart or a reordering and adds no missing frames.
                if step > 1 && step < (1 << 31) {
                    stats.seq_missing += u64::from(step - 1);
                }
            }
        }
        self.last = Some(seq);
    }
}

/// Counts the output side of a decoded sample (frames, gaps, non-finite values).
pub(crate) fn account_sample(sample: &WireSample, tracker: &mut SeqTracker, stats: &mut WireStats) {
    stats.frames_ok += 1;
    tracker.observe(sample.seq, stats);
    if !sample.is_finite() {
        stats.non_finite += 1;
    }
}

/// An incremental decoder of one wire protocol.
///
/// Contract: after [`WireDecoder::push`] or [`WireDecoder::poll`] returns, the decoder always has
/// room for one more byte, so `push` never loses input. A single byte can complete more than one
/// frame (an Xbus false preamble can hide real frames that are found when it is rejected):
/// `push` returns the first, `poll` the rest. [`WireDecoder::feed`] does both.
pub trait WireDecoder {
    /// Takes one byte of the stream; returns a sample when a frame is complete.
    fn push(&mut self, byte: u8) -> Option<WireSample>;

    /// Returns a further sample already complete in the buffer, without new input.
    fn poll(&mut self) -> Option<WireSample>;

    /// Counters so far.
    fn stats(&self) -> &WireStats;

    /// Bytes held in the buffer as the start of a frame not yet complete.
    fn pending_len(&self) -> usize;

    /// Drops a partial frame (its bytes count as skipped), e.g. after a reconnect. Sequence and
    /// clock history are kept, so gaps across the reconnect are still counted.
    fn discard_partial(&mut self);

    /// Feeds a slice; the iterator yields every sample it completes. Bytes after the last sample
    /// returned are fed when the iterator is driven to its end (dropping it early leaves them
    /// unread; [`Feed::remaining`] tells how many).
    fn feed<'d, 'b>(&'d mut self, bytes: &'b [u8]) -> Feed<'d, 'b, Self>
    where
        Self: Sized,
    {
        Feed { decoder: self, bytes, pos: 0 }
    }
}

/// Iterator returned by [`WireDecoder::feed`].
#[derive(Debug)]
pub struct Feed<'d, 'b, D: WireDecoder> {
    decoder: &'d mut D,
    bytes: &'b [u8],
    pos: usize,
}

impl<D: WireDecoder> Feed<'_, '_, D> {
    /// Input bytes not yet given to the decoder.
    pub fn remaining(&self) -> usize {
        self.bytes.len().saturating_sub(self.pos)
    }
}

impl<D: WireDecoder> Iterator for Feed<'_, '_, D> {
    type Item = WireSample;

    fn next(&mut self) -> Option<WireSample> {
        if let Some(s) = self.decoder.poll() {
            return Some(s);
        }
        while let Some(&b) = self.bytes.get(self.pos) {
            self.pos += 1;
            if let Some(s) = self.decoder.push(b) {
                return Some(s);
            }
        }
        None
    }
}

/// Which wire protocol a stream uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Protocol {
    /// The project's COBS-framed postcard frame with CRC-16 ([`postcard_frame`]).
    Postcard,
    /// Xsens MTi Xbus `MTData2` ([`xbus`]).
    Xbus,
}

/// A protocol name that is not `postcard` or `xbus`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("unknown wire protocol (expected `postcard` or `xbus`)")]
pub struct UnknownProtocol;

impl core::str::FromStr for Protocol {
    type Err = UnknownProtocol;
    fn from_str(s: &str) -> Result<Self, UnknownProtocol> {
        match s {
            "postcard" => Ok(Self::Postcard),
            "xbus" => Ok(Self::Xbus),
            _ => Err(UnknownProtocol),
        }
    }
}

impl core::fmt::Display for Protocol {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(self.name())
    }
}

impl Protocol {
    /// Lower-case name as used on the command line.
    pub const fn name(self) -> &'static str {
        match self {
            Self::Postcard => "postcard",
            Self::Xbus => "xbus",
        }
    }

    /// A fresh decoder for this protocol.
    pub fn decoder(self) -> AnyDecoder {
        match self {
            Self::Postcard => AnyDecoder::Postcard(PostcardDecoder::new()),
            Self::Xbus => AnyDecoder::Xbus(XbusDecoder::new()),
        }
    }

    /// Largest encoded frame [`Protocol::encode`] writes, bytes.
    pub const fn max_frame_len(self) -> usize {
        match self {
            Self::Postcard => postcard_frame::FRAME_MAX_LEN,
            Self::Xbus => xbus::SAMPLE_FRAME_LEN,
        }
    }

    /// Encodes one sample as a complete frame into `out`; returns the frame length.
    ///
    /// - postcard: every field as is; `status` must fit in 16 bits.
    /// - Xbus: `PacketCounter = seq mod 2^16`, `SampleTimeFine = floor(t_ns / 100 us) mod 2^32`
    ///   (the time is quantised to the 10 kHz device clock), `StatusWord = status`.
    pub fn encode(self, sample: &WireSample, out: &mut [u8]) -> Result<usize, EncodeError> {
        match self {
            Self::Postcard => {
                let status = u16::try_from(sample.status).map_err(|_| EncodeError::ValueOutOfRange)?;
                let frame = PostcardImuFrame {
                    seq: sample.seq,
                    t_ns: sample.t_ns,
                    acc_mps2: sample.acc_mps2,
                    gyro_rps: sample.gyro_rps,
                    status,
                };
                postcard_frame::encode(&frame, out)
            }
            Self::Xbus => xbus::encode_mtdata2(&XbusMtData2::from_wire_sample(sample), out),
        }
    }
}

/// Either decoder, chosen at run time.
#[derive(Debug, Clone)]
#[allow(clippy::large_enum_variant)]
pub enum AnyDecoder {
    /// Postcard frames.
    Postcard(PostcardDecoder),
    /// Xbus `MTData2`.
    Xbus(XbusDecoder),
}

impl AnyDecoder {
    /// The protocol this decoder reads.
    pub fn protocol(&self) -> Protocol {
        match self {
            Self::Postcard(_) => Protocol::Postcard,
            Self::Xbus(_) => Protocol::Xbus,
        }
    }
}

impl WireDecoder for AnyDecoder {
    fn push(&mut self, byte: u8) -> Option<WireSample> {
        match self {
            Self::Postcard(d) => d.push(byte),
            Self::Xbus(d) => d.push(byte),
        }
    }
    fn poll(&mut self) -> Option<WireSample> {
        match self {
            Self::Postcard(d) => d.poll(),
            Self::Xbus(d) => d.poll(),
        }
    }
    fn stats(&self) -> &WireStats {
        match self {
            Self::Postcard(d) => d.stats(),
            Self::Xbus(d) => d.stats(),
        }
    }
    fn pending_len(&self) -> usize {
        match self {
            Self::Postcard(d) => d.pending_len(),
            Self::Xbus(d) => d.pending_len(),
        }
    }
    fn discard_partial(&mut self) {
        match self {
            Self::Postcard(d) => d.discard_partial(),
            Self::Xbus(d) => d.discard_partial(),
        }
    }
}

/// Encoding failures (only the caller's values or buffer can cause them).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum EncodeError {
    /// The output buffer is too small for the frame.
    #[error("output buffer too small for the frame")]
    BufferTooSmall,
    /// A value does not fit the protocol's field (postcard `status` above 16 bits, an Xbus
    /// message longer than 65535 bytes).
    #[error("value does not fit the wire field")]
    ValueOutOfRange,
}

/// Failures of [`WireReader::next_sample`].
#[derive(Debug, thiserror::Error)]
pub enum ReadError<E> {
    /// The byte source failed (for a serial port: a timeout or a disconnect; see the error kind).
    #[error("wire read failed: {0:?}")]
    Io(E),
    /// The byte source reported end of stream.
    #[error("wire stream ended")]
    Eof,
}

/// Bytes read from the source at a time.
pub const READ_CHUNK: usize = 64;

/// Pulls bytes from an [`embedded_io::Read`] and decodes them with a [`WireDecoder`].
///
/// Bytes already read but not yet decoded survive an error return, so a caller can retry after a
/// timeout without losing data.
#[derive(Debug)]
pub struct WireReader<R, D> {
    reader: R,
    decoder: D,
    buf: [u8; READ_CHUNK],
    pos: usize,
    end: usize,
}

impl<R: embedded_io::Read, D: WireDecoder> WireReader<R, D> {
    /// Wraps a byte source and a decoder.
    pub fn new(reader: R, decoder: D) -> Self {
        Self { reader, decoder, buf: [0; READ_CHUNK], pos: 0, end: 0 }
    }

    /// Blocks until the next sample is decoded or the source fails.
    pub fn next_sample(&mut self) -> Result<WireSample, ReadError<R::Error>> {
        loop {
            if let Some(s) = self.try_buffered() {
                return Ok(s);
            }
            self.fill()?;
        }
    }

    /// Decodes from bytes already read, without calling the source.
    pub fn try_buffered(&mut self) -> Option<WireSample> {
        if let Some(s) = self.decoder.poll() {
            return Some(s);
        }
        while self.pos < self.end {
            let Some(&b) = self.buf.get(self.pos) else { break };
            self.pos += 1;
            if let Some(s) = self.decoder.push(b) {
                return Some(s);
            }
        }
        None
    }

    /// Reads one chunk from the source (blocking as the source does). Returns the bytes read.
    /// Only call it when [`WireReader::try_buffered`] returned `None`.
    pub fn fill(&mut self) -> Result<usize, ReadError<R::Error>> {
        if self.pos < self.end {
            return Ok(0);
        }
        let n = self.reader.read(&mut self.buf).map_err(ReadError::Io)?;
        if n == 0 {
            return Err(ReadError::Eof);
        }
        self.pos = 0;
        self.end = n.min(READ_CHUNK);
        Ok(self.end)
    }

    /// Counters of the decoder.
    pub fn stats(&self) -> &WireStats {
        self.decoder.stats()
    }

    /// The decoder.
    pub fn decoder(&self) -> &D {
        &self.decoder
    }

    /// The decoder, mutable (e.g. to [`WireDecoder::discard_partial`] after a reconnect).
    pub fn decoder_mut(&mut self) -> &mut D {
        &mut self.decoder
    }

    /// The byte source (e.g. to change a serial port's settings, or swap in a reopened one).
    pub fn reader_mut(&mut self) -> &mut R {
        &mut self.reader
    }

    /// Bytes read from the source but not yet offered to the decoder.
    pub fn unread_len(&self) -> usize {
        self.end.saturating_sub(self.pos)
    }

    /// Splits into source and decoder. Bytes read but not yet offered to the decoder
    /// ([`WireReader::unread_len`]) are dropped; they never reached the decoder, so its counters
    /// do not include them.
    pub fn into_parts(self) -> (R, D) {
        (self.reader, self.decoder)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    // Both decoders can live in a `static` on a microcontroller: their constructors are `const`.
    static POSTCARD: PostcardDecoder = PostcardDecoder::new();
    static XBUS: XbusDecoder = XbusDecoder::new();

    #[test]
    fn const_decoders_start_empty() {
        assert_eq!(*POSTCARD.stats(), WireStats::default());
        assert_eq!(XBUS.pending_len(), 0);
        assert_eq!(WireStats::ZERO, WireStats::default());
    }

    #[test]
    fn seq_tracker_counts_forward_gaps_and_restarts() {
        let mut st = WireStats::ZERO;
        let mut t = SeqTracker::NEW;
        for s in [5u32, 6, 9, 10, 2, 3, u32::MAX, 0] {
            t.observe(s, &mut st);
        }
        // 6 -> 9 loses 2; 10 -> 2 and 3 -> MAX are backward jumps (gaps without loss);
        // MAX -> 0 is the wrap (no gap).
        assert_eq!((st.seq_gaps, st.seq_missing), (3, 2));
    }
}
