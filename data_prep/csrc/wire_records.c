/* Track states and map points read from a Scenario's wire bytes, for `data_prep.native`.
 *
 * The same records, checks and values as the numpy decoders of data_prep.wire and
 * data_prep.wire_scenario (one-byte tags and lengths, known fields only, a bool as one byte 0/1):
 * a function returns -1 where the bytes hold anything else, and the caller leaves the scene to
 * protobuf. Values are little-endian IEEE doubles and floats (the caller checks the host). */
#include <stdint.h>
#include <string.h>

#define STATE_COLUMNS 10
#define POINT_BYTES 29

static double read_f64(const uint8_t *p)
{
    double v;
    memcpy(&v, p, 8);
    return v;
}

static double read_f32(const uint8_t *p)
{
    float v;
    memcpy(&v, p, 4);
    return (double)v;
}

/* ObjectState field tag -> output column (center_x, center_y, center_z: doubles; length, width,
 * height, heading, velocity_x, velocity_y: floats; valid: bool), -1 for any other byte. */
static int state_column(uint8_t tag)
{
    switch (tag) {
    case 0x11: return 0;
    case 0x19: return 1;
    case 0x21: return 2;
    case 0x2D: return 3;
    case 0x35: return 4;
    case 0x3D: return 5;
    case 0x45: return 6;
    case 0x4D: return 7;
    case 0x55: return 8;
    case 0x58: return 9;
    default: return -1;
    }
}

/* Track t's S state records start at buf[first[t]] (tag 0x1A, one-byte length) and must end exactly
 * at end[t]. Writes out[T, S, 10] (absent fields 0). Returns 0, or -1 for another layout. */
int track_states(const uint8_t *buf, int64_t size, const int64_t *first, const int64_t *end, int64_t T,
                 int64_t S, double *out)
{
    memset(out, 0, sizeof(double) * (size_t)(T * S * STATE_COLUMNS));
    for (int64_t t = 0; t < T; t++) {
        if (end[t] > size || first[t] < 0) return -1;
        const int64_t stop = end[t];
        int64_t pos = first[t];
        for (int64_t s = 0; s < S; s++) {
            if (pos + 2 > stop || buf[pos] != 0x1A || (buf[pos + 1] & 0x80)) return -1;
            int64_t p = pos + 2;
            const int64_t e = p + buf[pos + 1];
            if (e > stop) return -1;
            double *row = out + (t * S + s) * STATE_COLUMNS;
            while (p < e) {
                const int col = state_column(buf[p]);
                if (col < 0) return -1;
                if (col < 3) {
                    if (p + 9 > e) return -1;
                    row[col] = read_f64(buf + p + 1);
                    p += 9;
                } else if (col < 9) {
                    if (p + 5 > e) return -1;
                    row[col] = read_f32(buf + p + 1);
                    p += 5;
                } else {
                    if (p + 2 > e || buf[p + 1] > 1) return -1;
                    row[col] = buf[p + 1];
                    p += 2;
                }
            }
            pos = e;
        }
        if (pos != stop) return -1; /* no more states, no fields after them */
    }
    return 0;
}

/* Feature g's counts[g] points are runs of 29-byte records from buf[first[g]]: tag rec_tag[g], length
 * 27, then x, y, z (tags 0x09, 0x11, 0x19). Writes xyz[sum(counts), 3]. Returns 0, or -1 otherwise. */
int map_points(const uint8_t *buf, int64_t size, const int64_t *first, const int64_t *counts,
               const uint8_t *rec_tag, int64_t F, double *xyz)
{
    for (int64_t g = 0; g < F; g++) {
        if (counts[g] < 0 || first[g] < 0 || first[g] + POINT_BYTES * counts[g] > size) return -1;
        const uint8_t *r = buf + first[g];
        for (int64_t k = 0; k < counts[g]; k++, r += POINT_BYTES, xyz += 3) {
            if (r[0] != rec_tag[g] || r[1] != 27 || r[2] != 0x09 || r[11] != 0x11 || r[20] != 0x19) return -1;
            xyz[0] = read_f64(r + 3);
            xyz[1] = read_f64(r + 12);
            xyz[2] = read_f64(r + 21);
        }
    }
    return 0;
}
