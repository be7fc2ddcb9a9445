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
    idx = _policy_index(policy)
    rows = [d for _, d in policy]
    methods = _methods(rows)
    md = [
        "### Policy learning in simulation (mean score; paper Table 1)",
        "",
        "Ours: mean of the per-episode max coverage score in MJX over the evaluated seeds, 95 % interval "
        "(normal approximation), n = episodes, of the checkpoint evaluated (the final one unless stated). "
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

    hist = sorted({k[4] for k in idx if k[1] == "pusht_m" and k[4] is not None})
    if len(hist) > 1:
        md += [
            "### Robustness to history length on PushT-M (mean score; paper Fig. 7, no numbers given)",
            "",
            "| method | " + " | ".join(f"h={h}" for h in hist) + " |",
            "| --- |" + " --- |" * len(hist),
        ]
        for m in methods:
            cells = [_fmt((_pick(idx, m, "pusht_m", n_history=h) or {}).get("mean_score")) for h in hist]
            md.append(f"| {m} | " + " | ".join(cells) + " |")
        md.append("")

    pairs = [
        (m, t) for m in methods for t in ("pusht", "pusht_m") if _pick(idx, m, t, "mjx") and _pick(idx, m, t, "gym")
    ]
    if pairs:
        md += [
            "### Cross-simulator check (same policy, MJX vs gym-pusht 0.1.8)",
            "",
            "| method | task | MJX | gym-pusht | gym − MJX |",
            "| --- | --- | --- | --- | --- |",
        ]
        for m, t in pairs:
            a, b = _pick(idx, m, t, "mjx"), _pick(idx, m, t, "gym")
            md.append(f"| {m} | {t} | {_cell(a)} | {_cell(b)} | {b['mean_score'] - a['mean_score']:+.2f} |")
        md.append("")
    return md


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


def runs_table(runs: list[tuple[Path, dict[str, Any]]]) -> list[str]:
    if not runs:
        return []
    md = [
        "### Training runs",
        "",
        "| run | config | steps | card | GPU-minutes | final loss |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for p, d in runs:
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
            if not d or "mean_score" not in d:
                continue
            name = HEADLINES.get((d.get("method", "UVA"), d.get("task"), d.get("backend")))
            if name:
                out[name] = {"value": round(float(d["mean_score"]), 4), **base}
        uva = info["variants"].get("uva")
        if uva and uva.get("train_s"):
            stages = sum(float(v or 0) for v in info.get("stages", {}).values())
            ev = float((uva.get("final_eval") or {}).get("seconds") or 0)
            out["pusht_uva_gpu_minutes"] = {"value": round((stages + float(uva["train_s"]) + ev) / 60, 1), **base}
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
            if pts and bs:
                out[f"{name} ({info.get('card', '?')}, {info.get('date', '?')})"] = pts
    return out


def plot_curves(series: dict[str, list[tuple[int, float]]], out: Path, hold_still: float | None = None) -> None:
    """Mean score (0..1) against samples seen, one line per run, drawn with PIL (no matplotlib)."""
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
    d.text((pad, pad - 22), "mean score, 50 DP test seeds (MJX PushT)", fill="black")
    if hold_still is not None:
        d.line([xy(0, hold_still), xy(xmax, hold_still)], fill="#999999", width=1)
        d.text((w - pad - 120, xy(0, hold_still)[1] - 14), f"hold still {hold_still:.2f}", fill="#777777")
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
    p.add_argument("--hold-still", type=float, default=None, help="the hold-still score, drawn as a line")
    a = p.parse_args(argv)
    if a.summary:
        summ = headline_summary(Path(a.results))
        Path(a.summary).write_text(json.dumps(summ, indent=1, sort_keys=True) + "\n")
        print(f"wrote {a.summary}: {len(summ)} headline figure(s)")
    if a.curves:
        plot_curves(curves(Path(a.results)), Path(a.curves), a.hold_still)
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
