"""The task: reward, termination, clamping, the twist, and determinism."""

from __future__ import annotations

import math

import pytest
import torch

from torchcoadapt.engines.chooser import rollout
from torchcoadapt.model.humans import IdealHuman, Observation
from torchcoadapt.model.policy import RotationPolicy
from torchcoadapt.model.task import ReachTask, TaskParams, TaskState, unit


def _state(pos: list[list[float]], target: list[list[float]]) -> TaskState:
    p = torch.tensor([pos], dtype=torch.float64)  # (1, N, 2)
    t = torch.tensor([target], dtype=torch.float64)
    n = p.shape[1]
    return TaskState(
        pos=p, target=t, done=torch.zeros(1, n, dtype=torch.bool), steps=torch.zeros(1, n, dtype=torch.int64)
    )


def test_reward_is_plus_one_straight_at_the_target_and_minus_one_away() -> None:
    task = ReachTask().double()
    state = _state([[10.0, 10.0], [10.0, 10.0], [10.0, 10.0]], [[20.0, 10.0]] * 3)
    a = torch.tensor([[[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0]]], dtype=torch.float64)
    _, r = task.step(state, a)
    torch.testing.assert_close(r[0, :2], torch.tensor([1.0, -1.0], dtype=torch.float64))
    assert abs(float(r[0, 2])) < 0.06  # sideways: |d| barely changes


def test_reward_bounded_and_finite_for_random_motion_and_edges() -> None:
    task = ReachTask().double()
    g = torch.Generator().manual_seed(0)
    state = task.reset(4, 256, g)
    for _ in range(30):
        a = torch.randn(4, 256, 2, generator=g, dtype=torch.float64) * 5  # large steps hit the edges
        state, r = task.step(state, a)
        assert torch.isfinite(r).all()
        assert (r >= -1).all() and (r <= 1).all()
        p = task.params
        assert (state.pos >= p.object_radius).all() and (state.pos <= p.screen - p.object_radius).all()


def test_no_motion_gives_zero_reward() -> None:
    task = ReachTask().double()
    state = _state([[0.5, 0.5]], [[30.0, 30.0]])  # pinned in the corner
    _, r = task.step(state, torch.tensor([[[-1.0, -1.0]]], dtype=torch.float64))
    assert float(r[0, 0]) == 0.0


def test_termination_on_reaching_and_on_max_steps() -> None:
    task = ReachTask(TaskParams(max_steps=3)).double()
    state = _state([[10.0, 10.0], [10.0, 10.0]], [[11.5, 10.0], [50.0, 50.0]])
    a = torch.tensor([[[1.0, 0.0], [0.0, 0.0]]], dtype=torch.float64)
    state, _ = task.step(state, a)
    assert state.done.tolist() == [[True, False]]  # within the radius after one step
    frozen = state.pos[0, 0].clone()
    state, r = task.step(state, a)
    assert torch.equal(state.pos[0, 0], frozen) and float(r[0, 0]) == 0.0  # an ended trial stays put
    state, _ = task.step(state, a)
    assert state.done.tolist() == [[True, True]] and state.steps.tolist() == [[1, 3]]


def test_theta_at_minus_bias_points_the_mean_motion_at_the_target() -> None:
    task = ReachTask(TaskParams(bias_deg=10.0)).double()
    human = IdealHuman(2)
    policy = RotationPolicy(theta0_deg=-10.0, population=2).double()
    g = torch.Generator().manual_seed(1)
    state = task.reset(2, 64, g)
    x = task.joystick(human(Observation(state.pos, state.target, ~state.done), g))
    cos = (unit(policy.mean(x)) * unit(state.target - state.pos)).sum(-1)
    torch.testing.assert_close(cos, torch.ones_like(cos), rtol=0, atol=1e-12)
    # and the twist alone turns the motion by -bias
    cos_twisted = (unit(x) * unit(state.target - state.pos)).sum(-1)
    torch.testing.assert_close(
        cos_twisted, torch.full_like(cos, math.cos(math.radians(10))), rtol=0, atol=1e-12
    )


def test_starts_and_targets_are_on_the_screen() -> None:
    task = ReachTask().double()
    state = task.reset(2, 5000, torch.Generator().manual_seed(2))
    assert (state.pos >= 0.5).all() and (state.pos <= 69.5).all()
    assert (state.target >= 1.0).all() and (state.target <= 69.0).all()


def test_same_seed_same_rollout_exactly() -> None:
    task = ReachTask().double()
    outs = []
    for _ in range(2):
        policy = RotationPolicy(population=3).double()
        outs.append(rollout(task, IdealHuman(3), policy, 16, 0.5, torch.Generator().manual_seed(7)))
    for field in ("psi", "ret", "reward", "steps", "success"):
        assert torch.equal(getattr(outs[0], field), getattr(outs[1], field)), field
    other = rollout(
        task, IdealHuman(3), RotationPolicy(population=3).double(), 16, 0.5, torch.Generator().manual_seed(8)
    )
    assert not torch.equal(outs[0].ret, other.ret)


def test_rollout_counts_only_live_steps() -> None:
    task = ReachTask().double()
    out = rollout(
        task, IdealHuman(2), RotationPolicy(population=2).double(), 32, 0.5, torch.Generator().manual_seed(3)
    )
    assert out.trial_steps == int(out.steps.sum()) > 0
    assert out.success.float().mean() > 0.9  # at sigma 0.1 nearly every reach ends in the target
    assert ((out.path_efficiency >= 0) & (out.path_efficiency <= 1)).all()


def test_starts_and_targets_lie_on_the_screen_and_a_block_cannot_resize_it() -> None:
    """``points`` maps the uniforms to the screen (the object's and the target's rims inside it,
    the corners of the unit square to the corners of that range); ``configure`` changes the
    distortion but refuses a new screen, whose ranges the task keeps in buffers."""
    task = ReachTask(TaskParams(screen=50.0, object_radius=2.0, target_radius=3.0))
    u = torch.tensor([0.0, 1.0], dtype=torch.float64).reshape(1, 1, 2, 1).expand(2, 1, 2, 2)
    pos, target = task.points(u)
    assert pos.flatten().tolist() == [2.0, 2.0, 48.0, 48.0]
    assert target.flatten().tolist() == [3.0, 3.0, 47.0, 47.0]
    task.configure(TaskParams(screen=50.0, object_radius=2.0, target_radius=3.0, bias_deg=30.0))
    assert task.params.bias_deg == 30.0
    with pytest.raises(ValueError, match="screen cannot change"):
        task.configure(TaskParams(screen=60.0, object_radius=2.0, target_radius=3.0))
