/* Internal: the two running scans of a step (colloc_scan.c). Not part of the public API. */
#ifndef COLLOC_SCAN_H
#define COLLOC_SCAN_H

#include <stdint.h>

/* In place: hit flags (0/1) -> inclusive prefix sum of the weights w_lo + dw * hit (exact
 * while the total stays below 2^32; the caller keeps it below 2^31). */
void colloc_cumulate(uint32_t n, uint32_t w_lo, uint32_t dw, uint32_t *cum, int max_level);

/* In place: v[i] = max(v[0..i]). */
void colloc_running_max(uint32_t n, uint32_t *v, int max_level);

#endif
