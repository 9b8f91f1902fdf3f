"""Per-trial score functions ``grad_theta log pi(a_t | x_t)`` by autograd.

Every parameter of a policy carries the learner dim first, ``(P, ...)``. For scores the
parameters are replaced by per-trial copies ``(P, N, ...)`` (leaves that require grad) through
:func:`torch.func.functional_call`; since each trial's log-probability depends only on its own
copy, **one** backward of the summed log-probability yields every trial's score at once.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.func import functional_call


def parameter_size(module: nn.Module) -> int:
    """``D``: the parameter elements per learner, all of ``module``'s parameters flattened."""
    return sum(p[0].numel() for p in module.parameters())


def per_trial_scores(policy: nn.Module, x: Tensor, a: Tensor) -> Tensor:
    """``psi_t = grad_theta log pi_theta(a_t | x_t)`` for each trial, ``(P, N, D)``.

    ``policy(x, **params)`` must return a distribution whose ``log_prob(a)`` is ``(P, N)`` and
    must broadcast a per-trial parameter copy ``(P, N, ...)`` as it does a ``(P, ...)`` one.
    ``x``, ``a``: (P, N, 2).
    """
    P, N = a.shape[:2]
    copies = {
        name: p.detach().unsqueeze(1).expand(P, N, *p.shape[1:]).clone().requires_grad_(True)
        for name, p in policy.named_parameters()
    }  # name -> (P, N, ...)
    with torch.enable_grad():
        logp = functional_call(policy, copies, (x,)).log_prob(a)  # (P, N)
        grads = torch.autograd.grad(logp.sum(), list(copies.values()))
    return torch.cat([g.reshape(P, N, -1) for g in grads], dim=-1)  # (P, N, D)


def set_grads(module: nn.Module, g: Tensor) -> None:
    """Store a flat per-learner gradient ``g`` (P, D) as ``.grad`` of ``module``'s parameters."""
    offset = 0
    for p in module.parameters():
        size = p[0].numel()
        p.grad = g[:, offset : offset + size].reshape(p.shape).to(p.dtype).clone()
        offset += size
    if offset != g.shape[1]:
        raise ValueError(f"gradient has {g.shape[1]} elements per learner, the module {offset}")


@dataclass
class GaussianStats:
    """Per-trial sufficient statistics of a Gaussian policy with a mean linear in the state.

    For ``pi_theta(a | x) = N(M(theta) x, diag(sigma^2))`` the log-likelihood of a whole trial is a
    function of ``theta`` through these sums alone. ``e_t = a_t - M0 x_t`` is the residual from the
    mean ``M0 = M(theta0)`` the actions were drawn with; sums run over a trial's live steps::

        n = sum_t 1,   see = sum_t e_t * e_t,   sex = sum_t e_t x_t^T,   sxx = sum_t x_t x_t^T

    Residuals (rather than ``a_t``) keep the score free of cancellation: at ``theta0`` it is a
    sum of small terms, not a difference of large ones.
    """

    n: Tensor  # (P, N) live steps
    see: Tensor  # (P, N, 2)
    sex: Tensor  # (P, N, 2, 2)
    sxx: Tensor  # (P, N, 2, 2)
    M0: Tensor  # (P, 1, 2, 2) the mean's matrix at the parameters the actions were drawn with


def mean_matrix(policy: nn.Module, params: dict[str, Tensor], batch: tuple[int, int]) -> Tensor:
    """``M(theta)`` (*batch, 2, 2) of a policy whose mean is linear in ``x``: ``mu = M(theta) x``.

    A policy that knows its matrix gives its entries, ``matrix_entries(params) -> (m11, m12,
    m21, m22)`` each of the parameters' shape
    (:meth:`torchcoadapt.model.policy.RotationPolicy.matrix_entries`);
    any other is read off at the basis vectors, ``M e_j`` for ``j = 1, 2``, with the parameters
    ``params`` (per learner (P, ...) or per trial (P, N, ...)). Both give the same numbers:
    ``M e_j`` is column ``j`` exactly.
    """
    entries = getattr(policy, "matrix_entries", None)
    if entries is not None:
        return torch.stack(entries(params), -1).reshape(*batch, 2, 2)
    ref = next(iter(params.values()))
    basis = torch.eye(2, dtype=ref.dtype, device=ref.device).expand(*batch, 2, 2)  # (*batch, j, 2)
    return functional_call(policy, params, (basis,)).mean.mT  # (*batch, 2, 2): column j is M e_j


def trial_log_prob(policy: nn.Module, params: dict[str, Tensor], stats: GaussianStats) -> Tensor:
    """``sum_t log pi_theta(a_t | x_t)`` of every trial (P, N) from its :class:`GaussianStats`::

        a_t - M x_t = e_t - (M - M0) x_t = e_t - Delta x_t
        sum_t (a_t - M x_t)_i^2 = see_i - 2 sum_j Delta_ij sex_ij + (Delta sxx Delta^T)_ii
        log L = -n log(2 pi sigma1 sigma2) - 1/2 sum_i [that sum]_i / sigma_i^2

    with ``sxx`` symmetric, ``(Delta sxx Delta^T)_ii = sxx_11 D_i1^2 + 2 sxx_12 D_i1 D_i2 + sxx_22 D_i2^2``
    (written out: elementwise over trials, no batched 2 x 2 products).
    ``params`` are per-trial (P, N, ...) or per-learner (P, ...) values of the policy's parameters.
    """
    P, N = stats.n.shape
    batch = (P, N) if next(iter(params.values())).dim() > 1 else (P, 1)
    entries = getattr(policy, "matrix_entries", None)
    if entries is not None:  # (m11, m12, m21, m22), each (*batch): no (2, 2) tensors to differentiate
        m = list(entries(params))
        m = [e.reshape((P, N) if m[0].dim() > 1 else (P, 1)) for e in m]  # the entries say per trial or not
    else:
        M = mean_matrix(policy, params, batch)
        m = [M[..., i, j] for i in range(2) for j in range(2)]
    return entries_log_prob(m, policy.get_buffer("sigma").to(m[0]), stats)


def entries_log_prob(m: list[Tensor], sigma: Tensor, stats: GaussianStats) -> Tensor:
    """:func:`trial_log_prob` as a function of the mean's four entries ``m = (m11, m12, m21, m22)``,
    each (P, N) or (P, 1), and ``sigma`` (2,): every trial's log-likelihood (P, N)."""
    M0 = stats.M0
    s11, s12, s22 = stats.sxx[..., 0, 0], stats.sxx[..., 0, 1], stats.sxx[..., 1, 1]  # (P, N)
    sq = []
    for i in range(2):  # the rows: one (P, N) sum of squares each, from (P, N) components
        d1, d2 = m[2 * i] - M0[..., i, 0], m[2 * i + 1] - M0[..., i, 1]  # Delta_i1, Delta_i2
        cross = d1 * stats.sex[..., i, 0] + d2 * stats.sex[..., i, 1]  # sum_j Delta_ij sex_ij
        quad = s11 * d1 * d1 + 2 * s12 * d1 * d2 + s22 * d2 * d2  # (Delta sxx Delta^T)_ii
        sq.append((stats.see[..., i] - 2 * cross + quad) / sigma[i].square())
    log_norm = torch.log(2 * math.pi * sigma.prod())
    return -stats.n.to(m[0]) * log_norm - 0.5 * (sq[0] + sq[1])  # (P, N)


def stats_scores(
    policy: nn.Module, stats: GaussianStats, log_prob: Callable[..., Tensor] | None = None
) -> Tensor:
    """``psi_k = sum_t grad_theta log pi_theta(a_t | x_t)`` (P, N, D) in **one** autograd call.

    The gradient of :func:`trial_log_prob` with respect to per-trial copies of the parameters (as
    in :func:`per_trial_scores`) at the parameters the actions were drawn with: exactly the sum of
    the per-step scores, without a per-step backward. ``log_prob`` replaces
    :func:`trial_log_prob` by an equivalent function (e.g. its ``torch.compile``).
    """
    log_prob = trial_log_prob if log_prob is None else log_prob
    P, N = stats.n.shape
    copies = {
        name: p.detach().unsqueeze(1).expand(P, N, *p.shape[1:]).clone().requires_grad_(True)
        for name, p in policy.named_parameters()
    }  # name -> (P, N, ...)
    with torch.enable_grad():
        logp = log_prob(policy, copies, stats)  # (P, N)
        grads = torch.autograd.grad(logp.sum(), list(copies.values()))
    return torch.cat([g.reshape(P, N, -1) for g in grads], dim=-1)  # (P, N, D)


def mean_jacobian(policy: nn.Module) -> tuple[Tensor, Tensor]:
    """The mean's matrix ``M(theta)`` (P, 1, 2, 2) and its Jacobian ``d m_q / d theta_h``
    (P, D, 4), the four entries (``11, 12, 21, 22``) by every parameter element, per learner, from
    **one** forward and one autograd call: the mean's matrix of four copies of the parameters
    (P, 4, ...), entry ``q`` taken from copy ``q``, so that the gradient of their sum with respect
    to copy ``q`` is row ``q`` of the Jacobian (learners are independent too); every copy holds the
    same values, so copy 0's matrix is ``M(theta)`` itself. (Forward mode would take one pass per
    element, but its first use imports 0.2 s of torch.)"""
    named = [(name, p.detach()) for name, p in policy.named_parameters()]
    P = named[0][1].shape[0]
    copies = {
        name: p.unsqueeze(1).repeat(1, 4, *([1] * (p.dim() - 1))).requires_grad_(True) for name, p in named
    }  # name -> (P, 4, ...): copy q for entry q
    entries = getattr(policy, "matrix_entries", None)
    with torch.enable_grad():
        if entries is not None:  # (P, copy, entry) straight from the entries: no views to differentiate
            M = torch.stack(entries(copies), -1)
        else:
            M = mean_matrix(policy, copies, (P, 4)).reshape(P, 4, 4)
        # backward into the copies (fresh leaves): cheaper than autograd.grad's checks. (Not
        # M.backward(identity): a given gradient makes torch import sympy, 0.3 s, to compare shapes.)
        M.diagonal(dim1=1, dim2=2).sum().backward(inputs=list(copies.values()))
    rows = [
        (torch.zeros_like(c) if c.grad is None else c.grad).reshape(P, 4, -1) for c in copies.values()
    ]  # (P, 4, D_name) each
    J = rows[0] if len(rows) == 1 else torch.cat(rows, -1)  # (P, 4, D)
    return M[:, :1].detach().reshape(P, 1, 2, 2), J.mT


def mean_and_coefficients(policy: nn.Module) -> tuple[Tensor, Tensor]:
    """``M0`` (P, 1, 2, 2), the mean's matrix at the current parameters (what the trials' actions
    are drawn with), and ``K`` (P, D, 4): the per-step score of a Gaussian policy with a mean
    linear in ``x`` as a linear function of the step's residual and state, by autograd from the
    mean's matrix (:func:`mean_jacobian`, one call for both)::

        grad_h log pi(a_t | x_t) = sum_ij (e_ti / sigma_i^2) x_tj dM_ij / dtheta_h
                                 = sum_q K_hq (e_t x_t^T)_q,   K_h,(ij) = (dM_ij / dtheta_h) / sigma_i^2

    with ``e_t = a_t - M x_t`` and ``q = (ij)`` in the order ``11, 12, 21, 22``. So a trial's
    cumulated score is ``c_th = sum_q K_hq sum_{k<=t} (e_k x_k^T)_q``: what an engine that keeps
    running sums instead of per-step gradients gives G(PO)MDP
    (:class:`~torchcoadapt.model.estimators.StepSums`).
    """
    M0, J = mean_jacobian(policy)  # (P, 1, 2, 2), (P, D, 4)
    sigma = policy.get_buffer("sigma").to(J)  # (2,)
    return M0, J / sigma.square().repeat_interleave(2)  # (P, D, 4): entry q = (ij) over sigma_i^2


def score_coefficients(policy: nn.Module) -> Tensor:
    """``K`` (P, D, 4) of :func:`mean_and_coefficients`, the scores' coefficients alone."""
    return mean_and_coefficients(policy)[1]


def coefficient_scores(K: Tensor, sex: Tensor) -> Tensor:
    """``psi_k`` (P, N, D) of every trial from its residuals' cross sums ``sex`` (P, N, 2, 2) of
    :class:`GaussianStats`, at the parameters the actions were drawn with (``M = M0``): summed over
    the trial's steps, :func:`mean_and_coefficients`' per-step score is ``K`` times those sums::

        psi_kh = sum_t sum_q K_hq (e_t x_t^T)_q = sum_q K_hq sex_q

    the gradient of :func:`trial_log_prob` at ``Delta = 0`` (its quadratic term's gradient vanishes
    there): :func:`stats_scores`' numbers, from one product instead of a backward through the
    log-likelihood of every trial. ``K`` (P, D, 4) from :func:`mean_and_coefficients`; ``psi`` in its dtype.
    """
    P, N = sex.shape[:2]
    return sex.reshape(P, N, 4).to(K) @ K.mT  # (P, N, 4) @ (P, 4, D)
