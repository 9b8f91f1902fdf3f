"""Models of the person at the joystick, as ``nn.Module``s that share one interface.

Each step a human turns an :class:`Observation` of the screen into an **intended command**
``u`` (P, N, 2): the joystick deflection it means to apply, in the screen's frame as it believes
it to be. The task then twists that command (the device) before the machine sees it.

Every human has a person's **timing** (:class:`HumanParams`), off by default: a reaction time
with no command at all, a command that then ramps up, and optional hesitations. A subclass writes
:meth:`Human.intend` (what it would command now); :meth:`Human.forward` multiplies that by the
timing's gate ``g_t`` (P, N) in [0, 1]::

    u_t = g_t command_t      g_t = 0                                   t < reaction_steps
                             g_t = min(1, (t - reaction_steps + 1) / (ramp_steps + 1))   after it
                             g_t = 0                                   during a hesitation

counted in steps of the trial at ``step_hz`` (play's step rate). An engine needs nothing more
than to call ``human(obs, generator)`` once per step after :meth:`Human.begin`: the generic engine
does; the engines that write the ideal human out do not honour the timing, so a human with
``reaction_steps > 0`` (or a ramp or hesitations, :attr:`Human.timed`) runs on the generic one.

After the trials of an update, :meth:`Human.learn` receives an :class:`Outcome` of what
happened, the hook through which learning humans adapt. :attr:`Human.compensation_deg` tells how
far a human currently re-aims against the twist, per learner, in the machine's sign convention
(human + machine = bias when the twist is fully undone).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from torch import Tensor, nn

from torchcoadapt.model.task import unit

REACTION_MS = 240.0
"""A person's reaction time to a target that appears, milliseconds: about 240 ms for a simple
reaction (Card, English & Burr 1978; Welford 1980); people start moving 200-400 ms after a target
appears, longer under a large rotation (Fernandez-Ruiz et al. 2011). 240 ms is 4.8 steps at 20 Hz."""


def _steps(ms: float, step_hz: float) -> int:
    """``ms`` milliseconds as whole steps at ``step_hz`` (rounded to the nearest step)."""
    return round(ms * step_hz / 1000.0)


@dataclass
class HumanParams:
    """A person's timing, shared by every human (all off by default: the paper's human commands
    from the first step). The one list of these constants: each human's parameters extend this
    class, and the config schemas (``human.*``) extend those."""

    reaction_ms: float = 0.0
    """No command for this long after the target appears, milliseconds (people: 200-400 ms, a
    simple reaction about 240 ms, :data:`REACTION_MS`; conf/human/person.yaml)."""
    ramp_ms: float = 0.0
    """After the reaction, the command's size rises linearly to full over this long (0: at once)."""
    pause_prob: float = 0.0
    """The chance that a trial holds one hesitation (a pause with no command)."""
    pause_ms: float = 0.0
    """A hesitation's length, milliseconds."""
    pause_window_ms: float = 1000.0
    """A hesitation starts at a uniform time in the first this many milliseconds after the reaction."""
    step_hz: float = 20.0
    """The step rate the times are counted at: play's (play.step_hz, 20 Hz)."""


@dataclass
class Observation:
    """What the human sees on the screen."""

    pos: Tensor  # (P, N, 2) object centre
    target: Tensor  # (P, N, 2) target centre
    live: Tensor  # (P, N) bool: the trial has not ended (commands of ended trials are ignored)


@dataclass
class Outcome:
    """What the trials of one update did, for a human to learn from."""

    ret: Tensor  # (P, N) discounted return of each trial
    steps: Tensor  # (P, N) steps each trial took
    first_error_rad: Tensor  # (P, N) initial screen motion minus target direction, radians


class Human(nn.Module):
    """Base class: an observation in, an intended command out, and a hook to learn.

    ``timing`` (:class:`HumanParams`) gives it a person's timing (module docstring); the whole
    steps it counts are :attr:`reaction_steps`, :attr:`ramp_steps` and :attr:`pause_steps`.
    """

    kind: ClassVar[str] = "human"
    """The ``human.name`` of the config that builds this class (:meth:`from_params`)."""
    params_type: ClassVar[type] = HumanParams
    """The dataclass of its constants (the config schema of ``human=<kind>`` extends it)."""

    def __init__(self, population: int = 1, v_max: float = 1.0, timing: HumanParams | None = None) -> None:
        super().__init__()
        self.population = population
        self.v_max = v_max
        timing = HumanParams() if timing is None else timing
        self.timing = HumanParams(
            **{f.name: getattr(timing, f.name) for f in dataclasses.fields(HumanParams)}
        )
        hz = self.timing.step_hz
        self.reaction_steps = _steps(self.timing.reaction_ms, hz)
        """Steps of each trial with no command at all (0: none)."""
        self.ramp_steps = _steps(self.timing.ramp_ms, hz)
        """Steps over which the command then rises to full (0: at once)."""
        self.pause_steps = _steps(self.timing.pause_ms, hz) if self.timing.pause_prob > 0 else 0
        """A hesitation's steps (0: none)."""
        self._pause_window = max(1, _steps(self.timing.pause_window_ms, hz))
        self._step = 0  # the step within the trials of the update (they all start together)
        self._pause_at: Tensor | None = None  # (P, N) the step each trial's hesitation starts at (-1: none)

    @classmethod
    def from_params(cls, params: Any, population: int = 1, v_max: float = 1.0, **per_learner: Any) -> Human:
        """The human of ``params`` (a :attr:`params_type`, e.g. a config ``human.*``): its fields
        become the constructor's arguments, ``per_learner`` (e.g. a rate of shape (P,)) on top."""
        return cls(population, v_max, timing=params)

    @property
    def timed(self) -> bool:
        """Whether the timing changes any command (then only the generic engine honours it)."""
        return self.reaction_steps > 0 or self.ramp_steps > 0 or self.pause_steps > 0

    def begin(self, N: int, generator: torch.Generator) -> None:
        """Called before the ``N`` trials of an update start (e.g. to draw per-trial noise); a
        subclass calls it too. With hesitations, each trial's is drawn here, from ``generator``."""
        self._step = 0
        self._pause_at = None
        if self.pause_steps > 0:
            P = self.population
            hesitates = (
                torch.rand(P, N, generator=generator, device=generator.device) < self.timing.pause_prob
            )
            at = torch.randint(0, self._pause_window, (P, N), generator=generator, device=generator.device)
            self._pause_at = torch.where(hesitates, self.reaction_steps + self.ramp_steps + at, -1)  # (P, N)

    def gate(self, t: int, like: Tensor) -> Tensor | float:
        """The timing's factor ``g_t`` of step ``t`` (P, N), or a float when all trials share it."""
        if t < self.reaction_steps:
            return 0.0
        g: Tensor | float = min(1.0, (t - self.reaction_steps + 1) / (self.ramp_steps + 1))
        if self._pause_at is not None:
            at = self._pause_at.to(like.device)
            pausing = (at >= 0) & (t >= at) & (t < at + self.pause_steps)  # (P, N)
            g = torch.where(pausing, 0.0, g).to(like.dtype)
        return g

    def forward(self, obs: Observation, generator: torch.Generator) -> Tensor:
        """The intended command ``u`` (P, N, 2): :meth:`intend` times the timing's gate."""
        u = self.intend(obs, generator)
        t, self._step = self._step, self._step + 1
        if not self.timed:
            return u
        g = self.gate(t, u)
        return u * (g[..., None] if isinstance(g, Tensor) else g)

    def intend(self, obs: Observation, generator: torch.Generator) -> Tensor:
        """What the human would command now, before its timing (P, N, 2)."""
        raise NotImplementedError

    def learn(self, outcome: Outcome) -> None:
        """Adapt after the trials of an update. The scripted humans do not learn."""

    def learn_trial(self, outcome: Outcome) -> None:
        """Adapt after one trial (``outcome`` of shape (P, 1)), on a person's clock
        (``train.timeline=person``). The scripted humans do not learn."""

    @property
    def compensation_deg(self) -> Tensor:
        """How far the human re-aims against the twist, degrees, (P,)."""
        return torch.zeros(self.population)


class IdealHuman(Human):
    """The paper's scripted user: full speed straight at the target as seen on the screen.

    ``gamma_target = atan2(y_t - y_0, x_t - x_0)``, ``u = v_max [cos gamma_target, sin gamma_target]``,
    computed as ``v_max (target - pos) / |target - pos|`` (the same vector, without atan2).
    """

    kind = "ideal"

    def intend(self, obs: Observation, generator: torch.Generator) -> Tensor:
        return self.v_max * unit(obs.target - obs.pos)  # (P, N, 2)
