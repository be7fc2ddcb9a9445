#!/usr/bin/env bash
# One GPU device call per stage: install the carried wheels, then run the stage's benchmarks with
# per-command time limits, teeing logs and JSON rows to $OUT (so a cut-off run keeps what it measured).
#
#   bash benchmarks/device/suite.sh train_step    # issue 5: official PyTorch step + ours, same card
#   bash benchmarks/device/suite.sh latency       # issue 6: official predict_action + our policy
#   bash benchmarks/device/suite.sh attention     # issue 5: Pallas flash attention with dropout vs XLA / cuDNN
#   env: T_OFFICIAL, T_OURS (s), CONFIGS, INPUTS, DISPATCH, DTYPES, EXTRA (more benchmark flags, e.g.
#   "--variant model.trunk.attention=cudnn --profile /tmp/prof"; a profile trace under /tmp/prof* comes back);
#   latency only: VARIANTS (e.g. "model.action_head.sample_precompute_mib=0 model.action_head.sample_unroll=0")
#   adds B=1 rows of the paper config for each override set beside the default, T_VARIANTS seconds (120);
#   XLA_VARIANT (e.g. "--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL
#   --xla_gpu_graph_min_graph_size=1") reruns the paper bf16 B=1 policy rows with these XLA flags, T_XLA seconds
#
# Needs (carried): .wheels from launch/fetch_device_wheels.sh; .official from
# benchmarks/official/fetch_official.sh + fetch_wheels.sh (the official code, random weights).
set -uo pipefail
stage=${1:?stage: train_step|latency|attention}
OUT=${OUT:-/tmp/out}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1 PYTHONPATH=$PWD XLA_PYTHON_CLIENT_MEM_FRACTION=${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.85}
python -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .wheels/*.whl .official/wheels/*.whl \
  2>&1 | tail -2
export PYTHONPATH=$PWD:/tmp/site
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/card.txt"
run() {  # run NAME SECONDS CMD...
  local name=$1 secs=$2; shift 2
  echo "=== $name (limit ${secs}s): $*"
  local t0=$SECONDS
  timeout "$secs" "$@" 2>&1 | tee "$OUT/$name.log"
  echo "=== $name rc=${PIPESTATUS[0]} in $((SECONDS - t0)) s"
}
case $stage in
  train_step)
    run official ${T_OFFICIAL:-150} python benchmarks/official/train_step.py --repo .official/unified_video_action \
      --batch 32 --json "$OUT/official_train_step.json"
    run ours ${T_OURS:-400} python benchmarks/train_step.py --configs ${CONFIGS:-paper,small} --batch 32 \
      --dtypes bfloat16 --inputs ${INPUTS:-latents,frames} --dispatch ${DISPATCH:-masked} \
      --json "$OUT/train_step.json" ${EXTRA:-}
    ;;
  latency)
    run official ${T_OFFICIAL:-200} python benchmarks/official/policy_latency.py --repo .official/unified_video_action \
      --json "$OUT/official_latency.json"
    run ours ${T_OURS:-330} python benchmarks/policy_latency.py --configs ${CONFIGS:-paper,small} \
      --dtypes ${DTYPES:-bf16,fp32} --breakdown --json "$OUT/policy_latency.json" ${EXTRA:-}
    if [ -n "${VARIANTS:-}" ]; then
      vflags=(--variant "")
      for v in $VARIANTS; do vflags+=(--variant "$v"); done
      run variants ${T_VARIANTS:-120} python benchmarks/policy_latency.py --configs paper --dtypes bf16 --batches 1 \
        --no-streaming --no-video "${vflags[@]}" --json "$OUT/policy_latency_variants.json"
    fi
    if [ -n "${XLA_VARIANT:-}" ]; then  # the paper B=1 rows again under other XLA flags (e.g. CUDA graphs)
      run xla_variant ${T_XLA:-120} env XLA_FLAGS="${XLA_FLAGS:-} $XLA_VARIANT" python benchmarks/policy_latency.py \
        --configs paper --dtypes bf16 --batches 1 --no-streaming --no-video --json "$OUT/policy_latency_xla.json"
    fi
    ;;
  attention)  # our Pallas flash kernels (dropout inside) vs XLA / cuDNN at the paper trunk's shape
    run attention ${T_ATTN:-120} python benchmarks/flash_attention.py --json "$OUT/flash_attention.json" ${EXTRA:-}
    ;;
  *) echo "unknown stage $stage" >&2; exit 2 ;;
esac
# the newest profiler trace (if any was taken with --profile), small enough to come back
t=$(find /tmp/prof* -name 'perfetto_trace.json.gz' -size -15M -printf '%T@ %p\n' 2>/dev/null | sort -n | tail -1 | cut -d' ' -f2)
[ -n "$t" ] && cp "$t" "$OUT/trace_${stage}.json.gz"
true
