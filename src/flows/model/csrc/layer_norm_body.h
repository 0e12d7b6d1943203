/* LayerNorm over the last axis with its affine map, then ReLU, in place, for one REAL type (layer_norm.c
 * includes this once per type); flows.model.native_kernels calls it.
 *
 * x [R, C] C-contiguous; rows [r0, r1) are done. y = (x - mean) / sqrt(var + eps) * weight + bias
 * with the biased variance (torch's LayerNorm), then max(y, 0) when relu. The mean and variance are
 * two passes over the row (it stays in L1), not a running update. Rows go four at a time: a row's
 * sums over 64 channels are one chain of dependent additions, and four chains side by side keep
 * the adders busy (one row at a time ran at torch's speed). */

static inline void NAME(normalise)(REAL *restrict row, REAL mean, REAL rstd, const REAL *restrict weight,
                                   const REAL *restrict bias, int64_t C, int relu) {
    if (relu) {
#pragma omp simd
        for (int64_t i = 0; i < C; ++i) {
            const REAL y = (row[i] - mean) * rstd * weight[i] + bias[i];
            row[i] = y < 0 ? 0 : y;  /* a NaN stays NaN, as torch.relu keeps it */
        }
    } else {
#pragma omp simd
        for (int64_t i = 0; i < C; ++i) row[i] = (row[i] - mean) * rstd * weight[i] + bias[i];
    }
}

void NAME(layer_norm_relu)(REAL *restrict x, const REAL *restrict weight, const REAL *restrict bias, int64_t r0,
                           int64_t r1, int64_t C, double eps, int relu) {
    const REAL inv_c = (REAL)1 / (REAL)C;
    int64_t r = r0;
    for (; r + 4 <= r1; r += 4) {
        REAL *a = x + r * C, *b = a + C, *c = b + C, *d = c + C;
        REAL sa = 0, sb = 0, sc = 0, sd = 0;
#pragma omp simd reduction(+ : sa, sb, sc, sd)
        for (int64_t i = 0; i < C; ++i) sa += a[i], sb += b[i], sc += c[i], sd += d[i];
        const REAL ma = sa * inv_c, mb = sb * inv_c, mc = sc * inv_c, md = sd * inv_c;
        REAL qa = 0, qb = 0, qc = 0, qd = 0;
#pragma omp simd reduction(+ : qa, qb, qc, qd)
        for (int64_t i = 0; i < C; ++i) {
            qa += (a[i] - ma) * (a[i] - ma);
            qb += (b[i] - mb) * (b[i] - mb);
            qc += (c[i] - mc) * (c[i] - mc);
            qd += (d[i] - md) * (d[i] - md);
        }
        NAME(normalise)(a, ma, (REAL)1 / SQRT(qa * inv_c + (REAL)eps), weight, bias, C, relu);
        NAME(normalise)(b, mb, (REAL)1 / SQRT(qb * inv_c + (REAL)eps), weight, bias, C, relu);
        NAME(normalise)(c, mc, (REAL)1 / SQRT(qc * inv_c + (REAL)eps), weight, bias, C, relu);
        NAME(normalise)(d, md, (REAL)1 / SQRT(qd * inv_c + (REAL)eps), weight, bias, C, relu);
    }
    for (; r < r1; ++r) {
        REAL *row = x + r * C, sum = 0, sq = 0;
#pragma omp simd reduction(+ : sum)
        for (int64_t i = 0; i < C; ++i) sum += row[i];
        const REAL mean = sum * inv_c;
#pragma omp simd reduction(+ : sq)
        for (int64_t i = 0; i < C; ++i) sq += (row[i] - mean) * (row[i] - mean);
        NAME(normalise)(row, mean, (REAL)1 / SQRT(sq * inv_c + (REAL)eps), weight, bias, C, relu);
    }
}

/* The polyline encoders' point layer after its product, for polylines [s0, s1) of x [S, P, C] in place: each row
 * of polyline s gets shift[s, :] added (shift [S, C]; NULL: none), then layer_norm_relu; with pooled [S, C], also
 * pooled[s, :] = the max over the rows p of s with valid[s, p] (valid [S, P] of 0 / 1 bytes), 0 where none is
 * (the maximum of the rows with the padding at 0, as relu makes every row >= 0; a NaN stays). A polyline's rows
 * are still in L1 when they are pooled. */
void NAME(polyline_norm_relu)(REAL *restrict x, const REAL *restrict shift, const REAL *restrict weight,
                              const REAL *restrict bias, const uint8_t *restrict valid, REAL *restrict pooled,
                              int64_t s0, int64_t s1, int64_t P, int64_t C, double eps, int relu) {
    for (int64_t s = s0; s < s1; ++s) {
        REAL *xs = x + s * P * C;
        if (shift) {
            const REAL *sh = shift + s * C;
            for (int64_t r = 0; r < P; ++r) {
                REAL *row = xs + r * C;
#pragma omp simd
                for (int64_t i = 0; i < C; ++i) row[i] += sh[i];
            }
        }
        NAME(layer_norm_relu)(xs, weight, bias, 0, P, C, eps, relu);
        if (pooled) {
            REAL *m = pooled + s * C;
            const uint8_t *vs = valid + s * P;
            for (int64_t i = 0; i < C; ++i) m[i] = 0;
            for (int64_t r = 0; r < P; ++r) {
                if (!vs[r]) continue;
                const REAL *row = xs + r * C;
#pragma omp simd
                for (int64_t i = 0; i < C; ++i) m[i] = (row[i] > m[i] || row[i] != row[i]) ? row[i] : m[i];
            }
        }
    }
}
