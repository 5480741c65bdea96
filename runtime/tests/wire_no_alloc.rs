//! The decode-to-sample loop makes no heap allocation: a counting global allocator watches
//! decoding both protocols (push API, slice API, `embedded_io::Read` front end, garbage and
//! rejected frames included) and the conversion to `ImuSample`.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

#[path = "common/thread_alloc.rs"]
mod thread_alloc;

use mosaic_runtime::wire::{Protocol, WireDecoder, WireReader, WireSample};
use thread_alloc::ThreadCounting;

#[global_allocator]
static GLOBAL: ThreadCounting = ThreadCounting;

/// Allocations made by `f` on this thread.
fn allocations_in(f: impl FnOnce()) -> u64 {
    thread_alloc::counted(f).1
}

fn stream(p: Protocol, n: u32) -> Vec<u8> {
    let mut out = Vec::new();
    let mut frame = [0u8; 64];
    for i in 0..n {
        let s = WireSample {
            seq: i,
            t_ns: i64::from(i) * 5_000_000,
            acc_mps2: [0.1, 0.2, 9.81],
            gyro_rps: [0.01, -0.02, 0.03 * i as f32],
            status: 0,
        };
        let k = p.encode(&s, &mut frame).unwrap();
        out.extend_from_slice(&frame[..k]);
        // Some noise and a corrupted copy between frames, so the resync paths run too.
        out.extend_from_slice(&[0xFA, 0xFF, 0x36, 0x10, 0x13, 0x00, 0x42]);
        if i % 7 == 0 {
            frame[k / 2] ^= 0x10;
            out.extend_from_slice(&frame[..k]);
        }
    }
    out
}

#[test]
fn wire_no_alloc_counter_sees_allocations() {
    // The counter works: a Box on a watched thread is counted.
    let n = allocations_in(|| {
        let b = Box::new([1u8; 32]);
        std::hint::black_box(&b);
    });
    assert!(n >= 1);
}

#[test]
fn wire_no_alloc_decode_to_sample() {
    for p in [Protocol::Postcard, Protocol::Xbus] {
        let bytes = stream(p, 2000);
        let mut decoder = p.decoder();
        let mut reader = WireReader::new(&bytes[..], p.decoder());
        let mut sum = 0.0f64;
        let mut count = 0u64;
        let mut count_reader = 0u64;
        let n = allocations_in(|| {
            // Slice API.
            for s in decoder.feed(&bytes) {
                let imu = s.to_imu_sample();
                sum += imu.acc_mps2[2] + imu.gyro_rps[2];
                count += 1;
            }
            // Byte-at-a-time API.
            let mut d = p.decoder();
            for &b in &bytes {
                let mut next = d.push(b);
                while let Some(s) = next {
                    sum += s.to_imu_sample().acc_mps2[0];
                    next = d.poll();
                }
            }
            // embedded_io::Read front end.
            while let Ok(s) = reader.next_sample() {
                sum += s.to_imu_sample().gyro_rps[1];
                count_reader += 1;
            }
        });
        std::hint::black_box(sum);
        assert_eq!(count, 2000, "{p}");
        assert_eq!(count_reader, 2000, "{p}");
        assert!(decoder.stats().frames_rejected() > 0, "{p}: the resync paths ran");
        assert_eq!(n, 0, "{p}: {n} heap allocations in the decode loop");
    }
}
