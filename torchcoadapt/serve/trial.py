"""One trial of a study, as the page plays it and as the server recomputes it.

The server *issues* trial ``k`` of a participant (:class:`Issued`): its start and target, the two
seed words of the policy's noise, the machine's mean matrix ``M`` (``R(theta)`` for the rotation
machine), the distortion ``D`` and the task's constants. The page steps the task at
``play.step_hz`` with the person's deflection ``raw_t`` and sends back only the deflections (and
its clock); the server replays the trial from them (:func:`simulate`) and is the authority on
every action, position and reward. Each step, exactly as in ``play``::

    u_t = command(raw_t)                      full speed past the dead zone (play.full_speed)
    x_t = D u_t                               what the machine sees
    a_t = M x_t + sigma eps_t                 eps_t = noise(s_a, s_b, t): the counter-based generator
    p_t = clamp(p_{t-1} + shown(a_t) dt)      shown: a_t, or straight at the target under a clamp
    r_t = (|d_{t-1}| - |d_t|) / |p_t - p_{t-1}|

The step runs on Python floats (IEEE float64, as the page's JavaScript does); the noise is
:mod:`torchcoadapt.model.noise` written with integers and ``math`` (:func:`gaussian_pair`), and
``static/noise.js`` is the same generator for the page (tests/serve/test_noise_js.py checks both
against the torch one). :func:`to_rollout` turns a simulated trial into the project's
:class:`~torchcoadapt.engines.result.Rollout` (one call of :func:`~torchcoadapt.engines.result.assemble`),
with the scores by :func:`~torchcoadapt.model.scores.per_trial_scores`, so the learning step sees
what it sees in ``play``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import torch

from torchcoadapt.engines.result import Rollout, assemble
from torchcoadapt.model.estimators import StepSums
from torchcoadapt.model.noise import MASK32, MUL1, MUL2
from torchcoadapt.model.scores import per_trial_scores

TWO_PI = 2 * math.pi


def hash32(x: int) -> int:
    """The generator's 32-bit hash (:func:`torchcoadapt.model.noise.hash32`) on a Python int."""
    x ^= x >> 16
    x = (x * MUL1) & MASK32
    x ^= x >> 15
    x = (x * MUL2) & MASK32
    return x ^ (x >> 15)


def uniform_pair(s_a: int, s_b: int, t: int) -> tuple[float, float]:
    """``(u_1, u_2)`` of step ``t``: exact multiples of 2^-24, as the torch generator makes them."""
    c0, c1 = hash32(2 * t + 1), hash32(2 * t + 2)
    b0 = hash32(s_b ^ hash32(s_a ^ c0))
    b1 = hash32(s_b ^ hash32(s_a ^ c1))
    return ((b0 >> 9) * 2 + 1) * 2.0**-24, (b1 >> 8) * 2.0**-24


def gaussian_pair(s_a: int, s_b: int, t: int) -> tuple[float, float]:
    """``eps_t`` (2,) of seeds ``(s_a, s_b)``: Box-Muller on :func:`uniform_pair`, in float64."""
    u1, u2 = uniform_pair(s_a, s_b, t)
    radius = math.sqrt(-2.0 * math.log(u1))
    angle = TWO_PI * u2
    return radius * math.cos(angle), radius * math.sin(angle)


def command(raw: tuple[float, float], v_max: float, deadzone: float, full_speed: bool) -> tuple[float, float]:
    """The intended command of a deflection, as ``play`` makes it: 0 inside the dead zone, else
    full speed ``v_max`` in its direction (``full_speed=False``: ``v_max min(|raw|, 1)``)."""
    n = math.hypot(*raw)
    if n <= deadzone or n == 0:
        return (0.0, 0.0)
    speed = v_max if full_speed else v_max * min(n, 1.0)
    return (speed * raw[0] / n, speed * raw[1] / n)


@dataclass
class Issued:
    """Trial ``index`` of a participant as the server hands it out (what the page needs)."""

    index: int
    start: tuple[float, float]
    target: tuple[float, float]
    seeds: tuple[int, int]  # the policy's noise words (s_a, s_b)
    M: tuple[float, float, float, float]  # the machine's mean matrix, row by row
    D: tuple[float, float, float, float]  # the distortion, row by row
    sigma: tuple[float, float]
    clamp: bool
    block: int
    theta_deg: float
    human_seeds: tuple[int, int] | None = None  # a simulated participant's own noise (a noisy model)
    env: dict[str, Any] = field(default_factory=dict)  # screen, radii, v_max, dt, max_steps
    control: dict[str, Any] = field(default_factory=dict)  # deadzone, full_speed, step_hz, direct

    @property
    def empty(self) -> bool:
        """The trial starts inside its target: it is over before its first step (no step to play)."""
        dx, dy = self.target[0] - self.start[0], self.target[1] - self.start[1]
        return math.sqrt(dx * dx + dy * dy) <= self.env["target_radius"]

    def public(self) -> dict[str, Any]:
        """What the page receives (JSON)."""
        return {
            "index": self.index,
            "start": list(self.start),
            "target": list(self.target),
            "seeds": list(self.seeds),
            "M": list(self.M),
            "D": list(self.D),
            "sigma": list(self.sigma),
            "clamp": self.clamp,
            "block": self.block,
            "theta_deg": self.theta_deg,
            "empty": self.empty,
            **({"human_seeds": list(self.human_seeds)} if self.human_seeds is not None else {}),
        }


@dataclass
class Simulated:
    """A trial replayed from its deflections: every step's values, and whether it ended."""

    raw: list[tuple[float, float]]
    u: list[tuple[float, float]]
    x: list[tuple[float, float]]
    a: list[tuple[float, float]]
    pos: list[tuple[float, float]]  # T + 1: before each step, and after the last
    reward: list[float]
    discount: list[
        float
    ]  # each step's factor on its reward: gamma^(commanded steps before), 0 without a command
    ret: float
    path_length: float
    first_shown: tuple[float, float]
    done: bool  # reached, or max_steps
    reached: bool

    @property
    def steps(self) -> int:
        return len(self.raw)


class Stepper:
    """The task stepped one deflection at a time (the page's loop; :func:`simulate` runs it)."""

    def __init__(self, issued: Issued, gamma: float) -> None:
        self.i, self.gamma = issued, gamma
        e = issued.env
        self.lo, self.hi = e["object_radius"], e["screen"] - e["object_radius"]
        self.pos = (float(issued.start[0]), float(issued.start[1]))
        self.t, self.discount = 0, 1.0
        self.sim = Simulated(
            [], [], [], [], [self.pos], [], [], 0.0, 0.0, (0.0, 0.0), issued.empty, issued.empty
        )

    def step(self, raw: tuple[float, float]) -> Simulated:
        i, e, c, sim = self.i, self.i.env, self.i.control, self.sim
        if sim.done:
            raise ValueError("the trial has ended")
        if c.get("direct"):  # a model's command itself, in units of v_max (play.input=auto)
            u = (raw[0] * e["v_max"], raw[1] * e["v_max"])
        else:
            u = command(raw, e["v_max"], c["deadzone"], c["full_speed"])
        d11, d12, d21, d22 = i.D
        x = (u[0] * d11 + u[1] * d12, u[0] * d21 + u[1] * d22)
        m11, m12, m21, m22 = i.M
        ex, ey = gaussian_pair(i.seeds[0], i.seeds[1], self.t)
        a = (m11 * x[0] + m12 * x[1] + i.sigma[0] * ex, m21 * x[0] + m22 * x[1] + i.sigma[1] * ey)
        px, py = self.pos
        tx, ty = i.target
        if i.clamp:  # straight at the target at the action's speed
            dx, dy = tx - px, ty - py
            n = max(math.sqrt(dx * dx + dy * dy), 2.2250738585072014e-308)
            speed = math.sqrt(a[0] * a[0] + a[1] * a[1])
            shown = (speed * dx / n, speed * dy / n)
        else:
            shown = a
        nx = min(max(px + shown[0] * e["dt"], self.lo), self.hi)
        ny = min(max(py + shown[1] * e["dt"], self.lo), self.hi)
        d_prev = math.sqrt((tx - px) ** 2 + (ty - py) ** 2)
        d_now = math.sqrt((tx - nx) ** 2 + (ty - ny) ** 2)
        travel = math.sqrt((nx - px) ** 2 + (ny - py) ** 2)
        r = max(-1.0, min(1.0, (d_prev - d_now) / travel)) if travel > 0 else 0.0
        if self.t == 0:
            sim.first_shown = shown
        sim.raw.append((float(raw[0]), float(raw[1])))
        sim.u.append(u)
        sim.x.append(x)
        sim.a.append(a)
        sim.reward.append(r)
        # the return counts the steps with a command (engines.step.TrialSums, as play and training):
        # a step without one (a reaction time, a pause) adds nothing and does not advance the discount
        commanded = x[0] != 0.0 or x[1] != 0.0
        sim.discount.append(self.discount if commanded else 0.0)
        sim.ret += sim.discount[-1] * r
        if commanded:
            self.discount *= self.gamma
        sim.path_length += travel
        self.pos = (nx, ny)
        sim.pos.append(self.pos)
        self.t += 1
        sim.reached = d_now <= e["target_radius"]
        sim.done = sim.reached or self.t >= e["max_steps"]
        return sim


def simulate(issued: Issued, raws: list[tuple[float, float]], gamma: float) -> Simulated:
    """Replay ``issued`` from the page's deflections; raises ValueError where they do not make a
    whole trial (steps after its end, or too few to reach the target or ``max_steps``)."""
    stepper = Stepper(issued, gamma)
    for raw in raws:
        stepper.step(raw)
    if not stepper.sim.done:
        raise ValueError(
            f"trial {issued.index} has {len(raws)} steps and neither reached the target nor "
            f"ran its {issued.env['max_steps']} steps"
        )
    return stepper.sim


def to_rollout(
    policy: torch.nn.Module, sim: Simulated, issued: Issued, gamma: float, step_sums: bool
) -> Rollout:
    """The :class:`Rollout` (P = N = 1) of a replayed trial, as ``play`` assembles its trials."""
    dtype = policy.sigma.dtype  # type: ignore[union-attr]
    device = policy.sigma.device  # type: ignore[union-attr]
    T = sim.steps
    D = sum(p[0].numel() for p in policy.parameters())

    def t(v: Any) -> torch.Tensor:
        return torch.tensor(v, dtype=dtype, device=device)

    start, target = t(issued.start).reshape(1, 1, 2), t(issued.target).reshape(1, 1, 2)
    if T > 0:
        x, a = t(sim.x).reshape(1, T, 2), t(sim.a).reshape(1, T, 2)
        score = per_trial_scores(policy, x, a).reshape(1, 1, T, D)  # each step's grad log pi
        rewards = t(sim.reward).reshape(1, 1, T)
        discounts = t(sim.discount).reshape(1, 1, T)
    else:
        score = torch.zeros(1, 1, 0, D, dtype=dtype, device=device)
        rewards = torch.zeros(1, 1, 0, dtype=dtype, device=device)
        discounts = torch.zeros(1, 1, 0, dtype=dtype, device=device)
    end = t(sim.pos[-1]).reshape(1, 1, 2)
    return assemble(
        psi=score.sum(2),
        ret=t(sim.ret).reshape(1, 1),
        reward_sum=rewards.sum(2),
        steps=torch.tensor([[T]], dtype=torch.int64, device=device),
        start=start,
        target=target,
        end_distance=torch.linalg.vector_norm(target - end, dim=-1),
        first_action=t(sim.first_shown).reshape(1, 1, 2),
        path_length=t(sim.path_length).reshape(1, 1),
        target_radius=issued.env["target_radius"],
        engine="person",
        step_sums=StepSums.of(score, rewards, gamma, T=issued.env["max_steps"], discount=discounts)
        if step_sums
        else None,
    )
