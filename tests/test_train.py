"""Training end to end: the CLI, its outputs, convergence, and every config option."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from tests.conftest import ROOT, compose_config, run_cli
from tests.session_files import write_session
from torchcoadapt.config.schema import to_config
from torchcoadapt.train import train

TAGS = [
    "machine/theta_deg",
    "machine/grad",
    "machine/baseline",
    "task/return",
    "task/reward",
    "task/steps",
    "task/success",
]
SUMMARY_KEYS = [
    "theta_deg",
    "theta_deg_tail",
    "theta_deg_per_learner",
    "optimum_deg",
    "updates",
    "trials",
    "trial_steps",
    "train_s",
    "wall_s",
    "seed",
]


def _events(run_dir: Path) -> EventAccumulator:
    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0, "images": 0})
    acc.Reload()
    return acc


def test_cli_smoke_run_writes_summary_hydra_record_and_events(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    proc = run_cli("torchcoadapt.train", "human=ideal", "debug=smoke", f"hydra.run.dir={run_dir}")
    assert proc.returncode == 0, proc.stderr
    assert "final theta" in proc.stdout + proc.stderr
    assert (run_dir / ".hydra" / "config.yaml").is_file()
    summary = json.loads((run_dir / "summary.json").read_text())
    for key in SUMMARY_KEYS:
        assert key in summary, key
    assert summary["updates"] == 3 and summary["trials"] == 3 * 4 * 2
    assert len(summary["theta_deg_per_learner"]) == 2
    assert summary["optimum_deg"] == -10.0
    assert summary["trial_steps"] > 0 and summary["wall_s"] >= summary["train_s"] > 0
    acc = _events(run_dir)
    tags = acc.Tags()
    for tag in TAGS:
        assert tag in tags["scalars"], tag
        assert len(acc.Scalars(tag)) == 3
    assert "task/trajectories" in tags["images"]
    met = acc.Scalars("machine/theta_deg")[-1].value  # the machine the last update's trials met
    after = acc.Scalars("machine/theta_deg_after")[-1].value  # and its state after the last step
    assert met == pytest.approx(summary["theta_deg"], abs=1e-4)
    assert after == pytest.approx(summary["theta_deg_after"], abs=1e-4) and after != met


HEAVY_MODULES = ("sympy", "torch._dynamo", "matplotlib", "torch.utils.tensorboard")
"""Imports a plain training command must not make: each costs a run 0.3 to 1 s (sympy comes in
with any explicit gradient handed to ``backward``, ``torch._dynamo`` with ``torch.optim``)."""


def test_a_training_run_imports_nothing_heavy(tmp_path: Path) -> None:
    """The command as a user runs it, with pictures and checkpoints, then a look at what it imported."""
    code = (
        "import runpy, sys\n"
        f"sys.argv = ['train', 'human=ideal', 'debug=smoke', 'hydra.run.dir={tmp_path / 'run'}']\n"
        "try:\n    runpy.run_module('torchcoadapt.train', run_name='__main__')\n"
        "except SystemExit as e:\n    assert not e.code, e.code\n"
        f"print('IMPORTED', [m for m in {HEAVY_MODULES!r} if m in sys.modules])\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "run" / "summary.json").is_file()
    assert "IMPORTED []" in proc.stdout, proc.stdout


def test_short_run_moves_theta_most_of_the_way(tmp_path: Path) -> None:
    cfg = compose_config(
        ["train.updates=25", "train.trials_per_update=50", "train.population=8", "log.tensorboard=false"]
    )
    summary = train(cfg, tmp_path)
    assert summary["theta_deg"] < -7.5  # from 0 towards -10 (spread of the mean over 8 learners ~0.3)
    assert summary["curves"]["theta_deg_mean"][0] > -4.0  # it did start near 0


def test_other_twist_and_start_converge_to_minus_bias(tmp_path: Path) -> None:
    cfg = compose_config(
        [
            "env.bias_deg=-25",
            "policy.theta0_deg=5",
            "train.updates=50",
            "train.trials_per_update=50",
            "train.population=8",
            "log.tensorboard=false",
        ]
    )
    summary = train(cfg, tmp_path)
    assert summary["optimum_deg"] == 25.0
    assert abs(summary["theta_deg_tail"] - 25.0) < 1.0


def test_same_seed_same_summary(tmp_path: Path) -> None:
    over = ["debug=smoke", "log.tensorboard=false", "seed=3"]
    a = train(compose_config(over), tmp_path / "a")
    b = train(compose_config(over), tmp_path / "b")
    for key in ("theta_deg_per_learner", "trial_steps", "curves"):
        assert a[key] == b[key], key
    c = train(compose_config([*over[:-1], "seed=4"]), tmp_path / "c")
    assert c["theta_deg_per_learner"] != a["theta_deg_per_learner"]


def _options() -> list[str]:
    out = []
    for group_dir in sorted((ROOT / "conf").iterdir()):
        if group_dir.is_dir():
            out += [f"{group_dir.name}={p.stem}" for p in sorted(group_dir.glob("*.yaml"))]
    return out


@pytest.mark.parametrize("override", _options())
def test_every_config_option_composes_and_validates(override: str, tmp_path: Path) -> None:
    extra = []
    if override == "human=replay":  # the one option that needs a value of its own: a recorded session
        extra = [f"human.path={write_session(tmp_path / 'session.jsonl', [[0.0] * 12])}"]
    cfg = to_config(compose_config([override, *extra]))
    assert cfg.train.updates >= 1


@pytest.mark.parametrize(
    ("override", "needle"),
    [
        ("policy.sigma=[-1,0.1]", "policy.sigma"),
        ("estimator.gamma=2", "estimator.gamma"),
        ("train.trials_per_update=1", "train.trials_per_update"),
        ("human=nope", "human"),
        ("estimator.baseline=median", "estimator.baseline"),
        ("+nonsense=1", "nonsense"),
    ],
)
def test_bad_input_is_refused_before_any_work(tmp_path: Path, override: str, needle: str) -> None:
    run_dir = tmp_path / "run"
    proc = run_cli("torchcoadapt.train", override, f"hydra.run.dir={run_dir}")
    out = proc.stdout + proc.stderr
    assert proc.returncode != 0
    assert needle in out
    assert "Traceback" not in out
    assert not (run_dir / "summary.json").exists()
    assert not run_dir.exists() or not any(run_dir.glob("events.*"))
