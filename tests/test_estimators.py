"""Table 1's estimator: against a plain loop, and unbiased on the real task."""

from __future__ import annotations

import math

import pytest
import torch

from torchcoadapt.engines.chooser import rollout
from torchcoadapt.model.estimators import baseline, optimal_baseline, reinforce
from torchcoadapt.model.humans import IdealHuman
from torchcoadapt.model.policy import RotationPolicy
from torchcoadapt.model.task import ReachTask


def _table1_loop(
    psi: list[list[list[float]]], ret: list[list[float]]
) -> tuple[list[list[float]], list[list[float]]]:
    """Table 1 in Python floats: for every learner p and element h, b_h then g_h."""
    gs, bs = [], []
    for p in range(len(psi)):
        n, d = len(psi[p]), len(psi[p][0])
        g_p, b_p = [], []
        for h in range(d):
            num = sum(psi[p][k][h] ** 2 * ret[p][k] for k in range(n)) / n
            den = sum(psi[p][k][h] ** 2 for k in range(n)) / n
            b = num / den
            g_p.append(sum(psi[p][k][h] * (ret[p][k] - b) for k in range(n)) / n)
            b_p.append(b)
        gs.append(g_p)
        bs.append(b_p)
    return gs, bs


def test_reinforce_matches_a_plain_loop_of_table_1() -> None:
    g = torch.Generator().manual_seed(0)
    psi = torch.randn(3, 7, 4, generator=g, dtype=torch.float64)  # (P, N, D)
    ret = torch.randn(3, 7, generator=g, dtype=torch.float64)  # (P, N)
    est = reinforce(psi, ret, "optimal")
    g_loop, b_loop = _table1_loop(psi.tolist(), ret.tolist())
    torch.testing.assert_close(est.grad, torch.tensor(g_loop, dtype=torch.float64), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(
        est.baseline, torch.tensor(b_loop, dtype=torch.float64), rtol=1e-12, atol=1e-12
    )


def test_baselines_mean_and_none() -> None:
    g = torch.Generator().manual_seed(1)
    psi = torch.randn(2, 5, 3, generator=g, dtype=torch.float64)
    ret = torch.randn(2, 5, generator=g, dtype=torch.float64)
    none = reinforce(psi, ret, "none")
    torch.testing.assert_close(none.grad, (psi * ret[..., None]).mean(1))
    mean = reinforce(psi, ret, "mean")
    torch.testing.assert_close(mean.grad, (psi * (ret - ret.mean(1, keepdim=True))[..., None]).mean(1))
    with pytest.raises(ValueError, match="allowed: optimal, mean, none"):
        baseline(psi, ret, "median")


def test_one_trial_gives_exactly_zero() -> None:
    psi = torch.tensor([[[2.0, -3.0]]], dtype=torch.float64)  # (1, 1, 2)
    ret = torch.tensor([[0.7]], dtype=torch.float64)
    est = reinforce(psi, ret, "optimal")
    assert torch.equal(est.grad, torch.zeros(1, 2, dtype=torch.float64))
    torch.testing.assert_close(est.baseline, torch.full((1, 2), 0.7, dtype=torch.float64))


def test_all_zero_scores_give_a_finite_zero_baseline() -> None:
    psi = torch.zeros(1, 4, 1, dtype=torch.float64)
    ret = torch.zeros(1, 4, dtype=torch.float64)
    assert torch.equal(optimal_baseline(psi, ret), torch.zeros(1, 1, dtype=torch.float64))


def test_shapes_are_checked() -> None:
    with pytest.raises(ValueError, match=r"psi \(P, N, D\)"):
        reinforce(torch.zeros(3, 4), torch.zeros(3, 4))


def _expected_return_fd(theta_deg: float, trials: int, h: float, seed: int) -> tuple[float, float]:
    """d E[R] / d theta by central differences with common random numbers, and its standard error."""
    task = ReachTask().double()
    rets = []
    for sign in (+1, -1):
        policy = RotationPolicy(theta0_deg=theta_deg + math.degrees(sign * h)).double()
        out = rollout(task, IdealHuman(1), policy, trials, 0.5, torch.Generator().manual_seed(seed))
        rets.append(out.ret[0])
    diff = (rets[0] - rets[1]) / (2 * h)  # (N,) per-trial pathwise differences
    return float(diff.mean()), float(diff.std() / math.sqrt(trials))


@pytest.mark.slow
@pytest.mark.parametrize("theta_deg", [0.0, -20.0])
def test_estimator_is_unbiased_on_the_real_task(theta_deg: float) -> None:
    """The mean of g over many learners agrees with finite differences within 4 standard errors."""
    P, N = 100, 200
    true_g, true_se = _expected_return_fd(theta_deg, trials=20000, h=1e-3, seed=11)
    task = ReachTask().double()
    policy = RotationPolicy(theta0_deg=theta_deg, population=P).double()
    out = rollout(task, IdealHuman(P), policy, N, 0.5, torch.Generator().manual_seed(12))
    grads = {kind: reinforce(out.psi, out.ret, kind).grad[:, 0] for kind in ("optimal", "mean", "none")}
    g = grads["optimal"]  # (P,) independent estimates
    se = math.sqrt(float(g.var()) / P + true_se**2)
    assert abs(true_g) > 10 * se  # the check has power: the gradient is far from 0 at these theta
    assert abs(float(g.mean()) - true_g) < 4 * se, (float(g.mean()), true_g, se)
    # Theory: the optimal baseline minimises the variance; none is the worst here.
    assert float(grads["optimal"].var()) <= float(grads["none"].var())
    assert float(grads["mean"].var()) <= float(grads["none"].var())
