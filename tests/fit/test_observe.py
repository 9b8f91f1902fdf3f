"""The observable and the seen error read from real ``play`` sessions of the project's adaptive
human: without noise the hand direction is the model's aim ``x_f + x_s``, so it must follow the
two-rate recursion driven by the seen errors, written out here from Smith et al.'s equations."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from tests.conftest import run_cli
from torchcoadapt.fit import observe


def _play(tmp_path: Path, *overrides: str) -> Path:
    out = tmp_path / "play"
    done = run_cli(
        "torchcoadapt.play",
        "play.input=auto",
        "human=adaptive",
        "play.trials=60",
        "play.step_hz=0",
        f"hydra.run.dir={out}",
        *overrides,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    return out / "session.jsonl"


@pytest.fixture
def headless(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    assert os.environ["SDL_VIDEODRIVER"] == "dummy"


@pytest.mark.slow  # over 5 s: CI runs it with pytest -m slow
@pytest.mark.usefixtures("headless")
def test_hand_direction_is_the_models_aim_on_a_play_session(tmp_path: Path) -> None:
    pytest.importorskip("pygame")
    path = _play(tmp_path, "human.planning_deg=0", "human.execution_deg=0", "env.bias_deg=20")
    (person,) = observe.read(path, min_trials=30)
    af, bf, as_, bs = 0.92, 0.10, 0.99, 0.035  # conf/human/adaptive.yaml's values
    xf = xs = 0.0
    for n in range(person.N):
        assert abs(float(person.y[n]) - (xf + xs)) < 1e-6, n
        e = float(person.e[n])
        xf, xs = af * xf + bf * e, as_ * xs + bs * e
    # and the seen error is the residual the pair left: twist + theta - aim, within the machine's noise
    resid = person.protocol.bias_deg + person.protocol.theta_deg - person.y
    assert float((person.e - resid).abs().max()) < 15.0
    assert float((person.e - resid).mean().abs()) < 1.0
