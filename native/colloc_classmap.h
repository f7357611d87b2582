/* Internal: the class map of the weight step (colloc_classmap.c). Not part of the public API. */
#ifndef COLLOC_CLASSMAP_H
#define COLLOC_CLASSMAP_H

#include <stddef.h>
#include <stdint.h>

#include "colloc_pf.h"

/* The pixel tests of colloc_weigh through a class map built in buf (cap bytes): 1 with hit[]
 * and *hits set, or 0 (nothing written to hit) when the box of the test pixels does not fit.
 * level: 0 portable, >= 1 AVX2 (already capped to the CPU). */
int colloc_classmap_weigh(const colloc_image *img, const uint8_t *classes, uint32_t n,
                          const float *x, const float *y, const float *s, uint32_t *hit,
                          int level, uint8_t *buf, size_t cap, uint32_t *hits);

#endif
