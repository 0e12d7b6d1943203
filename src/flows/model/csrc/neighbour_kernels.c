/* The factored local attention's per-neighbour work (flows.model.native_kernels), float32 and float64 (C11 with the GCC / clang
 * vector extensions). */
#include <math.h>
#include <stdint.h>
#if defined(__AVX__)
#include <immintrin.h>
#endif

typedef float vec_f32 __attribute__((vector_size(32)));
typedef double vec_f64 __attribute__((vector_size(32)));

#if defined(__AVX__)
/* out[i] = the sum of the lanes of v_i, i < 4, by AVX's horizontal adds (the body's NAME(sum4) falls back to a
 * lane-by-lane sum without AVX) */
static inline void sum4_avx_f32(vec_f32 v0, vec_f32 v1, vec_f32 v2, vec_f32 v3, float *out) {
    const __m256 t = _mm256_hadd_ps(_mm256_hadd_ps((__m256)v0, (__m256)v1), _mm256_hadd_ps((__m256)v2, (__m256)v3));
    _mm_storeu_ps(out, _mm_add_ps(_mm256_castps256_ps128(t), _mm256_extractf128_ps(t, 1)));
}

static inline void sum4_avx_f64(vec_f64 v0, vec_f64 v1, vec_f64 v2, vec_f64 v3, double *out) {
    const __m256d t0 = _mm256_hadd_pd((__m256d)v0, (__m256d)v1), t1 = _mm256_hadd_pd((__m256d)v2, (__m256d)v3);
    _mm256_storeu_pd(out, _mm256_add_pd(_mm256_permute2f128_pd(t0, t1, 0x20), _mm256_permute2f128_pd(t0, t1, 0x31)));
}
#endif

#define REAL float
#define NAME(f) f##_f32
#define VEC vec_f32
#include "neighbour_kernels_body.h"
#undef REAL
#undef VEC
#undef NAME

#define REAL double
#define NAME(f) f##_f64
#define VEC vec_f64
#include "neighbour_kernels_body.h"
#undef REAL
#undef VEC
#undef NAME
