# Ablation (paper Table 3, first row): Gaussian conditional flow matching, neither the learned
# prior (base N(0, I) in normalised space) nor the step-consistency loss.
defaults:
  - experiment: flows_womd
  - _self_

run:
  name: gaussian_cfm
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
    consistency: false
