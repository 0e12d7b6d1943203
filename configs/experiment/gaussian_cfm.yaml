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
    consistency: false
