"""Per-trial score functions ``grad_theta log pi(a_t | x_t)`` by autograd.

Every parameter of a policy carries the learner dim first, ``(P, ...)``. For scores the
parameters are replaced by per-trial copies ``(P, N, ...)`` (leaves that require grad) through
:func:`torch.func.functional_call`; since each trial's log-probability depends only on its own
copy, **one** backward of the summed log-probability yields every trial's score at once.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.func import functional_call


def parameter_size(module: nn.Module) -> int:
    """``D``: the parameter elements per learner, all of ``module``'s parameters flattened."""
    return sum(p[0].numel() for p in module.parameters())


def per_trial_scores(policy: nn.Module, x: Tensor, a: Tensor) -> Tensor:
    """``psi_t = grad_theta log pi_theta(a_t | x_t)`` for each trial, ``(P, N, D)``.

    ``policy(x, **params)`` must return a distribution whose ``log_prob(a)`` is ``(P, N)`` and
    must broadcast a per-trial parameter copy ``(P, N, ...)`` as it does a ``(P, ...)`` one.
    ``x``, ``a``: (P, N, 2).
    """
    P, N = a.shape[:2]
    copies = {
        name: p.detach().unsqueeze(1).expand(P, N, *p.shape[1:]).clone().requires_grad_(True)
        for name, p in policy.named_parameters()
    }  # name -> (P, N, ...)
    with torch.enable_grad():
        logp = functional_call(policy, copies, (x,)).log_prob(a)  # (P, N)
        grads = torch.autograd.grad(logp.sum(), list(copies.values()))
    return torch.cat([g.reshape(P, N, -1) for g in grads], dim=-1)  # (P, N, D)


def set_grads(module: nn.Module, g: Tensor) -> None:
    """Store a flat per-learner gradient ``g`` (P, D) as ``.grad`` of ``module``'s parameters."""
    offset = 0
    for p in module.parameters():
        size = p[0].numel()
        p.grad = g[:, offset : offset + size].reshape(p.shape).to(p.dtype).clone()
        offset += size
    if offset != g.shape[1]:
        raise ValueError(f"gradient has {g.shape[1]} elements per learner, the module {offset}")
