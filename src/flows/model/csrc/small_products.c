/* Batched products a b^T of small matrices for inference (flows.model.product_kernels), float32 and float64 (C11 with the
 * GCC / clang vector extensions); in the library of products (FMA contraction, AVX-512 where the CPU has it). */
#include <stdint.h>
#include <string.h>

#define ALWAYS_INLINE __attribute__((always_inline))

#define REAL float
#define NAME(f) f##_f32
#include "small_products_body.h"
#undef REAL
#undef NAME

#define REAL double
#define NAME(f) f##_f64
#include "small_products_body.h"
#undef REAL
#undef NAME
