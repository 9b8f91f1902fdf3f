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

import numpy as np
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
    human_pause_at: int | None = None  # the step a simulated person's hesitation starts at (-1: none)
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
            **({"human_pause_at": self.human_pause_at} if self.human_pause_at is not None else {}),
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
        d_prev = math.sqrt((tx - px) * (tx - px) + (ty - py) * (ty - py))
        d_now = math.sqrt((tx - nx) * (tx - nx) + (ty - ny) * (ty - ny))
        travel = math.sqrt((nx - px) * (nx - px) + (ny - py) * (ny - py))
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


def replay(issued: Issued, raws: list[tuple[float, float]], gamma: float) -> Simulated:
    """:func:`simulate`'s trial, bit for bit, computed on float64 arrays: the server's replay.

    Every step's command, seen state, action, reward and discount is one vectorised expression of
    the same IEEE operations in the same order as :class:`Stepper`'s (numpy's elementwise
    ``+ - * / sqrt`` round as Python's; the noise's ``log``, ``cos`` and ``sin`` and the command's
    ``hypot`` are Python's ``math`` on each element; the positions, the return and the path length
    are sequential sums, ``np.cumsum``). Where the positions are not a plain sum of the steps (an
    error-clamp trial, whose direction depends on the position; a step that the screen's edge
    stops) it is :func:`simulate` itself. Raises ValueError where the deflections do not make a
    whole trial, as :func:`simulate` does."""
    T = len(raws)
    if issued.clamp or issued.empty or T == 0:
        return simulate(issued, raws, gamma)
    e = issued.env
    raw = np.array(raws, dtype=np.float64).reshape(T, 2)
    u = _commands(issued, raws, raw)
    d11, d12, d21, d22 = issued.D
    x = np.stack([u[:, 0] * d11 + u[:, 1] * d12, u[:, 0] * d21 + u[:, 1] * d22], 1)
    ex, ey = gaussian_pairs(issued.seeds[0], issued.seeds[1], T)
    m11, m12, m21, m22 = issued.M
    s1, s2 = issued.sigma
    a = np.stack([m11 * x[:, 0] + m12 * x[:, 1] + s1 * ex, m21 * x[:, 0] + m22 * x[:, 1] + s2 * ey], 1)
    dt = e["dt"]
    pos = np.empty((T + 1, 2))
    pos[0] = issued.start
    pos[1:] = a * dt
    np.cumsum(pos, axis=0, out=pos)  # p_t = p_{t-1} + a_t dt, in order
    lo, hi = e["object_radius"], e["screen"] - e["object_radius"]
    if pos[1:].min() < lo or pos[1:].max() > hi:  # the edge stops a step: the stepped replay
        return simulate(issued, raws, gamma)
    tx, ty = issued.target
    to_x, to_y = tx - pos[:, 0], ty - pos[:, 1]
    dist = np.sqrt(to_x * to_x + to_y * to_y)  # (T + 1,)
    mx, my = pos[1:, 0] - pos[:-1, 0], pos[1:, 1] - pos[:-1, 1]
    travel = np.sqrt(mx * mx + my * my)
    ratio = np.divide(dist[:-1] - dist[1:], travel, out=np.zeros(T), where=travel > 0)
    reward = np.where(travel > 0, np.maximum(-1.0, np.minimum(1.0, ratio)), 0.0)
    ended = (dist[1:] <= e["target_radius"]) | (np.arange(1, T + 1) >= e["max_steps"])
    if ended[:-1].any():
        raise ValueError("the trial has ended")
    if not ended[-1]:
        return simulate(issued, raws, gamma)  # its message
    commanded = (x[:, 0] != 0.0) | (x[:, 1] != 0.0)
    factor = np.ones(T)
    factor[1:] = np.where(commanded[:-1], gamma, 1.0)
    discount = np.where(commanded, np.cumprod(factor), 0.0)  # gamma^(commanded steps before)
    ret = np.cumsum(np.concatenate([[0.0], discount * reward]))[-1]
    path_length = np.cumsum(np.concatenate([[0.0], travel]))[-1]
    return Simulated(
        raw=_pairs(raw),
        u=_pairs(u),
        x=_pairs(x),
        a=_pairs(a),
        pos=_pairs(pos),
        reward=reward.tolist(),
        discount=discount.tolist(),
        ret=float(ret),
        path_length=float(path_length),
        first_shown=(float(a[0, 0]), float(a[0, 1])),
        done=True,
        reached=bool(dist[-1] <= e["target_radius"]),
    )


def _commands(issued: Issued, raws: list[tuple[float, float]], raw: np.ndarray) -> np.ndarray:
    """Every step's command (T, 2), as :func:`command` (or the model's own, ``direct``) makes it."""
    c, v_max = issued.control, float(issued.env["v_max"])
    if c.get("direct"):
        return raw * v_max
    n = np.array([math.hypot(x, y) for x, y in raws], dtype=np.float64)
    moving = (n > c["deadzone"]) & (n != 0)
    speed = np.full(len(raws), v_max) if c["full_speed"] else v_max * np.minimum(n, 1.0)
    return np.where(moving[:, None], speed[:, None] * raw / np.where(moving, n, 1.0)[:, None], 0.0)


def gaussian_pairs(s_a: int, s_b: int, T: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`gaussian_pair` of steps ``0 .. T - 1`` (two (T,) arrays): the same operations, the
    ``log``, ``cos`` and ``sin`` Python's ``math`` on each element."""
    u1, u2 = uniform_pairs(s_a, s_b, T)
    radius = np.sqrt(-2.0 * np.array([math.log(v) for v in u1.tolist()]))
    angle = (TWO_PI * u2).tolist()
    return radius * np.array([math.cos(v) for v in angle]), radius * np.array([math.sin(v) for v in angle])


def uniform_pairs(s_a: int, s_b: int, T: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`uniform_pair` of steps ``0 .. T - 1`` (two (T,) float64 arrays), in uint64 arithmetic."""
    c = _counters(T)  # (2, T): hash32(2 t + 1), hash32(2 t + 2)
    b = _hash32(np.uint64(s_b) ^ _hash32(np.uint64(s_a) ^ c))
    return ((b[0] >> 9) * 2 + 1).astype(np.float64) * 2.0**-24, (b[1] >> 8).astype(np.float64) * 2.0**-24


_COUNTERS = np.zeros((2, 0), dtype=np.uint64)


def _counters(T: int) -> np.ndarray:
    """The counters' hashes of steps ``0 .. T - 1`` (the same for every trial), kept."""
    global _COUNTERS
    if _COUNTERS.shape[1] < T:
        t = np.arange(max(T, 256), dtype=np.uint64)
        _COUNTERS = _hash32(np.stack([2 * t + 1, 2 * t + 2]))
    return _COUNTERS[:, :T]


def _hash32(x: np.ndarray) -> np.ndarray:
    x = x ^ (x >> 16)
    x = (x * MUL1) & MASK32
    x ^= x >> 15
    x = (x * MUL2) & MASK32
    return x ^ (x >> 15)


def _pairs(values: np.ndarray) -> list[tuple[float, float]]:
    return list(map(tuple, values.tolist()))  # type: ignore[arg-type]


def batch_rollout(
    policy: torch.nn.Module,
    trials: list[tuple[Issued, Simulated]],
    gamma: float,
    step_sums: bool,
    max_steps: int,
) -> Rollout:
    """The :class:`Rollout` (P = 1, N = ``len(trials)``) of an update's replayed trials, as ``play``
    assembles its trials, in one go: every step's score by one call of
    :func:`~torchcoadapt.model.scores.per_trial_scores` (the policy's parameters are the same for
    all the trials of an update), the per-trial sums over the steps padded to the longest trial
    (zeros after a trial's end, as :meth:`StepSums.of` wants them)."""
    dtype = policy.sigma.dtype  # type: ignore[union-attr]
    device = policy.sigma.device  # type: ignore[union-attr]
    N = len(trials)
    steps = [sim.steps for _, sim in trials]
    S, T = sum(steps), max(steps, default=0)
    D = sum(p[0].numel() for p in policy.parameters())

    def t(v: Any) -> torch.Tensor:
        return torch.tensor(v, dtype=dtype, device=device)

    live = torch.arange(T, device=device)[None, :] < torch.tensor(steps, device=device)[:, None]  # (N, T)
    score = torch.zeros(1, N, T, D, dtype=dtype, device=device)
    rewards = torch.zeros(1, N, T, dtype=dtype, device=device)
    discounts = torch.zeros(1, N, T, dtype=dtype, device=device)
    if S > 0:
        x = t([v for _, sim in trials for v in sim.x]).reshape(1, S, 2)
        a = t([v for _, sim in trials for v in sim.a]).reshape(1, S, 2)
        score[0][live] = per_trial_scores(policy, x, a)[0]  # (S, D): each step's grad log pi
        rewards[0][live] = t([v for _, sim in trials for v in sim.reward])
        discounts[0][live] = t([v for _, sim in trials for v in sim.discount])
    target = t([i.target for i, _ in trials]).reshape(1, N, 2)
    end = t([sim.pos[-1] for _, sim in trials]).reshape(1, N, 2)
    return assemble(
        psi=score.sum(2),
        ret=t([sim.ret for _, sim in trials]).reshape(1, N),
        reward_sum=rewards.sum(2),
        steps=torch.tensor([steps], dtype=torch.int64, device=device),
        start=t([i.start for i, _ in trials]).reshape(1, N, 2),
        target=target,
        end_distance=torch.linalg.vector_norm(target - end, dim=-1),
        first_action=t([sim.first_shown for _, sim in trials]).reshape(1, N, 2),
        path_length=t([sim.path_length for _, sim in trials]).reshape(1, N),
        target_radius=trials[0][0].env["target_radius"],
        engine="person",
        step_sums=StepSums.of(score, rewards, gamma, T=max_steps, discount=discounts) if step_sums else None,
    )
