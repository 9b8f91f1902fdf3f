"""Choosing the machine for a fitted person: the learning rate ``optim.lr`` that brings the
residual under ``level_deg`` in the fewest trials while the pair stays stable with probability
``stable``, over a population of the person's plausible models (the bootstrap draws).

Two predictions, made on the same grid of learning rates:

- **theory** (:mod:`torchcoadapt.studies.theory`, the person's clock): the linearised loop of the
  fitted human's states and the machine, ``x' = A x + b e`` per trial and
  ``c_m' = (1 - d) (c_m + alpha G mean(e))`` per update of ``N`` trials, with ``G`` the measured
  curvature of the expected return (:func:`~torchcoadapt.studies.theory.loop_gain`). Stability is
  :func:`~torchcoadapt.studies.theory.person_radius` ``< 1``; the residual ``e = r - 1^T x - c_m``
  is followed trial by trial from the session's start, noise-free.
- **simulation**: the population's humans (:class:`~torchcoadapt.model.human_models.AdaptiveHuman`,
  one per draw, with its execution noise) each paired with a machine at each rate, all pairs in one
  batch on the project's engine (``train.timeline=person``, :func:`~torchcoadapt.learning.learning_step`);
  the residual is the noise-free one of the pair's states after each update,
  ``bias + theta - c_h``, and a pair is unstable when it ends with a residual above the twist.

A rate reaches the level at the first trial after which the mean residual of its stable pairs
(the expected co-adaptation curve) stays below ``level_deg`` up to ``horizon``; the recommended
rate is the one that reaches it in the fewest trials among those whose pairs are stable with
probability ``>= stable``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from torchcoadapt.studies.theory import loop_gain, person_radius


@dataclass
class Setting:
    """The machine and the task the recommendation is for (from the session's config)."""

    bias_deg: float
    trials_per_update: int
    gamma: float
    sigma: tuple[float, float]
    decay: float
    session_lr: float
    theta0_deg: float
    horizon: int
    level_deg: float
    stable: float


def lr_grid(session_lr: float) -> list[float]:
    """Rates from 1e-3 to 10 on a log grid (4 per decade), with the session's own rate."""
    grid = [10 ** (k / 4) for k in range(-12, 5)]
    if session_lr > 0 and all(abs(math.log(session_lr / g)) > 1e-9 for g in grid):
        grid.append(session_lr)
    return sorted(grid)


def _first_below(residual: Tensor, level: float, every: int) -> Tensor:
    """Trials (…,) until ``|residual|`` (…, T) stays below ``level`` to the end (``inf``: never);
    sample ``j`` is at trial ``(j + 1) * every``."""
    above = residual.abs() >= level
    T = residual.shape[-1]
    idx = torch.arange(T, device=residual.device)
    last = torch.where(above, idx, -1).amax(-1)  # the last sample above the level
    trials = ((last + 1) * every).to(torch.float64)
    return torch.where(last >= T - 1, torch.inf, trials)


def _choose(
    grid: list[float], residual: Tensor, stable: Tensor, level: float, p: float, every: int
) -> dict[str, Any]:
    """``residual`` (L, D, T) per rate, draw and sample (every ``every`` trials); ``stable`` (L, D) bool.

    A rate reaches the level when the mean residual of its stable draws (the expected co-adaptation
    curve: the states' noise averages out) stays below it in magnitude."""
    p_stable = stable.to(torch.float64).mean(1)
    mean = residual.where(stable[..., None], torch.nan).nanmean(1)  # (L, T)
    trials = _first_below(torch.nan_to_num(mean, nan=torch.inf), level, every)  # (L,)
    best = None
    for i in range(len(grid)):
        fine = float(p_stable[i]) >= p and math.isfinite(float(trials[i]))
        if fine and (best is None or float(trials[i]) < float(trials[best])):
            best = i
    reached = best is not None
    if best is None:  # no rate reaches the level: the stable one that ends closest to it
        final = mean[:, -1].abs()
        for i in range(len(grid)):
            fine = float(p_stable[i]) >= p and math.isfinite(float(final[i]))
            if fine and (best is None or float(final[i]) < float(final[best])):
                best = i
    rows = [
        {
            "lr": grid[i],
            "p_stable": float(p_stable[i]),
            "trials_to_level": None if not math.isfinite(float(trials[i])) else float(trials[i]),
        }
        for i in range(len(grid))
    ]
    return {
        "optim_lr": None if best is None else grid[best],
        "reached_level": reached,
        "grid": rows,
        "level_deg": level,
    }


def theory(population: dict[str, Tensor], s: Setting, grid: list[float], G: float) -> dict[str, Any]:
    """The person's-clock theory's prediction (module docstring) for the ``D`` draws (D,) each."""
    D = int(population["b_slow"].shape[0])
    N, d = s.trials_per_update, s.decay
    L = len(grid)
    stable = torch.zeros(L, D, dtype=torch.bool)
    for i, lr in enumerate(grid):
        for j in range(D):
            states = [("human", float(population["a_slow"][j]), float(population["b_slow"][j]))]
            if float(population["b_fast"][j]) > 0:
                states.insert(0, ("human", float(population["a_fast"][j]), float(population["b_fast"][j])))
            states.append(("machine", 1 - d, (1 - d) * lr * G))
            stable[i, j] = person_radius(states, N) < 1
    # The transient, per trial, every (rate, draw) at once.
    A = torch.stack([population["a_fast"], population["a_slow"]], -1).expand(L, D, 2)
    b = torch.stack([population["b_fast"], population["b_slow"]], -1).expand(L, D, 2)
    alpha = torch.tensor(grid, dtype=torch.float64)[:, None].expand(L, D)
    x = torch.zeros(L, D, 2, dtype=torch.float64)
    cm = torch.full((L, D), -s.theta0_deg, dtype=torch.float64)  # the machine's compensation -theta
    block = torch.zeros(L, D, dtype=torch.float64)
    residual = []
    r = s.bias_deg
    for k in range(s.horizon):
        e = r - x.sum(-1) - cm
        residual.append(e)
        block = block + e
        x = A * x + b * e[..., None]
        if (k + 1) % N == 0:
            cm = (1 - d) * (cm + alpha * G * block / N)
            block = torch.zeros_like(block)
        x = x.clamp(-1e6, 1e6)
        cm = cm.clamp(-1e6, 1e6)
    res = torch.stack(residual, -1)  # (L, D, T)
    out = _choose(grid, res, stable, s.level_deg, s.stable, 1)
    out["loop_gain"] = G
    out["curves"] = {"trial": list(range(1, s.horizon + 1))}
    return out | {"_residual": res}


def simulate(
    population: dict[str, Tensor], s: Setting, grid: list[float], *, seed: int = 0
) -> dict[str, Any]:
    """The simulated prediction (module docstring): draws x rates as one batch of pairs."""
    from torchcoadapt.config.schema import (
        AdaptiveHumanConfig,
        Config,
        EstimatorConfig,
        OptimConfig,
        Timeline,
        TrainConfig,
    )
    from torchcoadapt.learning import learning_step
    from torchcoadapt.learning.factory import make_learners
    from torchcoadapt.model.human_models import AdaptiveHuman

    D = int(population["b_slow"].shape[0])
    L = len(grid)
    P = L * D  # pair i = rate i // D, draw i % D
    rep = {k: v.to(torch.float64).repeat(L) for k, v in population.items()}
    human = AdaptiveHuman(
        P, 1.0, a_fast=rep["a_fast"], b_fast=rep["b_fast"], a_slow=rep["a_slow"], b_slow=rep["b_slow"],
        planning_deg=0.0, execution_deg=rep["execution_deg"],
    )  # fmt: skip
    N = s.trials_per_update
    cfg = Config(
        human=AdaptiveHumanConfig(),
        estimator=EstimatorConfig(gamma=s.gamma),
        optim=OptimConfig(lr=1.0, decay=s.decay),
        train=TrainConfig(trials_per_update=N, population=P, timeline=Timeline.person),
        seed=seed,
    )
    cfg.env.bias_deg = s.bias_deg
    cfg.policy.sigma = list(s.sigma)  # type: ignore[assignment]
    cfg.policy.theta0_deg = s.theta0_deg
    lr = torch.tensor(grid, dtype=torch.float64).repeat_interleave(D)
    learners = make_learners(cfg, P, seed, machine_lr=lr, human=human)
    updates = max(1, s.horizon // N)
    residual = []
    for _ in range(updates):
        learning_step(learners)
        with torch.no_grad():
            theta = torch.rad2deg(learners.policy.theta)
            c = torch.rad2deg(human.offset())
            residual.append((s.bias_deg + theta - c).clone())
    res = torch.stack(residual, -1).reshape(L, D, updates)  # (L, D, updates)
    res = torch.nan_to_num(res, nan=1e6, posinf=1e6, neginf=-1e6)
    stable = res[..., -1].abs() < max(abs(s.bias_deg), s.level_deg)
    out = _choose(grid, res, stable, s.level_deg, s.stable, N)
    out["updates"] = updates
    return out | {"_residual": res}


def recommend(
    population: dict[str, Tensor], s: Setting, *, seed: int = 0, simulate_draws: int = 64
) -> dict[str, Any]:
    """Both predictions; ``optim_lr`` is the simulation's (the theory's is beside it: it leaves out
    the noise of the machine's gradient estimate, and can recommend a rate the noisy loop does
    not survive). Where no rate brings the mean residual under the level, the stable rate that
    ends closest to it is given, with ``reached_level`` false."""
    grid = lr_grid(s.session_lr)
    G, _ = loop_gain(abs(s.bias_deg) or 10.0, s.gamma, s.sigma, trials=4096, seed=seed)
    D = int(population["b_slow"].shape[0])
    keep = torch.linspace(0, D - 1, min(D, simulate_draws)).round().long().unique()
    th = theory(population, s, grid, G)
    sim = simulate({k: v[keep] for k, v in population.items()}, s, grid, seed=seed)
    out: dict[str, Any] = {
        "optim_lr": sim["optim_lr"],
        "by": "simulation",
        "reached_level": sim["reached_level"],
        "theory_optim_lr": th["optim_lr"],
        "simulation_optim_lr": sim["optim_lr"],
        "level_deg": s.level_deg,
        "stable": s.stable,
        "horizon": s.horizon,
        "trials_per_update": s.trials_per_update,
        "session_lr": s.session_lr,
        "draws": D,
        "simulated_draws": int(keep.numel()),
        "loop_gain": G,
        "theory": {k: v for k, v in th.items() if not k.startswith("_") and k != "curves"},
        "simulation": {k: v for k, v in sim.items() if not k.startswith("_")},
    }
    out["_theory_residual"] = th["_residual"]
    out["_simulation_residual"] = sim["_residual"]
    out["_grid"] = grid
    return out
