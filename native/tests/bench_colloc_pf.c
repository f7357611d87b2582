/* Quick timing of colloc_pf_step on a synthetic 640x480 frame (not a test; `make bench`).
 * Prints ns per particle per frame for a tracked target and for an absent (lost) one. */
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>

#include "harness.h"

static double run(uint32_t n, int present, int frames)
{
    const uint32_t w = SCENE_W, h = SCENE_H;
    uint8_t *img = malloc((size_t)w * h * 3);
    uint16_t *lut = calloc(COLLOC_LUT_SIZE, sizeof *lut);
    uint8_t *classes = malloc(COLLOC_CLASS_BYTES);
    const placed_buffers buf = placed_alloc(1, n);
    float *state = buf.state, *scratch = buf.scratch;
    uint32_t *cum = buf.work;
    uint8_t lost = 1;
    double det[COLLOC_DET_FIELDS];
    scene_fill(img, lut, present);
    colloc_pf_params prm = harness_params(n);
    const colloc_image im = {img, w, h, (size_t)w * 3};
    const uint16_t top = 1, bottom = 2;
    colloc_pf_classes(lut, 1, &top, &bottom, classes);
    colloc_pf_init(&prm, 1, 1, n, w, h, state, &lost);
    for (int f = 0; f < 20; ++f) {
        colloc_pf_step(&prm, 1, (uint32_t)f, 1, n, &im, classes, state, scratch, cum, &lost,
                       det);
    }
    double *dt = malloc(sizeof(double) * (size_t)frames);
    for (int f = 0; f < frames; ++f) {
        const double t0 = now_s();
        colloc_pf_step(&prm, 1, (uint32_t)(f + 20), 1, n, &im, classes, state, scratch, cum,
                       &lost, det);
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
    free(classes);
    free(buf.arena);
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
