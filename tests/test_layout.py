"""The house's floors: every app is in the layers contract (so no app can import another), and no
function of the apps or the run layer is longer than about 60 lines."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import tomllib

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "torchcoadapt"
FLOORS = {"model", "engines", "records", "config", "learning", "run", "studies", "gym"}
LIMIT = 60


def _layers() -> list[str]:
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    contracts = pyproject["tool"]["importlinter"]["contracts"]
    return next(c for c in contracts if c["type"] == "layers" and "no app imports another" in c["name"])[
        "layers"
    ]


def test_every_app_is_an_independent_member_of_the_apps_layer() -> None:
    """An app is a top-level module or subpackage that is not a floor; the contract's first layer
    lists each one, separated by ``|`` (independent: an app-to-app import breaks the contract)."""
    apps = {p.stem for p in PACKAGE.glob("*.py") if p.stem != "__init__"}
    apps |= {p.name for p in PACKAGE.iterdir() if (p / "__init__.py").is_file()}
    apps -= FLOORS
    top = _layers()[0]
    assert ":" not in top  # ":" would let the apps import each other
    assert {m.strip().removeprefix("torchcoadapt.") for m in top.split("|")} == apps


def test_no_function_of_the_apps_or_the_run_layer_is_longer_than_60_lines() -> None:
    script = ROOT / "scripts" / "longest_functions.py"
    spec = importlib.util.spec_from_file_location("longest_functions", script)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["longest_functions"] = module
    spec.loader.exec_module(module)
    long = [f"{name} ({n} lines)" for n, name in module.functions(PACKAGE) if n > LIMIT]
    assert long == []
