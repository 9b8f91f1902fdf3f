"""The peer comparison: its criterion, its CLI, its refusals; the SB3 agents when installed."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("gymnasium")
from torchcoadapt import peers
from torchcoadapt.gym import compose
from torchcoadapt.model.policy import RotationPolicy


@pytest.fixture(scope="module")
def evaluator() -> peers.Evaluator:
    return peers.Evaluator.draw(compose(["human=ideal"]), K=64, observe_positions=False)


@pytest.mark.parametrize("theta_deg", [-10.0, -7.0, 0.0, -13.5])
def test_rotation_policy_error_is_its_distance_to_the_optimum(evaluator, theta_deg: float) -> None:
    policy = RotationPolicy(theta0_deg=theta_deg)

    def act(obs: np.ndarray, x: torch.Tensor) -> np.ndarray:
        return policy.mean(x)[0].detach().numpy()

    assert evaluator.error_deg(act) == pytest.approx(abs(theta_deg + 10.0), abs=1e-9)


def test_error_of_the_target_direction_itself_is_zero(evaluator) -> None:
    assert evaluator.error_deg(lambda obs, x: evaluator.direction.numpy()) == pytest.approx(0, abs=1e-9)


def test_reinforce_run_writes_results(tmp_path: Path) -> None:
    out = tmp_path / "peers"
    argv = ["--agents", "reinforce", "--seeds", "2", "--max-steps", "800", "--out", str(out)]
    assert peers.main([*argv, "human=ideal", "train.trials_per_update=8"]) == 0
    res = json.loads((out / "results.json").read_text())
    runs = res["runs"]
    assert [r["seed"] for r in runs] == [0, 1] and res["overrides"] == [
        "human=ideal",
        "train.trials_per_update=8",
    ]
    for r in runs:
        steps = [s for s, _ in r["curve"]]
        assert steps == sorted(steps) and r["env_steps"] == steps[-1]
        assert r["reached"] == (r["final_error_deg"] <= 1.0)
        assert r["reached"] or r["env_steps"] >= 800
        assert math.isfinite(r["wall_s"]) and r["wall_s"] > 0
    assert "| reinforce |" in (out / "results.md").read_text()


@pytest.mark.parametrize(
    "argv",
    [
        ["--max-steps", "sac=abc"],
        ["--max-steps", "dqn=10"],
        ["--seeds", "0"],
        ["env.bias_deg=999"],
        ["human=nobody"],
    ],
)
def test_bad_input_is_refused_and_nothing_written(tmp_path: Path, argv: list[str], capsys) -> None:
    out = tmp_path / "peers"
    with pytest.raises(SystemExit) as exit_:
        peers.main(["--agents", "reinforce", "--out", str(out), *argv])
    assert exit_.value.code == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith("error: ") and "not allowed" in line
    assert not out.exists()


def test_smoke_shrinks_the_comparison_but_keeps_what_is_asked(tmp_path: Path) -> None:
    args, caps, _ = peers.parse(["debug=smoke", "--max-steps", "sac=50", "--eval-every", "7"])
    assert args.smoke and args.seeds == 1 and args.eval_states == 32 and args.eval_every == 7
    assert caps == {**peers.SMOKE["caps"], "sac": 50}
    args, caps, _ = peers.parse(["human=ideal"])
    assert not args.smoke and args.seeds == 3 and args.eval_states == 256 and args.eval_every == 1000
    assert caps == peers.DEFAULT_MAX_STEPS


def test_sb3_agents_run_and_report(tmp_path: Path) -> None:
    pytest.importorskip("stable_baselines3")
    out = tmp_path / "peers"
    argv = [
        "--agents",
        "ppo",
        "sac",
        "--seeds",
        "1",
        "--max-steps",
        "ppo=64",
        "sac=120",
        "--eval-every",
        "60",
    ]
    assert peers.main([*argv, "--out", str(out), "human=ideal"]) == 0
    runs = {r["agent"]: r for r in json.loads((out / "results.json").read_text())["runs"]}
    assert runs["ppo"]["env_steps"] == 2048  # PPO collects whole rollouts of n_steps = 2048
    assert runs["sac"]["env_steps"] == 120
    assert all(math.isfinite(r["final_error_deg"]) for r in runs.values())
