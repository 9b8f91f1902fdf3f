"""What a rollout gives: the :class:`Rollout` of one update's trials, and :func:`assemble`, the one
place where every engine (and a person's session in ``play``) turns per-trial sums into it."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from torchcoadapt.model.estimators import StepSums
from torchcoadapt.model.humans import Outcome
from torchcoadapt.model.task import TaskParams, signed_angle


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
    step_sums: StepSums | None = None  # per-step sums over the trials, for G(PO)MDP
    paths: Tensor | None = None  # (T + 1, K, 2) positions of learner 0's first K trials
    path_targets: Tensor | None = None  # (K, 2) their targets
    engine: str = "generic"  # the engine that simulated the trials
    fallback: str | None = None  # why that is not the engine asked for (None: it is)
    compensation_deg: Tensor | None = None  # (P, N) the human's compensation as each trial met it
    tasks: tuple[TaskParams, ...] = ()  # the task of each trial when they differ (empty: the task's own)

    @property
    def trial_steps(self) -> int:
        """Live trial-steps simulated (steps of ended trials not counted)."""
        return int(self.steps.sum())

    def outcome(self) -> Outcome:
        return Outcome(ret=self.ret, steps=self.steps, first_error_rad=self.first_error_rad)


def assemble(
    *,
    psi: Tensor,
    ret: Tensor,
    reward_sum: Tensor,
    steps: Tensor,
    start: Tensor,
    target: Tensor,
    end_distance: Tensor,
    first_action: Tensor,
    path_length: Tensor,
    target_radius: float,
    engine: str,
    step_sums: StepSums | None = None,
    paths: Tensor | None = None,
    path_targets: Tensor | None = None,
    start_distance: Tensor | None = None,
) -> Rollout:
    """The :class:`Rollout` of ``P x N`` trials from their sums.

    ``psi`` (P, N, D); ``ret``, ``reward_sum``, ``path_length`` (P, N): sums over a trial's steps;
    ``steps`` (P, N) int; ``start``, ``target`` (P, N, 2): where a trial began and its target;
    ``end_distance`` (P, N): ``|target - pos|`` at its end; ``first_action`` (P, N, 2): the
    machine's action at its first step (anything for a trial of no step); ``start_distance``
    (P, N): ``|target - start|``, where the engine has it already.
    """
    live = steps > 0  # a trial that began inside its target took no step and showed no error
    to_go = target - start  # (P, N, 2)
    if start_distance is None:
        start_distance = torch.linalg.vector_norm(to_go, dim=-1)
    shortest = (start_distance - target_radius).clamp_min(0)  # (P, N)
    return Rollout(
        psi=psi,
        ret=ret,
        reward=reward_sum / steps.clamp_min(1),  # a trial of no step has reward_sum 0
        steps=steps,
        success=end_distance <= target_radius,
        first_error_rad=torch.where(live, signed_angle(first_action, to_go), 0.0),
        # 1 for a straight path to the target's rim; a trial with no distance to go counts as efficient.
        path_efficiency=torch.where(path_length > 0, shortest / path_length.clamp_min(1e-12), 1.0).clamp(
            0, 1
        ),
        step_sums=step_sums,
        paths=paths,
        path_targets=path_targets,
        engine=engine,
    )


def concat(rollouts: list[Rollout]) -> Rollout:
    """Rollouts of the same learners side by side: ``N = sum N_i`` trials (their step sums add).

    What a person's session does with its trials, played one at a time, before an update.
    """
    first = rollouts[0]
    sums = [r.step_sums for r in rollouts]
    step_sums = None
    if all(x is not None for x in sums):
        step_sums = sums[0]
        for x in sums[1:]:
            step_sums = step_sums + x  # type: ignore[operator]

    def cat(name: str) -> Tensor:
        return torch.cat([getattr(r, name) for r in rollouts], dim=1)

    comps = [r.compensation_deg for r in rollouts]
    tasks = tuple(t for r in rollouts for t in r.tasks)

    return Rollout(
        psi=cat("psi"),
        ret=cat("ret"),
        reward=cat("reward"),
        steps=cat("steps"),
        success=cat("success"),
        first_error_rad=cat("first_error_rad"),
        path_efficiency=cat("path_efficiency"),
        step_sums=step_sums,
        engine=first.engine,
        compensation_deg=torch.cat(comps, 1) if all(c is not None for c in comps) else None,  # type: ignore[misc]
        tasks=tasks if len(tasks) == sum(r.psi.shape[1] for r in rollouts) else (),
    )
