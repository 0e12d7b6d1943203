# CSV only: no wandb import, nothing outside run.dir.
logger:
  wandb:
    enabled: false
  csv:
    enabled: true
