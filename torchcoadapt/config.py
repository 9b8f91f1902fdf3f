"""Typed config schemas, registered in Hydra's ConfigStore.

Types are checked when Hydra composes the config; ranges are checked in ``__post_init__`` when
:func:`to_config` turns the composed ``DictConfig`` into these dataclasses, before any work.
Each YAML option in ``conf/<group>/`` starts from the schema of its group
(``defaults: [/schema/<group>/<name>@_here_]``), so an unknown key is refused with the allowed ones.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

import torch
from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf

from torchcoadapt.estimators import Baseline


class Dtype(str, Enum):
    """Floating-point precision."""

    float64 = "float64"
    float32 = "float32"


class EstimatorName(str, Enum):
    """The policy-gradient estimators."""

    reinforce = "reinforce"


class OptimName(str, Enum):
    """The parameter steps."""

    sgd = "sgd"


class Engine(str, Enum):
    """How a rollout is executed (docs/performance.md); every engine gives the same training result."""

    eager = "eager"
    compiled = "compiled"
    generic = "generic"


class ConfigError(ValueError):
    """A config value outside what is allowed; the message names the key and the allowed values."""


def _require(ok: bool, key: str, allowed: str, value: Any) -> None:
    if not ok:
        raise ConfigError(f"{key}={value!r} is not allowed: {key} must be {allowed}")


@dataclass
class EnvConfig:
    """The task and its twisted joystick (paper, section V)."""

    bias_deg: float = 10.0
    """The joystick twist gamma_bias, degrees; the machine's optimum is theta = -bias_deg."""
    max_steps: int = 200
    """A trial ends after this many steps if the target was not reached."""
    screen: float = 70.0
    """Side of the square screen, units."""
    object_radius: float = 0.5
    """The object's radius; its centre is clamped to [object_radius, screen - object_radius]."""
    target_radius: float = 1.0
    """The target's radius; a trial ends when the object's centre is this close."""
    v_max: float = 1.0
    """The human's full speed, units/s."""
    dt: float = 1.0
    """Seconds per step."""

    def __post_init__(self) -> None:
        _require(-180 <= self.bias_deg <= 180, "env.bias_deg", "in [-180, 180]", self.bias_deg)
        _require(self.max_steps >= 1, "env.max_steps", "an integer >= 1", self.max_steps)
        _require(self.object_radius > 0, "env.object_radius", "> 0", self.object_radius)
        _require(self.target_radius > 0, "env.target_radius", "> 0", self.target_radius)
        _require(
            self.screen > 2 * max(self.object_radius, self.target_radius),
            "env.screen",
            "wider than the object and the target (> 2 x either radius)",
            self.screen,
        )
        _require(self.v_max > 0, "env.v_max", "> 0", self.v_max)
        _require(self.dt > 0, "env.dt", "> 0", self.dt)


@dataclass
class HumanConfig:
    """The person at the joystick."""

    name: str = "ideal"
    """Which human model: see conf/human/."""


@dataclass
class IdealHumanConfig(HumanConfig):
    """The paper's scripted user: full speed straight at the target."""

    name: str = "ideal"


@dataclass
class PolicyConfig:
    """The machine's Gaussian rotation policy."""

    theta0_deg: float = 0.0
    """Initial rotation theta, degrees."""
    sigma: list[float] = field(default_factory=lambda: [0.1, 0.1])
    """Standard deviations (sigma1, sigma2) of the screen velocity, per axis."""

    def __post_init__(self) -> None:
        _require(
            len(self.sigma) == 2 and all(s > 0 for s in self.sigma),
            "policy.sigma",
            "two numbers > 0, e.g. [0.1, 0.1]",
            list(self.sigma),
        )


@dataclass
class EstimatorConfig:
    """The policy-gradient estimator."""

    name: EstimatorName = EstimatorName.reinforce
    """Episodic REINFORCE (Table 1)."""
    gamma: float = 0.5
    """The reward factor: returns are sum_l gamma^l r_l."""
    baseline: Baseline = Baseline.optimal
    """optimal (Table 1, per element), mean (the mean return) or none."""

    def __post_init__(self) -> None:
        _require(0 <= self.gamma <= 1, "estimator.gamma", "in [0, 1]", self.gamma)


@dataclass
class OptimConfig:
    """The parameter step theta <- theta + lr g."""

    name: OptimName = OptimName.sgd
    """Plain gradient ascent."""
    lr: float = 0.1
    """The learning rate alpha."""

    def __post_init__(self) -> None:
        _require(self.lr >= 0, "optim.lr", ">= 0", self.lr)


@dataclass
class TrainConfig:
    """The training loop."""

    updates: int = 100
    """Parameter updates."""
    trials_per_update: int = 100
    """Trials N per learner and update."""
    population: int = 32
    """Independent learners P trained at once; summaries average over them."""
    check_every: int = 8
    """Steps between host checks for 'all trials ended'."""
    engine: Engine = Engine.eager
    """eager: fused steps, scores by one autograd call per update from per-trial sufficient
    statistics; compiled: the same steps fused by torch.compile (eager fallback when it cannot
    compile); generic: per-step autograd scores, for any human and policy."""

    def __post_init__(self) -> None:
        _require(self.updates >= 1, "train.updates", "an integer >= 1", self.updates)
        _require(
            self.trials_per_update >= 1, "train.trials_per_update", "an integer >= 1", self.trials_per_update
        )
        _require(self.population >= 1, "train.population", "an integer >= 1", self.population)
        _require(self.check_every >= 1, "train.check_every", "an integer >= 1", self.check_every)


@dataclass
class LogConfig:
    """What the run writes besides summary.json."""

    tensorboard: bool = True
    """Write TensorBoard event files in the run directory."""
    figure_every: int = 25
    """Updates between trajectory figures in TensorBoard (0: none)."""
    progress: bool = True
    """Show a progress bar (only on a terminal)."""

    def __post_init__(self) -> None:
        _require(self.figure_every >= 0, "log.figure_every", "an integer >= 0", self.figure_every)


@dataclass
class Config:
    """Everything a run needs. ``python -m torchcoadapt.train --cfg job`` prints it."""

    env: EnvConfig = field(default_factory=EnvConfig)
    human: Any = MISSING
    """One of the human options (conf/human/); each has its own schema."""
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    log: LogConfig = field(default_factory=LogConfig)
    seed: int = 0
    """Seed of the run's torch.Generator; the run is a pure function of the config."""
    device: str = "cpu"
    """cpu, cuda, cuda:N, or auto (cuda when present)."""
    dtype: Dtype = Dtype.float64
    """Floating-point precision of the simulation and the parameters."""

    def __post_init__(self) -> None:
        if self.estimator.baseline == "optimal":
            _require(
                self.train.trials_per_update >= 2,
                "train.trials_per_update",
                ">= 2 with estimator.baseline=optimal (one trial makes the estimate exactly 0)",
                self.train.trials_per_update,
            )
        check_device(self.device)

    @property
    def torch_device(self) -> torch.device:
        if self.device == "auto":
            return torch.device("cuda" if torch.cuda.is_available() else "cpu")
        return torch.device(self.device)

    @property
    def torch_dtype(self) -> torch.dtype:
        return {Dtype.float64: torch.float64, Dtype.float32: torch.float32}[self.dtype]


def check_device(device: str) -> None:
    """Refuse a device string that does not name a device of this machine."""
    allowed = (
        "cpu, auto"
        + (", cuda, cuda:0.." if torch.cuda.is_available() else "")
        + (f" (this machine has {torch.cuda.device_count()} CUDA device(s))")
    )
    if device in ("cpu", "auto"):
        return
    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError):
        raise ConfigError(f"device={device!r} is not allowed: device must be one of {allowed}") from None
    ok = dev.type == "cuda" and torch.cuda.is_available() and (dev.index or 0) < torch.cuda.device_count()
    _require(ok, "device", f"one of {allowed}", device)


def _check_known_keys(node: DictConfig, schema: type, prefix: str = "") -> None:
    """Refuse keys the schema does not declare (``+key=...`` adds them past Hydra's struct mode)."""
    allowed = {f.name for f in dataclasses.fields(schema)}
    for key in node:
        if key == "hydra" and not prefix:
            continue
        if key not in allowed:
            raise ConfigError(
                f"unknown key {prefix}{key}; allowed keys{' of ' + prefix[:-1] if prefix else ''}: "
                + ", ".join(sorted(allowed))
            )
        sub = OmegaConf.get_type(node, key)
        child = node._get_node(key)
        if isinstance(child, DictConfig) and sub is not None and dataclasses.is_dataclass(sub):
            _check_known_keys(child, sub, f"{prefix}{key}.")


def to_config(cfg: DictConfig | Config) -> Config:
    """The validated :class:`Config` of a composed config (raises :class:`ConfigError`)."""
    if isinstance(cfg, Config):
        return cfg
    _check_known_keys(cfg, Config)
    obj = OmegaConf.to_object(cfg)
    if not isinstance(obj, Config):
        raise ConfigError(f"the config does not follow the schema Config (got {type(obj).__name__})")
    return obj


SCHEMAS: list[tuple[str, str, type]] = [
    ("env", "env", EnvConfig),
    ("human", "ideal", IdealHumanConfig),
    ("policy", "policy", PolicyConfig),
    ("estimator", "estimator", EstimatorConfig),
    ("optim", "optim", OptimConfig),
]
"""(group, schema name, dataclass); an option starts ``defaults: [/schema/<group>/<name>@_here_]``."""


def register() -> None:
    """Register the schemas: ``base_config`` and, under ``schema/<group>/``, one per option kind."""
    cs = ConfigStore.instance()
    cs.store(name="base_config", node=Config)
    for group, name, node in SCHEMAS:
        cs.store(group=f"schema/{group}", name=name, node=node)
