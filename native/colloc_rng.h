/* Counter-based RNG keyed on (seed, frame, particle); docs/tracker-kernel.md. Internal header. */
#ifndef COLLOC_RNG_H
#define COLLOC_RNG_H

#include <stdint.h>

static inline uint32_t colloc_mix32(uint32_t x)
{
    x ^= x >> 16;
    x *= 0x7feb352dU;
    x ^= x >> 15;
    x *= 0x846ca68bU;
    x ^= x >> 16;
    return x;
}

static inline uint32_t colloc_frame_key(uint32_t seed, uint32_t frame)
{
    return colloc_mix32(colloc_mix32(seed ^ 0x9e3779b9U) ^ frame);
}

static inline uint32_t colloc_particle_key(uint32_t fkey, uint32_t g)
{
    return colloc_mix32(fkey ^ (g * 0x85ebca6bU));
}

static inline uint32_t colloc_draw(uint32_t pkey, uint32_t k)
{
    return colloc_mix32(pkey + k * 0x9e3779b9U);
}

static inline float colloc_uniform(uint32_t h)
{
    return (float)(h >> 8) * 0x1p-24f;
}

/* Irwin-Hall over the four bytes: exact in integers, mean 0, variance 1. */
static inline float colloc_normal(uint32_t h)
{
    const int32_t sum = (int32_t)((h & 0xffU) + ((h >> 8) & 0xffU) + ((h >> 16) & 0xffU) + (h >> 24));
    return (float)(sum - 510) * 0x1.bb688cp-8f;
}

#endif
