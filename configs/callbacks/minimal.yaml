# Checkpoints, export, metrics and pre-emption only (no plots, no latency profiling): fast tests.
defaults:
  - callbacks: default
  - _self_
callbacks:
  latency:
    enabled: false
  plots:
    enabled: false
  progress_bar: false
