"""The import-linter layers (pyproject.toml) name every module of the package.

A module left out of the layers contract is constrained by nothing; `lint-imports` in .ci/run
checks the imports of the modules that are named.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_every_module_and_subpackage_is_in_a_layer():
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())
    (contract,) = cfg["tool"]["importlinter"]["contracts"]
    named = {n.strip() for layer in contract["layers"] for n in layer.replace("|", ":").split(":")}
    pkg = ROOT / "online_wiener"
    modules = {p.stem for p in pkg.glob("*.py") if p.stem != "__init__"}
    modules |= {p.name for p in pkg.iterdir() if (p / "__init__.py").exists()}
    assert modules - named == set(), "add these to [tool.importlinter] layers"
    assert named - modules == set(), "layers name modules that do not exist"
