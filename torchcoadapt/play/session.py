"""One session: the step loop, what it records, the machine's updates and the summary.

Each frame is one step of the task, :func:`~torchcoadapt.engines.step.take_step` (the generic
engine's step, with the command of the input device), and the trial keeps the generic engine's
sums (:class:`~torchcoadapt.engines.step.TrialSums`); after every ``train.trials_per_update``
trials the one learning step (:func:`~torchcoadapt.learning.learning_step`) updates the machine.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig

from torchcoadapt.config.schedule import schedule_of, task_record
from torchcoadapt.config.schema import ConfigError, PlayConfig, PlaySessionConfig, to_play_config
from torchcoadapt.engines.result import Rollout, concat
from torchcoadapt.engines.step import Step, TrialSums, take_step
from torchcoadapt.learning import learn_trial, learning_step, needs_step_sums
from torchcoadapt.learning.factory import make_learners
from torchcoadapt.model.humans import Human
from torchcoadapt.model.noise import trial_seeds
from torchcoadapt.model.policy import machine_angle_deg
from torchcoadapt.model.task import ReachTask, TaskState
from torchcoadapt.play.inputs import (
    INSTRUCTIONS,
    AutoInput,
    InputSource,
    PlayError,
    command,
    import_pygame,
    make_source,
)
from torchcoadapt.play.view import Frame, Screen
from torchcoadapt.records.session import SessionWriter, plain
from torchcoadapt.run.logs import RunLogger, flatten, write_json_atomic
from torchcoadapt.run.metrics import schedule_scalars, update_scalars

BLOCK = 10  # trials in the "first" and "last" blocks of the summary


def new_trial(task: ReachTask, generator: torch.Generator) -> TaskState:
    """A trial that does not start inside its target (a person cannot play a reach of no step)."""
    while True:
        state = task.reset(1, 1, generator)
        if not bool(state.done.any()):
            return state


class SessionEnd(Exception):  # noqa: N818 (control flow, not an error)
    """Escape or window close: the session ends now."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def _fit_schedule(cfg: PlaySessionConfig) -> PlaySessionConfig:
    """The config with ``play.trials`` the schedule's total when blocks are given (refused when
    ``play.trials`` was set to another length)."""
    schedule = schedule_of(cfg)  # blocks counted in trials; refused, if they are, before any window
    if not schedule.given:
        return cfg
    if cfg.play.trials not in (PlayConfig().trials, schedule.total):
        raise ConfigError(
            f"play.trials={cfg.play.trials} is not allowed: schedule.blocks last {schedule.total} trials"
            " in all, and that total is the session's length (leave play.trials out or make it equal)"
        )
    return dataclasses.replace(cfg, play=dataclasses.replace(cfg.play, trials=schedule.total))


def play(
    cfg: PlaySessionConfig | DictConfig,
    run_dir: Path | str,
    *,
    source: InputSource | None = None,
    on_frame: Callable[[Frame], None] | None = None,
    on_start: Callable[[], None] | None = None,
) -> dict[str, Any]:
    """Run an interactive session in ``run_dir``; write ``session.jsonl``, TensorBoard and
    ``summary.json`` there and return the summary.

    ``source`` replaces the input ``play.input`` names (e.g. a gamepad without a device);
    ``on_frame`` is called before every frame's events are read; ``on_start`` once the window and
    the input are open, before the first file is written (the entry point accepts the run then).
    """
    cfg = _fit_schedule(to_play_config(cfg))
    p = cfg.play
    pygame = import_pygame()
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
            session = Session(cfg, Path(run_dir), pygame, source, overlay_code, on_frame)
        except pygame.error as err:
            raise PlayError(
                f"cannot open a window ({err}): run on a machine with a display, or set "
                "SDL_VIDEODRIVER=dummy for a headless check"
            ) from None
        if on_start is not None:
            on_start()
        Path(run_dir).mkdir(parents=True, exist_ok=True)
        return session.run()
    finally:
        pygame.quit()


class Session:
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
        self.task, self.policy = self.learners.task, self.learners.policy
        self.generator = self.learners.generator
        if isinstance(source, AutoInput):  # the model draws as training's person's clock draws
            source.generator = self.generator
        self.screen = Screen(pygame, cfg.env.screen, self.p.window_px)
        self.view = self.screen.view
        self.trial, self.t, self.updates, self.last_reach = 0, 0, 0, ""
        self.state = new_trial(self.task, self.generator)
        self.t0 = time.perf_counter()
        self.records: list[dict[str, Any]] = []  # per completed trial
        self.batch: list[Rollout] = []  # the trials of the update in progress

    # -- helpers

    @property
    def theta_deg(self) -> float:
        return float(machine_angle_deg(self.policy)[0])

    def poll(self, phase: str) -> list[Any]:
        """Handle this frame's events: Escape / close end the session, the overlay key toggles."""
        pg = self.pg
        if self.on_frame is not None:
            state = self.state
            frame = Frame(
                phase, self.trial, self.t, state.pos[0, 0], state.target[0, 0], self.view, self.theta_deg
            )
            self.on_frame(frame)
        events = pg.event.get()
        for event in events:
            if event.type == pg.QUIT:
                raise SessionEnd("closed")
            if event.type == pg.KEYDOWN and event.key == pg.K_ESCAPE:
                raise SessionEnd("escape")
            if event.type == pg.KEYDOWN and event.key == self.overlay_code:
                self.overlay = not self.overlay
            if event.type == pg.KEYDOWN and event.key == pg.K_F12:
                self.screen.save(self.run_dir / f"screenshot-{self.trial:04d}-{self.t:03d}.png")
            self.source.handle(event)
        return events

    def draw(self, show_target: bool = True) -> None:
        env, state = self.cfg.env, self.state
        overlay = None
        if self.overlay:
            overlay = [
                f"theta {self.theta_deg:+.2f} deg (optimum {-self.task.params.bias_deg:+.1f})",
                f"trial {self.trial + 1}, update {self.updates}, adapt {'on' if self.p.adapt else 'off'}",
                f"last reach {self.last_reach or '-'}",
            ]
        self.screen.draw(
            state.pos[0, 0],
            state.target[0, 0] if show_target else None,
            (env.object_radius, env.target_radius),
            f"{min(self.trial + 1, self.p.trials)} / {self.p.trials}",
            overlay,
            self.source.draw,
        )

    def wait_for_press(self, phase: str, title: str, lines: list[str], limit_s: float) -> None:
        """Show a text screen until a key (not Escape) or button is pressed, or ``limit_s`` passes."""
        pg = self.pg
        started = time.perf_counter()
        while True:
            self.screen.text_screen(title, lines)
            events = self.poll(phase)
            if any(e.type in (pg.KEYDOWN, pg.MOUSEBUTTONDOWN, pg.JOYBUTTONDOWN) for e in events):
                return
            if time.perf_counter() - started >= limit_s:
                return
            self.screen.clock.tick(30)

    # -- the session

    def instructions(self) -> None:
        """The instruction screen, until a key or button (not for a model at the controls)."""
        p = self.p
        if not p.instructions or p.input == "auto":
            return
        lines = [
            "Move the white dot into the red target as quickly as you can.",
            INSTRUCTIONS[p.input.value],
            "A new target appears each time you reach one.",
            f"{p.trials} targets in all. Esc ends the session.",
            "",
            "Press a key or button to start.",
        ]
        self.wait_for_press("instructions", "Reach the targets", lines, math.inf)

    def run(self) -> dict[str, Any]:
        cfg, p = self.cfg, self.p
        meta = {"input": p.input.value, "adapt": p.adapt, "source": type(self.source).__name__}
        self.writer = SessionWriter(self.run_dir / "session.jsonl", config=plain(cfg), meta=meta)
        self.logger = RunLogger(self.run_dir, enabled=cfg.log.tensorboard)
        reason = "error"
        try:
            self.instructions()
            while self.trial < p.trials:
                self.run_trial()
                if self.trial < p.trials:
                    self.pause()
            reason = "completed"
        except SessionEnd as stop:
            reason = stop.reason
            self.writer.discard_trial()
        finally:
            self.writer.close(reason)
        summary = self.finish(reason)
        if reason != "closed" and p.summary_s > 0 and p.input != "auto":
            with contextlib.suppress(SessionEnd):
                title = "Thank you: the session is over"
                self.wait_for_press("summary", title, self.summary_lines(), p.summary_s)
        return summary

    def pause(self) -> None:
        """The inter-trial interval: the target is gone, the object stays (paced sessions only)."""
        if self.p.step_hz <= 0 or self.p.inter_trial_s <= 0:
            return
        for _ in range(max(1, round(self.p.inter_trial_s * 30))):
            self.poll("pause")
            self.draw(show_target=False)
            self.screen.clock.tick(30)

    def begin_trial(self) -> int:
        """Set up trial ``self.trial``: its block's task, its start and target; its block's index."""
        k = self.trial
        block = self.schedule.block_at(k)
        if self.schedule.given:  # this trial's block (and drift step); its targets are drawn as before
            self.task.configure(self.schedule.params_at(k))
        self.clamped_in_batch |= self.task.params.clamp
        if k > 0:
            self.state = new_trial(self.task, self.generator)
        self.source.begin_trial()
        return int(block.index)

    def step(self, t: int, seeds: torch.Tensor) -> Step:
        """Step ``t`` of the trial: this frame's events, the input's command, the task's step (recorded)."""
        self.t = t
        self.poll("trial")
        now = time.perf_counter() - self.t0
        state, env = self.state, self.cfg.env
        raw = self.source.read(state.pos[0, 0], state.target[0, 0])
        if self.source.direct:
            u_xy = (raw[0] * env.v_max, raw[1] * env.v_max)
        else:
            u_xy = command(raw, env.v_max, self.p.deadzone, self.p.full_speed)
        u = torch.tensor(u_xy, dtype=state.pos.dtype, device=state.pos.device).reshape(1, 1, 2)  # (1, 1, 2)
        step = take_step(self.task, self.policy, state, u, seeds, t)
        self.state = step.state
        self.record_step(t, now, step, raw, u_xy)
        return step

    def run_trial(self) -> None:
        """One reach, frame by frame, then what it teaches (the model's per-trial learning; the
        machine's update after every ``train.trials_per_update`` trials)."""
        cfg, p = self.cfg, self.p
        block = self.begin_trial()
        start = self.state.pos.clone()  # (1, 1, 2)
        seeds = trial_seeds(self.generator, (1, 1), start.device)  # (2, 1, 1): the policy's noise this trial
        sums = TrialSums.zeros(self.policy, self.state, cfg.estimator.gamma, needs_step_sums(cfg.estimator))
        theta_deg, began = self.theta_deg, time.perf_counter()
        last = len(self.records) == p.trials - 1
        for t in range(cfg.env.max_steps):
            step = self.step(t, seeds)
            sums.add(step)
            self.draw()
            if last and p.screenshot and t == p.screenshot_step:
                self.screen.save(Path(p.screenshot))
            if p.step_hz > 0:
                self.screen.clock.tick(p.step_hz)
            if bool(step.state.done[0, 0]):
                break
        trial = sums.rollout(self.task, start, self.state, engine="person")
        self.end_trial(trial, block, theta_deg, time.perf_counter() - began, start[0, 0].tolist())

    def record_step(
        self, t: int, now: float, step: Step, raw: tuple[float, float], u_xy: tuple[float, float]
    ) -> None:
        self.writer.step(
            trial=self.trial,
            t=t,
            time=now,
            raw=raw,
            u=u_xy,
            x=step.x[0, 0],
            a=step.a[0, 0],
            pos=step.before.pos[0, 0],
            next_pos=step.state.pos[0, 0],
            target=step.state.target[0, 0],
            reward=float(step.r[0, 0]),
        )

    def end_trial(
        self, trial: Rollout, block: int, theta_deg: float, reach_s: float, start: list[float]
    ) -> None:
        """Record the trial just played, let the model learn from it, update after every N."""
        k, state = self.trial, self.state
        steps = int(state.steps[0, 0])
        reached = bool(self.task.reached(state.pos, state.target)[0, 0])
        ret = float(trial.ret[0, 0])
        self.writer.end_trial(
            k,
            steps=steps,
            reached=reached,
            reach_s=round(reach_s, 6),
            theta_deg=theta_deg,
            start=start,
            target=state.target[0, 0].tolist(),
            block=block,
            distortion=task_record(self.task.params),
            **{"return": ret},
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
                "trial/return": ret,
                "trial/reached": float(reached),
                "trial/path_efficiency": float(trial.path_efficiency[0, 0]),
            },
            k,
        )
        self.batch.append(trial)
        self.trial += 1
        if len(self.batch) == self.cfg.train.trials_per_update:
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
        """Write the summary (and close TensorBoard); return it."""
        summary = summarise(self, reason)
        self.logger.hparams(
            flatten(plain(self.cfg)), {"theta_deg": self.theta_deg, "trials": float(len(self.records))}
        )
        self.logger.close()
        write_json_atomic(self.run_dir / "summary.json", summary)
        return summary


def _mean(key: str, block: list[dict[str, Any]]) -> float | None:
    return sum(float(r[key]) for r in block) / len(block) if block else None


def summarise(session: Session, reason: str) -> dict[str, Any]:
    """The session's summary.json: the machine's end, the trials' blocks, the curves."""
    cfg, records, p = session.cfg, session.records, session.p
    return {
        "theta_deg": session.theta_deg,
        "theta0_deg": cfg.policy.theta0_deg,
        "optimum_deg": -cfg.env.bias_deg,
        "trials": len(records),
        "trials_planned": p.trials,
        "trials_per_update": cfg.train.trials_per_update,
        "updates": session.updates,
        "adapt": p.adapt,
        "input": p.input.value,
        "reason": reason,
        "interrupted": reason != "completed",
        "success_rate": _mean("reached", records),
        "reach_s_first": _mean("reach_s", records[:BLOCK]),
        "reach_s_last": _mean("reach_s", records[-BLOCK:]),
        "steps_first": _mean("steps", records[:BLOCK]),
        "steps_last": _mean("steps", records[-BLOCK:]),
        "seed": cfg.seed,
        "session": "session.jsonl",
        "session_s": time.perf_counter() - session.t0,
        **({"blocks": session.schedule.describe()} if session.schedule.given else {}),
        "curves": {key: [r[key] for r in records] for key in ("theta_deg", "human_deg", "steps", "reach_s")},
    }
