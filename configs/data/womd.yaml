# WOMD prepared with `flows prep` into DIR/train, DIR/val (and DIR/test). Paper: batch 30 per GPU.
data:
  root: data/womd
  batch_size: 30
  eval_batch_size: 30
  num_workers: 6
  max_agents: 128
  max_map: 768
  verify: true
