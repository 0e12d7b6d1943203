# Diagnostic (docs/decisions.md, pairing): the prior's anchors are the predictions (no displacement field).
defaults:
  - experiment: flows_womd
  - _self_

run:
  name: anchors_only
model:
  prior:
    enabled: true
  field:
    enabled: false
    consistency: false
