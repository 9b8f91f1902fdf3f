"""Formulas pinned to their closed forms, each written out here: the machine's step with a rate
and a forgetting, every distortion's matrix at angles other than its default, the human's
per-trial rules on the person's clock (on the torch loop, which needs no C compiler, and on the
kernel where there is one)."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from conftest import compose_config

from torchcoadapt.config.schema import Engine, to_config
from torchcoadapt.engines import native
from torchcoadapt.learning import learning_step
from torchcoadapt.learning.factory import make_learners
from torchcoadapt.learning.step import Ascent, step_machine
from torchcoadapt.model.distortion import distortion_matrix, rotation_matrix
from torchcoadapt.model.noise import trial_seeds
from torchcoadapt.model.task import TaskParams


def test_the_machine_forgets_after_its_step() -> None:
    """``(1 - d)(theta + lr g)``: 1.35 at theta 1, lr 0.5, g 1, d 0.1 (forgetting first: 1.40)."""
    theta = torch.nn.Parameter(torch.tensor([1.0, -2.0], dtype=torch.float64))
    Ascent([theta], lr=0.5, decay=0.1).step(torch.tensor([[1.0], [3.0]], dtype=torch.float64))
    torch.testing.assert_close(
        theta.detach(), torch.tensor([0.9 * 1.5, 0.9 * (-2.0 + 1.5)], dtype=torch.float64)
    )
    assert float(theta[0]) == pytest.approx(1.35, abs=1e-15)


def test_the_machine_step_of_the_learning_step_with_a_rate_per_learner() -> None:
    cfg = to_config(compose_config(["optim.lr=0.5", "optim.decay=0.1", "train.population=2"]))
    learners = make_learners(cfg)
    with torch.no_grad():
        learners.policy.theta.copy_(torch.tensor([1.0, 1.0]))
    learners.lr_scale = torch.tensor([1.0, 2.0], dtype=torch.float64)
    step_machine(learners, torch.tensor([[1.0], [1.0]], dtype=torch.float64))
    want = torch.tensor([0.9 * (1 + 0.5), 0.9 * (1 + 1.0)], dtype=torch.float64)
    torch.testing.assert_close(learners.policy.theta.detach(), want, rtol=0, atol=1e-15)


def _angle(v: torch.Tensor) -> float:
    return math.degrees(math.atan2(float(v[1]), float(v[0])))


@pytest.mark.parametrize("a", [30.0, 45.0, 90.0, 120.0])
def test_the_mirror_keeps_its_axis_and_reverses_its_normal(a: float) -> None:
    D = distortion_matrix(TaskParams(distortion="mirror", mirror_deg=a))
    r = math.radians(a)
    axis = torch.tensor([math.cos(r), math.sin(r)], dtype=torch.float64)
    normal = torch.tensor([-math.sin(r), math.cos(r)], dtype=torch.float64)
    torch.testing.assert_close(D @ axis, axis, rtol=0, atol=1e-15)
    torch.testing.assert_close(D @ normal, -normal, rtol=0, atol=1e-15)
    assert float(torch.linalg.det(D)) == pytest.approx(-1.0, abs=1e-15)


def test_the_mirror_at_45_degrees_swaps_the_axes() -> None:
    D = distortion_matrix(TaskParams(distortion="mirror", mirror_deg=45.0))
    torch.testing.assert_close(
        D, torch.tensor([[0.0, 1.0], [1.0, 0.0]], dtype=torch.float64), rtol=0, atol=1e-15
    )
    D30 = distortion_matrix(TaskParams(distortion="mirror", mirror_deg=30.0))
    s3 = math.sqrt(3) / 2
    torch.testing.assert_close(
        D30, torch.tensor([[0.5, s3], [s3, -0.5]], dtype=torch.float64), rtol=0, atol=1e-15
    )


@pytest.mark.parametrize("bias", [-30.0, 25.0, 170.0])
def test_the_rotation_reports_a_command_at_gamma_at_gamma_minus_the_bias(bias: float) -> None:
    D = distortion_matrix(TaskParams(distortion="rotation", bias_deg=bias))
    for gamma in (0.0, 40.0, -100.0):
        u = torch.tensor([math.cos(math.radians(gamma)), math.sin(math.radians(gamma))], dtype=torch.float64)
        got = _angle(D @ u)
        assert math.remainder(got - (gamma - bias), 360.0) == pytest.approx(0.0, abs=1e-12)
    torch.testing.assert_close(D, rotation_matrix(torch.tensor(math.radians(bias), dtype=torch.float64)))


def test_gain_shear_and_matrix_at_other_values() -> None:
    torch.testing.assert_close(
        distortion_matrix(TaskParams(distortion="gain", gain=[0.5, 2.0])),
        torch.tensor([[0.5, 0.0], [0.0, 2.0]], dtype=torch.float64),
    )
    D = distortion_matrix(TaskParams(distortion="shear", shear=0.3))
    u = torch.tensor([0.2, -1.5], dtype=torch.float64)
    torch.testing.assert_close(D @ u, torch.tensor([0.2 + 0.3 * -1.5, -1.5], dtype=torch.float64))  # x += k y
    torch.testing.assert_close(
        distortion_matrix(TaskParams(distortion="matrix", matrix=[1.0, 2.0, 3.0, 4.0])),
        torch.tensor([[1.0, 2.0], [3.0, 4.0]], dtype=torch.float64),
    )


ENGINES = [
    "generic",
    pytest.param("native", marks=pytest.mark.skipif(not native.available(), reason="no C compiler")),
]


@pytest.mark.parametrize("engine", ENGINES)
def test_the_pg_humans_per_trial_rule(engine: str) -> None:
    """``phi <- (1 - d) phi + lr xi/sigma^2 (R - b)``, ``b <- b + beta (R - b)``, ``b_0 = R_0``,
    trial by trial."""
    cfg = to_config(
        compose_config(
            ["human=pg", "human.decay=0.01", "human.lr=0.2", "train.timeline=person", "train.population=3",
             "train.trials_per_update=12", "optim.lr=0", "seed=11"]
        )
    )  # fmt: skip
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, engine=Engine(engine)))
    learners = make_learners(cfg)
    h = learners.human
    # the exploration xi of each trial, from the seeds the one-trial loop draws: replay the draws
    g = torch.Generator().manual_seed(0)
    g.set_state(learners.generator.get_state())
    xis = []
    for _ in range(12):
        learners.task.draw(3, 1, g)
        seeds = h.noise_seeds(1, g)
        xis.append(h.sigma[:, None] * h.trial_noise(seeds)[1])
        trial_seeds(g, (3, 1), torch.device("cpu"))  # the policy's seeds
    upd = learning_step(learners)
    assert upd is not None
    R, valid = upd.batch.ret.double(), upd.batch.steps > 0
    phi = torch.zeros(3, dtype=torch.float64)
    b = torch.zeros(3, dtype=torch.float64)
    seen = torch.zeros(3, dtype=torch.bool)
    for k in range(12):
        torch.testing.assert_close(upd.met.human_deg[:, k], torch.rad2deg(phi), rtol=1e-9, atol=1e-9)
        bk = torch.where(seen, b, R[:, k])
        new = (1 - h.decay) * phi + h.lr * xis[k][:, 0] / h.sigma**2 * (R[:, k] - bk)
        phi = torch.where(valid[:, k], new, phi)
        b = torch.where(valid[:, k], bk + h.baseline_rate * (R[:, k] - bk), b)
        seen = seen | valid[:, k]
    torch.testing.assert_close(h.phi, phi, rtol=1e-9, atol=1e-12)
