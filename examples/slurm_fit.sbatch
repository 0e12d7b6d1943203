#!/bin/bash
# FlowS paper recipe on SLURM: N nodes x 4 GPUs, one task per GPU (Lightning reads SLURM_* itself).
# Pre-emption: SLURM sends SIGUSR1 120 s before the time limit; flows saves checkpoints/last.ckpt,
# stops cleanly and (callbacks.preemption.requeue=true) requeues the job, which resumes with --resume last.
#SBATCH --job-name=flows_womd
#SBATCH --nodes=1
#SBATCH --ntasks-per-node=4
#SBATCH --gpus-per-node=4
#SBATCH --cpus-per-task=8
#SBATCH --time=24:00:00
#SBATCH --signal=USR1@120
#SBATCH --requeue
#SBATCH --output=slurm-%j.out
set -euo pipefail

DATA=${DATA:-/data/womd_prepped}          # holds train/ and val/ from `flows prep`
RUN_DIR=${RUN_DIR:-runs/flows_womd/slurm-${SLURM_JOB_ID}}
RESUME=()
[[ -f "$RUN_DIR/checkpoints/last.ckpt" ]] && RESUME=(--resume last)

srun .venv/bin/flows fit --config configs/experiment/flows_womd.yaml \
  data.root="$DATA" run.dir="$RUN_DIR" \
  trainer.devices="$SLURM_NTASKS_PER_NODE" trainer.num_nodes="$SLURM_NNODES" \
  callbacks.preemption.requeue=true "${RESUME[@]}"

# Without SLURM, the same on one 4-GPU machine:
#   torchrun --nproc_per_node=4 -m flows fit --config configs/experiment/flows_womd.yaml data.root=... run.dir=...
