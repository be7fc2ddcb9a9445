"""Generate expert demonstration datasets in the MJX envs.

    python -m data_pipelines.generate --task pusht|pusht_m|two_block --episodes N --out DIR \
        [--seed S] [--batch B] [--keep-failures] [--noise-std 3 --top-k 3] [--max-steps 300]

Runs the vectorised expert in fixed-size batches (one jit compile), keeps the successful episodes
(unless ``--keep-failures``; dropped ones are counted and logged), truncates each episode
at its first success (as Diffusion Policy's human PushT demos end: the last recorded pair is the
observation before success and the action that reached it; ``--tail N`` keeps N more steps of the
frozen success state, labelled with a hold action) and streams them into
:func:`data_pipelines.writer.write_dataset`.

Episode fields: ``frames`` (T, 96, 96, 3) uint8 observations, ``actions`` (T, 2) absolute target
positions (px, env units) commanded after seeing ``frames[t]``, ``agent_pos`` (T, 2), ``state``
(PushT: [agent_x, agent_y, block_x, block_y, block_theta]; two_block: both block poses (T, 6)),
``goal_pose`` (3,) (PushT / PushT-M), ``assignment`` (2,) and ``targets`` (2, 2) (two_block),
``success``, ``episode_id``.
"""

from __future__ import annotations

import argparse
import functools
import logging
import sys
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np

from data_pipelines.writer import write_dataset
from uva_jax.data.episodes import Episode

log = logging.getLogger("data_pipelines.generate")
GENERATOR_VERSION = "1.1.0"  # 1.1: episodes end at success (tail 0), hold actions in a tail
TASKS = ("pusht", "pusht_m", "two_block")


def assemble_episodes(
    batch: Mapping[str, Any],
    *,
    task: str,
    ids: list[str],
    keep_failures: bool = False,
    tail: int = 0,
) -> tuple[list[Episode], int]:
    """Cut a batch of rollouts into Episode dicts; returns ``(episodes, n_dropped_failures)``.

    ``batch`` holds numpy arrays: ``pixels`` (N, T+1, H, W, 3), ``actions`` (N, T, 2),
    ``agent_pos`` (N, T+1, 2), ``state`` (N, T+1, k), ``success`` (N,), ``steps`` (N,) steps to first
    success, and optionally ``goals`` (N, 3), ``assignment`` (N, 2), ``targets`` (N, 2, 2).
    A successful episode keeps ``min(steps + tail, T)`` steps; a failure keeps all T. The rollouts
    freeze at success, so frames from ``steps`` on repeat the success state and the actions the
    expert computed there were never executed: a tail's actions are replaced by the hold command
    (the agent's own position), which is what the frozen frames show.
    """
    if tail < 0:
        raise ValueError(f"tail must be >= 0, got {tail}")
    actions = np.asarray(batch["actions"])
    n, t_max = actions.shape[:2]
    if len(ids) != n:
        raise ValueError(f"{len(ids)} ids for {n} rollouts")
    out: list[Episode] = []
    dropped = 0
    for i in range(n):
        ok = bool(batch["success"][i])
        if not ok and not keep_failures:
            dropped += 1
            continue
        length = min(int(batch["steps"][i]) + tail, t_max) if ok else t_max
        acts = np.array(actions[i, :length], np.float32)
        if ok:
            s = int(batch["steps"][i])
            acts[s:] = np.asarray(batch["agent_pos"][i, s:length], np.float32)  # frozen: hold
        ep: Episode = {
            "frames": np.asarray(batch["pixels"][i, :length], np.uint8),
            "actions": acts,
            "agent_pos": np.asarray(batch["agent_pos"][i, :length], np.float32),
            "state": np.asarray(batch["state"][i, :length], np.float32),
            "success": ok,
            "episode_id": ids[i],
        }
        if task in ("pusht", "pusht_m"):
            ep["goal_pose"] = np.asarray(batch["goals"][i], np.float32)
        if batch.get("assignment") is not None:
            ep["assignment"] = np.asarray(batch["assignment"][i], np.int32)
        if batch.get("targets") is not None:
            ep["targets"] = np.asarray(batch["targets"][i], np.float32)
        out.append(ep)
    return out, dropped


def _pusht_batch(
    key, n: int, *, goal_mode: str, steps: int, noise_std: float, top_k: int, goal_sampler: str = "official"
) -> dict[str, Any]:
    import jax

    from uva_jax.envs.experts import ExpertParams
    from uva_jax.envs.samplers import random_state, sample_goal
    from uva_jax.evaluation.expert_rollouts import expert_rollouts

    k_state, k_goal, k_run = jax.random.split(key, 3)
    init = np.asarray(jax.vmap(random_state)(jax.random.split(k_state, n)))
    goals = None
    if goal_mode == "random":
        goals = np.asarray(jax.vmap(lambda k: sample_goal(k, goal_sampler))(jax.random.split(k_goal, n)))
    r = expert_rollouts(
        init, k_run, goals, steps=steps, pixels=True, params=ExpertParams(noise_std=noise_std, top_k=top_k)
    )
    return {
        "pixels": r.pixels,
        "actions": r.actions,
        "agent_pos": r.agent_pos,
        "state": np.concatenate([r.agent_pos, r.block_pose], -1),
        "success": r.success,
        "steps": r.steps,
        "goals": r.goals,
    }


@functools.lru_cache(maxsize=4)
def _two_block_fn(n: int, steps: int, noise: float):
    import jax
    import jax.numpy as jnp

    from uva_jax.envs.two_block import TwoBlockConfig, TwoBlockEnv
    from uva_jax.envs.two_block_expert import TwoBlockExpertParams, two_block_expert_act

    env = TwoBlockEnv(TwoBlockConfig(pixels=True, max_steps=steps))
    params = TwoBlockExpertParams(noise=noise)

    def run(key):
        k_reset, k_first, k_run = jax.random.split(key, 3)
        st = jax.vmap(env.reset)(jax.random.split(k_reset, n))
        first = jax.random.bernoulli(k_first, 0.5, (n,)).astype(jnp.int32)

        def obs(s):
            o = s.obs
            return {"pixels": o["pixels"], "agent_pos": o["agent_pos"], "state": o["blocks"].reshape(n, -1)}

        def body(st, k):
            o = st.obs
            act = jax.vmap(functools.partial(two_block_expert_act, params=params))(
                jax.random.split(k, n), o["agent_pos"], o["blocks"], o["targets"], o["assignment"], first
            )
            nxt = jax.vmap(env.step)(st, act)
            done = st.done > 0
            keep = lambda a, b: jnp.where(done.reshape(done.shape + (1,) * (a.ndim - 1)), b, a)  # noqa: E731
            nxt = jax.tree_util.tree_map(keep, nxt, st)
            return nxt, {"action": act, "success": nxt.info["success"], **obs(nxt)}

        first_obs = obs(st)
        _, rec = jax.lax.scan(body, st, jax.random.split(k_run, steps))
        return first_obs, rec, st.obs["assignment"], st.obs["targets"]

    return jax.jit(run)


def _two_block_batch(key, n: int, *, steps: int, noise_std: float) -> dict[str, Any]:
    import jax

    first, rec, assignment, targets = _two_block_fn(n, steps, float(noise_std))(key)
    rec = jax.tree_util.tree_map(lambda x: np.swapaxes(np.asarray(x), 0, 1), rec)
    cat = lambda k: np.concatenate([np.asarray(first[k])[:, None], rec[k]], 1)  # noqa: E731
    success = rec["success"].any(1)
    return {
        "pixels": cat("pixels"),
        "actions": rec["action"],
        "agent_pos": cat("agent_pos"),
        "state": cat("state"),
        "success": success,
        "steps": np.where(success, rec["success"].argmax(1) + 1, steps),
        "assignment": np.asarray(assignment),
        "targets": np.asarray(targets),
    }


def generate_episodes(
    task: str,
    episodes: int,
    *,
    seed: int = 0,
    batch: int = 32,
    keep_failures: bool = False,
    noise_std: float = 3.0,
    top_k: int = 3,
    max_steps: int = 300,
    tail: int = 0,
    max_batches: int | None = None,
    stats: dict[str, int] | None = None,
    progress: bool = True,
    goal_sampler: str = "official",
) -> Iterator[Episode]:
    """Yield ``episodes`` expert episodes of ``task`` (fewer if ``max_batches`` runs out first).

    ``stats`` (if given) is updated in place with ``rollouts``, ``kept`` and ``dropped``.
    """
    import jax
    from tqdm.auto import tqdm

    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; expected one of {TASKS}")
    stats = {} if stats is None else stats
    stats.update(rollouts=0, kept=0, dropped=0)
    max_batches = max_batches or max(4 * -(-episodes // batch), 4)
    key = jax.random.key(seed)
    bar = tqdm(total=episodes, desc=f"{task} episodes", unit="ep", disable=not progress)
    try:
        for b in range(max_batches):
            if stats["kept"] >= episodes:
                break
            k = jax.random.fold_in(key, b)
            if task == "two_block":
                data = _two_block_batch(k, batch, steps=max_steps, noise_std=noise_std)
            else:
                goal_mode = "random" if task == "pusht_m" else "fixed"
                data = _pusht_batch(
                    k,
                    batch,
                    goal_mode=goal_mode,
                    steps=max_steps,
                    noise_std=noise_std,
                    top_k=top_k,
                    goal_sampler=goal_sampler,
                )
            ids = [f"{task}-s{seed}-{b * batch + i:07d}" for i in range(batch)]
            eps, dropped = assemble_episodes(data, task=task, ids=ids, keep_failures=keep_failures, tail=tail)
            stats["rollouts"] += batch
            stats["dropped"] += dropped
            if dropped:
                log.info("batch %d: dropped %d/%d failed episodes", b, dropped, batch)
            for ep in eps[: episodes - stats["kept"]]:
                stats["kept"] += 1
                bar.update(1)
                yield ep
            bar.set_postfix(dropped=stats["dropped"], rollouts=stats["rollouts"])
    finally:
        bar.close()
    if stats["kept"] < episodes:
        log.warning("only %d/%d episodes after %d batches", stats["kept"], episodes, max_batches)


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; returns the process exit code."""
    p = argparse.ArgumentParser(prog="python -m data_pipelines.generate", description=__doc__.split("\n\n")[0])
    p.add_argument("--task", choices=TASKS, required=True)
    p.add_argument("--episodes", type=int, required=True, help="number of episodes to write")
    p.add_argument("--out", required=True, help="dataset directory to create")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch", type=int, default=32, help="rollouts per vectorised batch")
    p.add_argument("--keep-failures", action="store_true", help="also keep episodes that never succeed")
    p.add_argument("--noise-std", type=float, default=3.0, help="expert target noise (px)")
    p.add_argument("--top-k", type=int, default=3, help="PushT expert: sample among the top-k contacts")
    p.add_argument("--max-steps", type=int, default=300, help="episode step budget")
    p.add_argument(
        "--tail", type=int, default=0, help="frozen steps kept after the first success (hold actions; 0 = DP's demos)"
    )
    p.add_argument("--val-ratio", type=float, default=0.02)
    p.add_argument("--shard-size", type=int, default=256)
    p.add_argument("--overwrite", action="store_true")
    p.add_argument(
        "--goal-sampler", default="official", choices=["official", "walls"], help="PushT-M goal distribution"
    )
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")

    stats: dict[str, int] = {}
    eps = generate_episodes(
        a.task,
        a.episodes,
        seed=a.seed,
        batch=a.batch,
        keep_failures=a.keep_failures,
        noise_std=a.noise_std,
        top_k=a.top_k,
        max_steps=a.max_steps,
        tail=a.tail,
        stats=stats,
        goal_sampler=a.goal_sampler,
    )
    meta = {
        "task": a.task,
        "generator": "data_pipelines.generate (MJX scripted expert)",
        "generator_version": GENERATOR_VERSION,
        "seed": a.seed,
        "fps": 10,
        "action_units": "absolute agent target position (px, 512x512 workspace)",
        "expert": {"noise_std": a.noise_std, "top_k": a.top_k, "max_steps": a.max_steps, "tail": a.tail},
        "keep_failures": a.keep_failures,
        **({"goal_sampler": a.goal_sampler} if a.task == "pusht_m" else {}),
        "generation_stats": stats,  # filled while write_dataset consumes the generator
    }
    meta_out = write_dataset(
        eps,
        a.out,
        metadata=meta,
        val_ratio=a.val_ratio,
        seed=a.seed,
        shard_size=a.shard_size,
        overwrite=a.overwrite,
        source=f"generate:{a.task}",
    )
    log.info(
        "wrote %s: %s episodes (rollouts %d, dropped failures %d)",
        a.out,
        meta_out["counts"],
        stats["rollouts"],
        stats["dropped"],
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
