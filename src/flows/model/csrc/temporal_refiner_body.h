/* The prior's TemporalRefiner (flows.model.prior) without autograd, replicate padding, for one REAL type
 * (temporal_refiner.c includes this once per type); flows.model.product_kernels calls it.
 *
 * Per row r of [r0, r1), its T steps and C channels held in two buffers of T + K - 1 rows that stay in L1:
 *   h1 = conv_in(coarse[r]) + b_in + shift[r]   (coarse's 2 channels; shift = the condition's constant share)
 *   g  = gelu(h1)
 *   h  = gelu(conv_mid(g) + b_mid) + g
 *   out[r] = coarse[r] + conv_out(h) + b_out     (2 output channels)
 * each convolution over its input padded by repeating the first and last step (K // 2 of each). The torch path
 * makes each of these a tensor of [R, T, C] with its own pass; here they are never written out.
 *
 * Weights as flows.model.prior lays them out: w_in [K][2][C] (w_in[j][c][o] = conv_in.weight[o, c, j]),
 * w_mid [K][C][C] (likewise), w_out [2][K][C] (w_out[o][j][c] = conv_out.weight[o, c, j]). C is a multiple of the
 * vector's lanes (16 float32, 8 float64), at most 16 of them. Returns 0, -1 when a row's buffers cannot be
 * allocated, -2 for a shape it does not take. */

#include "vec64.h"
#ifndef MAX_ACC
#define MAX_ACC 16 /* accumulator vectors of a block: C <= 16 LANES */
#endif

/* hh rows [t0, t0 + TB) (of T, after pad rows) = conv_mid(g) + b_mid, for NV vectors of C = NV LANES channels:
 * TB x NV accumulators in registers, each weight vector loaded once for the TB steps. */
static inline ALWAYS_INLINE void NAME(mid_block)(const REAL *restrict g, const REAL *restrict w_mid,
                                                 const REAL *restrict b_mid, REAL *restrict hh, int64_t t0,
                                                 int64_t C, int64_t K, int64_t pad, const int64_t NV, const int64_t TB) {
    VEC acc[MAX_ACC];  /* fixed size (TB NV <= MAX_ACC): with constant bounds, registers */
    for (int64_t v = 0; v < NV; ++v) {
        const VEC b = NAME(load)(b_mid + v * LANES);
        for (int64_t s = 0; s < TB; ++s) acc[s * NV + v] = b;
    }
    for (int64_t j = 0; j < K; ++j) {
        const REAL *gj = g + (t0 + j) * C;  /* padded row t0 + j is step t0 + j - pad */
        const REAL *wj = w_mid + j * C * C;
        for (int64_t c = 0; c < C; ++c) {
            VEC w[MAX_ACC];
            for (int64_t v = 0; v < NV; ++v) w[v] = NAME(load)(wj + c * C + v * LANES);
            for (int64_t s = 0; s < TB; ++s) {
                const REAL x = gj[s * C + c];
                for (int64_t v = 0; v < NV; ++v) acc[s * NV + v] += x * w[v];
            }
        }
    }
    for (int64_t s = 0; s < TB; ++s)
        for (int64_t v = 0; v < NV; ++v) NAME(store)(hh + (pad + t0 + s) * C + v * LANES, acc[s * NV + v]);
}

/* The pad rows of a buffer [pad + T + pad][C]: copies of its first and last step. */
static inline ALWAYS_INLINE void NAME(replicate)(REAL *restrict buf, int64_t T, int64_t C, int64_t pad) {
    for (int64_t i = 0; i < pad; ++i) {
        memcpy(buf + i * C, buf + pad * C, (size_t)C * sizeof(REAL));
        memcpy(buf + (pad + T + i) * C, buf + (pad + T - 1) * C, (size_t)C * sizeof(REAL));
    }
}

static inline ALWAYS_INLINE void NAME(refine_row)(const REAL *restrict x, const REAL *restrict shift,
                                                  const REAL *restrict w_in, const REAL *restrict b_in,
                                                  const REAL *restrict w_mid, const REAL *restrict b_mid,
                                                  const REAL *restrict w_out, const REAL *restrict b_out,
                                                  REAL *restrict out, REAL *restrict g, REAL *restrict hh, int64_t T,
                                                  const int64_t C, const int64_t K, const int64_t NV, const int64_t TB) {
    const int64_t pad = K / 2;
    /* h1 = conv_in(x) + b_in + shift, then g = gelu(h1), at rows pad .. pad + T - 1 */
    for (int64_t t = 0; t < T; ++t) {
        VEC acc[MAX_ACC];
        for (int64_t v = 0; v < NV; ++v) acc[v] = NAME(load)(b_in + v * LANES) + NAME(load)(shift + v * LANES);
        for (int64_t j = 0; j < K; ++j) {
            int64_t tt = t + j - pad;
            tt = tt < 0 ? 0 : (tt >= T ? T - 1 : tt);
            for (int64_t c = 0; c < 2; ++c) {
                const REAL xv = x[tt * 2 + c];
                for (int64_t v = 0; v < NV; ++v) acc[v] += xv * NAME(load)(w_in + (j * 2 + c) * C + v * LANES);
            }
        }
        for (int64_t v = 0; v < NV; ++v) NAME(store)(g + (pad + t) * C + v * LANES, acc[v]);
    }
    GELU_ROW(g + pad * C, NULL, T * C);
    NAME(replicate)(g, T, C, pad);
    /* hh = gelu(conv_mid(g) + b_mid) + g */
    int64_t t0 = 0;
    for (; t0 + TB <= T; t0 += TB) NAME(mid_block)(g, w_mid, b_mid, hh, t0, C, K, pad, NV, TB);
    for (; t0 < T; ++t0) NAME(mid_block)(g, w_mid, b_mid, hh, t0, C, K, pad, NV, 1);
    GELU_ROW(hh + pad * C, g + pad * C, T * C);
    NAME(replicate)(hh, T, C, pad);
    /* out = x + conv_out(hh) + b_out: per step and output channel one dot product over the K padded rows around
     * the step, contiguous in hh ([K][C]), as w_out's row of that channel is; 4 steps x 2 channels side by side
     * (8 chains of FMAs), each sum of lanes a tree */
    const int64_t span = K * C;
    int64_t t = 0;
    for (; t + 4 <= T; t += 4) {
        VEC acc[8];
        for (int64_t q = 0; q < 8; ++q) acc[q] = (VEC){0};
        for (int64_t i = 0; i < span; i += LANES) {
            const VEC w0 = NAME(load)(w_out + i), w1 = NAME(load)(w_out + span + i);
            for (int64_t q = 0; q < 4; ++q) {
                const VEC h = NAME(load)(hh + (t + q) * C + i);
                acc[2 * q] += h * w0;
                acc[2 * q + 1] += h * w1;
            }
        }
        for (int64_t q = 0; q < 8; ++q) out[t * 2 + q] = x[t * 2 + q] + (NAME(lanes_sum)(acc[q]) + b_out[q % 2]);
    }
    for (; t < T; ++t) {
        for (int64_t o = 0; o < 2; ++o) {
            const REAL *w = w_out + o * span, *rows = hh + t * C;
            VEC acc = NAME(load)(rows) * NAME(load)(w);
            for (int64_t i = LANES; i < span; i += LANES) acc += NAME(load)(rows + i) * NAME(load)(w + i);
            out[t * 2 + o] = x[t * 2 + o] + (NAME(lanes_sum)(acc) + b_out[o]);
        }
    }
}

/* the shipped shapes (demo: 32 channels, paper: 64; kernel 5) with constant loop bounds; any other C a multiple of
 * LANES with them as arguments and one step per block */
#define REFINE_AT(C_, K_, NV_, TB_)                                                                             \
    for (int64_t r = r0; r < r1; ++r)                                                                           \
    NAME(refine_row)(coarse + r * T * 2, shift + r * C_, w_in, b_in, w_mid, b_mid, w_out, b_out, out + r * T * 2, \
                     g, hh, T, C_, K_, NV_, TB_)

int NAME(temporal_refiner)(const REAL *restrict coarse, const REAL *restrict shift, const REAL *restrict w_in,
                           const REAL *restrict b_in, const REAL *restrict w_mid, const REAL *restrict b_mid,
                           const REAL *restrict w_out, const REAL *restrict b_out, REAL *restrict out, int64_t r0,
                           int64_t r1, int64_t T, int64_t C, int64_t K) {
    if (C % LANES != 0 || C / LANES > MAX_ACC || K % 2 != 1 || T < 1) return -2;
    const size_t rows = (size_t)(T + K - 1) * (size_t)C * sizeof(REAL);
    const size_t bytes = (rows + 63) / 64 * 64;
    REAL *g = aligned_alloc(64, 2 * bytes);
    if (!g) return -1;
    REAL *hh = (REAL *)((char *)g + bytes);
    const int64_t NV = C / LANES;
    if (LANES == 16 && C == 32 && K == 5)
        REFINE_AT(32, 5, 2, 8);
    else if (LANES == 16 && C == 64 && K == 5)
        REFINE_AT(64, 5, 4, 4);
    else if (LANES == 8 && C == 32 && K == 5)
        REFINE_AT(32, 5, 4, 4);
    else if (LANES == 8 && C == 64 && K == 5)
        REFINE_AT(64, 5, 8, 2);
    else
        REFINE_AT(C, K, NV, 1);
    free(g);
    return 0;
}

#undef VEC
#undef LANES
#undef REFINE_AT
