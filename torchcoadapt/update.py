"""One update's gradient estimate: the configured estimator on a fixed number of trials, or
chunks of trials until the estimate converged (Table 1's "repeat ... until"; :func:`until_converged`).

:class:`GradientEstimator` dispatches on ``estimator.name``: ``reinforce`` and ``enac`` use the
per-trial sums of the rollout, ``gpomdp`` its per-step information through a step hook.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from torchcoadapt.config import EstimatorConfig
from torchcoadapt.estimators import Estimate, GpomdpAccumulator, enac, reinforce, until_converged
from torchcoadapt.humans import Human
from torchcoadapt.policy import RotationPolicy
from torchcoadapt.rollout import Rollout, StepHook, rollout
from torchcoadapt.task import ReachTask


class GradientEstimator:
    """The configured estimate of one rollout: call :meth:`step_hooks` before it, then ``self(batch)``."""

    def __init__(self, cfg: EstimatorConfig) -> None:
        self.cfg = cfg
        self._acc: GpomdpAccumulator | None = None

    def step_hooks(self) -> list[StepHook]:
        """Fresh per-step accumulators for the next rollout (none for the per-trial estimators)."""
        if self.cfg.name == "gpomdp":
            self._acc = GpomdpAccumulator(self.cfg.gamma, self.cfg.baseline)
            return [self._acc]
        return []

    def __call__(self, batch: Rollout) -> Estimate:
        name, kind = self.cfg.name, self.cfg.baseline
        if name == "reinforce":
            return reinforce(batch.psi, batch.ret, kind)
        if name == "enac":
            return enac(batch.psi, batch.ret, kind)
        if name == "gpomdp":
            if self._acc is None:
                raise RuntimeError("estimator=gpomdp needs rollout(step_hooks=estimator.step_hooks())")
            est, self._acc = self._acc.estimate(), None
            return est
        raise ValueError(f"unknown estimator {name!r}")


@dataclass
class Update:
    """What one update's trials gave."""

    batch: Rollout  # the first (or only) chunk of trials, for logging and the human's learning
    est: Estimate  # (P, D) the gradient estimate
    trials: Tensor  # (P,) trials the estimate used per learner
    trial_steps: int  # live trial-steps simulated, all chunks


def estimate_update(
    task: ReachTask,
    human: Human,
    policy: RotationPolicy,
    estimator: GradientEstimator,
    N: int,
    generator: torch.Generator,
    *,
    check_every: int = 8,
    record: int = 0,
    engine: str = "eager",
) -> Update:
    """Run the trials of one update and estimate ``g``: ``N`` trials, or with
    ``estimator.cfg.until_converged`` chunks of ``N`` until the standard error is ``<= tol``
    or ``max_trials`` (per learner). ``engine`` is :func:`~torchcoadapt.rollout.rollout`'s."""
    cfg = estimator.cfg
    chunks: list[Rollout] = []

    def draw() -> Estimate:
        batch = rollout(
            task,
            human,
            policy,
            N,
            cfg.gamma,
            generator,
            check_every=check_every,
            record=record if not chunks else 0,
            step_hooks=estimator.step_hooks(),
            engine=engine,
        )
        chunks.append(batch)
        return estimator(batch)

    if cfg.until_converged:
        est, trials = until_converged(draw, N, cfg.tol, cfg.max_trials)
    else:
        est = draw()
        trials = torch.full((policy.population,), N, dtype=torch.int64, device=est.grad.device)
    return Update(batch=chunks[0], est=est, trials=trials, trial_steps=sum(b.trial_steps for b in chunks))
