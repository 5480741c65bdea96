// The C program tests/c/replay_csv.c again, through the C++ wrapper mosaic.hpp: streams a
// canonical imu.csv (at IMU_RATE_HZ, with FLAGS, with the adapter ADAPTER, when given), writes the
// poses as TUM lines in the format of `mosaic replay`'s trajectory.tum, prints the status JSON on
// stdout and, on stderr, the layout of MosaicOptions, the last window and the counts, as the C
// program does. Also checks that a missing bundle and an unknown carrier throw mosaic::Error with
// the reason (and online adaptation with the inference thread), that a zero quaternion as the
// initial state, and a reference or final adaptation rounds without online adaptation throw, and
// that a moved pipeline still works. Used by capi/tests/c_abi.rs.
#include <cinttypes>
#include <cmath>
#include <cstddef>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <iostream>
#include <string>
#include <utility>

#include "mosaic.hpp"

namespace {

// An error path: `open` must throw mosaic::Error whose message contains `says`.
bool refused(const mosaic::Options &o, const std::string &says) {
    try {
        mosaic::Pipeline p(o);
    } catch (const mosaic::Error &e) {
        return std::string(e.what()).find(says) != std::string::npos;
    }
    return false;
}

} // namespace

int main(int argc, char **argv) {
    if (argc < 5 || argc > 9) {
        std::cerr << "usage: " << argv[0]
                  << " BUNDLE_DIR CARRIER IMU_CSV OUT_TUM [IMU_RATE_HZ [FLAGS [US_PER_SAMPLE [ADAPTER]]]]\n";
        return 2;
    }
    mosaic::Options o;
    o.bundle_dir = argv[1];
    o.carrier = argv[2];
    o.imu_rate_hz = argc > 5 ? std::atof(argv[5]) : 0.0;
    o.flags = argc > 6 ? static_cast<uint32_t>(std::strtoul(argv[6], nullptr, 0)) : 0u;
    if (argc > 8) {
        o.adapter_path = argv[8];
    }
    std::fprintf(stderr, "MosaicOptions: size %zu, adapter_path at %zu\n", sizeof(MosaicOptions),
                 offsetof(MosaicOptions, adapter_path));
    try {
        mosaic::Pipeline opened(o);
        // The handle moves with the object.
        mosaic::Pipeline p(std::move(opened));
        if (p.last_window()) {
            std::cerr << "a window before any sample\n";
            return 3;
        }
        const auto identity = p.odom_from_world();
        if (identity.t_m != std::array<double, 3>{0.0, 0.0, 0.0} ||
            identity.q_wxyz != std::array<double, 4>{1.0, 0.0, 0.0, 0.0}) {
            std::cerr << "the odometry frame is not the world frame before any sample\n";
            return 3;
        }
        std::ifstream in(argv[3]);
        std::FILE *out = std::fopen(argv[4], "w");
        std::string line;
        if (!in || out == nullptr || !std::getline(in, line)) {
            std::cerr << "cannot read " << argv[3] << " or write " << argv[4] << "\n";
            return 1;
        }
        long samples = 0, poses = 0;
        while (std::getline(in, line)) {
            long long t_ns = 0;
            std::array<double, 3> acc_mps2{}, gyro_rps{};
            if (std::sscanf(line.c_str(), "%lld,%lf,%lf,%lf,%lf,%lf,%lf", &t_ns, &acc_mps2[0], &acc_mps2[1],
                            &acc_mps2[2], &gyro_rps[0], &gyro_rps[1], &gyro_rps[2]) != 7) {
                std::cerr << argv[3] << ": bad row " << samples + 1 << "\n";
                return 1;
            }
            if (auto pose = p.push(static_cast<int64_t>(t_ns), acc_mps2, gyro_rps)) {
                std::fprintf(out, "%.9f %.9f %.9f %.9f %.9f %.9f %.9f %.9f\n", static_cast<double>(pose->t_ns) * 1e-9,
                             pose->p_w_m[0], pose->p_w_m[1], pose->p_w_m[2], pose->q_wb_wxyz[1], pose->q_wb_wxyz[2],
                             pose->q_wb_wxyz[3], pose->q_wb_wxyz[0]);
                poses++;
            }
            samples++;
        }
        std::fclose(out);
        // The updates moved the odometry frame off the world frame; its rotation stays a unit one.
        const auto odom = p.odom_from_world();
        double norm2 = 0.0;
        for (double c : odom.q_wxyz) {
            norm2 += c * c;
        }
        if (odom.t_m == std::array<double, 3>{0.0, 0.0, 0.0} || std::fabs(norm2 - 1.0) > 1e-9) {
            std::cerr << "the odometry frame after the updates is not a correction's\n";
            return 3;
        }
        if (auto w = p.last_window()) {
            std::fprintf(stderr, "last window: %" PRId64 " %.9g %.9g %.9g %.9g %.9g %.17g %" PRIu64 "\n", w->t_end_ns,
                         w->weights[0], w->weights[1], w->weights[2], w->weights[3], w->mismatch, w->psi0_rad,
                         w->windows);
        }
        // Each must throw mosaic::Error with `says` in its message.
        auto throws_with = [](const char *what, const char *says, auto &&call) {
            try {
                call();
                std::cerr << what << " did not throw\n";
                return false;
            } catch (const mosaic::Error &e) {
                if (std::string(e.what()).find(says) == std::string::npos) {
                    std::cerr << what << " threw: " << e.what() << "\n";
                    return false;
                }
            }
            return true;
        };
        // A zero quaternion is not an attitude; without online adaptation a reference and final
        // adaptation rounds are errors.
        if (!throws_with("a zero quaternion", "norm",
                         [&] { p.init_state(0, {0.0, 0.0, 0.0, 0.0}, {0.0, 0.0, 0.0}, {0.0, 0.0, 0.0}); }) ||
            !throws_with("a reference without online adaptation", "no online adaptation",
                         [&] { p.push_reference(0, {0.0, 0.0, 0.0}, 0.0); }) ||
            !throws_with("final rounds without online adaptation", "no online adaptation",
                         [&] { p.adapt_final_rounds(1); })) {
            return 3;
        }
        std::string status = p.status_json();
        if (status.find("\"version\":\"" + mosaic::version() + "\"") == std::string::npos) {
            std::cerr << "the status has not version " << mosaic::version() << "\n";
            return 3;
        }
        std::cout << status << "\n";
        mosaic::Options missing = o;
        missing.bundle_dir = "/nonexistent-bundle";
        mosaic::Options carrier = o;
        carrier.carrier = "submarine";
        mosaic::Options adapter = o;
        adapter.adapter_path = "/nonexistent-adapter.ckpt";
        // Online adaptation starts from its own checkpoint, not a given adapter.
        mosaic::Options both = o;
        both.adapt_checkpoint = "/tmp/mosaic-cpp-unused.ckpt";
        both.adapter_path = "/tmp/mosaic-cpp-unused-adapter.ckpt";
        if (!refused(missing, "nonexistent-bundle") || !refused(carrier, "unknown carrier") ||
            !refused(adapter, "nonexistent-adapter.ckpt") || !refused(both, "leave adapter_path out")) {
            std::cerr << "a bad option was not refused with its reason\n";
            return 3;
        }
        std::fprintf(stderr, "%ld samples, %ld poses\n", samples, poses);
    } catch (const mosaic::Error &e) {
        std::cerr << e.what() << "\n";
        return 1;
    }
    return 0;
}
