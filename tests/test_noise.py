"""The counter-based noise: exact integer hashing, and N(0, I) draws within stated standard errors."""

from __future__ import annotations

import math

import torch

from torchcoadapt.model.noise import (
    MASK32,
    gaussian,
    gaussian_pairs,
    hash32,
    step_words,
    trial_seeds,
    uniforms,
)


def _hash_by_hand(x: int) -> int:
    """The hash on Python ints, wrapping at 32 bits as C's uint32_t does."""
    x ^= x >> 16
    x = (x * 0x21F0AAAD) & MASK32
    x ^= x >> 15
    x = (x * 0x735A2D97) & MASK32
    return x ^ (x >> 15)


def _draws(trials: int = 4096, steps: int = 256, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    seeds = trial_seeds(torch.Generator().manual_seed(seed), (trials,), torch.device("cpu"))
    pairs = [gaussian(seeds[0], seeds[1], t, torch.float64) for t in range(steps)]
    return torch.stack([p[0] for p in pairs]), torch.stack([p[1] for p in pairs])  # (T, trials) each


def test_the_hash_is_exact_32_bit_arithmetic_on_int64_tensors() -> None:
    g = torch.Generator().manual_seed(1)
    x = torch.randint(0, 2**32, (1000,), generator=g, dtype=torch.int64)
    x[:3] = torch.tensor([0, 1, MASK32])
    got = hash32(x)
    assert got.dtype == torch.int64 and int(got.min()) >= 0 and int(got.max()) <= MASK32
    assert got.tolist() == [_hash_by_hand(v) for v in x.tolist()]
    assert hash32(12345) == _hash_by_hand(12345)
    assert step_words(7) == (_hash_by_hand(15), _hash_by_hand(16))


def test_the_hash_is_one_to_one_on_a_run_of_inputs() -> None:
    out = hash32(torch.arange(2**18, dtype=torch.int64))
    assert out.unique().numel() == 2**18


def test_uniforms_are_exact_multiples_of_2_to_the_minus_24_shared_by_both_dtypes() -> None:
    seeds = trial_seeds(torch.Generator().manual_seed(2), (50_000,), torch.device("cpu"))
    u64 = uniforms(seeds[0], seeds[1], 3, torch.float64)
    u32 = uniforms(seeds[0], seeds[1], 3, torch.float32)
    for a, b in zip(u64, u32, strict=True):
        assert torch.equal(a, b.double())
        assert torch.equal(a * 2**24, (a * 2**24).round())
    assert float(u64[0].min()) > 0 and float(u64[0].max()) < 1  # u_1 in (0, 1): log u_1 finite
    assert float(u64[1].min()) >= 0 and float(u64[1].max()) < 1


def test_a_trials_noise_depends_only_on_its_seeds_and_the_step() -> None:
    seeds = trial_seeds(torch.Generator().manual_seed(3), (3, 7), torch.device("cpu"))
    full = gaussian_pairs(seeds, 11, torch.float64)  # (3, 7, 2)
    pick = torch.tensor([5, 0, 2])
    part = gaussian_pairs(seeds[:, 1, pick], 11, torch.float64)  # other trials gone, order changed
    assert torch.equal(part, full[1, pick])
    per_trial_t = gaussian(seeds[0], seeds[1], torch.full((3, 7), 11, dtype=torch.int64), torch.float64)
    assert torch.equal(torch.stack(per_trial_t, -1), full)
    assert not torch.equal(gaussian_pairs(seeds, 12, torch.float64), full)


def test_draws_have_mean_0_variance_1_and_normal_quantiles_within_4_standard_errors() -> None:
    ex, ey = _draws()
    for z in (ex.flatten(), ey.flatten()):
        n = z.numel()  # 2^20
        assert abs(float(z.mean())) < 4 / math.sqrt(n)
        assert abs(float(z.var()) - 1) < 4 * math.sqrt(2 / n)
        # fourth moment of N(0, 1) is 3, its sample SE sqrt((105 - 9) / n)
        assert abs(float((z**4).mean()) - 3) < 4 * math.sqrt(96 / n)
        # Kolmogorov-Smirnov distance to the normal CDF below its 0.1 % critical value
        s = z.sort().values
        cdf = 0.5 * (1 + torch.erf(s / math.sqrt(2)))
        i = torch.arange(1, n + 1, dtype=torch.float64)
        ks = float(torch.maximum(i / n - cdf, cdf - (i - 1) / n).max())
        assert ks < 1.95 / math.sqrt(n)


def test_draws_are_uncorrelated_across_axes_steps_and_trials_within_4_standard_errors() -> None:
    ex, ey = _draws(seed=4)  # (T, trials)
    pairs = {
        "x with y": (ex, ey),
        "step t with t + 1": (ex[:-1], ex[1:]),
        "y at t with x at t + 1": (ey[:-1], ex[1:]),
        "trial i with i + 1": (ex[:, :-1], ex[:, 1:]),
        "x^2 with y^2 (dependence beyond correlation)": (ex**2 - 1, ey**2 - 1),
    }
    for name, (a, b) in pairs.items():
        a, b = a.flatten(), b.flatten()
        r = float(((a - a.mean()) * (b - b.mean())).mean() / (a.std() * b.std()))
        assert abs(r) < 4 / math.sqrt(a.numel()), name


def test_different_seeds_give_different_streams() -> None:
    a, _ = _draws(trials=64, steps=32, seed=5)
    b, _ = _draws(trials=64, steps=32, seed=6)
    assert not torch.equal(a, b)
    assert a.unique().numel() == a.numel()  # no repeated draw among 2 048
