/* Steps 2-3 of docs/tracker-kernel.md after the pixel tests: the weights' prefix sum, the
 * systematic resampling indices and the gather of the resampled state.
 *
 * The two running scans (prefix sum, running maximum) carry a one-cycle dependency per element
 * as scalar loops; with AVX2 each block of 8 is scanned in registers (two shifted steps within
 * each 128-bit half, then the low half's last value into the high half) and only the carry
 * between blocks is serial. The gather moves 8 outputs at a time with in-register permutes and
 * adds up the estimate's sums from those registers; so does the plain copy of the identity
 * resampling (all weights equal, a lost target). Same results at every level.
 */
#include "colloc_resample.h"

#include <stddef.h>
#include <string.h>

#include "colloc_rng.h"
#include "colloc_simd.h"
#include "colloc_weigh.h"

#define RESAMPLE_G 0xffffffffU

/* Output i of the 5 state rows from source j. */
static inline void gather_one(uint32_t n, uint32_t i, uint32_t j, const float *in, float *out)
{
    for (uint32_t r = 0; r < 5; ++r) {
        out[(size_t)r * n + i] = in[(size_t)r * n + j];
    }
}

#ifdef COLLOC_HAVE_AVX2
static int avx2(int max_level)
{
    const int cpu = colloc_weigh_simd_level();
    return (max_level < cpu ? max_level : cpu) >= 1;
}

/* The low half's last lane, moved into every lane of the high half (low half 0). */
__attribute__((target("avx2"))) static inline __m256i low_last(__m256i v)
{
    const __m256i b = _mm256_shuffle_epi32(v, 0xff);
    return _mm256_permute2x128_si256(b, b, 0x08);
}

__attribute__((target("avx2"))) static uint32_t cumulate_avx2(uint32_t n, uint32_t w_lo,
                                                              uint32_t dw, uint32_t *cum)
{
    const __m256i wlo = _mm256_set1_epi32((int)w_lo), wd = _mm256_set1_epi32((int)dw);
    const __m256i last = _mm256_set1_epi32(7);
    __m256i carry = _mm256_setzero_si256();
    uint32_t i = 0;
    for (; i + 8 <= n; i += 8) {
        __m256i v = _mm256_loadu_si256((const __m256i *)(const void *)(cum + i));
        v = _mm256_add_epi32(wlo, _mm256_mullo_epi32(wd, v));
        v = _mm256_add_epi32(v, _mm256_slli_si256(v, 4));
        v = _mm256_add_epi32(v, _mm256_slli_si256(v, 8));
        v = _mm256_add_epi32(v, low_last(v));
        _mm256_storeu_si256((__m256i *)(void *)(cum + i), _mm256_add_epi32(v, carry));
        carry = _mm256_add_epi32(carry, _mm256_permutevar8x32_epi32(v, last));
    }
    return i;
}

/* Shifting in zeros is harmless: 0 is the smallest uint32. */
__attribute__((target("avx2"))) static uint32_t running_max_avx2(uint32_t n, uint32_t *v)
{
    const __m256i last = _mm256_set1_epi32(7);
    __m256i carry = _mm256_setzero_si256();
    uint32_t i = 0;
    for (; i + 8 <= n; i += 8) {
        __m256i x = _mm256_loadu_si256((const __m256i *)(const void *)(v + i));
        x = _mm256_max_epu32(x, _mm256_slli_si256(x, 4));
        x = _mm256_max_epu32(x, _mm256_slli_si256(x, 8));
        x = _mm256_max_epu32(x, low_last(x));
        _mm256_storeu_si256((__m256i *)(void *)(v + i), _mm256_max_epu32(x, carry));
        carry = _mm256_max_epu32(carry, _mm256_permutevar8x32_epi32(x, last));
    }
    return i;
}

/* The estimate's sums of one block of 8 outputs (x, y, s): lanes 0-3 get outputs 0-3, then
 * 4-7. */
typedef struct {
    __m256d sx, sy, sxx, sxy, syy, ss;
} vsums;

__attribute__((target("avx2"))) static inline void vsums_add(vsums *a, __m256 x, __m256 y,
                                                             __m256 s, __m256d x0, __m256d y0)
{
    const __m128 xs[2] = {_mm256_castps256_ps128(x), _mm256_extractf128_ps(x, 1)};
    const __m128 ys[2] = {_mm256_castps256_ps128(y), _mm256_extractf128_ps(y, 1)};
    const __m128 ss[2] = {_mm256_castps256_ps128(s), _mm256_extractf128_ps(s, 1)};
    for (int h = 0; h < 2; ++h) {
        const __m256d dx = _mm256_sub_pd(_mm256_cvtps_pd(xs[h]), x0);
        const __m256d dy = _mm256_sub_pd(_mm256_cvtps_pd(ys[h]), y0);
        a->sx = _mm256_add_pd(a->sx, dx);
        a->sy = _mm256_add_pd(a->sy, dy);
        a->sxx = _mm256_add_pd(a->sxx, _mm256_mul_pd(dx, dx));
        a->sxy = _mm256_add_pd(a->sxy, _mm256_mul_pd(dx, dy));
        a->syy = _mm256_add_pd(a->syy, _mm256_mul_pd(dy, dy));
        a->ss = _mm256_add_pd(a->ss, _mm256_cvtps_pd(ss[h]));
    }
}

__attribute__((target("avx2"))) static inline void vsums_store(const vsums *a, double x0,
                                                               double y0, colloc_sums *sums)
{
    _mm256_storeu_pd(sums->sx, a->sx);
    _mm256_storeu_pd(sums->sy, a->sy);
    _mm256_storeu_pd(sums->sxx, a->sxx);
    _mm256_storeu_pd(sums->sxy, a->sxy);
    _mm256_storeu_pd(sums->syy, a->syy);
    _mm256_storeu_pd(sums->ss, a->ss);
    sums->x0 = x0;
    sums->y0 = y0;
}

/* colloc_copy_state with AVX2: the x, y and s rows 8 at a time through registers, which also
 * feed the sums (one pass instead of a copy and a pass over the copy). */
__attribute__((target("avx2"))) static void copy_avx2(uint32_t n, const float *in, float *out,
                                                      colloc_sums *sums)
{
    const size_t rs = 4 * (size_t)n; /* the s row */
    const double x0 = in[0], y0 = in[n];
    const __m256d vx0 = _mm256_set1_pd(x0), vy0 = _mm256_set1_pd(y0);
    vsums acc;
    memset(&acc, 0, sizeof acc);
    uint32_t i = 0;
    for (; i + 8 <= n; i += 8) {
        const __m256 x = _mm256_loadu_ps(in + i), y = _mm256_loadu_ps(in + n + i);
        const __m256 s = _mm256_loadu_ps(in + rs + i);
        _mm256_storeu_ps(out + i, x);
        _mm256_storeu_ps(out + n + i, y);
        _mm256_storeu_ps(out + rs + i, s);
        vsums_add(&acc, x, y, s, vx0, vy0);
    }
    vsums_store(&acc, x0, y0, sums);
    for (; i < n; ++i) {
        out[i] = in[i];
        out[n + i] = in[n + i];
        out[rs + i] = in[rs + i];
        colloc_sums_add_tail(sums, out[i], out[n + i], out[rs + i]);
    }
    memcpy(out + 2 * (size_t)n, in + 2 * (size_t)n, sizeof(float) * 2 * n); /* vx, vy */
}

/* out[r][i] = in[r][src[i]] for the 5 rows, 8 outputs at a time while the 8 sources lie in a
 * window of 16 (src is non-decreasing: resampled copies sit side by side): two loads and two
 * in-register permutes per row instead of eight loads. Adds up the estimate's sums of every
 * block on the way (the outputs are in registers, or in L1 after a scalar block). */
__attribute__((target("avx2"))) static uint32_t gather_avx2(uint32_t n, const uint32_t *src,
                                                           const float *in, float *out,
                                                           colloc_sums *sums)
{
    const __m256i eight = _mm256_set1_epi32(8);
    const double x0 = in[src[0]], y0 = in[n + src[0]];
    const __m256d vx0 = _mm256_set1_pd(x0), vy0 = _mm256_set1_pd(y0);
    vsums acc;
    memset(&acc, 0, sizeof acc);
    uint32_t i = 0;
    for (; i + 8 <= n; i += 8) {
        const uint32_t first = src[i], last = src[i + 7];
        const uint32_t base = first < n - 16 ? first : n - 16;
        if (last - base >= 16) {
            for (uint32_t k = i; k < i + 8; ++k) {
                gather_one(n, k, src[k], in, out);
            }
            vsums_add(&acc, _mm256_loadu_ps(out + i), _mm256_loadu_ps(out + n + i),
                      _mm256_loadu_ps(out + 4 * (size_t)n + i), vx0, vy0);
            continue;
        }
        const __m256i rel = _mm256_sub_epi32(
            _mm256_loadu_si256((const __m256i *)(const void *)(src + i)),
            _mm256_set1_epi32((int)base));
        const __m256 low = _mm256_castsi256_ps(_mm256_cmpgt_epi32(eight, rel));
        __m256 row[5];
        for (uint32_t r = 0; r < 5; ++r) {
            const float *a = in + (size_t)r * n + base;
            const __m256 p0 = _mm256_permutevar8x32_ps(_mm256_loadu_ps(a), rel);
            const __m256 p1 = _mm256_permutevar8x32_ps(_mm256_loadu_ps(a + 8), rel);
            row[r] = _mm256_blendv_ps(p1, p0, low);
            _mm256_storeu_ps(out + (size_t)r * n + i, row[r]);
        }
        vsums_add(&acc, row[0], row[1], row[4], vx0, vy0);
    }
    vsums_store(&acc, x0, y0, sums);
    for (; i < n; ++i) {
        gather_one(n, i, src[i], in, out);
        colloc_sums_add_tail(sums, out[i], out[n + i], out[4 * (size_t)n + i]);
    }
    return i;
}
#endif

void colloc_cumulate(uint32_t n, uint32_t w_lo, uint32_t dw, uint32_t *cum, int max_level)
{
    uint32_t i = 0;
#ifdef COLLOC_HAVE_AVX2
    if (avx2(max_level)) {
        i = cumulate_avx2(n, w_lo, dw, cum);
    }
#else
    (void)max_level;
#endif
    uint32_t acc = i ? cum[i - 1] : 0;
    for (; i < n; ++i) {
        acc += w_lo + dw * cum[i]; /* branch-free: hits are random, a branch mispredicts */
        cum[i] = acc;
    }
}

static void running_max(uint32_t n, uint32_t *v, int max_level)
{
    uint32_t i = 0;
#ifdef COLLOC_HAVE_AVX2
    if (avx2(max_level)) {
        i = running_max_avx2(n, v);
    }
#else
    (void)max_level;
#endif
    uint32_t m = i ? v[i - 1] : 0;
    for (; i < n; ++i) {
        m = v[i] > m ? v[i] : m;
        v[i] = m;
    }
}

/* Step 3, systematic resampling without a search loop. With pos_i = (i * total + r) / N, the
 * spec's src(i) = min{j : cum[j] > pos_i} equals #{j : e_j <= i}, where e_j = ceil((cum[j] N -
 * r) / total) (0 when negative) is the first output that lands past source j. e_j does not
 * decrease with j, so mark[e_j] = j + 1 (the last write wins) and a running maximum give src
 * with no data-dependent branch (a merge walk mispredicts on every irregular step). e_j is
 * estimated in double and made exact by integer checks (a < 2^62 and the quotient is <= N, so
 * the estimate is within 1 of it). mark: n + 1 uint32; on return mark[0..n) holds src. */
#define QCHUNK 256u

/* e_j = ceil(max(cum[j] n - r, 0) / total) for m sources, in doubles; exact while n * total <
 * 2^53 (all products are exact integers). a * inv_total is within 2^-20 of x = a / total, so q
 * = floor(a * inv_total + 0.5) is x rounded to nearest, or within 2^-20 of a half-integer k + 0.5
 * either k or k + 1; in every case ceil(x) = q + (q total < a): one correction step. */
COLLOC_CLONES
static void quotients_f64(const uint32_t *restrict cum, uint32_t m, double nd, double rd,
                          double td, double inv_total, uint32_t *restrict q_out)
{
    for (uint32_t k = 0; k < m; ++k) {
        double a = (double)(int32_t)cum[k] * nd - rd; /* cum < 2^31: a signed conversion */
        a = a > 0.0 ? a : 0.0;
        double q = (double)(int32_t)(a * inv_total + 0.5); /* q <= n < 2^31; trunc = floor */
        q += q * td < a ? 1.0 : 0.0;
        q_out[k] = (uint32_t)(int32_t)q;
    }
}

void colloc_resample_index(uint32_t fkey, uint32_t t, uint32_t n, const uint32_t *restrict cum,
                           uint32_t *restrict mark, int max_level)
{
    const uint64_t total = cum[n - 1];
    const uint32_t hkey = colloc_draw(colloc_particle_key(fkey, RESAMPLE_G - t), 0);
    const uint64_t r = ((uint64_t)hkey * total) >> 32;
    const double inv_total = 1.0 / (double)total;
    memset(mark, 0, sizeof(uint32_t) * ((size_t)n + 1));
    if ((uint64_t)n * total < (1ULL << 53)) {
        /* every product is an exact double: a vector loop computes the quotients */
        uint32_t q[QCHUNK];
        for (uint32_t j0 = 0; j0 < n; j0 += QCHUNK) {
            const uint32_t m = n - j0 < QCHUNK ? n - j0 : QCHUNK;
            quotients_f64(cum + j0, m, (double)n, (double)r, (double)total, inv_total, q);
            uint32_t k = 0;
            for (; k + 4 <= m; k += 4) { /* unrolled: the loop's own instructions cost as much */
                mark[q[k]] = j0 + k + 1;
                mark[q[k + 1]] = j0 + k + 2;
                mark[q[k + 2]] = j0 + k + 3;
                mark[q[k + 3]] = j0 + k + 4;
            }
            for (; k < m; ++k) {
                mark[q[k]] = j0 + k + 1;
            }
        }
    } else {
        for (uint32_t j = 0; j < n; ++j) {
            const uint64_t cn = (uint64_t)cum[j] * n;
            const uint64_t a = cn > r ? cn - r : 0; /* e_j = ceil(a / total) */
            /* through int64 (a < 2^62): unsigned 64-bit <-> double conversions cost a branch */
            uint64_t qj = (uint64_t)(int64_t)((double)(int64_t)a * inv_total);
            /* qj is floor(a / total) - 1, + 0 or + 1; two steps reach the ceiling in every case */
            qj += qj * total < a;
            qj += qj * total < a;
            mark[qj] = j + 1;
        }
    }
    running_max(n, mark, max_level);
}

int colloc_copy_state(uint32_t n, const float *in, float *out, int max_level, colloc_sums *sums)
{
#ifdef COLLOC_HAVE_AVX2
    if (n >= 8 && avx2(max_level)) {
        copy_avx2(n, in, out, sums);
        return 1;
    }
#else
    (void)max_level;
    (void)sums;
#endif
    memcpy(out, in, sizeof(float) * 5 * n);
    return 0;
}

int colloc_gather_state(uint32_t n, const uint32_t *src, const float *in, float *out,
                        int max_level, colloc_sums *sums)
{
#ifdef COLLOC_HAVE_AVX2
    if (n >= 16 && avx2(max_level)) {
        gather_avx2(n, src, in, out, sums);
        return 1;
    }
#else
    (void)max_level;
    (void)sums;
#endif
    for (uint32_t i = 0; i < n; ++i) {
        gather_one(n, i, src[i], in, out);
    }
    return 0;
}
