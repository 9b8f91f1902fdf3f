"""The linearised two-learner loop of the co-adaptation map: its gain, fixed points and stability
boundary (used by :mod:`torchcoadapt.coadapt` and :mod:`torchcoadapt.coadapt_figures`).

The linearised loop
-------------------
Let ``e[n] = r - c_h[n] - c_m[n]`` be the residual (``r`` the twist, ``c_m = -theta``). Near
``e = 0`` the machine's expected step is ``c_m' = (1 - d) (c_m + alpha G e)``, where
``G = -dE[g]/dtheta`` is the curvature of the expected return (:func:`loop_gain`; about
``1 / (1 - gamma) = 2`` for the paper's reward, since each of the ~35 steps of a reach earns
``cos e``). Each human state ``x_i`` (the single-rate one, both of the two-rate one, the pg
human's ``phi`` with ``A = 1 - decay``, ``B = lr G``) steps ``x_i' = A_i x_i + B_i e``. Together::

    z' = M z + v r,    M = diag(A_1 .. A_n, 1 - d) - v 1^T,    v = (B_1 .. B_n, (1 - d) alpha G)

The eigenvalues solve the secular equation ``sum_i v_i / (D_i - lambda) = 1`` (``D = diag``):
with every ``v_i >= 0`` and ``D_i in [0, 1]`` they are all real and below 1, so the loop can
only lose stability through ``lambda = -1`` (an oscillation that flips sign each update), which
happens when (matrix determinant lemma on ``det(M + I)``)::

    sum_i v_i / (1 + D_i)  >=  1

For the single-rate human and a non-forgetting machine: ``B / (1 + A) + alpha G / 2 >= 1``, i.e.
``B + alpha G`` beyond about 2 (:func:`stability_margin`, :func:`boundary_machine_lr`).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from torchcoadapt.engines.chooser import rollout
from torchcoadapt.infra.config import Config
from torchcoadapt.model.estimators import reinforce
from torchcoadapt.model.humans import IdealHuman
from torchcoadapt.model.policy import RotationPolicy
from torchcoadapt.model.task import ReachTask, TaskParams


def loop_gain(
    bias_deg: float = 10.0,
    gamma: float = 0.5,
    sigma: tuple[float, float] = (0.1, 0.1),
    *,
    delta_deg: float = 2.0,
    trials: int = 16384,
    seed: int = 0,
    dtype: torch.dtype = torch.float64,
) -> tuple[float, float]:
    """``G = -dE[g]/dtheta`` at the optimum, measured, and its standard error.

    Table 1's estimate ``g`` is taken for the ideal human with ``theta = -bias +- delta`` on the
    same random numbers (common random numbers); ``G = -(g(+delta) - g(-delta)) / (2 delta)``.
    The machine's per-update gain is ``alpha G``: ``c_m' = c_m + alpha G e`` for a small residual e.
    """
    task = ReachTask(TaskParams(bias_deg=bias_deg)).to(dtype=dtype)
    terms = []
    for sign in (1, -1):
        policy = RotationPolicy(-bias_deg + sign * delta_deg, sigma, population=1).to(dtype=dtype)
        generator = torch.Generator().manual_seed(seed)  # the same trials and noise draws for both
        batch = rollout(task, IdealHuman(1), policy, trials, gamma, generator)
        b = reinforce(batch.psi, batch.ret, "optimal").baseline  # (1, 1)
        terms.append((batch.psi[..., 0] * (batch.ret - b))[0])  # (N,) per-trial terms of g
    diff = terms[0] - terms[1]  # (N,)
    delta = math.radians(delta_deg)
    G = -float(diff.mean()) / (2 * delta)
    se = float(diff.std()) / math.sqrt(trials) / (2 * delta)
    return G, se


def stability_margin(retention: Tensor, gain: Tensor) -> Tensor:
    """``sum_i v_i / (1 + D_i)`` over the loop's states (last dim): stable while it is below 1.

    ``retention`` ``D_i`` and ``gain`` ``v_i`` (..., n) for each state of the linearised loop
    (see the module docstring); the loop has an eigenvalue -1 where the margin equals 1.
    """
    return (gain / (1 + retention)).sum(-1)


def boundary_machine_lr(
    human_rate: Tensor, human: str, G: float, *, a: float = 0.99, human_decay: float = 0.0, decay: float = 0.0
) -> Tensor:
    """The machine lr alpha on the boundary for each human rate (same shape), ``nan`` past it.

    ``alpha G (1 - d) / (2 - d) = 1 - h``, with the human's term ``h = B / (1 + A)`` (single-rate
    ``adaptive``: rate = B, retention A) or ``h = lr G / (2 - decay_h)`` (``pg``: rate = its lr).
    """
    h = human_rate * G / (2 - human_decay) if human == "pg" else human_rate / (1 + a)
    alpha = (1 - h) * (2 - decay) / (G * (1 - decay))
    return torch.where(h < 1, alpha, torch.nan)


def loop_states(cfg: Config, G: float) -> list[tuple[str, float, float]]:
    """``(who, D, v)`` for each state of the linearised loop of a run's config (module docstring).

    The single- or two-rate human (``mean`` mapping: ``D = A``, ``v = B``; ``sequential``:
    ``D = A^N``, ``v = B (1 - A^N) / (1 - A)``), the pg human (``D = 1 - decay``, ``v = lr G``),
    the machine (``D = 1 - d``, ``v = (1 - d) alpha G``). The ideal and noisy humans add none.
    """
    h, N = cfg.human, cfg.train.trials_per_update
    states: list[tuple[str, float, float]] = []
    if h.name == "adaptive":
        pairs = [(h.a_slow, h.b_slow)] + ([] if h.rates == "one" else [(h.a_fast, h.b_fast)])
        for a, b in pairs:
            if h.trial_mapping == "sequential":
                v = b * N if a == 1 else b * (1 - a**N) / (1 - a)
                states.append(("human", a**N, v))
            else:
                states.append(("human", a, b))
    elif h.name == "pg":
        states.append(("human", 1 - h.decay, h.lr * G))
    d = cfg.optim.decay
    states.append(("machine", 1 - d, (1 - d) * cfg.optim.lr * G))
    return states


def fixed_point(states: list[tuple[str, float, float]], bias_deg: float) -> dict[str, float]:
    """Where the noiseless linearised loop settles: human and machine compensation, residual (deg).

    Each state settles at ``x_i = K_i e`` with ``K_i = v_i / (1 - D_i)`` (its gain over its
    forgetting), so ``e = r / (1 + sum K)`` and the shares are ``K_i / sum K``: **who compensates
    is set by gain over forgetting**. A state that never forgets (``D = 1``) drives ``e`` to 0 and
    takes the whole twist from every forgetting one; two such states keep the split their gains
    made on the way (``x_i`` in proportion to ``v_i`` from a start at 0).
    """
    free = [(who, v) for who, D, v in states if D >= 1 and v > 0]
    out = {"human": 0.0, "machine": 0.0}
    if free:
        total = sum(v for _, v in free)
        for who, v in free:
            out[who] += bias_deg * v / total
        out["residual"] = 0.0
        return out
    K = [(who, v / (1 - D) if v > 0 else 0.0) for who, D, v in states]
    e = bias_deg / (1 + sum(k for _, k in K))
    for who, k in K:
        out[who] += k * e
    out["residual"] = e
    return out
