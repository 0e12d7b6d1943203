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
    # From a white-noise N(0, I) start the head predicts the path's end (x-prediction) instead of a
    # displacement that would have to cancel the noise step by step: measured on the bench (seed 0),
    # one-step minADE 5.24 -> 2.23 m (Gaussian CFM), 5.29 -> 2.34 m (field only) (docs/decisions.md).
    parametrization: endpoint
    endpoint_reference: zero
    consistency: true
