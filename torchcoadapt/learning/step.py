"""One learning step, for every app: trials -> estimate -> machine step -> the human learns.

:func:`learning_step` is the only update body of the package. Training, the figures' learning
curves, the co-adaptation map, the peer comparison, the benchmark and a person's session in
``play`` all call it, so an estimator, a step rule or a knob added here works in all of them::

    trials      N per learner, simulated by the configured engine (or played by a person);
                with estimator.until_converged, chunks of N until the estimate converged
    estimate    g (P, D) by the configured estimator: reinforce (Table 1), gpomdp, enac
    machine     theta <- (1 - decay) (theta + lr direction)      direction: g, or eNAC's step
                then the policy's own constraint, if it has one (LinearPolicy.project: its gain)
    human       human.learn(outcome of the first chunk)

On a person's clock (``train.timeline=person``) the human learns after every trial instead, while
the trials are played (:func:`learn_trial`; simulated by
:func:`~torchcoadapt.engines.timeline.person_rollout`), and the step leaves it be.

The machine does not learn from an update that holds an error-clamp trial (as in ``play``): its
trials showed no error, and the machine keeps what it had. The :class:`Update` keeps what the
trials met (:class:`Met`): the machine before its step, the human's compensation at each trial,
each trial's task; the metrics of an update describe those, not the state after the step.

:class:`Learners` holds what one run trains; :func:`~torchcoadapt.learning.factory.make_learners` builds it
from a config.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor

from torchcoadapt.config.schema import Config, EstimatorConfig, Timeline
from torchcoadapt.engines.chooser import prepare, rollout
from torchcoadapt.engines.result import Rollout
from torchcoadapt.engines.timeline import person_rollout
from torchcoadapt.model.estimators import Estimate, UntilConverged, enac, gpomdp, reinforce
from torchcoadapt.model.humans import Human, Outcome
from torchcoadapt.model.policy import machine_angle_deg
from torchcoadapt.model.scores import mean_matrix
from torchcoadapt.model.task import ReachTask, TaskParams

log = logging.getLogger("torchcoadapt.engines")


def needs_step_sums(cfg: EstimatorConfig) -> bool:
    """Whether the estimator needs the per-step sums of :class:`~torchcoadapt.model.estimators.StepSums`."""
    return cfg.name == "gpomdp"


def estimate(cfg: EstimatorConfig, batch: Rollout) -> Estimate:
    """The configured estimate ``g`` (P, D) of one batch of trials."""
    if cfg.name == "reinforce":
        return reinforce(batch.psi, batch.ret, cfg.baseline)
    if cfg.name == "enac":
        return enac(batch.psi, batch.ret, cfg.baseline)
    if cfg.name == "gpomdp":
        if batch.step_sums is None:
            raise ValueError("estimator=gpomdp needs a rollout with step_sums=True")
        return gpomdp(batch.step_sums, cfg.baseline)
    raise ValueError(f"unknown estimator {cfg.name!r}")


class Ascent:
    """The machine's parameter step, gradient **ascent** on the expected return (paper, Table 1 and
    section II): ``theta <- theta + lr direction``, then its forgetting ``theta <- (1 - decay) theta``.

    ``lr_scale`` (P,) gives each learner its own rate ``lr * lr_scale`` (the co-adaptation map).
    Plain tensor arithmetic: ``torch.optim`` would cost a second of start-up (it imports
    ``torch._dynamo``) for a step this simple. ``state_dict`` / ``load_state_dict`` serve the
    checkpoints (an older checkpoint's ``torch.optim.SGD`` state reads as its ``lr``).
    """

    def __init__(self, params: list[torch.nn.Parameter], lr: float, decay: float = 0.0) -> None:
        self.params, self.lr, self.decay = params, float(lr), float(decay)

    @torch.no_grad()
    def step(self, direction: Tensor, lr_scale: Tensor | None = None) -> None:
        """Step every parameter along its slice of the flat per-learner ``direction`` (P, D)."""
        rate = self.lr if lr_scale is None else self.lr * lr_scale[:, None].to(direction)  # (P, 1) or scalar
        offset = 0
        for param in self.params:
            size = param.numel() // param.shape[0]
            # one parameter: the whole direction (no slice to take)
            part = direction if len(self.params) == 1 else direction[:, offset : offset + size]
            param.add_((rate * part).reshape(param.shape).to(param.dtype))
            if self.decay > 0:  # the machine forgets: pulled back toward theta = 0
                param.mul_(1 - self.decay)
            offset += size
        if offset != direction.shape[1]:
            raise ValueError(f"the step has {direction.shape[1]} elements per learner, the policy {offset}")

    def state_dict(self) -> dict[str, float]:
        return {"lr": self.lr, "decay": self.decay}

    def load_state_dict(self, state: dict[str, object]) -> None:
        groups = state.get("param_groups")
        lr = groups[0]["lr"] if isinstance(groups, list) and groups else state.get("lr")  # type: ignore[index]
        if not isinstance(lr, float | int):
            raise ValueError(f"not a state of the machine's step: {sorted(state)}")
        self.lr = float(lr)


@dataclass
class Learners:
    """Everything one run trains: the task, the ``P`` humans and machines, their optimiser,
    the generator, and the config the step reads (estimator, ``train.*``, ``optim.decay``)."""

    cfg: Config
    task: ReachTask
    human: Human
    policy: torch.nn.Module
    optimizer: Ascent
    generator: torch.Generator
    lr_scale: Tensor | None = None
    """(P,) a learning rate per learner, multiplying the optimiser's (the co-adaptation map's)."""
    # The update in progress (a person plays its chunks one by one): its first chunk, the
    # until-converged rule, and the trial-steps so far.
    _first: Rollout | None = field(default=None, repr=False)
    _chunks: UntilConverged | None = field(default=None, repr=False)
    _trial_steps: int = field(default=0, repr=False)
    _said: set[str] = field(default_factory=set, repr=False)  # the engine fallbacks logged so far
    _met: tuple[Tensor, Tensor, Tensor, TaskParams] | None = field(default=None, repr=False)

    @property
    def population(self) -> int:
        return self.policy.population  # type: ignore[no-any-return]

    @property
    def person_clock(self) -> bool:
        """``train.timeline=person``: the human learns after every trial, not in the step."""
        return self.cfg.train.timeline == Timeline.person

    def prepare(self) -> None:
        """Load the engine the run uses (the native kernel) before its first update."""
        prepare(self.cfg.train.engine.value, self.task.twist.device)

    def simulate(self, record: int = 0, tasks: Sequence[TaskParams] | None = None) -> Rollout:
        """One chunk of ``train.trials_per_update`` trials per learner, on the configured engine
        (on a person's clock: each pair's trials in turn, the human learning after every one).

        ``tasks`` (N,) gives each trial its task (a person's clock only: a schedule counted in
        trials whose boundary falls inside the update); on ``batch`` they must all be one task."""
        c = self.cfg
        if tasks is not None and self.person_clock:
            return person_rollout(
                self.task, self.human, self.policy, c.train.trials_per_update, c.estimator.gamma,
                self.generator, check_every=c.train.check_every, record=record,
                step_sums=needs_step_sums(c.estimator), engine=c.train.engine.value, tasks=tasks,
            )  # fmt: skip
        if tasks is not None:
            if any(t != tasks[0] for t in tasks):
                raise ValueError(
                    "train.timeline=batch runs the N trials of an update at once, under one task: "
                    "a block boundary inside an update needs train.timeline=person"
                )
            self.task.configure(tasks[0])
        run = person_rollout if self.person_clock else rollout
        return run(
            self.task,
            self.human,
            self.policy,
            c.train.trials_per_update,
            c.estimator.gamma,
            self.generator,
            check_every=c.train.check_every,
            record=record,
            step_sums=needs_step_sums(c.estimator),
            engine=c.train.engine.value,
        )


@dataclass
class Met:
    """What the trials of one update met: the machine as it was before its step, the human at each
    trial, each trial's task. (The state after the step is the next update's.)"""

    theta_deg: Tensor  # (P,) the machine's theta (the linear machine's nearest rotation), degrees
    matrix: Tensor  # (P, 2, 2) the machine's mean matrix M
    human_deg: Tensor  # (P, N) the human's compensation as each trial met it, degrees
    tasks: tuple[TaskParams, ...]  # (N,) each trial's task

    @property
    def clamped(self) -> list[bool]:
        """Which of the trials were error-clamp trials (N,)."""
        return [bool(t.clamp) for t in self.tasks]


@dataclass
class Update:
    """What one update did."""

    batch: Rollout  # the first (or only) chunk of trials: what the human learned from, and the logs
    est: Estimate  # (P, D) the estimate the machine stepped along
    trials: Tensor  # (P,) trials the estimate used per learner
    trial_steps: int  # live trial-steps simulated, all chunks
    engine: str  # the engine that simulated the trials (play: "person")
    met: Met | None = None  # what the first chunk's trials met (None: not known)
    stepped: bool = True  # whether the machine stepped (not: adapt=False, or a clamp trial)


def learning_step(
    learners: Learners,
    trials: Rollout | None = None,
    *,
    record: int = 0,
    adapt: bool = True,
    frozen: Tensor | None = None,
    stop: Callable[[], bool] | None = None,
    tasks: Sequence[TaskParams] | None = None,
) -> Update | None:
    """One update of every learner: trials -> estimate -> machine step -> the human learns.

    ``trials=None`` simulates the trials (``record`` paths of learner 0's first trials kept),
    drawing chunks until the estimate converged when ``estimator.until_converged``. ``trials``
    given (a person's session) is one chunk of ``N`` trials already played; while
    until-converged wants another chunk the step returns ``None`` and waits for it.
    ``adapt=False`` leaves the machine as it is (a control condition); ``frozen`` (P,) bool
    keeps those learners' machine and human where they are (diverged pairs of the map).
    ``stop`` (e.g. "a signal was caught") is asked between until-converged chunks: once true, the
    update ends with the chunks drawn so far, as if ``estimator.max_trials`` were reached, so that
    a stop request is honoured within one chunk however large ``max_trials`` is.
    On ``train.timeline=person`` the human learned during the trials (:func:`learn_trial`) and
    the step does not teach it again. ``tasks`` (N,): each simulated trial's task (of the first
    chunk; later chunks keep the last one), see :meth:`Learners.simulate`. The machine does not
    step when any trial of the update was an error-clamp trial.
    """
    cfg = learners.cfg.estimator
    N = learners.cfg.train.trials_per_update
    # Before the trials: on a person's clock the human moves while they are simulated.
    saved = _snapshot(learners) if frozen is not None and bool(frozen.any()) else None
    if learners._first is None:  # what the first chunk's trials meet
        learners._met = _before(learners)
    while True:
        if trials is not None:
            batch = trials
        elif learners._first is None:
            batch = learners.simulate(record, tasks)
        else:
            batch = learners.simulate(0)
        est = estimate(cfg, batch)
        if batch.fallback is not None and batch.fallback not in learners._said:  # once per run
            learners._said.add(batch.fallback)
            log.warning("%s", batch.fallback)
        if learners._first is None:
            learners._first = batch
            learners._chunks = UntilConverged(N, cfg.tol, cfg.max_trials) if cfg.until_converged else None
        learners._trial_steps += batch.trial_steps
        chunks = learners._chunks
        if chunks is None or chunks.add(est) or (stop is not None and stop()):
            break
        if trials is not None:
            return None  # a person plays the next chunk
    first, trial_steps = learners._first, learners._trial_steps
    learners._first, learners._chunks, learners._trial_steps = None, None, 0
    if chunks is None:
        used = torch.full((learners.population,), N, dtype=torch.int64, device=est.grad.device)
    else:
        est, used = chunks.result()

    met = _what_met(learners, first)
    stepped = adapt and not any(met.clamped)
    if stepped:
        step_machine(learners, est.direction)
    if not learners.person_clock:
        learners.human.learn(first.outcome())
    if saved is not None and frozen is not None:
        _restore(learners, saved, frozen)
    return Update(
        batch=first,
        est=est,
        trials=used,
        trial_steps=trial_steps,
        engine=first.engine,
        met=met,
        stepped=stepped,
    )


def _before(learners: Learners) -> tuple[Tensor, Tensor, Tensor, TaskParams]:
    """The machine's theta and matrix, the human's compensation and the task, before the trials."""
    policy = learners.policy
    weights = {name: p.detach() for name, p in policy.named_parameters()}
    M = mean_matrix(policy, weights, (learners.population, 1))[:, 0].detach().clone()  # (P, 2, 2)
    theta = machine_angle_deg(policy).detach().clone()  # (P,)
    human = learners.human.compensation_deg.detach().clone()  # (P,)
    return theta, M, human, learners.task.params


def _what_met(learners: Learners, first: Rollout) -> Met:
    """What the first chunk's trials met: the machine before the step, the human at each trial
    (the rollout's record on a person's clock; its state before the trials on batch), each trial's
    task (the rollout's, else the task before the trials)."""
    assert learners._met is not None
    theta, M, human, params = learners._met
    learners._met = None
    N = first.ret.shape[1]
    if first.compensation_deg is not None:
        per_trial = first.compensation_deg.to(human.device, torch.float64)
    else:  # batch: every trial met the state of the update's start (play: the state it has now)
        per_trial = human.to(torch.float64)[:, None].expand(-1, N)
    tasks = first.tasks if len(first.tasks) == N else (params,) * N
    return Met(theta_deg=theta, matrix=M, human_deg=per_trial, tasks=tasks)


def step_machine(learners: Learners, direction: Tensor) -> None:
    """``theta <- (1 - decay) (theta + lr direction)`` for every learner (``direction`` (P, D)),
    then the policy's ``project()`` where it has one (the linear machine's gain rule)."""
    learners.optimizer.step(direction, learners.lr_scale)
    project = getattr(learners.policy, "project", None)
    if project is not None:  # a policy's constraint after the step (the linear machine's gain rule)
        project()


def learn_trial(learners: Learners, trial: Rollout) -> None:
    """On a person's clock, the human learns from the one trial per learner just played (P, 1)
    (a session in ``play``; training's trials do this inside
    :func:`~torchcoadapt.engines.timeline.person_rollout`). On ``batch`` it waits for the step."""
    if learners.person_clock:
        learners.human.learn_trial(trial.outcome())


def learn_human(human: Human, outcome: Outcome) -> None:
    """The human learns from trials that ended outside an update (the Gymnasium env's reaches)."""
    human.learn(outcome)


def _snapshot(learners: Learners) -> dict[str, dict[str, Tensor]]:
    return {
        "policy": {k: v.detach().clone() for k, v in learners.policy.state_dict().items()},
        "human": {k: v.detach().clone() for k, v in learners.human.state_dict().items()},
    }


def _restore(learners: Learners, saved: dict[str, dict[str, Tensor]], frozen: Tensor) -> None:
    """Put the ``frozen`` learners' per-learner state (leading dim P) back as it was."""
    P = learners.population
    with torch.no_grad():
        for module, before in ((learners.policy, saved["policy"]), (learners.human, saved["human"])):
            for key, value in module.state_dict().items():
                if value.dim() >= 1 and value.shape[0] == P:
                    mask = frozen.to(value.device).reshape(P, *([1] * (value.dim() - 1)))
                    value.copy_(torch.where(mask, before[key], value))
