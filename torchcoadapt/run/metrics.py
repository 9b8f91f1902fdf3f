"""The per-update metrics every app logs: one table of scalars from an update, and the schedule's
marks (the block, the clamp, the scheduled keys); the circular statistics of angles.

Every metric of an update describes that update's trials as they were met: the machine before its
step, the human's compensation at each trial, each trial's task (:class:`~torchcoadapt.learning.
step.Met`). The state after the step is logged under its own names (``machine/theta_deg_after``,
``human/compensation_deg_after``): no trial met it.

Angles are summarised on the circle (:func:`circular_mean_deg`, :func:`circular_std_deg`, wrapped
to (-180, 180]): a learner that slipped a full turn is where it was, not 360 degrees away. The
histories keep the unwrapped values.
"""

from __future__ import annotations

import torch
from torch import Tensor

from torchcoadapt.config.schedule import Schedule
from torchcoadapt.learning import Learners, Update
from torchcoadapt.model.distortion import direction_error_deg, distortion_matrix
from torchcoadapt.model.scores import mean_matrix
from torchcoadapt.model.task import TaskParams


def wrap_deg(x: Tensor) -> Tensor:
    """Angles (degrees) wrapped to (-180, 180]."""
    return x - 360.0 * torch.ceil((x - 180.0) / 360.0)


def circular_mean_deg(x: Tensor, dim: int | None = None) -> Tensor:
    """The circular mean of angles ``x`` (degrees) over ``dim`` (all: None), in (-180, 180]:
    ``atan2(<sin x>, <cos x>)``; the plain mean, wrapped, where the angles are all equal."""
    r = torch.deg2rad(x.to(torch.float64))
    s, c = (
        (r.sin().mean() if dim is None else r.sin().mean(dim)),
        (r.cos().mean() if dim is None else r.cos().mean(dim)),
    )
    return wrap_deg(torch.rad2deg(torch.atan2(s, c)))


def circular_std_deg(x: Tensor, dim: int | None = None) -> Tensor:
    """The circular spread of angles ``x`` (degrees) over ``dim`` (all: None): ``sqrt(-2 ln R)``,
    ``R = |<exp(i x)>|`` the mean resultant length, times ``sqrt(n / (n - 1))`` so that for a small
    spread it is the sample SD (0 for one angle). It is 0 for angles a whole number of turns apart."""
    r = torch.deg2rad(x.to(torch.float64))
    n = r.numel() if dim is None else r.shape[dim]
    if n < 2:
        return torch.zeros(()) if dim is None else torch.zeros(r.sum(dim).shape, dtype=torch.float64)
    s, c = (
        (r.sin().mean() if dim is None else r.sin().mean(dim)),
        (r.cos().mean() if dim is None else r.cos().mean(dim)),
    )
    R = torch.hypot(s, c).clamp(min=1e-300, max=1.0)
    return torch.rad2deg(torch.sqrt(-2.0 * torch.log(R) * n / (n - 1)))


ANGLE_TAGS = (
    "machine/theta_deg",
    "human/compensation_deg",
    "task/residual_deg",
    "machine/theta_deg_after",
    "human/compensation_deg_after",
)
"""The tags whose population mean and spread are circular (:func:`circular_mean_deg`)."""

TRIAL_TAGS = ("task/return", "task/reward", "task/steps", "task/success", "task/path_efficiency")
"""The per-trial quantities logged as each learner's mean over its trials, in this order."""


def update_scalars(
    learners: Learners, upd: Update, theta_deg: Tensor, human_deg: Tensor, bias_deg: float
) -> dict[str, float]:
    """The TensorBoard scalars of one update: each tag's mean over learners, and ``<tag>_std``
    (circular for the angles of :data:`ANGLE_TAGS`).

    Every tag describes the update's trials as they were met (``upd.met``): the machine's
    ``theta`` before its step (``machine/compensation_deg`` is its negation), the estimate's first
    element and its baseline, the human's compensation over the trials (the hand's direction
    against the target's), what neither undoes of each trial's twist (``task/residual_deg``,
    ``bias - human + theta``), the per-trial means of :data:`TRIAL_TAGS`, the trials the estimate
    used, and ``task/direction_error_deg``: the mean absolute angle between intended and screen
    motion over evenly spread directions for each trial's human, distortion and machine
    (:func:`~torchcoadapt.model.distortion.direction_error_deg`). An error-clamp trial showed the
    screen going straight at the target: its direction error and residual are 0 (no twist was
    seen), and ``task/clamped`` is the share of such trials; the human's compensation is then what
    clamp studies measure, the hand's direction.

    ``theta_deg`` and ``human_deg`` (P,) are the states after the step, logged as
    ``machine/theta_deg_after`` and ``human/compensation_deg_after``; ``bias_deg`` is used only
    for an update that does not say what its trials met (``upd.met`` None: the states given then
    stand for the trials' and ``bias_deg`` for their twist, as before).
    """
    f64 = torch.float64
    batch, est, policy = upd.batch, upd.est, learners.policy
    theta_after, human_after = theta_deg.to(f64).cpu(), human_deg.to(f64).cpu()
    if upd.met is not None:
        theta, M = upd.met.theta_deg.to(f64).cpu(), upd.met.matrix.to(f64).cpu()
        per_trial_human = upd.met.human_deg.to(f64).cpu()  # (P, N)
        tasks = upd.met.tasks
    else:
        weights = {name: p.detach() for name, p in policy.named_parameters()}
        M = mean_matrix(policy, weights, (learners.population, 1))[:, 0].to(f64).cpu()  # (P, 2, 2)
        theta = theta_after
        per_trial_human = human_after[:, None]  # (P, 1)
        tasks = (TaskParams(**{**vars(learners.task.params), "bias_deg": bias_deg}),)
    residual, error, clamped = _trial_errors(tasks, theta, M, per_trial_human)  # (P,), (P,), share
    per_learner = torch.stack(  # the rows of PER_LEARNER_TAGS, (tags, P)
        [
            theta,
            est.grad[:, 0].detach().to(f64).cpu(),
            est.baseline[:, 0].detach().to(f64).cpu(),
            circular_mean_deg(per_trial_human, 1),
            residual,
            error,
            upd.trials.to(f64).cpu(),
            theta_after,
            human_after,
        ]
    )
    per_trial = (batch.ret, batch.reward, batch.steps, batch.success, batch.path_efficiency)
    table = torch.cat([per_learner, torch.stack(per_trial).to(f64).mean(2).cpu()])  # (tags, P)
    means, stds = (
        table.mean(1),
        table.std(1) if table.shape[1] > 1 else torch.zeros(table.shape[0], dtype=f64),
    )
    for i, tag in enumerate(SCALAR_TAGS):
        if tag in ANGLE_TAGS:
            means[i], stds[i] = circular_mean_deg(table[i]), circular_std_deg(table[i])
    values: dict[str, float] = {}
    for tag, m, sd in zip(SCALAR_TAGS, means.tolist(), stds.tolist(), strict=True):  # one host sync
        values[tag], values[f"{tag}_std"] = m, sd
    values["task/clamped"] = clamped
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
    "machine/theta_deg_after",
    "human/compensation_deg_after",
)
SCALAR_TAGS = (*PER_LEARNER_TAGS, *TRIAL_TAGS)
"""The rows of :func:`update_scalars`' table: per learner, then each learner's mean over its trials."""


def _trial_errors(
    tasks: tuple[TaskParams, ...], theta: Tensor, M: Tensor, human: Tensor
) -> tuple[Tensor, Tensor, float]:
    """Per learner (P,): the mean residual ``bias - human + theta`` (wrapped) and direction error
    over the trials of ``tasks`` (N,) with the human's compensation ``human`` (P, N) (or (P, 1): all
    trials alike), 0 for an error-clamp trial; and the share of clamped trials."""
    P, N = M.shape[0], len(tasks)
    human = human.expand(P, N)
    residual = torch.zeros(P, N, dtype=torch.float64)
    error = torch.zeros(P, N, dtype=torch.float64)
    k = 0
    while k < N:  # runs of equal tasks: one direction_error_deg call each
        j = k
        while j < N and tasks[j] == tasks[k]:
            j += 1
        p, n = tasks[k], j - k
        if not p.clamp:
            h = human[:, k:j]  # (P, n)
            residual[:, k:j] = wrap_deg(p.bias_deg - h + theta[:, None])
            D = distortion_matrix(p)
            Mn = M[:, None].expand(P, n, 2, 2).reshape(P * n, 2, 2)
            error[:, k:j] = direction_error_deg(D, Mn, h.reshape(P * n)).reshape(P, n)
        k = j
    clamped = sum(bool(t.clamp) for t in tasks) / N
    return circular_mean_deg(residual, 1), error.mean(1), clamped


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
