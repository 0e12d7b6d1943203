/* The factored local attention's per-neighbour work (flows.model.native_kernels), float32 and float64 (C11 with the GCC / clang
 * vector extensions). */
#include <math.h>
#include <stdint.h>

#include "exp_le0.h"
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

/* The per-query helpers are inlined into each shape's copy of the public functions below. */
#define ALWAYS_INLINE __attribute__((always_inline))

/* call(k, H, dh, P) with the shipped configs' attention shapes as constants, so that the compiler unrolls the
 * loops over neighbours, heads, channels and pose features for them (the demo's fused attention ran ~20 % faster
 * in the pass, the paper's ~5 %), and with the arguments as they are for any other shape. Either way the same
 * operations in the same order: at these shapes every sum runs over whole vectors, whose partial sums are
 * explicit. Demo: k 12, 4 heads of 16; paper: k 16, 8 heads of 32; both 64 pose features. */
#define SHAPE_DISPATCH(call)                                          \
    do {                                                              \
        if (k == 12 && H == 4 && dh == 16 && P == 64)                 \
            call(12, 4, 16, 64);                                      \
        else if (k == 16 && H == 8 && dh == 32 && P == 64)            \
            call(16, 8, 32, 64);                                      \
        else                                                          \
            call(k, H, dh, P);                                        \
    } while (0)

typedef int32_t vec_i32 __attribute__((vector_size(32)));

/* e^x for the 8 lanes of x <= 0 (exp_le0.h) */
EXP_LE0(exp_le0_f32, vec_f32, vec_i32)

/* x[j] = e^x[j] for j < k, x <= 0: whole vectors, then the tail through a vector padded with -inf (e^-inf = 0) */
static inline void exp_row_f32(float *x, int64_t k) {
    int64_t j = 0;
    for (; j + 8 <= k; j += 8) {
        vec_f32 v;
        __builtin_memcpy(&v, x + j, sizeof v);
        v = exp_le0_f32(v);
        __builtin_memcpy(x + j, &v, sizeof v);
    }
    if (j < k) {
        float tail[8];
        for (int64_t i = 0; i < 8; ++i) tail[i] = j + i < k ? x[j + i] : -INFINITY;
        vec_f32 v;
        __builtin_memcpy(&v, tail, sizeof v);
        v = exp_le0_f32(v);
        __builtin_memcpy(tail, &v, sizeof v);
        for (int64_t i = 0; j + i < k; ++i) x[j + i] = tail[i];
    }
}

/* float64 (tests and float64 models): libm's exp, lane by lane */
static inline void exp_row_f64(double *x, int64_t k) {
    for (int64_t j = 0; j < k; ++j) x[j] = exp(x[j]);
}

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
