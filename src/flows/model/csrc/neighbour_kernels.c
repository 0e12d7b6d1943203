/* The factored local attention's per-neighbour work (flows.model.native_kernels), float32 and float64 (C11 with the GCC / clang
 * vector extensions). */
#include <stdint.h>

#define REAL float
#define NAME(f) f##_f32
typedef float vec_f32 __attribute__((vector_size(32)));
#define VEC vec_f32
#include "neighbour_kernels_body.h"
#undef REAL
#undef VEC
#undef NAME

#define REAL double
#define NAME(f) f##_f64
typedef double vec_f64 __attribute__((vector_size(32)));
#define VEC vec_f64
#include "neighbour_kernels_body.h"
#undef REAL
#undef VEC
#undef NAME
