/* The factored local attention's per-neighbour work for one REAL type (neighbour_kernels.c includes
 * this once per type); flows.model.native_kernels calls it.
 *
 * Shapes (all C-contiguous unless a stride is given): n query tokens, each with k neighbours
 * flat [n, k] (rows of `table`), H heads of dh channels, pose features [n, k, P]. `table` has one
 * row per token, [2, H, dh]: its keys (part 0), then its values (part 1). Every function does the
 * queries [c0, c1) only, so callers can split the queries between threads; neighbour_scatter writes
 * the table's rows, so threads must not share its table. */

/* The sums below keep their partial sums in vectors (VEC: 32 bytes, GCC / clang vector extensions) and reduce
 * them once at the end, four at a time (NAME(sum4)). */
#define VLEN ((int64_t)(32 / sizeof(REAL)))

static inline VEC NAME(load)(const REAL *p) {
    VEC v;
    __builtin_memcpy(&v, p, sizeof v);
    return v;
}

static inline void NAME(store)(REAL *p, VEC v) { __builtin_memcpy(p, &v, sizeof v); }

/* out[i] = the sum of the lanes of v_i, i < 4: AVX's horizontal adds where the build has them (sum4_avx_*,
 * neighbour_kernels.c), else lane by lane */
static inline void NAME(sum4)(VEC v0, VEC v1, VEC v2, VEC v3, REAL *out) {
#if defined(__AVX__)
    NAME(sum4_avx)(v0, v1, v2, v3, out);
#else
    const VEC v[4] = {v0, v1, v2, v3};
    for (int i = 0; i < 4; ++i) {
        REAL s = 0;
        for (int64_t l = 0; l < VLEN; ++l) s += v[i][l];
        out[i] = s;
    }
#endif
}

/* out[c, h, j] = a[c, h, :] . table[flat[c, j], part, h, :] + b[c, h, :P] . pose[r_c, j, :], or -inf where
 * mask[c, j] is 0 (mask [n, k] of 0 / 1 bytes; NULL: none is)
 * a [n, H, dh], b[c, h, :] at b + c * b_token + h * b_head (P floats each: [n, H, >= P] or a [H, n, P] transposed),
 * pose [., k, P] with r_c = pose_rows[c] (NULL: c), out [n, H, k].
 * Four neighbours at a time: four independent sums per pass over a row keep the FMA units busy
 * (one dot product at a time waits on its own additions), each a vector of partial sums through
 * both products, reduced once. */
/* one query's scores [H, k] (oc) from its a [H, dh] (ac), b rows (bc, b_head apart), pose [k, P] (pc), neighbour
 * rows fc [k] and mask mc [k] (NULL: none) */
static inline ALWAYS_INLINE void NAME(query_scores)(const REAL *restrict ac, const REAL *restrict bc, int64_t b_head,
                                                    const REAL *restrict table, const REAL *restrict pc,
                                                    const int64_t *restrict fc, const uint8_t *restrict mc,
                                                    REAL *restrict oc, int64_t k, int64_t H, int64_t dh, int64_t P,
                                                    int64_t part) {
    const int64_t row_stride = 2 * H * dh, part_offset = part * H * dh;
    const int64_t dv = dh - dh % VLEN, pv = P - P % VLEN;
    int64_t j = 0;
    for (; j + 4 <= k; j += 4) {
        const REAL *r0 = table + fc[j] * row_stride + part_offset, *r1 = table + fc[j + 1] * row_stride + part_offset;
        const REAL *r2 = table + fc[j + 2] * row_stride + part_offset, *r3 = table + fc[j + 3] * row_stride + part_offset;
        const REAL *p0 = pc + j * P, *p1 = p0 + P, *p2 = p1 + P, *p3 = p2 + P;
        for (int64_t h = 0; h < H; ++h) {
            const REAL *x = ac + h * dh, *bh = bc + h * b_head;
            const int64_t o = h * dh;
            VEC v0 = {0}, v1 = {0}, v2 = {0}, v3 = {0};
            for (int64_t d = 0; d < dv; d += VLEN) {
                const VEC xd = NAME(load)(x + d);
                v0 += xd * NAME(load)(r0 + o + d);
                v1 += xd * NAME(load)(r1 + o + d);
                v2 += xd * NAME(load)(r2 + o + d);
                v3 += xd * NAME(load)(r3 + o + d);
            }
            for (int64_t p = 0; p < pv; p += VLEN) {
                const VEC bp = NAME(load)(bh + p);
                v0 += bp * NAME(load)(p0 + p);
                v1 += bp * NAME(load)(p1 + p);
                v2 += bp * NAME(load)(p2 + p);
                v3 += bp * NAME(load)(p3 + p);
            }
            REAL *oh = oc + h * k + j;
            NAME(sum4)(v0, v1, v2, v3, oh);
            for (int64_t d = dv; d < dh; ++d) {
                oh[0] += x[d] * r0[o + d], oh[1] += x[d] * r1[o + d];
                oh[2] += x[d] * r2[o + d], oh[3] += x[d] * r3[o + d];
            }
            for (int64_t p = pv; p < P; ++p) {
                oh[0] += bh[p] * p0[p], oh[1] += bh[p] * p1[p], oh[2] += bh[p] * p2[p], oh[3] += bh[p] * p3[p];
            }
        }
    }
    for (; j < k; ++j) {
        const REAL *row = table + fc[j] * row_stride + part_offset, *pj = pc + j * P;
        for (int64_t h = 0; h < H; ++h) {
            const REAL *x = ac + h * dh, *y = row + h * dh, *bh = bc + h * b_head;
            REAL acc = 0;
#pragma omp simd reduction(+ : acc)
            for (int64_t d = 0; d < dh; ++d) acc += x[d] * y[d];
#pragma omp simd reduction(+ : acc)
            for (int64_t p = 0; p < P; ++p) acc += bh[p] * pj[p];
            oc[h * k + j] = acc;
        }
    }
    if (mc) {
        for (int64_t j = 0; j < k; ++j)
            if (!mc[j])
                for (int64_t h = 0; h < H; ++h) oc[h * k + j] = -(REAL)INFINITY;
    }
}

static inline ALWAYS_INLINE void NAME(scores_body)(const REAL *restrict a, const REAL *restrict b, int64_t b_token,
                                                   int64_t b_head, const REAL *restrict table, const REAL *restrict pose,
                                                   const int64_t *restrict pose_rows, const int64_t *restrict flat,
                                                   const uint8_t *restrict mask, REAL *restrict out, int64_t c0,
                                                   int64_t c1, int64_t k, int64_t H, int64_t dh, int64_t P,
                                                   int64_t part) {
    for (int64_t c = c0; c < c1; ++c)
        NAME(query_scores)(a + c * H * dh, b + c * b_token, b_head, table, pose + (pose_rows ? pose_rows[c] : c) * k * P,
                           flat + c * k, mask ? mask + c * k : 0, out + c * H * k, k, H, dh, P, part);
}

void NAME(neighbour_scores)(const REAL *restrict a, const REAL *restrict b, int64_t b_token, int64_t b_head,
                            const REAL *restrict table, const REAL *restrict pose, const int64_t *restrict pose_rows,
                            const int64_t *restrict flat, const uint8_t *restrict mask, REAL *restrict out, int64_t c0,
                            int64_t c1, int64_t k, int64_t H, int64_t dh, int64_t P, int64_t part) {
#define SCORES_AT(k_, H_, dh_, P_) \
    NAME(scores_body)(a, b, b_token, b_head, table, pose, pose_rows, flat, mask, out, c0, c1, k_, H_, dh_, P_, part)
    SHAPE_DISPATCH(SCORES_AT);
#undef SCORES_AT
}

/* out[i] = sum_j w[j] src_j[i] for i in [i0, i0 + width * VLEN), src_j = base + offset[j] (offset NULL:
 * j * stride). The width vectors of outputs stay in registers through all k neighbours (a plain loop kept
 * them in memory and waited on each store); callers pass a constant width, so the loops over it unroll. */
static inline ALWAYS_INLINE void NAME(weighted_vectors)(const REAL *restrict w, const REAL *restrict base,
                                                        const int64_t *restrict offset, int64_t stride, int64_t k,
                                                        int64_t i0, int width, REAL *restrict out) {
    VEC acc[8] = {{0}};
    for (int64_t j = 0; j < k; ++j) {
        const REAL *src = base + (offset ? offset[j] : j * stride) + i0;
        const REAL wj = w[j];
        for (int u = 0; u < width; ++u) acc[u] += wj * NAME(load)(src + u * VLEN);
    }
    for (int u = 0; u < width; ++u) NAME(store)(out + i0 + u * VLEN, acc[u]);
}

/* out[i] = sum_j w[j] src_j[i] for i < len: eight vectors at a time (fewer independent sums wait on the
 * multiply-add latency), then four, then one; outputs past the last whole vector one by one */
static inline ALWAYS_INLINE void NAME(weighted_rows)(const REAL *restrict w, const REAL *restrict base,
                                                     const int64_t *restrict offset, int64_t stride, int64_t k,
                                                     int64_t len, REAL *restrict out) {
    int64_t i = 0;
    for (; i + 8 * VLEN <= len; i += 8 * VLEN) NAME(weighted_vectors)(w, base, offset, stride, k, i, 8, out);
    for (; i + 4 * VLEN <= len; i += 4 * VLEN) NAME(weighted_vectors)(w, base, offset, stride, k, i, 4, out);
    for (; i + VLEN <= len; i += VLEN) NAME(weighted_vectors)(w, base, offset, stride, k, i, 1, out);
    for (; i < len; ++i) {
        REAL acc = 0;
        for (int64_t j = 0; j < k; ++j) acc += w[j] * base[(offset ? offset[j] : j * stride) + i];
        out[i] = acc;
    }
}

/* out[c, h, :] = sum_j w[c, h, j] table[flat[c, j], part, h, :]      out [n, H, dh]
 * mix[c, h, :P] = sum_j w[c, h, j] pose[r_c, j, :], and with mix_stride = P + 1 also
 * mix[c, h, P] = sum_j w[c, h, j]                                     mix [n, H, mix_stride]
 * w [n, H, k], pose [., k, P] with r_c = pose_rows[c] (NULL: c). */
/* one query's weighted sums from its weights wc [H, k], pose [k, P] (pc) and neighbour rows fc [k] into oc [H, dh]
 * and mc [H, mix_stride]; offset: scratch of k */
static inline ALWAYS_INLINE void NAME(query_mix)(const REAL *restrict wc, const REAL *restrict table,
                                                 const REAL *restrict pc, const int64_t *restrict fc,
                                                 int64_t *restrict offset, REAL *restrict oc, REAL *restrict mc,
                                                 int64_t mix_stride, int64_t k, int64_t H, int64_t dh, int64_t P,
                                                 int64_t part) {
    const int64_t row_stride = 2 * H * dh;
    for (int64_t j = 0; j < k; ++j) offset[j] = fc[j] * row_stride;
    for (int64_t h = 0; h < H; ++h) {
        const REAL *wh = wc + h * k;
        REAL *m = mc + h * mix_stride;
        NAME(weighted_rows)(wh, table + (part * H + h) * dh, offset, 0, k, dh, oc + h * dh);
        NAME(weighted_rows)(wh, pc, 0, P, k, P, m);
        if (mix_stride > P) {
            REAL total = 0;
            for (int64_t j = 0; j < k; ++j) total += wh[j];
            m[P] = total;
        }
    }
}

static inline ALWAYS_INLINE void NAME(mix_body)(const REAL *restrict w, const REAL *restrict table,
                                                const REAL *restrict pose, const int64_t *restrict pose_rows,
                                                const int64_t *restrict flat, REAL *restrict out, REAL *restrict mix,
                                                int64_t mix_stride, int64_t c0, int64_t c1, int64_t k, int64_t H,
                                                int64_t dh, int64_t P, int64_t part) {
    int64_t offset[k];
    for (int64_t c = c0; c < c1; ++c)
        NAME(query_mix)(w + c * H * k, table, pose + (pose_rows ? pose_rows[c] : c) * k * P, flat + c * k, offset,
                        out + c * H * dh, mix + c * H * mix_stride, mix_stride, k, H, dh, P, part);
}

void NAME(neighbour_mix)(const REAL *restrict w, const REAL *restrict table, const REAL *restrict pose,
                         const int64_t *restrict pose_rows, const int64_t *restrict flat, REAL *restrict out,
                         REAL *restrict mix, int64_t mix_stride, int64_t c0, int64_t c1, int64_t k, int64_t H,
                         int64_t dh, int64_t P, int64_t part) {
#define MIX_AT(k_, H_, dh_, P_) \
    NAME(mix_body)(w, table, pose, pose_rows, flat, out, mix, mix_stride, c0, c1, k_, H_, dh_, P_, part)
    SHAPE_DISPATCH(MIX_AT);
#undef MIX_AT
}

/* x[h, j] = softmax_j(x[h, j]) over each of the `rows` rows of k scores, -inf for a neighbour not allowed (weight 0);
 * each row's largest score is subtracted first, as torch's softmax does, so exp never overflows. A row without an
 * allowed neighbour gives NaN weights, as torch's. The exp runs once over all rows * k scores (lane by lane, so
 * the same values): a row of k = 12 alone would be one vector and a padded tail. */
static inline ALWAYS_INLINE void NAME(softmax_rows)(REAL *restrict x, int64_t rows, int64_t k) {
    for (int64_t h = 0; h < rows; ++h) {
        REAL *xh = x + h * k;
        REAL top = xh[0];
        for (int64_t j = 1; j < k; ++j) top = xh[j] > top ? xh[j] : top;
        for (int64_t j = 0; j < k; ++j) xh[j] -= top;
    }
    NAME(exp_row)(x, rows * k);
    for (int64_t h = 0; h < rows; ++h) {
        REAL *xh = x + h * k;
        REAL total = 0;
        for (int64_t j = 0; j < k; ++j) total += xh[j];
        const REAL inv = (REAL)1 / total;
        for (int64_t j = 0; j < k; ++j) xh[j] *= inv;
    }
}

/* neighbour_scores (part 0, the keys), the softmax over each query's allowed neighbours and neighbour_mix (part 1,
 * the values) in one pass per query, for inference without dropout: out [n, H, dh], mix [n, H, P]. A query's
 * pose rows (4 KiB at the paper's sizes) and its neighbours' key / value rows are read once, while they are in
 * cache, where the two kernels read each twice (every layer streams the shared pose features, tens of MB).
 * The weights differ from torch's softmax in the last bits of exp (NAME(exp_row)). */
static inline ALWAYS_INLINE void NAME(attend_body)(const REAL *restrict a, const REAL *restrict b, int64_t b_token,
                                                   int64_t b_head, const REAL *restrict table, const REAL *restrict pose,
                                                   const int64_t *restrict pose_rows, const int64_t *restrict flat,
                                                   const uint8_t *restrict mask, REAL *restrict out, REAL *restrict mix,
                                                   int64_t c0, int64_t c1, int64_t k, int64_t H, int64_t dh,
                                                   int64_t P) {
    REAL w[H * k];
    int64_t offset[k];
    for (int64_t c = c0; c < c1; ++c) {
        const REAL *pc = pose + (pose_rows ? pose_rows[c] : c) * k * P;
        NAME(query_scores)(a + c * H * dh, b + c * b_token, b_head, table, pc, flat + c * k, mask ? mask + c * k : 0,
                           w, k, H, dh, P, 0);
        NAME(softmax_rows)(w, H, k);
        NAME(query_mix)(w, table, pc, flat + c * k, offset, out + c * H * dh, mix + c * H * P, P, k, H, dh, P, 1);
    }
}

void NAME(neighbour_attend)(const REAL *restrict a, const REAL *restrict b, int64_t b_token, int64_t b_head,
                            const REAL *restrict table, const REAL *restrict pose, const int64_t *restrict pose_rows,
                            const int64_t *restrict flat, const uint8_t *restrict mask, REAL *restrict out,
                            REAL *restrict mix, int64_t c0, int64_t c1, int64_t k, int64_t H, int64_t dh, int64_t P) {
#define ATTEND_AT(k_, H_, dh_, P_) \
    NAME(attend_body)(a, b, b_token, b_head, table, pose, pose_rows, flat, mask, out, mix, c0, c1, k_, H_, dh_, P_)
    SHAPE_DISPATCH(ATTEND_AT);
#undef ATTEND_AT
}

/* grad_pose[c, j, :] = sum_h w1[c, h, j] b1[c, h, :P] + w2[c, h, j] b2[c, h, :P]
 * w1, w2 [n, H, k]; b1, b2 rows of b1_stride, b2_stride >= P floats; grad_pose [n, k, P]. */
void NAME(neighbour_pose_grad)(const REAL *restrict w1, const REAL *restrict b1, int64_t b1_stride,
                               const REAL *restrict w2, const REAL *restrict b2, int64_t b2_stride,
                               REAL *restrict grad_pose, int64_t c0, int64_t c1, int64_t k, int64_t H, int64_t P) {
    REAL u[H], v[H];
    for (int64_t c = c0; c < c1; ++c) {
        const REAL *b1c = b1 + c * H * b1_stride, *b2c = b2 + c * H * b2_stride;
        for (int64_t j = 0; j < k; ++j) {
            for (int64_t h = 0; h < H; ++h) u[h] = w1[(c * H + h) * k + j], v[h] = w2[(c * H + h) * k + j];
            REAL *g = grad_pose + (c * k + j) * P;
            int64_t p = 0;
            for (; p + 2 * VLEN <= P; p += 2 * VLEN) {
                VEC a0 = {0}, a1 = {0};
                for (int64_t h = 0; h < H; ++h) {
                    const REAL *x = b1c + h * b1_stride + p, *y = b2c + h * b2_stride + p;
                    a0 += u[h] * NAME(load)(x) + v[h] * NAME(load)(y);
                    a1 += u[h] * NAME(load)(x + VLEN) + v[h] * NAME(load)(y + VLEN);
                }
                NAME(store)(g + p, a0);
                NAME(store)(g + p + VLEN, a1);
            }
            for (; p < P; ++p) {
                REAL acc = 0;
                for (int64_t h = 0; h < H; ++h) acc += u[h] * b1c[h * b1_stride + p] + v[h] * b2c[h * b2_stride + p];
                g[p] = acc;
            }
        }
    }
}

#undef VLEN

/* table[flat[c, j], part, h, :] += w[c, h, j] a[c, h, :]      w [n, H, k], a [n, H, dh] */
void NAME(neighbour_scatter)(const REAL *restrict w, const REAL *restrict a, const int64_t *restrict flat,
                             REAL *restrict table, int64_t c0, int64_t c1, int64_t k, int64_t H, int64_t dh,
                             int64_t part) {
    const int64_t row_stride = 2 * H * dh, part_offset = part * H * dh;
    for (int64_t c = c0; c < c1; ++c) {
        const REAL *wc = w + c * H * k, *ac = a + c * H * dh;
        for (int64_t j = 0; j < k; ++j) {
            REAL *row = table + flat[c * k + j] * row_stride + part_offset;
            for (int64_t h = 0; h < H; ++h) {
                const REAL wv = wc[h * k + j];
                REAL *y = row + h * dh;
                const REAL *x = ac + h * dh;
#pragma omp simd
                for (int64_t d = 0; d < dh; ++d) y[d] += wv * x[d];
            }
        }
    }
}
