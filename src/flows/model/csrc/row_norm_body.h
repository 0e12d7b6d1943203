/* LayerNorm over the last axis, out of place, for inference (flows.model.native_ops.layer_norm), for one REAL type
 * (row_norm.c includes this once per type). torch's CPU LayerNorm over 64 channels took ~60 ns per row; here ~4 rows
 * side by side, each row's sums over whole vectors with their lanes summed as a tree.
 *
 * out[r] = (x[r] - mean) / sqrt(var + eps) * weight + bias, the biased variance by a second pass over the row (in
 * L1), for rows [r0, r1) of x [R, C] (C-contiguous, C a multiple of the vector's lanes); out may not alias x.
 * Returns 0. */

typedef REAL NAME(nvec) __attribute__((vector_size(64)));
#define NVEC NAME(nvec)
#define NLANES ((int64_t)(64 / sizeof(REAL)))

static inline ALWAYS_INLINE NVEC NAME(nload)(const REAL *p) {
    NVEC v;
    memcpy(&v, p, sizeof v);
    return v;
}

typedef REAL NAME(nhalf) __attribute__((vector_size(32)));
typedef REAL NAME(nquarter) __attribute__((vector_size(16)));

static inline ALWAYS_INLINE REAL NAME(nlanes_sum)(NVEC v) {
    NAME(nhalf) lo, hi;
    memcpy(&lo, &v, sizeof lo);
    memcpy(&hi, (const char *)&v + sizeof lo, sizeof hi);
    const NAME(nhalf) h = lo + hi;
    NAME(nquarter) a, b;
    memcpy(&a, &h, sizeof a);
    memcpy(&b, (const char *)&h + sizeof a, sizeof b);
    const NAME(nquarter) q = a + b;
    REAL s = q[0];
    for (int64_t l = 1; l < (int64_t)(sizeof q / sizeof(REAL)); ++l) s += q[l];
    return s;
}

static inline ALWAYS_INLINE void NAME(norm_rows)(const REAL *restrict x, const REAL *restrict w,
                                                 const REAL *restrict b, REAL *restrict out, int64_t r, int64_t C,
                                                 double eps, const int64_t R) {
    const int64_t nv = C / NLANES;
    const REAL inv_c = (REAL)1 / (REAL)C;
    REAL mean[4], rstd[4];
    for (int64_t i = 0; i < R; ++i) {
        const REAL *row = x + (r + i) * C;
        NVEC s = NAME(nload)(row);
        for (int64_t v = 1; v < nv; ++v) s += NAME(nload)(row + v * NLANES);
        mean[i] = NAME(nlanes_sum)(s) * inv_c;
    }
    for (int64_t i = 0; i < R; ++i) {
        const REAL *row = x + (r + i) * C;
        NVEC q = (NVEC){0};
        for (int64_t v = 0; v < nv; ++v) {
            const NVEC d = NAME(nload)(row + v * NLANES) - mean[i];
            q += d * d;
        }
        rstd[i] = (REAL)1 / SQRT(NAME(nlanes_sum)(q) * inv_c + (REAL)eps);
    }
    for (int64_t i = 0; i < R; ++i) {
        const REAL *row = x + (r + i) * C;
        REAL *o = out + (r + i) * C;
        for (int64_t v = 0; v < nv; ++v) {
            const NVEC y = (NAME(nload)(row + v * NLANES) - mean[i]) * rstd[i] * NAME(nload)(w + v * NLANES) +
                           NAME(nload)(b + v * NLANES);
            memcpy(o + v * NLANES, &y, sizeof y);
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

#undef NVEC
#undef NLANES
