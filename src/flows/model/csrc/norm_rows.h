/* LayerNorm over rows of C channels (C a multiple of LANES), for one REAL type, after vec64.h: included by
 * row_norm_body.h (out of place) and polyline_mlp_body.h (in place, with the ReLU). No include guard (once per
 * type). */

/* out rows [r, r + R) = layer_norm(x rows) with weight w and bias b (relu: then max(., 0), a NaN kept): the biased
 * variance by a second pass over the row (in L1), R rows side by side (a row's sums are chains of dependent
 * additions: R of them keep the adders busy), each row's lanes summed as a tree. out may be x: an element is read
 * before it is written. */
static inline ALWAYS_INLINE void NAME(norm_rows)(const REAL *x, const REAL *restrict w, const REAL *restrict b,
                                                 REAL *out, int64_t r, int64_t C, double eps, const int64_t R,
                                                 const int relu) {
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
            NAME(store)(o + v * LANES, relu ? NAME(relu)(y) : y);
        }
    }
}
