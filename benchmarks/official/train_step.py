"""Time the OFFICIAL PyTorch UVA training step (PushT stage-2 config, random weights).

    python benchmarks/official/train_step.py --repo .official/unified_video_action [--batch 32] [--steps 20]
        [--device cuda] [--precision fp16] [--mode mixed] [--json OUT.json]
    python benchmarks/official/train_step.py --repo .official/unified_video_action --device cpu --tiny

One step is what TrainUnifiedVideoActionWorkspace.run does per batch once the batch is on the device:
resize_image (all 32 frames 96->256), policy(batch) = compute_loss (normalise, VAE-encode 8 frames, one
random task mode, MAR encoder/decoder, diffusion losses) under accelerate's mixed_precision autocast,
accelerator.backward (GradScaler for fp16), optimizer.step (AdamW from policy.get_optimizer) + zero_grad +
lr_scheduler.step, EMA update, loss.item(). Data loading / host->device copies are not included.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import math
import time

import _common as C
import torch

PHASES = ["resize", "forward", "backward", "optimizer", "ema"]


def parse():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repo", default=".official/unified_video_action")
    ap.add_argument("--batch", type=int, default=None, help="default 32 (tiny: 2)")
    ap.add_argument("--steps", type=int, default=None, help="timed steps (default 20, tiny: 3)")
    ap.add_argument("--warmup", type=int, default=None, help="untimed steps first (default 3, tiny: 1)")
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--precision", choices=["fp16", "bf16", "fp32"], default=None, help="default fp16 (cpu: fp32)")
    ap.add_argument(
        "--impl",
        choices=["auto", "accelerate", "manual"],
        default="auto",
        help="accelerate.Accelerator(mixed_precision=...) as the official workspace, or the same by hand "
        "(torch.autocast + torch.amp.GradScaler); auto = accelerate if importable",
    )
    ap.add_argument(
        "--mode",
        default="mixed",
        help="'mixed' = official random.choice over the 5 task modes each step; or one of "
        + ", ".join(C.OFFICIAL_MODES),
    )
    ap.add_argument("--no-ema", action="store_true", help="skip the EMA update (official: use_ema=True)")
    ap.add_argument("--tf32", action="store_true", help="allow TF32 matmuls (official code leaves the default)")
    ap.add_argument("--tiny", action="store_true", help="small model for CPU smoke tests (not the paper config)")
    ap.add_argument("--build-only", action="store_true", help="construct the policy, print parameter counts, exit")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    a.batch = a.batch or (2 if a.tiny else 32)
    a.steps = a.steps or (3 if a.tiny else 20)
    a.warmup = a.warmup if a.warmup is not None else (1 if a.tiny else 3)
    a.precision = a.precision or ("fp32" if a.device == "cpu" else "fp16")
    return a


def cosine_with_warmup(optimizer, num_warmup_steps, num_training_steps, num_cycles=0.5):
    """diffusers.optimization.get_cosine_schedule_with_warmup (what the official get_scheduler('cosine') returns)."""

    def lr_lambda(step):
        if step < num_warmup_steps:
            return float(step) / float(max(1, num_warmup_steps))
        progress = float(step - num_warmup_steps) / float(max(1, num_training_steps - num_warmup_steps))
        return max(0.0, 0.5 * (1.0 + math.cos(math.pi * float(num_cycles) * 2.0 * progress)))

    return torch.optim.lr_scheduler.LambdaLR(optimizer, lr_lambda, -1)


def main():
    a = parse()
    if a.tf32:
        torch.backends.cuda.matmul.allow_tf32 = True
    mods = C.setup_official(a.repo, a.device)
    cfg = C.load_cfg(a.repo)
    C.seed_all(cfg.training.seed)
    dev = torch.device(a.device)

    t0 = time.perf_counter()
    policy = C.build_policy(mods, cfg, tiny=a.tiny)
    if a.mode != "mixed":
        assert a.mode in C.OFFICIAL_MODES, a.mode
        policy.task_modes = [a.mode]
    counts = C.param_counts(policy)
    if a.build_only:
        C.print_table([(k, f"{v:,}") for k, v in counts.items()], ("parameters", "count"))
        C.write_json(a.json, {"params": counts, "build_s": time.perf_counter() - t0, "env": C.env_info("cpu")})
        return
    ema_model = None if a.no_ema else copy.deepcopy(policy)
    optimizer = policy.get_optimizer(**cfg.model.policy.optimizer)
    lr_scheduler = cosine_with_warmup(optimizer, cfg.training.lr_warmup_steps, 10**7)
    build_s = time.perf_counter() - t0

    impl = a.impl
    if impl == "auto":
        try:
            import accelerate  # noqa: F401

            impl = "accelerate"
        except ImportError:
            impl = "manual"
    amp_dtype = {"fp16": torch.float16, "bf16": torch.bfloat16, "fp32": None}[a.precision]
    if impl == "accelerate":
        from accelerate import Accelerator

        accelerator = Accelerator(mixed_precision="no" if amp_dtype is None else a.precision, cpu=a.device == "cpu")
        policy, optimizer, lr_scheduler = accelerator.prepare(policy, optimizer, lr_scheduler)
        model_fwd = policy  # forward is autocast-wrapped by prepare()
        backward = accelerator.backward
        unwrap = accelerator.unwrap_model
        dev = accelerator.device
        grad_scaler = accelerator.scaler is not None
    else:
        policy.to(dev)
        scaler = torch.amp.GradScaler(dev.type, enabled=a.precision == "fp16")
        grad_scaler = scaler.is_enabled()
        autocast = (
            (lambda: torch.autocast(dev.type, dtype=amp_dtype)) if amp_dtype is not None else contextlib.nullcontext
        )

        def model_fwd(batch):
            with autocast():
                return policy(batch)

        backward = lambda loss: scaler.scale(loss).backward()
        unwrap = lambda m: m
        _opt = optimizer

        class _Opt:  # what accelerate's AcceleratedOptimizer.step does with a scaler
            def step(self):
                scaler.step(_opt)
                scaler.update()

            def zero_grad(self):
                _opt.zero_grad()

        optimizer = _Opt()
    ema = None
    if ema_model is not None:
        ema_model.to(dev)
        ema_kw = {k: v for k, v in cfg.ema.items() if k != "_target_"}
        ema = mods["ema"].EMAModel(model=ema_model, **ema_kw)
    policy.train()

    clock = C.Clock(str(dev))
    phases = C.Phases(clock)
    phases.wrap(mods["policy"], "get_vae_latent", "vae_encode")  # the 2 VAE encodes inside compute_loss
    modes_seen = []
    unwrap(policy).model.register_forward_pre_hook(
        lambda m, args, kw: modes_seen.append(kw.get("task_mode")), with_kwargs=True
    )

    B = a.batch
    T = cfg.task.dataset.horizon  # 32 frames per sample, as the PushT dataset yields
    g = torch.Generator(device="cpu").manual_seed(0)
    img = torch.rand(B, T, 3, 96, 96, generator=g).to(dev)
    agent_pos = (torch.rand(B, T, 2, generator=g) * 512).to(dev)
    action = (torch.rand(B, T, 2, generator=g) * 512).to(dev)

    def one_step():
        m = [clock.mark()]
        batch = {"obs": {"image": img, "agent_pos": agent_pos}, "action": action}  # fresh dict: resize/normalise
        batch = mods["data_utils"].resize_image(cfg, batch)  # replace entries in place
        m.append(clock.mark())
        raw_loss, (loss_diffusion, loss_action) = model_fwd(batch)
        m.append(clock.mark())
        backward(raw_loss)
        m.append(clock.mark())
        optimizer.step()
        optimizer.zero_grad()
        lr_scheduler.step()
        m.append(clock.mark())
        if ema is not None:
            ema.step(unwrap(policy))
        m.append(clock.mark())
        losses = [raw_loss.item(), loss_diffusion.item(), loss_action.item()]  # the official loop logs these
        return m, losses

    dev_name = C.env_info(str(dev))["device"]
    print(f"device: {dev_name}  torch {torch.__version__}  impl={impl}  precision={a.precision}  scaler={grad_scaler}")
    for _ in range(a.warmup):
        one_step()
        clock.sync()
        phases.collect()
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    modes_seen.clear()
    totals, per_phase, losses = [], {k: [] for k in PHASES + ["vae_encode"]}, []
    for _ in range(a.steps):
        clock.sync()
        t = time.perf_counter()
        m, ls = one_step()
        clock.sync()
        totals.append((time.perf_counter() - t) * 1e3)
        losses.append(ls)
        for i, k in enumerate(PHASES):
            per_phase[k].append(clock.ms(m[i], m[i + 1]))
        per_phase["vae_encode"].append(phases.collect().get("vae_encode", 0.0))
    peak = torch.cuda.max_memory_allocated() / 2**30 if dev.type == "cuda" else None

    st = C.stats(totals)
    vae_med = C.stats(per_phase["vae_encode"])["median"]
    res = {
        "benchmark": "official_uva_train_step",
        "official_commit": C.official_commit(a.repo),
        "env": C.env_info(str(dev)),
        "args": vars(a) | {"impl": impl, "grad_scaler": grad_scaler},
        "config": "tiny (CPU smoke test)" if a.tiny else "PushT stage 2 (uva.yaml + pusht.yaml, predict_action=True)",
        "params": counts,
        "build_s": build_s,
        "step_ms": st,
        "samples_per_s": B / (st["median"] / 1e3),
        "phase_ms_median": {k: C.stats(v)["median"] for k, v in per_phase.items()},
        "vae_encode_fraction": vae_med / st["median"],
        "peak_mem_gib": peak,
        "modes": modes_seen,
        "per_mode_step_ms_median": {
            mo: C.stats([t for t, x in zip(totals, modes_seen, strict=True) if x == mo])["median"]
            for mo in sorted(set(modes_seen))
        },
        "last_losses": losses[-1],
    }

    print(
        f"official commit {res['official_commit']}  timm {res['env']['timm']}  stubs: {res['env']['stubbed_modules']}"
    )
    print(f"config: {res['config']}; trainable params {counts['trainable (policy.model)']:,}; build {build_s:.1f} s")
    print(f"batch {B}, {a.steps} timed steps after {a.warmup} warm-up, mode={a.mode}, ema={ema is not None}")
    rows = [
        ("step (total)", f"{st['median']:.1f}", f"{st['p90']:.1f}", f"{st['mean']:.1f}"),
    ]
    for k in PHASES:
        s = C.stats(per_phase[k])
        rows.append((f"  {k}", f"{s['median']:.1f}", f"{s['p90']:.1f}", f"{s['mean']:.1f}"))
    s = C.stats(per_phase["vae_encode"])
    rows.append(("  of forward: VAE encode 8 frames", f"{s['median']:.1f}", f"{s['p90']:.1f}", f"{s['mean']:.1f}"))
    C.print_table(rows, ("what", "median ms", "p90 ms", "mean ms"))
    print(f"samples/s (batch / median step): {res['samples_per_s']:.1f}")
    print(f"VAE-encode fraction of the step: {res['vae_encode_fraction']:.1%}")
    if peak is not None:
        print(f"peak GPU memory: {peak:.1f} GiB")
    print("per-mode median ms:", {k: round(v, 1) for k, v in res["per_mode_step_ms_median"].items()})
    print("last losses (total, video, action):", [round(x, 4) for x in losses[-1]])
    C.write_json(a.json, res)


if __name__ == "__main__":
    main()
