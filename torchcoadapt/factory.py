"""Build the task, the human, the policy and the optimiser from a validated :class:`Config`.

The one place that maps config options to objects, shared by training and every other entry point.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from torchcoadapt.config import (
    Config,
    ConfigError,
    EnvConfig,
    EstimatorConfig,
    HumanConfig,
    OptimConfig,
    PolicyConfig,
)
from torchcoadapt.human_models import AdaptiveHuman, NoisyHuman, PGHuman
from torchcoadapt.humans import Human, IdealHuman
from torchcoadapt.policy import RotationPolicy
from torchcoadapt.replay import ReplayHuman
from torchcoadapt.scores import set_grads
from torchcoadapt.task import ReachTask, TaskParams
from torchcoadapt.update import GradientEstimator

HUMANS: dict[str, Callable[..., Human]] = {
    "ideal": lambda cfg, population, v_max: IdealHuman(population, v_max),
    "replay": lambda cfg, population, v_max: ReplayHuman(cfg.path, population, v_max, cfg.mode),
    "noisy": lambda cfg, population, v_max: NoisyHuman(
        population, v_max, cfg.planning_deg, cfg.execution_deg, cfg.signal_dependent
    ),
    "adaptive": lambda cfg, population, v_max, **per_learner: AdaptiveHuman(
        population,
        v_max,
        **{
            "a_fast": cfg.a_fast,
            "b_fast": cfg.b_fast,
            "a_slow": cfg.a_slow,
            "b_slow": cfg.b_slow,
            "single_rate": cfg.rates == "one",
            "error_clip_deg": cfg.error_clip_deg,
            "trial_mapping": cfg.trial_mapping,
            "x0_deg": cfg.x0_deg,
            "planning_deg": cfg.planning_deg,
            "execution_deg": cfg.execution_deg,
            "signal_dependent": cfg.signal_dependent,
            **per_learner,
        },
    ),
    "pg": lambda cfg, population, v_max, **per_learner: PGHuman(
        population,
        v_max,
        **{
            "sigma_deg": cfg.sigma_deg,
            "lr": cfg.lr,
            "decay": cfg.decay,
            "phi0_deg": cfg.phi0_deg,
            "planning_deg": cfg.planning_deg,
            "execution_deg": cfg.execution_deg,
            "signal_dependent": cfg.signal_dependent,
            **per_learner,
        },
    ),
}
"""name -> builder ``(cfg, population, v_max, **per_learner)``; the learning humans take keyword
overrides of their constructor (e.g. a rate of shape (P,)) on top of the config's values."""


def make_task(cfg: EnvConfig) -> ReachTask:
    return ReachTask(
        TaskParams(
            screen=cfg.screen,
            object_radius=cfg.object_radius,
            target_radius=cfg.target_radius,
            v_max=cfg.v_max,
            dt=cfg.dt,
            max_steps=cfg.max_steps,
            bias_deg=cfg.bias_deg,
        )
    )


def make_human(cfg: HumanConfig, population: int, v_max: float, **per_learner: object) -> Human:
    """The configured human; ``per_learner`` overrides constructor arguments of a learning human."""
    if cfg.name not in HUMANS:
        raise ConfigError(f"human={cfg.name!r} is not allowed: human must be one of {', '.join(HUMANS)}")
    return HUMANS[cfg.name](cfg, population, v_max, **per_learner)


def make_policy(cfg: PolicyConfig, population: int) -> RotationPolicy:
    return RotationPolicy(theta0_deg=cfg.theta0_deg, sigma=tuple(cfg.sigma), population=population)


def make_optimizer(cfg: OptimConfig, policy: torch.nn.Module) -> torch.optim.Optimizer:
    """Gradient **ascent** on the expected return: ``theta <- theta + lr g``.

    ``cfg.decay`` (the machine's forgetting) is applied by the training loop after each step.
    """
    return torch.optim.SGD(policy.parameters(), lr=cfg.lr, maximize=True)


def make_generator(cfg: Config) -> torch.Generator:
    return torch.Generator(device=cfg.torch_device).manual_seed(cfg.seed)


def make_estimator(cfg: EstimatorConfig) -> GradientEstimator:
    """The configured gradient estimate of one update's trials, dispatched on ``cfg.name``
    (reinforce, gpomdp, enac): ``estimator(batch)``, after ``rollout(step_hooks=estimator.step_hooks())``."""
    return GradientEstimator(cfg)


@dataclass
class Learners:
    """Everything one run trains, built from one config by :func:`make_learners`."""

    task: ReachTask
    human: Human
    policy: RotationPolicy
    optimizer: torch.optim.Optimizer
    generator: torch.Generator
    estimator: GradientEstimator
    decay: float = 0.0
    """The machine's forgetting, ``optim.decay``."""

    def step_machine(self, grad: Tensor) -> None:
        """``theta <- theta + lr g`` (``grad`` (P, D)), then ``theta <- (1 - decay) theta``."""
        self.optimizer.zero_grad(set_to_none=True)
        set_grads(self.policy, grad)
        self.optimizer.step()
        if self.decay > 0:  # the machine forgets: pulled back toward theta = 0
            with torch.no_grad():
                for param in self.policy.parameters():
                    param.mul_(1 - self.decay)


def make_learners(cfg: Config, population: int | None = None, seed: int | None = None) -> Learners:
    """The task, human, policy, optimiser, generator and estimator of ``cfg`` on its device and
    dtype, for ``population`` learners (default ``train.population``) and ``seed`` (default ``seed``)."""
    device, dtype = cfg.torch_device, cfg.torch_dtype
    P = cfg.train.population if population is None else population
    policy = make_policy(cfg.policy, P).to(device, dtype)
    return Learners(
        task=make_task(cfg.env).to(device, dtype),
        human=make_human(cfg.human, P, cfg.env.v_max).to(device, dtype),
        policy=policy,
        optimizer=make_optimizer(cfg.optim, policy),
        generator=torch.Generator(device=device).manual_seed(cfg.seed if seed is None else seed),
        estimator=make_estimator(cfg.estimator),
        decay=cfg.optim.decay,
    )
