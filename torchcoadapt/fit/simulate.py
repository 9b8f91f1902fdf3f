"""Simulated people: the project's adaptive human on a recorded or a made-up protocol, batched.

:func:`replay` runs ``P`` copies of :class:`~torchcoadapt.model.human_models.AdaptiveHuman`
(each with its own parameters, all in one batch) through a protocol's trials with the machine
replayed: every trial starts where the recorded one started, aims at its target, faces its
twist and clamp, and the machine (:class:`~torchcoadapt.model.policy.RotationPolicy`) holds the
recorded ``theta``. Only the trial's first step is simulated: it is all that the observable (the
initial hand direction) and the human's learning (the error of the first screen motion) read.
This is the parametric bootstrap's simulator and the recovery study's for fixed protocols.

:func:`coadapt` runs the closed loop: the same humans with a learning machine on a person's
clock (:func:`~torchcoadapt.engines.timeline.person_rollout` and
:func:`~torchcoadapt.learning.learning_step`), whole reaches on the project's engine, and records
each trial's first-step hand direction (:class:`RecordingHuman`).

State noise (Albert & Shadmehr's, which the project's human lacks) is added after each trial's
learning when ``state_deg > 0``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from torchcoadapt.fit.fitting import Data
from torchcoadapt.model.human_models import AdaptiveHuman
from torchcoadapt.model.humans import Observation, Outcome
from torchcoadapt.model.noise import gaussian_pairs, trial_seeds
from torchcoadapt.model.policy import RotationPolicy
from torchcoadapt.model.task import ReachTask, TaskParams, TaskState, signed_angle
from torchcoadapt.records.session import SessionWriter


@dataclass
class Protocol:
    """A protocol's trials (N,): twist, clamp, the machine's theta and the geometry."""

    task: TaskParams  # the screen and the trial constants (the twist of each trial is bias_deg)
    bias_deg: Tensor  # (N,)
    clamp: Tensor  # (N,) bool
    theta_deg: Tensor  # (N,) the machine during each trial (replayed)
    start: Tensor  # (N, 2)
    target: Tensor  # (N, 2)
    sigma: tuple[float, float] = (0.1, 0.1)  # the machine's action noise
    block: Tensor | None = None  # (N,) the schedule's block of each trial

    @property
    def N(self) -> int:  # noqa: N802
        return int(self.bias_deg.shape[0])


def made_up(
    blocks: list[tuple[int, float, bool]], *, seed: int = 0, sigma: tuple[float, float] = (0.1, 0.1)
) -> Protocol:
    """A protocol of ``(trials, bias_deg, clamp)`` blocks with the machine at 0 and random
    starts and targets (the recovery study's A-B-clamp and washout protocols)."""
    bias, clamp, block = [], [], []
    for j, (n, b, c) in enumerate(blocks):
        bias += [b] * n
        clamp += [c] * n
        block += [j] * n
    N = len(bias)
    task = ReachTask(TaskParams())
    g = torch.Generator().manual_seed(seed)
    state = task.reset(1, N, g)
    return Protocol(
        task=TaskParams(),
        bias_deg=torch.tensor(bias, dtype=torch.float64),
        clamp=torch.tensor(clamp),
        theta_deg=torch.zeros(N, dtype=torch.float64),
        start=state.pos[0],
        target=state.target[0],
        sigma=sigma,
        block=torch.tensor(block),
    )


def human_of(params: dict[str, Tensor], P: int, v_max: float = 1.0) -> AdaptiveHuman:
    """``P`` adaptive humans with per-learner parameters (the fit's keys, (P,) or floats)."""
    return AdaptiveHuman(
        P,
        v_max,
        a_fast=params["a_fast"],
        b_fast=params["b_fast"],
        a_slow=params["a_slow"],
        b_slow=params["b_slow"],
        planning_deg=0.0,  # the fit's execution noise is the whole per-trial noise of the aim
        execution_deg=params["execution_deg"],
        trial_mapping="mean",
    )


def _state_noise(human: AdaptiveHuman, state_deg: Tensor, generator: torch.Generator, two: Tensor) -> None:
    if not bool((state_deg > 0).any()):
        return
    sd = torch.deg2rad(state_deg)
    w = torch.randn(2, human.population, generator=generator, dtype=torch.float64) * sd
    human.x_fast = human.x_fast + w[0] * two
    human.x_slow = human.x_slow + w[1]


def replay(protocol: Protocol, params: dict[str, Tensor], generator: torch.Generator) -> Data:
    """``P`` simulated people (``params`` of shape (P,)) on the protocol, the machine replayed."""
    P = int(torch.as_tensor(params["b_slow"]).reshape(-1).shape[0])
    full = {
        k: torch.as_tensor(v, dtype=torch.float64).reshape(-1).expand(P).clone() for k, v in params.items()
    }
    human = human_of(full, P, protocol.task.v_max)
    task = ReachTask(protocol.task)
    policy = RotationPolicy(0.0, protocol.sigma, population=P)
    two = (full["b_fast"] > 0).to(torch.float64)
    ys, es = [], []
    for k in range(protocol.N):
        task.configure(
            dataclasses.replace(
                protocol.task, bias_deg=float(protocol.bias_deg[k]), clamp=bool(protocol.clamp[k])
            )
        )
        with torch.no_grad():
            policy.theta.fill_(math.radians(float(protocol.theta_deg[k])))
        pos = protocol.start[k].expand(P, 1, 2).to(torch.float64)
        target = protocol.target[k].expand(P, 1, 2).to(torch.float64)
        human.begin(1, generator)
        u = human(Observation(pos=pos, target=target, live=torch.ones(P, 1, dtype=torch.bool)), generator)
        x = task.joystick(u)
        seeds = trial_seeds(generator, (P, 1), pos.device)
        a = policy.sample(x, gaussian_pairs(seeds, 0, x.dtype))
        state = TaskState(pos=pos, target=target, done=torch.zeros(P, 1, dtype=torch.bool),
                          steps=torch.zeros(P, 1, dtype=torch.int64))  # fmt: skip
        shown = task.shown(state, a)
        d = target - pos
        first_error = signed_angle(shown, d)  # (P, 1) first screen motion minus target direction
        ys.append(torch.rad2deg(signed_angle(u, d))[:, 0])
        es.append(torch.rad2deg(-first_error)[:, 0])
        ones = torch.ones(P, 1, dtype=torch.int64)
        human.learn_trial(
            Outcome(ret=torch.zeros(P, 1, dtype=torch.float64), steps=ones, first_error_rad=first_error)
        )
        _state_noise(human, full["state_deg"], generator, two)
    y, e = torch.stack(ys, 1), torch.stack(es, 1)
    return Data(y=y, e=e, mask=torch.ones_like(y, dtype=torch.bool))


class RecordingHuman(AdaptiveHuman):
    """The adaptive human that keeps the direction of each trial's first command relative to
    the target (what a session's ``u`` at step 0 gives), for :func:`coadapt`."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        self.first_aim: list[Tensor] = []

    def forward(self, obs: Observation, generator: torch.Generator) -> Tensor:
        first = self._t == 0
        u = super().forward(obs, generator)
        if first:
            self.first_aim.append(torch.rad2deg(signed_angle(u, obs.target - obs.pos)))  # (P, 1)
        return u


def coadapt(
    params: dict[str, Tensor],
    *,
    P: int,
    trials: int,
    bias_deg: float,
    lr: float,
    trials_per_update: int = 10,
    sigma: tuple[float, float] = (0.1, 0.1),
    gamma: float = 0.5,
    seed: int = 0,
) -> tuple[Data, Tensor]:
    """``P`` people co-adapting with a learning machine (``optim.lr = lr``) for ``trials`` trials
    on a person's clock, whole reaches on the generic engine: their :class:`Data` and the
    machine's theta during each trial (P, trials), degrees."""
    from torchcoadapt.config.schema import (
        AdaptiveHumanConfig,
        Config,
        Engine,
        EstimatorConfig,
        OptimConfig,
        Timeline,
        TrainConfig,
    )
    from torchcoadapt.learning import learning_step
    from torchcoadapt.learning.factory import make_learners

    full = {
        k: torch.as_tensor(v, dtype=torch.float64).reshape(-1).expand(P).clone() for k, v in params.items()
    }
    human = RecordingHuman(
        P, 1.0, a_fast=full["a_fast"], b_fast=full["b_fast"], a_slow=full["a_slow"], b_slow=full["b_slow"],
        planning_deg=0.0, execution_deg=full["execution_deg"],
    )  # fmt: skip
    cfg = Config(
        human=AdaptiveHumanConfig(),
        estimator=EstimatorConfig(gamma=gamma),
        optim=OptimConfig(lr=lr),
        train=TrainConfig(
            trials_per_update=trials_per_update, population=P, timeline=Timeline.person, engine=Engine.generic
        ),
        seed=seed,
    )
    cfg.env.bias_deg = bias_deg
    cfg.policy.sigma = list(sigma)  # type: ignore[assignment]
    learners = make_learners(cfg, P, seed, human=human)
    errors, thetas = [], []
    for _ in range(math.ceil(trials / trials_per_update)):
        theta = torch.rad2deg(learners.policy.theta.detach()).clone()
        update = learning_step(learners)
        assert update is not None
        errors.append(torch.rad2deg(-update.batch.first_error_rad))  # (P, n)
        thetas.append(theta[:, None].expand(-1, update.batch.first_error_rad.shape[1]))
    e = torch.cat(errors, 1)[:, :trials]
    y = torch.cat(human.first_aim, 1)[:, :trials]
    theta = torch.cat(thetas, 1)[:, :trials]
    return Data(y=y, e=e, mask=torch.ones_like(y, dtype=torch.bool)), theta


TWO_RATE = {
    "a_fast": 0.92,
    "b_fast": 0.10,
    "a_slow": 0.99,
    "b_slow": 0.035,
    "execution_deg": 2.0,
    "state_deg": 0.0,
}
"""McDougle et al.'s two rates (the project's defaults) with 2 degrees of execution noise."""


def _rot(v: torch.Tensor, deg: float) -> list[float]:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return [c * float(v[0]) - s * float(v[1]), s * float(v[0]) + c * float(v[1])]


def write_session(
    path: Path,
    protocol: Protocol,
    y: torch.Tensor,
    e: torch.Tensor,
    *,
    lr: float = 0.0,
    bias_deg: float = 30.0,
) -> Path:
    """A session of one-step trials whose first command points ``y`` degrees from the target and
    whose first screen motion ``e`` degrees short of it (what the fit reads), in play's format."""
    config: dict[str, Any] = {
        "env": {
            "distortion": "rotation",
            "bias_deg": bias_deg,
            "gain": [1.0, 1.0],
            "mirror_deg": 90.0,
            "shear": 0.0,
            "matrix": [1.0, 0.0, 0.0, 1.0],
            "clamp": False,
            "max_steps": 200,
            "screen": 70.0,
            "object_radius": 0.5,
            "target_radius": 1.0,
            "v_max": 1.0,
            "dt": 1.0,
        },
        "human": {"name": "ideal"},
        "policy": {"name": "rotation", "theta0_deg": 0.0, "sigma": list(protocol.sigma)},
        "estimator": {"gamma": 0.5},
        "optim": {"name": "sgd", "lr": lr, "decay": 0.0},
        "train": {"trials_per_update": 10, "timeline": "person"},
    }
    writer = SessionWriter(path, config)
    for k in range(protocol.N):
        start, target = protocol.start[k], protocol.target[k]
        d = (target - start) / torch.linalg.vector_norm(target - start)
        u = _rot(d, float(y[k]))
        a = _rot(d, -float(e[k]))
        nxt = [float(start[0]) + a[0], float(start[1]) + a[1]]
        writer.step(trial=k, t=0, time=float(k), raw=u, u=u, x=u, a=a, pos=start, next_pos=nxt,
                    target=target, reward=0.0)  # fmt: skip
        distortion = {"distortion": "rotation", "bias_deg": float(protocol.bias_deg[k]), "gain": [1.0, 1.0],
                      "mirror_deg": 90.0, "shear": 0.0, "matrix": [1.0, 0.0, 0.0, 1.0],
                      "clamp": bool(protocol.clamp[k])}  # fmt: skip
        writer.end_trial(k, steps=1, reached=False, reach_s=0.1, theta_deg=float(protocol.theta_deg[k]),
                         start=start.tolist(), target=target.tolist(), block=int(protocol.block[k]),
                         distortion=distortion, **{"return": 0.0})  # fmt: skip
    writer.close("completed")
    return path
