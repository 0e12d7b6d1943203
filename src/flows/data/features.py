"""Scene record -> model sample: tokens with scene-frame poses and local-frame features."""

from __future__ import annotations

# Layouts are documented in docs/contracts.md section 9; the model reads these dims.
AGENT_FEATURE_DIM = 21
MAP_FEATURE_DIM = 11
