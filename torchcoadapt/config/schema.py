"""Typed config schemas, registered in Hydra's ConfigStore.

Types are checked when Hydra composes the config; ranges are checked in ``__post_init__`` when
:func:`to_config` turns the composed ``DictConfig`` into these dataclasses, before any work.
Each YAML option in ``conf/<group>/`` starts from the schema of its group
(``defaults: [/schema/<group>/<name>@_here_]``), so an unknown key is refused with the allowed ones.
"""

from __future__ import annotations

import bisect
import dataclasses
import difflib
import math
import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

import torch
from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf

from torchcoadapt import conf_dir
from torchcoadapt.model.distortion import DISTORTIONS
from torchcoadapt.model.estimators import Baseline
from torchcoadapt.model.human_models import AdaptiveHumanParams, NoisyHumanParams, PGHumanParams
from torchcoadapt.model.humans import HumanParams
from torchcoadapt.model.replay import ReplayHumanParams
from torchcoadapt.model.task import TaskParams
from torchcoadapt.records.rundir import RESUME_AUTO, pending_subdir
from torchcoadapt.records.session import MAX_STEPS, SessionError, read_session


class Dtype(str, Enum):
    """Floating-point precision."""

    float64 = "float64"
    float32 = "float32"


class EstimatorName(str, Enum):
    """The policy-gradient estimators."""

    reinforce = "reinforce"
    gpomdp = "gpomdp"
    enac = "enac"


class OptimName(str, Enum):
    """The parameter steps."""

    sgd = "sgd"


class Engine(str, Enum):
    """How a rollout is executed (docs/performance.md); every engine gives the same training result."""

    eager = "eager"
    compiled = "compiled"
    native = "native"
    generic = "generic"


class ConfigError(ValueError):
    """A config value outside what is allowed; the message names the key and the allowed values."""


def _require(ok: bool, key: str, allowed: str, value: Any) -> None:
    if not ok:
        raise ConfigError(f"{key}={value!r} is not allowed: {key} must be {allowed}")


def require_one_of(key: str, value: Any, options: Iterable[str]) -> None:
    """Refuse a ``value`` of the choice ``key`` that is not one of ``options``: one line naming them
    all and the closest (:func:`did_you_mean`)."""
    options = list(options)
    if value not in options:
        close = did_you_mean(value, options) if isinstance(value, str) else ""
        raise ConfigError(f"{key}={value!r} is not allowed: {key} must be one of {', '.join(options)}{close}")


MAX_MAGNITUDE = 1e6
"""Largest screen size, speed, time step or sigma accepted: beyond it float32 sums can overflow."""
MIN_SIGMA = 1e-6
"""Smallest policy standard deviation accepted (see :class:`PolicyConfig`)."""
MAX_ANGLE_SD = 360.0
"""Largest standard deviation of a human's aim noise or exploration, degrees."""
MAX_SPEED_NOISE = 100.0
"""Largest k of the signal-dependent speed noise ``v_max (1 + k eps)``."""
MAX_RATE = 1e3
"""Largest learning rate or error sensitivity of a human model."""
MAX_TRIALS = 10**9
"""Largest ``estimator.max_trials``: chunks of trials per update, each estimate kept until the update ends."""


def _in(lo: float, value: float, hi: float) -> bool:
    """``lo <= value <= hi`` for a finite ``value`` (NaN and +-inf are never allowed)."""
    return math.isfinite(value) and lo <= value <= hi


@dataclass
class EnvConfig(TaskParams):
    """The task and its twisted joystick (paper, section V): the fields of
    :class:`~torchcoadapt.model.task.TaskParams`, range-checked."""

    def __post_init__(self) -> None:
        _require(-180 <= self.bias_deg <= 180, "env.bias_deg", "in [-180, 180]", self.bias_deg)
        _require(
            1 <= self.max_steps <= MAX_STEPS,
            "env.max_steps",
            f"an integer in [1, {MAX_STEPS}] (the longest trial a session records)",
            self.max_steps,
        )
        _require(
            _in(0, self.object_radius, MAX_MAGNITUDE) and self.object_radius > 0,
            "env.object_radius",
            f"in (0, {MAX_MAGNITUDE:g}]",
            self.object_radius,
        )
        _require(
            _in(0, self.target_radius, MAX_MAGNITUDE) and self.target_radius > 0,
            "env.target_radius",
            f"in (0, {MAX_MAGNITUDE:g}]",
            self.target_radius,
        )
        _require(
            _in(0, self.screen, MAX_MAGNITUDE)
            and self.screen > 2 * max(self.object_radius, self.target_radius),
            "env.screen",
            f"wider than the object and the target (> 2 x either radius) and <= {MAX_MAGNITUDE:g}",
            self.screen,
        )
        _require(
            _in(0, self.v_max, MAX_MAGNITUDE) and self.v_max > 0,
            "env.v_max",
            f"in (0, {MAX_MAGNITUDE:g}]",
            self.v_max,
        )
        _require(
            _in(0, self.dt, MAX_MAGNITUDE) and self.dt > 0, "env.dt", f"in (0, {MAX_MAGNITUDE:g}]", self.dt
        )
        check_trials_can_be_made(self)
        check_distortion(self, "env.")


MIN_OUTSIDE = 0.01
"""The smallest share of (start, target) draws whose start lies outside its target that a screen
may have: the task, play and the Gymnasium env redraw a start inside its target, so a screen on
which (almost) every start lies inside would draw forever."""


def outside_share(screen: float, object_radius: float, target_radius: float, grid: int = 12) -> float:
    """The share of (start, target) pairs, on a ``grid x grid`` lattice of each one's square (the
    midpoints of the cells), whose start lies outside the target (``|start - target| > target_radius``)."""
    a, b = screen - 2 * object_radius, screen - 2 * target_radius
    starts = [object_radius + a * (i + 0.5) / grid for i in range(grid)]
    targets = [target_radius + b * (i + 0.5) / grid for i in range(grid)]
    d2 = sorted((s - t) ** 2 for s in starts for t in targets)  # one axis's squared offsets
    r2 = target_radius**2
    inside = sum(bisect.bisect_right(d2, r2 - x) for x in d2)  # pairs of axes with dx2 + dy2 <= r2
    return 1 - inside / len(d2) ** 2


def check_trials_can_be_made(p: TaskParams) -> None:
    """Refuse a screen that cannot make a trial: one where (almost) no start lies outside its target
    (:data:`MIN_OUTSIDE`), and one with targets the object can never reach (its centre is kept
    ``object_radius`` from the edges, so a target in a corner ends its reach only if
    ``object_radius <= target_radius (1 + 1/sqrt 2)``)."""
    share = outside_share(p.screen, p.object_radius, p.target_radius)
    _require(
        share >= MIN_OUTSIDE,
        "env.screen",
        f"wide enough that starts lie outside their targets (with env.object_radius={p.object_radius:g} and "
        f"env.target_radius={p.target_radius:g}, {share:.1%} of them do; at least {MIN_OUTSIDE:.0%} needed)",
        p.screen,
    )
    reach = p.target_radius * (1 + 1 / math.sqrt(2))
    _require(
        p.object_radius <= reach,
        "env.object_radius",
        f"<= env.target_radius x 1.707 = {reach:g}, or a target in a corner cannot be reached (the "
        "object's centre stays object_radius from the edges)",
        p.object_radius,
    )


def check_distortion(p: TaskParams, prefix: str) -> None:
    """Refuse a distortion that is not one of :data:`~torchcoadapt.model.distortion.DISTORTIONS`
    or whose parameters are out of range (``prefix``: where the keys were given, e.g. ``env.``)."""
    require_one_of(f"{prefix}distortion", p.distortion, DISTORTIONS)
    _require(_in(-180, p.bias_deg, 180), f"{prefix}bias_deg", "in [-180, 180]", p.bias_deg)
    _require(_in(-360, p.mirror_deg, 360), f"{prefix}mirror_deg", "in [-360, 360]", p.mirror_deg)
    _require(_in(-100, p.shear, 100), f"{prefix}shear", "in [-100, 100]", p.shear)
    gain = list(p.gain)
    _require(
        len(gain) == 2 and all(_in(1e-3, g, 1e3) or _in(-1e3, g, -1e-3) for g in gain),
        f"{prefix}gain",
        "two numbers with 1e-3 <= |g| <= 1e3, e.g. [2.0, 0.5]",
        gain,
    )
    matrix = list(p.matrix)
    _require(
        len(matrix) == 4
        and all(_in(-1e3, m, 1e3) for m in matrix)
        and abs(matrix[0] * matrix[3] - matrix[1] * matrix[2]) >= 1e-6,
        f"{prefix}matrix",
        "four numbers [m11, m12, m21, m22] in [-1e3, 1e3] of an invertible matrix (|det| >= 1e-6)",
        matrix,
    )


@dataclass
class HumanConfig(HumanParams):
    """The person at the joystick: its timing are the fields of
    :class:`~torchcoadapt.model.humans.HumanParams`, range-checked; each kind's schema below
    extends its parameters' dataclass (:mod:`torchcoadapt.model.human_models`) the same way."""

    name: str = "ideal"
    """Which human model: see conf/human/."""

    def __post_init__(self) -> None:
        for key in ("reaction_ms", "ramp_ms", "pause_ms", "pause_window_ms"):
            value = getattr(self, key)
            _require(_in(0, value, 60_000), f"human.{key}", "in [0, 60000] milliseconds", value)
        _require(_in(0, self.pause_prob, 1), "human.pause_prob", "in [0, 1]", self.pause_prob)
        _require(
            _in(0, self.step_hz, 10_000) and self.step_hz > 0, "human.step_hz", "in (0, 10000]", self.step_hz
        )


@dataclass
class IdealHumanConfig(HumanConfig):
    """The paper's scripted user: full speed straight at the target."""

    name: str = "ideal"


class Timeline(str, Enum):
    """Whose clock the trials of an update run on (docs/coadaptation.md)."""

    batch = "batch"
    """All ``N`` trials of an update at once, with the human's state of the update's start; the
    human learns once per update (``human.trial_mapping``)."""
    person = "person"
    """A person's clock: each pair's ``N`` trials one after another, the human learning after
    every trial from that trial's error or return, the machine after every ``N`` trials."""

    def __str__(self) -> str:  # its value in interpolations (run directories: ${train.timeline})
        return self.value


@dataclass
class NoisyHumanConfig(NoisyHumanParams, HumanConfig):
    """The ideal user with motor noise (van Beers 2009; Harris & Wolpert 1998): the fields of
    :class:`~torchcoadapt.model.human_models.NoisyHumanParams`, range-checked."""

    name: str = "noisy"

    def __post_init__(self) -> None:
        super().__post_init__()
        for key in ("planning_deg", "execution_deg"):
            value = getattr(self, key)
            _require(_in(0, value, MAX_ANGLE_SD), f"human.{key}", f"in [0, {MAX_ANGLE_SD:g}] degrees", value)
        _require(
            _in(0, self.signal_dependent, MAX_SPEED_NOISE),
            "human.signal_dependent",
            f"in [0, {MAX_SPEED_NOISE:g}]",
            self.signal_dependent,
        )


@dataclass
class AdaptiveHumanConfig(AdaptiveHumanParams, NoisyHumanConfig):
    """The state-space user: ``x_f' = A_f x_f + B_f e``, ``x_s' = A_s x_s + B_s e`` (Smith et al. 2006).

    ``e`` is the error it saw on the screen: the target direction minus the direction of the
    object's first motion, degrees (positive while the twist is under-compensated). The fields of
    :class:`~torchcoadapt.model.human_models.AdaptiveHumanParams`, range-checked.
    """

    name: str = "adaptive"

    def __post_init__(self) -> None:
        super().__post_init__()
        for key in ("a_fast", "a_slow"):
            value = getattr(self, key)
            _require(_in(0, value, 1), f"human.{key}", "in [0, 1]", value)
        for key in ("b_fast", "b_slow"):
            value = getattr(self, key)
            _require(_in(0, value, MAX_RATE), f"human.{key}", f"in [0, {MAX_RATE:g}]", value)
        _require(
            self.error_clip_deg is None or (_in(0, self.error_clip_deg, 360) and self.error_clip_deg > 0),
            "human.error_clip_deg",
            "null or in (0, 360]",
            self.error_clip_deg,
        )
        _require(_in(-360, self.x0_deg, 360), "human.x0_deg", "in [-360, 360]", self.x0_deg)


@dataclass
class PGHumanConfig(PGHumanParams, NoisyHumanConfig):
    """The reward-learning user: its aim offset phi learned by episodic REINFORCE from the paper's reward.

    Each trial it aims at ``gamma_target + phi + eps``, ``eps ~ N(0, sigma^2)``; after an update
    ``phi <- (1 - decay) phi + lr g`` with Table 1's estimate ``g`` (score ``eps / sigma^2``)
    from the same discounted returns the machine learns from. The fields of
    :class:`~torchcoadapt.model.human_models.PGHumanParams`, range-checked.
    """

    name: str = "pg"

    def __post_init__(self) -> None:
        super().__post_init__()
        _require(
            _in(0, self.sigma_deg, MAX_ANGLE_SD) and self.sigma_deg > 0,
            "human.sigma_deg",
            f"in (0, {MAX_ANGLE_SD:g}] degrees",
            self.sigma_deg,
        )
        _require(_in(0, self.lr, MAX_RATE), "human.lr", f"in [0, {MAX_RATE:g}]", self.lr)
        _require(_in(0, self.decay, 1), "human.decay", "in [0, 1]", self.decay)
        _require(_in(-360, self.phi0_deg, 360), "human.phi0_deg", "in [-360, 360]", self.phi0_deg)
        _require(
            _in(0, self.baseline_rate, 1) and self.baseline_rate > 0,
            "human.baseline_rate",
            "in (0, 1]",
            self.baseline_rate,
        )


class PolicyName(str, Enum):
    """The machine's policies."""

    rotation = "rotation"
    """``a ~ N(R(theta) x, Sigma)``: one angle per learner (the paper's)."""
    linear = "linear"
    """``a ~ N(M x, Sigma)``: a full 2 x 2 matrix per learner."""


class Gain(str, Enum):
    """How the linear machine's scale is set (the reward does not identify it)."""

    fixed = "fixed"
    """After every step ``M <- sqrt 2 M / |M|_F``: the machine passes on the joystick's mean speed."""
    free = "free"
    """``M`` unconstrained (its scale drifts up: a larger mean makes the same noise a smaller angle)."""


@dataclass
class PolicyConfig:
    """The machine's Gaussian policy: rotation (the paper's) or linear."""

    name: PolicyName = PolicyName.rotation
    """rotation (theta, D = 1) or linear (a 2 x 2 matrix M, D = 4)."""
    theta0_deg: float = 0.0
    """Initial rotation theta, degrees (rotation)."""
    m0: list[float] | None = None
    """Initial matrix [m11, m12, m21, m22] of the linear policy, row by row; null: the identity."""
    gain: Gain = Gain.fixed
    """The linear policy's gain rule: fixed (|M|_F = sqrt 2 after every step) or free."""
    sigma: list[float] = field(default_factory=lambda: [0.1, 0.1])
    """Standard deviations (sigma1, sigma2) of the screen velocity, per axis."""

    def __post_init__(self) -> None:
        _require(_in(-360, self.theta0_deg, 360), "policy.theta0_deg", "in [-360, 360]", self.theta0_deg)
        # sigma^2 divides every score: below MIN_SIGMA the scores and psi^2 overflow float32.
        _require(
            len(self.sigma) == 2 and all(_in(MIN_SIGMA, s, MAX_MAGNITUDE) for s in self.sigma),
            "policy.sigma",
            f"two numbers in [{MIN_SIGMA:g}, {MAX_MAGNITUDE:g}], e.g. [0.1, 0.1]",
            list(self.sigma),
        )
        _require(
            self.m0 is None or (len(self.m0) == 4 and all(_in(-1e3, m, 1e3) for m in self.m0)
                                and any(m != 0 for m in self.m0)),
            "policy.m0",
            "null (the identity) or four numbers [m11, m12, m21, m22] in [-1e3, 1e3], not all 0",
            None if self.m0 is None else list(self.m0),
        )  # fmt: skip
        # a key that only the linear policy reads is refused, not ignored
        if self.name == PolicyName.rotation:
            for key, given, instead in (
                ("m0", self.m0 is not None, "the rotation policy starts at policy.theta0_deg"),
                ("gain", self.gain != Gain.fixed, "a rotation keeps the joystick's speed"),
            ):
                if given:
                    raise ConfigError(
                        f"policy.{key}={_show(getattr(self, key))} is not allowed with policy=rotation: only "
                        f"the linear policy (policy=linear) reads policy.{key}; {instead}"
                    )


@dataclass
class ScheduleConfig:
    """Blocks of a protocol (baseline, perturbation, clamp, washout, drift): torchcoadapt/config/schedule.py.

    Each block is a mapping with its length, ``updates`` or ``trials`` (its unit; play counts both
    in trials), any of the distortion's keys of ``env`` (distortion, bias_deg, gain, mirror_deg,
    shear, matrix), ``clamp``, and ``drift`` ({kind: ramp|sinusoid|walk, key, to, amplitude, period,
    sd}). Empty: no schedule. A block in trials may end inside an update on the person's clock
    (torchcoadapt/config/schedule.py says how that update is counted).
    """

    blocks: list[Any] = field(default_factory=list)
    """The blocks in order; the run's length is their total."""
    max_block: int | None = None
    """Cut every block to at most this many updates (a block in trials: this many updates' trials;
    ``debug=smoke``: 2); null: as given."""

    def __post_init__(self) -> None:
        _require(
            self.max_block is None or self.max_block >= 1, "schedule.max_block", "null or an integer >= 1",
            self.max_block,
        )  # fmt: skip


@dataclass
class EstimatorConfig:
    """The policy-gradient estimator."""

    name: EstimatorName = EstimatorName.reinforce
    """reinforce (Table 1), gpomdp (per-step G(PO)MDP) or enac (episodic natural actor-critic)."""
    gamma: float = 0.5
    """The reward factor: returns are sum_l gamma^l r_l."""
    baseline: Baseline = Baseline.optimal
    """optimal (Table 1, per element), mean (the mean return) or none."""
    until_converged: bool = False
    """Table 1's "repeat trials until the gradient estimate converged": draw chunks of
    train.trials_per_update trials until the estimate's standard error is <= tol, or max_trials."""
    tol: float = 0.02
    """With until_converged: the largest standard error of every element of g (gradient units)."""
    max_trials: int = 2000
    """With until_converged: the cap on trials per learner and update."""

    def __post_init__(self) -> None:
        _require(_in(0, self.gamma, 1), "estimator.gamma", "in [0, 1]", self.gamma)
        _require(_in(0, self.tol, math.inf), "estimator.tol", "finite and >= 0", self.tol)
        _require(
            2 <= self.max_trials <= MAX_TRIALS,
            "estimator.max_trials",
            f"an integer in [2, {MAX_TRIALS:g}]",
            self.max_trials,
        )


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
        _require(_in(0, self.lr, math.inf), "optim.lr", "finite and >= 0", self.lr)
        _require(_in(0, self.decay, 1), "optim.decay", "in [0, 1]", self.decay)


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
    checkpoint_every: int = 10
    """Updates between checkpoints in the run directory (0: only at the end); see docs/checkpoints.md."""
    engine: Engine = Engine.native
    """native: each trial simulated to its end in a C kernel built on first use (CPU; eager when
    no C compiler, compiled on other devices, eager for updates that record paths); eager: fused
    steps, scores from per-trial sufficient statistics (their coefficients by one autograd call);
    compiled: the same steps fused by torch.compile (eager fallback when it cannot compile);
    generic: per-step autograd scores, for any human and policy. The ideal human and the rotation
    policy only: any other pair runs generic whatever the engine."""
    timeline: Timeline = Timeline.batch
    """batch: an update's N trials run at once, the human learns once per update; person: each
    pair's trials one after another, the human learning after every trial and the machine after
    every N, as in play (engine=native: one C call per update for the ideal, noisy, adaptive and
    pg humans; other engines and humans: one rollout call per trial)."""
    record_trials: int = 0
    """Record the trials of the first K learners, step by step, in the session format that play
    writes and fit reads (<run dir>/trials/learner_<p>/session.jsonl); 0: none. A recorded run
    goes to the generic engine (torchcoadapt/run/trials.py)."""

    def __post_init__(self) -> None:
        _require(self.updates >= 1, "train.updates", "an integer >= 1", self.updates)
        _require(
            self.trials_per_update >= 1, "train.trials_per_update", "an integer >= 1", self.trials_per_update
        )
        _require(self.population >= 1, "train.population", "an integer >= 1", self.population)
        _require(self.check_every >= 1, "train.check_every", "an integer >= 1", self.check_every)
        _require(
            self.checkpoint_every >= 0, "train.checkpoint_every", "an integer >= 0", self.checkpoint_every
        )
        _require(
            0 <= self.record_trials <= self.population,
            "train.record_trials",
            f"an integer from 0 (none) to train.population ({self.population})",
            self.record_trials,
        )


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
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    seed: int = 0
    """Seed of the run's torch.Generator; the run is a pure function of the config."""
    device: str = "cpu"
    """cpu, cuda, cuda:N, or auto (cuda when present)."""
    dtype: Dtype = Dtype.float64
    """Floating-point precision of the simulation and the parameters."""
    resume: str | None = None
    """A run directory to continue from its checkpoint (docs/checkpoints.md); null: a new run;
    ``auto``: continue from this run directory's own checkpoint when it holds one, else start
    afresh (a requeued cluster job, each job of a multirun in its own directory)."""

    def __post_init__(self) -> None:
        _require(0 <= self.seed < 2**63, "seed", "an integer in [0, 2**63)", self.seed)
        _require(
            self.resume is None or self.resume.strip() != "", "resume", "null or a run directory", self.resume
        )
        name = getattr(self.human, "name", None)
        humans = [n for group, n, _ in SCHEMAS if group == "human"]
        require_one_of("human.name", name, humans)
        if self.estimator.baseline == "optimal":
            _require(
                self.train.trials_per_update >= 2,
                "train.trials_per_update",
                ">= 2 with estimator.baseline=optimal (one trial makes the estimate exactly 0)",
                self.train.trials_per_update,
            )
        if self.estimator.until_converged:
            _require(
                self.estimator.max_trials >= 2 * self.train.trials_per_update,
                "estimator.max_trials",
                ">= 2 x train.trials_per_update with estimator.until_converged=true"
                f" (the standard error needs two chunks of {self.train.trials_per_update} trials)",
                self.estimator.max_trials,
            )
        check_device(self.device)
        check_memory(self)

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
    figures_dir: str = "outputs/coadapt/figures"
    """Where the figures go (coadapt_*.png); empty: no figures. The committed figures are redrawn
    only when a command names docs/: ``map.figures_dir=docs/figures``."""
    runs_dir: str = "outputs/coadapt/batch"
    """Where the experiment runs (conf/experiment/) wrote their summary.json, for the figures."""
    chunks: int = 1
    """Split the map's rows (machine lrs) into this many jobs; chunk c runs rows c, c + chunks, ..."""
    chunk: int = 0
    """Which of the ``chunks`` to run, 0 .. chunks - 1 (its pairs drawn with seed ``seed + chunk``)."""
    gather: str = ""
    """A sweep directory whose jobs ran the chunks of one map: merge their map.json, run nothing."""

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
        _require(self.chunks >= 1, "map.chunks", "an integer >= 1", self.chunks)
        _require(0 <= self.chunk < self.chunks, "map.chunk", f"in 0 .. {self.chunks - 1}", self.chunk)
        _require(
            self.chunks <= len(self.machine_lr),
            "map.chunks",
            f"at most the {len(self.machine_lr)} rows of map.machine_lr",
            self.chunks,
        )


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
        _require(self.policy.name == "rotation", "policy", "rotation for the map", self.policy.name.value)


BYTES_PER_TRIAL = 1024
"""A bound on the memory one trial of one learner takes during an update: the peak RSS of
``train.updates=1 train.population=32`` grew by about 440 bytes per trial (native engine) and
720 (generic, ``human=noisy``) from 100 to 20 000 trials (docs/checkpoints.md)."""
BYTES_PER_CHUNK = 2048
"""A bound on the memory of one until-converged chunk's kept estimate (three (P, D) tensors and
their Python objects: about 1200 bytes at P = 2, measured), besides ``24 P`` bytes of values."""


def machine_memory(device: torch.device) -> int:
    """Bytes of memory of ``device``: the GPU's total, or the machine's physical memory."""
    if device.type == "cuda":
        return int(torch.cuda.get_device_properties(device).total_memory)
    try:
        return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):  # not a POSIX system: no check
        return 2**63


def check_memory(cfg: Config) -> None:
    """Refuse a population x trials (or an until-converged cap) that cannot fit in memory.

    Estimate: ``P N BYTES_PER_TRIAL`` for one chunk of trials, plus
    ``(max_trials / N) (BYTES_PER_CHUNK + 24 P)`` for the estimates an until-converged update keeps.
    """
    P, N = cfg.train.population, cfg.train.trials_per_update
    need = P * N * BYTES_PER_TRIAL
    if cfg.estimator.until_converged:
        need += (cfg.estimator.max_trials // N) * (BYTES_PER_CHUNK + 24 * P)
    have = machine_memory(cfg.torch_device)
    if need > have:
        raise ConfigError(
            f"train.population={P} x train.trials_per_update={N}"
            + (f" (estimator.max_trials={cfg.estimator.max_trials})" if cfg.estimator.until_converged else "")
            + f" needs about {need / 2**30:.1f} GiB, more than this machine's {have / 2**30:.1f} GiB: "
            "use fewer learners or trials (or a smaller estimator.max_trials)"
        )
    for what, size in memory_parts(cfg):
        need += size
        if need > have:
            raise ConfigError(
                f"{what} needs about {size / 2**30:.1f} GiB (the run {need / 2**30:.1f} GiB in all), more "
                f"than this machine's {have / 2**30:.1f} GiB: make it smaller"
            )


def check_allocation(what: str, need: int, device: torch.device | str = "cpu") -> None:
    """Refuse, before allocating, ``need`` bytes that ``device`` cannot hold; ``what`` names the
    setting that asks for them (an app's own sizes: the Gymnasium env's ``num_envs``, the
    benchmark's ``--eval-states``)."""
    have = machine_memory(torch.device(device))
    if need > have:
        raise ConfigError(
            f"{what} needs about {need / 2**30:.1f} GiB, more than this machine's {have / 2**30:.1f} GiB: "
            "make it smaller"
        )


HISTORY_TAGS = 8
"""Per-update histories a run keeps (one (P,) tensor each: theta, the gradient and the split tags)."""
BYTES_PER_HISTORY = 256
"""A bound on one history entry's tensor beside its ``8 P`` bytes of values."""
BYTES_PER_WALK_STEP = 64
"""A random-walk drift's memory per update: its draws (a tensor) and their cumulated values (floats)."""


def _blocks_length(cfg: Config) -> tuple[int, int]:
    """The run's updates by its blocks (0 without any) and the updates of its random-walk blocks."""
    total = walks = 0
    cut = cfg.schedule.max_block
    for item in cfg.schedule.blocks or []:
        get = getattr(item, "get", None)
        length = get("updates") if get is not None else None
        if isinstance(length, bool) or not isinstance(length, int) or length < 0:
            continue  # refused with its block's name when the schedule is read
        length = min(length, cut) if cut is not None else length
        total += length
        drift = get("drift")
        if getattr(drift, "get", None) is not None and drift.get("kind") == "walk":
            walks += length
    return total, walks


def memory_parts(cfg: Config) -> list[tuple[str, int]]:
    """What a run allocates besides one update's trials: its histories over its length, its
    random-walk drifts, and a co-adaptation map's population (``map``)."""
    P, N = cfg.train.population, cfg.train.trials_per_update
    blocks, walks = _blocks_length(cfg)
    updates = blocks or cfg.train.updates
    parts = (
        [(f"schedule.blocks' random walks of {walks} updates", walks * BYTES_PER_WALK_STEP)] if walks else []
    )
    parts.append(
        (f"train.updates={updates} of histories", updates * HISTORY_TAGS * (8 * P + BYTES_PER_HISTORY))
    )
    m = getattr(cfg, "map", None)
    if m is not None:
        rows = len(range(len(m.machine_lr))[m.chunk :: m.chunks])
        pairs = rows * len(m.human_rate) * m.learners
        parts.append(
            (
                f"the map's {rows} x {len(m.human_rate)} x {m.learners} learners (map.machine_lr x "
                f"map.human_rate x map.learners) over train.updates={updates}",
                pairs * (N * BYTES_PER_TRIAL + 2 * 8 * updates),
            )
        )
    return parts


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
        close = did_you_mean(device, ["cpu", "auto", "cuda"])
        raise ConfigError(
            f"device={device!r} is not allowed: device must be one of {allowed}{close}"
        ) from None
    ok = dev.type == "cuda" and torch.cuda.is_available() and (dev.index or 0) < torch.cuda.device_count()
    _require(ok, "device", f"one of {allowed}", device)


def did_you_mean(word: str, options: Iterable[str]) -> str:
    """`` (did you mean <the closest option>?)``, or "" when none is close (difflib's ratio >= 0.6)."""
    close = difflib.get_close_matches(word, list(options), n=1)
    return f" (did you mean {close[0]}?)" if close else ""


def unknown_key(key: str, known: Iterable[str]) -> str:
    """The refusal of an unknown dotted ``key``: the closest of the ``known`` dotted keys, and the
    keys allowed beside it (the keys of its parent, or the top-level keys)."""
    known = sorted(set(known))
    parent = key.rpartition(".")[0]
    siblings = sorted({k[len(parent) + 1 :].split(".")[0] for k in known if k.startswith(parent + ".")})
    if not (parent and siblings):
        parent, siblings = "", sorted({k.split(".")[0] for k in known})
    where = f"the keys of {parent} are" if parent else "the top-level keys are"
    return f"unknown key {key}{did_you_mean(key, known)}; {where} {', '.join(siblings)}"


def _check_known_keys(node: DictConfig, schema: type, prefix: str = "") -> None:
    """Refuse keys the schema does not declare (``+key=...`` adds them past Hydra's struct mode)."""
    allowed = {f.name for f in dataclasses.fields(schema)}
    for key in node:
        if key == "hydra" and not prefix:
            continue
        if key not in allowed:
            raise ConfigError(unknown_key(f"{prefix}{key}", (f"{prefix}{a}" for a in allowed)))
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


def _options(group: str) -> list[str]:
    """The options of a config group: the YAML files of ``conf/<group>/``."""
    return sorted(p.stem for p in (conf_dir() / group).glob("*.yaml"))


def _show(value: Any) -> str:
    """A config value as a command line writes it: an enum by its value, a bool as true/false."""
    if isinstance(value, Enum):
        return str(value.value)
    return str(value).lower() if isinstance(value, bool) else str(value)


def register() -> None:
    """Register the schemas: ``base_config`` and, under ``schema/<group>/``, one per option kind."""
    cs = ConfigStore.instance()
    cs.store(name="base_config", node=Config)
    # conf/config.yaml: a resumed run writes into the resumed directory (resume=auto keeps the new,
    # or the sweep's, directory and resumes only where it holds a checkpoint). Hydra writes its
    # records into a pending folder that the run moves to .hydra/ (or .hydra/resume-<time>/ beside
    # the original ones) once accepted, and removes when refused (torchcoadapt.records.rundir).
    OmegaConf.register_new_resolver(
        "tca.run_dir", lambda resume, new: new if resume in (None, RESUME_AUTO) else resume, replace=True
    )
    OmegaConf.register_new_resolver("tca.hydra_subdir", pending_subdir, replace=True)
    # the help pages (conf/hydra/help/): a group's options, ${tca.options:human}, and a value as a
    # command line writes it, ${tca.show:${dtype}}
    OmegaConf.register_new_resolver("tca.options", lambda group: ", ".join(_options(group)), replace=True)
    OmegaConf.register_new_resolver("tca.show", _show, replace=True)
    cs.store(name="coadapt_config", node=CoadaptConfig)
    for group, name, node in SCHEMAS:
        cs.store(group=f"schema/{group}", name=name, node=node)
    cs.store(name="play_config", node=PlaySessionConfig)


# --- A recorded person as a human, and the interactive session (python -m torchcoadapt.play) ---


@dataclass
class ReplayHumanConfig(ReplayHumanParams, HumanConfig):
    """A recorded person's intended commands, replayed open-loop (``torchcoadapt.model.replay``):
    the fields of :class:`~torchcoadapt.model.replay.ReplayHumanParams`, range-checked."""

    name: str = "replay"

    def __post_init__(self) -> None:
        super().__post_init__()
        _require(self.path != "", "human.path", "the path of a recorded session.jsonl", self.path)
        try:
            session = read_session(self.path)
        except SessionError as err:
            raise ConfigError(f"human.path={self.path!r} is not allowed: {err}") from None
        _require(
            len(session.trials) > 0, "human.path", "a session with at least one completed trial", self.path
        )


class InputName(str, Enum):
    """Where the person's command comes from in ``python -m torchcoadapt.play``."""

    keyboard = "keyboard"
    mouse = "mouse"
    gamepad = "gamepad"
    auto = "auto"


@dataclass
class PlayConfig:
    """The interactive session: a person steers, the machine adapts online."""

    input: InputName = InputName.keyboard
    """keyboard (arrows/WASD), mouse (a virtual joystick: drag from where the button went down),
    gamepad (an analog stick), or auto (the configured human model steers: demos and checks)."""
    adapt: bool = True
    """false: the machine is frozen at policy.theta0_deg (the control condition)."""
    trials: int = 400
    """The session ends after this many completed trials (or on Escape / window close); 400 was
    chosen on simulated participants with a person's timing (docs/play.md)."""
    step_hz: float = 20.0
    """Task steps per wall-clock second; 0 runs unpaced, as fast as possible (auto input, checks)."""
    window_px: int = 700
    """Side of the square window, pixels; the screen of env.screen units is scaled to it."""
    overlay: bool = False
    """Show the experimenter's overlay (theta, trial, reach time) from the start."""
    overlay_key: str = "f1"
    """The key (a pygame key name) that toggles the overlay."""
    full_speed: bool = True
    """Any deflection past the dead zone gives full speed v_max (the paper's human);
    false: speed proportional to the deflection."""
    deadzone: float = 0.15
    """Deflections shorter than this fraction of full deflection give no command."""
    mouse_radius_px: int = 80
    """Pointer offset, pixels, that counts as a full deflection of the mouse's virtual joystick."""
    gamepad_axes: list[int] = field(default_factory=lambda: [0, 1])
    """The gamepad's (x, y) axis numbers; y is flipped so that pushing up moves up."""
    instructions: bool = True
    """Show the instruction screen and wait for a key or button before the first trial."""
    inter_trial_s: float = 0.5
    """Pause between trials, seconds (not with step_hz=0)."""
    summary_s: float = 30.0
    """The summary screen stays until a key or button, or this many seconds."""
    screenshot: str = ""
    """Save the window as a PNG to this path at step screenshot_step of the last trial."""
    screenshot_step: int = 12

    def __post_init__(self) -> None:
        _require(self.trials >= 1, "play.trials", "an integer >= 1", self.trials)
        _require(_in(0, self.step_hz, 10_000), "play.step_hz", "in [0, 10000] (0: unpaced)", self.step_hz)
        _require(self.window_px >= 100, "play.window_px", "an integer >= 100", self.window_px)
        _require(0 <= self.deadzone < 1, "play.deadzone", "in [0, 1)", self.deadzone)
        _require(self.mouse_radius_px >= 1, "play.mouse_radius_px", "an integer >= 1", self.mouse_radius_px)
        _require(
            len(self.gamepad_axes) == 2 and min(self.gamepad_axes) >= 0,
            "play.gamepad_axes",
            "two axis numbers >= 0, e.g. [0, 1]",
            list(self.gamepad_axes),
        )
        _require(self.inter_trial_s >= 0, "play.inter_trial_s", ">= 0", self.inter_trial_s)
        _require(self.summary_s >= 0, "play.summary_s", ">= 0", self.summary_s)
        _require(self.screenshot_step >= 0, "play.screenshot_step", "an integer >= 0", self.screenshot_step)


@dataclass
class PlaySessionConfig(Config):
    """Everything ``python -m torchcoadapt.play`` needs: the training config plus ``play``.

    Of ``train`` only ``trials_per_update`` and ``timeline`` are used; ``human`` steers only with
    ``play.input=auto``.
    """

    play: PlayConfig = field(default_factory=PlayConfig)


def to_play_config(cfg: DictConfig | PlaySessionConfig) -> PlaySessionConfig:
    """The validated :class:`PlaySessionConfig` of a composed ``play`` config (raises ConfigError)."""
    if isinstance(cfg, PlaySessionConfig):
        return cfg
    _check_known_keys(cfg, PlaySessionConfig)
    obj = OmegaConf.to_object(cfg)
    if not isinstance(obj, PlaySessionConfig):
        raise ConfigError(
            f"the config does not follow the schema PlaySessionConfig (got {type(obj).__name__})"
        )
    return obj


SCHEMAS.append(("human", "replay", ReplayHumanConfig))
