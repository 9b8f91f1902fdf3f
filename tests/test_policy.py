"""The rotation policy: its log-density, its autograd score against the paper's closed form."""

from __future__ import annotations

import math

import pytest
import torch

from torchcoadapt.model.policy import RotationPolicy, paper_score, standard_normal
from torchcoadapt.model.scores import per_trial_scores, set_grads
from torchcoadapt.model.task import rotation_matrix


def _random_batch(P: int = 3, N: int = 5, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    theta = torch.rand(P, generator=g, dtype=torch.float64) * 2 * math.pi - math.pi  # (P,)
    x = torch.randn(P, N, 2, generator=g, dtype=torch.float64)  # (P, N, 2)
    a = torch.randn(P, N, 2, generator=g, dtype=torch.float64) * 2  # (P, N, 2)
    return theta, x, a


def test_autograd_score_equals_paper_closed_form() -> None:
    sigma = (0.1, 0.37)  # unequal on purpose: the two terms of the closed form are weighted apart
    theta, x, a = _random_batch()
    policy = RotationPolicy(sigma=sigma, population=theta.shape[0])
    with torch.no_grad():
        policy.theta.copy_(theta)
    score = per_trial_scores(policy, x, a)  # (P, N, 1)
    expected = paper_score(a, x, theta[:, None], sigma)  # (P, N)
    assert score.shape == (3, 5, 1)
    torch.testing.assert_close(score[..., 0], expected, rtol=1e-12, atol=1e-10)


def test_gradcheck_log_prob() -> None:
    theta, x, a = _random_batch(P=2, N=3, seed=1)
    policy = RotationPolicy(sigma=(0.2, 0.5), population=2)
    t = theta.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda th: policy.log_prob(a, x, th), (t,))


def test_log_prob_is_the_gaussian_density_written_out() -> None:
    s1, s2 = 0.1, 0.3
    theta, x, a = _random_batch(seed=2)
    policy = RotationPolicy(sigma=(s1, s2), population=theta.shape[0])
    with torch.no_grad():
        policy.theta.copy_(theta)
    mu = (rotation_matrix(theta)[:, None] @ x[..., None])[..., 0]  # (P, N, 2)
    d = a - mu
    by_hand = -math.log(2 * math.pi * s1 * s2) - 0.5 * (d[..., 0] ** 2 / s1**2 + d[..., 1] ** 2 / s2**2)
    torch.testing.assert_close(policy.log_prob(a, x), by_hand, rtol=1e-13, atol=1e-12)
    assert policy(x).log_prob(a).shape == (3, 5)  # summed over the two axes


def test_mean_rotates_by_minus_theta() -> None:
    policy = RotationPolicy(theta0_deg=30.0)
    x = torch.tensor([[[1.0, 0.0]]], dtype=torch.float64)  # (1, 1, 2) along +x
    mu = policy.mean(x)[0, 0]
    torch.testing.assert_close(
        mu, torch.tensor([math.cos(-math.pi / 6), math.sin(-math.pi / 6)], dtype=torch.float64)
    )


def test_constructor_defaults_and_bad_sigma() -> None:
    policy = RotationPolicy(theta0_deg=0.0, sigma=(0.1, 0.1))
    assert policy.theta.shape == (1,) and float(policy.theta.detach()) == 0.0
    for bad in [(-1.0, 0.1), (0.1, 0.0), (0.1,)]:
        with pytest.raises(ValueError, match="sigma"):
            RotationPolicy(sigma=bad)


def test_sample_adds_sigma_times_the_given_noise() -> None:
    policy = RotationPolicy(theta0_deg=20.0, sigma=(0.1, 0.3), population=2).double()
    x = torch.randn(2, 4, 2, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    eps = torch.randn(2, 4, 2, generator=torch.Generator().manual_seed(6), dtype=torch.float64)
    a = policy.sample(x, eps)
    torch.testing.assert_close(a, policy.mean(x) + torch.tensor([0.1, 0.3], dtype=torch.float64) * eps)
    assert not a.requires_grad


def test_the_matrix_entries_equal_the_matrix_read_off_the_mean() -> None:
    from torch.func import functional_call

    from torchcoadapt.model.scores import mean_matrix

    policy = RotationPolicy(population=3).double()
    theta = torch.tensor([[0.3, -1.2], [2.0, 0.0], [-3.0, 0.7]], dtype=torch.float64)  # per trial
    basis = torch.eye(2, dtype=torch.float64).expand(3, 2, 2, 2)
    read_off = functional_call(policy, {"theta": theta}, (basis,)).mean.mT  # (3, 2, 2, 2)
    assert torch.equal(mean_matrix(policy, {"theta": theta}, (3, 2)), read_off)


def test_standard_normal_uses_only_the_given_generator() -> None:
    like = torch.zeros((), dtype=torch.float64)
    e1 = standard_normal((3, 4, 2), torch.Generator().manual_seed(5), like)
    torch.manual_seed(123)  # the global RNG must not matter
    assert torch.equal(e1, standard_normal((3, 4, 2), torch.Generator().manual_seed(5), like))
    assert e1.shape == (3, 4, 2) and e1.dtype == torch.float64
    assert not torch.equal(e1, standard_normal((3, 4, 2), torch.Generator().manual_seed(6), like))


def test_scores_of_one_learner_do_not_depend_on_another() -> None:
    theta, x, a = _random_batch(P=2, N=4, seed=3)
    policy = RotationPolicy(population=2)
    with torch.no_grad():
        policy.theta.copy_(theta)
    both = per_trial_scores(policy, x, a)
    alone = RotationPolicy(population=1)
    with torch.no_grad():
        alone.theta.copy_(theta[:1])
    torch.testing.assert_close(both[:1], per_trial_scores(alone, x[:1], a[:1]), rtol=0, atol=0)


def test_set_grads_round_trip() -> None:
    policy = RotationPolicy(population=3)
    g = torch.tensor([[1.0], [2.0], [3.0]], dtype=torch.float64)
    set_grads(policy, g)
    assert torch.equal(policy.theta.grad, g[:, 0])
