/* The 64-byte vectors the product kernels compute with (16 float32 or 8 float64 lanes: one AVX-512 register, two AVX2
 * ones), for one REAL type: each *_body.h includes this once per type, with REAL and NAME defined (so no include
 * guard), and undefines VEC and LANES at its end. (vec64.h and norm_rows.h are included by several bodies.) */

typedef REAL NAME(vec) __attribute__((vector_size(64)));
typedef REAL NAME(half) __attribute__((vector_size(32)));
typedef REAL NAME(quarter) __attribute__((vector_size(16)));
#define VEC NAME(vec)
#define LANES ((int64_t)(64 / sizeof(REAL)))
typedef __typeof__((VEC){0} < (VEC){0}) NAME(mask); /* a comparison's lanes: integers, all bits set where true */

/* unaligned loads and stores (memcpy: one vector move) */
static inline ALWAYS_INLINE VEC NAME(load)(const REAL *p) {
    VEC v;
    memcpy(&v, p, sizeof v);
    return v;
}

static inline ALWAYS_INLINE void NAME(store)(REAL *p, VEC v) { memcpy(p, &v, sizeof v); }

/* max(v, 0) lane by lane, a NaN kept (its comparison is false) */
static inline ALWAYS_INLINE VEC NAME(relu)(VEC v) { return (VEC)(~(v < 0) & (NAME(mask))v); }

/* the sum of v's lanes as a tree (halves, quarters, then the quarter's lanes): fewer dependent additions than a
 * chain of LANES - 1 */
static inline ALWAYS_INLINE REAL NAME(lanes_sum)(VEC v) {
    NAME(half) lo, hi;
    memcpy(&lo, &v, sizeof lo);
    memcpy(&hi, (const char *)&v + sizeof lo, sizeof hi);
    const NAME(half) h = lo + hi;
    NAME(quarter) a, b;
    memcpy(&a, &h, sizeof a);
    memcpy(&b, (const char *)&h + sizeof a, sizeof b);
    const NAME(quarter) q = a + b;
    REAL s = q[0];
    for (int64_t l = 1; l < (int64_t)(sizeof q / sizeof(REAL)); ++l) s += q[l];
    return s;
}
