"""The reaching task of the paper (section V), batched over learners and trials.

Screen
    A square of ``screen`` x ``screen`` units (70). The object (radius 0.5) starts uniformly in
    ``[object_radius, screen - object_radius]^2``; the target (radius 1) "pops up" uniformly in
    ``[target_radius, screen - target_radius]^2``.
Device (the joystick)
    Its axes are twisted by ``gamma_bias = bias_deg``: a command aimed at angle ``gamma`` is
    reported at ``gamma - gamma_bias``:
    ``x = v_max [cos(gamma_target - gamma_bias), sin(gamma_target - gamma_bias)]``.
    The twist is the task's (it is the device), not the human's. More generally ``x = D u`` for
    the distortion ``D`` of ``distortion`` (:mod:`torchcoadapt.model.distortion`: rotation,
    gain, mirror, shear, any matrix).
Error clamp
    With ``clamp`` the screen motion goes straight at the target at the action's speed,
    ``|a| d / |d|``, whatever the command: the human sees no error (Scheidt et al. 2000).
Action
    The machine's screen velocity ``a = [v_xs, v_ys]`` (units/s); the object moves
    ``p_t = clamp(p_{t-1} + a dt)``, its centre kept in ``[object_radius, screen - object_radius]^2``.
Reward (with its bounds)
    ``r_t = (|d_{t-1}| - |d_t|) / |p_t - p_{t-1}|``, ``d`` the object-to-target vector: the
    cosine between the motion and the direction to the target, in ``[-1, 1]``; ``r_t = 0`` for a
    step with no motion.
Episode end
    A trial is one reach: it ends when the object's centre is within the target radius
    (``|d| <= target_radius``), or after ``max_steps`` steps. A trial that starts inside the
    target is over before its first step (no step, no reward, no score).

Every state tensor has the leading dims ``(P, N)``; randomness comes only from the
``torch.Generator`` passed in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import torch
from torch import Tensor, nn

from torchcoadapt.model.distortion import distortion_matrix, rotation_matrix

__all__ = ["ReachTask", "TaskParams", "TaskState", "rotation_matrix", "signed_angle", "unit"]


@dataclass
class TaskParams:
    """Constants of the task, the paper's values (section V) and the project's where it is silent;
    the state lives in :class:`TaskState`. The one list of them: the config schema ``env``
    (:class:`~torchcoadapt.config.schema.EnvConfig`) extends this class with its range checks."""

    distortion: str = "rotation"
    """The device's distortion x = D u: rotation (bias_deg), gain, mirror, shear or matrix
    (:mod:`torchcoadapt.model.distortion`, with each one's optimum)."""
    bias_deg: float = 10.0
    """The joystick twist gamma_bias, degrees (distortion=rotation); the optimum is theta = -bias_deg."""
    gain: list[float] = field(default_factory=lambda: [1.0, 1.0])
    """distortion=gain: the gains (g_x, g_y) of the two axes, D = diag(g_x, g_y)."""
    mirror_deg: float = 90.0
    """distortion=mirror: the angle of the mirror's axis, degrees (90: the vertical axis, left-right)."""
    shear: float = 0.0
    """distortion=shear: k of D = [[1, k], [0, 1]] (x gains k times y)."""
    matrix: list[float] = field(default_factory=lambda: [1.0, 0.0, 0.0, 1.0])
    """distortion=matrix: D = [[m11, m12], [m21, m22]] written row by row."""
    clamp: bool = False
    """Error-clamp trials: the screen motion goes straight at the target whatever the command."""
    max_steps: int = 200
    """A trial ends after this many steps if the target was not reached."""
    screen: float = 70.0
    """Side of the square screen, units."""
    object_radius: float = 0.5
    """The object's radius; its centre is clamped to [object_radius, screen - object_radius]."""
    target_radius: float = 1.0
    """The target's radius; a trial ends when the object's centre is this close."""
    v_max: float = 1.0
    """The human's full speed, units/s."""
    dt: float = 1.0
    """Seconds per step."""


@dataclass
class TaskState:
    """State of ``P x N`` trials."""

    pos: Tensor  # (P, N, 2) object centre
    target: Tensor  # (P, N, 2) target centre
    done: Tensor  # (P, N) bool: the trial has ended
    steps: Tensor  # (P, N) int64: steps taken so far

    def replace(self, **changes: Tensor) -> TaskState:
        return replace(self, **changes)


def unit(v: Tensor) -> Tensor:
    """``v / |v|`` over the last dim; a zero vector stays zero (its norm is floored, not divided by 0)."""
    return v / torch.linalg.vector_norm(v, dim=-1, keepdim=True).clamp_min(torch.finfo(v.dtype).tiny)


class ReachTask(nn.Module):
    """The batched, device-agnostic task. Move it with ``.to(device, dtype)`` like any module."""

    twist: Tensor
    offset: Tensor
    span: Tensor

    def __init__(self, params: TaskParams | None = None) -> None:
        super().__init__()
        self.params = params or TaskParams()
        p = self.params
        if p.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {p.max_steps}")
        if not (p.screen > 2 * p.target_radius and p.screen > 2 * p.object_radius):
            raise ValueError("screen must be wider than the object and the target")
        # The joystick reports angle gamma - gamma_bias: that is the paper's R(gamma_bias);
        # in general x = D u with the distortion's matrix D.
        self.register_buffer("twist", distortion_matrix(p), persistent=False)  # (2, 2)
        # Where a start (row 0) and a target (row 1) may lie: offset + u span (:meth:`points`).
        offset = [p.object_radius, p.target_radius]
        span = [p.screen - 2 * p.object_radius, p.screen - 2 * p.target_radius]
        for name, value in (("offset", offset), ("span", span)):
            self.register_buffer(
                name, torch.tensor(value, dtype=torch.float64).reshape(2, 1, 1, 1), persistent=False
            )

    def configure(self, params: TaskParams) -> None:
        """Switch to ``params`` (a schedule's next block or drift step): the twist is rebuilt in place,
        on the task's device and dtype; the screen and the trial constants must stay as they are
        (where starts and targets may lie is kept in buffers)."""
        fixed = ("screen", "object_radius", "target_radius", "max_steps", "v_max", "dt")
        changed = [k for k in fixed if getattr(params, k) != getattr(self.params, k)]
        if changed:
            raise ValueError(f"a task's {', '.join(changed)} cannot change within a run")
        self.params = params
        self.twist.copy_(distortion_matrix(params).to(self.twist))

    @property
    def bias_rad(self) -> float:
        return math.radians(self.params.bias_deg)

    def reset(self, P: int, N: int, generator: torch.Generator) -> TaskState:
        """New trials: start and target uniform on the screen, drawn from ``generator``."""
        return self.place(self.draw(P, N, generator))

    def draw(self, P: int, N: int, generator: torch.Generator) -> Tensor:
        """The uniforms (2, P, N, 2) of :meth:`reset`'s draw; :meth:`place` turns them into trials."""
        # drawn in float64 whatever the dtype: float32 and float64 runs share their trials.
        return torch.rand(2, P, N, 2, generator=generator, device=self.twist.device, dtype=torch.float64)

    def place(self, u: Tensor) -> TaskState:
        """The trials of the uniforms ``u`` (2, P, N, 2) of :meth:`draw`: starts and targets."""
        pos, target = self.points(u)  # (P, N, 2) each
        done = self.reached(pos, target)  # (P, N)
        steps = torch.zeros(done.shape, dtype=torch.int64, device=done.device)
        return TaskState(pos=pos, target=target, done=done, steps=steps)

    def points(self, u: Tensor) -> tuple[Tensor, Tensor]:
        """The starts and targets (P, N, 2) of the uniforms ``u`` (2, P, N, 2), in the task's dtype::

            start  = r_object + u_0 (screen - 2 r_object)
            target = r_target + u_1 (screen - 2 r_target)

        (both in one product and one sum, with the offsets and spans a (2, 1, 1, 1) buffer)."""
        x = u.to(self.twist.dtype) * self.span + self.offset  # (2, P, N, 2)
        pos, target = x.unbind(0)
        return pos, target

    def reached(self, pos: Tensor, target: Tensor) -> Tensor:
        """``|d| <= target_radius``: the object's centre is within the target, ``(P, N)`` bool."""
        return torch.linalg.vector_norm(target - pos, dim=-1) <= self.params.target_radius

    def joystick(self, u: Tensor) -> Tensor:
        """What the twisted joystick reports for the intended command ``u`` (..., 2): ``R(gamma_bias) u``."""
        return u @ self.twist.mT

    def shown(self, state: TaskState, a: Tensor) -> Tensor:
        """The screen velocity of the machine's action ``a`` (P, N, 2): ``a`` itself, or under an
        error clamp ``|a| d / |d|``, straight at the target at the action's speed."""
        if not self.params.clamp:
            return a
        return torch.linalg.vector_norm(a, dim=-1, keepdim=True) * unit(state.target - state.pos)

    def step(self, state: TaskState, a: Tensor) -> tuple[TaskState, Tensor]:
        """Move every live trial by the screen velocity of the action ``a`` (P, N, 2) for ``dt``
        (:meth:`shown`: ``a`` itself unless clamped).

        Returns the new state and the reward ``r_t`` (P, N), 0 for trials that had ended.
        """
        p = self.params
        a = self.shown(state, a)
        live = ~state.done  # (P, N)
        lo, hi = p.object_radius, p.screen - p.object_radius
        moved = (state.pos + a * p.dt).clamp(lo, hi)  # (P, N, 2)
        pos = torch.where(live[..., None], moved, state.pos)  # (P, N, 2)
        d_prev = torch.linalg.vector_norm(state.target - state.pos, dim=-1)  # (P, N) |d_{t-1}|
        d_now = torch.linalg.vector_norm(state.target - pos, dim=-1)  # (P, N) |d_t|
        travel = torch.linalg.vector_norm(pos - state.pos, dim=-1)  # (P, N) |p_t - p_{t-1}|
        # r = (|d_{t-1}| - |d_t|) / |p_t - p_{t-1}|; no motion (pinned at an edge, ended) -> r = 0,
        # so the denominator is floored where it is formed and the 0/0 case never arises.
        moving = travel > 0
        r = torch.where(moving, (d_prev - d_now) / travel.clamp_min(torch.finfo(a.dtype).tiny), 0.0)
        # The triangle inequality bounds r by 1; rounding may overshoot by an ulp.
        r = r.clamp(-1.0, 1.0)
        steps = state.steps + live.to(torch.int64)
        done = state.done | (d_now <= p.target_radius) | (steps >= p.max_steps)
        return TaskState(pos=pos, target=state.target, done=done, steps=steps), r


def signed_angle(v: Tensor, w: Tensor) -> Tensor:
    """The angle from ``w`` to ``v`` (..., 2), in (-pi, pi]."""
    (vx, vy), (wx, wy) = v.unbind(-1), w.unbind(-1)
    return torch.atan2(wx * vy - wy * vx, wx * vx + wy * vy)
