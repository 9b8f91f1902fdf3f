"""A person in the loop: ``python -m torchcoadapt.play play.input=keyboard``.

A pygame window shows the ``env.screen`` x ``env.screen`` screen scaled to ``play.window_px``, the
object and the target. Each frame is one task step::

    raw_t                                    the input device, full deflection 1, y up   (2,)
    u_t = v_max raw_t / |raw_t|              intended command (full speed past the dead zone;
                                             play.full_speed=false: v_max min(|raw_t|, 1) raw_t / |raw_t|)
    x_t = R(gamma_bias) u_t                  the hidden twist; what the machine sees   (1, 1, 2)
    a_t ~ N(R(theta) x_t, Sigma)             the machine's action, the screen velocity (1, 1, 2)
    psi_k += grad_theta log pi(a_t | x_t)    the trial's score sum                      (1, 1, D)
    R_k   += gamma^t r_t                     the trial's discounted return              (1, 1)

A trial (one reach, ``P = N = 1``) ends when the object's centre is within the target or after
``env.max_steps`` steps. After every ``train.trials_per_update`` trials the configured estimator
turns the batch ``psi (1, N, D)``, ``R (1, N)`` into ``g`` and the configured optimiser steps
``theta <- theta + lr g``, exactly as in training; ``play.adapt=false`` logs ``g`` but keeps
``theta`` frozen (the control condition).

A session runs on a person's clock (``train.timeline=person``, conf/play.yaml): with
``play.input=auto`` the human model learns after every trial (``learn_trial``), as training on that
timeline simulates it. The policy's noise is the counter-based noise of training
(:mod:`torchcoadapt.model.noise`, two seed words per trial) and the model draws from the session's
generator, so that a session steered by a model and training on the person's timeline with
``train.population=1`` and the same seed follow the same trajectory (tests/test_timeline.py).

Everything is recorded in ``session.jsonl`` (:mod:`torchcoadapt.records.session`) in the run directory,
with TensorBoard scalars and ``summary.json`` as in training. Keys: Escape ends the session,
``play.overlay_key`` (F1) toggles the experimenter's overlay, F12 saves a screenshot.

:func:`play` does the work (tests drive it with posted events through ``on_frame``);
:func:`main` is the thin Hydra entry point.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Any

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig
from torch import Tensor

from torchcoadapt import conf_dir
from torchcoadapt.config.compose import checked, freeze_imports, plural
from torchcoadapt.config.schedule import schedule_of, task_record
from torchcoadapt.config.schema import ConfigError, PlayConfig, PlaySessionConfig, register, to_play_config
from torchcoadapt.engines.result import assemble, concat
from torchcoadapt.learning import learn_trial, learning_step, needs_step_sums
from torchcoadapt.learning.factory import make_human, make_learners
from torchcoadapt.model.estimators import StepSums
from torchcoadapt.model.humans import Human, Observation
from torchcoadapt.model.noise import gaussian_pairs, trial_seeds
from torchcoadapt.model.policy import machine_angle_deg
from torchcoadapt.model.scores import per_trial_scores
from torchcoadapt.model.task import ReachTask, TaskState
from torchcoadapt.records.rundir import RunDirError, commit_records, lock, release, undo
from torchcoadapt.records.session import SessionWriter
from torchcoadapt.run.logs import RunLogger, flatten, write_json_atomic
from torchcoadapt.run.metrics import schedule_scalars, update_scalars

log = logging.getLogger("torchcoadapt.play")

BACKGROUND = (18, 18, 26)
OBJECT = (235, 235, 235)
TARGET = (225, 70, 60)
TEXT = (150, 150, 165)
STICK = (90, 90, 110)
OVERLAY = (200, 200, 120)
BLOCK = 10  # trials in the "first" and "last" blocks of the summary


class PlayError(RuntimeError):
    """The session cannot start (no pygame, no gamepad, ...); the message says what to do."""


# ---------------------------------------------------------------------------------------- input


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


# ---------------------------------------------------------------------------------------- screen


@dataclass
class View:
    """Screen units to window pixels: x right, y up on the screen; pixel rows grow downwards."""

    screen: float
    window_px: int

    @property
    def scale(self) -> float:
        return self.window_px / self.screen

    def to_px(self, xy: Tensor | tuple[float, float]) -> tuple[int, int]:
        x, y = float(xy[0]), float(xy[1])
        return (round(x * self.scale), round(self.window_px - y * self.scale))


@dataclass
class Frame:
    """What ``on_frame`` sees before each frame's events are read (tests post events from it)."""

    phase: str  # "instructions", "trial", "pause" or "summary"
    trial: int  # 0-based index of the trial in progress (or next)
    t: int  # step within the trial
    pos: Tensor  # (2,) object centre
    target: Tensor  # (2,) target centre
    view: View
    theta_deg: float


def _wrap(font: Any, line: str, width: int) -> list[str]:
    """Split ``line`` at spaces into pieces no wider than ``width`` pixels (a long word stays whole)."""
    out, current = [], ""
    for word in line.split(" "):
        trial = f"{current} {word}" if current else word
        if current and font.size(trial)[0] > width:
            out.append(current)
            current = word
        else:
            current = trial
    return [*out, current]


def _text(surface: Any, font: Any, lines: list[str], topleft: tuple[int, int], colour: Any = TEXT) -> None:
    x, y = topleft
    width = surface.get_width() - x - 8
    for line in lines:
        for piece in _wrap(font, line, width):
            surface.blit(font.render(piece, True, colour), (x, y))
            y += font.get_linesize()


INSTRUCTIONS = {
    "keyboard": "Steer with the arrow keys (or W A S D); two keys go diagonally.",
    "mouse": "Press and hold the mouse button, then drag: the dot goes the way you drag.",
    "gamepad": "Steer with the stick.",
    "auto": "A model steers.",
}


# ---------------------------------------------------------------------------------------- session


def _plain(obj: Any) -> Any:
    """A dataclass as JSON-ready dicts, lists and scalars (enums by their value)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: _plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Enum):
        return obj.value
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    return obj


def _import_pygame() -> Any:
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


def _new_trial(task: ReachTask, generator: torch.Generator) -> TaskState:
    """A trial that does not start inside its target (a person cannot play a reach of no step)."""
    while True:
        state = task.reset(1, 1, generator)
        if not bool(state.done.any()):
            return state


class _SessionEnd(Exception):  # noqa: N818 (control flow, not an error)
    """Escape or window close: the session ends now."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def play(
    cfg: PlaySessionConfig | DictConfig,
    run_dir: Path | str,
    *,
    source: InputSource | None = None,
    on_frame: Callable[[Frame], None] | None = None,
) -> dict[str, Any]:
    """Run an interactive session in ``run_dir``; write ``session.jsonl``, TensorBoard and
    ``summary.json`` there and return the summary.

    ``source`` replaces the input ``play.input`` names (e.g. a gamepad without a device);
    ``on_frame`` is called before every frame's events are read.
    """
    cfg = to_play_config(cfg)
    schedule = schedule_of(cfg)  # blocks counted in trials; refused, if they are, before any window
    if schedule.given:
        if cfg.play.trials not in (PlayConfig().trials, schedule.total):
            raise ConfigError(
                f"play.trials={cfg.play.trials} is not allowed: schedule.blocks last {schedule.total} trials"
                " in all, and that total is the session's length (leave play.trials out or make it equal)"
            )
        cfg = dataclasses.replace(cfg, play=dataclasses.replace(cfg.play, trials=schedule.total))
    p = cfg.play
    pygame = _import_pygame()
    run_dir = Path(run_dir)
    # Only what a session needs: no audio device is opened.
    pygame.display.init()
    pygame.font.init()
    pygame.joystick.init()
    try:
        try:
            overlay_code = pygame.key.key_code(p.overlay_key)
        except ValueError:
            raise ConfigError(
                f"play.overlay_key={p.overlay_key!r} is not allowed: play.overlay_key must be a pygame key "
                "name, e.g. f1, o, tab"
            ) from None
        source = source or make_source(cfg, pygame)
        try:
            session = _Session(cfg, run_dir, pygame, source, overlay_code, on_frame)
        except pygame.error as err:
            raise PlayError(
                f"cannot open a window ({err}): run on a machine with a display, or set "
                "SDL_VIDEODRIVER=dummy for a headless check"
            ) from None
        run_dir.mkdir(parents=True, exist_ok=True)
        return session.run()
    finally:
        pygame.quit()


class _Session:
    """The state of one session; :meth:`run` is its life from the instructions to the summary."""

    def __init__(
        self,
        cfg: PlaySessionConfig,
        run_dir: Path,
        pygame: Any,
        source: InputSource,
        overlay_code: int,
        on_frame: Callable[[Frame], None] | None,
    ) -> None:
        self.cfg, self.p, self.run_dir, self.pg, self.source = cfg, cfg.play, run_dir, pygame, source
        self.overlay_code, self.on_frame, self.overlay = overlay_code, on_frame, cfg.play.overlay
        # The person at the controls: a human model with play.input=auto (it learns as in training),
        # else a person whose learning is theirs, not the model's.
        person = source.human if isinstance(source, AutoInput) else Human(1, cfg.env.v_max)
        self.learners = make_learners(cfg, population=1, human=person)
        self.schedule = schedule_of(cfg)  # its blocks count trials
        self.clamped_in_batch = False
        self.task, self.policy, self.generator = (
            self.learners.task,
            self.learners.policy,
            self.learners.generator,
        )
        if isinstance(source, AutoInput):  # the model draws as training's person's clock draws
            source.generator = self.generator
        self.view = View(cfg.env.screen, self.p.window_px)
        self.surface = pygame.display.set_mode((self.p.window_px, self.p.window_px))
        pygame.display.set_caption("torchcoadapt")
        self.font = pygame.font.Font(None, max(18, self.p.window_px // 28))
        self.big = pygame.font.Font(None, max(24, self.p.window_px // 18))
        self.clock = pygame.time.Clock()
        self.trial, self.t, self.updates, self.last_reach = 0, 0, 0, ""
        self.state = _new_trial(self.task, self.generator)
        self.t0 = time.perf_counter()

    # -- helpers

    @property
    def theta_deg(self) -> float:
        return float(machine_angle_deg(self.policy)[0])

    def poll(self, phase: str) -> list[Any]:
        """Handle this frame's events: Escape / close end the session, the overlay key toggles."""
        pg = self.pg
        if self.on_frame is not None:
            self.on_frame(
                Frame(
                    phase,
                    self.trial,
                    self.t,
                    self.state.pos[0, 0],
                    self.state.target[0, 0],
                    self.view,
                    self.theta_deg,
                )
            )
        events = pg.event.get()
        for event in events:
            if event.type == pg.QUIT:
                raise _SessionEnd("closed")
            if event.type == pg.KEYDOWN and event.key == pg.K_ESCAPE:
                raise _SessionEnd("escape")
            if event.type == pg.KEYDOWN and event.key == self.overlay_code:
                self.overlay = not self.overlay
            if event.type == pg.KEYDOWN and event.key == pg.K_F12:
                self.save(self.run_dir / f"screenshot-{self.trial:04d}-{self.t:03d}.png")
            self.source.handle(event)
        return events

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.pg.image.save(self.surface, str(path))
        log.info("screenshot: %s", path)

    def draw(self, show_target: bool = True) -> None:
        pg, s, v, env = self.pg, self.surface, self.view, self.cfg.env
        s.fill(BACKGROUND)
        if show_target:
            radius = max(3, round(env.target_radius * v.scale))
            pg.draw.circle(s, TARGET, v.to_px(self.state.target[0, 0]), radius)
        pg.draw.circle(s, OBJECT, v.to_px(self.state.pos[0, 0]), max(3, round(env.object_radius * v.scale)))
        self.source.draw(s, pg)
        _text(s, self.font, [f"{min(self.trial + 1, self.p.trials)} / {self.p.trials}"], (8, 6))
        if self.overlay:
            lines = [
                f"theta {self.theta_deg:+.2f} deg (optimum {-self.task.params.bias_deg:+.1f})",
                f"trial {self.trial + 1}, update {self.updates}, adapt {'on' if self.p.adapt else 'off'}",
                f"last reach {self.last_reach or '-'}",
            ]
            _text(s, self.font, lines, (self.p.window_px // 2, 6), OVERLAY)
        pg.display.flip()

    def screen_of_text(self, title: str, lines: list[str]) -> None:
        self.surface.fill(BACKGROUND)
        _text(self.surface, self.big, [title], (30, 30), OBJECT)
        _text(self.surface, self.font, lines, (30, 30 + 2 * self.big.get_linesize()))
        self.pg.display.flip()

    def wait_for_press(self, phase: str, title: str, lines: list[str], limit_s: float) -> None:
        """Show a text screen until a key (not Escape) or button is pressed, or ``limit_s`` passes."""
        pg = self.pg
        started = time.perf_counter()
        while True:
            self.screen_of_text(title, lines)
            events = self.poll(phase)
            if any(e.type in (pg.KEYDOWN, pg.MOUSEBUTTONDOWN, pg.JOYBUTTONDOWN) for e in events):
                return
            if time.perf_counter() - started >= limit_s:
                return
            self.clock.tick(30)

    # -- the session

    def run(self) -> dict[str, Any]:
        cfg, p = self.cfg, self.p
        self.writer = SessionWriter(
            self.run_dir / "session.jsonl",
            config=_plain(cfg),
            meta={"input": p.input.value, "adapt": p.adapt, "source": type(self.source).__name__},
        )
        self.logger = RunLogger(self.run_dir, enabled=cfg.log.tensorboard)
        self.records: list[dict[str, Any]] = []  # per completed trial
        self.batch: list[dict[str, Tensor]] = []  # the trials of the update in progress
        reason = "error"
        try:
            if p.instructions and p.input != "auto":
                lines = [
                    "Move the white dot into the red target as quickly as you can.",
                    INSTRUCTIONS[p.input.value],
                    "A new target appears each time you reach one.",
                    f"{p.trials} targets in all. Esc ends the session.",
                    "",
                    "Press a key or button to start.",
                ]
                self.wait_for_press("instructions", "Reach the targets", lines, math.inf)
            while self.trial < p.trials:
                self.run_trial()
                if self.trial < p.trials:
                    self.pause()
            reason = "completed"
        except _SessionEnd as stop:
            reason = stop.reason
            self.writer.discard_trial()
        finally:
            self.writer.close(reason)
        summary = self.finish(reason)
        if reason != "closed" and p.summary_s > 0 and p.input != "auto":
            with contextlib.suppress(_SessionEnd):
                self.wait_for_press(
                    "summary", "Thank you: the session is over", self.summary_lines(), p.summary_s
                )
        return summary

    def pause(self) -> None:
        """The inter-trial interval: the target is gone, the object stays (paced sessions only)."""
        if self.p.step_hz <= 0 or self.p.inter_trial_s <= 0:
            return
        frames = max(1, round(self.p.inter_trial_s * 30))
        for _ in range(frames):
            self.poll("pause")
            self.draw(show_target=False)
            self.clock.tick(30)

    def run_trial(self) -> None:
        cfg, p, task, policy = self.cfg, self.p, self.task, self.policy
        k = self.trial
        block = self.schedule.block_at(k)
        if self.schedule.given:  # this trial's block (and drift step); its targets are drawn as before
            task.configure(self.schedule.params_at(k))
        self.clamped_in_batch |= task.params.clamp
        if k > 0:
            self.state = _new_trial(task, self.generator)
        state = self.state
        self.source.begin_trial()
        dtype, device = state.pos.dtype, state.pos.device
        seeds = trial_seeds(self.generator, (1, 1), device)  # (2, 1, 1): the policy's noise this trial
        scores: list[Tensor] = []  # per step: (1, 1, D) grad log pi(a_t | x_t)
        rewards: list[Tensor] = []  # per step: (1, 1) r_t
        ret = torch.zeros(1, 1, dtype=dtype, device=device)  # (1, 1)
        path_length = torch.zeros(1, 1, dtype=dtype, device=device)  # (1, 1)
        first_action = torch.zeros(1, 1, 2, dtype=dtype, device=device)  # (1, 1, 2)
        start, target = state.pos[0, 0].clone(), state.target[0, 0].clone()  # (2,), (2,)
        theta_deg = self.theta_deg
        gamma, discount = cfg.estimator.gamma, 1.0
        began = time.perf_counter()
        last = len(self.records) == p.trials - 1
        for t in range(cfg.env.max_steps):
            self.t = t
            self.poll("trial")
            now = time.perf_counter() - self.t0
            raw = self.source.read(state.pos[0, 0], state.target[0, 0])
            if self.source.direct:
                u_xy = (raw[0] * cfg.env.v_max, raw[1] * cfg.env.v_max)
            else:
                u_xy = command(raw, cfg.env.v_max, p.deadzone, p.full_speed)
            u = torch.tensor(u_xy, dtype=dtype, device=device).reshape(1, 1, 2)  # (1, 1, 2)
            x = task.joystick(u)  # (1, 1, 2)
            a = policy.sample(x, gaussian_pairs(seeds, t, dtype))  # (1, 1, 2)
            scores.append(per_trial_scores(policy, x, a))  # (1, 1, D)
            if t == 0:
                first_action = task.shown(state, a)  # the first screen motion (straight on, if clamped)
            prev = state.pos
            state, r = task.step(state, a)
            self.state = state
            rewards.append(r)
            ret += discount * r
            discount *= gamma
            path_length += torch.linalg.vector_norm(state.pos - prev, dim=-1)
            self.writer.step(
                trial=k,
                t=t,
                time=now,
                raw=raw,
                u=u_xy,
                x=x[0, 0],
                a=a[0, 0],
                pos=prev[0, 0],
                next_pos=state.pos[0, 0],
                target=target,
                reward=float(r[0, 0]),
            )
            self.draw()
            if last and p.screenshot and t == p.screenshot_step:
                self.save(Path(p.screenshot))
            if p.step_hz > 0:
                self.clock.tick(p.step_hz)
            if bool(state.done[0, 0]):
                break
        steps = int(state.steps[0, 0])
        reached = bool(task.reached(state.pos, state.target)[0, 0])
        reach_s = time.perf_counter() - began
        score = torch.stack(scores, 2)  # (1, 1, T', D)
        trial = assemble(
            psi=score.sum(2),
            ret=ret,
            reward_sum=torch.stack(rewards, 2).sum(2),
            steps=state.steps.clone(),
            start=start.reshape(1, 1, 2),
            target=target.reshape(1, 1, 2),
            end_distance=torch.linalg.vector_norm(state.target - state.pos, dim=-1),
            first_action=first_action,
            path_length=path_length,
            target_radius=cfg.env.target_radius,
            engine="person",
            step_sums=(
                StepSums.of(score, torch.stack(rewards, 2), gamma, T=cfg.env.max_steps)
                if needs_step_sums(cfg.estimator)
                else None
            ),
        )
        efficiency = trial.path_efficiency
        self.writer.end_trial(
            k,
            steps=steps,
            reached=reached,
            reach_s=round(reach_s, 6),
            theta_deg=theta_deg,
            start=start.tolist(),
            target=target.tolist(),
            block=block.index,
            distortion=task_record(task.params),
            **{"return": float(ret[0, 0])},
        )
        human_deg = float(self.learners.human.compensation_deg[0])  # at the trial's start
        learn_trial(self.learners, trial)  # a person's clock: the model learns from this trial
        record = {"steps": steps, "reached": reached, "reach_s": reach_s, "theta_deg": theta_deg}
        self.records.append({**record, "human_deg": human_deg})
        self.last_reach = f"{reach_s:.2f} s ({steps} steps{'' if reached else ', missed'})"
        self.logger.scalars(
            {
                "trial/theta_deg": theta_deg,
                "trial/steps": float(steps),
                "trial/reach_s": reach_s,
                "trial/return": float(ret[0, 0]),
                "trial/reached": float(reached),
                "trial/path_efficiency": float(efficiency[0, 0]),
            },
            k,
        )
        self.batch.append(trial)
        self.trial += 1
        if len(self.batch) == cfg.train.trials_per_update:
            self.update()

    def update(self) -> None:
        """The learning step on the ``N`` trials just played, as training runs it (with
        ``estimator.until_converged`` the step may wait for further chunks of ``N`` trials)."""
        batch = concat(self.batch)  # psi (1, N, D), ret (1, N), ...
        self.batch = []
        before = self.theta_deg
        # The machine does not learn from an update that holds error-clamp trials.
        adapt, self.clamped_in_batch = self.p.adapt and not self.clamped_in_batch, False
        upd = learning_step(self.learners, trials=batch, adapt=adapt)
        if upd is None:  # until converged: the next chunk of trials is still to be played
            return
        est = upd.est  # grad, baseline (1, D)
        self.writer.update(
            update=self.updates,
            after_trial=self.trial - 1,
            applied=adapt,
            grad=est.grad[0].tolist(),
            baseline=est.baseline[0].tolist(),
            theta_deg_before=before,
            theta_deg=self.theta_deg,
        )
        theta = machine_angle_deg(self.policy)  # (1,)
        human = self.learners.human.compensation_deg.to(theta)
        values = update_scalars(self.learners, upd, theta, human, self.task.params.bias_deg)
        if self.schedule.given:
            values |= schedule_scalars(self.schedule, self.trial - 1)
        self.logger.scalars(values, self.updates)
        self.updates += 1

    def summary_lines(self) -> list[str]:
        reach = [r["reach_s"] for r in self.records]
        lines = [f"{len(reach)} trials, {sum(r['reached'] for r in self.records)} targets reached."]
        if reach:
            first = reach[:BLOCK]
            lines.append(f"Mean time, first {len(first)}: {sum(first) / len(first):.2f} s")
            last = reach[-BLOCK:]
            lines.append(f"Mean time, last {len(last)}: {sum(last) / len(last):.2f} s")
        return [*lines, "", "Press a key to close."]

    def finish(self, reason: str) -> dict[str, Any]:
        cfg, records = self.cfg, self.records
        n = len(records)

        def block_mean(key: str, block: list[dict[str, Any]]) -> float | None:
            return sum(float(r[key]) for r in block) / len(block) if block else None

        summary: dict[str, Any] = {
            "theta_deg": self.theta_deg,
            "theta0_deg": cfg.policy.theta0_deg,
            "optimum_deg": -cfg.env.bias_deg,
            "trials": n,
            "trials_planned": self.p.trials,
            "trials_per_update": cfg.train.trials_per_update,
            "updates": self.updates,
            "adapt": self.p.adapt,
            "input": self.p.input.value,
            "reason": reason,
            "interrupted": reason != "completed",
            "success_rate": block_mean("reached", records),
            "reach_s_first": block_mean("reach_s", records[:BLOCK]),
            "reach_s_last": block_mean("reach_s", records[-BLOCK:]),
            "steps_first": block_mean("steps", records[:BLOCK]),
            "steps_last": block_mean("steps", records[-BLOCK:]),
            "seed": cfg.seed,
            "session": "session.jsonl",
            "session_s": time.perf_counter() - self.t0,
            **({"blocks": self.schedule.describe()} if self.schedule.given else {}),
            "curves": {
                "theta_deg": [r["theta_deg"] for r in records],
                "human_deg": [r["human_deg"] for r in records],
                "steps": [r["steps"] for r in records],
                "reach_s": [r["reach_s"] for r in records],
            },
        }
        self.logger.hparams(flatten(_plain(cfg)), {"theta_deg": self.theta_deg, "trials": float(n)})
        self.logger.close()
        write_json_atomic(self.run_dir / "summary.json", summary)
        return summary


register()


@checked("play", to_play_config)
@hydra.main(version_base="1.3", config_path=str(conf_dir()), config_name="play")
def main(cfg: DictConfig) -> None:
    try:
        _main(cfg)
    finally:  # the run directory is free again once the command ends
        release(Path(HydraConfig.get().runtime.output_dir))


def _main(cfg: DictConfig) -> None:
    hydra_cfg = HydraConfig.get()
    run_dir, records = Path(hydra_cfg.runtime.output_dir), hydra_cfg.output_subdir
    try:
        lock(run_dir)  # held since the session started (multirun jobs: taken here)
        config = to_play_config(cfg)
        if (run_dir / "session.jsonl").exists():
            raise PlayError(
                f"{run_dir} already holds a session (session.jsonl); choose another hydra.run.dir "
                "(the default, outputs/play/<date>/<time>, is new for every session)"
            )
        commit_records(run_dir, records)
        log.info("run directory: %s", run_dir)
        summary = play(config, run_dir)
    except (ConfigError, PlayError, RunDirError) as err:
        log.error("%s", err)
        undo(run_dir, records)
        sys.exit(2)
    log.info(
        "%s (%s), %s, theta %.2f deg (optimum %.1f); session: %s",
        plural(summary["trials"], "trial"),
        summary["reason"],
        plural(summary["updates"], "update"),
        summary["theta_deg"],
        summary["optimum_deg"],
        run_dir / "session.jsonl",
    )


if __name__ == "__main__":
    freeze_imports()
    main()
