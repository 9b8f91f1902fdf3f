"""The models a person is fitted with, and their constrained parameterisation.

Each model is the project's adaptive human (:class:`~torchcoadapt.model.human_models.AdaptiveHuman`,
per trial on a person's clock) with Albert & Shadmehr's two noises::

    x_f[n+1] = A_f x_f[n] + B_f e[n] + w_f[n]        x_s[n+1] = A_s x_s[n] + B_s e[n] + w_s[n]
    y[n]     = x_f[n] + x_s[n] + v[n]                w ~ N(0, state_deg^2), v ~ N(0, execution_deg^2)

``one_rate`` keeps the slow state alone (``A_f = B_f = 0``, the project's ``human.rates=one``);
``two_rate`` has both (Smith et al. 2006). The ``_retain`` variants keep the slow state without
forgetting (``A_s = 1``): retention only. ``state_noise=False`` fixes ``state_deg = 0`` (the
project's humans have none; then maximum likelihood is the noise-free least-squares fit).

The optimiser works on unconstrained coordinates ``z`` (:class:`Model.params`)::

    one rate:  A = sigmoid(z_a),                  B = exp(z_b)
    two rates: A_f = sigmoid(z_af),               A_s = A_f + (1 - A_f) sigmoid(z_as)     (A_s > A_f)
               B_s = exp(z_bs),                   B_f = B_s + exp(z_bf)                   (B_f > B_s)
    noises:    execution_deg = exp(z_v),          state_deg = exp(z_w)

so ``0 < A < 1``, ``B > 0`` and the fast and slow labels cannot swap.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

PARAM_KEYS = ("a_fast", "b_fast", "a_slow", "b_slow", "execution_deg", "state_deg")
"""The keys of a fit's ``params``: the adaptive human's config keys (``execution_deg`` is the
per-trial noise of the hand direction; ``state_deg`` is Albert & Shadmehr's state noise, which
the project's human does not have)."""


@dataclass(frozen=True)
class Model:
    """One model: its rates, whether the slow state forgets, whether it has state noise."""

    name: str
    rates: int  # 1 or 2
    retain: bool  # A_s = 1: the slow state never forgets
    state_noise: bool

    @property
    def coords(self) -> list[str]:
        """The unconstrained coordinates, in order (what a flat direction is named in)."""
        names = ["logit a_slow"] if self.rates == 1 else ["logit a_fast"]
        if self.rates == 1:
            names = [] if self.retain else names
            names += ["log b_slow"]
        else:
            names += [] if self.retain else ["logit share of a_slow above a_fast"]
            names += ["log b_slow", "log (b_fast - b_slow)"]
        names += ["log execution_deg"]
        if self.state_noise:
            names += ["log state_deg"]
        return names

    @property
    def free(self) -> list[str]:
        """The fitted parameters (keys of ``params``), in :data:`PARAM_KEYS`' order."""
        keys = ["a_fast", "b_fast"] if self.rates == 2 else []
        keys += [] if self.retain else ["a_slow"]
        keys += ["b_slow", "execution_deg"] + (["state_deg"] if self.state_noise else [])
        return [k for k in PARAM_KEYS if k in keys]

    @property
    def fixed(self) -> dict[str, float]:
        """The parameters the model holds fixed, with their values."""
        out: dict[str, float] = {}
        if self.rates == 1:
            out.update(a_fast=0.0, b_fast=0.0)
        if self.retain:
            out["a_slow"] = 1.0
        if not self.state_noise:
            out["state_deg"] = 0.0
        return out

    @property
    def k(self) -> int:
        """Number of free parameters."""
        return len(self.coords)

    def params(self, z: Tensor) -> dict[str, Tensor]:
        """The parameters (S,) each, of the unconstrained ``z`` (S, k)."""
        cols = iter(z.unbind(-1))
        one = torch.ones_like(z[..., 0])
        out: dict[str, Tensor] = {}
        if self.rates == 1:
            out["a_fast"], out["b_fast"] = 0 * one, 0 * one
            out["a_slow"] = one if self.retain else torch.sigmoid(next(cols))
            out["b_slow"] = torch.exp(next(cols))
        else:
            af = torch.sigmoid(next(cols))
            out["a_fast"] = af
            out["a_slow"] = one if self.retain else af + (1 - af) * torch.sigmoid(next(cols))
            bs = torch.exp(next(cols))
            out["b_slow"] = bs
            out["b_fast"] = bs + torch.exp(next(cols))
        out["execution_deg"] = torch.exp(next(cols))
        out["state_deg"] = torch.exp(next(cols)) if self.state_noise else 0 * one
        return out

    def coordinates(self, params: dict[str, float]) -> list[float]:
        """The inverse of :meth:`params` for one parameter set (values inside the constraints)."""

        def logit(p: float) -> float:
            p = min(max(p, 1e-9), 1 - 1e-9)
            return math.log(p / (1 - p))

        z: list[float] = []
        if self.rates == 1:
            z += [] if self.retain else [logit(params["a_slow"])]
            z += [math.log(params["b_slow"])]
        else:
            af, as_ = params["a_fast"], params["a_slow"]
            z += [logit(af)]
            z += [] if self.retain else [logit((as_ - af) / (1 - af))]
            z += [math.log(params["b_slow"]), math.log(max(params["b_fast"] - params["b_slow"], 1e-9))]
        z += [math.log(params["execution_deg"])]
        if self.state_noise:
            z += [math.log(max(params["state_deg"], 1e-6))]
        return z

    def starts(self, n: int, generator: torch.Generator, spread_deg: float) -> Tensor:
        """``n`` starting points (n, k): the first at the literature's values (McDougle et al. 2015's
        two rates, the project's defaults), the rest drawn over the plausible ranges."""
        rows = [self.coordinates(_literature(self, spread_deg))]
        u = torch.rand(max(n - 1, 0), 6, generator=generator, dtype=torch.float64)
        for i in range(n - 1):
            ui = u[i].tolist()
            af = 0.3 + 0.65 * ui[0]
            p = {
                "a_fast": af,
                "a_slow": af + (1 - af) * (0.5 + 0.49 * ui[1]) if self.rates == 2 else 0.8 + 0.199 * ui[1],
                "b_slow": math.exp(math.log(0.003) + ui[2] * math.log(0.3 / 0.003)),
                "execution_deg": spread_deg * math.exp(-1.5 + 1.5 * ui[4]),
                "state_deg": spread_deg * math.exp(-4 + 3 * ui[5]),
            }
            p["b_fast"] = p["b_slow"] * math.exp(0.1 + 3 * ui[3])
            rows.append(self.coordinates(p))
        return torch.tensor(rows[:n], dtype=torch.float64)


def _literature(model: Model, spread_deg: float) -> dict[str, float]:
    return {
        "a_fast": 0.92,
        "b_fast": 0.10,
        "a_slow": 0.99 if model.rates == 2 else 0.97,
        "b_slow": 0.035 if model.rates == 2 else 0.08,
        "execution_deg": max(spread_deg / 2, 0.1),
        "state_deg": max(spread_deg / 20, 0.01),
    }


MODELS: dict[str, tuple[int, bool]] = {
    "one_rate": (1, False),
    "two_rate": (2, False),
    "one_rate_retain": (1, True),
    "two_rate_retain": (2, True),
}
"""Model name -> (rates, retain)."""


def model(name: str, state_noise: bool = True) -> Model:
    """The model called ``name`` (:data:`MODELS`)."""
    rates, retain = MODELS[name]
    return Model(name=name, rates=rates, retain=retain, state_noise=state_noise)
