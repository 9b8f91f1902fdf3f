"""Maximum likelihood from many starts, Wald intervals, AIC/BIC and the model choice.

Every start of every participant is one row of one batch: the likelihood of all rows is one
call of :func:`~torchcoadapt.fit.kalman.kalman_loglik` (or, without state noise, of
:func:`~torchcoadapt.fit.kalman.deterministic_loglik`), and :func:`minimize` runs a
quasi-Newton method on all rows at once: BFGS updates of each row's inverse Hessian (with at most
7 parameters L-BFGS's memory holds the whole history, so this is L-BFGS without truncation) and
a backtracking Armijo line search per row.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from torchcoadapt.fit import kalman
from torchcoadapt.fit.models import PARAM_KEYS, Model

Z95 = 1.959963984540054
"""The 97.5 % quantile of the standard normal."""
FLAT_CONDITION = 1e8
"""A Hessian whose condition number is above this is reported as near-singular."""


@dataclass
class Data:
    """Trials of ``P`` participants: hand directions ``y``, seen errors ``e`` (P, N), degrees, and
    ``mask`` (P, N) where ``y`` was observed (padding and trials without a command: False)."""

    y: Tensor
    e: Tensor
    mask: Tensor

    @property
    def P(self) -> int:  # noqa: N802
        return int(self.y.shape[0])

    @property
    def n(self) -> Tensor:
        """Observed trials per participant (P,)."""
        return self.mask.sum(1)

    def subset(self, i: int) -> Data:
        return Data(self.y[i : i + 1], self.e[i : i + 1], self.mask[i : i + 1])


def loglik(model: Model, z: Tensor, data: Data, *, eager: bool = False) -> Tensor:
    """Log-likelihood (S,) of the rows ``z`` (S, k); row ``i`` belongs to participant ``i % P``."""
    p = model.params(z)
    a = torch.stack([p["a_fast"], p["a_slow"]], -1)
    b = torch.stack([p["b_fast"], p["b_slow"]], -1)
    r = p["execution_deg"] ** 2
    if not model.state_noise:
        return kalman.deterministic_loglik(a, b, r, data.y, data.e, data.mask)
    w = p["state_deg"] ** 2
    q = torch.stack([w * (model.rates == 2), w], -1)  # a one-rate model's empty fast state has none
    if eager:  # the Python loop (differentiable twice, for the Hessian)
        ll, _, _ = kalman.filter_eager(a, b, q, r, data.y, data.e, data.mask)
        return ll
    return kalman.kalman_loglik(a, b, q, r, data.y, data.e, data.mask)


def _value_grad(f: Callable[[Tensor], Tensor], z: Tensor) -> tuple[Tensor, Tensor]:
    z = z.detach().requires_grad_(True)
    with torch.enable_grad():
        v = f(z)
        (g,) = torch.autograd.grad(v.sum(), z)
    v = v.detach()
    bad = ~torch.isfinite(v) | ~torch.isfinite(g).all(1)
    v = torch.where(bad, torch.inf, v)
    g = torch.where(bad[:, None], 0.0, g)
    return v, g


def minimize(
    f: Callable[[Tensor], Tensor], z0: Tensor, *, max_iter: int = 300, gtol: float = 1e-6
) -> tuple[Tensor, Tensor, Tensor]:
    """Minimise each row of ``f`` (S,) over its own ``z`` (S, k), all rows at once.

    Returns ``z`` (S, k), ``f(z)`` (S,) and whether each row converged (S,) bool (gradient
    below ``gtol`` in every coordinate, or no decrease left at machine precision).
    """
    S, k = z0.shape
    eye = torch.eye(k, dtype=z0.dtype).expand(S, k, k)
    z = z0.clone()
    fz, g = _value_grad(f, z)
    H = eye.clone()
    fresh = torch.ones(S, dtype=torch.bool)  # no curvature pair yet: scale H first
    t = torch.ones(S, dtype=z0.dtype)
    p = -g / g.abs().amax(1, keepdim=True).clamp_min(1.0)  # a first step of at most 1 per coordinate
    done = ~torch.isfinite(fz) | (g.abs().amax(1) < gtol)
    converged = g.abs().amax(1) < gtol
    for _ in range(max_iter):
        if bool(done.all()):
            break
        step = torch.where(done, 0.0, t)[:, None] * p
        zn = z + step
        fn, gn = _value_grad(f, zn)
        slope = (g * p).sum(1)
        ok = ~done & torch.isfinite(fn) & (fn <= fz + 1e-4 * t * slope)
        s, yk = zn - z, gn - g
        sy = (s * yk).sum(1)
        upd = ok & (sy > 1e-14 * (s * s).sum(1).sqrt() * (yk * yk).sum(1).sqrt())
        # The first pair scales H (Nocedal & Wright 6.20), then the BFGS update of the inverse Hessian.
        scale = torch.where(fresh & upd, sy / (yk * yk).sum(1).clamp_min(1e-300), 1.0)
        H = torch.where((fresh & upd)[:, None, None], eye * scale[:, None, None], H)
        rho = torch.where(upd, 1.0 / sy.where(upd, 1.0), 0.0)
        V = eye - rho[:, None, None] * s[:, :, None] * yk[:, None, :]
        Hn = V @ H @ V.mT + rho[:, None, None] * s[:, :, None] * s[:, None, :]
        H = torch.where(upd[:, None, None], Hn, H)
        fresh = fresh & ~upd
        decrease = fz - fn
        z = torch.where(ok[:, None], zn, z)
        g = torch.where(ok[:, None], gn, g)
        fz = torch.where(ok, fn, fz)
        t = torch.where(ok, 1.0, 0.25 * t)
        pn = -(H @ g[:, :, None])[..., 0]
        descent = (pn * g).sum(1) < 0
        H = torch.where((ok & ~descent)[:, None, None], eye, H)  # lost curvature: start over
        pn = torch.where(descent[:, None], pn, -g)
        p = torch.where(ok[:, None], pn, p)
        small = g.abs().amax(1) < gtol
        flat = ok & (decrease.abs() <= 1e-10 * (1 + fz.abs())) & ~fresh
        stuck = ~ok & (t < 1e-12)
        converged = converged | (ok & small) | flat | stuck & (g.abs().amax(1) < 1e-4)
        done = done | (ok & small) | flat | stuck
    return z, fz, converged


@dataclass
class Fit:
    """One model fitted to one participant."""

    model: Model
    z: Tensor  # (k,) the best start's unconstrained coordinates
    params: dict[str, float]
    loglik: float
    n_trials: int
    starts: int
    agree: int  # starts that ended within 1e-3 of the best log-likelihood
    ci95: dict[str, list[float | None]] = field(default_factory=dict)
    se_z: list[float | None] = field(default_factory=list)
    condition: float = math.nan
    warnings: list[str] = field(default_factory=list)
    least_squares: dict[str, float] | None = None
    """The noise-free (least-squares) fit of the same model, the field's common comparison."""

    @property
    def aic(self) -> float:
        return 2 * self.model.k - 2 * self.loglik

    @property
    def bic(self) -> float:
        return self.model.k * math.log(self.n_trials) - 2 * self.loglik

    def record(self) -> dict[str, Any]:
        """The model's entry in ``fit.json``."""
        return {
            "params": self.params,
            "ci95": self.ci95,
            "loglik": self.loglik,
            "aic": self.aic,
            "bic": self.bic,
            "n_trials": self.n_trials,
            "k": self.model.k,
            "free": self.model.free,
            "state_noise": self.model.state_noise,
            "starts": self.starts,
            "starts_at_best": self.agree,
            "hessian_condition": self.condition,
            "warnings": self.warnings,
            "least_squares": self.least_squares,
        }


def _params(model: Model, z: Tensor) -> dict[str, float]:
    p = model.params(z[None].detach())
    return {k: float(p[k][0]) for k in PARAM_KEYS}


def fit_rows(model: Model, data: Data, z0: Tensor, *, max_iter: int = 300) -> tuple[Tensor, Tensor, Tensor]:
    """Maximum likelihood from the starts ``z0`` (S, k), row ``i`` of participant ``i % P``:
    the end points (S, k), their log-likelihoods (S,) and convergence flags (S,)."""
    n = data.n.to(torch.float64).clamp_min(1)

    def objective(z: Tensor) -> Tensor:
        return -loglik(model, z, data) / n.repeat(z.shape[0] // data.P)

    z, f, ok = minimize(objective, z0, max_iter=max_iter)
    return z.detach(), -f * n.repeat(z.shape[0] // data.P), ok


def fit_model(
    model: Model, data: Data, starts: int, generator: torch.Generator, *, intervals: bool = True
) -> list[Fit]:
    """``model`` fitted to each participant from ``starts`` starts (one batch), with Wald intervals.

    With state noise the noise-free fit (the least-squares fit, fast) comes first: half of the
    starts begin at its optimum with state noise from 1 % to 30 % of the hand directions' spread,
    the other half where :meth:`Model.starts` draws them. The noise-free fit is kept in
    ``Fit.least_squares``.
    """
    P = data.P
    spread = [float(data.y[i][data.mask[i]].std()) if int(data.n[i]) > 1 else 1.0 for i in range(P)]
    spread = [s if math.isfinite(s) and s > 0.5 else 0.5 for s in spread]
    z0 = torch.stack([model.starts(starts, generator, s) for s in spread], 1)  # (starts, P, k)
    least: list[dict[str, float]] = []
    if model.state_noise:
        plain = Model(model.name, model.rates, model.retain, state_noise=False)
        ls = fit_model(plain, data, starts, generator, intervals=False)
        least = [f.params for f in ls]
        warm = starts // 2
        for i, f in enumerate(ls):
            for j in range(warm):
                share = 0.01 * 30 ** (j / max(warm - 1, 1))
                z0[j, i] = torch.tensor(model.coordinates({**f.params, "state_deg": share * spread[i]}))
    z, ll, _ = fit_rows(model, data, z0.reshape(starts * P, model.k))
    z, ll = z.reshape(starts, P, model.k), ll.reshape(starts, P)
    fits = []
    for i in range(P):
        lli = torch.where(torch.isfinite(ll[:, i]), ll[:, i], -torch.inf)
        best = int(lli.argmax())
        fit = Fit(
            model=model,
            z=z[best, i],
            params=_params(model, z[best, i]),
            loglik=float(lli[best]),
            n_trials=int(data.n[i]),
            starts=starts,
            agree=int((lli >= lli[best] - 1e-3).sum()),
            least_squares=least[i] if least else None,
        )
        fits.append(fit)
    if intervals:
        H = hessians(model, torch.stack([f.z for f in fits]), data)
        for fit, h in zip(fits, H, strict=True):
            wald(fit, h)
    return fits


TRANSFORMS: dict[str, tuple[Callable[[Tensor], Tensor], Callable[[float], float]]] = {
    "a_fast": (lambda p: torch.logit(p), lambda u: 1 / (1 + math.exp(-u))),
    "a_slow": (lambda p: torch.logit(p), lambda u: 1 / (1 + math.exp(-u))),
    "b_fast": (torch.log, math.exp),
    "b_slow": (torch.log, math.exp),
    "execution_deg": (torch.log, math.exp),
    "state_deg": (torch.log, math.exp),
}
"""The scale each parameter's Wald interval is made on (then mapped back): logit for a
retention, log for a rate or a noise, so that an interval stays inside the constraints."""


def hessians(model: Model, z: Tensor, data: Data) -> Tensor:
    """The Hessians (P, k, k) of the participants' negative log-likelihoods at their ``z`` (P, k),
    by autograd twice: the rows are independent, so one backward pass per coordinate gives that
    row of every participant's Hessian. Where the filter runs in C (differentiable once), the
    Hessian is the central difference of the exact gradient instead, with steps of
    :data:`HESSIAN_STEP` in every coordinate, all in one batch."""
    if model.state_noise and kalman.in_c(z):
        return _differenced_hessians(model, z, data)
    zz = z.detach().clone().requires_grad_(True)
    with torch.enable_grad():
        nll = -loglik(model, zz, data, eager=model.state_noise).sum()
        (g,) = torch.autograd.grad(nll, zz, create_graph=True)
        rows = [torch.autograd.grad(g[:, j].sum(), zz, retain_graph=True)[0] for j in range(model.k)]
    return torch.stack(rows, 1).detach()  # (P, k, k): row j of each Hessian


HESSIAN_STEP = 1e-4
"""The step of the central differences of the gradient (unconstrained coordinates, of order 1):
truncation error about ``1e-8`` of the third derivative, rounding about ``1e-9`` of the gradient."""


def _differenced_hessians(model: Model, z: Tensor, data: Data) -> Tensor:
    P, k = z.shape
    h = HESSIAN_STEP
    shifts = torch.cat([torch.eye(k, dtype=z.dtype), -torch.eye(k, dtype=z.dtype)]) * h  # (2k, k)
    rows = (z.detach()[None] + shifts[:, None]).reshape(2 * k * P, k)  # row c * P + i: participant i
    _, g = _value_grad(lambda zz: -loglik(model, zz, data), rows)
    g = g.reshape(2, k, P, k)
    # (P, k, k): row j is the derivative of the gradient along z_j
    return ((g[0] - g[1]) / (2 * h)).permute(1, 0, 2).contiguous()


def wald(fit: Fit, H: Tensor) -> None:
    """Fill ``fit.ci95`` from the Hessian ``H`` (k, k) of the negative log-likelihood at ``fit.z``;
    warn, naming the flat direction, where it is near-singular."""
    model = fit.model
    H = 0.5 * (H + H.T)
    if not bool(torch.isfinite(H).all()):
        fit.warnings.append(f"{model.name}: the Hessian is not finite at the optimum; no Wald intervals")
        fit.ci95 = {k: [None, None] for k in model.free}
        fit.ci95.update({k: [v, v] for k, v in model.fixed.items()})
        fit.se_z = [None] * model.k
        return
    evals, evecs = torch.linalg.eigh(H)
    lo, hi = float(evals[0]), float(evals[-1])
    fit.condition = math.inf if lo <= 0 else hi / lo
    if lo <= 0 or fit.condition > FLAT_CONDITION:
        v = evecs[:, 0]
        terms = sorted(zip(v.tolist(), model.coords, strict=True), key=lambda t: -abs(t[0]))
        direction = " ".join(f"{c:+.2f} [{name}]" for c, name in terms if abs(c) >= 0.1)
        what = "not positive definite" if lo <= 0 else f"near-singular (condition number {fit.condition:.2g})"
        fit.warnings.append(
            f"{model.name}: the Hessian is {what}; the likelihood is flat along {direction}: "
            "those parameters trade off and their Wald intervals are not to be trusted"
        )
    if lo <= 0:
        fit.ci95 = {k: [None, None] for k in model.free}
        fit.ci95.update({k: [v, v] for k, v in model.fixed.items()})
        fit.se_z = [None] * model.k
        return
    cov = torch.linalg.inv(H)
    fit.se_z = [float(s) for s in cov.diagonal().sqrt()]
    z = fit.z.detach().clone().requires_grad_(True)
    p = model.params(z[None])
    ci: dict[str, list[float | None]] = {}
    for key in PARAM_KEYS:
        if key in model.fixed:
            ci[key] = [model.fixed[key], model.fixed[key]]
            continue
        forward, back = TRANSFORMS[key]
        u = forward(p[key][0])
        (grad,) = torch.autograd.grad(u, z, retain_graph=True)
        se = abs(float(grad @ cov @ grad)) ** 0.5
        centre = float(u.detach())
        ci[key] = [back(max(centre - Z95 * se, -700.0)), back(min(centre + Z95 * se, 700.0))]
    fit.ci95 = ci


def choose(fits: dict[str, list[Fit]]) -> tuple[str, dict[str, Any]]:
    """The model with the lowest BIC summed over participants, and its evidence: each model's
    ΔBIC and ΔAIC from the best, its Akaike and BIC weights."""
    bic = {name: sum(f.bic for f in fs) for name, fs in fits.items()}
    aic = {name: sum(f.aic for f in fs) for name, fs in fits.items()}
    chosen = min(bic, key=bic.__getitem__)

    def weights(ic: dict[str, float]) -> dict[str, float]:
        best = min(ic.values())
        w = {k: math.exp(-0.5 * (v - best)) for k, v in ic.items()}
        total = sum(w.values())
        return {k: v / total for k, v in w.items()}

    evidence = {
        "criterion": "bic",
        "delta_bic": {k: v - bic[chosen] for k, v in bic.items()},
        "delta_aic": {k: v - min(aic.values()) for k, v in aic.items()},
        "bic_weight": weights(bic),
        "akaike_weight": weights(aic),
    }
    return chosen, evidence
