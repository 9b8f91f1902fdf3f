"""Run ``N`` trials for each of ``P`` learners at once and gather what the estimators need.

One step for all ``P x N`` trials::

    u_t = human(pos_t, target_t)             intended command          (P, N, 2)
    x_t = R(gamma_bias) u_t                  the twisted joystick      (P, N, 2)
    a_t ~ N(R(theta) x_t, Sigma)             the machine's action      (P, N, 2)
    psi += grad_theta log pi(a_t | x_t)      autograd, one backward    (P, N, D)
    R   += gamma^t r_t                       discounted return         (P, N)

Nothing of size ``T`` is kept, so memory grows with ``P x N``, not with the trial length.
Termination is checked on the host only every ``check_every`` steps; steps of ended trials are
masked out of every sum. The policy's noise is counter-based (:mod:`torchcoadapt.noise`): two
seed words per trial drawn once per update, ``eps_t`` a function of a trial's seeds and ``t``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import torch
from torch import Tensor

from torchcoadapt.humans import Human, Observation, Outcome
from torchcoadapt.noise import gaussian_pairs, trial_seeds
from torchcoadapt.policy import RotationPolicy
from torchcoadapt.scores import parameter_size, per_trial_scores
from torchcoadapt.task import ReachTask


class StepHook(Protocol):
    def __call__(self, t: int, score: Tensor, r: Tensor, live: Tensor) -> None: ...


@dataclass
class Rollout:
    """The trials of one update."""

    psi: Tensor  # (P, N, D) score sums
    ret: Tensor  # (P, N) discounted returns sum_t gamma^t r_t
    reward: Tensor  # (P, N) mean per-step reward r_t of each trial (0 for a trial of no step)
    steps: Tensor  # (P, N) steps taken
    success: Tensor  # (P, N) bool: ended inside the target
    first_error_rad: Tensor  # (P, N) first screen motion minus target direction
    path_efficiency: Tensor  # (P, N) shortest path to the target's rim / path travelled, in [0, 1]
    paths: Tensor | None = None  # (T + 1, K, 2) positions of learner 0's first K trials
    path_targets: Tensor | None = None  # (K, 2) their targets

    @property
    def trial_steps(self) -> int:
        """Live trial-steps simulated (steps of ended trials not counted)."""
        return int(self.steps.sum())

    def outcome(self) -> Outcome:
        return Outcome(ret=self.ret, steps=self.steps, first_error_rad=self.first_error_rad)


def signed_angle(v: Tensor, w: Tensor) -> Tensor:
    """The angle from ``w`` to ``v`` (..., 2), in (-pi, pi]."""
    cross = w[..., 0] * v[..., 1] - w[..., 1] * v[..., 0]
    dot = (w * v).sum(-1)
    return torch.atan2(cross, dot)


def rollout(
    task: ReachTask,
    human: Human,
    policy: RotationPolicy,
    N: int,
    gamma: float,
    generator: torch.Generator,
    *,
    check_every: int = 8,
    record: int = 0,
    step_hooks: Sequence[StepHook] = (),
    engine: str = "eager",
) -> Rollout:
    """Simulate ``N`` trials for each of the policy's ``P`` learners until all have ended.

    ``record=K`` keeps the paths of learner 0's first ``K`` trials; each of ``step_hooks`` is
    called after every step with ``(t, score_t (P, N, D), r_t (P, N), live_t (P, N))``, for
    estimators that need more than the sums (e.g. per-time-step baselines).

    ``engine`` (``train.engine``): ``eager`` or ``compiled`` run the same trials through
    :func:`torchcoadapt.fused.fused_rollout` when there are no step hooks and the human and policy
    allow it, ``native`` through :func:`torchcoadapt.native.native_rollout` (on the CPU, without
    recorded paths; else as ``compiled`` or ``eager``, see :func:`~torchcoadapt.native.native_or_fallback`);
    ``generic`` (and every other case) runs the loop below.
    """
    from torchcoadapt.fused import fusable, fused_rollout

    if engine != "generic" and not step_hooks and fusable(human, policy):
        if engine == "native":
            from torchcoadapt.native import native_or_fallback

            engine = native_or_fallback(task.twist.device, record)
            if engine == "native":
                from torchcoadapt.native import native_rollout

                return native_rollout(task, human, policy, N, gamma, generator)
        return fused_rollout(
            task, human, policy, N, gamma, generator, check_every=check_every, record=record,
            compiled=engine == "compiled",
        )  # fmt: skip
    P = policy.population
    state = task.reset(P, N, generator)
    human.begin(N, generator)
    dtype, device = state.pos.dtype, state.pos.device
    seeds = trial_seeds(generator, (P, N), device)  # (2, P, N): the policy's noise, eps_t = f(seeds, t)
    psi = torch.zeros(P, N, parameter_size(policy), dtype=dtype, device=device)  # (P, N, D)
    ret = torch.zeros(P, N, dtype=dtype, device=device)  # (P, N)
    reward_sum = torch.zeros(P, N, dtype=dtype, device=device)  # (P, N)
    first_error = torch.zeros(P, N, dtype=dtype, device=device)  # (P, N)
    path_length = torch.zeros(P, N, dtype=dtype, device=device)  # (P, N)
    # The shortest path ends on the target's rim: max(|d_0| - target_radius, 0).
    shortest = (
        torch.linalg.vector_norm(state.target - state.pos, dim=-1) - task.params.target_radius
    ).clamp_min(0)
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
            first_error = torch.where(live, signed_angle(a, state.target - state.pos), 0.0)
        prev = state.pos
        state, r = task.step(state, a)
        ret += discount * r
        reward_sum += r
        path_length += torch.linalg.vector_norm(state.pos - prev, dim=-1)
        for hook in step_hooks:
            hook(t, score, r, live)
        discount *= gamma
        if record:
            paths.append(state.pos[0, :record].clone())
    steps = state.steps
    return Rollout(
        psi=psi,
        ret=ret,
        reward=reward_sum / steps.clamp_min(1),  # a trial of no step has reward_sum 0
        steps=steps,
        success=task.reached(state.pos, state.target),
        first_error_rad=first_error,
        # 1 for a straight path to the rim; a trial with no distance to go counts as efficient.
        path_efficiency=torch.where(path_length > 0, shortest / path_length.clamp_min(1e-12), 1.0).clamp(
            0, 1
        ),
        paths=torch.stack(paths) if record else None,
        path_targets=state.target[0, :record].clone() if record else None,
    )
