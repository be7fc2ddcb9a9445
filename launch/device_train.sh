#!/usr/bin/env bash
# One GPU call of a resumable one-GPU training run (issue 8) on a fresh device machine:
#   1. install the carried wheels (.wheels from launch/fetch_device_wheels.sh);
#   2. regenerate the PushT dataset (deterministic: same seed, same episodes; ~70 s for 2,000 on an H100);
#   3. unpack the run carried in .run_in/ (parts written by an earlier call, see launch/ckpt_parts.py);
#   4. train the VAE, then UVA, each until done or until the call's time budget is spent
#      (train.time_limit_s: save and stop; the next call resumes exactly);
#   5. pack the run (newest checkpoint of each stage, metrics) into $OUT as <= 4 parts of 15 MiB
#      (a call brings back 64 MiB at most: params + EMA + Adam of the model must fit, ~3.5 M params).
# Then, here: copy the returned parts into .run_in/ (gitignored) and call again until both stages end.
#
#   device: BUDGET_S=480 bash launch/device_train.sh       (carry: .wheels .run_in)
# Env: EPISODES (2000), GEN_BATCH (1000), DATA / RUN (/tmp/data/TASK, /tmp/run), SKIP_INSTALL, UVA_CONFIG (configs/uva_pusht.py:small), VAE_CONFIG (configs/vae_pusht.py:small),
#      VAE_STEPS (20000), UVA_STEPS (30000), TASK (pusht), EXTRA (more --config.x=y for uva-train),
#      VAE_BUDGET_S (one-call runs: VAE seconds, then UVA on what it reached), EVAL_EPISODES (0: none;
#      N: uva-eval policy on N MJX seeds from 100000 here, into $OUT/eval), EVAL_RESERVE_S (seconds
#      kept for it), PACK (resume | serving: EMA params + meta only).
set -euo pipefail
OUT=${OUT:-/tmp/out}
mkdir -p "$OUT"
t0=$SECONDS
BUDGET_S=${BUDGET_S:-480}
export PYTHONUNBUFFERED=1
if [ -z "${SKIP_INSTALL:-}" ]; then
  python -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .wheels/*.whl 2>&1 | tail -1 || true
  export PYTHONPATH=$PWD:/tmp/site
fi
{ nvidia-smi --query-gpu=name --format=csv,noheader || true; } | tee -a "$OUT/log.txt"  # (files back: 8 at most)
DATA=${DATA:-/tmp/data/${TASK:-pusht}}
RUN=${RUN:-/tmp/run}
if [ ! -f "$DATA/metadata.json" ]; then
  python -m data_pipelines.generate --task "${TASK:-pusht}" --episodes "${EPISODES:-2000}" --batch "${GEN_BATCH:-1000}" \
    --seed 0 --out "$DATA" 2>&1 | tail -3
fi
if [ -f .run_in/run.tar.sha256 ] && [ ! -d "$RUN" ]; then
  python launch/ckpt_parts.py unpack .run_in "$RUN"
fi
mkdir -p "$RUN"
left() { echo $(( BUDGET_S - (SECONDS - t0) )); }
vae_done() { python - "$RUN/vae" "${VAE_STEPS:-20000}" "${VAE_BUDGET_S:-}" <<'PY'
import sys, json, os
fn = os.path.join(sys.argv[1], "latent_stats.json")
# with VAE_BUDGET_S (one-call runs) the VAE counts as done once it has trained for its budget
print(int(os.path.exists(fn) and (bool(sys.argv[3]) or json.load(open(fn))["step"] >= int(sys.argv[2]))))
PY
}
if [ "$(vae_done)" != 1 ] && [ "$(left)" -gt 60 ]; then
  vae_limit=$(( $(left) - 40 ))
  if [ -n "${VAE_BUDGET_S:-}" ] && [ "$VAE_BUDGET_S" -lt "$vae_limit" ]; then vae_limit=$VAE_BUDGET_S; fi
  python -m uva_jax.cli.train_vae --config "${VAE_CONFIG:-configs/vae_pusht.py:small}" --data "$DATA" \
    --workdir "$RUN/vae" --config.train.steps="${VAE_STEPS:-20000}" --config.train.time_limit_s="$vae_limit" \
    --config.train.progress=False 2>&1 | tail -5 | tee -a "$OUT/log.txt"
fi
if [ "$(vae_done)" = 1 ] && [ "$(left)" -gt 120 ]; then
  python -m uva_jax.cli.train --config "${UVA_CONFIG:-configs/uva_pusht.py:small}" --workdir "$RUN/uva" \
    --config.data.path="$DATA" --config.train.vae_checkpoint="$RUN/vae" \
    --config.train.num_steps="${UVA_STEPS:-30000}" --config.train.time_limit_s="$(( $(left) - 60 - ${EVAL_RESERVE_S:-0} ))" \
    --config.train.progress=False ${EXTRA:-} 2>&1 | tail -8 | tee -a "$OUT/log.txt"
fi
if [ "${EVAL_EPISODES:-0}" -gt 0 ] && [ -d "$RUN/uva/checkpoints" ]; then  # MJX policy eval on this GPU
  timeout "$(( $(left) - 25 ))" python -m uva_jax.cli.eval policy --checkpoint "$RUN/uva/checkpoints" \
    --episodes "$EVAL_EPISODES" --videos 1 --no-progress --out "$OUT/eval" 2>&1 | tail -4 | tee -a "$OUT/log.txt" || true
fi
# files back: 64 MiB in all. PACK=serving drops the train state (EMA params + meta only: evaluation)
python launch/ckpt_parts.py pack "$RUN" "$OUT" --latest-only --part-mib 15.9 --max-parts 4 \
  $([ "${PACK:-resume}" = serving ] && echo --serving-only)
echo "device_train: $(( SECONDS - t0 )) s this call" | tee -a "$OUT/log.txt"
