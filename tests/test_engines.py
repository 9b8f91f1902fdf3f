"""Every execution path (``train.engine``) gives the training result of eager float64."""

from __future__ import annotations

import logging
import math
from pathlib import Path

import pytest
import torch
from hydra.errors import ConfigCompositionException

import torchcoadapt.engines.fused as fused
from torchcoadapt.config.schema import ConfigError, Engine, EnvConfig, to_config
from torchcoadapt.engines.chooser import rollout
from torchcoadapt.learning.factory import make_task
from torchcoadapt.model.humans import IdealHuman
from torchcoadapt.model.policy import LinearPolicy, RotationPolicy
from torchcoadapt.model.scores import (
    GaussianStats,
    coefficient_scores,
    mean_jacobian,
    mean_matrix,
    per_trial_scores,
    score_coefficients,
    stats_scores,
    trial_log_prob,
)
from torchcoadapt.train import train

FIELDS = ("psi", "ret", "reward", "steps", "success", "first_error_rad", "path_efficiency", "paths")


def _setup(P: int, dtype: torch.dtype, theta0_deg: float = -3.0, device: str = "cpu") -> tuple:
    task = make_task(EnvConfig()).to(device, dtype)
    human = IdealHuman(P).to(device, dtype)
    policy = RotationPolicy(theta0_deg=theta0_deg, sigma=(0.1, 0.2), population=P).to(device, dtype)
    return task, human, policy


def _stats_by_hand(
    policy: RotationPolicy, x: torch.Tensor, a: torch.Tensor, live: torch.Tensor
) -> GaussianStats:
    """The statistics of steps ``x, a`` (T, P, N, 2), summed where ``live`` (T, P, N)."""
    P = x.shape[1]
    M0 = mean_matrix(policy, {n: p.detach() for n, p in policy.named_parameters()}, (P, 1))  # (P, 1, 2, 2)
    w = live.to(x.dtype)[..., None]
    e = (a - (M0 @ x[..., None])[..., 0]) * w  # (T, P, N, 2)
    return GaussianStats(
        n=live.sum(0),
        see=(e * e).sum(0),
        sex=(e[..., :, None] * x[..., None, :]).sum(0),
        sxx=((x * w)[..., :, None] * x[..., None, :]).sum(0),
        M0=M0,
    )


def test_trial_log_prob_from_statistics_equals_the_sum_of_per_step_log_probs() -> None:
    g = torch.Generator().manual_seed(3)
    T, P, N = 7, 2, 5
    policy = RotationPolicy(theta0_deg=4.0, sigma=(0.1, 0.3), population=P).double()
    x = torch.randn(T, P, N, 2, generator=g, dtype=torch.float64)
    a = torch.randn(T, P, N, 2, generator=g, dtype=torch.float64)
    live = torch.rand(T, P, N, generator=g) < 0.7
    stats = _stats_by_hand(policy, x, a, live)
    for theta_deg in (4.0, -11.0):  # at the parameters the steps were drawn with, and away from them
        theta = torch.full((P, N), math.radians(theta_deg), dtype=torch.float64)
        per_step = torch.stack([policy.log_prob(a[t], x[t], theta) for t in range(T)])  # (T, P, N)
        expected = (per_step * live).sum(0)
        got = trial_log_prob(policy, {"theta": theta}, stats)
        torch.testing.assert_close(got, expected, rtol=1e-12, atol=1e-10)


def test_scores_from_statistics_equal_the_per_step_autograd_scores() -> None:
    g = torch.Generator().manual_seed(4)
    T, P, N = 6, 3, 4
    policy = RotationPolicy(theta0_deg=-7.0, sigma=(0.2, 0.1), population=P).double()
    x = torch.randn(T, P, N, 2, generator=g, dtype=torch.float64)
    a = torch.randn(T, P, N, 2, generator=g, dtype=torch.float64)
    live = torch.rand(T, P, N, generator=g) < 0.8
    expected = sum(per_trial_scores(policy, x[t], a[t]) * live[t, ..., None] for t in range(T))
    got = stats_scores(policy, _stats_by_hand(policy, x, a, live))
    torch.testing.assert_close(got, expected, rtol=1e-12, atol=1e-10)


def test_the_mean_jacobian_by_autograd_is_the_closed_form() -> None:
    """``dR/dtheta`` of the rotation ``(cos, sin, -sin, cos)`` is ``(-sin, cos, -cos, -sin)``; the
    linear machine's entries are its parameters (the identity). The matrix given with the Jacobian
    is the policy's own, bit for bit (the kernels draw the actions with it)."""
    theta = torch.tensor([0.3, -1.2], dtype=torch.float64)
    policy = RotationPolicy(population=2).double()
    with torch.no_grad():
        policy.theta.copy_(theta)
    expected = torch.stack([-theta.sin(), theta.cos(), -theta.cos(), -theta.sin()], -1)[:, None]  # (P, 1, 4)
    M, J = mean_jacobian(policy)
    torch.testing.assert_close(J, expected, rtol=0, atol=1e-15)
    assert torch.equal(M, mean_matrix(policy, {"theta": theta}, (2, 1)))
    linear = LinearPolicy(population=3).double()
    with torch.no_grad():
        linear.M.add_(torch.arange(12, dtype=torch.float64).reshape(3, 2, 2) / 10)
    M, J = mean_jacobian(linear)
    torch.testing.assert_close(J, torch.eye(4, dtype=torch.float64).expand(3, 4, 4), rtol=0, atol=0)
    assert torch.equal(M, mean_matrix(linear, {"M": linear.M.detach()}, (3, 1)))
    assert not M.requires_grad and not J.requires_grad


@pytest.mark.parametrize("kind", ["rotation", "linear"])
def test_scores_from_the_coefficients_equal_the_log_likelihoods_gradient(kind: str) -> None:
    """At the parameters the actions were drawn with, ``K sex`` is :func:`stats_scores`' autograd
    gradient of every trial's log-likelihood (and the per-step autograd scores' sum)."""
    g = torch.Generator().manual_seed(5)
    T, P, N = 7, 3, 5
    policy = (
        RotationPolicy(theta0_deg=-7.0, sigma=(0.2, 0.1), population=P)
        if kind == "rotation"
        else LinearPolicy(sigma=(0.2, 0.1), population=P)
    ).double()
    with torch.no_grad():  # learners apart, away from the identity
        for p in policy.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=g, dtype=torch.float64))
    x = torch.randn(T, P, N, 2, generator=g, dtype=torch.float64)
    a = torch.randn(T, P, N, 2, generator=g, dtype=torch.float64)
    live = torch.rand(T, P, N, generator=g) < 0.8
    stats = _stats_by_hand(policy, x, a, live)
    got = coefficient_scores(score_coefficients(policy), stats.sex)
    torch.testing.assert_close(got, stats_scores(policy, stats), rtol=1e-12, atol=1e-10)
    expected = sum(per_trial_scores(policy, x[t], a[t]) * live[t, ..., None] for t in range(T))
    torch.testing.assert_close(got, expected, rtol=1e-12, atol=1e-10)


@pytest.mark.parametrize(("dtype", "rtol"), [(torch.float64, 1e-11), (torch.float32, 1e-4)])
def test_fused_rollout_simulates_the_generic_loops_trials(dtype: torch.dtype, rtol: float) -> None:
    """Same draws, same trials; only the rounding of the scores' sums differs."""
    out = {}
    for engine in ("generic", "eager"):
        task, human, policy = _setup(3, dtype)
        g = torch.Generator().manual_seed(1)
        out[engine] = rollout(task, human, policy, 40, 0.5, g, check_every=4, record=3, engine=engine)
    assert out["generic"].psi.abs().max() > 1  # a non-trivial score
    for name in FIELDS:
        ref, got = getattr(out["generic"], name), getattr(out["eager"], name)
        if ref.dtype.is_floating_point:
            scale = ref.abs().max().clamp_min(1)  # psi sums terms of either sign: compare to its scale
            torch.testing.assert_close(got, ref, rtol=0, atol=rtol * float(scale), msg=name)
        else:
            assert torch.equal(got, ref), name


@pytest.mark.parametrize(
    ("engine", "rtol"), [("eager", 1e-11), pytest.param("compiled", 1e-9, marks=pytest.mark.slow)]
)
def test_a_compacted_batch_simulates_the_generic_loops_trials(monkeypatch, engine: str, rtol: float) -> None:
    """With the batch compacted (once half have ended, from any size), still the same trials."""
    monkeypatch.setattr(fused, "COMPACT_MIN", 0)
    sizes: list[int] = []
    block = fused.run_block
    monkeypatch.setattr(fused, "run_block", lambda c, *a: sizes.append(a[5][0].shape[0]) or block(c, *a))
    out = {}
    for e in ("generic", engine):
        task, human, policy = _setup(3, torch.float64)
        out[e] = rollout(
            task, human, policy, 40, 0.5, torch.Generator().manual_seed(8), check_every=4, engine=e
        )
    assert sizes[0] == 120 and min(sizes) < 60  # the batch did shrink
    for name in FIELDS[:-1]:  # no paths: recording keeps the batch whole
        ref, got = getattr(out["generic"], name), getattr(out[engine], name)
        if ref.dtype.is_floating_point:
            scale = ref.abs().max().clamp_min(1)
            torch.testing.assert_close(got, ref, rtol=0, atol=rtol * float(scale), msg=name)
        else:
            assert torch.equal(got, ref), name
    if engine == "compiled":
        assert not fused._COMPILE_FAILED


def test_the_generic_loop_adds_each_trials_counter_noise(monkeypatch) -> None:
    """``a_t = M(theta) x_t + sigma eps_t(seeds)``, the seeds drawn once, right after the human's begin."""
    import torchcoadapt.engines.generic as rollout_module
    from torchcoadapt.model.noise import gaussian_pairs, trial_seeds

    actions: list[torch.Tensor] = []
    sample = RotationPolicy.sample

    def spy(self: RotationPolicy, x: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
        actions.append(x)
        return sample(self, x, eps)

    monkeypatch.setattr(RotationPolicy, "sample", spy)
    task, human, policy = _setup(2, torch.float64)
    g = torch.Generator().manual_seed(9)
    out = rollout_module.generic_rollout(task, human, policy, 5, 0.5, g, record=5)
    g = torch.Generator().manual_seed(9)
    task.reset(2, 5, g)
    seeds = trial_seeds(g, (2, 5), torch.device("cpu"))
    a0 = policy.mean(actions[0]) + policy.sigma * gaussian_pairs(seeds, 0, torch.float64)
    live = out.steps > 0
    moved = (out.paths[1] - out.paths[0]) / task.params.dt  # learner 0's first step, unclamped here
    assert live[0].any()
    torch.testing.assert_close(moved[live[0]], a0[0][live[0]], rtol=1e-12, atol=1e-12)


def test_step_hooks_run_the_generic_loop_on_the_same_trials() -> None:
    seen: list[int] = []
    out = {}
    for hooks in ((), (lambda t, score, r, live: seen.append(t),)):
        task, human, policy = _setup(2, torch.float64)
        g = torch.Generator().manual_seed(5)
        out[bool(hooks)] = rollout(task, human, policy, 16, 0.5, g, step_hooks=hooks, engine="eager")
    assert seen == list(range(len(seen))) and len(seen) >= int(out[True].steps.max())
    torch.testing.assert_close(out[True].psi, out[False].psi, rtol=1e-11, atol=1e-11)
    assert torch.equal(out[True].steps, out[False].steps)


def test_the_fused_loop_uses_the_humans_own_speed() -> None:
    out = {}
    for engine in ("generic", "eager"):
        task, _, policy = _setup(2, torch.float64)
        human = IdealHuman(2, v_max=0.6).double()
        out[engine] = rollout(task, human, policy, 8, 0.5, torch.Generator().manual_seed(6), engine=engine)
    assert torch.equal(out["eager"].steps, out["generic"].steps)
    torch.testing.assert_close(out["eager"].ret, out["generic"].ret, rtol=1e-12, atol=1e-12)


def test_only_the_ideal_human_and_the_rotation_policy_are_fused() -> None:
    class Other(IdealHuman):
        pass

    assert fused.fusable(IdealHuman(), RotationPolicy())
    assert not fused.fusable(Other(), RotationPolicy())


SMALL = ["train.updates=4", "train.trials_per_update=16", "train.population=3", "train.check_every=4"]
QUIET = ["log.tensorboard=false", "log.figure_every=0", "log.progress=false", "policy.theta0_deg=-4"]


def _theta(make_cfg, tmp_path: Path, *overrides: str) -> torch.Tensor:
    cfg = make_cfg(*SMALL, *QUIET, *overrides)
    run = tmp_path / "_".join(o.replace("=", "-") for o in overrides)
    return torch.tensor(train(cfg, run)["theta_deg_per_learner"], dtype=torch.float64)


# Tolerances on the final theta (degrees) against eager float64, 4 updates of 3 x 16 trials on
# the same trials: float64 paths differ by rounding only (and native's log/sin/cos by a few
# units in the last place); float32 rounds the simulation at ~1e-7 relative, which reaches theta
# through the scores (measured: 2.4e-4 deg).
TOL_DEG = {"float64": 1e-9, "float32": 2e-3}


@pytest.mark.parametrize(
    ("engine", "dtype"),
    [
        ("generic", "float64"),
        ("eager", "float32"),
        ("generic", "float32"),
        ("native", "float64"),
        ("native", "float32"),
    ],
)
def test_every_eager_path_trains_to_the_result_of_eager_float64(
    make_cfg, tmp_path: Path, engine, dtype
) -> None:
    ref = _theta(make_cfg, tmp_path, "train.engine=eager", "dtype=float64")
    got = _theta(make_cfg, tmp_path, f"train.engine={engine}", f"dtype={dtype}")
    assert (ref + 4).abs().max() > 1e-3  # the runs did learn something
    torch.testing.assert_close(got, ref, rtol=0, atol=TOL_DEG[dtype])


@pytest.mark.slow
@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_compiled_engine_trains_to_the_result_of_eager_float64(make_cfg, tmp_path: Path, dtype: str) -> None:
    """Compiled code rounds differently from eager (~1e-6 relative in float32, ~1e-15 in float64)."""
    ref = _theta(make_cfg, tmp_path, "train.engine=eager", "dtype=float64")
    got = _theta(make_cfg, tmp_path, "train.engine=compiled", f"dtype={dtype}")
    assert not fused._COMPILE_FAILED, "torch.compile failed on this machine; the run fell back to eager"
    torch.testing.assert_close(got, ref, rtol=0, atol=TOL_DEG[dtype])


def test_a_failed_compile_falls_back_to_eager_with_a_warning(monkeypatch, caplog) -> None:
    def broken(*args, **kwargs):
        raise RuntimeError("no compiler here")

    monkeypatch.setattr(fused, "_COMPILED", broken)
    monkeypatch.setattr(fused, "_COMPILE_FAILED", False)
    out = {}
    with caplog.at_level(logging.WARNING, logger="torchcoadapt.engines.fused"):
        for engine in ("compiled", "eager"):
            task, human, policy = _setup(2, torch.float64)
            out[engine] = rollout(
                task, human, policy, 8, 0.5, torch.Generator().manual_seed(2), engine=engine
            )
    assert "running eager instead" in caplog.text
    assert torch.equal(out["compiled"].psi, out["eager"].psi)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")
@pytest.mark.parametrize("engine", ["eager", "compiled", "native", "generic"])
def test_cuda_engines_match_cuda_eager(engine: str) -> None:
    out = {}
    for e in ("eager", engine):
        task, human, policy = _setup(4, torch.float64, device="cuda")
        g = torch.Generator(device="cuda").manual_seed(7)
        out[e] = rollout(task, human, policy, 32, 0.5, g, engine=e)
    assert out[engine].psi.device.type == "cuda"
    torch.testing.assert_close(out[engine].psi, out["eager"].psi, rtol=1e-9, atol=1e-9)
    assert torch.equal(out[engine].steps, out["eager"].steps)


@pytest.mark.parametrize("engine", [e.value for e in Engine])
def test_every_engine_option_composes(make_cfg, engine: str) -> None:
    assert to_config(make_cfg(f"train.engine={engine}")).train.engine == engine


def test_an_unknown_engine_is_refused_when_the_config_is_composed(make_cfg) -> None:
    with pytest.raises((ConfigError, ConfigCompositionException), match=r"train\.engine=turbo"):
        to_config(make_cfg("train.engine=turbo"))
