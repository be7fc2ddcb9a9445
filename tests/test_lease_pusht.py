"""launch/lease_pusht.py: variant specs (another config per variant for the baselines) and the
run_info that docs/make_results.py reads."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import load_script

ROOT = Path(__file__).resolve().parent.parent


def _mod():
    return load_script("launch/lease_pusht.py")


def test_variants_with_their_own_config():
    lp = _mod()
    v = lp.parse_variants(
        ["uva=", "uva_action=config=configs/uva_pusht.py:small,action_only=1",
         "dpc=config=configs/dp_pusht.py:small;train.batch_size=64"],
        "configs/uva_pusht.py:small",
    )  # fmt: skip
    assert v == {
        "uva": ("configs/uva_pusht.py:small", []),
        "uva_action": ("configs/uva_pusht.py:small,action_only=1", []),
        "dpc": ("configs/dp_pusht.py:small", ["--config.train.batch_size=64"]),
    }
    assert lp.uses_vae(v["uva_action"][0]) and not lp.uses_vae(v["dpc"][0])  # DP-C gets no VAE / latent cache
    assert lp.parse_variants([], "c") == {"default": ("c", [])}
    with pytest.raises(SystemExit, match="given twice"):
        lp.parse_variants(["a=", "a=x=1"], "c")
    with pytest.raises(SystemExit, match="letters/digits"):
        lp.parse_variants(["a-b="], "c")


def test_run_info(tmp_path, monkeypatch):
    lp = _mod()
    monkeypatch.setattr(lp, "ROOT", tmp_path)
    prog = [
        {"t": 1797887615.4, "stage": "start", "variants": {"uva": ["configs/uva_pusht.py:small"]},
         "argv": ["--episodes", "2000", "--variant", "uva_action=config=configs/uva_pusht.py:small;task=pusht_m"]},
        {"t": 1797887718.7, "stage": "data", "rc": 0, "seconds": 103.3},
        {"t": 1797887900.0, "stage": "uva", "variant": "uva", "rc": 0, "seconds": 980.0, "step": 6000},
        {"t": 1797889035.6, "stage": "eval", "variant": "uva", "rc": 0, "seconds": 90.0, "mean_score": 0.15},
    ]  # fmt: skip
    (tmp_path / "progress.jsonl").write_text("".join(json.dumps(r) + "\n" for r in prog))
    (tmp_path / "card.txt").write_text("NVIDIA H200, 143771 MiB\n")
    (tmp_path / "run" / "uva_uva").mkdir(parents=True)
    (tmp_path / "run" / "uva_uva" / "config.json").write_text(json.dumps({"train": {"batch_size": 32}}))
    info = lp.run_info()
    assert info["card"] == "NVIDIA H200" and info["date"] == "2026-12-21"
    # shell-safe: the ';' of a variant with two overrides is quoted, so the command can be pasted
    assert info["command"] == (
        "python launch/lease_pusht.py start --episodes 2000 "
        "--variant 'uva_action=config=configs/uva_pusht.py:small;task=pusht_m'"
    )
    assert info["stages"] == {"data": 103.3}
    u = info["variants"]["uva"]
    assert (u["config"], u["batch_size"], u["steps"], u["train_s"]) == ("configs/uva_pusht.py:small", 32, 6000, 980.0)
    assert u["final_eval"]["mean_score"] == 0.15


def test_every_variant_must_train_the_lease_task():
    lp = _mod()
    ok = lp.parse_variants(["uva=", "dpc=config=configs/dp_pusht.py:tiny,task=pusht_m"], "configs/uva_pusht.py:pusht_m")
    lp.check_tasks(ok, "pusht_m")
    bad = lp.parse_variants(["uva=", "dpc=config=configs/dp_pusht.py:tiny"], "configs/uva_pusht.py:pusht_m")
    with pytest.raises(SystemExit, match="variant 'dpc'.*trains task 'pusht' but --task is 'pusht_m'"):
        lp.check_tasks(bad, "pusht_m")
