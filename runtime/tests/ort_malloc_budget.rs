//! ONNX Runtime's own C++ allocations per window, measured by interposing libc's allocator in this
//! test binary (symbols of the executable take precedence over libc's for the whole process,
//! including libonnxruntime.so), and kept within a documented budget.
//!
//! Budget: at most `ORT_MALLOC_BUDGET_PER_WINDOW` malloc/calloc/realloc calls per composed window
//! (encoder + adapter router + head + adapter residual = 4 graph runs, 409 nodes for mosaic-v1).
//! Tensor buffers come from ONNX Runtime's arena and the memory pattern planned on the first run,
//! but each executed node still heap-allocates its small output bookkeeping (tensor object and
//! shared-pointer control block): about two calls per node per run, served by glibc's thread
//! cache. Measured on mosaic-v1: 831 per composed window. The budget leaves ~20% headroom; a
//! change that grows it (per-run shape inference, lost memory pattern) fails this test.

#![allow(unsafe_code)]

mod common;

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use mosaic_runtime::bundle::Bundle;
use mosaic_runtime::model::{ModelOptions, MosaicModel};

/// The documented budget (README, "Allocation budget").
const ORT_MALLOC_BUDGET_PER_WINDOW: u64 = 1000;

static COUNT: AtomicBool = AtomicBool::new(false);
static CALLS: AtomicU64 = AtomicU64::new(0);

unsafe extern "C" {
    fn __libc_malloc(size: usize) -> *mut core::ffi::c_void;
    fn __libc_calloc(n: usize, size: usize) -> *mut core::ffi::c_void;
    fn __libc_realloc(p: *mut core::ffi::c_void, size: usize) -> *mut core::ffi::c_void;
}

#[unsafe(no_mangle)]
pub unsafe extern "C" fn malloc(size: usize) -> *mut core::ffi::c_void {
    if COUNT.load(Ordering::Relaxed) {
        CALLS.fetch_add(1, Ordering::Relaxed);
    }
    unsafe { __libc_malloc(size) }
}

#[unsafe(no_mangle)]
pub unsafe extern "C" fn calloc(n: usize, size: usize) -> *mut core::ffi::c_void {
    if COUNT.load(Ordering::Relaxed) {
        CALLS.fetch_add(1, Ordering::Relaxed);
    }
    unsafe { __libc_calloc(n, size) }
}

#[unsafe(no_mangle)]
pub unsafe extern "C" fn realloc(p: *mut core::ffi::c_void, size: usize) -> *mut core::ffi::c_void {
    if COUNT.load(Ordering::Relaxed) {
        CALLS.fetch_add(1, Ordering::Relaxed);
    }
    unsafe { __libc_realloc(p, size) }
}

#[test]
fn ort_malloc_per_window_within_budget() {
    let rt = common::runtime(1);
    let bundle = Bundle::load(common::bundle_dir()).expect("bundle");
    let mut m = MosaicModel::new(&rt, &bundle, ModelOptions { adapter: true, theta: None }).expect("model");
    let imu = common::fixture("imu_l0");
    for _ in 0..5 {
        m.input_mut().expect("input").copy_from_slice(imu.row(0));
        m.infer().expect("warm-up");
    }
    // Interposition works: a plain allocation is seen.
    COUNT.store(true, Ordering::SeqCst);
    let probe = std::hint::black_box(vec![0u8; 1 << 16]);
    COUNT.store(false, Ordering::SeqCst);
    drop(probe);
    assert!(CALLS.swap(0, Ordering::SeqCst) >= 1, "malloc interposition is active");

    let runs = 20u64;
    COUNT.store(true, Ordering::SeqCst);
    for r in 0..runs as usize {
        m.input_mut().expect("input").copy_from_slice(imu.row(r % imu.shape[0]));
        m.infer().expect("infer");
    }
    COUNT.store(false, Ordering::SeqCst);
    let per_window = CALLS.load(Ordering::SeqCst) as f64 / runs as f64;
    eprintln!("ONNX Runtime heap calls per composed window: {per_window:.1} (budget {ORT_MALLOC_BUDGET_PER_WINDOW})");
    assert!(per_window <= ORT_MALLOC_BUDGET_PER_WINDOW as f64, "{per_window} heap calls per window exceed the budget");
}
