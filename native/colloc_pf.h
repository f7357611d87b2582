/* colloc colour-pair particle filter: the C API. docs/tracker-kernel.md is the specification.
 *
 * This header is also the single source of the CFFI cdef: everything between the CDEF markers
 * must stay plain declarations that pycparser can read (no macros, no inline bodies).
 */
#ifndef COLLOC_PF_H
#define COLLOC_PF_H

#include <stddef.h>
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

/* Shared constants (colloc/tracker/params.py holds the same; a test checks they agree). */
enum {
    COLLOC_LUT_SIZE = 32768,   /* index (b >> 3) << 10 | (g >> 3) << 5 | (r >> 3) */
    COLLOC_N_DRAWS = 9,        /* n_x n_y n_vx n_vy n_s u_reseed u_x u_y u_s */
    COLLOC_STATE_ROWS = 5,     /* x y vx vy s */
    COLLOC_DET_FIELDS = 9,     /* u v spread_px scale_px hit_fraction detected cxx cxy cyy */
    COLLOC_PATTERN_POINTS = 4,
    COLLOC_MAX_IMAGE_SIDE = 1048576,
    COLLOC_CLASS_BYTES = 32832, /* one target's class table: COLLOC_LUT_SIZE entries, then 64 pad */
    COLLOC_SEARCH_MAX_SIDE = 16383 /* grid points a side beyond which the search is skipped */
};

/* The test-pixel pattern (px, py) pairs, in units of the scale s. */
extern const float colloc_pf_pattern[8];
/* Guards that keep the float -> int pixel arithmetic exact and in range. */
extern const float colloc_pf_max_scale_px;

/* Tunables, float32 as every backend uses them (PFParams cast to float32). */
typedef struct {
    float sigma_pos_px;
    float sigma_pos_lost_px;
    float sigma_vel_px;
    float velocity_damping;
    float sigma_scale_rel;
    float scale_min_px;
    float scale_max_px;
    float reseed_fraction;
    float spread_threshold_px;
    float min_hit_fraction;
    uint32_t weight_hi;
    uint32_t weight_lo;
    /* the global search while lost (spec "Search"; appended, so that builds before it read the
     * same leading fields): search_fraction 0 turns it off; else search_step_px in [1, 4096] */
    float search_fraction;
    uint32_t search_step_px;
} colloc_pf_params;

/* A BGR8 image: 3 bytes per pixel, rows row_stride bytes apart (row_stride >= 3 * width). */
typedef struct {
    const uint8_t *pixels;
    uint32_t width;
    uint32_t height;
    size_t row_stride;
} colloc_image;

/* Fill out[0..count) with draw(particle_key(frame_key(seed, frame), g0 + i), k). */
colloc_status colloc_rng_fill(uint32_t seed, uint32_t frame, uint32_t g0, uint32_t count,
                              uint32_t k, uint32_t *out);

/* SIMD pixel tests on x86-64 (identical results): level caps the instruction set, 0 portable,
 * 1 AVX2, 2 AVX-512F (the default); -1 only queries. Returns the level in use (capped by the
 * CPU). Process-wide; for tests and benchmarks. */
int colloc_pf_simd(int level);

/* The class map of the weight step (a tracked target's box classified once per frame; same
 * results): 1 on (the default), 0 off (direct tests only); -1 only queries. Returns the setting.
 * Process-wide; for tests and benchmarks. */
int colloc_pf_classmap(int enable);

/* Step 3 alone, for tests: systematic resampling indices of target t on frame `frame` from
 * integer weights (each >= 1, sum < 2^31). work: 2 * n + 1 uint32; src: n uint32 out. */
colloc_status colloc_pf_resample_indices(uint32_t seed, uint32_t frame, uint32_t t, uint32_t n,
                                         const uint32_t *weights, uint32_t *work,
                                         uint32_t *src);

/* Check params for the given particle count (also done by init and step). */
colloc_status colloc_pf_check_params(const colloc_pf_params *params, uint32_t particles);

/* The targets' class tables, built once per configuration from the colour LUT (COLLOC_LUT_SIZE
 * colour masks) and each target's pair: classes[t * COLLOC_CLASS_BYTES + i] is 1 where lut[i]
 * has a bit of top_mask[t], | 2 where it has a bit of bottom_mask[t]; the 64 pad bytes are 0
 * (vector reads of the last entries end in them). A pixel test is then one byte read, with no
 * mask test. classes: targets * COLLOC_CLASS_BYTES bytes out. */
colloc_status colloc_pf_classes(const uint16_t *lut, uint32_t targets, const uint16_t *top_mask,
                                const uint16_t *bottom_mask, uint8_t *classes);

/* The global search of lost target t alone (what colloc_pf_step does after predict), for tests
 * and backends that search on the host: candidates from the frame and the target's class table
 * (classes: COLLOC_CLASS_BYTES), then particles t * N .. t * N + K - 1 re-drawn around them in
 * state (the target's 5 rows of N floats; only columns [0, K) are written). work: 2 * N + 1
 * uint32 (the candidates). *seeded is K, or 0 where nothing was written. */
colloc_status colloc_pf_search(const colloc_pf_params *params, uint32_t seed, uint32_t frame,
                               uint32_t t, uint32_t particles, const colloc_image *image,
                               const uint8_t *classes, uint32_t *work, float *state,
                               uint32_t *seeded);

/* Spread T x N particles uniformly over a width x height image.
 * state: T * 5 * N floats (SoA per target: x[N] y[N] vx[N] vy[N] s[N]); lost: T bytes, set 1. */
colloc_status colloc_pf_init(const colloc_pf_params *params, uint32_t seed, uint32_t targets,
                             uint32_t particles, uint32_t width, uint32_t height,
                             float *state, uint8_t *lost);

/* One frame for every target: predict, search (lost targets), weight, systematic resampling,
 * estimate.
 * classes: the T class tables from colloc_pf_classes.
 * state (T * 5 * N) and lost (T) are updated in place; scratch: 5 * N floats;
 * work: 2 * N + 1 uint32 (cumulative weights, then resampling indices);
 * det: T * COLLOC_DET_FIELDS doubles out. All buffers are the caller's; nothing is allocated.
 * Speed (not results): start state, scratch and work at different offsets within a 4 KiB page,
 * e.g. 0, 2048 and 1024 bytes. The loops store to one buffer while loading from another at
 * nearly the same index; at equal page offsets the CPU takes the loads for reads of those
 * stores and waits ("4K aliasing"; a power-of-two N puts every row at the same offset). */
colloc_status colloc_pf_step(const colloc_pf_params *params, uint32_t seed, uint32_t frame,
                             uint32_t targets, uint32_t particles, const colloc_image *image,
                             const uint8_t *classes, float *state, float *scratch,
                             uint32_t *work, uint8_t *lost, double *det);
/* CDEF-END */

#ifdef __cplusplus
}
#endif

#endif
