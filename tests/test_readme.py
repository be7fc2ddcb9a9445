"""README.md works as written: every Python block runs, the Layout table names every command, and
the pipeline commands run from a directory outside the repository with their relative paths (on
the tiny configs, with a few steps: sizes are the only thing the test changes)."""

from __future__ import annotations

import configparser
import json
import logging
import os
import re
import shlex

import pytest
from conftest import ROOT

README = (ROOT / "README.md").read_text()


def _blocks(lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", README, re.S)


def _console_scripts() -> dict[str, str]:
    cp = configparser.ConfigParser()
    cp.read(ROOT / "setup.cfg")
    lines = [ln.strip() for ln in cp["options.entry_points"]["console_scripts"].splitlines() if ln.strip()]
    return dict(tuple(part.strip() for part in ln.split("=", 1)) for ln in lines)


def _commands(block: str) -> list[list[str]]:
    """The shell commands of a bash block (continuations joined, comments dropped)."""
    text = block.replace("\\\n", " ")
    return [shlex.split(ln, comments=True) for ln in text.splitlines() if shlex.split(ln, comments=True)]


def test_layout_table_lists_every_command():
    layout = README[README.index("## Layout") : README.index("## Environments")]
    missing = [name for name in _console_scripts() if f"`{name}`" not in layout]
    assert not missing, f"README Layout table lacks {missing}"


@pytest.mark.slow
@pytest.mark.parametrize("index", range(len(_blocks("python"))))
def test_python_block_runs_as_written(index, tmp_path, monkeypatch):
    """Each ```python block, executed from an empty directory outside the repository."""
    monkeypatch.chdir(tmp_path)
    code = _blocks("python")[index]
    exec(compile(code, f"README.md python block {index}", "exec"), {"__name__": "__readme__"})


# ---- the pipeline commands ----------------------------------------------------------------------

# what the test adds to each README command: CPU-test sizes (later flags win in argparse)
SIZES = {
    "data_pipelines.generate": ["--batch", "2", "--max-steps", "24", "--keep-failures", "--val-ratio", "0"],
    "uva-train-vae": [
        "--config.train.steps=2",
        "--config.train.eval_every=0",
        "--config.train.eval_frames=8",
        "--config.train.eval_batch=8",
        "--config.train.n_samples=2",
        "--config.train.progress=false",
    ],
    "uva-train": [
        "--no-eval",
        "--config.train.num_steps=2",
        "--config.train.ckpt_every=2",
        "--config.train.log_every=1",
        "--config.train.val_every=0",
        "--config.train.tensorboard=false",
        "--config.train.progress=false",
        "--config.train.async_ckpt=false",
        "--config.train.mesh.num_devices=1",
        "--config.model.mode_dispatch=masked",  # one program for the five modes: a faster compile
    ],
    "uva-eval": ["--episodes", "2", "--max-steps", "4", "--num-steps", "2", "--videos", "1", "--no-progress"],
}


def _sized(cmd: list[str]) -> tuple[str, list[str]]:
    """(program, argv) of a README command at test size: tiny configs, 2 episodes."""
    if cmd[:2] == ["python", "-m"]:
        prog, argv = cmd[2], cmd[3:]
    else:
        prog, argv = cmd[0], cmd[1:]
    argv = [re.sub(r"(\.py:)small\b", r"\1tiny", a) for a in argv]
    if prog == "data_pipelines.generate":
        argv[argv.index("--episodes") + 1] = "2"
    return prog, argv + SIZES.get(prog, [])


def _main(prog: str):
    import importlib

    if prog == "data_pipelines.generate":
        from data_pipelines.generate import main

        return main
    module, func = _console_scripts()[prog].split(":")
    return getattr(importlib.import_module(module), func)


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    """Runs the README's "same pipeline at scale" block from an empty directory outside the
    repository; returns that directory and the warnings the commands logged."""
    block = next(b for b in _blocks("bash") if "data_pipelines.generate" in b and "uva-eval policy" in b)
    cmds = _commands(block)
    assert [c[0] if c[0] != "python" else c[2] for c in cmds] == [
        "data_pipelines.generate",
        "uva-train-vae",
        "uva-train",
        "uva-eval",
    ]
    work = tmp_path_factory.mktemp("first_hour")
    assert ROOT not in work.resolve().parents
    records: list[logging.LogRecord] = []
    handler = logging.Handler(logging.WARNING)
    handler.emit = records.append  # type: ignore[method-assign]
    logging.getLogger("uva_jax").addHandler(handler)
    old = os.getcwd()
    os.chdir(work)
    try:
        for cmd in cmds:
            prog, argv = _sized(cmd)
            assert _main(prog)(argv) == 0, (prog, argv)
    finally:
        os.chdir(old)
        logging.getLogger("uva_jax").removeHandler(handler)
    return work, records


@pytest.mark.slow
def test_readme_pipeline_runs_from_another_directory(pipeline):
    work, records = pipeline
    assert (work / "data/pusht/metadata.json").is_file()
    assert (work / "runs/vae/checkpoints").is_dir()
    assert (work / "runs/uva/checkpoints/2").is_dir()  # the first save, with a relative --workdir
    cfg = json.loads((work / "runs/uva/config.json").read_text())
    assert cfg["data"]["path"] == str(work / "data/pusht")  # saved absolute: the run reads it from anywhere
    assert cfg["train"]["vae_checkpoint"] == str(work / "runs/vae")
    assert not [r for r in records if "RANDOM frozen VAE" in r.getMessage()]  # the trained VAE was loaded
    s = json.loads((work / "eval_out/summary.json").read_text())
    assert s["n_episodes"] == 2 and 0.0 <= s["mean_score_ci95"][0] <= s["mean_score"] <= s["mean_score_ci95"][1] <= 1


@pytest.mark.slow
def test_export_serve_cache_and_info_take_relative_paths(pipeline, monkeypatch, capsys):
    from uva_jax.cli import cache, export, info, serve

    work, _ = pipeline
    monkeypatch.chdir(work)
    assert info.main(["--config", "configs/uva_pusht.py:tiny", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["params"]["trainable"] > 0
    argv = ["--checkpoint", "runs/uva/checkpoints", "--out", "exports/uva", "--platforms", "cpu", "--num-steps", "2"]
    assert export.main(argv) == 0
    assert json.loads(capsys.readouterr().out)["out"] == str(work / "exports/uva")
    policy = serve.load_policy(serve.build_parser().parse_args(["--export", "exports/uva"]))
    assert policy.metadata
    policy = serve.load_policy(serve.build_parser().parse_args(["--checkpoint", "runs/uva/checkpoints"]))
    assert policy.metadata
    argv = ["--vae", "runs/vae", "--data", "data/pusht", "--out", "cache", "--variants", "0", "--no-progress"]
    assert cache.main([*argv, "--config", "configs/uva_pusht.py:tiny"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["latent_cache"] == str(work / "cache/train") and (work / "cache/train/cache.json").is_file()
