"""Learning humans: motor noise, trial-by-trial state-space adaptation, and reward learning.

All of them aim like the paper's ideal user, at the target direction as seen on the screen, but
re-aimed by their own **compensation** ``c`` (P,) and perturbed by noise::

    aim_t  = gamma_target,t + c + eta + eps_t          eta: planning noise, one per trial (P, N)
                                                       eps_t: execution noise, every step (P, N)
    u_t    = v_max (1 + k zeta_t) [cos aim_t, sin aim_t]   zeta_t ~ N(0, 1): signal-dependent noise

The twisted joystick then reports ``aim - gamma_bias`` and the machine rotates by ``-theta``,
so the screen moves at ``gamma_target + c - theta - gamma_bias`` (plus noise): ``c`` is in the
machine's sign convention and the twist is undone when ``c + (-theta) = gamma_bias``.

The error a learning human sees (:func:`screen_error`) is the one reaching studies measure: the
target direction minus the direction of the object's **first motion** on the screen (the
machine's first action of the trial), ``e = -Outcome.first_error_rad``. It is positive while the
twist is under-compensated, so ``e = gamma_bias - c - (-theta)`` plus noise: the residual.

Every parameter may be a float (all learners alike) or a tensor (P,) (one value per learner, as
the co-adaptation map needs); every state is (P,). Learners never share state.

The noise is counter-based, as the policy's (:mod:`torchcoadapt.model.noise`): a human that draws
any noise takes two seed words per trial from the generator in :meth:`NoisyHuman.begin` (one
draw, :meth:`NoisyHuman.noise_seeds`), and every draw is then a function of the trial's seeds
and a counter::

    counter 0       (eta, xi)    = N(0, I) pair: planning noise eta, the pg human's exploration xi
    counter t + 1   (eps, zeta)  = N(0, I) pair: step t's execution noise eps and speed noise zeta

so an engine that simulates a trial to its end, or a person's trials one at a time, draws the
same noise as the generic loop.

Two clocks (``train.timeline``): on ``batch`` an update's ``N`` trials run at once and the human
learns once per update (:meth:`learn`); on ``person`` the trials run one after another and the
human learns after every trial (:meth:`learn_trial`, on that trial's (P, 1) outcome).

Each human's constants live once, in its parameters' dataclass (:class:`NoisyHumanParams`,
:class:`AdaptiveHumanParams`, :class:`PGHumanParams`, each extending the timing of
:class:`~torchcoadapt.model.humans.HumanParams`): the constructors' defaults, the config schemas
(``human.*``, which extend them), the YAML options and the native kernel's field table are
derived from them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from enum import Enum
from typing import Any

import torch
from torch import Tensor

from torchcoadapt.model.estimators import reinforce
from torchcoadapt.model.humans import Human, HumanParams, Observation, Outcome
from torchcoadapt.model.noise import gaussian, trial_seeds
from torchcoadapt.model.task import unit

Rate = float | Tensor
"""A parameter given for all learners at once (float) or per learner (tensor (P,))."""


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
class NoisyHumanParams(HumanParams):
    """The ideal user's motor noise (van Beers 2009; Harris & Wolpert 1998), and its timing."""

    planning_deg: float = field(default=1.0, metadata={"buffer": "planning_sd"})
    """SD of the planning noise on the aim, drawn once per trial, degrees."""
    execution_deg: float = field(default=3.0, metadata={"buffer": "execution_sd"})
    """SD of the execution noise on the command's direction, drawn every step, degrees."""
    signal_dependent: float = field(default=0.0, metadata={"buffer": "signal_k"})
    """k of the signal-dependent noise: the speed is ``v_max (1 + k eps)``, eps ~ N(0, 1) per step."""


@dataclass
class AdaptiveHumanParams(NoisyHumanParams):
    """The state-space user's rates: the visuomotor-rotation values of McDougle's simulations of
    the two-rate model (Smith, Ghazizadeh & Shadmehr 2006); on a 10 deg twist it plateaus near
    8.3 deg."""

    rates: Rates = Rates.two
    """two (fast + slow states) or one (the slow state alone, the single-rate model)."""
    a_fast: float = field(default=0.92, metadata={"buffer": "a_fast"})
    """Retention A_f of the fast state, per model trial."""
    b_fast: float = field(default=0.10, metadata={"buffer": "b_fast"})
    """Error sensitivity B_f of the fast state."""
    a_slow: float = field(default=0.99, metadata={"buffer": "a_slow"})
    """Retention A_s of the slow state (the single rate's A)."""
    b_slow: float = field(default=0.035, metadata={"buffer": "b_slow"})
    """Error sensitivity B_s of the slow state (the single rate's B)."""
    error_clip_deg: float | None = field(default=None, metadata={"buffer": "error_clip"})
    """Clip the error at +-this many degrees (implicit learning saturates near 6); null: no clip."""
    trial_mapping: TrialMapping = TrialMapping.mean
    """mean (one model trial per update) or sequential (N model trials per update)."""
    x0_deg: float = 0.0
    """Initial compensation, degrees, put in the slow state."""


@dataclass
class PGHumanParams(NoisyHumanParams):
    """The reward-learning user's constants (its motor noise off by default)."""

    planning_deg: float = field(default=0.0, metadata={"buffer": "planning_sd"})
    execution_deg: float = field(default=0.0, metadata={"buffer": "execution_sd"})
    sigma_deg: float = field(default=2.0, metadata={"buffer": "sigma"})
    """SD of its exploration, the Gaussian aim perturbation drawn once per trial, degrees."""
    lr: float = field(default=0.05, metadata={"buffer": "lr"})
    """Its learning rate."""
    decay: float = field(default=0.0, metadata={"buffer": "decay"})
    """Its forgetting: phi is pulled toward 0 by this fraction each update (each trial on
    train.timeline=person)."""
    baseline_rate: float = field(default=0.1, metadata={"buffer": "baseline_rate"})
    """train.timeline=person only: its per-trial baseline, a running mean of its returns,
    b <- b + baseline_rate (R - b) (the first trial's return starts it)."""
    phi0_deg: float = 0.0
    """Initial aim offset, degrees."""


def _per_learner(value: Rate, P: int, *, degrees: bool = False) -> Tensor:
    """``value`` as a float64 tensor (P,), converted from degrees to radians when asked."""
    t = torch.as_tensor(value, dtype=torch.float64).clone()
    if t.dim() == 0:
        t = t.expand(P).clone()
    if t.shape != (P,):
        raise ValueError(
            f"a per-learner parameter must be a float or have shape ({P},), got {tuple(t.shape)}"
        )
    return torch.deg2rad(t) if degrees else t


def screen_error(outcome: Outcome) -> tuple[Tensor, Tensor]:
    """The error each trial showed, ``e = target direction - first screen motion`` (P, N), radians,
    and which trials showed one (P, N) bool: a trial that began inside its target never moved."""
    return -outcome.first_error_rad, outcome.steps > 0


class NoisyHuman(Human):
    """The ideal user with planning noise (per trial), execution noise (per step) and, optionally,
    signal-dependent noise on the speed (van Beers 2009; Harris & Wolpert 1998).

    With every SD 0 it is the ideal human, draw for draw (no noise is drawn at all).
    """

    kind = "noisy"
    params_type = NoisyHumanParams
    planning_sd: Tensor
    execution_sd: Tensor
    signal_k: Tensor

    def __init__(
        self,
        population: int = 1,
        v_max: float = 1.0,
        planning_deg: Rate = NoisyHumanParams.planning_deg,
        execution_deg: Rate = NoisyHumanParams.execution_deg,
        signal_dependent: Rate = NoisyHumanParams.signal_dependent,
        *,
        timing: HumanParams | None = None,
    ) -> None:
        super().__init__(population, v_max, timing)
        P = population
        self.register_buffer("planning_sd", _per_learner(planning_deg, P, degrees=True))  # (P,) rad
        self.register_buffer("execution_sd", _per_learner(execution_deg, P, degrees=True))  # (P,) rad
        self.register_buffer("signal_k", _per_learner(signal_dependent, P))  # (P,)
        self._noisy_plan = bool((self.planning_sd > 0).any())
        self._noisy_exec = bool((self.execution_sd > 0).any())
        self._noisy_speed = bool((self.signal_k > 0).any())
        self._plan: Tensor | None = None  # (P, N) this update's per-trial aim offsets, radians
        self._seeds: Tensor | None = None  # (2, P, N) the trials' noise seeds (None: no noise drawn)
        self._t = 0  # the step within the trials, the counter of the execution noise

    @property
    def draws_noise(self) -> bool:
        """Whether the human draws noise seeds in :meth:`begin` (a noise-free one draws nothing)."""
        return self._noisy_plan or self._noisy_exec or self._noisy_speed

    def offset(self) -> Tensor:
        """The compensation ``c`` (P,), radians: how far the human re-aims against the twist."""
        return torch.zeros_like(self.planning_sd)

    def noise_seeds(self, N: int, generator: torch.Generator) -> Tensor | None:
        """The seed words (2, P, N) of the ``N`` trials' noise, one draw (None: it draws none)."""
        if not self.draws_noise:
            return None
        return trial_seeds(generator, (self.population, N), self.planning_sd.device)

    def trial_noise(self, seeds: Tensor) -> tuple[Tensor, Tensor]:
        """The per-trial pair ``(eta, xi)`` (P, N) each, N(0, 1), of counter 0."""
        return gaussian(seeds[0], seeds[1], 0, self.planning_sd.dtype)

    def plan(self, N: int, seeds: Tensor | None) -> Tensor:
        """The per-trial part of the aim, ``c + planning_sd eta`` (P, N), radians."""
        c = self.offset()[:, None].expand(-1, N)  # (P, N)
        if not self._noisy_plan or seeds is None:
            return c.clone()
        eta, _ = self.trial_noise(seeds)  # (P, N)
        return c + self.planning_sd[:, None] * eta

    @classmethod
    def from_params(cls, params: Any, population: int = 1, v_max: float = 1.0, **per_learner: Any) -> Human:
        own = [f for f in cls.params_type.__dataclass_fields__ if f not in HumanParams.__dataclass_fields__]
        kwargs = {name: getattr(params, name) for name in own}
        return cls(population, v_max, timing=params, **{**kwargs, **per_learner})

    def begin(self, N: int, generator: torch.Generator) -> None:
        self._seeds = self.noise_seeds(N, generator)  # (2, P, N) or None
        self._t = 0
        self._plan = self.plan(N, self._seeds)  # (P, N)
        super().begin(N, generator)  # the timing's hesitations, after the noise seeds

    def intend(self, obs: Observation, generator: torch.Generator) -> Tensor:
        if self._plan is None or self._plan.shape != obs.live.shape:
            raise RuntimeError("begin(N, generator) must be called before the trials of an update")
        direction = unit(obs.target - obs.pos)  # (P, N, 2)
        aim = self._plan  # (P, N)
        dtype = direction.dtype
        speed = torch.full_like(aim, self.v_max)  # (P, N)
        if self._seeds is not None and (self._noisy_exec or self._noisy_speed):
            eps, zeta = gaussian(self._seeds[0], self._seeds[1], self._t + 1, dtype)  # (P, N) each
            if self._noisy_exec:
                aim = aim + self.execution_sd[:, None] * eps
            if self._noisy_speed:
                speed = speed * (1 + self.signal_k[:, None] * zeta)
        self._t += 1
        c, s = torch.cos(aim), torch.sin(aim)  # rotate the target direction by +aim
        dx, dy = direction[..., 0], direction[..., 1]
        return speed[..., None] * torch.stack([c * dx - s * dy, s * dx + c * dy], -1)  # (P, N, 2)

    @property
    def compensation_deg(self) -> Tensor:
        return torch.rad2deg(self.offset())


class AdaptiveHuman(NoisyHuman):
    """The two-rate state-space user (Smith, Ghazizadeh & Shadmehr 2006), with motor noise::

        x_f[n+1] = A_f x_f[n] + B_f e[n]
        x_s[n+1] = A_s x_s[n] + B_s e[n]
        c = x_f + x_s

    ``e`` is :func:`screen_error`, clipped at ``+-error_clip`` when set (Kim et al. 2018). The
    single-rate model ``x[n+1] = A x[n] + B e[n]`` is this module with ``A_f = B_f = 0`` (its
    state is the slow one).

    How the ``N`` trials of an update (run in parallel with one state) drive the model:

    - ``mean``: one model trial per update, ``e[n]`` = the mean error of the update's trials;
    - ``sequential``: ``N`` model trials per update, one per trial in order, each with its own
      error: ``x <- A^N x + B sum_k A^(N-1-k) e_k`` (the errors are those of the stale state).

    Under a constant twist ``r`` with no help, the fixed point of the ``mean`` model is
    ``c_ss = r S / (1 + S)``, ``S = B_f / (1 - A_f) + B_s / (1 - A_s)`` (:meth:`steady_state_deg`).
    The defaults are :class:`AdaptiveHumanParams`'s; ``rates="one"`` (or ``single_rate``) switches
    the fast state off.
    """

    kind = "adaptive"
    params_type = AdaptiveHumanParams
    state = ("x_fast", "x_slow")
    """The buffers its learning updates (the native kernel copies them back)."""
    a_fast: Tensor
    b_fast: Tensor
    a_slow: Tensor
    b_slow: Tensor
    error_clip: Tensor
    x_fast: Tensor
    x_slow: Tensor

    def __init__(
        self,
        population: int = 1,
        v_max: float = 1.0,
        *,
        rates: Rates | str = AdaptiveHumanParams.rates,
        a_fast: Rate = AdaptiveHumanParams.a_fast,
        b_fast: Rate = AdaptiveHumanParams.b_fast,
        a_slow: Rate = AdaptiveHumanParams.a_slow,
        b_slow: Rate = AdaptiveHumanParams.b_slow,
        single_rate: bool = False,
        error_clip_deg: float | None = AdaptiveHumanParams.error_clip_deg,
        trial_mapping: TrialMapping | str = AdaptiveHumanParams.trial_mapping,
        x0_deg: Rate = AdaptiveHumanParams.x0_deg,
        planning_deg: Rate = AdaptiveHumanParams.planning_deg,
        execution_deg: Rate = AdaptiveHumanParams.execution_deg,
        signal_dependent: Rate = AdaptiveHumanParams.signal_dependent,
        timing: HumanParams | None = None,
    ) -> None:
        super().__init__(population, v_max, planning_deg, execution_deg, signal_dependent, timing=timing)
        trial_mapping = str(getattr(trial_mapping, "value", trial_mapping))
        if trial_mapping not in ("mean", "sequential"):
            raise ValueError(f"trial_mapping must be mean or sequential, got {trial_mapping!r}")
        rates = str(getattr(rates, "value", rates))
        if rates not in ("one", "two"):
            raise ValueError(f"rates must be one or two, got {rates!r}")
        P = population
        off = 0.0 if single_rate or rates == "one" else 1.0
        self.register_buffer("a_fast", off * _per_learner(a_fast, P))  # (P,)
        self.register_buffer("b_fast", off * _per_learner(b_fast, P))  # (P,)
        self.register_buffer("a_slow", _per_learner(a_slow, P))  # (P,)
        self.register_buffer("b_slow", _per_learner(b_slow, P))  # (P,)
        # Errors are angles in (-pi, pi]: a clip at pi is no clip, and keeps the state finite.
        clip = math.pi if error_clip_deg is None else min(math.radians(error_clip_deg), math.pi)
        self.register_buffer("error_clip", torch.full((P,), clip, dtype=torch.float64))  # (P,) rad
        self.register_buffer("x_fast", torch.zeros(P, dtype=torch.float64))  # (P,) rad
        self.register_buffer("x_slow", _per_learner(x0_deg, P, degrees=True))  # (P,) rad
        self.trial_mapping = trial_mapping

    def offset(self) -> Tensor:
        return self.x_fast + self.x_slow

    def steady_state_deg(self, bias_deg: float) -> Tensor:
        """``c_ss = r S / (1 + S)``, ``S = B_f / (1 - A_f) + B_s / (1 - A_s)`` (P,), degrees.

        The fixed point of the ``mean`` model under the twist ``r = bias_deg`` with the machine
        at 0; ``inf`` where a state never forgets (A = 1, B > 0): then ``c_ss = r``.
        """
        S = torch.zeros_like(self.a_slow)
        for a, b in ((self.a_fast, self.b_fast), (self.a_slow, self.b_slow)):
            S = S + torch.where(b > 0, b / (1 - a).clamp_min(1e-300), 0.0)
        return torch.where(torch.isinf(S), torch.full_like(S, bias_deg), bias_deg * S / (1 + S))

    def _errors(self, outcome: Outcome) -> tuple[Tensor, Tensor]:
        """The clipped errors (P, N), radians (0 where no error was seen), and which were seen (P, N)."""
        e, valid = screen_error(outcome)  # (P, N) rad, (P, N) bool
        clip = self.error_clip[:, None]
        return torch.maximum(torch.minimum(e, clip), -clip) * valid, valid

    def learn(self, outcome: Outcome) -> None:
        e, valid = self._errors(outcome)  # (P, N)
        with torch.no_grad():
            if self.trial_mapping == "mean":
                e_bar = e.sum(1) / valid.sum(1).clamp_min(1)  # (P,)  no valid trial: no error seen
                self.x_fast = self.a_fast * self.x_fast + self.b_fast * e_bar
                self.x_slow = self.a_slow * self.x_slow + self.b_slow * e_bar
            else:
                self._sequential(e, valid)

    def learn_trial(self, outcome: Outcome) -> None:
        """One model trial per trial played, in order (``train.timeline=person``; the outcome of
        one trial, (P, 1))::

            x_f <- A_f x_f + B_f e,   x_s <- A_s x_s + B_s e

        A trial that showed no error (it began inside its target) is no model trial: the state
        stays as it was. ``trial_mapping`` does not apply: each error was made with the state it
        updates.
        """
        e, valid = self._errors(outcome)  # (P, 1)
        with torch.no_grad():
            self._sequential(e, valid)

    def _sequential(self, e: Tensor, valid: Tensor) -> None:
        """``x <- A^n x + B sum_k A^(valid trials after k) e_k`` over the trials of (P, N) in order."""
        v = valid.to(e.dtype)  # (P, N)
        n = v.sum(1)  # (P,) model trials
        after = v.flip(1).cumsum(1).flip(1) - v  # (P, N) valid trials after trial k
        for name, a, b in (("x_fast", self.a_fast, self.b_fast), ("x_slow", self.a_slow, self.b_slow)):
            x = getattr(self, name)
            w = a[:, None] ** after  # (P, N) A^(trials after k)
            setattr(self, name, a**n * x + b * (w * e).sum(1))


class PGHuman(NoisyHuman):
    """A user that learns its aim offset ``phi`` (P,) by reward, as the machine learns ``theta``.

    Its policy: each trial it aims at ``gamma_target + phi + eps``, ``eps ~ N(0, sigma^2)``
    drawn once per trial (exploration; Therrien et al. 2016). Its score per trial is
    ``psi = d log N(phi + eps; phi, sigma^2) / d phi = eps / sigma^2``; after an update it takes
    Table 1's estimate from the returns ``R_k`` the machine sees::

        b = <psi^2 R> / <psi^2>,  g = <psi (R - b)>,  phi <- (1 - decay) phi + lr g

    On a person's clock (:meth:`learn_trial`, after every trial ``k``) one trial has no batch to
    take Table 1's baseline from; its baseline is a running mean of its past returns::

        g_k = psi_k (R_k - b_k),  phi <- (1 - decay) phi + lr g_k,  b_{k+1} = b_k + beta (R_k - b_k)

    with ``b_0 = R_0`` (the first trial moves nothing) and ``beta = baseline_rate``; ``lr`` and
    ``decay`` are then per trial. ``b_k`` depends on trials before ``k`` only, so ``g_k`` stays
    unbiased.

    Planning and execution noise (not learned from) may be added on top; both default to 0
    (:class:`PGHumanParams`).
    """

    kind = "pg"
    params_type = PGHumanParams
    state = ("phi", "ret_baseline", "baseline_seen")
    """The buffers its learning updates (the native kernel copies them back)."""
    phi: Tensor
    sigma: Tensor
    lr: Tensor
    decay: Tensor
    baseline_rate: Tensor
    ret_baseline: Tensor
    baseline_seen: Tensor

    def __init__(
        self,
        population: int = 1,
        v_max: float = 1.0,
        *,
        sigma_deg: Rate = PGHumanParams.sigma_deg,
        lr: Rate = PGHumanParams.lr,
        decay: Rate = PGHumanParams.decay,
        baseline_rate: Rate = PGHumanParams.baseline_rate,
        phi0_deg: Rate = PGHumanParams.phi0_deg,
        planning_deg: Rate = PGHumanParams.planning_deg,
        execution_deg: Rate = PGHumanParams.execution_deg,
        signal_dependent: Rate = PGHumanParams.signal_dependent,
        timing: HumanParams | None = None,
    ) -> None:
        super().__init__(population, v_max, planning_deg, execution_deg, signal_dependent, timing=timing)
        P = population
        self.register_buffer("phi", _per_learner(phi0_deg, P, degrees=True))  # (P,) rad
        self.register_buffer("sigma", _per_learner(sigma_deg, P, degrees=True))  # (P,) rad
        self.register_buffer("lr", _per_learner(lr, P))  # (P,)
        self.register_buffer("decay", _per_learner(decay, P))  # (P,)
        self.register_buffer("baseline_rate", _per_learner(baseline_rate, P))  # (P,)
        # learn_trial's running baseline of the returns, and whether a trial has started it
        self.register_buffer("ret_baseline", torch.zeros(P, dtype=torch.float64))  # (P,)
        self.register_buffer("baseline_seen", torch.zeros(P, dtype=torch.bool))  # (P,)
        if not bool((self.sigma > 0).all()):
            raise ValueError("sigma_deg must be > 0 for every learner")
        self._explore: Tensor | None = None  # (P, N) this update's exploration eps, radians

    def offset(self) -> Tensor:
        return self.phi

    @property
    def draws_noise(self) -> bool:
        return True  # its exploration, every trial

    def plan(self, N: int, seeds: Tensor | None) -> Tensor:
        c = super().plan(N, seeds)  # (P, N) phi (+ planning noise)
        assert seeds is not None  # draws_noise: begin always draws them
        _, xi = self.trial_noise(seeds)  # (P, N)
        self._explore = self.sigma[:, None] * xi
        return c + self._explore

    def learn(self, outcome: Outcome) -> None:
        if self._explore is None:
            raise RuntimeError("learn() before any trial: begin(N, generator) was never called")
        # A trial that began inside its target took no step and earned nothing: no score either.
        psi = (self._explore / self.sigma[:, None] ** 2) * (outcome.steps > 0)  # (P, N)
        g = reinforce(psi[..., None], outcome.ret, "optimal").grad[:, 0]  # (P,)
        with torch.no_grad():
            self.phi = (1 - self.decay) * self.phi + self.lr * g

    def learn_trial(self, outcome: Outcome) -> None:
        """One step after one trial (P, 1), with the running baseline of the class docstring; a
        trial of no step (it began inside its target) moves nothing."""
        if self._explore is None:
            raise RuntimeError("learn_trial() before any trial: begin(1, generator) was never called")
        valid = outcome.steps[:, 0] > 0  # (P,)
        R = outcome.ret[:, 0]  # (P,)
        with torch.no_grad():
            b = torch.where(self.baseline_seen, self.ret_baseline, R)  # (P,) b_k
            g = self._explore[:, 0] / self.sigma**2 * (R - b)  # (P,) psi_k (R_k - b_k)
            phi = (1 - self.decay) * self.phi + self.lr * g
            self.phi = torch.where(valid, phi, self.phi)
            self.ret_baseline = torch.where(valid, b + self.baseline_rate * (R - b), self.ret_baseline)
            self.baseline_seen = self.baseline_seen | valid


def parameter_buffers(params_type: type) -> tuple[str, ...]:
    """The buffers that hold the constants ``params_type`` declares itself (not those of its
    bases), in its fields' order: a field's ``buffer`` metadata names the buffer it fills."""
    own = set(params_type.__annotations__)
    return tuple(
        f.metadata["buffer"] for f in fields(params_type) if f.name in own and "buffer" in f.metadata
    )


def kernel_fields() -> tuple[str, ...]:
    """The columns of the native person's-clock kernel's human table (native_src/person.h, its
    ``H_*`` indices): the adaptive human's constants, the motor noise's, the pg human's (the
    noise it redeclares is listed once), then the state each learns. Derived from the
    parameters' dataclasses."""
    names = (
        *parameter_buffers(AdaptiveHumanParams),
        *parameter_buffers(NoisyHumanParams),
        *parameter_buffers(PGHumanParams),
        *AdaptiveHuman.state,
        *PGHuman.state,
    )
    return tuple(dict.fromkeys(names))  # first occurrence kept, in order
