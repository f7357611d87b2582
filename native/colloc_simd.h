/* Internal: the vector code a build may use. Results never depend on it (docs/tracker-kernel.md).
 */
#ifndef COLLOC_SIMD_H
#define COLLOC_SIMD_H

/* x86-64 with GCC or Clang: AVX2 and AVX-512F loops in target-attributed functions, chosen at
 * run time from the CPU (colloc_weigh_simd_level). */
#if (defined(__x86_64__) || defined(_M_X64)) && (defined(__GNUC__) || defined(__clang__)) \
    && !defined(COLLOC_NO_SIMD)
#define COLLOC_HAVE_AVX2 1
#include <immintrin.h>
#endif

/* Plain vectorisable loops: on x86-64 GCC builds AVX2 and AVX-512 clones next to the baseline
 * one and picks at load time. Results are identical: no FMA, same operations. */
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && !defined(COLLOC_NO_CLONES) \
    && !defined(__SANITIZE_ADDRESS__)
#define COLLOC_CLONES __attribute__((target_clones("avx512f", "avx2", "default")))
#else
#define COLLOC_CLONES
#endif

#endif
