"""Angles wrapped where they are summarised: the circular mean and spread, and a run in which one
learner slips a full turn."""

from __future__ import annotations

import math

import pytest
import torch

from torchcoadapt.run.metrics import circular_mean_deg, circular_std_deg, wrap_deg
from torchcoadapt.train import train


def test_wrap_is_to_minus_180_exclusive_180_inclusive() -> None:
    x = torch.tensor([0.0, 180.0, -180.0, 540.0, 190.0, -190.0, 358.4, -721.0], dtype=torch.float64)
    want = torch.tensor([0.0, 180.0, 180.0, 180.0, -170.0, 170.0, -1.6, -1.0], dtype=torch.float64)
    torch.testing.assert_close(wrap_deg(x), want, rtol=0, atol=1e-12)


def test_a_full_turn_is_no_spread() -> None:
    x = torch.tensor([-10.0, 350.0, -370.0], dtype=torch.float64)
    assert float(circular_mean_deg(x)) == pytest.approx(-10.0, abs=1e-12)
    assert float(circular_std_deg(x)) == pytest.approx(0.0, abs=1e-6)


def test_for_a_small_spread_the_circular_statistics_are_the_linear_ones() -> None:
    g = torch.Generator().manual_seed(0)
    x = -10.0 + 2.0 * torch.randn(64, 8, generator=g, dtype=torch.float64)  # (64, 8): 64 populations of 8
    # the means differ at third order in the spread: under 0.005 deg at 2 deg
    torch.testing.assert_close(circular_mean_deg(x, 1), x.mean(1), rtol=0, atol=5e-3)
    # sqrt(-2 ln R) = sigma (1 + O(sigma^2)): at sigma 2 deg the relative difference is below 1e-3
    torch.testing.assert_close(circular_std_deg(x, 1), x.std(1), rtol=1e-3, atol=0)
    assert float(circular_std_deg(torch.tensor([5.0]))) == 0.0  # one angle: no spread


def test_the_circular_mean_is_atan2_of_the_mean_sine_and_cosine() -> None:
    x = torch.tensor([170.0, -170.0, 175.0], dtype=torch.float64)
    r = torch.deg2rad(x)
    want = math.degrees(math.atan2(float(r.sin().mean()), float(r.cos().mean())))
    assert float(circular_mean_deg(x)) == pytest.approx(want, abs=1e-12)
    assert abs(want) > 170  # near the cut, where a linear mean (58.3) is meaningless


def test_a_learner_that_slips_a_full_turn_leaves_the_summary_meaningful(make_cfg, tmp_path) -> None:
    cfg = make_cfg(
        "human=ideal", "optim.lr=0.6", "train.trials_per_update=20", "train.population=8",
        "train.updates=30", "log.tensorboard=false", smoke=False,
    )  # fmt: skip
    summary = train(cfg, tmp_path)
    per_learner = torch.tensor(summary["theta_deg_per_learner"], dtype=torch.float64)
    assert float(per_learner.abs().max()) > 300  # one learner slipped a turn: its history stays unwrapped
    # the machine's compensation as logged per update (update_scalars): on the circle, near the optimum
    comp = summary["curves"]["machine/compensation_deg"]
    assert abs(comp[-1] - 10.0) < 4.0  # a linear mean would be off by 360/8 = 45 deg
    assert abs(float(circular_mean_deg(per_learner)) + 10.0) < 4.0
    assert float(circular_std_deg(per_learner)) < 10.0 < 100.0 < float(per_learner.std())
