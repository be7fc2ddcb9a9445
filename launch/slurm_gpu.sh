#!/usr/bin/env bash
# Multi-node GPU training with SLURM: one process per node drives all of its GPUs; JAX's
# distributed runtime reads the cluster (coordinator, process count/index) from SLURM's variables.
#
#   sbatch --nodes=4 --gpus-per-node=8 --ntasks-per-node=1 --cpus-per-task=64 \
#       launch/slurm_gpu.sh configs/uva_pusht.py:paper /shared/runs/uva_pusht \
#       --config.data.path=/shared/data/pusht --config.train.batch_size=256
#
# Every host reads its own shard of the data (grain shard_index = process index) and writes its
# part of the checkpoint; process 0 writes metrics. Resubmitting the same command resumes from
# the latest checkpoint in WORKDIR.
#SBATCH --job-name=uva_jax
#SBATCH --exclusive
#SBATCH --output=%x-%j.out
set -euo pipefail
config=${1:?config, e.g. configs/uva_pusht.py:paper}
workdir=${2:?workdir}
shift 2
cd "${SLURM_SUBMIT_DIR:-$(dirname "$0")/..}"
export XLA_PYTHON_CLIENT_MEM_FRACTION=${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.92}
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$workdir/xla_cache}
srun --ntasks-per-node=1 --kill-on-bad-exit=1 \
  python -m uva_jax.cli.train --distributed --config "$config" --workdir "$workdir" "$@"
