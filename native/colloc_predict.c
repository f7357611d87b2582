/* Step 1 of docs/tracker-kernel.md, predict: a vector loop over the particles of one target.
 *
 * The portable loop is plain C that compilers vectorise. With AVX2 (and no AVX-512), the same
 * operations in the same order are written with intrinsics, for one reason: Irwin-Hall's sum of
 * a hash's four bytes is two multiply-add instructions (vpmaddubsw, vpmaddwd) there, against
 * nine shifts, masks and adds in the compiled loop. Results are identical.
 */
#include "colloc_predict.h"

#include <stddef.h>

#include "colloc_rng.h"
#include "colloc_simd.h"
#include "colloc_weigh.h"

static inline float clampf(float v, float lo, float hi)
{
    v = v < lo ? lo : v;
    return v > hi ? hi : v;
}

/* The portable loops, from particle i0 (GCC builds AVX2/AVX-512 clones on x86-64). */
COLLOC_CLONES
static void predict_loops(const colloc_pf_params *p, uint32_t fkey, uint32_t g0, uint32_t i0,
                          uint32_t n, int is_lost, float w, float h, const float *restrict in,
                          float *restrict out)
{
    const float *x = in, *y = in + n, *vx = in + 2 * (size_t)n, *vy = in + 3 * (size_t)n;
    const float *s = in + 4 * (size_t)n;
    float *ox = out, *oy = out + n, *ovx = out + 2 * (size_t)n, *ovy = out + 3 * (size_t)n;
    float *os = out + 4 * (size_t)n;
    const float sig = is_lost ? p->sigma_pos_lost_px : p->sigma_pos_px;
    const float sv = p->sigma_vel_px, damp = p->velocity_damping, srel = p->sigma_scale_rel;
    const float s_min = p->scale_min_px, s_max = p->scale_max_px, s_range = s_max - s_min;
    const float xmax = w - 1.0f, ymax = h - 1.0f, frac = p->reseed_fraction;
    if (!is_lost) {
        for (uint32_t i = i0; i < n; ++i) {
            const uint32_t key = colloc_particle_key(fkey, g0 + i);
            const float xi = x[i] + vx[i] + sig * colloc_normal(colloc_draw(key, 0));
            const float yi = y[i] + vy[i] + sig * colloc_normal(colloc_draw(key, 1));
            ovx[i] = damp * vx[i] + sv * colloc_normal(colloc_draw(key, 2));
            ovy[i] = damp * vy[i] + sv * colloc_normal(colloc_draw(key, 3));
            os[i] = clampf(s[i] * (1.0f + srel * colloc_normal(colloc_draw(key, 4))), s_min, s_max);
            ox[i] = clampf(xi, 0.0f, xmax);
            oy[i] = clampf(yi, 0.0f, ymax);
        }
        return;
    }
    for (uint32_t i = i0; i < n; ++i) {
        const uint32_t key = colloc_particle_key(fkey, g0 + i);
        float xi = x[i] + vx[i] + sig * colloc_normal(colloc_draw(key, 0));
        float yi = y[i] + vy[i] + sig * colloc_normal(colloc_draw(key, 1));
        float vxi = damp * vx[i] + sv * colloc_normal(colloc_draw(key, 2));
        float vyi = damp * vy[i] + sv * colloc_normal(colloc_draw(key, 3));
        float si = clampf(s[i] * (1.0f + srel * colloc_normal(colloc_draw(key, 4))), s_min, s_max);
        /* branch-free reseed so the loop stays a vector loop */
        const float u5 = colloc_uniform(colloc_draw(key, 5));
        const float rx = colloc_uniform(colloc_draw(key, 6)) * w;
        const float ry = colloc_uniform(colloc_draw(key, 7)) * h;
        const float rs = s_min + colloc_uniform(colloc_draw(key, 8)) * s_range;
        xi = u5 < frac ? rx : xi;
        yi = u5 < frac ? ry : yi;
        vxi = u5 < frac ? 0.0f : vxi;
        vyi = u5 < frac ? 0.0f : vyi;
        si = u5 < frac ? rs : si;
        ox[i] = clampf(xi, 0.0f, xmax);
        oy[i] = clampf(yi, 0.0f, ymax);
        ovx[i] = vxi;
        ovy[i] = vyi;
        os[i] = si;
    }
}

#ifdef COLLOC_HAVE_AVX2
__attribute__((target("avx2"))) static inline __m256i mix32_avx2(__m256i x)
{
    x = _mm256_xor_si256(x, _mm256_srli_epi32(x, 16));
    x = _mm256_mullo_epi32(x, _mm256_set1_epi32((int)COLLOC_MIX_M1));
    x = _mm256_xor_si256(x, _mm256_srli_epi32(x, 15));
    x = _mm256_mullo_epi32(x, _mm256_set1_epi32((int)COLLOC_MIX_M2));
    return _mm256_xor_si256(x, _mm256_srli_epi32(x, 16));
}

/* colloc_draw of 8 keys for draw index k */
__attribute__((target("avx2"))) static inline __m256i draw_avx2(__m256i key, uint32_t k)
{
    return mix32_avx2(_mm256_add_epi32(key, _mm256_set1_epi32((int)(k * COLLOC_GOLDEN))));
}

/* colloc_normal: the byte sum through two multiply-adds (no overflow: 2 x 255, then 4 x 255) */
__attribute__((target("avx2"))) static inline __m256 normal_avx2(__m256i h)
{
    const __m256i pairs = _mm256_maddubs_epi16(h, _mm256_set1_epi8(1));
    const __m256i sum = _mm256_madd_epi16(pairs, _mm256_set1_epi16(1));
    return _mm256_mul_ps(_mm256_cvtepi32_ps(_mm256_sub_epi32(sum, _mm256_set1_epi32(510))),
                         _mm256_set1_ps(COLLOC_NORMAL_SCALE));
}

__attribute__((target("avx2"))) static inline __m256 uniform_avx2(__m256i h)
{
    return _mm256_mul_ps(_mm256_cvtepi32_ps(_mm256_srli_epi32(h, 8)),
                         _mm256_set1_ps(COLLOC_UNIFORM_SCALE));
}

/* clampf: max(lo, v) and min(hi, v) return v for a NaN v, as the C comparisons do */
__attribute__((target("avx2"))) static inline __m256 clamp_avx2(__m256 v, __m256 lo, __m256 hi)
{
    return _mm256_min_ps(hi, _mm256_max_ps(lo, v));
}

/* predict_loops 8 particles at a time; returns the first particle it did not do. is_lost is a
 * constant at each call, so each caller gets its own loop. */
__attribute__((target("avx2"))) static inline uint32_t predict_avx2_body(
    const colloc_pf_params *p, uint32_t fkey, uint32_t g0, uint32_t n, const int is_lost,
    float w, float h, const float *restrict in, float *restrict out)
{
    const float *x = in, *y = in + n, *vx = in + 2 * (size_t)n, *vy = in + 3 * (size_t)n;
    const float *s = in + 4 * (size_t)n;
    float *ox = out, *oy = out + n, *ovx = out + 2 * (size_t)n, *ovy = out + 3 * (size_t)n;
    float *os = out + 4 * (size_t)n;
    const __m256 sig = _mm256_set1_ps(is_lost ? p->sigma_pos_lost_px : p->sigma_pos_px);
    const __m256 sv = _mm256_set1_ps(p->sigma_vel_px), damp = _mm256_set1_ps(p->velocity_damping);
    const __m256 srel = _mm256_set1_ps(p->sigma_scale_rel), one = _mm256_set1_ps(1.0f);
    const __m256 s_min = _mm256_set1_ps(p->scale_min_px), s_max = _mm256_set1_ps(p->scale_max_px);
    const __m256 s_range = _mm256_set1_ps(p->scale_max_px - p->scale_min_px);
    const __m256 zero = _mm256_setzero_ps(), xmax = _mm256_set1_ps(w - 1.0f);
    const __m256 ymax = _mm256_set1_ps(h - 1.0f), vw = _mm256_set1_ps(w), vh = _mm256_set1_ps(h);
    const __m256 frac = _mm256_set1_ps(p->reseed_fraction);
    const __m256i vfkey = _mm256_set1_epi32((int)fkey);
    const __m256i gstep = _mm256_set1_epi32((int)(8U * COLLOC_KEY_MUL));
    /* g * COLLOC_KEY_MUL of the 8 lanes, advanced by addition (wrapping, as in uint32) */
    __m256i gmul = _mm256_mullo_epi32(
        _mm256_add_epi32(_mm256_set1_epi32((int)g0), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7)),
        _mm256_set1_epi32((int)COLLOC_KEY_MUL));
    uint32_t i = 0;
    /* two blocks per iteration: a lost target's nine hash chains per block then overlap more */
#pragma GCC unroll 2
    for (; i + 8 <= n; i += 8, gmul = _mm256_add_epi32(gmul, gstep)) {
        const __m256i key = mix32_avx2(_mm256_xor_si256(vfkey, gmul));
        const __m256 xi0 = _mm256_loadu_ps(x + i), yi0 = _mm256_loadu_ps(y + i);
        const __m256 vxi0 = _mm256_loadu_ps(vx + i), vyi0 = _mm256_loadu_ps(vy + i);
        const __m256 si0 = _mm256_loadu_ps(s + i);
        __m256 xi = _mm256_add_ps(_mm256_add_ps(xi0, vxi0),
                                  _mm256_mul_ps(sig, normal_avx2(draw_avx2(key, 0))));
        __m256 yi = _mm256_add_ps(_mm256_add_ps(yi0, vyi0),
                                  _mm256_mul_ps(sig, normal_avx2(draw_avx2(key, 1))));
        __m256 vxi = _mm256_add_ps(_mm256_mul_ps(damp, vxi0),
                                   _mm256_mul_ps(sv, normal_avx2(draw_avx2(key, 2))));
        __m256 vyi = _mm256_add_ps(_mm256_mul_ps(damp, vyi0),
                                   _mm256_mul_ps(sv, normal_avx2(draw_avx2(key, 3))));
        const __m256 grow = _mm256_add_ps(one, _mm256_mul_ps(srel, normal_avx2(draw_avx2(key, 4))));
        __m256 si = clamp_avx2(_mm256_mul_ps(si0, grow), s_min, s_max);
        if (is_lost) {
            const __m256 reseed = _mm256_cmp_ps(uniform_avx2(draw_avx2(key, 5)), frac, _CMP_LT_OQ);
            const __m256 rx = _mm256_mul_ps(uniform_avx2(draw_avx2(key, 6)), vw);
            const __m256 ry = _mm256_mul_ps(uniform_avx2(draw_avx2(key, 7)), vh);
            const __m256 us = uniform_avx2(draw_avx2(key, 8));
            const __m256 rs = _mm256_add_ps(s_min, _mm256_mul_ps(us, s_range));
            xi = _mm256_blendv_ps(xi, rx, reseed);
            yi = _mm256_blendv_ps(yi, ry, reseed);
            vxi = _mm256_blendv_ps(vxi, zero, reseed);
            vyi = _mm256_blendv_ps(vyi, zero, reseed);
            si = _mm256_blendv_ps(si, rs, reseed);
        }
        _mm256_storeu_ps(ox + i, clamp_avx2(xi, zero, xmax));
        _mm256_storeu_ps(oy + i, clamp_avx2(yi, zero, ymax));
        _mm256_storeu_ps(ovx + i, vxi);
        _mm256_storeu_ps(ovy + i, vyi);
        _mm256_storeu_ps(os + i, si);
    }
    return i;
}

__attribute__((target("avx2"))) static uint32_t predict_avx2(
    const colloc_pf_params *p, uint32_t fkey, uint32_t g0, uint32_t n, int is_lost, float w,
    float h, const float *restrict in, float *restrict out)
{
    return is_lost ? predict_avx2_body(p, fkey, g0, n, 1, w, h, in, out)
                   : predict_avx2_body(p, fkey, g0, n, 0, w, h, in, out);
}
#endif

void colloc_predict(const colloc_pf_params *p, uint32_t fkey, uint32_t g0, uint32_t n,
                    int is_lost, float w, float h, const float *in, float *out, int max_level)
{
    uint32_t i = 0;
#ifdef COLLOC_HAVE_AVX2
    /* level 1 only: on an AVX-512 CPU the compiler's 16-lane clone of the portable loop is
     * faster than these 8 lanes (twice the particles per instruction) */
    const int cpu = colloc_weigh_simd_level();
    if ((max_level < cpu ? max_level : cpu) == 1) {
        i = predict_avx2(p, fkey, g0, n, is_lost, w, h, in, out);
    }
#else
    (void)max_level;
#endif
    predict_loops(p, fkey, g0, i, n, is_lost, w, h, in, out);
}
