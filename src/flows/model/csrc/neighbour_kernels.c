/* The factored local attention's per-neighbour work (flows.model.native_kernels), float32 and float64. */
#include <math.h>
#include <stdint.h>

#define REAL float
#define EXP expf
#define NAME(f) f##_f32
#include "neighbour_kernels_body.h"
#undef REAL
#undef EXP
#undef NAME

#define REAL double
#define EXP exp
#define NAME(f) f##_f64
#include "neighbour_kernels_body.h"
#undef REAL
#undef EXP
#undef NAME
