/* LayerNorm over the last axis, out of place, for inference (flows.model.product_kernels.layer_norm), for one REAL type
 * (row_norm.c includes this once per type). torch's CPU LayerNorm over 64 channels took ~60 ns per row; here ~4 rows
 * side by side, each row's sums over whole vectors with their lanes summed as a tree.
 *
 * out[r] = (x[r] - mean) / sqrt(var + eps) * weight + bias, the biased variance by a second pass over the row (in
 * L1), for rows [r0, r1) of x [R, C] (C-contiguous, C a multiple of the vector's lanes); out may not alias x.
 * Returns 0. */

#include "vec64.h"
#include "norm_rows.h"

int NAME(layer_norm_rows)(const REAL *restrict x, const REAL *restrict w, const REAL *restrict b, REAL *restrict out,
                          int64_t r0, int64_t r1, int64_t C, double eps) {
    int64_t r = r0;
    if (C == 64) {
        for (; r + 4 <= r1; r += 4) NAME(norm_rows)(x, w, b, out, r, 64, eps, 4, 0);
        for (; r < r1; ++r) NAME(norm_rows)(x, w, b, out, r, 64, eps, 1, 0);
    } else {
        for (; r + 4 <= r1; r += 4) NAME(norm_rows)(x, w, b, out, r, C, eps, 4, 0);
        for (; r < r1; ++r) NAME(norm_rows)(x, w, b, out, r, C, eps, 1, 0);
    }
    return 0;
}

#undef VEC
#undef LANES
