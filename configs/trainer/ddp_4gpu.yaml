# The paper's setting: 4 GPUs with DDP, bf16 autocast. Multi-node: trainer.num_nodes=N
# (launch with srun / torchrun, see examples/slurm_fit.sbatch).
trainer:
  accelerator: gpu
  devices: 4
  num_nodes: 1
  strategy: ddp
  precision: bf16-mixed
  max_epochs: 40
  max_steps: -1
  gradient_clip_val: 1.0
  gradient_clip_algorithm: norm
  accumulate_grad_batches: 1
  check_val_every_n_epoch: 1
  val_check_interval: 1.0
  num_sanity_val_steps: 0
  log_every_n_steps: 50
  compile: false
