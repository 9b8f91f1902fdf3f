"""Learning curves of a whole population, per learner, for the figures and the estimator study.

The training loop of :mod:`torchcoadapt.train` (the same
:func:`~torchcoadapt.learning.learning_step`) without its logs: every update's ``theta``,
gradient estimate, residual twist and trials used, kept for each of the ``P`` learners so that
means and bands over learners can be drawn.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from torchcoadapt.config.schema import Config
from torchcoadapt.learning import learning_step
from torchcoadapt.learning.factory import make_learners
from torchcoadapt.model.policy import machine_angle_deg
from torchcoadapt.run.threads import one_torch_thread


@dataclass
class Curves:
    """Per update ``u`` (row 0: before the first update, where it applies) and learner ``p``."""

    theta_deg: Tensor  # (U + 1, P) theta after u updates, degrees
    residual_deg: Tensor  # (U + 1, P) twist left: bias - human compensation + theta, degrees
    grad: Tensor  # (U, P) first element of the estimate used by update u
    trials: Tensor  # (U, P) trials update u used

    def stays_within(self, optimum_deg: float, tol_deg: float, min_stay: int = 1) -> Tensor:
        """Trials used until ``theta`` enters ``optimum +- tol`` for good (to the run's end), (P,).

        ``inf`` for a learner that is not inside for at least the last ``min_stay`` rows.
        """
        outside = (self.theta_deg - optimum_deg).abs() > tol_deg  # (U + 1, P)
        U1 = outside.shape[0]
        idx = torch.arange(U1)[:, None].expand_as(outside)  # (U + 1, P)
        last_out = torch.where(outside, idx, -1).max(0).values  # (P,) last update outside
        cum = torch.cat([torch.zeros_like(self.trials[:1]), self.trials.cumsum(0)])  # (U + 1, P)
        entered = (last_out + 1).clamp_max(U1 - 1)  # (P,)
        used = cum.gather(0, entered[None])[0].double()  # (P,)
        return torch.where(last_out < U1 - min_stay, used, torch.inf)


def learning_curves(cfg: Config) -> Curves:
    """Train ``cfg.train.population`` learners for ``cfg.train.updates`` updates; keep every curve."""
    with one_torch_thread():
        return _learning_curves(cfg)


def _learning_curves(cfg: Config) -> Curves:
    U = cfg.train.updates
    learners = make_learners(cfg)
    human, policy = learners.human, learners.policy
    bias = cfg.env.bias_deg

    def residual() -> tuple[Tensor, Tensor]:
        """theta and the twist left, degrees, (P,) each."""
        theta = machine_angle_deg(policy)  # (P,) theta (the linear machine: its nearest rotation)
        return theta, bias - human.compensation_deg.to(theta) + theta

    theta0, res0 = residual()
    thetas, residuals, grads, trials = [theta0.cpu()], [res0.cpu()], [], []
    for _ in range(U):
        upd = learning_step(learners)
        assert upd is not None  # simulated trials always complete the update
        theta, res = residual()
        thetas.append(theta.cpu())
        residuals.append(res.cpu())
        grads.append(upd.est.grad[:, 0].detach().cpu())
        trials.append(upd.trials.cpu())
    return Curves(
        theta_deg=torch.stack(thetas),
        residual_deg=torch.stack(residuals),
        grad=torch.stack(grads),
        trials=torch.stack(trials),
    )
