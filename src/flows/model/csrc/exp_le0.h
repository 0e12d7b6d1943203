/* e^x for the lanes of x <= 0 (a softmax's scores less their maximum), float32, for any width of GCC / clang vector:
 * EXP_LE0(name, vf, vi) defines `vf name(vf x)` for the float vector vf and the int32 vector vi of its lanes.
 *
 * Cephes' expf: x = n ln 2 + r with |r| <= ln 2 / 2 (ln 2 in two parts, so that r keeps its bits), e^r by its
 * polynomial, times 2^n put in the exponent bits; within 2 ulp of e^x. 0 below -87.3 (2^n would leave the normal
 * range) and at -inf, as the weight of a key the mask forbids must be; a NaN stays NaN. The neighbour kernels use it
 * at 8 lanes, the small attention at 16. */
#ifndef FLOWS_EXP_LE0_H
#define FLOWS_EXP_LE0_H

#define EXP_LE0(name, vf, vi)                                                                  \
    static inline __attribute__((always_inline)) vf name(vf x) {                               \
        const vf low = (vf){0} - 87.3f;                                                        \
        const vi under = x < low, nan = x != x;                                                \
        const vf xc = (vf)(((vi)x & ~under) | ((vi)low & under));                              \
        const vf fx = xc * 1.44269504088896341f + 0.5f;                                        \
        vi n = __builtin_convertvector(fx, vi); /* towards 0: one less where that rounded up */ \
        n += (vi)(__builtin_convertvector(n, vf) > fx);                                        \
        const vf nf = __builtin_convertvector(n, vf);                                          \
        const vf r = xc - nf * 0.693359375f - nf * -2.12194440e-4f;                            \
        vf p = (vf){0} + 1.9875691500e-4f;                                                     \
        p = p * r + 1.3981999507e-3f;                                                          \
        p = p * r + 8.3334519073e-3f;                                                          \
        p = p * r + 4.1665795894e-2f;                                                          \
        p = p * r + 1.6666665459e-1f;                                                          \
        p = p * r + 5.0000001201e-1f;                                                          \
        const vf y = (p * r * r + r + 1.0f) * (vf)((n + 127) << 23);                           \
        return (vf)(((vi)y & ~under & ~nan) | ((vi)x & nan));                                  \
    }

#endif
