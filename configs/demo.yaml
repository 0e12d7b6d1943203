# The built-in demo (`make demo`): synthetic scenes, a small FlowS model, CPU, about 10 minutes on 2 cores.
# `python -m flows.demo` sets data.root and run.dir; the sizes here are the defaults it uses.
defaults:
  - data: synthetic
  - model: flows
  - trainer: cpu
  - callbacks: default
  - logger: csv
  - _self_

seed: 0
run:
  name: demo
  dir: runs/demo/run

data:
  batch_size: 16
  eval_batch_size: 32
  num_workers: 1
  max_agents: 48
  max_map: 160

model:
  encoder:
    d_model: 64
    num_layers: 2
    num_heads: 4
    ffn_dim: 128
    dropout: 0.0
    num_neighbors: 12
    memory_size: 16
  prior:
    hidden_dim: 64
    dropout: 0.1
    decoder_channels: 32
  field:
    hidden_dim: 64
    time_embed_dim: 32
    num_heads: 4
    num_layers: 1
  scoring:
    hidden_dim: 64
    num_heads: 4

optim:
  name: adamw
  lr: 1.0e-3
  weight_decay: 0.01
  schedule: cosine
  warmup_steps: 50
  ema_decay: 0.99

trainer:
  max_epochs: 12
  log_every_n_steps: 10

callbacks:
  checkpoint:
    train_time_interval_min: 5.0
  latency:
    num_batches: 1
  plots:
    num_scenes: 4
