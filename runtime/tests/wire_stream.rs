//! Stream behaviour of both decoders: frames split at every byte boundary, garbage between
//! frames, bit flips, NaN payloads, sequence gaps, clock wrap, oversize and malformed frames,
//! and the `embedded_io::Read` front end.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use mosaic_runtime::wire::{
    check, postcard_frame, xbus, AnyDecoder, PostcardDecoder, Protocol, ReadError, WireDecoder, WireReader, WireSample,
    WireStats, XbusDecoder,
};
use rand::{rngs::StdRng, Rng, SeedableRng};

const PROTOCOLS: [Protocol; 2] = [Protocol::Postcard, Protocol::Xbus];

/// A plausible 200 Hz sample `i` (values vary so that every frame differs).
fn sample(i: u32) -> WireSample {
    let x = i as f32;
    WireSample {
        seq: i,
        t_ns: 1_000_000_000 + i64::from(i) * 5_000_000,
        acc_mps2: [0.01 * x, -0.02 * x, 9.81 + 0.001 * x],
        gyro_rps: [0.5 - 0.001 * x, 0.25, -0.003 * x],
        status: i % 4,
    }
}

/// What a decoder that has seen the stream from its start reports for `s`.
fn expected(protocol: Protocol, s: &WireSample, first: &WireSample) -> WireSample {
    match protocol {
        Protocol::Postcard => *s,
        Protocol::Xbus => {
            // Counter and clock start at the first message's raw values and unwrap from there.
            let f = check::as_fresh_decode(protocol, first);
            WireSample { seq: f.seq + (s.seq - first.seq), t_ns: f.t_ns + (s.t_ns - first.t_ns), ..*s }
        }
    }
}

fn encode(protocol: Protocol, s: &WireSample) -> Vec<u8> {
    let mut out = [0u8; 64];
    let n = protocol.encode(s, &mut out).unwrap();
    out[..n].to_vec()
}

fn decode_all(protocol: Protocol, bytes: &[u8]) -> (Vec<WireSample>, WireStats) {
    let mut d = protocol.decoder();
    let got: Vec<_> = d.feed(bytes).collect();
    (got, *d.stats())
}

#[test]
fn wire_frames_split_at_every_byte_boundary() {
    for p in PROTOCOLS {
        let frames: Vec<Vec<u8>> = (0..3).map(|i| encode(p, &sample(i))).collect();
        let stream: Vec<u8> = frames.concat();
        let want: Vec<_> = (0..3).map(|i| expected(p, &sample(i), &sample(0))).collect();
        let (whole, whole_stats) = decode_all(p, &stream);
        assert_eq!(whole, want, "{p}: whole stream");
        // Two pieces at every cut, and three pieces at every pair of cuts.
        for i in 0..=stream.len() {
            for j in i..=stream.len() {
                let mut d = p.decoder();
                let mut got: Vec<_> = d.feed(&stream[..i]).collect();
                got.extend(d.feed(&stream[i..j]));
                got.extend(d.feed(&stream[j..]));
                assert_eq!(got, want, "{p}: cuts at {i} and {j}");
                assert_eq!(*d.stats(), whole_stats, "{p}: counters with cuts at {i} and {j}");
            }
        }
    }
}

/// Garbage of random length; `biased` puts the framing bytes (0x00, 0xFA, 0xFF, 0x36) in 40% of
/// the positions, which makes false Xbus headers about 650 times more frequent than uniform noise.
fn garbage(rng: &mut StdRng, max_len: usize, biased: bool) -> Vec<u8> {
    let n = rng.gen_range(0..=max_len);
    (0..n)
        .map(|_| match (biased, rng.gen_range(0..10)) {
            (true, 0) => 0x00,
            (true, 1) => xbus::PREAMBLE,
            (true, 2) => xbus::BID_MASTER,
            (true, 3) => xbus::MID_MTDATA2,
            _ => rng.gen(),
        })
        .collect()
}

/// Asserts two sample lists are equal, reporting the first difference compactly.
fn assert_same(got: &[WireSample], want: &[WireSample], what: &str) {
    if let Some(i) = (0..got.len().min(want.len())).find(|&i| got[i] != want[i]) {
        panic!("{what}: sample {i} differs: got {:?}, want {:?}", got[i], want[i]);
    }
    assert_eq!(got.len(), want.len(), "{what}: sample count");
}

/// True when `sub` is `full` with some elements left out (order kept).
fn is_subsequence(sub: &[WireSample], full: &[WireSample]) -> bool {
    let mut it = full.iter();
    sub.iter().all(|s| it.any(|f| f == s))
}

fn stream_with_garbage(p: Protocol, n: u32, seed: u64, biased: bool) -> Vec<u8> {
    let mut rng = StdRng::seed_from_u64(seed);
    let mut stream = garbage(&mut rng, 300, biased);
    for i in 0..n {
        stream.extend(encode(p, &sample(i)));
        stream.extend(garbage(&mut rng, 60, biased));
    }
    stream
}

#[test]
fn wire_random_garbage_between_frames_loses_no_good_frame() {
    // Uniform noise between frames: every good frame comes out, in order, and nothing else.
    for p in PROTOCOLS {
        let n = 2000;
        let stream = stream_with_garbage(p, n, 0x5EED_0001, false);
        let (got, stats) = decode_all(p, &stream);
        let want: Vec<_> = (0..n).map(|i| expected(p, &sample(i), &sample(0))).collect();
        assert_same(&got, &want, &format!("{p} {stats:?}"));
        assert_eq!(stats.seq_gaps, 0);
        assert!(stats.bytes_skipped > 0, "{p}: the garbage was noticed: {stats:?}");
        if p == Protocol::Postcard {
            // Noise before a frame's leading delimiter forms a (rejected) frame of its own.
            assert!(stats.frames_rejected() > 0, "{p}: {stats:?}");
        }
        check::check_postcard(&stream[..4000]).unwrap();
        check::check_xbus(&stream[..4000]).unwrap();
    }
}

#[test]
fn wire_adversarial_garbage_between_frames() {
    let n = 2000;
    // Postcard: the leading delimiter of each frame ends any noise, so nothing is lost.
    let p = Protocol::Postcard;
    let stream = stream_with_garbage(p, n, 0x5EED_0002, true);
    let (got, stats) = decode_all(p, &stream);
    let want: Vec<_> = (0..n).map(sample).collect();
    assert_same(&got, &want, &format!("{p} {stats:?}"));
    // Xbus: its 8-bit checksum lets about 1 in 256 false headers through. A false header with a
    // valid checksum is taken as a message from the device and swallows whatever real messages it
    // covers (at most FRAME_CAP / 54 = 9 of them). Check that this is the only loss, that the loss
    // shows up as a sequence gap, and that no wrong sample ever comes out.
    let p = Protocol::Xbus;
    let mut stream = stream_with_garbage(p, n, 0x5EED_0002, true);
    // Zeros at the end complete any false header still waiting for its announced length (real
    // frames behind it are held, not lost, until then).
    stream.extend([0u8; xbus::DEFAULT_FRAME_CAP]);
    let (got, stats) = decode_all(p, &stream);
    let want: Vec<_> = (0..n).map(|i| expected(p, &sample(i), &sample(0))).collect();
    assert!(is_subsequence(&got, &want), "{p}: a sample that was never sent came out");
    let lost = want.len() - got.len();
    let false_accepts = stats.other_messages + stats.frames_ok - got.len() as u64;
    assert!(lost as u64 <= 9 * (false_accepts + stats.malformed), "{p}: lost {lost}, {stats:?}");
    assert!(lost * 100 <= want.len(), "{p}: lost {lost} of {}, {stats:?}", want.len());
    eprintln!("xbus, adversarial garbage: lost {lost} of {n} frames; {stats:?}");
    // Frames lost before the first decoded one cannot show up as a gap.
    let leading = u64::from(got[0].seq - want[0].seq);
    assert_eq!(stats.seq_missing + leading, lost as u64, "{p}: every loss shows as missing sequence numbers");
}

#[test]
fn wire_false_xbus_preamble_hiding_real_frames() {
    // A false header announcing 200 data bytes swallows the next three real messages; when its
    // checksum fails the decoder steps one byte past it and finds all three.
    let mut stream = vec![0xFA, 0xFF, 0x36, 200];
    for i in 0..6 {
        stream.extend(encode(Protocol::Xbus, &sample(i)));
    }
    let mut d = XbusDecoder::<512>::new();
    let got: Vec<_> = d.feed(&stream).collect();
    assert_eq!(got.len(), 6);
    assert_eq!(d.stats().checksum_errors, 1);
    assert_eq!(d.stats().bytes_skipped, 4);
    // The same, byte at a time with push and poll: the byte that completes the false frame
    // releases several real samples at once.
    let mut d = XbusDecoder::<512>::new();
    let mut n = 0;
    let mut burst = 0;
    for &b in &stream {
        let mut k = 0;
        let mut next = d.push(b);
        while next.is_some() {
            k += 1;
            next = d.poll();
        }
        n += k;
        burst = burst.max(k);
    }
    assert_eq!(n, 6);
    assert!(burst >= 2, "expected several samples released by one byte, got at most {burst}");
}

#[test]
fn wire_bit_flips_reject_only_the_damaged_frames() {
    for p in PROTOCOLS {
        let mut rng = StdRng::seed_from_u64(0xB17F_11B5);
        let n = 3000u32;
        let mut stream = Vec::new();
        let mut intact = Vec::new();
        let mut detectable = 0u64;
        for i in 0..n {
            let mut f = encode(p, &sample(i));
            if rng.gen_bool(0.3) {
                let at = rng.gen_range(0..f.len());
                f[at] ^= 1 << rng.gen_range(0..8);
                // Postcard: a flip anywhere, delimiters included, spoils this frame only (a lost
                // delimiter joins a stray byte to the frame; the neighbour's delimiter still
                // separates the next one). Xbus: a flip in the preamble or BID hides the message
                // (its bytes are skipped, not counted as a rejection); anywhere else the
                // checksum or the length check rejects it.
                if p == Protocol::Postcard || at >= 2 {
                    detectable += 1;
                }
            } else {
                intact.push(i);
            }
            stream.extend(f);
        }
        let (got, stats) = decode_all(p, &stream);
        let first = sample(0);
        // Samples other than those expected would be silent corruption.
        let want: Vec<_> = intact.iter().map(|&i| expected(p, &sample(i), &first)).collect();
        assert_same(&got, &want, &format!("{p}"));
        assert!(stats.frames_rejected() >= detectable, "{p}: {detectable} damaged frames, {stats:?}");
        assert_eq!(stats.seq_gaps as usize, count_gaps(&intact), "{p}");
    }
}

fn count_gaps(seqs: &[u32]) -> usize {
    seqs.windows(2).filter(|w| w[1] != w[0] + 1).count()
}

#[test]
fn wire_nan_payloads_are_decoded_and_flagged() {
    for p in PROTOCOLS {
        let mut bad = sample(1);
        bad.acc_mps2[1] = f32::NAN;
        let mut inf = sample(2);
        inf.gyro_rps[2] = f32::NEG_INFINITY;
        let mut stream = encode(p, &sample(0));
        stream.extend(encode(p, &bad));
        stream.extend(encode(p, &inf));
        let (got, stats) = decode_all(p, &stream);
        assert_eq!(got.len(), 3);
        assert_eq!(stats.non_finite, 2);
        assert!(got[0].is_finite() && !got[1].is_finite() && !got[2].is_finite());
        assert_eq!(got[1].acc_mps2[1].to_bits(), f32::NAN.to_bits());
        // The runtime sample keeps the NaN, so the pipeline's finiteness check rejects it.
        assert!(got[0].to_imu_sample().is_finite());
        assert!(!got[1].to_imu_sample().is_finite());
        assert!(!got[2].to_imu_sample().is_finite());
    }
}

#[test]
fn wire_sequence_gaps_are_counted() {
    for p in PROTOCOLS {
        let keep = |i: &u32| !(5..7).contains(i) && *i != 10;
        let stream: Vec<u8> = (0..20).filter(keep).flat_map(|i| encode(p, &sample(i))).collect();
        let (got, stats) = decode_all(p, &stream);
        assert_eq!(got.len(), 17);
        assert_eq!((stats.seq_gaps, stats.seq_missing), (2, 3), "{p}");
    }
}

#[test]
fn wire_xbus_counter_and_clock_unwrap_in_a_stream() {
    // PacketCounter wraps 65535 -> 0 and SampleTimeFine wraps 2^32 -> 0 inside the stream.
    let start_ticks = (1i64 << 32) - 120;
    let mut stream = Vec::new();
    for i in 0..10u32 {
        let s = WireSample { seq: 65530 + i, t_ns: (start_ticks + 50 * i64::from(i)) * xbus::TICK_NS, ..sample(i) };
        stream.extend(encode(Protocol::Xbus, &s));
    }
    let (got, stats) = decode_all(Protocol::Xbus, &stream);
    assert_eq!(got.len(), 10);
    assert_eq!(stats.seq_gaps, 0);
    for (i, s) in got.iter().enumerate() {
        assert_eq!(s.seq, 65530 + i as u32);
        assert_eq!(s.t_ns, (start_ticks + 50 * i as i64) * xbus::TICK_NS, "sample {i}");
    }
    assert!(got.windows(2).all(|w| w[1].t_ns - w[0].t_ns == 5_000_000));
}

#[test]
fn wire_oversize_frames_are_counted_and_skipped() {
    // Postcard: 100 non-zero bytes between delimiters is longer than any frame.
    let mut stream = vec![0u8];
    stream.extend(std::iter::repeat_n(0x55, 100));
    stream.push(0);
    stream.extend(encode(Protocol::Postcard, &sample(0)));
    let (got, stats) = decode_all(Protocol::Postcard, &stream);
    assert_eq!(got.len(), 1);
    assert_eq!(stats.oversize, 1);
    assert_eq!(stats.bytes_skipped, 101);
    // Xbus: an announced extended length of 4000 bytes.
    let mut stream = vec![0xFA, 0xFF, 0x36, 0xFF, 0x0F, 0xA0];
    stream.extend(encode(Protocol::Xbus, &sample(0)));
    let (got, stats) = decode_all(Protocol::Xbus, &stream);
    assert_eq!(got.len(), 1);
    assert_eq!(stats.oversize, 1);
}

#[test]
fn wire_malformed_frames_are_counted() {
    // Postcard with a valid CRC over bytes that are not a frame (one byte too many).
    let f = postcard_frame::PostcardImuFrame::default();
    let mut raw = [0u8; 64];
    let n = postcard::to_slice(&f, &mut raw).unwrap().len();
    raw[n] = 0x07;
    let crc = postcard_frame::CRC16.checksum(&raw[..n + 1]).to_le_bytes();
    raw[n + 1..n + 3].copy_from_slice(&crc);
    let mut enc = [0u8; 80];
    let m = mosaic_runtime::wire::cobs::encode(&raw[..n + 3], &mut enc[1..]).unwrap();
    let mut stream = enc[..m + 1].to_vec();
    stream.push(0);
    stream.extend(encode(Protocol::Postcard, &sample(3)));
    let (got, stats) = decode_all(Protocol::Postcard, &stream);
    assert_eq!(got, vec![sample(3)]);
    assert_eq!((stats.malformed, stats.checksum_errors), (1, 0));

    // Xbus with valid checksums: RateOfTurn missing; an item overrunning the data; wrong size.
    let mut items = Vec::new();
    items.extend([0x10, 0x60, 4, 0, 0, 0, 1]);
    items.extend([0x40, 0x20, 12]);
    items.extend([0u8; 12]);
    let mut out = [0u8; 128];
    let mut stream = Vec::new();
    let k = xbus::encode_message(xbus::MID_MTDATA2, &items, &mut out).unwrap();
    stream.extend_from_slice(&out[..k]);
    let k = xbus::encode_message(xbus::MID_MTDATA2, &[0x10, 0x60, 9, 0, 0], &mut out).unwrap();
    stream.extend_from_slice(&out[..k]);
    let k = xbus::encode_message(xbus::MID_MTDATA2, &[0x10, 0x20, 3, 0, 0, 0], &mut out).unwrap();
    stream.extend_from_slice(&out[..k]);
    stream.extend(encode(Protocol::Xbus, &sample(0)));
    let (got, stats) = decode_all(Protocol::Xbus, &stream);
    assert_eq!(got.len(), 1);
    assert_eq!(stats.malformed, 3);
    assert_eq!(xbus::parse_mtdata2(&items), Err(xbus::MtData2Error::Missing(xbus::ID_RATE_OF_TURN)));
}

#[test]
fn wire_xbus_without_packet_counter_counts_samples() {
    let mut out = [0u8; 64];
    let mut stream = Vec::new();
    for i in 0..4u32 {
        let d =
            xbus::XbusMtData2 { packet_counter: None, status: None, ..xbus::XbusMtData2::from_wire_sample(&sample(i)) };
        let k = xbus::encode_mtdata2(&d, &mut out).unwrap();
        stream.extend_from_slice(&out[..k]);
    }
    let (got, stats) = decode_all(Protocol::Xbus, &stream);
    assert_eq!(got.iter().map(|s| s.seq).collect::<Vec<_>>(), vec![0, 1, 2, 3]);
    assert!(got.iter().all(|s| s.status == 0));
    assert_eq!(stats.seq_gaps, 0);
}

#[test]
fn wire_discard_partial_keeps_accounts_balanced() {
    for p in PROTOCOLS {
        let f = encode(p, &sample(0));
        let mut d = p.decoder();
        assert_eq!(d.feed(&f[..f.len() - 5]).count(), 0);
        assert!(d.pending_len() > 0);
        d.discard_partial();
        assert_eq!(d.pending_len(), 0);
        let s = d.stats();
        assert_eq!(s.bytes_in, s.bytes_framed + s.bytes_skipped);
        assert_eq!(d.feed(&encode(p, &sample(1))).count(), 1);
    }
}

/// A byte source that returns at most `chunk` bytes per read and a timeout every `timeout_every`
/// reads, like a serial port.
struct Trickle<'a> {
    data: &'a [u8],
    chunk: usize,
    reads: usize,
    timeout_every: usize,
}

#[derive(Debug)]
struct TimedOut;
impl core::fmt::Display for TimedOut {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str("timed out")
    }
}
impl core::error::Error for TimedOut {}
impl embedded_io::Error for TimedOut {
    fn kind(&self) -> embedded_io::ErrorKind {
        embedded_io::ErrorKind::TimedOut
    }
}
impl embedded_io::ErrorType for Trickle<'_> {
    type Error = TimedOut;
}
impl embedded_io::Read for Trickle<'_> {
    fn read(&mut self, buf: &mut [u8]) -> Result<usize, TimedOut> {
        self.reads += 1;
        if self.timeout_every > 0 && self.reads.is_multiple_of(self.timeout_every) {
            return Err(TimedOut);
        }
        let n = self.chunk.min(buf.len()).min(self.data.len());
        buf[..n].copy_from_slice(&self.data[..n]);
        self.data = &self.data[n..];
        Ok(n)
    }
}

#[test]
fn wire_reader_over_embedded_io() {
    for p in PROTOCOLS {
        let stream: Vec<u8> = (0..50).flat_map(|i| encode(p, &sample(i))).collect();
        let want: Vec<_> = (0..50).map(|i| expected(p, &sample(i), &sample(0))).collect();
        // A plain slice (`&[u8]` implements embedded_io::Read).
        let mut r = WireReader::new(&stream[..], p.decoder());
        let mut got = Vec::new();
        let end = loop {
            match r.next_sample() {
                Ok(s) => got.push(s),
                Err(e) => break e,
            }
        };
        assert!(matches!(end, ReadError::Eof));
        assert_eq!(got, want);
        // A trickling source with timeouts: retrying after each timeout loses nothing.
        let src = Trickle { data: &stream, chunk: 7, reads: 0, timeout_every: 5 };
        let mut r = WireReader::new(src, p.decoder());
        let mut got = Vec::new();
        let mut timeouts = 0;
        loop {
            match r.next_sample() {
                Ok(s) => got.push(s),
                Err(ReadError::Io(TimedOut)) => timeouts += 1,
                Err(ReadError::Eof) => break,
            }
        }
        assert!(timeouts > 10);
        assert_eq!(got, want, "{p}");
    }
}

#[test]
fn wire_protocol_names_and_dispatch() {
    assert_eq!("postcard".parse::<Protocol>(), Ok(Protocol::Postcard));
    assert_eq!("xbus".parse::<Protocol>(), Ok(Protocol::Xbus));
    assert!("nmea".parse::<Protocol>().is_err());
    assert_eq!(Protocol::Xbus.to_string(), "xbus");
    assert!(matches!(Protocol::Postcard.decoder(), AnyDecoder::Postcard(_)));
    assert_eq!(Protocol::Xbus.decoder().protocol(), Protocol::Xbus);
    assert_eq!(Protocol::Postcard.max_frame_len(), postcard_frame::FRAME_MAX_LEN);
    assert_eq!(Protocol::Xbus.max_frame_len(), xbus::SAMPLE_FRAME_LEN);
    // Postcard status is 16 bits on the wire.
    let s = WireSample { status: 0x1_0000, ..sample(0) };
    assert!(Protocol::Postcard.encode(&s, &mut [0u8; 64]).is_err());
    // A too-small buffer is an error, not a panic.
    assert!(Protocol::Postcard.encode(&sample(0), &mut [0u8; 10]).is_err());
    assert!(Protocol::Xbus.encode(&sample(0), &mut [0u8; 10]).is_err());
    let _ = PostcardDecoder::new();
}

#[test]
fn wire_imu_sample_conversion() {
    let s = sample(7);
    let imu = s.to_imu_sample();
    assert_eq!(imu.t_ns, s.t_ns);
    assert_eq!(imu.acc_mps2[2], f64::from(s.acc_mps2[2]));
    assert_eq!(imu.gyro_rps[0], f64::from(s.gyro_rps[0]));
    let back = WireSample::from_imu_sample(7, &imu, s.status);
    assert!(back.bits_eq(&s));
    let m = mosaic_runtime::imu::Mounting::from_euler_rad(0.0, 0.0, core::f64::consts::FRAC_PI_2);
    let b = s.to_body(&m);
    assert!((b.acc_mps2[1] - f64::from(s.acc_mps2[0])).abs() < 1e-9);
}
