/* Counter-based RNG keyed on (seed, frame, particle); docs/tracker-kernel.md. Internal header. */
#ifndef COLLOC_RNG_H
#define COLLOC_RNG_H

#include <stdint.h>

/* the constants, also used by the AVX2 predict loop (colloc_predict.c) */
#define COLLOC_MIX_M1 0x7feb352dU
#define COLLOC_MIX_M2 0x846ca68bU
#define COLLOC_GOLDEN 0x9e3779b9U
#define COLLOC_KEY_MUL 0x85ebca6bU
#define COLLOC_UNIFORM_SCALE 0x1p-24f
#define COLLOC_NORMAL_SCALE 0x1.bb688cp-8f /* 1 / sqrt(4 * (256^2 - 1) / 12) */

static inline uint32_t colloc_mix32(uint32_t x)
{
    x ^= x >> 16;
    x *= COLLOC_MIX_M1;
    x ^= x >> 15;
    x *= COLLOC_MIX_M2;
    x ^= x >> 16;
    return x;
}

static inline uint32_t colloc_frame_key(uint32_t seed, uint32_t frame)
{
    return colloc_mix32(colloc_mix32(seed ^ COLLOC_GOLDEN) ^ frame);
}

static inline uint32_t colloc_particle_key(uint32_t fkey, uint32_t g)
{
    return colloc_mix32(fkey ^ (g * COLLOC_KEY_MUL));
}

static inline uint32_t colloc_draw(uint32_t pkey, uint32_t k)
{
    return colloc_mix32(pkey + k * COLLOC_GOLDEN);
}

static inline float colloc_uniform(uint32_t h)
{
    return (float)(h >> 8) * COLLOC_UNIFORM_SCALE;
}

/* Irwin-Hall over the four bytes: exact in integers, mean 0, variance 1. */
static inline float colloc_normal(uint32_t h)
{
    const int32_t sum = (int32_t)((h & 0xffU) + ((h >> 8) & 0xffU) + ((h >> 16) & 0xffU) + (h >> 24));
    return (float)(sum - 510) * COLLOC_NORMAL_SCALE;
}

#endif
