# Ablation (paper Table 3): the step-consistent displacement field alone, started from N(0, I)
# (no learned prior).
defaults:
  - experiment: flows_womd
  - _self_

run:
  name: field_only
model:
  prior:
    enabled: false
  field:
    enabled: true
    # A white-noise N(0, I) start is only cancelled by a per-step output: the smooth spline head
    # cannot remove it (one-step outputs would stay as rough as the noise), so these fields keep the raw T x 2 output.
    output_control_points: 0
    consistency: true
