/* Internal: the global search of a lost target (colloc_search.c). Not part of the public API. */
#ifndef COLLOC_SEARCH_H
#define COLLOC_SEARCH_H

#include <stdint.h>

#include "colloc_pf.h"

/* Spec "Search": scan the target's grid (upper rows of frame's parity) for candidates (kept in cand, at most 2 * n, in scan
 * order), then re-draw particles g0 .. g0 + K - 1 around them in st (5 rows of n floats: x y vx
 * vy s; only the first K columns are written). Returns K, or 0 where nothing was written (search
 * off, a grid under 2 rows or over COLLOC_SEARCH_MAX_SIDE a side, no candidate). max_level
 * caps the instruction set as in colloc_weigh (same results). */
uint32_t colloc_search(const colloc_pf_params *p, uint32_t fkey, uint32_t frame, uint32_t g0,
                       uint32_t n, const colloc_image *img, const uint8_t *classes,
                       uint32_t *cand, float *st, int max_level);

#endif
