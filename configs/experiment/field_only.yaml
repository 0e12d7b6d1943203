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
    consistency: true
