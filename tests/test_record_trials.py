"""``train.record_trials=K``: a run's trials in the session format, read back and fitted.

The recorded human is the project's adaptive human without noise on a person's clock, so that
its hand direction at each trial's first step is exactly the two-rate model's aim; the test
computes that aim with its own recursion of Smith et al.'s equations from the recorded screen
errors, and ``python -m torchcoadapt.fit`` must recover the human's parameters from the file.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from tests.conftest import compose_config, run_cli
from torchcoadapt.records.session import read_session
from torchcoadapt.run.trials import session_path
from torchcoadapt.train import train

TRUTH = {"a_fast": 0.92, "b_fast": 0.10, "a_slow": 0.99, "b_slow": 0.035}
"""The adaptive human's defaults (McDougle et al.'s two rates), set here explicitly."""
OVERRIDES = [
    "human=adaptive",
    *(f"human.{k}={v}" for k, v in TRUTH.items()),
    "human.planning_deg=0",
    "human.execution_deg=0",
    "train.timeline=person",
    "train.population=2",
    "train.record_trials=1",
    "train.trials_per_update=10",
    "train.updates=10",
    "env.bias_deg=30",
    "env.screen=24",
    "log.tensorboard=false",
    "log.progress=false",
]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run_dir = tmp_path_factory.mktemp("recorded")
    train(compose_config(OVERRIDES), run_dir)
    return run_dir


def _angle(v: list[float], w: list[float]) -> float:
    """Degrees from ``w`` to ``v``, written out here (not the package's signed_angle)."""
    return math.degrees(math.atan2(w[0] * v[1] - w[1] * v[0], w[0] * v[0] + w[1] * v[1]))


def test_only_the_first_k_learners_are_recorded(recorded: Path) -> None:
    assert session_path(recorded, 0).is_file()
    assert not session_path(recorded, 1).exists()
    lines = [json.loads(line) for line in session_path(recorded, 0).read_text().splitlines()]
    trials = [line for line in lines if line.get("type") == "trial"]
    # 100 trials were simulated; one that starts inside its target has no step and is not written
    assert lines[-1] == {"type": "end", "reason": "completed", "trials": len(trials)}
    assert 95 <= len(trials) <= 100 and trials[-1]["trial"] <= 99
    assert all(line["steps"] >= 1 for line in trials)  # nothing the reader would skip


def test_the_recorded_hand_directions_are_the_two_rate_models_aim(recorded: Path) -> None:
    session = read_session(session_path(recorded, 0))
    assert len(session.trials) >= 95  # a trial that starts inside its target has no step
    by_index = {t.index: t for t in session.trials}
    xf = xs = 0.0
    checked = 0
    for k in range(100):
        trial = by_index.get(k)
        if trial is None:  # it started inside its target: no step, and the human's states stay as they are
            continue
        to_go = (trial.target - trial.pos[0]).tolist()
        aim = _angle(trial.u[0].tolist(), to_go)
        assert aim == pytest.approx(xf + xs, abs=1e-9), k
        checked += 1
        clamp = bool(trial.distortion["clamp"])
        e = 0.0 if clamp else -_angle(trial.a[0].tolist(), (trial.target - trial.start).tolist())
        assert trial.block == 0 and trial.distortion["bias_deg"] == 30.0
        xf = TRUTH["a_fast"] * xf + TRUTH["b_fast"] * e
        xs = TRUTH["a_slow"] * xs + TRUTH["b_slow"] * e
    assert checked >= 95 and abs(xf + xs) > 5  # it adapted: the check saw a changing aim


def test_the_recorded_theta_is_the_machines_rotation_during_the_trials(recorded: Path) -> None:
    """The machine's action is ``R(theta) x`` plus its noise, the paper's ``R(theta)`` rotating by
    ``-theta``: the mean angle from the recorded joystick ``x`` to the recorded action ``a`` over
    an update's steps is ``-theta_deg``, within 4 standard errors (the policy's noise, sigma 0.1
    at |x| = 1: about 6 degrees a step)."""
    session = read_session(session_path(recorded, 0))
    updates: dict[int, list[float]] = {}
    thetas: dict[int, float] = {}
    for t in session.trials:
        u = t.index // 10
        thetas.setdefault(u, t.theta_deg)
        assert t.theta_deg == thetas[u]  # one machine per update
        updates.setdefault(u, []).extend(
            _angle(a, x) for a, x in zip(t.a.tolist(), t.x.tolist(), strict=True)
        )
    assert max(thetas.values()) - min(thetas.values()) > 5  # the machine learned
    for u, angles in updates.items():
        n = len(angles)
        mean = sum(angles) / n
        se = math.sqrt(sum((v - mean) ** 2 for v in angles) / (n - 1) / n)
        assert abs(mean + thetas[u]) < 4 * se, (u, mean, thetas[u], se)


def test_fit_recovers_the_recorded_humans_parameters(recorded: Path, tmp_path: Path) -> None:
    out = tmp_path / "fit"
    done = run_cli(
        "torchcoadapt.fit",
        f"session={session_path(recorded, 0)}",
        f"out={out}",
        "models=two_rate",
        "bootstrap=0",
        "recommend=false",
        "figures=false",
    )
    assert done.returncode == 0, done.stderr
    params = json.loads((out / "fit.json").read_text())["models"]["two_rate"]["params"]
    for key, value in TRUTH.items():
        assert params[key] == pytest.approx(value, rel=1e-4), key


@pytest.mark.parametrize("value", ["-1", "3"])
def test_a_bad_record_trials_is_refused_in_one_line(value: str, tmp_path: Path) -> None:
    done = run_cli("torchcoadapt.train", "human=adaptive", f"train.record_trials={value}",
                   "train.population=2", f"hydra.run.dir={tmp_path / 'run'}")  # fmt: skip
    assert done.returncode == 2, done.stderr
    errors = [line for line in done.stderr.splitlines() if line.startswith("error")]
    assert len(errors) == 1 and "train.record_trials" in errors[0], done.stderr
    assert not (tmp_path / "run" / "trials").exists()
