/* Step 2 of docs/tracker-kernel.md: the pixel-pattern test of every particle.
 *
 * Direct tests read a pixel, then its LUT entry: a portable scalar loop, and (x86-64 with
 * GCC/Clang) AVX2 and AVX-512F loops that test 8 or 16 particles at once with gathers, chosen at
 * run time from the CPU. All read only bytes inside the image and the LUT (gathers are masked
 * at the two buffer ends).
 *
 * The class map: while a target is tracked, its particles and their test pixels sit in a small
 * box. Classifying that box once per frame (a byte per pixel: bit 0 the top colour, bit 1 the
 * bottom) turns each test into one read from a small cache-resident map instead of a pixel read
 * and a dependent LUT read (the box is classified 8 pixels per gather with AVX2). The box must
 * fit the caller's buffer (a few bytes per particle), so its cost follows the target's size in
 * the image, never the frame's; a spread-out (lost) target keeps the direct tests. Results are
 * identical either way.
 */
#include "colloc_weigh.h"

#include <stddef.h>
#include <stdint.h>
#include <string.h>

#include "colloc_simd.h"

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

/* Bits of mask carried by pixel (floor(fx), floor(fy)); 0 outside the image. Branch-free: an
 * outside pixel reads pixel 0 and is masked, so a test costs no misprediction. */
static inline uint32_t pixel_bits(const colloc_image *img, const uint16_t *lut, float fx,
                                  float fy, uint32_t mask)
{
    const int32_t ix = floor_i(fx), iy = floor_i(fy);
    const uint32_t inside = ((uint32_t)ix < img->width) & ((uint32_t)iy < img->height);
    const size_t off = ((size_t)(uint32_t)iy * img->row_stride + 3 * (size_t)(uint32_t)ix)
                       & (0 - (size_t)inside);
    return lut[lut_index(img->pixels + off)] & mask & (0u - inside);
}

/* Scalar test of particle (x, y, s): all 2P tests pass? PATTERN unrolled in the spec's order:
 * (0, .25), (0, .75), (-.25, .5), (.25, .5); above at y - py*s (top), below at y + py*s.
 * The first pair decides most particles; the other six run only when it passes (one branch). */
static inline uint32_t test_one(const colloc_image *img, const uint16_t *lut, uint16_t top,
                                uint16_t bottom, float x, float y, float s)
{
    const float d25 = 0.25f * s;
    const uint32_t first = (pixel_bits(img, lut, x, y - d25, top) != 0)
                           & (pixel_bits(img, lut, x, y + d25, bottom) != 0);
    if (!first) {
        return 0;
    }
    const float d75 = 0.75f * s, d50 = 0.5f * s;
    const float xl = x + -0.25f * s, xr = x + 0.25f * s;
    uint32_t ok = pixel_bits(img, lut, x, y - d75, top) != 0;
    ok &= pixel_bits(img, lut, x, y + d75, bottom) != 0;
    ok &= pixel_bits(img, lut, xl, y - d50, top) != 0;
    ok &= pixel_bits(img, lut, xl, y + d50, bottom) != 0;
    ok &= pixel_bits(img, lut, xr, y - d50, top) != 0;
    ok &= pixel_bits(img, lut, xr, y + d50, bottom) != 0;
    return ok;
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

/* The class map of one target on one frame: rows of w bytes from pixel (x0, y0). The box holds
 * every test pixel of the target's particles, inside the image or not (outside pixels are 0),
 * so a test reads the map at its offset with no bounds check. */
typedef struct {
    const uint8_t *bits;
    int32_t x0, y0;
    uint32_t w, h;
} classmap;

/* Extremes of the test pixels' coordinates over particles i0..n, folded into box (xlo, xhi,
 * ylo, yhi). They use the tests' own float expressions: x + (-0.25 s) <= x <= x + 0.25 s and
 * y - 0.75 s is the lowest row (rounding is monotonic), and floor of the extreme is the
 * extreme of the floors. */
static void box_scalar(uint32_t i0, uint32_t n, const float *x, const float *y, const float *s,
                       float box[4])
{
    float xlo = box[0], xhi = box[1], ylo = box[2], yhi = box[3];
    for (uint32_t i = i0; i < n; ++i) {
        const float l = x[i] + -0.25f * s[i], r = x[i] + 0.25f * s[i];
        const float d75 = 0.75f * s[i], a = y[i] - d75, b = y[i] + d75;
        xlo = l < xlo ? l : xlo;
        xhi = r > xhi ? r : xhi;
        ylo = a < ylo ? a : ylo;
        yhi = b > yhi ? b : yhi;
    }
    box[0] = xlo;
    box[1] = xhi;
    box[2] = ylo;
    box[3] = yhi;
}

#ifdef COLLOC_HAVE_AVX2
/* box_scalar 8 lanes at a time (min/max of finite floats: the same extremes). */
__attribute__((target("avx2"))) static void box_avx2(uint32_t n, const float *x, const float *y,
                                                     const float *s, float box[4])
{
    const __m256 q = _mm256_set1_ps(0.25f), mq = _mm256_set1_ps(-0.25f);
    const __m256 h3 = _mm256_set1_ps(0.75f);
    __m256 xlo = _mm256_set1_ps(box[0]), xhi = _mm256_set1_ps(box[1]);
    __m256 ylo = _mm256_set1_ps(box[2]), yhi = _mm256_set1_ps(box[3]);
    uint32_t i = 0;
    for (; i + 8 <= n; i += 8) {
        const __m256 xi = _mm256_loadu_ps(x + i), yi = _mm256_loadu_ps(y + i);
        const __m256 si = _mm256_loadu_ps(s + i), d75 = _mm256_mul_ps(h3, si);
        xlo = _mm256_min_ps(xlo, _mm256_add_ps(xi, _mm256_mul_ps(mq, si)));
        xhi = _mm256_max_ps(xhi, _mm256_add_ps(xi, _mm256_mul_ps(q, si)));
        ylo = _mm256_min_ps(ylo, _mm256_sub_ps(yi, d75));
        yhi = _mm256_max_ps(yhi, _mm256_add_ps(yi, d75));
    }
    float lanes[4][8];
    _mm256_storeu_ps(lanes[0], xlo);
    _mm256_storeu_ps(lanes[1], xhi);
    _mm256_storeu_ps(lanes[2], ylo);
    _mm256_storeu_ps(lanes[3], yhi);
    for (int k = 0; k < 8; ++k) {
        box[0] = lanes[0][k] < box[0] ? lanes[0][k] : box[0];
        box[1] = lanes[1][k] > box[1] ? lanes[1][k] : box[1];
        box[2] = lanes[2][k] < box[2] ? lanes[2][k] : box[2];
        box[3] = lanes[3][k] > box[3] ? lanes[3][k] : box[3];
    }
    box_scalar(i, n, x, y, s, box);
}
#endif

/* The box holding every test pixel of particles 0..n into m (bits not set); 0 when it would not
 * fit cap bytes. Particles lie in the image (predict clamps them), so the box reaches past it
 * by at most 0.75 s. */
static int map_box(uint32_t n, const float *x, const float *y, const float *s, int level,
                   size_t cap, classmap *m)
{
    float box[4] = {x[0], x[0], y[0], y[0]};
#ifdef COLLOC_HAVE_AVX2
    if (level >= 1) {
        box_avx2(n, x, y, s, box);
    } else {
        box_scalar(0, n, x, y, s, box);
    }
#else
    (void)level;
    box_scalar(0, n, x, y, s, box);
#endif
    const int32_t bx0 = floor_i(box[0]), bx1 = floor_i(box[1]), by0 = floor_i(box[2]);
    const int32_t by1 = floor_i(box[3]);
    const uint64_t w = (uint64_t)((int64_t)bx1 - bx0 + 1), h = (uint64_t)((int64_t)by1 - by0 + 1);
    m->x0 = bx0;
    m->y0 = by0;
    m->w = (uint32_t)w;
    m->h = (uint32_t)h;
    /* offsets are int32 (vector lanes) */
    return w * h <= cap && w * h < (1ULL << 31);
}

/* Class bytes of n pixels from px (bit 0 the top colour, bit 1 the bottom). */
static void classify_scalar(const uint8_t *px, uint32_t n, const uint16_t *lut, uint16_t top,
                            uint16_t bottom, uint8_t *out)
{
    for (uint32_t c = 0; c < n; ++c, px += 3) {
        const uint32_t e = lut[lut_index(px)];
        out[c] = (uint8_t)((uint32_t)((e & top) != 0) | (uint32_t)((e & bottom) != 0) << 1);
    }
}

#ifdef COLLOC_HAVE_AVX2
/* classify_scalar 8 pixels at a time: the LUT indices in vector lanes, one gather of the LUT
 * entries. It reads 4 bytes past the last pixel, so the caller passes `end`, the first byte
 * past the image: the last pixels before it go through the scalar loop. */
__attribute__((target("avx2"))) static void classify_avx2(const uint8_t *px, uint32_t n,
                                                          const uint8_t *end,
                                                          const uint16_t *lut, uint16_t top,
                                                          uint16_t bottom, uint8_t *out)
{
    /* pixel k of a 12-byte group into 32-bit lane k as b | g << 8 | r << 16 */
    const __m256i spread = _mm256_setr_epi8(0, 1, 2, -1, 3, 4, 5, -1, 6, 7, 8, -1, 9, 10, 11, -1,
                                            0, 1, 2, -1, 3, 4, 5, -1, 6, 7, 8, -1, 9, 10, 11, -1);
    const __m256i last_idx = _mm256_set1_epi32(COLLOC_LUT_SIZE - 1);
    const __m256i lut_last = _mm256_set1_epi32(lut[COLLOC_LUT_SIZE - 1]);
    const __m256i mtop = _mm256_set1_epi32(top), mbot = _mm256_set1_epi32(bottom);
    const __m256i one = _mm256_set1_epi32(1), two = _mm256_set1_epi32(2);
    const __m256i zero = _mm256_setzero_si256(), ones = _mm256_set1_epi32(-1);
    const int *lut32 = (const int *)(const void *)lut;
    uint32_t c = 0;
    for (; c + 8 <= n && (size_t)(end - px) >= 28; c += 8, px += 24) {
        const __m256i raw = _mm256_inserti128_si256(
            _mm256_castsi128_si256(_mm_loadu_si128((const __m128i *)(const void *)px)),
            _mm_loadu_si128((const __m128i *)(const void *)(px + 12)), 1);
        const __m256i v = _mm256_shuffle_epi8(raw, spread);
        /* idx = (b >> 3) << 10 | (g >> 3) << 5 | r >> 3 */
        const __m256i idx = _mm256_or_si256(
            _mm256_or_si256(_mm256_and_si256(_mm256_slli_epi32(v, 7), _mm256_set1_epi32(0x7c00)),
                            _mm256_and_si256(_mm256_srli_epi32(v, 6), _mm256_set1_epi32(0x3e0))),
            _mm256_and_si256(_mm256_srli_epi32(v, 19), _mm256_set1_epi32(0x1f)));
        /* the last entry's 4-byte read would end past the LUT: it comes from lut_last */
        const __m256i at_last = _mm256_cmpeq_epi32(idx, last_idx);
        __m256i e = _mm256_mask_i32gather_epi32(zero, lut32, idx,
                                                _mm256_xor_si256(at_last, ones), 2);
        e = _mm256_blendv_epi8(e, lut_last, at_last);
        const __m256i no_top = _mm256_cmpeq_epi32(_mm256_and_si256(e, mtop), zero);
        const __m256i no_bot = _mm256_cmpeq_epi32(_mm256_and_si256(e, mbot), zero);
        const __m256i cls = _mm256_or_si256(_mm256_andnot_si256(no_top, one),
                                            _mm256_andnot_si256(no_bot, two));
        /* 8 int32 -> 8 bytes: pack within each 128-bit half, then one dword from each */
        const __m256i p16 = _mm256_packus_epi32(cls, cls);
        const __m256i p8 = _mm256_packus_epi16(p16, p16);
        const uint32_t lo = (uint32_t)_mm_cvtsi128_si32(_mm256_castsi256_si128(p8));
        const uint32_t hi = (uint32_t)_mm_cvtsi128_si32(_mm256_extracti128_si256(p8, 1));
        memcpy(out + c, &lo, 4);
        memcpy(out + c + 4, &hi, 4);
    }
    classify_scalar(px, n - c, lut, top, bottom, out + c);
}
#endif

static void classify(const colloc_image *img, const uint8_t *px, uint32_t n, int level,
                     const uint16_t *lut, uint16_t top, uint16_t bottom, uint8_t *out)
{
#ifdef COLLOC_HAVE_AVX2
    if (level >= 1) {
        const uint8_t *end = img->pixels + (size_t)(img->height - 1) * img->row_stride
                             + 3 * (size_t)img->width;
        classify_avx2(px, n, end, lut, top, bottom, out);
        return;
    }
#else
    (void)img;
    (void)level;
#endif
    classify_scalar(px, n, lut, top, bottom, out);
}

/* Classifies the box of the n particles' test pixels into buf (cap bytes); 0 when it does not
 * fit (then the direct tests run). */
static int map_build(const colloc_image *img, const uint16_t *lut, uint16_t top,
                     uint16_t bottom, uint32_t n, const float *x, const float *y, const float *s,
                     int level, uint8_t *buf, size_t cap, classmap *m)
{
    /* a sample's box is inside the whole box: a lost target's spread is seen from a few */
    const uint32_t few = n < 64 ? n : 64;
    if (!map_box(few, x, y, s, 0, cap, m)
        || (few < n && !map_box(n, x, y, s, level, cap, m))) {
        return 0;
    }
    const int32_t w = (int32_t)m->w, h = (int32_t)m->h, bx0 = m->x0, by0 = m->y0;
    /* the box columns [c0, c1) that are image columns */
    const int32_t c0 = bx0 < 0 ? -bx0 : 0;
    const int32_t right = (int32_t)img->width - bx0;
    const int32_t c1 = right < w ? (right > c0 ? right : c0) : w;
    for (int32_t r = 0; r < h; ++r) {
        uint8_t *out = buf + (size_t)r * (size_t)w;
        const int32_t iy = by0 + r;
        if (iy < 0 || iy >= (int32_t)img->height || c0 >= c1) {
            memset(out, 0, (size_t)w);
            continue;
        }
        memset(out, 0, (size_t)c0);
        memset(out + c1, 0, (size_t)(w - c1));
        const uint8_t *px = img->pixels + (size_t)iy * img->row_stride + 3 * (size_t)(bx0 + c0);
        classify(img, px, (uint32_t)(c1 - c0), level, lut, top, bottom, out + c0);
    }
    m->bits = buf;
    return 1;
}

enum { MAP_BLOCK = 64 };

#if defined(__BYTE_ORDER__) && __BYTE_ORDER__ == __ORDER_LITTLE_ENDIAN__ && UINTPTR_MAX > 0xffffffffU
#define MAP_PAIRS 1
#else
#define MAP_PAIRS 0
#endif

/* hit[k] for k < len from the map bytes at the 8 offsets off[t * stride + k] of each particle
 * (even t: above pixels, bit 0; odd t: below pixels, bit 1); returns the hits. On 64-bit
 * little-endian CPUs two lanes' offsets come from one 8-byte read (offsets are >= 0): that moves
 * half of the offset reads from the load ports to the ALUs (-0.3..-0.5 ns/particle on Zen 3). */
static inline uint32_t map_flags(const uint8_t *bits, const int32_t *off, uint32_t stride,
                                 uint32_t len, uint32_t *hit)
{
    uint32_t hits = 0, k = 0;
#if MAP_PAIRS
    for (; k + 2 <= len; k += 2) {
        uint64_t o[8];
        for (uint32_t t = 0; t < 8; ++t) {
            memcpy(&o[t], off + t * stride + k, sizeof o[t]);
        }
        const uint32_t a0 = (uint32_t)bits[(uint32_t)o[0]] & bits[(uint32_t)o[2]]
                            & bits[(uint32_t)o[4]] & bits[(uint32_t)o[6]];
        const uint32_t b0 = (uint32_t)bits[(uint32_t)o[1]] & bits[(uint32_t)o[3]]
                            & bits[(uint32_t)o[5]] & bits[(uint32_t)o[7]];
        const uint32_t a1 = (uint32_t)bits[o[0] >> 32] & bits[o[2] >> 32] & bits[o[4] >> 32]
                            & bits[o[6] >> 32];
        const uint32_t b1 = (uint32_t)bits[o[1] >> 32] & bits[o[3] >> 32] & bits[o[5] >> 32]
                            & bits[o[7] >> 32];
        hit[k] = a0 & (b0 >> 1) & 1u;
        hit[k + 1] = a1 & (b1 >> 1) & 1u;
        hits += hit[k] + hit[k + 1];
    }
#endif
    for (; k < len; ++k) {
        const int32_t *o = off + k;
        const uint32_t above = (uint32_t)bits[o[0]] & bits[o[2 * stride]] & bits[o[4 * stride]]
                               & bits[o[6 * stride]];
        const uint32_t below = (uint32_t)bits[o[stride]] & bits[o[3 * stride]]
                               & bits[o[5 * stride]] & bits[o[7 * stride]];
        const uint32_t flag = above & (below >> 1) & 1u;
        hit[k] = flag;
        hits += flag;
    }
    return hits;
}

/* All eight map tests, branch-free, MAP_BLOCK particles at a time: first the 8 offsets of each
 * (3 columns x 6 rows: a loop the compiler vectorises, NEON included), then the byte loads.
 * Above pixels need bit 0, below pixels bit 1. */
static uint32_t weigh_map_scalar(const classmap *m, uint32_t i0, uint32_t n, const float *x,
                                 const float *y, const float *s, uint32_t *hit)
{
    const int32_t x0 = m->x0, y0 = m->y0, w = (int32_t)m->w;
    const uint8_t *bits = m->bits;
    int32_t off[8 * MAP_BLOCK]; /* test t of particle k at t * MAP_BLOCK + k */
    uint32_t hits = 0;
    for (uint32_t b = i0; b < n; b += MAP_BLOCK) {
        const uint32_t len = n - b < MAP_BLOCK ? n - b : MAP_BLOCK;
        for (uint32_t k = 0; k < len; ++k) {
            const float xi = x[b + k], yi = y[b + k], si = s[b + k];
            const float d25 = 0.25f * si, d75 = 0.75f * si, d50 = 0.5f * si;
            const int32_t c0 = floor_i(xi) - x0, cl = floor_i(xi + -0.25f * si) - x0;
            const int32_t cr = floor_i(xi + d25) - x0;
            const int32_t a50 = (floor_i(yi - d50) - y0) * w, b50 = (floor_i(yi + d50) - y0) * w;
            off[0 * MAP_BLOCK + k] = (floor_i(yi - d25) - y0) * w + c0;
            off[1 * MAP_BLOCK + k] = (floor_i(yi + d25) - y0) * w + c0;
            off[2 * MAP_BLOCK + k] = (floor_i(yi - d75) - y0) * w + c0;
            off[3 * MAP_BLOCK + k] = (floor_i(yi + d75) - y0) * w + c0;
            off[4 * MAP_BLOCK + k] = a50 + cl;
            off[5 * MAP_BLOCK + k] = b50 + cl;
            off[6 * MAP_BLOCK + k] = a50 + cr;
            off[7 * MAP_BLOCK + k] = b50 + cr;
        }
        hits += map_flags(bits, off, MAP_BLOCK, len, hit + b);
    }
    return hits;
}

#ifdef COLLOC_HAVE_AVX2

/* Map row offset (cy * w) of 8 rows floor(fy). */
__attribute__((target("avx2"))) static inline __m256i mrow(__m256 fy, __m256i y0, __m256i w)
{
    return _mm256_mullo_epi32(_mm256_sub_epi32(_mm256_cvttps_epi32(_mm256_floor_ps(fy)), y0), w);
}

/* 8 particles at a time: the 8 map offsets of each (3 columns x 6 rows) in vector registers,
 * then 64 byte loads from the cache-resident map (a little faster than gathers on Zen 3). */
__attribute__((target("avx2"))) static uint32_t weigh_map_avx2(const classmap *m, uint32_t n,
                                                               const float *x, const float *y,
                                                               const float *s, uint32_t *hit)
{
    const __m256i x0 = _mm256_set1_epi32(m->x0), y0 = _mm256_set1_epi32(m->y0);
    const __m256i w = _mm256_set1_epi32((int)m->w);
    const __m256 q = _mm256_set1_ps(0.25f), h3 = _mm256_set1_ps(0.75f);
    const __m256 half = _mm256_set1_ps(0.5f), mq = _mm256_set1_ps(-0.25f);
    const uint8_t *bits = m->bits;
    uint32_t hits = 0, i = 0;
    int32_t off[8 * 8] __attribute__((aligned(32))); /* test t of lane l at 8 t + l */
    static const int ROW[8] = {0, 1, 2, 3, 4, 5, 4, 5}, COL[8] = {0, 0, 0, 0, 1, 1, 2, 2};
    for (; i + 8 <= n; i += 8) {
        const __m256 xi = _mm256_loadu_ps(x + i), yi = _mm256_loadu_ps(y + i);
        const __m256 si = _mm256_loadu_ps(s + i);
        const __m256 d25 = _mm256_mul_ps(q, si), d75 = _mm256_mul_ps(h3, si);
        const __m256 d50 = _mm256_mul_ps(half, si);
        const __m256 cols[3] = {xi, _mm256_add_ps(xi, _mm256_mul_ps(mq, si)),
                                _mm256_add_ps(xi, d25)};
        __m256i cx[3];
        for (int k = 0; k < 3; ++k) {
            cx[k] = _mm256_sub_epi32(_mm256_cvttps_epi32(_mm256_floor_ps(cols[k])), x0);
        }
        const __m256i r[6] = {mrow(_mm256_sub_ps(yi, d25), y0, w),
                              mrow(_mm256_add_ps(yi, d25), y0, w),
                              mrow(_mm256_sub_ps(yi, d75), y0, w),
                              mrow(_mm256_add_ps(yi, d75), y0, w),
                              mrow(_mm256_sub_ps(yi, d50), y0, w),
                              mrow(_mm256_add_ps(yi, d50), y0, w)};
        /* test t reads row band ROW[t] at column COL[t] (even t: above, odd t: below) */
        for (int t = 0; t < 8; ++t) {
            _mm256_store_si256((__m256i *)(void *)(off + 8 * t),
                               _mm256_add_epi32(r[ROW[t]], cx[COL[t]]));
        }
        hits += map_flags(bits, off, 8, 8, hit + i);
    }
    return hits + weigh_map_scalar(m, i, n, x, y, s, hit);
}

/* Per-frame constants of the vector test. */
typedef struct {
    const uint8_t *pix;     /* reads are 4 bytes at offset - 1: they end at the red byte */
    const int *lut;
    __m256i w, h, stride, minus1, lut_last_idx;
    __m256i pixel0;         /* pixel 0 as that read would see it (the read would start before) */
    __m256i lut_last;       /* lut[COLLOC_LUT_SIZE - 1] (its 4-byte read would end past it) */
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

/* 8 lanes: all-ones where the pixel whose bytes end at offm1 + 3 (valid where `inside`) carries
 * a bit of mask. Outside lanes are masked out of both gathers; pixel 0 (offm1 = -1) would read
 * before the image, so its lanes take the pixel read once per frame instead. */
__attribute__((target("avx2"))) static inline __m256i vbits(const vctx *c, __m256i off,
                                                            __m256i inside, __m256i mask)
{
    const __m256i zero = _mm256_setzero_si256();
    const __m256i at0 = _mm256_cmpeq_epi32(off, c->minus1); /* pixel 0 */
    __m256i v = _mm256_mask_i32gather_epi32(zero, (const int *)(const void *)c->pix, off,
                                            _mm256_andnot_si256(at0, inside), 1);
    v = _mm256_blendv_epi8(v, c->pixel0, at0);
    /* bytes (prev, b, g, r): idx = (b >> 3) << 10 | (g >> 3) << 5 | (r >> 3) */
    const __m256i idx = _mm256_or_si256(
        _mm256_or_si256(_mm256_and_si256(_mm256_srli_epi32(v, 1), _mm256_set1_epi32(0x7c00)),
                        _mm256_and_si256(_mm256_srli_epi32(v, 14), _mm256_set1_epi32(0x3e0))),
        _mm256_srli_epi32(v, 27));
    const __m256i last = _mm256_cmpeq_epi32(idx, c->lut_last_idx);
    __m256i e = _mm256_mask_i32gather_epi32(zero, c->lut, idx,
                                            _mm256_xor_si256(last, c->minus1), 2);
    e = _mm256_blendv_epi8(e, c->lut_last, last);
    /* masks are < 2^16, so the low half of the 32-bit read is the entry */
    return _mm256_cmpgt_epi32(_mm256_and_si256(_mm256_and_si256(e, mask), inside), zero);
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

__attribute__((target("avx2"))) static uint32_t weigh_avx2(const colloc_image *img,
                                                           const uint16_t *lut, uint16_t top,
                                                           uint16_t bottom, uint32_t i0,
                                                           uint32_t n,
                                                           const float *x, const float *y,
                                                           const float *s, uint32_t *hit)
{
    vctx c;
    c.pix = img->pixels;
    c.lut = (const int *)(const void *)lut;
    c.w = _mm256_set1_epi32((int)img->width);
    c.h = _mm256_set1_epi32((int)img->height);
    c.stride = _mm256_set1_epi32((int)(uint32_t)img->row_stride);
    c.minus1 = _mm256_set1_epi32(-1);
    c.lut_last_idx = _mm256_set1_epi32(COLLOC_LUT_SIZE - 1);
    const uint8_t *p0 = img->pixels;
    c.pixel0 = _mm256_set1_epi32((int)((uint32_t)p0[0] << 8 | (uint32_t)p0[1] << 16
                                       | (uint32_t)p0[2] << 24));
    c.lut_last = _mm256_set1_epi32((int)lut[COLLOC_LUT_SIZE - 1]);
    const __m256i mtop = _mm256_set1_epi32(top), mbot = _mm256_set1_epi32(bottom);
    const __m256i one = _mm256_set1_epi32(1);
    const __m256 q = _mm256_set1_ps(0.25f), h3 = _mm256_set1_ps(0.75f);
    const __m256 half = _mm256_set1_ps(0.5f), mq = _mm256_set1_ps(-0.25f);
    __m256i acc = _mm256_setzero_si256();
    uint32_t i = i0;
    for (; i + 8 <= n; i += 8) {
        const __m256 xi = _mm256_loadu_ps(x + i), yi = _mm256_loadu_ps(y + i);
        const __m256 si = _mm256_loadu_ps(s + i);
        const __m256 d25 = _mm256_mul_ps(q, si);
        const __m256i ix0 = vfloor(xi);
        const __m256i in0 = vin(&c, ix0, c.w), col0 = vcol3(ix0);
        __m256i ok = vpair(&c, col0, in0, _mm256_sub_ps(yi, d25), _mm256_add_ps(yi, d25), mtop,
                           mbot);
        /* most lanes of a lost target fail the first pair: skip the rest when all do */
        if (!_mm256_testz_si256(ok, ok)) {
            const __m256 d75 = _mm256_mul_ps(h3, si), d50 = _mm256_mul_ps(half, si);
            const __m256 ya = _mm256_sub_ps(yi, d50), yb = _mm256_add_ps(yi, d50);
            ok = _mm256_and_si256(ok, vpair(&c, col0, in0, _mm256_sub_ps(yi, d75),
                                            _mm256_add_ps(yi, d75), mtop, mbot));
            const __m256i ixl = vfloor(_mm256_add_ps(xi, _mm256_mul_ps(mq, si)));
            ok = _mm256_and_si256(ok, vpair(&c, vcol3(ixl), vin(&c, ixl, c.w), ya, yb, mtop,
                                            mbot));
            const __m256i ixr = vfloor(_mm256_add_ps(xi, d25));
            ok = _mm256_and_si256(ok, vpair(&c, vcol3(ixr), vin(&c, ixr, c.w), ya, yb, mtop,
                                            mbot));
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

/* 16 lanes with AVX-512F: compares give lane masks directly, and masked gathers keep a
 * per-lane default (pixel 0, the last LUT entry), so no blends are needed. */
__attribute__((target("avx512f"))) static inline __mmask16 zbits(
    const uint8_t *pix, const int *lut, __m512i off, __mmask16 inside, __m512i pixel0,
    __m512i lut_last, __m512i mask)
{
    const __mmask16 gather = _mm512_mask_cmpneq_epi32_mask(inside, off, _mm512_set1_epi32(-1));
    const __m512i v = _mm512_mask_i32gather_epi32(pixel0, gather, off, pix, 1);
    const __m512i idx = _mm512_or_si512(
        _mm512_or_si512(_mm512_and_si512(_mm512_srli_epi32(v, 1), _mm512_set1_epi32(0x7c00)),
                        _mm512_and_si512(_mm512_srli_epi32(v, 14), _mm512_set1_epi32(0x3e0))),
        _mm512_srli_epi32(v, 27));
    const __mmask16 not_last = _mm512_mask_cmpneq_epi32_mask(
        inside, idx, _mm512_set1_epi32(COLLOC_LUT_SIZE - 1));
    const __m512i e = _mm512_mask_i32gather_epi32(lut_last, not_last, idx, lut, 2);
    return _mm512_mask_test_epi32_mask(inside, e, mask);
}

typedef struct {
    const uint8_t *pix;
    const int *lut;
    __m512i w, h, stride, pixel0, lut_last, top, bottom;
} zctx;

__attribute__((target("avx512f"))) static inline __mmask16 zpair(const zctx *c, __m512i ix,
                                                                  __m512 ya, __m512 yb)
{
    const __mmask16 in_x = _mm512_cmplt_epu32_mask(ix, c->w);
    const __m512i col3 = _mm512_add_epi32(_mm512_add_epi32(ix, ix),
                                          _mm512_add_epi32(ix, _mm512_set1_epi32(-1)));
    const __m512i iya = _mm512_cvttps_epi32(_mm512_floor_ps(ya));
    const __m512i iyb = _mm512_cvttps_epi32(_mm512_floor_ps(yb));
    const __mmask16 in_a = in_x & _mm512_cmplt_epu32_mask(iya, c->h);
    const __mmask16 in_b = in_x & _mm512_cmplt_epu32_mask(iyb, c->h);
    const __m512i off_a = _mm512_maskz_add_epi32(in_a, _mm512_mullo_epi32(iya, c->stride), col3);
    const __m512i off_b = _mm512_maskz_add_epi32(in_b, _mm512_mullo_epi32(iyb, c->stride), col3);
    return zbits(c->pix, c->lut, off_a, in_a, c->pixel0, c->lut_last, c->top)
           & zbits(c->pix, c->lut, off_b, in_b, c->pixel0, c->lut_last, c->bottom);
}

__attribute__((target("avx512f"))) static uint32_t weigh_avx512(const colloc_image *img,
                                                                const uint16_t *lut,
                                                                uint16_t top, uint16_t bottom,
                                                                uint32_t n, const float *x,
                                                                const float *y, const float *s,
                                                                uint32_t *hit)
{
    const uint8_t *p0 = img->pixels;
    zctx c;
    c.pix = img->pixels;
    c.lut = (const int *)(const void *)lut;
    c.w = _mm512_set1_epi32((int)img->width);
    c.h = _mm512_set1_epi32((int)img->height);
    c.stride = _mm512_set1_epi32((int)(uint32_t)img->row_stride);
    c.pixel0 = _mm512_set1_epi32((int)((uint32_t)p0[0] << 8 | (uint32_t)p0[1] << 16
                                       | (uint32_t)p0[2] << 24));
    c.lut_last = _mm512_set1_epi32((int)lut[COLLOC_LUT_SIZE - 1]);
    c.top = _mm512_set1_epi32(top);
    c.bottom = _mm512_set1_epi32(bottom);
    const __m512 q = _mm512_set1_ps(0.25f), h3 = _mm512_set1_ps(0.75f);
    const __m512 half = _mm512_set1_ps(0.5f), mq = _mm512_set1_ps(-0.25f);
    const __m512i one = _mm512_set1_epi32(1);
    uint32_t hits = 0, i = 0;
    for (; i + 16 <= n; i += 16) {
        const __m512 xi = _mm512_loadu_ps(x + i), yi = _mm512_loadu_ps(y + i);
        const __m512 si = _mm512_loadu_ps(s + i);
        const __m512 d25 = _mm512_mul_ps(q, si);
        const __m512i ix0 = _mm512_cvttps_epi32(_mm512_floor_ps(xi));
        __mmask16 ok = zpair(&c, ix0, _mm512_sub_ps(yi, d25), _mm512_add_ps(yi, d25));
        if (ok) {
            const __m512 d75 = _mm512_mul_ps(h3, si), d50 = _mm512_mul_ps(half, si);
            const __m512 ya = _mm512_sub_ps(yi, d50), yb = _mm512_add_ps(yi, d50);
            ok &= zpair(&c, ix0, _mm512_sub_ps(yi, d75), _mm512_add_ps(yi, d75));
            const __m512i ixl =
                _mm512_cvttps_epi32(_mm512_floor_ps(_mm512_add_ps(xi, _mm512_mul_ps(mq, si))));
            ok &= zpair(&c, ixl, ya, yb);
            const __m512i ixr = _mm512_cvttps_epi32(_mm512_floor_ps(_mm512_add_ps(xi, d25)));
            ok &= zpair(&c, ixr, ya, yb);
        }
        _mm512_storeu_si512((void *)(hit + i), _mm512_maskz_mov_epi32(ok, one));
        hits += (uint32_t)__builtin_popcount((unsigned)ok);
    }
    return hits + weigh_avx2(img, lut, top, bottom, i, n, x, y, s, hit);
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

uint32_t colloc_weigh(const colloc_image *img, const uint16_t *lut, uint16_t top,
                      uint16_t bottom, uint32_t n, const float *x, const float *y,
                      const float *s, uint32_t *hit, int max_level, uint8_t *map_buf,
                      size_t map_cap)
{
    classmap m;
#ifdef COLLOC_HAVE_AVX2
    const int level = max_level < cpu_level() ? max_level : cpu_level();
#else
    (void)max_level;
    const int level = 0;
#endif
    if (map_buf != NULL && map_build(img, lut, top, bottom, n, x, y, s, level, map_buf, map_cap,
                                     &m)) {
#ifdef COLLOC_HAVE_AVX2
        if (level >= 1) {
            return weigh_map_avx2(&m, n, x, y, s, hit);
        }
#endif
        return weigh_map_scalar(&m, 0, n, x, y, s, hit);
    }
#ifdef COLLOC_HAVE_AVX2
    if (level >= 2) {
        return weigh_avx512(img, lut, top, bottom, n, x, y, s, hit);
    }
    if (level == 1) {
        return weigh_avx2(img, lut, top, bottom, 0, n, x, y, s, hit);
    }
#endif
    return weigh_scalar(img, lut, top, bottom, 0, n, x, y, s, hit);
}

int colloc_weigh_simd_level(void)
{
#ifdef COLLOC_HAVE_AVX2
    return cpu_level();
#else
    return 0;
#endif
}
