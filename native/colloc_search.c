/* The global search of a lost target: docs/tracker-kernel.md, "Search" (colloc/tracker/search.py
 * is the same in NumPy).
 *
 * A grid of step S over the whole frame is classified with the target's class table; a grid
 * point with the top colour whose lower neighbour has the bottom colour is a candidate. Each
 * frame scans every other row of upper points (rows of the frame's parity: a transition is
 * between one row pair, so it is seen within two frames, at half the cost). The scan reads one
 * pixel per point (the lower one only where the upper has the top colour, which few pixels
 * do), so it costs about (W / S) * (H / 2S) table reads per lost target and frame, whatever N. Candidates are packed (j << 18 | i << 4 | h), h the band-height estimate.
 */
#include "colloc_search.h"

#include <stddef.h>
#include <stdint.h>

#include "colloc_pixel.h"
#include "colloc_rng.h"
#include "colloc_simd.h"
#include "colloc_weigh.h"

enum { RUN_CAP = 8 };

static inline uint32_t grid_count(uint32_t side, uint32_t step)
{
    const uint32_t off = step / 2;
    return side > off ? (side - off + step - 1) / step : 0;
}

/* class bits of grid point (i, j) */
static inline uint32_t grid_class(const colloc_image *img, const uint8_t *cls, uint32_t step,
                                  uint32_t i, uint32_t j)
{
    const uint32_t off = step / 2;
    const uint8_t *px = img->pixels + (size_t)(off + j * step) * img->row_stride
                        + 3 * (size_t)(off + i * step);
    return cls[lut_index(px)];
}

/* h = min(top run up from row j, bottom run down from row j + 1), each at most RUN_CAP */
static uint32_t band_rows(const colloc_image *img, const uint8_t *cls, uint32_t step,
                          uint32_t ny, uint32_t i, uint32_t j)
{
    uint32_t up = 0, down = 0;
    while (up < RUN_CAP && up <= j && (grid_class(img, cls, step, i, j - up) & 1)) {
        ++up;
    }
    while (down < RUN_CAP && j + 1 + down < ny && (grid_class(img, cls, step, i, j + 1 + down) & 2)) {
        ++down;
    }
    return up < down ? up : down;
}

/* Bits k of the result: grid points i0 + k (k < 8) of the row at `row` have the top colour. The
 * portable form of top8_avx2, for the row's tail. */
static inline uint32_t top_bits_scalar(const uint8_t *row, uint32_t i0, uint32_t count,
                                       uint32_t step, const uint8_t *cls, uint32_t sh)
{
    uint32_t bits = 0;
    for (uint32_t k = 0; k < count; ++k) {
        bits |= (uint32_t)(cls[lut_index(row + 3 * (size_t)(i0 + k) * step)] >> sh & 1U) << k;
    }
    return bits;
}

#ifdef COLLOC_HAVE_AVX2
/* top_bits_scalar for 8 points: one gather of the 8 pixels (4 bytes each, b g r and the next
 * byte: the row is never the image's last, so the read stays inside), the 8 table indices in
 * vector lanes, then 8 byte reads (cheaper than a second gather on Zen 3). */
__attribute__((target("avx2"))) static inline uint32_t top8_avx2(const uint8_t *p, __m256i offs,
                                                                const uint8_t *cls, uint32_t sh)
{
    const __m256i v = _mm256_i32gather_epi32((const int *)(const void *)p, offs, 1);
    /* idx = (b >> 3) << 10 | (g >> 3) << 5 | (r >> 3), bytes (b, g, r, next) */
    const __m256i idx = _mm256_or_si256(
        _mm256_or_si256(_mm256_and_si256(_mm256_slli_epi32(v, 7), _mm256_set1_epi32(0x7c00)),
                        _mm256_and_si256(_mm256_srli_epi32(v, 6), _mm256_set1_epi32(0x3e0))),
        _mm256_and_si256(_mm256_srli_epi32(v, 19), _mm256_set1_epi32(0x1f)));
    uint64_t q[4] __attribute__((aligned(32)));
    _mm256_store_si256((__m256i *)(void *)q, idx);
    uint32_t bits = 0;
    for (int k = 0; k < 4; ++k) {
        bits |= (uint32_t)(cls[(uint32_t)q[k]] >> sh & 1U) << (2 * k);
        bits |= (uint32_t)(cls[q[k] >> 32] >> sh & 1U) << (2 * k + 1);
    }
    return bits;
}

/* top8_avx2 for step 4 (points 12 bytes apart): four 16-byte reads hold two points each, a
 * byte shuffle puts each point's b g r in a 32-bit lane (lanes 0 1 4 5 2 3 6 7 of the result
 * hold points 0-7 in that order), no gather. Reads end 3 bytes past point 7: inside the image,
 * as the row is never its last. */
__attribute__((target("avx2"))) static inline uint32_t top8_step4_avx2(const uint8_t *p,
                                                                      const uint8_t *cls,
                                                                      uint32_t sh)
{
    const __m256i lo = _mm256_setr_epi8(0, 1, 2, -1, 12, 13, 14, -1, -1, -1, -1, -1, -1, -1, -1,
                                        -1, 0, 1, 2, -1, 12, 13, 14, -1, -1, -1, -1, -1, -1, -1,
                                        -1, -1);
    const __m256i hi = _mm256_setr_epi8(-1, -1, -1, -1, -1, -1, -1, -1, 0, 1, 2, -1, 12, 13, 14,
                                        -1, -1, -1, -1, -1, -1, -1, -1, -1, 0, 1, 2, -1, 12, 13,
                                        14, -1);
    const __m256i a = _mm256_inserti128_si256(
        _mm256_castsi128_si256(_mm_loadu_si128((const __m128i *)(const void *)p)),
        _mm_loadu_si128((const __m128i *)(const void *)(p + 24)), 1);
    const __m256i b = _mm256_inserti128_si256(
        _mm256_castsi128_si256(_mm_loadu_si128((const __m128i *)(const void *)(p + 48))),
        _mm_loadu_si128((const __m128i *)(const void *)(p + 72)), 1);
    const __m256i v = _mm256_or_si256(_mm256_shuffle_epi8(a, lo), _mm256_shuffle_epi8(b, hi));
    const __m256i idx = _mm256_or_si256(
        _mm256_or_si256(_mm256_and_si256(_mm256_slli_epi32(v, 7), _mm256_set1_epi32(0x7c00)),
                        _mm256_and_si256(_mm256_srli_epi32(v, 6), _mm256_set1_epi32(0x3e0))),
        _mm256_srli_epi32(v, 19));
    uint64_t q[4] __attribute__((aligned(32)));
    _mm256_store_si256((__m256i *)(void *)q, idx);
    /* lanes 0 1 | 2 3 | 4 5 | 6 7 are points 0 1 | 4 5 | 2 3 | 6 7 */
#define BIT_AT(e, pos) ((uint32_t)((e) >> sh & 1U) << (pos))
    return BIT_AT(cls[(uint32_t)q[0]], 0) | BIT_AT(cls[q[0] >> 32], 1)
           | BIT_AT(cls[(uint32_t)q[1]], 4) | BIT_AT(cls[q[1] >> 32], 5)
           | BIT_AT(cls[(uint32_t)q[2]], 2) | BIT_AT(cls[q[2] >> 32], 3)
           | BIT_AT(cls[(uint32_t)q[3]], 6) | BIT_AT(cls[q[3] >> 32], 7);
#undef BIT_AT
}
#endif

typedef struct {
    const colloc_image *img;
    const uint8_t *cls;
    uint32_t step, nx, ny, cap, j0; /* j0: the first upper row, the frame's parity */
    uint32_t *cand;
} scan_ctx;

static inline uint32_t lowest_bit(uint32_t bits)
{
#if defined(__GNUC__) || defined(__clang__)
    return (uint32_t)__builtin_ctz(bits);
#else
    uint32_t k = 0;
    while (!(bits >> k & 1U)) {
        ++k;
    }
    return k;
#endif
}

/* Append the candidates i0 + k (bits k set: top colour above, bottom colour below) of row j,
 * with their band heights, up to the cap. Returns the new candidate count. */
static inline uint32_t take(const scan_ctx *c, uint32_t j, uint32_t i0, uint32_t bits,
                            uint32_t m)
{
    while (bits != 0 && m < c->cap) {
        const uint32_t i = i0 + lowest_bit(bits);
        bits &= bits - 1;
        c->cand[m++] = j << 18 | i << 4 | band_rows(c->img, c->cls, c->step, c->ny, i, j);
    }
    return m;
}

static inline const uint8_t *grid_row(const scan_ctx *c, uint32_t j)
{
    const uint32_t off = c->step / 2;
    return c->img->pixels + (size_t)(off + j * c->step) * c->img->row_stride + 3 * (size_t)off;
}

/* Groups of 8 points: their top bits, then the bottom test where one is set (few are). */
static uint32_t scan_scalar(const scan_ctx *c)
{
    const size_t down = (size_t)c->step * c->img->row_stride;
    uint32_t m = 0;
    for (uint32_t j = c->j0; j + 1 < c->ny && m < c->cap; j += 2) {
        const uint8_t *row = grid_row(c, j);
        for (uint32_t i0 = 0; i0 < c->nx && m < c->cap; i0 += 8) {
            const uint32_t count = c->nx - i0 < 8 ? c->nx - i0 : 8;
            uint32_t bits = top_bits_scalar(row, i0, count, c->step, c->cls, 0);
            if (bits != 0) {
                bits &= top_bits_scalar(row + down, i0, count, c->step, c->cls, 1);
                m = take(c, j, i0, bits, m);
            }
        }
    }
    return m;
}

#ifdef COLLOC_HAVE_AVX2
__attribute__((target("avx2"))) static uint32_t scan_avx2(const scan_ctx *c)
{
    const int s3 = (int)(3 * c->step);
    const __m256i offs = _mm256_setr_epi32(0, s3, 2 * s3, 3 * s3, 4 * s3, 5 * s3, 6 * s3, 7 * s3);
    const uint32_t full = c->nx - c->nx % 8;
    const size_t down = (size_t)c->step * c->img->row_stride;
    /* a lower row's group reads 1 byte past its last point: where that is past the image (its
     * last pixel), the group goes through the scalar loop */
    const uint8_t *end = c->img->pixels + (size_t)(c->img->height - 1) * c->img->row_stride
                         + 3 * (size_t)c->img->width;
    uint32_t m = 0;
    for (uint32_t j = c->j0; j + 1 < c->ny && m < c->cap; j += 2) {
        const uint8_t *row = grid_row(c, j);
        for (uint32_t i0 = 0; i0 < c->nx && m < c->cap; i0 += 8) {
            const uint8_t *p = row + 3 * (size_t)i0 * c->step;
            uint32_t bits;
            if (i0 >= full || (size_t)(end - (p + down)) < 3 * 7 * (size_t)c->step + 4) {
                const uint32_t count = c->nx - i0 < 8 ? c->nx - i0 : 8;
                bits = top_bits_scalar(row, i0, count, c->step, c->cls, 0);
                bits &= bits ? top_bits_scalar(row + down, i0, count, c->step, c->cls, 1) : 0;
            } else if (c->step == 4) {
                bits = top8_step4_avx2(p, c->cls, 0);
                bits &= bits ? top8_step4_avx2(p + down, c->cls, 1) : 0;
            } else {
                bits = top8_avx2(p, offs, c->cls, 0);
                bits &= bits ? top8_avx2(p + down, offs, c->cls, 1) : 0;
            }
            if (bits != 0) {
                m = take(c, j, i0, bits, m);
            }
        }
    }
    return m;
}
#endif

/* Draws 9, 10, 11 of particles g0 .. g0 + k - 1 as uniforms into u9, u10, u11, and zero
 * velocities: a loop the compiler vectorises (the hash chains dominate the seeding). */
COLLOC_CLONES
static void seed_draws(uint32_t fkey, uint32_t g0, uint32_t k, float *restrict u9,
                       float *restrict u10, float *restrict u11, float *restrict vx,
                       float *restrict vy)
{
    for (uint32_t i = 0; i < k; ++i) {
        const uint32_t key = colloc_particle_key(fkey, g0 + i);
        u9[i] = colloc_uniform(colloc_draw(key, 9));
        u10[i] = colloc_uniform(colloc_draw(key, 10));
        u11[i] = colloc_uniform(colloc_draw(key, 11));
        vx[i] = 0.0f;
        vy[i] = 0.0f;
    }
}

uint32_t colloc_search(const colloc_pf_params *p, uint32_t fkey, uint32_t frame, uint32_t g0,
                       uint32_t n, const colloc_image *img, const uint8_t *cls, uint32_t *cand,
                       float *st, int max_level)
{
    const uint32_t step = p->search_step_px;
    /* K = floor(search_fraction * N), the product in double (as the NumPy reference) */
    const uint32_t k_seeds = (uint32_t)((double)p->search_fraction * (double)n);
    if (k_seeds == 0 || step == 0) {
        return 0;
    }
    const uint32_t nx = grid_count(img->width, step), ny = grid_count(img->height, step);
    if (ny < 2 || nx == 0 || nx > COLLOC_SEARCH_MAX_SIDE || ny > COLLOC_SEARCH_MAX_SIDE) {
        return 0;
    }
    const uint32_t off = step / 2;
    const scan_ctx ctx = {img, cls, step, nx, ny, 2 * n, frame & 1U, cand};
    uint32_t m;
#ifdef COLLOC_HAVE_AVX2
    const int cpu = colloc_weigh_simd_level();
    /* a gather's offsets (up to 21 * step) are int32: any step <= 4096 fits */
    m = (max_level < cpu ? max_level : cpu) >= 1 ? scan_avx2(&ctx) : scan_scalar(&ctx);
#else
    (void)max_level;
    m = scan_scalar(&ctx);
#endif
    if (m == 0) {
        return 0;
    }
    float *x = st, *y = st + n, *vx = st + 2 * (size_t)n, *vy = st + 3 * (size_t)n;
    float *s = st + 4 * (size_t)n;
    seed_draws(fkey, g0, k_seeds, x, y, s, vx, vy);
    const float fs = (float)step, s_min = p->scale_min_px, s_max = p->scale_max_px;
    const float x_max = (float)(img->width - 1), y_max = (float)(img->height - 1);
    /* pick = i mod m (m < K) or floor(i * m / K) (m >= K), both counted without a division:
     * q * K + rem = i * m with rem < K */
    uint32_t r = 0, q = 0, rem = 0;
    for (uint32_t i = 0; i < k_seeds; ++i) {
        uint32_t pick;
        if (m >= k_seeds) {
            pick = q;
            rem += m;
            while (rem >= k_seeds) {
                rem -= k_seeds;
                ++q;
            }
        } else {
            pick = r;
            r = r + 1 == m ? 0 : r + 1;
        }
        const uint32_t c = cand[pick], h = c & 15U, gi = (c >> 4) & 0x3fffU, gj = c >> 18;
        float px = (float)(gi * step + off) + (x[i] - 0.5f) * fs;
        float py = (float)(gj * step + off) + y[i] * fs;
        float s_hi = (float)((h + 1) * step) / 0.75f;
        s_hi = s_hi < s_max ? s_hi : s_max;
        float d = s_hi - s_min;
        d = d > 0.0f ? d : 0.0f;
        px = px > 0.0f ? px : 0.0f;
        px = px < x_max ? px : x_max;
        py = py > 0.0f ? py : 0.0f;
        py = py < y_max ? py : y_max;
        x[i] = px;
        y[i] = py;
        s[i] = s_min + s[i] * d;
    }
    return k_seeds;
}
