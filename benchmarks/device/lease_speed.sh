#!/usr/bin/env bash
# Issue 24 in one GPU lease: every speed target with the official baseline rerun on the same card, in
# priority order, so a lease cut short still returns the most important rows. Start it detached and
# poll (each device call must stay under 10 minutes):
#
#   first call:  setsid nohup bash benchmarks/device/lease_speed.sh >/tmp/l24.log 2>&1 < /dev/null &
#   next calls:  bash benchmarks/device/lease_speed.sh --wait 540    # waits, then returns /tmp/l24 as $OUT/l24.tgz
#   STAGES="env50 latency_b1_cb ..." picks the stages (default: the first lease's list below)
#   after session 24 (the VAE's one-pass GroupNorm as an option, unmeasured on a GPU; conv fusion flags), the next lease:
#   STAGES="official_latency_b1 latency_b1 latency_b1_convfusion env50 eval50_hist eval50_cb b50_gn b50_convfusion official_train train_frames_gn"
#   (env50 / eval50_cb: whole loops as CUDA graphs, retried with the default physics of 2026-12-24, which has no
#   solver while loop left; run 2's try had the Newton loops)
#   after session 25 (run 7; 64 x 64 flash blocks, hash dropout, the pipelined eval loop, floors fixed):
#   STAGES="official_latency_b1 latency_b1 host_b1 official_train train_hash b50_gn eval50_prof b50_convfusion"
#   after session 26's run 8 (the pipelined loop measured; the env chunk's loops as CUDA graphs):
#   STAGES="eval50_loops"
#   after session 26 (runs 8-10; the fused residual-block kernels, CPU-checked only):
#   STAGES="fused_blocks official_latency_b1 eval50_fused official_train train_hash"
#   (session 27 ran fused_blocks official_latency_b1 eval50_fused: runs 11-13 in docs/RESULTS.md; the
#   fused kernels and vae.conv_matmul_rows lose; benchmarks/cudnn_dropout.py probed cuDNN's dropout)
#   after session 27 (trunk.attention=cudnn_dropout; the GPU GroupNorm's two sums as one variadic reduction, whose
#   frames-row profile should show one reduction per norm where run 8's showed two; both CPU-checked only):
#   STAGES="official_train train_cudnn_dropout official_latency_b1 latency_b1"
#   (run 14, session 28: the variadic GroupNorm reduction was 5x slower, reverted; the cuDNN dropout step aborted
#   recording into a CUDA graph, now compiled without cuDNN command buffers), then:
#   STAGES="official_train train_cudnn_dropout official_latency_b1 latency_b1 eval50"
#   (run 15 ran it; eval50 now runs the pipelined loop, benchmarks/eval_speed.py's new default), next:
#   STAGES="official_latency_b1 latency_b1 host_b1 host_b1_streaming host_b1_mm eval50 official_train ours_train"
#   session 29 (cuDNN convolutions inside CUDA graphs; the env chunk's kernels by source):
#   STAGES="env_prof latency_b1 latency_b1_conv official_latency_b1 eval50_s eval50_conv host_b1_streaming host_b1_conv"
#   (run 16 got env_prof, eval50_s, latency_b1_conv and latency_b1 on an H200; small_linalg: env chunk -24 %),
#   next: is the +CONVOLUTION call's ~1.7 ms of host time the one big graph updated for new input buffers
#   (policy_host's same-vs-new inputs), and the eval with small_linalg on an H100:
#   STAGES="host_b1_conv host_b1_streaming eval50_s official_latency_b1 latency_b1 latency_b1_conv eval50_conv"
#   session 32 (no code change since run 16; the eval on an H100 first, 4 warm runs):
#   STAGES="eval50_w4 official_latency_b1 latency_b1 host_b1_conv latency_b1_conv host_b1_streaming eval50_conv"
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
# Needs (carried): .wheels (launch/fetch_device_wheels.sh --no-pygame: with pygame the carry passes 64 MiB),
# .official (benchmarks/official/fetch_official.sh + fetch_wheels.sh).
set -uo pipefail
D=/tmp/l24
if [ "${1:-}" = "--wait" ]; then  # poll: wait up to N s for the run to finish, then return what it has
  secs=${2:-540}
  t0=$SECONDS
  while [ $((SECONDS - t0)) -lt "$secs" ] && [ ! -f "$D/DONE" ]; do sleep 5; done
  cat "$D/progress.txt" 2>/dev/null
  tail -5 /tmp/l24.log 2>/dev/null
  # a device call returns only a few files: everything goes back as one archive (+ the progress)
  if [ -n "${OUT:-}" ]; then
    tar czf "$OUT/l24.tgz" -C "$D" . 2>/dev/null
    cp "$D/progress.txt" "$OUT/" 2>/dev/null
  fi
  exit 0
fi
mkdir -p "$D"
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_MEM_FRACTION=0.85
python -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .wheels/*.whl \
  $(ls .official/wheels/*.whl 2>/dev/null) 2>&1 | tail -2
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
# CUDA graphs for whole loops (XLA command buffers with WHILE / CONDITIONAL): the env's MJX solver loops
# and the diffusion loop then run without a host round trip per iteration
CB="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL --xla_gpu_graph_min_graph_size=1"
CF="--xla_gpu_experimental_enable_conv_fusion=true"  # cuDNN conv fusions (graph-capturable?)
CONV="--xla_gpu_enable_command_buffer=+CONVOLUTION"  # XLA's default command types plus cuDNN convolutions
stage() {
  case $1 in
    official_train) run official_train 150 python benchmarks/official/train_step.py --repo .official/unified_video_action \
      --batch 32 --json "$D/official_train_step.json" ;;
    ours_train) run ours_train 420 python benchmarks/train_step.py --configs paper --batch 32 --dtypes bfloat16 \
      --inputs latents,frames --dispatch masked --variant model.trunk.attention=pallas --profile /tmp/prof_train \
      --json "$D/train_step.json" ;;
    ours_train_rbg) run ours_train_rbg 300 python benchmarks/train_step.py --configs paper --batch 32 --dtypes bfloat16 \
      --inputs latents --dispatch masked --variant model.trunk.attention=pallas,model.trunk.dropout_rng=rbg \
      --profile /tmp/prof_train_rbg --json "$D/train_step_rbg.json" ;;
    official_latency) run official_latency 200 python benchmarks/official/policy_latency.py \
      --repo .official/unified_video_action --batches 1 50 56 --video-iters --json "$D/official_latency.json" ;;
    official_latency_b1) run official_latency_b1 120 python benchmarks/official/policy_latency.py \
      --repo .official/unified_video_action --batches 1 --video-iters --json "$D/official_latency_b1.json" ;;
    eval50) run eval50 260 python benchmarks/eval_speed.py --config paper --episodes 50 --dtypes bf16 --steps 100 \
      --policies streaming,stateless --warm 2 --compilation-cache "$CACHE" --json "$D/eval_speed.json" ;;
    eval50_cb) run eval50_cb 200 env XLA_FLAGS="$CB" python benchmarks/eval_speed.py --config paper --episodes 50 \
      --dtypes bf16 --steps 100 --policies streaming --warm 2 --json "$D/eval_speed_cb.json" ;;
    env50) run env50 90 python benchmarks/env_throughput.py --sizes 50 --steps 30 --gym-steps 0
      run env50_cb 90 env XLA_FLAGS="$CB" python benchmarks/env_throughput.py --sizes 50 --steps 30 --gym-steps 0 ;;
    ours_latency_bf16) run ours_latency_bf16 300 python benchmarks/policy_latency.py --configs paper --dtypes bf16 \
      --batches 1,56 --steps 16,100 --breakdown --no-video --compilation-cache "$CACHE" \
      --json "$D/policy_latency_bf16.json" ;;
    ours_latency_fp32) run ours_latency_fp32 200 python benchmarks/policy_latency.py --configs paper --dtypes fp32 \
      --batches 1 --steps 16,100 --no-video --compilation-cache "$CACHE" --json "$D/policy_latency_fp32.json" ;;
    latency_b1) run latency_b1 150 python benchmarks/policy_latency.py --configs paper --dtypes bf16 --batches 1 \
      --steps 16,100 --no-video --profile /tmp/prof_pol --json "$D/policy_latency_b1.json" ;;
    latency_b1_cb) run latency_b1_cb 150 env XLA_FLAGS="$CB" python benchmarks/policy_latency.py --configs paper \
      --dtypes bf16 --batches 1 --steps 16,100 --no-video --profile /tmp/prof_pol_cb \
      --json "$D/policy_latency_b1_cb.json" ;;
    ours_train_xla) run ours_train_xla 240 python benchmarks/train_step.py --configs paper --batch 32 --dtypes bfloat16 \
      --inputs latents --dispatch masked --variant , --json "$D/train_step_xla.json" ;;
    # issues 23 / 24 (2026-12-23): the MJX Newton solver's limits (iterations, ls_iterations) at the eval batch, per
    # dynamics; 1,1 has no solver while loop left (no host round trip per iteration)
    env_solver)
      ET="python benchmarks/env_throughput.py --sizes 50 --steps 30 --gym-steps 0"
      run env50_q48 90 $ET --dynamics quasistatic --json "$D/env50_q48.json"
      run env50_p48 90 $ET --dynamics pymunk --json "$D/env50_p48.json"
      run env50_p11 90 $ET --dynamics pymunk --solver 1,1 --json "$D/env50_p11.json"
      run env50_p24 90 $ET --dynamics pymunk --solver 2,4 --json "$D/env50_p24.json" ;;
    env_passes)  # one-iteration solves repeated without a loop (pusht_physics.SOLVER passes), and 2 iterations
      ET="python benchmarks/env_throughput.py --sizes 50 --steps 30 --gym-steps 0 --dynamics pymunk"
      run env50_p112 90 $ET --solver 1,1,2 --json "$D/env50_p112.json"
      run env50_p21 90 $ET --solver 2,1 --json "$D/env50_p21.json"
      run env50_p113 90 $ET --solver 1,1,3 --json "$D/env50_p113.json" ;;
    env_p112) run env50_p112 90 python benchmarks/env_throughput.py --sizes 50 --steps 30 --gym-steps 0 --dynamics pymunk \
      --solver 1,1,2 --json "$D/env50_p112.json" ;;
    eval50_p112) run eval50_p112 220 python benchmarks/eval_speed.py --config paper --episodes 50 --dtypes bf16 \
      --steps 100 --policies streaming --warm 2 --dynamics pymunk --solver 1,1,2 --compilation-cache "$CACHE" \
      --json "$D/eval_speed_p112.json" ;;
    # issue 23's throughput bar (>= 1,000x gym-pusht at 16,384 envs), gym-pusht measured in the same run
    env_big_p11) run env_big_p11 300 python benchmarks/env_throughput.py --sizes 256,4096,16384 --steps 30 \
      --gym-steps 300 --dynamics pymunk --solver 1,1 --json "$D/env_big_p11.json" ;;
    env_big_48) run env_big_48 200 python benchmarks/env_throughput.py --sizes 16384 --steps 30 --gym-steps 300 \
      --dynamics quasistatic,pymunk --json "$D/env_big_48.json" ;;
    eval50_p11) run eval50_p11 220 python benchmarks/eval_speed.py --config paper --episodes 50 --dtypes bf16 --steps 100 \
      --policies streaming --warm 2 --dynamics pymunk --solver 1,1 --compilation-cache "$CACHE" \
      --json "$D/eval_speed_p11.json" ;;
    eval50_q48) run eval50_q48 200 python benchmarks/eval_speed.py --config paper --episodes 50 --dtypes bf16 --steps 100 \
      --policies streaming --warm 2 --dynamics quasistatic --compilation-cache "$CACHE" --json "$D/eval_speed_q48.json" ;;
    latency_b50) run latency_b50 260 python benchmarks/policy_latency.py --configs paper --dtypes bf16 --batches 50 \
      --steps 100 --no-video --breakdown --breakdown-batch 50 --profile /tmp/prof_b50 --profile-batch 50 \
      --compilation-cache "$CACHE" --json "$D/policy_latency_b50.json" ;;
    # session 23 (2026-12-24): host-built PRNG keys (no key program per call), AOT streaming programs, and the
    # runner's history on the device; the host-history rows are the before, in the same run
    eval50_hist) run eval50_hist 330 python benchmarks/eval_speed.py --config paper --episodes 50 --dtypes bf16 \
      --steps 100 --policies streaming,stateless --history device,host --warm 2 --compilation-cache "$CACHE" \
      --json "$D/eval_speed_hist.json" ;;
    latency_b1_unroll) run latency_b1_unroll 150 python benchmarks/policy_latency.py --configs paper --dtypes bf16 \
      --batches 1 --steps 16 --no-video --no-streaming --variant model.action_head.sample_unroll=0 \
      --json "$D/policy_latency_b1_unroll.json" ;;
    latency_b1_nocb) run latency_b1_nocb 150 env XLA_FLAGS="--xla_gpu_enable_command_buffer=" python \
      benchmarks/policy_latency.py --configs paper --dtypes bf16 --batches 1 --steps 16,100 --no-video \
      --profile /tmp/prof_pol_nocb --json "$D/policy_latency_b1_nocb.json" ;;
    # the B = 50 policy's parts with XLA's Triton GEMMs for every dot (epilogue fusion of the trunk's GELU?), beside
    # the default in the same run
    b50_triton) B50="python benchmarks/policy_latency.py --configs paper --dtypes bf16 --batches 50 --steps 100 \
      --no-video --no-streaming --breakdown --breakdown-batch 50 --compilation-cache $CACHE"
      run b50_default 200 $B50 --json "$D/policy_b50_default.json"
      run b50_triton 200 env XLA_FLAGS="--xla_gpu_triton_gemm_any=true" $B50 --json "$D/policy_b50_triton.json" ;;
    b50_default) run b50_default 200 python benchmarks/policy_latency.py --configs paper --dtypes bf16 --batches 50 \
      --steps 100 --no-video --no-streaming --breakdown --breakdown-batch 50 --compilation-cache "$CACHE" \
      --json "$D/policy_b50_default.json" ;;
    # session 24 (2026-12-24): at B = 1 the VAE's 54 cuDNN convolutions run outside the command buffers and the
    # host's launches pace the GPU (run 6's trace); XLA's cuDNN conv fusions may be graph-capturable
    latency_b1_convfusion) run latency_b1_convfusion 150 env XLA_FLAGS="$CF" \
      python benchmarks/policy_latency.py --configs paper --dtypes bf16 --batches 1 --steps 16,100 --no-video \
      --profile /tmp/prof_pol_cf --json "$D/policy_latency_b1_convfusion.json" ;;
    b50_convfusion) run b50_convfusion 200 env XLA_FLAGS="$CF" \
      python benchmarks/policy_latency.py --configs paper --dtypes bf16 --batches 50 --steps 100 --no-video \
      --no-streaming --breakdown --breakdown-batch 50 --json "$D/policy_b50_convfusion.json" ;;
    # the VAE's GroupNorm statistics in one pass (model.vae.norm_one_pass) beside the default, same run: the B = 50
    # policy's parts and the train step from frames (the VAE is 102 ms of its 306)
    b50_gn) run b50_gn 260 python benchmarks/policy_latency.py --configs paper --dtypes bf16 --batches 50 --steps 100 \
      --no-video --no-streaming --breakdown --breakdown-batch 50 --compilation-cache "$CACHE" \
      --variant , --variant model.vae.norm_one_pass=True --json "$D/policy_b50_gn.json" ;;
    train_frames_gn) run train_frames_gn 420 python benchmarks/train_step.py --configs paper --batch 32 \
      --dtypes bfloat16 --inputs frames --dispatch masked --variant model.trunk.attention=pallas \
      --variant model.trunk.attention=pallas,model.vae.norm_one_pass=True --json "$D/train_step_frames_gn.json" ;;
    # session 25 (2026-12-24): our flash kernels (29 % of the latent train step, ~160 TFLOP/s) at other block
    # sizes / Triton warps / pipeline stages, at the trunk's training shape
    flash_sweep) run flash_sweep 300 python benchmarks/flash_attention.py --batch 32 --seq 1024 --heads 12 --dim 64 \
      --sweep grid --json "$D/flash_sweep.json" ;;
    # the B = 1 call's wall time beyond the GPU's work: the program with new vs the same device inputs
    # (command buffers re-recorded when their buffers move?), dispatch, host copies; default and conv fusion
    host_b1) run host_b1 150 python benchmarks/policy_host.py --config paper --dtype bf16 --batch 1 --steps 16 \
      --json "$D/policy_host_b1.json"
      run host_b1_cf 150 env XLA_FLAGS="$CF" python benchmarks/policy_host.py --config paper --dtype bf16 --batch 1 \
      --steps 16 --json "$D/policy_host_b1_cf.json" ;;
    # session 25: the counter-hash dropout masks (model.trunk.dropout_rng=hash) and the one-pass VAE GroupNorm
    # beside the Pallas default (now 64 x 64 flash blocks), from the latent cache and from frames
    train_hash) run train_hash 700 python benchmarks/train_step.py --configs paper --batch 32 --dtypes bfloat16 \
      --inputs latents,frames --dispatch masked --variant model.trunk.attention=pallas \
      --variant model.trunk.attention=pallas,model.trunk.dropout_rng=hash,model.vae.norm_one_pass=True \
      --profile /tmp/prof_train_hash --json "$D/train_step_hash.json" ;;
    # the 50-episode eval, pipelined (RunnerConfig.pipelined: no host sync inside the loop, session 25) beside the
    # synchronous device-history loop, and the pipelined row's device timeline (one more warm run traced)
    eval50_prof) run eval50_prof 300 python benchmarks/eval_speed.py --config paper --episodes 50 --dtypes bf16 \
      --steps 100 --policies streaming --history pipelined,device --warm 2 --compilation-cache "$CACHE" \
      --profile /tmp/prof_eval \
      --json "$D/eval_speed_prof.json"
      T=$(find /tmp/prof_eval -name perfetto_trace.json.gz | head -1)
      [ -n "$T" ] && run eval50_timeline 200 python benchmarks/kernel_profile.py "$T" --timeline 0 --idle-us 1e12 \
        --min-gap-ms 0.5 ;;
    # session 26 (run 8's trace: the pipelined host still waits inside each env chunk, whose step and
    # sub-step loops XLA drives from the host): the chunk compiled with the loops inside CUDA graphs
    # (MJXBackend(graph_loops=True)), and the VAE's one-pass GroupNorm, in the pipelined eval
    eval50_loops) run eval50_loops 420 python benchmarks/eval_speed.py --config paper --episodes 50 --dtypes bf16 \
      --steps 100 --policies streaming --history pipelined --env-loops host,graph --variant , \
      --variant model.vae.norm_one_pass=True --warm 2 --compilation-cache "$CACHE" --json "$D/eval_speed_loops.json" ;;
    # session 26: the head's residual blocks as two Pallas kernels each (action_head.fused_blocks): XLA ran
    # six ~2 us kernels per block per sampling step at B = 1 (run 8's trace); the kernels alone at the B = 1 and
    # B = 50 row counts over a launch-setting grid, then the policy (B = 1, 16 / 100 steps) and the eval with them
    fused_blocks) run fused_sweep 200 python benchmarks/fused_resblock.py --rows 16,800 --json "$D/fused_resblock.json"
      run latency_b1_fused 200 python benchmarks/policy_latency.py --configs paper --dtypes bf16 --batches 1 \
        --steps 16,100 --no-video --variant , --variant model.action_head.fused_blocks=True \
        --json "$D/policy_latency_b1_fused.json" ;;
    eval50_fused) run eval50_fused 300 python benchmarks/eval_speed.py --config paper --episodes 50 --dtypes bf16 \
      --steps 100 --policies streaming --history pipelined --variant , --variant model.action_head.fused_blocks=True \
      --warm 2 --compilation-cache "$CACHE" --json "$D/eval_speed_fused.json" ;;
    # session 27: cuDNN's flash attention with its own dropout (trunk.attention=cudnn_dropout, a static seed per
    # layer; probed by benchmarks/cudnn_dropout.py on an H200: 1.16x our Pallas per layer) beside Pallas, hash masks
    # in both, from the latent cache and from frames; then the probe again on this card
    train_cudnn_dropout) run train_cudnn_dropout 600 python benchmarks/train_step.py --configs paper --batch 32 \
      --dtypes bfloat16 --inputs latents,frames --dispatch masked \
      --variant model.trunk.attention=pallas,model.trunk.dropout_rng=hash \
      --variant model.trunk.attention=cudnn_dropout,model.trunk.dropout_rng=hash \
      --profile /tmp/prof_train_cd --json "$D/train_step_cudnn_dropout.json" ;;
    cudnn_probe) run cudnn_dropout_probe 120 python benchmarks/cudnn_dropout.py --json "$D/cudnn_dropout.json" ;;
    # session 28: does the streaming B = 1 call pay for its cached moments being new buffers each call
    # (command buffers re-recorded)? Its program with new / new-moments-only / the same inputs
    host_b1_streaming) run host_b1_streaming 150 python benchmarks/policy_host.py --config paper --dtype bf16 \
      --batch 1 --steps 16 --streaming --json "$D/policy_host_b1_streaming.json" ;;
    # the VAE's small convolutions as matmuls shortened the B = 1 device span but lengthened the call (run 12):
    # is that the bigger CUDA graphs being re-recorded for new input buffers? Same vs new inputs with them
    host_b1_mm) for rows in 4096 16384; do
        run host_b1_mm$rows 150 python benchmarks/policy_host.py --config paper --dtype bf16 --batch 1 --steps 16 \
          --set model.vae.conv_matmul_rows=$rows --json "$D/policy_host_b1_mm$rows.json"
      done ;;
    # session 29: the env chunk's kernels per physics sub-step, each mapped to the MJX / PushT source that made it
    env_prof) run env_prof 200 python benchmarks/env_profile.py --envs 50 --chunks 3 --json "$D/env_profile.json" \
      --hlo "$D/env_chunk_hlo.txt" ;;
    # session 29: cuDNN convolutions as CUDA-graph commands (XLA's CONVOLUTION command type, not in the default
    # list; "+" adds it to the defaults). The B = 1 VAE runs its convolutions as separate launches with host gaps
    # between small graphs (run 15's trace): B = 1 with the trace, the streaming pipelined eval, and its baseline
    latency_b1_conv) run latency_b1_conv 150 env XLA_FLAGS="$CONV" python benchmarks/policy_latency.py \
      --configs paper --dtypes bf16 --batches 1 --steps 16,100 --no-video --profile /tmp/prof_pol_conv \
      --json "$D/policy_latency_b1_conv.json" ;;
    eval50_s) run eval50_s 200 python benchmarks/eval_speed.py --config paper --episodes 50 --dtypes bf16 \
      --steps 100 --policies streaming --warm 2 --compilation-cache "$CACHE" --json "$D/eval_speed_s.json" ;;
    # session 32: the same with 4 warm runs (the spread of the warm time around the 5 s bar)
    eval50_w4) run eval50_w4 220 python benchmarks/eval_speed.py --config paper --episodes 50 --dtypes bf16 \
      --steps 100 --policies streaming --warm 4 --compilation-cache "$CACHE" --json "$D/eval_speed_w4.json" ;;
    eval50_conv) run eval50_conv 200 env XLA_FLAGS="$CONV" python benchmarks/eval_speed.py --config paper \
      --episodes 50 --dtypes bf16 --steps 100 --policies streaming --warm 2 --compilation-cache "$CACHE" \
      --json "$D/eval_speed_conv.json" ;;
    host_b1_conv) run host_b1_conv 150 env XLA_FLAGS="$CONV" python benchmarks/policy_host.py --config paper \
      --dtype bf16 --batch 1 --steps 16 --json "$D/policy_host_b1_conv.json" ;;
    train_conv) run train_conv 420 env XLA_FLAGS="$CONV" python benchmarks/train_step.py --configs paper --batch 32 \
      --dtypes bfloat16 --inputs frames --dispatch masked --variant model.trunk.attention=pallas,model.trunk.dropout_rng=hash \
      --json "$D/train_step_conv.json" ;;
    hlo_b50) run hlo_b50 150 python benchmarks/policy_hlo.py --config paper --dtype bf16 --batch 50 --steps 100 \
      --out "$D/policy_hlo_b50.txt" ;;
    *) echo "unknown stage $1" >>"$D/progress.txt" ;;
  esac
}
# the first lease's order (2026-12-22); STAGES picks others
for s in ${STAGES:-official_train ours_train official_latency eval50 ours_latency_bf16 ours_latency_fp32 ours_train_xla}; do
  stage "$s"
done
for d in /tmp/prof_*; do  # one trace per profile dir (the first row's), small enough to come back
  t=$(find "$d" -name 'perfetto_trace.json.gz' -size -15M 2>/dev/null | head -1)
  [ -n "$t" ] && cp "$t" "$D/trace_${d#/tmp/prof_}.json.gz"
done
touch "$D/DONE"
