"""Co-adaptation on the person's clock against an independent mean-model recursion written here.

The two-rate human learns after every trial and the machine steps every N trials (``both_adaptive``,
``abc_both``, ``washout_both``, as ``train`` runs them). The mean model, from the equations: per trial
``k`` of an update, with the human's compensation ``c = x_f + x_s`` and the machine's ``c_m`` (held
through the update)::

    e_k = r_k - c - c_m  (0 for the human in a clamp trial),
    x_f <- A_f x_f + B_f e_k,    x_s <- A_s x_s + B_s e_k

and after the N trials ``c_m <- (1 - d) (c_m + alpha G mean_k(r_k - c - c_m))`` (no step in an update
that holds a clamp trial), where ``G`` is the loop gain the machine's estimator and baseline have at
that N (:func:`torchcoadapt.studies.theory.loop_gain_of`: 1.2 at N = 5, 1.8 at N = 20; one estimate
over 16384 trials would say 2.06). The noise (the human's, the machine's exploration) has mean zero
and the model is linear near the optimum, so the population's mean follows the recursion in
expectation.

Tolerance: the population mean of the human's compensation (trial by trial, as each trial met it) and
of the machine's (update by update, as the update's trials met it) lies within ``Z`` standard
errors of the mean (their SD over the ``P`` pairs / sqrt(P)) of the recursion, where the recursion
is taken with any G within 2 of G's own standard errors (the band between the recursions at
``G -+ 2 se``); fixed seeds. Measured: the largest deviations are 1.8 to 3.8 SE (a max over 475 to
1200 trials and 25 to 95 updates). The check can fail: the human-alone recursion leaves the band.
After ``abc_both``'s B (one update at a residual near -60 deg, far outside the linear range) the
machines spread by 20 to 70 deg (one pair slips a full turn), so the band is loose from there on.

What it cannot tell at P = 64: the runs' machine runs 1 to 2 SE ahead of the recursion through
``both_adaptive``'s first updates and ``abc_both``'s A, and the recursion with the one-estimate G of
16384 trials (2.06) stays inside the band as well, so these runs do not exclude it; that the person's clock
changes the machine's effective gain (its exploration moves the human, whose later trials then
enter the same-batch baseline) is a conjecture that no test here checks.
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
from torchcoadapt.studies.theory import loop_gain_of

P = 64
Z = 4.5
"""Tolerance: standard errors of the population mean (a max over hundreds of trials and updates)."""
SE_FLOOR = 0.02
"""Degrees: the SE of a trial where all pairs still agree (the first ones, from 0)."""
UPDATES = {"both_adaptive": 60}
"""Shortened runs (the others run their schedule's length)."""

pytestmark = pytest.mark.usefixtures("one_thread")


@dataclasses.dataclass
class Run:
    human: torch.Tensor  # (P, T) the human's compensation as each trial met it, degrees
    machine: torch.Tensor  # (P, U) the machine's compensation as each update's trials met it, degrees
    tasks: list[list[tuple[float, bool]]]  # (U, N) each trial's twist and clamp
    G: float
    G_se: float
    cfg: object


@functools.cache
def _run(experiment: str) -> Run:
    """The experiment on its default (person's) clock, as train runs it, update by update."""
    extra = [f"train.updates={UPDATES[experiment]}"] if experiment in UPDATES else []
    cfg = to_config(compose_config([f"experiment={experiment}", f"train.population={P}", "seed=1", *extra]))
    assert cfg.train.timeline.value == "person" and cfg.optim.lr > 0
    schedule = schedule_of(cfg, None, straddle=True)
    learners = make_learners(cfg)
    humans, machines, tasks = [], [], []
    for u in range(schedule.total if schedule.given else cfg.train.updates):
        if schedule.given:
            learners.task.configure(schedule.params_at(u))
        upd = learning_step(learners, tasks=schedule.tasks_of_update(u) if schedule.given else None)
        assert upd is not None and upd.met is not None
        humans.append(upd.met.human_deg)
        machines.append(-upd.met.theta_deg.double())  # unwrapped: a pair that slips a turn shows it
        tasks.append([(t.bias_deg, bool(t.clamp)) for t in upd.met.tasks])
    G, G_se = loop_gain_of(cfg, trials=65536, seed=7)
    return Run(torch.cat(humans, 1), torch.stack(machines, 1), tasks, G, G_se, cfg)


def recursion(run: Run, G: float, *, machine: bool = True) -> tuple[list[float], list[float]]:
    """The mean model (module docstring): the human's compensation before each trial, the machine's
    before each update. ``machine=False``: the machine held at 0 (the phenomena of one learner)."""
    h = run.cfg.human
    af, bf, a_s, bs = h.a_fast, h.b_fast, h.a_slow, h.b_slow
    lr, d = run.cfg.optim.lr, run.cfg.optim.decay
    xf = xs = cm = 0.0
    hs, ms = [], []
    for trials in run.tasks:
        ms.append(cm)
        total, clamped = 0.0, False
        for r, clamp in trials:
            c = xf + xs
            hs.append(c)
            seen = r - c - cm  # the residual the trial's reach shows (the machine's return)
            e = 0.0 if clamp else seen  # the human's error: none in a clamp trial
            xf, xs = af * xf + bf * e, a_s * xs + bs * e
            total += seen
            clamped |= clamp
        if machine and not clamped:
            cm = (1 - d) * (cm + lr * G * total / len(trials))
    return hs, ms


def _worst(mean: torch.Tensor, se: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> tuple[float, int]:
    """The largest distance of ``mean`` from the band ``[lo, hi]``, in standard errors, and where."""
    below, above = (lo - mean).clamp_min(0), (mean - hi).clamp_min(0)
    z = (below + above) / se.clamp_min(SE_FLOOR)
    return float(z.max()), int(z.argmax())


def _check(run: Run, Gs: tuple[float, float], *, machine: bool = True) -> None:
    recs = [recursion(run, G, machine=machine) for G in Gs]
    for k, (name, sim) in enumerate((("human", run.human), ("machine", run.machine))):
        a, b = (torch.tensor(r[k], dtype=torch.float64) for r in recs)
        lo, hi = torch.minimum(a, b), torch.maximum(a, b)
        z, at = _worst(sim.mean(0), sim.std(0) / P**0.5, lo, hi)
        got, want = float(sim.mean(0)[at]), float(a[at])
        assert z < Z, f"{name} at {at}: mean {got:.3f}, recursion {want:.3f}, {z:.1f} SE"


@pytest.mark.parametrize("experiment", ["both_adaptive", "abc_both", "washout_both"])
def test_coadaptation_on_the_persons_clock_follows_the_mean_recursion(experiment: str) -> None:
    run = _run(experiment)
    _check(run, (run.G - 2 * run.G_se, run.G + 2 * run.G_se))
    # the machine did learn: its mean moved away from 0 by many standard errors
    m, se = run.machine.mean(0), (run.machine.std(0) / P**0.5).clamp_min(SE_FLOOR)
    assert float((m.abs() / se).max()) > 10


@pytest.mark.parametrize("experiment", ["both_adaptive", "abc_both", "washout_both"])
def test_the_band_is_narrow_enough_to_tell_a_frozen_machine(experiment: str) -> None:
    """The check can fail: the recursion of the human alone (the machine held at 0) leaves the band."""
    run = _run(experiment)
    with pytest.raises(AssertionError):
        _check(run, (run.G, run.G), machine=False)
