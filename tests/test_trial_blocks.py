"""Blocks counted in trials: their map to updates, a boundary inside an update (the straddling
update) on the person's clock, and the refusals on the batch clock."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from conftest import compose_config

from torchcoadapt.config.schedule import parse_blocks, schedule_of
from torchcoadapt.config.schema import ConfigError, to_config
from torchcoadapt.engines import native
from torchcoadapt.learning import learning_step
from torchcoadapt.learning.factory import make_learners
from torchcoadapt.model.task import TaskParams

ENV = TaskParams()


def test_block_at_at_a_boundary_in_updates() -> None:
    """``block_at`` at a boundary: the last update of a block is its own, the next one the next block's."""
    s = parse_blocks([{"updates": 10}, {"updates": 5, "bias_deg": 30}], ENV)
    assert [s.block_at(k).index for k in (0, 9, 10, 14, 15, 99)] == [0, 0, 1, 1, 1, 1]
    assert s.params_at(9).bias_deg == 10.0 and s.params_at(10).bias_deg == 30.0
    assert s.total == 15


def test_blocks_in_trials_count_trials_and_an_update_is_N_of_them() -> None:
    s = parse_blocks(
        [{"updates": 2}, {"trials": 30, "bias_deg": 30}, {"trials": 10, "clamp": True}], ENV, per_update=20
    )
    assert [(b.start, b.end) for b in s.blocks] == [(0, 40), (40, 70), (70, 80)]
    assert s.total == 4 and s.total_trials == 80
    # update 3 holds trials 60..79: 10 of the 30-degree block, then the 10 clamp trials
    tasks = s.tasks_of_update(3)
    assert [t.bias_deg for t in tasks[:10]] == [30.0] * 10 and not any(t.clamp for t in tasks[:10])
    assert all(t.clamp for t in tasks[10:])
    assert s.straddles(3) and not s.straddles(2)
    assert s.block_at(3).index == 1  # the straddling update is counted in the block of its first trial
    d = s.describe()
    assert d[1]["start"] == 2 and d[1]["end"] == 3.5 and d[1]["start_trial"] == 40 and d[1]["end_trial"] == 70


def test_a_drift_in_trials_steps_every_trial_and_in_updates_every_update() -> None:
    drift = {"kind": "ramp", "to": 9.0}
    by_trial = parse_blocks([{"trials": 10, "bias_deg": 0, "drift": drift}], ENV, per_update=5)
    assert [by_trial.trial_params(t).bias_deg for t in range(10)] == [float(t) for t in range(10)]
    by_update = parse_blocks(
        [{"updates": 4, "bias_deg": 0, "drift": {"kind": "ramp", "to": 3.0}}], ENV, per_update=5
    )
    assert [by_update.trial_params(t).bias_deg for t in range(20)] == [float(t // 5) for t in range(20)]


def _cfg(*overrides: str):
    return to_config(compose_config(["train.trials_per_update=20", *overrides]))


STRADDLE = "schedule.blocks=[{trials:30,bias_deg:30},{trials:10,clamp:true}]"


def test_the_batch_clock_refuses_a_boundary_inside_an_update() -> None:
    cfg = _cfg("train.timeline=batch", STRADDLE)
    with pytest.raises(ConfigError, match=r"inside update 1: not allowed on train\.timeline=batch"):
        schedule_of(cfg, None)
    drift = "schedule.blocks=[{trials:40,bias_deg:0,drift:{kind:ramp,to:5}}]"
    with pytest.raises(ConfigError, match="drifts every trial"):
        schedule_of(_cfg("train.timeline=batch", drift), None)
    ok = schedule_of(
        _cfg("train.timeline=batch", "schedule.blocks=[{trials:40,bias_deg:30},{trials:20}]"), None
    )
    assert ok.total == 3


def test_the_person_clock_takes_a_straddle_only_from_a_caller_that_gives_each_trial_its_task() -> None:
    cfg = _cfg("train.timeline=person", STRADDLE)
    with pytest.raises(ConfigError, match="inside update 1"):
        schedule_of(cfg, None)
    assert schedule_of(cfg, None, straddle=True).total == 2
    assert schedule_of(cfg).total_trials == 40  # a person's session counts its trials: no update to straddle


@pytest.mark.parametrize("engine", ["native", "generic"])
def test_a_straddling_update_runs_each_trial_under_its_own_block(engine: str) -> None:
    if engine == "native" and not native.available():
        pytest.skip("no C compiler for the native kernel")
    cfg = _cfg(
        "train.timeline=person", f"train.engine={engine}", "human=adaptive", "train.population=4",
        "optim.lr=0.5", "seed=5", STRADDLE,
    )  # fmt: skip
    schedule = schedule_of(cfg, None, straddle=True)
    learners = make_learners(cfg)
    h = learners.human
    # update 0: 20 trials under the 30-degree twist; the machine steps
    learners.task.configure(schedule.params_at(0))
    first = learning_step(learners, tasks=schedule.tasks_of_update(0))
    assert first is not None and first.stepped
    theta = learners.policy.theta.detach().clone()
    x = (h.x_fast.clone(), h.x_slow.clone())
    # update 1: trials 20..29 under the twist, 30..39 clamped
    learners.task.configure(schedule.params_at(1))
    upd = learning_step(learners, tasks=schedule.tasks_of_update(1))
    assert upd is not None and upd.met is not None
    assert upd.met.clamped == [False] * 10 + [True] * 10
    err = upd.batch.first_error_rad
    assert float(err[:, :10].abs().mean()) > 0.05  # a 30-degree twist, partly compensated: errors seen
    assert float(err[:, 10:].abs().max()) < 1e-9  # clamped: none
    assert not upd.stepped and torch.equal(learners.policy.theta.detach(), theta)  # a clamp trial: no step
    assert learners.task.params.clamp  # the task is the last trial's
    # the human's compensation as each trial met it follows the two-rate rule, trial by trial
    e = (-err).clamp(-h.error_clip[:, None], h.error_clip[:, None]) * (upd.batch.steps > 0)
    xf, xs = x
    for k in range(20):
        torch.testing.assert_close(upd.met.human_deg[:, k], torch.rad2deg(xf + xs), rtol=1e-9, atol=1e-9)
        xf, xs = h.a_fast * xf + h.b_fast * e[:, k], h.a_slow * xs + h.b_slow * e[:, k]
    torch.testing.assert_close(h.x_fast, xf, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(h.x_slow, xs, rtol=1e-9, atol=1e-12)


def test_the_batch_clock_refuses_trials_of_two_tasks_in_one_update() -> None:
    cfg = _cfg("train.timeline=batch", "train.population=2")
    learners = make_learners(cfg)
    tasks = (TaskParams(bias_deg=30.0),) * 10 + (dataclasses.replace(TaskParams(), clamp=True),) * 10
    with pytest.raises(ValueError, match=r"needs train\.timeline=person"):
        learning_step(learners, tasks=tasks)
