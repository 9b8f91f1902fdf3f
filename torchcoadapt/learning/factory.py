"""Build what a run trains from a validated :class:`~torchcoadapt.config.schema.Config`.

The one place that maps config options to objects (the task, the human, the policy, the
optimiser, the generator), shared by training and every other entry point; :func:`make_learners`
bundles them as the :class:`~torchcoadapt.learning.Learners` that the learning step updates.
"""

from __future__ import annotations

import torch
from torch import Tensor

from torchcoadapt.config.schema import Config, ConfigError, EnvConfig, HumanConfig, OptimConfig, PolicyConfig
from torchcoadapt.learning.step import Ascent, Learners
from torchcoadapt.model.human_models import AdaptiveHuman, NoisyHuman, PGHuman
from torchcoadapt.model.humans import Human, IdealHuman
from torchcoadapt.model.policy import LinearPolicy, RotationPolicy
from torchcoadapt.model.replay import ReplayHuman
from torchcoadapt.model.task import ReachTask, TaskParams
from torchcoadapt.records.session import read_session

HUMANS: dict[str, type[Human]] = {
    cls.kind: cls for cls in (IdealHuman, NoisyHuman, AdaptiveHuman, PGHuman, ReplayHuman)
}
"""``human.name`` -> the class; each builds itself from its config, an instance of its
``params_type`` (:meth:`~torchcoadapt.model.humans.Human.from_params`)."""


def make_task(cfg: EnvConfig) -> ReachTask:
    """The task of ``env.*`` (an :class:`EnvConfig` is a :class:`TaskParams`)."""
    return ReachTask(TaskParams(**{f: getattr(cfg, f) for f in TaskParams.__dataclass_fields__}))


def make_human(cfg: HumanConfig, population: int, v_max: float, **per_learner: object) -> Human:
    """The configured human, built from its config's fields (the fields of its parameters'
    dataclass, timing included); ``per_learner`` overrides constructor arguments of a learning
    human (e.g. a rate of shape (P,))."""
    cls = HUMANS.get(cfg.name)
    if cls is None:
        raise ConfigError(f"human={cfg.name!r} is not allowed: human must be one of {', '.join(HUMANS)}")
    if not isinstance(cfg, cls.params_type):
        raise ConfigError(f"human={cfg.name!r} needs a config of {cls.params_type.__name__}")
    if cls is ReplayHuman:  # the recording is read here: records sit above the model
        return ReplayHuman(read_session(cfg.path), population, v_max, cfg.mode, timing=cfg)  # type: ignore[attr-defined]
    return cls.from_params(cfg, population, v_max, **per_learner)


def make_policy(cfg: PolicyConfig, population: int) -> RotationPolicy | LinearPolicy:
    """The configured machine: ``policy.name`` rotation (theta) or linear (M)."""
    if cfg.name == "linear":
        return LinearPolicy(m0=cfg.m0, sigma=tuple(cfg.sigma), population=population, gain=cfg.gain.value)
    return RotationPolicy(theta0_deg=cfg.theta0_deg, sigma=tuple(cfg.sigma), population=population)


def make_optimizer(cfg: OptimConfig, policy: torch.nn.Module, lr: float | None = None) -> Ascent:
    """The machine's step of ``optim.*``: ``theta <- (1 - decay) (theta + lr g)`` (``lr``: ``optim.lr``)."""
    return Ascent(list(policy.parameters()), cfg.lr if lr is None else lr, cfg.decay)


def make_generator(cfg: Config, seed: int | None = None) -> torch.Generator:
    return torch.Generator(device=cfg.torch_device).manual_seed(cfg.seed if seed is None else seed)


def make_learners(
    cfg: Config,
    population: int | None = None,
    seed: int | None = None,
    *,
    machine_lr: Tensor | None = None,
    human: Human | None = None,
    **per_learner: object,
) -> Learners:
    """The task, human, policy, optimiser and generator of ``cfg`` on its device and dtype, for
    ``population`` learners (default ``train.population``) and ``seed`` (default ``seed``).

    ``machine_lr`` (P,) gives every learner its own learning rate (the co-adaptation map);
    ``per_learner`` overrides constructor arguments of a learning human (e.g. its rate, (P,));
    ``human`` replaces the configured one (a person at the controls in ``play``).
    """
    device, dtype = cfg.torch_device, cfg.torch_dtype
    P = cfg.train.population if population is None else population
    policy = make_policy(cfg.policy, P).to(device, dtype)
    if human is None:
        human = make_human(cfg.human, P, cfg.env.v_max, **per_learner)
    return Learners(
        cfg=cfg,
        task=make_task(cfg.env).to(device, dtype),
        human=human.to(device, dtype),
        policy=policy,
        optimizer=make_optimizer(cfg.optim, policy, lr=None if machine_lr is None else 1.0),
        generator=make_generator(cfg, seed),
        lr_scale=None if machine_lr is None else machine_lr.to(device, dtype),
    )
