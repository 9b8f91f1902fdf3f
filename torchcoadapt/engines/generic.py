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

from torchcoadapt.engines.result import Rollout
from torchcoadapt.engines.step import TrialSums, take_step
from torchcoadapt.model.humans import Human, Observation
from torchcoadapt.model.noise import trial_seeds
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
    seeds = trial_seeds(generator, (P, N), state.pos.device)  # (2, P, N): eps_t = f(seeds, t)
    sums = TrialSums.zeros(policy, state, gamma, step_sums)  # psi (P, N, D), R (P, N), ...
    paths = [state.pos[0, :record].clone()] if record else []
    for t in range(task.params.max_steps):
        if t % check_every == 0 and bool(state.done.all()):
            break
        live = ~state.done  # (P, N)
        u = human(Observation(pos=state.pos, target=state.target, live=live), generator)  # (P, N, 2)
        step = take_step(task, policy, state, u, seeds, t)  # the step play takes too
        sums.add(step)
        state = step.state
        for hook in step_hooks:
            hook(t, step.score, step.r, live)
        if record:
            paths.append(state.pos[0, :record].clone())
    return sums.rollout(
        task,
        start,
        state,
        engine="generic",
        paths=torch.stack(paths) if record else None,
        path_targets=target[0, :record].clone() if record else None,
    )
