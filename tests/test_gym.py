"""The Gymnasium environments: both checkers pass, the spec holds, seeds reproduce, the vector env agrees."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")
tg = pytest.importorskip("torchcoadapt.gym")

HUMAN = ["human=ideal"]


def undo_twist(x: np.ndarray, bias_deg: float = 10.0) -> np.ndarray:
    """The ideal machine's action: rotate the joystick velocity(ies) ``x`` (..., 2) back by ``+bias``."""
    c, s = math.cos(math.radians(bias_deg)), math.sin(math.radians(bias_deg))
    return x[..., :2] @ np.array([[c, s], [-s, c]])


@pytest.fixture(scope="module")
def cfg():
    return tg.compose(HUMAN)


def test_registered_and_made_by_id(make_cfg) -> None:
    assert tg.ENV_ID in gym.registry
    env = gym.make(tg.ENV_ID, cfg=make_cfg("human=ideal"))
    assert isinstance(env.unwrapped, tg.ReachEnv)
    assert env.observation_space.shape == (2,) and env.action_space.shape == (2,)


@pytest.mark.parametrize("observe_positions", [False, True])
def test_gymnasium_and_sb3_checkers_pass_without_warnings(cfg, observe_positions: bool) -> None:
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(gym.make(tg.ENV_ID, cfg=cfg, observe_positions=observe_positions).unwrapped)
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sb3_checker.check_env(tg.ReachEnv(cfg=cfg, observe_positions=observe_positions))


def test_observation_is_the_twisted_joystick_and_the_ideal_machine_earns_reward_one(cfg) -> None:
    env = tg.ReachEnv(cfg=cfg, observe_positions=True)
    obs, info = env.reset(seed=3)
    pos, target = obs[2:4] * 70, obs[4:6] * 70
    direction = (target - pos) / np.linalg.norm(target - pos)
    # x = R(gamma_bias) u: the joystick reports the command turned by -10 deg.
    assert np.allclose(undo_twist(obs), direction, atol=1e-5)
    rewards, terminated, truncated = [], False, False
    while not (terminated or truncated):
        obs, r, terminated, truncated, info = env.step(undo_twist(obs))
        rewards.append(r)
    assert terminated and not truncated and info["distance"] <= 1.0
    assert np.allclose(rewards, 1.0, atol=1e-6)
    assert len(rewards) == info["steps"]


def test_wrong_machine_is_truncated_at_max_steps_with_negative_reward(make_cfg) -> None:
    env = tg.ReachEnv(cfg=make_cfg("human=ideal", "env.max_steps=7"))
    obs, _ = env.reset(seed=0)
    for t in range(7):
        obs, r, terminated, truncated, _ = env.step(-undo_twist(obs))  # straight away from the target
        assert r <= 0 and not terminated
        assert truncated == (t == 6)


def test_actions_outside_the_box_are_clipped(cfg) -> None:
    env = tg.ReachEnv(cfg=cfg, observe_positions=True)
    obs, _ = env.reset(seed=5)
    env.step(np.array([50.0, 0.0]))
    assert env.unwrapped.batch.state.pos[0, 0, 0].item() == pytest.approx(obs[2] * 70 + 1.0, abs=1e-5)


def test_same_seed_same_episode_and_other_seed_another(cfg) -> None:
    def episode(seed: int) -> list[np.ndarray]:
        env = tg.ReachEnv(cfg=cfg, observe_positions=True)
        obs, _ = env.reset(seed=seed)
        out = [obs]
        for _ in range(5):
            obs, *_ = env.step(np.array([0.3, -0.2]))
            out.append(obs)
        return out

    assert all(np.array_equal(a, b) for a, b in zip(episode(7), episode(7), strict=True))
    assert not np.array_equal(episode(7)[0], episode(8)[0])


def test_vector_env_of_one_trial_replays_the_single_env(make_cfg) -> None:
    """With N = 1 the batched task draws exactly what the single env draws, episode after episode."""
    c = make_cfg("human=ideal", "env.max_steps=12")
    single, vector = tg.ReachEnv(cfg=c), gym.make_vec(tg.ENV_ID, num_envs=1, cfg=c)
    assert isinstance(vector, tg.ReachVectorEnv)
    o1, _ = single.reset(seed=11)
    ov, _ = vector.reset(seed=11)
    episodes = 0
    for _ in range(40):
        a = 0.8 * undo_twist(o1)
        assert np.array_equal(o1, ov[0])
        o1, r1, te1, tr1, _ = single.step(a)
        ov, rv, tev, trv, _ = vector.step(a[None])
        assert (r1, te1, tr1) == (rv[0], tev[0], trv[0])
        if te1 or tr1:
            episodes += 1
            o1, _ = single.reset()
            ov, rv, tev, trv, _ = vector.step(np.zeros((1, 2)))  # next-step autoreset
            assert rv[0] == 0 and not (tev[0] or trv[0])
    assert episodes >= 2


def test_vector_env_serves_many_trials_with_autoreset(cfg) -> None:
    envs = gym.make_vec(tg.ENV_ID, num_envs=32, cfg=cfg)
    assert envs.observation_space.shape == (32, 2) and envs.action_space.shape == (32, 2)
    obs, _ = envs.reset(seed=0)
    ended = np.zeros(32, dtype=int)
    for _ in range(150):
        obs, r, term, trunc, _ = envs.step(undo_twist(obs))
        assert obs.shape == (32, 2) and r.shape == (32,) and np.all(np.abs(r) <= 1)
        ended += term | trunc
    assert ended.min() >= 1  # every trial reached its target and restarted at least once
    assert envs.single_observation_space.contains(obs[0])


def test_the_module_as_a_program_prints_help_and_runs_a_demo(capsys) -> None:
    from torchcoadapt.gym import demo

    with pytest.raises(SystemExit) as stop:
        demo(["--help"])
    assert stop.value.code == 0 and "python -m torchcoadapt.gym --episodes" in capsys.readouterr().out
    assert demo(["--episodes", "1", "human=ideal"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("torchcoadapt/Reach-v0") and len(lines) == 3
    assert "twist undone, episode 0" in lines[2] and "(reached)" in lines[2]  # the optimal agent reaches
    with pytest.raises(SystemExit) as stop:
        demo(["--episodes", "0"])
    assert stop.value.code == 2 and capsys.readouterr().err.startswith("error: --episodes=0 is not allowed")
