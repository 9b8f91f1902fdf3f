"""Simulated participants with a person's timing play play's default session (benchmarks/participants.py).

The benchmark's population is play's session: one participant of it, trial for trial and draw for
draw, is a headless session of ``python -m torchcoadapt.play play.input=auto human=person``; and a
small population at play's defaults lands near the optimum, within a stated tolerance of the
measured share in docs/play.md.
"""

from __future__ import annotations

import importlib.util
import math
import sys

import pytest
import torch
from conftest import ROOT

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("participants", ROOT / "benchmarks" / "participants.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["participants"] = module
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow  # over 5 s: CI runs it with pytest -m slow
def test_one_participant_of_the_population_is_a_session_of_play(bench, tmp_path, monkeypatch) -> None:
    """Same seed, same config: the machine's end angle of a session of play itself and of a
    one-participant population agree to 1e-9 deg (play scores each step by autograd as the
    generic engine does; the two run the same step function, engines/step.py)."""
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    pytest.importorskip("pygame")
    short = ["play.trials=40", "train.trials_per_update=10"]
    session = bench.session_end(None, 3, short)
    population = bench.population_end(bench.play_config(*short, "seed=3"), 1, 3)
    assert session == pytest.approx(float(population[0]), abs=1e-9)
    assert abs(session) > 0.5  # the machine did move


@pytest.mark.slow
def test_a_small_population_at_plays_defaults_lands_near_the_optimum(bench) -> None:
    """16 participants at conf/play.yaml's defaults. docs/play.md measured the share within 2 deg
    on 100 participants; here it must be at least 90 % minus 3 standard errors of a share of 16
    (SE = sqrt(0.9 x 0.1 / 16) = 0.075: at least 68 %), and none may diverge."""
    cfg = bench.play_config()
    result = bench.Result.of(bench.population_end(cfg, 16, 11), -cfg.env.bias_deg)
    assert result.participants == 16
    assert result.landed >= 0.9 - 3 * math.sqrt(0.9 * 0.1 / 16)
    assert result.diverged == 0.0


def test_the_result_counts_shares_against_the_optimum(bench) -> None:
    theta = torch.tensor([-10.0, -11.9, -7.9, 25.0, float("nan")], dtype=torch.float64)
    r = bench.Result.of(theta, -10.0)
    assert (r.landed, r.diverged, r.participants) == (0.4, 0.4, 5)  # nan counts as diverged
    assert r.median_error == pytest.approx(2.1)
