"""Generate the paper-table section of docs/RESULTS.md from evaluation run directories.

    python docs/make_results.py --runs RUNS_DIR [RUNS_DIR ...] [--write docs/RESULTS.md]
    python docs/make_results.py --write docs/RESULTS.md --summary docs/results/summary.json \
        --curves docs/images/pusht_curves.png          # from the committed GPU results (docs/results)

Every JSON the ``uva-eval`` commands write is found under the given directories (recursively) and
classified by its fields, so the layout of the run directories is free:

* ``uva-eval policy`` -> ``summary.json`` (``method``, ``task``, ``backend``, ``disturbance``,
  ``n_history``, ``mean_score``, ``success_rate`` ...): the policy-learning, visual-disturbance,
  history-length and cross-simulator tables;
* ``uva-eval mpc`` -> ``mpc_table.json``; ``uva-eval inverse`` -> ``inverse.json``; ``uva-eval
  video`` -> ``video.json``; ``uva-train`` workdirs -> ``run_info.json`` (card, steps, GPU-minutes).

Each table puts the paper's numbers beside ours. Without ``--write`` the markdown is printed; with
it, the text between ``<!-- BEGIN GENERATED: paper-tables -->`` and ``<!-- END GENERATED:
paper-tables -->`` in the file is replaced (the markers are appended if absent).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

BEGIN = "<!-- BEGIN GENERATED: paper-tables -->"
END = "<!-- END GENERATED: paper-tables -->"

# The paper's numbers (uva-paper.tex): Table "Policy Learning Results in Simulation" (mean score),
# "Visual Generalization Results on PushT", "Success Rate on Block Pushing".
PAPER_POLICY = {
    "DP-C": {"pusht": 0.91, "pusht_m": 0.68},
    "DP-T": {"pusht": 0.78, "pusht_m": 0.63},
    "OpenVLA": {"pusht": 0.35, "pusht_m": 0.22},
    "UniPi": {"pusht": 0.42, "pusht_m": 0.19},
    "UVA-action": {"pusht": 0.45, "pusht_m": 0.46},
    "UVA": {"pusht": 0.98, "pusht_m": 0.88},
}
PAPER_DISTURB = {
    "DP-C": {"none": 0.91, "background": 0.12, "distractors": 0.21, "goal_color": 0.17},
    "DP-T": {"none": 0.78, "background": 0.22, "distractors": 0.17, "goal_color": 0.28},
    "OpenVLA": {"none": 0.35, "background": 0.17, "distractors": 0.13, "goal_color": 0.32},
    "UniPi": {"none": 0.42, "background": 0.31, "distractors": 0.36, "goal_color": 0.40},
    "UVA": {"none": 0.98, "background": 0.35, "distractors": 0.31, "goal_color": 0.64},
}
PAPER_FVD = {
    "UniPi": {"Libero10": 56.55, "CupArrange": 71.37},
    "UVA (1 step)": {"Libero10": 89.36},
    "UVA (8 steps)": {"Libero10": 51.10, "CupArrange": 29.72},
}
METHOD_ORDER = ["DP-C", "DP-T", "OpenVLA", "UniPi", "UVA-action", "UVA"]
DISTURBANCES = ["none", "background", "distractors", "goal_color"]
DISTURB_NAMES = {"none": "Normal", "background": "BgColor", "distractors": "BgObject", "goal_color": "GoalColor"}


def _load(path: Path) -> dict[str, Any] | None:
    try:
        d = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        print(f"make_results: skipping {path}: {e}", file=sys.stderr)
        return None
    return d if isinstance(d, dict) else None


def collect(roots: Iterable[str | Path]) -> dict[str, list[tuple[Path, dict[str, Any]]]]:
    """All result JSONs under ``roots``, by kind: policy / mpc / inverse / video / run."""
    out: dict[str, list[tuple[Path, dict[str, Any]]]] = {k: [] for k in ("policy", "mpc", "inverse", "video", "run")}
    for root in roots:
        root = Path(root)
        if not root.exists():
            raise SystemExit(f"make_results: {root} does not exist")
        for p in sorted(root.rglob("*.json")):
            kind = {
                "summary.json": "policy",
                "mpc_table.json": "mpc",
                "inverse.json": "inverse",
                "video.json": "video",
                "run_info.json": "run",
            }.get(p.name)
            if kind is None:
                continue
            d = _load(p)
            if d is None:
                continue
            if kind == "policy" and not {"mean_score", "task", "backend"} <= d.keys():
                continue
            out[kind].append((p, d))
    return out


def _fmt(x: float | None, nd: int = 2) -> str:
    return "–" if x is None else f"{x:.{nd}f}"


def _cell(d: dict[str, Any] | None) -> str:
    if d is None:
        return "–"
    lo, hi = d.get("mean_score_ci95", [None, None])
    ci = f" [{lo:.2f}, {hi:.2f}]" if lo is not None else ""
    return f"**{d['mean_score']:.2f}**{ci} (n={d['n_episodes']})"


def _methods(rows: Iterable[dict[str, Any]]) -> list[str]:
    seen = {r.get("method", "UVA") for r in rows}
    return [m for m in METHOD_ORDER if m in seen] + sorted(seen - set(METHOD_ORDER))


def _lease_of(p: Path) -> tuple[Path, dict[str, Any], str] | None:
    """``(lease folder, run_info, variant)`` of an evaluation ``LEASE/eval_NAME[_SUFFIX]/summary.json``
    that launch/lease_pusht.py wrote (``run_info.json`` beside its ``eval_*`` folders); else None."""
    folder = p.parent.parent
    if not p.parent.name.startswith("eval_") or not (folder / "run_info.json").exists():
        return None
    info = _load(folder / "run_info.json") or {}
    rest = p.parent.name[len("eval_") :]
    names = [n for n in info.get("variants", {}) if rest == n or rest.startswith(n + "_")]
    return (folder, info, max(names, key=len)) if names else None


def _ablation(p: Path) -> bool:
    """An evaluation of a lease variant trained with overrides of its config (a sweep, e.g.
    ``model.action_agg_init=he``): listed in the training-runs table, but never the method's figure."""
    lease = _lease_of(p)
    return bool(lease) and _swept(lease[1]["variants"][lease[2]])


def _swept(variant: dict[str, Any]) -> bool:
    """A lease variant with config overrides other than the task it trains."""
    return any(not o.removeprefix("--config.").startswith("task=") for o in variant.get("overrides", []))


def _policy_index(policy: list[tuple[Path, dict[str, Any]]]) -> dict[tuple, dict[str, Any]]:
    """(method, task, backend, disturbance, n_history) -> the run with the most episodes."""
    idx: dict[tuple, dict[str, Any]] = {}
    for _, d in policy:
        k = (d.get("method", "UVA"), d["task"], d["backend"], d.get("disturbance", "none"), d.get("n_history"))
        if k not in idx or d["n_episodes"] > idx[k]["n_episodes"]:
            idx[k] = d
    return idx


def _pick(idx, method, task, backend="mjx", disturbance="none", n_history=None):
    """The entry for these settings; with ``n_history=None`` the default history (4) or any."""
    cands = [v for k, v in idx.items() if k[:4] == (method, task, backend, disturbance)]
    if n_history is not None:
        cands = [v for v in cands if v.get("n_history") == n_history]
    elif len(cands) > 1:
        cands = [v for v in cands if v.get("n_history") in (4, None)] or cands
    return max(cands, key=lambda v: v["n_episodes"]) if cands else None


def policy_tables(policy: list[tuple[Path, dict[str, Any]]]) -> list[str]:
    policy = [(p, d) for p, d in policy if not _ablation(p)]
    idx = _policy_index(policy)
    rows = [d for _, d in policy]
    methods = _methods(rows)
    md = [
        "### Policy learning in simulation (mean score; paper Table 1)",
        "",
        "Ours: mean of the per-episode max coverage score in MJX over the evaluated seeds, 95 % interval "
        "(percentile bootstrap over the episodes), n = episodes, of the checkpoint evaluated (the final one "
        "unless stated). "
        "Paper numbers in parentheses: the best checkpoint of rollouts on the 50 test seeds (the UVA and "
        "Diffusion Policy protocol; `uva-eval policy --all-checkpoints` reports both).",
        "",
        "| method | PushT | PushT-M |",
        "| --- | --- | --- |",
    ]
    for m in sorted(set(methods) | set(PAPER_POLICY), key=lambda x: (METHOD_ORDER + [x]).index(x)):
        cells = []
        for task in ("pusht", "pusht_m"):
            ours = _pick(idx, m, task)
            paper = PAPER_POLICY.get(m, {}).get(task)
            cells.append(f"{_cell(ours)} ({_fmt(paper)})" if ours else f"– ({_fmt(paper)})")
        md.append(f"| {m} | " + " | ".join(cells) + " |")
    md.append("")

    if any(k[3] != "none" for k in idx):
        md += [
            "### Visual disturbances on PushT (mean score; paper Table 4)",
            "",
            "| method | " + " | ".join(DISTURB_NAMES[d] for d in DISTURBANCES) + " |",
            "| --- |" + " --- |" * len(DISTURBANCES),
        ]
        for m in sorted(set(methods) | set(PAPER_DISTURB), key=lambda x: (METHOD_ORDER + [x]).index(x)):
            cells = []
            for dist in DISTURBANCES:
                ours = _pick(idx, m, "pusht", disturbance=dist)
                paper = PAPER_DISTURB.get(m, {}).get(dist)
                cells.append(f"{_fmt(ours['mean_score']) if ours else '–'} ({_fmt(paper)})")
            md.append(f"| {m} | " + " | ".join(cells) + " |")
        md.append("")

    # the sweep: methods evaluated on PushT-M at more than one history length
    by_method: dict[str, set] = {}
    for k in idx:
        if k[1] == "pusht_m" and k[2] == "mjx" and k[3] == "none" and k[4] is not None:
            by_method.setdefault(k[0], set()).add(k[4])
    swept = [m for m in methods if len(by_method.get(m, ())) > 1]
    hist = sorted(set().union(*(by_method[m] for m in swept))) if swept else []
    if hist:
        md += [
            "### Robustness to history length on PushT-M (mean score; paper Fig. 7, no numbers given)",
            "",
            "| method | " + " | ".join(f"h={h}" for h in hist) + " |",
            "| --- |" + " --- |" * len(hist),
        ]
        for m in swept:
            cells = [_fmt((_pick(idx, m, "pusht_m", n_history=h) or {}).get("mean_score")) for h in hist]
            md.append(f"| {m} | " + " | ".join(cells) + " |")
        md.append("")

    md += paired_table(policy)
    pairs = _crosssim_pairs(policy)
    if pairs:
        md += [
            "### Cross-simulator check (same policy, MJX vs gym-pusht 0.1.8)",
            "",
            "| method | task | MJX | gym-pusht | gym − MJX |",
            "| --- | --- | --- | --- | --- |",
        ]
        for a, b in pairs:
            m = a.get("method", "UVA")
            md.append(f"| {m} | {a['task']} | {_cell(a)} | {_cell(b)} | {b['mean_score'] - a['mean_score']:+.2f} |")
        md.append("")
    return md


def _crosssim_pairs(policy: list[tuple[Path, dict[str, Any]]]) -> list[tuple[dict[str, Any], dict[str, Any]]]:
    """(MJX, gym-pusht) evaluations of the same policy: of the same lease variant, else of the same
    ``checkpoint`` where the summaries name one, else of the same method and task (the default
    dynamics preferred, then most episodes)."""
    groups: dict[tuple, dict[str, list[dict[str, Any]]]] = {}
    for p, d in policy:
        if d.get("disturbance", "none") != "none":
            continue
        lease = _lease_of(p)
        k = (d.get("method", "UVA"), d["task"], (lease[0].name, lease[2]) if lease else d.get("checkpoint"))
        groups.setdefault(k, {}).setdefault(d["backend"], []).append(d)
    out = []
    for k in sorted(groups, key=lambda k: (METHOD_ORDER + [k[0]]).index(k[0])):
        g = groups[k]
        if g.get("mjx") and g.get("gym"):
            a = max(g["mjx"], key=lambda d: (d.get("dynamics", "pymunk") == "pymunk", d["n_episodes"]))
            out.append((a, max(g["gym"], key=lambda d: d["n_episodes"])))
    return out


def mpc_table(mpc: list[tuple[Path, dict[str, Any]]]) -> list[str]:
    md = ["### Forward dynamics as a planner: two-block pushing (success rate; paper Table 6)", ""]
    if not mpc:
        paper = {"base": (0.20, 0.50, 0.60, 0.20, 0.38), "base+uva": (0.80, 0.70, 0.50, 0.40, 0.60),
                 "base+gt": (0.80, 0.80, 0.70, 0.70, 0.75)}  # fmt: skip
        md += ["_No `uva-eval mpc` results yet; the paper's (DP-C base):_", "",
               "| method | R-R | R-G | G-R | G-G | avg |", "| --- | --- | --- | --- | --- | --- |"]  # fmt: skip
        md += [f"| {k} | " + " | ".join(f"– ({x:.2f})" for x in v) + " |" for k, v in paper.items()]
        return md + [""]
    _, d = max(mpc, key=lambda x: x[0].stat().st_mtime)
    st = d.get("settings", {})
    cols = list(st.get("specs", ["R-R", "R-G", "G-R", "G-G"])) + ["avg"]
    md += [
        f"Ours: {st.get('episodes_per_assignment', '?')} episodes per assignment, K={st.get('proposals', '?')} "
        f"proposals, {st.get('execute', '?')} steps executed per plan. Paper numbers (DP-C as the base) in "
        "parentheses.",
        "",
        "| method | " + " | ".join(cols) + " |",
        "| --- |" + " --- |" * len(cols),
    ]
    labels = {"base": "base policy", "base+uva": "base + UVA dynamics", "base+gt": "base + GT simulator"}
    for name, row in d.get("table", {}).items():
        paper = d.get("paper", {}).get(name, {})
        md.append(
            f"| {labels.get(name, name)} | "
            + " | ".join(f"{_fmt(row.get(c))} ({_fmt(paper.get(c))})" for c in cols)
            + " |"
        )
    md.append("")
    return md


def _ci(row: dict[str, Any], key: str, nd: int) -> str:
    if row.get(key) is None:
        return "–"
    lo, hi = row.get(f"{key}_ci95", [None, None])
    return f"{row[key]:.{nd}f}" + (f" [{lo:.{nd}f}, {hi:.{nd}f}]" if lo is not None else "")


def inverse_table(inv: list[tuple[Path, dict[str, Any]]]) -> list[str]:
    md = ["### Inverse dynamics (action L2 on held-out windows)", ""]
    if not inv:
        return md + ["_No `uva-eval inverse` results found._", ""]
    _, d = max(inv, key=lambda x: x[0].stat().st_mtime)
    md += [
        f"Units: {d.get('action_units', 'env units')}; {d.get('n_windows', '?')} windows. The paper's table is on "
        "UMI (cm / degrees: UVA 0.75 cm, UniPi inverse dynamics 1.92 cm), not comparable in units.",
        "",
        "| predictor | inputs | L2 [95 % interval] |",
        "| --- | --- | --- |",
    ]
    for row in d.get("rows", []):
        r = {"l2": row.get("l2_mean"), "l2_ci95": row.get("ci95")}
        md.append(f"| {row['name']} | {row.get('inputs', '')} | {_ci(r, 'l2', 2)} |")
    md.append("")
    return md


def video_table(vid: list[tuple[Path, dict[str, Any]]]) -> list[str]:
    md = ["### Video generation (FVD, PSNR, SSIM on held-out windows; paper Table 5)", ""]
    if not vid:
        return md + ["_No `uva-eval video` results found._", ""]
    _, d = max(vid, key=lambda x: x[0].stat().st_mtime)
    fvd = d.get("fvd", {})
    md += [
        f"{d.get('n_clips', '?')} clips; FVD: {fvd.get('features', 'off') if fvd.get('enabled') else 'off'}. "
        "Paper (Libero10 FVD): UVA 1 step 89.36, 8 steps 51.10; UniPi 56.55 — another dataset, for orientation.",
        "",
        "| setting | FVD history+future | FVD future only | PSNR dB | SSIM |",
        "| --- | --- | --- | --- | --- |",
    ]
    for row in d.get("rows", []):
        md.append(
            f"| {row['name']} | {_ci(row, 'fvd', 1)} | {_ci(row, 'fvd_future', 1)} | {_ci(row, 'psnr', 2)} | "
            f"{_ci(row, 'ssim', 3)} |"
        )
    md.append("")
    return md


def _lease_rows(folder: Path, info: dict[str, Any]) -> list[dict[str, Any]]:
    """One row per variant of a lease (launch/lease_pusht.py's run_info.json): its task and final
    evaluation (``eval_NAME/summary.json``), samples seen and GPU-minutes. The variants of a lease
    share one GPU, so each is charged the whole wall time of the stages it used (data; the VAE and
    the latent cache unless it reads frames itself) plus its own training and final evaluation."""
    stages = {k: float(v or 0) for k, v in info.get("stages", {}).items()}
    rows = []
    for name, v in info.get("variants", {}).items():
        ev = _load(folder / f"eval_{name}" / "summary.json") if (folder / f"eval_{name}").is_dir() else None
        fe = v.get("final_eval") or {}
        used = stages.get("data", 0.0)
        if "dp_pusht" not in v.get("config", ""):  # UVA reads the VAE (and its latent cache)
            used += stages.get("vae", 0.0) + stages.get("latents", 0.0)
        minutes = None
        if v.get("train_s"):
            minutes = (used + float(v["train_s"]) + float(fe.get("seconds") or 0)) / 60
        bs, steps = v.get("batch_size"), v.get("steps")
        rows.append({
            "lease": folder.name, "variant": name, "task": (ev or {}).get("task", "?"),
            "method": (ev or {}).get("method", "?"),
            "config": " ".join([v.get("config", "?"), *v.get("overrides", [])]),
            "steps": steps, "batch_size": bs, "samples": steps * bs if steps and bs else None,
            "gpu_minutes": minutes, "card": info.get("card", "?"), "date": info.get("date", "?"), "eval": ev,
        })  # fmt: skip
    return rows


def _per_seed(policy: list[tuple[Path, dict[str, Any]]], method: str, task: str) -> dict[int, float] | None:
    """Per-seed max reward of the MJX, undisturbed evaluation of ``method`` on ``task`` (the one with
    the most episodes), from the ``per_seed.json`` beside its summary."""
    cands = [(p, d) for p, d in policy if d.get("method", "UVA") == method and d["task"] == task
             and d["backend"] == "mjx" and d.get("disturbance", "none") == "none"
             and d.get("dynamics", "pymunk") == "pymunk" and (p.parent / "per_seed.json").exists()]  # fmt: skip
    if not cands:
        return None
    p, _ = max(cands, key=lambda pd: pd[1]["n_episodes"])
    rows = json.loads((p.parent / "per_seed.json").read_text())
    return {int(r["seed"]): float(r["max_reward"]) for r in rows}


def paired_difference(a: Sequence[float], b: Sequence[float], n_boot: int = 2000, seed: int = 0) -> dict[str, Any]:
    """Mean of ``a - b`` over paired episodes (same seeds), its percentile-bootstrap 95 % interval
    (seeded) and on how many seeds ``a`` scored higher / lower."""
    import numpy as np

    d = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    rng = np.random.default_rng(seed)
    means = d[rng.integers(0, len(d), (n_boot, len(d)))].mean(axis=1) if len(d) > 1 else np.array([-1.0, 1.0])
    lo, hi = np.quantile(means, [0.025, 0.975])
    return {"mean": float(d.mean()), "ci95": [float(lo), float(hi)], "n": len(d),
            "higher": int((d > 1e-6).sum()), "lower": int((d < -1e-6).sum())}  # fmt: skip


PAIRS = [("UVA", "DP-C"), ("UVA", "UVA-action"), ("DP-C", "UVA-action")]


def paired_table(policy: list[tuple[Path, dict[str, Any]]]) -> list[str]:
    """Differences on the same seeds: every method against holding still, and UVA against the
    baselines. Paired, so a difference is measured more tightly than the two intervals suggest."""
    # methods are paired within one lease (the same data and GPU time), holding still with every group;
    # evaluations outside a lease form one group
    groups: dict[str, list[tuple[Path, dict[str, Any]]]] = {}
    still = [(p, d) for p, d in policy if d.get("method") == "hold still"]
    for p, d in policy:
        if d.get("method") != "hold still":
            lease = _lease_of(p)
            groups.setdefault(lease[0].name if lease else "", []).append((p, d))
    rows = []
    for task in ("pusht", "pusht_m"):
        for gname in sorted(groups, key=lambda g: (g != "", g)):
            members = groups[gname] + still
            found = {m: s for m in _methods(d for _, d in members) if (s := _per_seed(members, m, task))}
            pairs = [(m, "hold still") for m in found if m != "hold still"] + PAIRS
            for a, b in pairs:
                if a in found and b in found:
                    seeds = sorted(set(found[a]) & set(found[b]))
                    r = paired_difference([found[a][k] for k in seeds], [found[b][k] for k in seeds])
                    where = f" ({gname})" if gname else ""
                    rows.append(
                        f"| {task} | {a} − {b}{where} | {r['mean']:+.3f} [{r['ci95'][0]:+.3f}, {r['ci95'][1]:+.3f}] "
                        f"| {r['n']} | {r['higher']} / {r['lower']} |"
                    )
    if not rows:
        return []
    return [
        "### Paired differences on the same seeds (MJX)",
        "",
        "Mean per-seed score difference with its 95 % percentile-bootstrap interval over the seeds both "
        "evaluated; an interval that excludes 0 is a difference this many seeds can tell.",
        "",
        "| task | difference | mean [95 %] | seeds | seeds higher / lower |",
        "| --- | --- | --- | --- | --- |",
        *rows,
        "",
    ]


def runs_table(runs: list[tuple[Path, dict[str, Any]]]) -> list[str]:
    if not runs:
        return []
    leases = [(p.parent, d) for p, d in runs if "variants" in d]
    trains = [(p, d) for p, d in runs if "variants" not in d]
    md = ["### Training runs", ""]
    if leases:
        md += [
            "Every GPU lease behind the tables (`launch/lease_pusht.py`), one row per model; the final EMA "
            "params evaluated on the 50 DP test seeds in MJX. The models of one lease trained at the same "
            "time on its one GPU; each is charged the whole wall time of the stages it used.",
            "",
            "| lease | model | task | config | steps x batch | samples seen | GPU-minutes | card | date | "
            "final score [95 %] |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        ]
        commands = []
        for folder, d in sorted(leases, key=lambda x: (x[1].get("date", ""), str(x[0]))):
            for r in _lease_rows(folder, d):
                sxb = f"{r['steps']:,} x {r['batch_size']}" if r["samples"] else "?"
                samples = f"{r['samples'] / 1000:,.0f} k" if r["samples"] else "?"
                md.append(
                    f"| {r['lease']} | {r['method']} | {r['task']} | `{r['config']}` | {sxb} | {samples} | "
                    f"{_fmt(r['gpu_minutes'], 1)} | {r['card']} | {r['date']} | {_cell(r['eval'])} |"
                )
            commands.append(f"- {folder.name}: `{d.get('command', '?')}`")
        md += ["", "Commands:", "", *commands, ""]
    if trains:
        md += [
            "| run | config | steps | card | GPU-minutes | final loss |",
            "| --- | --- | --- | --- | --- | --- |",
        ]
        for p, d in trains:
            md.append(
                f"| {p.parent.name} | `{d.get('config', '?')}` | {d.get('steps', '?')} | {d.get('device', '?')} | "
                f"{_fmt(d.get('device_minutes'), 1)} | {_fmt(d.get('final_loss'), 4)} |"
            )
        md.append("")
    return md


def render(found: dict[str, list[tuple[Path, dict[str, Any]]]], roots: Sequence[str]) -> str:
    n = sum(len(v) for v in found.values())
    md = [
        BEGIN,
        "",
        "## Paper tables, ours beside the paper's (generated)",
        "",
        "Generated by `python docs/make_results.py --runs RUN_DIR... --write docs/RESULTS.md` from the JSON "
        "that `uva-eval` / `uva-train` write (each row's command, card and seeds are in its JSON); "
        f"this version read {n} result file(s) under {', '.join(f'`{r}`' for r in roots)}.",
        "",
    ]
    if n == 0:
        md += ["_No GPU-trained results yet (issue 8): the paper's numbers are shown, ours are `–`._", ""]
    md += runs_table(found["run"])
    md += policy_tables(found["policy"])
    md += mpc_table(found["mpc"])
    md += inverse_table(found["inverse"])
    md += video_table(found["video"])
    md.append(END)
    return "\n".join(md) + "\n"


def write_section(path: Path, section: str) -> None:
    text = path.read_text() if path.exists() else ""
    if BEGIN in text and END in text:
        head, rest = text.split(BEGIN, 1)
        tail = rest.split(END, 1)[1].lstrip("\n")
        text = head + section + tail
    else:
        text = text.rstrip("\n") + "\n\n" + section
    path.write_text(text)


# headline names of docs/results/summary.json: (method, task, backend) of a lease's final evaluation
HEADLINES = {
    ("UVA", "pusht", "mjx"): "pusht_uva_mean_score",
    ("UVA", "pusht", "gym"): "pusht_uva_gym_mean_score",
    ("DP-C", "pusht", "mjx"): "pusht_dpc_mean_score",
    ("UVA-action", "pusht", "mjx"): "pusht_uva_action_mean_score",
    ("UVA", "pusht_m", "mjx"): "pushtm_uva_mean_score",
    ("DP-C", "pusht_m", "mjx"): "pushtm_dpc_mean_score",
}


TASK_KEY = {"pusht": "pusht", "pusht_m": "pushtm"}


def _leases(results: Path) -> list[tuple[Path, dict[str, Any]]]:
    """Every committed lease result (a folder with ``run_info.json``, as launch/lease_pusht.py returns
    it), oldest date first."""
    out = [(p.parent, d) for p in sorted(results.rglob("run_info.json")) if (d := _load(p)) and "variants" in d]
    return sorted(out, key=lambda x: (x[1].get("date", ""), str(x[0])))


def headline_summary(results: Path) -> dict[str, dict[str, Any]]:
    """``{NAME: {"value", "card", "date", "command"}}`` from the committed raw JSON under ``results``:
    each lease's final evaluations (``eval_*/summary.json``) by :data:`HEADLINES`, and the GPU-minutes
    of its UVA run (every stage up to and including its own training and evaluation; the variants of
    one lease share the GPU, so each is charged the whole wall time). A later date replaces an earlier."""
    out: dict[str, dict[str, Any]] = {}
    for folder, info in _leases(results):
        base = {"card": info.get("card", "?"), "date": info.get("date", "?"), "command": info.get("command", "?")}
        for p in sorted(folder.glob("eval_*/summary.json")):
            d = _load(p)
            if not d or "mean_score" not in d or _ablation(p):
                continue
            name = HEADLINES.get((d.get("method", "UVA"), d.get("task"), d.get("backend")))
            if name:
                out[name] = {"value": round(float(d["mean_score"]), 4), **base}
        for r in _lease_rows(folder, info):  # the GPU-minutes of the lease's UVA run, per task
            swept = _swept(info["variants"][r["variant"]])
            if r["method"] == "UVA" and not swept and r["gpu_minutes"] is not None:
                name = f"{TASK_KEY.get(r['task'], 'pusht')}_uva_gpu_minutes"
                out[name] = {"value": round(r["gpu_minutes"], 1), **base}
    return out


# overrides that change the official training semantics (attention-probability dropout 0.1 inside the
# attention, dropout 0.1 on projections): rows with them are not speed-ups of the official step
def _official_semantics(overrides: list[str] | None) -> bool:
    """Whether a train-step row's overrides keep the official dropout: not attention="cudnn" (no
    attention dropout; "cudnn_dropout" keeps it) and no attention / projection dropout of 0."""
    for item in overrides or []:
        k, _, v = item.partition("=")
        leaf = k.rsplit(".", 1)[-1]
        if leaf == "attention" and v == "cudnn":
            return False
        if leaf in ("attn_dropout", "proj_dropout"):
            try:
                if float(v) == 0.0:
                    return False
            except ValueError:
                pass
    return True


def _rows(path: Path) -> list[dict[str, Any]]:
    d = _load(path)
    return list(d.get("rows", [])) if isinstance(d, dict) else []


def speed_figures(folder: Path) -> dict[str, dict[str, Any]]:
    """Issue 24's figures of one speed run folder (``speed_run.json`` beside the JSON that
    ``benchmarks/device/lease_speed.sh`` writes): ratios = official time / ours, both timed in that
    folder's run on one card. Each figure carries what it came from (``detail``)."""
    out: dict[str, dict[str, Any]] = {}
    off_path = folder / "official_train_step.json"  # a run without the train step has none: no warning
    off_train = _load(off_path) if off_path.exists() else None
    if off_train and "step_ms" in off_train:
        off_ms = float(off_train["step_ms"]["median"])
        for inputs in ("latents", "frames"):
            best = None
            for f in sorted(folder.glob("train_step*.json")):
                for r in _rows(f):
                    if (
                        r.get("config") == "paper"
                        and r.get("inputs") == inputs
                        and int(r.get("batch", 0)) == 32
                        and "step_ms" in r
                        and _official_semantics(r.get("overrides"))
                        and (best is None or r["step_ms"] < best["step_ms"])
                    ):
                        best = r
            if best is not None:
                out[f"train_step_speedup_{inputs}"] = {
                    "value": round(off_ms / best["step_ms"], 2),
                    "detail": f"official {off_ms:.1f} ms / ours {best['step_ms']:.1f} ms "
                    f"({','.join(best.get('overrides') or []) or 'defaults'}), B=32",
                }
    off_lat: dict[int, float] = {}
    for f in sorted(folder.glob("official_latency*.json")):
        d = _load(f) or {}
        for r in d.get("results", []):
            if r.get("what") == "predict_action" and r.get("batch") == 1:
                off_lat[int(r["act_steps"])] = float(r["ms"]["median"])
    for steps, ms in sorted(off_lat.items()):
        ours = [
            {**r, "xla_flags": (_load(f) or {}).get("xla_flags", "")}
            for f in sorted(folder.glob("policy_latency*.json"))
            for r in _rows(f)
            if r.get("config") == "paper" and r.get("what") == "policy" and r.get("batch") == 1
            and int(r.get("steps", 0)) == steps and r.get("overrides", "-") == "-"
        ]  # fmt: skip
        if ours:
            best = min(ours, key=lambda r: r["median_ms"])
            flags = f", XLA_FLAGS={best['xla_flags']}" if best["xla_flags"] else ""
            out[f"policy_speedup_{steps}"] = {
                "value": round(ms / best["median_ms"], 2),
                "detail": f"official predict_action {ms:.1f} ms / ours {best['median_ms']:.2f} ms "
                f"({best['dtype']}{flags}), B=1",
            }
    evals = []
    for f in sorted(folder.glob("eval_speed*.json")):
        d = _load(f) or {}
        if d.get("episodes") == 50 and d.get("config") == "paper":
            env = "quasistatic dynamics"  # runs before 2026-12-23 name none
            if "dynamics" in d:
                env = f"{d['dynamics']} dynamics, solver {tuple(d['solver'])}"
            evals += [{**r, "env": env} for r in _rows(f)]
    if evals:
        best = min(evals, key=lambda r: r["warm_s"])
        hist = best.get("history")
        where = {"pipelined": ", history on the device, pipelined loop", None: ""}.get(hist, f", history on the {hist}")
        # the pipelined loop never waits for the policy: its GPU time shows in the env's waits
        split = "host-side split, asynchronous: " if hist == "pipelined" else ""
        if best.get("env_loops", "host") != "host":
            where += f", env loops on the {best['env_loops']}"
        if best.get("overrides", "-") != "-":
            where += f", {best['overrides']}"
        out["eval50_warm_s"] = {
            "value": round(float(best["warm_s"]), 2),
            "detail": f"{best['policy']} policy ({best['dtype']}, {best['steps']} action steps{where}): {split}policy "
            f"{best['policy_s']:.2f} s + env {best['env_s']:.2f} s ({best['env']}), compile + first run "
            f"{best['cold_s']:.1f} s",
        }
    # issue 23: MJX PushT env-steps/s at 16,384 envs (96x96 pixels) against gym-pusht in the same run
    envs = []
    for f in sorted(folder.glob("env_*.json")):
        d = _load(f) or {}
        for r in _rows(f):
            if r.get("envs") == 16384 and r.get("devices", 1) == 1 and d.get("gym_pusht_steps_per_s"):
                envs.append({**r, "gym": d["gym_pusht_steps_per_s"], "solver": d.get("solver", {}).get(r["dynamics"]),
                             "walls": (d.get("walls") or {}).get(r["dynamics"])})  # fmt: skip
    if envs:
        best = max(envs, key=lambda r: r["env_steps_per_s"])
        out["env_x_gym_pusht_16384"] = {
            "value": round(best["env_steps_per_s"] / best["gym"], 1),
            "detail": f"{best['env_steps_per_s']:,.0f} env-steps/s (96x96 pixels, {best['dynamics']} dynamics, "
            f"solver {tuple(best['solver'] or ())}{', ' + best['walls'] + ' walls' if best['walls'] else ''}) / "
            f"gym-pusht {best['gym']:.0f} on the host CPU",
        }
    return out


def speed_summary(results: Path) -> dict[str, dict[str, Any]]:
    """:func:`speed_figures` of every speed run under ``results`` with its card, date and command; a
    later run (date, then ``started_utc`` "HH:MM" where a run has it, then folder name) replaces an
    earlier one's figure of the same name."""
    out: dict[str, dict[str, Any]] = {}
    runs = [(p.parent, d) for p in sorted(results.rglob("speed_run.json")) if (d := _load(p))]
    order = lambda x: (x[1].get("date", ""), x[1].get("started_utc", ""), str(x[0]))  # noqa: E731
    for folder, info in sorted(runs, key=order):
        base = {"card": info.get("card", "?"), "date": info.get("date", "?"), "command": info.get("command", "?")}
        for name, fig in speed_figures(folder).items():
            out[name] = {**fig, **base, "run": folder.name}
    return out


def curves(results: Path) -> dict[str, list[tuple[int, float]]]:
    """Score vs samples seen of every lease variant: the in-training evaluations, then the final one."""
    out: dict[str, list[tuple[int, float]]] = {}
    for folder, info in _leases(results):
        bundle = _load(folder / "metrics_bundle.json") or {}
        for name, v in info["variants"].items():
            bs = int(v.get("batch_size") or 0)
            recs = [r for r in bundle.get(f"uva_{name}", []) if r.get("split") == "eval" and "mean_score" in r]
            pts = [(int(r["step"]) * bs, float(r["mean_score"])) for r in recs]
            fe = v.get("final_eval") or {}
            if fe.get("mean_score") is not None and v.get("steps"):
                pts.append((int(v["steps"]) * bs, float(fe["mean_score"])))
            ev = _load(folder / f"eval_{name}" / "summary.json") if (folder / f"eval_{name}").is_dir() else None
            task = {"pusht": "PushT", "pusht_m": "PushT-M"}.get((ev or {}).get("task"), "?")
            if pts and bs:
                out[f"{name}, {task} ({info.get('card', '?')}, {info.get('date', '?')})"] = pts
    return out


def plot_curves(
    series: dict[str, list[tuple[int, float]]], out: Path, hold_still: dict[str, float] | float | None = None
) -> None:
    """Mean score (0..1) against samples seen, one line per run, drawn with PIL (no matplotlib);
    ``hold_still`` ({label: score}) draws each trivial baseline as a grey line."""
    from PIL import Image, ImageDraw

    w, h, pad = 760, 420, 56
    img = Image.new("RGB", (w, h), "white")
    d = ImageDraw.Draw(img)
    xmax = max((x for v in series.values() for x, _ in v), default=1) or 1

    def xy(x: float, y: float) -> tuple[float, float]:
        return pad + x / xmax * (w - 2 * pad), h - pad - y * (h - 2 * pad)

    d.rectangle([pad, pad, w - pad, h - pad], outline="black")
    for y in (0.0, 0.25, 0.5, 0.75, 1.0):
        d.line([xy(0, y), xy(xmax, y)], fill="#dddddd")
        d.text((pad - 30, xy(0, y)[1] - 6), f"{y:.2f}", fill="black")
    for i in range(5):
        x = xmax * i / 4
        d.text((xy(x, 0)[0] - 12, h - pad + 6), f"{x / 1000:.0f}k", fill="black")
    d.text((w // 2 - 50, h - pad + 24), "samples seen", fill="black")
    d.text((pad, pad - 22), "mean score, 50 DP test seeds (MJX)", fill="black")
    holds = {"": hold_still} if isinstance(hold_still, int | float) else dict(hold_still or {})
    for j, (label, y) in enumerate(sorted(holds.items(), key=lambda kv: kv[1])):
        d.line([xy(0, y), xy(xmax, y)], fill="#999999", width=1)
        text = f"hold still {label} {y:.2f}".replace("  ", " ")
        d.text((w - pad - 150, xy(0, y)[1] - 14 - 12 * j), text, fill="#777777")
    colors = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b"]
    for i, (name, pts) in enumerate(series.items()):
        c = colors[i % len(colors)]
        pts = sorted(pts)
        if len(pts) > 1:
            d.line([xy(*p) for p in pts], fill=c, width=2)
        for p in pts:
            x, y = xy(*p)
            d.ellipse([x - 3, y - 3, x + 3, y + 3], fill=c)
        d.text((pad + 10, pad + 8 + 14 * i), name, fill=c)
    out.parent.mkdir(parents=True, exist_ok=True)
    img.save(out)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", nargs="+", default=["docs/results"], help="directories of uva-eval / uva-train outputs")
    p.add_argument("--write", default=None, help="replace the generated section of this markdown file")
    p.add_argument("--summary", default=None, help="write the headline figures of --results here (JSON)")
    p.add_argument("--results", default="docs/results", help="the committed raw JSON of the GPU runs")
    p.add_argument("--curves", default=None, help="draw score vs samples seen of every lease run (PNG)")
    p.add_argument("--hold-still", action="append", default=[], metavar="[LABEL=]SCORE",
                   help="a hold-still score drawn as a line on --curves (repeatable, e.g. PushT=0.076)")  # fmt: skip
    a = p.parse_args(argv)
    if a.summary:
        summ = {**headline_summary(Path(a.results)), **speed_summary(Path(a.results))}
        Path(a.summary).write_text(json.dumps(summ, indent=1, sort_keys=True) + "\n")
        print(f"wrote {a.summary}: {len(summ)} headline figure(s)")
    if a.curves:
        holds = {k: float(v) for k, _, v in (h.rpartition("=") for h in a.hold_still)}
        plot_curves(curves(Path(a.results)), Path(a.curves), holds)
        print(f"wrote {a.curves}")
    section = render(collect(a.runs), a.runs)
    if a.write:
        write_section(Path(a.write), section)
        print(f"wrote the generated section of {a.write}")
    else:
        print(section)
    return 0


if __name__ == "__main__":
    sys.exit(main())
