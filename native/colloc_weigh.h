/* Internal: the weight step's pixel tests (colloc_weigh.c). Not part of the public API. */
#ifndef COLLOC_WEIGH_H
#define COLLOC_WEIGH_H

#include <stddef.h>
#include <stdint.h>

#include "colloc_pf.h"

/* hit[i] = 1 where particle i passes all 2P tests, else 0, for i in [0, n); returns the count.
 * classes: the target's class table (colloc_pf_classes: bit 0 top colour, bit 1 bottom).
 * max_level caps the instruction set: 0 portable, 1 AVX2, 2 AVX-512F (same results).
 * map_buf (map_cap bytes; NULL: never) holds the class map when the test pixels' box fits. */
uint32_t colloc_weigh(const colloc_image *img, const uint8_t *classes, uint32_t n,
                      const float *x, const float *y, const float *s, uint32_t *hit,
                      int max_level, uint8_t *map_buf, size_t map_cap);

/* The best level compiled in and supported by this CPU (0, 1 or 2). */
int colloc_weigh_simd_level(void);

#endif
