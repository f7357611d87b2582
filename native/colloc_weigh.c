/* Step 2 of docs/tracker-kernel.md: the pixel-pattern test of every particle.
 *
 * Direct tests read a pixel, then its entry in the target's class table: a portable scalar
 * loop, and (x86-64 with GCC/Clang) AVX2 and AVX-512F loops that test 8 or 16 particles at once
 * with gathers, chosen at run time from the CPU. All read only bytes inside the image (pixel
 * gathers are masked at its start) and the table (its pad takes a 4-byte read's tail). While a target is tracked, the class map (colloc_classmap.c) answers
 * the same tests from a small classified box instead. Results are identical either way.
 */
#include "colloc_weigh.h"

#include <stddef.h>
#include <stdint.h>

#include "colloc_classmap.h"
#include "colloc_pixel.h"
#include "colloc_simd.h"

/* Class bit `bit` of pixel (floor(fx), floor(fy)); 0 outside the image. Branch-free: an
 * outside pixel reads pixel 0 and is masked, so a test costs no misprediction. */
static inline uint32_t pixel_bits(const colloc_image *img, const uint8_t *classes, float fx,
                                  float fy, uint32_t bit)
{
    const int32_t ix = floor_i(fx), iy = floor_i(fy);
    const uint32_t inside = ((uint32_t)ix < img->width) & ((uint32_t)iy < img->height);
    const size_t off = ((size_t)(uint32_t)iy * img->row_stride + 3 * (size_t)(uint32_t)ix)
                       & (0 - (size_t)inside);
    return classes[lut_index(img->pixels + off)] & bit & (0u - inside);
}

/* Scalar test of particle (x, y, s): all 2P tests pass? PATTERN unrolled in the spec's order:
 * (0, .25), (0, .75), (-.25, .5), (.25, .5); above at y - py*s (top), below at y + py*s.
 * The first pair decides most particles; the other six run only when it passes (one branch). */
static inline uint32_t test_one(const colloc_image *img, const uint8_t *cls, float x, float y,
                                float s)
{
    const float d25 = 0.25f * s;
    const uint32_t first = (pixel_bits(img, cls, x, y - d25, 1) != 0)
                           & (pixel_bits(img, cls, x, y + d25, 2) != 0);
    if (!first) {
        return 0;
    }
    const float d75 = 0.75f * s, d50 = 0.5f * s;
    const float xl = x + -0.25f * s, xr = x + 0.25f * s;
    uint32_t ok = pixel_bits(img, cls, x, y - d75, 1) != 0;
    ok &= pixel_bits(img, cls, x, y + d75, 2) != 0;
    ok &= pixel_bits(img, cls, xl, y - d50, 1) != 0;
    ok &= pixel_bits(img, cls, xl, y + d50, 2) != 0;
    ok &= pixel_bits(img, cls, xr, y - d50, 1) != 0;
    ok &= pixel_bits(img, cls, xr, y + d50, 2) != 0;
    return ok;
}

static uint32_t weigh_scalar(const colloc_image *img, const uint8_t *cls, uint32_t i0,
                             uint32_t n, const float *x, const float *y, const float *s,
                             uint32_t *hit)
{
    uint32_t hits = 0;
    for (uint32_t i = i0; i < n; ++i) {
        hit[i] = test_one(img, cls, x[i], y[i], s[i]);
        hits += hit[i];
    }
    return hits;
}

#ifdef COLLOC_HAVE_AVX2

/* Per-frame constants of the vector test. */
typedef struct {
    const uint8_t *pix;     /* reads are 4 bytes at offset - 1: they end at the red byte */
    const int *cls;         /* the class table, read 4 bytes at a time (it is padded) */
    __m256i w, h, stride, minus1;
    __m256i pixel0;         /* pixel 0 as that read would see it (the read would start before) */
} vctx;

/* floor() of 8 floats as int32, and whether each lies in [0, limit). */
__attribute__((target("avx2"))) static inline __m256i vfloor(__m256 v)
{
    return _mm256_cvttps_epi32(_mm256_floor_ps(v));
}

__attribute__((target("avx2"))) static inline __m256i vin(const vctx *c, __m256i i, __m256i lim)
{
    return _mm256_and_si256(_mm256_cmpgt_epi32(lim, i), _mm256_cmpgt_epi32(i, c->minus1));
}

/* 8 lanes: the 4 bytes ending with the pixel at offm1 + 3 (valid where `inside`). Outside lanes
 * are masked out of the gather; pixel 0 (offm1 = -1) would read before the image, so its lanes
 * take the pixel read once per frame instead. */
__attribute__((target("avx2"))) static inline __m256i vpix(const vctx *c, __m256i off,
                                                           __m256i inside)
{
    const __m256i at0 = _mm256_cmpeq_epi32(off, c->minus1); /* pixel 0 */
    const __m256i v = _mm256_mask_i32gather_epi32(_mm256_setzero_si256(),
                                                  (const int *)(const void *)c->pix, off,
                                                  _mm256_andnot_si256(at0, inside), 1);
    return _mm256_blendv_epi8(v, c->pixel0, at0);
}

/* All-ones where pixel bytes v (from vpix; valid where `inside`) have class bit `bit`. */
__attribute__((target("avx2"))) static inline __m256i vclass(const vctx *c, __m256i v,
                                                             __m256i inside, __m256i bit)
{
    const __m256i zero = _mm256_setzero_si256();
    /* bytes (prev, b, g, r): idx = (b >> 3) << 10 | (g >> 3) << 5 | (r >> 3) */
    const __m256i idx = _mm256_or_si256(
        _mm256_or_si256(_mm256_and_si256(_mm256_srli_epi32(v, 1), _mm256_set1_epi32(0x7c00)),
                        _mm256_and_si256(_mm256_srli_epi32(v, 14), _mm256_set1_epi32(0x3e0))),
        _mm256_srli_epi32(v, 27));
    /* the low byte of the 4-byte read is the entry; outside lanes are not read (0) */
    const __m256i e = _mm256_mask_i32gather_epi32(zero, c->cls, idx, inside, 1);
    return _mm256_cmpgt_epi32(_mm256_and_si256(e, bit), zero);
}

__attribute__((target("avx2"))) static inline __m256i vbits(const vctx *c, __m256i off,
                                                            __m256i inside, __m256i bit)
{
    return vclass(c, vpix(c, off, inside), inside, bit);
}

/* Read offset (pixel offset - 1) and inside flag of pixel (column ix, row floor(fy)); the
 * offset is 0 (and unused) when outside. col3 is 3 * ix - 1. */
__attribute__((target("avx2"))) static inline __m256i voff(const vctx *c, __m256i col3,
                                                           __m256i in_x, __m256 fy,
                                                           __m256i *inside)
{
    const __m256i iy = vfloor(fy);
    *inside = _mm256_and_si256(in_x, vin(c, iy, c->h));
    return _mm256_and_si256(_mm256_add_epi32(_mm256_mullo_epi32(iy, c->stride), col3), *inside);
}

/* One test pair: the above pixel has the top bit and the below pixel the bottom bit. */
__attribute__((target("avx2"))) static inline __m256i vpair(const vctx *c, __m256i col3,
                                                            __m256i in_x, __m256 ya, __m256 yb,
                                                            __m256i top, __m256i bottom)
{
    __m256i in_a, in_b;
    const __m256i off_a = voff(c, col3, in_x, ya, &in_a);
    const __m256i off_b = voff(c, col3, in_x, yb, &in_b);
    return _mm256_and_si256(vbits(c, off_a, in_a, top), vbits(c, off_b, in_b, bottom));
}

__attribute__((target("avx2"))) static inline __m256i vcol3(__m256i ix)
{
    return _mm256_add_epi32(_mm256_add_epi32(ix, ix), _mm256_add_epi32(ix, _mm256_set1_epi32(-1)));
}

/* The six tests after the first pair, of 8 particles. */
__attribute__((target("avx2"))) static inline __m256i rest_avx2(const vctx *c, const float *x,
                                                                const float *y, const float *s,
                                                                __m256i mtop, __m256i mbot)
{
    const __m256 xi = _mm256_loadu_ps(x), yi = _mm256_loadu_ps(y), si = _mm256_loadu_ps(s);
    const __m256 d75 = _mm256_mul_ps(_mm256_set1_ps(0.75f), si);
    const __m256 d50 = _mm256_mul_ps(_mm256_set1_ps(0.5f), si);
    const __m256 ya = _mm256_sub_ps(yi, d50), yb = _mm256_add_ps(yi, d50);
    const __m256i ix0 = vfloor(xi);
    __m256i ok = vpair(c, vcol3(ix0), vin(c, ix0, c->w), _mm256_sub_ps(yi, d75),
                       _mm256_add_ps(yi, d75), mtop, mbot);
    const __m256i ixl = vfloor(_mm256_add_ps(xi, _mm256_mul_ps(_mm256_set1_ps(-0.25f), si)));
    ok = _mm256_and_si256(ok, vpair(c, vcol3(ixl), vin(c, ixl, c->w), ya, yb, mtop, mbot));
    const __m256i ixr = vfloor(_mm256_add_ps(xi, _mm256_mul_ps(_mm256_set1_ps(0.25f), si)));
    return _mm256_and_si256(ok, vpair(c, vcol3(ixr), vin(c, ixr, c->w), ya, yb, mtop, mbot));
}

__attribute__((target("avx2"))) static uint32_t weigh_avx2(const colloc_image *img,
                                                           const uint8_t *cls, uint32_t i0,
                                                           uint32_t n, const float *x,
                                                           const float *y, const float *s,
                                                           uint32_t *hit)
{
    vctx c;
    c.pix = img->pixels;
    c.cls = (const int *)(const void *)cls;
    c.w = _mm256_set1_epi32((int)img->width);
    c.h = _mm256_set1_epi32((int)img->height);
    c.stride = _mm256_set1_epi32((int)(uint32_t)img->row_stride);
    c.minus1 = _mm256_set1_epi32(-1);
    const uint8_t *p0 = img->pixels;
    c.pixel0 = _mm256_set1_epi32((int)((uint32_t)p0[0] << 8 | (uint32_t)p0[1] << 16
                                       | (uint32_t)p0[2] << 24));
    const __m256i mtop = _mm256_set1_epi32(1), mbot = _mm256_set1_epi32(2);
    const __m256i one = _mm256_set1_epi32(1);
    const __m256 q = _mm256_set1_ps(0.25f);
    __m256i acc = _mm256_setzero_si256();
    uint32_t i = i0;
    /* A lost target's pixels lie anywhere in the frame, mostly out of cache. The first pair's
     * pixels of a whole block are read first, so those reads overlap, then tested. */
    enum { B = 64 };
    __m256i first[B / 8][4]; /* above and below pixel bytes, their inside flags */
    for (uint32_t len; i + 8 <= n; i += len) {
        len = n - i >= B ? B : (n - i) & ~7u;
        for (uint32_t k = 0; k < len; k += 8) {
            const __m256 xi = _mm256_loadu_ps(x + i + k), yi = _mm256_loadu_ps(y + i + k);
            const __m256 d25 = _mm256_mul_ps(q, _mm256_loadu_ps(s + i + k));
            const __m256i ix0 = vfloor(xi);
            const __m256i in0 = vin(&c, ix0, c.w), col0 = vcol3(ix0);
            __m256i *f = first[k / 8];
            const __m256i off_a = voff(&c, col0, in0, _mm256_sub_ps(yi, d25), &f[2]);
            const __m256i off_b = voff(&c, col0, in0, _mm256_add_ps(yi, d25), &f[3]);
            f[0] = vpix(&c, off_a, f[2]);
            f[1] = vpix(&c, off_b, f[3]);
        }
        for (uint32_t k = 0; k < len; k += 8) {
            const __m256i *f = first[k / 8];
            __m256i ok = _mm256_and_si256(vclass(&c, f[0], f[2], mtop),
                                          vclass(&c, f[1], f[3], mbot));
            /* most lanes of a lost target fail the first pair: skip the rest when all do */
            if (!_mm256_testz_si256(ok, ok)) {
                ok = _mm256_and_si256(ok, rest_avx2(&c, x + i + k, y + i + k, s + i + k, mtop,
                                                    mbot));
            }
            const __m256i flag = _mm256_and_si256(ok, one);
            _mm256_storeu_si256((__m256i *)(void *)(hit + i + k), flag);
            acc = _mm256_add_epi32(acc, flag);
        }
    }
    uint32_t lanes[8];
    _mm256_storeu_si256((__m256i *)(void *)lanes, acc);
    uint32_t hits = 0;
    for (int k = 0; k < 8; ++k) {
        hits += lanes[k];
    }
    return hits + weigh_scalar(img, cls, i, n, x, y, s, hit);
}

/* 16 lanes with AVX-512F: compares give lane masks directly, and masked gathers keep a
 * per-lane default (pixel 0), so no blends are needed. */
/* 16 lanes: the 4 bytes ending with the pixel at off + 3 where `inside` (pixel 0, off = -1,
 * would read before the image: those lanes keep pixel0). */
__attribute__((target("avx512f"))) static inline __m512i zpix(const uint8_t *pix, __m512i off,
                                                              __mmask16 inside, __m512i pixel0)
{
    const __mmask16 gather = _mm512_mask_cmpneq_epi32_mask(inside, off, _mm512_set1_epi32(-1));
    return _mm512_mask_i32gather_epi32(pixel0, gather, off, pix, 1);
}

/* Lanes where pixel bytes v (from zpix) are inside and have class bit `bit`. */
__attribute__((target("avx512f"))) static inline __mmask16 zclass(const int *cls, __m512i v,
                                                                   __mmask16 inside, __m512i bit)
{
    const __m512i idx = _mm512_or_si512(
        _mm512_or_si512(_mm512_and_si512(_mm512_srli_epi32(v, 1), _mm512_set1_epi32(0x7c00)),
                        _mm512_and_si512(_mm512_srli_epi32(v, 14), _mm512_set1_epi32(0x3e0))),
        _mm512_srli_epi32(v, 27));
    const __m512i e = _mm512_mask_i32gather_epi32(_mm512_setzero_si512(), inside, idx, cls, 1);
    return _mm512_mask_test_epi32_mask(inside, e, bit);
}

__attribute__((target("avx512f"))) static inline __mmask16 zbits(
    const uint8_t *pix, const int *cls, __m512i off, __mmask16 inside, __m512i pixel0,
    __m512i bit)
{
    return zclass(cls, zpix(pix, off, inside, pixel0), inside, bit);
}

typedef struct {
    const uint8_t *pix;
    const int *cls;
    __m512i w, h, stride, pixel0, top, bottom;
} zctx;

/* The read offsets (pixel offset - 1; 0 when outside) and inside flags of a test pair's pixels
 * at column ix, rows floor(ya) and floor(yb). */
__attribute__((target("avx512f"))) static inline void zoffs(const zctx *c, __m512i ix,
                                                            __m512 ya, __m512 yb, __m512i off[2],
                                                            __mmask16 in[2])
{
    const __mmask16 in_x = _mm512_cmplt_epu32_mask(ix, c->w);
    const __m512i col3 = _mm512_add_epi32(_mm512_add_epi32(ix, ix),
                                          _mm512_add_epi32(ix, _mm512_set1_epi32(-1)));
    const __m512i iya = _mm512_cvttps_epi32(_mm512_floor_ps(ya));
    const __m512i iyb = _mm512_cvttps_epi32(_mm512_floor_ps(yb));
    in[0] = in_x & _mm512_cmplt_epu32_mask(iya, c->h);
    in[1] = in_x & _mm512_cmplt_epu32_mask(iyb, c->h);
    off[0] = _mm512_maskz_add_epi32(in[0], _mm512_mullo_epi32(iya, c->stride), col3);
    off[1] = _mm512_maskz_add_epi32(in[1], _mm512_mullo_epi32(iyb, c->stride), col3);
}

__attribute__((target("avx512f"))) static inline __mmask16 zpair(const zctx *c, __m512i ix,
                                                                  __m512 ya, __m512 yb)
{
    __m512i off[2];
    __mmask16 in[2];
    zoffs(c, ix, ya, yb, off, in);
    return zbits(c->pix, c->cls, off[0], in[0], c->pixel0, c->top)
           & zbits(c->pix, c->cls, off[1], in[1], c->pixel0, c->bottom);
}

__attribute__((target("avx512f"))) static uint32_t weigh_avx512(const colloc_image *img,
                                                                const uint8_t *cls, uint32_t n,
                                                                const float *x, const float *y,
                                                                const float *s, uint32_t *hit)
{
    const uint8_t *p0 = img->pixels;
    zctx c;
    c.pix = img->pixels;
    c.cls = (const int *)(const void *)cls;
    c.w = _mm512_set1_epi32((int)img->width);
    c.h = _mm512_set1_epi32((int)img->height);
    c.stride = _mm512_set1_epi32((int)(uint32_t)img->row_stride);
    c.pixel0 = _mm512_set1_epi32((int)((uint32_t)p0[0] << 8 | (uint32_t)p0[1] << 16
                                       | (uint32_t)p0[2] << 24));
    c.top = _mm512_set1_epi32(1);
    c.bottom = _mm512_set1_epi32(2);
    const __m512 q = _mm512_set1_ps(0.25f), h3 = _mm512_set1_ps(0.75f);
    const __m512 half = _mm512_set1_ps(0.5f), mq = _mm512_set1_ps(-0.25f);
    const __m512i one = _mm512_set1_epi32(1);
    uint32_t hits = 0, i = 0;
    /* as in weigh_avx2: the first pair's pixels of a block are read before any is tested */
    enum { B = 64 };
    __m512i first[B / 16][2];
    __mmask16 inside[B / 16][2];
    for (uint32_t len; i + 16 <= n; i += len) {
        len = n - i >= B ? B : (n - i) & ~15u;
        for (uint32_t k = 0; k < len; k += 16) {
            const __m512 yi = _mm512_loadu_ps(y + i + k);
            const __m512 d25 = _mm512_mul_ps(q, _mm512_loadu_ps(s + i + k));
            const __m512i ix0 = _mm512_cvttps_epi32(_mm512_floor_ps(_mm512_loadu_ps(x + i + k)));
            __m512i off[2];
            zoffs(&c, ix0, _mm512_sub_ps(yi, d25), _mm512_add_ps(yi, d25), off, inside[k / 16]);
            first[k / 16][0] = zpix(c.pix, off[0], inside[k / 16][0], c.pixel0);
            first[k / 16][1] = zpix(c.pix, off[1], inside[k / 16][1], c.pixel0);
        }
        for (uint32_t k = 0; k < len; k += 16) {
            const __mmask16 *in = inside[k / 16];
            __mmask16 ok = zclass(c.cls, first[k / 16][0], in[0], c.top)
                           & zclass(c.cls, first[k / 16][1], in[1], c.bottom);
            if (ok) {
                const __m512 xi = _mm512_loadu_ps(x + i + k), yi = _mm512_loadu_ps(y + i + k);
                const __m512 si = _mm512_loadu_ps(s + i + k);
                const __m512 d75 = _mm512_mul_ps(h3, si), d50 = _mm512_mul_ps(half, si);
                const __m512 ya = _mm512_sub_ps(yi, d50), yb = _mm512_add_ps(yi, d50);
                const __m512i ix0 = _mm512_cvttps_epi32(_mm512_floor_ps(xi));
                ok &= zpair(&c, ix0, _mm512_sub_ps(yi, d75), _mm512_add_ps(yi, d75));
                const __m512i ixl = _mm512_cvttps_epi32(
                    _mm512_floor_ps(_mm512_add_ps(xi, _mm512_mul_ps(mq, si))));
                ok &= zpair(&c, ixl, ya, yb);
                const __m512i ixr = _mm512_cvttps_epi32(
                    _mm512_floor_ps(_mm512_add_ps(xi, _mm512_mul_ps(q, si))));
                ok &= zpair(&c, ixr, ya, yb);
            }
            _mm512_storeu_si512((void *)(hit + i + k), _mm512_maskz_mov_epi32(ok, one));
            hits += (uint32_t)__builtin_popcount((unsigned)ok);
        }
    }
    return hits + weigh_avx2(img, cls, i, n, x, y, s, hit);
}

static int cpu_level(void)
{
    static int cached = -1;
    if (cached < 0) {
        __builtin_cpu_init();
        cached = __builtin_cpu_supports("avx512f") ? 2 : __builtin_cpu_supports("avx2") ? 1 : 0;
    }
    return cached;
}
#endif

uint32_t colloc_weigh(const colloc_image *img, const uint8_t *cls, uint32_t n,
                      const float *x, const float *y, const float *s, uint32_t *hit,
                      int max_level, uint8_t *map_buf, size_t map_cap)
{
#ifdef COLLOC_HAVE_AVX2
    const int level = max_level < cpu_level() ? max_level : cpu_level();
#else
    (void)max_level;
    const int level = 0;
#endif
    uint32_t hits;
    if (map_buf != NULL
        && colloc_classmap_weigh(img, cls, n, x, y, s, hit, level, map_buf, map_cap, &hits)) {
        return hits;
    }
#ifdef COLLOC_HAVE_AVX2
    if (level >= 2) {
        return weigh_avx512(img, cls, n, x, y, s, hit);
    }
    if (level == 1) {
        return weigh_avx2(img, cls, 0, n, x, y, s, hit);
    }
#endif
    return weigh_scalar(img, cls, 0, n, x, y, s, hit);
}

int colloc_weigh_simd_level(void)
{
#ifdef COLLOC_HAVE_AVX2
    return cpu_level();
#else
    return 0;
#endif
}
