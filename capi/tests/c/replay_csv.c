/* Streams a canonical imu.csv through the C interface (at IMU_RATE_HZ, with FLAGS, a push every
 * US_PER_SAMPLE microseconds, when given) and writes the poses as TUM lines, in the format of
 * `mosaic replay`'s trajectory.tum; prints the status JSON on stdout. Also checks the error paths:
 * a null argument, a bundle that is not there, an unknown carrier, a negative rate, an unknown
 * flag, a short status buffer. Used by capi/tests/c_abi.rs. */
#define _POSIX_C_SOURCE 199309L /* nanosleep */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "mosaic.h"

int main(int argc, char **argv) {
    if (argc < 5 || argc > 8) {
        fprintf(stderr, "usage: %s BUNDLE_DIR CARRIER IMU_CSV OUT_TUM [IMU_RATE_HZ [FLAGS [US_PER_SAMPLE]]]\n",
                argv[0]);
        return 2;
    }
    double imu_rate_hz = argc > 5 ? atof(argv[5]) : 0.0;
    uint32_t flags = argc > 6 ? (uint32_t)strtoul(argv[6], NULL, 0) : 0u;
    /* Pacing: microseconds between pushes (0: as fast as it goes). */
    long us_per_sample = argc > 7 ? atol(argv[7]) : 0;
    struct timespec pace = {us_per_sample / 1000000, (us_per_sample % 1000000) * 1000};
    MosaicPipeline *p = mosaic_pipeline_new(argv[1], argv[2], imu_rate_hz, NULL, flags);
    if (p == NULL) {
        fprintf(stderr, "mosaic_pipeline_new: %s\n", mosaic_last_error());
        return 1;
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
    long samples = 0, poses = 0;
    MosaicPose pose;
    while (fgets(line, sizeof line, in) != NULL) {
        if (sscanf(line, "%lld,%lf,%lf,%lf,%lf,%lf,%lf", &t_ns, &acc_mps2[0], &acc_mps2[1], &acc_mps2[2],
                   &gyro_rps[0], &gyro_rps[1], &gyro_rps[2]) != 7) {
            fprintf(stderr, "%s: bad row %ld\n", argv[3], samples + 1);
            return 1;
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
    size_t need = mosaic_pipeline_status_json(p, NULL, 0);
    char *status = malloc(need + 1);
    if (status == NULL || mosaic_pipeline_status_json(p, status, need + 1) != need || strlen(status) != need) {
        fprintf(stderr, "status: %s\n", mosaic_last_error());
        return 1;
    }
    printf("%s\n", status);
    free(status);
    /* A buffer too short gets a NUL-terminated prefix and the length it needed. */
    char small[8];
    if (mosaic_pipeline_status_json(p, small, sizeof small) != need || strlen(small) != sizeof small - 1) {
        fprintf(stderr, "a short status buffer was not truncated\n");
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
    MosaicPipeline *unknown = mosaic_pipeline_new(argv[1], "drone", 0.0, NULL, 0x10u);
    if (unknown != NULL || strstr(mosaic_last_error(), "unknown bits") == NULL) {
        fprintf(stderr, "an unknown flag was not an error: %s\n", mosaic_last_error());
        return 3;
    }
    fprintf(stderr, "%ld samples, %ld poses\n", samples, poses);
    return 0;
}
