/* Relative poses of gathered tokens (flows.model.scene_geometry.gathered_relative_pose), float32 and float64. */
#include <stdint.h>

#define REAL float
#define NAME(f) f##_f32
#include "relative_pose_body.h"
#undef REAL
#undef NAME

#define REAL double
#define NAME(f) f##_f64
#include "relative_pose_body.h"
#undef REAL
#undef NAME
