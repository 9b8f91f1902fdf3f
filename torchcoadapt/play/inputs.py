"""Where the person's command comes from: keyboard, mouse (a virtual joystick), gamepad, or a
human model (``play.input=auto``), and the command a deflection gives.

An :class:`InputSource` sees every pygame event (:meth:`InputSource.handle`) and gives the current
deflection ``raw`` (2,) in the device frame (:meth:`InputSource.read`): x right, y up, full
deflection 1; :func:`command` turns it into the intended command ``u``.
"""

from __future__ import annotations

import math
import os
from typing import Any

import torch
from torch import Tensor

from torchcoadapt.config.schema import PlaySessionConfig
from torchcoadapt.learning.factory import make_human
from torchcoadapt.model.humans import Human, Observation

STICK = (90, 90, 110)


class PlayError(RuntimeError):
    """The session cannot start (no pygame, no gamepad, ...); the message says what to do."""


class InputSource:
    """Where the person's command comes from. ``handle`` sees every pygame event; ``read`` gives
    the current deflection ``raw`` (2,) in the device frame: x right, y up, full deflection 1."""

    name = "input"
    direct = False  # True: ``read`` is the intended command / v_max itself (no dead zone, no full speed)

    def handle(self, event: Any) -> None:
        """Update the state from one pygame event."""

    def read(self, pos: Tensor, target: Tensor) -> tuple[float, float]:
        """The deflection now; ``pos``, ``target`` (2,) are what the screen shows."""
        raise NotImplementedError

    def begin_trial(self) -> None:
        """Called when a new target appears."""

    def draw(self, surface: Any, pygame: Any) -> None:
        """Draw an input aid (the mouse's virtual stick)."""


class KeyboardInput(InputSource):
    """Arrows or WASD; held keys give a direction (diagonals with two keys), at full deflection."""

    name = "keyboard"

    def __init__(self, pygame: Any) -> None:
        self.pygame = pygame
        k = pygame
        self.directions = {
            k.K_RIGHT: (1, 0),
            k.K_d: (1, 0),
            k.K_LEFT: (-1, 0),
            k.K_a: (-1, 0),
            k.K_UP: (0, 1),
            k.K_w: (0, 1),
            k.K_DOWN: (0, -1),
            k.K_s: (0, -1),
        }
        self.held: set[int] = set()

    def handle(self, event: Any) -> None:
        pg = self.pygame
        if event.type == pg.KEYDOWN and event.key in self.directions:
            self.held.add(event.key)
        elif event.type == pg.KEYUP:
            self.held.discard(event.key)
        elif event.type == pg.WINDOWFOCUSLOST:
            self.held.clear()

    def read(self, pos: Tensor, target: Tensor) -> tuple[float, float]:
        x = sum(self.directions[key][0] for key in self.held)
        y = sum(self.directions[key][1] for key in self.held)
        n = math.hypot(x, y)
        return (x / n, y / n) if n > 0 else (0.0, 0.0)


class MouseInput(InputSource):
    """A virtual joystick: the pointer's offset from where the button went down.

    ``radius_px`` pixels of offset is a full deflection; releasing the button centres the stick.
    """

    name = "mouse"

    def __init__(self, pygame: Any, radius_px: int) -> None:
        self.pygame = pygame
        self.radius_px = radius_px
        self.origin: tuple[int, int] | None = None
        self.pointer: tuple[int, int] = (0, 0)

    def handle(self, event: Any) -> None:
        pg = self.pygame
        if event.type == pg.MOUSEBUTTONDOWN and event.button == 1:
            self.origin = self.pointer = tuple(event.pos)
        elif event.type == pg.MOUSEMOTION:
            self.pointer = tuple(event.pos)
        elif (event.type == pg.MOUSEBUTTONUP and event.button == 1) or event.type == pg.WINDOWFOCUSLOST:
            self.origin = None

    def read(self, pos: Tensor, target: Tensor) -> tuple[float, float]:
        if self.origin is None:
            return (0.0, 0.0)
        x = (self.pointer[0] - self.origin[0]) / self.radius_px
        y = -(self.pointer[1] - self.origin[1]) / self.radius_px  # pixel rows grow downwards
        n = math.hypot(x, y)
        return (x / n, y / n) if n > 1 else (x, y)

    def draw(self, surface: Any, pygame: Any) -> None:
        if self.origin is not None:
            pygame.draw.circle(surface, STICK, self.origin, self.radius_px, width=1)
            pygame.draw.line(surface, STICK, self.origin, self.pointer, width=2)


class GamepadInput(InputSource):
    """An analog stick: the last JOYAXISMOTION values of ``axes = (x, y)`` (y flipped: up is +)."""

    name = "gamepad"

    def __init__(self, pygame: Any, axes: tuple[int, int] = (0, 1)) -> None:
        self.pygame = pygame
        self.axes = axes
        self.values = [0.0, 0.0]
        self.devices: list[Any] = []

    def open(self) -> GamepadInput:
        """Open every connected joystick (pygame sends axis events only for opened ones)."""
        pg = self.pygame
        count = pg.joystick.get_count()
        if count == 0:
            raise PlayError(
                "play.input=gamepad but pygame sees no gamepad or joystick: connect one "
                "(and restart), or use play.input=keyboard or play.input=mouse"
            )
        self.devices = [pg.joystick.Joystick(i) for i in range(count)]
        for device in self.devices:
            device.init()
        return self

    def handle(self, event: Any) -> None:
        pg = self.pygame
        if event.type == pg.JOYAXISMOTION and event.axis in self.axes:
            self.values[self.axes.index(event.axis)] = float(event.value)
        elif event.type == pg.JOYDEVICEADDED:
            self.devices.append(pg.joystick.Joystick(event.device_index))

    def read(self, pos: Tensor, target: Tensor) -> tuple[float, float]:
        x, y = self.values[0], -self.values[1]
        n = math.hypot(x, y)
        return (x / n, y / n) if n > 1 else (x, y)


class AutoInput(InputSource):
    """A human model steers (``play.input=auto``): for demos, screenshots and checks."""

    name = "auto"
    direct = True

    def __init__(self, human: Human, v_max: float, generator: torch.Generator) -> None:
        self.human = human
        self.v_max = v_max
        self.generator = generator

    def begin_trial(self) -> None:
        self.human.begin(1, self.generator)

    def read(self, pos: Tensor, target: Tensor) -> tuple[float, float]:
        obs = Observation(
            pos=pos[None, None], target=target[None, None], live=torch.ones(1, 1, dtype=torch.bool)
        )
        u = self.human(obs, self.generator)[0, 0] / self.v_max  # (2,)
        return (float(u[0]), float(u[1]))


def command(raw: tuple[float, float], v_max: float, deadzone: float, full_speed: bool) -> tuple[float, float]:
    """The intended command ``u`` of a deflection: 0 inside the dead zone; else full speed ``v_max``
    in its direction (the paper's human), or ``v_max min(|raw|, 1)`` with ``full_speed=False``."""
    n = math.hypot(*raw)
    if n <= deadzone or n == 0:
        return (0.0, 0.0)
    speed = v_max if full_speed else v_max * min(n, 1.0)
    return (speed * raw[0] / n, speed * raw[1] / n)


INSTRUCTIONS = {
    "keyboard": "Steer with the arrow keys (or W A S D); two keys go diagonally.",
    "mouse": "Press and hold the mouse button, then drag: the dot goes the way you drag.",
    "gamepad": "Steer with the stick.",
    "auto": "A model steers.",
}


def import_pygame() -> Any:
    """pygame, or :class:`PlayError` saying how to install it."""
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    try:
        import pygame
    except ImportError:
        raise PlayError("pygame is not installed: pip install 'torchcoadapt[play]'") from None
    return pygame


def make_source(cfg: PlaySessionConfig, pygame: Any) -> InputSource:
    """The input source ``play.input`` names (a gamepad must be connected)."""
    p = cfg.play
    if p.input == "keyboard":
        return KeyboardInput(pygame)
    if p.input == "mouse":
        return MouseInput(pygame, p.mouse_radius_px)
    if p.input == "gamepad":
        return GamepadInput(pygame, tuple(p.gamepad_axes)).open()
    human = make_human(cfg.human, 1, cfg.env.v_max).to(cfg.torch_device, cfg.torch_dtype)
    return AutoInput(human, cfg.env.v_max, torch.Generator(device=cfg.torch_device).manual_seed(cfg.seed + 1))
