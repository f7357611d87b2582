/* The step's two running scans: the prefix sum of the weights and the resampling's running
 * maximum (docs/tracker-kernel.md). A scalar loop carries a one-cycle dependency per element;
 * with AVX2 each block of 8 is scanned in registers (two shifted steps within each 128-bit
 * half, then the low half's last value into the high half) and only the carry between blocks
 * is serial. Same results at every level. */
#include "colloc_scan.h"

#include "colloc_weigh.h"

#if (defined(__x86_64__) || defined(_M_X64)) && (defined(__GNUC__) || defined(__clang__)) \
    && !defined(COLLOC_NO_SIMD)
#define COLLOC_HAVE_AVX2 1
#include <immintrin.h>
#endif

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
        v = _mm256_add_epi32(_mm256_add_epi32(v, low_last(v)), carry);
        _mm256_storeu_si256((__m256i *)(void *)(cum + i), v);
        carry = _mm256_permutevar8x32_epi32(v, last);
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
        x = _mm256_max_epu32(_mm256_max_epu32(x, low_last(x)), carry);
        _mm256_storeu_si256((__m256i *)(void *)(v + i), x);
        carry = _mm256_permutevar8x32_epi32(x, last);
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

void colloc_running_max(uint32_t n, uint32_t *v, int max_level)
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
