/* Dense softmax attention over a few keys for inference (flows.model.product_kernels), float32 and float64 (C11 with
 * the GCC / clang vector extensions); in the library of products (FMA contraction, AVX-512 where the CPU has it). */
#include <math.h>
#include <stdint.h>
#include <string.h>

#include "exp_le0.h"

#define ALWAYS_INLINE __attribute__((always_inline))

typedef float v16f __attribute__((vector_size(64)));
typedef int32_t v16i __attribute__((vector_size(64)));
typedef float v8f __attribute__((vector_size(32)));
typedef int32_t v8i __attribute__((vector_size(32)));
typedef float v4f __attribute__((vector_size(16)));
typedef int32_t v4i __attribute__((vector_size(16)));

/* e^x for the 16 lanes of x <= 0 (exp_le0.h) */
EXP_LE0(exp_le0_v16, v16f, v16i)

static inline ALWAYS_INLINE v8f max8(v8f a, v8f b) {
    const v8i m = a > b;
    return (v8f)(((v8i)a & m) | ((v8i)b & ~m));
}

static inline ALWAYS_INLINE v4f max4(v4f a, v4f b) {
    const v4i m = a > b;
    return (v4f)(((v4i)a & m) | ((v4i)b & ~m));
}

/* w = softmax of the scores s over the allowed lanes (allowed 1 / 0), float32: the maximum and the sum as trees of
 * halves; no allowed lane: NaN, as torch's softmax gives */
static inline ALWAYS_INLINE void softmax_lanes_f32(v16f s, v16f allowed, float *w) {
    const v16i ok = allowed != 0;
    s = (v16f)(((v16i)s & ok) | ((v16i)((v16f){0} - INFINITY) & ~ok));
    v8f lo, hi;
    memcpy(&lo, &s, 32);
    memcpy(&hi, (const char *)&s + 32, 32);
    const v8f m8 = max8(lo, hi);
    v4f a, b;
    memcpy(&a, &m8, 16);
    memcpy(&b, (const char *)&m8 + 16, 16);
    const v4f m4 = max4(a, b);
    float m = m4[0];
    for (int l = 1; l < 4; ++l) m = m4[l] > m ? m4[l] : m;
    const v16f e = exp_le0_v16(s - m) * allowed;
    memcpy(&lo, &e, 32);
    memcpy(&hi, (const char *)&e + 32, 32);
    const v8f s8 = lo + hi;
    memcpy(&a, &s8, 16);
    memcpy(&b, (const char *)&s8 + 16, 16);
    const v4f s4 = a + b;
    const float sum = (s4[0] + s4[1]) + (s4[2] + s4[3]);
    const v16f out = m == -INFINITY ? e * NAN : e * (1.0f / sum);
    memcpy(w, &out, sizeof out);
}

/* float64 (the tests' reference type): lane by lane with libm's exp */
static inline ALWAYS_INLINE void softmax_lanes_f64(const double *s, const double *allowed, double *w) {
    double m = -INFINITY, sum = 0;
    for (int j = 0; j < 8; ++j) m = allowed[j] != 0 && s[j] > m ? s[j] : m;
    for (int j = 0; j < 8; ++j) sum += (w[j] = allowed[j] != 0 ? exp(s[j] - m) : 0);
    for (int j = 0; j < 8; ++j) w[j] = m == -INFINITY ? NAN : w[j] / sum;
}

#define REAL float
#define NAME(f) f##_f32
#define SOFTMAX_LANES(s, allowed, w) softmax_lanes_f32((s), (allowed), (w))
#include "small_attention_body.h"
#undef REAL
#undef NAME
#undef SOFTMAX_LANES

#define REAL double
#define NAME(f) f##_f64
#define SOFTMAX_LANES(s, allowed, w)                                                                    \
    do {                                                                                               \
        const NAME(vec) s_ = (s);                                                                     \
        softmax_lanes_f64((const double *)&s_, (const double *)&(allowed), (w));                       \
    } while (0)
#include "small_attention_body.h"
#undef REAL
#undef NAME
#undef SOFTMAX_LANES
