/* Internal: steps 2-3 of docs/tracker-kernel.md after the pixel tests, the weights' prefix sum
 * and systematic resampling (colloc_resample.c). Not part of the public API. max_level caps
 * the instruction set as in colloc_weigh (same results at every level). */
#ifndef COLLOC_RESAMPLE_H
#define COLLOC_RESAMPLE_H

#include <stdint.h>

/* In place: hit flags (0/1) -> inclusive prefix sum of the weights w_lo + dw * hit (exact
 * while the total stays below 2^32; the caller keeps it below 2^31). */
void colloc_cumulate(uint32_t n, uint32_t w_lo, uint32_t dw, uint32_t *cum, int max_level);

/* The resampling source of each output of target t: mark (n + 1 entries) -> src in mark[0..n).
 * cum: n non-decreasing cumulative weights, cum[n - 1] > 0. */
void colloc_resample_index(uint32_t fkey, uint32_t t, uint32_t n, const uint32_t *cum,
                           uint32_t *mark, int max_level);

/* Step 4's partial sums over the resampled set (docs/tracker-kernel.md), in double and shifted
 * by the first sample (x0, y0; keeps the one-pass covariance well conditioned): output i of
 * each full block of 8 goes to lane i % 4, the last n % 8 outputs to lane 0, in index order.
 * The fixed lanes make the result independent of the instruction set (4 lanes: the AVX2 gather
 * keeps the sums in 6 registers). */
#define COLLOC_LANES 4
#define COLLOC_SUM_BLOCK 8
typedef struct {
    double x0, y0;
    double sx[COLLOC_LANES], sy[COLLOC_LANES], sxx[COLLOC_LANES], sxy[COLLOC_LANES];
    double syy[COLLOC_LANES], ss[COLLOC_LANES];
} colloc_sums;

/* One of the last n % 8 outputs into lane 0. */
static inline void colloc_sums_add_tail(colloc_sums *m, float x, float y, float s)
{
    const double dx = (double)x - m->x0, dy = (double)y - m->y0;
    m->sx[0] += dx;
    m->sy[0] += dy;
    m->sxx[0] += dx * dx;
    m->sxy[0] += dx * dy;
    m->syy[0] += dy * dy;
    m->ss[0] += (double)s;
}

/* out[r * n + i] = in[r * n + src[i]] for the 5 state rows; src non-decreasing, < n. Returns 1
 * when it also filled sums (the AVX2 gather adds them up on the way, from registers), else 0. */
int colloc_gather_state(uint32_t n, const uint32_t *src, const float *in, float *out,
                        int max_level, colloc_sums *sums);

/* out = in for the 5 state rows (the identity resampling of all-equal weights). Returns 1
 * when it also filled sums (AVX2: from the copy's registers), else 0. */
int colloc_copy_state(uint32_t n, const float *in, float *out, int max_level, colloc_sums *sums);

#endif
