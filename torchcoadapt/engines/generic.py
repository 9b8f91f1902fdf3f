"""The generic engine: ``N`` trials for each of ``P`` learners at once, one step at a time, with
per-step autograd scores, for any human and any policy.

One step for all ``P x N`` trials::

    u_t = human(pos_t, target_t)             intended command          (P, N, 2)
    x_t = D u_t                              the twisted joystick      (P, N, 2)
    a_t ~ N(M(theta) x_t, Sigma)             the machine's action      (P, N, 2)
    psi += grad_theta log pi(a_t | x_t)      autograd, one backward    (P, N, D)
    R   += gamma^t r_t                       discounted return         (P, N)

Nothing of size ``T`` is kept per trial, so memory grows with ``P x N``; with ``step_sums`` the
per-step sums over trials that G(PO)MDP needs (:class:`~torchcoadapt.model.estimators.StepSums`,
``P x T``) are kept too. Termination is checked on the host only every ``check_every`` steps;
steps of ended trials are masked out of every sum. The policy's noise is counter-based
(:mod:`torchcoadapt.model.noise`): two seed words per trial drawn once per update, ``eps_t`` a
function of a trial's seeds and ``t``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import torch
from torch import Tensor, nn

from torchcoadapt.engines.result import Rollout, assemble
from torchcoadapt.model.estimators import StepSums
from torchcoadapt.model.humans import Human, Observation
from torchcoadapt.model.noise import gaussian_pairs, trial_seeds
from torchcoadapt.model.scores import parameter_size, per_trial_scores
from torchcoadapt.model.task import ReachTask


class StepHook(Protocol):
    def __call__(self, t: int, score: Tensor, r: Tensor, live: Tensor) -> None: ...


def generic_rollout(
    task: ReachTask,
    human: Human,
    policy: nn.Module,
    N: int,
    gamma: float,
    generator: torch.Generator,
    *,
    check_every: int = 8,
    record: int = 0,
    step_hooks: Sequence[StepHook] = (),
    step_sums: bool = False,
) -> Rollout:
    """Simulate ``N`` trials for each of the policy's ``P`` learners until all have ended.

    ``record=K`` keeps the paths of learner 0's first ``K`` trials; ``step_sums`` accumulates
    G(PO)MDP's per-step sums; each of ``step_hooks`` is called after every step with
    ``(t, score_t (P, N, D), r_t (P, N), live_t (P, N))``, for research code that needs more.
    """
    P = policy.population
    state = task.reset(P, N, generator)
    start, target = state.pos, state.target  # (P, N, 2)
    human.begin(N, generator)
    dtype, device = state.pos.dtype, state.pos.device
    seeds = trial_seeds(generator, (P, N), device)  # (2, P, N): the policy's noise, eps_t = f(seeds, t)
    D = parameter_size(policy)
    psi = torch.zeros(P, N, D, dtype=dtype, device=device)  # (P, N, D)
    ret = torch.zeros(P, N, dtype=dtype, device=device)  # (P, N)
    reward_sum = torch.zeros(P, N, dtype=dtype, device=device)  # (P, N)
    first_action = torch.zeros(P, N, 2, dtype=dtype, device=device)  # (P, N, 2)
    path_length = torch.zeros(P, N, dtype=dtype, device=device)  # (P, N)
    rows: list[Tensor] = []  # per step: (P, 1 + 4 D) sums over trials of rho, c rho, c^2 rho, c^2, c
    paths = [state.pos[0, :record].clone()] if record else []
    discount = 1.0
    for t in range(task.params.max_steps):
        if t % check_every == 0 and bool(state.done.all()):
            break
        live = ~state.done  # (P, N)
        u = human(Observation(pos=state.pos, target=state.target, live=live), generator)  # (P, N, 2)
        x = task.joystick(u)  # (P, N, 2)
        a = policy.sample(x, gaussian_pairs(seeds, t, dtype))  # (P, N, 2)
        score = per_trial_scores(policy, x, a) * live[..., None]  # (P, N, D)
        psi += score
        if t == 0:
            first_action = task.shown(state, a)  # the first screen motion (straight on, if clamped)
        prev = state.pos
        state, r = task.step(state, a)  # r = 0 for ended trials
        ret += discount * r
        reward_sum += r
        path_length += torch.linalg.vector_norm(state.pos - prev, dim=-1)
        if step_sums:  # psi is the cumulated score c_t; an ended trial keeps its last one
            rho = (discount * r)[..., None]  # (P, N, 1) gamma^t r_t
            c2 = psi.square()  # (P, N, D)
            rows.append(torch.cat([rho, psi * rho, c2 * rho, c2, psi], -1).sum(1))  # (P, 1 + 4 D)
        for hook in step_hooks:
            hook(t, score, r, live)
        discount *= gamma
        if record:
            paths.append(state.pos[0, :record].clone())
    sums = None
    if step_sums:
        T = task.params.max_steps
        table = torch.zeros(P, T, 1 + 4 * D, dtype=dtype, device=device)  # (P, T, 1 + 4 D)
        if rows:
            table[:, : len(rows)] = torch.stack(rows, 1)
        # After the loop every trial has ended: rho = 0, and c keeps its last value.
        table[:, len(rows) :, 1 + 2 * D :] = torch.cat([psi.square(), psi], -1).sum(1)[:, None]
        sums = StepSums.from_table(table, N)
    return assemble(
        psi=psi,
        ret=ret,
        reward_sum=reward_sum,
        steps=state.steps,
        start=start,
        target=target,
        end_distance=torch.linalg.vector_norm(target - state.pos, dim=-1),
        first_action=first_action,
        path_length=path_length,
        target_radius=task.params.target_radius,
        engine="generic",
        step_sums=sums,
        paths=torch.stack(paths) if record else None,
        path_targets=target[0, :record].clone() if record else None,
    )
