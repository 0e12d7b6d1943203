# TensorBoard event files under run.dir/tensorboard/ (`tensorboard --logdir runs/`), beside the CSV logs
# (`flows compare` reads either); no wandb.
logger:
  wandb:
    enabled: false
  csv:
    enabled: true
  tensorboard:
    enabled: true
