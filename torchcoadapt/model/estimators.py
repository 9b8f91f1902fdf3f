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
engine form :func:`gpomdp` on a batch's :class:`StepSums` (G(PO)MDP with the time-indexed optimal baseline),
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
    step: Tensor | None = None
    """(P, D) the direction the machine steps along, where it is not ``grad`` (eNAC: see :func:`enac`)."""

    @property
    def direction(self) -> Tensor:
        """What ``theta <- theta + lr * direction`` steps along: ``step``, else ``grad``."""
        return self.grad if self.step is None else self.step


def _check(psi: Tensor, ret: Tensor) -> None:
    if psi.dim() != 3 or ret.dim() != 2 or psi.shape[:2] != ret.shape:
        raise ValueError(
            f"expected psi (P, N, D) and ret (P, N), got {tuple(psi.shape)} and {tuple(ret.shape)}"
        )


def _guarded_ratio(num: Tensor, den: Tensor) -> Tensor:
    # den = <c^2> = 0 only when every trial's (cumulated) score is 0: then the baselined term is 0
    # for any b, and b = 0 is reported instead of 0/0.
    return torch.where(den > 0, num / den.clamp_min(torch.finfo(den.dtype).tiny), 0.0)


def baseline_kind(kind: Baseline | str) -> Baseline:
    """``kind`` as a :class:`Baseline`; an unknown one is a ``ValueError`` naming those allowed."""
    try:
        return Baseline(kind)
    except ValueError:
        raise ValueError(f"unknown baseline {kind!r}; allowed: {', '.join(BASELINES)}") from None


def _select_baseline(
    kind: Baseline | str, v: Tensor, wv: Tensor | None = None, w: Tensor | None = None
) -> Tensor:
    """The one dispatch of the baselines, on averages over trials (or sums, all alike):
    ``optimal`` ``<w v> / <w>`` (``w`` the squared scores), ``mean`` ``<v>``, ``none`` 0."""
    kind = baseline_kind(kind)
    if kind is Baseline.optimal:
        assert wv is not None and w is not None, "the optimal baseline needs <w v> and <w>"
        return _guarded_ratio(wv, w)
    return v if kind is Baseline.mean else torch.zeros_like(v)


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
    if baseline_kind(kind) is Baseline.optimal:
        return optimal_baseline(psi, ret)
    return _select_baseline(kind, ret.mean(1, keepdim=True).expand(-1, psi.shape[2]))  # (P, D)


def reinforce(psi: Tensor, ret: Tensor, kind: Baseline | str = "optimal") -> Estimate:
    """Episodic REINFORCE, ``g_h = <psi_kh (R_k - b_h)>`` (P, D), Table 1 of the paper."""
    b = baseline(psi, ret, kind)  # (P, D)
    g = (psi * (ret[..., None] - b[:, None, :])).mean(1)  # (P, D)
    return Estimate(grad=g, baseline=b)


# ---------------------------------------------------------------------------------------------
# The estimator family of Peters & Schaal (2008): G(PO)MDP and the episodic natural actor-critic.
# ---------------------------------------------------------------------------------------------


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
    scale of a return. The reference form for :func:`gpomdp`.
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
    w = c.square()  # (P, N, T, D)
    mean_rt = rt.mean(1)[..., None].expand(-1, -1, score.shape[3])  # (P, T, D)
    b = _select_baseline(kind, mean_rt, (w * rt[..., None]).mean(1), w.mean(1))  # (P, T, D)
    g = (c * (rt[..., None] - b[:, None])).sum(2).mean(1)  # (P, D)
    return Estimate(grad=g, baseline=b.sum(1))


@dataclass
class StepSums:
    """What G(PO)MDP needs of a batch, summed over its ``N`` trials per learner and step ``t``.

    With the cumulated score ``c_kth = sum_{k' <= t} grad_h log pi(A_k' | x_k')`` of trial ``k``
    (it keeps its last value after the trial ended) and ``rho_kt = gamma^t r_kt`` (0 after the
    end)::

        rho    = sum_k rho_kt             (P, T)
        c_rho  = sum_k c_kth rho_kt       (P, T, D)
        c2_rho = sum_k c_kth^2 rho_kt     (P, T, D)
        c2     = sum_k c_kth^2            (P, T, D)   every trial, ended ones too
        c      = sum_k c_kth              (P, T, D)   every trial, ended ones too

    Sums over disjoint sets of trials add (:meth:`__add__`), so the trials of a person, played one
    at a time, sum to the same as one batch. ``T`` is ``env.max_steps``.
    """

    rho: Tensor  # (P, T)
    c_rho: Tensor  # (P, T, D)
    c2_rho: Tensor  # (P, T, D)
    c2: Tensor  # (P, T, D)
    c: Tensor  # (P, T, D)
    n: int  # N, the trials summed

    def __add__(self, other: StepSums) -> StepSums:
        return StepSums(
            rho=self.rho + other.rho,
            c_rho=self.c_rho + other.c_rho,
            c2_rho=self.c2_rho + other.c2_rho,
            c2=self.c2 + other.c2,
            c=self.c + other.c,
            n=self.n + other.n,
        )

    @staticmethod
    def from_table(table: Tensor, n: int) -> StepSums:
        """The sums of a table (P, T, 1 + 4 D) whose columns are rho, c_rho, c2_rho, c2, c (views)."""
        D = (table.shape[-1] - 1) // 4
        return StepSums(
            rho=table[..., 0],
            c_rho=table[..., 1 : 1 + D],
            c2_rho=table[..., 1 + D : 1 + 2 * D],
            c2=table[..., 1 + 2 * D : 1 + 3 * D],
            c=table[..., 1 + 3 * D :],
            n=n,
        )

    @staticmethod
    def of(
        score: Tensor,
        r: Tensor,
        gamma: float,
        live: Tensor | None = None,
        T: int | None = None,
        discount: Tensor | None = None,
    ) -> StepSums:
        """The sums of full per-step tensors ``score`` (P, N, T', D), ``r`` (P, N, T'), ``live``
        (P, N, T'), padded with the ended trials' last values to ``T >= T'`` steps. ``discount``
        (P, N, T'): each step's factor on its reward (default ``gamma^t``; a step without a command
        has 0 and does not advance the discount, as in :class:`~torchcoadapt.engines.step.TrialSums`)."""
        if score.dim() != 4 or r.shape != score.shape[:3]:
            raise ValueError(
                f"expected score (P, N, T, D) and r (P, N, T), got {tuple(score.shape)} and {tuple(r.shape)}"
            )
        if live is not None:
            score, r = score * live[..., None], r * live
        P, N, T_in, D = score.shape
        T = T_in if T is None else T
        if T_in > T:
            raise ValueError(f"T={T} is shorter than the {T_in} steps given")
        c = score.cumsum(2)  # (P, N, T', D)
        if T_in < T:  # after the last step every trial holds its last cumulated score, and rho = 0
            c = torch.cat([c, c[:, :, -1:].expand(P, N, T - T_in, D)], 2)  # (P, N, T, D)
            r = torch.cat([r, r.new_zeros(P, N, T - T_in)], 2)  # (P, N, T)
        if discount is None:
            rho = r * gamma ** torch.arange(T, dtype=r.dtype, device=r.device)  # (P, N, T)
        else:
            rho = r * torch.cat([discount.to(r), r.new_zeros(P, N, T - T_in)], 2)  # (P, N, T)
        return StepSums(
            rho=rho.sum(1),
            c_rho=(c * rho[..., None]).sum(1),
            c2_rho=(c.square() * rho[..., None]).sum(1),
            c2=c.square().sum(1),
            c=c.sum(1),
            n=N,
        )


def gpomdp(sums: StepSums, kind: Baseline | str = "optimal") -> Estimate:
    """G(PO)MDP with the time-indexed per-element baseline from a batch's :class:`StepSums`.

    :func:`gpomdp_reference`'s estimate written in the sums (``<.> = sum / N``)::

        b_th = c2_rho_th / c2_th              (optimal; mean: rho_t / N; none: 0)
        g_h  = sum_t (c_rho_th - b_th c_th) / N

    Every engine accumulates the sums (nothing of size ``N x T`` is kept); the reported baseline
    is ``sum_t b_t`` (P, D), on the scale of a return.
    """
    N = sums.n
    b = _select_baseline(kind, (sums.rho / N)[..., None].expand_as(sums.c), sums.c2_rho, sums.c2)  # (P, T, D)
    g = (sums.c_rho - b * sums.c).sum(1) / N  # (P, D)
    return Estimate(grad=g, baseline=b.sum(1))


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
    the vanilla one, ``F`` times smaller, so the machine does not step along ``w`` itself but
    along the **normalised natural gradient**::

        step = (tr F / D) w

    the natural direction at the scale of the vanilla gradient (``tr F / D`` is the mean
    eigenvalue of the Fisher matrix), so ``optim.lr`` means for eNAC what it means for REINFORCE.
    For ``D = 1`` the direction is the vanilla one and only the baseline differs (the
    least-squares ``J``); for ``D > 1`` it is turned by ``F^-1`` (docs/estimators.md).
    """
    _check(psi, ret)
    P, N, D = psi.shape
    if baseline_kind(kind) is Baseline.optimal:
        phi = torch.cat([psi, torch.ones_like(psi[..., :1])], -1)  # (P, N, D + 1)
        A = phi.mT @ phi / N  # (P, D + 1, D + 1)
        y = (phi * ret[..., None]).mean(1)  # (P, D + 1)
        sol = (torch.linalg.pinv(A, hermitian=True) @ y[..., None])[..., 0]  # (P, D + 1)
        w, J = sol[:, :D], sol[:, D]  # (P, D), (P,)
    else:
        J = _select_baseline(kind, ret.mean(1))  # (P,): <R> or 0
        F = psi.mT @ psi / N  # (P, D, D)
        v = (psi * (ret - J[:, None])[..., None]).mean(1)  # (P, D)
        w = (torch.linalg.pinv(F, hermitian=True) @ v[..., None])[..., 0]  # (P, D)
    fisher_scale = (psi.square().sum(-1).mean(1) / D)[:, None]  # (P, 1) tr F / D, F = <psi psi^T>
    return Estimate(grad=w, baseline=J[:, None].expand(P, D), step=fisher_scale * w)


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


class UntilConverged:
    """Table 1's "repeat trials ... until the gradient estimate converged", one chunk at a time.

    Each :meth:`add` takes the estimate of a fresh chunk of ``chunk`` trials for every learner.
    A learner stops once the standard error of the mean of its chunk estimates is ``<= tol`` in
    every element (:func:`standard_error`, so at least two chunks), or when its next chunk would
    exceed ``max_trials``; a learner that has stopped keeps its estimate while the others go on
    (the chunks drawn for it afterwards are neither used nor counted). The same rule serves a
    simulation (which draws the next chunk at once) and a person (whose next chunk is played).
    """

    def __init__(self, chunk: int, tol: float, max_trials: int) -> None:
        self.chunk, self.tol = chunk, tol
        self.max_chunks = max(max_trials // chunk, 1)
        self.estimates: list[Estimate] = []  # one (P, D) estimate per chunk
        self.count: Tensor | None = None  # (P,) chunks used
        self.active: Tensor | None = None  # (P,) bool

    def add(self, est: Estimate) -> bool:
        """Take one chunk's estimate; ``True`` once every learner has stopped."""
        self.estimates.append(est)
        if self.count is None or self.active is None:
            self.count = torch.zeros(est.grad.shape[0], dtype=torch.int64, device=est.grad.device)
            self.active = torch.ones_like(self.count, dtype=torch.bool)
        self.count = self.count + self.active.to(torch.int64)
        se = standard_error(torch.stack([e.grad for e in self.estimates]), self.count)  # (P, D)
        self.active = self.active & ~((se <= self.tol).all(-1) | (self.count >= self.max_chunks))
        return not bool(self.active.any())

    def result(self) -> tuple[Estimate, Tensor]:
        """The mean of each learner's used chunk estimates, and the trials it used (P,)."""
        if self.count is None:
            raise RuntimeError("UntilConverged.result() before any chunk was added")
        J = len(self.estimates)
        used = (torch.arange(J, device=self.count.device)[:, None] < self.count[None])[..., None]  # (J, P, 1)
        n = self.count[:, None].to(self.estimates[0].grad.dtype)  # (P, 1)

        def mean(values: list[Tensor]) -> Tensor:
            return (torch.stack(values) * used).sum(0) / n  # (P, D)

        steps = [e.step for e in self.estimates]
        step = None if any(s is None for s in steps) else mean(steps)  # type: ignore[arg-type]
        est = Estimate(
            grad=mean([e.grad for e in self.estimates]),
            baseline=mean([e.baseline for e in self.estimates]),
            step=step,
        )
        return est, self.count * self.chunk


def until_converged(
    draw: Callable[[], Estimate], chunk: int, tol: float, max_trials: int
) -> tuple[Estimate, Tensor]:
    """:class:`UntilConverged` with ``draw()`` giving each next chunk's estimate at once.

    Returns the mean of each learner's used chunk estimates and the trials it used (P,).
    """
    rule = UntilConverged(chunk, tol, max_trials)
    while not rule.add(draw()):
        pass
    return rule.result()
