"""Policy-gradient estimators as plain functions of tensors.

Inputs per learner and trial ``k``: the score sum ``psi_k = sum_t grad_theta log pi(A_t | x_t)``
(P, N, D) and the discounted return ``R_k = sum_l gamma^l r_l`` (P, N). ``<.>`` is the mean over
the ``N`` trials of a learner.

Episodic REINFORCE with the per-element optimal baseline (the paper's Table 1, after Peters &
Schaal 2008, "Reinforcement learning of motor skills with policy gradients", eq. 11-12)::

    b_h = < psi_kh^2 R_k > / < psi_kh^2 >
    g_h = < psi_kh (R_k - b_h) >

With one trial, ``b_h = R_k`` and ``g = 0``: an update needs two or more trials.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import torch
from torch import Tensor


class Baseline(str, Enum):
    """The baseline ``b`` subtracted from each return; compares equal to its name."""

    optimal = "optimal"
    mean = "mean"
    none = "none"


BASELINES: tuple[str, ...] = tuple(b.value for b in Baseline)


@dataclass
class Estimate:
    """A gradient estimate per learner."""

    grad: Tensor  # (P, D) g
    baseline: Tensor  # (P, D) b


def _check(psi: Tensor, ret: Tensor) -> None:
    if psi.dim() != 3 or ret.dim() != 2 or psi.shape[:2] != ret.shape:
        raise ValueError(
            f"expected psi (P, N, D) and ret (P, N), got {tuple(psi.shape)} and {tuple(ret.shape)}"
        )


def optimal_baseline(psi: Tensor, ret: Tensor) -> Tensor:
    """``b_h = <psi_kh^2 R_k> / <psi_kh^2>`` (P, D), the variance-minimising constant per element."""
    _check(psi, ret)
    w = psi.square()  # (P, N, D)
    num = (w * ret[..., None]).mean(1)  # (P, D)
    den = w.mean(1)  # (P, D)
    # den = 0 only when every trial's score is 0 (e.g. every trial began inside its target):
    # then g = 0 for any b, and b = 0 is reported instead of 0/0.
    return torch.where(den > 0, num / den.clamp_min(torch.finfo(den.dtype).tiny), 0.0)


def baseline(psi: Tensor, ret: Tensor, kind: Baseline | str) -> Tensor:
    """The baseline ``b`` (P, D) of the given kind: ``optimal``, ``mean`` (``<R_k>``) or ``none`` (0)."""
    _check(psi, ret)
    if kind == "optimal":
        return optimal_baseline(psi, ret)
    if kind == "mean":
        return ret.mean(1, keepdim=True).expand(-1, psi.shape[2])  # (P, D)
    if kind == "none":
        return torch.zeros(psi.shape[0], psi.shape[2], dtype=psi.dtype, device=psi.device)
    raise ValueError(f"unknown baseline {kind!r}; allowed: {', '.join(BASELINES)}")


def reinforce(psi: Tensor, ret: Tensor, kind: Baseline | str = "optimal") -> Estimate:
    """Episodic REINFORCE, ``g_h = <psi_kh (R_k - b_h)>`` (P, D), Table 1 of the paper."""
    b = baseline(psi, ret, kind)  # (P, D)
    g = (psi * (ret[..., None] - b[:, None, :])).mean(1)  # (P, D)
    return Estimate(grad=g, baseline=b)
