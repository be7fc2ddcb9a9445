#!/usr/bin/env bash
# Issue 24 in one GPU lease: every speed target with the official baseline rerun on the same card, in
# priority order, so a lease cut short still returns the most important rows. Start it detached and
# poll (each device call must stay under 10 minutes):
#
#   first call:  setsid nohup bash benchmarks/device/lease_speed.sh >/tmp/l24.log 2>&1 < /dev/null &
#   next calls:  bash benchmarks/device/lease_speed.sh --wait 540    # waits, then copies /tmp/l24 to $OUT
#
# Stages (logs, JSON rows and a progress line each under /tmp/l24):
#   1. train step: official PyTorch fp16 step (B=32), then ours `paper` with the Pallas flash attention
#      (dropout inside: the official semantics) from the latent cache and from frames, a profile of 2 steps;
#   2. official predict_action at B = 1, 50, 56 (16 and 100 action steps; fp32 as eval_sim.py runs it);
#   3. the 50-episode MJX evaluation with the paper policy in the loop (bf16, 100 action steps),
#      streaming and stateless;
#   4. our policy latency, bf16 (B = 1, 56; streaming; per-part breakdown with roofline floors);
#   5. our policy latency, fp32 at B = 1 (the official precision);
#   6. if time is left: our default XLA attention step from the latent cache (the pre-change row).
# Needs (carried): .wheels (launch/fetch_device_wheels.sh), .official (benchmarks/official/fetch_official.sh
# + fetch_wheels.sh).
set -uo pipefail
D=/tmp/l24
if [ "${1:-}" = "--wait" ]; then  # poll: wait up to N s for the run to finish, then return what it has
  secs=${2:-540}
  t0=$SECONDS
  while [ $((SECONDS - t0)) -lt "$secs" ] && [ ! -f "$D/DONE" ]; do sleep 5; done
  cat "$D/progress.txt" 2>/dev/null
  tail -5 /tmp/l24.log 2>/dev/null
  [ -n "${OUT:-}" ] && cp -r "$D"/. "$OUT"/ 2>/dev/null
  exit 0
fi
mkdir -p "$D"
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_MEM_FRACTION=0.85
python -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .wheels/*.whl .official/wheels/*.whl \
  2>&1 | tail -2
export PYTHONPATH=$PWD:/tmp/site
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$D/card.txt"
T0=$SECONDS
run() {  # run NAME SECONDS CMD...
  local name=$1 secs=$2; shift 2
  echo "$(date -u +%T) +$((SECONDS - T0))s start $name" >>"$D/progress.txt"
  local t0=$SECONDS
  timeout "$secs" "$@" >"$D/$name.log" 2>&1
  local rc=$?
  echo "$(date -u +%T) +$((SECONDS - T0))s done $name rc=$rc in $((SECONDS - t0)) s" >>"$D/progress.txt"
}
CACHE=/tmp/jcache
run official_train 150 python benchmarks/official/train_step.py --repo .official/unified_video_action --batch 32 \
  --json "$D/official_train_step.json"
run ours_train 420 python benchmarks/train_step.py --configs paper --batch 32 --dtypes bfloat16 --inputs latents,frames \
  --dispatch masked --variant model.trunk.attention=pallas --profile /tmp/prof_train --json "$D/train_step.json"
run official_latency 200 python benchmarks/official/policy_latency.py --repo .official/unified_video_action \
  --batches 1 50 56 --video-iters --json "$D/official_latency.json"
run eval50 260 python benchmarks/eval_speed.py --config paper --episodes 50 --dtypes bf16 --steps 100 \
  --policies streaming,stateless --warm 2 --compilation-cache "$CACHE" --json "$D/eval_speed.json"
run ours_latency_bf16 300 python benchmarks/policy_latency.py --configs paper --dtypes bf16 --batches 1,56 \
  --steps 16,100 --breakdown --no-video --compilation-cache "$CACHE" --json "$D/policy_latency_bf16.json"
run ours_latency_fp32 200 python benchmarks/policy_latency.py --configs paper --dtypes fp32 --batches 1 \
  --steps 16,100 --no-video --compilation-cache "$CACHE" --json "$D/policy_latency_fp32.json"
run ours_train_xla 240 python benchmarks/train_step.py --configs paper --batch 32 --dtypes bfloat16 --inputs latents \
  --dispatch masked --variant , --json "$D/train_step_xla.json"
t=$(find /tmp/prof_train -name 'perfetto_trace.json.gz' -size -15M 2>/dev/null | head -1)
[ -n "$t" ] && cp "$t" "$D/trace_train.json.gz"
touch "$D/DONE"
