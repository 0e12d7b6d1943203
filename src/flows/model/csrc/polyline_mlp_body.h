/* The polyline encoders' point layers and pools (flows.model.polyline_encoder) without autograd, for one REAL type
 * (polyline_mlp.c includes this once per type); flows.model.product_kernels calls it.
 *
 * Per polyline s of [s0, s1), its P elements in two [P, H] buffers that stay in L1 (L2 for wide layers):
 *   x   = features[s] with the invalid elements' rows at 0 (valid[s, p] of 0 / 1 bytes)
 *   x   = relu(layer_norm_l(x W_l^T + b_l)),  l = 0 .. L - 1
 * where layer `concat` (when >= 0) adds, in place of a concatenated pooled half, shift = W_p pooled + b_l with
 * pooled the max over the valid rows after layer concat - 1 (PolylineEncoder's PooledConcatLinear); out[s] = the
 * max over the valid rows of the last x (0 where none is valid: every row is >= 0 after the ReLU; a NaN stays).
 * Every element's row is computed, valid or not, as the torch path computes it.
 *
 * params, layer after layer: W_l^T [in_l][H] (w[k][o] = weight[o, k]), b_l [H], the LayerNorm's weight [H] and bias
 * [H]; after the concat layer's, its W_p^T [H][H]. in_dims[l] = in_l (in_0 = F, then H), eps[l] the LayerNorm's.
 * H is a multiple of the vector's lanes (16 float32, 8 float64), at most 64 of them. Returns 0, -1 when a
 * polyline's buffers cannot be allocated, -2 for a shape it does not take. */

#include "vec64.h"
#include "norm_rows.h"
#define PCHUNK 4 /* output vectors per block of rows: TB x PCHUNK accumulators */

/* y rows [t0, t0 + TB), vectors [v0, v0 + NV) = init + x W^T: x [.., in] rows of stride in, w [in][H]; init one
 * row [H] for every step (the bias, or the concat layer's shift). */
static inline ALWAYS_INLINE void NAME(rows_block)(const REAL *restrict x, int64_t in, const REAL *restrict w,
                                                  const REAL *restrict init, REAL *restrict y, int64_t H, int64_t t0,
                                                  int64_t v0, const int64_t NV, const int64_t TB) {
    VEC acc[16];
    for (int64_t v = 0; v < NV; ++v) {
        const VEC b = NAME(load)(init + (v0 + v) * LANES);
        for (int64_t s = 0; s < TB; ++s) acc[s * NV + v] = b;
    }
    const REAL *xr = x + t0 * in;
    for (int64_t k = 0; k < in; ++k) {
        VEC wv[PCHUNK];
        for (int64_t v = 0; v < NV; ++v) wv[v] = NAME(load)(w + k * H + (v0 + v) * LANES);
        for (int64_t s = 0; s < TB; ++s) {
            const REAL a = xr[s * in + k];
            for (int64_t v = 0; v < NV; ++v) acc[s * NV + v] += a * wv[v];
        }
    }
    for (int64_t s = 0; s < TB; ++s)
        for (int64_t v = 0; v < NV; ++v) NAME(store)(y + (t0 + s) * H + (v0 + v) * LANES, acc[s * NV + v]);
}

/* y [P][H] = init + x [P][in] W^T, in blocks of TB rows x PCHUNK vectors */
static inline ALWAYS_INLINE void NAME(rows_product)(const REAL *restrict x, int64_t in, const REAL *restrict w,
                                                    const REAL *restrict init, REAL *restrict y, int64_t P, int64_t H,
                                                    const int64_t TB) {
    const int64_t nv = H / LANES;
    for (int64_t v0 = 0; v0 < nv; v0 += PCHUNK) {
        const int64_t left = nv - v0;
        int64_t t0 = 0;
        if (left >= PCHUNK) {
            for (; t0 + TB <= P; t0 += TB) NAME(rows_block)(x, in, w, init, y, H, t0, v0, PCHUNK, TB);
            for (; t0 < P; ++t0) NAME(rows_block)(x, in, w, init, y, H, t0, v0, PCHUNK, 1);
        } else {
            for (; t0 < P; ++t0) NAME(rows_block)(x, in, w, init, y, H, t0, v0, left, 1);
        }
    }
}

/* relu(layer_norm(row)) in place for each of the P rows [H] of y (norm_rows.h), four rows at a time */
static inline ALWAYS_INLINE void NAME(rows_norm_relu)(REAL *restrict y, int64_t P, int64_t H, const REAL *restrict g,
                                                      const REAL *restrict b, double eps) {
    int64_t t = 0;
    for (; t + 4 <= P; t += 4) NAME(norm_rows)(y, g, b, y, t, H, eps, 4, 1);
    for (; t < P; ++t) NAME(norm_rows)(y, g, b, y, t, H, eps, 1, 1);
}

/* m [H] = the max over the rows of y [P][H] with valid[p], 0 where none (rows >= 0 after the ReLU; a NaN stays) */
static inline ALWAYS_INLINE void NAME(rows_pool)(const REAL *restrict y, const uint8_t *restrict valid, int64_t P,
                                                 int64_t H, REAL *restrict m) {
    for (int64_t i = 0; i < H; ++i) m[i] = 0;
    for (int64_t t = 0; t < P; ++t) {
        if (!valid[t]) continue;
        const REAL *row = y + t * H;
#pragma omp simd
        for (int64_t i = 0; i < H; ++i) m[i] = (row[i] > m[i] || row[i] != row[i]) ? row[i] : m[i];
    }
}

static inline ALWAYS_INLINE void NAME(polyline_rows)(const REAL *restrict feat, const uint8_t *restrict valid,
                                                     const REAL *restrict params, const int64_t *restrict in_dims,
                                                     const double *restrict eps, int64_t L, int64_t concat,
                                                     REAL *restrict out, REAL *restrict a, REAL *restrict c,
                                                     REAL *restrict pooled, REAL *restrict shift, int64_t P, int64_t F,
                                                     int64_t H, const int64_t TB) {
    for (int64_t t = 0; t < P; ++t) {
        if (valid[t])
            memcpy(a + t * F, feat + t * F, (size_t)F * sizeof(REAL));
        else
            memset(a + t * F, 0, (size_t)F * sizeof(REAL));
    }
    const REAL *p = params;
    REAL *x = a, *y = c;
    for (int64_t l = 0; l < L; ++l) {
        const int64_t in = in_dims[l];
        const REAL *w = p, *bias = w + in * H, *g = bias + H, *beta = g + H;
        p = beta + H;
        const REAL *init = bias;
        if (l == concat) {
            /* shift = b + W_p pooled: the pooled half's product once per polyline (one row) */
            NAME(rows_product)(pooled, H, p, bias, shift, 1, H, 1);
            p += H * H;
            init = shift;
        }
        NAME(rows_product)(x, in, w, init, y, P, H, TB);
        NAME(rows_norm_relu)(y, P, H, g, beta, eps[l]);
        if (l + 1 == concat) NAME(rows_pool)(y, valid, P, H, pooled);
        REAL *tmp = x;
        x = y;
        y = tmp;
    }
    NAME(rows_pool)(x, valid, P, H, out);
}

int NAME(polyline_mlp)(const REAL *restrict feat, const uint8_t *restrict valid, const REAL *restrict params,
                       const int64_t *restrict in_dims, const double *restrict eps, int64_t L, int64_t concat,
                       REAL *restrict out, int64_t s0, int64_t s1, int64_t P, int64_t F, int64_t H) {
    if (H % LANES != 0 || H / LANES > 64 || L < 1 || in_dims[0] != F || concat == 0 || concat >= L) return -2;
    for (int64_t l = 1; l < L; ++l)
        if (in_dims[l] != H) return -2;
    const int64_t width = F > H ? F : H;
    const size_t row_bytes = ((size_t)P * (size_t)width * sizeof(REAL) + 63) / 64 * 64;
    const size_t vec_bytes = ((size_t)H * sizeof(REAL) + 63) / 64 * 64;
    REAL *a = aligned_alloc(64, 2 * row_bytes + 2 * vec_bytes);
    if (!a) return -1;
    REAL *c = (REAL *)((char *)a + row_bytes), *pooled = (REAL *)((char *)c + row_bytes);
    REAL *shift = (REAL *)((char *)pooled + vec_bytes);
#if defined(__AVX512F__)
    const int64_t TB = 4; /* 4 rows x 4 vectors: 16 accumulators of AVX-512's 32 registers */
#else
    const int64_t TB = 2; /* without AVX-512 each vector is two registers: 2 rows x 4 vectors fill AVX2's 16 */
#endif
    /* the shipped widths (64: the map encoder's and the demo's agent encoder's; 256: the paper's agent encoder's)
     * with constant loop bounds, any other as an argument */
#define ROWS_AT(H_)                                                                                                \
    for (int64_t s = s0; s < s1; ++s)                                                                              \
    NAME(polyline_rows)(feat + s * P * F, valid + s * P, params, in_dims, eps, L, concat, out + s * H_, a, c, pooled, \
                        shift, P, F, H_, TB)
    if (H == 64)
        ROWS_AT(64);
    else if (H == 256)
        ROWS_AT(256);
    else
        ROWS_AT(H);
#undef ROWS_AT
    free(a);
    return 0;
}

#undef VEC
#undef LANES
#undef PCHUNK
