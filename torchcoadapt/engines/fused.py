"""Fused rollouts: the same trials as :func:`torchcoadapt.engines.generic.rollout`, with less work per step.

What changes against the generic loop (the per-step sums of ``rollout.py``):

- **Scores from the statistics.** A step accumulates each trial's sufficient statistics
  (:class:`torchcoadapt.model.scores.GaussianStats`: ``sum e x^T``, ``sum x x^T``, ``sum e * e``,
  the step count) instead of running a backward. After the last step
  :func:`torchcoadapt.model.scores.coefficient_scores` gives the exact
  ``psi_k = sum_t grad log pi(a_t | x_t) = K sum_t e_t x_t^T``, with the coefficients ``K`` of the
  mean's matrix by autograd (:func:`~torchcoadapt.model.scores.mean_and_coefficients`): the gradient
  of each trial's log-likelihood in those statistics
  (:func:`~torchcoadapt.model.scores.stats_scores`), without a backward through it.
- **No trigonometry per step.** The mean's matrix ``M(theta)`` is formed once per update; the
  human aims along the normalised vector to the target and the twist is a fixed 2 x 2 matrix.
- **Steps in blocks.** The ``check_every`` steps between two host checks for "all trials ended"
  run as one call, :func:`steps_block`; ``engine=compiled`` hands that call to ``torch.compile``,
  which fuses the block's steps into one loop over the trials (one call per block amortises the
  per-call overhead at small batches). Without a working compiler it falls back to eager.
- **x and y apart.** Every vector is two flat (n,) tensors, so that kernels vectorise over
  trials instead of looping over pairs.
- **Ended trials leave the batch.** Once at most half of the batch is live at a block's start,
  the live trials are gathered into a smaller batch (in their order) and the ended ones' results
  written back to the full-size (P x N) results; in a compiled run the smaller batches share one
  graph with a dynamic trial count.
- **Noise made where it is used.** ``eps_t`` is the counter-based noise of
  :mod:`torchcoadapt.model.noise`, a function of each trial's two seed words (drawn once per update,
  as the generic loop draws them) and of ``t``: the block computes it inside its loop, with no
  draw from a generator per step, and a compacted batch gathers the seeds with its trials. So
  both loops simulate the same trials, whichever trials are live.

Used when there are no step hooks, the policy is a :class:`~torchcoadapt.model.policy.RotationPolicy`
or a :class:`~torchcoadapt.model.policy.LinearPolicy`, the task is not clamped, and the human an
:class:`~torchcoadapt.model.humans.IdealHuman` (those exact classes: the step below writes both
out); anything else runs the generic loop. docs/performance.md has the measurements.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from torchcoadapt.engines.result import Rollout, assemble
from torchcoadapt.model.estimators import StepSums
from torchcoadapt.model.humans import Human, IdealHuman
from torchcoadapt.model.noise import gaussian, step_words_of, trial_seeds
from torchcoadapt.model.policy import LinearPolicy, RotationPolicy
from torchcoadapt.model.scores import (
    coefficient_scores,
    mean_and_coefficients,
    parameter_size,
)
from torchcoadapt.model.task import ReachTask

log = logging.getLogger("torchcoadapt.engines.fused")


def fusable(human: Human, policy: torch.nn.Module) -> bool:
    """Whether :func:`fused_rollout` can run this pair (else the generic loop must).

    The fused step writes out the ideal human and a policy whose mean is a matrix times the
    joystick's output, given by its entries (the rotation and the linear policy); subclasses may
    change either, so only these exact classes qualify.
    """
    return type(policy) in (RotationPolicy, LinearPolicy) and type(human) is IdealHuman


CARRY = (
    "px", "py", "dist", "done", "steps", "ret", "discount", "reward_sum", "path_length",
    "see_x", "see_y", "sex_xx", "sex_xy", "sex_yx", "sex_yy", "sxx_xx", "sxx_xy", "sxx_yy",
)  # fmt: skip
"""What a block carries from step to step: (n,) tensors (``discount`` is a scalar).

Every vector is held as its x and y components, two (n,) tensors: with a trailing dim of 2 the
compiled kernel would loop over pairs instead of vectorising over trials.
"""


def steps_block(
    params: tuple[Tensor, ...],
    tx: Tensor,
    ty: Tensor,
    seeds: tuple[Tensor, Tensor],
    words: Tensor,
    carry: tuple[Tensor, ...],
    record: int,
    sums: tuple[tuple[Tensor, ...], tuple[Tensor, ...], int] | None = None,
) -> tuple[tuple[Tensor, ...], tuple[Tensor, Tensor], Tensor, Any]:
    """Steps ``t0 .. t0 + K - 1`` of all ``n`` trials, as the generic engine does them.

    The ``n`` trials are a flat batch (the full ``P x N`` in row-major order, or the live trials
    gathered from it). ``params``: (twist (2, 2), the four entries of ``M0 = M(theta)`` as (n,)
    tensors, sigma (2,), scalars: v_max, dt, lo, hi, target_radius, gamma, max_steps); ``tx, ty``
    (n,): the targets; ``seeds`` (n,) each: the trials' seed words; ``words`` (K, 2): the step
    words of the block's steps (:func:`~torchcoadapt.model.noise.step_words_of`: made on the host, one
    graph for every block start); ``carry``: see :data:`CARRY`. Returns the
    new carry, the action (x, y) of the block's first step (for the first error), the
    positions (K, record, 2) of the batch's first ``record`` trials (learner 0's, uncompacted),
    and, with ``sums = (K coefficients (4 D of (n,)), c (D of (n,)), P)`` for G(PO)MDP on the
    uncompacted batch, the new cumulated scores ``c_h += sum_q K_hq (e x^T)_q`` and the block's
    per-step sums over each learner's trials (K, P, 1 + 4 D): rho, c rho, c^2 rho, c^2, c
    (:func:`~torchcoadapt.model.scores.mean_and_coefficients`,
    :class:`~torchcoadapt.model.estimators.StepSums`).
    Per step, with ``d = target - pos``::

        u = v_max d / |d|                          the ideal human (IdealHuman)
        x = R(gamma_bias) u                        the twisted joystick (ReachTask.joystick)
        a = M0 x + sigma eps_t(seeds)              the policy's action (RotationPolicy.sample, noise.gaussian)
        pos' = clamp(pos + a dt)                   only for live trials (ReachTask.step)
        r = (|d| - |d'|) / |pos' - pos|            0 without motion, clamped to [-1, 1]
    """
    twist, (m_xx, m_xy, m_yx, m_yy), sigma, (v_max, dt, lo, hi, radius, gamma, max_steps) = params
    px, py, dist, done, steps, ret, discount, reward_sum, path_length, *stats = carry
    see_x, see_y, sex_xx, sex_xy, sex_yx, sex_yy, sxx_xx, sxx_xy, sxx_yy = stats
    tiny = torch.finfo(px.dtype).tiny
    first_a = (px, py)
    recorded = []
    coef, cs, P = sums if sums is not None else ((), (), 1)
    cs = list(cs)
    D = len(cs)
    rows = []
    # Eager pays per operation, not per element: there the block's noise is one batched call
    # (K, n); compiled code makes each step's noise inside the fused loop. The same numbers.
    eager_eps = None if torch.compiler.is_compiling() else gaussian(*seeds, 0, px.dtype, words.T[..., None])
    for k in range(words.shape[0]):
        live = ~done  # (n,)
        w = live.to(px.dtype)  # (n,) 1 for live trials: ended ones add nothing to the sums
        scale = v_max / dist.clamp_min(tiny)  # (n,) the human: full speed towards the target
        ux, uy = (tx - px) * scale, (ty - py) * scale
        x_x = twist[0, 0] * ux + twist[0, 1] * uy  # (n,) x = R(gamma_bias) u
        x_y = twist[1, 0] * ux + twist[1, 1] * uy
        mu_x = m_xx * x_x + m_xy * x_y  # (n,) mu = M(theta) x
        mu_y = m_yx * x_x + m_yy * x_y
        if eager_eps is None:
            eps_x, eps_y = gaussian(seeds[0], seeds[1], 0, px.dtype, words[k])  # (n,) eps_t
        else:
            eps_x, eps_y = eager_eps[0][k], eager_eps[1][k]
        e_x = sigma[0] * eps_x  # (n,) a - mu
        e_y = sigma[1] * eps_y
        a_x, a_y = mu_x + e_x, mu_y + e_y
        if k == 0:
            first_a = (a_x, a_y)
        nx = torch.where(live, (px + a_x * dt).clamp(lo, hi), px)  # (n,) ended trials stay
        ny = torch.where(live, (py + a_y * dt).clamp(lo, hi), py)
        d_now = torch.sqrt((tx - nx).square() + (ty - ny).square())  # (n,) |d_t|
        travel = torch.sqrt((nx - px).square() + (ny - py).square())  # (n,) |p_t - p_{t-1}|
        r = torch.where(travel > 0, (dist - d_now) / travel.clamp_min(tiny), 0.0).clamp(-1.0, 1.0)
        ret = ret + discount * r
        reward_sum = reward_sum + r
        path_length = path_length + travel
        ew_x, ew_y, xw_x = e_x * w, e_y * w, x_x * w
        see_x, see_y = see_x + ew_x * e_x, see_y + ew_y * e_y  # sum e * e
        sex_xx, sex_xy = sex_xx + ew_x * x_x, sex_xy + ew_x * x_y  # sum e x^T
        sex_yx, sex_yy = sex_yx + ew_y * x_x, sex_yy + ew_y * x_y
        sxx_xx, sxx_xy, sxx_yy = sxx_xx + xw_x * x_x, sxx_xy + xw_x * x_y, sxx_yy + w * x_y * x_y
        if sums is not None:  # G(PO)MDP: the cumulated scores, and this step's sums per learner
            rho = discount * r  # (n,) gamma^t r_t: 0 for ended trials (they do not move)
            for h in range(D):
                k = coef[4 * h : 4 * h + 4]
                cs[h] = cs[h] + (
                    k[0] * ew_x * x_x + k[1] * ew_x * x_y + k[2] * ew_y * x_x + k[3] * ew_y * x_y
                )
            cols = [rho, *(c * rho for c in cs), *(c * c * rho for c in cs), *(c * c for c in cs), *cs]
            rows.append(torch.stack(cols, -1).reshape(P, -1, 1 + 4 * D).sum(1))  # (P, 1 + 4 D)
        steps = steps + live.to(steps.dtype)
        done = done | (d_now <= radius) | (steps >= max_steps)
        px, py, dist = nx, ny, d_now
        discount = discount * gamma
        if record:
            recorded.append(torch.stack([px[:record], py[:record]], -1))  # learner 0's first trials
    paths = torch.stack(recorded) if record else px.new_zeros(0, 0, 2)
    stats = [see_x, see_y, sex_xx, sex_xy, sex_yx, sex_yy, sxx_xx, sxx_xy, sxx_yy]
    carry = (px, py, dist, done, steps, ret, discount, reward_sum, path_length, *stats)
    sums_out = (tuple(cs), torch.stack(rows)) if sums is not None else None
    return carry, first_a, paths, sums_out


RESULTS = tuple(i for i, name in enumerate(CARRY) if name not in ("dist", "done", "discount"))
"""The carry's entries that are results of a trial (what a compacted batch writes back)."""

COMPACT_AT = 0.5
"""A block whose batch is at most this fraction live first gathers the live trials (measured at
65 536 trials in float32: 0.5 ran 2.74e7 trial-steps/s, 0.75 2.41e7, 0.9 2.55e7)."""

COMPACT_MIN = 4096
"""Batches smaller than this are not compacted: the gather's fixed cost of some 40 calls would
outweigh the masked work (at 16 trials it cost a third of the compiled engine's rate)."""


_COMPILED: Callable[..., Any] | None = None
_COMPILE_FAILED = False


def _compiled_block() -> Callable[..., Any]:
    """``torch.compile(steps_block)``, built once per process (graphs are cached per shape)."""
    global _COMPILED
    if _COMPILED is None:
        import torch._dynamo.config as dynamo_config

        # Each (shape, dtype, block length, record) is one graph; a benchmark sweep needs more than 8.
        key = "recompile_limit" if hasattr(dynamo_config, "recompile_limit") else "cache_size_limit"
        setattr(dynamo_config, key, max(getattr(dynamo_config, key), 64))
        # A block of K steps is some 60 K nodes; inductor's default cap of 64 nodes per fused
        # kernel splits it into several loops that store and reload the carry (about 2.5x slower).
        # Static for the full batch; the compacted batches (a new size every few blocks) share
        # one graph with a dynamic trial count, compiled when the second size is seen.
        _COMPILED = torch.compile(steps_block, dynamic=None, options={"max_fusion_size": 4096})
    return _COMPILED


def run_block(compiled: bool, *args: Any) -> tuple[tuple[Tensor, ...], tuple[Tensor, Tensor], Tensor, Any]:
    """One block, compiled when asked and possible; a failed compile falls back to eager, once."""
    global _COMPILE_FAILED
    if compiled and not _COMPILE_FAILED:
        try:
            return _compiled_block()(*args)
        except Exception as err:  # no C++ compiler, unsupported platform, ...
            _COMPILE_FAILED = True
            log.warning("torch.compile failed (%s: %s); running eager instead", type(err).__name__, err)
    return steps_block(*args)


def step_constants(task: ReachTask, human: Human, gamma: float) -> tuple[float, ...]:
    """The scalars of a step (:func:`steps_block`, the native kernel): v_max, dt, lo, hi,
    target_radius, gamma; ``v_max`` is the human's own speed, as ``IdealHuman.forward`` uses it."""
    p = task.params
    return (float(human.v_max), p.dt, p.object_radius, p.screen - p.object_radius, p.target_radius, gamma)


def fused_rollout(
    task: ReachTask,
    human: Human,
    policy: RotationPolicy,
    N: int,
    gamma: float,
    generator: torch.Generator,
    *,
    check_every: int = 8,
    record: int = 0,
    compiled: bool = False,
    step_sums: bool = False,
) -> Rollout:
    """:func:`~torchcoadapt.engines.generic.generic_rollout` for the ideal human and the rotation policy.

    Same trials (the same draws from ``generator``), same ``Rollout``. The trials run as one flat
    batch of ``P x N``; once at most half of the batch is live at a block's start, the live trials
    are gathered into a smaller batch (their original indices kept) and the ended ones' sums
    written back to the full-size results, so ended trials stop costing simulation. With
    ``step_sums`` (G(PO)MDP) the batch stays whole, since each step sums over every trial.
    """
    P = policy.population
    B = P * N
    record = min(record, N)  # learner 0's trials are the flat batch's first N
    state = task.reset(P, N, generator)
    human.begin(N, generator)
    pos0, target = state.pos, state.target  # (P, N, 2)
    dtype, device = pos0.dtype, pos0.device
    seeds = tuple(trial_seeds(generator, (B,), device).unbind(0))  # (B,) each: as the generic loop draws them
    # M0 (P, 1, 2, 2) the actions' mean matrix; the scores' (and the step sums') coefficients (P, D, 4)
    M0, coefficients = mean_and_coefficients(policy)
    p = task.params
    scalars = (*step_constants(task, human, gamma), p.max_steps)
    # Per-trial copies of M0's entries, flat (B,): with every operand of one shape the compiled
    # block is one loop, and they are gathered with the trials when the batch is compacted.
    m0 = [c.contiguous() for c in M0.expand(P, N, 2, 2).reshape(B, 4).unbind(-1)]
    twist, sigma = task.twist, policy.get_buffer("sigma").to(dtype)
    zeros = torch.zeros(B, dtype=dtype, device=device)
    # Contiguous components: strided operands would keep the compiled loop from vectorising.
    tx, ty = (c.contiguous() for c in target.reshape(B, 2).unbind(-1))  # (B,) each
    dist0 = torch.linalg.vector_norm(target - pos0, dim=-1).reshape(B)  # (B,) |d_0|
    carry: tuple[Tensor, ...] = (
        *(c.contiguous() for c in pos0.reshape(B, 2).unbind(-1)),
        dist0,
        state.done.reshape(B),
        state.steps.reshape(B),
        zeros.clone(),
        torch.ones((), dtype=dtype, device=device),
        *(zeros.clone() for _ in range(11)),
    )  # fmt: skip: distinct tensors, else the first block compiles a graph of its own for the aliases
    assert len(carry) == len(CARRY)
    first_action = torch.zeros(B, 2, dtype=dtype, device=device)  # (B, 2)
    paths = [pos0[0, :record].clone()] if record else []
    D = parameter_size(policy)
    coef = (
        tuple(
            c.contiguous()
            for c in coefficients.to(dtype)
            .reshape(P, 1, 4 * D)
            .expand(P, N, 4 * D)
            .reshape(B, 4 * D)
            .unbind(-1)
        )
        if step_sums
        else ()
    )
    cs: tuple[Tensor, ...] = tuple(zeros.clone() for _ in range(D)) if step_sums else ()
    rows: list[Tensor] = []  # per block: (K, P, 1 + 4 D)
    index: Tensor | None = None  # (n,) original flat index of each trial of a compacted batch
    full = list(carry)  # the full-size results, written where the batch is compacted
    t = 0
    while t < p.max_steps:
        live = ~carry[3]  # (n,) the trials live at the block's start
        n_live = int(live.sum())  # the one host sync per block
        if n_live == 0:
            break
        n = live.shape[0]
        if (
            not record and not step_sums and n >= COMPACT_MIN and n_live <= COMPACT_AT * n and n_live > 1
        ):  # (1 compiles apart)
            # Compact: write the ended trials' results back, keep the live ones in their order.
            keep, ended = live.nonzero().squeeze(1), (~live).nonzero().squeeze(1)
            at = ended if index is None else index[ended]
            for i in RESULTS:
                full[i].index_copy_(0, at, carry[i][ended])
            carry = tuple(c[keep] if c.dim() else c for c in carry)  # the discount is a scalar
            tx, ty, m0, seeds = tx[keep], ty[keep], [m[keep] for m in m0], tuple(s[keep] for s in seeds)
            index = keep if index is None else index[keep]
            live, n = live[keep], n_live
        K = min(check_every, p.max_steps - t)
        params = (twist, tuple(m0), sigma, scalars)
        sums = (coef, cs, P) if step_sums else None
        carry, first_a, block_paths, block_sums = run_block(
            compiled, params, tx, ty, seeds, step_words_of(t, K, device), carry, record, sums
        )
        if block_sums is not None:
            cs = block_sums[0]
            rows.append(block_sums[1])
        if t == 0:
            a0 = torch.stack(first_a, -1)  # (n, 2)
            if index is None:
                first_action = a0
            else:
                first_action.index_copy_(0, index, a0)
        if record:
            paths.extend(block_paths.unbind(0))
        t += K
    if index is None:
        full = list(carry)
    else:
        for i in RESULTS:
            full[i].index_copy_(0, index, carry[i])
    c = {name: v.reshape(P, N) if v.dim() else v for name, v in zip(CARRY, full, strict=True)}
    pos = torch.stack([c["px"], c["py"]], -1)  # (P, N, 2)
    steps, path_length = c["steps"], c["path_length"]
    sex = torch.stack([c["sex_xx"], c["sex_xy"], c["sex_yx"], c["sex_yy"]], -1).reshape(P, N, 2, 2)
    psi = coefficient_scores(coefficients, sex)  # (P, N, D): from GaussianStats' sum e x^T
    step_table = None
    if step_sums:
        T = p.max_steps
        step_table = torch.zeros(P, T, 1 + 4 * D, dtype=dtype, device=device)  # (P, T, 1 + 4 D)
        done_rows = torch.cat(rows) if rows else step_table[0, :0]
        step_table[:, : done_rows.shape[0]] = done_rows.movedim(0, 1)
        # After the last block every trial has ended: rho = 0, and each c keeps its last value.
        last = torch.stack([*(c * c for c in cs), *cs], -1).reshape(P, N, 2 * D).sum(1)  # (P, 2 D)
        step_table[:, done_rows.shape[0] :, 1 + 2 * D :] = last[:, None]
    return assemble(
        psi=psi,
        ret=c["ret"],
        reward_sum=c["reward_sum"],
        steps=steps,
        start=pos0,
        target=target,
        end_distance=torch.linalg.vector_norm(target - pos, dim=-1),
        first_action=first_action.reshape(P, N, 2),
        path_length=path_length,
        target_radius=p.target_radius,
        engine="compiled" if compiled else "eager",
        step_sums=None if step_table is None else StepSums.from_table(step_table, N),
        paths=torch.stack(paths) if record else None,
        path_targets=target[0, :record].clone() if record else None,
    )
