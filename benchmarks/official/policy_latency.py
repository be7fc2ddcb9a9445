"""Latency of the OFFICIAL PyTorch UVA policy (PushT stage-2 config, random weights).

    python benchmarks/official/policy_latency.py --repo .official/unified_video_action [--batches 1 56]
        [--act-steps 16 100] [--reps 10] [--video-iters 1 8] [--device cuda] [--json OUT.json]
    python benchmarks/official/policy_latency.py --repo .official/unified_video_action --device cpu --tiny

(a) `policy.predict_action(obs)` under torch.no_grad in eval mode, as the PushT env runner calls it
    (obs: image (B,16,3,96,96) in [0,1], agent_pos (B,16,2)): resize 96->256, VAE-encode 4 frames, one MAR
    encoder+decoder pass in policy mode, action DDPM with N respaced steps (100 in the config; 16 swaps in
    create_diffusion("16"), the same call DiffActLoss.__init__ makes), unnormalise.
(b) video generation: the same preamble, then `model.sample_tokens(task_mode="full_dynamic_model",
    num_iter=k)` as eval/eval.py:test_video_fvd calls it (video DDPM 100 steps over the masked tokens; in this
    mode the action head also samples every iteration) and the VAE decode of the 4 predicted frames.
Each call is timed on the host between two device syncs. Phase times are CUDA-event sums (no extra syncs).
"""

from __future__ import annotations

import argparse
import contextlib
import time

import _common as C
import torch


def parse():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repo", default=".official/unified_video_action")
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--batches", type=int, nargs="+", default=None, help="default 1 56 (tiny: 1 2)")
    ap.add_argument("--act-steps", type=int, nargs="+", default=[16, 100])
    ap.add_argument("--reps", type=int, default=None, help="timed calls per setting (default 10, tiny: 2)")
    ap.add_argument("--warmup", type=int, default=None, help="untimed calls per setting (default 2, tiny: 1)")
    ap.add_argument("--video-iters", type=int, nargs="*", default=None, help="num_iter values (default 1 8, tiny: 1 2)")
    ap.add_argument("--video-batch", type=int, default=1)
    ap.add_argument("--video-reps", type=int, default=None, help="default 3 (tiny: 1)")
    ap.add_argument("--video-mode", default="full_dynamic_model", help="task_mode for sample_tokens")
    ap.add_argument("--precision", choices=["fp32", "bf16", "fp16"], default="fp32", help="autocast (eval_sim: fp32)")
    ap.add_argument("--tf32", action="store_true", help="allow TF32 matmuls (official code leaves the default)")
    ap.add_argument("--tiny", action="store_true", help="small model for CPU smoke tests (not the paper config)")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    a.batches = a.batches or ([1, 2] if a.tiny else [1, 56])
    a.reps = a.reps or (2 if a.tiny else 10)
    a.warmup = a.warmup if a.warmup is not None else (1 if a.tiny else 2)
    a.video_reps = a.video_reps or (1 if a.tiny else 3)
    if a.video_iters is None:
        a.video_iters = [1, 2] if a.tiny else [1, 8]
    return a


def main():
    a = parse()
    if a.tf32:
        torch.backends.cuda.matmul.allow_tf32 = True
    mods = C.setup_official(a.repo, a.device)
    cfg = C.load_cfg(a.repo)
    C.seed_all(cfg.training.seed)
    dev = torch.device(a.device)
    du = mods["data_utils"]
    arp = cfg.model.policy.autoregressive_model_params

    t0 = time.perf_counter()
    policy = C.build_policy(mods, cfg, tiny=a.tiny)
    counts = C.param_counts(policy)
    policy.to(dev).eval()
    build_s = time.perf_counter() - t0
    amp = {"fp16": torch.float16, "bf16": torch.bfloat16}.get(a.precision)
    ctx = (lambda: torch.autocast(dev.type, dtype=amp)) if amp is not None else contextlib.nullcontext

    clock = C.Clock(str(dev))
    phases = C.Phases(clock)
    phases.wrap(mods["policy"], "extract_latent_autoregressive", "vae_encode")  # used by predict_action
    phases.wrap(du, "extract_latent_autoregressive", "vae_encode")  # used by the video glue below
    phases.wrap(policy.model, "forward_mae_encoder", "mar_encoder")
    phases.wrap(policy.model, "forward_mae_decoder", "mar_decoder")
    phases.wrap(policy.model.diffactloss, "sample", "action_ddpm")
    phases.wrap(policy.model.diffloss, "sample", "video_ddpm")
    phases.wrap(du, "decode_from_sample_autoregressive", "vae_decode")

    n_obs = cfg.task.env_runner.n_obs_steps  # 16
    bmax = max(a.batches + [a.video_batch])
    g = torch.Generator(device="cpu").manual_seed(0)
    img = torch.rand(bmax, n_obs, 3, 96, 96, generator=g).to(dev)
    pos = (torch.rand(bmax, n_obs, 2, generator=g) * 512).to(dev)

    def obs(B):  # fresh dict each call: predict_action resizes / normalises entries in place
        return {"image": img[:B].clone(), "agent_pos": pos[:B].clone()}

    def predict(B):
        return policy.predict_action(obs(B))

    def video(B, num_iter):
        """predict_action's preamble + test_video_fvd's sample_tokens + VAE decode (no FVD / I3D)."""
        o = du.resize_image_eval(policy.task_name, obs(B))
        batch = du.normalize_obs(policy.normalizer, policy.normalizer_type, {"obs": o})
        c, proprio, _ = du.process_data(batch, task_name=policy.task_name, eval=True, **policy.kwargs)
        c, _ = du.extract_latent_autoregressive(policy.vae_model, c)
        z, _act = policy.model.sample_tokens(
            bsz=B,
            cond=c,
            text_latents=None,
            num_iter=num_iter,
            cfg=arp.cfg,
            cfg_schedule=arp.cfg_schedule,
            temperature=arp.temperature,
            history_nactions=None,
            nactions=None,
            proprioception_input=proprio,
            task_mode=a.video_mode,
        )
        pred = du.decode_from_sample_autoregressive(policy.vae_model, z / 0.2325)
        return pred.clamp(-1, 1)

    def bench(fn, warmup, reps):
        with torch.no_grad(), ctx():
            for _ in range(warmup):
                fn()
            clock.sync()
            phases.collect()
            ts, ph = [], []
            for _ in range(reps):
                clock.sync()
                t = time.perf_counter()
                fn()
                clock.sync()
                ts.append((time.perf_counter() - t) * 1e3)
                ph.append(phases.collect())
        names = sorted({k for p in ph for k in p})
        return C.stats(ts), {k: C.stats([p.get(k, 0.0) for p in ph])["median"] for k in names}

    print(f"device: {C.env_info(str(dev))['device']}  torch {torch.__version__}  precision={a.precision}")
    results = []
    for steps in a.act_steps:
        C.set_action_steps(mods, policy, steps)
        for B in a.batches:
            st, ph = bench(lambda B=B: predict(B), a.warmup, a.reps)
            results.append({"what": "predict_action", "batch": B, "act_steps": steps, "ms": st, "phase_ms_median": ph})
            print(f"  predict_action B={B:<3d} act_steps={steps:<3d} median {st['median']:.1f} ms  p90 {st['p90']:.1f}")
    C.set_action_steps(mods, policy, int(arp.act_diff_testing_steps))  # back to the config's 100
    for it in a.video_iters:
        B = a.video_batch
        st, ph = bench(lambda B=B, it=it: video(B, it), 0 if a.tiny else 1, a.video_reps)
        results.append(
            {
                "what": "video_generation",
                "batch": B,
                "num_iter": it,
                "video_steps": int(arp.num_sampling_steps),
                "act_steps": int(arp.act_diff_testing_steps),
                "mode": a.video_mode,
                "ms": st,
                "phase_ms_median": ph,
            }
        )
        print(f"  video B={B} num_iter={it} median {st['median']:.1f} ms")

    rows = []
    for r in results:
        setting = f"B={r['batch']} act_steps={r['act_steps']}" + (
            f" num_iter={r['num_iter']}" if r["what"] == "video_generation" else ""
        )
        ph = r["phase_ms_median"]
        rows.append(
            (
                r["what"],
                setting,
                f"{r['ms']['median']:.1f}",
                f"{r['ms']['p90']:.1f}",
                f"{ph.get('vae_encode', 0):.1f}",
                f"{ph.get('mar_encoder', 0) + ph.get('mar_decoder', 0):.1f}",
                f"{ph.get('action_ddpm', 0):.1f}",
                f"{ph.get('video_ddpm', 0) + ph.get('vae_decode', 0):.1f}",
            )
        )
    info = C.env_info(str(dev))
    print(f"\nofficial commit {C.official_commit(a.repo)}  timm {info['timm']}  stubs: {info['stubbed_modules']}")
    print(
        f"config: {'tiny (CPU smoke test)' if a.tiny else 'PushT stage 2'}; trainable params "
        f"{counts['trainable (policy.model)']:,}; build {build_s:.1f} s; reps {a.reps} (video {a.video_reps})"
    )
    C.print_table(
        rows,
        ("what", "setting", "median ms", "p90 ms", "vae enc", "mar enc+dec", "act ddpm", "video ddpm+dec"),
    )
    C.write_json(
        a.json,
        {
            "benchmark": "official_uva_policy_latency",
            "official_commit": C.official_commit(a.repo),
            "env": info,
            "args": vars(a),
            "params": counts,
            "build_s": build_s,
            "results": results,
        },
    )


if __name__ == "__main__":
    main()
