//! # C interface of MosaicIMU Edge
//!
//! `include/mosaic.h` declares it; this crate builds it as `libmosaic_edge.so` and `.a`. A C
//! or C++ deployment binary (a ROS 2 node, a vendor's flight stack) opens a pipeline on a model
//! bundle, pushes IMU samples and gets poses, with the same pipeline `mosaic serve` and
//! `mosaic replay` run: the network inline at each window's due sample or on a thread of its own,
//! the bundle's calibration, yaw averaging and zero-velocity settings (and the CLI's switches for
//! them), an adapter checkpoint, and every bad-input policy of `mosaic_runtime::pipeline`.
//!
//! Every exported function catches panics (none is expected: the runtime returns errors) so that
//! nothing unwinds into C, checks its pointers for null, and reports failures through a
//! thread-local message ([`mosaic_last_error`]). Pushing a sample allocates nothing.

use std::cell::RefCell;
use std::ffi::{c_char, c_int, CStr, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};

use mosaic_runtime::adapt::{
    AdaptFeed, FinishRounds, LearnerConfig, OnlineAdaptation, OnlineConfig, RefSample, ThreadSetup,
};
use mosaic_runtime::bundle::{Bundle, CARRIERS};
use mosaic_runtime::checkpoint::Checkpoint;
use mosaic_runtime::imu::ImuSample;
use mosaic_runtime::inference_worker::InferenceWorker;
use mosaic_runtime::model::{ModelOptions, MosaicModel};
use mosaic_runtime::onnx::{OrtConfig, OrtRuntime};
use mosaic_runtime::pipeline::{InitialState, Phase, Pipeline, PipelineConfig, PoseEstimate};
use mosaic_runtime::resample::Resampler;

/// `mosaic_pipeline_push` wrote a pose.
pub const MOSAIC_POSE: c_int = 1;
/// `mosaic_pipeline_push` took the sample but has no pose (initialising, or the sample dropped).
pub const MOSAIC_NO_POSE: c_int = 0;
/// A null argument or an internal failure; [`mosaic_last_error`] says which.
pub const MOSAIC_ERROR: c_int = -1;

/// The pipeline behind a C handle, with the ONNX Runtime environment its sessions use.
#[derive(Debug)]
pub struct MosaicPipeline {
    pipeline: Pipeline,
    /// An IMU at another rate than the model's onto the model's grid (`imu_rate_hz`).
    resampler: Option<Resampler>,
    /// The network on a thread of its own (`MOSAIC_INFERENCE_THREAD`); `None`: inline.
    worker: Option<InferenceWorker>,
    /// What it was opened with, for the status document.
    options: Options,
    /// The adapter checkpoint's provenance (JSON text), when one is applied.
    adapter_provenance: Option<String>,
    /// Online adaptation (`adapt_checkpoint`): the adaptation thread and the feed that hands it
    /// the labelled windows and swaps its kept thetas in. Its drop stops and joins the thread.
    online: Option<(OnlineAdaptation, AdaptFeed)>,
    _runtime: OrtRuntime,
}

impl MosaicPipeline {
    /// One sample on the model's grid through the pipeline: with the worker, a finished result
    /// is applied first and a window that falls due is handed over after, as `mosaic serve` does.
    fn push_grid(&mut self, s: &ImuSample) -> Result<Option<PoseEstimate>, String> {
        let applied = match self.worker.as_mut() {
            Some(w) => w.poll_apply(&mut self.pipeline).map_err(msg)?.unwrap_or(false),
            None => false,
        };
        let pose = self.pipeline.push(s);
        if let Some(w) = self.worker.as_mut() {
            w.submit(&self.pipeline);
        }
        if let Some((_, feed)) = self.online.as_mut() {
            match self.worker.as_mut() {
                Some(w) => feed.after_worker_apply(&self.pipeline, w).map_err(msg)?,
                None => feed.after_push(&mut self.pipeline).map_err(msg)?,
            };
        }
        Ok(pose.map(|mut p| {
            p.updated |= applied;
            p
        }))
    }
}

/// One pose estimate, as `MosaicPose` in `mosaic.h`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct MosaicPose {
    /// Time of the sample the pose is at, ns.
    pub t_ns: i64,
    /// Position, world frame (z up), m.
    pub p_w_m: [f64; 3],
    /// Attitude R_B^W as a unit quaternion, w x y z.
    pub q_wb_wxyz: [f64; 4],
    /// Velocity, world frame, m/s.
    pub v_w_mps: [f64; 3],
    /// 1-sigma of the position error per world axis, m.
    pub p_sigma_m: [f64; 3],
    /// 1 when a network window update was applied at this sample.
    pub updated: u8,
}

impl From<&PoseEstimate> for MosaicPose {
    fn from(p: &PoseEstimate) -> Self {
        let q = p.q_wb.quaternion();
        Self {
            t_ns: p.t_ns,
            p_w_m: p.p_w_m.into(),
            q_wb_wxyz: [q.w, q.i, q.j, q.k],
            v_w_mps: p.v_w_mps.into(),
            p_sigma_m: p.p_sigma_m.into(),
            updated: u8::from(p.updated),
        }
    }
}

thread_local! {
    static LAST_ERROR: RefCell<CString> = RefCell::new(CString::default());
}

fn set_error(message: &str) {
    // A message cannot carry a NUL into C.
    let c = CString::new(message.replace('\0', " ")).unwrap_or_default();
    let _ = LAST_ERROR.try_with(|e| *e.borrow_mut() = c);
}

fn clear_error() {
    let _ = LAST_ERROR.try_with(|e| *e.borrow_mut() = CString::default());
}

/// Runs `f`, turning a panic into an error message: nothing unwinds across the C boundary.
fn guarded<R>(on_error: R, f: impl FnOnce() -> Result<R, String>) -> R {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(Ok(r)) => r,
        Ok(Err(message)) => {
            set_error(&message);
            on_error
        }
        Err(_) => {
            set_error("internal error: a panic was caught at the C boundary");
            on_error
        }
    }
}

/// # Safety
/// `p` is null or points to a NUL-terminated string that outlives the call.
unsafe fn text<'a>(p: *const c_char, what: &str) -> Result<Option<&'a str>, String> {
    if p.is_null() {
        return Ok(None);
    }
    // SAFETY: non-null, and NUL-terminated by the caller's contract.
    let s = unsafe { CStr::from_ptr(p) };
    s.to_str().map(Some).map_err(|_| format!("{what} is not UTF-8"))
}

/// Flag: the network on an inference thread of its own, at nice 10 (`serve`; without it inline,
/// as `serve --inline` and `replay`).
pub const MOSAIC_INFERENCE_THREAD: u32 = 1;
/// Flag: no zero-velocity updates (`--no-zupt`).
pub const MOSAIC_NO_ZUPT: u32 = 2;
/// Flag: keep the network's segment updates over a stance (`--keep-stance-segments`).
pub const MOSAIC_KEEP_STANCE_SEGMENTS: u32 = 4;
/// Flag: every window as given, without the bundle's yaw averaging (`--no-yaw-average`).
pub const MOSAIC_NO_YAW_AVERAGE: u32 = 8;
/// Flag: online adaptation without the bundle's source anchors (`serve --no-anchors`).
pub const MOSAIC_ADAPT_NO_ANCHORS: u32 = 16;
/// Flag: online adaptation's anchor guard also holds each source carrier's anchors alone to
/// `adapt_anchor_tolerance` (`serve --anchor-per-carrier`).
pub const MOSAIC_ADAPT_ANCHOR_PER_CARRIER: u32 = 32;
/// Every flag this library knows.
pub const MOSAIC_FLAGS: u32 = MOSAIC_INFERENCE_THREAD
    | MOSAIC_NO_ZUPT
    | MOSAIC_KEEP_STANCE_SEGMENTS
    | MOSAIC_NO_YAW_AVERAGE
    | MOSAIC_ADAPT_NO_ANCHORS
    | MOSAIC_ADAPT_ANCHOR_PER_CARRIER;

/// What a pipeline is opened with: `MosaicOptions` of `mosaic.h` in Rust types. Its `Default` is
/// `mosaic_options_init`'s (no bundle and no carrier), so `..Options::default()` keeps the round
/// interval and the anchor settings as the C defaults have them.
#[derive(Debug, Clone, PartialEq)]
pub struct Options {
    /// The model bundle folder (its manifest and graphs are verified).
    pub bundle_dir: PathBuf,
    /// The expected carrier: "vehicle", "pedestrian", "quadruped" or "drone".
    pub carrier: String,
    /// The IMU's output data rate, Hz; 0: the model's (no resampling).
    pub imu_rate_hz: f64,
    /// `libonnxruntime.so`; `None`: `MOSAIC_ORT_LIB`, then `.ort/` found upwards.
    pub ort_library: Option<PathBuf>,
    /// `MOSAIC_INFERENCE_THREAD`, `MOSAIC_NO_ZUPT`, `MOSAIC_KEEP_STANCE_SEGMENTS`,
    /// `MOSAIC_NO_YAW_AVERAGE`, `MOSAIC_ADAPT_NO_ANCHORS`, `MOSAIC_ADAPT_ANCHOR_PER_CARRIER`.
    pub flags: u32,
    /// An adapter checkpoint (`mosaic adapt`'s, or a raw theta file); `None`: the base model.
    pub adapter: Option<PathBuf>,
    /// ONNX Runtime intra-op threads; 0: one.
    pub ort_threads: u32,
    /// Online adaptation: the checkpoint the adaptation thread writes after kept rounds and
    /// resumes from; `None`: none.
    pub adapt_checkpoint: Option<PathBuf>,
    /// Least time between the starts of two adaptation rounds, s (0: back to back).
    pub adapt_round_interval_s: f64,
    /// With the source anchors: one anchor step after every this-many target steps (0: the
    /// anchors only guard), as `serve --anchor-every`.
    pub adapt_anchor_every: u32,
    /// With the source anchors: the guard refuses a round whose anchor loss is more than this
    /// above its first round's (loss units of the train-step graph), as `serve --anchor-tolerance`.
    pub adapt_anchor_tolerance: f32,
}

impl Default for Options {
    fn default() -> Self {
        let (adapt_anchor_every, adapt_anchor_tolerance) = anchor_defaults();
        Self {
            bundle_dir: PathBuf::new(),
            carrier: String::new(),
            imu_rate_hz: 0.0,
            ort_library: None,
            flags: 0,
            adapter: None,
            ort_threads: 0,
            adapt_checkpoint: None,
            adapt_round_interval_s: ADAPT_ROUND_INTERVAL_S,
            adapt_anchor_every,
            adapt_anchor_tolerance,
        }
    }
}

impl Options {
    /// The defaults of `mosaic_options_init` for a bundle and a carrier.
    pub fn new(bundle_dir: impl Into<PathBuf>, carrier: &str) -> Self {
        Self { bundle_dir: bundle_dir.into(), carrier: carrier.to_string(), ..Self::default() }
    }

    /// The anchor settings that differ from `mosaic_options_init`'s, by field name.
    fn anchor_settings_changed(&self) -> Vec<&'static str> {
        let (every, tolerance) = anchor_defaults();
        let mut changed = Vec::new();
        if self.adapt_anchor_every != every {
            changed.push("adapt_anchor_every");
        }
        // (Compared as bits: a NaN is a change too.)
        if self.adapt_anchor_tolerance.to_bits() != tolerance.to_bits() {
            changed.push("adapt_anchor_tolerance");
        }
        if self.has(MOSAIC_ADAPT_ANCHOR_PER_CARRIER) {
            changed.push("MOSAIC_ADAPT_ANCHOR_PER_CARRIER");
        }
        changed
    }

    fn has(&self, flag: u32) -> bool {
        self.flags & flag != 0
    }
}

/// `mosaic_options_init`'s least time between two adaptation rounds, s: one round per new
/// window (a window every 1.25 s at 200 Hz), as `mosaic adapt-demo`.
pub const ADAPT_ROUND_INTERVAL_S: f64 = 1.25;

/// `mosaic_options_init`'s anchor rehearsal period and guard tolerance: the learner's defaults,
/// as `mosaic serve` and `mosaic adapt` have them.
fn anchor_defaults() -> (u32, f32) {
    let d = LearnerConfig::default();
    (u32::try_from(d.anchor_every).unwrap_or(u32::MAX), d.anchor_tolerance)
}

/// The most intra-op threads a pipeline may ask for (`OrtRuntime`'s limit; an edge board has a
/// handful of cores).
pub const MAX_ORT_THREADS: u32 = 16;

/// The inference and adaptation threads' set-up: nice 10, below the pushing thread (a failure
/// leaves the thread at the priority it inherited).
fn below_the_caller() {
    let _ = mosaic_sched::set_low_priority(mosaic_sched::LowPriority::Nice(10));
}

/// An error's message, for [`mosaic_last_error`].
fn msg(e: impl std::fmt::Display) -> String {
    e.to_string()
}

/// Opens the bundle and builds the pipeline as `mosaic serve` does: the network inline (as
/// `serve --inline`), or on an inference thread at nice 10 with `MOSAIC_INFERENCE_THREAD` (as
/// `serve`); the resampler of `serve --imu-rate-hz` when `imu_rate_hz` is positive and more than
/// 1 % off the bundle's; the adapter and the filter flags as `serve --adapter`, `--no-zupt`,
/// `--keep-stance-segments` and `--no-yaw-average` apply them.
pub fn open(o: &Options) -> Result<MosaicPipeline, String> {
    if o.imu_rate_hz.is_nan() || o.imu_rate_hz < 0.0 {
        return Err(format!("imu_rate_hz {}: a rate in Hz, or 0 for the model's", o.imu_rate_hz));
    }
    if o.flags & !MOSAIC_FLAGS != 0 {
        return Err(format!("flags {:#x}: unknown bits (known: {MOSAIC_FLAGS:#x})", o.flags));
    }
    if o.ort_threads > MAX_ORT_THREADS {
        return Err(format!("ort_threads {}: at most {MAX_ORT_THREADS}, or 0 for one", o.ort_threads));
    }
    if o.adapt_checkpoint.is_some() && o.adapter.is_some() {
        return Err(
            "online adaptation starts from adapt_checkpoint when that file exists: leave adapter_path out".to_string()
        );
    }
    let changed = o.anchor_settings_changed();
    if o.adapt_checkpoint.is_none() {
        if let Some(first) =
            o.has(MOSAIC_ADAPT_NO_ANCHORS).then_some("MOSAIC_ADAPT_NO_ANCHORS").or(changed.first().copied())
        {
            return Err(format!("{first} is a setting of online adaptation: give adapt_checkpoint"));
        }
    } else if o.has(MOSAIC_ADAPT_NO_ANCHORS) && !changed.is_empty() {
        let them = if changed.len() == 1 { "it" } else { "them" };
        return Err(format!(
            "{} would do nothing with MOSAIC_ADAPT_NO_ANCHORS (no anchors to rehearse or guard): leave {them} as \
             mosaic_options_init sets {them}",
            changed.join(", "),
        ));
    } else if !(o.adapt_anchor_tolerance.is_finite() && o.adapt_anchor_tolerance >= 0.0) {
        return Err(format!("adapt_anchor_tolerance {}: loss units, 0 or more", o.adapt_anchor_tolerance));
    }
    if o.adapt_checkpoint.is_some() && !(o.adapt_round_interval_s.is_finite() && o.adapt_round_interval_s >= 0.0) {
        return Err(format!("adapt_round_interval_s {}: seconds, 0 or more", o.adapt_round_interval_s));
    }
    let carrier = CARRIERS
        .iter()
        .position(|c| *c == o.carrier)
        .ok_or_else(|| format!("unknown carrier `{}` (one of {CARRIERS:?})", o.carrier))?;
    let runtime = OrtRuntime::new(OrtConfig {
        library_path: o.ort_library.clone(),
        intra_threads: o.ort_threads.max(1) as usize,
        ..OrtConfig::default()
    })
    .map_err(msg)?;
    let bundle = Bundle::load(&o.bundle_dir).map_err(msg)?;
    let adapter = match &o.adapter {
        Some(path) => Some(Checkpoint::load(path, Some(bundle.manifest.theta_len)).map_err(msg)?),
        None => None,
    };
    let adapter_provenance = adapter.as_ref().map(|c| c.provenance.clone());
    let theta = adapter.map(|c| c.theta);
    // Online adaptation swaps thetas into the adapter graphs, so they are open from the start.
    let adapter_graphs = theta.is_some() || o.adapt_checkpoint.is_some();
    let model_opts = ModelOptions { adapter: adapter_graphs, theta };
    let model = MosaicModel::for_bundle(&runtime, &bundle, model_opts, !o.has(MOSAIC_NO_YAW_AVERAGE)).map_err(msg)?;
    let cfg = PipelineConfig { carrier, ..PipelineConfig::default() }
        .with_bundle_calibration(&bundle)
        .with_zero_velocity_switches(o.has(MOSAIC_NO_ZUPT), o.has(MOSAIC_KEEP_STANCE_SEGMENTS));
    let resampler = if o.imu_rate_hz > 0.0 {
        Resampler::unless_at(o.imu_rate_hz, cfg.model_rate_hz, cfg.max_gap_s).map_err(msg)?
    } else {
        None
    };
    let (pipeline, worker) = if o.has(MOSAIC_INFERENCE_THREAD) {
        let pipeline = Pipeline::new(None, cfg.for_model_elsewhere(&model)).map_err(msg)?;
        let setup = || {
            below_the_caller();
            Ok(())
        };
        // Online adaptation trains on each window's adapter cache row, which then comes back
        // with the window's result.
        let worker = if o.adapt_checkpoint.is_some() {
            InferenceWorker::with_cache_capture(model, setup)
        } else {
            InferenceWorker::with_setup(model, setup)
        }
        .map_err(msg)?;
        (pipeline, Some(worker))
    } else {
        (Pipeline::new(Some(model), cfg).map_err(msg)?, None)
    };
    let online = match &o.adapt_checkpoint {
        Some(path) => {
            let cfg = OnlineConfig {
                learner: LearnerConfig {
                    carrier,
                    anchor_every: o.adapt_anchor_every as usize,
                    anchor_tolerance: o.adapt_anchor_tolerance,
                    anchor_per_carrier: o.has(MOSAIC_ADAPT_ANCHOR_PER_CARRIER),
                    ..LearnerConfig::default()
                },
                checkpoint: Some(path.clone()),
                min_round_interval: std::time::Duration::from_secs_f64(o.adapt_round_interval_s),
                thread_setup: Some(ThreadSetup::new(below_the_caller)),
                anchors: !o.has(MOSAIC_ADAPT_NO_ANCHORS),
                ..OnlineConfig::default()
            };
            Some(OnlineAdaptation::start(&runtime, &bundle, cfg).map_err(msg)?)
        }
        None => None,
    };
    Ok(MosaicPipeline {
        pipeline,
        resampler,
        worker,
        options: o.clone(),
        adapter_provenance,
        online,
        _runtime: runtime,
    })
}

/// `MosaicOptions` of `mosaic.h`: what `mosaic_pipeline_open` reads.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct MosaicOptions {
    /// `sizeof(MosaicOptions)` of the header the caller was built with (set by
    /// `mosaic_options_init`): a library built from another header refuses it.
    pub struct_size: u32,
    /// Model bundle folder; required.
    pub bundle_dir: *const c_char,
    /// Expected carrier; required.
    pub carrier: *const c_char,
    /// IMU output data rate, Hz; 0: the model's.
    pub imu_rate_hz: f64,
    /// `libonnxruntime.so`, or null to search.
    pub ort_library: *const c_char,
    /// `MOSAIC_*` flags.
    pub flags: u32,
    /// ONNX Runtime intra-op threads; 0: one.
    pub ort_threads: u32,
    /// Adapter checkpoint or raw theta file, or null for the base model.
    pub adapter_path: *const c_char,
    /// Online adaptation's checkpoint, or null for none.
    pub adapt_checkpoint: *const c_char,
    /// Least time between the starts of two adaptation rounds, s.
    pub adapt_round_interval_s: f64,
    /// One anchor step after every this-many target steps (0: the anchors only guard).
    pub adapt_anchor_every: u32,
    /// The anchor guard's tolerance, loss units.
    pub adapt_anchor_tolerance: f32,
}

/// `sizeof(MosaicOptions)`, as `struct_size` must give it.
const OPTIONS_SIZE: u32 = std::mem::size_of::<MosaicOptions>() as u32;

/// Sets `options` to the defaults (`mosaic.h`): everything 0 or null but `adapt_round_interval_s`
/// and the anchor settings, and `struct_size` to `struct_size`, the caller's
/// `sizeof(MosaicOptions)`. Writes at most `struct_size` bytes, so a caller built from another
/// header's smaller struct is not overrun; `mosaic_pipeline_open` then refuses any size but this
/// library's.
///
/// # Safety
/// `options` is null or points to `struct_size` writable bytes.
#[no_mangle]
pub unsafe extern "C" fn mosaic_options_init(options: *mut MosaicOptions, struct_size: usize) {
    if !options.is_null() && struct_size >= std::mem::size_of::<u32>() {
        let (adapt_anchor_every, adapt_anchor_tolerance) = anchor_defaults();
        let o = MosaicOptions {
            struct_size: OPTIONS_SIZE,
            bundle_dir: std::ptr::null(),
            carrier: std::ptr::null(),
            imu_rate_hz: 0.0,
            ort_library: std::ptr::null(),
            flags: 0,
            ort_threads: 0,
            adapter_path: std::ptr::null(),
            adapt_checkpoint: std::ptr::null(),
            adapt_round_interval_s: ADAPT_ROUND_INTERVAL_S,
            adapt_anchor_every,
            adapt_anchor_tolerance,
        };
        let n = struct_size.min(std::mem::size_of::<MosaicOptions>());
        let size = u32::try_from(struct_size).unwrap_or(u32::MAX);
        // SAFETY: `options` has `struct_size` writable bytes by the caller's contract, and
        // n <= struct_size; the source is a whole MosaicOptions; a u32 fits (checked above).
        unsafe {
            std::ptr::copy_nonoverlapping((&raw const o).cast::<u8>(), options.cast::<u8>(), n);
            options.cast::<u32>().write_unaligned(size);
        }
    }
}

/// The refusal of a `MosaicOptions` of another size.
fn struct_size_error(size: u32) -> String {
    format!(
        "MosaicOptions.struct_size is {size} where this library's is {OPTIONS_SIZE}: call \
         mosaic_options_init(&o, sizeof o) first, and build against the mosaic.h of this library"
    )
}

/// # Safety
/// The strings of `o` are null or NUL-terminated and outlive the call.
unsafe fn options_of(o: &MosaicOptions) -> Result<Options, String> {
    if o.struct_size != OPTIONS_SIZE {
        return Err(struct_size_error(o.struct_size));
    }
    // SAFETY: the caller's contract for each string.
    let (dir, carrier, ort, adapter, adapt_checkpoint) = unsafe {
        (
            text(o.bundle_dir, "bundle_dir")?,
            text(o.carrier, "carrier")?,
            text(o.ort_library, "ort_library")?,
            text(o.adapter_path, "adapter_path")?,
            text(o.adapt_checkpoint, "adapt_checkpoint")?,
        )
    };
    Ok(Options {
        bundle_dir: PathBuf::from(dir.ok_or("bundle_dir is null")?),
        carrier: carrier.ok_or("carrier is null")?.to_string(),
        imu_rate_hz: o.imu_rate_hz,
        ort_library: ort.map(PathBuf::from),
        flags: o.flags,
        adapter: adapter.map(PathBuf::from),
        ort_threads: o.ort_threads,
        adapt_checkpoint: adapt_checkpoint.map(PathBuf::from),
        adapt_round_interval_s: o.adapt_round_interval_s,
        adapt_anchor_every: o.adapt_anchor_every,
        adapt_anchor_tolerance: o.adapt_anchor_tolerance,
    })
}

/// Opens a pipeline with options (`mosaic.h`). Returns null on error, with the reason in
/// [`mosaic_last_error`].
///
/// # Safety
/// `options` is null or points to a `MosaicOptions` whose strings are null or NUL-terminated.
#[no_mangle]
pub unsafe extern "C" fn mosaic_pipeline_open(options: *const MosaicOptions) -> *mut MosaicPipeline {
    clear_error();
    guarded(std::ptr::null_mut(), || {
        if options.is_null() {
            return Err("mosaic_pipeline_open: options is null".to_string());
        }
        // The size first: a struct from another header is refused before the rest is read.
        // SAFETY: non-null, and every MosaicOptions starts with its u32 size.
        let size = unsafe { options.cast::<u32>().read_unaligned() };
        if size != OPTIONS_SIZE {
            return Err(struct_size_error(size));
        }
        // SAFETY: a whole MosaicOptions (its size checked); its strings by the caller's contract.
        let o = unsafe { options_of(&*options)? };
        Ok(Box::into_raw(Box::new(open(&o)?)))
    })
}

/// Opens a pipeline (`mosaic.h`). Returns null on error, with the reason in
/// [`mosaic_last_error`].
///
/// # Safety
/// `bundle_dir` and `carrier` are NUL-terminated strings; `ort_library` is one or null.
#[no_mangle]
pub unsafe extern "C" fn mosaic_pipeline_new(
    bundle_dir: *const c_char,
    carrier: *const c_char,
    imu_rate_hz: f64,
    ort_library: *const c_char,
    flags: u32,
) -> *mut MosaicPipeline {
    clear_error();
    guarded(std::ptr::null_mut(), || {
        // SAFETY: the caller's contract for each string.
        let (dir, carrier, ort) =
            unsafe { (text(bundle_dir, "bundle_dir")?, text(carrier, "carrier")?, text(ort_library, "ort_library")?) };
        let o = Options {
            imu_rate_hz,
            ort_library: ort.map(PathBuf::from),
            flags,
            ..Options::new(dir.ok_or("bundle_dir is null")?, carrier.ok_or("carrier is null")?)
        };
        Ok(Box::into_raw(Box::new(open(&o)?)))
    })
}

/// Feeds one sample (`mosaic.h`): [`MOSAIC_POSE`], [`MOSAIC_NO_POSE`] or [`MOSAIC_ERROR`].
///
/// # Safety
/// `pipeline` comes from [`mosaic_pipeline_new`] and is not used by another thread during the
/// call; `acc_mps2` and `gyro_rps` point to 3 doubles each; `out` points to a `MosaicPose`.
#[no_mangle]
pub unsafe extern "C" fn mosaic_pipeline_push(
    pipeline: *mut MosaicPipeline,
    t_ns: i64,
    acc_mps2: *const f64,
    gyro_rps: *const f64,
    out: *mut MosaicPose,
) -> c_int {
    guarded(MOSAIC_ERROR, || {
        if pipeline.is_null() || acc_mps2.is_null() || gyro_rps.is_null() || out.is_null() {
            return Err("mosaic_pipeline_push: a null argument".to_string());
        }
        // SAFETY: non-null, and valid for the call by the caller's contract.
        let (p, acc, gyro) = unsafe { (&mut *pipeline, &*acc_mps2.cast::<[f64; 3]>(), &*gyro_rps.cast::<[f64; 3]>()) };
        let sample = ImuSample::new(t_ns, *acc, *gyro);
        let pose = match p.resampler.as_mut() {
            None => p.push_grid(&sample)?,
            // The grid samples this one completes (none, one, or more after a long interval):
            // the last one's pose, marked updated when any of them was.
            Some(r) => {
                let mut last: Option<PoseEstimate> = None;
                for s in &r.push(&sample) {
                    if let Some(mut pose) = p.push_grid(s)? {
                        pose.updated |= last.is_some_and(|l| l.updated);
                        last = Some(pose);
                    }
                }
                last
            }
        };
        match pose {
            Some(pose) => {
                // SAFETY: non-null, points to a MosaicPose by the caller's contract.
                unsafe { out.write(MosaicPose::from(&pose)) };
                Ok(MOSAIC_POSE)
            }
            None => Ok(MOSAIC_NO_POSE),
        }
    })
}

/// Starts the filter from a known state (`mosaic.h`): attitude R_B^W (w x y z), velocity and
/// position in the world frame at `t_ns`, biases zero, as `mosaic replay` starts a sequence with
/// `init: reference`. Returns 0 or [`MOSAIC_ERROR`].
///
/// # Safety
/// `pipeline` comes from [`mosaic_pipeline_new`] or [`mosaic_pipeline_open`]; `q_wb_wxyz`
/// points to 4 doubles, `v_w_mps` and `p_w_m` to 3 each.
#[no_mangle]
pub unsafe extern "C" fn mosaic_pipeline_init_state(
    pipeline: *mut MosaicPipeline,
    t_ns: i64,
    q_wb_wxyz: *const f64,
    v_w_mps: *const f64,
    p_w_m: *const f64,
) -> c_int {
    guarded(MOSAIC_ERROR, || {
        if pipeline.is_null() || q_wb_wxyz.is_null() || v_w_mps.is_null() || p_w_m.is_null() {
            return Err("mosaic_pipeline_init_state: a null argument".to_string());
        }
        // SAFETY: non-null, and valid for the call by the caller's contract.
        let (p, q, v, pos) = unsafe {
            (&mut *pipeline, *q_wb_wxyz.cast::<[f64; 4]>(), *v_w_mps.cast::<[f64; 3]>(), *p_w_m.cast::<[f64; 3]>())
        };
        let state = InitialState::new(t_ns, q, v, pos).map_err(|e| format!("mosaic_pipeline_init_state: {e}"))?;
        p.pipeline.init_at(&state).map_err(msg)?;
        Ok(0)
    })
}

/// `mosaic_pipeline_push_reference`: the reference sample was kept.
pub const MOSAIC_REFERENCE_KEPT: c_int = 1;
/// `mosaic_pipeline_push_reference`: refused (non-finite, or not after the previous one) and
/// counted.
pub const MOSAIC_REFERENCE_REFUSED: c_int = 0;

/// Feeds one reference sample to online adaptation (`mosaic.h`): the IMU body's velocity and
/// yaw in the reference's world frame (z up), at `t_ns` on the IMU's clock. Allocates nothing.
///
/// # Safety
/// `pipeline` comes from [`mosaic_pipeline_open`]; `v_w_mps` points to 3 doubles.
#[no_mangle]
pub unsafe extern "C" fn mosaic_pipeline_push_reference(
    pipeline: *mut MosaicPipeline,
    t_ns: i64,
    v_w_mps: *const f64,
    yaw_rad: f64,
) -> c_int {
    guarded(MOSAIC_ERROR, || {
        if pipeline.is_null() || v_w_mps.is_null() {
            return Err("mosaic_pipeline_push_reference: a null argument".to_string());
        }
        // SAFETY: non-null, and valid for the call by the caller's contract.
        let (p, v) = unsafe { (&mut *pipeline, *v_w_mps.cast::<[f64; 3]>()) };
        let Some((_, feed)) = p.online.as_mut() else {
            return Err("mosaic_pipeline_push_reference: no online adaptation (open with adapt_checkpoint)".to_string());
        };
        Ok(if feed.push_reference(RefSample { t_ns, v_w_mps: v, yaw_rad }) {
            MOSAIC_REFERENCE_KEPT
        } else {
            MOSAIC_REFERENCE_REFUSED
        })
    })
}

/// After the stream (`mosaic.h`): `rounds` more online adaptation rounds on the buffered windows,
/// then the adaptation thread ends, as `mosaic serve --adapt-final-rounds`; kept adapters are
/// checkpointed. Blocks until they are done (at most 60 s + 30 s a round). Returns the rounds
/// run, or [`MOSAIC_ERROR`]: no online adaptation, the thread ended already, too few buffered
/// training windows for a round, or the time ran out (the thread is then asked to stop).
///
/// # Safety
/// `pipeline` comes from [`mosaic_pipeline_open`] and is not used by another thread during the
/// call.
#[no_mangle]
pub unsafe extern "C" fn mosaic_pipeline_adapt_final_rounds(pipeline: *mut MosaicPipeline, rounds: u32) -> c_int {
    guarded(MOSAIC_ERROR, || {
        if pipeline.is_null() {
            return Err("mosaic_pipeline_adapt_final_rounds: pipeline is null".to_string());
        }
        // SAFETY: non-null, and not used elsewhere during the call by the caller's contract.
        let p = unsafe { &*pipeline };
        let Some((adapt, _)) = p.online.as_ref() else {
            return Err(
                "mosaic_pipeline_adapt_final_rounds: no online adaptation (open with adapt_checkpoint)".to_string()
            );
        };
        if !adapt.is_running() {
            return Err("mosaic_pipeline_adapt_final_rounds: the adaptation thread has ended already".to_string());
        }
        let before = adapt.rounds_done();
        match adapt.finish_rounds(rounds, |_| {}) {
            FinishRounds::Done => Ok(c_int::try_from(adapt.rounds_done().saturating_sub(before)).unwrap_or(c_int::MAX)),
            FinishRounds::TooFewWindows { train, needed } => Err(format!(
                "mosaic_pipeline_adapt_final_rounds: {train} training windows are buffered and a round needs \
                 {needed}; the adaptation thread was stopped"
            )),
            FinishRounds::TimedOut => Err(format!(
                "mosaic_pipeline_adapt_final_rounds: {rounds} rounds did not finish in time; the adaptation \
                 thread was asked to stop"
            )),
        }
    })
}

/// The last window the network ran on, as `MosaicWindow` in `mosaic.h`: the router's view of
/// the carrier, for monitoring a domain shift on device.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct MosaicWindow {
    /// Time of the window's last sample, ns.
    pub t_end_ns: i64,
    /// Routing weights: vehicle, pedestrian, quadruped, drone (they sum to 1).
    pub weights: [f32; 4],
    /// 1 - the expected carrier's weight: the mismatch score the on-device selection ranks by.
    pub mismatch: f32,
    /// Yaw of the window's L0 frame in the world frame, rad.
    pub psi0_rad: f64,
    /// Windows the network has run on so far (the status's `counters.windows`).
    pub windows: u64,
}

/// Writes the world-to-odometry transform (`mosaic.h`): `t_m` (3 doubles, m) and `q_wxyz` (4,
/// the rotation as a unit quaternion), with which a pose's odometry-frame position is
/// `R(q) p_w_m + t_m` and its attitude `q * q_wb`: the world frame moved by every correction the
/// filter has applied, so that the odometry-frame pose does not jump at them
/// ([`mosaic_runtime::pipeline::Pipeline::odom_from_world`]). The identity until the first
/// correction. 0, or [`MOSAIC_ERROR`] on a null argument. Allocates nothing.
///
/// # Safety
/// `pipeline` comes from [`mosaic_pipeline_new`] or [`mosaic_pipeline_open`]; `t_m` points to 3
/// doubles and `q_wxyz` to 4.
#[no_mangle]
pub unsafe extern "C" fn mosaic_pipeline_odom_from_world(
    pipeline: *const MosaicPipeline,
    t_m: *mut f64,
    q_wxyz: *mut f64,
) -> c_int {
    guarded(MOSAIC_ERROR, || {
        if pipeline.is_null() || t_m.is_null() || q_wxyz.is_null() {
            return Err("mosaic_pipeline_odom_from_world: a null argument".to_string());
        }
        // SAFETY: non-null, from mosaic_pipeline_new / _open.
        let t = unsafe { &(*pipeline).pipeline }.odom_from_world();
        let (v, q) = (t.translation.vector, t.rotation.quaternion());
        // SAFETY: non-null, 3 and 4 doubles by the caller's contract.
        unsafe {
            std::ptr::copy_nonoverlapping([v.x, v.y, v.z].as_ptr(), t_m, 3);
            std::ptr::copy_nonoverlapping([q.w, q.i, q.j, q.k].as_ptr(), q_wxyz, 4);
        }
        Ok(0)
    })
}

/// `mosaic_pipeline_last_window`: a window was written.
pub const MOSAIC_WINDOW: c_int = 1;
/// `mosaic_pipeline_last_window`: no window has been run yet.
pub const MOSAIC_NO_WINDOW: c_int = 0;

/// Writes the last window the network ran on into `*out` (`mosaic.h`): [`MOSAIC_WINDOW`],
/// [`MOSAIC_NO_WINDOW`] before the first, or [`MOSAIC_ERROR`]. Allocates nothing.
///
/// # Safety
/// `pipeline` comes from [`mosaic_pipeline_new`] or [`mosaic_pipeline_open`]; `out` points to
/// a `MosaicWindow`.
#[no_mangle]
pub unsafe extern "C" fn mosaic_pipeline_last_window(pipeline: *const MosaicPipeline, out: *mut MosaicWindow) -> c_int {
    guarded(MOSAIC_ERROR, || {
        if pipeline.is_null() || out.is_null() {
            return Err("mosaic_pipeline_last_window: a null argument".to_string());
        }
        // SAFETY: non-null, from mosaic_pipeline_new / _open.
        let p = unsafe { &(*pipeline).pipeline };
        let Some(w) = p.last_window() else { return Ok(MOSAIC_NO_WINDOW) };
        let window = MosaicWindow {
            t_end_ns: w.t_end_ns,
            weights: w.weights,
            mismatch: w.mismatch,
            psi0_rad: w.psi0_rad,
            windows: p.counters().windows,
        };
        // SAFETY: non-null, points to a MosaicWindow by the caller's contract.
        unsafe { out.write(window) };
        Ok(MOSAIC_WINDOW)
    })
}

/// The status document of `mosaic_pipeline_status_json`.
pub fn status_json(p: &MosaicPipeline) -> String {
    let pipe = &p.pipeline;
    let o = &p.options;
    let path = |p: &Path| p.display().to_string();
    // The anchor settings apply (and are reported) only with online adaptation's anchors.
    let anchored = o.adapt_checkpoint.is_some() && !o.has(MOSAIC_ADAPT_NO_ANCHORS);
    serde_json::json!({
        "version": env!("CARGO_PKG_VERSION"),
        "options": {
            "bundle_dir": path(&o.bundle_dir),
            "carrier": o.carrier,
            "imu_rate_hz": o.imu_rate_hz,
            "inference_thread": o.has(MOSAIC_INFERENCE_THREAD),
            "zero_velocity": pipe.config().zero_velocity.enabled_for(pipe.config().carrier),
            "keep_stance_segments": !pipe.config().zero_velocity.skip_segments_with_stance,
            "yaw_average": !o.has(MOSAIC_NO_YAW_AVERAGE),
            "ort_threads": o.ort_threads.max(1),
            "adapter": o.adapter.as_deref().map(path),
            "adapt_checkpoint": o.adapt_checkpoint.as_deref().map(path),
            "adapt_anchors": o.adapt_checkpoint.is_some().then(|| !o.has(MOSAIC_ADAPT_NO_ANCHORS)),
            "adapt_anchor_every": anchored.then_some(o.adapt_anchor_every),
            // As written (0.6, not the f64 widening of the f32 nearest it, 0.6000000238418579).
            "adapt_anchor_tolerance": anchored.then(|| o.adapt_anchor_tolerance.to_string().parse::<f64>().ok()).flatten(),
            "adapt_anchor_per_carrier": anchored.then(|| o.has(MOSAIC_ADAPT_ANCHOR_PER_CARRIER)),
            "adapter_provenance": p.adapter_provenance.as_deref().and_then(|t| serde_json::from_str::<serde_json::Value>(t).ok()),
        },
        "phase": match pipe.phase() { Phase::Initialising => "initialising", Phase::Running => "running" },
        "init_problem": pipe.init_problem().map(|e| e.to_string()),
        "gyro_units_suspect": pipe.gyro_units_problem().map(|e| e.to_string()),
        "counters": pipe.counters(),
        "last_window": pipe.last_window(),
        "resampler": p.resampler.as_ref().map(Resampler::counters),
        "inference_worker": p.worker.as_ref().map(InferenceWorker::counters),
        "adaptation": p.online.as_ref().map(|(a, f)| a.status(f)),
    })
    .to_string()
}

/// Writes the status as JSON into `buf[..len]` (`mosaic.h`); returns the length it needs.
///
/// # Safety
/// `pipeline` comes from [`mosaic_pipeline_new`]; `buf` points to `len` writable bytes (or is
/// null with `len` 0).
#[no_mangle]
pub unsafe extern "C" fn mosaic_pipeline_status_json(
    pipeline: *const MosaicPipeline,
    buf: *mut c_char,
    len: usize,
) -> usize {
    guarded(0, || {
        if pipeline.is_null() || (buf.is_null() && len > 0) {
            return Err("mosaic_pipeline_status_json: a null argument".to_string());
        }
        // SAFETY: non-null, from mosaic_pipeline_new.
        let doc = status_json(unsafe { &*pipeline });
        if len > 0 {
            let n = doc.len().min(len - 1);
            // SAFETY: `buf` has `len` bytes and n + 1 <= len.
            unsafe {
                std::ptr::copy_nonoverlapping(doc.as_ptr(), buf.cast::<u8>(), n);
                buf.add(n).write(0);
            }
        }
        Ok(doc.len())
    })
}

/// Frees a pipeline (`mosaic.h`).
///
/// # Safety
/// `pipeline` comes from [`mosaic_pipeline_new`] and is not used again, or is null.
#[no_mangle]
pub unsafe extern "C" fn mosaic_pipeline_free(pipeline: *mut MosaicPipeline) {
    if !pipeline.is_null() {
        // SAFETY: from Box::into_raw in mosaic_pipeline_new, freed once by the caller's contract.
        let _ = catch_unwind(AssertUnwindSafe(|| drop(unsafe { Box::from_raw(pipeline) })));
    }
}

/// This library's version (`mosaic.h`), e.g. "0.1.0".
#[no_mangle]
pub extern "C" fn mosaic_version() -> *const c_char {
    static VERSION: &CStr = match CStr::from_bytes_with_nul(concat!(env!("CARGO_PKG_VERSION"), "\0").as_bytes()) {
        Ok(v) => v,
        Err(_) => c"",
    };
    VERSION.as_ptr()
}

/// The last error on this thread (`mosaic.h`).
#[no_mangle]
pub extern "C" fn mosaic_last_error() -> *const c_char {
    LAST_ERROR.try_with(|e| e.borrow().as_ptr()).unwrap_or(c"".as_ptr())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `Options::default()` is what `mosaic_options_init` writes, field for field (the strings
    /// aside: the C defaults leave them null).
    #[test]
    fn rust_defaults_are_the_c_defaults() {
        let mut c = std::mem::MaybeUninit::<MosaicOptions>::zeroed();
        // SAFETY: a whole MosaicOptions of writable bytes.
        let c = unsafe {
            mosaic_options_init(c.as_mut_ptr(), std::mem::size_of::<MosaicOptions>());
            c.assume_init()
        };
        let d = Options::default();
        assert_eq!(c.struct_size, OPTIONS_SIZE);
        assert!(c.bundle_dir.is_null() && c.carrier.is_null() && c.ort_library.is_null());
        assert!(c.adapter_path.is_null() && c.adapt_checkpoint.is_null());
        assert_eq!((c.imu_rate_hz, c.flags, c.ort_threads), (d.imu_rate_hz, d.flags, d.ort_threads));
        assert_eq!(c.adapt_round_interval_s, d.adapt_round_interval_s);
        assert_eq!((c.adapt_anchor_every, c.adapt_anchor_tolerance), (d.adapt_anchor_every, d.adapt_anchor_tolerance));
        assert_eq!((d.adapt_anchor_every, d.adapt_anchor_tolerance), (1, 0.6));
        assert_eq!(Options::new("b", "drone"), Options { bundle_dir: "b".into(), carrier: "drone".into(), ..d });
    }
}
