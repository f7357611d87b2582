/* Step 2 of docs/tracker-kernel.md: the pixel-pattern test of every particle.
 *
 * Two implementations with identical results: a portable scalar loop that stops at the first
 * failed test, and (x86-64 with GCC/Clang) an AVX2 loop that tests 8 particles at once with
 * gathers, chosen at run time when the CPU has AVX2. Both read only bytes inside the image and
 * the LUT (gathers are masked at the two buffer ends).
 */
#include "colloc_weigh.h"

#include <stddef.h>

#if (defined(__x86_64__) || defined(_M_X64)) && (defined(__GNUC__) || defined(__clang__)) \
    && !defined(COLLOC_NO_SIMD)
#define COLLOC_HAVE_AVX2 1
#include <immintrin.h>
#endif

/* floor() to int for |v| < 2^31, exact: truncate, then step down for negative non-integers. */
static inline int32_t floor_i(float v)
{
    const int32_t i = (int32_t)v;
    return i - (v < (float)i);
}

static inline uint32_t lut_index(const uint8_t *px)
{
    return ((uint32_t)(px[0] >> 3) << 10) | ((uint32_t)(px[1] >> 3) << 5) | (uint32_t)(px[2] >> 3);
}

/* Does pixel (floor(fx), floor(fy)) carry a bit of mask? Outside the image: no. */
static inline int has_bit(const colloc_image *img, const uint16_t *lut, float fx, float fy,
                          uint16_t mask)
{
    const int32_t ix = floor_i(fx), iy = floor_i(fy);
    if ((uint32_t)ix >= img->width || (uint32_t)iy >= img->height) {
        return 0;
    }
    const uint8_t *px = img->pixels + (size_t)iy * img->row_stride + 3 * (size_t)ix;
    return (lut[lut_index(px)] & mask) != 0;
}

/* Scalar test of particle (x, y, s): all 2P tests pass? PATTERN unrolled in the spec's order:
 * (0, .25), (0, .75), (-.25, .5), (.25, .5); above at y - py*s (top), below at y + py*s. */
static inline uint32_t test_one(const colloc_image *img, const uint16_t *lut, uint16_t top,
                                uint16_t bottom, float x, float y, float s)
{
    const float d25 = 0.25f * s, d75 = 0.75f * s, d50 = 0.5f * s;
    if (!has_bit(img, lut, x, y - d25, top) || !has_bit(img, lut, x, y + d25, bottom)) {
        return 0;
    }
    if (!has_bit(img, lut, x, y - d75, top) || !has_bit(img, lut, x, y + d75, bottom)) {
        return 0;
    }
    const float xl = x + -0.25f * s, xr = x + 0.25f * s;
    if (!has_bit(img, lut, xl, y - d50, top) || !has_bit(img, lut, xl, y + d50, bottom)) {
        return 0;
    }
    return has_bit(img, lut, xr, y - d50, top) && has_bit(img, lut, xr, y + d50, bottom);
}

static uint32_t weigh_scalar(const colloc_image *img, const uint16_t *lut, uint16_t top,
                             uint16_t bottom, uint32_t i0, uint32_t n, const float *x,
                             const float *y, const float *s, uint32_t *hit)
{
    uint32_t hits = 0;
    for (uint32_t i = i0; i < n; ++i) {
        hit[i] = test_one(img, lut, top, bottom, x[i], y[i], s[i]);
        hits += hit[i];
    }
    return hits;
}

#ifdef COLLOC_HAVE_AVX2

/* Per-frame constants of the vector test. */
typedef struct {
    const uint8_t *pix_m1;  /* pixels - 1: a 4-byte read ending at a pixel's red byte */
    const int *lut;
    __m256i w, h, stride, minus1, five_bits, lut_last_idx;
    __m256i pixel0_bits;    /* lut index of pixel 0 (its 4-byte read would start before it) */
    __m256i lut_last;       /* lut[COLLOC_LUT_SIZE - 1] (its 4-byte read would end past it) */
} vctx;

/* 8 lanes: all-ones where pixel (floor(fx), floor(fy)) is inside and has a bit of mask. */
__attribute__((target("avx2"))) static inline __m256i vbits(const vctx *c, __m256 fx, __m256 fy,
                                                            __m256i mask)
{
    const __m256i ix = _mm256_cvttps_epi32(_mm256_floor_ps(fx));
    const __m256i iy = _mm256_cvttps_epi32(_mm256_floor_ps(fy));
    const __m256i inside = _mm256_and_si256(
        _mm256_and_si256(_mm256_cmpgt_epi32(c->w, ix), _mm256_cmpgt_epi32(ix, c->minus1)),
        _mm256_and_si256(_mm256_cmpgt_epi32(c->h, iy), _mm256_cmpgt_epi32(iy, c->minus1)));
    const __m256i ix3 = _mm256_add_epi32(_mm256_add_epi32(ix, ix), ix);
    const __m256i off = _mm256_and_si256(
        _mm256_add_epi32(_mm256_mullo_epi32(iy, c->stride), ix3), inside);
    const __m256i zero = _mm256_setzero_si256();
    const __m256i at0 = _mm256_cmpeq_epi32(off, zero);  /* pixel 0, or outside */
    const __m256i gmask = _mm256_andnot_si256(at0, inside);
    __m256i v = _mm256_mask_i32gather_epi32(zero, (const int *)(const void *)c->pix_m1, off,
                                            gmask, 1);
    v = _mm256_srli_epi32(v, 8);  /* b | g << 8 | r << 16 */
    __m256i idx = _mm256_or_si256(
        _mm256_or_si256(_mm256_slli_epi32(_mm256_and_si256(_mm256_srli_epi32(v, 3), c->five_bits),
                                          10),
                        _mm256_slli_epi32(_mm256_and_si256(_mm256_srli_epi32(v, 11),
                                                           c->five_bits), 5)),
        _mm256_and_si256(_mm256_srli_epi32(v, 19), c->five_bits));
    idx = _mm256_blendv_epi8(idx, c->pixel0_bits, at0);
    const __m256i last = _mm256_cmpeq_epi32(idx, c->lut_last_idx);
    __m256i e = _mm256_mask_i32gather_epi32(zero, c->lut, idx,
                                            _mm256_xor_si256(last, c->minus1), 2);
    e = _mm256_blendv_epi8(e, c->lut_last, last);
    /* all-ones where the pixel is inside and carries a bit of mask (masks are < 2^16) */
    return _mm256_cmpgt_epi32(_mm256_and_si256(_mm256_and_si256(e, mask), inside), zero);
}

__attribute__((target("avx2"))) static uint32_t weigh_avx2(const colloc_image *img,
                                                           const uint16_t *lut, uint16_t top,
                                                           uint16_t bottom, uint32_t n,
                                                           const float *x, const float *y,
                                                           const float *s, uint32_t *hit)
{
    vctx c;
    c.pix_m1 = img->pixels - 1;
    c.lut = (const int *)(const void *)lut;
    c.w = _mm256_set1_epi32((int)img->width);
    c.h = _mm256_set1_epi32((int)img->height);
    c.stride = _mm256_set1_epi32((int)(uint32_t)img->row_stride);
    c.minus1 = _mm256_set1_epi32(-1);
    c.five_bits = _mm256_set1_epi32(31);
    c.lut_last_idx = _mm256_set1_epi32(COLLOC_LUT_SIZE - 1);
    c.pixel0_bits = _mm256_set1_epi32((int)lut_index(img->pixels));
    c.lut_last = _mm256_set1_epi32((int)lut[COLLOC_LUT_SIZE - 1]);
    const __m256i mtop = _mm256_set1_epi32(top), mbot = _mm256_set1_epi32(bottom);
    const __m256i zero = _mm256_setzero_si256(), one = _mm256_set1_epi32(1);
    const __m256 q = _mm256_set1_ps(0.25f), h3 = _mm256_set1_ps(0.75f);
    const __m256 half = _mm256_set1_ps(0.5f), mq = _mm256_set1_ps(-0.25f);
    __m256i acc = zero;
    uint32_t i = 0;
    for (; i + 8 <= n; i += 8) {
        const __m256 xi = _mm256_loadu_ps(x + i), yi = _mm256_loadu_ps(y + i);
        const __m256 si = _mm256_loadu_ps(s + i);
        const __m256 d25 = _mm256_mul_ps(q, si);
        __m256i ok = _mm256_and_si256(vbits(&c, xi, _mm256_sub_ps(yi, d25), mtop),
                                      vbits(&c, xi, _mm256_add_ps(yi, d25), mbot));
        /* most lanes of a lost target fail the first pair: skip the rest when all do */
        if (!_mm256_testz_si256(ok, ok)) {
            const __m256 d75 = _mm256_mul_ps(h3, si), d50 = _mm256_mul_ps(half, si);
            const __m256 xl = _mm256_add_ps(xi, _mm256_mul_ps(mq, si));
            const __m256 xr = _mm256_add_ps(xi, _mm256_mul_ps(q, si));
            const __m256 ya = _mm256_sub_ps(yi, d50), yb = _mm256_add_ps(yi, d50);
            const __m256i t1 = _mm256_and_si256(vbits(&c, xi, _mm256_sub_ps(yi, d75), mtop),
                                                vbits(&c, xi, _mm256_add_ps(yi, d75), mbot));
            const __m256i t2 = _mm256_and_si256(vbits(&c, xl, ya, mtop), vbits(&c, xl, yb, mbot));
            const __m256i t3 = _mm256_and_si256(vbits(&c, xr, ya, mtop), vbits(&c, xr, yb, mbot));
            ok = _mm256_and_si256(ok, t1);
            ok = _mm256_and_si256(ok, t2);
            ok = _mm256_and_si256(ok, t3);
        }
        const __m256i flag = _mm256_and_si256(ok, one);
        _mm256_storeu_si256((__m256i *)(void *)(hit + i), flag);
        acc = _mm256_add_epi32(acc, flag);
    }
    uint32_t lanes[8];
    _mm256_storeu_si256((__m256i *)(void *)lanes, acc);
    uint32_t hits = 0;
    for (int k = 0; k < 8; ++k) {
        hits += lanes[k];
    }
    return hits + weigh_scalar(img, lut, top, bottom, i, n, x, y, s, hit);
}

static int have_avx2(void)
{
    static int cached = -1;
    if (cached < 0) {
        __builtin_cpu_init();
        cached = __builtin_cpu_supports("avx2") ? 1 : 0;
    }
    return cached;
}
#endif

uint32_t colloc_weigh(const colloc_image *img, const uint16_t *lut, uint16_t top,
                      uint16_t bottom, uint32_t n, const float *x, const float *y,
                      const float *s, uint32_t *hit, int allow_simd)
{
#ifdef COLLOC_HAVE_AVX2
    if (allow_simd && have_avx2()) {
        return weigh_avx2(img, lut, top, bottom, n, x, y, s, hit);
    }
#else
    (void)allow_simd;
#endif
    return weigh_scalar(img, lut, top, bottom, 0, n, x, y, s, hit);
}

int colloc_weigh_simd_available(void)
{
#ifdef COLLOC_HAVE_AVX2
    return have_avx2();
#else
    return 0;
#endif
}
