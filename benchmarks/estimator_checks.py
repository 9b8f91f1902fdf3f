"""Two checks behind sentences of docs/estimators.md and docs/reproduction.md.

``python benchmarks/estimator_checks.py bias``: the bias of a baseline estimated from the same
trials, on the Gaussian bandit of tests/test_estimator_family.py (known gradient). Paired: each
replicate's REINFORCE estimate with the optimal baseline minus the unbiased one without a baseline
on the same draws, relative to the true gradient; mean and standard error over the replicates.

``python benchmarks/estimator_checks.py gradient``: the expected gradient at theta = 0 on the real
task for sigma = 0.1 and 0.5 (gamma 0.5), from 2^18 trials each (with the optimal baseline of the
whole batch), with its standard error: the true values that 20-learner sample means estimate.
"""

from __future__ import annotations

import argparse
import math

import torch

from torchcoadapt.engines.chooser import rollout
from torchcoadapt.model.estimators import reinforce
from torchcoadapt.model.humans import IdealHuman
from torchcoadapt.model.policy import RotationPolicy
from torchcoadapt.model.task import ReachTask


def bandit_bias(N: int, replicates: int, seed: int = 0) -> tuple[float, float]:
    """Relative bias (mean, SE) of the same-batch optimal baseline, one-step bandit, D = 2."""
    s, c, offset = 0.5, torch.tensor([1.0, -0.5], dtype=torch.float64), 3.0
    theta = torch.tensor([0.3, 0.2], dtype=torch.float64)
    true = -2 * (theta - c)  # (D,) grad J of J = offset - |theta - c|^2 - 2 s^2
    g = torch.Generator().manual_seed(seed)
    diffs = []
    for _ in range(max(1, replicates // 1000)):
        P = min(1000, replicates)
        a = theta + s * torch.randn(P, N, 2, generator=g, dtype=torch.float64)  # (P, N, 2)
        psi = (a - theta) / s**2  # (P, N, 2)
        ret = offset - (a - c).square().sum(-1)  # (P, N)
        d = reinforce(psi, ret, "optimal").grad - reinforce(psi, ret, "none").grad  # (P, D)
        diffs.append((d / true).mean(-1))  # (P,) relative, averaged over the two elements
    rel = torch.cat(diffs)
    return float(rel.mean()), float(rel.std() / math.sqrt(rel.numel()))


def expected_gradient(sigma: float, trials: int = 2**18, seed: int = 0) -> tuple[float, float]:
    """E[g] at theta = 0 (per radian) and its standard error, the ideal human, gamma 0.5."""
    task = ReachTask().double()
    policy = RotationPolicy(0.0, sigma=(sigma, sigma), population=1).double()
    batch = rollout(
        task, IdealHuman(1), policy, trials, 0.5, torch.Generator().manual_seed(seed), engine="native"
    )
    b = reinforce(batch.psi, batch.ret).baseline  # (1, 1): nearly exact at this many trials
    terms = batch.psi[0, :, 0] * (batch.ret[0] - b[0, 0])  # (N,) per-trial terms of g
    return float(terms.mean()), float(terms.std() / math.sqrt(trials))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("check", choices=["bias", "gradient"])
    p.add_argument("--replicates", type=int, default=200_000)
    args = p.parse_args()
    torch.set_num_threads(1)
    if args.check == "bias":
        for N in (100, 1000):
            mean, se = bandit_bias(N, args.replicates if N == 100 else args.replicates // 10)
            bias = f"{100 * mean:+.3f} % +- {100 * se:.3f} %"
            print(f"N = {N}: the same-batch optimal baseline's relative bias {bias}")
    else:
        for sigma in (0.1, 0.5):
            mean, se = expected_gradient(sigma)
            print(f"sigma = {sigma}: E[g] at theta = 0 = {mean:.4f} +- {se:.4f} per radian")


if __name__ == "__main__":
    main()
