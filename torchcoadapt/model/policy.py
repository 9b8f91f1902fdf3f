"""The machine's Gaussian rotation policy (paper, section V) and the paper's closed-form score.

``a ~ N(mu, Sigma)``, ``mu = R(theta) x``, ``R(theta) = [[cos theta, sin theta], [-sin theta, cos theta]]``,
``Sigma = diag(sigma1^2, sigma2^2)``.

``log pi = -log(2 pi sigma1 sigma2) - 1/2 (a - mu)^T Sigma^-1 (a - mu)``

(The paper writes ``- log(-1/2 (a - mu)^T ...)`` for the second term and a leading minus on
``grad log pi``; both are slips. Its final expanded formula, :func:`paper_score`, is correct.)

``R(theta)`` rotates by ``-theta``, so the twist ``gamma_bias`` is undone at ``theta* = -gamma_bias``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn
from torch.distributions import Independent, Normal

from torchcoadapt.model.task import rotation_matrix


def _pad_right(p: Tensor, dims: int) -> Tensor:
    """View a per-learner (P,) or per-trial (P, N) parameter with trailing singleton dims."""
    return p.reshape(p.shape + (1,) * (dims - p.dim()))


class RotationPolicy(nn.Module):
    """``pi_theta(a | x) = N(R(theta) x, diag(sigma^2))`` with one ``theta`` per learner.

    ``RotationPolicy(theta0_deg=0.0, sigma=(0.1, 0.1))`` is one learner; ``population=P`` gives
    ``P`` independent learners, ``theta`` of shape (P,).
    """

    sigma: Tensor

    def __init__(
        self, theta0_deg: float = 0.0, sigma: Sequence[float] = (0.1, 0.1), population: int = 1
    ) -> None:
        super().__init__()
        if len(sigma) != 2 or min(sigma) <= 0:
            raise ValueError(f"sigma must be two positive numbers, got {list(sigma)}")
        self.theta = nn.Parameter(torch.full((population,), math.radians(theta0_deg), dtype=torch.float64))
        self.register_buffer("sigma", torch.tensor(list(sigma), dtype=torch.float64))  # (2,)

    @property
    def population(self) -> int:
        return self.theta.shape[0]

    def matrix_entries(self, params: dict[str, Tensor]) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The mean's matrix ``M(theta) = R(theta)`` by its entries ``(m11, m12, m21, m22) =
        (cos, sin, -sin, cos)``, each shaped as theta, for parameters ``params``."""
        c, s = torch.cos(params["theta"]), torch.sin(params["theta"])
        return c, s, -s, c

    def mean(self, x: Tensor, theta: Tensor | None = None) -> Tensor:
        """``mu = R(theta) x`` for joystick velocities ``x`` (P, N, 2)."""
        theta = self.theta if theta is None else theta
        R = rotation_matrix(_pad_right(theta, x.dim() - 1))  # (P, N or 1, 2, 2)
        return (R @ x[..., None])[..., 0]  # (P, N, 2)

    def forward(self, x: Tensor, theta: Tensor | None = None) -> Independent:
        """The action distribution for ``x`` (P, N, 2); ``log_prob`` sums over the two axes.

        ``theta`` overrides the parameter, e.g. with a per-trial copy (P, N) for scores.
        """
        return Independent(Normal(self.mean(x, theta), self.sigma), 1)

    def sample(self, x: Tensor, eps: Tensor) -> Tensor:
        """``a = mu + sigma * eps`` for standard normal noise ``eps`` (P, N, 2), no gradient.

        Rollouts pass :func:`torchcoadapt.model.noise.gaussian_pairs` of the trials' seeds, which
        every engine computes alike; :func:`standard_normal` draws it from a generator.
        """
        with torch.no_grad():
            return self.mean(x) + self.sigma * eps.to(x.dtype)

    def log_prob(self, a: Tensor, x: Tensor, theta: Tensor | None = None) -> Tensor:
        """``log pi_theta(a | x)`` (P, N)."""
        return self(x, theta).log_prob(a)


def standard_normal(shape: tuple[int, ...], generator: torch.Generator, like: Tensor) -> Tensor:
    """``eps ~ N(0, I)`` of ``shape`` (..., 2) from ``generator``, drawn in float32 as (2, ...), x then y.

    For one trial at a time (a person in the loop), where no kernel needs counter-based noise.
    """
    eps = torch.randn(2, *shape[:-1], generator=generator, device=like.device, dtype=torch.float32)
    return eps.movedim(0, -1).to(like.dtype)


def paper_score(a: Tensor, x: Tensor, theta: Tensor, sigma: Tensor | Sequence[float]) -> Tensor:
    """The paper's closed form of ``d log pi / d theta`` (its last equation of section V)::

        (a1 - cos(t) vxj - sin(t) vyj) (-sin(t) vxj + cos(t) vyj) / sigma1^2
      + (a2 + sin(t) vxj - cos(t) vyj) (-cos(t) vxj - sin(t) vyj) / sigma2^2

    ``a``, ``x``: (..., 2); ``theta``: broadcastable to (...). The reference for the autograd score.
    """
    sigma = torch.as_tensor(sigma, dtype=a.dtype, device=a.device)
    c, s = torch.cos(theta), torch.sin(theta)
    vx, vy = x[..., 0], x[..., 1]
    return (a[..., 0] - c * vx - s * vy) * (-s * vx + c * vy) / sigma[0] ** 2 + (
        a[..., 1] + s * vx - c * vy
    ) * (-c * vx - s * vy) / sigma[1] ** 2
