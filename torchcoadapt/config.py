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


class TrialMapping(str, Enum):
    """How the ``N`` parallel trials of an update drive a trial-by-trial human model."""

    mean = "mean"
    """One model trial per update, driven by the mean error of the ``N`` trials."""
    sequential = "sequential"
    """``N`` model trials per update in sequence, each driven by one trial's error (all ``N``
    errors were made with the state at the start of the update)."""


class Rates(str, Enum):
    """The states of the state-space human."""

    two = "two"
    """Fast and slow states (Smith et al. 2006)."""
    one = "one"
    """The slow state alone (the fast one switched off): the single-rate model."""


@dataclass
class NoisyHumanConfig(HumanConfig):
    """The ideal user with motor noise (van Beers 2009; Harris & Wolpert 1998)."""

    name: str = "noisy"
    planning_deg: float = 1.0
    """SD of the planning noise on the aim, drawn once per trial, degrees."""
    execution_deg: float = 3.0
    """SD of the execution noise on the command's direction, drawn every step, degrees."""
    signal_dependent: float = 0.0
    """k of the signal-dependent noise: the speed is ``v_max (1 + k eps)``, eps ~ N(0, 1) per step."""

    def __post_init__(self) -> None:
        _require(self.planning_deg >= 0, "human.planning_deg", ">= 0", self.planning_deg)
        _require(self.execution_deg >= 0, "human.execution_deg", ">= 0", self.execution_deg)
        _require(self.signal_dependent >= 0, "human.signal_dependent", ">= 0", self.signal_dependent)


@dataclass
class AdaptiveHumanConfig(NoisyHumanConfig):
    """The state-space user: ``x_f' = A_f x_f + B_f e``, ``x_s' = A_s x_s + B_s e`` (Smith et al. 2006).

    ``e`` is the error it saw on the screen: the target direction minus the direction of the
    object's first motion, degrees (positive while the twist is under-compensated).
    """

    name: str = "adaptive"
    rates: Rates = Rates.two
    """two (fast + slow states) or one (the slow state alone, the single-rate model)."""
    a_fast: float = 0.92
    """Retention A_f of the fast state, per model trial."""
    b_fast: float = 0.10
    """Error sensitivity B_f of the fast state."""
    a_slow: float = 0.99
    """Retention A_s of the slow state (the single rate's A)."""
    b_slow: float = 0.035
    """Error sensitivity B_s of the slow state (the single rate's B)."""
    error_clip_deg: float | None = None
    """Clip the error at +-this many degrees (implicit learning saturates near 6); null: no clip."""
    trial_mapping: TrialMapping = TrialMapping.mean
    """mean (one model trial per update) or sequential (N model trials per update)."""
    x0_deg: float = 0.0
    """Initial compensation, degrees, put in the slow state."""

    def __post_init__(self) -> None:
        super().__post_init__()
        for key in ("a_fast", "a_slow"):
            value = getattr(self, key)
            _require(0 <= value <= 1, f"human.{key}", "in [0, 1]", value)
        for key in ("b_fast", "b_slow"):
            value = getattr(self, key)
            _require(value >= 0, f"human.{key}", ">= 0", value)
        _require(
            self.error_clip_deg is None or self.error_clip_deg > 0,
            "human.error_clip_deg",
            "null or > 0",
            self.error_clip_deg,
        )


@dataclass
class PGHumanConfig(NoisyHumanConfig):
    """The reward-learning user: its aim offset phi learned by episodic REINFORCE from the paper's reward.

    Each trial it aims at ``gamma_target + phi + eps``, ``eps ~ N(0, sigma^2)``; after an update
    ``phi <- (1 - decay) phi + lr g`` with Table 1's estimate ``g`` (score ``eps / sigma^2``)
    from the same discounted returns the machine learns from.
    """

    name: str = "pg"
    planning_deg: float = 0.0
    execution_deg: float = 0.0
    sigma_deg: float = 2.0
    """SD of its exploration, the Gaussian aim perturbation drawn once per trial, degrees."""
    lr: float = 0.05
    """Its learning rate."""
    decay: float = 0.0
    """Its forgetting: phi is pulled toward 0 by this fraction each update."""
    phi0_deg: float = 0.0
    """Initial aim offset, degrees."""

    def __post_init__(self) -> None:
        super().__post_init__()
        _require(self.sigma_deg > 0, "human.sigma_deg", "> 0", self.sigma_deg)
        _require(self.lr >= 0, "human.lr", ">= 0", self.lr)
        _require(0 <= self.decay <= 1, "human.decay", "in [0, 1]", self.decay)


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
    decay: float = 0.0
    """The machine's forgetting: after each step theta <- (1 - decay) theta (0: none)."""

    def __post_init__(self) -> None:
        _require(self.lr >= 0, "optim.lr", ">= 0", self.lr)
        _require(0 <= self.decay <= 1, "optim.decay", "in [0, 1]", self.decay)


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


@dataclass
class MapConfig:
    """The co-adaptation map (``python -m torchcoadapt.coadapt``): machine lr x human rate, batched.

    Every (machine lr, human rate) cell holds ``learners`` independent pairs; all cells run in one
    population of ``P = len(machine_lr) x len(human_rate) x learners`` for ``train.updates``
    updates of ``train.trials_per_update`` trials (``train.population`` is not used).
    """

    machine_lr: list[float] = field(default_factory=lambda: [0.01, 0.03, 0.1, 0.3, 0.6, 0.9, 1.2])
    """The machine's learning rates alpha (rows)."""
    human_rate: list[float] = field(default_factory=lambda: [0.01, 0.03, 0.1, 0.3, 0.6, 1.2, 1.8])
    """The human's rates (columns): B of the single-rate adaptive human, lr of the pg human."""
    learners: int = 8
    """Independent pairs per cell."""
    divergence_deg: float = 45.0
    """A pair has diverged once |residual| exceeds this (degrees); it is frozen there and flagged."""
    compensated: float = 0.9
    """'Time to compensation' is the first update where human + machine >= this fraction of the twist."""
    gain_trials: int = 16384
    """Trials for measuring the loop gain G that the derived boundary uses."""
    figures_dir: str = "docs/figures"
    """Where the figures go (coadapt_*.png); empty: no figures."""
    runs_dir: str = "outputs/coadapt"
    """Where the experiment runs (conf/experiment/) wrote their summary.json, for the figures."""

    def __post_init__(self) -> None:
        for key in ("machine_lr", "human_rate"):
            values = list(getattr(self, key))
            _require(
                len(values) >= 1 and all(v >= 0 for v in values),
                f"map.{key}",
                "a list of numbers >= 0",
                values,
            )
        _require(self.learners >= 1, "map.learners", "an integer >= 1", self.learners)
        _require(self.gain_trials >= 2, "map.gain_trials", "an integer >= 2", self.gain_trials)
        _require(self.divergence_deg > 0, "map.divergence_deg", "> 0", self.divergence_deg)
        _require(0 < self.compensated <= 1, "map.compensated", "in (0, 1]", self.compensated)


@dataclass
class CoadaptConfig(Config):
    """A :class:`Config` with the map's settings (``conf/coadapt.yaml``)."""

    map: MapConfig = field(default_factory=MapConfig)

    def __post_init__(self) -> None:
        super().__post_init__()
        _require(
            self.human.name in ("adaptive", "pg") and getattr(self.human, "rates", "one") == "one",
            "human",
            "adaptive_single (the single-rate adaptive human) or pg for the map",
            self.human.name + ("" if getattr(self.human, "rates", "one") == "one" else " (two rates)"),
        )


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


def to_config(cfg: DictConfig | Config, schema: type = Config) -> Config:
    """The validated :class:`Config` of a composed config (raises :class:`ConfigError`)."""
    if isinstance(cfg, Config):
        return cfg
    _check_known_keys(cfg, schema)
    obj = OmegaConf.to_object(cfg)
    if not isinstance(obj, Config):
        raise ConfigError(f"the config does not follow the schema Config (got {type(obj).__name__})")
    return obj


SCHEMAS: list[tuple[str, str, type]] = [
    ("env", "env", EnvConfig),
    ("human", "ideal", IdealHumanConfig),
    ("human", "noisy", NoisyHumanConfig),
    ("human", "adaptive", AdaptiveHumanConfig),
    ("human", "pg", PGHumanConfig),
    ("policy", "policy", PolicyConfig),
    ("estimator", "estimator", EstimatorConfig),
    ("optim", "optim", OptimConfig),
]
"""(group, schema name, dataclass); an option starts ``defaults: [/schema/<group>/<name>@_here_]``."""


def register() -> None:
    """Register the schemas: ``base_config`` and, under ``schema/<group>/``, one per option kind."""
    cs = ConfigStore.instance()
    cs.store(name="base_config", node=Config)
    cs.store(name="coadapt_config", node=CoadaptConfig)
    for group, name, node in SCHEMAS:
        cs.store(group=f"schema/{group}", name=name, node=node)
