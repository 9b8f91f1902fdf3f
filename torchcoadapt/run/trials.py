"""``train.record_trials=K``: the trials of a run's first ``K`` learners, step by step, in the session format.

Each recorded learner ``p`` gets ``<run dir>/trials/learner_<p>/session.jsonl``
(:mod:`torchcoadapt.records.session`, the format ``play`` writes and ``python -m
torchcoadapt.fit`` reads), so that a simulated population can be fitted like people. A step line
holds the human's command ``u`` (``raw`` is ``u / v_max``: a simulated human has no device), the
twisted joystick ``x``, the machine's action ``a``, the object before and after the step, the
target and the reward; a trial line the trial's steps, whether it reached the target, its
discounted return (``estimator.gamma``), its start and target, the schedule's block, the trial's
distortion and clamp, and ``theta_deg``, the machine's rotation as the trial met it (the update's,
before its step). ``time`` is simulated time, ``dt`` a step.

How: the fast engines keep no per-step data, so a recorded run goes to the generic engine. The
recorder makes the run's human and machine instances of recording subclasses of their own classes
(the same objects, the same state and checkpoints): the human's command and the machine's sampled
action are kept for the first ``K`` learners as the generic loop asks for them, and the step's
outcome is the task's own :meth:`~torchcoadapt.model.task.ReachTask.step` of them. Those
subclasses are not the exact classes the fast engines write out, so the engine chooser sends every
rollout to the generic engine and says so once in the run's log (``... RecordingAdaptiveHuman with
RecordingRotationPolicy runs on the generic engine``). The generic engine simulates the same trials
as the others for a seed (to the engines' stated tolerance, tests/test_native.py), so recording
changes the run's speed, not its results.

The trials of one update are written when the update ends (each trial's lines in one synced write,
as ``play`` does); a run that is stopped keeps the trials of its finished updates. A resumed run
does not record (its earlier trials stay as they were written; a warning says so).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from torchcoadapt.config.schedule import Schedule, task_record
from torchcoadapt.config.schema import Config
from torchcoadapt.learning.step import Learners, Update
from torchcoadapt.model.humans import Observation
from torchcoadapt.model.task import TaskParams, TaskState
from torchcoadapt.records.session import SessionWriter, plain

log = logging.getLogger("torchcoadapt.run.trials")

FOLDER = "trials"
"""The recorded trials' folder inside the run directory."""


def session_path(run_dir: Path | str, learner: int) -> Path:
    """Where learner ``learner``'s recorded trials are."""
    return Path(run_dir) / FOLDER / f"learner_{learner}" / "session.jsonl"


@dataclass
class _Segment:
    """The steps of one rollout call (``n`` trials per learner), all under one task."""

    params: TaskParams
    steps: list[dict[str, Tensor]] = field(default_factory=list)


class _RecordingHuman:
    """Mixed into the human's own class: keeps the command of every step."""

    _recorder: TrialRecorder

    def begin(self, N: int, generator: torch.Generator) -> None:
        super().begin(N, generator)  # type: ignore[misc]
        self._recorder._begin()

    def forward(self, obs: Observation, generator: torch.Generator) -> Tensor:
        u = super().forward(obs, generator)  # type: ignore[misc]
        self._recorder._command(obs, u)
        return u


class _RecordingPolicy:
    """Mixed into the machine's own class: keeps the action of every step."""

    _recorder: TrialRecorder

    def sample(self, x: Tensor, eps: Tensor) -> Tensor:
        a = super().sample(x, eps)  # type: ignore[misc]
        self._recorder._action(x, a)
        return a


def _recording(obj: Any, mixin: type, recorder: TrialRecorder) -> None:
    """Make ``obj`` an instance of ``Recording<its class>`` (the mixin first), in place."""
    cls = type(obj)
    obj.__class__ = type(f"Recording{cls.__name__}", (mixin, cls), {"__module__": __name__})
    obj._recorder = recorder


class TrialRecorder:
    """Records the trials of learners ``0 .. K-1`` of ``learners`` into ``run_dir``'s
    :data:`FOLDER` (module docstring). Call :meth:`update` after each update, :meth:`close` at the end."""

    def __init__(
        self, run_dir: Path | str, cfg: Config, learners: Learners, schedule: Schedule, K: int
    ) -> None:
        self.K, self.cfg, self.learners, self.schedule = K, cfg, learners, schedule
        self.task = learners.task
        config = plain(cfg)
        self.writers = [
            SessionWriter(session_path(run_dir, p), config, meta={"recorded_by": "train", "learner": p})
            for p in range(K)
        ]
        self.segments: list[_Segment] = []
        self._obs: tuple[Tensor, Tensor, Tensor, Tensor] | None = None
        self.trials = 0  # trials written per learner
        self.clock = [0] * K  # each learner's simulated steps so far (its session's time, in dt)
        _recording(learners.human, _RecordingHuman, self)
        _recording(learners.policy, _RecordingPolicy, self)

    # --- called from inside the generic loop -------------------------------------------------------

    def _begin(self) -> None:
        self.segments.append(_Segment(params=self.task.params))

    def _command(self, obs: Observation, u: Tensor) -> None:
        K = self.K
        self._obs = (obs.pos[:K].detach(), obs.target[:K].detach(), obs.live[:K].clone(), u[:K].detach())

    def _action(self, x: Tensor, a: Tensor) -> None:
        if self._obs is None or not self.segments:
            return
        pos, target, live, u = self._obs
        self._obs = None
        K = self.K
        a = a[:K].detach()
        state = TaskState(pos=pos, target=target, done=~live, steps=torch.zeros_like(live, dtype=torch.int64))
        after, r = self.task.step(state, a)
        step = {"pos": pos, "target": target, "live": live, "u": u, "x": x[:K].detach(), "a": a}
        self.segments[-1].steps.append(step | {"next_pos": after.pos, "r": r})

    # --- called by train --------------------------------------------------------------------------------

    def update(self, upd: Update, index: int) -> None:
        """Write the trials the update ``index`` simulated (all its chunks) and forget them."""
        theta = (upd.met.theta_deg if upd.met is not None else torch.zeros(self.learners.population))[
            : self.K
        ]
        first = index * self.cfg.train.trials_per_update
        k = 0
        for seg in self.segments:
            if not seg.steps:
                continue
            n = seg.steps[0]["u"].shape[1]
            for j in range(n):
                block = self._block(first + min(k, self.cfg.train.trials_per_update - 1))
                for p, writer in enumerate(self.writers):
                    self._trial(writer, seg, p, j, float(theta[p]), block)
                self.trials += 1
                k += 1
        self.segments = []

    def _block(self, trial: int) -> int:
        for i, block in enumerate(self.schedule.blocks):
            if trial < block.end:
                return i
        return len(self.schedule.blocks) - 1

    def _trial(
        self, writer: SessionWriter, seg: _Segment, p: int, j: int, theta_deg: float, block: int
    ) -> None:
        env = seg.params
        if not bool(seg.steps[0]["live"][p, j]):  # it started inside its target: no step, nothing
            return  # learnt; the session's reader would skip it, so it is not written (its index is)
        gamma, ret, t, reached = self.cfg.estimator.gamma, 0.0, 0, False
        start = seg.steps[0]["pos"][p, j]
        target = seg.steps[0]["target"][p, j]
        for s in seg.steps:
            if not bool(s["live"][p, j]):
                break
            u = s["u"][p, j]
            r = float(s["r"][p, j])
            writer.step(
                trial=self.trials, t=t, time=(self.clock[p] + t) * env.dt, raw=u / env.v_max, u=u,
                x=s["x"][p, j], a=s["a"][p, j], pos=s["pos"][p, j], next_pos=s["next_pos"][p, j],
                target=target, reward=r,
            )  # fmt: skip
            ret += gamma**t * r
            reached = float(torch.linalg.vector_norm(target - s["next_pos"][p, j])) <= env.target_radius
            t += 1
        writer.end_trial(
            self.trials, steps=t, reached=reached, reach_s=t * env.dt, theta_deg=theta_deg,
            start=start.tolist(), target=target.tolist(), block=block, distortion=task_record(env),
            **{"return": ret},
        )  # fmt: skip
        self.clock[p] += t

    def close(self, reason: str = "completed") -> None:
        """End every session (``reason``: completed, or error for a run that failed)."""
        for writer in self.writers:
            writer.close(reason)


def recorder_for(
    run_dir: Path | str, cfg: Config, learners: Learners, schedule: Schedule, resumed: bool
) -> TrialRecorder | None:
    """The run's recorder (``train.record_trials`` > 0), or None; a resumed run records nothing."""
    K = cfg.train.record_trials
    if K <= 0:
        return None
    if resumed:
        log.warning(
            "train.record_trials=%d: a resumed run does not record its trials; those recorded before "
            "are in %s",
            K,
            Path(run_dir) / FOLDER,
        )
        return None
    return TrialRecorder(run_dir, cfg, learners, schedule, K)
