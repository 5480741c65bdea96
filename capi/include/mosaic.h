/* MosaicIMU Edge: C interface of the pose pipeline (network through ONNX Runtime + clone-window
 * EKF), for C and C++ deployment binaries (C++: mosaic.hpp wraps it). Link with -lmosaic_edge
 * (libmosaic_edge.so or .a from `cargo build --release -p mosaic-capi`, in target/release/; or
 * `make install-capi PREFIX=...` and pkg-config's mosaic_edge / mosaic_edge_static). ONNX
 * Runtime is loaded at run time from `ort_library`, else MOSAIC_ORT_LIB, else
 * .ort/libonnxruntime.so.1.32.0 in an ancestor of the working directory or of the executable
 * (an installed tree: pkg-config --variable=ort_library mosaic_edge).
 *
 * Units and frames: time in ns (the IMU's monotonic clock); specific force in m/s^2 and angular
 * rate in rad/s, both in the IMU's body frame (a still IMU reads about +9.81 on its up axis);
 * poses in the filter's world frame (z up, gravity along -z, yaw 0 at the start).
 *
 * One pipeline per thread: the calls on one handle must not run concurrently. Pushing a sample
 * allocates nothing. The threads the library starts (the inference thread, the adaptation
 * thread) run at nice 10 and take the CPU affinity of the thread that opens the pipeline: pin
 * that thread before mosaic_pipeline_open (sched_setaffinity) to pin them with it. No call
 * unwinds into C: an internal failure is reported as an error. mosaic_pipeline_free waits for a
 * window in flight on the inference thread, or the adaptation round in progress, and stops the
 * thread. */
#ifndef MOSAIC_H
#define MOSAIC_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* An opaque pipeline handle. */
typedef struct MosaicPipeline MosaicPipeline;

/* One pose estimate. */
typedef struct MosaicPose {
    /* Time of the sample the pose is at, ns. */
    int64_t t_ns;
    /* Position, world frame (z up), m. */
    double p_w_m[3];
    /* Attitude R_B^W (body to world) as a unit quaternion, w x y z. */
    double q_wb_wxyz[4];
    /* Velocity, world frame, m/s. */
    double v_w_mps[3];
    /* 1-sigma of the position error per world axis, m (the filter's covariance). */
    double p_sigma_m[3];
    /* 1 when a network window update was applied at this sample, else 0. */
    uint8_t updated;
} MosaicPose;

/* The last window the network ran on: the router's view of the carrier, for monitoring a domain
 * shift on device (a mismatch that stays high says the carrier is not the one expected, or moves
 * unlike anything the model was trained on). */
typedef struct MosaicWindow {
    /* Time of the window's last sample, ns. */
    int64_t t_end_ns;
    /* Routing weights: vehicle, pedestrian, quadruped, drone (they sum to 1). */
    float weights[4];
    /* 1 - the expected carrier's weight: the mismatch score on-device adaptation ranks windows
     * by. */
    float mismatch;
    /* Yaw of the window's L0 frame in the world frame, rad. */
    double psi0_rad;
    /* Windows the network has run on so far (the status's counters.windows). */
    uint64_t windows;
} MosaicWindow;

/* Flags of mosaic_pipeline_new and MosaicOptions.flags. */
/* Run the network on an inference thread of its own (at nice 10, below the pushing thread), as
 * `mosaic serve` does: a push then costs the filter only, a window is handed over at its due
 * sample and its result applied at a later push (a few samples later at 200 Hz). Without it the
 * network runs inside the push at each window's due sample, as `mosaic serve --inline` and
 * `mosaic replay` do. */
#define MOSAIC_INFERENCE_THREAD 1u
/* No zero-velocity updates (`--no-zupt`; by default pedestrians and quadrupeds get them while
 * the IMU reads still; a walker riding a train reads still at speed). */
#define MOSAIC_NO_ZUPT 2u
/* Keep the network's segment updates over a segment in which a zero-velocity update was applied
 * (`--keep-stance-segments`; by default such segments are left to the zero-velocity updates). */
#define MOSAIC_KEEP_STANCE_SEGMENTS 4u
/* Run every window as given, without the yaw averaging the bundle's manifest asks for
 * (`--no-yaw-average`). */
#define MOSAIC_NO_YAW_AVERAGE 8u
/* Online adaptation without the bundle's source anchors (`mosaic serve --no-anchors`): no
 * rehearsal of the base's training domains and no source guard, for a domain far from them (a
 * vehicle the base model was not trained on), where the guard refuses most rounds. Needs
 * MosaicOptions.adapt_checkpoint (mosaic_pipeline_open refuses it without). */
#define MOSAIC_ADAPT_NO_ANCHORS 16u
/* Online adaptation's anchor guard also holds each source carrier's anchors alone to
 * MosaicOptions.adapt_anchor_tolerance, not only their mean (`mosaic serve --anchor-per-carrier`:
 * stricter, fewer rounds kept). Needs adapt_checkpoint, and the anchors (not with
 * MOSAIC_ADAPT_NO_ANCHORS). */
#define MOSAIC_ADAPT_ANCHOR_PER_CARRIER 32u

/* Everything mosaic_pipeline_open reads. Fill it with mosaic_options_init(&o, sizeof o) first,
 * then set the fields: a library built from another mosaic.h refuses a struct_size that is not
 * its own. */
typedef struct MosaicOptions {
    /* sizeof(MosaicOptions) of the caller's header, set by mosaic_options_init. */
    uint32_t struct_size;
    /* The model bundle folder, e.g. "models/mosaic-v1" (its manifest and graphs are verified).
     * Required. */
    const char *bundle_dir;
    /* The expected carrier: "vehicle", "pedestrian", "quadruped" or "drone". Required. */
    const char *carrier;
    /* The IMU's output data rate, Hz: 0 (or the bundle's rate, 200 Hz) feeds the samples as they
     * come; another rate resamples them onto the model's grid (see mosaic_pipeline_new). */
    double imu_rate_hz;
    /* libonnxruntime.so; NULL: MOSAIC_ORT_LIB, then .ort/ found upwards (see the top). */
    const char *ort_library;
    /* 0, or MOSAIC_INFERENCE_THREAD, MOSAIC_NO_ZUPT, MOSAIC_KEEP_STANCE_SEGMENTS,
     * MOSAIC_NO_YAW_AVERAGE, MOSAIC_ADAPT_NO_ANCHORS and MOSAIC_ADAPT_ANCHOR_PER_CARRIER or-ed
     * together. */
    uint32_t flags;
    /* ONNX Runtime intra-op threads (1 or 2 on a 2-core board, at most 16); 0: one. */
    uint32_t ort_threads;
    /* An adapter for the bundle (a checkpoint of `mosaic adapt`, or a raw theta file of the
     * bundle's theta_len floats), as `mosaic serve --adapter`; NULL: the base model. */
    const char *adapter_path;
    /* Online adaptation (README, "On-device adaptation"): a checkpoint file that an adaptation
     * thread (at nice 10) writes atomically after each round it keeps, and resumes from when it
     * exists; NULL: no online adaptation. The windows the network runs are labelled from the
     * reference velocities given to mosaic_pipeline_push_reference; each round trains the
     * adapter on the 64 buffered windows the router finds least like the expected carrier, keeps
     * the result only if held-back and source-domain windows did not get worse, and the push
     * swaps a kept adapter in between windows. With MOSAIC_INFERENCE_THREAD each window's
     * result comes back with what the adaptation trains on, and kept adapters go to the
     * inference thread's network, which swaps them in before its next window. adapter_path must
     * be NULL. */
    const char *adapt_checkpoint;
    /* Least time between the starts of two adaptation rounds, s; 0: back to back (a core busy
     * with training). mosaic_options_init: 1.25, a round per new window. */
    double adapt_round_interval_s;
    /* Online adaptation with the source anchors: one anchor step after every this-many target
     * steps, 0: the anchors only guard (`mosaic serve --anchor-every`). mosaic_options_init: 1. */
    uint32_t adapt_anchor_every;
    /* Online adaptation with the source anchors: the guard refuses a round whose anchor loss is
     * more than this above its first round's, in the train-step graph's loss units, 0 or more
     * (`mosaic serve --anchor-tolerance`). mosaic_options_init: 0.6.
     * mosaic_pipeline_open refuses either changed from mosaic_options_init's value without
     * adapt_checkpoint or with MOSAIC_ADAPT_NO_ANCHORS, where it would do nothing. */
    float adapt_anchor_tolerance;
} MosaicOptions;

/* Return values of mosaic_pipeline_push. */
#define MOSAIC_POSE 1     /* a pose was written to *out */
#define MOSAIC_NO_POSE 0  /* initialising, or the sample was dropped (counted; see the status) */
#define MOSAIC_ERROR (-1) /* a null argument or an internal failure: mosaic_last_error() says which */

/* Opens the model bundle folder `bundle_dir` (e.g. "models/mosaic-v1"; its manifest and graphs
 * are verified) for the expected carrier `carrier` ("vehicle", "pedestrian", "quadruped" or
 * "drone"). `imu_rate_hz` is the IMU's output data rate: 0 (or the bundle's rate, 200 Hz) feeds
 * the samples as they come; another rate resamples them onto the model's 200 Hz grid as
 * `mosaic serve --imu-rate-hz` does, and a push then gives the pose of the last grid sample it
 * completes (MOSAIC_NO_POSE when it completes none). `ort_library` may be NULL (see above).
 * `flags`: 0, or MOSAIC_* flags or-ed together (above). Returns NULL on error, with the reason in
 * mosaic_last_error(). The other options (an adapter, online adaptation, threads) are
 * mosaic_pipeline_open's. */
MosaicPipeline *mosaic_pipeline_new(const char *bundle_dir, const char *carrier, double imu_rate_hz,
                                    const char *ort_library, uint32_t flags);

/* Sets *options to the defaults: adapt_round_interval_s 1.25, every other field 0 or NULL, and
 * struct_size to `struct_size`, which is sizeof(MosaicOptions) as the caller's header has it:
 * call mosaic_options_init(&o, sizeof o). At most struct_size bytes are written, so a struct
 * from an older, smaller header is not overrun (and mosaic_pipeline_open refuses it). */
void mosaic_options_init(MosaicOptions *options, size_t struct_size);

/* Opens a pipeline as mosaic_pipeline_new does, with everything MosaicOptions holds (an adapter,
 * the filter flags, the ONNX Runtime threads). Returns NULL on error, with the reason in
 * mosaic_last_error() (a missing or wrong adapter file names the file). */
MosaicPipeline *mosaic_pipeline_open(const MosaicOptions *options);

/* Feeds one IMU sample. Returns MOSAIC_POSE, MOSAIC_NO_POSE or MOSAIC_ERROR. Bad samples (NaN,
 * a reading beyond any IMU's range, a timestamp that does not advance) are dropped and counted,
 * not errors. A sample more than 50 ms after the one before is held until the next one and
 * dropped either way: stamped ahead when the next one comes between the two
 * (counters.dropped_stamped_ahead), else the first after a gap (counters.dropped_after_gap).
 * While one is held, counters.held_unresolved is 1. */
int mosaic_pipeline_push(MosaicPipeline *pipeline, int64_t t_ns, const double acc_mps2[3],
                         const double gyro_rps[3], MosaicPose *out);

/* Starts the filter from a known state instead of waiting for a still half-second (a car that is
 * already driving, a drone launched in flight, a walker who never stands still): the IMU body's
 * attitude R_B^W (q_wb_wxyz, w x y z, normalised; a norm off 1 by more than 0.1 is an error),
 * velocity v_w_mps (m/s) and position p_w_m (m) in the world frame the poses will be in (z up,
 * gravity along -z), at t_ns on the IMU's clock; the biases start at zero. Push the samples after
 * t_ns: samples at or before it, pushed next, are dropped and counted apart from bad input
 * (counters.dropped_before_initial_state; with imu_rate_hz off the model's rate the resampled grid
 * lags the input by the low-pass's delay, so a state given at an input sample's time drops one or
 * two grid samples). May be called again to restart.
 * `mosaic replay` starts sequences whose meta.json says `"init": "reference"` this way, from the
 * first ground-truth row. Returns 0, or MOSAIC_ERROR (a null argument, a non-finite value). */
int mosaic_pipeline_init_state(MosaicPipeline *pipeline, int64_t t_ns, const double q_wb_wxyz[4],
                               const double v_w_mps[3], const double p_w_m[3]);

/* Return values of mosaic_pipeline_push_reference. */
#define MOSAIC_REFERENCE_KEPT 1    /* kept for labelling */
#define MOSAIC_REFERENCE_REFUSED 0 /* non-finite, or not after the previous one (counted) */

/* Feeds online adaptation one reference sample: the IMU body's velocity v_w_mps (m/s) and yaw
 * yaw_rad (rad, ZYX) in the reference's world frame (any frame with z up: LiDAR-inertial
 * odometry, RTK GNSS, motion capture), at t_ns on the IMU's clock, in time order. At 4 Hz or
 * faster (a window with a reference gap over 0.25 s is not trained on); it may arrive up to 3 s
 * after the IMU samples it belongs to. Returns MOSAIC_REFERENCE_KEPT, MOSAIC_REFERENCE_REFUSED
 * or MOSAIC_ERROR (a null argument, or a pipeline without adapt_checkpoint). Allocates nothing. */
int mosaic_pipeline_push_reference(MosaicPipeline *pipeline, int64_t t_ns, const double v_w_mps[3],
                                   double yaw_rad);

/* After the stream (the vehicle parked, the run over): `rounds` more online adaptation rounds on
 * the buffered windows, then the adaptation thread ends, as `mosaic serve --adapt-final-rounds`
 * (a car adapted from its first 30 s took 60 such rounds). Kept adapters are checkpointed to
 * adapt_checkpoint, which a pipeline opened on it next starts from. Blocks until the rounds are
 * done (at most 60 s + 30 s a round): call it from a thread that may wait, not a real-time one.
 * 0 rounds ends the adaptation after the round in progress. Returns the rounds run, or
 * MOSAIC_ERROR: a null pipeline, one without adapt_checkpoint, an adaptation thread that has
 * ended already (a second call), fewer buffered training windows than a round needs (the
 * thread is then stopped), or the time ran out (the thread is asked to stop). */
int mosaic_pipeline_adapt_final_rounds(MosaicPipeline *pipeline, uint32_t rounds);

/* The world-to-odometry transform: t_m[3] (m) and q_wxyz[4] (a unit quaternion, w x y z). A
 * pose in the odometry frame is p_o = R(q) p_w_m + t_m, attitude q * q_wb_wxyz: the world frame
 * moved by every correction the filter has applied (segment and zero-velocity updates, a restart,
 * mosaic_pipeline_init_state), so that the odometry-frame pose never jumps and drifts instead,
 * for a controller (ROS REP-105's odom beside map). The identity until the first correction;
 * read it after each push to follow the pose in both frames. Returns 0, or MOSAIC_ERROR on a
 * null argument. Allocates nothing. */
int mosaic_pipeline_odom_from_world(const MosaicPipeline *pipeline, double t_m[3], double q_wxyz[4]);

/* Return values of mosaic_pipeline_last_window. */
#define MOSAIC_WINDOW 1    /* a window was written to *out */
#define MOSAIC_NO_WINDOW 0 /* no window has been run yet */

/* Writes the last window the network ran on (inline, or applied from the inference thread) into
 * *out. Returns MOSAIC_WINDOW, MOSAIC_NO_WINDOW or MOSAIC_ERROR. Allocates nothing: it may be
 * called after every push. */
int mosaic_pipeline_last_window(const MosaicPipeline *pipeline, MosaicWindow *out);

/* Writes the pipeline's status as a JSON object (NUL-terminated) into buf[0..len): the library's
 * version, what it was opened with ("options": the bundle, carrier, rate, flags, threads, adapter
 * and its provenance), the phase, why it is still initialising, whether the gyroscope looks like
 * it is not in rad/s, every counter, the last window ("last_window", as MosaicWindow, null before
 * the first), the resampler's and the inference thread's counters, and online adaptation's
 * ("adaptation": rounds run and kept, windows ingested, the adapter version in use, the feed's
 * counters, the last round's report) (each null without it). Returns the length the document
 * needs, without the NUL; the document is complete when that is less than `len` (call with len 0
 * to size the buffer; with online adaptation the document changes as its thread runs rounds, so
 * size it again when the return is not less than `len`). Returns 0 on error. */
size_t mosaic_pipeline_status_json(const MosaicPipeline *pipeline, char *buf, size_t len);

/* Frees a pipeline (NULL is allowed). */
void mosaic_pipeline_free(MosaicPipeline *pipeline);

/* This library's version, e.g. "0.1.0" (a static string). */
const char *mosaic_version(void);

/* The last error on this thread, NUL-terminated, or "" when there was none. Valid until the next
 * call into this library on the same thread. */
const char *mosaic_last_error(void);

#ifdef __cplusplus
}
#endif

#endif /* MOSAIC_H */
