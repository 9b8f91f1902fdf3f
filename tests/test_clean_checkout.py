"""Every command's smoke form, run as a new user would in a fresh clone: the checkout stays clean.

The commands write only under ``outputs/`` (git-ignored) unless told another path; the committed
figures under ``docs/`` are redrawn only by commands that name ``docs/``. The commands run side by
side (each chain in order), from a clone of this checkout's current state.
"""

from __future__ import annotations

import importlib.util
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT

PY = sys.executable
CHAINS = {
    "train, plots": f"{PY} -m torchcoadapt.train debug=smoke"
    f" && {PY} -m torchcoadapt.plots $(ls -d outputs/20*/*/ | head -1)",
    "play, analyze": f"{PY} -m torchcoadapt.play debug=smoke play.input=auto play.step_hz=0 play.trials=4"
    " play.instructions=false play.summary_s=0"
    f" && {PY} -m torchcoadapt.analyze session=$(ls outputs/play/*/*/session.jsonl | head -1)",
    "coadapt, coadapt_figures": f"{PY} -m torchcoadapt.coadapt debug=smoke"
    f" && {PY} -m torchcoadapt.coadapt_figures --smoke",
    "peers": f"{PY} -m torchcoadapt.peers debug=smoke",
    "figures": f"{PY} -m torchcoadapt.figures fig=6 debug=smoke",
    "train --help": f"{PY} -m torchcoadapt.train --help",
}


def _git(*args: str, cwd: Path = ROOT) -> str:
    return subprocess.run(["git", *args], cwd=cwd, check=True, capture_output=True, text=True).stdout.strip()


@pytest.fixture(scope="module")
def clone(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A clone of this checkout as it is now (uncommitted changes to tracked files included)."""
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    if _git("status", "--porcelain", "--untracked-files=normal"):
        state = _git("stash", "create") or _git("rev-parse", "HEAD")  # tracked changes, not untracked files
    else:
        state = _git("rev-parse", "HEAD")
    where = tmp_path_factory.mktemp("clone") / "torchcoadapt"
    _git("clone", "-q", "--shared", "--no-checkout", str(ROOT), str(where))
    _git("checkout", "-q", state, cwd=where)
    return where


@pytest.mark.slow  # over 10 s: pytest -m slow (CI runs it)
def test_every_commands_smoke_form_leaves_the_checkout_clean(clone: Path) -> None:
    chains = dict(CHAINS)
    if importlib.util.find_spec("pygame") is None:
        del chains["play, analyze"]
    if importlib.util.find_spec("gymnasium") is None or importlib.util.find_spec("stable_baselines3") is None:
        del chains["peers"]
    env = {
        **os.environ,
        "OMP_NUM_THREADS": "1",
        "SDL_VIDEODRIVER": "dummy",
        "PYGAME_HIDE_SUPPORT_PROMPT": "1",
    }
    env.pop("PYTHONPATH", None)
    procs = {
        name: subprocess.Popen(
            ["bash", "-c", cmd],
            cwd=clone,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for name, cmd in chains.items()
    }
    out = {name: p.communicate(timeout=300)[0] for name, p in procs.items()}
    for name, p in procs.items():
        assert p.returncode == 0, f"{name}:\n{out[name]}"
    assert _git("status", "--porcelain", "--untracked-files=all", cwd=clone) == ""
    # and what git ignores is only outputs/ and Python's byte-code caches
    ignored = _git("status", "--porcelain", "--ignored", "--untracked-files=normal", cwd=clone).splitlines()
    assert all(line.startswith("!! outputs/") or line.endswith("__pycache__/") for line in ignored), ignored
    assert (clone / "outputs" / "coadapt" / "figures" / "coadapt_map_adaptive.png").is_file()
    assert out["train --help"].startswith("python -m torchcoadapt.train")
    if "play, analyze" in out:
        assert re.search(r" 1 update[,:;]", out["play, analyze"]) and "1 updates" not in out["play, analyze"]


def test_the_commands_not_run_above_write_under_outputs_by_default() -> None:
    from torchcoadapt import bench, figures
    from torchcoadapt.config.schema import MapConfig

    assert bench.parse([]).out.parts[0] == "outputs"  # estimator_study and peers: outputs/<kind>/...
    assert figures.default_out("estimator_study").parts[:2] == ("outputs", "estimator_study")
    assert Path(MapConfig().figures_dir).parts[0] == Path(MapConfig().runs_dir).parts[0] == "outputs"
