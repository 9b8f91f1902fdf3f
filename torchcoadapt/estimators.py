"""Policy-gradient estimators as plain functions of tensors.

Inputs per learner and trial ``k``: the score sum ``psi_k = sum_t grad_theta log pi(A_t | x_t)``
(P, N, D) and the discounted return ``R_k = sum_l gamma^l r_l`` (P, N). ``<.>`` is the mean over
the ``N`` trials of a learner.

Episodic REINFORCE with the per-element optimal baseline (the paper's Table 1, after Peters &
Schaal 2008, "Reinforcement learning of motor skills with policy gradients", eq. 11-12)::

    b_h = < psi_kh^2 R_k > / < psi_kh^2 >
    g_h = < psi_kh (R_k - b_h) >

With one trial, ``b_h = R_k`` and ``g = 0``: an update needs two or more trials.

After it, the rest of the family (docs/estimators.md): :func:`gpomdp_reference` and its
step-hook form :class:`GpomdpAccumulator` (G(PO)MDP with the time-indexed optimal baseline),
:func:`enac` (episodic natural actor-critic) and :func:`until_converged` (Table 1's stopping rule).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum

import torch
from torch import Tensor


class Baseline(str, Enum):
    """The baseline ``b`` subtracted from each return; compares equal to its name."""

    optimal = "optimal"
    mean = "mean"
    none = "none"


BASELINES: tuple[str, ...] = tuple(b.value for b in Baseline)


@dataclass
class Estimate:
    """A gradient estimate per learner."""

    grad: Tensor  # (P, D) g
    baseline: Tensor  # (P, D) b


def _check(psi: Tensor, ret: Tensor) -> None:
    if psi.dim() != 3 or ret.dim() != 2 or psi.shape[:2] != ret.shape:
        raise ValueError(
            f"expected psi (P, N, D) and ret (P, N), got {tuple(psi.shape)} and {tuple(ret.shape)}"
        )


def optimal_baseline(psi: Tensor, ret: Tensor) -> Tensor:
    """``b_h = <psi_kh^2 R_k> / <psi_kh^2>`` (P, D), the variance-minimising constant per element."""
    _check(psi, ret)
    w = psi.square()  # (P, N, D)
    num = (w * ret[..., None]).mean(1)  # (P, D)
    den = w.mean(1)  # (P, D)
    # den = 0 only when every trial's score is 0 (e.g. every trial began inside its target):
    # then g = 0 for any b, and b = 0 is reported instead of 0/0.
    return torch.where(den > 0, num / den.clamp_min(torch.finfo(den.dtype).tiny), 0.0)


def baseline(psi: Tensor, ret: Tensor, kind: Baseline | str) -> Tensor:
    """The baseline ``b`` (P, D) of the given kind: ``optimal``, ``mean`` (``<R_k>``) or ``none`` (0)."""
    _check(psi, ret)
    if kind == "optimal":
        return optimal_baseline(psi, ret)
    if kind == "mean":
        return ret.mean(1, keepdim=True).expand(-1, psi.shape[2])  # (P, D)
    if kind == "none":
        return torch.zeros(psi.shape[0], psi.shape[2], dtype=psi.dtype, device=psi.device)
    raise ValueError(f"unknown baseline {kind!r}; allowed: {', '.join(BASELINES)}")


def reinforce(psi: Tensor, ret: Tensor, kind: Baseline | str = "optimal") -> Estimate:
    """Episodic REINFORCE, ``g_h = <psi_kh (R_k - b_h)>`` (P, D), Table 1 of the paper."""
    b = baseline(psi, ret, kind)  # (P, D)
    g = (psi * (ret[..., None] - b[:, None, :])).mean(1)  # (P, D)
    return Estimate(grad=g, baseline=b)


# ---------------------------------------------------------------------------------------------
# The estimator family of Peters & Schaal (2008): G(PO)MDP and the episodic natural actor-critic.
# ---------------------------------------------------------------------------------------------


def _guarded_ratio(num: Tensor, den: Tensor) -> Tensor:
    # den = <c^2> = 0 only when every trial's (cumulated) score is 0: then the baselined term is 0
    # for any b, and b = 0 is reported instead of 0/0.
    return torch.where(den > 0, num / den.clamp_min(torch.finfo(den.dtype).tiny), 0.0)


def gpomdp_reference(
    score: Tensor, r: Tensor, gamma: float, kind: Baseline | str = "optimal", live: Tensor | None = None
) -> Estimate:
    """G(PO)MDP on full per-step tensors: ``score`` (P, N, T, D), ``r`` (P, N, T), ``live`` (P, N, T).

    Each discounted reward is weighted only by the scores up to its own step (Baxter & Bartlett
    2001; Peters & Schaal 2008, eq. 13-14, with the time-indexed per-element optimal baseline)::

        c_th = sum_{k<=t} grad_h log pi(A_k | x_k)              cumulated score
        b_th = < c_th^2 gamma^t r_t > / < c_th^2 >              (optimal; mean: < gamma^t r_t >; none: 0)
        g_h  = < sum_t c_th (gamma^t r_t - b_th) >

    Steps after a trial's end carry no score and no reward (``live`` masks them) but the trial
    still counts in every ``<.>``: the ended trial is an absorbing state of reward 0, so a
    constant ``b_th`` stays unbiased. The reported baseline is ``sum_t b_t`` (P, D), on the
    scale of a return. The reference form for :class:`GpomdpAccumulator`.
    """
    if score.dim() != 4 or r.shape != score.shape[:3]:
        raise ValueError(
            f"expected score (P, N, T, D) and r (P, N, T), got {tuple(score.shape)} and {tuple(r.shape)}"
        )
    if live is not None:
        score, r = score * live[..., None], r * live
    T = score.shape[2]
    c = score.cumsum(2)  # (P, N, T, D)
    disc = gamma ** torch.arange(T, dtype=r.dtype, device=r.device)  # (T,)
    rt = r * disc  # (P, N, T) gamma^t r_t
    if kind == "optimal":
        w = c.square()  # (P, N, T, D)
        b = _guarded_ratio((w * rt[..., None]).mean(1), w.mean(1))  # (P, T, D)
    elif kind == "mean":
        b = rt.mean(1)[..., None].expand(-1, -1, score.shape[3])  # (P, T, D)
    elif kind == "none":
        b = torch.zeros_like(c[:, 0])  # (P, T, D)
    else:
        raise ValueError(f"unknown baseline {kind!r}; allowed: {', '.join(BASELINES)}")
    g = (c * (rt[..., None] - b[:, None])).sum(2).mean(1)  # (P, D)
    return Estimate(grad=g, baseline=b.sum(1))


class GpomdpAccumulator:
    """G(PO)MDP accumulated step by step, as a rollout ``step_hook``: nothing of size ``T`` is kept.

    With ``C_th = <c_th gamma^t r_t>`` and ``E_th = <c_th>``, :func:`gpomdp_reference`'s
    estimate is ``g_h = sum_t (C_th - b_th E_th)``, and ``b_th`` needs only the trials of step
    ``t``: each step adds its term to ``g`` (P, D). Create one per rollout.
    """

    def __init__(self, gamma: float, kind: Baseline | str = "optimal") -> None:
        if kind not in BASELINES:
            raise ValueError(f"unknown baseline {kind!r}; allowed: {', '.join(BASELINES)}")
        self.gamma, self.kind = gamma, kind
        self.c: Tensor | None = None  # (P, N, D) cumulated score c_t
        self.g: Tensor | None = None  # (P, D)
        self.b_sum: Tensor | None = None  # (P, D) sum_t b_t

    def __call__(self, t: int, score: Tensor, r: Tensor, live: Tensor) -> None:
        """``score`` (P, N, D) and ``r`` (P, N) of step ``t``, both 0 where not ``live`` (P, N)."""
        if self.c is None:
            self.c = torch.zeros_like(score)
            self.g = torch.zeros_like(score[:, 0])
            self.b_sum = torch.zeros_like(score[:, 0])
        assert self.g is not None and self.b_sum is not None
        c = self.c = self.c + score * live[..., None]  # (P, N, D)
        rt = (self.gamma**t) * (r * live)  # (P, N) gamma^t r_t
        if self.kind == "optimal":
            w = c.square()  # (P, N, D)
            b = _guarded_ratio((w * rt[..., None]).mean(1), w.mean(1))  # (P, D)
        elif self.kind == "mean":
            b = rt.mean(1, keepdim=True).expand_as(self.g)  # (P, D)
        else:
            b = torch.zeros_like(self.g)  # (P, D)
        self.g += (c * rt[..., None]).mean(1) - b * c.mean(1)  # (P, D)
        self.b_sum += b

    def estimate(self) -> Estimate:
        if self.g is None or self.b_sum is None:
            raise RuntimeError("GpomdpAccumulator saw no step: pass it to rollout(step_hooks=...)")
        return Estimate(grad=self.g.clone(), baseline=self.b_sum.clone())


def enac(psi: Tensor, ret: Tensor, kind: Baseline | str = "optimal") -> Estimate:
    """Episodic natural actor-critic (Peters & Schaal 2008, "Natural actor-critic", Table 2).

    ``optimal``: the least-squares fit of each return by the compatible features and a constant,
    ``R_k ~ psi_k^T w + J``, i.e. the normal equations (``<.>`` the mean over trials)::

        [ <psi psi^T>  <psi> ] [w]   [ <psi R> ]
        [ <psi^T>       1    ] [J] = [ <R>     ]

    ``w`` (P, D) is the natural gradient ``F^-1 grad J`` and ``J`` (P,) the constant baseline
    term. ``mean`` and ``none`` fix ``J = <R>`` or ``0`` and take ``w = F^-1 <psi (R - J)>``,
    ``F = <psi psi^T>``. A singular system (e.g. all scores 0) is solved by the pseudo-inverse
    (minimum-norm ``w``), never by dividing by 0. The natural gradient is in other units than
    the vanilla one: its step size is ``F`` times smaller (see docs/estimators.md).
    """
    _check(psi, ret)
    P, N, D = psi.shape
    if kind == "optimal":
        phi = torch.cat([psi, torch.ones_like(psi[..., :1])], -1)  # (P, N, D + 1)
        A = phi.mT @ phi / N  # (P, D + 1, D + 1)
        y = (phi * ret[..., None]).mean(1)  # (P, D + 1)
        sol = (torch.linalg.pinv(A, hermitian=True) @ y[..., None])[..., 0]  # (P, D + 1)
        w, J = sol[:, :D], sol[:, D]  # (P, D), (P,)
    else:
        if kind == "mean":
            J = ret.mean(1)  # (P,)
        elif kind == "none":
            J = torch.zeros_like(ret[:, 0])  # (P,)
        else:
            raise ValueError(f"unknown baseline {kind!r}; allowed: {', '.join(BASELINES)}")
        F = psi.mT @ psi / N  # (P, D, D)
        v = (psi * (ret - J[:, None])[..., None]).mean(1)  # (P, D)
        w = (torch.linalg.pinv(F, hermitian=True) @ v[..., None])[..., 0]  # (P, D)
    return Estimate(grad=w, baseline=J[:, None].expand(P, D))


def enac_reference(psi: Tensor, ret: Tensor) -> Estimate:
    """eNAC by Peters & Schaal's Table 2, one learner at a time (a plain loop, for the tests).

    With sums over the ``M`` trials: ``F = sum psi psi^T``, ``g = sum psi R``, ``phi = sum psi``,
    ``rbar = sum R``, ``Q = M^-1 (1 + phi^T (M F - phi phi^T)^-1 phi)``,
    ``b = Q (rbar - phi^T F^-1 g)`` and ``w = F^-1 (g - phi b)``.
    """
    _check(psi, ret)
    P, M, D = psi.shape
    ws, bs = [], []
    for p in range(P):
        F = torch.zeros(D, D, dtype=psi.dtype)
        g = torch.zeros(D, dtype=psi.dtype)
        phi = torch.zeros(D, dtype=psi.dtype)
        rbar = torch.zeros((), dtype=psi.dtype)
        for k in range(M):
            F += torch.outer(psi[p, k], psi[p, k])
            g += psi[p, k] * ret[p, k]
            phi += psi[p, k]
            rbar += ret[p, k]
        Q = (1 + phi @ torch.linalg.solve(M * F - torch.outer(phi, phi), phi)) / M
        b = Q * (rbar - phi @ torch.linalg.solve(F, g))
        ws.append(torch.linalg.solve(F, g - phi * b))
        bs.append(b.expand(D))
    return Estimate(grad=torch.stack(ws), baseline=torch.stack(bs))


def standard_error(chunks: Tensor, count: Tensor) -> Tensor:
    """The standard error of the mean of the first ``count[p]`` chunk estimates (J, P, D) -> (P, D).

    ``se = sqrt( sum_j (g_j - gbar)^2 / ((n - 1) n) )``; infinite for fewer than two chunks.
    """
    J = chunks.shape[0]
    used = torch.arange(J, device=chunks.device)[:, None] < count[None]  # (J, P)
    n = count.to(chunks.dtype)[:, None]  # (P, 1)
    mean = (chunks * used[..., None]).sum(0) / n.clamp_min(1)  # (P, D)
    ss = ((chunks - mean).square() * used[..., None]).sum(0)  # (P, D)
    # n < 2 leaves the spread undefined: report an infinite error rather than dividing by 0.
    return torch.where(n >= 2, (ss / (n * (n - 1)).clamp_min(1)).sqrt(), torch.inf)


def until_converged(
    draw: Callable[[], Estimate], chunk: int, tol: float, max_trials: int
) -> tuple[Estimate, Tensor]:
    """Table 1's "repeat trials ... until the gradient estimate converged", per learner.

    ``draw()`` estimates ``g`` from a fresh chunk of ``chunk`` trials for every learner. Chunks
    are drawn until, for each learner, the standard error of the mean of its chunk estimates is
    ``<= tol`` in every element (:func:`standard_error`, so at least two chunks), or its next
    chunk would exceed ``max_trials``. A learner that has stopped keeps its estimate while the
    others go on (the chunks drawn for it afterwards are not used, nor counted).

    Returns the mean of each learner's used chunk estimates and the trials it used (P,).
    """
    max_chunks = max(max_trials // chunk, 1)
    grads: list[Tensor] = []  # each (P, D)
    bases: list[Tensor] = []  # each (P, D)
    count: Tensor | None = None  # (P,) chunks used
    active: Tensor | None = None  # (P,) bool
    while True:
        est = draw()
        grads.append(est.grad)
        bases.append(est.baseline)
        if count is None or active is None:
            count = torch.zeros(est.grad.shape[0], dtype=torch.int64, device=est.grad.device)
            active = torch.ones_like(count, dtype=torch.bool)
        count = count + active.to(torch.int64)
        se = standard_error(torch.stack(grads), count)  # (P, D)
        active = active & ~((se <= tol).all(-1) | (count >= max_chunks))
        if not bool(active.any()):
            break
    used = (torch.arange(len(grads), device=count.device)[:, None] < count[None])[..., None]  # (J, P, 1)
    n = count[:, None].to(est.grad.dtype)  # (P, 1)
    grad = (torch.stack(grads) * used).sum(0) / n  # (P, D)
    base = (torch.stack(bases) * used).sum(0) / n  # (P, D)
    return Estimate(grad=grad, baseline=base), count * chunk
