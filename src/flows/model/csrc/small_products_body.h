/* Batched products a b^T of small matrices (one [M, K] x [N, K]^T per item, M and N of a few to tens), for one REAL
 * type (small_products.c includes this once per type); flows.model.product_kernels calls it. torch's baddbmm of a
 * transposed b took ~1.2 us per item at the field's [4, 64] x [64, 16], 3.5x this kernel's time.
 *
 * small_bmm_nt: out[c] = a[c] b[c]^T (+ bias[c, i] on row i), a [n, M, K], b [n, N, K], bias [n, M] or NULL,
 * out [n, M, N]: each entry one dot product over K (whole vectors, then the tail), its lanes summed as a tree.
 * Items [c0, c1); every array C-contiguous. Returns 0. */

#include "vec64.h"

/* a_row . b_row over K: whole vectors, then the tail lane by lane */
static inline ALWAYS_INLINE REAL NAME(sdot)(const REAL *restrict a, const REAL *restrict b, int64_t K) {
    int64_t k = 0;
    REAL s = 0;
    if (K >= LANES) {
        VEC acc = NAME(load)(a) * NAME(load)(b);
        for (k = LANES; k + LANES <= K; k += LANES) acc += NAME(load)(a + k) * NAME(load)(b + k);
        s = NAME(lanes_sum)(acc);
    }
    for (; k < K; ++k) s += a[k] * b[k];
    return s;
}

static inline ALWAYS_INLINE void NAME(nt_item)(const REAL *restrict a, const REAL *restrict b,
                                               const REAL *restrict bias, REAL *restrict out, int64_t M, int64_t N,
                                               int64_t K) {
    for (int64_t i = 0; i < M; ++i) {
        const REAL *ai = a + i * K;
        const REAL add = bias ? bias[i] : 0;
        for (int64_t j = 0; j < N; ++j) {
            const REAL d = NAME(sdot)(ai, b + j * K, K);
            out[i * N + j] = bias ? d + add : d;
        }
    }
}

int NAME(small_bmm_nt)(const REAL *restrict a, const REAL *restrict b, const REAL *restrict bias, REAL *restrict out,
                        int64_t c0, int64_t c1, int64_t M, int64_t N, int64_t K) {
    if (K == 64) {
        for (int64_t c = c0; c < c1; ++c)
            NAME(nt_item)(a + c * M * 64, b + c * N * 64, bias ? bias + c * M : NULL, out + c * M * N, M, N, 64);
    } else {
        for (int64_t c = c0; c < c1; ++c)
            NAME(nt_item)(a + c * M * K, b + c * N * K, bias ? bias + c * M : NULL, out + c * M * N, M, N, K);
    }
    return 0;
}

#undef VEC
#undef LANES
