"""One participant's machine on the server: the learner of ``play``, driven by submitted trials.

:class:`ParticipantLearner` holds the project's :class:`~torchcoadapt.learning.step.Learners`
(one pair, ``population=1``, seeded ``seed + number``: the participant's arrival number) and
does, per trial ``k``, what ``play`` does:

1. :meth:`issue`: the schedule's task for ``k``, then the generator's draws of training's
   person's clock in its order (the start and target, a simulated human's noise seeds where the
   configured human draws them, the policy's noise seeds). A trial that starts inside its target
   is issued too, as training simulates it (it has no step: the page sends it back at once).
   The configured human's own draws (its noise seeds, the step its hesitation starts at) are made
   here by that model's ``begin``, as training's person's clock makes them, and issued to the
   simulated clients, whose models play with them (:mod:`torchcoadapt.serve.sim`).
2. :meth:`accept`: keep the trial, replayed from the page's deflections
   (:func:`~torchcoadapt.serve.trial.replay`); after every ``N`` trials assemble them
   (:func:`~torchcoadapt.serve.trial.batch_rollout`) and call
   :func:`~torchcoadapt.learning.step.learning_step`, the one update of the package, with
   ``adapt=False`` for a batch holding error-clamp trials (as ``play``). A person learns on
   their own: the learner's human is the base :class:`~torchcoadapt.model.humans.Human`, whose
   ``learn_trial`` (the person's clock) does nothing, so a trial costs no tensor work until its
   update.

Everything is a pure function of the config, the participant's number and the trials so far.
:meth:`state` is the learner after an update (torch.save bytes: the policy, the optimiser, the
human, the generator); :meth:`restore` loads it, and replaying the stored trials since then gives
the learner again bit for bit (a restart after SIGKILL).
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
from typing import Any

import torch

from torchcoadapt.config.schedule import schedule_of, task_record
from torchcoadapt.learning.factory import make_human, make_learners
from torchcoadapt.learning.step import learning_step, needs_step_sums
from torchcoadapt.model.human_models import NoisyHuman
from torchcoadapt.model.humans import Human
from torchcoadapt.model.noise import trial_seeds
from torchcoadapt.model.policy import machine_angle_deg
from torchcoadapt.serve.config import StudyConfig
from torchcoadapt.serve.trial import Issued, Simulated, batch_rollout, replay


def study_trials(cfg: StudyConfig) -> int:
    """Trials per participant: ``serve.trials``, the blocks' total, or updates x N."""
    schedule = schedule_of(cfg)
    if schedule.given:
        return schedule.total
    if cfg.serve.trials is not None:
        return cfg.serve.trials
    return cfg.train.updates * cfg.train.trials_per_update


def human_draws_noise(cfg: StudyConfig) -> bool:
    """Whether the configured human model draws from the run's generator when a trial begins: its
    noise seeds (a noisy model), its hesitation (a person's timing with ``human.pause_prob``).
    The server makes those draws in their place, and issues them to simulated clients."""
    human = make_human(cfg.human, 1, cfg.env.v_max)
    return (isinstance(human, NoisyHuman) and human.draws_noise) or human.pause_steps > 0


@dataclass(frozen=True)
class UpdateJob:
    """A participant's due update, for another copy of its learner (:meth:`ParticipantLearner.run`):
    its state after its last update (None: as created), the batch's trials, the trial count and
    whether one was clamped, and the generator's state after issuing them."""

    number: int
    base: bytes | None
    batch: list[tuple[Issued, Simulated]]
    next: int
    clamped: bool
    generator: torch.Tensor


class ParticipantLearner:
    """The machine of participant ``number`` (module docstring)."""

    def __init__(self, cfg: StudyConfig, number: int, trials: int, human_noise: bool) -> None:
        self.cfg, self.number, self.trials, self.human_noise = cfg, number, trials, human_noise
        # the configured human model, only to make its begin()'s draws (it never steers or learns)
        self.drawer = make_human(cfg.human, 1, cfg.env.v_max) if human_noise else None
        person = Human(1, cfg.env.v_max)  # a person's learning is theirs, not a model's
        self.learners = make_learners(cfg, population=1, seed=cfg.seed + number, human=person)
        self.schedule = schedule_of(cfg)
        self.gamma = cfg.estimator.gamma
        self.step_sums = needs_step_sums(cfg.estimator)
        self.batch: list[tuple[Issued, Simulated]] = []
        self._machine: tuple[Any, ...] | None = None  # M, sigma, theta_deg: the same until an update
        self.clamped = False
        self.next = 0  # the trial to be played next
        self.updates = 0
        self.issued: Issued | None = None
        self.base: bytes | None = None  # the state after the last update (None: none yet)
        if trials > 0:
            self.issued = self.issue()

    # -- what the page sees

    @property
    def theta_deg(self) -> float:
        if self._machine is not None:  # kept from the last issue (the machine moves only in an update)
            return float(self._machine[2])
        return float(machine_angle_deg(self.learners.policy)[0])

    @property
    def completes_update(self) -> bool:
        """The trial to be played next completes an update (its :meth:`accept` calls the step)."""
        return len(self.batch) + 1 == self.cfg.train.trials_per_update

    @property
    def done(self) -> bool:
        return self.next >= self.trials

    def issue(self) -> Issued:
        """Trial ``self.next``: its task, start, target and noise seeds (the generator's draws)."""
        L, k, cfg = self.learners, self.next, self.cfg
        task, policy, gen = L.task, L.policy, L.generator
        if self.schedule.given:
            task.configure(self.schedule.params_at(k))
        state = task.reset(1, 1, gen)
        human_seeds = pause_at = None
        if self.drawer is not None:  # the model's begin(): its noise seeds, then its hesitation
            self.drawer.begin(1, gen)
            h = getattr(self.drawer, "_seeds", None)
            if h is not None:
                human_seeds = (int(h[0, 0, 0]), int(h[1, 0, 0]))
            if self.drawer._pause_at is not None:
                pause_at = int(self.drawer._pause_at[0, 0])
        seeds = trial_seeds(gen, (1, 1), task.twist.device)
        if self._machine is None:
            params = {n: p.detach() for n, p in policy.named_parameters()}
            M = tuple(float(m.reshape(-1)[0]) for m in policy.matrix_entries(params))  # type: ignore[operator]
            self._machine = (M, tuple(float(s) for s in policy.sigma), self.theta_deg)  # type: ignore[union-attr]
        M, sigma, theta_deg = self._machine
        p, e = task.params, cfg.env
        return Issued(
            index=k,
            start=tuple(state.pos[0, 0].tolist()),  # type: ignore[arg-type]
            target=tuple(state.target[0, 0].tolist()),  # type: ignore[arg-type]
            seeds=(int(seeds[0, 0, 0]), int(seeds[1, 0, 0])),
            M=M,  # type: ignore[arg-type]
            D=tuple(task.twist.reshape(-1).tolist()),  # type: ignore[arg-type]
            sigma=sigma,
            clamp=bool(p.clamp),
            block=self.schedule.block_at(k).index,
            theta_deg=theta_deg,
            human_seeds=human_seeds,
            human_pause_at=pause_at,
            env={
                "screen": e.screen,
                "object_radius": e.object_radius,
                "target_radius": e.target_radius,
                "v_max": e.v_max,
                "dt": e.dt,
                "max_steps": e.max_steps,
                "distortion": task_record(p),
            },
            control={
                "deadzone": cfg.play.deadzone,
                "full_speed": cfg.play.full_speed,
                "step_hz": cfg.play.step_hz,
                "direct": cfg.play.input.value == "auto",
            },
        )

    # -- a played trial

    def replay(self, raws: list[tuple[float, float]]) -> Simulated:
        """The current trial replayed from the page's deflections (ValueError: not a whole trial)."""
        assert self.issued is not None
        return replay(self.issued, raws, self.gamma)

    def accept(self, sim: Simulated) -> tuple[dict[str, Any] | None, bytes | None]:
        """Learn from the current trial (replayed as ``sim``) and issue the next; when it completed
        an update, return its record (play's ``update`` line) and the learner's :meth:`state`."""
        record = state = None
        if self.keep(sim):
            record = self._update()
            if record is not None:
                state = self.base = self.state()
        self.issued = None if self.done else self.issue()
        return record, state

    def keep(self, sim: Simulated) -> bool:
        """Keep the current trial (replayed as ``sim``) in the update's batch; whether the batch is
        whole (the update is due: :meth:`accept` steps here, :meth:`job` hands it elsewhere)."""
        issued = self.issued
        assert issued is not None and not self.done
        self.clamped |= issued.clamp
        self.batch.append((issued, sim))
        self.next += 1
        return len(self.batch) == self.cfg.train.trials_per_update

    # -- an update run elsewhere (serve.learn_on=process: torchcoadapt.serve.worker)

    @property
    def delegable(self) -> bool:
        """Whether an update can be run by another copy of this learner from :meth:`job`: not
        with ``estimator.until_converged``, whose chunks so far live in the learner between calls."""
        return not self.cfg.estimator.until_converged

    def job(self) -> UpdateJob:
        """What a copy of this learner needs to run the due update (after :meth:`keep` said so)."""
        if len(self.batch) != self.cfg.train.trials_per_update:
            raise RuntimeError("a learner's job is its whole batch")
        gen = self.learners.generator.get_state()
        return UpdateJob(self.number, self.base, list(self.batch), self.next, self.clamped, gen)

    def run(self, job: UpdateJob) -> tuple[dict[str, Any], bytes, dict[str, Any]]:
        """Run ``job``'s update here: this learner becomes the one that made the job (its state
        after its last update, the batch, the generator), then :meth:`accept`'s step; the
        record, the state after it and that state as tensors (what the job's learner takes with
        :meth:`restore`)."""
        if job.number != self.number:
            raise RuntimeError(f"participant {job.number}'s job given to the learner of {self.number}")
        if job.base is not None:
            self.restore(job.base)
        elif self.base is not None or self.updates:
            raise RuntimeError("a first update runs on a learner as created")
        self.batch, self._machine = list(job.batch), None
        self.next, self.clamped = job.next, job.clamped
        self.learners.generator.set_state(job.generator)
        record = self._update()
        if record is None:
            raise RuntimeError("an update of estimator.until_converged runs in its own learner")
        snapshot = self.snapshot()
        self.base = _saved(snapshot)
        return record, self.base, snapshot

    def _update(self) -> dict[str, Any] | None:
        batch = batch_rollout(
            self.learners.policy, self.batch, self.gamma, self.step_sums, self.cfg.env.max_steps
        )
        self.batch, self._machine = [], None
        before = self.theta_deg
        adapt, self.clamped = self.cfg.play.adapt and not self.clamped, False
        upd = learning_step(self.learners, trials=batch, adapt=adapt)
        if upd is None:  # estimator.until_converged: the next chunk is still to be played
            return None
        est = upd.est
        record = {
            "update": self.updates,
            "after_trial": self.next - 1,
            "applied": adapt,
            "grad": est.grad[0].tolist(),
            "baseline": est.baseline[0].tolist(),
            "theta_deg_before": before,
            "theta_deg": self.theta_deg,
        }
        self.updates += 1
        return record

    # -- state

    def snapshot(self) -> dict[str, Any]:
        """The learner now, as tensors (right after an update: no trial of the next batch played
        yet); :meth:`state` saves it."""
        L = self.learners
        if self.batch or L._first is not None:
            raise RuntimeError("a learner's state is taken right after an update")
        return {
            "policy": L.policy.state_dict(),
            "human": L.human.state_dict(),
            "optimizer": L.optimizer.state_dict(),
            "generator": L.generator.get_state(),
            "next": self.next,
            "updates": self.updates,
            "clamped": self.clamped,
        }

    def state(self) -> bytes:
        """The learner now (:meth:`snapshot`, torch.save bytes: what the database keeps)."""
        return _saved(self.snapshot())

    def restore(self, data: bytes, snapshot: dict[str, Any] | None = None) -> None:
        """Load a :meth:`state` (``snapshot``: the same state, already as tensors) and issue the
        trial after it."""
        s = snapshot if snapshot is not None else torch.load(io.BytesIO(data), weights_only=True)
        L = self.learners
        L.policy.load_state_dict(s["policy"])
        L.human.load_state_dict(s["human"])
        L.optimizer.load_state_dict(s["optimizer"])
        L.generator.set_state(s["generator"])
        self.next, self.updates, self.clamped = int(s["next"]), int(s["updates"]), bool(s["clamped"])
        self.batch, self._machine, self.base = [], None, data
        self.issued = None if self.done else self.issue()


def _saved(snapshot: dict[str, Any]) -> bytes:
    out = io.BytesIO()
    torch.save(snapshot, out)
    return out.getvalue()


def finite(values: Any) -> bool:
    """Every number of a nested list is finite."""
    if isinstance(values, list | tuple):
        return all(finite(v) for v in values)
    return isinstance(values, int | float) and not isinstance(values, bool) and math.isfinite(values)
