# wandb offline by default (no network needed; `wandb sync` later). WANDB_MODE in the environment wins.
logger:
  wandb:
    enabled: true
    project: flows
    entity: null
    group: ${run.name}
    name: null
    mode: offline
    tags: []
  csv:
    enabled: true
