#!/usr/bin/env bash
# Training on a Cloud TPU pod slice: the same command runs on every worker; jax.distributed
# discovers the slice from the TPU metadata.
#
#   launch/tpu_pod.sh my-tpu-v5p-64 us-east5-a configs/uva_pusht.py:paper gs://bucket/runs/uva \
#       --config.data.path=gs://bucket/data/pusht --config.train.batch_size=512 \
#       --config.train.mesh.fsdp=8
#
# Needs the repo and `pip install -c constraints.txt -e .` plus `jax[tpu]` on every worker
# (e.g. via `gcloud compute tpus tpu-vm ssh --worker=all --command=...`). Checkpoints and the
# dataset should live on a bucket or a shared disk every worker can read.
set -euo pipefail
tpu=${1:?TPU name}
zone=${2:?zone}
config=${3:?config}
workdir=${4:?workdir}
shift 4
extra=$(printf ' %q' "$@")
gcloud compute tpus tpu-vm ssh "$tpu" --zone "$zone" --worker=all --command \
  "cd ~/uva_jax && JAX_COMPILATION_CACHE_DIR=$workdir/xla_cache python -m uva_jax.cli.train --distributed \
   --config $config --workdir $workdir$extra"
