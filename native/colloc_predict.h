/* Internal: step 1 of docs/tracker-kernel.md, predict (colloc_predict.c). Not part of the public
 * API. */
#ifndef COLLOC_PREDICT_H
#define COLLOC_PREDICT_H

#include <stdint.h>

#include "colloc_pf.h"

/* One target's n particles, g0 its first global index: state rows `in` -> `out` (both SoA, 5
 * rows of n). max_level caps the instruction set as in colloc_weigh (same results). */
void colloc_predict(const colloc_pf_params *p, uint32_t fkey, uint32_t g0, uint32_t n,
                    int is_lost, float w, float h, const float *in, float *out, int max_level);

#endif
