/* Internal: the weight step's pixel tests (colloc_weigh.c). Not part of the public API. */
#ifndef COLLOC_WEIGH_H
#define COLLOC_WEIGH_H

#include <stdint.h>

#include "colloc_pf.h"

/* hit[i] = 1 where particle i passes all 2P tests, else 0, for i in [0, n); returns the count.
 * allow_simd = 0 forces the portable scalar loop (same results). */
uint32_t colloc_weigh(const colloc_image *img, const uint16_t *lut, uint16_t top,
                      uint16_t bottom, uint32_t n, const float *x, const float *y,
                      const float *s, uint32_t *hit, int allow_simd);

/* 1 when the AVX2 path is compiled in and the CPU has AVX2. */
int colloc_weigh_simd_available(void);

#endif
