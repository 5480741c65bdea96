/* Streams a canonical imu.csv through the C interface (at IMU_RATE_HZ, with FLAGS, a push every
 * US_PER_SAMPLE microseconds, with the adapter ADAPTER, when given) and writes the poses as TUM
 * lines, in the format of `mosaic replay`'s trajectory.tum; prints the status JSON on stdout and
 * the layout of MosaicOptions on stderr. A run with no adapter and no flag but
 * MOSAIC_INFERENCE_THREAD opens with mosaic_pipeline_new, any other with mosaic_pipeline_open.
 * With MOSAIC_TEST_ADAPT_CHECKPOINT set it adapts online, from the reference velocities of the
 * CSV MOSAIC_TEST_REFERENCE (t_ns,v_x_mps,v_y_mps,v_z_mps,yaw_rad; each row pushed before the
 * first IMU sample at or after its time), and pushes a NaN and an out-of-order reference that
 * must be refused, and with MOSAIC_TEST_FINAL_ROUNDS runs that many rounds after the stream
 * (mosaic_pipeline_adapt_final_rounds); MOSAIC_TEST_ADAPT_ANCHOR_EVERY and
 * MOSAIC_TEST_ADAPT_ANCHOR_TOLERANCE, when set, give the anchor settings. With
 * MOSAIC_TEST_INIT_STATE ("t_ns,q_w,q_x,q_y,q_z,v_x,v_y,v_z,p_x,p_y,p_z") the filter starts
 * from that state (mosaic_pipeline_init_state) instead of waiting to be still.
 * Also checks the error paths: a null argument, a bundle that is not there, an unknown carrier, a
 * negative rate, an unknown flag, a short status buffer, null options, a struct_size of another
 * header, a missing carrier, too many threads, a missing adapter, a file that is not one, and
 * online adaptation's settings without it, or the anchors' without the anchors. Used
 * by capi/tests/c_abi.rs. */
#define _POSIX_C_SOURCE 199309L /* nanosleep */
#include <stddef.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "mosaic.h"

int main(int argc, char **argv) {
    if (argc < 5 || argc > 9) {
        fprintf(stderr,
                "usage: %s BUNDLE_DIR CARRIER IMU_CSV OUT_TUM [IMU_RATE_HZ [FLAGS [US_PER_SAMPLE [ADAPTER]]]]\n",
                argv[0]);
        return 2;
    }
    double imu_rate_hz = argc > 5 ? atof(argv[5]) : 0.0;
    uint32_t flags = argc > 6 ? (uint32_t)strtoul(argv[6], NULL, 0) : 0u;
    /* Pacing: microseconds between pushes (0: as fast as it goes). */
    long us_per_sample = argc > 7 ? atol(argv[7]) : 0;
    struct timespec pace = {us_per_sample / 1000000, (us_per_sample % 1000000) * 1000};
    const char *adapter = argc > 8 ? argv[8] : NULL;
    fprintf(stderr, "MosaicOptions: size %zu, adapter_path at %zu\n", sizeof(MosaicOptions),
            offsetof(MosaicOptions, adapter_path));
    const char *adapt_checkpoint = getenv("MOSAIC_TEST_ADAPT_CHECKPOINT");
    FILE *ref = NULL;
    if (adapt_checkpoint != NULL) {
        const char *ref_path = getenv("MOSAIC_TEST_REFERENCE");
        ref = ref_path != NULL ? fopen(ref_path, "r") : NULL;
        if (ref == NULL) {
            fprintf(stderr, "MOSAIC_TEST_ADAPT_CHECKPOINT needs the reference CSV MOSAIC_TEST_REFERENCE\n");
            return 2;
        }
    }
    MosaicPipeline *p;
    if (adapter == NULL && adapt_checkpoint == NULL && (flags & ~MOSAIC_INFERENCE_THREAD) == 0) {
        p = mosaic_pipeline_new(argv[1], argv[2], imu_rate_hz, NULL, flags);
    } else {
        MosaicOptions options;
        mosaic_options_init(&options, sizeof options);
        options.bundle_dir = argv[1];
        options.carrier = argv[2];
        options.imu_rate_hz = imu_rate_hz;
        options.flags = flags;
        options.adapter_path = adapter;
        options.adapt_checkpoint = adapt_checkpoint;
        if (getenv("MOSAIC_TEST_ADAPT_ANCHOR_EVERY") != NULL) {
            options.adapt_anchor_every = (uint32_t)atol(getenv("MOSAIC_TEST_ADAPT_ANCHOR_EVERY"));
        }
        if (getenv("MOSAIC_TEST_ADAPT_ANCHOR_TOLERANCE") != NULL) {
            options.adapt_anchor_tolerance = (float)atof(getenv("MOSAIC_TEST_ADAPT_ANCHOR_TOLERANCE"));
        }
        p = mosaic_pipeline_open(&options);
    }
    if (p == NULL) {
        fprintf(stderr, "opening the pipeline: %s\n", mosaic_last_error());
        return 1;
    }
    const char *init = getenv("MOSAIC_TEST_INIT_STATE");
    if (init != NULL) {
        long long t0_ns;
        double q0[4], v0[3], p0[3];
        if (sscanf(init, "%lld,%lf,%lf,%lf,%lf,%lf,%lf,%lf,%lf,%lf,%lf", &t0_ns, &q0[0], &q0[1], &q0[2], &q0[3],
                   &v0[0], &v0[1], &v0[2], &p0[0], &p0[1], &p0[2]) != 11) {
            fprintf(stderr, "MOSAIC_TEST_INIT_STATE: 11 comma-separated numbers\n");
            return 2;
        }
        if (mosaic_pipeline_init_state(p, (int64_t)t0_ns, q0, v0, p0) != 0) {
            fprintf(stderr, "mosaic_pipeline_init_state: %s\n", mosaic_last_error());
            return 1;
        }
    }
    MosaicWindow window;
    if (mosaic_pipeline_last_window(p, &window) != MOSAIC_NO_WINDOW) {
        fprintf(stderr, "a window before any sample\n");
        return 3;
    }
    FILE *in = fopen(argv[3], "r");
    FILE *out = fopen(argv[4], "w");
    if (in == NULL || out == NULL) {
        fprintf(stderr, "cannot open %s or %s\n", argv[3], argv[4]);
        return 1;
    }
    char line[512];
    if (fgets(line, sizeof line, in) == NULL) { /* the header */
        fprintf(stderr, "%s is empty\n", argv[3]);
        return 1;
    }
    long long t_ns;
    double acc_mps2[3], gyro_rps[3];
    long samples = 0, poses = 0, refs_kept = 0, refs_refused = 0;
    MosaicPose pose;
    /* The next reference row, read ahead (have_ref 0: none left). */
    long long r_t_ns = 0;
    double r_v[3], r_yaw = 0.0;
    char ref_line[256];
    int have_ref = ref != NULL && fgets(ref_line, sizeof ref_line, ref) != NULL && /* the header */
                   fgets(ref_line, sizeof ref_line, ref) != NULL &&
                   sscanf(ref_line, "%lld,%lf,%lf,%lf,%lf", &r_t_ns, &r_v[0], &r_v[1], &r_v[2], &r_yaw) == 5;
    while (fgets(line, sizeof line, in) != NULL) {
        if (sscanf(line, "%lld,%lf,%lf,%lf,%lf,%lf,%lf", &t_ns, &acc_mps2[0], &acc_mps2[1], &acc_mps2[2],
                   &gyro_rps[0], &gyro_rps[1], &gyro_rps[2]) != 7) {
            fprintf(stderr, "%s: bad row %ld\n", argv[3], samples + 1);
            return 1;
        }
        while (have_ref && r_t_ns <= t_ns) {
            int k = mosaic_pipeline_push_reference(p, (int64_t)r_t_ns, r_v, r_yaw);
            if (k == MOSAIC_ERROR) {
                fprintf(stderr, "mosaic_pipeline_push_reference: %s\n", mosaic_last_error());
                return 1;
            }
            refs_kept += k == MOSAIC_REFERENCE_KEPT;
            refs_refused += k == MOSAIC_REFERENCE_REFUSED;
            have_ref = fgets(ref_line, sizeof ref_line, ref) != NULL &&
                       sscanf(ref_line, "%lld,%lf,%lf,%lf,%lf", &r_t_ns, &r_v[0], &r_v[1], &r_v[2], &r_yaw) == 5;
        }
        int r = mosaic_pipeline_push(p, (int64_t)t_ns, acc_mps2, gyro_rps, &pose);
        if (r == MOSAIC_ERROR) {
            fprintf(stderr, "mosaic_pipeline_push: %s\n", mosaic_last_error());
            return 1;
        }
        if (r == MOSAIC_POSE) {
            fprintf(out, "%.9f %.9f %.9f %.9f %.9f %.9f %.9f %.9f\n", (double)pose.t_ns * 1e-9, pose.p_w_m[0],
                    pose.p_w_m[1], pose.p_w_m[2], pose.q_wb_wxyz[1], pose.q_wb_wxyz[2], pose.q_wb_wxyz[3],
                    pose.q_wb_wxyz[0]);
            poses++;
        }
        samples++;
        if (us_per_sample > 0) {
            nanosleep(&pace, NULL);
        }
    }
    fclose(in);
    fclose(out);
    double v_nan[3] = {0.0, 0.0, 0.0};
    v_nan[2] = strtod("nan", NULL);
    if (ref != NULL) {
        fclose(ref);
        /* A NaN, and a reference before the last one: refused and counted, not errors. */
        if (mosaic_pipeline_push_reference(p, (int64_t)t_ns, v_nan, 0.0) != MOSAIC_REFERENCE_REFUSED ||
            mosaic_pipeline_push_reference(p, 0, acc_mps2, 0.0) != MOSAIC_REFERENCE_REFUSED) {
            fprintf(stderr, "a bad reference was not refused\n");
            return 3;
        }
        fprintf(stderr, "references: %ld kept, %ld refused\n", refs_kept, refs_refused);
        /* MOSAIC_TEST_MIN_ROUNDS: wait (60 s at most) until the adaptation thread has run that
         * many rounds; after the stream they train on the buffer alone. */
        long min_rounds = getenv("MOSAIC_TEST_MIN_ROUNDS") != NULL ? atol(getenv("MOSAIC_TEST_MIN_ROUNDS")) : 0;
        struct timespec poll = {0, 50000000};
        for (int i = 0; i < 1200; i++) {
            char doc[16384];
            mosaic_pipeline_status_json(p, doc, sizeof doc);
            const char *at = strstr(doc, "\"rounds\":");
            if (at == NULL || atol(at + strlen("\"rounds\":")) >= min_rounds) {
                break;
            }
            nanosleep(&poll, NULL);
        }
        /* MOSAIC_TEST_FINAL_ROUNDS: that many more rounds, then the adaptation ends; a second
         * call finds it ended. */
        if (getenv("MOSAIC_TEST_FINAL_ROUNDS") != NULL) {
            uint32_t asked = (uint32_t)atol(getenv("MOSAIC_TEST_FINAL_ROUNDS"));
            int ran = mosaic_pipeline_adapt_final_rounds(p, asked);
            if (ran == MOSAIC_ERROR) {
                fprintf(stderr, "the final rounds failed: %s\n", mosaic_last_error());
                return 3;
            }
            fprintf(stderr, "final rounds: %d of %u\n", ran, asked);
            if (mosaic_pipeline_adapt_final_rounds(p, 1) != MOSAIC_ERROR ||
                strstr(mosaic_last_error(), "ended already") == NULL) {
                fprintf(stderr, "final rounds after the adaptation ended were not an error: %s\n",
                        mosaic_last_error());
                return 3;
            }
        }
    } else if (mosaic_pipeline_push_reference(p, (int64_t)t_ns, acc_mps2, 0.0) != MOSAIC_ERROR ||
               strstr(mosaic_last_error(), "no online adaptation") == NULL) {
        fprintf(stderr, "a reference without online adaptation was not an error: %s\n", mosaic_last_error());
        return 3;
    } else if (mosaic_pipeline_adapt_final_rounds(p, 1) != MOSAIC_ERROR ||
               strstr(mosaic_last_error(), "no online adaptation") == NULL ||
               mosaic_pipeline_adapt_final_rounds(NULL, 1) != MOSAIC_ERROR) {
        fprintf(stderr, "final rounds without online adaptation were not an error: %s\n", mosaic_last_error());
        return 3;
    }
    if (mosaic_pipeline_last_window(p, &window) == MOSAIC_WINDOW) {
        fprintf(stderr, "last window: %lld %.9g %.9g %.9g %.9g %.9g %.17g %llu\n", (long long)window.t_end_ns,
                window.weights[0], window.weights[1], window.weights[2], window.weights[3], window.mismatch,
                window.psi0_rad, (unsigned long long)window.windows);
    }
    if (mosaic_pipeline_last_window(NULL, &window) != MOSAIC_ERROR) {
        fprintf(stderr, "a null pipeline's window was not an error\n");
        return 3;
    }
    /* Sized with len 0, then written; with online adaptation the document changes while its
     * thread runs rounds, so one that grew in between is sized and written again. */
    size_t cap = mosaic_pipeline_status_json(p, NULL, 0) + 1, need = 0;
    char *status = NULL;
    for (int tries = 0; cap > 1 && tries < 100; tries++) {
        char *grown = realloc(status, cap);
        if (grown == NULL) {
            break;
        }
        status = grown;
        need = mosaic_pipeline_status_json(p, status, cap);
        if (need < cap) {
            break;
        }
        cap = need + 1;
    }
    if (status == NULL || need == 0 || need >= cap || strlen(status) != need) {
        fprintf(stderr, "status: %s\n", mosaic_last_error());
        return 1;
    }
    printf("%s\n", status);
    /* A buffer too short gets a NUL-terminated prefix and the length it needed. */
    char small[8];
    size_t need_small = mosaic_pipeline_status_json(p, small, sizeof small);
    if (need_small < sizeof small || strlen(small) != sizeof small - 1 || strncmp(small, status, sizeof small - 1) != 0) {
        fprintf(stderr, "a short status buffer was not truncated\n");
        return 3;
    }
    /* A bad initial state is refused and leaves the pipeline as it was. */
    double q_zero[4] = {0.0, 0.0, 0.0, 0.0}, q_nan[4] = {1.0, 0.0, 0.0, 0.0};
    q_nan[3] = strtod("nan", NULL);
    if (mosaic_pipeline_init_state(p, (int64_t)t_ns, q_zero, acc_mps2, acc_mps2) != MOSAIC_ERROR ||
        strstr(mosaic_last_error(), "norm") == NULL ||
        mosaic_pipeline_init_state(p, (int64_t)t_ns, q_nan, acc_mps2, acc_mps2) != MOSAIC_ERROR ||
        strstr(mosaic_last_error(), "non-finite") == NULL) {
        fprintf(stderr, "a bad initial state was not refused: %s\n", mosaic_last_error());
        return 3;
    }
    if (mosaic_pipeline_push(NULL, 0, acc_mps2, gyro_rps, &pose) != MOSAIC_ERROR ||
        strstr(mosaic_last_error(), "null") == NULL) {
        fprintf(stderr, "a null pipeline was not an error: %s\n", mosaic_last_error());
        return 3;
    }
    mosaic_pipeline_free(p);
    mosaic_pipeline_free(NULL);
    MosaicPipeline *missing = mosaic_pipeline_new("/nonexistent-bundle", "drone", 0.0, NULL, 0u);
    if (missing != NULL || strstr(mosaic_last_error(), "nonexistent-bundle") == NULL) {
        fprintf(stderr, "a missing bundle was not an error: %s\n", mosaic_last_error());
        return 3;
    }
    MosaicPipeline *wrong = mosaic_pipeline_new(argv[1], "submarine", 0.0, NULL, 0u);
    if (wrong != NULL || strstr(mosaic_last_error(), "unknown carrier") == NULL) {
        fprintf(stderr, "an unknown carrier was not an error: %s\n", mosaic_last_error());
        return 3;
    }
    MosaicPipeline *negative = mosaic_pipeline_new(argv[1], "drone", -400.0, NULL, 0u);
    if (negative != NULL || strstr(mosaic_last_error(), "imu_rate_hz") == NULL) {
        fprintf(stderr, "a negative rate was not an error: %s\n", mosaic_last_error());
        return 3;
    }
    MosaicPipeline *unknown = mosaic_pipeline_new(argv[1], "drone", 0.0, NULL, 0x8000u);
    if (unknown != NULL || strstr(mosaic_last_error(), "unknown bits") == NULL) {
        fprintf(stderr, "an unknown flag was not an error: %s\n", mosaic_last_error());
        return 3;
    }
    if (mosaic_pipeline_open(NULL) != NULL || strstr(mosaic_last_error(), "null") == NULL) {
        fprintf(stderr, "null options were not an error: %s\n", mosaic_last_error());
        return 3;
    }
    /* Each case: the defaults with the bundle and carrier, one field wrong, and what the error
     * must say. */
    struct {
        size_t struct_size_less;
        const char *carrier;
        uint32_t ort_threads;
        const char *adapter_path;
        uint32_t flags;
        const char *adapt_checkpoint;
        double adapt_round_interval_s;
        uint32_t adapt_anchor_every;
        float adapt_anchor_tolerance;
        const char *says;
    } bad[] = {
        {8, "drone", 0, NULL, 0, NULL, 1.25, 1, 0.6f, "struct_size"},
        {0, NULL, 0, NULL, 0, NULL, 1.25, 1, 0.6f, "carrier is null"},
        {0, "drone", 1000, NULL, 0, NULL, 1.25, 1, 0.6f, "ort_threads"},
        {0, "drone", 0, "/nonexistent-adapter.ckpt", 0, NULL, 1.25, 1, 0.6f, "nonexistent-adapter.ckpt"},
        {0, "drone", 0, argv[3], 0, NULL, 1.25, 1, 0.6f, "not an adapter checkpoint"},
        {0, "drone", 0, argv[3], 0, "/tmp/mosaic-c-unused.ckpt", 1.25, 1, 0.6f, "leave adapter_path out"},
        {0, "drone", 0, NULL, 0, "/tmp/mosaic-c-unused.ckpt", -1.0, 1, 0.6f, "adapt_round_interval_s"},
        {0, "drone", 0, NULL, MOSAIC_ADAPT_NO_ANCHORS, NULL, 1.25, 1, 0.6f,
         "MOSAIC_ADAPT_NO_ANCHORS is a setting of online adaptation: give adapt_checkpoint"},
        {0, "drone", 0, NULL, MOSAIC_ADAPT_ANCHOR_PER_CARRIER, NULL, 1.25, 1, 0.6f,
         "MOSAIC_ADAPT_ANCHOR_PER_CARRIER is a setting of online adaptation"},
        {0, "drone", 0, NULL, 0, NULL, 1.25, 0, 0.6f, "adapt_anchor_every is a setting of online adaptation"},
        {0, "drone", 0, NULL, MOSAIC_ADAPT_NO_ANCHORS, "/tmp/mosaic-c-unused.ckpt", 1.25, 1, 0.3f,
         "adapt_anchor_tolerance would do nothing with MOSAIC_ADAPT_NO_ANCHORS"},
        {0, "drone", 0, NULL, 0, "/tmp/mosaic-c-unused.ckpt", 1.25, 1, -1.0f, "adapt_anchor_tolerance -1"},
    };
    for (size_t i = 0; i < sizeof bad / sizeof bad[0]; i++) {
        MosaicOptions options;
        mosaic_options_init(&options, sizeof options - bad[i].struct_size_less);
        options.bundle_dir = argv[1];
        options.carrier = bad[i].carrier;
        options.ort_threads = bad[i].ort_threads;
        options.adapter_path = bad[i].adapter_path;
        options.flags = bad[i].flags;
        options.adapt_checkpoint = bad[i].adapt_checkpoint;
        options.adapt_round_interval_s = bad[i].adapt_round_interval_s;
        options.adapt_anchor_every = bad[i].adapt_anchor_every;
        options.adapt_anchor_tolerance = bad[i].adapt_anchor_tolerance;
        if (mosaic_pipeline_open(&options) != NULL || strstr(mosaic_last_error(), bad[i].says) == NULL) {
            fprintf(stderr, "bad options %zu were not refused with \"%s\": %s\n", i, bad[i].says,
                    mosaic_last_error());
            return 3;
        }
    }
    /* A struct from an older, smaller header: init writes no byte past its size. */
    {
        MosaicOptions options;
        memset(&options, 0xa5, sizeof options);
        size_t older = offsetof(MosaicOptions, adapt_checkpoint);
        mosaic_options_init(&options, older);
        const unsigned char *tail = (const unsigned char *)&options + older;
        for (size_t k = 0; k < sizeof options - older; k++) {
            if (tail[k] != 0xa5) {
                fprintf(stderr, "mosaic_options_init wrote past the %zu bytes it was given\n", older);
                return 3;
            }
        }
        if (options.struct_size != older || mosaic_pipeline_open(&options) != NULL ||
            strstr(mosaic_last_error(), "struct_size") == NULL) {
            fprintf(stderr, "an older header's options were not refused: %s\n", mosaic_last_error());
            return 3;
        }
    }
    char version[64];
    snprintf(version, sizeof version, "\"version\":\"%s\"", mosaic_version());
    if (strlen(mosaic_version()) == 0 || strstr(status, version) == NULL) {
        fprintf(stderr, "mosaic_version() \"%s\" is not the status's\n", mosaic_version());
        return 3;
    }
    free(status);
    fprintf(stderr, "%ld samples, %ld poses\n", samples, poses);
    return 0;
}
