"""Two learners at once: the map over machine learning rate x human rate, and its stability boundary.

``python -m torchcoadapt.coadapt`` (config ``conf/coadapt.yaml``) runs every (machine lr, human
rate) cell of ``map.*`` with ``map.learners`` pairs each, all in one batched population, and writes
``map.json`` (final residual, time to compensation, the human's final share, divergence, per cell)
and the figures of ``docs/coadaptation.md``.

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

import logging
import math
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig
from torch import Tensor

from torchcoadapt import conf_dir
from torchcoadapt.config import CoadaptConfig, Config, ConfigError, register, to_config
from torchcoadapt.estimators import reinforce
from torchcoadapt.factory import make_estimator, make_generator, make_human, make_policy, make_task
from torchcoadapt.humans import Human, IdealHuman
from torchcoadapt.logs import write_json_atomic
from torchcoadapt.policy import RotationPolicy
from torchcoadapt.rollout import rollout
from torchcoadapt.task import ReachTask, TaskParams

log = logging.getLogger("torchcoadapt.coadapt")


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


def make_map_human(cfg: Any, population: int, v_max: float, rate: Tensor) -> Human:
    """The configured human with its rate (``lr`` of ``pg``, ``B`` of the single-rate human) per learner."""
    return make_human(cfg, population, v_max, **{("lr" if cfg.name == "pg" else "b_slow"): rate})


def _none_if_nan(x: float) -> float | None:
    return x if math.isfinite(x) else None


def run_map(cfg: CoadaptConfig, *, progress: bool = False) -> dict[str, Any]:
    """Run every cell of the map at once; the summary that ``map.json`` holds.

    A pair whose |residual| exceeds ``map.divergence_deg`` (or stops being finite) is flagged as
    diverged at that update and frozen there (neither learner moves again), so nothing non-finite
    is ever computed from it; a cell with a diverged pair reports ``diverged`` with the fraction
    and the first update, a message in ``messages``, and ``null`` for its metrics.
    """
    m = cfg.map
    device, dtype = cfg.torch_device, cfg.torch_dtype
    lrs = torch.tensor(m.machine_lr, dtype=dtype, device=device)  # (rows,)
    rates = torch.tensor(m.human_rate, dtype=dtype, device=device)  # (cols,)
    n_lr, n_rate, L = len(m.machine_lr), len(m.human_rate), m.learners
    P, N, U = n_lr * n_rate * L, cfg.train.trials_per_update, cfg.train.updates
    lr = (
        lrs[:, None, None].expand(n_lr, n_rate, L).reshape(P)
    )  # (P,) learner p sits in cell (p // (n_rate L), p // L % n_rate)
    rate = rates[None, :, None].expand(n_lr, n_rate, L).reshape(P)  # (P,)
    bias = cfg.env.bias_deg
    decay = cfg.optim.decay

    task = make_task(cfg.env).to(device, dtype)
    human = make_map_human(cfg.human, P, cfg.env.v_max, rate).to(device, dtype)
    policy = make_policy(cfg.policy, P).to(device, dtype)
    generator = make_generator(cfg)
    estimate = make_estimator(cfg.estimator)

    active = torch.ones(P, dtype=torch.bool, device=device)  # (P,)
    diverged_at = torch.full((P,), -1, dtype=torch.int64, device=device)  # (P,)
    h_hist = torch.zeros(U, P, dtype=dtype, device=device)  # (U, P) human compensation, degrees
    m_hist = torch.zeros(U, P, dtype=dtype, device=device)  # (U, P) machine compensation, degrees
    theta = policy.theta.detach().clone()  # (P,) the machine's state; policy.theta is what the trials use
    t0 = time.perf_counter()
    for update in range(U):
        with torch.no_grad():
            # A frozen pair's trials are discarded; it reaches with the twist undone so that its
            # reaches end as fast as a converged pair's instead of wandering for max_steps.
            parked = -math.radians(bias) + torch.deg2rad(human.compensation_deg.to(dtype))  # (P,)
            policy.theta.copy_(torch.where(active, theta, parked))
        batch = rollout(
            task, human, policy, N, cfg.estimator.gamma, generator, check_every=cfg.train.check_every
        )
        g = estimate(batch).grad[:, 0]  # (P,)
        before = {k: v.clone() for k, v in human.state_dict().items()}
        human.learn(batch.outcome())
        with torch.no_grad():
            stepped = (1 - decay) * (theta + lr * g)  # (P,) theta <- (1 - d)(theta + alpha g)
            theta = torch.where(active, stepped, theta)
            for k, v in human.state_dict().items():  # a frozen pair's human does not move either
                if v.shape == (P,):
                    v.copy_(torch.where(active, v, before[k]))
        h = human.compensation_deg.to(dtype)  # (P,)
        c_m = -torch.rad2deg(theta)  # (P,)
        resid = bias - h - c_m  # (P,)
        bad = active & ~(torch.isfinite(resid) & (resid.abs() <= m.divergence_deg))
        diverged_at = torch.where(bad, update, diverged_at)
        active &= ~bad
        h_hist[update], m_hist[update] = h, c_m
        if progress and (update % 25 == 0 or update == U - 1):
            log.info("update %d/%d: %d of %d pairs diverged", update + 1, U, int((~active).sum()), P)
    with torch.no_grad():
        policy.theta.copy_(theta)
    elapsed = time.perf_counter() - t0

    G, G_se = loop_gain(
        bias, cfg.estimator.gamma, tuple(cfg.policy.sigma), trials=m.gain_trials, seed=cfg.seed
    )
    cells = _cell_metrics(h_hist, m_hist, diverged_at, n_lr, n_rate, L, bias, m.compensated)
    messages = []
    for i in range(n_lr):
        for j in range(n_rate):
            c = cells[i][j]
            if c["diverged"]:
                messages.append(
                    f"machine lr {m.machine_lr[i]:g} x human rate {m.human_rate[j]:g}: "
                    f"{c['diverged_fraction'] * L:.0f} of {L} pairs diverged (|residual| > "
                    f"{m.divergence_deg:g} deg) from update {c['diverged_update']}; metrics left null"
                )
    a = float(getattr(cfg.human, "a_slow", 1.0))
    human_decay = float(getattr(cfg.human, "decay", 0.0))
    boundary = boundary_machine_lr(
        rates.cpu().double(), cfg.human.name, G, a=a, human_decay=human_decay, decay=decay
    )
    return {
        "human": cfg.human.name,
        "machine_lr": list(m.machine_lr),
        "human_rate": list(m.human_rate),
        "human_rate_means": "lr" if cfg.human.name == "pg" else "B",
        "human_retention_A": a if cfg.human.name != "pg" else 1 - human_decay,
        "machine_decay": decay,
        "learners_per_cell": L,
        "updates": U,
        "trials_per_update": N,
        "bias_deg": bias,
        "divergence_deg": m.divergence_deg,
        "compensated": m.compensated,
        "loop_gain_G": G,
        "loop_gain_G_se": G_se,
        "boundary_machine_lr": [_none_if_nan(float(x)) for x in boundary],
        "cells": cells,
        "messages": messages,
        "curves": {  # (U, rows, cols) cell means per update, degrees; diverged pairs frozen where they left
            "human_deg": h_hist.reshape(U, n_lr, n_rate, L).mean(-1).cpu().tolist(),
            "machine_deg": m_hist.reshape(U, n_lr, n_rate, L).mean(-1).cpu().tolist(),
        },
        "map_s": elapsed,
        "seed": cfg.seed,
    }


def _cell_metrics(
    h_hist: Tensor,
    m_hist: Tensor,
    diverged_at: Tensor,
    n_lr: int,
    n_rate: int,
    L: int,
    bias: float,
    compensated: float,
) -> list[list[dict[str, Any]]]:
    """Per cell: tail residual, time to ``compensated`` x the twist, the human's share, divergence."""
    U = h_hist.shape[0]
    tail = max(1, U // 10)
    h = h_hist.reshape(U, n_lr, n_rate, L)
    mm = m_hist.reshape(U, n_lr, n_rate, L)
    total = (h + mm).mean(-1)  # (U, rows, cols) cell-mean compensation
    reached = total >= compensated * bias  # (U, rows, cols)
    first = torch.where(reached.any(0), reached.double().argmax(0) + 1, -1)  # (rows, cols) updates
    resid = bias - h[-tail:] - mm[-tail:]  # (tail, n_lr, n_rate, L)
    div = (diverged_at >= 0).reshape(n_lr, n_rate, L)
    div_at = diverged_at.reshape(n_lr, n_rate, L)
    cells: list[list[dict[str, Any]]] = []
    for i in range(n_lr):
        row = []
        for j in range(n_rate):
            d = bool(div[i, j].any())
            r = resid[:, i, j]  # (tail, L)
            share = float(h[-tail:, i, j].mean() / bias)
            row.append(
                {
                    "diverged": d,
                    "diverged_fraction": float(div[i, j].double().mean()),
                    "diverged_update": int(div_at[i, j][div[i, j]].min()) + 1 if d else None,
                    "residual_deg": None if d else _none_if_nan(float(r.mean())),
                    "abs_residual_deg": None if d else _none_if_nan(float(r.abs().mean())),
                    "residual_sd_deg": None if d else _none_if_nan(float(r.std())),
                    "time_to_compensated": None if d or int(first[i, j]) < 0 else int(first[i, j]),
                    "human_share": None if d else _none_if_nan(share),
                }
            )
        cells.append(row)
    return cells


register()


@hydra.main(version_base="1.3", config_path=str(conf_dir()), config_name="coadapt")
def main(cfg: DictConfig) -> None:
    run_dir = Path(HydraConfig.get().runtime.output_dir)
    try:
        config = to_config(cfg, CoadaptConfig)
    except ConfigError as err:
        log.error("%s", err)
        if run_dir.is_dir() and {p.name for p in run_dir.iterdir()} <= {".hydra", "coadapt.log"}:
            shutil.rmtree(run_dir, ignore_errors=True)  # nothing but Hydra's records of a refused run
        sys.exit(2)
    assert isinstance(config, CoadaptConfig)
    # The map's per-step tensors are small: one thread avoids the oversubscription that slows
    # them several-fold on a shared machine.
    torch.set_num_threads(1)
    m = config.map
    log.info(
        "map: %d machine lr x %d human rates x %d pairs, %d updates of %d trials (human=%s)",
        len(m.machine_lr),
        len(m.human_rate),
        m.learners,
        config.train.updates,
        config.train.trials_per_update,
        config.human.name,
    )
    summary = run_map(config, progress=True)
    write_json_atomic(run_dir / "map.json", summary)
    for msg in summary["messages"]:
        log.warning("diverged: %s", msg)
    log.info(
        "wrote %s (%.0f s; G = %.3f +- %.3f)",
        run_dir / "map.json",
        summary["map_s"],
        summary["loop_gain_G"],
        summary["loop_gain_G_se"],
    )
    if m.figures_dir:
        from torchcoadapt.coadapt_figures import make_figures

        for path in make_figures(Path(m.runs_dir), Path(m.figures_dir), maps=[run_dir / "map.json"]):
            log.info("figure: %s", path)


if __name__ == "__main__":
    main()
