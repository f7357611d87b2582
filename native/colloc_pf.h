/* colloc colour-pair particle filter: the C API. docs/tracker-kernel.md is the specification.
 *
 * This header is also the single source of the CFFI cdef: everything between the CDEF markers
 * must stay plain declarations that pycparser can read (no macros, no inline bodies).
 */
#ifndef COLLOC_PF_H
#define COLLOC_PF_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* CDEF-BEGIN */
typedef enum {
    COLLOC_OK = 0,
    COLLOC_ERR_NULL = 1,       /* a required pointer is NULL */
    COLLOC_ERR_SIZE = 2,       /* a count or image dimension is zero or too large */
    COLLOC_ERR_PARAM = 3       /* a parameter is out of range */
} colloc_status;

/* Fill out[0..count) with draw(particle_key(frame_key(seed, frame), g0 + i), k). */
colloc_status colloc_rng_fill(uint32_t seed, uint32_t frame, uint32_t g0, uint32_t count,
                              uint32_t k, uint32_t *out);
/* CDEF-END */

#ifdef __cplusplus
}
#endif

#endif
