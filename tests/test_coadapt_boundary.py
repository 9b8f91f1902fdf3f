"""The derived stability boundary against runs at N = 20 and N = 100, each with the loop gain of its
own N (:func:`torchcoadapt.coadapt.boundary_runs`, the map's batched population).

The batch clock with a fast single-rate human (B = 1.8, A = 0.99): its boundary lies at a machine lr
of about 0.1, where the machine's estimation noise is small, so that the runs can show the mean
dynamics' boundary. Below it by a margin (0.6 x) the pairs converge: none passes the map's mark and
the tail's mean residual and its alternating part are within 3 standard errors of the noiseless
linearised loop's. Above it by a margin (1.6 x) they diverge: the tail's RMS residual exceeds the
10 deg twist by more than 3 standard errors. Fixed seeds (the map's). On the person's clock the
boundary lies beyond the machine's noise limit at these N (docs/coadaptation.md), so it is not
checked from below there.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from torchcoadapt import conf_dir
from torchcoadapt.coadapt import _mean_recursion, boundary_runs
from torchcoadapt.config.schema import CoadaptConfig, to_config
from torchcoadapt.studies.theory import boundary_machine_lr, person_boundary_machine_lr

pytestmark = pytest.mark.usefixtures("one_thread")


def _cfg(*overrides: str) -> CoadaptConfig:
    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        cfg = compose(config_name="coadapt", overrides=["map.figures_dir=", *overrides])
    config = to_config(cfg, CoadaptConfig)
    assert isinstance(config, CoadaptConfig)
    return config


@pytest.mark.slow
@pytest.mark.parametrize("N", [20, 100])
def test_the_boundary_at_the_runs_own_N_separates_converging_from_diverging_pairs(N: int) -> None:
    cfg = _cfg(
        f"train.trials_per_update={N}",
        "train.updates=24",
        "map.learners=12",
        "map.human_rate=[1.8]",
        "map.divergence_deg=90",
    )
    out = boundary_runs(cfg, [0.6, 1.6], z=3.0)
    assert out["trials_per_update"] == N
    below, above = out["cells"]
    assert below["radius"] < 1 < above["radius"]
    assert below["verdict"] == "converges", below
    assert above["verdict"] == "diverges", above


@pytest.mark.parametrize("timeline", ["batch", "person"])
def test_the_mean_recursion_is_the_linear_loop_and_on_the_boundary_its_radius_is_one(timeline: str) -> None:
    """The recursion the runs are judged against: written out here for the batch clock, and with its
    spectral radius 1 at the derived boundary's lr on either clock."""
    cfg = _cfg(f"train.timeline={timeline}", "train.trials_per_update=20", "train.updates=12")
    G, B, A = 1.8, 0.3, cfg.human.a_slow
    rates = torch.tensor([B], dtype=torch.float64)
    if timeline == "batch":
        edge = float(boundary_machine_lr(rates, "adaptive", G, a=A)[0])
    else:
        edge = float(person_boundary_machine_lr(rates, G, 20, a=A)[0])
    _, rho = _mean_recursion(cfg, B, edge, G)
    assert rho == pytest.approx(1.0, abs=1e-6)
    lin, _ = _mean_recursion(cfg, B, 0.5 * edge, G)
    if timeline == "batch":  # x' = A x + B e, c' = c + alpha G e, e = r - x - c, from 0
        x = c = 0.0
        want = []
        for _ in range(12):
            e = 10.0 - x - c
            x, c = A * x + B * e, c + 0.5 * edge * G * e
            want.append(10.0 - x - c)
        np.testing.assert_allclose(lin.numpy(), want, rtol=1e-12, atol=1e-12)
    else:  # per trial: e_k = r - x - c, x <- A x + B e_k; after 20 trials c <- c + alpha G mean(e)
        x = c = 0.0
        want = []
        for _ in range(12):
            s = 0.0
            for _ in range(20):
                e = 10.0 - x - c
                s += e
                x = A * x + B * e
            c += 0.5 * edge * G * s / 20
            want.append(10.0 - x - c)
        np.testing.assert_allclose(lin.numpy(), want, rtol=1e-10, atol=1e-10)
