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


class LinearPolicy(nn.Module):
    """``pi_M(a | x) = N(M x, diag(sigma^2))`` with a full 2 x 2 matrix ``M`` per learner (D = 4).

    The parameter ``M`` is (P, 2, 2), flattened in the order ``m11, m12, m21, m22`` wherever a
    score or a gradient is (P, D). It starts at ``m0`` (four numbers, row by row) or the identity.

    **Score (closed form).** ``log pi = -log(2 pi sigma1 sigma2) - 1/2 sum_i (a_i - (M x)_i)^2 / sigma_i^2``
    and ``d (M x)_i / d m_kj = [i = k] x_j``, so::

        d log pi / d m_ij = (a_i - (M x)_i) x_j / sigma_i^2,   i, j in {1, 2}

    i.e. ``grad_M log pi = Sigma^-1 (a - M x) x^T`` (:func:`linear_score`; the tests check autograd
    against it and with ``gradcheck``). A trial's score is that summed over its steps, so it is
    a function of the per-trial sums ``sum e x^T`` (:class:`~torchcoadapt.model.scores.GaussianStats`).

    **Gain.** The reward is the cosine between the motion and the target direction: it
    identifies the direction of ``M x``, not its length, and with a fixed ``sigma`` a longer
    ``M x`` makes the same noise a smaller angle, so the expected return grows with ``|M|`` and
    an unconstrained ``M`` grows without end. With ``gain=fixed`` (the default) every step is
    followed by :meth:`project`, ``M <- sqrt 2 M / |M|_F``: the mean of ``|M x|^2`` over the
    directions of ``x`` is ``|M|_F^2 / 2 |x|^2 = |x|^2``, so the machine passes on the
    joystick's speed on average, and the optimum is ``sqrt 2 D^-1 / |D^-1|_F``
    (:func:`~torchcoadapt.model.distortion.linear_optimum`; ``D^-1`` itself for a rotation or a
    mirror). ``gain=free`` leaves ``M`` unconstrained.
    """

    sigma: Tensor

    def __init__(
        self,
        m0: Sequence[float] | None = None,
        sigma: Sequence[float] = (0.1, 0.1),
        population: int = 1,
        gain: str = "fixed",
    ) -> None:
        super().__init__()
        if len(sigma) != 2 or min(sigma) <= 0:
            raise ValueError(f"sigma must be two positive numbers, got {list(sigma)}")
        start = [1.0, 0.0, 0.0, 1.0] if m0 is None else [float(m) for m in m0]
        if len(start) != 4:
            raise ValueError(f"m0 must be four numbers (m11, m12, m21, m22), got {start}")
        if gain not in ("fixed", "free"):
            raise ValueError(f"gain must be fixed or free, got {gain!r}")
        M = torch.tensor(start, dtype=torch.float64).reshape(1, 2, 2).repeat(population, 1, 1)  # (P, 2, 2)
        self.M = nn.Parameter(M)
        self.gain = gain
        self.register_buffer("sigma", torch.tensor(list(sigma), dtype=torch.float64))  # (2,)
        if gain == "fixed":
            self.project()

    @property
    def population(self) -> int:
        return self.M.shape[0]

    def matrix_entries(self, params: dict[str, Tensor]) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """``(m11, m12, m21, m22)`` of ``params["M"]`` (..., 2, 2), each of shape (...)."""
        M = params["M"]
        return M[..., 0, 0], M[..., 0, 1], M[..., 1, 0], M[..., 1, 1]

    def mean(self, x: Tensor, M: Tensor | None = None) -> Tensor:
        """``mu = M x`` for ``x`` (P, N, 2); ``M`` (P, 2, 2) or a per-trial copy (P, N, 2, 2)."""
        M = self.M if M is None else M
        if M.dim() == x.dim():  # (P, 2, 2): one matrix per learner
            M = M[:, None]
        return (M @ x[..., None])[..., 0]  # (P, N, 2)

    def forward(self, x: Tensor, M: Tensor | None = None) -> Independent:
        """The action distribution for ``x`` (P, N, 2); ``log_prob`` sums over the two axes."""
        return Independent(Normal(self.mean(x, M), self.sigma), 1)

    def sample(self, x: Tensor, eps: Tensor) -> Tensor:
        """``a = M x + sigma * eps`` for standard normal noise ``eps`` (P, N, 2), no gradient."""
        with torch.no_grad():
            return self.mean(x) + self.sigma * eps.to(x.dtype)

    def log_prob(self, a: Tensor, x: Tensor, M: Tensor | None = None) -> Tensor:
        """``log pi_M(a | x)`` (P, N)."""
        return self(x, M).log_prob(a)

    def project(self) -> None:
        """The gain rule after a step: ``M <- sqrt 2 M / |M|_F`` with ``gain=fixed``; nothing with ``free``.

        A zero matrix (it has no direction) is left as it is: its norm is floored, not divided by.
        """
        if self.gain != "fixed":
            return
        with torch.no_grad():
            norm = torch.linalg.matrix_norm(self.M).clamp_min(torch.finfo(self.M.dtype).tiny)  # (P,)
            self.M.mul_(math.sqrt(2.0) / norm[:, None, None])


def linear_score(a: Tensor, x: Tensor, M: Tensor, sigma: Tensor | Sequence[float]) -> Tensor:
    """The closed form ``d log pi / d m_ij = (a_i - (M x)_i) x_j / sigma_i^2`` (..., 4), in the
    order ``m11, m12, m21, m22``. ``a``, ``x``: (..., 2); ``M``: broadcastable to (..., 2, 2)."""
    sigma = torch.as_tensor(sigma, dtype=a.dtype, device=a.device)
    e = (a - (M @ x[..., None])[..., 0]) / sigma.square()  # (..., 2) Sigma^-1 (a - M x)
    return (e[..., :, None] * x[..., None, :]).flatten(-2)  # (..., 4)


def rotation_angle_deg(m11: Tensor, m12: Tensor, m21: Tensor, m22: Tensor) -> Tensor:
    """The ``theta`` (degrees) of the rotation ``R(theta)`` nearest to ``M`` (its polar factor's
    angle): ``atan2(m12 - m21, m11 + m22)``; ``theta`` itself for ``M = R(theta)``."""
    return torch.rad2deg(torch.atan2(m12 - m21, m11 + m22))


def machine_angle_deg(policy: nn.Module) -> Tensor:
    """The machine's rotation ``theta`` (P,), degrees: the rotation policy's own, the linear one's
    nearest rotation (:func:`rotation_angle_deg`)."""
    theta = getattr(policy, "theta", None)
    if isinstance(theta, Tensor):
        return torch.rad2deg(theta.detach())
    params = {name: p.detach() for name, p in policy.named_parameters()}
    return rotation_angle_deg(*policy.matrix_entries(params))  # type: ignore[operator]
