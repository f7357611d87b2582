/* Internal: pixel coordinates and LUT indices, as the pixel tests compute them. */
#ifndef COLLOC_PIXEL_H
#define COLLOC_PIXEL_H

#include <stdint.h>

/* floor() to int for |v| < 2^31, exact: truncate, then step down for negative non-integers. */
static inline int32_t floor_i(float v)
{
    const int32_t i = (int32_t)v;
    return i - (v < (float)i);
}

static inline uint32_t lut_index(const uint8_t *px)
{
    return ((uint32_t)(px[0] >> 3) << 10) | ((uint32_t)(px[1] >> 3) << 5) | (uint32_t)(px[2] >> 3);
}

#endif
