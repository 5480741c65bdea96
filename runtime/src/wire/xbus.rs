//! Xsens MTi Xbus messages, `MTData2` (MID 0x36) decoded into IMU samples.
//!
//! Message layout (all multi-byte fields big-endian):
//!
//! ```text
//! 0xFA  BID=0xFF  MID  LEN  [LEN_HI LEN_LO if LEN == 0xFF]  DATA[len]  CS
//! ```
//!
//! The checksum byte makes the low byte of the sum of every byte from BID to CS zero (the
//! preamble is not summed). `MTData2` data is a list of items `DataID u16 | size u8 | payload`;
//! the decoder reads:
//!
//! | DataID | item | payload |
//! |---|---|---|
//! | 0x1020 | PacketCounter | u16 |
//! | 0x1060 | SampleTimeFine | u32, 10 kHz ticks of the device clock |
//! | 0x4020 | Acceleration | 3 x f32, m/s^2, sensor axes |
//! | 0x8020 | RateOfTurn | 3 x f32, rad/s, sensor axes |
//! | 0xE020 | StatusWord | u32 |
//!
//! and skips every other item by its size. SampleTimeFine, Acceleration and RateOfTurn are
//! required for a sample; PacketCounter and StatusWord are optional.
//!
//! Resynchronisation: the decoder hunts for `0xFA 0xFF`; a candidate whose announced length
//! exceeds the buffer, whose checksum fails, or whose `MTData2` content does not parse is a false
//! preamble: the decoder drops that one byte and hunts again from the next, so real messages
//! inside the rejected bytes are still found. A valid message with another MID is consumed whole
//! and counted in [`WireStats::other_messages`].

use super::{account_sample, EncodeError, SeqTracker, WireDecoder, WireSample, WireStats};

/// First byte of every message (not covered by the checksum).
pub const PREAMBLE: u8 = 0xFA;
/// Bus identifier of messages from the device ("master").
pub const BID_MASTER: u8 = 0xFF;
/// Message identifier of `MTData2`.
pub const MID_MTDATA2: u8 = 0x36;
/// LEN value announcing a two-byte extended length.
pub const LEN_EXTENDED: u8 = 0xFF;

/// DataID of PacketCounter (u16).
pub const ID_PACKET_COUNTER: u16 = 0x1020;
/// DataID of SampleTimeFine (u32, 10 kHz ticks).
pub const ID_SAMPLE_TIME_FINE: u16 = 0x1060;
/// DataID of Acceleration (3 x f32, m/s^2).
pub const ID_ACCELERATION: u16 = 0x4020;
/// DataID of RateOfTurn (3 x f32, rad/s).
pub const ID_RATE_OF_TURN: u16 = 0x8020;
/// DataID of StatusWord (u32).
pub const ID_STATUS_WORD: u16 = 0xE020;

/// Duration of one SampleTimeFine tick: 100 us.
pub const TICK_NS: i64 = 100_000;

/// Data bytes of the `MTData2` message [`encode_mtdata2`] writes (five items).
pub const SAMPLE_DATA_LEN: usize = (3 + 2) + (3 + 4) + (3 + 12) + (3 + 12) + (3 + 4);
/// Bytes of that whole message on the wire: 4 header bytes, data, checksum.
pub const SAMPLE_FRAME_LEN: usize = 4 + SAMPLE_DATA_LEN + 1;

/// Default decoder buffer: the longest message it accepts, header and checksum included.
pub const DEFAULT_FRAME_CAP: usize = 512;

/// The items of one `MTData2` message that this project uses.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct XbusMtData2 {
    /// PacketCounter (wraps at 2^16).
    pub packet_counter: Option<u16>,
    /// SampleTimeFine, 10 kHz ticks (wraps at 2^32, about every 4.97 days).
    pub sample_time_fine: Option<u32>,
    /// Acceleration, sensor axes, m/s^2.
    pub acc_mps2: Option<[f32; 3]>,
    /// RateOfTurn, sensor axes, rad/s.
    pub gyro_rps: Option<[f32; 3]>,
    /// StatusWord.
    pub status: Option<u32>,
}

impl XbusMtData2 {
    /// The items an IMU sample maps to (see [`super::Protocol::encode`] for the mapping).
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    pub fn from_wire_sample(s: &WireSample) -> Self {
        let ticks = s.t_ns.div_euclid(TICK_NS).rem_euclid(1 << 32) as u32;
        Self {
            packet_counter: Some(s.seq as u16),
            sample_time_fine: Some(ticks),
            acc_mps2: Some(s.acc_mps2),
            gyro_rps: Some(s.gyro_rps),
            status: Some(s.status),
        }
    }
}

/// Why `MTData2` data did not parse.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum MtData2Error {
    /// Fewer than 3 bytes left for an item header.
    #[error("truncated data item header")]
    TruncatedHeader,
    /// An item's size runs past the end of the data.
    #[error("data item 0x{0:04X} runs past the end of the message")]
    ItemOverrun(u16),
    /// A known item with a size other than its type's.
    #[error("data item 0x{0:04X} has the wrong size")]
    WrongSize(u16),
    /// SampleTimeFine, Acceleration or RateOfTurn is absent.
    #[error("required data item 0x{0:04X} missing")]
    Missing(u16),
}

fn be_f32x3(p: &[u8]) -> Option<[f32; 3]> {
    let a = p.get(0..4)?;
    let b = p.get(4..8)?;
    let c = p.get(8..12)?;
    Some([
        f32::from_be_bytes([a[0], a[1], a[2], a[3]]),
        f32::from_be_bytes([b[0], b[1], b[2], b[3]]),
        f32::from_be_bytes([c[0], c[1], c[2], c[3]]),
    ])
}

/// Parses the data of an `MTData2` message. Unknown items are skipped by their size.
pub fn parse_mtdata2(data: &[u8]) -> Result<XbusMtData2, MtData2Error> {
    let mut out = XbusMtData2::default();
    let mut rest = data;
    while !rest.is_empty() {
        let Some((&[id_hi, id_lo, size], tail)) = rest.split_first_chunk::<3>() else {
            return Err(MtData2Error::TruncatedHeader);
        };
        let id = u16::from_be_bytes([id_hi, id_lo]);
        let size = usize::from(size);
        let payload = tail.get(..size).ok_or(MtData2Error::ItemOverrun(id))?;
        rest = &tail[size..];
        let wrong = MtData2Error::WrongSize(id);
        match id {
            ID_PACKET_COUNTER => {
                let b: [u8; 2] = payload.try_into().map_err(|_| wrong)?;
                out.packet_counter = Some(u16::from_be_bytes(b));
            }
            ID_SAMPLE_TIME_FINE => {
                let b: [u8; 4] = payload.try_into().map_err(|_| wrong)?;
                out.sample_time_fine = Some(u32::from_be_bytes(b));
            }
            ID_ACCELERATION => {
                if size != 12 {
                    return Err(wrong);
                }
                out.acc_mps2 = be_f32x3(payload);
            }
            ID_RATE_OF_TURN => {
                if size != 12 {
                    return Err(wrong);
                }
                out.gyro_rps = be_f32x3(payload);
            }
            ID_STATUS_WORD => {
                let b: [u8; 4] = payload.try_into().map_err(|_| wrong)?;
                out.status = Some(u32::from_be_bytes(b));
            }
            _ => {}
        }
    }
    if out.sample_time_fine.is_none() {
        return Err(MtData2Error::Missing(ID_SAMPLE_TIME_FINE));
    }
    if out.acc_mps2.is_none() {
        return Err(MtData2Error::Missing(ID_ACCELERATION));
    }
    if out.gyro_rps.is_none() {
        return Err(MtData2Error::Missing(ID_RATE_OF_TURN));
    }
    Ok(out)
}

/// Checksum byte for a message: makes the low byte of sum(BID..=CS) zero.
pub fn checksum(bid_to_data: &[u8]) -> u8 {
    let sum = bid_to_data.iter().fold(0u8, |acc, &b| acc.wrapping_add(b));
    0u8.wrapping_sub(sum)
}

/// Encodes an arbitrary message from the device (BID 0xFF) with `mid` and `data`, choosing the
/// extended length form when `data` has 255 bytes or more. Returns the message length.
pub fn encode_message(mid: u8, data: &[u8], out: &mut [u8]) -> Result<usize, EncodeError> {
    let (header_len, len_bytes): (usize, [u8; 3]) = if data.len() < usize::from(LEN_EXTENDED) {
        #[allow(clippy::cast_possible_truncation)]
        (4, [data.len() as u8, 0, 0])
    } else {
        let l = u16::try_from(data.len()).map_err(|_| EncodeError::ValueOutOfRange)?;
        let [hi, lo] = l.to_be_bytes();
        (6, [LEN_EXTENDED, hi, lo])
    };
    let total = header_len + data.len() + 1;
    let msg = out.get_mut(..total).ok_or(EncodeError::BufferTooSmall)?;
    msg[0] = PREAMBLE;
    msg[1] = BID_MASTER;
    msg[2] = mid;
    msg[3..header_len].copy_from_slice(&len_bytes[..header_len - 3]);
    msg[header_len..header_len + data.len()].copy_from_slice(data);
    msg[total - 1] = checksum(&msg[1..total - 1]);
    Ok(total)
}

/// Writes one data item; returns the bytes written.
fn put_item(out: &mut [u8], id: u16, payload: &[u8]) -> Option<usize> {
    let n = 3 + payload.len();
    let dst = out.get_mut(..n)?;
    dst[..2].copy_from_slice(&id.to_be_bytes());
    dst[2] = u8::try_from(payload.len()).ok()?;
    dst[3..].copy_from_slice(payload);
    Some(n)
}

fn f32x3_be(v: [f32; 3]) -> [u8; 12] {
    let mut b = [0u8; 12];
    for (chunk, x) in b.chunks_exact_mut(4).zip(v) {
        chunk.copy_from_slice(&x.to_be_bytes());
    }
    b
}

/// Encodes an `MTData2` message with the present items, in the table's order. Returns the
/// message length (at most [`SAMPLE_FRAME_LEN`]).
pub fn encode_mtdata2(d: &XbusMtData2, out: &mut [u8]) -> Result<usize, EncodeError> {
    let mut data = [0u8; SAMPLE_DATA_LEN];
    let mut n = 0usize;
    let full = EncodeError::BufferTooSmall;
    if let Some(c) = d.packet_counter {
        n += put_item(&mut data[n..], ID_PACKET_COUNTER, &c.to_be_bytes()).ok_or(full)?;
    }
    if let Some(t) = d.sample_time_fine {
        n += put_item(&mut data[n..], ID_SAMPLE_TIME_FINE, &t.to_be_bytes()).ok_or(full)?;
    }
    if let Some(a) = d.acc_mps2 {
        n += put_item(&mut data[n..], ID_ACCELERATION, &f32x3_be(a)).ok_or(full)?;
    }
    if let Some(g) = d.gyro_rps {
        n += put_item(&mut data[n..], ID_RATE_OF_TURN, &f32x3_be(g)).ok_or(full)?;
    }
    if let Some(s) = d.status {
        n += put_item(&mut data[n..], ID_STATUS_WORD, &s.to_be_bytes()).ok_or(full)?;
    }
    encode_message(MID_MTDATA2, &data[..n], out)
}

/// Unwraps the 32-bit SampleTimeFine and the 16-bit PacketCounter into monotonic values.
///
/// Steps between consecutive samples are read as signed (a forward step below half the range is
/// time moving on, including across a wrap; a larger one is a backward jump such as a device
/// restart), so a wrap never produces a jump of 4.97 days and a restart shows up as time going
/// back rather than far forward.
#[derive(Debug, Clone, Copy, Default)]
struct Unwrapper {
    last_ticks: Option<u32>,
    ticks: i64,
    last_counter: Option<u16>,
    counter: u32,
    /// Samples decoded, used as `seq` when the device sends no PacketCounter.
    count: u32,
}

impl Unwrapper {
    const NEW: Self = Self { last_ticks: None, ticks: 0, last_counter: None, counter: 0, count: 0 };

    #[allow(clippy::cast_possible_wrap)]
    fn time_ns(&mut self, raw: u32) -> i64 {
        self.ticks = match self.last_ticks {
            None => i64::from(raw),
            Some(prev) => self.ticks.saturating_add(i64::from(raw.wrapping_sub(prev) as i32)),
        };
        self.last_ticks = Some(raw);
        self.ticks.saturating_mul(TICK_NS)
    }

    #[allow(clippy::cast_possible_wrap, clippy::cast_sign_loss)]
    fn seq(&mut self, raw: Option<u16>) -> u32 {
        self.count = self.count.wrapping_add(1);
        let Some(raw) = raw else { return self.count.wrapping_sub(1) };
        self.counter = match self.last_counter {
            None => u32::from(raw),
            Some(prev) => self.counter.wrapping_add(i32::from(raw.wrapping_sub(prev) as i16) as u32),
        };
        self.last_counter = Some(raw);
        self.counter
    }
}

/// Incremental decoder of Xbus `MTData2` messages from a byte stream.
///
/// `FRAME_CAP` is the longest message accepted (header and checksum included); longer announced
/// lengths are treated as false preambles and counted as oversize.
#[derive(Debug, Clone)]
pub struct XbusDecoder<const FRAME_CAP: usize = DEFAULT_FRAME_CAP> {
    buf: [u8; FRAME_CAP],
    len: usize,
    stats: WireStats,
    seq: SeqTracker,
    clock: Unwrapper,
}

impl<const FRAME_CAP: usize> Default for XbusDecoder<FRAME_CAP> {
    fn default() -> Self {
        Self::new()
    }
}

/// Outcome of examining the bytes at the front of the buffer.
enum Front {
    /// Need more bytes.
    Incomplete,
    /// Drop this many bytes as skipped and look again.
    Skip(usize),
    /// A valid message of this length that carries no sample: consume it.
    Other(usize),
    /// A valid `MTData2` message of this length.
    Sample(usize, XbusMtData2),
}

impl<const FRAME_CAP: usize> XbusDecoder<FRAME_CAP> {
    /// An empty decoder.
    pub const fn new() -> Self {
        Self { buf: [0; FRAME_CAP], len: 0, stats: WireStats::ZERO, seq: SeqTracker::NEW, clock: Unwrapper::NEW }
    }

    fn drop_front(&mut self, n: usize) {
        let n = n.min(self.len);
        self.buf.copy_within(n..self.len, 0);
        self.len -= n;
    }

    fn examine(&mut self) -> Front {
        let b = &self.buf[..self.len];
        let Some(&first) = b.first() else { return Front::Incomplete };
        if first != PREAMBLE {
            let k = b.iter().position(|&x| x == PREAMBLE).unwrap_or(b.len());
            return Front::Skip(k);
        }
        let Some(&bid) = b.get(1) else { return Front::Incomplete };
        if bid != BID_MASTER {
            return Front::Skip(1);
        }
        let (Some(&mid), Some(&len)) = (b.get(2), b.get(3)) else { return Front::Incomplete };
        let (header_len, data_len) = if len == LEN_EXTENDED {
            let (Some(&hi), Some(&lo)) = (b.get(4), b.get(5)) else { return Front::Incomplete };
            (6, usize::from(u16::from_be_bytes([hi, lo])))
        } else {
            (4, usize::from(len))
        };
        let total = header_len + data_len + 1;
        if total > FRAME_CAP {
            self.stats.oversize += 1;
            return Front::Skip(1);
        }
        let Some(msg) = b.get(..total) else { return Front::Incomplete };
        let sum = msg[1..].iter().fold(0u8, |acc, &x| acc.wrapping_add(x));
        if sum != 0 {
            self.stats.checksum_errors += 1;
            return Front::Skip(1);
        }
        if mid != MID_MTDATA2 {
            return Front::Other(total);
        }
        match parse_mtdata2(&msg[header_len..total - 1]) {
            Ok(d) => Front::Sample(total, d),
            Err(_) => {
                self.stats.malformed += 1;
                Front::Skip(1)
            }
        }
    }

    fn make_sample(&mut self, d: &XbusMtData2) -> WireSample {
        WireSample {
            seq: self.clock.seq(d.packet_counter),
            t_ns: self.clock.time_ns(d.sample_time_fine.unwrap_or(0)),
            acc_mps2: d.acc_mps2.unwrap_or([f32::NAN; 3]),
            gyro_rps: d.gyro_rps.unwrap_or([f32::NAN; 3]),
            status: d.status.unwrap_or(0),
        }
    }
}

impl<const FRAME_CAP: usize> WireDecoder for XbusDecoder<FRAME_CAP> {
    fn push(&mut self, byte: u8) -> Option<WireSample> {
        self.stats.bytes_in += 1;
        if self.len >= FRAME_CAP {
            // Unreachable while the decoder is polled after every push (see the trait contract);
            // kept so that a misuse loses one byte, counted, rather than panicking.
            self.stats.bytes_skipped += 1;
            self.drop_front(1);
        }
        if let Some(slot) = self.buf.get_mut(self.len) {
            *slot = byte;
            self.len += 1;
        } else {
            self.stats.bytes_skipped += 1;
        }
        self.poll()
    }

    fn poll(&mut self) -> Option<WireSample> {
        loop {
            match self.examine() {
                Front::Incomplete => return None,
                Front::Skip(n) => {
                    self.stats.bytes_skipped += n as u64;
                    self.drop_front(n);
                }
                Front::Other(n) => {
                    self.stats.other_messages += 1;
                    self.stats.bytes_framed += n as u64;
                    self.drop_front(n);
                }
                Front::Sample(n, d) => {
                    self.stats.bytes_framed += n as u64;
                    self.drop_front(n);
                    let sample = self.make_sample(&d);
                    account_sample(&sample, &mut self.seq, &mut self.stats);
                    return Some(sample);
                }
            }
        }
    }

    fn stats(&self) -> &WireStats {
        &self.stats
    }

    fn pending_len(&self) -> usize {
        self.len
    }

    fn discard_partial(&mut self) {
        self.stats.bytes_skipped += self.len as u64;
        self.len = 0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn well_known_command_checksums() {
        // GoToConfig and GoToMeasurement as printed in the MT low-level protocol documentation.
        let mut out = [0u8; 8];
        assert_eq!(encode_message(0x30, &[], &mut out), Ok(5));
        assert_eq!(out[..5], [0xFA, 0xFF, 0x30, 0x00, 0xD1]);
        assert_eq!(encode_message(0x10, &[], &mut out), Ok(5));
        assert_eq!(out[..5], [0xFA, 0xFF, 0x10, 0x00, 0xF1]);
    }

    #[test]
    fn time_unwraps_across_the_32_bit_wrap() {
        let mut u = Unwrapper::default();
        let start = u32::MAX - 99;
        assert_eq!(u.time_ns(start), i64::from(start) * TICK_NS);
        // 100 ticks later the raw counter has wrapped to 0.
        assert_eq!(u.time_ns(0), (i64::from(u32::MAX) + 1) * TICK_NS);
        assert_eq!(u.time_ns(50), (i64::from(u32::MAX) + 51) * TICK_NS);
        // A backward jump (device restart) goes back, not 4.97 days forward.
        assert_eq!(u.time_ns(40), (i64::from(u32::MAX) + 41) * TICK_NS);
        // A device restarted after more than 2^31 ticks (59.7 h) is read forward instead: after
        // 70 h, by the 49.3 h left to the wrap. The pipeline then takes it as a gap (the filter
        // restarts from its own state and the stream goes on), not as a clock jump.
        let mut w = Unwrapper::default();
        let after_70_h = 70 * 3600 * 10_000u32;
        let t = w.time_ns(after_70_h);
        let forward_ns = w.time_ns(0) - t;
        assert_eq!(forward_ns, i64::from(u32::MAX - after_70_h + 1) * TICK_NS);
        assert!((forward_ns as f64 / 3.6e12 - 49.3).abs() < 0.1, "{forward_ns} ns");
    }

    #[test]
    fn counter_unwraps_across_the_16_bit_wrap() {
        let mut u = Unwrapper::default();
        assert_eq!(u.seq(Some(65534)), 65534);
        assert_eq!(u.seq(Some(65535)), 65535);
        assert_eq!(u.seq(Some(0)), 65536);
        assert_eq!(u.seq(Some(3)), 65539);
        let mut v = Unwrapper::default();
        assert_eq!(v.seq(None), 0);
        assert_eq!(v.seq(None), 1);
    }

    #[test]
    fn sample_frame_length_matches_encoder() {
        let mut out = [0u8; 128];
        let s = WireSample { seq: 7, t_ns: 5_000_000, ..WireSample::default() };
        let n = encode_mtdata2(&XbusMtData2::from_wire_sample(&s), &mut out);
        assert_eq!(n, Ok(SAMPLE_FRAME_LEN));
        assert_eq!(SAMPLE_FRAME_LEN, 54);
    }
}
