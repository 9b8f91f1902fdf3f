"""Property-based tests (hypothesis): the task, its reward and the estimators on edge cases.

Zero motion, a start inside the target, the object pinned at the screen edge, targets at the
corners, tiny and huge sigma, one learner, two trials, trials of one step, all trials ending at
once or none ending: every result stays finite, within its documented bounds, and the only
exceptions are the config's clear :class:`ConfigError`.
"""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from torchcoadapt.config.schema import MAX_MAGNITUDE, MIN_SIGMA, ConfigError, EnvConfig, PolicyConfig
from torchcoadapt.engines.chooser import rollout
from torchcoadapt.model.estimators import optimal_baseline, reinforce
from torchcoadapt.model.humans import IdealHuman
from torchcoadapt.model.policy import RotationPolicy
from torchcoadapt.model.task import ReachTask, TaskParams, TaskState

SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
SCREEN, R_OBJ, R_TGT = 70.0, 0.5, 1.0
LO, HI = R_OBJ, SCREEN - R_OBJ
CORNERS = [(R_TGT, R_TGT), (R_TGT, SCREEN - R_TGT), (SCREEN - R_TGT, R_TGT), (SCREEN - R_TGT, SCREEN - R_TGT)]

coord = st.floats(LO, HI)
edge_or_inside = st.one_of(coord, st.sampled_from([LO, HI]))  # on the clamp's bounds half the time
target_coord = st.floats(R_TGT, SCREEN - R_TGT)
speed = st.one_of(st.just(0.0), st.floats(-MAX_MAGNITUDE, MAX_MAGNITUDE), st.floats(-1e-9, 1e-9))


def state_of(pos: list[tuple[float, float]], target: list[tuple[float, float]], task: ReachTask) -> TaskState:
    p = torch.tensor([pos], dtype=torch.float64)  # (1, N, 2)
    t = torch.tensor([target], dtype=torch.float64)  # (1, N, 2)
    return TaskState(
        pos=p, target=t, done=task.reached(p, t), steps=torch.zeros(p.shape[:2], dtype=torch.int64)
    )


@SETTINGS
@given(
    st.lists(
        st.tuples(
            st.tuples(edge_or_inside, edge_or_inside),
            st.one_of(st.tuples(target_coord, target_coord), st.sampled_from(CORNERS)),
            st.tuples(speed, speed),
        ),
        min_size=1,
        max_size=6,
    )
)
def test_a_step_keeps_the_object_on_screen_and_the_reward_in_bounds(trials) -> None:
    task = ReachTask(TaskParams())
    state = state_of([t[0] for t in trials], [t[1] for t in trials], task)
    a = torch.tensor([[t[2] for t in trials]], dtype=torch.float64)  # (1, N, 2)
    new, r = task.step(state, a)
    assert torch.isfinite(r).all() and (r.abs() <= 1).all()
    assert ((new.pos >= LO) & (new.pos <= HI)).all()
    moved = (new.pos != state.pos).any(-1)  # (1, N)
    assert (r[~moved] == 0).all()  # no motion (zero speed, pinned at an edge, ended): r = 0
    assert (new.pos[state.done] == state.pos[state.done]).all()  # an ended trial stays put
    assert (new.steps == state.steps + (~state.done).long()).all()
    assert (new.done >= state.done).all()


@SETTINGS
@given(st.sampled_from([(LO, LO), (LO, HI), (HI, LO), (HI, HI)]), st.floats(0, MAX_MAGNITUDE))
def test_pushing_a_pinned_object_into_its_corner_gives_no_motion_and_zero_reward(corner, push) -> None:
    task = ReachTask(TaskParams())
    state = state_of([corner], [(35.0, 35.0)], task)
    outward = torch.tensor([[[-push if c == LO else push for c in corner]]], dtype=torch.float64)
    new, r = task.step(state, outward)
    assert torch.equal(new.pos, state.pos) and r.item() == 0.0


@SETTINGS
@given(st.tuples(target_coord, target_coord), st.floats(0, 0.99), st.floats(-math.pi, math.pi))
def test_a_start_inside_the_target_is_over_before_its_first_step(target, dist, angle) -> None:
    task = ReachTask(TaskParams())
    pos = (target[0] + dist * math.cos(angle), target[1] + dist * math.sin(angle))
    state = state_of([pos], [target], task)
    if not (LO <= pos[0] <= HI and LO <= pos[1] <= HI):
        return
    assert state.done.all()
    new, r = task.step(state, torch.ones(1, 1, 2, dtype=torch.float64))
    assert r.item() == 0.0 and new.steps.item() == 0 and torch.equal(new.pos, state.pos)


@SETTINGS
@given(
    sigma=st.floats(math.log10(MIN_SIGMA), math.log10(MAX_MAGNITUDE)).map(lambda e: 10.0**e),
    P=st.integers(1, 3),
    N=st.integers(2, 3),
    max_steps=st.integers(1, 4),
    ending=st.sampled_from(["all at once", "none", "some"]),
    dtype=st.sampled_from([torch.float64, torch.float32]),
    gamma=st.sampled_from([0.0, 0.5, 1.0]),
    seed=st.integers(0, 2**31),
)
def test_rollout_and_estimators_stay_finite_on_edge_cases(
    sigma, P, N, max_steps, ending, dtype, gamma, seed
) -> None:
    params = {
        # A target as wide as the screen allows: every start is already inside it.
        "all at once": TaskParams(screen=3.0, target_radius=1.49, max_steps=max_steps),
        # Crawling: no trial reaches its target before max_steps.
        "none": TaskParams(v_max=1e-9, max_steps=max_steps),
        "some": TaskParams(max_steps=max_steps),
    }[ending]
    task = ReachTask(params).to(dtype=dtype)
    human = IdealHuman(P, params.v_max).to(dtype=dtype)
    policy = RotationPolicy(theta0_deg=0.0, sigma=(sigma, sigma), population=P).to(dtype=dtype)
    gen = torch.Generator().manual_seed(seed)
    batch = rollout(task, human, policy, N, gamma, gen, check_every=1)
    for name in ("psi", "ret", "reward", "path_efficiency", "first_error_rad"):
        assert torch.isfinite(getattr(batch, name)).all(), name
    assert (batch.steps <= max_steps).all() and (batch.reward.abs() <= 1).all()
    if ending == "all at once":
        assert (batch.steps == 0).all() and (batch.psi == 0).all() and (batch.ret == 0).all()
    if ending == "none":  # crawling: each trial lasts max_steps, unless it starts inside its target
        assert ((batch.steps == max_steps) | (batch.steps == 0)).all()
    for kind in ("optimal", "mean", "none"):
        est = reinforce(batch.psi, batch.ret, kind)
        assert torch.isfinite(est.grad).all() and torch.isfinite(est.baseline).all(), kind
        if ending == "all at once":  # no step, no score: nothing to learn, and no 0/0
            assert (est.grad == 0).all()


finite = st.floats(-1e12, 1e12)


@SETTINGS
@given(
    st.integers(1, 3).flatmap(
        lambda P: st.integers(1, 5).flatmap(
            lambda N: st.integers(1, 3).flatmap(
                lambda D: st.tuples(
                    st.lists(finite, min_size=P * N * D, max_size=P * N * D).map(
                        lambda v: torch.tensor(v, dtype=torch.float64).reshape(P, N, D)
                    ),
                    st.lists(st.floats(-1e3, 1e3), min_size=P * N, max_size=P * N).map(
                        lambda v: torch.tensor(v, dtype=torch.float64).reshape(P, N)
                    ),
                )
            )
        )
    )
)
def test_estimators_are_finite_and_one_trial_gives_zero(psi_ret) -> None:
    psi, ret = psi_ret  # (P, N, D), (P, N)
    for kind in ("optimal", "mean", "none"):
        est = reinforce(psi, ret, kind)
        assert est.grad.shape == (psi.shape[0], psi.shape[2])
        assert torch.isfinite(est.grad).all() and torch.isfinite(est.baseline).all()
    b = optimal_baseline(psi, ret)
    zero = (psi == 0).all(1)  # (P, D): every score 0
    assert (b[zero] == 0).all() and (reinforce(psi, ret).grad[zero] == 0).all()
    if psi.shape[1] == 1:  # one trial: b = R and g = 0, up to rounding of psi^2 R / psi^2
        g = reinforce(psi, ret).grad  # (P, D)
        normal = psi[:, 0].abs() > 1e-150  # psi^2 does not underflow (see the test below)
        assert (g.abs() <= 1e-12 * psi[:, 0].abs() * ret.abs().clamp_min(1))[normal].all()


def test_scores_so_small_that_their_squares_underflow_fall_back_to_no_baseline() -> None:
    """Documented edge: |psi| < ~1e-154 makes psi^2 = 0 in float64, so b = 0 and g = <psi R>.

    The estimate stays finite and is as tiny as the scores (it arises only with v_max or
    |a - mu| near 1e-150); it is not the exact 0 that one trial gives otherwise.
    """
    psi = torch.tensor([[[2e-190]]], dtype=torch.float64)  # (P, N, D) = (1, 1, 1)
    ret = torch.tensor([[1.0]], dtype=torch.float64)  # (P, N)
    est = reinforce(psi, ret)
    assert est.baseline.item() == 0.0 and est.grad.item() == pytest.approx(2e-190)


def test_a_single_trial_of_a_single_step_works_for_one_learner() -> None:
    task = ReachTask(TaskParams(max_steps=1))
    policy = RotationPolicy(population=1)
    batch = rollout(task, IdealHuman(1), policy, 2, 0.5, torch.Generator().manual_seed(0))
    assert batch.psi.shape == (1, 2, 1) and (batch.steps == 1).all()
    assert torch.isfinite(reinforce(batch.psi, batch.ret).grad).all()


@SETTINGS
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=0, max_size=3))
def test_any_sigma_is_accepted_in_range_or_refused_clearly(sigma) -> None:
    ok = len(sigma) == 2 and all(math.isfinite(s) and MIN_SIGMA <= s <= MAX_MAGNITUDE for s in sigma)
    if ok:
        assert PolicyConfig(sigma=sigma).sigma == sigma
    else:
        with pytest.raises(ConfigError, match=r"^policy\.sigma=.* must be two numbers in"):
            PolicyConfig(sigma=sigma)


@SETTINGS
@given(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(allow_nan=True, allow_infinity=True),
)
def test_any_env_numbers_give_a_valid_task_or_a_clear_error(screen, v_max, dt) -> None:
    try:
        cfg = EnvConfig(screen=screen, v_max=v_max, dt=dt)
    except ConfigError as err:
        assert " is not allowed: env." in str(err)
        return
    assert all(math.isfinite(x) and x > 0 for x in (cfg.screen, cfg.v_max, cfg.dt))
    task = ReachTask(TaskParams(screen=cfg.screen, v_max=cfg.v_max, dt=cfg.dt))
    state = task.reset(1, 2, torch.Generator().manual_seed(0))
    _, r = task.step(state, torch.full((1, 2, 2), cfg.v_max, dtype=torch.float64))
    assert torch.isfinite(r).all()
