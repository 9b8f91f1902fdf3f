"""Maximum likelihood, its intervals, the model choice and the bootstrap on simulated people."""

from __future__ import annotations

import math

import pytest
import torch

from tests.fit.conftest import ABC, TWO_RATE
from torchcoadapt.fit.bootstrap import bootstrap
from torchcoadapt.fit.fitting import Data, fit_model, hessians, loglik
from torchcoadapt.fit.models import MODELS, PARAM_KEYS, model
from torchcoadapt.fit.observe import Participant
from torchcoadapt.fit.recovery import cell, model_choice
from torchcoadapt.fit.simulate import made_up, replay


def _people(params: dict[str, float], reps: int, blocks=ABC, seed: int = 0) -> Data:
    p = {k: torch.full((reps,), v, dtype=torch.float64) for k, v in params.items()}
    return replay(made_up(blocks, seed=seed), p, torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("name", list(MODELS))
@pytest.mark.parametrize("state_noise", [False, True])
def test_constraints_hold_for_any_coordinates(name: str, state_noise: bool) -> None:
    m = model(name, state_noise)
    z = 30 * torch.randn(2000, m.k, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    p = m.params(z)
    if m.rates == 2:
        assert bool((p["a_fast"] >= 0).all() and (p["a_fast"] <= p["a_slow"]).all())
        assert bool((p["b_fast"] >= p["b_slow"]).all())
    assert bool((p["a_slow"] <= 1).all() and (p["b_slow"] >= 0).all())
    # the inverse map returns the coordinates of a parameter set inside the constraints
    q = {**TWO_RATE, "state_deg": 0.3}
    back = m.params(torch.tensor([m.coordinates(q)], dtype=torch.float64))
    for key in m.free:
        assert float(back[key][0]) == pytest.approx(q[key], rel=1e-9)


@pytest.mark.slow  # over 5 s: CI runs it with pytest -m slow
def test_batched_hessians_equal_each_participants_own() -> None:
    data = _people({**TWO_RATE, "state_deg": 0.0}, 3)
    m = model("two_rate", state_noise=True)
    z = torch.tensor([m.coordinates({**TWO_RATE, "state_deg": 0.2})] * 3, dtype=torch.float64)
    z = z + 0.05 * torch.randn(3, m.k, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    H = hessians(m, z, data)
    for i in range(3):
        # the torch filter, differentiated twice by autograd (the batch's may be the C filter's
        # gradient differenced: within 1e-7 of the largest entry)
        one = torch.autograd.functional.hessian(
            lambda zz, i=i: -loglik(m, zz[None], data.subset(i), eager=True)[0], z[i]
        )
        assert torch.allclose(H[i], one, rtol=1e-7, atol=1e-7 * float(one.abs().max()))


def test_the_fit_is_a_maximum_of_the_likelihood() -> None:
    data = _people(TWO_RATE, 1)
    (fit,) = fit_model(model("two_rate", False), data, 8, torch.Generator().manual_seed(0))
    z = fit.z[None] + 1e-3 * torch.randn(
        64, fit.z.numel(), generator=torch.Generator().manual_seed(1), dtype=torch.float64
    )
    around = loglik(
        fit.model, z, Data(data.y.expand(64, -1), data.e.expand(64, -1), data.mask.expand(64, -1))
    )
    assert float(around.max()) <= fit.loglik + 1e-6
    assert fit.agree >= 2  # several starts end at the same optimum


@pytest.mark.slow  # over 10 s: pytest -m slow (CI runs it)
def test_state_noise_model_recovers_a_noisy_human() -> None:
    """Albert & Shadmehr's model: a human with state noise, its state noise found within its interval."""
    truth = {**TWO_RATE, "state_deg": 0.5}
    data = _people(
        truth, 1, blocks=[(50, 0.0, False), (250, 30.0, False), (20, -30.0, False), (80, 0.0, True)]
    )
    (fit,) = fit_model(model("two_rate", True), data, 4, torch.Generator().manual_seed(0))
    lo, hi = fit.ci95["state_deg"]
    assert lo < 0.5 < hi
    assert fit.least_squares is not None  # the noise-free comparison fit of the same model


@pytest.mark.slow  # over 10 s: pytest -m slow (CI runs it)
def test_flat_direction_is_named() -> None:
    """A human without state noise fitted with it: the state noise is flat at 0 and is named."""
    data = _people(TWO_RATE, 1)
    (fit,) = fit_model(model("two_rate", True), data, 4, torch.Generator().manual_seed(0))
    assert any("flat along" in w and "state_deg" in w for w in fit.warnings), fit.warnings


@pytest.mark.parametrize(
    "truth, want",
    [("one_rate", "one_rate"), ("mcdougle", "two_rate"), ("smith", "two_rate")],
)
def test_model_choice_on_an_abc_protocol(truth: str, want: str) -> None:
    """BIC picks the generating model on a 320-trial A-B-clamp protocol (Smith et al. 2006's
    design; Tanaka et al. 2012: the model can be told where the states' time scales differ)."""
    r = model_choice(ABC, truth, reps=12, seed=3)
    assert r["bic_correct"] >= 10 / 12, r


def test_bootstrap_draws_cover_the_fit() -> None:
    protocol = made_up(ABC, seed=0)
    p = {k: torch.tensor([v], dtype=torch.float64) for k, v in TWO_RATE.items()}
    data = replay(protocol, p, torch.Generator().manual_seed(0))
    (fit,) = fit_model(model("two_rate", False), data, 8, torch.Generator().manual_seed(0))
    person = Participant(path=None, y=data.y[0], e=data.e[0], protocol=protocol, config={})  # type: ignore[arg-type]
    draws, summary = bootstrap(fit, person, 40, torch.Generator().manual_seed(1))
    assert set(draws) == set(PARAM_KEYS) and draws["b_slow"].shape == (40,)
    for key in fit.model.free:
        lo, hi = summary["ci95"][key]
        assert lo <= fit.params[key] <= hi, key
        # the bootstrap's spread and the Wald interval's agree within a factor 2
        wald = (
            (math.log(fit.ci95[key][1]) - math.log(fit.ci95[key][0]))
            if key.startswith("b") or key.startswith("e")
            else None
        )
        if wald is not None:
            boot = math.log(hi) - math.log(lo)
            assert 0.5 < boot / wald < 2.0, (key, boot, wald)


@pytest.mark.slow
def test_recovery_coverage_of_the_wald_intervals() -> None:
    """The recovery study's A-B-clamp cell at McDougle's values, 100 repetitions, seed 0: every
    parameter's 95 % interval covers the truth in 95 % of the repetitions within 3 standard
    errors of a share (3 x 2.2 points), and the mean relative bias is under 5 %."""
    result = cell("abc", "mcdougle", reps=100, seed=0)
    se = math.sqrt(0.95 * 0.05 / 100)
    for key, r in result["params"].items():
        assert abs(r["coverage"] - 0.95) <= 3 * se, (key, r)
        assert abs(r["rel_bias"]) < 0.05, (key, r)


@pytest.mark.slow
def test_recovery_with_a_learning_machine() -> None:
    """Co-adaptation (the machine learning while the person does): the study's cell, 100
    repetitions, seed 0, within 3 standard errors of 95 %."""
    result = cell("coadapt", "mcdougle", reps=100, seed=0)
    se = math.sqrt(0.95 * 0.05 / 100)
    for key, r in result["params"].items():
        assert abs(r["coverage"] - 0.95) <= 3 * se, (key, r)


def test_model_choice_fails_where_the_session_is_too_short() -> None:
    """The limit docs/fit.md states: 60 trials of a 10-degree twist do not show McDougle's two time
    scales, and BIC picks the one-rate model for most such sessions."""
    r = model_choice([(10, 0.0, False), (50, 10.0, False)], "mcdougle", reps=12, seed=3)
    assert r["bic_correct"] <= 0.5, r
