/* colloc colour-pair particle filter kernel. Specification: docs/tracker-kernel.md. */
#include "colloc_pf.h"

#include <stddef.h>

#include "colloc_rng.h"

colloc_status colloc_rng_fill(uint32_t seed, uint32_t frame, uint32_t g0, uint32_t count,
                              uint32_t k, uint32_t *out)
{
    if (out == NULL) {
        return COLLOC_ERR_NULL;
    }
    const uint32_t fkey = colloc_frame_key(seed, frame);
    for (uint32_t i = 0; i < count; ++i) {
        out[i] = colloc_draw(colloc_particle_key(fkey, g0 + i), k);
    }
    return COLLOC_OK;
}
