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

# Sized for many optimiser steps in ~10 minutes on a busy 2-core CPU (measured: ~1.5-3.5 steps/s):
# batch 8, the 96 map segments nearest the targets (the map polyline encoder dominates the step),
# 32 agents (synthetic scenes hold <= 34).
data:
  batch_size: 8
  eval_batch_size: 32
  num_workers: 1
  max_agents: 32
  max_map: 96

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
    num_modes: 12          # 12 anchors, NMS keeps 6: with K = 6 NMS has nothing to choose from
    hidden_dim: 64
    dropout: 0.1
    decoder_channels: 32
  field:
    # The demo's 10-minute CPU recipe (and the tests built on it) was tuned and measured with wta;
    # the library default is posterior (docs/decisions.md).
    pairing: wta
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
  total_steps: null        # the schedule follows trainer.max_steps (or max_epochs); `python -m flows.demo`, which
                           # stops on time (--minutes), sets optim.total_steps=1500 itself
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
