callbacks:
  checkpoint:
    monitor: val/mAP
    mode: max
    every_n_train_steps: 0
    train_time_interval_min: 30.0
  latency:
    enabled: true
    num_batches: 2
    warmup: 2
    repeats: 3
  export:
    enabled: true
    on_best: true
  plots:
    enabled: true
    num_scenes: 4
    every_n_epochs: 1
    max_panels: 8
  preemption:
    enabled: true
    signals: [SIGTERM, SIGUSR1]
    requeue: false
  metrics: true
  lr_monitor: true
  grad_norm: true
  progress_bar: true
  progress_refresh_rate: 10
