/* Dense softmax attention over a few keys (at most one vector's lanes of them: 16 float32, 8 float64) per item, for
 * inference (flows.model.native_ops.attention), for one REAL type (small_attention.c includes this once per type).
 * torch's scaled_dot_product_attention took ~2 us per (row, head) at the scoring head's 12 queries x 12-16 keys of 16
 * channels; here each item's keys are transposed once into [dh][lanes], so that a query's scores are dh FMAs into
 * one vector, its softmax runs in that vector, and its output is a sum of the value rows.
 *
 * Items (r, h) for r in [r0, r1), h < H: query i's row at q + r qs_r + h qs_h + i qs_i (and likewise k, v with their
 * strides; channels contiguous), out [R, Lq, H, dh] contiguous. mask [R, Lk] bytes (1: allowed) or NULL. scores =
 * q . k * scale, -inf where not allowed, softmax over the keys (NaN for a query with no allowed key, as torch's). dh
 * is a multiple of the lanes. Returns 0, -2 for a shape it does not take. */

#include "vec64.h"

static inline ALWAYS_INLINE void NAME(attend_item)(const REAL *restrict q, const REAL *restrict k,
                                                   const REAL *restrict v, const uint8_t *restrict mask,
                                                   REAL *restrict out, int64_t qs_i, int64_t ks_j, int64_t vs_j,
                                                   int64_t os_i, int64_t Lq, int64_t Lk, const int64_t dh, REAL scale) {
    REAL kt[dh * LANES];  /* keys transposed, the lanes past Lk at 0 */
    for (int64_t d = 0; d < dh; ++d)
        for (int64_t j = 0; j < LANES; ++j) kt[d * LANES + j] = j < Lk ? k[j * ks_j + d] : 0;
    VEC allowed = (VEC){0};
    for (int64_t j = 0; j < LANES; ++j) allowed[j] = (j < Lk && (!mask || mask[j])) ? 1 : 0;
    for (int64_t i = 0; i < Lq; ++i) {
        const REAL *qi = q + i * qs_i;
        VEC s = (VEC){0};
        for (int64_t d = 0; d < dh; ++d) s += qi[d] * NAME(load)(kt + d * LANES);
        REAL w[LANES];
        SOFTMAX_LANES(s * scale, allowed, w);
        REAL *oi = out + i * os_i;
        for (int64_t c = 0; c < dh; c += LANES) {
            VEC acc = (VEC){0};
            for (int64_t j = 0; j < Lk; ++j) acc += w[j] * NAME(load)(v + j * vs_j + c);
            memcpy(oi + c, &acc, sizeof acc);
        }
    }
}

int NAME(small_attention)(const REAL *restrict q, const REAL *restrict k, const REAL *restrict v,
                          const uint8_t *restrict mask, REAL *restrict out, int64_t r0, int64_t r1, int64_t H,
                          int64_t Lq, int64_t Lk, int64_t dh, const int64_t *restrict strides, double scale) {
    /* strides: q's (r, h, i), k's (r, h, j), v's (r, h, j) */
    if (Lk < 1 || Lk > LANES || dh % LANES != 0 || dh > 4 * LANES) return -2;
    const int64_t qr = strides[0], qh = strides[1], qi = strides[2], kr = strides[3], kh = strides[4], kj = strides[5];
    const int64_t vr = strides[6], vh = strides[7], vj = strides[8];
    for (int64_t r = r0; r < r1; ++r) {
        for (int64_t h = 0; h < H; ++h) {
            const REAL *qp = q + r * qr + h * qh, *kp = k + r * kr + h * kh, *vp = v + r * vr + h * vh;
            REAL *op = out + (r * Lq * H + h) * dh;
            const uint8_t *mp = mask ? mask + r * Lk : NULL;
            if (dh == LANES)
                NAME(attend_item)(qp, kp, vp, mp, op, qi, kj, vj, H * dh, Lq, Lk, LANES, (REAL)scale);
            else
                NAME(attend_item)(qp, kp, vp, mp, op, qi, kj, vj, H * dh, Lq, Lk, dh, (REAL)scale);
        }
    }
    return 0;
}

#undef VEC
#undef LANES
