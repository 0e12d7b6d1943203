/* LayerNorm (+ ReLU) in place for inference (flows.model.native_kernels), float32 and float64. */
#include <math.h>
#include <stdint.h>

#define REAL float
#define NAME(f) f##_f32
#define SQRT sqrtf
#include "layer_norm_body.h"
#undef REAL
#undef NAME
#undef SQRT

#define REAL double
#define NAME(f) f##_f64
#define SQRT sqrt
#include "layer_norm_body.h"
#undef REAL
#undef NAME
#undef SQRT
