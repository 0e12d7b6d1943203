/* The k nearest valid keys of every query (flows.model.local_attention.nearest_valid), float32 and float64. */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>

#define REAL float
#define NAME(f) f##_f32
#include "nearest_valid_body.h"
#undef REAL
#undef NAME

#define REAL double
#define NAME(f) f##_f64
#include "nearest_valid_body.h"
#undef REAL
#undef NAME
