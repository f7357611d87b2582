/* The class map of the weight step (docs/tracker-kernel.md). While a target is tracked, its
 * particles and their test pixels sit in a small box. Classifying that box once per frame (a
 * byte per pixel from the target's class table: bit 0 the top colour, bit 1 the bottom) turns
 * each test into one read from a small cache-resident map instead of a pixel read and a
 * dependent table read. The box must fit the caller's buffer (a few bytes per particle), so its
 * cost follows the target's size in the image, never the frame's; a spread-out (lost) target
 * keeps the direct tests of colloc_weigh.c. Results are identical either way.
 */
#include "colloc_classmap.h"

#include <string.h>

#include "colloc_pixel.h"
#include "colloc_simd.h"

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
static void classify_scalar(const uint8_t *px, uint32_t n, const uint8_t *classes, uint8_t *out)
{
    for (uint32_t c = 0; c < n; ++c, px += 3) {
        out[c] = classes[lut_index(px)];
    }
}

/* Class bytes of `rows` rows of n pixels, the first at px (image rows row_stride apart), into
 * out (rows w bytes apart). */
static void classify_rows_scalar(const uint8_t *px, size_t row_stride, uint32_t rows, uint32_t n,
                                 const uint8_t *classes, uint8_t *out, uint32_t w)
{
    for (uint32_t r = 0; r < rows; ++r, px += row_stride, out += w) {
        classify_scalar(px, n, classes, out);
    }
}

#ifdef COLLOC_HAVE_AVX2
/* classify_rows_scalar 8 pixels at a time: the 8 table indices computed in vector lanes, then
 * 8 byte reads (a gather of 8 costs more than these on Zen 3). A row's last group overlaps the
 * one before (it ends at the row's last pixel), so a row of >= 8 pixels has no scalar tail
 * (boxes are 30-40 pixels wide). A group reads 4 bytes past its last pixel, so the caller
 * passes `end`, the first byte past the image: a group that would read it goes through the
 * scalar loop. */
__attribute__((target("avx2"))) static void classify_rows_avx2(const uint8_t *px,
                                                               size_t row_stride, uint32_t rows,
                                                               uint32_t n, const uint8_t *end,
                                                               const uint8_t *classes,
                                                               uint8_t *out, uint32_t w)
{
    /* pixel k of a 12-byte group into 32-bit lane k as b | g << 8 | r << 16 */
    const __m256i spread = _mm256_setr_epi8(0, 1, 2, -1, 3, 4, 5, -1, 6, 7, 8, -1, 9, 10, 11, -1,
                                            0, 1, 2, -1, 3, 4, 5, -1, 6, 7, 8, -1, 9, 10, 11, -1);
    const __m256i m_b = _mm256_set1_epi32(0x7c00), m_g = _mm256_set1_epi32(0x3e0);
    const __m256i m_r = _mm256_set1_epi32(0x1f);
    if (n < 8) {
        classify_rows_scalar(px, row_stride, rows, n, classes, out, w);
        return;
    }
    for (uint32_t r = 0; r < rows; ++r, px += row_stride, out += w) {
        for (uint32_t c = 0;; c = c + 16 <= n ? c + 8 : n - 8) {
            const uint8_t *p = px + 3 * (size_t)c;
            if ((size_t)(end - p) < 28) {
                classify_scalar(p, n - c, classes, out + c);
                break;
            }
            const __m256i raw = _mm256_inserti128_si256(
                _mm256_castsi128_si256(_mm_loadu_si128((const __m128i *)(const void *)p)),
                _mm_loadu_si128((const __m128i *)(const void *)(p + 12)), 1);
            const __m256i v = _mm256_shuffle_epi8(raw, spread);
            /* idx = (b >> 3) << 10 | (g >> 3) << 5 | r >> 3 */
            const __m256i idx = _mm256_or_si256(
                _mm256_or_si256(_mm256_and_si256(_mm256_slli_epi32(v, 7), m_b),
                                _mm256_and_si256(_mm256_srli_epi32(v, 6), m_g)),
                _mm256_and_si256(_mm256_srli_epi32(v, 19), m_r));
            /* two lanes per 8-byte read, as in map_flags */
            uint64_t q[4] __attribute__((aligned(32)));
            _mm256_store_si256((__m256i *)(void *)q, idx);
            uint8_t *o = out + c;
            for (int k = 0; k < 4; ++k) {
                o[2 * k] = classes[(uint32_t)q[k]];
                o[2 * k + 1] = classes[q[k] >> 32];
            }
            if (c + 8 == n) {
                break;
            }
        }
    }
}
#endif

/* Class bytes of the box rows [r0, r1) at columns [c0, c1) (the image's), 0 in those rows'
 * other columns. */
static void classify_box(const colloc_image *img, const uint8_t *classes, const classmap *m,
                         int32_t r0, int32_t r1, int32_t c0, int32_t c1, int level, uint8_t *buf)
{
    const size_t w = m->w;
    const uint8_t *px = img->pixels + (size_t)(m->y0 + r0) * img->row_stride
                        + 3 * (size_t)(m->x0 + c0);
    uint8_t *out = buf + (size_t)r0 * w + (size_t)c0;
    const uint32_t rows = (uint32_t)(r1 - r0), n = (uint32_t)(c1 - c0);
    if (c0 > 0 || (size_t)c1 < w) {
        for (int32_t r = r0; r < r1; ++r) {
            memset(buf + (size_t)r * w, 0, (size_t)c0);
            memset(buf + (size_t)r * w + (size_t)c1, 0, w - (size_t)c1);
        }
    }
#ifdef COLLOC_HAVE_AVX2
    if (level >= 1) {
        const uint8_t *end = img->pixels + (size_t)(img->height - 1) * img->row_stride
                             + 3 * (size_t)img->width;
        classify_rows_avx2(px, img->row_stride, rows, n, end, classes, out, m->w);
        return;
    }
#else
    (void)level;
#endif
    classify_rows_scalar(px, img->row_stride, rows, n, classes, out, m->w);
}

/* Classifies the box of the n particles' test pixels into buf (cap bytes); 0 when it does not
 * fit (then the direct tests run). */
static int map_build(const colloc_image *img, const uint8_t *classes, uint32_t n, const float *x,
                     const float *y, const float *s, int level, uint8_t *buf, size_t cap,
                     classmap *m)
{
    /* a sample's box is inside the whole box: a lost target's spread is seen from a few */
    const uint32_t few = n < 64 ? n : 64;
    if (!map_box(few, x, y, s, 0, cap, m)
        || (few < n && !map_box(n, x, y, s, level, cap, m))) {
        return 0;
    }
    const int32_t w = (int32_t)m->w, h = (int32_t)m->h, bx0 = m->x0, by0 = m->y0;
    /* the box columns [c0, c1) and rows [r0, r1) that lie in the image */
    const int32_t c0 = bx0 < 0 ? -bx0 : 0;
    const int32_t right = (int32_t)img->width - bx0;
    const int32_t c1 = right < w ? (right > c0 ? right : c0) : w;
    const int32_t r0 = by0 < 0 ? (-by0 < h ? -by0 : h) : 0;
    const int32_t below = (int32_t)img->height - by0;
    const int32_t r1 = below < h ? (below > r0 ? below : r0) : h;
    memset(buf, 0, (size_t)r0 * (size_t)w);
    memset(buf + (size_t)r1 * (size_t)w, 0, (size_t)(h - r1) * (size_t)w);
    if (c0 < c1 && r0 < r1) {
        classify_box(img, classes, m, r0, r1, c0, c1, level, buf);
    } else {
        memset(buf + (size_t)r0 * (size_t)w, 0, (size_t)(r1 - r0) * (size_t)w);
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
 * half of the offset reads from the load ports, which bound this loop, to the ALUs. */
static inline uint32_t map_flags(const uint8_t *bits, const int32_t *off, uint32_t stride,
                                 uint32_t len, uint32_t *hit)
{
    uint32_t hits = 0, k = 0;
#if MAP_PAIRS
    for (; k + 2 <= len; k += 2) {
        /* above tests, then below: 4 offset pairs live at a time, not 8 (no reloads) */
        uint64_t o[4];
        for (uint32_t t = 0; t < 4; ++t) {
            memcpy(&o[t], off + 2 * t * stride + k, sizeof o[t]);
        }
        const uint32_t a0 = (uint32_t)bits[(uint32_t)o[0]] & bits[(uint32_t)o[1]]
                            & bits[(uint32_t)o[2]] & bits[(uint32_t)o[3]];
        const uint32_t a1 = (uint32_t)bits[o[0] >> 32] & bits[o[1] >> 32] & bits[o[2] >> 32]
                            & bits[o[3] >> 32];
        for (uint32_t t = 0; t < 4; ++t) {
            memcpy(&o[t], off + (2 * t + 1) * stride + k, sizeof o[t]);
        }
        const uint32_t b0 = (uint32_t)bits[(uint32_t)o[0]] & bits[(uint32_t)o[1]]
                            & bits[(uint32_t)o[2]] & bits[(uint32_t)o[3]];
        const uint32_t b1 = (uint32_t)bits[o[0] >> 32] & bits[o[1] >> 32] & bits[o[2] >> 32]
                            & bits[o[3] >> 32];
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

/* MAP_BLOCK particles at a time, as weigh_map_scalar: the 8 map offsets of each (3 columns x 6
 * rows) in vector registers, 8 lanes a step, then 8 byte loads each from the cache-resident map
 * (a little faster than gathers on Zen 3). A block of offsets is stored well before it is read
 * back, so the reads do not wait for the stores to retire (as they would in blocks of 8). */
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
    /* test t of particle k at MAP_BLOCK t + k */
    int32_t off[8 * MAP_BLOCK] __attribute__((aligned(32)));
    static const int ROW[8] = {0, 1, 2, 3, 4, 5, 4, 5}, COL[8] = {0, 0, 0, 0, 1, 1, 2, 2};
    for (uint32_t len; i + 8 <= n; i += len) {
        len = n - i >= MAP_BLOCK ? MAP_BLOCK : (n - i) & ~7u;
        for (uint32_t k = 0; k < len; k += 8) {
            const __m256 xi = _mm256_loadu_ps(x + i + k), yi = _mm256_loadu_ps(y + i + k);
            const __m256 si = _mm256_loadu_ps(s + i + k);
            const __m256 d25 = _mm256_mul_ps(q, si), d75 = _mm256_mul_ps(h3, si);
            const __m256 d50 = _mm256_mul_ps(half, si);
            const __m256 cols[3] = {xi, _mm256_add_ps(xi, _mm256_mul_ps(mq, si)),
                                    _mm256_add_ps(xi, d25)};
            __m256i cx[3];
            for (int c = 0; c < 3; ++c) {
                cx[c] = _mm256_sub_epi32(_mm256_cvttps_epi32(_mm256_floor_ps(cols[c])), x0);
            }
            const __m256i r[6] = {mrow(_mm256_sub_ps(yi, d25), y0, w),
                                  mrow(_mm256_add_ps(yi, d25), y0, w),
                                  mrow(_mm256_sub_ps(yi, d75), y0, w),
                                  mrow(_mm256_add_ps(yi, d75), y0, w),
                                  mrow(_mm256_sub_ps(yi, d50), y0, w),
                                  mrow(_mm256_add_ps(yi, d50), y0, w)};
            /* test t reads row band ROW[t] at column COL[t] (even t: above, odd t: below) */
            for (int t = 0; t < 8; ++t) {
                _mm256_store_si256((__m256i *)(void *)(off + MAP_BLOCK * t + k),
                                   _mm256_add_epi32(r[ROW[t]], cx[COL[t]]));
            }
        }
        hits += map_flags(bits, off, MAP_BLOCK, len, hit + i);
    }
    return hits + weigh_map_scalar(m, i, n, x, y, s, hit);
}
#endif

int colloc_classmap_weigh(const colloc_image *img, const uint8_t *classes, uint32_t n,
                          const float *x, const float *y, const float *s, uint32_t *hit,
                          int level, uint8_t *buf, size_t cap, uint32_t *hits)
{
    classmap m;
    if (!map_build(img, classes, n, x, y, s, level, buf, cap, &m)) {
        return 0;
    }
#ifdef COLLOC_HAVE_AVX2
    if (level >= 1) {
        *hits = weigh_map_avx2(&m, n, x, y, s, hit);
        return 1;
    }
#endif
    *hits = weigh_map_scalar(&m, 0, n, x, y, s, hit);
    return 1;
}
