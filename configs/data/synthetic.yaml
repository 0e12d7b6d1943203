# Synthetic WOMD-format scenes (`flows synth` + `flows prep`), the demo data.
data:
  root: runs/demo/data
  batch_size: 16
  eval_batch_size: 32
  num_workers: 1
  max_agents: 48
  max_map: 160
  verify: true
