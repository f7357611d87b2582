/* colloc colour-pair particle filter kernel. Specification: docs/tracker-kernel.md.
 *
 * Portable C11. Float arithmetic follows the spec's operation order and must be built with
 * -ffp-contract=off so that no FMA changes the rounding (parity with NumPy and Warp).
 * Per target the frame runs as: predict (state -> scratch, colloc_predict.c), weight (scratch ->
 * hits, colloc_weigh.c), prefix sum and resampling (branch-free indices, then a gather scratch
 * -> state; colloc_resample.c), estimate.
 */
#include "colloc_pf.h"

#include <math.h>
#include <stddef.h>
#include <string.h>

#include "colloc_predict.h"
#include "colloc_resample.h"
#include "colloc_rng.h"
#include "colloc_search.h"
#include "colloc_simd.h"
#include "colloc_weigh.h"

const float colloc_pf_pattern[8] = {0.0f, 0.25f, 0.0f, 0.75f, -0.25f, 0.5f, 0.25f, 0.5f};
const float colloc_pf_max_scale_px = 65536.0f;

#define INIT_FRAME 0xffffffffU

static int use_simd = 2; /* the highest level the CPU has */
static int use_map = 1;

int colloc_pf_classmap(int enable)
{
    if (enable >= 0) {
        use_map = enable != 0;
    }
    return use_map;
}

int colloc_pf_simd(int level)
{
    if (level >= 0) {
        use_simd = level;
    }
    const int best = colloc_weigh_simd_level();
    return use_simd < best ? use_simd : best;
}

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

colloc_status colloc_pf_check_params(const colloc_pf_params *p, uint32_t particles)
{
    if (p == NULL) {
        return COLLOC_ERR_NULL;
    }
    if (particles == 0) {
        return COLLOC_ERR_SIZE;
    }
    /* written as !(ok) so that NaN fails too */
    if (!(p->scale_min_px > 0.0f && p->scale_min_px < p->scale_max_px
          && p->scale_max_px <= colloc_pf_max_scale_px)) {
        return COLLOC_ERR_PARAM;
    }
    if (!(p->sigma_pos_px >= 0.0f && p->sigma_pos_lost_px >= 0.0f && p->sigma_vel_px >= 0.0f
          && p->sigma_scale_rel >= 0.0f && p->spread_threshold_px >= 0.0f)) {
        return COLLOC_ERR_PARAM;
    }
    if (!(p->sigma_pos_px <= 1e6f && p->sigma_pos_lost_px <= 1e6f && p->sigma_vel_px <= 1e6f
          && p->sigma_scale_rel <= 1e3f && p->velocity_damping >= -1e3f
          && p->velocity_damping <= 1e3f)) {
        return COLLOC_ERR_PARAM;
    }
    if (!(p->reseed_fraction >= 0.0f && p->reseed_fraction <= 1.0f)) {
        return COLLOC_ERR_PARAM;
    }
    if (!(p->min_hit_fraction >= 0.0f && p->min_hit_fraction <= 1.0f)) {
        return COLLOC_ERR_PARAM;
    }
    if (!(p->search_fraction >= 0.0f && p->search_fraction <= 1.0f)) {
        return COLLOC_ERR_PARAM;
    }
    if (p->search_fraction > 0.0f && (p->search_step_px == 0 || p->search_step_px > 4096)) {
        return COLLOC_ERR_PARAM;
    }
    if (p->weight_lo == 0 || p->weight_lo > p->weight_hi) {
        return COLLOC_ERR_PARAM;
    }
    /* the cumulative weights must stay exact in uint32 with headroom: N * W_HI < 2^31 */
    if ((uint64_t)particles * p->weight_hi >= (1ULL << 31)) {
        return COLLOC_ERR_PARAM;
    }
    return COLLOC_OK;
}

static colloc_status check_sizes(uint32_t targets, uint32_t particles, uint32_t width,
                                 uint32_t height)
{
    if (targets == 0 || particles == 0 || width == 0 || height == 0) {
        return COLLOC_ERR_SIZE;
    }
    if (width > COLLOC_MAX_IMAGE_SIDE || height > COLLOC_MAX_IMAGE_SIDE) {
        return COLLOC_ERR_SIZE;
    }
    /* global particle index g = t * N + i must not reach the resampling keys near 2^32 */
    if ((uint64_t)targets * particles >= (1ULL << 31)) {
        return COLLOC_ERR_SIZE;
    }
    return COLLOC_OK;
}

colloc_status colloc_pf_init(const colloc_pf_params *params, uint32_t seed, uint32_t targets,
                             uint32_t particles, uint32_t width, uint32_t height,
                             float *state, uint8_t *lost)
{
    if (params == NULL || state == NULL || lost == NULL) {
        return COLLOC_ERR_NULL;
    }
    colloc_status st = check_sizes(targets, particles, width, height);
    if (st != COLLOC_OK) {
        return st;
    }
    st = colloc_pf_check_params(params, particles);
    if (st != COLLOC_OK) {
        return st;
    }
    const uint32_t fkey = colloc_frame_key(seed, INIT_FRAME);
    const float w = (float)width, h = (float)height;
    const float s_min = params->scale_min_px, s_range = params->scale_max_px - params->scale_min_px;
    const size_t n = particles;
    for (uint32_t t = 0; t < targets; ++t) {
        float *x = state + (size_t)t * 5 * n;
        float *y = x + n, *vx = y + n, *vy = vx + n, *s = vy + n;
        const uint32_t g0 = t * particles;
        for (uint32_t i = 0; i < particles; ++i) {
            const uint32_t key = colloc_particle_key(fkey, g0 + i);
            x[i] = colloc_uniform(colloc_draw(key, 6)) * w;
            y[i] = colloc_uniform(colloc_draw(key, 7)) * h;
            vx[i] = 0.0f;
            vy[i] = 0.0f;
            s[i] = s_min + colloc_uniform(colloc_draw(key, 8)) * s_range;
        }
        lost[t] = 1;
    }
    return COLLOC_OK;
}

/* Step 4, estimate on the resampled set: the sums of colloc_sums (the loop vectorises; the
 * lanes are fixed, so the result does not depend on the instruction set). */
COLLOC_CLONES
static void estimate_sums(uint32_t n, const float *restrict st, colloc_sums *restrict m)
{
    const float *x = st, *y = st + n, *s = st + 4 * (size_t)n;
    const double x0 = x[0], y0 = y[0];
    double sx[COLLOC_LANES] = {0}, sy[COLLOC_LANES] = {0}, sxx[COLLOC_LANES] = {0};
    double sxy[COLLOC_LANES] = {0}, syy[COLLOC_LANES] = {0}, ss[COLLOC_LANES] = {0};
    const uint32_t nb = n - n % COLLOC_SUM_BLOCK;
    for (uint32_t i = 0; i < nb; i += COLLOC_LANES) {
        for (int l = 0; l < COLLOC_LANES; ++l) {
            const double dx = (double)x[i + l] - x0, dy = (double)y[i + l] - y0;
            sx[l] += dx;
            sy[l] += dy;
            sxx[l] += dx * dx;
            sxy[l] += dx * dy;
            syy[l] += dy * dy;
            ss[l] += (double)s[i + l];
        }
    }
    m->x0 = x0;
    m->y0 = y0;
    memcpy(m->sx, sx, sizeof sx);
    memcpy(m->sy, sy, sizeof sy);
    memcpy(m->sxx, sxx, sizeof sxx);
    memcpy(m->sxy, sxy, sizeof sxy);
    memcpy(m->syy, syy, sizeof syy);
    memcpy(m->ss, ss, sizeof ss);
    for (uint32_t i = nb; i < n; ++i) {
        colloc_sums_add_tail(m, x[i], y[i], s[i]);
    }
}

/* Mean, covariance, spread (sqrt of the largest eigenvalue) and detection from the sums. */
static void estimate_finish(const colloc_pf_params *p, uint32_t n, const colloc_sums *m,
                            uint32_t hits, double *det)
{
    const double x0 = m->x0, y0 = m->y0;
    double sx = m->sx[0], sy = m->sy[0], sxx = m->sxx[0], sxy = m->sxy[0], syy = m->syy[0];
    double ss = m->ss[0];
    for (int l = 1; l < COLLOC_LANES; ++l) {
        sx += m->sx[l];
        sy += m->sy[l];
        sxx += m->sxx[l];
        sxy += m->sxy[l];
        syy += m->syy[l];
        ss += m->ss[l];
    }
    const double inv = 1.0 / (double)n;
    const double mx = sx * inv, my = sy * inv;
    double cxx = sxx * inv - mx * mx, cyy = syy * inv - my * my;
    const double cxy = sxy * inv - mx * my;
    cxx = cxx < 0.0 ? 0.0 : cxx;
    cyy = cyy < 0.0 ? 0.0 : cyy;
    const double half_tr = 0.5 * (cxx + cyy);
    double lam = half_tr + sqrt(0.25 * (cxx - cyy) * (cxx - cyy) + cxy * cxy);
    lam = lam < 0.0 ? 0.0 : lam;
    const double spread = sqrt(lam);
    const double hit_fraction = (double)hits * inv;
    const int detected = spread <= (double)p->spread_threshold_px
                         && hit_fraction >= (double)p->min_hit_fraction;
    det[0] = x0 + mx;
    det[1] = y0 + my;
    det[2] = spread;
    det[3] = ss * inv;
    det[4] = hit_fraction;
    det[5] = detected ? 1.0 : 0.0;
    det[6] = cxx;
    det[7] = cxy;
    det[8] = cyy;
}

colloc_status colloc_pf_resample_indices(uint32_t seed, uint32_t frame, uint32_t t, uint32_t n,
                                         const uint32_t *weights, uint32_t *work,
                                         uint32_t *src)
{
    if (weights == NULL || work == NULL || src == NULL) {
        return COLLOC_ERR_NULL;
    }
    if (n == 0) {
        return COLLOC_ERR_SIZE;
    }
    uint64_t acc = 0;
    for (uint32_t i = 0; i < n; ++i) {
        if (weights[i] == 0) {
            return COLLOC_ERR_PARAM;
        }
        acc += weights[i];
        if (acc >= (1ULL << 31)) {
            return COLLOC_ERR_PARAM;
        }
        work[i] = (uint32_t)acc;
    }
    colloc_resample_index(colloc_frame_key(seed, frame), t, n, work, work + n, use_simd);
    memcpy(src, work + n, sizeof(uint32_t) * n);
    return COLLOC_OK;
}

colloc_status colloc_pf_classes(const uint16_t *lut, uint32_t targets, const uint16_t *top_mask,
                                const uint16_t *bottom_mask, uint8_t *classes)
{
    if (lut == NULL || top_mask == NULL || bottom_mask == NULL || classes == NULL) {
        return COLLOC_ERR_NULL;
    }
    if (targets == 0) {
        return COLLOC_ERR_SIZE;
    }
    for (uint32_t t = 0; t < targets; ++t) {
        uint8_t *c = classes + (size_t)t * COLLOC_CLASS_BYTES;
        const uint16_t top = top_mask[t], bottom = bottom_mask[t];
        for (uint32_t i = 0; i < COLLOC_LUT_SIZE; ++i) {
            c[i] = (uint8_t)((uint32_t)((lut[i] & top) != 0)
                             | (uint32_t)((lut[i] & bottom) != 0) << 1);
        }
        memset(c + COLLOC_LUT_SIZE, 0, COLLOC_CLASS_BYTES - COLLOC_LUT_SIZE);
    }
    return COLLOC_OK;
}

colloc_status colloc_pf_search(const colloc_pf_params *params, uint32_t seed, uint32_t frame,
                               uint32_t t, uint32_t particles, const colloc_image *image,
                               const uint8_t *classes, uint32_t *work, float *state,
                               uint32_t *seeded)
{
    if (params == NULL || image == NULL || image->pixels == NULL || classes == NULL
        || work == NULL || state == NULL || seeded == NULL) {
        return COLLOC_ERR_NULL;
    }
    colloc_status st = check_sizes(t + 1, particles, image->width, image->height);
    if (st != COLLOC_OK) {
        return st;
    }
    if (image->row_stride < 3 * (size_t)image->width) {
        return COLLOC_ERR_SIZE;
    }
    st = colloc_pf_check_params(params, particles);
    if (st != COLLOC_OK) {
        return st;
    }
    *seeded = colloc_search(params, colloc_frame_key(seed, frame), frame, t * particles,
                            particles, image, classes, work, state, use_simd);
    return COLLOC_OK;
}

colloc_status colloc_pf_step(const colloc_pf_params *params, uint32_t seed, uint32_t frame,
                             uint32_t targets, uint32_t particles, const colloc_image *image,
                             const uint8_t *classes, float *state, float *scratch,
                             uint32_t *work, uint8_t *lost, double *det)
{
    if (params == NULL || image == NULL || image->pixels == NULL || classes == NULL
        || state == NULL || scratch == NULL || work == NULL || lost == NULL || det == NULL) {
        return COLLOC_ERR_NULL;
    }
    colloc_status st = check_sizes(targets, particles, image->width, image->height);
    if (st != COLLOC_OK) {
        return st;
    }
    /* pixel offsets are computed in uint32 (vector lanes): the image must span < 4 GiB */
    if (image->row_stride < 3 * (size_t)image->width
        || (uint64_t)(image->height - 1) * image->row_stride + 3ULL * image->width
               > 0xffffffffULL) {
        return COLLOC_ERR_SIZE;
    }
    st = colloc_pf_check_params(params, particles);
    if (st != COLLOC_OK) {
        return st;
    }
    const uint32_t fkey = colloc_frame_key(seed, frame);
    const float w = (float)image->width, h = (float)image->height;
    const size_t n = particles;
    uint32_t *cum = work, *src = work + n;
    for (uint32_t t = 0; t < targets; ++t) {
        float *tstate = state + (size_t)t * 5 * n;
        colloc_predict(params, fkey, t * particles, particles, lost[t] != 0, w, h, tstate,
                       scratch, use_simd);
        if (lost[t] && params->search_fraction > 0.0f) {
            /* work is free until the weights: it holds the candidates */
            (void)colloc_search(params, fkey, frame, t * particles, particles, image,
                                classes + (size_t)t * COLLOC_CLASS_BYTES, work, scratch,
                                use_simd);
        }
        /* the resampling indices' half of work is free until resampling: the class map */
        const uint32_t hits = colloc_weigh(image, classes + (size_t)t * COLLOC_CLASS_BYTES,
                                           particles, scratch, scratch + n, scratch + 4 * n, cum,
                                           use_simd, use_map ? (uint8_t *)(void *)src : NULL,
                                           sizeof(uint32_t) * (n + 1));
        colloc_cumulate(particles, params->weight_lo, params->weight_hi - params->weight_lo, cum,
                        use_simd);
        double *d = det + (size_t)t * COLLOC_DET_FIELDS;
        colloc_sums sums;
        int summed = 0;
        if (hits == 0 || hits == particles) {
            /* all weights equal: systematic resampling is the identity (exactly, see spec) */
            summed = colloc_copy_state(particles, scratch, tstate, use_simd, &sums);
        } else {
            colloc_resample_index(fkey, t, particles, cum, src, use_simd);
            summed = colloc_gather_state(particles, src, scratch, tstate, use_simd, &sums);
        }
        if (!summed) {
            estimate_sums(particles, tstate, &sums);
        }
        estimate_finish(params, particles, &sums, hits, d);
        lost[t] = d[5] == 0.0;
    }
    return COLLOC_OK;
}
