"""The per-update metrics every app logs: one table of scalars from an update, and the schedule's
marks (the block, the clamp, the scheduled keys)."""

from __future__ import annotations

import torch
from torch import Tensor

from torchcoadapt.config.schedule import Schedule
from torchcoadapt.learning import Learners, Update
from torchcoadapt.model.distortion import direction_error_deg
from torchcoadapt.model.scores import mean_matrix

TRIAL_TAGS = ("task/return", "task/reward", "task/steps", "task/success", "task/path_efficiency")
"""The per-trial quantities logged as each learner's mean over its trials, in this order."""


def update_scalars(
    learners: Learners, upd: Update, theta_deg: Tensor, human_deg: Tensor, bias_deg: float
) -> dict[str, float]:
    """The TensorBoard scalars of one update: each tag's mean over learners, and ``<tag>_std``.

    One (tags, P) table in float64 and one host sync for all of them: the machine's ``theta``
    (``machine/compensation_deg`` is its negation), the estimate's first element and its
    baseline, the human's compensation and what neither undoes (``task/residual_deg``), the
    per-trial means of :data:`TRIAL_TAGS`, the trials the estimate used, and
    ``task/direction_error_deg``: the mean absolute angle between intended and screen motion over
    evenly spread directions for the current human, distortion and machine
    (:func:`~torchcoadapt.model.distortion.direction_error_deg`; in a clamp block, of the mapping
    the clamp hides).
    """
    f64 = torch.float64
    batch, est, policy = upd.batch, upd.est, learners.policy
    weights = {name: p.detach() for name, p in policy.named_parameters()}
    M = mean_matrix(policy, weights, (learners.population, 1))[:, 0]  # (P, 2, 2)
    theta, human = theta_deg.to(f64), human_deg.to(f64)
    per_learner = torch.stack(  # (7, P), the rows of PER_LEARNER_TAGS
        [
            theta,
            est.grad[:, 0].detach(),
            est.baseline[:, 0].detach(),
            human,
            torch.rsub(human, bias_deg).add_(theta),  # bias - human + theta
            direction_error_deg(learners.task.twist, M, human),
            upd.trials,
        ]
    )
    per_trial = (batch.ret, batch.reward, batch.steps, batch.success, batch.path_efficiency)
    table = torch.cat([per_learner.to(f64), torch.stack(per_trial).to(f64).mean(2)])  # (tags, P)
    means = table.mean(1).tolist()
    stds = table.std(1).tolist() if table.shape[1] > 1 else [0.0] * len(means)
    values: dict[str, float] = {}
    for tag, m, sd in zip(SCALAR_TAGS, means, stds, strict=True):  # one host sync for all tags
        values[tag], values[f"{tag}_std"] = m, sd
    # -theta's mean and spread, exactly: a negation rounds nothing
    values["machine/compensation_deg"] = -values["machine/theta_deg"]
    values["machine/compensation_deg_std"] = values["machine/theta_deg_std"]
    return values


PER_LEARNER_TAGS = (
    "machine/theta_deg",
    "machine/grad",
    "machine/baseline",
    "human/compensation_deg",
    "task/residual_deg",
    "task/direction_error_deg",
    "machine/trials",
)
SCALAR_TAGS = (*PER_LEARNER_TAGS, *TRIAL_TAGS)
"""The rows of :func:`update_scalars`' table: per learner, then each learner's mean over its trials."""


def scheduled_keys(schedule: Schedule) -> list[str]:
    """The scalar keys of the task that some block sets or drifts (logged per update)."""
    keys = {"bias_deg"} | {b.drift.key for b in schedule.blocks if b.drift is not None}
    for key in ("mirror_deg", "shear"):
        if len({getattr(b.params, key) for b in schedule.blocks}) > 1:
            keys.add(key)
    return sorted(keys)


def schedule_scalars(schedule: Schedule, k: int) -> dict[str, float]:
    """The TensorBoard marks of update (or trial) ``k``: its block, whether it is clamped, and
    the scheduled keys' values."""
    params = schedule.params_at(k)
    values = {"schedule/block": float(schedule.block_at(k).index), "schedule/clamp": float(params.clamp)}
    values |= {f"schedule/{key}": float(getattr(params, key)) for key in scheduled_keys(schedule)}
    return values
