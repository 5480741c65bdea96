/* MosaicIMU Edge: a C++17 wrapper of mosaic.h (header only), for ROS 2 nodes and other C++
 * deployment binaries. It owns the pipeline handle (freed by the destructor, movable, not
 * copyable) and turns every error of the C interface into a mosaic::Error exception carrying
 * mosaic_last_error()'s message. Units and frames are those of mosaic.h: time in ns, specific
 * force in m/s^2 and angular rate in rad/s in the IMU's body frame, poses in the filter's world
 * frame (z up, gravity along -z, yaw 0 at the start).
 *
 * Pipeline::push and Pipeline::last_window allocate nothing (std::optional holds its value in
 * place); an exception, which allocates, is thrown only on an error. One Pipeline per thread. */
#ifndef MOSAIC_HPP
#define MOSAIC_HPP

#include <array>
#include <cstdint>
#include <memory>
#include <optional>
#include <stdexcept>
#include <string>

#include "mosaic.h"

namespace mosaic {

/* A failure of the C interface, with its message. */
class Error : public std::runtime_error {
  public:
    explicit Error(const std::string &what) : std::runtime_error(what) {}
};

/* What a pipeline opens with: MosaicOptions with owned strings. bundle_dir and carrier are
 * required; an empty ort_library or adapter_path means none (NULL in MosaicOptions). */
struct Options {
    std::string bundle_dir = "models/mosaic-v1";
    /* "vehicle", "pedestrian", "quadruped" or "drone". */
    std::string carrier;
    /* The IMU's output data rate, Hz; 0: the model's (200 Hz, no resampling). */
    double imu_rate_hz = 0.0;
    std::string ort_library;
    /* MOSAIC_INFERENCE_THREAD, MOSAIC_NO_ZUPT, MOSAIC_KEEP_STANCE_SEGMENTS,
     * MOSAIC_NO_YAW_AVERAGE, MOSAIC_ADAPT_NO_ANCHORS, MOSAIC_ADAPT_ANCHOR_PER_CARRIER. */
    uint32_t flags = 0;
    /* ONNX Runtime intra-op threads; 0: one. */
    uint32_t ort_threads = 0;
    /* An adapter checkpoint of `mosaic adapt` (or a raw theta file). */
    std::string adapter_path;
    /* Online adaptation's checkpoint (see MosaicOptions.adapt_checkpoint); empty: none. */
    std::string adapt_checkpoint;
    /* Least time between the starts of two adaptation rounds, s. */
    double adapt_round_interval_s = 1.25;
    /* With the source anchors: an anchor step after every this-many target steps (0: guard
     * only), and the guard's tolerance (see MosaicOptions). */
    uint32_t adapt_anchor_every = 1;
    float adapt_anchor_tolerance = 0.6f;
};

/* The library's version, e.g. "0.1.0". */
inline std::string version() { return mosaic_version(); }

/* One pose pipeline (network + clone-window EKF) on one IMU stream. */
class Pipeline {
  public:
    /* Opens the bundle; throws mosaic::Error (a missing bundle, an unknown carrier, a bad
     * adapter, ...). */
    explicit Pipeline(const Options &o) {
        MosaicOptions c;
        mosaic_options_init(&c, sizeof c);
        c.bundle_dir = o.bundle_dir.c_str();
        c.carrier = o.carrier.c_str();
        c.imu_rate_hz = o.imu_rate_hz;
        c.ort_library = o.ort_library.empty() ? nullptr : o.ort_library.c_str();
        c.flags = o.flags;
        c.ort_threads = o.ort_threads;
        c.adapter_path = o.adapter_path.empty() ? nullptr : o.adapter_path.c_str();
        c.adapt_checkpoint = o.adapt_checkpoint.empty() ? nullptr : o.adapt_checkpoint.c_str();
        c.adapt_round_interval_s = o.adapt_round_interval_s;
        c.adapt_anchor_every = o.adapt_anchor_every;
        c.adapt_anchor_tolerance = o.adapt_anchor_tolerance;
        p_.reset(mosaic_pipeline_open(&c));
        if (!p_) {
            throw Error(std::string("opening the pipeline: ") + mosaic_last_error());
        }
    }

    /* Feeds one sample: the pose, or nothing while initialising or when the sample was dropped
     * (counted; see status_json). Throws mosaic::Error on an internal failure. */
    std::optional<MosaicPose> push(int64_t t_ns, const std::array<double, 3> &acc_mps2,
                                   const std::array<double, 3> &gyro_rps) {
        MosaicPose pose;
        int r = mosaic_pipeline_push(p_.get(), t_ns, acc_mps2.data(), gyro_rps.data(), &pose);
        if (r == MOSAIC_ERROR) {
            throw Error(std::string("push: ") + mosaic_last_error());
        }
        if (r == MOSAIC_POSE) {
            return pose;
        }
        return std::nullopt;
    }

    /* Starts the filter from a known state (see mosaic_pipeline_init_state); throws mosaic::Error
     * on a non-finite value or a quaternion that is not one. */
    void init_state(int64_t t_ns, const std::array<double, 4> &q_wb_wxyz, const std::array<double, 3> &v_w_mps,
                    const std::array<double, 3> &p_w_m) {
        if (mosaic_pipeline_init_state(p_.get(), t_ns, q_wb_wxyz.data(), v_w_mps.data(), p_w_m.data()) != 0) {
            throw Error(std::string("init_state: ") + mosaic_last_error());
        }
    }

    /* Feeds online adaptation one reference sample (velocity in m/s and ZYX yaw in rad of the IMU
     * body, reference world frame with z up, at t_ns on the IMU's clock): true when kept, false
     * when refused (non-finite or out of order; counted). Throws mosaic::Error without online
     * adaptation. */
    bool push_reference(int64_t t_ns, const std::array<double, 3> &v_w_mps, double yaw_rad) {
        int r = mosaic_pipeline_push_reference(p_.get(), t_ns, v_w_mps.data(), yaw_rad);
        if (r == MOSAIC_ERROR) {
            throw Error(std::string("push_reference: ") + mosaic_last_error());
        }
        return r == MOSAIC_REFERENCE_KEPT;
    }

    /* After the stream: `rounds` more adaptation rounds on the buffered windows, then the
     * adaptation ends (see mosaic_pipeline_adapt_final_rounds; blocks). The rounds run; throws
     * mosaic::Error when they cannot run. */
    int adapt_final_rounds(uint32_t rounds) {
        int r = mosaic_pipeline_adapt_final_rounds(p_.get(), rounds);
        if (r == MOSAIC_ERROR) {
            throw Error(std::string("adapt_final_rounds: ") + mosaic_last_error());
        }
        return r;
    }

    /* The world-to-odometry transform (see mosaic_pipeline_odom_from_world): translation t_m and
     * rotation q_wxyz, with p_o = R(q) p_w + t. */
    struct OdomFromWorld {
        std::array<double, 3> t_m;
        std::array<double, 4> q_wxyz;
    };
    OdomFromWorld odom_from_world() const {
        OdomFromWorld t{};
        if (mosaic_pipeline_odom_from_world(p_.get(), t.t_m.data(), t.q_wxyz.data()) == MOSAIC_ERROR) {
            throw Error(std::string("odom_from_world: ") + mosaic_last_error());
        }
        return t;
    }

    /* The last window the network ran on (routing weights, mismatch), nothing before the first. */
    std::optional<MosaicWindow> last_window() const {
        MosaicWindow w;
        int r = mosaic_pipeline_last_window(p_.get(), &w);
        if (r == MOSAIC_ERROR) {
            throw Error(std::string("last_window: ") + mosaic_last_error());
        }
        if (r == MOSAIC_WINDOW) {
            return w;
        }
        return std::nullopt;
    }

    /* The status document (JSON): version, options, phase, counters, last window. Allocates.
     * With online adaptation the document changes as its thread runs rounds: one that grew
     * between sizing and writing is sized and written again. */
    std::string status_json() const {
        size_t need = mosaic_pipeline_status_json(p_.get(), nullptr, 0);
        for (int tries = 0; tries < 100 && need > 0; tries++) {
            std::string doc(need + 1, '\0');
            size_t got = mosaic_pipeline_status_json(p_.get(), &doc[0], doc.size());
            if (got > 0 && got < doc.size()) {
                doc.resize(got);
                return doc;
            }
            need = got;
        }
        throw Error(std::string("status_json: ") + (need == 0 ? mosaic_last_error() : "the document kept growing"));
    }

    /* The C handle, for calls this wrapper does not cover. */
    MosaicPipeline *get() const { return p_.get(); }

  private:
    struct Free {
        void operator()(MosaicPipeline *p) const { mosaic_pipeline_free(p); }
    };
    std::unique_ptr<MosaicPipeline, Free> p_;
};

} // namespace mosaic

#endif /* MOSAIC_HPP */
