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

That is the loop of ``train.timeline=batch`` with the ``mean`` mapping: one human step per update.

On a person's clock (``train.timeline=person``)
-----------------------------------------------
The human steps after every trial ``k`` and the machine after every ``N`` trials, from the mean
residual of those ``N`` trials (its estimate is the mean of per-trial terms, each ``G e_k`` in the
linearised loop), so the machine's step is delayed by up to ``N`` human steps. Within a block the
machine holds ``c_m``; per trial, with the human states ``x`` (n,), their retentions ``A`` and
gains ``b`` (n,) per trial::

    e_k = r - 1^T x_k - c_m,       x_{k+1} = A x_k + b e_k = H x_k + b (r - c_m),   H = diag(A) - b 1^T

and after the block ``c_m' = (1 - d) (c_m + alpha G s / N)``, ``s = sum_k e_k``. The block map of
``z = (x, c_m)`` is the product of ``N`` trial maps of ``(x, c_m, s)`` and the machine's step,
``z' = M_N z + v_N r`` (:func:`person_block`); the loop is stable while the spectral radius
``rho(M_N) < 1`` (:func:`person_radius`, :func:`person_boundary_machine_lr`).

For the single-rate human (``h = A - B``, ``beta = B / (1 - h)`` the share it takes at a fixed
``c_m``, ``sigma = (1 - h^N) / (1 - h)``) and ``d = 0``, with ``kappa = alpha G``::

    M_N = [[ h^N,                 -(1 - h^N) beta              ],
           [ -kappa sigma / N,    1 - kappa + kappa beta (1 - sigma / N) ]]

stable iff ``|det M_N| < 1`` and ``|tr M_N| < 1 + det M_N`` (Jury). For ``N = 1`` this is the
batch loop above with ``D = A``, ``v = B``. For large ``N`` the human settles inside every block
and the machine sees only the residual the human leaves, ``(1 - beta) (r - c_m)``: the boundary
moves out to ``alpha G (1 - beta) = 2``; a fast human (``beta`` near 1) lets the machine take
steps many times larger than on the batch clock, where the human's one step per update adds to
the machine's instead.

**Fixed points.** Where the block map rests, ``c_m`` and ``x`` are constant, so ``e`` is the same
on every trial and each state rests at its own ``x_i = D_i x_i + v_i e``: the fixed point is
:func:`fixed_point`'s, with the human's ``D = A``, ``v = B`` per trial and the machine's per
update. The clock changes the transient and the stability, not who ends up compensating; against a
``mean``-mapped batch human (whose per-update ``A``, ``B`` are the per-trial ones) the fixed points
are identical.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from torchcoadapt.config.schema import Config, EstimatorConfig, EstimatorName, Timeline
from torchcoadapt.engines.chooser import rollout
from torchcoadapt.learning.step import estimate, needs_step_sums
from torchcoadapt.model.estimators import Baseline, reinforce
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
    N: int | None = None,
    baseline: str = "optimal",
    estimator: str = "reinforce",
) -> tuple[float, float]:
    """``G = -dE[g]/dtheta`` at the optimum, measured, and its standard error.

    Table 1's estimate ``g`` is taken for the ideal human with ``theta = -bias +- delta`` on the
    same random numbers (common random numbers); ``G = -(g(+delta) - g(-delta)) / (2 delta)``.
    The machine's per-update gain is ``alpha G``: ``c_m' = c_m + alpha G e`` for a small residual e.

    ``N``: the estimate of each update is taken over ``N`` trials, its ``baseline`` from those same
    ``N`` (as a run of ``train.trials_per_update = N`` takes it), and ``G`` is the mean over the
    ``trials // N`` updates: the loop gain the learners have at that ``N``. Table 1's optimal
    baseline taken from the same ``N`` trials it is applied to biases ``g`` toward 0 by a term of
    order ``1 / N``, so ``G`` is lower at a small ``N`` (:func:`loop_gain_of` takes a run's).
    ``None``: one estimate over all ``trials`` (the large-``N`` limit; Table 1's estimator only).

    ``estimator``: the machine's direction of ``estimator=<name>`` (``reinforce``, ``gpomdp``, ``enac``:
    :func:`torchcoadapt.learning.step.estimate`), so that ``G`` is that estimator's at that ``N``.
    """
    if N is None and estimator != "reinforce":
        raise ValueError(f"loop_gain: estimator={estimator} needs N (one estimate per N trials)")
    how = EstimatorConfig(name=EstimatorName(estimator), gamma=gamma, baseline=Baseline(baseline))
    n = trials if N is None else N
    batches = max(1, trials // n)
    task = ReachTask(TaskParams(bias_deg=bias_deg)).to(dtype=dtype)
    grads = []
    for sign in (1, -1):
        policy = RotationPolicy(-bias_deg + sign * delta_deg, sigma, population=batches).to(dtype=dtype)
        generator = torch.Generator().manual_seed(seed)  # the same trials and noise draws for both
        batch = rollout(
            task, IdealHuman(batches), policy, n, gamma, generator, step_sums=needs_step_sums(how)
        )  # (batches, n)
        if N is None:  # one estimate: its per-trial terms, for the standard error
            b = reinforce(batch.psi, batch.ret, baseline).baseline  # (1, 1)
            grads.append((batch.psi[..., 0] * (batch.ret - b))[0])  # (n,) per-trial terms of g
        else:
            grads.append(estimate(how, batch).direction[:, 0])  # (batches,) one step's direction an update
    diff = grads[0] - grads[1]
    delta = math.radians(delta_deg)
    G = -float(diff.mean()) / (2 * delta)
    se = float(diff.std()) / math.sqrt(diff.numel()) / (2 * delta)
    return G, se


def loop_gain_of(cfg: Config, *, trials: int = 16384, seed: int = 0) -> tuple[float, float]:
    """:func:`loop_gain` of a run's config: its twist, reward factor, policy noise, and its
    estimator and baseline at its own ``N = train.trials_per_update``, from ``trials // N``
    updates. (``estimator.until_converged``, whose N varies, is measured at its first chunk's N.)"""
    return loop_gain(
        cfg.env.bias_deg,
        cfg.estimator.gamma,
        tuple(cfg.policy.sigma),  # type: ignore[arg-type]
        trials=max(trials, cfg.train.trials_per_update),
        seed=seed,
        N=cfg.train.trials_per_update,
        baseline=str(getattr(cfg.estimator.baseline, "value", cfg.estimator.baseline)),
        estimator=str(getattr(cfg.estimator.name, "value", cfg.estimator.name)),
    )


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
    ``D = A^N``, ``v = B (1 - A^N) / (1 - A)``; on ``train.timeline=person`` per trial, ``D = A``,
    ``v = B``, whatever the mapping), the pg human (``D = 1 - decay``, ``v = lr G``, per update or
    per trial), the machine (``D = 1 - d``, ``v = (1 - d) alpha G``, per update). The ideal and noisy
    humans add none.
    """
    h, N = cfg.human, cfg.train.trials_per_update
    person = cfg.train.timeline == Timeline.person
    states: list[tuple[str, float, float]] = []
    if h.name == "adaptive":
        pairs = [(h.a_slow, h.b_slow)] + ([] if h.rates == "one" else [(h.a_fast, h.b_fast)])
        for a, b in pairs:
            if h.trial_mapping == "sequential" and not person:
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


def person_block(states: list[tuple[str, float, float]], N: int) -> tuple[Tensor, Tensor]:
    """``(M_N, v_N)`` of the block map ``z' = M_N z + v_N r`` on a person's clock (module docstring).

    ``states``: :func:`loop_states` of a person's-clock config, the humans' per trial and the
    machine's (the last, ``who == "machine"``) per update; ``z = (x_1 .. x_n, c_m)``.
    """
    humans = [(D, v) for who, D, v in states if who == "human"]
    (_, D_m, v_m) = next(s for s in states if s[0] == "machine")
    n = len(humans)
    # The trial map of (x (n), c_m, s, r): e = r - 1^T x - c_m; x' = A x + b e; s' = s + e.
    size = n + 3
    e_row = torch.zeros(size, dtype=torch.float64)
    e_row[:n], e_row[n], e_row[n + 2] = -1.0, -1.0, 1.0  # e = r - 1^T x - c_m
    T = torch.eye(size, dtype=torch.float64)
    for i, (A, b) in enumerate(humans):
        T[i] = b * e_row
        T[i, i] += A
    T[n + 1] += e_row  # s' = s + e
    block = torch.linalg.matrix_power(T, N)  # (size, size) N trials, s from 0
    # The machine's step after the block: c_m' = D_m c_m + v_m s / N (v_m = (1 - d) alpha G).
    step = torch.eye(size, dtype=torch.float64)
    step[n] = 0.0
    step[n, n], step[n, n + 1] = D_m, v_m / N
    full = step @ block
    keep = list(range(n + 1))  # x, c_m; s restarts at 0 and r is the input
    return full[keep][:, keep], full[keep, n + 2]


def person_radius(states: list[tuple[str, float, float]], N: int) -> float:
    """The spectral radius of :func:`person_block`'s ``M_N``: the loop is stable while it is < 1."""
    M, _ = person_block(states, N)
    return float(torch.linalg.eigvals(M).abs().max())


def person_fixed_point(states: list[tuple[str, float, float]], N: int, bias_deg: float) -> dict[str, float]:
    """The block map's fixed point ``(I - M_N)^-1 v_N r`` (deg): human, machine, residual.

    Equal to :func:`fixed_point` of the same states wherever ``I - M_N`` is invertible (no state
    that never forgets); where it is not, :func:`fixed_point`'s limit is returned.
    """
    M, v = person_block(states, N)
    eye = torch.eye(M.shape[0], dtype=torch.float64)
    if abs(float(torch.linalg.det(eye - M))) < 1e-12:
        return fixed_point(states, bias_deg)
    z = torch.linalg.solve(eye - M, v * bias_deg)
    human, machine = float(z[:-1].sum()), float(z[-1])
    return {"human": human, "machine": machine, "residual": bias_deg - human - machine}


def person_boundary_machine_lr(
    human_rate: Tensor,
    G: float,
    N: int,
    *,
    human: str = "adaptive",
    a: float = 0.99,
    human_decay: float = 0.0,
    decay: float = 0.0,
    lr_max: float = 1e3,
) -> Tensor:
    """The machine lr on the person's-clock boundary, ``rho(M_N) = 1``, for each human rate (the
    single-rate ``adaptive`` human's B with retention ``a``, or the ``pg`` human's lr); ``nan``
    where none up to ``lr_max`` (or the human alone is unstable). Found on a log grid, then by
    bisection."""
    out = []
    grid = torch.logspace(-3, math.log10(lr_max), 121, dtype=torch.float64).tolist()
    for rate in human_rate.tolist():
        h = (1 - human_decay, rate * G) if human == "pg" else (a, rate)

        def radius(alpha: float, h: tuple[float, float] = h) -> float:
            return person_radius([("human", *h), ("machine", 1 - decay, (1 - decay) * alpha * G)], N)

        # Unstable: an eigenvalue beyond the unit circle. A state that never forgets has one at 1
        # exactly (alpha = 0; or two such states: the split they keep), which neither grows nor decays.
        hi = next((x for x in grid if radius(x) > 1 + 1e-9), None)
        if hi is None or hi == grid[0]:
            out.append(math.nan)
            continue
        lo = grid[grid.index(hi) - 1]
        for _ in range(50):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if radius(mid) <= 1 + 1e-9 else (lo, mid)
        out.append(hi)
    return torch.tensor(out, dtype=torch.float64)
