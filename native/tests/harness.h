/* What the timing harnesses share (bench_colloc_pf.c, ab_colloc_pf.c; not tests): a clock, a
 * sort order, the synthetic scene, the Python defaults and the page-placed buffers. */
#ifndef COLLOC_HARNESS_H
#define COLLOC_HARNESS_H

#include <stdint.h>
#include <stdlib.h>
#include <time.h>

#include "colloc_pf.h"

enum { SCENE_W = 640, SCENE_H = 480 };

static inline double now_s(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

static inline int by_value(const void *a, const void *b)
{
    const double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

/* A busy SCENE_W x SCENE_H background and, when present, a green-over-red landmark; lut
 * (COLLOC_LUT_SIZE, zeroed) gets pure green as bit 1 (top) and pure red as bit 2 (bottom). */
static inline void scene_fill(uint8_t *img, uint16_t *lut, int present)
{
    for (size_t i = 0; i < (size_t)SCENE_W * SCENE_H * 3; ++i) {
        img[i] = (uint8_t)((i * 2654435761u) >> 24);
    }
    lut[(0u << 10) | (31u << 5) | 0u] = 1;
    lut[(0u << 10) | (0u << 5) | 31u] = 2;
    for (uint32_t y = 160; present && y < 320; ++y) {
        for (uint32_t x = 300; x < 330; ++x) {
            uint8_t *p = img + ((size_t)y * SCENE_W + x) * 3;
            p[0] = 0;
            p[1] = y < 240 ? 255 : 0;
            p[2] = y < 240 ? 0 : 255;
        }
    }
}

/* PFParams.for_particles(n) defaults (colloc/tracker/params.py) */
static inline colloc_pf_params harness_params(uint32_t n)
{
    const colloc_pf_params p = {4.0f, 8.0f, 1.0f, 0.95f, 0.05f, 3.0f, 60.0f, 0.05f, 25.0f, 0.01f,
                                n <= 524287u ? 4096u : (uint32_t)(0x7fffffffu / n), 1,
                                0.25f, 4};
    return p;
}

/* state (t targets), scratch and work for n particles at page offsets 0, 2048 and 1024
 * (colloc_pf.h: 4K aliasing), in one arena to free. */
typedef struct {
    uint8_t *arena;
    float *state, *scratch;
    uint32_t *work;
} placed_buffers;

static inline placed_buffers placed_alloc(uint32_t t, uint32_t n)
{
    const size_t pages = (sizeof(float) * 5 * n + 4095) / 4096 + 1;
    const size_t state_pages = (sizeof(float) * 5 * n * t + 4095) / 4096;
    placed_buffers b;
    b.arena = aligned_alloc(4096, 4096 * (state_pages + 2 * pages + 1));
    b.state = (float *)(void *)b.arena;
    b.scratch = (float *)(void *)(b.arena + 4096 * state_pages + 2048);
    b.work = (uint32_t *)(void *)(b.arena + 4096 * (state_pages + pages) + 1024);
    return b;
}

#endif
