/* The prior's temporal refiner for inference (flows.model.product_kernels), float32 and float64 (C11 with the GCC /
 * clang vector extensions). Built as its own library, with AVX-512 where the CPU has it: its convolutions are
 * products that run at oneDNN's speed only with 16-lane vectors. */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#if defined(__AVX512F__)
#include <immintrin.h>
#endif

#define ALWAYS_INLINE __attribute__((always_inline))

/* GELU's erf for float32: erf(u) = u P(u^2) / Q(u^2) on |u| <= 4 and +-1 beyond (where float32's erf is 1 to its
 * rounding), P of degree 6 and Q of degree 5 in u^2, fitted to float64's erf on [0, 4] by weighted least squares
 * (docs/decisions.md): within 2.1e-9 of erf there, below float32's rounding. The whole GELU over [-10, 10] came
 * within 1.2e-6 of float64's, as torch's float32 GELU did. A NaN stays NaN (both comparisons are false). */
static inline float erf_f32(float u) {
    u = u < -4.0f ? -4.0f : (u > 4.0f ? 4.0f : u);
    const float s = u * u;
    float p = -1.3849988215012974e-08f;
    p = p * s + 4.81811239068505e-06f;
    p = p * s + 0.00038395933277509184f;
    p = p * s + 0.003837383426965338f;
    p = p * s + 0.05434442409072572f;
    p = p * s + 0.1845571537121954f;
    p = p * s + 1.1283791866757646f;
    float q = 6.436437294592509e-05f;
    q = q * s + 0.0013108346378132441f;
    q = q * s + 0.015453778975923885f;
    q = q * s + 0.11379140967663612f;
    q = q * s + 0.4968931068526826f;
    q = q * s + 1.0f;
    return u * p / q;
}

/* y[i] = gelu(y[i]) (+ add[i] when add), i < n: float32 by erf_f32 (vectorised), float64 by libm's erf. */
static inline ALWAYS_INLINE void gelu_row_f32(float *restrict y, const float *restrict add, int64_t n) {
    int64_t i = 0;
#if defined(__AVX512F__)
    /* 16 lanes at a time with erf_f32's division as AVX-512's 14-bit reciprocal and one Newton step (vdivps
     * alone took half of the GELU's time): p / q within 2 ulp of the division. max(lo, x) and min(hi, x) return
     * x where it is NaN (their second operand), so a NaN stays NaN. */
    const __m512 lo = _mm512_set1_ps(-4.0f), hi = _mm512_set1_ps(4.0f), two = _mm512_set1_ps(2.0f);
    for (; i + 16 <= n; i += 16) {
        const __m512 x = _mm512_loadu_ps(y + i);
        const __m512 u = _mm512_min_ps(hi, _mm512_max_ps(lo, _mm512_mul_ps(x, _mm512_set1_ps(0.70710678118654752f))));
        const __m512 s = _mm512_mul_ps(u, u);
        __m512 p = _mm512_set1_ps(-1.3849988215012974e-08f);
        p = _mm512_fmadd_ps(p, s, _mm512_set1_ps(4.81811239068505e-06f));
        p = _mm512_fmadd_ps(p, s, _mm512_set1_ps(0.00038395933277509184f));
        p = _mm512_fmadd_ps(p, s, _mm512_set1_ps(0.003837383426965338f));
        p = _mm512_fmadd_ps(p, s, _mm512_set1_ps(0.05434442409072572f));
        p = _mm512_fmadd_ps(p, s, _mm512_set1_ps(0.1845571537121954f));
        p = _mm512_fmadd_ps(p, s, _mm512_set1_ps(1.1283791866757646f));
        __m512 q = _mm512_set1_ps(6.436437294592509e-05f);
        q = _mm512_fmadd_ps(q, s, _mm512_set1_ps(0.0013108346378132441f));
        q = _mm512_fmadd_ps(q, s, _mm512_set1_ps(0.015453778975923885f));
        q = _mm512_fmadd_ps(q, s, _mm512_set1_ps(0.11379140967663612f));
        q = _mm512_fmadd_ps(q, s, _mm512_set1_ps(0.4968931068526826f));
        q = _mm512_fmadd_ps(q, s, _mm512_set1_ps(1.0f));
        __m512 r = _mm512_rcp14_ps(q);
        r = _mm512_mul_ps(r, _mm512_fnmadd_ps(q, r, two));  /* q >= 1: no zero, no overflow */
        const __m512 erf = _mm512_mul_ps(_mm512_mul_ps(u, p), r);
        __m512 g = _mm512_mul_ps(_mm512_mul_ps(_mm512_set1_ps(0.5f), x), _mm512_add_ps(_mm512_set1_ps(1.0f), erf));
        if (add) g = _mm512_add_ps(g, _mm512_loadu_ps(add + i));
        _mm512_storeu_ps(y + i, g);
    }
#endif
    if (add) {
#pragma omp simd
        for (int64_t j = i; j < n; ++j) y[j] = 0.5f * y[j] * (1.0f + erf_f32(y[j] * 0.70710678118654752f)) + add[j];
    } else {
#pragma omp simd
        for (int64_t j = i; j < n; ++j) y[j] = 0.5f * y[j] * (1.0f + erf_f32(y[j] * 0.70710678118654752f));
    }
}

static inline ALWAYS_INLINE void gelu_row_f64(double *restrict y, const double *restrict add, int64_t n) {
    if (add) {
        for (int64_t i = 0; i < n; ++i) y[i] = 0.5 * y[i] * (1.0 + erf(y[i] * 0.70710678118654752440)) + add[i];
    } else {
        for (int64_t i = 0; i < n; ++i) y[i] = 0.5 * y[i] * (1.0 + erf(y[i] * 0.70710678118654752440));
    }
}

#define REAL float
#define NAME(f) f##_f32
#define GELU_ROW gelu_row_f32
#include "temporal_refiner_body.h"
#undef REAL
#undef NAME
#undef GELU_ROW

#define REAL double
#define NAME(f) f##_f64
#define GELU_ROW gelu_row_f64
#include "temporal_refiner_body.h"
#undef REAL
#undef NAME
#undef GELU_ROW
