"""Distortions of the device: what the joystick does to the intended command, ``x = D u``.

``env.distortion`` names one; its parameters are fields of
:class:`~torchcoadapt.model.task.TaskParams`. Each ``D`` is a 2 x 2 matrix, and each has an
optimum for the machine (the mean's matrix ``M`` that makes the screen motion ``M D u`` go where
the human aims):

=========  ============================================  ==============================================
name       ``D``                                         optimum
=========  ============================================  ==============================================
rotation   ``R(b) = [[cos b, sin b], [-sin b, cos b]]``  rotation machine ``theta* = -b``;
           (``b = bias_deg``; it rotates by ``-b``)      linear ``M* = R(-b)``
gain       ``diag(g_x, g_y)`` (``gain``)                 linear ``M* = c diag(1/g_x, 1/g_y)``;
                                                         rotation ``theta* = 0`` (for g_x, g_y > 0)
mirror     ``[[cos 2a, sin 2a], [sin 2a, -cos 2a]]``:    linear ``M* = D`` (a reflection is its own
           the reflection about the axis at ``a``        inverse); no rotation undoes it (below)
           (``mirror_deg``; 90: left-right reversal)
shear      ``[[1, k], [0, 1]]`` (``shear``: x += k y)    linear ``M* = c [[1, -k], [0, 1]]``
matrix     ``[[m11, m12], [m21, m22]]`` (``matrix``)     linear ``M* = c D^-1`` (``D`` invertible)
=========  ============================================  ==============================================

``c`` is the gain rule of the linear machine
(:meth:`~torchcoadapt.model.policy.LinearPolicy.project`): its matrix keeps ``|M|_F = sqrt 2``,
so ``c = sqrt 2 / |D^-1|_F`` (``c = 1`` for a rotation or a mirror). The reward is the cosine of
the motion with the target direction: it identifies the direction of ``M D``, not its scale, so
every ``c D^-1`` with ``c > 0`` undoes the distortion alike.

A rotation machine ``R(theta)`` cannot undo a mirror: ``R(theta) D`` is a reflection for every
``theta``, which sends all but two directions (those along its own axis) somewhere else; over
evenly spread directions the mean absolute error of a reflection is 90 degrees whatever its
axis (:func:`direction_error_deg`).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import Protocol

import torch
from torch import Tensor


class TaskParams(Protocol):
    """The distortion's fields of :class:`torchcoadapt.model.task.TaskParams` (it builds its twist here)."""

    distortion: str
    bias_deg: float
    gain: Sequence[float]
    mirror_deg: float
    shear: float
    matrix: Sequence[float]


DISTORTIONS = ("rotation", "gain", "mirror", "shear", "matrix")
"""The names ``env.distortion`` allows."""

DISTORTION_KEYS = ("bias_deg", "gain", "mirror_deg", "shear", "matrix")
"""The fields of :class:`TaskParams` that parameterise a distortion (with ``distortion``, ``clamp``)."""


def rotation_matrix(angle: Tensor) -> Tensor:
    """The paper's matrix ``R(angle) = [[cos, sin], [-sin, cos]]``: it rotates a vector by ``-angle``.

    ``angle`` of any shape ``S`` gives ``(*S, 2, 2)``.
    """
    c, s = torch.cos(angle), torch.sin(angle)
    return torch.stack([torch.stack([c, s], -1), torch.stack([-s, c], -1)], -2)


def distortion_matrix(p: TaskParams) -> Tensor:
    """``D`` (2, 2) float64 of the task's distortion (table above)."""
    name = p.distortion
    if name == "rotation":
        return rotation_matrix(torch.tensor(math.radians(p.bias_deg), dtype=torch.float64))
    if name == "gain":
        gx, gy = (float(g) for g in p.gain)
        return torch.tensor([[gx, 0.0], [0.0, gy]], dtype=torch.float64)
    if name == "mirror":
        a = 2 * math.radians(p.mirror_deg)
        return torch.tensor([[math.cos(a), math.sin(a)], [math.sin(a), -math.cos(a)]], dtype=torch.float64)
    if name == "shear":
        return torch.tensor([[1.0, float(p.shear)], [0.0, 1.0]], dtype=torch.float64)
    if name == "matrix":
        return torch.tensor([float(m) for m in p.matrix], dtype=torch.float64).reshape(2, 2)
    raise ValueError(f"distortion must be one of {', '.join(DISTORTIONS)}, got {name!r}")


def linear_optimum(D: Tensor) -> Tensor:
    """The linear machine's optimum ``M* = c D^-1`` (2, 2) under its gain rule ``|M|_F = sqrt 2``."""
    inv = torch.linalg.inv(D)
    return inv * (math.sqrt(2.0) / torch.linalg.matrix_norm(inv))


def rotation_optimum_deg(D: Tensor, directions: int = 360) -> float:
    """The rotation machine's best ``theta`` (degrees) against ``D``: the one with the least mean
    absolute direction error over ``directions`` evenly spread directions (a grid of 0.1 degree).

    ``-bias_deg`` for a rotation; for a distortion no rotation undoes it is the best compromise,
    and where every ``theta`` is as bad (a mirror: 90 degrees each) it is 0.
    """
    thetas = torch.arange(-1800, 1800, dtype=torch.float64) / 10  # (G,) degrees
    M = rotation_matrix(torch.deg2rad(thetas))  # (G, 2, 2)
    err = direction_error_deg(D, M, torch.zeros(len(thetas), dtype=torch.float64), directions)  # (G,)
    # Ties (a mirror: every theta leaves 90 degrees) go to the smallest |theta|.
    best = (err <= err.min() + 1e-9).nonzero().squeeze(1)
    return float(thetas[best[thetas[best].abs().argmin()]])


@functools.lru_cache(maxsize=16)
def _direction_basis(directions: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    """``H`` (4, 2K) with ``vec(B) H = [i_k . B i_k | i_k x B i_k]`` for ``i_k = [cos g_k, sin g_k]``,
    ``g_k = 2 pi k / K`` and ``vec(B) = (b11, b12, b21, b22)``: the same for every update."""
    g = torch.arange(directions, dtype=torch.float64) * (2 * math.pi / directions)
    c, s = torch.cos(g), torch.sin(g)
    dot = torch.stack([c * c, c * s, s * c, s * s])  # i . B i = b11 c^2 + (b12 + b21) c s + b22 s^2
    cross = torch.stack([-c * s, -s * s, c * c, c * s])  # c (B i)_2 - s (B i)_1
    return torch.cat([dot, cross], 1).to(dtype=dtype, device=device)


def direction_error_deg(D: Tensor, M: Tensor, human_deg: Tensor, directions: int = 36) -> Tensor:
    """Mean absolute angle (degrees) between intended and screen motion, over ``directions``
    evenly spread directions, per learner (P,)::

        u_k = R_+(c) i_k,   i_k = [cos g_k, sin g_k]     the human's command, re-aimed by its compensation c
        s_k = M D u_k = B i_k,   B = M D R_+(c)          the screen motion (noise-free)
        error = mean_k |angle(s_k, i_k)| = mean_k |atan2(i_k x s_k, i_k . s_k)|

    ``D`` (2, 2) the distortion, ``M`` (P, 2, 2) the machine's mean matrix, ``human_deg`` (P,) the
    human's compensation (``R_+`` rotates by ``+c``, as the learning humans re-aim). The dot and
    cross products of all directions are one product of ``B``'s entries with a fixed basis
    (:func:`_direction_basis`). A screen motion of zero (a singular ``M D``) counts as 90 degrees.
    """
    P, K = M.shape[0], directions
    c = torch.deg2rad(human_deg.to(M))  # (P,)
    cos, sin = torch.cos(c), torch.sin(c)
    R = torch.stack([cos, -sin, sin, cos], -1).reshape(P, 2, 2)  # R_+(c)
    B = M @ D.to(M) @ R  # (P, 2, 2)
    dot, cross = (B.reshape(P, 4) @ _direction_basis(K, M.dtype, M.device)).reshape(P, 2, K).unbind(1)
    angle = torch.atan2(cross, dot).abs()  # (P, K); |s_k| = hypot(cross, dot) since |i_k| = 1
    angle = torch.where(torch.hypot(cross, dot) == 0, math.pi / 2, angle)
    return angle.mean(-1) * (180 / math.pi)  # (P,)


def rotation_optimum_of(p: TaskParams) -> float:
    """The rotation machine's optimum (degrees) for the task ``p``: ``-bias_deg`` under a rotation,
    else :func:`rotation_optimum_deg` of its matrix."""
    if p.distortion == "rotation":
        return 0.0 - p.bias_deg  # (no -0.0 for an untwisted task)
    return rotation_optimum_deg(distortion_matrix(p))
