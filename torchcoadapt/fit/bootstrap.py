"""The parametric bootstrap: the fitted human on the same protocol, simulated and refitted.

Each participant's fitted model is simulated ``B`` times in one batched call of the project's
simulator (:func:`~torchcoadapt.fit.simulate.replay`: the session's starts, targets, twists,
clamps and the machine's recorded ``theta``), and the ``B`` simulated sessions are refitted in
one batch of rows, each started at the fitted values (the usual start of a parametric
bootstrap's refit: the draws lie around the fit), pulled off a flat boundary. The draws give
percentile intervals and the population the recommendation is made for.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from torchcoadapt.fit.fitting import Data, Fit, fit_rows
from torchcoadapt.fit.models import PARAM_KEYS
from torchcoadapt.fit.observe import Participant
from torchcoadapt.fit.simulate import replay


def bootstrap(
    fit: Fit, person: Participant, draws: int, generator: torch.Generator
) -> tuple[dict[str, Tensor], dict[str, Any]]:
    """``draws`` refits of ``fit``'s model to sessions simulated from it: the draws' parameters
    (draws,) each, and their summary (percentile 95 % intervals, standard errors, bias)."""
    model = fit.model
    truth = {k: torch.full((draws,), v, dtype=torch.float64) for k, v in fit.params.items()}
    sim = replay(person.protocol, truth, generator)
    observed = torch.isfinite(person.y)[None].expand(draws, -1)  # the session's missing hand directions
    data = Data(y=sim.y, e=sim.e, mask=observed.clone())
    # Each refit starts at the fit, pulled off a flat boundary (a retention at 1: |z| > 5) so that
    # a draw can leave it: a start on the ridge itself would keep every draw there.
    start = fit.z.clamp(-5.0, 5.0)
    zb, _, _ = fit_rows(model, data, start[None].expand(draws, -1).clone())
    p = model.params(zb)
    out = {k: p[k].detach() for k in PARAM_KEYS}
    summary: dict[str, Any] = {"draws": draws, "ci95": {}, "se": {}, "bias": {}}
    for k in PARAM_KEYS:
        v = out[k]
        summary["ci95"][k] = [float(v.quantile(0.025)), float(v.quantile(0.975))]
        summary["se"][k] = float(v.std()) if draws > 1 else 0.0
        summary["bias"][k] = float(v.mean()) - fit.params[k]
    return out, summary
