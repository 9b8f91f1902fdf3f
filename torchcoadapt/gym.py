"""Gymnasium environments of the task; ``import torchcoadapt.gym`` registers ``torchcoadapt/Reach-v0``.

The machine is the agent; the configured human (any ``human=`` option) lives inside the
environment, so an agent from any library co-adapts with it exactly as this project's learner does::

    import gymnasium as gym
    import torchcoadapt.gym

    env = gym.make("torchcoadapt/Reach-v0", overrides=["human=ideal", "env.bias_deg=10"])
    envs = gym.make_vec("torchcoadapt/Reach-v0", num_envs=64, overrides=["human=ideal"])

Action
    The screen velocity ``a = [v_xs, v_ys]`` (units/s), a ``Box(-v_max, v_max, (2,), float32)``;
    an action outside the box is clipped to it (the joystick's full deflection per axis); one that
    is not finite (NaN, +-inf) raises ``ValueError``.
Observation
    The joystick velocity ``x_t = R(gamma_bias) u_t`` the human produced this step,
    ``Box(-2 v_max, 2 v_max, (2,))`` (clipped to it). With ``observe_positions=True`` also the
    object's centre and the target's centre divided by the screen side, each in ``[0, 1]^2``:
    ``[x_j, y_j, p_x, p_y, t_x, t_y] / [1, 1, S, S, S, S]``, shape ``(6,)``.
Reward (with its bounds)
    The paper's ``r_t = (|d_{t-1}| - |d_t|) / |p_t - p_{t-1}|`` in ``[-1, 1]``: the cosine between
    the motion and the direction to the target (0 for a step with no motion).
Starting state
    Object and target uniform on the screen (:meth:`ReachTask.reset`), redrawn while the object
    starts inside the target, so every episode has at least one step.
Episode end
    One episode is one reach: ``terminated`` when the object's centre is within the target radius,
    ``truncated`` after ``env.max_steps`` steps without reaching it.

Randomness comes only from a ``torch.Generator`` seeded by ``reset(seed=...)``. The human's
hooks run as in training: :meth:`Human.begin` when trials start, :meth:`Human.learn` with an
:class:`Outcome` of the reaches that just ended (``(1, K)`` for ``K`` of them), the return being
discounted by ``estimator.gamma``.

:class:`ReachVectorEnv` serves ``num_envs`` trials from **one** batched task (``P = 1``,
``N = num_envs``) through Gymnasium's vector API, with next-step autoreset (Gymnasium's
default): the step after a trial ended resets that trial, ignores its action and returns reward 0.
A ``num_envs`` whose trials cannot fit in memory is refused (:class:`ConfigError`, a ``ValueError``)
before anything is allocated.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from omegaconf import DictConfig
from torch import Tensor

from torchcoadapt.config.compose import compose_checked
from torchcoadapt.config.schema import BYTES_PER_TRIAL, Config, ConfigError, check_allocation, to_config
from torchcoadapt.learning import learn_human
from torchcoadapt.learning.factory import make_human, make_task
from torchcoadapt.model.humans import Observation, Outcome
from torchcoadapt.model.task import TaskState, signed_angle

ENV_ID = "torchcoadapt/Reach-v0"
MAX_REDRAWS = 10_000
"""Draws of a trial's start and target before a screen is given up as one that cannot make a trial
(with 1 % of the draws outside the target, the chance of reaching it is below 1e-43)."""


def compose(overrides: Sequence[str] = ()) -> Config:
    """The validated config ``python -m torchcoadapt.train <overrides>`` would run.

    Uses Hydra's compose API, so it cannot run inside another Hydra app: there, pass ``cfg=``.
    """
    from hydra.core.global_hydra import GlobalHydra

    if GlobalHydra.instance().is_initialized():
        raise RuntimeError(
            "Hydra is already initialized (inside a Hydra app): build the env with cfg=<the composed config>"
        )
    config = compose_checked("config", overrides, to_config)  # a refusal: ConfigError, one line
    assert isinstance(config, Config)
    return config


def observation_space(cfg: Config, observe_positions: bool, dtype: type = np.float32) -> spaces.Box:
    """The observation space of one trial (see the module docstring)."""
    v = 2 * cfg.env.v_max
    low, high = [-v, -v], [v, v]
    if observe_positions:
        low, high = [*low, 0, 0, 0, 0], [*high, 1, 1, 1, 1]
    return spaces.Box(np.array(low, dtype), np.array(high, dtype), dtype=dtype)


def action_space(cfg: Config, dtype: type = np.float32) -> spaces.Box:
    """The action space of one trial: the screen velocity, ``[-v_max, v_max]^2``."""
    v = cfg.env.v_max
    return spaces.Box(-v, v, shape=(2,), dtype=dtype)


def check_trials(what: str, N: int, cfg: Config) -> None:
    """Refuse (:class:`ConfigError`, one line naming ``what``, the setting that asks for them) ``N``
    trials that cannot fit in the memory of the config's device, before anything is allocated."""
    check_allocation(what, N * BYTES_PER_TRIAL, cfg.torch_device)


class TrialBatch:
    """``N`` trials of one learner (``P = 1``) stepped by external actions; shared by both envs.
    ``what``: the setting that chose ``N``, named if ``N`` trials cannot fit in memory."""

    def __init__(self, cfg: Config, N: int, observe_positions: bool = False, what: str = "num_envs") -> None:
        check_trials(f"{what}={N}", N, cfg)
        self.cfg = cfg
        self.N = N
        self.observe_positions = observe_positions
        self.dtype = cfg.torch_dtype
        self.device = cfg.torch_device
        self.task = make_task(cfg.env).to(self.device, self.dtype)
        self.human = make_human(cfg.human, 1, cfg.env.v_max).to(self.device, self.dtype)
        self.generator = torch.Generator(device=self.device)
        self.obs_space = observation_space(cfg, observe_positions)
        self.act_space = action_space(cfg)
        self.state: TaskState | None = None
        self.x: Tensor | None = None  # (1, N, 2) joystick velocity of the current step
        zeros = torch.zeros(1, N, dtype=self.dtype, device=self.device)
        self.ret, self.first_error, self.discount = zeros.clone(), zeros.clone(), zeros.clone()  # (1, N)

    def seed(self, seed: int) -> None:
        self.generator.manual_seed(seed)

    def _draw(self, K: int) -> TaskState:
        """``K`` new trials; those that start inside their target are redrawn (at most
        :data:`MAX_REDRAWS` times: the config's screen lets at least 1 % of the starts lie outside)."""
        s = self.task.reset(1, K, self.generator)
        for _ in range(MAX_REDRAWS):
            if not bool(s.done.any()):
                break
            again = self.task.reset(1, K, self.generator)
            keep = ~s.done[..., None]  # (1, K, 1)
            s = TaskState(
                pos=torch.where(keep, s.pos, again.pos),
                target=torch.where(keep, s.target, again.target),
                done=s.done & again.done,
                steps=s.steps,
            )
        if bool(s.done.any()):
            raise ConfigError(
                f"env.screen={self.cfg.env.screen:g}: {MAX_REDRAWS} draws left a start inside its target "
                "(env.target_radius, env.object_radius): make the screen larger or the target smaller"
            )
        return s

    def reset_all(self) -> np.ndarray:
        self.state = self._draw(self.N)
        self.human.begin(self.N, self.generator)
        self.ret.zero_(), self.first_error.zero_(), self.discount.fill_(1.0)
        return self.observe()

    def reset_some(self, mask: Tensor) -> None:
        """Start new trials where ``mask`` (1, N) is true."""
        assert self.state is not None
        K = int(mask.sum())
        new = self._draw(K)
        idx = mask[0].nonzero()[:, 0]  # (K,)
        pos, target = self.state.pos.clone(), self.state.target.clone()
        pos[0, idx], target[0, idx] = new.pos[0], new.target[0]
        self.state = TaskState(
            pos=pos,
            target=target,
            done=self.state.done & ~mask,
            steps=torch.where(mask, 0, self.state.steps),
        )
        self.ret[mask], self.first_error[mask], self.discount[mask] = 0.0, 0.0, 1.0

    def observe(self) -> np.ndarray:
        """Ask the human for this step's command; the observation ``(N, obs_dim)``."""
        s = self.state
        assert s is not None
        u = self.human(Observation(pos=s.pos, target=s.target, live=~s.done), self.generator)  # (1, N, 2)
        self.x = self.task.joystick(u)  # (1, N, 2)
        obs = self.x[0]  # (N, 2)
        if self.observe_positions:
            screen = self.task.params.screen
            obs = torch.cat([obs, s.pos[0] / screen, s.target[0] / screen], dim=-1)  # (N, 6)
        low, high = self.obs_space.low, self.obs_space.high
        return np.clip(obs.detach().cpu().numpy().astype(np.float32), low, high)

    def step(
        self, action: np.ndarray, observe: bool = True
    ) -> tuple[np.ndarray | None, np.ndarray, np.ndarray, np.ndarray, Tensor]:
        """Step the live trials by ``action`` (N, 2); ended trials do not move and get reward 0.

        Returns the observation (N, obs_dim) (``None`` unless ``observe``), reward (N,),
        terminated (N,), truncated (N,) and the mask (1, N) of the trials that ended at this step.
        """
        s = self.state
        assert s is not None
        given = np.asarray(action, dtype=np.float64).reshape(self.N, 2)
        if not np.isfinite(given).all():
            bad = given[~np.isfinite(given).all(axis=1)][0].tolist()
            raise ValueError(
                f"action {bad} is not allowed: an action must be two finite numbers, the screen "
                f"velocity (clipped to [-{self.cfg.env.v_max:g}, {self.cfg.env.v_max:g}] per axis)"
            )
        clipped = np.clip(given, -self.cfg.env.v_max, self.cfg.env.v_max)
        a = torch.as_tensor(clipped, dtype=self.dtype, device=self.device)[None]  # (1, N, 2)
        live = ~s.done  # (1, N)
        first = live & (s.steps == 0)
        self.first_error = torch.where(first, signed_angle(a, s.target - s.pos), self.first_error)
        new, r = self.task.step(s, a)  # r: (1, N)
        self.ret += self.discount * r
        self.discount *= self.cfg.estimator.gamma
        self.state = new
        ended = new.done & live  # (1, N)
        terminated = ended & self.task.reached(new.pos, new.target)
        truncated = ended & ~terminated
        if bool(ended.any()):
            learn_human(
                self.human,
                Outcome(
                    ret=self.ret[ended][None],
                    steps=new.steps[ended][None],
                    first_error_rad=self.first_error[ended][None],
                ),
            )
        obs = self.observe() if observe else None
        reward = r[0].detach().cpu().numpy().astype(np.float64)
        return obs, reward, terminated[0].cpu().numpy(), truncated[0].cpu().numpy(), ended


def _config(cfg: Config | DictConfig | None, overrides: Sequence[str]) -> Config:
    if cfg is not None and overrides:
        raise ValueError("pass either cfg= or overrides=, not both")
    return compose(overrides) if cfg is None else to_config(cfg)


class ReachEnv(gym.Env):
    """One reach per episode, with the configured human inside (see the module docstring).

    ``cfg``: a composed or validated config; or ``overrides``: Hydra overrides composed with
    ``conf/`` (``["human=ideal", "env.bias_deg=10"]``). ``observe_positions`` adds the object's
    and the target's positions to the observation.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(
        self,
        cfg: Config | DictConfig | None = None,
        overrides: Sequence[str] = (),
        observe_positions: bool = False,
    ) -> None:
        self.cfg = _config(cfg, overrides)
        self.batch = TrialBatch(self.cfg, 1, observe_positions)
        self.observation_space = self.batch.obs_space
        self.action_space = self.batch.act_space
        self._seeded = False

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        if seed is not None:
            self.batch.seed(seed)
        elif not self._seeded:  # unseeded: draw a seed from Gymnasium's entropy-seeded np_random
            self.batch.seed(int(self.np_random.integers(2**62)))
        self._seeded = True
        return self.batch.reset_all()[0], self._info()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        obs, r, term, trunc, _ = self.batch.step(action)
        assert obs is not None
        return obs[0], float(r[0]), bool(term[0]), bool(trunc[0]), self._info()

    def _info(self) -> dict[str, Any]:
        s = self.batch.state
        assert s is not None
        return {
            "distance": float(torch.linalg.vector_norm(s.target - s.pos, dim=-1)[0, 0]),
            "steps": int(s.steps[0, 0]),
        }


class ReachVectorEnv(VectorEnv):
    """``num_envs`` reaches at once from one batched task (``P = 1``, ``N = num_envs``)."""

    metadata: ClassVar[dict[str, Any]] = {"autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        num_envs: int = 1,
        cfg: Config | DictConfig | None = None,
        overrides: Sequence[str] = (),
        observe_positions: bool = False,
    ) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int | np.integer) or num_envs < 1:
            raise ValueError(f"num_envs={num_envs!r} is not allowed: num_envs must be an integer >= 1")
        num_envs = int(num_envs)
        self.cfg = _config(cfg, overrides)
        self.num_envs = num_envs
        self.batch = TrialBatch(self.cfg, num_envs, observe_positions)
        self.single_observation_space = self.batch.obs_space
        self.single_action_space = self.batch.act_space
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)
        self._autoreset: Tensor | None = None  # (1, N) trials that ended at the previous step

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict]:
        if seed is not None:
            self._np_random, self._np_random_seed = gym.utils.seeding.np_random(seed)
            self.batch.seed(seed)
        elif self._autoreset is None:
            self.batch.seed(int(self.np_random.integers(2**62)))
        obs = self.batch.reset_all()
        self._autoreset = torch.zeros(1, self.num_envs, dtype=torch.bool, device=self.batch.device)
        return obs, {}

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        if self._autoreset is None:
            raise RuntimeError("call reset() before step()")
        pending = self._autoreset  # (1, N): these trials restart now and ignore their action
        _, r, term, trunc, ended = self.batch.step(actions, observe=False)
        if bool(pending.any()):
            self.batch.reset_some(pending)
        self._autoreset = ended
        return self.batch.observe(), r, term, trunc, {}


def _register() -> None:
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point=ReachEnv, vector_entry_point=ReachVectorEnv)


_register()


def demo(argv: Sequence[str] | None = None) -> int:
    """``python -m torchcoadapt.gym``: the environment's help page, or a few episodes of a random
    agent and of the optimal rotation (the twist undone), with their returns."""
    from torchcoadapt.config.compose import ArgumentParser, fail

    parser = ArgumentParser(
        prog="python -m torchcoadapt.gym",
        description="The task as a Gymnasium environment (torchcoadapt/Reach-v0; import torchcoadapt.gym"
        " registers it). Run as a program: a few episodes of a random agent and of the agent that"
        " undoes the twist, with their returns and lengths (docs/peers.md).",
        epilog="Remaining key=value arguments are config overrides of the task, as for"
        " python -m torchcoadapt.train (human=ideal env.bias_deg=20 ...).",
        examples=["python -m torchcoadapt.gym", "python -m torchcoadapt.gym --episodes 5 env.bias_deg=20"],
    )
    parser.add_argument("--episodes", type=int, default=3, help="episodes per agent")
    parser.add_argument("--seed", type=int, default=0, help="the first episode's seed")
    args, overrides = parser.parse_with_overrides(argv)
    if args.episodes < 1:
        parser.error(f"--episodes={args.episodes} is not allowed: --episodes must be an integer >= 1")
    try:
        env = ReachEnv(overrides=overrides)
    except ConfigError as err:
        fail(str(err))
    twist = np.deg2rad(env.cfg.env.bias_deg)
    undo = np.array([[np.cos(-twist), -np.sin(-twist)], [np.sin(-twist), np.cos(-twist)]])

    def optimal(obs: np.ndarray) -> np.ndarray:
        return (undo @ obs[:2]).astype(np.float32)  # R(-gamma_bias) x: the joystick's intent

    print(f"{ENV_ID}: observation {env.observation_space}, action {env.action_space}")
    for name, act in (("random", lambda obs: env.action_space.sample()), ("twist undone", optimal)):
        for k in range(args.episodes):
            obs, _ = env.reset(seed=args.seed + k)
            env.action_space.seed(args.seed + k)
            total, steps, done = 0.0, 0, False
            while not done:
                obs, reward, terminated, truncated, _ = env.step(act(obs))
                total, steps, done = total + float(reward), steps + 1, terminated or truncated
            end = "reached" if terminated else "timed out"
            print(f"{name:>12}, episode {k}: return {total:+.2f} over {steps} steps ({end})")
    return 0


if __name__ == "__main__":
    sys.exit(demo())
