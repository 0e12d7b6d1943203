/* k-nearest valid keys by squared Euclidean distance for one REAL type (nearest_valid.c includes this once per
 * type). torch's path (local_attention.nearest_valid) builds the [B, Lq, Lk] distances, masks them and runs topk;
 * this does the same arithmetic per query row without the big tensors: d2 = dx * dx + dy * dy in REAL (ISO C:
 * no fused multiply-add, so the very roundings torch's elementwise ops make), then keeps the k smallest finite
 * ones in a sorted list.
 *
 * query [B, Lq, 2], key [B, Lk, 2], mask [B, Lk] (bytes 0 / 1), all C-contiguous; rows r in [r0, r1) of the
 * flattened [B * Lq] query axis are done (scene b = r / Lq). index [B * Lq, k] (int64) and valid [B * Lq, k]
 * (bytes) are written: the k smallest (d2, key index) pairs in that order, so equal distances keep the lower
 * key index first; slots beyond the number of finite valid keys get index 0, valid 0 (a NaN or infinite
 * distance counts as no key, as torch's isfinite does). Returns 0, or -1 where the scratch rows could not be
 * allocated (nothing written then).
 *
 * Neighbouring queries (consecutive segments of a polyline, agents side by side) share most neighbours, so the
 * previous row's k keys are inserted first: their k-th distance bounds the answer from above, and the scan
 * over all keys then rejects nearly every key with one well-predicted comparison. Starting from an empty list
 * instead took ~3x as long (each of ~5 k insertions per row mispredicts a branch or two). The result is the
 * same either way: each key is offered once, and the order is (d2, index). */

static inline int NAME(before)(REAL d, int64_t j, REAL bd, int64_t bj) { return d < bd || (d == bd && j < bj); }

/* insert (d, j) into the sorted list of count entries (count < k: it grows; else the last entry drops) */
static inline int64_t NAME(insert)(REAL *restrict best_d, int64_t *restrict best_i, int64_t count, int64_t k, REAL d,
                                   int64_t j) {
    int64_t pos = count < k ? count++ : k - 1;
    while (pos > 0 && NAME(before)(d, j, best_d[pos - 1], best_i[pos - 1])) {
        best_d[pos] = best_d[pos - 1];
        best_i[pos] = best_i[pos - 1];
        --pos;
    }
    best_d[pos] = d;
    best_i[pos] = j;
    return count;
}

int NAME(nearest_valid)(const REAL *restrict query, const REAL *restrict key, const uint8_t *restrict mask,
                        int64_t *restrict index, uint8_t *restrict valid, int64_t r0, int64_t r1, int64_t Lq,
                        int64_t Lk, int64_t k) {
    const size_t n = (size_t)(Lk > 0 ? Lk : 1);
    REAL *d2 = malloc(sizeof(REAL) * n);
    REAL *kx = malloc(sizeof(REAL) * n), *ky = malloc(sizeof(REAL) * n), *penalty = malloc(sizeof(REAL) * n);
    uint8_t *seeded = calloc(n, 1);
    REAL *best_d = malloc(sizeof(REAL) * (size_t)k);
    int64_t *best_i = malloc(sizeof(int64_t) * (size_t)k);
    int64_t *seed = malloc(sizeof(int64_t) * (size_t)k);
    int status = (d2 && kx && ky && penalty && seeded && best_d && best_i && seed) ? 0 : -1;
    int64_t seeds = 0, seed_scene = -1, key_scene = -1;
    for (int64_t r = r0; r < r1 && status == 0; ++r) {
        const int64_t b = r / Lq;
        const REAL qx = query[2 * r], qy = query[2 * r + 1];
        if (key_scene != b) {
            /* the scene's keys as x, y and 0 / inf rows once: (x, y) pairs and mask bytes made the distances a
             * loop of shuffles, these a loop of plain vector arithmetic */
            const REAL *kb = key + 2 * b * Lk;
            const uint8_t *mb = mask + b * Lk;
            for (int64_t j = 0; j < Lk; ++j) kx[j] = kb[2 * j], ky[j] = kb[2 * j + 1], penalty[j] = mb[j] ? 0 : INFINITY;
            key_scene = b;
        }
#pragma omp simd
        for (int64_t j = 0; j < Lk; ++j) {
            const REAL dx = qx - kx[j], dy = qy - ky[j];
            const REAL dxx = dx * dx, dyy = dy * dy;  /* two roundings, then the sum's: as torch */
            /* + 0 leaves the sum as it is (>= 0), + inf marks a masked key (a NaN sum stays NaN: no key either) */
            d2[j] = (dxx + dyy) + penalty[j];
        }
        int64_t count = 0;
        if (seed_scene != b) seeds = 0;  /* the previous row's keys are another scene's */
        for (int64_t s = 0; s < seeds; ++s) {
            const int64_t j = seed[s];
            seeded[j] = 1;
            if (d2[j] < (REAL)INFINITY) count = NAME(insert)(best_d, best_i, count, k, d2[j], j);
        }
        REAL bound = count == k ? best_d[k - 1] : (REAL)INFINITY;
        for (int64_t j = 0; j < Lk; ++j) {
            const REAL d = d2[j];
            if (!(d <= bound)) continue;  /* nearly every key, once the list is full; also NaN */
            if (seeded[j] || !(d < (REAL)INFINITY)) continue;
            if (count == k && !NAME(before)(d, j, best_d[k - 1], best_i[k - 1])) continue;
            count = NAME(insert)(best_d, best_i, count, k, d, j);
            if (count == k) bound = best_d[k - 1];
        }
        for (int64_t s = 0; s < seeds; ++s) seeded[seed[s]] = 0;
        int64_t *out_i = index + r * k;
        uint8_t *out_v = valid + r * k;
        for (int64_t s = 0; s < k; ++s) {
            out_i[s] = s < count ? best_i[s] : 0;
            out_v[s] = s < count;
            seed[s] = out_i[s];
        }
        seeds = count;
        seed_scene = b;
    }
    free(d2);
    free(kx);
    free(ky);
    free(penalty);
    free(seeded);
    free(best_d);
    free(best_i);
    free(seed);
    return status;
}
