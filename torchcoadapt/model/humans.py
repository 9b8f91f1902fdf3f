"""Models of the person at the joystick, as ``nn.Module``s that share one interface.

Each step a human turns an :class:`Observation` of the screen into an **intended command**
``u`` (P, N, 2): the joystick deflection it means to apply, in the screen's frame as it believes
it to be. The task then twists that command (the device) before the machine sees it.

After the trials of an update, :meth:`Human.learn` receives an :class:`Outcome` of what
happened, the hook through which learning humans adapt. :attr:`Human.compensation_deg` tells how
far a human currently re-aims against the twist, per learner, in the machine's sign convention
(human + machine = bias when the twist is fully undone).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from torchcoadapt.model.task import unit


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
    """Base class: an observation in, an intended command out, and a hook to learn."""

    def __init__(self, population: int = 1, v_max: float = 1.0) -> None:
        super().__init__()
        self.population = population
        self.v_max = v_max

    def begin(self, N: int, generator: torch.Generator) -> None:
        """Called before the ``N`` trials of an update start (e.g. to draw per-trial noise)."""

    def forward(self, obs: Observation, generator: torch.Generator) -> Tensor:
        """The intended command ``u`` (P, N, 2)."""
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

    def forward(self, obs: Observation, generator: torch.Generator) -> Tensor:
        return self.v_max * unit(obs.target - obs.pos)  # (P, N, 2)
