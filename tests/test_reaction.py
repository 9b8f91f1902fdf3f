"""A person's timing: no command before the reaction, a ramp, hesitations; through the generic
engine's step loop and through a session of play, checked against the equations written here."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from session_files import play_cfg

from torchcoadapt.config.schema import ConfigError, NoisyHumanConfig, to_config
from torchcoadapt.engines.generic import generic_rollout
from torchcoadapt.learning.factory import make_human
from torchcoadapt.model.human_models import AdaptiveHuman, NoisyHuman
from torchcoadapt.model.humans import REACTION_MS, HumanParams, IdealHuman, Observation
from torchcoadapt.model.policy import RotationPolicy
from torchcoadapt.model.task import ReachTask, TaskParams
from torchcoadapt.records.session import read_session

pytestmark = pytest.mark.usefixtures("one_thread")


def _obs(P: int, N: int) -> Observation:
    g = torch.Generator().manual_seed(3)
    pos, target = torch.rand(2, P, N, 2, generator=g, dtype=torch.float64) * 70
    return Observation(pos=pos, target=target, live=torch.ones(P, N, dtype=torch.bool))


def _gate(t: int, reaction: int, ramp: int) -> float:
    """The timing's factor, written from the module docstring: 0, then a linear rise, then 1."""
    if t < reaction:
        return 0.0
    return min(1.0, (t - reaction + 1) / (ramp + 1))


def test_the_steps_are_the_milliseconds_at_the_step_rate() -> None:
    human = IdealHuman(timing=HumanParams(reaction_ms=REACTION_MS, ramp_ms=100.0, step_hz=20.0))
    assert (human.reaction_steps, human.ramp_steps, human.pause_steps) == (5, 2, 0) and human.timed
    assert IdealHuman(timing=HumanParams(reaction_ms=300.0, step_hz=60.0)).reaction_steps == 18
    untimed = IdealHuman()
    assert (untimed.reaction_steps, untimed.timed) == (0, False)
    assert 200 <= REACTION_MS <= 400  # the range a person's reaction falls in


@pytest.mark.parametrize("cls", [IdealHuman, NoisyHuman, AdaptiveHuman])
def test_no_command_before_the_reaction_then_a_ramp_then_the_untimed_command(cls) -> None:
    """The timed human's command is g_t times the untimed one's, step for step, for every kind."""
    timing = HumanParams(reaction_ms=250.0, ramp_ms=150.0)  # 5 and 3 steps at 20 Hz
    timed, plain = cls(2, timing=timing), cls(2)
    obs = _obs(2, 3)
    g1, g2 = torch.Generator().manual_seed(0), torch.Generator().manual_seed(0)
    timed.begin(3, g1)
    plain.begin(3, g2)
    for t in range(12):
        u, v = timed(obs, g1), plain(obs, g2)  # (P, N, 2)
        torch.testing.assert_close(u, _gate(t, 5, 3) * v, rtol=0, atol=0)
        if t < 5:
            assert bool((u == 0).all())


def test_a_hesitation_stops_the_command_for_its_steps_then_it_resumes() -> None:
    timing = HumanParams(reaction_ms=100.0, pause_prob=1.0, pause_ms=200.0, pause_window_ms=500.0)
    human = IdealHuman(3, timing=timing)  # reaction 2 steps, pauses of 4, starting in steps 2 .. 11
    obs = _obs(3, 4)
    human.begin(4, torch.Generator().manual_seed(5))
    at = human._pause_at.clone()  # (P, N) where each trial's hesitation starts
    assert bool(((at >= 2) & (at < 12)).all())
    moving = torch.stack([human(obs, torch.Generator()).norm(dim=-1) > 0 for _ in range(20)])  # (T, P, N)
    t = torch.arange(20)[:, None, None]
    expected = (t >= 2) & ~((t >= at) & (t < at + 4))
    assert torch.equal(moving, expected)
    rare = IdealHuman(1, timing=dataclasses.replace(timing, pause_prob=0.25))
    rare.begin(4000, torch.Generator().manual_seed(1))
    share = float((rare._pause_at >= 0).double().mean())
    assert abs(share - 0.25) < 4 * math.sqrt(0.25 * 0.75 / 4000)  # 4 standard errors


def test_the_generic_engine_honours_the_reaction_through_the_human_alone() -> None:
    """Before the reaction x = 0: the machine's mean action is 0, so each score is exactly 0 and the
    object moves by the policy's noise only; the trial's score sum is that of the later steps."""
    task = ReachTask(TaskParams()).to(dtype=torch.float64)
    human = IdealHuman(2, timing=HumanParams(reaction_ms=REACTION_MS))
    policy = RotationPolicy(-3.0, population=2).to(dtype=torch.float64)
    scores: list[torch.Tensor] = []

    def hook(t: int, score: torch.Tensor, r: torch.Tensor, live: torch.Tensor) -> None:
        scores.append(score.clone())

    batch = generic_rollout(task, human, policy, 6, 0.5, torch.Generator().manual_seed(4), step_hooks=[hook])
    per_step = torch.stack(scores)  # (T, P, N, D)
    assert bool((per_step[: human.reaction_steps] == 0).all())
    assert bool((per_step[human.reaction_steps] != 0).any())
    torch.testing.assert_close(batch.psi, per_step[human.reaction_steps :].sum(0))


def test_the_timing_comes_from_the_config_for_every_kind_and_bad_values_are_refused(make_cfg) -> None:
    cfg = to_config(make_cfg("human=person"))
    human = make_human(cfg.human, 1, 1.0)
    assert isinstance(cfg.human, NoisyHumanConfig) and isinstance(human, NoisyHuman)
    assert (human.reaction_steps, human.ramp_steps, human.pause_steps) == (5, 2, 4)
    for name in ("ideal", "adaptive", "pg"):
        h = make_human(to_config(make_cfg(f"human={name}", "human.reaction_ms=300")).human, 1, 1.0)
        assert h.reaction_steps == 6
    with pytest.raises(ConfigError, match=r"human.reaction_ms=-1.0 is not allowed"):
        to_config(make_cfg("human.reaction_ms=-1"))
    with pytest.raises(
        ConfigError, match=r"human.pause_prob=2.0 is not allowed: human.pause_prob must be in"
    ):
        to_config(make_cfg("human=person", "human.pause_prob=2"))


def test_a_session_steered_by_a_person_model_commands_nothing_before_it(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    pytest.importorskip("pygame")
    from torchcoadapt.play import play

    play(play_cfg("play.input=auto", "human=person", "human.pause_prob=0", "env.screen=70"), tmp_path)
    s = read_session(tmp_path / "session.jsonl")
    for tr in s.trials:
        speed = torch.linalg.vector_norm(tr.u, dim=-1)  # (T,)
        assert bool((speed[:5] == 0).all())  # 240 ms: 5 steps at 20 Hz
        assert speed[5:7].tolist() == pytest.approx([1 / 3, 2 / 3])  # the ramp of 100 ms: 2 steps
        torch.testing.assert_close(speed[7:], torch.ones_like(speed[7:]))  # then v_max (no speed noise)


@pytest.mark.parametrize("gamma", [0.5, 0.9])
def test_returns_count_only_the_steps_with_a_command(gamma: float) -> None:
    """R = sum over the steps with a command of gamma^n r_t, n the commanded steps before t: the
    reaction's and a hesitation's steps add nothing and do not advance the discount."""
    task = ReachTask(TaskParams()).to(dtype=torch.float64)
    timing = HumanParams(reaction_ms=200.0, pause_prob=0.5, pause_ms=150.0, pause_window_ms=300.0)
    human = IdealHuman(3, timing=timing)
    policy = RotationPolicy(2.0, population=3).to(dtype=torch.float64)
    seen: list[tuple[torch.Tensor, torch.Tensor]] = []
    original = human.forward

    def forward(obs: Observation, generator: torch.Generator) -> torch.Tensor:
        u = original(obs, generator)
        seen.append((u.clone(), obs.live.clone()))
        return u

    human.forward = forward  # type: ignore[method-assign]
    rewards: list[torch.Tensor] = []
    batch = generic_rollout(
        task, human, policy, 5, gamma, torch.Generator().manual_seed(8),
        step_hooks=[lambda t, score, r, live: rewards.append(r.clone())],
    )  # fmt: skip
    expected = torch.zeros(3, 5, dtype=torch.float64)
    for p in range(3):
        for k in range(5):
            n = 0
            for (u, live), r in zip(seen, rewards, strict=True):
                if bool(live[p, k]) and bool((u[p, k] != 0).any()):
                    expected[p, k] += gamma**n * float(r[p, k])
                    n += 1
    assert any(bool((u == 0).all(-1).any()) for u, _ in seen[2:])  # a hesitation happened
    torch.testing.assert_close(batch.ret, expected, rtol=1e-12, atol=1e-12)
