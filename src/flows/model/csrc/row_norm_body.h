/* LayerNorm over the last axis, out of place, for inference (flows.model.native_ops.layer_norm), for one REAL type
 * (row_norm.c includes this once per type). torch's CPU LayerNorm over 64 channels took ~60 ns per row; here ~4 rows
 * side by side, each row's sums over whole vectors with their lanes summed as a tree.
 *
 * out[r] = (x[r] - mean) / sqrt(var + eps) * weight + bias, the biased variance by a second pass over the row (in
 * L1), for rows [r0, r1) of x [R, C] (C-contiguous, C a multiple of the vector's lanes); out may not alias x.
 * Returns 0. */

#include "vec64.h"

static inline ALWAYS_INLINE void NAME(norm_rows)(const REAL *restrict x, const REAL *restrict w,
                                                 const REAL *restrict b, REAL *restrict out, int64_t r, int64_t C,
                                                 double eps, const int64_t R) {
    const int64_t nv = C / LANES;
    const REAL inv_c = (REAL)1 / (REAL)C;
    REAL mean[4], rstd[4];
    for (int64_t i = 0; i < R; ++i) {
        const REAL *row = x + (r + i) * C;
        VEC s = NAME(load)(row);
        for (int64_t v = 1; v < nv; ++v) s += NAME(load)(row + v * LANES);
        mean[i] = NAME(lanes_sum)(s) * inv_c;
    }
    for (int64_t i = 0; i < R; ++i) {
        const REAL *row = x + (r + i) * C;
        VEC q = (VEC){0};
        for (int64_t v = 0; v < nv; ++v) {
            const VEC d = NAME(load)(row + v * LANES) - mean[i];
            q += d * d;
        }
        rstd[i] = (REAL)1 / SQRT(NAME(lanes_sum)(q) * inv_c + (REAL)eps);
    }
    for (int64_t i = 0; i < R; ++i) {
        const REAL *row = x + (r + i) * C;
        REAL *o = out + (r + i) * C;
        for (int64_t v = 0; v < nv; ++v) {
            const VEC y = (NAME(load)(row + v * LANES) - mean[i]) * rstd[i] * NAME(load)(w + v * LANES) +
                           NAME(load)(b + v * LANES);
            memcpy(o + v * LANES, &y, sizeof y);
        }
    }
}

int NAME(layer_norm_rows)(const REAL *restrict x, const REAL *restrict w, const REAL *restrict b, REAL *restrict out,
                          int64_t r0, int64_t r1, int64_t C, double eps) {
    int64_t r = r0;
    if (C == 64) {
        for (; r + 4 <= r1; r += 4) NAME(norm_rows)(x, w, b, out, r, 64, eps, 4);
        for (; r < r1; ++r) NAME(norm_rows)(x, w, b, out, r, 64, eps, 1);
    } else {
        for (; r + 4 <= r1; r += 4) NAME(norm_rows)(x, w, b, out, r, C, eps, 4);
        for (; r < r1; ++r) NAME(norm_rows)(x, w, b, out, r, C, eps, 1);
    }
    return 0;
}

#undef VEC
#undef LANES
