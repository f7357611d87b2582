/* Quick timing of colloc_pf_step on a synthetic 640x480 frame (not a test; `make bench`).
 * Prints ns per particle per frame for a tracked target and for an absent (lost) one. */
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "colloc_pf.h"

static double now_s(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

static int by_value(const void *a, const void *b)
{
    const double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

static double run(uint32_t n, int present, int frames)
{
    const uint32_t w = 640, h = 480;
    uint8_t *img = malloc((size_t)w * h * 3);
    uint16_t *lut = calloc(COLLOC_LUT_SIZE, sizeof *lut);
    /* state, scratch and work at page offsets 0, 2048 and 1024 (colloc_pf.h: 4K aliasing) */
    const size_t pages = (sizeof(float) * 5 * n + 4095) / 4096 + 1;
    uint8_t *arena = aligned_alloc(4096, 4096 * (3 * pages + 1));
    float *state = (float *)(void *)arena;
    float *scratch = (float *)(void *)(arena + 4096 * pages + 2048);
    uint32_t *cum = (uint32_t *)(void *)(arena + 4096 * 2 * pages + 1024);
    uint8_t lost = 1;
    double det[COLLOC_DET_FIELDS];
    for (size_t i = 0; i < (size_t)w * h * 3; ++i) {
        img[i] = (uint8_t)((i * 2654435761u) >> 24); /* busy background */
    }
    lut[(0u << 10) | (31u << 5) | 0u] = 1; /* pure green: top */
    lut[(0u << 10) | (0u << 5) | 31u] = 2; /* pure red: bottom */
    if (present) {
        for (uint32_t y = 160; y < 320; ++y) {
            for (uint32_t x = 300; x < 330; ++x) {
                uint8_t *p = img + ((size_t)y * w + x) * 3;
                p[0] = 0;
                p[1] = y < 240 ? 255 : 0;
                p[2] = y < 240 ? 0 : 255;
            }
        }
    }
    /* PFParams.for_particles(n) defaults (colloc/tracker/params.py) */
    colloc_pf_params prm = {4.0f, 8.0f, 1.0f, 0.95f, 0.05f, 3.0f, 120.0f, 0.05f, 25.0f, 0.01f,
                            n <= 524287u ? 4096u : (uint32_t)(0x7fffffffu / n), 1};
    const colloc_image im = {img, w, h, (size_t)w * 3};
    const uint16_t top = 1, bottom = 2;
    colloc_pf_init(&prm, 1, 1, n, w, h, state, &lost);
    for (int f = 0; f < 20; ++f) {
        colloc_pf_step(&prm, 1, (uint32_t)f, 1, n, &im, lut, &top, &bottom, state, scratch, cum,
                       &lost, det);
    }
    double *dt = malloc(sizeof(double) * (size_t)frames);
    for (int f = 0; f < frames; ++f) {
        const double t0 = now_s();
        colloc_pf_step(&prm, 1, (uint32_t)(f + 20), 1, n, &im, lut, &top, &bottom, state,
                       scratch, cum, &lost, det);
        dt[f] = now_s() - t0;
    }
    qsort(dt, (size_t)frames, sizeof *dt, by_value);
    const double best = dt[0], median = dt[frames / 2];
    printf("N=%6u %-7s lost=%d hit=%.3f spread=%6.1f  %.2f ns/particle (median of %d; best "
           "%.2f)\n", n, present ? "present" : "absent", lost, det[4], det[2],
           median / n * 1e9, frames, best / n * 1e9);
    free(dt);
    free(img);
    free(lut);
    free(arena);
    return median;
}

int main(int argc, char **argv)
{
    /* `bench LEVEL [MAP]`: cap the pixel tests' instruction set (0 portable, 1 AVX2, 2 AVX-512F);
     * MAP 0 turns the class map off */
    if (argc > 1) {
        colloc_pf_simd(atoi(argv[1]));
    }
    if (argc > 2) {
        colloc_pf_classmap(atoi(argv[2]));
    }
    printf("SIMD level: %d, class map %s\n", colloc_pf_simd(-1),
           colloc_pf_classmap(-1) ? "on" : "off");
    run(4096, 1, 1000);
    run(4096, 0, 1000);
    run(65536, 1, 200);
    run(65536, 0, 200);
    return 0;
}
