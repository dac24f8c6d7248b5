#!/bin/bash
# Multi-host nlosjax run under SLURM: one process per GPU, every process runs the same script.
# jax.distributed.initialize() (nlosjax.distributed.initialize) reads the allocation itself:
# coordinator = first node of SLURM_JOB_NODELIST, process id = SLURM_PROCID.
#
#   sbatch nlosjax/distributed/launch/slurm.sbatch my_run.py [args...]
#
#SBATCH --job-name=nlosjax
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=4
#SBATCH --gpus-per-task=1
#SBATCH --time=01:00:00
set -euo pipefail
srun --kill-on-bad-exit=1 python "$@"
