"""Steps per second of the single env and the batched vector env: ``python -m benchmarks.gym_throughput``."""

from __future__ import annotations

import time

import gymnasium as gym
import torch

import torchcoadapt.gym as tg


def main() -> None:
    torch.set_num_threads(1)
    cfg = tg.compose(["human=ideal"])
    env = gym.make(tg.ENV_ID, cfg=cfg)
    obs, _ = env.reset(seed=0)
    n = 2000
    t0 = time.perf_counter()
    for _ in range(n):
        obs, _, terminated, truncated, _ = env.step(obs)
        if terminated or truncated:
            obs, _ = env.reset()
    print(f"single env: {n / (time.perf_counter() - t0):,.0f} steps/s")
    for num_envs in (64, 1024):
        envs = gym.make_vec(tg.ENV_ID, num_envs=num_envs, cfg=cfg)
        obs, _ = envs.reset(seed=0)
        k = 200
        t0 = time.perf_counter()
        for _ in range(k):
            obs, *_ = envs.step(obs)
        rate = num_envs * k / (time.perf_counter() - t0)
        print(f"vector env, num_envs={num_envs}: {rate:,.0f} trial-steps/s")


if __name__ == "__main__":
    main()
