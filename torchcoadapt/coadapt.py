"""Two learners at once: the map over machine learning rate x human rate, and its stability boundary.

``python -m torchcoadapt.coadapt`` (config ``conf/coadapt.yaml``) runs every (machine lr, human
rate) cell of ``map.*`` with ``map.learners`` pairs each, all in one batched population, and writes
``map.json`` (final residual, time to compensation, the human's final share, divergence, per cell)
and the figures of ``docs/coadaptation.md`` (into ``map.figures_dir``, default
``outputs/coadapt/figures``; ``map.figures_dir=docs/figures`` redraws the committed ones).

On a cluster the rows split into jobs and are gathered afterwards (docs/sweeps.md)::

    python -m torchcoadapt.coadapt -m hydra/launcher=slurm map.chunks=4 map.chunk=0,1,2,3
    python -m torchcoadapt.coadapt map.gather=<that sweep's directory>

Chunk ``c`` of ``n`` runs rows ``c, c + n, ...`` (machine lrs) with pairs drawn from seed
``seed + c``; the gather checks that the chunks are one map's and writes the whole ``map.json``.

``train.timeline=person`` runs the map on a person's clock (the human learning after every trial)
and compares it with that clock's boundary.

The theory it is compared with (the linearised loop, its fixed points and stability boundary) is in
:mod:`torchcoadapt.studies.theory`.
"""

from __future__ import annotations

import logging
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig
from torch import Tensor

from torchcoadapt import conf_dir
from torchcoadapt.config.compose import checked, fail, freeze_imports
from torchcoadapt.config.schema import CoadaptConfig, ConfigError, Timeline, register, to_config
from torchcoadapt.learning import Learners, learning_step
from torchcoadapt.learning.factory import make_learners
from torchcoadapt.records.documents import DocumentError, read_map
from torchcoadapt.records.entry import run_app
from torchcoadapt.records.rundir import RunDirError, claim_run
from torchcoadapt.run.logs import write_json_atomic
from torchcoadapt.studies.coadapt_figures import make_figures
from torchcoadapt.studies.theory import (
    boundary_machine_lr,
    loop_gain_of,
    person_block,
    person_boundary_machine_lr,
)

log = logging.getLogger("torchcoadapt.coadapt")


def _none_if_nan(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _population(cfg: CoadaptConfig) -> tuple[list[int], Tensor, Tensor]:
    """This chunk's rows of the map, and every learner's machine lr and human rate, ``(P,)`` each:
    learner ``p`` sits in cell ``(p // (n_rate L), p // L % n_rate)``."""
    m = cfg.map
    device, dtype = cfg.torch_device, cfg.torch_dtype
    rows = list(range(len(m.machine_lr)))[m.chunk :: m.chunks]  # this chunk's rows of the whole map
    lrs = torch.tensor([m.machine_lr[i] for i in rows], dtype=dtype, device=device)  # (rows,)
    rates = torch.tensor(m.human_rate, dtype=dtype, device=device)  # (cols,)
    n_lr, n_rate, L = len(rows), len(m.human_rate), m.learners
    lr = lrs[:, None, None].expand(n_lr, n_rate, L).reshape(-1)  # (P,)
    rate = rates[None, :, None].expand(n_lr, n_rate, L).reshape(-1)  # (P,)
    return rows, lr, rate


def _train_pairs(cfg: CoadaptConfig, learners: Learners, progress: bool) -> tuple[Tensor, Tensor, Tensor]:
    """Every pair's updates; the human's and the machine's compensation per update, ``(U, P)``
    degrees each, and the update each pair diverged at (``-1``: never), ``(P,)``.

    A pair whose |residual| exceeds ``map.divergence_deg`` (or stops being finite) is flagged as
    diverged at that update and frozen there (neither learner moves again), so nothing non-finite
    is ever computed from it.
    """
    device, dtype = cfg.torch_device, cfg.torch_dtype
    human, policy = learners.human, learners.policy
    P, U, bias = policy.theta.shape[0], cfg.train.updates, cfg.env.bias_deg
    active = torch.ones(P, dtype=torch.bool, device=device)  # (P,)
    diverged_at = torch.full((P,), -1, dtype=torch.int64, device=device)  # (P,)
    h_hist = torch.zeros(U, P, dtype=dtype, device=device)  # (U, P) human compensation, degrees
    m_hist = torch.zeros(U, P, dtype=dtype, device=device)  # (U, P) machine compensation, degrees
    theta = policy.theta.detach().clone()  # (P,) the machine's state; policy.theta is what the trials use
    for update in range(U):
        with torch.no_grad():
            # A frozen pair's trials are discarded; it reaches with the twist undone so that its
            # reaches end as fast as a converged pair's instead of wandering for max_steps.
            parked = -math.radians(bias) + torch.deg2rad(human.compensation_deg.to(dtype))  # (P,)
            policy.theta.copy_(torch.where(active, theta, parked))
        learning_step(learners, frozen=~active)  # a frozen pair's machine and human do not move
        theta = torch.where(active, policy.theta.detach(), theta)
        h = human.compensation_deg.to(dtype)  # (P,)
        c_m = -torch.rad2deg(theta)  # (P,)
        resid = bias - h - c_m  # (P,)
        bad = active & ~(torch.isfinite(resid) & (resid.abs() <= cfg.map.divergence_deg))
        diverged_at = torch.where(bad, update, diverged_at)
        active &= ~bad
        h_hist[update], m_hist[update] = h, c_m
        if progress and (update % 25 == 0 or update == U - 1):
            log.info("update %d/%d: %d of %d pairs diverged", update + 1, U, int((~active).sum()), P)
    with torch.no_grad():
        policy.theta.copy_(theta)
    return h_hist, m_hist, diverged_at


def _boundaries(cfg: CoadaptConfig, G: float) -> dict[str, Any]:
    """The derived stability boundary's machine lr at the map's human rates and along a curve."""
    m, N = cfg.map, cfg.train.trials_per_update
    a = float(getattr(cfg.human, "a_slow", 1.0))
    human_decay = float(getattr(cfg.human, "decay", 0.0))
    person = cfg.train.timeline == Timeline.person

    def boundary_of(r: Tensor) -> Tensor:
        """The derived boundary's machine lr at human rates ``r``, on the map's timeline."""
        if person:  # the delayed machine step: the block map's spectral radius (studies.theory)
            return person_boundary_machine_lr(
                r, G, N, human=cfg.human.name, a=a, human_decay=human_decay, decay=cfg.optim.decay
            )
        return boundary_machine_lr(r, cfg.human.name, G, a=a, human_decay=human_decay, decay=cfg.optim.decay)

    boundary = boundary_of(torch.tensor(m.human_rate, dtype=torch.float64))
    lo, hi = math.log10(min(m.human_rate)) - 0.2, math.log10(max(m.human_rate)) + 0.2
    curve_rates = torch.logspace(lo, hi, 60, dtype=torch.float64)  # (60,) for the figure's line
    return {
        "human_retention_A": a if cfg.human.name != "pg" else 1 - human_decay,
        "boundary_machine_lr": [_none_if_nan(float(x)) for x in boundary],
        "boundary_curve": {
            "human_rate": curve_rates.tolist(),
            "machine_lr": [_none_if_nan(float(x)) for x in boundary_of(curve_rates)],
        },
    }


def run_map(cfg: CoadaptConfig, *, progress: bool = False) -> dict[str, Any]:
    """Run every cell of the map at once; the summary that ``map.json`` holds.

    A cell with a diverged pair (see :func:`_train_pairs`) reports ``diverged`` with the fraction
    and the first update, a message in ``messages``, and ``null`` for its metrics.
    """
    m = cfg.map
    rows, lr, rate = _population(cfg)
    machine_lr = [m.machine_lr[i] for i in rows]
    n_lr, n_rate, L = len(rows), len(m.human_rate), m.learners
    U, N, bias = cfg.train.updates, cfg.train.trials_per_update, cfg.env.bias_deg
    # Every learner its own machine lr and human rate; the learning step's one update for all.
    per_learner = {("lr" if cfg.human.name == "pg" else "b_slow"): rate}
    learners = make_learners(cfg, lr.shape[0], cfg.seed + m.chunk, machine_lr=lr, **per_learner)
    t0 = time.perf_counter()
    h_hist, m_hist, diverged_at = _train_pairs(cfg, learners, progress)
    elapsed = time.perf_counter() - t0
    # The gain the machine has at the run's own N: its estimator and baseline over N trials an update.
    G, G_se = loop_gain_of(cfg, trials=m.gain_trials, seed=cfg.seed)
    cells = _cell_metrics(h_hist, m_hist, diverged_at, n_lr, n_rate, L, bias, m.compensated)
    return {
        "human": cfg.human.name,
        "timeline": cfg.train.timeline.value,
        "machine_lr": machine_lr,
        "human_rate": list(m.human_rate),
        "human_rate_means": "lr" if cfg.human.name == "pg" else "B",
        "machine_decay": cfg.optim.decay,
        "learners_per_cell": L,
        "updates": U,
        "trials_per_update": N,
        "bias_deg": bias,
        "divergence_deg": m.divergence_deg,
        "compensated": m.compensated,
        "loop_gain_G": G,
        "loop_gain_G_se": G_se,
        "loop_gain_of": {  # how G was measured: the mean of trials // N estimates of N trials each
            "N": N,
            "trials": max(m.gain_trials, N),
            "estimator": cfg.estimator.name.value,
            "baseline": cfg.estimator.baseline.value,
        },
        **_boundaries(cfg, G),
        "cells": cells,
        "messages": _messages(cells, machine_lr, list(m.human_rate), L, m.divergence_deg),
        "curves": {  # (U, rows, cols) cell means per update, degrees; diverged pairs frozen where they left
            "human_deg": h_hist.reshape(U, n_lr, n_rate, L).mean(-1).cpu().tolist(),
            "machine_deg": m_hist.reshape(U, n_lr, n_rate, L).mean(-1).cpu().tolist(),
        },
        "map_s": elapsed,
        "seed": cfg.seed,
        **({"chunk": {"index": m.chunk, "of": m.chunks, "rows": rows}} if m.chunks > 1 else {}),
    }


def _mean_recursion(cfg: CoadaptConfig, rate: float, lr: float, G: float) -> tuple[Tensor, float]:
    """The noiseless linearised loop's residual after each update, ``(U,)`` degrees, from 0, and its
    update map's spectral radius: the map's single-rate human at ``rate``, the machine at ``lr``
    (:mod:`torchcoadapt.studies.theory`)."""
    A, d, N, r = (
        float(getattr(cfg.human, "a_slow", 1.0)),
        cfg.optim.decay,
        cfg.train.trials_per_update,
        cfg.env.bias_deg,
    )
    states = [("human", A, rate), ("machine", 1 - d, (1 - d) * lr * G)]
    if cfg.train.timeline == Timeline.person:
        M, v = person_block(states, N)
    else:  # z' = (diag(D) - v 1^T) z + v r
        v = torch.tensor([rate, (1 - d) * lr * G], dtype=torch.float64)
        M = torch.diag(torch.tensor([A, 1 - d], dtype=torch.float64)) - v[:, None]
    z, out = torch.zeros(2, dtype=torch.float64), []
    for _ in range(cfg.train.updates):
        z = M @ z + v * r
        out.append(r - float(z.sum()))
    return torch.tensor(out, dtype=torch.float64), float(torch.linalg.eigvals(M).abs().max())


def _boundary_cell(
    cfg: CoadaptConfig,
    et: Tensor,
    flagged: Tensor,
    rate: float,
    factor: float,
    lr: float,
    G: float,
    tail: slice,
    z: float,
) -> dict[str, Any]:
    """:func:`boundary_runs`' verdict on one cell from its tail's residuals ``et`` (T, L) and its
    flagged pairs ``flagged`` (L,)."""
    L, r = et.shape[1], cfg.env.bias_deg
    sign = torch.tensor([(-1.0) ** u for u in range(cfg.train.updates)], dtype=torch.float64)[tail]  # (T,)
    rms = et.abs().clamp_max(cfg.map.divergence_deg).pow(2).mean(0).sqrt()  # (L,) a flagged pair at the mark
    mean, alt = et.mean(0), (sign[:, None] * et).mean(0)  # (L,) each
    lin, rho = _mean_recursion(cfg, rate, lr, G)
    lin_mean, lin_alt = float(lin[tail].mean()), float((sign * lin[tail]).mean())

    def se(x: Tensor) -> float:
        return float(x.std()) / math.sqrt(L)

    diverges = float(rms.mean()) - z * se(rms) > r
    converges = (
        not bool(flagged.any())
        and abs(float(mean.mean()) - lin_mean) <= z * se(mean)
        and abs(float(alt.mean()) - lin_alt) <= z * se(alt)
    )
    return {
        "human_rate": rate,
        "factor": factor,
        "machine_lr": lr,
        "predicted": "stable" if factor < 1 else "unstable",
        "radius": rho,
        "verdict": "diverges" if diverges else "converges" if converges else "neither",
        "flagged": int(flagged.sum()),
        "tail_rms_deg": float(rms.mean()),
        "tail_rms_se": se(rms),
        "tail_mean_deg": float(mean.mean()),
        "tail_mean_se": se(mean),
        "tail_alternating_deg": float(alt.mean()),
        "tail_alternating_se": se(alt),
        "linear_mean_deg": lin_mean,
        "linear_alternating_deg": lin_alt,
    }


def boundary_runs(cfg: CoadaptConfig, factors: Sequence[float], *, z: float = 3.0) -> dict[str, Any]:
    """The derived stability boundary against runs: for each human rate of ``map.human_rate`` and each
    factor ``f``, ``map.learners`` pairs with the machine at ``f`` times the boundary's lr (the G of
    the run's own N, :func:`~torchcoadapt.studies.theory.loop_gain_of`), run as the map runs them.

    Per cell, over the last third of the updates (the tail), with ``z`` standard errors (their SD
    over the pairs / sqrt(pairs)):

    - **diverges**: the pairs' root-mean-square residual in the tail exceeds the twist by more than
      ``z`` SE (the loop ends further from its fixed point than it started; a pair flagged past
      ``map.divergence_deg`` is frozen there and counts with that mark);
    - **converges**: no pair was flagged, and both the tail's mean residual and its alternating part
      (the mean of ``(-1)^u e_u``, the mode that flips sign every update, which is the one that loses
      stability) lie within ``z`` SE of the noiseless linearised loop's (:func:`_mean_recursion`),
      which has decayed toward its fixed point;
    - otherwise **neither**.
    """
    m, U, r = cfg.map, cfg.train.updates, cfg.env.bias_deg
    G, G_se = loop_gain_of(cfg, trials=m.gain_trials, seed=cfg.seed)
    rates = torch.tensor(m.human_rate, dtype=torch.float64)
    bounds = _boundaries(cfg, G)["boundary_machine_lr"]
    L, nf, nr = m.learners, len(factors), len(m.human_rate)
    lr = torch.tensor(
        [[f * (b or math.nan) for b in bounds] for f in factors], dtype=torch.float64
    )  # (nf, nr)
    if not torch.isfinite(lr).all():
        raise ConfigError(f"map.human_rate={list(m.human_rate)}: a rate has no stable machine lr to scale")
    device, dtype = cfg.torch_device, cfg.torch_dtype
    per = lr[:, :, None].expand(nf, nr, L).reshape(-1).to(device, dtype)  # (P,)
    rate = rates[None, :, None].expand(nf, nr, L).reshape(-1).to(device, dtype)  # (P,)
    learners = make_learners(cfg, per.shape[0], cfg.seed, machine_lr=per, b_slow=rate)
    h_hist, m_hist, diverged_at = _train_pairs(cfg, learners, progress=False)
    e = (r - h_hist - m_hist).double().cpu().reshape(U, nf, nr, L)  # (U, nf, nr, L) residual, degrees
    flagged = (diverged_at >= 0).cpu().reshape(nf, nr, L)
    tail = slice(U - max(2, U // 3), U)
    cells = [
        _boundary_cell(cfg, e[tail, i, j], flagged[i, j], b, f, float(lr[i, j]), G, tail, z)
        for i, f in enumerate(factors)
        for j, b in enumerate(m.human_rate)
    ]
    return {
        "timeline": cfg.train.timeline.value,
        "trials_per_update": cfg.train.trials_per_update,
        "loop_gain_G": G,
        "loop_gain_G_se": G_se,
        "boundary_machine_lr": bounds,
        "pairs_per_cell": L,
        "updates": U,
        "z": z,
        "cells": cells,
    }


def boundary_table(result: dict[str, Any]) -> str:
    """:func:`boundary_runs`' cells as a Markdown table (the linear loop's alternating part where
    it decays; where it grows, the runs are judged by their RMS)."""

    def row(c: dict[str, Any]) -> str:
        linear = f"{c['linear_alternating_deg']:.2f}" if c["radius"] < 1 else "grows"
        return (
            f"| {c['human_rate']:g} | {c['factor']:g} | {c['machine_lr']:.4f} | {c['radius']:.3f} "
            f"| {c['flagged']} of {result['pairs_per_cell']} "
            f"| {c['tail_rms_deg']:.1f} ± {c['tail_rms_se']:.1f} "
            f"| {c['tail_alternating_deg']:.2f} ± {c['tail_alternating_se']:.2f} ({linear}) "
            f"| {c['verdict']} |"
        )

    head = (
        f"N = {result['trials_per_update']}, G = {result['loop_gain_G']:.3f}, {result['timeline']} clock, "
        f"{result['updates']} updates, z = {result['z']:g}\n\n"
        "| B | x boundary | machine lr | radius | flagged | tail RMS (deg) "
        "| tail alternating (linear) | run |\n"
        "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |\n"
    )
    return head + "\n".join(row(c) for c in result["cells"])


def diverged_line(summary: dict[str, Any]) -> str | None:
    """The one warning of a map with diverged pairs: how many of how many, in how many cells."""
    cells = [c for row in summary["cells"] for c in row]
    L = summary["learners_per_cell"]
    pairs = round(sum(c["diverged_fraction"] * L for c in cells))
    if not pairs:
        return None
    hit = sum(1 for c in cells if c["diverged"])
    return (
        f"{pairs} of {len(cells) * L} pairs diverged (|residual| > {summary['divergence_deg']:g} deg),"
        f" in {hit} of {len(cells)} cells: their metrics are null (map.json's messages name them)"
    )


def _messages(
    cells: list[list[dict[str, Any]]], machine_lr: list[float], human_rate: list[float], L: int, limit: float
) -> list[str]:
    """One line per cell with a diverged pair, in row order."""
    return [
        f"machine lr {machine_lr[i]:g} x human rate {human_rate[j]:g}: "
        f"{c['diverged_fraction'] * L:.0f} of {L} pairs diverged (|residual| > "
        f"{limit:g} deg) from update {c['diverged_update']}; metrics left null"
        for i, row in enumerate(cells)
        for j, c in enumerate(row)
        if c["diverged"]
    ]


PER_CHUNK = ("machine_lr", "cells", "messages", "curves", "map_s", "seed", "chunk")
"""The keys of a chunk's map.json that hold its own rows or run; every other key is the map's."""


def gather_maps(sweep_dir: Path) -> dict[str, Any]:
    """Merge the chunks' ``map.json`` under ``sweep_dir`` (one per job directory) into the whole map.

    Raises :class:`ConfigError` naming what is wrong: no chunks, a chunk missing or twice, or
    chunks of different maps (any setting other than :data:`PER_CHUNK` differs).
    """
    found = sorted(sweep_dir.glob("*/map.json"))
    parts = [read_map(p) for p in found]
    parts = [p for p in parts if "chunk" in p]
    if not parts:
        raise ConfigError(f"map.gather={sweep_dir}: no chunk's map.json in its job directories")
    n = parts[0]["chunk"]["of"]
    index = sorted(p["chunk"]["index"] for p in parts)
    if index != list(range(n)) or any(p["chunk"]["of"] != n for p in parts):
        raise ConfigError(
            f"map.gather={sweep_dir}: chunks {index} found; a map of {n} chunks needs 0 .. {n - 1}"
        )
    shared = {k: v for k, v in parts[0].items() if k not in PER_CHUNK}
    for p in parts[1:]:
        other = {k: v for k, v in p.items() if k not in PER_CHUNK}
        if other != shared:
            keys = sorted(k for k in shared.keys() | other.keys() if shared.get(k) != other.get(k))
            raise ConfigError(f"map.gather={sweep_dir}: its chunks are of different maps ({', '.join(keys)})")
    by_row = {}  # row of the whole map -> (its chunk's summary, its index there)
    for p in parts:
        for k, row in enumerate(p["chunk"]["rows"]):
            by_row[row] = (p, k)
    order = [by_row[r] for r in range(len(by_row))]
    machine_lr = [p["machine_lr"][k] for p, k in order]
    cells = [p["cells"][k] for p, k in order]
    curves = {  # (U, rows, cols)
        name: [[p["curves"][name][u][k] for p, k in order] for u in range(shared["updates"])]
        for name in parts[0]["curves"]
    }
    L, limit = shared["learners_per_cell"], shared["divergence_deg"]
    return {
        **shared,
        "machine_lr": machine_lr,
        "cells": cells,
        "messages": _messages(cells, machine_lr, shared["human_rate"], L, limit),
        "curves": curves,
        "map_s": max(p["map_s"] for p in parts),
        "chunks_map_s": [p["map_s"] for p in sorted(parts, key=lambda p: p["chunk"]["index"])],
        "seed": parts[0]["seed"],
        "gathered_from": [str(f.parent) for f in found],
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


def _check(cfg: DictConfig) -> CoadaptConfig:
    """The validated map config (raises ConfigError)."""
    config = to_config(cfg, CoadaptConfig)
    assert isinstance(config, CoadaptConfig)
    return config


register()


def _prepare(cfg: DictConfig) -> tuple[CoadaptConfig, dict[str, Any] | None]:
    """The validated config and, with ``map.gather``, the gathered map (raises ConfigError)."""
    config = to_config(cfg, CoadaptConfig)
    assert isinstance(config, CoadaptConfig)
    return config, gather_maps(Path(config.map.gather)) if config.map.gather else None


def _announce(config: CoadaptConfig) -> None:
    m = config.map
    log.info(
        "map: %d machine lr x %d human rates x %d pairs, %d updates of %d trials (human=%s)%s",
        len(range(len(m.machine_lr))[m.chunk :: m.chunks]),
        len(m.human_rate),
        m.learners,
        config.train.updates,
        config.train.trials_per_update,
        config.human.name,
        f", chunk {m.chunk} of {m.chunks}" if m.chunks > 1 else "",
    )


@checked("coadapt", _check)
@hydra.main(version_base="1.3", config_path=str(conf_dir()), config_name="coadapt")
def main(cfg: DictConfig) -> None:
    """Claim the map's directory (never another app's run, never a map already there), validate,
    then compute or gather the map; a refusal is one line (exit 2) and removes only what this
    command made."""
    hydra_cfg = HydraConfig.get()
    run_dir = Path(hydra_cfg.runtime.output_dir)
    try:
        with claim_run(run_dir, app="coadapt", outputs=("map.json",), records=hydra_cfg.output_subdir) as run:
            config, gathered = _prepare(cfg)
            run.accept()
            _make_map(config, gathered, run_dir, hydra_cfg.runtime.choices.get("debug") == "smoke")
    except (ConfigError, RunDirError, DocumentError) as err:
        fail(str(err))


def _make_map(config: CoadaptConfig, gathered: dict[str, Any] | None, run_dir: Path, smoke: bool) -> None:
    m = config.map
    if gathered is None:
        # The map's per-step tensors are small: one thread avoids the oversubscription that slows
        # them several-fold on a shared machine.
        torch.set_num_threads(1)
        _announce(config)
    summary = run_map(config, progress=True) if gathered is None else gathered
    write_json_atomic(run_dir / "map.json", summary)
    if line := diverged_line(summary):
        log.warning("%s", line)
    log.info(
        "wrote %s (%.0f s%s; G = %.3f +- %.3f at N = %s)",
        run_dir / "map.json",
        summary["map_s"],
        f", the longest of {len(summary['chunks_map_s'])} chunks" if gathered else "",
        summary["loop_gain_G"],
        summary["loop_gain_G_se"],
        summary.get("loop_gain_of", {}).get("N", "all"),
    )
    figures = run_dir if smoke else Path(m.figures_dir)  # a smoke map's figure replaces no other
    if m.figures_dir and m.chunks == 1:  # a chunk's rows are drawn with the whole map, after the gather
        for path in make_figures({}, figures, maps=[run_dir / "map.json"]):
            log.info("figure: %s", path)


if __name__ == "__main__":
    freeze_imports()
    sys.exit(run_app("coadapt", main))
