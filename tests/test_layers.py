"""The package's layers flow one way (README, "Layout"): ``envs``, ``models`` and ``data`` import none
of each other; ``training``, ``evaluation`` and ``serving`` build on them but not on each other;
only ``cli`` sits on top. Checked on the source (every import statement, module-level or local)."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "uva_jax"
BASE = {"config", "utils"}
ALLOWED = {
    "config": set(),
    "utils": {"config"},
    "envs": BASE,
    "models": BASE,
    "data": BASE,
    "convert": BASE,
    "configs_io": BASE | {"models"},
    "training": BASE | {"configs_io", "models", "data"},
    "evaluation": BASE | {"configs_io", "models", "data", "envs"},
    "serving": BASE | {"configs_io", "models", "data"},
}


def _imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module == "uva_jax":
                out |= {a.name for a in node.names}
            elif node.module.startswith("uva_jax."):
                out.add(node.module.split(".")[1])
        elif isinstance(node, ast.Import):
            out |= {a.name.split(".")[1] for a in node.names if a.name.startswith("uva_jax.")}
    return out


def test_layers_flow_one_way():
    bad = []
    for f in sorted(ROOT.rglob("*.py")):
        rel = f.relative_to(ROOT)
        layer = rel.parts[0] if len(rel.parts) > 1 else rel.stem
        if layer in ("cli", "__init__"):
            continue
        assert layer in ALLOWED, f"uva_jax/{rel}: layer {layer!r} is not in this test's table"
        for target in _imports(f) - {layer} - ALLOWED[layer]:
            bad.append(f"uva_jax/{rel} ({layer}) imports uva_jax.{target}")
    assert not bad, "\n".join(bad)
