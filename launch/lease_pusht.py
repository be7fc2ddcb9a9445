"""The whole PushT pipeline -- data, VAE, UVA, evaluation -- inside one GPU device lease.

A lease holds one machine for up to 30 minutes; each tool call runs at most 10 and the machine goes
back 30 s after a call ends. So the pipeline runs detached (``setsid``) and later calls only wait
and report:

    call 1:   python launch/lease_pusht.py start [--budget-s 1380] [--variants A,B] ...
    call 2..: python launch/lease_pusht.py wait --max-s 540      (each within 30 s of the last)

``start`` installs the carried wheels (``.wheels`` from ``launch/fetch_device_wheels.sh``), starts
``pipeline`` in its own process session and returns after a few seconds with the first log lines.
``wait`` sleeps until the pipeline ends or ``--max-s`` passes, prints the progress, and copies what
exists so far into ``$OUT`` (progress.json, the metrics of every stage; once done, the packed EMA
params and the evaluation outputs), so a lease cut short still returns what it measured.

Stages (progress lines go to ``ROOT/progress.jsonl`` as they happen):

1. ``data_pipelines.generate``: ``--episodes`` MJX expert demonstrations (deterministic in the seed).
2. ``uva-train-vae`` (``--vae-config``) for ``--vae-s`` seconds (``train.time_limit_s``); with
   ``--cache-variants N`` (N >= 0) then ``uva-cache``: UVA trains from stored VAE moments.
3. ``uva-train`` (``--uva-config``) of every variant at once on the one GPU (one process each, the
   GPU memory split between them), each for what is left of the budget less the evaluation reserve;
   MJX rollouts on the 50 Diffusion-Policy test seeds every ``--eval-every`` steps (in-training).
4. ``uva-eval policy`` on the final EMA params of every variant (50 seeds, MJX, this GPU).
5. Pack: every variant's newest checkpoint (EMA params + meta only) into <= 15.9 MiB parts, one
   set per variant; ``report --fetch NAME`` brings back another variant's set.

A variant is ``NAME=override;override`` (``--config.`` prefixes added), e.g.
``--variant "lr3e4=train.optim.lr=3e-4" --variant "lr1e3=train.optim.lr=1e-3"``; the override
``config=SPEC`` trains that variant from another config on the same data (the baselines:
``--variant "dpc=config=configs/dp_pusht.py:small"`` -- no VAE --,
``--variant "uva_action=config=configs/uva_pusht.py:small,action_only=1"``).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent.parent
ROOT = Path(os.environ.get("LEASE_ROOT", "/tmp/lease"))


def _progress(stage: str, **kw) -> None:
    rec = {"t": round(time.time(), 1), "stage": stage, **kw}
    with open(ROOT / "progress.jsonl", "a") as f:
        f.write(json.dumps(rec) + "\n")
    print(f"[lease] {json.dumps(rec)}", flush=True)


def _env() -> dict[str, str]:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    site = "/tmp/site"
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(HERE), site, env.get("PYTHONPATH", "")) if p)
    return env


def _run(cmd: list[str], log: Path, timeout: float | None = None, env: dict | None = None) -> int:
    with open(log, "a") as f:
        f.write(f"$ {' '.join(cmd)}\n")
        f.flush()
        try:
            return subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=env or _env(), cwd=HERE,
                                  timeout=timeout).returncode  # fmt: skip
        except subprocess.TimeoutExpired:
            return 124


def parse_variants(specs: list[str], default_config: str = "") -> dict[str, tuple[str, list[str]]]:
    """``NAME=override;override`` -> {NAME: (config, ["--config.override", ...])}; an override
    ``config=SPEC`` trains that variant from another config file (e.g. ``configs/dp_pusht.py:small``)."""
    out: dict[str, tuple[str, list[str]]] = {}
    for s in specs or ["default="]:
        name, _, rest = s.partition("=")
        if not name or not name.replace("_", "").isalnum():
            raise SystemExit(f"lease_pusht: variant name {name!r} must be letters/digits/_ (spec {s!r})")
        if name in out:
            raise SystemExit(f"lease_pusht: variant {name!r} given twice")
        cfg, ov = default_config, []
        for o in (o.strip() for o in rest.split(";")):
            if o.startswith("config="):
                cfg = o[len("config=") :]
            elif o:
                ov.append(f"--config.{o}")
        out[name] = (cfg, ov)
    return out


def check_tasks(variants: dict[str, tuple[str, list[str]]], task: str) -> None:
    """Refuse, before any GPU time is spent, a variant whose config trains another task than the
    data (``--task``) that the lease generates and evaluates on."""
    from uva_jax.configs_io import load_config

    for name, (cfg, ov) in variants.items():
        got = load_config(cfg, [o.removeprefix("--config.") for o in ov]).get("task", "pusht")
        if got != task:
            raise SystemExit(f"lease_pusht: variant {name!r} ({cfg}) trains task {got!r} but --task is {task!r}")


def uses_vae(config: str) -> bool:
    """Whether a variant's model reads the frozen VAE (UVA) or the frames themselves (DP-C)."""
    return "dp_pusht" not in config


def pipeline(a: argparse.Namespace) -> int:
    t0 = time.time()
    left = lambda: a.budget_s - (time.time() - t0)  # noqa: E731
    py = sys.executable
    data, run = ROOT / "data", ROOT / "run"
    run.mkdir(parents=True, exist_ok=True)
    variants = parse_variants(a.variant, a.uva_config)
    check_tasks(variants, a.task)
    _progress("start", budget_s=a.budget_s, variants={k: [c, *o] for k, (c, o) in variants.items()},
              argv=sys.argv[2:])  # fmt: skip
    try:
        subprocess.run(["nvidia-smi", "--query-gpu=name,memory.total", "--format=csv,noheader"],
                       stdout=open(ROOT / "card.txt", "w"), check=False)  # fmt: skip
    except OSError:
        (ROOT / "card.txt").write_text("no GPU (nvidia-smi not found)\n")

    if not (data / "metadata.json").exists():
        ts = time.time()
        rc = _run([py, "-m", "data_pipelines.generate", "--task", a.task, "--episodes", str(a.episodes), "--batch",
                   str(a.gen_batch), "--seed", "0", "--top-k", str(a.top_k), "--out", str(data), "--overwrite"],
                  ROOT / "data.log")  # fmt: skip
        _progress("data", rc=rc, seconds=round(time.time() - ts, 1))
        if rc:
            return rc

    vae_wd = run / "vae"
    ts = time.time()
    rc = _run([py, "-m", "uva_jax.cli.train_vae", "--config", a.vae_config, "--data", str(data), "--workdir",
               str(vae_wd), "--json", f"--config.train.steps={a.vae_steps}", f"--config.train.time_limit_s={a.vae_s}",
               "--config.train.progress=False", *a.vae_set], ROOT / "vae.log")  # fmt: skip
    _progress("vae", rc=rc, seconds=round(time.time() - ts, 1), **_vae_summary(vae_wd))
    if rc:
        return rc

    cache_ov: list[str] = []
    if a.cache_variants >= 0:  # encode every frame once: UVA then trains without the VAE encoder
        ts = time.time()
        cache = run / "latents"
        rc = _run([py, "-m", "uva_jax.cli.cache", "--vae", str(vae_wd), "--data", str(data), "--out", str(cache),
                   "--variants", str(a.cache_variants), "--config", a.uva_config, "--no-progress"],
                  ROOT / "cache.log")  # fmt: skip
        _progress("latents", rc=rc, seconds=round(time.time() - ts, 1), variants=a.cache_variants)
        if rc:
            return rc
        cache_ov = [f"--config.data.latent_cache={cache / 'train'}", f"--config.data.val_latent_cache={cache / 'val'}"]
        if a.cache_variants == 0:
            cache_ov.append("--config.data.augment.enabled=False")  # the cache holds un-augmented latents only

    uva_s = left() - a.eval_reserve_s - a.pack_reserve_s
    frac = max(0.1, min(0.9, 0.9 / len(variants)))
    env = dict(_env(), XLA_PYTHON_CLIENT_MEM_FRACTION=f"{frac:.2f}")
    procs = {}
    ts = time.time()
    for name, (cfg, ov) in variants.items():
        wd = run / f"uva_{name}"
        vae_ov = [f"--config.train.vae_checkpoint={vae_wd}", *cache_ov] if uses_vae(cfg) else []
        cmd = [py, "-m", "uva_jax.cli.train", "--config", cfg, "--workdir", str(wd), f"--config.data.path={data}",
               f"--config.train.num_steps={a.uva_steps}", f"--config.train.time_limit_s={uva_s:.0f}",
               f"--config.train.eval_every={a.eval_every}", f"--config.train.eval_episodes={a.eval_episodes}",
               "--config.train.progress=False", "--config.train.tensorboard=False", *vae_ov, *ov]  # fmt: skip
        log = open(ROOT / f"uva_{name}.log", "a")
        log.write(f"$ {' '.join(cmd)}\n")
        log.flush()
        procs[name] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=HERE)
    _progress("uva_started", time_limit_s=round(uva_s), mem_fraction=frac)
    stopped: set[str] = set()
    while procs:
        time.sleep(10)
        # the trainer's time limit counts from its loop, not from its start (imports, VAE load, the final
        # save: ~40 s on the H200, 2026-12-24, whose evaluations were then killed): stop it on the lease's
        # clock too. SIGTERM makes it save its step and exit.
        if left() < a.eval_reserve_s + a.pack_reserve_s:
            for name, p in procs.items():
                if name not in stopped and p.poll() is None:
                    p.terminate()
                    stopped.add(name)
        for name, p in list(procs.items()):
            if p.poll() is not None:
                _progress("uva", variant=name, rc=p.returncode, seconds=round(time.time() - ts, 1),
                          **_uva_summary(run / f"uva_{name}"))  # fmt: skip
                del procs[name]
        if left() < a.pack_reserve_s:  # never let training eat the pack
            for p in procs.values():
                p.kill()

    evals, ts = {}, time.time()  # every variant's final evaluation at once (the GPU is shared again)
    for name in variants:
        ck = run / f"uva_{name}" / "checkpoints"
        if not ck.is_dir() or left() < a.pack_reserve_s + 30:
            continue
        out = ROOT / f"eval_{name}"
        cmd = [py, "-m", "uva_jax.cli.eval", "policy", "--checkpoint", str(ck), "--task", a.task,
               "--episodes", str(a.eval_episodes),
               "--videos", "1", "--no-progress", "--out", str(out)]  # fmt: skip
        log = open(ROOT / f"eval_{name}.log", "a")
        log.write(f"$ {' '.join(cmd)}\n")
        log.flush()
        evals[name] = (subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=HERE), out)
    while evals:
        time.sleep(5)
        for name, (p, out) in list(evals.items()):
            if p.poll() is None and left() < a.pack_reserve_s:
                p.kill()
                p.wait()
            if p.poll() is not None:
                _progress("eval", variant=name, rc=p.returncode, seconds=round(time.time() - ts, 1),
                          **_eval_summary(out))  # fmt: skip
                del evals[name]

    rc = 0  # one packed set per variant (its newest EMA params + meta): a call brings back one set
    shutil.rmtree(ROOT / "pack", ignore_errors=True)
    for name in variants:
        wd = run / f"uva_{name}"
        if wd.is_dir():
            rc |= _run([py, "launch/ckpt_parts.py", "pack", str(wd), str(ROOT / "pack" / name), "--latest-only",
                        "--serving-only", "--part-mib", "15.9", "--max-parts", "5"], ROOT / "pack.log")  # fmt: skip
    _progress("done", rc=rc, seconds_total=round(time.time() - t0, 1))
    return rc


def _jsonl(path: Path) -> list[dict]:
    out = []
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                out.append(json.loads(line))
            except ValueError:
                pass
    return out


def _vae_summary(wd: Path) -> dict:
    recs = [r for r in _jsonl(wd / "metrics.jsonl") if "psnr" in r or "eval/psnr" in r]
    return {"vae_last": recs[-1] if recs else None}


def _uva_summary(wd: Path) -> dict:
    recs = _jsonl(wd / "metrics.jsonl")
    evals = [{k: r[k] for k in ("step", "mean_score", "success_rate") if k in r} for r in recs
             if r.get("split") == "eval"]  # fmt: skip
    train = [r for r in recs if "loss" in r and "steps_per_s" in r]
    return {"step": train[-1]["step"] if train else 0, "evals": evals,
            "steps_per_s": train[-1].get("steps_per_s") if train else None}  # fmt: skip


def _eval_summary(out: Path) -> dict:
    f = out / "summary.json"
    if f.exists():
        s = json.loads(f.read_text())
        return {k: s.get(k) for k in ("mean_score", "success_rate", "mean_score_ci95", "n_episodes")}
    return {}


PREFLIGHT = (
    "import tensorflow_datasets.core.splits, array_record, grain, mujoco.mjx, brax, ml_collections, tqdm, "
    "data_pipelines.generate, uva_jax.cli.train, uva_jax.cli.train_vae, uva_jax.cli.cache, uva_jax.cli.eval"
)


def start(a: argparse.Namespace, argv: list[str]) -> int:
    ROOT.mkdir(parents=True, exist_ok=True)
    if (ROOT / "pipeline.pid").exists():
        print(f"lease_pusht: a pipeline already runs here ({ROOT}/pipeline.pid); use 'wait'")
        return 1
    wheels = sorted(str(p) for p in (HERE / ".wheels").glob("*.whl"))
    if wheels:
        subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-index", "--no-deps", "--no-compile",
                        "--target", "/tmp/site", *wheels], check=False)  # fmt: skip
    pre = subprocess.run([sys.executable, "-c", PREFLIGHT], env=_env(), cwd=HERE, capture_output=True, text=True)
    if pre.returncode:  # a package the image lacks: say so now, not minutes into the lease
        print(f"lease_pusht: preflight imports failed (carry .wheels from launch/fetch_device_wheels.sh):\n"
              f"{pre.stderr[-2000:]}")  # fmt: skip
        return 1
    log = open(ROOT / "pipeline.log", "a")
    p = subprocess.Popen([sys.executable, __file__, "pipeline", *argv], stdout=log, stderr=subprocess.STDOUT,
                         env=_env(), cwd=HERE, start_new_session=True)  # fmt: skip
    (ROOT / "pipeline.pid").write_text(str(p.pid))
    time.sleep(a.settle_s)
    return report(done_only=False)


def _done() -> bool:
    return any(r.get("stage") == "done" for r in _jsonl(ROOT / "progress.jsonl"))


def _alive() -> bool:
    try:
        os.kill(int((ROOT / "pipeline.pid").read_text()), 0)
        return True
    except (OSError, ValueError):
        return False


def run_info() -> dict:
    """What docs/make_results.py needs beside the metrics: the card, the date, the command, and per
    variant its config, batch size, steps, training seconds and final evaluation."""
    prog = _jsonl(ROOT / "progress.jsonl")
    start = next((r for r in prog if r.get("stage") == "start"), {})
    card = (ROOT / "card.txt").read_text().strip().split(",")[0] if (ROOT / "card.txt").exists() else "?"
    info: dict = {
        "card": card,
        "date": time.strftime("%Y-%m-%d", time.gmtime(start.get("t", time.time()))),
        "command": "python launch/lease_pusht.py start " + shlex.join(start.get("argv", [])),  # shell-safe
        "stages": {r["stage"]: r.get("seconds") for r in prog if r.get("stage") in ("data", "vae", "latents")},
        "variants": {},
    }
    for name, spec in start.get("variants", {}).items():
        cfg_f, v = ROOT / "run" / f"uva_{name}" / "config.json", {"config": spec[0], "overrides": spec[1:]}
        if cfg_f.exists():
            v["batch_size"] = json.loads(cfg_f.read_text()).get("train", {}).get("batch_size")
        done = next((r for r in prog if r.get("stage") == "uva" and r.get("variant") == name), {})
        ev = next((r for r in prog if r.get("stage") == "eval" and r.get("variant") == name), {})
        v.update(steps=done.get("step"), train_s=done.get("seconds"), final_eval=ev or None)
        info["variants"][name] = v
    return info


def report(done_only: bool = True, fetch: str = "") -> int:
    """Print the progress and copy into $OUT what exists: progress, metrics, the card; once done,
    the evaluations and the packed checkpoint of the variant ``fetch`` (default: the first one) in
    ``$OUT/pack_NAME/`` (``python launch/ckpt_parts.py unpack pack_NAME RUN_DIR``). A call returns at
    most 8 files, so each further variant's set comes back with one more ``report --fetch NAME``."""
    out = Path(os.environ.get("OUT", "/tmp/out"))
    out.mkdir(parents=True, exist_ok=True)
    for line in (ROOT / "progress.jsonl").read_text().splitlines() if (ROOT / "progress.jsonl").exists() else []:
        print(line)
    for log in sorted(ROOT.glob("*.log")):
        tail = log.read_text(errors="replace").splitlines()[-4:]
        print(f"--- {log.name}: " + "\n    ".join(t[-300:] for t in tail))
    # back (8 files at most): progress, a metrics bundle, and once done the pack + eval bundle
    files = {"progress.jsonl": ROOT / "progress.jsonl", "card.txt": ROOT / "card.txt"}
    bundle = {}
    for wd in sorted((ROOT / "run").glob("*")) if (ROOT / "run").exists() else []:
        bundle[wd.name] = _jsonl(wd / "metrics.jsonl")
    for ev in sorted(ROOT.glob("eval_*")):
        if ev.is_dir() and (ev / "summary.json").exists():
            bundle[ev.name] = json.loads((ev / "summary.json").read_text())
    bundle["run_info"] = run_info()
    (ROOT / "metrics_bundle.json").write_text(json.dumps(bundle))
    files["metrics_bundle.json"] = ROOT / "metrics_bundle.json"
    if _done():
        import tarfile

        with tarfile.open(ROOT / "evals.tar.gz", "w:gz") as tar:  # final evals + in-training rollouts
            for p in sorted(ROOT.glob("eval_*")):
                if p.is_dir():
                    tar.add(p, arcname=p.name)
            for p in sorted((ROOT / "run").glob("uva_*/eval")):
                tar.add(p, arcname=f"{p.parent.name}_train_eval")
        files["evals.tar.gz"] = ROOT / "evals.tar.gz"
        names = sorted(p.name for p in (ROOT / "pack").iterdir()) if (ROOT / "pack").is_dir() else []
        start = next((r for r in _jsonl(ROOT / "progress.jsonl") if r.get("stage") == "start"), {})
        name = fetch or next((v for v in start.get("variants", {}) if v in names), names[0] if names else "")
        if fetch and fetch not in names:
            print(f"lease_pusht: no packed variant {fetch!r} (packed: {names})")
        for part in sorted((ROOT / "pack" / name).glob("run.tar*")) if name else []:
            files[f"pack_{name}/{part.name}"] = part
    for name, src in files.items():
        if src.exists():
            (out / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(src, out / name)
    got = sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())
    print(f"[lease] alive={_alive()} done={_done()} files={got}")
    return 0


def wait(a: argparse.Namespace) -> int:
    t0 = time.time()
    while time.time() - t0 < a.max_s and _alive() and not _done():
        time.sleep(5)
    return report(fetch=a.fetch)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("command", choices=["start", "pipeline", "wait", "report"])
    p.add_argument("--budget-s", type=float, default=1380, help="whole pipeline, from its start")
    task_help = (
        "pusht_m: random goals (data and evaluation); every variant's config must train it, e.g. "
        "--uva-config configs/uva_pusht.py:pusht_m; config=configs/dp_pusht.py:small,task=pusht_m"
    )
    p.add_argument("--task", choices=["pusht", "pusht_m"], default="pusht", help=task_help)
    p.add_argument("--episodes", type=int, default=2000)
    p.add_argument("--gen-batch", type=int, default=1000)
    p.add_argument("--top-k", type=int, default=1, help="expert contact choice (1 = unimodal demos, learn sooner)")
    p.add_argument("--vae-config", default="configs/vae_pusht.py:small")
    p.add_argument("--vae-s", type=float, default=180)
    p.add_argument("--vae-steps", type=int, default=200_000)
    p.add_argument("--vae-set", action="append", default=[], help="--config.x=y for uva-train-vae")
    p.add_argument("--cache-variants", type=int, default=-1,
                   help="uva-cache with N augmented copies per episode before UVA; -1 = off")  # fmt: skip
    p.add_argument("--uva-config", default="configs/uva_pusht.py:small")
    p.add_argument("--uva-steps", type=int, default=30_000)
    p.add_argument("--variant", action="append", default=[], help="NAME=override;override (repeatable)")
    p.add_argument("--eval-every", type=int, default=4000)
    p.add_argument("--eval-episodes", type=int, default=50)
    p.add_argument("--eval-reserve-s", type=float, default=150)
    p.add_argument("--pack-reserve-s", type=float, default=40)
    p.add_argument("--settle-s", type=float, default=20)
    p.add_argument("--max-s", type=float, default=540)
    p.add_argument("--fetch", default="", help="wait/report: the variant whose packed checkpoint comes back")
    a = p.parse_args(argv)
    if a.command == "start":
        return start(a, argv[1:])
    if a.command == "pipeline":
        return pipeline(a)
    if a.command == "wait":
        return wait(a)
    return report(fetch=a.fetch)


if __name__ == "__main__":
    raise SystemExit(main())
