/* The pose of token index[b, q, j] of pose [B, L, 3] (x, y, heading) in the frame of query [B, Lq, 3], for one
 * REAL type (relative_pose.c includes this once per type): out [B, Lq, k, 5] gets (dx, dy, ., ., .), dtheta
 * [B, Lq, k] the heading difference and dist2 [B, Lq, k] the squared distance, whose cos, sin and sqrt torch then
 * writes into out's slots 2, 3 and 4 (its own last bits: its vector sqrt rounded some values otherwise than C's).
 *
 * The arithmetic is relative_pose's torch expression op for op: dxy = key - query, dx = cos_q dx' + sin_q dy',
 * dy = (-sin_q) dx' + cos_q dy', dx dx + dy dy, with cos_q, sin_q [B, Lq] from torch. ISO C contracts no
 * multiply-add, so every value has torch's bits. Rows r in [r0, r1) of the flattened [B * Lq] query axis are
 * done (scene b = r / Lq); returns 0, or -1 where an index lies outside [0, L) (that row is then not written). */

int NAME(relative_pose_gather)(const REAL *restrict pose, const REAL *restrict query, const REAL *restrict cos_q,
                               const REAL *restrict sin_q, const int64_t *restrict index, REAL *restrict out,
                               REAL *restrict dtheta, REAL *restrict dist2, int64_t r0, int64_t r1, int64_t Lq,
                               int64_t L, int64_t k) {
    int status = 0;
    for (int64_t r = r0; r < r1; ++r) {
        const REAL *scene = pose + (r / Lq) * L * 3, *qp = query + r * 3;
        const REAL c = cos_q[r], s = sin_q[r], ns = -s;
        const int64_t *idx = index + r * k;
        int bad = 0;
        for (int64_t j = 0; j < k; ++j) bad |= idx[j] < 0 || idx[j] >= L;
        if (bad) {
            status = -1;
            continue;
        }
        for (int64_t j = 0; j < k; ++j) {
            const REAL *kp = scene + idx[j] * 3;
            const REAL ex = kp[0] - qp[0], ey = kp[1] - qp[1];
            const REAL dx = c * ex + s * ey, dy = ns * ex + c * ey;
            REAL *o = out + (r * k + j) * 5;
            o[0] = dx;
            o[1] = dy;
            dtheta[r * k + j] = kp[2] - qp[2];
            dist2[r * k + j] = dx * dx + dy * dy;
        }
    }
    return status;
}
