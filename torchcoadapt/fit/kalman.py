"""The exact likelihood of the linear-Gaussian adaptation model, batched in torch.

The model of one participant's trials ``n = 0 .. N-1`` (angles in degrees), with the error the
person saw ``e[n]`` as a known input (Albert & Shadmehr 2018)::

    x[n+1] = A x[n] + b e[n] + w[n],    w[n] ~ N(0, diag(q))      state noise
    y[n]   = 1^T x[n] + v[n],           v[n] ~ N(0, r)            execution noise
    x[0]   = 0 (known: a naive participant)

with ``x`` the fast and slow states (a one-rate model has ``A_f = b_f = q_f = 0``), ``y`` the
initial hand direction relative to the target. ``e[n]`` depends on ``v[n]`` (the person sees
the error of the movement they made), but it only enters the states after trial ``n``, so the
prediction-error decomposition ``p(y | e) = prod_n p(y[n] | y[:n], e[:n])`` that the Kalman filter
computes is the exact likelihood of the hand directions (the distribution of ``e[n]`` given
``y[n]`` is the machine's and the screen's, free of the human's parameters).

:func:`kalman_loglik` runs the filter for ``S`` rows at once (every start and every participant
in one batch). Where a C compiler is here the pass runs in C and brings its gradient along
(:mod:`~torchcoadapt.fit.ckalman`, about a millisecond for 16 rows of 500 trials); otherwise it is
the torch loop below, sequential over trials, each step a few element-wise operations on (S,)
tensors, compiled with TorchScript and differentiated by autograd (about 0.1 s). Both compute
the same recursion in the same order of operations.
:func:`deterministic_loglik` is the same likelihood without state noise (``q = 0``: the states
are a deterministic function of the inputs), computed for all trials at once by an FFT
convolution; it equals :func:`kalman_loglik` at ``q = 0`` (tests/fit/test_kalman.py).
"""

from __future__ import annotations

import math
import warnings

import torch
from torch import Tensor

from torchcoadapt.fit import ckalman

LOG_2PI = math.log(2 * math.pi)


def _filter(
    a: Tensor, b: Tensor, q: Tensor, r: Tensor, y: Tensor, e: Tensor, m: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """The two-state filter. ``a, b, q`` (S, 2); ``r`` (S,); ``y, e, m`` (N, S), ``m`` 1 where
    ``y`` was observed, else 0. Returns the log-likelihood (S,), the one-step predictions of ``y``
    (N, S) and their variances (N, S) (the innovation variances, without the execution noise
    where ``y`` is missing)."""
    S = a.shape[0]
    zero = torch.zeros(S, dtype=a.dtype, device=a.device)
    af, as_ = a[:, 0], a[:, 1]
    bf, bs = b[:, 0], b[:, 1]
    qf, qs = q[:, 0], q[:, 1]
    af2, as2, afs = af * af, as_ * as_, af * as_
    m1, m2 = zero, zero
    p11, p12, p22 = zero, zero, zero
    terms = []
    means = []
    variances = []
    for n in range(y.shape[0]):
        mn = m[n]
        pred = m1 + m2
        v = (y[n] - pred) * mn
        s1 = p11 + p12
        s2 = p12 + p22
        sv = s1 + s2 + r
        k1 = s1 / sv * mn
        k2 = s2 / sv * mn
        terms.append(mn * (torch.log(sv) + v * v / sv))
        means.append(pred)
        variances.append(sv)
        m1 = af * (m1 + k1 * v) + bf * e[n]
        m2 = as_ * (m2 + k2 * v) + bs * e[n]
        p11 = af2 * (p11 - k1 * s1) + qf
        p12 = afs * (p12 - k1 * s2)
        p22 = as2 * (p22 - k2 * s2) + qs
    t = torch.stack(terms)
    ll = -0.5 * (t.sum(0) + 1.8378770664093453 * m.sum(0))  # log(2 pi)
    return ll, torch.stack(means), torch.stack(variances)


_filter_eager = _filter  # the Python loop: autograd can differentiate it twice (the Hessian)
with warnings.catch_warnings():  # TorchScript is deprecated, and still the fastest loop on a CPU
    warnings.simplefilter("ignore", DeprecationWarning)
    _filter_scripted = torch.jit.script(_filter)


def _rows(x: Tensor, S: int) -> Tensor:
    """Data (P, N) or (N,) as (N, S) for ``S = starts x P`` rows (row ``i`` is participant ``i % P``)."""
    x = x.to(torch.float64)
    if x.dim() == 1:
        x = x[None]
    P = x.shape[0]
    if S % P:
        raise ValueError(f"{S} rows are not a whole number of starts for {P} participants")
    return x.repeat(S // P, 1).t().contiguous()


def kalman_loglik(
    a: Tensor, b: Tensor, q: Tensor, r: Tensor, y: Tensor, e: Tensor, mask: Tensor | None = None
) -> Tensor:
    """Log-likelihood (S,) of the hand directions ``y`` given the seen errors ``e``.

    ``a``, ``b``, ``q`` (S, n_states) with ``n_states`` 1 or 2 (a one-rate model may give 1);
    ``r`` (S,); ``y``, ``e`` (P, N) or (N,), degrees, shared by the ``S / P`` starts of each
    participant; ``mask`` (P, N) bool, where ``y`` was observed (default: everywhere).
    """
    a, b, q = (_two(t) for t in (a, b, q))
    if not in_c(a):
        ll, _, _ = kalman_predict(a, b, q, r, y, e, mask)
        return ll
    S = a.shape[0]
    m = torch.ones_like(torch.as_tensor(y, dtype=torch.float64)) if mask is None else mask.to(torch.float64)
    y0 = torch.where(m > 0, torch.as_tensor(y, dtype=torch.float64), 0.0)
    rows = (_rows(y0, S), _rows(torch.as_tensor(e), S), _rows(m, S))
    return ckalman.KalmanFunction.apply(a, b, q, r.to(torch.float64), *rows)


def filter_eager(
    a: Tensor, b: Tensor, q: Tensor, r: Tensor, y: Tensor, e: Tensor, mask: Tensor | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`kalman_predict` through the plain Python loop, which autograd differentiates twice."""
    return kalman_predict(a, b, q, r, y, e, mask, eager=True)


def kalman_predict(
    a: Tensor,
    b: Tensor,
    q: Tensor,
    r: Tensor,
    y: Tensor,
    e: Tensor,
    mask: Tensor | None = None,
    *,
    eager: bool = False,
) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`kalman_loglik` with the one-step predictions of ``y`` (S, N) and their variances (S, N)."""
    a, b, q = (_two(t) for t in (a, b, q))
    S = a.shape[0]
    m = torch.ones_like(torch.as_tensor(y, dtype=torch.float64)) if mask is None else mask.to(torch.float64)
    y0 = torch.where(m > 0, torch.as_tensor(y, dtype=torch.float64), 0.0)
    rows = (_rows(y0, S), _rows(torch.as_tensor(e), S), _rows(m, S))
    if not eager and in_c(a):
        ll = ckalman.KalmanFunction.apply(a, b, q, r, *rows)
        _, _, mean, var = ckalman.run(a, b, q, r, *rows, predictions=True)
        return ll, mean.t(), var.t()  # type: ignore[union-attr]
    run = _filter_eager if eager else _filter_scripted
    ll, mean, var = run(a, b, q, r, *rows)
    return ll, mean.t(), var.t()


def in_c(a: Tensor) -> bool:
    """Whether the filter of rows ``a`` runs in C (:mod:`~torchcoadapt.fit.ckalman`: CPU, a compiler)."""
    return a.device.type == "cpu" and ckalman.available()


def _two(t: Tensor) -> Tensor:
    """(S, 1) -> (S, 2) with the fast column 0 (the one-rate model's empty fast state)."""
    t = t.to(torch.float64)
    return torch.cat([torch.zeros_like(t), t], 1) if t.shape[1] == 1 else t


def geometric_spectrum(a: Tensor, N: int, L: int) -> Tensor:
    """The DFT of length ``L`` of ``h[j] = a^j`` (``j < N``, 0 after), (..., L // 2 + 1) complex:
    ``H[k] = (1 - q^N) / (1 - q)``, ``q = a exp(-2 pi i k / L)``, in closed form (no FFT of ``h``,
    and a cheap backward pass). ``H[0]``, where ``q = a`` may be 1, is ``-expm1(N log1p(-d)) / d``
    with ``d = 1 - a``, exact as ``a -> 1`` (and ``N`` at ``a = 1``)."""
    k = torch.arange(L // 2 + 1, dtype=torch.float64, device=a.device)
    w = torch.polar(torch.ones_like(k), -2 * math.pi * k / L)  # (F,) complex, no gradient
    wN = torch.polar(torch.ones_like(k), -2 * math.pi * ((N * k) % L) / L)  # w^N
    aN = a.clamp_min(0.0) ** N  # real: a^N
    H = (1 - aN[..., None] * wN) / (1 - a[..., None] * w)
    d = (1 - a).clamp(1e-12, 1 - 1e-12)  # finite derivatives at a = 1 (h0 = N to 1e-10) and a = 0
    h0 = -torch.expm1(N * torch.log1p(-d)) / d  # (...,) the geometric sum, sum_j a^j
    return torch.cat([h0[..., None].to(torch.complex128), H[..., 1:]], -1)


def states(a: Tensor, b: Tensor, e: Tensor) -> Tensor:
    """The noise-free states' sum ``1^T x[n]`` (S, N) driven by the errors ``e`` (P, N) of ``P``
    participants (row ``i`` of ``a``, ``b`` (S, 2) is participant ``i % P``) from ``x[0] = 0``,
    all trials at once (FFT convolution): ``x_i[n] = b_i sum_{k < n} a_i^(n-1-k) e[k]``."""
    a, b = _two(a), _two(b)
    e = torch.as_tensor(e, dtype=torch.float64)
    e = e[None] if e.dim() == 1 else e
    P, N = e.shape
    S = a.shape[0]
    L = 1 << (2 * N - 1).bit_length()
    with torch.no_grad():
        E = torch.fft.rfft(e, L)  # (P, F): the data's spectrum, no gradient needed
    starts = S // P
    H = geometric_spectrum(a.reshape(starts, P, 2), N, L)  # (starts, P, 2, F)
    conv = torch.fft.irfft(E[None, :, None] * H, L)[..., :N]  # (starts, P, 2, N)
    x = (b.reshape(starts, P, 2, 1) * conv).sum(2).reshape(S, N)  # the states after trial n: x[n + 1]
    return torch.cat([torch.zeros(S, 1, dtype=x.dtype, device=x.device), x[:, :-1]], 1)


def deterministic_loglik(
    a: Tensor, b: Tensor, r: Tensor, y: Tensor, e: Tensor, mask: Tensor | None = None
) -> Tensor:
    """:func:`kalman_loglik` with no state noise (``q = 0``), every trial at once."""
    S = a.shape[0]
    y = torch.as_tensor(y, dtype=torch.float64)
    y = y[None] if y.dim() == 1 else y
    observed = torch.ones_like(y, dtype=torch.bool) if mask is None else mask.reshape(y.shape)
    P, N = y.shape
    m = observed.to(torch.float64)  # (P, N)
    yy = torch.where(observed, y, 0.0)
    c = states(a, b, e).reshape(S // P, P, N)
    v = (yy - c) * m
    n = m.sum(1).repeat(S // P)
    return -0.5 * (n * (LOG_2PI + torch.log(r)) + (v * v).sum(2).reshape(S) / r)
