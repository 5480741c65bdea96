//! Shared by the process-wide allocation tests (`adapt_no_alloc_*`, `async_inference`): a
//! counting global allocator and the gently moving IMU stream they feed (`no_alloc_pipeline`
//! takes the stream alone). Each test binary installs the allocator with `#[global_allocator]
//! static GLOBAL: Counting = Counting;`.
//!
//! It counts on every thread of the process but the main one, which is the test harness's: the
//! tests themselves run on threads of their own, and the harness's notice that a test has run for
//! over 60 s (on a slow or emulated machine), written from the main thread, is not the code under
//! test.
#![allow(dead_code)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use mosaic_runtime::imu::ImuSample;

/// Forwards to the system allocator and counts (re)allocations while [`COUNTING`] is set, except
/// on the process's main thread.
pub struct Counting;
/// Whether allocations are being counted.
pub static COUNTING: AtomicBool = AtomicBool::new(false);
/// Allocations counted so far.
pub static ALLOCS: AtomicU64 = AtomicU64::new(0);

/// Whether the calling thread is the process's main thread (Linux: its thread id is the process
/// id). Two system calls, no allocation.
pub fn on_main_thread() -> bool {
    // SAFETY: gettid has no preconditions.
    #[allow(unsafe_code)]
    let tid = unsafe { libc::gettid() };
    i64::from(tid) == i64::from(std::process::id())
}

/// Counts from now on, from zero. The caller is a test, so not on the main thread (which would
/// leave its own allocations out): checked.
pub fn start_counting() {
    assert!(!on_main_thread(), "the counting test runs on the process's main thread");
    ALLOCS.store(0, Ordering::SeqCst);
    COUNTING.store(true, Ordering::SeqCst);
}

/// Stops counting: the allocations since [`start_counting`].
pub fn stop_counting() -> u64 {
    COUNTING.store(false, Ordering::SeqCst);
    ALLOCS.load(Ordering::SeqCst)
}

fn note() {
    if COUNTING.load(Ordering::Relaxed) && !on_main_thread() {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
    }
}

// SAFETY: every call is forwarded unchanged to the system allocator.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        note();
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        note();
        unsafe { System.realloc(p, l, n) }
    }
}

/// Still for 2 s, then a slow circle, at 200 Hz (body frame).
pub fn moving_sample(i: usize) -> ImuSample {
    let t = i as f64 / 200.0;
    let moving = if t < 2.0 { 0.0 } else { 1.0 };
    let wz = 0.2 * moving;
    let ax = 0.3 * moving * (0.5 * t).sin();
    ImuSample::new((i as i64) * 5_000_000, [ax, 0.2 * wz, 9.81], [0.0, 0.0, wz + 0.001 * (3.0 * t).sin()])
}
