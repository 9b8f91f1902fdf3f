"""The classic phenomena of motor adaptation on the person's clock (each trial in turn, the human
learning after every one), the machine frozen: spontaneous recovery (A-B-clamp), savings, washout
after-effects and drift tracking, each against an independent two-rate recursion written here::

    c_k = x_f + x_s,   e_k = r_k - c_k (0 in a clamp trial),
    x_f <- A_f x_f + B_f e_k,   x_s <- A_s x_s + B_s e_k

The human's noise and the machine's exploration have mean zero and the model is linear, so the
population's mean compensation follows the recursion in expectation. Each check is of the mean
over ``P`` pairs, trial by trial, within ``Z`` standard errors of that mean (their SD over the
pairs / sqrt(P)); fixed seeds.
"""

from __future__ import annotations

import dataclasses
import functools

import pytest
import torch
from conftest import compose_config

from torchcoadapt.config.schedule import schedule_of
from torchcoadapt.config.schema import to_config
from torchcoadapt.learning import learning_step
from torchcoadapt.learning.factory import make_learners

P = 64
Z = 4.0
"""Tolerance: standard errors of the population mean, per trial (a max over hundreds of trials)."""
SE_FLOOR = 0.02
"""Degrees: the SE of a trial where all pairs still agree (the first ones, from 0)."""


@dataclasses.dataclass
class Run:
    comp: torch.Tensor  # (P, T) the human's compensation as each trial met it, degrees
    error: torch.Tensor  # (P, T) the first-motion error each trial showed, degrees
    twist: list[float]  # (T,) each trial's twist
    clamp: list[bool]  # (T,) each trial's clamp
    starts: list[int]  # the blocks' first trials

    @property
    def mean(self) -> torch.Tensor:
        return self.comp.mean(0)

    @property
    def se(self) -> torch.Tensor:
        return (self.comp.std(0) / P**0.5).clamp_min(SE_FLOOR)


@functools.cache
def _run(experiment: str, *overrides: str) -> Run:
    """The experiment on its default (person's) clock, trial by trial, as train runs it."""
    cfg = to_config(
        compose_config([f"experiment={experiment}", f"train.population={P}", "seed=1", *overrides])
    )
    assert cfg.train.timeline.value == "person" and cfg.optim.lr == 0.0
    schedule = schedule_of(cfg, None)
    learners = make_learners(cfg)
    comps, errors, tasks = [], [], []
    for u in range(schedule.total):
        params = schedule.params_at(u)
        learners.task.configure(params)
        upd = learning_step(learners, adapt=not params.clamp, tasks=schedule.tasks_of_update(u))
        assert upd is not None and upd.met is not None
        comps.append(upd.met.human_deg)
        errors.append(torch.rad2deg(upd.batch.first_error_rad.double()))
        tasks.extend(upd.met.tasks)
    assert float(learners.policy.theta.detach().abs().max()) == 0.0  # the machine frozen throughout
    return Run(
        comp=torch.cat(comps, 1),
        error=torch.cat(errors, 1),
        twist=[t.bias_deg for t in tasks],
        clamp=[bool(t.clamp) for t in tasks],
        starts=[b.start for b in schedule.blocks],
    )


def recursion(twist: list[float], clamp: list[bool], rates=(0.92, 0.10, 0.99, 0.035)) -> list[float]:
    """The two-rate model's compensation before each trial (module docstring), machine at 0."""
    af, bf, a_s, bs = rates
    xf = xs = 0.0
    out = []
    for r, cl in zip(twist, clamp, strict=True):
        c = xf + xs
        out.append(c)
        e = 0.0 if cl else r - c
        xf, xs = af * xf + bf * e, a_s * xs + bs * e
    return out


def _within(run: Run, rec: list[float]) -> None:
    z = (run.mean - torch.tensor(rec, dtype=torch.float64)).abs() / run.se
    worst = int(z.argmax())
    assert float(z.max()) < Z, f"trial {worst}: mean {float(run.mean[worst]):.3f}, recursion {rec[worst]:.3f}"


def test_spontaneous_recovery_on_the_persons_clock() -> None:
    run = _run("abc_human")
    rec = recursion(run.twist, run.clamp)
    _within(run, rec)
    clamp, a2 = run.starts[3], run.starts[4]
    # the recursion: B brings the net back near 0, then the clamp's rebound
    start, peak = rec[clamp], max(rec[clamp:a2])
    assert abs(start) < 4.0 and peak - start > 5.0
    # the simulated population shows the same rebound, far outside its SE
    m, se = run.mean, run.se
    k = int(m[clamp:a2].argmax()) + clamp
    assert float(m[k] - m[clamp]) > 10 * float(se[k] + se[clamp])
    assert abs(k - (rec[clamp:a2].index(peak) + clamp)) <= 15  # the peak where the recursion has it


def test_savings_on_the_persons_clock() -> None:
    """The second A starts from what the slow state kept through the clamp: after 5 trials of it the
    compensation is higher than after 5 trials of the first A (a small saving after 150 clamp trials)."""
    run = _run("abc_human")
    rec = recursion(run.twist, run.clamp)
    a1, a2 = run.starts[1], run.starts[4]
    saved = rec[a2 + 5] - rec[a1 + 5]
    assert saved > 0.5
    d = run.comp[:, a2 + 5] - run.comp[:, a1 + 5]  # (P,) each pair's saving
    got, se_got = float(d.mean()), float(d.std() / P**0.5)
    assert got > Z * se_got and abs(got - saved) < Z * se_got


def test_washout_after_effects_on_the_persons_clock() -> None:
    run = _run("washout_human")
    rec = recursion(run.twist, run.clamp)
    _within(run, rec)
    w = run.starts[2]
    # the first washout trial shows the compensation as an error the other way: the first motion
    # turns by c off the target (first_error = -e = c - 0)
    err = run.error[:, w]
    assert float((err.mean() - rec[w]).abs()) < Z * float(err.std() / P**0.5)
    assert rec[w] > 20.0
    # and it washes out: the recursion's after-effect halves within a few dozen trials
    half = next(k for k in range(w, len(rec)) if rec[k] < rec[w] / 2) - w
    assert 2 < half < 60  # the fast state's part goes first


def test_drift_tracking_on_the_persons_clock() -> None:
    run = _run("drift_human")
    rec = recursion(run.twist, run.clamp)
    _within(run, rec)
    # tracking: over the second period the compensation follows the twist with a lag and a gain
    T = len(rec)
    lo = T // 2
    twist = torch.tensor(run.twist, dtype=torch.float64)

    def lag_of(c: torch.Tensor) -> int:
        errs = [float(((c[lo:] - twist[lo - L : T - L]) ** 2).mean()) for L in range(0, 200)]
        return min(range(200), key=errs.__getitem__)

    lag_rec, lag_sim = lag_of(torch.tensor(rec)), lag_of(run.mean)
    assert 0 < lag_rec < 200 and abs(lag_sim - lag_rec) <= 10
    gain = float(torch.tensor(rec)[lo:].std() / twist[lo:].std())
    assert 0.5 < gain < 1.0


@pytest.mark.parametrize("experiment", ["abc_human", "washout_human", "drift_human"])
def test_the_recursion_band_is_narrow_enough_to_tell(experiment: str) -> None:
    """The check above can fail: a recursion with another slow rate leaves the band."""
    run = _run(experiment)
    wrong = recursion(run.twist, run.clamp, rates=(0.92, 0.10, 0.99, 0.02))
    with pytest.raises(AssertionError):
        _within(run, wrong)
