/* The map segmentation of data_prep.scenario_features (`_layout`, the module docstring's rule) in
 * one pass over the points, for `data_prep.native`.
 *
 * The floating-point operations are the numpy version's, in its order: each step is libm's hypot
 * (what np.hypot calls), the arc length is one running sum over every kept feature's points (numpy's
 * cumsum, a sequential sum) minus its value at the piece's first point, and a bin is
 * floor(arc / spacing). So both give the same indices, bit for bit. */
#include <math.h>
#include <stdint.h>

typedef struct {
    int64_t *rows, *flat, *dup, *dup_flat, *seg_feat;
    int64_t m, d, M; /* kept points, duplicated points and segments written so far */
    int64_t P;
} layout_t;

/* Lay out the piece whose `plen` kept points are rows[m .. m + plen): segments of up to P points,
 * each sharing its last point with the next segment's first. */
static void lay_out_piece(layout_t *L, int64_t plen, int64_t feature)
{
    const int64_t stride = L->P - 1;
    int64_t nseg = (plen - 1 + stride - 1) / stride;
    if (nseg < 1) nseg = 1;
    for (int64_t r = 0; r < plen; r++) {
        int64_t seg = r / stride, slot = r % stride;
        const int is_last = r == plen - 1, on_edge = r > 0 && slot == 0;
        if (is_last && on_edge) { /* the piece's last point closes the previous segment instead */
            seg -= 1;
            slot = stride;
        }
        L->flat[L->m + r] = (L->M + seg) * L->P + slot;
        if (on_edge && !is_last) { /* also the last point of the previous segment */
            L->dup[L->d] = L->m + r;
            L->dup_flat[L->d++] = (L->M + seg - 1) * L->P + stride;
        }
    }
    for (int64_t s = 0; s < nseg; s++) L->seg_feat[L->M + s] = feature;
    L->m += plen;
    L->M += nseg;
}

/* Points x[n], y[n] come feature after feature (lens[F] each); types[F] < 0: no geometry (dropped);
 * is_polyline[F] == 0: a polygon (closed: its first point repeated after its last) or a stop sign,
 * all points kept. Writes rows[m] (input row of each kept point), flat[m] (segment * P + slot),
 * dup[d] (indices into rows of the points that also end the previous segment), dup_flat[d] and
 * seg_feat[M] (feature row of each segment); each array holds n + F entries, step n + F doubles of
 * scratch. counts = (m, d, M). Returns 0, or -1 when lens do not add up to n or P < 2. */
int map_segments(const double *x, const double *y, int64_t n, const int64_t *lens, const int64_t *types,
                 const uint8_t *is_polyline, int64_t F, double spacing, double gap, int64_t P,
                 int64_t *rows, int64_t *flat, int64_t *dup, int64_t *dup_flat, int64_t *seg_feat,
                 double *step, int64_t *counts)
{
    int64_t total = 0;
    for (int64_t f = 0; f < F; f++) {
        if (lens[f] < 0) return -1;
        total += lens[f];
    }
    if (total != n || P < 2) return -1;
    layout_t L = {rows, flat, dup, dup_flat, seg_feat, 0, 0, 0, P};
    double cum = 0.0;
    int64_t base = 0; /* input row of the feature's first point */
    for (int64_t f = 0; f < F; base += lens[f], f++) {
        const int64_t len = lens[f];
        if (len == 0 || types[f] < 0) continue;
        const int poly = is_polyline[f] != 0;
        const int64_t count = len + (!poly && len > 2);
        for (int64_t i = 1; i < len; i++)
            step[i] = hypot(x[base + i] - x[base + i - 1], y[base + i] - y[base + i - 1]);
        if (count > len)
            step[len] = hypot(x[base] - x[base + len - 1], y[base] - y[base + len - 1]);
        int64_t piece_n = 0;
        double piece_cum = 0.0, prev_bin = 0.0;
        for (int64_t i = 0; i < count; i++) {
            const int start = i == 0 || (poly && step[i] > gap);
            if (start && i > 0) {
                lay_out_piece(&L, piece_n, f);
                piece_n = 0;
            }
            cum += start ? 0.0 : step[i];
            if (start) piece_cum = cum;
            const double bin = floor((cum - piece_cum) / spacing);
            const int last = i == count - 1 || (poly && step[i + 1] > gap);
            if (!poly || start || last || bin != prev_bin) rows[L.m + piece_n++] = i < len ? base + i : base;
            prev_bin = bin;
        }
        lay_out_piece(&L, piece_n, f);
    }
    counts[0] = L.m;
    counts[1] = L.d;
    counts[2] = L.M;
    return 0;
}
