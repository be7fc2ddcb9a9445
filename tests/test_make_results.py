"""docs/make_results.py: result JSONs anywhere under the run dirs -> the paper tables, ours beside
the paper's, written between the markers of a markdown file (idempotent)."""

from __future__ import annotations

import json
from pathlib import Path

from conftest import load_script


def _mod():
    return load_script("docs/make_results.py")


def _summary(d: Path, **kw) -> None:
    d.mkdir(parents=True)
    s = dict(
        n_episodes=50,
        mean_score=0.5,
        mean_score_ci95=[0.4, 0.6],
        success_rate=0.3,
        task="pusht",
        backend="mjx",
        disturbance="none",
        method="UVA",
        n_history=4,
    )
    s.update(kw)
    (d / "summary.json").write_text(json.dumps(s))


def test_tables_from_run_dirs(tmp_path):
    mr = _mod()
    runs = tmp_path / "runs"
    _summary(runs / "uva" / "pusht", mean_score=0.81)
    _summary(runs / "uva" / "pusht_gym", backend="gym", mean_score=0.77, n_episodes=10)
    _summary(runs / "uva" / "pusht_m", task="pusht_m", mean_score=0.6)
    _summary(runs / "uva" / "h8", task="pusht_m", mean_score=0.55, n_history=8)
    _summary(runs / "dp" / "pusht", method="DP-C", mean_score=0.7)
    _summary(runs / "uva" / "bg", disturbance="background", mean_score=0.2)
    (runs / "junk.json").write_text("{not json")
    (runs / "mpc").mkdir()
    (runs / "mpc" / "mpc_table.json").write_text(
        json.dumps(
            {
                "settings": {"episodes_per_assignment": 10, "proposals": 100, "execute": 6},
                "table": {"base": {"R-R": 0.1, "R-G": 0.2, "G-R": 0.3, "G-G": 0.4, "avg": 0.25}},
                "paper": {"base": {"R-R": 0.2, "R-G": 0.5, "G-R": 0.6, "G-G": 0.2, "avg": 0.38}},
            }
        )
    )
    (runs / "inv").mkdir()
    (runs / "inv" / "inverse.json").write_text(
        json.dumps({"action_units": "px", "n_windows": 64, "rows": [{"name": "UVA", "l2_mean": 3.5, "ci95": [3, 4]}]})
    )
    (runs / "vid").mkdir()
    (runs / "vid" / "video.json").write_text(
        json.dumps(
            {
                "n_clips": 256,
                "fvd": {"enabled": True, "features": "logits"},
                "rows": [{"name": "K=8", "fvd": 40.0, "fvd_ci95": [30.0, 50.0], "psnr": 25.0, "psnr_ci95": [24, 26]}],
            }
        )
    )
    md = mr.render(mr.collect([runs]), [str(runs)])
    lines = md.splitlines()
    uva = next(x for x in lines if x.startswith("| UVA |"))
    assert "**0.81** [0.40, 0.60] (n=50) (0.98)" in uva and "**0.60**" in uva and "(0.88)" in uva
    assert next(x for x in lines if x.startswith("| DP-C |")).count("**0.70**") == 1
    assert "UniPi" in md  # paper-only rows stay, with "–" for ours
    assert "| UVA | pusht |" in md and "-0.04 |" in md  # cross-simulator gym − MJX
    assert "h=4 | h=8" in md and "| UVA | 0.60 | 0.55 |" in md  # history sweep
    assert "| UVA | 0.81 (0.98) | 0.20 (0.35) |" in md  # disturbances: normal, bg color
    assert "| base policy | 0.10 (0.20) | 0.20 (0.50) |" in md

    assert "| UVA |  | 3.50 [3.00, 4.00] |" in md
    assert "| K=8 | 40.0 [30.0, 50.0] | – | 25.00 [24.00, 26.00] | – |" in md

    out = tmp_path / "RESULTS.md"
    out.write_text("# Results\n\nhand-written text\n")
    mr.main(["--runs", str(runs), "--write", str(out)])
    mr.main(["--runs", str(runs), "--write", str(out)])  # replaces, does not duplicate
    text = out.read_text()
    assert text.count(mr.BEGIN) == 1 and text.startswith("# Results\n\nhand-written text")


def _lease(folder: Path, date: str, scores: dict[str, float], task: str = "pusht") -> None:
    """A lease result as launch/lease_pusht.py returns it: run_info, metrics bundle, final evals."""
    methods = {"uva": "UVA", "dpc": "DP-C", "uva_action": "UVA-action"}
    variants = {}
    bundle = {}
    for name, score in scores.items():
        _summary(folder / f"eval_{name}", mean_score=score, method=methods[name], task=task)
        config = "configs/dp_pusht.py:small" if name == "dpc" else "configs/uva_pusht.py:small"
        variants[name] = {"config": config, "batch_size": 32, "steps": 4000, "train_s": 600.0,
                          "final_eval": {"mean_score": score, "seconds": 60.0}}  # fmt: skip
        bundle[f"uva_{name}"] = [{"step": 2000, "split": "eval", "mean_score": score / 2},
                                 {"step": 2000, "split": "train", "loss": 1.0}]  # fmt: skip
    info = {"card": "NVIDIA H200", "date": date, "command": "python launch/lease_pusht.py start ...",
            "stages": {"data": 60.0, "vae": 120.0, "latents": 30.0}, "variants": variants}  # fmt: skip
    (folder / "run_info.json").write_text(json.dumps(info))
    (folder / "metrics_bundle.json").write_text(json.dumps(bundle))


def test_headline_summary_and_curves(tmp_path):
    mr = _mod()
    res = tmp_path / "results"
    _lease(res / "a", "2026-12-20", {"uva": 0.1, "dpc": 0.2})
    _lease(res / "b", "2026-12-21", {"uva": 0.3, "uva_action": 0.05})
    s = mr.headline_summary(res)
    # the later lease replaces the earlier figure; figures of the earlier one stay where not replaced
    assert s["pusht_uva_mean_score"] == {"value": 0.3, "card": "NVIDIA H200", "date": "2026-12-21",
                                         "command": "python launch/lease_pusht.py start ..."}  # fmt: skip
    assert s["pusht_dpc_mean_score"]["value"] == 0.2 and s["pusht_dpc_mean_score"]["date"] == "2026-12-20"
    assert s["pusht_uva_action_mean_score"]["value"] == 0.05
    assert s["pusht_uva_gpu_minutes"]["value"] == round((60 + 120 + 30 + 600 + 60) / 60, 1)
    assert all(set(v) == {"value", "card", "date", "command"} for v in s.values())
    c = mr.curves(res)
    assert c["uva, PushT (NVIDIA H200, 2026-12-21)"] == [(64000, 0.15), (128000, 0.3)]  # step x batch size
    out = tmp_path / "curves.png"
    mr.plot_curves(c, out, hold_still={"PushT": 0.1, "PushT-M": 0.05})
    from PIL import Image

    assert Image.open(out).size == (760, 420)
    # the CLI writes both, and the policy table reads the same folder
    assert mr.main(["--runs", str(res), "--summary", str(tmp_path / "s.json"), "--results", str(res)]) == 0
    assert json.loads((tmp_path / "s.json").read_text()) == s


def test_pusht_m_lease_and_runs_table(tmp_path):
    """A PushT-M lease has its own headline names (it does not replace PushT's GPU-minutes); DP-C,
    which reads frames, is not charged the VAE and latent-cache stages; the runs table has one row per
    model with its samples seen, GPU-minutes, card and score, and the lease's command."""
    mr = _mod()
    res = tmp_path / "results"
    _lease(res / "a", "2026-12-21", {"uva": 0.3, "dpc": 0.5})
    _lease(res / "m", "2026-12-22", {"uva": 0.2, "dpc": 0.25}, task="pusht_m")
    s = mr.headline_summary(res)
    assert s["pusht_uva_mean_score"]["value"] == 0.3 and s["pushtm_uva_mean_score"]["value"] == 0.2
    assert s["pushtm_dpc_mean_score"]["value"] == 0.25 and s["pusht_dpc_mean_score"]["value"] == 0.5
    assert s["pusht_uva_gpu_minutes"]["date"] == "2026-12-21" and s["pushtm_uva_gpu_minutes"]["date"] == "2026-12-22"
    rows = {
        (r["lease"], r["variant"]): r
        for r in mr._lease_rows(res / "m", json.loads((res / "m" / "run_info.json").read_text()))
    }
    assert rows[("m", "dpc")]["gpu_minutes"] == (60 + 600 + 60) / 60  # data + own training + own eval
    assert rows[("m", "uva")]["gpu_minutes"] == (60 + 120 + 30 + 600 + 60) / 60
    md = "\n".join(mr.runs_table(mr.collect([res])["run"]))
    dpc_m = next(x for x in md.splitlines() if x.startswith("| m | DP-C | pusht_m |"))
    assert "| 4,000 x 32 | 128 k | 12.0 | NVIDIA H200 | 2026-12-22 | **0.25** [0.40, 0.60] (n=50) |" in dpc_m
    assert "- m: `python launch/lease_pusht.py start ...`" in md
    assert mr.curves(res)["dpc, PushT-M (NVIDIA H200, 2026-12-22)"][-1] == (128000, 0.25)


def test_paired_differences_on_the_same_seeds(tmp_path):
    """Each method against holding still and UVA against DP-C, per seed over the seeds both ran."""
    mr = _mod()
    runs = tmp_path / "runs"
    per = {"UVA": [0.5, 0.4, 0.3, 0.2], "DP-C": [0.1, 0.1, 0.1, 0.1], "hold still": [0.1, 0.2, 0.1, 0.2]}
    for m, scores in per.items():
        d = runs / m.replace(" ", "_")
        _summary(d, method=m, task="pusht_m", mean_score=sum(scores) / 4, n_episodes=4)
        rows = [{"seed": 100000 + i, "max_reward": x, "success": False, "steps": 300} for i, x in enumerate(scores)]
        (d / "per_seed.json").write_text(json.dumps(rows))
    r = mr.paired_difference(per["UVA"], per["DP-C"])
    assert abs(r["mean"] - 0.25) < 1e-9 and r["higher"] == 4 and r["lower"] == 0
    assert 0.1 < r["ci95"][0] <= 0.25 <= r["ci95"][1] < 0.4
    md = "\n".join(mr.paired_table(mr.collect([runs])["policy"]))
    assert "| pusht_m | UVA − hold still | +0.200 [" in md and "| 4 | 4 / 0 |" in md
    assert "| pusht_m | DP-C − hold still | -0.050 [" in md and "| 4 | 0 / 2 |" in md
    assert "| pusht_m | UVA − DP-C | +0.250 [" in md and "UVA-action" not in md


def test_speed_summary_ratios_from_the_same_run_and_later_runs_replace(tmp_path):
    """Issue 24's figures: official / ours from one run folder; rows that drop the official
    dropout semantics never count; a later run's figure replaces an earlier one's."""
    mr = _mod()

    def run(name, date, off_step, ours_rows, off_b1, pol_rows, eval_rows, started=None):
        d = tmp_path / name
        d.mkdir()
        info = {"card": "H100", "date": date, "command": f"cmd {name}"}
        (d / "speed_run.json").write_text(json.dumps(info | ({"started_utc": started} if started else {})))
        (d / "official_train_step.json").write_text(json.dumps({"step_ms": {"median": off_step}}))
        (d / "train_step.json").write_text(json.dumps({"rows": ours_rows}))
        res = [{"what": "predict_action", "batch": 1, "act_steps": s, "ms": {"median": ms}} for s, ms in off_b1.items()]
        res.append({"what": "predict_action", "batch": 56, "act_steps": 16, "ms": {"median": 1.0}})
        (d / "official_latency.json").write_text(json.dumps({"results": res}))
        (d / "policy_latency_bf16.json").write_text(json.dumps({"rows": pol_rows}))
        (d / "eval_speed.json").write_text(json.dumps({"config": "paper", "episodes": 50, "rows": eval_rows}))

    def tr(inputs, ms, ov=()):
        return {"config": "paper", "inputs": inputs, "batch": 32, "step_ms": ms, "overrides": list(ov)}

    def pol(steps, ms, b=1, ov="-"):
        return {"config": "paper", "what": "policy", "batch": b, "steps": steps, "median_ms": ms, "dtype": "bf16",
                "overrides": ov}  # fmt: skip

    ev = {"policy": "streaming", "dtype": "bf16", "steps": 100, "policy_s": 3.0, "env_s": 1.0, "cold_s": 50.0}
    run(
        "a",
        "2026-01-01",
        600.0,
        [
            tr("latents", 300.0),
            tr("latents", 100.0, ["model.trunk.attn_dropout=0.0"]),
            tr("latents", 120.0, ["model.trunk.attention=cudnn"]),  # no attention dropout: not counted
            tr("frames", 400.0),
            tr("frames", 300.0, ["model.trunk.attention=cudnn_dropout", "model.trunk.attn_dropout=0.1"]),
        ],
        {16: 90.0, 100: 400.0},
        [pol(16, 9.0), pol(100, 20.0), pol(16, 1.0, b=56), pol(16, 0.5, ov="x=1")],
        [{**ev, "warm_s": 4.0}, {**ev, "warm_s": 6.0}],
    )
    s = mr.speed_summary(tmp_path)
    assert s["train_step_speedup_latents"]["value"] == 2.0  # the attn_dropout=0 and cudnn rows are not counted
    assert s["train_step_speedup_frames"]["value"] == 2.0  # cudnn_dropout keeps the dropout: it counts
    assert s["policy_speedup_16"]["value"] == 10.0 and s["policy_speedup_100"]["value"] == 20.0
    assert s["eval50_warm_s"]["value"] == 4.0
    assert {s[k]["card"] for k in s} == {"H100"} and s["eval50_warm_s"]["command"] == "cmd a"
    run("b", "2026-01-02", 700.0, [tr("latents", 200.0)], {16: 80.0}, [pol(16, 8.0)], [{**ev, "warm_s": 5.0}])
    s = mr.speed_summary(tmp_path)
    assert s["train_step_speedup_latents"]["value"] == 3.5 and s["train_step_speedup_latents"]["run"] == "b"
    assert s["train_step_speedup_frames"]["run"] == "a"  # run b has no frames row
    assert s["policy_speedup_16"]["value"] == 10.0 and s["policy_speedup_100"]["run"] == "a"
    assert s["eval50_warm_s"]["value"] == 5.0
    # same date: the run started later replaces, whatever its folder's name
    run("d", "2026-01-03", 700.0, [], {16: 70.0}, [pol(16, 7.0)], [], started="18:24")
    run("c", "2026-01-03", 700.0, [], {16: 60.0}, [pol(16, 5.0)], [], started="15:50")
    assert mr.speed_summary(tmp_path)["policy_speedup_16"]["run"] == "d"


def test_swept_variants_listed_but_never_the_methods_figure_and_pairs_stay_within_one_lease(tmp_path):
    """A lease variant trained with config overrides (a sweep) gets its training-runs row but is not
    Table 1's figure nor a headline; a task override is not a sweep; paired differences pair methods
    of one lease only; the cross-simulator check pairs evaluations of the same checkpoint."""
    mr = _mod()
    res = tmp_path / "results"
    _lease(res / "a", "2026-12-21", {"uva": 0.3, "dpc": 0.5})
    _lease(res / "b", "2026-12-24", {"uva": 0.9})
    info = json.loads((res / "b" / "run_info.json").read_text())
    info["variants"]["uva"]["overrides"] = ["--config.model.action_agg_init=he"]
    (res / "b" / "run_info.json").write_text(json.dumps(info))
    _lease(res / "m", "2026-12-22", {"uva": 0.2}, task="pusht_m")
    info = json.loads((res / "m" / "run_info.json").read_text())
    info["variants"]["uva"]["overrides"] = ["--config.task=pusht_m"]
    (res / "m" / "run_info.json").write_text(json.dumps(info))
    assert mr._ablation(res / "b" / "eval_uva" / "summary.json")
    assert not mr._ablation(res / "m" / "eval_uva" / "summary.json")
    assert not mr._ablation(res / "a" / "eval_uva" / "summary.json")
    s = mr.headline_summary(res)
    assert s["pusht_uva_mean_score"]["value"] == 0.3 and s["pushtm_uva_mean_score"]["value"] == 0.2
    assert s["pusht_uva_gpu_minutes"]["date"] == "2026-12-21"
    # two checkpoints of the same method, each evaluated in MJX and one in gym: pairs by checkpoint
    runs = tmp_path / "runs"
    _summary(runs / "p1", method="DP-C", checkpoint="/ck1", mean_score=0.4)
    _summary(runs / "p2", method="DP-C", checkpoint="/ck2", mean_score=0.8, n_episodes=100)
    _summary(runs / "g1", method="DP-C", checkpoint="/ck1", backend="gym", mean_score=0.45)
    md = mr.render(mr.collect([res, runs]), [str(res), str(runs)])
    assert "| UVA | **0.30** [0.40, 0.60] (n=50) (0.98) | **0.20**" in md  # not the swept 0.9
    assert "**0.90**" in md.split("### Policy learning")[0]  # but listed among the training runs
    cross = md.split("### Cross-simulator check")[1]
    assert "| DP-C | pusht | **0.40** [0.40, 0.60] (n=50) | **0.45** [0.40, 0.60] (n=50) | +0.05 |" in cross
    # per-seed pairs inside one lease
    for lease, method, scores in (("a", "uva", [0.5, 0.5]), ("a", "dpc", [0.1, 0.1])):
        rows = [{"seed": 100000 + i, "max_reward": x} for i, x in enumerate(scores)]
        (res / lease / f"eval_{method}" / "per_seed.json").write_text(json.dumps(rows))
    md = "\n".join(mr.paired_table(mr.collect([res])["policy"]))
    assert "| pusht | UVA − DP-C (a) | +0.400 [" in md
