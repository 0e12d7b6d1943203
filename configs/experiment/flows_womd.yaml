# The paper's recipe (FlowS, WOMD): 4 GPUs x batch 30, 40 epochs, Adam, D = 256, prior MLP with
# 128 hidden units and dropout 0.15, per-step sigma with initial log sigma = -0.5 rising with the
# step, hinge diversity margin 3 m (paper: m in [3, 6]), NMS with an adaptive endpoint threshold
# in [2.5, 3.5] m keeping 6 hypotheses, one-step inference.
#   flows fit --config configs/experiment/flows_womd.yaml data.root=/data/womd_prepped
defaults:
  - data: womd
  - model: flows
  - trainer: ddp_4gpu
  - callbacks: default
  - logger: wandb
  - _self_

seed: 0
run:
  name: flows_womd

data:
  batch_size: 30          # per GPU
  eval_batch_size: 30

model:
  encoder:
    d_model: 256
  prior:
    enabled: true
    hidden_dim: 128
    num_layers: 2
    dropout: 0.15
    num_modes: 6
    init_log_sigma: -0.5
    log_sigma_rise: 0.5
    sigma_min: 0.0
  field:
    enabled: true
    consistency: true
  nms:
    num_out: 6
    thr_min: 2.5
    thr_max: 3.5

loss:
  div_margin: 3.0

optim:
  name: adam
  lr: 1.0e-4
  weight_decay: 0.0
  schedule: cosine
  warmup_steps: 1000

inference:
  steps: 1
  tau: 0.0
  use_ema: true

trainer:                  # 4 GPUs, DDP, bf16 come from trainer/ddp_4gpu.yaml
  max_epochs: 40
