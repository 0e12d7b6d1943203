# Ablation (paper Table 3): the learned prior alone (anchors refined by a plain flow-matching
# field, no step-consistency loss).
defaults:
  - experiment: flows_womd
  - _self_

run:
  name: prior_only
model:
  prior:
    enabled: true
  field:
    enabled: true
    consistency: false
